#!/usr/bin/env python3
"""Integrity bench: the online tracker on randomised scenes (issue 9).

    nice -n 10 python bench/bench_scenes.py --seeds 0-299 --jobs 2 [--dynamics mixed] [--batch]
    python bench/bench_scenes.py --report            # what the results folder holds so far

Each seed draws a scene (:func:`dtrack.sim.scenes.draw_scene`: receivers,
illuminators, flight shape, speed, noise, duration), writes its Doppler-level
case into ``--work`` and tracks it as a user would (``dtrack.pipeline.track_case``,
online, told the scene's noise), then reads the written track_online.csv and
track.csv back and scores them against truth.csv.  One JSON file per seed goes
into ``--results``, so the bench runs in parts (``--seeds a-b``; seeds
already done are skipped unless ``--redo``), and ``--report`` pools whatever
is there.

Per run: the causal p90 after the start-up (``startup_s``) against the
filtering bound's p90; the share of instants whose error exceeds 3 emitted
sigmas (along x or y); the share held by ``hpl_m``; ``trustworthy`` against
the truth (bad: p90 > max(3x bound, 1 m); good: p90 <= 1.5x bound; the final
track against the smoothing bound, and the causal track against the
filtering bound); step latency p99 and max; the final (smoothed) track's p90
against the smoothing bound.  ``--batch`` also runs batch mode and scores
its track the same way.  The report prints the worst runs first, then the
pooled figures against the issue's targets.

``--dynamics``: ``ideal`` (the shapes as generated), ``real`` (flown by the
multirotor model of :mod:`dtrack.sim.dynamics`) or ``mixed`` (odd seeds real).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per worker: the machine is shared

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dtrack.evaluate.suite import parse_seeds  # noqa: E402

#: The issue's targets.
TARGETS = {"causal_runs_within_1p5": 0.95, "causal_pooled_ratio": 1.3, "beyond_3_sigma": 0.01,
           "hpl_coverage": 0.999, "trusted_bad": 0.01, "untrusted_good": 0.10, "final_ratio": 1.1}


def dynamics_of(seed: int, dynamics: str) -> str:
    return ("real" if seed % 2 else "ideal") if dynamics == "mixed" else dynamics


def _scores(track, truth, bound_cov, bound_t0, step_s, t_from_s):
    """Errors, bound covariances and integrity counts of a track from ``t_from_s`` on."""
    from dtrack.evaluate.metrics import truth_at
    inside, ref = truth_at(track, truth)
    keep = track.t_s[inside] >= t_from_s - 1e-9
    t = track.t_s[inside][keep]
    e = (track.position_m[inside] - ref)[keep]
    cov = track.covariance_m2[inside][keep]
    err = np.linalg.norm(e, axis=1)
    k = np.clip(np.rint((t - bound_t0) / step_s).astype(int), 0, len(bound_cov) - 1)
    sig = np.sqrt(np.einsum("nii->ni", cov))
    hpl = np.asarray(track.extra["hpl_m"], dtype=float)[inside][keep]
    return {"err": err, "bound_cov": bound_cov[k],
            "beyond3": int(np.sum(np.any(np.abs(e) > 3 * sig, axis=1))),
            "hpl_miss": int(np.sum(np.linalg.norm(e[:, :2], axis=1) > hpl)), "n": int(len(err))}


def run_seed(seed: int, args) -> dict:
    """Draw, write, track and score one scene; returns its record (also written to --results)."""
    from dtrack.backend.bound import cramer_rao_bound
    from dtrack.backend.config import BackendConfig
    from dtrack.backend.models import ConstantVelocity
    from dtrack.evaluate.metrics import bound_error_quantile_m, error_quantile_m
    from dtrack.io.site import read_site
    from dtrack.io.tables import read_dopplers, read_track, read_truth
    from dtrack.pipeline import track_case
    from dtrack.sim.scenes import draw_scene, write_scene_case

    dyn = dynamics_of(seed, args.dynamics)
    case = Path(args.work) / f"scene-{seed:04d}-{dyn}"
    scene = draw_scene(seed, dyn)
    rec = {**scene.facts()}
    write_scene_case(case, scene)
    site = read_site(case / "site.json")
    meas = read_dopplers(case / "dopplers.csv", site.receiver_ids)
    truth = read_truth(case / "truth.csv")
    for mode in ("online", "batch") if args.batch else ("online",):
        out = Path(args.work) / f"out-{seed:04d}-{dyn}-{mode}"
        config = BackendConfig(mode=mode, noise_hz=scene.noise_hz)
        t0 = time.perf_counter()
        try:
            summary = track_case(case, out, config, plots=False)
        except Exception as exc:  # noqa: BLE001 - a failed run is a result of the bench
            rec[mode] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        wall = time.perf_counter() - t0
        step = summary["step_s"]
        # the bound of the told noise (the ideal model: no vertical motion), as before
        bound = cramer_rao_bound(site, meas, truth, noise_hz=scene.noise_hz,
                                 window_s=config.window_s, motion=ConstantVelocity(config.accel_psd_m2ps3),
                                 step_s=step, filtering=(mode == "online"))
        final = _scores(read_track(out / "track.csv"), truth, bound.smoothing_cov_m2, bound.t_s[0], step,
                        -np.inf)
        r = {"wall_s": wall, "trustworthy": summary["trustworthy"], "why": summary["why"],
             "final_p90_m": float(error_quantile_m(final["err"], 0.9)),
             "bound_p90_m": float(bound_error_quantile_m(final["bound_cov"], 0.9)),
             "final_beyond3": final["beyond3"], "final_hpl_miss": final["hpl_miss"], "final_n": final["n"]}
        r["final_ratio"] = r["final_p90_m"] / r["bound_p90_m"]
        if mode == "online":
            on = read_track(out / "track_online.csv")
            t_from = float(meas.t_s.min()) + config.startup_s
            c = _scores(on, truth, bound.filtering_cov_m2, bound.t_s[0], step, t_from)
            lat = np.asarray(on.extra["latency_ms"], dtype=float)[1:]
            r.update({"causal_p90_m": float(error_quantile_m(c["err"], 0.9)) if c["n"] else None,
                      "filtering_bound_p90_m": float(bound_error_quantile_m(c["bound_cov"], 0.9))
                      if c["n"] else None,
                      "causal_beyond3": c["beyond3"], "causal_hpl_miss": c["hpl_miss"], "causal_n": c["n"],
                      "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
                      "latency_max_ms": float(lat.max()) if len(lat) else None,
                      "rebuilds": len(summary["online"]["rebuilds"]),
                      "hypotheses_csv": (out / "hypotheses.csv").exists()})
            r["causal_ratio"] = (r["causal_p90_m"] / r["filtering_bound_p90_m"]) if c["n"] else None
            np.savez_compressed(Path(args.results) / f"arrays-{seed:04d}-{dyn}.npz", causal_err=c["err"],
                                causal_bound_cov=c["bound_cov"], final_err=final["err"],
                                final_bound_cov=final["bound_cov"], latency_ms=lat)
        rec[mode] = r
    (Path(args.results) / f"run-{seed:04d}-{dyn}.json").write_text(json.dumps(rec, indent=1) + "\n")
    return rec


def _worker(seed, args):
    try:
        return run_seed(seed, args)
    except Exception:  # noqa: BLE001 - recorded as a failed run, the others go on
        rec = {"seed": seed, "dynamics": dynamics_of(seed, args.dynamics), "crash": traceback.format_exc()}
        rec["online"] = {"error": rec["crash"].strip().splitlines()[-1]}
        (Path(args.results) / f"run-{seed:04d}-{rec['dynamics']}.json").write_text(json.dumps(rec, indent=1) + "\n")
        return rec


def _bad(p90, bound):
    return p90 > max(3.0 * bound, 1.0)


def _good(p90, bound):
    return p90 <= 1.5 * bound


def report(results_dir: Path, worst: int = 15) -> dict:
    """Pool every run in ``results_dir``; print the worst runs and the targets."""
    from dtrack.evaluate.metrics import bound_error_quantile_m
    recs = [json.loads(p.read_text()) for p in sorted(results_dir.glob("run-*.json"))]
    ok = [r for r in recs if "error" not in r.get("online", {"error": 1})]
    failed = [r for r in recs if r not in ok]
    print(f"{len(recs)} runs in {results_dir} ({len(failed)} failed to track)")
    if not ok:
        return {}
    on = [r["online"] for r in ok]
    causal = [(r, o) for r, o in zip(ok, on) if o.get("causal_ratio") is not None]
    # worst first: by causal ratio
    print("\nworst runs (causal p90 / filtering bound):")
    print(f"{'seed':>5} {'dyn':5} {'shape':6} {'dur':>5} {'noise':>5} {'rx':>2} {'bs':>2} {'causal':>7} "
          f"{'fbound':>7} {'ratio':>6} {'>3sig':>6} {'hplmiss':>7} {'final':>6} {'fratio':>6} trust why")
    for r, o in sorted(causal, key=lambda ro: -ro[1]["causal_ratio"])[:worst]:
        print(f"{r['seed']:>5} {r['dynamics'][:5]:5} {r['shape']:6} {r['duration_s']:5.1f} {r['noise_hz']:5.2f} "
              f"{r['receivers']:>2} {r['illuminators']:>2} {o['causal_p90_m']:7.2f} {o['filtering_bound_p90_m']:7.2f} "
              f"{o['causal_ratio']:6.2f} {o['causal_beyond3'] / max(o['causal_n'], 1):6.3f} "
              f"{o['causal_hpl_miss']:>7} {o['final_p90_m']:6.2f} {o['final_ratio']:6.2f} "
              f"{'T' if o['trustworthy'] else 'F'} {'; '.join(w[:50] for w in o['why'])}")
    ratios = np.array([o["causal_ratio"] for _, o in causal])
    arrays = [np.load(results_dir / f"arrays-{r['seed']:04d}-{r['dynamics']}.npz") for r in ok]
    ce = np.concatenate([a["causal_err"] for a in arrays])
    cb = np.concatenate([a["causal_bound_cov"] for a in arrays])
    fe = np.concatenate([a["final_err"] for a in arrays])
    fb = np.concatenate([a["final_bound_cov"] for a in arrays])
    lat = np.concatenate([a["latency_ms"] for a in arrays])
    n_c = sum(o["causal_n"] for o in on)
    n_f = sum(o["final_n"] for o in on)
    trusted = np.array([o["trustworthy"] for o in on])
    fbad = np.array([_bad(o["final_p90_m"], o["bound_p90_m"]) for o in on])
    fgood = np.array([_good(o["final_p90_m"], o["bound_p90_m"]) for o in on])
    cbad = np.array([o.get("causal_ratio") is not None and _bad(o["causal_p90_m"], o["filtering_bound_p90_m"])
                     for o in on])
    cgood = np.array([o.get("causal_ratio") is not None and _good(o["causal_p90_m"], o["filtering_bound_p90_m"])
                      for o in on])
    fr = np.array([o["final_ratio"] for o in on])
    res = {
        "runs": len(ok), "failed": len(failed),
        "causal_runs": len(causal),
        "causal_runs_within_1p5": float(np.mean(ratios <= 1.5)) if len(ratios) else None,
        "causal_ratio_median": float(np.median(ratios)) if len(ratios) else None,
        "causal_pooled_ratio": float(np.percentile(ce, 90) / bound_error_quantile_m(cb, 0.9)) if len(ce) else None,
        "causal_beyond_3_sigma": sum(o["causal_beyond3"] for o in on) / max(n_c, 1),
        "causal_hpl_coverage": 1 - sum(o["causal_hpl_miss"] for o in on) / max(n_c, 1),
        "final_beyond_3_sigma": sum(o["final_beyond3"] for o in on) / max(n_f, 1),
        "final_hpl_coverage": 1 - sum(o["final_hpl_miss"] for o in on) / max(n_f, 1),
        "runs_with_hpl_miss_causal": int(sum(o["causal_hpl_miss"] > 0 for o in on)),
        "trusted_bad_final": float(np.mean(trusted & fbad)), "untrusted_good_final": float(np.mean(~trusted & fgood)),
        "trusted_bad_causal": float(np.mean(trusted & cbad)),
        "untrusted_good_causal": float(np.mean(~trusted & cgood)),
        "confusion_final": {"trusted_bad": int(np.sum(trusted & fbad)), "trusted_good": int(np.sum(trusted & fgood)),
                            "trusted_between": int(np.sum(trusted & ~fbad & ~fgood)),
                            "untrusted_bad": int(np.sum(~trusted & fbad)),
                            "untrusted_good": int(np.sum(~trusted & fgood)),
                            "untrusted_between": int(np.sum(~trusted & ~fbad & ~fgood))},
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
        "latency_max_ms": float(lat.max()) if len(lat) else None,
        "final_ratio_median": float(np.median(fr)), "final_runs_within_1p1": float(np.mean(fr <= 1.1)),
        "final_pooled_ratio": float(np.percentile(fe, 90) / bound_error_quantile_m(fb, 0.9)),
    }
    # integrity where the tracker stands behind its track (trustworthy runs):
    # a protection level is only claimed when the system says it is available
    tr_on = [o for o in on if o["trustworthy"]]
    n_tc, n_tf = sum(o["causal_n"] for o in tr_on), sum(o["final_n"] for o in tr_on)
    tr_ratios = np.array([o["causal_ratio"] for o in tr_on if o.get("causal_ratio") is not None])
    res["trusted_runs"] = {
        "runs": len(tr_on),
        "causal_runs_within_1p5": float(np.mean(tr_ratios <= 1.5)) if len(tr_ratios) else None,
        "causal_beyond_3_sigma": sum(o["causal_beyond3"] for o in tr_on) / max(n_tc, 1),
        "causal_hpl_coverage": 1 - sum(o["causal_hpl_miss"] for o in tr_on) / max(n_tc, 1),
        "final_beyond_3_sigma": sum(o["final_beyond3"] for o in tr_on) / max(n_tf, 1),
        "final_hpl_coverage": 1 - sum(o["final_hpl_miss"] for o in tr_on) / max(n_tf, 1),
        "final_runs_within_1p1": float(np.mean([o["final_ratio"] <= 1.1 for o in tr_on])) if tr_on else None}
    by_dyn = {}
    for r, o in zip(ok, on):
        g = by_dyn.setdefault(r["dynamics"], {"runs": 0, "causal_within_1p5": 0, "final_within_1p1": 0,
                                              "beyond3": 0, "hpl_miss": 0, "n": 0})
        g["runs"] += 1
        g["causal_within_1p5"] += int(o.get("causal_ratio") is not None and o["causal_ratio"] <= 1.5)
        g["final_within_1p1"] += int(o["final_ratio"] <= 1.1)
        g["beyond3"] += o["causal_beyond3"]
        g["hpl_miss"] += o["causal_hpl_miss"]
        g["n"] += o["causal_n"]
    res["by_dynamics"] = {k: {"runs": g["runs"], "causal_runs_within_1p5": g["causal_within_1p5"] / g["runs"],
                              "final_runs_within_1p1": g["final_within_1p1"] / g["runs"],
                              "causal_beyond_3_sigma": g["beyond3"] / max(g["n"], 1),
                              "causal_hpl_coverage": 1 - g["hpl_miss"] / max(g["n"], 1)}
                          for k, g in by_dyn.items()}
    untrusted_why = {}
    for o in on:
        for w in o["why"]:
            key = ("rejected as outliers" if "rejected as outliers" in w
                   else w.split(":")[0].split("(")[0].strip()[:40])
            untrusted_why[key] = untrusted_why.get(key, 0) + 1
    res["why_counts"] = untrusted_why
    if any("batch" in r and "error" not in r["batch"] for r in ok):
        b = [r["batch"] for r in ok if "batch" in r and "error" not in r["batch"]]
        br = np.array([x["final_ratio"] for x in b])
        res["batch"] = {"runs": len(b), "final_ratio_median": float(np.median(br)),
                        "final_runs_within_1p1": float(np.mean(br <= 1.1)),
                        "beyond_3_sigma": sum(x["final_beyond3"] for x in b) / max(sum(x["final_n"] for x in b), 1),
                        "hpl_coverage": 1 - sum(x["final_hpl_miss"] for x in b) / max(sum(x["final_n"] for x in b), 1)}
    print("\npooled:")
    print(json.dumps(res, indent=1))
    if failed:
        print("\nfailed runs:")
        for r in failed:
            print(r.get("seed"), (r.get("online") or {}).get("error", r.get("crash", ""))[:200])
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-299", help="seeds: 0-299, 7, 1,4,9-12")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--dynamics", default="mixed", choices=("ideal", "real", "mixed"))
    ap.add_argument("--batch", action="store_true", help="also run batch mode")
    ap.add_argument("--work", default="/tmp/dtrack-bench-scenes/cases", help="case and output folders")
    ap.add_argument("--results", default="/tmp/dtrack-bench-scenes/results", help="one JSON per run")
    ap.add_argument("--redo", action="store_true", help="run seeds already in --results again")
    ap.add_argument("--report", action="store_true", help="only pool what --results holds")
    ap.add_argument("--worst", type=int, default=15, help="worst runs printed")
    args = ap.parse_args(argv)
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    Path(args.work).mkdir(parents=True, exist_ok=True)
    if not args.report:
        seeds = [s for s in parse_seeds(args.seeds)
                 if args.redo or not (results / f"run-{s:04d}-{dynamics_of(s, args.dynamics)}.json").exists()]
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            futures = {pool.submit(_worker, s, args): s for s in seeds}
            for i, f in enumerate(as_completed(futures), 1):
                r = f.result()
                o = r.get("online", {})
                msg = r.get("crash", "").splitlines()[-1:] or [o.get("error") or
                                                               f"causal {o.get('causal_ratio') or float('nan'):.2f}x "
                                                               f"final {o.get('final_ratio', float('nan')):.2f}x "
                                                               f"trust {o.get('trustworthy')}"]
                print(f"[{i}/{len(seeds)} {time.perf_counter() - t0:.0f} s] seed {r.get('seed')}: {msg[0]}",
                      flush=True)
    report(results, args.worst)


if __name__ == "__main__":
    main()
