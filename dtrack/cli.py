"""The ``dtrack`` command: subcommands, one-line errors and exit status 2.

``dtrack COMMAND [args]`` runs ``dtrack.commands.COMMAND.main(args)``.  Every
module of :mod:`dtrack.commands` whose name does not start with ``_`` is a
subcommand: adding ``dtrack/commands/live.py`` with a ``SUMMARY`` line and a
``main(argv, prog)`` registers ``dtrack live``.  ``python -m dtrack`` is the
same command, and ``scripts/*.py`` call the same ``main`` functions.

Errors and signals, for every command alike:

- a :class:`~dtrack.errors.DtrackError` is one line on stderr, exit status 2;
  so is an ``OSError`` that a command did not turn into one (naming its file);
- SIGTERM raises :class:`~dtrack.errors.Interrupted` (a ``KeyboardInterrupt``)
  as Ctrl-C does, so every ``finally`` runs and a run's temporary outputs are
  removed; exit status 128 + the signal's number;
- :func:`run_command` (the console script, ``python -m dtrack``, the scripts)
  runs the command in a child process and waits for it: the child may be
  deep inside a solver call that holds Python back for seconds, so on a
  signal the parent forwards it, gives the child :data:`GRACE_S` to unwind,
  then kills it and removes the staging folders it announced
  (:mod:`dtrack.io.outputs`).  The command stops within a second, leaving
  OUT as it was (or complete, when the signal came while the set was being
  moved in).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import pkgutil
import select
import shutil
import signal
import sys
import threading
import time
import unicodedata
from typing import Callable

from dtrack.errors import DtrackError, Interrupted

#: Seconds a signalled child is given to unwind before it is killed.
GRACE_S = 0.5


class UsageError(DtrackError):
    """The command line itself is wrong (unknown flag, bad value, missing argument)."""


class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line (through :func:`run_cli`), exit status 2."""

    def error(self, message):
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def version() -> str:
    """The installed package's version (``unknown`` when run from a bare checkout)."""
    from importlib import metadata  # here: 20 ms of imports that every other command can skip

    try:
        return metadata.version("dtrack")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def commands() -> dict[str, str]:
    """Subcommand name -> module name, one per module of :mod:`dtrack.commands`."""
    import dtrack.commands as package

    return {m.name: f"{package.__name__}.{m.name}" for m in pkgutil.iter_modules(package.__path__)
            if not m.name.startswith("_")}


def _usage() -> str:
    lines = ["usage: dtrack [--version] COMMAND [args]  (dtrack COMMAND --help for its flags)", "",
             "commands:"]
    for name, module in sorted(commands().items()):
        summary = getattr(importlib.import_module(module), "SUMMARY", "")
        lines.append(f"  {name:10s} {summary}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``dtrack COMMAND ...`` to the command's ``main``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        raise UsageError("dtrack: no command given (see dtrack --help)")
    if argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(f"dtrack {version()}")
        return 0
    known = commands()
    if argv[0] not in known:
        raise UsageError(f"dtrack: unknown command {argv[0]!r} (choose from {', '.join(sorted(known))})")
    module = importlib.import_module(known[argv[0]])
    status = module.main(argv[1:], prog=f"dtrack {argv[0]}")
    return 0 if status is None else int(status)


#: Signals received while a command runs (an exception raised by a handler
#: inside a C extension can come out as another type, an ImportError say).
_RECEIVED: list[int] = Interrupted.received


def _interrupt(signum, frame):
    _RECEIVED.append(signum)
    # later signals are left to the supervisor (or SIGKILL): a second Ctrl-C
    # must not interrupt the clean-up the first one started
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):
            signal.signal(sig, signal.SIG_IGN)
    raise Interrupted(signum)


def _one_line(text: str) -> str:
    """``text`` on one line: line breaks and other control characters become spaces."""
    text = "".join(" " if unicodedata.category(c)[0] == "C" or unicodedata.category(c) in ("Zl", "Zp")
                   else c for c in str(text))
    return " ".join(text.split())


def _os_error_line(exc: OSError) -> str:
    names = [n for n in (exc.filename, exc.filename2) if n is not None]
    where = ": ".join(os.fsdecode(n) if isinstance(n, bytes) else str(n) for n in names)
    return f"{where}: {exc.strerror or exc}" if where else str(exc.strerror or exc)


