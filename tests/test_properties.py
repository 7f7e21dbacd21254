"""Property tests (hypothesis) of the renderer, the coverage gain, the novelty update and the beam search
over random Gaussians, cameras and poses, against the rendering semantics (test_splat's float64
brute-force reference), the gain's algebra, and brute-force rollouts of action sequences.

Tiny fixed shapes (12 x 16 images; 32 Gaussians, 256 in the realistic scenes; one drone grid), so each
compiled program is built once: hypothesis varies values only (seeds, scales, tolerances), derandomized.
"""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from magijax import imagine
from magijax.actions import DronePose, drone_grid
from magijax.camera import Camera, look_at
from magijax.gain import coverage_gain, mark_observed
from magijax.gaussians import Gaussians, radii_from_knn, sample_proxies
from magijax.imagine import ImagineConfig
from magijax.occupancy.mapping import init_map
from magijax.planner import beam_search
from magijax.splat import ALPHA_MIN, NEAR, render
from test_splat import reference  # the float64 rendering semantics

CAM = Camera.from_fov(12, 16, 60.0)
N = 32
D_TH = 4.0
PROPERTY = settings(max_examples=25, deadline=None, derandomize=True, database=None)
SEEDS = st.integers(0, 2**32 - 1)


def random_view(seed, radius_scale=1.0, degenerate=False):
    """(Gaussians ``[N]``, c2w ``[4, 4]``): a random pose looking near the origin and Gaussians placed in its
    camera frame: most in front (some off the image border), a few behind the camera, two just past the near
    plane (footprints up to the whole image), a pile on one spot; log-uniform radii times ``radius_scale``,
    random opacity (some exactly 1) and novelty in [0, 1] (some exactly 0 or 1). ``degenerate`` adds radius 0 and
    1e30, opacity 0 and below 1/255, and a Gaussian at the camera centre."""
    rng = np.random.default_rng(seed)
    eye = rng.uniform(-8, 8, 3)
    target = rng.normal(0, 1.5, 3)
    c2w = np.asarray(look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(target, jnp.float32)), np.float64)
    tx, ty = CAM.cx / CAM.fx, CAM.cy / CAM.fy  # half the image in camera x / z and y / z
    z = np.concatenate([rng.uniform(0.3, 12, 20), rng.uniform(-6, NEAR, 4), rng.uniform(NEAR + 0.01, 0.4, 2),
                        np.full(6, rng.uniform(1, 8))])
    x = z * tx * rng.uniform(-1.3, 1.3, N)
    y = z * ty * rng.uniform(-1.3, 1.3, N)
    x[26:], y[26:] = np.abs(z[26:]) * tx * rng.uniform(-0.5, 0.5), np.abs(z[26:]) * ty * rng.uniform(-0.5, 0.5)
    z[26:] += rng.uniform(-0.5, 0.5, 6)  # the pile: one spot on screen, overlapping depths
    means = np.stack([x, y, z], -1) @ c2w[:3, :3].T + c2w[:3, 3]
    radii = radius_scale * np.exp(rng.uniform(np.log(0.05), np.log(2.0), N))
    radii[24:26] = radius_scale * rng.uniform(0.01, 0.3, 2)
    opacity = rng.uniform(0, 1, N)
    opacity[rng.choice(N, 3, replace=False)] = 1.0
    novelty = rng.uniform(0, 1, N)
    novelty[rng.choice(N, 6, replace=False)] = rng.choice([0.0, 1.0], 6)
    if degenerate:
        radii[0], radii[1] = 0.0, 1e30
        opacity[2], opacity[3] = 0.0, 0.5 * ALPHA_MIN
        means[4] = c2w[:3, 3]
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(radii, jnp.float32),
                  opacity=jnp.asarray(opacity, jnp.float32), novelty=jnp.asarray(novelty, jnp.float32))
    return g, jnp.asarray(c2w, jnp.float32)


VIEWS = dict(seed=SEEDS, radius_scale=st.floats(0.05, 3.0), degenerate=st.booleans())


@jax.jit
def _render_both(g, c2w):
    """Both modes of one view, and their gains."""
    out = {mode: render(g, CAM, c2w, mode=mode) for mode in ("exact", "fast")}
    return out, {mode: coverage_gain(r, D_TH) for mode, r in out.items()}


