"""Coverage gain and the novelty update."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from magijax.camera import Camera, look_at, project, world_to_camera
from magijax.gain import coverage_gain, gain_contribution, gain_weights, hidden_from, mark_observed, visibility
from magijax.gaussians import Gaussians
from magijax import splat
from magijax.gain import _gain_pixel_weights
from magijax.splat import NEAR, Render, render, render_contributions, render_stats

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


def test_hidden_from_rule():
    """Hidden = inside the view and, at the nearest pixel, deeper than the sensed depth + tolerance, or
    than the range where the pixel has no hit; against numpy, with every case exercised."""
    rng = np.random.default_rng(3)
    n = 500
    c2w = look_at(jnp.array([0.0, -6.0, 1.0]), jnp.zeros(3))
    means = rng.uniform([-6, -9, -4], [6, 14, 5], (n, 3))
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.full(n, 0.1), opacity=jnp.full(n, 0.5),
                  novelty=jnp.ones(n))
    depth = rng.uniform(2, 9, (24, 32)) * (rng.uniform(size=(24, 32)) > 0.3)
    tol, rng_m = 0.5, 12.0
    out = np.asarray(jax.jit(lambda g, d: hidden_from(g, CAM, c2w, d, tol, rng_m))(g, jnp.asarray(depth, jnp.float32)))
    uv, z = project(CAM, world_to_camera(c2w, g.means))
    uv, z = np.asarray(uv, np.float64), np.asarray(z, np.float64)
    expect = np.zeros(n, bool)
    kinds = set()
    for i in range(n):
        col, row = int(np.floor(uv[i, 0])), int(np.floor(uv[i, 1]))
        if z[i] > NEAR and 0 <= col < 32 and 0 <= row < 24:
            d = depth[row, col]
            expect[i] = z[i] > (d + tol if d > 0 else rng_m)
            kinds.add((d > 0, bool(expect[i])))
    np.testing.assert_array_equal(out, expect)
    assert kinds == {(True, True), (True, False), (False, True), (False, False)}


def _brute_weights(means, radii, opacity, cam, c2w):
    """float64 ``[N, H, W]`` T_i(p) alpha_i(p) and alpha_i(p), with DESIGN's alpha (0.99 clamp, 1/255 cut)
    and front-to-back compositing by z (all Gaussians in front of the camera)."""
    pc = np.asarray(world_to_camera(c2w, jnp.asarray(means)), np.float64)
    z = pc[:, 2]
    u = cam.fx * pc[:, 0] / z + cam.cx
    v = cam.fy * pc[:, 1] / z + cam.cy
    s = np.maximum(cam.fx * radii / z, 0.3)
    jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d2 = (jj[None] - u[:, None, None]) ** 2 + (ii[None] - v[:, None, None]) ** 2
    a = np.minimum(0.99, opacity[:, None, None] * np.exp(-d2 / (2 * s[:, None, None] ** 2)))
    a = np.where(a >= 1 / 255, a, 0.0)
    t = np.ones((cam.height, cam.width))
    ta = np.zeros_like(a)
    for i in np.argsort(z):
        ta[i] = t * a[i]
        t = t * (1 - a[i])
    return ta, a


def test_gain_contribution_against_brute_force_and_the_gain_itself():
    """``d gain / d novelty`` of a view: the float64 sum_p W(p) T_i(p) alpha_i(p) with the gain's pixel
    weights (exact mode, from the rendered depth), and for any novelty <n, contrib> is the rendered gain."""
    rng = np.random.default_rng(5)
    n = 150
    means = np.stack([rng.uniform(-2, 2, n), rng.uniform(3, 9, n), rng.uniform(-1.5, 1.5, n)], -1)
    radii, opacity = rng.uniform(0.2, 0.6, n), rng.uniform(0.1, 1.0, n)
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(radii, jnp.float32),
                  opacity=jnp.asarray(opacity, jnp.float32), novelty=jnp.ones(n, jnp.float32))
    c2w = look_at(jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    d_th = 4.0
    contrib, r = jax.jit(lambda g, c: gain_contribution(g, CAM, c, d_th, mode="exact"))(g, c2w)
    ta, _ = _brute_weights(means, radii, opacity, CAM, c2w)
    w = np.asarray(gain_weights(r.depth, d_th), np.float64)
    want = np.sum(ta * w[None], axis=(1, 2))
    assert (want > 1.0).sum() > 20 and (want < 1e-3).sum() > 5  # some contribute, some are hidden
    np.testing.assert_allclose(contrib, want, rtol=1e-3, atol=2e-3)
    for seed in range(3):
        nov = jnp.asarray(np.random.default_rng(seed).uniform(0, 1, n), jnp.float32)
        gain = coverage_gain(render(g.replace(novelty=nov), CAM, c2w, mode="exact"), d_th)
        np.testing.assert_allclose(float(jnp.dot(nov, contrib)), float(gain), rtol=1e-5)


def test_contributions_equal_the_vjp_of_the_render_and_the_footprint_the_float64_alpha_sum():
    """`splat.render_contributions` (one forward pass, a second pass over the cells) against the VJP of
    `render` in novelty with the gain's pixel weights, in both modes, one view at a time and vmapped over
    poses (the CPU lanes and the plain-vmap path of accelerators); its footprint against the float64 sum of
    each Gaussian's alpha over the image."""
    rng = np.random.default_rng(11)
    n = 150
    means = np.stack([rng.uniform(-2, 2, n), rng.uniform(3, 9, n), rng.uniform(-1.5, 1.5, n)], -1)
    radii, opacity = rng.uniform(0.05, 0.6, n), rng.uniform(0.0, 1.0, n)
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(radii, jnp.float32),
                  opacity=jnp.asarray(opacity, jnp.float32), novelty=jnp.asarray(rng.uniform(0, 1, n), jnp.float32))
    eyes = [[0.0, 0.0, 0.0], [1.5, 1.0, 0.5], [-1.0, 2.0, -0.5]]
    c2w = jnp.stack([look_at(jnp.asarray(e, jnp.float32), jnp.array([0.0, 6.0, 0.0])) for e in eyes])
    d_th = 4.0
    for mode in ("fast", "exact"):
        one = jax.jit(lambda c: render_contributions(g, CAM, c, _gain_pixel_weights, jnp.float32(d_th), mode=mode))
        batched_runs = []
        if mode == "fast":  # the batching rules are shared by both modes: checked once
            batched_runs.append(jax.jit(jax.vmap(lambda c: render_contributions(
                g, CAM, c, _gain_pixel_weights, jnp.float32(d_th), mode=mode)))(c2w))
            cfg = splat._Config(mode, NEAR, None, None, splat.DEFAULT_BINS, cpu_map=False)
            batched_runs.append(jax.jit(jax.vmap(lambda c: splat._contributor(cfg, _gain_pixel_weights)(
                g, CAM, c, jnp.float32(d_th))))(c2w))
        for i in range(len(eyes)):
            out = one(c2w[i])
            r, pull = jax.vjp(lambda nov: render(g.replace(novelty=nov), CAM, c2w[i], mode=mode), g.novelty)
            w = gain_weights(r.depth, d_th)
            (want,) = pull(Render(novelty=w, alpha=jnp.zeros_like(w), depth=jnp.zeros_like(w)))
            assert float(jnp.max(want)) > 1.0  # the view sees some of them
            np.testing.assert_allclose(out.weighted, want, rtol=1e-5, atol=1e-4)
            np.testing.assert_array_equal(out.render.depth, r.depth)
            np.testing.assert_array_equal(out.render.alpha, r.alpha)
            _, a = _brute_weights(means, radii, opacity, CAM, c2w[i])
            np.testing.assert_allclose(out.footprint, a.sum(axis=(1, 2)), rtol=1e-4, atol=1e-4)
            for batched in batched_runs:
                np.testing.assert_allclose(batched.weighted[i], out.weighted, rtol=1e-6, atol=1e-5)
                np.testing.assert_allclose(batched.footprint[i], out.footprint, rtol=1e-6, atol=1e-5)


