"""The true Doppler of each CAF window, from truth.csv.

The true Doppler of a window is the chord of the true path length over it
(:func:`dtrack.geometry.window_mean_doppler_hz`), the true path being the
cubic spline through truth.csv (:meth:`dtrack.types.Truth.spline`), the same
interpolation the bound (:func:`dtrack.backend.bound.true_states`) and the
position errors (:func:`dtrack.evaluate.metrics.position_errors_m`) use.

Its own module, light to import (NumPy, the geometry and the shared types;
SciPy's spline only when called), because the front end's spectrograms draw
it: :mod:`dtrack.evaluate.scoring` (SciPy statistics, the bound) re-exports
both functions for the scoring.
"""

from __future__ import annotations

import numpy as np

from dtrack.geometry import bistatic_doppler_hz, lift_planar, lift_planar_velocity, window_mean_doppler_hz
from dtrack.types import Truth


def true_window_mean_doppler_hz(site, truth: Truth, t_s, receiver_index, window_s: float) -> np.ndarray:
    """The noise-free Doppler of each window according to the truth (module doc).

    Parameters
    ----------
    site : Site
    truth : Truth
        2-D truth is lifted to the site's ``target_altitude_m`` (0 when the
        site has none); 3-D truth is used as it is.
    t_s : array_like, shape (m,)
        Window centres, s; the windows must lie inside the truth's span.
    receiver_index : array_like of int, shape (m,) or int
        Index into ``site.receivers`` of each window's receiver.
    window_s : float
        0 gives the instantaneous Doppler (the spline's derivative as velocity).

    Returns
    -------
    ndarray, shape (m,), Hz
    """
    spline = truth.spline()
    t = np.asarray(t_s, dtype=float)
    altitude_m = site.target_altitude_m or 0.0

    def position(tt):
        p = spline(tt)
        return p if p.shape[-1] == 3 else lift_planar(p, altitude_m)

    arrays = site.receiver_arrays()
    i = np.asarray(receiver_index, dtype=int)
    tx, rx, lam = arrays.illuminator_m[i], arrays.receiver_m[i], arrays.wavelength_m[i]
    if window_s > 0:
        half = window_s / 2
        return window_mean_doppler_hz(position(t - half), position(t + half), tx, rx, lam, window_s)
    v = spline(t, 1)
    return bistatic_doppler_hz(position(t), v if v.shape[-1] == 3 else lift_planar_velocity(v), tx, rx, lam)


def truth_covers_windows(truth: Truth, t_s, window_s: float, tol_s: float = 1e-6) -> np.ndarray:
    """Which windows centred at ``t_s`` lie inside the truth's time span."""
    t = np.asarray(t_s, dtype=float)
    half = window_s / 2
    return (t - half >= truth.t_s[0] - tol_s) & (t + half <= truth.t_s[-1] + tol_s)
