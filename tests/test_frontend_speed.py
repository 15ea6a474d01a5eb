"""The speed work keeps the numbers (issue 14).

``data/frontend_reference_v7.npz`` holds what the front end gave *before*
the batched hop loop (commit 48aa303, ``FrontendConfig(workers=1)``) on the
small V seed 7 capture of ``test_frontend.small_capture`` (250 kS/s, 8 s, no
mover): the smoothed, raw and filtered Doppler tables and every 16th row of
each spectrogram.  Every faster path must give the same rows and the same
Dopplers to float32 rounding.  If the IQ simulator itself changes, the
capture changes too: regenerate the file from a checkout of that commit
(``process_capture(capture, FrontendConfig(workers=1))``; the arrays
``{measurements,raw,filtered}_{t_s,receiver,doppler_hz,snr_db}`` and
``spec_<rx>`` = ``power_db[::16]``, ``np.savez_compressed``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dtrack.frontend import FrontendConfig, process_capture
from dtrack.frontend.stream import ReceiverFrontend
from dtrack.io.capture import read_capture
from dtrack.sim import Scenario
from dtrack.sim.iq import IqSimConfig, write_iq_capture

REFERENCE = Path(__file__).parent / "data" / "frontend_reference_v7.npz"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("speed") / "cap"
    fs = 250e3
    cfg = IqSimConfig(sample_rate_hz=fs, duration_s=8.0, mover="none", echo_snr_db=-30 + 10 * np.log10(2.5e6 / fs))
    write_iq_capture(out, Scenario("V", "paper", seed=7), cfg)
    return out


def _check(result, ref):
    for name in ("measurements", "raw", "filtered"):
        m = getattr(result, name)
        assert len(m) == len(ref[name + "_t_s"]), name
        np.testing.assert_allclose(m.t_s, ref[name + "_t_s"], atol=1e-9, rtol=0)
        assert list(m.receiver) == list(ref[name + "_receiver"]), name
        # float32 rounding of the lag products is 1e-7 relative; Dopplers to 1e-4 Hz
        np.testing.assert_allclose(m.doppler_hz, ref[name + "_doppler_hz"], atol=1e-4, rtol=0, err_msg=name)
        np.testing.assert_allclose(m.snr_db, ref[name + "_snr_db"], atol=1e-3, rtol=0, err_msg=name)
    for rid, spec in result.spectrogram.items():
        np.testing.assert_allclose(spec.power_db[::16], ref["spec_" + rid], atol=1e-3, rtol=0, err_msg=rid)


@pytest.mark.parametrize("batch_hops", [1, 3, 8, 64])
def test_same_dopplers_as_before_the_speed_work(capture, batch_hops):
    ref = np.load(REFERENCE)
    _check(process_capture(capture, FrontendConfig(workers=1, batch_hops=batch_hops)), ref)


@pytest.mark.parametrize("piece_samples", [1000, 12500, 30000])
def test_same_dopplers_when_hops_are_read_in_pieces(capture, monkeypatch, piece_samples):
    """Pieces smaller than a hop, equal to one, and across hop boundaries."""
    monkeypatch.setattr(ReceiverFrontend, "PIECE_SAMPLES", piece_samples)
    _check(process_capture(capture, FrontendConfig(workers=1)), np.load(REFERENCE))


def test_same_dopplers_with_worker_processes(capture):
    _check(process_capture(capture, FrontendConfig(workers=2)), np.load(REFERENCE))


def test_batched_caf_equals_the_one_window_reference_path(capture):
    """Every instant's batched CAF equals :meth:`ReceiverFrontend.caf` (the
    per-window normal equations, Cholesky solve and FFT) on the same blocks."""
    rec = read_capture(capture).recordings[2]
    fe = ReceiverFrontend(rec, FrontendConfig(batch_hops=8))
    for k in range(fe.k_first, fe.k_first + 30):
        if not fe._pending:
            fe._fill(k)
        batched = fe._pending[0][5][0]            # (power, spec), then the detections
        fe.process(k)
        power, spec = fe.caf()
        np.testing.assert_allclose(batched[0], power, rtol=1e-9, atol=1e-12 * power.max())
        np.testing.assert_allclose(batched[1], spec, rtol=1e-9, atol=1e-9 * np.abs(spec).max())


@pytest.mark.parametrize("doppler_columns", [0, 2])
def test_edge_corrections_at_once_equal_one_by_one(doppler_columns):
    from dtrack.frontend.cancel import column_set, edge_correction, edge_corrections
    rng = np.random.default_rng(3)
    taps, freqs = column_set(10, doppler_columns, 1.0, 2)
    hist = (rng.standard_normal((5, 9)) + 1j * rng.standard_normal((5, 9))).astype(np.complex64)
    many = edge_corrections(hist, taps, freqs, 0.25)
    for h, D in zip(hist, many):
        np.testing.assert_allclose(D, edge_correction(h, taps, freqs, 0.25), rtol=1e-12, atol=1e-12)


def test_instants_out_of_order_are_refused(capture):
    rec = read_capture(capture).recordings[0]
    fe = ReceiverFrontend(rec, FrontendConfig(batch_hops=4))
    fe.process(fe.k_first)
    with pytest.raises(ValueError, match="in order"):
        fe.process(fe.k_first + 2)


_IMPORTS_OF_A_CAPTURE_RUN = r"""
import sys
from dtrack.commands import frontend, track          # the two commands' modules and their flags
from dtrack.pipeline import run_frontend_outputs, track_case
from dtrack.frontend import process_capture, stream_capture
from dtrack.plots import spectrogram
heavy = [m for m in ("gtsam", "factors", "scipy.stats", "scipy.optimize", "scipy.interpolate", "scipy.linalg",
                     "scipy.sparse", "dtrack.backend.tracker", "dtrack.evaluate.scoring") if m in sys.modules]
