"""The multi-target tracker: every detection in, a track per mover out, the drone chosen.

Where it sits: :mod:`dtrack.pipeline` calls :func:`track_detections` when a
case holds ``detections.csv`` (several echoes per receiver and instant,
contract 1.1); it returns a :class:`MultiResult` whose tracks become
``tracks.csv`` and whose primary (the drone) becomes ``track.csv``.

Method (batch; see ``docs/backend.md``, *Several movers*): hard
expectation-maximisation over a mixture model, i.e. max-mixture factors with
a null component.  Each mover is a chain of position/velocity states on the
factor graph of :mod:`dtrack.backend.graph`; every detection is explained by
one mover or by clutter.

1. **Joint association** (E-step, :func:`~dtrack.backend.association.assign_detections`):
   given every mover's trajectory, the Doppler it predicts at every
   receiver and instant (:func:`dtrack.geometry.window_mean_doppler_hz`),
   the MAP assignment of each receiver-instant's detections, with misses
   and false alarms.  Because a trajectory predicts all receivers at once,
   the decision is joint: an echo that is stronger at one receiver is not
   the drone's unless the drone's trajectory predicts it.
2. **Trajectories** (M-step): each mover's graph on the detections assigned
   to it, solved by Levenberg-Marquardt from its previous states
   (:func:`dtrack.backend.batch.solve_batch`); its span grows by at most
   ``extend_s`` per iteration (coasting beyond its last detection at
   constant velocity, with the predicted sigma growing) and its ends are
   trimmed to where it is detected (deletion).
3. **Birth**: per-receiver Doppler tracklets of the detections no mover
   explains (:func:`~dtrack.backend.association.doppler_tracklets`), one per
   receiver; the best-scored combinations are solved by the single-target
   batch tracker (:func:`dtrack.backend.tracker.run_batch`: global
   initialiser) on their overlap and confirmed by its chi-square test; of
   each confirmed candidate is grown over every receiver in the joint
   association (:meth:`MultiTracker.grow`) and the one with the largest gain
   of the association's log-likelihood is born (:meth:`MultiTracker.birth_gain`;
   ``birth_growth`` false: of those over the most receivers, the lowest cost
   per degree of freedom); the loop returns to 1.  Ids are given
   at birth and never reused.
4. **Height** (2-D sites): each mover is solved at the site's
   ``target_altitude_m`` and at ``ground_height_m``; the cost difference is
   a log-likelihood ratio, and the mover is tracked at the better one.  The
   primary target (the drone) is the mover with the strongest evidence for
   flying at the site's altitude; ``summary.json`` gives every mover's
   evidence (cost difference, speed, span).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from dataclasses import dataclass, field, replace

import numpy as np

from dtrack.backend.association import assign_detections, doppler_crossings, doppler_tracklets, pairing_cost
from dtrack.backend.batch import solve_batch
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import build_problem, check_observable
from dtrack.backend.initialiser import candidate_grid, chi_square_test, dead_reckon, search_region
from dtrack.backend.integrity import unresolved_margin
from dtrack.backend.noise import resolve_noise
from dtrack.backend.tracker import run_batch
from dtrack.config import check_params, documented, param
from dtrack.errors import DtrackError, InsufficientDataError
from dtrack.geometry import lift_planar, window_mean_doppler_hz
from dtrack.io.site import Site
from dtrack.types import Detections, DopplerMeasurements, Track, Tracks


#: Altitudes about the site's ``target_altitude_m`` at which flying movers are solved to tell
#: which one flies there (:meth:`MultiTracker.airborne_evidence`), m.
ALTITUDE_OFFSETS_M = (-3.0, -1.5, 1.5, 3.0)

#: Two echoes of one scan closer than this many noise sigmas can be taken for each other:
#: where two movers' predicted Dopplers come that close, the crossing test tries the swap.
CONFUSION_SIGMA = 3.0


@documented
@dataclass(frozen=True)
class MultiConfig:
    """Parameters of the multi-target tracker (module doc)."""

    detection_probability: float = param(0.9, "Chance that a mover's echo is detected at one receiver and "
                                         "instant (the association's miss cost).", unit="1", gt=0, lt=1)
    clutter_density_per_hz: float | None = param(None, "False alarms per Hz, per receiver and instant; auto "
                                                 "(not given): the detections no mover explains over the "
                                                 "Doppler span they cover.", unit="1/Hz", gt=0)
    gate_sigma: float = param(5.0, "A detection farther than this many sigmas from a mover's prediction is "
                              "never that mover's.", unit="sigma", gt=0)
    extend_s: float = param(2.0, "How far beyond its span a mover may claim detections per iteration "
                            "(coasting at constant velocity).", unit="s", gt=0)
    coast_sigma_growth_s: float = param(1.0, "Beyond its span a mover's predicted Doppler sigma grows as "
                                        "noise_hz * sqrt(1 + (dt / this)^2).", unit="s", gt=0)
    max_iterations: int = param(30, "Association / trajectory iterations after each birth.", unit="count", ge=1)
    birth_horizon_s: float = param(5.0, "Shortest overlap of the tracklets of a birth proposal.", unit="s",
                                   gt=0)
    birth_short_horizon_s: float = param(2.5, "When no proposal overlapping birth_horizon_s is born, proposals "
                                         "overlapping this long are tried (their growth over every receiver "
                                         "checks them; MultiTracker.birth).", unit="s", gt=0)
    birth_max_s: float = param(12.0, "A proposal is scored and solved on at most this much of its overlap "
                               "(a short span is ambiguous: mirror trajectories).", unit="s", gt=0)
    birth_solves: int = param(2, "Best-scored proposals of each size (receivers) solved by the batch tracker "
                              "per birth.", unit="count", ge=1)
    birth_margin_m: float = param(40.0, "Births are searched over the receivers' box grown by this (movers on "
                                  "roads beside the site).", unit="m", ge=0)
    birth_init_keep: int = param(3, "Initialiser candidates refined per birth proposal (init_keep of a birth).",
                                 unit="count", ge=1)
    birth_grid_m: float = param(4.0, "Grid spacing of the birth test's dead reckoning.", unit="m", gt=0)
    birth_score_max: float = param(3.0, "Proposals whose dead-reckoning score per degree of freedom exceeds "
                                   "this are not solved (one mover scores about 1; a mixed one tens).",
                                   unit="1", gt=0)
    birth_growth: bool = param(True, "Grow each birth candidate over every receiver in the joint association "
                               "and bear the one with the largest log-likelihood gain, trying shorter "
                               "proposals when none is born (MultiTracker.grow, birth_gain); false: the "
                               "proposal over the most receivers with the lowest cost per degree of freedom.")
    birth_grow_rounds: int = param(4, "Rounds in which a birth candidate joins the joint association and is "
                                   "solved on the detections it wins, at every receiver, before the "
                                   "candidates are compared (MultiTracker.grow).", unit="count", ge=1)
    birth_tracklets: int = param(5, "Longest tracklets per receiver combined into birth proposals.",
                                 unit="count", ge=1)
    max_births: int = param(8, "Most movers born in one run.", unit="count", ge=1)
    tracklet_min_s: float = param(1.0, "Shortest per-receiver tracklet proposed for a birth.", unit="s", gt=0)
    tracklet_meet_sigma: float | None = param(None, "A birth's per-receiver tracklet is cut where another echo "
                                              "of that receiver is within this many sigmas of its own "
                                              "(sigma = sqrt(2) noise_hz; association.split_at_meetings; "
                                              "3 was measured, docs/backend.md); none (not given): not cut, "
                                              "the linker as before.", unit="sigma", gt=0)
    min_track_s: float = param(3.0, "A mover followed for less than this is deleted.", unit="s", gt=0)
    end_occupancy: float = param(0.4, "A mover's ends are trimmed to where, over one second, at least this "
                                 "share of its receiver-instants hold one of its detections.", unit="1",
                                 gt=0, le=1)
    primary_min_llr: float = param(3.0, "The drone is decided when its log-likelihood ratio air vs ground "
                                   "exceeds this and the next mover's by this (else summary.json says it "
                                   "is not: trustworthy false).", unit="cost (half chi-square)", gt=0)
    crossing_rounds: int = param(3, "Rounds of the crossing test: where the drone's Dopplers meet another "
                                 "mover's, the association with their tails swapped is solved; a cheaper one "
                                 "is taken and the test runs again, at most this often.", unit="count", ge=0)
    ground_height_m: float = param(1.0, "Height of a ground mover's echo (walker, car), for the height test "
                                   "of 2-D sites.", unit="m")

    def __post_init__(self):
        check_params(self, "multi")


@dataclass
class Mover:
    """One followed mover: its id, height hypothesis, detections and solved trajectory."""

    target: int
    altitude_m: float | None
    rows: np.ndarray
    t_s: np.ndarray            # state grid, s
    x: np.ndarray              # (n, 2 d) states
    cost: float = np.nan
    covariance: np.ndarray | None = None
    test: object = None
    evidence: dict = field(default_factory=dict)


@dataclass
class MultiResult:
    """What the multi-target tracker produced.

    Attributes
    ----------
    tracks : Tracks
        Every mover, by target id; ``primary`` the drone's id (None: no mover).
    owner : ndarray of int, shape (n_detections,)
        The target of each detection, -1 for a false alarm.
    movers : list of Mover
    info : dict
        For summary.json: per-target evidence, the primary's reason, births, timings.
    """

    tracks: Tracks
    owner: np.ndarray
    movers: list
    info: dict

    def trust(self, config: BackendConfig) -> tuple[bool, list[str]]:
        """``trustworthy`` and ``why`` of a multi-target run's summary.json: whether the
        tracker stands behind the drone's track (``track.csv``), and if not, the reasons.

        Not trustworthy: no mover was followed; the drone's track fails its
        chi-square test; the height evidence does not single out the drone
        (``primary_decided``); the drone's detections tracked alone by the
        single-target tracker raise a doubt (``primary_integrity``,
        :meth:`MultiTracker.integrity`); another association of the drone's
        detections where its Dopplers cross another mover's is not clearly
        worse (``primary_crossings``, :meth:`MultiTracker.resolve_crossings`);
        for a second or more at one of its ends the drone's track rests on
        fewer receivers than one redundant Doppler needs (``primary_unchecked``,
        :func:`unchecked_spans`); the drone's track is explained better at another altitude than
        the site's (``primary_altitude``, :meth:`MultiTracker.primary_altitude_doubts`); another
        mover is not ruled out as the drone by the margin ``ln(1/risk)``
        (``primary_alternatives``, :meth:`MultiTracker.drone_alternatives`); the track
        spans fewer than ``config.min_trust_span_s`` seconds.
        """
        info = self.info
        if self.tracks.primary is None:
            return False, ["no mover was followed"]
        target = next(t for t in info["targets"] if t["target"] == self.tracks.primary)
        why = []
        if not target["chi_square_passed"]:
            why.append(f"the drone's track (target {self.tracks.primary}) fails its chi-square test")
        if not info.get("primary_decided", True):
            why.append("which mover is the drone is not decided by the data: the height evidence (log-likelihood "
                       "ratio air vs ground) does not single one out by the required margin")
        why.extend(f"the drone's detections tracked alone by the single-target tracker: {w}"
                   for w in info.get("primary_integrity", []))
        why.extend(info.get("primary_crossings", []))
        why.extend(info.get("primary_unchecked", []))
        why.extend(info.get("primary_altitude", []))
        why.extend(info.get("primary_alternatives", []))
        span = target["t_last_s"] - target["t_first_s"]
        if span < config.min_trust_span_s:
            why.append(f"too short a track: {span:.1f} s, fewer than {config.min_trust_span_s:g} s")
        return not why, why


def _site_at(site: Site, altitude_m):
    return site if altitude_m is None else replace(site, target_altitude_m=float(altitude_m))


def _states_at(t_grid, x, t_s):
    """States at times ``t_s`` from states ``x`` on ``t_grid``: the nearest earlier state moved at
    its velocity (constant-velocity extrapolation beyond both ends)."""
    d = x.shape[1] // 2
    k = np.clip(np.searchsorted(t_grid, t_s, side="right") - 1, 0, len(t_grid) - 1)
    dt = (t_s - t_grid[k])[:, None]
    p = x[k, :d] + dt * x[k, d:]
    return np.hstack([p, x[k, d:]])


def predict_dopplers(site: Site, mover: Mover, t_s, receiver_index, window_s: float) -> np.ndarray:
    """The window-mean Doppler that ``mover`` predicts at instants ``t_s`` and receivers, Hz."""
    d = mover.x.shape[1] // 2
    a = _states_at(mover.t_s, mover.x, t_s - window_s / 2)[:, :d]
    b = _states_at(mover.t_s, mover.x, t_s + window_s / 2)[:, :d]
    if d == 2:
        a, b = lift_planar(a, mover.altitude_m), lift_planar(b, mover.altitude_m)
    arr = site.receiver_arrays()
    i = np.asarray(receiver_index, dtype=int)
    if window_s > 0:
        return window_mean_doppler_hz(a, b, arr.illuminator_m[i], arr.receiver_m[i], arr.wavelength_m[i],
                                      window_s)
    from dtrack.geometry import bistatic_doppler_hz
    v = _states_at(mover.t_s, mover.x, t_s)[:, d:]
    v = np.hstack([v, np.zeros((len(v), 1))]) if d == 2 else v
    return bistatic_doppler_hz(a, v, arr.illuminator_m[i], arr.receiver_m[i], arr.wavelength_m[i])


class MultiTracker:
    """Batch multi-target tracking of one case's detections (module doc).

    Parameters
    ----------
    site : Site
    detections : Detections
    config : BackendConfig
        The single-target parameters (noise, motion, robust loss, initialiser).
    multi : MultiConfig
    """

    def __init__(self, site: Site, detections: Detections, config: BackendConfig,
                 multi: MultiConfig = MultiConfig()):
        self.site = site
        self.det = detections
        self.config = resolve_noise(config.validate(), capture=False)
        self.multi = multi
        self.dim = check_observable(site)
        self.rx_index = np.array([site.receiver_index(r) for r in detections.receiver], dtype=int)
        self.movers: list[Mover] = []
        self.owner = np.full(len(detections), -1, dtype=int)
        self.next_id = 0
        self.tried = set()
        self.scores = {}
        self.births = []
        self.crossing_swaps = []
        self.crossing_doubts = []
        self.step_s = self.config.step_s or _data_step(detections.t_s)
        self.n_instants = len(np.unique(np.round(detections.t_s, 6)))
        f = np.abs(detections.doppler_hz)
        self.span_hz = 2.0 * float(max(f.max() if len(f) else 1.0, 1.0))

    # ------------------------------------------------------------- pieces
    def clutter_density(self) -> float:
        if self.multi.clutter_density_per_hz is not None:
            return self.multi.clutter_density_per_hz
        free = int((self.owner < 0).sum())
        n_scans = max(self.n_instants * len(self.site.receivers), 1)
        # at least one false alarm over the whole span: never an infinite cost
        return max(free, 1) / n_scans / self.span_hz

    def measurements(self, rows) -> DopplerMeasurements:
        d = self.det
        return DopplerMeasurements(d.t_s[rows], d.receiver[rows], d.doppler_hz[rows])

    def solve(self, mover: Mover, rows, covariances=False) -> Mover | None:
        """The mover's trajectory on ``rows`` from its previous states (None: too little left)."""
        rows = np.asarray(rows, dtype=int)
        if len(rows) < 2 * (self.dim + 1):
            return None
        meas = self.measurements(rows)
        site = _site_at(self.site, mover.altitude_m)
        try:
            problem = build_problem(site, meas, self.config, step_s=self.step_s)
        except DtrackError:
            return None
        x0 = _states_at(mover.t_s, mover.x, problem.grid.t_s)
        res = solve_batch(problem, x0, max_iterations=self.config.max_iterations, covariances=covariances)
        out = replace(mover, rows=np.sort(rows), t_s=problem.grid.t_s.copy(), x=res.solution.x,
                      cost=res.solution.cost, covariance=res.covariance,
                      test=chi_square_test(problem, res.solution.cost, self.config.chi2_confidence))
        return out

    def associate(self) -> np.ndarray:
        """E-step: the joint MAP assignment given every mover (module doc)."""
        d, m = self.det, self.multi
        n = len(d)
        pred = np.full((len(self.movers), n), np.nan)
        sigma = np.full((len(self.movers), n), np.inf)
        for j, mv in enumerate(self.movers):
            lo, hi = mv.t_s[0] - m.extend_s, mv.t_s[-1] + m.extend_s
            sel = np.flatnonzero((d.t_s >= lo) & (d.t_s <= hi))
            pred[j, sel] = predict_dopplers(self.site, mv, d.t_s[sel], self.rx_index[sel], self.config.window_s)
            # half a window inside the grid is measured; beyond it the mover coasts
            out = np.maximum(np.maximum(mv.t_s[0] - d.t_s[sel], d.t_s[sel] - mv.t_s[-1]), 0.0)
            sigma[j, sel] = self.config.noise_hz * np.sqrt(1.0 + (out / m.coast_sigma_growth_s) ** 2)
        return assign_detections(d, pred, sigma, detection_probability=m.detection_probability,
                                 clutter_density_per_hz=self.clutter_density(), gate_sigma=m.gate_sigma)

    def trim(self, rows) -> np.ndarray:
        """The rows between the first and the last second in which the mover is detected
        at ``end_occupancy`` of its receiver-instants (deletion at the ends)."""
        if len(rows) == 0:
            return rows
        t = np.round(self.det.t_s[rows] / self.step_s).astype(int)
        t0 = t.min()
        counts = np.bincount(t - t0)
        w = max(int(round(1.0 / self.step_s)), 1)
        need = self.multi.end_occupancy * w * len(self.site.receivers)
        window = np.convolve(counts, np.ones(w), mode="full")[w - 1:]     # counts in [k, k + w)
        good = np.flatnonzero(window >= need)
        if good.size == 0:
            return rows[:0]
        first, last = good[0], good[-1] + w - 1
        keep = (t - t0 >= first) & (t - t0 <= last)
        return rows[keep]

    def split_at_gaps(self, rows) -> np.ndarray:
        """The longest run of ``rows`` without a gap longer than ``max_gap_s``."""
        if len(rows) < 2:
            return rows
        rows = rows[np.argsort(self.det.t_s[rows], kind="stable")]
        t = self.det.t_s[rows]
        brk = np.flatnonzero(np.diff(t) > self.config.max_gap_s) + 1
        if brk.size == 0:
            return rows
        parts = np.split(rows, brk)
        return max(parts, key=len)

    def iterate(self):
        """E- and M-steps until the assignment stops changing."""
        for _ in range(self.multi.max_iterations):
            owner = self.associate()
            changed = not np.array_equal(owner, self.owner)
            self.owner = owner
            kept = []
            for j, mv in enumerate(self.movers):
                rows = self.split_at_gaps(self.trim(np.flatnonzero(owner == j)))
                if np.array_equal(np.sort(rows), mv.rows) and np.isfinite(mv.cost):
                    kept.append(mv)        # its detections did not change: nor does its solution
                    continue
                new = self.solve(mv, rows)
                span = (new.t_s[-1] - new.t_s[0]) if new is not None else 0.0
                if new is None or span < self.multi.min_track_s:
                    changed = True
                    continue
                kept.append(new)
            if len(kept) != len(self.movers):
                changed = True
            self.movers = kept
            if not changed:
                break
        self.owner = self.associate()

    # -------------------------------------------------------------- birth
    def propose_births(self, horizon_s: float | None = None):
        """Combinations of one tracklet per receiver among the unexplained detections whose
        tracklets overlap for ``horizon_s`` (default ``birth_horizon_s``) or more."""
        d, m = self.det, self.multi
        free = np.flatnonzero(self.owner < 0)
        per_rx = []
        for rid in self.site.receiver_ids:
            rows = free[d.receiver[free] == rid]
            tls = doppler_tracklets(d, rows, rid, noise_hz=self.config.noise_hz,
                                    min_hits=int(round(m.tracklet_min_s / self.step_s)),
                                    meet_sigma=m.tracklet_meet_sigma,
                                    context_rows=np.flatnonzero(d.receiver == rid))
            per_rx.append(tls[:m.birth_tracklets])
        need = self.dim + 1
        n_rx = len(per_rx)
        options = [tls + ([None] if n_rx > need else []) for tls in per_rx]
        for combo in itertools.product(*options):
            chosen = [c for c in combo if c is not None]
            if len(chosen) < need:
                continue
            a = max(c.t_first_s for c in chosen)
            b = min(c.t_last_s for c in chosen)
            if b - a < (m.birth_horizon_s if horizon_s is None else horizon_s):
                continue
            key = tuple(sorted((c.receiver, int(c.rows[0])) for c in chosen))
            if key in self.tried:
                continue
            yield key, chosen, (a, min(b, a + m.birth_max_s))

    def birth_rows(self, chosen, span):
        """The combination's detections on its overlap ``span`` = (first, last), s."""
        rows = np.concatenate([c.rows for c in chosen])
        t = self.det.t_s[rows]
        return np.sort(rows[(t >= span[0] - 1e-9) & (t <= span[1] + 1e-9)])

    def birth_score(self, chosen, span) -> float:
        """Dead-reckoning score of the combination on its overlap, per degree of
        freedom (the initialiser's first stage, :func:`~dtrack.backend.initialiser.dead_reckon`,
        over a coarse grid of the site's region, refined about its best points:
        :func:`refined_dead_reckoning_score`): about 1 when one mover explains every tracklet."""
        rows = self.birth_rows(chosen, span)
        try:
            problem = build_problem(self.site, self.measurements(rows), self.config, step_s=self.step_s)
        except DtrackError:
            return np.inf
        lo, hi = search_region(self.site, self.dim, self.multi.birth_margin_m)
        score = refined_dead_reckoning_score(problem, candidate_grid(lo, hi, self.multi.birth_grid_m),
                                             self.multi.birth_grid_m)
        # per instant: its Dopplers less the velocity's components
        n_inst = len(np.unique(np.round(problem.t_s, 6)))
        dof = max(len(rows) - self.dim * n_inst, 1)
        return score / dof

    def altitudes(self):
        """The height hypotheses of a 2-D site: the target altitude, then the ground."""
        if self.dim == 3:
            return [None]
        return [float(self.site.target_altitude_m), float(self.multi.ground_height_m)]

    def birth(self) -> bool:
        """Bear the best proposal that passes (module doc, 3); False when none is left.

        Proposals whose tracklets overlap for ``birth_horizon_s`` first; when
        none of them is born, those overlapping for ``birth_short_horizon_s``
        (a mover's tracklets break where its Doppler crosses the blind band or
        another mover's curve, at each receiver elsewhere: issue 10,
        walker-car seed 100, the drone's tracklets at four receivers never
        overlapped 5 s, and the drone was never born).  A short proposal is
        more often a mirror or a mixture, which its growth over every
        receiver exposes (:meth:`grow`).
        """
        if not self.multi.birth_growth:
            return self.birth_at(self.multi.birth_horizon_s)
        return any(self.birth_at(h) for h in (self.multi.birth_horizon_s, self.multi.birth_short_horizon_s)
                   if h <= self.multi.birth_horizon_s)

    def birth_at(self, horizon_s: float) -> bool:
        """:meth:`birth` from the proposals overlapping for ``horizon_s`` or more.

        Every proposal is scored by dead reckoning (cheap); the best ones of
        each size are solved over their overlap by the single-target batch
        tracker at each height hypothesis, confirmed (its chi-square test, few
        outliers) and grown over every receiver (:meth:`grow`); the grown
        candidate with the largest :meth:`birth_gain` is born.  Without
        ``birth_growth``: the proposals over the most receivers first, none
        grown, the lowest cost per degree of freedom.
        """
        if not self.multi.birth_growth:
            return self.birth_by_cost(horizon_s)
        scored = []
        for key, chosen, a in self.propose_births(horizon_s):
            if key not in self.scores:
                self.scores[key] = self.birth_score(chosen, a)
            if self.scores[key] <= self.multi.birth_score_max:
                scored.append((self.scores[key], key, chosen, a))
        best = None
        alts = self.altitudes()
        cfg = replace(self.config, init_keep=self.multi.birth_init_keep, init_margin_m=self.multi.birth_margin_m)
        # the best-scored proposals of each size: a proposal over more receivers is checked by
        # more redundant Dopplers, but what decides is the support after growing (below)
        sizes = sorted({len(c) for _, _, c, _ in scored}, reverse=True)
        ordered = []
        for size in sizes:
            same = sorted((x for x in scored if len(x[2]) == size), key=lambda s: s[0])
            ordered += same[:self.multi.birth_solves]
        for score, key, chosen, a in ordered:
            self.tried.add(key)
            rows = self.birth_rows(chosen, a)
            try:
                res = run_batch(_site_at(self.site, alts[0]), self.measurements(rows), cfg, step_s=self.step_s)
            except DtrackError:
                continue
            # confirmation: the single-target tracker stands behind it (its chi-square
            # test, few Dopplers rejected as outliers)
            n = res.n_measurements + res.rejected
            if not (res.test.passed and res.rejected <= self.config.max_rejected_fraction * n):
                continue
            mover = Mover(-1, alts[0], np.sort(rows), res.problem.grid.t_s.copy(), res.solution.x,
                          res.solution.cost, test=res.test)
            # the other height hypothesis from this solution (ground movers)
            mover = self.best_height(mover, rows, alts)
            # grown at that height; on three receivers a ground mover may fit at the site's
            # altitude and then fail on all of them: grown at the other height then
            grown = None
            for alt in [mover.altitude_m] + [h for h in alts if h != mover.altitude_m]:
                start = mover if alt == mover.altitude_m else self.solve(replace(mover, altitude_m=alt), rows)
                grown = self.grow(start) if start is not None else None
                if grown is not None:
                    break
            if grown is None:
                continue
            mover, support = grown
            gain = self.birth_gain(mover)
            if best is None or gain > best[0]:
                best = (gain, mover, chosen, score, support)
        if best is None:
            return False
        gain, mover, chosen, score, support = best
        per_dof = mover.test.statistic / max(mover.test.dof, 1)
        mover.target = self.next_id
        alt = mover.altitude_m
        self.next_id += 1
        self.births.append({"target": mover.target, "receivers": [c.receiver for c in chosen],
                            "confirmed_at": support, "log_likelihood_gain": float(gain),
                            "t_first_s": float(mover.t_s[0]), "t_last_s": float(mover.t_s[-1]),
                            "score_per_dof": float(score), "cost_per_dof": float(per_dof), "altitude_m": alt})
        self.movers.append(mover)
        return True

    def birth_by_cost(self, horizon_s: float) -> bool:
        """:meth:`birth_at` without growth: of the best-scored proposals over the most
        receivers (then of the others), the confirmed one with the lowest cost per degree of
        freedom (a mixed proposal may pass its test, but one mover explains its own echoes
        better)."""
        scored = []
        for key, chosen, a in self.propose_births(horizon_s):
            if key not in self.scores:
                self.scores[key] = self.birth_score(chosen, a)
            if self.scores[key] <= self.multi.birth_score_max:
                scored.append((self.scores[key], key, chosen, a))
        best = None
        alts = self.altitudes()
        cfg = replace(self.config, init_keep=self.multi.birth_init_keep, init_margin_m=self.multi.birth_margin_m)
        # more receivers first: a proposal that mixes movers can pass its test on
        # three receivers (2-D: one redundant Doppler per instant), much less on four
        sizes = sorted({len(c) for _, _, c, _ in scored}, reverse=True)
        group = [x for x in scored if sizes and len(x[2]) == sizes[0]]
        rest = [x for x in scored if not sizes or len(x[2]) != sizes[0]]
        ordered = sorted(group, key=lambda s: s[0])[:self.multi.birth_solves]
        ordered += sorted(rest, key=lambda s: s[0])[:self.multi.birth_solves]
        for score, key, chosen, a in ordered:
            if best is not None and len(chosen) < len(best[2]):
                break
            self.tried.add(key)
            rows = self.birth_rows(chosen, a)
            try:
                res = run_batch(_site_at(self.site, alts[0]), self.measurements(rows), cfg, step_s=self.step_s)
            except DtrackError:
                continue
            n = res.n_measurements + res.rejected
            if not (res.test.passed and res.rejected <= self.config.max_rejected_fraction * n):
                continue
            mover = Mover(-1, alts[0], np.sort(rows), res.problem.grid.t_s.copy(), res.solution.x,
                          res.solution.cost, test=res.test)
            mover = self.best_height(mover, rows, alts)
            per_dof = mover.test.statistic / max(mover.test.dof, 1)
            if best is None or per_dof < best[0]:
                best = (per_dof, mover, chosen, score)
        if best is None:
            return False
        per_dof, mover, chosen, score = best
        mover.target = self.next_id
        self.next_id += 1
        self.births.append({"target": mover.target, "receivers": [c.receiver for c in chosen],
                            "t_first_s": float(mover.t_s[0]), "t_last_s": float(mover.t_s[-1]),
                            "score_per_dof": float(score), "cost_per_dof": float(per_dof),
                            "altitude_m": mover.altitude_m})
        self.movers.append(mover)
        return True

    def best_height(self, mover: Mover, rows, alts) -> Mover:
        """``mover`` solved on ``rows`` at each height hypothesis ``alts`` from its states; the cheapest."""
        for alt in alts:
            if alt == mover.altitude_m:
                continue
            other = self.solve(replace(mover, altitude_m=alt), rows)
            if other is not None and other.cost < mover.cost:
                mover = other
        return mover

    def support(self, rows, t_first_s: float, t_last_s: float) -> list[str]:
        """The receivers at which ``rows`` hold a detection at ``end_occupancy`` of the
        instants of ``[t_first_s, t_last_s]`` or more: where a mover is confirmed."""
        n = max(int(round((t_last_s - t_first_s) / self.step_s)) + 1, 1)
        out = []
        for rid in self.site.receiver_ids:
            sel = rows[self.det.receiver[rows] == rid]
            hits = len(np.unique(np.round(self.det.t_s[sel] / self.step_s)))
            if hits >= self.multi.end_occupancy * n:
                out.append(rid)
        return out

    def birth_gain(self, mover: Mover) -> float:
        r"""How much a birth candidate raises the association's log-likelihood (cost units).

        Against "no such mover", each scan (receiver and instant) of the
        candidate's span that holds one of its detections gains
        ``log(P_D N(r; s) / lambda_c)``, each one without loses
        ``-log(1 - P_D)`` (it was missed there):

        .. math::

            G = -\sum_{j} c_j + N_{scans} \log(1 - P_D),

        with ``c_j`` the pairing cost of :func:`~dtrack.backend.association.pairing_cost`
        at the detection's residual (the E-step's own terms) and ``N_scans``
        the candidate's instants times the receivers.  A candidate of one
        mover is detected at about ``P_D`` of its scans at every receiver; one
        that mixes movers fits some receivers' echoes worse and misses more
        (issue 10, walker-car seed 100: drone and walker echoes, two
        receivers each, explained by one trajectory at four receivers within
        the noise, with fewer detections than the drone's own candidate).
        The birth is the candidate with the largest gain: the greedy MAP step.
        """
        rows = mover.rows
        pred = predict_dopplers(self.site, mover, self.det.t_s[rows], self.rx_index[rows], self.config.window_s)
        m = self.multi
        c = pairing_cost(self.det.doppler_hz[rows] - pred, self.config.noise_hz, m.detection_probability,
                         self.clutter_density())
        n_scans = (int(round((mover.t_s[-1] - mover.t_s[0]) / self.step_s)) + 1) * len(self.site.receivers)
        return float(-c.sum() + n_scans * np.log1p(-m.detection_probability))

    def grow(self, mover: Mover) -> tuple[Mover, list[str]] | None:
        """A birth candidate's own detections at every receiver, and the receivers that confirm it.

        The candidate was solved on one tracklet per receiver, and three
        receivers' Dopplers of different movers are explained by some
        trajectory over seconds (2-D: one redundant Doppler per instant; the
        docs' table *What the data can and cannot decide*).  Its trajectory
        also predicts the Doppler at the receivers whose tracklet it did not
        take, and at those a candidate of one mover finds that mover's echoes
        where a mixed one finds none (issue 10, walker-car seed 100: the
        drone's echoes at two receivers and the walker's at two more, born
        together on three of the four receivers, held both movers in one
        track to the end).  So the candidate joins the joint association
        (:meth:`associate`, with every mover already followed: it competes for
        the echoes), is solved on the detections it wins, trimmed at its ends
        (:meth:`trim`), for at most ``birth_grow_rounds`` rounds; it is then
        confirmed at the receivers :meth:`support` names.

        Returns
        -------
        (mover, receivers) or None
            None: too little left, or the grown candidate fails its chi-square test.
        """
        for _ in range(self.multi.birth_grow_rounds):
            self.movers.append(mover)
            try:
                owner = self.associate()
            finally:
                self.movers.pop()
            # within its span only: beyond it the candidate coasts, its gate widens, and the
            # echoes of a mover not yet born are taken (walker-car seed 101: the drone's
            # candidate, pure on three receivers, took 250 of the walker's echoes)
            t = self.det.t_s
            rows = np.flatnonzero((owner == len(self.movers)) & (t >= mover.t_s[0] - 1e-9)
                                  & (t <= mover.t_s[-1] + 1e-9))
            rows = self.split_at_gaps(self.trim(rows))
            if np.array_equal(np.sort(rows), mover.rows):
                break
            new = self.solve(mover, rows)
            if new is None or new.t_s[-1] - new.t_s[0] < self.multi.min_track_s:
                return None
            mover = new
        if not mover.test.passed:
            return None
        return mover, self.support(mover.rows, mover.t_s[0], mover.t_s[-1])

    def global_resolve(self):
        """Each mover's detections solved afresh by the single-target batch tracker (global
        initialiser, every minimum continued): a mover born on a few seconds may sit in a
        mirror minimum tens of metres away that its own detections, over its whole span,
        reject.  The new solution is kept when its cost on the same detections is lower by 1."""
        cfg = replace(self.config, init_margin_m=self.multi.birth_margin_m)
        out = []
        for j, mv in enumerate(self.movers):
            rows = np.flatnonzero(self.owner == j)
            current = self.solve(mv, rows)
            best = current if current is not None else mv
            for alt in self.altitudes():
                try:
                    res = run_batch(_site_at(self.site, alt), self.measurements(rows), cfg, step_s=self.step_s)
                except DtrackError:
                    continue
                fresh = self.solve(replace(mv, altitude_m=alt, t_s=res.problem.grid.t_s.copy(),
                                           x=res.solution.x), rows)
                if fresh is not None and fresh.cost < best.cost - 1.0:
                    best = fresh
            out.append(best)
        self.movers = out

    # ------------------------------------------------------------ height
    def height_evidence(self):
        """Re-solve each mover at the other height hypothesis; keep the better (module doc, 4)."""
        alts = self.altitudes()
        out = []
        for j, mv in enumerate(self.movers):
            rows = np.flatnonzero(self.owner == j)
            costs = {}
            sols = {}
            for alt in alts:
                trial = self.solve(replace(mv, altitude_m=alt), rows, covariances=False)
                if trial is not None:
                    costs[alt], sols[alt] = trial.cost, trial
            if not sols:
                out.append(mv)
                continue
            chosen = min(sols, key=lambda a: costs[a])
            new = sols[chosen]
            if self.dim == 2 and len(costs) == 2:
                delta = costs[alts[1]] - costs[alts[0]]   # > 0: the site's altitude explains it better
            else:
                delta = None
            new.evidence = {"cost_at_site_altitude": costs.get(alts[0]),
                            "cost_at_ground": costs.get(alts[1]) if len(alts) > 1 else None,
                            "log_likelihood_ratio_air_vs_ground": delta}
            out.append(new)
        self.movers = out

    def airborne_evidence(self):
        """Which of several flying movers flies at the site's altitude (2-D sites).

        A mover whose log-likelihood ratio air vs ground exceeds
        ``primary_min_llr`` flies; with two or more such movers that ratio
        does not say which one is the drone (both are in the air, and the
        ratio's size depends on each one's geometry).  Each is solved at the
        site's altitude ``h0`` and at ``h0 +- 1.5`` and ``h0 +- 3`` m; its
        *altitude deficit* ``c(h0) - min_h c(h)`` (>= 0, cost units) is small
        for the mover that flies at ``h0`` and grows with its distance from
        it.  :func:`choose_primary` then takes the smallest deficit and
        :func:`primary_decided` asks the others' to exceed it by
        ``primary_min_llr``.
        """
        if self.dim != 2:
            return
        h0 = float(self.site.target_altitude_m)
        fly = [j for j, m in enumerate(self.movers)
               if (m.evidence.get("log_likelihood_ratio_air_vs_ground") or 0.0) > self.multi.primary_min_llr]
        if len(fly) < 2:
            return
        for j in fly:
            deficit = self.altitude_deficit(j)
            if deficit is not None:
                self.movers[j].evidence = {**self.movers[j].evidence, **deficit}

    def altitude_deficit(self, j: int, ground: bool = False, at_least: float | None = None) -> dict | None:
        """Mover ``j``'s altitude deficit ``c(h0) - min_h c(h)`` over ``h = h0`` and
        ``h0 +`` :data:`ALTITUDE_OFFSETS_M` (and the ground, ``ground_height_m``, when ``ground``;
        2-D sites; cost units, >= 0), the altitude of that minimum, and the reduced chi-square of
        the solution at ``h0`` (None: it cannot be solved there).

        The site says the drone flies at ``h0``: for the drone's track
        ``2 deficit`` is about chi-square with one degree of freedom (the
        altitude is one more parameter), while a track of a mover at another
        altitude, or of echoes of several, is explained better elsewhere.

        ``at_least`` (with ``ground``): when ``c(h0) - c(ground)``, divided by
        the reduced chi-square where that exceeds 1, is already above it, the
        other heights are not solved (the deficit can only be larger); the
        result then has ``lower_bound`` true.
        """
        h0 = float(self.site.target_altitude_m)
        mv, rows = self.movers[j], np.flatnonzero(self.owner == j)
        at_h0 = self.solve(replace(mv, altitude_m=h0), rows)
        if at_h0 is None:
            return None
        s2 = float(at_h0.test.statistic / max(at_h0.test.dof, 1))
        costs = {h0: at_h0.cost}
        h_ground = float(self.multi.ground_height_m)
        heights = ([h_ground] if ground else []) + [h0 + dh for dh in ALTITUDE_OFFSETS_M]
        for h in heights:
            trial = self.solve(replace(at_h0, altitude_m=h), rows)
            if trial is not None:
                costs[h] = min(trial.cost, costs.get(h, np.inf))
            if (at_least is not None and h == h_ground and h_ground in costs
                    and (costs[h0] - costs[h_ground]) / max(s2, 1.0) > at_least):
                return {"altitude_deficit": float(costs[h0] - costs[h_ground]), "best_altitude_m": h_ground,
                        "reduced_chi_square_at_site_altitude": s2, "lower_bound": True}
        best_h = min(costs, key=costs.get)
        return {"altitude_deficit": float(costs[h0] - costs[best_h]), "best_altitude_m": float(best_h),
                "reduced_chi_square_at_site_altitude": s2}

    def drone_alternatives(self, j: int, found: dict | None = None) -> list[str]:
        """Other movers that the data do not rule out as the drone (2-D sites; 3-D: none).

        The hypothesis "mover ``j`` is the drone, at the site's altitude ``h0``,
        and mover ``k`` at whatever height explains it best (the ground, or a
        second drone's own altitude)" against the one with ``j`` and ``k``
        exchanged has the log-likelihood ratio

        .. math::

            \\Lambda_{jk} = D_k - D_j, \\qquad D = c(h_0) - \\min_h c(h)

        (each deficit over ``h0 +`` :data:`ALTITUDE_OFFSETS_M` and the ground,
        :meth:`altitude_deficit`, divided by the reduced chi-square at ``h0``
        where that exceeds 1; ``found``: mover ``j``'s, already computed).  Where ``Lambda_jk`` is within the integrity
        margin ``ln(1/risk)`` (:func:`~dtrack.backend.integrity.unresolved_margin`)
        mover ``k`` may be the drone as well: a reason.  The ratio air vs ground
        (:func:`choose_primary`) assumes every other mover is on the ground; a
        second drone near the site's altitude, or a mover whose height the
        geometry does not show, is not (issue 10, two-drones seed 11: the
        second drone's track, 0.5 m above the site's altitude, was taken,
        trusted, against the drone's, 6.1 better explained on the ground).
        """
        if self.dim != 2:
            return []
        margin = unresolved_margin()

        def deficit(i, known=None, at_least=None):
            got = known or self.altitude_deficit(i, ground=True, at_least=at_least)
            if got is None:
                return None, None
            return got["altitude_deficit"] / max(got["reduced_chi_square_at_site_altitude"], 1.0), got

        d_j, _ = deficit(j, found)
        if d_j is None:
            return []
        out = []
        for k, mv in enumerate(self.movers):
            if k == j:
                continue
            d_k, found = deficit(k, at_least=d_j + margin)     # a ground mover is ruled out at once
            if d_k is not None and d_k - d_j <= margin:
                out.append(f"target {mv.target} may be the drone as well: at the site's altitude its cost exceeds "
                           f"its best (at {found['best_altitude_m']:.1f} m) by {d_k:.1f}, the drone's "
                           f"(target {self.movers[j].target}) by {d_j:.1f}; their log-likelihood ratio "
                           f"{d_k - d_j:.1f} is within ln(1/risk) = {margin:.1f}: which mover is the drone is "
                           "not decided")
        return out

    # ---------------------------------------------------------- integrity
    def integrity(self, j: int) -> list[str]:
        """The single-target tracker's doubts about mover ``j``: its detections tracked alone.

        The mover's trajectory passed its own chi-square test, but the test of
        the sum of squares does not see a wrong minimum that fits the Dopplers
        within their noise with slow, correlated residuals, nor a mirror
        trajectory, nor a track outside the receivers' region.  The detections
        assigned to it are tracked afresh by the single-target batch tracker
        (:func:`dtrack.backend.tracker.run_batch`: global initialiser, every
        minimum continued, the noise estimated per receiver where the noise
        model says so) at the mover's height, and its integrity checks
        (:meth:`dtrack.backend.tracker.TrackerResult.trust`: chi-square,
        outliers, unresolved mirror, region, calibration) are the reasons
        returned (empty: none).  The multi-target path must not stand behind
        a drone's track that the single-target path on the same Dopplers would
        not stand behind.
        """
        mv = self.movers[j]
        rows = np.flatnonzero(self.owner == j)
        cfg = replace(self.config, init_margin_m=self.multi.birth_margin_m)
        try:
            alone = run_batch(_site_at(self.site, mv.altitude_m), self.measurements(rows), cfg, step_s=self.step_s)
        except DtrackError as e:
            return [f"its detections cannot be tracked alone by the single-target tracker ({e})"]
        return alone.trust(cfg)[1]

    # ----------------------------------------------------------- crossings
    def crossings(self, j: int) -> list[tuple[int, tuple, float, float]]:
        """Where mover ``j``'s predicted Dopplers meet another mover's: ``(k, receivers, t_a, t_b)``.

        Per receiver, every meeting of the two curves
        (:func:`~dtrack.backend.association.doppler_crossings`, a touch within
        :data:`CONFUSION_SIGMA` noise sigmas included, meetings 1 s apart at
        least) starts an alternative: the detections at that receiver
        swapped between the movers up to the next meeting there (or the end
        of their common span); where the curves meet at all, one more swaps
        the receiver's detections over the whole common span (a birth that
        took the other mover's echoes there).  Where the curves meet at every
        receiver at once (the movers side by side: a track can follow the
        other mover), the segments between such meetings at all receivers.
        A tail that is wrong from one meeting on is reached segment by
        segment: :meth:`resolve_crossings` takes one cheaper swap per round.
        """
        mv, out = self.movers[j], []
        near = CONFUSION_SIGMA * self.config.noise_hz
        n_rx = len(self.site.receiver_ids)
        for k, other in enumerate(self.movers):
            lo, hi = max(mv.t_s[0], other.t_s[0]), min(mv.t_s[-1], other.t_s[-1])
            if hi - lo < 2 * self.step_s:
                continue
            t = np.arange(lo, hi + 1e-9, self.step_s)
            rx = np.repeat(np.arange(n_rx), len(t))
            tt = np.tile(t, n_rx)
            gap = (predict_dopplers(self.site, mv, tt, rx, self.config.window_s)
                   - predict_dopplers(self.site, other, tt, rx, self.config.window_s)).reshape(n_rx, len(t))
            meets = [((rid,), doppler_crossings(t, gap[i], 0.0, near, min_apart_s=1.0))
                     for i, rid in enumerate(self.site.receiver_ids)]
            meets.append((tuple(self.site.receiver_ids),
                          doppler_crossings(t, np.abs(gap).max(axis=0), 0.0, near, min_apart_s=1.0)))
            for rids, tc in meets:
                if len(tc) == 0:
                    continue
                out.extend((k, rids, float(a), float(b)) for a, b in zip(tc, np.r_[tc[1:], hi]))
                if len(rids) == 1:
                    out.append((k, rids, float(lo), float(hi)))
        return out

    def swapped_owner(self, j: int, k: int, receivers, t_a: float, t_b: float) -> np.ndarray:
        """The assignment with movers ``j``'s and ``k``'s detections at ``receivers`` in
        ``[t_a, t_b]`` exchanged (each one's tail there is the other's)."""
        d = self.det
        sel = np.isin(d.receiver, receivers) & (d.t_s >= t_a - 1e-9) & (d.t_s <= t_b + 1e-9)
        owner = self.owner.copy()
        owner[sel & (self.owner == j)] = k
        owner[sel & (self.owner == k)] = j
        return owner

    def test_crossings(self, j: int):
        """The crossing test of mover ``j`` (the drone): every swapped association of
        :meth:`crossings` solved, against the current one.

        Swapping two movers' detections keeps every detection explained and
        every mover's count of detections per scan, so the association's
        miss and false-alarm terms cancel and the two hypotheses differ by
        the two movers' graph costs: ``delta = (c_j' + c_k') - (c_j + c_k)``,
        a negative log-likelihood ratio.  It is divided by the pair's reduced
        chi-square where that exceeds 1 (a noise the data say is too small
        must not make an alternative look clearly worse) and compared with
        the integrity margin ``ln(1 / risk)``
        (:func:`~dtrack.backend.integrity.unresolved_margin`): an alternative
        within it is an association the data do not rule out.

        Returns
        -------
        best : tuple or None
            ``(delta, k, owner, mover_j, mover_k)`` of the cheapest
            alternative when it is cheaper than the current association.
        doubts : list of str
            One line per alternative within the margin (summary.json's ``why``).
        """
        margin = unresolved_margin()
        current = {}

        def now(i):
            if i not in current:
                current[i] = self.solve(self.movers[i], np.flatnonzero(self.owner == i))
            return current[i]

        best, doubts, seen = None, [], set()
        for k, rids, t_a, t_b in self.crossings(j):
            owner = self.swapped_owner(j, k, rids, t_a, t_b)
            key = owner.tobytes()
            if key in seen or np.array_equal(owner, self.owner):
                continue
            seen.add(key)
            cj, ck = now(j), now(k)
            aj = self.solve(self.movers[j], np.flatnonzero(owner == j))
            ak = self.solve(self.movers[k], np.flatnonzero(owner == k))
            if cj is None or ck is None or aj is None or ak is None:
                continue
            delta = aj.cost + ak.cost - cj.cost - ck.cost
            better = min((cj, ck), (aj, ak), key=lambda p: p[0].cost + p[1].cost)
            s2 = sum(m.test.statistic for m in better) / max(sum(m.test.dof for m in better), 1)
            delta_eff = delta / max(s2, 1.0)
            # what the alternative would change of the drone's track
            sep = self.separation_m(cj, aj)
            if sep <= self.config.minimum_separation_m:
                continue
            where = ("every receiver" if len(rids) > 1 else f"receiver {rids[0]}")
            if delta < -1.0 and (best is None or delta < best[0]):
                best = (delta, k, owner, aj, ak)
            if abs(delta_eff) <= margin:
                doubts.append(f"where the drone's Dopplers (target {self.movers[j].target}) meet target "
                              f"{self.movers[k].target}'s at {where}, {t_a:.1f}-{t_b:.1f} s, the association with "
                              f"their detections swapped costs {delta_eff:+.1f} against the one taken (within "
                              f"ln(1/risk) = {margin:.1f}) and moves the drone's track by up to {sep:.0f} m: "
                              "which echoes are the drone's is not decided")
        return best, doubts

    def separation_m(self, a: Mover, b: Mover) -> float:
        """Largest horizontal distance between two trajectories of one mover where both are solved, m."""
        lo, hi = max(a.t_s[0], b.t_s[0]), min(a.t_s[-1], b.t_s[-1])
        t = a.t_s[(a.t_s >= lo - 1e-9) & (a.t_s <= hi + 1e-9)]
        if len(t) == 0:
            return np.inf
        pa, pb = _states_at(a.t_s, a.x, t), _states_at(b.t_s, b.x, t)
        return float(np.linalg.norm(pa[:, :2] - pb[:, :2], axis=1).max())

    def resolve_crossings(self, j: int) -> list[str]:
        """Take cheaper swapped associations of mover ``j`` (:meth:`test_crossings`) until none is
        left or ``crossing_rounds`` are spent; the doubts of the last test (module doc)."""
        doubts = []
        for _ in range(self.multi.crossing_rounds):
            best, doubts = self.test_crossings(j)
            if best is None:
                return doubts
            _, k, owner, aj, ak = best
            target = self.movers[j].target
            self.crossing_swaps.append({"target": target, "other": self.movers[k].target, "cost_change": best[0]})
            self.owner = owner
            self.movers[j], self.movers[k] = aj, ak
            self.iterate()
            j = next((i for i, m in enumerate(self.movers) if m.target == target), None)
            if j is None:
                return [f"the drone's track (target {target}) was deleted after a swapped association"]
        if self.multi.crossing_rounds:
            best, doubts = self.test_crossings(j)
            if best is not None:
                doubts = doubts + [f"a cheaper association of the drone's detections (by {-best[0]:.1f}) is left "
                                   f"after {self.multi.crossing_rounds} rounds of the crossing test"]
        return doubts

    # --------------------------------------------------------------- run
    def run(self) -> MultiResult:
        t0 = time.perf_counter()
        while self.next_id < self.multi.max_births and self.birth():
            self.iterate()
        self.global_resolve()
        self.iterate()
        t1 = time.perf_counter()
        self.height_evidence()
        self.iterate()
        self.height_evidence()
        self.airborne_evidence()
        t_cross = time.perf_counter()
        self.crossing_doubts = self.check_primary_crossings()
        t_cross = time.perf_counter() - t_cross
        if self.crossing_swaps:
            self.airborne_evidence()

        final = []
        for j, mv in enumerate(self.movers):
            new = self.solve(mv, np.flatnonzero(self.owner == j), covariances=True)
            if new is not None:
                new.evidence = mv.evidence
                final.append(new)
        self.movers = final
        self.owner = self.associate()
        t2 = time.perf_counter()
        return self.result({"births_and_association": t1 - t0, "height_and_final": t2 - t1 - t_cross,
                            "crossing_test": t_cross, "total": t2 - t0})

    def primary_index(self) -> int | None:
        """Index in ``movers`` of the mover :func:`choose_primary` takes for the drone now."""
        if not self.movers:
            return None
        brief = [{"target": m.target, "t_first_s": float(m.t_s[0]), "t_last_s": float(m.t_s[-1]), **m.evidence}
                 for m in self.movers]
        target, _ = choose_primary(brief, self.dim, self.site)
        return next(j for j, m in enumerate(self.movers) if m.target == target)

    def check_primary_crossings(self) -> list[str]:
        """The crossing test of the drone (:meth:`resolve_crossings`); after a swap the movers'
        height evidence is renewed, and if another mover is the drone now, its test runs too."""
        tested = set()
        doubts = []
        for _ in range(2):
            j = self.primary_index()
            if j is None or self.movers[j].target in tested:
                break
            tested.add(self.movers[j].target)
            n_swaps = len(self.crossing_swaps)
            doubts = self.resolve_crossings(j)
            if len(self.crossing_swaps) == n_swaps:
                break
            self.height_evidence()
        return doubts

    def primary_altitude_doubts(self, j: int, found: dict | None = None) -> list[str]:
        """Whether the drone's track (mover ``j``) is one of a mover at the site's altitude
        (2-D sites; 3-D: no doubt).

        Its altitude deficit (:meth:`altitude_deficit`, the ground included; ``found``: already
        computed on the current association), divided by the reduced
        chi-square at the site's altitude where that exceeds 1, against the
        integrity margin ``ln(1/risk)``
        (:func:`~dtrack.backend.integrity.unresolved_margin`): a larger one
        says the data put this mover at another altitude, i.e. it is not the
        drone the site describes (a second drone at its own altitude, the
        echoes of two drones mixed; issue 10, two-drones seed 14: the only
        track followed the second drone, 3 m better explained above the site's
        altitude by 9.9, and was trusted).
        """
        if self.dim != 2:
            return []
        found = found or self.altitude_deficit(j, ground=True)
        if found is None:
            return [f"the drone's track (target {self.movers[j].target}) cannot be solved at the site's altitude"]
        margin = unresolved_margin()
        deficit = found["altitude_deficit"] / max(found["reduced_chi_square_at_site_altitude"], 1.0)
        if deficit <= margin:
            return []
        return [f"the drone's track (target {self.movers[j].target}) is explained better at "
                f"{found['best_altitude_m']:.1f} m than at the site's altitude ({self.site.target_altitude_m:g} m), "
                f"by {deficit:.1f} (more than ln(1/risk) = {margin:.1f}): it is not the track of a mover flying "
                "at the site's altitude (another mover, or the echoes of several)"]

    def result(self, timings) -> MultiResult:
        tracks, targets = {}, []
        for j, mv in enumerate(self.movers):
            d = self.dim
            track = Track(mv.t_s.copy(), mv.x[:, :d].copy(), mv.x[:, d:].copy(), mv.covariance[:, :d, :d].copy())
            tracks[mv.target] = track
            rows = np.flatnonzero(self.owner == j)
            speed = np.linalg.norm(mv.x[:, d:], axis=1)
            targets.append({
                "target": mv.target, "t_first_s": float(mv.t_s[0]), "t_last_s": float(mv.t_s[-1]),
                "detections": int(len(rows)),
                "per_receiver": {r: int((self.det.receiver[rows] == r).sum()) for r in self.site.receiver_ids},
                "altitude_m": mv.altitude_m, "median_speed_mps": float(np.median(speed)),
                "final_cost": mv.cost, "chi_square_passed": bool(mv.test.passed) if mv.test else None,
                **mv.evidence})
        primary, reason = choose_primary(targets, self.dim, self.site)
        decided = primary_decided(targets, primary, self.multi.primary_min_llr) if self.dim == 2 else True
        j_primary = next((j for j, mv in enumerate(self.movers) if mv.target == primary), None)
        integrity = self.integrity(j_primary) if j_primary is not None else []
        unchecked = []
        if j_primary is not None:
            mv, rows = self.movers[j_primary], np.flatnonzero(self.owner == j_primary)
            for a, b, n in unchecked_spans(self.det.t_s[rows], self.det.receiver[rows], self.site.receiver_ids,
                                           mv.t_s[0], mv.t_s[-1], self.step_s, self.dim + 1,
                                           self.multi.end_occupancy, at_ends_s=1.0):
                whose = "1 receiver's" if n == 1 else f"{n} receivers'"
                unchecked.append(f"from {a:.1f} to {b:.1f} s, at an end of the drone's track, it rests on {whose} "
                                 f"Dopplers, fewer than the {self.dim + 1} of one redundant Doppler (it fits them "
                                 "whatever its course, so no test checks it there)")
        altitude, alternatives = [], []
        if j_primary is not None and self.dim == 2:
            found = self.altitude_deficit(j_primary, ground=True)
            altitude = self.primary_altitude_doubts(j_primary, found)
            alternatives = self.drone_alternatives(j_primary, found)
        owner_ids = np.array([self.movers[o].target if o >= 0 else -1 for o in self.owner], dtype=int)
        info = {"targets": targets, "primary": primary, "primary_reason": reason, "primary_decided": decided,
                "primary_integrity": integrity, "primary_crossings": list(self.crossing_doubts),
                "primary_unchecked": unchecked, "primary_altitude": altitude,
                "primary_alternatives": alternatives,
                "crossing_swaps": self.crossing_swaps,
                "births": self.births,
                "false_alarms": int((self.owner < 0).sum()), "detections": int(len(self.det)),
                "clutter_density_per_hz": self.clutter_density(), "timings_s": timings,
                "multi_config": dataclasses.asdict(self.multi)}
        return MultiResult(Tracks(tracks, primary), owner_ids, self.movers, info)


