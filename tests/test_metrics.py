import numpy as np
import pytest
import trimesh

from conftest import square_mesh
from magijax.metrics import (COVERAGE_EPS_FRACTION, CoverageTracker, auc, completeness, coverage_of,
                             default_epsilon, surface_samples)
from test_sensor import scene_of


def brute_force_coverage(samples, points, eps):
    d = np.linalg.norm(samples[:, None, :] - points[None, :, :], axis=-1)
    return (d.min(axis=1) <= eps).mean()


def test_samples_are_area_weighted_and_inside_the_box():
    small = square_mesh(0.5)
    big = square_mesh(1.0)
    big.apply_translation([10.0, 0.0, 0.0])
    mesh = trimesh.util.concatenate([small, big])  # areas 1 and 4
    scene = scene_of(mesh)
    pts = surface_samples(scene, 20_000, seed=0)
    assert pts.shape == (20_000, 3)
    share_big = (pts[:, 0] > 5).mean()
    assert share_big == pytest.approx(0.8, abs=0.015)  # 4 / (1 + 4), 5 sigma is 0.014
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-12)
    # a scene box cutting the big square in half keeps density uniform over what is inside
    scene.scene_box = np.array([[-1.0, -1.0, -1.0], [10.0, 1.0, 1.0]])
    pts = surface_samples(scene, 20_000, seed=0)
    assert np.all((pts >= scene.scene_box[0]) & (pts <= scene.scene_box[1]))
    assert (pts[:, 0] > 5).mean() == pytest.approx(2 / 3, abs=0.017)
    np.testing.assert_array_equal(surface_samples(scene, 1000, seed=3), surface_samples(scene, 1000, seed=3))


def test_coverage_zero_one_monotone_and_matches_brute_force():
    rng = np.random.default_rng(0)
    samples = rng.uniform(-1, 1, (2000, 3))
    tracker = CoverageTracker(samples, epsilon=0.1)
    assert tracker.coverage == 0.0
    assert tracker.update(np.zeros((0, 3))) == 0.0
    seen = []
    prev = 0.0
    for k in range(6):
        pts = rng.uniform(-1, 1, (150, 3))
        seen.append(pts)
        cov = tracker.update(pts)
        assert cov >= prev
        assert cov == pytest.approx(brute_force_coverage(samples, np.concatenate(seen), 0.1), abs=0)
        prev = cov
    assert CoverageTracker(samples, 0.1).update(samples) == 1.0
    assert coverage_of(samples, samples + 0.05, 0.1) == 1.0
    grid = np.stack(np.meshgrid(*[np.arange(5.0)] * 3), -1).reshape(-1, 3)  # spacing 1 >> epsilon
    assert coverage_of(grid, grid + 0.2, 0.1) == 0.0


def test_default_epsilon_is_a_fraction_of_scale(castle):
    assert default_epsilon(castle) == pytest.approx(COVERAGE_EPS_FRACTION * castle.scale)
    assert 0.5 < default_epsilon(castle) < 1.0  # castle_60m: S = 50 m


def test_auc_closed_forms():
    T = 100
    t = np.arange(T + 1) / T
    assert auc(t) == pytest.approx(0.5, abs=1e-12)
    assert auc(np.full(T + 1, 0.3)) == pytest.approx(0.3, abs=1e-12)
    assert auc(t ** 2) == pytest.approx((2 * T ** 2 + 1) / (6 * T ** 2), abs=1e-12)  # trapezoid of t^2
    assert auc([0.0, 1.0]) == 0.5
    with pytest.raises(ValueError):
        auc([0.5])


def test_completeness():
    rng = np.random.default_rng(1)
    samples = np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)]
    pct, cm = completeness(samples, samples + [0.0, 0.0, 0.03])
    assert pct == 100.0 and cm == pytest.approx(3.0, rel=1e-9)
    pct, cm = completeness(samples, samples + [0.0, 0.0, 0.07])
    assert pct == 0.0 and cm == pytest.approx(7.0, rel=1e-9)
    assert completeness(samples, np.zeros((0, 3))) == (0.0, float("inf"))
    # samples far from a dense cloud: exact Comp.(%), Comp.(cm) within 4.3 cm of brute force
    cloud = np.c_[rng.uniform(0, 2, (20000, 2)), rng.uniform(0, 0.01, 20000)]
    far = np.c_[rng.uniform(-5, 7, (300, 2)), rng.uniform(-3, 3, 300)]
    mixed = np.concatenate([far, cloud[:50] + [0.0, 0.0, 0.02]])
    d = np.sqrt(((mixed[:, None, :] - cloud[None, :, :]) ** 2).sum(-1)).min(1)
    pct, cm = completeness(mixed, cloud)
    assert pct == pytest.approx(100.0 * np.mean(d <= 0.05), abs=1e-9)
    assert abs(cm - 100.0 * d.mean()) <= 4.34 and d.max() > 1.0
