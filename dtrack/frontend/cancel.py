r"""Clutter cancellation: the ECA family, on samples and on block products.

The extensive cancellation algorithm removes the direct path and static
clutter from the surveillance channel ``s`` by least squares over delayed
copies of the reference ``r`` (columns ``c_i(n) = r(n - k_i) e^{j 2 pi f_i n/fs}``,
``f_i = 0`` for plain ECA, small ``f_i != 0`` for fluctuating clutter):

.. math::

    w = \arg\min_w \| s - C w \|^2 = (C^H C)^{-1} C^H s, \qquad e = s - C w

The weights are estimated over the **whole** integration window: weights per
short batch act as a high-pass about 1/batch wide and notch slow targets.

Block form (the streaming front end)
------------------------------------
Everything the zero-delay CAF of ``e`` needs is linear in a few block sums
over blocks ``b`` of ``L`` samples (0.5 ms) with block-centre times ``t_b``:

.. math::

    q_{d,b} = \sum_{n \in b} r(n-d)\, r^*(n), \qquad
    x_{d,b} = \sum_{n \in b} s(n)\, r^*(n-d), \qquad d = 0 .. K-1

    (C^H C)_{ij} \approx \sum_b e^{j 2\pi (f_j - f_i) t_b} q_{k_j - k_i, b}
        \;(k_j \ge k_i), \qquad
    (C^H s)_i \approx \sum_b e^{-j 2\pi f_i t_b} x_{k_i, b}

    z_b = \sum_{n \in b} e(n) r^*(n)
        \approx x_{0,b} - \sum_i w_i e^{j 2\pi f_i t_b} q_{k_i, b}

The first sum shifts the summation range of each entry by ``k_i`` samples;
:func:`edge_correction` adds back exactly what that shift moved across the
window's two ends, from the ``K - 1`` reference samples before each end, so
plain ECA on blocks *equals* full-window ECA.  For Doppler-shifted columns the
phase is held constant over a block (``2 pi f_i L/fs``: 0.2 degrees for 1 Hz).  So the canceller for a
0.5 s window is solved from 1000 x K numbers instead of 1.25 M samples, and
each hop only computes the products of its own new samples.
"""

from __future__ import annotations

import numpy as np


def column_set(n_taps: int, doppler_columns: int = 0, spacing_hz: float = 1.0, column_taps: int = 2):
    """Delays and Doppler shifts of the canceller's columns.

    Returns
    -------
    taps : ndarray of int, shape (m,)
        Delay of each column, samples.
    freqs_hz : ndarray, shape (m,)
        Doppler shift of each column, Hz (0 for the plain ECA columns, listed first).
    """
    taps = list(range(n_taps))
    freqs = [0.0] * n_taps
    for k in range(1, doppler_columns + 1):
        for sign in (1.0, -1.0):
            for d in range(column_taps):
                taps.append(d)
                freqs.append(sign * k * spacing_hz)
    return np.array(taps, dtype=int), np.array(freqs, dtype=float)


def delayed_columns(reference, taps, freqs_hz=None, fs_hz=1.0, history=None, t0_s=0.0):
    """The canceller's column matrix ``C`` (exact, for tests and the baseline).

    Parameters
    ----------
    reference : ndarray, shape (n,)
    taps : array of int
        Delays, samples (>= 0).
    freqs_hz : array, optional
        Doppler shift per column, Hz.
    fs_hz : float
        Sample rate, Hz (for the Doppler shifts).
    history : ndarray, optional
        Reference samples just before ``reference`` (at least ``max(taps)``);
        zeros when omitted.
    t0_s : float
        Time of sample 0 in the phase of the shifted columns, s.

    Returns
    -------
    ndarray, shape (n, len(taps)), complex
    """
    r = np.asarray(reference)
    kmax = int(np.max(taps))
    hist = np.zeros(kmax, r.dtype) if history is None else np.asarray(history)[len(history) - kmax:]
    ext = np.concatenate([hist, r]) if kmax else r
    n = len(r)
    cols = np.stack([ext[kmax - k: kmax - k + n] for k in taps], axis=1)
    if freqs_hz is not None and np.any(np.asarray(freqs_hz) != 0):
        t = t0_s + np.arange(n) / fs_hz
        cols = cols * np.exp(2j * np.pi * np.outer(t, freqs_hz))
    return cols


