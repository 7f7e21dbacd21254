"""The `magijax` command.

    magijax explore                      run one exploration episode on a bundled scene (magician, cpu preset)
    magijax scenes                       list bundled scenes (and those in --scenes-dir / $MAGIJAX_SCENES)
    magijax capture --scene castle_60m   capture exact depth + RGB from the scene's start poses, report coverage
    magijax grid --specs grid.json       run a grid of episodes (a JSON list of explore_batch specs) in lockstep
                                         batches, locally or on Ray, one result file per episode, resumable
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _scene_names(scenes_dir: str | None) -> list[tuple[str, Path]]:
    from .scene import MESH_SUFFIXES, scene_folders

    rows = []
    seen = set()
    for folder in scene_folders(scenes_dir):
        if not folder.is_dir():
            continue
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() in MESH_SUFFIXES and p.stem not in seen:
                seen.add(p.stem)
                rows.append((p.stem, p))
    return rows


def cmd_scenes(args) -> int:
    from .scene import load_scene

    rows = _scene_names(args.scenes_dir)
    print(f"{'scene':24s} {'kind':8s} {'faces':>7s} {'size x, y, z (m)':>22s} {'S (m)':>7s}  grid      source")
    for name, path in rows:
        s = load_scene(path).summary()
        size = " x ".join(f"{v:.1f}" for v in s["size_m"])
        grid = "x".join(str(v) for v in s["grid"])
        print(f"{name:24s} {s['kind']:8s} {s['faces']:7d} {size:>22s} {s['scale_S']:7.1f}  {grid:9s} {path.parent}")
    return 0


def cmd_capture(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .camera import Camera
    from .metrics import CoverageTracker
    from .report import check_out, staged_folder, write_point_cloud
    from .scene import load_scene
    from .sensor import backproject, capture_depth

    t0 = time.perf_counter()
    out = check_out(args.out)
    if args.samples < 1:
        raise ValueError(f"--samples must be >= 1, got {args.samples}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    scene = load_scene(args.scene, scenes_dir=args.scenes_dir)
    cam = Camera.from_fov(args.height, args.width, args.fov)
    tracker = CoverageTracker.for_scene(scene, n=args.samples, seed=args.seed)
    poses = scene.start_c2w
    depth, rgb = capture_depth(scene, cam, poses, return_rgb=True)
    coverage, points = [], []
    with staged_folder(out) as tmp:
        for k in range(len(poses)):
            pts = backproject(cam, poses[k], depth[k])
            points.append(pts)
            coverage.append(tracker.update(pts))
            plt.imsave(tmp / f"rgb_{k:02d}.png", np.clip(rgb[k], 0, 1))
            plt.imsave(tmp / f"depth_{k:02d}.png", depth[k], cmap="viridis")
            print(f"view {k}: {int((depth[k] > 0).sum())} hits, coverage {coverage[-1]:.4f}")
        cloud = np.concatenate(points)
        if len(cloud) == 0:
            import warnings

            from .scene import SceneWarning

            warnings.warn(f"{scene.name}: no start view hit the mesh: coverage 0 and an empty reconstruction; "
                          "check the camera box and start poses against the mesh", SceneWarning, stacklevel=2)
        write_point_cloud(tmp / "reconstruction.ply", cloud)
        metrics = {"scene": scene.name, "kind": scene.kind, "views": len(poses), "height": cam.height,
                   "width": cam.width, "coverage": coverage, "final_coverage": coverage[-1],
                   "c2w": poses.tolist(), "settings": scene.settings, "wall_s": time.perf_counter() - t0}
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=1))
    print(f"{scene.name}: coverage {coverage[-1]:.4f} after {len(poses)} start views; wrote {out}/")
    return 0


def cmd_explore(args) -> int:
    from .config import config_from, enable_compilation_cache
    from .explore import explore
    from .metrics import surface_samples
    from .report import (check_out, plot_coverage, plot_trajectory, staged_folder, write_metrics,
                         write_nerfstudio, write_point_cloud)
    from .scene import load_scene

    config = config_from(args)
    if args.out:
        check_out(args.out)
    scene = load_scene(args.scene, scenes_dir=args.scenes_dir)
    out = check_out(args.out or Path("runs") / f"{scene.name}_{args.policy}_seed{args.seed}")
    enable_compilation_cache(args.compile_cache)
    ep = explore(scene, args.policy, steps=args.steps, seed=args.seed, start=args.start, config=config,
                 progress=not args.quiet, keep_frames=args.export == "nerfstudio")
    ep.preset, ep.rules = args.preset, args.rules
    with staged_folder(out) as tmp:
        write_metrics(tmp / "metrics.json", ep.metrics())
        title = f"{scene.name}, {args.policy}, seed {args.seed}"
        plot_coverage(tmp / "coverage.png", ep.coverage, ep.auc, title)
        plot_trajectory(tmp / "trajectory.png", surface_samples(scene, 20_000, seed=0), ep.c2w, title,
                        box=scene.camera_box)
        write_point_cloud(tmp / "reconstruction.ply", ep.points)
        if args.export == "nerfstudio":
            from .camera import Camera

            cfg = ep.config
            cam = Camera.from_fov(cfg["sensor_height"], cfg["sensor_width"], cfg["fov_y_deg"])
            rgb = np.stack([f[0] for f in ep.frames])
            depth = np.stack([f[1] for f in ep.frames])
            write_nerfstudio(tmp / "nerfstudio", cam, ep.c2w, rgb, depth)
    print(f"{scene.name} {args.policy} seed {args.seed}: final coverage {ep.final_coverage:.4f}, AUC {ep.auc:.4f}, "
          f"{ep.refusals} refused moves, {ep.wall_s:.1f} s (compile {ep.compile_s:.1f} s); wrote {out}/")
    return 0


def cmd_grid(args) -> int:
    from .grid import run_grid_from

    try:
        specs = json.loads(Path(args.specs).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{args.specs}: not valid JSON ({e})") from None
    if not isinstance(specs, list) or not all(isinstance(s, dict) for s in specs):
        raise ValueError(f"{args.specs} must hold a JSON list of episode specs (objects with scene, policy, seed, ...)")
    try:
        records = run_grid_from(args, specs)
    except SystemExit as e:  # Ctrl-C (130) or failed batches (1), its line printed
        return e.code
    print("| scene | policy | seed | start | N_b | N_d | N_f | AUC | final coverage | refused |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for m in records:
        c = m["config"]
        print(f"| {m['scene']} | {m['policy']} | {m['seed']} | {m['start']} | {c['n_beams']} | {c['horizon']} | "
              f"{c['replan_every']} | {m['auc']:.4f} | {m['final_coverage']:.4f} | {m['refusals']} |")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .config import add_arguments
    from .policies import POLICIES

    p = argparse.ArgumentParser(prog="magijax", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--scenes-dir", default=None, help="extra folder of scenes (also $MAGIJAX_SCENES)")

    sub.add_parser("scenes", parents=[common], help="list scenes")

    e = sub.add_parser("explore", parents=[common], help="run one exploration episode")
    e.add_argument("--scene", default="castle_60m", help="bundled name or mesh path")
    e.add_argument("--mesh", dest="scene", help="alias of --scene for a mesh path")
    e.add_argument("--policy", default="magician", choices=list(POLICIES))
    e.add_argument("--steps", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--start", type=int, default=None, help="start pose index (default: seed modulo the number of start poses)")
    e.add_argument("--compile-cache", default=None,
                   help="folder of JAX's persistent compilation cache (default $MAGIJAX_COMPILE_CACHE or "
                        "$XDG_CACHE_HOME/magijax/jax, ~/.cache/magijax/jax)")
    e.add_argument("--export", default=None, choices=["nerfstudio"], help="also write the frames for nerfstudio")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.add_argument("--out", default=None, help="output folder (default runs/SCENE_POLICY_seedS)")
    add_arguments(e)

    g = sub.add_parser("grid", parents=[common], help="run a grid of episodes in lockstep batches")
    g.add_argument("--specs", required=True, help="JSON file: a list of specs, e.g. "
                   '[{"scene": "castle_60m", "policy": "magician", "seed": 0, "n_beams": 5}]')
    g.add_argument("--steps", type=int, default=100)
    g.add_argument("--preset", default="cpu", help="size preset of specs that name none (default cpu)")
    g.add_argument("--out", default="runs/grid", help="results folder (default runs/grid)")
    from .grid import add_grid_arguments

    add_grid_arguments(g)

    c = sub.add_parser("capture", parents=[common], help="capture depth + RGB from the start poses")
    c.add_argument("--scene", default="castle_60m", help="bundled name or mesh path")
    c.add_argument("--mesh", dest="scene", help="alias of --scene for a mesh path")
    c.add_argument("--height", type=int, default=256)
    c.add_argument("--width", type=int, default=456)
    c.add_argument("--fov", type=float, default=60.0, help="vertical field of view, degrees")
    c.add_argument("--samples", type=int, default=100_000, help="true-surface samples for coverage")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", default="runs/capture")
    return p


def main(argv=None) -> int:
    from .config import use_host_devices

    import warnings

    use_host_devices()  # before JAX starts: a batch's shards run in parallel on the CPU's cores
    args = build_parser().parse_args(argv)
    plain = warnings.formatwarning
    warnings.formatwarning = lambda message, category, *rest: f"magijax: warning: {message}\n"
    try:
        if args.scenes_dir:
            import os

            os.environ["MAGIJAX_SCENES"] = args.scenes_dir  # grid workers load scenes by name too
        return {"scenes": cmd_scenes, "capture": cmd_capture, "explore": cmd_explore,
                "grid": cmd_grid}[args.command](args)
    except (FileNotFoundError, ValueError) as e:
        print(f"magijax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("magijax: interrupted" + ("" if args.command in ("grid", "scenes") else
                                        "; the output folder was left as it was"), file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = plain


if __name__ == "__main__":
    sys.exit(main())
