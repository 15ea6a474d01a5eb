#!/usr/bin/env python3
"""Steady-state cost of one online step, this checkout against another, interleaved.

    nice -n 10 python bench/bench_online_steady.py --code OLD [--minutes 2] [--pairs 2]

The cost that sets the online part of a long flight: each step of the
``curve`` flight of ``bench/bench_long_flight.py`` (cached there) after the
first 200, with the re-checks and the re-initialisation off
(``recheck_until_s = 0``, ``reinit_factor = 1``), so that every step is the
smoother's update and the estimate only.  Each checkout runs in a fresh
process, the two alternating ``--pairs`` times (the machine is shared: the
load drifts); printed: the CPU time per step of each run, the ratio of the
means (this checkout / ``--code``) and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(code: str, flight: str):
    sys.path.insert(0, code)
    import dataclasses
    import time

    import numpy as np
    from dtrack.backend.config import BackendConfig
    from dtrack.backend.noise import resolve_noise
    from dtrack.backend.online import OnlineTracker
    from dtrack.sim import make_site
    from dtrack.types import DopplerMeasurements, batches_from_measurements
    data = np.load(flight)
    meas = DopplerMeasurements(data["t_s"], data["receiver"], data["doppler_hz"])
    cfg = resolve_noise(dataclasses.replace(BackendConfig(), reinit_factor=1.0, recheck_until_s=0.0),
                        capture=False)
    tracker = OnlineTracker(make_site("paper", 10.0), cfg)
    batches = list(batches_from_measurements(meas))
    for b in batches[:200]:
        tracker.push(b)
    c0 = time.process_time()
    for b in batches[200:]:
        tracker.push(b)
    print("RESULT " + json.dumps({"cpu_ms_per_step": (time.process_time() - c0) / (len(batches) - 200) * 1e3}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--code", required=True, help="the other checkout (e.g. main)")
    ap.add_argument("--minutes", type=float, default=2.0, help="flight length (cached by bench_long_flight.py)")
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--cache", default=str(ROOT / "out" / "bench_long_flight"))
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(*args.child)
    flight = Path(args.cache) / f"curve_{args.minutes:g}min.npz"
    if not flight.exists():
        sys.path.insert(0, str(ROOT / "bench"))
        from bench_long_flight import simulate
        flight.parent.mkdir(parents=True, exist_ok=True)
        simulate(args.minutes, flight)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    runs = {"this": [], "other": []}
    for _ in range(args.pairs):
        for name, code in (("other", str(Path(args.code).resolve())), ("this", str(ROOT))):
            out = subprocess.run([sys.executable, __file__, "--code", code, "--child", code, str(flight)],
                                 capture_output=True, text=True)
            line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
            if out.returncode or not line:
                print(f"{name} failed\n{out.stderr[-2000:]}")
                return 1
            ms = json.loads(line[0][7:])["cpu_ms_per_step"]
            runs[name].append(ms)
            print(f"  {name:5s} ({code}): {ms:.3f} ms CPU per step")
    mean = {k: sum(v) / len(v) for k, v in runs.items()}
    print(f"this / other: {mean['this'] / mean['other']:.3f} (means {mean['this']:.3f} / {mean['other']:.3f} ms); "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
