"""Capture folders: site.json plus the SigMF recordings of its receivers.

Reads exactly what ``capture-format.md`` (version 1.1) specifies and rejects
the rest.  ``sigmf`` parses the metadata (with ``skip_checksum=True``: hashing
a multi-gigabyte data file would take longer than processing it); its own
validation is lax, so every rule of the contract is checked here on top, and
each failure raises :class:`dtrack.errors.CaptureError` naming the file and the
field.

A receiver's samples come from one 2-channel recording (interleaved: channel
0 the reference, 1 the surveillance) or from two single-channel ones (site.json
``"recording": {"reference": ..., "surveillance": ...}``), each a
``.sigmf-meta`` + ``.sigmf-data`` pair or a ``.sigmf`` archive (an uncompressed
tar, read in place through sigmf's archive reader).  Datatypes: ``cf32_le``,
``ci16_le`` and ``ci8``.

Time: every ``captures`` segment is honoured.  A segment's samples are placed
on the recording's *timeline* (sample 0 at ``captures[0].core:datetime``, one
sample per ``1 / core:sample_rate``): right after the previous segment's, or
later when its ``core:datetime`` says so -- a gap (an overflow, a pause),
which reads as zeros and is listed in :attr:`Recording.gaps` so that no CAF
window spans it.  ``core:header_bytes`` of each segment and the global
``core:trailing_bytes`` are skipped, as sigmf's own reader does.  A retune
(another ``core:frequency``) or an overlap (a ``core:datetime`` earlier than
the samples before it imply) is an error naming the segment.

Samples are never loaded whole: :meth:`Recording.read_into` reads only the
requested span of the timeline into the caller's reused arrays (reference and
surveillance, contiguous ``complex64``), so memory stays bounded whatever the
capture length.

The writer side (:class:`RecordingWriter`) is used by the IQ simulator and the
tests; it appends interleaved chunks and writes the metadata at the end.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tarfile
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from dtrack.errors import CaptureError, DtrackError, UnknownIdError
from dtrack.io.site import RecordingPair, Site, read_site
from dtrack.io.strict import JsonProblem, json_number, load_json, shown_json

#: Datatypes of the contract (exactly SigMF's spelling: 8-bit types carry no
#: endianness) and their bytes per complex sample of one channel.
DATATYPES = {"cf32_le": 8, "ci16_le": 4, "ci8": 2}
NUM_CHANNELS = 2

#: Segment datetimes within this much of where the samples before them end
#: are contiguous (most writers stamp to the microsecond), s; or half a sample.
DATETIME_TOLERANCE_S = 1e-6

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
    """Inverse of :func:`parse_utc_datetime`, with 9 sub-second digits
    (``fraction_s`` may be any number of seconds, negative too)."""
    whole = whole.astimezone(timezone.utc).replace(microsecond=0)
    sec, ns = divmod(int(round(fraction_s * 1e9)), 1_000_000_000)   # any fraction, negative too
    whole = whole + timedelta(seconds=sec)
    return whole.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}Z"


def _scratch(scratch, key, n, dtype):
    """``n`` items of a reusable buffer from the caller's ``scratch`` dict
    (grown when too small, so spans of varying length share one buffer)."""
    buf = scratch.get(key)
    if buf is None or len(buf) < n or buf.dtype != np.dtype(dtype):
        buf = scratch[key] = np.empty(n, dtype)
    return buf[:n]


# Per datatype: the dtype of one channel's complex sample read as one word
# (de-interleaved as words, then one contiguous cast per channel: strided
# casts straight into the outputs are 4-6x slower), and its component type.
_WORDS = {"cf32_le": ("<c8", None), "ci16_le": ("<u4", "<i2"), "ci8": ("<u2", "i1")}


def decode_frames(raw, datatype, num_channels, outs, scratch):
    """Frames ``raw`` (uint8) of ``num_channels`` interleaved channels into
    ``outs``: ``[(channel, complex64 array), ...]``."""
    word, component = _WORDS[datatype]
    words = raw.view(word).reshape(-1, num_channels)
    for ch, out in outs:
        if component is None:
            np.copyto(out, words[:, ch])
        else:
            w = words[:, 0] if num_channels == 1 else _scratch(scratch, f"w{ch}", len(words), word)
            if num_channels != 1:
                np.copyto(w, words[:, ch])
            np.copyto(out.view(np.float32), w.view(component), casting="unsafe")


@dataclass(frozen=True)
class SampleSource:
    """One SigMF dataset: where its samples lie and where they are in time.

    Attributes
    ----------
    meta_path : str
        The ``.sigmf-meta`` file, or the ``.sigmf`` archive.
    data_path : str
        The ``.sigmf-data`` file, or the archive (samples read in place).
    datatype : str
    num_channels : int
    sample_rate_hz, frequency_hz : float
    datetime : str
        ``captures[0].core:datetime`` as written.
    pieces : tuple of (timeline_start, byte_offset, count)
        Runs of samples contiguous both in time and in the file.
    n_timeline : int
        Samples from the first to just after the last, gaps included.
    n_frames : int
        Samples in the file.
    segments : int
        ``captures`` segments.
    gaps : tuple of (start, stop)
        Timeline samples without data.
    archive : bool
    """

    meta_path: str
    data_path: str
    datatype: str
    num_channels: int
    sample_rate_hz: float
    frequency_hz: float
    datetime: str
    pieces: tuple
    n_timeline: int
    n_frames: int
    segments: int
    gaps: tuple = ()
    archive: bool = False

    @property
    def frame_bytes(self) -> int:
        return DATATYPES[self.datatype] * self.num_channels

    def read(self, lo: int, hi: int, outs, scratch, key="raw"):
        """Timeline samples ``[lo, hi)`` (inside ``[0, n_timeline)``) of the
        channels in ``outs`` (``[(channel, complex64 array of hi - lo)]``);
        gaps read as zeros."""
        if len(self.pieces) != 1:
            for _, out in outs:
                out[:] = 0
        fb = self.frame_bytes
        fd = _open_data(self.data_path, scratch)
        for t0, byte0, n in self.pieces:
            a, b = max(lo, t0), min(hi, t0 + n)
            if b <= a:
                continue
            raw = _scratch(scratch, key, (b - a) * fb, np.uint8)
            try:
                got = fd.read_into(raw, byte0 + (a - t0) * fb)
            except OSError as exc:
                raise CaptureError(self.data_path, "(file)", f"cannot read: {exc.strerror or exc}") from None
            if got != raw.nbytes:
                raise CaptureError(self.data_path, "(file)", f"short read at sample {a}: the file changed size?")
            decode_frames(raw, self.datatype, self.num_channels,
                    [(ch, out[a - lo:b - lo]) for ch, out in outs], scratch)


class _DataFile:
    """An open data file, closed with its owner (a reader's ``scratch``)."""

    fd = None

    def __init__(self, path):
        self.path = path
        self.fd = os.open(path, os.O_RDONLY | getattr(os, "O_BINARY", 0))

    def read_into(self, buf, offset):
        """Bytes from ``offset`` into ``buf`` (uint8), as many as the file
        holds: positional reads, repeated until ``buf`` is full or the file
        ends (one call returns at most about 2 GB)."""
        n, done = len(buf), 0
        while done < n:
            if hasattr(os, "preadv"):
                got = os.preadv(self.fd, [buf[done:]], offset + done)
            else:   # no positional read (Windows): a file object per call, as before
                with open(self.path, "rb") as fh:
                    fh.seek(offset + done)
                    got = fh.readinto(buf[done:])
            if not got:
                break
            done += got
        return done

    def __del__(self):
        if self.fd is not None:
            os.close(self.fd)


def _open_data(path, scratch):
    """The data file's descriptor, opened once per ``scratch``: a streaming
    reader reads every piece of a hop through it (positional reads, no shared
    offset, so a descriptor inherited by a worker process is safe too),
    instead of an ``open`` per piece."""
    key = ("fd", path)
    fd = scratch.get(key)
    if fd is None:
        try:
            fd = scratch[key] = _DataFile(path)
        except OSError as exc:
            raise CaptureError(path, "(file)", f"cannot read: {exc.strerror or exc}") from None
    return fd


@dataclass(frozen=True)
class Recording:
    """One receiver's samples: a 2-channel recording, or two single-channel ones.

    Attributes
    ----------
    receiver_id : str
    meta_path, data_path : str
        Of the (reference) recording.
    datatype : str
        ``cf32_le``, ``ci16_le`` or ``ci8``.
    sample_rate_hz : float
    n_samples : int
        Length of the timeline (gaps included): sample ``n`` lies ``n /
        sample_rate_hz`` after the first.
    frequency_hz : float
        Centre frequency of the recording (= the illuminator's carrier).
    datetime : str
        ``core:datetime`` of the first sample, as written (of the later one
        of two recordings).
    start_s : float
        Time of the first sample on the capture clock (0 at the earliest
        recording of the capture), s.
    sources : tuple of SampleSource
        One (both channels) or two (reference, surveillance).
    skips : tuple of int
        Per source, its timeline samples before this recording's first (the
        earlier of two recordings starts before the later one).
    gaps : tuple of (start, stop)
        Timeline samples without data (of either channel); no CAF window may
        span them.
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
    sources: tuple = ()
    skips: tuple = (0,)
    gaps: tuple = ()

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.sample_rate_hz

    @property
    def end_s(self) -> float:
        """Capture-clock time just after the last sample, s."""
        return self.start_s + self.duration_s

    @property
    def gap_s(self) -> float:
        """Total length of the gaps, s."""
        return sum(b - a for a, b in self.gaps) / self.sample_rate_hz

    def touches_gap(self, start: int, stop: int) -> bool:
        """True when timeline samples ``[start, stop)`` meet a gap."""
        return any(a < stop and b > start for a, b in self.gaps)

    def read(self, start: int, count: int):
        """Samples ``[start, start + count)`` of both channels (timeline indices).

        Samples outside the recording (before 0 or past the end) and in gaps
        read as zeros, so callers can ask for history before the first sample.

        Returns
        -------
        reference, surveillance : ndarray of complex64, shape (count,)
            Contiguous (the front end's kernels are 3x faster on them);
            integer datatypes are kept in integer units (no scaling: the front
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
        if len(self.sources) == 1:
            s = self.skips[0]
            self.sources[0].read(lo + s, hi + s, [(0, reference[a:b]), (1, surveillance[a:b])], scratch)
        else:
            for j, out in enumerate((reference, surveillance)):
                s = self.skips[j]
                self.sources[j].read(lo + s, hi + s, [(0, out[a:b])], scratch, key=f"raw{j}")

    def iter_chunks(self, chunk_samples: int):
        """Yield ``(start, reference, surveillance)`` over the whole recording."""
        for start in range(0, self.n_samples, int(chunk_samples)):
            ref, surv = self.read(start, min(int(chunk_samples), self.n_samples - start))
            yield start, ref, surv

    def describe(self) -> str:
        """One line: what was checked (for ``scripts/validate.py``)."""
        fs = self.sample_rate_hz
        if len(self.sources) == 1:
            src = self.sources[0]
            layout = f"2 channels interleaved in {os.path.basename(src.data_path)}"
            segments = f"{src.segments} segment{'s' if src.segments != 1 else ''}"
        else:
            names = [os.path.basename(s.meta_path) for s in self.sources]
            layout = f"2 recordings (reference {names[0]}, surveillance {names[1]})"
            segments = f"{self.sources[0].segments} + {self.sources[1].segments} segments"
        gaps = ", ".join(f"{(b - a) / fs:.6g} s at {a / fs:.6g} s" for a, b in self.gaps)
        return (f"{self.receiver_id}: {self.datatype}, {fs:g} Hz, {layout}, {self.duration_s:.3f} s from "
                f"{self.datetime}, {segments}, "
                + (f"{len(self.gaps)} gap{'s' if len(self.gaps) != 1 else ''} ({gaps})" if self.gaps else "no gaps"))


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
        raise UnknownIdError(f"{self.path}: unknown receiver {receiver_id!r} "
                             f"(the capture has {', '.join(r.receiver_id for r in self.recordings)})")

    @property
    def duration_s(self) -> float:
        """From the earliest first sample to the latest last sample, s."""
        return max(r.end_s for r in self.recordings)


def _number(meta_path, field, value, positive=False):
    number, problem = json_number(value, positive)
    if problem:
        raise CaptureError(meta_path, field, problem)
    return number


def _count(meta_path, field, value):
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2 ** 53:
        raise CaptureError(meta_path, field, f"expected a non-negative integer below 2^53, got {shown_json(value)}")
    return value


def _load_json(path, text):
    try:
        raw = load_json(text)
    except JsonProblem as exc:
        raise CaptureError(path, exc.field, exc.message) from None
    if not isinstance(raw, dict) or not isinstance(raw.get("global"), dict):
        raise CaptureError(path, "global", "missing or not a JSON object")
    return raw


def _archive_members(archive):
    """``(metadata JSON bytes, data offset, data size)`` of a ``.sigmf`` archive."""
    try:
        with tarfile.open(archive, "r:") as tar:   # SigMF archives are uncompressed tar
            files = [m for m in tar.getmembers() if m.isfile()]
            metas = [m for m in files if m.name.endswith(".sigmf-meta")]
            datas = [m for m in files if m.name.endswith(".sigmf-data")]
            if len(metas) != 1 or len(datas) != 1:
                raise CaptureError(archive, "(archive)", f"expected one .sigmf-meta and one .sigmf-data member "
                                                         f"(one recording), found {len(metas)} and {len(datas)}")
            with tar.extractfile(metas[0]) as fh:
                text = fh.read()
            return text, datas[0].offset_data, datas[0].size
    except (tarfile.TarError, OSError) as exc:
        raise CaptureError(archive, "(archive)", f"not an uncompressed tar SigMF archive: {exc}") from None


def _delta_s(whole, fraction, whole0, fraction0):
    return (whole - whole0).total_seconds() + (fraction - fraction0)


def read_sigmf_source(base, carrier_hz: float, receiver_id: str = "", num_channels: int = NUM_CHANNELS,
                      data_path=None) -> tuple:
    """Check one SigMF recording against the contract and place its segments.

    Parameters
    ----------
    base : path-like
        Without extension: ``base.sigmf-meta`` + ``base.sigmf-data``, or else
        the archive ``base.sigmf``.  A path ending in ``.sigmf-meta`` is the
        metadata itself (``data_path`` then names the data file).
    carrier_hz : float
        The illuminator's carrier; every segment must be tuned to it.
    num_channels : int
        2 for a receiver's only recording, 1 for each of two.

    Returns
    -------
    source : SampleSource
    whole, fraction_s
        Its ``captures[0].core:datetime``, parsed.
    """
    from sigmf import sigmffile  # heavy import, only when reading captures

    base = os.fspath(base)
    if base.endswith(".sigmf-meta"):
        meta_path, archive = base, None
        data_path = os.fspath(data_path) if data_path is not None else base[:-len(".sigmf-meta")] + ".sigmf-data"
    else:
        meta_path, data_path, archive = base + ".sigmf-meta", base + ".sigmf-data", base + ".sigmf"
        if os.path.isfile(meta_path) or not os.path.isfile(archive):
            archive = None
    if archive is None:
        if not os.path.isfile(meta_path):
            raise CaptureError(meta_path, "(file)", f"recording metadata not found (receiver {receiver_id!r}; "
                                                    f"nor an archive {os.path.basename(base)}.sigmf)")
        if not os.path.isfile(data_path):
            raise CaptureError(data_path, "(file)", f"recording data not found (receiver {receiver_id!r})")
        try:
            with open(meta_path, "rb") as fh:
                text = fh.read()
        except OSError as exc:
            raise CaptureError(meta_path, "(file)", f"cannot read: {exc}") from None
        data_offset, size = 0, os.path.getsize(data_path)
    else:
        text, data_offset, size = _archive_members(archive)
        meta_path = data_path = archive
    raw = _load_json(meta_path, text)
    glob = raw["global"]

    # Checks that must precede sigmf, which fails on them with bare errors.
    datatype = glob.get("core:datatype")
    if not isinstance(datatype, str) or datatype not in DATATYPES:
        hint = " (SigMF spells 8-bit types without endianness: 'ci8')" if datatype == "ci8_le" else ""
        raise CaptureError(meta_path, "global.core:datatype",
                           f"expected one of {', '.join(DATATYPES)}, got {json.dumps(datatype)}{hint}")
    channels = glob.get("core:num_channels", 1 if "core:num_channels" not in glob and num_channels == 1 else None)
    if isinstance(channels, bool) or not isinstance(channels, int) or channels != num_channels:
        what = ("2 (reference, surveillance)" if num_channels == 2 else
                "1 (a receiver with two recordings, one per channel)")
        raise CaptureError(meta_path, "global.core:num_channels", f"expected {what}, got {json.dumps(channels)}")
    if "core:sample_rate" not in glob:
        raise CaptureError(meta_path, "global.core:sample_rate", "missing required field")
    rate = _number(meta_path, "global.core:sample_rate", glob["core:sample_rate"], positive=True)
    trailing = _count(meta_path, "global.core:trailing_bytes", glob.get("core:trailing_bytes", 0))
    captures = raw.get("captures")
    if not isinstance(captures, list) or not captures or not all(isinstance(c, dict) for c in captures):
        raise CaptureError(meta_path, "captures", "expected a non-empty list of capture segments")
    headers = [_count(meta_path, f"captures[{i}].core:header_bytes", c.get("core:header_bytes", 0))
               for i, c in enumerate(captures)]
    starts = []
    for i, c in enumerate(captures):
        start = c.get("core:sample_start")
        if isinstance(start, bool) or not isinstance(start, int) or start < 0 or (i == 0 and start != 0):
            raise CaptureError(meta_path, f"captures[{i}].core:sample_start",
                               f"expected {'0' if i == 0 else 'a non-negative integer'}, got {json.dumps(start)}")
        if i and start <= starts[-1]:
            raise CaptureError(meta_path, f"captures[{i}].core:sample_start",
                               f"{start} does not follow the previous segment's {starts[-1]} (SigMF: ascending)")
        starts.append(start)
    frame_bytes = DATATYPES[datatype] * num_channels
    where = "(size)" if archive is None else "(archive data member size)"
    payload = size - sum(headers) - trailing
    if payload < 0 or payload % frame_bytes:
        raise CaptureError(data_path, where, f"{size} bytes less {sum(headers)} header and {trailing} trailing bytes "
                                             f"is not a whole number of {frame_bytes}-byte frames "
                                             f"({datatype}, {num_channels} channel{'s' if num_channels > 1 else ''})")
    n_frames = payload // frame_bytes
    if n_frames == 0:
        raise CaptureError(data_path, where, "data file holds no samples")
    if starts[-1] >= n_frames:
        raise CaptureError(meta_path, f"captures[{len(starts) - 1}].core:sample_start",
                           f"{starts[-1]} is beyond the {n_frames} samples of the data")

    try:
        if archive is None:
            sigmffile.fromfile(meta_path, skip_checksum=True)
        else:
            sigmffile.fromarchive(archive, skip_checksum=True)
    except DtrackError:
        raise
    except Exception as exc:  # sigmf raises many types; the user needs one line
        raise CaptureError(meta_path, "(sigmf)", f"not a valid SigMF recording: "
                                                 f"{type(exc).__name__}: {exc}") from None

    cap0 = captures[0]
    for i, cap in enumerate(captures):
        if i and "core:frequency" not in cap:
            continue   # describes no retune
        if "core:frequency" not in cap:
            raise CaptureError(meta_path, "captures[0].core:frequency", "missing required field")
        freq = _number(meta_path, f"captures[{i}].core:frequency", cap["core:frequency"], positive=True)
        if abs(freq - carrier_hz) > 1e-3:  # 'equal': allow only float noise (1 mHz)
            what = "the illuminator's carrier_hz" if i == 0 else \
                "the illuminator's carrier_hz (a retune inside the recording)"
            raise CaptureError(meta_path, f"captures[{i}].core:frequency",
                               f"{freq:g} Hz differs from {what} {carrier_hz:g} Hz")
    if "core:datetime" not in cap0:
        raise CaptureError(meta_path, "captures[0].core:datetime", "missing required field")
    whole0, frac0 = parse_utc_datetime(cap0["core:datetime"], meta_path, "captures[0].core:datetime")

    # Place the segments on the timeline; gaps where the datetimes say so.
    tol = max(DATETIME_TOLERANCE_S, 0.5 / rate)
    counts = [b - a for a, b in zip(starts, starts[1:] + [n_frames])]
    pieces, gaps = [], []
    t, byte = 0, data_offset
    for i, (start, n) in enumerate(zip(starts, counts)):
        byte += headers[i]
        if i and "core:datetime" in captures[i]:
            field = f"captures[{i}].core:datetime"
            whole, frac = parse_utc_datetime(captures[i]["core:datetime"], meta_path, field)
            late = _delta_s(whole, frac, whole0, frac0) - t / rate
            if late < -tol:
                raise CaptureError(meta_path, field, f"{-late:.9g} s earlier than the samples before it end "
                                                     f"(segments may not overlap)")
            if late > tol:
                gap = max(1, int(round(late * rate)))
                gaps.append((t, t + gap))
                t += gap
        if pieces and pieces[-1][0] + pieces[-1][2] == t and pieces[-1][1] + pieces[-1][2] * frame_bytes == byte:
            pieces[-1] = (pieces[-1][0], pieces[-1][1], pieces[-1][2] + n)   # contiguous in time and file
        else:
            pieces.append((t, byte, n))
        t += n
        byte += n * frame_bytes
    freq0 = float(cap0["core:frequency"])
    source = SampleSource(os.fspath(meta_path), os.fspath(data_path), datatype, num_channels, rate, freq0,
                          cap0["core:datetime"], tuple(pieces), t, n_frames, len(captures), tuple(gaps),
                          archive is not None)
    return source, whole0, frac0


def read_recording_meta(meta_path, data_path, carrier_hz: float, receiver_id: str = ""):
    """Check one 2-channel recording (a meta/data pair) against the contract.

    Returns
    -------
    Recording
        With ``start_s = 0``; :func:`read_capture` sets the capture clock.
    whole, fraction_s
        Its ``core:datetime``, parsed.
    """
    src, whole, fraction = read_sigmf_source(os.fspath(meta_path), carrier_hz, receiver_id, NUM_CHANNELS,
                                             data_path=data_path)
    return _single(receiver_id, src), whole, fraction


def _single(receiver_id, src: SampleSource) -> Recording:
    return Recording(receiver_id, src.meta_path, src.data_path, src.datatype, src.sample_rate_hz, src.n_timeline,
                     src.frequency_hz, src.datetime, 0.0, (src,), (0,), src.gaps)


def _pair(receiver_id, ref, surv) -> tuple:
    """A receiver from two single-channel recordings, aligned by the later start."""
    (r, rw, rf), (s, sw, sf) = ref, surv
    if s.datatype != r.datatype:
        raise CaptureError(s.meta_path, "global.core:datatype",
                           f"{s.datatype} differs from the reference recording's {r.datatype} "
                           f"({os.path.basename(r.meta_path)}); both channels need one datatype")
    if abs(s.sample_rate_hz - r.sample_rate_hz) > 1e-9 * r.sample_rate_hz:
        raise CaptureError(s.meta_path, "global.core:sample_rate",
                           f"{s.sample_rate_hz:g} Hz differs from the reference recording's "
                           f"{r.sample_rate_hz:g} Hz ({os.path.basename(r.meta_path)})")
    fs = r.sample_rate_hz
    lead_s = _delta_s(sw, sf, rw, rf)   # > 0: the surveillance recording starts later
    lead = int(round(abs(lead_s) * fs))
    skips = (lead, 0) if lead_s >= 0 else (0, lead)
    n = min(r.n_timeline - skips[0], s.n_timeline - skips[1])
    if n <= 0:
        raise CaptureError(s.meta_path, "captures[0].core:datetime",
                           f"does not overlap the reference recording {os.path.basename(r.meta_path)} in time "
                           f"(starts {lead_s:+.6g} s from it)")
    gaps = sorted((max(a - k, 0), min(b - k, n)) for src, k in ((r, skips[0]), (s, skips[1]))
                  for a, b in src.gaps if b - k > 0 and a - k < n)
    merged = []
    for a, b in gaps:
        if merged and a <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    later, whole, frac = (s, sw, sf) if lead_s >= 0 else (r, rw, rf)
    rec = Recording(receiver_id, r.meta_path, r.data_path, r.datatype, fs, n, r.frequency_hz, later.datetime,
                    0.0, (r, s), skips, tuple(merged))
    return rec, whole, frac


def read_receiver_recording(folder, receiver, carrier_hz: float):
    """The :class:`Recording` of one site receiver (one or two SigMF recordings).

    Returns
    -------
    Recording, whole, fraction_s
        ``start_s = 0``; the ``core:datetime`` of its first sample, parsed.
    """
    folder = Path(folder)
    if isinstance(receiver.recording, RecordingPair):
        ref = read_sigmf_source(folder / receiver.recording.reference, carrier_hz, receiver.id, 1)
        surv = read_sigmf_source(folder / receiver.recording.surveillance, carrier_hz, receiver.id, 1)
        return _pair(receiver.id, ref, surv)
    src, whole, frac = read_sigmf_source(folder / receiver.recording, carrier_hz, receiver.id, NUM_CHANNELS)
    return _single(receiver.id, src), whole, frac


def recording_files(folder, site) -> list[Path]:
    """The recordings (``.sigmf-meta`` or ``.sigmf``) of a folder's receivers that exist."""
    folder = Path(folder)
    out = []
    for rx in site.receivers:
        names = [rx.recording] if isinstance(rx.recording, str) else \
            [rx.recording.reference, rx.recording.surveillance]
        for name in names:
            for path in (folder / f"{name}.sigmf-meta", folder / f"{name}.sigmf"):
                if path.exists():
                    out.append(path)
                    break
    return out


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
    parsed = [read_receiver_recording(folder, rx, site.illuminator_of(rx).carrier_hz) for rx in site.receivers]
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
    datatype : {"cf32_le", "ci16_le", "ci8"}
    sample_rate_hz, frequency_hz : float
    datetime_utc : str
        ``core:datetime`` of the first sample.
    scale : (float, float)
        Multipliers applied to (reference, surveillance) before integer
        rounding (ignored for ``cf32``); values are clipped to the type.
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
            top = 32767 if self.datatype == "ci16_le" else 127
            self.clipped += int(np.count_nonzero(np.abs(frame) > top))
            np.clip(frame, -top - 1, top, out=frame)
            frame = frame.astype("<i2" if self.datatype == "ci16_le" else "i1")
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
