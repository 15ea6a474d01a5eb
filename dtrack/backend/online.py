r"""Online tracking: causal estimates instant by instant, then the smoothed track.

The tracker consumes an iterator of per-instant measurement batches
(:class:`dtrack.types.MeasurementBatch`: the Dopplers of all receivers stamped at one
instant), as a live front end delivers them, so any Doppler source can feed it
(``dopplers.csv`` through :func:`dtrack.types.batches_from_measurements`, or a front end's
hop-by-hop stream).

1. Start-up: the first ``startup_s`` seconds of batches are buffered; the
   global initialiser (:mod:`dtrack.backend.initialiser`) solves them, in
   bounded slices over the next pushes while later batches wait in order
   (:meth:`OnlineTracker._work_pending`).
2. The solved buffer seeds a ``gtsam.IncrementalFixedLagSmoother`` (iSAM2
   over the last ``lag_s`` seconds, older states marginalised), with a weak
   prior on the first state (``config.seed_prior_*_std``) only so that the first
   linear systems are never singular.
3. Each later batch stamped ``t`` adds the states up to its windows' end
   ``t + T/2`` (predicted at constant velocity), their motion links and its
   Doppler factors, updates the smoother, and emits the estimate and
   covariance of the state at ``t``: it uses exactly the Dopplers stamped at
   or before ``t``, the information of the filtering bound.  The emission
   latency is measured per step.
4. A failed update (an exception or a non-finite estimate) must not lose the
   track: the smoother is rebuilt from a batch solve of the recent
   measurements, started from the last good estimates.
5. At the end, the whole smoothed track: Levenberg-Marquardt on the full graph
   from the online estimates, covariances from ``gtsam.Marginals``
   (:mod:`dtrack.backend.batch`).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import ClassVar, Iterable

import gtsam
import numpy as np

from dtrack.backend.batch import levenberg_marquardt, lm_steps, marginal_covariances, solve_batch
from dtrack.backend.graph import _measurement_rows
from dtrack.backend.calibration import startup_vertical
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import Problem, build_problem
from dtrack.backend.hypotheses import Hypothesis, best, distinct, within
from dtrack.backend.initialiser import InitResult, extend_by_dead_reckoning_steps, initialise_steps
from dtrack.backend.integrity import (consistency_widening, hypothesis_weights, mixture_covariance,
                                      mixture_protection_level_m)
from dtrack.backend.models import StateGrid, infer_step_s, layout_windows
from dtrack.backend.slices import Sliced, lm_units
from dtrack.backend.screen import Dropped, receivers_needed, screen_receivers
from dtrack.errors import InsufficientDataError, NumericalError
from dtrack.io.site import Site
from dtrack.types import DopplerMeasurements, MeasurementBatch
from factors import P, V

@dataclass
class OnlineResult:
    """Everything the online tracker produced.

    Attributes
    ----------
    t_s, position_m, velocity_mps, covariance_m2, latency_ms : ndarray
        The causal estimates as emitted (one per instant after start-up).
    startup_s : float
        Seconds of data buffered before the first causal estimate.
    init : InitResult
    rebuilds : list of dict
        Failed updates and how the track was recovered.
    problem : Problem
        The whole case's problem (for the final smoothing); in a
        :class:`~dtrack.backend.tracker.TrackerResult`, the final one (after
        the calibration and the outlier rejection: not kept through the smoothing).
    x_online : ndarray (n, 2 d)
        Last online estimate of every state (when it left the lag or at the end).
    steps : dict of str to ndarray
        Per emitted row: ``latency_ms`` (the emitting path), ``cpu_ms`` (its
        CPU time), ``step_ms`` (the whole step, background work included),
        ``step_cpu_ms`` (its CPU time) and ``work_units`` (background work done in the step); row 0 is the
        start-up's (NaN where not measured).
    hpl_m : ndarray (n,)
        Protection level of each causal estimate (:mod:`dtrack.backend.integrity`), m.
    alternatives : dict of str to ndarray
        The live hypotheses at each emission while there were several
        (hypotheses.csv): ``t_s``, ``hypothesis`` (index among those live
        then), ``emitted`` (1 for the one emitted), ``weight``, ``p`` (m, (m, d)).
    hypotheses : list of Hypothesis
        Those live at the end, on all data (their last re-check), and
        ``hypothesis_best``, the index of the one followed.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    covariance_m2: np.ndarray
    latency_ms: np.ndarray
    startup_s: float
    init: InitResult
    rebuilds: list
    problem: Problem
    x_online: np.ndarray
    first_causal_s: float = float("nan")
    steps: dict | None = None

    #: The keys of ``steps``.
    STEP_COLUMNS: ClassVar[tuple] = ("latency_ms", "cpu_ms", "step_ms", "step_cpu_ms", "work_units")
    hpl_m: np.ndarray | None = None
    alternatives: dict | None = None
    hypotheses: list = field(default_factory=list)
    hypothesis_best: int = 0


class Columns:
    """Named columns that grow by appending, stored in compact arrays.

    A long flight appends one row per instant: per-instant Python objects
    (lists of arrays, batches) cost about 20 times the numbers they hold and
    fragment memory, so rows go into arrays whose capacity doubles
    (amortised O(1) per row).  ``columns[name]`` is a view of the filled part.
    """

    def __init__(self, **shapes):
        self._data = {k: np.empty((64,) + tuple(shape)) for k, shape in shapes.items()}
        self.n = 0

    def append(self, **values):
        if self.n == len(next(iter(self._data.values()))):
            for k, a in self._data.items():
                grown = np.empty((2 * len(a),) + a.shape[1:])
                grown[:self.n] = a[:self.n]
                self._data[k] = grown
        for k, a in self._data.items():
            a[self.n] = values.get(k, np.nan)
        self.n += 1

    def extend(self, **values):
        m = len(next(iter(values.values())))
        for i in range(m):
            self.append(**{k: v[i] for k, v in values.items()})

    def __getitem__(self, name) -> np.ndarray:
        return self._data[name][:self.n]

    def __len__(self):
        return self.n


