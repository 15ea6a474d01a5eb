"""A stronger car's echo beside the drone's: the Doppler track follows the drone (issue 16).

The situation of the car capture: on the paper site a real-dynamics flight
(:mod:`dtrack.sim.dynamics`) and the simulator's car (10 dB stronger, 10 m/s
on the road south of the area) give, per receiver, two Doppler histories
(their window means from :mod:`dtrack.evaluate.truth_doppler`) that cross.
The detections fed to :class:`~dtrack.frontend.kalman.DopplerTracker` are
what the CAF gives there: each echo's Doppler with its SNR's noise, the two
merged into one peak (the power-weighted mean) closer than ``2/T``, the
drone's masked by the car's main lobe up to ``3/T``, the drone's peak split
in two now and then, and false alarms across the band.  The track must
follow the drone: no associated detection nearer the car than the drone's
truth (where the car appears resolved from the drone: one that appears
inside the drone's main lobe is not told from it at one receiver), and the
drone's resolved echo taken at nearly every instant.

``data/car_crossing_v1_real.npz`` holds every detection of rx1 and rx2 that
the front end found on the capture where the car took rx1's track (``dtrack
simulate --level iq --flight V --seed 1 --dynamics real``, 2.5 MS/s, the
default car; ``process_capture(...).detections``): the tracker replays them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dtrack.evaluate.truth_doppler import true_window_mean_doppler_hz
from dtrack.frontend import FrontendConfig
from dtrack.frontend.kalman import DopplerTracker, measurement_sigma_hz
from dtrack.sim import Scenario
from dtrack.sim.iq import mover_trajectory
from dtrack.types import Truth

CFG = FrontendConfig()
T, HOP = CFG.window_s, CFG.hop_s


def _truths(flight_name, seed):
    """Site, drone and car window-mean Dopplers (n_rx, n_t) on the instants ``t``."""
    site, flight, _ = Scenario(flight_name, "paper", seed, dynamics="real").build()
    dur = flight.duration_s
    t_grid = np.arange(0.0, dur + 1e-9, 0.01)
    drone = Truth(t_grid, flight.position_at(t_grid))
    start = 0.35 * dur
    car_at, length = mover_trajectory("car", dur)
    t_car = np.arange(0.0, length, 0.01)
    car = Truth(t_car + start, car_at(t_car))
    t = np.arange(T / 2 + HOP, dur - T / 2 - HOP, HOP)
    n = len(site.receivers)
    f_drone = np.array([true_window_mean_doppler_hz(site, drone, t, i, T) for i in range(n)])
    inside = (t - T / 2 >= car.t_s[0]) & (t + T / 2 <= car.t_s[-1])
    f_car = np.full_like(f_drone, np.nan)
    for i in range(n):
        f_car[i, inside] = true_window_mean_doppler_hz(site, car, t[inside], i, T)
    return t, f_drone, f_car


def _detections(rng, f_d, f_c, snr_d=18.0, snr_c=28.0):
    """The CAF's peaks at one instant (module doc): Dopplers and SNRs."""
    s_d = float(measurement_sigma_hz(snr_d, T)) / 1.5     # the tone's bound, uninflated
    s_c = float(measurement_sigma_hz(snr_c, T)) / 1.5
    f, snr = [], []
    sep = abs(f_d - f_c) if np.isfinite(f_c) else np.inf
    if sep < 2.0 / T:              # unresolved: one peak between them, nearer the stronger
        w = 10 ** (snr_c / 10) / (10 ** (snr_c / 10) + 10 ** (snr_d / 10))
        f.append(w * f_c + (1 - w) * f_d + s_c * rng.standard_normal())
        snr.append(snr_c + 0.5)
    else:
        if np.isfinite(f_c):
            f.append(f_c + s_c * rng.standard_normal())
            snr.append(snr_c)
        if sep >= 3.0 / T and abs(f_d) >= CFG.zero_doppler_exclusion_hz:
            f.append(f_d + s_d * rng.standard_normal())
            snr.append(snr_d)
            if rng.random() < 0.1:     # the drone's peak split in two
                f.append(f[-1] + rng.choice([-1, 1]) * rng.uniform(0.2, 0.6))
                snr.append(snr_d - 3.0)
    for _ in range(rng.poisson(0.5)):  # false alarms
        f.append(rng.uniform(-CFG.doppler_max_hz, CFG.doppler_max_hz))
        snr.append(11.0 + rng.exponential(1.0))
    order = np.argsort(snr)[::-1]
    return np.asarray(f)[order], np.asarray(snr)[order]


