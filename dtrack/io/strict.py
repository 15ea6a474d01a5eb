"""Rules for text that comes from input files: JSON, numbers, ids, file names.

Where it sits: every reader of :mod:`dtrack.io` (site.json, the SigMF
metadata, the CSV tables) parses through these functions, and every path
that dtrack builds from input text (a receiver id in ``spectrogram_rx1.png``,
a case name in ``runs/NAME/``) goes through :func:`safe_name`, so that one
rule, in one place, decides what is accepted:

- :func:`load_json`: JSON without the extensions Python's ``json`` accepts
  silently (``NaN``/``Infinity`` literals, duplicate keys: the last one would
  win) and without its failures that are not ``JSONDecodeError`` (integers of
  thousands of digits, nesting deep enough to exhaust the stack);
- :func:`parse_number`: a CSV number is ASCII decimal (``float()`` also takes
  ``1_0.5``, Arabic-Indic digits, ``nan``, ``infinity``);
- :func:`id_problem`: what makes an id unusable in the contract's files
  (commas, control characters, line separators, surrounding spaces);
- :func:`safe_name`: a file-name component made from any text, unique
  within a run's outputs.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import unicodedata

#: A CSV number: ASCII digits, optional sign, fraction and exponent.
NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")

#: Characters kept as they are in a file name made from input text.
_NAME_CHARS = re.compile(r"[^A-Za-z0-9._-]")

#: Longest file-name component made from input text (the file system allows 255 bytes).
MAX_NAME_LEN = 80

#: Deepest JSON nesting accepted (site.json needs 4 levels, SigMF metadata 5).
MAX_JSON_DEPTH = 64


class JsonProblem(Exception):
    """Why a JSON text was refused: ``field`` (where) and ``message`` (what)."""

    def __init__(self, field: str, message: str):
        self.field, self.message = field, message
        super().__init__(f"{field}: {message}")


def _pairs(pairs):
    obj = {}
    for key, value in pairs:
        if key in obj:
            raise JsonProblem(f"(json) key {key!r}", "duplicate key (which value is meant?)")
        obj[key] = value
    return obj


def _depth_ok(text: str) -> bool:
    """True when no bracket nests deeper than :data:`MAX_JSON_DEPTH` (strings skipped)."""
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_JSON_DEPTH:
                return False
        elif ch in "]}":
            depth -= 1
    return True


def load_json(data):
    """Parse JSON strictly.

    Parameters
    ----------
    data : str or bytes
        The file's content (bytes must be UTF-8).

    Returns
    -------
    object
        As :func:`json.loads`.

    Raises
    ------
    JsonProblem
        Not UTF-8, invalid JSON (with the line), a duplicate key, nesting
        deeper than :data:`MAX_JSON_DEPTH`, or a number that no float holds
        (``NaN``/``Infinity`` literals, ``1e400``, a 400-digit integer),
        naming its field (``receivers[1].position_m[0]``).
    """
    if isinstance(data, (bytes, bytearray)):
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise JsonProblem("(file)", f"not UTF-8 text (byte {exc.start})") from None
    if data.startswith("\ufeff"):
        data = data[1:]
    if not data.strip():
        raise JsonProblem("(file)", "file is empty")
    if not _depth_ok(data):
        raise JsonProblem("(json)", f"nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        obj = json.loads(data, object_pairs_hook=_pairs)
    except json.JSONDecodeError as exc:
        raise JsonProblem(f"(json, line {exc.lineno})", f"invalid JSON: {exc.msg}") from None
    except RecursionError:
        raise JsonProblem("(json)", "nested too deeply") from None
    except ValueError as exc:   # e.g. int digits beyond sys.get_int_max_str_digits()
        raise JsonProblem("(json)", f"invalid JSON: {exc}") from None
    where = _non_finite(obj, "")
    if where is not None:
        field, shown = where
        raise JsonProblem(field or "(top level)", f"expected a finite number, got {shown}")
    return obj


def _non_finite(obj, where):
    """``(field, text)`` of the first number no float can hold (NaN, Infinity, 1e400, 10**400)."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (where, json.dumps(obj))
    if isinstance(obj, int) and not isinstance(obj, bool):
        return None if as_float(obj) is not None else (where, f"an integer of {len(str(abs(obj)))} digits")
    if isinstance(obj, dict):
        for key, value in obj.items():
            found = _non_finite(value, f"{where}.{key}" if where else key)
            if found:
                return found
    elif isinstance(obj, list):
        for i, value in enumerate(obj):
            found = _non_finite(value, f"{where}[{i}]")
            if found:
                return found
    return None


