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

    Threaded OpenBLAS is pathologically slow on this shape (25 ms instead of
    0.5 ms for 80000x3 @ 3x1 on 2 busy cores); numpy's einsum loop is not.
    """
    return np.einsum("ij,jk->ik", s, c) if xp is np else s @ c


def _safe_div(a, b, xp):
    ok = b > 0
    return xp.where(ok, a / xp.where(ok, b, 1.0), 0.0)


class PCGResult(NamedTuple):
    x: object  # (n, k)
    iterations: object
    residual: object  # max over columns of ||b - A x|| / ||b|| (true residual)
    converged: object


def pcg(matvec: Callable, b, precond: Callable, *, rtol: float, max_iter: int, xp) -> PCGResult:
    """Preconditioned conjugate gradients, one independent CG per column.

    ``matvec`` must be Hermitian positive semidefinite and ``b`` in its range;
    ``precond`` Hermitian positive (semi)definite.  A projected ``precond``
    (``Q T Q^H``) keeps the iterates in the range of ``Q``, which is how known
    null spaces are deflated.  Stops when every column has
    ``||r|| <= rtol ||b||`` (recursive residual) or after ``max_iter`` steps.
    """
    bnorm = xp.sqrt(_dot(b, b, xp))
    z = precond(b)
    state = (xp.zeros_like(b), b, z, _dot(b, z, xp), 0, bnorm)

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
    sh = s.conj().T
    g = sh @ (mvec[:, None] * s)
    scale = _safe_div(1.0, xp.sqrt(xp.real(xp.diagonal(g))), xp)  # unit columns, done in the small space
    c1, _ = _m_orthonormalizer(g * scale[:, None] * scale[None, :], 1e-12, xp)
    c1 = scale[:, None] * c1
    q = combine(s, c1, xp)
    c2, keep = _m_orthonormalizer(q.conj().T @ (mvec[:, None] * q), 0.5, xp)
    c = c1 @ c2
    a = c.conj().T @ (sh @ es) @ c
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
        y, ey = combine(s, c, xp), combine(es, c, xp)
        p, ep = combine(s, c * xmask, xp), combine(es, c * xmask, xp)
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
