"""site.json: geometry and radio parameters of a capture (format dtrack-site/1).

Read strictly: every key is checked for presence, type and finiteness, unknown
keys are errors, and each error names the file and the field.  The JSON
itself is read by :func:`dtrack.io.strict.load_json` (no NaN literals, no
duplicate keys, bounded nesting and integers); ids follow
:func:`dtrack.io.strict.id_problem`.  :func:`write_site` checks what it
writes with the same parser, so a written site.json always reads back.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field, fields
from datetime import datetime
from pathlib import Path

import numpy as np

from dtrack.errors import OutputError, SiteError, UnknownIdError
from dtrack.geometry import wavelength_m
from dtrack.io.atomic import write_text_atomic
from dtrack.io.strict import JsonProblem, id_problem, json_number, load_json, shown_json

SITE_FORMAT = "dtrack-site/1"

#: Carriers a passive radar can use, Hz (LTE downlinks are 0.4-6 GHz).
CARRIER_RANGE_HZ = (1e6, 1e11)


@dataclass(frozen=True)
class Origin:
    """Geodetic point (WGS-84) of the ENU frame's origin."""

    lat_deg: float
    lon_deg: float
    alt_m: float


class _ValueEquality:
    """Equality by value for frozen dataclasses holding arrays.

    The generated ``__eq__`` compares fields as tuples, and ``array == array``
    inside a tuple comparison raises ("truth value of an array is
    ambiguous"); here arrays compare with :func:`numpy.array_equal`.
    """

    def __eq__(self, other):
        if other.__class__ is not self.__class__:
            return NotImplemented
        for f in fields(self):
            if not f.compare:
                continue
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    def __hash__(self):
        return hash(tuple(tuple(np.ravel(v).tolist()) if isinstance(v, np.ndarray) else v
                          for v in (getattr(self, f.name) for f in fields(self) if f.compare)
                          if not isinstance(v, dict)))


@dataclass(frozen=True, eq=False)
class Illuminator(_ValueEquality):
    """An LTE base station: position (ENU, m) and downlink carrier (Hz)."""

    id: str
    position_m: np.ndarray
    carrier_hz: float

    @property
    def wavelength_m(self) -> float:
        return float(wavelength_m(self.carrier_hz))


@dataclass(frozen=True)
class RecordingPair:
    """Two single-channel recordings of one receiver (since format 1.1).

    Base names (in the capture folder) of the reference and the surveillance
    recording; two SDRs, or a recorder that writes one file per channel.
    """

    reference: str
    surveillance: str

    def to_json(self) -> dict:
        return {"reference": self.reference, "surveillance": self.surveillance}


@dataclass(frozen=True, eq=False)
class Receiver(_ValueEquality):
    """A two-channel receiver listening to one illuminator.

    ``recording`` is the base name of one 2-channel recording, or a
    :class:`RecordingPair` of two single-channel ones.
    """

    id: str
    position_m: np.ndarray
    illuminator: str
    recording: "str | RecordingPair"
    #: ``dtrack live``'s settings for this receiver (its ``"live"`` object,
    #: checked by :mod:`dtrack.live.config`); not part of a capture's site.
    live: dict | None = field(default=None, compare=False)


@dataclass(frozen=True)
class ReceiverArrays:
    """Per-receiver geometry as arrays, in receiver order.

    A class, not a tuple, on purpose: every geometry function takes
    ``(illuminator, receiver)``, and unpacking positionally would invite
    swapping them; read the fields by name.

    Attributes
    ----------
    illuminator_m : ndarray, shape (n_rx, 3)
        The position of each receiver's illuminator, ENU m.
    receiver_m : ndarray, shape (n_rx, 3)
        ENU m.
    wavelength_m : ndarray, shape (n_rx,)
        Of each receiver's illuminator's carrier.
    """

    illuminator_m: np.ndarray
    receiver_m: np.ndarray
    wavelength_m: np.ndarray


