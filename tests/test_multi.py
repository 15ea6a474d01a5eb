"""Several movers (issue 10): every echo out of the front end, the association, tracks.csv, GOSPA."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from dtrack.backend.config import BackendConfig
from dtrack.backend.multi import track_detections
from dtrack.errors import CsvFormatError
from dtrack.evaluate.multi import gospa, score_tracks
from dtrack.geometry import bistatic_doppler_hz
from dtrack.io.tables import read_detections, read_tracks, read_truth, write_tracks
from dtrack.sim.movers import make_scene, simulate_detections, strongest_per_instant, truths_of
from dtrack.types import Track, Tracks


# ------------------------------------------------------------------ front end

@pytest.fixture(scope="module")
def car_capture(tmp_path_factory):
    from dtrack.sim import Scenario
    from dtrack.sim.iq import IqSimConfig, write_iq_capture
    out = tmp_path_factory.mktemp("car") / "capture"
    fs = 250e3
    cfg = IqSimConfig(sample_rate_hz=fs, duration_s=4.0, mover="car", mover_start_s=0.0,
                      mover_snr_db=-20 + 10 * np.log10(2.5e6 / fs),
                      echo_snr_db=-30 + 10 * np.log10(2.5e6 / fs))
    write_iq_capture(out, Scenario("V", "paper", seed=7, speed_mps=2.5), cfg)
    return out


def test_frontend_detections_hold_the_drone_and_the_car(car_capture, tmp_path):
    """detections.csv of `dtrack track --dopplers-only` holds both echoes at every receiver
    (against the true Dopplers of dtrack.geometry), not only the drone's."""
    from dtrack.evaluate.scoring import true_window_mean_doppler_hz
    from dtrack.io.site import read_site
    from dtrack.sim.iq import mover_trajectory
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "dtrack", "track", str(car_capture), "--out", str(out),
                        "--dopplers-only", "--no-plots", "--no-progress", "--frontend-workers", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    site = read_site(car_capture / "site.json")
    det = read_detections(out / "detections.csv", site.receiver_ids)
    truth = read_truth(car_capture / "truth.csv")
    car_at, car_len = mover_trajectory("car", 4.0)
    arr = site.receiver_arrays()
    for i, rid in enumerate(site.receiver_ids):
        t, f, _ = det.for_receiver(rid)
        instants = np.unique(t)
        instants = instants[(instants > 1.0) & (instants < 3.0)]    # away from the car's entry ramp
        drone_hz = true_window_mean_doppler_hz(site, truth, instants, i, 0.5)
        car_hz = bistatic_doppler_hz(car_at(instants), np.array([10.0, 0.0, 0.0]), arr.illuminator_m[i],
                                     arr.receiver_m[i], arr.wavelength_m[i])
        near_drone = [np.min(np.abs(f[t == s] - fd)) < 1.5 for s, fd in zip(instants, drone_hz)]
        near_car = [np.min(np.abs(f[t == s] - fc)) < 1.5 for s, fc in zip(instants, car_hz)]
        assert np.mean(near_drone) > 0.8, rid
        assert np.mean(near_car) > 0.8, rid


# ------------------------------------------------------------------- metrics

def test_gospa_against_a_hand_computation():
    """Two truths, three estimates, c = 5, p = 2 (Rahmathullah et al. 2017, alpha = 2)."""
    X = np.array([[0.0, 0.0], [10.0, 0.0]])
    Y = np.array([[3.0, 4.0], [10.0, 1.0], [50.0, 50.0]])
    # pairs (0,0): d = 5 = c -> not assigned; (1,1): d = 1.  Unassigned: truth 0, estimates 0 and 2.
    # d^2 = 1 + c^2/2 * (1 missed + 2 false) = 1 + 12.5 * 3 = 38.5
    g = gospa(X, Y, c_m=5.0, p=2.0)
    assert g["gospa_m"] == pytest.approx(np.sqrt(38.5))
    assert (g["missed"], g["false"]) == (1, 2)
    g = gospa(X, Y[:2] + [[-0.5, -2.0], [0.0, 0.0]], c_m=5.0)      # estimate 0 at (2.5, 2): d = 3.2016
    assert g["gospa_m"] == pytest.approx(np.sqrt(2.5 ** 2 + 2.0 ** 2 + 1.0))
    assert gospa(np.zeros((0, 2)), np.zeros((0, 2)))["gospa_m"] == 0.0
    assert gospa(X, np.zeros((0, 2)), c_m=4.0)["gospa_m"] == pytest.approx(np.sqrt(2 * 8.0))


def _track(t, x0, v, cov=0.01):
    t = np.asarray(t, dtype=float)
    p = np.asarray(x0, float) + (t - t[0])[:, None] * np.asarray(v, float)
    return Track(t, p, np.tile(v, (len(t), 1)).astype(float), np.tile(np.eye(2) * cov, (len(t), 1, 1)))


def test_score_tracks_assignment_switches_and_false_tracks():
    from dtrack.types import Truth
    t = np.arange(0.0, 10.0001, 0.05)
    truths = {0: Truth(t, np.column_stack([t, np.zeros_like(t), np.full_like(t, 10.0)])),
              1: Truth(t, np.column_stack([t, np.full_like(t, 30.0), np.full_like(t, 1.0)]))}
    # track 7 follows truth 0 for 5 s, track 8 takes over (one id switch); track 9 follows truth 1;
    # track 3 is far from everything (a false track)
    h = t[t <= 5.0]
    tracks = Tracks({7: _track(h, [0.0, 0.5], [1.0, 0.0]), 8: _track(t[t > 5.0], [5.05, -0.5], [1.0, 0.0]),
                     9: _track(t, [0.0, 31.0], [1.0, 0.0]), 3: _track(t, [100.0, 100.0], [0.0, 0.0])}, primary=9)
    s = score_tracks(tracks, truths, gate_m=5.0)
    assert s["assignment"][9] == 1 and s["assignment"][3] not in (0, 1) if 3 in s["assignment"] else True
    assert s["per_truth"][0]["id_switches"] == 1 and s["per_truth"][1]["id_switches"] == 0
    assert s["per_truth"][1]["p90_m"] == pytest.approx(1.0)
    assert 3 in s["false_tracks"] and 9 not in s["false_tracks"]
    # the primary (track 9) follows truth 1, not the drone (truth 0): captured all along
    assert s["primary"]["p90_m"] == pytest.approx(31.0)
    assert s["primary"]["captured_s"] == pytest.approx(10.0, abs=0.06)
    tracks.primary = 7
    assert score_tracks(tracks, truths)["primary"]["captured_s"] == 0.0


