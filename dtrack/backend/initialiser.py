r"""Global initialiser: a start without a known position.

The start position is only weakly observable, so a local solver from a
guess ends in wrong minima.  This initialiser searches the whole region the
receivers cover, derived from the site (never from the truth):

1. Region: the receivers' bounding box in x, y grown by ``init_margin_m``
   (in 3-D, heights from 0 to the highest node plus the margin).  A grid of
   candidate start positions with spacing ``init_grid_m`` covers it.
2. Dead reckoning, all candidates at once: at each state instant the
   velocity is the least-squares solution of that instant's Dopplers read as
   instantaneous, ``f_i = -(u_tx,i + u_rx,i) . v / lam_i`` at the candidate's
   current position, and the position advances by ``v dt``.  The score is
   the sum over instants of the (clipped) squared residuals of those fits,
   in sigma units, over the first ``init_horizon_s`` seconds: with more
   Dopplers than velocity components it measures how well a start explains
   the data.
3. The ``init_keep`` best distinct candidates are refined by
   Levenberg-Marquardt on the horizon's graph; the lowest final cost plus
   the region prior wins (distinct minima are kept, best first; ranking and
   duplicates: :mod:`dtrack.backend.hypotheses`).
4. :func:`chi_square_test` of a final cost says whether a solution is
   trustworthy.

3-D: the height is the weakly observed coordinate, and one data set holds
several minima stacked in height (the truth, one about 8 m higher, and the
mirror about the receivers' mean height, often below the ground) whose costs
differ by 1-4 (docs/backend.md, 3-D).  The starts of the horizon all fall
into one of them.  So the batch tracker also runs :func:`altitude_search` from its
best track: the track flown level at each height of the search region's
grid, and its mirror; every minimum found joins the ranked hypotheses, and one within ``ln(1/risk)`` of the best flags the track
(:func:`altitude_separation_m` names it an altitude mirror).
"""

from __future__ import annotations

import math

from dataclasses import dataclass, replace

import numpy as np
from scipy import stats

from dtrack import geometry
from dtrack.backend.batch import lm_steps
from dtrack.backend.graph import Problem
from dtrack.backend.hypotheses import Hypothesis, Region, by_rank, distinct
from dtrack.backend.slices import dead_reckoning_units, drain, timed
from factors.bistatic_doppler import _range_and_gradient_point as range_and_gradient_point  # scalar geometry

def search_region(site, dim: int, margin_m: float):
    """Bounding box ``(lo, hi)`` of the candidate start positions, m.

    x, y: the receivers' extent grown by ``margin_m``; z (3-D): from 0 to the
    highest receiver or illuminator plus ``margin_m``.
    """
    arrays = site.receiver_arrays()
    tx, rx = arrays.illuminator_m, arrays.receiver_m
    lo = rx[:, :2].min(0) - margin_m
    hi = rx[:, :2].max(0) + margin_m
    if dim == 3:
        top = max(rx[:, 2].max(), 0.0) + margin_m
        lo = np.append(lo, 0.0)
        hi = np.append(hi, top)
    return lo, hi


def candidate_grid(lo, hi, spacing_m: float) -> np.ndarray:
    """Grid points covering the box (inclusive), shape (c, d)."""
    axes = [np.arange(a, b + 1e-9, spacing_m) for a, b in zip(lo, hi)]
    if len(axes) == 3:
        # heights: twice as coarse (the Dopplers pin height down less, and the
        # refinement moves along it freely)
        axes[2] = np.arange(lo[2], hi[2] + 1e-9, 2 * spacing_m)
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


def _instant_table(problem: Problem):
    """Dopplers by state index (nearest the stamp) and receiver: NaN where missing."""
    n_rx = len(problem.site.receivers)
    table = np.full((problem.n_states, n_rx), np.nan)
    k = problem.grid.nearest(problem.true_t_s)
    table[k, problem.receiver_index] = problem.doppler_hz
    return table


