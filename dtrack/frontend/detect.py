r"""Detection along Doppler: CA-CFAR (the seed's eq. 4), line rejection, peaks.

CA-CFAR: a cell ``i`` is detected when

.. math::

    P_i > \gamma \, \frac{1}{2C} \sum_{0 < |j - i| - G \le C} P_j

with ``C`` training cells and ``G`` guard cells on each side (circular: the
block-sum CAF is periodic in Doppler).  For independent exponential cells
(noise) the false-alarm probability is ``(1 + gamma / (2C))^(-2C)``.

Sub-bin refinement: the three spectrum samples around a peak are fitted by a
parabola in log power (a Gaussian in power), whose vertex is the estimate;
with a Hann taper and 4x zero padding its bias is below 0.01 of a bin.

The streaming front end detects the CAFs of a batch of hops together
(:func:`find_candidates_batch`: each stage one vectorised call for all of
them, the per-peak fits :func:`refine_near_zero` and :func:`split_two_echoes`
over all peaks at once); :func:`find_candidates` is the batch of one.
"""

from __future__ import annotations

import functools

import numpy as np


def ca_cfar(power, gamma, half_length, guard=0, circular=True, mode="ca"):
    """Cell-averaging CFAR along the last axis.

    Parameters
    ----------
    power : ndarray, shape (n,) or (w, n)
        Power per cell (linear); several spectra as rows (circular only).
    gamma : float
        Threshold scale on the training mean.
    half_length : int
        Training cells C on each side.
    guard : int
        Guard cells G on each side.
    circular : bool
        Wrap around the ends (periodic spectrum); otherwise the ends use the
        available cells.
    mode : {"ca", "so"}
        ``ca``: mean of both sides (eq. 4); ``so``: smallest of the two side
        means, so a strong echo on one side does not mask a weak one (a car
        beside the drone); its false-alarm rate is higher for the same gamma.

    Returns
    -------
    detected : ndarray of bool, shape of ``power``
    noise : ndarray, shape of ``power``
        Training mean at each cell (the local noise estimate).
    """
    p = np.asarray(power, dtype=float)
    n = p.shape[-1]
    C, G = int(half_length), int(guard)
    if circular:
        ext = np.concatenate([p[..., n - C - G:], p, p[..., :C + G]], axis=-1)
        # the running sum with a leading zero, written in place (no second
        # concatenation; the passes over a batch's rows, not the arithmetic,
        # are what the CFAR costs)
        cs = np.empty(p.shape[:-1] + (ext.shape[-1] + 1,))
        cs[..., 0] = 0.0
        np.cumsum(ext, axis=-1, out=cs[..., 1:])
        # cell i sits at ext index i + C + G; slices instead of index arrays
        left = np.subtract(cs[..., C:C + n], cs[..., 0:n])
        right = np.subtract(cs[..., 2 * C + 2 * G + 1:2 * C + 2 * G + 1 + n], cs[..., C + 2 * G + 1:C + 2 * G + 1 + n])
        if mode == "ca":
            noise = np.divide(np.add(left, right, out=left), 2 * C, out=left)
        else:
            noise = np.divide(np.minimum(left, right, out=left), C, out=left)
    else:
        if p.ndim != 1:
            raise ValueError("ca_cfar: several rows only with circular=True")
        cs = np.concatenate([[0.0], np.cumsum(p)])
        i = np.arange(n)
        lo1, hi1 = np.clip(i - G - C, 0, n), np.clip(i - G, 0, n)
        lo2, hi2 = np.clip(i + G + 1, 0, n), np.clip(i + G + 1 + C, 0, n)
        count = (hi1 - lo1) + (hi2 - lo2)
        noise = (cs[hi1] - cs[lo1] + cs[hi2] - cs[lo2]) / np.maximum(count, 1)
    return p > gamma * noise, noise


def cfar_false_alarm_probability(gamma, half_length):
    """Theoretical P_fa of CA-CFAR on independent exponential cells."""
    n = 2 * half_length
    return (1.0 + gamma / n) ** (-n)


def cfar_gamma_for_false_alarm(probability, half_length):
    """The ``gamma`` whose :func:`cfar_false_alarm_probability` is ``probability``:
    ``2C (P^(-1/(2C)) - 1)``."""
    n = 2 * half_length
    return n * (probability ** (-1.0 / n) - 1.0)