# ---------------------------------------------------------------- tracks.csv

def test_tracks_csv_round_trip_and_strict_reading(tmp_path):
    t = np.arange(0.0, 1.0001, 0.05)
    tracks = Tracks({0: _track(t, [1.0, 2.0], [0.5, 0.0]), 4: _track(t[5:], [-3.0, 1.0], [0.0, 1.0], 0.2)})
    path = tmp_path / "tracks.csv"
    write_tracks(path, tracks)
    back = read_tracks(path)
    assert back.ids == [0, 4]
    for k in (0, 4):
        np.testing.assert_allclose(back.tracks[k].position_m, tracks.tracks[k].position_m, atol=1e-8)
        np.testing.assert_allclose(back.tracks[k].covariance_m2, tracks.tracks[k].covariance_m2, atol=1e-8)
    text = path.read_text().splitlines()
    assert text[0].startswith("target,t_s,x_m,y_m,vx_mps")
    for bad, field, line in ((["x" + text[3]], "target", 2),                       # not an integer id
                             ([text[3].replace("0,", "-1,", 1)], "target", 2),
                             ([text[3], text[2]], "t_s", 3),                      # time going back in target 0
                             ([text[2].replace(",", ",,", 2)], "(row)", 2)):
        p = tmp_path / "bad.csv"
        p.write_text("\n".join([text[0]] + bad) + "\n")
        with pytest.raises(CsvFormatError) as exc:
            read_tracks(p)
        assert exc.value.field == field and exc.value.line == line, str(exc.value)
    p = tmp_path / "bad.csv"
    p.write_text(text[0].replace("target,", "") + "\n")
    with pytest.raises(CsvFormatError, match="target"):
        read_tracks(p)


def test_cli_bad_detections_is_one_line_exit_2(tmp_path):
    from dtrack.sim.movers import write_scene_case
    case = tmp_path / "case"
    write_scene_case(case, "drone", 1, duration_s=6.0)
    lines = (case / "detections.csv").read_text().splitlines()
    lines[5] = lines[5].replace("rx", "rz", 1)
    (case / "detections.csv").write_text("\n".join(lines) + "\n")
    r = subprocess.run([sys.executable, "-m", "dtrack", "track", str(case), "--out", str(tmp_path / "o"),
                        "--no-plots"], capture_output=True, text=True)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "detections.csv" in r.stderr and "receiver" in r.stderr


# --------------------------------------------------------------- association

@pytest.mark.slow
def test_association_picks_the_drone_where_a_walker_is_stronger():
    """A walker stronger than the drone at one receiver: the strongest echo per receiver (the
    single-target hand-off) makes the single-target tracker follow a mix of both, tens of metres
    off; the joint association follows both movers and picks the drone for track.csv."""
    site, movers, rng = make_scene("walker", 2, layout="four-receivers", duration_s=12.0)
    det, src = simulate_detections(site, movers, rng, 12.0)
    truths = dict(enumerate(truths_of(movers)))
    stronger = movers[1].snr_db > movers[0].snr_db
    assert stronger.any()
    single = strongest_per_instant(det)
    from dtrack.backend.tracker import track_measurements
    from dtrack.evaluate.metrics import error_quantile_m, position_errors_m
    from dtrack.types import Truth
    r1 = track_measurements(site, single, BackendConfig(mode="batch"))
    _, e1 = position_errors_m(r1.track, Truth(truths[0].t_s, truths[0].position_m[:, :2]))
    assert error_quantile_m(e1, 0.9) > 10.0        # the single-target path is captured
    res = track_detections(site, det, BackendConfig(mode="batch"))
    s = score_tracks(res.tracks, truths)
    assert s["assignment"][res.tracks.primary] == 0                 # track.csv is the drone
    assert s["primary"]["captured_s"] <= 1.0
    assert s["primary"]["p90_m"] < 1.0
    assert s["per_truth"][1]["p90_m"] is not None                   # the walker is followed too
    # most of the drone's detections went to the drone's track, the walker's to the walker's
    drone_rows = res.owner[src == 0]
    assert np.mean(drone_rows == res.tracks.primary) > 0.8
    assert "altitude" in res.info["primary_reason"]


def test_joint_assignment_follows_the_trajectories_not_the_strongest_echo():
    """At one receiver-instant two echoes: the walker's (stronger, listed first) and the drone's.
    Given the movers' predicted Dopplers the drone gets its own echo; a false alarm far from
    both predictions stays clutter; a mover with nothing near is missed."""
    from dtrack.backend.association import assign_detections, pairing_cost
    from dtrack.types import Detections
    det = Detections([1.0, 1.0, 1.0, 1.0, 1.05], ["rx1", "rx1", "rx1", "rx2", "rx1"],
                     [12.0, -7.2, 80.0, 3.0, -7.0], [30.0, 15.0, 14.0, 15.0, 15.0])
    # mover 0 (drone) predicts -7 Hz at rx1, mover 1 (walker) 11.5 Hz; at rx2 only mover 1 is in view
    pred = np.array([[-7.0, -7.0, -7.0, np.nan, -7.1], [11.5, 11.5, 11.5, 3.2, np.nan]])
    sigma = np.where(np.isfinite(pred), 1.0, np.inf)
    owner = assign_detections(det, pred, sigma, detection_probability=0.9, clutter_density_per_hz=1e-3)
    assert owner.tolist() == [1, 0, -1, 1, 0]
    # the null hypothesis wins where the pairing is less likely than clutter plus a miss
    assert pairing_cost(20.0, 1.0, 0.9, 1e-3) > 0 > pairing_cost(1.0, 1.0, 0.9, 1e-3)
    # each mover explains at most one echo per receiver-instant, however close both are
    det2 = Detections([1.0, 1.0], ["rx1", "rx1"], [-7.1, -6.9], [10.0, 10.0])
    owner = assign_detections(det2, np.array([[-7.0, -7.0]]), np.ones((1, 2)), detection_probability=0.9,
                              clutter_density_per_hz=1e-3)
    assert sorted(owner.tolist()) == [-1, 0]


