"""The CSV contracts: dopplers.csv, truth.csv and track.csv.

Readers are strict (exact headers, finite numbers, known receivers, strictly
increasing times per receiver, line numbers in every error); writers are
atomic and refuse to overwrite inputs (:mod:`dtrack.io.atomic`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dtrack.errors import CsvFormatError
from dtrack.io.atomic import write_text_atomic

DOPPLER_COLUMNS = ("t_s", "receiver", "doppler_hz")
DOPPLER_COLUMNS_SNR = DOPPLER_COLUMNS + ("snr_db",)
TRUTH_COLUMNS_2D = ("t_s", "x_m", "y_m")
TRUTH_COLUMNS_3D = TRUTH_COLUMNS_2D + ("z_m",)
TRACK_COLUMNS_2D = ("t_s", "x_m", "y_m", "vx_mps", "vy_mps", "cov_xx", "cov_xy", "cov_yy")
TRACK_COLUMNS_3D = ("t_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
                    "cov_xx", "cov_xy", "cov_yy", "cov_xz", "cov_yz", "cov_zz")


@dataclass
class DopplerMeasurements:
    """Doppler measurements of several receivers, in time order.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Centre of each measurement's integration window, s.
    receiver : ndarray of str, shape (n,)
        Receiver id of each row.
    doppler_hz : ndarray, shape (n,)
    snr_db : ndarray, shape (n,), or None
    """

    t_s: np.ndarray
    receiver: np.ndarray
    doppler_hz: np.ndarray
    snr_db: np.ndarray | None = None

    def __post_init__(self):
        self.t_s = np.asarray(self.t_s, dtype=float)
        self.receiver = np.asarray(self.receiver, dtype=str)
        self.doppler_hz = np.asarray(self.doppler_hz, dtype=float)
        if self.snr_db is not None:
            self.snr_db = np.asarray(self.snr_db, dtype=float)
        order = np.lexsort((self.receiver, self.t_s))
        self.t_s, self.receiver, self.doppler_hz = self.t_s[order], self.receiver[order], self.doppler_hz[order]
        if self.snr_db is not None:
            self.snr_db = self.snr_db[order]

    def __len__(self):
        return len(self.t_s)

    def receiver_indices(self, receiver_ids) -> np.ndarray:
        """Index of each row's receiver in ``receiver_ids`` (site order)."""
        lookup = {r: i for i, r in enumerate(receiver_ids)}
        return np.array([lookup[r] for r in self.receiver], dtype=int)

    def for_receiver(self, receiver_id: str):
        """``(t_s, doppler_hz)`` of one receiver."""
        mask = self.receiver == receiver_id
        return self.t_s[mask], self.doppler_hz[mask]


@dataclass
class Truth:
    """Ground-truth trajectory: ``t_s`` (n,) and ``position_m`` (n, 2 or 3)."""

    t_s: np.ndarray
    position_m: np.ndarray

    @property
    def dim(self) -> int:
        return self.position_m.shape[1]


