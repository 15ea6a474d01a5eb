"""Back end on data a field user produces (issues 15 and 16).

Each fault is a transformation of a clean Doppler case (a dead receiver, a
unit slip, stamps with jitter, a stray row, gaps, a second mover, ...), and
every one must end in a track with nothing non-finite in it, or in one
project error (one line).  Beside them: the grid's step and segments do not
depend on the stamps' arithmetic, the linear-time marginals equal
``gtsam.Marginals``, the solvers catch non-finite numbers where they arise.
"""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from dtrack.backend.batch import (block_tridiagonal_marginals, gtsam_marginal_covariances,
                                  levenberg_marquardt, marginal_covariances)
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import build_problem
from dtrack.backend.initialiser import extend_by_dead_reckoning, initialise
from dtrack.backend.models import MAX_STEP_S, infer_step_s, instants_s, segment_index
from dtrack.backend.online import OnlineTracker, coast_fill, track_online
from dtrack.backend.screen import screen_receivers
from dtrack.backend.tracker import track_measurements
from dtrack.errors import DtrackError, InsufficientDataError, NumericalError, UnobservableError
from dtrack.io.site import Site
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers
from dtrack.types import DopplerMeasurements, batches_from_measurements


def _case(flight="V", seed=1, t_max=6.5, site="paper"):
    s, f, rng = Scenario(flight, site, seed).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(noise_hz=1.0))
    return s, f, meas.select(meas.t_s <= t_max)


@pytest.fixture(scope="module")
def case():
    return _case()


def _with(meas, t=None, rx=None, f=None, keep=None):
    t = meas.t_s if t is None else t
    rx = meas.receiver if rx is None else rx
    f = meas.doppler_hz if f is None else f
    out = DopplerMeasurements(t, rx, f)
    return out if keep is None else DopplerMeasurements(t[keep], rx[keep], f[keep])


def _scaled_carriers(site: Site, factor, which=None):
    ills = {k: (replace(v, carrier_hz=v.carrier_hz * factor) if which in (None, k) else v)
            for k, v in site.illuminators.items()}
    return replace(site, illuminators=ills)


# Each fault: (site, measurements) -> (site, measurements).  The mode is
# either both or the one where the fault bites.
FAULTS = {
    "dead receiver (all zero)": lambda s, m: (s, _with(m, f=np.where(m.receiver == "rx2", 0.0, m.doppler_hz))),
    "every receiver dead": lambda s, m: (s, _with(m, f=np.zeros(len(m)))),
    "receiver stops early": lambda s, m: (s, _with(m, keep=(m.receiver != "rx3") | (m.t_s < 2.0))),
    "spans that do not overlap": lambda s, m: (s, _with(m, keep=((m.receiver == "rx1") & (m.t_s < 3))
                                                        | ((m.receiver == "rx2") & (m.t_s >= 3) & (m.t_s < 5.5))
                                                        | ((m.receiver == "rx3") & (m.t_s >= 5.5)))),
    "carriers in MHz": lambda s, m: (_scaled_carriers(s, 1e-6), m),
    "one carrier in MHz": lambda s, m: (_scaled_carriers(s, 1e-6, "bs1"), m),
    "Dopplers in mHz": lambda s, m: (s, _with(m, f=m.doppler_hz * 1e3)),
    "altitude 1000 m": lambda s, m: (replace(s, target_altitude_m=1000.0), m),
    "two instants": lambda s, m: (s, _with(m, keep=m.t_s <= np.unique(m.t_s)[1])),
    "one instant": lambda s, m: (s, _with(m, keep=m.t_s <= np.unique(m.t_s)[0])),
    "shorter than the start-up": lambda s, m: (s, _with(m, keep=m.t_s <= m.t_s.min() + 1.0)),
    "microsecond jitter between receivers": lambda s, m: (s, _with(
        m, t=m.t_s + np.where(m.receiver == "rx2", 3e-6, 0.0)
        + np.random.default_rng(0).uniform(-2e-6, 2e-6, len(m)))),
    "one stray row far in the future": lambda s, m: (s, DopplerMeasurements(
        np.r_[m.t_s, 1e7], np.r_[m.receiver, ["rx1"]], np.r_[m.doppler_hz, 3.0])),
    "an hour-long gap": lambda s, m: (s, _with(m, t=np.where(m.t_s > 5.0, m.t_s + 3600.0, m.t_s))),
    "one receiver a year late": lambda s, m: (s, _with(m, t=np.where(m.receiver == "rx3",
                                                                     m.t_s + 365 * 86400.0, m.t_s))),
    "a gap longer than the lag": lambda s, m: (s, _with(m, keep=(m.t_s < 4.3) | (m.t_s > 5.6))),
    "a second mover for seconds": lambda s, m: (s, _with(m, f=np.where((m.t_s > 4.3) & (m.t_s < 6.0),
                                                                       30.0 - m.doppler_hz, m.doppler_hz))),
    "receivers moved 300 m away (start far outside)": lambda s, m: (replace(s, receivers=tuple(
        replace(r, position_m=r.position_m + np.array([300.0, 0.0, 0.0])) for r in s.receivers)), m),
}


