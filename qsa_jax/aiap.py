"""As-isometric-as-possible spin transformations (thesis Ch. 7, Sec. 7.4) and pose paths.

A spin transformation ``df̃ = λ̄ df λ`` is isometric exactly when ``|λ| ≡ 1`` (Thm 3.2: the
conformal factor is ``|λ|⁴``). :func:`aiap_spin_transform` runs the pipeline of Sec. 7.4
directly, in two formulations (``formulation=``); the negative results of Sec. 7.1–7.3
(ρ-validity, the Hermitian relaxation) live in :mod:`qsa_jax.isometric`.

``formulation="potential"`` (default): problem (7.3) *without* the relaxation. The ρ-valid
matrices are exactly the ``E(ρ′)``, so optimise over ρ′ itself::

    J(ρ′) = Var_{M_V}(log |λ(ρ′)|²) + w ‖Π(ρ′ − ρ)‖²_{M_V} / ‖Πρ‖²_{M_V}                (P)

λ(ρ′) is the eigenvector of the spin transformation by ρ′, so every iterate is an exact,
integrable spin transformation (ρ′-valid by construction, Def. 7.1); the first term is the
spread of the conformal factor ``|λ|⁴`` (Thm 3.2: constant iff isometric up to scale) and
replaces ``‖|λ|_el − 1‖`` of (7.3) by its scale-free form. ``Π`` removes the M_V-weighted
mean: the constant that the eigenvalue γ absorbs (footnote 24) is free. ``w`` is the trade-off
of step 4 (:func:`aiap_tradeoff`). Three solvers (``solver=``):

* ``"newton_cg"`` (default): Levenberg–Marquardt on (P) in ρ′ alone. (P) is a sum of squares
  ``‖√(M_V/Σm) P u‖² + c‖√M_V Π(ρ′ − ρ)‖²`` with ``u = log|λ|²``, ``P`` the M_V-centring and
  ``c = w/‖Πρ‖²``, so its Gauss–Newton matrix is ``JᵀM_V P J/Σm + c ΠᵀM_VΠ`` with
  ``J = du/dρ′``. J is never formed: implicit differentiation of ``E(ρ′)λ = γM_Vλ`` (Eq. 4.4)
  gives ``δλ = −K B δρ′``, ``B = ∂(E(ρ′)λ)/∂ρ′`` (sparse, closed form per face) and
  ``K = Q(E − σM_V)⁻¹Qᵀ`` on λ's complement ``Q`` (σ just below γ),
  ``δu_i = 2⟨λ_i, δλ_i⟩/|λ_i|²``. The step solves the damped system by CG preconditioned
  with ``c(1 + μ)M_V`` (two back-substitutions per iteration, to a relative residual of 0.03),
  truncated at a trust radius on ``‖δρ′‖_{M_V}`` (Steihaug–Toint); every trial is an exact
  eigensolve started from the linearised eigenvector and shift-inverted just below the
  linearised eigenvalue, accepted on decrease of (P) itself, and its factor of ``E − σM_V``
  serves the next step's K (one factorisation per step).
* ``"lbfgs"``: ``optimistix.LBFGS`` on the half-density change ``√(M_V) ρ′``
  (Eq. 3.6, in which the misfit is Euclidean), reverse-mode gradients through the
  eigensolver's implicit VJP.
* ``"newton"``: Gauss–Newton posed jointly in ``(ρ′, λ, γ, k)``. (P) is a sum of
  squares of *local* residuals once its two means are unknowns — ``Var(u) = min_c Σ m (u − c)²``
  with ``c`` absorbed by λ's free scale (the eigen equation is homogeneous), and
  ``‖Π z‖² = min_k Σ m (z − k)²`` — and the eigen equation ``E(ρ′)λ = γ M_V λ`` (Eq. 4.4) is
  local too. Each step linearises all of them (closed-form sparse blocks, ``_joint_jacobian``)
  and solves the Marquardt-damped normal equations by one sparse Cholesky factorisation
  (:mod:`qsa_jax._newton`), with the eigen equations weighted ``s ≫ 1``: as ``s → ∞`` the
  step is the Gauss–Newton step of the reduced problem (P), without ever forming the dense
  ``dλ/dρ′``. The trial ρ′ is then projected back onto the eigen-manifold by one (warm-started)
  spin transformation, so every accepted iterate is exact and the merit is (P) itself. The
  damping uses the metric of the objective rows only (the s-weighted rows would freeze every
  column they touch). With finite s the Gauss–Newton fixed point is not exactly the minimiser
  of (P); measurements are in ``docs/aiap.md``.

The output integrates the final λ normalised vertex-wise (Sec. 7.1's step, now on a λ that is
already nearly unit), by Eq. (4.6) and the Poisson problem (4.8), placed like
:func:`qsa_jax.spin_transform` (source centroid and total area).

``formulation="sphere"``: unit quaternions ``λ ∈ ∏ S³`` (isometric by construction) and a
relaxed integrability::

    J(λ, ρ′) = ‖(D − R(ρ′)) λ‖²_{M_F} + w ‖Π(ρ′ − ρ)‖²_{M_V}                             (★)

The first term is ``λᵀ E(ρ′) λ`` (Eq. 4.5, errata 1), the defect of the Dirac equation (3.8).
Both terms are dimensionless and scale-invariant (``D ~ 1/L``, ``ρ ~ 1/L``, ``M ~ L²``). For
fixed λ, (★) is quadratic in ρ′, which is eliminated by one sparse V×V solve (variable
projection; by the envelope theorem the reduced gradient is the partial gradient at the
optimal ρ′). λ is optimised by a Riemannian L-BFGS on the product of spheres (tangent
projection, retraction ``λ_i ← λ_i/|λ_i|``), preconditioned by ``(2(E(ρ′) + σ M_V))⁻¹`` —
without it the Dirichlet-like energy needs hundreds of iterations. It is written by hand, not
with ``optimistix.LBFGS``: optimistix's quasi-Newton solvers are Euclidean (no retraction or
vector transport hook) and take no preconditioner, and both are what make it converge. It is
nearly exactly isometric, but on real poses its least-squares compromise between the Dirac
equation and ρ leaves the shape close to the source (README, "As-isometric-as-possible spin
transformations").

Pose paths (:func:`aiap_path`): the near-isometric shapes for ``ρ(t) = t ρ``, ``t ∈ [0, 1]``,
each solve warm-started from the previous one.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import time
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from . import linalg
from . import quaternion as quat
from ._newton import (DampedNormalEquations, backtrack, eigen_row_norm, spin_eigen_defect,
                      trust_update)
from ._eigen_tangent import (
    EigenTangent,
    constant_derivatives,
    dirac_face_blocks as _dirac_face_blocks,
    face_residual as _face_residual,
    predicted_eigenvalue,
    reusable_shift,
    reuses,
    rho_jacobian,
    trial_shift,
    truncated_cg,
)
from .linalg._blas import limited
from .linalg._cache import value_digest
from ._options import Progress, progress_callback, renamed
from ._patterns import diagonal_entries as _diagonal_entries, scalar_pattern, vertex_pattern
from .dirac import check_rho, spin_matrix_blocks
from .fit import half_density_potential
from .geometry import corner_angles, edge_lengths, face_areas, procrustes_align, shape_distance, vertex_areas
from .mesh import Mesh, MeshError, as_mesh, require_surface
from .spin import (
    canonical_eigenvector,
    integrate_lambda as _integrate_lambda,
    normalize_rho,
    spin_transform,
)

__all__ = [
    "integrability_energy",
    "optimal_potential",
    "integrate_lambda",
    "naive_isometric_transform",
    "isometric_distortion",
    "AIAPResult",
    "aiap_spin_transform",
    "Tradeoff",
    "aiap_tradeoff",
    "PosePath",
    "aiap_path",
    "aiap_from_args",
]


# -- the integrability energy and the optimal potential ----------------------------------------
@jax.jit
def integrability_energy(mesh: Mesh, lam: Float[Array, "V 4"], rho: Float[Array, " V"]):
    """``λᵀ E(ρ) λ = ‖(D − R(ρ)) λ‖²_{M_F}`` (Eq. 4.5 = A† M_F A, errata 1), matrix-free.

    Zero iff λ satisfies the discrete Dirac equation (3.8) ``(D − R(ρ))λ = 0``, i.e. is an
    exact (integrable) spin transformation for ρ. Dimensionless and scale-invariant.

    Parameters
    ----------
    mesh : Mesh
    lam : (V, 4)
    rho : (V,)

    Returns
    -------
    scalar

    Example
    -------
    >>> float(integrability_energy(mesh, jnp.tile(jnp.array([1., 0, 0, 0]), (V, 1)),
    ...                            jnp.zeros(V)))  # doctest: +SKIP
    0.0
    """
    r = _face_residual(mesh, lam, rho)
    return jnp.sum(face_areas(mesh)[:, None] * r**2)


def _potential_system(mesh: Mesh, lam, weight):
    """Values of ``K = G_λᵀ M_F G_λ + w M_V`` on the pattern, ``G_λ ρ = R(ρ) λ``."""
    area = face_areas(mesh)
    lf = lam[mesh.faces]
    local = area[:, None, None] * jnp.einsum("tad,tbd->tab", lf, lf) / 9.0
    values = jax.ops.segment_sum(local.reshape(-1), mesh.topology.corner_pairs.reshape(-1),
                                 num_segments=len(mesh.topology.pattern_rows))
    return values.at[_diagonal_entries(mesh.topology)].add(weight * vertex_areas(mesh))


def _optimal_potential(mesh: Mesh, lam, rho_target, weight, mean_free: bool):
    lam = jax.lax.stop_gradient(lam)
    area = face_areas(mesh)
    mass = vertex_areas(mesh)
    d = _dirac_face_blocks(mesh)
    lf = lam[mesh.faces]
    dl = jnp.sum(quat.multiply(d, lf), axis=1) * area[:, None]  # M_F D λ, (F, 4)
    corner = jnp.einsum("tad,td->ta", lf, dl) / 3.0  # (G_λᵀ M_F D λ) per corner
    rhs = jax.ops.segment_sum(corner.reshape(-1), mesh.faces.reshape(-1),
                              num_segments=mesh.n_vertices) + weight * mass * rho_target
    values = _potential_system(mesh, lam, weight)
    x = linalg.solve(scalar_pattern(mesh.topology), values, jnp.stack([rhs, mass], 1))
    if not mean_free:
        return x[:, 0]
    # (K − β m mᵀ)⁻¹ b by Sherman–Morrison, β = w / Σm: the free constant of Π
    beta = weight / jnp.sum(mass)
    x1, x2 = x[:, 0], x[:, 1]
    return x1 + x2 * beta * (mass @ x1) / (1.0 - beta * (mass @ x2))


def optimal_potential(mesh: Mesh, lam: Float[Array, "V 4"], rho_target: Float[Array, " V"],
                      weight: float, *, normalize: str = "mean") -> Float[Array, " V"]:
    """The ρ′ minimising (★) for fixed λ: one sparse V×V SPD solve.

    ``(R(ρ′)λ)_t = Σ_{i∈t} ρ′_i λ_i / 3`` is linear in ρ′ (write it ``G_λ ρ′``), so (★) is the
    least-squares problem ``‖D λ − G_λ ρ′‖²_{M_F} + w ‖Π(ρ′ − ρ)‖²_{M_V}`` with normal equations
    ``(G_λᵀ M_F G_λ + w Π M_V Π) ρ′ = G_λᵀ M_F D λ + w Π M_V Π ρ``. ``G_λᵀ M_F G_λ`` lives on the
    vertex adjacency pattern (entries ``Σ_{t∋i,j} A_t ⟨λ_i, λ_j⟩ / 9``); the rank-one part of
    ``Π M_V Π = M_V − m mᵀ/Σm`` is handled by Sherman–Morrison (two right-hand sides, one
    factorisation).

    Parameters
    ----------
    mesh : Mesh
    lam : (V, 4)
    rho_target : (V,) — used as given (normalise it first for ``normalize="mean"``).
    weight : w > 0
    normalize : {"mean", "none"} — "mean": Π removes the M_V-mean (free constant).

    Returns
    -------
    (V,) ρ′

    Example
    -------
    >>> rho_p = optimal_potential(mesh, lam, rho, 1.0)  # doctest: +SKIP
    """
    if normalize not in ("mean", "none"):
        raise ValueError(f"normalize must be 'mean' or 'none', not {normalize!r}")
    if not np.isfinite(weight) or weight <= 0:
        raise ValueError(f"weight must be positive and finite, got {weight}")
    lam = jnp.asarray(lam, jnp.float64)
    if lam.shape != (mesh.n_vertices, 4):
        raise ValueError(f"lam must have shape {(mesh.n_vertices, 4)}, got {lam.shape}")
    return _optimal_potential_jit(mesh, lam, check_rho(mesh, rho_target), float(weight),
                                  normalize == "mean")


_optimal_potential_jit = jax.jit(_optimal_potential, static_argnames="mean_free")


@functools.partial(jax.jit, static_argnames="mean_free")
def _misfit(mesh: Mesh, rho, rho_target, mean_free: bool):
    mass = vertex_areas(mesh)
    z = rho - rho_target
    if mean_free:
        z = z - jnp.sum(mass * z) / jnp.sum(mass)
    return jnp.sum(mass * z**2)


def _project(lam, g):
    """Tangent projection on ∏S³: remove the radial component per vertex."""
    return g - jnp.sum(g * lam, axis=-1, keepdims=True) * lam


def _retract(x):
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


@functools.partial(jax.jit, static_argnames="mean_free")
def _evaluate(mesh: Mesh, lam, rho_target, weight, mean_free: bool):
    """Reduced objective, its parts, the optimal ρ′ and the Riemannian gradient (envelope)."""
    rho = _optimal_potential(mesh, lam, rho_target, weight, mean_free)
    energy, grad = jax.value_and_grad(integrability_energy, argnums=1)(mesh, lam, rho)
    misfit = _misfit(mesh, rho, rho_target, mean_free)
    return energy + weight * misfit, energy, misfit, rho, _project(lam, grad)


@jax.jit
def _preconditioner_values(mesh: Mesh, rho, sigma):
    """Quaternion blocks of ``2 (E(ρ′) + σ M_V)`` on the pattern (≈ the Hessian in λ)."""
    blocks = spin_matrix_blocks(mesh, rho)
    blocks = blocks.at[_diagonal_entries(mesh.topology), 0].add(sigma * vertex_areas(mesh))
    return 2.0 * blocks


@jax.jit
def _lbfgs_direction(mesh: Mesh, lam, g, S, Y, count, pvalues):
    """Riemannian L-BFGS two-loop recursion with initial Hessian ``P (2(E + σM_V))⁻¹ P``.

    ``S, Y`` (mem, V, 4) hold the newest pairs last; the last ``count`` are valid. They are
    transported to the current tangent space by projection.
    """
    mem = S.shape[0]
    S = _project(lam[None], S)
    Y = _project(lam[None], Y)
    sy = jnp.sum(S * Y, axis=(1, 2))
    valid = (jnp.arange(mem) >= mem - count) & (sy > 0)
    rho = jnp.where(valid, 1.0 / jnp.where(valid, sy, 1.0), 0.0)
    q = g
    alpha = [None] * mem
    for j in reversed(range(mem)):
        alpha[j] = rho[j] * jnp.sum(S[j] * q)
        q = q - alpha[j] * Y[j]
    r = _project(lam, linalg.quaternion_solve(vertex_pattern(mesh.topology), pvalues, q))
    for j in range(mem):
        beta = rho[j] * jnp.sum(Y[j] * r)
        r = r + (alpha[j] - beta) * S[j]
    fallback = _project(lam, linalg.quaternion_solve(vertex_pattern(mesh.topology), pvalues, g))
    descent = jnp.sum(g * r) > 0
    direction = -jnp.where(descent, r, fallback)
    return direction, -jnp.sum(g * direction)


# -- output: vertices from λ, and distortion metrics ---------------------------------------------
def integrate_lambda(mesh: Mesh, lam: Float[Array, "V 4"], *, placement: str = "area"):
    """Vertices of the spin transformation by λ: edges by Eq. (4.6), then the Poisson problem (4.8).

    As :func:`qsa_jax.spin_transform` does after its eigensolve: ``C f̃ = b`` with the cotangent
    matrix (constants projected out, one vertex pinned), then placed.

    Parameters
    ----------
    mesh : Mesh
    lam : (V, 4) any λ (not necessarily an eigenvector)
    placement : {"area", "none"} — source centroid and total area, or the raw (zero-mean) solution.

    Returns
    -------
    vertices : (V, 3)
    poisson_residual : ``sqrt(Σ w |df̃ − ẽ|² / Σ w |ẽ|²)``, the integrability defect of Eq. 4.7.

    Example
    -------
    >>> x, res = integrate_lambda(mesh, jnp.tile(jnp.array([1., 0, 0, 0]), (V, 1)))  # doctest: +SKIP
    >>> bool(jnp.allclose(x, mesh.vertices))  # doctest: +SKIP
    True
    """
    if placement not in ("area", "none"):
        raise ValueError(f"placement must be 'area' or 'none', not {placement!r}")
    lam = jnp.asarray(lam, jnp.float64)
    if lam.shape != (mesh.n_vertices, 4):
        raise ValueError(f"lam must have shape {(mesh.n_vertices, 4)}, got {lam.shape}")
    return _integrate_lambda(mesh, lam, placement=placement)


def naive_isometric_transform(mesh: Mesh, rho, **spin_options):
    """The naive isometric transformation of Sec. 7.1: ``λ⁽ⁱ⁾ = M⁻¹ λ``, ``M = diag(|λ_i|)``.

    The plain spin transformation's eigenvector is normalised vertex-wise and integrated
    (Eq. 4.6 + Poisson 4.8). Sec. 7.1 shows this λ⁽ⁱ⁾ belongs to no ρ-valid E.

    Parameters
    ----------
    mesh : Mesh
    rho : (V,) curvature potential
    **spin_options : passed to :func:`qsa_jax.spin_transform`

    Returns
    -------
    vertices : (V, 3), lam : (V, 4) unit quaternions, spin : the plain :class:`SpinResult`.

    Example
    -------
    >>> x, lam, plain = naive_isometric_transform(mesh, rho)  # doctest: +SKIP
    """
    plain = spin_transform(mesh, rho, **spin_options)
    lam = _retract(plain.lam)
    x, _ = integrate_lambda(mesh, lam)
    return x, lam, plain


def isometric_distortion(source: Mesh, deformed) -> dict[str, float]:
    """Isometric and conformal distortion of a deformed copy of ``source`` (same faces).

    Definitions: ``deformed`` is first aligned onto the source by the M_V-weighted similarity
    (Umeyama / :func:`qsa_jax.fit.procrustes_align`: rotation, translation, *scale s*). Then,
    over the topology's unique edges and the faces,

    * ``edge_mean``, ``edge_max``: mean and max of ``|s ℓ_e / ℓ⁰_e − 1|``;
    * ``area_mean``, ``area_max``: mean and max of ``|s² A_t / A⁰_t − 1|``;
    * ``angle_mean_deg``: mean ``|Δ corner angle|`` in degrees (conformal distortion; invariant
      under similarity);
    * ``scale``: the similarity scale s.

    An isometry (rigid motion) gives 0 everywhere; a global scaling too.

    Parameters
    ----------
    source : Mesh
    deformed : Mesh with the same topology, or (V, 3) positions

    Returns
    -------
    dict

    Raises
    ------
    MeshError : ``deformed`` has another shape or other faces.
    HealthError : a distortion is not finite (NaN/inf positions, degenerate faces).

    Example
    -------
    >>> isometric_distortion(mesh, 2.0 * mesh.vertices)["edge_mean"]  # doctest: +SKIP
    0.0
    """
    x = deformed.vertices if isinstance(deformed, Mesh) else jnp.asarray(deformed, jnp.float64)
    if x.shape != source.vertices.shape:
        raise MeshError(f"deformed has shape {x.shape}, the source {source.vertices.shape}")
    if isinstance(deformed, Mesh) and deformed.topology != source.topology:
        raise MeshError("deformed must have the source's connectivity (identical faces)")
    out = {k: float(v) for k, v in _distortion(source, Mesh(x, source.topology, validate=False)).items()}
    bad = [k for k, v in out.items() if not np.isfinite(v)]
    if bad:
        raise linalg.HealthError(f"distortion is not finite ({', '.join(bad)}): the deformed "
                                 "mesh has NaN/inf vertices or degenerate (zero-area) faces; "
                                 "check the positions passed as deformed")
    return out


@jax.jit
def _distortion(source: Mesh, moved: Mesh):
    _, (s, _, _) = procrustes_align(moved.vertices, source.vertices, vertex_areas(source))
    edge = jnp.abs(s * edge_lengths(moved) / edge_lengths(source) - 1.0)
    area = jnp.abs(s**2 * face_areas(moved) / face_areas(source) - 1.0)
    angle = jnp.abs(corner_angles(moved) - corner_angles(source))
    return dict(edge_mean=jnp.mean(edge), edge_max=jnp.max(edge), area_mean=jnp.mean(area),
                area_max=jnp.max(area), angle_mean_deg=jnp.degrees(jnp.mean(angle)), scale=s)


# -- the AIAP solver ------------------------------------------------------------------------------
class AIAPResult(eqx.Module):
    """Output of :func:`aiap_spin_transform`.

    Attributes
    ----------
    vertices : (V, 3) the transformed surface (source centroid and total area).
    lam : (V, 4) unit quaternions, canonical gauge (M_V-mean real positive).
    rho : (V,) the optimal potential ρ′ (including its free constant).
    rho_target : (V,) the target, normalised as used.
    objective, energy, misfit : the final objective of the formulation, its first term and
        its unweighted misfit term. "sphere": ``λᵀE(ρ′)λ`` and ``‖Π(ρ′ − ρ)‖²_{M_V}``;
        "potential": ``Var(log|λ(ρ′)|²)`` and ``‖Π(ρ′ − ρ)‖²/‖Πρ‖²``.
    weight : w; formulation : "potential" or "sphere"; solver : "newton_cg", "lbfgs", "newton".
    steps : solver iterations; evaluations : objective evaluations (rejected trials and line
        searches included).
    converged : stopped on a tolerance; reason : "energy", "gradient", "tolerance",
        "max_steps", "line_search" or "failed".
    metrics : :func:`isometric_distortion` of ``vertices`` plus ``rho_misfit``
        (``‖Π(ρ′ − ρ)‖/‖Πρ‖`` in M_V), ``rho_achieved_misfit`` (the same for the half-density
        change the output shape actually has, Eq. 3.6), ``integrability_energy``
        (``min_c λᵀE(ρ′ + c)λ`` of the unit output λ), ``conformal_variance`` (``Var log|λ|²``
        of the optimised λ before normalisation; 0 for "sphere") and ``poisson_residual``
        (Eq. 4.7).
    history : list of ``(step, seconds, objective)``.
    seconds : wall time of the optimisation.
    spin_vertices : "potential" only: the exact spin transformation by ρ′ (before the final
        vertex-wise normalisation of λ).
    shift : "newton_cg" only: ``−σ`` of the last eigensolve, whose factor of ``E(ρ′) − σM_V``
        a solve started from this result (``init=``) reuses.
    """

    vertices: np.ndarray
    lam: np.ndarray
    rho: np.ndarray
    rho_target: np.ndarray
    objective: float
    energy: float
    misfit: float
    weight: float
    formulation: str
    solver: str
    steps: int
    evaluations: int
    converged: bool
    reason: str
    metrics: dict
    history: list
    seconds: float
    spin_vertices: np.ndarray | None = eqx.field(repr=False, default=None)
    shift: float | None = eqx.field(repr=False, default=None)
    topology: object = eqx.field(repr=False, default=None, static=True)

    @property
    def mesh(self) -> Mesh:
        """The transformed surface as a :class:`Mesh` with the source's connectivity."""
        return Mesh(self.vertices, self.topology, validate=False)

    @property
    def method(self) -> str:
        """Deprecated name of :attr:`formulation`."""
        return self.formulation

    @property
    def iterations(self) -> int:
        """Deprecated name of :attr:`steps`."""
        return self.steps