def _run(flight_name, seed):
    """Per receiver: instants followed by the car, resolved-drone instants and those taken."""
    t, f_drone, f_car = _truths(flight_name, seed)
    rng = np.random.default_rng(1000 + seed)
    out = []
    for i in range(f_drone.shape[0]):
        trk = DopplerTracker(CFG)
        on_car, resolved, taken, crossings = 0, 0, 0, 0
        for k, tk in enumerate(t):
            fd, fc = f_drone[i, k], f_car[i, k]
            cand, snr = _detections(rng, fd, fc)
            st = trk.step(tk, cand, snr)
            sep = abs(fd - fc) if np.isfinite(fc) else np.inf
            crossings += int(sep < CFG.crossing_hz)
            if np.isfinite(st.f_hz):
                err = abs(st.f_hz - fd)
                on_car += int(np.isfinite(fc) and abs(st.f_hz - fc) < err and err > 2.0)
            if sep >= 3.0 / T and abs(fd) >= 4.0:
                resolved += 1
                taken += int(np.isfinite(st.f_hz) and abs(st.f_hz - fd) < 1.5)
        first = np.flatnonzero(np.isfinite(f_car[i]))
        # A car that appears inside the drone's main lobe is not told from it
        # at one receiver (only the receivers together can): not scored.
        decidable = first.size == 0 or abs(f_car[i, first[0]] - f_drone[i, first[0]]) >= 3.0 / T
        out.append((on_car if decidable else 0, resolved, taken, crossings))
    return out


# Scenes drawn for the situation: the car's Doppler crosses the drone's at
# several receivers (counted below), with the flights' own wobble and turns.
SCENES = [("V", 1), ("V", 4), ("L", 3), ("U", 2), ("U", 5), ("L", 7)]


def test_a_stronger_crossing_car_does_not_take_the_drones_track():
    on_car = resolved = taken = crossings = 0
    for flight_name, seed in SCENES:
        for c, r, tk, x in _run(flight_name, seed):
            on_car += c
            resolved += r
            taken += tk
            crossings += x
    assert crossings >= 20               # the situation arises (instants within crossing_hz)
    assert on_car == 0
    assert taken >= 0.9 * resolved


REPLAY = Path(__file__).parent / "data" / "car_crossing_v1_real.npz"


def test_the_car_capture_of_v1_real_is_gone():
    """The recorded detections of the car capture, replayed: rx1's track
    stays on the drone through the crossing near 6.6 s (the tracker before
    issue 16's fix followed the car from 6.75 s on, 16 instants)."""
    data = np.load(REPLAY)
    site, flight, _ = Scenario("V", "paper", 1, dynamics="real").build()
    t_grid = np.arange(0.0, flight.duration_s + 1e-9, 0.01)
    drone = Truth(t_grid, flight.position_at(t_grid))
    start = float(data["mover_start_s"])
    car_at, length = mover_trajectory("car", float(data["duration_s"]))
    t_car = np.arange(0.0, length, 0.01)
    car = Truth(t_car + start, car_at(t_car))
    t = data["instants_s"]
    t = t[(t - T / 2 >= 0) & (t + T / 2 <= flight.duration_s)]
    for i, rid in enumerate(("rx1", "rx2")):
        td, fd, sd = data[rid + "_t_s"], data[rid + "_doppler_hz"], data[rid + "_snr_db"]
        f_drone = true_window_mean_doppler_hz(site, drone, t, i, T)
        with_car = (t - T / 2 >= start) & (t + T / 2 <= start + length)
        f_car = np.full(len(t), np.nan)
        f_car[with_car] = true_window_mean_doppler_hz(site, car, t[with_car], i, T)
        trk = DopplerTracker(CFG)
        taken = []
        for k, tk in enumerate(t):
            sel = np.isclose(td, tk, atol=1e-6)
            st = trk.step(tk, fd[sel], sd[sel])
            for tc, fc, _ in st.confirmed:      # a track confirmed now brings its history
                taken.append((int(np.argmin(np.abs(t - tc))), fc))
            if np.isfinite(st.f_hz):
                taken.append((k, st.f_hz))
        k, f = np.array(taken).T
        k = k.astype(int)
        err = np.abs(f - f_drone[k])
        near_car = np.isfinite(f_car[k]) & (np.abs(f - f_car[k]) < err)
        assert not np.any(near_car & (err > 2.0)), rid
        assert err[with_car[k]].max() < 2.0, rid
        # the drone's echo is taken at nearly every instant where it was
        # detected, resolved from the car's (crossing_hz apart)
        seen = np.array([np.any(np.abs(fd[np.isclose(td, tk, atol=1e-6)] - f_drone[j]) < 1.5)
                         for j, tk in enumerate(t)])
        seen &= ~(np.abs(f_drone - f_car) < CFG.crossing_hz)
        got = np.zeros(len(t), dtype=bool)
        got[k[err < 1.5]] = True
        assert (got & seen & with_car).sum() >= 0.9 * (seen & with_car).sum(), rid


