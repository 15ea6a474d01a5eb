r"""Zero-delay cross-ambiguity over Doppler (the seed's eq. 3).

.. math::

    \chi(f) = \sum_n e(n)\, r^*(n)\, w(n)\, e^{-j 2\pi f n / f_s}

with ``e`` the cancelled surveillance signal, ``r`` the reference and ``w``
the taper.  The product is summed over blocks of ``L`` samples (0.5 ms) first
(:func:`dtrack.frontend.cancel.block_lag_products` gives the block sums of the
cancelled product directly); the short FFT of the block sums then covers
+-1/(2 L/fs) = +-1 kHz.  Inside a block the phase of a Doppler ``f`` turns by
``2 pi f L/fs``: the block sum weighs ``f`` by ``sinc(f L/fs)``, 0.4 dB at
150 Hz, and aliases lines from beyond +-1 kHz onto the band (LTE lines at
multiples of 200 Hz land on multiples of 200 Hz).

:func:`zero_delay_caf` is the straightforward full-length version (an FFT as
long as the window), kept as the reference and the benchmark's baseline.

Rate-matched CAF (issue 16): an echo whose Doppler changes at ``fdot`` over
the window is a linear FM tone, ``z_b ~ exp(j 2 pi (f t_b + fdot t_b^2 / 2))``
with ``t_b`` the block time from the window centre; its CAF peak spreads over
``fdot T`` and loses power (Hann, T = 0.5 s: 0.4 dB at 10 Hz/s, 1.5 dB at
20, 4.1 dB at 40).  :func:`dechirp_phases` gives ``exp(-j pi r t_b^2)`` for a
bank of candidate rates ``r``: the CAF of the block sums times that phase
is the matched one for ``fdot = r``, its peak compact again, at the Doppler
of the window centre (:func:`rate_bank_hz_s`, :func:`chirp_loss_db`).
"""

from __future__ import annotations

import numpy as np


def taper_window(name: str, n: int) -> np.ndarray:
    """Window over ``n`` blocks: ``hann`` (symmetric, no zero end points) or ``rect``."""
    if name == "rect":
        return np.ones(n)
    if name == "hann":
        return np.hanning(n + 2)[1:-1]
    raise ValueError(f"unknown taper {name!r}")


def fft_length(n_blocks: int, zero_pad: int) -> int:
    """Next power of two >= ``zero_pad * n_blocks``."""
    return 1 << int(np.ceil(np.log2(max(zero_pad * n_blocks, 2))))


def block_caf(z_blocks, block_s, nfft, taper="hann"):
    """CAF power over Doppler from block sums.

    Parameters
    ----------
    z_blocks : ndarray, shape (..., nb)
        Block sums of ``e(n) conj(r(n))``.
    block_s : float
        Block duration, s.
    nfft : int
        FFT length (>= nb; zero padding interpolates the spectrum).
    taper : str or ndarray
        ``hann``, ``rect`` or the window values (nb,).

    Returns
    -------
    doppler_hz : ndarray, shape (nfft,)
        Increasing, from -1/(2 block_s).
    power : ndarray, shape (..., nfft)
        ``|chi(f)|^2`` (units of the input squared).
    """
    z = np.asarray(z_blocks)
    nb = z.shape[-1]
    w = taper_window(taper, nb) if isinstance(taper, str) else np.asarray(taper)
    spec = np.fft.fft(z * w, n=nfft, axis=-1)
    power = np.fft.fftshift(np.abs(spec) ** 2, axes=-1)
    doppler = np.fft.fftshift(np.fft.fftfreq(nfft, d=block_s))
    return doppler, power


def zero_delay_caf(residual, reference, fs_hz, nfft=None, taper="hann"):
    """Full-length zero-delay CAF (reference implementation, slow).

    Parameters
    ----------
    residual, reference : ndarray, shape (n,)
    fs_hz : float
    nfft : int, optional
        FFT length (default: next power of two >= n).
    taper : str
        ``hann`` or ``rect`` over the n samples.

    Returns
    -------
    doppler_hz : ndarray, shape (nfft,), increasing
    power : ndarray, shape (nfft,)
    """
    e = np.asarray(residual)
    r = np.asarray(reference)
    n = len(e)
    nfft = nfft or (1 << int(np.ceil(np.log2(n))))
    w = taper_window(taper, n)
    spec = np.fft.fft(e * np.conj(r) * w, n=nfft)
    return np.fft.fftshift(np.fft.fftfreq(nfft, 1.0 / fs_hz)), np.fft.fftshift(np.abs(spec) ** 2)


def rate_bank_hz_s(max_hz_s: float, step_hz_s: float) -> np.ndarray:
    """Candidate Doppler rates ``0, +-step, +-2 step, ... <= max`` (Hz/s), 0 first.

    ``max_hz_s = 0`` (or ``step_hz_s = 0``) gives the plain CAF only: ``[0]``.
    """
    if max_hz_s <= 0 or step_hz_s <= 0:
        return np.zeros(1)
    k = np.arange(1, int(np.floor(max_hz_s / step_hz_s + 1e-9)) + 1)
    return np.concatenate([[0.0], np.ravel(np.column_stack([-k, k])) * step_hz_s])


def dechirp_phases(rates_hz_s, t_b_s) -> np.ndarray:
    r"""``exp(-j pi r t_b^2)`` per rate (rows) and block time (columns).

    Parameters
    ----------
    rates_hz_s : ndarray, shape (R,)
        Doppler rates, Hz/s.
    t_b_s : ndarray, shape (nb,)
        Block-centre times from the window centre, s.

    Returns
    -------
    ndarray of complex, shape (R, nb)
        A linear FM echo ``exp(j 2 pi (f t + r t^2 / 2))`` times row ``r`` is
        the tone ``exp(j 2 pi f t)``: the Doppler at the window centre.
    """
    r = np.asarray(rates_hz_s, dtype=float)[:, None]
    t = np.asarray(t_b_s, dtype=float)[None, :]
    return np.exp(-1j * np.pi * r * t ** 2)


def chirp_loss_db(taper, t_b_s, rate_hz_s, pad: int = 16) -> float:
    """Peak-power loss (dB, >= 0) of the tapered CAF of a linear FM echo of
    ``rate_hz_s`` against a steady tone (a zero-padded FFT of ``pad`` x the
    window, the peak's bin)."""
    w = np.asarray(taper, dtype=float)
    n = pad * len(w)
    chirp = np.abs(np.fft.fft(w * dechirp_phases([-rate_hz_s], t_b_s)[0], n=n)).max() ** 2
    return float(10 * np.log10(np.sum(w) ** 2 / chirp))
