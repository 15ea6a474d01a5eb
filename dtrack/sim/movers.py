"""Scenes with several movers at Doppler level: every echo, misses and false alarms.

What an ideal multi-echo front end would hand the tracker (``detections.csv``,
contract 1.1): per receiver and instant, one row per mover whose echo was
detected (its window-mean Doppler, :func:`dtrack.sim.doppler.mean_dopplers_hz`,
plus Gaussian noise, and its SNR), and false alarms uniform over the searched
Doppler span.  A mover is a :class:`Mover`: a path (a
:class:`~dtrack.sim.trajectories.Trajectory`), the span of time it is in
view, an SNR per receiver and a detection probability.

The truth of every mover goes to ``truths.csv`` (header
``target,t_s,x_m,y_m,z_m``: ``target`` is the mover's index in the scene,
0 the drone, rows of one target in time order, only while it is in view);
``truth.csv`` stays the drone's (the single-target contract).  ``truths.csv``
is read and written by :func:`dtrack.io.tables.read_truths` /
:func:`~dtrack.io.tables.write_truths`.

Scenes (:func:`make_scene`):

- ``drone``: the drone alone;
- ``walker``: the drone and the walker of ``walker-car``;
- ``walker-car``: the drone, a walker (1-1.8 m/s, 1.2 m high) whose echo is
  stronger than the drone's at one receiver at least, and a car (8-14 m/s on
  a straight road south of the area, 1 m high, in view 8-15 s);
- ``two-drones``: two drones whose Dopplers cross at one receiver at least
  (the second flight is redrawn, at most 50 times, until they cross).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dtrack.backend.models import measurement_times_s
from dtrack.io.site import Site, write_site
from dtrack.io.tables import write_detections, write_dopplers, write_truth, write_truths
from dtrack.sim.doppler import T0_UTC, mean_dopplers_hz
from dtrack.sim.scenarios import AREA_CENTER_M, AREA_SIZE_M, make_site
from dtrack.sim.trajectories import FINE_STEP_S, Trajectory, make_flight
from dtrack.types import Detections, DopplerMeasurements, Truth

#: Scenes :func:`make_scene` builds.
SCENES = ("drone", "walker", "walker-car", "two-drones")


@dataclass
class Mover:
    """One thing that moves in the scene.

    Attributes
    ----------
    kind : str
        ``drone``, ``walker`` or ``car`` (for the report; the tracker never sees it).
    path : Trajectory
        Positions (x, y, z) in m over the scene's clock.
    snr_db : ndarray, shape (n_receivers,)
        Echo SNR at each receiver, dB (written to detections.csv).
    t_start_s, t_end_s : float
        When the mover is in view, s.
    detection_probability : float
        Chance that its echo is detected at one receiver and instant.
    """

    kind: str
    path: Trajectory
    snr_db: np.ndarray
    t_start_s: float = 0.0
    t_end_s: float = np.inf
    detection_probability: float = 0.92

    def in_view(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return (t >= self.t_start_s) & (t <= self.t_end_s)


@dataclass(frozen=True)
class DetectionSimConfig:
    """Parameters of the multi-mover Doppler-level simulator.

    Attributes
    ----------
    window_s, hop_s : float
        Integration window and spacing of the instants, s.
    noise_hz : float
        Standard deviation of a detection's Doppler noise, Hz.
    false_alarms_per_instant : float
        Mean number (Poisson) of false alarms per receiver and instant.
    doppler_span_hz : float
        False alarms are uniform in [-span, +span] Hz outside the blind band;
        echoes beyond the span are not detected.
    blind_below_hz : float
        Nothing is detected with |Doppler| below this (clutter cancellation), Hz.
    false_alarm_snr_db : float
        SNR of the weakest false alarm, dB; above it exponential with a 2 dB mean.
    truth_step_s : float
        Row spacing of truth.csv and truths.csv, s.
    """

    window_s: float = 0.5
    hop_s: float = 0.05
    noise_hz: float = 1.0
    false_alarms_per_instant: float = 0.3
    doppler_span_hz: float = 150.0
    blind_below_hz: float = 2.0
    false_alarm_snr_db: float = 13.0
    truth_step_s: float = 0.05


def simulate_detections(site: Site, movers, rng: np.random.Generator, duration_s: float,
                        config: DetectionSimConfig = DetectionSimConfig()):
    """Every echo of every mover at every receiver and instant, misses and false alarms.

    Parameters
    ----------
    site : Site
    movers : sequence of Mover
    rng : numpy.random.Generator
    duration_s : float
        Length of the scene, s.
    config : DetectionSimConfig

    Returns
    -------
    detections : Detections
    source : ndarray of int, shape (n,)
        The mover index of each row, -1 for a false alarm (for evaluation).
    """
    c = config
    t = measurement_times_s(duration_s, c.window_s, c.hop_s)
    ids = np.array(site.receiver_ids)
    n_rx = len(ids)
    rows_t, rows_r, rows_f, rows_s, rows_m = [], [], [], [], []
    for m, mover in enumerate(movers):
        # the whole window in view: the echo is integrated over all of it
        inside = mover.in_view(t - c.window_s / 2) & mover.in_view(t + c.window_s / 2)
        if not inside.any():
            continue
        tt = t[inside]
        clean = mean_dopplers_hz(site, mover.path, tt, c.window_s)        # (n_rx, n)
        noisy = clean + c.noise_hz * rng.standard_normal(clean.shape)
        hit = rng.random(clean.shape) < mover.detection_probability
        hit &= (np.abs(clean) >= c.blind_below_hz) & (np.abs(clean) <= c.doppler_span_hz)
        ii, kk = np.nonzero(hit)
        snr = np.asarray(mover.snr_db, dtype=float)[ii] + rng.normal(0.0, 1.0, len(ii))
        rows_t.append(tt[kk]); rows_r.append(ids[ii]); rows_f.append(noisy[ii, kk])
        rows_s.append(snr); rows_m.append(np.full(len(ii), m))
    if c.false_alarms_per_instant > 0:
        counts = rng.poisson(c.false_alarms_per_instant, size=(n_rx, len(t)))
        ii, kk = np.nonzero(counts)
        ii, kk = np.repeat(ii, counts[ii, kk]), np.repeat(kk, counts[ii, kk])
        lo, hi = c.blind_below_hz, c.doppler_span_hz
        f = rng.uniform(lo, hi, len(ii)) * rng.choice([-1.0, 1.0], len(ii))
        rows_t.append(t[kk]); rows_r.append(ids[ii]); rows_f.append(f)
        rows_s.append(c.false_alarm_snr_db + rng.exponential(2.0, len(ii)))
        rows_m.append(np.full(len(ii), -1))
    if not rows_t:
        return Detections(np.zeros(0), np.zeros(0, dtype=str), np.zeros(0), np.zeros(0)), np.zeros(0, int)
    tt, rr, ff, ss, mm = (np.concatenate(x) for x in (rows_t, rows_r, rows_f, rows_s, rows_m))
    # time order; within an instant a receiver's rows strongest first, as a front end lists them
    order = np.lexsort((-ss, rr, tt))
    return Detections(tt[order], rr[order], ff[order], ss[order]), mm[order]


def strongest_per_instant(detections: Detections) -> DopplerMeasurements:
    """The single-target hand-off: the strongest detection per receiver and instant.

    What a front end that keeps one Doppler per receiver hands on (the
    ``dopplers.csv`` of a multi-mover scene, for comparison).
    """
    d = detections
    order = np.lexsort((-d.snr_db, d.receiver, d.t_s))
    t, r = d.t_s[order], d.receiver[order]
    first = np.ones(len(t), dtype=bool)
    first[1:] = (np.abs(np.diff(t)) > 1e-9) | (r[1:] != r[:-1])
    keep = order[first]
    return DopplerMeasurements(d.t_s[keep], d.receiver[keep], d.doppler_hz[keep], d.snr_db[keep])


def _straight(start_m, velocity_mps, duration_s: float, name: str) -> Trajectory:
    t = np.arange(0.0, duration_s + FINE_STEP_S / 2, FINE_STEP_S)
    v = np.asarray(velocity_mps, dtype=float)
    return Trajectory(t, np.asarray(start_m, dtype=float) + t[:, None] * v, np.tile(v, (len(t), 1)), name)


def _walker(rng, duration_s: float) -> Trajectory:
    """A walk across the area: 1-1.8 m/s, heading changes of up to 60 degrees every 6-10 s."""
    speed = rng.uniform(1.0, 1.8)
    t = np.arange(0.0, duration_s + FINE_STEP_S / 2, FINE_STEP_S)
    heading = np.empty(len(t))
    h, t_next, k0 = rng.uniform(-np.pi, np.pi), 0.0, 0
    turn_s = 2.0                       # a turn takes 2 s (bounded acceleration)
    for seg in range(1000):
        t_leg = rng.uniform(6.0, 10.0)
        h_new = h + np.deg2rad(rng.uniform(-60, 60))
        sel = (t >= t_next) & (t < t_next + t_leg)
        s = np.clip((t[sel] - t_next) / turn_s, 0, 1)
        heading[sel] = h + (h_new - h) * 0.5 * (1 - np.cos(np.pi * s)) if seg else h_new
        h, t_next = h_new, t_next + t_leg
        if t_next > t[-1]:
            break
    vel = np.column_stack([speed * np.cos(heading), speed * np.sin(heading), np.zeros(len(t))])
    pos = np.cumsum(vel, axis=0) * FINE_STEP_S
    pos -= pos[0]
    lo, hi = pos[:, :2].min(0), pos[:, :2].max(0)
    pos[:, :2] += np.asarray(AREA_CENTER_M) - 0.5 * (lo + hi) + rng.uniform(-8, 8, 2)
    pos[:, 2] = 1.2
    return Trajectory(t, pos, vel, "walker")


def _drone(rng, duration_s: float, altitude_m: float) -> Trajectory:
    return make_flight("curve", rng, area_center_m=AREA_CENTER_M, area_size_m=AREA_SIZE_M,
                       altitude_m=altitude_m, duration_s=duration_s)


def _crosses(site, a: Trajectory, b: Trajectory, duration_s, window_s=0.5, hop_s=0.05) -> bool:
    t = measurement_times_s(duration_s, window_s, hop_s)
    da, db = mean_dopplers_hz(site, a, t, window_s), mean_dopplers_hz(site, b, t, window_s)
    s = np.sign(da - db)
    return bool(np.any(s[:, 1:] * s[:, :-1] < 0))


def make_scene(scene: str, seed: int, *, layout: str = "paper", duration_s: float = 25.0,
               drone_snr_db: float = 16.0, drone_miss: float = 0.08):
    """A reproducible scene with its site, movers and generator.

    Parameters
    ----------
    scene : {"drone", "walker-car", "two-drones"}
        See the module doc.
    seed : int
    layout : str
        A site layout of :func:`dtrack.sim.scenarios.make_site` (2-D ones).
    duration_s : float
        Length of the scene, s.
    drone_snr_db : float
        The drone's echo SNR at every receiver, dB.
    drone_miss : float
        Chance that the drone's echo is missed at one receiver and instant.

    Returns
    -------
    site : Site
    movers : list of Mover
        ``movers[0]`` is the drone.
    rng : numpy.random.Generator
        For everything drawn after (detections).
    """
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose from {', '.join(SCENES)}")
    rng = np.random.default_rng(seed)
    altitude = float(rng.uniform(8.0, 15.0))
    site = make_site(layout, altitude)
    n_rx = len(site.receivers)
    pd = 1.0 - drone_miss
    drone = Mover("drone", _drone(rng, duration_s, altitude), np.full(n_rx, drone_snr_db),
                  0.0, duration_s, pd)
    movers = [drone]
    # every scene draws the same numbers for the drone, so "drone" is the
    # same flight as the other scenes' drone of that seed
    extra = np.random.default_rng([seed, 1])
    if scene in ("walker", "walker-car"):
        walker_snr = drone_snr_db + extra.uniform(-6.0, 0.0, n_rx)
        walker_snr[extra.integers(n_rx)] = drone_snr_db + extra.uniform(4.0, 10.0)   # stronger there
        movers.append(Mover("walker", _walker(extra, duration_s), walker_snr, 0.0, duration_s, 0.92))
    if scene == "walker-car":
        speed = extra.uniform(8.0, 14.0) * extra.choice([-1.0, 1.0])
        y = extra.uniform(-45.0, -30.0)
        in_view_s = extra.uniform(8.0, 15.0)
        t_enter = extra.uniform(0.0, max(duration_s - in_view_s, 0.0))
        x0 = -np.sign(speed) * 0.5 * abs(speed) * in_view_s - speed * t_enter
        car = _straight([x0, y, 1.0], [speed, 0.0, 0.0], duration_s, "car")
        movers.append(Mover("car", car, drone_snr_db + extra.uniform(0.0, 8.0, n_rx), t_enter,
                            t_enter + in_view_s, 0.92))
    elif scene == "two-drones":
        for _ in range(50):
            other = _drone(extra, duration_s, float(extra.uniform(8.0, 15.0)))
            if _crosses(site, drone.path, other, duration_s):
                break
        # the second drone flies at its own altitude: the site's is the first's
        movers.append(Mover("drone", other, np.full(n_rx, drone_snr_db), 0.0, duration_s, pd))
    return site, movers, rng


def truths_of(movers, step_s: float = 0.05, duration_s: float | None = None):
    """Per-mover truth while in view: a list of :class:`~dtrack.types.Truth` (x, y, z).

    Rows every ``step_s`` from 0 to ``duration_s`` (default: each path's own
    duration), where the mover is in view.
    """
    out = []
    for m in movers:
        end = m.path.duration_s if duration_s is None else duration_s
        t = np.arange(0.0, end + 1e-9, step_s)
        t = t[m.in_view(t)]
        out.append(Truth(t, m.path.position_at(t)))
    return out


def write_scene_case(out_dir, scene: str, seed: int, config: DetectionSimConfig = DetectionSimConfig(),
                     *, with_dopplers: bool = False, t0_utc: str | None = T0_UTC, **scene_options) -> dict:
    """Simulate a scene and write its case folder.

    Writes ``site.json``, ``detections.csv``, ``truth.csv`` (the drone) and
    ``truths.csv`` (every mover); with ``with_dopplers`` also the
    single-target hand-off ``dopplers.csv`` (:func:`strongest_per_instant`).

    Returns
    -------
    dict
        Paths and facts of the case (movers, counts).
    """
    out = Path(out_dir)
    site, movers, rng = make_scene(scene, seed, **scene_options)
    duration = movers[0].path.duration_s
    detections, source = simulate_detections(site, movers, rng, duration, config)
    site = replace(site, t0_utc=t0_utc)
    out.mkdir(parents=True, exist_ok=True)
    write_site(out / "site.json", site)
    write_detections(out / "detections.csv", detections)
    truths = truths_of(movers, config.truth_step_s)
    write_truth(out / "truth.csv", truths[0])
    write_truths(out / "truths.csv", truths)
    if with_dopplers:
        write_dopplers(out / "dopplers.csv", strongest_per_instant(detections))
    return {"case": str(out), "scene": scene, "seed": seed, "duration_s": duration,
            "movers": [m.kind for m in movers], "detections": int(len(detections)),
            "false_alarms": int((source < 0).sum())}
