#!/usr/bin/env python3
"""How accurate must the receivers' clocks be?  And how short may a capture be?

Sections (``--sections``, both by default):

clock   Doppler-level cases (paper site, the default simulator: 1 Hz noise,
        0.5 s windows every 50 ms) of each flight and seed, tracked in
        batch; then the same Dopplers with one receiver's stamps shifted by
        each ``--offsets-s`` (its clock runs that far ahead: every one of its
        ``t_s`` is later by the offset).  Prints, per offset, the pooled p90
        position error, its ratio to the unshifted p90 of the same cases
        (the baseline, measured in this run), the median per-case ratio and
        the fraction of runs the tracker still calls trustworthy.
length  The same cases cut to their first ``--lengths-s`` seconds (the
        flight as a whole, unshifted, is the baseline; only cases longer than
        the cut): fraction of runs trustworthy, of runs trustworthy and right
        (p90 under 1 m or under twice that case's full-capture p90) and
        trustworthy but wrong, median and pooled p90, and
        the pooled p90's ratio to the full captures'.

    nice -n 10 python bench/bench_clock_offset.py [--flights V,L,U] [--seeds 1-5]

The tracker does not estimate clock offsets (contract 1.1 allows it); these
numbers are what an uncorrected offset costs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.tracker import track_measurements  # noqa: E402
from dtrack.evaluate.metrics import error_quantile_m, position_errors_m  # noqa: E402
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers  # noqa: E402
from dtrack.sim.doppler import truth_of  # noqa: E402
from dtrack.types import DopplerMeasurements  # noqa: E402
from dtrack.evaluate.suite import parse_seeds  # noqa: E402


#: A cut capture's track is "right" when its p90 is under this, m, or under
#: twice the same case's full-capture p90 (a wrong start is metres off).
RIGHT_M = 1.0


def make_case(flight, seed, site="paper"):
    """Site, Dopplers and truth of one simulated Doppler-level case."""
    s, f, rng = Scenario(flight, site, seed).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig())
    return s, meas, truth_of(f, 0.05, planar=False)


def shifted(meas: DopplerMeasurements, receiver: str, offset_s: float) -> DopplerMeasurements:
    """The same Dopplers with ``receiver``'s stamps ``offset_s`` later (its clock ahead)."""
    t = meas.t_s + np.where(meas.receiver == receiver, offset_s, 0.0)
    order = np.argsort(t, kind="stable")
    return DopplerMeasurements(t[order], meas.receiver[order], meas.doppler_hz[order],
                               None if meas.snr_db is None else meas.snr_db[order])


def cut(meas: DopplerMeasurements, length_s: float) -> DopplerMeasurements:
    """The Dopplers whose windows lie in the first ``length_s`` seconds of the capture."""
    window_s = BackendConfig().window_s
    return meas.select(meas.t_s + window_s / 2 <= meas.t_s.min() - window_s / 2 + length_s + 1e-9)


def run(site, meas, truth):
    """Batch track; errors of every instant, trustworthy flag."""
    try:
        result = track_measurements(site, meas, BackendConfig(mode="batch"))
    except Exception as exc:  # too short to start: counted as not trustworthy, no errors
        print(f"  ({type(exc).__name__}: {exc})", flush=True)
        return np.zeros(0), False
    _, err = position_errors_m(result.track, truth)
    return err, bool(result.test.passed)


def pooled(rows):
    err = np.concatenate([r[0] for r in rows])
    return error_quantile_m(err, 0.9), float(np.mean([r[1] for r in rows]))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", default="V,L,U")
    p.add_argument("--seeds", default="1-5", help="per flight, e.g. 1-5 or 1,3")
    p.add_argument("--receiver", default="rx2", help="the receiver whose clock is off (default rx2)")
    p.add_argument("--offsets-s", default="0.01,0.03,0.1,0.3")
    p.add_argument("--lengths-s", default="3,4,6,8,10,12,16")
    p.add_argument("--sections", default="clock,length")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = p.parse_args(argv)
    flights = args.flights.split(",")
    seeds = parse_seeds(args.seeds)
    sections = args.sections.split(",")
    offsets = [float(x) for x in args.offsets_s.split(",")]
    lengths = [float(x) for x in args.lengths_s.split(",")]
    t_start = time.perf_counter()
    cases = [(f, s, *make_case(f, s)) for f in flights for s in seeds]
    base = [run(site, meas, truth) for _, _, site, meas, truth in cases]
    p90_0, trust_0 = pooled(base)
    per_case_0 = [error_quantile_m(e, 0.9) for e, _ in base]
    durations = [float(m.t_s.max() - m.t_s.min()) + 0.5 for _, _, _, m, _ in cases]
    print(f"# {len(cases)} cases ({','.join(flights)} x seeds {args.seeds}), captures "
          f"{min(durations):.1f}-{max(durations):.1f} s; baseline (no offset, full captures): p90 {p90_0:.3f} m "
          f"(per case {min(per_case_0):.2f}-{max(per_case_0):.2f} m), {100 * trust_0:.0f} % trustworthy")
    figures = {"cases": len(cases), "baseline_p90_m": p90_0, "baseline_trustworthy": trust_0}
    if "clock" in sections:
        figures["clock"] = {}
        for off in offsets:
            rows = [run(site, shifted(meas, args.receiver, off), truth) for _, _, site, meas, truth in cases]
            p90, trust = pooled(rows)
            med = float(np.median([error_quantile_m(e, 0.9) / b for (e, _), b in zip(rows, per_case_0)]))
            figures["clock"][off] = {"p90_m": p90, "ratio": p90 / p90_0, "median_case_ratio": med,
                                     "trustworthy": trust}
            print(f"[clock] offset {off:g} s on {args.receiver}: p90 {p90:.3f} m, ratio_vs_no_offset = "
                  f"{p90 / p90_0:.3f} (median per case {med:.3f}), {100 * trust:.0f} % trustworthy",
                  flush=True)
    if "length" in sections:
        figures["length"] = {}
        for length in lengths:
            # only the cases longer than the cut (a shorter one would be its full self)
            idx = [k for k, d in enumerate(durations) if d > length + 0.5]
            if not idx:
                continue
            rows = [run(cases[k][2], cut(cases[k][3], length), cases[k][4]) for k in idx]
            p90, trust = pooled(rows)
            case_p90 = np.array([error_quantile_m(e, 0.9) if len(e) else np.inf for e, _ in rows])
            # right: p90 under RIGHT_M or twice the case's full-capture p90 (a wrong start is metres off)
            right = case_p90 < np.maximum(RIGHT_M, 2 * np.array(per_case_0)[idx])
            trusted = np.array([t for _, t in rows])
            good, false_trust = float(np.mean(trusted & right)), float(np.mean(trusted & ~right))
            figures["length"][length] = {"cases": len(idx), "p90_m": p90, "ratio": p90 / p90_0,
                                         "median_case_p90_m": float(np.median(case_p90)),
                                         "trustworthy": trust, "trustworthy_and_right": good,
                                         "trustworthy_but_wrong": false_trust}
            print(f"[length] first {length:g} s ({len(idx)} cases): {100 * trust:.0f} % trustworthy, "
                  f"{100 * good:.0f} % trustworthy and right, {100 * false_trust:.0f} % trustworthy but wrong "
                  f"(right: p90 < max({RIGHT_M:g} m, 2x full)); median p90 {np.median(case_p90):.2f} m, pooled "
                  f"p90 {p90:.2f} m, ratio_vs_full = {p90 / p90_0:.2f}", flush=True)
    print(f"# {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