@dataclass(frozen=True, eq=False)
class Site(_ValueEquality):
    """The geometry of a capture.

    Attributes
    ----------
    illuminators : dict of str to Illuminator
        In file order.
    receivers : tuple of Receiver
        In file order; this order indexes receivers everywhere in dtrack.
    target_altitude_m : float or None
        Known flight altitude (2-D tracking) or ``None`` (3-D may be possible).
    origin : Origin or None
    t0_utc : str or None
        For a case without recordings, the ISO 8601 UTC instant that
        ``t_s = 0`` stands for (format 1.1), as written.
    """

    illuminators: dict
    receivers: tuple
    target_altitude_m: float | None = None
    origin: Origin | None = None
    frame: str = "enu"
    path: str | None = field(default=None, compare=False)
    t0_utc: str | None = None

    @property
    def receiver_ids(self) -> list[str]:
        return [r.id for r in self.receivers]

    def receiver_index(self, receiver_id: str) -> int:
        """Index of a receiver in site order (:class:`UnknownIdError` for an id the site lacks)."""
        ids = self.receiver_ids
        if receiver_id not in ids:
            raise UnknownIdError(f"{self.path or 'site'}: unknown receiver {receiver_id!r} "
                                 f"(the site has {', '.join(ids)})")
        return ids.index(receiver_id)

    def illuminator_of(self, receiver) -> Illuminator:
        """The illuminator of a :class:`Receiver` (or of a receiver id)."""
        if isinstance(receiver, str):
            receiver = self.receivers[self.receiver_index(receiver)]
        name = getattr(receiver, "illuminator", None)
        if name not in self.illuminators:
            raise UnknownIdError(f"{self.path or 'site'}: unknown illuminator {name!r} "
                                 f"(the site has {', '.join(self.illuminators)})")
        return self.illuminators[name]

    def receiver_arrays(self) -> ReceiverArrays:
        """Per-receiver illuminator and receiver positions and wavelengths (by name)."""
        return ReceiverArrays(
            illuminator_m=np.array([self.illuminator_of(r).position_m for r in self.receivers]),
            receiver_m=np.array([r.position_m for r in self.receivers]),
            wavelength_m=np.array([self.illuminator_of(r).wavelength_m for r in self.receivers]))

    @property
    def is_planar(self) -> bool:
        """True when the altitude is known and x, y are estimated."""
        return self.target_altitude_m is not None

    def to_json_dict(self) -> dict:
        out = {"format": SITE_FORMAT, "frame": self.frame}
        if self.origin is not None:
            out["origin"] = {"lat_deg": self.origin.lat_deg, "lon_deg": self.origin.lon_deg,
                             "alt_m": self.origin.alt_m}
        if self.target_altitude_m is not None:
            out["target_altitude_m"] = self.target_altitude_m
        if self.t0_utc is not None:
            out["t0_utc"] = self.t0_utc
        out["illuminators"] = [
            {"id": i.id, "position_m": [float(x) for x in i.position_m], "carrier_hz": i.carrier_hz}
            for i in self.illuminators.values()
        ]
        out["receivers"] = [
            {"id": r.id, "position_m": [float(x) for x in r.position_m],
             "illuminator": r.illuminator,
             "recording": r.recording if isinstance(r.recording, str) else r.recording.to_json()}
            for r in self.receivers
        ]
        return out


_TOP_KEYS = {"format", "frame", "origin", "target_altitude_m", "t0_utc", "illuminators", "receivers"}
_ORIGIN_KEYS = {"lat_deg", "lon_deg", "alt_m"}
_ILLUMINATOR_KEYS = {"id", "position_m", "carrier_hz"}
_RECEIVER_KEYS = {"id", "position_m", "illuminator", "recording", "live"}
_PAIR_KEYS = {"reference", "surveillance"}


# ISO 8601 in UTC: a date, a time to the second, any sub-second digits, and Z
# (or +00:00); SigMF's core:datetime is the same with the Z.
_UTC_RE = re.compile(r"^(\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2})(?:\.(\d+))?(?:Z|\+00:00)$")


def parse_utc(text) -> np.datetime64:
    """An ISO 8601 UTC instant (``2026-03-14T10:00:00.250Z``) as ``datetime64[ns]``.

    Raises
    ------
    ValueError
        Not a string of that form (a local time, another offset, no seconds,
        an impossible date), with the reason.
    """
    if not isinstance(text, str):
        raise ValueError(f"expected an ISO 8601 UTC string, got {json.dumps(text)}")
    m = _UTC_RE.match(text)
    if not m:
        raise ValueError(f"expected ISO 8601 UTC like '2026-03-14T10:00:00.000Z' (with the Z), got {text!r}")
    try:
        datetime.strptime(m.group(1), "%Y-%m-%dT%H:%M:%S")
    except ValueError as exc:
        raise ValueError(f"invalid date or time {text!r}: {exc}") from None
    frac = (m.group(2) or "")[:9].ljust(9, "0")   # nanoseconds (more digits are truncated)
    return np.datetime64(m.group(1), "ns") + np.timedelta64(int(frac), "ns")


