"""Imagined Gaussians: proxy sampling, radii, opacity from occupancy (the paper, "Imagined Gaussians").

One isotropic Gaussian per proxy point. Its radius is half the distance to the nearest other proxy (the
paper's rule), its opacity is the predicted occupancy where that exceeds 0.5 and 0 elsewhere (the authors'
code: never-seen proxies sit at exactly 0.5 and so stay transparent), and its colour is binary novelty
(1 = never observed). Transparent Gaussians stay in the arrays so every shape is static; the renderer culls
them before it expands footprints.

Building proxies and radii (`sample_proxies`, `radii_from_knn`) runs once per scene on the host with numpy
and scipy; `opacity_from_occupancy` is pure JAX because the planner recomputes it on device every step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

OCCUPIED = 0.5  # occupancy strictly above this makes a proxy an opaque Gaussian


def _static_shape(x) -> tuple[int, ...] | None:
    """The shape of an array-like field, read from its metadata (no host transfer, works on tracers), or
    None for the placeholder leaves JAX puts in pytrees (in_axes specs, ``None``) and for scalars."""
    if x is None or isinstance(x, (int, float, bool)):
        return None
    shape = getattr(x, "shape", None)
    if shape is None and isinstance(x, (list, tuple)):
        shape = np.shape(x)
    return tuple(shape) if shape is not None and len(shape) >= 1 else None


@struct.dataclass
class Gaussians:
    """Imagined Gaussians, a pytree that passes through ``jit`` and ``vmap``.

    Attributes:
      means: ``[N, 3]`` world centres, metres.
      radii: ``[N]`` isotropic standard deviations, metres (>= 0).
      opacity: ``[N]`` in [0, 1]; 0 = transparent (culled by the renderer, kept for static shapes).
      novelty: ``[N]`` in [0, 1]; 1 = never observed (the colour that is rendered).

    Leading batch axes are allowed on any field (e.g. per-beam ``novelty [B, N]``); the trailing sizes must
    agree. Constructing one from concrete arrays checks those sizes and raises ValueError on a mismatch.
    """

    means: jax.Array
    radii: jax.Array
    opacity: jax.Array
    novelty: jax.Array

    def __post_init__(self):
        # shapes only: flax rebuilds the object on every unflatten, so nothing here may touch the data
        shapes = {k: _static_shape(getattr(self, k)) for k in ("means", "radii", "opacity", "novelty")}
        if any(s is None for s in shapes.values()):
            return
        means = shapes["means"]
        if len(means) < 2 or means[-1] != 3:
            raise ValueError(f"Gaussians.means must have shape [N, 3], got {means}")
        n = means[-2]
        bad = {k: s for k, s in shapes.items() if k != "means" and s[-1:] != (n,)}
        if bad:
            raise ValueError(f"Gaussians fields radii, opacity, novelty must have shape [N] with N = {n} "
                             f"(from means {means}); got {bad}")

    @property
    def n(self) -> int:
        """Number of Gaussians N (static)."""
        return self.means.shape[-2]

    @classmethod
    def from_proxies(cls, means, occupancy=None, *, radii=None, novelty=None,
                     threshold: float = OCCUPIED) -> "Gaussians":
        """Gaussians for proxy points ``means [N, 3]`` (metres).

        Args:
          occupancy: ``[N]`` predicted occupancy in [0, 1]; opacity follows `opacity_from_occupancy`.
            None gives all-transparent Gaussians (nothing imagined yet).
          radii: ``[N]`` metres; None computes `radii_from_knn` (host, scipy).
          novelty: ``[N]``; None = all novel (ones).
        """
        means_np = np.asarray(means, np.float32)
        if means_np.ndim != 2 or means_np.shape[1] != 3:
            raise ValueError(f"proxy means must have shape [N, 3], got {means_np.shape}")
        n = means_np.shape[0]
        if n == 0:
            raise ValueError("need at least one proxy point")
        if not np.all(np.isfinite(means_np)):
            raise ValueError("proxy means contain NaN or inf")

        def vector(x, name, default):
            a = np.full(n, default, np.float32) if x is None else np.asarray(x, np.float32)
            if a.shape != (n,):
                raise ValueError(f"{name} must have shape [{n}] (one per proxy), got {a.shape}")
            return a

        r = radii_from_knn(means_np) if radii is None else vector(radii, "radii", 0.0)
        occ = vector(occupancy, "occupancy", 0.0)
        nov = vector(novelty, "novelty", 1.0)
        for name, a, lo, hi in (("radii", r, 0.0, np.inf), ("occupancy", occ, 0.0, 1.0), ("novelty", nov, 0.0, 1.0)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contain NaN or inf")
            if a.min() < lo or a.max() > hi:
                raise ValueError(f"{name} must lie in [{lo}, {hi}], got values in [{a.min():.3g}, {a.max():.3g}]")
        return cls(means=jnp.asarray(means_np), radii=jnp.asarray(r),
                   opacity=opacity_from_occupancy(jnp.asarray(occ), threshold),
                   novelty=jnp.asarray(nov))

    def with_occupancy(self, occupancy, threshold: float = OCCUPIED) -> "Gaussians":
        """The same Gaussians with opacity from a new ``occupancy [N]`` (jit-able)."""
        return self.replace(opacity=opacity_from_occupancy(occupancy, threshold))


def opacity_from_occupancy(occupancy, threshold: float = OCCUPIED) -> jax.Array:
    """Opacity ``[N]`` from occupancy ``[N]``: the occupancy where it is > ``threshold``, else 0.

    The paper's rule (only proxies with occupancy > 0.5 become Gaussians) with static shapes: excluded
    proxies keep their slot with opacity 0. Values are clipped to [0, 1]. Pure JAX.
    """
    occ = jnp.clip(jnp.asarray(occupancy, jnp.float32), 0.0, 1.0)
    return jnp.where(occ > threshold, occ, 0.0)


def sample_proxies(box_min, box_max, n: int, seed: int, inner_box=None,
                   inner_fraction: float = 0.5) -> np.ndarray:
    """``n`` proxy points ``[n, 3]`` float32 (metres), uniform in the box, seeded.

    With ``inner_box = (inner_min, inner_max)`` a share ``inner_fraction`` of the points is drawn uniformly
    inside the inner box (clipped to the outer box) and the rest in the whole box, so the inner box is
    denser (the paper samples more densely inside the exploration box). Same seed, same points.
    """
    lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"box_min and box_max must have 3 entries, got {lo.shape} and {hi.shape}")
    if not np.all(hi > lo):
        raise ValueError(f"box_max must exceed box_min on every axis, got {lo} .. {hi}")
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    n_inner = 0
    if inner_box is not None:
        if not 0.0 <= inner_fraction <= 1.0:
            raise ValueError(f"inner_fraction must lie in [0, 1], got {inner_fraction}")
        ilo = np.maximum(np.asarray(inner_box[0], np.float64), lo)
        ihi = np.minimum(np.asarray(inner_box[1], np.float64), hi)
        if ilo.shape != (3,) or not np.all(ihi > ilo):
            raise ValueError(f"inner_box must be a non-empty box inside the scene box, got {inner_box}")
        n_inner = int(round(inner_fraction * n))
    outer = rng.uniform(lo, hi, (n - n_inner, 3))
    inner = rng.uniform(ilo, ihi, (n_inner, 3)) if n_inner else np.zeros((0, 3))
    return np.concatenate([outer, inner]).astype(np.float32)


def radii_from_knn(means) -> np.ndarray:
    """Radii ``[N]`` float32 = half the distance to each point's nearest other point (exact kNN, scipy).

    The paper's rule. A single point has no neighbour and gets radius 0 (the renderer clamps the screen
    radius, so it still draws as a dot); coincident points also get 0.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(means, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"means must have shape [N, 3], got {pts.shape}")
    if len(pts) < 2:
        return np.zeros(len(pts), np.float32)
    dist, _ = cKDTree(pts).query(pts, k=2)
    return (0.5 * dist[:, 1]).astype(np.float32)


def median_proxy_radius(lo, hi, n: int, seed: int = 0) -> float:
    """The median `radii_from_knn` radius (metres) of the ``n`` proxies `sample_proxies` draws in the box
    ``lo``-``hi`` with ``seed``: the unit of the radius rules (`ExploreConfig.tolerance_radii`, ``safety_radii``)
    for code that needs the unit without an episode's proxies."""
    return float(np.median(radii_from_knn(sample_proxies(lo, hi, n, seed=seed))))
