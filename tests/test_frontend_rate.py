"""The rate-matched CAF (issue 16): an echo whose Doppler changes over the
window, detected and measured as if it were steady.

The echoes are block sums of a linear FM tone in complex white noise,
``z_b = a exp(j 2 pi (f t_b + r t_b^2 / 2)) + n_b``, on the front end's own
block grid; the truth is the Doppler at the window centre, ``f``.
"""

from __future__ import annotations

import numpy as np
import pytest

from dtrack.frontend import FrontendConfig
from dtrack.frontend.caf import chirp_loss_db, dechirp_phases, fft_length, rate_bank_hz_s, taper_window
from dtrack.frontend.detect import TaperResponse, find_candidates_batch, smear_images
from dtrack.frontend.kalman import measurement_sigma_hz

C = FrontendConfig()
W = C.blocks_per_window
T_B = (np.arange(W) + 0.5) * C.block_s - C.window_s / 2
TAPER = taper_window(C.taper, W)
NFFT = fft_length(W, C.zero_pad)
DOPPLER = np.fft.fftshift(np.fft.fftfreq(NFFT, d=C.block_s))
RESPONSE = TaperResponse(TAPER, C.block_s, 32.0)
RATES = rate_bank_hz_s(40.0, C.rate_bank_step_hz_s)      # the bank is off by default
MARGIN_DB = chirp_loss_db(TAPER, T_B, C.rate_bank_step_hz_s / 2)
BANK = TAPER[None, :] * dechirp_phases(RATES, T_B)


def _cafs(z):
    spec = np.fft.fftshift(np.fft.fft(z[None, None, :] * BANK[None], n=NFFT, axis=-1), axes=-1)
    return spec.real ** 2 + spec.imag ** 2, spec


def _echo(rng, f_hz, rate_hz_s, snr_block_db):
    a = 10 ** (snr_block_db / 20)
    noise = (rng.standard_normal(W) + 1j * rng.standard_normal(W)) / np.sqrt(2)
    return a * np.exp(2j * np.pi * (f_hz * T_B + 0.5 * rate_hz_s * T_B ** 2)) + noise


def test_the_bank_is_zero_first_then_symmetric_steps():
    np.testing.assert_array_equal(rate_bank_hz_s(40.0, 20.0), [0, -20, 20, -40, 40])
    np.testing.assert_array_equal(rate_bank_hz_s(0.0, 20.0), [0])
    np.testing.assert_array_equal(rate_bank_hz_s(50.0, 20.0), [0, -20, 20, -40, 40])


def test_chirp_loss_equals_a_direct_sum_over_a_fine_doppler_grid():
    """Against the peak of ``|sum_b w_b exp(j pi r t_b^2 - j 2 pi f t_b)|^2``
    evaluated directly (no FFT) on a 0.005 Hz grid."""
    f = np.arange(-3.0, 3.0, 0.005)
    for rate in (5.0, 10.0, 20.0, 40.0):
        direct = np.abs(np.exp(1j * np.pi * rate * T_B ** 2 - 2j * np.pi * f[:, None] * T_B) @ TAPER) ** 2
        loss = 10 * np.log10(TAPER.sum() ** 2 / direct.max())
        assert chirp_loss_db(TAPER, T_B, rate) == pytest.approx(loss, abs=0.01)
    assert chirp_loss_db(TAPER, T_B, 0.0) == pytest.approx(0.0, abs=1e-9)
    # the plain CAF's loss at 40 Hz/s is several dB: what the bank recovers
    assert chirp_loss_db(TAPER, T_B, 40.0) > 3.5


def test_a_dechirped_chirp_peaks_at_the_window_centre_doppler_with_a_tone_s_power():
    f0, rate = 37.3, 40.0
    z = np.exp(2j * np.pi * (f0 * T_B + 0.5 * rate * T_B ** 2))
    spec = np.fft.fft(z * TAPER * dechirp_phases([rate], T_B)[0], n=64 * W)
    freq = np.fft.fftfreq(64 * W, d=C.block_s)
    assert freq[np.argmax(np.abs(spec))] == pytest.approx(f0, abs=0.02)
    assert np.abs(spec).max() ** 2 == pytest.approx(TAPER.sum() ** 2, rel=1e-4)   # 64x padding: the grid is within 0.016 Hz of f0


