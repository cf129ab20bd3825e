"""Independent NumPy/SciPy reference assembly of the discrete Dirac operator and E(ρ).

Used ONLY by the benchmarks and the tests, never by the library; it deliberately does not
import qsa_jax. Written from the thesis (Eq. 4.2, 4.3, 4.5) and errata.md:

* Face (i, j, k) counter-clockwise; the edge opposite corner c is e_c = f_{c+2} − f_{c+1}
  (e_i = f_k − f_j, e_j = f_i − f_k, e_k = f_j − f_i), a purely imaginary quaternion.
* A quaternion matrix is written in real form: each entry q becomes the 4×4 block of left
  multiplication L(q) (Eq. 4.1).
* D (|F|×|V|): block (t, i) = −e_i / (2 A_t). R(ρ): block (t, i) = ρ_i / 3.
* E(ρ) (Eq. 4.5) = Σ_t over corner pairs (a, b) of
  −e_a e_b / (4 A_t) + (ρ_a e_b − ρ_b e_a) / 6 + A_t ρ_a ρ_b / 9   (= A† M_F A, errata 1).
* The cotangent matrix C is positive semidefinite: C_ij = −½ (cot α + cot β), C_ii = −Σ C_ij.

Everything is vectorised over faces; a SciPy CSR matrix is returned.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = [
    "hamilton",
    "left_matrix",
    "face_areas",
    "face_normals",
    "vertex_areas",
    "cotan_laplacian",
    "dirac_operator",
    "potential_operator",
    "spin_matrix",
    "spin_matrix_coo",
]


def hamilton(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product in scalar/vector form: (p0 q0 − p·q, p0 q + q0 p + p × q)."""
    p0, pv = p[..., :1], p[..., 1:]
    q0, qv = q[..., :1], q[..., 1:]
    scalar = p0 * q0 - np.sum(pv * qv, axis=-1, keepdims=True)
    vector = p0 * qv + q0 * pv + np.cross(pv, qv)
    return np.concatenate([scalar, vector], axis=-1)


def left_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4, 4) real matrices of left multiplication, built column by column: L(q) e_c = q e_c."""
    basis = np.eye(4)
    cols = [hamilton(q, np.broadcast_to(basis[c], q.shape)) for c in range(4)]
    return np.stack(cols, axis=-1)


def _edges(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    p = V[F]  # (F, 3, 3): corner, coordinate
    # e[:, c] = p[c+2] − p[c+1]
    return np.roll(p, -2, axis=1) - np.roll(p, -1, axis=1)


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    p = V[F]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    p = V[F]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Barycentric areas Σ_{t∋i} A_t / 3."""
    return np.bincount(F.ravel(), weights=np.repeat(face_areas(V, F) / 3.0, 3), minlength=len(V))


