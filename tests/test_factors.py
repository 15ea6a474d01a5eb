"""The bistatic-Doppler factor: residual against the model, Jacobians against
numerical derivatives at awkward points, key layout, shape guard."""

import gtsam
import numpy as np
import pytest

from dtrack import geometry
from dtrack.backend.models import predict_doppler
from factors import C, P, V, DopplerGeometry, clocked_doppler_factor, doppler_factor, guarded_jacobian, noise_model
from factors.bistatic_doppler import factor_keys

TX = np.array([-150.0, 130.0, 30.0])
RX = np.array([-20.0, -12.0, 1.5])
LAM = float(geometry.wavelength_m(1.85e9))


def _values(states):
    vals = gtsam.Values()
    for key, x in states.items():
        vals.insert(key, np.asarray(x, dtype=float))
    return vals


def _numerical_jacobian(factor, vals, key, dim, h=1e-6):
    x0 = vals.atVector(key)
    cols = []
    for j in range(dim):
        out = []
        for s in (+1, -1):
            v2 = gtsam.Values(vals)
            x = x0.copy()
            x[j] += s * h
            v2.update(key, x)
            out.append(factor.unwhitenedError(v2)[0])
        cols.append((out[0] - out[1]) / (2 * h))
    return np.array(cols)[None, :]


def _check_jacobians(factor, vals, dim, rtol=1e-5, atol=1e-6):
    lin = factor.linearize(vals)
    keys = list(factor.keys())
    sigma = 1.0  # unit noise in these tests: whitened == unwhitened
    A = lin.jacobian()[0]
    for i, key in enumerate(keys):
        analytic = A[:, i * dim:(i + 1) * dim] * sigma
        numeric = _numerical_jacobian(factor, vals, key, dim)
        np.testing.assert_allclose(analytic, numeric, rtol=rtol, atol=atol * (1 + np.abs(numeric).max()))


def _awkward_positions(rng, dim):
    """Random points, one 2 cm from the receiver, one on the baseline, one far."""
    pts = [rng.uniform(-30, 30, 3) + [0, 0, 10]]
    pts.append(RX + np.array([0.02, -0.01, 0.005]))
    pts.append(TX + 0.37 * (RX - TX))  # on the illuminator-receiver baseline
    pts.append(np.array([400.0, -300.0, 50.0]))
    if dim == 2:
        return [p[:2] for p in pts]
    return pts


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("offsets", [(0.0, 0.0), (0.013, -0.021)])
def test_chord_factor_jacobians_match_numerical(dim, offsets):
    rng = np.random.default_rng(7 + dim)
    alt = RX[2] if dim == 2 else None  # 2-D at the receiver's height: the awkward plane
    geom = DopplerGeometry(TX, RX, LAM, 0.5, alt)
    for p in _awkward_positions(rng, dim):
        for v in (rng.normal(0, 3, dim), np.zeros(dim)):
            pb = p + 0.5 * v + rng.normal(0, 0.05, dim)
            f = doppler_factor(3.0, geom, 4, 14, offsets[0], offsets[1], noise_model(1.0))
            vals = _values({P(4): p, V(4): v, P(14): pb, V(14): v + 0.1})
            _check_jacobians(f, vals, dim)


@pytest.mark.parametrize("dim", [2, 3])
def test_instantaneous_factor_jacobians_match_numerical(dim):
    rng = np.random.default_rng(3)
    geom = DopplerGeometry(TX, RX, LAM, 0.0, 10.0 if dim == 2 else None)
    for p in _awkward_positions(rng, dim):
        for v in (rng.normal(0, 3, dim), np.zeros(dim)):
            f = doppler_factor(-2.0, geom, 5, 5, 0.0, 0.0, noise_model(1.0))
            assert list(f.keys()) == [P(5), V(5)]
            _check_jacobians(f, _values({P(5): p, V(5): v}), dim)


def test_same_state_at_both_ends_sums_jacobians():
    """a == b with offsets: one P and one V key, derivative of the whole chord."""
    geom = DopplerGeometry(TX, RX, LAM, 0.5, None)
    f = doppler_factor(1.0, geom, 3, 3, -0.25, 0.25, noise_model(1.0))
    assert list(f.keys()) == [P(3), V(3)]
    vals = _values({P(3): np.array([1.0, 2.0, 10.0]), V(3): np.array([2.0, -1.0, 0.5])})
    _check_jacobians(f, vals, 3)


