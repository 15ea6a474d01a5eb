r"""IQ-level simulator: captures in the shared format from a :class:`Scenario`.

For each illuminator an LTE-like OFDM downlink (:class:`LteLikeSource`) is
synthesised *exactly* at the receivers' sample instants (the sum of every
subcarrier at ``t - delay``), so fractional delays need no interpolation
filter.  The sum is computed as an inverse FFT per symbol (the samples of a
symbol are equally spaced, and 15 kHz / fs = p/N, N = 500 at 2.5 MS/s: see
:meth:`LteLikeSource.synthesize`), equal to the direct evaluation to
complex64 rounding (tested); all channel arithmetic is complex64, with the
carrier phases formed in float64 and reduced before conversion;
for each receiver a reference channel and a surveillance channel are written
as one 2-channel SigMF recording (:mod:`dtrack.io.capture`).

Signal model of receiver ``i`` (capture clock ``t``, transmitted baseband
``x``, carrier wavelength ``lam``, oscillator offset ``df_i``)::

    ref(t)  = a_ref x(t - tau_d) + n_ref
    surv(t) = a_leak x(t - tau_d)                      leaked direct path
            + sum_c a_c x(t - tau_d - d_c / fs)         static clutter
            + a_f g(t) x(t - tau_d - d_f / fs)          fluctuating clutter
            + sum_m a_m(t) x(t - tau_m) exp(-j 2 pi R_m(t) / lam)   every mover
            + n_surv
    both channels * exp(j 2 pi df_i t)                  one oscillator

with ``tau_d = |t_x - r| / c`` and ``R_m(t)`` the exact bistatic path length
of mover ``m`` (:func:`dtrack.geometry.bistatic_range_m` on its path's
``position_at``, sampled every 0.1 ms and linearly interpolated: the error
is below 1e-8 m).

The movers are a list of :class:`dtrack.sim.movers.Mover` (``movers[0]``
the drone, the one of ``truth.csv``): each has its own SNR per receiver,
its time in view and the same range law.  Its amplitude is ``a_m(t) =
10^(snr_m,i / 20) g_m(t) L_m,i(t) / rms(L_m,i)``, with ``L = 1 / (R_tx
R_rx)`` (``echo_range_law``) normalised over the time it is in view and
``g_m`` a 0.5 s raised-cosine fade in and out at its ``t_start_s`` and
``t_end_s`` (none at an infinite end).  Without a scene the list is the
drone (``echo_snr_db``, always in view) and ``mover`` (a car or a person,
``mover_snr_db``, from ``mover_start_s``): :func:`config_movers`.  With a
scene (:class:`IqScene`, the scenes of :func:`dtrack.sim.movers.make_scene`)
each mover's SNR is the scene's relative to the drone's at that receiver,
on top of ``echo_snr_db`` (:func:`scene_movers`), so a walker the scene
makes 6 dB stronger than the drone at a receiver is 6 dB stronger here.
``truths.csv`` (every mover while in view, :func:`dtrack.sim.movers.truths_of`)
is written beside ``truth.csv``.  The echo phase
``exp(-j 2 pi R/lam)`` gives the Doppler ``-(1/lam) dR/dt`` of the contract.
The echo's envelope delay is held constant over a chunk (0.1 s; it moves by a
few ns, 1 % of a sample).  Static clutter sits on the sample grid (integer
delays ``d_c``) so a canceller with integer taps can remove it; the drone and
the mover are at their exact fractional delays.  The oscillator offset is
common to both channels of a receiver (they share the local oscillator), so it
cancels in ``surv * conj(ref)``; sampling-clock offsets are not modelled.

Defaults (per sample, in the sampled band; noise power is 1 per channel):
reference direct-path-to-noise 50 dB, leaked direct path 40 dB, static clutter
30 dB in total over 6 paths at 1..8 samples, fluctuating clutter 10 dB with a
Gaussian spectrum 0.3 Hz wide, drone echo -30 dB on average over the flight
(scaled along the flight by the bistatic radar law ``1 / (R_tx R_rx)``),
second mover (a car passing at 10 m/s) 10 dB stronger than the drone,
a 0.5 s fade at a mover's entry and exit,
oscillator offsets within +-1 ppm, start times within 20 ms.
"""

from __future__ import annotations

import json
from fractions import Fraction
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dtrack.config import ParamError, check_params, documented, param
from dtrack.geometry import C_MPS, bistatic_range_m
from dtrack.io.capture import RecordingWriter, format_utc_datetime
from dtrack.io.atomic import write_text_atomic
from dtrack.io.site import write_site
from dtrack.sim.doppler import truth_of
from dtrack.sim.movers import Mover, make_scene, truths_of
from dtrack.sim.scenarios import Scenario

