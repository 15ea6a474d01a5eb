r"""Self-calibration: each receiver's Doppler noise and the flight's motion
intensity, estimated from the data.

Where it sits: :mod:`dtrack.backend.tracker` calls :func:`calibrate` on each
segment after the robust solve and before the outliers are dropped; the
factors then use the estimated noise and ``q``, and the covariances follow.

Variance components
-------------------
The graph has one variance component per receiver (its Dopplers' noise
``s_g^2``) and one for the motion (``q``).  At a solution, the whitened
system ``A`` (:meth:`~dtrack.backend.graph.Problem.linearize`) gives each row
``i`` its leverage ``h_i = a_i^T H^{-1} a_i`` (``H = A^T A``) and redundancy
``r_i = 1 - h_i``; the redundancies sum to the degrees of freedom
``rows - parameters``.  The estimate of each component (Förstner's iterated
variance-component estimation, which at its fixed point is the restricted
maximum likelihood of the components) is

.. math::

    \hat s_g^2 = \frac{\sum_{i \in g} e_i^2}{\sum_{i \in g} r_i}, \qquad
    \hat q = q \, \frac{\sum_{i \in \mathrm{motion}} b_i^2}{\sum_{i \in \mathrm{motion}} r_i}

with ``e_i`` the Doppler residual (Hz) and ``b_i`` the whitened motion
residual: the residuals' sum of squares divided by their own degrees of
freedom, not by their count, so what the track absorbs is not mistaken for
a small noise.  Each round re-solves the track with the new weights, until
the components change by less than :data:`TOLERANCE`.

Correlated Dopplers
-------------------
Overlapping CAF windows (and a front end's smoothing) correlate the errors
of consecutive Dopplers of one receiver.  Under ``noise_model = estimated``
the correlation is measured, per receiver, from the autocorrelation
``rho_j`` of its residuals at lags of ``j`` hops, as the integrated
autocorrelation time (effective sample count)

.. math::

    \tau_g = 1 + 2 \sum_{j \ge 1} \rho_j

summed by Geyer's initial positive sequence (pairs of lags while their sum
is positive), never below 1.  ``tau_g`` consecutive correlated Dopplers
carry the low-frequency information of one independent Doppler, which is
what a smoother averaging many windows sees, so each factor's sigma is
``s_g sqrt(tau_g)`` (the fixed ``overlap`` model with ``N`` measured instead
of assumed to be ``window / hop``).

Guards against an over-confident covariance: ``q`` is held at its
starting value while the noise and its correlation are first estimated
(phase A), then estimated with them (phase B); when any receiver's errors
are slow (``tau >`` :data:`CORRELATED_TAU`) every receiver gets the largest
``tau`` and at least the pooled noise, because with one redundant Doppler per
instant the track can take up two receivers' slow errors and leave their
residuals small and white; a component with fewer than :data:`MIN_DOF`
effective degrees of freedom is not let below its starting value; the
residuals of gross outliers (beyond ``reject_sigma`` robust sigmas, from the
median absolute deviation of the leverage-standardised residuals) are left
out of the sums; ``tau`` is never below 1.

References
----------
W. Förstner, "Ein Verfahren zur Schätzung von Varianz- und
Kovarianzkomponenten", Allgemeine Vermessungs-Nachrichten 86, 1979.
K.-R. Koch, "Parameter Estimation and Hypothesis Testing in Linear Models",
Springer, 1999, section 3.6 (variance components, iterated estimates).
C. J. Geyer, "Practical Markov chain Monte Carlo", Statistical Science 7,
1992 (initial positive sequence estimator of the autocorrelation time).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dtrack.backend.banded import release_freed_memory
from dtrack.backend.batch import levenberg_marquardt
from dtrack.backend.graph import Problem
from dtrack.backend.models import ConstantVelocity, MIN_STEP_S
from dtrack.backend.noise import overlap_factor

#: Fewest effective degrees of freedom (redundancy / tau) of a component for
#: it to be estimated; below, it keeps its starting value.  With 30 the
#: relative standard deviation of a variance estimate is sqrt(2/30) = 26 %.
MIN_DOF = 30.0
#: An effective count above this means slow (correlated) errors: a white
#: sequence of a few hundred Dopplers measures 1 +- 0.2.
CORRELATED_TAU = 1.5
#: An effective count above this many times the windows' overlap
#: (``window_s / step``, :func:`~dtrack.backend.noise.overlap_factor`) is
#: more than overlapping windows explain: the residuals follow a misfit of
#: the track (a wrong minimum measured 60-200 against an overlap of 10; a
#: correct track on a capture about 7).
MISFIT_OVERLAP_FACTOR = 2.0
#: Rounds stop when every component changes by less than this (relative).
TOLERANCE = 0.02
#: Most re-solve rounds.
MAX_ROUNDS = 8
#: Bounds of q, m^2/s^3: numerical guards of the motion factors' whitening,
#: far outside what a drone flies.
MIN_ACCEL_PSD, MAX_ACCEL_PSD = 1e-4, 1e4
#: MAD to standard deviation of a Gaussian.
MAD_TO_SIGMA = 1.4826


@dataclass
class Calibration:
    """What the data said of their own noise and motion.

    Attributes
    ----------
    receiver_ids : list of str
        As in ``site.receivers``.
    noise_hz : ndarray, shape (n_receivers,)
        Each receiver's estimated per-Doppler noise ``s_g``, Hz (NaN for a
        receiver without Dopplers in this segment).
    effective_count : ndarray, shape (n_receivers,)
        ``tau_g``: consecutive Dopplers per independent one (1: independent).
    accel_psd_m2ps3 : float
        The motion intensity q used.
    dof : ndarray, shape (n_receivers,)
        Each receiver's effective degrees of freedom (redundancy / tau).
    motion_dof : float
        Redundancy of the motion rows.
    estimated_noise, estimated_motion : bool
        Which components were estimated (the others kept as configured).
    rounds : int
        Re-solve rounds run.
    converged : bool
    window_count : float
        How many consecutive Dopplers share window samples (``window_s /
        step``; 1 for instantaneous Dopplers): the effective count a correct
        track's residuals may carry from the windows alone.
    """

    receiver_ids: list
    noise_hz: np.ndarray
    effective_count: np.ndarray
    accel_psd_m2ps3: float
    dof: np.ndarray
    motion_dof: float
    estimated_noise: bool
    estimated_motion: bool
    rounds: int = 0
    converged: bool = True
    window_count: float = 1.0

    def sigma_hz(self, receiver_index) -> np.ndarray:
        """Each Doppler's factor sigma ``s_g sqrt(tau_g)``, Hz."""
        i = np.asarray(receiver_index, dtype=int)
        return self.noise_hz[i] * np.sqrt(self.effective_count[i])

    def to_dict(self) -> dict:
        """For summary.json: per receiver id its noise (Hz), effective count and
        degrees of freedom; q (m^2/s^3)."""
        rx = {}
        for j, rid in enumerate(self.receiver_ids):
            if np.isfinite(self.noise_hz[j]):
                rx[rid] = {"noise_hz": float(self.noise_hz[j]),
                           "effective_count": float(self.effective_count[j]),
                           "dof": float(self.dof[j])}
        return {"receivers": rx, "accel_psd_m2ps3": float(self.accel_psd_m2ps3),
                "motion_dof": float(self.motion_dof), "estimated_noise": self.estimated_noise,
                "estimated_motion": self.estimated_motion, "rounds": self.rounds,
                "converged": self.converged}


