#!/usr/bin/env python3
"""3-D with four or more receivers (issue 11): accuracy against the bound, convergence, flags.

Rows (``--rows``):

site3d     the simulator's ``3d`` layout (four receivers at 1.5, 6, 12 and 3 m, no
           known altitude), V/L/U flights climbing 2-4 m, 1 Hz noise; seeds from
           ``--seed-start`` (the 3-D work looked at seeds 0-4 only).
elsewhere  four-receiver (or five) scenes from this bench's own layout generator
           (:func:`draw_layout`, not the simulator's layouts nor its scene
           generator): receivers, illuminators, flight, altitude and noise all
           drawn from the seed; the tracker is not told the noise.

Per run: the batch track's p90 position error against the p90 of the smoothing
bound (Cramer-Rao, at the truth, with the true noise); converged: p90 <= 2x
the bound; flagged: ``trustworthy`` false (``why`` names an altitude mirror or
another reason); covered: some carried hypothesis (``result.hypotheses``) has
p90 <= 2x the bound; overconfident: trusted and not converged (the failure
that matters).  Per row: pooled p90 / pooled bound p90 over all runs and over
the trusted runs, the fractions.  ``--baseline`` runs every case a second time
with the altitude search off (``altitude_search_m = 0``, the code before it),
in the same run.

Run with ``nice -n 10``; every run prints one JSON line, the row summaries
come last.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.backend.bound import cramer_rao_bound  # noqa: E402
from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.tracker import run_batch  # noqa: E402
from dtrack.evaluate.metrics import bound_error_quantile_m  # noqa: E402
from dtrack.io.site import Illuminator, Receiver, Site  # noqa: E402
from dtrack.sim import DopplerSimConfig, Scenario, make_flight, simulate_dopplers  # noqa: E402
from dtrack.sim.doppler import truth_of  # noqa: E402

#: Flight kinds of the ``elsewhere`` row.
ELSEWHERE_FLIGHTS = ("V", "L", "U", "hover", "curve")


def draw_layout(seed: int):
    """One four- or five-receiver 3-D scene of this bench's own generator.

    - 4 receivers (5 with probability 0.3) at 15-45 m from the centre of a 40 m
      flight area, at azimuths at least 50 degrees apart, heights 1-15 m;
    - 1 or 2 illuminators 200-700 m away at any azimuth, 15-60 m high,
      carriers 1.8-2.2 GHz; each serves at least one receiver;
    - a V, L, U, hover or curve flight (:func:`dtrack.sim.make_flight`,
      climbing 2-4 m) at 5-25 m;
    - Doppler noise 0.3-1.5 Hz, log-uniform.

    Returns
    -------
    site : Site
        No known altitude.
    flight : Trajectory
    noise_hz : float
    rng : numpy.random.Generator
        For the noise.
    """
    rng = np.random.default_rng(10_000_019 + seed)
    n_ill = int(rng.integers(1, 3))
    ills = {}
    for j in range(n_ill):
        az = rng.uniform(-math.pi, math.pi)
        r = rng.uniform(200.0, 700.0)
        ident = f"bs{j + 1}"
        ills[ident] = Illuminator(ident, np.array([r * math.cos(az), r * math.sin(az), rng.uniform(15.0, 60.0)]),
                                  float(rng.uniform(1.8e9, 2.2e9)))
    n_rx = 5 if rng.random() < 0.3 else 4
    while True:
        az = np.sort(rng.uniform(-math.pi, math.pi, n_rx))
        gaps = np.diff(np.append(az, az[0] + 2 * math.pi))
        if gaps.min() >= math.radians(50.0):
            break
    ring = rng.uniform(15.0, 45.0, n_rx)
    height = rng.uniform(1.0, 15.0, n_rx)
    served = rng.integers(0, n_ill, n_rx)
    served[:n_ill] = np.arange(n_ill)
    rxs = tuple(Receiver(f"rx{i + 1}", np.array([ring[i] * math.cos(az[i]), ring[i] * math.sin(az[i]), height[i]]),
                         f"bs{served[i] + 1}", f"rx{i + 1}") for i in range(n_rx))
    kind = ELSEWHERE_FLIGHTS[int(rng.integers(len(ELSEWHERE_FLIGHTS)))]
    flight = make_flight(kind, rng, altitude_m=float(rng.uniform(5.0, 25.0)), climb=True)
    noise_hz = float(math.exp(rng.uniform(math.log(0.3), math.log(1.5))))
    return Site(ills, rxs, None), flight, noise_hz, rng


def cases(row: str, n: int, seed_start: int):
    """(label, site, flight, measurements, noise_hz) of a row."""
    if row == "site3d":
        for seed in range(seed_start, seed_start + n):
            for flight in ("V", "L", "U"):
                s, f, rng = Scenario(flight, "3d", seed).build()
                meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig())
                yield f"{flight}{seed}", s, f, meas, 1.0
    elif row == "elsewhere":
        for seed in range(seed_start, seed_start + n):
            s, f, noise, rng = draw_layout(seed)
            meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(noise_hz=noise))
            yield f"{f.name}{seed}", s, f, meas, noise
    else:
        raise SystemExit(f"unknown row {row!r}; choose from site3d, elsewhere")


def p90_of(x, flight, t_s):
    e = np.linalg.norm(np.asarray(x)[:, :3] - flight.position_at(t_s)[:, :3], axis=1)
    return float(np.percentile(e, 90)), e


def one_run(label, site, flight, meas, noise_hz, cfg):
    t0 = time.perf_counter()
    r = run_batch(site, meas, cfg)
    elapsed = time.perf_counter() - t0
    t = r.problem.grid.t_s
    p90, err = p90_of(r.solution.x, flight, t)
    b = cramer_rao_bound(site, meas, truth_of(flight, 0.05, False), noise_hz=noise_hz, window_s=cfg.window_s,
                         motion=r.problem.motion, filtering=False)
    b90 = bound_error_quantile_m(b.smoothing_cov_m2, 0.9)
    trusted, why = r.trust(cfg)
    hyp_p90 = [p90_of(h.x, flight, t)[0] for h in r.hypotheses if len(h.x) == len(t)]
    e3 = r.solution.x[:, :3] - flight.position_at(t)[:, :3]
    nees = np.einsum("ni,ni->n", e3, np.linalg.solve(r.covariance[:, :3, :3], e3[..., None])[..., 0])
    return {"case": label, "receivers": len(site.receivers), "noise_hz": noise_hz, "p90_m": p90,
            "bound_p90_m": b90, "ratio": p90 / b90, "converged": p90 <= 2 * b90, "trusted": trusted,
            "altitude_flag": any("altitude mirror" in w for w in why), "why": why,
            "hypotheses": len(r.hypotheses), "hypotheses_p90_m": hyp_p90,
            "covered": bool(min(hyp_p90 + [p90]) <= 2 * b90), "nees_mean": float(nees.mean()),
            "s": elapsed}, err, b.smoothing_cov_m2


def summary(rows, errs, covs, thin: int = 1):
    """Row summary (module doc); the pooled bound over every ``thin``-th instant of each run
    (the bound changes slowly along a track; its quantile over all instants is slow)."""
    covs = [c[::thin] for c in covs]
    trusted = [i for i, r in enumerate(rows) if r["trusted"]]
    p90 = float(np.percentile(np.concatenate(errs), 90))
    b90 = bound_error_quantile_m(np.concatenate(covs), 0.9)
    out = {"runs": len(rows), "bound_thin": thin, "p90_m": p90, "bound_p90_m": b90, "ratio": p90 / b90,
           "ratio_median_per_run": float(np.median([r["ratio"] for r in rows])),
           "converged_fraction": float(np.mean([r["converged"] for r in rows])),
           "flagged_fraction": float(np.mean([not r["trusted"] for r in rows])),
           "altitude_flag_fraction": float(np.mean([r["altitude_flag"] for r in rows])),
           "covered_fraction": float(np.mean([r["covered"] for r in rows])),
           "overconfident": [r["case"] for r in rows if r["trusted"] and not r["converged"]],
           "not_converged": [r["case"] for r in rows if not r["converged"]],
           "s_median": float(np.median([r["s"] for r in rows]))}
    if trusted:
        tp = float(np.percentile(np.concatenate([errs[i] for i in trusted]), 90))
        tb = bound_error_quantile_m(np.concatenate([covs[i] for i in trusted]), 0.9)
        out.update({"trusted_runs": len(trusted), "trusted_p90_m": tp, "trusted_bound_p90_m": tb,
                    "trusted_ratio": tp / tb,
                    "trusted_converged_fraction": float(np.mean([rows[i]["converged"] for i in trusted]))})
    return out


def summarise_saved(folder: Path, thin: int = 1):
    """Print the row summaries of the runs kept by ``--save-dir``."""
    groups = {}
    for f in sorted(folder.glob("*.npz")):
        z = np.load(f)
        r = json.loads(str(z["run"]))
        g = groups.setdefault((r["row"], r["variant"]), ([], [], []))
        for lst, v in zip(g, (r, z["err"], z["cov"])):
            lst.append(v)
    for (row, name), acc in groups.items():
        print(json.dumps({"row": row, "variant": name, "summary": summary(*acc, thin=thin)}), flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", default="site3d,elsewhere")
    p.add_argument("--seeds", type=int, default=34, help="site3d: seeds (x3 flights each); default 34 (102 runs)")
    p.add_argument("--elsewhere", type=int, default=100, help="elsewhere: scenes (default 100)")
    p.add_argument("--seed-start", type=int, default=100, help="first seed of each row (default 100)")
    p.add_argument("--baseline", action="store_true", help="also run each case with the altitude search off")
    p.add_argument("--bound-thin", type=int, default=1, help="pooled bound over every N-th instant (default 1)")
    p.add_argument("--variants", help="comma-separated: altitude_search, baseline (overrides --baseline)")
    p.add_argument("--json", type=Path, help="write every run and the summaries here")
    p.add_argument("--save-dir", type=Path, help="also keep each run (errors, bound) here, one .npz per run")
    p.add_argument("--summarise", type=Path, help="only print the summaries of the runs kept in this folder "
                   "(an interrupted bench's)")
    args = p.parse_args(argv)
    if args.summarise:
        return summarise_saved(args.summarise, args.bound_thin)
    variants = {"altitude_search": BackendConfig(), "baseline": BackendConfig(altitude_search_m=0.0)}
    chosen = args.variants.split(",") if args.variants else ["altitude_search"] + ["baseline"] * args.baseline
    variants = {k: variants[k] for k in chosen}
    result = {}
    for row in args.rows.split(","):
        n = args.seeds if row == "site3d" else args.elsewhere
        acc = {k: ([], [], []) for k in variants}
        for label, site, flight, meas, noise in cases(row, n, args.seed_start):
            for name, cfg in variants.items():
                r, e, c = one_run(label, site, flight, meas, noise, cfg)
                if args.save_dir:
                    args.save_dir.mkdir(parents=True, exist_ok=True)
                    np.savez(args.save_dir / f"{row}-{name}-{label}.npz", err=e, cov=c,
                             run=json.dumps({"row": row, "variant": name, **r}))
                for lst, v in zip(acc[name], (r, e, c)):
                    lst.append(v)
                print(json.dumps({"row": row, "variant": name, **r}), flush=True)
        for name in variants:
            rows = acc[name][0]
            result[f"{row}/{name}"] = {"summary": summary(*acc[name], thin=args.bound_thin), "runs": rows}
            print(json.dumps({"row": row, "variant": name, "summary": result[f"{row}/{name}"]["summary"]}),
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
