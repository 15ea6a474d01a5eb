"""A live session: network IQ in, Dopplers and a track out as samples arrive, all recorded.

Where it sits: behind ``dtrack live`` (:mod:`dtrack.commands.live`).  Per
receiver a :class:`~dtrack.live.sources.ReceiverInput` (reader threads,
bounded queue), a :class:`~dtrack.live.recording.LiveRecording` that the
ordinary :class:`~dtrack.frontend.stream.ReceiverFrontend` reads as it reads
a file, and a :class:`~dtrack.live.recording.SegmentRecorder`; one loop
thread runs the front ends instant by instant on the capture's hop grid and
sends each instant's batch to the tracker process
(:mod:`dtrack.live.tracking`); the page's events go to a
:class:`~dtrack.live.state.PageState`.

The session folder::

    SESSION/capture/   site.json + rxN.sigmf-meta/-data: a capture in the shared format
    SESSION/out/       dopplers.csv (causal), track.csv, track_online.csv, summary.json,
                       live.json (what happened: drops, stalls, rejoins, timing),
                       waterfall_<rx>.u8 (the page's waterfall rows, for --replay)

so ``dtrack track SESSION/capture --out X`` replays it: the same samples in the
same places (a gap wherever samples were lost), hence the same Dopplers and
the same track.

Time: the capture clock starts at the first sample of the first receiver to
deliver (its ``core:datetime``); a receiver joining later starts on a later
instant of the same hop grid (its samples before that are dropped), as the
reader would place it.  A receiver that stops delivering while the others
go on holds the instant up for at most ``stall_s``; then it is *dropped*: its
timeline runs on as a gap (its front end measures nothing, its tracker
coasts) and the track goes on with the others.  When its samples come back
they are placed (by tags, count or wall clock: :mod:`dtrack.live.sources`)
after the gap and it *rejoins*.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dtrack.backend.config import BackendConfig
from dtrack.frontend.config import FrontendConfig
from dtrack.frontend.stream import ReceiverFrontend
from dtrack.io.atomic import write_text_atomic
from dtrack.io.capture import parse_utc_datetime
from dtrack.io.site import Site, write_site
from dtrack.io.tables import write_dopplers
from dtrack.live.recording import LiveRecording, SegmentRecorder, utc_string
from dtrack.live.sources import ReceiverInput, SourceConfig
from dtrack.live.state import PageState, waterfall_row
from dtrack.live.tracking import TrackerProcess, tracker_config
from dtrack.types import DopplerMeasurements, MeasurementBatch


def page_site(site: Site) -> dict:
    """What the page draws of a site."""
    return {"receivers": [{"id": r.id, "position_m": [float(x) for x in r.position_m],
                           "illuminator": r.illuminator} for r in site.receivers],
            "illuminators": [{"id": i.id, "position_m": [float(x) for x in i.position_m],
                              "carrier_hz": i.carrier_hz} for i in site.illuminators.values()],
            "target_altitude_m": site.target_altitude_m}


@dataclass
class _Receiver:
    """One receiver's live machinery and what the status says of it."""

    source: SourceConfig
    input: ReceiverInput
    carrier_hz: float
    rec: LiveRecording | None = None
    recorder: SegmentRecorder | None = None
    frontend: ReceiverFrontend | None = None
    in_pos0: int = 0                 # input frame of timeline sample 0
    k_join: int = 0                  # its first instant (its front end's k_first)
    state: str = "waiting"           # waiting (no samples yet), ok, dropped, ended
    events: list = field(default_factory=list)
    waiting_since: float = 0.0
    last_snr_db: float = float("nan")
    last_doppler_hz: float = float("nan")
    waterfall: object = None
    measured: int = 0
    gap_instants: int = 0

    @property
    def id(self) -> str:
        return self.source.receiver_id