def _brute_visibility(means, radii, opacity, cam, c2w):
    """float64: per Gaussian, sum_p T_i(p) alpha_i(p) / sum_p alpha_i(p) (`_brute_weights`)."""
    ta, a = _brute_weights(means, radii, opacity, cam, c2w)
    mass = np.sum(a, axis=(1, 2))
    return np.where(mass > 0, np.sum(ta, axis=(1, 2)) / np.maximum(mass, 1e-300), 0.0)


def test_visibility_against_brute_force():
    """Random clutter and a front / back pair on one line of sight: exact mode within 1e-5 of float64
    compositing (numerator and denominator come from the same cells as the reference's); `fast`, whose
    depth bins reorder close Gaussians: mean error < 0.01, max 0.15; a Gaussian behind an opaque one of
    the same screen size is about half visible (the front footprint is a Gaussian profile)."""
    rng = np.random.default_rng(3)
    n = 200  # random clutter at distinct depths in front of a camera at the origin looking along +y
    means = np.stack([rng.uniform(-2, 2, n), rng.uniform(3, 9, n), rng.uniform(-1.5, 1.5, n)], -1)
    radii, opacity = rng.uniform(0.2, 0.6, n), rng.uniform(0.1, 1.0, n)
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(radii, jnp.float32),
                  opacity=jnp.asarray(opacity, jnp.float32), novelty=jnp.ones(n, jnp.float32))
    c2w = look_at(jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    want = _brute_visibility(means, radii, opacity, CAM, c2w)
    assert want.min() < 0.2 and want.max() > 0.95  # some hidden, some in plain view
    for mode in ("exact", "fast"):
        vis = np.asarray(jax.jit(lambda g, c: visibility(g, CAM, c, mode=mode))(g, c2w))
        if mode == "exact":
            np.testing.assert_allclose(vis, want, atol=1e-5)
        else:  # depth bins may reorder close Gaussians: a few differ more, the mean error stays small
            np.testing.assert_allclose(vis, want, atol=0.15)
            assert np.abs(vis - want).mean() < 0.01
    # two Gaussians on one line of sight: the back one behind an opacity-0.99 front one
    cam = Camera.from_fov(24, 40, 60.0)
    c2w = look_at(jnp.array([0.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    m2 = np.array([[0.0, 5.0, 0.0], [0.0, 8.0, 0.0], [2.0, 6.0, 0.5]])
    r2 = np.array([0.6, 0.96, 0.3])
    for o in (0.3, 0.99):
        op = np.array([o, 0.8, 0.6])
        g2 = Gaussians.from_proxies(m2.astype(np.float32), op.astype(np.float32), radii=r2.astype(np.float32))
        g2 = g2.replace(opacity=jnp.asarray(op, jnp.float32))
        vis = np.asarray(visibility(g2, cam, c2w, mode="exact"))
        np.testing.assert_allclose(vis, _brute_visibility(m2, r2, op, cam, c2w), atol=1e-5)


_MARK = jax.jit(lambda g, c2w, depth, tol: mark_observed(g, CAM, c2w, depth, tol))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), tolerance=st.floats(0.0, 3.0), hit_share=st.floats(0.0, 1.0))
def test_mark_observed_only_clears_novelty(seed, tolerance, hit_share):
    """Property: for random Gaussians, poses and depth maps, `mark_observed` sets some novelties to 0 and
    leaves every other one exactly as it was (it never raises novelty or changes it otherwise), and a
    larger tolerance never marks fewer Gaussians."""
    rng = np.random.default_rng(seed)
    n = 96
    g = Gaussians(means=jnp.asarray(rng.uniform(-6, 6, (n, 3)), jnp.float32), radii=jnp.full((n,), 0.3),
                  opacity=jnp.full((n,), 0.7), novelty=jnp.asarray(rng.uniform(0, 1, n), jnp.float32))
    pos = rng.uniform(-8, 8, 3)
    c2w = look_at(jnp.asarray(pos, jnp.float32), jnp.asarray(pos + rng.normal(size=3) + 1e-3, jnp.float32))
    depth = rng.uniform(0.0, 12.0, (CAM.height, CAM.width)) * (rng.uniform(size=(CAM.height, CAM.width)) < hit_share)
    depth = jnp.asarray(depth, jnp.float32)
    nov, before = np.asarray(_MARK(g, c2w, depth, jnp.float32(tolerance))), np.asarray(g.novelty)
    assert np.all((nov == before) | (nov == 0.0))
    more = np.asarray(_MARK(g, c2w, depth, jnp.float32(tolerance + 1.0)))
    assert np.all(more[nov == 0.0] == 0.0)


def test_contributions_without_the_footprint_read_kept_cells_and_give_the_same_weights(monkeypatch):
    """`render_contributions(footprint=False)` (the planner's call): the render keeps the cells of its first
    `splat.FAST_KEEP` chunks and the second pass reads them instead of recomputing them; the weights are the
    ones with the footprint (every chunk recomputed) bit for bit, with and without ``only_novel``, vmapped
    over poses (the CPU lanes; the plain vmap of accelerators, which keeps none, within float32 rounding),
    and the footprint is 0. Views of several chunks, with FAST_KEEP at its default and at 2 (kept chunks,
    then recomputed ones)."""
    rng = np.random.default_rng(5)
    n = 1500
    means = np.stack([rng.uniform(-3, 3, n), rng.uniform(3, 9, n), rng.uniform(-2, 2, n)], -1)
    novelty = np.where(rng.uniform(size=n) < 0.3, 0.0, rng.uniform(0.2, 1, n))
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(rng.uniform(0.2, 0.8, n), jnp.float32),
                  opacity=jnp.asarray(rng.uniform(0.3, 1.0, n), jnp.float32), novelty=jnp.asarray(novelty, jnp.float32))
    c2w = jnp.stack([look_at(jnp.asarray(e, jnp.float32), jnp.array([0.0, 6.0, 0.0]))
                     for e in ([0.0, 0.0, 0.0], [1.0, 0.5, -0.5])])
    cap = 400 * CAM.height * CAM.width
    assert int(render_stats(g, CAM, c2w[0], max_fragments=cap).kept_blocks) > 3 * splat.FAST_CHUNK

    def run(only_novel, footprint, cpu_map=True):
        cfg = splat._Config("fast", NEAR, None, cap, splat.DEFAULT_BINS, cpu_map=cpu_map, only_novel=only_novel,
                            footprint=footprint)
        return jax.jit(jax.vmap(lambda c: splat._contributor(cfg, _gain_pixel_weights)(g, CAM, c,
                                                                                     jnp.float32(4.0))))(c2w)

    for only_novel in (False, True):
        want = run(only_novel, True)  # every chunk recomputed, whatever FAST_KEEP is
        assert np.asarray(want.footprint).any()
        np.testing.assert_allclose(run(only_novel, False, cpu_map=False).weighted, want.weighted, rtol=1e-6,
                                   atol=1e-5)  # the plain vmap keeps no cells
        for keep in (splat.FAST_KEEP, 2):
            monkeypatch.setattr(splat, "FAST_KEEP", keep)
            splat._contributor.cache_clear()  # the jitted programs read FAST_KEEP when traced
            got = run(only_novel, False)
            np.testing.assert_array_equal(got.weighted, want.weighted)
            np.testing.assert_array_equal(got.render.depth, want.render.depth)
            assert not np.asarray(got.footprint).any()
            monkeypatch.undo()
    splat._contributor.cache_clear()


def test_only_novel_contributions_are_the_full_ones_for_novel_gaussians_and_zero_for_the_rest():
    """`render_contributions(only_novel=True)` (the planner's view cache): the chunks of cells without a
    Gaussian of novelty > 0 are skipped, and the novel Gaussians' contributions and footprints are the full
    pass's bit for bit (the others 0), in both modes, with a view of many chunks whose last Gaussians (as the
    surface Gaussians of an episode), a run of whole chunks in the middle (a skipped chunk before needed
    ones: the owners must carry over it) and a random third of the rest are at novelty 0."""
    rng = np.random.default_rng(5)
    n = 1500
    means = np.stack([rng.uniform(-3, 3, n), rng.uniform(3, 9, n), rng.uniform(-2, 2, n)], -1)
    i = np.arange(n)
    novelty = np.where((i >= 1200) | ((i >= 450) & (i < 900)) | (rng.uniform(size=n) < 0.3), 0.0,
                       rng.uniform(0.2, 1, n))
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(rng.uniform(0.2, 0.8, n), jnp.float32),
                  opacity=jnp.asarray(rng.uniform(0.3, 1.0, n), jnp.float32), novelty=jnp.asarray(novelty, jnp.float32))
    c2w = look_at(jnp.zeros(3, jnp.float32), jnp.array([0.0, 6.0, 0.0]))
    cap = 400 * CAM.height * CAM.width
    for mode, chunk in (("fast", splat.FAST_CHUNK), ("exact", splat.EXACT_CHUNK)):
        full, part = (jax.jit(lambda c, o=o: render_contributions(g, CAM, c, _gain_pixel_weights, jnp.float32(4.0),
                                                                  mode=mode, max_fragments=cap, only_novel=o))(c2w)
                      for o in (False, True))
        blocks = int(render_stats(g, CAM, c2w, max_fragments=cap).kept_blocks)
        assert blocks > 3 * chunk  # several chunks, the last ones surface-like
        novel = novelty > 0
        for a, b in ((full.weighted, part.weighted), (full.footprint, part.footprint)):
            np.testing.assert_array_equal(np.asarray(b)[novel], np.asarray(a)[novel])
            assert not np.asarray(b)[~novel].any() and np.asarray(a)[~novel].any()
        np.testing.assert_array_equal(part.render.depth, full.render.depth)
