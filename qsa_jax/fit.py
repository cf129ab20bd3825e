"""Fitting curvature potentials: shape → ρ by gradient (Ch. 3.4), and E → ρ (Ch. 7.3).

:func:`fit_curvature_potential` finds ρ such that ``spin_transform(source, ρ)`` reproduces a
target shape with the source's connectivity, up to a similarity (rotation, translation,
scale). The residual is the M_V-weighted distance after Procrustes alignment, relative to the
target's radius. The alignment is re-solved at every evaluation and held fixed under
differentiation: by the envelope theorem the loss gradient is still exact, and no SVD is
differentiated (its derivative blows up on near-symmetric shapes).

Solvers (all optimistix, matrix-free):

* ``"levenberg_marquardt"`` (default) and ``"gauss_newton"``: the Jacobian is never formed;
  ``lineax.Normal(lineax.CG)`` solves each step with Jacobian–vector products (forward mode,
  through the library's custom JVPs of the eigen- and Poisson solves) and their transposes.
  Dense QR, optimistix's default, needs (3V × V) memory and does not scale.
* ``"bfgs"``: quasi-Newton on the scalar loss (reverse mode).

:func:`recover_curvature_potential` solves the inverse problem of Sec. 7.3 on the sparsity
pattern only (O(V) residuals, not the thesis' (4V)² dense equations): an initial guess from
the part of ``E`` that is linear in ρ, then Levenberg–Marquardt with autodiff Jacobians.

What is not identifiable from a shape: a constant added to ρ (absorbed by the eigenvalue,
and removed by the ``"mean"`` normalisation) — see the README, "Identifiability".
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jax.experimental import sparse

from .dirac import check_rho, spin_matrix_blocks
from .geometry import (
    apply_cotan_laplacian,
    cotan_laplacian,
    cotan_weights,
    mean_curvature_half_density,
    vertex_areas,
)
from .mesh import Mesh, MeshError, require_sphere
from .spin import spin_transform

__all__ = [
    "FitResult",
    "TruncatedCG",
    "fit_curvature_potential",
    "procrustes_align",
    "shape_distance",
    "half_density_potential",
    "RecoveryResult",
    "recover_curvature_potential",
]

_SOLVERS = ("levenberg_marquardt", "gauss_newton", "bfgs")


class TruncatedCG(lx.AbstractLinearSolver):
    """Conjugate gradients stopped after ``max_steps`` and accepted as they are (inexact Newton).

    Gauss–Newton systems of the spin fit are very ill-conditioned (high frequencies of ρ barely
    move the shape), so CG seldom reaches a tight tolerance; a truncated solve is still a
    descent direction, and the trust region of Levenberg–Marquardt takes care of the rest.
    Plain ``lineax.CG`` would report failure and stop optimistix instead.
    """

    rtol: float
    atol: float
    max_steps: int

    def _cg(self):
        return lx.CG(rtol=self.rtol, atol=self.atol, max_steps=self.max_steps)

    def init(self, operator, options):
        return self._cg().init(operator, options)

    def compute(self, state, vector, options):
        solution, _, stats = self._cg().compute(state, vector, options)
        return solution, lx.RESULTS.successful, stats

    def transpose(self, state, options):
        return self._cg().transpose(state, options)

    def conj(self, state, options):
        return self._cg().conj(state, options)

    def assume_full_rank(self):
        return self._cg().assume_full_rank()


@dataclasses.dataclass
class FitResult:
    """Output of :func:`fit_curvature_potential`.

    Attributes
    ----------
    rho : (V,) fitted potential (normalised as the spin transform uses it).
    vertices : (V, 3) ``spin_transform(source, rho)`` aligned onto the target.
    loss : final ``½ ‖r‖²``, recomputed at ``rho``.
    distance : RMS distance (M_V-weighted) to the target after alignment, relative to the
        target's radius (``sqrt(2 loss)`` without regulariser).
    steps : solver steps taken.
    converged : whether the solver stopped on its tolerance.
    history : list of ``(evaluation, seconds, loss)`` for every loss evaluation.
    solver : name of the solver.
    """

    rho: np.ndarray
    vertices: np.ndarray
    loss: float
    distance: float
    steps: int
    converged: bool
    history: list
    solver: str


def procrustes_align(x, y, weights):
    """Similarity ``(s, R, t)`` minimising ``Σ w |s R x_i + t − y_i|²`` (Umeyama), and ``s R x + t``.

    Parameters
    ----------
    x, y : (V, 3)
    weights : (V,) non-negative

    Returns
    -------
    aligned : (V, 3)
    (s, R, t)
    """
    w = weights / jnp.sum(weights)
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    cov = (w[:, None] * yc).T @ xc
    u, sv, vt = jnp.linalg.svd(cov)
    d = jnp.sign(jnp.linalg.det(u @ vt))
    sign = jnp.array([1.0, 1.0, 0.0]) + jnp.array([0.0, 0.0, 1.0]) * d
    rot = (u * sign) @ vt
    scale = jnp.sum(sv * sign) / jnp.sum(w[:, None] * xc**2)
    t = my - scale * rot @ mx
    return scale * x @ rot.T + t, (scale, rot, t)


def _project_off_similarities(dx, points, w):
    """Remove from ``dx`` (V, 3) its w-weighted projection on the similarity motions of ``points``.

    The motions are the 3 translations, 3 infinitesimal rotations ``ω × (p − p̄)`` and the
    scaling ``p − p̄`` — the tangent space of the Procrustes alignment at ``points``.
    """
    centred = points - w @ points
    eye = jnp.eye(3)
    basis = [jnp.broadcast_to(eye[k], points.shape) for k in range(3)]
    basis += [jnp.cross(eye[k], centred) for k in range(3)]
    basis.append(centred)
    b = jnp.stack(basis)  # (7, V, 3)
    gram = jnp.einsum("avk,v,bvk->ab", b, w, b)
    coeff = jnp.linalg.solve(gram, jnp.einsum("avk,v,vk->a", b, w, dx))
    return dx - jnp.einsum("a,avk->vk", coeff, b)


def _from_rho(mesh: Mesh, rho, mass, kappa: float):
    """Solve ``M⁻¹(C + κM) u = ρ`` for u (host sparse solve, only for the initial point)."""
    C = cotan_laplacian(mesh)
    idx = np.asarray(C.indices)
    A = sp.csc_matrix((np.asarray(C.data), (idx[:, 0], idx[:, 1])), shape=C.shape)
    m = np.asarray(mass)
    return jnp.asarray(spla.spsolve(A + kappa * sp.diags(m), m * np.asarray(rho)))


def _target_scale(target, weights):
    w = weights / jnp.sum(weights)
    centred = target - w @ target
    return jnp.sqrt(jnp.sum(w[:, None] * centred**2))


def shape_distance(x, target, weights):
    """Weighted RMS distance after similarity alignment, relative to the target's RMS radius."""
    aligned, _ = procrustes_align(x, target, weights)
    w = weights / jnp.sum(weights)
    return jnp.sqrt(jnp.sum(w[:, None] * (aligned - target) ** 2)) / _target_scale(target, weights)