def dead_reckon(problem: Problem, starts_m, n_states: int | None = None, first_state: int = 0):
    """Dead-reckon every candidate start with least-squares velocities (blocking;
    :func:`dead_reckon_steps` run to the end).

    Parameters
    ----------
    starts_m : ndarray, shape (c, d)
        Candidate positions of state ``first_state``.
    n_states : int, optional
        States to run over (all from ``first_state`` by default).
    first_state : int
        The state the candidates start at (a tail after a solved head); the
        Dopplers nearest earlier states are not used.

    Returns
    -------
    x : ndarray, shape (c, n, 2 d)
        States ``[p, v]`` of each candidate.
    score : ndarray, shape (c,)
        Clipped sum of squared least-squares residuals, sigma units.
    """
    return drain(dead_reckon_steps(problem, starts_m, n_states, first_state))


def dead_reckon_steps(problem: Problem, starts_m, n_states: int | None = None, first_state: int = 0):
    """:func:`dead_reckon` as a generator of work: yields the units
    (:func:`~dtrack.backend.slices.dead_reckoning_units`) of each instant,
    returns ``(x, score)``."""
    d = problem.dim
    n_left = problem.n_states - first_state
    n = n_left if n_states is None else min(n_states, n_left)
    table = _instant_table(problem)[first_state:first_state + n]
    arrays = problem.site.receiver_arrays()
    tx, rx, lam = arrays.illuminator_m, arrays.receiver_m, arrays.wavelength_m
    sigma = float(problem.sigma_hz[0]) if problem.n_measurements else 1.0
    starts = np.asarray(starts_m, dtype=float)
    c = len(starts)
    x = np.zeros((c, n, 2 * d))
    score = np.zeros(c)
    p = starts.copy()
    v = np.zeros((c, d))
    dt = problem.grid.step_s
    units = dead_reckoning_units(c)
    ridge = 1e-6 * np.eye(d)
    if d == 3:
        # the climb-rate prior, in the fit's units (Hz^2 per (m/s)^2)
        ridge[2, 2] += (sigma / problem.config.climb_prior_mps) ** 2
    if c == 1 and d == 2:
        # one start (a re-check continuing a hypothesis): the same fits in scalar maths
        x[0], score[0] = yield from _dead_reckon_one(problem, table, p[0], ridge, sigma, units)
    nodes = {}  # the receivers present at an instant -> their nodes and wavelengths
    for k in range(0 if c == 1 and d == 2 else n):
        f = table[k]
        have = np.isfinite(f)
        if have.sum() >= d:
            key = have.tobytes()
            if key not in nodes:
                nodes[key] = (tx[None, have], rx[None, have], lam[None, have, None])
            tx_h, rx_h, lam_h = nodes[key]
            p3 = geometry.lift_planar(p, problem.altitude_m) if d == 2 else p
            _, grad = geometry.bistatic_range_gradient(p3[:, None], tx_h, rx_h)
            a = -grad[..., :d] / lam_h          # (c, r, d)
            v, res = _velocity_fit(a, f[have], ridge)
            score += np.minimum((res / sigma) ** 2, problem.config.score_clip).sum(1)
            if d == 3:
                score += (np.minimum(p[:, 2], 0.0) / problem.config.ground_wall_m) ** 2
        x[:, k, :d] = p
        x[:, k, d:] = v
        p = p + v * dt
        if d == 3:
            # the target flies above the ground: a start is not continued below it
            p[:, 2] = np.maximum(p[:, 2], 0.0)
        yield units
    # States before the first Dopplers (the grid's lead-in) hold no velocity fit
    # yet: give them the first fitted velocity, back-propagated.
    first = int(np.argmax(np.isfinite(table).sum(1) >= d)) if n else 0
    if first > 0:
        v0 = x[:, first, d:]
        for k in range(first - 1, -1, -1):
            x[:, k, d:] = v0
            x[:, k, :d] = x[:, k + 1, :d] - v0 * dt
    return x, score


