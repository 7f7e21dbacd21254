"""Speed of the renderer + coverage gain (first section; a planner section can be added to SECTIONS).

    python experiments/speed.py [--quick] [--sizes 5000,20000,80000] [--res 64x112,256x456] [--poses 100]
        [--modes fast,exact] [--max-fragments-per-pixel 32] [--sections render,accuracy] [--json out.json]

Setting: a procedural 60 x 60 x 32 m castle (ground slab, curtain walls, four towers, a keep). N proxies
are uniform in the scene box with radii = half the nearest-neighbour distance; the quarter of them
closest to the castle's surface get occupancy 0.9, the rest 0.3, so after the > 0.5 rule a quarter is
opaque and the rest has opacity 0 (still in the arrays). 100 seeded poses from a camera box around the
scene, each looking at a random point of the scene box. Vertical FoV 60 deg. d_th = S / 2.

Rows, all measured in this one run on the same machine (best of --repeats, after a warm-up call):
- single: one jitted render + gain call per view, a Python loop over the poses, ms per view;
- vmap: one jitted call for all poses (`jax.vmap` over c2w), ms per view (total / poses);
- vmap, poses over D devices: the same with the poses split over the D host devices (`jax.shard_map`; the
  CPU is split into one device per core as the CLI splits it, `--host-devices`), each device's share
  vmapped: both cores at work;
- straightforward: the same fragments (same projection, same windows, same capacity), but composited the
  obvious way: one jitted call per view that sorts all fragments by (pixel, depth) with `lax.sort` and
  runs a segmented associative scan; its output is checked against `exact`. Its static fragment capacity
  is the largest need over the poses (the most favourable size for it: it sorts the whole capacity).
ratio = straightforward ms/view over the row's ms/view. The device and the 1-minute load average are
printed, because the machine may be shared.

`--sections accuracy` compares fast mode (bins x capacities) and capped exact renders with an uncapped
exact render of the same scene, half explored: novelty MAE, alpha error, gain error, depth agreement and
`mark_observed` disagreement. Sections are looked up in SECTIONS, where a planner section can be added.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from magijax.camera import Camera, look_at
from magijax.gain import coverage_gain, mark_observed
from magijax.gaussians import Gaussians, radii_from_knn, sample_proxies
from magijax.splat import (NEAR, Render, _absorbance, _block_table, _capacities, _cells, _fast_layout, _gather_blocks,
                           _gaussians_of, _screen, render, render_stats)

SCENE_MIN = np.array([-30.0, -30.0, 0.0])
SCENE_MAX = np.array([30.0, 30.0, 32.0])
CAMERA_MIN = np.array([-45.0, -45.0, 2.0])
CAMERA_MAX = np.array([45.0, 45.0, 40.0])
D_TH = float(np.mean(SCENE_MAX - SCENE_MIN)) / 2


# ------------------------------------------------------------------------------------------ the scene


def castle_sdf(p: np.ndarray) -> np.ndarray:
    """Signed distance (m) to a procedural castle: ground slab, hollow curtain wall, four towers, a keep."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]

    def box(c, h):
        q = np.abs(p - c) - h
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)

    ground = z - 1.0
    keep = box(np.array([0, 0, 10]), np.array([8, 8, 10]))
    walls = np.abs(box(np.array([0, 0, 6]), np.array([22, 22, 6]))) - 1.0
    towers = np.min([np.maximum(np.hypot(x - sx * 22, y - sy * 22) - 4, z - 18)
                     for sx in (-1, 1) for sy in (-1, 1)], axis=0)
    return np.minimum.reduce([ground, keep, walls, towers])


def castle_gaussians(n: int, seed: int = 0, opaque_share: float = 0.25) -> Gaussians:
    proxies = sample_proxies(SCENE_MIN, SCENE_MAX, n, seed)
    d = castle_sdf(proxies.astype(np.float64))
    occupancy = np.where(d <= np.quantile(d, opaque_share), 0.9, 0.3)
    return Gaussians.from_proxies(proxies, occupancy, radii=radii_from_knn(proxies))


def look_at_poses(n: int, seed: int = 1) -> jax.Array:
    rng = np.random.default_rng(seed)
    eyes = rng.uniform(CAMERA_MIN, CAMERA_MAX, (n, 3))
    targets = rng.uniform(SCENE_MIN, SCENE_MAX, (n, 3))
    return look_at(jnp.asarray(eyes, jnp.float32), jnp.asarray(targets, jnp.float32))


# ------------------------------------------------------------------- the straightforward compositor


