"""The online tracker of a live session, in its own process.

Where it sits: the session (:mod:`dtrack.live.session`) sends each instant's
:class:`~dtrack.types.MeasurementBatch` (non-empty ones, as ``dtrack track``
does) to a child process running :class:`~dtrack.backend.online.OnlineTracker`
and gets back each causal estimate as it is emitted.  A process, not a
thread: the start-up solve and the smoother's updates hold the GIL for
hundreds of milliseconds, which would stall the readers and the front end.

At the end the child runs the tracker exactly as ``dtrack track`` runs it on
a capture (:func:`dtrack.backend.tracker.track_measurements` over the same
batches, the same configuration) and writes ``track.csv``,
``track_online.csv``, ``summary.json`` (and ``track.geojson``) with the
pipeline's writers, so the live outputs are those of a replay of the
recorded session.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import queue
import time
import traceback
from collections import deque
from pathlib import Path

import numpy as np

from dtrack.backend.config import BackendConfig
from dtrack.backend.noise import resolve_noise
from dtrack.frontend.config import FrontendConfig


def tracker_config(backend: BackendConfig, frontend: FrontendConfig) -> BackendConfig:
    """The back end's configuration for a capture, as :func:`dtrack.pipeline.track_case` makes it."""
    config = resolve_noise(backend, capture=True)
    return dataclasses.replace(config, window_s=frontend.window_s)


def _status(tracker) -> dict:
    """What the page says of the tracker: start-up, live hypotheses, recoveries."""
    return {"started": tracker.init is not None, "hypotheses": tracker.n_hypotheses,
            "rebuilds": len(tracker.rebuilds), "startup_s": tracker.config.startup_s}


def _worker(site_json: str, config: dict, in_q, out_q):
    from dtrack.backend.online import OnlineTracker
    from dtrack.backend.noise import resolve_noise as _resolve
    from dtrack.backend.graph import check_observable
    from dtrack.io.site import read_site
    from dtrack.types import MeasurementBatch

    site = read_site(site_json)
    cfg = BackendConfig(**config)
    online_cfg = _resolve(cfg.validate(), capture=False)
    batches = []
    tracker = None
    failed = None
    n_out = 0
    current = {}  # the batch being pushed: its stamp and start time
    # stamps and arrivals of the batches pushed and not emitted yet, in order: a
    # start-up solved in slices emits the instants that waited for it later
    arrivals: deque = deque()

    def arrival_of(t_s: float):
        """Stamp and arrival of the batch whose instant is ``t_s`` (on the grid: within half a step)."""
        tol = tracker.grid.step_s / 2 if tracker.grid is not None else 1e-6
        while len(arrivals) > 1 and arrivals[0][0] < t_s - tol:
            arrivals.popleft()
        return arrivals[0] if arrivals else (current.get("t_s"), 0)

    def send_emitted():
        # called by the tracker as soon as it emits, before its background work
        nonlocal n_out
        e = tracker.emitted
        while n_out < tracker.n_emitted:
            batch_t_s, arrival_ns = arrival_of(float(e["t_s"][n_out]))
            out_q.put(("emit", {"t_s": e["t_s"][n_out], "p": np.asarray(e["p"][n_out]).tolist(),
                                "v": np.asarray(e["v"][n_out]).tolist(),
                                "cov": np.asarray(e["cov"][n_out]).tolist(),
                                "batch_t_s": batch_t_s, "arrival_ns": arrival_ns,
                                "step_ms": (time.perf_counter() - current["t0"]) * 1e3, **_status(tracker)}))
            n_out += 1

    def fail(exc):
        nonlocal failed
        failed = f"{type(exc).__name__}: {exc}"
        out_q.put(("error", failed))

    try:
        check_observable(site)
        tracker = OnlineTracker(site, online_cfg, on_emit=send_emitted)
    except Exception as exc:  # noqa: BLE001 - reported on the page; the session records on
        failed = f"{type(exc).__name__}: {exc}"
        out_q.put(("error", failed))
    while True:
        busy = tracker is not None and not failed and tracker.pending
        try:
            # while a start-up solved in slices (or what waited for it) is pending,
            # the time between batches goes to it
            msg = in_q.get_nowait() if busy else in_q.get()
        except queue.Empty:
            current["t0"] = time.perf_counter()
            try:
                tracker.catch_up()
            except Exception as exc:  # noqa: BLE001 - a failed start-up: keep buffering
                fail(exc)
                continue
            send_emitted()
            continue
        kind = msg[0]
        if kind == "batch":
            _, t_s, rx, f, snr, arrival_ns = msg
            batch = MeasurementBatch(t_s, list(rx), np.asarray(f, float), np.asarray(snr, float))
            batches.append(batch)
            if tracker is None or failed:
                continue
            current.update(t_s=t_s, t0=time.perf_counter())
            arrivals.append((t_s, arrival_ns))
            try:
                tracker.push(batch)
            except Exception as exc:  # noqa: BLE001 - e.g. an unobservable start-up: keep buffering
                fail(exc)
                continue
            send_emitted()  # the start-up's first estimate (emitted inside the start-up)
            if n_out == 0:
                out_q.put(("status", {"batch_t_s": t_s, **_status(tracker)}))
        elif kind == "finish":
            _, out_dir, case_dir = msg
            try:
                out_q.put(("final", _final_outputs(site, cfg, batches, Path(out_dir), case_dir)))
            except Exception as exc:  # noqa: BLE001
                out_q.put(("final", {"error": f"{type(exc).__name__}: {exc}",
                                     "traceback": traceback.format_exc()}))
            return
        elif kind == "stop":
            return


