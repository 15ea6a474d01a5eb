#!/usr/bin/env python3
"""Front-end benchmark on simulated captures at the simulator's defaults.

For each flight and seed: simulate a capture (``IqSimConfig()``: 2.5 MS/s,
ci16, three receivers, clutter, a passing car), run the front end, and report

- smoothed Doppler RMSE against the truth (the window-mean Doppler,
  ``dtrack.sim.doppler.mean_dopplers_hz``) and the share of instants with a
  measurement (targets: <= 0.3 Hz, >= 95 %);
- the share of instants detected among those where the echo is at least
  10 dB above the noise after cancellation and integration
  (``detected_fraction_10db``; the simulator knows each echo's power:
  :func:`dtrack.sim.echo.echo_snr_db`; target >= 95 %);
- whether the second mover captured the track (outputs nearer the car's
  Doppler than the drone's while the car is there: target none);
- throughput as a multiple of real time for all receivers together, and the
  same for a straightforward baseline (full-window canceller and full-length
  FFT recomputed at every hop) timed in the same run, with their ratio;
- optionally (``--rss``) the peak RSS of ``dtrack frontend`` on a long
  capture (target < 2 GB for 60 s, 3 receivers, 2.5 MS/s).

Usage: ``python bench/bench_frontend.py --flights V,L,U --seeds 1``
(``--dynamics real`` for flights flown by :mod:`dtrack.sim.dynamics`)
(``--duration-s 8`` for short captures; ``--workers 1`` for one process).

CPU time (``frontend_cpu_s``) includes the worker processes, so
``realtime_x_per_cpu_second`` says what one core would do, whatever else
loads the machine.  ``realtime_x_bound_free_cores`` (and
``whole_this_realtime_x_bound_free_cores``) is the capture's duration over
its CPU time shared perfectly by every core of the machine: an upper bound
of what free cores could give (no serial part, no waiting), for the
targets while the machine is never free; a target it misses is missed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dtrack.frontend import FrontendConfig, process_capture  # noqa: E402
from dtrack.frontend.cancel import solve_weights  # noqa: E402
from dtrack.frontend.caf import taper_window  # noqa: E402
from dtrack.frontend.detect import find_candidates  # noqa: E402
from dtrack.io.capture import read_capture  # noqa: E402
from dtrack.sim import Scenario  # noqa: E402
from dtrack.sim.doppler import mean_dopplers_hz  # noqa: E402
from dtrack.sim.echo import echo_snr_db  # noqa: E402
from dtrack.sim.iq import IqSimConfig, mover_dopplers_hz, read_sim_info, write_iq_capture  # noqa: E402


def baseline_hop(rec, n0, config: FrontendConfig):
    """The straightforward way, for one receiver and one hop: read the whole
    window, solve the canceller on it (lag correlations by BLAS dot products,
    Toeplitz normal equations), subtract, and take one full-length FFT."""
    fs = rec.sample_rate_hz
    n = int(round(config.window_s * fs))
    K = config.eca_taps
    ref, surv = rec.read(n0 - (K - 1), n + K - 1)
    r = ref[K - 1:]
    lag = np.array([np.vdot(r, ref[K - 1 - d: K - 1 - d + n]) for d in range(K)])      # sum conj(r) r(n-d)
    p = np.array([np.vdot(ref[K - 1 - d: K - 1 - d + n], surv[K - 1:]) for d in range(K)])
    idx = np.arange(K)
    dd = idx[None, :] - idx[:, None]
    A = np.where(dd >= 0, lag[np.abs(dd)], np.conj(lag[np.abs(dd)]))
    w = solve_weights(A, p).astype(np.complex64)
    e = surv[K - 1:].copy()
    for d in range(K):
        e -= w[d] * ref[K - 1 - d: K - 1 - d + n]
    nfft = 1 << int(np.ceil(np.log2(n)))
    spec = np.fft.fft(e * np.conj(r) * taper_window(config.taper, n).astype(np.float32), n=nfft)
    f = np.fft.fftshift(np.fft.fftfreq(nfft, 1.0 / fs))
    power = np.fft.fftshift(np.abs(spec) ** 2)
    band = np.abs(f) <= 1.0 / (2 * config.block_s)
    return find_candidates(f[band], power[band], config)


def time_baseline(capture_dir, config, hops=4):
    """Seconds of baseline work per second of capture (all receivers), wall
    clock, assuming its receivers run in parallel on ``workers`` cores."""
    from threadpoolctl import threadpool_limits
    cap = read_capture(capture_dir)
    total = 0.0
    with threadpool_limits(limits=1):
        for rec in cap.recordings:
            fs = rec.sample_rate_hz
            n0 = int(round(1.0 * fs))
            baseline_hop(rec, n0, config)  # warm
            t = time.perf_counter()
            for h in range(hops):
                baseline_hop(rec, n0 + int(round(h * config.hop_s * fs)), config)
            total += (time.perf_counter() - t) / hops
    # one hop of each receiver per hop_s of capture, run on `workers` cores at best
    return total / config.hop_s / min(config.workers, len(cap.recordings))


def kernel_limits(n=1_000_000, repeats=7):
    """The machine's practical limits for the front end's kernels, measured
    now (so the fractions below are of the same run): a fused complex
    multiply-accumulate (``np.vecdot`` of two complex64 arrays in 0.5 ms
    blocks, BLAS cdotc, the lag products' kernel) on one hop's samples, which
    stay in L2; a streaming complex
    multiply-add ``c += a * b`` over large arrays (NumPy ufuncs, memory
    bound); a plain copy (bytes/s); an FFT of 4096 complex128 points; a
    256 x 256 complex64 matrix product (BLAS cgemm: the compute peak).
    Best of ``repeats`` CPU times (thread time, one thread)."""
    from threadpoolctl import threadpool_limits
    rng = np.random.default_rng(0)
    a = (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)
    b = (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)
    c = np.zeros(n, np.complex64)
    t = np.empty(n, np.complex64)
    L = 1250
    hop = 125_000                      # one hop at 2.5 MS/s: 1 MB per channel, resident in L2
    ab, bb = a[:hop].reshape(-1, L), b[:hop].reshape(-1, L)
    z = (rng.standard_normal(4096) + 1j * rng.standard_normal(4096))

    def best(fn):
        out = []
        for _ in range(repeats):
            t0 = time.thread_time()
            fn()
            out.append(time.thread_time() - t0)
        return max(min(out), 1e-9)

    with threadpool_limits(limits=1):
        t_dot = best(lambda: [np.vecdot(ab, bb) for _ in range(8)]) / 8 * n / hop
        t_ma = best(lambda: (np.multiply(a, b, out=t), np.add(c, t, out=c)))
        t_cp = best(lambda: np.copyto(t, a))
        t_fft = best(lambda: [np.fft.fft(z) for _ in range(100)]) / 100
        g = a[:256 * 256].reshape(256, 256)
        t_gemm = best(lambda: g @ g)
    return {"cgemm_gcmac_s": 256 ** 3 / t_gemm / 1e9, "vecdot_gcmac_s": n / t_dot / 1e9, "stream_madd_gcmac_s": n / t_ma / 1e9,
            "copy_gb_s": 2 * a.nbytes / t_cp / 1e9, "fft4096_us": t_fft * 1e6}


def stage_profile(capture_dir, config):
    """CPU seconds per hop and receiver of each stage (in-process, thread
    time around each call; one receiver after the other), and the whole.
    The ``detect:`` entries are parts of ``CFAR + peaks`` (the taper
    interpolation is also inside the two fits)."""
    import collections
    import dtrack.frontend.detect as D
    import dtrack.frontend.stream as S
    from dtrack.io.capture import Recording
    acc, cnt = collections.defaultdict(float), collections.defaultdict(int)
    saved = []

    def wrap(owner, name, label):
        fn = getattr(owner, name)
        saved.append((owner, name, fn))

        def timed(*a, **k):
            t0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                acc[label] += time.thread_time() - t0
                cnt[label] += 1
        setattr(owner, name, timed)
    # detection: the batched stage, or in an older tree (--compare-tree) its per-instant call
    detect = (S.ReceiverFrontend, "_detect_batch") if hasattr(S.ReceiverFrontend, "_detect_batch") else (S, "find_candidates")
    for owner, name, label in ((Recording, "read_into", "read ci16"), (S, "block_lag_products_ext", "lag products"),
                               (S, "edge_corrections", "edge terms"), (S.ReceiverFrontend, "_caf_batch",
                                                                     "solve + z + FFT"),
                               (*detect, "CFAR + peaks"), (S.DopplerTracker, "step", "tracker"),
                               (S, "_smooth_receiver", "smoother"), (S.ReceiverFrontend, "process", "per hop, all"),
                               (D, "ca_cfar", "detect: CFAR"), (D, "split_two_echoes", "detect: two-echo split"),
                               (D, "refine_near_zero", "detect: near-zero fit"),
                               (D.TaperResponse, "__call__", "detect: taper interpolation")):
        if hasattr(owner, name):
            wrap(owner, name, label)
    try:
        t0 = time.thread_time()
        S.process_capture(capture_dir, dataclasses.replace(config, workers=1))
        total = time.thread_time() - t0
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)
    hops = max(cnt["per hop, all"], 1)
    out = {k: round(1e3 * v / hops, 4) for k, v in acc.items()}
    out["whole run"] = round(1e3 * total / hops, 4)
    out["hop_receivers"] = hops
    return out


def profile_frontend(capture_dir, config, n_top):
    """cProfile of ``process_capture`` in-process (``workers = 1``, BLAS on
    one thread as in a worker): the ``n_top`` functions of most own time, on
    stderr.  NumPy ufuncs (``@``, ``*``, ``np.abs``) count as the calling
    function's own time."""
    import cProfile
    import io
    import pstats
    from threadpoolctl import threadpool_limits
    prof = cProfile.Profile()
    with threadpool_limits(limits=1):
        prof.runcall(process_capture, capture_dir, dataclasses.replace(config, workers=1))
    text = io.StringIO()
    pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(n_top)
    print(text.getvalue(), file=sys.stderr)


def _cpu_s():
    """CPU seconds of this process and its finished children (the front end's
    worker processes are joined before process_capture returns)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


_TIME_TREE = r"""
import json, os, resource, sys, time
sys.path.insert(0, sys.argv[1])
from dtrack.frontend import FrontendConfig, process_capture
assert process_capture.__code__.co_filename.startswith(sys.argv[1])
def cpu():
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime
t, c = time.perf_counter(), cpu()
r = process_capture(sys.argv[2], FrontendConfig(workers=int(sys.argv[3])))
print(json.dumps({"wall_s": time.perf_counter() - t, "cpu_s": cpu() - c, "rows": len(r.measurements)}))
"""


def time_other_tree(tree, capture_dir, workers):
    """Wall and CPU seconds of ``process_capture`` from another source tree
    (e.g. an older commit, ``git archive COMMIT dtrack | tar -x -C DIR``) on
    the same capture, in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", _TIME_TREE, str(Path(tree).resolve()), str(capture_dir),
                          str(workers)], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def time_whole_process(tree, capture_dir, out_dir, rounds=1, extra=()):
    """Wall and CPU seconds of the whole ``python -m dtrack track CAPTURE --out
    OUT --dopplers-only`` process (imports, front end, dopplers.csv, the
    spectrogram PNGs), run from ``tree`` (a checkout or an extracted commit);
    the best of ``rounds``."""
    best = None
    for _ in range(rounds):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dtrack", "track", str(capture_dir), "--out", str(out_dir),
                        "--dopplers-only", "--no-progress", *extra], check=True, stdout=subprocess.DEVNULL,
                       cwd=tree)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        fe = json.loads((Path(out_dir) / "summary.json").read_text())["frontend"]["elapsed_s"]
        if best is None or wall < best["wall_s"]:
            best = {"wall_s": wall, "cpu_s": cpu, "frontend_s": fe}
    return best


