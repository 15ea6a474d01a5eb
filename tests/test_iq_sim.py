"""IQ-level simulator: exact OFDM synthesis, delays, Doppler sign, reproducibility."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from dtrack.frontend.caf import zero_delay_caf
from dtrack.frontend.cancel import cancel_clutter
from dtrack.io.capture import read_capture
from dtrack.io.tables import read_detections, read_truths
from dtrack.sim import Scenario
from dtrack.sim.doppler import mean_dopplers_hz
from dtrack.sim.iq import SYMBOL_START_S, IqScene, IqSimConfig, LteLikeSource, write_iq_capture


def test_synthesis_equals_ifft_ofdm():
    # At 1.92 MS/s the LTE numerology is integral (128-point IFFT, CP 10/9):
    # the exact subcarrier sum must equal textbook CP-OFDM.
    src = LteLikeSource(1.92e6, 1.08e6, seed=3)
    slot = src.synthesize(960 * 4, 960, 0.0) / src.gain
    grid = src._grid(4, 1)[0]
    cp = [10] + [9] * 6
    pieces = []
    for s in range(7):
        spec = np.zeros(128, complex)
        spec[src.subcarrier % 128] = grid[s]
        sym = np.fft.ifft(spec) * 128
        pieces.append(np.concatenate([sym[-cp[s]:], sym]))
    np.testing.assert_allclose(slot, np.concatenate(pieces), atol=2e-4 * np.abs(slot).max())
    assert SYMBOL_START_S[-1] == pytest.approx((138 + 5 * 137) / 1.92e6)


def test_delays_are_exact_and_chunking_is_invisible():
    src = LteLikeSource(250e3, 2.4e6, seed=5)
    a = src.synthesize(5000, 3000, 3 / 250e3)
    b = src.synthesize(5000 - 3, 3000, 0.0)
    np.testing.assert_allclose(a, b, atol=1e-5)
    whole = src.synthesize(0, 90000, 1.7e-6)
    parts = np.concatenate([src.synthesize(m, 30000, 1.7e-6) for m in (0, 30000, 60000)])
    np.testing.assert_array_equal(whole, parts)
    assert np.mean(np.abs(whole) ** 2) == pytest.approx(1.0, rel=0.05)


@pytest.mark.parametrize("fs", [2.5e6, 1.92e6, 3.0e6])
def test_fast_synthesis_matches_exact_evaluation(fs):
    # The inverse-FFT synthesis against every subcarrier's exponential
    # evaluated directly at t - delay, fractional delays and a slot-crossing
    # delay included: equal to complex64 rounding (1e-6 of the rms, 1e-5 max).
    src = LteLikeSource(fs, 2.4e6, seed=11)
    assert src._dft_len is not None
    for m0, n, delay in ((0, 4000, 0.0), (12345, 30000, 3.21e-6), (777, 5000, 1.234567e-3)):
        fast = src.synthesize(m0, n, delay)
        exact = src.synthesize(m0, n, delay, exact=True)
        rms = np.sqrt(np.mean(np.abs(exact) ** 2))
        assert np.sqrt(np.mean(np.abs(fast - exact) ** 2)) < 1e-6 * rms
        assert np.abs(fast - exact).max() < 1e-5 * rms


def test_lte_power_envelope_has_ambiguity_lines():
    src = LteLikeSource(250e3, 2.4e6, seed=1)
    x = src.synthesize(0, 250000, 0.0)                      # 1 s
    blocks = (np.abs(x) ** 2).reshape(-1, 25).sum(1)          # 0.1 ms
    f = np.fft.fftfreq(len(blocks), 0.1e-3)
    p = np.abs(np.fft.fft(blocks - blocks.mean())) ** 2
    floor = np.median(p)
    for line_hz in (1000.0, 200.0):
        assert p[np.argmin(np.abs(f - line_hz))] > 10 * floor   # > 10 dB up


@pytest.fixture(scope="module")
def clean_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("iq") / "clean"
    cfg = IqSimConfig(sample_rate_hz=100e3, duration_s=2.0, mover="none", fluct_cnr_db=-300.0,
                      echo_snr_db=-10.0, datatype="cf32_le")
    info = write_iq_capture(out, Scenario("L", "paper", seed=4), cfg)
    return out, info


def test_echo_doppler_matches_contract_sign(clean_capture):
    out, info = clean_capture
    cap = read_capture(out)
    site, flight, _ = Scenario("L", "paper", seed=4).build()
    for i, rec in enumerate(cap.recordings):
        fs = rec.sample_rate_hz
        n0 = int(round((0.5 - rec.start_s) * fs))
        n = int(0.5 * fs)
        ref, surv = rec.read(n0, n)
        hist = rec.read(n0 - 16, 16)[0]
        e, _ = cancel_clutter(ref, surv, 10, history=hist)
        dop, power = zero_delay_caf(e, ref, fs, nfft=1 << 22)
        band = np.abs(dop) < 150
        band &= np.abs(dop) > 3
        f_peak = dop[band][np.argmax(power[band])]
        truth = mean_dopplers_hz(site, flight, [0.75], 0.5)[i, 0]
        assert f_peak == pytest.approx(truth, abs=0.15), rec.receiver_id


def test_capture_layout_and_reproducibility(clean_capture, tmp_path):
    out, info = clean_capture
    assert {p.name for p in out.iterdir()} >= {"site.json", "truth.csv", "sim.json", "rx1.sigmf-meta",
                                               "rx1.sigmf-data", "rx3.sigmf-data"}
    cap = read_capture(out)
    assert len({r.start_s for r in cap.recordings}) == 3                # different start times
    assert len(set(info["oscillator_offsets_hz"])) == 3
    again = tmp_path / "again"
    write_iq_capture(again, Scenario("L", "paper", seed=4), IqSimConfig(**json.loads(
        (out / "sim.json").read_text())["config"]))
    digest = [hashlib.sha256((d / "rx2.sigmf-data").read_bytes()).hexdigest() for d in (out, again)]
    assert digest[0] == digest[1]


def test_oscillator_offset_is_common_to_both_channels(clean_capture):
    out, info = clean_capture
    rec = read_capture(out).recordings[0]
    ref, surv = rec.read(0, 50000)
    # The leaked direct path dominates surv: surv*conj(ref) has no oscillator
    # rotation, while ref alone rotates at the offset.
    prod = surv * np.conj(ref)
    phase_drift = np.angle(prod[40000:].mean() / prod[:10000].mean())
    assert abs(phase_drift) < 0.05


def test_simulate_script_iq_level(tmp_path):
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "cap"
    proc = subprocess.run([sys.executable, str(root / "scripts" / "simulate.py"), "--level", "iq", "--flight", "U",
                           "--seed", "3", "--out", str(out), "--sample-rate-hz", "40000", "--duration-s", "1",
                           "--datatype", "cf32_le", "--mover", "person", "--no-progress"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["sample_rate_hz"] == 40000 and info["duration_s"] == 1.0
    cap = read_capture(out)
    assert all(r.datatype == "cf32_le" for r in cap.recordings)
    bad = subprocess.run([sys.executable, str(root / "scripts" / "simulate.py"), "--level", "iq", "--out",
                          str(tmp_path / "bad"), "--sample-rate-hz", "1001"], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "sample_rate_hz" in bad.stderr


# ------------------------------------------------------------------ movers

def test_config_movers_keep_the_old_samples(tmp_path):
    """The drone with no mover, a car and a person (IqSimConfig.mover) are one list of Movers
    now: the surveillance samples equal those the code wrote before (pinned at 200 random
    indices per receiver, cf32, written by the single-mover simulator of commit 4cad9fd)."""
    pin = np.load(Path(__file__).parent / "data" / "iq_movers_pin.npz")
    for mover, start in (("none", -1.0), ("car", 0.2), ("person", -1.0)):
        out = tmp_path / mover
        cfg = IqSimConfig(sample_rate_hz=40e3, duration_s=1.5, mover=mover, mover_start_s=start,
                          datatype="cf32_le", mover_snr_db=0.0, echo_snr_db=-10.0)
        write_iq_capture(out, Scenario("V", "paper", seed=5), cfg)
        for rec in read_capture(out).recordings:
            idx = pin[f"{mover}/{rec.receiver_id}/index"]
            surv = rec.read(0, rec.n_samples)[1][idx]
            # the echoes are about 1 (car, person: 0 dB) and 0.3 (drone); the samples about 100
            np.testing.assert_allclose(surv, pin[f"{mover}/{rec.receiver_id}/surv"], rtol=0, atol=1e-3,
                                       err_msg=f"{mover} {rec.receiver_id}")
        truths = read_truths(out / "truths.csv")
        assert len(truths) == (1 if mover == "none" else 2)


@pytest.fixture(scope="module")
def walker_car_capture(tmp_path_factory):
    from dtrack.frontend import FrontendConfig
    from dtrack.pipeline import run_frontend_outputs
    root = tmp_path_factory.mktemp("walker_car")
    fs = 100e3
    # the default per-sample SNR scaled to keep the integrated SNR of 2.5 MS/s
    cfg = IqSimConfig(sample_rate_hz=fs, duration_s=3.0, echo_snr_db=-30 + 10 * np.log10(2.5e6 / fs),
                      datatype="cf32_le")
    info = write_iq_capture(root / "capture", IqScene("walker-car", 3), cfg)
    fe = FrontendConfig(workers=1)
    run_frontend_outputs(root / "capture", root / "out", fe, plots=False)
    return root, info, fe


def test_scene_capture_holds_every_movers_echo(walker_car_capture):
    """detections.csv of the front end on an IQ walker-car capture holds each mover's Doppler at
    each receiver, against dtrack.sim.doppler.mean_dopplers_hz on make_scene's movers.

    Tolerance: half the Doppler resolution 1/T of the window, 1/(2T).  Instants counted: the
    whole window in view, the mover at least 2/T (the Hann taper's first null) from every other
    mover's Doppler (closer, two echoes are one peak), and |f| at least near_zero_refine_hz +
    1/(2T) (nearer zero the front end fits one echo and the cancellation residue)."""
    from dtrack.io.site import read_site
    from dtrack.sim.movers import make_scene
    root, info, fe = walker_car_capture
    site = read_site(root / "capture" / "site.json")
    _, movers, _ = make_scene("walker-car", 3, duration_s=info["duration_s"])
    assert [m["kind"] for m in info["movers"]] == ["drone", "walker", "car"]
    det = read_detections(root / "out" / "detections.csv", site.receiver_ids)
    T = fe.window_s
    tol_hz = 0.5 / T
    for j, m in enumerate(movers):
        checked = 0
        for i, rid in enumerate(site.receiver_ids):
            t, f, _ = det.for_receiver(rid)
            inst = np.unique(t)
            truth = np.array([mean_dopplers_hz(site, mv.path, inst, T)[i] for mv in movers])
            sep = np.min(np.abs(np.delete(truth, j, axis=0) - truth[j]), axis=0)
            usable = (m.in_view(inst - T / 2) & m.in_view(inst + T / 2) & (sep >= 2 / T)
                      & (np.abs(truth[j]) >= fe.near_zero_refine_hz + tol_hz)
                      & (np.abs(truth[j]) <= fe.doppler_max_hz - tol_hz))
            if usable.sum() < 10:
                continue
            err = np.array([np.min(np.abs(f[t == s] - truth[j, k])) for k, s in enumerate(inst)])
            assert np.mean(err[usable] < tol_hz) > 0.8, (m.kind, rid, np.median(err[usable]))
            checked += 1
        assert checked >= 2, m.kind          # every mover seen at two receivers at least
    truths = read_truths(root / "capture" / "truths.csv")
    for j, m in enumerate(movers):
        np.testing.assert_allclose(truths[j].position_m, m.path.position_at(truths[j].t_s), atol=1e-5)


def test_simulate_command_iq_scene(tmp_path, capsys):
    """`dtrack simulate --level iq --scene two-drones`: the scene's movers in sim.json and truths.csv."""
    from dtrack.commands.simulate import main
    out = tmp_path / "cap"
    main(["--level", "iq", "--scene", "two-drones", "--seed", "4", "--out", str(out), "--sample-rate-hz", "40000",
          "--duration-s", "1", "--datatype", "ci8", "--no-progress"])
    info = json.loads((out / "sim.json").read_text())
    assert info["scene"] == {"scene": "two-drones", "seed": 4, "layout": "paper"} and info["config"]["mover"] == "none"
    assert [m["kind"] for m in info["movers"]] == ["drone", "drone"]
    truths = read_truths(out / "truths.csv")
    assert set(truths) == {0, 1} and np.all(np.diff(truths[1].t_s) > 0)
    np.testing.assert_allclose(read_truths(out / "truths.csv")[0].position_m[:, :2],
                               np.loadtxt(out / "truth.csv", delimiter=",", skiprows=1)[:, 1:3], atol=1e-5)


def test_simulate_command_scene_needs_a_level_with_movers(tmp_path):
    from dtrack.commands.simulate import main
    from dtrack.errors import OutputError
    with pytest.raises(OutputError, match="--scene needs --level iq"):
        main(["--scene", "walker-car", "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()
