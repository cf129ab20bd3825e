"""Host-side sparsity patterns.

A pattern is fixed, hashable host data (numpy index arrays).  Everything that
needs sorting is done once, in the constructor or lazily on first use, so that
turning a values vector into a CSC matrix per call is a gather plus a
segmented sum (``np.add.reduceat``): no sorting, no ``scipy.sparse`` coercion.

Convention shared by every solver in this package: the operator is the
*Hermitian part* ``(A + A^H) / 2`` of the assembled matrix ``A``.  Store both
triangles (``(r, c)`` and ``(c, r)``) as independent entries; for a Hermitian
input the Hermitian part is ``A`` itself, bit for bit.  Gradients are exact
gradients of this definition, so for each stored entry they are the real-form
contraction of the symmetrised cotangent at that block.  Duplicated
``(row, col)`` entries are summed (COO semantics).
"""
from __future__ import annotations

import hashlib

import numpy as np
import scipy.sparse as sp

from ._quaternion import array_namespace


def _index_array(a, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 1 or not (np.issubdtype(a.dtype, np.integer) or a.size == 0):
        raise ValueError(f"{name} must be a 1-D integer array, got shape {a.shape} and dtype {a.dtype}")
    a = a.astype(np.int64)
    a.setflags(write=False)
    return a


def _digest(*parts) -> str:
    h = hashlib.blake2b(digest_size=16)
    for p in parts:
        h.update(p if isinstance(p, bytes) else str(p).encode())
        h.update(b"|")
    return h.hexdigest()


class _Structure:
    """CSC layout of the Hermitian part of an ``n x n`` matrix given by COO entries.

    Entry ``k`` at ``(i_k, j_k)`` contributes ``e_k / 2`` to ``(i_k, j_k)`` and
    ``conj(e_k) / 2`` to ``(j_k, i_k)``.  The diagonal is always present (an
    optional ``diag`` vector is added to it, used for shifts), so factorizations
    never meet a structurally missing pivot.  With ``lower=True`` only the
    lower triangle is kept (what CHOLMOD reads).
    """

    __slots__ = ("n", "lower", "is_complex", "digest", "indptr", "indices", "_src", "_conj", "_starts", "_n_entries")

    def __init__(self, rows, cols, n: int, lower: bool, is_complex: bool, digest: str):
        k = len(rows)
        d = np.arange(n, dtype=np.int64)
        r = np.concatenate([rows, cols, d])
        c = np.concatenate([cols, rows, d])
        src = np.concatenate([np.arange(k), np.arange(k), k + d])
        conj = np.concatenate([np.zeros(k, bool), np.ones(k, bool), np.zeros(n, bool)])  # transposed copies
        if lower:
            keep = r >= c
            r, c, src, conj = r[keep], c[keep], src[keep], conj[keep]
        key = c * n + r  # column-major order = CSC
        order = np.argsort(key, kind="stable")
        key = key[order]
        starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
        uniq = key[starts]
        idx_t = np.int32 if n < 2**31 - 1 and len(uniq) < 2**31 - 1 else np.int64
        self.n = n
        self.lower = lower
        self.is_complex = is_complex
        self.digest = digest
        self.indices = (uniq % n).astype(idx_t)
        self.indptr = np.searchsorted(uniq // n, np.arange(n + 1)).astype(idx_t)
        self._src = src[order]
        self._conj = conj[order]
        self._starts = starts
        self._n_entries = k

    @property
    def nnz(self) -> int:
        return len(self.indices)

    def data(self, entries: np.ndarray, diag: np.ndarray | None = None) -> np.ndarray:
        """CSC data vector for COO ``entries`` (and an optional diagonal addition)."""
        entries = np.asarray(entries)
        if entries.shape != (self._n_entries,):
            raise ValueError(f"expected {self._n_entries} entries, got shape {entries.shape}")
        extra = np.zeros(self.n, entries.dtype) if diag is None else np.asarray(diag, entries.dtype) * 2.0
        v = np.concatenate([entries, extra])[self._src]
        if np.iscomplexobj(v):
            np.conjugate(v, out=v, where=self._conj)
        return 0.5 * np.add.reduceat(v, self._starts)

    def csc(self, entries: np.ndarray, diag: np.ndarray | None = None) -> sp.csc_matrix:
        """``scipy.sparse.csc_matrix`` of the Hermitian part (lower triangle if ``lower``)."""
        a = sp.csc_matrix((self.data(entries, diag), self.indices, self.indptr), shape=(self.n, self.n))
        a.has_sorted_indices = True
        return a


class _PatternBase:
    """Immutable, hashable (by digest) pattern; subclasses define the entry expansion."""

    __slots__ = ("rows", "cols", "shape", "digest", "_memo")
    _kind = ""

    def __init__(self, rows, cols, n: int):
        rows, cols = _index_array(rows, "rows"), _index_array(cols, "cols")
        if rows.shape != cols.shape:
            raise ValueError(f"rows and cols differ in length: {rows.shape} vs {cols.shape}")
        n = int(n)
        if n <= 0:
            raise ValueError(f"matrix size must be positive, got {n}")
        if rows.size and (rows.min() < 0 or cols.min() < 0 or rows.max() >= n or cols.max() >= n):
            raise ValueError(f"row/col indices must lie in [0, {n})")
        sets = object.__setattr__
        sets(self, "rows", rows)
        sets(self, "cols", cols)
        sets(self, "shape", (n, n))
        sets(self, "digest", _digest(self._kind, n, rows.tobytes(), cols.tobytes()))
        sets(self, "_memo", {})

    def __setattr__(self, name, value):
        raise AttributeError(f"{type(self).__name__} is immutable")

    def __hash__(self):
        return hash(self.digest)

    def __eq__(self, other):
        return type(other) is type(self) and other.digest == self.digest

    def __repr__(self):
        return f"{type(self).__name__}(n={self.shape[0]}, nnz={self.nnz}, digest={self.digest[:8]})"

    @property
    def nnz(self) -> int:
        """Number of stored entries P (blocks for a quaternionic pattern)."""
        return len(self.rows)

    @property
    def diagonal_mask(self) -> np.ndarray:
        return self.rows == self.cols

    def _cached(self, key, make):
        memo = self._memo
        if key not in memo:
            memo[key] = make()
        return memo[key]


class SparsePattern(_PatternBase):
    """Sparsity pattern of a real square matrix (COO ``rows``, ``cols``).

    Parameters
    ----------
    rows, cols : int arrays of shape (P,)
        Coordinates of the stored entries.  Store both triangles of a symmetric
        matrix; duplicates are summed.
    shape : tuple (n, n)
        Matrix shape (square).

    Example
    -------
    >>> p = SparsePattern([0, 1, 1, 0], [0, 1, 0, 1], (2, 2))
    >>> p.to_csc(np.array([2.0, 3.0, 1.0, 1.0])).toarray()
    array([[2., 1.],
           [1., 3.]])
    """

    __slots__ = ()
    _kind = "real"

    def __init__(self, rows, cols, shape):
        shape = tuple(int(s) for s in shape)
        if len(shape) != 2 or shape[0] != shape[1]:
            raise ValueError(f"shape must be square (n, n), got {shape}")
        super().__init__(rows, cols, shape[0])

    @property
    def n(self) -> int:
        return self.shape[0]

    def structure(self, lower: bool) -> _Structure:
        """CSC layout of the symmetric part (``lower``: lower triangle only), built once."""
        return self._cached(
            ("structure", lower),
            lambda: _Structure(self.rows, self.cols, self.n, lower, False, _digest(self.digest, "real", lower)),
        )

    def to_csc(self, values) -> sp.csc_matrix:
        """Full CSC matrix of the Hermitian part for ``values`` of shape (P,)."""
        return self.structure(False).csc(np.asarray(values, np.float64))

    def pinned(self, index: int) -> tuple[SparsePattern, np.ndarray]:
        """Pattern with row and column ``index`` deleted.

        Returns
        -------
        (pattern, keep)
            The ``(n-1) x (n-1)`` pattern and the indices of the entries kept,
            so that ``values[keep]`` are its values.
        """
        index = int(index) % self.n

        def make():
            keep = np.flatnonzero((self.rows != index) & (self.cols != index))
            shift = lambda a: a - (a > index)  # noqa: E731 - renumber past the pin
            return SparsePattern(shift(self.rows[keep]), shift(self.cols[keep]), (self.n - 1,) * 2), keep

        return self._cached(("pinned", index), make)


def _block_coords(rows, cols, b: int):
    a = np.arange(b)
    r = (b * rows[:, None, None] + a[None, :, None]) + 0 * a[None, None, :]
    c = (b * cols[:, None, None] + a[None, None, :]) + 0 * a[None, :, None]
    return r.ravel(), c.ravel()


class QuaternionPattern(_PatternBase):
    """Block pattern of a quaternionic ``V x V`` matrix.

    Entry ``k`` is the quaternion ``qvalues[k]`` (shape (4,), order w, x, y, z)
    at block ``(rows[k], cols[k])``: ``(A x)_r = sum_k q_k * x_{c_k}`` (Hamilton
    product).  Its real ``4V x 4V`` form has ``L(q)`` at block (r, c); its complex
    ``2V x 2V`` form has ``[[z1, -conj z2], [z2, conj z1]]``.  A quaternionic
    Hermitian matrix stores both ``(r, c)`` and ``(c, r)`` (with conjugate
    values); only the Hermitian part is used (see module docstring).

    Parameters
    ----------
    rows, cols : int arrays of shape (P,)
        Block coordinates; duplicates are summed.
    n_blocks : int
        V, the number of quaternion unknowns.

    Example
    -------
    >>> p = QuaternionPattern([0, 1], [0, 1], 2)
    >>> p.complex_form(np.array([[2.0, 0, 0, 0], [3.0, 0, 0, 0]])).toarray().real
    array([[2., 0., 0., 0.],
           [0., 2., 0., 0.],
           [0., 0., 3., 0.],
           [0., 0., 0., 3.]])
    """

    __slots__ = ()
    _kind = "quaternion"

    def __init__(self, rows, cols, n_blocks: int):
        super().__init__(rows, cols, n_blocks)

    @property
    def n_blocks(self) -> int:
        return self.shape[0]

    # -- complex form (what the solvers factor) --------------------------------
    @property
    def complex_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """COO coordinates (4P,) of the complex-form entries."""
        return self._cached("ccoords", lambda: _block_coords(self.rows, self.cols, 2))

    def complex_entries(self, qvalues):
        """Complex-form COO entries (4P,): blocks ``[[z1, -conj z2], [z2, conj z1]]`` row-major."""
        xp = array_namespace(qvalues)
        w, x, y, z = (qvalues[:, i] for i in range(4))
        z1, z2 = w + 1j * x, y - 1j * z
        return xp.stack([z1, -z2.conj(), z2, z1.conj()], axis=1).reshape(-1)

    def complex_structure(self, lower: bool) -> _Structure:
        """CSC layout of the complex ``2V x 2V`` form (``lower``: lower triangle only)."""
        return self._cached(
            ("cstructure", lower),
            lambda: _Structure(*self.complex_coords, 2 * self.n_blocks, lower, True, _digest(self.digest, "complex", lower)),
        )

    def complex_form(self, qvalues) -> sp.csc_matrix:
        """Full complex ``2V x 2V`` CSC matrix (Hermitian part)."""
        return self.complex_structure(False).csc(self.complex_entries(np.asarray(qvalues, np.float64)))

    # -- real form (for comparison and benchmarks) ------------------------------
    @property
    def real_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """COO coordinates (16P,) of the real-form entries."""
        return self._cached("rcoords", lambda: _block_coords(self.rows, self.cols, 4))

    def real_entries(self, qvalues):
        """Real-form COO entries (16P,): the blocks ``L(q_k)`` flattened row-major."""
        xp = array_namespace(qvalues)
        w, x, y, z = (qvalues[:, i] for i in range(4))
        rows = [[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]
        return xp.stack([e for row in rows for e in row], axis=1).reshape(-1)

    def real_structure(self, lower: bool) -> _Structure:
        """CSC layout of the real ``4V x 4V`` form (``lower``: lower triangle only)."""
        return self._cached(
            ("rstructure", lower),
            lambda: _Structure(*self.real_coords, 4 * self.n_blocks, lower, False, _digest(self.digest, "realform", lower)),
        )

    def real_form(self, qvalues) -> sp.csc_matrix:
        """Full real ``4V x 4V`` CSC matrix (symmetric part)."""
        return self.real_structure(False).csc(self.real_entries(np.asarray(qvalues, np.float64)))
