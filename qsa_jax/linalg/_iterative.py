"""Iterative methods written once for numpy (host) and jax.numpy (device).

Each method is a fixed-shape ``body`` driven by :func:`while_loop`: a Python
loop for numpy (inside one host callback), ``lax.while_loop`` for JAX.  Arrays
are column blocks ``(n, k)``; inner products are real parts of complex ones,
which is the real-form inner product under the quaternion -> complex isometry.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import numpy as np



def while_loop(cond, body, state, xp):
    """``lax.while_loop`` semantics for numpy or jax.numpy."""
    if xp is np:
        while bool(cond(state)):
            state = body(state)
        return state
    return jax.lax.while_loop(cond, body, state)


def _dot(a, b, xp):
    """Column-wise real inner products ``Re sum(conj(a) * b)``."""
    return xp.real(xp.sum(a.conj() * b, axis=0))


def combine(s, c, xp):
    """``S @ C`` for a tall-skinny ``S`` and a tiny ``C``.

    Threaded OpenBLAS is pathologically slow on this shape (12-25 ms instead of
    0.5 ms for 80000x3 @ 3x1 on 2 busy cores): the host callbacks run with
    OpenBLAS single-threaded (:mod:`qsa_jax.linalg._blas`), where BLAS is 10x
    faster than numpy's einsum loop.
    """
    return s @ c


def hdot(a, b, xp):
    """``A^H B`` without a conjugated copy of the tall ``A`` (numpy: BLAS on transposed views)."""
    return (a.T @ b.conj()).conj() if xp is np else a.conj().T @ b


def _safe_div(a, b, xp):
    ok = b > 0
    return xp.where(ok, a / xp.where(ok, b, 1.0), 0.0)


class PCGResult(NamedTuple):
    x: object  # (n, k)
    iterations: object
    residual: object  # max over columns of ||b - A x|| / ||b|| (true residual)
    converged: object


def pcg(matvec: Callable, b, precond: Callable, *, rtol: float, max_iter: int, xp, bnorm=None) -> PCGResult:
    """Preconditioned conjugate gradients, one independent CG per column.

    ``matvec`` must be Hermitian positive semidefinite and ``b`` in its range;
    ``precond`` Hermitian positive (semi)definite.  A projected ``precond``
    (``Q T Q^H``) keeps the iterates in the range of ``Q``, which is how known
    null spaces are deflated.  Stops when every column has
    ``||r|| <= rtol ||b||`` (recursive residual) or after ``max_iter`` steps.
    ``bnorm`` (per column) replaces ``||b||`` as the reference, e.g. the norm of
    an input that ``b`` is a projection of: a projection at roundoff level then
    counts as zero instead of as a right-hand side to resolve.
    """
    b_norm = xp.sqrt(_dot(b, b, xp))
    bnorm = b_norm if bnorm is None else bnorm
    z = precond(b)
    state = (xp.zeros_like(b), b, z, _dot(b, z, xp), 0, b_norm)

    def cond(s):
        return xp.any(s[5] > rtol * bnorm) & (s[4] < max_iter)

    def body(s):
        x, r, p, rz, it, _ = s
        ap = matvec(p)
        alpha = _safe_div(rz, _dot(p, ap, xp), xp)
        x = x + alpha * p
        r = r - alpha * ap
        z = precond(r)
        rz_new = _dot(r, z, xp)
        p = z + _safe_div(rz_new, rz, xp) * p
        return x, r, p, rz_new, it + 1, xp.sqrt(_dot(r, r, xp))

    x, _, _, _, it, rnorm = while_loop(cond, body, state, xp)
    true_r = b - matvec(x)
    residual = xp.max(_safe_div(xp.sqrt(_dot(true_r, true_r, xp)), bnorm, xp))
    return PCGResult(x, it, residual, xp.all(rnorm <= rtol * bnorm))


class EigResult(NamedTuple):
    vector: object  # (n,) complex form, M-normalised
    value: object
    iterations: object
    residual: object
    n_solves: object  # preconditioner applications (right-hand-side columns)
    converged: object
    second: object = None  # lanczos: the second-lowest Ritz value (a gap estimate), else None


def relative_residual(y, ey, theta, mvec, floor, xp):
    """``||E y - theta M y||_{M^-1} / (||y||_M max(|theta|, floor))`` for columns of y."""
    r = ey - theta * (mvec[:, None] * y)
    rn = xp.sqrt(_dot(r, r / mvec[:, None], xp))
    yn = xp.sqrt(_dot(y, mvec[:, None] * y, xp))
    return r, rn / (yn * xp.maximum(xp.abs(theta), floor))


def _m_orthonormalizer(g, drop, xp):
    """Coefficients ``C`` with ``C^H G C = I`` on the kept directions of a Gram matrix (SVQB)."""
    d, z = xp.linalg.eigh(0.5 * (g + g.conj().T))
    keep = d > drop * xp.max(d)
    return z * xp.where(keep, 1.0 / xp.sqrt(xp.where(keep, d, 1.0)), 0.0)[None, :], keep


def rayleigh_ritz(s, es, mvec, n_want: int, xp):
    """Lowest ``n_want`` Ritz pairs of ``(E, M)`` on ``span(S)``, fixed shape.

    Rank deficiency (e.g. the zero P block of the first LOBPCG step) is
    handled by dropping directions, not columns: dropped directions get a huge
    Ritz value and are never selected.  A second SVQB pass on the explicit
    basis keeps it M-orthonormal to rounding even when S is nearly dependent,
    as it becomes near convergence.

    Returns
    -------
    theta : (n_want,), coeffs : (k, n_want) such that ``S @ coeffs`` are the Ritz vectors.
    """
    g = hdot(s, mvec[:, None] * s, xp)
    scale = _safe_div(1.0, xp.sqrt(xp.real(xp.diagonal(g))), xp)  # unit columns, done in the small space
    c1, _ = _m_orthonormalizer(g * scale[:, None] * scale[None, :], 1e-12, xp)
    c1 = scale[:, None] * c1
    q = combine(s, c1, xp)
    c2, keep = _m_orthonormalizer(hdot(q, mvec[:, None] * q, xp), 0.5, xp)
    c = c1 @ c2
    a = c.conj().T @ hdot(s, es, xp) @ c
    a = 0.5 * (a + a.conj().T)
    big = 2.0 * xp.sqrt(xp.sum(xp.abs(a) ** 2)) + 1.0
    theta, v = xp.linalg.eigh(a + xp.diag(xp.where(keep, 0.0, big)))
    return theta[:n_want], c @ v[:, :n_want]


def lobpcg(matvec: Callable, mvec, precond: Callable, y0, *, tol, max_iter: int, floor, xp) -> EigResult:
    """Smallest eigenpair of a Hermitian pencil ``(E, M)`` by block LOBPCG.

    Search space ``[Y, W, P]`` with ``W = precond(residual)``; one vector
    (``y0`` of shape (n, 1)) suffices for a quaternionic pencil in complex form:
    its eigenvalues are double (``{v, J v}``), and any vector of the
    eigenspace is the answer.  Larger blocks (n, m) accelerate when the gap is
    tiny, at m solves per iteration.  Converges when the lowest pair's
    :func:`relative_residual` is ``<= tol``.

    Parameters
    ----------
    matvec : E applied to (n, k) blocks
    mvec : (n,) positive diagonal of M
    precond : approximate ``(E + tau M)^-1`` on (n, m) blocks
    y0 : (n, m) initial block (full rank)
    """
    m = y0.shape[1]
    xmask = np.ones((3 * m, 1))
    xmask[:m] = 0.0  # rows of the Y block in [Y, W, P]
    xmask = xp.asarray(xmask)

    ey0 = matvec(y0)
    theta, c = rayleigh_ritz(y0, ey0, mvec, m, xp)
    y, ey = combine(y0, c, xp), combine(ey0, c, xp)
    r, res = relative_residual(y, ey, theta, mvec, floor, xp)
    zero = xp.zeros_like(y)
    state = (y, ey, zero, zero, theta, r, res[0], 0, 0)

    def cond(st):
        return (st[6] > tol) & (st[7] < max_iter)

    def body(st):
        y, ey, p, ep, _, r, _, it, ns = st
        w = precond(r)
        s = xp.concatenate([y, w, p], axis=1)
        es = xp.concatenate([ey, matvec(w), ep], axis=1)
        theta, c = rayleigh_ritz(s, es, mvec, m, xp)
        y = combine(s, c, xp)
        # E y explicitly (one matvec): the residual tested is the returned pair's own, not that
        # of a recurrence-updated E y that drifts from it (by ~3e-11 on meshes).
        ey = matvec(y)
        cp = c * xmask  # P = the [W, P] part of the new Ritz vectors (no cancellation, unlike y - Y c_y)
        p, ep = combine(s, cp, xp), combine(es, cp, xp)
        r, res = relative_residual(y, ey, theta, mvec, floor, xp)
        return y, ey, p, ep, theta, r, res[0], it + 1, ns + m

    y, ey, _, _, theta, _, res, it, ns = while_loop(cond, body, state, xp)
    return EigResult(y[:, 0], theta[0], it, res, ns, res <= tol)


def inverse_iteration(matvec: Callable, mvec, precond: Callable, y0, *, tol, max_iter: int, floor, xp) -> EigResult:
    """Plain inverse iteration ``y <- (E + tau M)^-1 M y`` (baseline for LOBPCG)."""

    def normalize(y):
        y = y / xp.sqrt(_dot(y, mvec[:, None] * y, xp))
        ey = matvec(y)
        theta = _dot(y, ey, xp)
        r, res = relative_residual(y, ey, theta, mvec, floor, xp)
        return y, theta, res[0]

    y, theta, res = normalize(y0[:, :1])
    state = (y, theta, res, 0)

    def cond(st):
        return (st[2] > tol) & (st[3] < max_iter)

    def body(st):
        y, theta, res = normalize(precond(mvec[:, None] * st[0]))
        return y, theta, res, st[3] + 1

    y, theta, res, it = while_loop(cond, body, state, xp)
    return EigResult(y[:, 0], theta[0], it, res, it, res <= tol)


def _mdot(v, x, mvec):
    """``V^H M x`` for a Fortran-ordered ``V`` (BLAS on transposed views: no conjugated copy of V)."""
    return (v.T @ (mvec * x).conj()).conj()


def lanczos(matvec: Callable, mvec, precond: Callable, y0, *, tol, max_iter: int, floor, xp=np,
            max_basis: int = 20, keep: int = 4) -> EigResult:
    """Smallest eigenpair of a Hermitian pencil ``(E, M)``, host only (numpy).

    A subspace method that accumulates the preconditioned residuals of the Ritz vector:
    ``V`` is M-orthonormal (classical Gram-Schmidt, twice), ``E V`` is stored, and the
    Ritz pair is the lowest of ``V^H E V``.  With ``precond = (E + tau M)^-1`` the
    expansion ``precond(E y - theta M y) = y - (theta + tau) precond(M y)`` makes ``V`` the
    Krylov space of ``(E + tau M)^-1 M``: this is Lanczos (shift-invert) with full
    reorthogonalisation and Rayleigh-Ritz on ``E`` itself, one solve and one ``E`` product
    per iteration, and it stays a convergent (Davidson) method for an inexact
    ``precond``.  When the basis reaches ``max_basis`` vectors it restarts from the
    ``keep`` lowest Ritz vectors (thick restart).  Converges when the Ritz pair's
    :func:`relative_residual` is ``<= tol``; iterations = solves.

    Parameters
    ----------
    matvec : E applied to (n,) vectors
    mvec : (n,) positive diagonal of M
    precond : approximate ``(E + tau M)^-1`` on (n,) vectors
    y0 : (n, m) initial vectors (m >= 1, linearly independent)
    """
    del xp  # numpy only: the basis grows
    n = y0.shape[0]
    max_basis = int(min(max_basis, n))
    keep = int(max(1, min(keep, max_basis - 1)))
    # only the first k columns are ever read: empty, not zeroed (2.8 MB each at V = 4.3k)
    v = np.empty((n, max_basis), complex, order="F")
    ev = np.empty((n, max_basis), complex, order="F")
    h = np.zeros((max_basis, max_basis), complex)
    k = 0

    def add(w):
        """M-orthonormalise ``w`` against ``V[:, :k]`` and append it; False if it is (numerically) in the span."""
        nonlocal k
        w = np.asarray(w, complex).ravel()
        norm0 = np.sqrt(np.real(np.vdot(w, mvec * w)))
        if not norm0 > 0:
            return False
        for _ in range(2):
            if k:
                w = w - v[:, :k] @ _mdot(v[:, :k], w, mvec)
        norm = np.sqrt(np.real(np.vdot(w, mvec * w)))
        if not norm > 1e-10 * norm0:
            return False
        v[:, k] = w / norm
        ev[:, k] = matvec(v[:, k])
        hk = _mdot(v[:, : k + 1], ev[:, k], 1.0)
        h[: k + 1, k] = hk
        h[k, : k + 1] = hk.conj()
        h[k, k] = hk[k].real
        k += 1
        return True

    for j in range(y0.shape[1]):
        add(y0[:, j])
    if k == 0:  # e.g. x0 = 0: a random start instead
        rng = np.random.default_rng(0)
        add(rng.standard_normal(n) + 1j * rng.standard_normal(n))
    monitor = getattr(precond, "monitor", None)  # sees every residual (e.g. to replace a stale preconditioner)
    it = 0
    while True:
        theta, s = np.linalg.eigh(h[:k, :k])
        y = v[:, :k] @ s[:, 0]
        ey = ev[:, :k] @ s[:, 0]
        r = ey - theta[0] * (mvec * y)
        ynorm = np.sqrt(np.real(np.vdot(y, mvec * y)))
        res = np.sqrt(np.real(np.vdot(r, r / mvec))) / (ynorm * max(abs(theta[0]), floor))
        if monitor is not None:
            monitor(res)
        if res <= tol or it >= max_iter:
            break
        w = precond(r)
        it += 1
        if k == max_basis:  # thick restart from the lowest Ritz vectors
            c = s[:, :keep]
            v[:, :keep] = v[:, :k] @ c
            ev[:, :keep] = ev[:, :k] @ c
            h[:] = 0.0
            h[np.arange(keep), np.arange(keep)] = theta[:keep]
            k = keep
        if not add(w):
            break  # the residual direction is already in the basis: no further progress possible
    second = theta[1] if len(theta) > 1 else None
    return EigResult(y / ynorm, theta[0], it, res, it, res <= tol, second)