@pytest.mark.parametrize("rate_hz_s", [0.0, 20.0, 40.0, -48.0])
def test_the_bank_measures_a_fast_echo_as_honestly_as_a_steady_one(rate_hz_s):
    """The error of the candidate nearest the echo against the tracker's
    sigma at the reported SNR (``measurement_sigma_hz``): within [0.6, 1.4]
    with the bank at every rate; the plain CAF's ratio exceeds 2 at 40 Hz/s
    (its peak jitters over the smear) and it loses SNR by the chirp loss."""
    rng = np.random.default_rng(16)
    err, sig, snr, rates, err_plain, sig_plain, snr_plain = [], [], [], [], [], [], []
    for _ in range(150):
        f0 = 37.3 + rng.uniform(-1, 1)
        P, S = _cafs(_echo(rng, f0, rate_hz_s, -8.0))      # ~22 dB after integration
        out = find_candidates_batch(DOPPLER, P, C, S, RESPONSE, MARGIN_DB, RATES)[0]
        plain = find_candidates_batch(DOPPLER, P[:, 0], C, S[:, 0], RESPONSE)[0]
        for (f, s, *rest), e, sg, sn in ((out, err, sig, snr), (plain, err_plain, sig_plain, snr_plain)):
            if e is err_plain and not np.any(np.abs(f - f0) < 5.0):
                continue                                 # the plain CAF may miss a smeared echo
            j = np.argmin(np.abs(f - f0))
            assert abs(f[j] - f0) < 5.0
            e.append(f[j] - f0)
            sg.append(measurement_sigma_hz(s[j], C.window_s))
            sn.append(s[j])
            if len(rest) > 1:
                rates.append(rest[1][j])          # (noise, rate, power)
    ratio = np.sqrt(np.mean(np.square(err))) / np.sqrt(np.mean(np.square(sig)))
    assert 0.6 < ratio < 1.4
    # the rate of the matched CAF is the nearest of the bank (20 Hz/s steps)
    assert np.median(np.abs(np.asarray(rates) - rate_hz_s)) <= 10.0
    if abs(rate_hz_s) >= 40:
        ratio_plain = np.sqrt(np.mean(np.square(err_plain))) / np.sqrt(np.mean(np.square(sig_plain)))
        assert ratio_plain > 2.0
        assert np.median(snr) - np.median(snr_plain) > 0.8 * chirp_loss_db(TAPER, T_B, 40.0)


def test_a_steady_strong_echo_leaves_no_images_at_other_rates():
    """A 30 dB steady echo: in the CAFs dechirped at +-20, +-40 Hz/s it is
    smeared over +-5, +-10 Hz with lobes a CFAR passes; none of them may
    come out as a second candidate."""
    rng = np.random.default_rng(7)
    extra = 0
    for _ in range(100):
        f0 = 37.3 + rng.uniform(-1, 1)
        P, S = _cafs(_echo(rng, f0, 0.0, 0.0))
        f, _, _, rate, _ = find_candidates_batch(DOPPLER, P, C, S, RESPONSE, MARGIN_DB, RATES)[0]
        near = np.abs(f - f0) <= 40.0 * C.window_s / 2 + 1.0 / C.window_s    # the +-40 Hz/s smear
        assert near.any()
        extra += int(near.sum()) - 1
    assert extra <= 1


def test_smear_images_keeps_same_rate_pairs_and_drops_other_rates_inside_the_smear():
    f = np.array([30.0, 34.0, 31.5, 50.0])
    r = np.array([0.0, 40.0, 0.0, 40.0])
    # 34 Hz at 40 Hz/s is inside 30 +- (40 * 0.5 / 2 + 2) = +-12 Hz: an image;
    # 31.5 Hz has the stronger one's rate: resolved in one CAF, kept; 50 Hz is outside
    np.testing.assert_array_equal(smear_images(f, r, 0.5), [0, 2, 3])
    # the zero-Doppler residue's image: 10 Hz at 40 Hz/s is within 12 Hz of 0 Hz; at rate 0 it is kept
    np.testing.assert_array_equal(smear_images(np.array([10.0, -10.0]), np.array([40.0, 0.0]), 0.5), [1])


