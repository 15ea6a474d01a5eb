"""3-D with four receivers: the altitude search and its flag (issue 11)."""

import numpy as np
import pytest

from dtrack import geometry
from dtrack.backend.config import BackendConfig
from dtrack.backend.initialiser import altitude_separation_m, level_start, mirror_start
from dtrack.backend.tracker import run_batch
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers


def _case(flight, seed):
    s, f, rng = Scenario(flight, "3d", seed).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig())
    return s, f, meas


def _p90_m(x, flight, t_s):
    return float(np.percentile(np.linalg.norm(x[:, :3] - flight.position_at(t_s)[:, :3], axis=1), 90))


def test_mirror_keeps_every_doppler_when_all_nodes_share_one_height():
    """The altitude mirror is a symmetry of the bistatic Doppler when the
    illuminators and receivers all lie at the mirror's height h (u_tx, u_rx
    and v are reflected alike), and only then: at varied heights it is not."""
    rng = np.random.default_rng(3)
    h = 4.0
    tx = np.column_stack([rng.uniform(-300, 300, 5), rng.uniform(-300, 300, 5), np.full(5, h)])
    rx = np.column_stack([rng.uniform(-40, 40, 5), rng.uniform(-40, 40, 5), np.full(5, h)])
    x = np.column_stack([rng.uniform(-20, 20, (7, 2)), rng.uniform(6, 30, 7), rng.normal(0, 3, (7, 3))])
    m = mirror_start(x, h)
    lam = geometry.wavelength_m(1.85e9)

    def dopplers(states, tx, rx):
        return geometry.bistatic_doppler_hz(states[:, None, :3], states[:, None, 3:], tx[None], rx[None], lam)

    np.testing.assert_allclose(dopplers(m, tx, rx), dopplers(x, tx, rx), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(mirror_start(m, h), x, atol=1e-12)  # an involution
    np.testing.assert_array_equal(m[:, [0, 1, 3, 4]], x[:, [0, 1, 3, 4]])
    varied = rx.copy()
    varied[:, 2] = [1.5, 6.0, 12.0, 3.0, 9.0]
    assert np.abs(dopplers(m, tx, varied) - dopplers(x, tx, varied)).max() > 0.05
    lv = level_start(x, 11.0)
    assert np.all(lv[:, 2] == 11.0) and np.all(lv[:, 5] == 0.0)
    np.testing.assert_array_equal(lv[:, [0, 1, 3, 4]], x[:, [0, 1, 3, 4]])
    dz, dxy = altitude_separation_m(m, x)
    assert dxy == 0.0 and dz == pytest.approx(float(np.median(2 * h - 2 * x[:, 2])))


def test_altitude_search_finds_the_true_height_that_the_horizon_missed_and_flags_the_tie():
    """L seed 3 of the 3d site: every start of the initialiser's horizon ends
    8 m too high (cost 588.9 against 586.4 at the true height, docs/backend.md);
    without the altitude search that track was trusted with p90 7.4 m against a
    1.3 m bound.  With it the truth's basin is among the hypotheses (and here
    the best), and the other minimum, within ln(1/risk) of it, makes the track
    untrusted with a why that names the altitude mirror."""
    site, flight, meas = _case("L", 3)
    cfg = BackendConfig()
    r = run_batch(site, meas, cfg)
    t = r.problem.grid.t_s
    hyp_p90 = [_p90_m(h.x, flight, t) for h in r.hypotheses]
    assert min(hyp_p90) < 1.5
    assert max(hyp_p90) > 5.0  # the higher minimum is carried too
    assert _p90_m(r.solution.x, flight, t) < 1.5
    trusted, why = r.trust(cfg)
    assert not trusted
    assert any("altitude mirror" in w and "higher" in w for w in why)


@pytest.mark.slow
def test_without_the_altitude_search_a_wrong_height_is_trusted():
    """The failure the search removes (same case): the horizon's minima alone
    end 8 m too high, and nothing flags it."""
    site, flight, meas = _case("L", 3)
    cfg = BackendConfig(altitude_search_m=0.0)
    r = run_batch(site, meas, cfg)
    assert _p90_m(r.solution.x, flight, r.problem.grid.t_s) > 5.0
    assert r.trust(cfg)[0]


def test_the_track_follows_the_minimum_that_ranks_and_weighs_best_on_the_final_problem():
    """V seed 113 of the 3d site: the track first followed ends 8 m too high
    (p90 8.1 m against a 1.0 m bound, flagged); on the final, calibrated
    problem the true height's minimum ranks better (by 1.6) and holds more
    posterior mass (Laplace), so the final solve runs again from it.  The
    track is then within its bound's scale, and still flagged: the other
    height is within ln(1/risk)."""
    site, flight, meas = _case("V", 113)
    cfg = BackendConfig()
    r = run_batch(site, meas, cfg)
    t = r.problem.grid.t_s
    assert _p90_m(r.solution.x, flight, t) < 1.5
    assert max(_p90_m(h.x, flight, t) for h in r.hypotheses) > 5.0
    assert min(h.rank for h in r.hypotheses) == r.hypotheses[r.hypothesis_best].rank
    trusted, why = r.trust(cfg)
    assert not trusted and any("altitude mirror" in w and "higher" in w for w in why)