def cancel_clutter(reference, surveillance, n_taps=10, history=None, freqs_hz=None, fs_hz=1.0, taps=None):
    """ECA on samples: least-squares weights over the whole input, and the residual.

    Parameters
    ----------
    reference, surveillance : ndarray, shape (n,)
    n_taps : int
        Delays 0 .. n_taps-1 (ignored when ``taps`` is given).
    history : ndarray, optional
        Reference samples before the window (zeros when omitted).
    freqs_hz, fs_hz, taps : optional
        Columns with Doppler shifts (see :func:`column_set`).

    Returns
    -------
    residual : ndarray, shape (n,)
        ``e = s - C w``.
    weights : ndarray, shape (m,)

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> r = rng.standard_normal(4000) + 1j * rng.standard_normal(4000)
    >>> s = 3 * r + 0.5 * np.roll(r, 2)
    >>> e, w = cancel_clutter(r, s, 4)
    >>> bool(np.abs(e[8:]).max() < 1e-9)
    True
    """
    taps = np.arange(n_taps) if taps is None else np.asarray(taps)
    C = delayed_columns(reference, taps, freqs_hz, fs_hz, history).astype(np.complex128)
    s = np.asarray(surveillance, dtype=np.complex128)
    A = C.conj().T @ C
    p = C.conj().T @ s
    w = solve_weights(A, p)
    return s - C @ w, w


def solve_weights(A, p):
    """Solve the Hermitian normal equations ``A w = p`` (Cholesky, light loading)."""
    import scipy.linalg  # here, not at the top: the streaming path solves in NumPy (stream._solve_batch)
    A = np.asarray(A, dtype=np.complex128)
    load = 1e-10 * np.real(np.trace(A)) / len(A)
    try:
        cf = scipy.linalg.cho_factor(A + load * np.eye(len(A)), lower=True, check_finite=False)
        return scipy.linalg.cho_solve(cf, p, check_finite=False)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, p, rcond=None)[0]


def block_lag_products(reference, surveillance, n_taps, block_len, history=None):
    """Per-block lag products ``q`` and cross terms ``x`` (see module doc).

    Parameters
    ----------
    reference, surveillance : ndarray of complex64, shape (n,)
        ``n`` a multiple of ``block_len`` (strided views are fine).
    n_taps : int
        Lags 0 .. n_taps-1.
    block_len : int
        Samples per block.
    history : ndarray, optional
        The ``n_taps - 1`` reference samples before ``reference`` (zeros
        when omitted).

    Returns
    -------
    q, x : ndarray of complex128, shape (n // block_len, n_taps)
        ``q[b, d] = sum r(n-d) conj(r(n))``, ``x[b, d] = sum s(n) conj(r(n-d))``.
    """
    n = len(reference)
    K = int(n_taps)
    ext = np.empty(K - 1 + n, np.complex64)
    if K > 1:
        ext[:K - 1] = 0 if history is None else np.asarray(history, np.complex64)[-(K - 1):]
    ext[K - 1:] = reference
    return block_lag_products_ext(ext, np.ascontiguousarray(surveillance, np.complex64), K, block_len)


