"""The banded information (dtrack.backend.banded) against dense linear algebra and a sparse LU.

Independent references: ``numpy.linalg`` on the dense matrix, SciPy's SuperLU
on the sparse one (the solver the LM used before), and GTSAM's marginals
(tests/test_backend_reliability.py)."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import dtrack.backend.banded as banded
import dtrack.backend.graph as graph
from dtrack.backend.banded import BandedInformation, SingularInformation, bandwidth
from dtrack.backend.batch import block_tridiagonal_marginals
from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import build_problem
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers


def _banded_jacobian(rng, n, u, rows_per_column=2, nnz=5):
    """Random sparse rows, each within ``u + 1`` consecutive columns (scales over four
    decades), plus a weak diagonal."""
    m = rows_per_column * n
    nnz = min(nnz, u + 1)
    first = rng.integers(0, n - u, m)
    cols = first[:, None] + np.argsort(rng.random((m, u + 1)), axis=1)[:, :nnz]
    vals = rng.normal(size=(m, nnz)) * 10.0 ** rng.uniform(-2, 2, (m, 1))
    A = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(m), nnz), cols.ravel())), shape=(m, n))
    return sp.vstack([A, 0.1 * sp.identity(n)]).tocsr()


@pytest.mark.parametrize("n,u,block", [(120, 17, 8), (61, 5, 1), (40, 39, 6)])
def test_band_solve_and_inverse_windows_equal_dense(n, u, block, monkeypatch):
    monkeypatch.setattr(banded, "_CHUNK_ROWS", 7)  # the band summed over several chunks
    rng = np.random.default_rng([n, u])
    A = _banded_jacobian(rng, n, u)
    H = (A.T @ A).toarray()
    info = BandedInformation.from_jacobian(A)
    assert info.u == bandwidth(A) <= u
    # (summed over chunks of rows: the same sums in another order)
    np.testing.assert_allclose(info.toarray(), H, rtol=1e-13, atol=1e-13 * np.abs(H).max())
    damping = rng.uniform(0, 1, n)
    rhs = rng.normal(size=(n, 3))
    np.testing.assert_allclose(info.solve_damped(damping, rhs), np.linalg.solve(H + np.diag(damping), rhs),
                               rtol=1e-9, atol=1e-12)
    chol = info.cholesky()
    sign, log_det = np.linalg.slogdet(H)
    assert sign > 0 and chol.log_det() == pytest.approx(log_det, rel=1e-10, abs=1e-8)
    inv = np.linalg.inv(H)
    np.testing.assert_allclose(chol.solve(rhs[:, 0]), inv @ rhs[:, 0], rtol=1e-8, atol=1e-10 * np.abs(inv).max())
    seen = np.zeros(n, dtype=bool)
    for start, rows, sigma in chol.windows(block):
        w = sigma.shape[0]
        np.testing.assert_allclose(sigma, inv[start:start + w, start:start + w], rtol=1e-8,
                                   atol=1e-12 * np.abs(inv).max())
        seen[start:start + rows] = True
    assert seen.all()
    for size in (1, block):
        blocks = chol.diagonal_blocks(size)
        ref = np.array([inv[k * size:(k + 1) * size, k * size:(k + 1) * size] for k in range(n // size)])
        np.testing.assert_allclose(blocks, ref, rtol=1e-8, atol=1e-12 * np.abs(inv).max())
    # a few blocks, asked in any order
    some = [n // block - 1, 0, 2]
    np.testing.assert_allclose(chol.diagonal_blocks(block, some),
                               [inv[k * block:(k + 1) * block, k * block:(k + 1) * block] for k in some],
                               rtol=1e-8, atol=1e-12 * np.abs(inv).max())


def test_singular_information_says_where():
    """A column no row reaches, and two columns that only ever appear together: the
    factorisation fails at them (their index), not somewhere else or silently."""
    rng = np.random.default_rng(3)
    A = _banded_jacobian(rng, 80, 9).tolil()
    A[:, 50] = 0.0
    with pytest.raises(SingularInformation) as exc:
        BandedInformation.from_jacobian(A.tocsr()).cholesky()
    assert exc.value.index == 50
    B = _banded_jacobian(rng, 80, 9).toarray()
    B[:, 31] = B[:, 30]  # the data see only their sum
    with pytest.raises(SingularInformation) as exc:
        BandedInformation.from_jacobian(sp.csr_matrix(B)).cholesky()
    assert exc.value.index == 31
    C = _banded_jacobian(rng, 80, 9).toarray()
    C[3, 12] = np.nan
    with pytest.raises(SingularInformation):
        BandedInformation.from_jacobian(sp.csr_matrix(C)).cholesky()


def test_band_of_chosen_rows_equals_their_dense_normal_matrix(monkeypatch):
    """Rows chosen out of order and with gaps (as Problem.information leaves the motion rows
    out): the band of just those rows, at the width they need (or a wider one asked for)."""
    monkeypatch.setattr(banded, "_CHUNK_PAIRS", 40)
    rng = np.random.default_rng(11)
    A = _banded_jacobian(rng, 90, 12)
    chosen = rng.permutation(A.shape[0])[: A.shape[0] // 3]
    part = A[np.sort(chosen)]
    info = BandedInformation.from_jacobian(A, rows=chosen)
    assert info.u == bandwidth(part)
    H = (part.T @ part).toarray()
    np.testing.assert_allclose(info.toarray(), H, rtol=1e-13, atol=1e-13 * np.abs(H).max())
    mask = np.zeros(A.shape[0], dtype=bool)
    mask[chosen] = True
    np.testing.assert_array_equal(BandedInformation.from_jacobian(A, rows=mask).ab, info.ab)
    wide = BandedInformation.from_jacobian(A, rows=chosen, min_bandwidth=30)
    assert wide.u == 30
    np.testing.assert_allclose(wide.toarray(), H, rtol=1e-13, atol=1e-13 * np.abs(H).max())


@pytest.mark.parametrize("n,u,block", [(150, 17, None), (61, 5, 1), (40, 39, 7), (97, 11, 200)])
def test_leverages_equal_the_dense_quadratic_forms(n, u, block):
    """``diag(A H^{-1} A^T)`` from the sweep against the dense inverse: rows of any width up
    to the band (a weak diagonal of single entries, rows at both ends), an empty row, steps
    of one index, steps longer than the track; they sum to the columns' count."""
    rng = np.random.default_rng([n, u, 7])
    A = _banded_jacobian(rng, n, u, nnz=u + 1)
    A = sp.vstack([A, sp.csr_matrix((1, n))]).tocsr()  # an empty row
    A = A[rng.permutation(A.shape[0])]  # rows in no particular order
    dense = A.toarray()
    ref = np.einsum("ij,jk,ik->i", dense, np.linalg.inv(dense.T @ dense), dense)
    chol = BandedInformation.from_jacobian(A).cholesky()
    lev = chol.leverages(A, block)
    np.testing.assert_allclose(lev, ref, rtol=1e-8, atol=1e-12)
    assert lev.sum() == pytest.approx(n, rel=1e-9)
    outside = sp.csr_matrix(([1.0, 1.0], ([0, 0], [0, chol.u + 1])), shape=(1, n + 1))
    with pytest.raises(ValueError):
        chol.leverages(outside)