def test_primary_integrity_names_the_receivers_of_a_slow_misfit():
    """Issue 10's overconfidence (an IQ walker-car capture, seed 4: the drone's track 60 m off,
    its chi-square passed, trusted): the primary's detections fitted by a wrong trajectory with
    slow residuals.  The drone's own detections tracked alone by the single-target tracker raise
    no doubt; the same rows with a slow 6 Hz misfit at one receiver (period 6 s) make its
    integrity checks name that receiver: residuals slower than the windows' overlap explains."""
    from dtrack.backend.multi import MultiConfig, MultiTracker
    site, movers, rng = make_scene("drone", 1, layout="four-receivers", duration_s=10.0)
    det, _ = simulate_detections(site, movers, rng, 10.0)
    mt = MultiTracker(site, det, BackendConfig(mode="batch", noise_model="estimated"), MultiConfig())
    res = mt.run()
    assert res.info["primary_integrity"] == []
    j = [m.target for m in mt.movers].index(res.tracks.primary)
    rows = np.flatnonzero(mt.owner == j)
    first = rows[det.receiver[rows] == site.receiver_ids[0]]
    det.doppler_hz[first] += 6.0 * np.sin(2 * np.pi * det.t_s[first] / 6.0)
    doubts = mt.integrity(j)
    assert any(d.startswith(f"receiver {site.receiver_ids[0]}:") and "residuals are slow" in d for d in doubts)


def test_doppler_crossings_of_known_curves():
    """Two lines crossing at 2.02 s (between instants), then, with no sign change, a parabola
    that comes within 1 Hz of a constant at 6.0 s: both meetings found (the crossing at the
    instant nearest it); a touch farther apart than ``near_hz`` is not one."""
    from dtrack.backend.association import doppler_crossings
    t = np.round(np.arange(0.0, 8.0001, 0.05), 6)
    a = np.where(t < 4.0, 10.1 - 5.0 * t, -9.9)
    b = np.where(t < 4.0, 5.0 * t - 10.1, -9.9 + 1.0 + (t - 6.0) ** 2)
    got = doppler_crossings(t, a, b, near_hz=3.0)
    np.testing.assert_allclose(got, [2.0, 6.0])
    np.testing.assert_allclose(doppler_crossings(t, a, b, near_hz=0.5), [2.0])
    assert len(doppler_crossings(t, a + 100.0, b, near_hz=3.0)) == 0


def test_birth_score_at_low_noise_is_set_by_the_noise_not_the_grid():
    """Births at 0.2 Hz noise (issue 10: "no birth proposal passed its test", 4 per dof against
    a limit of 3): the drone's own detections over 8 s, dead-reckoned from the 4 m grid, can
    score several times the noise's chi-square per dof, because a start up to 2.8 m off makes
    every redundant Doppler miss by a fraction of a hertz.  Refined about the grid's best points
    the score per dof is that of the noise alone (chi-square: about 1), below the birth limit,
    on every seed; the coarse grid alone overstates it by 2x or more on some."""
    from dtrack.backend.graph import build_problem
    from dtrack.backend.initialiser import candidate_grid, dead_reckon, search_region
    from dtrack.backend.multi import MultiConfig, refined_dead_reckoning_score
    from dtrack.sim.movers import DetectionSimConfig
    from dtrack.types import DopplerMeasurements
    worst_coarse = 0.0
    for seed in (0, 1, 2):
        site, movers, rng = make_scene("drone", seed, layout="four-receivers", duration_s=8.0)
        det, src = simulate_detections(site, movers, rng, 8.0, DetectionSimConfig(noise_hz=0.2))
        rows = np.flatnonzero(src == 0)
        meas = DopplerMeasurements(det.t_s[rows], det.receiver[rows], det.doppler_hz[rows])
        problem = build_problem(site, meas, BackendConfig(mode="batch", noise_hz=0.2), step_s=0.05)
        lo, hi = search_region(site, 2, MultiConfig().birth_margin_m)
        grid = candidate_grid(lo, hi, 4.0)
        coarse = float(dead_reckon(problem, grid)[1].min())
        fine = refined_dead_reckoning_score(problem, grid, 4.0)
        # redundant Dopplers: per instant its Dopplers less the velocity's two components
        dof = len(rows) - 2 * len(np.unique(np.round(problem.t_s, 6)))
        assert fine <= coarse
        assert 0.7 < fine / dof < 1.5, (seed, fine / dof)
        worst_coarse = max(worst_coarse, coarse / fine)
    assert worst_coarse > 2.0          # the grid alone overstates it (what the refinement is for)


