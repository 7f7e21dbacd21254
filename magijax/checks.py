"""Checks of the inputs that cross the public API: poses and Gaussians.

Each check runs once, where a value enters (`render`, `mark_observed`, `coverage_gain`'s caller, `beam_search`,
`capture_depth`, `Gaussians.from_proxies`), and raises ValueError with one line naming the input, what is
wrong and what to pass instead. Shapes are checked always; values only on concrete arrays: inside ``jit`` /
``vmap`` the arguments are tracers, whose values the host cannot see without a callback, so a traced
program is checked where its inputs were made (the planner's poses come from an action space, its
Gaussians from `Gaussians.from_proxies` and the occupancy map).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

RIGID_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1|, elementwise: float32 poses built from angles are ~1e-7


def is_concrete(x) -> bool:
    """Whether ``x``'s values are known on the host (a numpy / Python value or a committed jax Array, not a
    tracer)."""
    return not isinstance(x, jax.core.Tracer)


def check_c2w(c2w, name: str = "c2w", batched: bool = True):
    """``c2w`` as an array of shape ``[4, 4]`` (or ``[B, 4, 4]`` when ``batched``), refused with a one-line
    ValueError when its shape is wrong or, concrete, when it is not finite or not a rigid transform (rotation
    block orthonormal with determinant +1 within `RIGID_TOLERANCE`, last row ``[0, 0, 0, 1]``)."""
    shape = tuple(getattr(c2w, "shape", np.shape(c2w)))
    if shape[-2:] != (4, 4) or len(shape) > (3 if batched else 2):
        want = "[4, 4] or [B, 4, 4]" if batched else "[4, 4]"
        raise ValueError(f"{name} must be a camera-to-world matrix of shape {want}, got shape {list(shape)}")
    if not is_concrete(c2w):
        return c2w
    m = np.asarray(c2w, np.float64).reshape(-1, 4, 4)
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} holds NaN or inf")
    r = m[:, :3, :3]
    ortho = np.abs(np.einsum("bji,bjk->bik", r, r) - np.eye(3)).max()
    det = np.abs(np.linalg.det(r) - 1.0).max()
    last = np.abs(m[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    if ortho > RIGID_TOLERANCE or det > RIGID_TOLERANCE or last > RIGID_TOLERANCE:
        raise ValueError(f"{name} is not a rigid camera-to-world transform (|R^T R - I| = {ortho:.2g}, "
                         f"|det R - 1| = {det:.2g}, last row off by {last:.2g}; tolerance {RIGID_TOLERANCE}); "
                         "build poses with camera.c2w_from_angles or look_at")
    return c2w


@jax.jit
def _stats(a):
    """(all finite, min, max) of a device array, computed on its device: three scalars cross to the host,
    not the array."""
    return jnp.all(jnp.isfinite(a)), jnp.min(a), jnp.max(a)


def check_gaussians(g, name: str = "Gaussians"):
    """``g`` unchanged, refused when (concrete) a field holds NaN / inf, a radius is negative, or an opacity
    or novelty lies outside [0, 1]."""
    fields = ("means", "radii", "opacity", "novelty")
    missing = [k for k in fields if not hasattr(g, k)]
    if missing:
        raise ValueError(f"{name} must be a magijax Gaussians (means, radii, opacity, novelty), got "
                         f"{type(g).__name__}")
    for k in fields:
        v = getattr(g, k)
        if not is_concrete(v):
            continue
        if np.size(v) == 0:
            continue
        if isinstance(v, jax.Array):  # on its device (also when a traced function closes over it)
            with jax.ensure_compile_time_eval():
                finite, lo, hi = (np.asarray(x) for x in _stats(v))
        else:
            a = np.asarray(v)
            finite, lo, hi = np.all(np.isfinite(a)), np.nanmin(a) if a.size else 0, np.nanmax(a) if a.size else 0
        if not finite:
            raise ValueError(f"{name}.{k} holds NaN or inf")
        if k == "radii" and lo < 0:
            raise ValueError(f"{name}.radii must be >= 0 metres, got a minimum of {lo:.3g}")
        if k in ("opacity", "novelty") and (lo < 0 or hi > 1):
            raise ValueError(f"{name}.{k} must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}]")
    return g
