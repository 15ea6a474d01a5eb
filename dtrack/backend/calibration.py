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

Vertical motion
---------------
In 2-D at a known altitude each Doppler also carries the error of the
target's unmodelled vertical velocity, variance ``theta u_i`` with
``theta = sigma_vz^2`` and ``u_i = C(0) g_i^2 / sigma_vz^2``
(:class:`~dtrack.backend.models.VerticalMotion`, ``g_i`` the Doppler's
vertical sensitivity at the track).  ``theta`` is a further variance
component, estimated by the moment equation of the same residuals and
redundancies (``E[e_i^2] = r_i (s_i^2 + theta u_i)``), weighted by ``u_i``:

.. math::

    \hat\theta = \frac{\sum_i u_i (e_i^2 - r_i s_i^2)}{\sum_i u_i^2 r_i}

set to 0 unless it exceeds three of its standard errors (Gaussian
residuals, each receiver's effective count ``tau``), so a flight that holds
its altitude gets no vertical part; the receivers' noise components are
then ``s_g^2 = sum_g (e_i^2 - r_i theta u_i) / sum_g r_i``.  It is estimated
with the noise (phase A), from :data:`MIN_DOF` degrees of freedom on.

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
    #: The vertical velocity's standard deviation used, m/s (None: the problem's own).
    vertical_speed_std_mps: float | None = None
    estimated_vertical: bool = False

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
                "converged": self.converged,
                **({} if self.vertical_speed_std_mps is None else
                   {"vertical_speed_std_mps": float(self.vertical_speed_std_mps),
                    "estimated_vertical": self.estimated_vertical})}


def apply(problem: Problem, calibration: Calibration) -> Problem:
    """``problem`` with the calibration's factor sigmas (its noise, and its vertical
    motion on the problem's vertical sensitivities) and motion intensity."""
    vertical = problem.vertical
    if vertical is not None and calibration.vertical_speed_std_mps is not None:
        vertical = replace(vertical, sigma_mps=float(calibration.vertical_speed_std_mps))
    return replace(problem.with_noise(calibration.sigma_hz(problem.receiver_index), vertical),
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
    A, b, _ = problem.linearize_blocks(x, priors)
    chol = problem.information(A).cholesky(overwrite=True)
    lev = chol.leverages(A)
    freed = chol.cb.nbytes + A.nbytes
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
              start: Calibration | None = None, estimate_vertical: bool = True
              ) -> tuple[Problem, np.ndarray, Calibration]:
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
    estimate_vertical : bool
        Estimate the vertical velocity's standard deviation (module doc; 2-D
        problems with a vertical motion only).  Its sensitivities are made
        anew at each round's track either way.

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
            s_g[g] = float(np.median(problem.noise_sigma[ri == g]))
        tau_fixed = np.ones(nr)
        if noise_model == "overlap":
            # the fixed overlap model: N stays, the noise under it is estimated
            tau_fixed[:] = overlap_factor(problem.config.window_s, problem.grid.step_s)
            s_g = s_g / np.sqrt(tau_fixed)
        q = float(problem.motion.accel_psd_m2ps3)
    tau = tau_fixed.copy()
    dof = np.zeros(nr)
    motion_dof = 0.0
    vertical = problem.vertical if problem.dim == 2 else None
    estimate_vertical = bool(estimate_vertical and vertical is not None)
    sv = None if vertical is None else float(vertical.sigma_mps if start is None or
                                             start.vertical_speed_std_mps is None else start.vertical_speed_std_mps)

    def calibration(rounds=0, converged=True, window_count=1.0):
        return Calibration(ids, s_g, tau, q, dof, motion_dof, estimate_noise, estimate_motion, rounds, converged,
                           window_count, sv, estimate_vertical)

    calib = calibration()
    if not (estimate_noise or estimate_motion or estimate_vertical):
        return apply(problem, calib), x, calib
    x = np.array(x, dtype=float)
    converged = False
    measure_tau = estimate_noise and noise_model == "estimated"
    # Two phases.  A: q held at its starting value while the noise and its
    # correlation are estimated.  B: q estimated too.  A free q can follow
    # slow noise of some receivers (two Dopplers fit any planar velocity),
    # leaving white, small residuals: slow noise would be read as motion and
    # the noise as small; the pooled floor below guards against that too.
    phases = [p for p, on in (("A", estimate_noise or estimate_vertical), ("B", estimate_motion)) if on]
    s_start = s_g.copy()
    rounds = 0
    for phase in phases:
        for _ in range(MAX_ROUNDS):
            rounds += 1
            # the vertical sensitivities at this round's starting track
            pr = apply(problem.with_vertical(x), calibration())
            x = levenberg_marquardt(pr, x, max_iterations=max_iterations).x
            try:
                lev, b = row_leverages(pr, x)
            except np.linalg.LinAlgError:
                break  # the data do not determine the track: keep the last values
            err = pr.doppler_residuals(x)[0]  # (not its Jacobian terms: 64 bytes a Doppler)
            red = np.clip(1.0 - lev, 0.0, 1.0)
            new_s, new_tau, new_q, new_sv = s_g.copy(), tau.copy(), q, sv
            # raw vertical variance per unit theta = sigma_vz^2 (zeros without one)
            unit = (pr.vertical_variance_hz2(vertical=replace(vertical, sigma_mps=1.0))
                    if vertical is not None else np.zeros(m))
            ss, rs = np.zeros(nr), np.zeros(nr)
            inl = np.zeros(m, dtype=bool)
            for g in np.flatnonzero(present):
                sel = ri == g
                e, r = err[sel], red[:m][sel]
                inlier = _inliers(e, r, reject_sigma)
                inl[sel] = inlier
                rsum = float(r[inlier].sum())
                if measure_tau:
                    new_tau[g] = effective_count(problem.t_s[sel], np.where(inlier, e, np.nan))
                dof[g] = rsum / new_tau[g]
                ss[g], rs[g] = float(np.sum(e[inlier] ** 2)), rsum
            theta = 0.0 if sv is None else sv * sv
            if estimate_vertical and phase == "A":
                theta = _vertical_component(err[inl] ** 2, red[:m][inl], unit[inl], ri[inl], s_g ** 2, new_tau,
                                            estimate_noise, theta)
                new_sv = float(np.sqrt(theta))
            for g in np.flatnonzero(present):
                # the vertical motion's part of the residuals is not the noise's
                sel = ri == g
                part = theta * float(np.sum((red[:m] * unit)[sel & inl]))
                ss[g] = max(ss[g] - part, 1e-12 * ss[g])
                rsum = rs[g]
                # the variance needs enough degrees of freedom; a measured
                # correlation only ever inflates the sigma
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
                         abs(new_q / q - 1.0),
                         0.0 if sv is None or max(sv, new_sv) == 0 else abs(new_sv - sv) / max(sv, new_sv))
            s_g, tau, q, sv = new_s, new_tau, new_q, new_sv
            # this round's per-row arrays (a few MB each on a long flight) are not
            # kept through the next round's re-solve
            del lev, b, err, red, unit, bm, rm, inl
            converged = bool(change < TOLERANCE)
            if converged:
                break
    calib = calibration(rounds, converged, overlap_factor(problem.config.window_s, problem.grid.step_s))
    pr = apply(problem.with_vertical(x), calib)
    x = levenberg_marquardt(pr, x, max_iterations=max_iterations).x
    return pr, x, calib


