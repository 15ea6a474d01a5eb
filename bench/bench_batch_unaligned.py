#!/usr/bin/env python3
"""Batch time of four-receiver flights whose receivers have their own instant grids (issue 14).

    nice -n 10 python bench/bench_batch_unaligned.py [--seeds 0-9] [--baseline DIR]

Cases: every ``--flights`` x ``--sites`` x seed whose flight lasts 20-30 s
(the issue's 25 s, four-receiver flight), simulated at Doppler level (1 Hz);
"unaligned": each receiver's windows shifted by U(0, hop) drawn from
``default_rng([seed, 12])`` (the first receiver's by 0, as
``bench_calibration.py --sections grid``), "aligned": the same flight on one
common grid.  Each is tracked in batch mode (``track_measurements``); printed
per case: states, wall and CPU time, p90 position error and mean NEES
against the truth.  ``--baseline DIR`` runs another checkout's dtrack (e.g.
the code before a change) on the same cases in a child process of the same
run: the time ratios and the largest difference between the two tracks (in
their own sigmas) are printed, so a speed-up is seen to keep the numbers.

Target (issue 14): the 25 s four-receiver unaligned batch in <= 3 s.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def child(args):
    sys.path.insert(0, str(Path(args.code).resolve()))
    import numpy as np
    from dtrack.backend.config import BackendConfig
    from dtrack.backend.tracker import track_measurements
    from dtrack.evaluate.metrics import error_quantile_m, nees, position_errors_m
    from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers
    from dtrack.sim.doppler import truth_of
    rows, tracks = [], {}
    for flight in args.flights.split(","):
        for site in args.sites.split(","):
            for seed in _seeds(args.seeds):
                s, f, _ = Scenario(flight, site, seed).build()
                if not 20.0 <= f.duration_s <= 30.0:
                    continue
                hop = DopplerSimConfig().hop_s
                phases = np.r_[0.0, np.random.default_rng([seed, 12]).uniform(0.0, hop, len(s.receivers) - 1)]
                for kind, ph in (("aligned", ()), ("unaligned", tuple(phases))):
                    s, f, rng = Scenario(flight, site, seed).build()
                    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(noise_hz=args.noise_hz,
                                                                               grid_offsets_s=ph))
                    truth = truth_of(f, 0.05, planar=s.is_planar)
                    w0, c0 = time.perf_counter(), time.process_time()
                    try:
                        r = track_measurements(s, meas, BackendConfig(mode="batch", noise_hz=args.noise_hz))
                    except Exception as exc:  # noqa: BLE001 - counted, printed
                        print(f"  {flight}/{site}/{seed} {kind}: {type(exc).__name__}: {exc}", file=sys.stderr)
                        continue
                    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                    _, err = position_errors_m(r.track, truth)
                    key = f"{flight}/{site}/{seed}/{kind}"
                    rows.append({"case": key, "duration_s": float(f.duration_s), "states": int(r.problem.n_states),
                                 "wall_s": wall, "cpu_s": cpu, "p90_m": float(error_quantile_m(err, 0.9)),
                                 "nees": float(np.mean(nees(r.track, truth))), "dim": int(r.problem.dim)})
                    tracks[key + "|p"] = r.track.position_m
                    tracks[key + "|c"] = r.track.covariance_m2
    np.savez(args.save, **tracks)
    print("RESULT " + json.dumps(rows))


def run(code, args, save):
    cmd = [sys.executable, __file__, "--child", "--code", str(code), "--save", save, "--flights", args.flights,
           "--sites", args.sites, "--seeds", args.seeds, "--noise-hz", str(args.noise_hz)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    sys.stderr.write(proc.stderr[-3000:])
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    return json.loads(line[0][7:]) if line else []


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", default="V,L,U,curve,hover")
    ap.add_argument("--sites", default="four-receivers")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--noise-hz", type=float, default=1.0)
    ap.add_argument("--code", default=str(ROOT))
    ap.add_argument("--baseline", default=None)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--save", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args)
    import numpy as np
    load = os.getloadavg()
    print(f"batch, unaligned grids: code {args.code}, baseline {args.baseline}; load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        new = run(args.code, args, os.path.join(tmp, "code.npz"))
        base = run(args.baseline, args, os.path.join(tmp, "base.npz")) if args.baseline else []
        tn = np.load(os.path.join(tmp, "code.npz"))
        tb = np.load(os.path.join(tmp, "base.npz")) if base else None
        by_base = {r["case"]: r for r in base}
        for r in new:
            line = (f"{r['case']:34s} {r['duration_s']:5.1f} s {r['states']:5d} states: wall {r['wall_s']:5.2f} s, "
                    f"CPU {r['cpu_s']:5.2f} s; p90 {r['p90_m']:6.3f} m, NEES {r['nees']:5.2f} (dim {r['dim']})")
            b = by_base.get(r["case"])
            if b is not None:
                sig = np.sqrt(np.trace(tb[r["case"] + "|c"], axis1=1, axis2=2))
                same = tn[r["case"] + "|p"].shape == tb[r["case"] + "|p"].shape
                d = (np.linalg.norm(tn[r["case"] + "|p"] - tb[r["case"] + "|p"], axis=1) / sig).max() if same \
                    else float("nan")
                line += (f" | baseline {b['states']} states, wall {b['wall_s']:5.2f} s, CPU {b['cpu_s']:5.2f} s "
                         f"(CPU ratio {r['cpu_s'] / b['cpu_s']:.2f}), p90 {b['p90_m']:.3f} m, NEES {b['nees']:.2f}; "
                         f"tracks differ by {d:.1e} sigma")
            print(line)
        for kind in ("aligned", "unaligned"):
            mine = [r for r in new if r["case"].endswith("/" + kind)]
            if not mine:
                continue
            msg = (f"{kind}: {len(mine)} cases, wall median {np.median([r['wall_s'] for r in mine]):.2f} s max "
                   f"{max(r['wall_s'] for r in mine):.2f} s, CPU median {np.median([r['cpu_s'] for r in mine]):.2f} s "
                   f"max {max(r['cpu_s'] for r in mine):.2f} s; mean NEES {np.mean([r['nees'] for r in mine]):.2f}, "
                   f"median p90 {np.median([r['p90_m'] for r in mine]):.3f} m")
            theirs = [by_base[r["case"]] for r in mine if r["case"] in by_base]
            if theirs:
                msg += (f" | baseline CPU median {np.median([r['cpu_s'] for r in theirs]):.2f} s max "
                        f"{max(r['cpu_s'] for r in theirs):.2f} s")
            print(msg)
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
