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

Issue 16 (real dynamics, a car beside the drone): ``--dynamics real`` flies
the flights of :mod:`dtrack.sim.dynamics`; every run is also scored from its
output files (:func:`score_outputs`): the share of the instants where the
drone's echo is >= 10 dB above the noise after integration
(:func:`dtrack.sim.echo.echo_snr_db`) that have a row in dopplers.csv (and
that have one within 2 Hz of the drone's Doppler: a row on the car counts in
the first, not in the second), the
rows that follow the car (nearer its Doppler than the drone's, and > 2 Hz off
the drone's, the truth from :mod:`dtrack.evaluate.truth_doppler`), the rows'
Doppler RMSE, and NaN anywhere in track.csv or summary.json's final cost.
``--compare-tree DIR`` runs another source tree's ``python -m dtrack track``
(e.g. main) on the same captures and scores it the same way.
``--sample-rate-hz`` below the default raises the drone's and the car's
per-sample SNRs by ``10 log10(2.5 MS/s / fs)``, so their SNRs after
integration are the default's (quicker captures, the same echoes).

    nice -n 10 python bench/bench_end_to_end.py --dynamics real --flights V,L,U --seeds 1-17 \
        --movers car --modes batch --sample-rate-hz 250000 --compare-tree ../main --jsonl out/e2e.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.evaluate.truth_doppler import true_window_mean_doppler_hz, truth_covers_windows  # noqa: E402
from dtrack.frontend import FrontendConfig  # noqa: E402
from dtrack.io.site import read_site  # noqa: E402
from dtrack.io.tables import read_dopplers, read_truth  # noqa: E402
from dtrack.pipeline import track_case  # noqa: E402
from dtrack.sim import Scenario  # noqa: E402
from dtrack.sim.echo import echo_snr_db  # noqa: E402
from dtrack.sim.iq import IqSimConfig, mover_dopplers_hz, read_sim_info, write_iq_capture  # noqa: E402
from dtrack.evaluate.suite import parse_seeds  # noqa: E402

DEFAULT_RATE_HZ = IqSimConfig().sample_rate_hz


def sim_config(mover: str, duration_s: float, sample_rate_hz: float) -> IqSimConfig:
    """The simulator's defaults at ``sample_rate_hz``, the echoes' per-sample
    SNRs raised by what the fewer samples lose in integration (module doc)."""
    gain = 10.0 * np.log10(DEFAULT_RATE_HZ / sample_rate_hz)
    d = IqSimConfig()
    return IqSimConfig(mover=mover, duration_s=duration_s, sample_rate_hz=sample_rate_hz,
                       echo_snr_db=d.echo_snr_db + gain, mover_snr_db=d.mover_snr_db + gain)


def score_outputs(capture: Path, out: Path, config: FrontendConfig = FrontendConfig()) -> dict:
    """What a run left in ``out`` against the capture's truth (module doc):
    detection at >= 10 dB, rows following the car, Doppler RMSE, NaN."""
    site = read_site(capture / "site.json")
    truth = read_truth(capture / "truth.csv")
    info, _, sim = read_sim_info(capture)
    m = read_dopplers(out / "dopplers.csv", site.receiver_ids)
    T, hop = config.window_s, config.hop_s
    grid = np.arange(int((info["duration_s"] - T) / hop) + 1) * hop + T / 2
    grid = grid[truth_covers_windows(truth, grid, T)]
    snr = echo_snr_db(capture, grid, T, config.block_s, config.taper, config.zero_pad)
    car = mover_dopplers_hz(site, info, sim, grid, T)
    loud = have = have_right = captured = 0
    err = []
    per_rx = {}
    for i, rid in enumerate(site.receiver_ids):
        t, f = m.for_receiver(rid)
        keep = truth_covers_windows(truth, t, T)
        t, f = t[keep], f[keep]
        drone = true_window_mean_doppler_hz(site, truth, t, i, T)
        e = f - drone
        err.append(e)
        k = np.clip(np.round((t - grid[0]) / hop).astype(int), 0, len(grid) - 1)
        car_f = car[i, k]
        follows_car = np.isfinite(car_f) & (np.abs(f - car_f) < np.abs(e)) & (np.abs(e) > 2.0)
        got = np.zeros(len(grid), dtype=bool)
        got[k] = True
        # a row on the car or a false alarm is no detection of the drone
        right = np.zeros(len(grid), dtype=bool)
        right[k[np.abs(e) <= 2.0]] = True
        is_loud = snr[i] >= 10.0
        loud += int(is_loud.sum())
        have += int((got & is_loud).sum())
        have_right += int((right & is_loud).sum())
        captured += int(follows_car.sum())
        per_rx[rid] = {"detected_10db": float(got[is_loud].mean()) if is_loud.any() else None,
                       "captured": int(follows_car.sum()),
                       "rmse_hz": float(np.sqrt(np.mean(e ** 2))) if len(e) else None}
    e = np.concatenate(err) if err else np.zeros(0)
    track = np.genfromtxt(out / "track.csv", delimiter=",", names=True, dtype=float, encoding="utf-8") \
        if (out / "track.csv").exists() else None
    nan_rows = 0
    if track is not None and track.size:
        cols = [n for n in track.dtype.names if n != "time_utc"]
        vals = np.column_stack([np.atleast_1d(track[n]) for n in cols])
        nan_rows = int((~np.isfinite(vals)).any(axis=1).sum())
    summary = json.loads((out / "summary.json").read_text())
    cost = summary.get("final_cost")
    return {"detected_10db": have / loud if loud else None, "instants_10db": loud, "detected_rows_10db": have,
            "detected_right_10db": have_right / loud if loud else None, "detected_right_rows_10db": have_right,
            "captured": captured, "doppler_rmse_hz": float(np.sqrt(np.mean(e ** 2))) if len(e) else None,
            "doppler_rows": int(len(e)), "nan_rows": nan_rows, "final_cost_finite": cost is not None,
            "per_receiver": per_rx}


def run_tree(tree: Path, capture: Path, out: Path, mode: str) -> dict:
    """``python -m dtrack track CAPTURE --out OUT --mode MODE`` from another
    source tree (its own dtrack), in a fresh interpreter; its summary.json."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "dtrack", "track", str(capture.resolve()), "--out",
                           str(out.resolve()), "--mode", mode, "--no-plots", "--no-progress"],
                          cwd=tree, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["(no message)"])[-1],
                "returncode": proc.returncode}
    s = json.loads((out / "summary.json").read_text())
    t = s.get("truth", {})
    if "p90_m" not in t and t.get("segments"):
        t = next((seg for seg in t["segments"] if "p90_m" in seg), {})
    return {"p90_m": t.get("p90_m"), "nees_in_band": t.get("nees_in_band_fraction"), "nees_mean": t.get("nees_mean"),
            "trustworthy": s["trustworthy"], "why": s.get("why", []), "wall_s": round(time.perf_counter() - t0, 2)}


def capture_for(out: Path, scenario: Scenario, sim: IqSimConfig, reuse: bool) -> Path:
    """Simulate a capture, or reuse one whose sim.json matches."""
    if reuse and (out / "sim.json").exists() and read_sim_info(out)[1:] == (scenario, sim):
        return out
    if out.exists():
        shutil.rmtree(out)
    write_iq_capture(out, scenario, sim)
    return out


def run_one(capture: Path, out: Path, mode: str) -> dict:
    try:
        s = track_case(capture, out, BackendConfig(mode=mode), plots=False)
    except Exception as exc:   # noqa: BLE001  (a failed run is a result of the bench)
        return {"mode": mode, "error": f"{type(exc).__name__}: {exc}"}
    t = s["truth"]
    d = t.get("doppler", {})
    if "p90_m" not in t and t.get("segments"):   # several track segments: the first scored one
        t = next((seg for seg in t["segments"] if "p90_m" in seg), {})
    row = {"mode": mode, "p50_m": t.get("p50_m"), "p90_m": t.get("p90_m"), "max_m": t.get("max_m"),
           "nees_mean": t.get("nees_mean"), "nees_in_band": t.get("nees_in_band_fraction"),
           "bound_p90_m": t.get("bound_p90_m"), "ratio_p90_to_bound": t.get("ratio_p90_to_bound"),
           "doppler_rmse_hz": d.get("rmse_hz"),
           "bound_p90_measured_iid_m": d.get("bound_p90_iid_m"),
           "ratio_p90_to_bound_measured_iid": d.get("ratio_p90_to_bound_iid"),
           "bound_p90_measured_overlap_m": d.get("bound_p90_overlap_m"),
           "ratio_p90_to_bound_measured_overlap": d.get("ratio_p90_to_bound_overlap"),
           "trustworthy": s["trustworthy"], "why": s.get("why", []),
           "frontend_realtime_x": s["frontend"]["real_time_factor"],
           "dopplers": s["frontend"]["dopplers"], "instants": s["frontend"]["instants"]}
    if "online" in t and "causal_p90_m" in t["online"]:
        row["causal_p90_m"] = t["online"]["causal_p90_m"]
        row["ratio_causal_p90_to_filtering_bound"] = t["online"]["ratio_p90_to_filtering_bound"]
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", default="V,L,U", help="comma-separated flights (default V,L,U)")
    p.add_argument("--seeds", default="1", help="comma-separated seeds or ranges, e.g. 1-17 (default 1)")
    p.add_argument("--dynamics", default="ideal", choices=("ideal", "real"),
                   help="flight dynamics of the scenarios (dtrack.sim.dynamics; default ideal)")
    p.add_argument("--sample-rate-hz", type=float, default=DEFAULT_RATE_HZ,
                   help="sample rate of the captures; the echoes' SNRs after integration kept (module doc)")
    p.add_argument("--compare-tree", type=Path, default=None,
                   help="also run this source tree's dtrack track on each capture (e.g. main) and score it")
    p.add_argument("--jsonl", type=Path, default=None, help="also append each row to this file")
    p.add_argument("--movers", default="none,car", help="second movers to simulate (default none,car)")
    p.add_argument("--modes", default="batch,online", help="back-end modes (default batch,online)")
    p.add_argument("--duration-s", type=float, default=0.0,
                   help="simulate only the first this many seconds (0: the whole flight)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_end_to_end", help="work folder")
    p.add_argument("--keep", action="store_true", help="keep the simulated captures")
    p.add_argument("--reuse", action="store_true", help="reuse kept captures whose sim.json matches")
    p.add_argument("--summarise", type=Path, default=None,
                   help="only print the issue-16 summary of the rows in this jsonl file (from --jsonl)")
    args = p.parse_args(argv)
    if args.summarise is not None:
        summarise_scores([json.loads(line) for line in args.summarise.read_text().splitlines() if line.strip()])
        return
    rows = []
    tag = "" if args.dynamics == "ideal" else f"_{args.dynamics}"
    if args.sample_rate_hz != DEFAULT_RATE_HZ:
        tag += f"_{args.sample_rate_hz:g}"
    for mover in args.movers.split(","):
        for flight in args.flights.split(","):
            for seed in parse_seeds(args.seeds):
                scenario = Scenario(flight, "paper", seed, dynamics=args.dynamics)
                cap = capture_for(args.out / f"{flight}_{seed}_{mover}{tag}", scenario,
                                  sim_config(mover, args.duration_s, args.sample_rate_hz), args.reuse)
                for mode in args.modes.split(","):
                    out = args.out / f"track_{flight}_{seed}_{mover}{tag}_{mode}"
                    row = {"flight": flight, "seed": seed, "mover": mover, "dynamics": args.dynamics,
                           **run_one(cap, out, mode)}
                    if "error" not in row:
                        row["score"] = score_outputs(cap, out)
                    if args.compare_tree is not None:
                        other = out.with_name(out.name + "_other")
                        row["other"] = run_tree(args.compare_tree, cap, other, mode)
                        if "error" not in row["other"]:
                            row["other"]["score"] = score_outputs(cap, other)
                    row["load_avg_1min"] = round(os.getloadavg()[0], 2)
                    rows.append(row)
                    text = json.dumps(_rounded(row))
                    print(text, flush=True)
                    if args.jsonl is not None:
                        with open(args.jsonl, "a") as fh:
                            fh.write(text + "\n")
                if not args.keep:
                    shutil.rmtree(cap)
    summarise_scores(rows)
    if any(r.get("ratio_p90_to_bound_measured_iid") is None or r.get("p90_m") is None for r in rows):
        return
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


def _rounded(v):
    if isinstance(v, float):
        return round(v, 4)
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return v


def pooled_scores(runs: list[dict]) -> dict:
    """Issue 16's numbers over runs (each a run_one row or an ``other`` part with ``score``)."""
    ok = [r for r in runs if "score" in r]
    sc = [r["score"] for r in ok]
    loud = sum(s["instants_10db"] for s in sc)
    p90 = [r["p90_m"] for r in ok if r.get("p90_m") is not None]
    nees = [r["nees_mean"] for r in ok if r.get("nees_mean") is not None]
    band = [r["nees_in_band"] for r in ok if r.get("nees_in_band") is not None]
    return {"runs": len(runs), "failed": len(runs) - len(ok),
            "detected_10db_pooled": sum(s["detected_rows_10db"] for s in sc) / loud if loud else None,
            "detected_right_10db_pooled": (sum(s.get("detected_right_rows_10db", 0) for s in sc) / loud
                                           if loud and all("detected_right_rows_10db" in s for s in sc) else None),
            "detected_10db_worst": min((s["detected_10db"] for s in sc if s["detected_10db"] is not None),
                                       default=None),
            "runs_below_95pct": sum(1 for s in sc if s["detected_10db"] is not None and s["detected_10db"] < 0.95),
            "captured_rows": sum(s["captured"] for s in sc),
            "runs_with_captured_rows": sum(1 for s in sc if s["captured"] > 0),
            "p90_median_m": float(np.median(p90)) if p90 else None,
            "p90_worst_m": max(p90) if p90 else None,
            "runs_p90_over_0.25m": sum(1 for v in p90 if v > 0.25),
            "nan_rows": sum(s["nan_rows"] for s in sc),
            "nonfinite_costs": sum(1 for s in sc if not s["final_cost_finite"]),
            "nees_mean_mean": float(np.mean(nees)) if nees else None,
            "nees_in_band_mean": float(np.mean(band)) if band else None,
            "trusted": sum(1 for r in ok if r.get("trustworthy")),
            # trusted while the errors do not fit the covariance: the failure that matters
            "trusted_nees_out_of_band": [f"{r.get('flight', '')}{r.get('seed', '')}" if "flight" in r else "?"
                                         for r in ok if r.get("trustworthy") and (r.get("nees_in_band") or 0) < 0.5],
            "trusted_p90_worst_m": max((r["p90_m"] for r in ok if r.get("trustworthy") and r.get("p90_m") is not None),
                                       default=None)}


def summarise_scores(rows: list[dict]) -> None:
    print("\nissue 16 (pooled over the runs; worst runs first below):")
    others = [{"flight": r["flight"], "seed": r["seed"], **r["other"]} for r in rows if "other" in r]
    for name, runs in (("this tree", rows), ("compare tree", others)):
        if runs:
            print(f"  {name}: {json.dumps(_rounded(pooled_scores(runs)))}")
    worst = sorted((r for r in rows if "score" in r), key=lambda r: r["score"]["detected_10db"] or 0)[:5]
    for r in worst:
        o = r.get("other", {}).get("score", {})
        print(f"  {r['flight']} seed {r['seed']}: detected {r['score']['detected_10db']:.3f} (other "
              f"{o.get('detected_10db', float('nan')):.3f}), captured {r['score']['captured']} (other "
              f"{o.get('captured')}), p90 {r.get('p90_m', float('nan')):.3f} m (other "
              f"{r.get('other', {}).get('p90_m')})")


if __name__ == "__main__":
    main()