def test_birth_gain_prefers_one_mover_to_a_mixture_that_fits_every_receiver():
    """Issue 10, walker-car seed 100 (four receivers): a birth candidate of the walker's echoes at
    rx2 and the drone's at rx3 and rx4 is solved within the noise by one trajectory, and grown over
    every receiver (MultiTracker.grow) it also finds echoes at rx1 (the walker's): both candidates
    are confirmed at all four receivers, and cost per degree of freedom within 15 % of each other.
    What tells them apart is the association's log-likelihood (MultiTracker.birth_gain): the
    drone's own candidate explains more scans, each at its noise, and gains more by far; recomputed
    here from its definition, sum of log(P_D N(r; s) / lambda) over the hits plus log(1 - P_D) per
    miss."""
    from dtrack.backend.multi import Mover, MultiTracker, _site_at, predict_dopplers
    from dtrack.backend.tracker import run_batch
    site, movers, rng = make_scene("walker-car", 100, layout="four-receivers", duration_s=15.0)
    det, src = simulate_detections(site, movers, rng, 15.0)
    mt = MultiTracker(site, det, BackendConfig(mode="batch"))
    span = (det.t_s >= 3.5) & (det.t_s <= 9.0)

    def candidate(parts):
        rows = np.flatnonzero(span & np.any([(src == m) & (det.receiver == r) for m, r in parts], axis=0))
        res = run_batch(_site_at(site, site.target_altitude_m), mt.measurements(rows), mt.config, step_s=mt.step_s)
        assert res.test.passed                     # three receivers alone do not reject the mixture
        mover = Mover(-1, site.target_altitude_m, rows, res.problem.grid.t_s.copy(), res.solution.x,
                      res.solution.cost, test=res.test)
        return mt.grow(mover)

    (pure, pure_at), (mixed, mixed_at) = candidate([(0, "rx2"), (0, "rx3"), (0, "rx4")]), \
        candidate([(1, "rx2"), (0, "rx3"), (0, "rx4")])
    assert pure_at == mixed_at == list(site.receiver_ids)
    assert np.mean(src[pure.rows] == 0) > 0.95
    assert np.mean(src[mixed.rows] == 1) > 0.3      # the grown mixture holds the walker at two receivers
    per_dof = [m.test.statistic / m.test.dof for m in (pure, mixed)]
    assert abs(per_dof[1] / per_dof[0] - 1) < 0.15
    p_d, lam, s = mt.multi.detection_probability, mt.clutter_density(), mt.config.noise_hz

    def gain(m):
        r = det.doppler_hz[m.rows] - predict_dopplers(site, m, det.t_s[m.rows], mt.rx_index[m.rows], 0.5)
        hit = np.log(p_d * np.exp(-0.5 * (r / s) ** 2) / (np.sqrt(2 * np.pi) * s) / lam)
        n_scans = (round((m.t_s[-1] - m.t_s[0]) / mt.step_s) + 1) * len(site.receivers)
        return hit.sum() + (n_scans - len(m.rows)) * np.log(1 - p_d)

    for m in (pure, mixed):
        assert mt.birth_gain(m) == pytest.approx(gain(m), rel=1e-9)
    assert mt.birth_gain(pure) - mt.birth_gain(mixed) > 100.0


def test_several_flying_movers_the_drone_is_the_one_at_the_site_altitude():
    """Two drones: both are explained far better in the air than on the ground, by ratios that
    depend on their geometry (the second drone's is the larger here).  The drone is the one
    whose cost at the site's altitude is nearest its best (altitude deficit), decided only when
    the other's deficit is larger by ``primary_min_llr``; one flying mover keeps the ratio test."""
    from dtrack.backend.multi import choose_primary, primary_decided
    from dtrack.sim.scenarios import make_site
    site = make_site("four-receivers", 12.0)
    a = {"target": 0, "t_first_s": 0.0, "t_last_s": 15.0, "log_likelihood_ratio_air_vs_ground": 114.0,
         "altitude_deficit": 0.2, "best_altitude_m": 12.0}
    b = {"target": 1, "t_first_s": 0.0, "t_last_s": 15.0, "log_likelihood_ratio_air_vs_ground": 144.0,
         "altitude_deficit": 9.0, "best_altitude_m": 13.5}
    primary, reason = choose_primary([a, b], 2, site)
    assert primary == 0 and "nearest the site's altitude" in reason
    assert primary_decided([a, b], 0, 3.0)
    assert not primary_decided([a, {**b, "altitude_deficit": 2.0}], 0, 3.0)      # too close to tell
    walker = {"target": 2, "t_first_s": 0.0, "t_last_s": 15.0, "log_likelihood_ratio_air_vs_ground": -40.0}
    lone = {k: v for k, v in b.items() if k not in ("altitude_deficit", "best_altitude_m")}
    assert choose_primary([lone, walker], 2, site)[0] == 1 and primary_decided([lone, walker], 1, 3.0)


def test_multi_trust_names_each_doubt():
    """MultiResult.trust (what `dtrack track --targets multi` writes as trustworthy / why): each
    of the integrity doubts, the crossing test's doubts and the height decision is a reason."""
    from dtrack.backend.multi import MultiResult
    t = np.arange(0.0, 10.0001, 0.05)
    tracks = Tracks({3: _track(t, [0.0, 0.0], [1.0, 0.0])}, primary=3)
    target = {"target": 3, "t_first_s": 0.0, "t_last_s": 10.0, "chi_square_passed": True}
    clean = {"targets": [target], "primary_decided": True, "primary_integrity": [], "primary_crossings": []}
    config = BackendConfig(mode="batch")
    assert MultiResult(tracks, np.zeros(0, int), [], clean).trust(config) == (True, [])
    doubt = "where the drone's Dopplers (target 3) meet target 1's at receiver rx2 ..."
    ok, why = MultiResult(tracks, np.zeros(0, int), [], {**clean, "primary_crossings": [doubt],
                                                         "primary_decided": False}).trust(config)
    assert not ok and doubt in why and any("not decided" in w for w in why)
    ok, why = MultiResult(Tracks({}, None), np.zeros(0, int), [], clean).trust(config)
    assert not ok
    for key in ("primary_altitude", "primary_alternatives", "primary_unchecked"):
        ok, why = MultiResult(tracks, np.zeros(0, int), [], {**clean, key: [f"a {key} doubt"]}).trust(config)
        assert not ok and why == [f"a {key} doubt"]


