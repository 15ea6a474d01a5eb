"""Capture folders: strict reading per capture-format.md, one error per rule."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dtrack.errors import CaptureError, SiteError
from dtrack.io.capture import RecordingWriter, parse_utc_datetime, read_capture
from dtrack.sim import Scenario
from dtrack.sim.iq import IqSimConfig, write_iq_capture

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("cap") / "good"
    write_iq_capture(out, Scenario("V", "paper", seed=1), IqSimConfig(sample_rate_hz=40e3, duration_s=1.0,
                                                                       mover="none"))
    return out


def _copy(capture, tmp_path):
    dst = tmp_path / "cap"
    shutil.copytree(capture, dst)
    return dst


def _edit_meta(folder, fn, name="rx2"):
    path = folder / f"{name}.sigmf-meta"
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))
    return path


def test_good_capture_aligned_by_datetime(capture):
    cap = read_capture(capture)
    info = json.loads((capture / "sim.json").read_text())
    assert [r.receiver_id for r in cap.recordings] == ["rx1", "rx2", "rx3"]
    starts = [r.start_s for r in cap.recordings]
    assert min(starts) == 0.0
    np.testing.assert_allclose(starts, info["start_offsets_s"], atol=1e-9)
    for r in cap.recordings:
        assert r.datatype == "ci16_le" and r.sample_rate_hz == 40e3
        assert r.frequency_hz == cap.site.illuminator_of(cap.site.receivers[cap.site.receiver_index(r.receiver_id)]).carrier_hz
        # lengths differ because starts differ and all end together
        assert abs(r.end_s - 1.0) < 1e-6


def test_read_spans_and_zero_padding(capture):
    rec = read_capture(capture).recordings[0]
    ref, surv = rec.read(-5, 20)
    assert ref.dtype == np.complex64 and np.all(ref[:5] == 0) and np.any(ref[5:] != 0)
    whole = rec.read(0, rec.n_samples)[1]
    chunks = np.concatenate([s for _, _, s in rec.iter_chunks(777)])
    np.testing.assert_array_equal(whole, chunks)
    tail = rec.read(rec.n_samples - 3, 10)[0]
    assert np.all(tail[3:] == 0)


def test_cf32_and_ci16_read_alike(tmp_path):
    rng = np.random.default_rng(0)
    x = (rng.standard_normal(1000) + 1j * rng.standard_normal(1000)).astype(np.complex64) * 100
    for dt in ("cf32_le", "ci16_le"):
        w = RecordingWriter(tmp_path / dt, dt, 1e6, 1e9, "2026-01-01T00:00:00Z")
        w.write(x, 2 * x)
        w.close()
    from dtrack.io.capture import read_recording_meta
    a, _, _ = read_recording_meta(tmp_path / "cf32_le.sigmf-meta", tmp_path / "cf32_le.sigmf-data", 1e9)
    b, _, _ = read_recording_meta(tmp_path / "ci16_le.sigmf-meta", tmp_path / "ci16_le.sigmf-data", 1e9)
    ra, sa = a.read(0, 1000)
    rb, sb = b.read(0, 1000)
    np.testing.assert_allclose(ra, x, rtol=1e-6)
    assert np.abs(rb - x).max() <= 0.5 * np.sqrt(2) + 1e-6 and np.abs(sb - 2 * x).max() <= 0.71


def test_read_into_with_reused_buffers_equals_read(tmp_path):
    # The streaming reader's path (reused scratch, spans past both ends,
    # changing sizes) against independent values: what was written.
    rng = np.random.default_rng(1)
    x = np.round((rng.standard_normal(3000) + 1j * rng.standard_normal(3000)) * 300).astype(np.complex64)
    from dtrack.io.capture import read_recording_meta
    for dt in ("cf32_le", "ci16_le"):
        w = RecordingWriter(tmp_path / dt, dt, 1e6, 1e9, "2026-01-01T00:00:00Z")
        w.write(x, -3 * x)
        w.close()
        rec, _, _ = read_recording_meta(tmp_path / f"{dt}.sigmf-meta", tmp_path / f"{dt}.sigmf-data", 1e9)
        scratch = {}
        for start, count in ((-7, 500), (100, 500), (2800, 500), (0, 3000), (-10, 3020), (5000, 4)):
            ref = np.full(count, 99 + 9j, np.complex64)
            surv = ref.copy()
            rec.read_into(start, ref, surv, scratch)
            want = np.zeros(count, np.complex64)
            lo, hi = max(start, 0), min(start + count, 3000)
            if hi > lo:
                want[lo - start:hi - start] = x[lo:hi]
            np.testing.assert_array_equal(ref, want)
            np.testing.assert_array_equal(surv, -3 * want)


BAD_META = [
    ("datatype", lambda m: m["global"].__setitem__("core:datatype", "cf64_le"), "core:datatype"),
    ("real datatype", lambda m: m["global"].__setitem__("core:datatype", "rf32_le"), "core:datatype"),
    ("channels", lambda m: m["global"].__setitem__("core:num_channels", 1), "core:num_channels"),
    ("no channels", lambda m: m["global"].pop("core:num_channels"), "core:num_channels"),
    ("no rate", lambda m: m["global"].pop("core:sample_rate"), "core:sample_rate"),
    ("zero rate", lambda m: m["global"].__setitem__("core:sample_rate", 0), "core:sample_rate"),
    ("text rate", lambda m: m["global"].__setitem__("core:sample_rate", "40k"), "core:sample_rate"),
    ("sample start", lambda m: m["captures"][0].__setitem__("core:sample_start", 5), "core:sample_start"),
    ("frequency", lambda m: m["captures"][0].__setitem__("core:frequency", 1.86e9), "core:frequency"),
    ("no frequency", lambda m: m["captures"][0].pop("core:frequency"), "core:frequency"),
    ("datetime no Z", lambda m: m["captures"][0].__setitem__("core:datetime", "2026-03-14T10:00:00.1"),
     "core:datetime"),
    ("datetime offset", lambda m: m["captures"][0].__setitem__("core:datetime", "2026-03-14T10:00:00+01:00"),
     "core:datetime"),
    ("datetime invalid", lambda m: m["captures"][0].__setitem__("core:datetime", "2026-13-14T10:00:00Z"),
     "core:datetime"),
    ("no datetime", lambda m: m["captures"][0].pop("core:datetime"), "core:datetime"),
    ("no captures", lambda m: m.__setitem__("captures", []), "captures"),
]


@pytest.mark.parametrize("name,edit,field", BAD_META, ids=[b[0] for b in BAD_META])
def test_malformed_metadata(capture, tmp_path, name, edit, field):
    folder = _copy(capture, tmp_path)
    path = _edit_meta(folder, edit)
    with pytest.raises(CaptureError) as err:
        read_capture(folder)
    msg = str(err.value)
    assert str(path) in msg and field in msg and "\n" not in msg


def test_partial_frame(capture, tmp_path):
    folder = _copy(capture, tmp_path)
    with open(folder / "rx3.sigmf-data", "ab") as fh:
        fh.write(b"\0\0\0")
    with pytest.raises(CaptureError, match=r"rx3\.sigmf-data: \(size\): .*whole number"):
        read_capture(folder)


@pytest.mark.parametrize("suffix", [".sigmf-data", ".sigmf-meta"])
def test_missing_files(capture, tmp_path, suffix):
    folder = _copy(capture, tmp_path)
    (folder / f"rx1{suffix}").unlink()
    with pytest.raises(CaptureError, match=rf"rx1\{suffix}: \(file\): .*not found"):
        read_capture(folder)


def test_bad_json_and_site(capture, tmp_path):
    folder = _copy(capture, tmp_path)
    (folder / "rx2.sigmf-meta").write_text("{not json")
    with pytest.raises(CaptureError, match=r"rx2\.sigmf-meta: \(json, line 1\)"):
        read_capture(folder)
    (folder / "site.json").unlink()
    with pytest.raises(SiteError, match=r"site\.json"):
        read_capture(folder)


def test_datetime_fraction_beyond_microseconds():
    whole, frac = parse_utc_datetime("2026-03-14T10:00:00.123456789Z")
    assert whole.second == 0 and abs(frac - 0.123456789) < 1e-12


def test_frontend_script_one_line_exit_2(capture, tmp_path):
    folder = _copy(capture, tmp_path)
    _edit_meta(folder, lambda m: m["captures"][0].__setitem__("core:frequency", 1.0e9))
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "frontend.py"), str(folder), "--out",
                           str(tmp_path / "out"), "--no-progress"], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "rx2.sigmf-meta" in lines[0] and "core:frequency" in lines[0]
