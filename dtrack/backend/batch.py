r"""Batch reference: the whole graph solved at once, covariances from ``gtsam.Marginals``.

Levenberg-Marquardt is driven from Python on a Python-owned state array
(``gtsam/notes``: GTSAM's own LM hands every CustomFactor callback a copy of
all Values, O(n^2) in the track length).  Each iteration linearises the same
graph (:meth:`dtrack.backend.graph.Problem.linearize`, one vectorised pass),
solves the damped normal equations

.. math::

    (A^T A + \lambda D)\,\delta = -A^T b, \qquad D = \mathrm{diag}(A^T A) + 10^{-9} I

with a sparse LU, and accepts ``x + delta`` when the cost falls (then
``lambda /= 10``) or raises ``lambda *= 10``.  It stops when the relative
cost decrease is below ``1e-9`` or a step is below ``1e-7`` of the state.

The covariance is that of the Gauss-Newton approximation at the solution:
``gtsam.Marginals`` of the graph linearised at the optimum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from dtrack.backend.graph import Problem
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
    """

    x: np.ndarray
    cost: float
    initial_cost: float
    iterations: int
    converged: bool


def levenberg_marquardt(problem: Problem, x0, *, priors=(), max_iterations: int = 50,
                        relative_tol: float = 1e-9, lambda0: float = 1e-4) -> Solution:
    """Minimise the problem's cost from ``x0`` (see module doc)."""
    x = np.array(x0, dtype=float)
    A, b, cost = problem.linearize(x, priors)
    initial = cost
    lam = lambda0
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        H = (A.T @ A).tocsc()
        g = A.T @ b
        diag = H.diagonal() + 1e-9
        accepted = False
        while lam < 1e12:
            damped = H + sp.diags(lam * diag, format="csc")
            try:
                delta = spla.splu(damped, permc_spec="COLAMD").solve(-g)
            except RuntimeError:
                lam *= 10
                continue
            trial = x + delta.reshape(x.shape)
            trial_cost = problem.cost(trial, priors)
            if np.isfinite(trial_cost) and trial_cost <= cost:
                accepted = True
                break
            lam *= 10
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
        A, b, cost = problem.linearize(x, priors)
    return Solution(x, cost, initial, it, converged)


def marginal_covariances(problem: Problem, x, *, priors=(), states=None) -> np.ndarray:
    """Position and velocity marginal covariances at ``x`` from ``gtsam.Marginals``.

    The graph is linearised at ``x`` (vectorised, the same system the solver
    used) and handed to ``gtsam.Marginals`` as a Gaussian factor graph.

    Returns
    -------
    ndarray, shape (len(states), 2 d, 2 d)
        Joint covariance of ``[p_k, v_k]`` per state.
    """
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


def solve_batch(problem: Problem, x0, *, priors=(), max_iterations: int = 50,
                covariances: bool = True) -> BatchResult:
    """LM from ``x0`` then the marginal covariances of every state."""
    t0 = time.perf_counter()
    sol = levenberg_marquardt(problem, x0, priors=priors, max_iterations=max_iterations)
    t1 = time.perf_counter()
    cov = marginal_covariances(problem, sol.x, priors=priors) if covariances else None
    t2 = time.perf_counter()
    return BatchResult(sol, cov, t1 - t0, t2 - t1)
