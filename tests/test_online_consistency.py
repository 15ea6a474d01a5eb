"""The online tracker's consistency re-solve (issue 9): the emitted covariance
holds a re-linearised solve of the same data and its distance from the
fixed-lag smoother (``OnlineTracker._check_consistency``).

The widening is checked against its definition on random matrices, and the
tracker against the truth on a scene whose fixed-lag marginal was measured
overconfident (scenes bench seed 2: 87 % of the causal instants beyond 3
emitted sigmas before, the smoother 3-7 m off for 30 s with sigma 0.7-1 m).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.integrity import HPL_PROBABILITY, consistency_widening  # noqa: E402
from dtrack.backend.noise import resolve_noise  # noqa: E402
from dtrack.backend.online import OnlineTracker  # noqa: E402
from dtrack.sim import DopplerSimConfig, simulate_dopplers  # noqa: E402
from dtrack.sim.scenes import draw_scene  # noqa: E402
from dtrack.types import batches_from_measurements  # noqa: E402


def _random_spd(rng, d):
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.05 * np.eye(d)


@pytest.mark.parametrize("d", [2, 3])
def test_widening_holds_the_reference_and_the_separation_and_no_more(d):
    rng = np.random.default_rng(7)
    for _ in range(200):
        c, ref = _random_spd(rng, d), _random_spd(rng, d)
        delta = rng.normal(size=d) * rng.choice([0.0, 0.3, 3.0])
        w = consistency_widening(c, ref, delta)
        np.testing.assert_allclose(w, w.T, atol=1e-12)
        assert np.linalg.eigvalsh(w).min() >= -1e-10                                   # only widens
        assert np.linalg.eigvalsh(c + w - ref - np.outer(delta, delta)).min() >= -1e-10  # holds both
        # in every direction u: u^T (C + W) u >= u^T C_r u + (u . delta)^2, an independent check
        u = rng.normal(size=(64, d))
        lhs = np.einsum("ni,ij,nj->n", u, c + w, u)
        rhs = np.einsum("ni,ij,nj->n", u, ref, u) + (u @ delta) ** 2
        assert np.all(lhs >= rhs - 1e-9 * np.abs(rhs).max())
        # a covariance that already holds them is left as it is
        np.testing.assert_allclose(consistency_widening(ref + np.outer(delta, delta) + _random_spd(rng, d),
                                                        ref, delta), 0.0, atol=1e-10)
    # commuting (diagonal) matrices: the positive part per axis
    np.testing.assert_allclose(consistency_widening(np.diag([1.0, 4.0]), np.diag([3.0, 1.0]), np.zeros(2)),
                               np.diag([2.0, 0.0]), atol=1e-12)
    assert np.all(np.isnan(consistency_widening(np.eye(2), np.full((2, 2), np.nan), np.zeros(2))))


def _scene_run(seed: int, dynamics: str, **config):
    scene = draw_scene(seed, dynamics)
    rng = np.random.default_rng(scene.seed + 1_000_003)  # as write_scene_case draws the noise
    meas, _, _ = simulate_dopplers(scene.site, scene.flight, rng, DopplerSimConfig(noise_hz=scene.noise_hz))
    cfg = resolve_noise(dataclasses.replace(BackendConfig(mode="online", noise_hz=scene.noise_hz), **config),
                        capture=False)
    tracker = OnlineTracker(scene.site, cfg)
    for b in batches_from_measurements(meas):
        tracker.push(b)
    res, _ = tracker.finish(smooth=False)
    after = res.t_s >= float(meas.t_s.min()) + cfg.startup_s - 1e-9  # as the scenes bench scores
    e = res.position_m[after] - scene.flight.position_at(res.t_s[after])[:, :2]
    sigma = np.sqrt(np.diagonal(res.covariance_m2[after], axis1=1, axis2=2))
    beyond = float(np.mean(np.any(np.abs(e) > 3 * sigma, axis=1)))
    covered = float(np.mean(np.linalg.norm(e, axis=1) <= res.hpl_m[after]))
    return tracker, res, beyond, covered


def test_the_consistency_re_solve_makes_an_overconfident_causal_track_honest():
    """Scene 2 (an ideal curve at 0.8 Hz): the smoother's own marginal leaves
    most causal errors beyond 3 sigmas; with the re-solve's widening the
    errors are within 3 emitted sigmas and within hpl_m, as the truth shows."""
    tracker, res, beyond, covered = _scene_run(2, "ideal")
    assert beyond < 0.01
    assert covered >= HPL_PROBABILITY
    done = [c for c in tracker.consistency if "units" in c]
    assert len(done) >= 10 and not [c for c in tracker.consistency if "error" in c]
    # the smoother was measurably narrower than the re-solve, and apart from it
    assert max(c["sigma_ratio"] for c in done) > 1.5 and max(c["separation_m"] for c in done) > 1.0


@pytest.mark.slow
def test_without_the_re_solve_the_same_track_is_overconfident():
    """The same scene without it: the same estimates, most instants beyond 3 sigmas."""
    _, res_on, _, _ = _scene_run(2, "ideal")
    _, res, beyond, covered = _scene_run(2, "ideal", consistency_check_s=0.0)
    np.testing.assert_array_equal(res.position_m, res_on.position_m)
    assert beyond > 0.5 and covered < 0.5


def test_a_pruned_wrong_start_stays_covered_until_a_re_solve_checks_it():
    """Scene 736 (an ideal 'turns' flight at 0.9 m/s, 3 receivers), tracked as the
    pipeline does (track_online.csv: the misfit factor applied): the start-up's
    hypotheses are pruned at 5.6 s to a mode 28.6 m off, which a consistency
    re-solve (6.5 s) and the switch at 9.35 s correct.  Before, the single
    mode's hpl_m was 8.9-9.6 m from 5.65 to 6.45 s; the pruned modes' spread is
    now held until a re-solve is adopted, and hpl_m holds the error there."""
    from dtrack.backend.tracker import track_measurements
    scene = draw_scene(736, "ideal")
    rng = np.random.default_rng(scene.seed + 1_000_003)  # as write_scene_case draws the noise
    meas, _, _ = simulate_dopplers(scene.site, scene.flight, rng, DopplerSimConfig(noise_hz=scene.noise_hz))
    cfg = BackendConfig(mode="online", noise_hz=scene.noise_hz)
    track = track_measurements(scene.site, meas, cfg).causal_track
    err = np.linalg.norm(track.position_m - scene.flight.position_at(track.t_s)[:, :2], axis=1)
    early = (track.t_s >= float(meas.t_s.min()) + cfg.startup_s - 1e-9) & (track.t_s <= 7.0)
    assert early.sum() >= 40 and np.median(err[early]) > 20.0        # the wrong mode
    assert np.all(err[early] <= np.asarray(track.extra["hpl_m"])[early])
