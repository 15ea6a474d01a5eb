"""Case folder in, track out: the tracker's pipeline (``scripts/track.py``).

``track_case`` reads ``site.json`` and either the SigMF recordings of a
capture (through the front end: ``OUT/dopplers.csv`` and one spectrogram PNG
per receiver) or ``dopplers.csv`` (and ``truth.csv`` when present), runs the
back end online (causal fixed-lag smoother, then the whole smoothed track) or
in batch, and writes

- ``OUT/track.csv``: the final smoothed estimates (the format doc's columns);
- ``OUT/track_online.csv`` (online mode): the causal estimates as emitted,
  with the latency of each (``latency_ms``; the first row's is the start-up
  processing) and its protection level (``hpl_m``, also in track.csv;
  :mod:`dtrack.backend.integrity`);
- ``OUT/hypotheses.csv`` (online mode, when several start-up hypotheses
  lived): each live hypothesis per causal instant, its weight and position;
- ``OUT/summary.json``: mode, timings, the initialiser's result and its
  test, the final cost and its chi-square test (``trustworthy``), and with
  truth the position error statistics, NEES and ratios to the Cramer-Rao bound;
- ``OUT/track.geojson`` when the site has an ``origin`` (:mod:`dtrack.io.geojson`);
- ``OUT/track.png`` (unless ``plots`` is off): the site, the track with its
  2-sigma ellipses every second, and the truth when known
  (:mod:`dtrack.plots.trackmap`).

With several movers (``targets="multi"``, or a case folder holding
detections.csv and no dopplers.csv) the back end is
:mod:`dtrack.backend.multi`: ``OUT/tracks.csv`` holds every mover (contract
1.1, ``target`` column), ``OUT/track.csv`` the one judged to be the drone,
and ``summary.json`` why; a capture's front end writes ``OUT/detections.csv``
(every echo) beside ``OUT/dopplers.csv`` in every mode.

``summary.json`` holds ``t0_utc`` (contract 1.1) when the UTC instant of
``t_s = 0`` is known: a capture's earliest ``core:datetime`` (its clock's
zero), or a Doppler-level case's ``site.json`` ``t0_utc``; then track.csv
and track_online.csv end with a ``time_utc`` column.

The outputs are one set (:class:`dtrack.io.outputs.OutputSet`): written
beside OUT and moved in when the run has succeeded, so OUT always holds one
whole run, and the previous run's files that this one does not write are
removed; OUT may not be the case folder.

The tracker itself is :mod:`dtrack.backend.tracker` (a table or any stream
of :class:`~dtrack.types.MeasurementBatch` in, a typed result out); the
scoring against truth.csv is :mod:`dtrack.evaluate.scoring`; the files are
written by :mod:`dtrack.io`.  This module only orchestrates.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dtrack.backend.config import BackendConfig
from dtrack.backend.noise import resolve_noise
from dtrack.errors import ArgumentError, DtrackError, InputError, Interrupted
from dtrack.frontend import FrontendConfig, StreamRecord, process_capture, stream_capture
from dtrack.io.atomic import write_text_atomic
from dtrack.io.capture import read_capture
from dtrack.io.outputs import OutputSet
from dtrack.io.site import read_site, utc_times
from dtrack.io.tables import (TIME_UTC_COLUMN, read_detections, read_dopplers, read_truth, read_truths,
                              write_detections, write_dopplers, write_hypotheses, write_track, write_tracks)
from dtrack.types import DopplerMeasurements

if TYPE_CHECKING:
    from dtrack.backend.tracker import TrackerResult


# The back end (SciPy's optimisers and statistics, GTSAM) and the scoring are
# imported when a run first tracks, not with this module: ``--dopplers-only``
# and ``dtrack frontend`` never need them, and their imports cost more than
# the front end's work on a short capture (docs/roofline.md).
def track_measurements(site, measurements, config):
    """:func:`dtrack.backend.tracker.track_measurements` (imported on first use)."""
    from dtrack.backend.tracker import track_measurements as track
    return track(site, measurements, config)


def truth_metrics(*args, **kwargs):
    """:func:`dtrack.evaluate.scoring.truth_metrics` (imported on first use)."""
    from dtrack.evaluate.scoring import truth_metrics as metrics
    return metrics(*args, **kwargs)


def write_geojson(*args, **kwargs):
    """:func:`dtrack.io.geojson.write_geojson` (imported on first use)."""
    from dtrack.io.geojson import write_geojson as write
    return write(*args, **kwargs)


def capture_recordings(case_dir, site) -> list[Path]:
    """The SigMF recordings (meta files, archives) of a capture folder that exist (empty: no capture)."""
    from dtrack.io.capture import recording_files
    return recording_files(case_dir, site)


def run_frontend_outputs(case_dir, out_dir, frontend_config, *, plots=True, progress=False,
                         protected=()) -> tuple[DopplerMeasurements, dict]:
    """Batch front end on a capture: ``OUT/dopplers.csv`` (smoothed) and spectrogram PNGs.

    Returns
    -------
    measurements : DopplerMeasurements
    info : dict
        Counts per receiver, timing and the files written (for summary.json).
    """
    case_dir, out_dir = _as_path(case_dir, "case_dir"), _as_path(out_dir, "out_dir")
    if not isinstance(frontend_config, FrontendConfig):
        raise ArgumentError(f"frontend_config: expected a FrontendConfig, got {type(frontend_config).__name__}")
    with OutputSet(out_dir, protected=protected, inputs=[case_dir]) as outputs:
        return _frontend_outputs(case_dir, outputs, frontend_config, plots=plots, progress=progress)


def _frontend_outputs(case_dir, outputs: OutputSet, frontend_config, *, plots, progress, detections=None):
    """The batch front end's files; ``detections``, a list, receives its Detections and its result."""
    t0 = time.perf_counter()
    result = process_capture(case_dir, frontend_config, progress=progress)
    elapsed = time.perf_counter() - t0
    write_dopplers(outputs.path("dopplers.csv"), result.measurements)
    every_echo = result.all_detections()
    write_detections(outputs.path("detections.csv"), every_echo)
    written = [str(outputs.final("dopplers.csv")), str(outputs.final("detections.csv"))]
    if detections is not None:
        detections += [every_echo, result]
    if plots:
        from dtrack.plots.spectrogram import write_spectrograms  # matplotlib only when drawing
        written += write_spectrograms(outputs, case_dir, result, frontend_config.window_s)
    info = _frontend_info(result.measurements, result.instants_s, elapsed, written, "smoothed (RTS)")
    info["detections"] = int(len(every_echo))
    return result.measurements, info