class OnlineTracker:
    """Fixed-lag smoothing instant by instant (see the module doc).

    Parameters
    ----------
    site : Site
    config : BackendConfig
    fail_hook : callable, optional
        Called with the step number before each smoother update; raising from
        it simulates a failed update (tests).
    on_emit : callable, optional
        Called without arguments as soon as a step's estimate is emitted,
        before the step's background work (:meth:`_background`), so a live
        consumer can send it on at once.

    Notes
    -----
    A step (:meth:`push`) is the emitting path (the smoother's update and the
    estimate; ``emitted["latency_ms"]``), then at most
    ``config.background_units`` work units of the re-checks
    (``emitted["work_units"]``; the whole step's wall time is
    ``emitted["step_ms"]``).
    """

    def __init__(self, site: Site, config: BackendConfig, fail_hook=None, on_emit=None):
        self.site = site
        self.config = config
        self.fail_hook = fail_hook
        self.on_emit = on_emit
        self._buffer: list[MeasurementBatch] = []
        self._startup: Sliced | None = None    # the start-up's solve while it runs in slices
        self._startup_spent_s = 0.0            # its processing so far (all its pushes), s
        self._backlog: deque[MeasurementBatch] = deque()  # batches that arrived meanwhile, in order
        # every Doppler since the start-up (for the re-checks and the final graph), compactly
        self._rows = Columns(t_s=(), receiver=(), doppler_hz=())
        self._receiver_index = {r: i for i, r in enumerate(site.receiver_ids)}
        self.emitted = None  # Columns of the estimates as emitted, once the dimension is known
        self.rebuilds: list[dict] = []
        self._step = 0
        # Set by the start-up (:meth:`_start`), once the buffer holds enough data:
        self.init: InitResult | None = None
        self.startup_s = float("nan")
        self.grid: StateGrid | None = None    # the tracker's grid (origin and step; it grows)
        self.dim: int | None = None
        self.smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self._head: Problem | None = None     # the start-up's problem: motion links, new factors
        self._x: np.ndarray | None = None     # latest estimate of every state, (n, 2d), grows
        self._n_added = 0                     # states in the smoother so far
        self._window_first = 0                # first state the smoother still holds
        self._hyps: list[Hypothesis] = []     # live start-up hypotheses
        self._pending_alternatives: list = []  # the live hypotheses of the estimate being emitted
        self.alternatives = None              # Columns of them per emission (hypotheses.csv)
        self._active = 0                      # index of the one driving the smoother
        self._t_started = float("nan")
        self._last_check = float("nan")
        self._next_reinit_s = float("inf")
        self._reinit_minima: list[Hypothesis] | None = None
        self._reinit_horizon_s = 0.0
        self._tasks: dict[str, Sliced] = {}  # background work in progress, by kind (runs in slices)
        self._consistency: Sliced | None = None  # the consistency re-solve in progress (own budget)
        self._next_consistency_s = float("inf")  # when the next one is due, s
        self._widening: np.ndarray | None = None  # the last one's widening (d, d), m^2, held after it
        # the hypotheses' spread sum_j w_j (mu_j - p)(mu_j - p)^T at the last emission with several
        # (d, d), m^2: held once they are pruned to one, until a consistency re-solve is adopted
        self._held_spread: np.ndarray | None = None
        self.consistency: list[dict] = []     # each finished one: t_s, adopted_t_s, separation_m, ...
        self._queued: list[Hypothesis] = []  # the initialiser's minima waiting for a re-check
        self._units_step = 0                  # background work units done in this step
        self.tasks: list[dict] = []           # each finished piece of background work: steps, units
        self.dropped: list[Dropped] = []      # receivers left out at the start-up, with reasons
        self._excluded: set = set()           # their ids
        self._buffer_receivers: set = set()   # receivers with Dopplers in the start-up buffer
        self._span = [float("nan"), float("nan")]
        self.elapsed_s = 0.0                  # wall time spent in push()

    def span_s(self) -> tuple[float, float]:
        """First and last stamp pushed, s."""
        return float(self._span[0]), float(self._span[1])

    @property
    def n_hypotheses(self) -> int:
        """Live start-up hypotheses (0 before the start-up, 1 once decided)."""
        return len(self._hyps)

    @property
    def n_emitted(self) -> int:
        """Causal estimates emitted so far (``emitted`` holds them)."""
        return 0 if self.emitted is None else len(self.emitted)

    # ------------------------------------------------------------ plumbing

    def _grid_index(self, t_s: float) -> int:
        return int(np.rint((t_s - self.grid.t0_s) / self.grid.step_s))

    def _isam_params(self):
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.config.relinearize_threshold)
        p.relinearizeSkip = 1
        # iSAM2 leaves a null slot per removed (marginalised) factor and, by
        # default, appends new factors after them: its factor list, and the
        # per-update work that walks it, grow with the flight.  Reusing the
        # slots keeps the step's cost and memory flat (the same numbers).
        p.findUnusedFactorSlots = True
        return p

    def _timestamps(self, ks):
        m = gtsam.FixedLagSmootherKeyTimestampMap()
        for k in ks:
            t = float(self.grid.t0_s + k * self.grid.step_s)
            m.insert((P(k), t))
            m.insert((V(k), t))
        return m

    def _add_rows(self, batch: MeasurementBatch):
        for r, f in zip(batch.receiver, np.asarray(batch.doppler_hz, dtype=float)):
            self._rows.append(t_s=batch.t_s, receiver=self._receiver_index[r], doppler_hz=f)

    def _measurements(self) -> DopplerMeasurements:
        """Every Doppler consumed since the start-up began."""
        ids = np.array(self.site.receiver_ids)
        return DopplerMeasurements(self._rows["t_s"].copy(), ids[self._rows["receiver"].astype(int)],
                                   self._rows["doppler_hz"].copy())

    def _problem_of_rows(self) -> Problem:
        pr = build_problem(self.site, self._measurements(), self.config, step_s=self.grid.step_s)
        # keep the tracker's grid origin so state indices agree across problems
        shift = int(np.rint((pr.grid.t0_s - self.grid.t0_s) / self.grid.step_s))
        if shift != 0:
            raise AssertionError("grid origin moved")  # pragma: no cover
        if self.config.vertical_online and pr.has_vertical:
            # the vertical motion's sigmas at the latest estimates
            return pr.with_vertical(self._coasted(pr.n_states), self._head.vertical)
        return pr

    def _ensure_x(self, n):
        if self._x.shape[0] < n:
            # capacity doubles (rows past the filled ones are NaN): amortised O(1) per state
            extra = np.full((max(n, 2 * self._x.shape[0]) - self._x.shape[0], self._x.shape[1]), np.nan)
            self._x = np.vstack([self._x, extra])

    def _coasted(self, n) -> np.ndarray:
        """The first ``n`` latest estimates with any state never estimated
        (or non-finite) filled at constant velocity from its neighbours."""
        self._ensure_x(n)
        return coast_fill(self._x[:n], self.grid.step_s, self.dim)

    # ------------------------------------------------------------ start-up

    def _start(self, whole: bool = False):
        """Begin the start-up on the buffered batches (module doc, 1).

        The initialiser's solve re-solves the whole buffer, far more than one
        step may take: with ``config.background_units > 0`` (and not
        ``whole``) it runs as a generator of work, for about ``config.startup_slice_s``
        per push (:meth:`_work_pending`); the batches that arrive meanwhile
        wait in order and are stepped once it is done.  The start-up solves
        the same buffer and every batch is stepped in the same order either
        way, so the track is the same; only the wall time at which the first
        estimates leave differs.
        """
        t_begin = time.perf_counter()
        meas = DopplerMeasurements.from_batches(self._buffer)
        if len(np.unique(meas.t_s)) < 2:
            raise InsufficientDataError(
                f"Dopplers at {len(np.unique(meas.t_s))} instant(s) only: tracking needs at least two")
        # receivers whose start-up Dopplers cannot come from a target are left out from here on
        meas, dropped = screen_receivers(self.site, meas, self.config)
        self.dropped = dropped
        self._excluded = {d.receiver for d in dropped}
        step = infer_step_s(meas.t_s, meas.receiver)
        head = build_problem(self.site, meas, self.config, step_s=step)
        self._head = head
        self.grid = head.grid
        self.dim = head.dim
        self._startup = Sliced(initialise_steps(head, horizon_s=np.inf), "start-up")
        self._startup.first_step = self._step
        self._startup_spent_s = time.perf_counter() - t_begin  # processing, over all its pushes
        if whole or self.config.background_units <= 0:
            self._advance_startup(0)

    def _advance_startup(self, units: int):
        """Advance the start-up's solve by ``units`` (0: to its end); complete it when it ends."""
        task = self._startup
        t0 = time.perf_counter()
        task.advance(units)
        if not task.done:
            self._startup_spent_s += time.perf_counter() - t0
            return
        self._startup = None
        self.tasks.append({"kind": "start-up", "first_step": task.first_step, "last_step": self._step,
                           "units": task.units, "largest_piece": task.largest,
                           "slices": task.slices, "cpu_s": task.cpu_s})
        self._complete_startup(task.result, t0 - self._startup_spent_s)

    def _complete_startup(self, init: InitResult, t_start: float):
        """Seed the smoother from the start-up's solution and emit the first estimate.

        ``t_start``: ``time.perf_counter()`` less the start-up's processing so
        far (its latency is the whole start-up's processing, over all its pushes).
        """
        head = self._head
        buf = [self._without_excluded(b) for b in self._buffer]
        self.init = init
        x = self.init.x
        if not (np.all(np.isfinite(x)) and np.isfinite(self.init.cost)):
            raise NumericalError("the start-up found no finite solution: the Dopplers do not determine a start")
        self._x = x.copy()
        if self.config.vertical_online:
            # the vertical motion from the start-up's own Dopplers (its sigma; the factors' from here on)
            self._head = head = replace(head, vertical=startup_vertical(
                head, x, self.config.noise_model, self.config.reject_sigma, self.config.max_iterations).vertical)
        try:
            self._seed_smoother(head, x, first_state=0)
        except RuntimeError as exc:  # GTSAM's indeterminant system, and its kin
            raise NumericalError(
                f"the start-up's Dopplers do not determine the track ({_gtsam_reason(exc)}): too few or "
                "degenerate Dopplers, e.g. a dead receiver or a unit slip in the site") from None
        for b in buf:
            self._add_rows(b)
        d = self.dim
        # cov: emitted (the mixture's); cov_mode: the followed hypothesis's own, for the protection level
        # cov_smoother: the smoother's own marginal (what a consistency re-solve is compared with);
        # cov_mode = cov_smoother + the consistency widening held at the emission
        self.emitted = Columns(t_s=(), p=(d,), v=(d,), cov=(d, d), cov_mode=(d, d), cov_smoother=(d, d),
                               latency_ms=(), cpu_ms=(), work_units=(), step_ms=(), step_cpu_ms=())
        self._widening = np.zeros((d, d))
        self._held_spread = None
        self.alternatives = Columns(row=(), hypothesis=(), emitted=(), weight=(), p=(d,))
        self.startup_s = float(buf[-1].t_s - buf[0].t_s)
        self._buffer = []
        # the initialiser's minima, ranked there; copies, as re-checks re-solve them
        hyps = [replace(h) for h in self.init.minima]
        self._hyps = [hyps[i] for i in within(hyps, self.config.hypothesis_delta)]
        self._active = 0
        self._t_started = float(buf[-1].t_s)
        self._last_check = self._t_started
        self._next_reinit_s = self.config.startup_s * self.config.reinit_factor
        self._reinit_minima = None
        self._reinit_horizon_s = 0.0
        self._next_consistency_s = (self._t_started
                                    if self.config.consistency_check_s > 0 else float("inf"))
        # the first causal estimate: the newest buffered instant, from the start-up
        # solve; its latency is the whole start-up's processing (not the wall
        # time between the pushes that did it)
        try:
            self._emit_from_smoother(buf[-1].t_s, latency_ms=np.nan)
        except RuntimeError as exc:
            raise NumericalError(f"the start-up gave a non-finite estimate ({exc})") from None
        self.emitted["latency_ms"][-1] = (time.perf_counter() - t_start) * 1e3

    def take_backlog(self) -> list[MeasurementBatch]:
        """The batches pushed since the start-up began and not stepped yet
        (after a failed start-up: the stream goes on from them), removed."""
        out = list(self._backlog)
        self._backlog.clear()
        return out

    def _seed_smoother(self, problem: Problem, x, first_state: int, prior=None):
        """A fresh smoother holding ``problem``'s graph from ``first_state`` on."""
        d = self.dim
        if self.config.vertical_online:
            problem = problem.with_vertical(x, self._head.vertical)
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.config.lag_s, self._isam_params())
        n = problem.n_states
        ks = range(first_state, n)
        g = gtsam.NonlinearFactorGraph()
        # one factor per instant: a third of the Python callbacks with three receivers, the same numbers
        for f in problem.stacked_doppler_factors(np.flatnonzero(problem.layout.start_index >= first_state)):
            g.add(f)
        for k in list(ks)[:-1]:
            g.add(problem.motion_factor(k))
        if prior is None:
            sp_, sv = self.config.seed_prior_position_std_m, self.config.seed_prior_velocity_std_mps
            prior = (x[first_state], np.diag(np.r_[np.full(d, sp_**2), np.full(d, sv**2)]))
        mean, cov = prior
        pn = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov[:d, :d], dtype=float))
        vn = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov[d:, d:], dtype=float))
        g.add(gtsam.PriorFactorVector(P(first_state), np.asarray(mean[:d], dtype=float), pn))
        g.add(gtsam.PriorFactorVector(V(first_state), np.asarray(mean[d:], dtype=float), vn))
        vals = gtsam.Values()
        for k in ks:
            vals.insert(P(k), np.array(x[k, :d]))
            vals.insert(V(k), np.array(x[k, d:]))
        self.smoother.update(g, vals, self._timestamps(ks))
        self._n_added = n
        self._window_first = first_state

    # ------------------------------------------------------------ stepping

    def _emit_from_smoother(self, t_s, latency_ms):
        k = min(self._grid_index(t_s), self._n_added - 1)
        d = self.dim
        p = self.smoother.calculateEstimateVector(P(k))
        v = self.smoother.calculateEstimateVector(V(k))
        cov = self.smoother.marginalCovariance(P(k))
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(cov))):
            raise RuntimeError("non-finite estimate")
        cov_smoother = np.array(cov[:d, :d])
        # the last consistency re-solve's widening (0 until one has finished)
        cov_mode = cov_smoother + self._widening
        if len(self._hyps) < 2 and self._held_spread is not None:
            # the prune decided on evidence that no re-solve has checked yet: until one is
            # adopted, the pruned modes' spread stays in the covariance (issue 9, seed 736)
            cov_mode = cov_mode + self._held_spread
        self._pending_alternatives = []
        p, v, cov = self._mixture(k, np.array(p[:d]), np.array(v[:d]), cov_mode)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(cov))):
            raise RuntimeError("non-finite estimate")
        self.emitted.append(t_s=float(self.grid.t0_s + k * self.grid.step_s), p=p, v=v, cov=cov,
                            cov_mode=cov_mode, cov_smoother=cov_smoother, latency_ms=latency_ms,
                            work_units=self._units_step)
        row = len(self.emitted) - 1
        for j, emitted, w, mu in self._pending_alternatives:
            self.alternatives.append(row=row, hypothesis=j, emitted=emitted, weight=w, p=mu)

    def _mixture(self, k, p, v, cov):
        """While start-up hypotheses live, widen the covariance by their spread.

        Each live hypothesis j is a mode with weight ``w_j ~ exp(-rank_j)``
        (rank: cost plus region prior, a negative log posterior).  The active
        one's mode is the smoother's estimate ``p``; another's is its last
        re-check solution at state ``k`` (continued at constant velocity past
        its end).  The emitted mean stays the active (most probable) mode, and
        the emitted covariance is the Gaussian sum's second moment about it::

            C = P + sum_j w_j (mu_j - p)(mu_j - p)^T

        so it stays honest while the data cannot yet tell the modes apart.
        (The mixture *mean* was measured too: it pulls a right pick towards a
        wrong mode tens of metres away by a few metres whenever that mode's
        weight is a few per cent, and raised the causal p90; so it is not
        emitted.)  With one hypothesis this is the smoother's estimate.
        """
        hyps = self._hyps
        if len(hyps) < 2:
            return p, v, cov
        d = self.dim
        ranks = np.array([h.rank for h in hyps], dtype=float)
        if not np.all(np.isfinite(ranks)):
            return p, v, cov
        w = hypothesis_weights(ranks)
        others = [j for j in range(len(hyps)) if j != self._active]
        mus = []
        for j in others:
            x = hyps[j].x
            last = min(k, len(x) - 1)
            mus.append(x[last, :d] + (k - last) * self.grid.step_s * x[last, d:])
        # each mode with the followed one's covariance: the geometry, hence
        # the information, of modes metres apart is nearly the same
        emitted_cov = mixture_covariance(p, cov, mus, np.repeat(cov[None], len(others), axis=0),
                                         np.r_[w[self._active], w[others]])
        self._held_spread = emitted_cov - cov     # sum_j w_j (mu_j - p)(mu_j - p)^T (one covariance)
        # recorded once the estimate is emitted (:meth:`_emit_from_smoother`)
        self._pending_alternatives = [(self._active, 1, w[self._active], p)] + [
            (j, 0, w[j], mu) for j, mu in zip(others, mus)]
        return p, v, emitted_cov

    # ------------------------------------------------------------ consistency (integrity)

    def _check_consistency(self, t_s: float):
        r"""Advance the consistency re-solve by its own budget; start one when due.

        The fixed-lag smoother keeps the information of the states it has
        marginalised at the linearisation points they had then, and the
        position information of a Doppler grows with the speed, so a noisy
        velocity in the past states (any filter's) overstates it: measured on
        the scenes bench, the smoother's marginal was 1.5-4x narrower than the
        covariance of a Levenberg-Marquardt solve of the same data, which was
        itself 1-12 m away on tracks whose error was that large
        (docs/backend.md, *Integrity*, consistency re-solve).

        Every ``config.consistency_check_s`` the last
        ``config.consistency_window_s`` of Dopplers (those stamped up to the
        instant ``t_j`` just emitted, so the same data as the smoother's) are
        re-solved by LM from the smoother's estimates, with the weak seed
        prior on the window's first state (dropping the older data only
        widens the covariance), in slices of ``config.consistency_units``
        beside the other background work.  With ``C_s`` the smoother's
        marginal of the state at ``t_j``, ``C_r`` the re-solve's and
        ``delta`` the distance between their estimates, the emitted
        covariances from the step it finishes on until the next one are
        ``C_s(t) + W`` (then the hypotheses' mixture), with the widening of
        :func:`~dtrack.backend.integrity.consistency_widening`

        .. math::

            W = \left[C_r + \delta \delta^T - C_s(t_j)\right]_+ ,

        so they hold both the re-solve's spread and its distance from the
        smoother; the estimates are the smoother's, unchanged.
        """
        cfg = self.config
        if self._consistency is None and t_s >= self._next_consistency_s and self.smoother is not None:
            while self._next_consistency_s <= t_s:
                self._next_consistency_s += cfg.consistency_check_s
            row = len(self.emitted) - 1
            self._consistency = Sliced(self._consistency_work(
                float(self.emitted["t_s"][row]), self.emitted["p"][row].copy(),
                self.emitted["cov_smoother"][row].copy()), "consistency")
            self._consistency.first_step = self._step
        if self._consistency is None:
            return
        task = self._consistency
        try:
            task.advance(cfg.consistency_units)
        except Exception as exc:  # noqa: BLE001 - the data of the window do not determine it
            self._consistency = None
            self.consistency.append({"t_s": float(t_s), "error": f"{type(exc).__name__}: {exc}"})
            return
        if not task.done:
            return
        self._consistency = None
        out = task.result
        widening = out.pop("widening")
        if not np.all(np.isfinite(widening)):
            self.consistency.append({**out, "error": "no finite widening"})
            return
        self._widening = widening
        self._held_spread = None
        self.consistency.append({**out, "adopted_t_s": float(t_s), "first_step": task.first_step,
                                 "last_step": self._step, "units": task.units})

    def _recent_problem(self, t_from_s: float, t_to_s: float) -> Problem:
        """The Dopplers stamped in ``[t_from_s, t_to_s]`` with their windows laid on
        the tracker's grid (the smoother's factors: the same sigmas), from their
        first state on, re-indexed from 0 (``grid.t0_s`` is that state's time)."""
        head = self._head
        t_rows = self._rows["t_s"]
        a, b = np.searchsorted(t_rows, [t_from_s - 1e-9, t_to_s + 1e-9])
        ids = np.array(self.site.receiver_ids)
        meas = DopplerMeasurements(t_rows[a:b].copy(), ids[self._rows["receiver"][a:b].astype(int)],
                                   self._rows["doppler_hz"][a:b].copy())
        grid = StateGrid(self.grid.t0_s, self.grid.step_s, self._n_added)
        layout = layout_windows(grid, meas.t_s, self.config.window_s)
        view = replace(head, grid=grid, layout=layout, t_s=meas.t_s, doppler_hz=meas.doppler_hz,
                       sigma_hz=np.full(len(meas), head.noise_sigma[0]), noise_sigma_hz=None,
                       vertical_gain=None, **_measurement_rows(self.site, meas))
        if self.config.vertical_online and view.has_vertical:
            view = view.with_vertical(self._coasted(self._n_added), head.vertical)  # as the smoother's factors
        return view.from_state(int(layout.start_index.min()))

    def _consistency_work(self, t_s: float, p_smoother, cov_smoother):
        """The re-solve of :meth:`_check_consistency` at the instant ``t_s`` just
        emitted (a generator of work); returns its record."""
        cfg, d = self.config, self.dim
        pr = self._recent_problem(t_s - cfg.consistency_window_s, t_s)
        k_first = int(np.rint((pr.grid.t0_s - self.grid.t0_s) / self.grid.step_s))
        n = pr.n_states
        x0 = self._coasted(k_first + n)[k_first:].copy()
        seed_cov = np.diag(np.r_[np.full(d, cfg.seed_prior_position_std_m ** 2),
                                 np.full(d, cfg.seed_prior_velocity_std_mps ** 2)])
        priors = [(0, x0[0], seed_cov)]
        # the exact Huber curvature once the clipped rows settle: the same minimum in
        # about 0.8x the work of IRLS (docs/backend.md, issue 15)
        sol = yield from lm_steps(pr, x0, priors=priors, max_iterations=cfg.max_iterations,
                                  lambda0=cfg.consistency_lambda0, curvature="exact")
        k = self._grid_index(t_s) - k_first
        cov = marginal_covariances(pr, sol.x, priors=priors, states=[k])[0][:d, :d]
        yield lm_units(n)
        delta = sol.x[k, :d] - np.asarray(p_smoother, dtype=float)
        widening = consistency_widening(cov_smoother, cov, delta)
        return {"t_s": float(t_s), "widening": widening, "separation_m": float(np.linalg.norm(delta)),
                "sigma_ratio": float(np.sqrt(np.trace(cov) / np.trace(cov_smoother))),
                "widened_sigma_ratio": float(np.sqrt(np.trace(cov_smoother + widening) / np.trace(cov_smoother)))}

    def _record_window(self):
        """Copy the smoother's current estimates of the states it still holds."""
        est = self.smoother.calculateEstimate()
        d = self.dim
        # The smoother holds a contiguous run of states ending at the newest
        # (added in order, marginalised oldest first): two array reads, not
        # two calls per state.
        p = gtsam.utilities.extractVectors(est, "p")
        v = gtsam.utilities.extractVectors(est, "v")
        first = self._n_added - len(p)
        if (len(p) == len(v) and first >= self._window_first and len(p)
                and est.exists(P(first)) and est.exists(V(self._n_added - 1))):
            self._x[first:self._n_added, :d] = p
            self._x[first:self._n_added, d:] = v
            self._window_first = first
            return
        for k in range(self._window_first, self._n_added):  # pragma: no cover - not contiguous
            if est.exists(P(k)):
                self._x[k, :d] = est.atVector(P(k))
                self._x[k, d:] = est.atVector(V(k))
            else:
                self._window_first = k + 1

    def _without_excluded(self, batch: MeasurementBatch) -> MeasurementBatch:
        if not self._excluded:
            return batch
        keep = np.array([r not in self._excluded for r in batch.receiver], dtype=bool)
        return MeasurementBatch(batch.t_s, [r for r, k in zip(batch.receiver, keep) if k],
                                np.asarray(batch.doppler_hz)[keep],
                                None if batch.snr_db is None else np.asarray(batch.snr_db)[keep])

    def push(self, batch: MeasurementBatch):
        """Consume one instant's Dopplers: emit its estimate, then do one
        step's share of the background work."""
        t_push = time.perf_counter()
        try:
            self._push(batch)
        finally:
            self.elapsed_s += time.perf_counter() - t_push

    def _push(self, batch: MeasurementBatch):
        if self.pending:
            self._backlog.append(batch)
            self._work_pending(self.config.startup_slice_s, min_steps=1)
            return
        if self.init is None:
            self._note_span(batch)
            self._buffer.append(batch)
            self._buffer_receivers.update(batch.receiver)
            # the start-up waits for its seconds and for Dopplers of enough receivers
            if (batch.t_s - self._buffer[0].t_s >= self.config.startup_s
                    and len(self._buffer_receivers) >= receivers_needed(self.site)):
                self._start()
            return
        self._step_batch(batch)

    @property
    def pending(self) -> bool:
        """Whether a start-up solve in slices or batches waiting for it remain (:meth:`catch_up`)."""
        return self._startup is not None or bool(self._backlog)

    def catch_up(self, budget_s: float | None = None) -> bool:
        """Work on what is pending for about ``budget_s`` (default ``config.startup_slice_s``),
        without a new batch: a live consumer calls it while no batch arrives.
        Returns :attr:`pending`."""
        t_push = time.perf_counter()
        try:
            self._work_pending(self.config.startup_slice_s if budget_s is None else budget_s, min_steps=0)
        finally:
            self.elapsed_s += time.perf_counter() - t_push
        return self.pending

    def _work_pending(self, budget_s: float, min_steps: int):
        """Advance a start-up solved in slices, then step the batches that
        waited for it, for about ``budget_s`` (at least ``min_steps`` steps).

        The start-up advances one piece of work at a time (so a push
        overruns ``budget_s`` by one piece at most); once it is done the
        oldest waiting batches are stepped while the
        time lasts (a push steps at least one, so the queue shrinks as soon
        as a step takes less than ``config.startup_slice_s``; :meth:`finish` steps what
        still waits).  Time decides only *when* things happen: the start-up's
        solution does not depend on its slicing, and each batch is stepped in
        order with its own budget of background work, so the track is the
        same on any machine and under any load.
        """
        t_end = time.perf_counter() + budget_s
        while self._startup is not None:
            self._advance_startup(1)  # one piece (the work's indivisible step), then the clock
            if time.perf_counter() >= t_end:
                return
        stepped = 0
        while self._backlog and (stepped < min_steps or time.perf_counter() < t_end):
            self._step_batch(self._backlog.popleft())
            stepped += 1

    def _note_span(self, batch: MeasurementBatch):
        if not np.isfinite(self._span[0]):
            self._span[0] = batch.t_s
        self._span[1] = batch.t_s

    def _step_batch(self, batch: MeasurementBatch):
        """One step (module doc, 3): emit the estimate at the batch's instant,
        then do one step's share of the background work."""
        self._note_span(batch)
        batch = self._without_excluded(batch)
        t0 = time.perf_counter()
        c0 = time.process_time()
        self._add_rows(batch)
        self._step += 1
        n_emitted = len(self.emitted)
        self._units_step = 0
        try:
            self._update(batch)
            self._emit_from_smoother(batch.t_s, (time.perf_counter() - t0) * 1e3)
        except Exception as exc:  # noqa: BLE001 - any GTSAM or numeric failure: recover the track
            # background work in progress started from the failed smoother's estimates: drop it
            self._tasks = {}
            self._recover_or_coast(batch, exc, t0)
        emitted = len(self.emitted) > n_emitted
        if emitted:
            # CPU time of the process for the emitting path: the latency without
            # the time it waited for a core (the development machine is shared);
            # process_time, as thread_time costs 30 us to 1.5 ms a call here
            self.emitted["cpu_ms"][-1] = (time.process_time() - c0) * 1e3
            if self.on_emit is not None:
                self.on_emit()
        # The heavy work, after the emission and bounded (:meth:`_background`).
        try:
            self._background(batch.t_s)
        except Exception as exc:  # noqa: BLE001 - a failed re-check or re-seed: recover the track
            self._tasks = {}
            self._recover_or_coast(batch, exc, None)
        if emitted:
            self._check_consistency(batch.t_s)
        if emitted:
            self.emitted["work_units"][-1] = self._units_step
            self.emitted["step_ms"][-1] = (time.perf_counter() - t0) * 1e3
            self.emitted["step_cpu_ms"][-1] = (time.process_time() - c0) * 1e3

    def _recover_or_coast(self, batch: MeasurementBatch, exc: Exception, t0):
        """Rebuild the smoother after ``exc`` and emit (when ``t0`` is given:
        nothing was emitted for this instant yet), or coast."""
        try:
            self._recover(batch, exc)
            if t0 is not None:
                self._emit_from_smoother(batch.t_s, (time.perf_counter() - t0) * 1e3)
        except Exception as again:  # noqa: BLE001 - coast: no estimate this instant
            # the next instant tries again from the last good estimates
            # (the smoother is rebuilt then); nothing non-finite is emitted
            self.smoother = None
            self.rebuilds.append({"t_s": float(batch.t_s), "error": f"{type(exc).__name__}: {exc}",
                                  "recovery_failed": f"{type(again).__name__}: {again}",
                                  "action": "coasting: no estimate emitted"})

    def _update(self, batch: MeasurementBatch):
        cfg, d = self.config, self.dim
        half = cfg.window_s / 2
        k_new = self._grid_index(batch.t_s + half)
        n_old = self._n_added
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        new_states = range(n_old, k_new + 1)
        self._ensure_x(k_new + 1)
        if self.smoother is None:
            raise RuntimeError("no smoother (the last recovery failed)")
        if len(new_states):
            last_p = self.smoother.calculateEstimateVector(P(n_old - 1))
            last_v = self.smoother.calculateEstimateVector(V(n_old - 1))
            for j, k in enumerate(new_states, start=1):
                p_k = np.array(last_p + j * self.grid.step_s * last_v)
                vals.insert(P(k), p_k)
                vals.insert(V(k), np.array(last_v))
                g.add(self._motion(k - 1))
                # the prediction stands for a state until the smoother's
                # estimate replaces it: across a gap longer than the lag, a
                # state leaves the smoother in the update that adds it
                self._x[k, :d] = p_k[:d]
                self._x[k, d:] = np.asarray(last_v)[:d]
        for f in self._factors_of(batch):
            g.add(f)
        if self.fail_hook is not None:
            self.fail_hook(self._step)
        self.smoother.update(g, vals, self._timestamps(new_states))
        self._n_added = max(n_old, k_new + 1)
        self._record_window()

    # ------------------------------------------------------------ background work

    #: The kinds of background work, in the order they are advanced each step.
    _SLOTS = ("re-check", "initialiser")

    def _background(self, t_s: float):
        """Advance the background work by one step's budget; adopt what finishes.

        The re-checks, re-initialisations and re-seeds re-solve the whole
        history: far more than one step may take.  They run as generators of
        work (:mod:`dtrack.backend.slices`), ``config.background_units`` units
        per step in all (shared equally by the kinds in progress: a re-check
        of the live hypotheses and a re-run of the global initialiser), after
        the step's estimate is emitted; a result is adopted (a switch or
        re-seed of the smoother included) in the step its work ends, so the
        next step's estimate is the first to use it.  The units count work,
        never time, so the step of adoption, hence the track, is the same on
        any machine and under any load.  One piece of work of each kind runs
        at a time; the next starts at the first step after it when one is due.
        """
        if "initialiser" not in self._tasks and self._reinitialisation_due(t_s):
            if self._reinit_minima is None or self._reinit_horizon_s < self.config.init_horizon_s:
                self._start_task("initialiser", initialise_steps(self._problem_of_rows()))
            else:
                self._queue_minima(self._reinit_minima)
        if "re-check" not in self._tasks:
            work = self._next_recheck(t_s)
            if work is not None:
                self._start_task("re-check", work)
        if not self._tasks:
            return
        budget = self.config.background_units
        share = -(-budget // len(self._tasks)) if budget > 0 else 0
        for kind in self._SLOTS:
            if kind in self._tasks:
                self._advance(kind, share, t_s)
        if budget <= 0 and self._queued:
            # unbounded (the baseline): the minima just found are re-checked in this step
            self._start_task("re-check", self._next_recheck(t_s))
            self._advance("re-check", 0, t_s)

    def _advance(self, kind: str, units: int, t_s: float):
        """Advance one kind of work by ``units`` (0: to its end); adopt it if it ends."""
        task = self._tasks[kind]
        self._units_step += task.advance(units)
        if not task.done:
            return
        del self._tasks[kind]
        self.tasks.append({"kind": kind, "first_step": task.first_step, "last_step": self._step,
                           "units": task.units, "largest_piece": task.largest,
                           "slices": task.slices, "cpu_s": task.cpu_s})
        if kind == "re-check":
            self._adopt(task.result, t_s)
        else:
            init = task.result
            self._reinit_minima = init.minima
            self._reinit_horizon_s = init.horizon_s
            self._queue_minima(init.minima)

    def _start_task(self, kind: str, work):
        task = Sliced(work, kind)
        task.first_step = self._step
        self._tasks[kind] = task

    def _queue_minima(self, minima):
        """The initialiser's minima wait, unsolved, for the next re-check (which they start)."""
        self._queued += [Hypothesis(h.x, np.inf, np.inf) for h in minima]

    def _reinitialisation_due(self, t_s: float) -> bool:
        """Whether the global initialiser runs again, on a geometric schedule.

        The start-up's hypotheses come from its first seconds only, and the
        right track is sometimes not among them.  When the data since the
        first Doppler reaches ``startup_s * reinit_factor^j`` (j = 1, 2, ...),
        the initialiser runs again on its full horizon (once; later times
        reuse its minima) and every distinct minimum joins the hypotheses,
        continued over all data by the re-check it starts.  The schedule is
        geometric and stops with the re-checks (``recheck_until_s``).
        """
        cfg = self.config
        if cfg.reinit_factor <= 1:
            return False
        span = t_s - float(self._rows["t_s"][0])
        if span < self._next_reinit_s or t_s - self._t_started > cfg.recheck_until_s:
            return False
        while self._next_reinit_s <= span:
            self._next_reinit_s *= cfg.reinit_factor
        return True

    def _next_recheck(self, t_s: float):
        """The re-check due at ``t_s`` (a generator of work), if any.

        Due every ``recheck_s`` while several hypotheses live, and at once
        when the initialiser's minima wait; it takes its snapshot now.
        """
        cfg = self.config
        if not self._queued:
            if len(self._hyps) < 2 or t_s - self._last_check < cfg.recheck_s:
                return None
            if t_s - self._t_started > cfg.recheck_until_s:
                # past recheck_until_s the track is settled: the active hypothesis stays
                self._hyps = [self._hyps[self._active]]
                self._active = 0
                return None
        self._last_check = t_s
        hyps = list(self._hyps) + self._queued
        self._queued = []
        full = self._problem_of_rows()
        n = full.n_states
        self._ensure_x(n)
        return self._recheck_work(full, hyps, self._active, self._x[:n].copy(), self._window_first)

    def _recheck_work(self, full: Problem, hyps: list, active: int, x_active, window_first: int):
        """Re-solve hypotheses ``hyps`` on all data so far, ``full`` (a generator of work).

        Works on the snapshot it is given (the Dopplers, the hypotheses, the
        smoother's estimates ``x_active`` of the active one and the first
        state it held, ``window_first``), so the steps that run while it
        does change nothing it reads.  Returns what :meth:`_adopt` needs.
        """
        cfg = self.config
        region = self.init.region
        solved = []
        for i, h in enumerate(hyps):
            x0 = x_active if i == active else (yield from extend_by_dead_reckoning_steps(full, h.x))
            sol = yield from lm_steps(full, x0, max_iterations=cfg.max_iterations)
            solved.append(region.hypothesis(sol.x, sol.cost))
        return solved, active, x_active, window_first

    def _adopt(self, result, t_s: float):
        """Take a finished re-check's hypotheses over: follow the best, prune the rest."""
        cfg, d = self.config, self.dim
        hyps, active, x_smoother, k0 = result
        n = len(x_smoother)
        # Hypotheses that converged onto the same trajectory are one: keep the
        # active one of such a group, else the cheapest.
        kept = distinct(hyps, d, cfg.minimum_separation_m,
                        sorted(range(len(hyps)), key=lambda i: (i != active, hyps[i].cost)))
        top = best(hyps, kept)
        floor = hyps[top].rank
        # hysteresis: switch only for a clear improvement, so near-ties do not flip-flop
        if top != active and floor < hyps[active].rank - cfg.switch_margin:
            self._reseed(hyps[top].x)
            self.rebuilds.append({"t_s": float(t_s), "error": "start-up hypothesis switch",
                                  "window_start_s": float(self.grid.t0_s), "cost": floor})
            active = top
        else:
            x = hyps[active].x
            # The active hypothesis re-solved on all data can leave the
            # smoother's track (a wrong start-up mode whose LM solve slides
            # onto the right one): the fixed-lag smoother, its past
            # marginalised, would not follow for seconds, so re-seed it.
            # (Compared with the smoother's estimates of the same data: those
            # of the re-check's snapshot, where the smoother held them.)
            if np.abs(x[k0:n, :d] - x_smoother[k0:n, :d]).max() > cfg.minimum_separation_m:
                self._reseed(x)
                self.rebuilds.append({"t_s": float(t_s), "error": "active hypothesis re-solved away",
                                      "window_start_s": float(self.grid.t0_s),
                                      "cost": hyps[active].cost})
        keep = within(hyps, cfg.hypothesis_delta, floor, among=kept, keep=(active,))
        self._hyps = [hyps[i] for i in keep]
        self._active = keep.index(active)
        if len(self._hyps) == 2 and self._hyps[1 - self._active].rank > \
                self._hyps[self._active].rank + cfg.hypothesis_delta:
            self._hyps = [self._hyps[self._active]]
            self._active = 0

    def _reseed(self, x_hyp):
        """Rebuild the smoother on hypothesis ``x_hyp`` at a cost that does not grow with the flight.

        ``x_hyp`` covers the states of the re-check's snapshot; the states
        added since are continued at constant velocity from it (the smoother
        corrects them with their Dopplers).  The new smoother holds the last
        ``reseed_span_s`` (at least the lag and a window) from state
        ``k_first``; everything before is summarised as the prior of state
        ``k_first``: its marginal covariance given the Dopplers whose windows
        end by then and the seed prior (:func:`~dtrack.backend.batch.marginal_covariances`
        at ``x_hyp``), as the smoother's own marginalisation would have left
        it.  The few Dopplers whose windows straddle ``k_first`` are left
        out, which only loses information.  A history shorter than the span
        is seeded whole, as at the start-up.
        """
        cfg, d = self.config, self.dim
        full = self._problem_of_rows()
        n = full.n_states
        self._ensure_x(n)
        x = np.full((n, 2 * d), np.nan)
        m = min(len(x_hyp), n)
        x[:m] = x_hyp[:m]
        x = coast_fill(x, self.grid.step_s, d)
        span = int(np.ceil(max(cfg.reseed_span_s, cfg.lag_s + cfg.window_s) / self.grid.step_s))
        k_first = max(0, n - span)
        self._x[:n] = x
        if k_first == 0:
            self._seed_smoother(full, x, first_state=0)
        else:
            seed_cov = np.diag(np.r_[np.full(d, cfg.seed_prior_position_std_m ** 2),
                                     np.full(d, cfg.seed_prior_velocity_std_mps ** 2)])
            past = full.select(full.layout.end_index <= k_first,
                               StateGrid(full.grid.t0_s, full.grid.step_s, k_first + 1))
            cov = marginal_covariances(past, x[:k_first + 1], priors=[(0, x[0], seed_cov)],
                                       states=[k_first])[0]
            self._seed_smoother(full.from_state(k_first).shifted(k_first), x, first_state=k_first,
                                prior=(x[k_first], cov))
        self._record_window()

    def _motion(self, k):
        # the links depend on the grid and the motion model only: the start-up's problem has both
        return self._head.motion_factor(k)

    def _factors_of(self, batch: MeasurementBatch):
        """The smoother's factors of one batch: its Dopplers stacked in one factor."""
        meas = DopplerMeasurements(np.full(len(batch.doppler_hz), batch.t_s), batch.receiver, batch.doppler_hz)
        return self._head.doppler_factors_of(meas, x=self._x if self.config.vertical_online else None,
                                             stacked=True)

    def _recover(self, batch: MeasurementBatch, exc: Exception):
        """Rebuild the smoother from a batch solve of the recent Dopplers."""
        t_end = batch.t_s
        span = max(self.config.lag_s, self.config.startup_s)
        t_rows = self._rows["t_s"]
        t_recent = float(t_rows[np.searchsorted(t_rows, t_end - span - 1e-9)])
        full = self._problem_of_rows()
        k_first = self._grid_index(t_recent - self.config.window_s / 2)
        n = full.n_states
        # states never estimated yet: constant velocity from the last good one
        x = self._coasted(n)
        sub = full.from_state(k_first)
        xs = x[k_first:n]
        prior_cov = np.diag(np.r_[np.full(self.dim, self.config.seed_prior_position_std_m ** 2),
                                  np.full(self.dim, self.config.seed_prior_velocity_std_mps ** 2)])
        sol = levenberg_marquardt(sub, xs, priors=[(0, xs[0], prior_cov)],
                                  max_iterations=self.config.max_iterations)
        x[k_first:n] = sol.x
        self._x[:n] = x[:n]
        self._seed_smoother(sub.shifted(k_first), x[:n], first_state=k_first, prior=(x[k_first], prior_cov))
        self._record_window()
        self.rebuilds.append({"t_s": float(t_end), "error": f"{type(exc).__name__}: {exc}",
                              "window_start_s": float(self.grid.t0_s + k_first * self.grid.step_s),
                              "cost": sol.cost})

    # ------------------------------------------------------------ finish

    def finish(self, smooth: bool = True):
        """Flush a short case's buffer and return the online result and the
        smoothed batch solution of the whole graph (:class:`~dtrack.backend.batch.BatchResult`)."""
        if self._startup is not None:
            self._advance_startup(0)
        elif self.init is None:
            if not self._buffer:
                raise InsufficientDataError("no Doppler measurements to track")
            # a case shorter than the start-up: the start-up solves what there is
            self._start(whole=True)
        while self._backlog:
            self._step_batch(self._backlog.popleft())
        if self.smoother is not None:
            self._record_window()
        full = self._problem_of_rows()
        n = full.n_states
        x = self._coasted(n)
        e = self.emitted
        alt = self.alternatives
        res = OnlineResult(e["t_s"].copy(), e["p"].copy(), e["v"].copy(),
                           e["cov"].copy(), e["latency_ms"].copy(),
                           self.startup_s, self.init, self.rebuilds, full, x,
                           first_causal_s=float(e["t_s"][0]),
                           steps={k: e[k].copy() for k in OnlineResult.STEP_COLUMNS},
                           hpl_m=causal_protection_levels(e["p"], e["cov_mode"], alt["row"], alt["weight"],
                                                          alt["p"]),
                           alternatives={"t_s": e["t_s"][alt["row"].astype(int)].copy(),
                                         "hypothesis": alt["hypothesis"].astype(int),
                                         "emitted": alt["emitted"].astype(int),
                                         "weight": alt["weight"].copy(), "p": alt["p"].copy()},
                           hypotheses=[replace(h) for h in self._hyps], hypothesis_best=self._active)
        smoothed = solve_batch(full, x, max_iterations=self.config.max_iterations) if smooth else None
        return res, smoothed

    def release(self):
        """Drop the stepping state once :meth:`finish` has handed its result out.

        The result holds its own copies (the emitted columns, the Dopplers'
        problem, the latest estimates); the smoother, the Dopplers' columns,
        the emitted columns, the hypotheses and the work in progress are only
        for stepping.  The final smoothing of a long flight then runs without
        them beside it (issue 15: at 30 minutes the emitted columns alone are
        6 MB, the Dopplers' 2.6 MB).  What is left: the log (``rebuilds``,
        ``tasks``, ``consistency``, ``dropped``), the span and the batches
        that waited (:meth:`take_backlog`).  The tracker cannot step after it.
        """
        self.smoother = None
        self._rows = self.emitted = self.alternatives = self._x = None
        self._head = None
        self._hyps, self._queued, self._pending_alternatives = [], [], []
        self._reinit_minima = None
        self._tasks, self._consistency, self._startup = {}, None, None


def causal_protection_levels(p_m, cov_mode_m2, alt_row, alt_weight, alt_p_m) -> np.ndarray:
    """``hpl_m`` of each emitted estimate: of its own mode alone, or of the
    mixture of the hypotheses live at its emission
    (:func:`~dtrack.backend.integrity.mixture_protection_level_m`).

    Parameters
    ----------
    p_m : ndarray (n, d)
        Emitted positions, m.
    cov_mode_m2 : ndarray (n, d, d)
        The followed hypothesis's covariance at each, m^2 (every mode's).
    alt_row, alt_weight, alt_p_m : ndarray (m,), (m,), (m, d)
        The live hypotheses per emission (row index, weight, position m).

    Returns
    -------
    ndarray (n,), m
    """
    n = len(p_m)
    rows = alt_row.astype(int)
    counts = np.bincount(rows, minlength=n) if len(rows) else np.zeros(n, dtype=int)
    k = max(1, int(counts.max()) if n else 1)
    offset = np.zeros((n, k))
    weight = np.zeros((n, k))
    weight[:, 0] = 1.0
    if len(rows):
        weight[counts > 0, 0] = 0.0
        slot = np.arange(len(rows)) - np.searchsorted(rows, rows)  # rows are appended in order
        offset[rows, slot] = np.linalg.norm((alt_p_m - p_m[rows])[:, :2], axis=1)
        weight[rows, slot] = alt_weight
    # a row's level is its own arithmetic: in chunks of rows, the temporaries
    # (each mode's directional variances) are a chunk's, not a long flight's
    # (113 MB for 36 000 estimates of two modes, the 30-minute flight's peak)
    out = np.empty(n)
    cov_mode = np.asarray(cov_mode_m2)
    for lo in range(0, n, _HPL_CHUNK):
        hi = min(lo + _HPL_CHUNK, n)
        cov = np.repeat(cov_mode[lo:hi, None, :2, :2], k, axis=1)
        out[lo:hi] = mixture_protection_level_m(cov, offset[lo:hi], weight[lo:hi])
    return out


#: Estimates whose protection levels are computed at a time (:func:`causal_protection_levels`).
_HPL_CHUNK = 2048


def coast_fill(x, step_s: float, dim: int) -> np.ndarray:
    """States ``x`` (n, 2 d) with the non-finite rows filled at constant velocity.

    A row after a good one continues it (``p + dt v``, same ``v``); rows
    before the first good one are back-propagated from it.  Raises
    :class:`~dtrack.errors.NumericalError` when no row is finite.
    """
    x = np.array(x, dtype=float)
    good = np.all(np.isfinite(x), axis=1)
    if good.all():
        return x
    if not good.any():
        raise NumericalError("no state of the track was ever estimated")
    first = int(np.argmax(good))
    for k in range(first - 1, -1, -1):
        x[k, :dim] = x[k + 1, :dim] - step_s * x[k + 1, dim:]
        x[k, dim:] = x[k + 1, dim:]
    for k in range(first + 1, len(x)):
        if not good[k]:
            x[k, :dim] = x[k - 1, :dim] + step_s * x[k - 1, dim:]
            x[k, dim:] = x[k - 1, dim:]
    return x


def _gtsam_reason(exc: Exception) -> str:
    """GTSAM's message, first line, without its advice paragraph."""
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def track_online(site: Site, batches: Iterable[MeasurementBatch], config: BackendConfig,
                 fail_hook=None, smooth: bool = True):
    """Run the online tracker over a stream of batches.

    Returns
    -------
    OnlineResult, BatchResult or None
    """
    tracker = OnlineTracker(site, config, fail_hook=fail_hook)
    for batch in batches:
        tracker.push(batch)
    return tracker.finish(smooth=smooth)
