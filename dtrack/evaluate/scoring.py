"""Scoring a tracker run against the truth: the evaluation of one case.

Where it sits: :func:`dtrack.pipeline.track_case` writes :func:`truth_metrics`
into ``summary.json`` when a case has truth.csv; the suite
(:mod:`dtrack.evaluate.suite`) scores the causal track with the same
:func:`causal_scores`; the plots and the front-end checks compare Dopplers
with :func:`true_window_mean_doppler_hz`.

The true Doppler of a window is defined in :mod:`dtrack.evaluate.truth_doppler`.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from dtrack.backend.bound import Bound, cramer_rao_bound
from dtrack.backend.noise import overlap_factor
from dtrack.evaluate.metrics import (bound_error_quantile_m, chi2_band, error_quantile_m, nees,
                                     position_errors_m, rmse_m, truth_at)
# re-exported: the scoring's callers find them here
from dtrack.evaluate.truth_doppler import true_window_mean_doppler_hz, truth_covers_windows  # noqa: F401
from dtrack.types import Track, Truth


def causal_scores(track: Track, truth: Truth, bound: Bound, t_start_s: float, after_s: float) -> dict:
    """The causal (online) track against the filtering bound, after a start-up.

    Only instants at least ``after_s`` after ``t_start_s`` (the first Doppler)
    count: before that the online tracker is still starting up.

    Returns
    -------
    dict
        ``causal_p50_m``, ``causal_p90_m``, ``filtering_bound_p90_m`` (NaN,
        or None for the p50, when no instant counts) and
        ``ratio_p90_to_filtering_bound``.
    """
    t, err = position_errors_m(track, truth)
    after = t >= t_start_s + after_s - 1e-9
    if not after.any():
        return {"causal_p50_m": None, "causal_p90_m": float("nan"), "filtering_bound_p90_m": float("nan"),
                "ratio_p90_to_filtering_bound": float("nan")}
    k = np.clip(np.rint((t[after] - bound.t_s[0]) / bound.step_s).astype(int), 0, len(bound.t_s) - 1)
    fb90 = float(bound_error_quantile_m(bound.filtering_cov_m2[k], 0.9))
    p90 = float(error_quantile_m(err[after], 0.9))
    return {"causal_p50_m": float(error_quantile_m(err[after], 0.5)), "causal_p90_m": p90,
            "filtering_bound_p90_m": fb90, "ratio_p90_to_filtering_bound": p90 / fb90}


def integrity_scores(track: Track, truth: Truth, t_from_s: float = -np.inf) -> dict:
    """Does the track's own account of its error hold (instants from ``t_from_s`` on)?

    Returns
    -------
    dict
        ``instants``; ``beyond_3_sigma_fraction``: the share of instants whose
        error along x or along y exceeds 3 of the emitted standard deviations
        along that axis (a calibrated Gaussian: at most 0.54 %, 2-D; 0.81 %, 3-D);
        ``nees_above_chi2_999_fraction``: the share whose NEES exceeds its
        chi-square 99.9 % point (calibrated: 0.1 %); and, when the track has
        ``hpl_m``, ``hpl_coverage``: the share whose horizontal error is within
        it (target >= 0.999) and ``hpl_p50_m``.
    """
    inside, ref = truth_at(track, truth)
    keep = track.t_s[inside] >= t_from_s - 1e-9
    e = (track.position_m[inside] - ref)[keep]
    cov = track.covariance_m2[inside][keep]
    d = track.dim
    if not len(e):
        return {"instants": 0}
    sig = np.sqrt(np.maximum(np.einsum("nii->ni", cov), 1e-300))
    ne = np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])
    out = {"instants": int(len(e)),
           "beyond_3_sigma_fraction": float(np.mean(np.any(np.abs(e) > 3 * sig, axis=1))),
           "nees_above_chi2_999_fraction": float(np.mean(ne > chi2.ppf(0.999, d)))}
    if "hpl_m" in track.extra:
        hpl = np.asarray(track.extra["hpl_m"], dtype=float)[inside][keep]
        out["hpl_coverage"] = float(np.mean(np.linalg.norm(e[:, :2], axis=1) <= hpl))
        out["hpl_p50_m"] = float(np.median(hpl))
    return out


def truth_metrics(result, site, measurements, truth: Truth, config) -> dict:
    """Position errors, NEES and ratios to the bound of a tracker run (for summary.json).

    Parameters
    ----------
    result : dtrack.backend.tracker.TrackerResult
    site : Site
    measurements : DopplerMeasurements
        The Dopplers the tracker was given.
    truth : Truth
    config : BackendConfig
        The configuration the tracker ran with (noise resolved).

    Returns
    -------
    dict
        ``p50_m``, ``p90_m``, ``max_m``, ``rmse_m``, NEES statistics,
        ``bound_p90_m`` and ``ratio_p90_to_bound``; ``doppler``
        (:func:`measured_doppler_noise`) where the truth allows; ``online``
        (:func:`causal_scores`) for an online run.
    """
    problem = result.problem
    track = result.track
    d = problem.dim
    if truth.dim < d:
        return {"note": f"truth.csv is {truth.dim}-D, the track {d}-D: not compared"}
    _, err = position_errors_m(track, truth)
    out = {"p50_m": error_quantile_m(err, 0.5), "p90_m": error_quantile_m(err, 0.9),
           "max_m": float(np.max(err)), "rmse_m": rmse_m(err)}
    ne = nees(track, truth)
    lo, hi = chi2_band(d, 1)
    out["nees_mean"] = float(np.mean(ne))
    out["nees_in_band_fraction"] = float(np.mean((ne >= lo) & (ne <= hi)))
    out["nees_band_95"] = [lo, hi]
    # the bound on the same grid, noise model and motion the tracker used
    # (the per-Doppler sigma of its factors: inflated by the overlap under
    # noise_model = overlap)
    sigma = float(problem.noise_sigma[0])
    bound = cramer_rao_bound(site, measurements, truth, noise_hz=sigma,
                             window_s=config.window_s, motion=problem.motion,
                             step_s=problem.grid.step_s, filtering=result.online is not None)
    b90 = bound_error_quantile_m(bound.smoothing_cov_m2, 0.9)
    out["bound_p90_m"] = b90
    out["ratio_p90_to_bound"] = out["p90_m"] / b90
    out["integrity"] = integrity_scores(track, truth)
    out["tracker_sigma_hz"] = sigma
    out["bound_noise_model"] = config.noise_model
    if truth.dim == 3 or site.is_planar:
        out["doppler"] = measured_doppler_noise(site, measurements, truth, config, problem, out["p90_m"])
    if result.online is not None:
        out["online"] = causal_scores(result.causal_track, truth, bound, float(measurements.t_s.min()),
                                      config.startup_s)
        out["online"]["after_s"] = config.startup_s
        out["online"]["integrity"] = integrity_scores(result.causal_track, truth,
                                                      float(measurements.t_s.min()) + config.startup_s)
    return out


def measured_doppler_noise(site, measurements, truth: Truth, config, problem, p90_m: float) -> dict:
    """The Dopplers' error against the truth's window means, and the bound at that noise.

    Each Doppler is compared with :func:`true_window_mean_doppler_hz`.
    ``bound_p90_*`` are the bound's p90 with the measured RMSE as the noise,
    treated as independent per Doppler (``iid``) and with the overlap's
    effective variance (``overlap``), which is the honest one for smoothed or
    overlapping-window Dopplers; ``ratio_p90_to_bound_*`` divide ``p90_m``
    (the track's) by them.
    """
    t = measurements.t_s
    if t.size == 0 or not np.all(truth_covers_windows(truth, t, config.window_s)):
        return {"note": "truth.csv does not cover every window: Doppler noise not measured"}
    f_true = true_window_mean_doppler_hz(site, truth, t, measurements.receiver_indices(site.receiver_ids),
                                         config.window_s)
    err = measurements.doppler_hz - f_true
    rmse = float(np.sqrt(np.mean(err ** 2)))
    out = {"rmse_hz": rmse, "bias_hz": float(np.mean(err)),
           "p95_abs_hz": float(np.percentile(np.abs(err), 95))}
    n = overlap_factor(config.window_s, problem.grid.step_s)
    for name, sigma in (("iid", rmse), ("overlap", rmse * np.sqrt(n))):
        b = cramer_rao_bound(site, measurements, truth, noise_hz=sigma, window_s=config.window_s,
                             motion=problem.motion, step_s=problem.grid.step_s, filtering=False)
        b90 = bound_error_quantile_m(b.smoothing_cov_m2, 0.9)
        out[f"bound_p90_{name}_m"] = b90
        out[f"ratio_p90_to_bound_{name}"] = p90_m / b90
    return out
