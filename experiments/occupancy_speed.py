"""Occupancy query throughput on this machine: 20k proxies against a realistic map.

    python experiments/occupancy_speed.py [--proxies 20000] [--capacity 16384] [--views 32] [--repeats 3]

Builds the map of ``--views`` random views of castle_60m (64 x 112 depth, 512 points per view, the closed
loop's `update_map`), draws ``--proxies`` uniform proxies in the scene box, and times (after compilation,
median of ``--repeats``) the jitted `learned` query, the `carving` query, one `update_map`, and one online
training step. Prints a table and writes ``docs/occupancy_speed.json``; timings on a shared CPU are noisy,
so the load average is recorded beside them. With more than one host device (the CPU split one device per
core, as the CLI splits it) the learned query is timed a second time with its chunks shared out over the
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
    devices = jax.local_devices()
    shared = {}
    if len(devices) > 1:  # the chunks shared out over the host devices, as an episode alone runs the query
        import dataclasses

        rep = jax.sharding.PartitionSpec()
        split = dataclasses.replace(learned, share_axis="views")
        q_shared = jax.jit(jax.shard_map(lambda p, s, q: split.query(p, s, q),
                                         mesh=jax.sharding.Mesh(np.array(devices), ("views",)),
                                         in_specs=rep, out_specs=rep, check_vma=False))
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
           "online_compile_s": round(c_online, 1), **shared,
           "load_average_before": [round(x, 2) for x in load0], "load_average_after": [round(x, 2) for x in load1]}
    print(json.dumps(res, indent=1))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