def _initial_lambda(mesh: Mesh, init, rho_target):
    V = mesh.n_vertices
    if isinstance(init, str):
        if init == "ones":
            return jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (V, 1))
        if init == "naive":
            return _retract(spin_transform(mesh, rho_target, normalize="none").lam)
        raise ValueError(f"init must be 'naive', 'ones' or a (V, 4) array, not {init!r}")
    lam = jnp.asarray(init, jnp.float64)
    if lam.shape != (V, 4):
        raise ValueError(f"init must have shape {(V, 4)}, got {lam.shape}")
    norms = np.asarray(jnp.linalg.norm(lam, axis=1))
    if not np.all(np.isfinite(norms)) or norms.min() == 0:
        raise ValueError("init has zero, NaN or infinite quaternions")
    return _retract(lam)


def _relative(mesh, z, ref, mean_free):
    """``‖Π z‖ / ‖Π ref‖`` in M_V; the absolute ``‖Π z‖`` when ``Π ref = 0``."""
    num = _misfit(mesh, z, jnp.zeros_like(z), mean_free)
    den = _misfit(mesh, ref, jnp.zeros_like(ref), mean_free)
    return jnp.sqrt(jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), num))


@functools.partial(jax.jit, static_argnames=("mean_free", "exact"))
def _finish(mesh: Mesh, run_lam, rho, rho_t, mean_free: bool, exact: bool):
    """An :class:`AIAPResult`'s arrays and metrics in one dispatch: ``(λ, vertices,
    spin_vertices, metrics)``, λ the solver's normalised vertex-wise and integrated (the step of
    Sec. 7.1); with ``exact``, ``spin_vertices`` integrates the solver's λ itself (else None)."""
    lam = canonical_eigenvector(vertex_areas(mesh), _retract(run_lam))
    x, poisson_res = integrate_lambda(mesh, lam)
    out = Mesh(x, mesh.topology, validate=False)
    achieved = normalize_rho(mesh, half_density_potential(mesh, out),
                             normalize="mean" if mean_free else "none")
    metrics = dict(_distortion(mesh, out), rho_misfit=_relative(mesh, rho - rho_t, rho_t, mean_free),
                   rho_achieved_misfit=_relative(mesh, achieved - rho_t, rho_t, mean_free),
                   integrability_energy=_integrability_free_constant(mesh, lam, rho),
                   conformal_variance=_log_conformal_variance(mesh, run_lam),
                   poisson_residual=poisson_res)
    spin_x = integrate_lambda(mesh, run_lam)[0] if exact else None
    return lam, x, spin_x, metrics


