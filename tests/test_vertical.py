"""The vertical motion of a "fixed-altitude" flight in the 2-D tracker (issues 9, 11, 16):
its Doppler sensitivity, its window variance, the factor sigmas and its estimate from the data."""

from __future__ import annotations

import numpy as np
import pytest

from dtrack import geometry
from dtrack.backend.batch import levenberg_marquardt
from dtrack.backend.calibration import calibrate
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import build_problem
from dtrack.backend.models import (VerticalMotion, measurement_times_s, predict_doppler,
                                   vertical_velocity_sensitivity)
from dtrack.backend.noise import resolve_noise
from dtrack.sim import make_flight, make_site
from dtrack.sim.doppler import mean_dopplers_hz
from dtrack.sim.trajectories import Trajectory
from dtrack.types import DopplerMeasurements

WINDOW_S, HOP_S = 0.5, 0.05


def _awkward_points(rng, site):
    """Window ends near a receiver, near the baseline, at zero velocity, off the grid."""
    arr = site.receiver_arrays()
    rx, ill, lam = arr.receiver_m[0], arr.illuminator_m[0], float(arr.wavelength_m[0])
    alt = site.target_altitude_m
    out = []
    for p in (rx[:2] + [0.3, -0.2], 0.5 * (rx[:2] + ill[:2]) + [0.1, 0.1], rng.uniform(-40, 40, 2),
              rng.uniform(-40, 40, 2)):
        v = rng.normal(0, 4, 2) if len(out) != 2 else np.zeros(2)
        pa = np.r_[p, alt]
        va = np.r_[v, 0.0]
        pb = pa + WINDOW_S * va + np.r_[rng.normal(0, 0.2, 2), 0.0]
        out.append((pa, va, pb, va + np.r_[rng.normal(0, 0.3, 2), 0.0], rng.uniform(-0.02, 0.02),
                    rng.uniform(-0.02, 0.02), ill, rx, lam))
    return out


def test_vertical_sensitivity_is_the_numerical_derivative_of_the_chord():
    """dh/dv_z: the window's ends at -+ v_z T/2 about the known altitude (numerical, central)."""
    rng = np.random.default_rng(11)
    site = make_site("paper", 10.0)
    for pa, va, pb, vb, da, db, ill, rx, lam in _awkward_points(rng, site):
        g = vertical_velocity_sensitivity(pa, va, pb, vb, da, db, ill, rx, lam, WINDOW_S)
        eps = 1e-4
        up, down = np.array([0, 0, eps * WINDOW_S / 2]), np.array([0, 0, -eps * WINDOW_S / 2])
        h_plus, _ = predict_doppler(pa + down, va, pb + up, vb, da, db, ill, rx, lam, WINDOW_S)
        h_minus, _ = predict_doppler(pa + up, va, pb + down, vb, da, db, ill, rx, lam, WINDOW_S)
        numeric = (h_plus - h_minus) / (2 * eps)
        assert abs(g - numeric) <= 1e-5 * max(1.0, abs(numeric))
        # the closed form of the docstring: the mean of the ends' -(u_tx + u_rx)_z / lam
        qa, qb = pa + da * va, pb + db * vb
        _, ga = geometry.bistatic_range_gradient(qa, ill, rx)
        _, gb = geometry.bistatic_range_gradient(qb, ill, rx)
        assert g == pytest.approx(-(ga[2] + gb[2]) / (2 * lam), rel=1e-9, abs=1e-12)
        # instantaneous Dopplers: d f / d v_z of the geometry
        f0, _, jv = geometry.bistatic_doppler_jacobians(pa, va, ill, rx, lam)
        g0 = vertical_velocity_sensitivity(pa, va, pa, va, 0.0, 0.0, ill, rx, lam, 0.0)
        f1, _, _ = geometry.bistatic_doppler_jacobians(pa, va + [0, 0, 1e-3], ill, rx, lam)
        assert g0 == pytest.approx(jv[2]) and g0 == pytest.approx((f1 - f0) / 1e-3, rel=1e-6)