def test_keys_drop_velocities_with_zero_offsets():
    assert factor_keys(2, 12, 0.0, 0.0, 0.5) == (P(2), P(12))
    assert factor_keys(2, 12, 0.01, 0.0, 0.5) == (P(2), V(2), P(12))
    assert factor_keys(2, 12, 0.0, 0.01, 0.5) == (P(2), P(12), V(12))
    assert factor_keys(2, 12, 0.01, 0.01, 0.5) == (P(2), V(2), P(12), V(12))
    assert factor_keys(2, 2, 0.0, 0.0, 0.0) == (P(2), V(2))


@pytest.mark.parametrize("dim", [2, 3])
def test_residual_is_predict_doppler_minus_measurement(dim):
    rng = np.random.default_rng(11)
    alt = 12.0 if dim == 2 else None
    geom = DopplerGeometry(TX, RX, LAM, 0.5, alt)
    pa, pb = rng.normal(0, 10, dim), rng.normal(0, 10, dim)
    va, vb = rng.normal(0, 2, dim), rng.normal(0, 2, dim)
    f = doppler_factor(4.5, geom, 0, 10, 0.02, -0.03, noise_model(2.0))
    vals = _values({P(0): pa, V(0): va, P(10): pb, V(10): vb})
    lift = (lambda x: geometry.lift_planar(x, alt)) if dim == 2 else (lambda x: x)
    liftv = geometry.lift_planar_velocity if dim == 2 else (lambda x: x)
    h, _ = predict_doppler(lift(pa), liftv(va), lift(pb), liftv(vb), 0.02, -0.03, TX, RX, LAM, 0.5)
    assert f.unwhitenedError(vals)[0] == pytest.approx(float(h) - 4.5, rel=1e-12)
    # whitened error is 1/2 (e / sigma)^2
    assert f.error(vals) == pytest.approx(0.5 * ((float(h) - 4.5) / 2.0) ** 2, rel=1e-12)


def test_noise_free_chord_is_zero_on_a_straight_flight():
    """A constant-velocity flight: the chord of R between window ends is exact."""
    v = np.array([2.0, 1.0, 0.0])
    p0 = np.array([5.0, -3.0, 10.0])
    z = float(geometry.window_mean_doppler_hz(p0, p0 + 0.5 * v, TX, RX, LAM, 0.5))
    geom = DopplerGeometry(TX, RX, LAM, 0.5, 10.0)
    f = doppler_factor(z, geom, 0, 10, 0.0, 0.0, noise_model(1.0))
    vals = _values({P(0): p0[:2], P(10): (p0 + 0.5 * v)[:2]})
    assert abs(f.unwhitenedError(vals)[0]) < 1e-9


def test_robust_loss_matches_gtsam_m_estimators():
    geom = DopplerGeometry(TX, RX, LAM, 0.5, 10.0)
    vals = _values({P(0): np.array([1.0, 2.0]), P(10): np.array([1.5, 2.5])})
    plain = doppler_factor(0.0, geom, 0, 10, 0.0, 0.0, noise_model(1.0))
    e = plain.unwhitenedError(vals)[0]
    assert abs(e) > 3  # beyond the thresholds below
    hub = doppler_factor(0.0, geom, 0, 10, 0.0, 0.0, noise_model(1.0, "huber", 1.345))
    assert hub.error(vals) == pytest.approx(1.345 * abs(e) - 0.5 * 1.345**2, rel=1e-9)
    cau = doppler_factor(0.0, geom, 0, 10, 0.0, 0.0, noise_model(1.0, "cauchy", 2.0))
    assert cau.error(vals) == pytest.approx(0.5 * 4.0 * np.log(1 + e**2 / 4.0), rel=1e-9)
    with pytest.raises(ValueError):
        noise_model(1.0, "tukey-ish")


def test_guarded_jacobian_refuses_wrong_shapes():
    assert guarded_jacobian([[1.0, 2.0]], 1, 2).shape == (1, 2)
    assert guarded_jacobian(np.array([1.0, 2.0, 3.0]), 1, 3).shape == (1, 3)
    for bad in (np.zeros((2, 1)), np.zeros((1, 3)), np.zeros(4)):
        with pytest.raises(ValueError):
            guarded_jacobian(bad, 1, 2)
    with pytest.raises(ValueError):
        guarded_jacobian([[np.nan, 1.0]], 1, 2)


def test_factor_rejects_wrong_variable_size_without_crashing():
    """A 3-D value where the factor expects 2-D: a Python error, not a segfault."""
    geom = DopplerGeometry(TX, RX, LAM, 0.5, 10.0)
    f = doppler_factor(0.0, geom, 0, 10, 0.0, 0.0, noise_model(1.0))
    vals = _values({P(0): np.array([1.0, 2.0, 3.0]), P(10): np.array([1.5, 2.5, 3.0])})
    with pytest.raises(Exception):
        f.linearize(vals)


