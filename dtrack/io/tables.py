"""The CSV contracts: dopplers.csv, detections.csv, truth.csv, track.csv, tracks.csv (and truths.csv).

The objects they hold live in :mod:`dtrack.types`.  Readers are strict
(exact headers, finite ASCII decimal numbers (:func:`dtrack.io.strict.parse_number`:
not ``1_0.5``, not other scripts' digits), known receivers with valid ids,
strictly increasing times per receiver, time order in detections.csv, line
numbers in every error); writers are atomic, refuse to overwrite inputs
(:mod:`dtrack.io.atomic`) and parse what they are about to write with their
reader's own code, so that every written file reads back: a NaN covariance
or an id with a comma is an :class:`~dtrack.errors.OutputError`, not a file
that its reader rejects later.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dtrack.errors import ArgumentError, CsvFormatError, OutputError
from dtrack.io.atomic import write_text_atomic
from dtrack.io.strict import NUMBER_RE, id_problem, parse_number
from dtrack.types import Detections, DopplerMeasurements, Track, Tracks, Truth

__all__ = ["Detections", "DopplerMeasurements", "Track", "Truth", "read_detections", "read_dopplers",
           "read_track", "read_tracks", "read_truth", "read_truths", "write_detections", "write_dopplers",
           "write_track", "write_tracks", "write_truth", "write_truths"]

DOPPLER_COLUMNS = ("t_s", "receiver", "doppler_hz")
DOPPLER_COLUMNS_SNR = DOPPLER_COLUMNS + ("snr_db",)
DETECTION_COLUMNS = DOPPLER_COLUMNS_SNR
TRUTH_COLUMNS_2D = ("t_s", "x_m", "y_m")
TRUTH_COLUMNS_3D = TRUTH_COLUMNS_2D + ("z_m",)
TRACK_COLUMNS_2D = ("t_s", "x_m", "y_m", "vx_mps", "vy_mps", "cov_xx", "cov_xy", "cov_yy")
TRACK_COLUMNS_3D = ("t_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
                    "cov_xx", "cov_xy", "cov_yy", "cov_xz", "cov_yz", "cov_zz")
#: First column of tracks.csv (contract 1.1) and of truths.csv (dtrack's simulators): the mover's id.
TARGET_COLUMN = "target"
#: Optional column after the contract's (since 1.1): ISO 8601 UTC of each row.
TIME_UTC_COLUMN = "time_utc"
#: hypotheses.csv (not in the contract; docs/backend.md): the live hypotheses per causal instant.
HYPOTHESIS_COLUMNS_2D = ("t_s", "hypothesis", "emitted", "weight", "x_m", "y_m")
HYPOTHESIS_COLUMNS_3D = HYPOTHESIS_COLUMNS_2D + ("z_m",)


# --------------------------------------------------------------------- reading

def _read_lines(path, kind):
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CsvFormatError(path, "(file)", f"{kind} not found") from None
    except IsADirectoryError:
        raise CsvFormatError(path, "(file)", "is a folder, not a file") from None
    except (OSError, ValueError) as exc:
        raise CsvFormatError(path, "(file)", f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CsvFormatError(path, "(file)", f"not UTF-8 text (byte {exc.start})") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    return _split_lines(path, text)


def _split_lines(path, text):
    # only \n, \r\n and \r end a CSV row (str.splitlines would also split on
    # \x1c, \x85, \u2028 ... inside a cell)
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise CsvFormatError(path, "(file)", "file is empty (expected a header and rows)")
    return lines


def _shown(text: str) -> str:
    return repr(text if len(text) <= 60 else text[:57] + "...")


def _check_header(path, line, allowed):
    header = tuple(c.strip() for c in line.split(","))
    for columns in allowed:
        if header == columns:
            return columns
    expected = " or ".join(",".join(c) for c in allowed)
    raise CsvFormatError(path, "header", f"expected {expected!r}, got {_shown(line)}", line=1)


def _float(path, lineno, column, text):
    value = parse_number(text)
    if value is None:
        if NUMBER_RE.fullmatch(text) or text.lower().lstrip("+-") in ("nan", "inf", "infinity"):
            raise CsvFormatError(path, column, f"expected a finite number, got {_shown(text)}", line=lineno)
        raise CsvFormatError(path, column, f"expected a number (ASCII digits, like -1.25e3), got {_shown(text)}",
                             line=lineno)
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


def _receiver(path, lineno, text, known):
    """A receiver id cell: not empty, and one of ``known`` (when given)."""
    if not text:
        raise CsvFormatError(path, "receiver", "empty receiver id", line=lineno)
    if known is not None and text not in known:
        raise CsvFormatError(path, "receiver", f"unknown receiver {_shown(text)} "
                             f"(site.json has {', '.join(sorted(known))})", line=lineno)
    problem = id_problem(text)
    if problem:
        raise CsvFormatError(path, "receiver", problem, line=lineno)
    return text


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
    return _parse_dopplers(path, _read_lines(path, "dopplers.csv"), receiver_ids)


def _measurement_rows(path, lines, columns, receiver_ids):
    """The rows of a dopplers.csv or detections.csv, parsed cell by cell.

    Yields ``(lineno, t_text, t_s, receiver, doppler_hz, snr_db)``;
    ``snr_db`` is None where the header has no ``snr_db`` column.  The
    ordering rules, which differ between the two files, are the caller's.
    """
    known = None if receiver_ids is None else set(receiver_ids)
    has_snr = "snr_db" in columns
    for lineno, cells in _rows(path, lines, columns):
        yield (lineno, cells[0],
               _float(path, lineno, "t_s", cells[0]),
               _receiver(path, lineno, cells[1], known),
               _float(path, lineno, "doppler_hz", cells[2]),
               _float(path, lineno, "snr_db", cells[3]) if has_snr else None)


def _parse_dopplers(path, lines, receiver_ids=None) -> DopplerMeasurements:
    columns = _check_header(path, lines[0], (DOPPLER_COLUMNS, DOPPLER_COLUMNS_SNR))
    t, rx, f, snr = [], [], [], []
    last = {}
    for lineno, t_text, t_s, receiver, doppler_hz, snr_db in _measurement_rows(
            path, lines, columns, receiver_ids):
        if receiver in last and t_s <= last[receiver]:
            what = "duplicate" if t_s == last[receiver] else "decreasing"
            raise CsvFormatError(path, "t_s", f"{what} time {t_text} for receiver {receiver!r} "
                                 f"(times must increase strictly per receiver)", line=lineno)
        last[receiver] = t_s
        t.append(t_s)
        rx.append(receiver)
        f.append(doppler_hz)
        snr.append(snr_db)
    return DopplerMeasurements(np.array(t), np.array(rx), np.array(f),
                               np.array(snr) if len(columns) == 4 else None)


def read_detections(path, receiver_ids=None) -> Detections:
    """Read detections.csv strictly (contract 1.1).

    Header ``t_s,receiver,doppler_hz,snr_db``; zero, one or several rows per
    receiver and instant, ordered by ``t_s``.  A header without rows is a
    valid file (nothing was detected).

    Parameters
    ----------
    path : path-like
    receiver_ids : iterable of str, optional
        The site's receiver ids; a row naming another is an error.

    Raises
    ------
    CsvFormatError
        Wrong header, malformed or non-finite number, empty or unknown
        receiver, a time earlier than the row before, empty file.
    """
    path = os.fspath(path)
    return _parse_detections(path, _read_lines(path, "detections.csv"), receiver_ids)


def _parse_detections(path, lines, receiver_ids=None) -> Detections:
    columns = _check_header(path, lines[0], (DETECTION_COLUMNS,))
    t, rx, f, snr = [], [], [], []
    rows = _measurement_rows(path, lines, columns, receiver_ids) if len(lines) > 1 else ()
    for lineno, t_text, t_s, receiver, doppler_hz, snr_db in rows:
        if t and t_s < t[-1]:
            raise CsvFormatError(path, "t_s", f"decreasing time {t_text} after {t[-1]!r} "
                                 "(rows must be ordered by t_s)", line=lineno)
        t.append(t_s)
        rx.append(receiver)
        f.append(doppler_hz)
        snr.append(snr_db)
    return Detections(np.array(t, dtype=float), np.array(rx, dtype=str), np.array(f, dtype=float),
                      np.array(snr, dtype=float))


def _read_numeric(path, lines, allowed):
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
    return _parse_truth(path, _read_lines(path, "truth.csv"))


def _parse_truth(path, lines) -> Truth:
    columns, data = _read_numeric(path, lines, (TRUTH_COLUMNS_2D, TRUTH_COLUMNS_3D))
    return Truth(data[:, 0], data[:, 1:])


def read_track(path) -> Track:
    """Read a track.csv written by dtrack (or by anyone following the contract).

    Columns after the contract's are kept in ``Track.extra``: numbers, except
    ``time_utc`` (ISO 8601 UTC of each row, when the capture's start is
    known), kept as strings.
    """
    path = os.fspath(path)
    return _parse_track(path, _read_lines(path, "track.csv"))


def _parse_track(path, lines) -> Track:
    header = tuple(c.strip() for c in lines[0].split(","))
    for base in (TRACK_COLUMNS_3D, TRACK_COLUMNS_2D):
        if header[:len(base)] == base:
            break
    else:
        raise CsvFormatError(path, "header", "expected a header starting with "
                             f"{','.join(TRACK_COLUMNS_2D)!r} or {','.join(TRACK_COLUMNS_3D)!r}", line=1)
    extra = header[len(base):]
    for name in extra:
        problem = id_problem(name) if name else "empty column name"
        if problem or name in base or extra.count(name) > 1:
            raise CsvFormatError(path, "header", f"column {_shown(name)}: "
                                 f"{problem or 'a column name given twice'}", line=1)
    times = None
    if TIME_UTC_COLUMN in extra:
        times, lines = _split_time_utc(path, lines, header.index(TIME_UTC_COLUMN), len(header))
        header = tuple(c for c in header if c != TIME_UTC_COLUMN)
    columns, data = _read_numeric(path, lines, (header,))
    d = 3 if base is TRACK_COLUMNS_3D else 2
    col = {c: data[:, i] for i, c in enumerate(columns)}
    names = "xyz"[:d]
    cov = np.empty((len(data), d, d))
    for i in range(d):
        for j in range(i, d):
            key = f"cov_{names[min(i, j)]}{names[max(i, j)]}"
            cov[:, i, j] = cov[:, j, i] = col[key]
    extra = {c: col[c] for c in columns[len(base):]}
    if times is not None:
        extra[TIME_UTC_COLUMN] = times
    return Track(col["t_s"], np.stack([col[f"{a}_m"] for a in names], axis=1),
                 np.stack([col[f"v{a}_mps"] for a in names], axis=1), cov, extra)


def _split_time_utc(path, lines, index, n_columns):
    """The ``time_utc`` cells of a track.csv (checked) and its lines without them."""
    from dtrack.io.site import parse_utc

    times, rest = [], [",".join(c.strip() for i, c in enumerate(lines[0].split(",")) if i != index)]
    for lineno, line in enumerate(lines[1:], start=2):
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != n_columns:
            raise CsvFormatError(path, "(row)", f"expected {n_columns} fields, got {len(cells)}", line=lineno)
        try:
            parse_utc(cells[index])
        except ValueError as exc:
            raise CsvFormatError(path, TIME_UTC_COLUMN, str(exc), line=lineno) from None
        times.append(cells.pop(index))
        rest.append(",".join(cells))
    return np.array(times, dtype=str), rest


# --------------------------------------------------------------------- writing

def _write_checked(path, lines, parse, protected, *args) -> None:
    """Write ``lines`` after parsing them with the reader's own ``parse``: a
    file that its reader would reject is never written."""
    try:
        parse(os.fspath(path), lines, *args)
    except CsvFormatError as exc:
        where = f"line {exc.line}: " if exc.line else ""
        raise OutputError(f"{path}: refusing to write a file its reader would reject: "
                          f"{where}{exc.field}: {exc.message}") from None
    write_text_atomic(path, "\n".join(lines) + "\n", protected)


def _columns(path, n, **columns) -> dict:
    """The columns as float arrays of ``n`` rows (one ArgumentError for a wrong type or shape)."""
    out = {}
    for name, values in columns.items():
        try:
            arr = np.asarray(values, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ArgumentError(f"{path}: {name}: expected numbers, got {type(values).__name__}: {exc}") from None
        if arr.shape[:1] != (n,):
            raise ArgumentError(f"{path}: {name}: expected {n} rows, got shape {arr.shape}")
        out[name] = arr
    return out


def _ids(path, values, n):
    try:
        ids = [str(v) if isinstance(v, (str, np.str_)) else None for v in values]
    except TypeError:
        raise ArgumentError(f"{path}: receiver: expected a sequence of ids, got {type(values).__name__}") from None
    if len(ids) != n or any(v is None for v in ids):
        raise ArgumentError(f"{path}: receiver: expected {n} string ids")
    for rid in set(ids):
        problem = id_problem(rid)
        if problem:
            raise OutputError(f"{path}: refusing to write a file its reader would reject: receiver: {problem}")
    return ids


def write_dopplers(path, measurements: DopplerMeasurements, protected=()) -> None:
    """Write dopplers.csv atomically (``snr_db`` when known).

    Raises
    ------
    OutputError
        When the file would not read back (an id with a comma or a control
        character, a non-finite value, two rows of one receiver at one
        instant after rounding to the microsecond).
    """
    m = measurements
    if not isinstance(m, DopplerMeasurements):
        raise ArgumentError(f"{path}: expected DopplerMeasurements, got {type(m).__name__}")
    n = len(m.t_s)
    cols = _columns(path, n, t_s=m.t_s, doppler_hz=m.doppler_hz,
                    **({} if m.snr_db is None else {"snr_db": m.snr_db}))
    rx = _ids(path, m.receiver, n)
    with_snr = m.snr_db is not None
    out = [",".join(DOPPLER_COLUMNS_SNR if with_snr else DOPPLER_COLUMNS)]
    t, f = cols["t_s"], cols["doppler_hz"]
    for i in range(n):
        row = f"{t[i]:.6f},{rx[i]},{f[i]:.6f}"
        if with_snr:
            row += f",{cols['snr_db'][i]:.3f}"
        out.append(row)
    if n == 0:
        raise OutputError(f"{path}: refusing to write a dopplers.csv without rows (its reader needs one)")
    _write_checked(path, out, _parse_dopplers, protected)


def write_detections(path, detections: Detections, protected=()) -> None:
    """Write detections.csv atomically (rows in time order; checked as :func:`write_dopplers`)."""
    d = detections
    if not isinstance(d, Detections):
        raise ArgumentError(f"{path}: expected Detections, got {type(d).__name__}")
    n = len(d.t_s)
    cols = _columns(path, n, t_s=d.t_s, doppler_hz=d.doppler_hz, snr_db=d.snr_db)
    rx = _ids(path, d.receiver, n)
    out = [",".join(DETECTION_COLUMNS)]
    out += [f"{cols['t_s'][i]:.6f},{rx[i]},{cols['doppler_hz'][i]:.6f},{cols['snr_db'][i]:.3f}"
            for i in range(n)]
    _write_checked(path, out, _parse_detections, protected)


def write_truth(path, truth: Truth, protected=()) -> None:
    """Write truth.csv atomically (checked as :func:`write_dopplers`)."""
    if not isinstance(truth, Truth):
        raise ArgumentError(f"{path}: expected Truth, got {type(truth).__name__}")
    n = len(np.atleast_1d(truth.t_s))
    cols = _columns(path, n, t_s=truth.t_s, position_m=truth.position_m)
    pos = cols["position_m"]
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ArgumentError(f"{path}: position_m: expected shape (n, 2) or (n, 3), got {pos.shape}")
    names = TRUTH_COLUMNS_3D if pos.shape[1] == 3 else TRUTH_COLUMNS_2D
    data = np.column_stack([cols["t_s"], pos])
    lines = [",".join(names)] + [",".join(f"{v:.6f}" for v in row) for row in data]
    _write_checked(path, lines, _parse_truth, protected)


def write_track(path, track: Track, protected=()) -> None:
    """Write track.csv atomically: the contract's columns, then ``extra`` (numbers, checked as
    :func:`write_dopplers`; string columns such as ``time_utc`` as they are)."""
    lines = _track_lines(path, track)
    _write_checked(path, lines, _parse_track, protected)


def _track_lines(path, track: Track) -> list:
    """The lines of a track.csv (header first) of ``track``, not yet checked."""
    if not isinstance(track, Track):
        raise ArgumentError(f"{path}: expected Track, got {type(track).__name__}")
    n = len(np.atleast_1d(track.t_s))
    cols = _columns(path, n, t_s=track.t_s, position_m=track.position_m, velocity_mps=track.velocity_mps,
                    covariance_m2=track.covariance_m2)
    pos, vel, c = cols["position_m"], cols["velocity_mps"], cols["covariance_m2"]
    d = pos.shape[1] if pos.ndim == 2 else 0
    if d not in (2, 3) or vel.shape != (n, d) or c.shape != (n, d, d):
        raise ArgumentError(f"{path}: expected position_m and velocity_mps of shape (n, 2 or 3) and "
                            f"covariance_m2 of (n, d, d); got {pos.shape}, {vel.shape}, {c.shape}")
    names = list(TRACK_COLUMNS_3D if d == 3 else TRACK_COLUMNS_2D)
    if d == 2:
        cov = [c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]]
    else:
        cov = [c[:, 0, 0], c[:, 0, 1], c[:, 1, 1], c[:, 0, 2], c[:, 1, 2], c[:, 2, 2]]
    blocks = [cols["t_s"][:, None], pos, vel, np.column_stack(cov)]
    extra = track.extra if isinstance(track.extra, dict) else {}
    text = {}   # string columns (time_utc), written as they are
    for name, values in extra.items():
        names.append(str(name))
        if np.asarray(values).dtype.kind in "US":
            text[len(names) - 1] = np.asarray(values, dtype=str)
            blocks.append(np.zeros((n, 1)))
            continue
        blocks.append(_columns(path, n, **{"extra": values})["extra"].reshape(n, -1)[:, :1])
    data = np.column_stack(blocks)
    lines = [",".join(names)] + [",".join(text[j][i] if j in text else f"{v:.9g}" for j, v in enumerate(row))
                                 for i, row in enumerate(data)]
    if n == 0:
        raise OutputError(f"{path}: refusing to write a track.csv without rows (its reader needs one)")
    return lines


def read_hypotheses(path) -> dict:
    """Read hypotheses.csv strictly (:data:`HYPOTHESIS_COLUMNS_2D` or ``_3D``).

    Returns
    -------
    dict
        ``t_s`` (s), ``hypothesis`` (int), ``emitted`` (int, 0 or 1),
        ``weight`` (in [0, 1]) and ``p`` (m, shape (m, d)); rows in time order.
    """
    path = os.fspath(path)
    return _parse_hypotheses(path, _read_lines(path, "hypotheses.csv"))


def _parse_hypotheses(path, lines) -> dict:
    columns = _check_header(path, lines[0], (HYPOTHESIS_COLUMNS_2D, HYPOTHESIS_COLUMNS_3D))
    rows = [(lineno, [_float(path, lineno, c, v) for c, v in zip(columns, cells)])
            for lineno, cells in _rows(path, lines, columns)]
    data = np.array([r for _, r in rows], dtype=float).reshape(-1, len(columns))
    for (lineno, r), prev in zip(rows[1:], data[:-1]):
        if r[0] < prev[0]:
            raise CsvFormatError(path, "t_s", f"times must not decrease ({r[0]} after {prev[0]})", line=lineno)
    for lineno, r in rows:
        if r[1] != int(r[1]) or r[1] < 0:
            raise CsvFormatError(path, "hypothesis", f"expected an index >= 0, got {r[1]}", line=lineno)
        if r[2] not in (0.0, 1.0):
            raise CsvFormatError(path, "emitted", f"expected 0 or 1, got {r[2]}", line=lineno)
        if not 0.0 <= r[3] <= 1.0:
            raise CsvFormatError(path, "weight", f"expected a weight in [0, 1], got {r[3]}", line=lineno)
    return {"t_s": data[:, 0], "hypothesis": data[:, 1].astype(int), "emitted": data[:, 2].astype(int),
            "weight": data[:, 3], "p": data[:, 4:]}


def write_hypotheses(path, table: dict, protected=()) -> None:
    """Write hypotheses.csv atomically (checked as :func:`write_dopplers`).

    Parameters
    ----------
    table : dict
        ``t_s``, ``hypothesis``, ``emitted``, ``weight``, ``p`` (m, (m, d)), as
        :attr:`dtrack.backend.online.OnlineResult.alternatives` (at least one
        row: the file exists only when several hypotheses lived).
    """
    n = len(np.atleast_1d(table["t_s"]))
    if n == 0:
        raise OutputError(f"{path}: refusing to write a hypotheses.csv without rows (its reader needs one)")
    cols = _columns(path, n, t_s=table["t_s"], hypothesis=table["hypothesis"], emitted=table["emitted"],
                    weight=table["weight"], p=table["p"])
    pos = cols["p"].reshape(n, -1)
    d = pos.shape[1]
    if d not in (2, 3):
        raise ArgumentError(f"{path}: p: expected shape (n, 2) or (n, 3), got {cols['p'].shape}")
    names = HYPOTHESIS_COLUMNS_3D if d == 3 else HYPOTHESIS_COLUMNS_2D
    lines = [",".join(names)] + [
        f"{cols['t_s'][i]:.6f},{int(cols['hypothesis'][i])},{int(cols['emitted'][i])},"
        f"{cols['weight'][i]:.6g}," + ",".join(f"{v:.6f}" for v in pos[i]) for i in range(n)]
    _write_checked(path, lines, _parse_hypotheses, protected)


# ------------------------------------------------ several movers: target column

def _split_targets(path, lines, kind):
    """Group the rows of a ``target,...`` file by target: ``{id: (lines, line_numbers)}``.

    The sub-files (header without ``target``) are parsed by the one-target
    reader; their line numbers map back through ``line_numbers``.
    """
    header = [c.strip() for c in lines[0].split(",")]
    if not header or header[0] != TARGET_COLUMN:
        raise CsvFormatError(path, "header", f"{kind}: expected a header starting with "
                             f"{TARGET_COLUMN!r}, got {_shown(lines[0][:60])}", line=1)
    if len(lines) < 2:
        raise CsvFormatError(path, "(file)", "no data rows after the header")
    sub_header = ",".join(header[1:])
    groups = {}
    for lineno, line in enumerate(lines[1:], start=2):
        cell, _, rest = line.partition(",")
        cell = cell.strip()
        if not cell.isascii() or not cell.isdigit() or len(cell) > 9:
            raise CsvFormatError(path, TARGET_COLUMN, f"expected a non-negative integer id, "
                                 f"got {_shown(cell)}", line=lineno)
        g = groups.setdefault(int(cell), ([sub_header], [1]))
        g[0].append(rest)
        g[1].append(lineno)
    return groups


def _parse_targets(path, lines, kind, parse):
    out = {}
    for target, (sub, numbers) in _split_targets(path, lines, kind).items():
        try:
            out[target] = parse(path, sub)
        except CsvFormatError as exc:
            line = numbers[exc.line - 1] if exc.line and exc.line <= len(numbers) else exc.line
            raise CsvFormatError(path, exc.field, f"target {target}: {exc.message}", line=line) from None
    return out


def read_tracks(path) -> Tracks:
    """Read tracks.csv strictly (contract 1.1).

    Header ``target`` followed by the columns of a track.csv
    (:func:`read_track`); ``target`` is a non-negative integer id; the rows
    of one target are in strictly increasing time (targets may interleave).

    Returns
    -------
    Tracks
        ``primary`` is None (track.csv names the primary target).
    """
    path = os.fspath(path)
    return Tracks(_parse_targets(path, _read_lines(path, "tracks.csv"), "tracks.csv", _parse_track))


def write_tracks(path, tracks: Tracks, protected=()) -> None:
    """Write tracks.csv atomically: ``target``, then the columns of :func:`write_track`,
    rows grouped by target (checked by its reader before writing).

    Every track must have the same dimension and extra columns.
    """
    if not isinstance(tracks, Tracks):
        raise ArgumentError(f"{path}: expected Tracks, got {type(tracks).__name__}")
    if not tracks.tracks:
        raise OutputError(f"{path}: refusing to write a tracks.csv without rows (its reader needs one)")
    lines, header = [], None
    for target in tracks.ids:
        text = _track_lines(path, tracks.tracks[target])
        if header is None:
            header = text[0]
        elif text[0] != header:
            raise ArgumentError(f"{path}: target {target}: columns {text[0]!r} differ from {header!r}")
        lines += [f"{int(target)},{row}" for row in text[1:]]
    lines = [f"{TARGET_COLUMN},{header}"] + lines
    _write_checked(path, lines, lambda p, ls: _parse_targets(p, ls, "tracks.csv", _parse_track), protected)


def read_truths(path) -> dict:
    """Read truths.csv (dtrack's simulators): ``target,t_s,x_m,y_m[,z_m]``.

    Returns
    -------
    dict of int to Truth
    """
    path = os.fspath(path)
    return _parse_targets(path, _read_lines(path, "truths.csv"), "truths.csv", _parse_truth)


def write_truths(path, truths, protected=()) -> None:
    """Write truths.csv atomically; ``truths`` is a list (ids 0, 1, ...) or a dict of id to Truth."""
    items = dict(enumerate(truths)) if isinstance(truths, (list, tuple)) else dict(truths)
    lines, header = [], None
    for target in sorted(items):
        tr = items[target]
        if not isinstance(tr, Truth):
            raise ArgumentError(f"{path}: target {target}: expected Truth, got {type(tr).__name__}")
        if len(tr.t_s) == 0:
            continue
        names = TRUTH_COLUMNS_3D if tr.position_m.shape[1] == 3 else TRUTH_COLUMNS_2D
        if header is None:
            header = names
        elif names != header:
            raise ArgumentError(f"{path}: target {target}: truths of different dimensions")
        data = np.column_stack([tr.t_s, tr.position_m])
        lines += [f"{int(target)}," + ",".join(f"{v:.6f}" for v in row) for row in data]
    if header is None:
        raise OutputError(f"{path}: refusing to write a truths.csv without rows")
    lines = [f"{TARGET_COLUMN}," + ",".join(header)] + lines
    _write_checked(path, lines, lambda p, ls: _parse_targets(p, ls, "truths.csv", _parse_truth), protected)