def test_unchecked_spans_where_a_track_rests_on_two_receivers():
    """Four receivers 0-5 s, two (rx1, rx2) 5-8 s, one 8-10 s: a 2-D track is exactly determined
    by two receivers (nothing checks it) from about 5 to 8 s, and held by the motion model alone
    with one (two-drones seed 15: 3 s on one receiver, 16 m off with a sigma of 0.4 m), so the
    stretch without a redundant Doppler runs from 5 s to the end; with four it is checked."""
    from dtrack.backend.multi import unchecked_spans
    t = np.round(np.arange(0.0, 10.0001, 0.05), 6)
    ids = ["rx1", "rx2", "rx3", "rx4"]

    def rows(spans):
        t_s, rx = [], []
        for rid, keep in spans.items():
            t_s.append(t[keep]); rx.append(np.full(keep.sum(), rid))
        return np.concatenate(t_s), np.concatenate(rx)

    t_s, rx = rows({"rx1": t < 10.0 + 1e-9, "rx2": t < 8.0 - 1e-9, "rx3": t < 5.0 - 1e-9, "rx4": t < 5.0 - 1e-9})
    got = unchecked_spans(t_s, rx, ids, 0.0, 10.0, 0.05, 3, 0.4)
    assert len(got) == 1 and got[0][2] == 1
    assert 4.5 <= got[0][0] <= 5.0 and got[0][1] == pytest.approx(10.0, abs=0.06)
    assert unchecked_spans(t_s, rx, ids, 0.0, 10.0, 0.05, 3, 0.4, at_ends_s=1.0) == got      # at the end
    tail = t_s < 8.0
    got = unchecked_spans(t_s[tail], rx[tail], ids, 0.0, 7.95, 0.05, 3, 0.4, at_ends_s=1.0)
    assert len(got) == 1 and got[0][2] == 2 and got[0][1] == pytest.approx(7.95, abs=0.06)
    assert unchecked_spans(t_s[t_s < 5.0], rx[t_s < 5.0], ids, 0.0, 4.95, 0.05, 3, 0.4) == []
    # inside the track (rx3 and rx4 back from 8 s): checked data on both sides, reported only without at_ends_s
    gap = (t < 5.0 - 1e-9) | (t >= 8.0)
    t_s, rx = rows({"rx1": t >= 0, "rx2": t >= 0, "rx3": gap, "rx4": gap})
    got = unchecked_spans(t_s, rx, ids, 0.0, 10.0, 0.05, 3, 0.4)
    assert len(got) == 1 and got[0][2] == 2 and 4.5 <= got[0][0] <= 5.0 and 8.0 <= got[0][1] <= 8.7
    assert unchecked_spans(t_s, rx, ids, 0.0, 10.0, 0.05, 3, 0.4, at_ends_s=1.0) == []
    # one receiver all along: never checked
    one = unchecked_spans(t_s[rx == "rx1"], rx[rx == "rx1"], ids, 0.0, 10.0, 0.05, 3, 0.4)
    assert len(one) == 1 and one[0][2] == 1


def _scene_from_truth(scene, seed, duration_s=10.0, heights_m=(None, 1.0)):
    """A scene (four receivers) whose movers the tracker follows with the true association:
    each solved from its truth on its own detections, at ``heights_m`` (None: the site's
    altitude), as the tracker's movers; and the scene's true Dopplers."""
    from dtrack.backend.multi import MultiConfig, MultiTracker, Mover
    site, movers, rng = make_scene(scene, seed, layout="four-receivers", duration_s=duration_s)
    det, src = simulate_detections(site, movers, rng, duration_s)
    mt = MultiTracker(site, det, BackendConfig(mode="batch"), MultiConfig())
    truths = truths_of(movers)
    solved = []
    for m, alt in enumerate(heights_m):
        alt = site.target_altitude_m if alt is None else alt
        t, p = truths[m].t_s, truths[m].position_m[:, :2]
        x = np.hstack([p, np.gradient(p, t, axis=0)])
        solved.append(mt.solve(Mover(m, alt, np.flatnonzero(src == m), t, x), np.flatnonzero(src == m)))
    mt.movers, mt.owner, mt.next_id = solved, src.copy(), len(solved)
    return site, movers, det, src, mt, truths


def _walker_scene_from_truth(seed, duration_s=10.0):
    """A drone and a walker (four receivers): the tracker's movers solved from the truth on
    their own detections, and the scene's true Dopplers."""
    return _scene_from_truth("walker", seed, duration_s)


def _drone_p90_m(mover, truth):
    from dtrack.evaluate.metrics import error_quantile_m, position_errors_m
    from dtrack.types import Truth
    track = Track(mover.t_s, mover.x[:, :2], mover.x[:, 2:], np.zeros((len(mover.t_s), 2, 2)))
    _, e = position_errors_m(track, Truth(truth.t_s, truth.position_m[:, :2]))
    return error_quantile_m(e, 0.9)