def block_lag_products_ext(ext, surveillance, n_taps, block_len):
    """:func:`block_lag_products` on the reference with its history in front.

    Parameters
    ----------
    ext : ndarray of complex64, shape (n_taps - 1 + n,), contiguous
        The ``n_taps - 1`` reference samples before the hop, then its ``n``.
    surveillance : ndarray of complex64, shape (n,), contiguous

    Returns
    -------
    q, x : as :func:`block_lag_products`
    """
    K = int(n_taps)
    L = int(block_len)
    n = len(ext) - (K - 1)
    nb = n // L
    if nb * L != n or len(surveillance) != n:
        raise ValueError("length must be a multiple of block_len, equal for both channels")
    r = ext[K - 1:]
    it = ext.itemsize
    # All lags of all blocks as one strided view, lags[b, d, l] = r(bL + l - d)
    # (no copy): np.vecdot then makes one pass over the samples per lag with
    # a fused multiply-accumulate (BLAS dotc per block), instead of a product
    # array and a separate block sum; 3-4x faster than the two-pass form.
    # (The view built by ndarray on ext's buffer, which checks its bounds:
    # 5 us against 17 for as_strided, per piece.)
    if not ext.flags.c_contiguous:
        raise ValueError("ext must be contiguous")
    lags = np.ndarray((nb, K, L), ext.dtype, buffer=ext, offset=(K - 1) * it, strides=(L * it, -it, it))
    lags.flags.writeable = False
    q = np.vecdot(r.reshape(nb, 1, L), lags)                     # sum conj(r(n)) r(n-d)
    x = np.vecdot(lags, surveillance.reshape(nb, 1, L))          # sum conj(r(n-d)) s(n)
    return q.astype(np.complex128), x.astype(np.complex128)


def _lag(q, m):
    """``q`` at signed lag ``m``: ``q[:, m]`` for m >= 0, ``conj(q[:, -m])`` otherwise."""
    return q[:, m] if m >= 0 else np.conj(q[:, -m])


def edge_correction(history, taps, freqs_hz=None, t_s=0.0):
    r"""What the block form of ``C^H C`` misses at one window end.

    .. math::

        D_{ij} = \sum_{n = n_b}^{n_b + k_i - 1} r^*(n - k_i)\, r(n - k_j)\,
                 e^{j 2\pi (f_j - f_i) t}, \qquad k_j \ge k_i

    (Hermitian fill for the rest), so that over a window ``[n_0, n_1)``
    ``C^H C = A_blocks + D(n_0) - D(n_1)``.

    Parameters
    ----------
    history : ndarray, shape (K - 1,)
        The reference samples just before the end ``n_b``.
    taps, freqs_hz : ndarray, shape (m,)
    t_s : float
        Time of that end (same origin as the block times), s.

    Returns
    -------
    ndarray, shape (m, m)
    """
    taps = np.asarray(taps)
    m = len(taps)
    K1 = len(history)
    if K1 == 0:
        return np.zeros((m, m), np.complex128)
    h = np.concatenate([np.asarray(history, np.complex128), np.zeros(K1 + 1, np.complex128)])
    u = np.arange(K1)
    idx = (K1 - taps)[:, None] + u[None, :]                  # h index of r(n_b + u - k)
    G = np.where(u[None, :] < taps[:, None], h[idx], 0.0)   # conj side: u < k_i only
    D = np.conj(G) @ h[idx].T
    upper = taps[None, :] >= taps[:, None]
    D = np.where(upper, D, np.conj(D.T))
    # for equal taps both triangles were computed; make it exactly Hermitian
    D = np.triu(D) + np.triu(D, 1).conj().T
    return edge_phase(D, freqs_hz, t_s)


def edge_corrections(histories, taps, freqs_hz=None, t_s=0.0):
    """:func:`edge_correction` of many window ends at once.

    Parameters
    ----------
    histories : ndarray, shape (n, K - 1)
        The reference samples before each end.
    taps, freqs_hz, t_s : as :func:`edge_correction`

    Returns
    -------
    ndarray, shape (n, m, m)
    """
    taps = np.asarray(taps)
    m = len(taps)
    hist = np.asarray(histories, np.complex128)
    n, K1 = hist.shape
    if K1 == 0:
        return np.zeros((n, m, m), np.complex128)
    h = np.concatenate([hist, np.zeros((n, K1 + 1), np.complex128)], axis=1)
    u = np.arange(K1)
    hv = h[:, (K1 - taps)[:, None] + u[None, :]]                 # (n, m, K1): r(n_b + u - k)
    G = np.where(u[None, :] < taps[:, None], hv, 0.0)
    D = np.conj(G) @ np.swapaxes(hv, 1, 2)
    upper = taps[None, :] >= taps[:, None]
    D = np.where(upper, D, np.conj(np.swapaxes(D, 1, 2)))
    D = np.triu(D) + np.conj(np.swapaxes(np.triu(D, 1), 1, 2))
    return edge_phase(D, freqs_hz, t_s)


