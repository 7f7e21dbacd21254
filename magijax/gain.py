"""Depth-weighted coverage gain and the novelty update (DESIGN.md, "Gain and novelty").

The same `render` of a candidate view gives its gain (`coverage_gain`) and, once the view is chosen, the
Gaussians it observes (`mark_observed`). `visibility` (each Gaussian's share of its footprint that reaches
the camera) lets the closed loop fade the novelty of Gaussians a real view looked through (explore.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .camera import Camera, project, world_to_camera
from .splat import DEFAULT_MODE, NEAR, S_MIN, Render, render


def coverage_gain(r: Render, d_th) -> jax.Array:
    """Coverage gain of a rendered view (PAPER.md, supplementary Eq. coverage-gain-weight).

    ``G = sum_p [D(p) > 0] min(1, (D(p) / d_th)^2) I(p)`` with ``I = r.novelty``, ``D = r.depth`` (metres)
    and ``d_th = S / 2`` (metres, S = mean extent of the scene box). Pixels with no median depth do not
    count; near pixels are down-weighted because a close view sees little surface per pixel.

    Args:
      r: `Render` with ``novelty, depth: [..., H, W]``.
      d_th: depth threshold, metres (> 0).
    Returns: ``[...]`` float32 (a scalar for one view), in pixels of novelty.
    """
    depth = jnp.asarray(r.depth, jnp.float32)
    d_th = jnp.asarray(d_th, jnp.float32)
    w = jnp.minimum(1.0, jnp.square(depth / d_th))
    return jnp.sum(jnp.where(depth > 0, w * r.novelty, 0.0), axis=(-2, -1))


def mark_observed(g, cam: Camera, c2w, depth, tolerance, *, near: float = NEAR) -> jax.Array:
    """Novelty ``[N]`` after observing from pose ``c2w [4, 4]`` whose rendered median depth is ``depth``.

    Gaussian i, projected to its nearest pixel p_i, is observed iff it is in front of the camera
    (z_i > ``near``, the renderer's near plane), inside the image, ``depth(p_i) > 0`` and
    ``z_i <= depth(p_i) + tolerance``; observed Gaussians get novelty 0, the others keep theirs. This is
    the authors' test (``z_cam <= rendered_depth + eps``, nearest pixel, rendered depth > 0).

    Args:
      g: `Gaussians` (means ``[N, 3]`` m, novelty ``[N]``).
      depth: ``[H, W]`` median depth of ``render(g, cam, c2w)``, metres (0 = none).
      tolerance: metres (>= 0).
    """
    depth = jnp.asarray(depth, jnp.float32)
    h, w = cam.height, cam.width
    pc = world_to_camera(c2w, g.means)
    uv, z = project(cam, pc)
    in_front = z > near
    # nearest pixel: the one whose cell contains (u, v); floor of clipped values so casts stay in range
    col = jnp.floor(jnp.clip(uv[..., 0], -1.0, w)).astype(jnp.int32)
    row = jnp.floor(jnp.clip(uv[..., 1], -1.0, h)).astype(jnp.int32)
    inside = in_front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    d = depth[jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)]
    seen = inside & (d > 0) & (z <= d + jnp.asarray(tolerance, jnp.float32))
    return jnp.where(seen, 0.0, jnp.asarray(g.novelty, jnp.float32))


def visibility(g, cam: Camera, c2w, *, mode: str = DEFAULT_MODE, near: float = NEAR) -> jax.Array:
    """``[N]`` in [0, 1]: the share of each Gaussian's footprint that reaches the camera at ``c2w [4, 4]``.

    ``vis_i = sum_p T_i(p) alpha_i(p) / sum_p alpha_i(p)`` over the image's pixels, where the numerator is
    ``d/d n_i sum_p novelty(p)`` (one `render` and its VJP; the render's own transmittance) and the
    denominator is the unoccluded footprint mass, computed separably, ``o_i sum_j g(j + 0.5 - u_i) sum_k
    g(k + 0.5 - v_i)`` with ``g(d) = exp(-d^2 / (2 s_i^2))`` (the 0.99 clamp and the 1/255 cut are ignored,
    so ``vis`` errs a few percent low). A Gaussian alone in view has ``vis`` about 1, one behind an opaque
    layer about 0, one behind a layer of opacity o about 1 - o. 0 behind the camera or with opacity 0.
    """
    c2w = jnp.asarray(c2w, jnp.float32)
    nov0 = jnp.zeros_like(jnp.asarray(g.novelty, jnp.float32))
    _, pull = jax.vjp(lambda n: jnp.sum(render(g.replace(novelty=n), cam, c2w, mode=mode, near=near).novelty),
                      nov0)
    (seen_mass,) = pull(jnp.float32(1.0))
    uv, z = project(cam, world_to_camera(c2w, g.means))
    in_front = z > near
    s = jnp.maximum(cam.fx * jnp.maximum(jnp.asarray(g.radii, jnp.float32), 0.0)
                    / jnp.where(in_front, z, 1.0), S_MIN)
    cols = jnp.arange(cam.width, dtype=jnp.float32) + 0.5
    rows = jnp.arange(cam.height, dtype=jnp.float32) + 0.5
    gx = jnp.sum(jnp.exp(-jnp.square(cols[None, :] - uv[:, 0:1]) / (2.0 * jnp.square(s[:, None]))), axis=1)
    gy = jnp.sum(jnp.exp(-jnp.square(rows[None, :] - uv[:, 1:2]) / (2.0 * jnp.square(s[:, None]))), axis=1)
    mass = jnp.clip(jnp.asarray(g.opacity, jnp.float32), 0.0, 1.0) * gx * gy
    vis = jnp.where(in_front & (mass > 1e-6), seen_mass / jnp.maximum(mass, 1e-6), 0.0)
    return jnp.clip(vis, 0.0, 1.0)
