#!/usr/bin/env python3
"""Evaluation benches: dtrack against the seed's method, and the bound's cost.

Sections (``--sections``, all but ``dask`` by default):

seed     paper-like V, L, U flights, sigma 1 Hz, unknown start: dtrack batch
         (its global initialiser + LM + covariances) against the seed's
         multi-start LM (grid of starts over the area, 5 velocity starts
         each) on the same data: wall time and pooled p90 error, each as a
         ratio to the seed's, and both p90s against the bound.
bound    Cramer-Rao bound (smoothing + filtering) at 1 200 and 12 000 states:
         time per state at 12 000 as a ratio to 1 200 (1.0 = linear scaling).
plan     the default planning map of the paper site (time, figures).
dask     the ``seed`` cases as a sweep on 1 and on 2 LocalCluster workers:
         speed-up and identical metrics.

Every ratio is against a baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SECTIONS = ("seed", "bound", "plan")


def bench_seed(seeds, grid_m, out):
    from dtrack.evaluate.metrics import bound_error_quantile_m, error_quantile_m
    from dtrack.evaluate.seed_method import SeedConfig
    from dtrack.evaluate.suite import CaseSpec, SuiteOptions, run_suite

    specs = [CaseSpec(f, "paper", s) for f in "VLU" for s in range(seeds)]
    options = SuiteOptions(seed_config=replace(SeedConfig(), grid_step_m=grid_m))
    results = run_suite(specs, out / "seed", options, n_workers=0)
    res = {}
    for method in ("dtrack", "seed"):
        rows = [r for x in results for r in x["rows"] if r["method"] == method]
        err = np.concatenate([x["errors"][method] for x in results])
        bound = np.concatenate([x["bound_cov"] for x in results])
        res[method] = {"run_s_total": float(sum(r["run_s"] for r in rows)),
                       "run_s_median": float(np.median([r["run_s"] for r in rows])),
                       "pooled_p90_m": float(error_quantile_m(err, 0.9)),
                       "bound_pooled_p90_m": float(bound_error_quantile_m(bound, 0.9)),
                       "converged_fraction": float(np.mean([bool(r["converged"]) for r in rows]))}
    n_starts = results[0]["rows"][1]["note"]
    out_line = {
        "bench": "dtrack vs seed's multi-start", "cases": len(specs), "seed_starts": n_starts,
        "dtrack_time_ratio_vs_seed": res["dtrack"]["run_s_total"] / res["seed"]["run_s_total"],
        "dtrack_p90_ratio_vs_seed": res["dtrack"]["pooled_p90_m"] / res["seed"]["pooled_p90_m"],
        "dtrack_p90_ratio_vs_bound": res["dtrack"]["pooled_p90_m"] / res["dtrack"]["bound_pooled_p90_m"],
        "seed_p90_ratio_vs_bound": res["seed"]["pooled_p90_m"] / res["seed"]["bound_pooled_p90_m"],
        "detail": res}
    print(json.dumps(out_line), flush=True)
    print(f"ratio dtrack/seed wall time {out_line['dtrack_time_ratio_vs_seed']:.3f} "
          f"({res['dtrack']['run_s_median']:.2f} s vs {res['seed']['run_s_median']:.2f} s median per case, "
          f"{len(specs)} cases); ratio dtrack/seed p90 {out_line['dtrack_p90_ratio_vs_seed']:.3f} "
          f"({res['dtrack']['pooled_p90_m']:.3f} m vs {res['seed']['pooled_p90_m']:.3f} m; bound "
          f"{res['dtrack']['bound_pooled_p90_m']:.3f} m)", flush=True)
    return out_line


def _long_case(duration_s):
    from dtrack.sim import make_flight, make_site, simulate_dopplers
    from dtrack.sim.doppler import DopplerSimConfig, truth_of

    rng = np.random.default_rng(0)
    site = make_site("paper", 10.0)
    flight = make_flight("curve", rng, altitude_m=10.0, duration_s=duration_s)
    m, _, _ = simulate_dopplers(site, flight, rng, DopplerSimConfig())
    return site, m, truth_of(flight, 0.05, planar=False)


def bench_bound():
    from dtrack.backend.bound import cramer_rao_bound
    from dtrack.backend.models import ConstantVelocity

    times = {}
    for duration in (60.5, 600.5):
        site, m, truth = _long_case(duration)
        t0 = time.perf_counter()
        b = cramer_rao_bound(site, m, truth, noise_hz=1.0, window_s=0.5, motion=ConstantVelocity(1.0),
                             filtering=False)
        t1 = time.perf_counter()
        b = cramer_rao_bound(site, m, truth, noise_hz=1.0, window_s=0.5, motion=ConstantVelocity(1.0))
        t2 = time.perf_counter()
        times[len(b.t_s)] = {"smoothing_s": t1 - t0, "both_s": t2 - t1}
    (n_small, small), (n_big, big) = sorted(times.items())
    line = {"bench": "bound scaling", "states": [n_small, n_big], "times": times,
            "per_state_ratio_smoothing": (big["smoothing_s"] / n_big) / (small["smoothing_s"] / n_small),
            "per_state_ratio_both": (big["both_s"] / n_big) / (small["both_s"] / n_small)}
    print(json.dumps(line), flush=True)
    print(f"bound at {n_big} states: smoothing {big['smoothing_s']:.2f} s, smoothing+filtering "
          f"{big['both_s']:.2f} s; per-state time ratio vs {n_small} states {line['per_state_ratio_both']:.2f} "
          f"(1.0 = linear)", flush=True)
    return line


def bench_plan(out):
    from dtrack.evaluate.planning import PlanConfig, plan_layout, plan_summary
    from dtrack.plots.plan import plot_plan
    from dtrack.sim import make_site

    cfg = PlanConfig()
    plan = plan_layout(make_site("paper", 10.0), cfg)
    s = plan_summary(plan, cfg)
    out.mkdir(parents=True, exist_ok=True)
    plot_plan(out / "plan_paper.png", plan)
    line = {"bench": "plan paper", "elapsed_s": plan.elapsed_s, "cells": int(plan.rms_error_m.size),
            "median_m": s["map"]["median_m"], "with_best_median_m": s["best_new_receiver"]["map_with_it"]["median_m"],
            "median_ratio_with_best": s["best_new_receiver"]["map_with_it"]["median_m"] / s["map"]["median_m"]}
    print(json.dumps(line), flush=True)
    print(f"plan: {line['cells']} cells in {plan.elapsed_s:.1f} s; best new receiver: median error ratio "
          f"{line['median_ratio_with_best']:.2f} vs the site as is", flush=True)
    return line


def bench_dask(seeds, grid_m, out):
    from dtrack.evaluate.seed_method import SeedConfig
    from dtrack.evaluate.suite import CaseSpec, SuiteOptions, rows_of, run_suite

    specs = [CaseSpec(f, "paper", s) for f in "VLU" for s in range(seeds)]
    options = SuiteOptions(methods=("seed",), seed_config=replace(SeedConfig(), grid_step_m=grid_m))
    t = {}
    rows = {}
    for workers in (1, 2):
        t0 = time.perf_counter()
        res = run_suite(specs, out / f"dask{workers}", options, n_workers=workers)
        t[workers] = time.perf_counter() - t0
        rows[workers] = [{k: v for k, v in r.items() if k != "run_s"} for r in rows_of(res)]
    line = {"bench": "dask sweep", "cases": len(specs), "wall_s": t, "speedup_2_vs_1": t[1] / t[2],
            "identical_metrics": rows[1] == rows[2]}
    print(json.dumps(line), flush=True)
    print(f"dask: 2 workers vs 1 speed-up ratio {line['speedup_2_vs_1']:.2f}; metrics identical: "
          f"{line['identical_metrics']}", flush=True)
    return line


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sections", default=",".join(SECTIONS), help="comma list of seed, bound, plan, dask")
    p.add_argument("--seeds", type=int, default=5, help="seeds per flight for seed/dask (default 5)")
    p.add_argument("--seed-grid-m", type=float, default=2.5,
                   help="start-grid spacing of the seed's method (default 2.5 m: 2750 starts on the paper site)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_evaluation", help="work folder")
    p.add_argument("--json", type=Path, default=None, help="write all results here")
    args = p.parse_args(argv)
    out = {}
    for name in [s.strip() for s in args.sections.split(",") if s.strip()]:
        t0 = time.perf_counter()
        if name == "seed":
            out[name] = bench_seed(args.seeds, args.seed_grid_m, args.out)
        elif name == "bound":
            out[name] = bench_bound()
        elif name == "plan":
            out[name] = bench_plan(args.out)
        elif name == "dask":
            out[name] = bench_dask(args.seeds, args.seed_grid_m, args.out)
        else:
            raise SystemExit(f"unknown section {name!r}")
        print(f"# section {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
