"""Back end: the vectorised linearisation against GTSAM's, the Python LM
against GTSAM's LM, covariances against a dense inverse, the initialiser,
the chi-square test, the online tracker's causality, recovery and agreement
with batch."""

import gtsam
import numpy as np
import pytest

from dtrack.backend.batch import levenberg_marquardt, marginal_covariances, solve_batch
from dtrack.backend.config import BackendConfig
from dtrack.io.geodesy import enu_to_geodetic
from dtrack.backend.graph import build_problem, check_observable
from dtrack.backend.initialiser import chi_square_test, extend_by_dead_reckoning, initialise, search_region
from dtrack.backend.noise import effective_sigma_hz, overlap_correlated_noise
from dtrack.backend.hypotheses import Hypothesis
from dtrack.backend.online import track_online
from dtrack.errors import UnobservableError
from dtrack.io.site import Origin, Site
from dtrack.types import DopplerMeasurements, MeasurementBatch, batches_from_measurements
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers
from factors import P, V


def _case(flight="L", site="paper", seed=1, noise_hz=1.0, **kw):
    s, f, rng = Scenario(flight, site, seed).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(noise_hz=noise_hz, **kw))
    return s, f, meas


def _true_states(problem, flight):
    t = problem.grid.t_s
    d = problem.dim
    return np.column_stack([flight.position_at(t)[:, :d], flight.velocity_at(t)[:, :d]])


def _short(meas, t_max):
    keep = meas.t_s <= t_max
    return DopplerMeasurements(meas.t_s[keep], meas.receiver[keep], meas.doppler_hz[keep])


@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
@pytest.mark.parametrize("site_name,step_s", [("paper", None), ("paper", 0.04), ("3d", None)])
def test_vectorised_linearisation_equals_gtsam(robust, site_name, step_s):
    """Same cost, normal matrix and gradient as graph.linearize (0.04 s: off-grid window ends)."""
    site, flight, meas = _case("V", site_name, seed=2)
    meas = _short(meas, 3.0)
    pr = build_problem(site, meas, BackendConfig(robust=robust), step_s=step_s)
    if step_s is not None:
        assert np.any(pr.layout.start_offset_s != 0)
    rng = np.random.default_rng(0)
    x = _true_states(pr, flight) + rng.normal(0, 0.3, (pr.n_states, pr.state_size))
    A, b, cost = pr.linearize(x)
    g, vals = pr.graph(), pr.values(x)
    assert cost == pytest.approx(g.error(vals), rel=1e-10)
    order = gtsam.Ordering()
    for k in range(pr.n_states):
        order.push_back(P(k))
        order.push_back(V(k))
    Ag, bg = g.linearize(vals).jacobian(order)
    H, Hg = (A.T @ A).toarray(), Ag.T @ Ag
    np.testing.assert_allclose(H, Hg, atol=1e-8 * np.abs(Hg).max())
    np.testing.assert_allclose(A.T @ b, -(Ag.T @ bg), atol=1e-8 * np.abs(Ag.T @ bg).max())


@pytest.mark.parametrize("robust,step_s", [("huber", None), ("cauchy", 0.04)])
def test_stacked_factors_equal_one_factor_per_doppler(robust, step_s):
    """The online smoother's graph (one factor per instant, Problem.stacked_doppler_factors):
    the same cost, normal matrix and gradient as one factor per Doppler, to rounding
    (0.04 s: off-grid window ends, velocities among the keys)."""
    site, flight, meas = _case("L", "paper", seed=4, outlier_fraction=0.05)
    meas = _short(meas, 3.0)
    pr = build_problem(site, meas, BackendConfig(robust=robust), step_s=step_s)
    rng = np.random.default_rng(1)
    x = _true_states(pr, flight) + rng.normal(0, 0.3, (pr.n_states, pr.state_size))
    vals = pr.values(x)
    single, stacked = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    for i in range(pr.n_measurements):
        single.add(pr.doppler_factor(i))
    factors = pr.stacked_doppler_factors()
    assert len(factors) == len(np.unique(pr.t_s)) < pr.n_measurements
    for f in factors:
        stacked.add(f)
    for k in range(pr.n_states - 1):  # the links, so that every variable is in both
        single.add(pr.motion_factor(k))
        stacked.add(pr.motion_factor(k))
    assert stacked.error(vals) == pytest.approx(single.error(vals), rel=1e-12)
    order = gtsam.Ordering()
    for k in range(pr.n_states):
        order.push_back(P(k))
        order.push_back(V(k))
    (A1, b1), (A2, b2) = single.linearize(vals).jacobian(order), stacked.linearize(vals).jacobian(order)
    np.testing.assert_allclose(A2.T @ A2, A1.T @ A1, rtol=0, atol=1e-12 * np.abs(A1.T @ A1).max())
    np.testing.assert_allclose(A2.T @ b2, A1.T @ b1, rtol=0, atol=1e-12 * np.abs(A1.T @ b1).max())


