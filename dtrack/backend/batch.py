r"""Batch reference: the whole graph solved at once, with its marginal covariances.

Levenberg-Marquardt is driven from Python on a Python-owned state array
(``gtsam/notes``: GTSAM's own LM hands every CustomFactor callback a copy of
all Values, O(n^2) in the track length).  Each iteration linearises the same
graph (:meth:`dtrack.backend.graph.Problem.linearize_blocks`, one vectorised pass, as block
rows that the banded solver reads with no sparse matrix built),
solves the damped normal equations

.. math::

    (A^T A + \lambda D)\,\delta = -A^T b, \qquad D = \mathrm{diag}(A^T A) + 10^{-9} I

by a banded Cholesky (:mod:`dtrack.backend.banded`; a sparse LU where free
clock offsets couple every state), and accepts ``x + delta`` when the cost falls (then
``lambda /= 10``) or raises ``lambda *= 10``.  Free clock offsets
(:class:`~dtrack.backend.graph.Problem`) are variables after the states;
their receivers' windows are interpolated between states (continuous in
the offsets), and :func:`solve_with_clocks` takes Newton steps on the
offsets' profile cost, the track re-solved by this LM at each.  It stops when the relative
cost decrease is below ``1e-9`` or a step is below ``1e-7`` of the state.

The covariance is that of the Gauss-Newton approximation at the solution,
the diagonal blocks of the inverse information of the graph linearised at
the optimum (:func:`marginal_covariances`, from the same banded factor:
linear in the track in time and memory; equal to ``gtsam.Marginals``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from dtrack.backend.banded import (BandedInformation, BlockJacobian, SingularInformation, release_freed_memory,
                                   single_threaded_blas)
from dtrack.backend.graph import Problem
from dtrack.backend.slices import drain, lm_units
from dtrack.errors import NumericalError
from factors import P, V


@dataclass
class Solution:
    """Result of a Levenberg-Marquardt solve.

    Attributes
    ----------
    x : ndarray, shape (n, 2 d)
        States ``[p, v]`` on the problem's grid.
    cost : float
        Final cost (GTSAM's ``graph.error``).
    initial_cost : float
    iterations : int
    converged : bool
        Stopped on a tolerance (not on the iteration limit or a damping blow-up).
    clock_s : ndarray, shape (n_receivers,), or None
        Every receiver's clock offset at the solution, s, when some were
        variables (the problem at the solution is :meth:`problem_of`).
    """

    x: np.ndarray
    cost: float
    initial_cost: float
    iterations: int
    converged: bool
    clock_s: np.ndarray | None = None

    def problem_of(self, problem: Problem) -> Problem:
        """``problem`` laid out for this solution's clock offsets (itself when none were solved)."""
        return problem if self.clock_s is None else problem.with_clock(self.clock_s).relaid()



def levenberg_marquardt(problem: Problem, x0, *, priors=(), max_iterations: int = 50,
                        relative_tol: float = 1e-9, lambda0: float = 1e-4) -> Solution:
    """Minimise the problem's cost from ``x0`` (see module doc); blocking.

    The iterations are those of :func:`lm_steps`, run to the end (free clock
    offsets: :func:`solve_with_clocks`).
    """
    if problem.n_clock:
        return solve_with_clocks(problem, x0, priors=priors, max_iterations=max_iterations,
                                 relative_tol=relative_tol, lambda0=lambda0)
    return drain(lm_steps(problem, x0, priors=priors, max_iterations=max_iterations,
                          relative_tol=relative_tol, lambda0=lambda0))


def lm_steps(problem: Problem, x0, *, priors=(), max_iterations: int = 50,
             relative_tol: float = 1e-9, lambda0: float = 1e-4, curvature: str = "irls"):
    r"""Levenberg-Marquardt (module doc) as a generator of work.

    Yields the work units (:func:`dtrack.backend.slices.lm_units`) of each
    linearisation and of each trial step (damped solve and cost; without free
    clock offsets the trial's linearisation, which an accepted trial hands on) just done,
    and returns the :class:`Solution`.  Its numbers do not depend on how it
    is run: :func:`levenberg_marquardt` drains it in one go, the online
    tracker a bounded number of units per step (:class:`~dtrack.backend.slices.Sliced`).

    ``curvature``: ``"irls"`` solves with ``H = A^T A = J^T W J`` (the robust
    loss's weights fixed within an iteration: linear convergence where many
    rows are clipped, about 18 % of Gaussian rows for Huber's k = 1.345).
    ``"exact"`` uses the Gauss-Newton curvature of the robust cost itself,
    ``H = A^T diag(c) A`` (:meth:`Problem.curvature_rows`; Huber: the
    clipped rows' ``rho'' = 0`` leave ``H``), from the first iteration
    whose clipped rows are those of the linearisation before it (the
    active set has settled: Newton's step on a piecewise quadratic); before
    that, and for the rest of the solve once such a step is not accepted
    or its system is singular, the IRLS one at the same damping.  The
    gradient ``A^T b`` is exact either way, so both descend to the same
    minimum (to the tolerances); a loss without the ratio (Cauchy) stays IRLS.
    """
    if curvature not in ("irls", "exact"):
        raise ValueError(f"lm_steps: unknown curvature {curvature!r}")
    units = lm_units(problem.n_states)
    x = np.array(x0, dtype=float)
    if not np.all(np.isfinite(x)):
        raise NumericalError(f"Levenberg-Marquardt: the start holds non-finite states "
                             f"({int((~np.isfinite(x)).any(axis=1).sum())} of {len(x)})")
    linearize = _linearizer(problem)
    # The banded linearisation's cost is problem.cost's, bit for bit (the same
    # residuals, losses, links and prior rows): a trial is then linearised at once, and
    # an accepted one is the next iteration's linearisation (one prediction of the
    # Dopplers per iteration, not two).  The units stay those of a trial and of a
    # linearisation, so a sliced run adopts its result at the same step.
    ahead = not problem.n_clock
    A, b, cost = linearize(x, priors)
    yield units
    if not np.isfinite(cost):
        raise NumericalError("Levenberg-Marquardt: the cost at the start is not finite")
    initial = cost
    lam = lambda0
    converged = False
    it = 0
    exact = curvature == "exact"
    clipped = None
    for it in range(1, max_iterations + 1):
        factor = problem.curvature_rows(b) if exact else None
        # the exact curvature once the clipped rows are those of the last linearisation
        newton = factor is not None and clipped is not None and np.array_equal(factor, clipped)
        clipped = factor
        system = _NormalEquations(A, problem, factor if newton else None)
        if it == 1:
            release_freed_memory(system.nbytes)  # a long track: big arrays unmapped when freed from now on
        g = system.gradient(b)
        del A  # (the system holds it)
        diag = system.diagonal() + 1e-9
        accepted = False
        while lam < 1e12:
            try:
                delta = system.solve_damped(lam * diag, -g)
            except (RuntimeError, np.linalg.LinAlgError):
                if system.row_factor is not None:  # (singular without the clipped rows)
                    exact = False
                    system = system.irls()
                    diag = system.diagonal() + 1e-9
                else:
                    lam *= 10
                yield units
                continue
            trial = x + delta.reshape(x.shape)
            if ahead:
                at_trial = linearize(trial, priors)
                trial_cost = at_trial[2]
            else:
                trial_cost = problem.cost(trial, priors)
            yield units
            if np.isfinite(trial_cost) and trial_cost <= cost:
                accepted = True
                break
            at_trial = None
            if system.row_factor is not None:
                # a rejected step on the exact curvature: far from the minimum the
                # clipped rows' (zero) curvature understates the cost's; IRLS from
                # here on, at the same damping
                exact = False
                system = system.irls()
                diag = system.diagonal() + 1e-9
                continue
            lam *= 10
        freed = system.nbytes
        del system  # the next linearisation's band replaces it (one band alive at a time)
        release_freed_memory(freed)
        if not accepted:
            converged = True  # no descent direction left at any damping: a minimum
            break
        step = np.abs(delta).max()
        decrease = (cost - trial_cost) / max(cost, 1e-300)
        x, cost = trial, trial_cost
        lam = max(lam / 10, 1e-12)
        if decrease < relative_tol or step < 1e-7 * (1 + np.abs(x).max()):
            converged = True
            break
        A, b, cost = at_trial if ahead else linearize(x, priors)
        at_trial = None
        yield units
    return Solution(x, cost, initial, it, converged)


def _linearizer(problem: Problem):
    """The linearisation the solvers use: block rows where the information is
    banded (:meth:`Problem.linearize_blocks`: no sparse matrix built), the
    sparse Jacobian where free clock offsets couple every state."""
    return problem.linearize if problem.n_clock else problem.linearize_blocks


class _NormalEquations:
    """``H = A^T A`` of one linearisation and its damped solves.

    Without free clock offsets ``H`` is banded (:mod:`dtrack.backend.banded`,
    :meth:`Problem.information`: a banded Cholesky, O(n u^2) time).  Each
    solve factors a band in place and a retry (a larger damping) sums the
    band from ``A`` again, so one band and ``A`` are all it holds (a copy of
    the band per trial doubled the peak of a long flight's smoothing).  The
    offsets' columns couple every state they see, so with them a sparse LU.
    """

    def __init__(self, A, problem: Problem, row_factor=None):
        self._A = A
        self.row_factor = row_factor
        # H = A^T diag(row_factor) A (lm_steps' curvature), the gradient A^T b
        self._A_H = A if row_factor is None else (
            A.row_scaled(np.sqrt(row_factor)) if isinstance(A, BlockJacobian)
            else sp.diags(np.sqrt(row_factor)) @ A)
        self._problem = problem
        self._band = self._H = None
        if problem.n_clock:
            self._H = (self._A_H.T @ self._A_H).tocsc()
            self._diagonal = self._H.diagonal()
        else:
            self._band = problem.information(self._A_H)
            self._diagonal = self._band.diagonal()
        #: what it holds (the Jacobian and the band or the sparse H), bytes
        self.nbytes = (A.nbytes if isinstance(A, BlockJacobian) else A.data.nbytes + A.indices.nbytes
                       + A.indptr.nbytes) + (self._band.ab.nbytes if self._band is not None
                                             else self._H.data.nbytes + self._H.indices.nbytes)

    def irls(self) -> "_NormalEquations":
        """The same linearisation with ``H = A^T A`` (no row factor)."""
        return _NormalEquations(self._A, self._problem)

    def diagonal(self) -> np.ndarray:
        return self._diagonal

    def gradient(self, b) -> np.ndarray:
        """``A^T b``."""
        return self._A.rmatvec(b) if isinstance(self._A, BlockJacobian) else self._A.T @ b

    def solve_damped(self, damping, rhs) -> np.ndarray:
        """``(H + diag(damping))^{-1} rhs``; raises LinAlgError or RuntimeError when singular."""
        if self._H is not None:
            return spla.splu(self._H + sp.diags(damping, format="csc"), permc_spec="COLAMD").solve(rhs)
        band = self._band if self._band is not None else self._problem.information(self._A_H)
        self._band = None
        return band.solve_damped(damping, rhs, overwrite=True)


#: Newton steps on the clock offsets' profile at most (:func:`solve_with_clocks`).
PROFILE_STEPS = 15


def _profile_gradient(problem: Problem, clock, x, priors=()):
    """Gradient and Gauss-Newton Hessian of the offsets' profile at the track ``x``
    (solved for ``clock``), and ``Y = H_xx^{-1} [H_xc, g_x]`` (:func:`solve_with_clocks`)."""
    nx, nc = np.size(x), problem.n_clock
    A, b, _ = problem.with_clock(clock).relaid().linearize(x, priors)
    H = (A.T @ A).tocsc()
    g = A.T @ b
    H_xc = H[:nx, nx:].toarray()
    Y = spla.splu(H[:nx, :nx].tocsc(), permc_spec="COLAMD").solve(np.column_stack([H_xc, g[:nx]]))
    S = H[nx:, nx:].toarray() - H_xc.T @ Y[:, :nc]
    return g[nx:] - H_xc.T @ Y[:, nc], S, Y


def profile_information(problem: Problem, x, *, priors=(), max_iterations: int = 50,
                        step_s: float | None = None) -> np.ndarray:
    """The exact Hessian of the clock offsets' profile cost at a solution, by differences.

    The Gauss-Newton Hessian of the profile (the Schur complement ``S``)
    leaves out ``sum r_i d^2 r_i / dd^2``, which is not small here: moving a
    window in time reads the fitted track's acceleration, whose noise (the
    states absorb part of the Doppler noise) couples to the residuals.  On
    simulated 1 Hz cases ``S`` overstated the information up to sevenfold
    (an offset 8 sigma from the truth).  So the information is the central
    difference of the profile gradient (the track re-solved at ``d -+ h``
    per offset, ``h`` one grid step): ``2 n_clock`` re-solves.

    Returns
    -------
    ndarray, shape (n_clock, n_clock)
        Symmetrised; not necessarily positive definite (a flat or bumpy profile).
    """
    free = problem.free_receivers
    nc = len(free)
    h = problem.grid.step_s if step_s is None else float(step_s)
    held = replace(problem, clock_free=None, clock_interp=problem.clock_free)
    clock = problem.clocks
    info = np.zeros((nc, nc))
    for j in range(nc):
        grads = []
        for sign in (+1, -1):
            c = clock.copy()
            c[free[j]] += sign * h
            pr = held.with_clock(c).relaid()
            xs = levenberg_marquardt(pr, x, priors=priors, max_iterations=max_iterations).x
            grads.append(_profile_gradient(problem, c, xs, priors)[0])
        info[:, j] = (grads[0] - grads[1]) / (2 * h)
    return 0.5 * (info + info.T)


def solve_with_clocks(problem: Problem, x0, *, priors=(), max_iterations: int = 50, **lm) -> Solution:
    """The joint minimum of the track and the free clock offsets.

    A joint Levenberg-Marquardt crawled along the valley where an offset
    trades off against the track (80 iterations for 0.1 s), so the offsets
    take Newton steps on their profile cost instead (variable projection):
    at the track solved for the current offsets (LM on the same model with
    the offsets held), the profile's gradient and Gauss-Newton Hessian are
    those of the offsets with the states eliminated,
    ``g_c - H_cx H_xx^{-1} g_x`` and ``S = H_cc - H_cx H_xx^{-1} H_xc``; ``S``
    overstates the profile's curvature (:func:`profile_information`), so it
    only starts a BFGS update from the gradients of the steps taken.  The
    step ``-B^{-1} g`` (at most 10 ``clock_search_step_s`` per offset,
    halved until the profile cost falls) is taken and the track re-solved,
    until the offsets move by less than a microsecond or
    :data:`PROFILE_STEPS` steps.

    Returns
    -------
    Solution
        With ``clock_s``; :meth:`Solution.problem_of` lays the problem out at them.
    """
    cfg = problem.config
    free = problem.free_receivers
    nc, nx = len(free), np.size(x0)
    sc = float(cfg.clock_prior_std_s)
    # the same model with the offsets held: the track is solved on it for given offsets
    held = replace(problem, clock_free=None, clock_interp=problem.clock_free)

    iterations = [0]

    def track(clock, start):
        pr = held.with_clock(clock).relaid()
        sol = levenberg_marquardt(pr, start, priors=priors, max_iterations=max_iterations, **lm)
        iterations[0] += sol.iterations
        return sol.x, sol.cost + 0.5 * float(np.sum((clock[free] / sc) ** 2))

    clock = problem.clocks.copy()
    x, cost = track(clock, np.array(x0, dtype=float))
    initial = cost
    converged = False
    limit = 10 * cfg.clock_search_step_s
    B = last = None
    for _ in range(PROFILE_STEPS):
        try:
            grad, S, Y = _profile_gradient(problem, clock, x, priors)
        except RuntimeError:
            accepted = False
            break
        # BFGS on the profile from the Gauss-Newton S: S overstates the curvature (see
        # profile_information), and steps by S alone converged only linearly (19 steps)
        if B is None:
            B = S
        elif last is not None:
            s_, y_ = last[0], grad - last[1]
            if y_ @ s_ > 1e-12 * np.linalg.norm(y_) * np.linalg.norm(s_):
                Bs = B @ s_
                B = B + np.outer(y_, y_) / (y_ @ s_) - np.outer(Bs, Bs) / (s_ @ Bs)
        S = B
        step = -np.linalg.lstsq(S, grad, rcond=None)[0]
        step *= min(1.0, limit / max(np.abs(step).max(), 1e-300))
        accepted = False
        for _ in range(8):
            trial = clock.copy()
            trial[free] += step
            # the states follow the offsets to first order: a better start for the track
            x0 = x - (Y[:, :nc] @ step).reshape(x.shape)
            x_try, c_try = track(trial, x0)
            if c_try < cost:
                accepted = True
                break
            step = step / 2
        if not accepted:
            break
        clock, x, cost = trial, x_try, c_try
        last = (step, grad)
        if np.abs(step).max() < 1e-6:
            converged = True
            break
    else:
        converged = False
    if not accepted:
        converged = True  # no step lowers the profile: a minimum
    return Solution(x, cost, initial, iterations[0], converged, clock.copy())


@single_threaded_blas
def marginal_covariances(problem: Problem, x, *, priors=(), states=None, with_clock: bool = False,
                         clock_information=None):
    """Position and velocity marginal covariances at ``x``, in time linear in the track.

    The Gauss-Newton information ``H = A^T A`` of the graph linearised at
    ``x`` (:meth:`Problem.linearize`, the system the solver used) couples
    state ``k`` only with the states of its windows and links, so it is
    banded; its banded Cholesky and Takahashi's equations give the diagonal
    blocks of its inverse in one backward sweep
    (:meth:`dtrack.backend.banded.BandedCholesky.diagonal_blocks`):
    O(n u^2) time and ``(u + 1) n`` memory for a band of ``u``, where
    ``gtsam.Marginals`` over the whole graph grew faster than the track
    (:func:`gtsam_marginal_covariances` gives the same numbers; a test
    compares them).

    Free clock offsets couple every state they see: with ``H_xx`` the
    states' block (banded as above), ``H_xc`` their coupling to
    the offsets, ``Y = H_xx^{-1} H_xc`` (the same Cholesky, ``n_clock``
    right-hand sides) and the Schur complement ``S = H_cc - H_xc^T Y``, the
    offsets' covariance is ``S^{-1}`` and each state's block grows by
    ``Y_k S^{-1} Y_k^T`` (the blocks of the inverse of the arrow matrix):
    a track whose offsets are uncertain says so.  ``clock_information``
    (the offsets' profile information, :func:`profile_information`) replaces
    ``S`` there when given: the offsets' covariance is its inverse (infinite
    where it is not positive definite) and the states' blocks grow by
    ``Y_k S_p^{-1} Y_k^T``.

    Returns
    -------
    ndarray, shape (len(states), 2 d, 2 d)
        Joint covariance of ``[p_k, v_k]`` per state.
    clock_covariance : ndarray, shape (n_clock, n_clock)
        With ``with_clock``: of the free offsets (``problem.free_receivers`` order), s^2.

    Raises
    ------
    NumericalError
        ``H`` is not positive definite: the data do not determine the track
        (the message gives the time where the elimination failed).
    """
    A, _, _ = _linearizer(problem)(x, priors)
    s, n = problem.state_size, problem.n_states
    nx, nc = n * s, problem.n_clock
    H_xc = H_cc = None
    if nc:
        A = A.tocsc()
        A_c = A[:, nx:]
        H_xc = (A[:, :nx].T @ A_c).toarray()
        H_cc = (A_c.T @ A_c).toarray()
        del A_c
    H = BandedInformation.from_jacobian(A, nx) if nc else problem.information(A)
    del A
    try:
        chol = H.cholesky(overwrite=True)
    except SingularInformation as exc:
        k = min(exc.index // s, n - 1)
        t_fail = float(problem.grid.t0_s + k * problem.grid.step_s)
        raise NumericalError(
            f"the Dopplers do not determine the track near t = {t_fail:.2f} s (the information "
            "matrix is singular there: too few or degenerate Dopplers, e.g. a dead receiver or a "
            "unit slip in the site)") from None
    del H
    Y = S_inv = report = None
    if nc:
        try:
            Y = chol.solve(H_xc)
            S = H_cc - H_xc.T @ Y if clock_information is None else np.asarray(clock_information, dtype=float)
            evals, evecs = np.linalg.eigh(0.5 * (S + S.T))
            if np.all(evals > 0):
                S_inv = report = (evecs / evals) @ evecs.T
            else:
                # a direction the profile does not curve up in: those offsets are not determined;
                # the states' covariance takes the Gauss-Newton part, the offsets' is infinite there
                S_inv = np.linalg.inv(H_cc - H_xc.T @ Y)
                report = S_inv.copy()
                bad = np.abs(evecs[:, evals <= 0]).max(axis=1) > 1e-3
                report[bad, :] = 0.0
                report[:, bad] = 0.0
                report[bad, bad] = np.inf
        except (RuntimeError, np.linalg.LinAlgError):
            raise NumericalError("the Dopplers do not determine the track and the clock offsets together "
                                 "(singular information)") from None
        S_inv = 0.5 * (S_inv + S_inv.T)
    states = np.arange(n) if states is None else np.asarray(list(states), dtype=int)
    out = chol.diagonal_blocks(s, states)
    freed = chol.cb.nbytes
    del chol
    release_freed_memory(freed)
    if Y is not None:
        Yk = Y.reshape(n, s, nc)[states]
        out += np.einsum("kic,cd,kjd->kij", Yk, S_inv, Yk)
    if not np.all(np.isfinite(out)):
        raise NumericalError("the track's covariance is not finite (singular information)")
    out = 0.5 * (out + np.swapaxes(out, 1, 2))
    if with_clock:
        return out, (report if report is not None else np.zeros((0, 0)))
    return out


@single_threaded_blas
def block_tridiagonal_marginals(diag, upper, n: int | None = None, keep=None):
    """Diagonal blocks of the inverse of a symmetric positive definite
    block-tridiagonal matrix, by Cholesky (a failed one says where).

    The matrix is laid into band storage at its actual bandwidth ``u`` (the
    largest distance of a nonzero from the diagonal: a track's information
    tiled in blocks of ``2 span`` states has a band of ``span + 1`` states,
    far inside the blocks), factored and swept backward by
    :mod:`dtrack.backend.banded` (Takahashi's equations), a window of
    ``S + u`` indices at a time.  Memory: the band, ``(u + 1) N S`` numbers
    (the sweep of ``D_i^{-1}``, ``W_i = D_i^{-1} B_i`` it replaces kept
    ``2 N S^2``); the ``S_i`` are handed to ``keep`` one at a time.  Each
    block is read once.

    Parameters
    ----------
    diag, upper : ndarray, shape (N, S, S) and (N - 1, S, S), or callables
        The blocks ``A_i`` and ``B_i = A[i, i+1]``, or functions of ``i``
        returning them (then ``n`` gives N).
    n : int, optional
    keep : callable, optional
        ``keep(i, S_i)``, called from the last block to the first; by
        default the ``S_i`` are returned as one array.

    Raises
    ------
    numpy.linalg.LinAlgError
        The matrix is not positive definite, not finite or singular to
        working precision (``"... block i"``: where the factorisation failed).
    """
    if not callable(diag):
        arrays = (diag, upper)
        n = len(arrays[0])
        diag, upper = (lambda i: arrays[0][i]), (lambda i: arrays[1][i])
    collected = None
    if keep is None:
        collected = [None] * n

        def keep(i, cov):
            collected[i] = cov
    size = np.asarray(diag(0)).shape[0]
    tri = np.subtract.outer(np.arange(size), np.arange(size))  # r - c
    u, ab = -1, None
    for i in range(n):
        # one pass: the band is the farthest nonzero (or non-finite entry) from the
        # diagonal so far, widened (the rows shifted) when a later block reaches further
        D = np.asarray(diag(i), dtype=float)
        B = np.asarray(upper(i), dtype=float) if i < n - 1 else None
        r, c = np.nonzero(D)
        need = int((c - r).max(initial=0))
        if B is not None:
            r, c = np.nonzero(B)
            need = max(need, int((size + c - r).max(initial=0)))
        if need > u:
            wider = np.zeros((need + 1, n * size), order="F")
            if ab is not None:
                wider[need - u:] = ab
            ab, u = wider, need
            rr, cc = np.nonzero((tri <= 0) & (tri >= -u))
            ur, uc = np.nonzero(size - tri <= u)
        o = i * size
        ab[u + rr - cc, o + cc] = D[rr, cc]
        if B is not None and len(ur):
            ab[u + ur - uc - size, o + size + uc] = B[ur, uc]
    try:
        chol = BandedInformation(ab).cholesky(overwrite=True)
    except SingularInformation as exc:
        raise np.linalg.LinAlgError(f"{exc.why} at block {exc.index // size}") from None
    del ab
    for start, _, sigma in chol.windows(size):
        cov = sigma[:size, :size]
        if not np.all(np.isfinite(cov)):
            raise np.linalg.LinAlgError(f"non-finite covariance at block {start // size}")
        keep(start // size, cov.copy())
    return None if collected is None else np.array(collected)


def gtsam_marginal_covariances(problem: Problem, x, *, priors=(), states=None) -> np.ndarray:
    """:func:`marginal_covariances` by ``gtsam.Marginals`` over the whole
    linearised graph (the reference the tests compare with)."""
    gfg = linear_graph(problem, x, priors)
    values = problem.values(x)
    marginals = gtsam.Marginals(gfg, values)
    states = range(problem.n_states) if states is None else states
    out = []
    for k in states:
        keys = gtsam.KeyVector([P(k), V(k)])
        out.append(marginals.jointMarginalCovariance(keys).fullMatrix())
    return np.array(out)


def linear_graph(problem: Problem, x, priors=()) -> gtsam.GaussianFactorGraph:
    """The whitened linearisation at ``x`` as a GTSAM Gaussian factor graph.

    Doppler rows come from the vectorised :meth:`Problem.linearize` (one
    JacobianFactor each, unit noise since whitened; a row on four keys, which
    only window ends off the grid produce, is linearised by its own factor);
    the motion links are GTSAM's native factors linearised at ``x``; each
    prior is a JacobianFactor on ``P(k), V(k)``.
    """
    A, b, _ = problem.linearize(x, ())
    A = A.tocsr()
    s, d, m = problem.state_size, problem.dim, problem.n_measurements
    values = problem.values(x)
    gfg = gtsam.GaussianFactorGraph()
    unit1 = gtsam.noiseModel.Unit.Create(1)
    for i in range(m):
        lo, hi = A.indptr[i], A.indptr[i + 1]
        blocks = {}
        for c, v in zip(A.indices[lo:hi], A.data[lo:hi]):
            k, j = divmod(int(c), s)
            key = P(k) if j < d else V(k)
            blocks.setdefault(key, np.zeros((1, d)))[0, j % d] += v
        items = list(blocks.items())
        rhs = np.array([-b[i]])
        if len(items) == 1:
            gfg.add(gtsam.JacobianFactor(items[0][0], items[0][1], rhs, unit1))
        elif len(items) == 2:
            gfg.add(gtsam.JacobianFactor(items[0][0], items[0][1], items[1][0], items[1][1],
                                         rhs, unit1))
        elif len(items) == 3:
            gfg.add(gtsam.JacobianFactor(items[0][0], items[0][1], items[1][0], items[1][1],
                                         items[2][0], items[2][1], rhs, unit1))
        else:
            gfg.push_back(problem.doppler_factor(i).linearize(values))
    motion = gtsam.NonlinearFactorGraph()
    for k in range(problem.n_states - 1):
        motion.add(problem.motion_factor(k))
    gfg.push_back(motion.linearize(values))
    unit = gtsam.noiseModel.Unit.Create(s)
    for k, mean, cov in priors:
        Rp = np.linalg.inv(np.linalg.cholesky(np.asarray(cov, dtype=float)))
        rhs = -Rp @ (x[k] - np.asarray(mean, dtype=float))
        gfg.add(gtsam.JacobianFactor(P(k), np.ascontiguousarray(Rp[:, :d]), V(k),
                                     np.ascontiguousarray(Rp[:, d:]), rhs, unit))
    return gfg


@dataclass
class BatchResult:
    """A batch solve with its covariances and timings."""

    solution: Solution
    covariance: np.ndarray  # (n, 2d, 2d)
    solve_s: float
    covariance_s: float
    #: Of the free clock offsets (``problem.free_receivers`` order), s^2; None when none are free.
    clock_covariance: np.ndarray | None = None


def solve_batch(problem: Problem, x0, *, priors=(), max_iterations: int = 50,
                covariances: bool = True) -> BatchResult:
    """LM from ``x0`` then the marginal covariances of every state."""
    t0 = time.perf_counter()
    sol = levenberg_marquardt(problem, x0, priors=priors, max_iterations=max_iterations)
    t1 = time.perf_counter()
    cov = clock_cov = None
    if covariances:
        pr = sol.problem_of(problem)
        # free clock offsets: their information from the profile itself (profile_information)
        info = profile_information(pr, sol.x, priors=priors, max_iterations=max_iterations) if pr.n_clock else None
        cov, clock_cov = marginal_covariances(pr, sol.x, priors=priors, with_clock=True, clock_information=info)
    t2 = time.perf_counter()
    return BatchResult(sol, cov, t1 - t0, t2 - t1, clock_cov if problem.n_clock else None)