print(",".join(heavy))
"""


def test_a_dopplers_only_run_imports_neither_gtsam_nor_the_back_end():
    """``--dopplers-only`` and ``dtrack frontend`` import only what the front
    end uses (issue 14: those imports cost more than a short capture's work)."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", _IMPORTS_OF_A_CAPTURE_RUN], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).parents[1]).stdout
    assert out.strip() == "", f"imported on the front end's path: {out.strip()}"


def test_the_configurations_robust_losses_are_the_factors():
    """``BackendConfig`` names the losses without importing GTSAM; they must be the factors'."""
    from dtrack.backend.config import ROBUST_LOSSES
    from factors import ROBUST_LOSSES as IMPLEMENTED
    assert ROBUST_LOSSES == IMPLEMENTED


def test_detection_of_a_batch_equals_one_caf_at_a_time(capture):
    """:func:`find_candidates_batch` over many CAFs (peaks near zero, lines,
    two-echo searches, CAFs without peaks) gives each CAF's own result."""
    from dtrack.frontend.detect import find_candidates, find_candidates_batch
    rec = read_capture(capture).recordings[1]
    fe = ReceiverFrontend(rec, FrontendConfig(batch_hops=16))
    cafs = []
    for k in range(fe.k_first, fe.k_first + 48):
        if not fe._pending:
            fe._fill(k)
        cafs.append(fe._pending[0][5][0])
        fe.process(k)
    rng = np.random.default_rng(5)
    noise_only = rng.exponential(1e-9, (2, len(cafs[0][0])))       # no echo above the CFAR threshold
    power = np.concatenate([np.stack([p for p, _ in cafs]), noise_only])
    spec = np.concatenate([np.stack([s for _, s in cafs]), np.sqrt(noise_only).astype(complex)])
    many = find_candidates_batch(fe.doppler, power, fe.c, spec, fe.response)
    assert sum(len(f) for f, _, _ in many) > len(cafs)
    for row, (f, snr, noise) in enumerate(many):
        f1, snr1, noise1 = find_candidates(fe.doppler, power[row], fe.c, spec[row], fe.response)
        np.testing.assert_allclose(f, f1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(snr, snr1, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(noise, noise1)


def test_two_echo_searches_at_once_equal_one_by_one():
    from dtrack.frontend.detect import TaperResponse, refine_near_zero, split_two_echoes
    rng = np.random.default_rng(11)
    n, dt, nfft = 1000, 5e-4, 4096
    t = np.arange(n) * dt
    taper = np.hanning(n + 2)[1:-1]
    resp = TaperResponse(taper, dt, 40.0)
    dop = np.fft.fftshift(np.fft.fftfreq(nfft, dt))
    specs, f0s = [], []
    for f1, f2, a2 in ((10.0, 11.3, 1.5), (-40.2, -39.1, 0.7), (60.0, 0.0, 0.0), (3.1, 0.0, 2.0), (-4.4, -0.3, 1.0)):
        z = np.exp(2j * np.pi * f1 * t) + a2 * np.exp(2j * np.pi * f2 * t + 1j)
        z += 0.02 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
        spec = np.fft.fftshift(np.fft.fft(z * taper, nfft))
        specs.append(spec)
        f0s.append(dop[np.argmax(np.abs(spec))] + rng.uniform(-0.2, 0.2))
    specs, f0s = np.array(specs), np.array(f0s)
    one, two, fp, pp = split_two_echoes(specs, dop, f0s, resp, n * dt, min_misfit=0.15)
    assert np.any(one <= 0.15) and np.any(one > 0.15)          # lone echoes and searches, in one call
    for m in range(len(f0s)):
        o, w, f, p = split_two_echoes(specs[m], dop, f0s[m], resp, n * dt, min_misfit=0.15)
        np.testing.assert_allclose([one[m], two[m]], [o, w], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fp[m], f, rtol=0, atol=1e-9)
        np.testing.assert_allclose(pp[m], p, rtol=1e-9)
    fz, share = refine_near_zero(specs, dop, f0s, resp, n * dt)
    for m in range(len(f0s)):
        np.testing.assert_allclose([fz[m], share[m]], refine_near_zero(specs[m], dop, f0s[m], resp, n * dt),
                                   rtol=1e-9, atol=1e-9)


def test_one_figure_for_every_receiver_draws_what_a_fresh_figure_draws(tmp_path):
    """The spectrograms share one figure (issue 14); each PNG is pixel for
    pixel what a figure of its own gives, whatever was drawn before it."""
    from PIL import Image

    from dtrack.frontend.stream import Spectrogram
    from dtrack.plots.spectrogram import SpectrogramFigure, plot_spectrogram
    rng = np.random.default_rng(0)
    t, f = 0.25 + 0.05 * np.arange(150), np.linspace(-150, 150, 301)
    loud = Spectrogram(t, f, rng.exponential(5, (150, 301)).astype(np.float32))
    short = Spectrogram(t[:100], f, 3 * rng.exponential(5, (100, 301)).astype(np.float32))
    empty = Spectrogram(np.zeros(0), f, np.zeros((0, 301)))
    none = (np.zeros(0), np.zeros(0))
    cases = [(loud, (t[::3], 20 - t[::3]), (t, 20 - t), "a", (t, 20.5 - t)), (short, none, (t, 20 - t), "b", None),
             (empty, None, None, "c", None), (loud, (t[::3], 20 - t[::3]), (t, 20 - t), "a", (t, 20.5 - t))]
    shared = SpectrogramFigure()
    for j, (spec, det, smooth, rid, truth) in enumerate(cases):
        shared.draw(tmp_path / f"shared{j}.png", spec, det, smooth, rid, truth)
        plot_spectrogram(tmp_path / f"own{j}.png", spec, det, smooth, rid, truth)
        a, b = (np.asarray(Image.open(tmp_path / f"{w}{j}.png")) for w in ("shared", "own"))
        assert a.shape == b.shape and np.array_equal(a, b), rid


def test_median_rows_is_numpys_median():
    """The same numbers as ``np.median`` (odd and even rows, NaN rows), without importing ``numpy.ma``."""
    import subprocess
    import sys

    from dtrack.frontend.detect import median_rows
    rng = np.random.default_rng(3)
    for shape in [(4, 4096), (3, 4095), (1, 1), (2, 2), (5, 7), (6, 8)]:
        a = rng.exponential(size=shape)
        assert np.array_equal(median_rows(a), np.median(a, axis=-1)), shape
        a[:, shape[1] // 3:] = a[:, -1:]                 # ties at the middle
        assert np.array_equal(median_rows(a), np.median(a, axis=-1)), shape
    a = rng.exponential(size=(3, 64))
    a[1, 5] = np.nan
    np.testing.assert_array_equal(median_rows(a), np.median(a, axis=-1))
    code = ("import sys, numpy as np; from dtrack.frontend.detect import median_rows; "
            "median_rows(np.ones((2, 8))); print('numpy.ma' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout
    assert out.strip() == "False"


def test_runs_on_a_window_equal_the_test_on_the_whole_axis():
    """detect._runs (searchsorted, then the exact test on a window of cells)
    against the plain definition on the whole axis: peaks anywhere, beyond
    the ends, and centres exactly a half width from a bin."""
    from dtrack.frontend.detect import _runs

    def plain(doppler_hz, center_hz, half_hz):
        mask = np.abs(doppler_hz[None, :] - np.asarray(center_hz, dtype=float)[:, None]) <= half_hz
        count = mask.sum(axis=1)
        start = np.argmax(mask, axis=1)
        k = np.arange(max(int(count.max()), 1))
        return (start[:, None] + np.minimum(k[None, :], np.maximum(count - 1, 0)[:, None]),
                k[None, :] < count[:, None])
    rng = np.random.default_rng(11)
    for nfft, block_s in [(4096, 0.0005), (256, 0.004), (8, 0.1)]:
        dop = np.fft.fftshift(np.fft.fftfreq(nfft, d=block_s))
        df = dop[1] - dop[0]
        for half in [0.5 * df, df, 3.3 * df, 8.0, 1e4]:
            bins = dop[rng.integers(0, nfft, 40)]
            c = np.concatenate([rng.uniform(dop[0] - 20, dop[-1] + 20, 100), bins + half, bins - half,
                                [dop[0] - half, dop[-1] + half]])
            for got, want in zip(_runs(dop, c, half), plain(dop, c, half)):
                np.testing.assert_array_equal(got, want)


def test_taper_response_is_the_linear_interpolation_of_its_table():
    """The uniform-table arithmetic equals ``np.interp`` on the table (inside,
    on the table's points, at and beyond its ends), and NaN stays NaN."""
    from dtrack.frontend.caf import taper_window
    from dtrack.frontend.detect import TaperResponse
    rng = np.random.default_rng(3)
    for name, n, block_s, span in (("hann", 1000, 5e-4, 32.0), ("rect", 240, 1e-3, 7.3)):
        r = TaperResponse(taper_window(name, n), block_s, span)
        nu = np.concatenate([rng.uniform(-1.2 * span, 1.2 * span, 20000), r.nu, r.nu[:-1] + r.step / 3,
                             [r.nu[0], r.nu[-1], -1e12, 1e12]])
        got = r(nu.reshape(4, -1) if len(nu) % 4 == 0 else nu)
        assert got.shape == (nu.reshape(4, -1) if len(nu) % 4 == 0 else nu).shape
        np.testing.assert_allclose(got.ravel(), np.interp(nu, r.nu, r.h), rtol=0, atol=1e-13 * np.abs(r.h).max())
        assert np.isnan(r(np.array([np.nan]))).all()
        assert np.ndim(r(0.25)) == 0


def test_spectrogram_png_holds_the_pixels_savefig_writes(tmp_path):
    """The directly written PNG (dtrack.plots.png) decodes, with any reader,
    to the pixels matplotlib's own savefig writes for the same figure, and
    records the figure's resolution."""
    from PIL import Image

    from dtrack.frontend.stream import Spectrogram
    from dtrack.io.atomic import save_figure
    from dtrack.plots.png import png_bytes
    from dtrack.plots.spectrogram import SpectrogramFigure
    rng = np.random.default_rng(1)
    t, f = 0.25 + 0.05 * np.arange(120), np.linspace(-150, 150, 301)
    power = rng.exponential(5, (120, 301)).astype(np.float32)
    power[40:45] = np.nan                                    # a gap of the recording: no map there
    fig = SpectrogramFigure()
    fig.draw(tmp_path / "direct.png", Spectrogram(t, f, power), (t[::3], 20 - t[::3]), (t, 20 - t), "a",
             (t, 20.5 - t))
    save_figure(fig.fig, tmp_path / "savefig.png")
    with Image.open(tmp_path / "direct.png") as a, Image.open(tmp_path / "savefig.png") as b:
        assert a.mode == b.mode == "RGBA" and a.size == b.size == (990, 550)
        assert np.array_equal(np.asarray(a), np.asarray(b))
        assert tuple(round(v) for v in a.info["dpi"]) == (110, 110)
    # an odd image, byte for byte back through Pillow
    img = rng.integers(0, 256, (7, 5, 4), dtype=np.uint8)
    (tmp_path / "odd.png").write_bytes(png_bytes(img))
    with Image.open(tmp_path / "odd.png") as c:
        assert np.array_equal(np.asarray(c), img)
    with pytest.raises(ValueError):
        png_bytes(img[..., :3])


@pytest.mark.parametrize("n_taps", [1, 2, 10])
def test_lag_products_are_their_defining_sums(n_taps):
    """``block_lag_products_ext`` (the strided view on ext's buffer, BLAS dot
    products) against the sums of the module's formula, term by term."""
    from dtrack.frontend.cancel import block_lag_products_ext
    rng = np.random.default_rng(n_taps)
    K, L, nb = n_taps, 25, 12
    ext = (rng.standard_normal(K - 1 + nb * L) + 1j * rng.standard_normal(K - 1 + nb * L)).astype(np.complex64)
    s = (rng.standard_normal(nb * L) + 1j * rng.standard_normal(nb * L)).astype(np.complex64)
    q, x = block_lag_products_ext(ext, s, K, L)
    e, sd = ext.astype(np.complex128), s.astype(np.complex128)
    n = np.arange(nb * L)
    for d in range(K):
        rd = e[K - 1 - d + n]                                        # r(n - d)
        np.testing.assert_allclose(q[:, d], (rd * np.conj(e[K - 1 + n])).reshape(nb, L).sum(1), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(x[:, d], (sd * np.conj(rd)).reshape(nb, L).sum(1), rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError):
        block_lag_products_ext(np.repeat(ext, 2)[::2], s, K, L)     # not contiguous


@pytest.mark.parametrize("mode", ["ca", "so"])
def test_circular_cfar_noise_is_the_training_cells_mean(mode):
    """The running-sum CFAR (in place, rows at once) against the training
    cells of each cell summed one by one (circular indices)."""
    from dtrack.frontend.detect import ca_cfar
    rng = np.random.default_rng(5)
    n, C, G = 97, 6, 2
    p = rng.exponential(1.0, (3, n))
    detected, noise = ca_cfar(p, 4.0, C, G, mode=mode)
    for w in range(3):
        for i in range(n):
            left = p[w, [(i - G - k) % n for k in range(1, C + 1)]].sum()
            right = p[w, [(i + G + k) % n for k in range(1, C + 1)]].sum()
            want = (left + right) / (2 * C) if mode == "ca" else min(left, right) / C
            assert noise[w, i] == pytest.approx(want, rel=1e-12)
            assert detected[w, i] == (p[w, i] > 4.0 * noise[w, i])
    one = ca_cfar(p[1], 4.0, C, G, mode=mode)
    assert np.array_equal(one[0], detected[1]) and np.array_equal(one[1], noise[1])
