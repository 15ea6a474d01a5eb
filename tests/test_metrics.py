"""Metrics against closed forms and Monte-Carlo."""

import numpy as np
import pytest
from scipy.stats import chi2

from dtrack.evaluate.metrics import (bound_error_quantile_m, chi2_band, error_cdf_from_covariances,
                                     error_quantile_m, nees, position_errors_m, rmse_m)
from dtrack.io.tables import Track, Truth


def _truth():
    t = np.arange(0.0, 20.0, 0.05)
    pos = np.column_stack([3 * np.cos(0.2 * t), 2 * t, 10 + 0.1 * t])
    return Truth(t, pos)


def test_position_errors_interpolate_truth_and_drop_outside():
    truth = _truth()
    t = np.arange(-1.0, 21.0, 0.13)  # off the truth's grid, partly outside its span
    exact = np.column_stack([3 * np.cos(0.2 * t), 2 * t])
    offset = np.array([0.3, -0.4])
    track = Track(t, exact + offset, np.zeros_like(exact), np.tile(np.eye(2), (len(t), 1, 1)))
    tt, err = position_errors_m(track, truth)
    inside = (t >= 0) & (t <= truth.t_s[-1])
    np.testing.assert_array_equal(tt, t[inside])
    np.testing.assert_allclose(err, 0.5, atol=1e-5)  # 2-D track: z not compared
    assert rmse_m(err) == pytest.approx(0.5, abs=1e-5)
    assert error_quantile_m(err, 0.9) == pytest.approx(0.5, abs=1e-5)


def test_isotropic_quantiles_match_rayleigh_and_maxwell():
    s = 0.37
    for q in (0.1, 0.5, 0.9, 0.99):
        r2 = bound_error_quantile_m(np.array([s**2 * np.eye(2)]), q)
        assert r2 == pytest.approx(s * np.sqrt(-2 * np.log(1 - q)), rel=1e-8)
        r3 = bound_error_quantile_m(np.array([s**2 * np.eye(3)]), q)
        assert r3 == pytest.approx(s * np.sqrt(chi2.ppf(q, 3)), rel=1e-8)


@pytest.mark.parametrize("d", [2, 3])
def test_mixture_quantile_matches_monte_carlo(d):
    rng = np.random.default_rng(1)
    n = 40
    a = rng.normal(size=(n, d, d)) * rng.uniform(0.05, 1.0, size=(n, 1, 1))
    cov = a @ np.transpose(a, (0, 2, 1)) + 1e-3 * np.eye(d)
    draws = 50_000
    k = rng.integers(0, n, size=draws * n)
    z = rng.normal(size=(draws * n, d))
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(cov)[k], z)
    r = np.linalg.norm(e, axis=1)
    for q in (0.5, 0.9):
        assert bound_error_quantile_m(cov, q) == pytest.approx(np.quantile(r, q), rel=5e-3)
    rr = np.array([0.2, 0.8])
    np.testing.assert_allclose(error_cdf_from_covariances(cov, rr), [(r <= x).mean() for x in rr], atol=2e-3)


def test_nees_mean_is_dimension_for_honest_covariance():
    truth = _truth()
    rng = np.random.default_rng(2)
    t = truth.t_s[5:-5]
    cov = np.array([[[0.5, 0.2], [0.2, 0.3]]] * len(t))
    e = rng.normal(size=(len(t), 2)) @ np.linalg.cholesky(cov[0]).T
    track = Track(t, truth.position_m[5:-5, :2] + e, np.zeros((len(t), 2)), cov)
    v = nees(track, truth)
    assert v.shape == t.shape
    lo, hi = chi2_band(2, len(t))
    assert lo < v.mean() < hi
    # Halving the reported covariance doubles every NEES.
    half = Track(track.t_s, track.position_m, track.velocity_mps, cov / 2)
    np.testing.assert_allclose(nees(half, truth), 2 * v, rtol=1e-6)


def test_chi2_band_values_and_coverage():
    lo, hi = chi2_band(2, 1)
    assert lo == pytest.approx(0.0506356, rel=1e-5)
    assert hi == pytest.approx(7.3777589, rel=1e-5)
    rng = np.random.default_rng(3)
    runs = 50
    lo, hi = chi2_band(2, runs, 0.95)
    means = rng.chisquare(2, size=(20000, runs)).mean(1)
    inside = ((means >= lo) & (means <= hi)).mean()
    assert inside == pytest.approx(0.95, abs=0.01)
