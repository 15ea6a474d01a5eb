r"""The information of a track as a banded matrix: solves and marginals in O(n).

Where it sits: every Levenberg-Marquardt iteration of :mod:`dtrack.backend.batch`
solves the damped normal equations of the whitened Jacobian ``A``, and the
covariances are diagonal blocks of the inverse of ``H = A^T A``.  A row of
``A`` reaches the states of one window (and a motion link two neighbours),
so with the state-major column order ``H`` is banded:

.. math::

    H_{ij} = 0 \quad \text{for} \quad |i - j| > u, \qquad
    u = \max_\text{rows} (\text{last column} - \text{first column})

(``u = (span + 1) 2d - 1`` for windows ``span`` steps long).  It is held in
LAPACK's upper band storage, ``ab[u + i - j, j] = H_ij`` for ``i <= j``:
``(u + 1) n`` numbers, no fill-in.  The Cholesky factor ``H = U^T U``
(LAPACK ``pbtrf``, through :func:`scipy.linalg.cholesky_banded`) has the
same band, costs O(n u^2) and needs no more memory than ``H``; a sparse LU
of the same matrix kept twice the band and a workspace.

Marginals (:meth:`BandedCholesky.windows`): the entries of
``Sigma = H^{-1}`` within the band follow from ``U`` alone (Takahashi's
equations).  From ``U Sigma = U^{-T}`` (lower triangular, diagonal
``1 / U_ii``), for a block of rows ``I`` and the next ``u`` indices ``K``:

.. math::

    \Sigma_{IK} = -U_{II}^{-1} U_{IK} \Sigma_{KK}, \qquad
    \Sigma_{II} = U_{II}^{-1} \left(U_{II}^{-T} - U_{IK} \Sigma_{KI}\right)

from the last block to the first; ``Sigma_KK`` is the previous block's
window, so only one dense window of ``(c + u)^2`` numbers is kept (the
block-tridiagonal sweep kept two dense blocks per super-state).

The factorisation is of ``H`` scaled to unit diagonal, ``H_s = D^{-1/2} H D^{-1/2}``
with ``D = diag(H)``: a pivot ``U_s,ii`` below :data:`SINGULAR_PIVOT` is a
direction the data do not determine (to working precision), and the index
where that happens says where in the track.

References
----------
K. Takahashi, J. Fagan, M.-S. Chen, "Formation of a sparse bus impedance
matrix and its application to short circuit study", PICA 1973.
"""

from __future__ import annotations

import contextlib
import functools
import re
import threading

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.linalg.lapack import dtrtri
from threadpoolctl import ThreadpoolController

#: A unit-diagonal Cholesky pivot below this is singular to working precision
#: (the same threshold as the block sweep of :mod:`dtrack.backend.batch`).
SINGULAR_PIVOT = 1e-7


_held = threading.local()  # how deep this thread is inside one_blas_thread
#: Made once, here: NumPy's and SciPy's OpenBLAS are loaded by now (the imports
#: above), and making it looks every loaded library up (12 ms, which made at
#: the first use fell in one step of the online tracker's start-up).
_controller = ThreadpoolController()


@contextlib.contextmanager
def one_blas_thread():
    """A context in which BLAS and LAPACK run on one thread.

    The linear algebra here is many small blocks and narrow bands;
    multi-threaded OpenBLAS spends more time waking and spinning threads
    than computing, catastrophically on a busy machine: on the 30-minute
    flight's final smoothing (36 000 states, load 11) a banded Cholesky
    took 2.1 s with two threads and milliseconds with one; the block sweeps
    of the 25 s four-receiver batch 4.5 s against 0.25 s (docs/evaluation.md
    has an earlier measurement).  One ``threadpoolctl`` controller, made at
    import (:data:`_controller`), makes entering it cheap (about 40 us; a
    fresh ``threadpool_limits`` looks the libraries up again, about 1-2 ms);
    inside it, entering it again costs
    nothing (the sweeps enter it per window: 80 us each was a third of a
    long flight's leverage sweep).
    """
    depth = getattr(_held, "depth", 0)
    if depth:
        _held.depth = depth + 1
        try:
            yield
        finally:
            _held.depth = depth
        return
    with _controller.limit(limits=1, user_api="blas"):
        _held.depth = 1
        try:
            yield
        finally:
            _held.depth = 0


#: Freed bytes below which :func:`release_freed_memory` does nothing (a trim walks the heap).
TRIM_BYTES = 1 << 24
#: Arrays from this size on are mapped and unmapped on their own once a long
#: track was seen (:func:`release_freed_memory`), bytes.
MMAP_THRESHOLD_BYTES = 1 << 20
_libc = None