@PROPERTY
@given(**VIEWS)
def test_render_is_finite_and_alpha_in_unit_interval(seed, radius_scale, degenerate):
    """Both modes: every output finite; alpha in [0, 1]; novelty >= 0; depth 0 (no median) or the depth of
    a Gaussian past the near plane."""
    g, c2w = random_view(seed, radius_scale, degenerate)
    out, _ = _render_both(g, c2w)
    z_max = float(np.max(((np.asarray(g.means) - np.asarray(c2w[:3, 3])) @ np.asarray(c2w[:3, :3]))[:, 2]))
    for mode, r in out.items():
        nov, alpha, depth = (np.asarray(a) for a in r)
        assert all(np.all(np.isfinite(a)) for a in (nov, alpha, depth)), mode
        assert alpha.min() >= 0.0 and alpha.max() <= 1.0, mode
        assert nov.min() >= 0.0, mode
        has = depth > 0
        assert np.all(depth[~has] == 0.0) and np.all(depth[has] > NEAR) and np.all(depth[has] <= z_max * 1.0001)


@PROPERTY
@given(**VIEWS)
def test_novelty_image_never_exceeds_alpha(seed, radius_scale, degenerate):
    """With every novelty in [0, 1], ``novelty(p) = sum_i T_i alpha_i n_i <= sum_i T_i alpha_i = alpha(p)``,
    pixel by pixel, in both modes (fast mode: each bin adds ``T_start (1 - e^-A) sum(a n) / A`` with
    ``sum(a n) <= A``). Tolerance 1e-5: float32 rounding of sums of at most N = 32 terms of size <= 1."""
    g, c2w = random_view(seed, radius_scale, degenerate)
    out, _ = _render_both(g, c2w)
    for mode, r in out.items():
        excess = np.asarray(r.novelty) - np.asarray(r.alpha)
        assert excess.max() <= 1e-5, (mode, excess.max())
    # all novel: the novelty image is the alpha image
    ones, _ = _render_both(g.replace(novelty=jnp.ones(N, jnp.float32)), c2w)
    for mode, r in ones.items():
        np.testing.assert_allclose(np.asarray(r.novelty), np.asarray(r.alpha), atol=1e-5, err_msg=mode)


@PROPERTY
@given(**VIEWS, clear_share=st.floats(0.0, 1.0))
def test_gain_nonnegative_and_non_increasing_as_novelty_is_cleared(seed, radius_scale, degenerate, clear_share):
    """The gain ``sum_p W(p) sum_i T_i alpha_i n_i`` has weights ``W >= 0`` that depend on depth only, and
    depth and alpha do not depend on novelty: clearing some Gaussians' novelty leaves alpha and depth
    bit for bit, lowers no pixel of the novelty image and no gain (both modes; exactly, with no tolerance:
    the same program sums smaller non-negative terms, and rounding is monotone); the gain is >= 0, linear
    (cleared + the rest = all, rtol 1e-5: float32 rounding) and 0 when nothing is novel."""
    g, c2w = random_view(seed, radius_scale, degenerate)
    clear = np.random.default_rng(seed + 1).uniform(size=N) < clear_share
    kept = jnp.where(jnp.asarray(clear), 0.0, g.novelty)
    out, gain = _render_both(g, c2w)
    out_k, gain_k = _render_both(g.replace(novelty=kept), c2w)
    out_c, gain_c = _render_both(g.replace(novelty=g.novelty - kept), c2w)
    _, gain_0 = _render_both(g.replace(novelty=jnp.zeros(N, jnp.float32)), c2w)
    for mode in out:
        np.testing.assert_array_equal(out_k[mode].alpha, out[mode].alpha)
        np.testing.assert_array_equal(out_k[mode].depth, out[mode].depth)
        assert np.all(np.asarray(out_k[mode].novelty) <= np.asarray(out[mode].novelty)), mode
        full, part, rest = float(gain[mode]), float(gain_k[mode]), float(gain_c[mode])
        assert 0.0 <= part <= full, (mode, part, full)
        assert rest >= 0.0 and float(gain_0[mode]) == 0.0
        np.testing.assert_allclose(part + rest, full, rtol=1e-5, atol=1e-5, err_msg=mode)


_MARK = jax.jit(lambda g, c2w, depth, tol: mark_observed(g, CAM, c2w, depth, tol))


