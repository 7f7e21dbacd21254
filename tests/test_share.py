"""Two host devices, in one subprocess (`XLA_FLAGS=--xla_force_host_platform_device_count=2`): episodes sharded
over them against one device, and one episode's loops shared over them (`magijax.share`: the search's renders,
the occupancy query's chunks, the online training step's parts) against the same program unshared, bit for bit."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from magijax.config import HOST_DEVICE_FLAG
from magijax.explore import view_lanes

SHARDED = textwrap.dedent("""
    import jax
    from magijax.explore import explore, explore_batch
    assert jax.local_device_count() == 2
    specs = [dict(scene="castle_60m", seed=s, n_beams=2, horizon=2, occupancy="carving") for s in range(3)]
    a = explore_batch(specs, steps=3, preset="tiny")                                # 3 episodes on 2 devices
    b = explore_batch(specs, steps=3, preset="tiny", devices=jax.local_devices()[:1])
    c = explore(**specs[1], steps=3, preset="tiny")                         # alone on 2 devices: shared
    out["episodes"] = [[e.coverage.tolist(), e.c2w.tolist(), e.gains.tolist()] for e in a + b + [c]]
""")

TWO_DEVICES = textwrap.dedent("""
    import dataclasses, json, sys
    out = {}
""") + SHARDED + textwrap.dedent("""
    sys.path.insert(0, "tests")
    import jax, jax.numpy as jnp, numpy as np
    from magijax.share import replicated, share_out
    from magijax.occupancy import model as M
    from test_occupancy_model import TINY, random_map
    assert jax.local_device_count() == 2
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("views",))
    def split(fn):  # replicated over the two devices, the same inputs on both
        return jax.jit(replicated(fn, mesh))
    # share_out: 7 of 9 iterations (a traced count), two outputs of other shapes
    got = split(lambda n: share_out(lambda i: (i * 10.0, jnp.full((2,), i)), n, 9, "views"))(jnp.int32(7))
    out["share_out"] = [np.asarray(x).tolist() for x in got]
    # planner.map_compacted shared against unshared (the view cache's search, one view per iteration, is
    # shared in episode c above): 4 flagged rows of 6, one and two per iteration
    from magijax.planner import map_compacted
    todo = jnp.array([True, False, True, True, False, True])
    write = lambda acc, k, base, o: acc.at[k].set(o, mode="drop")
    for per_batch in (1, 2):
        run = lambda axis: split(lambda x: map_compacted(lambda v: (v * v, v + 1.0)[0], (x,), todo, jnp.sum(todo),
                                                         jnp.zeros(6), write, per_batch, axis))(jnp.arange(6.0))
        out[f"compacted_{per_batch}"] = [np.asarray(run(None)).tolist(), np.asarray(run("views")).tolist()]
    # the occupancy query: 150 queries in 3 chunks of 64 (the last padded)
    graphdef, params = M.init_model(TINY, seed=0)
    points, valid, cams, cam_valid = random_map(np.random.default_rng(0))
    q = np.random.default_rng(1).uniform(-1.5, 1.5, (150, 3)).astype(np.float32)
    f = lambda axis: split(lambda q: M.predict_logits(graphdef, params, TINY, points, valid, cams, cam_valid, q,
                                                      axis=axis))
    out["logits"] = bool(np.array_equal(np.asarray(f(None)(q)), np.asarray(f("views")(q))))
    # the online training step in 3 parts (the last padded), shared out over the two devices
    import optax
    from magijax.occupancy.train import make_online_train_step
    from test_occupancy_train import plane_map
    state, proxies = plane_map()
    opt = optax.adamw(1e-3)
    step = lambda axis: split(lambda p, o, k: make_online_train_step(graphdef, TINY, opt, n_samples=40, parts=3,
                                                                      axis=axis)(p, o, state, proxies, k))
    runs = [jax.tree_util.tree_leaves(step(a)(params, opt.init(params), jax.random.PRNGKey(2))) for a in (None, "views")]
    out["online"] = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(*runs))
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def two_devices() -> dict:
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(HOST_DEVICE_FLAG)]
    env = dict(os.environ, XLA_FLAGS=" ".join(flags + [f"{HOST_DEVICE_FLAG}=2"]))
    res = subprocess.run([sys.executable, "-c", TWO_DEVICES], env=env, capture_output=True, text=True, timeout=600,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_sharded_over_two_devices_equals_one_device(two_devices):
    eps = two_devices["episodes"]
    assert eps[6] == eps[1]  # with two devices too, an episode alone (its loops shared) is the same in a batch
    for a, b in zip(eps[:3], eps[3:6]):
        assert a[:2] == b[:2]  # coverage and poses bit for bit
        # XLA compiles the partitioned program on its own: imagined gains may differ in the last bit
        np.testing.assert_allclose(a[2], b[2], rtol=1e-6)


def test_two_devices_share_the_renders_query_chunks_and_online_parts_bit_for_bit(two_devices):
    out = two_devices
    assert out["share_out"] == [[0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 0.0, 0.0],
                                [[i, i] for i in range(7)] + [[0, 0], [0, 0]]]
    for per_batch in (1, 2):
        assert out[f"compacted_{per_batch}"] == [[0.0, 0.0, 4.0, 9.0, 0.0, 25.0]] * 2
    assert out["logits"]
    assert out["online"]


def test_view_lanes_give_an_episode_alone_every_device():
    assert [view_lanes(1, 2), view_lanes(2, 2), view_lanes(5, 2)] == [2, 1, 1]
    assert [view_lanes(1, 4), view_lanes(2, 4), view_lanes(3, 4), view_lanes(4, 4)] == [4, 2, 1, 1]
    assert [view_lanes(1, 6), view_lanes(4, 6), view_lanes(1, 1)] == [6, 1, 1]
    assert all(6 % view_lanes(b, 6) == 0 for b in range(1, 8))
    np.testing.assert_array_equal([view_lanes(2, 6)], [3])
    assert view_lanes(1, 2, platform="gpu") == 1  # replicas on accelerators need not agree bit for bit