#: LTE numerology (normal cyclic prefix).
SUBCARRIER_HZ = 15e3
SLOT_S = 0.5e-3
SYMBOLS_PER_SLOT = 7
_CP_S = np.array([160.0] + [144.0] * 6) / 30.72e6
_USEFUL_S = 1.0 / SUBCARRIER_HZ
#: Start of each symbol (cyclic prefix included) within its slot, s.
SYMBOL_START_S = np.concatenate([[0.0], np.cumsum(_CP_S + _USEFUL_S)[:-1]])

#: Second movers the simulator knows.
MOVERS = ("none", "car", "person")

_SLOTS_PER_BLOCK = 200  # resource-grid content is drawn in blocks of 0.1 s


DATATYPES = ("ci16_le", "cf32_le", "ci8")


@documented
@dataclass(frozen=True)
class IqSimConfig:
    """Parameters of the IQ-level simulator (powers relative to noise, per sample)."""

    sample_rate_hz: float = param(2.5e6, "Complex sample rate of every recording; a multiple of 2 kHz (whole "
                                  "samples per 0.5 ms LTE slot).", unit="Hz", gt=0)
    occupied_bandwidth_hz: float = param(2.4e6, "Occupied bandwidth of the downlink, capped at 96 % of the "
                                         "sample rate (2.4 MHz = 160 subcarriers at the default 2.5 MS/s); at "
                                         "least two subcarriers.", unit="Hz", ge=30e3)
    datatype: str = param("ci16_le", "Sample format of the recordings.", choices=DATATYPES)
    duration_s: float = param(0.0, "Length of the recordings (0: the flight's duration; a scene's: 25 s).", unit="s", ge=0)
    ref_dnr_db: float = param(50.0, "Direct path to noise in the reference channel.", unit="dB")
    leak_dnr_db: float = param(40.0, "Leaked direct path to noise in the surveillance channel.", unit="dB")
    clutter_cnr_db: float = param(30.0, "Static clutter to noise in the surveillance channel, all paths "
                                  "together.", unit="dB")
    clutter_paths: int = param(6, "Number of static clutter paths (distinct integer delays).", unit="count",
                               ge=0)
    clutter_max_delay_samples: int = param(8, "Largest clutter delay after the direct path.", unit="samples",
                                           ge=1)
    fluct_cnr_db: float = param(10.0, "Fluctuating clutter to noise (-inf or below -200 disables).", unit="dB",
                                allow_inf=True)
    fluct_bandwidth_hz: float = param(0.3, "Standard deviation of the fluctuating clutter's Gaussian Doppler "
                                      "spectrum.", unit="Hz", ge=0)
    echo_snr_db: float = param(-30.0, "Drone echo to noise, mean power over the flight.", unit="dB")
    echo_range_law: bool = param(True, "Scale every echo's amplitude along its path by 1 / (R_tx R_rx).")
    mover: str = param("car", "Second unwanted mover: none, car (10 m/s along a road 30 m south of the area, "
                       "ground level) or person (1.4 m/s, 25 m north).", choices=MOVERS)
    mover_snr_db: float = param(-20.0, "Mover echo to noise, mean over its passage.", unit="dB")
    mover_start_s: float = param(-1.0, "When the mover enters the scene (negative: at 35 % of the flight).",
                                 unit="s")
    oscillator_ppm: float = param(1.0, "Oscillator offsets are uniform in +- this, in parts per million of the "
                                  "carrier.", unit="ppm", ge=0)
    start_jitter_s: float = param(0.02, "Receivers start recording at uniform times in [0, this].", unit="s",
                                  ge=0)
    data_load: float = param(0.7, "Fraction of resource blocks carrying data in each subframe.", unit="1",
                             ge=0, le=1)
    adc_backoff_db: float = param(15.0, "Integer datatypes (ci16, ci8) only: rms of each channel below full scale.", unit="dB")
    chunk_s: float = param(0.1, "Generation chunk, bounding memory; a multiple of 0.5 ms.", unit="s", gt=0)
    truth_step_s: float = param(0.05, "Row spacing of truth.csv.", unit="s", gt=0)

    def __post_init__(self):
        check_params(self, "iq")
        slot = self.sample_rate_hz * SLOT_S
        if abs(slot - round(slot)) > 1e-6:
            raise ParamError("iq", "sample_rate_hz", "must be a multiple of 2 kHz (whole samples per 0.5 ms)")


# --------------------------------------------------------------------- source

def _zadoff_chu_pss(root=25):
    n = np.arange(62)
    m = np.where(n < 31, n, n + 1)
    return np.exp(-1j * np.pi * root * m * (m + 1) / 63)


