"""Front end: cancellation, CAF, CFAR, Kalman, streaming == batch, end to end."""

import argparse

import numpy as np
import pytest

from dtrack.config import add_dataclass_flags, resolve, section_to_dataclass
from dtrack.errors import ConfigError
from dtrack.frontend import FrontendConfig, process_capture, stream_capture
from dtrack.frontend.caf import block_caf, fft_length, zero_delay_caf
from dtrack.frontend.cancel import (block_lag_products, cancel_clutter, cancelled_block_products, column_set,
                                    delayed_columns, normal_equations_from_blocks, solve_weights)
from dtrack.frontend.detect import ca_cfar, cfar_false_alarm_probability, find_candidates, refine_peak
from dtrack.frontend.kalman import DopplerTracker, kalman_filter, rts_smooth
from dtrack.frontend.stream import ReceiverFrontend
from dtrack.io.capture import read_capture
from dtrack.sim import Scenario
from dtrack.sim.doppler import mean_dopplers_hz
from dtrack.sim.iq import IqSimConfig, write_iq_capture


def _cn(rng, n):
    return ((rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(2)).astype(np.complex64)


def _scene(rng, n, fs, f_echo=12.3, hist=16):
    """Reference with history, surveillance with leak, clutter, an echo and noise."""
    r_all = _cn(rng, n + hist) * 30
    r, history = r_all[hist:], r_all[:hist]
    t = np.arange(n) / fs
    s = 10 * r + 3 * r_all[hist - 2: hist - 2 + n] - 2j * r_all[hist - 5: hist - 5 + n]
    s = s + 0.05 * r * np.exp(2j * np.pi * f_echo * t) + _cn(rng, n)
    return r, s.astype(np.complex64), history


def test_cancel_clutter_is_exact_least_squares():
    rng = np.random.default_rng(1)
    r, s, hist = _scene(rng, 3000, 1e4)
    taps, freqs = column_set(6, 1, 2.0, 2)
    e, w = cancel_clutter(r, s, history=hist, taps=taps, freqs_hz=freqs, fs_hz=1e4)
    C = delayed_columns(r.astype(complex), taps, freqs, 1e4, hist.astype(complex))
    w_ref = np.linalg.lstsq(C, s.astype(complex), rcond=None)[0]
    np.testing.assert_allclose(w, w_ref, rtol=1e-6, atol=1e-9)
    # the residual is orthogonal to every column (normal equations)
    assert np.abs(C.conj().T @ e).max() < 1e-6 * np.abs(C.conj().T @ s).max()


@pytest.mark.parametrize("doppler_columns", [0, 2])
def test_block_form_matches_full_window_eca(doppler_columns):
    rng = np.random.default_rng(2)
    fs, L, W, K = 20e3, 10, 1000, 8
    r, s, hist = _scene(rng, L * W, fs)
    taps, freqs = column_set(K, doppler_columns, 1.0, 2)
    t_b = (np.arange(W) * L + (L - 1) / 2) / fs - L * W / fs / 2
    t0 = -L * W / fs / 2
    e, w_exact = cancel_clutter(r, s, history=hist, taps=taps, freqs_hz=freqs, fs_hz=fs)
    z_exact = (e * np.conj(r)).reshape(W, L).sum(1)
    q, x = block_lag_products(r, s, K, L, hist)
    edges = (hist[-(K - 1):], t0, r[-(K - 1):], -t0)
    A, p = normal_equations_from_blocks(q, x, t_b, taps, freqs, edges)
    w = solve_weights(A, p)
    z = cancelled_block_products(q, x, t_b, taps, freqs, w)
    # The canceller removed the direct path and clutter (50 dB over noise) ...
    assert np.linalg.norm(z_exact) < 1e-2 * np.linalg.norm((s * np.conj(r)).reshape(W, L).sum(1))
    # ... and the block form equals full-window ECA: exactly for plain taps
    # (edge terms included), to the block-phase approximation with Doppler columns.
    tol = 1e-4 if not doppler_columns else 2e-2
    assert np.linalg.norm(z - z_exact) < tol * np.linalg.norm(z_exact)
    if not doppler_columns:  # (with Doppler columns the weights are ill-conditioned, the residual is not)
        np.testing.assert_allclose(w, w_exact, rtol=0, atol=1e-6 * np.abs(w_exact).max())


def test_caf_peak_at_injected_doppler():
    rng = np.random.default_rng(3)
    fs, L = 40e3, 20
    n = int(0.5 * fs)
    r = _cn(rng, n)
    f0 = 37.3
    t = np.arange(n) / fs
    s = 0.2 * r * np.exp(2j * np.pi * f0 * t) + _cn(rng, n)      # 29 dB after integration
    z = (s * np.conj(r)).reshape(-1, L).sum(1)
    cfg = FrontendConfig()
    nb = n // L
    dop, power = block_caf(z, L / fs, fft_length(nb, 4), "hann")
    f, snr, _ = find_candidates(dop, power, cfg)
    assert f[0] == pytest.approx(f0, abs=0.1)    # CRLB x Hann: 0.04 Hz
    assert snr[0] > 20
    full_f, full_p = zero_delay_caf(s, r, fs, nfft=1 << 18)
    sel = np.abs(full_f) < 150
    assert full_f[sel][np.argmax(full_p[sel])] == pytest.approx(f0, abs=0.2)


def test_refine_peak_sub_bin():
    n, nfft = 1000, 4096
    for f0 in (10.0, 10.13, 10.37, -20.41):
        z = np.exp(2j * np.pi * f0 * np.arange(n) * 5e-4)
        dop, p = block_caf(z, 5e-4, nfft, "hann")
        i = int(np.argmax(p))
        off, _ = refine_peak(p, i, dop[1] - dop[0])
        assert dop[i] + off == pytest.approx(f0, abs=0.01)


def test_cfar_false_alarm_rate_matches_theory():
    rng = np.random.default_rng(4)
    C, G, pfa = 16, 2, 1e-3
    gamma = 2 * C * (pfa ** (-1 / (2 * C)) - 1)
    assert cfar_false_alarm_probability(gamma, C) == pytest.approx(pfa)
    noise = rng.exponential(1.0, size=400_000)
    detected, est = ca_cfar(noise, gamma, C, G)
    assert detected.mean() == pytest.approx(pfa, rel=0.2)
    assert est.mean() == pytest.approx(1.0, rel=0.01)
    # a target 20 dB up is found
    noise[1000] = 100.0
    assert ca_cfar(noise, gamma, C, G)[0][1000]


def test_rts_smoother_reduces_noise_and_filter_is_causal():
    rng = np.random.default_rng(5)
    t = np.arange(200) * 0.05
    truth = 12.0 - 1.5 * t + 0.05 * t**2
    sigma = np.full(len(t), 0.3)
    z = truth + sigma * rng.standard_normal(len(t))
    z[50:55] = np.nan
    x0, P0 = np.array([z[0], 0.0]), np.diag([1.0, 100.0])
    xs, _ = rts_smooth(t, z, sigma, 5.0, x0, P0)
    ok = np.isfinite(z)
    raw = np.sqrt(np.mean((z[ok] - truth[ok]) ** 2))
    smooth = np.sqrt(np.mean((xs[10:, 0] - truth[10:]) ** 2))
    assert smooth < 0.5 * raw
    assert np.abs(xs[50:55, 0] - truth[50:55]).max() < 0.5     # gap filled
    _, _, xf, _ = kalman_filter(t, z, sigma, 5.0, x0, P0)
    z2 = z.copy()
    z2[120:] += 50.0
    _, _, xf2, _ = kalman_filter(t, z2, sigma, 5.0, x0, P0)
    np.testing.assert_array_equal(xf[:120], xf2[:120])


def test_tracker_is_not_captured_by_a_stronger_crossing_mover():
    cfg = FrontendConfig()
    trk = DopplerTracker(cfg)
    rng = np.random.default_rng(6)
    assoc = []
    for k in range(300):
        t = 0.25 + 0.05 * k
        drone = 15.0 - 1.0 * t + 0.05 * rng.standard_normal()
        car = 60.0 - 30.0 * (t - 3.0)          # enters at 3 s, crosses the drone near 4.6 s
        cands, snrs = [drone], [18.0]
        if 3.0 < t < 9.0:
            cands.insert(0, car)
            snrs.insert(0, 30.0)
        if 4.5 < t < 4.8:                      # the drone fades while they cross
            cands, snrs = cands[:1], snrs[:1]
        st = trk.step(t, np.array(cands), np.array(snrs))
        if np.isfinite(st.f_hz):
            assoc.append((t, st.f_hz, 15.0 - 1.0 * t))
    a = np.array(assoc)
    assert len(a) > 250
    assert np.abs(a[:, 1] - a[:, 2]).max() < 1.0


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("fe") / "cap"
    fs = 250e3
    cfg = IqSimConfig(sample_rate_hz=fs, duration_s=8.0, mover="none", echo_snr_db=-30 + 10 * np.log10(2.5e6 / fs))
    write_iq_capture(out, Scenario("V", "paper", seed=7), cfg)
    return out


def test_streaming_caf_equals_straightforward_full_window(small_capture):
    cap = read_capture(small_capture)
    rec = cap.recordings[1]
    cfg = FrontendConfig()
    fe = ReceiverFrontend(rec, cfg)
    for k in range(fe.k_first, fe.k_first + 12):
        fe.process(k)
    power, _ = fe.caf()
    fs = rec.sample_rate_hz
    k = fe.k_first + 11
    n0 = fe.s0 + (k - fe.k_first) * fe.H * fe.L
    n = fe.W * fe.L
    ref, surv = rec.read(n0, n)
    hist = rec.read(n0 - 16, 16)[0]
    e, _ = cancel_clutter(ref, surv, cfg.eca_taps, history=hist)
    z = (e * np.conj(ref)).reshape(fe.W, fe.L).sum(1)
    _, power_ref = block_caf(z, cfg.block_s, fe.nfft, cfg.taper)
    assert np.abs(power - power_ref).max() < 1e-3 * power_ref.max()
    del fs


def test_end_to_end_doppler_rmse_and_stream_equals_batch(small_capture):
    cfg = FrontendConfig()
    res = process_capture(small_capture, cfg)
    site, flight, _ = Scenario("V", "paper", seed=7).build()
    n_inst = len(res.instants_s)
    for i, rid in enumerate(site.receiver_ids):
        t, f = res.measurements.for_receiver(rid)
        truth = mean_dopplers_hz(site, flight, t, cfg.window_s)[i]
        rmse = np.sqrt(np.mean((f - truth) ** 2))
        assert rmse < 0.3, rid
        assert len(t) > 0.8 * n_inst, rid
    # Online output: the causal filter, the same numbers in the same order.
    rows = [(b.t_s, r, f) for b in stream_capture(small_capture, cfg) for r, f in zip(b.receiver, b.doppler_hz)]
    ft = res.filtered
    assert len(rows) == len(ft)
    got = sorted(rows)
    want = sorted(zip(ft.t_s, ft.receiver, ft.doppler_hz))
    for (t1, r1, f1), (t2, r2, f2) in zip(got, want):
        assert r1 == r2 and t1 == pytest.approx(t2) and f1 == pytest.approx(f2, abs=1e-9)


def test_config_toml_and_flags_map_one_to_one():
    cfg = section_to_dataclass(FrontendConfig, {"window_s": 0.4, "eca_taps": 12, "taper": "rect"}, "x.toml",
                               "frontend")
    assert cfg.window_s == 0.4 and cfg.eca_taps == 12 and cfg.taper == "rect"
    with pytest.raises(ConfigError, match="frontend.bogus"):
        section_to_dataclass(FrontendConfig, {"bogus": 1}, "x.toml", "frontend")
    with pytest.raises(ConfigError, match="hop_s"):
        FrontendConfig(hop_s=0.0503)
    p = argparse.ArgumentParser()
    add_dataclass_flags(p, FrontendConfig)
    args = p.parse_args(["--cfar-gamma", "20", "--no-workers"] if False else ["--cfar-gamma", "20"])
    assert resolve(FrontendConfig, args, {"frontend": {"cfar_gamma": 5.0, "hop_s": 0.1}}, "frontend") == \
        FrontendConfig(cfar_gamma=20.0, hop_s=0.1)


def test_smallest_of_cfar_sees_a_weak_echo_beside_a_strong_one():
    rng = np.random.default_rng(8)
    p = rng.exponential(1.0, size=4096)
    C, G = 32, 4
    p[2000] = 10 ** 4.0        # a car, 40 dB
    p[2000 + 20] = 10 ** 1.5   # the drone, 15 dB, inside the car's training cells
    ca, _ = ca_cfar(p, 12.0, C, G, mode="ca")
    so, _ = ca_cfar(p, 12.0, C, G, mode="so")
    assert ca[2000] and so[2000]
    assert not ca[2020] and so[2020]


def test_delay_search_and_doppler_columns_run_on_a_capture(small_capture):
    rec = read_capture(small_capture).recordings[0]
    plain = ReceiverFrontend(rec, FrontendConfig())
    searched = ReceiverFrontend(rec, FrontendConfig(delay_search_samples=2, doppler_columns=1))
    for k in range(plain.k_first, plain.k_first + 3):
        a, b = plain.process(k), searched.process(k)
    p0, _ = plain.caf()
    p1, _ = searched.caf()
    # the same drone peak, found by both
    assert abs(a.doppler_hz[0] - b.doppler_hz[0]) < 0.2
    span = np.abs(plain.doppler) <= 150
    assert p1[span].max() >= 0.5 * p0[span].max()


def test_two_merged_echoes_are_split():
    from dtrack.frontend.detect import TaperResponse, split_two_echoes
    rng = np.random.default_rng(9)
    n, dt = 1000, 5e-4
    t = np.arange(n) * dt
    taper = np.hanning(n + 2)[1:-1]
    resp = TaperResponse(taper, dt, 40.0)
    nfft = 4096
    dop = np.fft.fftshift(np.fft.fftfreq(nfft, dt))
    noise = 0.02 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    one = np.exp(2j * np.pi * 10.0 * t) + noise
    two = one + 1.5 * np.exp(2j * np.pi * 11.3 * t + 1.0j)      # a stronger echo 1.3 Hz away (< 1/T)
    for z, expect_split in ((one, False), (two, True)):
        spec = np.fft.fftshift(np.fft.fft(z * taper, nfft))
        f0 = dop[np.argmax(np.abs(spec))]
        m1, m2, f2, _ = split_two_echoes(spec, dop, f0, resp, n * dt)
        if expect_split:
            assert m1 > 0.15 and m2 < 0.25 * m1
            np.testing.assert_allclose(np.sort(f2), [10.0, 11.3], atol=0.15)
        else:
            assert m1 < 0.05


def test_worker_processes_give_the_in_process_result(small_capture):
    """Receivers in worker processes: the same numbers as one after the other,
    and closing the stream early leaves no worker behind."""
    import multiprocessing as mp
    one = process_capture(small_capture, FrontendConfig(workers=1))
    many = process_capture(small_capture, FrontendConfig(workers=2))
    for a, b in ((one.measurements, many.measurements), (one.raw, many.raw), (one.filtered, many.filtered)):
        assert np.array_equal(a.t_s, b.t_s) and np.array_equal(a.receiver, b.receiver)
        assert np.array_equal(a.doppler_hz, b.doppler_hz) and np.array_equal(a.snr_db, b.snr_db)
    for rid in one.spectrogram:
        assert np.array_equal(one.spectrogram[rid].power_db, many.spectrogram[rid].power_db)
    stream = stream_capture(small_capture, FrontendConfig(workers=2))
    times = [next(stream).t_s for _ in range(3)]
    assert times == sorted(times)
    stream.close()
    assert not mp.active_children()


def test_worker_error_reaches_the_caller_as_itself(small_capture, tmp_path, monkeypatch):
    """A CaptureError inside a worker process is raised by the consumer with
    its file and field (run_cli prints it as one line)."""
    import multiprocessing as mp
    import os

    from dtrack.errors import CaptureError
    if "fork" not in mp.get_all_start_methods():
        pytest.skip("the patch below reaches the workers only through fork")
    parent = os.getpid()

    def broken(self, n_blocks):
        assert os.getpid() != parent          # raised in a worker, not here
        raise CaptureError(self.rec.data_path, "(file)", "short read")
    monkeypatch.setattr(ReceiverFrontend, "_advance", broken)
    with pytest.raises(CaptureError) as info:
        process_capture(small_capture, FrontendConfig(workers=2))
    assert "short read" in str(info.value) and "sigmf-data" in str(info.value)
    assert not mp.active_children()


def _rows_in_daemon(capture, queue):
    try:
        queue.put(len(process_capture(capture, FrontendConfig(workers=2)).filtered))
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        queue.put(repr(exc))


def test_inside_a_daemonic_process_runs_in_process(small_capture):
    """Daemonic processes (Dask workers) may not have children: the front end
    then runs its receivers in-process, with the same result."""
    import multiprocessing as mp
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_rows_in_daemon, args=(small_capture, q), daemon=True)
    p.start()
    got = q.get(timeout=120)
    p.join()
    assert got == len(process_capture(small_capture, FrontendConfig(workers=1)).filtered)


