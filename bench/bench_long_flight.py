#!/usr/bin/env python3
"""Long flights: wall time and memory of the online tracker end to end.

    nice -n 10 python bench/bench_long_flight.py [--minutes 2,10,30] [--mode online] [--code DIR]

Each flight (a Doppler-level ``curve`` flight of ``dtrack.sim`` on the paper
site, seed 0) is simulated once into ``--cache`` (by default a folder under
the system's temporary folder) and then tracked in a fresh
process, so each run's peak RSS is its own (imports, the Doppler table and
the tracker; not the simulator).  Printed per flight: wall time of
``track_measurements`` (online, then the final smoothing), the peak RSS and
the RSS sampled after each minute of flight, the largest RSS after the
last batch was consumed (sampled every 5 ms: the final smoothing's own
peak, and when it came), the CPU time (all of it and
until the last batch was consumed: the wall time depends on the shared
machine's load), and all against the shortest
flight of the same run (the baseline).  ``--code DIR`` runs another checkout's
dtrack (e.g. the code before a change) on the same cached flights.

Targets (issue 15): online memory flat after the first minute (a 30-minute
flight within 100 MB of a 2-minute one) and the final smoothing linear in
the flight length (a 30-minute flight end to end in <= 90 s).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def simulate(minutes: float, path: Path, seed: int = 0):
    sys.path.insert(0, str(ROOT))
    import numpy as np
    from dtrack.sim import DopplerSimConfig, make_site
    from dtrack.sim.doppler import simulate_dopplers
    from dtrack.sim.trajectories import make_flight
    rng = np.random.default_rng(seed)
    site = make_site("paper", 10.0)
    fl = make_flight("curve", rng, altitude_m=10.0, duration_s=60.0 * minutes)
    meas, _, _ = simulate_dopplers(site, fl, rng, DopplerSimConfig())
    np.savez(path, t_s=meas.t_s, receiver=meas.receiver, doppler_hz=meas.doppler_hz)


def child(args):
    code = Path(args.code).resolve()
    sys.path.insert(0, str(code))
    import numpy as np
    from dtrack.backend.config import BackendConfig
    from dtrack.backend.tracker import track_measurements
    from dtrack.sim import make_site
    from dtrack.types import DopplerMeasurements, batches_from_measurements
    data = np.load(args.child)
    meas = DopplerMeasurements(data["t_s"], data["receiver"], data["doppler_hz"])
    site = make_site("paper", 10.0)
    rss_at = {}
    t_first = float(meas.t_s.min())

    cpu_stream_end = [float("nan")]
    online_end = {}  # RSS and wall clock when the last batch was consumed

    def stream():
        next_min = 1
        for b in batches_from_measurements(meas):
            if b.t_s - t_first >= 60.0 * next_min:
                rss_at[next_min] = _rss_mb()
                next_min += 1
            yield b
        cpu_stream_end[0] = time.process_time()
        online_end.update(rss_mb=_rss_mb(), t=time.perf_counter())

    # the largest RSS after the stream ended, and when (every 5 ms): the final smoothing's own peak
    after = {"peak_mb": 0.0, "at": float("nan")}
    stop = threading.Event()

    def sample():
        while not stop.wait(0.005):
            if online_end:
                rss = _rss_mb()
                if rss > after["peak_mb"]:
                    after.update(peak_mb=rss, at=time.perf_counter())
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    c0 = time.process_time()
    cfg = BackendConfig(mode=args.mode)
    source = stream() if args.mode == "online" else meas
    r = track_measurements(site, source, cfg)
    wall = time.perf_counter() - t0
    stop.set()
    sampler.join()
    # CPU time (the machine is shared: wall time depends on the load); "online":
    # until the last batch was consumed (the final smoothing follows it)
    out = {"wall_s": wall, "cpu_s": time.process_time() - c0, "cpu_online_s": cpu_stream_end[0] - c0,
           "rss_start_mb": rss0, "rss_end_mb": _rss_mb(),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "rss_at_minute_mb": rss_at, "rss_online_end_mb": online_end.get("rss_mb", float("nan")),
           "peak_after_online_mb": after["peak_mb"],
           "peak_after_online_at_s": after["at"] - online_end.get("t", float("nan")), "timings_s": r.timings_s, "states": int(getattr(r, "n_states", r.problem.n_states)),
           "dopplers": int(len(meas)), "trustworthy": bool(r.test.passed)}
    print("RESULT " + json.dumps(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", default="2,10,30", help="flight lengths, comma-separated")
    ap.add_argument("--mode", default="online", choices=("online", "batch"))
    ap.add_argument("--code", default=str(ROOT), help="checkout whose dtrack is run")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "dtrack-bench-long-flight"),
                    help="folder of the simulated flights (made if missing; default: under the system's "
                         "temporary folder, never inside the repository)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    minutes = [float(m) for m in args.minutes.split(",")]
    load = os.getloadavg()
    print(f"long flights, mode {args.mode}, code {args.code}; load average {load[0]:.2f} {load[1]:.2f} "
          f"{load[2]:.2f}")
    rows = []
    for m in minutes:
        path = cache / f"curve_{m:g}min.npz"
        if not path.exists():
            simulate(m, path)
        run = subprocess.run([sys.executable, __file__, "--child", str(path), "--mode", args.mode,
                              "--code", args.code], capture_output=True, text=True)
        line = [l for l in run.stdout.splitlines() if l.startswith("RESULT ")]
        if run.returncode or not line:
            print(f"{m:g} min: failed\n{run.stderr[-2000:]}")
            continue
        res = json.loads(line[0][7:])
        rows.append((m, res))
        t = res["timings_s"]
        at = res["rss_at_minute_mb"]
        first = at.get("1")
        print(f"{m:5g} min: {res['dopplers']:7d} Dopplers, {res['states']:6d} states, wall {res['wall_s']:7.1f} s "
              f"(online {t.get('online', float('nan')):6.1f} s, final smoothing "
              f"{t.get('final_smoothing', float('nan')):6.1f} s), CPU {res['cpu_s']:7.1f} s (online "
              f"{res['cpu_online_s']:6.1f} s), peak RSS {res['peak_rss_mb']:6.0f} MB, "
              f"RSS after 1 min {first if first is None else round(first)} MB, at the end "
              f"{res['rss_end_mb']:.0f} MB, trustworthy {res['trustworthy']}")
        print(f"         RSS when the last batch was consumed {res['rss_online_end_mb']:.0f} MB; largest after it "
              f"{res['peak_after_online_mb']:.0f} MB, {res['peak_after_online_at_s']:.1f} s later "
              f"(final smoothing {t.get('final_smoothing', float('nan')):.1f} s)")
        series = sorted((int(k), v) for k, v in at.items())
        step = max(1, len(series) // 6)
        print("         RSS by minute of flight: " + ", ".join(f"{k}: {v:.0f}" for k, v in series[::step]) + " MB")
    if len(rows) > 1:
        m0, r0 = rows[0]
        for m, r in rows[1:]:
            print(f"ratio {m:g} min / {m0:g} min (same-run baseline): wall {r['wall_s'] / r0['wall_s']:.2f}x, "
                  f"CPU {r['cpu_s'] / r0['cpu_s']:.2f}x "
                  f"for {m / m0:.0f}x the flight; peak RSS {r['peak_rss_mb'] - r0['peak_rss_mb']:+.0f} MB")
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
