"""Randomised scenes: sites, flights and noise drawn from one seed (the integrity bench).

Where it sits: ``bench/bench_scenes.py`` draws hundreds of scenes with
:func:`draw_scene` and writes each as a Doppler-level case with
:func:`write_scene_case` (site.json, dopplers.csv, truth.csv through
:mod:`dtrack.sim.doppler`), so the tracker meets geometries and flights that
the fixed layouts of :mod:`dtrack.sim.scenarios` never draw.

A scene is a pure function of its seed (and of the ``dynamics`` choice): every
draw comes from ``numpy.random.default_rng(seed)`` in a fixed order.  The
ranges drawn from are declared once, in :data:`RANGES`, and the tests check
every scene against them:

- 3-5 receivers on a ring of radius 18-40 m around the flight area, at
  azimuths at least 40 degrees apart, heights 1.5-10 m;
- 1-3 illuminators at azimuths drawn freely, 150-800 m away, 20-45 m high,
  carriers 1.8-2.2 GHz; with probability 0.25 one illuminator serves every
  receiver;
- a flight: the seed's V, L, U, a smooth ``curve``, ``hover`` (hover, then
  legs), or ``turns`` (4-8 legs with random turns of 30-150 degrees, kept
  inside the area); at 0.7-6 m/s (the curve at what its shape allows);
  short (6-10 s, probability 0.35) or long (30-60 s; a shape whose legs are
  drawn too short to fill it at 0.7 m/s lasts what its longest of
  :data:`DRAWS` draws gives);
- Doppler noise 0.1-2 Hz (log-uniform), the default window and hop;
- optionally ``dynamics="real"``: the shape flown by the closed-loop
  multirotor of :mod:`dtrack.sim.dynamics` (wobble, gusts, speed changes).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dtrack.io.site import Illuminator, Origin, Receiver, Site, write_site
from dtrack.io.tables import write_dopplers, write_truth
from dtrack.sim.doppler import T0_UTC, DopplerSimConfig, simulate_dopplers, truth_of
from dtrack.sim.dynamics import DYNAMICS, FlightDynamics, fly
from dtrack.sim.trajectories import FINE_STEP_S, Trajectory, legs_flight, make_flight

#: Flight shapes a scene draws from.
SCENE_FLIGHTS = ("V", "L", "U", "curve", "hover", "turns")

#: Every range a scene is drawn from (units in the names; min, max).
RANGES = {
    "receivers": (3, 5),
    "receiver_ring_m": (18.0, 40.0),
    "receiver_min_separation_deg": (40.0, 40.0),
    "receiver_height_m": (1.5, 10.0),
    "illuminators": (1, 3),
    "illuminator_range_m": (150.0, 800.0),
    "illuminator_height_m": (20.0, 45.0),
    "carrier_hz": (1.8e9, 2.2e9),
    "altitude_m": (8.0, 40.0),
    "speed_mps": (0.7, 6.0),
    "short_duration_s": (6.0, 10.0),
    "long_duration_s": (30.0, 60.0),
    "noise_hz": (0.1, 2.0),
    "area_radius_m": (15.0, 25.0),
}
#: Chance that one illuminator serves every receiver.
P_ONE_ILLUMINATOR = 0.25
#: Chance that a flight is short.
P_SHORT = 0.35
#: Draws of a flight before a scene takes the longest one (module doc).
DRAWS = 20

_ORIGIN = Origin(22.6025, 113.9968, 40.0)


@dataclass(frozen=True)
class Scene:
    """One drawn scene.

    Attributes
    ----------
    seed : int
    site : Site
        Planar (``target_altitude_m`` known).
    flight : Trajectory
        The truth, cut to ``duration_s``.
    shape : str
        One of :data:`SCENE_FLIGHTS`.
    dynamics : {"ideal", "real"}
    duration_s : float
    noise_hz : float
        Standard deviation of the Dopplers' Gaussian noise, Hz.
    speed_mps : float
        Commanded cruise speed (the curve's: its mean speed), m/s.
    one_illuminator : bool
        Every receiver on one illuminator.
    """

    seed: int
    site: Site
    flight: Trajectory
    shape: str
    dynamics: str
    duration_s: float
    noise_hz: float
    speed_mps: float
    one_illuminator: bool

    def facts(self) -> dict:
        """The scene's draws as plain numbers (for ``scene.json`` and the bench's table)."""
        return {"seed": self.seed, "shape": self.shape, "dynamics": self.dynamics,
                "duration_s": self.duration_s, "noise_hz": self.noise_hz, "speed_mps": self.speed_mps,
                "receivers": len(self.site.receivers), "illuminators": len(self.site.illuminators),
                "one_illuminator": self.one_illuminator, "altitude_m": self.site.target_altitude_m}


def _receivers(rng, illuminator_ids):
    lo, hi = RANGES["receivers"]
    n = int(rng.integers(lo, hi + 1))
    sep = math.radians(RANGES["receiver_min_separation_deg"][0])
    # azimuths at least `sep` apart: n gaps of sep plus a random share of the rest of the circle
    gaps = sep + rng.dirichlet(np.ones(n)) * (2 * math.pi - n * sep)
    az = rng.uniform(-math.pi, math.pi) + np.concatenate([[0.0], np.cumsum(gaps[:-1])])
    ring = rng.uniform(*RANGES["receiver_ring_m"], size=n)
    height = rng.uniform(*RANGES["receiver_height_m"], size=n)
    served = rng.integers(0, len(illuminator_ids), size=n)
    served[: len(illuminator_ids)] = np.arange(min(n, len(illuminator_ids)))  # every illuminator serves one
    return tuple(Receiver(f"rx{i + 1}", np.array([ring[i] * math.cos(az[i]), ring[i] * math.sin(az[i]),
                                                  height[i]]), illuminator_ids[served[i]], f"rx{i + 1}")
                 for i in range(n))


def _illuminators(rng):
    one = bool(rng.random() < P_ONE_ILLUMINATOR)
    lo, hi = RANGES["illuminators"]
    n = 1 if one else int(rng.integers(max(lo, 2), hi + 1))
    ills = {}
    for j in range(n):
        az = rng.uniform(-math.pi, math.pi)
        rng_m = rng.uniform(*RANGES["illuminator_range_m"])
        h = rng.uniform(*RANGES["illuminator_height_m"])
        ident = f"bs{j + 1}"
        ills[ident] = Illuminator(ident, np.array([rng_m * math.cos(az), rng_m * math.sin(az), h]),
                                  float(rng.uniform(*RANGES["carrier_hz"])))
    return ills, one


def _turns(rng, n_legs, leg_m, radius_m):
    """Headings of legs with random turns of 30-150 degrees, each leg turned
    back towards the centre when its end would leave the area."""
    headings, ends = [], np.zeros(2)
    h = rng.uniform(-math.pi, math.pi)
    for i in range(n_legs):
        if i:
            h += math.radians(rng.uniform(30.0, 150.0)) * rng.choice([-1, 1])
        end = ends + leg_m[i] * np.array([math.cos(h), math.sin(h)])
        if np.linalg.norm(end) > radius_m:
            # towards the centre, give or take 45 degrees
            h = math.atan2(-ends[1], -ends[0]) + rng.uniform(-math.pi / 4, math.pi / 4)
            end = ends + leg_m[i] * np.array([math.cos(h), math.sin(h)])
        headings.append(h)
        ends = end
    return headings


def _ideal_flight(rng, shape, duration_s, speed_mps, radius_m, altitude_m):
    """The ideal flight of ``shape``, at least ``duration_s`` long where its shape allows."""
    if shape == "curve":
        return make_flight("curve", rng, area_size_m=2 * radius_m, altitude_m=altitude_m,
                           duration_s=duration_s)
    if shape == "turns":
        n_legs = int(rng.integers(4, 9))
        total = speed_mps * (duration_s - 1.0)
        leg = rng.dirichlet(np.ones(n_legs)) * total * 0.6 + total * 0.4 / n_legs
        headings = _turns(rng, n_legs, leg, radius_m)
        fl = legs_flight(headings, leg, speed_mps, altitude_m=altitude_m, name="turns")
        return _centred(fl)
    return make_flight(shape, rng, area_size_m=2 * radius_m, altitude_m=altitude_m, speed_mps=speed_mps)


def _centred(fl: Trajectory) -> Trajectory:
    pos = fl.position_m.copy()
    lo, hi = pos[:, :2].min(0), pos[:, :2].max(0)
    pos[:, :2] -= 0.5 * (lo + hi)
    return Trajectory(fl.t_s, pos, fl.velocity_mps, fl.name)


def _cut(fl: Trajectory, duration_s: float) -> Trajectory:
    m = int(np.searchsorted(fl.t_s, fl.t_s[0] + duration_s + FINE_STEP_S / 2))
    return Trajectory(fl.t_s[:m] - fl.t_s[0], fl.position_m[:m], fl.velocity_mps[:m], fl.name)


#: Commanded path length of each leg shape at unit scale, for the speed that
#: fills a duration (V, L: two legs of up to 30 m; U: 30 + 20 + 30; hover: two of up to 20).
_SHAPE_LENGTH_M = {"V": 40.0, "L": 40.0, "U": 60.0, "hover": 30.0}


def draw_scene(seed: int, dynamics: str = "ideal") -> Scene:
    """Draw one scene (module doc); a pure function of ``seed`` and ``dynamics``.

    Parameters
    ----------
    seed : int
    dynamics : {"ideal", "real"}
        ``real``: the ideal shape is the reference of a closed-loop multirotor
        (:func:`dtrack.sim.dynamics.fly`).

    Returns
    -------
    Scene
    """
    if dynamics not in DYNAMICS:
        raise ValueError(f"unknown dynamics {dynamics!r}; choose from {', '.join(DYNAMICS)}")
    rng = np.random.default_rng(seed)
    ills, one = _illuminators(rng)
    receivers = _receivers(rng, list(ills))
    altitude = float(rng.uniform(*RANGES["altitude_m"]))
    shape = SCENE_FLIGHTS[int(rng.integers(len(SCENE_FLIGHTS)))]
    short = bool(rng.random() < P_SHORT)
    duration = float(rng.uniform(*RANGES["short_duration_s" if short else "long_duration_s"]))
    radius = float(rng.uniform(*RANGES["area_radius_m"]))
    lo_v, hi_v = RANGES["speed_mps"]
    speed = float(math.exp(rng.uniform(math.log(lo_v), math.log(hi_v))))
    if shape in _SHAPE_LENGTH_M:
        # slow enough that the shape fills the duration (it is cut to it); a
        # long flight of a small shape is a slow one
        hover = 4.0 if shape == "hover" else 0.0
        fill = _SHAPE_LENGTH_M[shape] * 0.5 / max(duration - 1.0 - hover, 1.0)
        speed = float(np.clip(min(speed, fill) if not short else speed, lo_v, hi_v))
    noise = float(math.exp(rng.uniform(*np.log(RANGES["noise_hz"]))))
    # a real flight is slowed by its speed changes: some reserve, then cut
    reserve = 1.25 if dynamics == "real" else 1.0
    site = Site(ills, receivers, altitude, _ORIGIN)
    longest = None
    for _ in range(DRAWS):
        fl = _ideal_flight(rng, shape, duration * reserve, speed, radius, altitude)
        if dynamics == "real":
            params = FlightDynamics.draw(rng, cruise_mps=speed)
            fl = fly(fl, rng, params, altitude)
            fl = _centred(fl)
        if fl.duration_s >= duration - FINE_STEP_S:
            break
        longest = fl if longest is None or fl.duration_s > longest.duration_s else longest
        speed = max(lo_v, 0.7 * speed)  # too short a path at this speed: slower
    else:
        # the shape's legs, drawn short, do not fill the duration even at the
        # lowest speed (seed 150: a hover of 41-56 s for 59 s): the scene
        # lasts what its longest draw gives (still a long flight)
        fl = longest
        duration = float(fl.duration_s)
    fl = _cut(fl, duration)
    if shape == "curve":
        speed = float(np.mean(np.linalg.norm(fl.velocity_mps[:, :2], axis=1)))
    return Scene(int(seed), site, fl, shape, dynamics, float(fl.duration_s), noise, speed, one)


def write_scene_case(out_dir, scene: Scene) -> dict:
    """Write ``scene`` as a Doppler-level case folder.

    Writes ``site.json`` (with ``t0_utc``), ``dopplers.csv`` and ``truth.csv``
    (x, y, z) as :func:`dtrack.sim.doppler.write_doppler_case` does, from the
    same simulator, and ``scene.json`` (:meth:`Scene.facts`: the noise the
    tracker should be told, the shape and the rest).  The noise is drawn from
    ``default_rng(seed + 1_000_003)``, so the flight's draws stay those of
    :func:`draw_scene`.

    Returns
    -------
    dict
        :meth:`Scene.facts` plus the case folder and the Doppler count.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(scene.seed + 1_000_003)
    config = DopplerSimConfig(noise_hz=scene.noise_hz)
    measurements, _, _ = simulate_dopplers(scene.site, scene.flight, rng, config)
    write_site(out / "site.json", replace(scene.site, t0_utc=T0_UTC))
    write_dopplers(out / "dopplers.csv", measurements)
    write_truth(out / "truth.csv", truth_of(scene.flight, config.truth_step_s, planar=False))
    facts = scene.facts()
    (out / "scene.json").write_text(json.dumps(facts, indent=2) + "\n")
    return {**facts, "case": str(out), "measurements": int(len(measurements))}