def _as_path(value, name) -> Path:
    if isinstance(value, bool) or not isinstance(value, (str, bytes)) and not hasattr(value, "__fspath__"):
        raise ArgumentError(f"{name}: expected a path, got {type(value).__name__}")
    path = Path(os.fsdecode(value))
    if not str(path) or "\0" in str(path):
        raise ArgumentError(f"{name}: not a usable path: {os.fsdecode(value)!r}")
    return path


def _naming(where, run, *args, **kwargs):
    """``run(*args)``, its errors naming ``where`` (the input file) when they name no file."""
    try:
        return run(*args, **kwargs)
    except InputError:
        raise
    except DtrackError as exc:
        if exc.args and isinstance(exc.args[0], str) and not exc.args[0].startswith(str(where)):
            exc.args = (f"{where}: {exc.args[0]}",) + exc.args[1:]
        raise
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as exc:
        if Interrupted.received:
            raise   # Ctrl-C or SIGTERM surfacing through C code, not the data
        # a numeric failure that the back end did not explain (GTSAM's
        # "indeterminant linear system" is a RuntimeError): the data cannot be
        # tracked; say so in one line naming them, not in a traceback
        raise InputError(where, "(data)", f"cannot track these data ({type(exc).__name__}: "
                                          f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})") from exc