def _dead_reckon_one(problem: Problem, table, start_m, ridge, sigma: float, units: int):
    """:func:`dead_reckon_steps` of one 2-D start, in scalar arithmetic (a generator of work).

    The same fits as the array path (:func:`_velocity_fit`, geometry's
    smoothed norm in the factors' scalar form, ``factors.bistatic_doppler._range_and_gradient_point``,
    pinned to :func:`dtrack.geometry.bistatic_range_gradient`), written
    without NumPy dispatch: an instant of one start is a dozen small
    arrays, and a re-check continues a hypothesis over every state it has
    not solved.  Returns ``(x (n, 4), score)``, equal to the array path's to rounding.
    """
    arrays = problem.site.receiver_arrays()
    nodes = [(tuple(map(float, t)), tuple(map(float, r)), float(lam))
             for t, r, lam in zip(arrays.illuminator_m, arrays.receiver_m, arrays.wavelength_m)]
    alt = float(problem.altitude_m)
    clip = float(problem.config.score_clip)
    g00, g01, g11 = float(ridge[0, 0]), float(ridge[0, 1]), float(ridge[1, 1])
    dt = float(problem.grid.step_s)
    px, py = float(start_m[0]), float(start_m[1])
    vx = vy = 0.0
    score = 0.0
    out = []
    for f in table.tolist():
        fit = [(node, fk) for node, fk in zip(nodes, f) if math.isfinite(fk)]
        if len(fit) >= 2:
            q = (px, py, alt)
            a = []
            for (t_, r_, lam), fk in fit:
                g = range_and_gradient_point(q, t_, r_)[1]
                a.append((-g[0] / lam, -g[1] / lam, fk))
            n00 = n01 = n11 = r0 = r1 = 0.0
            for a0, a1, fk in a:
                n00 += a0 * a0
                n01 += a0 * a1
                n11 += a1 * a1
                r0 += a0 * fk
                r1 += a1 * fk
            n00, n01, n11 = n00 + g00, n01 + g01, n11 + g11
            det = n00 * n11 - n01 * n01
            vx = (n11 * r0 - n01 * r1) / det
            vy = (n00 * r1 - n01 * r0) / det
            part = 0.0
            for a0, a1, fk in a:
                e = (a0 * vx + a1 * vy - fk) / sigma
                part += min(e * e, clip)
            score += part
        out.append((px, py, vx, vy))
        px, py = px + vx * dt, py + vy * dt
        yield units
    return np.array(out).reshape(-1, 4), score


def _velocity_fit(a, f, ridge):
    r"""Each candidate's least-squares velocity and residuals at one instant.

    .. math::

        v = (A^T A + \Lambda)^{-1} A^T f, \qquad e = A v - f

    for ``A = a[c]`` (receivers x d) and the ridge ``Lambda``.  In 2-D the
    2 x 2 system is solved in closed form on ``(c, r)`` arrays (a dozen NumPy
    calls: a single candidate's instant, a re-check's continuation, was
    mostly the per-call overhead of ``einsum`` and a batched
    ``numpy.linalg.solve``); the numbers are those of the general solve to
    rounding (the normal matrix is symmetric positive definite: the ridge).

    Parameters
    ----------
    a : ndarray, shape (c, r, d)
    f : ndarray, shape (r,)
    ridge : ndarray, shape (d, d)

    Returns
    -------
    v : ndarray, shape (c, d)
    res : ndarray, shape (c, r)
    """
    if a.shape[2] != 2:
        normal = np.einsum("cri,crj->cij", a, a) + ridge
        rhs = np.einsum("cri,r->ci", a, f)
        v = np.linalg.solve(normal, rhs[..., None])[..., 0]
        return v, np.einsum("cri,ci->cr", a, v) - f
    a0, a1 = a[..., 0], a[..., 1]
    n00 = (a0 * a0).sum(1) + ridge[0, 0]
    n01 = (a0 * a1).sum(1) + ridge[0, 1]
    n11 = (a1 * a1).sum(1) + ridge[1, 1]
    r0, r1 = a0 @ f, a1 @ f
    det = n00 * n11 - n01 * n01
    v0 = (n11 * r0 - n01 * r1) / det
    v1 = (n00 * r1 - n01 * r0) / det
    return np.column_stack([v0, v1]), a0 * v0[:, None] + a1 * v1[:, None] - f