class LteLikeSource:
    """An LTE-like OFDM downlink, synthesised at arbitrary sample instants.

    Resource grid per 0.5 ms slot of 7 symbols (normal cyclic prefix), ``n_sc``
    subcarriers at 15 kHz spacing around an empty DC subcarrier:

    - cell reference signals on symbols 0 and 4, every 6th subcarrier
      (staggered by 3), QPSK boosted by 3 dB, the same every 10 ms frame;
    - control region (the first 2 symbols of each 1 ms subframe): QPSK, full;
    - data: 16-QAM on a random ``data_load`` share of the 12-subcarrier
      resource blocks per subframe;
    - PSS (Zadoff-Chu, root 25) and an SSS-like +-1 sequence on symbols 6 and
      5 of slots 0 and 10, on the central 62 subcarriers, with the rest of the
      central 72 empty.

    The 1 ms subframe and 5 ms sync periodicities of the power envelope are
    what put the illuminator's ambiguity lines at multiples of 1 kHz and
    200 Hz into a zero-delay CAF.

    Parameters
    ----------
    sample_rate_hz, occupied_bandwidth_hz : float
    seed : int
        Seed of the random data; the grid of slot ``j`` depends only on
        ``(seed, j)``, so any chunking gives the same signal.
    data_load : float
    """

    def __init__(self, sample_rate_hz, occupied_bandwidth_hz, seed, data_load=0.7):
        self.fs = float(sample_rate_hz)
        slot = self.fs * SLOT_S
        if abs(slot - round(slot)) > 1e-6:
            raise ValueError(f"sample_rate_hz * 0.5 ms must be an integer, got {slot}")
        self.slot_samples = int(round(slot))
        occupied = min(occupied_bandwidth_hz, 0.96 * self.fs)
        half = int(occupied / SUBCARRIER_HZ) // 2
        if half < 1:
            raise ValueError("occupied bandwidth too small for one subcarrier pair")
        self.subcarrier = np.concatenate([np.arange(-half, 0), np.arange(1, half + 1)])
        self.n_sc = len(self.subcarrier)
        self.seed = int(seed)
        self.data_load = float(data_load)
        self._cache = {}
        self._fixed = self._fixed_signals()
        ratio = Fraction(SUBCARRIER_HZ / self.fs).limit_denominator(1 << 16)
        exact_ratio = abs(float(ratio) - SUBCARRIER_HZ / self.fs) <= 1e-15 * SUBCARRIER_HZ / self.fs
        if exact_ratio and ratio.denominator <= 8192:
            self._dft_len = ratio.denominator
            self._dft_bin = (ratio.numerator * self.subcarrier) % self._dft_len
            if len(np.unique(self._dft_bin)) < self.n_sc:   # two subcarriers on one bin: not a DFT
                self._dft_len = None
        else:
            self._dft_len = None
        self.gain = 1.0
        probe = self.synthesize(0, 20 * self.slot_samples, 0.0)
        self.gain = 1.0 / np.sqrt(np.mean(np.abs(probe) ** 2))

    def _fixed_signals(self):
        """CRS values per (slot in frame, symbol) and sync sequences."""
        rng = np.random.default_rng(2026)
        crs = (rng.choice([-1, 1], size=(20, 2, self.n_sc)) + 1j * rng.choice([-1, 1], size=(20, 2, self.n_sc)))
        centre = np.argsort(np.abs(self.subcarrier), kind="stable")
        c72 = np.sort(centre[:min(72, self.n_sc)])
        k62 = np.sort(centre[:min(62, self.n_sc)])
        pss = _zadoff_chu_pss()[(np.arange(len(k62)) + (62 - len(k62)) // 2)]
        sss = rng.choice([-1.0, 1.0], size=(2, len(k62)))
        return {"crs": crs, "c72": c72, "k62": k62, "pss": pss, "sss": sss}

    def _grid_block(self, block):
        """Resource grid of slots ``[block*200, (block+1)*200)``: (200, 7, n_sc)."""
        if block in self._cache:
            return self._cache[block]
        rng = np.random.default_rng([self.seed, int(block) + (1 << 40)])
        n, n_sc = _SLOTS_PER_BLOCK, self.n_sc
        qam = (rng.integers(0, 4, size=(n, SYMBOLS_PER_SLOT, n_sc)) * 2 - 3
               + 1j * (rng.integers(0, 4, size=(n, SYMBOLS_PER_SLOT, n_sc)) * 2 - 3)) / np.sqrt(10.0)
        n_rb = int(np.ceil(n_sc / 12))
        used = rng.random((n // 2, n_rb)) < self.data_load          # per subframe
        used = np.repeat(np.repeat(used, 2, axis=0), 12, axis=1)[:, :n_sc]
        grid = qam * used[:, None, :]
        slots = block * _SLOTS_PER_BLOCK + np.arange(n)
        in_frame = slots % 20
        even = (in_frame % 2) == 0
        ctrl = (rng.choice([-1, 1], size=(n, 2, n_sc)) + 1j * rng.choice([-1, 1], size=(n, 2, n_sc))) / np.sqrt(2)
        grid[even, :2, :] = ctrl[even]
        f = self._fixed
        idx = np.arange(n_sc)
        for j, (sym, shift) in enumerate(((0, 0), (4, 3))):
            pilots = (idx + shift) % 6 == 0
            grid[:, sym, pilots] = f["crs"][in_frame, j][:, pilots]   # |.|^2 = 2: +3 dB
        for which, slot_in_frame in enumerate((0, 10)):
            rows = in_frame == slot_in_frame
            for sym in (5, 6):
                g = grid[rows, sym]
                g[:, f["c72"]] = 0.0
                # Sync signals boosted by 3 dB (an operator setting): the 5 ms
                # power pattern, i.e. the 200 Hz lines, at any bandwidth.
                g[:, f["k62"]] = np.sqrt(2.0) * (f["pss"] if sym == 6 else f["sss"][which])
                grid[rows, sym] = g
        grid = grid.astype(np.complex64)
        if len(self._cache) > 3:
            self._cache.pop(next(iter(self._cache)))
        self._cache[block] = grid
        return grid

    def _grid(self, first_slot, n_slots):
        b0 = first_slot // _SLOTS_PER_BLOCK
        b1 = (first_slot + n_slots - 1) // _SLOTS_PER_BLOCK
        full = np.concatenate([self._grid_block(b) for b in range(b0, b1 + 1)], axis=0)
        off = first_slot - b0 * _SLOTS_PER_BLOCK
        return full[off:off + n_slots]

    def synthesize(self, m0: int, n: int, delay_s: float, exact: bool = False) -> np.ndarray:
        """Samples ``x(m / fs - delay_s)`` for ``m`` in ``[m0, m0 + n)``.

        Each sample is the exact sum of its OFDM symbol's subcarriers (the
        cyclic prefix is the same sum at negative times), so any delay,
        fractional or not, is exact.  ``m0 = 0`` is the start of slot 0.

        The samples of one symbol are equally spaced, ``v_0 + j/f_s``, so
        when ``15 kHz / f_s = p/N`` with a moderate ``N`` (3/500 at
        2.5 MS/s) the sum over subcarriers is an ``N``-point inverse FFT of
        the symbol's values times ``exp(j 2 pi k 15 kHz v_0)``, placed at
        bins ``p k mod N``: the same sum (to rounding) in a tenth of the
        operations.  ``exact=True`` evaluates every exponential directly
        (the reference, and the fallback when ``N`` is large).

        Returns
        -------
        ndarray of complex64, shape (n,)
            Unit mean power.
        """
        S = self.slot_samples
        p = np.arange(S)
        t_in = p / self.fs - delay_s
        shift = np.floor(t_in / SLOT_S).astype(int)                 # slot offset (usually 0 or -1)
        u = t_in - shift * SLOT_S
        sym = np.searchsorted(SYMBOL_START_S, u, side="right") - 1
        v = u - SYMBOL_START_S[sym] - _CP_S[sym]                     # time since the useful part began
        j0 = m0 // S
        j1 = -(-(m0 + n) // S)
        n_slots = j1 - j0
        lo = int(shift.min())
        grid = self._grid(j0 + lo, n_slots - lo + 1) if j0 + lo >= 0 else None
        if grid is None:  # before slot 0: the signal is silent
            pad = -(j0 + lo)
            g = self._grid(0, n_slots - lo + 1 - pad)
            grid = np.concatenate([np.zeros((pad,) + g.shape[1:], np.complex64), g])
        out = np.empty((n_slots, S), dtype=np.complex64)
        freq = 2j * np.pi * SUBCARRIER_HZ * self.subcarrier
        for sh in np.unique(shift):
            for s in range(SYMBOLS_PER_SLOT):
                sel = np.flatnonzero((shift == sh) & (sym == s))
                if sel.size == 0:
                    continue
                rows = grid[sh - lo: sh - lo + n_slots, s, :]                 # (n_slots, n_sc)
                if self._dft_len is None or exact:
                    basis = np.exp(np.outer(v[sel], freq)).astype(np.complex64)   # (n_g, n_sc)
                    out[:, sel] = rows @ basis.T
                else:
                    # v[sel] = v0 + j / fs, and 15 kHz / fs = p / N: subcarrier
                    # k at sample j turns by exp(j 2 pi (p k mod N) j / N), an
                    # N-point inverse DFT (periodic in j: the cyclic prefix).
                    N = self._dft_len
                    Y = np.zeros((n_slots, N), np.complex64)
                    Y[:, self._dft_bin] = rows * np.exp(freq * v[sel[0]]).astype(np.complex64)
                    y = np.fft.ifft(Y, axis=1)
                    out[:, sel] = y[:, (sel - sel[0]) % N] * np.float32(N)
        flat = out.reshape(-1)[m0 - j0 * S: m0 - j0 * S + n]
        return flat * np.complex64(self.gain)


# ------------------------------------------------------------------- movers

@dataclass(frozen=True)
class StraightPath:
    """A mover at constant velocity for ``length_s`` from ``t_enter_s``, standing still before and after.

    The path of the simulator's own second mover (``IqSimConfig.mover``):
    ``p(t) = start_m + clip(t - t_enter_s, 0, length_s) velocity_mps``; it
    is defined at every time (``duration_s`` is infinite).
    """

    start_m: tuple
    velocity_mps: tuple
    t_enter_s: float
    length_s: float
    duration_s: float = np.inf

    def position_at(self, t_s):
        """Position (..., 3) at times ``t_s``, m."""
        t = np.asarray(t_s, dtype=float)
        return np.asarray(self.start_m) + np.clip(t - self.t_enter_s, 0.0, self.length_s)[..., None] * \
            np.asarray(self.velocity_mps)


#: The simulator's own second movers: start (m), velocity (m/s) and time in view (s).
_MOVER_PATHS = {"car": ((-60.0, -30.0, 1.0), (10.0, 0.0, 0.0), 12.0),
                "person": ((-14.0, 25.0, 1.2), (1.4, 0.0, 0.0), 20.0)}


def _mover_path(kind: str, duration_s: float, t_enter_s: float = 0.0) -> StraightPath:
    if kind not in _MOVER_PATHS:
        raise ValueError(f"unknown mover {kind!r}; choose from {', '.join(MOVERS)}")
    start, vel, length = _MOVER_PATHS[kind]
    return StraightPath(start, vel, t_enter_s, min(length, duration_s))


def mover_trajectory(kind: str, duration_s: float):
    """Path of the second mover: ``(position_at(t) -> (..., 3), length_s)``
    in mover-local time (0 when it enters the scene)."""
    path = _mover_path(kind, duration_s)
    return path.position_at, path.length_s


def config_movers(flight, config: IqSimConfig, duration_s: float, n_receivers: int) -> list:
    """The movers of a capture without a scene: the drone, then ``config.mover`` unless none.

    The drone (``echo_snr_db`` at every receiver) is in view throughout (no
    fade); the car or person (``mover_snr_db``) enters at ``mover_start_s``
    (negative: at 35 % of the capture) and leaves ``min(length, duration_s)``
    later.
    """
    c = config
    drone = Mover("drone", flight, np.full(n_receivers, float(c.echo_snr_db)), -np.inf, np.inf)
    if c.mover == "none":
        return [drone]
    start = c.mover_start_s if c.mover_start_s >= 0 else 0.35 * duration_s
    path = _mover_path(c.mover, duration_s, start)
    kind = {"car": "car", "person": "walker"}[c.mover]
    return [drone, Mover(kind, path, np.full(n_receivers, float(c.mover_snr_db)), start, start + path.length_s)]


def scene_movers(movers, config: IqSimConfig, duration_s: float) -> list[Mover]:
    """A scene's movers (:func:`dtrack.sim.movers.make_scene`) at IQ level.

    The scene's SNRs are what a front end would measure; here only their
    differences to the drone's (``movers[0]``) at each receiver are kept,
    on top of the drone's per-sample ``echo_snr_db``:
    ``snr_m,i = echo_snr_db + scene_snr_m,i - scene_snr_0,i``.  A mover in
    view from the scene's start (or to its end) was in view before the
    recording began (or after it ends): no fade there.
    """
    drone_db = np.asarray(movers[0].snr_db, dtype=float)
    out = []
    for m in movers:
        start = -np.inf if m.t_start_s <= 0 else float(m.t_start_s)
        end = np.inf if m.t_end_s >= duration_s else float(m.t_end_s)
        snr = float(config.echo_snr_db) + np.asarray(m.snr_db, dtype=float) - drone_db
        out.append(replace(m, snr_db=snr, t_start_s=start, t_end_s=end))
    return out


@dataclass(frozen=True)
class IqScene:
    """A scene of :func:`dtrack.sim.movers.make_scene` to simulate at IQ level (site, movers, seed).

    ``write_iq_capture(out, IqScene("walker-car", 3), config)``; its length
    is ``config.duration_s`` (0: 25 s, the scenes' default).
    """

    scene: str
    seed: int
    layout: str = "paper"

    def build(self, config: IqSimConfig):
        """``(site, movers at IQ level, rng for everything drawn after, duration_s)``."""
        duration = float(config.duration_s) if config.duration_s > 0 else 25.0
        site, movers, rng = make_scene(self.scene, self.seed, layout=self.layout, duration_s=duration)
        return site, scene_movers(movers, config, duration), rng, duration


def _mover_info(m: Mover) -> dict:
    def finite(x):
        return float(x) if np.isfinite(x) else None
    return {"kind": m.kind, "snr_db": [float(v) for v in m.snr_db], "t_start_s": finite(m.t_start_s),
            "t_end_s": finite(m.t_end_s)}


def echo_tracks(movers, t_grid, tx_m, rx_m, range_law: bool):
    """Bistatic path length and amplitude of every mover's echo on a time grid.

    Parameters
    ----------
    movers : sequence of Mover
        ``snr_db`` per receiver, per sample, dB.
    t_grid : ndarray, shape (n,)
        Capture clock, s.
    tx_m, rx_m : ndarray, shape (n_rx, 3)
        Illuminator and receiver of each receiver, m.
    range_law : bool
        Scale the amplitude by ``1 / (R_tx R_rx)``, normalised to unit rms
        over the time in view (fade above one half).

    Returns
    -------
    list of (range_m, amplitude) arrays, each of shape (n_rx, n)
        ``R_m`` in m and ``a_m`` in sqrt(noise power) (module doc).
    """
    out = []
    for m in movers:
        pos = m.path.position_at(np.clip(t_grid, 0, m.path.duration_s))
        r = bistatic_range_m(pos[None], tx_m[:, None], rx_m[:, None])                    # (n_rx, n_grid)
        gate = _raised_ramp(t_grid, m.t_start_s, m.t_end_s)
        if range_law:
            law = 1.0 / (np.linalg.norm(pos[None] - tx_m[:, None], axis=-1)
                         * np.linalg.norm(pos[None] - rx_m[:, None], axis=-1))
            active = gate > 0.5
            norm = np.sqrt(np.mean(law[:, active] ** 2, axis=1, keepdims=True)) if active.any() else 1.0
            law = law / norm
        else:
            law = np.ones_like(r)
        out.append((r, _db(np.asarray(m.snr_db, dtype=float))[:, None] * law * gate))
    return out


def _raised_ramp(t, start, end, ramp_s=0.5):
    """Smooth 0 -> 1 -> 0 gate: the mover enters and leaves the beam."""
    up = np.clip((t - start) / ramp_s, 0.0, 1.0)
    down = np.clip((end - t) / ramp_s, 0.0, 1.0)
    return np.sin(0.5 * np.pi * np.minimum(up, down)) ** 2


def _gaussian_process(rng, n, rate_hz, sigma_hz):
    """Unit-power complex process with a Gaussian Doppler spectrum (std sigma_hz)."""
    w = rng.standard_normal(n) + 1j * rng.standard_normal(n)
    f = np.fft.fftfreq(n, 1.0 / rate_hz)
    g = np.fft.ifft(np.fft.fft(w) * np.exp(-0.25 * (f / sigma_hz) ** 2))
    return g / np.sqrt(np.mean(np.abs(g) ** 2))


# --------------------------------------------------------------- simulation

def _phasor(amplitude, phase_rad):
    """``amplitude * exp(j phase)`` as complex64; the float64 phase is reduced
    to [-pi, pi) first, so float32 loses nothing that matters (< 1e-6 rad)."""
    ph = (np.remainder(phase_rad + np.pi, 2 * np.pi) - np.pi).astype(np.float32)
    out = np.empty(ph.shape, np.complex64)
    amp = np.asarray(amplitude, np.float32)
    np.multiply(np.cos(ph), amp, out=out.real)
    np.multiply(np.sin(ph), amp, out=out.imag)
    return out


def _db(x):
    return 10.0 ** (x / 20.0)


def write_iq_capture(out_dir, scenario: Scenario | IqScene, config: IqSimConfig = IqSimConfig(), progress=False):
    """Simulate a scenario or a scene at IQ level and write its capture folder.

    Writes ``site.json``, one ``<receiver>.sigmf-meta/-data`` pair per
    receiver, ``truth.csv`` (the drone), ``truths.csv`` (every mover while
    in view) and ``sim.json`` (the drawn parameters and the movers, for
    evaluation).

    Parameters
    ----------
    out_dir : path-like
    scenario : Scenario or IqScene
        A :class:`Scenario` (one flight) with the movers of
        :func:`config_movers` (``config.mover``), or an :class:`IqScene`
        (the movers of a scene, :func:`scene_movers`; ``config.mover`` is
        then not used and recorded as none).
    config : IqSimConfig
    progress : bool

    Returns
    -------
    dict
        Facts of the capture (paths, duration, sample rate, offsets).
    """
    c = config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fs = float(c.sample_rate_hz)
    if isinstance(scenario, IqScene):
        c = replace(c, mover="none")             # the scene's movers, not the config's
        site, movers, rng, duration = scenario.build(c)
    else:
        site, flight, rng = scenario.build()
        duration = float(c.duration_s) if c.duration_s > 0 else flight.duration_s
        movers = config_movers(flight, c, duration, len(site.receivers))
    n_total = int(round(duration * fs))
    arrays = site.receiver_arrays()
    tx_m, rx_m, lam = arrays.illuminator_m, arrays.receiver_m, arrays.wavelength_m
    n_rx = len(site.receivers)

    # Everything random is drawn here, in a fixed order.
    source_seeds = {ill: int(rng.integers(0, 2**62)) for ill in site.illuminators}
    offsets = np.round(rng.uniform(0.0, c.start_jitter_s, n_rx) * fs).astype(int)
    offsets -= offsets.min()
    osc_hz = rng.uniform(-1, 1, n_rx) * c.oscillator_ppm * 1e-6 * np.array(
        [site.illuminator_of(r).carrier_hz for r in site.receivers])
    osc_phase = rng.uniform(0, 2 * np.pi, n_rx)
    kmax = int(c.clutter_max_delay_samples)
    clutter = []
    for i in range(n_rx):
        delays = np.sort(rng.choice(np.arange(1, kmax + 1), size=min(c.clutter_paths, kmax), replace=False))
        power = np.exp(-delays / 3.0)
        amp = np.sqrt(power / power.sum() * 10 ** (c.clutter_cnr_db / 10))
        amp = amp * np.exp(2j * np.pi * rng.random(len(delays)))
        clutter.append((delays, amp))
    fluct_on = c.fluct_cnr_db > -200
    fluct_rate = 100.0
    n_fl = int(np.ceil(duration * fluct_rate)) + 2
    fluct = [(_gaussian_process(rng, n_fl, fluct_rate, c.fluct_bandwidth_hz), int(rng.integers(1, 4)))
             for _ in range(n_rx)]
    leak_phase = np.exp(2j * np.pi * rng.random(n_rx))
    noise_seed = int(rng.integers(0, 2**62))

    sources = {ill: LteLikeSource(fs, c.occupied_bandwidth_hz, source_seeds[ill], c.data_load)
               for ill in site.illuminators}

    # Path lengths on a 0.1 ms grid (linear interpolation error < 1e-8 m).
    grid_dt = 1e-4
    t_grid = np.arange(0.0, duration + 2 * grid_dt, grid_dt)
    echoes = echo_tracks(movers, t_grid, tx_m, rx_m, c.echo_range_law)     # [(R_m, a_m)], (n_rx, n_grid)
    tau_direct = np.linalg.norm(tx_m - rx_m, axis=1) / C_MPS

    base_time = datetime(2026, 3, 14, 10, 0, 0, tzinfo=timezone.utc)
    writers = []
    for i, rx in enumerate(site.receivers):
        ill = site.illuminator_of(rx)
        rms_ref = np.sqrt(10 ** (c.ref_dnr_db / 10) + 1)
        rms_surv = np.sqrt(10 ** (c.leak_dnr_db / 10) + 10 ** (c.clutter_cnr_db / 10)
                           + (10 ** (c.fluct_cnr_db / 10) if fluct_on else 0) + 1)
        full = (127 if c.datatype == "ci8" else 32767) * _db(-c.adc_backoff_db)
        writers.append(RecordingWriter(out / rx.recording, c.datatype, fs, ill.carrier_hz,
                                       format_utc_datetime(base_time, offsets[i] / fs),
                                       scale=(full / rms_ref, full / rms_surv),
                                       description=f"dtrack IQ simulation, receiver {rx.id}"))

    chunk = max(int(round(c.chunk_s / SLOT_S)), 1) * sources[next(iter(sources))].slot_samples
    noise_rng = np.random.default_rng(noise_seed)
    a_ref, a_leak, a_fl = _db(c.ref_dnr_db), _db(c.leak_dnr_db), _db(c.fluct_cnr_db)
    starts = range(0, n_total, chunk)
    if progress:
        from tqdm import tqdm
        starts = tqdm(starts, desc="simulate", unit="chunk")
    for m0 in starts:
        for i, rx in enumerate(site.receivers):
            n_rec = n_total - offsets[i]
            k0 = m0                                  # receiver sample index
            n = min(chunk, n_rec - k0)
            if n <= 0:
                continue
            g0 = offsets[i] + k0                     # global sample index
            t = (g0 + np.arange(n)) / fs              # capture clock, s
            src = sources[rx.illuminator]
            xd = src.synthesize(g0 - kmax, n + kmax, tau_direct[i])
            direct = xd[kmax:]
            # complex64 throughout (numpy complex128 scalars would upcast
            # every product); phases are formed in float64 and reduced.
            surv = np.complex64(a_leak * leak_phase[i]) * direct
            for d, a in zip(*clutter[i]):
                surv += np.complex64(a) * xd[kmax - d: kmax - d + n]
            if fluct_on:
                proc, d = fluct[i]
                g = np.interp(t * fluct_rate, np.arange(n_fl), proc)      # complex, linear in re and im
                surv += (a_fl * g).astype(np.complex64) * xd[kmax - d: kmax - d + n]
            # Echoes: exact carrier phase per sample, envelope delay per chunk.
            for r_grid, a_grid in echoes:
                amp = np.interp(t, t_grid, a_grid[i])
                if amp.max() <= 0:
                    continue                          # not in view in this chunk
                r_t = np.interp(t, t_grid, r_grid[i])
                echo = src.synthesize(g0, n, float(r_t.mean() / C_MPS))
                surv += _phasor(amp, -2 * np.pi / lam[i] * r_t) * echo
            osc = _phasor(1.0, 2 * np.pi * osc_hz[i] * t + osc_phase[i])
            noise = noise_rng.standard_normal((4, n), dtype=np.float32) * np.float32(np.sqrt(0.5))
            ref = (np.float32(a_ref) * osc) * direct
            ref.real += noise[0]
            ref.imag += noise[1]
            surv *= osc
            surv.real += noise[2]
            surv.imag += noise[3]
            writers[i].write(ref, surv)
    clipped = {}
    for i, w in enumerate(writers):
        w.close()
        clipped[site.receivers[i].id] = w.clipped
    write_site(out / "site.json", site)
    from dtrack.io.tables import write_truth, write_truths
    write_truth(out / "truth.csv", truth_of(movers[0].path, c.truth_step_s, planar=False))
    write_truths(out / "truths.csv", truths_of(movers, c.truth_step_s, duration_s=duration))
    scene = isinstance(scenario, IqScene)
    legacy_mover = None if scene or c.mover == "none" else movers[1]
    info = {
        "case": str(out),
        "scenario": None if scene else asdict(scenario),
        "scene": asdict(scenario) if scene else None,
        "movers": [_mover_info(m) for m in movers],
        "config": asdict(c),
        "duration_s": duration,
        "sample_rate_hz": fs,
        "receivers": site.receiver_ids,
        "start_offsets_s": (offsets / fs).tolist(),
        "oscillator_offsets_hz": osc_hz.tolist(),
        "mover_start_s": legacy_mover.t_start_s if legacy_mover is not None else None,
        "clipped_samples": clipped,
    }
    write_text_atomic(out / "sim.json", json.dumps(info, indent=2) + "\n")
    return info


def read_sim_info(capture_dir):
    """The ``sim.json`` of a simulated capture, with its Scenario (or IqScene) and config rebuilt."""
    info = json.loads((Path(capture_dir) / "sim.json").read_text(encoding="utf-8"))
    where = IqScene(**info["scene"]) if info.get("scene") else Scenario(**info["scenario"])
    return info, where, IqSimConfig(**info["config"])


def mover_dopplers_hz(site, info, config: IqSimConfig, t_s, window_s):
    """Window-mean Doppler of the second mover (n_rx, n_t), NaN where absent."""
    if config.mover == "none":
        return np.full((len(site.receivers), len(t_s)), np.nan)
    arrays = site.receiver_arrays()
    tx, rx, lam = arrays.illuminator_m, arrays.receiver_m, arrays.wavelength_m
    pos, length = mover_trajectory(config.mover, info["duration_s"])
    start = info["mover_start_s"]
    t = np.asarray(t_s, dtype=float)
    r0 = bistatic_range_m(pos(t - window_s / 2 - start)[None], tx[:, None], rx[:, None])
    r1 = bistatic_range_m(pos(t + window_s / 2 - start)[None], tx[:, None], rx[:, None])
    f = -(r1 - r0) / (lam[:, None] * window_s)
    present = (t > start + 0.5) & (t < start + length - 0.5)
    return np.where(present[None], f, np.nan)