def parse_number(text: str) -> float | None:
    """A finite float from ASCII decimal text, or ``None`` when it is not one."""
    if not NUMBER_RE.fullmatch(text):
        return None
    value = float(text)
    return value if math.isfinite(value) else None


def as_float(value) -> float | None:
    """A JSON number as a finite float, or ``None`` (bool, not a number, too large)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        value = float(value)
    except OverflowError:
        return None
    return value if math.isfinite(value) else None

def shown_json(value, width: int = 60) -> str:
    """``value`` as JSON for an error message, cut to ``width`` characters."""
    text = json.dumps(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def json_number(value, positive: bool = False) -> tuple[float | None, str | None]:
    """A JSON field's number, checked: ``(number, None)`` or ``(None, problem)``.

    The problem is the end of a one-line error ("expected a finite number,
    got ..."); the caller names the file and the field.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None, f"expected a number, got {shown_json(value)}"
    number = as_float(value)
    if number is None:
        return None, f"expected a finite number, got {shown_json(value)}"
    if positive and number <= 0:
        return None, f"expected a positive number, got {number}"
    return number, None


def _bad_char(ch: str) -> bool:
    # control, format, surrogate, unassigned, private-use, line/paragraph separators
    return unicodedata.category(ch)[0] == "C" or unicodedata.category(ch) in ("Zl", "Zp")


def id_problem(value) -> str | None:
    """Why ``value`` cannot be an id of the contract's files, or ``None`` when it can.

    An id is a non-empty string without commas (the CSV separator), control
    characters or line separators (which would split a CSV row), and without
    surrounding spaces (readers strip cells).
    """
    if not isinstance(value, str):
        return f"expected a string, got {type(value).__name__}"
    if not value:
        return "empty id"
    if value != value.strip():
        return f"id {value!r} has surrounding spaces"
    if "," in value:
        return f"id {value!r} holds a comma"
    if any(_bad_char(c) for c in value):
        return f"id {value!r} holds a control character or line separator"
    if len(value) > 200:
        return f"id of {len(value)} characters is too long (at most 200)"
    return None


def safe_name(text, taken: set | None = None) -> str:
    """A file-name component made from ``text`` (an id, a folder name).

    Letters, digits, ``.``, ``_`` and ``-`` are kept; the name is returned as
    is when nothing else is in it, it does not start with ``.`` or ``-``, it
    is short enough and not in ``taken``.  Otherwise each other character
    becomes ``_`` and a hash of the original text is appended
    (``rx/1`` -> ``rx_1-1a2b3c4d``), so that different texts give different
    names.  The name is added to ``taken`` (when given): a run that builds
    several names passes one set to keep them unique.

    The result never holds a path separator, is never ``.``, ``..`` or
    empty, and never starts with a dot (no hidden or temporary names).
    """
    text = str(text)
    clean = _NAME_CHARS.sub("_", text)[:MAX_NAME_LEN]
    name = clean
    if (clean != text or not clean or clean[0] in ".-"
            or (taken is not None and clean in taken)):
        digest = hashlib.sha1(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]
        stem = clean.lstrip(".-") or "x"
        name = f"{stem}-{digest}"
        k = 2
        while taken is not None and name in taken:
            name = f"{stem}-{digest}-{k}"
            k += 1
    if taken is not None:
        taken.add(name)
    return name