@pytest.mark.parametrize("widening", [False, True])
def test_block_tridiagonal_marginals_equal_the_dense_inverse(widening):
    """Blocks wider than the band (as the leverages' tilings give them): the diagonal blocks
    of the inverse, read at the band's width (also where the band widens along the track)."""
    rng = np.random.default_rng(5)
    n_blocks, size = 9, 8
    A = _banded_jacobian(rng, n_blocks * size, 5)
    if widening:
        half = n_blocks * size // 2
        A = sp.vstack([sp.hstack([_banded_jacobian(rng, half, 2), sp.csr_matrix((3 * half, half))]),
                       sp.hstack([sp.csr_matrix((3 * half, half)), _banded_jacobian(rng, half, 7)])]).tocsr()
    H = (A.T @ A).toarray()
    diag = np.stack([H[i * size:(i + 1) * size, i * size:(i + 1) * size] for i in range(n_blocks)])
    upper = np.stack([H[i * size:(i + 1) * size, (i + 1) * size:(i + 2) * size] for i in range(n_blocks - 1)])
    inv = np.linalg.inv(H)
    ref = np.stack([inv[i * size:(i + 1) * size, i * size:(i + 1) * size] for i in range(n_blocks)])
    np.testing.assert_allclose(block_tridiagonal_marginals(diag, upper), ref, rtol=1e-8,
                               atol=1e-12 * np.abs(ref).max())
    got = {}
    block_tridiagonal_marginals(lambda i: diag[i], lambda i: upper[i], n_blocks, lambda i, c: got.setdefault(i, c))
    assert sorted(got) == list(range(n_blocks))
    np.testing.assert_allclose(np.stack([got[i] for i in range(n_blocks)]), ref, rtol=1e-8,
                               atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("grid_offsets_s,window_s", [((), 0.5), ((0.0, 0.013, 0.029, 0.041), 0.5), ((), 0.0)])
def test_problem_information_equals_the_dense_normal_matrix(grid_offsets_s, window_s, monkeypatch):
    """The Doppler and prior rows summed, the motion links added as a chain of constant
    blocks (Problem.information) against the dense ``A^T A`` of the same linearisation:
    windows on the states and off them, instantaneous Dopplers (a band narrower than
    the links'), a prior, a track of one state."""
    monkeypatch.setattr(banded, "_CHUNK_PAIRS", 50)  # several stretches of rows
    s, f, rng = Scenario("L", "four-receivers", 2).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(grid_offsets_s=grid_offsets_s))
    meas = meas.select(meas.t_s <= 4.0)
    pr = build_problem(s, meas, BackendConfig(robust="huber", window_s=window_s))
    t = pr.grid.t_s
    x = np.column_stack([f.position_at(t)[:, :2], f.velocity_at(t)[:, :2]])
    x = x + np.random.default_rng(0).normal(0, [3.0, 3.0, 0.5, 0.5], x.shape)
    priors = [(3, x[3] + 1.0, np.diag([4.0, 9.0, 1.0, 0.25]))]
    for problem in (pr, pr.subset(float(pr.grid.t0_s))):
        xs = x[:problem.n_states]
        A, _, _ = problem.linearize(xs, priors if problem.n_states > 3 else ())
        H = (A.T @ A).toarray()
        np.testing.assert_allclose(problem.information(A).toarray(), H, rtol=1e-12,
                                   atol=1e-13 * np.abs(H).max())


