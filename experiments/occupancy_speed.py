"""Occupancy query throughput on this machine: 20k proxies against a realistic map.

    python experiments/occupancy_speed.py [--proxies 20000] [--capacity 16384] [--views 32] [--repeats 3]

Builds the map of ``--views`` random views of castle_60m (64 x 112 depth, 512 points per view, the closed
loop's `update_map`), draws ``--proxies`` uniform proxies in the scene box, and times (after compilation,
median of ``--repeats``) the jitted `learned` query, the `carving` query, one `update_map`, and one online
training step; then the episode's online step (512 samples) in one part and in two, in turns on one
device, and shared out over the host devices (`make_online_train_step(parts=, axis=)`). Prints a table and
writes ``docs/occupancy_speed.json``; timings on a shared CPU are noisy, so the load average is recorded
beside them. With more than one host device (the CPU split one device per core, as the CLI splits it) the learned query is timed a second time with its chunks shared out over the
devices (`OccupancyBackend.share_axis`, as an episode alone runs it) and compared with the first.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

ROOT = Path(__file__).resolve().parents[1]


def timeit(fn, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), compile_s


def online_parts(learned, params, state, proxies, repeats: int, rounds: int = 5) -> dict:
    """The episode's online step (512 samples, AdamW) in one part and in two (`make_online_train_step(parts=)`,
    `ImagineConfig.online_parts`) on the first device, timed in turns (``rounds`` rounds of ``repeats`` calls
    each, the median of the rounds' medians), and with more than one host device the two parts shared out
    over them (as an episode alone runs them), checked bit for bit against the same step unshared on those
    devices."""
    from magijax.explore import VIEW_AXIS
    from magijax.occupancy.train import make_online_train_step
    from magijax.share import replicated

    opt = optax.adamw(1e-4)
    opt_state = opt.init(params)
    key = jax.random.PRNGKey(0)

    def step(parts, axis=None):
        return make_online_train_step(learned.graphdef, learned.cfg, opt, n_samples=512, parts=parts, axis=axis)
    runs = {"online_512_parts1": jax.jit(step(1)), "online_512_parts2": jax.jit(step(2))}
    devices = jax.local_devices()
    mesh = jax.sharding.Mesh(np.array(devices), (VIEW_AXIS,))
    if len(devices) > 1:
        runs["online_512_parts2_shared"] = jax.jit(replicated(step(2, VIEW_AXIS), mesh))
    times = {k: [] for k in runs}
    for _ in range(rounds):
        for k, f in runs.items():
            times[k].append(timeit(lambda: f(params, opt_state, state, proxies, key), repeats)[0])
    out = {f"{k}_s": round(float(np.median(v)), 4) for k, v in times.items()}
    if len(devices) > 1:
        unshared = jax.jit(replicated(step(2), mesh))
        same = [np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(
            jax.tree_util.tree_leaves(runs["online_512_parts2_shared"](params, opt_state, state, proxies, key)),
            jax.tree_util.tree_leaves(unshared(params, opt_state, state, proxies, key)))]
        out["online_512_shared_equal"] = bool(all(same))
    return out


def query_parts(learned, params, state, proxies, repeats: int) -> dict:
    """The learned query's parts, each jitted alone on the same map and proxies (seconds): the kNN of every
    scale (`features.neighbour_offsets`, and each scale's `features.knn` on its own), the view harmonics
    and the decoder (`OccupancyNet.decode` in the query's chunks)."""
    from flax import nnx

    from magijax.occupancy import features as F
    from magijax.occupancy.mapping import model_inputs, proxy_evidence

    cfg = learned.cfg
    points, valid, cams, cam_valid, q, hp = model_inputs(state, proxies)
    scales = F.multiscale_points(points, valid, cfg.local_scales, cfg.downsample, cfg.local_k, hp)
    knn = jax.jit(lambda sc, q: F.neighbour_offsets(sc, q, cfg.local_k))
    out = {"part_knn_s": timeit(lambda: knn(scales, q), repeats)[0]}
    for s, (pts, val) in enumerate(scales):
        one = jax.jit(lambda p, v, q: F.knn(p, v, q, cfg.local_k))
        out[f"part_knn_scale{s}_s"] = timeit(lambda: one(pts, val, q), repeats)[0]
        out[f"part_knn_scale{s}_points"] = int(pts.shape[0])
        d2 = jax.jit(lambda p, v, q: jax.lax.map(lambda c: jnp.min(jnp.where(
            v[None], jnp.sum(c ** 2, -1)[:, None] - 2.0 * c @ p.T + jnp.sum(p ** 2, -1)[None], jnp.inf), -1),
            q[: q.shape[0] // F.KNN_QUERIES * F.KNN_QUERIES].reshape(-1, F.KNN_QUERIES, 3)))
        out[f"part_knn_scale{s}_distances_only_s"] = timeit(lambda: d2(pts, val, q), repeats)[0]
    harm = jax.jit(lambda q: F.view_harmonics(q, cams, cam_valid))
    out["part_harmonics_s"] = timeit(lambda: harm(q), repeats)[0]
    offsets, mask = knn(scales, q)
    h = harm(q)
    ev = proxy_evidence(state)
    model = nnx.merge(learned.graphdef, params)
    gfeat = model.encode_global(*F.global_subset(points, valid, cfg.global_points, hp))
    chunk = cfg.chunk
    n = (q.shape[0] // chunk) * chunk  # whole chunks
    dec = jax.jit(lambda *a: jax.lax.map(lambda x: model.decode(gfeat, *x), tuple(
        y[:n].reshape((-1, chunk) + y.shape[1:]) for y in a)))
    out["part_decoder_s"] = timeit(lambda: dec(offsets, mask, q, h, ev), repeats)[0] * q.shape[0] / n
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--proxies", type=int, default=20000)
    ap.add_argument("--capacity", type=int, default=16384)
    ap.add_argument("--views", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "docs" / "occupancy_speed.json"))
    ap.add_argument("--host-devices", type=int, default=None,
                    help="JAX CPU devices (config.use_host_devices; default: one per core, as the CLI); with "
                         "more than one, the learned query is also timed with its chunks shared over them")
    ap.add_argument("--parts", action="store_true", help="also time the learned query's parts (kNN per scale, "
                    "with its distances alone; view harmonics; decoder)")
    args = ap.parse_args(argv)
    from magijax.config import use_host_devices

    use_host_devices(args.host_devices)  # before JAX starts its CPU backend

    from magijax.camera import Camera
    from magijax.occupancy import data as D
    from magijax.occupancy.backends import load_backend
    from magijax.occupancy.mapping import init_map, update_map
    from magijax.occupancy.train import make_online_train_step
    from magijax.scene import load_scene
    from magijax.sensor import DEFAULT_MAX_RANGE_FRACTION, capture_depth

    scene = load_scene("castle_60m")
    cam = Camera.from_fov(64, 112, 60.0)
    rng = np.random.default_rng(0)
    task = D.mesh_task(scene)
    c2w = D.sample_views(task, args.views, rng, clustered=False)
    depth = capture_depth(scene, cam, c2w)
    proxies = jnp.asarray(scene.scene_box[0] + rng.random((args.proxies, 3)) * (scene.scene_box[1] - scene.scene_box[0]),
                          jnp.float32)
    tol = D.SHELL_FRACTION * scene.scale
    upd = jax.jit(update_map, static_argnums=(1,))
    state = init_map(args.capacity, 128, args.proxies, scene.scene_box)
    for i in range(args.views):
        state = upd(state, cam, c2w[i], depth[i], proxies, tol, DEFAULT_MAX_RANGE_FRACTION * scene.scale)
    jax.block_until_ready(state)

    learned, params = load_backend("learned")
    carving, _ = load_backend("carving")
    q_learned = jax.jit(lambda p, s, q: learned.query(p, s, q))
    q_carving = jax.jit(lambda s, q: carving.query(None, s, q))
    opt = optax.adam(1e-4)
    online = jax.jit(make_online_train_step(learned.graphdef, learned.cfg, opt, n_samples=1024))
    opt_state = opt.init(params)

    load0 = os.getloadavg()
    t_learned, c_learned = timeit(lambda: q_learned(params, state, proxies), args.repeats)
    t_carving, _ = timeit(lambda: q_carving(state, proxies), args.repeats)
    t_update, _ = timeit(lambda: upd(state, cam, c2w[0], depth[0], proxies, tol, DEFAULT_MAX_RANGE_FRACTION * scene.scale),
                         args.repeats)
    t_online, c_online = timeit(lambda: online(params, opt_state, state, proxies, jax.random.PRNGKey(0)), args.repeats)
    parts = query_parts(learned, params, state, proxies, args.repeats) if args.parts else {}
    steps = online_parts(learned, params, state, proxies, args.repeats)
    devices = jax.local_devices()
    shared = {}
    if len(devices) > 1:  # the chunks shared out over the host devices, as an episode alone runs the query
        import dataclasses

        from magijax.explore import VIEW_AXIS
        from magijax.share import replicated

        split = dataclasses.replace(learned, share_axis=VIEW_AXIS)
        q_shared = jax.jit(replicated(lambda p, s, q: split.query(p, s, q),
                                      jax.sharding.Mesh(np.array(devices), (VIEW_AXIS,))))
        t_shared, _ = timeit(lambda: q_shared(params, state, proxies), args.repeats)
        diff = float(np.max(np.abs(np.asarray(q_shared(params, state, proxies))
                                   - np.asarray(q_learned(params, state, proxies)))))
        shared = {"host_devices": len(devices), "learned_query_shared_s": round(t_shared, 3),
                  "learned_shared_points_per_s": round(args.proxies / t_shared), "shared_max_abs_diff": diff}
    load1 = os.getloadavg()
    res = {"machine": f"{platform.machine()} {os.cpu_count()} CPUs (shared)", "jax": jax.__version__,
           "device": str(jax.devices()[0]), "preset": learned.cfg.name, "proxies": args.proxies,
           "capacity": args.capacity, "valid_points": int(np.asarray(state.valid).sum()), "views": args.views,
           "learned_query_s": round(t_learned, 3), "learned_points_per_s": round(args.proxies / t_learned),
           "learned_compile_s": round(c_learned, 1), "carving_query_s": round(t_carving, 5),
           "update_map_s": round(t_update, 4), "online_step_1024_s": round(t_online, 3),
           "online_compile_s": round(c_online, 1), **steps, **shared, **parts,
           "load_average_before": [round(x, 2) for x in load0], "load_average_after": [round(x, 2) for x in load1]}
    print(json.dumps(res, indent=1))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
