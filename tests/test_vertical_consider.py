"""The vertical motion in the 2-D track's covariance (issue 9): the draws of its window
means, the consider covariance against a dense computation, and a real-dynamics flight."""

from __future__ import annotations

import numpy as np
import pytest

from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import robust_weight_and_loss
from dtrack.backend.integrity import ou_window_means, vertical_consider_covariance
from dtrack.backend.models import VerticalMotion
from dtrack.backend.tracker import track_measurements
from dtrack.evaluate.metrics import truth_at
from dtrack.io.site import read_site
from dtrack.io.tables import read_dopplers, read_truth
from dtrack.sim import make_flight, make_site
from dtrack.sim.scenes import draw_scene, write_scene_case

from test_vertical import WINDOW_S, _measure, _problem_at_truth


def _window_mean_covariance(delta_s, window_s, sigma_mps, tau_s):
    r"""Covariance of two window means of an OU velocity whose centres are ``delta_s`` apart,
    by the overlap form ``(sigma^2 / T^2) \int e^{-|r| / tau} (T - |r - delta|)_+ dr``
    (fine trapezoid; independent of the draws)."""
    out = []
    for d in np.atleast_1d(delta_s):
        r = np.linspace(d - window_s, d + window_s, 20001)
        f = np.exp(-np.abs(r) / tau_s) * np.maximum(window_s - np.abs(r - d), 0.0)
        out.append(sigma_mps ** 2 / window_s ** 2 * np.trapezoid(f, r))
    return np.array(out)


def test_window_means_have_the_gauss_markov_variance_and_correlation():
    vm = VerticalMotion(0.5, 1.0)
    t = np.array([0.0, 0.05, 0.3, 1.0, 2.5])
    m = ou_window_means(t, WINDOW_S, vm.sigma_mps, vm.tau_s, 40_000, np.random.default_rng(1))
    c = (m @ m.T) / m.shape[1]
    # the variance of a window mean: C(0) of VerticalMotion (SE of a variance: sqrt(2/40000) = 0.7 %)
    assert np.diag(c) == pytest.approx(np.full(5, vm.window_variance_mps2(WINDOW_S)), rel=0.04)
    exact = _window_mean_covariance(t[1:] - t[0], WINDOW_S, vm.sigma_mps, vm.tau_s)
    assert c[0, 1:] == pytest.approx(exact, rel=0.06, abs=0.004)
    # a window of 0: the velocity itself, correlated as exp(-|s| / tau)
    p = ou_window_means(t, 0.0, vm.sigma_mps, vm.tau_s, 40_000, np.random.default_rng(2))
    cp = (p @ p.T) / p.shape[1]
    assert cp[0] == pytest.approx(0.25 * np.exp(-(t - t[0]) / vm.tau_s), rel=0.05, abs=0.004)


def test_consider_covariance_is_the_dense_linear_response_to_the_vertical_motion():
    """``S Sigma_m S^T`` with ``S = H^-1 A_D^T diag(s g)`` formed densely, ``Sigma_m`` by quadrature."""
    rng = np.random.default_rng(4)
    site = make_site("paper", 10.0)
    flight = make_flight("curve", rng, duration_s=5.0)
    meas = _measure(site, flight, 0.3, rng)
    pr, x = _problem_at_truth(site, flight, meas, BackendConfig(noise_hz=0.3))
    A, _, _ = pr.linearize(x)
    A = A.toarray()
    m = pr.n_measurements
    err, _ = pr.doppler_residuals(x)
    w, _ = robust_weight_and_loss(err / pr.sigma_hz, pr.config.robust, pr.config.robust_k)
    S = np.linalg.solve(A.T @ A, A[:m].T * (np.sqrt(w) / pr.sigma_hz * pr.vertical_gains(x)))
    dt = np.round((pr.t_s[:, None] - pr.t_s[None, :]) / 0.005).astype(int)   # stamps on a 50 ms hop
    lags = np.unique(np.abs(dt))
    table = dict(zip(lags, _window_mean_covariance(lags * 0.005, WINDOW_S, 0.5, 1.0)))
    sigma_m = np.vectorize(table.get)(np.abs(dt))
    dense = S @ sigma_m @ S.T
    n, s = pr.n_states, pr.state_size
    blocks = np.stack([dense[k * s:(k + 1) * s, k * s:(k + 1) * s] for k in range(n)])
    mc = vertical_consider_covariance(pr, x, 0.5, 1.0, draws=4000)
    var_mc, var_dense = np.einsum("nii->ni", mc), np.einsum("nii->ni", blocks)
    # each variance from 4000 draws: relative SE sqrt(2/4000) = 2.2 %; 5 of them
    assert var_mc == pytest.approx(var_dense, rel=0.11)
    assert np.all(var_dense[:, :2] > 0)
    # none without a vertical motion; the default draws are reproducible
    assert np.all(vertical_consider_covariance(pr, x, 0.0, 1.0) == 0)
    np.testing.assert_array_equal(vertical_consider_covariance(pr, x, 0.5, 1.0),
                                  vertical_consider_covariance(pr, x, 0.5, 1.0))


def test_a_short_real_dynamics_flight_is_held_by_its_covariance_only_with_the_vertical_motion(tmp_path):
    """Scenes-bench seed 33 (7 s of a real multirotor, V, 4 receivers; its 0.3 m/s rms vertical
    velocity not detected in the residuals): every smoothed instant was beyond 3 sigmas
    (1.3 m off, sigmas of 0.1-0.5 m)."""
    scene = draw_scene(33, "real")
    write_scene_case(tmp_path, scene)
    site = read_site(tmp_path / "site.json")
    meas = read_dopplers(tmp_path / "dopplers.csv", site.receiver_ids)
    truth = read_truth(tmp_path / "truth.csv")
    shares = {}
    for on in (False, True):
        r = track_measurements(site, meas, BackendConfig(mode="batch", noise_hz=scene.noise_hz,
                                                         vertical_consider=on))
        inside, ref = truth_at(r.track, truth)
        e = (r.track.position_m[inside] - ref)[:, :2]
        sig = np.sqrt(np.einsum("nii->ni", r.track.covariance_m2[inside]))[:, :2]
        hpl = np.asarray(r.track.extra["hpl_m"], dtype=float)[inside]
        shares[on] = (float(np.mean(np.any(np.abs(e) > 3 * sig, axis=1))),
                      float(np.mean(np.linalg.norm(e, axis=1) > hpl)))
    assert shares[False][0] > 0.5                  # overconfident without it
    assert shares[True][0] < 0.02 and shares[True][1] == 0.0