def edge_phase(D, freqs_hz, t_s):
    """:func:`edge_correction` at time ``t_s`` from the one at 0 (or without
    Doppler columns): ``D_ij exp(j 2 pi (f_j - f_i) t)``; a streaming caller
    computes ``D`` once per window end and reuses it."""
    if freqs_hz is not None and np.any(freqs_hz):
        f = np.asarray(freqs_hz, dtype=float)
        D = D * np.exp(2j * np.pi * (f[None, :] - f[:, None]) * t_s)
    return D


def normal_equations_from_blocks(q, x, t_b, taps, freqs_hz, edges=None):
    """``C^H C`` and ``C^H s`` of a window from its block products.

    Parameters
    ----------
    q, x : ndarray, shape (nb, K)
        From :func:`block_lag_products`, the window's blocks.
    t_b : ndarray, shape (nb,)
        Block-centre times, s (any common origin).
    taps, freqs_hz : ndarray, shape (m,)
        From :func:`column_set`.
    edges : (history_start, t_start, history_end, t_end), optional
        The ``K - 1`` reference samples before the window's first and
        one-past-last sample, and those instants: adds :func:`edge_correction`
        (exact ECA).  Instead of a history, its ``edge_correction(history,
        taps, freqs_hz, 0.0)`` (an (m, m) array) may be given.

    Returns
    -------
    A : ndarray, shape (m, m), Hermitian
    p : ndarray, shape (m,)
    """
    A, p = _normal_equations_blocks(q, x, t_b, taps, freqs_hz)
    if edges is not None:
        h0, t0, h1, t1 = edges

        def corr(h, t):
            h = np.asarray(h)
            return edge_phase(h, freqs_hz, t) if h.ndim == 2 else edge_correction(h, taps, freqs_hz, t)
        A = A + corr(h0, t0) - corr(h1, t1)
    return A, p


def _normal_equations_blocks(q, x, t_b, taps, freqs_hz):
    taps = np.asarray(taps)
    freqs = np.asarray(freqs_hz, dtype=float)
    m = len(taps)
    if not np.any(freqs):
        Q = q.sum(axis=0)
        X = x.sum(axis=0)
        d = taps[None, :] - taps[:, None]
        A = np.where(d >= 0, Q[np.abs(d)], np.conj(Q[np.abs(d)]))
        return A, X[taps]
    A = np.empty((m, m), np.complex128)
    for i in range(m):
        for j in range(i, m):
            d = taps[j] - taps[i]
            df = freqs[j] - freqs[i]
            if d >= 0:
                v = (np.exp(2j * np.pi * df * t_b) @ q[:, d]) if df else q[:, d].sum()
            else:
                v = np.conj((np.exp(-2j * np.pi * df * t_b) @ q[:, -d]) if df else q[:, -d].sum())
            A[i, j] = v
            A[j, i] = np.conj(v)
    phase = np.exp(-2j * np.pi * np.outer(freqs, t_b))                # (m, nb)
    p = np.einsum("mb,bm->m", phase, x[:, taps])
    return A, p


def cancelled_block_products(q, x, t_b, taps, freqs_hz, weights, delay=0):
    """Block sums ``z_b`` of ``e(n) conj(r(n - delay))`` for the cancelled ``e``.

    ``delay = 0`` is the zero-delay CAF's input; small delays (< K) reuse the
    same products: ``sum_b r(n-k) r*(n-delay) ~ q_{k-delay, b}``.

    Returns
    -------
    ndarray, shape (nb,), complex
    """
    taps = np.asarray(taps)
    freqs = np.asarray(freqs_hz, dtype=float)
    z = x[:, delay].copy()
    plain = freqs == 0
    if plain.all() and delay == 0:
        return z - q[:, taps] @ weights
    for i in range(len(taps)):
        col = _lag(q, int(taps[i]) - delay)
        if freqs[i]:
            col = col * np.exp(2j * np.pi * freqs[i] * t_b)
        z -= weights[i] * col
    return z
