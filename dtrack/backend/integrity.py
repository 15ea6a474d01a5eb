r"""Integrity: the emitted covariance of several hypotheses and the protection level.

Where it sits: the online tracker (:mod:`dtrack.backend.online`) calls
:func:`mixture_covariance` at each emission while several start-up
hypotheses live, and records the alternatives; the tracker
(:mod:`dtrack.backend.tracker`) turns them into the per-instant protection
level ``hpl_m`` of track.csv / track_online.csv (:func:`protection_levels`)
and into the ``unresolved`` reason of ``trustworthy``
(:func:`unresolved_alternatives`).

The posterior of the position at one instant is modelled as a Gaussian
mixture: one mode per live hypothesis ``j``, weight ``w_j`` proportional to
``exp(-rank_j)`` (rank: cost plus region prior, a negative log posterior;
:mod:`dtrack.backend.hypotheses`), mean ``mu_j`` and covariance ``C_j``.  The
tracker emits the most probable mode's mean ``p`` (the mixture mean would sit
between a right and a wrong mode, right for neither) with

.. math::

    C = \sum_j w_j \left(C_j + (\mu_j - p)(\mu_j - p)^T\right),

the mixture's second moment about ``p`` (moment matching about the emitted
mean), so the NEES stays in its band while the modes cannot be told apart.

The protection level ``hpl_m`` is the radius ``r`` of the circle about the
emitted estimate that holds the horizontal error with probability
``1 - risk`` (:data:`HPL_PROBABILITY` = 0.999) under that mixture.

- For one Gaussian mode ``N(0, C)`` (2x2 horizontal block) it is exact: with
  ``e = C^{1/2} z``, ``z = rho u`` (``u`` uniform on the circle, ``rho^2 ~
  chi^2_2``, so ``P(rho^2 <= s) = 1 - exp(-s/2)``),

  .. math::

      P(|e| \le r) = \mathbb{E}_u \left[1 - \exp\left(-\frac{r^2}{2\, u^T C u}\right)\right],

  a smooth periodic integrand, evaluated by the trapezoid rule on
  :data:`ANGLE_NODES` angles (exact to ~1e-12) and solved for ``r`` by
  bisection (the same identity as
  :func:`dtrack.evaluate.metrics.error_cdf_from_covariances`, per instant).
  It lies between ``sqrt(chi2_1(0.999) lambda_max)`` (a degenerate
  ellipse) and ``sqrt(chi2_2(0.999) lambda_max)`` (a circle), the
  conservative bound, which it equals only for a circular covariance.
- For a mode offset by ``d_j = mu_j - p`` the circle's probability is
  bounded below with the triangle inequality, ``P(|d_j + e| <= r) >=
  P(|e| <= r - |d_j|)``, and ``r`` solves ``sum_j w_j F_j(r - |d_j|) = 1 -
  risk``: conservative (never smaller than the exact mixture radius), exact
  for one mode.

References
----------
RTCA DO-229 (SBAS MOPS), horizontal protection level; Blanch et al.,
"Advanced RAIM user algorithm description", ION GNSS 2012 (protection levels
of a mixture of fault hypotheses).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.signal import lfilter
from scipy.stats import chi2

#: Probability that the horizontal error lies within ``hpl_m``.
HPL_PROBABILITY = 0.999
#: Trapezoid nodes on the circle (the integrand is smooth and periodic).
ANGLE_NODES = 64
#: Bisection steps of the radius (relative precision 2^-60 of its bracket).
_BISECTIONS = 60


def _directional_variance(cov_m2) -> np.ndarray:
    """``u^T C u`` on :data:`ANGLE_NODES` directions, shape (..., nodes)."""
    theta = 2 * np.pi * np.arange(ANGLE_NODES) / ANGLE_NODES
    c, s = np.cos(theta), np.sin(theta)
    cov = np.asarray(cov_m2, dtype=float)
    return (cov[..., 0, 0, None] * c**2 + 2 * cov[..., 0, 1, None] * c * s + cov[..., 1, 1, None] * s**2)


def circle_probability(cov_m2, r_m) -> np.ndarray:
    """``P(|e| <= r)`` for ``e ~ N(0, C)``, ``C`` the 2x2 horizontal covariance (module doc).

    Parameters
    ----------
    cov_m2 : array_like, shape (..., 2, 2)
        Horizontal covariances, m^2 (larger blocks: their top-left 2x2).
    r_m : array_like, broadcast against ``cov_m2``'s leading shape
        Radii, m (negative radii have probability 0).

    Returns
    -------
    ndarray
        Probabilities, the leading shape of the broadcast.
    """
    cov = np.asarray(cov_m2, dtype=float)[..., :2, :2]
    var = np.maximum(_directional_variance(cov), 1e-300)
    r = np.maximum(np.asarray(r_m, dtype=float), 0.0)
    return np.mean(-np.expm1(-(r[..., None] ** 2) / (2 * var)), axis=-1)


def protection_level_m(cov_m2, probability: float = HPL_PROBABILITY) -> np.ndarray:
    """Radius about the mean of a 2-D Gaussian holding it with ``probability`` (exact).

    Parameters
    ----------
    cov_m2 : array_like, shape (..., 2, 2)
        Horizontal covariances, m^2 (larger blocks: their top-left 2x2).
    probability : float
        In (0, 1).

    Returns
    -------
    ndarray, shape (...)
        Radii, m.

    Examples
    --------
    A circular covariance of 1 m^2 gives ``sqrt(chi2_2(0.999)) = sqrt(-2 ln 0.001)``:

    >>> round(float(protection_level_m(np.eye(2))), 4)
    3.7169
    """
    return mixture_protection_level_m(np.asarray(cov_m2, dtype=float)[..., None, :2, :2],
                                      np.zeros(np.shape(cov_m2)[:-2] + (1,)),
                                      np.ones(np.shape(cov_m2)[:-2] + (1,)), probability)


def mixture_protection_level_m(cov_m2, offset_m, weight, probability: float = HPL_PROBABILITY) -> np.ndarray:
    """Protection level about the emitted estimate of a Gaussian mixture (module doc).

    Parameters
    ----------
    cov_m2 : array_like, shape (..., k, 2, 2)
        Each mode's horizontal covariance, m^2.
    offset_m : array_like, shape (..., k)
        Each mode's horizontal distance from the emitted estimate ``|mu_j - p|``, m.
    weight : array_like, shape (..., k)
        Mode weights (normalised here; a zero weight is an absent mode).
    probability : float
        In (0, 1).

    Returns
    -------
    ndarray, shape (...)
        Radii, m: exact for one mode, conservative for several.
    """
    if not 0 < probability < 1:
        raise ValueError(f"probability must lie in (0, 1), got {probability}")
    cov = np.asarray(cov_m2, dtype=float)[..., :2, :2]
    off = np.asarray(offset_m, dtype=float)
    w = np.asarray(weight, dtype=float)
    w = w / w.sum(axis=-1, keepdims=True)
    var = np.maximum(_directional_variance(cov), 1e-300)       # (..., k, nodes)
    lam = np.linalg.eigvalsh(cov)[..., -1]                      # (..., k)
    # bracket: every mode's circle radius for the whole probability, shifted by its offset
    # (each mode's circle of radius sqrt(chi2_2(p) lambda_max) holds it with at least p)
    hi = (off + np.sqrt(chi2.ppf(probability, 2) * np.maximum(lam, 0.0))).max(axis=-1) * (1 + 1e-9) + 1e-12
    lo = np.zeros_like(hi)
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        r = np.maximum(mid[..., None] - off, 0.0)               # (..., k)
        p = np.mean(-np.expm1(-(r[..., None] ** 2) / (2 * var)), axis=-1)
        ok = (w * p).sum(axis=-1) >= probability
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    return hi


def mixture_covariance(p_m, cov_m2, means_m, covs_m2, weights) -> np.ndarray:
    """Second moment about the emitted estimate ``p`` of a Gaussian mixture (module doc).

    Parameters
    ----------
    p_m : array_like, shape (d,)
        The emitted estimate (the most probable mode's mean), m.
    cov_m2 : array_like, shape (d, d)
        Its mode's covariance, m^2 (the mode whose mean is ``p``).
    means_m : array_like, shape (k, d)
        The other modes' means, m.
    covs_m2 : array_like, shape (k, d, d)
        The other modes' covariances, m^2.
    weights : array_like, shape (k + 1,)
        Weights of ``p``'s mode first, then of the others (normalised here).

    Returns
    -------
    ndarray, shape (d, d)
        ``sum_j w_j (C_j + (mu_j - p)(mu_j - p)^T)``, m^2.
    """
    p = np.asarray(p_m, dtype=float)
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu = np.asarray(means_m, dtype=float).reshape(-1, len(p))
    cs = np.asarray(covs_m2, dtype=float).reshape(-1, len(p), len(p))
    dev = mu - p
    return (w[0] * np.asarray(cov_m2, dtype=float)
            + np.einsum("k,kij->ij", w[1:], cs + dev[:, :, None] * dev[:, None, :]))


def consistency_widening(cov_m2, reference_cov_m2, separation_m) -> np.ndarray:
    r"""What a covariance ``C`` must gain to hold a reference solution's
    covariance ``C_r`` and its separation ``delta`` (both at once).

    .. math::

        W = \left[C_r + \delta \delta^T - C\right]_+ ,

    the positive part (negative eigenvalues set to 0) of the difference, so
    that ``C + W`` is at least ``C`` and at least ``C_r + delta delta^T``
    (positive semi-definite differences): in every direction its variance
    holds the reference's plus the squared separation along it (the
    solution separation of RAIM, with the reference as the fault-free
    solution), and it grows only in the directions that need it.  The online
    tracker compares its fixed-lag smoother with a re-linearised re-solve of
    the same data (:meth:`dtrack.backend.online.OnlineTracker._check_consistency`).

    Parameters
    ----------
    cov_m2 : array_like, shape (d, d)
        The covariance to widen, m^2.
    reference_cov_m2 : array_like, shape (d, d)
        The reference solution's covariance, m^2.
    separation_m : array_like, shape (d,)
        Reference estimate minus this one's, m.

    Returns
    -------
    ndarray, shape (d, d)
        ``W``, m^2 (symmetric positive semi-definite; NaN where an input is not finite).

    Examples
    --------
    A reference twice as wide along x, 3 m away along y:

    >>> consistency_widening(np.eye(2), np.diag([2.0, 1.0]), np.array([0.0, 3.0])).round(12)
    array([[1., 0.],
           [0., 9.]])
    """
    c = np.asarray(cov_m2, dtype=float)
    delta = np.asarray(separation_m, dtype=float).reshape(-1)
    m = np.asarray(reference_cov_m2, dtype=float) + np.outer(delta, delta) - c
    if not np.all(np.isfinite(m)):
        return np.full_like(c, np.nan)
    lam, vec = np.linalg.eigh(0.5 * (m + m.T))
    return (vec * np.maximum(lam, 0.0)) @ vec.T


def hypothesis_weights(ranks) -> np.ndarray:
    """Posterior weights ``exp(-rank)``, normalised (ranks: negative log posteriors)."""
    r = np.asarray(ranks, dtype=float)
    w = np.exp(-(r - r.min()))
    return w / w.sum()


def unresolved_margin(probability: float = HPL_PROBABILITY) -> float:
    """Rank margin within which an alternative still matters: ``ln(1 / risk)``.

    An alternative ranked ``delta`` above the best has relative weight
    ``exp(-delta)``; above the integrity risk ``1 - probability`` it can
    hold the error outside a single-mode protection level, so the track is
    ambiguous at that level (ln 1000 = 6.9 for 0.999).
    """
    return float(np.log(1.0 / (1.0 - probability)))


def unresolved_alternatives(hypotheses, best_index: int, dim: int, min_separation_m: float,
                            probability: float = HPL_PROBABILITY) -> list[tuple[int, float, float]]:
    """Alternatives that the data do not rule out at the integrity risk.

    Parameters
    ----------
    hypotheses : sequence of Hypothesis
        Solved on the same data (``x`` on the same grid where they overlap).
    best_index : int
        The one the track follows.
    dim : int
    min_separation_m : float
        Alternatives closer than this everywhere are the same track.
    probability : float

    Returns
    -------
    list of (index, rank difference, largest separation m)
        Those within :func:`unresolved_margin` of the best and apart from it.
    """
    best = hypotheses[best_index]
    margin = unresolved_margin(probability)
    out = []
    for j, h in enumerate(hypotheses):
        if j == best_index or not np.isfinite(h.rank):
            continue
        delta = float(h.rank - best.rank)
        n = min(len(h.x), len(best.x))
        if n == 0:
            continue
        sep = float(np.linalg.norm(h.x[:n, :dim] - best.x[:n, :dim], axis=1).max())
        if delta <= margin and sep > min_separation_m:
            out.append((j, delta, sep))
    return out


def track_protection_levels(position_m, cov_m2, step_s: float, hypotheses=(), best_index: int = 0,
                            probability: float = HPL_PROBABILITY) -> np.ndarray:
    """``hpl_m`` of a smoothed track: of its covariance, and of the hypotheses
    still alive at the end when there are several.

    Parameters
    ----------
    position_m : ndarray (n, d)
        The track's positions on its grid, m.
    cov_m2 : ndarray (n, d, d)
        Their covariances, m^2 (every mode's, as in :func:`mixture_covariance`).
    step_s : float
        Grid spacing, s (an alternative shorter than the track is continued
        at constant velocity).
    hypotheses : sequence of Hypothesis
        Solved on the same grid from state 0; weights from their ranks.
    best_index : int
        The one the track is (its offset is 0 by definition).
    probability : float

    Returns
    -------
    ndarray (n,), m
    """
    pos = np.asarray(position_m, dtype=float)
    n, d = pos.shape
    cov = np.asarray(cov_m2, dtype=float)[:, :2, :2]
    hyps = [h for h in hypotheses]
    ranks = np.array([h.rank for h in hyps], dtype=float)
    if len(hyps) < 2 or not np.all(np.isfinite(ranks)):
        return protection_level_m(cov, probability)
    w = hypothesis_weights(ranks)
    offset = np.zeros((n, len(hyps)))
    k = np.arange(n)
    for j, h in enumerate(hyps):
        if j == best_index:
            continue
        x = np.asarray(h.x, dtype=float)
        last = np.minimum(k, len(x) - 1)
        mu = x[last, :d] + ((k - last) * step_s)[:, None] * x[last, d:2 * d]
        offset[:, j] = np.linalg.norm((mu - pos)[:, :2], axis=1)
    return mixture_protection_level_m(np.repeat(cov[:, None], len(hyps), axis=1), offset,
                                      np.broadcast_to(w, (n, len(hyps))), probability)


def variance_factors(t_rows_s, t_meas_s, normalised_residuals, window_s: float,
                     centred: bool = False) -> np.ndarray:
    r"""A posteriori variance factor of the Dopplers near each instant, at least 1.

    ``f_k = max(1, mean(r_i^2))`` over the Dopplers ``i`` stamped in
    ``(t_k - window_s, t_k]`` (``centred``: within ``window_s / 2`` of
    ``t_k``), ``r_i`` their residuals in noise sigmas.  Least squares scales
    a covariance by this factor when the residuals say the noise (or the
    model, or the mode) is worse than assumed (the a posteriori variance of
    unit weight; the fault detection of RAIM tests the same sum): a track
    on a wrong local minimum, or a receiver following another echo, fits its
    Dopplers badly and its covariance grows with the misfit instead of
    staying small.  It never shrinks a covariance.

    The tracker uses :func:`long_run_variance_factors` instead, which counts
    the residuals' correlation in time; this is its special case for
    residuals that are white (blocks of one Doppler).

    Parameters
    ----------
    t_rows_s : array_like, shape (n,)
        The track's instants, s.
    t_meas_s : array_like, shape (m,)
        The Dopplers' stamps, s (any order).
    normalised_residuals : array_like, shape (m,)
        Their residuals divided by their sigma.
    window_s : float
        Look-back (or, centred, width) of the window, s.
    centred : bool

    Returns
    -------
    ndarray, shape (n,)
        Factors >= 1 (1 where no Doppler falls in the window).
    """
    t = np.asarray(t_meas_s, dtype=float)
    order = np.argsort(t, kind="stable")
    t = t[order]
    r2 = np.asarray(normalised_residuals, dtype=float)[order] ** 2
    cum = np.concatenate([[0.0], np.cumsum(r2)])
    rows = np.asarray(t_rows_s, dtype=float)
    hi_t = rows + (window_s / 2 if centred else 0.0)
    lo_t = hi_t - window_s
    hi = np.searchsorted(t, hi_t + 1e-9, side="right")
    lo = np.searchsorted(t, lo_t + 1e-9, side="right")
    n = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, (cum[hi] - cum[lo]) / np.maximum(n, 1), 1.0)
    return np.maximum(mean, 1.0)


def long_run_variance_factors(t_rows_s, t_meas_s, group, normalised_residuals, window_s: float,
                              block_s: float, centred: bool = False) -> np.ndarray:
    r"""Variance factor of the Dopplers near each instant with their correlation in
    time counted (batch means), at least 1.

    Over the Dopplers ``i`` of the window (as in :func:`variance_factors`), each
    receiver's normalised residuals are summed in consecutive blocks ``b`` of
    ``block_s`` (counted back from the window's end), and

    .. math::

        f_k = \max\left(1, \frac{\sum_b S_b^2}{\sum_b n_b},
        \frac{\sum_i r_i^2}{\sum_b n_b}\right), \qquad S_b = \sum_{i \in b} r_i ,

    ``n_b`` the block's count.  For residuals that fit the noise model (white
    in units of their sigma) ``E[S_b^2] = n_b`` and ``f = 1``; for residuals
    with variance ``s^2`` correlated over ``tau`` Dopplers it is about
    ``s^2 tau`` (the long-run variance, the batch-means estimator of the
    integrated autocorrelation time), and a bias shared by a block counts in
    full.  This is the factor a track's covariance needs: a smoother averages
    many consecutive Dopplers, and errors that move slowly (the vertical
    motion of a "fixed-altitude" multirotor seen through each receiver's
    vertical sensitivity; a track on a wrong minimum) do not average out, so
    the mean square alone (:func:`variance_factors`) understates them by
    ``tau``.  Blocks mix receivers never (their misfits differ in sign and
    size); a receiver's correlation longer than ``block_s`` is cut there.
    Never below the mean square (:func:`variance_factors`): a fitted
    track's residuals are high-passed (the fit takes up their slow part), so
    within a block they can be negatively correlated and their block sums
    understate a misfit that the mean square shows (seeds 2, 30 and 32 of
    the scenes bench were narrower with the block sums alone).

    Parameters
    ----------
    t_rows_s : array_like, shape (n,)
        The track's instants, s.
    t_meas_s : array_like, shape (m,)
        The Dopplers' stamps, s (any order).
    group : array_like of int, shape (m,)
        Each Doppler's receiver index.
    normalised_residuals : array_like, shape (m,)
        Their residuals divided by their sigma.
    window_s : float
        Look-back (or, centred, width) of the window, s.
    block_s : float
        Length of a block, s (> 0).
    centred : bool

    Returns
    -------
    ndarray, shape (n,)
        Factors >= 1 (1 where no Doppler falls in the window).

    References
    ----------
    W. K. Newey and K. D. West, "A simple, positive semi-definite,
    heteroskedasticity and autocorrelation consistent covariance matrix",
    Econometrica 55, 1987; batch means: G. S. Fishman, "Principles of
    Discrete Event Simulation", Wiley, 1978.
    """
    if not block_s > 0:
        raise ValueError(f"block_s must be > 0, got {block_s}")
    t = np.asarray(t_meas_s, dtype=float)
    order = np.argsort(t, kind="stable")
    t = t[order]
    g = np.asarray(group, dtype=int)[order]
    r = np.asarray(normalised_residuals, dtype=float)[order]
    rows = np.asarray(t_rows_s, dtype=float)
    hi_t = rows + (window_s / 2 if centred else 0.0)
    hi = np.searchsorted(t, hi_t + 1e-9, side="right")
    lo = np.searchsorted(t, hi_t - window_s + 1e-9, side="right")
    n_blocks = int(np.ceil(window_s / block_s - 1e-9)) + 1
    n_groups = int(g.max()) + 1 if len(g) else 1
    out = np.ones(len(rows))
    for k in range(len(rows)):
        a, b = lo[k], hi[k]
        if b <= a:
            continue
        blk = np.minimum(((hi_t[k] + 1e-9 - t[a:b]) // block_s).astype(int), n_blocks - 1)
        cell = g[a:b] * n_blocks + blk
        s = np.bincount(cell, weights=r[a:b], minlength=n_groups * n_blocks)
        out[k] = max(1.0, float(np.sum(s ** 2)) / (b - a), float(np.sum(r[a:b] ** 2)) / (b - a))
    return out


def causal_normalised_residuals(problem, t_rows_s, position_m, velocity_mps
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each Doppler's residual at the causal estimate of its own instant, in sigmas.

    The instantaneous Doppler of the estimate emitted at the Doppler's stamp
    (on the grid) against the measured one: only what was known then
    (the window-mean differs from it by the window's curvature, negligible
    next to a misfit).  Dopplers before the first estimate are left out.

    Parameters
    ----------
    problem : dtrack.backend.graph.Problem
        The segment's problem (its Dopplers, sigmas, geometry and grid).
    t_rows_s, position_m, velocity_mps : ndarray (n,), (n, d), (n, d)
        The causal estimates (grid instants), s, m, m/s.

    Returns
    -------
    t_s : ndarray (m,)
        Stamps of the Dopplers scored, s.
    r : ndarray (m,)
        Their residuals divided by their sigma.
    receiver : ndarray of int (m,)
        Their receiver indices.
    """
    from dtrack.geometry import bistatic_doppler_hz, lift_planar, lift_planar_velocity
    rows = np.asarray(t_rows_s, dtype=float)
    if not len(rows):
        return np.empty(0), np.empty(0), np.empty(0, dtype=int)
    t = np.asarray(problem.t_s, dtype=float)
    j = np.clip(np.searchsorted(rows, t), 0, len(rows) - 1)
    j_prev = np.clip(j - 1, 0, len(rows) - 1)
    j = np.where(np.abs(rows[j_prev] - t) < np.abs(rows[j] - t), j_prev, j)
    ok = np.abs(rows[j] - t) <= 0.5 * problem.grid.step_s + 1e-9
    p = np.asarray(position_m, dtype=float)[j[ok]]
    v = np.asarray(velocity_mps, dtype=float)[j[ok]]
    if p.shape[1] == 2:
        p, v = lift_planar(p, problem.site.target_altitude_m), lift_planar_velocity(v)
    f = bistatic_doppler_hz(p, v, problem.illuminator_m[ok], problem.receiver_m[ok], problem.wavelength_m[ok])
    return (t[ok], (f - np.asarray(problem.doppler_hz)[ok]) / np.asarray(problem.sigma_hz)[ok],
            np.asarray(problem.receiver_index)[ok])


#: Draws of the vertical motion for :func:`vertical_consider_covariance`.
CONSIDER_DRAWS = 256


def ou_window_means(t_s, window_s: float, sigma_mps: float, tau_s: float, draws: int,
                    rng: np.random.Generator) -> np.ndarray:
    r"""Draws of the mean of a zero-mean Gauss-Markov (OU) velocity over each window.

    ``v`` is drawn exactly on a grid of step ``h = window_s / 10`` (``v_0 ~
    N(0, sigma^2)``, ``v_j = a v_{j-1} + sigma sqrt(1 - a^2) w_j``, ``a =
    exp(-h / tau)``, so ``E[v(t) v(t + s)] = sigma^2 exp(-|s| / tau)``), and
    averaged over ``[t_i - T/2, t_i + T/2]`` by the trapezoid rule (its
    variance is then :meth:`~dtrack.backend.models.VerticalMotion.window_variance_mps2`
    to O(h^2)); ``window_s = 0``: ``v(t_i)`` itself.

    Parameters
    ----------
    t_s : array_like, shape (m,)
        Window centres, s.
    window_s : float
        Window length ``T``, s.
    sigma_mps, tau_s : float
        The process's standard deviation (m/s) and correlation time (s).
    draws : int
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (m, draws)
        m/s.
    """
    t = np.asarray(t_s, dtype=float)
    T = float(window_s)
    if T > 0:
        h = T / 10.0
        u = np.arange(t.min() - T / 2 - h, t.max() + T / 2 + 2 * h, h)
    else:
        u = np.unique(t)
    a = np.exp(-np.diff(u) / tau_s)
    x = rng.standard_normal((len(u), draws)) * sigma_mps
    x[1:] *= np.sqrt(1.0 - a ** 2)[:, None]
    if T > 0:   # a uniform grid: the recursion v_j = a v_{j-1} + x_j as one filter
        v = lfilter([1.0], [1.0, -float(a[0]) if len(a) else 0.0], x, axis=0)
    else:
        v = x
        for j in range(1, len(u)):
            v[j] += a[j - 1] * v[j - 1]
    if T <= 0:
        return v[np.searchsorted(u, t)]
    cum = np.concatenate([np.zeros((1, draws)), np.cumsum(0.5 * (v[1:] + v[:-1]) * h, axis=0)])
    lo = (t - T / 2 - u[0]) / h
    hi = (t + T / 2 - u[0]) / h

    def integral(s):
        j = np.clip(np.floor(s).astype(int), 0, len(u) - 2)
        f = (s - j)[:, None]
        # the trapezoid's integral of the linear interpolant up to a fraction f of cell j
        return cum[j] + h * (f * v[j] + 0.5 * f ** 2 * (v[j + 1] - v[j]))

    return (integral(hi) - integral(lo)) / T


def vertical_consider_covariance(problem, x, sigma_mps: float, tau_s: float, draws: int = CONSIDER_DRAWS,
                                 seed: int = 0) -> np.ndarray:
    r"""What an unmodelled vertical velocity adds to a 2-D track's covariance
    (a consider covariance).

    Tracking at a known altitude takes ``v_z = 0``; a multirotor's ``v_z`` is a
    zero-mean Gauss-Markov process (:class:`~dtrack.backend.models.VerticalMotion`)
    that adds ``g_i m_i`` to Doppler ``i`` (``g_i = dh/dv_z`` at the track,
    :meth:`~dtrack.backend.graph.Problem.vertical_gains`; ``m_i`` the
    window mean of ``v_z``), one ``v_z`` for all receivers of an instant and
    correlated over ``tau``.  At the optimum of the whitened problem ``(A, b)``
    (:meth:`~dtrack.backend.graph.Problem.linearize`, ``H = A^T A``) that error
    moves the estimate by

    .. math::

        \delta x = H^{-1} A_D^T\, \mathrm{diag}(s_i g_i)\, m, \qquad
        C_c = \mathrm{E}[\delta x\, \delta x^T] = S\, \Sigma_m\, S^T ,\quad
        S = H^{-1} A_D^T \mathrm{diag}(s_i g_i)

    (``A_D`` the Doppler rows, ``s_i = sqrt(w_i) / sigma_i`` their whitening,
    ``Sigma_m`` the covariance of the window means).  The smoother averages
    many consecutive Dopplers, so a slow ``v_z`` does not average out and the
    track takes it up as a bias: the solver's covariance ``H^{-1}`` does not
    hold it, and the residuals do not show it (the track absorbed it).  The
    diagonal blocks of ``C_c`` are estimated from ``draws`` draws of ``m``
    (:func:`ou_window_means`; one banded solve each), their relative
    standard error ``sqrt(2 / draws)`` (9 % for 256); the generator's seed is
    fixed, so a track's covariance is reproducible.

    Parameters
    ----------
    problem : dtrack.backend.graph.Problem
        2-D, no free clock offsets.
    x : ndarray, shape (n, 4)
        The solution.
    sigma_mps, tau_s : float
        The vertical velocity's standard deviation (m/s) and correlation time (s).
    draws : int
    seed : int

    Returns
    -------
    ndarray, shape (n, 4, 4)
        Per state, the covariance of ``[p, v]`` it adds, m^2, m^2/s, m^2/s^2.

    References
    ----------
    S. F. Schmidt, "Application of state-space methods to navigation
    problems", Advances in Control Systems 3, 1966 (consider parameters);
    B. D. Tapley, B. E. Schutz, G. H. Born, "Statistical Orbit
    Determination", Elsevier, 2004, section 6.2 (consider covariance).
    """
    from dtrack.backend.graph import robust_weight_and_loss
    if problem.dim != 2 or problem.n_clock:
        raise ValueError("vertical_consider_covariance: a 2-D problem without free clock offsets")
    n, s, m = problem.n_states, problem.state_size, problem.n_measurements
    if sigma_mps <= 0 or m == 0:
        return np.zeros((n, s, s))
    # H as the solvers have it (block rows, banded); A_D^T from the Doppler terms
    A, _, _ = problem.linearize_blocks(x)
    chol = problem.information(A).cholesky(overwrite=True)
    del A
    err, terms = problem.doppler_residuals(x)
    w, _ = robust_weight_and_loss(err / problem.sigma_hz, problem.config.robust, problem.config.robust_k)
    scale = np.sqrt(w) / problem.sigma_hz
    d, lay = problem.dim, problem.layout
    index = (lay.start_index, lay.start_index, lay.end_index, lay.end_index)
    roles = problem._doppler_roles()
    rows = np.concatenate([np.repeat(np.arange(m), d) for _ in roles])
    cols = np.concatenate([(index[r][:, None] * s + (r % 2) * d + np.arange(d)[None]).ravel() for r in roles])
    vals = np.concatenate([(terms[r] * scale[:, None]).ravel() for r in roles])
    A_dt = sp.csr_matrix((vals, (cols, rows)), shape=(n * s, m))
    gain = scale * problem.vertical_gains(x)
    rng = np.random.default_rng(seed)
    out = np.zeros((n, s, s))
    chunk = 32
    for k0 in range(0, draws, chunk):
        k = min(chunk, draws - k0)
        mean = ou_window_means(problem.t_s, problem.layout.window_s, sigma_mps, tau_s, k, rng)
        dx = chol.solve(A_dt @ (gain[:, None] * mean)).reshape(n, s, k)
        out += np.einsum("nik,njk->nij", dx, dx)
    out /= draws
    return 0.5 * (out + np.swapaxes(out, 1, 2))
