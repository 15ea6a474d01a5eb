"""The web page of ``dtrack live``: one page, its static files, and a push channel.

aiohttp (asyncio) on a thread of its own, on localhost only:

- ``GET /``: the page (``dtrack/live/static/index.html``, plain HTML and
  canvas JavaScript shipped in the package: no CDN, works offline);
- ``GET /static/NAME``: its script and style;
- ``GET /events``: server-sent events: first ``init`` (the site, the axes and
  the history so far), then every event of the :class:`~dtrack.live.state.PageState`
  in ``update`` messages: at once when a track point is added (the latency
  that matters is to the track point), otherwise every ``1 / push_hz``
  seconds (default 10 Hz; the instants come at 20 Hz), each message carrying
  every event since the last one;
- ``GET /state.json``: the latest of everything (for scripts and tests).

Map tiles are optional and off (``tiles_url``: an XYZ template the page may
draw under the local grid when the site has an origin; nothing is fetched
otherwise).
"""

from __future__ import annotations

import asyncio
import json
import threading
from importlib import resources

from dtrack.live.state import PageState

STATIC = ("index.html", "live.js", "live.css")


def _static(name: str) -> bytes:
    return resources.files("dtrack.live").joinpath("static", name).read_bytes()


class PageServer:
    """Serve a :class:`PageState` on ``http://HOST:PORT/`` from a background thread.

    Parameters
    ----------
    state : PageState
    host : str
        ``127.0.0.1`` by default: the page is for this machine.
    port : int
        0 picks a free port (see :attr:`url` after :meth:`start`).
    push_hz : float
        Update messages per second when no track point comes (waterfall
        frames and status ride along); a track point is pushed at once.
    tiles_url : str, optional
        XYZ tile template (``https://.../{z}/{x}/{y}.png``); off by default.
    """

    def __init__(self, state: PageState, host: str = "127.0.0.1", port: int = 0, push_hz: float = 10.0,
                 tiles_url: str | None = None, origin: dict | None = None):
        self.state = state
        self.host = host
        self.port = port
        self.push_s = 1.0 / push_hz
        self.tiles_url = tiles_url
        self.origin = origin
        self._loop = None
        self._runner = None
        self._thread = None
        self._ready = threading.Event()
        self._stopping = None
        self._wake = None            # asyncio.Event set (and replaced) when a track point is added
        self.error = None
        self.clients = 0

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self, timeout_s: float = 10.0):
        self._thread = threading.Thread(target=self._run, daemon=True, name="live-page-server")
        self._thread.start()
        if not self._ready.wait(timeout_s) or self.error:
            raise RuntimeError(f"page server did not start: {self.error}")
        return self

    def stop(self):
        self.state.unsubscribe(self._on_event)
        if self._loop is not None and self._stopping is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop_pages)
            except RuntimeError:      # the loop has already closed
                pass
        if self._thread is not None:
            self._thread.join(5)

    # ------------------------------------------------------------ aiohttp

    def _run(self):
        try:
            asyncio.run(self._main())
        except Exception as exc:  # noqa: BLE001 - reported by start()
            self.error = f"{type(exc).__name__}: {exc}"
            self._ready.set()

    async def _main(self):
        from aiohttp import web

        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._file)
        app.router.add_get("/events", self._events)
        app.router.add_get("/state.json", self._snapshot)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        self.port = site._server.sockets[0].getsockname()[1]
        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        self._wake = asyncio.Event()
        self.state.subscribe(self._on_event)
        self._ready.set()
        await self._stopping.wait()
        await self._runner.cleanup()

    def _on_event(self, kind: str):
        """Called by the state's writers (other threads) after each new event."""
        loop = self._loop
        if kind == "track" and loop is not None:
            try:
                loop.call_soon_threadsafe(self._wake_pages)
            except RuntimeError:      # the loop closed while stopping
                pass

    def _stop_pages(self):
        self._stopping.set()
        self._wake_pages()

    def _wake_pages(self):
        """Wake every page's push loop (a broadcast: the event is replaced for the next one)."""
        wake, self._wake = self._wake, asyncio.Event()
        wake.set()

    async def _index(self, request):
        from aiohttp import web
        html = _static("index.html").decode("utf-8")
        config = {"tiles_url": self.tiles_url, "origin": self.origin, "mode": self.state.mode}
        html = html.replace("/*DTRACK_CONFIG*/", "window.DTRACK_CONFIG = " + json.dumps(config) + ";")
        return web.Response(text=html, content_type="text/html", headers={"Cache-Control": "no-store"})

    async def _file(self, request):
        from aiohttp import web
        name = request.match_info["name"]
        if name not in STATIC:
            raise web.HTTPNotFound()
        ctype = {"js": "application/javascript", "css": "text/css", "html": "text/html"}[name.rsplit(".", 1)[1]]
        return web.Response(body=_static(name), content_type=ctype, headers={"Cache-Control": "no-store"})

    async def _snapshot(self, request):
        from aiohttp import web
        return web.json_response(self.state.snapshot())

    async def _events(self, request):
        from aiohttp import web
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store",
                                           "X-Accel-Buffering": "no"})
        await resp.prepare(request)
        self.clients += 1
        try:
            wake = self._wake           # before the history: a point added after it wakes the first wait
            init = self.state.init_event()
            await resp.write(f"event: init\ndata: {json.dumps(init)}\n\n".encode())
            seq = init["seq"]
            while not self._stopping.is_set():
                try:
                    await asyncio.wait_for(wake.wait(), self.push_s)
                except asyncio.TimeoutError:
                    pass
                if self._stopping.is_set():
                    break
                wake = self._wake       # taken before reading: a point added after it wakes the next wait
                events = self.state.events_after(seq)
                if events:
                    seq = events[-1]["seq"]
                    await resp.write(f"event: update\ndata: {json.dumps(events)}\n\n".encode())
                else:
                    await resp.write(b": keep-alive\n\n")
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self.clients -= 1
        return resp
