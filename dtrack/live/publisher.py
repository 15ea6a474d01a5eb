"""The simulator publisher: a capture streamed at real-time pace, as radios would stream it.

Where it sits: ``dtrack simulate --publish URL`` (tests, demos, the live
bench).  Per receiver of a capture folder one sender thread serves its
samples the way GNU Radio's sinks do:

- ``zmq-pub`` / ``zmq-push``: binds a ZMQ PUB / PUSH socket and sends one
  message per ``chunk_s`` of samples (raw items; with ``tags`` GNU Radio's
  tag header, :mod:`dtrack.live.grtags`, with the item offset and an
  ``rx_time`` tag on every message);
- ``tcp``: listens as GNU Radio's TCP Server Sink does and writes raw items
  to every connected client.

Items: the recording's datatype, one complex sample per item; the
``interleaved`` layout alternates reference and surveillance on one stream
(port ``base + i`` for receiver ``i`` of the site), ``two-streams`` sends
them on ports ``base + 2 i`` and ``base + 2 i + 1``.

Pace: sample ``n`` of a receiver whose recording starts ``start_s`` after
the capture's first sample is sent once the wall clock passes
``epoch + start_s + (n + chunk) / fs`` (times ``1 / speed``).  A publisher
started after the epoch begins where the wall clock is, as a radio that was
switched on late; so killing and restarting one receiver's publisher with the
same ``--epoch-utc`` is a receiver that went away and came back.  Without an
epoch the capture's first sample goes out :data:`START_LEAD_S` after
:meth:`CapturePublisher.start` and every receiver from its first sample: a
thread that began a few milliseconds late would otherwise skip a chunk, and
an untagged stream, placed by its arrival, would start that much off the
others.  ZMQ PUB drops
what no subscriber takes (as GNU Radio's does); PUSH and TCP drop a message
that cannot be sent at once (counted), so the pace never slips.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from dtrack.errors import InputError
from dtrack.io.capture import read_capture
from dtrack.live.grtags import Tag, tag_header
from dtrack.live.sources import parse_stream

SCHEMES = ("zmq-pub", "zmq-push", "tcp")
#: The live side's scheme that listens to each publisher scheme.
LISTEN = {"zmq-pub": "zmq-sub", "zmq-push": "zmq-pull", "tcp": "tcp"}

#: Seconds from :meth:`CapturePublisher.start` to the first sample's due time
#: when no epoch is given (the sender threads are all waiting by then).
START_LEAD_S = 0.1

_TYPES = {"cf32_le": ("<f4", None), "ci16_le": ("<i2", 32767), "ci8": ("i1", 127)}


def encode(samples: np.ndarray, datatype: str) -> np.ndarray:
    """complex64 (integer units for integer types) -> interleaved I/Q components of ``datatype``."""
    comp, top = _TYPES[datatype]
    x = samples.view(np.float32)
    if top is None:
        return x.astype(comp)
    return np.clip(np.rint(x), -top - 1, top).astype(comp)


@dataclass
class PublisherStats:
    messages: int = 0
    samples: int = 0
    dropped_messages: int = 0
    clients: int = 0
    errors: list = field(default_factory=list)


class _Sender:
    """One stream endpoint (bound / listening)."""

    def __init__(self, url: str, tags: bool, hwm: int = 64):
        self.spec = parse_stream(url, "--publish", SCHEMES)
        self.tags = tags
        self.stats = PublisherStats()
        self._clients = []
        self._lock = threading.Lock()
        if self.spec.scheme == "tcp":
            self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.srv.bind((self.spec.host, self.spec.port))
            self.srv.listen(4)
            self.srv.settimeout(0.2)
            self._accepting = True
            threading.Thread(target=self._accept, daemon=True).start()
        else:
            import zmq
            self.ctx = zmq.Context()
            self.sock = self.ctx.socket(zmq.PUB if self.spec.scheme == "zmq-pub" else zmq.PUSH)
            self.sock.setsockopt(zmq.SNDHWM, hwm)
            self.sock.setsockopt(zmq.LINGER, 0)
            self.sock.bind(f"tcp://{self.spec.host}:{self.spec.port}")

    def _accept(self):
        while self._accepting:
            try:
                c, _ = self.srv.accept()
            except (socket.timeout, OSError):
                continue
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c.settimeout(0.5)
            with self._lock:
                self._clients.append(c)
                self.stats.clients += 1

    def send(self, payload: bytes, offset: int, tags=()):
        if self.spec.scheme == "tcp":
            with self._lock:
                clients = list(self._clients)
            for c in clients:
                try:
                    c.sendall(payload)
                except OSError:
                    with self._lock:
                        self._clients.remove(c)
                    c.close()
            self.stats.messages += 1
            return
        import zmq
        msg = (tag_header(offset, tags) + payload) if self.tags else payload
        parts = [self.spec.key.encode(), msg] if self.spec.key else [msg]
        try:
            self.sock.send_multipart(parts, flags=zmq.NOBLOCK, copy=False)
            self.stats.messages += 1
        except zmq.Again:
            self.stats.dropped_messages += 1

    def close(self):
        if self.spec.scheme == "tcp":
            self._accepting = False
            with self._lock:
                for c in self._clients:
                    c.close()
                self._clients.clear()
            self.srv.close()
        else:
            self.sock.close(0)
            self.ctx.term()


def publish_urls(base_url: str, n_receivers: int, layout: str = "interleaved") -> list[list[str]]:
    """Per receiver its stream URLs from a base ``scheme://host:port[?opts]`` (ports counted up)."""
    spec = parse_stream(base_url, "--publish", SCHEMES + tuple(LISTEN.values()))
    query = base_url.split("?", 1)[1] if "?" in base_url else ""
    per = 1 if layout == "interleaved" else 2
    out = []
    for i in range(n_receivers):
        out.append([f"{spec.scheme}://{spec.host}:{spec.port + per * i + j}" + (f"?{query}" if query else "")
                    for j in range(per)])
    return out