def test_window_variance_matches_a_simulated_gauss_markov_velocity():
    """C(0): the variance of 0.5 s means of an OU velocity, against an exact OU simulation."""
    rng = np.random.default_rng(5)
    vm = VerticalMotion(sigma_mps=0.5, tau_s=1.0)
    dt, n = 0.005, 400_000                      # 2000 s
    a = np.exp(-dt / vm.tau_s)
    w = rng.standard_normal(n) * vm.sigma_mps * np.sqrt(1 - a * a)
    v = np.empty(n)
    v[0] = rng.standard_normal() * vm.sigma_mps
    for i in range(1, n):                       # exact discretisation of the OU process
        v[i] = a * v[i - 1] + w[i]
    per = int(round(WINDOW_S / dt))
    means = v[: n // per * per].reshape(-1, per).mean(axis=1)
    assert np.var(means) == pytest.approx(vm.window_variance_mps2(WINDOW_S), rel=0.12)
    assert vm.window_variance_mps2(0.0) == pytest.approx(0.25)
    # a window much shorter than tau sees the velocity itself; a longer one averages it down
    assert vm.window_variance_mps2(1e-4) == pytest.approx(0.25, rel=1e-3)
    assert vm.window_variance_mps2(20.0) < 0.25 * 2 * vm.tau_s / 20.0 * 1.01


def _bobbing(flight: Trajectory, amplitude_m: float, period_s: float) -> Trajectory:
    """The flight with a vertical oscillation ``z += a sin(2 pi t / P)``."""
    w = 2 * np.pi / period_s
    p, v = flight.position_m.copy(), flight.velocity_mps.copy()
    p[:, 2] += amplitude_m * np.sin(w * flight.t_s)
    v[:, 2] += amplitude_m * w * np.cos(w * flight.t_s)
    return Trajectory(flight.t_s, p, v, flight.name)


def _measure(site, flight, noise_hz, rng):
    t = measurement_times_s(flight.duration_s, WINDOW_S, HOP_S)
    clean = mean_dopplers_hz(site, flight, t, WINDOW_S)
    ids = np.array(site.receiver_ids)
    ii, kk = np.nonzero(np.ones_like(clean, dtype=bool))
    return DopplerMeasurements(t[kk], ids[ii], (clean + noise_hz * rng.standard_normal(clean.shape))[ii, kk])


def _problem_at_truth(site, flight, meas, config):
    config = resolve_noise(config, capture=False)
    pr = build_problem(site, meas, config)
    t = pr.grid.t_s
    x = np.hstack([flight.position_at(t)[:, :2], flight.velocity_at(t)[:, :2]])
    return pr, levenberg_marquardt(pr, x).x


def test_factor_sigmas_carry_the_vertical_error_and_nothing_without_it():
    rng = np.random.default_rng(2)
    site = make_site("paper", 10.0)
    flight = make_flight("curve", rng, duration_s=6.0)
    meas = _measure(site, flight, 0.3, rng)
    pr, x = _problem_at_truth(site, flight, meas, BackendConfig(noise_hz=0.3, robust="none"))
    vm = pr.vertical
    assert vm == VerticalMotion(0.5, 1.0)                  # the configured physical default
    assert np.array_equal(pr.sigma_hz, np.full(pr.n_measurements, 0.3))  # no track yet: noise only
    pv = pr.with_vertical(x)
    # independently: each Doppler's window ends at the track, the gradient's z by geometry
    lay, d = pr.layout, 2
    qa = geometry.lift_planar(x[lay.start_index, :d] + lay.start_offset_s[:, None] * x[lay.start_index, d:], 10.0)
    qb = geometry.lift_planar(x[lay.end_index, :d] + lay.end_offset_s[:, None] * x[lay.end_index, d:], 10.0)
    _, ga = geometry.bistatic_range_gradient(qa, pr.illuminator_m, pr.receiver_m)
    _, gb = geometry.bistatic_range_gradient(qb, pr.illuminator_m, pr.receiver_m)
    g = -(ga[:, 2] + gb[:, 2]) / (2 * pr.wavelength_m)
    c0 = 2 * 0.25 * (1.0 / WINDOW_S) ** 2 * (WINDOW_S - 1.0 + np.exp(-WINDOW_S))
    np.testing.assert_allclose(pv.sigma_hz, np.sqrt(0.09 + c0 * g ** 2), rtol=1e-9)
    np.testing.assert_array_equal(pv.noise_sigma, np.full(pr.n_measurements, 0.3))
    # the online factors of the same Dopplers at the same states carry the same sigmas
    some = np.arange(0, pr.n_measurements, 37)
    sub = DopplerMeasurements(meas.t_s[some], meas.receiver[some], meas.doppler_hz[some])
    factors = pv.doppler_factors_of(sub, x=x)
    sig = [f.noiseModel().sigmas()[0] for f in factors]
    np.testing.assert_allclose(sig, pv.sigma_hz[some], rtol=1e-12)
    # none configured, or a selection of it: the same numbers as without the model
    p0 = build_problem(site, meas, BackendConfig(noise_hz=0.3, vertical_speed_std_mps=0.0))
    assert p0.vertical is None and p0.with_vertical(x) is p0
    keep = np.arange(pr.n_measurements) % 3 == 0
    sel = pv.select(keep)
    np.testing.assert_array_equal(sel.with_vertical(x).sigma_hz, pv.sigma_hz[keep])
    np.testing.assert_array_equal(sel.vertical_gain, pv.vertical_gain[keep])


@pytest.mark.parametrize("amplitude_m", [0.0, 0.15])
def test_vertical_speed_estimated_from_the_residuals(amplitude_m):
    """A level flight gets exactly no vertical motion (the 3-standard-error test); one
    bobbing +-0.15 m every 2 s (0.33 m/s rms) gets one near what its windows see."""
    rng = np.random.default_rng(7)
    site = make_site("paper", 10.0)
    flight = _bobbing(make_flight("curve", rng, duration_s=20.0), amplitude_m, 2.0)
    meas = _measure(site, flight, 0.2, rng)
    pr, x = _problem_at_truth(site, flight, meas, BackendConfig(noise_hz=0.2, vertical_speed_std_mps=0.0))
    pr = build_problem(site, meas, resolve_noise(BackendConfig(noise_hz=0.2), capture=False))
    out, _, cal = calibrate(pr.with_vertical(x), x, estimate_noise=False, estimate_motion=False,
                            noise_model="independent", estimate_vertical=True)
    if amplitude_m == 0:
        assert cal.vertical_speed_std_mps == 0.0
        np.testing.assert_array_equal(out.sigma_hz, np.full(pr.n_measurements, 0.2))
    else:
        vz_rms = amplitude_m * 2 * np.pi / 2.0 / np.sqrt(2)
        # the window mean of a 2 s cosine keeps sinc(T / P) of it; C(0) / sigma^2 at tau = 1 s
        seen = vz_rms * np.sinc(WINDOW_S / 2.0) / np.sqrt(VerticalMotion(1.0, 1.0).window_variance_mps2(WINDOW_S))
        # the track takes up part of it (one redundant Doppler per instant)
        assert 0.4 * seen < cal.vertical_speed_std_mps < 1.2 * seen
        assert cal.to_dict()["vertical_speed_std_mps"] == cal.vertical_speed_std_mps
        assert np.all(out.sigma_hz > 0.2)


def test_batch_estimates_the_vertical_motion_and_does_not_trust_the_track():
    """End to end in batch: the bobbing flight's vertical motion is found and named in ``why``."""
    from dtrack.backend.tracker import track_measurements
    rng = np.random.default_rng(8)
    site = make_site("paper", 10.0)
    flight = _bobbing(make_flight("curve", rng, duration_s=15.0), 0.15, 2.0)
    res = track_measurements(site, _measure(site, flight, 0.2, rng), BackendConfig(mode="batch", noise_hz=0.2))
    assert res.calibration.estimated_vertical and res.calibration.vertical_speed_std_mps > 0.15
    trusted, why = res.trust(BackendConfig(mode="batch", noise_hz=0.2))
    assert not trusted and any("moves vertically" in w for w in why)
    assert np.all(res.problem.sigma_hz > 0.2)
