"""What an episode leaves on disk: metrics.json, coverage.png, trajectory.png, reconstruction.ply, and
optionally a nerfstudio dataset of the frames the agent saw.

Host-side (numpy, matplotlib with the Agg backend, trimesh, Pillow from matplotlib's dependencies).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

METRICS_KEYS = ("scene", "policy", "seed", "start", "steps", "final_coverage", "auc", "coverage", "c2w",
                "gains", "refusals", "wall_s", "plan_s", "config")

# OpenCV camera (x right, y down, z forward) -> OpenGL / nerfstudio camera (x right, y up, z backward)
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_metrics(path: Path, metrics: dict) -> None:
    """metrics.json with at least the keys of `METRICS_KEYS` (lists for arrays)."""
    missing = [k for k in METRICS_KEYS if k not in metrics]
    if missing:
        raise ValueError(f"metrics for {path} lack keys {missing}")
    Path(path).write_text(json.dumps(metrics, indent=1, default=lambda o: np.asarray(o).tolist()))


def plot_coverage(path: Path, coverage, auc_value: float, title: str) -> None:
    plt = _plt()
    c = np.asarray(coverage)
    fig, ax = plt.subplots(figsize=(5, 3.4), dpi=120)
    ax.plot(np.arange(len(c)), c, color="tab:blue")
    ax.fill_between(np.arange(len(c)), c, alpha=0.15, color="tab:blue")
    ax.set(xlabel="step", ylabel="surface coverage", ylim=(0, 1), xlim=(0, max(len(c) - 1, 1)),
           title=f"{title}\nfinal {c[-1]:.3f}, AUC {auc_value:.3f}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_trajectory(path: Path, surface: np.ndarray, c2w: np.ndarray, title: str, box=None) -> None:
    """Top view: true-surface samples in grey (darker = higher), the path light to dark, the final pose as an
    arrow along its viewing direction."""
    plt = _plt()
    from matplotlib.collections import LineCollection

    surface = np.asarray(surface)
    pos = np.asarray(c2w)[:, :3, 3]
    fig, ax = plt.subplots(figsize=(5.5, 5.5), dpi=120)
    z = surface[:, 2] if len(surface) else np.zeros(1)
    ax.scatter(surface[:, 0], surface[:, 1], s=0.6, c=surface[:, 2], cmap="Greys", alpha=0.6, linewidths=0,
               vmin=z.min() - 0.6 * np.ptp(z), vmax=z.max())
    if len(pos) > 1:
        seg = np.stack([pos[:-1, :2], pos[1:, :2]], axis=1)
        lc = LineCollection(seg, cmap="viridis_r", linewidths=2.0)
        lc.set_array(np.linspace(0, 1, len(seg)))
        ax.add_collection(lc)
    ax.scatter(pos[:, 0], pos[:, 1], c=np.linspace(0, 1, len(pos)), cmap="viridis_r", s=10, zorder=3)
    ax.scatter(*pos[0, :2], marker="o", s=60, facecolors="none", edgecolors="k", zorder=4, label="start")
    fwd = np.asarray(c2w)[-1, :3, 2]
    span = float(np.ptp(surface[:, :2], axis=0).max()) if len(surface) else 1.0
    ax.arrow(*pos[-1, :2], *(0.08 * span * fwd[:2]), width=0.006 * span, color="tab:red", zorder=5)
    if box is not None:
        lo, hi = np.asarray(box)
        ax.plot([lo[0], hi[0], hi[0], lo[0], lo[0]], [lo[1], lo[1], hi[1], hi[1], lo[1]], "k--", lw=0.6,
                label="camera box")
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=title)
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_point_cloud(path: Path, points: np.ndarray) -> None:
    """A PLY point cloud; no points give a valid PLY with zero vertices."""
    import trimesh

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) == 0:  # trimesh cannot export an empty cloud
        Path(path).write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                              "property float z\nend_header\n")
        return
    trimesh.PointCloud(pts).export(str(path))


MARKER = "metrics.json"  # what every episode / capture output folder holds: a folder with it is ours to replace


def check_out(out: str | os.PathLike, flag: str = "--out", staged: bool = True) -> Path:
    """The output folder ``out`` (absolute, symlinks resolved), checked before any work: not a file, not the
    current folder or one above it, and writable. ``staged`` (an episode's or a capture's folder, replaced
    whole by `staged_folder`): an existing non-empty ``out`` must be an earlier output (it holds
    ``metrics.json``), so that replacing it never deletes files of anything else, and its parent must be
    writable (the new folder is staged beside it). Raises ValueError naming the flag and the fix."""
    out = Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise ValueError(f"{flag} {out} is a file; name a folder")
    if out == Path.cwd().resolve() or out in Path.cwd().resolve().parents:
        raise ValueError(f"{flag} {out} is the current folder or holds it; name a folder inside it")
    if staged and out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise ValueError(f"{flag} {out} holds files that are not an earlier output (no {MARKER}); it would be "
                         "replaced whole: name a new or empty folder")
    target = out.parent if staged or not out.exists() else out
    try:
        target.mkdir(parents=True, exist_ok=True)
        probe = target / f".{out.name}.probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
        if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
            raise PermissionError(f"cannot write into {out}")
    except OSError as e:
        raise ValueError(f"{flag} {out} is not writable ({e.strerror or e}"
                         f"{'; its parent folder must be writable too' if staged else ''}); choose another folder") from None
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def staged_folder(out: str | os.PathLike):
    """Yield a fresh temporary folder beside ``out``; on success it replaces ``out`` whole (the old folder,
    if any, is renamed aside first and removed after), so ``out`` never mixes files of two runs and a run
    killed while writing leaves ``out`` as it was. On an exception the temporary folder is removed; those a
    killed run left are removed by the next run. Call `check_out` first: it refuses an ``out`` holding
    anything but an earlier output."""
    out = Path(out).expanduser().resolve()
    for stale in out.parent.glob(f".{out.name}.partial-*"):  # left by a killed run
        pid = stale.name.rpartition("-")[2]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def write_nerfstudio(folder: Path, cam, c2w: np.ndarray, rgb: np.ndarray, depth: np.ndarray) -> Path:
    """A nerfstudio dataset: images/frame_XXXXX.png (shaded RGB), depth/frame_XXXXX.npy (float32 z-depth in
    millimetres, nerfstudio's default depth unit 1e-3; 0 = no hit) and transforms.json with OpenGL-convention
    camera-to-world matrices, as nerfstudio's own dataparser expects.

    Args:
      c2w: ``[T, 4, 4]`` OpenCV camera-to-world; rgb: ``[T, H, W, 3]`` in [0, 1]; depth: ``[T, H, W]`` metres.
    """
    from PIL import Image

    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    frames = []
    for t in range(len(c2w)):
        name = f"frame_{t:05d}"
        Image.fromarray((np.clip(rgb[t], 0, 1) * 255 + 0.5).astype(np.uint8)).save(folder / "images" / f"{name}.png")
        np.save(folder / "depth" / f"{name}.npy", (np.asarray(depth[t], np.float32) * 1000.0))
        frames.append({"file_path": f"images/{name}.png", "depth_file_path": f"depth/{name}.npy",
                       "transform_matrix": (np.asarray(c2w[t], np.float64) @ _CV_TO_GL).tolist()})
    transforms = {"camera_model": "OPENCV", "fl_x": float(cam.fx), "fl_y": float(cam.fy), "cx": float(cam.cx),
                  "cy": float(cam.cy), "w": int(cam.width), "h": int(cam.height),
                  "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    path = folder / "transforms.json"
    path.write_text(json.dumps(transforms, indent=1))
    return path