def test_a_split_pair_is_never_stronger_than_the_peak_it_splits():
    """Two echoes 1.5 Hz apart in anti-phase: the pair fit's amplitudes
    cancel; neither candidate may report more than the CAF's peak power over
    the noise (``snr_db`` at most the largest cell's, to the parabola's
    interpolation, 0.3 dB)."""
    from dataclasses import replace
    uncapped = replace(C, split_power_cap=False)
    rng = np.random.default_rng(3)
    above = 0
    for _ in range(40):
        f0 = 37.3 + rng.uniform(-1, 1)
        a = 10 ** (-2.0 / 20)
        noise = (rng.standard_normal(W) + 1j * rng.standard_normal(W)) / np.sqrt(2)
        z = a * (np.exp(2j * np.pi * f0 * T_B) - 0.9 * np.exp(2j * np.pi * (f0 + 1.5) * T_B)) + noise
        spec = np.fft.fftshift(np.fft.fft(z * TAPER, n=NFFT))
        P = np.abs(spec) ** 2
        f, snr, noise_est = find_candidates_batch(DOPPLER, P[None], C, spec[None], RESPONSE)[0]
        near = np.abs(f - f0) < 6
        cells = np.abs(DOPPLER - f0) < 6
        top_db = 10 * np.log10(np.max(P[cells] / noise_est[cells]))
        assert np.all(snr[near] <= top_db + 0.3)
        # without the cap (split_power_cap = False) the pair's amplitudes cancel: stronger than the CAF shows
        f, snr, _ = find_candidates_batch(DOPPLER, P[None], uncapped, spec[None], RESPONSE)[0]
        above += int(np.any(snr[np.abs(f - f0) < 6] > top_db + 0.3))
    assert above >= 10


def test_the_gamma_for_a_false_alarm_probability_inverts_the_formula():
    from dtrack.frontend.detect import cfar_false_alarm_probability, cfar_gamma_for_false_alarm
    for gamma, c in ((12.0, 32), (6.0, 16), (20.0, 8)):
        p = cfar_false_alarm_probability(gamma, c)
        assert cfar_gamma_for_false_alarm(p, c) == pytest.approx(gamma, rel=1e-10)


def test_the_dechirped_cafs_together_add_the_plain_caf_s_false_alarms_not_four_times_them():
    """Noise only, cell-averaging CFAR at gamma 6 (many false alarms, for the
    statistics): the dechirped rows are held to the plain row's false-alarm
    probability together, so the bank adds at most the plain CAF's false
    alarms (measured 1.4x the plain count; with every CFAR at gamma 6, 2.3x:
    a winner per cell and the image test keep it below R = 5)."""
    from dataclasses import replace
    cfg = replace(C, cfar_gamma=6.0, cfar_mode="ca", line_spacing_hz=0.0, split_misfit=0.0,
                  near_zero_refine_hz=0.0, zero_doppler_exclusion_hz=0.0, doppler_max_hz=900.0)
    rng = np.random.default_rng(5)
    n_plain = n_bank = 0
    for _ in range(40):
        z = (rng.standard_normal((8, W)) + 1j * rng.standard_normal((8, W))) / np.sqrt(2)
        spec = np.fft.fftshift(np.fft.fft(z[:, None, :] * BANK[None], n=NFFT, axis=-1), axes=-1)
        P = spec.real ** 2 + spec.imag ** 2
        n_bank += sum(len(o[0]) for o in find_candidates_batch(DOPPLER, P, cfg, spec, RESPONSE, MARGIN_DB, RATES))
        n_plain += sum(len(o[0]) for o in find_candidates_batch(DOPPLER, P[:, 0], cfg, spec[:, 0], RESPONSE))
    assert n_plain > 300
    assert 1.1 * n_plain < n_bank < 1.8 * n_plain


def test_a_batch_of_banks_gives_each_window_its_own_candidates():
    """:func:`find_candidates_batch` over several windows' banks equals the
    windows one at a time (echoes at several rates, one window of noise)."""
    rng = np.random.default_rng(11)
    zs = [_echo(rng, 37.3 + 9 * k, r, -6.0) + _echo(rng, -61.0, -r / 2, -10.0)
          for k, r in enumerate((0.0, 25.0, -40.0, 48.0))]
    zs.append((rng.standard_normal(W) + 1j * rng.standard_normal(W)) / np.sqrt(2))
    spec = np.fft.fftshift(np.fft.fft(np.stack(zs)[:, None, :] * BANK[None], n=NFFT, axis=-1), axes=-1)
    P = spec.real ** 2 + spec.imag ** 2
    batch = find_candidates_batch(DOPPLER, P, C, spec, RESPONSE, MARGIN_DB, RATES)
    for w in range(len(zs)):
        one = find_candidates_batch(DOPPLER, P[w:w + 1], C, spec[w:w + 1], RESPONSE, MARGIN_DB, RATES)[0]
        for a, b in zip(batch[w], one):
            np.testing.assert_array_equal(a, b)
    assert sum(len(b[0]) for b in batch[:4]) >= 8       # both echoes of each window found