def _check(result, meas):
    """A result holds only finite numbers, on a grid bounded by the data."""
    t = result.track
    for a in (t.t_s, t.position_m, t.velocity_mps, t.covariance_m2):
        assert np.all(np.isfinite(a))
    assert np.isfinite(result.solution.cost)
    if result.online is not None:
        o = result.causal_track
        for a in (o.t_s, o.position_m, o.velocity_mps, o.covariance_m2):
            assert np.all(np.isfinite(a))
    # memory follows the data: at most one gap's worth of states per instant
    cfg = BackendConfig()
    step = result.problem.grid.step_s
    bound = len(instants_s(meas.t_s)) * (1 + cfg.max_gap_s / step) + 2 * cfg.window_s / step + 2
    assert result.n_states <= bound


@pytest.mark.parametrize("mode", ["batch", "online"])
@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_every_fault_gives_a_finite_track_or_one_line(case, fault, mode):
    site, _, meas = case
    s, m = FAULTS[fault](site, meas)
    try:
        result = track_measurements(s, m, BackendConfig(mode=mode))
    except DtrackError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    _check(result, m)


@pytest.mark.parametrize("fault", ["receiver stops early", "microsecond jitter between receivers", "one stray row far in the future",
                                   "a gap longer than the lag"])
def test_the_other_receivers_carry_the_track(case, fault):
    site, flight, meas = case
    s, m = FAULTS[fault](site, meas)
    r = track_measurements(s, m, BackendConfig(mode="batch"))
    t = r.track.t_s
    # (two receivers alone leave a mirror track on a few seconds: not asked here)
    err = np.linalg.norm(r.track.position_m - flight.position_at(t)[:, :2], axis=1)
    assert np.percentile(err, 90) < 2.0
    assert r.test.passed


@pytest.mark.parametrize("fault,text", [("every receiver dead", "dead receiver"),
                                        ("carriers in MHz", "wrong unit"),
                                        ("Dopplers in mHz", "wrong unit"),
                                        ("one instant", "instant")])
def test_what_is_wrong_is_named(case, fault, text):
    site, _, meas = case
    s, m = FAULTS[fault](site, meas)
    for mode in ("batch", "online"):
        with pytest.raises(InsufficientDataError, match=text):
            track_measurements(s, m, BackendConfig(mode=mode))


def test_a_dead_receiver_is_left_out_with_its_reason(case):
    site, _, meas = case
    s, m = FAULTS["dead receiver (all zero)"](site, meas)
    for mode in ("batch", "online"):
        r = track_measurements(s, m, BackendConfig(mode=mode))
        assert [w["left_out"] for w in r.warnings] == ["receiver rx2"]
        assert "rx2" not in set(r.problem.site.receiver_ids[i] for i in np.unique(r.problem.receiver_index))


def test_a_stream_is_screened_at_its_start_up(case):
    site, _, meas = case
    s, m = FAULTS["dead receiver (all zero)"](site, meas)
    # a stream (not a table): the start-up screens its buffer and leaves rx2 out from then on
    r = track_measurements(s, batches_from_measurements(m), BackendConfig(mode="online"))
    assert any(w["left_out"] == "receiver rx2" for w in r.warnings)
    assert r.test.passed


def test_segments_at_gaps_are_tracked_on_their_own(case):
    site, flight, meas = case
    s, m = FAULTS["an hour-long gap"](site, meas)
    for mode in ("batch", "online"):
        r = track_measurements(s, m, BackendConfig(mode=mode))
        assert len(r.segments) == 2
        t = r.track.t_s
        assert np.all(np.diff(t) > 0) and t.max() > 3600 and not np.any((t > 6.0) & (t < 3600.0))
        # states follow the data: the hour is not filled
        assert r.n_states < 400


# ---------------------------------------------------------------- the grid