def refine_peak(power, index, step, rows=None):
    """Sub-bin position of a peak: vertex of a parabola through log power.

    Parameters
    ----------
    power : ndarray, shape (n,) or (w, n)
    index : int or ndarray of int
        Peak cells (circular neighbours).
    step : float
        Cell spacing (Hz).
    rows : ndarray of int, optional
        With a 2-D ``power``: the row of each peak.

    Returns
    -------
    offset : ndarray
        Offset from ``index`` in units of ``step`` (within +-0.5 cells).
    peak_power : ndarray
        Interpolated power at the vertex.
    """
    i = np.asarray(index)
    n = power.shape[-1]
    def lp(j):  # log power only where needed
        return np.log(np.maximum(power[j % n] if rows is None else power[rows, j % n], 1e-300))
    a, b, c = lp(i - 1), lp(i), lp(i + 1)
    den = a - 2 * b + c
    delta = np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0)
    delta = np.clip(delta, -0.5, 0.5)
    peak = np.exp(b - 0.25 * (a - c) * delta)
    return delta * step, peak


class TaperResponse:
    r"""Spectrum ``H(nu) = sum_b w_b exp(-j 2 pi nu b dt)`` of the taper, tabulated.

    Parameters
    ----------
    taper : ndarray, shape (nb,)
    block_s : float
    span_hz : float
        Table covers +-span_hz (step 1/(400 T)), linear interpolation.

    Notes
    -----
    The table is uniform, ``nu_j = nu_0 + j step``, so the cell of ``nu``
    is arithmetic instead of a search:

    .. math::

        u = (\nu - \nu_0) / \mathrm{step}, \quad j = \lfloor u \rfloor, \quad
        H(\nu) \approx h_j + (u - j) (h_{j+1} - h_j)

    (``u`` clipped to the table: the end values outside it, as
    ``np.interp``; the same values as ``np.interp`` to 1e-14 relative,
    tested), 2x faster than ``np.interp``'s search on the two-echo and
    near-zero fits' grids, which hold most of detection's interpolations.
    """

    def __init__(self, taper, block_s, span_hz=40.0):
        n = len(taper)
        T = n * block_s
        pad = 400
        self.step = 1.0 / (pad * T)
        # H on the grid m / (pad T) is a zero-padded FFT of the taper.
        h = np.fft.fft(np.asarray(taper, dtype=float), n=pad * n)
        m = int(np.ceil(span_hz / self.step))
        idx = np.arange(-m, m + 1)
        self.nu = idx * self.step
        self.h = h[idx % (pad * n)]
        self._dh = np.diff(self.h)          # h_{j+1} - h_j
        self.span = span_hz

    def __call__(self, nu):
        """``H(nu)`` (complex, shape of ``nu``), linear between the table's points."""
        last = len(self.h) - 1
        u = np.clip((np.asarray(nu, dtype=float) - self.nu[0]) * (1.0 / self.step), 0.0, float(last))
        with np.errstate(invalid="ignore"):   # u >= 0: truncation is the floor; NaN stays NaN below
            j = np.clip(u.astype(np.intp), 0, last - 1)
        return self.h[j] + (u - j) * self._dh[j]


def _runs(doppler_hz, center_hz, half_hz):
    """The bins with ``|doppler_hz - center_hz[m]| <= half_hz`` for each ``m``
    (contiguous on an increasing axis), as a padded index matrix.

    Returns
    -------
    index : ndarray of int, shape (M, n)
        Bin indices, the rows padded with their last bin.
    valid : ndarray of bool, shape (M, n)
        Which entries are bins of the row (False: padding).
    """
    c = np.asarray(center_hz, dtype=float)
    n = len(doppler_hz)
    # The exact test on a window of cells around each run (searchsorted finds
    # it; one cell of margin each side for rounding), not on the whole axis.
    width = min(n, int(2 * half_hz / max(doppler_hz[1] - doppler_hz[0], 1e-300)) + 4) if n > 1 else n
    first = np.clip(np.searchsorted(doppler_hz, c - half_hz) - 1, 0, n - width)
    cells = first[:, None] + np.arange(width)
    mask = np.abs(doppler_hz[cells] - c[:, None]) <= half_hz
    count = mask.sum(axis=1)
    start = np.where(count > 0, first + np.argmax(mask, axis=1), 0)
    k = np.arange(max(int(count.max()), 1))
    valid = k[None, :] < count[:, None]
    index = start[:, None] + np.minimum(k[None, :], np.maximum(count - 1, 0)[:, None])
    return index, valid


