"""Smallest eigenpair of a quaternionic Hermitian pencil, with implicit derivatives.

``E λ = γ M λ`` for the smallest γ, with E quaternionic Hermitian positive semidefinite on a
:class:`~qsa_jax.linalg.QuaternionPattern` and ``M = diag(m)``. λ is normalised to
``Σ m_i |λ_i|² = 1`` and its gauge fixed so that ``Σ m_i λ_i`` is a positive real. The forward
pass runs on a factor of ``E + τM`` (shift-invert Lanczos by default, LOBPCG, or inverse
iteration) in one host callback; derivatives are a ``jax.custom_jvp`` whose tangent map is a
projected PCG with that factor as preconditioner. Only gauge-invariant losses of λ have
meaningful derivatives. Residual definition, warm starts, the derivative formulas and the
gauge convention: ``docs/numerics.md`` ("Eigensolver").
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float, Int

from ._backends import get_backend
from ._blas import limited
from ._cache import CACHE, COUNTERS, EIGEN, LOCK, value_digest
from ._errors import FactorizationError
from ._iterative import combine, hdot, inverse_iteration, lanczos, lobpcg, pcg, relative_residual
from ._jaxutil import check_on_fail, device_check, host_call, host_fail, require_x64
from ._linear import SymmetricOp, apply_symmetric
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
    on_fail: str
    use_x0: bool
    adjoint_tol: float
    adjoint_max_iter: int
    warm_start: bool = True


class _Ops(NamedTuple):
    matvec: object  # E on (2V, k) complex blocks
    mvec: object  # (2V,) complex-form mass diagonal
    precond: object  # ~ (E + tau M)^-1
    floor: object  # 1 / sum(m)


def _tau(diag_e, mass, shift, xp):
    """``tau`` of the factored ``E + tau M``: ``shift``, or (NaN) the default ``1e-8 mean(diag E) / mean(m)``."""
    default = 1e-8 * xp.mean(diag_e) / xp.mean(mass)
    if xp is np:
        return float(shift) if np.isfinite(shift) else default
    return jnp.where(jnp.isnan(shift), default, shift)


class _HostMatrix:
    """E (complex form, Hermitian part) kept as its lower triangle ``L``: ``E x = L x + L^H x - D x``.

    One CSC build serves the matvecs and (plus the shift on the diagonal) CHOLMOD.
    """

    def __init__(self, pattern, entries):
        self.lower = pattern.complex_structure(True).csc(entries)
        self._upper = self.lower.T  # CSR view of L^T, no copy
        self._diag_pos = self.lower.indptr[:-1]  # the diagonal leads every column of a lower CSC
        self.diag = self.lower.data[self._diag_pos].real.copy()

    def matvec(self, x):
        y = self.lower @ x
        y += (self._upper @ x.conj()).conj()
        y -= (self.diag if x.ndim == 1 else self.diag[:, None]) * x
        return y

    def shifted(self, diag):
        """``L + diag(diag)`` as a new CSC matrix (what a lower-triangle back end factors)."""
        data = self.lower.data.copy()
        data[self._diag_pos] += diag
        a = sp.csc_matrix((data, self.lower.indices, self.lower.indptr), shape=self.lower.shape)
        a.has_sorted_indices = True
        return a


_MATRICES: OrderedDict = OrderedDict()  # (pattern digest, value digest) -> _HostMatrix, LRU of 2


def _host_matrix(pattern, entries, ekey) -> _HostMatrix:
    key = (pattern.digest, ekey)
    with LOCK:
        e = _MATRICES.get(key)
        if e is None:
            e = _HostMatrix(pattern, entries())
            _MATRICES[key] = e
            while len(_MATRICES) > 2:
                _MATRICES.popitem(last=False)
        _MATRICES.move_to_end(key)
        return e


class _Precond:
    """``(E + tau M)^-1`` by a CHOLMOD factor, factored on first use.

    ``stale``: a factor of nearby values (the previous call's) used instead while
    convergence keeps pace: :meth:`monitor` (called by the Lanczos loop with every
    residual) switches to the factor of the actual values as soon as three
    iterations reduce the residual by less than ``sqrt(rate)`` each on average
    (half the previous call's convergence rate in digits), ``rate`` being the
    previous call's mean reduction per iteration.
    """

    def __init__(self, fresh, stale=None, rate=0.25):
        self._fresh, self.factor, self.stale = fresh, stale, stale is not None
        self.threshold = float(np.clip(np.sqrt(rate), 0.1, 0.9))
        self.history = []

    def use_stale(self, factor, rate) -> None:
        """Precondition with ``factor`` (of nearby values) until convergence slows down."""
        self.factor, self.stale = factor, True
        self.threshold = float(np.clip(np.sqrt(rate), 0.1, 0.9))

    def __call__(self, b):
        if self.factor is None:
            self.factor = self._fresh()
        return self.factor.solve(b)

    def refresh(self) -> bool:
        if not self.stale:
            return False
        self.factor, self.stale = self._fresh(), False
        return True

    def monitor(self, res):
        self.history.append(float(res))
        h = self.history
        if self.stale and len(h) >= 4 and h[-1] > self.threshold**3 * h[-4]:
            self.refresh()

    @property
    def rate(self):
        """Mean residual reduction per iteration so far (None before two residuals)."""
        h = self.history
        if len(h) < 2 or not h[0] > 0 or not h[-1] > 0:
            return None
        return float((h[-1] / h[0]) ** (1.0 / (len(h) - 1)))


def _host_ops(problem: _EigenProblem, qvalues, mass, shift, ekey: str | None = None):
    """Host operators; returns ``(ops, factor_key)``.

    The preconditioner is the cached factor of these values, else the factor that a
    forward pass used for them (alias), else factored on first use. A given ``shift`` is
    factored at once, and if ``E + shift M`` is not positive definite (the shift lies
    above ``-gamma``) the default shift is used instead.
    """
    pattern, backend = problem.pattern, problem.backend
    if not np.all(mass > 0):
        raise ValueError("smallest_eigenpair: the mass vector must be positive")
    ekey = value_digest(qvalues) if ekey is None else ekey
    entries = _entries(pattern, qvalues)
    e = _host_matrix(pattern, entries, ekey)
    mvec = np.repeat(mass, 2)
    fresh, fkey = _shifted(pattern, backend, qvalues, e, entries, ekey, _tau(e.diag, mass, shift, np) * mvec)
    precond = _Precond(fresh)
    structure = _factor_structure(problem)
    precond.factor = CACHE.lookup(backend, structure, fkey)
    if precond.factor is None:
        alias = EIGEN.alias((pattern.digest, backend, fkey))
        if alias is not None:
            precond.factor = CACHE.lookup(backend, structure, alias)
    if precond.factor is None and np.isfinite(shift):
        try:
            precond.factor = fresh()
        except FactorizationError:
            COUNTERS.shift_fallbacks += 1
            return _host_ops(problem, qvalues, mass, np.nan, ekey)
    return _Ops(e.matvec, mvec, precond, 1.0 / mass.sum()), fkey


def _entries(pattern, qvalues):
    """The complex-form entries of E, built at most once and only when needed (cache misses)."""
    memo = []

    def entries():
        if not memo:
            memo.append(pattern.complex_entries(qvalues))
        return memo[0]
    return entries


def _shifted(pattern, backend, qvalues, e, entries, ekey, diag):
    """``(factor(), key)``: the cached factor of ``E + diag`` (complex form) and its key."""
    fkey = ekey + value_digest(diag)
    assemble = (lambda: e.shifted(diag)) if backend.triangle == "lower" else None
    return (lambda: host_factor(backend, pattern, qvalues, diag=diag, key=fkey, entries=entries,
                                assemble=assemble)), fkey


def shifted_factor(pattern: QuaternionPattern, qvalues, mass, shift: float, backend=None):
    """A callable returning the host factor of ``E + shift M`` that
    ``smallest_eigenpair(..., shift=shift)`` factors for these values.

    The same cached object when the eigensolver has just used that shift (so a caller
    differentiating at the eigenpair reuses it), else factored now; the callable looks it up
    again (or refactors, if the cache recycled it) at every call. Raises
    :class:`FactorizationError` if the matrix is not positive definite.
    """
    backend = get_backend(backend)
    qvalues, mass = np.asarray(qvalues, np.float64), np.asarray(mass, np.float64)
    ekey = value_digest(qvalues)
    entries = _entries(pattern, qvalues)
    with LOCK, limited():
        e = _host_matrix(pattern, entries, ekey)
        fresh, _ = _shifted(pattern, backend, qvalues, e, entries, ekey, float(shift) * np.repeat(mass, 2))
        fresh()
    return fresh


def _factor_structure(problem):
    return problem.pattern.complex_structure(problem.backend.triangle == "lower")


def _device_ops(problem: _EigenProblem, qvalues, mass, shift) -> tuple[_Ops, object]:
    be, pattern = problem.backend, problem.pattern
    (rows, cols), n = pattern.complex_coords, 2 * pattern.n_blocks
    entries = pattern.complex_entries(qvalues)
    matvec = partial(coo_matvec, rows, cols, entries, n=n)
    mvec = jnp.repeat(mass, 2)
    diag = coo_diagonal(rows, cols, entries, n)
    tau = _tau(diag, mass, shift, jnp)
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


_METHODS = {"lobpcg": lobpcg, "inverse": inverse_iteration, "lanczos": lanczos}


def _run(problem: _EigenProblem, ops: _Ops, y0, xp, full: bool = False):
    res = _METHODS[problem.method](
        ops.matvec, ops.mvec, ops.precond, y0,
        tol=problem.tol, max_iter=problem.max_iter, floor=ops.floor, xp=xp,
    )
    # The iteration's residual uses stored products E V (a backward error, which can fall below
    # the float64 floor of evaluating E lam, ~eps |E| / gamma); report that of a fresh product.
    y = res.vector[:, None]
    _, fresh = relative_residual(y, ops.matvec(y), res.value, ops.mvec, ops.floor, xp)
    res = res._replace(residual=xp.maximum(fresh[0], res.residual))
    lam = complex_to_quaternion(res.vector)
    # Gauge: make sum_i m_i lam_i a positive real; irrelevant for invariant losses.
    mass = ops.mvec[0::2]
    s = (mass[:, None] * lam).sum(axis=0)
    snorm = xp.sqrt(xp.sum(s**2))
    q = xp.where(snorm > 1e-8 * xp.sqrt(mass.sum()), qconj(s) / xp.maximum(snorm, 1e-300), xp.asarray([1.0, 0, 0, 0]))
    lam = qmul(lam, q)
    info = xp.stack([xp.asarray(res.iterations, float), xp.asarray(res.residual, float), xp.asarray(res.n_solves, float)])
    if full:
        return lam, xp.real(res.value), info, res.converged, res
    return lam, xp.real(res.value), info, res.converged


def _fail_message(problem: _EigenProblem):
    return lambda r: (
        f"smallest_eigenpair: {problem.method} did not reach tol={problem.tol:g} in {problem.max_iter} iterations"
        + ("" if r is None else f" (relative residual {r:.3g})")
        + "; raise max_iter (max_steps of spin_transform) or loosen tol (a tiny eigenvalue gap slows "
        "convergence)"
    )


def _adjoint_message(problem: _EigenProblem):
    return lambda r: (
        f"smallest_eigenpair backward: projected PCG did not reach adjoint_tol={problem.adjoint_tol:g} "
        f"in {problem.adjoint_max_iter} iterations"
        + ("" if r is None else f" (relative residual {r:.3g})")
        + "; raise adjoint_max_iter or loosen adjoint_tol (is the smallest eigenvalue degenerate?)"
    )


# Automatic warm start (method "lanczos", no x0, warm_start=True): from the previous converged
# eigenvector of the same pattern, back end and mass, if its Rayleigh quotient for the new values
# moved from the previous eigenvalue by at most WARM_START_GAP_FRACTION of the previous gap
# estimate (second Ritz value minus the first): far from the point where the smallest eigenvalue
# could change places with the next one (a warm start would follow the old branch), and a cold
# start otherwise.  If moreover the values are within WARM_START_MAX_CHANGE (relative Frobenius
# distance) of those of a cached factor, that factor preconditions the iteration instead of a new
# factorization, until convergence slows down (_Precond).
WARM_START_GAP_FRACTION = 0.1
WARM_START_MAX_CHANGE = 1e-2
# A stale preconditioner costs the tangent maps' projected PCG a few iterations each: fine for a
# gradient (one or two applications), not for a Gauss-Newton solve (hundreds), so only the first
# few tangent applications use it; later ones factor the actual values.
STALE_TANGENT_USES = 2


def _close(q, q_old) -> bool:
    return np.linalg.norm(q - q_old) <= WARM_START_MAX_CHANGE * np.linalg.norm(q_old)


def _warm_start(problem, ops, qvalues, last):
    """Start vector from ``last`` (and a stale preconditioner), or None for a cold start."""
    if last is None or not last["gap"] > 0:
        return None
    x = last["vector"]
    mx = ops.mvec * x
    theta0 = np.real(np.vdot(x, ops.matvec(x))) / np.real(np.vdot(x, mx))
    if not abs(theta0 - last["gamma"]) <= WARM_START_GAP_FRACTION * last["gap"]:
        return None
    COUNTERS.warm_starts += 1
    if ops.precond.factor is None and _close(qvalues, last["q_factor"]):
        stale = CACHE.lookup(problem.backend, _factor_structure(problem), last["fkey"])
        if stale is not None:
            ops.precond.use_stale(stale, last["rate"])
    return x[:, None]


def _host_forward(problem, qvalues, mass, x0, shift):
    with LOCK, limited():
        ekey = value_digest(qvalues)
        rkey = (problem, ekey, value_digest(mass), value_digest(x0) if problem.use_x0 else None,
                float(shift) if np.isfinite(shift) else None)  # NaN != NaN: never a key
        hit = EIGEN.result(rkey)
        if hit is not None:  # identical call: the same answer without iterating
            COUNTERS.eigen_cache_hits += 1
            return tuple(np.copy(h) for h in hit)
        wkey = (problem.pattern.digest, problem.backend)
        auto = problem.method == "lanczos" and problem.warm_start and not problem.use_x0
        last = EIGEN.last(wkey) if auto else None
        if last is not None and not np.array_equal(last["mass"], mass):
            last = None
        ops, fkey = _host_ops(problem, qvalues, mass, shift, ekey)
        y0 = _warm_start(problem, ops, qvalues, last)
        warm = y0 is not None
        if not warm:
            y0 = _initial_block(problem, x0, np)
        lam, gamma, info, ok, res = _run(problem, ops, y0, np, full=True)
        precond = ops.precond
        if precond.stale:  # converged with the old factor: the first tangent maps use it too
            EIGEN.alias((problem.pattern.digest, problem.backend, fkey), last["fkey"], max_uses=STALE_TANGENT_USES)
        if ok:
            EIGEN.store_result(rkey, (lam, np.float64(gamma), info))
            if problem.method == "lanczos":
                own = precond.factor is not None and not precond.stale
                gap = np.nan if res.second is None else float(res.second - res.value)
                if warm:  # a short run's second Ritz value is a loose (upper) estimate
                    gap = np.nanmin([gap, last["gap"]])
                EIGEN.store_last(wkey, {
                    "q": np.array(qvalues), "mass": np.array(mass), "vector": quaternion_to_complex(lam),
                    "gamma": float(gamma), "gap": gap,
                    "fkey": fkey if own or last is None else last["fkey"],
                    "q_factor": np.array(qvalues) if own or last is None else last["q_factor"],
                    "rate": precond.rate or (last["rate"] if last is not None else 0.25),
                })
    if not ok:
        host_fail(_fail_message(problem)(info[1]), problem.on_fail)
    return np.copy(lam), np.float64(gamma), np.copy(info)


def _adjoint(problem, ops: _Ops, lam, gamma, gbar, precond, xp):
    """``w = K g``: solve ``Q^T (E - gamma M) Q w = Q^T g`` with ``U^T M w = 0`` (complex form).

    The operator is projected on both sides, so that it is exactly symmetric with null
    space exactly ``U`` even though ``lam`` is an eigenvector only to the forward
    tolerance: with the bare ``E - gamma M`` the residual stalls at the level of the
    eigen-residual (its component along ``M U`` cannot be reduced).
    """
    mvec = ops.mvec[:, None]
    v = quaternion_to_complex(lam)[:, None]
    u = xp.concatenate([v, right_j(v)], axis=1)  # complex basis of {lam q}, M-orthonormal
    proj_t = lambda x: x - mvec * combine(u, hdot(u, x, xp), xp)  # noqa: E731 - I - M U U^H
    proj = lambda x: x - combine(u, hdot(u, mvec * x, xp), xp)  # noqa: E731 - I - U U^H M

    def op(x):
        x = proj(x)
        return proj_t(ops.matvec(x) - gamma * (mvec * x))
    g = quaternion_to_complex(gbar)[:, None]
    rhs = proj_t(g)
    # Relative to |g|: when g lies (nearly) in M U, Q^T g is roundoff and w = 0 is the answer.
    gnorm = xp.sqrt(xp.real(xp.sum(g.conj() * g, axis=0)))
    res = pcg(
        op, rhs, lambda r: proj(precond(proj_t(r))),
        rtol=problem.adjoint_tol, max_iter=problem.adjoint_max_iter, xp=xp, bnorm=gnorm,
    )
    return complex_to_quaternion(proj(res.x)[:, 0]), res


def _host_adjoint(problem, qvalues, mass, shift, lam, gamma, gbar):
    if not mass.any():
        return np.zeros(gbar.shape)  # placeholder linearisation (see _PseudoInverse)
    with LOCK, limited():
        ops, _ = _host_ops(problem, qvalues, mass, shift)  # factor: cache hit from the forward pass
        w, res = _adjoint(problem, ops, lam, gamma, gbar, ops.precond, np)
        COUNTERS.adjoint_iterations += int(res.iterations)
    if not res.converged:
        host_fail(_adjoint_message(problem)(float(res.residual)), problem.on_fail)
    return w


def _forward(problem: _EigenProblem, qvalues, mass, x0, shift):
    if problem.backend.on_host:
        v = problem.pattern.n_blocks
        shapes = (
            jax.ShapeDtypeStruct((v, 4), jnp.float64),
            jax.ShapeDtypeStruct((), jnp.float64),
            jax.ShapeDtypeStruct((3,), jnp.float64),
        )
        # The whole eigensolve is one callback (callbacks hold the GIL: keep them coarse).
        return host_call(partial(_host_forward, problem), shapes, qvalues, mass, x0, shift, vmap_method="sequential")
    lam, gamma, info, ok = _device_forward(problem, qvalues, mass, x0, shift)
    lam = device_check(lam, ok, info[1], _fail_message(problem), problem.on_fail)
    return lam, gamma, info


@partial(jax.jit, static_argnums=0)  # jitted so that eager calls compile once per problem
def _device_forward(problem, qvalues, mass, x0, shift):
    return _run(problem, _device_ops(problem, qvalues, mass, shift)[0], _initial_block(problem, x0, jnp), jnp)


@partial(jax.jit, static_argnums=0)
def _device_adjoint(problem, qvalues, mass, shift, lam, gamma, gbar):
    ops, jacobi = _device_ops(problem, qvalues, mass, shift)
    w, res = _adjoint(problem, ops, lam, gamma, gbar, jacobi, jnp)
    return w, res.converged, res.residual


def _solve_adjoint(problem: _EigenProblem, qvalues, mass, shift, lam, gamma, gbar):
    if problem.backend.on_host:
        out = jax.ShapeDtypeStruct(lam.shape, jnp.float64)
        return host_call(partial(_host_adjoint, problem), out, qvalues, mass, shift, lam, gamma, gbar,
                         vmap_method="sequential")
    w, ok, residual = _device_adjoint(problem, qvalues, mass, shift, lam, gamma, gbar)
    return device_check(w, ok, residual, _adjoint_message(problem), problem.on_fail)


@dataclass(frozen=True)
class _PseudoInverse(SymmetricOp):
    """``t -> K t``, ``K = Q (E - gamma M)^+ Q^T`` with ``Q = I - U U^T M`` (real form).

    ``w = K t`` solves ``(E - gamma M) w = Q^T t`` with ``U^T M w = 0`` (projected PCG, the
    forward factor as preconditioner).  ``K`` is symmetric in the Euclidean inner product
    (``Q F^+ Q^T`` with ``F`` symmetric), so it is its own transpose: the same callback
    serves the JVP and the VJP.  Residuals: ``(qvalues, mass, shift, lam, gamma)``.  An all-zero
    ``mass`` (a zero-filled placeholder linearisation, as optimistix's Gauss-Newton
    family builds and evaluates) maps every tangent to zero instead of raising.
    """

    problem: _EigenProblem
    name = "smallest_eigenpair"

    def apply(self, res, t):
        if self.problem.backend.on_host:
            return _solve_adjoint(self.problem, *res, t)
        return jax.lax.cond(jnp.any(res[1] != 0), lambda: _solve_adjoint(self.problem, *res, t), lambda: jnp.zeros_like(t))


def _is_zero(t) -> bool:
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def _eigenpair(problem, qvalues, mass, x0, shift):
    return _forward(problem, qvalues, mass, x0, shift)


def _eigenpair_jvp(problem, primals, tangents):
    qvalues, mass, x0, shift = primals  # the pair does not depend on x0 or the shift (to tol)
    dq, dm, _, _ = tangents
    lam, gamma, info = _eigenpair(problem, qvalues, mass, x0, shift)
    if _is_zero(dq) and _is_zero(dm):
        return (lam, gamma, info), (jnp.zeros_like(lam), jnp.zeros_like(gamma), jnp.zeros_like(info))
    # r = (dE - gamma dM) lam; dE lam is the Hermitian-part matvec of the tangent blocks.
    r = jnp.zeros_like(lam)
    if not _is_zero(dq):
        pat = problem.pattern
        rows, cols, v = pat.rows, pat.cols, pat.n_blocks
        r = 0.5 * (
            jax.ops.segment_sum(qmul(dq, lam[cols]), rows, v) + jax.ops.segment_sum(qmul(qconj(dq), lam[rows]), cols, v)
        )
    lam2 = jnp.sum(lam**2, axis=-1)
    dnorm = 0.0
    if not _is_zero(dm):
        r = r - gamma * dm[:, None] * lam
        dnorm = 0.5 * jnp.sum(dm * lam2)  # lam^T dM lam / 2
    dgamma = jnp.sum(lam * r)
    w = apply_symmetric(_PseudoInverse(problem), (qvalues, mass, shift, lam, gamma), r)
    dlam = -w - dnorm * lam  # no component along lam i, lam j, lam k (gauge convention)
    return (lam, gamma, info), (dlam, dgamma, jnp.zeros_like(info))


_eigenpair.defjvp(_eigenpair_jvp, symbolic_zeros=True)


def smallest_eigenpair(
    pattern: QuaternionPattern,
    qvalues: Float[Array, "P 4"],
    mass: Float[Array, " V"],
    *,
    tol: float = 1e-10,
    max_iter: int | None = None,
    backend=None,
    block_size: int = 1,
    method: str = "auto",
    shift: float | None = None,
    x0: Float[Array, "V 4"] | None = None,
    on_fail: str = "raise",
    adjoint_tol: float = 1e-10,
    adjoint_max_iter: int = 500,
    warm_start: bool = True,
) -> tuple[Float[Array, "V 4"], Float[Array, ""], EigenInfo]:
    """Smallest eigenpair of ``E lam = gamma M lam`` (quaternionic Hermitian PSD E).

    Differentiable (implicit ``custom_jvp``: forward and reverse mode,
    ``jax.linearize`` + ``jax.linear_transpose``, ``vmap``) in ``qvalues`` and
    ``mass`` for losses invariant under ``lam -> lam q``, |q| = 1 (see the module
    docstring for the derivation, the gauge convention, the shift, the residual
    and the warm start).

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
        Iteration limit (default 200, 2000 for inverse iteration).  One iteration
        is one solve with the factor for every method at ``block_size=1``.
    backend : see :func:`get_backend`; ``"jax"`` runs LOBPCG on the device with inner PCG.
    block_size : int
        Complex vectors in the LOBPCG block (each iteration costs ``block_size``
        solves).  1 is best in solves on mesh operators (CHOLMOD's multi-column
        solves cost as much as that many single ones); more helps only when the
        gap is tiny.
    method : {"auto", "lanczos", "lobpcg", "inverse"}
        ``"auto"`` (default): ``"lanczos"`` on the host back ends with
        ``block_size=1``, else ``"lobpcg"``.  ``"lanczos"`` (host only) is
        shift-invert Lanczos with full reorthogonalisation and Rayleigh-Ritz on
        E (:func:`qsa_jax.linalg._iterative.lanczos`): 10-20 % fewer solves than
        LOBPCG and little work besides, warm-started automatically (module
        docstring).  ``"inverse"`` is plain inverse iteration, kept as a baseline.
    shift : float or scalar array, optional
        ``tau`` in the factored ``E + tau M``; default ``1e-8 mean(diag E) / mean(m)``.
        A run-time value (it may be traced: a new value does not recompile). With
        ``tau = -sigma``, ``sigma`` just below the smallest eigenvalue (a prediction of
        it), shift-invert converges in a few solves; on the host back ends, if
        ``E + tau M`` is then not positive definite, the default is used instead (counted
        in ``linalg.counters()["shift_fallbacks"]``).
    x0 : (V, 4), optional
        Initial guess (e.g. the previous solution in an optimisation loop).
    on_fail : {"raise", "warn"}
        Non-convergence (forward or backward) raises :class:`ConvergenceError`
        or warns with :class:`ConvergenceWarning` and returns the last iterate.
    adjoint_tol, adjoint_max_iter :
        Projected PCG of the backward pass (relative residual, iterations).
    warm_start : bool
        ``"lanczos"`` only: start from the previous call's eigenvector (same
        pattern, back end and mass) when the eigenvalue moved little compared
        with the gap, and precondition with the previous factor when the values
        are close (module docstring).  The result then depends on the history
        within the tolerance: nearby evaluations are not a smooth function of
        the values at the ``tol`` level.  Pass False for history-independent
        results (e.g. an optimiser resolving loss changes at that level).

    Returns
    -------
    lam : (V, 4)
        Eigenvector, ``sum_i m_i |lam_i|^2 = 1``.
    gamma : scalar
        Smallest eigenvalue.
    info : EigenInfo
        ``iterations``, ``residual``, ``n_solves``.

    Examples
    --------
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
    if method not in ("auto", "lanczos", "lobpcg", "inverse"):
        raise ValueError(f"method must be 'auto', 'lanczos', 'lobpcg' or 'inverse', got {method!r}")
    v = pattern.n_blocks
    if not 1 <= block_size <= max(1, v // 3):
        raise ValueError(f"block_size must be between 1 and V/3 = {v // 3}, got {block_size}")
    backend = get_backend(backend)
    if method == "auto":
        method = "lanczos" if backend.on_host and block_size == 1 else "lobpcg"
    if method == "lanczos" and (not backend.on_host or block_size != 1):
        raise ValueError("method='lanczos' needs a host back end and block_size=1; use 'lobpcg'")
    qvalues = jnp.asarray(qvalues, jnp.float64)
    mass = jnp.asarray(mass, jnp.float64)
    if qvalues.shape != (pattern.nnz, 4) or mass.shape != (v,):
        raise ValueError(f"expected qvalues {(pattern.nnz, 4)} and mass {(v,)}, got {qvalues.shape}, {mass.shape}")
    problem = _EigenProblem(
        pattern=pattern,
        backend=backend,
        tol=float(tol),
        max_iter=int(max_iter if max_iter is not None else (2000 if method == "inverse" else 200)),
        block_size=int(block_size),
        method=method,
        on_fail=check_on_fail(on_fail),
        use_x0=x0 is not None,
        adjoint_tol=float(adjoint_tol),
        adjoint_max_iter=int(adjoint_max_iter),
        warm_start=bool(warm_start),
    )
    x0 = jnp.zeros((v, 4)) if x0 is None else jax.lax.stop_gradient(jnp.asarray(x0, jnp.float64))
    shift = jnp.asarray(jnp.nan if shift is None else shift, jnp.float64)
    lam, gamma, info = _eigenpair(problem, qvalues, mass, x0, jax.lax.stop_gradient(shift))
    return lam, gamma, EigenInfo(info[0].astype(jnp.int32), info[1], info[2].astype(jnp.int32))