_FORMULATIONS = ("potential", "sphere")
_SOLVERS = {"potential": ("newton_cg", "lbfgs", "newton"), "sphere": ("lbfgs",)}
# relative residual of the inner CG of "newton_cg" (an inexact Gauss–Newton step)
_CG_TOL = 0.03
# eigensolver tolerance of "newton_cg"'s trials (relative residual, as spin_transform's tol;
# 1e-10 took 11 % more solves on the wolf for the same optimum to 7 digits)
_EIGEN_TOL = 1e-8
# ... and of a trial whose factor will not serve the next K (its shift far below the new γ): it
# only decides acceptance, and an accepted one is refined at a reusable shift. Saves 11 of 137
# solves on the wolf's cold solve (docs/aiap.md)
_LOOSE_TOL = 1e-4
# "newton_cg" is in its local phase where a step's predicted decrease is below this fraction of
# the objective: there it adds the exact curvature along ρ′'s constant (docs/aiap.md). Farther
# out that curvature shortens the steps: the constant direction flattens away from the optimum.
_LOCAL = 0.1
# CG steps spent at most on certifying "nothing left" near an optimum (each two solves): one or
# two decide it on the wolf, where the CG of a step takes 4–11
_CERTIFY_STEPS = 3
# ... and only where the first, CG-free bound is within this factor of the threshold (2–6 at the
# wolf's optima, above 70 after a change of weight)
_CERTIFY_RANGE = 20.0


@linalg.error_boundary
@renamed(method="formulation", ftol="tol", max_iter="max_steps")
def aiap_spin_transform(
    mesh: Mesh,
    rho_target,
    *,
    weight: float | None = None,
    formulation: str | None = None,
    solver: str | None = None,
    normalize: str = "mean",
    init="naive",
    tol: float | None = None,
    gtol: float = 1e-12,
    atol: float = 1e-20,
    max_steps: int | None = None,
    history_size: int = 10,
    precondition_shift: float = 10.0,
    eigen_weight: float = 1e4,
    spin_options: dict | None = None,
    progress: Callable | None = None,
) -> AIAPResult:
    """As-isometric-as-possible spin transformation towards ``rho_target`` (Ch. 7, Sec. 7.4).

    Two formulations (the module docstring has the derivations):

    ``formulation="potential"`` (default) — **exact spin transformations, most isometric ρ′.**
    The thesis' problem (7.3) without the relaxation: minimise ``‖|λ⁽ⁱ⁾|_el − 1‖`` over
    ρ′-valid matrices, which are exactly the ``E(ρ′)`` — so parameterise by ρ′ itself::

        J(ρ′) = Var_{M_V}(log |λ(ρ′)|²) + w ‖Π(ρ′ − ρ)‖²_{M_V} / ‖Πρ‖²_{M_V}

    with λ(ρ′) the eigenvector of the spin transformation by ρ′ (``E λ = γ M_V λ``): the first
    term is the spread of the conformal factor ``|λ|⁴`` (Thm 3.2; 0 iff the transformation is
    isometric up to a global scale), the second the relative ρ-misfit. Every iterate is
    integrable by construction (ρ-valid, Def. 7.1). ``solver="newton_cg"`` (default): reduced
    Gauss–Newton in ρ′ with matrix-free CG steps (implicit eigenvector derivatives, one
    factorisation per step); ``"lbfgs"``: optimistix L-BFGS on ``√(M_V) ρ′`` with gradients
    through the eigensolver; ``"newton"``: joint sparse Gauss–Newton in ``(ρ′, λ, γ)``, each
    iterate projected onto the exact eigenvector. The output is the final λ(ρ′) normalised vertex-wise and integrated (the
    step of Sec. 7.1, now on a λ that is already nearly unit); ``spin_vertices`` holds the
    exact spin transformation by ρ′.

    ``formulation="sphere"`` — **unit λ, relaxed integrability** (★): minimise
    ``‖(D − R(ρ′))λ‖²_{M_F} + w ‖Π(ρ′ − ρ)‖²_{M_V}`` over ``λ ∈ ∏S³`` and ρ′ (ρ′ eliminated by
    one sparse solve per λ, :func:`optimal_potential`), by a preconditioned Riemannian L-BFGS.
    Fast, isometric by construction — but the least-squares compromise between the Dirac
    equation and ρ shrinks the deformation (README, "As-isometric-as-possible spin
    transformations").

    Parameters
    ----------
    mesh : Mesh, one connected genus-0 surface: closed (Thm 3.1), or with holes (natural
        boundary conditions as in :func:`qsa_jax.spin_transform`; ``docs/aiap.md`` says what
        is preserved there).
    rho_target : (V,) target curvature potential (e.g. :func:`qsa_jax.fit.half_density_potential`).
    weight : w > 0, scale-free. Default 10 ("potential": ρ′ within a few % of ρ; on the TOSCA
        poses w = 3–30 all land close to the true pose) or 1 ("sphere").
    formulation : {"potential", "sphere"}
    solver : "potential": {"newton_cg", "lbfgs", "newton"} (default "newton_cg"; all three
        reach the same quality on the TOSCA poses, measurements in ``docs/aiap.md``);
        "sphere": "lbfgs".
    normalize : {"mean", "none"} — "mean" removes ρ's M_V-mean and leaves ρ′ a free constant
        (the eigenvalue shift γ, footnote 24).
    init : "sphere": "naive" (the plain spin transformation's λ normalised vertex-wise,
        Sec. 7.1), "ones" (λ ≡ 1) or a (V, 4) array of λ. "potential": a (V,) starting ρ′
        (any string: start from ρ′ = ρ). Either: an :class:`AIAPResult` of this mesh, to
        continue from its λ or ρ′ (``"newton_cg"`` then reuses its last factorisation and, for
        the result of the last solve, its end state and Gauss–Newton system, as
        :func:`aiap_tradeoff` does between weights).
    tol : stop when the relative decrease of the objective falls below tol ("newton_cg" also
        when the model's predicted decrease does, or a Gauss–Radau bound on what it can still
        give; "newton": once; L-BFGS: for two iterations).
        Default 1e-3 "newton_cg", 1e-6 "newton", 1e-7 "lbfgs", 1e-9 "sphere".
    gtol : "sphere": stop when ``⟨g, H₀ g⟩ ≤ gtol · objective`` (preconditioned gradient).
    atol : "sphere": stop when the objective is below atol (exact solutions, e.g. ρ = 0);
        "lbfgs": optimistix ``atol`` (at least 1e-12).
    max_steps : iteration cap (default 30 "newton_cg" and "newton", 300 "lbfgs", 500
        "sphere"); then
        ``converged=False``.
    history_size : "sphere": L-BFGS memory.
    precondition_shift : "sphere": σ·area of the preconditioner ``2(E(ρ′) + σM_V)``.
    eigen_weight : "newton": the weight ``s`` of the (relatively scaled) eigen equations in
        the step; larger is closer to the exact reduced Gauss–Newton step.
    spin_options : "lbfgs", "newton": options of :func:`qsa_jax.spin_transform` (``tol``, ...).
    progress : None, True or callable ``(Progress)``: each step, with ``step``, ``seconds``
        since the start and ``value`` (the objective).
    method, ftol, max_iter : deprecated names of ``formulation``, ``tol``, ``max_steps`` (0.1),
        accepted with a DeprecationWarning.

    Returns
    -------
    AIAPResult

    Raises
    ------
    MeshError : not one connected genus-0 surface (several components, handles,
        unreferenced vertices, a closed surface with inward normals).
    ValueError : bad ρ (length, NaN), weight ≤ 0, or an unknown option.

    Example
    -------
    >>> out = aiap_spin_transform(source, half_density_potential(source, target))  # doctest: +SKIP
    >>> out.metrics["edge_mean"] < 0.05  # doctest: +SKIP
    True
    """
    formulation = "potential" if formulation is None else formulation
    progress = progress_callback(progress, legacy=lambda e: (e.step, e.seconds, e.value))
    if formulation not in _FORMULATIONS:
        raise ValueError(f"formulation must be one of {_FORMULATIONS}, not {formulation!r}")
    solver = solver or _SOLVERS[formulation][0]
    if solver not in _SOLVERS[formulation]:
        raise ValueError(f"solver for formulation={formulation!r} must be one of "
                         f"{_SOLVERS[formulation]}, not {solver!r}")
    if normalize not in ("mean", "none"):
        raise ValueError(f"normalize must be 'mean' or 'none', not {normalize!r}")
    if weight is None:
        weight = 10.0 if formulation == "potential" else 1.0
    defaults = {"newton_cg": (1e-3, 30), "newton": (1e-6, 30), "lbfgs": (1e-7, 300),
                "sphere": (1e-9, 500)}
    key = "sphere" if formulation == "sphere" else solver
    tol = defaults[key][0] if tol is None else tol
    max_steps = defaults[key][1] if max_steps is None else max_steps
    if not np.isfinite(weight) or weight <= 0:
        raise ValueError(f"weight must be positive and finite, got {weight}")
    for name, value in (("tol", tol), ("gtol", gtol), ("atol", atol),
                        ("precondition_shift", precondition_shift),
                        ("eigen_weight", eigen_weight)):
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be non-negative and finite, got {value}")
    if int(max_steps) < 0 or int(history_size) < 1:
        raise ValueError("max_steps must be ≥ 0 and history_size ≥ 1")
    # holes are allowed as in spin_transform (natural boundary conditions, docs/boundary.md;
    # what holds there: docs/aiap.md); handles are not
    mesh = require_surface(as_mesh(mesh), "an as-isometric-as-possible spin transformation")
    if mesh.topology.genus != 0:
        raise MeshError(f"an as-isometric-as-possible spin transformation needs a genus-0 "
                        f"surface (holes allowed), but its genus is {mesh.topology.genus}; use a "
                        "surface without handles, or choose another mesh.")
    mean_free = normalize == "mean"
    rho_t = normalize_rho(mesh, check_rho(mesh, rho_target), normalize=normalize)
    weight = float(weight)
    start_shift, certify_first, continued = None, False, None
    if isinstance(init, AIAPResult):  # continue a previous solve
        if init.vertices.shape != mesh.vertices.shape:
            raise ValueError(f"init is a result for {init.vertices.shape[0]} vertices, the mesh "
                             f"has {mesh.n_vertices}")
        start_shift = init.shift if init.solver == solver == "newton_cg" else None
        # the same problem continued: its optimum may be reached already (a new weight moves it)
        certify_first = start_shift is not None and init.weight == weight
        if start_shift is not None:
            continued = _LAST_END.get(_end_key(mesh, init.rho, mean_free))
        init = init.lam if formulation == "sphere" else init.rho
    if formulation == "sphere":
        lam0 = _initial_lambda(mesh, init, rho_t)
        run = _solve_sphere(mesh, rho_t, lam0, weight, mean_free, float(tol), float(gtol),
                            float(atol), int(max_steps), int(history_size),
                            float(precondition_shift), progress)
    else:
        if isinstance(init, str):
            if init not in ("naive", "ones", "target"):
                raise ValueError(f"init must be 'target' or a (V,) array for formulation="
                                 f"'potential', not {init!r}")
            rho0 = rho_t
        else:
            rho0 = check_rho(mesh, init)
        options = dict(spin_options or {})
        if solver == "newton_cg":
            if set(options) - {"normalize"}:
                raise ValueError(f"spin_options {sorted(set(options) - {'normalize'})} apply to "
                                 "solver='lbfgs' and 'newton'; 'newton_cg' runs its own "
                                 "eigensolves (tol 1e-10)")
            run = _solve_potential_newton_cg(mesh, rho_t, rho0, weight, mean_free, float(tol),
                                             int(max_steps), _CG_TOL, progress, start_shift,
                                             certify_first, continued)
            _LAST_END.clear()
            if run["end"] is not None:
                _LAST_END[_end_key(mesh, run["rho"], mean_free)] = run["end"]
        elif solver == "newton":
            run = _solve_potential_newton(mesh, rho_t, rho0, weight, mean_free, float(tol),
                                          int(max_steps), float(eigen_weight), options, progress)
        else:
            run = _solve_potential(mesh, rho_t, rho0, weight, mean_free, float(tol),
                                   float(atol), int(max_steps), options, progress)
    if not np.isfinite(run["objective"]):
        raise linalg.HealthError("the AIAP objective became NaN/inf: check that the mesh has no "
                                 "degenerate faces and that ρ is finite and of moderate size")

    rho = run["rho"]
    exact = solver == "newton_cg"  # its exact spin transformation is integrated here too
    lam, x, spin_x, metrics = jax.device_get(_finish(
        mesh, jnp.asarray(run["lam"]), jnp.asarray(rho), rho_t, mean_free, exact))
    metrics = {k: float(v) for k, v in metrics.items()}
    bad = [k for k, v in metrics.items() if not np.isfinite(v)]
    if bad:
        raise linalg.HealthError(f"the AIAP result is not finite ({', '.join(bad)}): a degenerate "
                                 "output mesh; try a larger weight or a smaller ρ")
    return AIAPResult(
        vertices=np.asarray(x), lam=np.asarray(lam), rho=np.asarray(rho),
        rho_target=np.asarray(rho_t), objective=float(run["objective"]),
        energy=float(run["energy"]), misfit=float(run["misfit"]), weight=weight,
        formulation=formulation, solver=solver, steps=int(run["iterations"]),
        evaluations=int(run["evaluations"]), converged=bool(run["converged"]),
        reason=run["reason"], metrics=metrics, history=run["history"],
        seconds=float(run["seconds"]), spin_vertices=spin_x if exact else run.get("spin_vertices"),
        shift=run.get("shift"), topology=mesh.topology)


