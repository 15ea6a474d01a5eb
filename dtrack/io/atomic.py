"""Atomic writes that never replace a user's input.

Every writer in dtrack goes through :func:`write_text_atomic` (or
:func:`open_atomic` for binary data): the content lands in a temporary file in
the destination folder and is renamed over the target only when complete, and
a destination that is one of the run's inputs is refused.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from dtrack.errors import OutputError


def check_not_input(path, protected=()) -> None:
    """Raise :class:`OutputError` if ``path`` is one of the ``protected`` inputs."""
    target = Path(path).resolve()
    for p in protected:
        if Path(p).resolve() == target:
            raise OutputError(f"{path}: refusing to overwrite an input file; choose another --out folder")


@contextlib.contextmanager
def open_atomic(path, mode="w", protected=(), **kwargs):
    """Open a temporary file beside ``path``; rename it to ``path`` on success."""
    path = Path(path)
    check_not_input(path, protected)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str, protected=()) -> None:
    """Write ``text`` to ``path`` atomically, refusing ``protected`` paths."""
    with open_atomic(path, "w", protected, encoding="utf-8", newline="\n") as fh:
        fh.write(text)