class LiveSession:
    """Run the front end and the tracker on live streams; record everything (module doc).

    Parameters
    ----------
    site : Site
    sources : list of SourceConfig
        One per receiver to listen to (a subset of the site's receivers).
    session_dir : path-like
    frontend : FrontendConfig
    backend : BackendConfig
    page : PageState, optional
    stall_s : float
        How long a receiver without samples may hold an instant up before it is dropped.
    max_queue_s : float
        Per receiver, samples queued at most (beyond: dropped and counted).
    """

    def __init__(self, site: Site, sources, session_dir, frontend: FrontendConfig = FrontendConfig(),
                 backend: BackendConfig = BackendConfig(), page: PageState | None = None,
                 stall_s: float = 1.0, max_queue_s: float = 2.0):
        self.site = site
        # one hop per read: a batch of hops would hold each instant back until
        # the later hops' samples arrive (the Dopplers are the same either way)
        self.fe = dataclasses.replace(frontend, batch_hops=1)
        self.backend = tracker_config(backend, frontend)
        self.dir = Path(session_dir)
        self.capture_dir = self.dir / "capture"
        self.out_dir = self.dir / "out"
        self.page = page or PageState(page_site(site))
        self.stall_s = float(stall_s)
        self._wake = threading.Event()
        known = {r.id: r for r in site.receivers}
        self.rx: list[_Receiver] = []
        for src in sources:
            r = known[src.receiver_id]
            inp = ReceiverInput(src, max_queue_s=max_queue_s, notify=self._wake.set)
            self.rx.append(_Receiver(src, inp, site.illuminator_of(r).carrier_hz))
        self.t0 = None               # (whole datetime, fraction, ns) of the capture clock's origin
        self.k = None                # next instant to measure
        self.batches: list[MeasurementBatch] = []
        self.track_points = 0
        self.tracker_status: dict = {}
        self.tracker_error = None
        self.latencies_s: list = []
        self.fe_busy_s = 0.0
        self.fe_instants = 0
        self.started_wall = None
        self._stop = threading.Event()
        self._thread = None
        self.error = None
        self.final = None

    # ------------------------------------------------------------ lifecycle

    def start(self):
        self.capture_dir.mkdir(parents=True, exist_ok=True)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._write_site([r.id for r in self.rx])
        self.tracker = TrackerProcess(self.capture_dir / "site.json", self.backend)
        for r in self.rx:
            r.input.start()
        self.started_wall = time.time()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="live-frontend")
        self._thread.start()
        return self

    def stop(self) -> dict:
        """Stop listening, measure what was recorded, write the outputs; returns summary.json's content."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
        for r in self.rx:
            r.input.stop()
        self._drain_tracker()
        with_data = [r for r in self.rx if r.recorder is not None and r.recorder.n_written]
        for r in self.rx:
            if r.recorder is not None:
                r.recorder.close()
            if r.waterfall is not None:
                r.waterfall.close()
        if with_data:
            self._write_site([r.id for r in with_data])
        # else no receiver sent a sample: the site.json of the start stays, and the
        # outputs say that nothing was measured (a silent session is not an error)
        measurements = DopplerMeasurements.from_batches(self.batches)
        if len(measurements.t_s):
            write_dopplers(self.out_dir / "dopplers.csv", measurements)
        pending, final = self.tracker.finish(self.out_dir, self.capture_dir)
        self._handle_tracker(pending)
        self.tracker.close()
        self.final = final
        write_text_atomic(self.out_dir / "live.json", json.dumps(self.report(), indent=2, default=str) + "\n")
        self.page.finish(final if isinstance(final, dict) else {})
        return final

    def _write_site(self, ids):
        rxs = tuple(dataclasses.replace(r, recording=r.id) for r in self.site.receivers if r.id in ids)
        used = {r.illuminator for r in rxs}
        site = dataclasses.replace(self.site, receivers=rxs,
                                   illuminators={k: v for k, v in self.site.illuminators.items() if k in used})
        write_site(self.capture_dir / "site.json", site)

    # ------------------------------------------------------------ the loop

    def _loop(self):
        from threadpoolctl import threadpool_limits
        try:
            # one BLAS thread: many tiny solves with threaded BLAS are 5x slower (docs/frontend.md)
            with threadpool_limits(limits=1):
                self._run_loop()
        except Exception as exc:  # noqa: BLE001 - reported; the recording so far stays valid
            import traceback
            self.error = f"{type(exc).__name__}: {exc}"
            self.page.set_status({"error": self.error, "traceback": traceback.format_exc()})

    def _run_loop(self):
        while not self._stop.is_set():
            if not self._step():
                self._wake.wait(0.02)
                self._wake.clear()
            self._poll_tracker()
        self._final_instants()

    def _join(self, r: _Receiver, chunk) -> bool:
        """A receiver's first samples: its timeline, recording and front end."""
        fs = r.input.fs
        ns = r.input.start_ns + int(round(chunk.pos / fs * 1e9))
        skip = 0
        if self.t0 is not None:
            # start no earlier than the capture clock's origin, nor than the next instant
            t_min = self.t0[2] + int(round(((self.k or 0) * self.fe.hop_s) * 1e9))
            if ns < t_min:
                skip = int(math.ceil((t_min - ns) * fs / 1e9))
        if skip >= len(chunk.frames):
            r.input.stats.dropped_frames += len(chunk.frames)
            return False
        in_pos0 = chunk.pos + skip
        ns = r.input.start_ns + int(round(in_pos0 / fs * 1e9))
        dt = utc_string(ns)
        whole, frac = parse_utc_datetime(dt)
        if self.t0 is None:
            self.t0 = (whole, frac, ns)
        start_s = ((whole - self.t0[0]).total_seconds() + frac) - (0.0 + self.t0[1])
        base = self.capture_dir / r.id
        r.rec = LiveRecording(r.id, fs, r.source.datatype, ns, str(base.with_suffix(".sigmf-meta")))
        r.rec.datetime = dt
        r.rec.start_s = start_s
        r.recorder = SegmentRecorder(base, r.source.datatype, fs, r.carrier_hz, ns)
        r.in_pos0 = in_pos0
        r.k_join = int(math.ceil(start_s / self.fe.hop_s - 1e-9))
        r.state = "ok"
        r.events.append({"wall": time.time(), "event": "joined", "t_s": start_s})
        self._append(r, chunk.pos + skip, chunk.frames[skip:], chunk.arrival_ns)
        return True

    def _drop(self, r: _Receiver):
        r.state = "dropped"
        r.events.append({"wall": time.time(), "event": "dropped",
                         "t_s": r.rec.start_s + r.rec.end / r.rec.sample_rate_hz,
                         "why": f"no samples for {self.stall_s:g} s"})
        r.waiting_since = 0.0

    def _start_frontend(self, r: _Receiver):
        r.frontend = ReceiverFrontend(r.rec, self.fe)
        if self.k is None:
            self.k = r.frontend.k_first
        if r.frontend.k_first < self.k:       # cannot happen: _join starts it at or after self.k
            raise RuntimeError(f"{r.id}: front end starts at instant {r.frontend.k_first} < {self.k}")
        axis = r.frontend.doppler[r.frontend.span]
        self.page.set_axis(r.id, axis)
        r.waterfall = open(self.out_dir / f"waterfall_{r.id}.u8", "wb")
        write_text_atomic(self.out_dir / f"waterfall_{r.id}.json", json.dumps(
            {"doppler_hz": [float(x) for x in axis], "hop_s": self.fe.hop_s, "window_s": self.fe.window_s,
             "first_k": r.frontend.k_first, "dtype": "float32"}) + "\n")

    def _unjoin(self, r: _Receiver):
        """A receiver that went silent before its first instant: forget it (it may join again)."""
        r.recorder.close()
        for suffix in (".sigmf-data", ".sigmf-meta"):
            r.recorder.base.with_suffix(suffix).unlink(missing_ok=True)
        r.rec = r.recorder = None
        r.state = "waiting"
        r.waiting_since = 0.0
        r.events.append({"wall": time.time(), "event": "silent before its first instant"})

    def _append(self, r: _Receiver, in_pos, frames, arrival_ns):
        pos, words = r.rec.append(in_pos - r.in_pos0, frames, arrival_ns)
        r.recorder.write(pos, words)

    def _pull(self, r: _Receiver, need: int) -> bool:
        """Move queued chunks into the receiver's timeline until it reaches ``need``."""
        while r.rec.end < need:
            c = r.input.pop()
            if c is None:
                return False
            if c.end - r.in_pos0 <= r.rec.end:      # wholly late (inside a gap already given up)
                r.rec.trimmed_samples += len(c.frames)
                continue
            was_dropped = r.state == "dropped"
            self._append(r, c.pos, c.frames, c.arrival_ns)
            if was_dropped:
                r.state = "ok"
                r.events.append({"wall": time.time(), "event": "rejoined",
                                 "t_s": r.rec.start_s + r.rec.end / r.rec.sample_rate_hz})
        return True

    def _need(self, f: ReceiverFrontend) -> int:
        return f.samples_needed(self.k if self.k is not None else f.k_first)

    def _step(self) -> bool:
        """Measure the next instant if every receiver can; returns True when one was measured."""
        for r in self.rx:                       # receivers not started yet
            # every queued chunk wholly before the next instant is dropped here, not one a
            # step: a receiver that queued older samples than the session's instant would
            # otherwise fall further behind at each step and never join
            while r.rec is None and (c := r.input.pop()) is not None:
                self._join(r, c)
            if r.rec is not None and r.frontend is None:
                need = int(self.fe.hop_s * r.rec.sample_rate_hz) + self.fe.eca_taps
                self._pull(r, need)
                if r.rec.end >= need:
                    self._start_frontend(r)
        if self.k is None:
            return False
        k = self.k
        active = [r for r in self.rx if r.frontend is not None and r.frontend.has_instant(k)]
        now = time.monotonic()
        now_ns = time.time_ns()
        ready, lagging, blocked = [], [], []
        for r in active:
            if self._pull(r, self._need(r.frontend)) or r.rec.end >= self._need(r.frontend):
                r.waiting_since = 0.0
                ready.append(r)
            elif r.state == "dropped":
                lagging.append(r)
            else:
                blocked.append(r)
        # a receiver that joined but has too few samples for its front end yet holds its first instant up
        blocked += [r for r in self.rx if r.rec is not None and r.frontend is None and k >= r.k_join]
        live = [r for r in ready if r.state != "dropped"] or ready
        if blocked and live:
            for r in blocked:
                if not r.waiting_since:
                    r.waiting_since = now
                silent_s = (now_ns - r.input.stats.last_arrival_ns) / 1e9
                # dropped when nothing arrives while the others go on (late but arriving: waited for)
                if now - r.waiting_since > self.stall_s and silent_s > self.stall_s:
                    if r.frontend is None:
                        self._unjoin(r)
                    else:
                        self._drop(r)
                        lagging.append(r)
        if any(r.state != "dropped" for r in blocked) or not live:
            # every receiver waits (real time) or is dropped: nothing to measure yet
            if blocked:
                self._publish_status()
            return False
        for r in lagging:                        # dropped ones run on as gaps, at the others' pace
            r.rec.extend_gap(self._need(r.frontend))
        self._measure(k, active)
        self.k = k + 1
        return True

    def _measure(self, k, active):
        t0 = time.perf_counter()
        results = [(r, r.frontend.process(k)) for r in active]
        self.fe_busy_s += time.perf_counter() - t0
        self.fe_instants += 1
        t = k * self.fe.hop_s + self.fe.window_s / 2
        sel = [(r, res.step) for r, res in results if np.isfinite(res.step.filtered_hz)]
        batch = MeasurementBatch(float(t), [r.id for r, _ in sel],
                                 np.array([s.filtered_hz for _, s in sel], dtype=float),
                                 np.array([s.snr_db for _, s in sel], dtype=float))
        self.batches.append(batch)
        arrival = max((r.rec.arrival_ns(r.frontend.next_sample) for r, res in results if not res.gap),
                      default=0)
        if len(batch):
            self.tracker.push(batch, arrival)
        frame = {"t_s": t, "k": k, "rx": {}}
        for r, res in results:
            r.frontend and r.rec.release(r.frontend.next_sample)
            if res.gap:
                r.gap_instants += 1
            f = res.step.filtered_hz
            if np.isfinite(f):
                r.measured += 1
                r.last_snr_db, r.last_doppler_hz = float(res.step.snr_db), float(f)
            row = waterfall_row(res.power_db)
            if r.waterfall is not None:
                r.waterfall.write(np.asarray(res.power_db, np.float32).tobytes())
            frame["rx"][r.id] = {"row": row, "gap": bool(res.gap), "state": r.state,
                                 "det": [[round(float(d), 3), round(float(s), 2)]
                                         for d, s in zip(res.doppler_hz, res.snr_db)],
                                 "track_hz": float(f) if np.isfinite(f) else None,
                                 "snr_db": float(res.step.snr_db) if np.isfinite(res.step.snr_db) else None}
        self.page.add_frame(frame)
        if k % 2 == 0:
            self._publish_status()

    def _final_instants(self):
        """After the stop: the instants the recorded samples still cover, as a replay measures them."""
        if self.k is None:
            return
        ends = {}
        for r in self.rx:
            f = r.frontend
            if f is None:
                continue
            n = r.recorder.end
            n_windows = (n - f.s0 - f.W * f.L) // (f.H * f.L) + 1
            f.k_last = f.k_first + n_windows - 1
            ends[r.id] = f.k_last
        k = self.k
        while ends and k <= max(ends.values()):
            active = [r for r in self.rx if r.frontend is not None and r.frontend.has_instant(k)]
            for r in active:
                need = self._need(r.frontend)
                self._pull(r, need)
                if r.rec.end < need:
                    r.rec.extend_gap(need)
            if active:
                self._measure(k, active)
            k += 1
        self.k = k

    # ------------------------------------------------------------ tracker and status

    def _poll_tracker(self):
        self._handle_tracker(self.tracker.poll())

    def _drain_tracker(self):
        time.sleep(0.05)
        self._poll_tracker()

    def _handle_tracker(self, messages):
        for kind, payload in messages:
            if kind == "emit":
                self.track_points += 1
                self.tracker_status = {k: payload[k] for k in ("started", "hypotheses", "rebuilds", "startup_s")}
                arrival = payload.get("arrival_ns") or 0
                point = {"t_s": payload["t_s"], "p": payload["p"], "v": payload["v"], "cov": payload["cov"],
                         "target": 0, "arrival_unix": arrival / 1e9 if arrival else None,
                         "emitted_unix": time.time(), "step_ms": payload.get("step_ms"),
                         "batch_t_s": payload.get("batch_t_s")}
                if arrival:
                    self.latencies_s.append(point["emitted_unix"] - arrival / 1e9)
                    del self.latencies_s[:-5000]
                self.page.add_track(point)
            elif kind == "status":
                self.tracker_status = {k: payload[k] for k in ("started", "hypotheses", "rebuilds", "startup_s")}
            elif kind == "error":
                self.tracker_error = payload

    def trust(self) -> tuple[bool, list]:
        """Whether the page may stand behind the live track, and why not."""
        why = []
        st = self.tracker_status
        if self.tracker_error:
            why.append(f"tracker: {self.tracker_error}")
        if not st.get("started"):
            why.append(f"start-up: buffering {self.backend.startup_s:g} s of Dopplers")
        elif st.get("hypotheses", 0) > 1:
            why.append(f"ambiguous start: {st['hypotheses']} hypotheses alive")
        if st.get("rebuilds"):
            why.append(f"{st['rebuilds']} smoother recoveries")
        dropped = [r.id for r in self.rx if r.state == "dropped"]
        if dropped:
            why.append(f"receiver{'s' if len(dropped) > 1 else ''} {', '.join(dropped)} dropped: "
                       f"track from {len(self.rx) - len(dropped)}")
        waiting = [r.id for r in self.rx if r.state == "waiting"]
        if waiting:
            why.append(f"no samples yet from {', '.join(waiting)}")
        return not why, why

    def _publish_status(self):
        ok, why = self.trust()
        lat = np.array(self.latencies_s[-400:])
        audio = self.k * self.fe.hop_s if self.k is not None else 0.0
        self.page.set_status({
            "t_s": (self.k - 1) * self.fe.hop_s + self.fe.window_s / 2 if self.k else None,
            "receivers": [self._rx_status(r) for r in self.rx],
            "trustworthy": ok, "why": why,
            "latency_p50_s": float(np.percentile(lat, 50)) if len(lat) else None,
            "latency_p99_s": float(np.percentile(lat, 99)) if len(lat) else None,
            "frontend_real_time": (self.fe_instants * self.fe.hop_s / self.fe_busy_s) if self.fe_busy_s else None,
            "track_points": self.track_points, "tracker": self.tracker_status, "error": self.error,
            "capture_s": audio, "t0_utc": utc_string(self.t0[2]) if self.t0 else None})

    def _rx_status(self, r: _Receiver) -> dict:
        s = r.input.stats
        return {"id": r.id, "state": r.state, "snr_db": None if math.isnan(r.last_snr_db) else r.last_snr_db,
                "doppler_hz": None if math.isnan(r.last_doppler_hz) else r.last_doppler_hz,
                "connected": s.connected, "dropped_samples": s.dropped_frames,
                "lost_samples": r.rec.lost_samples if r.rec else 0,
                "trimmed_samples": r.rec.trimmed_samples if r.rec else 0,
                "queued_s": r.input.queued_frames / r.input.fs, "errors": s.errors[-3:],
                "events": r.events[-5:]}

    def report(self) -> dict:
        """live.json: sources, what happened to each receiver, timing."""
        lat = np.array(self.latencies_s)
        return {"sources": [r.source.describe() for r in self.rx],
                "capture_t0_utc": utc_string(self.t0[2]) if self.t0 else None,
                "instants": self.fe_instants, "track_points": self.track_points,
                "frontend_busy_s": self.fe_busy_s,
                "frontend_real_time": (self.fe_instants * self.fe.hop_s / self.fe_busy_s) if self.fe_busy_s else None,
                "latency_s": {"p50": float(np.percentile(lat, 50)) if len(lat) else None,
                              "p99": float(np.percentile(lat, 99)) if len(lat) else None},
                "receivers": {r.id: {**self._rx_status(r), "events": r.events, "measured": r.measured,
                                     "gap_instants": r.gap_instants,
                                     "segments": len(r.recorder.segments) if r.recorder else 0}
                              for r in self.rx},
                "error": self.error, "tracker_error": self.tracker_error}
