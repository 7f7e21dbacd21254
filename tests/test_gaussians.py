"""Imagined Gaussians: proxies, kNN radii, the occupancy > 0.5 rule, the pytree."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magijax.gaussians import Gaussians, opacity_from_occupancy, radii_from_knn, sample_proxies


def test_sample_proxies_uniform_seeded_and_in_box():
    lo, hi = np.array([-2.0, 0.0, 1.0]), np.array([4.0, 3.0, 2.0])
    p = sample_proxies(lo, hi, 5000, seed=7)
    assert p.shape == (5000, 3) and p.dtype == np.float32
    assert np.all(p >= lo) and np.all(p <= hi)
    np.testing.assert_array_equal(p, sample_proxies(lo, hi, 5000, seed=7))
    assert not np.array_equal(p, sample_proxies(lo, hi, 5000, seed=8))
    # uniform: each half of each axis holds about half of the points
    frac = ((p - lo) / (hi - lo) < 0.5).mean(0)
    np.testing.assert_allclose(frac, 0.5, atol=0.03)


def test_sample_proxies_inner_box_is_denser():
    lo, hi = np.zeros(3), np.full(3, 10.0)
    inner = (np.full(3, 4.0), np.full(3, 6.0))  # 0.8% of the volume
    p = sample_proxies(lo, hi, 10000, seed=0, inner_box=inner, inner_fraction=0.3)
    assert p.shape == (10000, 3)
    inside = np.all((p >= 4) & (p <= 6), axis=1).mean()
    np.testing.assert_allclose(inside, 0.3 + 0.7 * 0.008, atol=0.01)
    with pytest.raises(ValueError, match="inner_box"):
        sample_proxies(lo, hi, 10, seed=0, inner_box=(np.full(3, 20.0), np.full(3, 30.0)))
    with pytest.raises(ValueError, match="box_max"):
        sample_proxies(hi, lo, 10, seed=0)


def test_radii_are_half_the_nearest_neighbour_distance():
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 1, (300, 3))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    np.testing.assert_allclose(radii_from_knn(p), 0.5 * d.min(1), rtol=1e-6)
    assert radii_from_knn(p[:1]).tolist() == [0.0]
    # coincident points: radius 0 (the renderer clamps the screen radius)
    assert radii_from_knn(np.zeros((2, 3))).tolist() == [0.0, 0.0]


def test_opacity_rule_only_above_half():
    occ = jnp.array([0.0, 0.3, 0.5, 0.5001, 0.8, 1.0, 1.7, -0.2])
    np.testing.assert_allclose(np.asarray(opacity_from_occupancy(occ)), [0, 0, 0, 0.5001, 0.8, 1.0, 1.0, 0])
    # jit-able with static shapes (the planner recomputes it on device)
    out = jax.jit(opacity_from_occupancy)(jnp.full(5, 0.6))
    assert out.shape == (5,)


def test_from_proxies_builds_consistent_gaussians():
    p = sample_proxies([0, 0, 0], [1, 1, 1], 64, seed=3)
    occ = np.linspace(0, 1, 64)
    g = Gaussians.from_proxies(p, occ)
    assert g.n == 64 and g.means.shape == (64, 3)
    for x in (g.radii, g.opacity, g.novelty):
        assert x.shape == (64,) and x.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(g.radii), radii_from_knn(p))
    np.testing.assert_allclose(np.asarray(g.opacity), np.where(occ > 0.5, occ, 0), rtol=1e-6)
    assert np.all(np.asarray(g.novelty) == 1)
    g2 = g.with_occupancy(jnp.ones(64))
    assert np.all(np.asarray(g2.opacity) == 1)
    assert Gaussians.from_proxies(p).opacity.sum() == 0  # nothing imagined yet


def test_bad_shapes_raise_value_error():
    p = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match="occupancy"):
        Gaussians.from_proxies(p, np.zeros(9))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        Gaussians.from_proxies(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="radii"):
        Gaussians(means=np.zeros((10, 3)), radii=np.zeros(8), opacity=np.zeros(10), novelty=np.zeros(10))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        Gaussians(means=np.zeros((10, 4)), radii=np.zeros(10), opacity=np.zeros(10), novelty=np.zeros(10))


def test_pytree_through_jit_and_vmap():
    g = Gaussians.from_proxies(sample_proxies([0, 0, 0], [1, 1, 1], 16, seed=0), np.full(16, 0.9))
    doubled = jax.jit(lambda g: g.replace(radii=2 * g.radii))(g)
    np.testing.assert_allclose(np.asarray(doubled.radii), 2 * np.asarray(g.radii))
    # per-beam novelty: batch only that field, as the planner does
    novelty = jnp.stack([jnp.ones(16), jnp.zeros(16)])
    sums = jax.vmap(lambda nov: g.replace(novelty=nov).novelty.sum())(novelty)
    assert sums.tolist() == [16.0, 0.0]
    batched = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), g)
    axes = Gaussians(means=0, radii=0, opacity=0, novelty=0)  # an in_axes spec is a Gaussians of ints
    assert jax.vmap(lambda g: g.opacity.sum(), in_axes=(axes,))(batched).shape == (2,)


def test_a_jitted_call_returning_gaussians_makes_no_host_transfer():
    """Building Gaussians (flax does it on every unflatten) reads only shapes: with transfers disallowed,
    a compiled call that takes and returns Gaussians runs, and the shape check still fires on bad input."""
    n = 64
    g = Gaussians(means=jnp.zeros((n, 3)), radii=jnp.full((n,), 0.1), opacity=jnp.full((n,), 0.8),
                  novelty=jnp.ones((n,)))
    halve = jax.jit(lambda g: g.replace(opacity=g.opacity * 0.5, novelty=jnp.zeros_like(g.novelty)))
    halve(g)  # compile outside the guard
    with jax.transfer_guard("disallow"):
        out = halve(g)
        out = halve(out)
    assert isinstance(out, Gaussians) and out.n == n
    np.testing.assert_allclose(out.opacity, 0.2)
    # the check reads metadata only (on a CPU the guard lets host reads through, so prove it another way):
    # it still works on arrays whose buffers are gone
    short, gone = g.radii[:3], jnp.ones((n,))
    gone.delete()
    with jax.transfer_guard("disallow"), pytest.raises(ValueError, match="shape"):
        Gaussians(means=g.means, radii=short, opacity=gone, novelty=g.novelty)
    assert Gaussians(means=g.means, radii=g.radii, opacity=gone, novelty=g.novelty).n == n
