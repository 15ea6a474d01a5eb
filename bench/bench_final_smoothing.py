#!/usr/bin/env python3
"""The final smoothing of a long flight: wall time and memory peak per stage (issue 15).

    nice -n 10 python bench/bench_final_smoothing.py [--minutes 2,30] [--code DIR] [--baseline DIR] [--tracemalloc]

What online mode does after its last step (``tracker._smooth_online``),
without the online pass before it: on a Doppler-level ``curve`` flight of
the paper site (seed 0, as ``bench_long_flight.py``), from the true states
plus noise (1 m, 0.3 m/s: about what the online estimates are), LM over the
whole flight, the noise and motion calibration (``calibration_step``) and
the outlier rejection with the covariances (``reject_outliers``).  Each run
is a fresh process; a thread samples its RSS every 2 ms, so each stage's
peak above the RSS before the smoothing is its own (the problem, the start
and the imports are in the "before" figure).

``--baseline DIR`` runs another checkout (e.g. the code before a change) on
the same flights in the same run and prints the ratios; the smoothed states
and covariances of both are compared (largest difference in sigmas).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class PeakRss:
    """The largest RSS seen while in the block, MB (sampled every ``every_s``)."""

    def __init__(self, every_s: float = 0.002):
        self.every_s = every_s

    def __enter__(self):
        self.peak = _rss_mb()
        self._stop = threading.Event()

        def run():
            while not self._stop.is_set():
                self.peak = max(self.peak, _rss_mb())
                time.sleep(self.every_s)
        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_mb())


def child(args):
    sys.path.insert(0, str(Path(args.code).resolve()))
    import numpy as np
    from dtrack.backend.config import BackendConfig
    from dtrack.backend.batch import solve_batch
    from dtrack.backend.graph import build_problem
    from dtrack.backend.noise import resolve_noise
    from dtrack.backend.tracker import calibration_step, reject_outliers
    from dtrack.sim import DopplerSimConfig, make_site
    from dtrack.sim.doppler import simulate_dopplers
    from dtrack.sim.trajectories import make_flight
    rng = np.random.default_rng(0)
    site = make_site("paper", 10.0)
    flight = make_flight("curve", rng, altitude_m=10.0, duration_s=60.0 * args.minutes)
    meas, _, _ = simulate_dopplers(site, flight, rng, DopplerSimConfig())
    config = resolve_noise(BackendConfig(mode="online"), capture=False)
    problem = build_problem(site, meas, config)
    t = problem.grid.t_s
    d = problem.dim
    x0 = np.column_stack([flight.position_at(t)[:, :d], flight.velocity_at(t)[:, :d]])
    x0 = x0 + np.random.default_rng(1).normal(0, 1, x0.shape) * np.r_[np.ones(d), np.full(d, 0.3)]
    before = _rss_mb()
    out = {"states": problem.n_states, "dopplers": problem.n_measurements, "rss_before_mb": before}
    traced = []
    if args.tracemalloc:
        import tracemalloc
        tracemalloc.start()
        traced_before = tracemalloc.get_traced_memory()[0]

    def traced_peak():
        if args.tracemalloc:
            traced.append((tracemalloc.get_traced_memory()[1] - traced_before) / 2**20)
            tracemalloc.reset_peak()
    c0 = time.process_time()
    with PeakRss() as p1:
        t0 = time.perf_counter()
        sol = solve_batch(problem, x0, max_iterations=config.max_iterations, covariances=False).solution
        t1 = time.perf_counter()
    c1 = time.process_time()
    traced_peak()
    with PeakRss() as p2:
        pr, x, calib = calibration_step(problem, sol.x, config)
        t2 = time.perf_counter()
    c2 = time.process_time()
    traced_peak()
    with PeakRss() as p3:
        pr, final, n_rejected = reject_outliers(site, meas, pr, x, config, calib)
        t3 = time.perf_counter()
    c3 = time.process_time()
    traced_peak()
    out.update({"lm_s": t1 - t0, "calibration_s": t2 - t1, "covariance_and_rejection_s": t3 - t2,
                "total_s": t3 - t0, "peak_lm_mb": p1.peak - before, "peak_calibration_mb": p2.peak - before,
                "peak_covariance_mb": p3.peak - before, "covariance_s": final.covariance_s,
                "cpu_s": [c1 - c0, c2 - c1, c3 - c2], "traced_peak_mb": traced})
    out.update({"rejected": n_rejected, "noise_hz": calib.noise_hz.tolist(),
                "effective_count": calib.effective_count.tolist(), "accel_psd_m2ps3": calib.accel_psd_m2ps3,
                "rounds": calib.rounds})
    np.savez(args.save, x=final.solution.x, cov=final.covariance)
    print("RESULT " + json.dumps(out))


def run(code, minutes, save, trace=False):
    proc = subprocess.run([sys.executable, __file__, "--child", "--code", str(code), "--minutes", str(minutes),
                           "--save", save] + (["--tracemalloc"] if trace else []), capture_output=True, text=True)
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    if proc.returncode or not line:
        print(f"{code} {minutes:g} min: failed\n{proc.stderr[-2000:]}")
        return None
    return json.loads(line[0][7:])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", default="2,30")
    ap.add_argument("--code", default=str(ROOT))
    ap.add_argument("--baseline", default=None, help="another checkout, run on the same flights")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="also each stage's peak of traced (Python and NumPy) memory above the start: the "
                         "allocator's retention left out (slower)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--save", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        args.minutes = float(args.minutes)
        return child(args)
    import numpy as np
    load = os.getloadavg()
    print(f"final smoothing, code {args.code}, baseline {args.baseline}; load average {load[0]:.2f} "
          f"{load[1]:.2f} {load[2]:.2f}")
    codes = [("code", args.code)] + ([("baseline", args.baseline)] if args.baseline else [])
    with tempfile.TemporaryDirectory() as tmp:
        for m in [float(v) for v in args.minutes.split(",")]:
            got = {}
            for name, code in codes:
                save = os.path.join(tmp, f"{name}_{m:g}.npz")
                res = run(code, m, save, args.tracemalloc)
                if res is None:
                    continue
                got[name] = (res, save)
                print(f"{m:5g} min {name:8s}: {res['states']:6d} states, {res['dopplers']:7d} Dopplers; LM "
                      f"{res['lm_s']:6.2f} s, calibration {res['calibration_s']:6.2f} s, rejection + covariances "
                      f"{res['covariance_and_rejection_s']:6.2f} s (covariances {res['covariance_s']:.2f} s), total "
                      f"{res['total_s']:6.2f} s; peak above the start: LM {res['peak_lm_mb']:5.0f} MB, calibration "
                      f"{res['peak_calibration_mb']:5.0f} MB, covariances {res['peak_covariance_mb']:5.0f} MB "
                      f"(start {res['rss_before_mb']:.0f} MB)", flush=True)
                cpu = res.get("cpu_s", [np.nan] * 3)
                print(f"      {'':8s}  CPU: LM {cpu[0]:6.2f} s, calibration {cpu[1]:6.2f} s, rejection + "
                      f"covariances {cpu[2]:6.2f} s, total {sum(cpu):6.2f} s"
                      + ("; traced peaks above the start: " + ", ".join(f"{v:.0f}" for v in res["traced_peak_mb"])
                         + " MB" if res.get("traced_peak_mb") else ""), flush=True)
            if len(got) == 2:
                (a, fa), (b, fb) = got["code"], got["baseline"]
                za, zb = np.load(fa), np.load(fb)
                sig = np.sqrt(np.einsum("kii->ki", zb["cov"]))
                dx = np.abs(za["x"] - zb["x"]).max(axis=0) / np.median(sig, axis=0)
                dcov = np.abs(za["cov"] - zb["cov"]).max() / np.abs(zb["cov"]).max()
                peak = lambda r: max(r["peak_lm_mb"], r["peak_calibration_mb"], r["peak_covariance_mb"])
                calib = lambda r: np.r_[r.get("noise_hz", []), r.get("effective_count", []),
                                        r.get("accel_psd_m2ps3", np.nan)]
                dcal = np.abs(calib(a) / calib(b) - 1.0).max() if len(calib(a)) == len(calib(b)) else np.nan
                print(f"      calibration (noise, tau, q) differs by at most {dcal:.2e} (relative), rounds "
                      f"{a.get('rounds')} vs {b.get('rounds')}; rejected {a.get('rejected')} vs {b.get('rejected')}")
                print(f"      ratio code / baseline: total {a['total_s'] / b['total_s']:.2f}x, peak "
                      f"{peak(a):.0f} MB vs {peak(b):.0f} MB; states differ by at most {dx.max():.2e} median "
                      f"sigmas, covariances by {dcov:.2e} of their largest entry")
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
