#!/usr/bin/env python3
"""dtrack live on loopback: three receivers at 2.5 MS/s, the page served and read.

    nice -n 10 python bench/bench_live.py [--minutes 2] [--reuse] [--browser]
    nice -n 10 python bench/bench_live.py --minutes 10      # the issue's 10-minute figure

Simulates (or ``--reuse`` s) a capture at the simulator's defaults (2.5 MS/s,
ci16, 3 receivers) in ``--out``, streams it at real-time pace with the
simulator publisher (ZMQ PUB with GNU Radio's tag header, looped: the drone
jumps back at every lap), runs ``dtrack live`` on it with its page, and
reads the page's push channel (``/events``; with ``--browser`` a headless
Chromium also shows the page).  Prints

- the front end's real-time factor while serving the page (capture seconds
  measured per second of front-end work, from ``/state.json``; target >= 2),
  and samples dropped by the input queues (0 when it keeps up);
- RSS of the live process (its tracker child too) after the first minute and
  at the end: the growth (target < 50 MB over 10 minutes);
- latency from the arrival of a window's last sample to its track point
  reaching the page, p50 / p99 over the run (target p99 <= 0.3 s), and the
  same measured inside the server (emission) as the baseline the page's
  figure is compared with.

A session that stops measuring (the live process exits, reports an error,
or its capture seconds stop advancing for ``--stall-s`` while the publisher
runs, e.g. on a full disk) ends the run early: the figures so far are
printed with the reason, and the exit status is 1.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _simulate(out: Path, duration_s: float, reuse: bool):
    if reuse and (out / "site.json").exists():
        return
    subprocess.run([sys.executable, "-m", "dtrack", "simulate", "--level", "iq", "--flight", "V", "--seed", "1",
                    "--duration-s", str(duration_s), "--mover", "none", "--out", str(out), "--force",
                    "--no-progress"], check=True, cwd=ROOT)


def _free_base(n):
    sys.path.insert(0, str(ROOT / "tests"))
    from live_helpers import free_port_block
    return free_port_block(n)


class _Reader(threading.Thread):
    """A page's push channel: every track point's latency at arrival here."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.port = port
        self.latency_s, self.server_latency_s, self.updates = [], [], 0
        self.points = []
        self.stop = threading.Event()

    def run(self):
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        conn.request("GET", "/events")
        resp = conn.getresponse()
        event = None
        while not self.stop.is_set():
            line = resp.readline()
            if not line:
                return
            line = line.decode().rstrip("\n")
            if line.startswith("event:"):
                event = line.split(":", 1)[1].strip()
            elif line.startswith("data:") and event == "update":
                now = time.time()
                self.updates += 1
                for ev in json.loads(line[5:]):
                    if ev["type"] == "track" and ev.get("arrival_unix"):
                        self.latency_s.append(now - ev["arrival_unix"])
                        self.server_latency_s.append(ev["emitted_unix"] - ev["arrival_unix"])
                        self.points.append([ev.get("t_s"), ev.get("batch_t_s"), ev.get("step_ms"),
                                            now - ev["arrival_unix"], ev["emitted_unix"] - ev["arrival_unix"]])


