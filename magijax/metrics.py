"""Surface coverage of the true mesh, AUC, and MP3D-style completeness.

Coverage follows the Macarons code (the paper): ``n`` area-weighted samples of the true surface inside the
scene box; a sample is covered once any reconstructed (back-projected depth) point lies within ``epsilon``
of it. The default ``epsilon = COVERAGE_EPS_FRACTION x S``: Macarons uses 0.1 scene unit on scenes whose
mean box extent is about 7.3 units (its colosseum settings), i.e. 0.0136 S; the same fraction keeps the
metric scale-free on our metre-scale scenes (castle_60m: S = 50 m, epsilon = 0.68 m).

Host-side numpy + scipy (cKDTree).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .scene import Scene

COVERAGE_EPS_FRACTION = 0.0136
DEFAULT_N_SAMPLES = 100_000


def surface_samples(scene: Scene, n: int = DEFAULT_N_SAMPLES, seed: int = 0) -> np.ndarray:
    """``[n, 3]`` float64 area-weighted samples of the true surface inside ``scene.scene_box``.

    Faces entirely outside the box get no weight; faces crossing it are sampled and clipped by rejection,
    so density stays uniform over the part of the surface inside the box.
    """
    if n <= 0:
        raise ValueError(f"number of surface samples must be positive, got {n}")
    mesh = scene.mesh
    lo, hi = scene.scene_box
    tri = mesh.triangles
    touches = np.all(tri.max(axis=1) >= lo, axis=1) & np.all(tri.min(axis=1) <= hi, axis=1)
    weight = mesh.area_faces * touches
    if weight.sum() <= 0:
        raise ValueError(f"scene {scene.name}: no surface inside the scene box {scene.scene_box.tolist()}")
    rng = np.random.default_rng(seed)
    out, have = [], 0
    for _ in range(100):
        batch = max(2 * (n - have), 1024)
        pts, _ = trimesh.sample.sample_surface(mesh, batch, face_weight=weight, seed=rng)
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
        out.append(pts)
        have += len(pts)
        if have >= n:
            break
    pts = np.concatenate(out)
    if len(pts) < n:
        raise ValueError(f"scene {scene.name}: could not draw {n} surface samples inside the scene box")
    return pts[:n]


def default_epsilon(scene: Scene) -> float:
    return COVERAGE_EPS_FRACTION * scene.scale


@dataclasses.dataclass
class CoverageTracker:
    """Which true-surface samples have been observed so far.

    ``covered`` only ever grows (coverage is monotone). ``update(points)`` takes the world points of one
    or more new depth maps and returns the coverage after them.
    """

    samples: np.ndarray  # [n, 3]
    epsilon: float
    covered: np.ndarray = None  # [n] bool

    def __post_init__(self):
        self.samples = np.asarray(self.samples, np.float64)
        if self.samples.ndim != 2 or self.samples.shape[1] != 3 or len(self.samples) == 0:
            raise ValueError(f"samples must be [n, 3] with n > 0, got {self.samples.shape}")
        if not self.epsilon > 0:
            raise ValueError(f"epsilon must be positive, got {self.epsilon}")
        if self.covered is None:
            self.covered = np.zeros(len(self.samples), bool)

    @classmethod
    def for_scene(cls, scene: Scene, n: int = DEFAULT_N_SAMPLES, epsilon: float | None = None,
                  seed: int = 0) -> "CoverageTracker":
        return cls(surface_samples(scene, n, seed), default_epsilon(scene) if epsilon is None else epsilon)

    @property
    def coverage(self) -> float:
        return float(self.covered.mean())

    def update(self, points) -> float:
        """Mark samples within epsilon of any of ``points: [M, 3]``; return the coverage."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        points = points[np.all(np.isfinite(points), axis=1)]
        todo = np.flatnonzero(~self.covered)
        if len(points) and len(todo):
            dist, _ = cKDTree(points).query(self.samples[todo], k=1, distance_upper_bound=self.epsilon)
            self.covered[todo[dist <= self.epsilon]] = True
        return self.coverage


def coverage_of(samples, points, epsilon: float) -> float:
    """Coverage of ``samples`` by a whole reconstruction ``points`` at once."""
    tracker = CoverageTracker(samples, epsilon)
    return tracker.update(points)


def auc(coverage) -> float:
    """Area under the coverage-vs-step curve, normalised to [0, 1].

    ``coverage: [T + 1]`` with ``coverage[t]`` the coverage after t steps (``coverage[0]`` before or right
    after the first capture, as the caller defines); trapezoid rule with unit steps, divided by T.
    """
    c = np.asarray(coverage, np.float64)
    if c.ndim != 1 or len(c) < 2:
        raise ValueError(f"AUC needs a 1-D coverage curve with at least 2 values, got shape {c.shape}")
    return float(np.sum(0.5 * (c[1:] + c[:-1])) / (len(c) - 1))


COMP_EXACT_M = 1.0    # completeness: nearest distances are exact up to this many metres ...
COMP_COARSE_M = 0.05  # ... and within half this voxel's diagonal beyond


def completeness(samples, points, threshold: float = 0.05) -> tuple[float, float]:
    """MP3D-style completeness of a reconstruction.

    Returns (Comp.(%) = percent of true-surface samples within ``threshold`` metres of ``points``,
    Comp.(cm) = mean distance in centimetres from the samples to their nearest reconstructed point; exact for
    samples within ``COMP_EXACT_M`` of it, within 4.3 cm beyond).
    """
    samples = np.asarray(samples, np.float64)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return 0.0, float("inf")
    # exact nearest distances up to COMP_EXACT_M; an unbounded exact query of samples far from a dense cloud
    # visits most of the tree (minutes for a few million points), so the farther samples use one point per
    # COMP_COARSE_M voxel, within sqrt(3) / 2 COMP_COARSE_M (4.3 cm) of every point: their distances (over a
    # metre) are off by at most that much; Comp.(%) is exact
    dist, _ = cKDTree(points).query(samples, k=1, distance_upper_bound=max(COMP_EXACT_M, threshold))
    far = ~np.isfinite(dist)
    if far.any():
        _, first = np.unique(np.floor(points / COMP_COARSE_M).astype(np.int64), axis=0, return_index=True)
        dist[far] = cKDTree(points[first]).query(samples[far], k=1)[0]
    return float(100.0 * np.mean(dist <= threshold)), float(100.0 * dist.mean())
