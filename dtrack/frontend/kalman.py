r"""Doppler track of one receiver: gated association, Kalman filter, RTS smoother.

State ``x = [f, fdot]`` (Hz, Hz/s) with a white-noise Doppler-rate model

.. math::

    F = \begin{bmatrix} 1 & \Delta t \\ 0 & 1 \end{bmatrix}, \qquad
    Q = q \begin{bmatrix} \Delta t^3/3 & \Delta t^2/2 \\ \Delta t^2/2 & \Delta t \end{bmatrix}

and measurements ``z = f + v``, ``v ~ N(0, sigma^2)`` with ``sigma`` from the
detection's SNR (:func:`measurement_sigma_hz`).

:class:`DopplerTracker` is causal: at each instant it predicts, gates and
associates the *nearest* candidate (not the strongest: a stronger second
mover crossing the drone's Doppler must not capture the track), coasts
through misses and drops the track after ``coast_max_s``.  A new track needs
``confirm_hits`` consecutive detections, each within ``init_gate_hz`` of the
previous one's extrapolation, with a Doppler rate a drone can have.

Real flights (wobble, gusts: :mod:`dtrack.sim.dynamics`) move the Doppler by
several hertz within a second, far faster than a fixed ``q`` that smooths a
steady leg well allows.  The process noise is therefore *adaptive*
(:class:`AdaptiveRateNoise`): ``q`` is scaled by an exponential average of
the normalised innovation squared ``nu^2 / S`` (time constant
``track_q_adapt_s``, scale 1 to ``track_q_max_scale``), so the filter and the
gate open up while the Doppler wiggles and close again on a steady leg; the
smoother (:func:`adaptive_q_hz2_s3`) uses the same law.  And a track that has
coasted for ``reacquire_coast_s`` is handed to a confirmed-quality tentative
(``confirm_hits`` consistent detections, not another mover) within reach of
its prediction, instead of coasting on a stale Doppler rate until it is
dropped.

Other movers: candidates not taken by the track are followed as tentatives
all the time (an established one claims the candidate nearest the line
fitted to its last six detections, :meth:`_Tentative.predict_fitted`).  One that was seen while the track was being updated
(``concurrent``) is a different object: it may neither be associated with the
track nor confirmed as a new one, so a stronger mover that crosses the
drone's Doppler, or stays while the drone hides near zero Doppler, does not
take the track over.  For ``reacquire_s`` after a loss, and when a
coasting track is handed over, a new track must come from a tentative whose
*first* detection lies within the drone's reach of the last state a track
took after its confirmation (:meth:`DopplerTracker.reach_hz`, the anchor); a
peak within the main lobe of a claimed one counts as beginning where that
tentative began, and another mover whose echo vanished is remembered for
``coast_max_s``, so an echo back on its fitted line continues it.

Crossings: while another established mover is predicted (on the line fitted
to its last detections) within ``crossing_hz + |fdot| T / 2`` of the track
(unresolved: the mover's main lobe, widened by its Doppler smear over the
window), a detection the track takes may be a merged peak or one pulled by
the stronger echo: it is *ambiguous*, its sigma raised to at least
``crossing_hz / 2`` (:func:`ambiguous_sigma_hz`) and it does not adapt the
process noise, so it cannot bend the track's Doppler rate toward the other
mover's; the smoother treats it the same way.  A peak such a mover claims is
the track's (taken as ambiguous) when the track took its own echo at the last
instant and that echo was ``merge_margin_db`` stronger
(:meth:`DopplerTracker._merged_is_mine`: two unresolved tones give one peak
nearer the stronger one); else the track coasts through the crossing.  Its
filtered state is the online output; :func:`rts_smooth` gives the batch
(smoothed) output over each track's span.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dtrack.motion import white_noise_acceleration_covariance


class AdaptiveRateNoise:
    """Process-noise scale from the recent normalised innovations.

    ``m <- (1 - a) m + a nu^2/S`` per associated detection, ``a = hop /
    adapt_s``; :meth:`scale` is ``m`` clipped to ``[1, max_scale]``.
    """

    def __init__(self, hop_s, adapt_s, max_scale):
        self.a = min(1.0, hop_s / adapt_s) if adapt_s > 0 else 1.0
        self.max_scale = max(1.0, max_scale)
        self.m = 1.0

    def scale(self) -> float:
        return min(max(self.m, 1.0), self.max_scale)

    def update(self, nis: float):
        self.m = (1.0 - self.a) * self.m + self.a * min(float(nis), 4.0 * self.max_scale)


def adaptive_q_hz2_s3(t_s, z_hz, sigma_hz, config, x0, P0, ambiguous=None):
    """Per-instant process noise ``q`` (n,) of the adaptive forward filter on
    ``z_hz`` (NaN: miss), the law of :class:`DopplerTracker`; ``q[k]`` drives
    the transition into instant ``k``.  ``ambiguous`` (n,) bool: detections
    that do not adapt the noise (taken during a crossing).  For
    :func:`rts_smooth`."""
    c = config
    noise = AdaptiveRateNoise(c.hop_s, c.track_q_adapt_s, c.track_q_max_scale)
    n = len(t_s)
    q = np.full(n, float(c.track_q_hz2_s3))
    x, P = np.asarray(x0, float), np.asarray(P0, float)
    for k in range(n):
        if k:
            q[k] = c.track_q_hz2_s3 * noise.scale()
            F, Q = transition(t_s[k] - t_s[k - 1], q[k])
            x, P = F @ x, F @ P @ F.T + Q
        if np.isfinite(z_hz[k]):
            S = P[0, 0] + sigma_hz[k] ** 2
            nu = z_hz[k] - x[0]
            if ambiguous is None or not ambiguous[k]:
                noise.update(nu * nu / S)
            K = P[:, 0] / S
            x = x + K * nu
            P = P - np.outer(K, P[0])
    return q


def taper_second_moment(weights):
    """``int w t^2 / int w`` of a taper over a unit window (t in [-1/2, 1/2])."""
    w = np.asarray(weights, dtype=float)
    t = (np.arange(len(w)) + 0.5) / len(w) - 0.5
    return float(np.sum(w * t * t) / np.sum(w))


def window_mean_correction_hz(fdot_hz_s, t_s, window_s, weights):
    r"""What to add to a tapered CAF's Doppler to get the window mean.

    The peak of a tapered window measures the taper-weighted mean of the
    instantaneous Doppler, the contract (and the back end) the plain mean
    over the window.  For ``f(t) = f_0 + f_1 t + f_2 t^2 / 2`` they differ by

    .. math::  \bar f - \bar f_w = \tfrac{1}{2} f_2 T^2 (1/12 - m_2(w)),

    ``m_2`` the taper's second moment (Hann: ``1/12 - 1/(2 pi^2)``, so
    ``0.0253 T^2 f_2``; exact for a sinusoidal wiggle to 1 % at a 1.2 s
    period and 0.5 s window).  ``f_2`` is taken from the smoothed Doppler
    rate ``fdot_hz_s`` on the instants ``t_s``.
    """
    fdot = np.asarray(fdot_hz_s, dtype=float)
    if len(fdot) < 3:
        return np.zeros(len(fdot))
    f2 = np.gradient(fdot, np.asarray(t_s, dtype=float))
    return 0.5 * f2 * window_s ** 2 * (1.0 / 12.0 - taper_second_moment(weights))


def transition(dt_s, q_hz2_s3):
    """``F`` and ``Q`` of the white-noise Doppler-rate model over ``dt_s``."""
    F = np.array([[1.0, dt_s], [0.0, 1.0]])
    Q = white_noise_acceleration_covariance(dt_s, q_hz2_s3)
    return F, Q


def measurement_sigma_hz(snr_db, window_s, scale=1.5, floor_hz=0.05):
    """Doppler sigma of one CAF peak: ``scale * sqrt(3) / (pi T sqrt(snr))``.

    The Cramer-Rao bound of a tone's frequency over ``T`` at integrated SNR
    ``snr``; ``scale`` inflates it for the taper and interpolation.
    """
    snr = 10.0 ** (np.asarray(snr_db, dtype=float) / 10.0)
    return np.maximum(scale * np.sqrt(3.0) / (np.pi * window_s * np.sqrt(np.maximum(snr, 1e-3))), floor_hz)


def ambiguous_sigma_hz(sigma_hz, config):
    """Sigma of a detection taken while two echoes are unresolved: at least
    half the crossing width (``crossing_hz / 2``), since a merged peak lies
    anywhere between the two echoes."""
    return np.maximum(sigma_hz, 0.5 * config.crossing_hz)


def kalman_filter(t_s, z_hz, sigma_hz, q_hz2_s3, x0, P0):
    """Forward pass over instants ``t_s``; NaN in ``z_hz`` is a miss.

    ``q_hz2_s3`` is a scalar or per instant (``q[k]`` into instant ``k``).

    Returns
    -------
    x_pred, P_pred, x_filt, P_filt : ndarrays, shapes (n, 2) and (n, 2, 2)
        Predicted and filtered state at each instant (the first prediction is
        ``x0, P0``).
    """
    n = len(t_s)
    xp, Pp = np.zeros((n, 2)), np.zeros((n, 2, 2))
    xf, Pf = np.zeros((n, 2)), np.zeros((n, 2, 2))
    x, P = np.asarray(x0, float), np.asarray(P0, float)
    H = np.array([1.0, 0.0])
    q = np.broadcast_to(np.asarray(q_hz2_s3, dtype=float), (n,))
    for k in range(n):
        if k:
            F, Q = transition(t_s[k] - t_s[k - 1], q[k])
            x, P = F @ x, F @ P @ F.T + Q
        xp[k], Pp[k] = x, P
        if np.isfinite(z_hz[k]):
            S = P[0, 0] + sigma_hz[k] ** 2
            K = P[:, 0] / S
            x = x + K * (z_hz[k] - x[0])
            P = P - np.outer(K, H @ P)
        xf[k], Pf[k] = x, P
    return xp, Pp, xf, Pf


def rts_smooth(t_s, z_hz, sigma_hz, q_hz2_s3, x0, P0):
    """Rauch-Tung-Striebel smoother: ``(x_smooth (n, 2), P_smooth (n, 2, 2))``
    (``q_hz2_s3`` scalar or per instant, as :func:`kalman_filter`)."""
    xp, Pp, xf, Pf = kalman_filter(t_s, z_hz, sigma_hz, q_hz2_s3, x0, P0)
    n = len(t_s)
    xs, Ps = xf.copy(), Pf.copy()
    for k in range(n - 2, -1, -1):
        F, _ = transition(t_s[k + 1] - t_s[k], 0.0)
        G = Pf[k] @ F.T @ np.linalg.inv(Pp[k + 1])
        xs[k] = xf[k] + G @ (xs[k + 1] - xp[k + 1])
        Ps[k] = Pf[k] + G @ (Ps[k + 1] - Pp[k + 1]) @ G.T
    return xs, Ps


@dataclass
class _Tentative:
    t_s: list = field(default_factory=list)
    f_hz: list = field(default_factory=list)
    snr_db: list = field(default_factory=list)
    concurrent: int = 0     # instants it was seen while the track was updated
    #: its first detection (t_s, f_hz), kept when the history is trimmed
    first: tuple = ()

    def __post_init__(self):
        if not self.first and self.t_s:
            self.first = (self.t_s[0], self.f_hz[0])

    def rate(self):
        """Doppler rate over the last few detections, Hz/s."""
        if len(self.t_s) < 2:
            return 0.0
        return float(np.polyfit(self.t_s[-6:], self.f_hz[-6:], 1)[0])

    def predict(self, t):
        if len(self.t_s) < 2:
            return self.f_hz[-1], 0.0
        rate = (self.f_hz[-1] - self.f_hz[-2]) / (self.t_s[-1] - self.t_s[-2])
        return self.f_hz[-1] + rate * (t - self.t_s[-1]), rate

    def predict_fitted(self, t):
        """Doppler at ``t`` from the straight line fitted to the last six
        detections: steadier than :meth:`predict` where a detection is off
        by a hertz or two (a peak merged with another echo's)."""
        if len(self.t_s) < 3:
            return self.predict(t)[0]
        ts = np.asarray(self.t_s[-6:])
        rate, f0 = np.polyfit(ts - ts[-1], self.f_hz[-6:], 1)
        return float(f0 + rate * (t - ts[-1]))


@dataclass
class TrackStep:
    """What the tracker did at one instant.

    ``f_hz``/``snr_db``: the associated detection (NaN when none);
    ``filtered_hz``: the causal estimate after it (NaN when not tracking);
    ``track``: id of the confirmed track (-1 when none);
    ``confirmed``: detections ``(t_s, f_hz, snr_db)`` of a track confirmed at
    this instant (its tentative history, earlier instants included);
    ``ambiguous``: the detection was taken while another mover's echo was
    within ``crossing_hz`` (its sigma is :func:`ambiguous_sigma_hz`).
    """

    t_s: float
    f_hz: float = np.nan
    snr_db: float = np.nan
    filtered_hz: float = np.nan
    track: int = -1
    confirmed: tuple = ()
    ambiguous: bool = False


class DopplerTracker:
    """Causal single-target Doppler tracker of one receiver (see module doc).

    Parameters
    ----------
    config : FrontendConfig
    """

    def __init__(self, config):
        self.c = config
        self.x = None
        self.P = None
        self.t_last = None
        self.t_update = None
        self.track_id = -1
        self.tentatives: list[_Tentative] = []
        self.lost_others: list[_Tentative] = []   # other movers' tentatives lost within coast_max_s
        self.last_lost = None   # anchor of the last dropped track, for continuity
        # (t_s, f_hz, fdot_hz_s, its sigma): the track's filtered state at the last detection it
        # took after its confirmation (a track confirmed on a false alarm, never
        # updated, does not move it), the reference of reach_hz
        self.anchor = None
        self.noise = AdaptiveRateNoise(config.hop_s, config.track_q_adapt_s, config.track_q_max_scale)
        self.snr_recent: list[float] = []   # SNRs (dB) of the track's last detections outside crossings

    def _sigma(self, snr_db):
        return float(measurement_sigma_hz(snr_db, self.c.window_s, self.c.meas_sigma_scale,
                                          self.c.meas_sigma_floor_hz))

    def _update(self, z, snr_db, ambiguous=False):
        s = self._sigma(snr_db)
        s2 = (float(ambiguous_sigma_hz(s, self.c)) if ambiguous else s) ** 2
        S = self.P[0, 0] + s2
        K = self.P[:, 0] / S
        nu = z - self.x[0]
        if not ambiguous:
            self.noise.update(nu * nu / S)
        self.x = self.x + K * nu
        self.P = self.P - np.outer(K, self.P[0])

    def _q(self):
        return self.c.track_q_hz2_s3 * self.noise.scale()

    def step(self, t_s, cand_hz, cand_snr_db) -> TrackStep:
        c = self.c
        out = TrackStep(float(t_s))
        cand_hz = np.asarray(cand_hz, dtype=float)
        cand_snr_db = np.asarray(cand_snr_db, dtype=float)
        claims = self._claims(t_s, cand_hz)
        used = np.zeros(len(cand_hz), dtype=bool)
        if self.x is not None:
            F, Q = transition(t_s - self.t_last, self._q())
            self.x, self.P = F @ self.x, F @ self.P @ F.T + Q
            self.t_last = t_s
            if cand_hz.size:
                s = np.array([self._sigma(v) for v in cand_snr_db])
                S = self.P[0, 0] + s**2
                nu = cand_hz - self.x[0]
                gate = np.clip(c.gate_sigma * np.sqrt(S), c.gate_min_hz, max(c.gate_max_hz, c.gate_min_hz))
                eligible = np.abs(nu) <= gate
                if t_s - self.t_update > 3.5 * c.hop_s:
                    # After a few misses a lone detection is not enough to pick
                    # the track up again: it must continue a tentative.
                    lone = np.ones(len(cand_hz), dtype=bool)
                    for j, tent in claims.items():
                        lone[j] = len(tent.t_s) < 2
                    eligible &= ~lone
                # Another mover's echo unresolved from the track's: the
                # detection may be a merged or pulled peak (module doc).
                unresolved = {id(tent) for tent, pred in self._others_predicted(t_s)
                              if c.crossing_hz > 0 and abs(pred - self.x[0]) <= self._unresolved_hz(tent)}
                crossing = bool(unresolved)
                # A detection that continues another established mover is not
                # the drone's, unless the track's echo merges with that
                # mover's and is the stronger (:meth:`_merged_is_mine`).
                for j, tent in claims.items():
                    if self._is_other(tent) and not (id(tent) in unresolved and self._merged_is_mine(t_s, tent)):
                        eligible[j] = False
                inside = np.flatnonzero(eligible)
                if inside.size:
                    j = inside[np.argmin(np.abs(nu[inside]) / np.sqrt(S[inside]))]
                    self._update(cand_hz[j], cand_snr_db[j], ambiguous=crossing)
                    if not crossing:
                        self.snr_recent = (self.snr_recent + [float(cand_snr_db[j])])[-6:]
                    self.t_update = t_s
                    self.anchor = (t_s, float(self.x[0]), float(self.x[1]), float(np.sqrt(self.P[1, 1])))
                    out.f_hz, out.snr_db, out.ambiguous = float(cand_hz[j]), float(cand_snr_db[j]), crossing
                    used[j] = True
            if t_s - self.t_update > c.coast_max_s + 1e-9:
                self.last_lost = self.anchor
                self.x = None
        self._update_tentatives(t_s, cand_hz, cand_snr_db, claims, used, bool(used.any()))
        if self.x is not None:
            coast = t_s - self.t_update
            if not used.any() and c.reacquire_coast_s > 0 and coast >= c.reacquire_coast_s - 1e-9:
                # Coasting on a stale rate: a confirmed-quality tentative the
                # drone's Doppler can have reached is the drone, re-acquired now.
                step = self._confirm(TrackStep(float(t_s)), t_s, near=float(self.x[0]))
                if step.track >= 0:
                    return step
            out.filtered_hz = float(self.x[0]) if np.isfinite(out.f_hz) else np.nan
            out.track = self.track_id
            return out
        return self._confirm(out, t_s)

    def _is_other(self, tent) -> bool:
        """An established tentative that is another mover: seen while the
        track was updated, or with a Doppler rate the track cannot have."""
        c = self.c
        return len(tent.t_s) >= c.confirm_hits and (
            tent.concurrent >= 2 or abs(tent.rate() - self.x[1]) > c.max_doppler_rate_hz_s / 2)

    def _merged_is_mine(self, t_s, tent) -> bool:
        """Whether the one peak of the track's echo merged with another
        mover's (``tent``, unresolved from the track) is the track's to take,
        as an ambiguous detection.

        Two tones closer than the main lobe give one peak, which lies nearer
        the stronger one's frequency; so it is the track's when the track's
        echo was the stronger by ``merge_margin_db`` (its last detections
        outside crossings against the mover's: 3 dB puts the peak of two
        merged tones, near their power-weighted mean Doppler, within a third
        of their separation from the stronger), and the track took its own echo at
        the last instant (a coasting track whose stale prediction drifted onto
        another mover's echo has no echo to merge with: U seed 6 rx2).  The
        strengths are the median SNRs (dB) of the last six detections: a
        split peak's SNR is now and then 15 dB above its echo's.  Else
        the track coasts through the crossing.  Before, the track always
        coasted, and a crossing of a stronger drone echo ended with the
        coasting track handed to the car (issue 16, L seed 10 rx1)."""
        if t_s - self.t_update > 1.5 * self.c.hop_s + 1e-9 or not self.snr_recent:
            return False
        # medians: a split or line-pulled peak's SNR is now and then 15 dB
        # above its echo's, and one such must not decide
        return bool(np.median(self.snr_recent) >= np.median(tent.snr_db[-6:]) + self.c.merge_margin_db)

    def _unresolved_hz(self, tent) -> float:
        """How close to a mover's echo the drone's is not resolved from it:
        ``crossing_hz`` plus half the mover's Doppler smear over the window,
        ``|fdot| T / 2``."""
        return self.c.crossing_hz + 0.5 * self.c.window_s * abs(tent.rate())

    def _others_predicted(self, t_s):
        """Other movers (:meth:`_is_other`) and their Doppler at ``t_s`` on
        the line fitted to their last detections (:meth:`_Tentative.predict_fitted`)."""
        return [(tent, tent.predict_fitted(t_s)) for tent in self.tentatives if self._is_other(tent)]

    def _claims(self, t_s, cand_hz):
        """Nearest candidate of each live tentative (within ``init_gate_hz``)."""
        claims = {}
        taken = np.zeros(len(cand_hz), dtype=bool)
        self.tentatives = [t for t in self.tentatives if t_s - t.t_s[-1] <= self.c.hop_s * 1.5 + 1e-9]
        for tent in sorted(self.tentatives, key=lambda t: -len(t.t_s)):
            # an established one on its fitted line: a merged peak's offset
            # must not swing its prediction onto the drone's echo
            pred = tent.predict_fitted(t_s) if len(tent.t_s) >= self.c.confirm_hits else tent.predict(t_s)[0]
            free = np.flatnonzero(~taken & (np.abs(cand_hz - pred) <= self.c.init_gate_hz))
            if free.size:
                j = free[np.argmin(np.abs(cand_hz[free] - pred))]
                taken[j] = True
                claims[j] = tent
        return claims

    def _update_tentatives(self, t_s, cand_hz, cand_snr_db, claims, used, track_updated=False):
        # other movers whose echo vanished (into the zero-Doppler blind zone,
        # say) are remembered for coast_max_s: one that comes back on its line
        # is the same mover
        kept = {id(t) for j, t in claims.items() if not used[j]}
        self.lost_others = [t for t in self.lost_others if t_s - t.t_s[-1] <= self.c.coast_max_s + 1e-9] + [
            t for t in self.tentatives if id(t) not in kept and len(t.t_s) >= self.c.confirm_hits
            and t.concurrent >= 2]
        survivors = []
        for j, tent in claims.items():
            if used[j]:
                continue
            tent.concurrent += int(track_updated)
            tent.t_s.append(float(t_s))
            tent.f_hz.append(float(cand_hz[j]))
            tent.snr_db.append(float(cand_snr_db[j]))
            del tent.t_s[:-50], tent.f_hz[:-50], tent.snr_db[:-50]
            survivors.append(tent)
        for j in range(len(cand_hz)):
            if not used[j] and j not in claims:
                # an echo back on the line of another mover lost a moment ago is
                # that mover's, which goes on (a car leaving the blind zone near
                # 0 Hz is not the drone that left it too; issue 16, V seeds 3
                # and 14, rx2)
                back = [o for o in self.lost_others
                        if abs(o.predict_fitted(t_s) - cand_hz[j]) <= self.c.init_gate_hz]
                if back:
                    tent = min(back, key=lambda o: abs(o.predict_fitted(t_s) - cand_hz[j]))
                    self.lost_others.remove(tent)
                    tent.t_s.append(float(t_s))
                    tent.f_hz.append(float(cand_hz[j]))
                    tent.snr_db.append(float(cand_snr_db[j]))
                    survivors.append(tent)
                    continue
                tent = _Tentative([float(t_s)], [float(cand_hz[j])], [float(cand_snr_db[j])])
                # a peak within the main lobe of one a tentative claims is that
                # echo's (a split or merged peak): it began where that one did
                near = [i for i in claims if not used[i] and abs(cand_hz[i] - cand_hz[j]) <= self.c.crossing_hz]
                if near:
                    tent.first = claims[min(near, key=lambda i: abs(cand_hz[i] - cand_hz[j]))].first
                survivors.append(tent)
        self.tentatives = survivors

    def reach_hz(self, t_s, t_from_s, f_from_hz, rate_from_hz_s, rate_sigma_hz_s=0.0) -> tuple[float, float]:
        r"""Where a drone's Doppler can be at ``t_s`` after ``f_from_hz`` and
        rate ``rate_from_hz_s`` (its filter's sigma ``rate_sigma_hz_s``) at
        ``t_from_s``: the interval ``(lo, hi)``, Hz,

        .. math::

            f_0 + \dot f_0 \Delta t \pm \big(g + (\tfrac{r}{2} + k \sigma_{\dot f})
            |\Delta t|\big) \;\cap\; f_0 \pm (g + r |\Delta t|)

        (``g`` = ``gate_max_hz``, ``r`` = ``max_doppler_rate_hz_s``, ``k`` =
        ``gate_sigma``): the rate known to ``r / 2`` beyond the filter's own
        gate on it, never beyond ``r``.  Applied at a tentative's
        *first* detection (:meth:`_started_within_reach`), where ``Delta t`` is
        short: on the real-dynamics flights the window-mean Doppler departs
        from its true-rate extrapolation by at most 4.8 Hz over 0.25 s and 17.8
        Hz over 0.5 s (V, L, U seeds 1-17, 153 receiver-flights).  Before issue
        16's second round the test was applied at a tentative's last detection:
        a Doppler that turned where the echo hid was shut out (U seed 14: rx1's
        rate reached 32 Hz/s as the echo vanished near 0 Hz, the Doppler turned
        to -30 Hz/s, and rx1 stayed off the drone's returning echo for 7 s)."""
        c = self.c
        dt = abs(t_s - t_from_s)
        centre = f_from_hz + rate_from_hz_s * (t_s - t_from_s)
        half = c.gate_max_hz + (0.5 * c.max_doppler_rate_hz_s + c.gate_sigma * rate_sigma_hz_s) * dt
        bound = c.gate_max_hz + c.max_doppler_rate_hz_s * dt
        return max(centre - half, f_from_hz - bound), min(centre + half, f_from_hz + bound)

    def _started_within_reach(self, tent, t_from_s, f_from_hz, rate_from_hz_s, rate_sigma_hz_s) -> bool:
        """Whether a tentative's first detection lies within :meth:`reach_hz`
        of the drone's state (an anchor: time, Doppler, rate and its sigma).  A tentative is
        a chain of consistent detections, so one that began out of the drone's
        reach is another echo all along (issue 16, V seed 14: a car appeared
        at 24 Hz 0.4 s after rx1's drone hid near 0 Hz)."""
        t0, f0 = tent.first
        lo, hi = self.reach_hz(t0, t_from_s, f_from_hz, rate_from_hz_s, rate_sigma_hz_s)
        return lo <= f0 <= hi

    def _confirm(self, out, t_s, near=None):
        """Start a track from the best ready tentative; ``near`` (Hz, the
        coasting track's prediction) restricts it to tentatives that began
        within :meth:`reach_hz` of the anchor (the state at the last detection
        a track took after its confirmation), the one nearest ``near``
        (re-acquisition while coasting)."""
        c = self.c
        ready = []
        for tent in self.tentatives:
            # a tentative seen alongside the drone's track is another mover
            if tent.t_s[-1] == t_s and len(tent.t_s) >= c.confirm_hits and tent.concurrent < 2:
                rate = tent.rate()
                if abs(rate) <= c.max_doppler_rate_hz_s:
                    ready.append((tent, rate))
        if near is not None:
            ready = [(tent, rate) for tent, rate in ready if self._started_within_reach(tent, *self.anchor)]
            ready.sort(key=lambda tr: abs(tr[0].f_hz[-1] - near))
            ready = ready[:1]
        elif self.last_lost is not None:
            # Shortly after a loss (the drone hiding near zero Doppler, say)
            # only a tentative that began where the lost drone's Doppler can
            # have got to may take over: not a mover that appeared elsewhere
            # in the band.
            if t_s - self.last_lost[0] <= c.reacquire_s:
                ready = [(tent, rate) for tent, rate in ready if self._started_within_reach(tent, *self.last_lost)]
        if not ready:
            return out
        if self.last_lost is not None and len(ready) > 1:
            # Prefer continuity with the track just lost, then strength.
            t_l, f_l, rate_l, _ = self.last_lost
            tent, rate = min(ready, key=lambda tr: abs(tr[0].f_hz[-1] - f_l - rate_l * (t_s - t_l)))
        else:
            tent, rate = max(ready, key=lambda tr: np.mean(tr[0].snr_db))
        self.tentatives = [t for t in self.tentatives if t is not tent]
        # Keep only the recent, consecutive part of the tentative's history.
        n = min(len(tent.t_s), 2 * c.confirm_hits)
        ts, fs, ss = tent.t_s[-n:], tent.f_hz[-n:], tent.snr_db[-n:]
        self.x = np.array([fs[0], rate])
        self.P = np.diag([self._sigma(ss[0]) ** 2, (c.max_doppler_rate_hz_s / 2) ** 2])
        self.t_last = ts[0]
        self.noise = AdaptiveRateNoise(c.hop_s, c.track_q_adapt_s, c.track_q_max_scale)
        for k in range(1, n):
            F, Q = transition(ts[k] - self.t_last, self._q())
            self.x, self.P = F @ self.x, F @ self.P @ F.T + Q
            self.t_last = ts[k]
            self._update(fs[k], ss[k])
        self.t_update = t_s
        self.snr_recent = [float(v) for v in ss[-6:]]
        if self.anchor is None:
            self.anchor = (t_s, float(self.x[0]), float(self.x[1]), float(np.sqrt(self.P[1, 1])))
        self.track_id += 1
        out.track = self.track_id
        out.f_hz, out.snr_db = fs[-1], ss[-1]
        out.filtered_hz = float(self.x[0])
        out.confirmed = tuple(zip(ts, fs, ss))
        return out