def cotan_laplacian(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Positive-semidefinite cotangent matrix C (V×V CSR)."""
    p = V[F]
    rows, cols, vals = [], [], []
    for c in range(3):
        a, b = (c + 1) % 3, (c + 2) % 3
        u, w = p[:, a] - p[:, c], p[:, b] - p[:, c]
        cot = np.sum(u * w, axis=1) / np.linalg.norm(np.cross(u, w), axis=1)
        # the angle at corner c is opposite the edge (a, b)
        rows += [F[:, a], F[:, b], F[:, a], F[:, b]]
        cols += [F[:, b], F[:, a], F[:, a], F[:, b]]
        vals += [-0.5 * cot, -0.5 * cot, 0.5 * cot, 0.5 * cot]
    n = len(V)
    return sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()


def _face_vertex(F: np.ndarray, q: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Real-form (4F × 4V) CSR with quaternion q[t, c] at block (t, F[t, c])."""
    nF = len(F)
    blocks = left_matrix(q)  # (F, 3, 4, 4)
    a, b = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    rows = 4 * np.arange(nF)[:, None, None, None] + a[None, None]
    cols = 4 * F[:, :, None, None] + b[None, None]
    rows = np.broadcast_to(rows, blocks.shape)
    return sp.coo_matrix(
        (blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(4 * nF, 4 * n_vertices)
    ).tocsr()


def dirac_operator(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """D of Eq. (4.2) in real form (4F × 4V)."""
    e = _edges(V, F)
    A = face_areas(V, F)
    q = np.concatenate([np.zeros(e.shape[:2] + (1,)), -e / (2.0 * A[:, None, None])], axis=-1)
    return _face_vertex(F, q, len(V))


def _corner_rho(F: np.ndarray, rho: np.ndarray, rho_on: str) -> np.ndarray:
    rho = np.asarray(rho, dtype=np.float64)
    if rho_on == "vertex":
        return rho[F]
    if rho_on == "face":
        return np.repeat(rho[:, None], 3, axis=1)
    raise ValueError(rho_on)


def potential_operator(V: np.ndarray, F: np.ndarray, rho, rho_on: str = "vertex") -> sp.csr_matrix:
    """R(ρ) of Eq. (4.3) in real form (4F × 4V)."""
    r = _corner_rho(F, rho, rho_on)
    q = np.zeros(F.shape + (4,))
    q[..., 0] = r / 3.0
    return _face_vertex(F, q, len(V))


def _local_spin(V: np.ndarray, F: np.ndarray, rho, rho_on: str) -> np.ndarray:
    """Per-face quaternions q[t, a, b] of Eq. (4.5), shape (F, 3, 3, 4)."""
    e = _edges(V, F)  # (F, 3, 3)
    A = face_areas(V, F)
    r = _corner_rho(F, rho, rho_on)
    eq = np.concatenate([np.zeros(e.shape[:2] + (1,)), e], axis=-1)  # imaginary quaternions
    ea = np.broadcast_to(eq[:, :, None, :], (len(F), 3, 3, 4))
    eb = np.broadcast_to(eq[:, None, :, :], (len(F), 3, 3, 4))
    ra, rb = r[:, :, None, None], r[:, None, :, None]
    At = A[:, None, None, None]
    q = -hamilton(ea, eb) / (4.0 * At) + (ra * eb - rb * ea) / 6.0
    q[..., 0] += (A[:, None, None] * r[:, :, None] * r[:, None, :]) / 9.0
    return q


def spin_matrix(V: np.ndarray, F: np.ndarray, rho, rho_on: str = "vertex") -> sp.csr_matrix:
    """E(ρ) of Eq. (4.5), real form (4V × 4V) CSR, built the efficient way.

    The quaternion entries are summed into the V×V block pattern with one sort (np.unique on
    the 9F corner pairs) and np.bincount; the real-form CSR arrays are then written directly
    (no second sort). This is what a careful NumPy/SciPy implementation does per call.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    n = len(V)
    q = _local_spin(V, F, rho, rho_on).reshape(-1, 4)
    r = np.repeat(F, 3, axis=1).ravel()  # corner a of pair (a, b)
    c = np.tile(F, (1, 3)).ravel()  # corner b
    keys, inverse = np.unique(r * n + c, return_inverse=True)
    P = len(keys)
    blocks = np.stack([np.bincount(inverse, weights=q[:, k], minlength=P) for k in range(4)], 1)
    br, bc = keys // n, keys % n
    L = left_matrix(blocks)  # (P, 4, 4)
    row_count = np.bincount(br, minlength=n)
    row_start = np.concatenate([[0], np.cumsum(row_count)])  # first block of each block row
    k = np.arange(P) - row_start[br]  # position of the block within its block row
    nr = row_count[br]
    i = np.arange(4)[None, :, None]
    j = np.arange(4)[None, None, :]
    pos = 16 * row_start[br][:, None, None] + i * 4 * nr[:, None, None] + 4 * k[:, None, None] + j
    data = np.empty(16 * P)
    indices = np.empty(16 * P, dtype=np.int64)
    data[pos.ravel()] = L.ravel()
    indices[pos.ravel()] = np.broadcast_to(4 * bc[:, None, None] + j, (P, 4, 4)).ravel()
    indptr = (16 * row_start[:-1][:, None] + np.arange(4)[None, :] * 4 * row_count[:, None]).ravel()
    indptr = np.concatenate([indptr, [16 * P]])
    return sp.csr_matrix((data, indices, indptr), shape=(4 * n, 4 * n))


def spin_matrix_coo(V: np.ndarray, F: np.ndarray, rho, rho_on: str = "vertex") -> sp.csr_matrix:
    """E(ρ) the plain way: 16 real entries per face corner pair into one COO, then CSR."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    n = len(V)
    L = left_matrix(_local_spin(V, F, rho, rho_on))  # (F, 3, 3, 4, 4)
    i = np.arange(4)[:, None]
    j = np.arange(4)[None, :]
    rows = 4 * F[:, :, None, None, None] + i
    cols = 4 * F[:, None, :, None, None] + j
    rows, cols = np.broadcast_arrays(rows, cols)
    return sp.coo_matrix((L.ravel(), (rows.ravel(), cols.ravel())), shape=(4 * n, 4 * n)).tocsr()