def without_truth(capture_dir, out_dir):
    """A copy of a capture folder without its truth.csv: symbolic links to its other files."""
    out = Path(out_dir)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for f in Path(capture_dir).iterdir():
        if f.name != "truth.csv":
            (out / f.name).symlink_to(f.resolve())
    return out


_IMPORTS = r"""
import sys, time
t0 = time.process_time()
import numpy
t1 = time.process_time()
from dtrack.commands import track
from dtrack.pipeline import track_case
from dtrack.frontend import process_capture
from dtrack.io.capture import read_capture
from sigmf import sigmffile
t2 = time.process_time()
from dtrack.plots.spectrogram import plot_spectrogram
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
t3 = time.process_time()
print(t1 - t0, t2 - t1, t3 - t2)
"""


def import_cpu_s(tree):
    """CPU seconds of what ``dtrack track CAPTURE --dopplers-only`` imports,
    from ``tree``, in a fresh interpreter: NumPy; dtrack's command, pipeline,
    front end and SigMF; matplotlib for the figures."""
    out = subprocess.run([sys.executable, "-c", _IMPORTS], check=True, capture_output=True, text=True,
                         cwd=tree).stdout.split()
    return dict(zip(("numpy", "dtrack_frontend_sigmf", "matplotlib"), (round(float(v), 3) for v in out)))


