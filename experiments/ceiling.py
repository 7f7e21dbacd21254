"""The coverage ceiling of a scene: the coverage after a capture from *every* pose of its action space.

    python experiments/ceiling.py --scenes fzk_haus,cruiser_cg57     # test scenes from --scenes-dir
    python experiments/ceiling.py --split test                       # every scene of a split

No policy of the benchmark can cover more than this: it is the union of all the views the drone's pose grid
allows (every cell centre clear of geometry, as the start poses are, x 5 elevations x 10 azimuths), taken with the benchmark's sensor (cpu preset:
128 x 228, 60 deg, range 3 S) and scored by the benchmark's coverage metric (100k true-surface samples of
seed 0, the start-0 episodes' own; other seeds draw other samples, a difference of about 0.1 pp at 100k;
epsilon 0.0136 S). Whether a clear cell can be reached from the start is not checked, so it is an upper
bound. Writes docs/results/ceiling.json.

    python experiments/ceiling.py --scenes vizdoom_my_way_home --starts 0,1,2 --results F

With ``--starts`` the ceiling of each start counts only the cells the drone can reach from it: a breadth-
first search over the grid's position moves (+-x, +-y, +-z) that the simulator allows (`sensor.
segment_hits_mesh` with the episode's margin, half the ground clearance: the rule by which `explore`
refuses a move), from the start's cell; every pose (5 elevations x 10 azimuths) of a reachable cell counts.
It is the most any policy can cover from that start, whatever its number of steps. ``--safety``: a move
must also keep the planner's safety radius (`ExploreConfig.safety_radii` median proxy radii, the episode's
proxies) from the mesh along its segment, which the planner asks of its imagined map: about the most a
policy can cover from the start without grazing walls (the planner tests proxies, not the mesh, so an
episode may pass a little closer). With ``--starts`` the coverage samples are the episode's own (seed =
start).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from magijax.actions import ELEVATIONS_DEG, N_AZIMUTH, scene_action_space
from magijax.camera import Camera
from magijax.config import PRESETS
from magijax.grid import write_atomic
from magijax.metrics import CoverageTracker
from magijax.scene import SPLITS, clear_of_geometry, load_scene, segment_clearance
from magijax.sensor import backproject_each, capture_depth, segment_hits_mesh
from magijax.summary import machine, update_page

ROOT = Path(__file__).resolve().parents[1]


def poses_of_cells(scene, cells: np.ndarray) -> np.ndarray:
    """``[P, 4, 4]`` every pose (5 elevations x 10 azimuths) of the drone grid's cells where ``cells``
    (``[nx * ny * nz]`` bool, in the grid's index order) holds."""
    space = scene_action_space(scene)
    nx, ny, nz = scene.grid_shape
    ne, na = len(ELEVATIONS_DEG), N_AZIMUTH
    idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), np.arange(ne), np.arange(na),
                               indexing="ij"), -1).reshape(-1, 5)
    idx = idx[np.repeat(np.asarray(cells, bool), ne * na)]
    return np.asarray(space.c2w(space.state(idx)))


def all_poses(scene) -> tuple[np.ndarray, int, int]:
    """(``[P, 4, 4]`` every pose of the scene's drone grid at a cell centre the agent could stand at, cells
    kept, cells): cells at least half the ground clearance (the simulator's margin) from the surface and, for
    outdoor scenes, not enclosed by geometry (`scene.clear_of_geometry`, the test the start poses pass)."""
    nx, ny, nz = scene.grid_shape
    ijk = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    cells = scene_action_space(scene).cell_centres(ijk)
    ok = clear_of_geometry((scene.mesh, scene.intersector, scene.kind), cells, 0.5 * scene.ground_clearance)
    return poses_of_cells(scene, ok), int(ok.sum()), len(cells)


def safety_radius(scene, seed: int = 0) -> float:
    """The planner's safety radius of an episode with ``seed`` at the cpu preset (`explore.safety_radius`)."""
    from magijax.explore import safety_radius as radius_rule
    from magijax.gaussians import median_proxy_radius

    cfg = PRESETS["cpu"]
    return radius_rule(cfg, scene, median_proxy_radius(scene.scene_box[0], scene.scene_box[1], cfg.n_proxies, seed))


def reachable_cells(scene, start: int, clearance: float = 0.0) -> np.ndarray:
    """``[nx, ny, nz]`` bool: the cells the drone reaches from start pose ``start`` by moves the simulator
    allows (module docstring); the start's own cell included. ``clearance > 0``: a move must also keep that
    distance from the mesh along its segment ahead of the start (`scene.segment_clearance`, within its
    sample spacing; the simulator tests the ray ahead only, so it lets a move graze a wall)."""
    centre = scene_action_space(scene).cell_centres
    shape = tuple(int(n) for n in scene.grid_shape)
    seen = np.zeros(shape, bool)
    first = np.asarray(scene.start_indices[start][:3], np.int64)
    seen[tuple(first)] = True
    front = first[None]
    steps = np.concatenate([np.eye(3, dtype=np.int64), -np.eye(3, dtype=np.int64)])
    margin = 0.5 * scene.ground_clearance  # explore's simulator margin
    while len(front):
        src = np.repeat(front, len(steps), 0)
        dst = src + np.tile(steps, (len(front), 1))
        inside = np.all((dst >= 0) & (dst < np.asarray(shape)), 1)
        src, dst = src[inside], dst[inside]
        new = ~seen[tuple(dst.T)]
        src, dst = src[new], dst[new]
        if not len(dst):
            break
        a, b = centre(src), centre(dst)
        ok = ~np.asarray(segment_hits_mesh(scene, a, b, margin), bool)
        if clearance > 0:
            ok &= segment_clearance(scene.mesh, a, b)[0] >= clearance
        dst = np.unique(dst[ok], axis=0)
        seen[tuple(dst.T)] = True
        front = dst
    return seen


