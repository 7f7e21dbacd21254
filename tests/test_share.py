"""Sharing one episode's loops over the devices of a mesh axis (`magijax.share`): the search's renders and
the occupancy query's chunks, split over two host devices, give what one device gives, bit for bit."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

from magijax.explore import view_lanes

TWO_DEVICES = textwrap.dedent("""
    import dataclasses, json, sys
    sys.path.insert(0, "tests")
    import jax, jax.numpy as jnp, numpy as np
    from magijax.share import replicated, share_out
    from magijax.planner import PlannerConfig, PlanState, make_plan_step
    from magijax.occupancy import model as M
    from test_planner import CAM, D_TH, G, RENDER, SAFETY, SPACE, START, TOL
    from test_occupancy_model import TINY, random_map
    assert jax.local_device_count() == 2
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("views",))
    def split(fn):  # replicated over the two devices, the same inputs on both
        return jax.jit(replicated(fn, mesh))
    out = {}
    # share_out: 7 of 9 iterations (a traced count), two outputs of other shapes
    got = split(lambda n: share_out(lambda i: (i * 10.0, jnp.full((2,), i)), n, 9, "views"))(jnp.int32(7))
    out["share_out"] = [np.asarray(x).tolist() for x in got]
    # the beam search without and with its renders shared over the two devices (the same program otherwise):
    # the view cache's renders one at a time, and the direct renders two per iteration
    for name, extra in (("cached", {}), ("direct", {"view_cache": False, "render_batch": 2})):
        cfg = PlannerConfig(cam=CAM, space=SPACE, d_th=D_TH, tolerance=TOL, safety_radius=SAFETY, max_beams=3,
                            max_horizon=3, render_options=tuple(RENDER.items()), **extra)
        state = PlanState.create(cfg, G, SPACE.state(START))
        one = split(make_plan_step(cfg))(state)
        two = split(make_plan_step(dataclasses.replace(cfg, view_axis="views")))(state)
        out[name] = [bool(np.array_equal(a, b)) for a, b in
                     zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(two))]
        out[name + "_views"], out[name + "_steps"] = int(two.n_views), int(two.n_steps)
    # the occupancy query: 150 queries in 3 chunks of 64 (the last padded)
    graphdef, params = M.init_model(TINY, seed=0)
    points, valid, cams, cam_valid = random_map(np.random.default_rng(0))
    q = np.random.default_rng(1).uniform(-1.5, 1.5, (150, 3)).astype(np.float32)
    f = lambda axis: split(lambda q: M.predict_logits(graphdef, params, TINY, points, valid, cams, cam_valid, q,
                                                      axis=axis))
    out["logits"] = bool(np.array_equal(np.asarray(f(None)(q)), np.asarray(f("views")(q))))
    print(json.dumps(out))
""")


def test_two_devices_share_the_renders_and_the_query_chunks_bit_for_bit():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    res = subprocess.run([sys.executable, "-c", TWO_DEVICES], env=env, capture_output=True, text=True, timeout=600,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["share_out"] == [[0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 0.0, 0.0],
                                [[i, i] for i in range(7)] + [[0, 0], [0, 0]]]
    for name in ("cached", "direct"):
        assert all(out[name]), name  # every field of the plan
        assert out[name + "_steps"] == 3 and out[name + "_views"] > 10  # a real search, its views shared out
    assert out["direct_views"] > out["cached_views"]
    assert out["logits"]


def test_view_lanes_give_an_episode_alone_every_device():
    assert [view_lanes(1, 2), view_lanes(2, 2), view_lanes(5, 2)] == [2, 1, 1]
    assert [view_lanes(1, 4), view_lanes(2, 4), view_lanes(3, 4), view_lanes(4, 4)] == [4, 2, 1, 1]
    assert [view_lanes(1, 6), view_lanes(4, 6), view_lanes(1, 1)] == [6, 1, 1]
    assert all(6 % view_lanes(b, 6) == 0 for b in range(1, 8))
    np.testing.assert_array_equal([view_lanes(2, 6)], [3])
    assert view_lanes(1, 2, platform="gpu") == 1  # replicas on accelerators need not agree bit for bit
