"""Back end: Doppler-only trajectory estimation on a GTSAM factor graph."""