def choose_primary(targets, dim: int, site: Site):
    """The drone among the movers, from evidence; ``(target id or None, reason)``.

    2-D: the mover whose detections the site's ``target_altitude_m`` explains
    best against the ground (largest log-likelihood ratio, positive); a tie
    within 1 goes to the longer track; where several movers fly
    (``altitude_deficit``, :meth:`MultiTracker.airborne_evidence`), the one
    whose cost at the site's altitude is nearest its best.  3-D: the first
    mover followed.
    """
    if not targets:
        return None, "no mover was followed"
    flying = [t for t in targets if t.get("altitude_deficit") is not None]
    if dim == 2 and len(flying) >= 2:
        pick = min(flying, key=lambda t: t["altitude_deficit"])
        others = ", ".join(f"target {t['target']}: {t['altitude_deficit']:.1f} (best at {t['best_altitude_m']:g} m)"
                           for t in flying if t is not pick)
        return pick["target"], (f"{len(flying)} movers fly (explained better in the air than at the ground); "
                                f"target {pick['target']} flies nearest the site's altitude "
                                f"({site.target_altitude_m:g} m): its cost there exceeds its best by "
                                f"{pick['altitude_deficit']:.1f} (others: {others})")
    if dim == 2:
        scored = [(t["log_likelihood_ratio_air_vs_ground"] or 0.0, t["t_last_s"] - t["t_first_s"], t["target"])
                  for t in targets]
        best = max(scored)
        near = [s for s in scored if best[0] - s[0] <= 1.0]
        pick = max(near, key=lambda s: (s[1], s[0]))
        others = ", ".join(f"target {s[2]}: {s[0]:.1f}" for s in scored if s[2] != pick[2])
        if pick[0] <= 0:
            return pick[2], (f"no mover is better explained at the site's altitude "
                             f"({site.target_altitude_m:g} m) than at the ground; target {pick[2]} is the "
                             f"least ground-like (log-likelihood ratio {pick[0]:.1f}; {others or 'no other'})")
        return pick[2], (f"target {pick[2]} flies at the site's altitude ({site.target_altitude_m:g} m): its "
                         f"detections are explained better there than at the ground by a log-likelihood "
                         f"ratio of {pick[0]:.1f} (others: {others or 'none'}); "
                         f"{pick[1]:.1f} s followed")
    return targets[0]["target"], "3-D: the first mover followed (no height test)"


