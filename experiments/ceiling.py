"""The coverage ceiling of a scene: the coverage after a capture from *every* pose of its action space.

    python experiments/ceiling.py --scenes fzk_haus,cruiser_cg57     # test scenes from --scenes-dir
    python experiments/ceiling.py --split test                       # every scene of a split

No policy of the benchmark can cover more than this: it is the union of all the views the drone's pose grid
allows (every cell centre clear of geometry, as the start poses are, x 5 elevations x 10 azimuths), taken with the benchmark's sensor (cpu preset:
128 x 228, 60 deg, range 3 S) and scored by the benchmark's coverage metric (100k true-surface samples of
seed 0, the start-0 episodes' own; other seeds draw other samples, a difference of about 0.1 pp at 100k;
epsilon 0.0136 S). Whether a clear cell can be reached from the start is not checked, so it is an upper
bound. Writes docs/results/ceiling.json.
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
from magijax.scene import SPLITS, clear_of_geometry, load_scene
from magijax.sensor import backproject_each, capture_depth
from magijax.summary import machine, update_page

ROOT = Path(__file__).resolve().parents[1]


def all_poses(scene) -> tuple[np.ndarray, int, int]:
    """(``[P, 4, 4]`` every pose of the scene's drone grid at a cell centre the agent could stand at, cells
    kept, cells): cells at least half the ground clearance (the simulator's margin) from the surface and, for
    outdoor scenes, not enclosed by geometry (`scene.clear_of_geometry`, the test the start poses pass)."""
    space = scene_action_space(scene)
    nx, ny, nz = scene.grid_shape
    ne, na = len(ELEVATIONS_DEG), N_AZIMUTH
    idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), np.arange(ne), np.arange(na),
                               indexing="ij"), -1).reshape(-1, 5)
    c2w = np.asarray(space.c2w(space.state(idx)))
    cells = c2w[::ne * na, :3, 3].astype(np.float64)
    ok = clear_of_geometry((scene.mesh, scene.intersector, scene.kind), cells, 0.5 * scene.ground_clearance)
    return c2w[np.repeat(ok, ne * na)], int(ok.sum()), len(cells)


def ceiling(scene, chunk: int = 64) -> dict:
    cfg = PRESETS["cpu"]
    cam = Camera.from_fov(cfg.sensor_height, cfg.sensor_width, cfg.fov_y_deg)
    tracker = CoverageTracker.for_scene(scene, n=cfg.n_samples, seed=0)
    poses, kept, n_cells = all_poses(scene)
    t0 = time.perf_counter()
    for i in tqdm(range(0, len(poses), chunk), desc=scene.name, unit="chunk"):
        c2w = poses[i:i + chunk]
        tracker.update(np.concatenate(backproject_each(cam, c2w, capture_depth(scene, cam, c2w))))
    return {"scene": scene.name, "kind": scene.kind, "cells": n_cells, "cells_clear": kept, "poses": int(len(poses)),
            "ceiling": tracker.coverage,
            "seconds": round(time.perf_counter() - t0, 1)}


def table(data: dict) -> str:
    """The Markdown table of a ceiling result file's content."""
    lines = [f"Command: `{data['command']}`; machine: {data['machine']}; date {data['date']}.", "",
             "| scene | kind | grid cells clear / all | poses | coverage ceiling |", "|---|---|---|---|---|"]
    for r in data["scenes"].values():
        lines.append(f"| {r['scene']} | {r['kind']} | {r['cells_clear']} / {r['cells']} | {r['poses']} | "
                     f"{r['ceiling']:.3f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=None)
    ap.add_argument("--split", default="test", choices=tuple(SPLITS))
    ap.add_argument("--scenes-dir", default=str(ROOT.parent / "shared" / "scenes"))
    ap.add_argument("--results", default=str(ROOT / "docs" / "results" / "ceiling.json"))
    ap.add_argument("--table-only", action="store_true", help="the table of --results, run nothing")
    args = ap.parse_args()
    path = Path(args.results)
    if args.table_only:
        text = table(json.loads(path.read_text()))
        update_page(ROOT / "docs" / "benchmarks.md", "ceiling", text)
        print(text)
        return
    names = args.scenes.split(",") if args.scenes else list(SPLITS[args.split])
    old = json.loads(path.read_text())["scenes"] if path.is_file() else {}
    for n in names:
        r = ceiling(load_scene(n, args.scenes_dir))
        old[r["scene"]] = r
        print(json.dumps(r))
        data = {"command": "python experiments/ceiling.py " + shlex.join(sys.argv[1:]), "machine": machine(),
                "date": time.strftime("%Y-%m-%d"), "scenes": old}
        write_atomic(path, json.dumps(data, indent=1) + "\n")
    text = table(data)
    update_page(ROOT / "docs" / "benchmarks.md", "ceiling", text)
    print(text)


if __name__ == "__main__":
    main()
