"""The exact Huber curvature of the LM (``lm_steps(curvature="exact")``, issue 15).

The consistency re-solve runs it: the Gauss-Newton curvature of the robust
cost itself, ``J^T diag(rho'') J``, once the clipped rows settle, instead of
the IRLS one ``J^T W J``.  Checked here against a numerical second
derivative of the robust cost, and the solve against the IRLS one on a
window with gross outliers (the same minimum).
"""

from __future__ import annotations

import numpy as np
import pytest

from dtrack.backend.batch import lm_steps, marginal_covariances
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import build_problem, robust_curvature_ratio, robust_weight_and_loss
from dtrack.backend.slices import drain, lm_units
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers


def _window(seed=2, t_max_s=10.0, outliers=6):
    """A 10-s four-receiver window, the truth plus noise as start, some gross outliers."""
    s, f, rng = Scenario("L", "four-receivers", seed).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig())
    meas = meas.select(meas.t_s <= t_max_s)
    bad = np.random.default_rng(seed).choice(len(meas), outliers, replace=False)
    meas.doppler_hz[bad] += 40.0
    pr = build_problem(s, meas, BackendConfig(robust="huber"))
    t = pr.grid.t_s
    x = np.column_stack([f.position_at(t)[:, :2], f.velocity_at(t)[:, :2]])
    x0 = x + np.random.default_rng(seed + 1).normal(0, [2.0, 2.0, 0.3, 0.3], x.shape)
    return pr, x0


@pytest.mark.parametrize("robust", ["huber", "none"])
def test_curvature_ratio_is_rho_second_derivative_over_weight(robust):
    """``c = rho''(r) / w(r)`` from ``b = sqrt(w) r`` alone, against a central second
    difference of ``rho`` (``robust_weight_and_loss``) and ``w``; residuals inside,
    beyond and at the threshold's sides."""
    k = 1.345
    r = np.r_[np.linspace(-6, 6, 241), k - 1e-3, k + 1e-3, -k + 1e-3, -k - 1e-3]
    r = r[np.abs(np.abs(r) - k) > 5e-4]  # the second difference straddles the kink there
    w, _ = robust_weight_and_loss(r, robust, k)
    h = 1e-4
    rho = lambda z: robust_weight_and_loss(z, robust, k)[1]  # noqa: E731
    second = (rho(r + h) - 2 * rho(r) + rho(r - h)) / h ** 2
    c = robust_curvature_ratio(np.sqrt(w) * r, robust, k)
    np.testing.assert_allclose(c * w, second, atol=1e-4)
    assert robust_curvature_ratio(r, "cauchy", k) is None


def test_exact_curvature_is_the_robust_costs_gauss_newton_hessian():
    """``A^T diag(c) A`` (the band the exact LM factors) equals the second derivative of
    the robust cost of the linearised residuals, ``sum rho(b_0 + J dx)`` with ``J`` the
    unweighted whitened Jacobian, along random directions (central differences), and
    ``A^T b`` its gradient; the IRLS ``A^T A`` differs where rows are clipped."""
    pr, x0 = _window()
    A, b, _ = pr.linearize(x0)
    m = pr.n_measurements
    err, _ = pr.doppler_residuals(x0)
    r0 = err / pr.sigma_hz
    w, _ = robust_weight_and_loss(r0, "huber", pr.config.robust_k)
    clipped = w < 1
    assert clipped.sum() >= 6  # the outliers at least
    # the unweighted whitened Doppler Jacobian: A's rows over sqrt(w)
    J = (A[:m].toarray() / np.sqrt(w)[:, None])
    M = A[m:].toarray()  # quadratic rows (links)
    c = pr.curvature_rows(b)
    H_exact = (A.T @ (A.multiply(c[:, None]))).toarray()
    H_irls = (A.T @ A).toarray()
    rng = np.random.default_rng(0)
    margin = np.abs(np.abs(r0) - pr.config.robust_k).min()
    assert margin > 1e-4

    def cost(dx):
        _, loss = robust_weight_and_loss(r0 + J @ dx, "huber", pr.config.robust_k)
        rm = b[m:] + M @ dx
        return loss.sum() + 0.5 * rm @ rm

    for _ in range(5):
        u = rng.normal(size=A.shape[1])
        # no row crosses the threshold within the difference (the cost is quadratic there)
        u *= 0.5 * margin / np.abs(J @ u).max()
        second = (cost(u) - 2 * cost(0 * u) + cost(-u))
        np.testing.assert_allclose(u @ H_exact @ u, second, rtol=1e-4)
        grad = (cost(u) - cost(-u)) / 2
        np.testing.assert_allclose((A.T @ b) @ u, grad, rtol=1e-6, atol=1e-12)
    assert not np.allclose(H_exact, H_irls)
    # the band the LM factors (block rows scaled by sqrt(c))
    Ab, bb, _ = pr.linearize_blocks(x0)
    np.testing.assert_array_equal(pr.curvature_rows(bb), c)
    band = pr.information(Ab.row_scaled(np.sqrt(c))).toarray()
    np.testing.assert_allclose(band, H_exact, rtol=1e-12, atol=1e-13 * np.abs(H_exact).max())


def test_exact_curvature_reaches_the_irls_minimum_with_less_work():
    """On a window with gross outliers, from a start off by metres: the exact LM ends at
    the IRLS LM's minimum (cost to 1e-8 relative, states to a small fraction of their
    sigma, the same covariance) and takes no more trials (the work units that the
    online tracker budgets)."""
    pr, x0 = _window()
    out = {}
    for curvature in ("irls", "exact"):
        gen = lm_steps(pr, x0, curvature=curvature, lambda0=1e-8)
        units = 0
        try:
            while True:
                units += next(gen)
        except StopIteration as stop:
            sol = stop.value
        cov = marginal_covariances(pr, sol.x, states=[pr.n_states - 1])[0][:2, :2]
        out[curvature] = (sol, units / lm_units(pr.n_states), cov)
    (s_i, n_i, cov_i), (s_e, n_e, cov_e) = out["irls"], out["exact"]
    assert s_i.converged and s_e.converged
    assert abs(s_e.cost - s_i.cost) <= 1e-8 * s_i.cost
    sigma = np.sqrt(np.diag(cov_i))
    assert np.abs(s_e.x[-1, :2] - s_i.x[-1, :2]).max() < 1e-2 * sigma.min()
    np.testing.assert_allclose(cov_e, cov_i, rtol=1e-2)
    assert n_e <= n_i
    # drained in one go: the same numbers
    again = drain(lm_steps(pr, x0, curvature="exact", lambda0=1e-8))
    np.testing.assert_array_equal(again.x, s_e.x)


def test_unknown_curvature_is_refused():
    pr, x0 = _window(t_max_s=3.0, outliers=0)
    with pytest.raises(ValueError, match="curvature"):
        drain(lm_steps(pr, x0, curvature="newton"))
