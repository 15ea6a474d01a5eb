"""The bistatic geometry against independent computations."""

import numpy as np
import pytest

from dtrack import geometry as g
from dtrack.sim.trajectories import make_flight

TX = np.array([-150.0, 130.0, 30.0])
RX = np.array([-20.0, -12.0, 1.5])
LAM = g.wavelength_m(1.85e9)


def numerical_gradient(fun, x, h=1e-6):
    x = np.asarray(x, dtype=float)
    out = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        out.flat[i] = (fun(x + e) - fun(x - e)) / (2 * h)
    return out


def awkward_points(rng):
    """Random points plus the awkward ones: at and next to nodes, on the baseline."""
    pts = list(rng.uniform([-30, -30, 5], [30, 30, 20], size=(6, 3)))
    pts += [RX.copy(), RX + 1e-4, RX + [0.0, 0.0, 3e-4], TX + 1e-4]
    pts += [TX + s * (RX - TX) for s in (0.3, 0.9, 0.999)]  # on the baseline
    pts += [RX + 2.0 * (RX - TX) / np.linalg.norm(RX - TX)]  # beyond the receiver, on the line
    return pts


def test_wavelength_and_sensitivity():
    # 1 m/s of bistatic range rate at 1.85 GHz is about 6.2 Hz.
    assert 1 / g.wavelength_m(1.85e9) == pytest.approx(6.171, abs=1e-3)


def test_doppler_is_minus_range_rate_over_lambda_along_a_flight():
    flight = make_flight("V", np.random.default_rng(3), altitude_m=10.0)
    t = np.linspace(1.0, flight.duration_s - 1.0, 200)
    h = 1e-4
    # Finite difference of the path length along the finely sampled path
    r_plus = g.bistatic_range_m(flight.position_at(t + h), TX, RX)
    r_minus = g.bistatic_range_m(flight.position_at(t - h), TX, RX)
    fd_hz = -(r_plus - r_minus) / (2 * h) / LAM
    f_hz = g.bistatic_doppler_hz(flight.position_at(t), flight.velocity_at(t), TX, RX, LAM)
    np.testing.assert_allclose(f_hz, fd_hz, atol=2e-4)
    assert np.abs(f_hz).max() > 1.0  # the flight does move the path


def test_sign_convention_shortening_path_is_positive():
    p = np.array([0.0, 0.0, 10.0])
    toward_both = -((p - TX) / np.linalg.norm(p - TX) + (p - RX) / np.linalg.norm(p - RX))
    assert g.bistatic_doppler_hz(p, toward_both, TX, RX, LAM) > 0
    assert g.bistatic_doppler_hz(p, -toward_both, TX, RX, LAM) < 0


def test_range_matches_euclidean_away_from_nodes():
    rng = np.random.default_rng(0)
    p = rng.uniform(-30, 30, size=(50, 3))
    exact = np.linalg.norm(p - TX, axis=1) + np.linalg.norm(p - RX, axis=1)
    np.testing.assert_allclose(g.bistatic_range_m(p, TX, RX), exact, atol=1e-7)


def test_window_mean_is_mean_of_instantaneous_doppler():
    flight = make_flight("U", np.random.default_rng(5), altitude_m=12.0)
    T = 0.5
    centres = np.linspace(2.0, flight.duration_s - 2.0, 40)
    start, end = flight.position_at(centres - T / 2), flight.position_at(centres + T / 2)
    chord = g.window_mean_doppler_hz(start, end, TX, RX, LAM, T)
    # Independent: average the instantaneous Doppler over the window (Simpson).
    from scipy.integrate import simpson
    tau = np.linspace(-T / 2, T / 2, 2001)
    tt = centres[:, None] + tau
    inst = g.bistatic_doppler_hz(flight.position_at(tt), flight.velocity_at(tt), TX, RX, LAM)
    mean = simpson(inst, x=tau, axis=1) / T
    np.testing.assert_allclose(chord, mean, atol=1e-6)


