"""Shared command-line plumbing: one-line errors and exit status 2."""

from __future__ import annotations

import sys
from typing import Callable

from dtrack.errors import DtrackError


def run_cli(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Run a script's ``main`` and turn dtrack errors into one line, status 2.

    Parameters
    ----------
    main : callable
        The script's entry point; takes ``argv`` and returns an exit status
        (``None`` means 0).
    argv : list of str, optional
        Arguments without the program name; ``sys.argv[1:]`` by default.

    Returns
    -------
    int
        The exit status; scripts pass it to ``sys.exit``.
    """
    try:
        status = main(argv)
    except DtrackError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    return 0 if status is None else int(status)
