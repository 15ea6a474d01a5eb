"""Custom GTSAM factors of dtrack (beside the ``dtrack`` package).

- :mod:`factors.keys`: the variable keys ``P(k)``, ``V(k)``.
- :mod:`factors.bistatic_doppler`: the window-mean bistatic Doppler factor, a
  ``gtsam.CustomFactor`` per receiver and measurement.
"""

from factors.bistatic_doppler import (DopplerGeometry, doppler_error, doppler_factor,
                                      guarded_jacobian, noise_model)
from factors.keys import P, V

__all__ = ["P", "V", "DopplerGeometry", "doppler_error", "doppler_factor", "guarded_jacobian",
           "noise_model"]
