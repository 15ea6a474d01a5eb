r"""Cramer-Rao bound of a case: the best position accuracy the model allows.

Where it sits: the tracker's reports (ratio to the bound), the evaluation
(error CDFs against the bound) and the layout planner all call
:func:`cramer_rao_bound`.  It uses exactly the tracker's models
(:mod:`dtrack.backend.models`): the same state grid, the window-mean Doppler
of :func:`~dtrack.backend.models.predict_doppler` and the white-noise
acceleration motion of :class:`~dtrack.backend.models.ConstantVelocity`.

The bound
---------
The states ``x_k = [p_k; v_k]`` on the grid form a Gauss-Markov chain (the
motion model is their prior), and each Doppler is ``y_i = h_i(x_{a_i},
x_{b_i}) + n_i`` with ``n_i ~ N(0, sigma^2)`` iid.  The posterior (Bayesian)
information of the whole trajectory, evaluated on the true trajectory
(Tichavsky et al. 1998), is

.. math::

    J = \sum_i \frac{H_i^T H_i}{\sigma^2}
      + \sum_k G_k^T Q^{-1} G_k + J_0, \qquad
    G_k = [-F \;\; I] \text{ on } (x_k, x_{k+1})

with ``H_i`` the Jacobian of ``h_i`` at the true states, ``F``, ``Q`` the
transition and process covariance over one grid step and ``J_0`` the prior
of the first state.  The *smoothing* bound of instant ``k`` is the position
block of ``J^{-1}``; the *filtering* bound is the same for the information
built from the measurements whose window centre is at or before ``t_k``
(``t_i <= t_k``) only.

Prior of the first state
------------------------
The tracker has none: the start is unknown.  ``J`` without ``J_0`` is
singular exactly when the data cannot fix some direction of the trajectory;
it usually is for the filtering bound of the first instants (a few Dopplers
cannot fix a 2-D position and velocity) and usually is not for the smoothing
bound of a whole flight.  So that every number is finite, ``J_0`` is a very
weak, documented prior: position standard deviation
:data:`DIFFUSE_POSITION_STD_M` (1 km, 25 times the simulated area) and velocity
:data:`DIFFUSE_VELOCITY_STD_MPS` (100 m/s) on the first state.  The tests
check that changing them tenfold changes the smoothing bound of an
observable case by less than 1e-6 relative.  Instants whose bound is still
set by this prior (position standard deviation above 1 % of the prior's) are
flagged in :attr:`Bound.filtering_informed` / :attr:`Bound.smoothing_informed`:
there the honest bound is "not observable yet".

Computation
-----------
``J`` is block-banded: a window of ``T`` couples states ``T / dt`` apart.
Grouping ``s >= max(b_i - a_i)`` consecutive states into one super-block makes
it block-tridiagonal, and the diagonal blocks of its inverse follow from one
forward elimination and one backward pass (a Rauch-Tung-Striebel recursion on
the information form), ``O(n s^2 d^3)``.  The filtering bound is a forward
information filter over a sliding window of the states that pending
measurements still touch, marginalising older states by Schur complement.
Both handle 12 000 states in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dpbtrf, dpbtrs

from dtrack.backend.banded import single_threaded_blas
from dtrack.backend.models import (ConstantVelocity, layout_windows, make_state_grid, measurement_times_s,
                                   predict_doppler)
from dtrack.errors import DtrackError
from dtrack.geometry import lift_planar, lift_planar_velocity
from dtrack.types import DopplerMeasurements, Truth

#: Standard deviation of the diffuse prior on the first state's position, m.
DIFFUSE_POSITION_STD_M = 1e3
#: Standard deviation of the diffuse prior on the first state's velocity, m/s.
DIFFUSE_VELOCITY_STD_MPS = 1e2
#: An instant is "informed" when its position std is below this fraction of
#: the prior's.
INFORMED_FRACTION = 0.01


@dataclass
class Bound:
    """The Cramer-Rao bound of a case on the tracker's state grid.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        State instants (:func:`dtrack.backend.models.make_state_grid`), s.
    smoothing_cov_m2 : ndarray, shape (n, d, d)
        Position bound from all measurements, m^2; d = 2 (x, y) for a planar
        site, else 3.
    filtering_cov_m2 : ndarray, shape (n, d, d)
        Position bound from the measurements with window centre <= t_s[k].
    smoothing_informed, filtering_informed : ndarray of bool, shape (n,)
        False where the diffuse prior, not the data, sets the bound.
    prior_position_std_m, prior_velocity_std_mps : float
        The diffuse prior used on the first state.
    noise_hz, window_s, step_s : float
    """

    t_s: np.ndarray
    smoothing_cov_m2: np.ndarray
    filtering_cov_m2: np.ndarray
    smoothing_informed: np.ndarray
    filtering_informed: np.ndarray
    prior_position_std_m: float
    prior_velocity_std_mps: float
    noise_hz: float
    window_s: float
    step_s: float

    @property
    def dim(self) -> int:
        return self.smoothing_cov_m2.shape[1]

    def position_std_m(self, kind: str = "smoothing") -> np.ndarray:
        """Root of the trace of the position bound per instant, m."""
        cov = self.smoothing_cov_m2 if kind == "smoothing" else self.filtering_cov_m2
        return np.sqrt(np.trace(cov, axis1=1, axis2=2))


# --------------------------------------------------------------------- pieces

def true_states(truth: Truth, t_s, altitude_m: float | None):
    """True positions and velocities at ``t_s`` (cubic spline of the truth).

    Parameters
    ----------
    truth : Truth
        2-D truth needs ``altitude_m``; 3-D truth with ``altitude_m`` given
        uses that altitude (the tracker's model of a planar site).
    t_s : array_like, shape (n,)
    altitude_m : float or None

    Returns
    -------
    position_m, velocity_mps : ndarray, shape (n, 3)
    """
    if len(truth.t_s) < 4:
        raise DtrackError("truth: need at least 4 rows for a cubic spline of the trajectory")
    spline = truth.spline()
    t = np.asarray(t_s, dtype=float)
    pos, vel = spline(t), spline(t, 1)
    if altitude_m is not None:
        pos = lift_planar(pos[:, :2], altitude_m)
        vel = lift_planar_velocity(vel[:, :2])
    elif truth.dim != 3:
        raise DtrackError("truth: a site without target_altitude_m needs 3-D truth (t_s,x_m,y_m,z_m)")
    return pos, vel


def measurement_rows(site, measurements: DopplerMeasurements, grid, window_s: float,
                     position_m, velocity_mps):
    """Whitened measurement Jacobians at the true states.

    Returns
    -------
    start_index, end_index : ndarray of int, shape (m,)
        The two states each measurement touches (equal for ``window_s == 0``).
    h_start, h_end : ndarray, shape (m, 2 d)
        ``dh / d[p; v]`` at each state, Hz per unit state (2-D: x, y only).
    """
    d = 2 if site.is_planar else 3
    arrays = site.receiver_arrays()
    tx, rx, lam = arrays.illuminator_m, arrays.receiver_m, arrays.wavelength_m
    idx = measurements.receiver_indices(site.receiver_ids)
    lay = layout_windows(grid, measurements.t_s, window_s)
    a, b = lay.start_index, lay.end_index
    _, (jpa, jva, jpb, jvb) = predict_doppler(
        position_m[a], velocity_mps[a], position_m[b], velocity_mps[b],
        lay.start_offset_s, lay.end_offset_s, tx[idx], rx[idx], lam[idx], window_s)
    h_start = np.concatenate([jpa[:, :d], jva[:, :d]], axis=1)
    h_end = np.concatenate([jpb[:, :d], jvb[:, :d]], axis=1)
    return a, b, h_start, h_end


def motion_information(motion: ConstantVelocity, step_s: float, d: int):
    """Information of one motion factor on ``(x_k, x_{k+1})``.

    Returns
    -------
    kk, kl, ll : ndarray, shape (2 d, 2 d)
        ``F^T W F``, ``-F^T W`` and ``W`` with ``W = Q^{-1}``.
    """
    f = motion.transition(step_s, d)
    w = np.linalg.inv(motion.process_covariance(step_s, d))
    return f.T @ w @ f, -f.T @ w, w


def block_tridiagonal_inverse_diagonal(diag, upper):
    """Diagonal blocks of the inverse of a symmetric positive definite
    block-tridiagonal matrix (or of a stack of them).

    Forward elimination ``D_0 = A_0``, ``D_i = A_i - B_{i-1}^T D_{i-1}^{-1}
    B_{i-1}`` then backward ``S_{N-1} = D_{N-1}^{-1}``, ``S_i = D_i^{-1} + W_i
    S_{i+1} W_i^T`` with ``W_i = D_i^{-1} B_i``.

    Parameters
    ----------
    diag : ndarray, shape (..., N, S, S)
        Diagonal blocks ``A_i``; leading axes index independent matrices.
    upper : ndarray, shape (..., N - 1, S, S)
        Blocks ``B_i`` above the diagonal (``A[i, i+1]``).

    Returns
    -------
    ndarray, shape (..., N, S, S)
        Diagonal blocks of the inverse.
    """
    n = diag.shape[-3]
    d_inv = np.empty_like(diag)
    w = np.empty_like(upper)
    current = diag[..., 0, :, :]
    for i in range(n):
        # LU inverse of a small block: as accurate as Cholesky here and
        # without SciPy's per-call overhead, which dominates at this size.
        d_inv[..., i, :, :] = np.linalg.inv(current)
        if i < n - 1:
            w[..., i, :, :] = d_inv[..., i, :, :] @ upper[..., i, :, :]
            current = diag[..., i + 1, :, :] - np.swapaxes(upper[..., i, :, :], -1, -2) @ w[..., i, :, :]
            current = 0.5 * (current + np.swapaxes(current, -1, -2))
    out = np.empty_like(diag)
    out[..., -1, :, :] = d_inv[..., -1, :, :]
    for i in range(n - 2, -1, -1):
        wi = w[..., i, :, :]
        s = d_inv[..., i, :, :] + wi @ out[..., i + 1, :, :] @ np.swapaxes(wi, -1, -2)
        out[..., i, :, :] = 0.5 * (s + np.swapaxes(s, -1, -2))
    return out


def _add_pairs(diag, upper, s, m, i, j, c):
    """Add contributions ``c[r]`` (m x m) at state pairs (i[r], j[r]), i <= j,
    and their transposes, into the super-block storage."""
    bi, bj = i // s, j // s
    if np.any(bj > bi + 1) or np.any(bj < bi):
        raise AssertionError("super-block smaller than the span of a factor")
    size = s * m
    ar = np.arange(m)
    rows_i = ((i % s) * m)[:, None, None] + ar[None, :, None]
    cols_j = ((j % s) * m)[:, None, None] + ar[None, None, :]
    c = np.broadcast_to(c, (len(i), m, m))

    def accumulate(target, block, rows, cols, values):
        # bincount on flat indices: a summing scatter much faster than add.at.
        flat = (block[:, None, None] * size + rows) * size + cols
        target += np.bincount(flat.ravel(), values.ravel(), minlength=target.size).reshape(target.shape)

    same = bi == bj
    if np.any(same):
        accumulate(diag, bi[same], rows_i[same], cols_j[same], c[same])
        off = same & (i != j)
        if np.any(off):
            rows_j = ((j[off] % s) * m)[:, None, None] + ar[None, :, None]
            cols_i = ((i[off] % s) * m)[:, None, None] + ar[None, None, :]
            accumulate(diag, bi[off], rows_j, cols_i, np.transpose(c[off], (0, 2, 1)))
    nxt = bj == bi + 1
    if np.any(nxt):
        accumulate(upper, bi[nxt], rows_i[nxt], cols_j[nxt], c[nxt])


def _smoothing(n, d, a, b, h_start, h_end, noise_hz, motion_blocks, prior, chain_starts=(0,),
               batch=1, span=None):
    """Position blocks of ``J^{-1}`` for ``n`` states (all data).

    ``chain_starts`` lists the states that begin an independent trajectory
    (no motion factor from the state before, the diffuse prior on it).  With
    ``batch`` equal chains of ``n / batch`` states, each a multiple of the
    super-block size ``span``, the chains are inverted as one stack.
    """
    m = 2 * d
    s = span or max(1, int(np.max(b - a)) if len(a) else 1)
    nb = -(-n // s)
    n_pad = nb * s  # extra motion-linked states at the end change no marginal
    size = s * m
    diag = np.zeros((nb, size, size))
    upper = np.zeros((max(nb - 1, 0), size, size))
    inv_var = 1.0 / noise_hz**2
    # Measurements: (a, a), (b, b), (a, b).
    same = a == b
    h_a = np.where(same[:, None], h_start + h_end, h_start)
    aa = inv_var * h_a[:, :, None] * h_a[:, None, :]
    _add_pairs(diag, upper, s, m, a, a, aa)
    o = ~same
    if np.any(o):
        bb = inv_var * h_end[o, :, None] * h_end[o, None, :]
        ab = inv_var * h_start[o, :, None] * h_end[o, None, :]
        _add_pairs(diag, upper, s, m, b[o], b[o], bb)
        _add_pairs(diag, upper, s, m, a[o], b[o], ab)
    kk, kl, ll = motion_blocks
    starts = np.asarray(chain_starts, dtype=int)
    linked = np.ones(n_pad - 1, dtype=bool)
    linked[starts[starts > 0] - 1] = False
    k = np.flatnonzero(linked)
    _add_pairs(diag, upper, s, m, k, k, kk)
    _add_pairs(diag, upper, s, m, k + 1, k + 1, ll)
    _add_pairs(diag, upper, s, m, k, k + 1, kl)
    _add_pairs(diag, upper, s, m, starts, starts, prior)
    if batch > 1:
        # Chains end on block boundaries, so the blocks between them are zero.
        per = nb // batch
        full = np.concatenate([upper, np.zeros((1, size, size))]).reshape(batch, per, size, size)
        inv = block_tridiagonal_inverse_diagonal(diag.reshape(batch, per, size, size),
                                                 full[:, :-1]).reshape(nb, size, size)
    else:
        inv = block_tridiagonal_inverse_diagonal(diag, upper)
    # State j sits in block j // s at offset (j % s) m; keep its position part.
    j = np.arange(n)
    off = (j % s) * m
    ar = np.arange(d)
    return inv[(j // s)[:, None, None], off[:, None, None] + ar[None, :, None],
               off[:, None, None] + ar[None, None, :]]


def _filtering(n, d, t_grid, t_meas, a, b, h_start, h_end, noise_hz, motion_blocks, prior):
    """Forward information filter over a sliding window of states."""
    m = 2 * d
    kk, kl, ll = motion_blocks
    inv_var = 1.0 / noise_hz**2
    nmeas = len(t_meas)
    # Measurements are in time order; the first one after each instant.
    tol = 1e-9
    upto = np.searchsorted(t_meas, t_grid + tol, side="right")
    # Smallest start state of any measurement from index i on.
    suffix_min_a = np.minimum.accumulate(np.append(a, n)[::-1])[::-1]
    lo, hi = 0, 0  # window holds states lo..hi
    info = prior.copy()
    out = np.empty((n, d, d))
    done = 0
    for k in range(n):
        new = slice(done, upto[k])
        need_hi = k
        if upto[k] > done:
            need_hi = max(need_hi, int(b[new].max()))
        while hi < need_hi:
            w = (hi - lo + 1) * m
            grown = np.zeros((w + m, w + m))
            grown[:w, :w] = info
            grown[w - m:w, w - m:w] += kk
            grown[w - m:w, w:] += kl
            grown[w:, w - m:w] += kl.T
            grown[w:, w:] += ll
            info = grown
            hi += 1
        for i in range(done, upto[k]):
            ia, ib = (a[i] - lo) * m, (b[i] - lo) * m
            if a[i] == b[i]:
                h = h_start[i] + h_end[i]
                info[ia:ia + m, ia:ia + m] += inv_var * np.outer(h, h)
            else:
                info[ia:ia + m, ia:ia + m] += inv_var * np.outer(h_start[i], h_start[i])
                info[ib:ib + m, ib:ib + m] += inv_var * np.outer(h_end[i], h_end[i])
                c = inv_var * np.outer(h_start[i], h_end[i])
                info[ia:ia + m, ib:ib + m] += c
                info[ib:ib + m, ia:ia + m] += c.T
        done = upto[k]
        ik = (k - lo) * m
        e = np.zeros((info.shape[0], d))
        e[ik:ik + d] = np.eye(d)
        cov = cho_solve(cho_factor(info), e)[ik:ik + d]
        out[k] = 0.5 * (cov + cov.T)
        # Marginalise states that neither the next instant nor any pending
        # measurement needs.
        keep_from = min(k + 1, int(suffix_min_a[done]) if done < nmeas else k + 1)
        keep_from = min(keep_from, hi)
        drop = keep_from - lo
        if drop > 0:
            r = drop * m
            f = cho_factor(info[:r, :r])
            info = info[r:, r:] - info[r:, :r] @ cho_solve(f, info[:r, r:])
            info = 0.5 * (info + info.T)
            lo = keep_from
    return out


# --------------------------------------------------------------------- the API

@single_threaded_blas
def cramer_rao_bound(site, measurements: DopplerMeasurements, truth: Truth, *, noise_hz: float,
                     window_s: float, motion: ConstantVelocity, step_s: float | None = None,
                     prior_position_std_m: float = DIFFUSE_POSITION_STD_M,
                     prior_velocity_std_mps: float = DIFFUSE_VELOCITY_STD_MPS,
                     filtering: bool = True) -> Bound:
    """Smoothing and filtering Cramer-Rao bounds of a case (see module doc).

    Parameters
    ----------
    site : dtrack.io.site.Site
        2-D (x, y at ``site.target_altitude_m``) when planar, else 3-D.
    measurements : DopplerMeasurements
        Which receivers measured when (their values are not used).
    truth : Truth
        The true trajectory; interpolated to the grid by a cubic spline,
        velocity from its derivative.
    noise_hz : float
        Standard deviation of each Doppler's (iid Gaussian) noise, Hz.
    window_s : float
        Integration window of the Dopplers, s (0: instantaneous).
    motion : ConstantVelocity
        The tracker's motion model.
    step_s : float, optional
        State spacing (the measurement spacing by default).
    prior_position_std_m, prior_velocity_std_mps : float
        The diffuse prior on the first state (module doc).
    filtering : bool
        Compute the filtering bound too (the slower half).

    Returns
    -------
    Bound
    """
    if noise_hz <= 0:
        raise ValueError(f"noise_hz must be positive, got {noise_hz}")
    if len(measurements) == 0:
        raise DtrackError("no Doppler measurements: the bound needs at least one")
    d = 2 if site.is_planar else 3
    grid = make_state_grid(measurements.t_s, window_s, step_s)
    t_grid = grid.t_s
    pos, vel = true_states(truth, t_grid, site.target_altitude_m)
    a, b, h_start, h_end = measurement_rows(site, measurements, grid, window_s, pos, vel)
    motion_blocks = motion_information(motion, grid.step_s, d)
    prior = np.diag(np.r_[np.full(d, prior_position_std_m**-2.0), np.full(d, prior_velocity_std_mps**-2.0)])
    n = grid.n
    smooth = _smoothing(n, d, a, b, h_start, h_end, noise_hz, motion_blocks, prior)
    if filtering:
        filt = _filtering(n, d, t_grid, measurements.t_s, a, b, h_start, h_end, noise_hz,
                          motion_blocks, prior)
    else:
        filt = np.full_like(smooth, np.nan)
    limit = (INFORMED_FRACTION * prior_position_std_m) ** 2

    def informed(cov):
        return np.max(np.diagonal(cov, axis1=1, axis2=2), axis=1) < limit

    return Bound(t_grid, smooth, filt, informed(smooth), informed(filt), float(prior_position_std_m),
                 float(prior_velocity_std_mps), float(noise_hz), float(window_s), float(grid.step_s))


@single_threaded_blas
def straight_pass_bound(site, centre_m, velocity_mps, *, noise_hz: float, window_s: float,
                        hop_s: float, motion: ConstantVelocity, duration_s: float,
                        prior_position_std_m: float = DIFFUSE_POSITION_STD_M,
                        prior_velocity_std_mps: float = DIFFUSE_VELOCITY_STD_MPS) -> np.ndarray:
    """Smoothing bound at the midpoint of many straight constant-velocity passes.

    Each pass lasts ``duration_s``, runs through ``centre_m`` at its midpoint
    with ``velocity_mps`` and is measured by every receiver every ``hop_s``
    (windows of ``window_s``), as :func:`cramer_rao_bound` would see it; the
    passes share one sparsity pattern, so their information is assembled in
    one vectorised step and each is factorised as a banded matrix (LAPACK
    ``pbtrf``, ``O(n w^2)`` for band width ``w``).  This is what the layout
    planner maps.

    Parameters
    ----------
    site : Site
    centre_m : array_like, shape (N, d)
        Midpoints (x, y for a planar site, x, y, z otherwise), m.
    velocity_mps : array_like, shape (N, d)
    noise_hz, window_s, hop_s, motion, duration_s :
        As for :func:`cramer_rao_bound`; ``hop_s`` is the measurement (and
        state) spacing.

    Returns
    -------
    ndarray, shape (N, d, d)
        Position bound at each pass's midpoint, m^2.
    """
    d = 2 if site.is_planar else 3
    centre = np.atleast_2d(np.asarray(centre_m, dtype=float))
    vel = np.atleast_2d(np.asarray(velocity_mps, dtype=float))
    n_pass = len(centre)
    chunk = 128  # passes assembled at once: bounds the memory of the band arrays
    if n_pass > chunk:
        return np.concatenate([
            straight_pass_bound(site, centre[i:i + chunk], vel[i:i + chunk], noise_hz=noise_hz,
                                window_s=window_s, hop_s=hop_s, motion=motion, duration_s=duration_s,
                                prior_position_std_m=prior_position_std_m,
                                prior_velocity_std_mps=prior_velocity_std_mps)
            for i in range(0, n_pass, chunk)])
    t_meas = measurement_times_s(duration_s, window_s, hop_s)
    grid = make_state_grid(t_meas, window_s, hop_s)
    lay = layout_windows(grid, t_meas, window_s)
    n = grid.n
    mid = 0.5 * (grid.t_s[0] + grid.t_s[-1])
    tau = grid.t_s - mid
    pos = centre[:, None, :] + tau[None, :, None] * vel[:, None, :]
    v_all = np.broadcast_to(vel[:, None, :], pos.shape)
    if d == 2:
        pos = lift_planar(pos, site.target_altitude_m)
        v_all = lift_planar_velocity(v_all)
    arrays = site.receiver_arrays()
    tx, rx, lam = arrays.illuminator_m, arrays.receiver_m, arrays.wavelength_m
    a, b = lay.start_index, lay.end_index
    sel = (slice(None), slice(None), None)
    _, (jpa, jva, jpb, jvb) = predict_doppler(
        pos[:, a][sel], v_all[:, a][sel], pos[:, b][sel], v_all[:, b][sel],
        lay.start_offset_s[None, :, None], lay.end_offset_s[None, :, None], tx, rx, lam, window_s)
    h_start = np.concatenate([jpa[..., :d], jva[..., :d]], axis=-1)
    h_end = np.concatenate([jpb[..., :d], jvb[..., :d]], axis=-1)
    m = 2 * d
    prior = np.diag(np.r_[np.full(d, prior_position_std_m**-2.0), np.full(d, prior_velocity_std_mps**-2.0)])
    # Every pass has the same sparsity: build the band structure once.  Per
    # window: its outer products summed over receivers, (pass, window, m, m).
    inv_var = 1.0 / noise_hz**2
    same = (a == b)[None, :, None, None]
    haa = np.einsum("pwri,pwrj->pwij", h_start, h_start)
    hbb = np.einsum("pwri,pwrj->pwij", h_end, h_end)
    hab = np.einsum("pwri,pwrj->pwij", h_start, h_end)
    aa = inv_var * np.where(same, haa + hbb + hab + np.swapaxes(hab, -1, -2), haa)
    bb = inv_var * np.where(same, 0.0, hbb)
    ab_ = inv_var * np.where(same, 0.0, hab)
    kk, kl, ll = motion_information(motion, hop_s, d)
    k = np.arange(n - 1)
    pairs_i = np.concatenate([a, b, a, k, k + 1, k, [0]])
    pairs_j = np.concatenate([a, b, b, k, k + 1, k + 1, [0]])
    n_w = len(a)
    values = np.concatenate([aa, bb, ab_], axis=1)  # (pass, 3 windows, m, m)
    fixed = np.concatenate([np.broadcast_to(kk, (n - 1, m, m)), np.broadcast_to(ll, (n - 1, m, m)),
                            np.broadcast_to(kl, (n - 1, m, m)), prior[None]])
    ar = np.arange(m)
    rows = pairs_i[:, None, None] * m + ar[None, :, None]
    cols = pairs_j[:, None, None] * m + ar[None, None, :]
    upper = (rows <= cols)
    width = int(np.max(cols - rows))
    size = n * m
    band_index = ((width + rows - cols) * size + cols)
    n_data = 3 * n_w
    scatter_data = sp.csr_matrix((np.ones(int(upper[:n_data].sum())),
                                  (np.arange(int(upper[:n_data].sum())), band_index[:n_data][upper[:n_data]])),
                                 shape=(int(upper[:n_data].sum()), (width + 1) * size))
    band_fixed = np.bincount(band_index[n_data:][upper[n_data:]], fixed[upper[n_data:]],
                             minlength=(width + 1) * size)
    # (band x entries) sparse times (entries x passes) dense: the scatter-add.
    band = (scatter_data.T @ values.reshape(n_pass, -1)[:, upper[:n_data].ravel()].T).T + band_fixed[None]
    band = band.reshape(n_pass, width + 1, size)
    k_mid = int(np.argmin(np.abs(tau)))
    unit = np.zeros((size, d))
    unit[k_mid * m + np.arange(d), np.arange(d)] = 1.0
    out = np.empty((n_pass, d, d))
    band = np.ascontiguousarray(band)
    for i in range(n_pass):
        # LAPACK directly: SciPy's cholesky_banded wrapper costs 5x the work here.
        factor, info = dpbtrf(band[i], lower=0)
        if info != 0:
            raise np.linalg.LinAlgError(f"pass {i}: information not positive definite (dpbtrf info {info})")
        x, info = dpbtrs(factor, unit, lower=0)
        c = x[k_mid * m:k_mid * m + d]
        out[i] = 0.5 * (c + c.T)
    return out
