"""The renderer against a float64 brute-force reference (dense per-pixel arrays over all Gaussians, no
window, loops over Gaussians in depth order), written here and nowhere else."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magijax import splat
from magijax.camera import Camera, look_at
from magijax.gain import coverage_gain
from magijax.gaussians import Gaussians, radii_from_knn, sample_proxies
from magijax.splat import DEFAULT_MODE, NEAR, S_MIN, Render, default_capacity, render, render_stats

CAM = Camera.from_fov(24, 32, 60.0)
EYE = np.array([0.0, -8.0, 1.0])
C2W = np.asarray(look_at(jnp.asarray(EYE, jnp.float32), jnp.zeros(3, jnp.float32)))


def reference(g, cam, c2w, near=NEAR, s_min=S_MIN, cut=None):
    """float64 rendering semantics (docs/renderer.md). Returns novelty, alpha, depth [H, W] and, per pixel, how close the
    transmittance came to 0.5 at any Gaussian (small = the median depth is ambiguous).

    ``cut``: optional {i: bool [H, W]} of the cells where Gaussian i is not below 1/255, to freeze the
    cut while differentiating by finite differences (the cut itself has no derivative)."""
    means = np.asarray(g.means, np.float64)
    c2w = np.asarray(c2w, np.float64)
    pc = (means - c2w[:3, 3]) @ c2w[:3, :3]
    x, y, z = pc.T
    fx, fy, cx, cy = (float(v) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
    pu, pv = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    t = np.ones(pu.shape)
    nov, depth = np.zeros(pu.shape), np.zeros(pu.shape)
    margin = np.full(pu.shape, np.inf)
    radii, opacity, novelty = (np.asarray(a, np.float64) for a in (g.radii, g.opacity, g.novelty))
    for i in np.argsort(z, kind="stable"):
        if z[i] <= near:
            continue
        u, v = fx * x[i] / z[i] + cx, fy * y[i] / z[i] + cy
        s = max(fx * max(radii[i], 0.0) / z[i], s_min)
        a = np.minimum(0.99, np.clip(opacity[i], 0, 1) * np.exp(-((pu - u) ** 2 + (pv - v) ** 2) / (2 * s * s)))
        a[(a < 1 / 255) if cut is None else ~cut[i]] = 0.0
        nov += t * a * novelty[i]
        t_new = t * (1 - a)
        depth[(t > 0.5) & (t_new <= 0.5)] = z[i]
        margin = np.where(a > 0, np.minimum(margin, np.abs(t_new - 0.5)), margin)
        t = t_new
    return nov, 1 - t, depth, margin


def gaussians(means, radii, opacity, novelty):
    return Gaussians(means=jnp.asarray(means, jnp.float32), radii=jnp.asarray(radii, jnp.float32),
                     opacity=jnp.asarray(opacity, jnp.float32), novelty=jnp.asarray(novelty, jnp.float32))


def random_scene(seed, n=160):
    """Gaussians in front of the camera (some huge on screen, some under the radius clamp), behind it, on
    the image border and piled up in one spot; random opacity (a few exactly 1 or below 1/255) and novelty."""
    rng = np.random.default_rng(seed)
    fwd = -EYE / np.linalg.norm(EYE)  # the camera looks at the origin
    k = n // 4
    front = rng.uniform([-3, -3, -2], [3, 3, 3], (k, 3))
    behind = EYE - fwd * rng.uniform(0.5, 4, (k // 4, 1)) + rng.normal(0, 1, (k // 4, 3))
    pile = rng.normal(0, 0.3, (k, 3)) + np.array([0.5, 0.0, 0.5])
    # on the frustum's edges: at depth d the image half-width is d * tan(half fov) in camera x
    d = rng.uniform(2, 10, n - 2 * k - k // 4)
    cam_pts = np.stack([rng.choice([-1, 1], d.shape) * d * CAM.cx / CAM.fx * rng.uniform(0.9, 1.1, d.shape),
                        rng.uniform(-1, 1, d.shape) * d * CAM.cy / CAM.fy, d], -1)
    edge = cam_pts @ C2W[:3, :3].T + C2W[:3, 3]
    means = np.concatenate([front, behind, pile, edge])
    radii = np.exp(rng.uniform(np.log(0.01), np.log(0.8), n))
    # a few close to the camera with footprints far wider than any fixed window would be
    means[:6] = EYE + fwd * rng.uniform(1.0, 2.5, (6, 1)) + rng.normal(0, 0.3, (6, 3))
    radii[:6] = rng.uniform(0.3, 0.8, 6)
    opacity = rng.uniform(0, 1, n)
    opacity[rng.choice(n, 8, replace=False)] = 1.0
    opacity[rng.choice(n, 4, replace=False)] = 0.003
    return gaussians(means, radii, opacity, rng.uniform(0, 1, n))


def stack(scenes):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scenes)


def take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


SCENES = [random_scene(s) for s in range(4)]
# scene 0 from the design pose, the others from poses around it: one vmap over Gaussians and poses together
POSES = np.stack([C2W] + [np.asarray(look_at(jnp.asarray(e, jnp.float32), jnp.zeros(3, jnp.float32)))
                          for e in ([3.0, -7.5, 1.5], [-2.5, -7.0, 3.0], [0.5, -8.5, -1.0])])
REFS = [reference(g, CAM, c2w) for g, c2w in zip(SCENES, POSES)]


@pytest.fixture(scope="module")
def rendered():
    """Both modes over all random scenes, one vmapped compile per mode."""
    out = {}
    for mode in ("exact", "fast"):
        out[mode] = jax.jit(jax.vmap(lambda g, c: render(g, CAM, c, mode=mode)))(stack(SCENES), jnp.asarray(POSES))
    return out


def test_scenes_cover_the_cases():
    # the random scenes really contain what they claim: behind the camera, off the border, big footprints
    g = SCENES[0]
    pc = (np.asarray(g.means) - C2W[:3, 3]) @ C2W[:3, :3]
    u = CAM.fx * pc[:, 0] / pc[:, 2] + CAM.cx
    s = CAM.fx * np.asarray(g.radii) / pc[:, 2]
    front = pc[:, 2] > NEAR
    assert (~front).sum() >= 8
    assert ((np.abs(u[front]) < 3) | (np.abs(u[front] - CAM.width) < 3)).sum() >= 10
    assert (s[front] > 5).sum() >= 3 and (s[front] < S_MIN).sum() >= 5


def test_exact_matches_reference(rendered):
    r = rendered["exact"]
    for i, (nov, alpha, depth, margin) in enumerate(REFS):
        np.testing.assert_allclose(np.asarray(r.novelty[i]), nov, atol=1e-4, rtol=0)
        np.testing.assert_allclose(np.asarray(r.alpha[i]), alpha, atol=1e-4, rtol=0)
        clear = margin > 1e-4
        assert clear.mean() > 0.9
        np.testing.assert_allclose(np.asarray(r.depth[i])[clear], depth[clear], rtol=1e-5, atol=1e-5)
        assert (depth > 0).mean() > 0.2  # the test means something: many pixels have a median depth


def test_fast_close_to_reference(rendered):
    r = rendered["fast"]
    for i, (nov, alpha, depth, _) in enumerate(REFS):
        assert np.abs(np.asarray(r.novelty[i]) - nov).mean() <= 0.02
        # fast mode's transmittance (hence alpha, and whether a pixel has a depth) is exact; only the
        # order of novelty inside one depth bin and the depth inside the crossing bin are approximated
        np.testing.assert_allclose(np.asarray(r.alpha[i]), alpha, atol=1e-4, rtol=0)
        has = depth > 0
        agree = (np.asarray(r.depth[i]) > 0) == has
        assert agree.mean() > 0.99
        rel = np.abs(np.asarray(r.depth[i]) - depth)[has & agree] / depth[has & agree]
        assert np.median(rel) < 0.02


def surface_scene(seed=0, n=1200):
    """A realistic imagined map: proxies in a box, kNN radii, opaque where inside a ground slab or a block,
    the half x < 0 already observed."""
    proxies = sample_proxies([-4, -4, 0], [4, 4, 4], n, seed)
    p = proxies.astype(np.float64)
    inside = (p[:, 2] < 0.6) | (np.all(np.abs(p - [0.8, 0.5, 1.5]) < [1.2, 1.0, 1.5], axis=1))
    occupancy = np.where(inside, 0.9, 0.3)
    novelty = (p[:, 0] > -0.5).astype(np.float32)
    return Gaussians.from_proxies(proxies, occupancy, radii=radii_from_knn(proxies), novelty=novelty)


def test_fast_gain_within_two_percent():
    g = surface_scene()
    cam = Camera.from_fov(36, 64, 60.0)
    eyes = np.array([[0.0, -9.0, 3.0], [7.0, -5.0, 5.0], [-6.0, 6.0, 2.0], [8.0, 4.0, 6.0]])
    c2w = look_at(jnp.asarray(eyes, jnp.float32), jnp.array([0.5, 0.0, 1.0]))
    d_th = 4.0
    fast = jax.vmap(lambda c: coverage_gain(render(g, cam, c, mode="fast"), d_th))(c2w)
    for i in range(len(eyes)):
        nov, _, depth, _ = reference(g, cam, np.asarray(c2w[i]))
        ref_gain = float(np.sum(np.where(depth > 0, np.minimum(1, (depth / d_th) ** 2) * nov, 0)))
        assert ref_gain > 50
        assert abs(float(fast[i]) - ref_gain) <= 0.02 * ref_gain


def test_degenerate_inputs_stay_finite():
    """Zero and huge radius, opacity 0 and 1, a Gaussian at the camera centre, Gaussians behind the camera;
    one compile for all scenes (vmapped), and the result still equals the reference."""
    cam_c = C2W[:3, 3]
    fwd = C2W[:3, 2]
    base = np.array([cam_c + 4 * fwd + [0.3, 0, 0.2], cam_c + 6 * fwd, cam_c + 5 * fwd + [-0.5, 0, -0.3],
                     cam_c + 7 * fwd + [1, 0, 0]])
    cases = {
        "zero radius": (base, [0.0, 0.0, 0.2, 0.3], [0.8, 1.0, 0.5, 0.9]),
        "huge radius": (base, [1e4, 0.3, 1e30, 0.2], [0.6, 0.5, 0.7, 0.9]),
        "opacity 0 and 1": (base, [0.3, 0.4, 0.5, 0.2], [0.0, 1.0, 1.0, 0.0]),
        "at the camera centre": (np.array([cam_c, cam_c + 1e-9, base[1], base[2]]), [0.5, 0.5, 0.3, 0.3],
                                 [1.0, 1.0, 0.8, 0.8]),
        "all behind": (cam_c - (2 + np.arange(4))[:, None] * fwd, [0.5] * 4, [1.0] * 4),
    }
    scenes = [gaussians(m, r, o, [1.0, 0.5, 1.0, 0.0]) for m, r, o in cases.values()]
    for mode in ("exact", "fast"):
        out = jax.vmap(lambda g: render(g, CAM, jnp.asarray(C2W), mode=mode))(stack(scenes))
        assert all(np.all(np.isfinite(np.asarray(x))) for x in out)
        for i, name in enumerate(cases):
            nov, alpha, depth, _ = reference(scenes[i], CAM, C2W)
            np.testing.assert_allclose(np.asarray(out.alpha[i]), alpha, atol=1e-4, err_msg=f"{mode} {name}")
            if mode == "exact":
                np.testing.assert_allclose(np.asarray(out.novelty[i]), nov, atol=1e-4, err_msg=name)
        assert np.all(np.asarray(out.novelty[4]) == 0) and np.all(np.asarray(out.depth[4]) == 0)
        # huge radius: a footprint flat over the image (alpha = o everywhere)
        assert np.asarray(out.alpha[1]).min() > 0.6


def test_single_gaussian():
    g = gaussians([[0.2, 0.0, 0.3]], [1.0], [0.9], [1.0])
    nov, alpha, depth, _ = reference(g, CAM, C2W)
    for mode in ("exact", "fast"):
        r = render(g, CAM, jnp.asarray(C2W), mode=mode)
        np.testing.assert_allclose(np.asarray(r.novelty), nov, atol=1e-5)
        np.testing.assert_allclose(np.asarray(r.alpha), alpha, atol=1e-5)
        np.testing.assert_allclose(np.asarray(r.depth), depth, rtol=1e-5, atol=1e-5)
        assert (depth > 0).sum() > 10


def test_overflow_drops_the_farthest():
    """With capacities that fit only the near group, the render equals the reference of the near group
    alone: the far Gaussians (hidden or not) are the ones dropped."""
    rng = np.random.default_rng(3)
    near = rng.uniform([-1, -3, -1], [1, -1, 1], (30, 3))
    far = rng.uniform([-3, 2, -2], [3, 4, 2], (90, 3))
    n = 120
    opacity, novelty = rng.uniform(0.5, 1, n), rng.uniform(0, 1, n)
    g = gaussians(np.concatenate([near, far]), np.full(n, 0.25), opacity, novelty)
    g_near = g.replace(opacity=g.opacity.at[30:].set(0.0))  # same shapes: one compile for both stats
    stats = jax.vmap(lambda o: render_stats(g.replace(opacity=o), CAM, jnp.asarray(C2W)))(
        jnp.stack([g_near.opacity, g.opacity]))
    need_near, need_all = int(stats.blocks[0]), int(stats.blocks[1])
    assert need_all > 2 * need_near and int(stats.visible[0]) == 30
    nov, alpha, _, _ = reference(g_near, CAM, C2W)
    cap = 16 * need_near
    fast = render(g, CAM, jnp.asarray(C2W), mode="fast", max_fragments=cap)
    np.testing.assert_allclose(np.asarray(fast.alpha), alpha, atol=1e-4)
    assert np.abs(np.asarray(fast.novelty) - nov).mean() <= 0.02
    # exact, with both cuts (fragments and max_visible) at the near group
    exact = render(g, CAM, jnp.asarray(C2W), mode="exact", max_fragments=cap, max_visible=30)
    np.testing.assert_allclose(np.asarray(exact.alpha), alpha, atol=1e-4)
    np.testing.assert_allclose(np.asarray(exact.novelty), nov, atol=1e-4)


def test_differentiable_in_opacity():
    """Autodiff in opacity against float64 central differences of the reference, with the 1/255 cut frozen
    (the cut is a jump, not part of the derivative). Opacities stay away from the cut and the 0.99 clip."""
    g = SCENES[2]
    g = g.replace(opacity=jnp.clip(g.opacity, 0.1, 0.8))
    c2w = jnp.asarray(C2W)
    weights = np.random.default_rng(0).uniform(0, 1, (CAM.height, CAM.width))

    def objective(r):
        return jnp.sum(jnp.asarray(weights, jnp.float32) * r.novelty) + jnp.sum(r.alpha)

    pc = (np.asarray(g.means, np.float64) - C2W[:3, 3]) @ C2W[:3, :3]
    pu, pv = np.meshgrid(np.arange(CAM.width) + 0.5, np.arange(CAM.height) + 0.5)
    cut = {}
    for i, (x, y, z) in enumerate(pc):
        if z > NEAR:
            s = max(CAM.fx * float(g.radii[i]) / z, S_MIN)
            d2 = (pu - CAM.fx * x / z - CAM.cx) ** 2 + (pv - CAM.fy * y / z - CAM.cy) ** 2
            cut[i] = float(g.opacity[i]) * np.exp(-d2 / (2 * s * s)) >= 1 / 255
    o64 = np.asarray(g.opacity, np.float64)

    def ref_objective(o):
        nov, alpha, _, _ = reference(g.replace(opacity=o), CAM, C2W, cut=cut)
        return np.sum(weights * nov) + np.sum(alpha)

    grads = {mode: np.asarray(jax.grad(lambda o: objective(render(g.replace(opacity=o), CAM, c2w, mode=mode)))(
        g.opacity)) for mode in ("exact", "fast")}
    probe = np.argsort(-np.abs(grads["exact"]))[:6]
    eps = 1e-4
    for i in probe:
        e = np.zeros_like(o64)
        e[i] = eps
        fd = (ref_objective(o64 + e) - ref_objective(o64 - e)) / (2 * eps)
        np.testing.assert_allclose(grads["exact"][i], fd, rtol=1e-3, atol=1e-3)
        # fast mode approximates novelty inside a depth bin, so its gradient is close, not equal
        np.testing.assert_allclose(grads["fast"][i], fd, rtol=0.1, atol=1e-2)
    assert all(np.all(np.isfinite(v)) for v in grads.values())


def test_default_mode_single_call_equals_batched_and_bad_input(rendered):
    assert DEFAULT_MODE == "fast"
    single = render(SCENES[0], CAM, jnp.asarray(C2W))
    assert isinstance(single, Render)
    # the batching rule runs the same per-view program: vmapped and single calls agree
    for a, b in zip(single, rendered["fast"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b[0]), atol=1e-6)
    # the plain-vmap batching other platforms (GPU) use gives the same images too
    plain = splat._renderer(splat._Config("fast", NEAR, None, None, splat.DEFAULT_BINS, cpu_map=False))
    batched = jax.vmap(plain, in_axes=(0, None, 0))(stack(SCENES), splat._as_arrays(CAM), jnp.asarray(POSES))
    for a, b in zip(batched, rendered["fast"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    with pytest.raises(ValueError, match="unknown render mode"):
        render(SCENES[0], CAM, jnp.asarray(C2W), mode="fastest")
    with pytest.raises(ValueError, match="max_visible"):
        render(SCENES[0], CAM, jnp.asarray(C2W), max_fragments=0)
    assert default_capacity(Camera.from_fov(64, 112, 60.0), 20000) == (14336, 458752)


def test_inside_shard_map(rendered):
    """The batching rule and its skipping conds also run under shard_map (the 'batch' axis DESIGN scales
    out on); a one-device mesh exercises the same typing rules as several."""
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:1]), ("batch",))
    spec = PartitionSpec("batch")
    f = jax.jit(jax.shard_map(jax.vmap(lambda g, c: render(g, CAM, c)), mesh=mesh, in_specs=(spec, spec),
                              out_specs=spec))
    out = f(stack(SCENES), jnp.asarray(POSES))
    for a, b in zip(out, rendered["fast"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)


def test_block_owners_running_max_equals_numpys_on_marks_and_on_any_int32():
    """`splat._running_max` (the blocks' owners: a scan over rows of 32 segments on CPU) against numpy's
    running maximum, on chunks of marks as the layout writes them (-1 but at a Gaussian's first block) and on
    arbitrary int32 values, at the chunk sizes of both modes and at a length it hands to `lax.cummax`."""
    rng = np.random.default_rng(3)
    run = jax.jit(splat._running_max)
    for n in (splat.FAST_CHUNK, splat.EXACT_CHUNK, 100):
        marks = np.where(rng.uniform(size=n) < 0.1, np.arange(n) * 7, -1).astype(np.int32)
        anything = rng.integers(np.iinfo(np.int32).min, np.iinfo(np.int32).max, n, dtype=np.int32)
        for x in (marks, anything, np.full(n, -1, np.int32)):
            np.testing.assert_array_equal(run(x), np.maximum.accumulate(x))