def test_step_and_segments_do_not_follow_the_stamps_arithmetic():
    rng = np.random.default_rng(3)
    t = np.arange(0.25, 30.0, 0.05)
    for _ in range(30):
        stamps = np.concatenate([t + rng.uniform(-5e-6, 5e-6, len(t)) + j * rng.uniform(0, 5e-4)
                                 for j in range(3)])
        extra = rng.choice([0, 1, 2])
        if extra == 1:
            stamps = np.r_[stamps, rng.uniform(1e5, 1e9)]          # a stray row
        elif extra == 2:
            stamps = np.where(stamps > 10, stamps + rng.uniform(10, 1e5), stamps)  # a gap
        step = infer_step_s(stamps)
        assert abs(step - 0.05) < 2e-5
        seg = segment_index(stamps, 5.0)
        assert seg.max() == (0 if extra == 0 else 1)
    assert infer_step_s([0.0, 1e6]) == MAX_STEP_S
    with pytest.raises(InsufficientDataError):
        infer_step_s([3.0, 3.0 + 1e-6])


def test_normal_stamps_give_the_same_step_as_before(case):
    _, _, meas = case
    # the old rule: the most common difference of the distinct stamps
    t = np.unique(np.round(meas.t_s, 9))
    values, counts = np.unique(np.round(np.diff(t), 6), return_counts=True)
    assert infer_step_s(meas.t_s) == float(values[np.argmax(counts)])


def test_a_problem_never_spans_a_long_gap(case):
    site, _, meas = case
    _, m = FAULTS["an hour-long gap"](site, meas)
    with pytest.raises(UnobservableError, match="gap"):
        build_problem(site, m, BackendConfig())


# ------------------------------------------------------- numeric failures

@pytest.mark.parametrize("site_name,window_s,step_s", [("paper", 0.5, None), ("paper", 0.0, None),
                                                       ("paper", 0.5, 0.04), ("3d", 0.5, None)])
def test_linear_time_marginals_equal_gtsam(site_name, window_s, step_s):
    site, _, meas = _case("L", 2, t_max=5.0, site=site_name)
    cfg = BackendConfig(window_s=window_s, noise_hz=1.0, noise_model="independent")
    pr = build_problem(site, meas, cfg, step_s=step_s)
    x = levenberg_marquardt(pr, extend_by_dead_reckoning(pr, initialise(pr).x)).x
    prior = [(3, x[3] + 0.1, np.diag(np.full(pr.state_size, 4.0)))]
    for priors in ((), prior):
        a = marginal_covariances(pr, x, priors=priors)
        b = gtsam_marginal_covariances(pr, x, priors=priors)
        # (3-D: the height is weakly observed, cond ~1e10, so 1e-6 relative is round-off)
        assert np.abs(a - b).max() <= 1e-6 * np.abs(b).max()


def test_singular_information_is_caught_where_it_arises():
    eye = np.eye(4)
    diag = np.stack([eye, eye, np.diag([1.0, 1.0, 0.0, 1.0])])
    upper = np.zeros((2, 4, 4))
    with pytest.raises(np.linalg.LinAlgError, match="block 2"):
        block_tridiagonal_marginals(diag, upper)
    diag[2] = np.nan
    with pytest.raises(np.linalg.LinAlgError):
        block_tridiagonal_marginals(diag, upper)


def test_solver_refuses_a_non_finite_start(case):
    site, _, meas = case
    pr = build_problem(site, meas, BackendConfig())
    x = np.zeros((pr.n_states, pr.state_size))
    x[5, 1] = np.nan
    with pytest.raises(NumericalError):
        levenberg_marquardt(pr, x)


def test_coast_fill():
    x = np.full((5, 4), np.nan)
    x[2] = [0.0, 0.0, 1.0, 2.0]
    y = coast_fill(x, 0.5, 2)
    assert np.allclose(y[:, :2], np.outer(np.arange(-2, 3) * 0.5, [1.0, 2.0]))
    with pytest.raises(NumericalError):
        coast_fill(np.full((3, 4), np.nan), 0.5, 2)


def test_online_across_a_gap_longer_than_the_lag_has_no_nan(case):
    """Issue 16: states added and marginalised in one update were never
    recorded, so the final smoothing started from NaN and wrote NaN rows."""
    site, flight, meas = case
    _, m = FAULTS["a gap longer than the lag"](site, meas)
    online, smoothed = track_online(site, batches_from_measurements(m), BackendConfig())
    assert np.all(np.isfinite(online.x_online))
    assert np.all(np.isfinite(smoothed.solution.x)) and np.isfinite(smoothed.solution.cost)