def extend_by_dead_reckoning(problem: Problem, x_head: np.ndarray) -> np.ndarray:
    """States over the whole grid continuing a solved head ``x_head`` (h, 2 d).

    2-D: one dead-reckoned tail.  3-D: the weakly observed height makes a
    long dead-reckoned tail drift by tens of metres, and LM from there ends in
    a wrong minimum even from the true head (docs/backend.md, 3-D).  So the track is continued in stages: dead-reckon until the
    solved span has grown by ``config.continuation_growth``, solve that span by
    LM, and repeat until the whole grid is covered.  Blocking:
    :func:`extend_by_dead_reckoning_steps` run to the end.
    """
    return drain(extend_by_dead_reckoning_steps(problem, x_head))


def extend_by_dead_reckoning_steps(problem: Problem, x_head: np.ndarray):
    """:func:`extend_by_dead_reckoning` as a generator of work (module
    :mod:`dtrack.backend.slices`); returns the states."""
    if problem.dim == 3 and len(x_head) < problem.n_states:
        x = np.asarray(x_head, dtype=float)
        t_first = float(problem.t_s.min())
        step = problem.grid.step_s
        span_s = max(len(x) * step, 1.0)
        while len(x) < problem.n_states:
            span_s *= problem.config.continuation_growth
            last = t_first + span_s >= float(problem.t_s.max())
            sub = problem if last else problem.subset(t_first + span_s)
            if sub.n_states <= len(x) and not last:
                continue
            x0 = yield from _extend_once(sub, x)
            x = (yield from lm_steps(sub, x0, max_iterations=problem.config.max_iterations)).x
        return x[:problem.n_states]
    return (yield from _extend_once(problem, x_head))


def _extend_once(problem: Problem, x_head: np.ndarray):
    """One dead-reckoned tail after ``x_head``, over the problem's grid (a generator of work)."""
    d = problem.dim
    h = len(x_head)
    if h >= problem.n_states:
        return x_head[:problem.n_states].copy()
    tail, _ = yield from dead_reckon_steps(problem, x_head[-1:, :d], first_state=h - 1)
    out = np.concatenate([x_head[:-1], tail[0]], axis=0)
    # keep the solved velocity at the junction when the tail has no fit there
    return out


def level_start(x, level_m: float) -> np.ndarray:
    """The track ``x`` (n, 6) flown level at height ``level_m``: ``z = level_m``,
    ``v_z = 0``, the horizontal states kept."""
    s = np.array(x, dtype=float)
    s[:, 2] = level_m
    s[:, 5] = 0.0
    return s


def mirror_start(x, height_m: float) -> np.ndarray:
    """The track ``x`` (n, 6) mirrored about the height ``height_m``:
    ``z -> 2 height_m - z``, ``v_z -> -v_z``."""
    s = np.array(x, dtype=float)
    s[:, 2] = 2.0 * height_m - s[:, 2]
    s[:, 5] = -s[:, 5]
    return s


