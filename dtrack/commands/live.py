"""Track live: ``dtrack live SITE --source RX=URL ... [--session DIR]``, and watch it at http://127.0.0.1:PORT/.

Per receiver a live two-channel IQ stream (GNU Radio's ZMQ PUB / PUSH sinks:
``zmq-sub://HOST:PORT``, ``zmq-pull://HOST:PORT``, add ``?tags=1`` when the
sink passes tags; a raw TCP stream: ``tcp://HOST:PORT``), interleaved
(``--source RX=URL``) or as two streams (``--source RX.reference=URL
--source RX.surveillance=URL``); datatype, sample rate and start time as
flags or in site.json (``receivers[].live``: see docs/live.md).  The front
end and the online tracker run as samples arrive; a receiver that stalls is
dropped after ``--stall-s`` and rejoins when its samples come back.  The
session is recorded in SESSION/capture (``dtrack track SESSION/capture``
replays it) and its outputs go to SESSION/out.  Stops after
``--duration-s``, on Ctrl-C or SIGTERM (outputs written either way).

``dtrack live --replay OUT [--site SITE]`` serves the same page for a
finished output folder.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from dtrack.backend.config import BackendConfig
from dtrack.cli import ArgumentParser
from dtrack.commands import stop_on_signals
from dtrack.config import add_dataclass_flags, read_config, resolve
from dtrack.errors import InputError
from dtrack.frontend.config import FrontendConfig

SUMMARY = "track live IQ streams (ZeroMQ, TCP) and serve the page; or --replay an output folder"


def build_parser(prog: str | None = None) -> ArgumentParser:
    from dtrack.io.capture import DATATYPES
    from dtrack.live.sources import LAYOUTS

    p = ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("site", type=Path, nargs="?", help="site.json (or a folder holding one)")
    p.add_argument("--source", action="append", default=[], metavar="RX=URL",
                   help="a receiver's stream: RX=URL (interleaved) or RX.reference=URL and RX.surveillance=URL; "
                        "URL zmq-sub://H:P, zmq-pull://H:P (?tags=1, ?key=K) or tcp://H:P (repeatable)")
    p.add_argument("--source-base", metavar="URL", default=None,
                   help="receiver i of the site at port + i (as dtrack simulate --publish numbers them)")
    p.add_argument("--layout", choices=LAYOUTS, default="interleaved",
                   help="channel layout for --source-base (default interleaved)")
    p.add_argument("--datatype", choices=tuple(DATATYPES), default=None,
                   help="sample format of every stream (default: site.json's, else ci16_le)")
    p.add_argument("--sample-rate-hz", type=float, default=None, help="sample rate of every stream, Hz")
    p.add_argument("--start-utc", default=None,
                   help="UTC of every stream's first sample (default: rx_time tag, else the wall clock)")
    p.add_argument("--session", type=Path, default=None,
                   help="session folder (default live-YYYYmmddTHHMMSSZ): capture/ and out/")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long, s (default: Ctrl-C)")
    p.add_argument("--stall-s", type=float, default=1.0,
                   help="a receiver without samples this long while the others go on is dropped, s (default 1)")
    p.add_argument("--max-queue-s", type=float, default=2.0,
                   help="samples queued per receiver at most, s; more are dropped and counted (default 2)")
    p.add_argument("--host", default="127.0.0.1", help="page address (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8600, help="page port (default 8600; 0: any free port)")
    p.add_argument("--no-page", action="store_true", help="do not serve the page")
    p.add_argument("--tiles-url", default=None,
                   help="XYZ map tiles under the grid ({z}/{x}/{y}); off by default: the page works offline")
    p.add_argument("--replay", type=Path, default=None, metavar="OUT",
                   help="serve the page for a finished output folder instead of listening")
    p.add_argument("--speed", type=float, default=1.0, help="replay pace, times real time (default 1)")
    p.add_argument("--config", type=Path, default=None, help="TOML file with [backend] and/or [frontend] tables")
    add_dataclass_flags(p, BackendConfig, "back end (see docs/backend.md)")
    add_dataclass_flags(p, FrontendConfig, "front end (see docs/frontend.md)", prefix="frontend-")
    return p


def _wait(stop: threading.Event, duration_s, done=None):
    t_end = None if duration_s is None else time.monotonic() + duration_s
    while not stop.is_set():
        if done is not None and done():
            return
        left = None if t_end is None else t_end - time.monotonic()
        if left is not None and left <= 0:
            return
        stop.wait(0.2 if left is None else min(0.2, left))


def main(argv: list[str] | None = None, prog: str | None = None):
    args = build_parser(prog).parse_args(argv)
    from dtrack.live.server import PageServer
    from dtrack.live.session import LiveSession, page_site
    from dtrack.live.state import PageState
    from dtrack.io.site import read_site

    with stop_on_signals() as stop:
        if args.replay is not None:
            return _replay(args, stop)
        if args.site is None:
            raise InputError("SITE", "(argument)", "give the site.json to listen for (or --replay OUT)")
        site = read_site(args.site)
        from dtrack.live.config import source_configs
        sources = source_configs(site, args.source, args.source_base, args.layout, args.datatype,
                                 args.sample_rate_hz, args.start_utc)
        where = args.config or "command line"
        table = read_config(args.config) if args.config else None
        backend = resolve(BackendConfig, args, table, "backend", where)
        frontend = resolve(FrontendConfig, args, table, "frontend", where, prefix="frontend-")
        session_dir = args.session or Path(datetime.now(timezone.utc).strftime("live-%Y%m%dT%H%M%SZ"))
        if (session_dir / "capture").exists() and any((session_dir / "capture").iterdir()):
            raise InputError(session_dir, "--session", "holds a recorded session already; choose another folder")
        page = PageState(page_site(site))
        session = LiveSession(site, sources, session_dir, frontend, backend, page=page,
                              stall_s=args.stall_s, max_queue_s=args.max_queue_s)
        server = None
        if not args.no_page:
            origin = None if site.origin is None else vars(site.origin)
            server = PageServer(page, args.host, args.port, tiles_url=args.tiles_url, origin=origin).start()
        session.start()
        print(json.dumps({"page": server.url if server else None, "session": str(session_dir),
                          "sources": [s.describe() for s in sources]}), flush=True)
        try:
            _wait(stop, args.duration_s)
        finally:
            final = session.stop()
            if server is not None:
                server.stop()
        report = session.report()
        print(json.dumps({"session": str(session_dir), "instants": report["instants"],
                          "track_points": report["track_points"],
                          "frontend_real_time": report["frontend_real_time"],
                          "latency_s": report["latency_s"],
                          "trustworthy": final.get("trustworthy") if isinstance(final, dict) else None,
                          "error": report["error"] or (final.get("error") if isinstance(final, dict) else None)}),
              flush=True)


def _replay(args, stop):
    from dtrack.live.replay import Replay, find_site
    from dtrack.live.server import PageServer
    from dtrack.live.session import page_site
    from dtrack.live.state import PageState

    site = find_site(args.replay, args.site)
    page = PageState(page_site(site), mode="replay")
    replay = Replay(args.replay, site, page, speed=args.speed)
    server = PageServer(page, args.host, args.port, tiles_url=args.tiles_url,
                        origin=None if site.origin is None else vars(site.origin)).start()
    replay.start()
    print(json.dumps({"page": server.url, "replay": str(args.replay)}), flush=True)
    try:
        _wait(stop, args.duration_s)
    finally:
        replay.stop()
        server.stop()
