r"""Receiver clock offsets: estimated with the track, or reported as unobservable.

Where it sits: after the tracker has a track on the stamps as they are
(:func:`dtrack.backend.tracker.run_batch`, and the final smoothing of online
mode), :func:`estimate_clock_offsets` makes each receiver's clock offset a
variable and solves it jointly with the track; the outlier rejection and
the covariances then run with the offsets free.

Model (:mod:`factors.bistatic_doppler`, :class:`dtrack.backend.graph.Problem`):
receiver ``r``'s clock runs ahead of the track's by ``d_r``, so its Doppler
stamped ``t`` is the window ``(t - d_r) -+ T/2`` of the true flight.  The
first receiver in site.json is the reference (``d_0 = 0``, the track's
clock, contract 1.1); every other receiver with Dopplers has ``d_r`` with a
weak zero-mean prior of std ``clock_prior_std_s`` (1 s: the contract's "up
to about 1 s").

1. Coarse scan (``clock_search_s`` > 0).  The joint solve is local: an
   offset of a few tenths of a second is several Doppler periods of a turn
   away and LM does not cross them.  Per receiver, the cost of its Dopplers
   against the current track is evaluated on offsets ``-S..S`` every
   ``clock_search_step_s`` (only Dopplers whose shifted windows stay inside
   the track for every candidate count, so each candidate is scored on the
   same rows; each squared residual clipped at ``score_clip``); the best
   offset of each receiver is applied, the track re-solved on the grid of the
   corrected instants, and the scan repeated (up to six rounds: a receiver
   far off bends the track towards itself, so each round recovers only part
   of its offset) until no
   offset moves by more than a scan step.
2. The joint minimum of the track and the offsets
   (:func:`dtrack.backend.batch.levenberg_marquardt`: Newton steps on the
   offsets' profile cost, the track re-solved at each).
3. Calibration with the offsets on (:func:`calibrate_with_clocks`): the
   noise per receiver, its correlation, ``q`` and the vertical motion
   (:func:`dtrack.backend.calibration.calibrate`) with the offsets held at
   their estimates (their windows interpolated as in the joint solve), then
   the joint solve again with the calibrated weights, until the offsets
   settle.  Holding them costs the variance components ``n_clock`` of
   thousands of degrees of freedom, and keeps the leverages banded.
4. Recheck (:func:`recheck_offsets`): the scan of step 1 reads each offset
   against a track that its own receiver bent, and beyond about 0.5 s it
   often started the joint solve in a wrong basin.  With the calibrated
   track, each receiver is scanned again against the track of the other
   receivers alone (its own Dopplers left out, offsets held); where that
   scan's minimum lies more than :data:`RECHECK_STEPS` scan steps from the
   estimate, the joint solve starts again from it, and the result is kept
   when its cost (with the offsets' prior) is lower; then step 3 again.
   A minimum at the scan's edge is none (a flat profile: at 1 Hz on three
   receivers such starts were kept and ended 1.3 s off), and no start puts
   an offset beyond the scanned range.
   The reference is scanned too: all the others off by one shift together
   (each alone then scans right) is its offset, tried as the others shifted
   back by it on a track relabelled as much later.
5. Observability: the offsets' covariance is the inverse of their profile
   information (:func:`dtrack.backend.batch.profile_information`: the exact
   Hessian of the cost with the track re-solved, by differences; the
   Gauss-Newton Schur complement was up to sevenfold overconfident), so it
   holds what the track does not pin down.  An offset whose sigma
   exceeds ``clock_max_sigma_s`` (a straight flight whose Dopplers barely
   change, too short a flight, too few receivers) is reported as
   unobservable, with why, and not as a value; the track's covariance holds
   its uncertainty either way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from dtrack.backend.batch import (BatchResult, Solution, levenberg_marquardt, marginal_covariances,
                                  profile_information)
from dtrack.backend.bound import true_states
from dtrack.backend.calibration import apply as apply_calibration
from dtrack.backend.graph import Problem, build_problem
from dtrack.backend.models import StateGrid, layout_windows, predict_doppler
from dtrack.io.site import Site
from dtrack.types import DopplerMeasurements, Truth

#: Rounds of scan and re-solve at most (each round usually settles one receiver).
SCAN_ROUNDS = 6
#: Rounds of calibration (offsets held) and joint re-solve (offsets free) at most.
CALIBRATION_ROUNDS = 3
#: A recheck scan whose minimum is further than this many scan steps from an
#: offset's estimate starts a joint solve from it (:func:`recheck_offsets`).
RECHECK_STEPS = 3


@dataclass
class ClockEstimate:
    """What was estimated of the receivers' clocks (summary.json's ``clock_offsets_s``).

    Attributes
    ----------
    reference : str
        The receiver whose clock is the track's (offset 0).
    offsets_s : dict of str to float
        Observable offsets: how far each receiver's clock runs ahead of the
        reference's, s (the reference: 0).
    sigmas_s : dict of str to float
        Their standard deviations, s (every estimated receiver, observable or not).
    unobservable : dict of str to str
        Receivers whose offset the data do not determine, with why.
    scan_s : dict of str to float
        The coarse scan's offset of each receiver, s.
    """

    reference: str
    offsets_s: dict = field(default_factory=dict)
    sigmas_s: dict = field(default_factory=dict)
    unobservable: dict = field(default_factory=dict)
    scan_s: dict = field(default_factory=dict)
    estimates_s: dict = field(default_factory=dict)
    #: Recheck scans that started a joint solve elsewhere: receiver id to
    #: (estimate before, start, whether the solve from it was kept), s.
    rechecks: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """The summary.json entries (contract 1.1: ``clock_offsets_s``)."""
        out = {"clock_offsets_s": dict(self.offsets_s), "clock_offset_sigmas_s": dict(self.sigmas_s),
               "clock_reference": self.reference}
        if self.unobservable:
            out["clock_offsets_unobservable"] = dict(self.unobservable)
        return out


def resample_states(x, grid: StateGrid, new_grid: StateGrid, dim: int) -> np.ndarray:
    """States ``x`` on ``grid`` carried onto ``new_grid``: linear between
    states, constant velocity past the ends."""
    t_old, t_new = grid.t_s, new_grid.t_s
    out = np.empty((new_grid.n, x.shape[1]))
    for j in range(x.shape[1]):
        out[:, j] = np.interp(t_new, t_old, x[:, j])
    before, after = t_new < t_old[0], t_new > t_old[-1]
    out[before, :dim] = x[0, :dim] + (t_new[before] - t_old[0])[:, None] * x[0, dim:]
    out[after, :dim] = x[-1, :dim] + (t_new[after] - t_old[-1])[:, None] * x[-1, dim:]
    return out


def scan_offset(problem: Problem, x, receiver: int, search_s: float, step_s: float):
    """Cost of one receiver's Dopplers against the track ``x`` over candidate offsets.

    Parameters
    ----------
    problem : Problem
        Its grid and ``x`` (n, 2 d) give the track; its other receivers'
        offsets do not matter here.
    receiver : int
        Site index.
    search_s, step_s : float
        Candidates ``-search_s .. search_s`` every ``step_s``, s.

    Returns
    -------
    offsets_s : ndarray, shape (c,)
    cost : ndarray, shape (c,)
        Sum of clipped squared whitened residuals (``config.score_clip``),
        the same Dopplers for every candidate; NaN when none qualifies.
    """
    offsets = np.arange(-search_s, search_s + 0.5 * step_s, step_s)
    mine = np.flatnonzero(problem.receiver_index == receiver)
    half = problem.layout.window_s / 2
    t = problem.t_s[mine]
    t_lo, t_hi = problem.grid.t0_s, problem.grid.t0_s + (problem.grid.n - 1) * problem.grid.step_s
    inside = (t - search_s - half >= t_lo) & (t + search_s + half <= t_hi)
    mine, t = mine[inside], t[inside]
    if len(mine) == 0:
        return offsets, np.full(len(offsets), np.nan)
    tt = (t[None, :] - offsets[:, None]).ravel()
    lay = layout_windows(problem.grid, tt, problem.layout.window_s)
    d = problem.dim
    lift, lift_v = problem._lift, problem._lift_v
    a, b = lay.start_index, lay.end_index
    rep = np.tile(mine, len(offsets))
    h, _ = predict_doppler(lift(x[a, :d]), lift_v(x[a, d:]), lift(x[b, :d]), lift_v(x[b, d:]),
                           lay.start_offset_s, lay.end_offset_s, problem.illuminator_m[rep],
                           problem.receiver_m[rep], problem.wavelength_m[rep], lay.window_s)
    r2 = ((h - problem.doppler_hz[rep]) / problem.sigma_hz[rep]) ** 2
    cost = np.minimum(r2, problem.config.score_clip).reshape(len(offsets), -1).sum(1)
    return offsets, cost


def estimate_clock_offsets(site: Site, measurements: DopplerMeasurements, problem: Problem, x):
    """Coarse scan, then the joint solve of the track and the offsets (module doc).

    Parameters
    ----------
    site : Site
    measurements : DopplerMeasurements
        The Dopplers of ``problem`` (stamps as received).
    problem : Problem
        Laid out with every offset at 0 (or at a previous estimate).
    x : ndarray, shape (n, 2 d)
        The track solved on ``problem``.

    Returns
    -------
    problem : Problem
        On the grid of the corrected instants, with the offsets free and laid
        out at their estimates.
    x : ndarray
        The joint solution's states on that grid.
    estimate : ClockEstimate
        Without sigmas yet (:func:`clock_report` adds them from the final covariance).
    """
    cfg = problem.config
    ids = site.receiver_ids
    n_rx = len(ids)
    have = np.bincount(problem.receiver_index, minlength=n_rx) > 0
    # the reference: the first receiver in site.json (contract); without Dopplers of its
    # own, the first that has some holds the track's clock and every offset is relative
    ref = 0 if have[0] else int(np.argmax(have))
    free = have.copy()
    free[ref] = False
    est = ClockEstimate(ids[0])
    if not have[0]:
        for r in np.flatnonzero(have):
            est.unobservable[ids[r]] = (f"the reference receiver {ids[0]} has no Dopplers: offsets are "
                                        f"relative to {ids[ref]}'s clock")
    if cfg.window_s == 0:
        for r in np.flatnonzero(free):
            est.unobservable[ids[r]] = "instantaneous Dopplers (window_s = 0): the model has no clock"
        return problem, x, est
    clock = problem.clocks.copy()
    if cfg.clock_search_s > 0:
        for _ in range(SCAN_ROUNDS):
            moved = 0.0
            for r in np.flatnonzero(free):
                # absolute offsets: the scan reads the stamps, not the layout
                offsets, cost = scan_offset(problem, x, int(r), cfg.clock_search_s, cfg.clock_search_step_s)
                if np.all(np.isnan(cost)):
                    continue
                best = float(offsets[int(np.nanargmin(cost))])
                moved = max(moved, abs(best - clock[r]))
                clock[r] = best
                est.scan_s[ids[r]] = best
            if moved <= cfg.clock_search_step_s + 1e-12:
                break
            problem, x = _relaid(site, measurements, problem, x, clock, None)
            x = levenberg_marquardt(problem, x, max_iterations=cfg.max_iterations).x
    problem, x = _relaid(site, measurements, problem, x, clock, free)
    problem, x = joint_solve(problem, x)
    for r in np.flatnonzero(free):
        est.estimates_s[ids[r]] = float(problem.clocks[r])
    return problem, x, est


def recheck_offsets(site: Site, problem: Problem, x, estimate: ClockEstimate, calibration=None):
    """Each free offset scanned against the track of the other receivers (module doc, 4).

    Parameters
    ----------
    site : Site
    problem : Problem
        With free offsets, at the joint solution ``x`` (calibrated).
    x : ndarray, shape (n, 2 d)
    estimate : ClockEstimate
        Its ``rechecks`` record each solve started elsewhere.
    calibration : Calibration, optional
        ``problem``'s (:func:`calibrate_with_clocks`): a solve started elsewhere
        is on the grid of its own corrected instants, with these weights.

    Returns
    -------
    problem, x
        The lowest-cost joint solution found (``problem`` laid out at its offsets).
    moved : bool
        Whether it is another than the one given.
    """
    cfg = problem.config
    if cfg.clock_search_s <= 0:
        return problem, x, False
    ids = problem.site.receiver_ids
    free = problem.clock_free
    cost = problem.cost(x)
    moved = False
    have = np.bincount(problem.receiver_index, minlength=len(ids)) > 0
    # the reference too: its offset is 0 by definition, but the others can all be off by
    # one shift together (each alone then scans right), which is the reference's
    refs = [int(g) for g in np.flatnonzero(have & ~free)][:1]
    for r in [*problem.free_receivers, *refs]:
        # offsets held (on the grid of the last solution kept)
        held = replace(problem, clock_free=None, clock_interp=free)
        others = held.select(problem.receiver_index != r)
        if others.n_measurements == 0:
            continue
        x_r = levenberg_marquardt(others, x, max_iterations=cfg.max_iterations).x
        offsets, scan = scan_offset(problem, x_r, int(r), cfg.clock_search_s, cfg.clock_search_step_s)
        if np.all(np.isnan(scan)):
            continue
        start = float(offsets[int(np.nanargmin(scan))])
        now = float(problem.clocks[r])
        if (abs(start - now) <= RECHECK_STEPS * cfg.clock_search_step_s
                or abs(start) > cfg.clock_search_s - 0.5 * cfg.clock_search_step_s):
            # near the estimate, or at the scan's edge: no minimum there (a flat profile)
            continue
        clock = problem.clocks.copy()
        shifted = problem
        if free[r]:
            clock[r] = start
        else:
            # the reference at ``start`` is the others at ``d - start`` on a track
            # ``start`` later: the track's instants relabelled, no state moved
            clock[free] -= start
            g = problem.grid
            shifted = replace(problem, grid=StateGrid(g.t0_s + start, g.step_s, g.n))
        if np.any(np.abs(clock[free]) > _bound_s(cfg)):
            continue
        trial, x0 = _relaid(site, _measurements(problem), shifted, x, clock, free)
        if calibration is not None:
            trial = apply_calibration(trial.with_vertical(x0), calibration)
        trial, x_t = joint_solve(trial, x0)
        c_t = trial.cost(x_t)
        kept = bool(c_t < cost)
        estimate.rechecks[ids[r]] = (now, start, kept)
        if kept:
            problem, x, cost, moved = trial, x_t, c_t, True
    return problem, x, moved


def calibrate_with_clocks(problem: Problem, x, calibrate_fn, start=None):
    """Noise, motion and vertical motion from the data with the offsets on (module doc, 3).

    Parameters
    ----------
    problem : Problem
        With free offsets, at the joint solution ``x``.
    x : ndarray, shape (n, 2 d)
    calibrate_fn : callable
        ``calibrate_fn(problem, x, start) -> (problem, x, calibration)`` on a
        problem without free offsets (:func:`dtrack.backend.tracker.calibration_step`);
        ``start`` is the previous round's calibration or None.
    start : Calibration, optional
        The first round's starting values.

    Returns
    -------
    problem : Problem
        With the calibrated sigmas and ``q``, the offsets free and laid out at
        their estimates.
    x : ndarray
        The joint solution with them.
    calibration : Calibration
        The last round's.
    """
    free = problem.clock_free
    tolerance = problem.config.clock_search_step_s / 10
    calib = start
    for _ in range(CALIBRATION_ROUNDS):
        # offsets held, windows interpolated as when they are free (one model)
        held = replace(problem, clock_free=None, clock_interp=free)
        pr, x, calib = calibrate_fn(held, x, calib)
        before = problem.clocks[free]
        problem = replace(pr, clock_free=free, clock_interp=None)
        problem, x = joint_solve(problem, x)
        if np.max(np.abs(problem.clocks[free] - before), initial=0.0) < tolerance:
            break
    return problem, x, calib


def joint_solve(problem: Problem, x):
    """The joint minimum of the track and the free offsets from ``x``
    (:func:`dtrack.backend.batch.levenberg_marquardt`), kept only while every
    offset stays within the scanned ``-+clock_search_s`` (and a scan step):
    where the profile is flat (1 Hz, three receivers) the steps walked the
    offsets out to 6 s, where their windows leave the track and its
    information turns singular.  Otherwise the offsets stay where they were
    and the track is solved for them; their sigma then says that the data do
    not fix them.

    Returns
    -------
    problem : Problem
        Laid out at the offsets kept (still free).
    x : ndarray
    """
    cfg = problem.config
    sol = levenberg_marquardt(problem, x, max_iterations=cfg.max_iterations)
    out = sol.problem_of(problem)
    if np.all(np.abs(out.clocks[problem.free_receivers]) <= _bound_s(cfg)):
        return out, sol.x
    held = replace(problem, clock_free=None, clock_interp=problem.clock_free)
    return problem, levenberg_marquardt(held, x, max_iterations=cfg.max_iterations).x


def solve_batch_bounded(problem: Problem, x) -> BatchResult:
    """:func:`dtrack.backend.batch.solve_batch` with free offsets, the solve being
    :func:`joint_solve` (offsets kept within the scanned range): the final solve
    and covariances of :func:`dtrack.backend.tracker.reject_outliers`.

    The offsets' information is the profile's curvature
    (:func:`dtrack.backend.batch.profile_information`), checked against the
    profile itself a few sigmas out (:func:`checked_profile_information`).
    """
    cfg = problem.config
    t0 = time.perf_counter()
    pr, xs = joint_solve(problem, x)
    sol = Solution(xs, pr.cost(xs), problem.cost(x), 0, True, pr.clocks.copy())
    t1 = time.perf_counter()
    info = profile_information(pr, xs, max_iterations=cfg.max_iterations)
    info = checked_profile_information(pr, xs, info)
    cov, clock_cov = marginal_covariances(pr, xs, with_clock=True, clock_information=info)
    return BatchResult(sol, cov, t1 - t0, time.perf_counter() - t1, clock_cov)


#: Multiples of each offset's sigma at which :func:`checked_profile_information`
#: reads the profile.
PROFILE_CHECK_SIGMAS = (1.5, 3.0)
#: The rise of the profile (cost units) below which a checked point counts as
#: level with the minimum (:func:`profile_check_scale`): a point ``k`` sigmas
#: out that rises less than this widens the sigma to ``k / sqrt(2 * this)`` sigmas.
PROFILE_CHECK_FLOOR = 0.125


def profile_check_scale(rise, k_sigmas) -> float:
    r"""How much wider an offset's sigma must be for its profile's rise.

    With the quadratic model of the profile (information ``J``, covariance
    ``J^{-1}``), the profile at ``k`` sigmas along an offset's covariance
    column rises by ``k^2 / 2``.  Where it rises by ``ΔP < k^2 / 2`` the
    curvature at the minimum overstates what the data say out there; the
    sigma whose quadratic rises by ``ΔP`` at the same distance (the secant) is

    .. math::

        s = \max\left(1, rac{k}{\sqrt{2 \max(ΔP, ΔP_0)}}
ight)

    times the curvature's, with ``ΔP_0`` = :data:`PROFILE_CHECK_FLOOR` (a
    level or lower point).  Never below 1: a profile that rises faster than
    its curvature says keeps the curvature's sigma.

    Parameters
    ----------
    rise : array_like
        ``ΔP`` at each checked point, cost units (GTSAM's ``error``:
        half the whitened squares).
    k_sigmas : array_like
        The points' distances, sigmas (same shape).

    Returns
    -------
    float
    """
    rise = np.asarray(rise, dtype=float)
    k = np.asarray(k_sigmas, dtype=float)
    if rise.size == 0:
        return 1.0
    return float(max(1.0, np.max(k / np.sqrt(2.0 * np.maximum(rise, PROFILE_CHECK_FLOOR)))))


def check_profile(information, profile, k_sigmas=PROFILE_CHECK_SIGMAS, limits_s=None):
    r"""The offsets' information widened where the profile rises less than it says.

    For each offset ``j``, the profile is read at ``±k`` sigmas along the
    covariance column ``u_j = Σ e_j / σ_j`` (offset ``j`` moves ``k σ_j``, the
    others by their regression on it, so the quadratic model rises by exactly
    ``k^2 / 2``); the scale ``s_j`` of :func:`profile_check_scale` widens that
    offset:

    .. math::

        J' = D J D, \qquad D = \mathrm{diag}(1 / s_j),

    so ``Σ' = diag(s) Σ diag(s)`` (correlations kept, each sigma times
    ``s_j``; positive definite with ``J``).  The states' covariance grows
    with it (:func:`dtrack.backend.batch.marginal_covariances`): a track whose
    offsets could lie in another basin says so.

    Parameters
    ----------
    information : ndarray, shape (c, c)
        The profile's information at its minimum (the offsets' free ones).
    profile : callable
        ``profile(delta) -> (rise, state)``: the profile's rise with the
        offsets moved by ``delta`` (shape (c,), s) from the minimum, and
        whatever the caller wants back of that point (its track).
    k_sigmas : sequence of float
    limits_s : tuple of ndarray, optional
        ``(lo, hi)``, shape (c,) each: points with a move outside
        ``lo <= delta <= hi`` are not read, s.

    Returns
    -------
    information : ndarray, shape (c, c)
        ``J'`` (``information`` itself when it is not positive definite:
        its sigmas are infinite already).
    lowest : tuple or None
        ``(delta, state)`` of the lowest point read when it lies more than
        :data:`PROFILE_CHECK_FLOOR` below the minimum (a lower basin), else None.
    scales : ndarray, shape (c,)
    """
    J = np.asarray(information, dtype=float)
    c = J.shape[0]
    scales = np.ones(c)
    evals = np.linalg.eigvalsh(0.5 * (J + J.T)) if c else np.zeros(0)
    if c == 0 or not np.all(evals > 0):
        return J, None, scales
    cov = np.linalg.inv(J)
    lowest, lowest_rise = None, -PROFILE_CHECK_FLOOR
    for j in range(c):
        u = cov[:, j] / np.sqrt(cov[j, j])
        rises, ks = [], []
        for k in k_sigmas:
            for sign in (1.0, -1.0):
                delta = sign * k * u
                if limits_s is not None and (np.any(delta < limits_s[0]) or np.any(delta > limits_s[1])):
                    continue
                rise, state = profile(delta)
                rises.append(rise)
                ks.append(k)
                if rise < lowest_rise:
                    lowest, lowest_rise = (delta, state), rise
        scales[j] = profile_check_scale(rises, ks)
    D = 1.0 / scales
    return J * np.outer(D, D), lowest, scales


def checked_profile_information(problem: Problem, x, information):
    """:func:`check_profile` on the joint solution ``x`` of ``problem``: at each
    point the track is re-solved with the offsets held there (the profile).

    The profile is read on the Dopplers whose windows stay inside the track
    for every point (as the coarse scan does): a window moved past the grid's
    end is extrapolated by its Hermite cubic, whose cost means nothing (a
    first version, reading every Doppler, found "lower" points 170 ms out that
    were such extrapolations).  A lower point found is not followed: it only
    widens the sigma (to :data:`PROFILE_CHECK_FLOOR`); the track stays the
    joint solve's.

    Returns
    -------
    ndarray, shape (n_clock, n_clock)
        The checked information.
    """
    cfg = problem.config
    free = problem.free_receivers
    J = np.asarray(information, dtype=float)
    if len(free) == 0 or not np.all(np.linalg.eigvalsh(0.5 * (J + J.T)) > 0):
        return J
    # the farthest any point moves each offset: k sigma along a covariance column
    margin = np.zeros(len(clock := problem.clocks))
    margin[free] = max(PROFILE_CHECK_SIGMAS) * np.sqrt(np.diag(np.linalg.inv(J)))
    half = problem.layout.window_s / 2
    t = problem.true_t_s
    m = margin[problem.receiver_index]
    t_lo, t_hi = problem.grid.t0_s, problem.grid.t0_s + (problem.grid.n - 1) * problem.grid.step_s
    keep = (t - m - half >= t_lo) & (t + m + half <= t_hi)
    sub = problem.select(keep)
    held = replace(sub, clock_free=None, clock_interp=problem.clock_free)
    x0 = levenberg_marquardt(held, x, max_iterations=cfg.max_iterations).x
    cost0 = sub.cost(x0)

    def profile(delta):
        c = clock.copy()
        c[free] += delta
        xs = levenberg_marquardt(held.with_clock(c).relaid(), x0, max_iterations=cfg.max_iterations).x
        return sub.with_clock(c).relaid().cost(xs) - cost0, None

    bound = _bound_s(cfg)
    info, _, _ = check_profile(J, profile, limits_s=(-bound - clock[free], bound - clock[free]))
    return info


def _bound_s(config) -> float:
    """The largest offset a solve may reach: the scanned range (or the prior's std) and a step, s."""
    return max(config.clock_search_s, config.clock_prior_std_s) + config.clock_search_step_s


def _measurements(problem: Problem) -> DopplerMeasurements:
    """The Dopplers of ``problem``, stamps as received."""
    return DopplerMeasurements(problem.t_s, np.asarray(problem.site.receiver_ids)[problem.receiver_index],
                               problem.doppler_hz)


def _relaid(site, measurements, problem, x, clock, free):
    """The problem rebuilt on the grid of the instants corrected by ``clock``, and ``x`` on it."""
    new = build_problem(site, measurements, problem.config, step_s=problem.grid.step_s, clock_s=clock,
                        clock_free=free)
    return new, resample_states(x, problem.grid, new.grid, problem.dim)


def clock_report(estimate: ClockEstimate, problem: Problem, clock_covariance) -> ClockEstimate:
    """Fill in sigmas and observability from the final covariance of the free offsets.

    Parameters
    ----------
    clock_covariance : ndarray, shape (n_clock, n_clock)
        Of ``problem.free_receivers``, s^2 (:func:`dtrack.backend.batch.marginal_covariances`).
    """
    cfg = problem.config
    ids = problem.site.receiver_ids
    est = estimate
    est.offsets_s = {est.reference: 0.0} if est.reference not in est.unobservable else {}
    span = float(problem.true_t_s.max() - problem.true_t_s.min()) if problem.n_measurements else 0.0
    for j, r in enumerate(problem.free_receivers):
        rid = ids[r]
        sigma = float(np.sqrt(max(clock_covariance[j, j], 0.0)))
        est.sigmas_s[rid] = sigma if np.isfinite(sigma) else None
        est.estimates_s[rid] = float(problem.clocks[r])
        if rid in est.unobservable:
            continue
        if not np.isfinite(sigma):
            est.unobservable[rid] = (f"the cost does not curve up around the offset on {span:.1f} s of data "
                                     "(a flat or bumpy profile): the data do not fix it")
        elif sigma > cfg.clock_max_sigma_s:
            est.unobservable[rid] = (f"sigma {1e3 * sigma:.1f} ms > clock_max_sigma_s = "
                                     f"{1e3 * cfg.clock_max_sigma_s:.1f} ms on {span:.1f} s of data: the "
                                     "Dopplers change too little (a straight or short flight, few receivers) "
                                     "to fix the offset")
        else:
            est.offsets_s[rid] = float(problem.clocks[r])
    for rid in ids:
        if rid not in est.sigmas_s and rid != est.reference and rid not in est.unobservable:
            est.unobservable[rid] = "no Dopplers tracked"
    return est


def offsets_bound(site: Site, measurements: DopplerMeasurements, truth: Truth, problem: Problem,
                  calibration=None):
    r"""What free clock offsets cost at best: the track's bound with the offsets known and free.

    The information of the tracker's own model (its grid, window layout,
    motion prior, noise and vertical motion: ``problem``'s, with
    ``calibration`` applied) at the true states, with the receivers' offsets
    known, and again with every receiver but the reference as a free offset
    (at its true value).  At the truth ``A^T A`` is the Fisher information
    (its expectation over the noise is itself: no residual term), so

    .. math::

        C_{known} = [J_{xx}^{-1}]_{kk}, \qquad
        C_{free} = C_{known} + Y_k S^{-1} Y_k^T, \quad S = J_{cc} - J_{xc}^T J_{xx}^{-1} J_{xc}

    (:func:`dtrack.backend.batch.marginal_covariances`, Gauss-Newton Schur
    complement ``S``) are the posterior Cramer-Rao bounds of the two cases
    on this model, and ``S^{-1}`` is the offsets' bound.  Their ratio is what
    any estimator pays for not knowing the clocks (independent of the noise
    draw).  With the offsets free, the track's time is the reference
    receiver's: a common error of every other offset is the reference's
    offset, and the track moves by its velocity times it.

    Parameters
    ----------
    site : Site
    measurements : DopplerMeasurements
        Stamped on the true clock (the offsets' true values are 0 here: the
        bound does not depend on where the stamps sit, only on the windows).
    truth : Truth
    problem : Problem
        The tracker's problem of the case (grid step, vertical motion).
    calibration : Calibration, optional
        The noise and motion intensity to bound with (the tracker's estimate).

    Returns
    -------
    known_m2, free_m2 : ndarray, shape (n, d, d)
        Position bounds per state, m^2.
    clock_m2 : ndarray, shape (n_clock, n_clock)
        The free offsets' bound, s^2.
    """
    cfg = problem.config
    n_rx = len(site.receivers)
    have = np.bincount(problem.receiver_index, minlength=n_rx) > 0
    free = have.copy()
    free[0 if have[0] else int(np.argmax(have))] = False
    out = []
    for clock_free in (None, free):
        pr = build_problem(site, measurements, cfg, step_s=problem.grid.step_s, clock_s=np.zeros(n_rx),
                           clock_free=clock_free)
        pos, vel = true_states(truth, pr.grid.t_s, site.target_altitude_m)
        d = pr.dim
        x = np.hstack([pos[:, :d], vel[:, :d]])
        pr = pr.with_vertical(x, problem.vertical)
        if calibration is not None:
            pr = apply_calibration(pr, calibration)
        if clock_free is None:
            out.append(marginal_covariances(pr, x)[:, :d, :d])
        else:
            cov, clock_cov = marginal_covariances(pr, x, with_clock=True)
            out += [cov[:, :d, :d], clock_cov]
    return out[0], out[1], out[2]