def primary_decided(targets, primary, min_llr: float) -> bool:
    """Whether the height evidence decides the drone: its log-likelihood ratio above ``min_llr``
    and above every other mover's by ``min_llr``; where several movers fly
    (:meth:`MultiTracker.airborne_evidence`), every other one's altitude deficit
    above the drone's by ``min_llr``."""
    deficit = {t["target"]: t["altitude_deficit"] for t in targets if t.get("altitude_deficit") is not None}
    if len(deficit) >= 2 and primary in deficit:
        # several fly: the drone is the one at the site's altitude, by the margin
        return all(v - deficit[primary] > min_llr for k, v in deficit.items() if k != primary)
    llr = {t["target"]: t.get("log_likelihood_ratio_air_vs_ground") for t in targets}
    mine = llr.get(primary)
    if mine is None:
        return False
    others = [v for k, v in llr.items() if k != primary and v is not None]
    return mine > min_llr and all(mine - v > min_llr for v in others)


def refined_dead_reckoning_score(problem, starts_m, spacing_m: float, keep: int = 3, levels: int = 2) -> float:
    """The smallest dead-reckoning score over start positions: a coarse grid, then finer
    grids about its best points (sigma units, :func:`~dtrack.backend.initialiser.dead_reckon`).

    A start ``e`` metres from the mover's makes every redundant Doppler miss by
    about ``|df/dp| e`` (a fraction of a hertz per metre here), whatever the
    noise: on a grid of spacing ``h`` (``e`` up to ``h / sqrt 2``) that model
    error, not the noise, sets the score when the noise is small (4 m and
    0.2 Hz: 4 to 10 per degree of freedom for one mover's own tracklets,
    about 1 once refined), so a limit in noise units rejects the right
    proposal.  Each level keeps the ``keep`` best starts and scores a 9 x 9
    grid of spacing ``h / 4`` about each (2-D; 3-D: the coarse grid only).

    Parameters
    ----------
    problem : Problem
    starts_m : ndarray, shape (c, d)
    spacing_m : float
        Spacing of ``starts_m``, m.
    keep, levels : int

    Returns
    -------
    float
        The smallest score found.
    """
    starts = np.asarray(starts_m, dtype=float)
    _, score = dead_reckon(problem, starts)
    best = float(score.min())
    if starts.shape[1] != 2:
        return best
    h = float(spacing_m)
    for _ in range(levels):
        top = starts[np.argsort(score)[:keep]]
        off = np.arange(-4, 5) * (h / 4)
        local = np.stack(np.meshgrid(off, off, indexing="ij"), axis=-1).reshape(-1, 2)
        starts = (top[:, None, :] + local[None]).reshape(-1, 2)
        _, score = dead_reckon(problem, starts)
        best = min(best, float(score.min()))
        h /= 4
    return best


