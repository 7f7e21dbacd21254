"""Depth-weighted coverage gain and the novelty update (docs/renderer.md).

The same `render` of a candidate view gives its gain (`coverage_gain`) and, once the view is chosen, the
Gaussians it observes (`mark_observed`). `visibility` (each Gaussian's share of its footprint that reaches
the camera) lets the closed loop fade the novelty of Gaussians a real view looked through (imagine.py).

Both the gain and the rendered novelty image are linear in the Gaussians' novelty, so what one Gaussian
contributes to a weighted pixel sum of the novelty image, ``d/d n_i sum_p W(p) novelty(p)``, does not
depend on the novelty itself: `novelty_contribution` computes it (one render and its VJP) and is the one
implementation behind the planner's view cache (`gain_contribution`, W = the gain's pixel weights) and
`visibility` (W = 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .camera import NEAR, Camera, nearest_pixel, project, world_to_camera
from .checks import check_c2w, check_gaussians
from .splat import DEFAULT_MODE, S_MIN, Render, render


def coverage_gain(r: Render, d_th) -> jax.Array:
    """Coverage gain of a rendered view (the paper, supplementary Eq. coverage-gain-weight).

    ``G = sum_p [D(p) > 0] min(1, (D(p) / d_th)^2) I(p)`` with ``I = r.novelty``, ``D = r.depth`` (metres)
    and ``d_th = S / 2`` (metres, S = mean extent of the scene box). Pixels with no median depth do not
    count; near pixels are down-weighted because a close view sees little surface per pixel.

    Args:
      r: `Render` with ``novelty, depth: [..., H, W]``.
      d_th: depth threshold, metres (> 0).
    Returns: ``[...]`` float32 (a scalar for one view), in pixels of novelty.
    """
    return jnp.sum(gain_weights(r.depth, d_th) * r.novelty, axis=(-2, -1))


def gain_weights(depth, d_th) -> jax.Array:
    """``[..., H, W]`` the coverage gain's pixel weights ``[D(p) > 0] min(1, (D(p) / d_th)^2)``, so that
    ``coverage_gain(r, d_th) = sum_p gain_weights(r.depth, d_th)(p) r.novelty(p)``."""
    depth = jnp.asarray(depth, jnp.float32)
    w = jnp.minimum(1.0, jnp.square(depth / jnp.asarray(d_th, jnp.float32)))
    return jnp.where(depth > 0, w, 0.0)


def novelty_contribution(g, cam: Camera, c2w, pixel_weights, *, mode: str = DEFAULT_MODE, near: float = NEAR,
                         **render_options) -> tuple[jax.Array, Render]:
    """(``contrib [N]``, the `Render` of view ``c2w [4, 4]``): ``contrib_i = d/d n_i sum_p W(p) novelty(p)``
    with ``W = pixel_weights(render) [H, W]``, from one render and its VJP.

    ``novelty(p) = sum_i T_i(p) alpha_i(p) n_i`` is linear in the novelty ``n`` and the weights may depend
    on the render's depth and alpha only (which do not depend on ``n``), so ``contrib_i = sum_p W(p) T_i(p)
    alpha_i(p)`` and ``sum_p W(p) novelty(p) = <n, contrib>`` for any novelty.
    """
    c2w = jnp.asarray(c2w, jnp.float32)
    r, pull = jax.vjp(lambda n: render(g.replace(novelty=n), cam, c2w, mode=mode, near=near, **render_options),
                      jnp.asarray(g.novelty, jnp.float32))
    w = jnp.asarray(pixel_weights(r), jnp.float32)
    (contrib,) = pull(Render(novelty=w, alpha=jnp.zeros_like(r.alpha), depth=jnp.zeros_like(r.depth)))
    return contrib, r


def gain_contribution(g, cam: Camera, c2w, d_th, *, mode: str = DEFAULT_MODE, near: float = NEAR,
                      **render_options) -> tuple[jax.Array, Render]:
    """(``d coverage_gain / d novelty [N]``, the `Render`) of view ``c2w``: the gain of that view for any
    novelty ``n`` is ``<n, contrib>`` (the planner's view cache)."""
    return novelty_contribution(g, cam, c2w, lambda r: gain_weights(r.depth, d_th), mode=mode, near=near,
                                **render_options)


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
    check_c2w(c2w, "mark_observed's c2w", batched=False)
    check_gaussians(g, "mark_observed's Gaussians")
    depth = jnp.asarray(depth, jnp.float32)
    row, col, z, inside = nearest_pixel(cam, c2w, g.means, near)
    d = depth[row, col]
    seen = inside & (d > 0) & (z <= d + jnp.asarray(tolerance, jnp.float32))
    return jnp.where(seen, 0.0, jnp.asarray(g.novelty, jnp.float32))


def visibility(g, cam: Camera, c2w, *, mode: str = DEFAULT_MODE, near: float = NEAR) -> jax.Array:
    """``[N]`` in [0, 1]: the share of each Gaussian's footprint that reaches the camera at ``c2w [4, 4]``
    (`observe_view` without the render)."""
    return observe_view(g, cam, c2w, mode=mode, near=near)[1]


def observe_view(g, cam: Camera, c2w, *, mode: str = DEFAULT_MODE, near: float = NEAR) -> tuple[Render, jax.Array]:
    """(the `Render` of view ``c2w [4, 4]``, visibility ``[N]`` in [0, 1]), from one render.

    ``vis_i = sum_p T_i(p) alpha_i(p) / sum_p alpha_i(p)`` over the image's pixels, where the numerator is
    ``d/d n_i sum_p novelty(p)`` (`novelty_contribution` with W = 1: the render's own transmittance) and
    the denominator is the unoccluded footprint mass, computed separably, ``o_i sum_j g(j + 0.5 - u_i)
    sum_k g(k + 0.5 - v_i)`` with ``g(d) = exp(-d^2 / (2 s_i^2))`` (the 0.99 clamp and the 1/255 cut are
    ignored, so ``vis`` errs a few percent low). A Gaussian alone in view has ``vis`` about 1, one behind an
    opaque layer about 0, one behind a layer of opacity o about 1 - o. 0 behind the camera or with
    opacity 0.
    """
    c2w = jnp.asarray(c2w, jnp.float32)
    seen_mass, r = novelty_contribution(g, cam, c2w, lambda r: jnp.ones_like(r.novelty), mode=mode, near=near)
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
    return r, jnp.clip(vis, 0.0, 1.0)