@PROPERTY
@given(**VIEWS, tolerance=st.floats(0.0, 2.0))
def test_mark_observed_only_clears_novelty(seed, radius_scale, degenerate, tolerance):
    """`mark_observed` from the view's own rendered depth (both modes), the way the planner and the closed
    loop use it: every Gaussian's novelty either stays exactly as it was or becomes 0 (never higher, never
    anything else), only Gaussians in front of the camera are cleared, a second marking with the same depth
    clears nothing more, and the view gains no more after its own update than before."""
    g, c2w = random_view(seed, radius_scale, degenerate)
    out, gain = _render_both(g, c2w)
    before = np.asarray(g.novelty)
    z = ((np.asarray(g.means, np.float64) - np.asarray(c2w[:3, 3], np.float64))
         @ np.asarray(c2w[:3, :3], np.float64))[:, 2]
    for mode, r in out.items():
        nov = np.asarray(_MARK(g, c2w, r.depth, jnp.float32(tolerance)))
        assert nov.shape == (N,) and nov.dtype == np.float32
        assert np.all((nov == before) | (nov == 0.0)), mode
        assert np.all(z[(nov == 0.0) & (before > 0)] > NEAR - 1e-6), mode
        marked = g.replace(novelty=jnp.asarray(nov))
        np.testing.assert_array_equal(_MARK(marked, c2w, r.depth, jnp.float32(tolerance)), nov)
        _, gain_after = _render_both(marked, c2w)
        assert float(gain_after[mode]) <= float(gain[mode]), mode


_OBSERVE_CFG = ImagineConfig()  # the project's rules: marks against rendered and sensor depth, fades
_OBSERVE = jax.jit(lambda g, b, c2w, depth, tol: imagine.observe(_OBSERVE_CFG, g, b, CAM, c2w, depth, tol, 30.0))
_BOX = np.array([[-10.0, -10.0, -10.0], [10.0, 10.0, 10.0]])


@PROPERTY
@given(**VIEWS, tolerance=st.floats(0.0, 2.0), sensor_share=st.floats(0.0, 1.0))
def test_observe_only_lowers_novelty_and_keeps_the_rest(seed, radius_scale, degenerate, tolerance, sensor_share):
    """`imagine.observe` (a real view, the project's default rules) returns the same means, radii and
    opacity bit for bit, novelty in [0, n_i] for every Gaussian (marking only clears, fading multiplies by
    ``1 - visibility`` in [0, 1]) and 0 wherever `mark_observed` with the rendered depth clears it; the
    sensor depth is random (a share of the pixels hit, 0 elsewhere)."""
    g, c2w = random_view(seed, radius_scale, degenerate)
    rng = np.random.default_rng(seed + 2)
    sensor = rng.uniform(0.5, 12, CAM.shape) * (rng.uniform(size=CAM.shape) < sensor_share)
    belief = imagine.init_belief(_OBSERVE_CFG, init_map(64, 4, N, _BOX, points_per_view=16))
    new, _ = _OBSERVE(g, belief, c2w, jnp.asarray(sensor, jnp.float32), jnp.float32(tolerance))
    for field in ("means", "radii", "opacity"):
        np.testing.assert_array_equal(getattr(new, field), getattr(g, field), err_msg=field)
    nov, before = np.asarray(new.novelty), np.asarray(g.novelty)
    assert np.all(nov >= 0.0) and np.all(nov <= before), (nov - before).max()
    by_render = np.asarray(_MARK(g, c2w, render(g, CAM, c2w).depth, jnp.float32(tolerance)))
    assert np.all(nov[by_render == 0.0] == 0.0)


@PROPERTY
@given(**VIEWS, uniform_novelty=st.floats(0.0, 1.0))
def test_exact_matches_the_reference_and_fast_is_exact_where_it_claims(seed, radius_scale, degenerate,
                                                                      uniform_novelty):
    """Random clutter. DESIGN.md: exact agrees with the float64 reference to 1e-4 on novelty and alpha; its
    median depth is the reference's (rtol 1e-5: float32 z) wherever the reference's transmittance never comes
    within 1e-4 of 0.5. splat.py: fast's transmittance is exact, so its alpha is within the same 1e-4 of the
    reference (2e-4 of exact) and it has a median depth on the same pixels; its novelty is exact wherever the
    Gaussians one depth bin puts on a pixel share one novelty, so with one novelty for all it is within 1e-4.

    The mean-absolute-error bound of fast's novelty is not asserted here: two Gaussians covering the whole
    image a fraction of a percent apart in depth share a depth bin at any bin count, and a 12 x 16 image
    averages over nothing else (see the realistic-scene test below)."""
    g, c2w = random_view(seed, radius_scale, degenerate)
    out, _ = _render_both(g, c2w)
    nov, alpha, depth, margin = reference(g, CAM, c2w)
    exact, fast = out["exact"], out["fast"]
    np.testing.assert_allclose(exact.novelty, nov, atol=1e-4, rtol=0)
    np.testing.assert_allclose(exact.alpha, alpha, atol=1e-4, rtol=0)
    clear = margin > 1e-4
    np.testing.assert_allclose(np.asarray(exact.depth)[clear], depth[clear], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fast.alpha, alpha, atol=1e-4, rtol=0)
    np.testing.assert_allclose(fast.alpha, exact.alpha, atol=2e-4, rtol=0)
    np.testing.assert_array_equal((np.asarray(fast.depth) > 0)[clear], (depth > 0)[clear])
    same, _ = _render_both(g.replace(novelty=jnp.full(N, uniform_novelty, jnp.float32)), c2w)
    for mode, r in same.items():
        np.testing.assert_allclose(r.novelty, uniform_novelty * alpha, atol=1e-4, rtol=0, err_msg=mode)


