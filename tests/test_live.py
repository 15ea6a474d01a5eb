"""dtrack live without a browser: GNU Radio's tag header, placement of streams, bounded queues,
the live timeline against the recorded one, and a whole session over TCP and over ZMQ PUSH with two streams per receiver,
replayed by dtrack track to the same track."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import time

import numpy as np
import pytest

from dtrack.io.capture import read_capture
from dtrack.io.tables import read_track
from dtrack.live.grtags import Tag, TagHeaderError, parse_tag_header, read_pmt, rx_time_ns, tag_header
from dtrack.live.recording import LiveRecording, SegmentRecorder, min_gap_samples
from dtrack.live.sources import ReceiverInput, SourceConfig, parse_stream
from dtrack.sim import Scenario
from dtrack.sim.iq import IqSimConfig, write_iq_capture
from live_helpers import Proc, dtrack, free_port_block

FS = 250e3


def test_tag_header_round_trip_and_pmts():
    tags = [Tag(10, "rx_time", (1_800_000_000, 0.25)), Tag(12, "rx_freq", 1.85e9), Tag(13, "note", "hi")]
    raw = tag_header(10, tags) + b"\x01\x02\x03\x04"
    offset, got, start = parse_tag_header(raw)
    assert offset == 10 and raw[start:] == b"\x01\x02\x03\x04"
    assert [(t.offset, t.key, t.value) for t in got] == [(t.offset, t.key, t.value) for t in tags]
    assert rx_time_ns(got[0].value) == 1_800_000_000_250_000_000
    # header layout of gr-zeromq's gen_tag_header: magic, version, offset, ntags (little-endian)
    assert struct.unpack_from("<HBQQ", raw) == (0x5FF0, 1, 10, 3)
    # PMTs as pmt_serialize.cc writes them (big-endian): a pair, an int32, a uniform f32 vector
    pair = bytes([0x07, 0x03]) + struct.pack(">i", -5) + bytes([0x06])
    assert read_pmt(pair) == ((-5, None), len(pair))
    uvec = bytes([0x0a, 0x08]) + struct.pack(">I", 2) + bytes([1, 0]) + struct.pack(">2f", 1.5, -2.0)
    assert read_pmt(uvec)[0] == [1.5, -2.0]
    with pytest.raises(TagHeaderError, match="magic"):
        parse_tag_header(b"\x00" * 32)


def test_stream_urls():
    s = parse_stream("zmq-sub://127.0.0.1:5555?tags=1&key=rx1")
    assert (s.scheme, s.host, s.port, s.tags, s.key) == ("zmq-sub", "127.0.0.1", 5555, True, "rx1")
    for bad in ("udp://1.2.3.4:5", "tcp://host", "tcp://h:1?tags=1", "zmq-sub://h:1?x=1"):
        with pytest.raises(Exception):
            parse_stream(bad)


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.integers(-2000, 2000, (n, 2, 2))).astype("<i2")     # ci16: frames x channel x (I, Q)


def test_untagged_bytes_split_anywhere_give_the_same_frames():
    cfg = SourceConfig("rx1", (parse_stream("tcp://127.0.0.1:1"),), "ci16_le", FS, "2026-01-01T00:00:00Z")
    inp = ReceiverInput(cfg)
    data = _frames(1000).tobytes()
    cuts = [0, 3, 7, 8, 1001, 2222, 4000]
    for a, b in zip(cuts, cuts[1:] + [len(data)]):
        inp.feed(0, data[a:b], arrival_ns=1)
    chunks = []
    while (c := inp.pop()) is not None:
        chunks.append(c)
    assert chunks[0].pos == 0 and all(c.pos == p.end for p, c in zip(chunks, chunks[1:]))
    got = np.concatenate([c.frames for c in chunks]).view("<i2").reshape(-1, 2, 2)
    assert np.array_equal(got, _frames(1000))


def test_tagged_offsets_place_lost_messages_as_gaps():
    cfg = SourceConfig("rx1", (parse_stream("zmq-sub://127.0.0.1:1?tags=1"),), "ci16_le", FS)
    inp = ReceiverInput(cfg)
    f = _frames(300)
    t_ns = 1_800_000_000_123_456_000
    # items are single-channel samples (interleaved): 2 per frame; 100 frames, then 50 lost, then 150
    inp.feed(0, f[:100].tobytes(), 0, [Tag(0, "rx_time", (t_ns // 10**9, (t_ns % 10**9) / 1e9))])
    inp.feed(0, f[150:].tobytes(), 300)
    a, b = inp.pop(), inp.pop()
    assert inp.start_ns == t_ns and (a.pos, len(a.frames), b.pos, len(b.frames)) == (0, 100, 150, 150)
    assert inp.stats.lost_frames == 50


def test_two_streams_are_paired_by_position():
    cfg = SourceConfig("rx1", (parse_stream("zmq-sub://h:1?tags=1"), parse_stream("zmq-sub://h:2?tags=1")),
                       "ci16_le", FS, "2026-01-01T00:00:00Z")
    inp = ReceiverInput(cfg)
    f = _frames(200)
    ref, surv = f[:, 0].copy(), f[:, 1].copy()
    inp.feed(0, ref[:120].tobytes(), 0)
    inp.feed(1, surv[:50].tobytes(), 0)
    inp.feed(1, surv[50:200].tobytes(), 50)
    inp.feed(0, ref[120:].tobytes(), 120)
    chunks = []
    while (c := inp.pop()) is not None:
        chunks.append(c)
    got = np.concatenate([c.frames for c in chunks]).view("<i2").reshape(-1, 2, 2)
    assert chunks[0].pos == 0 and np.array_equal(got, f)


def test_backpressure_drops_with_a_count_and_stays_bounded():
    cfg = SourceConfig("rx1", (parse_stream("tcp://127.0.0.1:1"),), "ci16_le", FS, "2026-01-01T00:00:00Z")
    inp = ReceiverInput(cfg, max_queue_s=0.01)          # 2500 frames
    for _ in range(100):
        inp.feed(0, _frames(1000).tobytes(), arrival_ns=1)
    assert inp.queued_frames <= 2500
    assert inp.stats.dropped_frames == 100_000 - inp.queued_frames


def test_live_timeline_is_what_the_recording_reads_back(tmp_path):
    ns0 = 1_800_000_000_000_000_000
    live = LiveRecording("rx1", FS, "ci16_le", ns0)
    rec = SegmentRecorder(tmp_path / "rx1", "ci16_le", FS, 1.85e9, ns0)
    f = _frames(3000).view("<u4").reshape(-1, 2)        # raw words: reference, surveillance
    for pos, words in ((0, f[:1000]), (1000, f[1000:1500]), (1700, f[1500:2000]),   # a gap of 200
                       (2201, f[2000:2500]),           # a 1-sample gap: widened so the reader sees it
                       (2600, f[2500:2600])):          # late: before the end already given
        p, w = live.append(pos, words, 0)
        rec.write(p, w)
    live.extend_gap(live.end + 300)                     # a receiver dropped at the end
    rec.close()
    assert min_gap_samples(FS) >= 2 and live.trimmed_samples == min_gap_samples(FS) - 1 + 100
    site = {"format": "dtrack-site/1", "frame": "enu",
            "illuminators": [{"id": "bs1", "position_m": [0, 100, 30], "carrier_hz": 1.85e9}],
            "receivers": [{"id": "rx1", "position_m": [0, 0, 1.5], "illuminator": "bs1", "recording": "rx1"}]}
    (tmp_path / "site.json").write_text(json.dumps(site))
    back = read_capture(tmp_path).recordings[0]
    n = back.n_samples
    assert back.gaps == tuple(g for g in live.gaps if g[1] <= n)
    assert back.datetime == live.datetime
    a, b = back.read(0, n), live.read(0, n)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("livetcp") / "cap"
    cfg = IqSimConfig(sample_rate_hz=FS, duration_s=10.0, mover="none", echo_snr_db=-20.0)
    write_iq_capture(out, Scenario("V", "paper", seed=7, speed_mps=2.5), cfg)
    return out


@pytest.mark.parametrize("listen, publish, layout", [
    ("tcp://127.0.0.1:{}", "tcp://127.0.0.1:{}", "interleaved"),
    # two untagged streams could not be aligned to the sample; GNU Radio's tags align them
    ("zmq-pull://127.0.0.1:{}?tags=1", "zmq-push://127.0.0.1:{}?tags=1", "two-streams")])
def test_session_replays_to_the_same_track(capture, tmp_path, listen, publish, layout):
    base = free_port_block(6)
    live = Proc(dtrack("live", capture / "site.json", "--source-base", listen.format(base),
                       "--layout", layout, "--sample-rate-hz", FS, "--session", tmp_path / "s",
                       "--no-page", "--duration-s", 60), tmp_path / "live.log")
    pub = None
    try:
        live.first_json(60)
        # real time, not faster: on a slow or busy machine a session fed at twice real time
        # fell behind (front end 2.2x real time at idle on a slow 2-core box) and caught too
        # few of the 10 s (0-12 track points); what is compared below does not depend on it
        pub = Proc(dtrack("simulate", "--publish-from", capture, "--publish", publish.format(base),
                          "--publish-layout", layout, "--publish-speed", 1), tmp_path / "pub.log")
        assert pub.wait(60) == 0
        live.kill(signal.SIGINT)
        assert live.wait(120) == 0, (tmp_path / "live.log").read_text()[-2000:]
        done = json.loads([ln for ln in live.lines if ln.startswith("{")][-1])
        assert done["error"] is None and done["track_points"] > 20
        out = tmp_path / "s" / "out"
        summary = json.loads((out / "summary.json").read_text())
        assert done["trustworthy"] is summary["trustworthy"]
        rep = tmp_path / "rep"
        proc = subprocess.run(dtrack("track", tmp_path / "s" / "capture", "--out", rep, "--no-progress",
                                     "--no-plots"), capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        # the verdict on the recorded seconds is the replay's, reasons and all (how many
        # seconds the session caught depends on when it joined, so the verdict itself may vary)
        replayed = json.loads((rep / "summary.json").read_text())
        assert (summary["trustworthy"], summary["why"]) == (replayed["trustworthy"], replayed["why"])
        for name in ("track_online.csv", "track.csv"):
            a, b = read_track(out / name), read_track(rep / name)
            assert len(a.t_s) == len(b.t_s) and np.abs(a.position_m - b.position_m).max() < 0.01
        report = json.loads((out / "live.json").read_text())
        # on a busy machine PUSH may drop messages at its high-water mark: then gaps, one segment each
        for r in report["receivers"].values():
            assert r["segments"] == 1 or r["lost_samples"] > 0, r
    finally:
        if pub is not None:
            pub.close()
        live.close()


def _sse_updates(port, n_updates, timeout_s):
    """The first ``n_updates`` update messages of /events (each a list of events)."""
    import http.client
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
    conn.request("GET", "/events")
    resp = conn.getresponse()
    event, out = None, []
    while len(out) < n_updates:
        line = resp.readline().decode().rstrip("\n")
        if line.startswith("event:"):
            event = line.split(":", 1)[1].strip()
        elif line.startswith("data:") and event == "update":
            out.append(json.loads(line[5:]))
    conn.close()
    return out


def test_a_track_point_is_pushed_at_once_with_what_waited():
    """With a push period of 1000 s, a track point still reaches the page at once (the
    connection's 20 s timeout would fail otherwise), and the frame added before it rides along."""
    import threading
    from dtrack.live.server import PageServer
    from dtrack.live.state import PageState

    state = PageState({"receivers": [], "illuminators": []})
    server = PageServer(state, push_hz=1e-3).start()
    try:
        got = {}
        reader = threading.Thread(target=lambda: got.update(u=_sse_updates(server.port, 1, 20.0)), daemon=True)
        reader.start()
        while server.clients == 0:
            reader.join(0.01)
        state.add_frame({"t_s": 1.0, "k": 0, "rx": {}})
        state.add_track({"t_s": 1.0, "p": [1.0, 2.0], "v": [0.0, 0.0], "cov": [[1, 0], [0, 1]], "target": 0})
        reader.join(20.0)
        assert "u" in got, "no update within 20 s: the track point waited for the push period"
        kinds = [e["type"] for e in got["u"][0]]
        assert kinds == ["frame", "track"] and got["u"][0][1]["p"] == [1.0, 2.0]
    finally:
        server.stop()


def test_a_session_no_radio_ever_sends_to_ends_cleanly(capture, tmp_path):
    """Every receiver silent from start to stop (radios never connected): a session,
    not an error. Exit 0, zero instants, untrusted, and the capture's site.json still reads back."""
    from dtrack.io.site import read_site
    base = free_port_block(3)
    live = Proc(dtrack("live", capture / "site.json", "--source-base", f"zmq-pull://127.0.0.1:{base}?tags=1",
                       "--sample-rate-hz", FS, "--session", tmp_path / "s", "--no-page", "--duration-s", 2),
                tmp_path / "live.log")
    try:
        assert live.wait(60) == 0, (tmp_path / "live.log").read_text()[-2000:]
        done = json.loads([ln for ln in live.lines if ln.startswith("{")][-1])
        assert done["instants"] == 0 and done["track_points"] == 0 and done["trustworthy"] is False
        report = json.loads((tmp_path / "s" / "out" / "live.json").read_text())
        assert report["instants"] == 0 and report["error"] is None
        assert [r["state"] for r in report["receivers"].values()] == ["waiting"] * 3
        assert len(read_site(tmp_path / "s" / "capture" / "site.json").receivers) == 3
    finally:
        live.close()


def test_a_late_listener_is_placed_by_the_tag_at_any_speed(tmp_path):
    """A PULL that connects after the first messages (dropped by PUSH) still gets an
    ``rx_time``: its first message's tag is the capture's time of that item,
    ``epoch + start_s + offset / fs``, at half speed too (placing by arrival would be
    off by the time missed)."""
    import zmq
    from dtrack.live.publisher import CapturePublisher
    cap = tmp_path / "cap"
    write_iq_capture(cap, Scenario("V", "paper", seed=3, speed_mps=2.5),
                     IqSimConfig(sample_rate_hz=FS, duration_s=2.0, mover="none"))
    recs = read_capture(cap).recordings
    base = free_port_block(3)
    pub = CapturePublisher(cap, f"zmq-push://127.0.0.1:{base}?tags=1", speed=0.5).start()
    ctx = zmq.Context()
    try:
        time.sleep(0.4)                       # about 0.15 s of capture went out to nobody
        for i, rec in enumerate(recs):
            sock = ctx.socket(zmq.PULL)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(f"tcp://127.0.0.1:{base + i}")
            assert sock.poll(3000), rec.receiver_id
            offset, tags, _ = parse_tag_header(sock.recv())
            sock.close()
            item = offset // 2                # interleaved: two items per sample
            assert item > 0                   # joined late
            (tag,) = [t for t in tags if t.key == "rx_time"]
            assert tag.offset == offset
            want_ns = (pub.epoch + rec.start_s + item / rec.sample_rate_hz) * 1e9
            assert abs(rx_time_ns(tag.value) - want_ns) < 1e3
    finally:
        pub.stop()
        ctx.term()