# The end of the last "newton_cg" solve, where it built its Gauss–Newton system at its final ρ′:
# (state, system). A solve continued from that result (init=, as aiap_tradeoff does between
# weights) starts from them instead of a new eigensolve and Jacobian at the same ρ′.
_LAST_END: dict = {}


def _end_key(mesh: Mesh, rho, mean_free: bool) -> str:
    return value_digest(np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(rho),
                        np.asarray(mean_free))


@jax.jit
def _integrability_free_constant(mesh: Mesh, lam, rho):
    """``min_c λᵀ E(ρ + c) λ``: the integrability defect with the eigenvalue shift absorbed."""
    r = _face_residual(mesh, lam, rho)
    b = jnp.sum(lam[mesh.faces], axis=1) / 3.0  # (R(1) λ)_t
    a = face_areas(mesh)[:, None]
    c = jnp.sum(a * r * b) / jnp.sum(a * b * b)
    return jnp.sum(a * (r - c * b) ** 2)


def _log_conformal_variance(mesh: Mesh, lam):
    """``Var_{M_V}(log |λ|²)``: 0 iff the conformal factor ``|λ|⁴`` is constant (Thm 3.2)."""
    m = vertex_areas(mesh)
    u = jnp.log(jnp.sum(lam**2, axis=-1))
    u = u - jnp.sum(m * u) / jnp.sum(m)
    return jnp.sum(m * u**2) / jnp.sum(m)


@functools.lru_cache(maxsize=16)
def _potential_loss(mean_free: bool, spin_items: tuple):
    """The objective (P) as ``fn(z, args) -> (value, (energy, misfit))``, one object per options
    (so that the jitted solver steps are compiled once per topology and options)."""
    spin_options = dict(spin_items)

    def fn(z, args):
        mesh, rho_t, weight, sqrt_m, ref = args
        rho = z / sqrt_m
        lam = spin_transform(mesh, rho, **spin_options).lam
        energy = _log_conformal_variance(mesh, lam)
        misfit = _misfit(mesh, rho, rho_t, mean_free) / ref
        return energy + weight * misfit, (energy, misfit)

    return fn


@functools.lru_cache(maxsize=16)
def _lbfgs_stepper(rtol: float, atol: float):
    import equinox as eqx
    import optimistix as optx

    solver = optx.LBFGS(rtol=rtol, atol=atol)
    return solver, eqx.filter_jit(solver.step), eqx.filter_jit(solver.terminate)


def _solve_potential(mesh, rho_t, rho0, weight, mean_free, ftol, atol, max_iter, spin_options,
                     progress):
    """L-BFGS (optimistix, stepped by hand) on (P) in half-density coordinates z = √m ρ′."""
    import optimistix as optx

    spin_options.setdefault("normalize", "none")
    fn = _potential_loss(mean_free, tuple(sorted(spin_options.items())))
    solver, step, terminate = _lbfgs_stepper(ftol, max(atol, 1e-12))
    sqrt_m = jnp.sqrt(vertex_areas(mesh))
    ref = float(_misfit(mesh, rho_t, jnp.zeros_like(rho_t), mean_free))
    args = (mesh, rho_t, jnp.asarray(weight), sqrt_m, jnp.asarray(ref if ref > 0 else 1.0))
    z = sqrt_m * rho0
    scalar = jax.ShapeDtypeStruct((), jnp.float64)
    tags, options = frozenset(), {}
    start = time.perf_counter()
    state = solver.init(fn, z, args, options, scalar, (scalar, scalar), tags)
    history, accepted, small, reason, f_prev = [], -1, 0, "max_steps", None
    steps = 0
    for steps in range(1, max_iter + 1):
        z, state, _ = step(fn, z, args, options, state, tags)
        done, result = terminate(fn, z, args, options, state, tags)
        n = int(state.num_accepted_steps)
        if n > accepted:  # a new accepted iterate: state.f_info.f is its objective
            accepted, f = n, float(state.f_info.f)
            history.append((n, time.perf_counter() - start, f))
            if progress:
                progress(Progress("aiap", "step", step=history[-1][0], seconds=history[-1][1], value=history[-1][2]))
            if f_prev is not None:
                small = small + 1 if (f_prev - f) <= ftol * abs(f_prev) else 0
            f_prev = f
        if bool(done):
            reason = "tolerance" if result == optx.RESULTS.successful else "failed"
            break
        if small >= 2:
            reason = "energy"
            break
    value, (energy, misfit) = fn(z, args)
    rho = z / sqrt_m
    spin = spin_transform(mesh, rho, **spin_options)
    return dict(lam=spin.lam, rho=rho, objective=float(value), energy=float(energy),
                misfit=float(misfit), iterations=max(accepted, 0), evaluations=steps,
                converged=reason in ("tolerance", "energy"), reason=reason, history=history,
                seconds=time.perf_counter() - start, spin_vertices=np.asarray(spin.vertices))


# -- "potential" by joint Gauss–Newton ------------------------------------------------------------
def _eigen_rows(rho, lam, gamma, mesh: Mesh, mass, s):
    """``s (E(ρ′)λ − γ M_V λ)_i / √m_i``: the eigen equation, relatively weighted (V, 4)."""
    return s * spin_eigen_defect(mesh, rho[:, 0], lam, gamma, mass) / jnp.sqrt(mass)[:, None]


@jax.jit
def _joint_residual(rho, lam, gamma, k, mesh: Mesh, rho_t, mass, scales):
    """Local residuals of (P) and of the eigen equation in ρ′ (V, 1), λ (V, 4), γ and k.

    Row i: ``[a √m_i log|λ_i|², b √m_i (ρ′_i − ρ_i − k), s (E(ρ′)λ − γ M_V λ)_i / √m_i]``.
    With ``a = 1/√Σm`` the first block's squared norm, minimised over λ's free scale, is
    ``Var_{M_V}(log|λ|²)``; with ``b² = w / ‖Πρ‖²`` the second's, minimised over k, is the
    weighted misfit of (P).
    """
    a, b, s = scales[0], scales[1], scales[2]
    root = jnp.sqrt(mass)
    conformal = a * root * jnp.log(jnp.sum(lam**2, axis=1))
    misfit = b * root * (rho[:, 0] - rho_t - k)
    return jnp.concatenate([conformal[:, None], misfit[:, None],
                            _eigen_rows(rho, lam, gamma, mesh, mass, s)], axis=1)


