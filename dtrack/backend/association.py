"""Association of detections to movers: per-receiver tracklets and the joint assignment.

Where it sits: :mod:`dtrack.backend.multi` (the multi-target tracker) calls
:func:`doppler_tracklets` on the detections no mover explains, to propose
births (one tracklet per receiver, tested by the global initialiser), and
:func:`assign_detections` at every iteration, to decide which detection
belongs to which mover given every mover's trajectory.

Tracklets are a hint, not a decision: a receiver alone cannot tell which
echo is the drone.  The decision is :func:`assign_detections`: at each
receiver and instant, the most likely joint assignment of that instant's
detections to the movers (each mover explains at most one detection, each
detection at most one mover), where every detection may be a false alarm
and every mover may be missed.  With ``P_D`` the detection probability,
``lambda_c`` the false-alarm density (per Hz, per receiver and instant) and
``r`` a detection's residual against the Doppler a mover predicts there
(sigma ``s``), the cost of pairing is the negative log-likelihood ratio

.. math::

    c = \\tfrac12 (r/s)^2 + \\log(\\sqrt{2\\pi}\\, s) - \\log P_D
        + \\log \\lambda_c + \\log(1 - P_D),

against 0 for "false alarm and missed"; a pairing with ``c >= 0`` is never
made.  The minimum-cost assignment (``scipy.optimize.linear_sum_assignment``)
is the exact MAP association of that scan given the trajectories, which is
the max-mixture choice of each Doppler factor's component (mover or null).

References
----------
Olson, E., Agarwal, P. (2013). Inference on networks of mixtures for robust
robot mapping. IJRR 32(7).
Bar-Shalom, Y., Willett, P., Tian, X. (2011). Tracking and Data Fusion, ch. 6-7.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from dtrack.frontend.kalman import transition
from dtrack.types import Detections


@dataclass
class Tracklet:
    """A run of one receiver's detections that follow one smooth Doppler curve.

    Attributes
    ----------
    receiver : str
    rows : ndarray of int
        Indices into the detections, in time order.
    t_first_s, t_last_s : float
    """

    receiver: str
    rows: np.ndarray
    t_first_s: float
    t_last_s: float

    @property
    def span_s(self) -> float:
        return self.t_last_s - self.t_first_s


def doppler_tracklets(detections: Detections, rows, receiver: str, *, noise_hz: float,
                      rate_std_hz_s: float = 15.0, q_hz2_s3: float = 200.0, gate_sigma: float = 4.0,
                      max_coast_s: float = 0.5, min_hits: int = 20, meet_sigma: float | None = None,
                      context_rows=None) -> list:
    """Link one receiver's detections into tracklets (constant-rate Kalman, nearest neighbour).

    Where two curves meet, the tracklets end and are cut (:func:`split_at_meetings`).

    Parameters
    ----------
    detections : Detections
    rows : ndarray of int
        The candidate rows (indices into ``detections``) of ``receiver``.
    receiver : str
    noise_hz : float
        Standard deviation of a detection's Doppler, Hz.
    rate_std_hz_s : float
        Prior std of a new tracklet's Doppler rate, Hz/s.
    q_hz2_s3 : float
        White-noise intensity of the Doppler rate's change, Hz^2/s^3.
    gate_sigma : float
        A detection farther than this many predicted sigmas is not the tracklet's.
    max_coast_s : float
        A tracklet without a detection for longer than this ends, s.
    min_hits : int
        Tracklets with fewer detections are dropped (false alarms rarely line up).
    meet_sigma : float or None
        A tracklet is cut where another echo is within ``meet_sigma * sqrt(2) * noise_hz``
        of its own (:func:`split_at_meetings`; 3 was measured); None (default): not cut, and
        two tracklets that meet with rates closer than ``rate_std_hz_s / 3`` are one curve
        (the linker before session link10).
    context_rows : ndarray of int, optional
        The receiver's detections a tracklet is cut beside (:func:`split_at_meetings`);
        default ``rows``.  The multi-target tracker passes all of the receiver's
        detections: a tracklet of the unexplained ones that runs beside a followed
        mover's curve picks up the echoes that mover did not win, and so switches.

    Returns
    -------
    list of Tracklet
        Longest first.
    """
    rows = np.asarray(rows, dtype=int)
    rows = rows[np.argsort(detections.t_s[rows], kind="stable")]
    t_all, f_all = detections.t_s[rows], detections.doppler_hz[rows]
    R = noise_hz ** 2
    live, done = [], []   # each: dict(x, P, t, rows)
    edges = np.flatnonzero(np.diff(t_all) > 1e-9) + 1
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, len(t_all)]) if len(t_all) else ():
        t = float(t_all[lo])
        still = []
        for tr in live:
            if t - tr["t"] > max_coast_s + 1e-9:
                done.append(tr)
            else:
                still.append(tr)
        live = still
        z = f_all[lo:hi]
        preds = []
        for tr in live:
            F, Q = transition(t - tr["t"], q_hz2_s3)
            x, P = F @ tr["x"], F @ tr["P"] @ F.T + Q
            preds.append((x, P))
        used = np.zeros(len(z), dtype=bool)
        if live and len(z):
            cost = np.array([[(zj - x[0]) ** 2 / (P[0, 0] + R) for zj in z] for x, P in preds])
            big = 1e9
            c = np.where(cost <= gate_sigma ** 2, cost, big)
            ii, jj = linear_sum_assignment(c)
            for i, j in zip(ii, jj):
                if c[i, j] >= big:
                    continue
                x, P = preds[i]
                S = P[0, 0] + R
                K = P[:, 0] / S
                tr = live[i]
                tr["x"] = x + K * (z[j] - x[0])
                tr["P"] = P - np.outer(K, P[0])
                tr["t"] = t
                tr["rows"].append(int(rows[lo + j]))
                used[j] = True
        # a fragment (fewer than min_hits detections) on another tracklet's
        # curve goes.  Two tracklets whose curves meet both end there: which
        # one continues which is the joint association's decision, not this
        # hint's.  Without meet_sigma (the rule before session link10) two
        # whose rates differ by less than rate_std_hz_s / 3 are taken for one
        # curve and the one with fewer detections goes, its detections with
        # it; with meet_sigma both end whatever their rates, their detections
        # kept (two curves whose rates differ by 2 Hz/s stay within the gate
        # for seconds, and the one kept went on along either).
        if len(live) > 1:
            live.sort(key=lambda tr: -len(tr["rows"]))
            kept, ended = [], set()
            for i, tr in enumerate(live):
                dup = False
                for j, o in enumerate(kept):
                    if abs(tr["x"][0] - o["x"][0]) < gate_sigma * noise_hz:
                        same = meet_sigma is None and abs(tr["x"][1] - o["x"][1]) < rate_std_hz_s / 3
                        if same or len(tr["rows"]) < min_hits:
                            dup = True      # the same curve, or a fragment on it
                        else:
                            ended.add(j)
                            dup = True
                            done.append(tr)  # crossing: both end
                        break
                if not dup:
                    kept.append(tr)
            done.extend(o for j, o in enumerate(kept) if j in ended)
            live = [o for j, o in enumerate(kept) if j not in ended]
        for j in np.flatnonzero(~used):
            live.append({"x": np.array([z[j], 0.0]), "P": np.diag([R, rate_std_hz_s ** 2]), "t": t,
                         "rows": [int(rows[lo + j])]})
    done += live
    if meet_sigma is None:
        out = [Tracklet(receiver, np.array(tr["rows"]), float(detections.t_s[tr["rows"][0]]),
                        float(detections.t_s[tr["rows"][-1]])) for tr in done if len(tr["rows"]) >= min_hits]
        return sorted(out, key=lambda tr: -len(tr.rows))
    if context_rows is None:
        t_scan, f_scan = _scans(t_all, f_all)
    else:
        ctx = np.asarray(context_rows, dtype=int)
        t_scan, f_scan = _scans(detections.t_s[ctx], detections.doppler_hz[ctx])
    near_hz = meet_sigma * np.sqrt(2.0) * noise_hz
    pieces = [p for tr in done
              for p in split_at_meetings(detections, np.array(tr["rows"]), t_scan, f_scan, near_hz)]
    out = [Tracklet(receiver, p, float(detections.t_s[p[0]]), float(detections.t_s[p[-1]]))
           for p in pieces if len(p) >= min_hits]
    return sorted(out, key=lambda tr: -len(tr.rows))


def _scans(t_s, doppler_hz):
    """The scans (instants) of one receiver's candidate detections: their instants and,
    per instant, the Dopplers there (a list of arrays)."""
    order = np.argsort(t_s, kind="stable")
    t, f = np.asarray(t_s)[order], np.asarray(doppler_hz)[order]
    edges = np.flatnonzero(np.diff(t) > 1e-9) + 1
    starts = np.r_[0, edges] if len(t) else np.zeros(0, dtype=int)
    return t[starts], np.split(f, edges) if len(t) else []


def split_at_meetings(detections: Detections, rows, t_scan_s, f_scan_hz, near_hz: float,
                      persist_scans: int = 3, min_contested: int = 3) -> list:
    r"""Cut a tracklet where another echo runs beside it (a meeting of two Doppler curves).

    Where two movers' Doppler curves meet at one receiver, a nearest-neighbour
    linker cannot tell which echo continues which: its tracklet may leave on
    the other mover's curve (a switch), whatever rate it had, when the curves
    stay close for seconds (a slow crossing: a drone and a walker whose rates
    differ by 2 Hz/s stay within 4 Hz for 4 s).  So the tracklet ends there:
    a detection of the tracklet is *contested* where the same receiver has
    another detection at that instant within ``near_hz`` of it,

    .. math::

        \exists\, z' \ne z:\ |z' - z| \le k \sqrt{2}\, \sigma,

    (``k`` = ``meet_sigma`` of :func:`doppler_tracklets`, e.g. 3; ``sigma`` the
    detection noise: two echoes' difference has std ``sqrt(2) sigma``, so
    within ``k`` of it one scan does not tell them apart).  A contested detection with
    ``min_contested`` contested ones (itself included) within ``persist_scans``
    scans of it (the other echo persists: a mover; false alarms, 0.3 per scan
    over +-150 Hz, contest about 1 % of scans, three of seven about 5e-5 of
    the time) is removed, and the tracklet is split there.  The pieces are pure on either side of the meeting; which
    piece continues which is the joint association's decision
    (:func:`assign_detections`), on every receiver's evidence.

    Parameters
    ----------
    detections : Detections
    rows : ndarray of int
        The tracklet's rows, in time order.
    t_scan_s : ndarray
        The receiver's scan instants, increasing, s.
    f_scan_hz : list of ndarray
        The Dopplers of every candidate detection at each scan, Hz.
    near_hz : float
        Half-width of the contest, Hz.
    persist_scans : int
        Half-width of the window in which contested detections confirm each other, scans.
    min_contested : int
        Contested detections in that window that make a meeting.

    Returns
    -------
    list of ndarray of int
        The pieces, in time order (empty ones dropped).
    """
    rows = np.asarray(rows, dtype=int)
    if len(rows) == 0:
        return []
    k = np.searchsorted(t_scan_s, detections.t_s[rows] - 1e-9)
    contested = np.array([np.sum(np.abs(f_scan_hz[i] - f) <= near_hz) > 1
                          for i, f in zip(k, detections.doppler_hz[rows])])
    ks = k[contested]
    confirmed = np.zeros(len(rows), dtype=bool)
    if len(ks) >= min_contested:
        around = (np.searchsorted(ks, ks + persist_scans, side="right")
                  - np.searchsorted(ks, ks - persist_scans, side="left"))
        confirmed[np.flatnonzero(contested)] = around >= min_contested
    if not confirmed.any():
        return [rows]
    pieces, cur = [], []
    for r, c in zip(rows, confirmed):
        if c:
            if cur:
                pieces.append(np.array(cur))
            cur = []
        else:
            cur.append(int(r))
    if cur:
        pieces.append(np.array(cur))
    return pieces


def pairing_cost(residual_hz, sigma_hz, detection_probability: float, clutter_density_per_hz: float):
    """The negative log-likelihood ratio of "this mover made this detection" against
    "false alarm, and the mover missed" (module doc); dimensionless."""
    s = np.asarray(sigma_hz, dtype=float)
    r = np.asarray(residual_hz, dtype=float)
    return (0.5 * (r / s) ** 2 + np.log(np.sqrt(2 * np.pi) * s) - np.log(detection_probability)
            + np.log(clutter_density_per_hz) + np.log1p(-detection_probability))


def assign_detections(detections: Detections, predicted_hz: np.ndarray, sigma_hz: np.ndarray, *,
                      detection_probability: float, clutter_density_per_hz: float,
                      gate_sigma: float = 5.0) -> np.ndarray:
    """The MAP joint assignment of every receiver-instant's detections to movers (module doc).

    Parameters
    ----------
    detections : Detections
    predicted_hz : ndarray, shape (n_movers, n_detections)
        The Doppler each mover predicts at each detection's receiver and
        instant; NaN where the mover is not in view.
    sigma_hz : ndarray, shape (n_movers, n_detections)
        Standard deviation of a detection about that prediction, Hz.
    detection_probability : float
    clutter_density_per_hz : float
        False alarms per Hz, per receiver and instant.
    gate_sigma : float
        Pairings beyond this many sigmas are not considered at all.

    Returns
    -------
    ndarray of int, shape (n_detections,)
        The mover of each detection, -1 for a false alarm.
    """
    n_m, n = predicted_hz.shape
    owner = np.full(n, -1, dtype=int)
    if n_m == 0 or n == 0:
        return owner
    r = detections.doppler_hz[None, :] - predicted_hz
    with np.errstate(invalid="ignore"):
        cost = pairing_cost(r, sigma_hz, detection_probability, clutter_density_per_hz)
        ok = np.isfinite(cost) & (np.abs(r) <= gate_sigma * sigma_hz) & (cost < 0)
    cand = np.flatnonzero(ok.any(axis=0))
    if cand.size == 0:
        return owner
    # one scan = one receiver at one instant
    key_t = np.round(detections.t_s[cand], 6)
    key_r = detections.receiver[cand]
    order = np.lexsort((key_r, key_t))
    cand = cand[order]
    kt, kr = key_t[order], key_r[order]
    brk = np.flatnonzero((np.diff(kt) != 0) | (kr[1:] != kr[:-1])) + 1
    for lo, hi in zip(np.r_[0, brk], np.r_[brk, len(cand)]):
        js = cand[lo:hi]
        sub_ok = ok[:, js]
        movers = np.flatnonzero(sub_ok.any(axis=1))
        if len(js) == 1 and len(movers) == 1:
            owner[js[0]] = movers[0]
            continue
        if len(js) == 1:
            owner[js[0]] = movers[np.argmin(cost[movers, js[0]])]
            continue
        c = np.where(sub_ok[movers], cost[movers][:, js], 0.0)   # 0: no pairing (null)
        ii, jj = linear_sum_assignment(c)
        for i, j in zip(ii, jj):
            if sub_ok[movers[i], j]:
                owner[js[j]] = movers[i]
    return owner


def doppler_crossings(t_s, a_hz, b_hz, near_hz: float, min_apart_s: float = 0.5) -> np.ndarray:
    """Where two movers' predicted Doppler curves at one receiver meet, s.

    At such an instant the scan's two echoes are within the noise of both
    predictions, so which curve continues which after it is the one decision
    the joint assignment can get wrong while every echo stays explained (a
    swap: each mover's tail is the other's).

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Increasing instants where both movers are followed, s.
    a_hz, b_hz : ndarray, shape (n,)
        The two movers' predicted Dopplers there, Hz.
    near_hz : float
        A touch without a crossing counts where ``|a - b|`` has a local
        minimum below this, Hz.
    min_apart_s : float
        Meetings closer than this are one (the first is kept), s.

    Returns
    -------
    ndarray
        The instants of the meetings: a sign change of ``a - b`` (the later
        instant of the pair), or a local minimum of ``|a - b|`` below
        ``near_hz``.
    """
    t = np.asarray(t_s, dtype=float)
    d = np.asarray(a_hz, dtype=float) - np.asarray(b_hz, dtype=float)
    if len(d) < 2:
        return np.zeros(0)
    cross = np.flatnonzero(np.sign(d[1:]) * np.sign(d[:-1]) < 0) + 1
    ad = np.abs(d)
    inner = np.flatnonzero((ad[1:-1] <= ad[:-2]) & (ad[1:-1] < ad[2:]) & (ad[1:-1] < near_hz)) + 1
    events = np.unique(np.r_[cross, inner])
    out = []
    for k in events:
        if not out or t[k] - out[-1] >= min_apart_s:
            out.append(float(t[k]))
    return np.array(out)