def test_python_lm_matches_gtsam_lm():
    site, flight, meas = _case("V", seed=3)
    meas = _short(meas, 4.0)
    pr = build_problem(site, meas, BackendConfig(robust="none"))
    x0 = _true_states(pr, flight) + np.r_[1.0, -0.5, 0.1, 0.0]
    ours = levenberg_marquardt(pr, x0)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    theirs = gtsam.LevenbergMarquardtOptimizer(pr.graph(), pr.values(x0), params).optimize()
    x_theirs = pr.states_from_values(theirs)
    assert ours.cost == pytest.approx(pr.graph().error(theirs), rel=1e-7)
    assert np.abs(ours.x - x_theirs).max() < 1e-4


def test_marginals_equal_dense_inverse_of_the_information():
    site, flight, meas = _case("L", seed=4)
    meas = _short(meas, 3.0)
    pr = build_problem(site, meas, BackendConfig(robust="none"))
    sol = levenberg_marquardt(pr, _true_states(pr, flight))
    cov = marginal_covariances(pr, sol.x)
    A, _, _ = pr.linearize(sol.x)
    full = np.linalg.inv((A.T @ A).toarray())
    s = pr.state_size
    for k in (0, pr.n_states // 2, pr.n_states - 1):
        np.testing.assert_allclose(cov[k], full[k * s:(k + 1) * s, k * s:(k + 1) * s], rtol=1e-6)


def test_noise_free_batch_recovers_the_flight():
    """The chord model is exact on the grid: no noise, centimetre-free error."""
    site, flight, meas = _case("U", seed=5, noise_hz=0.0)
    pr = build_problem(site, meas, BackendConfig(noise_hz=0.01, robust="none"))
    xt = _true_states(pr, flight)
    sol = levenberg_marquardt(pr, xt + np.r_[0.5, 0.5, 0.0, 0.0])
    err = np.linalg.norm(sol.x[:, :2] - xt[:, :2], axis=1)
    assert err.max() < 0.01


def test_initialiser_region_comes_from_the_site_only():
    site_a, _, _ = _case("V", seed=1)
    site_b, _, _ = _case("U", seed=9)
    lo_a, hi_a = search_region(site_a, 2, 20.0)
    lo_b, hi_b = search_region(site_b, 2, 20.0)
    np.testing.assert_array_equal(lo_a, lo_b)
    rx = np.array([r.position_m for r in site_a.receivers])
    np.testing.assert_allclose(lo_a, rx[:, :2].min(0) - 20.0)
    np.testing.assert_allclose(hi_a, rx[:, :2].max(0) + 20.0)


@pytest.mark.parametrize("flight,seed", [("V", 1), ("L", 2), ("U", 3)])
def test_initialiser_then_batch_reaches_decimetres_without_a_start(flight, seed):
    site, fl, meas = _case(flight, seed=seed)
    pr = build_problem(site, meas, BackendConfig())
    init = initialise(pr)
    assert init.test.passed
    res = solve_batch(pr, extend_by_dead_reckoning(pr, init.x))
    err = np.linalg.norm(res.solution.x[:, :2] - _true_states(pr, fl)[:, :2], axis=1)
    assert np.percentile(err, 90) < 1.5
    assert chi_square_test(pr, res.solution.cost, 0.999).passed


def test_chi_square_rejects_a_wrong_noise_model():
    """Claiming 0.3 Hz for 1 Hz data inflates the cost ~11x: the test must fail."""
    site, flight, meas = _case("L", seed=6)
    good = build_problem(site, meas, BackendConfig(robust="none"))
    bad = build_problem(site, meas, BackendConfig(robust="none", noise_hz=0.3))
    xt = _true_states(good, flight)
    assert chi_square_test(good, levenberg_marquardt(good, xt).cost, 0.999).passed
    assert not chi_square_test(bad, levenberg_marquardt(bad, xt).cost, 0.999).passed


def test_three_d_with_three_receivers_is_refused():
    site, _, _ = _case("V", "3d", seed=1)
    three = Site(site.illuminators, site.receivers[:3], None, site.origin)
    with pytest.raises(UnobservableError, match="at least 4 receivers"):
        check_observable(three)
    assert check_observable(site) == 3


def test_online_estimates_are_causal():
    """An emitted estimate is the same whether or not later Dopplers exist."""
    site, _, meas = _case("L", seed=1)
    cfg = BackendConfig(recheck_s=1e9)  # hypotheses re-checked at fixed instants in both runs
    full, _ = track_online(site, batches_from_measurements(meas), cfg, smooth=False)
    cut = full.t_s[0] + 2.0
    part, _ = track_online(site, batches_from_measurements(_short(meas, cut)), cfg, smooth=False)
    n = len(part.t_s)
    np.testing.assert_array_equal(full.t_s[:n], part.t_s)
    np.testing.assert_allclose(full.position_m[:n], part.position_m, atol=1e-9)
    np.testing.assert_allclose(full.covariance_m2[:n], part.covariance_m2, atol=1e-9)


def test_online_smoothed_track_agrees_with_batch_within_a_centimetre():
    site, flight, meas = _case("V", seed=1)
    cfg = BackendConfig()
    online, smoothed = track_online(site, batches_from_measurements(meas), cfg)
    pr = online.problem
    init = initialise(pr)
    batch = solve_batch(pr, extend_by_dead_reckoning(pr, init.x), covariances=False)
    diff = np.linalg.norm(smoothed.solution.x[:, :2] - batch.solution.x[:, :2], axis=1)
    assert diff.max() < 0.01
    # and the causal estimates after the start-up track the flight
    err = np.linalg.norm(online.position_m - flight.position_at(online.t_s)[:, :2], axis=1)
    assert np.percentile(err, 90) < 3.0


def test_pipeline_online_final_track_equals_batch_with_outliers():
    """Same rejection and re-solve in both modes: the smoothed tracks agree."""
    from dtrack.backend.tracker import run_batch, run_online
    site, flight, meas = _case("U", seed=4, outlier_fraction=0.05, dropout_probability=0.1)
    cfg = BackendConfig()
    b = run_batch(site, meas, cfg)
    o = run_online(site, batches_from_measurements(meas), cfg)
    assert b.rejected > 0 and b.rejected == o.rejected
    assert np.abs(b.solution.x[:, :2] - o.solution.x[:, :2]).max() < 0.01
    err = np.linalg.norm(b.solution.x[:, :2] - flight.position_at(b.problem.grid.t_s)[:, :2], axis=1)
    assert np.percentile(err, 90) < 1.5


def test_failed_update_does_not_lose_the_track():
    site, flight, meas = _case("L", seed=2)

    def fail(step):
        if step in (15, 40):
            raise RuntimeError("injected failure")

    online, smoothed = track_online(site, batches_from_measurements(meas), BackendConfig(),
                                    fail_hook=fail)
    injected = [r for r in online.rebuilds if "injected" in r["error"]]
    assert len(injected) == 2
    err = np.linalg.norm(online.position_m - flight.position_at(online.t_s)[:, :2], axis=1)
    assert np.all(np.isfinite(err))
    assert np.percentile(err, 90) < 3.0
    assert len(online.t_s) == len(np.unique(meas.t_s[meas.t_s > online.t_s[0]])) + 1


def test_online_consumes_any_batch_iterator():
    site, _, meas = _case("L", seed=3)

    def stream():
        for b in batches_from_measurements(meas):
            yield MeasurementBatch(b.t_s, list(b.receiver), np.array(b.doppler_hz))

    online, _ = track_online(site, stream(), BackendConfig(), smooth=False)
    assert online.startup_s == pytest.approx(4.0, abs=0.051)
    assert np.all(np.isfinite(online.position_m))
    # a hand-made stream is the table's stream: the same causal estimates
    same, _ = track_online(site, batches_from_measurements(meas), BackendConfig(), smooth=False)
    np.testing.assert_array_equal(online.t_s, same.t_s)
    np.testing.assert_allclose(online.position_m, same.position_m, atol=1e-9)


def test_overlap_noise_model_inflates_by_the_overlap_and_simulated_correlation():
    cfg = BackendConfig(noise_model="overlap", noise_hz=1.0, window_s=0.5)
    assert effective_sigma_hz(cfg, 0.05) == pytest.approx(np.sqrt(10.0))
    e = overlap_correlated_noise(np.random.default_rng(0), (200000,), 2.0, 10)
    assert np.std(e) == pytest.approx(2.0, rel=0.02)
    for lag in (1, 5, 10):
        r = np.corrcoef(e[:-lag], e[lag:])[0, 1]
        assert r == pytest.approx(max(0.0, 1 - lag / 10), abs=0.02)


def test_enu_to_geodetic():
    o = Origin(22.6025, 113.9968, 40.0)
    lat, lon, alt = enu_to_geodetic(np.array([[0.0, 0.0, 0.0], [0.0, 1000.0, 0.0],
                                              [1000.0, 0.0, 10.0]]), o)
    assert lat[0] == pytest.approx(22.6025, abs=1e-10) and alt[0] == pytest.approx(40.0, abs=1e-6)
    # one km north ~ 1000 / 110 760 deg at this latitude (meridian radius of curvature)
    assert (lat[1] - lat[0]) * 110760 == pytest.approx(1000.0, rel=2e-3)
    assert (lon[2] - lon[0]) * 111320 * np.cos(np.radians(22.6025)) == pytest.approx(1000.0, rel=3e-3)
    assert alt[2] == pytest.approx(50.0 + 1000.0**2 / (2 * 6.378e6), abs=0.01)


def test_online_covariance_holds_the_live_hypotheses_spread():
    """While two start-up modes live, the emitted covariance is the Gaussian sum's
    second moment about the active mode: P + w (mu - p)(mu - p)^T, w = e^-dr / (1 + e^-dr)."""
    from dtrack.backend.models import StateGrid
    from dtrack.backend.online import OnlineTracker
    site, _, _ = _case("L", seed=1)
    tr = OnlineTracker(site, BackendConfig())
    tr.dim, tr.grid = 2, StateGrid(0.0, 0.05, 20)
    other = np.zeros((10, 4))
    other[:, 0] = 30.0 + np.arange(10)      # x = 30 m + 1 m per state
    other[:, 2] = 20.0                      # vx = 20 m/s (1 m per 0.05 s state)
    tr._hyps = [Hypothesis(np.zeros((10, 4)), 100.0, 100.0), Hypothesis(other, 101.5, 101.5)]
    tr._active = 0
    p, v, P0 = np.array([1.0, 2.0]), np.array([0.5, 0.0]), np.diag([0.3, 0.2])
    w = np.exp(-1.5) / (1 + np.exp(-1.5))
    for k, mu in ((4, np.array([34.0, 0.0])), (14, np.array([44.0, 0.0]))):  # 14: past its end
        pe, ve, C = tr._mixture(k, p, v, P0)
        np.testing.assert_array_equal(pe, p)
        np.testing.assert_array_equal(ve, v)
        np.testing.assert_allclose(C, P0 + w * np.outer(mu - p, mu - p), rtol=1e-12)
    tr._hyps = tr._hyps[:1]
    np.testing.assert_array_equal(tr._mixture(4, p, v, P0)[2], P0)


def test_three_d_staged_continuation_stays_on_the_true_branch():
    """3-D: continuing the true first 6 s over the whole flight in stages and
    solving ends near the truth (a single dead-reckoned tail drifted ~20 m in height
    and LM ended in a wrong minimum, cost 1133.5 against 1009.7)."""
    site, flight, meas = _case("L", "3d", seed=0)
    cfg = BackendConfig()
    problem = build_problem(site, meas, cfg)
    head = problem.subset(float(problem.t_s.min()) + cfg.init_horizon_s)
    xh = levenberg_marquardt(head, _true_states(head, flight)).x
    x0 = extend_by_dead_reckoning(problem, xh)
    assert x0.shape == (problem.n_states, 6)
    sol = levenberg_marquardt(problem, x0)
    truth = _true_states(problem, flight)
    assert np.abs(sol.x[:, :3] - truth[:, :3]).max() < 5.0
    assert sol.x[:, 2].min() > 0.0