def _cdot(a, b):
    """``sum_i conj(a_i) b_i`` along the last axis."""
    return np.einsum("...i,...i->...", a.conj(), b)


def refine_near_zero(spectrum, doppler_hz, f0_hz, response, window_s, min_abs_hz=None):
    r"""Doppler of a slow echo, fitted jointly with a zero-Doppler component.

    The canceller removes the zero-Doppler part of every echo over the window,
    and some static residue remains: near zero Doppler the CAF is

    .. math::

        S(\nu) = a\, H(\nu - f) + b\, H(\nu)

    (``H`` the taper's spectrum).  For each ``f`` the amplitudes ``a, b`` are
    linear least squares; ``f`` maximises the explained energy over the bins
    within ``3/T`` of the peak.  A parabola on the power alone is biased
    away from zero there by up to a few Hz.

    Parameters
    ----------
    spectrum : ndarray of complex, shape (n,) or (M, n)
        Complex CAF; one row per peak when ``f0_hz`` is an array.
    doppler_hz : ndarray, shape (n,)
    f0_hz : float or ndarray, shape (M,)
        The peaks (several at once: one vectorised fit for all).
    response : TaperResponse
    window_s : float

    Returns
    -------
    f_hz : float or ndarray, shape (M,)
        Refined Doppler, Hz (NaN when the fit fails).
    target_share : float or ndarray, shape (M,)
        Share of the energy near the peak that the moving component explains
        beyond the zero-Doppler one alone (small: the peak is cancellation
        residue, not an echo).
    """
    scalar = np.ndim(f0_hz) == 0
    f0 = np.atleast_1d(np.asarray(f0_hz, dtype=float))
    spec = np.asarray(spectrum)
    spec = np.broadcast_to(spec, (len(f0), spec.shape[-1])) if spec.ndim == 1 else spec
    df = doppler_hz[1] - doppler_hz[0]
    lo = min_abs_hz if min_abs_hz is not None else 0.5 / window_s
    idx, valid = _runs(doppler_hz, f0, 3.0 / window_s)
    nu = doppler_hz[idx]
    S = np.where(valid, np.take_along_axis(spec, idx, axis=1), 0.0)
    H0 = np.where(valid, response(nu), 0.0)
    h00 = _cdot(H0, H0).real
    h0s = _cdot(H0, S)
    ss = _cdot(S, S).real
    a = np.where(f0 >= 0, np.maximum(f0 - 4 * df - 1.0, lo), np.minimum(f0 - 4 * df, -lo - df))
    b = np.where(f0 >= 0, np.maximum(f0 + 4 * df, lo + df), np.minimum(f0 + 4 * df + 1.0, -lo))
    # Residual energy of the 2-column least squares, in closed form, for a
    # grid of f at once; then a parabola through the best three.
    f = np.linspace(a, b, 61, axis=-1)                                      # (M, n_f)
    G = np.where(valid[:, None, :], response(nu[:, None, :] - f[:, :, None]), 0.0)   # (M, n_f, n_bins)
    Gc = G.conj()
    gg = np.einsum("mfi,mfi->mf", Gc, G).real
    g0 = np.matmul(Gc, H0[:, :, None])[:, :, 0]
    gs = np.matmul(Gc, S[:, :, None])[:, :, 0]
    det = gg * h00[:, None] - np.abs(g0) ** 2
    ok = det > 1e-12 * gg * h00[:, None]
    explained = np.where(ok, (h00[:, None] * np.abs(gs) ** 2 + gg * np.abs(h0s)[:, None] ** 2
                              - 2 * (np.conj(gs) * g0 * h0s[:, None]).real) / np.where(ok, det, 1.0), 0.0)
    cost = ss[:, None] - explained
    m = np.arange(len(f0))
    k = np.argmin(cost, axis=1)
    f_best, c_best = f[m, k], cost[m, k]
    inner = (k > 0) & (k < f.shape[1] - 1)
    kk = np.clip(k, 1, f.shape[1] - 2)
    c1, c2, c3 = cost[m, kk - 1], cost[m, kk], cost[m, kk + 1]
    den = c1 - 2 * c2 + c3
    vertex = inner & (den > 0)
    safe = np.where(vertex, den, 1.0)
    f_best = np.where(vertex, f[m, kk] + 0.5 * (c1 - c3) / safe * (f[:, 1] - f[:, 0]), f_best)
    c_best = np.where(vertex, c2 - 0.125 * (c1 - c3) ** 2 / safe, c_best)
    dc_only = ss - np.abs(h0s) ** 2 / h00
    share = (dc_only - c_best) / ss
    if scalar:
        return float(f_best[0]), float(share[0])
    return f_best, share