def startup_vertical(problem: Problem, x, noise_model: str, reject_sigma: float = 4.0,
                     max_iterations: int = 50) -> Problem:
    """An online start-up's problem with its vertical motion estimated from its own
    Dopplers at the track ``x`` (noise and q as they are; module doc), or as it is
    without a vertical motion."""
    if not problem.has_vertical:
        return problem
    pr, _, _ = calibrate(problem, x, estimate_noise=False, estimate_motion=False, noise_model=noise_model,
                         reject_sigma=reject_sigma, max_iterations=max_iterations, estimate_vertical=True)
    return pr


def _vertical_component(e2, redundancy, unit, group, noise_var, tau, estimate_noise: bool, start: float) -> float:
    """``theta = sigma_vz^2`` (module doc) from the inliers' squared residuals ``e2``
    (Hz^2), redundancies, vertical variances per unit ``theta`` and receivers
    (``group``); ``noise_var`` and ``tau`` per receiver.  With ``estimate_noise``
    the receivers' noise variances are unknowns of the same moment equations
    (``sum_g e^2 = s_g^2 sum_g r + theta sum_g r u`` per receiver and the
    ``u``-weighted one), solved together; otherwise they are ``noise_var``.
    0 unless ``theta`` exceeds three of its standard errors; ``start`` when the
    data are too few."""
    r = np.asarray(redundancy, dtype=float)
    if r.sum() < MIN_DOF or not np.any(unit > 0):
        return start
    groups = np.unique(group) if estimate_noise else np.zeros(0, dtype=int)
    # moments m_k = sum_i w_ki e_i^2, their model M theta, the unknowns' last one theta
    w = np.vstack([(group == g).astype(float) for g in groups] + [unit])
    v = np.vstack([(group == g).astype(float) for g in groups] + [unit])
    known = np.zeros(len(e2)) if estimate_noise else noise_var[group] * r
    M = (w * r) @ v.T
    mom = w @ (e2 - known)
    try:
        sol = np.linalg.solve(M, mom)
    except np.linalg.LinAlgError:
        return 0.0
    theta = float(sol[-1])
    var_noise = (sol[:-1] @ v[:-1]) if estimate_noise else noise_var[group]
    rho = np.maximum(var_noise, 0.0) + max(theta, 0.0) * unit
    C = (w * (2.0 * (r * rho) ** 2 * tau[group])) @ w.T   # Gaussian e^2, each counted tau times
    Minv = np.linalg.inv(M)
    se = float(np.sqrt(max((Minv @ C @ Minv.T)[-1, -1], 0.0)))
    return theta if theta > 3.0 * se else 0.0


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
