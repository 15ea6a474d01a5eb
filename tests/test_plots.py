"""Figures: ellipse geometry, and every plot writes a readable PNG."""

import numpy as np
import pytest

from dtrack.io.tables import Track, Truth
from dtrack.plots.cdf import plot_error_cdfs
from dtrack.plots.tracks import covariance_ellipse, plot_tracks
from dtrack.sim import make_site


def test_ellipse_axes_and_orientation():
    # Variances 4 along 30 degrees, 1 across: 2-sigma full axes 8 and 4.
    a = np.deg2rad(30)
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    cov = r @ np.diag([4.0, 1.0]) @ r.T
    e = covariance_ellipse((1.0, 2.0), cov, 2.0)
    assert e.width == pytest.approx(8.0) and e.height == pytest.approx(4.0)
    assert np.mod(e.angle, 180) == pytest.approx(30.0)
    # Points on the boundary (every third vertex of the cubic Bezier path;
    # the others are control points) have Mahalanobis distance 2.
    pts = e.get_path().transformed(e.get_patch_transform()).vertices[:-1:3] - (1.0, 2.0)
    m = np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts)
    np.testing.assert_allclose(np.sqrt(m), 2.0, rtol=1e-6, atol=1e-6)


def _png(path):
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 300
    assert img[..., :3].std() > 0.05  # not blank


def test_tracks_and_cdf_figures(tmp_path):
    t = np.arange(0.0, 10.0, 0.05)
    truth = Truth(t, np.column_stack([2 * t - 10, np.sin(t) * 5, np.full_like(t, 10)]))
    est = truth.position_m[:, :2] + 0.3
    cov = np.tile(np.diag([0.04, 0.09]), (len(t), 1, 1))
    track = Track(t, est, np.zeros_like(est), cov)
    _png(plot_tracks(tmp_path / "tracks.png", truth, {"dtrack": track}, make_site("paper"), title="t"))
    err = np.random.default_rng(0).rayleigh(0.3, 500)
    _png(plot_error_cdfs(tmp_path / "cdf.png", {"dtrack": err}, {"bound": cov}))
