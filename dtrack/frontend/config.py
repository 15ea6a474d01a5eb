"""Every parameter of the front end, declared once with its default, unit and range.

One frozen dataclass; :mod:`dtrack.config` maps it one to one onto a TOML
table ``[frontend]`` and onto ``--frontend-field-name`` flags.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from dtrack.config import ParamError, check_params, documented, param

TAPERS = ("hann", "rect")
CFAR_MODES = ("ca", "so")


@documented
@dataclass(frozen=True)
class FrontendConfig:
    """Parameters of the front end (capture -> Doppler measurements)."""

    window_s: float = param(0.5, "Coherent integration window of the CAF (Doppler resolution 1/T); a multiple "
                            "of hop_s and of block_s.", unit="s", gt=0)
    hop_s: float = param(0.05, "Spacing of the measurement instants; a multiple of block_s.", unit="s", gt=0)
    block_s: float = param(0.0005, "Sum-decimation block of the zero-delay products; the CAF spans "
                           "+-1/(2 block_s) Hz, and sample_rate * block_s must be an integer.", unit="s", gt=0)
    eca_taps: int = param(10, "Delayed reference copies (0 .. eca_taps-1 samples) in the canceller.",
                          unit="count", ge=1)
    doppler_columns: int = param(0, "Pairs of Doppler-shifted columns (+-k * spacing, k = 1..n) added to the "
                                 "canceller for fluctuating clutter (0 disables).", unit="count", ge=0)
    doppler_column_spacing_hz: float = param(1.0, "Doppler step of those columns.", unit="Hz", ge=0)
    doppler_column_taps: int = param(2, "Delays (0 .. n-1 samples) that get Doppler-shifted columns.",
                                     unit="count", ge=1)
    delay_search_samples: int = param(0, "The CAF is also formed at delays 1..n samples and the maximum taken "
                                      "per Doppler; below eca_taps.", unit="samples", ge=0)
    taper: str = param("hann", "Window over the integration time.", choices=TAPERS)
    zero_pad: int = param(4, "FFT length = next power of two >= zero_pad * blocks per window.", unit="1", ge=1)
    doppler_max_hz: float = param(150.0, "Targets are searched in [-doppler_max_hz, +doppler_max_hz]; below "
                                  "1/(2 block_s).", unit="Hz", gt=0)
    zero_doppler_exclusion_hz: float = param(2.0, "Detections with |f| below this are ignored (after the "
                                             "near-zero refinement): the canceller removes the zero-Doppler "
                                             "part of every echo, and below about 1/T nothing of a slow echo "
                                             "is left to measure.", unit="Hz", ge=0)
    near_zero_refine_hz: float = param(8.0, "Peaks below this |Doppler| are refined by a joint fit with a "
                                       "zero-Doppler component, since cancellation biases them (0 disables).",
                                       unit="Hz", ge=0)
    split_misfit: float = param(0.15, "A peak that one echo leaves this share of its energy unexplained, but "
                                "two echoes explain much better (split_gain), is split in two, as when a car "
                                "merges with the drone (0 disables).", unit="1", ge=0)
    split_gain: float = param(0.25, "A peak is split only when the two-echo misfit is below this times the "
                              "one-echo misfit.", unit="1", ge=0)
    split_power_cap: bool = param(True, "Neither echo of a split pair is reported stronger than the peak it "
                                  "splits (an ill-conditioned pair fit gives 40-45 dB echoes that cancel, which "
                                  "fooled merge_margin_db on V seed 88). False gives the SNRs before issue 16's "
                                  "fourth round (docs/frontend.md: it moves other crossings both ways); the "
                                  "rate bank needs it (its images otherwise split into echoes stronger than "
                                  "the true one).")
    cfar_gamma: float = param(12.0, "CFAR scale: detect where power > gamma * mean of the training cells.",
                              unit="1", gt=0)
    cfar_mode: str = param("so", "ca: cell averaging (the seed's eq. 4); so: smallest-of, so that a strong "
                           "echo on one side does not mask a weak one.", choices=CFAR_MODES)
    cfar_half_length_hz: float = param(16.0, "Training cells on each side of the cell under test (C).",
                                       unit="Hz", gt=0)
    cfar_guard_hz: float = param(4.0, "Guard cells on each side of the cell under test.", unit="Hz", ge=0)
    line_spacing_hz: float = param(200.0, "The illuminator's ambiguity lines sit at multiples of this (LTE: "
                                   "the 200 Hz sync period; 1 kHz subframe lines are multiples too); 0 "
                                   "disables.", unit="Hz", ge=0)
    line_width_hz: float = param(3.0, "Half width of an ambiguity line.", unit="Hz", gt=0)
    line_orders: int = param(5, "Lines and sidelobes are checked at +-1..n multiples.", unit="count", ge=0)
    line_sidelobe_margin_db: float = param(6.0, "A detection is a sidelobe of another when the power one line "
                                           "spacing away is this much stronger.", unit="dB")
    track_q_hz2_s3: float = param(30.0, "Process noise of the Doppler track (white-noise change of the Doppler "
                                  "rate).", unit="Hz^2/s^3", gt=0)
    meas_sigma_scale: float = param(1.5, "Measurement sigma = scale * sqrt(3) / (pi T sqrt(snr)), the "
                                    "Cramer-Rao bound of a tone inflated for the taper and the overlapping "
                                    "windows.", unit="1", gt=0)
    meas_sigma_floor_hz: float = param(0.05, "Lower bound of the measurement sigma.", unit="Hz", gt=0)
    gate_sigma: float = param(4.0, "Association gate, in innovation standard deviations.", unit="sigma", gt=0)
    gate_min_hz: float = param(2.0, "Smallest gate half width.", unit="Hz", ge=0)
    gate_max_hz: float = param(5.0, "Largest gate half width, however long the track coasted.", unit="Hz", gt=0)
    coast_max_s: float = param(1.5, "A track survives this long without an associated detection.", unit="s",
                               ge=0)
    reacquire_s: float = param(4.0, "For this long after a track is lost, a new one must start within "
                               "gate_max_hz + max_doppler_rate_hz_s / 2 * dt of its extrapolation.", unit="s",
                               ge=0)
    confirm_hits: int = param(4, "Consecutive consistent detections that confirm a new track.", unit="count",
                              ge=1)
    init_gate_hz: float = param(3.0, "Largest step between consecutive detections of a tentative track.",
                                unit="Hz", gt=0)
    max_doppler_rate_hz_s: float = param(40.0, "Largest Doppler rate of a drone; faster tentative tracks (a car "
                                         "passing close by) are not confirmed.", unit="Hz/s", gt=0)
    fill_max_gap_s: float = param(0.25, "Missed instants inside a track are filled from the smoother when the "
                                  "gap is at most this long.", unit="s", ge=0)
    workers: int = param(2, "Cores for the receivers: 1 processes them one after the other in this process; "
                         "more runs each receiver in a worker process (at most 2 * workers processes; BLAS pinned to "
                         "1 thread each).",
                         unit="count", ge=1)
    batch_hops: int = param(16, "Instants whose CAFs are computed together (one read, one lag-product pass, "
                            "one batched solve and FFT, one detection call): fewer calls per hop (16 against 4: "
                            "-20 % front-end CPU, docs/roofline.md); the online stream runs up to this many hops "
                            "behind the samples read (1: hop by hop, as the live session runs). Same numbers "
                            "either way.",
                            unit="count", ge=1)
    track_q_max_scale: float = param(100.0, "Largest factor the adaptive process noise applies to "
                                     "track_q_hz2_s3, set from an average of recent innovations (1 keeps it "
                                     "fixed), so the track follows a wobbling drone's Doppler.", unit="1", ge=1)
    track_q_adapt_s: float = param(0.25, "Time constant of the innovation average that sets that factor.",
                                   unit="s", gt=0)
    reacquire_coast_s: float = param(0.2, "After coasting this long, a track is handed to a confirmed-quality "
                                     "tentative within reach of its prediction (0 disables).", unit="s", ge=0)
    crossing_width: float = param(2.5, "Two echoes closer than this many 1/window_s in Doppler (plus half the "
                                  "other mover's Doppler smear over the window) are not resolved (Hann: about "
                                  "2.5/T): while another established mover is predicted this close to the track, "
                                  "the track's detections count as ambiguous (sigma at least crossing_width / "
                                  "(2 window_s), no process-noise adaptation) (0 disables).", unit="1/window_s",
                                  ge=0)
    merge_margin_db: float = param(3.0, "While another mover's echo is unresolved from the track's, the one peak "
                                   "it claims is taken by the track (as ambiguous) when the track's echo was this "
                                   "much stronger than the mover's (median SNRs of their last six detections); "
                                   "else the track coasts (kalman.DopplerTracker._merged_is_mine).", unit="dB")
    rate_bank_max_hz_s: float = param(0.0, "Rate-matched CAF: the block sums are also dechirped by "
                                      "exp(-j pi r t^2) for the Doppler rates r = +-step .. +-max, each with "
                                      "its CFAR, and per cell the strongest kept, so an echo whose Doppler "
                                      "changes over the window is detected and measured unsmeared "
                                      "(caf.dechirp_phases, detect.rate_matched_index; 0, the default, "
                                      "disables: with 40 its extra false alarms confirmed false tracks, "
                                      "docs/frontend.md).", unit="Hz/s", ge=0)
    rate_bank_step_hz_s: float = param(20.0, "Spacing of those rates: a rate half a step off its nearest "
                                       "loses at most the smear of step/2 over the window (0.4 dB at 10 Hz/s, "
                                       "Hann, 0.5 s).", unit="Hz/s", gt=0)
    window_mean_correction: bool = param(True, "Smoothed output: add T^2 f'' (1/12 - m2) / 2 (m2 the taper's "
                                         "second moment), turning the taper-weighted mean Doppler that a CAF "
                                         "peak measures into the window mean of the contract "
                                         "(kalman.window_mean_correction_hz).")

    def __post_init__(self):
        where = "frontend"
        check_params(self, where)
        ratio = self.hop_s / self.block_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ParamError(where, "hop_s", f"must be a multiple of block_s ({self.block_s} s)")
        ratio = self.window_s / self.block_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ParamError(where, "window_s", f"must be a multiple of block_s ({self.block_s} s)")
        ratio = self.window_s / self.hop_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ParamError(where, "window_s", f"must be a multiple of hop_s ({self.hop_s} s)")
        if self.window_s < self.hop_s:
            raise ParamError(where, "window_s", "must be at least hop_s")
        if self.delay_search_samples >= self.eca_taps:
            raise ParamError(where, "delay_search_samples", "must be below eca_taps")
        if self.doppler_columns and self.doppler_column_taps > self.eca_taps:
            raise ParamError(where, "doppler_column_taps", "must not exceed eca_taps")
        if self.doppler_max_hz >= 0.5 / self.block_s:
            raise ParamError(where, "doppler_max_hz", f"must be below 1/(2 block_s) = {0.5 / self.block_s} Hz")

    @property
    def crossing_hz(self) -> float:
        """Doppler separation below which two echoes are not resolved (``crossing_width / window_s``)."""
        return self.crossing_width / self.window_s

    @property
    def blocks_per_hop(self) -> int:
        return int(round(self.hop_s / self.block_s))

    @property
    def blocks_per_window(self) -> int:
        return int(round(self.window_s / self.block_s))

    @classmethod
    def field_names(cls):
        return [f.name for f in fields(cls)]