def half_density_potential(source: Mesh, target: Mesh) -> jax.Array:
    """Eq. (3.6): ρ = (H̃|df̃| − H|df|) / |df|, with |df| = √(M_V) per vertex."""
    delta = mean_curvature_half_density(target) - mean_curvature_half_density(source)
    return delta / jnp.sqrt(vertex_areas(source))


def _as_target(source: Mesh, target) -> Mesh:
    if isinstance(target, Mesh):
        if target.topology != source.topology:
            raise MeshError(
                "target must have the same connectivity as the source (identical faces); got "
                f"V={target.n_vertices}, F={target.n_faces} against V={source.n_vertices}, "
                f"F={source.n_faces}. Remesh one onto the other first."
            )
        return target
    target = np.asarray(target, dtype=np.float64)
    if target.shape != (source.n_vertices, 3):
        raise MeshError(f"target vertices must have shape {(source.n_vertices, 3)}, "
                        f"got {target.shape}")
    return Mesh(target, source.topology)


def fit_curvature_potential(
    source: Mesh,
    target,
    *,
    init="half_density",
    solver: str = "levenberg_marquardt",
    smoothness: float = 0.0,
    size: float = 0.0,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 50,
    cg_max_steps: int = 100,
    precondition: bool = False,
    progress=None,
    **spin_options,
) -> FitResult:
    """Fit ρ so that ``spin_transform(source, ρ)`` matches ``target`` up to similarity.

    Parameters
    ----------
    source : Mesh, closed genus 0.
    target : Mesh with the same faces, or a (V, 3) vertex array.
    init : {"half_density", "zero"} or (V,) array
        Start from Eq. (3.6), ρ = (H̃|df̃| − H|df|)/|df| (:func:`half_density_potential`), or 0.
    solver : {"levenberg_marquardt", "gauss_newton", "bfgs"}
    smoothness, size : float
        Optional regularisers added to the residual: ``smoothness · Σ_edges w_ij (ρ_i − ρ_j)²``
        (cotangent Dirichlet energy) and ``size · ‖ρ‖²_{M_V}`` (both relative to the area).
    rtol, atol, max_steps : optimistix termination.
    cg_max_steps : CG iterations per (damped) Gauss–Newton step (truncated CG, :class:`TruncatedCG`).
    precondition : bool
        Optimise over u with ρ = M⁻¹(C + κM)u instead of ρ itself, meant to undo the smoothing
        of the ρ → shape map. Off by default: measured on a 642-vertex sphere it converged more
        slowly than plain ρ (see the README, "Fitting").
    progress : callable ``(evaluation, seconds, loss)``, or True to print to stderr.
    **spin_options : passed to :func:`qsa_jax.spin_transform` (``normalize``, ``tol``, ...).

    Returns
    -------
    FitResult

    Example
    -------
    >>> fit = fit_curvature_potential(source, target)  # doctest: +SKIP
    >>> fit.distance < 1e-6  # doctest: +SKIP
    True
    """
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {_SOLVERS}, not {solver!r}")
    require_sphere(source, "fitting a curvature potential")
    target = _as_target(source, target)
    if isinstance(init, str):
        if init == "half_density":
            rho0 = half_density_potential(source, target)
        elif init == "zero":
            rho0 = jnp.zeros(source.n_vertices)
        else:
            raise ValueError(f"init must be 'half_density', 'zero' or an array, not {init!r}")
    else:
        rho0 = check_rho(source, init)
    if progress is True:
        import sys

        def progress(k, seconds, loss):
            print(f"  eval {k:4d}  {seconds:8.2f}s  loss {loss:.6e}", file=sys.stderr, flush=True)

    weights = vertex_areas(target)
    w = weights / jnp.sum(weights)
    y = target.vertices
    radius = _target_scale(y, weights)
    area = jnp.sum(vertex_areas(source))
    edges = source.topology.edges
    edge_w = jnp.sqrt(jnp.maximum(cotan_weights(source), 0.0) * smoothness)
    size_w = jnp.sqrt(size * vertex_areas(source) / area)

    def residual(rho, _):
        x = spin_transform(source, rho, **spin_options).vertices
        x_fixed = jax.lax.stop_gradient(x)
        aligned, (s, rot, _) = procrustes_align(x_fixed, y, weights)
        # value: the aligned residual; derivative: the change of x moved by the fixed alignment
        # and projected off the similarity motions, which re-alignment absorbs (Kaufman's
        # variable-projection Jacobian). Without the projection Gauss–Newton converges linearly.
        moved = _project_off_similarities(s * (x - x_fixed) @ rot.T, aligned, w)
        parts = [(jnp.sqrt(w)[:, None] * (aligned - y + moved) / radius).reshape(-1)]
        if smoothness:
            parts.append(edge_w * (rho[edges[:, 0]] - rho[edges[:, 1]]))
        if size:
            parts.append(size_w * rho)
        return jnp.concatenate(parts)

    history, start = [], time.perf_counter()

    def record(loss):
        entry = (len(history), time.perf_counter() - start, float(loss))
        history.append(entry)
        if progress:
            progress(*entry)

    def residual_logged(rho, args):
        r = residual(rho, args)
        jax.debug.callback(record, 0.5 * jnp.sum(r**2))
        return r

    def loss_logged(rho, args):
        r = residual(rho, args)
        loss = 0.5 * jnp.sum(r**2)
        jax.debug.callback(record, loss)
        return loss

    # Preconditioned unknowns: ρ = M⁻¹(C + κM) u. The shape responds to ρ like Δ⁻¹ (one
    # derivative from the Dirac equation, one from integrating the edges), so in u the
    # Gauss–Newton system is far better conditioned than in ρ (high frequencies are no longer
    # crushed); κ = 8π/area is the first sphere eigenvalue 2/R².
    mass = vertex_areas(source)
    kappa = 8.0 * jnp.pi / area
    to_rho = lambda u: (apply_cotan_laplacian(source, u) + kappa * mass * u) / mass  # noqa: E731
    u0 = _from_rho(source, rho0, mass, float(kappa)) if precondition else rho0
    param = to_rho if precondition else (lambda u: u)  # noqa: E731
    if solver == "bfgs":
        sol = optx.minimise(lambda u, a: loss_logged(param(u), a), optx.BFGS(rtol=rtol, atol=atol),
                            u0, max_steps=max_steps, throw=False)
    else:
        linear = lx.Normal(TruncatedCG(rtol=1e-8, atol=1e-14, max_steps=cg_max_steps))
        cls = optx.LevenbergMarquardt if solver == "levenberg_marquardt" else optx.GaussNewton
        sol = optx.least_squares(lambda u, a: residual_logged(param(u), a),
                                 cls(rtol=rtol, atol=atol, linear_solver=linear),
                                 u0, max_steps=max_steps, throw=False)
    rho = param(sol.value)
    final = spin_transform(source, rho, **spin_options)
    r = residual(rho, None)
    aligned, _ = procrustes_align(final.vertices, y, weights)
    return FitResult(
        rho=np.asarray(final.rho),
        vertices=np.asarray(aligned),
        loss=float(0.5 * jnp.sum(r**2)),
        distance=float(shape_distance(final.vertices, y, weights)),
        steps=int(sol.stats["num_steps"]),
        converged=bool(sol.result == optx.RESULTS.successful),
        history=history,
        solver=solver,
    )