def altitude_search(problem: Problem, x, region: Region, spacing_m: float) -> list[Hypothesis]:
    r"""The 3-D minima stacked in height around a solved track (module doc).

    Starts, each solved by Levenberg-Marquardt on the whole ``problem``:

    - :func:`level_start` of ``x`` at each level of the region's height grid,
      ``lo_z, lo_z + spacing_m, ..., hi_z`` (the horizontal track is good; a
      level start falls into the height basin around its level, and the
      basins are a few metres deep: docs/backend.md, 3-D);
    - between two neighbouring levels whose solutions differ (by more than
      ``minimum_separation_m`` somewhere), their midpoint, once (spacing/2);
    - :func:`mirror_start` of ``x`` about the receivers' mean height
      :math:`h`, when the mirror's mean height is above the ground (with the
      receivers at one height and far illuminators the Dopplers are
      symmetric in it).

    Parameters
    ----------
    problem : Problem
        3-D.
    x : ndarray, shape (n, 6)
        A solved track on ``problem``'s grid.
    region : Region
        The initialiser's search region; it ranks the minima.
    spacing_m : float
        Spacing of the height levels, m.

    Returns
    -------
    list of Hypothesis
        One per start, ranked by ``region`` (duplicates included; the caller
        keeps the distinct ones).
    """
    cfg = problem.config

    def solve(x0):
        sol = drain(lm_steps(problem, x0, max_iterations=cfg.max_iterations))
        return region.hypothesis(sol.x, sol.cost)

    levels = list(np.arange(float(region.lo_m[2]), float(region.hi_m[2]) + 1e-9, spacing_m))
    found = [solve(level_start(x, z)) for z in levels]
    out = list(found)
    for i in range(len(levels) - 1):
        if len(distinct([found[i], found[i + 1]], 3, cfg.minimum_separation_m)) > 1:
            out.append(solve(level_start(x, 0.5 * (levels[i] + levels[i + 1]))))
    h = float(problem.site.receiver_arrays().receiver_m[:, 2].mean())
    m = mirror_start(x, h)
    if m[:, 2].mean() > 0.0:
        out.append(solve(m))
    return out


def altitude_separation_m(x_other, x_best) -> tuple[float, float]:
    """How two 3-D tracks differ: median height difference (other minus best) and
    median horizontal distance, m (an altitude mirror: the first dominates)."""
    n = min(len(x_other), len(x_best))
    d = np.asarray(x_other)[:n, :3] - np.asarray(x_best)[:n, :3]
    return float(np.median(d[:, 2])), float(np.median(np.linalg.norm(d[:, :2], axis=1)))


def _distinct_best(starts, score, keep: int, min_separation_m: float):
    order = np.argsort(score)
    chosen = []
    for i in order:
        if all(np.linalg.norm(starts[i] - starts[j]) >= min_separation_m for j in chosen):
            chosen.append(int(i))
            if len(chosen) == keep:
                break
    return chosen


@dataclass
class ChiSquareTest:
    """Test of a final cost against its distribution under the model.

    ``statistic = 2 cost`` is compared with the ``confidence`` quantile of a
    chi-square with ``dof = residual rows - unknowns``.  With a robust loss
    ``2 rho(r) <= r^2``, so the test errs on the side of trusting; wrong
    minima have costs tens to hundreds of times the right one and fail it.
    """

    statistic: float
    dof: int
    threshold: float
    p_value: float
    passed: bool

    def to_dict(self):
        return {"statistic": self.statistic, "dof": self.dof, "threshold": self.threshold,
                "p_value": self.p_value, "passed": self.passed}


def chi_square_test(problem: Problem, cost: float, confidence: float, n_prior_rows: int = 0):
    """Chi-square test of a final cost (see :class:`ChiSquareTest`)."""
    s = problem.state_size
    rows = problem.n_measurements + (problem.n_states - 1) * s + n_prior_rows
    dof = max(1, rows - problem.n_states * s)
    stat = 2.0 * float(cost)
    thr = float(stats.chi2.ppf(confidence, dof))
    return ChiSquareTest(stat, int(dof), thr, float(stats.chi2.sf(stat, dof)), bool(stat <= thr))


