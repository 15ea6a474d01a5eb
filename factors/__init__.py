"""Custom GTSAM factors of dtrack (beside the ``dtrack`` package).

- :mod:`factors.keys`: the variable keys ``P(k)``, ``V(k)``, ``C(r)``.
- :mod:`factors.bistatic_doppler`: the window-mean bistatic Doppler factor, a
  ``gtsam.CustomFactor`` per receiver and measurement (or several stacked in one).

It depends on :mod:`dtrack.geometry` only; :mod:`dtrack.backend` builds on it.
"""

from factors.bistatic_doppler import (ROBUST_LOSSES, DopplerGeometry, clocked_doppler_factor, doppler_error,
                                      doppler_factor, guarded_jacobian, noise_model, predict_doppler_point,
                                      stacked_doppler_factor, stacked_noise_model)
from factors.keys import C, P, V

__all__ = ["C", "P", "V", "ROBUST_LOSSES", "DopplerGeometry", "clocked_doppler_factor", "doppler_error", "doppler_factor",
           "guarded_jacobian", "noise_model", "predict_doppler_point", "stacked_doppler_factor", "stacked_noise_model"]