def split_two_echoes(spectrum, doppler_hz, f0_hz, response, window_s, span_hz=4.0, n_grid=81, min_misfit=0.0):
    r"""Two echoes closer than the resolution, fitted in one peak.

    A car passing through the drone's Doppler merges with it into one peak
    that sits between the two.  Fit ``a_1 H(nu - f_1) + a_2 H(nu - f_2)``
    (``H`` the taper's spectrum) over the bins around the peak: for every pair
    ``(f_1, f_2)`` on a grid within ``+-span_hz`` (0.1 Hz steps) the
    amplitudes are linear least squares (closed form), the pair is the best
    one.  Skipped (returns the one-echo misfit twice) when one echo already
    leaves at most ``min_misfit`` unexplained.

    Parameters
    ----------
    spectrum : ndarray of complex, shape (n,) or (M, n)
        Complex CAF; one row per peak when ``f0_hz`` is an array.
    doppler_hz : ndarray, shape (n,)
    f0_hz : float or ndarray, shape (M,)
        The peaks (several at once: one vectorised search for all).

    Returns
    -------
    misfit_one : float or ndarray, shape (M,)
        Unexplained share of the energy with one echo at ``f0_hz``.
    misfit_two : float or ndarray, shape (M,)
        Unexplained share with the best pair.
    f_hz : ndarray, shape (2,) or (M, 2)
        The pair, Hz.
    power : ndarray, shape (2,) or (M, 2)
        ``|a_k|^2 |H(0)|^2``: each echo's peak power (units of the CAF).
    """
    scalar = np.ndim(f0_hz) == 0
    f0 = np.atleast_1d(np.asarray(f0_hz, dtype=float))
    spec = np.asarray(spectrum)
    spec = np.broadcast_to(spec, (len(f0), spec.shape[-1])) if spec.ndim == 1 else spec
    idx, valid = _runs(doppler_hz, f0, span_hz + 2.0 / window_s)
    nu = doppler_hz[idx]
    S = np.where(valid, np.take_along_axis(spec, idx, axis=1), 0.0)
    ss = _cdot(S, S).real
    g0 = np.where(valid, response(nu - f0[:, None]), 0.0)
    one = 1.0 - np.abs(_cdot(g0, S)) ** 2 / (_cdot(g0, g0).real * ss)
    two = one.copy()
    f_pair = np.stack([f0, np.full(len(f0), np.nan)], axis=1)
    p_pair = np.full((len(f0), 2), np.nan)
    s = np.flatnonzero(~(one <= min_misfit))        # a lone echo: no pair search
    if len(s):
        f = np.linspace(f0[s] - span_hz, f0[s] + span_hz, n_grid, axis=-1)               # (m, n_f)
        R = np.where(valid[s, None, :], response(nu[s, None, :] - f[:, :, None]), 0.0)  # (m, n_f, n_bins)
        Rc = R.conj()
        gram = np.matmul(Rc, np.swapaxes(R, 1, 2))                                      # <R_i, R_j>
        gs = np.matmul(Rc, S[s, :, None])[:, :, 0]
        d = np.real(np.diagonal(gram, axis1=1, axis2=2))
        # Only the pairs i < j far enough apart (two echoes, not one) are
        # evaluated, in row-major order: the first best is the pair.
        # (np.take along an axis: the same elements as fancy indexing, 2-3x faster)
        pi, pj, pij = _pair_candidates(n_grid, 2.0 * span_hz / (n_grid - 1), _MIN_APART_HZ)
        gp = np.take(gram.reshape(len(s), -1), pij, axis=1)
        di, dj = np.take(d, pi, axis=1), np.take(d, pj, axis=1)
        dd = di * dj
        det = dd - (gp.real ** 2 + gp.imag ** 2)
        ok = ((np.take(f, pj, axis=1) - np.take(f, pi, axis=1)) > _MIN_APART_HZ) & (det > 1e-9 * dd)
        gsi, gsj = np.take(gs, pi, axis=1), np.take(gs, pj, axis=1)
        gs2 = np.abs(gs) ** 2
        expl = (dj * np.take(gs2, pi, axis=1) + di * np.take(gs2, pj, axis=1)
                - 2 * np.real(np.conj(gsi) * gp * gsj)) / np.where(ok, det, 1.0)
        expl = np.where(ok, expl, -np.inf)
        best = np.argmax(expl, axis=1) if len(pi) else np.zeros(len(s), dtype=int)
        found = np.isfinite(expl[np.arange(len(s)), best]) if len(pi) else np.zeros(len(s), dtype=bool)
        # no usable pair: the two-echo fit is no better (misfit_two = inf, the caller keeps one echo)
        two[s[~found]] = np.inf
        s, best = s[found], best[found]
        if len(s):
            m = np.flatnonzero(found)
            i, j = pi[best], pj[best]
            gij = gram[m, i, j]
            M = np.stack([np.stack([d[m, i], gij], -1), np.stack([np.conj(gij), d[m, j]], -1)], -2)
            a = np.linalg.solve(M, np.stack([gs[m, i], gs[m, j]], -1)[:, :, None])[:, :, 0]
            h0 = abs(response(np.array([0.0]))[0]) ** 2
            two[s] = 1.0 - expl[m, best] / ss[s]
            f_pair[s] = np.stack([f[m, i], f[m, j]], -1)
            p_pair[s] = np.abs(a) ** 2 * h0
    if scalar:
        return float(one[0]), float(two[0]), f_pair[0], p_pair[0]
    return one, two, f_pair, p_pair


