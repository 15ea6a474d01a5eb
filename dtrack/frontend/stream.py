"""Streaming front end: a capture, hop by hop, to Doppler measurements.

The layer on top of the pure functions (:mod:`.cancel`, :mod:`.caf`,
:mod:`.detect`, :mod:`.kalman`).  Per receiver and per hop it reads only the
hop's new samples (memory-mapped), computes their block lag products and
cross terms (:func:`block_lag_products`), keeps the last window's worth
(1000 x K numbers) and solves the full-window canceller on them, then forms
the zero-delay CAF by a short FFT, detects, and tracks.  The work per hop is
proportional to the hop, not the window.  The CAFs of ``batch_hops``
instants are computed together (one read and lag-product pass per cache-sized
piece, one batched solve and FFT; detection and tracking stay per instant), so
memory is bounded by one batch of block products and one piece of samples per
receiver, and the numbers do not depend on the batch (tested).

Measurement instants lie on one grid for the whole capture, on the capture
clock (0 at the earliest ``core:datetime``): window ``k`` covers
``[k hop, k hop + window)`` and its measurement is stamped at the centre.  A
receiver that starts later or ends earlier simply has no measurements there.

Receivers are independent until the per-instant merge, so with
``workers > 1`` each runs in its own process (:func:`_run`; threads would
serialise on the per-hop Python work), with BLAS pinned to one thread
(:mod:`threadpoolctl`): many tiny solves with multithreaded BLAS on two cores
are several times slower.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from dtrack.errors import CaptureError
from dtrack.frontend.caf import block_caf, chirp_loss_db, dechirp_phases, fft_length, rate_bank_hz_s, taper_window
from dtrack.frontend.cancel import (block_lag_products_ext, cancelled_block_products, column_set, edge_correction,
                                    edge_corrections, normal_equations_from_blocks, solve_weights)
from dtrack.frontend.config import FrontendConfig
from dtrack.frontend.detect import TaperResponse, find_candidates_batch, median_rows
from dtrack.frontend.kalman import (DopplerTracker, adaptive_q_hz2_s3, ambiguous_sigma_hz, measurement_sigma_hz,
                                    rts_smooth, window_mean_correction_hz)
from dtrack.io.capture import Capture, read_capture
from dtrack.types import Detections, DopplerMeasurements, MeasurementBatch


@dataclass
class InstantResult:
    """One receiver at one instant: the CAF, its candidates and the tracker's step."""

    t_s: float
    doppler_hz: np.ndarray      # candidates, strongest first
    snr_db: np.ndarray
    power_db: np.ndarray        # CAF over the plotted span, dB over the noise floor
    step: object = None         # kalman.TrackStep
    snr_span_db: np.ndarray = None   # CAF over the CFAR noise estimate on the span, dB (SNR of filled instants)
    span_hz: np.ndarray = None
    gap: bool = False           # the window meets a gap of the recording: nothing measured
    rate_hz_s: np.ndarray = None     # candidates' matched Doppler rates (the rate bank's; None without one)

    def snr_at(self, f_hz):
        """CAF power over the CFAR noise at Doppler ``f_hz``, dB."""
        return float(np.interp(f_hz, self.span_hz, self.snr_span_db))


@functools.lru_cache(maxsize=8)
def _taper_response(taper, n_blocks, block_s, span_hz):
    """The same table for every receiver (building one takes tens of ms)."""
    return TaperResponse(taper_window(taper, n_blocks), block_s, span_hz)


