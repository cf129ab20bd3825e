"""Smallest eigenpair of a quaternionic Hermitian pencil, with an implicit VJP.

Problem
-------
``E lam = gamma M lam`` for the smallest ``gamma``; E quaternionic Hermitian
PSD (``QuaternionPattern``), ``M = diag(m)`` acting identically on the four
components.  Eigenspaces are quaternionic lines ``{lam q}`` (real multiplicity
4, complex multiplicity 2).  ``lam`` is normalised to ``sum_i m_i |lam_i|^2 = 1``
and its gauge fixed so that ``sum_i m_i lam_i`` is a positive real (when nonzero).

Forward: ``E + tau M`` is factored once (``tau = 1e-8 mean(diag E) / mean(m)``
unless ``shift`` is given; it only makes a singular E factorable and does not
change the result) and used as the preconditioner of block LOBPCG in complex
form (one vector suffices: complex-form eigenvalues are double, and any
vector of the eigenspace is the answer), all in ONE host callback.  Residual (dimensionless)::

    res = ||E lam - gamma M lam||_{M^-1} / (||lam||_M max(|gamma|, 1 / sum(m)))

Backward (real form, F = E - gamma M, U = span{lam, lam i, lam j, lam k}): for a
loss ``L(lam, gamma)`` invariant under ``lam -> lam q`` (|q| = 1) with
cotangents ``g``, ``gamma_bar``, solve ``F w = (I - M U U^T) g`` with ``U^T M w = 0``
by projected PCG preconditioned by the forward factor.  Then::

    E_bar = -w lam^T + gamma_bar lam lam^T
    m_bar_i = gamma <w_i, lam_i> - (<g, lam> / 2 + gamma_bar gamma) |lam_i|^2

``E_bar`` is symmetrised and contracted with each stored block ``L(q_rc)``
(``d<u, q v>/dq = u conj(v)``)::

    q_bar_rc = -(w_r conj(lam_c) + lam_r conj(w_c)) / 2 + gamma_bar lam_r conj(lam_c)

Only invariant losses (e.g. ``|lam_i|^2``, ``Re(conj(lam_a) lam_b)``,
``|conj(lam_a) e lam_b|``) have well-defined gradients: the components of ``g``
along ``lam i, lam j, lam k`` are discarded, so a non-invariant loss (e.g.
``conj(lam_i) u lam_i``, which rotates with the gauge) gets no meaningful
gradient.  A degenerate smallest quaternionic eigenvalue is not supported.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._backends import get_backend
from ._cache import COUNTERS, LOCK
from ._iterative import combine, inverse_iteration, lobpcg, pcg
from ._jaxutil import check_on_fail, device_check, host_call, host_fail, require_x64
from ._operators import coo_diagonal, coo_matvec
from ._pattern import QuaternionPattern
from ._quaternion import complex_to_quaternion, qconj, qmul, quaternion_to_complex, right_j
from ._solve import host_factor


class EigenInfo(NamedTuple):
    """Diagnostics of :func:`smallest_eigenpair`."""

    iterations: Int[Array, ""]
    residual: Float[Array, ""]  # relative residual as defined in the module docstring
    n_solves: Int[Array, ""]  # right-hand-side columns solved with the factor (preconditioner applications)


@dataclass(frozen=True)
class _EigenProblem:
    pattern: QuaternionPattern
    backend: object
    tol: float
    max_iter: int
    block_size: int
    method: str
    shift: float | None
    on_fail: str
    use_x0: bool
    adjoint_tol: float
    adjoint_max_iter: int


class _Ops(NamedTuple):
    matvec: object  # E on (2V, k) complex blocks
    mvec: object  # (2V,) complex-form mass diagonal
    precond: object  # ~ (E + tau M)^-1
    floor: object  # 1 / sum(m)


def _tau(problem, diag_e, mass, xp):
    if problem.shift is not None:
        return problem.shift
    return 1e-8 * xp.mean(diag_e) / xp.mean(mass)


def _host_ops(problem: _EigenProblem, qvalues, mass) -> _Ops:
    pattern = problem.pattern
    if not np.all(mass > 0):
        raise ValueError("smallest_eigenpair: the mass vector must be positive")
    e = pattern.complex_structure(False).csc(pattern.complex_entries(qvalues))
    mvec = np.repeat(mass, 2)
    tau = _tau(problem, e.diagonal().real, mass, np)
    fac = host_factor(problem.backend, pattern, qvalues, diag=tau * mvec)
    return _Ops(lambda x: e @ x, mvec, fac.solve, 1.0 / mass.sum())


def _device_ops(problem: _EigenProblem, qvalues, mass) -> tuple[_Ops, object]:
    be, pattern = problem.backend, problem.pattern
    (rows, cols), n = pattern.complex_coords, 2 * pattern.n_blocks
    entries = pattern.complex_entries(qvalues)
    matvec = partial(coo_matvec, rows, cols, entries, n=n)
    mvec = jnp.repeat(mass, 2)
    diag = coo_diagonal(rows, cols, entries, n)
    tau = _tau(problem, diag, mass, jnp)
    inv_d = (1.0 / (diag + tau * mvec))[:, None]
    shifted = lambda x: matvec(x) + tau * mvec[:, None] * x  # noqa: E731
    jacobi = lambda r: inv_d * r  # noqa: E731
    # Inexact inner solves are fine for LOBPCG, which only needs a good preconditioner.
    inner = lambda r: pcg(shifted, r, jacobi, rtol=be.inner_rtol, max_iter=be.inner_max_iter, xp=jnp).x  # noqa: E731
    return _Ops(matvec, mvec, inner, 1.0 / mass.sum()), jacobi


def _initial_block(problem: _EigenProblem, x0, xp):
    n, m = 2 * problem.pattern.n_blocks, problem.block_size
    rng = np.random.default_rng(0)  # deterministic: reproducible runs and gauges
    y0 = xp.asarray(rng.standard_normal((n, m)) + 1j * rng.standard_normal((n, m)))
    if problem.use_x0:
        y0 = xp.concatenate([quaternion_to_complex(x0)[:, None], y0[:, 1:]], axis=1)
    return y0


def _run(problem: _EigenProblem, ops: _Ops, x0, xp):
    method = lobpcg if problem.method == "lobpcg" else inverse_iteration
    res = method(
        ops.matvec, ops.mvec, ops.precond, _initial_block(problem, x0, xp),
        tol=problem.tol, max_iter=problem.max_iter, floor=ops.floor, xp=xp,
    )
    lam = complex_to_quaternion(res.vector)
    # Gauge: make sum_i m_i lam_i a positive real; irrelevant for invariant losses.
    mass = ops.mvec[0::2]
    s = (mass[:, None] * lam).sum(axis=0)
    snorm = xp.sqrt(xp.sum(s**2))
    q = xp.where(snorm > 1e-8 * xp.sqrt(mass.sum()), qconj(s) / xp.maximum(snorm, 1e-300), xp.asarray([1.0, 0, 0, 0]))
    lam = qmul(lam, q)
    info = xp.stack([xp.asarray(res.iterations, float), xp.asarray(res.residual, float), xp.asarray(res.n_solves, float)])
    return lam, xp.real(res.value), info, res.converged


def _fail_message(problem: _EigenProblem):
    return lambda r: (
        f"smallest_eigenpair: {problem.method} did not reach tol={problem.tol:g} in {problem.max_iter} iterations"
        + ("" if r is None else f" (relative residual {r:.3g})")
        + "; raise max_iter or loosen tol (a tiny eigenvalue gap slows convergence)"
    )


def _adjoint_message(problem: _EigenProblem):
    return lambda r: (
        f"smallest_eigenpair backward: projected PCG did not reach adjoint_tol={problem.adjoint_tol:g} "
        f"in {problem.adjoint_max_iter} iterations"
        + ("" if r is None else f" (relative residual {r:.3g})")
        + "; raise adjoint_max_iter or loosen adjoint_tol (is the smallest eigenvalue degenerate?)"
    )


def _host_forward(problem, qvalues, mass, x0):
    with LOCK:
        lam, gamma, info, ok = _run(problem, _host_ops(problem, qvalues, mass), x0, np)
    if not ok:
        host_fail(_fail_message(problem)(info[1]), problem.on_fail)
    return lam, np.float64(gamma), info


def _adjoint(problem, ops: _Ops, lam, gamma, gbar, precond, xp):
    """Solve ``(E - gamma M) w = Q^T g``, ``w`` M-orthogonal to the eigenspace (complex form)."""
    mvec = ops.mvec[:, None]
    v = quaternion_to_complex(lam)[:, None]
    u = xp.concatenate([v, right_j(v)], axis=1)  # complex basis of {lam q}, M-orthonormal
    proj_t = lambda x: x - mvec * combine(u, u.conj().T @ x, xp)  # noqa: E731 - I - M U U^H
    proj = lambda x: x - combine(u, u.conj().T @ (mvec * x), xp)  # noqa: E731 - I - U U^H M
    op = lambda x: ops.matvec(x) - gamma * (mvec * x)  # noqa: E731
    rhs = proj_t(quaternion_to_complex(gbar)[:, None])
    res = pcg(
        op, rhs, lambda r: proj(precond(proj_t(r))),
        rtol=problem.adjoint_tol, max_iter=problem.adjoint_max_iter, xp=xp,
    )
    return complex_to_quaternion(proj(res.x)[:, 0]), res


def _host_adjoint(problem, qvalues, mass, lam, gamma, gbar):
    with LOCK:
        ops = _host_ops(problem, qvalues, mass)  # factor: cache hit from the forward pass
        w, res = _adjoint(problem, ops, lam, gamma, gbar, ops.precond, np)
        COUNTERS.adjoint_iterations += int(res.iterations)
    if not res.converged:
        host_fail(_adjoint_message(problem)(float(res.residual)), problem.on_fail)
    return w


def _forward(problem: _EigenProblem, qvalues, mass, x0):
    if problem.backend.on_host:
        v = problem.pattern.n_blocks
        shapes = (
            jax.ShapeDtypeStruct((v, 4), jnp.float64),
            jax.ShapeDtypeStruct((), jnp.float64),
            jax.ShapeDtypeStruct((3,), jnp.float64),
        )
        # The whole eigensolve is one callback (callbacks hold the GIL: keep them coarse).
        return host_call(partial(_host_forward, problem), shapes, qvalues, mass, x0, vmap_method="sequential")
    lam, gamma, info, ok = _device_forward(problem, qvalues, mass, x0)
    lam = device_check(lam, ok, info[1], _fail_message(problem), problem.on_fail)
    return lam, gamma, info


@partial(jax.jit, static_argnums=0)  # jitted so that eager calls compile once per problem
def _device_forward(problem, qvalues, mass, x0):
    return _run(problem, _device_ops(problem, qvalues, mass)[0], x0, jnp)


@partial(jax.jit, static_argnums=0)
def _device_adjoint(problem, qvalues, mass, lam, gamma, gbar):
    ops, jacobi = _device_ops(problem, qvalues, mass)
    w, res = _adjoint(problem, ops, lam, gamma, gbar, jacobi, jnp)
    return w, res.converged, res.residual


def _solve_adjoint(problem: _EigenProblem, qvalues, mass, lam, gamma, gbar):
    if problem.backend.on_host:
        out = jax.ShapeDtypeStruct(lam.shape, jnp.float64)
        return host_call(partial(_host_adjoint, problem), out, qvalues, mass, lam, gamma, gbar, vmap_method="sequential")
    w, ok, residual = _device_adjoint(problem, qvalues, mass, lam, gamma, gbar)
    return device_check(w, ok, residual, _adjoint_message(problem), problem.on_fail)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _eigenpair(problem, qvalues, mass, x0):
    return _forward(problem, qvalues, mass, x0)


def _eigenpair_fwd(problem, qvalues, mass, x0):
    lam, gamma, info = _forward(problem, qvalues, mass, x0)
    return (lam, gamma, info), (qvalues, mass, x0, lam, gamma)


def _eigenpair_bwd(problem, res, cts):
    qvalues, mass, x0, lam, gamma = res
    gbar, gammabar, _ = cts
    w = _solve_adjoint(problem, qvalues, mass, lam, gamma, gbar)
    r, c = problem.pattern.rows, problem.pattern.cols
    qbar = -0.5 * (qmul(w[r], qconj(lam[c])) + qmul(lam[r], qconj(w[c]))) + gammabar * qmul(lam[r], qconj(lam[c]))
    lam2 = jnp.sum(lam**2, axis=-1)
    mbar = gamma * jnp.sum(w * lam, axis=-1) - (0.5 * jnp.sum(gbar * lam) + gammabar * gamma) * lam2
    return qbar, mbar, jnp.zeros_like(x0)


_eigenpair.defvjp(_eigenpair_fwd, _eigenpair_bwd)


def smallest_eigenpair(
    pattern: QuaternionPattern,
    qvalues: Float[Array, "P 4"],
    mass: Float[Array, " V"],
    *,
    tol: float = 1e-10,
    max_iter: int | None = None,
    backend=None,
    block_size: int = 1,
    method: str = "lobpcg",
    shift: float | None = None,
    x0: Float[Array, "V 4"] | None = None,
    on_fail: str = "raise",
    adjoint_tol: float = 1e-10,
    adjoint_max_iter: int = 500,
) -> tuple[Float[Array, "V 4"], Float[Array, ""], EigenInfo]:
    """Smallest eigenpair of ``E lam = gamma M lam`` (quaternionic Hermitian PSD E).

    Differentiable (implicit VJP) in ``qvalues`` and ``mass`` for losses
    invariant under ``lam -> lam q``, |q| = 1 (see the module docstring for the
    derivation, the shift and the residual).

    Parameters
    ----------
    pattern : QuaternionPattern
    qvalues : (P, 4) float64
        Entries of E; store both (r, c) and (c, r).
    mass : (V,) float64, positive
        Diagonal mass, acting identically on the 4 components.
    tol : float
        Relative residual to reach (definition in the module docstring).
    max_iter : int, optional
        Iteration limit (default 200 for LOBPCG, 2000 for inverse iteration).
    backend : see :func:`get_backend`; ``"jax"`` runs LOBPCG on the device with inner PCG.
    block_size : int
        Complex vectors in the LOBPCG block (each iteration costs ``block_size``
        solves).  1 is best in solves on mesh operators; more helps only when
        the gap is tiny.
    method : {"lobpcg", "inverse"}
        ``"inverse"`` is plain inverse iteration, kept as a baseline.
    shift : float, optional
        ``tau`` in the factored ``E + tau M``; default ``1e-8 mean(diag E) / mean(m)``.
    x0 : (V, 4), optional
        Initial guess (e.g. the previous solution in an optimisation loop).
    on_fail : {"raise", "warn"}
        Non-convergence (forward or backward) raises :class:`ConvergenceError`
        or warns with :class:`ConvergenceWarning` and returns the last iterate.
    adjoint_tol, adjoint_max_iter :
        Projected PCG of the backward pass (relative residual, iterations).

    Returns
    -------
    lam : (V, 4)
        Eigenvector, ``sum_i m_i |lam_i|^2 = 1``.
    gamma : scalar
        Smallest eigenvalue.
    info : EigenInfo
        ``iterations``, ``residual``, ``n_solves``.

    Example
    -------
    Path graph 0 - 1 - 2 with the quaternionic Laplacian (kernel: constants):

    >>> p = QuaternionPattern([0, 1, 1, 2, 0, 1, 2], [1, 0, 2, 1, 0, 1, 2], 3)
    >>> q = np.zeros((7, 4)); q[:4, 0] = -1.0; q[4:, 0] = [1.0, 2.0, 1.0]
    >>> lam, gamma, info = smallest_eigenpair(p, q, np.ones(3))
    >>> abs(float(gamma)) < 1e-12, bool(info.residual <= 1e-10)
    (True, True)
    >>> bool(np.allclose(lam, [1.0, 0, 0, 0] / np.sqrt(3)))  # gauge: sum(m lam) real positive
    True
    """
    require_x64()
    if not isinstance(pattern, QuaternionPattern):
        raise TypeError(f"smallest_eigenpair needs a QuaternionPattern, got {type(pattern).__name__}")
    if method not in ("lobpcg", "inverse"):
        raise ValueError(f"method must be 'lobpcg' or 'inverse', got {method!r}")
    v = pattern.n_blocks
    if not 1 <= block_size <= max(1, v // 3):
        raise ValueError(f"block_size must be between 1 and V/3 = {v // 3}, got {block_size}")
    qvalues = jnp.asarray(qvalues, jnp.float64)
    mass = jnp.asarray(mass, jnp.float64)
    if qvalues.shape != (pattern.nnz, 4) or mass.shape != (v,):
        raise ValueError(f"expected qvalues {(pattern.nnz, 4)} and mass {(v,)}, got {qvalues.shape}, {mass.shape}")
    problem = _EigenProblem(
        pattern=pattern,
        backend=get_backend(backend),
        tol=float(tol),
        max_iter=int(max_iter if max_iter is not None else (200 if method == "lobpcg" else 2000)),
        block_size=int(block_size),
        method=method,
        shift=None if shift is None else float(shift),
        on_fail=check_on_fail(on_fail),
        use_x0=x0 is not None,
        adjoint_tol=float(adjoint_tol),
        adjoint_max_iter=int(adjoint_max_iter),
    )
    x0 = jnp.zeros((v, 4)) if x0 is None else jax.lax.stop_gradient(jnp.asarray(x0, jnp.float64))
    lam, gamma, info = _eigenpair(problem, qvalues, mass, x0)
    return lam, gamma, EigenInfo(info[0].astype(jnp.int32), info[1], info[2].astype(jnp.int32))
