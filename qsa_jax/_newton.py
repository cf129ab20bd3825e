"""Damped Gauss–Newton on sparse, vertex-local residuals (shared by fit and AIAP).

Both second-order solvers of the library pose their problem "all at once" in the curvature
potential ρ *and* the spinor λ, where every equation is local (row i sees the 1-ring of
vertex i): the fit (:func:`qsa_jax.fit._joint_newton`, Poisson + eigen equations) and the
as-isometric-as-possible solver (:func:`qsa_jax.aiap.aiap_spin_transform`, conformal spread +
ρ-misfit + eigen equations). Their Jacobians are closed-form where the equations are linear
or bilinear in the unknowns, and coloured JVPs (:mod:`qsa_jax._sparse_jacobian`) elsewhere;
a step is one sparse Cholesky solve of the
Marquardt-damped normal equations (:func:`qsa_jax.linalg.solve`, CHOLMOD when available), with
a few dense rows (a normalisation of ρ, say) added by the Woodbury identity so that they never
fill the factor (:class:`DampedNormalEquations`). :func:`constrained_gauss_newton` is the
Levenberg loop around it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from . import linalg
from . import quaternion as quat
from ._patterns import diagonal_entries
from .dirac import spin_matrix_blocks


def spin_eigen_defect(mesh, rho, lam: Float[Array, "V 4"], gamma, mass: Float[Array, " V"],
                      rho_on: str = "vertex") -> Float[Array, "V 4"]:
    """``E(ρ) λ − γ diag(mass) λ`` (Eq. 4.4; ``E`` of Eq. 4.5 on the fixed pattern).

    ``mass`` is M_V for the generalised eigenproblem and ones for ``E λ = γ λ``. Row i depends
    on ρ and λ of the 1-ring of vertex i (and its faces) only.
    """
    t = mesh.topology
    blocks = spin_matrix_blocks(mesh, rho, rho_on)
    e_lam = jax.ops.segment_sum(quat.multiply(blocks, lam[t.pattern_cols]), t.pattern_rows,
                                num_segments=t.n_vertices)
    return e_lam - gamma * mass[:, None] * lam


def eigen_row_norm(mesh, rho, lam: Float[Array, "V 4"], root: Float[Array, "V 1"],
                   rho_on: str = "vertex"):
    """``‖diag(E(ρ)) λ / root‖``: the typical size of the eigen rows of :func:`spin_eigen_defect`
    at λ (``root = √M_V``), by which the joint Newton systems scale them to size 1."""
    e_diag = spin_matrix_blocks(mesh, rho, rho_on)[diagonal_entries(mesh.topology), 0]  # E Hermitian
    return jnp.linalg.norm(e_diag[:, None] * lam / root)


class DampedNormalEquations:
    """Marquardt-damped Gauss–Newton steps ``min ‖J δ + r‖² + ‖A δ + a‖² + μ ‖W^½ δ‖²``.

    ``W = diag(JᵀJ)`` (Marquardt) unless a damping metric is given.

    ``J`` is sparse (CSR); ``A`` (k × n, dense, few rows) holds global equations such as a mean
    constraint, folded in by Woodbury (``k + 1`` right-hand sides of one factorisation) so that
    ``JᵀJ`` keeps its sparsity. The solver pattern is reused while the sparsity of ``JᵀJ`` stays
    the same (its symbolic analysis is cached by :mod:`qsa_jax.linalg`).

    Example
    -------
    >>> eq = DampedNormalEquations()  # doctest: +SKIP
    >>> eq.linearize(J, r); step = eq.step(1e-8)  # doctest: +SKIP
    """

    def __init__(self):
        self._pattern = None
        self._structure_of = None  # (indptr, indices) of the J the pattern was built for

    def linearize(self, J: sp.spmatrix, r: np.ndarray, rows: np.ndarray | None = None,
                  row_values: np.ndarray | None = None, damping: np.ndarray | None = None,
                  floor: float = 1e-9):
        """Set the Jacobian ``J``, residual ``r`` and optional dense rows ``A``, values ``a``.

        ``damping`` (n,) replaces ``diag(JᵀJ)`` as the metric of the damping, e.g. to leave
        out heavily weighted constraint rows that would otherwise freeze their columns; then
        ``floor · diag(JᵀJ)`` is added to every pivot as well (``floor=0``: none, for systems
        whose undamped columns are determined by the rows, where the floor would act as a
        damping of the heavily weighted columns).
        """
        J = sp.csr_matrix(J, copy=True)
        J.sum_duplicates()
        n = J.shape[1]
        self._rows = np.zeros((0, n)) if rows is None else np.atleast_2d(rows)
        values = np.zeros(0) if row_values is None else np.atleast_1d(row_values)
        self._g = J.T @ np.asarray(r) + self._rows.T @ values
        known = self._structure_of
        if known is None or not (np.array_equal(known[0], J.indptr)
                                 and np.array_equal(known[1], J.indices)):
            self._set_pattern(J)
        # SciPy's product drops entries that cancel to exactly 0: scatter into the structural
        # pattern of JᵀJ (fixed while J's is), so the factor's analysis is reused every step
        normal = (J.T @ J).tocsr()
        normal.sort_indices()
        row_of = np.repeat(np.arange(n), np.diff(normal.indptr))
        self._normal = np.zeros(len(self._keys))
        self._normal[np.searchsorted(self._keys, row_of * n + normal.indices)] = normal.data
        diagonal = self._normal[self._on_diagonal]
        self._damping = (diagonal if damping is None
                         else np.asarray(damping)[self._diagonal_index])
        # with a custom metric, a relative floor on every pivot: heavily weighted rows make
        # JᵀJ too ill-conditioned for Cholesky in floating point otherwise
        self._floor = 0.0 if damping is None else floor * diagonal

    def _set_pattern(self, J: sp.csr_matrix):
        """The structural pattern of ``JᵀJ`` (entries that may cancel included)."""
        ones = sp.csr_matrix((np.ones(J.nnz), J.indices, J.indptr), shape=J.shape)
        normal = (ones.T @ ones).tocoo()  # positive terms: nothing cancels
        n = J.shape[1]
        self._keys = normal.row.astype(np.int64) * n + normal.col
        order = np.argsort(self._keys)
        self._keys = self._keys[order]
        rows, cols = normal.row[order], normal.col[order]
        self._pattern = linalg.SparsePattern(rows, cols, normal.shape)
        self._on_diagonal = np.flatnonzero(rows == cols)
        self._diagonal_index = rows[self._on_diagonal]
        self._structure_of = (J.indptr.copy(), J.indices.copy())

    def step(self, mu: float) -> np.ndarray:
        """The damped step δ for damping ``mu`` (relative to the diagonal of ``JᵀJ``)."""
        damped = self._normal.copy()
        damped[self._on_diagonal] += mu * self._damping + self._floor
        A = self._rows
        x = np.asarray(linalg.solve(self._pattern, jnp.asarray(damped),
                                    jnp.asarray(np.column_stack([A.T, self._g]))))
        U, z = x[:, :-1], x[:, -1]
        if A.shape[0]:
            z = z - U @ np.linalg.solve(np.eye(A.shape[0]) + A @ U, A @ z)
        return -z


def backtrack(trial_at, f0: float, tries: int, shrink: float):
    """Trials at α = 1, shrink, shrink², … until one decreases f below ``f0`` (at most
    ``tries``): ``(α, trial, trials made)``; the last trial if none does."""
    alpha = 1.0
    for made in range(1, tries + 1):
        trial = trial_at(alpha)
        if trial["f"] < f0 or made == tries:
            return alpha, trial, made
        alpha *= shrink


def trust_update(gain: float, alpha: float, norm: float, mu: float, radius: float, *,
                 down: float = 4.0, floor: float = 1e-8, cap: float = 1e4):
    """Levenberg–Marquardt damping μ and trust radius after a step of length ``norm`` taken at
    line-search factor ``alpha`` with gain ratio ``gain`` (actual over model decrease; 0 for a
    cut step): a good model (> 0.75) divides μ by ``down`` (to ``floor``) and lets the radius
    grow to twice the step, a poor one (< 0.25) multiplies μ by 4 (to ``cap``) and shrinks the
    radius to half the step (to the accepted fraction for a cut step). Returns ``(μ, radius)``.
    """
    if gain > 0.75:
        return max(mu / down, floor), max(radius, 2.0 * norm)
    if gain < 0.25:
        return min(mu * 4, cap), (0.5 if alpha == 1.0 else 1.0) * alpha * norm
    return mu, radius


@dataclasses.dataclass
class NewtonOutcome:
    """Result of :func:`constrained_gauss_newton`.

    Attributes
    ----------
    x : the last accepted iterate.
    residuals : ``‖(F(x), A x)‖`` at the start and after each accepted step.
    converged : whether the norm fell below ``tol``.
    """

    x: np.ndarray
    residuals: list
    converged: bool


def constrained_gauss_newton(equations, linearize, x, constraints=None, *, tol: float = 1e-12,
                             max_steps: int = 20, stall_steps: int = 3, max_damping: float = 1e6,
                             on_step=None) -> NewtonOutcome:
    """Levenberg-damped Gauss–Newton on ``(F(x), A x) = 0`` with one sparse Cholesky per step.

    Parameters
    ----------
    equations : callable ``x → F(x)`` (1-D NumPy array).
    linearize : callable ``x → (F(x), J)`` with ``J`` a SciPy sparse matrix.
    x : (n,) start.
    constraints : (k, n) dense array ``A`` or None (k may be 0); or a callable
        ``x → (g(x), ∂g/∂x)`` of k nonlinear dense rows (values (k,), gradient (k, n)), which
        are then solved with ``F`` (``A x`` stands for ``g(x)`` below).
    tol : stop when ``‖(F, A x)‖ < tol`` (converged).
    max_steps : step limit.
    stall_steps : stop after this many accepted steps in a row that each reduce the norm by less
        than half (not converged: the equations have no solution, e.g. an unreachable target).
    max_damping : stop (not converged) when no step with ``μ ≤ max_damping`` reduces the norm.
    on_step : optional callable of the accepted iterate.

    Returns
    -------
    NewtonOutcome

    Examples
    --------
    >>> import numpy as np, scipy.sparse as sp
    >>> f = lambda x: x**2 - np.array([4.0, 9.0])
    >>> out = constrained_gauss_newton(f, lambda x: (f(x), sp.diags(2 * x)), np.ones(2))
    >>> np.round(out.x, 12).tolist(), out.converged
    ([2.0, 3.0], True)
    """
    x = np.asarray(x, dtype=np.float64)
    if callable(constraints):
        rows = constraints
    else:
        A = np.zeros((0, x.size)) if constraints is None else np.asarray(constraints, np.float64)

        def rows(z):
            return A @ z, A

    def norm(z):
        return float(np.sqrt(np.sum(equations(z) ** 2) + np.sum(rows(z)[0] ** 2)))

    current = norm(x)
    residuals, mu, slow = [current], 1e-8, 0
    normal = DampedNormalEquations()
    for _ in range(max_steps):
        if current < tol or slow >= stall_steps:
            break
        value, J = linearize(x)
        if not (np.all(np.isfinite(value)) and np.all(np.isfinite(J.data))):
            return NewtonOutcome(x, residuals, False)  # no step from here: the caller falls back
        row_values, A = rows(x)
        normal.linearize(J, value, rows=A, row_values=row_values)
        while True:
            step = normal.step(mu)
            trial = norm(x + step)
            if trial < current:
                slow = slow + 1 if trial > 0.5 * current else 0
                x, current, mu = x + step, trial, max(mu / 10, 1e-12)
                break
            mu *= 10
            if mu > max_damping:
                return NewtonOutcome(x, residuals, False)
        residuals.append(current)
        if on_step:
            on_step(x)
    return NewtonOutcome(x, residuals, bool(current < tol))