#: Two grid points of the two-echo search closer than this are one echo.
_MIN_APART_HZ = 0.3


@functools.lru_cache(maxsize=8)
def _pair_candidates(n_grid, step_hz, min_apart_hz):
    """Index pairs ``i < j`` (row-major) of a grid of ``n_grid`` points
    ``step_hz`` apart that may be more than ``min_apart_hz`` apart: those at
    least ``min_apart_hz`` apart up to rounding, which the exact test on the
    grid's values then decides (the same pairs as testing every pair);
    and their flat indices ``i n_grid + j``."""
    k = np.arange(n_grid)
    far = (k[None, :] - k[:, None]) * step_hz >= min_apart_hz * (1 - 1e-6) - 1e-12
    far &= k[None, :] > k[:, None]
    pi, pj = np.nonzero(far)
    return pi, pj, pi * n_grid + pj


def median_rows(values):
    """``np.median(values, axis=-1)``, the same numbers, at a seventh of the cost.

    One partition at the upper middle cell: the lower middle value is then
    the largest of the cells before it (``np.median`` partitions at several
    cells, which NumPy does 7x slower on 4096 cells, and its NaN check
    imports ``numpy.ma``, 0.05-0.1 s in every worker process).

    Parameters
    ----------
    values : ndarray, shape (..., n), float

    Returns
    -------
    ndarray, shape (...)
        The middle value (n odd) or the mean of the two middle values (n
        even); NaN where a row holds a NaN.
    """
    a = np.asarray(values, dtype=float)
    n = a.shape[-1]
    k = n // 2
    part = np.partition(a, k, axis=-1)
    mid = part[..., k] if n % 2 else (part[..., :k].max(axis=-1) + part[..., k]) / 2
    return np.where(np.isnan(a).any(axis=-1), np.nan, mid)


def local_peak_mask(power, mask):
    """Detected cells that are local maxima (circular), along the last axis."""
    p = np.asarray(power)
    ext = np.concatenate([p[..., -1:], p, p[..., :1]], axis=-1)        # circular neighbours
    return mask & (p >= ext[..., :-2]) & (p > ext[..., 2:])