@pytest.mark.parametrize("planar", [False, True])
def test_doppler_jacobians_match_numerical(planar):
    rng = np.random.default_rng(11)
    for p in awkward_points(rng):
        for v in (rng.normal(size=3) * 3, np.zeros(3), np.array([1.0, -2.0, 0.0])):
            f, jp, jv = g.bistatic_doppler_jacobians(p, v, TX, RX, LAM)
            assert np.isfinite(f) and np.all(np.isfinite(jp)) and np.all(np.isfinite(jv))
            assert f == pytest.approx(g.bistatic_doppler_hz(p, v, TX, RX, LAM))
            h = 1e-8 if np.linalg.norm(p - RX) < 1e-2 or np.linalg.norm(p - TX) < 1e-2 else 1e-6
            num_p = numerical_gradient(lambda x: g.bistatic_doppler_hz(x, v, TX, RX, LAM), p, h)
            num_v = numerical_gradient(lambda x: g.bistatic_doppler_hz(p, x, TX, RX, LAM), v)
            if planar:
                jp, jv, num_p, num_v = g.planar(jp), g.planar(jv), num_p[:2], num_v[:2]
            scale = max(1.0, np.abs(num_p).max())
            np.testing.assert_allclose(jp, num_p, atol=1e-5 * scale, rtol=1e-5)
            np.testing.assert_allclose(jv, num_v, atol=1e-6)


def test_window_jacobians_match_numerical():
    rng = np.random.default_rng(12)
    T = 0.5
    for p in awkward_points(rng):
        q = p + rng.normal(size=3) * 0.5
        f, j_start, j_end = g.window_mean_doppler_jacobians(p, q, TX, RX, LAM, T)
        assert np.all(np.isfinite(j_start)) and np.all(np.isfinite(j_end))
        h = 1e-8 if np.linalg.norm(p - RX) < 1e-2 or np.linalg.norm(p - TX) < 1e-2 else 1e-6
        num_s = numerical_gradient(lambda x: g.window_mean_doppler_hz(x, q, TX, RX, LAM, T), p, h)
        num_e = numerical_gradient(lambda x: g.window_mean_doppler_hz(p, x, TX, RX, LAM, T), q)
        np.testing.assert_allclose(j_start, num_s, atol=1e-4 * max(1, np.abs(num_s).max()))
        np.testing.assert_allclose(j_end, num_e, atol=1e-4 * max(1, np.abs(num_e).max()))


def test_finite_at_a_node_and_zero_velocity():
    f, jp, jv = g.bistatic_doppler_jacobians(RX, np.array([1.0, 0.0, 0.0]), TX, RX, LAM)
    assert np.isfinite(f) and np.all(np.isfinite(jp)) and np.all(np.isfinite(jv))
    # At the receiver its unit vector vanishes: only the illuminator term is left.
    u_tx = (RX - TX) / np.linalg.norm(RX - TX)
    assert f == pytest.approx(-u_tx[0] / LAM, rel=1e-6)
    f0, jp0, _ = g.bistatic_doppler_jacobians(np.array([3.0, 4.0, 10.0]), np.zeros(3), TX, RX, LAM)
    assert f0 == 0.0 and np.all(jp0 == 0.0)


def test_broadcast_over_instants_and_receivers():
    rng = np.random.default_rng(2)
    p = rng.uniform(-20, 20, size=(7, 3))
    v = rng.normal(size=(7, 3))
    rxs = np.array([RX, [8.0, 22.0, 1.5], [21.0, -10.0, 1.5]])
    txs = np.array([TX, TX, [185.0, 90.0, 25.0]])
    lams = g.wavelength_m(np.array([1.85e9, 1.85e9, 1.87e9]))
    f, jp, jv = g.bistatic_doppler_jacobians(p[None], v[None], txs[:, None], rxs[:, None], lams[:, None])
    assert f.shape == (3, 7) and jp.shape == (3, 7, 3) and jv.shape == (3, 7, 3)
    for i in range(3):
        for k in range(7):
            assert f[i, k] == pytest.approx(g.bistatic_doppler_hz(p[k], v[k], txs[i], rxs[i], lams[i]))


def test_lift_planar():
    xy = np.array([[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(g.lift_planar(xy, 10.0), [[1, 2, 10], [3, 4, 10]])
    np.testing.assert_array_equal(g.lift_planar_velocity(xy), [[1, 2, 0], [3, 4, 0]])