@pytest.mark.parametrize("window_s", [0.0, 0.5])
def test_point_model_equals_vectorised_model(window_s):
    """The callbacks' scalar form of the model is predict_doppler, number for number."""
    from factors.bistatic_doppler import predict_doppler_point
    rng = np.random.default_rng(5)
    for p in _awkward_positions(rng, 3):
        pa, va = p, rng.normal(0, 3, 3)
        pb, vb = p + 0.5 * va, va + rng.normal(0, 0.2, 3)
        da, db = rng.uniform(-0.02, 0.02, 2)
        h, terms = predict_doppler(pa, va, pb, vb, da, db, TX, RX, LAM, window_s)
        h1, terms1 = predict_doppler_point(tuple(pa), tuple(va), tuple(pb), tuple(vb), da, db,
                                           tuple(TX), tuple(RX), LAM, window_s)
        assert h1 == pytest.approx(float(h), rel=1e-12, abs=1e-12)
        for t, t1 in zip(terms, terms1):
            np.testing.assert_allclose(t1, t, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("layout", [(4, 14, 0.0, 0.0), (4, 14, 0.013, 0.049), (4, 5, 0.02, 0.031)])
def test_clock_offset_jacobian_matches_numerical(dim, layout):
    """Every Jacobian of a clocked factor (the offset's included) against numerical
    derivatives, at awkward points, with the offset away from the layout's (the
    ends extrapolated past their states) and with a state shared by both ends."""
    a, b, off_a, off_b = layout
    rng = np.random.default_rng(11 + dim)
    alt = RX[2] if dim == 2 else None
    geom = DopplerGeometry(TX, RX, LAM, 0.5 if b > a + 1 else 0.06, alt)
    step = 0.05
    for p in _awkward_positions(rng, dim):
        for v in (rng.normal(0, 3, dim), np.zeros(dim)):
            states = {}
            for k in sorted({a, a + 1, b, b + 1}):
                states[P(k)] = p + (k - a) * step * v + rng.normal(0, 0.01, dim)
                states[V(k)] = v + rng.normal(0, 0.3, dim)
            for d0, d in ((0.0, 0.0), (0.3, 0.317), (-0.71, -0.7)):
                f = clocked_doppler_factor(3.0, geom, step, a, b, off_a, off_b, noise_model(1.0),
                                           clock_index=2, clock_ref_s=d0)
                vals = _values({**states, C(2): [d]})
                keys = list(f.keys())
                assert keys[-1] == C(2) and len(keys) == len(states) + 1
                A = f.linearize(vals).jacobian()[0]
                scale = 1 + np.abs(A).max()  # finite differences err relative to the factor's largest slope
                col = 0
                for key in keys:
                    size = 1 if key == C(2) else dim
                    # Richardson: an end may lie centimetres from the receiver (curvature)
                    numeric = (4 * _numerical_jacobian(f, vals, key, size, h=2e-5)
                               - _numerical_jacobian(f, vals, key, size, h=4e-5)) / 3
                    np.testing.assert_allclose(A[:, col:col + size], numeric, rtol=1e-5, atol=1e-6 * scale)
                    col += size


def test_clocked_factor_is_the_window_mean_of_the_interpolated_ends_and_continuous_across_states():
    """At offset d the factor is the chord of the flight at (t - d) -+ T/2 (exact for a
    constant acceleration), and laying the window out on the next interval gives the
    same residual (no jump)."""
    geom = DopplerGeometry(TX, RX, LAM, 0.5, None)
    step = 0.05
    p0, v0, acc = np.array([3.0, 4.0, 10.0]), np.array([1.5, -2.0, 0.3]), np.array([0.7, 1.1, -0.2])
    at = {k: (p0 + v0 * k * step + 0.5 * acc * (k * step) ** 2, v0 + acc * k * step) for k in range(20)}
    states = {**{P(k): pv[0] for k, pv in at.items()}, **{V(k): pv[1] for k, pv in at.items()}}
    vals = _values({**states, C(1): [0.01]})
    # window start 0.02 s after state 4 at d0 = 0; with d = 0.01 it lies 0.01 s after it
    f = clocked_doppler_factor(2.0, geom, step, 4, 14, 0.02, 0.02, noise_model(1.0), clock_index=1)
    t_a, t_b = 4 * step + 0.01, 14 * step + 0.01
    qa, qb = p0 + v0 * t_a + 0.5 * acc * t_a ** 2, p0 + v0 * t_b + 0.5 * acc * t_b ** 2
    expected = geometry.window_mean_doppler_hz(qa, qb, TX, RX, LAM, 0.5) - 2.0
    assert f.unwhitenedError(vals)[0] == pytest.approx(expected, abs=1e-9)
    pos = states
    # the same window laid out on the next interval (t_5 - 0.03 = t_4 + 0.02): at d = -0.03
    # its start is state 5 in both layouts, so moving d across a state makes no jump
    g = clocked_doppler_factor(2.0, geom, step, 5, 15, -0.03, -0.03, noise_model(1.0), clock_index=1)
    vals_edge = _values({**states, C(1): [-0.03]})
    assert f.unwhitenedError(vals_edge)[0] == pytest.approx(g.unwhitenedError(vals_edge)[0], abs=1e-9)


def test_clock_offset_needs_windowed_dopplers():
    with pytest.raises(ValueError, match="window"):
        clocked_doppler_factor(1.0, DopplerGeometry(TX, RX, LAM, 0.0, 10.0), 0.05, 3, 3, 0.0, 0.0,
                               noise_model(1.0), clock_index=1)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
def test_stacked_factor_linearises_as_the_stack_of_single_factors(dim, robust):
    """Several Dopplers in one factor (the online smoother's, one per instant):
    its linearisation is, row by row, exactly that of each Doppler's own factor
    (its sigma, its robust weight: rows inside and far beyond the threshold),
    on the union of their keys; its error is the sum of theirs."""
    from factors import stacked_doppler_factor, stacked_noise_model
    rng = np.random.default_rng(21 + dim)
    alt = 10.0 if dim == 2 else None
    rxs = [RX, RX + np.array([60.0, 25.0, 3.0]), RX + np.array([-40.0, 70.0, -1.0]), RX]
    geoms = [DopplerGeometry(TX, r, LAM, 0.5, alt) for r in rxs]
    # two on the grid, one bridged at both ends, one with another start state (a jittered stamp)
    start, end = [4, 4, 4, 5], [14, 14, 14, 15]
    off_a, off_b = [0.0, 0.0, 0.012, 0.0], [0.0, 0.0, -0.02, 0.007]
    sigma = np.array([1.0, 0.6, 1.7, 1.0])
    states = {}
    for k in (4, 5, 14, 15):
        states[P(k)] = rng.uniform(-30, 30, dim) + (0.0 if dim == 2 else 10.0) * (np.arange(dim) == 2)
        states[V(k)] = rng.normal(0, 3, dim)
    vals = _values(states)
    k_loss = {"none": 1.345, "huber": 1.345, "cauchy": 2.385}[robust]
    singles = [doppler_factor(0.0, geoms[i], start[i], end[i], off_a[i], off_b[i], noise_model(sigma[i], robust, k_loss))
               for i in range(4)]
    h = np.array([f.unwhitenedError(vals)[0] for f in singles])
    z = h - np.array([0.3, -5.0, 0.8, 40.0]) * sigma  # residuals inside and beyond the thresholds
    singles = [doppler_factor(z[i], geoms[i], start[i], end[i], off_a[i], off_b[i], noise_model(sigma[i], robust, k_loss))
               for i in range(4)]
    stacked = stacked_doppler_factor(z, geoms, start, end, off_a, off_b, stacked_noise_model(sigma, robust, k_loss))
    keys = list(stacked.keys())
    assert keys == list(dict.fromkeys(k for f in singles for k in f.keys()))
    moved = gtsam.Values(vals)
    moved.update(P(14), vals.atVector(P(14)) + 0.3)
    # at the same values again (the callback reuses its last result), then elsewhere and back
    for at in (vals, vals, moved, vals):
        A, b = stacked.linearize(at).jacobian()
        assert A.shape == (4, dim * len(keys))
        for i, f in enumerate(singles):
            Ai, bi = f.linearize(at).jacobian()
            row = np.zeros(A.shape[1])
            for j, key in enumerate(f.keys()):
                c = keys.index(key)
                row[c * dim:(c + 1) * dim] = Ai[0, j * dim:(j + 1) * dim]
            np.testing.assert_array_equal(A[i], row)
            assert b[i] == bi[0]
    np.testing.assert_array_equal(stacked.unwhitenedError(vals), [f.unwhitenedError(vals)[0] for f in singles])
    assert stacked.error(vals) == pytest.approx(sum(f.error(vals) for f in singles), rel=1e-12)


def test_stacked_factor_rejects_inconsistent_input():
    from factors import stacked_doppler_factor, stacked_noise_model
    geom = DopplerGeometry(TX, RX, LAM, 0.5, 10.0)
    with pytest.raises(ValueError, match="dimension"):
        stacked_doppler_factor([1.0, 2.0], [geom, geom], [0, 0], [10, 10], [0, 0], [0, 0], stacked_noise_model([1.0]))
    with pytest.raises(ValueError, match="one geometry"):
        stacked_doppler_factor([1.0, 2.0], [geom], [0, 0], [10, 10], [0, 0], [0, 0], stacked_noise_model([1.0, 1.0]))
