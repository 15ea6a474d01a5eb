"""Capture folders: site.json plus one 2-channel SigMF recording per receiver.

Reads exactly what ``capture-format.md`` (version 1) specifies and rejects the
rest.  ``sigmf`` parses the metadata (with ``skip_checksum=True``: hashing a
multi-gigabyte data file would take longer than processing it); its own
validation is lax, so every rule of the contract is checked here on top, and
each failure raises :class:`dtrack.errors.CaptureError` naming the file and the
field.

Samples are never loaded whole: :meth:`Recording.read` maps the data file
(``numpy.memmap``) and converts only the requested span to two contiguous
``complex64`` arrays (reference = channel 0, surveillance = channel 1), so
memory stays bounded whatever the capture length.

The writer side (:class:`RecordingWriter`) is used by the IQ simulator and the
tests; it appends interleaved chunks and writes the metadata at the end.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from dtrack.errors import CaptureError, DtrackError
from dtrack.io.site import Site, read_site

#: Datatypes of the contract and their bytes per complex sample of one channel.
DATATYPES = {"cf32_le": 8, "ci16_le": 4}
NUM_CHANNELS = 2

# ISO 8601 in UTC with a Z, sub-second digits allowed (SigMF's core:datetime).
_DATETIME_RE = re.compile(r"^(\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2})(\.(\d+))?Z$")


def parse_utc_datetime(text, path="", field="core:datetime"):
    """Parse ``YYYY-MM-DDTHH:MM:SS[.fff...]Z``.

    Returns
    -------
    whole : datetime
        The instant without its fraction (timezone-aware UTC).
    fraction_s : float
        Sub-second part, s (any number of digits, kept beyond microseconds).
    """
    if not isinstance(text, str):
        raise CaptureError(path, field, f"expected an ISO-8601 UTC string, got {json.dumps(text)}")
    m = _DATETIME_RE.match(text)
    if not m:
        raise CaptureError(path, field, f"expected ISO-8601 UTC like '2026-01-31T12:00:00.000Z' "
                                        f"(with the Z), got {text!r}")
    try:
        whole = datetime.strptime(m.group(1), "%Y-%m-%dT%H:%M:%S").replace(tzinfo=timezone.utc)
    except ValueError as exc:
        raise CaptureError(path, field, f"invalid date or time {text!r}: {exc}") from None
    fraction = float("0." + m.group(3)) if m.group(3) else 0.0
    return whole, fraction


def format_utc_datetime(whole: datetime, fraction_s: float = 0.0) -> str:
    """Inverse of :func:`parse_utc_datetime`, with 9 sub-second digits."""
    whole = whole.astimezone(timezone.utc).replace(microsecond=0)
    ns = int(round(fraction_s * 1e9))
    if ns >= 1_000_000_000:
        whole, ns = whole + timedelta(seconds=1), ns - 1_000_000_000
    return whole.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}Z"


def _scratch(scratch, key, n, dtype):
    """A reusable buffer of ``n`` items from the caller's ``scratch`` dict."""
    buf = scratch.get(key)
    if buf is None or len(buf) != n or buf.dtype != np.dtype(dtype):
        buf = scratch[key] = np.empty(n, dtype)
    return buf


