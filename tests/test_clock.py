"""Clock offsets estimated with the track, and receivers on their own instant grids (issue 11).

The truth is the simulator's (independent of the tracker): stamps shifted by
a known clock offset, windows on per-receiver grid phases."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from dtrack.backend.batch import levenberg_marquardt, marginal_covariances
from dtrack.backend.clock import (PROFILE_CHECK_FLOOR, ClockEstimate, check_profile, offsets_bound,
                                  profile_check_scale, recheck_offsets)
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import build_problem
from dtrack.backend.models import infer_step_s
from dtrack.backend.tracker import track_measurements
from dtrack.evaluate.metrics import bound_error_quantile_m, error_quantile_m, position_errors_m
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers
from dtrack.sim.doppler import truth_of
from dtrack.types import DopplerMeasurements
from factors import C, P, V


def _case(flight, site, seed, **sim):
    s, f, rng = Scenario(flight, site, seed).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(**sim))
    return s, f, meas


def _first(meas, t_max_s):
    keep = meas.t_s <= t_max_s
    return DopplerMeasurements(meas.t_s[keep], meas.receiver[keep], meas.doppler_hz[keep])


def test_clocked_linearisation_equals_gtsam_and_marginals_the_dense_inverse():
    """The vectorised problem with free offsets (interpolated windows, laid out for
    other offsets than the current ones) against the GTSAM factors: cost, normal
    matrix, gradient; and the Schur-complement marginals against a dense inverse."""
    site, flight, meas = _case("V", "paper", 2, clock_offsets_s=(0.0, 0.3, -0.2))
    meas = _first(meas, 3.0)
    offsets = np.array([0.0, 0.3, -0.2])
    pr = build_problem(site, meas, BackendConfig(robust="huber"), clock_s=offsets + [0, 0.013, 0.021],
                       clock_free=[False, True, True]).with_clock(offsets + [0, 0.03, -0.01])
    t = pr.grid.t_s
    x = np.column_stack([flight.position_at(t)[:, :2], flight.velocity_at(t)[:, :2]])
    x = x + np.random.default_rng(0).normal(0, 0.05, x.shape)
    A, b, cost = pr.linearize(x)
    g, vals = pr.graph(), pr.values(x)
    assert cost == pytest.approx(g.error(vals), rel=1e-10)
    order = gtsam.Ordering()
    for k in range(pr.n_states):
        order.push_back(P(k))
        order.push_back(V(k))
    for r in pr.free_receivers:
        order.push_back(C(r))
    Ag, bg = g.linearize(vals).jacobian(order)
    np.testing.assert_allclose((A.T @ A).toarray(), Ag.T @ Ag, atol=1e-8 * np.abs(Ag.T @ Ag).max())
    np.testing.assert_allclose(A.T @ b, -(Ag.T @ bg), atol=1e-8 * np.abs(Ag.T @ bg).max())
    relaid = pr.relaid()
    cov, clock_cov = marginal_covariances(relaid, x, with_clock=True)
    A2, _, _ = relaid.linearize(x)
    full = np.linalg.inv((A2.T @ A2).toarray())
    s = relaid.state_size
    for k in (0, relaid.n_states // 2, relaid.n_states - 1):
        np.testing.assert_allclose(cov[k], full[k * s:(k + 1) * s, k * s:(k + 1) * s], rtol=1e-6)
    np.testing.assert_allclose(clock_cov, full[-2:, -2:], rtol=1e-6)


def test_an_offset_of_0_3_s_is_recovered_with_an_honest_sigma_and_the_noise_unknown():
    """A receiver whose clock runs 0.3 s ahead, on a curving four-receiver flight at
    0.05 Hz (a strong echo) that the tracker is not told: the coarse scan, the joint
    solve and the calibration with the offsets on find the offset within 3 of its
    sigmas (under 10 ms), the other offsets within 3 of theirs; an offset reported
    observable lies within 10 ms; the noise is estimated to 20 %; the track stays as
    good as with true clocks."""
    offsets = (0.0, 0.3, 0.0, 0.0)
    site, flight, meas = _case("U", "four-receivers", 3, noise_hz=0.05, clock_offsets_s=offsets)
    meas = _first(meas, 14.0)
    cfg = BackendConfig(mode="batch", estimate_clock_offsets=True, clock_search_s=0.5)
    result = track_measurements(site, meas, cfg)
    clock = result.clock
    assert clock.offsets_s["rx1"] == 0.0
    for rid, true_s in zip(("rx2", "rx3", "rx4"), offsets[1:]):
        sigma = clock.sigmas_s[rid]
        assert abs(clock.estimates_s[rid] - true_s) < 3 * sigma, (rid, clock.estimates_s[rid], sigma)
        assert (rid in clock.offsets_s) == (sigma <= cfg.clock_max_sigma_s)
        if rid in clock.offsets_s:
            assert abs(clock.offsets_s[rid] - true_s) < 0.010
    assert clock.sigmas_s["rx2"] < 0.010
    calib = result.calibration
    assert calib.estimated_noise
    np.testing.assert_allclose(calib.noise_hz, 0.05, rtol=0.2)
    truth = truth_of(flight, 0.05, planar=False)
    _, err = position_errors_m(result.track, truth)
    _, _, true_meas = _case("U", "four-receivers", 3, noise_hz=0.05)
    base = track_measurements(site, _first(true_meas, 14.0), BackendConfig(mode="batch"))
    _, err0 = position_errors_m(base.track, truth)
    assert error_quantile_m(err, 0.9) < 1.2 * error_quantile_m(err0, 0.9) + 0.02
    summary = clock.summary()
    assert set(summary["clock_offsets_s"]) | set(summary["clock_offsets_unobservable"]) == {"rx1", "rx2", "rx3", "rx4"}


def test_recheck_finds_an_offset_the_joint_solve_started_0_25_s_from():
    """rx2's clock runs 0.3 s ahead; the track is solved with it held at 0.55 s (a
    wrong basin: a quarter of a second away, its track bent towards it).  The recheck
    scans rx2 against the track of the other three receivers, starts a joint solve
    from that scan's minimum, keeps it for its lower cost, and ends in the minimum
    that a joint solve from the true offsets and the true track reaches."""
    truth_s = 0.3
    site, flight, meas = _case("U", "four-receivers", 3, noise_hz=0.05, clock_offsets_s=(0.0, truth_s, 0.0, 0.0))
    meas = _first(meas, 10.0)
    cfg = BackendConfig(mode="batch", noise_hz=0.05, estimate_clock_offsets=True)
    free = [False, True, True, True]
    pr = build_problem(site, meas, cfg, clock_s=np.array([0.0, truth_s + 0.25, 0.0, 0.0]), clock_free=free)
    t = pr.grid.t_s
    x0 = np.column_stack([flight.position_at(t)[:, :2], flight.velocity_at(t)[:, :2]])
    held = replace(pr, clock_free=None, clock_interp=pr.clock_free)
    x = levenberg_marquardt(held, x0).x
    est = ClockEstimate("rx1")
    pr2, x2, moved = recheck_offsets(site, pr, x, est)
    assert moved
    before, start, kept = est.rechecks["rx2"]
    assert before == pytest.approx(truth_s + 0.25) and kept
    assert abs(start - truth_s) < 0.05  # the scan against the others' track
    assert pr2.cost(x2) < pr.cost(x)
    right = build_problem(site, meas, cfg, clock_s=np.array([0.0, truth_s, 0.0, 0.0]), clock_free=free)
    t = right.grid.t_s
    sol = levenberg_marquardt(right, np.column_stack([flight.position_at(t)[:, :2], flight.velocity_at(t)[:, :2]]))
    np.testing.assert_allclose(pr2.clocks, sol.clock_s, atol=0.001)
    assert pr2.cost(x2) == pytest.approx(sol.cost, rel=1e-3)


def test_a_short_flight_reports_its_offsets_as_unobservable():
    """Six seconds of a V flight at 1 Hz do not fix two offsets to 10 ms: summary.json
    names them unobservable with why, and gives no value for them."""
    site, _, meas = _case("V", "paper", 1, clock_offsets_s=(0.0, 0.05, -0.03))
    result = track_measurements(site, _first(meas, 6.0),
                                BackendConfig(mode="batch", estimate_clock_offsets=True, clock_search_s=0.2))
    summary = result.clock.summary()
    assert set(summary["clock_offsets_unobservable"]) == {"rx2", "rx3"}
    assert all(summary["clock_offsets_unobservable"].values())
    assert summary["clock_offsets_s"] == {"rx1": 0.0}
    # the sigmas said so: above the threshold (or no finite sigma at all)
    for rid in ("rx2", "rx3"):
        sigma = summary["clock_offset_sigmas_s"][rid]
        assert sigma is None or sigma > BackendConfig().clock_max_sigma_s


def test_unaligned_grids_give_the_aligned_track():
    """Four receivers each on its own instant grid: the state grid is the receivers'
    spacing (not the phases between them), and the track equals the aligned one's
    within its own sigma."""
    phases = (0.0, 0.013, 0.029, 0.041)
    site, flight, aligned = _case("L", "four-receivers", 2)
    _, _, unaligned = _case("L", "four-receivers", 2, grid_offsets_s=phases)
    assert infer_step_s(unaligned.t_s, unaligned.receiver) == pytest.approx(0.05)
    cfg = BackendConfig(mode="batch")
    ra, ru = track_measurements(site, aligned, cfg), track_measurements(site, unaligned, cfg)
    assert ru.problem.grid.step_s == pytest.approx(0.05)
    assert abs(ru.problem.n_states - ra.problem.n_states) <= 2
    truth = truth_of(flight, 0.05, planar=False)
    _, ea = position_errors_m(ra.track, truth)
    _, eu = position_errors_m(ru.track, truth)
    assert error_quantile_m(eu, 0.9) < 1.1 * error_quantile_m(ea, 0.9)
    # the same instants (the grids start at the first Doppler, rx1's in both): within a sigma
    k = min(ra.problem.n_states, ru.problem.n_states)
    assert np.allclose(ra.track.t_s[:k], ru.track.t_s[:k])
    d = np.linalg.norm(ra.track.position_m[:k] - ru.track.position_m[:k], axis=1)
    sigma = np.sqrt(np.trace(ra.track.covariance_m2[:k], axis1=1, axis2=2))
    assert np.quantile(d / sigma, 0.9) < 1.0


def test_unaligned_grids_online():
    """Online mode on unaligned grids runs (the issue's IndexError) and its smoothed track
    is the batch one's."""
    site, _, meas = _case("V", "paper", 2, grid_offsets_s=(0.0, 0.017, 0.033))
    meas = _first(meas, 6.0)
    online = track_measurements(site, meas, BackendConfig(mode="online"))
    batch = track_measurements(site, meas, BackendConfig(mode="batch"))
    assert online.problem.grid.step_s == pytest.approx(0.05)
    k = min(len(online.track.t_s), len(batch.track.t_s))
    assert np.abs(online.track.position_m[:k] - batch.track.position_m[:k]).max() < 0.05


def test_clock_estimation_is_declared_and_off_by_default():
    cfg = BackendConfig()
    assert cfg.estimate_clock_offsets is False
    assert cfg.clock_prior_std_s == 1.0
    assert 3 * cfg.clock_max_sigma_s == pytest.approx(0.010)  # reported: within 10 ms at 3 sigma
    with pytest.raises(Exception, match="clock_prior_std_s"):
        BackendConfig(clock_prior_std_s=0.0)


def test_profile_check_keeps_a_quadratic_profile_and_widens_a_flat_one():
    """Two correlated offsets whose profile is exactly the quadratic of their
    information: read along each covariance column it rises by k^2 / 2, so the
    information is kept.  A profile that turns flat beyond one sigma of offset 0
    (a second basin as low as the quadratic's 0.8 at 1.3 sigma) widens that
    offset's sigma to the secant's and keeps the correlation; a lower point is
    handed back."""
    J = np.array([[400.0, -300.0], [-300.0, 900.0]])  # s^-2
    quad = lambda d: (0.5 * d @ J @ d, None)  # noqa: E731
    info, lowest, scales = check_profile(J, quad)
    np.testing.assert_allclose(info, J, rtol=1e-12)
    np.testing.assert_allclose(scales, 1.0)
    assert lowest is None
    cov = np.linalg.inv(J)
    s0 = np.sqrt(cov[0, 0])

    def flat(d):  # along offset 0 the profile stops rising beyond 1.3 sigma of it
        u = d[0] / s0
        rise = 0.5 * d @ J @ d
        return (min(rise, 0.5 * 1.3 ** 2) if abs(u) > 1.0 else rise), None

    info2, lowest, scales = check_profile(J, flat, k_sigmas=(1.5, 3.0))
    assert lowest is None
    # the point 3 sigma out rises only 0.845: the sigma whose quadratic rises that much there
    assert scales[0] == pytest.approx(3.0 / np.sqrt(2 * 0.5 * 1.3 ** 2), rel=1e-9)
    cov2 = np.linalg.inv(info2)
    assert np.sqrt(cov2[0, 0]) == pytest.approx(scales[0] * s0, rel=1e-9)
    corr = lambda c: c[0, 1] / np.sqrt(c[0, 0] * c[1, 1])  # noqa: E731
    assert corr(cov2) == pytest.approx(corr(cov), rel=1e-9)
    # a basin lower than the minimum two sigmas out: widened to the floor, and handed back
    lower = lambda d: ((-1.0 if 2.5 < d[1] / np.sqrt(cov[1, 1]) < 3.5 else 0.5 * d @ J @ d), "there")  # noqa: E731
    _, lowest, scales = check_profile(J, lower)
    assert lowest is not None and lowest[1] == "there"
    assert scales[1] == pytest.approx(3.0 / np.sqrt(2 * PROFILE_CHECK_FLOOR))
    assert profile_check_scale([2.0, 8.0], [2.0, 4.0]) == 1.0  # a faster rise never narrows


def test_offsets_bound_matches_the_tracked_sigmas_and_costs_the_track():
    """The Cramer-Rao bound with the offsets free, at the truth, against the
    tracker's profile sigmas at its estimate (two computations: Fisher information
    at the true states, the exact Hessian of the profile at the solution): within
    a factor 2 on a 0.05 Hz four-receiver flight; and the bound with the offsets
    free is above the one with them known at every instant."""
    site, flight, meas = _case("U", "four-receivers", 3, noise_hz=0.05)
    meas = _first(meas, 14.0)
    cfg = BackendConfig(mode="batch", estimate_clock_offsets=True, clock_search_s=0.5)
    result = track_measurements(site, meas, cfg)
    truth = truth_of(flight, 0.05, planar=False)
    known, free, clock_m2 = offsets_bound(site, meas, truth, result.problem, result.calibration)
    assert np.all(np.trace(free, axis1=1, axis2=2) >= np.trace(known, axis1=1, axis2=2) * (1 - 1e-9))
    assert bound_error_quantile_m(free, 0.9) > bound_error_quantile_m(known, 0.9)
    bound_sigma = np.sqrt(np.diag(clock_m2))
    tracked = np.array([result.clock.sigmas_s[r] for r in ("rx2", "rx3", "rx4")])
    assert np.all(tracked > 0.5 * bound_sigma) and np.all(tracked < 2.0 * bound_sigma), (tracked, bound_sigma)