def test_online_coasts_when_recovery_fails(case):
    site, _, meas = case

    def fail(step):
        if 10 <= step < 14:
            raise RuntimeError("injected")

    tr = OnlineTracker(site, BackendConfig(), fail_hook=fail)
    real = tr._recover
    calls = []

    def recover(batch, exc):
        calls.append(batch.t_s)
        if len(calls) <= 2:
            raise RuntimeError("recovery injected")
        return real(batch, exc)

    tr._recover = recover
    for b in batches_from_measurements(meas):
        tr.push(b)
    online, smoothed = tr.finish()
    assert any("recovery_failed" in r for r in online.rebuilds)
    assert np.all(np.isfinite(online.position_m)) and np.all(np.isfinite(online.covariance_m2))
    assert np.all(np.isfinite(smoothed.solution.x))


def test_screen_keeps_good_receivers(case):
    site, _, meas = case
    kept, dropped = screen_receivers(site, meas, BackendConfig())
    assert kept is meas and dropped == []


# ---------------------------------------------------------- short cases

def test_short_case_tracks_and_summarises(tmp_path):
    case_dir = tmp_path / "c"
    subprocess.run([sys.executable, "-m", "dtrack", "simulate", "--level", "doppler", "--flight", "V",
                    "--seed", "1", "--out", str(case_dir)], check=True, capture_output=True)
    lines = (case_dir / "dopplers.csv").read_text().splitlines()
    (case_dir / "dopplers.csv").write_text("\n".join(lines[:31]) + "\n")
    out = tmp_path / "o"
    run = subprocess.run([sys.executable, "-m", "dtrack", "track", str(case_dir), "--out", str(out)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "no step after the start-up" in run.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["online"]["steps"] == 0
    for name in ("track.csv", "track_online.csv"):
        assert "nan" not in (out / name).read_text().lower()


def test_all_dead_is_one_line_and_status_2(tmp_path):
    case_dir = tmp_path / "c"
    subprocess.run([sys.executable, "-m", "dtrack", "simulate", "--level", "doppler", "--flight", "V",
                    "--seed", "1", "--out", str(case_dir)], check=True, capture_output=True)
    lines = (case_dir / "dopplers.csv").read_text().splitlines()
    rows = [",".join(l.split(",")[:2] + ["0.0"]) for l in lines[1:200]]
    (case_dir / "dopplers.csv").write_text("\n".join([lines[0]] + rows) + "\n")
    run = subprocess.run([sys.executable, "-m", "dtrack", "track", str(case_dir), "--out",
                          str(tmp_path / "o")], capture_output=True, text=True)
    assert run.returncode == 2
    assert len(run.stderr.strip().splitlines()) == 1 and "dead receiver" in run.stderr


# ------------------------------------------------ normal cases unchanged

def test_normal_cases_give_the_numbers_of_before():
    """The final smoothing (and the causal track) on normal cases equal the
    code before issue 15's changes (tests/data/final_smoothing_before.npz,
    written by that code on the same simulated cases) to 1e-6 m (the causal
    track to 1e-4 m, see below); the covariances (linear-time marginals instead
    of gtsam.Marginals) to 1e-7 relative."""
    from pathlib import Path
    ref = np.load(Path(__file__).parent / "data" / "final_smoothing_before.npz")
    for flight, seed in (("V", 1), ("L", 2)):
        s, _, meas = _case(flight, seed, t_max=7.0)
        for mode in ("online", "batch"):
            k = f"{flight}{seed}_{mode}"
            # the defaults of that code: fixed noise and q (issue 11's calibration off), no vertical motion
            r = track_measurements(s, meas, BackendConfig(mode=mode, estimate_noise=False,
                                                          estimate_motion=False, vertical_speed_std_mps=0.0))
            assert np.array_equal(r.track.t_s, ref[k + "_t"])
            assert np.abs(r.track.position_m - ref[k + "_p"]).max() <= 1e-6
            cov = ref[k + "_cov"]
            assert np.abs(r.track.covariance_m2 - cov).max() <= 1e-7 * np.abs(cov).max()
            if mode == "online":
                # the causal track comes from LM re-solves that stop on a relative cost
                # decrease of 1e-9: the banded Cholesky's rounding (instead of a sparse LU)
                # moved one stop by an iteration on L/2, 6.2e-5 m at the track's end (0 on
                # V/1 and with the sparse LU), against causal sigmas of metres
                assert np.abs(r.online.position_m - ref[k + "_causal_p"]).max() <= 1e-4
