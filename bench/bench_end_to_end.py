#!/usr/bin/env python3
"""End to end on simulated captures: IQ samples in, track out (issue 5's targets).

For each flight and seed, a capture at the simulator's defaults
(``IqSimConfig()``: 2.5 MS/s, ci16, three receivers, clutter) without a
second mover, and one with the default passing car, go through
``dtrack.pipeline.track_case`` (front end, then back end) in batch and in
online mode.  Per run it prints the position error's p90 against the truth,
the bound's p90 for the same geometry at the tracker's noise model and at the
Doppler noise measured against the truth (independent, and with the
overlap's effective variance), the ratios, NEES, and the front end's speed.

    nice -n 10 python bench/bench_end_to_end.py --flights V,L,U --seeds 1 --keep --reuse

Targets: p90 <= 0.25 m and <= 1.25 x the bound at the measured Doppler
noise, an honest NEES; with the second mover p90 <= 0.45 m.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.pipeline import track_case  # noqa: E402
from dtrack.sim import Scenario  # noqa: E402
from dtrack.sim.iq import IqSimConfig, read_sim_info, write_iq_capture  # noqa: E402


def capture_for(out: Path, scenario: Scenario, sim: IqSimConfig, reuse: bool) -> Path:
    """Simulate a capture, or reuse one whose sim.json matches."""
    if reuse and (out / "sim.json").exists() and read_sim_info(out)[1:] == (scenario, sim):
        return out
    if out.exists():
        shutil.rmtree(out)
    write_iq_capture(out, scenario, sim)
    return out


def run_one(capture: Path, out: Path, mode: str) -> dict:
    s = track_case(capture, out, BackendConfig(mode=mode), plots=False)
    t = s["truth"]
    d = t.get("doppler", {})
    row = {"mode": mode, "p50_m": t["p50_m"], "p90_m": t["p90_m"], "max_m": t["max_m"],
           "nees_mean": t["nees_mean"], "nees_in_band": t["nees_in_band_fraction"],
           "bound_p90_m": t["bound_p90_m"], "ratio_p90_to_bound": t["ratio_p90_to_bound"],
           "doppler_rmse_hz": d.get("rmse_hz"),
           "bound_p90_measured_iid_m": d.get("bound_p90_iid_m"),
           "ratio_p90_to_bound_measured_iid": d.get("ratio_p90_to_bound_iid"),
           "bound_p90_measured_overlap_m": d.get("bound_p90_overlap_m"),
           "ratio_p90_to_bound_measured_overlap": d.get("ratio_p90_to_bound_overlap"),
           "trustworthy": s["trustworthy"],
           "frontend_realtime_x": s["frontend"]["real_time_factor"],
           "dopplers": s["frontend"]["dopplers"], "instants": s["frontend"]["instants"]}
    if "online" in t:
        row["causal_p90_m"] = t["online"]["causal_p90_m"]
        row["ratio_causal_p90_to_filtering_bound"] = t["online"]["ratio_p90_to_filtering_bound"]
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", default="V,L,U", help="comma-separated flights (default V,L,U)")
    p.add_argument("--seeds", default="1", help="comma-separated seeds (default 1)")
    p.add_argument("--movers", default="none,car", help="second movers to simulate (default none,car)")
    p.add_argument("--modes", default="batch,online", help="back-end modes (default batch,online)")
    p.add_argument("--duration-s", type=float, default=0.0,
                   help="simulate only the first this many seconds (0: the whole flight)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_end_to_end", help="work folder")
    p.add_argument("--keep", action="store_true", help="keep the simulated captures")
    p.add_argument("--reuse", action="store_true", help="reuse kept captures whose sim.json matches")
    args = p.parse_args(argv)
    rows = []
    for mover in args.movers.split(","):
        for flight in args.flights.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                scenario = Scenario(flight, "paper", seed)
                cap = capture_for(args.out / f"{flight}_{seed}_{mover}", scenario,
                                  IqSimConfig(mover=mover, duration_s=args.duration_s), args.reuse)
                for mode in args.modes.split(","):
                    row = {"flight": flight, "seed": seed, "mover": mover,
                           **run_one(cap, args.out / f"track_{flight}_{seed}_{mover}_{mode}", mode),
                           "load_avg_1min": round(os.getloadavg()[0], 2)}
                    rows.append(row)
                    print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}),
                          flush=True)
                if not args.keep:
                    shutil.rmtree(cap)
    print("\nsummary (pooled over flights and seeds: the worst run's p90, median ratios):")
    for mover in args.movers.split(","):
        for mode in args.modes.split(","):
            sel = [r for r in rows if r["mover"] == mover and r["mode"] == mode]
            if not sel:
                continue
            worst = max(r["p90_m"] for r in sel)
            print(f"  mover={mover:4s} mode={mode:6s}: p90 max {worst:.3f} m over {len(sel)} runs; "
                  f"median ratio to bound at measured noise (iid) "
                  f"{np.median([r['ratio_p90_to_bound_measured_iid'] for r in sel]):.2f}, (overlap) "
                  f"{np.median([r['ratio_p90_to_bound_measured_overlap'] for r in sel]):.2f}; "
                  f"mean NEES {np.mean([r['nees_mean'] for r in sel]):.2f}; "
                  f"front end {np.median([r['frontend_realtime_x'] for r in sel]):.1f}x real time")


if __name__ == "__main__":
    main()