def bound_heap() -> bool:
    """Fix glibc's mmap threshold at :data:`MMAP_THRESHOLD_BYTES` for the rest of the process (once).

    glibc's ``malloc`` raises its mmap threshold to the largest array freed
    (up to 32 MB), so after a long track's first arrays are freed the
    Jacobian's, the geometry's and the rows' arrays come from its heap, and
    what is freed there stays resident while the next ones are mapped: on
    the 30-minute flight's final smoothing the resident peaks were some
    30 MB above what the stages held (RSS 111, 143, 164 MB above the start
    against 82, 106, 123 MB traced).  With the threshold fixed
    (``mallopt(M_MMAP_THRESHOLD)``) arrays of a megabyte or more are
    unmapped when freed (the peaks were 85, 114, 128 MB at the same CPU
    time).  The tracker fixes it as it starts
    (:func:`dtrack.backend.tracker.track_measurements`): fixed only once a
    long track was seen, the online part had already grown the threshold
    and left its heap to the final smoothing.  Elsewhere than glibc it does
    nothing.

    Returns
    -------
    bool
        Whether the allocator takes the setting.
    """
    global _libc
    if _libc is None:
        try:
            import ctypes
            libc = ctypes.CDLL("libc.so.6")
            libc.mallopt(-3, MMAP_THRESHOLD_BYTES)  # M_MMAP_THRESHOLD
            _libc = libc
        except (OSError, AttributeError):
            _libc = False
    return bool(_libc)


def release_freed_memory(nbytes: int) -> bool:
    """Give freed arrays' pages back to the system where ``nbytes`` of arrays are (or are about to be) freed.

    The first time a whole-track iteration holds or frees at least
    :data:`TRIM_BYTES`, the heap's threshold is fixed (:func:`bound_heap`,
    if the tracker has not yet), and each time the heap is trimmed
    (``malloc_trim(0)``: a trim walks the heap, so small ones are skipped).

    Returns
    -------
    bool
        Whether the allocator was asked.
    """
    if nbytes < TRIM_BYTES or not bound_heap():
        return False
    _libc.malloc_trim(0)
    return True