def straightforward_render(g, cam: Camera, c2w, max_fragments: int | None = None) -> Render:
    """The same fragments as `render`, composited by sorting them all by (pixel, depth) and a segmented
    scan over each pixel's run (the obvious way; a benchmark baseline, not part of the library)."""
    hw = cam.height * cam.width
    _, max_blocks = _capacities(cam, g.means.shape[-2], None, max_fragments)
    sc = _screen(g, cam, c2w, NEAR)
    layout, _ = _fast_layout(sc, max_blocks, 1, hw)  # one depth bin: slots are plain pixels
    n = g.means.shape[-2]
    keys = jax.lax.cummax(layout.mark)  # every block's owner
    blk = jnp.arange(keys.shape[-1], dtype=jnp.int32)
    table = _block_table(sc, g.novelty, layout, cam.width)
    b = _gather_blocks(table, layout, _gaussians_of(keys, n), blk)
    slot, alpha = _cells(b, cam.width, hw)
    slot, alpha = slot.reshape(-1), alpha.reshape(-1)
    z = jnp.repeat(b.z, alpha.shape[0] // b.z.shape[0])
    nov = jnp.repeat(b.novelty, alpha.shape[0] // b.z.shape[0])
    slot, z, alpha, nov = jax.lax.sort((slot, z, alpha, nov), num_keys=2)
    a = _absorbance(alpha)
    head = jnp.concatenate([jnp.ones(1, bool), slot[1:] != slot[:-1]])

    def seg_add(x, y):  # segmented inclusive sum: restart where a new pixel begins
        (fx, vx), (fy, vy) = x, y
        return fx | fy, jnp.where(fy, vy, vx + vy)

    _, inclusive = jax.lax.associative_scan(seg_add, (head, a))
    t_before = jnp.exp(-(inclusive - a))
    t_after = t_before * (1.0 - alpha)
    cross = (t_before > 0.5) & (t_after <= 0.5)
    seg = partial(jax.ops.segment_sum, segment_ids=slot, num_segments=hw + 1, indices_are_sorted=True)
    shape = (cam.height, cam.width)
    return Render(novelty=seg(t_before * alpha * nov)[:hw].reshape(shape),
                  alpha=(1.0 - jnp.exp(-seg(a)))[:hw].reshape(shape),
                  depth=seg(jnp.where(cross, z, 0.0))[:hw].reshape(shape))


# ------------------------------------------------------------------------------------------ timing


def best_time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def per_view_single(one, c2w, repeats: int, views: int) -> float:
    """ms per view of a jitted single-view call, looping in Python over ``views`` poses."""
    jax.block_until_ready(one(c2w[0]))
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(views):
            jax.block_until_ready(one(c2w[i]))
        best = min(best, (time.perf_counter() - t) / views)
    return 1e3 * best


def load() -> float:
    return os.getloadavg()[0]


def bench_render(args) -> list[dict]:
    rows = []
    c2w_all = look_at_poses(args.poses)
    for n in args.sizes:
        g = castle_gaussians(n)
        for h, w in args.res:
            cam = Camera.from_fov(h, w, 60.0)
            max_fragments = args.max_fragments_per_pixel * h * w
            stats = jax.vmap(lambda c: render_stats(g, cam, c, max_fragments=max_fragments))(c2w_all)
            need = np.asarray(stats.blocks) * 16
            print(f"\nN={n} ({int(np.sum(np.asarray(g.opacity) > 0))} opaque)  {h}x{w}  poses={args.poses}  "
                  f"visible/view mean {float(np.mean(stats.visible)):.0f} max {int(np.max(stats.visible))}  "
                  f"cells/view mean {need.mean():.0f} max {need.max():.0f} (capacity {max_fragments}, "
                  f"{np.mean(np.asarray(stats.kept_blocks) < np.asarray(stats.blocks)) * 100:.0f}% of views "
                  f"over it)  load {load():.2f}")
            big = h * w * n > 64 * 112 * 20000 * 4  # memory: vmap the big settings in chunks of poses
            chunk = args.chunk if big else args.poses
            single_views = args.poses if not big else max(2, args.poses // 10)
            results = {}
            for mode in args.modes:
                def gain_one(c, mode=mode):
                    return coverage_gain(render(g, cam, c, mode=mode, max_fragments=max_fragments), D_TH)
                one = jax.jit(gain_one)
                batched = jax.jit(lambda c: jax.lax.map(jax.vmap(gain_one), c.reshape((-1, chunk, 4, 4))))
                t_single = per_view_single(one, c2w_all, args.repeats, single_views)
                t_vmap = 1e3 * best_time(lambda: batched(c2w_all), args.repeats) / args.poses
                results[mode] = [("single", t_single), ("vmap" if chunk == args.poses else f"vmap/{chunk}", t_vmap)]
                devices = jax.local_devices()
                if len(devices) > 1 and not big and args.poses % len(devices) == 0:
                    # the poses split over the host devices (one per core), each device's share vmapped
                    spec = jax.sharding.PartitionSpec("poses")
                    mesh = jax.sharding.Mesh(np.array(devices), ("poses",))
                    shared = jax.jit(jax.shard_map(jax.vmap(gain_one), mesh=mesh, in_specs=spec, out_specs=spec))
                    c2w_shared = jax.device_put(c2w_all, jax.sharding.NamedSharding(mesh, spec))
                    t_shared = 1e3 * best_time(lambda: shared(c2w_shared), args.repeats) / args.poses
                    results[mode].append((f"vmap, poses over {len(devices)} devices", t_shared))
            t_base = None
            if args.baseline:
                # the baseline gets the smallest capacity that still renders every view whole (its cost
                # grows with the capacity it sorts), i.e. the most favourable static size for it
                tight = int(need.max())
                base = jax.jit(lambda c: coverage_gain(straightforward_render(g, cam, c, tight), D_TH))
                t_base = per_view_single(base, c2w_all, args.repeats, max(2, single_views // 4))
                # same capacities as the baseline (no Gaussian cap), so both render the same fragments
                ref = jax.jit(lambda c: render(g, cam, c, mode="exact", max_fragments=tight, max_visible=n))
                mine = jax.jit(lambda c: straightforward_render(g, cam, c, tight))
                diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(ref(c2w_all[0]), mine(c2w_all[0])))
                print(f"  straightforward vs exact, view 0: max abs difference {diff:.2e}")
            for mode, timings in results.items():
                for how_s, t in timings:
                    ratio = t_base / t if t_base else float("nan")
                    print(f"  {mode:6s} {how_s:9s} {t:9.3f} ms/view   straightforward/this = {ratio:7.1f}x"
                          f"   load {load():.2f}")
                    rows.append(dict(n=n, opaque=int(np.sum(np.asarray(g.opacity) > 0)), height=h, width=w,
                                     mode=mode, how=how_s, ms_per_view=t, straightforward_ms=t_base,
                                     ratio=ratio, load=load()))
            if t_base:
                print(f"  straightforward single  {t_base:9.3f} ms/view")
    return rows


def bench_accuracy(args) -> list[dict]:
    """fast against exact (and capacity cuts against an uncut exact render) on the benchmark scene."""
    rows = []
    c2w = look_at_poses(args.poses)
    for n in args.sizes:
        g = castle_gaussians(n)
        # a half-explored map: Gaussians with x < 0 already observed, so novelty varies within a view
        g = g.replace(novelty=jnp.where(g.means[:, 0] < 0, 0.0, 1.0))
        tolerance = 0.01 * 2 * D_TH  # the planner's default, 0.01 S
        for h, w in args.res:
            cam = Camera.from_fov(h, w, 60.0)
            mark = jax.jit(jax.vmap(lambda c, d: mark_observed(g, cam, c, d, tolerance)))

            def run(mode, per_pixel, n_bins=16):
                f = jax.jit(jax.vmap(lambda c: render(g, cam, c, mode=mode, n_bins=n_bins,
                                                      max_fragments=per_pixel * h * w)))
                return jax.tree_util.tree_map(np.asarray, f(c2w))

            # reference: exact with a capacity no view reaches
            need = int(np.max(np.asarray(jax.vmap(lambda c: render_stats(g, cam, c))(c2w).blocks))) * 16
            ref = run("exact", -(-need // (h * w)) + 1)
            ref_gain = np.sum(np.where(ref.depth > 0, np.minimum(1, (ref.depth / D_TH) ** 2) * ref.novelty, 0),
                              axis=(1, 2))
            ref_seen = np.asarray(mark(c2w, jnp.asarray(ref.depth))) == 0
            print(f"\naccuracy N={n} {h}x{w} poses={args.poses}: reference = exact, capacity {need} cells "
                  f"(the largest view's need)")
            configs = [("fast", p, b) for p in args.accuracy_capacities for b in args.accuracy_bins]
            configs += [("exact", p, 16) for p in args.accuracy_capacities]
            for mode, per_pixel, n_bins in configs:
                r = run(mode, per_pixel, n_bins)
                gain = np.sum(np.where(r.depth > 0, np.minimum(1, (r.depth / D_TH) ** 2) * r.novelty, 0),
                              axis=(1, 2))
                rel = np.abs(gain - ref_gain) / np.maximum(ref_gain, 1e-6)
                mae = np.abs(r.novelty - ref.novelty).mean(axis=(1, 2))
                both = (r.depth > 0) & (ref.depth > 0)
                depth_off = np.abs(r.depth - ref.depth)[both] / ref.depth[both]
                seen = np.asarray(mark(c2w, jnp.asarray(r.depth))) == 0
                flips = np.sum(seen != ref_seen, axis=1) / np.maximum(np.sum(ref_seen, axis=1), 1)
                row = dict(n=n, height=h, width=w, mode=mode, cells_per_pixel=per_pixel, n_bins=n_bins,
                           novelty_mae_mean=float(mae.mean()), novelty_mae_max=float(mae.max()),
                           alpha_max_err=float(np.abs(r.alpha - ref.alpha).max()),
                           gain_rel_err_mean=float(rel.mean()), gain_rel_err_max=float(rel.max()),
                           gain_rel_err_p95=float(np.percentile(rel, 95)),
                           gain_err_max_over_mean_gain=float(np.abs(gain - ref_gain).max() / ref_gain.mean()),
                           depth_within_1pct=float(np.mean(depth_off <= 0.01)),
                           depth_within_5pct=float(np.mean(depth_off <= 0.05)),
                           observed_flips=float(np.mean(flips)),
                           depth_has_agree=float(np.mean((r.depth > 0) == (ref.depth > 0))))
                rows.append(row)
                print(f"  {mode:5s} cells/px {per_pixel:3d} bins {n_bins:3d}: novelty MAE mean "
                      f"{row['novelty_mae_mean']:.4f} max {row['novelty_mae_max']:.4f}  alpha max err "
                      f"{row['alpha_max_err']:.4f}  gain rel err mean {row['gain_rel_err_mean'] * 100:.2f}% "
                      f"p95 {row['gain_rel_err_p95'] * 100:.2f}% max {row['gain_rel_err_max'] * 100:.2f}% "
                      f"(max |dG| / mean G {row['gain_err_max_over_mean_gain'] * 100:.2f}%)  depth within 1%: "
                      f"{row['depth_within_1pct'] * 100:.1f}% (5%: {row['depth_within_5pct'] * 100:.1f}%)  "
                      f"has-depth agree {row['depth_has_agree'] * 100:.2f}%  mark_observed flips "
                      f"{row['observed_flips'] * 100:.2f}% of the observed")
    return rows


# name -> fn(args) -> rows; a planner section plugs in here
SECTIONS = {"render": bench_render, "accuracy": bench_accuracy}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="20k Gaussians at 64x112, 20 poses, 2 repeats")
    ap.add_argument("--sections", default="render")
    ap.add_argument("--sizes", default="5000,20000,80000")
    ap.add_argument("--res", default="64x112,256x456")
    ap.add_argument("--poses", type=int, default=100)
    ap.add_argument("--chunk", type=int, default=10, help="poses per vmap for the large settings")
    ap.add_argument("--modes", default="fast,exact")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-fragments-per-pixel", type=int, default=64, help="64 = the library default")
    ap.add_argument("--accuracy-capacities", default="24,32,64", help="cells per pixel (accuracy section)")
    ap.add_argument("--accuracy-bins", default="8,16,32", help="fast-mode bins (accuracy section)")
    ap.add_argument("--no-baseline", dest="baseline", action="store_false")
    ap.add_argument("--json", default=None)
    ap.add_argument("--host-devices", type=int, default=None,
                    help="JAX CPU devices (config.use_host_devices; default: one per core, as the CLI); with "
                         "more than one, a row with the poses split over them")
    args = ap.parse_args()
    from magijax.config import use_host_devices

    use_host_devices(args.host_devices)  # before JAX starts its CPU backend
    if args.quick:
        args.sizes, args.res, args.poses, args.repeats = "20000", "64x112", 20, 2
    args.sizes = [int(s) for s in args.sizes.split(",")]
    args.res = [tuple(int(v) for v in r.split("x")) for r in args.res.split(",")]
    args.modes = args.modes.split(",")
    args.accuracy_capacities = [int(v) for v in args.accuracy_capacities.split(",")]
    args.accuracy_bins = [int(v) for v in args.accuracy_bins.split(",")]
    if args.poses % args.chunk:
        raise SystemExit("--poses must be a multiple of --chunk")
    dev = jax.devices()[0]
    host = platform.processor() or platform.machine()
    print(f"device: {dev.platform} {dev.device_kind} x{len(jax.devices())}  host: {host} {os.cpu_count()} cores"
          f"  jax {jax.__version__}  load {load():.2f}")
    rows = []
    for name in args.sections.split(","):
        rows += SECTIONS[name](args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(device=f"{dev.platform} {dev.device_kind}", rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