@pytest.mark.parametrize("case", ["aligned", "off-grid", "instantaneous", "clocked"])
def test_chunked_predictions_equal_one_pass(case, monkeypatch):
    """The whole-track passes predict the Dopplers a chunk at a time (bounded temporaries):
    the same Jacobian, residuals and cost as one pass, to the bit (windows on the states, off
    them, instantaneous, interpolated for free clock offsets)."""
    sim = {"off-grid": {"grid_offsets_s": (0.0, 0.013, 0.029, 0.041)},
           "clocked": {"clock_offsets_s": (0.0, 0.3, -0.2, 0.1)}}.get(case, {})
    s, f, rng = Scenario("L", "four-receivers", 3).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(**sim))
    meas = meas.select(meas.t_s <= 4.0)
    cfg = BackendConfig(robust="huber", window_s=0.0 if case == "instantaneous" else 0.5)
    if case == "clocked":
        pr = build_problem(s, meas, cfg, clock_s=np.array([0.0, 0.31, -0.19, 0.08]),
                           clock_free=[False, True, True, True])
        assert pr.interpolated.any()
    else:
        pr = build_problem(s, meas, cfg)
    t = pr.grid.t_s
    x = np.column_stack([f.position_at(t)[:, :2], f.velocity_at(t)[:, :2]])
    x = x + np.random.default_rng(1).normal(0, [3.0, 3.0, 0.5, 0.5], x.shape)
    A1, b1, c1 = pr.linearize(x)
    e1, _ = pr.doppler_residuals(x)
    monkeypatch.setattr(graph, "RESIDUAL_CHUNK", 37)
    assert pr.n_measurements > 3 * graph.RESIDUAL_CHUNK
    A2, b2, c2 = pr.linearize(x)
    e2, _ = pr.doppler_residuals(x)
    assert (A1 != A2).nnz == 0 and A1.nnz == A2.nnz
    np.testing.assert_array_equal(b1, b2)
    np.testing.assert_array_equal(e1, e2)
    assert c1 == c2 and pr.cost(x) == c1