def single_threaded_blas(fn):
    """Run ``fn`` inside :func:`one_blas_thread`."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)
    return wrapper


#: Rows of ``A`` summed into the band at a time (:meth:`BandedInformation.from_jacobian`).
_CHUNK_ROWS = 1 << 14


class SingularInformation(np.linalg.LinAlgError):
    """The information matrix is not positive definite (to working precision).

    Attributes
    ----------
    index : int
        Flat column where the factorisation failed (``index // (2 d)`` is the state).
    why : str
    """

    def __init__(self, index: int, why: str):
        super().__init__(f"{why} at column {index}")
        self.index = int(index)
        self.why = why


def bandwidth(A) -> int:
    """``u``: the largest column distance within one row of the sparse ``A`` (module doc)."""
    rows = _SortedRows(A)
    return int((rows.last - rows.first).max(initial=0))


def chain_bandwidth(first, interior, last, upper) -> int:
    """The band a block chain's nonzero entries need (:meth:`BandedInformation.add_chain`)."""
    b = np.asarray(first).shape[0]
    i, j = np.indices((b, b))
    diag = (np.asarray(first) != 0) | (np.asarray(interior) != 0) | (np.asarray(last) != 0)
    return int(max((j - i)[diag & (j >= i)].max(initial=0), (b + j - i)[np.asarray(upper) != 0].max(initial=0)))


def chain_patterns(first, interior, last, upper, u: int):
    """Where a block chain's entries lie in a band of ``u`` (:meth:`BandedInformation.add_chain`).

    Returns
    -------
    diag : ndarray, shape (3, u + 1, b)
        ``first``, ``interior`` and ``last`` in the band rows of a block's ``b`` columns.
    upper : ndarray, shape (u + 1, b)
        The link block above the diagonal, in the rows of the next block's columns.

    Raises
    ------
    ValueError
        A nonzero entry lies outside the band (:func:`chain_bandwidth`).
    """
    first, interior, last, upper = (np.asarray(m, dtype=float) for m in (first, interior, last, upper))
    b = first.shape[0]
    if chain_bandwidth(first, interior, last, upper) > u:
        raise ValueError("add_chain: the blocks do not fit the band")
    i, j = np.indices((b, b))
    on = (j >= i) & (u + i - j >= 0)
    diag = np.zeros((3, u + 1, b))
    for t, block in enumerate((first, interior, last)):
        diag[t, (u + i - j)[on], j[on]] = block[on]
    up = np.zeros((u + 1, b))
    inside = u + i - j - b >= 0
    up[(u + i - j - b)[inside], j[inside]] = upper[inside]
    return diag, up


class _SortedRows:
    """The nonempty rows of a sparse matrix in the order of their first column.

    The band's sums and the leverages' sweep read the rows a stretch of
    columns at a time; this gives each stretch's rows and where their
    entries lie in the CSR arrays (no copy of the matrix).

    Attributes
    ----------
    A : scipy.sparse.csr_matrix
        Canonical (each entry once).
    rows : ndarray of int
        The nonempty rows (of ``rows``, indices or a mask, when given), by
        first column (stable).
    first, last : ndarray of int
        Their first and last columns.
    """

    def __init__(self, A, rows=None):
        A = sp.csr_matrix(A)
        A.sum_duplicates()
        self.A = A
        self.lengths = np.diff(A.indptr)
        full = np.flatnonzero(self.lengths)
        starts = A.indptr[full]  # (each row's entries run to the next nonempty row's start)
        first = np.minimum.reduceat(A.indices, starts) if len(full) else np.zeros(0, dtype=int)
        last = np.maximum.reduceat(A.indices, starts) if len(full) else np.zeros(0, dtype=int)
        if rows is not None:
            rows = np.asarray(rows)
            chosen = rows[full] if rows.dtype == bool else np.isin(full, rows.astype(np.intp))
            full, first, last = full[chosen], first[chosen], last[chosen]
        order = np.argsort(first, kind="stable")
        self.rows, self.first, self.last = full[order], first[order], last[order]

    def __len__(self) -> int:
        return len(self.rows)

    def entries(self, lo: int, hi: int):
        """The entries of sorted rows ``lo:hi``.

        Returns
        -------
        rows : ndarray, shape (r,)
            Their indices in ``A``.
        local : ndarray, shape (e,)
            Each entry's row among them (0 .. r - 1).
        position : ndarray, shape (e,)
            Its place within its row (0 .. nnz of the row - 1).
        at : ndarray, shape (e,)
            Its index in ``A.indices`` and ``A.data``.
        """
        rows = self.rows[lo:hi]
        s0, ln = self.A.indptr[rows], self.lengths[rows]
        begin = np.cumsum(ln) - ln
        position = np.arange(int(ln.sum())) - np.repeat(begin, ln)
        return rows, np.repeat(np.arange(len(rows)), ln), position, np.repeat(s0, ln) + position

    def gather(self, lo: int, hi: int, merge: bool = False):
        """Sorted rows ``lo:hi`` as padded arrays (:meth:`BlockRows.gather`; the
        matrix is canonical, so ``merge`` has nothing to do)."""
        rows, local, position, at = self.entries(lo, hi)
        k = int(position.max()) + 1 if len(position) else 1
        cols = np.repeat(self.first[lo:hi, None], k, axis=1)  # padding: weight 0 at a valid column
        vals = np.zeros((hi - lo, k))
        cols[local, position] = self.A.indices[at]
        vals[local, position] = self.A.data[at]
        return rows, cols, vals


class BlockRows:
    r"""Rows of a sparse matrix of which each reaches a few blocks of ``size`` columns.

    Row ``rows[i]`` of the matrix holds ``values[i, j, c]`` at column
    ``states[i, j] size + c`` for every ``c`` with ``present[j, c]``; an
    absent place is no entry (its value is never read), so it widens
    neither the band nor the sums.  Two places of a row on the same column
    are one entry, their values summed.  This is how
    :meth:`dtrack.backend.graph.Problem.linearize_blocks` hands a whitened
    Jacobian over: the terms of each Doppler on the states of its window
    ends, without the columns and row pointers a sparse matrix builds and
    checks.

    Parameters
    ----------
    rows : ndarray of int, shape (r,)
    states : ndarray of int, shape (r, J)
    values : ndarray, shape (r, J, size)
    size : int
    present : ndarray of bool, shape (J, size), optional
        All by default.
    """

    def __init__(self, rows, states, values, size: int, present=None):
        self.rows = np.asarray(rows)
        self.states = np.asarray(states)
        self.values = np.asarray(values, dtype=float)
        self.size = int(size)
        J = self.states.shape[1]
        self.present = np.ones((J, self.size), dtype=bool) if present is None else np.asarray(present, bool)
        layout = _places(self.present.tobytes(), J, self.size)
        self._slot, self._comp, used, first_c, last_c, self._twins = layout
        if len(self.rows) and len(used):
            base = self.states[:, used] * self.size
            first = base[:, 0] + first_c[0] if len(used) == 1 else (base + first_c).min(axis=1)
            last = base[:, -1] + last_c[-1] if len(used) == 1 else (base + last_c).max(axis=1)
        else:
            first = last = np.zeros(len(self.rows), dtype=int)
        if len(first) > 1 and np.any(first[1:] < first[:-1]):
            self._order = np.argsort(first, kind="stable")
            first, last = first[self._order], last[self._order]
        else:
            self._order = None  # already by first column (a track's Dopplers in time order)
        self.first, self.last = first, last
        #: the columns of every row rise along it (the used slots' states strictly, as
        #: the places within a slot do): a pair of entries is (i <= j) as it stands
        self.ordered = bool(len(used) < 2 or not len(self.rows)
                            or np.all(self.states[:, used[1:]] > self.states[:, used[:-1]]))

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def nbytes(self) -> int:
        return self.rows.nbytes + self.states.nbytes + self.values.nbytes

    def gather(self, lo: int, hi: int, merge: bool = False):
        """Rows ``lo:hi`` in the order of their first column.

        Parameters
        ----------
        merge : bool
            Sum the places of a row that share a column into the first of
            them (the others get 0), as a sparse matrix holds one entry per
            column: what a sum over pairs of entries needs.

        Returns
        -------
        rows : ndarray, shape (r,)
            Their indices in the matrix.
        cols, vals : ndarray, shape (r, k)
            Each row's entries, ``k`` the present places.
        """
        idx = slice(lo, hi) if self._order is None else self._order[lo:hi]
        states, values = self.states[idx], self.values[idx]
        if merge and self._twins:
            values = values.copy()
            for j1, j2 in self._twins:
                same = states[:, j1] == states[:, j2]
                if same.any():
                    both = self.present[j1] & self.present[j2]
                    values[np.ix_(same, [j1], both)] += values[np.ix_(same, [j2], both)]
                    values[np.ix_(same, [j2], both)] = 0.0
        cols = states[:, self._slot] * self.size + self._comp
        return self.rows[idx], cols, values[:, self._slot, self._comp]

    def tocoo(self):
        """``(rows, cols, vals)`` of every entry (places on one column repeated)."""
        _, cols, vals = self.gather(0, len(self))
        rows = self.rows if self._order is None else self.rows[self._order]
        return np.repeat(rows, cols.shape[1]), cols.ravel(), vals.ravel()


@functools.lru_cache(maxsize=64)
def _places(present: bytes, J: int, size: int):
    """What :class:`BlockRows` reads off its ``present`` mask (kept per mask): the
    places in order (slot, column in the block), the slots used, their first and
    last present columns, and the pairs of slots that share a column when on one state."""
    mask = np.frombuffer(present, dtype=bool).reshape(J, size)
    slot, comp = np.nonzero(mask)
    used = np.flatnonzero(mask.any(axis=1))
    first_c = mask[used].argmax(axis=1)
    last_c = size - 1 - mask[used, ::-1].argmax(axis=1)
    twins = [(j1, j2) for j1 in range(J) for j2 in range(j1 + 1, J) if (mask[j1] & mask[j2]).any()]
    return slot, comp, used, first_c, last_c, twins


class LinkRows:
    r"""The rows of constant links: ``[B_0 \; B_1]`` on blocks ``k, k + 1`` for
    ``k = 0 .. N - 2``, the ``b`` rows of link ``k`` at ``row0 + k b`` (the
    motion factors of a uniform grid, the same at every linearisation).

    In the normal matrix they are a chain of constant blocks
    (:meth:`BandedInformation.add_chain`), never summed row by row; the
    leverages and ``A^T y`` read them here.
    """

    def __init__(self, B0, B1, n_blocks: int, row0: int):
        self.B0, self.B1 = np.asarray(B0, dtype=float), np.asarray(B1, dtype=float)
        self.b, self.size = self.B0.shape
        self.n_blocks = int(n_blocks)
        self.row0 = int(row0)
        # row r of a link: its nonzero entries (exact zeros are no entries, as in
        # the sparse links), padded with weight 0 at its first column
        both = np.hstack([self.B0, self.B1])  # (b, 2 size)
        nz = [np.flatnonzero(row) if np.any(row) else np.zeros(1, dtype=int) for row in both]
        k = max(len(c) for c in nz) if nz else 1
        self._offsets = np.array([np.r_[c, np.full(k - len(c), c[0])] for c in nz]).reshape(self.b, k)
        self._vals = np.array([np.r_[row[c], np.zeros(k - len(c))] for row, c in zip(both, nz)]).reshape(self.b, k)
        self._patterns = {}  # band width -> chain_patterns

    def __len__(self) -> int:
        return max(self.n_blocks - 1, 0) * self.b

    @property
    def first(self) -> np.ndarray:
        """Each row's first column (made when asked: a long track's would be megabytes kept)."""
        k = np.repeat(np.arange(max(self.n_blocks - 1, 0)) * self.size, self.b)
        return k + np.tile(self._offsets.min(axis=1), max(self.n_blocks - 1, 0))

    @property
    def last(self) -> np.ndarray:
        k = np.repeat(np.arange(max(self.n_blocks - 1, 0)) * self.size, self.b)
        return k + np.tile(self._offsets.max(axis=1), max(self.n_blocks - 1, 0))

    @property
    def nbytes(self) -> int:
        return 0

    def chain(self):
        """The blocks of ``L^T L`` (:meth:`BandedInformation.add_chain`'s arguments)."""
        B0, B1 = self.B0, self.B1
        return B0.T @ B0, B0.T @ B0 + B1.T @ B1, B1.T @ B1, B0.T @ B1

    @functools.cached_property
    def chain_bandwidth(self) -> int:
        return chain_bandwidth(*self.chain()) if self.n_blocks > 1 else 0

    def add_to(self, info: "BandedInformation") -> None:
        """Add ``L^T L`` to the band, in place (the blocks' places kept per band width)."""
        if self.n_blocks < 2:
            return
        if info.u not in self._patterns:
            self._patterns[info.u] = chain_patterns(*self.chain(), info.u)
        info.add_chain_patterns(*self._patterns[info.u])

    def gather(self, lo: int, hi: int, merge: bool = False):
        """As :meth:`BlockRows.gather`."""
        i = np.arange(lo, hi)
        k, r = np.divmod(i, self.b)
        return self.row0 + i, (k * self.size)[:, None] + self._offsets[r], self._vals[r]

    def residual(self, x) -> np.ndarray:
        """``L x`` for the blocks ``x`` of shape (N, size), in row order."""
        x = np.asarray(x, dtype=float).reshape(self.n_blocks, self.size)
        return (x[:-1] @ self.B0.T + x[1:] @ self.B1.T).ravel()

    def rmatvec_into(self, y, out):
        """``out += L^T y[rows]`` (``out`` of shape (N size,))."""
        if self.n_blocks < 2:
            return
        yl = np.asarray(y[self.row0:self.row0 + len(self)]).reshape(self.n_blocks - 1, self.b)
        o = out.reshape(self.n_blocks, self.size)
        o[:-1] += yl @ self.B0
        o[1:] += yl @ self.B1

    def tocoo(self):
        _, cols, vals = self.gather(0, len(self))
        rows = self.row0 + np.arange(len(self))
        return np.repeat(rows, cols.shape[1]), cols.ravel(), vals.ravel()


class BlockJacobian:
    """A sparse matrix held as groups of rows on blocks of columns
    (:class:`BlockRows`, :class:`LinkRows`): what the band sums
    (:meth:`information`), the gradient (:meth:`rmatvec`) and the leverages
    (:meth:`BandedCholesky.leverages`) read, with no sparse matrix built.

    Parameters
    ----------
    groups : list of BlockRows or LinkRows
        Each row of the matrix in one group at most (an empty row is zero).
    shape : (int, int)
    """

    def __init__(self, groups, shape):
        self.groups = [g for g in groups if len(g)]
        self.shape = (int(shape[0]), int(shape[1]))

    @property
    def nbytes(self) -> int:
        return sum(g.nbytes for g in self.groups)

    def bandwidth(self) -> int:
        """``u`` of the module doc over the block rows: the largest column distance
        within one row (the links' band is their chain's, :func:`chain_bandwidth`)."""
        return max((int((g.last - g.first).max(initial=0)) for g in self.groups if isinstance(g, BlockRows)),
                   default=0)

    def information(self, min_bandwidth: int = 0) -> "BandedInformation":
        """``H = A^T A``, banded: the block rows summed a chunk at a time, the links
        added as their chain of constant blocks."""
        u = max(self.bandwidth(), int(min_bandwidth),
                *(g.chain_bandwidth for g in self.groups if isinstance(g, LinkRows)))
        info = BandedInformation(np.zeros((u + 1, self.shape[1]), order="F"))
        for g in self.groups:
            if isinstance(g, LinkRows):
                g.add_to(info)
            else:
                _sum_rows(info, g)
        return info

    def row_scaled(self, factor) -> "BlockJacobian":
        """``diag(factor) A``: the block rows' values scaled per row (a copy), the
        links kept (their rows' factors must be 1: they are constant blocks).

        Parameters
        ----------
        factor : ndarray, shape (rows,)
        """
        factor = np.asarray(factor, dtype=float)
        groups = []
        for g in self.groups:
            if isinstance(g, LinkRows):
                if len(g) and not np.all(factor[g.row0:g.row0 + len(g)] == 1.0):
                    raise ValueError("BlockJacobian.row_scaled: the links' rows are constant (factor 1)")
                groups.append(g)
            else:
                groups.append(BlockRows(g.rows, g.states, g.values * factor[g.rows, None, None], g.size,
                                        g.present))
        return BlockJacobian(groups, self.shape)

    def rmatvec(self, y) -> np.ndarray:
        """``A^T y``."""
        y = np.asarray(y, dtype=float)
        out = np.zeros(self.shape[1])
        for g in self.groups:
            if isinstance(g, LinkRows):
                g.rmatvec_into(y, out)
                continue
            step = _CHUNK_ROWS
            for lo in range(0, len(g), step):
                rows, cols, vals = g.gather(lo, min(lo + step, len(g)))
                out += np.bincount(cols.ravel(), (vals * y[rows, None]).ravel(), minlength=self.shape[1])
        return out

    def tocsr(self):
        """The same matrix as ``scipy.sparse.csr_matrix`` (tests, and the solvers that need one)."""
        parts = [g.tocoo() for g in self.groups]
        if not parts:
            return sp.csr_matrix(self.shape)
        rows, cols, vals = (np.concatenate(p) for p in zip(*parts))
        return sp.csr_matrix((vals, (rows, cols)), shape=self.shape)


@functools.lru_cache(maxsize=None)
def _pairs(k: int):
    """``np.triu_indices(k)``, kept (read-only)."""
    pa, pb = np.triu_indices(k)
    pa.flags.writeable = pb.flags.writeable = False
    return pa, pb


def _sum_rows(info: "BandedInformation", rows) -> None:
    """Add ``a^T a`` of every row of ``rows`` (:class:`_SortedRows`, :class:`BlockRows`) to the band, in place.

    Each row ``a`` adds ``a_i a_j`` to ``H_ij`` for every pair ``i <= j`` of
    its entries; a stretch of rows (by first column) reaches a stretch of
    columns, whose part of the band is summed by one ``bincount`` over the
    pairs' places in the band's storage (``ab[u + i - j, j]`` lies at
    ``u + i - j + j w`` of the flat column-major storage, ``w = u + 1``).
    """
    u, w = info.u, info.u + 1
    flat_ab = info.ab.reshape(-1, order="F")  # a view
    if not len(rows):
        return
    width = int(rows.lengths.max(initial=0)) if isinstance(rows, _SortedRows) else len(rows._slot)
    step = max(1, min(_CHUNK_ROWS, _CHUNK_PAIRS // max(1, len(_pairs(max(width, 1))[0]))))
    first = rows.first
    ordered = getattr(rows, "ordered", False)
    for lo in range(0, len(first), step):
        hi = min(lo + step, len(first))
        _, cols, vals = rows.gather(lo, hi, merge=True)
        pa, pb = _pairs(cols.shape[1])
        ci, cj = cols[:, pa], cols[:, pb]
        # (block rows whose states rise along the row: the columns do, pairs are (i <= j))
        i, j = (ci, cj) if ordered else (np.minimum(ci, cj), np.maximum(ci, cj))
        c0, c1 = int(first[lo]), int(j.max()) + 1
        place = (u + i - j) + (j - c0) * w
        flat_ab[c0 * w:c1 * w] += np.bincount(place.ravel(), (vals[:, pa] * vals[:, pb]).ravel(),
                                              minlength=(c1 - c0) * w)


#: Row pairs summed into the band at a time (:meth:`BandedInformation.from_jacobian`):
#: a few MB of temporaries.
_CHUNK_PAIRS = 1 << 16


class BandedInformation:
    """``H = A^T A`` in upper band storage (module doc).

    Parameters
    ----------
    ab : ndarray, shape (u + 1, n)
        ``ab[u + i - j, j] = H_ij`` for ``0 <= j - i <= u``.
    """

    def __init__(self, ab: np.ndarray):
        self.ab = ab
        self.u = ab.shape[0] - 1
        self.n = ab.shape[1]

    @classmethod
    def from_jacobian(cls, A, n: int | None = None, rows=None, min_bandwidth: int = 0) -> "BandedInformation":
        r"""The normal matrix of the sparse Jacobian ``A`` (its first ``n`` columns:
        all by default; its ``rows`` only when given), summed into the band a
        stretch of rows at a time, at least ``min_bandwidth`` wide.

        Each row ``a`` adds ``a_i a_j`` to ``H_ij`` for every pair ``i <= j``
        of its entries; a stretch of rows (by first column) reaches a
        stretch of columns, whose part of the band is summed by one
        ``bincount`` over the pairs' places in the band's storage, so no
        copy of ``A`` and no sparse ``H`` of the whole track is made (a
        sparse ``A_c^T A_c`` per chunk, its duplicates summed, was most of
        a long flight's linearisation).
        """
        A = sp.csr_matrix(A)
        n = A.shape[1] if n is None else int(n)
        if n < A.shape[1]:
            A = A[:, :n]  # (free clock offsets' columns: short tracks)
        rows = _SortedRows(A, rows)
        u = max(int((rows.last - rows.first).max(initial=0)), int(min_bandwidth))
        info = cls(np.zeros((u + 1, n), order="F"))  # LAPACK's layout: no hidden copy in the factorisation
        _sum_rows(info, rows)
        return info

    def add_chain(self, first, interior, last, upper) -> "BandedInformation":
        r"""Add a block-tridiagonal matrix of constant blocks, in place.

        With blocks of ``b`` indices (``n = N b``): diagonal blocks
        ``first``, ``interior`` (``N - 2`` times), ``last``, and ``upper`` at
        every ``(k, k + 1)`` (its transpose below), as the constant-velocity
        links of a uniform grid give (:meth:`dtrack.backend.graph.Problem.information`).

        Raises
        ------
        ValueError
            A nonzero entry lies outside the band (:func:`chain_bandwidth`).
        """
        return self.add_chain_patterns(*chain_patterns(first, interior, last, upper, self.u))

    def add_chain_patterns(self, diag, upper) -> "BandedInformation":
        """:meth:`add_chain` from the blocks' places in the band (:func:`chain_patterns`)."""
        b = diag.shape[2]
        nb = self.n // b
        if nb * b != self.n or diag.shape[1] != self.u + 1:
            raise ValueError("add_chain: the blocks do not fit the band")
        if nb < 2:
            return self  # one block: no link
        # block k's columns k b .. k b + b - 1 (a view: the column axis split); no entry of the
        # band gets both a diagonal block's and a link's number, so the sums are the entry-wise ones
        ab = self.ab.T.reshape(nb, b, self.u + 1)  # (block, column in it, band row); contiguous for LAPACK's layout
        ab[0] += diag[0].T
        ab[1:-1] += diag[1].T[None]
        ab[-1] += diag[2].T
        ab[1:] += upper.T[None]
        return self

    def diagonal(self) -> np.ndarray:
        return self.ab[self.u].copy()

    def toarray(self) -> np.ndarray:
        """Dense ``H`` (for tests)."""
        H = np.zeros((self.n, self.n))
        for k in range(self.u + 1):
            d = self.u - k
            idx = np.arange(d, self.n)
            H[idx - d, idx] = self.ab[k, d:]
            H[idx, idx - d] = self.ab[k, d:]
        return H

    def solve_damped(self, damping, rhs, overwrite: bool = False) -> np.ndarray:
        """``(H + diag(damping))^{-1} rhs`` by a banded Cholesky; with ``overwrite``
        in this object's storage (no copy of the band: it holds the factor after).

        Raises
        ------
        numpy.linalg.LinAlgError
            The damped matrix is not positive definite.
        """
        ab = self.ab if overwrite and self.ab.flags.f_contiguous else np.array(self.ab, order="F")
        ab[self.u] += damping
        with one_blas_thread():
            return sla.solveh_banded(ab, rhs, overwrite_ab=True, check_finite=False)

    def cholesky(self, overwrite: bool = False) -> "BandedCholesky":
        """The factor of ``H`` scaled to unit diagonal (module doc); with
        ``overwrite`` in this object's storage (no copy: it holds the factor after).

        Raises
        ------
        SingularInformation
            A zero, non-finite or singular pivot (its column in ``index``).
        """
        d = self.ab[self.u]
        bad = ~np.isfinite(d) | (d <= 0)
        if bad.any():
            raise SingularInformation(int(np.argmax(bad)), "zero or non-finite information")
        if not np.all(np.isfinite(self.ab)):
            raise SingularInformation(int(np.argmax(~np.isfinite(self.ab).all(axis=0))), "non-finite information")
        scale = 1.0 / np.sqrt(d)
        ab = self.ab if overwrite and self.ab.flags.f_contiguous else np.array(self.ab, order="F")
        for k in range(self.u + 1):
            off = self.u - k  # row k holds H[j - off, j]
            ab[k, off:] *= scale[:self.n - off] * scale[off:]
        try:
            with one_blas_thread():
                cb = sla.cholesky_banded(ab, overwrite_ab=True, lower=False, check_finite=False)
        except np.linalg.LinAlgError as exc:
            m = re.search(r"(\d+)", str(exc))
            raise SingularInformation(int(m.group(1)) - 1 if m else 0, "not positive definite") from None
        pivots = cb[self.u]
        if pivots.min() < SINGULAR_PIVOT:
            raise SingularInformation(int(np.argmin(pivots)), "singular to working precision")
        return BandedCholesky(cb, scale)


class BandedCholesky:
    """``D^{-1/2} H D^{-1/2} = U^T U`` with ``U`` in upper band storage.

    Parameters
    ----------
    cb : ndarray, shape (u + 1, n)
        ``U`` as LAPACK ``pbtrf`` leaves it.
    scale : ndarray, shape (n,)
        ``D^{-1/2}``.
    """

    def __init__(self, cb: np.ndarray, scale: np.ndarray):
        self.cb = cb
        self.scale = scale
        self.u = cb.shape[0] - 1
        self.n = cb.shape[1]
        self._patterns = {}  # (rows, columns) -> where a dense block's entries lie in the band

    def log_det(self) -> float:
        r"""``ln det H``: with ``H = D^{1/2} U^T U D^{1/2}``,
        ``-2 \sum \ln s_i + 2 \sum \ln U_{ii}`` (``s``: ``scale``, ``D^{-1/2}``)."""
        return float(2.0 * (np.log(self.cb[self.u]).sum() - np.log(self.scale).sum()))

    def solve(self, rhs) -> np.ndarray:
        """``H^{-1} rhs`` (``rhs`` of shape (n,) or (n, k))."""
        rhs = np.asarray(rhs, dtype=float)
        s = self.scale if rhs.ndim == 1 else self.scale[:, None]
        with one_blas_thread():
            return s * sla.cho_solve_banded((self.cb, False), s * rhs, check_finite=False)

    def _dense_rows(self, i0: int, i1: int, j1: int) -> np.ndarray:
        """Dense ``U[i0:i1, i0:j1]`` read from the band.

        In LAPACK's column-major band ``U_ij = cb[u + i - j, j]`` lies at
        ``u + i + u j`` of the flat storage: the rows are one strided view
        (steps 1 and ``u``), whose entries outside the band (other entries
        of the storage) are masked to zero.
        """
        shape = (i1 - i0, j1 - i0)
        pattern = self._patterns.get(shape)
        if pattern is None:
            ii, jj = np.indices(shape)
            d = jj - ii
            inside = (d >= 0) & (d <= self.u)
            pattern = self._patterns[shape] = (inside, (self.u - d)[inside], jj[inside])
        inside, band_row, col = pattern
        if self.cb.flags.f_contiguous and self.u > 0:
            flat = self.cb.reshape(-1, order="F")  # a view
            step = flat.strides[0]
            view = np.lib.stride_tricks.as_strided(flat[self.u + i0 * (self.u + 1):], shape=shape,
                                                   strides=(step, self.u * step), writeable=False)
            return np.where(inside, view, 0.0)
        out = np.zeros(shape)
        out[inside] = self.cb[band_row, i0 + col]
        return out

    def windows(self, block: int, scaled: bool = True):
        """Dense windows of ``H^{-1}`` from the end of the track to its start (module doc).

        Parameters
        ----------
        block : int
            Rows per step, ``c`` (a multiple of the state size keeps each
            state's block within one step's rows).
        scaled : bool
            False: the windows of ``H_s^{-1}`` (of the unit-diagonal matrix;
            ``H^{-1} = D^{-1/2} H_s^{-1} D^{-1/2}``, ``scale`` is ``D^{-1/2}``),
            for a caller that scales its few entries itself.

        Yields
        ------
        start : int
            First index of the window.
        rows : int
            ``c`` (fewer at the end): the window's first ``rows`` indices
            are this step's new rows.
        sigma : ndarray, shape (rows + k, rows + k)
            ``H^{-1}`` over ``[start, start + rows + k)``, ``k = min(u, n - start - rows)``;
            valid until the next step.
        """
        n, u = self.n, self.u
        block = max(1, int(block))
        starts = list(range(0, n, block))
        window = np.zeros((0, 0))
        for i0 in reversed(starts):
            i1 = min(i0 + block, n)
            j1 = min(i1 + u, n)
            c, k = i1 - i0, j1 - i1
            U = self._dense_rows(i0, i1, j1)
            U_II, U_IK = U[:, :c], U[:, c:]
            sigma_KK = window[:k, :k]
            with one_blas_thread():
                # U_II^{-1} once (LAPACK trtri; U_II is of the unit-diagonal matrix, so
                # its pivots are bounded below), then products only
                U_inv, info = dtrtri(U_II, lower=0)
                if info:
                    raise SingularInformation(i0 + info - 1, "singular pivot")
                X = U_inv @ (U_IK @ sigma_KK)
                sigma_II = U_inv @ (U_inv.T + U_IK @ X.T)
            sigma_II = 0.5 * (sigma_II + sigma_II.T)
            new = np.empty((c + k, c + k))
            new[:c, :c] = sigma_II
            new[:c, c:] = -X
            new[c:, :c] = -X.T
            new[c:, c:] = sigma_KK
            window = new
            if scaled:
                s = self.scale[i0:j1]
                yield i0, c, window * s[:, None] * s[None, :]
            else:
                yield i0, c, window

    def leverages(self, A, block: int | None = None) -> np.ndarray:
        r"""``h_i = a_i^T H^{-1} a_i`` for every row ``a_i`` of the sparse ``A``, in one sweep.

        A row whose columns lie within ``u + 1`` consecutive indices (every
        row of the ``A`` whose ``H = A^T A`` this factors, by the definition
        of ``u``) lies inside the window of the step holding its first
        column, ``[i_0, i_1 + u)``; with ``a_i``'s entries ``v`` at columns
        ``c`` (``k`` of them) and the window ``W``

        .. math::

            h_i = \sum_{a, b} v_a W_{c_a c_b} v_b

        from the ``k x k`` entries of the window gathered per row (a dense
        ``M W M^T`` over the window's width did 20 times the work: the rows
        hold 4 entries in 85 columns).  Memory: one window and the step's
        rows; no copy of ``A`` or of the band.  Time: O(n u^2) for the sweep
        plus O(nnz k) for the rows.

        Parameters
        ----------
        A : scipy.sparse matrix or BlockJacobian, shape (rows, >= n)
            Only its first ``n`` columns are read (a row reaching further is
            an error).
        block : int, optional
            Rows of the sweep per step (``u + 1`` rounded up to a multiple
            of 4 by default).

        Returns
        -------
        ndarray, shape (rows,)
            0 for an empty row.

        Raises
        ------
        ValueError
            A row spans more than ``u + 1`` columns or reaches past ``n``.
        """
        sources = A.groups if isinstance(A, BlockJacobian) else [_SortedRows(A)]
        lev = np.zeros(A.shape[0])
        sources = [r for r in sources if len(r)]
        if not sources:
            return lev
        n, u = self.n, self.u
        if (max(int((r.last - r.first).max()) for r in sources) > u
                or max(int(r.last.max()) for r in sources) >= n):
            raise ValueError("leverages: a row of A reaches outside the band of its information")
        block = 4 * -(-(u + 1) // 4) if block is None else max(1, int(block))
        # the sorted rows of each step: [bounds[i], bounds[i + 1]) for the step at i block
        edges = np.arange(0, n + block, block)
        bounds = [np.searchsorted(r.first, edges) for r in sources]
        with one_blas_thread():
            for start, c, sigma in self.windows(block, scaled=False):
                for r, bd in zip(sources, bounds):
                    lo, hi = bd[start // block], bd[start // block + 1]
                    if lo == hi:
                        continue
                    # each row's entries (padded with weight 0 at a column of the row)
                    rows, cols, vals = r.gather(lo, hi)
                    cols = cols - start
                    vals = vals * self.scale[start + cols]  # a_i D^{-1/2}: the window is of H_s^{-1}
                    W = sigma[cols[:, :, None], cols[:, None, :]]  # each row's k x k of the window
                    lev[rows] = (np.einsum("rab,rb->ra", W, vals) * vals).sum(axis=1)
        return lev

    def diagonal_blocks(self, size: int, blocks=None) -> np.ndarray:
        """Diagonal blocks ``H^{-1}[k size:(k + 1) size]`` (all ``n // size`` by default).

        Returns
        -------
        ndarray, shape (len(blocks), size, size)
        """
        nb = self.n // size
        blocks = np.arange(nb) if blocks is None else np.asarray(blocks, dtype=int)
        # the asked blocks by index (no dict of one entry per block: a long track's was 7 MB)
        order = np.argsort(blocks, kind="stable")
        ordered = blocks[order]
        out = np.empty((len(blocks), size, size))
        step = size * max(1, -(-self.u // size))
        first = int(blocks.min()) if len(blocks) else nb
        within = np.arange(size)
        for start, rows, sigma in self.windows(step):
            lo, hi = np.searchsorted(ordered, [start // size, (start + rows) // size])
            if hi > lo:
                j = order[lo:hi]
                at = (blocks[j] * size - start)[:, None] + within  # each block's rows in the window
                out[j] = sigma[at[:, :, None], at[:, None, :]]
            if start <= first * size:
                break  # the sweep runs from the end: the earlier blocks are not asked for
        return out