N_SCENE = 256


def realistic_view(seed):
    """(Gaussians ``[N_SCENE]``, c2w) of an imagined map like the planner's: proxies uniform in a box with
    kNN radii, opaque (occupancy 0.6-1) in a ground slab and a random block, transparent elsewhere, novelty 0
    on one side of a random plane (observed) and 1 on the other; a random pose 7-11 m away looking at it."""
    rng = np.random.default_rng(seed)
    proxies = sample_proxies([-4, -4, 0], [4, 4, 4], N_SCENE, seed)
    p = proxies.astype(np.float64)
    centre, half = rng.uniform([-2, -2, 0.5], [2, 2, 2.5]), rng.uniform(0.5, 1.5, 3)
    inside = (p[:, 2] < rng.uniform(0.3, 1.0)) | np.all(np.abs(p - centre) < half, axis=1)
    normal = rng.normal(size=3)
    novelty = (p @ normal > rng.uniform(-2, 2) * np.linalg.norm(normal)).astype(np.float32)
    g = Gaussians.from_proxies(proxies, np.where(inside, rng.uniform(0.6, 1.0, N_SCENE), 0.3),
                               radii=radii_from_knn(proxies), novelty=novelty)
    az, el, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.05, 0.8), rng.uniform(7, 11)
    eye = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]) * dist + [0, 0, 1.5]
    return g, look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(rng.uniform(-1, 1, 3) + [0, 0, 1.5], jnp.float32))


@PROPERTY
@given(seed=SEEDS)
def test_exact_and_fast_agree_on_realistic_scenes(seed):
    """DESIGN.md's fast-mode bound, on the realistic scenes it is stated for: fast's novelty has mean
    absolute error <= 0.02 against the float64 reference, hence <= 0.02 + 1e-4 against exact (itself within
    1e-4); alpha as above. (The 2% gain bound is a typical error, not a per-view one: docs/renderer.md
    measures a worst view of 2.2%, so it is not asserted per example.)"""
    g, c2w = realistic_view(seed)
    out, _ = _render_both(g, c2w)
    nov, alpha, _, _ = reference(g, CAM, c2w)
    exact, fast = out["exact"], out["fast"]
    assert alpha.max() > 0.5  # the view sees the map
    np.testing.assert_allclose(exact.novelty, nov, atol=1e-4, rtol=0)
    np.testing.assert_allclose(exact.alpha, alpha, atol=1e-4, rtol=0)
    np.testing.assert_allclose(fast.alpha, alpha, atol=1e-4, rtol=0)
    assert np.abs(np.asarray(fast.novelty) - nov).mean() <= 0.02
    assert np.abs(np.asarray(fast.novelty) - np.asarray(exact.novelty)).mean() <= 0.02 + 1e-4


# ------------------------------------------------------------------------------------------ beam search

SPACE = drone_grid([-6.0, -6.0, 0.0], [6.0, 6.0, 4.0], shape=(3, 3, 2))
A = SPACE.n_actions
HORIZON = 2
WIDE = A ** (HORIZON - 1)  # n_beams >= A^(horizon - 1): exhaustive search (DESIGN.md)
TOL = 0.5
SEQS = np.array(list(itertools.product(range(A), repeat=HORIZON)), np.int32)


def random_problem(seed):
    """(Gaussians ``[N]``, start index ``[5]``): a random blob inside the camera box, random opacity and
    novelty, and a random start pose of the grid."""
    rng = np.random.default_rng(seed)
    means = rng.uniform([-4.0, -4.0, 0.0], [4.0, 4.0, 3.5], (N, 3))
    novelty = np.where(rng.uniform(size=N) < 0.3, rng.uniform(0, 1, N), rng.uniform(size=N) < 0.7)
    g = Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(rng.uniform(0.3, 0.9, N), jnp.float32),
                  opacity=jnp.asarray(rng.uniform(0.2, 1.0, N), jnp.float32),
                  novelty=jnp.asarray(novelty, jnp.float32))
    start = np.array([rng.integers(0, 3), rng.integers(0, 3), rng.integers(0, 2), rng.integers(0, 5),
                      rng.integers(0, 10)], np.int32)
    return g, start


