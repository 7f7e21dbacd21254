"""Depth-weighted coverage gain and the novelty update (docs/renderer.md).

The same `render` of a candidate view gives its gain (`coverage_gain`) and, once the view is chosen, the
Gaussians it observes (`mark_observed`). `visibility` (each Gaussian's share of its footprint that reaches
the camera) lets the closed loop fade the novelty of Gaussians a real view looked through (imagine.py).

Both the gain and the rendered novelty image are linear in the Gaussians' novelty, so what one Gaussian
contributes to a weighted pixel sum of the novelty image, ``d/d n_i sum_p W(p) novelty(p)``, does not
depend on the novelty itself: `novelty_contribution` computes it (one forward pass of the renderer,
`splat.render_contributions`) and is the one implementation behind the planner's view cache
(`gain_contribution`, W = the gain's pixel weights) and `visibility` (W = 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .camera import NEAR, Camera, nearest_pixel
from .checks import check_c2w, check_gaussians
from .splat import DEFAULT_MODE, Render, render_contributions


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


def novelty_contribution(g, cam: Camera, c2w, pixel_weights, weight_args=None, *, mode: str = DEFAULT_MODE,
                         near: float = NEAR, **render_options) -> tuple[jax.Array, Render]:
    """(``contrib [N]``, the `Render` of view ``c2w [4, 4]``): ``contrib_i = d/d n_i sum_p W(p) novelty(p)``
    with ``W = pixel_weights(render, weight_args) [H, W]``, from one forward pass of the renderer
    (`splat.render_contributions`; ``pixel_weights`` must be a hashable, module-level function).

    ``novelty(p) = sum_i T_i(p) alpha_i(p) n_i`` is linear in the novelty ``n`` and the weights may depend
    on the render's depth and alpha only (which do not depend on ``n``), so ``contrib_i = sum_p W(p) T_i(p)
    alpha_i(p)`` and ``sum_p W(p) novelty(p) = <n, contrib>`` for any novelty. In fast mode the returned
    render's novelty image is 0 (not computed); its alpha and depth are `render`'s.
    """
    out = render_contributions(g, cam, jnp.asarray(c2w, jnp.float32), pixel_weights, weight_args, mode=mode,
                               near=near, footprint=False, **render_options)
    return out.weighted, out.render


def _gain_pixel_weights(r: Render, d_th) -> jax.Array:
    return gain_weights(r.depth, d_th)


def _unit_pixel_weights(r: Render, _) -> jax.Array:
    return jnp.ones_like(r.alpha)


def gain_contribution(g, cam: Camera, c2w, d_th, *, mode: str = DEFAULT_MODE, near: float = NEAR,
                      **render_options) -> tuple[jax.Array, Render]:
    """(``d coverage_gain / d novelty [N]``, the `Render`) of view ``c2w``: the gain of that view for any
    novelty ``n`` is ``<n, contrib>`` (the planner's view cache)."""
    return novelty_contribution(g, cam, c2w, _gain_pixel_weights, jnp.asarray(d_th, jnp.float32), mode=mode,
                                near=near, **render_options)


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
    d, z, inside = _depth_at(g, cam, c2w, depth, near)
    seen = inside & (d > 0) & (z <= d + jnp.asarray(tolerance, jnp.float32))
    return jnp.where(seen, 0.0, jnp.asarray(g.novelty, jnp.float32))


def _depth_at(g, cam: Camera, c2w, depth, near: float):
    """(depth at each Gaussian's nearest pixel, its z-depth, inside the view): `mark_observed`'s test."""
    depth = jnp.asarray(depth, jnp.float32)
    row, col, z, inside = nearest_pixel(cam, c2w, g.means, near)
    return depth.reshape(-1)[row * cam.width + col], z, inside  # a flat gather (2D gathers are slower on a CPU)


def hidden_from(g, cam: Camera, c2w, depth, tolerance, max_range, *, near: float = NEAR) -> jax.Array:
    """``[N]`` bool: the Gaussians a depth sensor at ``c2w`` could not have seen, given its ``depth [H, W]``
    (metres, 0 = no hit within ``max_range``): inside the view, at their nearest pixel deeper than the
    sensed surface + ``tolerance``, or deeper than ``max_range`` where the pixel has no hit. Gaussians
    outside the view are not hidden (the view says nothing of them)."""
    d, z, inside = _depth_at(g, cam, c2w, depth, near)
    limit = jnp.where(d > 0, d + jnp.asarray(tolerance, jnp.float32), jnp.asarray(max_range, jnp.float32))
    return inside & (z > limit)


def visibility(g, cam: Camera, c2w, *, mode: str = DEFAULT_MODE, near: float = NEAR) -> jax.Array:
    """``[N]`` in [0, 1]: the share of each Gaussian's footprint that reaches the camera at ``c2w [4, 4]``
    (`observe_view` without the render)."""
    return observe_view(g, cam, c2w, mode=mode, near=near)[1]


def observe_view(g, cam: Camera, c2w, *, mode: str = DEFAULT_MODE, near: float = NEAR) -> tuple[Render, jax.Array]:
    """(the `Render` of view ``c2w [4, 4]``, visibility ``[N]`` in [0, 1]), from one forward pass.

    ``vis_i = sum_p T_i(p) alpha_i(p) / sum_p alpha_i(p)`` over the image's pixels: the numerator is
    ``d/d n_i sum_p novelty(p)`` (`novelty_contribution` with W = 1: the render's own transmittance), the
    denominator the Gaussian's unoccluded footprint mass (the 0.99 clip and the 1/255 cut applied), both
    from the same cells (`splat.render_contributions`). A Gaussian alone in view has ``vis`` 1, one behind
    an opaque layer about 0, one behind a layer of opacity o about 1 - o; 0 off-screen, behind the camera
    or with opacity 0. In fast mode the render's novelty image is 0 (not computed).
    """
    out = render_contributions(g, cam, jnp.asarray(c2w, jnp.float32), _unit_pixel_weights, None, mode=mode,
                               near=near)
    vis = jnp.where(out.footprint > 1e-6, out.weighted / jnp.maximum(out.footprint, 1e-6), 0.0)
    return out.render, jnp.clip(vis, 0.0, 1.0)