@pytest.mark.parametrize("grid_offsets_s", [(), (0.0, 0.013, 0.029, 0.041)])
def test_lm_step_equals_the_sparse_lu(grid_offsets_s):
    """On a four-receiver case (aligned, and receivers on their own instant grids: window
    ends off the states), the damped step of the banded Cholesky is SuperLU's to rounding."""
    s, f, rng = Scenario("L", "four-receivers", 2).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(grid_offsets_s=grid_offsets_s))
    meas = meas.select(meas.t_s <= 6.0)
    pr = build_problem(s, meas, BackendConfig(robust="huber"))
    t = pr.grid.t_s
    x = np.column_stack([f.position_at(t)[:, :2], f.velocity_at(t)[:, :2]])
    x = x + np.random.default_rng(0).normal(0, [3.0, 3.0, 0.5, 0.5], x.shape)
    A, b, _ = pr.linearize(x)
    H = (A.T @ A).tocsc()
    g = A.T @ b
    info = BandedInformation.from_jacobian(A)
    for lam in (1e-6, 1e-2, 10.0):
        damping = lam * (H.diagonal() + 1e-9)
        ref = spla.splu(H + sp.diags(damping, format="csc"), permc_spec="COLAMD").solve(-g)
        np.testing.assert_allclose(info.solve_damped(damping, -g), ref, rtol=1e-7,
                                   atol=1e-9 * np.abs(ref).max())


def _random_block_rows(rng, n_blocks, size, J, r, span):
    """Block rows on random nearby states (some rows with two places on one state),
    random present places, values over four decades."""
    first = rng.integers(0, n_blocks - span, r)
    states = np.sort(first[:, None] + rng.integers(0, span + 1, (r, J)), axis=1)
    values = rng.normal(size=(r, J, size)) * 10.0 ** rng.uniform(-2, 2, (r, 1, 1))
    present = rng.random((J, size)) < 0.7
    present[0, 0] = True
    return banded.BlockRows(rng.permutation(r), states, values, size, present)