def find_candidates(doppler_hz, power, config, spectrum=None, response=None):
    """Target candidates of one CAF: CFAR, peaks, exclusions, line rejection.

    Parameters
    ----------
    doppler_hz : ndarray, shape (n,)
        Uniform, increasing, covering the whole block-sum band.
    power : ndarray, shape (n,)
        CAF power (linear).
    config : FrontendConfig
    spectrum : ndarray of complex, shape (n,), optional
        The complex CAF (``power = |spectrum|^2``) and ``response``, a
        :class:`TaperResponse`: peaks within ``near_zero_refine_hz`` of zero
        are refined by :func:`refine_near_zero`.

    Returns
    -------
    doppler_hz : ndarray, shape (m,)
        Refined Doppler of each candidate, strongest first.
    snr_db : ndarray, shape (m,)
        Peak power over the CFAR noise estimate, dB.
    noise : ndarray, shape (n,)
        CFAR noise estimate per cell (for SNR at any Doppler).

    See Also
    --------
    find_candidates_batch : the same for several CAFs at once.
    """
    spectra = None if spectrum is None else np.asarray(spectrum)[None]
    return find_candidates_batch(doppler_hz, np.asarray(power)[None], config, spectra, response)[0]


def _top_per_row(rows, value, n_top):
    """Indices into ``rows`` / ``value`` of each row's ``n_top`` largest
    values, largest first, rows in order."""
    if not len(rows):
        return np.zeros(0, dtype=int)
    order = np.lexsort((-value, rows))
    r = rows[order]
    first = np.searchsorted(r, r, side="left")
    return order[np.arange(len(r)) - first < n_top]


def rate_matched_index(snr, margin_db):
    r"""Which CAF of a bank of rate-matched CAFs wins each cell.

    Row 0 is the plain CAF; a dechirped row ``r`` wins a cell only where its
    power over its own CFAR noise exceeds row 0's by more than ``margin_db``
    (so a steady echo, and the noise around it, keep the plain CAF's numbers
    unless the gain is real).  Each row has its own noise estimate: the smear
    of a steady echo in a dechirped CAF fills that CAF's training cells, not
    the plain one's.

    .. math::

        k(f) = \arg\max_r \; \frac{P_r(f)}{N_r(f)\, m_r}, \qquad m_0 = 1, \;
        m_{r>0} = 10^{\mathrm{margin}/10}

    Parameters
    ----------
    snr : ndarray, shape (w, R, n)
        ``P_r / N_r`` per window, rate and cell (linear).
    margin_db : float

    Returns
    -------
    ndarray of int, shape (w, n)
        ``k(f)``.
    """
    q = np.asarray(snr)
    others = q[:, 1:]
    k_other = np.argmax(others, axis=1)
    q_other = np.take_along_axis(others, k_other[:, None], axis=1)[:, 0]
    return np.where(q_other > 10 ** (margin_db / 10) * q[:, 0], k_other + 1, 0)