@jax.jit
def _rollouts(g, start_index, seqs):
    """Brute force over action sequences ``seqs [S, T]`` under the planner's objective, one move at a time
    with the public functions (step, render, gain, mark_observed). Returns value ``[S]`` (-inf when a move
    is illegal; safety radius 0, so legality is `space.step`'s) and the gain of each move ``[S, T]``."""
    def run(seq):
        def step(carry, a):
            state, nov, value = carry
            nxt, ok = SPACE.step(state, a)
            c2w = SPACE.c2w(nxt)
            gn = g.replace(novelty=nov)
            r = render(gn, CAM, c2w)
            gain = coverage_gain(r, D_TH)
            value = jnp.where(ok, value + gain, -jnp.inf)
            return (nxt, mark_observed(gn, CAM, c2w, r.depth, TOL), value), gain
        (_, _, value), gains = jax.lax.scan(step, (DronePose(index=start_index), g.novelty, jnp.float32(0.0)), seq)
        return value, gains
    return jax.vmap(run)(seqs)


@functools.lru_cache(maxsize=None)
def _plans(seed):
    """Beam searches of one random problem for N_b in (1, 3, WIDE) and horizon in (1, 2), all masked runs of
    one executable (static max_beams = WIDE, max_horizon = 2)."""
    g, start = random_problem(seed)
    out = {}
    for nb, nh in itertools.product((1, 3, WIDE), (1, HORIZON)):
        out[nb, nh] = beam_search(g, CAM, SPACE.state(start), SPACE, nb, nh, d_th=D_TH, tolerance=TOL,
                                  safety_radius=0.0, max_beams=WIDE, max_horizon=HORIZON)
    return g, start, out


@settings(max_examples=8, deadline=None, derandomize=True, database=None)
@given(seed=SEEDS)
def test_beam_search_dominates_greedy(seed):
    """On tiny problems (10 actions, horizon 2), against brute force over all 100 action sequences:

    - N_b = 1, horizon 1 is greedy next-best-view: its value is the best legal single move's gain;
    - N_b = A^(horizon - 1) = 10 is exhaustive search (DESIGN.md): its value is the best sequence's, so it
      is >= greedy's (N_b = 1, the same horizon) and >= every narrower beam's;
    - at horizon 2 every N_b >= 1 is >= greedy: the first step keeps greedy's first move (the top-1 is in
      the top-N_b, same tie rule) and the second keeps the best expansion of all kept beams;
    - each plan's actions, replayed move by move, give its value (the same objective);
    - with rotations always legal (safety radius 0) and gains >= 0, a longer horizon never lowers the value.

    From horizon 3 on, a beam wider than 1 but narrower than A^(horizon - 1) is not guaranteed to beat
    greedy (it may drop greedy's 2-step prefix for prefixes of higher value with poorer continuations).
    rtol 1e-5: the planner's view cache computes a gain as <novelty, d gain / d novelty>, the brute force
    renders it (float32 rounding, as in tests/test_planner.py)."""
    g, start, plans = _plans(seed)
    values, gains = (np.asarray(x) for x in _rollouts(g, jnp.asarray(start), jnp.asarray(SEQS)))
    first = SEQS[:, 1] == 0  # rows (a, 0): the first move's legality and gain for every a
    legal_first = np.asarray(SPACE.successors(SPACE.state(start))[1])
    one = np.where(legal_first, gains[first, 0], -np.inf)
    assert legal_first.sum() >= 2 and np.max(values) > 0
    np.testing.assert_allclose(float(plans[1, 1].value), np.max(one), rtol=1e-5)
    wide = float(plans[WIDE, HORIZON].value)
    np.testing.assert_allclose(wide, np.max(values), rtol=1e-5)
    greedy = float(plans[1, HORIZON].value)
    for nb in (1, 3):
        assert greedy * (1 - 1e-6) <= float(plans[nb, HORIZON].value) <= wide * (1 + 1e-5), nb
    for (nb, nh), plan in plans.items():
        assert int(plan.n_steps) == nh
        acts = np.asarray(plan.actions)
        if nh == HORIZON:
            replay = values[int(np.flatnonzero((SEQS == acts).all(1))[0])]
        else:
            replay = one[acts[0]]
        np.testing.assert_allclose(float(plan.value), replay, rtol=1e-5, atol=1e-5, err_msg=str((nb, nh)))
        if nh == HORIZON:
            assert float(plan.value) >= float(plans[nb, 1].value) * (1 - 1e-6), nb
