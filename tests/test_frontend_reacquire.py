"""A drone whose echo hides near zero Doppler is picked up again, and not the car (issue 16).

``data/reacquire_u14_real.npz`` holds every detection of the three receivers
(``detections.csv``) that main's front end (518092c) found on issue 16's
bench capture U seed 14 (``python bench/bench_end_to_end.py --dynamics real
--flights U --seeds 14 --movers car --modes batch --sample-rate-hz 250000``:
real dynamics, the default car 10 dB stronger, 250 kS/s with the default's
SNRs after integration).  At rx1 the drone's echo vanished near 0 Hz at 5.75 s
while its track's Doppler rate had run up to 32 Hz/s; the Doppler turned to
-30 Hz/s, the echo came back at 6.15 s, plain (20-30 dB) and on a clean
tentative, but the track coasted on the stale rate and, once dropped, a new
one had to start near the lost track's extrapolation: rx1 followed nothing
(and a 74 Hz false alarm) for 7 s.  The replay must take the drone's echo at
nearly every instant where it was detected, resolved from the car's, and
never the car's.

``data/reacquire_v3_real.npz`` and ``reacquire_l6_real.npz``: the same from
the bench captures V seed 3 and L seed 6, where the car's Doppler and the
drone's cross zero at rx2 in opposite directions: the car's echo vanished
near 0 Hz and came back on its line a moment after the drone's.  Main took
L6 rx2's drone at 16 % of its resolved instants (and the car at 6); a
reach wide enough for U14's turn alone handed both receivers' tracks to the
car (V3: 21 instants, L6: 79) until the lost mover was remembered.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dtrack.evaluate.truth_doppler import true_window_mean_doppler_hz
from dtrack.frontend import FrontendConfig
from dtrack.frontend.kalman import DopplerTracker
from dtrack.sim import Scenario
from dtrack.sim.iq import mover_trajectory
from dtrack.types import Truth

CFG = FrontendConfig()
T = CFG.window_s
DATA = Path(__file__).parent / "data"


def _replay(data, rid, flight_name="U", seed=14):
    """Per instant: the Doppler the tracker took (NaN: none) and whether a detection
    within 1.5 Hz of ``f_true`` existed; with the truths."""
    site, flight, _ = Scenario(flight_name, "paper", seed, dynamics="real").build()
    i = site.receiver_ids.index(rid)
    t = data["instants_s"]
    t_grid = np.arange(0.0, flight.duration_s + 1e-9, 0.01)
    f_drone = true_window_mean_doppler_hz(site, Truth(t_grid, flight.position_at(t_grid)), t, i, T)
    start = float(data["mover_start_s"])
    car_at, length = mover_trajectory("car", float(data["duration_s"]))
    t_car = np.arange(0.0, length, 0.01)
    with_car = (t - T / 2 >= start) & (t + T / 2 <= start + length)
    f_car = np.full(len(t), np.nan)
    f_car[with_car] = true_window_mean_doppler_hz(site, Truth(t_car + start, car_at(t_car)), t[with_car], i, T)
    td, fd, sd = data[rid + "_t_s"], data[rid + "_doppler_hz"], data[rid + "_snr_db"]
    trk = DopplerTracker(CFG)
    taken = np.full(len(t), np.nan)
    seen = np.zeros(len(t), dtype=bool)
    for k, tk in enumerate(t):
        sel = np.isclose(td, tk, atol=1e-6)
        st = trk.step(tk, fd[sel], sd[sel])
        for tc, fc, _ in st.confirmed:      # a track confirmed now brings its history
            taken[int(np.argmin(np.abs(t - tc)))] = fc
        if np.isfinite(st.f_hz):
            taken[k] = st.f_hz
        seen[k] = np.any(np.abs(fd[sel] - f_drone[k]) < 1.5)
    return taken, seen, f_drone, f_car


def _check(data, rid, flight_name, seed):
    taken, seen, f_drone, f_car = _replay(data, rid, flight_name, seed)
    err = np.abs(taken - f_drone)
    got = np.isfinite(taken)
    # unresolved from the car's echo: its main lobe plus half its Doppler smear over the window
    car_rate = np.gradient(f_car, data["instants_s"])
    unresolved = np.abs(f_drone - f_car) < CFG.crossing_hz + 0.5 * T * np.abs(car_rate)
    resolved = seen & ~unresolved & (np.abs(f_drone) >= 4.0)
    # never the car's echo where the two are resolved
    assert not np.any(got & ~unresolved & (np.abs(taken - f_car) < err) & (err > 2.0)), rid
    share = np.sum(resolved & got & (err < 1.5)) / np.sum(resolved)
    assert share >= 0.9, (rid, share)
    return got & (err > 5.0)


def test_the_drone_is_picked_up_after_turning_where_its_echo_hid():
    data = np.load(DATA / "reacquire_u14_real.npz")
    for rid in ("rx1", "rx2", "rx3"):
        far = _check(data, rid, "U", 14)
        # nothing far off the drone but one false start (rx3 at 0.3 s: four 11-12 dB false
        # alarms at 70 Hz, confirmed before the drone's echo at 3 Hz, as on main)
        assert far.sum() <= CFG.confirm_hits, (rid, np.flatnonzero(far))


def test_a_car_leaving_the_blind_zone_near_zero_doppler_does_not_take_the_track():
    for name, flight_name, seed in (("v3", "V", 3), ("l6", "L", 6)):
        far = _check(np.load(DATA / f"reacquire_{name}_real.npz"), "rx2", flight_name, seed)
        assert far.sum() == 0, (name, np.flatnonzero(far))
