"""The subcommands of ``dtrack``, one module each.

Each module holds its command's parser and ``main(argv=None, prog=None)``,
and a one-line ``SUMMARY``; :mod:`dtrack.cli` lists every module here as a
subcommand, so a new command is one new module.  Heavy imports (GTSAM, Dask)
happen inside ``main`` so that ``dtrack --help`` and ``--version`` stay fast.
"""

#: Commands that stop cleanly on SIGINT/SIGTERM by themselves and so run
#: without the supervisor (:func:`dtrack.cli.handles_its_signals`): Ctrl-C
#: ends a live session normally, after it has finished its recording and outputs.
HANDLES_SIGNALS = frozenset({"live"})


def stop_on_signals():
    """A context manager giving a ``threading.Event`` set by SIGINT or SIGTERM.

    For the commands that end cleanly by themselves (a live session, a
    publisher): the handlers are installed only in the main thread and the
    previous ones are put back on exit.
    """
    import contextlib
    import signal
    import threading

    @contextlib.contextmanager
    def installed():
        stop = threading.Event()
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda *_: stop.set())
        try:
            yield stop
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    return installed()