def run_cli(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Run a command's ``main`` and turn dtrack errors into one line, status 2.

    Parameters
    ----------
    main : callable
        The command's entry point; takes ``argv`` and returns an exit status
        (``None`` means 0).
    argv : list of str, optional
        Arguments without the program name; ``sys.argv[1:]`` by default.

    Returns
    -------
    int
        The exit status; callers pass it to ``sys.exit``.
    """
    previous = {}
    _RECEIVED.clear()
    if threading.current_thread() is threading.main_thread():
        # SIGTERM as an exception, so temporary outputs are removed
        previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, _interrupt)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            previous[signal.SIGINT] = signal.signal(signal.SIGINT, _interrupt)
    try:
        status = main(argv)
    except DtrackError as exc:
        print(f"error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:
        # what no command turned into a DtrackError: still one line, naming the file
        print(f"error: {_one_line(_os_error_line(exc))}", file=sys.stderr)
        return 2
    except RecursionError:
        print("error: input nested too deeply", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        print(f"error: interrupted ({'SIGTERM' if signum == signal.SIGTERM else 'Ctrl-C'})", file=sys.stderr)
        return 128 + signum
    except BaseException:
        if not _RECEIVED or threading.current_thread() is not threading.main_thread():
            raise
        # the interruption surfaced as another exception (through C code)
        print(f"error: interrupted ({'SIGTERM' if _RECEIVED[0] == signal.SIGTERM else 'Ctrl-C'})",
              file=sys.stderr)
        return 128 + _RECEIVED[0]
    finally:
        for sig, handler in previous.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(sig, handler)
    return 0 if status is None else int(status)


def _can_supervise() -> bool:
    return (os.name == "posix" and hasattr(os, "fork") and not os.environ.get("DTRACK_NO_SUPERVISOR")
            and threading.current_thread() is threading.main_thread() and threading.active_count() == 1)


def run_command(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """:func:`run_cli` in a supervised child process (module doc); what the console script runs.

    Falls back to :func:`run_cli` in this process where there is no ``fork``,
    with threads running, or when ``DTRACK_NO_SUPERVISOR`` is set.
    """
    if not _can_supervise():
        return run_cli(main, argv)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    r, w = os.pipe()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:   # the child: the command itself
        status = 1
        try:
            _die_with_parent(parent)
            os.close(r)
            os.environ["DTRACK_SUPERVISOR_FD"] = str(w)
            os.environ["DTRACK_SUPERVISOR_PID"] = str(os.getppid())
            status = run_cli(main, argv)
        except SystemExit as exc:
            status = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except BaseException:
            import traceback
            traceback.print_exc()
            status = 1
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            os._exit(status)
    os.close(w)
    return _supervise(pid, r)


def _die_with_parent(parent: int) -> None:
    """Have the kernel kill this child when its supervisor dies (a SIGKILL
    to the supervisor must not leave the command running on its own):
    Linux's ``PR_SET_PDEATHSIG``; elsewhere nothing."""
    import ctypes
    import ctypes.util

    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)   # 1: PR_SET_PDEATHSIG
    if os.getppid() != parent:   # it died before the request took effect
        os._exit(128 + signal.SIGKILL)


def _supervise(pid: int, r: int) -> int:
    """Wait for the child ``pid``; forward signals; clean up after it (module doc)."""
    received = []
    staging, committing = set(), [False]

    def on_signal(signum, frame):
        received.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    buf = b""

    def read_pipe(timeout):
        nonlocal buf, r
        if r is None:
            time.sleep(timeout)
            return
        try:
            ready, _, _ = select.select([r], [], [], timeout)
        except InterruptedError:
            return
        if not ready:
            return
        data = os.read(r, 65536)
        if not data:
            os.close(r)
            r = None
            return
        buf += data
        *lines, buf = buf.split(b"\n")
        for line in lines:
            text = line.decode("utf-8", "surrogateescape")
            kind, path = text[:1], text[1:]
            if kind == "+":
                staging.add(path)
            elif kind == "-":
                staging.discard(path)
                committing[0] = False
            elif kind == "!":
                committing[0] = True

    forwarded, kill_at, status = None, None, None
    try:
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if received and forwarded is None:
                forwarded = received[0]
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, forwarded)
                kill_at = time.monotonic() + GRACE_S
            if kill_at is not None and time.monotonic() > kill_at and not committing[0]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
                kill_at = float("inf")
            read_pipe(0.02)
        while r is not None:   # what the child said last
            read_pipe(0)
            if r is not None and not select.select([r], [], [], 0)[0]:
                break
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if r is not None:
            os.close(r)
    for path in staging:   # what a killed child could not remove
        shutil.rmtree(path, ignore_errors=True)
    if os.WIFSIGNALED(status):
        code = 128 + os.WTERMSIG(status)
        if forwarded is not None:
            name = "SIGTERM" if forwarded == signal.SIGTERM else "Ctrl-C"
            print(f"error: interrupted ({name})", file=sys.stderr)
            return 128 + forwarded
        return code
    return os.WEXITSTATUS(status)


def handles_its_signals(argv: list[str]) -> bool:
    """Whether the subcommand ``argv[0]`` stops cleanly on SIGINT/SIGTERM by itself.

    Those named in :data:`dtrack.commands.HANDLES_SIGNALS` (``dtrack live``:
    Ctrl-C is how a live session ends, and it then finishes its recording and
    outputs) run in this process, without the supervisor's kill after
    :data:`GRACE_S`.  Decided without importing the command, so that the
    supervisor's handlers are in place at once.
    """
    from dtrack.commands import HANDLES_SIGNALS

    return bool(argv) and argv[0] in HANDLES_SIGNALS


def entry_point() -> None:
    """The ``dtrack`` console script (``[project.scripts]``)."""
    argv = sys.argv[1:]
    sys.exit(run_cli(main, argv) if handles_its_signals(argv) else run_command(main, argv))
