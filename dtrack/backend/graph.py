r"""The factor graph of a case: Doppler factors and constant-velocity links.

One :class:`Problem` holds everything the estimators share: the state grid,
where each Doppler's window falls on it, the per-measurement geometry, the
noise and the motion model.  From it come

- the GTSAM graph (:meth:`Problem.graph`): a
  :func:`factors.doppler_factor` per Doppler and a
  ``gtsam.WnoaMotionFactorPoint2/3`` per consecutive pair of states, used by
  ``gtsam.Marginals`` (the online smoother stacks the Dopplers of one instant
  in one factor, :meth:`Problem.stacked_doppler_factors`, the same linearisation);
- the same graph linearised in one vectorised pass (:meth:`Problem.linearize`),
  used by the Python-driven Levenberg-Marquardt of :mod:`dtrack.backend.batch`.
  It calls :func:`dtrack.backend.models.predict_doppler` on all measurements
  at once; tests check it against ``graph.linearize`` entry by entry.

State vector layout (for the vectorised path): ``x`` of shape ``(n, 2 d)``,
row ``k = [p_k, v_k]``; the flat index of state ``k``'s component ``j`` is
``2 d k + j``.

Clock offsets: ``clock_s[r]`` is how far receiver ``r``'s clock runs ahead
(s); its Dopplers' windows lie at ``(t - clock_s[r]) -+ T/2``.  Where
``clock_free[r]``, the offset is a variable: the flat vector is then
``[x.ravel(), clock_s[clock_free]]`` (columns after the states), that
receiver's window ends are interpolated between the states around them
(:func:`dtrack.backend.models.predict_doppler_interpolated`,
:func:`factors.clocked_doppler_factor`: continuous in the offset), each of
its Dopplers has the column ``de/dd``, and a zero-mean prior of std
``config.clock_prior_std_s`` holds each offset weakly.  The layout (states
at or before each end) is made for ``layout_clock_s``; other offsets
extrapolate along the same lines, and :meth:`Problem.relaid` lays the
windows out anew for the current offsets.

Whitened residuals: Doppler ``r = (h - z) / sigma`` (robust losses reweight
it by ``sqrt(w(r))`` as GTSAM's ``noiseModel.Robust`` does); motion
``R_q [p_{k+1} - p_k - dt v_k; v_{k+1} - v_k]`` with ``R_q^T R_q = Q^{-1}``;
clock ``d_r / sigma_c``.
Cost ``= sum rho(r) + 1/2 |motion|^2 (+ 1/2 |clock|^2 + priors)``, GTSAM's ``graph.error``.

Vertical motion (2-D at the known altitude): ``sigma_hz`` is then
``sqrt(noise_sigma_hz^2 + C(0) g^2)``, the vertical velocity's error
carried by each Doppler (:class:`dtrack.backend.models.VerticalMotion`),
``g`` its vertical sensitivity at a track (:meth:`Problem.with_vertical`:
the sigmas are made at a track and stay fixed during a solve; the
estimators make them anew at their starting track).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
import scipy.sparse as sp

from dtrack import geometry
from dtrack.backend.banded import BandedInformation, BlockJacobian, BlockRows, LinkRows, chain_bandwidth
from dtrack.backend.config import BackendConfig
from dtrack.backend.models import (ConstantVelocity, StateGrid, VerticalMotion, WindowLayout, infer_step_s,
                                   instants_s, layout_windows, make_state_grid, predict_doppler,
                                   predict_doppler_interpolated, vertical_velocity_sensitivity)
from dtrack.backend.noise import effective_sigma_hz
from dtrack.errors import InsufficientDataError, UnobservableError
from dtrack.io.site import Site
from dtrack.types import DopplerMeasurements
from factors import (C, P, V, DopplerGeometry, clocked_doppler_factor, doppler_factor, noise_model,
                     stacked_doppler_factor, stacked_noise_model)

#: Dopplers predicted at a time in the whole-track passes (:meth:`Problem._all_residuals`).
RESIDUAL_CHUNK = 1 << 14


def check_observable(site: Site) -> int:
    """Dimension of the problem (2 or 3), or :class:`UnobservableError`.

    A known altitude gives 2-D (x, y) and needs two receivers at least; 3-D
    needs four: with three Dopplers per instant for six unknowns per state
    the altitude is practically unobservable.
    """
    n = len(site.receivers)
    if site.is_planar:
        if n < 2:
            raise UnobservableError(
                f"{site.path or 'site.json'}: receivers: 2-D tracking needs at least 2 receivers, "
                f"the site has {n}")
        return 2
    if n < 4:
        raise UnobservableError(
            f"{site.path or 'site.json'}: target_altitude_m: absent, so the altitude would be "
            f"estimated too, which needs at least 4 receivers (the site has {n}); give "
            "target_altitude_m for 2-D tracking or add receivers")
    return 3


def robust_weight_and_loss(r, robust: str, k: float):
    """GTSAM's M-estimator weight ``w(r)`` and loss ``rho(r)`` on whitened residuals.

    Huber: ``rho = r^2/2`` for ``|r| <= k``, else ``k |r| - k^2/2``;
    ``w = min(1, k/|r|)``.  Cauchy: ``rho = k^2/2 log(1 + r^2/k^2)``,
    ``w = 1 / (1 + r^2/k^2)``.  None: ``rho = r^2/2``, ``w = 1``.
    """
    r = np.asarray(r, dtype=float)
    a = np.abs(r)
    if robust == "none":
        return np.ones_like(r), 0.5 * r * r
    if robust == "huber":
        inside = a <= k
        w = np.where(inside, 1.0, k / np.maximum(a, 1e-300))
        return w, np.where(inside, 0.5 * r * r, k * a - 0.5 * k * k)
    if robust == "cauchy":
        s = 1.0 + (r / k) ** 2
        return 1.0 / s, 0.5 * k * k * np.log(s)
    raise ValueError(f"unknown robust loss {robust!r}")


def robust_curvature_ratio(b, robust: str, k: float):
    r"""``rho''(r) / w(r)`` of each whitened row ``b = sqrt(w) r`` (:func:`robust_weight_and_loss`).

    A row of the whitened Jacobian ``A`` is ``sqrt(w) J / sigma``, so
    ``A^T b = J^T psi / sigma`` with ``psi = rho'(r) = w r`` is the exact
    gradient of ``sum rho``, and ``A^T A = J^T W J / sigma^2`` is the
    iteratively reweighted (IRLS) curvature.  The Gauss-Newton curvature of
    the robust cost itself, ``J^T diag(rho'') J / sigma^2``, is
    ``A^T diag(c) A`` with ``c = rho'' / w``.  Huber: ``rho'' = 1``, ``w = 1``
    for ``|r| <= k`` (then ``|b| = |r| <= k``) and ``rho'' = 0`` beyond
    (where ``|b| = sqrt(k |r|) > k``), so ``c = [|b| <= k]``, read off ``b``
    alone.  None: ``c = 1``.  Cauchy has ``rho'' < 0`` beyond ``k``: no
    ratio (None), the IRLS curvature is kept.
    """
    b = np.asarray(b, dtype=float)
    if robust == "none":
        return np.ones_like(b)
    if robust == "huber":
        return (np.abs(b) <= k).astype(float)
    if robust == "cauchy":
        return None
    raise ValueError(f"unknown robust loss {robust!r}")


@dataclass
class Problem:
    """A case's estimation problem on a state grid (see module doc).

    Attributes
    ----------
    dim : int
        2 (x, y at ``altitude_m``) or 3.
    grid : StateGrid
    layout : WindowLayout
        Window ends of each measurement on the grid.
    t_s, doppler_hz, sigma_hz : ndarray, shape (m,)
    receiver_index : ndarray of int, shape (m,)
        Index into ``site.receivers``.
    illuminator_m, receiver_m : ndarray, shape (m, 3)
    wavelength_m : ndarray, shape (m,)
    motion : ConstantVelocity
    config : BackendConfig
    """

    site: Site
    dim: int
    grid: StateGrid
    layout: WindowLayout
    t_s: np.ndarray
    doppler_hz: np.ndarray
    sigma_hz: np.ndarray
    receiver_index: np.ndarray
    illuminator_m: np.ndarray
    receiver_m: np.ndarray
    wavelength_m: np.ndarray
    motion: ConstantVelocity
    config: BackendConfig
    #: Per receiver (site order): clock offset, s (None: all 0).
    clock_s: np.ndarray | None = None
    #: Per receiver: the offsets the window layout was made for, s (None: ``clock_s``).
    layout_clock_s: np.ndarray | None = None
    #: Per receiver: whether its offset is a variable (None: none is).
    clock_free: np.ndarray | None = None
    #: Per receiver: whether its windows are interpolated (None: where ``clock_free``);
    #: an offset held fixed during a solve keeps the model it is estimated with.
    clock_interp: np.ndarray | None = None
    #: The vertical velocity's model (2-D; None: no vertical motion, ``sigma_hz`` is all noise).
    vertical: VerticalMotion | None = None
    #: Per measurement: the noise part of the factor sigma, Hz (None: ``sigma_hz``).
    noise_sigma_hz: np.ndarray | None = None
    #: Per measurement: ``dh/dv_z`` at the track the sigmas were made for, Hz per (m/s) (None: not made).
    vertical_gain: np.ndarray | None = None
    # per-instance (never copied by :func:`dataclasses.replace`: a span has its own links)
    _motion_cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def altitude_m(self):
        return self.site.target_altitude_m

    @property
    def n_states(self) -> int:
        return self.grid.n

    @property
    def n_measurements(self) -> int:
        return len(self.t_s)

    @property
    def state_size(self) -> int:
        return 2 * self.dim

    # ------------------------------------------------------------ clocks

    @property
    def clocks(self) -> np.ndarray:
        """Clock offset of every receiver (site order), s."""
        n = len(self.site.receivers)
        return np.zeros(n) if self.clock_s is None else np.asarray(self.clock_s, dtype=float)

    @property
    def true_t_s(self) -> np.ndarray:
        """Each Doppler's window centre on the track's clock, ``t - clock_s[receiver]``, s."""
        return self.t_s - self.clocks[self.receiver_index] if self.clock_s is not None else self.t_s

    @property
    def free_receivers(self) -> np.ndarray:
        """Site indices of the receivers whose offset is a variable, in order."""
        return np.zeros(0, dtype=int) if self.clock_free is None else np.flatnonzero(self.clock_free)

    @property
    def n_clock(self) -> int:
        """Clock offsets among the variables."""
        return len(self.free_receivers)

    @property
    def layout_clocks(self) -> np.ndarray:
        """The offsets the window layout was made for, per receiver, s."""
        return self.clocks if self.layout_clock_s is None else np.asarray(self.layout_clock_s, dtype=float)

    def with_clock(self, clock_s, free=None) -> "Problem":
        """The same problem at offsets ``clock_s`` (per receiver, s), the
        layout kept (interpolated window ends extrapolate along the same
        cubics; :meth:`relaid` lays them out anew); ``free`` (per receiver,
        bool) says which are variables (unchanged by default)."""
        return replace(self, clock_s=np.asarray(clock_s, dtype=float).copy(), layout_clock_s=self.layout_clocks,
                       clock_free=self.clock_free if free is None else np.asarray(free, dtype=bool))

    def relaid(self) -> "Problem":
        """The windows laid out anew, on the same grid, for the current offsets."""
        clock = self.clocks
        layout = layout_windows(self.grid, self.t_s - clock[self.receiver_index], self.layout.window_s,
                                bracket=self.interpolated)
        return replace(self, layout=layout, clock_s=clock.copy(), layout_clock_s=None)

    @property
    def interpolated(self) -> np.ndarray:
        """Per measurement: whether its window ends are interpolated (its clock is free)."""
        mask = self.clock_free if self.clock_interp is None else self.clock_interp
        if mask is None or self.layout.window_s == 0:
            return np.zeros(self.n_measurements, dtype=bool)
        return np.asarray(mask, dtype=bool)[self.receiver_index]

    def _bridge_offsets(self, idx=slice(None)):
        """Window-end offsets from their states at the current clocks, s."""
        lay = self.layout
        if self.clock_s is None or self.layout_clock_s is None:
            return lay.start_offset_s[idx], lay.end_offset_s[idx]
        shift = (self.clocks - self.layout_clocks)[self.receiver_index[idx]]
        return lay.start_offset_s[idx] - shift, lay.end_offset_s[idx] - shift

    # ------------------------------------------------------------ vertical motion

    @property
    def noise_sigma(self) -> np.ndarray:
        """Each Doppler's noise sigma without the vertical motion's part, Hz."""
        return self.sigma_hz if self.noise_sigma_hz is None else self.noise_sigma_hz

    @property
    def has_vertical(self) -> bool:
        """Whether the factors carry a vertical motion (2-D, a positive sigma)."""
        return self.dim == 2 and self.vertical is not None and self.vertical.sigma_mps > 0

    def vertical_gains(self, x) -> np.ndarray:
        """``dh/dv_z`` of every Doppler at the state array ``x`` (n, 2 d), Hz per (m/s)
        (:func:`~dtrack.backend.models.vertical_velocity_sensitivity`; interpolated
        windows as bridged from their states)."""
        lay, d = self.layout, self.dim
        a, b = lay.start_index, lay.end_index
        off_a, off_b = self._bridge_offsets()
        g = vertical_velocity_sensitivity(self._lift(x[a, :d]), self._lift_v(x[a, d:]), self._lift(x[b, :d]),
                                          self._lift_v(x[b, d:]), off_a, off_b, self.illuminator_m,
                                          self.receiver_m, self.wavelength_m, lay.window_s)
        # a state not estimated (NaN): the largest sensitivity there can be, |u_tx + u_rx| / lam <= 2 / lam
        return np.where(np.isfinite(g), g, 2.0 / self.wavelength_m)

    def vertical_variance_hz2(self, gain=None, vertical=None) -> np.ndarray:
        """The vertical motion's error variance of every Doppler, Hz^2 (zeros without one)."""
        vertical = self.vertical if vertical is None else vertical
        gain = self.vertical_gain if gain is None else gain
        if gain is None or vertical is None or self.dim != 2:
            return np.zeros(self.n_measurements)
        return vertical.doppler_variance_hz2(gain, self.layout.window_s)

    def with_vertical(self, x, vertical: VerticalMotion | None = None) -> "Problem":
        """The factor sigmas made anew at the track ``x``: ``sqrt(noise^2 + C(0) g^2)``
        (module doc), with ``vertical`` (this problem's by default); unchanged in 3-D or
        without a vertical motion."""
        vertical = self.vertical if vertical is None else vertical
        if self.dim != 2 or vertical is None:
            return self
        return self.with_noise(self.noise_sigma, vertical, gain=self.vertical_gains(x))

    def with_noise(self, noise_sigma_hz, vertical: VerticalMotion | None = None, gain=None) -> "Problem":
        """The same problem with another noise sigma per Doppler (Hz) and vertical motion
        (this problem's by default), the vertical sensitivities kept (or ``gain``)."""
        vertical = self.vertical if vertical is None else vertical
        noise = np.broadcast_to(np.asarray(noise_sigma_hz, dtype=float), (self.n_measurements,)).copy()
        gain = self.vertical_gain if gain is None else gain
        var = self.vertical_variance_hz2(gain, vertical)
        return replace(self, sigma_hz=np.sqrt(noise ** 2 + var), noise_sigma_hz=noise, vertical=vertical,
                       vertical_gain=gain)

    # ------------------------------------------------------------ GTSAM graph

    def doppler_geometry(self, i: int) -> DopplerGeometry:
        return DopplerGeometry(self.illuminator_m[i], self.receiver_m[i], float(self.wavelength_m[i]),
                               self.layout.window_s, self.altitude_m)

    def doppler_noise(self, i: int):
        return noise_model(float(self.sigma_hz[i]), self.config.robust, self.config.robust_k)

    def doppler_factor(self, i: int):
        """The GTSAM factor of measurement ``i``."""
        lay = self.layout
        if self.interpolated[i]:
            r = int(self.receiver_index[i])
            return clocked_doppler_factor(float(self.doppler_hz[i]), self.doppler_geometry(i), self.grid.step_s,
                                          int(lay.start_index[i]), int(lay.end_index[i]),
                                          float(lay.start_offset_s[i]), float(lay.end_offset_s[i]),
                                          self.doppler_noise(i), clock_index=r,
                                          clock_ref_s=float(self.layout_clocks[r]))
        return doppler_factor(float(self.doppler_hz[i]), self.doppler_geometry(i),
                              int(lay.start_index[i]), int(lay.end_index[i]),
                              float(lay.start_offset_s[i]), float(lay.end_offset_s[i]),
                              self.doppler_noise(i))

    def stacked_doppler_factors(self, indices=None) -> list:
        """GTSAM factors of measurements ``indices`` (all by default), those stamped
        at one instant stacked in one (:func:`factors.stacked_doppler_factor`).

        The same linearisation as :meth:`doppler_factor` of each (row by row,
        each with its own sigma and robust weight), at one Python callback per
        instant instead of one per receiver (their errors sum to the same
        cost too); a clocked (interpolated) one stays on its own.  The online
        smoother's graphs are made of these.
        """
        indices = np.arange(self.n_measurements) if indices is None else np.asarray(indices, dtype=int)
        clocked = self.interpolated[indices]
        out = [self.doppler_factor(int(i)) for i in indices[clocked]]
        plain = indices[~clocked]
        if not len(plain):
            return out
        lay = self.layout
        t = self.t_s[plain]
        if (t == t[0]).all():
            groups = [plain]  # one instant (the online tracker's batch)
        else:
            order = plain[np.argsort(t, kind="stable")]
            groups = np.split(order, np.flatnonzero(np.diff(self.t_s[order]) != 0) + 1)
        for group in groups:
            out.append(stacked_doppler_factor(
                self.doppler_hz[group], [self.doppler_geometry(int(i)) for i in group], lay.start_index[group],
                lay.end_index[group], lay.start_offset_s[group], lay.end_offset_s[group],
                stacked_noise_model(self.sigma_hz[group], self.config.robust, self.config.robust_k)))
        return out

    def motion_factor(self, k: int):
        """GTSAM's WNOA link between states ``k`` and ``k + 1``."""
        t0 = float(self.grid.t0_s + k * self.grid.step_s)
        q = np.full(self.dim, self.motion.accel_psd_m2ps3)
        cls = gtsam.WnoaMotionFactorPoint2 if self.dim == 2 else gtsam.WnoaMotionFactorPoint3
        return cls(gtsam.StateData(P(k), V(k), t0),
                   gtsam.StateData(P(k + 1), V(k + 1), t0 + self.grid.step_s), q)

    def graph(self, measurements=None, states=None) -> gtsam.NonlinearFactorGraph:
        """The nonlinear graph of some measurements and the links between some states.

        Parameters
        ----------
        measurements : array_like of int, optional
            Measurement indices (all by default).
        states : range, optional
            States whose consecutive links are included (all by default).
        """
        g = gtsam.NonlinearFactorGraph()
        for i in (range(self.n_measurements) if measurements is None else measurements):
            g.add(self.doppler_factor(int(i)))
        states = range(self.n_states) if states is None else states
        for k in list(states)[:-1]:
            g.add(self.motion_factor(k))
        clock_noise = gtsam.noiseModel.Isotropic.Sigma(1, float(self.config.clock_prior_std_s))
        for r in self.free_receivers:
            g.add(gtsam.PriorFactorVector(C(r), np.zeros(1), clock_noise))
        return g

    def values(self, x, states=None) -> gtsam.Values:
        """GTSAM Values of the state array ``x`` (n, 2 d)."""
        vals = gtsam.Values()
        d = self.dim
        for k in (range(self.n_states) if states is None else states):
            vals.insert(P(k), np.array(x[k, :d], dtype=float))
            vals.insert(V(k), np.array(x[k, d:], dtype=float))
        for r in self.free_receivers:
            vals.insert(C(r), np.array([self.clocks[r]]))
        return vals

    def states_from_values(self, values: gtsam.Values, states=None) -> np.ndarray:
        states = range(self.n_states) if states is None else states
        return np.array([np.concatenate([values.atVector(P(k)), values.atVector(V(k))])
                         for k in states])

    # --------------------------------------------------- vectorised linearise

    def _lift(self, pos):
        return geometry.lift_planar(pos, self.altitude_m) if self.dim == 2 else pos

    def _lift_v(self, vel):
        return geometry.lift_planar_velocity(vel) if self.dim == 2 else vel

    def doppler_residuals(self, x, measurements=None):
        """Predicted minus measured Doppler and the Jacobian terms, vectorised.

        Returns
        -------
        error_hz : ndarray, shape (m,)
        terms : four ndarrays, shape (m, d)
            d e / d p_start, d v_start, d p_end, d v_end (planar columns in 2-D);
            zero on interpolated windows (a free clock: :meth:`linearize`
            takes their eight terms from :meth:`_residuals`).
        """
        err, terms, _, _ = self._all_residuals(x) if measurements is None else self._residuals(x, measurements)
        return err, terms

    def _all_residuals(self, x):
        """:meth:`_residuals` of every measurement, :data:`RESIDUAL_CHUNK` at a time.

        Each Doppler's prediction is its own (elementwise) arithmetic, so the
        numbers are those of one pass; the geometry's temporaries (some
        thirty arrays of ``m x 3``) are a chunk's, not a whole flight's (on
        the 30-minute flight they were as large as the information's band).
        """
        m = self.n_measurements
        if m <= RESIDUAL_CHUNK:
            return self._residuals(x)
        err, clock_col = np.empty(m), np.empty(m)
        terms = tuple(np.empty((m, self.dim)) for _ in range(4))
        where, eights = [], []
        for lo in range(0, m, RESIDUAL_CHUNK):
            hi = min(lo + RESIDUAL_CHUNK, m)
            e, t, c, inter = self._residuals(x, np.arange(lo, hi))
            err[lo:hi], clock_col[lo:hi] = e, c
            for whole, part in zip(terms, t):
                whole[lo:hi] = part
            if inter is not None:
                where.append(inter[0] + lo)
                eights.append(inter[1])
        interp = None if not where else (np.concatenate(where),
                                         [np.concatenate([e8[r] for e8 in eights]) for r in range(8)])
        return err, terms, clock_col, interp

    def _residuals(self, x, measurements=None):
        """:meth:`doppler_residuals`, ``de/dd`` per measurement (0 where the clock is
        fixed) and the interpolated windows' rows with their terms on ``p, v`` of
        states ``a, a+1, b, b+1`` (or None)."""
        idx = slice(None) if measurements is None else np.asarray(measurements)
        lay = self.layout
        d = self.dim
        a, b = lay.start_index[idx], lay.end_index[idx]
        off_a, off_b = self._bridge_offsets(idx)
        h, terms = predict_doppler(self._lift(x[a, :d]), self._lift_v(x[a, d:]),
                                   self._lift(x[b, :d]), self._lift_v(x[b, d:]), off_a, off_b,
                                   self.illuminator_m[idx], self.receiver_m[idx],
                                   self.wavelength_m[idx], lay.window_s)
        if lay.window_s == 0:
            terms = (terms[0], terms[1], np.zeros_like(terms[0]), np.zeros_like(terms[0]))
        terms = [np.array(t[..., :d]) for t in terms]
        clock_col = np.zeros(len(h))
        inter = self.interpolated[idx]
        if not np.any(inter):
            return h - self.doppler_hz[idx], tuple(terms), clock_col, None
        j = np.flatnonzero(inter)
        ai, bi = a[j], b[j]
        step = self.grid.step_s

        def states(k):
            return (self._lift(x[k, :d]), self._lift_v(x[k, d:]), self._lift(x[k + 1, :d]),
                    self._lift_v(x[k + 1, d:]))

        sel = j if measurements is None else np.asarray(measurements)[j]
        f, t_s, t_e, dq_s, dq_e, g_s, g_e = predict_doppler_interpolated(
            states(ai), states(bi), off_a[j] / step, off_b[j] / step, step, self.illuminator_m[sel],
            self.receiver_m[sel], self.wavelength_m[sel], lay.window_s)
        h[j] = f
        for t in terms:
            t[j] = 0.0
        clock_col[j] = -(np.einsum("ij,ij->i", g_s, dq_s) + np.einsum("ij,ij->i", g_e, dq_e)) / step
        return h - self.doppler_hz[idx], tuple(terms), clock_col, (j, [t[:, :d] for t in t_s + t_e])

    def _motion_links(self) -> LinkRows:
        """The whitened motion links, ``[B_0 \\; B_1] = R_q [-F \\; I]`` on ``x_k, x_{k+1}``
        (rows ``m + k 2 d`` of :meth:`linearize`), the same for every link; kept."""
        if "links" not in self._motion_cache:
            cov = self.motion.process_covariance(self.grid.step_s, self.dim)
            # R^T R = Q^{-1}: R = inverse of the transposed lower Cholesky factor.
            R = np.linalg.inv(np.linalg.cholesky(cov))
            F = self.motion.transition(self.grid.step_s, self.dim)
            self._motion_cache["links"] = LinkRows(-R @ F, R, self.n_states, self.n_measurements)
        return self._motion_cache["links"]

    def _motion_system(self):
        """Constant whitened motion Jacobian (sparse) for all links, and ``R_q``.

        Built for the sparse :meth:`linearize` only (free clock offsets, tests),
        and not kept: a long track's links are 7 MB, and the banded solvers
        read them as :class:`~dtrack.backend.banded.LinkRows`."""
        links = self._motion_links()
        blk0, blk1, R = links.B0, links.B1, links.B1
        d, s, n = self.dim, self.state_size, self.n_states
        if n > 1:
            # the same entries as one loop over the links would give, built at once
            # (a loop of small arrays per link was most of a long flight's linearisation)
            rr, cc = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
            r0 = (np.arange(n - 1) * s)[:, None, None]
            rows = np.stack([r0 + rr.ravel()[None, None], r0 + rr.ravel()[None, None]], axis=1)
            cols = np.stack([r0 + cc.ravel()[None, None], r0 + s + cc.ravel()[None, None]], axis=1)
            vals = np.broadcast_to(np.stack([blk0.ravel(), blk1.ravel()])[None, :, None], rows.shape)
            # the axes do not mix (half the entries of each block are exact zeros): not
            # storing them halves the motion rows of every linearisation, its normal
            # matrix and leverages, with the same sums
            nz = (vals != 0).ravel()
            A = sp.csr_matrix((vals.ravel()[nz], (rows.ravel()[nz], cols.ravel()[nz])),
                              shape=((n - 1) * s, n * s))
        else:
            A = sp.csr_matrix((0, n * s))
        return A, R

    def information(self, A) -> BandedInformation:
        r"""``H = A^T A`` of :meth:`linearize`'s ``A``, banded (no free clock offsets).

        The Doppler and prior rows are summed
        (:meth:`~dtrack.backend.banded.BandedInformation.from_jacobian`); the
        motion rows are the same at every linearisation and for every link,
        ``[B_0 \; B_1]`` on ``x_k, x_{k+1}`` with ``B_0 = -R_q F``,
        ``B_1 = R_q``, so their part is the chain of blocks
        ``B_0^T B_0`` (first state), ``B_0^T B_0 + B_1^T B_1``,
        ``B_1^T B_1`` (last state) and ``B_0^T B_1`` above the diagonal
        (:meth:`~dtrack.backend.banded.BandedInformation.add_chain`): the
        motion rows, more than half of the rows, are not summed again.
        """
        if self.n_clock:
            raise ValueError("Problem.information: free clock offsets couple every state (not banded)")
        if isinstance(A, BlockJacobian):
            return A.information()  # (its links are the chain)
        m, k = self.n_measurements, max(self.n_states - 1, 0) * self.state_size
        chain = self._motion_links().chain()
        rows = np.ones(A.shape[0], dtype=bool)
        rows[m:m + k] = False
        info = BandedInformation.from_jacobian(A, rows=rows, min_bandwidth=chain_bandwidth(*chain))
        return info.add_chain(*chain)

    def linearize(self, x, priors=()):
        """Whitened Jacobian, whitened residual and cost at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n, 2 d)
        priors : sequence of (k, mean (2 d,), covariance (2 d, 2 d))
            Gaussian priors on whole states.

        Returns
        -------
        A : scipy.sparse.csr_matrix, shape (rows, n 2 d + n_clock)
            The free clock offsets' columns after the states' (module doc).
        b : ndarray, shape (rows,)
            Such that the linearised cost is ``1/2 |A dx + b|^2``.
        cost : float
            The nonlinear cost at ``x`` (GTSAM's ``graph.error``).
        """
        d, s, n = self.dim, self.state_size, self.n_states
        m = self.n_measurements
        nc = self.n_clock
        terms, clock_col, interp, scale, b_meas, loss = self._whitened(x)
        lay = self.layout
        rows, cols, vals = [], [], []
        comp = np.arange(d)
        offsets = (0, d, 0, d)
        index = (lay.start_index, lay.start_index, lay.end_index, lay.end_index)
        for role in self._doppler_roles():
            rows.append(np.repeat(np.arange(m), d))
            cols.append((index[role][:, None] * s + offsets[role] + comp[None]).ravel())
            vals.append((terms[role] * scale[:, None]).ravel())
        if interp is not None:
            # interpolated windows: p, v of states a, a+1, b, b+1
            j, eight = interp
            for role, term in enumerate(eight):
                k = (lay.start_index[j] if role < 4 else lay.end_index[j]) + (role % 4) // 2
                rows.append(np.repeat(j, d))
                cols.append((k[:, None] * s + (role % 2) * d + comp[None]).ravel())
                vals.append((term * scale[j, None]).ravel())
        if nc:
            free = self.free_receivers
            column = np.full(len(self.site.receivers), -1)
            column[free] = n * s + np.arange(nc)
            mine = column[self.receiver_index] >= 0
            rows.append(np.flatnonzero(mine))
            cols.append(column[self.receiver_index[mine]])
            vals.append((clock_col * scale)[mine])
        width = n * s + nc
        A_meas = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                               shape=(m, width))
        A_mot, _ = self._motion_system()
        b_mot = self._motion_links().residual(x)
        if nc:
            A_mot = sp.hstack([A_mot, sp.csr_matrix((A_mot.shape[0], nc))], format="csr")
        blocks_A, blocks_b = [A_meas, A_mot], [b_meas, b_mot]
        cost = float(loss + 0.5 * b_mot @ b_mot)
        if nc:
            sc = float(self.config.clock_prior_std_s)
            blocks_A.append(sp.csr_matrix((np.full(nc, 1.0 / sc), (np.arange(nc), n * s + np.arange(nc))),
                                          shape=(nc, width)))
            bc = self.clocks[self.free_receivers] / sc
            blocks_b.append(bc)
            cost += 0.5 * float(bc @ bc)
        for k, Rp, bp in self._prior_rows(x, priors):
            Ap = sp.csr_matrix((Rp.ravel(), (np.repeat(np.arange(s), s),
                                             np.tile(k * s + np.arange(s), s))), shape=(s, width))
            blocks_A.append(Ap)
            blocks_b.append(bp)
            cost += 0.5 * float(bp @ bp)
        return sp.vstack(blocks_A, format="csr"), np.concatenate(blocks_b), cost

    def linearize_blocks(self, x, priors=()):
        """:meth:`linearize` with the Jacobian as block rows (no free clock offsets).

        The same entries, rows and residuals, as a
        :class:`~dtrack.backend.banded.BlockJacobian`: each Doppler's terms on
        the states of its window ends (an interpolated window's on the four
        states around them), the motion links as their constant blocks
        (:class:`~dtrack.backend.banded.LinkRows`) and each prior on its
        state.  The banded solvers read it directly (the band, ``A^T b``, the
        leverages), so no sparse matrix is built: that was about a third of
        a small re-solve's time, and on a long track a copy of the Jacobian
        and of the motion links beside the band.

        Returns
        -------
        A : BlockJacobian, shape (rows, n 2 d)
        b : ndarray, shape (rows,)
        cost : float
            As :meth:`linearize`.
        """
        if self.n_clock:
            raise ValueError("Problem.linearize_blocks: free clock offsets couple every state (not banded)")
        d, s, n = self.dim, self.state_size, self.n_states
        m = self.n_measurements
        terms, _, interp, scale, b_meas, loss = self._whitened(x)
        lay = self.layout
        # slot 0: the start's state [p, v], slot 1: the end's
        values = np.empty((m, 2, s))
        for role in range(4):
            values[:, role // 2, (role % 2) * d:(role % 2 + 1) * d] = terms[role] * scale[:, None]
        present = np.zeros((2, s), dtype=bool)
        for role in self._doppler_roles():
            present[role // 2, (role % 2) * d:(role % 2 + 1) * d] = True
        states = np.column_stack([lay.start_index, lay.end_index])
        rows = np.arange(m)
        groups = []
        if interp is not None:
            j, eight = interp
            plain = np.ones(m, dtype=bool)
            plain[j] = False
            rows, states, values = rows[plain], states[plain], values[plain]
            # p, v of states a, a+1, b, b+1 (the order of ``eight``)
            a, e = lay.start_index[j], lay.end_index[j]
            four = np.empty((len(j), 4, s))
            for role, term in enumerate(eight):
                four[:, role // 2, (role % 2) * d:(role % 2 + 1) * d] = term * scale[j, None]
            groups.append(BlockRows(j, np.column_stack([a, a + 1, e, e + 1]), four, s))
        groups.insert(0, BlockRows(rows, states, values, s, present))
        links = self._motion_links()
        groups.append(links)
        b_mot = links.residual(x)
        blocks_b = [b_meas, b_mot]
        cost = float(loss + 0.5 * b_mot @ b_mot)
        row = m + len(b_mot)
        for k, Rp, bp in self._prior_rows(x, priors):
            groups.append(BlockRows(row + np.arange(s), np.full((s, 1), k), Rp[:, None, :], s))
            blocks_b.append(bp)
            cost += 0.5 * float(bp @ bp)
            row += s
        return BlockJacobian(groups, (row, n * s)), np.concatenate(blocks_b), cost

    def _whitened(self, x):
        """The Doppler terms at ``x`` and their whitening (:meth:`linearize`).

        Returns
        -------
        terms, clock_col, interp : as :meth:`_all_residuals`
        scale : ndarray, shape (m,)
            ``sqrt(w) / sigma``: a row of the whitened Jacobian is the terms times it.
        b : ndarray, shape (m,)
            The whitened residuals ``sqrt(w) r``.
        loss : float
            ``sum rho(r)``.
        """
        err, terms, clock_col, interp = self._all_residuals(x)
        r = err / self.sigma_hz
        w, loss = robust_weight_and_loss(r, self.config.robust, self.config.robust_k)
        return terms, clock_col, interp, np.sqrt(w) / self.sigma_hz, np.sqrt(w) * r, loss.sum()

    def _doppler_roles(self) -> list:
        """Which terms of :meth:`doppler_residuals` the Jacobian holds (0: ``d/dp_start``,
        1: ``d/dv_start``, 2: ``d/dp_end``, 3: ``d/dv_end``): a window end's velocity
        only where some end lies off its state (the term is zero on it), no end
        for instantaneous Dopplers."""
        lay = self.layout
        out = []
        for role in range(4):
            if role in (1, 3) and lay.window_s != 0:
                off = lay.start_offset_s if role == 1 else lay.end_offset_s
                if not np.any(off):
                    continue
            if role >= 2 and lay.window_s == 0:
                continue
            out.append(role)
        return out

    @staticmethod
    def _prior_rows(x, priors):
        """Each prior's whitened rows ``(k, R_p, R_p (x_k - mean))``, ``R_p^T R_p = cov^{-1}``."""
        for k, mean, cov in priors:
            Rp = np.linalg.inv(np.linalg.cholesky(np.asarray(cov, dtype=float)))
            yield k, Rp, Rp @ (x[k] - np.asarray(mean, dtype=float))

    def curvature_rows(self, b):
        """Per row of :meth:`linearize_blocks` (or :meth:`linearize`) at some ``x``
        with residuals ``b``: the factor ``c`` that makes ``A^T diag(c) A`` the
        Gauss-Newton curvature of the robust cost itself instead of the IRLS one
        (:func:`robust_curvature_ratio` on the Doppler rows, the first
        ``n_measurements``; 1 on the quadratic rows after them: links, priors,
        clock priors).  None when the loss has no such ratio.
        """
        c = robust_curvature_ratio(b[:self.n_measurements], self.config.robust, self.config.robust_k)
        if c is None:
            return None
        return np.concatenate([c, np.ones(len(b) - len(c))])

    def cost(self, x, priors=()) -> float:
        """The nonlinear cost at ``x`` without forming Jacobians."""
        err, _ = self.doppler_residuals(x)
        _, loss = robust_weight_and_loss(err / self.sigma_hz, self.config.robust,
                                         self.config.robust_k)
        b_mot = self._motion_links().residual(x)
        cost = float(loss.sum() + 0.5 * b_mot @ b_mot)
        if self.n_clock:
            bc = self.clocks[self.free_receivers] / float(self.config.clock_prior_std_s)
            cost += 0.5 * float(bc @ bc)
        # the priors' whitened rows as the linearisations have them, so that a
        # linearisation's cost is this cost bit for bit with priors too
        # (lm_steps hands an accepted trial's linearisation on)
        for _, _, bp in self._prior_rows(x, priors):
            cost += 0.5 * float(bp @ bp)
        return cost

    # --------------------------------------------------- spans of the problem

    def select(self, keep, grid: StateGrid | None = None) -> "Problem":
        """The measurements where the boolean mask ``keep`` is true, on ``grid``
        (this problem's by default; state indices unchanged)."""
        lay = self.layout
        layout = WindowLayout(lay.start_index[keep], lay.end_index[keep], lay.start_offset_s[keep],
                              lay.end_offset_s[keep], lay.window_s)
        per = {name: getattr(self, name)[keep] for name in ("noise_sigma_hz", "vertical_gain")
               if getattr(self, name) is not None}
        return replace(self, grid=self.grid if grid is None else grid, layout=layout, **per,
                       t_s=self.t_s[keep], doppler_hz=self.doppler_hz[keep], sigma_hz=self.sigma_hz[keep],
                       receiver_index=self.receiver_index[keep], illuminator_m=self.illuminator_m[keep],
                       receiver_m=self.receiver_m[keep], wavelength_m=self.wavelength_m[keep])

    def subset(self, t_max_s: float) -> "Problem":
        """The problem restricted to measurements stamped up to ``t_max_s``
        (the grid cut after the last state they touch)."""
        keep = self.true_t_s <= t_max_s + 1e-9
        last = self.layout.end_index + self.interpolated  # an interpolated end needs the next state
        n = int(last[keep].max()) + 1 if keep.any() else 1
        return self.select(keep, StateGrid(self.grid.t0_s, self.grid.step_s, n))

    def shifted(self, states: int) -> "Problem":
        """The same measurements with state ``k`` renumbered ``k + states``.

        The grid's origin moves back by ``states`` steps and its length grows
        by as much (``states < 0`` drops the first ``-states`` states, which no
        measurement of the result may touch).
        """
        lay = self.layout
        layout = WindowLayout(lay.start_index + states, lay.end_index + states, lay.start_offset_s,
                              lay.end_offset_s, lay.window_s)
        grid = StateGrid(self.grid.t0_s - states * self.grid.step_s, self.grid.step_s, self.grid.n + states)
        return replace(self, grid=grid, layout=layout)

    def from_state(self, k_first: int) -> "Problem":
        """The measurements whose windows start at or after state ``k_first``,
        on the grid from ``k_first`` on, re-indexed from 0."""
        return self.select(self.layout.start_index >= k_first).shifted(-k_first)

    def doppler_factors_of(self, measurements: DopplerMeasurements, x=None, stacked: bool = False) -> list:
        """GTSAM factors of further measurements on this problem's grid
        (``stacked``: as :meth:`stacked_doppler_factors`).

        Their windows may end past the grid's last state (a live tracker adds
        states as it goes): state indices are not clipped to the grid.  With
        a vertical motion their sigmas are made at the states ``x`` (which
        must hold their windows' states; without ``x``, noise alone).
        """
        unbounded = StateGrid(self.grid.t0_s, self.grid.step_s, UNBOUNDED_STATES)
        layout = layout_windows(unbounded, measurements.t_s, self.config.window_s)
        rows = _measurement_rows(self.site, measurements)
        noise = np.full(len(measurements), self.noise_sigma[0])
        view = replace(self, layout=layout, t_s=measurements.t_s, doppler_hz=measurements.doppler_hz,
                       sigma_hz=noise, noise_sigma_hz=None, vertical_gain=None, **rows)
        if x is not None and view.has_vertical:
            view = view.with_vertical(x)
        if stacked:
            return view.stacked_doppler_factors()
        return [view.doppler_factor(i) for i in range(len(measurements))]


#: Length of the grid that :meth:`Problem.doppler_factors_of` lays windows on:
#: large enough never to clip an index.
UNBOUNDED_STATES = 1 << 40


def _measurement_rows(site: Site, measurements: DopplerMeasurements) -> dict:
    """The per-measurement geometry of :class:`Problem`, in its field names."""
    i = measurements.receiver_indices(site.receiver_ids)
    arrays = site.receiver_arrays()
    return {"receiver_index": i, "illuminator_m": arrays.illuminator_m[i], "receiver_m": arrays.receiver_m[i],
            "wavelength_m": arrays.wavelength_m[i]}


def build_problem(site: Site, measurements: DopplerMeasurements, config: BackendConfig,
                  step_s: float | None = None, clock_s=None, clock_free=None) -> Problem:
    """Lay a case's Dopplers out on a state grid.

    With ``clock_s`` (per receiver, s; how far each clock runs ahead) the
    grid covers and the windows are laid out at the true instants
    ``t - clock_s[receiver]``; ``clock_free`` (per receiver, bool) makes
    those offsets variables (:meth:`Problem.with_clock`).

    Raises
    ------
    UnobservableError
        3-D with fewer than four receivers (see :func:`check_observable`), or
        no measurements.
    """
    dim = check_observable(site)
    if len(measurements) == 0:
        raise InsufficientDataError("no Doppler measurements to track")
    step_s = config.step_s if step_s is None else step_s
    t = instants_s(measurements.t_s)
    if len(t) < 2:
        raise InsufficientDataError(
            f"Dopplers at one instant only (t = {t[0]:.6g} s): tracking needs at least two")
    gaps = np.diff(t)
    if len(gaps) and gaps.max() > config.max_gap_s:
        # a grid across the gap would fill it with states: memory by the
        # stamps' arithmetic, not by the data (the tracker splits segments)
        i = int(np.argmax(gaps))
        raise UnobservableError(
            f"Dopplers with a gap of {gaps[i]:.6g} s after t = {t[i]:.6g} s, longer than max_gap_s = "
            f"{config.max_gap_s:g} s: one problem covers one segment (dtrack.backend.tracker splits them)")
    if step_s is None:
        step_s = infer_step_s(measurements.t_s, measurements.receiver)
    rows = _measurement_rows(site, measurements)
    true_t = measurements.t_s
    if clock_s is not None:
        clock_s = np.asarray(clock_s, dtype=float).copy()
        true_t = measurements.t_s - clock_s[rows["receiver_index"]]
    grid = make_state_grid(true_t, config.window_s, step_s)
    bracket = None if clock_free is None else np.asarray(clock_free, dtype=bool)[rows["receiver_index"]]
    layout = layout_windows(grid, true_t, config.window_s, bracket=bracket)
    sigma = np.full(len(measurements), effective_sigma_hz(config, grid.step_s))
    vertical = (VerticalMotion(config.vertical_speed_std_mps, config.vertical_tau_s)
                if dim == 2 and config.vertical_speed_std_mps > 0 else None)
    return Problem(site=site, dim=dim, grid=grid, layout=layout, t_s=measurements.t_s.copy(),
                   doppler_hz=measurements.doppler_hz.copy(), sigma_hz=sigma,
                   motion=ConstantVelocity(config.accel_psd_m2ps3), config=config, clock_s=clock_s,
                   clock_free=None if clock_free is None else np.asarray(clock_free, dtype=bool),
                   vertical=vertical, **rows)