def _final_outputs(site, config, batches, out: Path, case_dir) -> dict:
    """track.csv, track_online.csv, summary.json (and geojson) as ``dtrack track`` writes them."""
    from dtrack.backend.tracker import track_measurements
    from dtrack.io.geojson import write_geojson
    from dtrack.io.outputs import OutputSet
    from dtrack.io.tables import write_track
    from dtrack.pipeline import json_default, run_summary
    from dtrack.io.atomic import write_text_atomic

    measured = [b for b in batches if len(b)]
    if not measured:
        return {"trustworthy": False, "why": ["no Doppler measurements"]}
    result = track_measurements(site, iter(measured), config)
    summary = run_summary(result, config, Path(case_dir), True)
    # one set, as dtrack track writes it: a failure or a kill part-way leaves none of it in OUT
    with OutputSet(out) as outputs:
        write_track(outputs.path("track.csv"), result.track)
        if result.online is not None:
            write_track(outputs.path("track_online.csv"), result.causal_track)
        if site.origin is not None:
            write_geojson(outputs.path("track.geojson"), site, result.track)
        write_text_atomic(outputs.path("summary.json"),
                          json.dumps(summary, indent=2, default=json_default) + "\n")
    return json.loads(json.dumps(summary, default=json_default))


class TrackerProcess:
    """Handle on the tracker's child process (spawned: no fork of a threaded parent).

    Parameters
    ----------
    site_json : path-like
        The site the tracker uses.
    config : BackendConfig
        As made by :func:`tracker_config`.
    """

    def __init__(self, site_json, config: BackendConfig):
        ctx = mp.get_context("spawn")
        self.in_q = ctx.Queue()
        self.out_q = ctx.Queue()
        self.proc = ctx.Process(target=_worker, args=(str(site_json), dataclasses.asdict(config),
                                                      self.in_q, self.out_q),
                                daemon=True, name="dtrack-live-tracker")
        self.proc.start()
        self.sent = 0

    def push(self, batch, arrival_ns: int):
        self.in_q.put(("batch", float(batch.t_s), list(batch.receiver), np.asarray(batch.doppler_hz).tolist(),
                       np.asarray(batch.snr_db).tolist(), int(arrival_ns)))
        self.sent += 1

    def poll(self):
        """Messages the tracker sent so far (``(kind, payload)``), without waiting."""
        out = []
        while True:
            try:
                out.append(self.out_q.get_nowait())
            except queue.Empty:
                return out

    def finish(self, out_dir, case_dir, timeout_s: float = 600.0):
        """Final outputs; returns ``(messages before the final, final summary)``."""
        self.in_q.put(("finish", str(out_dir), str(case_dir)))
        pending = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                kind, payload = self.out_q.get(timeout=0.5)
            except queue.Empty:
                if not self.proc.is_alive():
                    break
                continue
            if kind == "final":
                self.proc.join(5)
                return pending, payload
            pending.append((kind, payload))
        self.close()
        return pending, {"error": "the tracker process did not finish"}

    def close(self):
        if self.proc.is_alive():
            self.in_q.put(("stop",))
            self.proc.join(2)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(2)