def utc_times(t0_utc: str, t_s, unit: str = "us") -> np.ndarray:
    """ISO 8601 UTC strings of the instants ``t_s`` (s after ``t0_utc``), e.g. for time_utc columns.

    Parameters
    ----------
    t0_utc : str
        ISO 8601 UTC instant of ``t_s = 0`` (:func:`parse_utc`).
    t_s : array_like
        Seconds on the capture clock.
    unit : {"s", "ms", "us", "ns"}
        Last digit written (``ms``: ``...T10:00:01.250Z``).

    Returns
    -------
    ndarray of str
        ``YYYY-MM-DDTHH:MM:SS.fffZ``-style strings, rounded to ``unit``.

    Examples
    --------
    >>> utc_times("2026-03-14T10:00:00Z", [0.0, 1.25], "ms").tolist()
    ['2026-03-14T10:00:00.000Z', '2026-03-14T10:00:01.250Z']
    """
    t0 = parse_utc(t0_utc)
    offsets = np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    stamps = t0 + offsets
    step = np.timedelta64(1, unit).astype("timedelta64[ns]").astype(np.int64)
    rounded = ((stamps.astype(np.int64) + step // 2) // step * step).astype("datetime64[ns]")
    return np.char.add(np.datetime_as_string(rounded, unit=unit), "Z")


def _check_keys(path, where, obj, required, allowed):
    if not isinstance(obj, dict):
        raise SiteError(path, where or "(top level)", f"expected a JSON object, got {type(obj).__name__}")
    prefix = f"{where}." if where else ""
    for key in sorted(required - obj.keys()):
        raise SiteError(path, f"{prefix}{key}", "missing required field")
    for key in sorted(obj.keys() - allowed):
        raise SiteError(path, f"{prefix}{key}", f"unknown field (allowed: {', '.join(sorted(allowed))})")


def _number(path, where, value, positive=False):
    number, problem = json_number(value, positive)
    if problem:
        raise SiteError(path, where, problem)
    return number


def _identifier(path, where, value):
    if not isinstance(value, str) or not value:
        raise SiteError(path, where, f"expected a non-empty string, got {shown_json(value)}")
    problem = id_problem(value)
    if problem:
        raise SiteError(path, where, f"{problem} (ids may not hold commas, control characters, line "
                                     "breaks or surrounding spaces)")
    return value


def _position(path, where, value):
    if not isinstance(value, list) or len(value) not in (2, 3):
        raise SiteError(path, where, f"expected [x, y] or [x, y, z] in metres, got {shown_json(value)}")
    xyz = [_number(path, f"{where}[{i}]", v) for i, v in enumerate(value)]
    if len(xyz) == 2:
        xyz.append(0.0)
    return np.array(xyz, dtype=float)


def _base_name(path, where, value):
    if (not isinstance(value, str) or not value or "/" in value or "\\" in value or value in (".", "..")
            or id_problem(value) is not None):
        raise SiteError(path, where, "expected a base file name without directories, control characters "
                                     f"or surrounding spaces, got {shown_json(value)}")
    return value


def _recording(path, where, value):
    """A base name, or ``{"reference": ..., "surveillance": ...}`` (format 1.1)."""
    if isinstance(value, dict):
        _check_keys(path, where, value, _PAIR_KEYS, _PAIR_KEYS)
        ref = _base_name(path, f"{where}.reference", value["reference"])
        surv = _base_name(path, f"{where}.surveillance", value["surveillance"])
        if ref == surv:
            raise SiteError(path, f"{where}.surveillance", f"the same recording {ref!r} as the reference")
        return RecordingPair(ref, surv)
    return _base_name(path, where, value)


def parse_site(obj, path="site.json") -> Site:
    """Check a parsed site.json object and build a :class:`Site`.

    Raises
    ------
    SiteError
        On any violation of the format, naming the field.
    """
    path = os.fspath(path)
    _check_keys(path, "", obj, {"format", "frame", "illuminators", "receivers"}, _TOP_KEYS)
    if obj["format"] != SITE_FORMAT:
        raise SiteError(path, "format", f"expected {SITE_FORMAT!r}, got {shown_json(obj['format'])}")
    if obj["frame"] != "enu":
        raise SiteError(path, "frame", f"expected 'enu', got {shown_json(obj['frame'])}")

    origin = None
    if "origin" in obj:
        o = obj["origin"]
        _check_keys(path, "origin", o, _ORIGIN_KEYS, _ORIGIN_KEYS)
        lat = _number(path, "origin.lat_deg", o["lat_deg"])
        lon = _number(path, "origin.lon_deg", o["lon_deg"])
        if not -90.0 <= lat <= 90.0:
            raise SiteError(path, "origin.lat_deg", f"expected a latitude in [-90, 90], got {lat}")
        if not -180.0 <= lon <= 180.0:
            raise SiteError(path, "origin.lon_deg", f"expected a longitude in [-180, 180], got {lon}")
        origin = Origin(lat, lon, _number(path, "origin.alt_m", o["alt_m"]))

    t0_utc = None
    if "t0_utc" in obj:
        try:
            parse_utc(obj["t0_utc"])
        except ValueError as exc:
            raise SiteError(path, "t0_utc", str(exc)) from None
        t0_utc = obj["t0_utc"]

    altitude = None
    if "target_altitude_m" in obj:
        altitude = _number(path, "target_altitude_m", obj["target_altitude_m"])
        if altitude < 0:
            # a drone below the frame's origin is a sign slip, not a flight
            raise SiteError(path, "target_altitude_m", f"expected a height >= 0 m above the frame's "
                                                       f"origin, got {altitude:g}")

    ills = obj["illuminators"]
    if not isinstance(ills, list) or not ills:
        raise SiteError(path, "illuminators", "expected a non-empty list")
    illuminators = {}
    for i, entry in enumerate(ills):
        where = f"illuminators[{i}]"
        _check_keys(path, where, entry, _ILLUMINATOR_KEYS, _ILLUMINATOR_KEYS)
        ident = _identifier(path, f"{where}.id", entry["id"])
        if ident in illuminators:
            raise SiteError(path, f"{where}.id", f"duplicate illuminator id {ident!r}")
        carrier = _number(path, f"{where}.carrier_hz", entry["carrier_hz"], positive=True)
        if not CARRIER_RANGE_HZ[0] <= carrier <= CARRIER_RANGE_HZ[1]:
            # 1850 is 1.85 GHz written in MHz: a unit slip, not a radio
            raise SiteError(path, f"{where}.carrier_hz", f"{carrier:g} Hz is not a radio carrier "
                            f"(expected {CARRIER_RANGE_HZ[0]:g} to {CARRIER_RANGE_HZ[1]:g} Hz; in Hz, not MHz)")
        illuminators[ident] = Illuminator(
            ident, _position(path, f"{where}.position_m", entry["position_m"]), carrier)

    rxs = obj["receivers"]
    if not isinstance(rxs, list) or not rxs:
        raise SiteError(path, "receivers", "expected a non-empty list")
    receivers = []
    seen, recordings = set(), {}
    for i, entry in enumerate(rxs):
        where = f"receivers[{i}]"
        _check_keys(path, where, entry, _RECEIVER_KEYS - {"live"}, _RECEIVER_KEYS)
        live = entry.get("live")
        if live is not None and not isinstance(live, dict):
            raise SiteError(path, f"{where}.live", "expected an object (dtrack live's settings)")
        ident = _identifier(path, f"{where}.id", entry["id"])
        if ident in seen:
            raise SiteError(path, f"{where}.id", f"duplicate receiver id {ident!r}")
        seen.add(ident)
        ill = entry["illuminator"]
        if not isinstance(ill, str) or ill not in illuminators:
            raise SiteError(path, f"{where}.illuminator",
                            f"unknown illuminator {shown_json(ill)} (known: {', '.join(illuminators)})")
        rec = _recording(path, f"{where}.recording", entry["recording"])
        # A two-recording receiver's reference may be shared (a KrakenSDR:
        # one reference channel, several surveillance channels); nothing else.
        names = [(rec, "recording")] if isinstance(rec, str) else \
            [(rec.reference, "reference"), (rec.surveillance, "surveillance")]
        for name, role in names:
            field_name = f"{where}.recording" + ("" if role == "recording" else f".{role}")
            other = recordings.get(name)
            if other is not None and not (role == "reference" and other == "reference"):
                raise SiteError(path, field_name, f"recording {name!r} is used by two receivers"
                                                  + ("" if role == "reference" else
                                                     " (only a reference recording may be shared)"))
            recordings[name] = role
        receivers.append(Receiver(ident, _position(path, f"{where}.position_m", entry["position_m"]), ill, rec,
                                  live))

    return Site(illuminators, tuple(receivers), altitude, origin, "enu", path, t0_utc)


def read_site(path) -> Site:
    """Read and check a site.json file (or the site.json of a case folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "site.json"
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SiteError(path, "(file)", "file not found") from None
    except IsADirectoryError:
        raise SiteError(path, "(file)", "is a folder, not a file") from None
    except (OSError, ValueError) as exc:
        raise SiteError(path, "(file)", f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        obj = load_json(data)
    except JsonProblem as exc:
        raise SiteError(path, exc.field, exc.message) from None
    return parse_site(obj, path)


def write_site(path, site: Site, protected=()) -> None:
    """Write site.json atomically (never over a path in ``protected``).

    Raises
    ------
    OutputError
        When the file would not read back (an id with a comma, a NaN
        position): checked with the reader's own parser before writing.
    """
    try:
        text = json.dumps(site.to_json_dict(), indent=2, allow_nan=False) + "\n"
        parse_site(load_json(text), path)
    except (SiteError, ValueError, TypeError, AttributeError, JsonProblem) as exc:
        raise OutputError(f"{path}: refusing to write a site.json that would not read back: {exc}") from None
    write_text_atomic(path, text, protected)
