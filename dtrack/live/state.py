"""What the web page shows, as a log of events the server pushes to every page.

Where it sits: the live session (:mod:`dtrack.live.session`) or a replay
(:mod:`dtrack.live.replay`) writes here; the server (:mod:`dtrack.live.server`)
reads it for each connected page.  Thread-safe, and bounded: the waterfall
keeps the last ``waterfall_rows`` instants, the track the last
``track_points`` estimates; a page that connects late gets the site and that
history first (``init``), then every later event in order.

Events (JSON objects, ``seq`` ascending):

- ``frame``: one instant: ``t_s`` and per receiver its waterfall row
  (``row``: base64 of uint8, dB over the noise floor mapped 0..255 over
  ``db_range``; all zero where a gap was), the detections
  (``det``: ``[[doppler_hz, snr_db], ...]``), the tracked Doppler
  (``track_hz``, null when none) and its ``snr_db``, and ``state``;
- ``track``: a causal estimate: ``t_s``, ``p`` (ENU m), ``v``, ``cov``
  (position covariance, m^2), ``target`` (0: the drone), ``arrival_unix`` (wall
  clock when the instant's last sample arrived; the page's latency is its
  receive time minus this), ``emitted_unix`` (when the session got it from
  the tracker), ``step_ms`` (the tracker's time from the batch's push to the
  point) and ``batch_t_s`` (the instant of the batch that emitted it);
- ``axis``: a receiver's waterfall bins (``doppler_hz``), once its front end starts;
- ``status``: receivers (state, SNR, drop counts), trustworthy and why,
  front-end real-time factor, latency.
"""

from __future__ import annotations

import base64
import threading
from collections import deque

import numpy as np

#: dB over the noise floor mapped to 0..255 in waterfall rows.
DB_RANGE = (-3.0, 30.0)


def waterfall_row(power_db) -> str:
    """Base64 of a uint8 row of the waterfall (NaN: 0)."""
    p = np.asarray(power_db, dtype=np.float32)
    lo, hi = DB_RANGE
    q = np.clip((np.nan_to_num(p, nan=lo) - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    return base64.b64encode(q.tobytes()).decode("ascii")


class PageState:
    """The event log of one page (see the module doc).

    Parameters
    ----------
    site : dict
        What the page draws of the site: ``receivers`` (id, position_m,
        illuminator), ``illuminators`` (id, position_m), ``target_altitude_m``.
    doppler_axis_hz : dict of str to list of float
        Per receiver, the Doppler of each waterfall bin.
    mode : str
        ``live`` or ``replay``.
    """

    def __init__(self, site: dict, doppler_axis_hz: dict | None = None, mode: str = "live",
                 waterfall_rows: int = 400, track_points: int = 20000):
        self._lock = threading.Condition()
        self.site = site
        self.mode = mode
        self.doppler_axis_hz = dict(doppler_axis_hz or {})
        self._seq = 0
        self._frames = deque(maxlen=waterfall_rows)
        self._tracks = deque(maxlen=track_points)
        self._status = {"seq": 0, "type": "status"}
        self._axes = []              # one "axis" event per receiver (a page that connected earlier needs it)
        self.finished = False
        self._listeners = []         # called with each new event's type, outside the lock

    def subscribe(self, listener):
        """Call ``listener(event_type)`` after each new event (from the writer's thread)."""
        self._listeners.append(listener)

    def unsubscribe(self, listener):
        if listener in self._listeners:
            self._listeners.remove(listener)

    def _tell(self, kind: str):
        for listener in list(self._listeners):
            listener(kind)

    def _next(self, event: dict) -> dict:
        self._seq += 1
        event["seq"] = self._seq
        return event

    def set_axis(self, receiver_id: str, doppler_hz):
        with self._lock:
            axis = [round(float(f), 4) for f in doppler_hz]
            self.doppler_axis_hz[receiver_id] = axis
            self._axes.append(self._next({"type": "axis", "receiver": receiver_id, "doppler_hz": axis}))
            self._lock.notify_all()

    def add_frame(self, frame: dict):
        with self._lock:
            self._frames.append(self._next({"type": "frame", **frame}))
            self._lock.notify_all()

    def add_track(self, point: dict):
        with self._lock:
            self._tracks.append(self._next({"type": "track", **point}))
            self._lock.notify_all()
        self._tell("track")

    def set_status(self, status: dict):
        with self._lock:
            self._status = self._next({"type": "status", **status})
            self._lock.notify_all()

    def finish(self, summary: dict | None = None):
        with self._lock:
            self.finished = True
            self._status = self._next({**self._status, "type": "status", "finished": True,
                                       "final": summary or {}})
            self._lock.notify_all()

    def init_event(self) -> dict:
        """The site, the axes and the history so far (for a page that connects)."""
        with self._lock:
            return {"type": "init", "seq": self._seq, "mode": self.mode, "site": self.site,
                    "doppler_axis_hz": self.doppler_axis_hz, "db_range": list(DB_RANGE),
                    "frames": list(self._frames), "track": list(self._tracks), "status": self._status}

    def events_after(self, seq: int, timeout_s: float = 0.0) -> list:
        """Every event newer than ``seq`` (waiting up to ``timeout_s`` for one)."""
        with self._lock:
            if self._seq <= seq and timeout_s > 0:
                self._lock.wait(timeout_s)
            if self._seq <= seq:
                return []
            out = [e for e in self._axes if e["seq"] > seq]
            out += [e for e in self._frames if e["seq"] > seq]
            out += [e for e in self._tracks if e["seq"] > seq]
            if self._status.get("seq", 0) > seq:
                out.append(self._status)
            out.sort(key=lambda e: e["seq"])
            return out

    @property
    def seq(self) -> int:
        return self._seq

    def snapshot(self) -> dict:
        """The latest of everything (``/state.json``)."""
        with self._lock:
            return {"mode": self.mode, "seq": self._seq, "finished": self.finished,
                    "last_frame": self._frames[-1] if self._frames else None,
                    "last_track": self._tracks[-1] if self._tracks else None,
                    "track_points": len(self._tracks), "status": self._status}
