"""Tuning parameters of the back end, one declared field each.

The fields map one to one onto a ``[backend]`` TOML table and onto
``--field-name`` flags of ``dtrack track`` (:mod:`dtrack.config`); each
field's help, unit and range are declared once, in its metadata.
"""

from __future__ import annotations

from dataclasses import dataclass

from dtrack.config import ParamError, check_params, documented, param

#: The robust losses the factors implement (``factors.bistatic_doppler.ROBUST_LOSSES``,
#: which a test pins to this): named here so that reading the configuration does
#: not import GTSAM (``--dopplers-only`` never builds a factor).
ROBUST_LOSSES = ("none", "huber", "cauchy")

MODES = ("online", "batch")
NOISE_MODELS = ("independent", "overlap", "estimated")

#: Cost unit of the hypothesis thresholds: half a chi-square (a cost
#: difference d is a likelihood ratio of e^d).
_COST = "cost (half chi-square)"


@documented
@dataclass(frozen=True)
class BackendConfig:
    """Parameters of the tracker (Dopplers in, a track out)."""

    mode: str = param("online", "online: a causal fixed-lag smoother, then the full smoothed track; batch: one "
                      "Levenberg-Marquardt solve of the whole graph.", choices=MODES)
    noise_hz: float | None = param(None, "Standard deviation of one Doppler's error; auto (not given): 1.0 Hz "
                                   "for Doppler cases, capture_noise_hz for captures; a value given wins "
                                   "everywhere (dtrack.backend.noise.resolve_noise).", unit="Hz", gt=0)
    noise_model: str | None = param(None, "independent: each Doppler's error is independent with noise_hz; "
                                    "overlap: windows overlapping window_s / hop times share their noise, so "
                                    "each Doppler counts as that fraction of an independent one; estimated: "
                                    "that fraction (the effective sample count) estimated per receiver from "
                                    "the residuals' autocorrelation; auto (not given): estimated when the "
                                    "noise is estimated, else independent for Doppler cases and "
                                    "capture_noise_model for captures.", choices=NOISE_MODELS)
    capture_noise_hz: float = param(0.2, "Doppler noise used when noise_hz is auto and the Dopplers come from "
                                    "dtrack's own front end (a capture); its smoothed Dopplers' RMSE at the IQ "
                                    "simulator's defaults is 0.15-0.37 Hz (bench/bench_frontend.py).",
                                    unit="Hz", gt=0)
    capture_noise_model: str = param("overlap", "noise_model used when it is auto, for a capture: overlap, since the front "
                                     "end's windows overlap and its Kalman smoothing correlates the errors "
                                     "further.", choices=NOISE_MODELS)
    accel_psd_m2ps3: float = param(1.0, "Motion intensity q: spectral density of the white-noise acceleration "
                                   "per axis; the starting value when estimate_motion is on.", unit="m^2/s^3", gt=0)
    vertical_speed_std_mps: float = param(0.5, "2-D tracking at the site's known altitude: standard deviation of "
                                          "the target's vertical velocity, a zero-mean Gauss-Markov process the "
                                          "tracker does not estimate; each Doppler's factor carries the error it "
                                          "causes through the receiver's vertical sensitivity (its overlap in "
                                          "time counted, dtrack.backend.models.VerticalMotion).  The default is "
                                          "a multirotor holding its altitude (0.4-0.7 m/s rms in the simulator's "
                                          "real-dynamics flights); the starting value when estimate_vertical is "
                                          "on; 0: none.", unit="m/s", ge=0)
    vertical_tau_s: float = param(1.0, "Correlation time of that vertical velocity (a multirotor's altitude "
                                  "loop and wobble: periods of 0.5-2 s).", unit="s", gt=0)
    estimate_vertical: bool = param(True, "Estimate vertical_speed_std_mps from the residuals (a variance "
                                    "component beside each receiver's noise, dtrack.backend.calibration): "
                                    "online on the start-up's Dopplers, then on the whole segment in the "
                                    "final smoothing and in batch.")
    vertical_consider: bool = param(False, "2-D at the known altitude: the smoothed track's covariance and "
                                    "hpl_m also hold the error that the vertical motion (vertical_speed_std_mps, "
                                    "vertical_tau_s, or the estimate where larger) causes through the Dopplers' "
                                    "vertical sensitivities, a consider covariance (docs/backend.md, The vertical "
                                    "motion in the covariance): the track takes up "
                                    "a slow vertical velocity as a bias that neither the solver's covariance nor "
                                    "the residuals show.  Off (the default): the solver's covariance alone; on, a level "
                                    "flight's covariance is widened as much (median hpl_m 0.9 -> 14 m on ideal scenes) "
                                    "and a 30-minute flight's final smoothing needs about 230 MB more.")
    vertical_online: bool = param(False, "Also give the causal (fixed-lag) track's factors the vertical motion "
                                  "(its sigma estimated on the start-up's Dopplers when estimate_vertical is "
                                  "on); off: the causal track weighs the Dopplers by their noise alone and the "
                                  "final smoothing, like batch, models the vertical motion.  Off by default: "
                                  "on the scenes bench it made the causal covariance less honest on "
                                  "real-dynamics flights (docs/backend.md, vertical motion).")
    estimate_noise: bool | None = param(None, "Estimate each receiver's Doppler noise from the residuals "
                                        "(variance components with their degrees of freedom) and, under "
                                        "noise_model estimated, the correlation of consecutive Dopplers; "
                                        "auto (not given): on when noise_hz is auto "
                                        "(dtrack.backend.calibration).")
    estimate_motion: bool = param(True, "Estimate the motion intensity q of the flight from the smoothed "
                                  "track's process residuals (restricted maximum likelihood); off: "
                                  "accel_psd_m2ps3 as given (dtrack.backend.calibration).")
    window_s: float = param(0.5, "CAF integration window of the Dopplers; each factor links the states at the "
                            "window's two ends (0: instantaneous Dopplers).", unit="s", ge=0)
    robust: str = param("huber", "Robust loss on the Doppler factors.", choices=ROBUST_LOSSES)
    robust_k: float = param(1.345, "Threshold of the robust loss.", unit="sigma", gt=0)
    reject_sigma: float = param(4.0, "After the robust solve, Dopplers whose residual exceeds this many noise "
                                "sigmas are dropped as gross outliers and the track re-solved on the rest "
                                "(0 disables); applies to batch and to the final smoothed track.",
                                unit="sigma", ge=0)
    step_s: float | None = param(None, "Spacing of the state grid; auto (not given): the data's own spacing, the "
                                 "most common difference of the instants once stamps within 1 ms are one instant "
                                 "(so jitter between receivers does not matter), kept within 1 ms to 1 s "
                                 "(dtrack.backend.models.infer_step_s).", unit="s", ge=0.001, le=10.0)
    max_gap_s: float = param(5.0, "A gap in the Dopplers (no receiver) longer than this ends a track segment: "
                             "the next Dopplers start a new one (its own start-up), with no states in "
                             "between, so a stray row or an hour-long gap costs nothing.", unit="s", gt=0)
    max_speed_mps: float = param(150.0, "A receiver whose Dopplers would need a target faster than this (|f| "
                                 "lambda / 2) is left out with its reason (a carrier or a Doppler in the wrong "
                                 "unit).", unit="m/s", gt=0)
    lag_s: float = param(1.0, "Lag of the online fixed-lag smoother.", unit="s", gt=0)
    relinearize_threshold: float = param(0.03, "Online: iSAM2 relinearises a variable when its update exceeds "
                                         "this; higher is faster per step, lower follows the nonlinearity "
                                         "more closely.", unit="m, m/s", gt=0)
    startup_s: float = param(4.0, "Online start-up: Dopplers buffered for the initialiser before the first "
                             "causal estimate.", unit="s", ge=0)
    init_grid_m: float = param(2.0, "Spacing of the initialiser's grid of candidate start positions.",
                               unit="m", gt=0)
    init_margin_m: float = param(20.0, "Margin added around the receivers' bounding box for the initialiser's "
                                 "region.", unit="m", ge=0)
    region_wall_m: float = param(1.0, "Soft wall of the region prior that ranks local minima: a minimum whose "
                                 "track leaves the initialiser's region by e pays (e/wall)^2 / 2.",
                                 unit="m", gt=0)
    init_keep: int = param(6, "Candidates the initialiser refines.", unit="count", ge=1)
    init_horizon_s: float = param(6.0, "Data the initialiser scores candidates on (batch mode).", unit="s", gt=0)
    hypothesis_delta: float = param(15.0, "Online start-up: other local minima whose cost is within this of "
                                    "the best stay alive as hypotheses.", unit=_COST, ge=0)
    recheck_s: float = param(0.25, "Online: while several hypotheses live, each is re-solved on all data this "
                             "often; the lowest cost drives the smoother.", unit="s", gt=0)
    recheck_until_s: float = param(60.0, "Online: hypotheses stop being re-checked this long after the "
                                   "start-up.", unit="s", ge=0)
    reinit_factor: float = param(1.5, "Online: the global initialiser runs again, its minima joining the "
                                 "hypotheses, whenever the data span reaches startup_s times a power of this "
                                 "factor, until recheck_until_s (<= 1 disables).", unit="1")
    max_iterations: int = param(50, "Levenberg-Marquardt iteration limit.", unit="count", ge=1)
    background_units: int = param(1000, "Online: work budget per step of the re-checks, re-initialisations "
                                  "and re-seeds, which run in slices beside the emitting path and are "
                                  "adopted at the step they finish; counted in work units (one state of "
                                  "one Levenberg-Marquardt pass, dtrack.backend.slices), never in time, "
                                  "so the track is the same on any machine; 0: each runs to its end in the "
                                  "step that starts it (unbounded steps).", unit="units", ge=0)
    startup_slice_s: float = param(0.005, "Online: wall time a push spends, about, on a start-up solved in "
                                   "slices (background_units > 0) and then on the batches that waited for "
                                   "it; time decides only when they are stepped, never what the track is.",
                                   unit="s", gt=0)
    reseed_span_s: float = param(2.0, "Online: a re-seed (switch to another hypothesis) rebuilds the "
                                 "smoother on the last this many seconds, the history before summarised "
                                 "as the prior of its first state (its marginal covariance), so a re-seed "
                                 "costs the same at any point of the flight.", unit="s", gt=0)
    chi2_confidence: float = param(0.999, "Confidence of the chi-square test of the final cost.", unit="1",
                                   gt=0, lt=1)
    min_trust_span_s: float = param(10.0, "Multi-target: a target's track over fewer seconds of data is not "
                                    "trustworthy (why: too short a track): early in a flight a mirror "
                                    "trajectory explains the Dopplers nearly as well, and the covariance does "
                                    "not show it (README, capture length: 33-80 % right below 10 s).",
                                    unit="s", ge=0)
    ambiguity_search_span_s: float = param(10.0, "A track segment over fewer seconds of data gets a global "
                                           "search of all its data for other trajectories (the initialiser on "
                                           "every Doppler, each minimum solved on the final problem); one that "
                                           "explains the data within ln(1/risk) makes the track untrustworthy "
                                           "(why: unresolved ambiguity), and a segment that is not searched "
                                           "(3-D, free clock offsets) is untrustworthy as too short a "
                                           "capture (early in a flight a mirror trajectory explains the "
                                           "Dopplers nearly as well, and the covariance does not show it).",
                                           unit="s", ge=0)
    max_rejected_fraction: float = param(0.1, "A track for which more than this share of the Dopplers was "
                                         "rejected as gross outliers is not trustworthy (a receiver following "
                                         "another echo, a wrong noise level).", unit="1", ge=0, le=1)
    integrity_window_s: float = param(4.0, "Integrity: the emitted covariance of the causal track and the "
                                      "protection level of both tracks are scaled by the variance factor "
                                      "(long-run variance of the normalised residuals, at least 1) of the "
                                      "Dopplers of this window (causal: the last seconds; smoothed: centred), so "
                                      "a misfit track does not keep a small covariance "
                                      "(dtrack.backend.integrity).",
                                      unit="s", gt=0)
    integrity_block_s: float = param(1.0, "Integrity: the residuals of each receiver in that window are summed "
                                     "in blocks of this length, so errors correlated over up to a block (a "
                                     "multirotor's vertical wobble, a wrong minimum) count as the smoother sees "
                                     "them: the factor is the long-run variance (batch means), not the mean "
                                     "square; at least twice window_s, so the windows' overlap stays inside a "
                                     "block (dtrack.backend.integrity).", unit="s", gt=0)
    consistency_check_s: float = param(2.0, "Online integrity: this often, the last consistency_window_s of "
                                       "Dopplers are re-solved from scratch (Levenberg-Marquardt, re-linearised "
                                       "everywhere, data up to the instant only) and the emitted covariance is "
                                       "widened until it holds that solve's covariance and its distance from the "
                                       "fixed-lag smoother's estimate (the smoother's frozen linearisation "
                                       "understates it); the estimates are unchanged; 0 disables "
                                       "(dtrack.backend.online).", unit="s", ge=0)
    consistency_window_s: float = param(10.0, "Online integrity: seconds of Dopplers each consistency re-solve "
                                        "covers (a weak seed prior on its first state, so its covariance is "
                                        "never smaller than the whole history's would be).", unit="s", gt=0)
    consistency_units: int = param(400, "Online integrity: work budget per step of the consistency re-solves, "
                                   "beside background_units (work units, dtrack.backend.slices).",
                                   unit="units", ge=1)
    consistency_lambda0: float = param(1e-8, "Online integrity: the consistency re-solve's first "
                                       "Levenberg-Marquardt damping. It starts from the smoother's estimates "
                                       "of the same Dopplers, near the minimum, where a larger damping only "
                                       "holds the first Gauss-Newton steps back (2-minute curve flight, 58 "
                                       "re-solves: 611 iterations at 1e-4, 497 at 1e-8, positions 0.9 mm "
                                       "apart at most); a step that does not descend raises it "
                                       "(dtrack.backend.online).", unit="1", gt=0)
    switch_margin: float = param(0.25, "Online: a start-up hypothesis replaces the active one only when its "
                                 "cost is lower by more than this, so near-ties do not flip-flop "
                                 "(docs/backend.md has the runs that set it).", unit=_COST, ge=0)
    seed_prior_position_std_m: float = param(10.0, "Standard deviation of the weak position prior that seeds "
                                             "the online smoother on its first state; weak next to what a "
                                             "start-up of Dopplers gives, so it does not shape the estimates.",
                                             unit="m", gt=0)
    seed_prior_velocity_std_mps: float = param(10.0, "Standard deviation of the weak velocity prior that seeds "
                                               "the online smoother on its first state.", unit="m/s", gt=0)
    score_clip: float = param(25.0, "Squared residual at which one instant's initialiser score is clipped, so "
                              "a gross outlier cannot dominate a candidate's score.", unit="sigma^2", gt=0)
    ground_wall_m: float = param(1.0, "3-D: stiffness of the ground (z = 0); a candidate below it by depth "
                                 "pays (depth / wall)^2 / 2 in the ranking and in the grid score.",
                                 unit="m", gt=0)
    climb_prior_mps: float = param(1.0, "3-D: standard deviation of the weak zero-mean prior on the vertical "
                                   "velocity when dead-reckoning candidate starts (four Dopplers pin the climb "
                                   "rate down poorly); used only to generate starts, never in a solve.",
                                   unit="m/s", gt=0)
    minimum_separation_m: float = param(1.0, "Two refined solutions whose positions differ by less than this "
                                        "everywhere are the same local minimum.", unit="m", gt=0)
    init_start_separation: float = param(2.5, "Candidate starts the initialiser refines are at least this many "
                                         "init_grid_m apart.", unit="grid spacings", ge=0)
    estimate_clock_offsets: bool = param(False, "Estimate each receiver's clock offset (the first receiver in "
                                         "site.json is the reference) jointly with the track, after a coarse "
                                         "scan; reported as clock_offsets_s in summary.json, or as unobservable. "
                                         "Off by default: dopplers.csv stamps are on the truth's clock by the "
                                         "contract, and the offsets cost observability on short flights "
                                         "(docs/backend.md, clock offsets).")
    clock_prior_std_s: float = param(1.0, "Standard deviation of the weak zero-mean prior on each estimated "
                                     "clock offset.", unit="s", gt=0)
    clock_search_s: float = param(1.0, "Coarse scan of each clock offset over +-this before the joint solve "
                                  "(0: no scan, the joint solve starts from zero).", unit="s", ge=0)
    clock_search_step_s: float = param(0.01, "Spacing of the coarse clock scan.", unit="s", gt=0)
    clock_max_sigma_s: float = param(0.01 / 3, "An estimated clock offset whose standard deviation exceeds "
                                     "this is reported as unobservable (not as a value); a third of 10 ms, so "
                                     "an offset reported lies within 10 ms at 3 sigma.", unit="s", gt=0)
    continuation_growth: float = param(1.5, "3-D continuation: the solved span grows by this factor per "
                                       "stage.", unit="1", gt=1)
    altitude_search_m: float = param(4.0, "3-D batch: spacing of the height levels from which the best "
                                     "track is solved again, flown level, to find the minima stacked in height "
                                     "(0: no altitude search).", unit="m", ge=0)

    def __post_init__(self):
        check_params(self, "backend")
        if self.noise_hz is not None and not (self.noise_hz > 0 and self.noise_hz < float("inf")):
            raise ParamError("backend", "noise_hz", f"expected a finite number > 0, got {self.noise_hz}")
        if self.noise_model is not None and self.noise_model not in NOISE_MODELS:
            raise ParamError("backend", "noise_model",
                             f"expected one of {', '.join(NOISE_MODELS)}, got {self.noise_model!r}")

    def validate(self, path="config") -> "BackendConfig":
        """Return self: every check runs when the object is built (kept for callers)."""
        return self