def apply(problem: Problem, calibration: Calibration) -> Problem:
    """``problem`` with the calibration's factor sigmas and motion intensity."""
    return replace(problem, sigma_hz=calibration.sigma_hz(problem.receiver_index),
                   motion=ConstantVelocity(float(calibration.accel_psd_m2ps3)))


def row_leverages(problem: Problem, x, priors=()) -> tuple[np.ndarray, np.ndarray]:
    """Leverage ``h_i = a_i^T H^{-1} a_i`` of every whitened row at ``x``.

    Rows as :meth:`Problem.linearize` stacks them: the Dopplers, then the
    motion links (``2 d`` rows each), then the priors.  ``H = A^T A`` is
    banded (:mod:`dtrack.backend.banded`) and every row lies within its
    band, so each row's leverage is read off the window of ``H^{-1}`` that
    the Takahashi sweep of the banded Cholesky holds when it passes the
    row's first column (:meth:`~dtrack.backend.banded.BandedCholesky.leverages`):
    linear in the track, with the band and one window in memory (no copy
    of ``A``, no sparse ``H``).

    Returns
    -------
    leverage : ndarray, shape (rows,)
    b : ndarray, shape (rows,)
        The whitened residuals of the same rows.

    Raises
    ------
    numpy.linalg.LinAlgError
        ``H`` is not positive definite (to working precision).
    ValueError
        The problem has free clock offsets (their columns couple every
        state; the calibration runs without them).
    """
    if problem.n_clock:
        raise ValueError("row_leverages: a problem with free clock offsets is not banded")
    A, b, _ = problem.linearize(x, priors)
    chol = problem.information(A).cholesky(overwrite=True)
    lev = chol.leverages(A)
    freed = chol.cb.nbytes + A.data.nbytes + A.indices.nbytes
    del chol, A
    release_freed_memory(freed)
    return lev, b