@dataclass(frozen=True)
class Recording:
    """One receiver's 2-channel SigMF recording.

    Attributes
    ----------
    receiver_id : str
    meta_path, data_path : str
    datatype : str
        ``cf32_le`` or ``ci16_le``.
    sample_rate_hz : float
    n_samples : int
        Frames (one reference + one surveillance sample each).
    frequency_hz : float
        Centre frequency of the recording (= the illuminator's carrier).
    datetime : str
        ``core:datetime`` of the first sample, as written.
    start_s : float
        Time of the first sample on the capture clock (0 at the earliest
        recording of the capture), s.
    """

    receiver_id: str
    meta_path: str
    data_path: str
    datatype: str
    sample_rate_hz: float
    n_samples: int
    frequency_hz: float
    datetime: str
    start_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.sample_rate_hz

    @property
    def end_s(self) -> float:
        """Capture-clock time just after the last sample, s."""
        return self.start_s + self.duration_s

    def read(self, start: int, count: int):
        """Samples ``[start, start + count)`` of both channels.

        Samples outside the recording (before 0 or past the end) read as zeros,
        so callers can ask for history before the first sample.

        Returns
        -------
        reference, surveillance : ndarray of complex64, shape (count,)
            Contiguous (the front end's kernels are 3x faster on them);
            ``ci16_le`` values are kept in integer units (no scaling: the front
            end only uses ratios).
        """
        count = int(count)
        ref, surv = np.empty(count, np.complex64), np.empty(count, np.complex64)
        self.read_into(start, ref, surv)
        return ref, surv

    def read_into(self, start: int, reference, surveillance, scratch=None):
        """:meth:`read` into given arrays (complex64, contiguous, equal length).

        ``scratch`` is a dict the caller keeps between calls: the raw-frame
        buffers live there.  A streaming reader that reuses its buffers
        avoids the page faults of fresh megabyte arrays at every call, which
        cost more than the read itself.
        """
        start, count = int(start), len(reference)
        if len(surveillance) != count:
            raise ValueError("reference and surveillance must have equal lengths")
        lo, hi = max(start, 0), min(start + count, self.n_samples)
        a, b = (lo - start, hi - start) if hi > lo else (0, 0)
        for out in (reference, surveillance):   # outside the recording: zeros
            out[:a] = 0
            out[b:] = 0
        if hi <= lo:
            return
        scratch = {} if scratch is None else scratch
        n = hi - lo
        # One read into a reusable buffer.  ci16: each channel's (I, Q) pair
        # is one 32-bit word, so de-interleave words first, then one
        # contiguous int16 -> float32 cast per channel (strided casts
        # straight into the outputs are 4-6x slower).
        if self.datatype == "cf32_le":
            raw = _scratch(scratch, "cf32", 2 * n, "<c8")
            with open(self.data_path, "rb") as fh:
                fh.seek(lo * 16)
                got = fh.readinto(raw)
            self._check_read(got, raw, lo)
            frames = raw.reshape(-1, 2)
            np.copyto(reference[a:b], frames[:, 0])
            np.copyto(surveillance[a:b], frames[:, 1])
        else:
            raw = _scratch(scratch, "ci16", 4 * n, "<i2")
            with open(self.data_path, "rb") as fh:
                fh.seek(lo * 8)
                got = fh.readinto(raw)
            self._check_read(got, raw, lo)
            words = raw.view("<u4").reshape(-1, 2)
            for ch, out in enumerate((reference, surveillance)):
                w = _scratch(scratch, f"w{ch}", n, "<u4")
                np.copyto(w, words[:, ch])
                np.copyto(out[a:b].view(np.float32), w.view("<i2"), casting="unsafe")

    def _check_read(self, got, raw, lo):
        if got != raw.nbytes:
            raise CaptureError(self.data_path, "(file)", f"short read at sample {lo}: the file changed size?")

    def iter_chunks(self, chunk_samples: int):
        """Yield ``(start, reference, surveillance)`` over the whole recording."""
        for start in range(0, self.n_samples, int(chunk_samples)):
            ref, surv = self.read(start, min(int(chunk_samples), self.n_samples - start))
            yield start, ref, surv


@dataclass(frozen=True)
class Capture:
    """A capture folder: its site and one recording per receiver (site order)."""

    path: str
    site: Site
    recordings: tuple
    start_datetime: str

    def recording(self, receiver_id: str) -> Recording:
        for rec in self.recordings:
            if rec.receiver_id == receiver_id:
                return rec
        raise KeyError(receiver_id)

    @property
    def duration_s(self) -> float:
        """From the earliest first sample to the latest last sample, s."""
        return max(r.end_s for r in self.recordings)


