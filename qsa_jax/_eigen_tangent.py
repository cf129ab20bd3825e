"""Tangents of the spin transformation's eigenvector with respect to ρ (implicit differentiation).

The smallest eigenpair of ``E(ρ) λ = γ m λ`` (Eq. 4.4; ``m = M_V`` generalised, ``1``
otherwise) moves with ρ by ``δλ = −K B δρ`` on λ's complement, where
``B = ∂(E(ρ)λ)/∂ρ`` (4V × n_ρ, sparse) and ``K = Q (E − σ m)⁻¹ Qᵀ`` with ``Q`` the
m-orthogonal projector off ``{λ s : s ∈ ℍ}`` and σ just below γ (so ``E − σ m`` is positive
definite and factored once). The δγ term and λ's normalisation and gauge lie in ``{λ s}``,
which every user of these tangents ignores (log|λ|² up to its mean in AIAP; the aligned shape
in the fit, where ``λ s`` moves the shape by a similarity). Each ``δλ`` or its adjoint is one
back-substitution with the cached factor. Used by AIAP's ``solver="newton_cg"``
(:mod:`qsa_jax.aiap`) and the fit's (:mod:`qsa_jax._fit_newton_cg`); derivation in
``docs/aiap.md``.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from . import linalg
from . import quaternion as quat
from ._newton import spin_eigen_defect
from ._patterns import diagonal_entries, vertex_pattern
from ._sparse_jacobian import VertexLocalJacobian
from .geometry import face_areas
from .linalg._cache import value_digest
from .linalg._eigen import shifted_factor
from .linalg._quaternion import right_j
from .linalg._solve import host_factor as linalg_host_factor
from .mesh import Mesh


@jax.jit
def dirac_face_blocks(mesh: Mesh) -> Float[Array, "F 3 4"]:
    """Per face t and corner c, the Dirac block ``−e_c / (2A_t)`` (Eq. 4.2; e_c opposite c)."""
    p = mesh.vertices[mesh.faces]
    e = p[:, [2, 0, 1]] - p[:, [1, 2, 0]]  # e[t, c]: edge opposite corner c
    return quat.from_vector(-e / (2.0 * face_areas(mesh)[:, None, None]))


def face_residual(mesh: Mesh, lam, rho) -> Float[Array, "F 4"]:
    """``((D − R(ρ)) λ)_t = Σ_{i∈t} (−e_i/(2A_t)) λ_i − ρ_i λ_i / 3`` (Eq. 4.2, 4.3)."""
    d = dirac_face_blocks(mesh)
    lf = lam[mesh.faces]  # (F, 3, 4)
    return jnp.sum(quat.multiply(d, lf) - rho[mesh.faces][..., None] * lf / 3.0, axis=1)


@jax.jit
def shifted_values(mesh: Mesh, values, gamma, mass):
    """Blocks of ``E − σ m`` with σ just below γ: positive definite, and on λ's complement
    its inverse is ``(E − γ m)⁺`` up to a relative ``(γ − σ)/(γ_j − γ)``, γ − σ = 10⁻⁶γ."""
    floor = 1e-8 * jnp.mean(values[diagonal_entries(mesh.topology), 0]) / jnp.mean(mass)
    sigma = gamma - jnp.maximum(1e-6 * jnp.abs(gamma), floor)
    return values.at[diagonal_entries(mesh.topology), 0].add(-sigma * mass)


@jax.jit
def _face_rho_jacobian(mesh: Mesh, rho, lam):
    """Per face t, ``∂(E(ρ)λ)_{t_a} / ∂ρ_{t_b}`` (F, 3, 3, 4), ρ per vertex: the face's term
    of ``E = A†M_F A``.

    ``A = D − R(ρ)`` (Eq. 4.2, 4.3) gives the face residual ``r_t = Σ_b (d_tb λ_b − ρ_b λ_b/3)``
    and ``(Eλ)_a = Σ_{t∋a} A_t (d̄_ta − ρ_a/3) r_t``, so
    ``∂_{ρ_b} = −(A_t/3) [(d̄_ta − ρ_a/3) λ_b + δ_ab r_t]``.
    """
    d = dirac_face_blocks(mesh)  # (F, 3, 4)
    lf = lam[mesh.faces]
    rf = rho[mesh.faces]
    r = face_residual(mesh, lam, rho)  # (F, 4)
    term = quat.multiply(quat.conjugate(d)[:, :, None], lf[:, None]) \
        - (rf[:, :, None, None] / 3.0) * lf[:, None]
    term = term + jnp.eye(3)[None, :, :, None] * r[:, None, None]
    return -(face_areas(mesh) / 3.0)[:, None, None, None] * term


@functools.lru_cache(maxsize=8)
def _rho_jacobian_layout(topology):
    """CSR layout of ``B = ∂(Eλ)/∂ρ`` (4V × V) and where each face entry is summed into it."""
    faces = np.asarray(topology.faces)
    V = topology.n_vertices
    a = faces[:, :, None, None]  # row vertex
    b = faces[:, None, :, None]  # column vertex
    k = np.arange(4)[None, None, None, :]
    rows = np.broadcast_to(4 * a + k, (len(faces), 3, 3, 4)).ravel()
    cols = np.broadcast_to(b, (len(faces), 3, 3, 4)).ravel()
    keys, inverse = np.unique(rows.astype(np.int64) * V + cols, return_inverse=True)
    indptr = np.searchsorted(keys // V, np.arange(4 * V + 1))
    return (jnp.asarray(inverse, jnp.int32), (keys % V).astype(np.int32), indptr.astype(np.int32),
            len(keys))


def _eigen_rows_in_face_rho(rho, lam, mesh):
    return spin_eigen_defect(mesh, rho[:, 0], lam, 0.0, jnp.ones(mesh.n_vertices), "face")


@functools.lru_cache(maxsize=8)
def _face_rho_coloring(topology) -> VertexLocalJacobian:
    """Coloured JVPs of ``E(ρ)λ`` in ρ per face: row i sees the faces of its 1-ring."""
    V, faces = topology.n_vertices, np.asarray(topology.faces)
    adjacency = sp.coo_matrix((np.ones(len(topology.pattern_rows)),
                               (topology.pattern_rows, topology.pattern_cols)), shape=(V, V))
    incidence = sp.coo_matrix((np.ones(faces.size), (faces.reshape(-1),
                               np.repeat(np.arange(len(faces)), 3))), shape=(V, len(faces)))
    return VertexLocalJacobian(_eigen_rows_in_face_rho, ((adjacency + sp.eye(V)) @ incidence).tocsr(), 1)


def rho_jacobian(mesh: Mesh, rho, lam, rho_on: str = "vertex") -> sp.csr_matrix:
    """``B = ∂(E(ρ)λ)/∂ρ`` (4V × n_ρ, rows vertex-major ``4i + k``), sparse.

    ρ per vertex: the closed form of :func:`_face_rho_jacobian` summed over faces; ρ per face:
    coloured JVPs of ``E(ρ)λ`` (:class:`qsa_jax._sparse_jacobian.VertexLocalJacobian`).
    """
    if rho_on == "face":
        return _face_rho_coloring(mesh.topology)(jnp.asarray(rho)[:, None], lam, mesh)[1]
    V = mesh.n_vertices
    inverse, indices, indptr, nnz = _rho_jacobian_layout(mesh.topology)
    data = np.asarray(_summed_face_rho_jacobian(mesh, rho, lam, inverse, nnz))
    return sp.csr_matrix((data, indices, indptr), shape=(4 * V, V))


@functools.partial(jax.jit, static_argnames="nnz")
def _summed_face_rho_jacobian(mesh: Mesh, rho, lam, inverse, nnz: int):
    """The face terms of :func:`_face_rho_jacobian` summed into B's CSR entries (on the
    device: a third of the values to transfer)."""
    return jax.ops.segment_sum(_face_rho_jacobian(mesh, rho, lam).ravel(), inverse,
                               num_segments=nnz)


@jax.jit
def constant_derivatives(mesh: Mesh, rho, lam, x):
    """Along ρ's constant, ``(E′x, E″λ)`` (each (V, 4)): ``E′ = dE(ρ + t)/dt`` and
    ``E″ = d²E(ρ + t)/dt² = 2R(1)†M_F R(1)`` at t = 0 (E is quadratic in t, Eq. 4.5).

    ``E′x`` is :func:`_face_rho_jacobian` at x summed over ρ's corners (the constant), and with
    ``S_t(y) = Σ_{b∈t} y_b``, ``(E″λ)_a = (2/9) Σ_{t∋a} A_t S_t(λ)``.
    """
    scatter = lambda y: jax.ops.segment_sum(y.reshape(-1, 4), mesh.faces.reshape(-1),  # noqa: E731
                                            num_segments=mesh.n_vertices)
    per_corner = _face_rho_jacobian(mesh, rho, x).sum(axis=2)  # (F, 3, 4)
    s_lam = jnp.sum(lam[mesh.faces], axis=1)[:, None]  # (F, 1, 4)
    area = face_areas(mesh)[:, None, None]
    return (scatter(per_corner),
            scatter(jnp.broadcast_to((2.0 / 9.0) * area * s_lam, per_corner.shape)))


# Largest (γ − σ)/γ at which an eigensolve's factor of E − σm is reused for K: the error of K
# along the next eigenvector is (γ − σ)/(γ₂ − σ), a few per cent of a Gauss–Newton step.
_REUSE = 1e-2


class EigenTangent:
    """``δλ = −K B δρ`` at an eigenpair ``(λ, γ)`` of ``E(ρ) λ = γ m λ``, matrix-free, on the host.

    Parameters
    ----------
    mesh : Mesh
    lam : (V, 4) the eigenvector (any normalisation: ``Q`` is built from it m-orthonormally).
    values : blocks of ``E(ρ)`` on the vertex pattern (:func:`qsa_jax.dirac.spin_matrix_blocks`).
    gamma : its eigenvalue.
    B : ``∂(E(ρ)λ)/∂ρ`` (:func:`rho_jacobian`).
    mass : (V,) ``m``: M_V for the generalised problem, ones otherwise.
    solver : the caller's solver name, for the error without a host back end.
    shift : optional ``-σ`` of the eigensolve that gave ``(λ, γ)`` (``smallest_eigenpair(...,
        shift=...)``, σ a little below γ): its factor of ``E − σ m`` is then reused, ``K`` being
        ``(E − γ m)⁺`` up to a relative ``(γ − σ)/(γ_j − σ)``, if ``0 < γ − σ ≤ 10⁻²γ``.
        Otherwise (or None): σ just below γ (:func:`shifted_values`), factored here.
    """

    def __init__(self, mesh: Mesh, lam, values, gamma, B: sp.spmatrix, mass, solver: str,
                 shift=None):
        backend = linalg.get_backend(None)
        if not backend.on_host:
            raise ValueError(f"solver={solver!r} needs a factorisation back end (CHOLMOD or "
                             "SuperLU); choose another solver with backend='jax'")
        self.V = mesh.n_vertices
        self.lam = np.asarray(lam)
        m = np.asarray(mass)
        # Everything below works in the complex form (linalg.quaternion_to_complex): λ's span
        # {λs : s ∈ ℍ} is the complex span of λ and λj, and the factor solves in that form.
        lam_c = linalg.quaternion_to_complex(self.lam)
        m2 = np.repeat(m, 2)
        U = np.stack([lam_c, right_j(lam_c)], 1) / np.sqrt(np.sum(m2 * np.abs(lam_c)**2))
        mU = m2[:, None] * U
        self._span = (U, mU, U.conj().T.copy(), mU.conj().T.copy())  # with their adjoints
        self.lam_c = lam_c
        self.B = B
        self._Bc = _complex_rows(self.V) @ sp.csr_matrix(B)  # B in the complex form (2V × n)
        self._BcH = self._Bc.conj().T  # CSC: its products cost as much as CSR ones
        pattern = vertex_pattern(mesh.topology)
        # looked up at every use: the cache may have recycled the factor in between
        self._factor = None
        if shift is not None and reuses(gamma, shift):
            try:
                self._factor = shifted_factor(pattern, np.asarray(values), m, float(shift), backend)
            except linalg.FactorizationError:  # γ − σ ≤ 0 in round-off
                pass
        if self._factor is None:
            shifted = np.asarray(shifted_values(mesh, values, gamma, jnp.asarray(m)))
            self._factor = functools.partial(linalg_host_factor, backend, pattern, shifted,
                                             key=value_digest(shifted))
            self._factor()

    def k_complex(self, x):
        """``K x = Q (E − σ m)⁻¹ Qᵀ x`` in the complex form (x of shape (2V,))."""
        U, mU, UH, mUH = self._span
        y = self._factor().solve(x - mU @ (UH @ x))  # Qᵀ
        return y - U @ (mUH @ y)  # Q

    def k(self, x):
        """``K x`` (symmetric), x of shape (V, 4)."""
        return linalg.complex_to_quaternion(self.k_complex(linalg.quaternion_to_complex(
            np.asarray(x).reshape(-1, 4))))

    def dlam_complex(self, v):
        """``δλ = −K B v`` in the complex form (2V,)."""
        return -self.k_complex(self._Bc @ v)

    def dlam(self, v):
        """``δλ = −K B v`` (V, 4)."""
        return linalg.complex_to_quaternion(self.dlam_complex(v))

    def dlam_adjoint_complex(self, w):
        """``−Bᵀ K w`` for w in the complex form (2V,): real inner products are the real parts
        of complex ones, so ``Bᵀ y = Re(B_cᴴ y_c)``."""
        return -(self._BcH @ self.k_complex(w)).real

    def dlam_adjoint(self, w):
        """``−Bᵀ K w``, the adjoint of :meth:`dlam` (w of shape (V, 4))."""
        return self.dlam_adjoint_complex(linalg.quaternion_to_complex(np.asarray(w).reshape(-1, 4)))


@functools.lru_cache(maxsize=8)
def _complex_rows(V: int) -> sp.csr_matrix:
    """The complex form as a sparse map from quaternion rows ``4i + k`` to complex rows
    ``(2i, 2i + 1)``: ``(w + x i, y − z i)`` (:func:`linalg.quaternion_to_complex`)."""
    rows = np.repeat(np.arange(2 * V), 2)
    cols = np.arange(4 * V)
    vals = np.tile([1.0, 1j, 1.0, -1j], V)
    return sp.csr_matrix((vals, (rows, cols)), shape=(2 * V, 4 * V))


def reuses(gamma: float, shift: float) -> bool:
    """Whether the factor of ``E + shift·m`` serves :class:`EigenTangent` at eigenvalue γ:
    ``0 < γ − σ ≤ 10⁻²γ`` (σ = −shift)."""
    return bool(0 < float(gamma) + float(shift) <= _REUSE * abs(float(gamma)))


def reusable_shift(gamma: float) -> float:
    """The ``−σ`` of a factor that :class:`EigenTangent` reuses at eigenvalue γ (σ half the
    reuse bound below it)."""
    return -(gamma - 0.5 * _REUSE * abs(gamma))


def predicted_eigenvalue(gamma: float, dgamma: float, d2gamma: float | None = None) -> float:
    """The eigenvalue after a step: ``γ + δγ``, or to second order ``γ + δγ + ½d²γ``."""
    return gamma + dgamma + (0.0 if d2gamma is None else 0.5 * d2gamma)


def trial_shift(gamma: float, dgamma: float, d2gamma: float | None = None) -> float:
    """``−σ`` for a trial eigensolve at ρ + δρ: σ below the predicted eigenvalue. Shift-invert
    then gains a factor ``(γ′ − σ)/(γ₂′ − σ)`` a solve, and if ``0 < γ′ − σ ≤ 10⁻²γ′`` the
    trial's factor serves the next :class:`EigenTangent`; a σ above the new γ′ is caught by the
    eigensolver (default shift). Used by AIAP's and the fit's ``newton_cg`` trials.

    First order (``d2gamma`` None): σ below the linearised ``γ + δγ`` by half the predicted
    change and by at least 10⁻³ of it. Second order (``d2gamma`` = the second derivative along
    the step, :meth:`qsa_jax.aiap._GaussNewtonSystem.d2gamma`): σ below ``γ + δγ + ½d²γ`` by a
    fifth of the second-order term and by at least 10⁻³ of it (on the wolf the prediction's
    error is 0–7 % of that term, where the first-order one reaches 5 times δγ; docs/aiap.md).

    A small margin (within twice the reuse bound) is capped at ¾ of that bound, so that the
    factor stays reusable."""
    predicted = predicted_eigenvalue(gamma, dgamma, d2gamma)
    change = 0.5 * abs(dgamma) if d2gamma is None else 0.1 * abs(d2gamma)
    margin = max(change, 1e-3 * abs(predicted))
    if margin <= 2 * _REUSE * abs(predicted):
        margin = min(margin, 0.75 * _REUSE * abs(predicted))
    return -(predicted - margin)


class CGResult(NamedTuple):
    x: np.ndarray
    steps: int
    curvature: float  # xᵀ A x (= bᵀx from 0), the model's value without another product
    boundary: bool  # stopped on the trust-region boundary
    upper: float = np.inf  # Gauss–Radau bound: bᵀA⁻¹b ≤ upper (with ``floor``)


def truncated_cg(apply, b, inverse_diagonal, rtol, max_steps, radius=None, metric=None,
                 floor=None, threshold=None) -> CGResult:
    """Preconditioned CG for ``apply(x) = b`` (A SPD), from 0, to relative residual ``rtol``;
    with ``radius``, Steihaug–Toint: stop where the iterate leaves ``‖x‖_W ≤ radius``
    (``W = diag(metric)``) and return the point on the boundary.

    CG from 0 increases ``‖x‖_W`` monotonically (W the preconditioner's inverse, as in the
    callers), so the boundary point is the best model point on the ray, and iterations past
    the radius are never spent. Also stops at a direction of non-positive curvature.

    With ``floor`` ≤ the smallest eigenvalue of the preconditioned A, ``upper`` bounds
    ``bᵀA⁻¹b`` from above by Gauss–Radau quadrature (Golub & Meurant; the recurrence of
    Meurant & Tichý's CGQ), as ``curvature`` bounds it from below; with ``threshold`` too, CG
    stops as soon as the two decide on which side of it ``bᵀA⁻¹b`` lies.
    """
    x = np.zeros_like(b)
    r = b.copy()
    z = inverse_diagonal * r
    p = z.copy()
    rz = r @ z
    target = rtol * np.sqrt(rz)
    curvature, steps, boundary = 0.0, 0, False
    phi = np.inf if floor is None else 1.0 / floor  # ‖x* − x‖²_A ≤ φ rᵀz

    def decided():
        return threshold is not None and (curvature + phi * rz <= threshold
                                          or curvature > threshold)
    while steps < max_steps and np.sqrt(max(rz, 0.0)) > target and not decided():
        hp = np.asarray(apply(p))
        php = p @ hp
        if not php > 0:
            phi = np.inf  # not SPD along p: no bound
            break
        alpha = rz / php
        xp = x @ hp  # xᵀ A p
        if radius is not None:
            w = metric
            xx, xpw, ppw = x @ (w * x), x @ (w * p), p @ (w * p)
            if xx + 2 * alpha * xpw + alpha**2 * ppw > radius**2:
                # the τ ≥ 0 with ‖x + τp‖_W = radius
                alpha = (-xpw + np.sqrt(max(xpw**2 + ppw * (radius**2 - xx), 0.0))) / ppw
                boundary = True
        x += alpha * p
        curvature += 2 * alpha * xp + alpha**2 * php
        steps += 1
        if boundary:
            break
        r -= alpha * hp
        z = inverse_diagonal * r
        rz, rz_old = r @ z, rz
        if floor is not None:
            phi = (phi - alpha) / (floor * (phi - alpha) + rz / rz_old)
        p = z + (rz / rz_old) * p
    upper = np.inf if floor is None or boundary else curvature + phi * max(rz, 0.0)
    return CGResult(x, steps, float(curvature), boundary, float(upper))