def ceiling(scene, chunk: int = 64, start: int | None = None, safety: bool = False) -> dict:
    cfg = PRESETS["cpu"]
    cam = Camera.from_fov(cfg.sensor_height, cfg.sensor_width, cfg.fov_y_deg)
    # the coverage samples of the benchmark's episode (seed = start), seed 0's for the whole grid
    tracker = CoverageTracker.for_scene(scene, n=cfg.n_samples, seed=0 if start is None else start)
    poses, kept, n_cells = all_poses(scene)
    extra = {}
    if start is not None:  # only the cells reachable from the start, every pose of each
        clearance = safety_radius(scene, seed=start) if safety else 0.0  # the benchmark's seed = start
        reach = reachable_cells(scene, start, clearance).reshape(-1)
        poses = poses_of_cells(scene, reach)
        extra = {"start": int(start), "cells_reachable": int(reach.sum()), "clearance": round(clearance, 4)}
    t0 = time.perf_counter()
    for i in tqdm(range(0, len(poses), chunk), desc=scene.name, unit="chunk"):
        c2w = poses[i:i + chunk]
        tracker.update(np.concatenate(backproject_each(cam, c2w, capture_depth(scene, cam, c2w))))
    return {"scene": scene.name, "kind": scene.kind, "cells": n_cells, "cells_clear": kept, "poses": int(len(poses)),
            "ceiling": tracker.coverage, **extra,
            "seconds": round(time.perf_counter() - t0, 1)}


def table(data: dict) -> str:
    """The Markdown table of a ceiling result file's content."""
    lines = [f"Command: `{data['command']}`; machine: {data['machine']}; date {data['date']}.", ""]
    rows = list(data["scenes"].values())
    if any("start" in r for r in rows):
        lines += ["| scene | kind | start | clearance (m) | grid cells reachable / clear / all | poses | "
                  "coverage ceiling from the start |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['scene']} | {r['kind']} | {r['start']} | {r.get('clearance', 0.0):.2f} | "
                  f"{r['cells_reachable']} / {r['cells_clear']} / {r['cells']} | {r['poses']} | {r['ceiling']:.3f} |"
                  for r in rows]
        return "\n".join(lines)
    lines += ["| scene | kind | grid cells clear / all | poses | coverage ceiling |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['kind']} | {r['cells_clear']} / {r['cells']} | {r['poses']} | "
                     f"{r['ceiling']:.3f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=None)
    ap.add_argument("--split", default="test", choices=tuple(SPLITS))
    ap.add_argument("--scenes-dir", default=str(ROOT.parent / "shared" / "scenes"))
    ap.add_argument("--results", default=str(ROOT / "docs" / "results" / "ceiling.json"))
    ap.add_argument("--starts", default=None,
                    help="comma-separated start indices: the ceiling from each, over the cells it can reach")
    ap.add_argument("--safety", action="store_true",
                    help="with --starts: a move must also keep the planner's safety radius from the mesh")
    ap.add_argument("--table-only", action="store_true", help="the table of --results, run nothing")
    args = ap.parse_args()
    path = Path(args.results)
    default_file = path.resolve() == (ROOT / "docs" / "results" / "ceiling.json").resolve()
    if args.safety and args.starts is None:
        ap.error("--safety needs --starts")
    if args.starts is not None and default_file:
        ap.error("--starts needs its own --results file (docs/results/ceiling.json holds the whole-grid ceilings)")
    if args.table_only:
        text = table(json.loads(path.read_text()))
        if default_file:
            update_page(ROOT / "docs" / "benchmarks.md", "ceiling", text)
        print(text)
        return
    names = args.scenes.split(",") if args.scenes else list(SPLITS[args.split])
    starts = [None] if args.starts is None else [int(k) for k in args.starts.split(",")]
    old = json.loads(path.read_text())["scenes"] if path.is_file() else {}
    for n in names:
        scene = load_scene(n, args.scenes_dir)
        for k in starts:
            if k is not None and not 0 <= k < len(scene.start_indices):
                raise SystemExit(f"{scene.name} has starts 0-{len(scene.start_indices) - 1}, not {k}")
            r = ceiling(scene, start=k, safety=args.safety)
            old[r["scene"] if k is None else f"{r['scene']}:{k}"] = r
            print(json.dumps(r))
            data = {"command": "python experiments/ceiling.py " + shlex.join(sys.argv[1:]), "machine": machine(),
                    "date": time.strftime("%Y-%m-%d"), "scenes": old}
            write_atomic(path, json.dumps(data, indent=1) + "\n")
    text = table(data)
    if default_file:
        update_page(ROOT / "docs" / "benchmarks.md", "ceiling", text)
    print(text)


if __name__ == "__main__":
    main()