class CapturePublisher:
    """Stream a capture's receivers at real-time pace (module doc).

    Parameters
    ----------
    capture_dir : path-like
    base_url : str
        ``zmq-pub://127.0.0.1:5600``, ``zmq-push://...``, ``tcp://...``; add
        ``?tags=1`` for GNU Radio's tag header (ZMQ).
    layout : {"interleaved", "two-streams"}
    receivers : list of str, optional
        Only these receivers (their ports stay those of their site index).
    epoch_unix : float, optional
        Wall-clock time of the capture's first sample (default:
        ``START_LEAD_S`` after :meth:`start`, every receiver from its first
        sample).
    speed : float
        Pace multiplier (1: real time).
    chunk_s : float
        Samples per message, s.
    loop : bool
        Start over at the end (the time stamps go on).
    """

    def __init__(self, capture_dir, base_url: str, layout: str = "interleaved", receivers=None,
                 epoch_unix: float | None = None, speed: float = 1.0, chunk_s: float = 0.01, loop: bool = False):
        self.capture = read_capture(capture_dir)
        ids = [r.receiver_id for r in self.capture.recordings]
        if receivers:
            unknown = set(receivers) - set(ids)
            if unknown:
                raise InputError(capture_dir, "--publish-receivers", f"unknown receiver {sorted(unknown)[0]!r} "
                                                                     f"(known: {', '.join(ids)})")
        self.layout = layout
        self.urls = publish_urls(base_url, len(ids), layout)
        self.tags = parse_stream(self.urls[0][0], "--publish", SCHEMES).tags
        self.selected = [i for i, rid in enumerate(ids) if not receivers or rid in receivers]
        self.epoch_given = epoch_unix is not None
        self.epoch = float(epoch_unix) if self.epoch_given else None
        self.speed = float(speed)
        self.chunk_s = float(chunk_s)
        self.loop = loop
        self._stop = threading.Event()
        self._threads = []
        self.senders = {}

    def describe(self) -> list[dict]:
        return [{"receiver": self.capture.recordings[i].receiver_id, "urls": self.urls[i],
                 "datatype": self.capture.recordings[i].datatype,
                 "sample_rate_hz": self.capture.recordings[i].sample_rate_hz, "layout": self.layout,
                 "start_utc": self._start_utc(i)} for i in self.selected]

    def _start_utc(self, i):
        from dtrack.live.recording import utc_string
        return utc_string(int(round((self.epoch + self.capture.recordings[i].start_s) * 1e9)))

    def start(self):
        if not self.epoch_given:
            self.epoch = time.time() + START_LEAD_S
        for i in self.selected:
            self.senders[i] = [_Sender(u, self.tags) for u in self.urls[i]]
        for i in self.selected:
            t = threading.Thread(target=self._run, args=(i,), daemon=True, name=f"publish-{i}")
            t.start()
            self._threads.append(t)
        return self

    def stop(self):
        self._stop.set()
        for t in self._threads:
            t.join(2)
        for ss in self.senders.values():
            for s in ss:
                s.close()

    def wait(self):
        for t in self._threads:
            while t.is_alive() and not self._stop.is_set():
                t.join(0.2)

    def _run(self, i):
        rec = self.capture.recordings[i]
        fs = rec.sample_rate_hz
        chunk = max(int(round(self.chunk_s * fs)), 1)
        senders = self.senders[i]
        start_ns = int(round((self.epoch + rec.start_s) * 1e9))
        t_first = self.epoch + rec.start_s / self.speed
        lap = 0
        # a late start after a given epoch begins where the wall clock is
        n = max(0, int((time.time() - t_first) * self.speed * fs) // chunk * chunk) if self.epoch_given else 0
        while not self._stop.is_set():
            if n >= rec.n_samples:
                if not self.loop:
                    return
                lap += 1
                n = 0
            count = min(chunk, rec.n_samples - n)
            item = lap * rec.n_samples + n          # samples since the stream's first
            due = t_first + (item + count) / fs / self.speed
            wait = due - time.time()
            if wait > 0 and self._stop.wait(wait):
                return
            ref, surv = rec.read(n, count)
            # every message carries its first item's rx_time: a listener that joins late
            # (ZMQ connects after the first messages, which PUSH and PUB then drop) is placed
            # by the tag, not by its arrival, which at a speed other than 1 is off the capture
            ns = start_ns + int(round(item / fs * 1e9))
            tags = (Tag(item * (2 if len(senders) == 1 else 1),
                        "rx_time", (ns // 1_000_000_000, (ns % 1_000_000_000) / 1e9)),)
            if len(senders) == 1:
                both = np.empty((count, 2), np.complex64)
                both[:, 0], both[:, 1] = ref, surv
                senders[0].send(encode(both.reshape(-1), rec.datatype).tobytes(), 2 * item, tags)
            else:
                for s, x in zip(senders, (ref, surv)):
                    s.send(encode(x, rec.datatype).tobytes(), item, tags)
            for s in senders:
                s.stats.samples += count
            n += count

    def stats(self) -> dict:
        return {self.capture.recordings[i].receiver_id: [s.stats.__dict__ for s in ss]
                for i, ss in self.senders.items()}


def source_flags(description: list[dict]) -> list[str]:
    """``dtrack live`` flags that listen to a publisher (``--source`` per receiver)."""
    out = []
    for d in description:
        d = {**d, "urls": [LISTEN[u.split(":", 1)[0]] + ":" + u.split(":", 1)[1] for u in d["urls"]]}
        if len(d["urls"]) == 1:
            spec = f"{d['receiver']}={d['urls'][0]}"
        else:
            spec = f"{d['receiver']}.reference={d['urls'][0]}"
            out += ["--source", spec]
            spec = f"{d['receiver']}.surveillance={d['urls'][1]}"
        out += ["--source", spec]
    return out


def print_description(publisher: CapturePublisher):
    for d in publisher.describe():
        print(json.dumps(d), flush=True)