class ReceiverFrontend:
    """Hop-by-hop processing of one recording (state: one window of block products).

    Parameters
    ----------
    recording : dtrack.io.capture.Recording
    config : FrontendConfig
    """

    def __init__(self, recording, config: FrontendConfig):
        c = config
        self.rec = recording
        self.c = c
        fs = recording.sample_rate_hz
        L = fs * c.block_s
        if abs(L - round(L)) > 1e-6 * max(L, 1):
            raise CaptureError(recording.meta_path, "global.core:sample_rate",
                               f"{fs:g} Hz times block_s {c.block_s:g} s is not a whole number of samples; "
                               f"choose a block_s that divides the sample period")
        self.L = int(round(L))
        if self.L < 1:
            raise CaptureError(recording.meta_path, "global.core:sample_rate", "sample rate too low for block_s")
        self.H = c.blocks_per_hop
        self.W = c.blocks_per_window
        self.K = c.eca_taps
        self.taps, self.freqs = column_set(c.eca_taps, c.doppler_columns, c.doppler_column_spacing_hz,
                                           c.doppler_column_taps)
        # Block-centre times relative to the window centre.
        self.t_b = ((np.arange(self.W) * self.L + (self.L - 1) / 2) / fs) - c.window_s / 2
        self.nfft = fft_length(self.W, c.zero_pad)
        self.taper = taper_window(c.taper, self.W)
        # Rate-matched CAF (caf.dechirp_phases): the taper times each rate's
        # dechirp, row 0 the plain taper.  A dechirped CAF wins a cell when it
        # beats the plain one by more than the plain CAF's loss half a step
        # off (detect.rate_matched_index): a rate nearer 0 than that is no gain.
        self.rates = rate_bank_hz_s(c.rate_bank_max_hz_s, c.rate_bank_step_hz_s)
        self.taper_bank = (self.taper[None, :] * dechirp_phases(self.rates, self.t_b)
                           if len(self.rates) > 1 else self.taper[None, :])
        self.rate_margin_db = (chirp_loss_db(self.taper, self.t_b, c.rate_bank_step_hz_s / 2)
                               if len(self.rates) > 1 else 0.0)
        self.doppler = np.fft.fftshift(np.fft.fftfreq(self.nfft, d=c.block_s))
        self.span = np.abs(self.doppler) <= c.doppler_max_hz
        self._span_hz = self.doppler[self.span]
        self.response = _taper_response(c.taper, self.W, c.block_s, max(4 * c.near_zero_refine_hz, 20.0))
        # First instant whose window starts inside the recording, and the last.
        self.k_first = int(math.ceil(recording.start_s / c.hop_s - 1e-9))
        self.s0 = int(round((self.k_first * c.hop_s - recording.start_s) * fs))
        n_windows = (recording.n_samples - self.s0 - self.W * self.L) // (self.H * self.L) + 1
        self.k_last = self.k_first + n_windows - 1
        self.next_sample = self.s0
        self._bufs = None
        self.q = np.zeros((0, self.K), np.complex128)     # the current instant's window of blocks
        self.x = np.zeros((0, self.K), np.complex128)
        self.batch = max(1, int(c.batch_hops))
        self._qx = None                                   # blocks of the windows being computed
        self._pending = deque()                           # instants computed ahead, in order
        self.history = np.zeros(max(self.K - 1, 0), np.complex64)
        if self.s0 > 0:
            self.history = self.rec.read(self.s0 - (self.K - 1), self.K - 1)[0] if self.K > 1 else self.history
        # The edge matrices (at t = 0) of the reference samples before each hop
        # boundary: the exact edge terms of the full-window normal equations
        # (cancel.edge_correction), computed once per boundary; ``bounds`` are
        # the current instant's window's.
        self._edges = [self._edge(self.history)]
        self.bounds = self._edges[:1]
        self.tracker = DopplerTracker(c)

    def has_instant(self, k: int) -> bool:
        return self.k_first <= k <= self.k_last

    def _edge(self, history):
        return edge_correction(history, self.taps, self.freqs, 0.0)

    # Samples decoded and multiplied per piece: the raw frames and both
    # channels of a piece (~0.5 MB at 2.5 MS/s) stay in L2 between the decode
    # and the lag products, instead of going out to memory and back (-14 % CPU
    # against one piece per batch, 10 s capture at 2.5 MS/s).
    PIECE_SAMPLES = 1 << 16

    def _buffers(self, n):
        """Reused arrays for pieces of ``n`` samples: fresh megabyte arrays at
        every hop page-fault more than the samples take to read."""
        if self._bufs is None or len(self._bufs[1]) != n:
            self._bufs = (np.empty(self.K - 1 + n, np.complex64), np.empty(n, np.complex64), {})
        return self._bufs

    def _advance(self, n_blocks):
        """Read the next ``n_blocks`` blocks (whole hops), piece by piece, and
        return their block products; the edge matrix of every hop boundary
        they cross goes to ``self._edges``."""
        K1, hop = self.K - 1, self.H * self.L
        per_piece = max(1, self.PIECE_SAMPLES // self.L)      # blocks per piece
        qs, xs, ends = [], [], []
        done = 0
        while done < n_blocks:
            nb = min(per_piece, n_blocks - done)
            n = nb * self.L
            ext, surv, scratch = self._buffers(per_piece * self.L)
            ext, surv = ext[:K1 + n], surv[:n]
            ext[:K1] = self.history
            self.rec.read_into(self.next_sample, ext[K1:], surv, scratch)
            q, x = block_lag_products_ext(ext, surv, self.K, self.L)
            qs.append(q)
            xs.append(x)
            # the K - 1 samples before each hop boundary inside this piece
            first = -(-(self.next_sample - self.s0 + 1) // hop)       # boundaries after next_sample
            for m in range(first, (self.next_sample + n - self.s0) // hop + 1):
                at = self.s0 + m * hop - self.next_sample              # boundary, within ext[K1:]
                ends.append(ext[at: at + K1].copy())
            if K1:
                self.history = ext[-K1:].copy()
            self.next_sample += n
            done += nb
        if ends:   # their edge matrices at t = 0, all at once
            self._edges.extend(edge_corrections(np.stack(ends), self.taps, self.freqs, 0.0))
        if len(qs) == 1:
            return qs[0], xs[0]
        return np.concatenate(qs), np.concatenate(xs)

    def _fill(self, k):
        """Compute the CAFs of instants ``k ..`` (up to ``batch_hops`` of them)
        in one pass: one read, one lag-product call, one batched solve and
        one batched FFT for all, instead of one of each per hop."""
        n_win = max(1, min(self.batch, self.k_last - k + 1))
        first = self._qx is None
        q, x = self._advance(((self.W // self.H) + n_win - 1 if first else n_win) * self.H)
        if first:
            self._qx = (q, x)
        else:   # keep the W - H blocks the next window shares with the last one
            keep = self.W - self.H
            self._qx = (np.concatenate([self._qx[0][-keep:] if keep else self._qx[0][:0], q]),
                        np.concatenate([self._qx[1][-keep:] if keep else self._qx[1][:0], x]))
        qa, xa = self._qx
        n_bound = self.W // self.H + 1            # hop boundaries per window, both ends included
        edges = self._edges[-(n_win + n_bound - 1):]
        self._edges = edges
        end0 = self.next_sample - (n_win - 1) * self.H * self.L
        wins = []
        for j in range(n_win):
            sl = slice(j * self.H, j * self.H + self.W)
            end = end0 + j * self.H * self.L
            # A window (with the K - 1 samples its lags reach back) that meets a
            # gap of the recording measures nothing; the tracker coasts.
            gap = bool(self.rec.gaps) and self.rec.touches_gap(end - self.W * self.L - (self.K - 1), end)
            wins.append((qa[sl], xa[sl], edges[j:j + n_bound], gap))
        spectra = self._caf_batch([w for w in wins if not w[3]])
        # kept per window: the plain CAF (what caf() gives) and the detections
        it = iter(zip([(p[0], sp[0]) for p, sp in spectra], self._detect_batch(spectra)))
        for j, (qw, xw, bw, gap) in enumerate(wins):
            self._pending.append((k + j, qw, xw, bw, gap, None if gap else next(it)))

    def _detect_batch(self, spectra):
        """Per window ``(power, spec)`` (rows: the rate bank's CAFs): the
        candidates (:func:`find_candidates_batch`, one vectorised call for the
        batch) and the span's dB rows of the spectrogram, ``(doppler_hz,
        snr_db, noise, span_db, snr_span_db, rate_hz_s)`` (``rate_hz_s`` None
        without a bank; with one, the spectrogram is the winning rate's)."""
        if not spectra:
            return []
        bank = np.stack([p for p, _ in spectra])                    # (w, R, nfft)
        spec = np.stack([sp for _, sp in spectra])
        if bank.shape[1] == 1:
            power = bank[:, 0]
            found = find_candidates_batch(self.doppler, power, self.c, spec[:, 0], self.response)
        else:   # the winning rate's power per cell
            found = find_candidates_batch(self.doppler, bank, self.c, spec, self.response, self.rate_margin_db,
                                          self.rates)
            power = np.stack([fd[4] for fd in found])
        noise = np.stack([fd[2] for fd in found])
        floor = median_rows(noise)
        p_span = np.maximum(power[:, self.span], 1e-300)
        span_db = (10 * np.log10(p_span / floor[:, None])).astype(np.float32)
        snr_span = (10 * np.log10(p_span / noise[:, self.span])).astype(np.float32)
        return [(fd[0], fd[1], fd[2], a, b, fd[3] if len(fd) > 3 else None)
                for fd, a, b in zip(found, span_db, snr_span)]

    def _caf_batch(self, wins):
        """``(power, spec)`` of each window ``(q, x, bounds, gap)``, as :meth:`caf_bank`
        computes them (shape (R, nfft): a row per rate of the bank), batched
        over the windows where the columns are plain."""
        if not wins:
            return []
        plain = not np.any(self.freqs) and self.c.delay_search_samples == 0
        if not plain:
            out = []
            for qw, xw, bw, _ in wins:
                self.q, self.x, self.bounds = qw, xw, bw
                out.append(self.caf_bank())
            return out
        taps = self.taps
        Q = np.stack([w[0].sum(axis=0) for w in wins])            # (n, K) window sums, as in caf()
        X = np.stack([w[1].sum(axis=0) for w in wins])
        d = taps[None, :] - taps[:, None]
        A = np.where(d >= 0, Q[:, np.abs(d)], np.conj(Q[:, np.abs(d)]))
        A = A + np.stack([w[2][0] - w[2][-1] for w in wins])
        p = X[:, taps]
        w = _solve_batch(A, p)
        qs = np.stack([wi[0] for wi in wins])                      # (n, W, K)
        cols = qs if len(taps) == qs.shape[-1] else qs[:, :, taps]   # plain ECA: taps are 0..K-1, no copy
        z = np.stack([wi[1][:, 0] for wi in wins]) - np.matmul(cols, w[:, :, None])[:, :, 0]
        spec = np.fft.fftshift(np.fft.fft(z[:, None, :] * self.taper_bank, n=self.nfft, axis=-1), axes=-1)
        power = spec.real ** 2 + spec.imag ** 2
        return list(zip(power, spec))

    def caf(self):
        """CAF power (nfft,) and complex CAF of the current window after
        full-window cancellation (one window at a time: the reference for the
        batched path), without the rate bank."""
        power, spec = self.caf_bank(self.taper[None, :])
        return power[0], spec[0]

    def caf_bank(self, taper_bank=None):
        """:meth:`caf` for each rate of the bank (rows of ``taper_bank``,
        default the receiver's): power and complex CAF, shape (R, nfft)."""
        taper_bank = self.taper_bank if taper_bank is None else taper_bank
        half = self.c.window_s / 2
        edges = (self.bounds[0], -half, self.bounds[-1], half)
        A, p = normal_equations_from_blocks(self.q, self.x, self.t_b, self.taps, self.freqs, edges)
        w = solve_weights(A, p)
        z = cancelled_block_products(self.q, self.x, self.t_b, self.taps, self.freqs, w)
        spec = np.fft.fftshift(np.fft.fft(z * taper_bank, n=self.nfft, axis=-1), axes=-1)
        power = np.abs(spec) ** 2
        for d in range(1, self.c.delay_search_samples + 1):
            zd = cancelled_block_products(self.q, self.x, self.t_b, self.taps, self.freqs, w, delay=d)
            power = np.maximum(power, block_caf(zd, self.c.block_s, self.nfft, taper_bank)[1])
        return power, spec

    def samples_needed(self, k: int) -> int:
        """One past the last sample index that :meth:`process` of instant ``k``
        reads (a live source waits until it holds them): ``next_sample`` when
        ``k``'s CAF is already computed, else the end of the batch it starts."""
        if self._pending:
            return self.next_sample
        n_win = max(1, min(self.batch, self.k_last - k + 1))
        blocks = ((self.W // self.H) + n_win - 1 if self._qx is None else n_win) * self.H
        return self.next_sample + blocks * self.L

    def process(self, k: int) -> InstantResult:
        """Advance to instant ``k`` (the next one this receiver has) and measure."""
        if not self._pending:
            self._fill(k)
        kk, self.q, self.x, self.bounds, gap, spectra = self._pending.popleft()
        if kk != k:
            raise ValueError(f"instants must be processed in order: expected {kk}, got {k}")
        t = (k * self.c.hop_s) + self.c.window_s / 2
        if gap:
            none = np.zeros(0)
            return InstantResult(t, none, none, np.full(int(self.span.sum()), np.nan, np.float32),
                                 self.tracker.step(t, none, none), gap=True)
        _, (cand_f, cand_snr, _, span_db, snr_span, cand_rate) = spectra
        step = self.tracker.step(t, cand_f, cand_snr)
        return InstantResult(t, cand_f, cand_snr, span_db, step, snr_span, self._span_hz, rate_hz_s=cand_rate)


def _solve_batch(A, p):
    """:func:`solve_weights` of each system of a stack (one Cholesky call for
    all; a window whose system is not positive definite takes the single path)."""
    m = A.shape[-1]
    load = 1e-10 * np.real(np.trace(A, axis1=1, axis2=2)) / m
    try:
        Lc = np.linalg.cholesky(A + load[:, None, None] * np.eye(m))
    except np.linalg.LinAlgError:
        return np.stack([solve_weights(a, b) for a, b in zip(A, p)])
    y = np.linalg.solve(Lc, p[:, :, None])
    return np.linalg.solve(np.conj(np.swapaxes(Lc, 1, 2)), y)[:, :, 0]


def _instants(frontends):
    k0 = min(f.k_first for f in frontends)
    k1 = max(f.k_last for f in frontends)
    return range(k0, k1 + 1)


def _worker_count(config: FrontendConfig, n_receivers: int) -> int:
    """Worker processes: none for ``workers = 1``, one receiver, or inside a
    daemonic process (which may not start children); else one per receiver,
    at most ``2 workers`` (3 receivers on 2 cores: 3 processes share the
    cores evenly, where 2 would leave one core doing 2 of 3)."""
    import multiprocessing as mp
    if config.workers <= 1 or n_receivers <= 1:
        return 0
    if mp.current_process().daemon:  # e.g. inside a Dask worker: no children allowed
        return 0
    return min(n_receivers, 2 * config.workers)


def _receiver_worker(frontends, indices, queue):
    """Worker process: run receivers ``indices`` over every instant, in time
    order, putting ``(k, [(i, InstantResult), ...])`` on ``queue`` for each
    instant where one of them has a measurement (an exception is put as
    ``(None, exc)``).  The queue is bounded, so a slow consumer stalls the
    worker instead of filling memory."""
    import signal
    # The parent's handler (dtrack.cli's, raising Interrupted) is inherited by
    # fork; a worker the parent ends with SIGTERM just ends, without a traceback.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        with threadpool_limits(limits=1):
            frontends = dict(zip(indices, frontends))
            k0 = min(f.k_first for f in frontends.values())
            k1 = max(f.k_last for f in frontends.values())
            for k in range(k0, k1 + 1):
                active = [i for i in indices if frontends[i].has_instant(k)]
                if active:
                    queue.put((k, [(i, frontends[i].process(k)) for i in active]))
    except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which re-raises it
        queue.put((None, _portable_exception(exc)))


def _portable_exception(exc):
    """``(class, args, attributes)`` of an exception: picklable even when its
    ``__init__`` signature is not its ``args`` (the DtrackError family)."""
    import traceback
    state = {k: v for k, v in vars(exc).items() if not k.startswith("__")}
    return type(exc), exc.args, state, "".join(traceback.format_exception(exc))


def _rebuild_exception(portable):
    cls, args, state, text = portable
    exc = cls.__new__(cls)
    exc.args = args
    vars(exc).update(state)
    exc.__cause__ = RuntimeError("in a front-end worker process:\n" + text)
    return exc


def _run(capture: Capture, config: FrontendConfig, progress=False):
    """Yield ``(k, t_s, [(receiver_index, InstantResult), ...], frontends)`` in time order.

    With worker processes (:func:`_worker_count`) each receiver's
    :class:`ReceiverFrontend` runs in its own process, ahead of the consumer
    by at most a bounded queue of instants; the instants are merged here in
    time order, so the output is the same as in-process and still streams
    instant by instant.  ``frontends`` are this process's copies (for their
    Doppler axes); with workers they do not advance.
    """
    frontends = [ReceiverFrontend(rec, config) for rec in capture.recordings]
    ks = _instants(frontends)
    if progress:
        from tqdm import tqdm
        ks = tqdm(ks, desc="front end", unit="hop", mininterval=1.0)
    n_proc = _worker_count(config, len(frontends))
    if n_proc == 0:
        with threadpool_limits(limits=1):
            for k in ks:
                active = [i for i, f in enumerate(frontends) if f.has_instant(k)]
                results = [frontends[i].process(k) for i in active]
                yield k, k * config.hop_s + config.window_s / 2, list(zip(active, results)), frontends
        return
    import multiprocessing as mp
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    groups = [list(range(len(frontends)))[j::n_proc] for j in range(n_proc)]
    queues = [ctx.Queue(maxsize=64) for _ in groups]
    # Each worker takes over its receivers' (not yet advanced) frontends.
    procs = [ctx.Process(target=_receiver_worker, args=([frontends[i] for i in g], g, q), daemon=True)
             for g, q in zip(groups, queues)]
    try:
        for pr in procs:
            pr.start()
        for k in ks:
            merged = []
            for g, q, pr in zip(groups, queues, procs):
                if not any(frontends[i].has_instant(k) for i in g):
                    continue
                while True:
                    try:
                        kk, part = q.get(timeout=5.0)
                        break
                    except Exception:  # queue.Empty: make sure the worker is alive
                        if not pr.is_alive() and q.empty():
                            raise RuntimeError(f"front-end worker for receivers {g} died "
                                               f"(exit code {pr.exitcode})") from None
                if kk is None:
                    raise _rebuild_exception(part)
                if kk != k:
                    raise RuntimeError(f"front-end worker out of step: instant {kk}, expected {k}")
                merged.extend(part)
            merged.sort(key=lambda r: r[0])
            yield k, k * config.hop_s + config.window_s / 2, merged, frontends
        for pr in procs:   # all consumed: let them flush their queues and exit
            pr.join(timeout=5.0)
    finally:
        for pr in procs:
            if pr.is_alive():
                pr.terminate()
        for pr in procs:
            pr.join()
        for q in queues:
            q.close()
            q.cancel_join_thread()


@dataclass
class Spectrogram:
    """Time-Doppler map of one receiver: ``power_db[t, f]`` over the noise floor."""

    t_s: np.ndarray
    doppler_hz: np.ndarray
    power_db: np.ndarray


@dataclass
class FrontendResult:
    """Output of :func:`process_capture`.

    Attributes
    ----------
    measurements : DopplerMeasurements
        Smoothed Dopplers (the content of dopplers.csv), SNR per row.
    raw : DopplerMeasurements
        The detections the tracker associated, before smoothing.
    filtered : DopplerMeasurements
        The causal (online) filter's estimates at the same instants as ``raw``.
    spectrogram : dict of str to Spectrogram
    detections : dict of str to (t_s, doppler_hz, snr_db) arrays
        Every candidate that survived CFAR and line rejection.
    instants_s : ndarray
        The measurement grid.
    """

    measurements: DopplerMeasurements
    raw: DopplerMeasurements
    filtered: DopplerMeasurements
    spectrogram: dict
    detections: dict
    instants_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def all_detections(self) -> Detections:
        """Every echo of every receiver as one table (``detections.csv``, contract 1.1)."""
        return detections_table(self.detections)


def detections_table(per_receiver: dict) -> Detections:
    """``{receiver: (t_s, doppler_hz, snr_db)}`` as one :class:`~dtrack.types.Detections`
    (time order; within an instant in receiver order, each receiver's strongest first)."""
    ids = list(per_receiver)
    cols = [np.concatenate([np.asarray(per_receiver[r][k], dtype=float) for r in ids]) if ids else np.zeros(0)
            for k in range(3)]
    rx = np.concatenate([np.full(len(per_receiver[r][0]), r) for r in ids]) if ids else np.zeros(0, str)
    return Detections(cols[0], rx.astype(str), cols[1], cols[2])


def _smooth_receiver(config, steps, results_by_t):
    """Smoothed (t, f, snr) of one receiver from its tracker steps (batch).

    Each Doppler track is smoothed on its own.  Where tracks overlap in time
    (a track confirmed late brings its history, which the track followed
    until then also covers), one row per instant is kept: a measured row of
    the track the tracker followed at that instant first, then another
    track's measured row, then a filled one; among equals, the older track.
    The rows come out in time order.
    """
    c = config
    followed = {round(st.t_s, 9): st.track for st in steps if st.track >= 0 and np.isfinite(st.f_hz)}
    best = {}   # instant -> (rank, t, f, snr)
    # Group associated detections by track; confirmed tracks bring their history.
    tracks = {}
    for st in steps:
        if st.track < 0:
            continue
        rows = tracks.setdefault(st.track, {})
        for t, f, s in st.confirmed:
            rows[round(t, 9)] = (t, f, s, False)
        if np.isfinite(st.f_hz):
            rows[round(st.t_s, 9)] = (st.t_s, st.f_hz, st.snr_db, st.ambiguous)
    for track_id, rows in tracks.items():
        items = sorted(rows.values())
        t_meas = np.array([r[0] for r in items])
        grid = np.round((t_meas - t_meas[0]) / c.hop_s).astype(int)
        t_all = t_meas[0] + np.arange(grid[-1] + 1) * c.hop_s
        z = np.full(len(t_all), np.nan)
        snr = np.full(len(t_all), np.nan)
        z[grid] = [r[1] for r in items]
        snr[grid] = [r[2] for r in items]
        ambiguous = np.zeros(len(t_all), dtype=bool)
        ambiguous[grid] = [r[3] for r in items]
        sigma = np.where(np.isfinite(snr), measurement_sigma_hz(np.nan_to_num(snr, nan=0.0), c.window_s,
                                                                c.meas_sigma_scale, c.meas_sigma_floor_hz), 1.0)
        # detections taken while another echo was unresolved from the drone's (kalman.DopplerTracker)
        sigma = np.where(ambiguous, ambiguous_sigma_hz(sigma, c), sigma)
        rate0 = np.polyfit(t_meas[:4], z[grid][:4], 1)[0] if len(items) >= 2 else 0.0
        x0 = np.array([z[grid[0]], rate0])
        P0 = np.diag([sigma[0] ** 2 * 4, (c.max_doppler_rate_hz_s / 2) ** 2])
        xs, _ = rts_smooth(t_all, z, sigma, adaptive_q_hz2_s3(t_all, z, sigma, c, x0, P0, ambiguous), x0, P0)
        if c.window_mean_correction:
            xs[:, 0] += window_mean_correction_hz(xs[:, 1], t_all, c.window_s, taper_window(c.taper, c.blocks_per_window))
        # Keep measured instants, and gaps short enough to fill.
        measured = np.isfinite(z)
        keep = measured.copy()
        idx = np.flatnonzero(measured)
        for a, b in zip(idx[:-1], idx[1:]):
            if b - a > 1 and (b - a - 1) * c.hop_s <= c.fill_max_gap_s + 1e-9:
                keep[a + 1:b] = True
        for j in np.flatnonzero(keep & ~measured):   # never fill where the recording has a gap
            res = results_by_t.get(round(t_all[j], 9))
            if res is None or res.gap:
                keep[j] = False
        for j in np.flatnonzero(keep):
            t = t_all[j]
            if measured[j]:
                s = snr[j]
            else:  # SNR of the CAF at the filled Doppler
                res = results_by_t.get(round(t, 9))
                s = res.snr_at(xs[j, 0]) if res else 0.0
            key = round(t, 9)
            rank = (2 if followed.get(key) == track_id else 1) if measured[j] else 0
            if key not in best or rank > best[key][0]:
                best[key] = (rank, t, xs[j, 0], s)
    rows = [best[key][1:] for key in sorted(best)]
    return [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows]


def process_capture(capture_dir, config: FrontendConfig = FrontendConfig(), progress=False) -> FrontendResult:
    """Run the front end over a whole capture (batch output, smoothed).

    Parameters
    ----------
    capture_dir : path-like
        Capture folder (site.json + SigMF recordings).
    config : FrontendConfig
    progress : bool
        Show a progress bar (tqdm) on stderr.

    Returns
    -------
    FrontendResult
    """
    capture = read_capture(capture_dir)
    ids = [r.receiver_id for r in capture.recordings]
    n_rx = len(ids)
    steps = [[] for _ in range(n_rx)]
    by_t = [{} for _ in range(n_rx)]
    spec_t = [[] for _ in range(n_rx)]
    spec_p = [[] for _ in range(n_rx)]
    det = [([], [], []) for _ in range(n_rx)]
    instants = []
    doppler_axis = None
    for k, t, results, frontends in _run(capture, config, progress):
        instants.append(t)
        if doppler_axis is None:
            doppler_axis = [f.doppler[f.span] for f in frontends]
        for i, res in results:
            steps[i].append(res.step)
            by_t[i][round(t, 9)] = res
            spec_t[i].append(t)
            spec_p[i].append(res.power_db)
            det[i][0].extend([t] * len(res.doppler_hz))
            det[i][1].extend(res.doppler_hz.tolist())
            det[i][2].extend(res.snr_db.tolist())
    rows_s, rows_raw, rows_filt = ([], [], [], []), ([], [], [], []), ([], [], [], [])
    for i, rid in enumerate(ids):
        t, f, s = _smooth_receiver(config, steps[i], by_t[i])
        rows_s[0].extend(t); rows_s[1].extend([rid] * len(t)); rows_s[2].extend(f); rows_s[3].extend(s)
        for st in steps[i]:
            for tc, fc, sc in st.confirmed[:-1]:
                rows_raw[0].append(tc); rows_raw[1].append(rid); rows_raw[2].append(fc); rows_raw[3].append(sc)
            if np.isfinite(st.f_hz):
                rows_raw[0].append(st.t_s); rows_raw[1].append(rid)
                rows_raw[2].append(st.f_hz); rows_raw[3].append(st.snr_db)
            if np.isfinite(st.filtered_hz):
                rows_filt[0].append(st.t_s); rows_filt[1].append(rid)
                rows_filt[2].append(st.filtered_hz); rows_filt[3].append(st.snr_db)
    spectrogram = {rid: Spectrogram(np.array(spec_t[i]), doppler_axis[i],
                                    np.array(spec_p[i]) if spec_p[i] else np.zeros((0, len(doppler_axis[i]))))
                   for i, rid in enumerate(ids)}
    detections = {rid: tuple(np.array(v) for v in det[i]) for i, rid in enumerate(ids)}

    return FrontendResult(DopplerMeasurements(*rows_s), DopplerMeasurements(*rows_raw),
                          DopplerMeasurements(*rows_filt), spectrogram, detections, np.array(instants))


@dataclass
class StreamRecord:
    """What an online run of the front end saw, kept for the plots.

    Filled by :func:`stream_capture` when passed as ``record``: the same
    ``spectrogram`` and ``raw`` (associated detections) as a
    :class:`FrontendResult`, and as ``measurements`` the causal filter's
    Dopplers (what the online tracker consumed), so
    :func:`dtrack.plots.spectrogram.write_spectrograms` draws either.
    Complete once the stream is exhausted.
    """

    spectrogram: dict = field(default_factory=dict)
    raw: DopplerMeasurements | None = None
    measurements: DopplerMeasurements | None = None
    #: Every CFAR detection that survived line rejection (detections.csv).
    detections: Detections | None = None


def stream_capture(capture_dir, config: FrontendConfig = FrontendConfig(), progress=False,
                   record: StreamRecord | None = None):
    """Online front end: per-instant batches in time order, causal filter only.

    Parameters
    ----------
    capture_dir : path-like
    config : FrontendConfig
    progress : bool
        Progress bar (tqdm) on stderr.
    record : StreamRecord, optional
        Filled with the spectrogram and the detections as the stream runs
        (memory grows with the capture, as for :func:`process_capture`).

    Yields
    ------
    MeasurementBatch
        One per instant of the grid (window centre, capture clock), in time
        order: the receivers with a measurement there (possibly none), the
        causal Kalman filter's Doppler after this instant's detection, and
        its SNR.
    """
    capture = read_capture(capture_dir)
    ids = np.array([r.receiver_id for r in capture.recordings])
    spec_t = [[] for _ in ids]
    spec_p = [[] for _ in ids]
    raw, filt = ([], [], [], []), ([], [], [], [])
    det = {str(r): ([], [], []) for r in ids}
    axes = None
    for k, t, results, frontends in _run(capture, config, progress):
        sel = [(i, r.step) for i, r in results if np.isfinite(r.step.filtered_hz)]
        if record is not None:
            if axes is None:
                axes = [f.doppler[f.span] for f in frontends]
            for i, res in results:
                spec_t[i].append(t)
                spec_p[i].append(res.power_db)
                cols = det[str(ids[i])]
                cols[0].extend([t] * len(res.doppler_hz))
                cols[1].extend(res.doppler_hz.tolist())
                cols[2].extend(res.snr_db.tolist())
                if np.isfinite(res.step.f_hz):
                    for col, v in zip(raw, (res.step.t_s, ids[i], res.step.f_hz, res.step.snr_db)):
                        col.append(v)
            for i, st in sel:
                for col, v in zip(filt, (st.t_s, ids[i], st.filtered_hz, st.snr_db)):
                    col.append(v)
        yield MeasurementBatch(float(t), [str(ids[i]) for i, _ in sel],
                               np.array([s.filtered_hz for _, s in sel], dtype=float),
                               np.array([s.snr_db for _, s in sel], dtype=float))
    if record is not None:
        record.spectrogram = {
            rid: Spectrogram(np.array(spec_t[i]), axes[i] if axes else np.zeros(0),
                             np.array(spec_p[i]) if spec_p[i] else np.zeros((0, len(axes[i]) if axes else 0)))
            for i, rid in enumerate(ids)}
        record.raw, record.measurements = DopplerMeasurements(*raw), DopplerMeasurements(*filt)
        record.detections = detections_table(det)
