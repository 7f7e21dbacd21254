"""Coverage gain and the novelty update."""

import jax
import jax.numpy as jnp
import numpy as np

from magijax.camera import Camera, look_at, project, world_to_camera
from magijax.gain import coverage_gain, mark_observed
from magijax.gaussians import Gaussians
from magijax.splat import NEAR, Render, render

CAM = Camera.from_fov(24, 32, 60.0)


def test_coverage_gain_formula():
    rng = np.random.default_rng(0)
    nov = rng.uniform(0, 1, (2, 24, 32))
    depth = rng.uniform(0, 8, (2, 24, 32)) * (rng.uniform(size=(2, 24, 32)) > 0.3)
    r = Render(novelty=jnp.asarray(nov, jnp.float32), alpha=jnp.zeros((2, 24, 32)),
               depth=jnp.asarray(depth, jnp.float32))
    d_th = 3.0
    expect = np.sum(np.where(depth > 0, np.minimum(1, (depth / d_th) ** 2) * nov, 0), axis=(1, 2))
    np.testing.assert_allclose(np.asarray(coverage_gain(r, d_th)), expect, rtol=1e-5)
    # a single view gives a scalar; pixels without a median depth never count, whatever their novelty
    one = Render(novelty=jnp.ones((4, 4)), alpha=jnp.ones((4, 4)), depth=jnp.zeros((4, 4)))
    assert coverage_gain(one, 1.0).shape == () and float(coverage_gain(one, 1.0)) == 0.0


def wall_scene():
    """An opaque wall of Gaussians in the plane y = 0 facing a camera at y = -6, one Gaussian hidden 1.5 m
    behind it, one on its surface in the middle, and one far off to the side (outside the image).
    160 Gaussians in all, as in tests/test_splat.py, so the renders reuse its compiled programs."""
    xs, zs = np.meshgrid(np.arange(-3.25, 3.26, 0.5), np.arange(-2.75, 2.76, 0.5))
    wall = np.stack([xs.ravel(), np.zeros(xs.size), zs.ravel()], -1)[:157]
    extra = np.array([[0.1, 1.5, 0.1],    # hidden behind the wall
                      [0.05, -0.05, 0.05],  # on the visible surface
                      [40.0, 0.0, 0.0]])   # outside the image
    means = np.concatenate([wall, extra])
    n = len(means)
    radii = np.full(n, 0.3)
    opacity = np.concatenate([np.full(len(wall), 0.95), [0.9, 0.9, 0.9]])
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(radii, jnp.float32),
                  opacity=jnp.asarray(opacity, jnp.float32), novelty=jnp.ones(n, jnp.float32))
    return g, len(wall)


def test_hidden_stays_novel_visible_is_marked():
    g, n_wall = wall_scene()
    c2w = look_at(jnp.array([0.0, -6.0, 0.0]), jnp.zeros(3))
    for mode in ("fast", "exact"):
        r = render(g, CAM, c2w, mode=mode)
        assert float(r.depth[12, 16]) > 5.0  # the wall is opaque in the middle of the image
        nov = np.asarray(mark_observed(g, CAM, c2w, r.depth, 0.3))
        hidden, surface, outside = n_wall, n_wall + 1, n_wall + 2
        assert nov[hidden] == 1.0, mode
        assert nov[surface] == 0.0, mode
        assert nov[outside] == 1.0, mode
        # wall Gaussians in the middle of the view are observed
        assert nov[:n_wall].mean() < 0.7
        # the next render of the same view gains less: what it saw is no longer novel
        g2 = g.replace(novelty=jnp.asarray(nov))
        assert float(coverage_gain(render(g2, CAM, c2w, mode=mode), 3.0)) < 0.2 * float(coverage_gain(r, 3.0))


def test_mark_observed_rule():
    """Nearest pixel, in front, inside the image, depth > 0, z <= depth + tolerance; against numpy."""
    rng = np.random.default_rng(2)
    n = 400
    c2w = look_at(jnp.array([0.0, -6.0, 1.0]), jnp.zeros(3))
    means = rng.uniform([-6, -9, -4], [6, 4, 5], (n, 3))
    novelty = rng.uniform(0, 1, n)
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.full(n, 0.1), opacity=jnp.full(n, 0.5),
                  novelty=jnp.asarray(novelty, jnp.float32))
    depth = rng.uniform(2, 9, (24, 32)) * (rng.uniform(size=(24, 32)) > 0.2)
    tol = 0.5
    out = np.asarray(jax.jit(lambda g, d: mark_observed(g, CAM, c2w, d, tol))(g, jnp.asarray(depth, jnp.float32)))
    uv, z = project(CAM, world_to_camera(c2w, g.means))
    uv, z = np.asarray(uv, np.float64), np.asarray(z, np.float64)
    expect = novelty.copy()
    for i in range(n):
        col, row = int(np.floor(uv[i, 0])), int(np.floor(uv[i, 1]))
        if z[i] > NEAR and 0 <= col < 32 and 0 <= row < 24:
            d = depth[row, col]
            if d > 0 and z[i] <= d + tol:
                expect[i] = 0.0
    np.testing.assert_allclose(out, expect.astype(np.float32))
    assert (expect == 0).sum() > 20 and (expect > 0).sum() > 20  # both outcomes are exercised
