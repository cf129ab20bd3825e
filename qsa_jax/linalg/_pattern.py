"""Host-side sparsity patterns.

A pattern is fixed, hashable host data (numpy index arrays).  Everything that
needs sorting is done once, in the constructor or lazily on first use, so that
turning a values vector into a CSC matrix per call is gathers only: no
sorting, no ``scipy.sparse`` coercion.

Convention shared by every solver in this package: the operator is the
*Hermitian part* ``(A + A^H) / 2`` of the assembled matrix ``A``.  Store both
triangles (``(r, c)`` and ``(c, r)``) as independent entries; for a Hermitian
input the Hermitian part is ``A`` itself, bit for bit.  Gradients are exact
gradients of this definition, so for each stored entry they are the real-form
contraction of the symmetrised cotangent at that block.  Duplicated
``(row, col)`` entries are summed (COO semantics).

Two CSC layouts implement this.  A *paired* pattern (every ``(r, c)`` stored
once together with ``(c, r)``, every diagonal entry present: what mesh
assembly produces) gets :class:`_PairedStructure`, built from the block
pattern without sorting the expanded entries, whose CSC data are two gathers
``(e_k + conj e_k') / 2``.  Any other pattern falls back to
:class:`_Structure` (sort once, then a gather and a segmented sum).  Both give
the same CSC matrix, bit for bit.
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp

from ._quaternion import array_namespace


# CSC layouts by digest, shared by equal patterns built anew (a solver that rebuilds its
# pattern object every call, say): the layout is sorted once per pattern, not once per object.
# Layouts of large systems are tens of MB, hence the small LRU.
_STRUCTURES: OrderedDict = OrderedDict()
_STRUCTURES_MAX = 8
_STRUCTURES_LOCK = threading.Lock()


def _shared_structure(digest: str, make):
    with _STRUCTURES_LOCK:
        hit = _STRUCTURES.get(digest)
        if hit is not None:
            _STRUCTURES.move_to_end(digest)
            return hit
    made = make()
    with _STRUCTURES_LOCK:
        _STRUCTURES[digest] = made
        while len(_STRUCTURES) > _STRUCTURES_MAX:
            _STRUCTURES.popitem(last=False)
    return made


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


class _PairedStructure:
    """CSC layout of the Hermitian part for a *paired* block pattern (see module docstring).

    ``rows, cols`` are the block coordinates of the ``P`` stored blocks, ``partner[k]`` the
    index of the block at ``(cols[k], rows[k])``, each block a ``bs x bs`` matrix whose
    entries are ``entries[k * bs**2 + b * bs + a]`` (row ``b``, column ``a``, row-major: the
    layout of ``complex_entries`` / ``real_entries``).  CSC slot ``(bs r + b, bs c + a)`` of
    the Hermitian part is ``(e[k, b, a] + conj e[partner k, a, b]) / 2``.  Positions are
    computed from the block pattern sorted once by (column, row); within a block column
    the expanded rows ``bs r + b`` are already in order.
    """

    __slots__ = ("n", "lower", "is_complex", "digest", "indptr", "indices", "_idx", "_idx_t", "_diag_pos", "_n_entries")

    def __init__(self, rows, cols, partner, n_blocks: int, bs: int, lower: bool, is_complex: bool, digest: str):
        p = len(rows)
        n = bs * n_blocks
        order = np.lexsort((rows, cols))  # by block column, then block row
        r, c, k = rows[order], cols[order], order
        counts = np.bincount(c, minlength=n_blocks)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(p) - start[c]  # rank of the block within its block column
        bsq = bs * bs
        parts_pos, parts_row, parts_idx, parts_idx_t = [], [], [], []
        if not lower:
            lengths = np.repeat(bs * counts, bs)
            indptr = np.concatenate([[0], np.cumsum(lengths)])
            for a in range(bs):
                for b in range(bs):
                    parts_pos.append(bsq * start[c] + a * bs * counts[c] + bs * rank + b)
                    parts_row.append(bs * r + b)
                    parts_idx.append(k * bsq + b * bs + a)
                    parts_idx_t.append(partner[k] * bsq + a * bs + b)
            diag_blocks = np.flatnonzero(r == c)
            dpos = [bsq * start[c[diag_blocks]] + a * bs * counts[c[diag_blocks]] + bs * rank[diag_blocks] + a
                    for a in range(bs)]
            diag_cols = [bs * c[diag_blocks] + a for a in range(bs)]
        else:
            strict = r > c
            g = np.bincount(c[strict], minlength=n_blocks)  # strictly lower blocks per block column
            lengths = (bs * g)[:, None] + (bs - np.arange(bs))[None, :]
            indptr = np.concatenate([[0], np.cumsum(lengths.ravel())])
            col_start = indptr[:-1].reshape(n_blocks, bs)
            ks, rs, cs = k[strict], r[strict], c[strict]
            rank_s = rank[strict] - (counts - g)[cs]  # rank among the strictly lower blocks
            for a in range(bs):
                for b in range(bs):
                    parts_pos.append(col_start[cs, a] + (bs - a) + bs * rank_s + b)
                    parts_row.append(bs * rs + b)
                    parts_idx.append(ks * bsq + b * bs + a)
                    parts_idx_t.append(partner[ks] * bsq + a * bs + b)
            dk = k[r == c]
            dc = c[r == c]
            for a in range(bs):
                for b in range(a, bs):
                    parts_pos.append(col_start[dc, a] + (b - a))
                    parts_row.append(bs * dc + b)
                    parts_idx.append(dk * bsq + b * bs + a)
                    parts_idx_t.append(partner[dk] * bsq + a * bs + b)
            dpos = [col_start[dc, a] for a in range(bs)]
            diag_cols = [bs * dc + a for a in range(bs)]
        nnz = int(indptr[-1])
        idx_t = np.int32 if max(n, nnz, p * bsq) < 2**31 - 1 else np.int64
        pos = np.concatenate(parts_pos)
        indices = np.empty(nnz, idx_t)
        indices[pos] = np.concatenate(parts_row)
        src = np.empty(nnz, idx_t)
        src[pos] = np.concatenate(parts_idx)
        src_t = np.empty(nnz, idx_t)
        src_t[pos] = np.concatenate(parts_idx_t)
        diag_pos = np.empty(n, idx_t)
        diag_pos[np.concatenate(diag_cols)] = np.concatenate(dpos)
        self.n = n
        self.lower = lower
        self.is_complex = is_complex
        self.digest = digest
        self.indptr = indptr.astype(idx_t)
        self.indices = indices
        self._idx, self._idx_t, self._diag_pos = src, src_t, diag_pos
        self._n_entries = p * bsq

    @property
    def nnz(self) -> int:
        return len(self.indices)

    def data(self, entries: np.ndarray, diag: np.ndarray | None = None) -> np.ndarray:
        """CSC data vector for COO ``entries`` (and an optional diagonal addition)."""
        entries = np.asarray(entries)
        if entries.shape != (self._n_entries,):
            raise ValueError(f"expected {self._n_entries} entries, got shape {entries.shape}")
        v = entries[self._idx]
        vt = entries[self._idx_t]
        if np.iscomplexobj(vt):
            np.conjugate(vt, out=vt)
        if diag is not None:  # (e + (conj e' + 2 d)) / 2: the rounding of _Structure's segmented sum
            vt[self._diag_pos] += 2.0 * np.asarray(diag, v.dtype)
        v += vt
        v *= 0.5
        return v

    def csc(self, entries: np.ndarray, diag: np.ndarray | None = None) -> sp.csc_matrix:
        """``scipy.sparse.csc_matrix`` of the Hermitian part (lower triangle if ``lower``)."""
        a = sp.csc_matrix((self.data(entries, diag), self.indices, self.indptr), shape=(self.n, self.n))
        a.has_sorted_indices = True
        return a


def _partners(rows, cols, n: int):
    """Index of the entry at ``(c, r)`` for each entry ``(r, c)``, or None if the pattern is not paired."""
    if len(rows) == 0:
        return None
    key = rows * n + cols
    order = np.argsort(key, kind="stable")
    sk = key[order]
    if np.any(sk[1:] == sk[:-1]):
        return None  # duplicates
    if np.count_nonzero(rows == cols) != n:
        return None  # a missing diagonal entry
    kt = cols * n + rows
    pos = np.minimum(np.searchsorted(sk, kt), len(sk) - 1)
    if not np.array_equal(sk[pos], kt):
        return None  # an entry without its transposed partner
    return order[pos]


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

    @property
    def partners(self):
        """``partners[k]``: the entry at ``(cols[k], rows[k])``; None unless the pattern is paired."""
        return self._cached("partners", lambda: _partners(self.rows, self.cols, self.shape[0]))

    def _structure(self, kind: str, bs: int, lower: bool, is_complex: bool):
        digest = _digest(self.digest, kind, lower)

        def make():
            partner = self.partners
            if partner is not None:
                return _PairedStructure(self.rows, self.cols, partner, self.shape[0], bs, lower, is_complex, digest)
            coords = (self.rows, self.cols) if bs == 1 else _block_coords(self.rows, self.cols, bs)
            return _Structure(*coords, bs * self.shape[0], lower, is_complex, digest)

        return _shared_structure(digest, make)


class SparsePattern(_PatternBase):
    """Sparsity pattern of a real square matrix (COO ``rows``, ``cols``).

    Parameters
    ----------
    rows, cols : int arrays of shape (P,)
        Coordinates of the stored entries.  Store both triangles of a symmetric
        matrix; duplicates are summed.
    shape : tuple (n, n)
        Matrix shape (square).

    Examples
    --------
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
        return self._cached(("structure", lower), lambda: self._structure("real", 1, lower, False))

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

    Examples
    --------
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
        if xp is np:  # the same numbers, written into one buffer
            q = np.asarray(qvalues)
            out = np.empty((len(q), 4), np.result_type(q.dtype, np.complex64))
            w, x, y, z = (q[:, i] for i in range(4))
            out.real[:, 0], out.imag[:, 0] = w, x
            out.real[:, 1], out.imag[:, 1] = -y, -z
            out.real[:, 2], out.imag[:, 2] = y, -z
            out.real[:, 3], out.imag[:, 3] = w, -x
            return out.reshape(-1)
        w, x, y, z = (qvalues[:, i] for i in range(4))
        z1, z2 = w + 1j * x, y - 1j * z
        return xp.stack([z1, -z2.conj(), z2, z1.conj()], axis=1).reshape(-1)

    def complex_structure(self, lower: bool) -> _Structure:
        """CSC layout of the complex ``2V x 2V`` form (``lower``: lower triangle only)."""
        return self._cached(("cstructure", lower), lambda: self._structure("complex", 2, lower, True))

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
        return self._cached(("rstructure", lower), lambda: self._structure("realform", 4, lower, False))

    def real_form(self, qvalues) -> sp.csc_matrix:
        """Full real ``4V x 4V`` CSC matrix (symmetric part)."""
        return self.real_structure(False).csc(self.real_entries(np.asarray(qvalues, np.float64)))