def find_candidates_batch(doppler_hz, power, config, spectrum=None, response=None, rate_margin_db=0.0,
                          rates_hz_s=None):
    """:func:`find_candidates` of several CAFs, each stage one vectorised
    call for all of them (the per-hop Python and NumPy call overhead, not
    the arithmetic, is what detection costs: docs/roofline.md).

    Parameters
    ----------
    doppler_hz : ndarray, shape (n,)
    power : ndarray, shape (w, n) or (w, R, n)
        One CAF per row; or per row a bank of rate-matched CAFs (row 0 the
        plain one, ``rates_hz_s`` their rates): each rate has its CFAR, a
        cell is that of the rate :func:`rate_matched_index` picks, and each
        peak is refined and split on the CAF of the rate that won its cell.
    config : FrontendConfig
    spectrum : ndarray of complex, shape of ``power``, optional
    response : TaperResponse, optional
    rate_margin_db : float
        :func:`rate_matched_index`'s margin (with a bank).
    rates_hz_s : ndarray, shape (R,), optional
        The bank's rates (Hz/s), for the output.

    Returns
    -------
    list of (doppler_hz, snr_db, noise)
        Per row, what :func:`find_candidates` returns for it; with a bank,
        ``(doppler_hz, snr_db, noise, rate_hz_s, power)``: ``rate_hz_s`` the
        rate of each candidate's CAF, ``noise`` and ``power`` (n,) those of
        the rate that won each cell.
    """
    c = config
    power = np.asarray(power)
    bank = power.ndim == 3
    if bank:
        n_win, n_rate, n = power.shape
        bank_power = power.reshape(n_win * n_rate, n)
        bank_spectrum = None if spectrum is None else np.asarray(spectrum).reshape(n_win * n_rate, n)
        rates = np.zeros(n_rate) if rates_hz_s is None else np.asarray(rates_hz_s, dtype=float)
    else:
        n_win, n = power.shape
        n_rate, bank_power, bank_spectrum, rate_index = 1, power, spectrum, None
    df = float(doppler_hz[1] - doppler_hz[0])
    C = max(int(round(c.cfar_half_length_hz / df)), 1)
    G = int(round(c.cfar_guard_hz / df))
    refine = spectrum is not None and response is not None
    # The zero-Doppler residue of cancellation would raise the noise estimate
    # of every cell whose training cells reach it (masking slow targets):
    # the CFAR sees the median there instead.
    p_cfar = np.array(bank_power, dtype=float)
    p_cfar[:, np.abs(doppler_hz) < c.zero_doppler_exclusion_hz] = median_rows(p_cfar)[:, None]
    detected, noise = ca_cfar(p_cfar, c.cfar_gamma, C, G, circular=True, mode=c.cfar_mode)
    if bank:
        # Each rate's CFAR on its own CAF; per cell the winning rate's
        # (rate_matched_index); peaks are local maxima of that power over
        # noise (the rows' noise levels differ where an echo smears).
        # The R - 1 dechirped CAFs together are held to the plain CAF's
        # false-alarm probability (the cell-averaging formula), so the bank
        # does not multiply the false alarms by R.
        gamma_bank = cfar_gamma_for_false_alarm(cfar_false_alarm_probability(c.cfar_gamma, C) / (n_rate - 1), C)
        ratio = (p_cfar / noise).reshape(n_win, n_rate, n)
        detected = detected.reshape(n_win, n_rate, n)
        detected[:, 1:] = ratio[:, 1:] > gamma_bank
        detected = detected.reshape(n_win * n_rate, n)
        rate_index = rate_matched_index(ratio, rate_margin_db)
        cell = (np.arange(n_win)[:, None] * n_rate + rate_index, np.arange(n)[None, :])
        power, p_cfar, noise, detected = bank_power[cell], p_cfar[cell], noise[cell], detected[cell]
        rows, peaks = np.nonzero(local_peak_mask(np.take_along_axis(ratio, rate_index[:, None], 1)[:, 0],
                                                 detected))
    else:
        rows, peaks = np.nonzero(local_peak_mask(p_cfar, detected))
    if peaks.size == 0:
        return [(np.zeros(0), np.zeros(0), noise[w]) + ((np.zeros(0), power[w]) if bank else ())
                for w in range(n_win)]
    # The CAF each peak is measured on: its window's row of the bank, at the
    # rate that won the peak's cell (the window's own CAF without a bank).
    crow = rows if rate_index is None else rows * n_rate + rate_index[rows, peaks]
    offset, peak_power = refine_peak(bank_power, peaks, df, crow)
    f = doppler_hz[peaks] + offset
    keep = np.ones(len(f), dtype=bool)
    if refine and c.near_zero_refine_hz > 0:
        near = np.flatnonzero(np.abs(f) < c.near_zero_refine_hz)
        js = near[_top_per_row(rows[near], peak_power[near], 3)]      # each CAF's strongest three
        if len(js):
            fj, share = refine_near_zero(bank_spectrum[crow[js]], doppler_hz, f[js], response, c.window_s)
            f[js] = np.where(np.isfinite(fj), fj, f[js])
            keep[js] = ~(share < 0.5)
    keep &= (np.abs(f) >= c.zero_doppler_exclusion_hz) & (np.abs(f) <= c.doppler_max_hz)
    if c.line_spacing_hz > 0 and c.line_orders > 0:
        orders = np.concatenate([-np.arange(1, c.line_orders + 1), np.arange(1, c.line_orders + 1)])
        # Fixed lines of the illuminator itself (what cancellation left of them).
        nearest = np.round(f / c.line_spacing_hz)
        on_line = (nearest != 0) & (np.abs(f - nearest * c.line_spacing_hz) < c.line_width_hz)
        keep &= ~on_line
        # Sidelobes of a stronger echo one or more line spacings away.
        w = max(int(round(c.line_width_hz / df)), 1)
        margin = 10 ** (c.line_sidelobe_margin_db / 10)
        js = np.flatnonzero(keep)
        if js.size:  # all kept peaks at once: (peak, order, cell) indices
            shifts = np.round(orders * c.line_spacing_hz / df).astype(int)
            around = (peaks[js][:, None, None] + shifts[None, :, None] + np.arange(-w, w + 1)[None, None, :]) % n
            side = power[rows[js][:, None, None], around].max(axis=(1, 2))
            keep[js[side > margin * peak_power[js]]] = False
    rows, f, pk, idx, crow = rows[keep], f[keep], peak_power[keep], peaks[keep], crow[keep]
    noise_pk = noise[rows, idx]
    extra = np.zeros(0, dtype=int)
    if refine and c.split_misfit > 0 and len(f):
        # A peak one echo explains badly but two explain well is two echoes;
        # each CAF's strongest three, except near zero, where the second
        # component is the cancellation residue (refine_near_zero).
        js = _top_per_row(rows, pk, 3)
        js = js[np.abs(f[js]) >= c.near_zero_refine_hz]
        if len(js):
            one, two, fs2, p2 = split_two_echoes(bank_spectrum[crow[js]], doppler_hz, f[js], response,
                                                 c.window_s, min_misfit=c.split_misfit)
            split = (one > c.split_misfit) & (two < c.split_gain * one)
            js, fs2, p2 = js[split], fs2[split], p2[split]
            # Neither echo of a pair is claimed stronger than the peak seen:
            # two echoes closer than the resolution in anti-phase, or a fit
            # that two nearly equal responses make ill-conditioned, give
            # amplitudes that cancel each other (40-45 dB "echoes" beside
            # 20-30 dB peaks on the real-dynamics bench, issue 16).
            if c.split_power_cap:
                p2 = np.minimum(p2, pk[js][:, None])
            f[js], pk[js] = fs2[:, 0], p2[:, 0]
            extra = js
            extra_f, extra_p = fs2[:, 1], p2[:, 1]
    rate = rates[crow % n_rate] if bank else None
    out = []
    for w in range(n_win):
        mine = rows == w
        fw, pw, nw = f[mine], pk[mine], noise_pk[mine]
        rw = rate[mine] if bank else None
        if len(extra):
            ex = rows[extra] == w
            if ex.any():
                fw = np.concatenate([fw, extra_f[ex]])
                pw = np.concatenate([pw, extra_p[ex]])
                nw = np.concatenate([nw, noise_pk[extra[ex]]])
                rw = np.concatenate([rw, rate[extra[ex]]]) if bank else None
        order = np.argsort(pw)[::-1]
        if bank:
            order = order[smear_images(fw[order], rw[order], c.window_s)]
        snr = 10 * np.log10(np.maximum(pw[order], 1e-300) / nw[order])
        out.append((fw[order], snr, noise[w]) + ((rw[order], power[w]) if bank else ()))
    return out