def figures_cpu_s(capture_dir, result, config, out_dir):
    """CPU seconds (this thread) of the spectrogram PNGs of ``result``, as the
    whole process draws them (matplotlib already imported)."""
    from dtrack.plots.spectrogram import write_spectrograms
    write_spectrograms(out_dir, capture_dir, result, config.window_s)      # imports, font cache
    t0 = time.thread_time()
    write_spectrograms(out_dir, capture_dir, result, config.window_s)
    return time.thread_time() - t0


def evaluate(capture_dir, result, config):
    info, scenario, sim_cfg = read_sim_info(capture_dir)
    site, flight, _ = scenario.build()
    m = result.measurements
    n_inst = len(result.instants_s)
    per_rx = {}
    all_err = []
    captured = 0
    t_all = result.instants_s
    snr_all = echo_snr_db(capture_dir, t_all, config.window_s, config.block_s, config.taper, config.zero_pad)
    n10, d10 = 0, 0
    for i, rid in enumerate(site.receiver_ids):
        t, f = m.for_receiver(rid)
        truth = mean_dopplers_hz(site, flight, t, config.window_s)[i]
        err = f - truth
        all_err.append(err)
        mover = mover_dopplers_hz(site, info, sim_cfg, t, config.window_s)[i]
        near_mover = np.isfinite(mover) & (np.abs(f - mover) < np.abs(err)) & (np.abs(err) > 2.0)
        captured += int(near_mover.sum())
        t_all = result.instants_s
        visible = np.abs(mean_dopplers_hz(site, flight, t_all, config.window_s)[i]) >= 2.0 / config.window_s
        have = np.isin(np.round(t_all, 6), np.round(t, 6))
        vis_frac = float(have[visible].mean()) if visible.any() else None
        loud = snr_all[i] >= 10.0
        n10 += int(loud.sum())
        d10 += int(have[loud].sum())
        frac10 = float(have[loud].mean()) if loud.any() else None
        # longest run of loud instants without a measurement, s
        gap, run = 0, 0
        for miss in loud & ~have:
            run = run + 1 if miss else 0
            gap = max(gap, run)
        tr, fr = result.raw.for_receiver(rid)
        raw_err = fr - mean_dopplers_hz(site, flight, tr, config.window_s)[i]
        per_rx[rid] = {"rmse_hz": float(np.sqrt(np.mean(err**2))) if len(err) else None,
                       "median_abs_hz": float(np.median(np.abs(err))) if len(err) else None,
                       "raw_rmse_hz": float(np.sqrt(np.mean(raw_err**2))) if len(raw_err) else None,
                       "detected_fraction": len(t) / n_inst, "raw_detected_fraction": len(tr) / n_inst,
                       "detected_fraction_visible": vis_frac,
                       "detected_fraction_10db": frac10, "echo_10db_fraction": float(loud.mean()),
                       "longest_loud_gap_s": round(gap * config.hop_s, 2),
                       "median_echo_snr_db": float(np.median(snr_all[i][np.isfinite(snr_all[i])])),
                       "captured_by_mover": int(near_mover.sum()),
                       "median_snr_db": float(np.median(m.snr_db[m.receiver == rid])) if len(t) else None}
    err = np.concatenate(all_err)
    vis = [v["detected_fraction_visible"] for v in per_rx.values() if v["detected_fraction_visible"] is not None]
    return {"rmse_hz": float(np.sqrt(np.mean(err**2))), "p95_abs_hz": float(np.percentile(np.abs(err), 95)),
            "detected_fraction": len(m) / (n_inst * len(site.receivers)),
            "detected_fraction_visible": float(np.mean(vis)) if vis else None,
            "detected_fraction_10db": d10 / n10 if n10 else None, "instants_10db": n10,
            "captured_by_mover": captured, "receivers": per_rx, "duration_s": info["duration_s"]}


