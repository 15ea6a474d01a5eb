r"""Measurement and motion models of the back end, shared by the factors,
the estimators and the Cramer-Rao bound.

State grid
----------
The target state (position ``p``, velocity ``v``; 2-D at a known altitude or
3-D) is estimated on a uniform grid of instants ``t_k = t_0 + k dt``.  The
grid is aligned with the measurement instants and extends half a window
before the first and after the last, so every window's ends have states.

Measurement model (what a CAF window measures)
----------------------------------------------
A Doppler stamped at ``t`` with window ``T`` is the mean over the window,
the chord of the bistatic path length between the window's ends:

.. math::

    h = -\frac{R(q_{end}) - R(q_{start})}{\lambda T}, \qquad
    q_{start} = p_a + \delta_a v_a, \quad q_{end} = p_b + \delta_b v_b

where ``a``, ``b`` are the grid states nearest ``t - T/2`` and ``t + T/2`` and
``delta`` the (usually zero) offsets from them, bridged at constant velocity.
With ``T = 0`` the model is the instantaneous Doppler at the state nearest
``t`` (for front ends that report instantaneous Dopplers).

Receivers with an estimated clock offset ``d`` (their Dopplers refer to
``(t - d) -+ T/2``): the window ends move with ``d``.  A bridge from the
nearest state jumps where the nearest state changes, and linear
interpolation of positions has a kink at every state (all of a receiver's
windows cross states at the same ``d``), so either stalls a solve.  Their
window ends are the cubic Hermite interpolant of the two states around them,

.. math::

    q(w) = h_{00} p_k + h_{10} dt\, v_k + h_{01} p_{k+1} + h_{11} dt\, v_{k+1}, \qquad
    w = \frac{t_e - d - t_k}{dt}

with ``h00 = 2w^3 - 3w^2 + 1``, ``h10 = w^3 - 2w^2 + w``, ``h01 = -2w^3 + 3w^2``,
``h11 = w^3 - w^2`` (:func:`hermite_weights`): exact at the states,
continuously differentiable in ``d`` across them (``dq/dw`` is ``dt v_k``
at ``w = 0`` from both sides), exact for constant acceleration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dtrack import geometry
from dtrack.errors import InsufficientDataError
from dtrack.motion import white_noise_acceleration_covariance


@dataclass(frozen=True)
class StateGrid:
    """Uniform instants of the state variables.

    Attributes
    ----------
    t0_s : float
        Time of state 0, s.
    step_s : float
        Spacing, s.
    n : int
        Number of states.
    """

    t0_s: float
    step_s: float
    n: int

    @property
    def t_s(self) -> np.ndarray:
        return self.t0_s + self.step_s * np.arange(self.n)

    def nearest(self, t_s) -> np.ndarray:
        """Index of the state nearest each time (clipped to the grid)."""
        k = np.rint((np.asarray(t_s, dtype=float) - self.t0_s) / self.step_s).astype(int)
        return np.clip(k, 0, self.n - 1)


#: Stamps closer than this are one instant (jitter between receivers), and no
#: state grid is finer, s.
MIN_STEP_S = 1e-3
#: No automatic state grid is coarser, s (sparser data get several states
#: between instants, so the motion model still links them).
MAX_STEP_S = 1.0


def instants_s(t_s, tol_s: float = MIN_STEP_S) -> np.ndarray:
    """Distinct measurement instants: sorted stamps, those within ``tol_s``
    of the previous instant merged into it (its first stamp stands for it)."""
    t = np.unique(np.asarray(t_s, dtype=float))
    if len(t) < 2:
        return t
    new = np.r_[True, np.diff(t) >= tol_s]
    return t[new]


def infer_step_s(t_s, receiver=None) -> float:
    """The state grid's step from the measurement spacing, s.

    The most common difference between consecutive instants
    (:func:`instants_s`: jitter below :data:`MIN_STEP_S` merged), rounded to
    microseconds; when no spacing is common (jittery stamps, less than a
    quarter of the differences agree) the median difference.  Clipped to
    [:data:`MIN_STEP_S`, :data:`MAX_STEP_S`], so neither jitter nor a gap
    nor a stray stamp can ask for a huge grid.

    With ``receiver`` (the receiver of each stamp) the spacing is each
    receiver's own, and the step the finest of them: receivers run their
    own windows, so their instants need not line up, and the differences
    between instants of different receivers (the phases of their grids) are
    not a measurement spacing.  Receivers with fewer than two instants do
    not vote.

    Raises
    ------
    InsufficientDataError
        Fewer than two distinct instants.
    """
    if receiver is not None:
        t_all, rx = np.asarray(t_s, dtype=float), np.asarray(receiver)
        steps = [_spacing_s(instants_s(t_all[rx == r])) for r in np.unique(rx)
                 if len(instants_s(t_all[rx == r])) >= 2]
        if steps:
            return float(np.clip(min(steps), MIN_STEP_S, MAX_STEP_S))
    t = instants_s(t_s)
    if len(t) < 2:
        raise InsufficientDataError(
            f"Dopplers at {len(t)} distinct instant(s): tracking needs at least two (and a few "
            "seconds for a trustworthy start)")
    return float(np.clip(_spacing_s(t), MIN_STEP_S, MAX_STEP_S))


def _spacing_s(t) -> float:
    """The most common difference of sorted instants ``t`` (or their median one), s."""
    d = np.round(np.diff(t), 6)
    values, counts = np.unique(d, return_counts=True)
    i = int(np.argmax(counts))
    return float(values[i]) if counts[i] >= 0.25 * len(d) else float(np.round(np.median(d), 6))


def segment_index(t_s, max_gap_s: float) -> np.ndarray:
    """Segment number of each stamp: a new segment starts after each gap
    between instants (:func:`instants_s`) longer than ``max_gap_s``.

    Returns
    -------
    ndarray of int, shape (len(t_s),)
        0, 1, ... in time order.
    """
    t = np.asarray(t_s, dtype=float)
    inst = instants_s(t)
    if len(inst) == 0:
        return np.zeros(len(t), dtype=int)
    starts = inst[np.r_[0, np.flatnonzero(np.diff(inst) > max_gap_s) + 1]]
    return np.searchsorted(starts, t, side="right") - 1


def measurement_times_s(duration_s: float, window_s: float, hop_s: float) -> np.ndarray:
    """Centres of the windows that fit in a flight of ``duration_s``, s.

    The measurement grid of the back end (the simulators measure on it, the
    bound of straight passes assumes it): the first window starts at t = 0;
    centres are ``window_s / 2 + k hop_s``.
    """
    n = int(np.floor((duration_s - window_s) / hop_s + 1e-9)) + 1
    return window_s / 2 + hop_s * np.arange(max(n, 0))


def make_state_grid(t_s, window_s: float, step_s: float | None = None) -> StateGrid:
    """A state grid covering every measurement window.

    Parameters
    ----------
    t_s : array_like
        Measurement instants (window centres), s.
    window_s : float
        Integration window, s (0 for instantaneous Dopplers).
    step_s : float, optional
        State spacing; the measurement spacing by default.

    Returns
    -------
    StateGrid
        Aligned so the first measurement instant is a state; half a window of
        states before the first and after the last instant.
    """
    t = np.asarray(t_s, dtype=float)
    step = infer_step_s(t) if step_s is None else float(step_s)
    pad = int(np.ceil(window_s / 2 / step - 1e-9))
    first = float(t.min())
    n_core = int(np.rint((t.max() - first) / step)) + 1
    return StateGrid(first - pad * step, step, n_core + 2 * pad)


@dataclass
class WindowLayout:
    """Where each measurement's window ends fall on the state grid.

    Attributes
    ----------
    start_index, end_index : ndarray of int, shape (m,)
        State nearest each window's start and end.
    start_offset_s, end_offset_s : ndarray, shape (m,)
        Window end minus that state's time, s (zero when on the grid).
    window_s : float
    """

    start_index: np.ndarray
    end_index: np.ndarray
    start_offset_s: np.ndarray
    end_offset_s: np.ndarray
    window_s: float


def layout_windows(grid: StateGrid, t_s, window_s: float, bracket=None) -> WindowLayout:
    """Map measurement instants onto the grid (see :class:`WindowLayout`).

    ``bracket`` (bool per measurement): for those, each window end's state is
    the one at or before it (clipped to ``[0, n - 2]``), so the end lies
    between it and the next (interpolated windows, module doc).
    """
    t = np.asarray(t_s, dtype=float)
    start, end = t - window_s / 2, t + window_s / 2
    a, b = grid.nearest(start), grid.nearest(end)
    if bracket is not None and np.any(bracket) and grid.n >= 2:
        def floor(tt):
            k = np.floor((tt - grid.t0_s) / grid.step_s + 1e-9).astype(int)
            return np.clip(k, 0, grid.n - 2)
        a = np.where(bracket, floor(start), a)
        b = np.where(bracket, floor(end), b)
    off_a = start - (grid.t0_s + grid.step_s * a)
    off_b = end - (grid.t0_s + grid.step_s * b)
    # Offsets below a microsecond are rounding of the stamps, not bridging.
    off_a[np.abs(off_a) < 1e-6] = 0.0
    off_b[np.abs(off_b) < 1e-6] = 0.0
    return WindowLayout(a, b, off_a, off_b, float(window_s))


def predict_doppler(p_start, v_start, p_end, v_end, offset_start_s, offset_end_s,
                    illuminator_m, receiver_m, wavelength_m, window_s):
    """Predicted measurement and its Jacobians (the model of the module doc).

    Parameters
    ----------
    p_start, v_start, p_end, v_end : array_like, shape (..., 3)
        States at the grid instants nearest the window's start and end.
    offset_start_s, offset_end_s : array_like, shape (...)
        Window end minus its state's time, s.
    illuminator_m, receiver_m : array_like, shape (..., 3)
    wavelength_m : array_like, shape (...)
    window_s : float
        0 selects the instantaneous Doppler of the start state (then the start
        and end states are the same state).

    Returns
    -------
    doppler_hz : ndarray, shape (...)
    jacobians : tuple of four ndarrays, shape (..., 3)
        d h / d p_start, d h / d v_start, d h / d p_end, d h / d v_end, in
        Hz per m and Hz per (m/s).  For ``window_s == 0`` the end Jacobians
        are zero.
    """
    if window_s == 0:
        f, jp, jv = geometry.bistatic_doppler_jacobians(p_start, v_start, illuminator_m,
                                                        receiver_m, wavelength_m)
        zero = np.zeros_like(jp)
        return f, (jp, jv, zero, zero)
    da = np.asarray(offset_start_s, dtype=float)[..., None]
    db = np.asarray(offset_end_s, dtype=float)[..., None]
    q_start = np.asarray(p_start, dtype=float) + da * np.asarray(v_start, dtype=float)
    q_end = np.asarray(p_end, dtype=float) + db * np.asarray(v_end, dtype=float)
    f, j_start, j_end = geometry.window_mean_doppler_jacobians(q_start, q_end, illuminator_m,
                                                               receiver_m, wavelength_m, window_s)
    return f, (j_start, da * j_start, j_end, db * j_end)


def hermite_weights(w):
    """Cubic Hermite weights of ``p_k, dt v_k, p_{k+1}, dt v_{k+1}`` and their derivatives in ``w``.

    Returns
    -------
    weights, derivatives : tuple of four ndarrays, shape of ``w``
    """
    w = np.asarray(w, dtype=float)
    w2, w3 = w * w, w * w * w
    weights = (2 * w3 - 3 * w2 + 1, w3 - 2 * w2 + w, -2 * w3 + 3 * w2, w3 - w2)
    derivatives = (6 * w2 - 6 * w, 3 * w2 - 4 * w + 1, -6 * w2 + 6 * w, 3 * w2 - 2 * w)
    return weights, derivatives


def predict_doppler_interpolated(start_states, end_states, w_start, w_end, step_s, illuminator_m, receiver_m,
                                 wavelength_m, window_s):
    r"""Window-mean Doppler with both window ends Hermite-interpolated between states (module doc).

    .. math::

        h = -\frac{R(q(w_e)) - R(q(w_s))}{\lambda T}, \qquad
        \frac{\partial h}{\partial p_k} = h_{00} \frac{\partial h}{\partial q}, \;
        \frac{\partial h}{\partial v_k} = h_{10} dt \frac{\partial h}{\partial q}, \; \ldots, \qquad
        \frac{\partial q}{\partial d} = -\frac{1}{dt} \frac{\partial q}{\partial w}

    Parameters
    ----------
    start_states, end_states : tuple of four array_like, shape (..., 3)
        ``p_k, v_k, p_{k+1}, v_{k+1}`` around the window's start and its end.
    w_start, w_end : array_like, shape (...)
        Where the ends lie, in steps after state ``k`` (outside [0, 1]: the
        same cubic, extrapolated).
    step_s : float

    Returns
    -------
    doppler_hz : ndarray, shape (...)
    d_start, d_end : tuple of four ndarrays, shape (..., 3)
        ``dh`` by each of ``p_k, v_k, p_{k+1}, v_{k+1}``, Hz per m and Hz per (m/s).
    dq_start_dw, dq_end_dw : ndarray, shape (..., 3)
        How the ends move per step of ``w``, m.
    dh_dq_start, dh_dq_end : ndarray, shape (..., 3)
        Hz per m; ``dh/dd = -(dh_dq_start . dq_start_dw + dh_dq_end . dq_end_dw) / dt``.
    """
    dt = float(step_s)

    def end(states, w):
        (c0, c1, c2, c3), (e0, e1, e2, e3) = hermite_weights(w)
        p0, v0, p1, v1 = (np.asarray(a, dtype=float) for a in states)
        q = c0[..., None] * p0 + (dt * c1)[..., None] * v0 + c2[..., None] * p1 + (dt * c3)[..., None] * v1
        dq = e0[..., None] * p0 + (dt * e1)[..., None] * v0 + e2[..., None] * p1 + (dt * e3)[..., None] * v1
        return q, (c0, dt * c1, c2, dt * c3), dq

    q_s, ws, dq_s = end(start_states, w_start)
    q_e, we, dq_e = end(end_states, w_end)
    f, j_s, j_e = geometry.window_mean_doppler_jacobians(q_s, q_e, illuminator_m, receiver_m,
                                                         wavelength_m, window_s)
    return (f, tuple(c[..., None] * j_s for c in ws), tuple(c[..., None] * j_e for c in we), dq_s, dq_e,
            j_s, j_e)


@dataclass(frozen=True)
class ConstantVelocity:
    """White-noise-acceleration constant-velocity motion (see module doc).

    Attributes
    ----------
    accel_psd_m2ps3 : float
        Spectral density ``q`` of the acceleration noise per axis, m^2/s^3.
    """

    accel_psd_m2ps3: float = 1.0

    def transition(self, dt_s: float, dim: int) -> np.ndarray:
        """State transition over ``dt_s`` for state ``[p; v]`` of size 2 dim."""
        eye = np.eye(dim)
        return np.block([[eye, dt_s * eye], [np.zeros((dim, dim)), eye]])

    def process_covariance(self, dt_s: float, dim: int) -> np.ndarray:
        """Covariance of ``[w_p; w_v]`` over ``dt_s``."""
        return np.kron(white_noise_acceleration_covariance(dt_s, 1.0), self.accel_psd_m2ps3 * np.eye(dim))


def vertical_velocity_sensitivity(p_start, v_start, p_end, v_end, offset_start_s, offset_end_s,
                                  illuminator_m, receiver_m, wavelength_m, window_s):
    r"""How a Doppler's model moves with an unmodelled vertical velocity ``v_z``, Hz per (m/s).

    Tracking at a known altitude takes ``v_z = 0``; a target that climbs at
    ``v_z`` over the window lies at ``z_0 -+ v_z T/2`` at the window's ends
    (``z_0`` the known altitude at its centre), so with the chord's
    Jacobians ``j_a = dh/dq_a``, ``j_b = dh/dq_b`` of :func:`predict_doppler`
    (3-D, at the known altitude)

    .. math::

        \frac{\partial h}{\partial v_z} = \frac{T}{2}\left(j_{b,z} - j_{a,z}\right)
            = -\frac{g_z(q_a) + g_z(q_b)}{2 \lambda}, \qquad
        g = u_{tx} + u_{rx}

    the mean of the ends' vertical sensitivities ``-(u_tx + u_rx)_z / lam``
    (the instantaneous Doppler's ``dh/dv_z``, used as it is for ``T = 0``).

    Parameters
    ----------
    As :func:`predict_doppler` (positions lifted to 3-D at the known altitude).

    Returns
    -------
    ndarray, shape (...)
        ``dh/dv_z``, Hz per (m/s).
    """
    _, (j_a, j_va, j_b, _) = predict_doppler(p_start, v_start, p_end, v_end, offset_start_s, offset_end_s,
                                            illuminator_m, receiver_m, wavelength_m, window_s)
    if window_s == 0:
        return np.asarray(j_va)[..., 2]
    return 0.5 * float(window_s) * (np.asarray(j_b)[..., 2] - np.asarray(j_a)[..., 2])


@dataclass(frozen=True)
class VerticalMotion:
    r"""The vertical velocity of a "fixed-altitude" flight as zero-mean Gauss-Markov noise.

    Tracking in 2-D at the site's known altitude takes the vertical velocity
    as 0; a multirotor holding its altitude still bobs by a metre or two,
    its vertical velocity a zero-mean first-order Gauss-Markov (OU) process
    of standard deviation ``sigma`` (m/s) and correlation time ``tau`` (s):
    ``E[v_z(t) v_z(t + s)] = sigma^2 exp(-|s| / tau)``.  Through each
    Doppler's vertical sensitivity ``g = dh/dv_z``
    (:func:`vertical_velocity_sensitivity`) it adds ``g m`` to the Doppler,
    ``m`` the mean of ``v_z`` over the window ``T``, of variance

    .. math::

        C(0) = 2 \sigma^2 \frac{\tau^2}{T^2}\left(\frac{T}{\tau} - 1 + e^{-T/\tau}\right)
        \quad (\sigma^2 \text{ for } T = 0), \qquad
        \sigma_f^2 = \sigma_{noise}^2 + C(0)\, g^2

    ``sigma_f`` is the factor's sigma: each Doppler weighted by its own error
    variance.  What this leaves out is the error's correlation: in time (the
    windows of the next ``tau / hop`` Dopplers see nearly the same ``v_z``)
    and across receivers (one ``v_z`` for all of an instant's Dopplers).
    Counting the temporal part in the weights (``sigma_f^2`` times the
    Dopplers per independent one, about ``2 tau / hop`` = 40) was measured
    and dropped: it weights the data 40 times less against the motion prior
    and made the real-dynamics tracks worse (docs/backend.md); the smoothed
    track's covariance gets the correlation's effect as a consider covariance
    instead (:func:`dtrack.backend.integrity.vertical_consider_covariance`),
    and the causal one the long-run variance factor of the residuals
    (:mod:`dtrack.backend.integrity`).

    Attributes
    ----------
    sigma_mps : float
        Standard deviation of the vertical velocity, m/s (0: none).
    tau_s : float
        Its correlation time, s.
    """

    sigma_mps: float = 0.5
    tau_s: float = 1.0

    def window_variance_mps2(self, window_s: float) -> float:
        """``C(0)`` of the class doc: variance of the window-mean vertical velocity, (m/s)^2."""
        s2, tau, T = self.sigma_mps ** 2, float(self.tau_s), float(window_s)
        if T <= 0:
            return s2
        return 2.0 * s2 * (tau / T) ** 2 * (T / tau - 1.0 + np.exp(-T / tau))

    def doppler_variance_hz2(self, sensitivity_hz_per_mps, window_s: float) -> np.ndarray:
        """Each Doppler's vertical error variance ``C(0) g^2``, Hz^2."""
        g2 = np.asarray(sensitivity_hz_per_mps, dtype=float) ** 2
        return self.window_variance_mps2(window_s) * g2