def _number(meta_path, field, value, positive=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CaptureError(meta_path, field, f"expected a number, got {json.dumps(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise CaptureError(meta_path, field, f"expected a finite number, got {value}")
    if positive and value <= 0:
        raise CaptureError(meta_path, field, f"expected a positive number, got {value}")
    return value


def read_recording_meta(meta_path, data_path, carrier_hz: float, receiver_id: str = ""):
    """Check one recording against the contract.

    Returns
    -------
    Recording
        With ``start_s = 0``; :func:`read_capture` sets the capture clock.
    whole, fraction_s
        Its ``core:datetime``, parsed.
    """
    from sigmf import sigmffile  # heavy import, only when reading captures

    meta_path, data_path = os.fspath(meta_path), os.fspath(data_path)
    if not os.path.isfile(meta_path):
        raise CaptureError(meta_path, "(file)", f"recording metadata not found (receiver {receiver_id!r})")
    if not os.path.isfile(data_path):
        raise CaptureError(data_path, "(file)", f"recording data not found (receiver {receiver_id!r})")
    try:
        with open(meta_path, encoding="utf-8") as fh:
            raw = json.load(fh)
    except (OSError, UnicodeDecodeError) as exc:
        raise CaptureError(meta_path, "(file)", f"cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise CaptureError(meta_path, f"(json, line {exc.lineno})", f"invalid JSON: {exc.msg}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("global"), dict):
        raise CaptureError(meta_path, "global", "missing or not a JSON object")
    glob = raw["global"]

    # Checks that must precede sigmf, which fails on them with bare errors.
    datatype = glob.get("core:datatype")
    if datatype not in DATATYPES:
        raise CaptureError(meta_path, "global.core:datatype",
                           f"expected one of {', '.join(DATATYPES)}, got {json.dumps(datatype)}")
    channels = glob.get("core:num_channels")
    if isinstance(channels, bool) or not isinstance(channels, int) or channels != NUM_CHANNELS:
        raise CaptureError(meta_path, "global.core:num_channels",
                           f"expected 2 (reference, surveillance), got {json.dumps(channels)}")
    if "core:sample_rate" not in glob:
        raise CaptureError(meta_path, "global.core:sample_rate", "missing required field")
    rate = _number(meta_path, "global.core:sample_rate", glob["core:sample_rate"], positive=True)
    frame_bytes = DATATYPES[datatype] * NUM_CHANNELS
    size = os.path.getsize(data_path)
    if size % frame_bytes:
        raise CaptureError(data_path, "(size)", f"{size} bytes is not a whole number of {frame_bytes}-byte "
                                                f"frames ({datatype}, 2 channels)")
    if size == 0:
        raise CaptureError(data_path, "(size)", "data file is empty")

    try:
        sf = sigmffile.fromfile(meta_path, skip_checksum=True)
    except DtrackError:
        raise
    except Exception as exc:  # sigmf raises many types; the user needs one line
        raise CaptureError(meta_path, "(sigmf)", f"not a valid SigMF recording: "
                                                 f"{type(exc).__name__}: {exc}") from None

    captures = sf.get_captures()
    if not captures:
        raise CaptureError(meta_path, "captures", "expected at least one capture segment")
    cap = captures[0]
    start = cap.get("core:sample_start")
    if isinstance(start, bool) or not isinstance(start, int) or start != 0:
        raise CaptureError(meta_path, "captures[0].core:sample_start", f"expected 0, got {json.dumps(start)}")
    if "core:frequency" not in cap:
        raise CaptureError(meta_path, "captures[0].core:frequency", "missing required field")
    freq = _number(meta_path, "captures[0].core:frequency", cap["core:frequency"], positive=True)
    if abs(freq - carrier_hz) > 1e-3:  # 'equal': allow only float noise (1 mHz)
        raise CaptureError(meta_path, "captures[0].core:frequency",
                           f"{freq:g} Hz differs from the illuminator's carrier_hz {carrier_hz:g} Hz")
    if "core:datetime" not in cap:
        raise CaptureError(meta_path, "captures[0].core:datetime", "missing required field")
    whole, fraction = parse_utc_datetime(cap["core:datetime"], meta_path, "captures[0].core:datetime")
    rec = Recording(receiver_id, meta_path, data_path, datatype, rate, size // frame_bytes, freq,
                    cap["core:datetime"], 0.0)
    return rec, whole, fraction


def read_capture(path) -> Capture:
    """Read and check a capture folder.

    Parameters
    ----------
    path : path-like
        The capture folder (holding ``site.json`` and the recordings).

    Returns
    -------
    Capture
        Recordings in site receiver order, ``start_s`` on the capture clock
        (0 at the earliest ``core:datetime``).

    Raises
    ------
    SiteError, CaptureError
        Naming the file and the field at fault.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise CaptureError(folder, "(folder)", "capture folder not found")
    site = read_site(folder / "site.json")
    parsed = []
    for rx in site.receivers:
        ill = site.illuminator_of(rx)
        parsed.append(read_recording_meta(folder / f"{rx.recording}.sigmf-meta",
                                          folder / f"{rx.recording}.sigmf-data", ill.carrier_hz, rx.id))
    t0_whole = min(w for _, w, _ in parsed)
    offsets = [(w - t0_whole).total_seconds() + f for _, w, f in parsed]
    t0 = min(offsets)
    recordings = tuple(dataclasses.replace(rec, start_s=off - t0)
                       for (rec, _, _), off in zip(parsed, offsets))
    first = int(np.argmin(offsets))
    return Capture(os.fspath(folder), site, recordings, parsed[first][0].datetime)


class RecordingWriter:
    """Write one 2-channel SigMF recording chunk by chunk.

    Parameters
    ----------
    base_path : path-like
        Without extension; writes ``base.sigmf-data`` and ``base.sigmf-meta``.
    datatype : {"cf32_le", "ci16_le"}
    sample_rate_hz, frequency_hz : float
    datetime_utc : str
        ``core:datetime`` of the first sample.
    scale : (float, float)
        Multipliers applied to (reference, surveillance) before ``ci16``
        rounding (ignored for ``cf32``); values are clipped to int16.
    description : str
    """

    def __init__(self, base_path, datatype, sample_rate_hz, frequency_hz, datetime_utc,
                 scale=(1.0, 1.0), description=""):
        if datatype not in DATATYPES:
            raise ValueError(f"datatype must be one of {', '.join(DATATYPES)}")
        self.base = Path(base_path)
        self.datatype = datatype
        self.sample_rate_hz = float(sample_rate_hz)
        self.frequency_hz = float(frequency_hz)
        self.datetime_utc = datetime_utc
        self.scale = scale
        self.description = description
        self.n_samples = 0
        self.clipped = 0
        self.base.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.base.with_suffix(".sigmf-data"), "wb")

    def write(self, reference, surveillance):
        """Append samples of both channels (equal lengths)."""
        ref = np.asarray(reference)
        surv = np.asarray(surveillance)
        if ref.shape != surv.shape or ref.ndim != 1:
            raise ValueError("reference and surveillance must be 1-D of equal length")
        if self.datatype == "cf32_le":
            frame = np.empty((len(ref), 2), dtype="<c8")
            frame[:, 0], frame[:, 1] = ref, surv
        else:
            # scaled, rounded and clipped in place in one float32 frame array
            frame = np.empty((len(ref), 2), dtype=np.complex64)
            np.multiply(ref, np.float32(self.scale[0]), out=frame[:, 0])
            np.multiply(surv, np.float32(self.scale[1]), out=frame[:, 1])
            frame = frame.view(np.float32)
            np.rint(frame, out=frame)
            self.clipped += int(np.count_nonzero(np.abs(frame) > 32767))
            np.clip(frame, -32768, 32767, out=frame)
            frame = frame.astype("<i2")
        self._fh.write(frame.tobytes())
        self.n_samples += len(ref)

    def close(self, extra_global=None):
        """Finish the data file and write the metadata (via sigmf)."""
        from sigmf import SigMFFile

        self._fh.close()
        info = {
            "core:datatype": self.datatype,
            "core:sample_rate": self.sample_rate_hz,
            "core:num_channels": NUM_CHANNELS,
            "core:description": self.description or "dtrack recording: ch0 reference, ch1 surveillance",
        }
        info.update(extra_global or {})
        sf = SigMFFile(global_info=info, skip_checksum=True)
        sf.add_capture(0, metadata={"core:frequency": self.frequency_hz,
                                    "core:datetime": self.datetime_utc})
        meta = self.base.with_suffix(".sigmf-meta")
        with open(meta, "w", encoding="utf-8") as fh:
            fh.write(sf.dumps(pretty=True) + "\n")