MERGE = Path(__file__).parent / "data" / "crossing_merge_l10_v2_real.npz"


def _replay_merge(tag, flight_name, seed):
    """The recorded detections of one receiver, replayed through a fresh
    tracker: the taken Dopplers' errors against the drone's and the car's
    window-mean truths, and whether the drone was resolved (Hz, per taken row)."""
    data = np.load(MERGE)
    site, flight, _ = Scenario(flight_name, "paper", seed, dynamics="real").build()
    t_grid = np.arange(0.0, flight.duration_s + 1e-9, 0.01)
    drone = Truth(t_grid, flight.position_at(t_grid))
    start = float(data[tag + "_mover_start_s"])
    car_at, length = mover_trajectory("car", float(data[tag + "_duration_s"]))
    t_car = np.arange(0.0, length, 0.01)
    car = Truth(t_car + start, car_at(t_car))
    t = data[tag + "_instants_s"]
    t = t[(t - T / 2 >= 0) & (t + T / 2 <= flight.duration_s)]
    td, fd, sd = data[tag + "_t_s"], data[tag + "_doppler_hz"], data[tag + "_snr_db"]
    f_drone = true_window_mean_doppler_hz(site, drone, t, 0, T)
    with_car = (t - T / 2 >= start) & (t + T / 2 <= start + length)
    f_car = np.full(len(t), np.nan)
    f_car[with_car] = true_window_mean_doppler_hz(site, car, t[with_car], 0, T)
    trk = DopplerTracker(CFG)
    taken = []
    for k, tk in enumerate(t):
        sel = np.isclose(td, tk, atol=1e-6)
        st = trk.step(tk, fd[sel], sd[sel])
        for tc, fc, _ in st.confirmed:
            taken.append((int(np.argmin(np.abs(t - tc))), fc))
        if np.isfinite(st.f_hz):
            taken.append((k, st.f_hz))
    k, f = np.array(taken).T
    k = k.astype(int)
    return f - f_drone[k], f - f_car[k], np.abs(f_drone[k] - f_car[k]) >= CFG.crossing_hz, len(t)


def test_a_merged_peak_of_a_stronger_drone_echo_keeps_the_track():
    """L seed 10 rx1 (250 kS/s capture of the end-to-end bench, the drone's
    echo 19-23 dB, the car's 15-19 dB): the two merge for 0.35 s near
    -32 Hz, the car's Doppler rate three times the drone's.  Before, the
    merged peak counted as the car's, the track coasted and was then handed
    to the car, which it followed for 3.4 s (62 rows); now the track takes
    the merged peak (the stronger echo's) as ambiguous and stays on the drone."""
    e_drone, e_car, resolved, n = _replay_merge("l10", "L", 10)
    on_car = np.isfinite(e_car) & (np.abs(e_car) < np.abs(e_drone)) & (np.abs(e_drone) > 2.0)
    assert on_car.sum() == 0
    # the drone's echo is followed where it is resolved from the car's
    assert (np.abs(e_drone[resolved]) < 2.0).mean() >= 0.95
    assert len(e_drone) >= 0.85 * n


def test_a_merged_peak_of_a_stronger_car_echo_does_not_take_the_track():
    """V seed 2 rx1: the drone's echo (14-19 dB) passes through the car's
    (25-28 dB) at 30 Hz/s against 12.  The merged peak is the car's (a
    merged peak lies nearer the stronger echo): taking it would bend the
    track onto the car; the track coasts through instead and goes on with
    the drone."""
    e_drone, e_car, resolved, n = _replay_merge("v2", "V", 2)
    on_car = np.isfinite(e_car) & (np.abs(e_car) < np.abs(e_drone)) & (np.abs(e_drone) > 2.0)
    assert on_car.sum() <= 1
    assert (np.abs(e_drone[resolved]) < 2.0).mean() >= 0.95