@dataclass
class Track:
    """A tracker's output: estimates with position covariance.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
    position_m : ndarray, shape (n, d), d = 2 or 3
    velocity_mps : ndarray, shape (n, d)
    covariance_m2 : ndarray, shape (n, d, d)
        Position covariance.
    extra : dict of str to ndarray
        Further columns (``latency_ms`` of the online track, say), written after
        the contract's columns.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    covariance_m2: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return self.position_m.shape[1]


# --------------------------------------------------------------------- reading

def _read_lines(path, kind):
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CsvFormatError(path, "(file)", f"{kind} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CsvFormatError(path, "(file)", f"cannot read: {exc}") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise CsvFormatError(path, "(file)", "file is empty (expected a header and rows)")
    return lines


def _check_header(path, line, allowed):
    header = tuple(c.strip() for c in line.split(","))
    for columns in allowed:
        if header == columns:
            return columns
    expected = " or ".join(",".join(c) for c in allowed)
    raise CsvFormatError(path, "header", f"expected {expected!r}, got {line!r}", line=1)


def _float(path, lineno, column, text):
    try:
        value = float(text)
    except ValueError:
        raise CsvFormatError(path, column, f"expected a number, got {text!r}", line=lineno) from None
    if not math.isfinite(value):
        raise CsvFormatError(path, column, f"expected a finite number, got {text!r}", line=lineno)
    return value


def _rows(path, lines, columns):
    if len(lines) < 2:
        raise CsvFormatError(path, "(file)", "no data rows after the header")
    for lineno, line in enumerate(lines[1:], start=2):
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != len(columns):
            raise CsvFormatError(path, "(row)", f"expected {len(columns)} fields ({','.join(columns)}), "
                                 f"got {len(cells)}", line=lineno)
        yield lineno, cells


def read_dopplers(path, receiver_ids=None) -> DopplerMeasurements:
    """Read dopplers.csv strictly.

    Parameters
    ----------
    path : path-like
    receiver_ids : iterable of str, optional
        The site's receiver ids; a row naming another is an error.

    Raises
    ------
    CsvFormatError
        Wrong header, malformed or non-finite number, unknown receiver, times
        not strictly increasing for a receiver, empty file.
    """
    path = os.fspath(path)
    lines = _read_lines(path, "dopplers.csv")
    columns = _check_header(path, lines[0], (DOPPLER_COLUMNS, DOPPLER_COLUMNS_SNR))
    known = None if receiver_ids is None else set(receiver_ids)
    t, rx, f, snr = [], [], [], []
    last = {}
    for lineno, cells in _rows(path, lines, columns):
        t_s = _float(path, lineno, "t_s", cells[0])
        receiver = cells[1]
        if not receiver:
            raise CsvFormatError(path, "receiver", "empty receiver id", line=lineno)
        if known is not None and receiver not in known:
            raise CsvFormatError(path, "receiver", f"unknown receiver {receiver!r} "
                                 f"(site.json has {', '.join(sorted(known))})", line=lineno)
        if receiver in last and t_s <= last[receiver]:
            what = "duplicate" if t_s == last[receiver] else "decreasing"
            raise CsvFormatError(path, "t_s", f"{what} time {cells[0]} for receiver {receiver!r} "
                                 f"(times must increase strictly per receiver)", line=lineno)
        last[receiver] = t_s
        t.append(t_s)
        rx.append(receiver)
        f.append(_float(path, lineno, "doppler_hz", cells[2]))
        if len(columns) == 4:
            snr.append(_float(path, lineno, "snr_db", cells[3]))
    return DopplerMeasurements(np.array(t), np.array(rx), np.array(f), np.array(snr) if snr else None)


def _read_numeric(path, kind, allowed):
    lines = _read_lines(path, kind)
    columns = _check_header(path, lines[0], allowed)
    data = np.array([[_float(path, lineno, c, v) for c, v in zip(columns, cells)]
                     for lineno, cells in _rows(path, lines, columns)])
    dt = np.diff(data[:, 0])
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        lineno = int(bad[0]) + 3
        raise CsvFormatError(path, "t_s", "times must increase strictly "
                             f"({data[bad[0] + 1, 0]} after {data[bad[0], 0]})", line=lineno)
    return columns, data


def read_truth(path) -> Truth:
    """Read truth.csv strictly (``t_s,x_m,y_m`` or ``t_s,x_m,y_m,z_m``)."""
    path = os.fspath(path)
    columns, data = _read_numeric(path, "truth.csv", (TRUTH_COLUMNS_2D, TRUTH_COLUMNS_3D))
    return Truth(data[:, 0], data[:, 1:])


def read_track(path) -> Track:
    """Read a track.csv written by dtrack (or by anyone following the contract).

    Columns after the contract's are kept in ``Track.extra``.
    """
    path = os.fspath(path)
    lines = _read_lines(path, "track.csv")
    header = tuple(c.strip() for c in lines[0].split(","))
    for base in (TRACK_COLUMNS_3D, TRACK_COLUMNS_2D):
        if header[:len(base)] == base:
            break
    else:
        raise CsvFormatError(path, "header", "expected a header starting with "
                             f"{','.join(TRACK_COLUMNS_2D)!r} or {','.join(TRACK_COLUMNS_3D)!r}", line=1)
    columns, data = _read_numeric(path, "track.csv", (header,))
    d = 3 if base is TRACK_COLUMNS_3D else 2
    col = {c: data[:, i] for i, c in enumerate(columns)}
    names = "xyz"[:d]
    cov = np.empty((len(data), d, d))
    for i in range(d):
        for j in range(i, d):
            key = f"cov_{names[min(i, j)]}{names[max(i, j)]}"
            cov[:, i, j] = cov[:, j, i] = col[key]
    return Track(col["t_s"], np.stack([col[f"{a}_m"] for a in names], axis=1),
                 np.stack([col[f"v{a}_mps"] for a in names], axis=1), cov,
                 {c: col[c] for c in columns[len(base):]})


# --------------------------------------------------------------------- writing

def write_dopplers(path, measurements: DopplerMeasurements, protected=()) -> None:
    """Write dopplers.csv atomically (``snr_db`` when known)."""
    m = measurements
    with_snr = m.snr_db is not None
    out = [",".join(DOPPLER_COLUMNS_SNR if with_snr else DOPPLER_COLUMNS)]
    for i in range(len(m)):
        row = f"{m.t_s[i]:.6f},{m.receiver[i]},{m.doppler_hz[i]:.6f}"
        if with_snr:
            row += f",{m.snr_db[i]:.3f}"
        out.append(row)
    write_text_atomic(path, "\n".join(out) + "\n", protected)


def write_truth(path, truth: Truth, protected=()) -> None:
    """Write truth.csv atomically."""
    cols = TRUTH_COLUMNS_3D if truth.dim == 3 else TRUTH_COLUMNS_2D
    data = np.column_stack([truth.t_s, truth.position_m])
    lines = [",".join(cols)] + [",".join(f"{v:.6f}" for v in row) for row in data]
    write_text_atomic(path, "\n".join(lines) + "\n", protected)


def write_track(path, track: Track, protected=()) -> None:
    """Write track.csv atomically: the contract's columns, then ``extra``."""
    d = track.dim
    cols = list(TRACK_COLUMNS_3D if d == 3 else TRACK_COLUMNS_2D)
    c = track.covariance_m2
    if d == 2:
        cov = [c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]]
    else:
        cov = [c[:, 0, 0], c[:, 0, 1], c[:, 1, 1], c[:, 0, 2], c[:, 1, 2], c[:, 2, 2]]
    blocks = [track.t_s[:, None], track.position_m, track.velocity_mps, np.column_stack(cov)]
    for name, values in track.extra.items():
        cols.append(name)
        blocks.append(np.asarray(values, dtype=float)[:, None])
    data = np.column_stack(blocks)
    lines = [",".join(cols)] + [",".join(f"{v:.9g}" for v in row) for row in data]
    write_text_atomic(path, "\n".join(lines) + "\n", protected)
