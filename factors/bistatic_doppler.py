r"""The bistatic-Doppler factor: one ``gtsam.CustomFactor`` per receiver and measurement
(or several measurements stacked in one, :func:`stacked_doppler_factor`).

A Doppler measured by a CAF window of length ``T`` centred at ``t`` is the
mean Doppler over the window, the chord of the bistatic path length between
the target's positions at the window's ends
(:func:`dtrack.backend.models.predict_doppler`; the callbacks use its
one-point form :func:`predict_doppler_point`):

.. math::

    e = h(q_a, q_b) - z, \qquad
    h = -\frac{R(q_b) - R(q_a)}{\lambda T}, \qquad
    q_a = p_a + \delta_a v_a, \quad q_b = p_b + \delta_b v_b

with ``R(q) = rho(q - t) + rho(q - r)`` (:mod:`dtrack.geometry`), ``a``, ``b``
the grid states nearest the window's start and end and ``delta`` the offsets
from them (zero when the window ends fall on the grid).  The Jacobians are

.. math::

    \frac{\partial e}{\partial p_a} = +\frac{u_{tx}(q_a) + u_{rx}(q_a)}{\lambda T}, \quad
    \frac{\partial e}{\partial v_a} = \delta_a \frac{\partial e}{\partial p_a}, \quad
    \frac{\partial e}{\partial p_b} = -\frac{u_{tx}(q_b) + u_{rx}(q_b)}{\lambda T}, \quad
    \frac{\partial e}{\partial v_b} = \delta_b \frac{\partial e}{\partial p_b}

With ``T = 0`` the factor is the instantaneous Doppler of state ``a``,
``h = -(u_tx + u_rx) . v_a / lam``, on keys ``P(a), V(a)``.

Clock offset (:func:`clocked_doppler_factor`, key ``C(r)``): a Doppler
stamped ``t`` by receiver ``r``, whose clock runs ahead by ``d``, refers to
the true window ``(t - d) -+ T/2``.  Its ends move with ``d``, so each is
the cubic Hermite interpolant of the states ``k``, ``k + 1`` around it
(:func:`dtrack.backend.models.predict_doppler_interpolated`, the one model;
continuously differentiable in ``d`` across states):

.. math::

    q_a = h_{00}(w_a) p_a + h_{10}(w_a) dt\, v_a + h_{01}(w_a) p_{a+1} + h_{11}(w_a) dt\, v_{a+1},
    \qquad w_a = \frac{\delta_a - (d - d_0)}{dt}

(the same at ``b``), with ``a``, ``b`` the states at or before the window's
ends for the offset ``d_0`` the layout was made for and ``delta`` the ends'
offsets from them.  With ``g_a = (u_{tx}(q_a) + u_{rx}(q_a)) / (\lambda T)``
and ``g_b`` alike, ``de/dp_a = h_{00} g_a``, ``de/dv_a = h_{10} dt\, g_a``, ...,
``de/dp_b = -h_{00}(w_b) g_b``, ..., and

.. math::

    \frac{\partial e}{\partial d} = -\frac{1}{dt}\left(g_a \cdot \frac{\partial q_a}{\partial w}
        - g_b \cdot \frac{\partial q_b}{\partial w}\right)

(a later true window sees the target further along).  Keys: the distinct
``P, V`` of states ``a, a+1, b, b+1``, then ``C(r)``; a key two ends share
appears once with the Jacobians summed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import math

import gtsam
import numpy as np

from dtrack import geometry
from factors.keys import C, P, V


#: Robust losses understood by :func:`noise_model`.
ROBUST_LOSSES = ("none", "huber", "cauchy")


def _range_and_gradient_point(q, t, r):
    """Smoothed bistatic range and its gradient at one point, scalar maths."""
    eps2 = geometry.NODE_SMOOTHING_M ** 2
    dtx = (q[0] - t[0], q[1] - t[1], q[2] - t[2])
    drx = (q[0] - r[0], q[1] - r[1], q[2] - r[2])
    rho_t = math.sqrt(dtx[0] * dtx[0] + dtx[1] * dtx[1] + dtx[2] * dtx[2] + eps2)
    rho_r = math.sqrt(drx[0] * drx[0] + drx[1] * drx[1] + drx[2] * drx[2] + eps2)
    g = (dtx[0] / rho_t + drx[0] / rho_r, dtx[1] / rho_t + drx[1] / rho_r,
         dtx[2] / rho_t + drx[2] / rho_r)
    return rho_t + rho_r, g, (dtx, rho_t), (drx, rho_r)


def predict_doppler_point(p_start, v_start, p_end, v_end, offset_start_s, offset_end_s,
                          illuminator_m, receiver_m, wavelength_m, window_s):
    """:func:`dtrack.backend.models.predict_doppler` for one measurement, in scalar arithmetic.

    The same model and the same formulas (the module doc; geometry's
    smoothed norm), written without NumPy dispatch because GTSAM calls a
    factor's error function once per linearisation: this is several times
    faster for one point.  Tests pin it to :func:`predict_doppler`.

    Parameters
    ----------
    p_start, v_start, p_end, v_end, illuminator_m, receiver_m : sequence of 3 floats
    offset_start_s, offset_end_s, wavelength_m, window_s : float

    Returns
    -------
    doppler_hz : float
    jacobians : tuple of four 3-tuples
        d h / d p_start, d v_start, d p_end, d v_end.
    """
    lam = float(wavelength_m)
    if window_s == 0:
        _, _, (dt_, rt), (dr_, rr) = _range_and_gradient_point(p_start, illuminator_m, receiver_m)
        v = v_start
        ut = (dt_[0] / rt, dt_[1] / rt, dt_[2] / rt)
        ur = (dr_[0] / rr, dr_[1] / rr, dr_[2] / rr)
        jv = (-(ut[0] + ur[0]) / lam, -(ut[1] + ur[1]) / lam, -(ut[2] + ur[2]) / lam)
        f = jv[0] * v[0] + jv[1] * v[1] + jv[2] * v[2]
        utv = ut[0] * v[0] + ut[1] * v[1] + ut[2] * v[2]
        urv = ur[0] * v[0] + ur[1] * v[1] + ur[2] * v[2]
        jp = tuple(-((v[i] - ut[i] * utv) / rt + (v[i] - ur[i] * urv) / rr) / lam for i in range(3))
        return f, (jp, jv, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    da, db = float(offset_start_s), float(offset_end_s)
    qa = (p_start[0] + da * v_start[0], p_start[1] + da * v_start[1], p_start[2] + da * v_start[2])
    qb = (p_end[0] + db * v_end[0], p_end[1] + db * v_end[1], p_end[2] + db * v_end[2])
    ra, ga, _, _ = _range_and_gradient_point(qa, illuminator_m, receiver_m)
    rb, gb, _, _ = _range_and_gradient_point(qb, illuminator_m, receiver_m)
    scale = lam * float(window_s)
    js = (ga[0] / scale, ga[1] / scale, ga[2] / scale)
    je = (-gb[0] / scale, -gb[1] / scale, -gb[2] / scale)
    return -(rb - ra) / scale, (js, (da * js[0], da * js[1], da * js[2]), je,
                                (db * je[0], db * je[1], db * je[2]))


@dataclass(frozen=True)
class DopplerGeometry:
    """What one receiver's factor needs to know of the site.

    Attributes
    ----------
    illuminator_m, receiver_m : ndarray, shape (3,)
        ENU positions, m.
    wavelength_m : float
    window_s : float
        CAF integration window, s (0: instantaneous Doppler).
    altitude_m : float or None
        Known target altitude (2-D variables) or ``None`` (3-D variables).
    """

    illuminator_m: np.ndarray
    receiver_m: np.ndarray
    wavelength_m: float
    window_s: float
    altitude_m: float | None = None

    @property
    def dim(self) -> int:
        """Size of a position (and velocity) variable: 2 or 3."""
        return 2 if self.altitude_m is not None else 3

    def __post_init__(self):
        # plain tuples for the scalar model in the callbacks
        object.__setattr__(self, "illuminator_tuple", tuple(float(v) for v in self.illuminator_m))
        object.__setattr__(self, "receiver_tuple", tuple(float(v) for v in self.receiver_m))


def guarded_jacobian(jacobian, rows: int, cols: int) -> np.ndarray:
    """A Jacobian as GTSAM must receive it, or a Python exception.

    GTSAM segfaults on a wrong shape; this turns that into a ``ValueError``
    and returns a fresh C-contiguous float array of shape ``(rows, cols)``.
    """
    j = np.array(jacobian, dtype=float, order="C", copy=True)
    if j.ndim == 1 and j.size == rows * cols:
        j = j.reshape(rows, cols)
    if j.shape != (rows, cols):
        raise ValueError(f"Jacobian of shape {j.shape} where ({rows}, {cols}) is required")
    if not np.isfinite(j.sum()):
        raise ValueError("Jacobian has non-finite entries")
    return j


def noise_model(sigma_hz: float, robust: str = "none", robust_k: float = 1.345):
    """Noise model of one Doppler: isotropic ``sigma_hz``, optionally robust.

    Parameters
    ----------
    sigma_hz : float
        Standard deviation of the Doppler error, Hz.
    robust : {"none", "huber", "cauchy"}
        M-estimator against gross outliers.
    robust_k : float
        The loss's threshold in units of sigma (Huber 1.345, Cauchy 2.385 are
        the 95 %-efficiency values).
    """
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_hz))
    if robust == "none":
        return base
    if robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(robust_k), base)
    if robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(robust_k), base)
    raise ValueError(f"unknown robust loss {robust!r}; choose from {', '.join(ROBUST_LOSSES)}")


def stacked_noise_model(sigma_hz, robust: str = "none", robust_k: float = 1.345):
    """Noise model of several Dopplers in one factor (:func:`stacked_doppler_factor`).

    Each row ``i`` is whitened by its own ``sigma_hz[i]`` and, with a robust
    loss, reweighted by its own weight ``w(|e_i| / sigma_i)`` (GTSAM's
    ``Scalar`` reweighting scheme), so the factor's linearisation equals
    the stack of the rows' own :func:`noise_model` factors (the ``Block``
    scheme of a one-row factor gives the same weight).

    Parameters
    ----------
    sigma_hz : array_like, shape (m,)
        Standard deviation of each Doppler's error, Hz.
    robust, robust_k
        As :func:`noise_model`.

    Notes
    -----
    With the ``Scalar`` scheme GTSAM's robust ``error`` is the sum of the
    rows' losses too (tests/test_factors.py pins both, rows inside and
    beyond ``robust_k``).
    """
    sigma = np.asarray(sigma_hz, dtype=float).reshape(-1)
    base = gtsam.noiseModel.Diagonal.Sigmas(sigma)
    if robust == "none":
        return base
    scalar = gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar
    if robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(robust_k, scalar), base)
    if robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(robust_k, scalar), base)
    raise ValueError(f"unknown robust loss {robust!r}; choose from {', '.join(ROBUST_LOSSES)}")


@dataclass(frozen=True)
class _Layout:
    """Keys of a factor and which of them each model term feeds."""

    keys: tuple
    # Index into keys for p_start, v_start, p_end, v_end (-1: not a variable).
    slot: tuple


def _layout(start_index: int, end_index: int, start_offset_s: float, end_offset_s: float,
            window_s: float) -> _Layout:
    if window_s == 0:
        return _Layout((P(start_index), V(start_index)), (0, 1, -1, -1))
    keys = [P(start_index)]
    slot = [0, -1, -1, -1]
    if start_offset_s != 0:
        keys.append(V(start_index))
        slot[1] = len(keys) - 1
    if end_index == start_index:
        slot[2] = 0
    else:
        keys.append(P(end_index))
        slot[2] = len(keys) - 1
    if end_offset_s != 0:
        if end_index == start_index and slot[1] >= 0:
            slot[3] = slot[1]
        else:
            keys.append(V(end_index))
            slot[3] = len(keys) - 1
    return _Layout(tuple(keys), tuple(slot))


def doppler_error(measured_hz: float, geom: DopplerGeometry, start_offset_s: float,
                  end_offset_s: float, layout: _Layout, variables):
    """Residual ``e = h - z`` and the Jacobian of ``e`` per key.

    Parameters
    ----------
    variables : sequence of ndarray
        The values of ``layout.keys`` in order (size ``geom.dim`` each).

    Returns
    -------
    error : ndarray, shape (1,)
    jacobians : list of ndarray, shape (1, dim), one per key
    """
    e, jac = _doppler_terms(measured_hz, geom, start_offset_s, end_offset_s, layout,
                            [[float(c) for c in x] for x in variables])
    return np.array([e]), [np.array([j]) for j in jac]


def _doppler_terms(measured_hz, geom, start_offset_s, end_offset_s, layout, variables):
    """:func:`doppler_error` in Python floats: ``e`` and one Jacobian row per key.

    ``variables`` are lists of floats.  The one implementation of the
    residual (:func:`doppler_error` and the GTSAM callback wrap it); plain
    floats because GTSAM calls the callback once per linearisation and NumPy's
    per-call overhead on 3-vectors would dominate.
    """
    d = geom.dim
    for x in variables:
        if len(x) != d:
            raise ValueError(f"variable of size {len(x)} where the factor expects {d}")
    slot = layout.slot
    lifted = []
    for role in range(4):
        i = slot[role]
        if i < 0:
            lifted.append((0.0, 0.0, 0.0))
            continue
        x = variables[i]
        if d == 2:
            # positions (roles 0, 2) at the known altitude, velocities (1, 3) level
            # (geometry.lift_planar / lift_planar_velocity for one point)
            lifted.append((x[0], x[1], geom.altitude_m if role in (0, 2) else 0.0))
        else:
            lifted.append((x[0], x[1], x[2]))
    p_a, v_a, p_b, v_b = lifted
    if geom.window_s == 0:
        p_b, v_b = p_a, v_a
    h, terms = predict_doppler_point(p_a, v_a, p_b, v_b, start_offset_s, end_offset_s,
                                     geom.illuminator_tuple, geom.receiver_tuple,
                                     geom.wavelength_m, geom.window_s)
    jac = [[0.0] * d for _ in layout.keys]
    for role, term in enumerate(terms):
        i = slot[role]
        if i >= 0:
            acc = jac[i]
            for c in range(d):
                acc[c] += term[c]
    return h - measured_hz, jac


def _error_function(measured_hz, geom, start_offset_s, end_offset_s, layout, this, values, H):
    e, jac = _doppler_terms(measured_hz, geom, start_offset_s, end_offset_s, layout,
                            [values.atVector(k).tolist() for k in layout.keys])
    if H is not None:
        # checked as guarded_jacobian checks each (the shapes hold by construction)
        for row in jac:
            if not math.isfinite(sum(row)):
                raise ValueError("Jacobian has non-finite entries")
        rows = np.array(jac, dtype=float)  # one array for all keys
        for i in range(len(jac)):
            H[i] = rows[i:i + 1]
    return np.array([e])


def doppler_factor(measured_hz: float, geom: DopplerGeometry, start_index: int, end_index: int,
                   start_offset_s: float, end_offset_s: float, noise) -> gtsam.CustomFactor:
    """The factor of one Doppler measurement (see the module doc).

    Parameters
    ----------
    measured_hz : float
        The measured window-mean Doppler ``z``, Hz.
    geom : DopplerGeometry
    start_index, end_index : int
        Grid states nearest the window's start and end.
    start_offset_s, end_offset_s : float
        Window end minus its state's time, s.
    noise : gtsam.noiseModel.Base
        One-dimensional, from :func:`noise_model`.

    Returns
    -------
    gtsam.CustomFactor
        Keys ``P(a), [V(a)], [P(b)], [V(b)]``.
    """
    layout = _layout(int(start_index), int(end_index), float(start_offset_s), float(end_offset_s),
                     float(geom.window_s))
    fn = partial(_error_function, float(measured_hz), geom, float(start_offset_s),
                 float(end_offset_s), layout)
    return gtsam.CustomFactor(noise, list(layout.keys), fn)


def factor_keys(start_index, end_index, start_offset_s, end_offset_s, window_s) -> tuple:
    """The keys :func:`doppler_factor` gives a measurement, in order."""
    return _layout(int(start_index), int(end_index), float(start_offset_s), float(end_offset_s),
                   float(window_s)).keys


def _stacked_error_function(rows, keys, last, this, values, H):
    xs = [values.atVector(k).tolist() for k in keys]
    # iSAM2 relinearises every factor of the part of the tree it re-eliminates, also those
    # whose variables kept their linearisation point (on the online flights about 3 of 4
    # calls): the same inputs give the same outputs, so the last ones are reused
    if H is not None and last[0] == xs:
        err, blocks = last[1], last[2]
        for j in range(len(keys)):
            H[j] = blocks[j]
        return err
    if H is None:
        return np.array([_doppler_terms(z, geom, so, eo, layout, [xs[j] for j in where])[0]
                         for z, geom, so, eo, layout, where in rows])
    d, m = len(xs[0]), len(rows)
    # the Jacobian blocks (keys, m, d) in C order, zero where a row does not depend on a key
    flat = [0.0] * (len(keys) * m * d)
    err = []
    for i, (z, geom, so, eo, layout, where) in enumerate(rows):
        e, jac = _doppler_terms(z, geom, so, eo, layout, [xs[j] for j in where])
        err.append(e)
        for j, row in zip(where, jac):
            o = (j * m + i) * d
            flat[o:o + d] = row
    # checked as the one-row callback checks its rows
    if not math.isfinite(sum(flat)):
        raise ValueError("Jacobian has non-finite entries")
    blocks = np.array(flat).reshape(len(keys), m, d)
    for j in range(len(keys)):
        H[j] = blocks[j]
    err = np.array(err)
    # GTSAM copies what it is handed, so these arrays are never written: safe to hand again
    last[:] = [xs, err, blocks]
    return err


def stacked_doppler_factor(measured_hz, geoms, start_index, end_index, start_offset_s, end_offset_s,
                           noise) -> gtsam.CustomFactor:
    """One factor holding several Dopplers (e.g. all receivers' at one instant).

    Row ``i`` is exactly :func:`doppler_factor`'s residual and Jacobians for
    measurement ``i`` (the same :func:`_doppler_terms`), placed on the union
    of the measurements' keys (zero on the keys it does not touch).  With
    ``noise`` from :func:`stacked_noise_model` its linearisation is the
    stack of the measurements' own factors' linearisations, at a fraction of
    the Python calls: GTSAM calls a factor's callback once per
    linearisation, and the call, not the arithmetic, is most of its cost.

    Parameters
    ----------
    measured_hz : array_like, shape (m,)
        The measured window-mean Dopplers ``z``, Hz.
    geoms : sequence of m DopplerGeometry
        Their receivers' geometry (one ``dim`` for all).
    start_index, end_index : array_like of int, shape (m,)
    start_offset_s, end_offset_s : array_like, shape (m,), s
        As :func:`doppler_factor`, per measurement.
    noise : gtsam.noiseModel.Base
        ``m``-dimensional, from :func:`stacked_noise_model`.

    Returns
    -------
    gtsam.CustomFactor
        Keys: each measurement's :func:`doppler_factor` keys, in order of
        first appearance.
    """
    m = len(measured_hz)
    if not (m == len(geoms) == len(start_index) == len(end_index) == len(start_offset_s) == len(end_offset_s)):
        raise ValueError("stacked_doppler_factor: one geometry, index and offset per measurement")
    if m == 0 or noise.dim() != m:
        raise ValueError(f"stacked_doppler_factor: {m} measurements with a noise model of dimension {noise.dim()}")
    if len({g.dim for g in geoms}) != 1:
        raise ValueError("stacked_doppler_factor: measurements of one variable size")
    keys, rows = [], []
    for i in range(m):
        so, eo = float(start_offset_s[i]), float(end_offset_s[i])
        layout = _layout(int(start_index[i]), int(end_index[i]), so, eo, float(geoms[i].window_s))
        for k in layout.keys:
            if k not in keys:
                keys.append(k)
        rows.append((float(measured_hz[i]), geoms[i], so, eo, layout, tuple(keys.index(k) for k in layout.keys)))
    # last: the inputs and outputs of the factor's last linearisation (see the callback)
    return gtsam.CustomFactor(noise, keys, partial(_stacked_error_function, tuple(rows), tuple(keys),
                                                   [None, None, None]))


def _clocked_error_function(measured_hz, geom, step_s, start_offset_s, end_offset_s, clock_ref_s,
                            keys, roles, this, values, H):
    variables = [values.atVector(k) for k in keys]
    error, jacobians = clocked_doppler_error(measured_hz, geom, step_s, start_offset_s, end_offset_s,
                                             clock_ref_s, roles, variables)
    if H is not None:
        for i, j in enumerate(jacobians):
            H[i] = guarded_jacobian(j, 1, len(variables[i]))
    return error


def clocked_doppler_error(measured_hz: float, geom: DopplerGeometry, step_s: float, start_offset_s: float,
                          end_offset_s: float, clock_ref_s: float, roles, variables):
    """Residual and Jacobians of a Doppler whose receiver's clock offset is a variable (module doc).

    Parameters
    ----------
    roles : tuple of 8 int
        Index into ``variables`` of ``p_a, v_a, p_{a+1}, v_{a+1}, p_b, v_b, p_{b+1}, v_{b+1}``.
    variables : sequence of ndarray
        The distinct positions and velocities (size ``geom.dim``), then the
        offset (size 1), s.

    Returns
    -------
    error : ndarray, shape (1,)
    jacobians : list of ndarray, shape (1, size of each variable)
    """
    from dtrack.backend.models import predict_doppler_interpolated  # the one model (module doc)

    d = geom.dim
    *states, c = variables
    if len(c) != 1:
        raise ValueError(f"clock variable of size {len(c)} where the factor expects 1")
    for x in states:
        if len(x) != d:
            raise ValueError(f"variable of size {len(x)} where the factor expects {d}")

    def lifted(i):
        x = np.asarray(states[roles[i]], dtype=float)
        if d == 3:
            return x
        return geometry.lift_planar(x, geom.altitude_m) if i % 2 == 0 else geometry.lift_planar_velocity(x)

    parts = [lifted(i) for i in range(8)]
    shift = float(c[0]) - float(clock_ref_s)
    wa, wb = (start_offset_s - shift) / step_s, (end_offset_s - shift) / step_s
    f, d_start, d_end, dq_s, dq_e, g_s, g_e = predict_doppler_interpolated(
        parts[:4], parts[4:], wa, wb, step_s, geom.illuminator_m, geom.receiver_m, geom.wavelength_m,
        geom.window_s)
    jac = [np.zeros(d) for _ in states]
    for i, term in enumerate(tuple(d_start) + tuple(d_end)):
        jac[roles[i]] += np.asarray(term)[:d]
    dd = -(float(np.dot(g_s, dq_s)) + float(np.dot(g_e, dq_e))) / step_s
    return np.array([float(f) - measured_hz]), [j[None, :] for j in jac] + [np.array([[dd]])]


def clocked_doppler_factor(measured_hz: float, geom: DopplerGeometry, step_s: float, start_index: int,
                           end_index: int, start_offset_s: float, end_offset_s: float, noise,
                           clock_index: int, clock_ref_s: float = 0.0) -> gtsam.CustomFactor:
    """The factor of one Doppler of a receiver whose clock offset is a variable (module doc).

    Parameters
    ----------
    measured_hz : float
    geom : DopplerGeometry
        Windowed (``window_s > 0``).
    step_s : float
        The state grid's step, s.
    start_index, end_index : int
        States at or before the window's ends (for the offset ``clock_ref_s``).
    start_offset_s, end_offset_s : float
        Window end minus that state's time, s (for ``clock_ref_s``).
    noise : gtsam.noiseModel.Base
    clock_index : int
        The receiver (site index): key ``C(r)``, its clock offset, s.
    clock_ref_s : float
        The offset the layout was made for, s.

    Returns
    -------
    gtsam.CustomFactor
        Keys: the distinct ``P, V`` of states ``a, a+1, b, b+1``, then ``C(r)``.
    """
    if geom.window_s == 0:
        raise ValueError("a clock offset needs windowed Dopplers (window_s > 0)")
    a, b = int(start_index), int(end_index)
    wanted = [key(k) for k in (a, a + 1, b, b + 1) for key in (P, V)]
    distinct = list(dict.fromkeys(wanted))
    roles = tuple(distinct.index(k) for k in wanted)
    keys = distinct + [C(int(clock_index))]
    fn = partial(_clocked_error_function, float(measured_hz), geom, float(step_s), float(start_offset_s),
                 float(end_offset_s), float(clock_ref_s), list(keys), roles)
    return gtsam.CustomFactor(noise, keys, fn)