# -- inverse problem (Sec. 7.3) ----------------------------------------------------------------
@dataclasses.dataclass
class RecoveryResult:
    """Output of :func:`recover_curvature_potential`.

    Attributes
    ----------
    rho : (V,) the recovered per-vertex potential.
    residual : ``‖E(ρ) − E‖_F / ‖E‖_F`` over the pattern (plus any mass outside it).
    valid : residual ≤ tol, i.e. ``E`` is ρ-valid (Def. 7.1) to that tolerance.
    steps : Levenberg–Marquardt steps.
    initial_residual : the relative residual of the linear initial guess.
    """

    rho: np.ndarray
    residual: float
    valid: bool
    steps: int
    initial_residual: float

    def __str__(self):
        verdict = "ρ-valid" if self.valid else "NOT ρ-valid"
        return f"{verdict}: relative residual {self.residual:.3e} after {self.steps} LM steps"


def _blocks_from_matrix(mesh: Mesh, E) -> tuple[np.ndarray, float]:
    """Quaternion blocks of E on the mesh pattern, and the norm of what lies outside them."""
    t = mesh.topology
    if isinstance(E, (np.ndarray, jax.Array)) and np.shape(E) == (len(t.pattern_rows), 4):
        return np.asarray(E, dtype=np.float64), 0.0
    if isinstance(E, sparse.BCOO):
        idx = np.asarray(E.indices)
        E = sp.coo_matrix((np.asarray(E.data), (idx[:, 0], idx[:, 1])), shape=E.shape)
    E = sp.csr_matrix(E)
    n = 4 * t.n_vertices
    if E.shape != (n, n):
        raise ValueError(f"E must be (4V, 4V) = {(n, n)}, or blocks of shape "
                         f"{(len(t.pattern_rows), 4)}; got {E.shape}")
    # the first column of the real block L(q) is q itself
    r, c = t.pattern_rows, t.pattern_cols
    blocks = np.stack([np.asarray(E[4 * r + k, 4 * c]).ravel() for k in range(4)], 1)
    from .dirac import quaternion_bcoo
    from ._assembly import pattern_block_indices

    rebuilt = quaternion_bcoo(blocks, pattern_block_indices(t, 4), (n, n))
    idx = np.asarray(rebuilt.indices)
    R = sp.coo_matrix((np.asarray(rebuilt.data), (idx[:, 0], idx[:, 1])), shape=(n, n)).tocsr()
    return blocks, float(spla.norm(E - R))