@jax.jit
def _analytic_blocks(rho, lam, gamma, mesh: Mesh, mass, scales):
    """Jacobian blocks that need no differentiation: conformal rows in λ, eigen rows in λ, γ."""
    a, s = scales[0], scales[2]
    t = mesh.topology
    root = jnp.sqrt(mass)
    conformal = (2 * a * root / jnp.sum(lam**2, axis=1))[:, None] * lam  # (V, 4)
    diagonal = jnp.asarray(t.pattern_rows == t.pattern_cols)[:, None, None] * jnp.eye(4)
    shift = gamma * mass[t.pattern_rows][:, None, None] * diagonal
    blocks = quat.left_matrix(spin_matrix_blocks(mesh, rho[:, 0])) - shift
    eigen = (s / root[t.pattern_rows])[:, None, None] * blocks  # (P, 4, 4): ∂ rows i / ∂ λ_j
    return conformal, eigen, -(s * root)[:, None] * lam  # the last: eigen rows in γ


def _joint_jacobian(state, mesh: Mesh, rho_t, mass, scales, mean_free):
    """Residual (6V,) and sparse Jacobian in ``(ρ′_i, λ_i)`` vertex-major, then γ, k.

    Every block is closed-form: the λ- and γ-columns (``E`` is linear in λ: its blocks' real
    form ``L(E_ij)``, Eq. 4.1) and the ρ′-columns of the eigen rows, ``B = ∂(E(ρ′)λ)/∂ρ′``
    (:func:`qsa_jax._eigen_tangent.rho_jacobian`) scaled as the rows.
    """
    V = mesh.n_vertices
    t = mesh.topology
    rho = state["rho"][:, None]
    lam, gamma = state["lam"], state["gamma"]
    value = _joint_residual(rho, lam, gamma, state["k"], mesh, rho_t, mass, scales)
    d_rho = rho_jacobian(mesh, state["rho"], lam).tocoo()  # rows i*4 + c, cols j
    d_rho.data = d_rho.data * np.asarray(scales[2] / jnp.sqrt(mass))[d_rho.row // 4]  # _eigen_rows
    conformal, eigen, d_gamma = (np.asarray(v) for v in _analytic_blocks(
        rho, lam, gamma, mesh, mass, scales))
    b_root = np.asarray(scales[1] * jnp.sqrt(mass))
    vid = np.arange(V)
    rr, cc = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    pr, pc = t.pattern_rows[:, None, None], t.pattern_cols[:, None, None]
    rows = [np.repeat(6 * vid, 4), 6 * vid + 1, (6 * pr + 2 + rr).ravel(),
            6 * (d_rho.row // 4) + 2 + d_rho.row % 4, (6 * vid[:, None] + 2 + np.arange(4)).ravel()]
    cols = [(5 * vid[:, None] + 1 + np.arange(4)).ravel(), 5 * vid, (5 * pc + 1 + cc).ravel(),
            5 * d_rho.col, np.full(4 * V, 5 * V)]
    vals = [conformal.ravel(), b_root, eigen.ravel(), d_rho.data, d_gamma.ravel()]
    if mean_free:
        rows.append(6 * vid + 1)
        cols.append(np.full(V, 5 * V + 1))
        vals.append(-b_root)
    J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(6 * V, 5 * V + 2))
    return np.asarray(value).reshape(-1), J


@functools.partial(jax.jit, static_argnames="mean_free")
def _project_state(mesh: Mesh, lam, rho, rho_t, weight, ref, mean_free: bool):
    """λ at the optimal scale (M_V-mean of log|λ|² zero), the optimal k, and (P) with parts."""
    m = vertex_areas(mesh)
    u = jnp.log(jnp.sum(lam**2, axis=1))
    lam = lam * jnp.exp(-0.25 * jnp.sum(m * u) / jnp.sum(m))
    k = jnp.sum(m * (rho - rho_t)) / jnp.sum(m) if mean_free else jnp.zeros(())
    energy = _log_conformal_variance(mesh, lam)
    misfit = _misfit(mesh, rho, rho_t, mean_free) / ref
    return lam, k, energy + weight * misfit, energy, misfit


def _solve_potential_newton(mesh, rho_t, rho0, weight, mean_free, tol, max_steps, eigen_weight,
                            spin_options, progress):
    """Levenberg–Marquardt on the joint residuals, each trial projected onto λ(ρ′) exactly."""
    spin_options.setdefault("normalize", "none")
    start = time.perf_counter()
    V = mesh.n_vertices
    mass = vertex_areas(mesh)
    ref = float(_misfit(mesh, rho_t, jnp.zeros_like(rho_t), mean_free))
    ref = ref if ref > 0 else 1.0
    wt = jnp.asarray(weight)

    def exact(rho):
        spin = spin_transform(mesh, rho, **spin_options)
        lam, k, f, energy, misfit = _project_state(mesh, spin.lam, rho, rho_t, wt, ref,
                                                   mean_free)
        return dict(rho=rho, lam=lam, gamma=spin.eigenvalue, k=k, f=float(f),
                    energy=float(energy), misfit=float(misfit))

    state = exact(jnp.asarray(rho0))
    s = eigen_weight / float(eigen_row_norm(mesh, state["rho"], state["lam"],
                                            jnp.sqrt(mass)[:, None]))
    scales = jnp.array([1.0 / float(jnp.sqrt(jnp.sum(mass))), np.sqrt(weight / ref), s])
    normal_equations = DampedNormalEquations()
    history = [(0, time.perf_counter() - start, state["f"])]
    if progress:
        progress(Progress("aiap", "step", step=history[-1][0], seconds=history[-1][1], value=history[-1][2]))
    # Marquardt damping adapted between steps; within a step a backtracking line search
    # (spin solves only) instead of refactoring the normal equations for every trial
    mu, reason, steps, evaluations = 1e-3, "max_steps", 0, 1
    for steps in range(1, max_steps + 1):
        value, J = _joint_jacobian(state, mesh, rho_t, mass, scales, mean_free)
        # damp in the metric of the objective rows only (the s-weighted eigen rows would
        # freeze every column they touch), isotropic per λ_i (the gauge λ ↦ λq is a null space)
        damping = J[np.flatnonzero(np.arange(J.shape[0]) % 6 < 2)].power(2).sum(0).A1
        per_vertex = damping[:5 * V].reshape(V, 5)
        per_vertex[:, 1:] = per_vertex[:, 1:].sum(1, keepdims=True)
        normal_equations.linearize(J, value, damping=damping)
        d_rho = jnp.asarray(normal_equations.step(mu)[0:5 * V:5])
        alpha, trial, tries = backtrack(lambda a: exact(state["rho"] + a * d_rho), state["f"],
                                        6, 0.5)
        evaluations += tries
        if not trial["f"] < state["f"]:
            reason, steps = "line_search", steps - 1
            break
        mu = max(mu / 10, 1e-10) if alpha == 1.0 else min(mu * 10, 1e4)
        decrease = (state["f"] - trial["f"]) / max(abs(state["f"]), 1e-300)
        state = trial
        history.append((steps, time.perf_counter() - start, state["f"]))
        if progress:
            progress(Progress("aiap", "step", step=history[-1][0], seconds=history[-1][1], value=history[-1][2]))
        if decrease <= tol:
            reason = "energy"
            break
    spin_vertices = spin_transform(mesh, state["rho"], **spin_options).vertices
    return dict(lam=state["lam"], rho=state["rho"], objective=state["f"],
                energy=state["energy"], misfit=state["misfit"], iterations=steps,
                evaluations=evaluations, converged=reason in ("energy", "line_search"),
                reason=reason, history=history, seconds=time.perf_counter() - start,
                spin_vertices=np.asarray(spin_vertices))


# -- "potential" by reduced Gauss–Newton in ρ′ alone, matrix-free CG ------------------------------
@functools.partial(jax.jit, static_argnames="tol")
def _eigen_state(mesh: Mesh, rho, mass, x0, shift, tol: float = 1e-10):
    """Blocks of ``E(ρ′)``, its eigenpair ``E λ = γ M_V λ`` (Σ m|λ|² = 1, ``mass`` = M_V)
    started from ``x0`` (None: the eigensolver's automatic warm start) with ``E + shift·M_V``
    factored (NaN: the default shift), and ``u = log |λ|²``."""
    values = spin_matrix_blocks(mesh, rho)
    lam, gamma, info = linalg.smallest_eigenpair(vertex_pattern(mesh.topology), values, mass,
                                                 x0=x0, tol=tol, shift=shift)
    return values, lam, gamma, jnp.log(jnp.sum(lam**2, axis=1)), info.residual


@jax.jit
def _d2gamma_curvature(mesh: Mesh, v, lam):
    """``λᵀE″[v]λ = 2 Σ_t A_t |Σ_{i∈t} v_i λ_i / 3|²`` (E quadratic in ρ, Eq. 4.5)."""
    corners = jnp.sum(v[mesh.faces][..., None] * lam[mesh.faces], axis=1) / 3.0  # (R(v)λ)_t
    return 2.0 * jnp.sum(face_areas(mesh) * jnp.sum(corners**2, axis=1))


class _GaussNewtonSystem:
    """The Gauss–Newton matrix of (P) at ρ′, matrix-free, on the host.

    ``J = d log|λ|²/dρ′ = −2 diag(1/|λ|²) Λᵀ K B``: ``B = ∂(E(ρ′)λ)/∂ρ′`` and
    ``K = Q (E − σM_V)⁻¹ Qᵀ``, the implicit derivative of ``E λ = γ M_V λ`` (Eq. 4.4) on λ's
    complement (:class:`qsa_jax._eigen_tangent.EigenTangent`; the δγ and normalisation terms
    lie in ``{λs}``, which log|λ|² up to its mean ignores). Each product ``J v`` or ``Jᵀ y`` is
    one back-substitution.
    """

    def __init__(self, mesh: Mesh, rho, lam, gamma, values, mass, shift, c: float,
                 mean_free: bool):
        self.V = mesh.n_vertices
        self.mass = np.asarray(mass)
        self.lam = np.asarray(lam)
        self.lam2 = np.sum(self.lam**2, axis=1)
        self.c, self.mean_free = c, mean_free
        self.B = rho_jacobian(mesh, rho, lam)
        self.tangent = EigenTangent(mesh, lam, values, gamma, self.B, self.mass, "newton_cg",
                                    shift=shift)
        self._lam_c_conj = self.tangent.lam_c.conj()
        self.mesh, self.rho = mesh, jnp.asarray(rho)
        self._constant = self._energy_gradient = None

    def at_weight(self, c: float) -> "_GaussNewtonSystem":
        """This point's system for another misfit weight c: J, K and the constant's
        curvature depend on ρ′ alone, so they are shared, not rebuilt."""
        other = copy.copy(self)
        other.c = c
        return other

    def constant_curvature(self, u):
        """Along ρ′'s constant ``e``: ``(δλ, J e, δγ, dropped)`` with ``dropped`` the term
        ``Σ m (P u)(P u″)/Σm`` of the half curvature that Gauss–Newton leaves out.

        Near an optimum it is most of that curvature when the misfit ignores constants
        (``normalize="mean"``), so Gauss–Newton steps overshoot the constant.
        ``u″ = ∂²log|λ|²/∂c²`` comes from ``λ″ = −K(E″λ + 2(E′ − γ′m)λ′)``, E being quadratic in
        a constant (Eq. 4.5, ``E″ = 2R(1)†M_F R(1)``). Two back-substitutions, at the first
        call only (``u`` is this point's log|λ|²).
        """
        if self._constant is None:
            self._constant = self._constant_curvature(u)
        return self._constant

    def _constant_curvature(self, u):
        m, e = self.mass, np.ones(self.V)
        lam1 = self.dlam(e)
        u1 = 2.0 * np.sum(self.lam * lam1, axis=1) / self.lam2  # J e
        g1 = self.dgamma(e)
        e1_lam1, e2_lam = (np.asarray(y).ravel() for y in constant_derivatives(
            self.mesh, self.rho, jnp.asarray(self.lam), jnp.asarray(lam1)))  # E′λ′, E″λ
        rhs = e2_lam + 2.0 * (e1_lam1 - g1 * np.repeat(m, 4) * lam1.ravel())
        lam2 = -self.tangent.k(rhs.reshape(self.V, 4))
        u2 = 2.0 * (np.sum(lam1**2, axis=1) + np.sum(self.lam * lam2, axis=1)) / self.lam2 - u1**2
        pu = self._centre(np.asarray(u))
        return lam1, u1, g1, float(m @ (pu * self._centre(u2))) / m.sum()

    def nothing_left(self, u, g, augmented: bool, threshold: float) -> bool:
        """Whether the decrease ``gᵀH⁻¹g`` that the step's model still offers (``g`` half the
        gradient) is certified below ``threshold``: by a few CG steps with Gauss–Radau bounds
        (:func:`truncated_cg`), where a CG that computes the step would take many.

        Off ρ′'s constant, ``H ⪰ cM_V`` (the misfit; Gauss–Newton's part is PSD). With
        ``"mean"`` the constant is eliminated first: ``gᵀH⁻¹g = g_e²/k + g_rᵀS⁻¹g_r`` with
        ``k = eᵀHe``, the reduced gradient ``g_r = g − (He) g_e/k`` and the Schur complement
        ``S ⪰ cM_V`` on the mean-free ρ′, so ``(cM_V)⁻¹S`` has no eigenvalue below 1 — the
        Gauss–Radau node. ``augmented``: k with the exact curvature along the constant
        (:meth:`constant_curvature`), the model of the local phase. Without that elimination
        the constant's small curvature would leave the bounds loose.
        """
        m, c = self.mass, self.c
        offset, apply, rhs = 0.0, self.hessian, -g
        if self.mean_free:
            _, u1, _, dropped = self.constant_curvature(u)
            # H e from J e (the misfit ignores constants): one back-substitution, not hessian's two
            he = self.jtv(m * self._centre(u1)) / m.sum()
            k = float(m @ self._centre(u1)**2) / m.sum() + (max(dropped, 0.0) if augmented else 0)
            if not k > 0:
                return False
            ge = float(np.sum(g))

            def proj(x):  # a covector on the mean-free ρ′ (its M⁻¹-dual is mean-free)
                return x - m * (np.sum(x) / m.sum())
            b = proj(he)
            offset, rhs = ge**2 / k, proj(he * (ge / k) - g)
            apply = lambda v: proj(self.hessian(v)) - b * ((b @ v) / k)  # noqa: E731
        if offset + rhs @ (rhs / (c * m)) > _CERTIFY_RANGE * threshold:
            return False  # the first bound, far off: a step is due (as at a new weight)
        cg = truncated_cg(apply, rhs, 1.0 / (c * m), 0.0, _CERTIFY_STEPS, floor=1.0,
                          threshold=threshold - offset)
        return offset + cg.upper <= threshold

    def along_constant(self, u, g, delta, curvature: float, mu: float):
        """The step minimising the model with the exact curvature along ρ′'s constant ``e``
        (:meth:`constant_curvature`) over ``span{δ, e}``: ``(step, its δλ, its δγ, predicted
        decrease)``, or None where that model is not convex there. ``g`` is half the gradient
        and ``curvature`` is ``δᵀ(H + μcM)δ``. Three back-substitutions.
        """
        lam1, u1, g1, dropped = self.constant_curvature(u)
        if not dropped > 0:
            return None
        m, e = self.mass, np.ones(self.V)
        sm = m.sum()
        pu, pu1 = self._centre(np.asarray(u)), self._centre(u1)
        # the model in (a, b) for the step aδ + be: Gauss–Newton's 2×2 block plus the dropped term
        lam_delta = self.dlam(delta)
        jd = 2.0 * np.sum(self.lam * lam_delta, axis=1) / self.lam2  # J δ
        de = float(m @ (self._centre(jd) * pu1)) / sm
        dc = float(m @ delta) / sm  # δ's constant part
        damping = self.c * mu * np.array([[m @ delta**2, m @ delta], [m @ delta, sm]])
        model = (np.array([[curvature - damping[0, 0], de], [de, float(m @ pu1**2) / sm]])
                 + dropped * np.outer([dc, 1.0], [dc, 1.0]))
        half_grad = np.array([float(g @ delta), float(m @ (pu1 * pu)) / sm])
        damped = model + damping
        if not (damped[0, 0] > 0 and np.linalg.det(damped) > 0):
            return None
        ab = np.linalg.solve(damped, -half_grad)
        predicted = -(2.0 * half_grad @ ab + ab @ model @ ab)
        return (ab[0] * delta + ab[1] * e, ab[0] * lam_delta + ab[1] * lam1,
                ab[0] * self.dgamma(delta) + ab[1] * g1, float(predicted))

    def dlam(self, v):
        """``δλ = −K B v``."""
        return self.tangent.dlam(v)

    def dgamma(self, v) -> float:
        """``δγ = λᵀ (B v)`` (Σ m|λ|² = 1), the first-order change of the eigenvalue."""
        return float(np.sum(self.lam.ravel() * (self.B @ v)))

    def d2gamma(self, v, dlam) -> float:
        """``d²γ`` along v: ``λᵀ E″[v] λ + 2 λᵀ E′[v] δλ`` with ``δλ = −K B v`` (:meth:`dlam`).

        E is quadratic in ρ′ (Eq. 4.5, ``A = D − R(ρ′)``), so ``E″[v] = 2 R(v)†M_F R(v)`` and
        ``λᵀE″[v]λ = 2 Σ_t A_t |Σ_{i∈t} v_i λ_i / 3|²``; the second term is ``2 (B v)ᵀ δλ``
        (≤ 0: the eigenvector's turn lowers the eigenvalue). Cheap: δλ is the step's own.
        """
        return float(_d2gamma_curvature(self.mesh, jnp.asarray(v), jnp.asarray(self.lam))
                     + 2.0 * np.sum((self.B @ v) * np.asarray(dlam).ravel()))

    def jv(self, v):
        # ⟨λ_i, δλ_i⟩ in the complex form: the real part of conj(λ_c) δλ_c over vertex i's pair
        inner = (self._lam_c_conj * self.tangent.dlam_complex(v)).real.reshape(-1, 2).sum(axis=1)
        return 2.0 * inner / self.lam2

    def jtv(self, y):
        return self.tangent.dlam_adjoint_complex(np.repeat(2.0 * y / self.lam2, 2)
                                                 * self.tangent.lam_c)

    def _centre(self, x):
        return x - self.mass @ x / self.mass.sum()

    def gradient(self, u, z):
        """Half the gradient of (P): ``Jᵀ M P u / Σm + c M Π z``, ``z = ρ′ − ρ``."""
        m = self.mass
        z = self._centre(z) if self.mean_free else z
        if self._energy_gradient is None:  # weight-free: shared by at_weight's copies
            self._energy_gradient = self.jtv(m * self._centre(np.asarray(u))) / m.sum()
        return self._energy_gradient + self.c * m * z

    def hessian(self, v, mu: float = 0.0):
        """``(JᵀMPJ/Σm + c ΠᵀM_VΠ + μ c M_V) v``."""
        m = self.mass
        pv = self._centre(v) if self.mean_free else v
        return self.jtv(m * self._centre(self.jv(v))) / m.sum() + self.c * m * (pv + mu * v)


# its CG and tangent maps make many small BLAS calls outside qsa_jax.linalg's host callbacks:
# single-threaded OpenBLAS as inside them (docs/numerics.md, "BLAS threads")
@limited()
def _solve_potential_newton_cg(mesh, rho_t, rho0, weight, mean_free, tol, max_steps, cg_tol,
                               progress, start_shift=None, certify_first=False, continued=None):
    """Levenberg–Marquardt on (P) in ρ′ alone: each step a truncated (Steihaug–Toint) CG on the
    Gauss–Newton system (Jacobian of log|λ|² by implicit differentiation), every trial an exact
    eigensolve started from the linearised eigenvector and shift-inverted just below the
    linearised γ, whose factor of ``E − σM_V`` then serves the next step's Jacobian.

    ``continued``: the ``end`` of a solve this one continues at ρ0, ``(state, system)``: its
    eigenpair and Gauss–Newton system, which depend on ρ′ alone, serve at this weight too."""
    start = time.perf_counter()
    m = vertex_areas(mesh)
    mass = np.asarray(m)
    ref = float(_misfit(mesh, rho_t, jnp.zeros_like(rho_t), mean_free))
    c = weight / (ref if ref > 0 else 1.0)

    def objective(rho, u):
        z = np.asarray(rho - rho_t)
        if mean_free:
            z = z - mass @ z / mass.sum()
        pu = np.asarray(u) - mass @ np.asarray(u) / mass.sum()
        energy = float(mass @ pu**2 / mass.sum())
        misfit = float(mass @ z**2) / (ref if ref > 0 else 1.0)
        return energy + weight * misfit, energy, misfit

    def evaluate(rho, x0, shift=None, loose=False):
        # a Python float either way: a NumPy scalar would compile _eigen_state once more
        values, lam, gamma, u, _ = _eigen_state(mesh, rho, m, x0, np.nan if shift is None
                                                else float(shift),
                                                _LOOSE_TOL if loose else _EIGEN_TOL)
        f, energy, misfit = objective(rho, u)
        return dict(rho=rho, values=values, lam=lam, gamma=gamma, u=u, f=f, energy=energy,
                    misfit=misfit, shift=shift, loose=loose)

    carried = None
    if continued is not None:  # the same ρ′: only f, which depends on the weight, is new
        state, carried = continued[0], continued[1].at_weight(c)
        state = dict(state, **dict(zip(("f", "energy", "misfit"),
                                       objective(state["rho"], state["u"]))))
    else:  # the eigensolver's own warm start, if any, and the factor of the solve continued
        state = evaluate(jnp.asarray(rho0), None, start_shift)
    history = [(0, time.perf_counter() - start, state["f"])]
    if progress:
        progress(Progress("aiap", "step", step=0, seconds=history[-1][1], value=state["f"]))
    # trust radius on ‖δ‖_{M_V}: Gauss–Newton steps past it can jump to another eigenvector branch
    radius = float(np.sqrt(ref)) if ref > 0 else 1.0
    mu, reason, steps, evaluations, cg_total = 1e-3, "max_steps", 0, 1, 0
    local = certify_first
    end = None  # (state, its system) where the loop stops at a state it built the system of
    for steps in range(1, max_steps + 1):
        system = carried or _GaussNewtonSystem(mesh, state["rho"], state["lam"], state["gamma"],
                                               state["values"], m, state["shift"], c, mean_free)
        carried, end = None, (state, system)
        g = system.gradient(state["u"], np.asarray(state["rho"] - rho_t))
        # near an optimum, a bound on what is left often spares the CG that would confirm it
        if local and system.nothing_left(state["u"], g, mean_free, tol * state["f"]):
            reason, steps = "energy", steps - 1
            break
        # Steihaug–Toint CG: iterations past the trust radius are never spent
        cg = truncated_cg(lambda v: system.hessian(v, mu), -g, 1.0 / (c * (1.0 + mu) * mass),
                          cg_tol, 50, radius=radius, metric=mass)
        delta, cg_total = cg.x, cg_total + cg.steps
        # model decrease of f at δ (g is half the gradient; the damping is not in f's model)
        gd, md = float(g @ delta), float(c * mu * (mass @ delta**2))
        norm = float(np.sqrt(mass @ delta**2))
        predicted = -(2.0 * gd + cg.curvature - md)
        local = predicted < _LOCAL * state["f"]
        better = (system.along_constant(state["u"], g, delta, cg.curvature, mu)
                  if mean_free and local and predicted > tol * state["f"] else None)
        lam_step, nothing_left = None, predicted
        if better is not None:
            # stop on the better model's prediction; take its step if inside the trust radius
            nothing_left = better[3]
            if np.sqrt(mass @ better[0]**2) <= radius:
                delta, lam_step, dgamma, predicted = better
                norm = float(np.sqrt(mass @ delta**2))
        if nothing_left <= tol * state["f"]:  # the model sees nothing left to gain
            reason, steps = "energy", steps - 1
            break
        if lam_step is None:
            lam_step, dgamma = system.dlam(delta), system.dgamma(delta)
        d2gamma = system.d2gamma(delta, lam_step)
        gamma = float(state["gamma"])

        def trial_at(a):
            # a trial whose shift lies too far below its eigenvalue for its factor to serve the
            # next K is solved loosely (enough to accept or reject it), and refined if accepted
            shift = trial_shift(gamma, a * dgamma, a * a * d2gamma)
            return evaluate(state["rho"] + a * jnp.asarray(delta),
                            jnp.asarray(system.lam + a * lam_step), shift,
                            not reuses(predicted_eigenvalue(gamma, a * dgamma, a * a * d2gamma),
                                       shift))
        alpha, trial, tries = backtrack(trial_at, state["f"], 4, 0.25)
        evaluations += tries
        if trial["loose"] and trial["f"] < state["f"]:
            trial = evaluate(trial["rho"], trial["lam"], reusable_shift(float(trial["gamma"])))
        if not trial["f"] < state["f"]:
            reason, steps = "line_search", steps - 1
            break
        ratio = (state["f"] - trial["f"]) / max(predicted, 1e-300) if alpha == 1.0 else 0.0
        mu, radius = trust_update(ratio, alpha, norm, mu, radius)
        decrease = (state["f"] - trial["f"]) / max(abs(state["f"]), 1e-300)
        state, end = trial, None
        history.append((steps, time.perf_counter() - start, state["f"]))
        if progress:
            progress(Progress("aiap", "step", step=steps, seconds=history[-1][1], value=state["f"]))
        if decrease <= tol:
            reason = "energy"
            break
    # spin_vertices, the exact spin transformation by ρ′, are integrated with the result's
    return dict(lam=state["lam"], rho=state["rho"], objective=state["f"], energy=state["energy"],
                misfit=state["misfit"], iterations=steps, evaluations=evaluations,
                converged=reason in ("energy", "line_search"), reason=reason, history=history,
                seconds=time.perf_counter() - start, cg_steps=cg_total, shift=state["shift"],
                end=end)


def _solve_sphere(mesh, rho_t, lam, weight, mean_free, ftol, gtol, atol, max_iter, mem,
                  shift, progress):
    V = mesh.n_vertices
    sigma = shift / float(jnp.sum(face_areas(mesh)))
    start = time.perf_counter()
    f, energy, misfit, rho, g = _evaluate(mesh, lam, rho_t, weight, mean_free)
    f = float(f)
    history = [(0, time.perf_counter() - start, f)]
    if progress:
        progress(Progress("aiap", "step", step=history[-1][0], seconds=history[-1][1], value=history[-1][2]))
    S = jnp.zeros((mem, V, 4))
    Y = jnp.zeros((mem, V, 4))
    count, small, evaluations = 0, 0, 1
    reason, it = "max_steps", 0
    for it in range(1, max_iter + 1):
        if f <= atol:
            reason, it = "energy", it - 1
            break
        pvalues = _preconditioner_values(mesh, rho, sigma)
        direction, decrement = _lbfgs_direction(mesh, lam, g, S, Y, count, pvalues)
        decrement = float(decrement)
        if decrement <= gtol * f:
            reason, it = "gradient", it - 1
            break
        t, accepted = 1.0, False
        for _ in range(40):
            trial = _retract(lam + t * direction)
            out = _evaluate(mesh, trial, rho_t, weight, mean_free)
            evaluations += 1
            if float(out[0]) <= f - 1e-4 * t * decrement:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            reason, it = "line_search", it - 1
            break
        f_new, energy, misfit, rho, g_new = out
        f_new = float(f_new)
        s = _project(trial, trial - lam)
        y = g_new - _project(trial, g)
        S = jnp.roll(S, -1, axis=0).at[-1].set(s)
        Y = jnp.roll(Y, -1, axis=0).at[-1].set(y)
        count = min(count + 1, mem)
        decrease = (f - f_new) / max(abs(f), 1e-300)
        lam, g, f = trial, g_new, f_new
        history.append((it, time.perf_counter() - start, f))
        if progress:
            progress(Progress("aiap", "step", step=history[-1][0], seconds=history[-1][1], value=history[-1][2]))
        small = small + 1 if decrease < ftol else 0
        if small >= 2:
            reason = "energy"
            break
    return dict(lam=lam, rho=rho, objective=f, energy=float(energy), misfit=float(misfit),
                iterations=it, evaluations=evaluations,
                converged=reason in ("energy", "gradient"), reason=reason, history=history,
                seconds=time.perf_counter() - start)


# -- the trade-off curve (Sec. 7.4, step 4) ---------------------------------------------------------
class Tradeoff(eqx.Module):
    """The trade-off of :func:`aiap_tradeoff`, one entry per weight (ascending).

    Attributes
    ----------
    weights : (n,)
    edge_distortion, area_distortion, angle_distortion_deg : isometric / conformal distortion
        (:func:`isometric_distortion`: ``edge_mean``, ``area_mean``, ``angle_mean_deg``).
    rho_misfit : ``‖Π(ρ′ − ρ)‖/‖Πρ‖`` (M_V); rho_achieved_misfit : the same for the output's
        actual half-density change.
    integrability : final ``λᵀ E(ρ′) λ``; poisson_residual : Eq. 4.7 defect.
    steps, seconds : per weight.
    target_distance : RMS distance to a target pose after similarity alignment, relative to
        its radius (:func:`qsa_jax.fit.shape_distance`), when a target was given (else NaN).
    results : the :class:`AIAPResult` objects.
    """

    weights: np.ndarray
    edge_distortion: np.ndarray
    area_distortion: np.ndarray
    angle_distortion_deg: np.ndarray
    rho_misfit: np.ndarray
    rho_achieved_misfit: np.ndarray
    integrability: np.ndarray
    poisson_residual: np.ndarray
    steps: np.ndarray
    seconds: np.ndarray
    target_distance: np.ndarray
    results: list = eqx.field(repr=False, default_factory=list)

    @property
    def iterations(self) -> np.ndarray:
        """Deprecated name of :attr:`steps`."""
        return self.steps

    def to_dict(self) -> dict:
        """JSON-friendly dict of the per-weight arrays (without the results)."""
        return {f.name: np.asarray(getattr(self, f.name)).tolist()
                for f in dataclasses.fields(self) if f.name != "results"}


def aiap_tradeoff(mesh: Mesh, rho_target, weights, *, warm_start: bool = True,
                  target=None, path=None, progress: Callable | None = None,
                  **options) -> Tradeoff:
    """Run :func:`aiap_spin_transform` over several weights: the trade-off of Sec. 7.4, step 4.

    Parameters
    ----------
    mesh : Mesh
    rho_target : (V,)
    weights : sequence of w > 0 (sorted ascending here)
    warm_start : start each weight from the previous solution (λ for "sphere", ρ′ for
        "potential"; the first from ``options["init"]``). "potential" runs from the largest
        weight down, "sphere" from the smallest up; results are ascending in w either way.
    target : optional Mesh (same faces) or (V, 3) positions of a target pose: each result's
        distance to it is recorded (``target_distance``).
    path : optional PNG path: :func:`qsa_jax.viz.plot_tradeoff` is written there.
    progress : None, True or callable ``(Progress)``: after each weight (``value``; ``step``
        its index, ``seconds`` the solve's time).
    **options : passed to :func:`aiap_spin_transform` (``init``, ``tol``, ``solver``, ...).

    Returns
    -------
    Tradeoff

    Example
    -------
    >>> curve = aiap_tradeoff(mesh, rho, [0.1, 1.0, 10.0], path="tradeoff.png")  # doctest: +SKIP
    """
    weights = np.sort(np.asarray(weights, dtype=np.float64).ravel())
    if weights.size == 0 or not np.all(np.isfinite(weights)) or weights.min() <= 0:
        raise ValueError(f"weights must be a non-empty sequence of positive numbers, got {weights}")
    if target is not None:  # checked before any solve
        y = target.vertices if isinstance(target, Mesh) else jnp.asarray(target, jnp.float64)
        if y.shape != mesh.vertices.shape:
            raise MeshError(f"target has shape {y.shape}, the mesh {mesh.vertices.shape}")
    progress = progress_callback(progress)
    results = [None] * len(weights)
    init = options.pop("init", "naive")
    potential = options.get("formulation", options.get("method")) in (None, "potential")
    # "potential" sweeps from the largest weight down: its optimum is nearest the start ρ′ = ρ,
    # and each smaller weight moves ρ′ a little further from ρ
    order = range(len(weights) - 1, -1, -1) if potential else range(len(weights))
    for k in order:
        w = weights[k]
        res = aiap_spin_transform(mesh, rho_target, weight=float(w), init=init, **options)
        results[k] = res
        if warm_start:
            init = res
        if progress:
            progress(Progress("aiap_tradeoff", "weight", step=k, seconds=res.seconds, value=float(w)))
    col = lambda key: np.array([r.metrics[key] for r in results])  # noqa: E731
    if target is not None:
        w = vertex_areas(Mesh(y, mesh.topology, validate=False))
        distance = np.array([float(shape_distance(r.vertices, y, w)) for r in results])
    else:
        distance = np.full(len(results), np.nan)
    curve = Tradeoff(
        weights=weights, edge_distortion=col("edge_mean"), area_distortion=col("area_mean"),
        angle_distortion_deg=col("angle_mean_deg"), rho_misfit=col("rho_misfit"),
        rho_achieved_misfit=col("rho_achieved_misfit"),
        integrability=col("integrability_energy"), poisson_residual=col("poisson_residual"),
        steps=np.array([r.steps for r in results]),
        seconds=np.array([r.seconds for r in results]), target_distance=distance,
        results=results)
    if path is not None:
        from .viz import plot_tradeoff

        plot_tradeoff(curve, path)
    return curve



# -- pose paths: ρ(t) = t ρ, warm-started --------------------------------------------------------
class PosePath(eqx.Module):
    """The near-isometric pose path of :func:`aiap_path`, one entry per t (ascending).

    Attributes
    ----------
    ts : (n,) the path parameters.
    vertices : (n, V, 3) the AIAP shapes (t = 0: the source).
    edge_distortion, area_distortion : ``edge_mean`` / ``area_mean`` of
        :func:`isometric_distortion` per frame.
    steps, seconds : solver steps and wall time per frame (0 at t = 0).
    linear_edge_distortion, linear_area_distortion : the same for linear vertex interpolation
        ``(1 − t) source + t target`` (NaN without a target): the baseline.
    target_distance : RMS distance of the t = 1 frame to the target pose after similarity
        alignment, relative to the pose's radius (:func:`qsa_jax.fit.shape_distance`; NaN
        without a target or without t = 1).
    results : the :class:`AIAPResult` per frame (None at t = 0).
    """

    ts: np.ndarray
    vertices: np.ndarray
    edge_distortion: np.ndarray
    area_distortion: np.ndarray
    steps: np.ndarray
    seconds: np.ndarray
    linear_edge_distortion: np.ndarray
    linear_area_distortion: np.ndarray
    target_distance: float
    results: list = eqx.field(repr=False, default_factory=list)

    def to_dict(self) -> dict:
        """JSON-friendly dict of the per-frame numbers (without vertices and results)."""
        skip = ("vertices", "results")
        return {f.name: np.asarray(getattr(self, f.name)).tolist()
                for f in dataclasses.fields(self) if f.name not in skip}


def _better_start(source: Mesh, rho_t, predicted, options):
    """The start (``"target"`` = ``ρ_t`` itself, or ``predicted``) with the lower objective (P)."""
    normalize = options.get("normalize", "mean")
    mean_free = normalize == "mean"
    rho_t = normalize_rho(source, rho_t, normalize=normalize)
    weight = options.get("weight") or 10.0
    ref = float(_misfit(source, rho_t, jnp.zeros_like(rho_t), mean_free)) or 1.0
    spin = dict(options.get("spin_options") or {}, normalize="none")

    def objective(r):
        lam = spin_transform(source, r, **spin).lam
        return float(_log_conformal_variance(source, lam)
                     + weight * _misfit(source, r, rho_t, mean_free) / ref)

    return predicted if objective(predicted) < objective(rho_t) else "target"


def aiap_path(source: Mesh, rho, ts, *, target=None, progress: Callable[[str], None] | None = None,
              **options) -> PosePath:
    """Near-isometric shapes along ``ρ(t) = t ρ``: :func:`aiap_spin_transform` per t, warm-started.

    Each solve starts from the previous frame's ρ′ plus ``(t − t_prev) ρ`` (a predictor that
    keeps ρ′'s free constant), or from ``t ρ`` itself where that has the lower objective (P):
    (P) is not convex, and a start is only as good as its objective. So every frame's
    objective is at most that of the plain spin transformation by ``t ρ``. The conformal factor stays near 1 along the
    whole path (Thm 3.2), where linear vertex interpolation between two poses shortens every
    edge that rotates (the baseline recorded when ``target`` is given).

    Parameters
    ----------
    source : Mesh, one connected genus-0 surface (closed, or with holes as in
        :func:`aiap_spin_transform`).
    rho : (V,) the potential at t = 1 (e.g. :func:`qsa_jax.fit.half_density_potential`).
    ts : increasing values in [0, 1]; t = 0 gives the source itself.
    target : optional Mesh (same faces) or (V, 3): the pose at t = 1, for the baseline and
        ``target_distance``.
    progress : None, True or callable ``(Progress)``: once per frame (``step`` its index,
        ``value`` its edge distortion).
    **options : passed to :func:`aiap_spin_transform` (``weight``, ``solver``, ``tol``, ...;
        not ``init``, which the path sets).

    Returns
    -------
    PosePath

    Raises
    ------
    ValueError : ts not increasing within [0, 1], or ``init`` given.
    MeshError : target with other faces.

    Example
    -------
    >>> path = aiap_path(wolf0, half_density_potential(wolf0, wolf1), np.linspace(0, 1, 5),
    ...                  target=wolf1)  # doctest: +SKIP
    >>> path.edge_distortion.max() < path.linear_edge_distortion.max()  # doctest: +SKIP
    True
    """
    ts = np.asarray(ts, dtype=np.float64).ravel()
    if (ts.size == 0 or not np.all(np.isfinite(ts)) or ts.min() < 0 or ts.max() > 1
            or np.any(np.diff(ts) <= 0)):
        raise ValueError(f"ts must be strictly increasing values in [0, 1], got {ts}")
    if "init" in options:
        raise ValueError("aiap_path sets init itself (warm start); leave it out")
    rho = check_rho(source, rho)
    if target is not None:
        y = target.vertices if isinstance(target, Mesh) else jnp.asarray(target, jnp.float64)
        if y.shape != source.vertices.shape or (isinstance(target, Mesh)
                                                and target.topology != source.topology):
            raise MeshError(f"target must have the source's faces and {source.vertices.shape} "
                            f"vertices, got {y.shape}")
    progress = progress_callback(progress)
    frames, results, rows = [], [], []
    prev_t, prev_rho = None, None
    for i, t in enumerate(ts):
        if t == 0:
            x, res = np.asarray(source.vertices), None
            rows.append((0.0, 0.0, 0, 0.0))
        else:
            init = "target" if prev_rho is None else _better_start(
                source, t * rho, prev_rho + (t - prev_t) * rho, options)
            res = aiap_spin_transform(source, t * rho, init=init, **options)
            x, prev_t, prev_rho = res.vertices, t, jnp.asarray(res.rho)
            rows.append((res.metrics["edge_mean"], res.metrics["area_mean"], res.steps,
                         res.seconds))
        frames.append(x)
        results.append(res)
        if progress:
            progress(Progress("aiap_path", f"t={t:.3f}", step=i, seconds=rows[-1][3],
                              value=rows[-1][0]))
    rows = np.array(rows)
    lin_edge = np.full(ts.size, np.nan)
    lin_area = np.full(ts.size, np.nan)
    distance = float("nan")
    if target is not None:
        x0 = np.asarray(source.vertices)
        for n, t in enumerate(ts):
            d = isometric_distortion(source, (1 - t) * x0 + t * np.asarray(y))
            lin_edge[n], lin_area[n] = d["edge_mean"], d["area_mean"]
        if ts[-1] == 1:
            w = vertex_areas(Mesh(y, source.topology, validate=False))
            distance = float(shape_distance(jnp.asarray(frames[-1]), y, w))
    return PosePath(ts=ts, vertices=np.stack(frames), edge_distortion=rows[:, 0],
                    area_distortion=rows[:, 1], steps=rows[:, 2].astype(int),
                    seconds=rows[:, 3], linear_edge_distortion=lin_edge,
                    linear_area_distortion=lin_area, target_distance=distance,
                    results=results)


# -- command-line entry point (wired by qsa_jax.cli) ----------------------------------------------
@linalg.error_boundary
def aiap_from_args(
    source_path,
    rho_path=None,
    target_pose_path=None,
    output=None,
    *,
    weight: float | None = None,
    overwrite: bool = False,
    path_frames: int | None = None,
    progress: Callable[[str], None] | None = None,
    **options,
) -> AIAPResult | PosePath:
    """``qsa aiap SOURCE (--rho FILE | --target-pose MESH) -o OUT [--path N]``: load, solve, save.

    Parameters
    ----------
    source_path : mesh file (one connected surface; holes allowed).
    rho_path : text file with one ρ value per vertex (``numpy.loadtxt``), or
    target_pose_path : a mesh with the source's faces; ρ is its half-density difference
        (Eq. 3.6, :func:`qsa_jax.fit.half_density_potential`). Exactly one of the two.
    output : path of the output mesh (any format :func:`qsa_jax.save_mesh` writes), optional.
    weight : w (default: the method's, see :func:`aiap_spin_transform`).
    overwrite : replace an existing output.
    path_frames : N ≥ 2: the pose path :func:`aiap_path` at ``t = 0, 1/(N−1), …, 1`` instead of
        one solve; frame k is written to ``OUT`` with ``_{k:03d}`` before its suffix, and a PNG
        strip of the frames to ``OUT`` with ``_path.png`` in place of its suffix.
    progress : callable taking one message string (stages and iterations).
    **options : passed to :func:`aiap_spin_transform`.

    Returns
    -------
    AIAPResult, or PosePath with ``path_frames``.

    Raises
    ------
    ValueError : neither or both of rho_path / target_pose_path, a bad ρ file, path_frames < 2,
        or outputs that exist without ``overwrite``.
    MeshError : unreadable meshes, different connectivity, not one connected surface.

    Example
    -------
    >>> aiap_from_args("wolf0.off", target_pose_path="wolf1.off", output="aiap.obj")  # doctest: +SKIP
    """
    from .mesh import load_mesh, load_scalar, save_mesh

    say = progress or (lambda message: None)
    if path_frames is not None and (int(path_frames) != path_frames or path_frames < 2):
        raise ValueError(f"path_frames must be an integer ≥ 2 (t = 0 and t = 1), got {path_frames}")
    if (rho_path is None) == (target_pose_path is None):
        raise ValueError("give exactly one of rho_path (--rho) and target_pose_path (--target-pose)")
    source = load_mesh(source_path)
    say(f"loaded {source_path}: V={source.n_vertices}, F={source.n_faces}")
    if rho_path is not None:
        rho = load_scalar(rho_path, {"vertex": source.n_vertices}, "ρ values")
    else:
        target = load_mesh(target_pose_path)
        if target.topology != source.topology:
            raise MeshError(f"{target_pose_path} does not have the faces of {source_path}")
        rho = half_density_potential(source, target)
        say(f"ρ = half-density difference to {target_pose_path} (Eq. 3.6)")
    if path_frames is not None:
        return _path_from_args(source, rho, target if target_pose_path else None, output,
                               int(path_frames), weight, overwrite, say, options)
    result = aiap_spin_transform(
        source, rho, weight=weight,
        progress=lambda e: say(f"iteration {e.step:4d}  {e.seconds:7.2f}s  objective {e.value:.6e}"),
        **options)
    say(f"{result.reason} after {result.steps} steps ({result.seconds:.2f}s): "
        f"edge distortion {result.metrics['edge_mean']:.4f}, "
        f"ρ misfit {result.metrics['rho_misfit']:.3f}")
    if output is not None:
        save_mesh(output, result.mesh, overwrite=overwrite)
        say(f"wrote {output}")
    return result


def _frame_paths(output, n: int) -> tuple[list[str], str]:
    root, ext = os.path.splitext(os.fspath(output))
    return [f"{root}_{k:03d}{ext}" for k in range(n)], f"{root}_path.png"


def _path_from_args(source, rho, target, output, n, weight, overwrite, say, options) -> PosePath:
    """The ``--path N`` branch of :func:`aiap_from_args`: solve, then write frames and a strip."""
    from .mesh import save_mesh
    from .viz import render_grid

    frames, strip = _frame_paths(output, n) if output is not None else ([], None)
    existing = [p for p in frames + ([strip] if strip else []) if os.path.exists(p)]
    if existing and not overwrite:
        raise ValueError(f"{existing[0]} exists; pass overwrite (--overwrite) to replace it")
    if weight is not None:
        options["weight"] = weight
    path = aiap_path(source, rho, np.linspace(0.0, 1.0, n), target=target, progress=say,
                     **options)
    if output is None:
        return path
    for name, x in zip(frames, path.vertices):
        save_mesh(name, Mesh(x, source.topology, validate=False), overwrite=True)
    panels = [(x, np.asarray(source.faces), None) for x in path.vertices]
    render_grid(panels, path=strip, titles=[f"t = {t:.2f}" for t in path.ts], shared_scale=True,
                panel_size=(300, 300), colorbar=False)  # written atomically by viz
    say(f"wrote {n} frames {frames[0]} … {frames[-1]} and {strip}")
    return path