def test_crossing_test_corrects_a_swap_where_drone_and_walker_dopplers_cross():
    """Issue 10's overconfidence: where the drone's and a walker's Dopplers cross at one receiver,
    the association can continue each curve with the other's tail.  Built from the situation
    (seed 2: the true curves cross at rx2): with the tails swapped there, the EM keeps dozens of
    the walker's echoes in the drone's track (metres off); the crossing test solves the swapped
    association, finds it cheaper, takes it, and the drone's track is back within 0.3 m of the
    truth.  On the right association no alternative is cheaper and none is left undecided."""
    from dtrack.backend.association import doppler_crossings
    from dtrack.sim.doppler import mean_dopplers_hz
    site, movers, det, src, mt, truths = _walker_scene_from_truth(2)
    best, doubts = mt.test_crossings(0)
    assert best is None and doubts == []
    good = _drone_p90_m(mt.movers[0], truths[0])
    # where the true Dopplers cross (independent of the tracker's predictions)
    t = np.arange(0.5, 9.5, 0.05)
    f0, f1 = (mean_dopplers_hz(site, movers[m].path, t, 0.5) for m in (0, 1))
    meets = {rid: doppler_crossings(t, f0[i], f1[i], 3.0) for i, rid in enumerate(site.receiver_ids)}
    rid, t_c = next((r, m[0]) for r, m in meets.items() if len(m))
    wrong = mt.swapped_owner(0, 1, (rid,), t_c, 10.0)
    mt.owner = wrong
    mt.movers = [mt.solve(mt.movers[j], np.flatnonzero(wrong == j)) for j in (0, 1)]
    mt.iterate()
    assert ((mt.owner == 0) & (src == 1)).sum() > 20          # the EM alone keeps the swap
    assert _drone_p90_m(mt.movers[0], truths[0]) > 1.0
    doubts = mt.resolve_crossings(0)
    assert mt.crossing_swaps and all(s["cost_change"] < 0 for s in mt.crossing_swaps)
    assert ((mt.owner == 0) & (src == 1)).sum() <= 10
    assert _drone_p90_m(mt.movers[0], truths[0]) < max(0.3, 1.5 * good)
    assert doubts == []


# ------------------------------------------------------------------- figures

def _axes_box(rgb, colour):
    """Pixel bounding box (row0, row1, col0, col1) of the pixels of one colour (the map's image)."""
    near = np.all(np.abs(rgb - np.asarray(colour)) < 3, axis=-1)
    rows, cols = np.nonzero(near)
    return rows.min(), rows.max(), cols.min(), cols.max()


def test_spectrogram_colours_echoes_by_assigned_mover(tmp_path):
    """The PNG's pixel at a detection has the colour of the track it was assigned to (the
    track map's: the drone first), grey where no mover explains it, the map's elsewhere."""
    import matplotlib.image
    from matplotlib import colormaps, colors

    from dtrack.frontend.stream import Spectrogram
    from dtrack.plots.echoes import UNASSIGNED_COLOUR, track_colours
    from dtrack.plots.spectrogram import plot_spectrogram
    from dtrack.plots.trackmap import COLOURS

    spec = Spectrogram(np.arange(0.0, 10.0, 0.05), np.linspace(-100.0, 100.0, 401), np.zeros((200, 401)))
    t = np.arange(1.0, 4.0, 0.05)
    rows = {7: 60.0, 3: -60.0, -1: 20.0}          # target -> Doppler of its detections, Hz
    det_t = np.concatenate([t] * 3)
    det_f = np.concatenate([np.full(len(t), f) for f in rows.values()])
    target = np.concatenate([np.full(len(t), k) for k in rows])
    colours = track_colours([3, 7], primary=7)
    assert colours == {7: COLOURS[0], 3: COLOURS[1]}
    path = tmp_path / "s.png"
    plot_spectrogram(path, spec, None, None, "rx1", None, assigned=(det_t, det_f, target, colours, 7))
    rgb = matplotlib.image.imread(path)[..., :3] * 255.0
    background = np.array(colormaps["viridis"](0.0)[:3]) * 255.0
    r0, r1, c0, c1 = _axes_box(rgb, background)
    # image extent: cell edges (the map is drawn with nearest cells)
    x0, x1 = spec.t_s[0] - 0.025, spec.t_s[-1] + 0.025
    y0, y1 = spec.doppler_hz[0] - 0.25, spec.doppler_hz[-1] + 0.25

    def pixel(t_s, f_hz):
        col = c0 + (t_s - x0) / (x1 - x0) * (c1 - c0 + 1)
        row = r1 - (f_hz - y0) / (y1 - y0) * (r1 - r0 + 1)
        return int(row), int(col)

    def nearest_colour(t_s, f_hz, colour):
        r, c = pixel(t_s, f_hz)
        patch = rgb[r - 1:r + 2, c - 1:c + 2].reshape(-1, 3)
        return np.min(np.linalg.norm(patch - np.asarray(colors.to_rgb(colour)) * 255.0, axis=1))

    for t_s in (1.5, 2.5, 3.5):
        assert nearest_colour(t_s, 60.0, colours[7]) < 20, t_s
        assert nearest_colour(t_s, -60.0, colours[3]) < 20, t_s
        assert nearest_colour(t_s, 20.0, UNASSIGNED_COLOUR) < 20, t_s
        assert nearest_colour(t_s, 60.0, colours[3]) > 100            # not the other mover's
        assert nearest_colour(t_s, -20.0, colours[7]) > 100          # nothing drawn there
        assert np.linalg.norm(rgb[pixel(t_s, -20.0)] - background) < 3


def _image_box(rgb, cmap="viridis"):
    """Pixel box (row0, row1, col0, col1) of the map's image: the widest block of columns (the
    colour bar is narrower) whose pixels are mostly in the colour map's colours."""
    from matplotlib import colormaps
    palette = colormaps[cmap](np.linspace(0, 1, 256))[:, :3] * 255.0
    flat = rgb.reshape(-1, 3)
    d = np.min(((flat[:, None, :] - palette[None]) ** 2).sum(-1), axis=1).reshape(rgb.shape[:2])
    inside = d < 16
    cols = np.flatnonzero(inside.mean(axis=0) > 0.4)
    runs = np.split(cols, np.flatnonzero(np.diff(cols) > 1) + 1)
    cols = max(runs, key=len)
    rows = np.flatnonzero(inside[:, cols].mean(axis=1) > 0.4)
    return rows.min(), rows.max(), cols.min(), cols.max()