@dataclass
class InitResult:
    """What the initialiser found.

    Attributes
    ----------
    x : ndarray, shape (h, 2 d)
        Refined states over the horizon's grid.
    cost : float
    test : ChiSquareTest
    horizon_s : float
    candidates : int
        Grid candidates scored.
    refined : list of dict
        Each refined candidate: start, score, final cost.
    region_lo_m, region_hi_m : ndarray
    elapsed_s : float
    problem : Problem
        The horizon's problem.
    minima : list of Hypothesis
    """

    x: np.ndarray
    cost: float
    test: ChiSquareTest
    horizon_s: float
    candidates: int
    refined: list
    region_lo_m: np.ndarray
    region_hi_m: np.ndarray
    elapsed_s: float
    problem: Problem
    #: Distinct local minima found, best (lowest rank) first.
    minima: list[Hypothesis]

    @property
    def region(self) -> Region:
        """The region prior that ranked the minima (and ranks their continuations)."""
        return Region(self.region_lo_m, self.region_hi_m, self.problem.dim,
                      self.problem.config.region_wall_m, self.problem.config.ground_wall_m)

    def with_elapsed(self, elapsed_s: float) -> "InitResult":
        """The same result with ``elapsed_s`` set."""
        return replace(self, elapsed_s=float(elapsed_s))

    def to_dict(self):
        d = self.problem.dim
        return {"horizon_s": self.horizon_s, "candidates": self.candidates,
                "distinct_minima": [float(h.cost) for h in self.minima],
                "region_lo_m": self.region_lo_m.tolist(), "region_hi_m": self.region_hi_m.tolist(),
                "start_m": self.x[0, :d].tolist(), "cost": self.cost, "test": self.test.to_dict(),
                "refined": self.refined, "elapsed_s": self.elapsed_s}


def initialise(problem: Problem, horizon_s: float | None = None) -> InitResult:
    """Find the start on the first ``horizon_s`` seconds of a problem (module doc);
    blocking (:func:`initialise_steps` run to the end)."""
    return drain(initialise_steps(problem, horizon_s))


def initialise_steps(problem: Problem, horizon_s: float | None = None):
    """:func:`initialise` as a generator of work (:mod:`dtrack.backend.slices`);
    returns the :class:`InitResult`.  Its ``elapsed_s`` is the time spent
    inside it, whether it runs in one go or in slices."""
    clock = [0.0]
    return (yield from timed(_initialise_work(problem, horizon_s), clock)).with_elapsed(clock[0])


def _initialise_work(problem: Problem, horizon_s: float | None):
    cfg = problem.config
    horizon = cfg.init_horizon_s if horizon_s is None else horizon_s
    head = problem.subset(float(problem.true_t_s.min()) + horizon)
    lo, hi = search_region(problem.site, problem.dim, cfg.init_margin_m)
    starts = candidate_grid(lo, hi, cfg.init_grid_m)
    x_all, score = yield from dead_reckon_steps(head, starts)
    chosen = _distinct_best(x_all[:, 0, :problem.dim], score, cfg.init_keep,
                            cfg.init_start_separation * cfg.init_grid_m)
    region = Region(lo, hi, problem.dim, cfg.region_wall_m, cfg.ground_wall_m)
    refined = []
    hyps = []
    for i in chosen:
        sol = yield from lm_steps(head, x_all[i], max_iterations=cfg.max_iterations)
        refined.append({"start_m": x_all[i, 0, :problem.dim].tolist(), "score": float(score[i]),
                        "cost": sol.cost, "iterations": sol.iterations,
                        "region_penalty": region.penalty(sol.x)})
        hyps.append(region.hypothesis(sol.x, sol.cost))
    # two starts that converged to the same trajectory are one minimum
    minima = [hyps[i] for i in distinct(hyps, problem.dim, cfg.minimum_separation_m, by_rank(hyps))]
    best = minima[0]
    test = chi_square_test(head, best.cost, cfg.chi2_confidence)
    return InitResult(best.x, best.cost, test, float(head.t_s.max() - head.t_s.min()),
                      len(starts), refined, lo, hi, 0.0, head, minima)
