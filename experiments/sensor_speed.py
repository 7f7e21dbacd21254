"""Depth-sensor throughput: rays per second of `capture_depth` (embree first hit + float64 plane depth).

    python experiments/sensor_speed.py [--scene bullring_arena] [--height 256] [--width 456]

Prints one row per batch size (poses per ray-cast call): best of `--repeats` wall times. The baseline row is
trimesh's own `intersects_location` (embree hit + its plane intersection) on the same rays, measured in the
same run.
"""

import argparse
import os
import platform
import time

import jax
import numpy as np

from magijax import Camera, capture_depth, load_scene
from magijax.actions import scene_action_space
from magijax.camera import look_at
from magijax.metrics import surface_samples


def best_time(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="bullring_arena")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=456)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    scene = load_scene(args.scene)
    cam = Camera.from_fov(args.height, args.width, 60.0)
    # 20 seeded poses at random grid cells, each looking at a random true-surface point, so rays hit
    rng = np.random.default_rng(0)
    idx = np.stack([rng.integers(0, n, 20) for n in scene.grid_shape] + [np.zeros(20, int)] * 2, 1)
    targets = surface_samples(scene, 20, seed=1)
    space = scene_action_space(scene)
    poses = np.asarray(jax.vmap(look_at)(space.position(space.state(idx)), targets))
    print(f"scene {scene.name} ({len(scene.mesh.faces)} faces), image {args.height} x {args.width}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    print(f"{'poses/call':>10s} {'rays':>9s} {'hit %':>6s} {'ms/call':>9s} {'Mrays/s':>8s}")
    rays_per_view = args.height * args.width
    for b in (1, 5, 20):
        ms = best_time(lambda: capture_depth(scene, cam, poses[:b]), args.repeats)
        hit = (capture_depth(scene, cam, poses[:b]) > 0).mean()
        print(f"{b:10d} {b * rays_per_view:9d} {100 * hit:6.1f} {1e3 * ms:9.1f} {b * rays_per_view / ms / 1e6:8.2f}")
    dirs = np.asarray(cam.pixel_directions(), np.float64).reshape(-1, 3) @ poses[0, :3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    org = np.repeat(poses[:1, :3, 3], len(dirs), 0)
    ms = best_time(lambda: scene.intersector.intersects_location(org, dirs, multiple_hits=False), args.repeats)
    print(f"baseline trimesh intersects_location, 1 pose: {1e3 * ms:.1f} ms, {rays_per_view / ms / 1e6:.2f} Mrays/s")


if __name__ == "__main__":
    main()
