"""dtrack live in a real browser: the simulator publisher on loopback, dtrack live, headless Chromium.

The page is checked from itself (``window.dtrack``: what it drew, and the
``data-*`` attributes of its canvases and status line).  Each run is bounded
in time (``--duration-s``, publishers that end by themselves, timeouts on
every wait).  Skipped, with the reason, only where Debian's Chromium or
playwright is missing (``bash run.sh test`` installs Chromium as root on Debian).
"""

from __future__ import annotations

import json
import signal
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from dtrack.io.tables import read_track, read_truth
from dtrack.sim import Scenario
from dtrack.sim.iq import IqSimConfig, write_iq_capture
from live_helpers import (Proc, chromium_page, chromium_path, dtrack, free_port_block, non_blank_fraction,
                                truth_at, utc_after, wait_page)

FS = 250e3
DURATION_S = 18.0
#: The publishers start this long after they are launched: a publisher that
#: starts late begins where the wall clock is and the first seconds of the
#: flight are lost (on a loaded machine its imports alone took seconds).
PUBLISH_AFTER_S = 8.0


def _browser_or_skip():
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    if chromium_path() is None:
        pytest.skip("Chromium not found (/usr/bin/chromium: apt-get install chromium, which run.sh test does as root)")


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "cap"
    cfg = IqSimConfig(sample_rate_hz=FS, duration_s=DURATION_S, mover="none",
                      echo_snr_db=-30 + 10 * np.log10(2.5e6 / FS))
    write_iq_capture(out, Scenario("V", "paper", seed=7, speed_mps=2.5), cfg)
    return out


def _unix(utc: str) -> float:
    return datetime.fromisoformat(utc.replace("Z", "+00:00")).timestamp()


def _start_live(capture, tmp, base, extra=()):
    # stopped by SIGINT once the publishers are done; the duration only bounds a run gone wrong
    duration_s = DURATION_S + 100
    live = Proc(dtrack("live", capture / "site.json", "--source-base", f"zmq-sub://127.0.0.1:{base}?tags=1",
                       "--sample-rate-hz", FS, "--session", tmp / "sess", "--duration-s", duration_s,
                       "--port", 0, *extra), tmp / "live.log")
    return live, live.first_json(60)


def _publisher(capture, tmp, base, epoch_utc, name, receivers=None):
    args = ["simulate", "--publish-from", capture, "--publish", f"zmq-pub://127.0.0.1:{base}?tags=1",
            "--publish-epoch-utc", epoch_utc]
    if receivers:
        args += ["--publish-receivers", receivers]
    return Proc(dtrack(*args), tmp / f"{name}.log")


def _state(page):
    return page.evaluate("""() => { const S = window.dtrack; return {
        track: S.track.length, drawn: S.drawn, updates: S.updates, frames: S.frames,
        status: S.status, errors: S.errors, p99: S.latencyP99(),
        rows: Object.fromEntries(Object.entries(S.waterfall).map(([k, w]) => [k, w.count])),
        drawnRows: Object.fromEntries(Object.entries(S.waterfall).map(([k, w]) => [k, w.drawnRows])),
        statusUpdates: Number(document.getElementById('status').dataset.updates),
        statusText: document.getElementById('status').textContent }; }""")