@pytest.mark.parametrize("J,size,span", [(2, 4, 3), (4, 4, 2), (1, 6, 0), (3, 2, 5)])
def test_block_rows_equal_their_sparse_matrix(J, size, span, monkeypatch):
    """Block rows (rows out of order, places sharing a column, absent places) and a
    chain of constant links: the band, ``A^T y`` and the leverages against the dense
    computation on the same matrix (``tocsr``, whose entries are checked one by one)."""
    monkeypatch.setattr(banded, "_CHUNK_PAIRS", 200)  # several chunks of rows
    rng = np.random.default_rng([J, size, span])
    n_blocks, r = 30, 90
    rows = _random_block_rows(rng, n_blocks, size, J, r, span)
    B0, B1 = rng.normal(size=(size, size)), rng.normal(size=(size, size))
    B0[0, 1] = B1[1, 0] = 0.0  # exact zeros are no entries
    links = banded.LinkRows(B0, B1, n_blocks, r)
    A = banded.BlockJacobian([rows, links], (r + len(links), n_blocks * size))
    dense = np.zeros(A.shape)
    for i in range(r):
        for j in range(J):
            for c in np.flatnonzero(rows.present[j]):
                dense[rows.rows[i], rows.states[i, j] * size + c] += rows.values[i, j, c]
    for k in range(n_blocks - 1):
        dense[r + k * size:r + (k + 1) * size, k * size:(k + 2) * size] = np.hstack([B0, B1])
    np.testing.assert_array_equal(A.tocsr().toarray(), dense)
    H = dense.T @ dense
    info = A.information()
    np.testing.assert_allclose(info.toarray(), H, rtol=1e-12, atol=1e-13 * np.abs(H).max())
    y = rng.normal(size=A.shape[0])
    np.testing.assert_allclose(A.rmatvec(y), dense.T @ y, rtol=1e-12, atol=1e-12 * np.abs(dense.T @ y).max())
    info = BandedInformation(info.ab + np.vstack([np.zeros((info.u, info.n)), np.full(info.n, 0.1)]))  # + 0.1 I
    lev_ref = np.einsum("ij,ji->i", dense, np.linalg.solve(H + 0.1 * np.eye(len(H)), dense.T))
    np.testing.assert_allclose(info.cholesky().leverages(A), lev_ref, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("case", ["aligned", "off-grid", "instantaneous", "short windows", "held clocks"])
def test_block_linearisation_equals_the_sparse_one(case):
    """``Problem.linearize_blocks`` holds the entries of ``linearize`` one by one, the same
    residuals and cost (bit for bit: the LM's trial reuses it for ``Problem.cost``), and its
    band and gradient are the dense ``A^T A`` and ``A^T b``: windows on the states, off them,
    instantaneous, shorter than a step (both ends on one state), interpolated (clock offsets
    held); with a prior; a track of one state."""
    sim = {"off-grid": {"grid_offsets_s": (0.0, 0.013, 0.029, 0.041)},
           "held clocks": {"clock_offsets_s": (0.0, 0.3, -0.2, 0.1)}}.get(case, {})
    s, f, rng = Scenario("L", "four-receivers", 3).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig(**sim))
    meas = meas.select(meas.t_s <= 4.0)
    window_s = {"instantaneous": 0.0, "short windows": 0.03}.get(case, 0.5)
    cfg = BackendConfig(robust="huber", window_s=window_s)
    if case == "held clocks":
        pr = build_problem(s, meas, cfg, clock_s=np.array([0.0, 0.31, -0.19, 0.08]),
                           clock_free=[False, True, True, True])
        pr = replace(pr, clock_free=None, clock_interp=pr.clock_free)
        assert pr.interpolated.any() and pr.n_clock == 0
    else:
        pr = build_problem(s, meas, cfg)
    if case == "short windows":
        assert np.any(pr.layout.start_index == pr.layout.end_index)
    t = pr.grid.t_s
    x = np.column_stack([f.position_at(t)[:, :2], f.velocity_at(t)[:, :2]])
    x = x + np.random.default_rng(1).normal(0, [3.0, 3.0, 0.5, 0.5], x.shape)
    priors = [(3, x[3] + 1.0, np.diag([4.0, 9.0, 1.0, 0.25]))]
    for problem in (pr, pr.subset(float(pr.grid.t0_s))):
        xs = x[:problem.n_states]
        pri = priors if problem.n_states > 3 else ()
        A1, b1, c1 = problem.linearize(xs, pri)
        A2, b2, c2 = problem.linearize_blocks(xs, pri)
        assert A2.shape == A1.shape
        assert np.abs((A2.tocsr() - A1).toarray()).max(initial=0.0) == 0.0
        np.testing.assert_array_equal(b2, b1)
        assert c2 == c1
        if not pri:
            assert problem.cost(xs) == c2
        H = (A1.T @ A1).toarray()
        np.testing.assert_allclose(problem.information(A2).toarray(), H, rtol=1e-12, atol=1e-13 * np.abs(H).max())
        g = A1.T @ b1
        np.testing.assert_allclose(A2.rmatvec(b1), g, rtol=1e-12, atol=1e-13 * np.abs(g).max())
