"""Occupancy features: kNN against numpy brute force, hash subsampling, view bins and harmonics."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import sph_harm_y

from magijax.occupancy import features as F
from magijax.occupancy.data import neighbours_host


def brute_knn(points, valid, queries, k):
    """float64 numpy reference: indices of the k nearest valid points, nearest first, -1 where missing."""
    d = np.linalg.norm(queries[:, None, :].astype(np.float64) - points[None].astype(np.float64), axis=-1)
    d[:, ~valid] = np.inf
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.where(np.isfinite(np.take_along_axis(d, idx, 1)), idx, -1)


@pytest.mark.parametrize("n_points, n_valid, n_queries, k", [(400, 300, 37, 16), (400, 9, 37, 16),
                                                             (9000, 8000, 150, 16), (9000, 10, 70, 16),
                                                             (400, 300, 37, 8), (9000, 8000, 150, 8)])
def test_knn_equals_numpy_brute_force(n_points, n_valid, n_queries, k):
    """One top-k (400 points) and the two-stage top-k over blocks (9000 points, also with fewer valid points
    than k), over several query steps with a padded last one; at k = 8 (shipped) and k = 16 (checkpoints/k16)."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (n_points, 3)).astype(np.float32)
    valid = np.zeros(n_points, bool)
    valid[rng.choice(n_points, n_valid, replace=False)] = True
    queries = rng.uniform(-1.2, 1.2, (n_queries, 3)).astype(np.float32)
    idx, mask = jax.jit(F.knn, static_argnums=3)(points, valid, queries, k)
    ref = brute_knn(points, valid, queries, k)
    np.testing.assert_array_equal(np.asarray(mask), ref >= 0)
    np.testing.assert_array_equal(np.where(np.asarray(mask), np.asarray(idx), -1), ref)


def test_knn_rejects_buffers_smaller_than_k():
    with pytest.raises(ValueError, match="at least k"):
        F.knn(np.zeros((4, 3)), np.ones(4, bool), np.zeros((2, 3)), 16)


def test_hash_subsampling_rates_and_buffer_order_invariance():
    rng = np.random.default_rng(1)
    c = 4096
    points = rng.normal(size=(c, 3)).astype(np.float32)
    valid = np.arange(c) < 3000
    scales = F.multiscale_rows(points, valid, 3, 4, 16)
    counts = [int(np.asarray(m).sum()) for _, m in scales]
    assert counts[0] == 3000
    assert abs(counts[1] - 3000 / 4) < 4 * math.sqrt(3000 / 4)  # binomial spread
    assert abs(counts[2] - 3000 / 16) < 4 * math.sqrt(3000 / 16)
    coarse = {tuple(p) for p in points[np.asarray(scales[2][0])[np.asarray(scales[2][1])]]}
    finer = {tuple(p) for p in points[np.asarray(scales[1][0])[np.asarray(scales[1][1])]]}
    assert coarse <= finer  # nested: divisible by 16 implies divisible by 4
    perm = rng.permutation(c)
    for s, ((r0, m0), (r1, m1)) in enumerate(zip(scales, F.multiscale_rows(points[perm], valid[perm], 3, 4, 16))):
        a = points[np.asarray(r0)[np.asarray(m0)]]
        b = points[perm][np.asarray(r1)[np.asarray(m1)]]
        if s == 0:  # the finest scale is the buffer itself (kNN does not care about order): same set
            a, b = a[np.lexsort(a.T)], b[np.lexsort(b.T)]
        np.testing.assert_array_equal(a, b)  # coarser scales: same points in the same (hash) order
    g0, gm0 = F.global_subset(points, valid, 256)
    g1, gm1 = F.global_subset(points[perm], valid[perm], 256)
    np.testing.assert_array_equal(np.asarray(g0), np.asarray(g1))
    assert np.asarray(gm0).all()