def smear_images(doppler_hz, rate_hz_s, window_s):
    r"""Which peaks of a rate bank are echoes, not another rate's image of one.

    An echo of Doppler ``f_j`` and rate ``r_j`` is, in the CAF dechirped for
    ``r_i``, a chirp of rate ``r_j - r_i``: smeared over
    ``f_j +- |r_i - r_j| T / 2``, with lobes that a CFAR may pass.  A peak at
    another rate inside that span (plus the main lobe, ``1/T``) of a stronger
    kept peak is such an image and is dropped; peaks of the same rate are
    kept (the CFAR and the split resolved them in one CAF).  The
    cancellation's zero-Doppler residue is such an echo, at 0 Hz and rate 0,
    stronger than any (it is never a candidate itself: the exclusion and
    :func:`refine_near_zero` remove it), so a dechirped CAF's peak within
    ``|r| T / 2 + 1 / T`` of 0 Hz is its image.

    Parameters
    ----------
    doppler_hz, rate_hz_s : ndarray, shape (m,)
        The peaks, strongest first.
    window_s : float
        T, s.

    Returns
    -------
    ndarray of int
        Indices of the kept peaks, in order.
    """
    def image(i, f_hz, r_hz_s):
        return r_hz_s != rate_hz_s[i] and abs(doppler_hz[i] - f_hz) <= abs(rate_hz_s[i] - r_hz_s) * window_s / 2 \
            + 1.0 / window_s

    keep = []
    for i in range(len(doppler_hz)):
        if not image(i, 0.0, 0.0) and not any(image(i, doppler_hz[j], rate_hz_s[j]) for j in keep):
            keep.append(i)
    return np.asarray(keep, dtype=int)