def effective_count(t_s, residual_hz, max_lag: int | None = None) -> float:
    """Integrated autocorrelation time of one receiver's residuals (module doc).

    Parameters
    ----------
    t_s : ndarray, shape (m,)
        Stamps of the receiver's Dopplers, s (gaps allowed: only pairs the
        right number of hops apart count).
    residual_hz : ndarray, shape (m,)
        Their residuals, Hz (NaN: left out, e.g. an outlier).
    max_lag : int, optional
        Longest lag summed, in hops (a quarter of the sequence by default).

    Returns
    -------
    float
        ``tau >= 1``; 1 when there are too few residuals to tell.
    """
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(residual_hz, dtype=float)
    ok = np.isfinite(e)
    t, e = t[ok], e[ok]
    if len(t) < 8:
        return 1.0
    order = np.argsort(t)
    t, e = t[order], e[order]
    d = np.diff(t)
    d = d[d >= MIN_STEP_S]
    if not len(d):
        return 1.0
    hop = float(np.median(d))
    k = np.rint((t - t[0]) / hop).astype(int)
    seq = np.full(int(k.max()) + 1, np.nan)
    seq[k] = e - e.mean()
    have = np.isfinite(seq)
    z = np.where(have, seq, 0.0)
    var = float(np.mean(z[have] ** 2))
    if var <= 0:
        return 1.0
    L = len(seq)
    max_lag = max(1, L // 4 if max_lag is None else int(max_lag))

    def rho(j):
        pairs = np.count_nonzero(have[:-j] & have[j:]) if j < L else 0
        return float(np.dot(z[:-j], z[j:]) / pairs / var) if pairs > 0 else 0.0

    # Geyer's initial positive sequence: Gamma_m = rho_2m + rho_2m+1 while > 0
    tau = -1.0
    prev = np.inf
    for m in range(0, max_lag // 2 + 1):
        g = (1.0 if m == 0 else rho(2 * m)) + rho(2 * m + 1)
        if g <= 0:
            break
        g = min(g, prev)  # initial monotone sequence
        tau += 2.0 * g
        prev = g
    return max(1.0, tau)


def calibrate(problem: Problem, x, *, estimate_noise: bool, estimate_motion: bool,
              noise_model: str = "estimated", reject_sigma: float = 4.0, max_iterations: int = 50,
              start: Calibration | None = None) -> tuple[Problem, np.ndarray, Calibration]:
    """Estimate the noise components and q, re-solving the track (module doc).

    Parameters
    ----------
    problem : Problem
        A segment's problem; its ``sigma_hz`` and ``motion`` are the starting
        values.
    x : ndarray, shape (n, 2 d)
        A solution of ``problem`` (the robust solve's).
    estimate_noise, estimate_motion : bool
        Which components to estimate (the others are kept).
    noise_model : {"estimated", "independent", "overlap"}
        ``estimated``: each receiver's ``tau`` from its residuals; otherwise
        ``tau`` stays what the starting sigmas imply (1 for independent; the
        overlap model's N is already in the starting sigma and is kept as a
        factor on the estimated noise).
    reject_sigma : float
        Residuals beyond this many robust sigmas are left out of the sums (0:
        none).
    max_iterations : int
        Levenberg-Marquardt iterations per re-solve.
    start : Calibration, optional
        Starting values (a previous calibration), instead of ``problem``'s.

    Returns
    -------
    problem : Problem
        With the calibrated sigmas and q (:func:`apply`).
    x : ndarray
        The track re-solved with them.
    calibration : Calibration
    """
    site = problem.site
    ids = list(site.receiver_ids)
    nr = len(ids)
    ri = problem.receiver_index
    m = problem.n_measurements
    present = np.array([np.any(ri == g) for g in range(nr)])
    if start is not None:
        s_g = start.noise_hz.copy()
        tau_fixed = start.effective_count.copy()
        q = float(start.accel_psd_m2ps3)
    else:
        s_g = np.full(nr, np.nan)
        for g in np.flatnonzero(present):
            s_g[g] = float(np.median(problem.sigma_hz[ri == g]))
        tau_fixed = np.ones(nr)
        if noise_model == "overlap":
            # the fixed overlap model: N stays, the noise under it is estimated
            tau_fixed[:] = overlap_factor(problem.config.window_s, problem.grid.step_s)
            s_g = s_g / np.sqrt(tau_fixed)
        q = float(problem.motion.accel_psd_m2ps3)
    tau = tau_fixed.copy()
    dof = np.zeros(nr)
    motion_dof = 0.0
    calib = Calibration(ids, s_g, tau, q, dof, motion_dof, estimate_noise, estimate_motion)
    if not (estimate_noise or estimate_motion):
        return apply(problem, calib), x, calib
    x = np.array(x, dtype=float)
    converged = False
    measure_tau = estimate_noise and noise_model == "estimated"
    # Two phases.  A: q held at its starting value while the noise and its
    # correlation are estimated.  B: q estimated too.  A free q can follow
    # slow noise of some receivers (two Dopplers fit any planar velocity),
    # leaving white, small residuals: slow noise would be read as motion and
    # the noise as small; the pooled floor below guards against that too.
    phases = [p for p, on in (("A", estimate_noise), ("B", estimate_motion)) if on]
    s_start = s_g.copy()
    rounds = 0
    for phase in phases:
        for _ in range(MAX_ROUNDS):
            rounds += 1
            pr = apply(problem, Calibration(ids, s_g, tau, q, dof, motion_dof, estimate_noise,
                                            estimate_motion))
            x = levenberg_marquardt(pr, x, max_iterations=max_iterations).x
            try:
                lev, b = row_leverages(pr, x)
            except np.linalg.LinAlgError:
                break  # the data do not determine the track: keep the last values
            err, _ = pr.doppler_residuals(x)
            red = np.clip(1.0 - lev, 0.0, 1.0)
            new_s, new_tau, new_q = s_g.copy(), tau.copy(), q
            ss, rs = np.zeros(nr), np.zeros(nr)
            for g in np.flatnonzero(present):
                sel = ri == g
                e, r = err[sel], red[:m][sel]
                inlier = _inliers(e, r, reject_sigma)
                rsum = float(r[inlier].sum())
                if measure_tau:
                    new_tau[g] = effective_count(problem.t_s[sel], np.where(inlier, e, np.nan))
                dof[g] = rsum / new_tau[g]
                # the variance needs enough degrees of freedom; a measured
                # correlation only ever inflates the sigma
                ss[g], rs[g] = float(np.sum(e[inlier] ** 2)), rsum
                if estimate_noise and rsum > 0:
                    new_s[g] = float(np.sqrt(ss[g] / rsum))
                    if dof[g] < MIN_DOF:
                        # too few degrees of freedom to trust a small value
                        new_s[g] = max(new_s[g], s_start[g])
            if estimate_noise and measure_tau and np.max(new_tau[present]) > CORRELATED_TAU and rs.sum() > 0:
                # slow errors: with one redundant Doppler per instant the track
                # can take up two receivers' slow errors and leave their
                # residuals small and white; the pooled variance, which keeps
                # what they pushed onto the others, is the floor of every
                # receiver's, and the largest correlation is every receiver's
                # (the windows, and so the correlation, are the front end's)
                new_s[present] = np.maximum(new_s[present], np.sqrt(ss.sum() / rs.sum()))
                new_tau[present] = np.max(new_tau[present])
                dof[present] = rs[present] / new_tau[present]
            bm, rm = b[m:m + _motion_rows(pr)], red[m:m + _motion_rows(pr)]
            motion_dof = float(rm.sum())
            if phase == "B" and motion_dof >= MIN_DOF:
                new_q = float(np.clip(q * float(bm @ bm) / motion_dof, MIN_ACCEL_PSD, MAX_ACCEL_PSD))
            change = max(np.nanmax(np.abs(new_s * np.sqrt(new_tau) / (s_g * np.sqrt(tau)) - 1.0), initial=0.0),
                         abs(new_q / q - 1.0))
            s_g, tau, q = new_s, new_tau, new_q
            converged = bool(change < TOLERANCE)
            if converged:
                break
    calib = Calibration(ids, s_g, tau, q, dof, motion_dof, estimate_noise, estimate_motion, rounds, converged,
                        overlap_factor(problem.config.window_s, problem.grid.step_s))
    pr = apply(problem, calib)
    x = levenberg_marquardt(pr, x, max_iterations=max_iterations).x
    return pr, x, calib


def _motion_rows(problem: Problem) -> int:
    return max(problem.n_states - 1, 0) * problem.state_size


def _inliers(e, redundancy, reject_sigma: float) -> np.ndarray:
    """Residuals within ``reject_sigma`` robust sigmas (MAD of ``e / sqrt(r)``)."""
    if reject_sigma <= 0 or len(e) < 3:
        return np.ones(len(e), dtype=bool)
    z = e / np.sqrt(np.maximum(redundancy, 1e-3))
    scale = MAD_TO_SIGMA * float(np.median(np.abs(z - np.median(z))))
    if not scale > 0:
        return np.ones(len(e), dtype=bool)
    return np.abs(z - np.median(z)) <= reject_sigma * scale
