"""Figures of dtrack as PNG (matplotlib, Agg back end): trajectories with
covariance ellipses (the seed's Fig. 7), error CDFs (Fig. 8), layout-planning
maps and spectrograms.  Every function writes one file and returns its path.
"""

import matplotlib

# Headless everywhere: no display on servers or in CI.
matplotlib.use("Agg")