def write_noise_capture(out_dir, duration_s, sample_rate_hz=2.5e6):
    """A long capture in the contract's format fast: the paper site, ci16 noise
    (memory use does not depend on the content; writing takes seconds, not the
    simulator's minutes)."""
    from dtrack.io.capture import RecordingWriter
    from dtrack.io.site import write_site
    from dtrack.sim.scenarios import make_site
    site = make_site("paper")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_site(out / "site.json", site)
    rng = np.random.default_rng(0)
    chunk = int(sample_rate_hz * 0.5)
    for i, rx in enumerate(site.receivers):
        w = RecordingWriter(out / rx.recording, "ci16_le", sample_rate_hz, site.illuminator_of(rx).carrier_hz,
                            f"2026-03-14T10:00:00.00{i}Z", scale=(1000.0, 1000.0))
        for _ in range(int(duration_s / 0.5)):
            z = rng.standard_normal((4, chunk), dtype=np.float32)
            w.write((z[0] + 1j * z[1]).astype(np.complex64), (z[2] + 1j * z[3]).astype(np.complex64))
        w.close()
    return out


def peak_rss_frontend(capture_dir, out_dir):
    """Peak RSS (bytes) of ``dtrack frontend`` on a capture, in a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    # python -m from the checkout's root runs this checkout's dtrack
    subprocess.run([sys.executable, "-m", "dtrack", "frontend", str(capture_dir), "--out",
                    str(out_dir), "--no-progress", "--no-plots"], check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
    after = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(before, after) * 1024


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", default="V,L,U", help="comma-separated flights (default V,L,U)")
    p.add_argument("--seeds", default="1", help="comma-separated seeds (default 1)")
    p.add_argument("--mover", default="car", help="second mover of the simulation (default car)")
    p.add_argument("--dynamics", default="ideal", choices=("ideal", "real"),
                   help="flight dynamics of the scenarios (dtrack.sim.dynamics; default ideal)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_frontend", help="work folder")
    p.add_argument("--keep", action="store_true", help="keep the simulated captures")
    p.add_argument("--reuse", action="store_true",
                   help="reuse a kept capture when its sim.json matches the scenario and defaults")
    p.add_argument("--duration-s", type=float, default=0.0,
                   help="simulate only the first this many seconds of each flight (0: the whole flight)")
    p.add_argument("--frontend", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a FrontendConfig field (repeatable), e.g. the tracker before issue 16: "
                        "track_q_max_scale=1 reacquire_coast_s=0 window_mean_correction=false gate_min_hz=1.5 "
                        "fill_max_gap_s=0.25")
    p.add_argument("--workers", type=int, default=FrontendConfig().workers,
                   help="FrontendConfig.workers for the timed run (default %(default)s)")
    p.add_argument("--baseline-hops", type=int, default=4, help="hops timed per receiver for the baseline (0: skip the baseline)")
    p.add_argument("--compare-tree", type=Path, default=None,
                   help="also time process_capture from this source tree (a folder holding dtrack/, e.g. an "
                        "older commit) on the same capture, right after this tree's run")
    p.add_argument("--rss", type=float, default=0.0,
                   help="also measure the peak RSS of dtrack frontend on a noise capture of this many "
                        "seconds (3 receivers, 2.5 MS/s, ci16; e.g. 60); 0: skip")
    p.add_argument("--stages", action="store_true",
                   help="also the CPU per hop and receiver of each stage (in-process) on each capture and the "
                        "machine's kernel limits measured in the same run (docs/roofline.md)")
    p.add_argument("--whole-process", type=int, default=0, metavar="ROUNDS",
                   help="also time the whole dtrack track CAPTURE --dopplers-only process (best of ROUNDS; with "
                        "--compare-tree that tree's too, alternating)")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="also cProfile the front end in-process (workers = 1) on each capture and print the N "
                        "functions of most own time to stderr (docs/roofline.md)")
    p.add_argument("--whole-without-truth", action="store_true",
                   help="time the whole process on a copy of the capture without truth.csv (links to the "
                        "same recordings), as a user's capture: the spectrograms then draw no truth, which "
                        "needs the scoring and SciPy's statistics")
    p.add_argument("--rss-only", action="store_true", help="skip the flights, only the RSS measurement")
    args = p.parse_args(argv)
    overrides = {}
    for item in args.frontend:
        key, _, value = item.partition("=")
        kind = type(getattr(FrontendConfig(), key))
        overrides[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else kind(value)
    config = FrontendConfig(workers=args.workers, **overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for flight in ([] if args.rss_only else args.flights.split(",")):
        for seed in (int(s) for s in args.seeds.split(",")):
            cap = args.out / (f"{flight}_{seed}" + ("" if args.dynamics == "ideal" else f"_{args.dynamics}"))
            sim_cfg = IqSimConfig(mover=args.mover, duration_s=args.duration_s)
            scenario = Scenario(flight, "paper", seed, dynamics=args.dynamics)
            t0 = time.perf_counter()
            if args.reuse and (cap / "sim.json").exists() and read_sim_info(cap)[1:] == (scenario, sim_cfg):
                info = read_sim_info(cap)[0]
            else:
                if cap.exists():
                    shutil.rmtree(cap)
                info = write_iq_capture(cap, scenario, sim_cfg)
            sim_s = time.perf_counter() - t0
            t0, c0 = time.perf_counter(), _cpu_s()
            result = process_capture(cap, config)
            fe_s, fe_cpu = time.perf_counter() - t0, _cpu_s() - c0
            ev = evaluate(cap, result, config)
            base_load = time_baseline(cap, config, args.baseline_hops) if args.baseline_hops > 0 else float("nan")
            fast_rt = info["duration_s"] / fe_s
            base_rt = 1.0 / base_load
            row = {"flight": flight, "seed": seed, "dynamics": args.dynamics, **ev, "simulate_s": round(sim_s, 1),
                   "frontend_s": round(fe_s, 2), "frontend_cpu_s": round(fe_cpu, 2),
                   "load_avg_1min": round(os.getloadavg()[0], 2), "realtime_x": round(fast_rt, 2),
                   "realtime_x_per_cpu_second": round(info["duration_s"] / fe_cpu, 2),
                   "realtime_x_bound_free_cores": round(info["duration_s"] * (os.cpu_count() or 1) / fe_cpu, 2),
                   "rows": len(result.measurements), "baseline_realtime_x": round(base_rt, 3), "speedup_vs_baseline": round(fast_rt / base_rt, 1)}
            if args.compare_tree is not None:
                other = time_other_tree(args.compare_tree, cap, args.workers)
                row.update({"other_tree_frontend_s": round(other["wall_s"], 2),
                            "other_tree_cpu_s": round(other["cpu_s"], 2),
                            "other_tree_realtime_x": round(info["duration_s"] / other["wall_s"], 2),
                            "other_tree_rows": other["rows"], "rows": len(result.measurements),
                            "speedup_vs_other_tree": round(other["wall_s"] / fe_s, 2)})
            if args.whole_process:
                trees = [("this", ROOT)] + ([("other", args.compare_tree.resolve())] if args.compare_tree else [])
                whole_cap = without_truth(cap, args.out / f"{cap.name}_no_truth") if args.whole_without_truth else cap
                row["whole_capture_has_truth"] = (whole_cap / "truth.csv").exists()
                got = {}
                for _ in range(args.whole_process):   # alternating, so both see the same load
                    for name, tree in trees:
                        one = time_whole_process(tree, whole_cap.resolve(), (args.out / f"whole_{name}").resolve())
                        if name not in got or one["wall_s"] < got[name]["wall_s"]:
                            got[name] = one
                for name, v in got.items():
                    row[f"whole_{name}_wall_s"] = round(v["wall_s"], 2)
                    row[f"whole_{name}_cpu_s"] = round(v["cpu_s"], 2)
                    row[f"whole_{name}_frontend_s"] = round(v["frontend_s"], 2)
                    row[f"whole_{name}_realtime_x"] = round(info["duration_s"] / v["wall_s"], 2)
                    row[f"whole_{name}_realtime_x_bound_free_cores"] = round(
                        info["duration_s"] * (os.cpu_count() or 1) / v["cpu_s"], 2)
                if "other" in got:
                    row["whole_speedup_vs_other_tree"] = round(got["other"]["wall_s"] / got["this"]["wall_s"], 2)
                row["whole_this_imports_cpu_s"] = import_cpu_s(ROOT)
                if args.compare_tree:
                    row["whole_other_imports_cpu_s"] = import_cpu_s(args.compare_tree.resolve())
                row["figures_cpu_s"] = round(figures_cpu_s(whole_cap, result, config, args.out / "figures"), 3)
                row["load_avg_1min_after_whole"] = round(os.getloadavg()[0], 2)
            if args.profile:
                profile_frontend(cap, config, args.profile)
            if args.stages:
                row["stages_ms_per_hop_receiver"] = stage_profile(cap, config)
                row["kernel_limits"] = kernel_limits()
                row["load_avg_1min_after_stages"] = round(os.getloadavg()[0], 2)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if not args.keep:
                shutil.rmtree(cap)
    summary = {
        "config": f"FrontendConfig() defaults with {overrides}; IqSimConfig() defaults (2.5 MS/s, 3 receivers)",
        "cpu_count": os.cpu_count(),
    }
    if rows:
        summary.update({
        "rmse_hz_max": max(r["rmse_hz"] for r in rows),
        "detected_fraction_min": min(r["detected_fraction"] for r in rows),
        "detected_fraction_visible_min": min(r["detected_fraction_visible"] for r in rows),
        "detected_fraction_10db_min": min(r["detected_fraction_10db"] for r in rows
                                          if r["detected_fraction_10db"] is not None),
        "detected_fraction_10db_pooled": (sum(r["detected_fraction_10db"] * r["instants_10db"] for r in rows
                                              if r["instants_10db"]) / max(sum(r["instants_10db"] for r in rows), 1)),
        "rmse_hz_pooled": float(np.sqrt(sum(r["rmse_hz"] ** 2 * r["rows"] for r in rows)
                                        / max(sum(r["rows"] for r in rows), 1))),
        "captured_by_mover_total": sum(r["captured_by_mover"] for r in rows),
        "realtime_x_min": min(r["realtime_x"] for r in rows),
        "speedup_vs_baseline_min": min((r["speedup_vs_baseline"] for r in rows), default=None),
        })
    if args.rss > 0:
        cap = args.out / "long"
        if cap.exists():
            shutil.rmtree(cap)
        write_noise_capture(cap, args.rss)
        t0 = time.perf_counter()
        summary["peak_rss_bytes"] = peak_rss_frontend(cap, args.out / "long_out")
        summary["rss_run_s"] = round(time.perf_counter() - t0, 1)
        summary["rss_capture_s"] = args.rss
        if not args.keep:
            shutil.rmtree(cap)
    print(json.dumps({"summary": summary}))
    (args.out / "summary.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
