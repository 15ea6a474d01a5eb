"""The tracker: Dopplers in, a smoothed track with its tests out.

Where it sits: :mod:`dtrack.pipeline` (folder in, files out) and the benches
call :func:`track_measurements` with a Doppler table
(:class:`~dtrack.types.DopplerMeasurements`) or any iterable of per-instant
:class:`~dtrack.types.MeasurementBatch` (a front end's stream), and get a
:class:`TrackerResult`.

- ``batch`` (:func:`run_batch`): the global initialiser, every distinct
  minimum of its horizon continued over the whole track and solved by
  Levenberg-Marquardt, the best one (:mod:`dtrack.backend.hypotheses`) kept;
- ``online`` (:func:`run_online`): the causal fixed-lag smoother
  (:mod:`dtrack.backend.online`), then Levenberg-Marquardt on the full graph
  from its estimates;

then, in both, each receiver's Doppler noise and the flight's motion
intensity are estimated from the residuals where the configuration leaves
them to the data (:func:`calibration_step`, :mod:`dtrack.backend.calibration`),
gross outliers are dropped and the track re-solved
(:func:`reject_outliers`), the covariances come from the linear-time
marginals of :func:`~dtrack.backend.batch.marginal_covariances`, and the
final cost is tested (:func:`~dtrack.backend.initialiser.chi_square_test`).

Before and around that (:func:`track_measurements`):

- receivers whose Dopplers cannot come from a target are left out with their
  reason (:mod:`dtrack.backend.screen`);
- the data are split into segments at gaps longer than ``max_gap_s``
  (:func:`~dtrack.backend.models.segment_index`; online: as the stream
  arrives), each tracked on its own grid, so the state grid never spans a gap
  and memory follows the data, not the stamps;
- a segment that cannot be tracked (too few instants or receivers, a
  numerical failure that the solvers could not recover from) is left out
  with its reason; when none can, its one-line error is raised;
- no result holds a non-finite number: the solvers catch non-finite
  states, costs and covariances where they arise (:mod:`dtrack.backend.batch`,
  :mod:`dtrack.backend.online`), and :func:`check_finite` is the last guard.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Iterable

import numpy as np
from scipy import stats

from dtrack.backend.banded import bound_heap, single_threaded_blas
from dtrack.backend.batch import BatchResult, Solution, levenberg_marquardt, solve_batch
from dtrack.backend.clock import (ClockEstimate, calibrate_with_clocks, clock_report, estimate_clock_offsets,
                                  recheck_offsets, solve_batch_bounded)
from dtrack.backend.calibration import MIN_DOF, MISFIT_OVERLAP_FACTOR, Calibration, calibrate
from dtrack.backend.calibration import apply as apply_calibration
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import Problem, build_problem, check_observable
from dtrack.backend.hypotheses import Hypothesis, best, distinct
from dtrack.backend.integrity import (causal_normalised_residuals, long_run_variance_factors,
                                      track_protection_levels, unresolved_alternatives, unresolved_margin,
                                      vertical_consider_covariance)
from dtrack.backend.initialiser import (ChiSquareTest, InitResult, altitude_search, altitude_separation_m,
                                       chi_square_test, extend_by_dead_reckoning, initialise)
from dtrack.backend.models import infer_step_s, segment_index
from dtrack.backend.noise import resolve_noise
from dtrack.backend.online import OnlineResult, OnlineTracker
from dtrack.backend.screen import Dropped, screen_receivers
from dtrack.errors import DtrackError, NumericalError
from dtrack.io.site import Site
from dtrack.types import DopplerMeasurements, MeasurementBatch, Track, batches_from_measurements


@dataclass
class TrackerResult:
    """What the tracker produced for one case.

    Attributes
    ----------
    problem : Problem
        The final problem (after outlier rejection).
    init : InitResult
        The initialiser's result (online: the start-up's).
    solution : Solution
        The final Levenberg-Marquardt solution on ``problem``.
    covariance : ndarray, shape (n, 2 d, 2 d)
        Joint covariance of ``[p_k, v_k]`` per state.
    test : ChiSquareTest
        Of the final cost.
    rejected : int
        Dopplers dropped as gross outliers.
    timings_s : dict of str to float
        Wall time of each stage, s.
    track : Track
        The smoothed track (positions, velocities, position covariances).
    online : OnlineResult or None
        The causal estimates (online mode).
    starts_tried_costs : list of dict
        Batch mode: cost and rank of each continued minimum.
    """

    problem: Problem
    init: InitResult
    solution: Solution
    covariance: np.ndarray
    test: ChiSquareTest
    rejected: int
    timings_s: dict
    track: Track
    online: OnlineResult | None = None
    starts_tried_costs: list = field(default_factory=list)
    #: Receivers and segments left out, with their reasons (:class:`~dtrack.backend.screen.Dropped`).
    dropped: list = field(default_factory=list)
    #: With several segments: each one's result (the fields above then
    #: describe them together: ``track`` concatenated, costs and tests summed,
    #: ``problem`` and ``init`` those of the longest and the first).
    segments: list = field(default_factory=list)
    #: The Dopplers tracked (after screening), or None when not recorded.
    measurements: DopplerMeasurements | None = None
    #: The receivers' clock offsets, when estimated (``estimate_clock_offsets``;
    #: with several segments, the longest one's).
    clock: ClockEstimate | None = None
    #: The noise and motion estimated from the data (:mod:`dtrack.backend.calibration`);
    #: with several segments, the longest one's (each segment has its own).
    calibration: Calibration | None = None
    #: The distinct hypotheses solved on all data at the end (batch: every
    #: continued minimum; online: those live at the last re-check), and the
    #: index of the one the track follows.
    hypotheses: list = field(default_factory=list)
    hypothesis_best: int = 0
    #: Whether ``hypotheses`` hold the minima of a global search of all the
    #: segment's data (:func:`final_hypotheses`: tracks shorter than
    #: ``ambiguity_search_span_s``).
    searched_whole_span: bool = False

    @property
    def n_states(self) -> int:
        return sum(r.problem.n_states for r in self.segments) if self.segments else self.problem.n_states

    @property
    def n_measurements(self) -> int:
        return (sum(r.problem.n_measurements for r in self.segments) if self.segments
                else self.problem.n_measurements)

    def trust(self, config: BackendConfig) -> tuple[bool, list[str]]:
        """``trustworthy`` and ``why`` of summary.json (contract 1.1): whether the
        tracker stands behind the track, and if not, the short reasons.

        Not trustworthy: the final cost fails its chi-square test (the errors do
        not fit the noise model); a segment fails its own; more than
        ``max_rejected_fraction`` of the Dopplers were rejected as outliers;
        another trajectory explains the data nearly as well (an unresolved
        mirror: :func:`~dtrack.backend.integrity.unresolved_alternatives`); the
        track leaves the initialiser's region by more than the region prior
        allows at the integrity risk (penalty above ``ln(1/risk)``); a segment
        shorter than ``ambiguity_search_span_s`` whose data could not be
        searched whole for other trajectories (too short a capture: 3-D, or
        free clock offsets; otherwise :func:`final_hypotheses` searched them
        and an alternative found is an unresolved ambiguity);
        an end of the track that rests on no redundant Doppler
        (:meth:`_unchecked_ends`);
        a receiver whose estimated noise the data cannot tell from a misfit
        (:meth:`_calibration_doubts`).
        """
        why = []
        t = self.test
        if not t.passed:
            why.append(f"final cost fails its chi-square test ({t.statistic:.0f} > {t.threshold:.0f} at "
                       f"{t.dof} degrees of freedom): the residuals do not fit the noise model")
        for i, seg in enumerate(self.segments):
            if not seg.test.passed:
                why.append(f"segment {i} ({seg.track.t_s[0]:.1f}-{seg.track.t_s[-1]:.1f} s) fails its "
                           "chi-square test")
        n = self.n_measurements + self.rejected
        if n and self.rejected / n > config.max_rejected_fraction:
            why.append(f"{self.rejected} of {n} Dopplers ({100 * self.rejected / n:.0f} %) rejected as outliers "
                       f"(more than {100 * config.max_rejected_fraction:.0f} %)")
        why.extend(self._calibration_doubts())
        for i, part in enumerate(self.segments or [self]):
            alts = unresolved_alternatives(part.hypotheses, part.hypothesis_best, part.problem.dim,
                                           config.minimum_separation_m)
            if alts:
                j, delta, sep = min(alts, key=lambda a: a[1])
                where = f"segment {i}: " if self.segments else ""
                many = len(alts) > 1
                kind = "a mirror track"
                if part.problem.dim == 3:
                    dz, dxy = altitude_separation_m(part.hypotheses[j].x, part.hypotheses[part.hypothesis_best].x)
                    if abs(dz) > dxy:
                        kind = (f"an altitude mirror: it flies {abs(dz):.0f} m {'higher' if dz > 0 else 'lower'}, "
                                "the height is not resolved")
                why.append(f"{where}unresolved ambiguity: {len(alts)} other trajector"
                           f"{'ies' if many else 'y'} (up to {max(a[2] for a in alts):.0f} m away) "
                           f"explain{'' if many else 's'} the data nearly as well (the closest in evidence by "
                           f"{delta:.1f}, "
                           f"within ln(1/risk) = {unresolved_margin():.1f}; {kind})")
            region = part.init.region
            outside = region.penalty(part.solution.x)
            if outside > unresolved_margin():
                # the tracker's own prior puts the target in the region the
                # receivers cover; a track far outside it is improbable a
                # priori by more than the integrity risk (a far-off minimum
                # that fits slow Dopplers, issue 9's bench)
                e = float(np.sqrt(2 * outside) * region.wall_m)
                where = f"segment {i}: " if self.segments else ""
                why.append(f"{where}the track leaves the region the receivers cover by up to {e:.0f} m "
                           "(its prior makes such a track improbable; a far-off minimum can fit slow Dopplers)")
        why.extend(self._unchecked_ends())
        for i, part in enumerate(self.segments or [self]):
            span = float(part.track.t_s[-1] - part.track.t_s[0]) if len(part.track.t_s) else 0.0
            if span < config.ambiguity_search_span_s and not part.searched_whole_span:
                where = f"segment {i}: " if self.segments else ""
                why.append(f"{where}too short a capture: {span:.1f} s of track, fewer than "
                           f"{config.ambiguity_search_span_s:g} s, and its data were not searched whole for "
                           "other trajectories (a mirror trajectory may explain the data as well)")
        return not why, why

    def _unchecked_ends(self) -> list[str]:
        """Stretches of a second or more at an end of a segment's track that rest
        on exactly as many receivers' Dopplers as a position needs (2-D: 2),
        none redundant: there the track fits them whatever its course, so the
        chi-square test and the calibration cannot see a wrong one, and a start
        taken there is carried over the whole track.  The multi-target verdict's
        rule (:func:`~dtrack.backend.multi.unchecked_spans`, its default
        ``end_occupancy``), on the Dopplers the track kept.  Issue 16, U seed 14
        (real dynamics, a car): rx3 silent for the first 3.5 s, the track
        started 35 m off on rx1 and rx2 alone and stayed 25 m off, trusted with
        sigmas of 1.7 m."""
        from dtrack.backend.multi import MultiConfig, unchecked_spans   # multi imports this module
        out = []
        parts = self.segments or [self]
        for i, part in enumerate(parts):
            pr, t = part.problem, part.track.t_s
            if not len(t):
                continue
            where = f"segment {i}: " if self.segments else ""
            for a, b, n in unchecked_spans(pr.t_s, pr.receiver_index, range(len(pr.site.receivers)),
                                           float(t[0]), float(t[-1]), pr.grid.step_s, pr.dim + 1,
                                           MultiConfig().end_occupancy, at_ends_s=1.0):
                out.append(f"{where}from {a:.1f} to {b:.1f} s, at an end of the track, it rests on {n} receivers' "
                           "Dopplers (none redundant: it fits them whatever its course, so no test checks it there)")
        return out

    def _calibration_doubts(self) -> list[str]:
        """Receivers whose noise the data could not tell from a misfit: their
        residuals are slower than the windows' overlap explains (an effective
        count above :data:`~dtrack.backend.calibration.MISFIT_OVERLAP_FACTOR`
        times it) and so slow that fewer than
        :data:`~dtrack.backend.calibration.MIN_DOF` independent pieces remain
        (a wrong minimum, a motion the model cannot follow); and a vertical
        motion the data show (2-D at the known altitude: its error is carried per
        Doppler, not its correlation).  A short capture
        whose residuals carry only the windows' correlation is not one: too
        short a capture has its own reason."""
        out = []
        for c in ([r.calibration for r in self.segments] if self.segments else [self.calibration]):
            if c is not None and c.estimated_vertical and (c.vertical_speed_std_mps or 0.0) > 0:
                # each Doppler carries the vertical motion's error, but not its
                # correlation (in time, and across the receivers of an instant):
                # the covariance does not cover the error it causes
                out.append(f"the target moves vertically ({c.vertical_speed_std_mps:.2f} m/s rms, estimated) and "
                           "the 2-D track at the known altitude does not model the correlation of the error "
                           "this causes")
            if c is None or not c.estimated_noise:
                continue
            for j, rid in enumerate(c.receiver_ids):
                if (np.isfinite(c.noise_hz[j]) and c.dof[j] < MIN_DOF
                        and c.effective_count[j] > MISFIT_OVERLAP_FACTOR * c.window_count):
                    out.append(f"receiver {rid}: its residuals are slow (effective count "
                               f"{c.effective_count[j]:.0f}, {c.dof[j]:.0f} independent pieces): the noise "
                               "cannot be told from a misfit of the track")
        return out

    @property
    def warnings(self) -> list[dict]:
        """What was left out and why (for summary.json)."""
        return [d.to_dict() for d in self.dropped]

    @property
    def causal_track(self) -> Track | None:
        """The online estimates as emitted (``latency_ms`` as an extra column), or None."""
        o = self.online
        if o is None:
            return None
        extra = {"latency_ms": o.latency_ms}
        if o.hpl_m is not None:
            extra["hpl_m"] = o.hpl_m
        return Track(o.t_s, o.position_m, o.velocity_mps, o.covariance_m2, extra)

    @property
    def hypotheses_table(self) -> dict | None:
        """The live hypotheses at each causal emission while there were
        several (hypotheses.csv; :attr:`OnlineResult.alternatives`), or None."""
        o = self.online
        return None if o is None or o.alternatives is None else o.alternatives


def track_from_states(problem: Problem, x, covariance, hypotheses=(), best_index: int = 0) -> Track:
    """The track of states ``x`` (n, 2 d) and joint covariances (n, 2 d, 2 d) on the problem's grid,
    with its protection level ``hpl_m`` (of the ``hypotheses`` alive at the end too,
    :func:`~dtrack.backend.integrity.track_protection_levels`).  In 2-D at the known
    altitude the position covariance also holds the error of the vertical motion
    (:func:`vertical_consider`)."""
    d = problem.dim
    cov = covariance[:, :d, :d] + vertical_consider(problem, x)[:, :d, :d]
    hpl = track_protection_levels(x[:, :d], cov, problem.grid.step_s, hypotheses, best_index)
    # a local misfit widens the protection level (the covariance stays the solver's)
    err = problem.doppler_residuals(x)[0]  # (not its Jacobian terms: 64 bytes a Doppler)
    f = long_run_variance_factors(problem.grid.t_s, problem.t_s, problem.receiver_index, err / problem.sigma_hz,
                                  problem.config.integrity_window_s, problem.config.integrity_block_s, centred=True)
    hpl = hpl * np.sqrt(f)
    return Track(problem.grid.t_s.copy(), x[:, :d].copy(), x[:, d:].copy(), cov, {"hpl_m": hpl})


def vertical_consider(problem: Problem, x) -> np.ndarray:
    """The covariance (n, 2 d, 2 d) that the vertical motion of a 2-D track at the known
    altitude adds (:func:`~dtrack.backend.integrity.vertical_consider_covariance`), with
    ``vertical_consider`` on; zeros in 3-D, with free clock offsets or with it off.

    Its standard deviation is ``vertical_speed_std_mps`` (the multirotor the tracker
    expects), or the calibration's estimate where that is larger: the estimate from the
    residuals is no bound, since the track takes up a slow vertical velocity's error
    and the residuals do not show it (docs/backend.md, *The vertical motion in the
    covariance*)."""
    c = problem.config
    zero = np.zeros((problem.n_states, problem.state_size, problem.state_size))
    if not c.vertical_consider or problem.dim != 2 or problem.n_clock:
        return zero
    sigma = max(float(c.vertical_speed_std_mps),
                float(problem.vertical.sigma_mps) if problem.vertical is not None else 0.0)
    if sigma <= 0:
        return zero
    return vertical_consider_covariance(problem, x, sigma, c.vertical_tau_s)


def inflate_by_misfit(online: OnlineResult, config: BackendConfig) -> OnlineResult:
    """The causal track with its covariance and protection level scaled by
    the long-run variance factor of the last ``integrity_window_s`` of Dopplers
    at the causal estimates, in blocks of ``integrity_block_s``
    (:func:`~dtrack.backend.integrity.long_run_variance_factors`)."""
    if not len(online.t_s):
        return online
    t, r, g = causal_normalised_residuals(online.problem, online.t_s, online.position_m, online.velocity_mps)
    f = long_run_variance_factors(online.t_s, t, g, r, config.integrity_window_s, config.integrity_block_s)
    return replace(online, covariance_m2=online.covariance_m2 * f[:, None, None],
                   hpl_m=None if online.hpl_m is None else online.hpl_m * np.sqrt(f))


def distinct_hypotheses(hypotheses, followed: int, config: BackendConfig) -> tuple[list, int]:
    """The distinct ones (the followed one first of its group) and the followed one's index among them."""
    order = sorted(range(len(hypotheses)), key=lambda i: (i != followed, hypotheses[i].rank))
    kept = distinct(hypotheses, hypotheses[followed].x.shape[1] // 2, config.minimum_separation_m, order)
    return [hypotheses[i] for i in kept], kept.index(followed)


def calibration_step(problem: Problem, x, config: BackendConfig, start: Calibration | None = None
                     ) -> tuple[Problem, np.ndarray, Calibration]:
    """Noise and motion from the data (:func:`dtrack.backend.calibration.calibrate`),
    for what ``config`` leaves to them (``estimate_noise``, ``estimate_motion``),
    from ``start`` (a previous calibration) when given.

    Returns the calibrated problem, the track re-solved on it and the
    calibration.
    """
    config = resolve_noise(config, capture=False)
    return calibrate(problem, x, estimate_noise=bool(config.estimate_noise),
                     estimate_motion=bool(config.estimate_motion), noise_model=config.noise_model,
                     reject_sigma=config.reject_sigma, max_iterations=config.max_iterations,
                     estimate_vertical=bool(config.estimate_vertical), start=start)


def vertical_start(problem: Problem, track, config: BackendConfig) -> Problem:
    """A segment's problem as its final solve starts: noise alone when the vertical
    motion is estimated (``estimate_vertical``: the calibration finds it in the
    residuals of that solve, so a level flight is solved as without the model),
    else the configured vertical motion's sigmas at ``track()`` (a state array)."""
    if problem.vertical is None:
        return problem
    if config.estimate_vertical:
        return replace(problem, vertical=replace(problem.vertical, sigma_mps=0.0), vertical_gain=None,
                       sigma_hz=problem.noise_sigma, noise_sigma_hz=None)
    return problem.with_vertical(track())


def reject_outliers(site: Site, measurements: DopplerMeasurements, problem: Problem, x,
                    config: BackendConfig, calibration: Calibration | None = None
                    ) -> tuple[Problem, BatchResult, int]:
    """Drop gross outliers after a robust solve and re-solve on the rest.

    A Doppler whose residual at ``x`` exceeds ``config.reject_sigma`` times
    its noise (the calibrated per-receiver noise when ``calibration`` is
    given, else ``config.noise_hz``) is dropped (a robust loss bounds an
    outlier's pull but still feels it); LM restarts from ``x`` on the
    inliers, with the same calibration.  (Here and in :func:`run_batch`,
    :func:`run_online`, a noise left to "auto" is that of a Doppler case:
    :func:`~dtrack.backend.noise.resolve_noise`.)  The two halves are
    :func:`inlier_problem` and :func:`solve_inliers`, so that a caller can
    drop its own references to ``problem`` between them (a long flight's
    re-solve needs the memory).

    With free clock offsets the inliers keep the problem's grid and the
    offsets stay free (the re-solve moves them with the track).

    Returns
    -------
    problem : Problem
        The inliers' problem (``problem`` itself when nothing was dropped),
        laid out for the solution's clock offsets.
    result : BatchResult
        The solve with covariances.
    n_rejected : int
    """
    pr, n_rejected = inlier_problem(site, measurements, problem, x, config, calibration)
    return (*solve_inliers(pr, x, config), n_rejected)


def inlier_problem(site: Site, measurements: DopplerMeasurements, problem: Problem, x,
                   config: BackendConfig, calibration: Calibration | None = None) -> tuple[Problem, int]:
    """The problem :func:`reject_outliers` re-solves and the number of Dopplers dropped:
    ``problem`` itself (0 dropped) when none is, or when dropping them would change the
    grid (rejection at the very ends: the robust solution is kept)."""
    config = resolve_noise(config, capture=False)
    keep = _inlier_mask(problem, x, config, calibration)
    n_rejected = int((~keep).sum())
    if config.reject_sigma <= 0 or n_rejected == 0:
        return problem, 0
    if problem.n_clock:
        return problem.select(keep), n_rejected
    inliers = DopplerMeasurements(measurements.t_s[keep], measurements.receiver[keep],
                                  measurements.doppler_hz[keep])
    pr = build_problem(site, inliers, config, step_s=problem.grid.step_s)
    del inliers, keep  # the problem holds its own arrays (a long flight's solve needs its memory)
    if pr.grid.n != problem.grid.n or abs(pr.grid.t0_s - problem.grid.t0_s) > 1e-9:
        return problem, 0
    pr = pr.with_vertical(x, problem.vertical)
    if calibration is not None:
        pr = apply_calibration(pr, calibration)
    return pr, n_rejected


def solve_inliers(problem: Problem, x, config: BackendConfig) -> tuple[Problem, BatchResult]:
    """:func:`reject_outliers`' solve of :func:`inlier_problem`'s problem from ``x``, with
    covariances; the problem laid out for the solution's clock offsets."""
    config = resolve_noise(config, capture=False)
    # free offsets: kept within the scanned range (clock.joint_solve)
    res = (solve_batch_bounded(problem, x) if problem.n_clock
           else solve_batch(problem, x, max_iterations=config.max_iterations))
    return res.solution.problem_of(problem), res


def _inlier_mask(problem: Problem, x, config: BackendConfig, calibration: Calibration | None) -> np.ndarray:
    """The Dopplers of :func:`reject_outliers` kept: residual at ``x`` within
    ``config.reject_sigma`` of its own error (its noise and the vertical motion's).

    A function of its own so that the residuals' temporaries (the Jacobian
    terms :meth:`Problem.doppler_residuals` returns beside them, 64 bytes a
    Doppler: 7 MB on a 30-minute flight) are gone before the re-solve.
    """
    err = problem.doppler_residuals(x)[0]
    noise = (calibration.noise_hz[problem.receiver_index] if calibration is not None
             else np.full(len(err), config.noise_hz))
    return np.abs(err) <= config.reject_sigma * np.sqrt(noise ** 2 + problem.vertical_variance_hz2())


def final_hypotheses(problem: Problem, solution: Solution, hypotheses, followed: int, region,
                     config: BackendConfig) -> tuple[list, int, bool]:
    """The hypotheses the verdict and the protection level weigh, all ranked on
    the final problem.

    The alternatives carried to the end (batch: every continued minimum;
    online: those of the last re-check) were ranked on the problem they were
    solved on (the configured noise, before calibration and outlier
    rejection), the final solution on the final one: their rank differences
    compare unlike costs.  So every alternative is solved again on the final
    problem (:func:`_reranked`).

    A segment shorter than ``ambiguity_search_span_s`` also gets a global
    search of all its data: the initialiser (:func:`~dtrack.backend.initialiser.initialise`)
    on the final problem with a horizon that holds every Doppler, each
    distinct minimum solved by Levenberg-Marquardt on that problem.  Early in
    a flight a mirror trajectory can explain the Dopplers nearly as well;
    where one does, it is found here and ranked within ``ln(1/risk)``
    (:func:`~dtrack.backend.integrity.unresolved_alternatives`), instead of
    every short track being distrusted whatever its data say.  2-D only and
    not with free clock offsets: the initialiser's starts hold no offsets,
    and in 3-D the minima stacked in height need the altitude search, which
    the online tracker does not run (a 3-D segment that short stays too short
    a capture).

    Returns
    -------
    alive : list of Hypothesis
        Distinct, the followed one ranked at ``solution``; empty when there
        was nothing to weigh (one hypothesis, no search).
    followed : int
    searched : bool
        Whether the global search ran.
    """
    alive, followed = (distinct_hypotheses(hypotheses, followed, config) if hypotheses else
                       ([region.hypothesis(solution.x, solution.cost)], 0))
    span = float(problem.grid.t_s[-1] - problem.grid.t_s[0]) if problem.grid.n else 0.0
    searched = False
    if span < config.ambiguity_search_span_s and problem.dim == 2 and not problem.n_clock:
        t = problem.true_t_s
        init = initialise(problem, horizon_s=float(t.max() - t.min()) + problem.grid.step_s)
        for h in init.minima:
            sol = levenberg_marquardt(problem, extend_by_dead_reckoning(problem, h.x),
                                      max_iterations=config.max_iterations)
            alive.append(region.hypothesis(sol.x, sol.cost))
        searched = True
    if len(alive) < 2:
        return ([], 0, searched) if not hypotheses else (alive, followed, searched)
    if problem.dim == 2 and problem.n_clock:
        return alive, followed, searched     # the alternatives' states hold no offsets
    # an online re-check's states end where its data ended: continued (or cut) onto the final grid
    alive = [h if i == followed or len(h.x) == problem.n_states else
             Hypothesis(_on_grid(problem, h.x), h.cost, h.rank) for i, h in enumerate(alive)]
    return (*_reranked(problem, solution, alive, followed, region, config), searched)


def _on_grid(problem: Problem, x) -> np.ndarray:
    """States ``x`` on ``problem``'s grid: cut, or continued by dead reckoning."""
    n = problem.n_states
    return x[:n] if len(x) >= n else extend_by_dead_reckoning(problem, x)


def _reranked(problem: Problem, solution: Solution, alive, followed: int, region, config: BackendConfig):
    """The hypotheses ranked again on the final (calibrated) problem, the track kept.

    They were ranked on the configured noise; the calibration puts each
    receiver's estimated noise in its place, and with noise above the
    configured one every cost difference was too large by the variance ratio
    (elsewhere seed 21: noise 1.46 Hz, the truth's minimum out of the
    ``ln(1/risk)`` margin and a track 15 m off trusted).  Each alternative is
    solved again from its states on the final problem; the followed one is
    the final solution.  A hypothesis on another grid (rejection at the ends)
    keeps its rank.
    """
    out = []
    for i, h in enumerate(alive):
        if i == followed:
            out.append(region.hypothesis(solution.x, solution.cost))
        elif len(h.x) == problem.n_states:
            sol = levenberg_marquardt(problem, h.x, max_iterations=config.max_iterations)
            out.append(region.hypothesis(sol.x, sol.cost))
        else:
            out.append(h)
    # alternatives that the re-solve brought onto one trajectory are one
    return distinct_hypotheses(out, followed, config)


def _with_clocks(site: Site, measurements: DopplerMeasurements, problem: Problem, x, config: BackendConfig):
    """The final solve: clock offsets estimated with the track when configured
    (:mod:`dtrack.backend.clock`), else noise and motion from the data
    (:func:`calibration_step`), then the outlier rejection and covariances of
    :func:`reject_outliers`.

    With offsets estimated, the calibration runs with them held at their
    estimates and the offsets are re-solved with its weights, in turn
    (:func:`~dtrack.backend.clock.calibrate_with_clocks`): the leverages
    assume that each Doppler reaches only the states around its window, and a
    free offset reaches every Doppler of its receiver; then each offset is
    rechecked against the other receivers' track
    (:func:`~dtrack.backend.clock.recheck_offsets`), and calibrated again when
    one moved.

    ``problem`` may be handed over as a one-element list, which is emptied:
    the caller then keeps no reference to it (nor, once the calibrated and
    inlier problems replace it, to the arrays they share) through the final
    solves.

    Returns
    -------
    problem, result, n_rejected : as :func:`reject_outliers`
    clock : ClockEstimate or None
    calibration : Calibration or None
    """
    if isinstance(problem, list):
        problem = problem.pop()
    est = calib = None
    if config.estimate_clock_offsets:
        problem, x, est = estimate_clock_offsets(site, measurements, problem, x)
        if problem.n_clock:
            step = lambda pr, x0, start: calibration_step(pr, x0, config, start)  # noqa: E731
            problem, x, calib = calibrate_with_clocks(problem, x, step)
            problem, x, moved = recheck_offsets(site, problem, x, est, calib)
            if moved:
                problem, x, calib = calibrate_with_clocks(problem, x, step, calib)
        else:
            problem, x, calib = calibration_step(problem, x, config)
    else:
        problem, x, calib = calibration_step(problem, x, config)
    inliers, rejected = inlier_problem(site, measurements, problem, x, config, calib)
    del problem  # (unless the inliers' problem is it) its arrays are not needed by the re-solve
    problem, final = solve_inliers(inliers, x, config)
    del inliers
    if est is not None:
        cov = final.clock_covariance if final.clock_covariance is not None else np.zeros((0, 0))
        est = clock_report(est, problem, cov)
    return problem, final, rejected, est, calib


@single_threaded_blas
def run_batch(site: Site, measurements: DopplerMeasurements, config: BackendConfig,
              step_s: float | None = None) -> TrackerResult:
    """Batch mode on one segment: initialiser, LM on the whole graph, marginals (module doc)."""
    config = resolve_noise(config, capture=False)
    t0 = time.perf_counter()
    problem = build_problem(site, measurements, config, step_s=step_s)
    init = initialise(problem)
    region = init.region
    results, hyps, tried = [], [], []
    if problem.has_vertical and init.minima:
        # one set of sigmas for every minimum (their costs are compared): at the best one's track
        problem = vertical_start(problem, lambda: extend_by_dead_reckoning(problem, init.minima[0].x), config)
    # every distinct minimum of the initialiser's horizon, continued over the
    # whole track: a near-tie on the horizon is usually decided by the rest
    for h in init.minima:
        x0 = extend_by_dead_reckoning(problem, h.x)
        res = solve_batch(problem, x0, max_iterations=config.max_iterations, covariances=False)
        hyps.append(region.hypothesis(res.solution.x, res.solution.cost))
        results.append(res)
        tried.append({"cost": res.solution.cost, "rank": hyps[-1].rank})
    states = [r.solution.x for r in results]
    if problem.dim == 3 and hyps and config.altitude_search_m > 0:
        # the minima stacked in height that the horizon's starts missed (initialiser module doc)
        for h in altitude_search(problem, hyps[best(hyps)].x, region, config.altitude_search_m):
            hyps.append(h)
            states.append(h.x)
            tried.append({"cost": h.cost, "rank": h.rank, "altitude_search": True})
    top = best(hyps)
    alive, followed = distinct_hypotheses(hyps, top, config)
    t1 = time.perf_counter()
    start = problem
    problem, final, rejected, clock, calib = _with_clocks(site, measurements, start, states[top], config)
    alive, followed, searched = final_hypotheses(problem, final.solution, alive, followed, region, config)
    switched = _followed_again(site, measurements, start, problem, alive, followed, region, config)
    if switched is not None:
        problem, final, rejected, clock, calib, alive, followed, searched = switched
    t2 = time.perf_counter()
    test = chi_square_test(problem, final.solution.cost, config.chi2_confidence)
    return TrackerResult(problem, init, final.solution, final.covariance, test, rejected,
                         {"initialiser": init.elapsed_s, "solve": t1 - t0 - init.elapsed_s,
                          "calibration_and_covariance": t2 - t1, "covariance": final.covariance_s, "total": t2 - t0},
                         track_from_states(problem, final.solution.x, final.covariance, alive, followed),
                         starts_tried_costs=tried, clock=clock, calibration=calib, hypotheses=alive,
                         hypothesis_best=followed, searched_whole_span=searched)


def _followed_again(site: Site, measurements: DopplerMeasurements, start: Problem, final_problem: Problem,
                    alive, followed: int, region, config: BackendConfig):
    """The final solve from the alternative that ranks best on the final problem, when
    it is not the one followed; None when the followed one stays.

    The track to follow is chosen by rank before the calibration, on the
    configured noise; :func:`final_hypotheses` ranks the alternatives again
    on the final problem, whose noise and motion were estimated around the
    followed track (which favours it).  An alternative that still ranks
    better there, and holds more posterior mass too (:func:`_more_mass`), is
    the likelier trajectory: the 3-D batch's altitude minima did so on
    ``bench_3d.py``'s site3d seed 113, V and U, where that one was the truth
    (0.95 and 0.98 m) and the track followed was 8.1 and 7.2 m off (flagged,
    as an unresolved altitude mirror).  So the final solve
    (calibration, outlier rejection, covariances) runs again from it, and the
    hypotheses are ranked again on that problem; the switch is kept only when
    the new track ranks best there too (so two solves never undo each
    other), otherwise the first track stays.  Not with free clock offsets
    (the alternatives' states hold none).

    Returns
    -------
    tuple or None
        ``(problem, final, rejected, clock, calibration, alive, followed,
        searched)`` of the final solve from the better alternative.
    """
    if not alive or final_problem.n_clock:
        return None
    top = best(alive)
    if (not alive[top].rank < alive[followed].rank or len(alive[top].x) != start.n_states
            or not _more_mass(final_problem, alive[top], alive[followed])):
        return None
    problem, final, rejected, clock, calib = _with_clocks(site, measurements, start, alive[top].x, config)
    alive2, followed2, searched = final_hypotheses(problem, final.solution, alive, top, region, config)
    if alive2 and alive2[best(alive2)].rank < alive2[followed2].rank:
        return None
    return problem, final, rejected, clock, calib, alive2, followed2, searched


def _more_mass(problem: Problem, h: Hypothesis, other: Hypothesis) -> bool:
    r"""Whether ``h`` holds more posterior mass than ``other`` by Laplace's
    approximation: ``rank + 1/2 ln det H`` lower (``H`` the information at
    each minimum, :meth:`Problem.information`).  A minimum that is lower but
    narrower may hold less (a near-tie in rank is then not a reason to switch):
    ``bench_3d.py``'s site3d L105, whose better-ranked alternative (by 0.5)
    is 9.7 m off, holds 1.1 less there; V/U113's hold 20 and 14 more."""
    def log_det(x):
        A, _, _ = problem.linearize_blocks(x)
        return problem.information(A).cholesky(overwrite=True).log_det()
    try:
        return h.rank + 0.5 * log_det(h.x) < other.rank + 0.5 * log_det(other.x)
    except np.linalg.LinAlgError:
        return False


def run_online(site: Site, batches: Iterable[MeasurementBatch], config: BackendConfig) -> TrackerResult:
    """Online mode on a stream of per-instant batches (module doc).

    A gap longer than ``config.max_gap_s`` between two batches ends the
    segment: it is finished and smoothed, and the next batch starts a new
    one with its own start-up (a causal split: only the new batch's stamp is
    needed).
    """
    config = resolve_noise(config, capture=False)
    results, dropped, errors = [], [], []
    tracker, last_t = None, None
    stream = iter(batches)
    retry: deque = deque()  # batches a failed start-up had not consumed, to start again from
    while True:
        batch = retry.popleft() if retry else next(stream, None)
        if batch is None:
            if tracker is None:
                break
            retry.extend(_finish_segment(site, tracker, config, results, dropped, errors))
            tracker = None
            continue
        if tracker is not None and batch.t_s - last_t > config.max_gap_s:
            again = _finish_segment(site, tracker, config, results, dropped, errors)
            tracker = None
            if again:
                # they come before this batch (whose gap is checked again after them)
                retry.extendleft(reversed(again + [batch]))
                continue
        if tracker is None:
            tracker = OnlineTracker(site, config)
        try:
            tracker.push(batch)
        except DtrackError as exc:
            # the start-up failed on these seconds: they are left out, and
            # the next batch starts again (a re-initialisation); a start-up
            # solved in slices fails some pushes after its last batch, and the
            # batches pushed meanwhile are the next ones
            _leave_out(tracker, exc, dropped, errors)
            retry.extendleft(reversed(tracker.take_backlog()))
            tracker = None
        last_t = batch.t_s
    return _combine(results, dropped, errors, config)


def _finish_segment(site, tracker: OnlineTracker, config, results, dropped, errors) -> list:
    """Finish one online segment and smooth it; a failure leaves it out with its reason.

    Returns the batches a failed start-up had not consumed (the stream goes on from them).
    """
    try:
        results.append(_smooth_online(site, tracker, config))
        dropped.extend(tracker.dropped)
        return []
    except DtrackError as exc:
        _leave_out(tracker, exc, dropped, errors)
        return tracker.take_backlog()


def _leave_out(tracker: OnlineTracker, exc: DtrackError, dropped, errors):
    """Record a failed online segment; consecutive failures for one reason are one entry."""
    span = tracker.span_s()
    for d in tracker.dropped:
        if d not in dropped:
            dropped.append(d)
    last = dropped[-1] if dropped else None
    if last is not None and last.reason == str(exc) and last.span is not None:
        last.span = (last.span[0], span[1])
        last.what = f"segment {last.span[0]:.6g}-{last.span[1]:.6g} s"
    else:
        dropped.append(Dropped(f"segment {span[0]:.6g}-{span[1]:.6g} s", str(exc), span=span))
    errors.append(exc)


@single_threaded_blas
def _smooth_online(site: Site, tracker: OnlineTracker, config: BackendConfig) -> TrackerResult:
    """The whole smoothed track of an online segment: LM from its online estimates."""
    t0 = time.perf_counter()
    online, _ = tracker.finish(smooth=False)
    tracker.release()  # its stepping state: the result holds what the smoothing needs
    online = replace(inflate_by_misfit(online, config))  # (its own: its problem is taken below)
    t_online = time.perf_counter()
    # the final smoothing models the vertical motion, as batch does
    problem = vertical_start(online.problem, lambda: online.x_online, config)
    # the whole problem is not kept through the smoothing: the result gets the final one
    online.problem = None
    smoothed = solve_batch(problem, online.x_online, max_iterations=config.max_iterations,
                           covariances=False)
    meas = DopplerMeasurements(problem.t_s, np.array(site.receiver_ids)[problem.receiver_index],
                               problem.doppler_hz)
    handed, x = [problem], smoothed.solution.x
    del problem, smoothed  # handed over: _with_clocks drops it once its successors are built
    problem, smoothed, rejected, clock, calib = _with_clocks(site, meas, handed, x, config)
    online.problem = problem
    t1 = time.perf_counter()
    test = chi_square_test(problem, smoothed.solution.cost, config.chi2_confidence)
    alive, followed, searched = final_hypotheses(problem, smoothed.solution, online.hypotheses,
                                                 online.hypothesis_best, online.init.region, config)
    t2 = time.perf_counter()
    return TrackerResult(problem, online.init, smoothed.solution, smoothed.covariance, test, rejected,
                         {"initialiser": online.init.elapsed_s, "total": t2 - t0 + tracker.elapsed_s,
                          "online": t_online - t0 + tracker.elapsed_s, "final_smoothing": t1 - t_online,
                          "final_hypotheses": t2 - t1},
                         track_from_states(problem, smoothed.solution.x, smoothed.covariance, alive, followed),
                         online=online, measurements=meas, clock=clock, calibration=calib, hypotheses=alive,
                         hypothesis_best=followed, searched_whole_span=searched)


def _batch_segments(site: Site, measurements: DopplerMeasurements, config: BackendConfig) -> TrackerResult:
    """Batch mode: each segment between gaps longer than ``max_gap_s`` on its own."""
    seg = segment_index(measurements.t_s, config.max_gap_s)
    # one step for every segment (the data's), so they share one grid spacing
    step = config.step_s if config.step_s is not None else _data_step(measurements)
    results, dropped, errors = [], [], []
    for j in range(int(seg.max()) + 1 if len(seg) else 0):
        part = measurements.select(seg == j)
        try:
            part, _ = screen_receivers(site, part, config)  # a segment needs its own receivers
            r = run_batch(site, part, config, step_s=step)
            r.measurements = part
            results.append(r)
        except DtrackError as exc:
            span = (float(part.t_s.min()), float(part.t_s.max()))
            dropped.append(Dropped(f"segment {span[0]:.6g}-{span[1]:.6g} s", str(exc), span=span))
            errors.append(exc)
    return _combine(results, dropped, errors, config)


def _data_step(measurements: DopplerMeasurements) -> float | None:
    try:
        return infer_step_s(measurements.t_s, measurements.receiver)
    except DtrackError:
        return None  # a single instant: its segment says so


def _combine(results, dropped, errors, config) -> TrackerResult:
    """One result of the tracked segments (see :attr:`TrackerResult.segments`)."""
    if not results:
        if len(errors) == 1 or not errors:
            raise errors[0] if errors else NumericalError("no Dopplers to track")
        raise type(errors[0])(f"no segment of the data could be tracked; {len(errors)} segments: "
                              + "; ".join(map(str, dropped)))
    if len(results) == 1:
        r = results[0]
        r.dropped = list(dropped)
        return check_finite(r)
    results = [check_finite(r) for r in results]
    longest = max(results, key=lambda r: r.problem.n_states)
    sols = [r.solution for r in results]
    solution = Solution(np.concatenate([s.x for s in sols]), float(sum(s.cost for s in sols)),
                        float(sum(s.initial_cost for s in sols)), max(s.iterations for s in sols),
                        all(s.converged for s in sols))
    stat = sum(r.test.statistic for r in results)
    dof = sum(r.test.dof for r in results)
    thr = float(stats.chi2.ppf(config.chi2_confidence, dof))
    test = ChiSquareTest(float(stat), int(dof), thr, float(stats.chi2.sf(stat, dof)), bool(stat <= thr))
    timings = {}
    for r in results:
        for k, v in r.timings_s.items():
            timings[k] = timings.get(k, 0.0) + v
    track = concatenate_tracks([r.track for r in results])
    online = None
    if all(r.online is not None for r in results):
        o = [r.online for r in results]
        online = OnlineResult(np.concatenate([x.t_s for x in o]), np.concatenate([x.position_m for x in o]),
                              np.concatenate([x.velocity_mps for x in o]),
                              np.concatenate([x.covariance_m2 for x in o]),
                              np.concatenate([x.latency_ms for x in o]), o[0].startup_s, o[0].init,
                              [b for x in o for b in x.rebuilds], longest.problem,
                              np.concatenate([x.x_online for x in o]), first_causal_s=o[0].first_causal_s,
                              steps=({k: np.concatenate([x.steps[k] for x in o]) for k in o[0].steps}
                                     if all(x.steps is not None for x in o) else None),
                              hpl_m=np.concatenate([x.hpl_m for x in o]),
                              alternatives={k: np.concatenate([x.alternatives[k] for x in o])
                                            for k in o[0].alternatives})
    meas = [r.measurements for r in results]
    measurements = (DopplerMeasurements(np.concatenate([m.t_s for m in meas]),
                                        np.concatenate([m.receiver for m in meas]),
                                        np.concatenate([m.doppler_hz for m in meas]))
                    if all(m is not None for m in meas) else None)
    return TrackerResult(longest.problem, results[0].init, solution,
                         np.concatenate([r.covariance for r in results]), test,
                         sum(r.rejected for r in results), timings, track, online,
                         [c for r in results for c in r.starts_tried_costs], list(dropped), results,
                         measurements, longest.clock, longest.calibration)


def concatenate_tracks(tracks) -> Track:
    """One track of several segments' (in time order; the extra columns all of them have)."""
    common = [k for k in tracks[0].extra if all(k in t.extra for t in tracks)]
    return Track(np.concatenate([t.t_s for t in tracks]), np.concatenate([t.position_m for t in tracks]),
                 np.concatenate([t.velocity_mps for t in tracks]),
                 np.concatenate([t.covariance_m2 for t in tracks]),
                 {k: np.concatenate([t.extra[k] for t in tracks]) for k in common})


def check_finite(result: TrackerResult) -> TrackerResult:
    """The last guard: a result never holds a non-finite estimate or covariance.

    The solvers catch non-finite numbers where they arise; reaching this
    error means one slipped through, and it stops the run with one line
    rather than writing NaN.
    """
    t = result.track
    arrays = {"position": t.position_m, "velocity": t.velocity_mps, "covariance": t.covariance_m2}
    bad = [k for k, a in arrays.items() if not np.all(np.isfinite(a))]
    if bad or not np.isfinite(result.solution.cost):
        raise NumericalError(f"the smoothed track holds non-finite {', '.join(bad) or 'cost'}: not written")
    o = result.online
    if o is not None and len(o.t_s):
        ok = (np.all(np.isfinite(o.position_m.reshape(len(o.t_s), -1)), axis=1)
              & np.all(np.isfinite(o.velocity_mps.reshape(len(o.t_s), -1)), axis=1)
              & np.all(np.isfinite(o.covariance_m2.reshape(len(o.t_s), -1)), axis=1))
        if not ok.all():  # pragma: no cover - the online tracker never emits them
            result.online = replace(o, t_s=o.t_s[ok], position_m=o.position_m[ok],
                                    velocity_mps=o.velocity_mps[ok], covariance_m2=o.covariance_m2[ok],
                                    latency_ms=o.latency_ms[ok],
                                    hpl_m=None if o.hpl_m is None else o.hpl_m[ok])
    return result


def track_measurements(site: Site, source, config: BackendConfig) -> TrackerResult:
    """Run the tracker on a table or on a stream of batches (pluggable source).

    Parameters
    ----------
    site : Site
    source : DopplerMeasurements or iterable of MeasurementBatch
    config : BackendConfig
        ``mode`` picks batch (:func:`run_batch` per segment) or online
        (:func:`run_online`); a noise left to "auto" (None) is that of
        Doppler cases (:func:`dtrack.backend.noise.resolve_noise`).

    Raises
    ------
    DtrackError
        One line saying why the data cannot be tracked (too few instants or
        usable receivers, a numerical failure no recovery could handle).
    """
    config = resolve_noise(config.validate(), capture=False)
    check_observable(site)
    bound_heap()  # freed arrays of a megabyte or more go back to the system (a long track's final smoothing)
    dropped = []
    if isinstance(source, DopplerMeasurements):
        # a table is screened whole; a stream is screened at each start-up
        source, dropped = screen_receivers(site, source, config)
    if config.mode == "batch":
        if not isinstance(source, DopplerMeasurements):
            source, dropped = screen_receivers(site, DopplerMeasurements.from_batches(source), config)
        result = _batch_segments(site, source, config)
    else:
        batches = batches_from_measurements(source) if isinstance(source, DopplerMeasurements) else source
        result = run_online(site, batches, config)
    result.dropped = dropped + result.dropped
    for r in result.segments:
        r.dropped = []
    return result