@pytest.mark.slow
def test_capture_spectrograms_colour_echoes_by_track(tmp_path):
    """`dtrack track CAPTURE --targets multi` on an IQ walker-car scene: in each spectrogram the pixel
    at an echo the primary track (tracks.csv) predicts, alone at its instant, has that track's
    colour on the map (independent: the predicted Doppler from tracks.csv with dtrack.geometry,
    the pixel position from the image's own extent)."""
    import matplotlib.image
    from matplotlib import colors

    from dtrack.backend.config import BackendConfig
    from dtrack.frontend import FrontendConfig, process_capture
    from dtrack.geometry import lift_planar, window_mean_doppler_hz
    from dtrack.io.site import read_site
    from dtrack.io.strict import safe_name
    from dtrack.pipeline import track_case
    from dtrack.plots.trackmap import COLOURS
    from dtrack.sim.iq import IqScene, IqSimConfig, write_iq_capture

    fs = 100e3
    cap, out = tmp_path / "capture", tmp_path / "out"
    write_iq_capture(cap, IqScene("walker-car", 0), IqSimConfig(sample_rate_hz=fs, duration_s=20.0, datatype="cf32_le",
                                                           echo_snr_db=-30 + 10 * np.log10(2.5e6 / fs)))
    fe = FrontendConfig(workers=1)
    summary = track_case(cap, out, BackendConfig(mode="batch"), frontend_config=fe, targets="multi")
    site = read_site(cap / "site.json")
    spectrograms = process_capture(cap, fe).spectrogram       # the maps' axes (deterministic)
    primary = summary["primary"]
    track = read_tracks(out / "tracks.csv").tracks[primary]
    altitude = next(t["altitude_m"] for t in summary["multi"]["targets"] if t["target"] == primary)
    det = read_detections(out / "detections.csv", site.receiver_ids)
    arr = site.receiver_arrays()
    T = fe.window_s
    checked = 0
    taken = set()
    for i, rid in enumerate(site.receiver_ids):
        t, f, _ = det.for_receiver(rid)
        inside = (t - T / 2 >= track.t_s[0]) & (t + T / 2 <= track.t_s[-1])
        a = lift_planar(np.column_stack([np.interp(t - T / 2, track.t_s, track.position_m[:, k]) for k in (0, 1)]),
                        altitude)
        b = lift_planar(np.column_stack([np.interp(t + T / 2, track.t_s, track.position_m[:, k]) for k in (0, 1)]),
                        altitude)
        pred = window_mean_doppler_hz(a, b, arr.illuminator_m[i], arr.receiver_m[i], arr.wavelength_m[i], T)
        alone = np.array([np.sum(np.abs(f[t == s] - fk) < 6.0) == 1 for s, fk in zip(t, f)])
        mine = inside & alone & (np.abs(f - pred) < 0.3)
        rgb = matplotlib.image.imread(out / f"spectrogram_{safe_name(rid, taken)}.png")[..., :3] * 255.0
        r0, r1, c0, c1 = _image_box(rgb)
        # the map's extent: its instants (cell edges) and Doppler span (the axis limits)
        spec = spectrograms[rid]
        dt = spec.t_s[1] - spec.t_s[0]
        t_lo, t_hi = spec.t_s[0] - dt / 2, spec.t_s[-1] + dt / 2
        f_lo, f_hi = spec.doppler_hz[0], spec.doppler_hz[-1]
        hits = []
        for s, fk in zip(t[mine], f[mine]):
            if not (t_lo + 1 < s < t_hi - 5):          # clear of the legend (upper right) and the edges
                continue
            row = int(r1 - (fk - f_lo) / (f_hi - f_lo) * (r1 - r0 + 1))
            col = int(c0 + (s - t_lo) / (t_hi - t_lo) * (c1 - c0 + 1))
            patch = rgb[row - 1:row + 2, col - 1:col + 2].reshape(-1, 3)
            hits.append(np.min(np.linalg.norm(patch - np.asarray(colors.to_rgb(COLOURS[0])) * 255.0, axis=1)) < 40)
        if len(hits) >= 20:
            assert np.mean(hits) > 0.8, (rid, np.mean(hits), len(hits))
            checked += 1
    assert checked >= 2


def test_drone_track_not_at_the_site_altitude_is_doubted():
    """Issue 10's overconfidence, two-drones seed 14: the one track followed the second drone, which
    flies 4 m below the site's altitude, and was trusted.  The drone's track must be one of a mover
    at the site's altitude: built from a drone and a walker (15 s, true association), the drone's
    track raises no doubt, the walker's, solved at the site's altitude as if it were the drone's,
    is explained better at the height nearest its true one (the ground, 1 m, against 1.2 m true)
    and is doubted.  The walker is ruled out as the drone, so no alternative is named."""
    site, movers, det, src, mt, truths = _scene_from_truth("walker", 0, 15.0, (None, None))
    drone = mt.altitude_deficit(0, ground=True)
    assert mt.primary_altitude_doubts(0, drone) == []
    walker = mt.altitude_deficit(1, ground=True)
    true_z = float(np.mean(truths[1].position_m[:, 2]))
    heights = [site.target_altitude_m + dh for dh in (0.0, -3.0, -1.5, 1.5, 3.0)] + [mt.multi.ground_height_m]
    assert walker["best_altitude_m"] == min(heights, key=lambda h: abs(h - true_z))
    why = mt.primary_altitude_doubts(1, walker)
    assert len(why) == 1 and "explained better at 1.0 m" in why[0]
    assert mt.drone_alternatives(0, drone) == []


def test_two_drones_near_one_altitude_leave_the_drone_undecided():
    """Issue 10, two-drones seeds 11 and 19: the second drone's track was taken for the drone and
    trusted, because only the drone had to be better explained in the air than at the ground.
    Two drones 4 m apart in altitude (seed 14, 15 s, true association, both tracked at the site's
    altitude): over 15 s their Dopplers barely show the height, each is nearly as well explained
    at the site's altitude as at its best, so the other drone is named as an alternative: which
    one is the drone is not decided."""
    site, movers, det, src, mt, truths = _scene_from_truth("two-drones", 14, 15.0, (None, None))
    z = [float(np.mean(truths[m].position_m[:, 2])) for m in (0, 1)]
    assert abs(z[0] - site.target_altitude_m) < 1e-9 and abs(z[1] - z[0]) > 3.0
    why = mt.drone_alternatives(0)
    assert len(why) == 1 and why[0].startswith("target 1 may be the drone as well")