def recover_curvature_potential(mesh: Mesh, E, *, tol: float = 1e-10, max_steps: int = 50,
                                rho_on: str = "vertex") -> RecoveryResult:
    """Find the per-vertex ρ with ``spin_matrix(mesh, ρ) == E`` (the inverse problem, Sec. 7.3).

    Parameters
    ----------
    mesh : Mesh
    E : BCOO or scipy sparse (4V, 4V) real form, or (P, 4) quaternion blocks on
        ``mesh.topology``'s pattern (:func:`qsa_jax.dirac.spin_matrix_blocks`).
    tol : relative residual below which E is declared ρ-valid (Def. 7.1).

    Returns
    -------
    RecoveryResult — if ``valid`` is False, E is not (to ``tol``) the spin matrix of any ρ.

    Notes
    -----
    The imaginary parts of E are linear in ρ, ``Im E_ij − Im E_ij(0) = Σ_t (ρ_i e_j − ρ_j e_i)/6``:
    their sparse least-squares solution (LSQR) is the initial guess. Levenberg–Marquardt on all
    ``4P`` residuals (``P`` = pattern size, O(V)) with autodiff Jacobians, matrix-free
    (``lineax.Normal(lineax.CG)``), then polishes it.

    Example
    -------
    >>> rec = recover_curvature_potential(mesh, spin_matrix(mesh, rho))  # doctest: +SKIP
    >>> rec.valid  # doctest: +SKIP
    True
    """
    blocks, outside = _blocks_from_matrix(mesh, E)
    blocks = jnp.asarray(blocks)
    scale = float(jnp.linalg.norm(blocks)) + outside
    if not np.isfinite(scale) or scale == 0:
        raise ValueError("E is zero or contains NaN/inf")
    base = spin_matrix_blocks(mesh, jnp.zeros(mesh.n_vertices if rho_on == "vertex" else mesh.n_faces), rho_on)
    n = mesh.n_vertices if rho_on == "vertex" else mesh.n_faces

    def residual(rho, _):
        return (spin_matrix_blocks(mesh, rho, rho_on) - blocks).reshape(-1) / scale

    # linear part: the imaginary components, exactly linear in ρ — its Jacobian is constant
    imag = lambda rho: (spin_matrix_blocks(mesh, rho, rho_on) - base)[:, 1:].reshape(-1)
    _, lin = jax.linearize(imag, jnp.zeros(n))
    (lin_t,) = [jax.linear_transpose(lin, jnp.zeros(n))]
    op = spla.LinearOperator(
        (3 * len(mesh.topology.pattern_rows), n),
        matvec=lambda v: np.asarray(lin(jnp.asarray(v))),
        rmatvec=lambda u: np.asarray(lin_t(jnp.asarray(u))[0]),
        dtype=np.float64,
    )
    rhs = np.asarray((blocks - base)[:, 1:].reshape(-1))
    rho0 = jnp.asarray(spla.lsqr(op, rhs, atol=1e-14, btol=1e-14, iter_lim=10 * n)[0])
    initial = float(jnp.linalg.norm(residual(rho0, None)))
    solver = optx.LevenbergMarquardt(
        rtol=tol * 1e-2, atol=tol * 1e-2,
        linear_solver=lx.Normal(TruncatedCG(rtol=1e-12, atol=1e-14, max_steps=500)))
    sol = optx.least_squares(residual, solver, rho0, max_steps=max_steps, throw=False)
    res = float(np.hypot(jnp.linalg.norm(residual(sol.value, None)), outside / scale))
    if initial <= res:  # LM may stall at an already exact start
        sol_rho, res = rho0, float(np.hypot(initial, outside / scale))
    else:
        sol_rho = sol.value
    return RecoveryResult(rho=np.asarray(sol_rho), residual=res, valid=res <= tol,
                          steps=int(sol.stats["num_steps"]), initial_residual=initial)