def test_stream_record_matches_batch_result(small_capture):
    from dtrack.frontend import StreamRecord, process_capture, stream_capture
    cfg = FrontendConfig()
    record = StreamRecord()
    rows = list(stream_capture(small_capture, cfg, record=record))
    batch = process_capture(small_capture, cfg)
    assert len(record.measurements) == sum(len(r) for r in rows)
    np.testing.assert_allclose(record.measurements.doppler_hz, batch.filtered.doppler_hz)
    for rid, spec in batch.spectrogram.items():
        np.testing.assert_array_equal(record.spectrogram[rid].t_s, spec.t_s)
        np.testing.assert_allclose(record.spectrogram[rid].power_db, spec.power_db)


def test_overlapping_doppler_tracks_give_one_row_per_instant(tmp_path):
    """A Doppler track confirmed late brings its history, which the track the
    tracker followed until then also covers (here a walker-and-car scene where
    the receivers' Doppler tracks change hands): dopplers.csv keeps one row
    per receiver and instant, in time order, and where the tracker followed a
    measured echo the row is that echo smoothed (within a few window
    resolutions, 1/T), not another track's."""
    from dtrack.io.tables import read_dopplers, write_dopplers
    from dtrack.sim.iq import IqScene

    config = IqSimConfig(sample_rate_hz=100e3, duration_s=4.0, echo_snr_db=-16.0, datatype="cf32_le")
    write_iq_capture(tmp_path / "cap", IqScene("walker-car", 1), config)
    fe = FrontendConfig(workers=1)
    result = process_capture(tmp_path / "cap", fe)
    m = result.measurements
    for rid in np.unique(m.receiver):
        t = m.t_s[m.receiver == rid]
        assert np.all(np.diff(t) > 0), rid
    write_dopplers(tmp_path / "dopplers.csv", m)       # its reader accepts it
    back = read_dopplers(tmp_path / "dopplers.csv")
    assert len(back.t_s) == len(m.t_s)
    raw = result.raw
    for rid in np.unique(m.receiver):
        mine = m.receiver == rid
        followed = dict(zip(np.round(raw.t_s[raw.receiver == rid], 6), raw.doppler_hz[raw.receiver == rid]))
        for t, f in zip(m.t_s[mine], m.doppler_hz[mine]):
            if round(t, 6) in followed:
                assert abs(f - followed[round(t, 6)]) < 4.0 / fe.window_s, (rid, t)