# ------------------------------------------------------------------ tracklets

def _two_curves(rate_a_hz_s, rate_b_hz_s, seed, miss=0.08, false_alarms=0.3, noise_hz=1.0):
    """One receiver's detections of two straight Doppler curves that cross at t = 5 s
    (10 Hz), 20 scans per second, misses and uniform false alarms; and each row's curve."""
    from dtrack.types import Detections
    rng = np.random.default_rng(seed)
    t = np.round(np.arange(0.0, 10.0, 0.05), 6)
    rows_t, rows_f, rows_s = [], [], []
    for k, rate in enumerate((rate_a_hz_s, rate_b_hz_s)):
        hit = rng.random(len(t)) > miss
        rows_t.append(t[hit]); rows_f.append(10.0 + rate * (t[hit] - 5.0)
                                             + noise_hz * rng.standard_normal(hit.sum()))
        rows_s.append(np.full(hit.sum(), k))
    n_fa = rng.poisson(false_alarms, len(t))
    t_fa = np.repeat(t, n_fa)
    rows_t.append(t_fa); rows_f.append(rng.uniform(-150.0, 150.0, len(t_fa))); rows_s.append(np.full(len(t_fa), -1))
    tt, ff, ss = (np.concatenate(x) for x in (rows_t, rows_f, rows_s))
    order = np.argsort(tt, kind="stable")
    det = Detections(tt[order], np.full(len(tt), "rx1"), ff[order], np.full(len(tt), 20.0))
    return det, ss[order]


@pytest.mark.parametrize("rates", [(2.0, 0.0), (-6.0, 6.0)])
@pytest.mark.parametrize("meet_sigma, longest_run, share", [(3.0, 10, 0.10), (4.0, 5, 0.0)])
def test_tracklets_do_not_switch_curves_where_two_dopplers_cross(rates, meet_sigma, longest_run, share):
    """At a crossing of two Doppler curves (slow: rates 2 Hz/s apart, within 4 Hz for 4 s;
    fast: 12 Hz/s apart), against the curve each detection was drawn from, on 10 seeds: no
    tracklet holds a run of ``longest_run`` or more detections of its minority curve, nor
    more than ``share`` of them (the linker before session link10: runs of 61 and 45 % on
    the slow crossing, 8 and 11 % on the fast one).  The cut at 3 sigmas leaves
    runs of up to 5 at the edges of a slow crossing; 4 sigmas none.  Outside the crossing
    the tracklets still hold most of each curve's detections."""
    import itertools
    from dtrack.backend.association import doppler_tracklets
    for seed in range(10):
        det, src = _two_curves(*rates, seed)
        tls = doppler_tracklets(det, np.arange(len(det)), "rx1", noise_hz=1.0, min_hits=20,
                                meet_sigma=meet_sigma)
        far = np.abs((rates[0] - rates[1]) * (det.t_s - 5.0)) > 8.0   # the curves 8 Hz apart or more
        held = np.zeros(len(det), dtype=bool)
        for tl in tls:
            s = src[tl.rows]
            s = s[s >= 0]
            v, c = np.unique(s, return_counts=True)
            major = v[np.argmax(c)]
            runs = [sum(1 for _ in g) for k, g in itertools.groupby(s) if k != major]
            assert max(runs, default=0) < longest_run, (seed, rates, tl.t_first_s, tl.t_last_s, runs)
            assert 1.0 - c.max() / c.sum() <= share, (seed, rates, tl.t_first_s, tl.t_last_s)
            held[tl.rows] = True
        assert held[far & (src >= 0)].mean() > 0.8, (seed, rates)


def test_tracklet_of_one_curve_is_not_cut_by_false_alarms():
    """False alarms (0.3 per scan over +-150 Hz) next to one curve do not cut its tracklet:
    a single tracklet holds 95 % of the curve's detections, on 10 seeds."""
    from dtrack.backend.association import doppler_tracklets
    for seed in range(10):
        det, src = _two_curves(2.0, 2.0, seed)         # one curve drawn twice: keep one
        keep = np.flatnonzero(src != 1)
        det = type(det)(det.t_s[keep], det.receiver[keep], det.doppler_hz[keep], det.snr_db[keep])
        src = src[keep]
        tls = doppler_tracklets(det, np.arange(len(det)), "rx1", noise_hz=1.0, min_hits=20, meet_sigma=3.0)
        assert np.isin(np.flatnonzero(src == 0), tls[0].rows).mean() > 0.95, seed


@pytest.mark.parametrize("rates", [(2.0, 0.0), (-6.0, 6.0)])
def test_tracklets_of_the_unexplained_echoes_are_cut_beside_a_followed_curve(rates):
    """The multi-target tracker links the detections no mover explains: beside a followed
    mover's curve that is its own curve plus the 30 % of the other's echoes the other did
    not win.  Judged against every detection of the receiver (``context_rows``), no tracklet
    of curve 0 holds more than 2 % of curve 1's echoes, on 10 seeds (linked alone, the
    leftovers reach 11 % of a tracklet at the slow crossing)."""
    from dtrack.backend.association import doppler_tracklets
    for seed in range(10):
        det, src = _two_curves(*rates, seed)
        rng = np.random.default_rng(100 + seed)
        free = np.flatnonzero((src != 1) | (rng.random(len(src)) < 0.3))
        tls = doppler_tracklets(det, free, "rx1", noise_hz=1.0, min_hits=20, meet_sigma=3.0,
                                context_rows=np.arange(len(det)))
        for tl in tls:
            s = src[tl.rows]
            if np.mean(s == 0) > 0.5:
                assert np.mean(s == 1) <= 0.02, (seed, rates, tl.t_first_s, tl.t_last_s)