def test_neighbour_rows_give_the_same_offsets_as_direct_knn_and_the_host_cache():
    rng = np.random.default_rng(2)
    points = rng.uniform(-1, 1, (700, 3)).astype(np.float32)
    valid = np.arange(700) < 650
    queries = rng.uniform(-1, 1, (64, 3)).astype(np.float32)

    @jax.jit
    def both(points, valid, queries):
        off, mask = F.neighbour_offsets(F.multiscale_points(points, valid, 3, 2, 8), queries, 8)
        rows, mask2 = F.neighbour_rows(points, F.multiscale_rows(points, valid, 3, 2, 8), queries, 8)
        return off, mask, rows, mask2, F.offsets_from_rows(points, rows, mask2, queries)

    off, mask, rows, mask2, off2 = both(points, valid, queries)
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(mask2))
    np.testing.assert_allclose(np.asarray(off2), np.asarray(off), atol=1e-6)
    h_rows, h_mask, _, _ = neighbours_host(points, valid, queries, 3, 2, 8, 32)
    np.testing.assert_array_equal(h_mask, np.asarray(mask2))
    np.testing.assert_array_equal(np.sort(np.where(h_mask, h_rows, -1), -1),
                                  np.sort(np.where(np.asarray(mask2), np.asarray(rows), -1), -1))


def real_sh_scipy(l, m, polar, azim):
    """Real SH without Condon-Shortley phase from scipy's complex ones (which include it)."""
    y = sph_harm_y(l, abs(m), polar, azim)
    if m == 0:
        return y.real
    sign = (-1) ** m
    return math.sqrt(2) * sign * (y.real if m > 0 else y.imag)


def test_real_harmonics_match_scipy():
    rng = np.random.default_rng(3)
    polar, azim = rng.uniform(0, np.pi, 50), rng.uniform(-np.pi, np.pi, 50)
    ours = F.sh_real(F.SH_DEGREE, polar, azim)
    for l in range(F.SH_DEGREE + 1):
        for m in range(-l, l + 1):
            np.testing.assert_allclose(ours[:, l * l + l + m], real_sh_scipy(l, m, polar, azim), atol=1e-10)


def test_bins_cover_the_sphere():
    assert F.HARMONICS_MATRIX.shape == (F.N_VIEW_BINS, F.N_HARMONICS) == (98, 64)
    np.testing.assert_allclose(F.bin_solid_angles().sum(), 4 * np.pi, rtol=1e-12)
    # a constant view state: c_00 = sum_b Y_00 dOmega_b = sqrt(4 pi) exactly, and every m != 0 coefficient
    # vanishes (the bins are symmetric in azimuth; zonal ones only up to the coarse elevation quadrature)
    c = np.ones(98) @ F.HARMONICS_MATRIX.astype(np.float64)
    assert abs(c[0] - math.sqrt(4 * np.pi)) < 1e-5
    m_nonzero = [l * l + l + m for l in range(8) for m in range(-l, l + 1) if m != 0]
    assert np.abs(c[m_nonzero]).max() < 1e-5


@pytest.mark.parametrize("elev_deg, azim_deg", [(40.0, 100.0), (-80.0, -170.0), (5.0, 10.0)])
def test_harmonics_of_a_single_direction_match_direct_evaluation(elev_deg, azim_deg):
    e, a = np.deg2rad(elev_deg), np.deg2rad(azim_deg)
    query = np.array([[1.0, -2.0, 0.5]], np.float32)
    cam = query + 7.0 * np.array([[np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]], np.float32)
    bins = np.asarray(F.view_bins(query, cam, np.array([True])))[0]
    ie = int((elev_deg + 90) // (180 / 7))
    ia = int((azim_deg + 180) // (360 / 14))
    expect_bin = ie * 14 + ia
    assert bins.sum() == 1 and bins[expect_bin] == 1
    ec, ac = F.bin_centres_deg()
    polar, azim = np.deg2rad(90 - ec[expect_bin]), np.deg2rad(ac[expect_bin])
    direct = np.array([real_sh_scipy(l, m, polar, azim) for l in range(8) for m in range(-l, l + 1)])
    direct *= F.bin_solid_angles()[expect_bin]
    got = np.asarray(F.view_harmonics(query, cam, np.array([True])))[0]
    np.testing.assert_allclose(got, direct, atol=1e-6)
    # an invalid camera slot contributes nothing
    assert np.all(np.asarray(F.view_harmonics(query, cam, np.array([False]))) == 0)


def test_frame_is_box_centre_and_half_mean_extent():
    centre, radius = F.frame_from_box(np.array([[0.0, -10.0, 0.0], [40.0, 10.0, 30.0]]))
    np.testing.assert_allclose(np.asarray(centre), [20.0, 0.0, 15.0])
    assert float(radius) == pytest.approx(0.5 * (40 + 20 + 30) / 3)
    np.testing.assert_allclose(np.asarray(F.to_frame(np.array([40.0, 0.0, 15.0]), centre, radius)), [20 / 15, 0, 0],
                               rtol=1e-6)