def _replayed_equal(capture_dir, live_out, tmp):
    """dtrack track on the recorded session gives the live session's track (1 cm)."""
    import subprocess
    import sys
    rep = tmp / "replay"
    proc = subprocess.run(dtrack("track", capture_dir, "--out", rep, "--no-progress", "--no-plots"),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for name in ("track_online.csv", "track.csv"):
        a, b = read_track(live_out / name), read_track(rep / name)
        assert len(a.t_s) == len(b.t_s) and np.allclose(a.t_s, b.t_s), name
        assert np.abs(a.position_m - b.position_m).max() < 0.01, name


def test_live_page_follows_truth(capture, tmp_path):
    _browser_or_skip()
    base = free_port_block(3)
    live, started = _start_live(capture, tmp_path, base)
    epoch_utc, epoch = utc_after(PUBLISH_AFTER_S)
    pub = _publisher(capture, tmp_path, base, epoch_utc, "pub")
    truth = read_truth(capture / "truth.csv")
    try:
        with chromium_page(started["page"]) as page:
            procs, state_url = (live, pub), started["page"].rstrip("/") + "/state.json"
            wait_page(page, "() => window.dtrack && window.dtrack.connected", 20_000, procs, state_url)
            wait_page(page, "() => window.dtrack.track.length > 60", 90_000, procs, state_url)
            t0_unix = _unix(_state(page)["status"]["t0_utc"])
            errors, checked, seen = [], 0, []
            s0 = _state(page)
            for _ in range(16):                 # about 4 s of the page
                time.sleep(0.25)
                s = _state(page)
                d = s["drawn"]
                t_sim = d["t_s"] + (t0_unix - epoch)   # the page's clock -> the simulation's
                if t_sim <= truth.t_s[-1]:
                    errors.append(float(np.hypot(*(np.array([d["x"], d["y"]]) - truth_at(truth, t_sim)))))
                    checked += 1
                seen.append(d["t_s"])
            assert checked >= 6, (checked, seen)
            assert max(errors) < 2.0, errors
            # the drawn position moves on with the track (the back end's re-checks may hold it up ~1 s)
            assert len(set(seen)) >= 3 and seen[-1] > seen[0] + 1.0, seen
            s1 = _state(page)
            assert s1["errors"] == []
            # the waterfall and the status line update
            assert all(s1["rows"][r] > s0["rows"][r] for r in ("rx1", "rx2", "rx3")), (s0["rows"], s1["rows"])
            assert all(s1["drawnRows"][r] > s0["drawnRows"][r] for r in ("rx1", "rx2", "rx3"))
            assert s1["statusUpdates"] > s0["statusUpdates"] + 5        # >= 5 updates per second for 3 s
            assert "rx1" in s1["statusText"] and "dB" in s1["statusText"] and "latency p99" in s1["statusText"]
            assert s1["p99"] is not None and s1["p99"] > 0     # measured and shown; its target is bench_live's
            # a screenshot laid out: every panel has drawn pixels
            png = page.screenshot()
            (tmp_path / "page.png").write_bytes(png)
            boxes = {"map": page.locator("#map").bounding_box(), "status": page.locator("header").bounding_box()}
            for rid in ("rx1", "rx2", "rx3"):
                boxes[rid] = page.locator(f"canvas[data-receiver={rid}]").bounding_box()
            assert boxes["map"]["width"] > 300 and all(boxes[r]["height"] > 60 for r in ("rx1", "rx2", "rx3"))
            assert boxes["rx1"]["x"] > boxes["map"]["x"] + boxes["map"]["width"] - 1     # side by side
            for name, box in boxes.items():
                frac = non_blank_fraction(png, box)
                assert frac > (0.3 if name.startswith("rx") else 0.01), (name, frac)
        assert pub.wait(60) == 0
        live.kill(signal.SIGINT)
        assert live.wait(60) == 0
        out = tmp_path / "sess" / "out"
        summary = json.loads((out / "summary.json").read_text())
        # a short test capture: trusted, or untrusted only for being short (a mirror that the
        # search of all its data found, or a segment too short that was not searched), or
        # because the data leave an end of the track unchecked (this flight's rx3 echo ends at
        # 16 s of 18: `dtrack track` on the capture itself says the same)
        assert summary["trustworthy"] or all("too short a capture" in w or "unresolved ambiguity" in w
                                             or "at an end of the track, it rests on" in w
                                             for w in summary["why"]), summary["why"]
        _replayed_equal(tmp_path / "sess" / "capture", out, tmp_path)
    finally:
        pub.close()
        live.close()


def test_publisher_killed_mid_run(capture, tmp_path):
    """One receiver's publisher dies mid-run and comes back: the page and the track carry on."""
    _browser_or_skip()
    base = free_port_block(3)
    live, started = _start_live(capture, tmp_path, base, ("--stall-s", "0.6"))
    epoch_utc, epoch = utc_after(PUBLISH_AFTER_S)
    pub13 = _publisher(capture, tmp_path, base, epoch_utc, "pub13", "rx1,rx3")
    pub2 = _publisher(capture, tmp_path, base, epoch_utc, "pub2", "rx2")
    pub2b = None
    try:
        with chromium_page(started["page"]) as page:
            procs, state_url = (live, pub13, pub2), started["page"].rstrip("/") + "/state.json"
            wait_page(page, "() => window.dtrack.track.length > 10", 60_000, procs, state_url)
            pub2.kill()                                   # rx2 goes away mid-run
            wait_page(page, """() => (window.dtrack.status.receivers || [])
                                    .some(r => r.id === 'rx2' && r.state === 'dropped')""", 10_000, procs, state_url)
            s = _state(page)
            assert any("rx2" in w and "dropped" in w for w in s["status"]["why"]), s["status"]["why"]
            assert "dropped" in s["statusText"]
            n = s["track"]
            wait_page(page, f"() => window.dtrack.track.length > {n + 15}", 20_000, procs, state_url)
            s2 = _state(page)
            assert s2["rows"]["rx1"] > s["rows"]["rx1"] and s2["rows"]["rx2"] > s["rows"]["rx2"]  # gap rows too
            pub2b = _publisher(capture, tmp_path, base, epoch_utc, "pub2b", "rx2")   # and comes back
            wait_page(page, """() => (window.dtrack.status.receivers || [])
                                    .some(r => r.id === 'rx2' && r.state === 'ok')""", 15_000, (live, pub13, pub2b), state_url)
            assert _state(page)["errors"] == []
        for p in (pub13, pub2b):
            assert p.wait(60) == 0
        live.kill(signal.SIGINT)
        assert live.wait(60) == 0
        out = tmp_path / "sess" / "out"
        report = json.loads((out / "live.json").read_text())
        events = [e["event"] for e in report["receivers"]["rx2"]["events"]]
        assert events[:3] == ["joined", "dropped", "rejoined"], events
        meta = json.loads((tmp_path / "sess" / "capture" / "rx2.sigmf-meta").read_text())
        assert len(meta["captures"]) >= 2                 # a new segment where samples were lost
        online = read_track(out / "track_online.csv")
        truth = read_truth(capture / "truth.csv")
        t0 = _unix(report["capture_t0_utc"])
        sel = online.t_s + (t0 - epoch) <= truth.t_s[-1]
        err = np.hypot(*(online.position_m[sel] - np.array([truth_at(truth, t + t0 - epoch)
                                                            for t in online.t_s[sel]])).T)
        # the track carried on through the outage: estimates every instant, near the truth
        dropped = [e["t_s"] for e in report["receivers"]["rx2"]["events"] if e["event"] in ("dropped", "rejoined")]
        during = online.t_s[(online.t_s > dropped[0]) & (online.t_s < dropped[1])]
        assert len(during) >= 0.8 * (dropped[1] - dropped[0]) / 0.05, (len(during), dropped)
        # with two receivers left the position degrades; what must hold is that
        # the track says so: its error stays within 3 emitted sigmas (largest
        # axis of the 2-D covariance) at all but a few instants
        sigma = np.sqrt(np.linalg.eigvalsh(online.covariance_m2[sel])[:, -1])
        outside = float(np.mean(err > 3 * sigma))
        print(f"p90 {np.percentile(err, 90):.2f} m, beyond 3 sigma {outside:.3f}")
        assert outside < 0.05, (outside, np.percentile(err, 90))
        _replayed_equal(tmp_path / "sess" / "capture", out, tmp_path)
    finally:
        for p in (pub13, pub2, pub2b):
            if p is not None:
                p.close()
        live.close()