def _frontend_info(measurements, instants_s, elapsed_s, written, kind) -> dict:
    duration = float(instants_s[-1] - instants_s[0]) + 0.05 if len(instants_s) else 0.0
    return {"dopplers": int(len(measurements)), "instants": int(len(instants_s)), "kind": kind,
            "elapsed_covers": "front end",
            "per_receiver": {str(r): int(n) for r, n in zip(*np.unique(measurements.receiver,
                                                                       return_counts=True))},
            "elapsed_s": elapsed_s,
            "real_time_factor": duration / elapsed_s if elapsed_s > 0 else None,
            "written": written}


def track_case(case_dir, out_dir, config: BackendConfig = BackendConfig(), *,
               frontend_config=None, source: str = "auto", dopplers_only: bool = False,
               plots: bool = True, progress: bool = False, quiet: bool = True, targets: str = "auto") -> dict:
    """Track a case folder or a capture and write its outputs (module doc).

    Parameters
    ----------
    case_dir : path-like
        Folder holding site.json and either the SigMF recordings of every
        receiver (a capture) or dopplers.csv.
    out_dir : path-like
    config : BackendConfig
    frontend_config : FrontendConfig, optional
        Front-end parameters for a capture (defaults when omitted).  The back
        end's ``window_s`` is set to the front end's (it models what was
        measured); a noise left to "auto" becomes ``capture_noise_hz`` /
        ``capture_noise_model`` (a value given is kept).
    source : {"auto", "capture", "dopplers"}
        ``auto`` runs the front end when the folder holds recordings and reads
        dopplers.csv otherwise.
    dopplers_only : bool
        Stop after the front end (OUT/dopplers.csv and the spectrograms).
    plots : bool
        Write the PNGs: the spectrograms of a capture and track.png.
    progress : bool
        Progress bar on stderr while the front end runs.
    targets : {"auto", "single", "multi"}
        ``multi`` tracks every mover of the detections (``detections.csv``,
        or a capture's front end) with :func:`dtrack.backend.multi.track_detections`
        and writes ``tracks.csv`` beside ``track.csv`` (the drone); ``auto``
        does so for a case folder that holds detections.csv and no dopplers.csv.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    case = _as_path(case_dir, "case_dir")
    out = _as_path(out_dir, "out_dir")
    if not isinstance(config, BackendConfig):
        raise ArgumentError(f"config: expected a BackendConfig, got {type(config).__name__}")
    if frontend_config is not None and not isinstance(frontend_config, FrontendConfig):
        raise ArgumentError(f"frontend_config: expected a FrontendConfig, got {type(frontend_config).__name__}")
    if targets not in ("auto", "single", "multi"):
        raise ArgumentError(f"targets: expected 'auto', 'single' or 'multi', got {targets!r}")
    if source not in ("auto", "capture", "dopplers"):
        raise ArgumentError(f"source: expected 'auto', 'capture' or 'dopplers', got {source!r}")
    if not case.is_dir():
        raise InputError(case, "(folder)", "case folder not found")
    site = read_site(case / "site.json")
    dop_path = case / "dopplers.csv"
    truth_path = case / "truth.csv"
    truth = read_truth(truth_path) if truth_path.exists() else None
    protected = [case / "site.json", dop_path, truth_path]
    protected += [p for p in case.iterdir()] if case.is_dir() else []
    use_capture = source == "capture" or (source == "auto" and bool(capture_recordings(case, site)))
    if dopplers_only and not use_capture:
        raise InputError(case, "(folder)", "--dopplers-only needs a capture (SigMF recordings), "
                         "none found")
    det_path = case / "detections.csv"
    multi = targets == "multi" or (targets == "auto" and not use_capture and det_path.exists()
                                   and not dop_path.exists())
    if multi and not use_capture and not det_path.exists():
        raise InputError(det_path, "(file)", "multi-target tracking needs detections.csv (or a capture)")
    frontend_info = None
    # a noise the user gave wins; "auto" is the front end's for a capture
    config = resolve_noise(config, capture=use_capture)
    with OutputSet(out, protected=protected, inputs=[case]) as outputs:
        if use_capture:
            fe = frontend_config or FrontendConfig()
            # every check of the capture before any work; t_s = 0 is its earliest core:datetime
            t0_utc = read_capture(case).start_datetime
            config = dataclasses.replace(config, window_s=fe.window_s)
            if multi and not dopplers_only:
                found = []
                # the spectrograms after tracking: their echoes coloured by the mover each was assigned to
                measurements, frontend_info = _frontend_outputs(case, outputs, fe, plots=False, progress=progress,
                                                                detections=found)
                summary = _track_multi(case, case, outputs, site, found[0], config, truth, t0_utc, plots,
                                       frontend=found[1])
                if plots:
                    frontend_info["written"] += summary.pop("spectrograms")
                summary["frontend"] = frontend_info
                summary["frontend_config"] = dataclasses.asdict(fe)
                write_summary(outputs.path("summary.json"), summary)
                return summary
            if config.mode == "online" and not dopplers_only:
                result, measurements, frontend_info = _naming(case, _track_stream, case, outputs, site, config, fe,
                                                              plots=plots, progress=progress)
            else:
                measurements, frontend_info = _frontend_outputs(case, outputs, fe, plots=plots, progress=progress)
                if dopplers_only:
                    summary = {"mode": "dopplers-only", "case": str(case), "frontend": frontend_info,
                               "frontend_config": dataclasses.asdict(fe)}
                    write_summary(outputs.path("summary.json"), summary)
                    return summary
                result = _naming(case, track_measurements, site, measurements, config)
        elif multi:
            detections = read_detections(det_path, site.receiver_ids)
            summary = _track_multi(case, det_path, outputs, site, detections, config, truth, site.t0_utc, plots)
            write_summary(outputs.path("summary.json"), summary)
            return summary
        else:
            t0_utc = site.t0_utc
            measurements = read_dopplers(dop_path, site.receiver_ids)
            result = _naming(dop_path, track_measurements, site, measurements, config)
        write_track(outputs.path("track.csv"), _with_utc(result.track, t0_utc))
        summary = run_summary(result, config, case, use_capture)
        if t0_utc is not None:
            summary["t0_utc"] = t0_utc
        if frontend_info is not None:
            summary["frontend"] = frontend_info
            summary["frontend_config"] = dataclasses.asdict(fe)
        if result.online is not None:
            write_track(outputs.path("track_online.csv"), _with_utc(result.causal_track, t0_utc))
            hyps = result.hypotheses_table
            if hyps is not None and len(hyps["t_s"]):
                write_hypotheses(outputs.path("hypotheses.csv"), hyps)
        if truth is not None:
            summary["truth"] = _naming(truth_path, _truth_part, result, site, measurements, truth, config)
        if site.origin is not None:
            write_geojson(outputs.path("track.geojson"), site, result.track, t0_utc=t0_utc,
                          trustworthy=summary["trustworthy"])
            summary["geojson"] = str(out / "track.geojson")
        if plots:
            from dtrack.plots.trackmap import plot_track_map  # matplotlib only when drawing
            plot_track_map(outputs.path("track.png"), site, [result.track], truth,
                           title=_map_title(case, summary))
            summary["track_png"] = str(out / "track.png")
        write_summary(outputs.path("summary.json"), summary)
    return summary


def _track_multi(case: Path, where: Path, outputs: OutputSet, site, detections, config, truth, t0_utc,
                 plots: bool, frontend=None) -> dict:
    """Every mover of ``detections``: OUT/tracks.csv, OUT/track.csv (the drone) and the summary;
    with ``frontend`` (the front end's result of a capture) and ``plots`` also its spectrograms,
    the echoes coloured by mover (their files in ``summary["spectrograms"]``)."""
    from dtrack.backend.multi import MultiConfig, track_detections
    from dtrack.evaluate.multi import score_tracks
    from dtrack.types import Tracks

    result = _naming(where, track_detections, site, detections, config, MultiConfig())
    tracks = result.tracks
    if not len(tracks):
        raise InputError(where, "(data)", "no mover could be tracked in these detections "
                                          "(no birth proposal passed its test)")
    write_tracks(outputs.path("tracks.csv"),
                 Tracks({k: _with_utc(v, t0_utc) for k, v in tracks.tracks.items()}, tracks.primary))
    primary = tracks.tracks[tracks.primary]
    write_track(outputs.path("track.csv"), _with_utc(primary, t0_utc))
    info = result.info
    trusted, why = result.trust(config)
    summary = {"mode": "batch", "targets": "multi", "case": str(case),
               "input": "capture" if where == case else "detections.csv",
               "dimension": primary.dim, "movers": len(tracks), "primary": tracks.primary,
               "primary_reason": info["primary_reason"], "trustworthy": trusted, "why": why,
               "multi": info, "config": dataclasses.asdict(config)}
    if config.mode != "batch":
        summary["note"] = "several movers are tracked in batch (the online multi-target tracker is not built yet)"
    if t0_utc is not None:
        summary["t0_utc"] = t0_utc
    truths_path = case / "truths.csv"
    if truth is not None or truths_path.exists():
        truths = read_truths(truths_path) if truths_path.exists() else {0: truth}
        summary["truth"] = _naming(truths_path if truths_path.exists() else case / "truth.csv",
                                   score_tracks, tracks, truths)
    if plots:
        from dtrack.plots.trackmap import plot_track_map  # matplotlib only when drawing
        ordered = [tracks.tracks[tracks.primary]] + [tracks.tracks[k] for k in tracks.ids if k != tracks.primary]
        plot_track_map(outputs.path("track.png"), site, ordered, truth,
                       title=f"{case.name}, {len(tracks)} movers, drone = target {tracks.primary}")
        summary["track_png"] = str(outputs.final("track.png"))
        if frontend is not None:
            from dtrack.plots.spectrogram import write_spectrograms
            summary["spectrograms"] = write_spectrograms(outputs, case, frontend, config.window_s,
                                                         assignment=(detections, result.owner, tracks))
    return summary


def write_summary(path, summary: dict) -> None:
    """summary.json: strict JSON (a non-finite number is written as null)."""
    write_text_atomic(path, json.dumps(_finite(summary), indent=2, default=json_default, allow_nan=False) + "\n")


def _finite(obj):
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _with_utc(track, t0_utc):
    """The track with a ``time_utc`` column when the UTC of ``t_s = 0`` is known."""
    if t0_utc is None:
        return track
    return dataclasses.replace(track, extra={**track.extra,
                                             TIME_UTC_COLUMN: utc_times(t0_utc, track.t_s, "us")})


def _map_title(case: Path, summary: dict) -> str:
    t = summary.get("truth") or {}
    words = [case.name, f"{summary['mode']}", "trustworthy" if summary["trustworthy"] else "NOT trustworthy"]
    if "p90_m" in t:
        words.append(f"p90 {t['p90_m']:.2f} m")
    if summary.get("t0_utc"):
        words.append(f"t = 0 at {summary['t0_utc']}")
    return ", ".join(words)


def _track_stream(case, outputs, site, config, fe, *, plots, progress):
    """Online tracking of a capture hop by hop: the back end consumes each
    instant as the front end measures it; then OUT/dopplers.csv (causal) and
    the spectrograms.

    Returns
    -------
    result : TrackerResult
    measurements : DopplerMeasurements
        Every causal Doppler the front end produced.
    info : dict
        The front end's part of summary.json.
    """
    batches = []
    t_fe = [0.0]
    record = StreamRecord()   # its detections are detections.csv

    def measured():
        stream = stream_capture(case, fe, progress=progress, record=record)
        while True:
            t0 = time.perf_counter()
            try:
                batch = next(stream)
            except StopIteration:
                return
            finally:
                t_fe[0] += time.perf_counter() - t0
            batches.append(batch)
            if len(batch):
                yield batch
    t_live = time.perf_counter()
    result = track_measurements(site, measured(), config)
    t_live = time.perf_counter() - t_live
    measurements = DopplerMeasurements.from_batches(batches)
    write_dopplers(outputs.path("dopplers.csv"), measurements)
    write_detections(outputs.path("detections.csv"), record.detections)
    written = [str(outputs.final("dopplers.csv")), str(outputs.final("detections.csv"))]
    if plots:
        from dtrack.plots.spectrogram import write_spectrograms  # matplotlib only when drawing
        written += write_spectrograms(outputs, case, record, fe.window_s)
    # a live system's speed: front end and tracker together, wall clock
    info = _frontend_info(measurements, np.array([b.t_s for b in batches]), t_live, written,
                          "causal (Kalman filter)")
    info["elapsed_covers"] = "front end and online tracker together"
    info["waiting_for_front_end_s"] = t_fe[0]
    return result, measurements, info


def _truth_part(result: TrackerResult, site, measurements, truth, config) -> dict:
    """summary.json's truth part: of the Dopplers tracked, per segment when there are several."""
    tracked = result.measurements if result.measurements is not None else measurements
    if not result.segments:
        return truth_metrics(result, site, tracked, truth, config)
    parts = []
    for seg in result.segments:
        m = seg.measurements
        if m is None or m.t_s.min() < truth.t_s.min() or m.t_s.max() > truth.t_s.max():
            parts.append({"note": "truth.csv does not cover this segment: not compared"})
        else:
            parts.append(truth_metrics(seg, site, m, truth, config))
    return {"note": f"{len(parts)} track segments, each scored on its own", "segments": parts}


def run_summary(result: TrackerResult, config: BackendConfig, case: Path, use_capture: bool) -> dict:
    """summary.json of a tracker run, before the front end's and the truth's parts."""
    problem = result.problem
    trusted, why = result.trust(config)
    summary = {
        "mode": config.mode,
        "case": str(case),
        "input": "capture" if use_capture else "dopplers.csv",
        "dimension": problem.dim,
        "states": result.n_states,
        "measurements": result.n_measurements,
        "step_s": problem.grid.step_s,
        "config": dataclasses.asdict(config),
        "timings_s": result.timings_s,
        "initialiser": result.init.to_dict(),
        "final_cost": result.solution.cost,
        "final_test": result.test.to_dict(),
        "trustworthy": trusted,
        "why": why,
        "iterations": result.solution.iterations,
        "rejected_outliers": result.rejected,
        # receivers and segments left out, each with its reason
        "warnings": result.warnings,
    }
    if result.clock is not None:
        # contract 1.1: clock_offsets_s; offsets the data do not determine are named, not guessed
        summary.update(result.clock.summary())
    if result.segments:
        summary["segments"] = [{"t_first_s": float(r.track.t_s[0]), "t_last_s": float(r.track.t_s[-1]),
                                "states": r.problem.n_states, "final_cost": r.solution.cost,
                                "trustworthy": bool(r.test.passed)} for r in result.segments]
    online = result.online
    if online is not None:
        # row 0 is the start-up's estimate; its latency is the start-up processing
        lat = online.latency_ms[1:]
        summary["online"] = {
            "startup_s": online.startup_s, "first_causal_s": online.first_causal_s,
            "startup_processing_ms": float(online.latency_ms[0]),
            "steps": int(len(lat)), "rebuilds": online.rebuilds,
            "latency_ms": {"p50": float(np.percentile(lat, 50)) if len(lat) else None,
                           "p99": float(np.percentile(lat, 99)) if len(lat) else None,
                           "max": float(lat.max()) if len(lat) else None},
        }
    return summary


def json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def human_summary(summary: dict) -> str:
    """A few lines for stdout."""
    if summary.get("targets") == "multi":
        lines = [f"{summary['movers']} movers tracked (batch); drone = target {summary['primary']}: "
                 f"{summary['primary_reason']}",
                 "trustworthy" if summary["trustworthy"] else "NOT trustworthy: " + "; ".join(summary["why"])]
        p = (summary.get("truth") or {}).get("primary") or {}
        if p.get("p90_m") is not None:
            lines.append(f"drone p90 {p['p90_m']:.2f} m; followed another mover for {p['captured_s']:.2f} s at most")
        return "\n".join(lines)
    if summary["mode"] == "dopplers-only":
        fe = summary["frontend"]
        return (f"front end: {fe['dopplers']} Dopplers over {fe['instants']} instants "
                f"({', '.join(f'{k} {v}' for k, v in fe['per_receiver'].items())}), "
                f"{fe['elapsed_s']:.1f} s")
    lines = [f"mode {summary['mode']}, {summary['dimension']}-D, {summary['states']} states, "
             f"{summary['measurements']} Dopplers, {summary['timings_s']['total']:.2f} s",
             f"final cost {summary['final_cost']:.1f}: chi-square "
             f"{summary['final_test']['statistic']:.0f} vs {summary['final_test']['threshold']:.0f} "
             f"-> {'trustworthy' if summary['trustworthy'] else 'NOT trustworthy'}"]
    if not summary["trustworthy"]:
        lines.append("why: " + "; ".join(summary.get("why") or ["(no reason recorded)"]))
    if "frontend" in summary:
        fe = summary["frontend"]
        rt = fe["real_time_factor"]
        lines.insert(0, f"front end: {fe['dopplers']} {fe['kind']} Dopplers over {fe['instants']} instants; "
                        f"{fe['elapsed_covers']}: {fe['elapsed_s']:.1f} s ({rt:.1f}x real time)"
                        if rt else "front end: no instants")
    if "online" in summary:
        o = summary["online"]
        lat = o["latency_ms"]
        latency = (f"latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms" if lat.get("p50") is not None
                   else "no step after the start-up (the data are shorter than it)")
        lines.append(f"online: start-up {o['startup_s']:.2f} s, {o['steps']} causal steps, {latency}, "
                     f"{len(o['rebuilds'])} rebuilds/switches")
    if "clock_offsets_s" in summary:
        sig = summary.get("clock_offset_sigmas_s", {})
        lines.append("clock offsets: " + (", ".join(
            f"{k} {1e3 * v:+.1f} ms" + (f" (sigma {1e3 * sig[k]:.1f} ms)" if k in sig else "")
            for k, v in summary["clock_offsets_s"].items()) or "none observable"))
        for k, why in summary.get("clock_offsets_unobservable", {}).items():
            lines.append(f"clock offset of {k} not observable: {why}")
    for w in summary.get("warnings", []):
        lines.append(f"warning: left out {w['left_out']}: {w['reason']}")
    t = summary.get("truth")
    if t and "p90_m" in t:
        lines.append(f"error p50 {t['p50_m']:.2f} m p90 {t['p90_m']:.2f} m max {t['max_m']:.2f} m; "
                     f"bound p90 {t['bound_p90_m']:.2f} m (ratio {t['ratio_p90_to_bound']:.2f}); "
                     f"NEES mean {t['nees_mean']:.2f}")
        if "online" in t:
            lines.append(f"online causal p90 {t['online']['causal_p90_m']:.2f} m vs filtering bound "
                         f"{t['online']['filtering_bound_p90_m']:.2f} m "
                         f"(ratio {t['online']['ratio_p90_to_filtering_bound']:.2f})")
    return "\n".join(lines)
