#!/usr/bin/env python3
"""Short captures and ``trustworthy`` (issue 9): does the verdict hold on the first seconds of a flight?

    nice -n 10 python bench/bench_short_captures.py [--flights V,L,U] [--seeds 1-5] [--lengths-s 3,4,6,8]
                                                    [--mode batch] [--json OUT]

The Doppler-level cases of ``bench/bench_clock_offset.py`` (paper site, the
default simulator: 1 Hz noise, 0.5 s windows every 50 ms), each cut to its
first ``--lengths-s`` seconds, tracked (``--mode``, told nothing) and judged
by the tracker's own verdict (:meth:`dtrack.backend.tracker.TrackerResult.trust`).
A 2-D track this short gets the global search of all its data for other
trajectories (``ambiguity_search_span_s``), so this is where that search
earns or loses its keep.

Per cut: runs trusted; wrong in the capture-length sense of
``bench_clock_offset`` (p90 at least max(1 m, 2x the full capture's p90));
bad and good in the scenes bench's sense (p90 > max(3x bound, 1 m); p90 <=
1.5x bound, the smoothing Cramer-Rao bound of the cut data at the truth);
trusted-and-wrong, trusted-and-bad, untrusted-and-good; and over the trusted
runs the share of instants outside ``hpl_m`` and beyond 3 sigmas (x or y).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_clock_offset import RIGHT_M, cut, make_case  # noqa: E402

from dtrack.backend.bound import cramer_rao_bound  # noqa: E402
from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.models import ConstantVelocity  # noqa: E402
from dtrack.backend.tracker import track_measurements  # noqa: E402
from dtrack.evaluate.metrics import bound_error_quantile_m, error_quantile_m, position_errors_m, truth_at  # noqa: E402
from dtrack.evaluate.suite import parse_seeds  # noqa: E402


def judge(site, meas, truth, config: BackendConfig, full_p90_m: float) -> dict:
    """Track ``meas``, and score the track and its verdict against the truth."""
    c0 = time.process_time()
    r = track_measurements(site, meas, config)
    cpu = time.process_time() - c0
    ok, why = r.trust(config)
    _, err = position_errors_m(r.track, truth)
    p90 = error_quantile_m(err, 0.9)
    inside, ref = truth_at(r.track, truth)
    e = r.track.position_m[inside] - ref
    hpl = np.asarray(r.track.extra["hpl_m"], dtype=float)[inside]
    sig = np.sqrt(np.einsum("nii->ni", r.track.covariance_m2[inside]))
    bound = cramer_rao_bound(site, meas, truth, noise_hz=config.noise_hz or 1.0, window_s=config.window_s,
                             motion=ConstantVelocity(config.accel_psd_m2ps3), step_s=r.problem.grid.step_s,
                             filtering=False)
    b90 = float(bound_error_quantile_m(bound.smoothing_cov_m2, 0.9))
    return {"p90_m": float(p90), "full_p90_m": float(full_p90_m), "bound_p90_m": b90,
            "wrong": bool(p90 >= max(RIGHT_M, 2 * full_p90_m)), "bad": bool(p90 > max(3 * b90, 1.0)),
            "good": bool(p90 <= 1.5 * b90), "trusted": bool(ok), "why": why, "cpu_s": cpu,
            "hpl_miss": float(np.mean(np.linalg.norm(e[:, :2], axis=1) > hpl)),
            "beyond3": float(np.mean(np.any(np.abs(e[:, :2]) > 3 * sig[:, :2], axis=1)))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", default="V,L,U")
    p.add_argument("--seeds", default="1-5", help="per flight, e.g. 1-5 or 1,3")
    p.add_argument("--lengths-s", default="3,4,6,8")
    p.add_argument("--mode", default="batch", choices=("batch", "online"))
    p.add_argument("--json", type=Path, default=None, help="also write every run here")
    args = p.parse_args(argv)
    config = BackendConfig(mode=args.mode)
    lengths = [float(x) for x in args.lengths_s.split(",")]
    rows = []
    for flight in args.flights.split(","):
        for seed in parse_seeds(args.seeds):
            site, meas, truth = make_case(flight, seed)
            full = track_measurements(site, meas, BackendConfig(mode="batch"))
            full_p90 = error_quantile_m(position_errors_m(full.track, truth)[1], 0.9)
            for length in lengths:
                try:
                    row = judge(site, cut(meas, length), truth, config, full_p90)
                except Exception as exc:  # noqa: BLE001 - too short to start: reported, not judged
                    print(f"{flight} {seed} {length:g} s: {type(exc).__name__}: {exc}", flush=True)
                    continue
                row.update(flight=flight, seed=seed, length_s=length)
                rows.append(row)
                print(f"{flight} {seed} {length:4.1f} s: p90 {row['p90_m']:6.2f} m (full {full_p90:.2f}, bound "
                      f"{row['bound_p90_m']:.2f}) {'wrong' if row['wrong'] else 'right'}"
                      f"{' bad' if row['bad'] else ''}{' good' if row['good'] else ''} "
                      f"trusted {row['trusted']} hpl miss {row['hpl_miss']:.2f} beyond 3 sigma {row['beyond3']:.2f} "
                      f"cpu {row['cpu_s']:.1f} s | {'; '.join(w[:60] for w in row['why'])}", flush=True)
    for length in lengths:
        rr = [r for r in rows if r["length_s"] == length]
        tr = [r for r in rr if r["trusted"]]
        print(f"[short] first {length:g} s ({len(rr)} runs): trusted {len(tr)}, wrong {sum(r['wrong'] for r in rr)}, "
              f"trusted_and_wrong {sum(r['wrong'] for r in tr)}, trusted_and_bad {sum(r['bad'] for r in tr)}, "
              f"untrusted_and_good {sum(r['good'] and not r['trusted'] for r in rr)}; trusted runs: hpl_miss "
              f"{np.mean([r['hpl_miss'] for r in tr]) if tr else 0:.3f}, beyond_3_sigma "
              f"{np.mean([r['beyond3'] for r in tr]) if tr else 0:.3f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
