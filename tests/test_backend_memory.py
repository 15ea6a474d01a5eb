"""The final smoothing of an online segment keeps one problem at a time (issue 15).

While the outlier rejection's re-solve runs (the final smoothing's peak on a
long flight: the band, the marginals), no reference to the whole online
problem, its vertical or calibrated versions, or the arrays they share is
left: only the inliers' problem (a Doppler table of its own).
"""

from __future__ import annotations

import gc
import weakref

import numpy as np

from dtrack.backend import tracker as T
from dtrack.backend.config import BackendConfig
from dtrack.backend.online import OnlineTracker
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers
from dtrack.types import DopplerMeasurements, batches_from_measurements


def _case():
    site, f, rng = Scenario("L", "paper", 2).build()
    meas, _, _ = simulate_dopplers(site, f, rng, DopplerSimConfig(outlier_fraction=0.05))
    keep = meas.t_s <= 9.0
    return site, DopplerMeasurements(meas.t_s[keep], meas.receiver[keep], meas.doppler_hz[keep])


def test_the_whole_problem_is_freed_before_the_inliers_re_solve(monkeypatch):
    site, meas = _case()
    finish, solve = OnlineTracker.finish, T.solve_inliers
    seen = {}

    def watched_finish(self, smooth=True):
        online, smoothed = finish(self, smooth)
        # arrays of the whole problem that every later problem of it shares (replace)
        seen["whole"] = [weakref.ref(online.problem.illuminator_m), weakref.ref(online.problem.t_s)]
        return online, smoothed

    def watched_solve(problem, x, config):
        gc.collect()
        seen["alive"] = [r() is not None for r in seen["whole"]]
        seen["own"] = problem.illuminator_m is not None
        return solve(problem, x, config)

    monkeypatch.setattr(OnlineTracker, "finish", watched_finish)
    monkeypatch.setattr(T, "solve_inliers", watched_solve)
    res = T.run_online(site, batches_from_measurements(meas), BackendConfig())
    assert res.rejected > 0  # the inliers' problem is a new one
    assert seen["alive"] == [False, False] and seen["own"]
    # the result's online part holds the final problem, not the whole one
    assert res.online.problem is res.problem


def test_handing_the_problem_over_gives_the_same_final_solve():
    """``_with_clocks`` with the problem handed over (a one-element list, emptied) and
    with it passed as is: bit for bit the same states, covariances and rejections."""
    site, meas = _case()
    cfg = T.resolve_noise(BackendConfig(), capture=False)
    pr = T.build_problem(site, meas, cfg)
    init = T.initialise(pr)
    x = T.solve_batch(pr, T.extend_by_dead_reckoning(pr, init.x), covariances=False).solution.x
    a = T._with_clocks(site, meas, pr, x, cfg)
    handed = [pr]
    b = T._with_clocks(site, meas, handed, x, cfg)
    assert handed == []
    assert a[2] == b[2] > 0
    np.testing.assert_array_equal(a[1].solution.x, b[1].solution.x)
    np.testing.assert_array_equal(a[1].covariance, b[1].covariance)