def _rss_mb(pid):
    import psutil
    try:
        p = psutil.Process(pid)
        return (p.memory_info().rss + sum(c.memory_info().rss for c in p.children(recursive=True))) / 2**20, \
            p.memory_info().rss / 2**20
    except psutil.Error:
        return float("nan"), float("nan")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=2.0, help="run length (default 2; the issue's figure: 10)")
    ap.add_argument("--capture-s", type=float, default=12.0, help="simulated capture, looped (default 12 s)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_live")
    ap.add_argument("--reuse", action="store_true", help="reuse the simulated capture in --out")
    ap.add_argument("--browser", action="store_true", help="also show the page in headless Chromium")
    ap.add_argument("--stall-s", type=float, default=30.0,
                    help="capture seconds not advancing this long ends the run as stopped (default 30)")
    args = ap.parse_args(argv)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    cap = out / "cap"
    t = time.time()
    _simulate(cap, args.capture_s, args.reuse)
    print(f"[live] capture {cap} ready ({time.time() - t:.0f} s)", flush=True)
    base = _free_base(3)
    session = out / f"session-{int(time.time())}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    live = subprocess.Popen([sys.executable, "-m", "dtrack", "live", str(cap / "site.json"), "--source-base",
                             f"zmq-sub://127.0.0.1:{base}?tags=1", "--sample-rate-hz", "2.5e6", "--session",
                             str(session), "--port", "0", "--duration-s", str(args.minutes * 60 + 120)],
                            stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    started = json.loads(live.stdout.readline())
    port = int(started["page"].rsplit(":", 1)[1].strip("/"))
    pub = subprocess.Popen([sys.executable, "-m", "dtrack", "simulate", "--publish-from", str(cap), "--publish",
                            f"zmq-pub://127.0.0.1:{base}?tags=1", "--publish-loop"],
                           stdout=subprocess.DEVNULL, env=env, cwd=ROOT)
    reader = _Reader(port)
    reader.start()
    browser = None
    if args.browser:
        sys.path.insert(0, str(ROOT / "tests"))
        from live_helpers import chromium_page
        browser = chromium_page(started["page"])
        page = browser.__enter__()
    rss, states = [], []
    t0 = time.monotonic()
    stopped = None
    progress = (None, t0)                       # (capture seconds, when they last advanced)
    try:
        while time.monotonic() - t0 < args.minutes * 60:
            time.sleep(5)
            if live.poll() is not None:
                stopped = f"dtrack live exited with status {live.returncode}"
                break
            total, own = _rss_mb(live.pid)
            try:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
                conn.request("GET", "/state.json")
                st = json.loads(conn.getresponse().read())
            except (OSError, http.client.HTTPException, ValueError) as e:
                stopped = f"the page's /state.json did not answer ({e})"
                break
            states.append(st)
            rss.append((time.monotonic() - t0, total, own))
            s = st["status"]
            now = time.monotonic()
            if s.get("error"):
                stopped = f"the session reports an error: {s['error']}"
            elif s.get("capture_s") != progress[0]:
                progress = (s.get("capture_s"), now)
            elif now - progress[1] > args.stall_s + (60 if progress[0] is None else 0):   # imports, joins
                stopped = f"capture seconds stuck at {progress[0]} s for {now - progress[1]:.0f} s"
            if stopped:
                break
            print(f"[live] {rss[-1][0]:5.0f} s  rss {total:6.1f} MB (live {own:6.1f})  front end "
                  f"{(s.get('frontend_real_time') or 0):.2f}x real time  track points {s.get('track_points')}  "
                  f"dropped {[r.get('dropped_samples') for r in s.get('receivers', [])]}", flush=True)
        if browser is not None:
            drawn = page.evaluate("() => [window.dtrack.track.length, window.dtrack.latencyP99()]")
            print(f"[live] browser: {drawn[0]} track points drawn, page latency p99 {drawn[1]}")
    finally:
        if browser is not None:
            browser.__exit__(None, None, None)
        reader.stop.set()
        pub.send_signal(signal.SIGTERM)
        pub.wait(30)
        live.send_signal(signal.SIGINT)
        try:
            live.wait(600)
        except subprocess.TimeoutExpired:
            live.kill()
    if stopped:
        print(f"[live] the session stopped measuring after {time.monotonic() - t0:.0f} s: {stopped}", flush=True)
    live_json = session / "out" / "live.json"
    if not rss or not live_json.exists():
        print(f"[live] no figures: {live_json} was not written" if rss else "[live] no figures", flush=True)
        return 1
    report = json.loads(live_json.read_text())
    ts = np.array([r[0] for r in rss])
    tot = np.array([r[1] for r in rss])
    after = tot[ts >= 60] if (ts >= 60).any() else tot[len(tot) // 2:]
    growth = float(after[-1] - after[0]) if len(after) > 1 else float("nan")
    lat = np.array(reader.latency_s[40:])          # after the start-up's burst
    srv = np.array(reader.server_latency_s[40:])
    rt = report["frontend_real_time"]
    drops = {k: v["dropped_samples"] for k, v in report["receivers"].items()}
    print(f"[live] {args.minutes:g} min, 3 receivers at 2.5 MS/s on loopback, page served "
          f"({reader.updates} updates read, {reader.updates / max(ts[-1], 1):.1f} per s)")
    print(f"[live] front end real-time ratio = {rt or 0:.2f} (target >= 2); input drops {drops}")
    print(f"[live] RSS after the first minute {after[0]:.1f} MB -> {after[-1]:.1f} MB at the end: "
          f"growth {growth:+.1f} MB (target < 50 MB over 10 min)")
    if len(lat):
        print(f"[live] latency last sample -> page p50 {np.percentile(lat, 50):.3f} s p99 {np.percentile(lat, 99):.3f} s "
              f"(target p99 <= 0.3 s); in the server (baseline) p99 {np.percentile(srv, 99):.3f} s; "
              f"page/server p99 ratio {np.percentile(lat, 99) / max(np.percentile(srv, 99), 1e-9):.2f}")
    (out / "bench_live.json").write_text(json.dumps({
        "minutes": args.minutes, "frontend_real_time": rt, "drops": drops, "rss": rss, "rss_growth_mb": growth,
        "latency_p50_s": float(np.percentile(lat, 50)) if len(lat) else None,
        "latency_p99_s": float(np.percentile(lat, 99)) if len(lat) else None,
        "server_latency_p99_s": float(np.percentile(srv, 99)) if len(srv) else None,
        "load_average": os.getloadavg(), "stopped": stopped,
        "points": reader.points}, indent=2))
    return 1 if stopped else 0


if __name__ == "__main__":
    sys.exit(main())