def unchecked_spans(t_s, receiver, receiver_ids, t_first_s: float, t_last_s: float, step_s: float,
                    need: int, occupancy: float, min_span_s: float = 1.0,
                    at_ends_s: float | None = None) -> list[tuple[float, float, int]]:
    """Where a track rests on fewer receivers than it needs for a redundant Doppler, s.

    A 2-D track at a known altitude is fixed by 2 receivers' Dopplers and
    checked by a third: with only 2 it fits any echoes exactly, so a track
    that has drifted onto a wrong course passes every chi-square test there
    (issue 10, walker-car seed 5: the drone's track lost one receiver's echoes
    at 11 s, fitted the other two and drifted 15 m with a sigma of 0.3 m).
    A receiver counts over one second when at least ``occupancy`` of its
    instants hold one of the track's detections.

    Parameters
    ----------
    t_s, receiver : ndarray, shape (n,)
        The track's detections.
    receiver_ids : sequence of str
    t_first_s, t_last_s, step_s : float
        The track's span and the instants' spacing, s.
    need : int
        Receivers for one redundant Doppler (dimension + 1).
    occupancy : float
    min_span_s : float
        Shorter stretches are not reported, s.
    at_ends_s : float, optional
        Only the stretches that begin or end within this of the track's ends:
        inside the track checked data on both sides bracket a stretch (a
        course that drifted there would not meet them again), at an end
        nothing does.  In the simulator's true association of the drone,
        15 s scenes, seeds 0-49, such end stretches occur in 3 of 50
        (four-receivers) and 8 of 50 (paper) flights, any stretch in 10 and 30.

    Returns
    -------
    list of (first, last, receivers)
        The stretches with fewer than ``need`` receivers, and the fewest
        there.  With fewer than ``need - 1`` the track is not determined by
        the Dopplers at all: the motion model carries it, and a constant
        velocity fitted to one receiver's curve can hold a covariance of
        decimetres while the flight turns (issue 10, two-drones seed 15:
        the drone's track began on one receiver for 3 s, 16 m off with a
        sigma of 0.4 m, trusted).
    """
    w = max(int(round(1.0 / step_s)), 1)
    n = int(round((t_last_s - t_first_s) / step_s)) + 1
    if n < w:
        return []
    k = np.clip(np.round((np.asarray(t_s) - t_first_s) / step_s).astype(int), 0, n - 1)
    count = np.zeros(n, dtype=int)
    for rid in receiver_ids:
        hits = np.zeros(n)
        hits[np.unique(k[np.asarray(receiver) == rid])] = 1.0
        inside = np.convolve(hits, np.ones(w), mode="valid")        # windows [i, i + w)
        count[:len(inside)] += inside >= occupancy * w
    count = count[:n - w + 1]
    # exactly determined (need - 1 receivers): the track fits them whatever its course, with a
    # small covariance; with fewer the motion model alone holds it, and its covariance need not
    # grow to show it (two-drones seed 15: 3 s on one receiver, sigma 0.4 m, 16 m off)
    low = count < need
    out = []
    edges = np.flatnonzero(np.diff(np.r_[0, low.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        first, last = t_first_s + a * step_s, t_first_s + (b - 1 + w) * step_s
        if last - first < min_span_s + 1.0 - 1e-9:
            continue
        if at_ends_s is not None and first - t_first_s > at_ends_s and t_last_s - last > at_ends_s:
            continue
        out.append((float(first), float(last), int(count[a:b].min())))
    return out


def _data_step(t_s) -> float:
    from dtrack.backend.models import infer_step_s
    try:
        return infer_step_s(np.unique(np.round(t_s, 6)))
    except DtrackError:
        raise InsufficientDataError("detections at one instant only: tracking needs at least two") from None


def track_detections(site: Site, detections: Detections, config: BackendConfig = BackendConfig(),
                     multi: MultiConfig = MultiConfig()) -> MultiResult:
    """Track every mover of a case's detections (batch; module doc).

    Raises
    ------
    DtrackError
        One line when nothing can be tracked (no detections, one instant).
    """
    if len(detections) == 0:
        raise InsufficientDataError("no detections to track")
    return MultiTracker(site, detections, config, multi).run()
