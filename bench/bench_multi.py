"""Bench of the multi-target tracker (issue 10): scenes with several movers, many seeds.

    python bench/bench_multi.py --seeds 50 --workers 2 --out /tmp/bench_multi
    python bench/bench_multi.py --level iq --scenes drone,walker-car --seeds 5 --duration-s 12 \
        --workers 1 --out /tmp/bench_multi_iq

Scenes (:func:`dtrack.sim.movers.make_scene`), every one with 0.3 false
alarms per receiver and instant and 8 % missed drone detections:

- ``drone``: the drone alone (the reference of the drone's p90);
- ``walker-car``: the drone, a walker stronger than the drone at one
  receiver at least, and a car passing for 8-15 s;
- ``two-drones``: two drones whose Dopplers cross at one receiver at least.

Per run: the multi-target tracker (:func:`dtrack.backend.multi.track_detections`)
scored by :func:`dtrack.evaluate.multi.score_tracks` (assignment of tracks
to truths, per-truth p90, id switches, false tracks, GOSPA with c = 5 m), the
bound of every mover from its own detections
(:func:`dtrack.evaluate.multi.mover_bound_p90_m`), and the single-target
path on the strongest detection per receiver and instant (what a front end
that keeps one echo hands on).  Each run's ``trustworthy`` and ``why`` are
:meth:`dtrack.backend.multi.MultiResult.trust`, the function ``dtrack track
--targets multi`` writes them with, so the summary counts the runs whose
drone track is wrong (captured > 1 s, or p90 over 5 m) and trusted
(``runs_trusted_while_wrong``: the overconfident outcome).  Rows go to
``OUT/runs.json``, the table to stdout and ``OUT/summary.json``.  Targets (issue 10): drone p90 within 1.2x
of the drone-only scene of the same seed; 0 runs where the drone's track
follows another mover for more than 1 s; every mover in view >= 5 s tracked
with p90 within 2x its bound; <= 1 id switch and <= 1 false track per minute.

``--level iq`` runs the same scenes end to end: an IQ capture of the scene
(:class:`dtrack.sim.iq.IqScene`, ``--sample-rate-hz``, the per-sample SNRs
scaled by ``10 log10(2.5 MHz / fs)`` so that the integrated SNR is that of
the default 2.5 MS/s), the front end and the multi-target tracker as
``dtrack track --targets multi`` runs them (:func:`dtrack.pipeline.track_case`),
scored by the same :func:`~dtrack.evaluate.multi.score_tracks` on the
capture's truths.csv.  There the source of a detection is not known: for the
bound it is the mover whose true window-mean Doppler is within half the
resolution, ``1 / (2 T)``, of it (none: a false alarm), and the bound's noise
is the back end's ``noise_hz`` (``--noise-hz``; default ``capture_noise_hz``,
as ``dtrack track`` takes for a capture), white: the windows' overlap is not
in it, so it is optimistic.  The single-target comparison tracks the front
end's own dopplers.csv of the same capture.  The issue's IQ target: drone
p90 <= 0.25 m end to end on walker-car captures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.multi import MultiConfig, track_detections  # noqa: E402
from dtrack.backend.tracker import track_measurements  # noqa: E402
from dtrack.errors import DtrackError  # noqa: E402
from dtrack.evaluate.metrics import error_quantile_m, position_errors_m  # noqa: E402
from dtrack.evaluate.multi import mover_bound_p90_m, score_tracks  # noqa: E402
from dtrack.sim.movers import SCENES, DetectionSimConfig, make_scene, simulate_detections, strongest_per_instant, truths_of  # noqa: E402,E501
from dtrack.types import Truth  # noqa: E402


def run_one(args):
    scene, seed, duration_s, layout, single, iq, multi = args
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1):
        if iq is not None:
            return _run_iq(scene, seed, duration_s, layout, single, **iq)
        return _run(scene, seed, duration_s, layout, single, multi)


def iq_sources(site, detections, movers, window_s: float) -> np.ndarray:
    """The mover of each detection of an IQ capture (-1: none): the one whose true
    window-mean Doppler at that receiver and instant is nearest, if within 1 / (2 T)."""
    from dtrack.sim.doppler import mean_dopplers_hz
    src = np.full(len(detections), -1)
    best = np.full(len(detections), 0.5 / window_s)
    rx = np.array([site.receiver_ids.index(r) for r in detections.receiver], dtype=int)
    for j, m in enumerate(movers):
        truth = mean_dopplers_hz(site, m.path, detections.t_s, window_s)[rx, np.arange(len(detections))]
        inside = m.in_view(detections.t_s - window_s / 2) & m.in_view(detections.t_s + window_s / 2)
        err = np.abs(detections.doppler_hz - truth)
        take = inside & (err < best)
        src[take], best[take] = j, err[take]
    return src


def _run_iq(scene, seed, duration_s, layout, single, sample_rate_hz, work_dir, keep, noise_hz=None,
            noise_model=None):
    import shutil

    from dtrack.backend.noise import resolve_noise
    from dtrack.frontend import FrontendConfig
    from dtrack.io.site import read_site
    from dtrack.io.tables import read_detections, read_dopplers, read_truths
    from dtrack.pipeline import track_case
    from dtrack.sim.iq import IqScene, IqSimConfig, write_iq_capture

    gain_db = 10 * np.log10(2.5e6 / sample_rate_hz)
    cfg = IqSimConfig(sample_rate_hz=sample_rate_hz, duration_s=duration_s, echo_snr_db=-30.0 + gain_db)
    root = Path(work_dir) / f"{scene}-{seed}"
    capture, out = root / "capture", root / "out"
    shutil.rmtree(root, ignore_errors=True)
    row = {"scene": scene, "seed": seed, "level": "iq", "sample_rate_hz": sample_rate_hz}
    t0 = time.perf_counter()
    info = write_iq_capture(capture, IqScene(scene, seed, layout), cfg)
    row["movers"] = [m["kind"] for m in info["movers"]]
    row["simulate_s"] = time.perf_counter() - t0
    # noise None: as `dtrack track` resolves it for a capture (capture_noise_hz, capture_noise_model)
    config = resolve_noise(BackendConfig(mode="batch", noise_hz=noise_hz, noise_model=noise_model), capture=True)
    fe = FrontendConfig(workers=1)
    t0 = time.perf_counter()
    try:
        summary = track_case(capture, out, config, frontend_config=fe, targets="multi", plots=False)
    except DtrackError as exc:
        row.update({"error": str(exc), "elapsed_s": time.perf_counter() - t0})
        if not keep:
            shutil.rmtree(capture, ignore_errors=True)
        return row
    row["elapsed_s"] = time.perf_counter() - t0
    row["frontend_s"] = summary["frontend"]["elapsed_s"]
    site = read_site(capture / "site.json")
    truths = read_truths(capture / "truths.csv")
    row["score"] = summary["truth"]
    row["primary_reason"] = summary["primary_reason"]
    row["primary_decided"] = summary["multi"].get("primary_decided")
    row["trustworthy"] = summary["trustworthy"]
    row["n_tracks"] = summary["movers"]
    det = read_detections(out / "detections.csv", site.receiver_ids)
    _, movers, _, _ = IqScene(scene, seed, layout).build(cfg)
    src = iq_sources(site, det, movers, fe.window_s)
    row["detections"] = int(len(det))
    row["unexplained_detections"] = int((src < 0).sum())
    noise = config.noise_hz
    row["bounds_p90_m"] = {j: mover_bound_p90_m(site, det, src, truths[j], j, noise_hz=noise, window_s=fe.window_s)
                           for j in truths}
    if single and scene != "drone":
        try:
            # as `dtrack track --targets single` tracks a capture's Dopplers
            c1 = replace(config, window_s=fe.window_s)
            r1 = track_measurements(site, read_dopplers(out / "dopplers.csv", site.receiver_ids), c1)
            tr0 = truths[0]
            _, e = position_errors_m(r1.track, Truth(tr0.t_s, tr0.position_m[:, :2]))
            trusted, _ = r1.trust(c1)
            row["single"] = {"p90_m": error_quantile_m(e, 0.9), "trustworthy": bool(trusted)}
        except DtrackError as exc:
            row["single"] = {"error": str(exc)}
    if not keep:
        shutil.rmtree(capture, ignore_errors=True)
    return row


def _run(scene, seed, duration_s, layout, single, multi=None):
    site, movers, rng = make_scene(scene, seed, layout=layout, duration_s=duration_s)
    sim = DetectionSimConfig()
    det, src = simulate_detections(site, movers, rng, duration_s, sim)
    truths = dict(enumerate(truths_of(movers)))
    config = BackendConfig(mode="batch")
    row = {"scene": scene, "seed": seed, "movers": [m.kind for m in movers], "detections": int(len(det))}
    t0 = time.perf_counter()
    try:
        res = track_detections(site, det, config, MultiConfig(**(multi or {})))
    except DtrackError as exc:
        row.update({"error": str(exc), "elapsed_s": time.perf_counter() - t0})
        return row
    row["elapsed_s"] = time.perf_counter() - t0
    s = score_tracks(res.tracks, truths)
    row["score"] = s
    row["bounds_p90_m"] = {j: mover_bound_p90_m(site, det, src, truths[j], j, noise_hz=sim.noise_hz,
                                                window_s=sim.window_s) for j in truths}
    row["primary_reason"] = res.info["primary_reason"]
    row["primary_decided"] = res.info.get("primary_decided")
    # as `dtrack track --targets multi` decides it (dtrack.pipeline: MultiResult.trust)
    row["trustworthy"], row["why"] = res.trust(config)
    row["n_tracks"] = len(res.tracks)
    if single and scene != "drone":
        try:
            r1 = track_measurements(site, strongest_per_instant(det), config)
            tr0 = truths[0]
            _, e = position_errors_m(r1.track, Truth(tr0.t_s, tr0.position_m[:, :2]))
            trusted, _ = r1.trust(config)
            row["single"] = {"p90_m": error_quantile_m(e, 0.9), "trustworthy": bool(trusted)}
        except DtrackError as exc:
            row["single"] = {"error": str(exc)}
    return row


def _pct(x, q):
    x = [v for v in x if v is not None and np.isfinite(v)]
    return float(np.percentile(x, q)) if x else None


def summarise(rows) -> dict:
    by = {}
    base = {r["seed"]: r for r in rows if r["scene"] == "drone" and "score" in r}
    for scene in sorted({r["scene"] for r in rows}):
        rs = [r for r in rows if r["scene"] == scene]
        ok = [r for r in rs if "score" in r]
        p90 = [r["score"]["primary"]["p90_m"] for r in ok]
        ratio = []
        for r in ok:
            b = base.get(r["seed"])
            if b and r["score"]["primary"]["p90_m"] is not None and b["score"]["primary"]["p90_m"]:
                ratio.append(r["score"]["primary"]["p90_m"] / b["score"]["primary"]["p90_m"])
        captured = sum(1 for r in ok if (r["score"]["primary"]["captured_s"] or 0) > 1.0
                       or r["score"]["primary"]["p90_m"] is None)
        # the drone's track more than the 5 m gate off at p90: lost, or another mover's
        off = sum(1 for r in ok if r["score"]["primary"]["p90_m"] is None or r["score"]["primary"]["p90_m"] > 5.0)
        wrong = [r for r in ok if (r["score"]["primary"]["captured_s"] or 0) > 1.0
                 or r["score"]["primary"]["p90_m"] is None or r["score"]["primary"]["p90_m"] > 5.0]
        req = tracked = within = 0
        for r in ok:
            for j, pt in r["score"]["per_truth"].items():
                if not pt["required"]:
                    continue
                req += 1
                if pt["p90_m"] is not None and pt["tracked_s"] >= 0.5 * pt["in_view_s"]:
                    tracked += 1
                    b = r["bounds_p90_m"].get(j) if isinstance(r["bounds_p90_m"], dict) else None
                    b = r["bounds_p90_m"].get(str(j), b) if b is None else b
                    if b and pt["p90_m"] <= 2 * b:
                        within += 1
        minutes = sum(r["score"]["duration_min"] for r in ok)
        single = [r["single"]["p90_m"] for r in ok if "single" in r and "p90_m" in r["single"]]
        by[scene] = {
            "runs": len(rs), "errors": len(rs) - len(ok),
            "drone_p90_m_median": _pct(p90, 50), "drone_p90_m_p90": _pct(p90, 90),
            "ratio_to_drone_only_median": _pct(ratio, 50),
            "ratio_within_1_2_fraction": float(np.mean([x <= 1.2 for x in ratio])) if ratio else None,
            "runs_captured_over_1s": captured,
            "runs_drone_p90_over_5m": off,
            # the worst outcome: a wrong drone track that summary.json stands behind (IQ level: its trustworthy)
            "runs_trusted_with_drone_p90_over_5m": sum(1 for r in ok if r.get("trustworthy") and (
                r["score"]["primary"]["p90_m"] is None or r["score"]["primary"]["p90_m"] > 5.0)),
            # captured > 1 s or p90 over 5 m, and trustworthy: the overconfident outcome
            "runs_wrong": len(wrong),
            "runs_trusted_while_wrong": sum(1 for r in wrong if r.get("trustworthy")),
            "runs_trusted": sum(1 for r in ok if r.get("trustworthy")),
            "movers_required": req, "movers_tracked": tracked, "movers_p90_within_2x_bound": within,
            "id_switches_per_min": sum(r["score"]["id_switches"] for r in ok) / minutes if minutes else None,
            "false_tracks_per_min": sum(len(r["score"]["false_tracks"]) for r in ok) / minutes if minutes else None,
            "gospa_mean_m": _pct([r["score"]["gospa_mean_m"] for r in ok], 50),
            "single_target_p90_m_median": _pct(single, 50),
            "elapsed_s_median": _pct([r["elapsed_s"] for r in rs], 50),
        }
    return by


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--seed-list", default=None,
                   help="comma-separated seeds to run instead of --first-seed/--seeds "
                        "(e.g. the runs a change is about)")
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--layout", default="paper")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-single", action="store_true", help="skip the single-target comparison")
    p.add_argument("--level", choices=("detections", "iq"), default="detections",
                   help="detections: Doppler-level detections (default); iq: IQ captures through the front end")
    p.add_argument("--sample-rate-hz", type=float, default=250e3,
                   help="--level iq: sample rate of the captures (SNRs scaled to keep the integrated SNR)")
    p.add_argument("--keep-captures", action="store_true", help="--level iq: keep OUT/iq/<scene>-<seed>/capture")
    p.add_argument("--noise-hz", type=float, default=None,
                   help="--level iq: the back end's noise_hz (default: as dtrack track for a capture, capture_noise_hz)")
    p.add_argument("--noise-model", default=None,
                   help="--level iq: the back end's noise_model (default: capture_noise_model)")
    p.add_argument("--no-birth-growth", action="store_true",
                   help="Doppler level: MultiConfig(birth_growth=False), the births before session multi10")
    p.add_argument("--tracklet-meet-sigma", type=float, default=None,
                   help="Doppler level: MultiConfig(tracklet_meet_sigma=...), the births' tracklets cut where "
                        "two Dopplers meet (session link10 measured 3)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--summarise", action="store_true", help="only summarise OUT/runs.json (a partial run too)")
    a = p.parse_args(argv)
    if a.summarise:
        summary = summarise(json.loads((a.out / "runs.json").read_text()))
        (a.out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(json.dumps(summary, indent=1))
        return
    iq = ({"sample_rate_hz": a.sample_rate_hz, "work_dir": str(a.out / "iq"), "keep": a.keep_captures,
           "noise_hz": a.noise_hz, "noise_model": a.noise_model}
          if a.level == "iq" else None)
    seeds = ([int(x) for x in a.seed_list.split(",")] if a.seed_list
             else range(a.first_seed, a.first_seed + a.seeds))
    multi = {"birth_growth": False} if a.no_birth_growth else {}
    if a.tracklet_meet_sigma is not None:
        multi["tracklet_meet_sigma"] = a.tracklet_meet_sigma
    multi = multi or None
    jobs = [(sc, s, a.duration_s, a.layout, not a.no_single, iq, multi)
            for s in seeds for sc in a.scenes.split(",")]
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with ProcessPoolExecutor(a.workers) as ex:
        for row in ex.map(run_one, jobs):
            rows.append(row)
            (a.out / "runs.json").write_text(json.dumps(rows, indent=1, default=float))
            sc = row.get("score", {}).get("primary", {})
            print(f"{row['scene']:>11} seed {row['seed']:3d}: drone p90 {sc.get('p90_m')}, captured "
                  f"{sc.get('captured_s')} s, trusted {row.get('trustworthy')}, tracks {row.get('n_tracks')}, "
                  f"{row['elapsed_s']:.1f} s"
                  + (f", single {row['single'].get('p90_m')}" if "single" in row else "")
                  + (f" ERROR {row['error']}" if "error" in row else ""), flush=True)
    summary = summarise(rows)
    (a.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
