#!/usr/bin/env python3
"""Clock offsets estimated with the track; receivers on their own instant grids (issue 11).

Doppler-level cases (``--flights`` x ``--sites`` x ``--seeds``; only flights of
at least ``--min-duration-s``), tracked in batch.  Everything drawn for a run
(offsets, grid phases) comes from ``default_rng(seed)`` after the scenario's
own draws, so a row is reproducible; nothing is tuned to a seed.

clock   Per case: every receiver but the first (the reference, contract 1.1)
        gets a clock offset drawn from U(-``--max-offset-s``, +``--max-offset-s``).
        Rows: the true clocks tracked as usual (the baseline), the offset
        stamps with ``estimate_clock_offsets``, and the true clocks with it
        (what estimating costs when the clocks are right).  Prints the pooled
        p90 position error and its ratio to the baseline's (same cases, same
        run), the offsets reported observable and the share within 10 ms,
        those reported unobservable, and the honesty of the offsets' sigmas
        (share of |error| / sigma under 3, over every estimated offset).
        Row ``bound``: the pooled p90 of the track's Cramer-Rao bound on the
        tracker's model (the baseline's calibration) with the offsets known
        and free (:func:`dtrack.backend.clock.offsets_bound`), and their
        ratio: what any estimator pays for unknown clocks on these cases.
        The tracks' mean NEES per run (baseline and offsets estimated):
        the median, and the runs above 4 per dimension (sigmas more than
        twice too small).
grid    Per case: each receiver's windows shifted by U(0, hop) (the first
        receiver's by 0), against the same flight on one common grid: pooled
        p90 of each and their ratio, the median and worst per-case ratio, and
        the batch time ratio (unaligned / aligned, both in this run); the
        flights of 20-30 s on a four-receiver site are reported apart (the
        issue's 25 s, four-receiver case).

    nice -n 10 python bench/bench_calibration.py [--sections clock,grid] [--seeds 0-9]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.backend.clock import offsets_bound  # noqa: E402
from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.tracker import track_measurements  # noqa: E402
from dtrack.evaluate.metrics import bound_error_quantile_m, error_quantile_m, nees, position_errors_m  # noqa: E402
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers  # noqa: E402
from dtrack.sim.doppler import truth_of  # noqa: E402
from dtrack.evaluate.suite import parse_seeds  # noqa: E402

#: An offset is "recovered" within this, s (the issue's target).
WITHIN_S = 0.010


def cases(flights, sites, seeds, min_duration_s):
    """(flight, site, seed, duration) of every case at least ``min_duration_s`` long."""
    out = []
    for site in sites:
        for flight in flights:
            for seed in seeds:
                _, f, _ = Scenario(flight, site, seed).build()
                if f.duration_s >= min_duration_s:
                    out.append((flight, site, seed, float(f.duration_s)))
    return out


def simulate(flight, site, seed, noise_hz, **sim):
    """Site, Dopplers, truth and the generator (continued) of one case."""
    s, f, rng = Scenario(flight, site, seed).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(noise_hz=noise_hz, **sim))
    return s, meas, truth_of(f, 0.05, planar=False)


def track(site, meas, truth, config):
    """(result, errors) or None, and the CPU seconds of this process (the wall clock of a
    shared machine runs several times its CPU time)."""
    t0 = time.process_time()
    try:
        result = track_measurements(site, meas, config)
    except Exception as exc:  # noqa: BLE001 - counted, printed
        print(f"  ({type(exc).__name__}: {exc})", flush=True)
        return None, time.process_time() - t0
    elapsed = time.process_time() - t0
    _, err = position_errors_m(result.track, truth)
    return (result, err), elapsed


def clock_section(todo, args, figures):
    rows = {"baseline": [], "offsets_estimated": [], "true_estimated": []}
    offset_err, offset_sigma, observable, unobservable, worst = [], [], 0, 0, []
    shifted = []  # (error, sigma) of every offset estimated from shifted stamps, s
    trusted = []  # per run with shifted stamps: trustworthy, and p90 over twice the true clocks' + 0.1 m
    times = {k: [] for k in rows}
    bounds = {"known": [], "free": []}  # per case: position bound covariances, m^2
    mean_nees = {"baseline": [], "offsets_estimated": []}  # per run: (mean NEES, dimension)
    for flight, site, seed, dur in todo:
        s, meas, truth = simulate(flight, site, seed, args.noise_hz)
        n_rx = len(s.receivers)
        draw = np.random.default_rng([seed, 11])
        offsets = np.r_[0.0, draw.uniform(-args.max_offset_s, args.max_offset_s, n_rx - 1)]
        s2, meas_off, _ = simulate(flight, site, seed, args.noise_hz, clock_offsets_s=tuple(offsets))
        # the tracker is told the noise, or (--unknown-noise) estimates it
        told = {} if args.unknown_noise else {"noise_hz": args.noise_hz}
        plain = BackendConfig(mode="batch", **told)
        est = BackendConfig(mode="batch", estimate_clock_offsets=True, **told)
        detail = []
        for key, m, cfg in (("baseline", meas, plain), ("offsets_estimated", meas_off, est),
                            ("true_estimated", meas, est)):
            if key not in args.rows:
                rows[key].append(None)
                continue
            out, el = track(s, m, truth, cfg)
            times[key].append(el)
            rows[key].append(out[1] if out else None)
            if out is not None and key in mean_nees:
                mean_nees[key].append((float(np.mean(nees(out[0].track, truth))), out[0].track.dim))
                detail.append(f"{key} mean NEES / dim {mean_nees[key][-1][0] / mean_nees[key][-1][1]:.2f}")
            if out is not None and key == "baseline" and "bound" in args.rows:
                known, free, _ = offsets_bound(s, meas, truth, out[0].problem, out[0].calibration)
                bounds["known"].append(known)
                bounds["free"].append(free)
                detail.append(f"bound p90 known {bound_error_quantile_m(known, 0.9):.3f} m, free "
                              f"{bound_error_quantile_m(free, 0.9):.3f} m")
            if out is None or key == "baseline":
                continue
            truth_off = offsets if key == "offsets_estimated" else np.zeros(n_rx)
            if key == "offsets_estimated":
                est_trust = out[0].trust(cfg)[0]
            clock = out[0].clock
            for j, rid in enumerate(s.receiver_ids[1:], start=1):
                if rid in clock.estimates_s:
                    e = clock.estimates_s[rid] - truth_off[j]
                    offset_err.append(e)
                    sigma = clock.sigmas_s.get(rid)
                    offset_sigma.append(np.inf if sigma is None else sigma)  # None: no finite sigma
                    if key == "offsets_estimated":
                        shifted.append((e, offset_sigma[-1]))
                        detail.append(f"{rid} {1e3 * e:+.1f} ms (sigma {1e3 * offset_sigma[-1]:.1f}, scan "
                                      f"{1e3 * clock.scan_s.get(rid, np.nan):.0f}, "
                                      f"{'obs' if rid in clock.offsets_s else 'unobs'}"
                                      + ("" if rid not in clock.rechecks else
                                         ", recheck {:.0f} -> {:.0f} ms {}".format(
                                             1e3 * clock.rechecks[rid][0], 1e3 * clock.rechecks[rid][1],
                                             "kept" if clock.rechecks[rid][2] else "not kept"))
                                      + ")")
                        if rid in clock.offsets_s:
                            observable += 1
                            worst.append((abs(e), f"{flight}/{site}/{seed}/{rid}", clock.sigmas_s[rid]))
                        else:
                            unobservable += 1
        b, o = rows["baseline"][-1], rows["offsets_estimated"][-1]
        if b is not None and o is not None:
            trusted.append((bool(est_trust), error_quantile_m(o, 0.9) > 2 * error_quantile_m(b, 0.9) + 0.1))
            detail.append(f"trusted {est_trust}")
        print(f"[clock] {flight}/{site}/{seed} ({dur:.0f} s): p90 true clocks "
              f"{error_quantile_m(b, 0.9) if b is not None else float('nan'):.3f} m, offsets estimated "
              f"{error_quantile_m(o, 0.9) if o is not None else float('nan'):.3f} m; offsets "
              f"{np.round(1e3 * offsets[1:]).astype(int).tolist()} ms; errors " + ", ".join(detail), flush=True)
    ok = [i for i in range(len(todo)) if all(rows[k][i] is not None for k in rows if k in args.rows)]
    for k in list(rows):
        if k not in args.rows:
            del rows[k]
    p90 = {k: error_quantile_m(np.concatenate([rows[k][i] for i in ok]), 0.9) for k in rows}
    p90.setdefault("true_estimated", float("nan"))
    p90.setdefault("offsets_estimated", float("nan"))
    bound_p90 = {k: bound_error_quantile_m(np.concatenate(v), 0.9) if v else float("nan")
                 for k, v in bounds.items()}
    within = float(np.mean([w[0] <= WITHIN_S for w in worst])) if worst else float("nan")
    z = np.abs(np.array(offset_err)) / np.array(offset_sigma)
    worst.sort(reverse=True)
    nees_fig = {k: {"median": float(np.median([m / d for m, d in v])) if v else None,
                    "runs_above_4_per_dim": int(sum(m > 4 * d for m, d in v)), "runs": len(v)}
                for k, v in mean_nees.items()}
    fig = {"runs": len(todo), "tracked": len(ok), "p90_m": p90, "bound_p90_m": bound_p90,
           "bound_ratio_free_vs_known": bound_p90["free"] / bound_p90["known"],
           "mean_nees_per_dim": nees_fig,
           "ratio_offsets_vs_true": p90["offsets_estimated"] / p90["baseline"],
           "ratio_true_estimated_vs_true": p90["true_estimated"] / p90["baseline"],
           "observable_offsets": observable, "unobservable_offsets": unobservable,
           "observable_within_10ms": within,
           "abs_error_over_sigma_below_3": float(np.mean(z < 3)) if len(z) else float("nan"),
           "worst_observable": [{"abs_error_ms": 1e3 * w[0], "case": w[1], "sigma_ms": 1e3 * w[2]}
                                for w in worst[:5]],
           "median_time_s": {k: float(np.median(v)) for k, v in times.items() if v}}
    es = np.array(shifted).reshape(-1, 2)
    for name, cut in (("sigma_le_10ms", 0.010), ("sigma_le_3p3ms", 0.010 / 3)):
        sel = es[:, 1] <= cut
        fig[f"offsets_{name}"] = int(sel.sum())
        fig[f"offsets_{name}_within_10ms"] = float(np.mean(np.abs(es[sel, 0]) <= WITHIN_S)) if sel.any() else None
    tw = np.array(trusted, dtype=bool).reshape(-1, 2)
    fig["offsets_estimated_trusted"] = int(tw[:, 0].sum())
    fig["offsets_estimated_wrong"] = int(tw[:, 1].sum())
    fig["offsets_estimated_trusted_but_wrong"] = int((tw[:, 0] & tw[:, 1]).sum())
    fig["shifted_abs_error_over_sigma_below_3"] = float(np.mean(np.abs(es[:, 0]) < 3 * es[:, 1])) if len(es) else None
    figures["clock"] = fig
    print(f"[clock] {len(ok)} of {len(todo)} runs tracked in all three rows: pooled p90 true clocks "
          f"{p90['baseline']:.3f} m, offsets (up to +-{args.max_offset_s:g} s) estimated "
          f"{p90['offsets_estimated']:.3f} m (ratio {fig['ratio_offsets_vs_true']:.3f}), true clocks estimated "
          f"{p90['true_estimated']:.3f} m (ratio {fig['ratio_true_estimated_vs_true']:.3f})")
    print(f"[clock] offsets reported observable {observable}, within 10 ms {100 * within:.0f} %; unobservable "
          f"{unobservable}; |error|/sigma < 3 for {100 * fig['abs_error_over_sigma_below_3']:.0f} % of "
          f"{len(z)} estimates; worst observable {fig['worst_observable'][:3]}")
    print(f"[clock] offsets from shifted stamps: {len(es)}; |error| < 3 sigma for "
          f"{fig['shifted_abs_error_over_sigma_below_3']}; sigma <= 10 ms: {fig['offsets_sigma_le_10ms']} "
          f"(within 10 ms: {fig['offsets_sigma_le_10ms_within_10ms']}); sigma <= 3.3 ms: "
          f"{fig['offsets_sigma_le_3p3ms']} (within 10 ms: {fig['offsets_sigma_le_3p3ms_within_10ms']})")
    print(f"[clock] offsets estimated: {fig['offsets_estimated_trusted']} of {len(tw)} runs trusted; "
          f"{fig['offsets_estimated_wrong']} wrong (p90 > 2x true clocks' + 0.1 m), "
          f"{fig['offsets_estimated_trusted_but_wrong']} of them trusted")
    print(f"[clock] bound p90 (the tracker's model at the truth): offsets known {bound_p90['known']:.3f} m, "
          f"free {bound_p90['free']:.3f} m (ratio {fig['bound_ratio_free_vs_known']:.3f})")
    print("[clock] mean NEES per run / dimension: " + "; ".join(
        f"{k} median {v['median']}, above 4 in {v['runs_above_4_per_dim']} of {v['runs']} runs"
        for k, v in nees_fig.items()))
    print(f"[clock] median batch CPU time: " + ", ".join(f"{k} {v:.2f} s" for k, v in fig["median_time_s"].items()))


def grid_section(todo, args, figures):
    per_case, pooled, t_ratio, t25 = [], {"aligned": [], "unaligned": []}, [], []
    for flight, site, seed, dur in todo:
        s, meas, truth = simulate(flight, site, seed, args.noise_hz)
        n_rx = len(s.receivers)
        hop = DopplerSimConfig().hop_s
        phases = np.r_[0.0, np.random.default_rng([seed, 12]).uniform(0.0, hop, n_rx - 1)]
        _, meas_u, _ = simulate(flight, site, seed, args.noise_hz, grid_offsets_s=tuple(phases))
        cfg = BackendConfig(mode="batch", noise_hz=args.noise_hz)
        a, ta = track(s, meas, truth, cfg)
        u, tu = track(s, meas_u, truth, cfg)
        if a is None or u is None:
            continue
        pa, pu = error_quantile_m(a[1], 0.9), error_quantile_m(u[1], 0.9)
        pooled["aligned"].append(a[1])
        pooled["unaligned"].append(u[1])
        per_case.append(pu / pa)
        t_ratio.append(tu / ta)
        if len(s.receivers) >= 4 and 20 <= dur <= 30:
            t25.append((tu, ta, f"{flight}/{site}/{seed}", dur))
        print(f"[grid] {flight}/{site}/{seed} ({dur:.0f} s): p90 aligned {pa:.3f} m, unaligned {pu:.3f} m; "
              f"batch {ta:.2f} s / {tu:.2f} s; states {a[0].n_states} / {u[0].n_states}", flush=True)
    p90 = {k: error_quantile_m(np.concatenate(v), 0.9) for k, v in pooled.items()}
    fig = {"runs": len(todo), "tracked": len(per_case), "p90_m": p90, "ratio": p90["unaligned"] / p90["aligned"],
           "median_case_ratio": float(np.median(per_case)), "max_case_ratio": float(np.max(per_case)),
           "median_time_ratio": float(np.median(t_ratio)),
           "four_receivers_20_30s": [{"case": c, "duration_s": d, "unaligned_s": tu, "aligned_s": ta,
                                      "ratio": tu / ta} for tu, ta, c, d in t25]}
    figures["grid"] = fig
    print(f"[grid] {len(per_case)} of {len(todo)} runs: pooled p90 aligned {p90['aligned']:.3f} m, unaligned "
          f"{p90['unaligned']:.3f} m (ratio {fig['ratio']:.3f}; per case median {fig['median_case_ratio']:.3f}, "
          f"max {fig['max_case_ratio']:.3f}); batch time ratio median {fig['median_time_ratio']:.2f}")
    for r in fig["four_receivers_20_30s"]:
        print(f"[grid] four receivers, {r['duration_s']:.1f} s ({r['case']}): batch {r['unaligned_s']:.2f} s "
              f"unaligned vs {r['aligned_s']:.2f} s aligned, ratio {r['ratio']:.2f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", default="V,L,U,curve,hover")
    p.add_argument("--sites", default="paper,four-receivers,three-illuminators")
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--min-duration-s", type=float, default=10.0)
    p.add_argument("--noise-hz", type=float, default=1.0)
    p.add_argument("--max-offset-s", type=float, default=1.0)
    p.add_argument("--sections", default="clock,grid")
    p.add_argument("--limit", type=int, default=0, help="at most this many cases (0: all)")
    p.add_argument("--unknown-noise", action="store_true",
                   help="the tracker is not told the noise (it estimates it); --noise-hz is the simulator's")
    p.add_argument("--rows", default="baseline,offsets_estimated,true_estimated,bound",
                   help="clock section: which rows to run (baseline at least; bound: the Cramer-Rao "
                        "bounds with the offsets known and free)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    todo = cases(args.flights.split(","), args.sites.split(","), parse_seeds(args.seeds), args.min_duration_s)
    if args.limit:
        todo = todo[:: max(1, len(todo) // args.limit)][:args.limit]
    print(f"# {len(todo)} cases of at least {args.min_duration_s:g} s ({args.flights} x {args.sites} x seeds "
          f"{args.seeds}), noise {args.noise_hz:g} Hz", flush=True)
    figures = {"cases": len(todo), "noise_hz": args.noise_hz}
    if "grid" in args.sections:
        grid_section(todo, args, figures)
    if "clock" in args.sections:
        clock_section(todo, args, figures)
    print(f"# {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
