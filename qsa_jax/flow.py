"""Conformal curvature flow of closed surfaces, and the conformal shape space of spheres (Ch. 3.4).

Willmore flow in curvature space (Crane, Pinkall & Schröder 2013, the thesis' ref. [4]): every
step is one spin transformation (:func:`qsa_jax.spin_transform`, Eqs. 4.4–4.8) whose curvature
potential is the steepest descent of ``W = ∫ H² dA`` in the half-density metric,

    ρ = −τ (H − H₀),                                                  (Crane 2013, Eq. 17)

projected onto the changes that keep the surface closed to first order
(:func:`_closing_projection`). By Eq. (3.6) the spin transformation changes the mean curvature
half-density by ``ρ|df|``, so ``τ = 1`` asks for the whole non-closing-neutral part of ``H|df|``
to be removed in one step; the time step is ~10⁸ larger than position-space Willmore flow
because curvature, not position, is integrated. ``H₀ = 0`` is Willmore flow; ``H₀ = mean H`` is
the constant-mean-curvature (CMC) flow of the paper's Sec. 6. Conventions: ``H`` is the
cotangent mean curvature of :func:`qsa_jax.geometry.mean_curvature` (positive on an outward
sphere, ``H = 1/R``), ``W = Σ_i H_i² A_i`` with barycentric areas, so ``W(sphere) → 4π``.

Closing projection: ρ is made M_V-orthogonal to ``{1, N_x, N_y, N_z}``
(:func:`qsa_jax.spin.normalize_rho` with ``normalize="project"``); on a closed genus-0 surface
this removes, to first order, the changes that would open the surface, and the constant (a
pure scaling). On a closed surface of genus g > 0 ρ is also projected onto the null space of
the linearised periods of the transformed edge 1-form around the 2g homology generators, and
chord steps remove what is left at second order (:func:`qsa_jax._closing.closing_projection`);
each step's remaining period defect is in :attr:`FlowPath.period_defect`.

Round: the discrete W of an irregular mesh is not minimised on a sphere (the cotangent H of a
mesh lying on a sphere varies from vertex to vertex), so the flow stalls a few 1e-3 from round.
:func:`to_sphere` therefore flows until the roundness is ≤ ``project_at`` and then puts the
vertices onto the best-fit sphere (:func:`sphere_projection`), one step that moves corner angles
by hundredths of a degree on average (docs/flow.md).

Shape space (Ch. 3.4, Eq. 3.10, Fig. 3.3): :func:`to_sphere` flows a mesh until it is round,
:func:`from_sphere` spin-transforms the sphere back, :func:`encode` returns ``(sphere, ρ)`` by
the joint Newton fit (:func:`qsa_jax.fit.fit_curvature_potential`) with the sphere as source,
and :func:`shape_path`, :func:`interpolate` and :func:`eigen_family` walk the space.
Measurements are in ``docs/flow.md``.
"""

from __future__ import annotations

import functools
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import linalg
from . import quaternion as quat
from ._eigen_tangent import face_residual
from ._options import Progress, progress_callback
from .fit import fit_curvature_potential
from .geometry import (
    apply_cotan_laplacian,
    corner_angles,
    cotan_laplacian_values,
    face_areas,
    face_normals,
    mean_curvature,
    procrustes_align,
    vertex_areas,
)
from .linalg import ConvergenceError, FactorizationError, SparsePattern, solve
from ._closing import closing_constraints, closing_projection
from ._encode import exact_encoding
from .mesh import Mesh, MeshError, require_sphere, require_surface, signed_volume
from .spin import SpinResult, integrate_lambda, normalize_rho, spin_transform

__all__ = [
    "FlowError",
    "FoldError",
    "FlowPath",
    "SphereResult",
    "SphereProjection",
    "Encoding",
    "ShapeFamily",
    "willmore_energy",
    "roundness",
    "willmore_flow",
    "cmc_flow",
    "to_sphere",
    "sphere_projection",
    "from_sphere",
    "encode",
    "decode",
    "shape_path",
    "interpolate",
    "eigen_family",
]

_PRESERVE = ("area", "volume")


class FlowError(RuntimeError):
    """A curvature flow cannot continue (no admissible step, non-finite values, bad options)."""


class FoldError(FlowError):
    """A flow step would fold the mesh (a triangle flips against the spin's rotation of its
    normal, or an angle collapses) even at the smallest time step allowed."""


def willmore_energy(mesh: Mesh, h0: float = 0.0) -> Array:
    """Discrete ``W = ∫ (H − H₀)² dA = Σ_i (H_i − H₀)² A_i`` (barycentric areas, cotangent H).

    ``W`` is scale invariant for ``H₀ = 0`` and tends to ``4π`` on a refined round sphere (the
    minimum over closed surfaces, Willmore's theorem).

    Example
    -------
    >>> import trimesh
    >>> s = trimesh.creation.icosphere(4)
    >>> round(float(willmore_energy(Mesh(s.vertices, s.faces))) / (4 * np.pi), 3)
    1.0
    """
    return jnp.sum((mean_curvature(mesh) - h0) ** 2 * vertex_areas(mesh))


def _best_sphere(x: np.ndarray) -> tuple[np.ndarray, float]:
    # algebraic fit |x|² = 2 c·x + k, then R² = k + |c|²: linear, exact for points on a sphere
    a = np.column_stack([2.0 * x, np.ones(len(x))])
    sol = np.linalg.lstsq(a, np.sum(x**2, axis=1), rcond=None)[0]
    centre = sol[:3]
    return centre, float(np.sqrt(sol[3] + centre @ centre))


def roundness(vertices) -> float:
    """Max radial deviation from the best-fit sphere, relative to its radius (0 on a sphere).

    The sphere is the algebraic least-squares fit ``|x|² = 2 c·x + k``.
    """
    x = np.asarray(vertices, dtype=np.float64)
    centre, radius = _best_sphere(x)
    return float(np.max(np.abs(np.linalg.norm(x - centre, axis=1) - radius)) / radius)


class SphereProjection(eqx.Module):
    """Output of :func:`sphere_projection`.

    Attributes
    ----------
    vertices : (V, 3) on the sphere ``|x − centre| = radius`` (to rounding).
    centre, radius : the sphere (the input's best fit unless given).
    energy : ``(y − x)ᵀ C (y − x)`` of the result y, relative to ``xᵀ C x`` (the Dirichlet
        energy of the displacement; 0 when the input was already on the sphere).
    steps : Gauss–Newton steps.
    converged : the last tangential update was below ``tol`` × radius.
    """

    vertices: Float[Array, "V 3"]
    centre: Float[Array, " 3"]
    radius: float
    energy: float
    steps: int
    converged: bool


@functools.lru_cache(maxsize=8)
def _tangent_pattern(topology) -> SparsePattern:
    # 2×2 blocks of the scalar 1-ring pattern: rows 2r + a, columns 2c + b
    r = np.asarray(topology.pattern_rows)[:, None, None] * 2 + np.arange(2)[None, :, None]
    c = np.asarray(topology.pattern_cols)[:, None, None] * 2 + np.arange(2)[None, None, :]
    r, c = np.broadcast_arrays(r, c)
    n = 2 * topology.n_vertices
    return SparsePattern(r.reshape(-1), c.reshape(-1), (n, n))


@jax.jit
def _tangent_frames(y, centre):
    n = (y - centre) / jnp.linalg.norm(y - centre, axis=1, keepdims=True)
    # any vector not parallel to n: the axis of n's smallest component
    helper = jax.nn.one_hot(jnp.argmin(jnp.abs(n), axis=1), 3)
    t1 = jnp.cross(n, helper)
    t1 = t1 / jnp.linalg.norm(t1, axis=1, keepdims=True)
    return jnp.stack([t1, jnp.cross(n, t1)], axis=2)  # (V, 3, 2)


_PROJECTION = ("radial", "dirichlet")


@jax.jit
def _projection_checks(mesh: Mesh, x, y, centre):
    """Relative Dirichlet energy of the displacement, and the faces of y facing inward."""
    d = y - x
    energy = jnp.sum(d * apply_cotan_laplacian(mesh, d)) / jnp.sum(
        x * apply_cotan_laplacian(mesh, x - jnp.mean(x, 0)))
    normals = face_normals(mesh.with_vertices(y))
    outward = jnp.sum(normals * (jnp.mean(y[mesh.faces], axis=1) - centre), axis=1)
    return energy, jnp.sum(outward <= 0.0)


def sphere_projection(mesh: Mesh, *, solver: str = "radial", centre=None, radius=None,
                      max_steps: int = 10, tol: float = 1e-12,
                      backend: str | None = None) -> SphereProjection:
    """Put a nearly round mesh onto a sphere: the last step of :func:`to_sphere`.

    ``solver="radial"`` (default): ``y_i = c + R (x_i − c)/|x_i − c|``. ``solver="dirichlet"``:
    the mesh on the sphere closest to ``mesh`` in the cotangent (Poisson) norm; it minimises ``(y − x)ᵀ C (y − x)`` (C the cotangent matrix, per coordinate) over vertex
    positions y with ``|y_i − c| = R``: the integration problem of Eq. (4.7) with the mesh's own
    edges as targets, ``Σ_ij w_ij |(y_j − y_i) − (x_j − x_i)|²``, restricted to the sphere. The
    displacement is as harmonic as the constraint allows, so triangle shapes change as little as
    they can (measured in docs/flow.md). It starts from the radial projection and takes
    Gauss–Newton steps in the tangent planes (one 2V × 2V sparse SPD solve each), retracting
    radially. Both have exactly the meshes on the sphere as fixed points. (c, R) default to the
    algebraic best-fit sphere of x (:func:`roundness`). On flowed meshes the radial one changes
    corner angles less on average (docs/flow.md, "Roundness").

    Raises
    ------
    FoldError : a triangle of the result faces inward (the input is too far from round).

    Example
    -------
    >>> p = sphere_projection(flowed_mesh)  # doctest: +SKIP
    >>> roundness(p.vertices) < 1e-12  # doctest: +SKIP
    True
    """
    x = jnp.asarray(mesh.vertices)
    if centre is None or radius is None:
        c_fit, r_fit = _best_sphere(np.asarray(x))
        centre = c_fit if centre is None else centre
        radius = r_fit if radius is None else radius
    centre = jnp.asarray(centre, jnp.float64).reshape(3)
    radius = float(radius)
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number, not {radius!r}")
    if int(max_steps) < 0:
        raise ValueError(f"max_steps must be ≥ 0, not {max_steps!r}")
    if solver not in _PROJECTION:
        raise ValueError(f"solver must be one of {_PROJECTION}, not {solver!r}")
    t = mesh.topology
    cot = cotan_laplacian_values(mesh)
    rows, cols = jnp.asarray(t.pattern_rows), jnp.asarray(t.pattern_cols)

    def retract(z):
        return centre + radius * (z - centre) / jnp.linalg.norm(z - centre, axis=1, keepdims=True)

    def apply_c(z):
        return jax.ops.segment_sum(cot[:, None] * z[cols], rows, num_segments=t.n_vertices)

    y, steps, converged = retract(x), 0, solver == "radial"
    for steps in range(1, int(max_steps) + 1 if solver == "dirichlet" else 1):
        frames = _tangent_frames(y, centre)  # (V, 3, 2)
        # (Tᵀ C T) a = −Tᵀ C (y − x): the 2×2 block (r, c) is C_rc T_rᵀ T_c
        blocks = cot[:, None, None] * jnp.einsum("pia,pib->pab", frames[rows], frames[cols])
        rhs = -jnp.einsum("via,vi->va", frames, apply_c(y - x)).reshape(-1)
        a = solve(_tangent_pattern(t), blocks.reshape(-1), rhs, backend=backend).reshape(-1, 2)
        move = jnp.einsum("via,va->vi", frames, a)
        y = retract(y + move)
        if float(jnp.max(jnp.linalg.norm(move, axis=1))) <= tol * radius:
            converged = True
            break
    energy, flips = _projection_checks(mesh, x, y, centre)
    flips = int(flips)
    if flips:
        raise FoldError(f"sphere projection: {flips} triangle(s) face inward; the mesh is too far "
                        f"from round (roundness {roundness(x):.3g}): flow it further first")
    return SphereProjection(vertices=y, centre=centre, radius=radius, energy=float(energy),
                            steps=steps, converged=converged)


class FlowPath(eqx.Module):
    """The path of a curvature flow: one row per accepted state (the input is row 0).

    Attributes
    ----------
    vertices : (S, V, 3) positions per state.
    willmore : (S,) energy ``∫ (H − H₀)² dA`` (``H₀ = 0``: Willmore energy, → 4π when round).
    roundness : (S,) max radial deviation from the best-fit sphere / radius (:func:`roundness`).
    tau : (S−1,) time step of each accepted step.
    residual : (S−1,) integrability (Poisson, Eq. 4.7) residual of each step's spin transform.
    period_defect : (S−1,) closing defect of each step (``SpinResult.period_defect``: the
        largest relative period of the transformed edges around a homology generator; 0 on a
        sphere).
    angle_distortion_mean, angle_distortion_max : (S,) mean and max |corner angle − input's|,
        degrees (a conformal map keeps them 0).
    area_distortion : (S,) area-weighted RMS of ``log(A_t / A_t⁰)`` with the total area scaled
        out (how non-uniformly the triangles were scaled).
    min_angle : (S,) smallest corner angle, degrees.
    area_ratio : (S,) largest / smallest vertex area (conformal crowding: see ``max_area_ratio``).
    seconds : (S,) wall time from the start to each state.
    steps : accepted steps.
    rejected : steps rejected and retried with a smaller τ.
    converged : whether a stopping tolerance (not the step budget) ended the flow.
    history : one line per step (also what ``progress`` received).
    """

    vertices: Float[Array, "S V 3"]
    willmore: Float[Array, " S"]
    roundness: Float[Array, " S"]
    tau: Float[Array, " S1"]
    residual: Float[Array, " S1"]
    period_defect: Float[Array, " S1"]
    angle_distortion_mean: Float[Array, " S"]
    angle_distortion_max: Float[Array, " S"]
    area_distortion: Float[Array, " S"]
    min_angle: Float[Array, " S"]
    area_ratio: Float[Array, " S"]
    seconds: Float[Array, " S"]
    steps: int
    rejected: int
    converged: bool
    history: tuple = eqx.field(static=True)
    topology: object = eqx.field(static=True)

    def frame(self, k: int = -1) -> Mesh:
        """State ``k`` (default: the last) as a :class:`Mesh`."""
        return Mesh(self.vertices[k], self.topology, validate=False)

    @property
    def mesh(self) -> Mesh:
        """The final state."""
        return self.frame(-1)


def _closing_projection(mesh: Mesh, rho, free=None, constraints=None, closing_steps=0):
    """Project ρ onto first-order closing changes.

    Genus 0: M_V-orthogonal to ``{1, N_x, N_y, N_z}``. With a ``free`` mask, ρ is zero off it
    and the projection is taken in ``M_V`` restricted to the free vertices: the closest such ρ
    in the M_V norm. Genus g > 0 (``constraints`` of :func:`qsa_jax._closing.closing_constraints`):
    also onto the null space of the linearised periods, then ``closing_steps`` chord steps that
    remove the periods left at second order (:func:`qsa_jax._closing.closing_projection`).
    """
    if constraints is not None:
        return closing_projection(mesh, rho, constraints=constraints, max_steps=closing_steps)
    if free is None:
        return normalize_rho(mesh, rho, normalize="project")
    from .geometry import vertex_normals

    w = vertex_areas(mesh) * free
    basis = jnp.concatenate([jnp.ones_like(rho)[:, None], vertex_normals(mesh)], axis=1)
    gram = basis.T @ (w[:, None] * basis)
    coeff = jnp.linalg.solve(gram, basis.T @ (w * rho))
    return (rho - basis @ coeff) * free


def _fold_check(old: Mesh, new: SpinResult, min_angle: float) -> str | None:
    """Why the step folds the mesh, or None: a face whose normal turns against λ̄ N λ (the
    spin's rotation of its old normal) has flipped; a corner below ``min_angle`` collapses."""
    lam_f = jnp.mean(new.lam[old.faces], axis=1)
    n_old = quat.from_vector(face_normals(old))
    rotated = quat.vector_part(quat.multiply(quat.multiply(quat.conjugate(lam_f), n_old), lam_f))
    flips = int(jnp.sum(jnp.sum(rotated * face_normals(new.mesh), axis=1) <= 0.0))
    if flips:
        return f"{flips} triangle(s) flip"
    smallest = float(jnp.degrees(jnp.min(corner_angles(new.mesh))))
    if not smallest > min_angle:
        return f"smallest angle {smallest:.3g}° below {min_angle:.3g}°"
    return None


def _area_ratio(mesh: Mesh) -> float:
    a = vertex_areas(mesh)
    return float(jnp.max(a) / jnp.min(a))


def _distortion(source: Mesh, mesh: Mesh):
    d = jnp.degrees(jnp.abs(corner_angles(mesh) - corner_angles(source)))
    a0, a = face_areas(source), face_areas(mesh)
    log_ratio = jnp.log(a / a0) - jnp.log(jnp.sum(a) / jnp.sum(a0))
    area = jnp.sqrt(jnp.sum(a0 * log_ratio**2) / jnp.sum(a0))
    return float(jnp.mean(d)), float(jnp.max(d)), float(area)


def _check_options(tau, max_steps, tol, preserve, tau_min, tau_max):
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be a positive number, not {tau!r}")
    if int(max_steps) < 0:
        raise ValueError(f"max_steps must be ≥ 0, not {max_steps!r}")
    if tol is not None and not tol > 0:
        raise ValueError(f"tol must be positive or None, not {tol!r}")
    if preserve not in _PRESERVE:
        raise ValueError(f"preserve must be one of {_PRESERVE}, not {preserve!r}")
    if not 0 < tau_min <= tau <= tau_max:
        raise ValueError(f"need 0 < tau_min ≤ tau ≤ tau_max, got {tau_min}, {tau}, {tau_max}")


def _free_mask(mesh: Mesh, fixed):
    if fixed is None:
        return None
    fixed = np.asarray(fixed)
    if fixed.dtype != bool:
        idx = fixed.astype(np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= mesh.n_vertices):
            raise ValueError(f"fixed vertex indices must lie in [0, {mesh.n_vertices})")
        fixed = np.zeros(mesh.n_vertices, bool)
        fixed[idx] = True
    if fixed.shape != (mesh.n_vertices,):
        raise ValueError(f"fixed must be a ({mesh.n_vertices},) mask or vertex indices, "
                         f"got shape {fixed.shape}")
    if fixed.all():
        raise ValueError("fixed covers every vertex: nothing is left to flow")
    return jnp.asarray(~fixed, dtype=jnp.float64)


@jax.jit
def _rayleigh_quotient(mesh: Mesh, rho, lam):
    """``λᵀE(ρ)λ / λᵀM_Vλ`` on ``mesh``: with ``E = A†M_F A`` (Eq. 4.5), ``λᵀEλ = Σ_t A_t |(Aλ)_t|²``,
    an upper bound of the smallest eigenvalue of ``E λ = γ M_V λ`` for any λ."""
    r = face_residual(mesh, lam, rho)
    return jnp.sum(face_areas(mesh) * jnp.sum(r**2, axis=1)) / jnp.sum(
        vertex_areas(mesh) * jnp.sum(lam**2, axis=1))


class _ShiftPredictor:
    """The spectral shift of a flow step's eigensolve, predicted from the previous solve.

    The previous eigenvector's Rayleigh quotient θ on the new mesh and ρ bounds the new γ
    from above; the ratio γ/θ of the previous solve (at the same τ) calibrates it from below:
    σ = (1 − margin) (γ/θ)_prev θ, and the eigensolve factors ``E − σ M_V``
    (``spin_transform(..., shift=−σ)``). Measured along flows the ratio rises as the steps
    settle, so the previous one lies below the next (docs/flow.md). A τ that changed (a
    rejection or growth) starts over: one solve with the default shift, one to calibrate. If σ
    lands above γ the eigensolver falls back to the default shift (one failed factorisation)
    and the margin doubles.
    """

    def __init__(self, margin: float = 0.05):
        self.margin = margin
        self.lam = None  # eigenvector of the last solve, with its τ
        self.tau = None
        self.ratio = None  # γ/θ of the last solve, with its τ
        self.ratio_tau = None
        self.theta = None

    def shift(self, mesh: Mesh, rho, tau: float):
        """``−σ`` for the solve at (mesh, ρ, τ), or None (the default shift)."""
        self.theta = None
        if self.lam is None or self.tau != tau:
            return None
        self.theta = float(_rayleigh_quotient(mesh, rho, self.lam))
        if self.ratio is None or self.ratio_tau != tau or not np.isfinite(self.theta):
            return None
        return -(1.0 - self.margin) * min(self.ratio, 1.0) * self.theta

    def update(self, out: SpinResult, tau: float, fallback: bool) -> None:
        """Record the solve's eigenpair (and the calibration γ/θ, if θ was computed)."""
        if fallback:
            self.margin = min(2 * self.margin, 0.5)
        if self.theta is not None and self.theta > 0:
            self.ratio, self.ratio_tau = float(out.eigenvalue) / self.theta, tau
        self.lam, self.tau = out.lam, tau


def _retry_tau(tau: float, rows: dict, max_residual: float, over: SpinResult | None) -> float:
    """τ after a rejected step: half of it, but not below the last accepted τ when the rejected
    one was grown from it. A grown τ rejected for its residual (``over``, the first retry only)
    is retried where the secant through the last accepted step's residual and this one's
    reaches 0.9·max_residual, within 10–90 % of the way back: the residual grows faster than
    linearly in τ on thin parts (the bunny's ears), so growth overshoots, and halving would
    give up the whole gain."""
    if not rows["tau"] or tau <= rows["tau"][-1]:
        return tau / 2
    last, r0 = rows["tau"][-1], rows["residual"][-1]
    if over is None:
        return max(tau / 2, last)
    r1 = float(over.poisson_residual)
    t = (0.9 * max_residual - r0) / (r1 - r0) if r1 > r0 else 0.5
    return last + (tau - last) * float(np.clip(t, 0.1, 0.9))


def _curvature_flow(mesh, *, h0, max_steps, tau, adaptive, tol, round_tol, preserve, fixed,
                    min_angle, tau_min, tau_max, growth, max_residual, eigen_tol, progress, backend,
                    what, closing_steps=2, max_area_ratio=1e15, predict_shift=True):
    tau_max = tau if tau_max is None else tau_max
    _check_options(tau, max_steps, tol, preserve, tau_min, tau_max)
    require_surface(mesh, what)
    genus = mesh.topology.genus
    if mesh.topology.boundary_loops:
        raise MeshError(f"{what} needs a closed surface, but it has "
                        f"{len(mesh.topology.boundary_loops)} boundary loops; close the holes")
    if genus and fixed is not None:
        raise ValueError(f"{what}: fixed= is for genus 0 only (this surface has genus {genus})")
    if not max_area_ratio > 1:
        raise ValueError(f"max_area_ratio must be > 1, not {max_area_ratio!r}")
    if int(closing_steps) != closing_steps or closing_steps < 0:
        raise ValueError(f"closing_steps must be a non-negative integer, not {closing_steps!r}")
    # W's minimum: 4π (sphere), 2π² (genus 1, the Clifford torus: Marques–Neves); unknown above
    w_min = {0: 4 * np.pi, 1: 2 * np.pi**2}.get(genus)
    progress = progress_callback(progress)
    free = _free_mask(mesh, fixed)
    volume0 = signed_volume(mesh)
    angle0 = float(jnp.degrees(jnp.min(corner_angles(mesh))))
    floor = angle0 / 4.0 if min_angle is None else float(min_angle)
    start = time.perf_counter()

    def energy(m):
        return float(willmore_energy(m, h0(m)))

    states = [np.asarray(mesh.vertices)]
    rows = dict(willmore=[energy(mesh)], roundness=[roundness(mesh.vertices)], tau=[],
                residual=[], period=[], dist=[(0.0, 0.0, 0.0)], min_angle=[angle0], seconds=[0.0],
                area_ratio=[_area_ratio(mesh)])
    history, current, rejected = [], mesh, 0
    # each step's eigensolve is a cold one on a new mesh: shift it below a predicted γ instead
    # (host back ends: there a shift above γ falls back to the default instead of failing)
    predictor = _ShiftPredictor() if predict_shift and linalg.get_backend(backend).on_host \
        else None

    def done():
        if (tol is not None and h0 is _zero and w_min is not None
                and rows["willmore"][-1] / w_min - 1 <= tol):
            return True
        return round_tol is not None and rows["roundness"][-1] <= round_tol

    while len(rows["tau"]) < max_steps and not done():
        k = len(rows["tau"]) + 1
        solver_failures, retried = 0, False
        # the periods' Jacobian depends on the mesh only: once per step, not per retry
        constraints = closing_constraints(current, backend=backend) if genus else None
        while True:
            H = mean_curvature(current)
            rho = _closing_projection(current, -tau * (H - h0(current)), free, constraints,
                                      closing_steps)
            try:
                shift = None if predictor is None else predictor.shift(current, rho, tau)
                fallbacks = linalg.counters()["shift_fallbacks"]
                out = spin_transform(current, rho, normalize="none", placement="area",
                                     backend=backend, tol=eigen_tol, max_steps=1000, shift=shift)
                if predictor is not None:
                    predictor.update(out, tau, linalg.counters()["shift_fallbacks"] > fallbacks)
                problem = None if np.all(np.isfinite(np.asarray(out.vertices))) else \
                    "non-finite vertices"
            except (ConvergenceError, FactorizationError, ValueError, RuntimeError) as err:
                # inside the compiled spin transform the solver's error arrives wrapped by XLA
                names = ("ConvergenceError", "FactorizationError")
                if not isinstance(err, (ConvergenceError, FactorizationError)) and not any(
                        n in str(err) for n in names):
                    raise
                out, problem = None, "spin transform failed: " + str(err).splitlines()[-1][:160]
                solver_failures += 1
            if problem is None:
                problem = _fold_check(current, out, floor)
            if problem is None and adaptive and float(out.poisson_residual) > max_residual:
                problem = (f"integrability residual {float(out.poisson_residual):.3g} > "
                           f"max_residual={max_residual:g}")
            if problem is None:
                new = out.mesh
                if preserve == "volume":
                    centre = jnp.mean(new.vertices, axis=0)
                    s = (volume0 / signed_volume(new)) ** (1.0 / 3.0)
                    new = new.with_vertices(centre + s * (new.vertices - centre))
                w_new = energy(new)
                if not np.isfinite(w_new):
                    problem = "non-finite energy"
                elif adaptive and w_new > rows["willmore"][-1]:
                    problem = f"energy rises ({w_new:.6g} > {rows['willmore'][-1]:.6g})"
            if problem is None:
                break
            # three failed solves in a row: the current mesh, not the step size, is the
            # problem (measured on wolf0: the residual stays at 2e-4 down to τ = 0.002)
            if not adaptive or tau / 2 < tau_min or solver_failures >= 3:
                kind = FoldError if ("flip" in problem or "angle" in problem) else FlowError
                raise kind(f"{what}: step {k} with tau={tau:.3g}: {problem}. "
                           + ("Lower tau, or use adaptive=True." if not adaptive else
                              f"No tau ≥ tau_min={tau_min:g} gives an admissible step; the "
                              "mesh may need remeshing (thin parts pinch)."))
            rejected += 1
            history.append(f"step {k}: tau={tau:.3g} rejected: {problem}")
            if progress is not None:
                progress(Progress("flow", f"rejected (tau={tau:.3g}: {problem})", step=k,
                                  seconds=time.perf_counter() - start))
            tau = _retry_tau(tau, rows, max_residual, out if problem.startswith("integrability")
                             and not retried else None)
            retried = True
        ratio = _area_ratio(new)
        if ratio > max_area_ratio:
            # conformal crowding (measured on wolf0): whole regions shrink by orders of
            # magnitude per step; past ~1e15 float64 cannot resolve the mass matrix, and the
            # eigensolver stalls at ~1e-4 even for ρ = 0
            a = np.asarray(vertex_areas(new))
            tiny = int(np.sum(a < 1e-9 * a.sum()))
            raise FlowError(
                f"{what}: step {k} would crowd the mesh: the vertex areas span a factor "
                f"{ratio:.3g} > max_area_ratio={max_area_ratio:g} ({tiny} of {len(a)} vertices "
                f"below 1e-9 of the total area). A conformal map squeezes long or thin parts "
                "exponentially; this mesh cannot be flowed further in float64. Remesh the thin "
                "parts, or stop earlier (max_steps).")
        current = new
        states.append(np.asarray(new.vertices))
        rows["area_ratio"].append(ratio)
        rows["willmore"].append(w_new)
        rows["roundness"].append(roundness(new.vertices))
        rows["tau"].append(tau)
        rows["residual"].append(float(out.poisson_residual))
        rows["period"].append(float(out.period_defect))
        rows["dist"].append(_distortion(mesh, new))
        rows["min_angle"].append(float(jnp.degrees(jnp.min(corner_angles(new)))))
        rows["seconds"].append(time.perf_counter() - start)
        history.append(f"step {k}: tau={tau:.3g} W/4pi={w_new / (4 * np.pi):.6g} "
                       f"roundness={rows['roundness'][-1]:.3g} "
                       f"residual={rows['residual'][-1]:.2g}"
                       + (f" period_defect={rows['period'][-1]:.2g}" if genus else ""))
        if progress is not None:
            progress(Progress("flow", f"tau={tau:.3g} roundness={rows['roundness'][-1]:.3g}",
                              step=k, seconds=rows["seconds"][-1], value=w_new / (4 * np.pi)))
        if adaptive:
            # grow only if the residual, extrapolated linearly in τ, stays admissible: an
            # attempt that the residual rule rejects costs a whole spin transform (armadillo:
            # one rejection per step with unconditional growth)
            grown = min(tau * growth, tau_max)
            if rows["residual"][-1] * grown / tau <= max_residual:
                tau = grown

    converged = done()
    dist = np.asarray(rows["dist"])
    return FlowPath(
        vertices=jnp.asarray(np.stack(states)),
        willmore=jnp.asarray(rows["willmore"]),
        roundness=jnp.asarray(rows["roundness"]),
        tau=jnp.asarray(rows["tau"]),
        residual=jnp.asarray(rows["residual"]),
        period_defect=jnp.asarray(rows["period"]),
        angle_distortion_mean=jnp.asarray(dist[:, 0]),
        angle_distortion_max=jnp.asarray(dist[:, 1]),
        area_distortion=jnp.asarray(dist[:, 2]),
        min_angle=jnp.asarray(rows["min_angle"]),
        area_ratio=jnp.asarray(rows["area_ratio"]),
        seconds=jnp.asarray(rows["seconds"]),
        steps=len(rows["tau"]),
        rejected=rejected,
        converged=bool(converged),
        history=tuple(history),
        topology=mesh.topology,
    )


def _zero(mesh):
    return 0.0


def _mean_h(mesh):
    a = vertex_areas(mesh)
    return jnp.sum(a * mean_curvature(mesh)) / jnp.sum(a)


def willmore_flow(
    mesh: Mesh,
    *,
    max_steps: int = 10,
    tau: float = 1.0,
    adaptive: bool = True,
    tol: float | None = 1e-3,
    round_tol: float | None = None,
    preserve: str = "area",
    fixed=None,
    min_angle: float | None = None,
    tau_min: float = 1e-3,
    tau_max: float | None = None,
    growth: float = 2.0,
    max_residual: float = 0.05,
    eigen_tol: float = 1e-7,
    closing_steps: int = 2,
    max_area_ratio: float = 1e15,
    progress=None,
    backend: str | None = None,
) -> FlowPath:
    """Conformal Willmore flow in curvature space (Crane et al. 2013; thesis Ch. 3.2–3.4).

    Each step spin-transforms the current mesh (Eqs. 4.4–4.8) with
    ``ρ = P(−τ H)``, ``P`` the closing projection (module docstring), so that by Eq. (3.6) the
    half-density ``H|df|`` loses (to first order) ``τ`` times its closing-compatible part.

    Parameters
    ----------
    mesh : Mesh
        Closed, connected, outward, of any genus (else :class:`MeshError`). For genus g > 0
        the closing projection also removes the linearised periods around the 2g homology
        generators (:func:`qsa_jax._closing.closing_projection`), and ``FlowPath.period_defect``
        reports what is left after each step.
    max_steps : int
        Step budget (accepted steps).
    tau : float
        Time step (``τ = 1`` removes the curvature's admissible part in one linearised step).
    adaptive : bool
        ``True``: a step that would raise W or fold the mesh is retried with ``τ/2`` (down to
        ``tau_min``, or after three failed solves in a row, then :class:`FoldError` /
        :class:`FlowError`); after an accepted step τ grows
        by ``growth`` up to ``tau_max`` if the step's residual times ``growth`` is at most
        ``max_residual`` (default ``tau``: τ only backs off and recovers; a
        larger cap was measured to raise W, docs/flow.md). ``False``: fixed τ; a folding or
        non-finite step raises.
    max_residual : float
        Adaptive only: a step whose integrability (Poisson) residual exceeds this is retried with
        ``τ/2``, or, where τ had just grown, between the last accepted τ and this one, on the
        secant of the two residuals (then halving, not below the last accepted τ). The residual
        measures how far the requested curvature change is from a
        spin transformation; above ~5% the least-squares integration distorts angles (on spot,
        τ = 1 from the input: residual 0.095 and 57° max angle change; τ = 0.5: 0.023, 20°).
    tol : float or None
        Stop when ``W/W_min − 1 ≤ tol``, with ``W_min = 4π`` (genus 0) or ``2π²`` (genus 1, the
        Clifford torus); not used for genus ≥ 2 (the minimum is not known).
    round_tol : float or None
        Stop when :func:`roundness` ≤ ``round_tol``.
    preserve : {"area", "volume"}
        Keep the input's total area (the spin's ``placement="area"``) or its enclosed volume.
    fixed : (V,) bool mask or vertex indices, optional
        Region whose curvature half-density is kept: ρ = 0 there (the projection is taken over
        the free part). The region's shape is kept up to a similarity to first order only, as
        λ still varies over it.
    min_angle : float, optional
        A step whose smallest corner angle (degrees) falls below this is a fold; default a
        quarter of the input's smallest angle.
    eigen_tol : float
        Relative residual tolerance of each step's eigensolve (the spin's ``tol``). Looser than
        ``spin_transform``'s 1e-10: near the sphere the smallest eigenvalue of blub's ``E``
        stalls at residual ~3e-8 for every τ, and a flow step needs far less (its
        integrability residual is ~1e-3).
    closing_steps : int
        Genus g > 0 only: chord corrections after the linear period projection (each one
        eigensolve), driving the actual periods of the step toward zero.
    max_area_ratio : float
        A step after which the largest / smallest vertex area exceeds this raises
        :class:`FlowError` (conformal crowding: thin or long parts shrink exponentially under
        a conformal map; near 1/eps of float64 the eigensolve can no longer converge).
    progress : None, True or callable ``(Progress)``
        One report per accepted step (``step``, ``seconds`` since the start, ``value`` = W/4π)
        and per rejected step.
    backend : linear algebra back end (:mod:`qsa_jax.linalg`).

    Returns
    -------
    FlowPath

    Raises
    ------
    MeshError : not one closed, outward surface.
    FoldError : a step folds the mesh at the smallest τ allowed (or at the fixed τ).
    FlowError : no step lowers W at ``tau_min``, or values turn non-finite.
    ValueError : an option is invalid.

    Example
    -------
    >>> path = willmore_flow(load_mesh("spot.obj"), max_steps=10)  # doctest: +SKIP
    >>> float(path.willmore[-1] / (4 * np.pi)) - 1 < 1e-2  # doctest: +SKIP
    True
    """
    return _curvature_flow(mesh, h0=_zero, max_steps=max_steps, tau=tau, adaptive=adaptive,
                           tol=tol, round_tol=round_tol, preserve=preserve, fixed=fixed,
                           min_angle=min_angle, tau_min=tau_min, tau_max=tau_max,
                           growth=growth, max_residual=max_residual, eigen_tol=eigen_tol,
                           progress=progress, backend=backend, what="Willmore flow",
                           closing_steps=closing_steps, max_area_ratio=max_area_ratio)


def cmc_flow(
    mesh: Mesh,
    *,
    max_steps: int = 10,
    tau: float = 1.0,
    adaptive: bool = True,
    round_tol: float | None = None,
    preserve: str = "volume",
    fixed=None,
    min_angle: float | None = None,
    tau_min: float = 1e-3,
    tau_max: float | None = None,
    growth: float = 2.0,
    max_residual: float = 0.05,
    eigen_tol: float = 1e-7,
    closing_steps: int = 2,
    max_area_ratio: float = 1e15,
    progress=None,
    backend: str | None = None,
) -> FlowPath:
    """Constant-mean-curvature flow in curvature space (Crane et al. 2013, Sec. 6).

    Descends ``∫ (H − H̄)² dA`` with ``H̄`` the current area-weighted mean curvature:
    ``ρ = P(−τ (H − H̄))``. On a closed genus-0 surface the closing projection removes
    constants, so without ``fixed`` this is the Willmore flow's step; with a fixed region the
    constant survives on the free part and the free part flows to constant H (a CMC patch).
    The energy recorded in ``willmore`` is ``∫ (H − H̄)² dA`` (0 on a CMC surface). Volume is
    preserved by default. Parameters as in :func:`willmore_flow`.

    Example
    -------
    >>> path = cmc_flow(mesh, fixed=np.arange(100))  # doctest: +SKIP
    """
    return _curvature_flow(mesh, h0=_mean_h, max_steps=max_steps, tau=tau, adaptive=adaptive,
                           tol=None, round_tol=round_tol, preserve=preserve, fixed=fixed,
                           min_angle=min_angle, tau_min=tau_min, tau_max=tau_max,
                           growth=growth, max_residual=max_residual, eigen_tol=eigen_tol,
                           progress=progress, backend=backend, what="CMC flow",
                           closing_steps=closing_steps, max_area_ratio=max_area_ratio)


class SphereResult(eqx.Module):
    """Output of :func:`to_sphere`.

    Attributes
    ----------
    vertices : (V, 3) the round mesh: the flow's last state put onto its best-fit sphere by
        :func:`sphere_projection` (or the flow's last state itself, ``project_at=None``).
    centre, radius : the sphere (best fit of the flow's last state).
    roundness : max radial deviation / radius of ``vertices``.
    flow_roundness : the same, of the flow's last state (before the projection).
    willmore_excess : ``W/4π − 1`` of ``vertices``.
    steps : flow steps, plus one if the projection ran.
    projected : whether the projection ran.
    angle_change_mean, angle_change_max : corner-angle change of the projection, degrees.
    converged : roundness ≤ the requested tolerance.
    path : the :class:`FlowPath` (the flow only, without the projection).
    """

    vertices: Float[Array, "V 3"]
    centre: Float[Array, " 3"]
    radius: float
    roundness: float
    flow_roundness: float
    willmore_excess: float
    steps: int
    projected: bool
    angle_change_mean: float
    angle_change_max: float
    converged: bool
    path: FlowPath

    @property
    def mesh(self) -> Mesh:
        return Mesh(self.vertices, self.path.topology, validate=False)


def to_sphere(mesh: Mesh, *, round_tol: float = 1e-4, max_steps: int = 30,
              project_at: float | None = 0.05, solver: str = "radial", strict: bool = False,
              progress=None, **flow_options) -> SphereResult:
    """Flow a closed genus-0 mesh until round (Willmore flow, then a projection onto its sphere).

    Round means max radial deviation from the best-fit sphere ≤ ``round_tol`` × radius.
    :func:`willmore_flow` runs until the roundness is ≤ ``project_at`` (or ``round_tol``), then
    :func:`sphere_projection` (``solver``) puts the vertices onto the best-fit sphere: one more
    step, which on flowed meshes changes corner angles by a few hundredths of a degree on
    average (docs/flow.md). The flow alone stalls near 5e-3 on irregular meshes, because the
    discrete W is not minimised by a mesh on a sphere; ``project_at=None`` returns the flow's
    state as it is. The flow also stops after ``max_steps``; then ``converged`` is False, and
    ``strict=True`` raises :class:`FlowError` instead of warning. ``flow_options`` (``tau``,
    ``max_residual``, ``backend``, ...) go to :func:`willmore_flow`.

    Example
    -------
    >>> s = to_sphere(load_mesh("spot.obj"))  # doctest: +SKIP
    >>> s.roundness <= 1e-4, s.steps  # doctest: +SKIP
    """
    require_sphere(mesh, "to_sphere")
    if project_at is not None and not project_at > 0:
        raise ValueError(f"project_at must be positive or None, not {project_at!r}")
    if solver not in _PROJECTION:
        raise ValueError(f"solver must be one of {_PROJECTION}, not {solver!r}")
    stop = round_tol if project_at is None else max(round_tol, project_at)
    for name in ("tol", "round_tol"):
        if name in flow_options:
            raise TypeError(f"to_sphere sets willmore_flow's {name}= itself (use round_tol "
                            "and project_at)")
    backend = flow_options.get("backend")
    path = willmore_flow(mesh, max_steps=max_steps, tol=None, round_tol=stop,
                         progress=progress, **flow_options)
    last = path.mesh
    x = np.asarray(last.vertices)
    centre, radius = _best_sphere(x)
    r_flow = float(path.roundness[-1])
    projected = project_at is not None and r_flow <= project_at and r_flow > round_tol
    change = (0.0, 0.0)
    if projected:
        proj = sphere_projection(last, solver=solver, centre=centre, radius=radius,
                                 backend=backend)
        d = jnp.degrees(jnp.abs(corner_angles(last.with_vertices(proj.vertices))
                                - corner_angles(last)))
        x, change = np.asarray(proj.vertices), (float(jnp.mean(d)), float(jnp.max(d)))
        if progress is not None:
            progress_callback(progress)(Progress(
                "flow", f"projected onto the sphere ({solver}): angles change "
                f"{change[0]:.3g}° mean, {change[1]:.3g}° max", step=path.steps + 1))
    r = roundness(x)
    out_mesh = last.with_vertices(jnp.asarray(x))
    excess = float(willmore_energy(out_mesh)) / (4 * np.pi) - 1
    converged = r <= round_tol
    if not converged:
        msg = (f"to_sphere: roundness {r:.3g} > {round_tol:g} after {path.steps} steps "
               f"(W/4pi - 1 = {excess:.3g}); raise max_steps, raise project_at or loosen "
               "round_tol")
        if strict:
            raise FlowError(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    return SphereResult(vertices=jnp.asarray(x), centre=jnp.asarray(centre), radius=radius,
                        roundness=r, flow_roundness=r_flow, willmore_excess=excess,
                        steps=path.steps + int(projected), projected=bool(projected),
                        angle_change_mean=change[0], angle_change_max=change[1],
                        converged=bool(converged), path=path)


def from_sphere(sphere, rho, **spin_options) -> SpinResult:
    """The spin transformation of a sphere by ρ (Eq. 3.10: ``ρ|df| = H̃|df̃| − H|df|``).

    ``sphere`` is a :class:`Mesh`, a :class:`SphereResult` or an :class:`Encoding`;
    ``spin_options`` go to :func:`qsa_jax.spin_transform` (default ``"mean"`` normalisation).
    """
    return spin_transform(_sphere_mesh(sphere), rho, **spin_options)


def _sphere_mesh(sphere) -> Mesh:
    if isinstance(sphere, Mesh):
        return sphere
    if isinstance(sphere, (SphereResult, Encoding)):
        return sphere.mesh
    raise TypeError(f"expected a Mesh, SphereResult or Encoding, not {type(sphere).__name__}")


class Encoding(eqx.Module):
    """A mesh as a point of the conformal shape space of a sphere (Ch. 3.4): ``(sphere, ρ)``.

    Attributes
    ----------
    sphere : (V, 3) the round source mesh (for ``solver="exact"`` the sphere's vertices as
        moved on it by the solve: encodings of two meshes then lie on different spheres).
    rho : (V,) curvature potential ("mean"-normalised) with ``spin(sphere, ρ) ≃ mesh``.
    scale, rotation, translation : the similarity taking ``spin(sphere, ρ)`` onto the mesh.
    distance : RMS distance (M_V-weighted) of the decoded mesh to the input / its radius.
    max_error : max vertex distance of the decoded mesh to the input / its radius.
    solver, steps : ``"exact"`` (and its Newton steps, all continuation steps together) or
        the fixed-sphere fit's solver (``"newton"``, ``"levenberg_marquardt"``) and steps.
    """

    sphere: Float[Array, "V 3"]
    rho: Float[Array, " V"]
    scale: float
    rotation: Float[Array, "3 3"]
    translation: Float[Array, " 3"]
    distance: float
    max_error: float
    solver: str
    steps: int
    topology: object = eqx.field(static=True)

    @property
    def mesh(self) -> Mesh:
        """The sphere as a :class:`Mesh`."""
        return Mesh(self.sphere, self.topology, validate=False)


def decode(encoding: Encoding, rho=None) -> Float[Array, "V 3"]:
    """``spin(sphere, ρ)`` placed by the encoding's similarity (ρ defaults to its own)."""
    rho = encoding.rho if rho is None else rho
    v = from_sphere(encoding, rho).vertices
    return encoding.scale * v @ encoding.rotation.T + encoding.translation


_ENCODE_SOLVERS = ("exact", "fixed")


def encode(mesh: Mesh, *, sphere=None, solver: str = "exact", tol: float = 1e-12,
           max_steps: int = 0, continuation: bool = True, progress=None,
           **sphere_options) -> Encoding:
    """``(sphere, ρ)`` with ``spin(sphere, ρ)`` reproducing ``mesh`` up to a similarity.

    The sphere is :func:`to_sphere` of the mesh (or the given :class:`SphereResult` or
    :class:`Mesh`, same connectivity, its vertices on a sphere).

    Parameters
    ----------
    mesh : closed genus-0 Mesh.
    sphere : SphereResult, Mesh or None (then ``to_sphere(mesh, **sphere_options)``).
    solver : {"exact", "fixed"}
        ``"exact"``: Newton on ρ, the spinor λ, the eigenvalue γ *and* the sphere's vertex
        positions, which slide on the (exactly round) sphere: the eigen equation (Eqs. 4.4–4.5)
        and the Poisson equation with the mesh's positions (Eqs. 4.6–4.8) plus the ``"mean"``
        normalisation of ρ with the sphere's masses are a square system then (module
        :mod:`qsa_jax._encode`), solved by continuation from the sphere itself (ρ = 0) along
        the straight line of vertex positions to the mesh. The returned sphere is the moved
        one: same centre and radius, other vertex positions. ``"fixed"``: the sphere's vertices
        stay; ρ comes from :func:`qsa_jax.fit.fit_curvature_potential` (joint Newton on
        ``(ρ, λ)``), which reproduces only meshes that are spin transformations of that sphere
        (7V equations in 5V + 1 unknowns), but gives encodings of several meshes on one
        sphere, as :func:`interpolate` needs.
    tol : ``"exact"``: tolerance of the scaled equations and of the normalisation of ρ.
    max_steps : ``"exact"``: Newton steps per continuation step (0: 30). ``"fixed"``: 0 runs
        Newton alone (up to 20 steps), > 0 lets Levenberg–Marquardt continue where Newton
        stalls (slow: minutes on 600 vertices).
    continuation : ``"fixed"`` with a :class:`SphereResult`: fit the flow's states from the
        sphere backwards to the input, each from the previous ρ.
    progress : None, True or a callable of one :class:`Progress`.

    Returns
    -------
    Encoding
        The decoded mesh's error is measured, not assumed (``distance``, ``max_error``).

    Raises
    ------
    ConvergenceError
        ``"exact"``: the continuation stalled (its step fell below 1/256 of the way).

    Example
    -------
    >>> enc = encode(mesh)  # doctest: +SKIP
    >>> np.abs(decode(enc) - mesh.vertices).max()  # doctest: +SKIP
    """
    require_sphere(mesh, "encoding")
    if solver not in _ENCODE_SOLVERS:
        raise ValueError(f"solver must be one of {_ENCODE_SOLVERS}, not {solver!r}")
    if not (tol > 0 and int(max_steps) >= 0):
        raise ValueError(f"tol must be positive and max_steps ≥ 0, not {tol!r}, {max_steps!r}")
    progress, start = progress_callback(progress), time.perf_counter()
    if sphere is None:
        sphere = to_sphere(mesh, progress=progress, **sphere_options)
    source = _sphere_mesh(sphere)
    if source.topology != mesh.topology:
        raise MeshError("the sphere must have the mesh's connectivity (identical faces)")
    if solver == "exact":
        if isinstance(sphere, SphereResult):
            centre, radius = np.asarray(sphere.centre), sphere.radius
        else:
            centre, radius = _best_sphere(np.asarray(source.vertices))
        vertices, rho, steps = exact_encoding(
            source, [np.asarray(mesh.vertices)], centre=centre, radius=radius, tol=tol,
            max_steps=max_steps or 30, progress=progress)
        source = source.with_vertices(jnp.asarray(vertices))
        init = normalize_rho(source, jnp.asarray(rho))
    else:
        init, steps, solver = _fixed_sphere_rho(mesh, sphere, source, max_steps, continuation,
                                                progress, start)
    v = spin_transform(source, init).vertices
    if not bool(jnp.all(jnp.isfinite(v))):
        raise ConvergenceError("encode: the decoded mesh is not finite (the spin "
                               "transformation of the encoding failed); try solver='fixed'")
    mass = vertex_areas(mesh)
    aligned, (s, rot, t) = procrustes_align(v, mesh.vertices, mass)
    radius = float(jnp.sqrt(jnp.max(jnp.sum((mesh.vertices - jnp.mean(mesh.vertices, 0))**2, 1))))
    err = jnp.linalg.norm(aligned - mesh.vertices, axis=1)
    return Encoding(sphere=source.vertices, rho=init, scale=float(s),
                    rotation=rot, translation=t,
                    distance=float(jnp.sqrt(jnp.sum(mass * err**2) / jnp.sum(mass))) / radius,
                    max_error=float(jnp.max(err)) / radius, solver=solver, steps=steps,
                    topology=mesh.topology)


def _fixed_sphere_rho(mesh, sphere, source, max_steps, continuation, progress, start):
    """ρ of :func:`encode`'s ``"fixed"`` solver: the fit's joint Newton on the fixed sphere."""
    targets = [mesh.vertices]
    if continuation and isinstance(sphere, SphereResult):
        # from the source back along the flow: the flow's last state is the source itself
        # unless to_sphere projected it onto the sphere
        last = -1 if sphere.projected else -2
        targets = list(sphere.path.vertices[last:0:-1]) + targets
    init, steps, solver = "half_density", 0, "newton"
    for k, target in enumerate(targets):
        # max_steps = 0: Newton alone (up to 20 steps); else Levenberg–Marquardt continues
        fit = fit_curvature_potential(source, target, init=init, max_steps=max_steps or 20,
                                      solver="levenberg_marquardt" if max_steps else "newton")
        init, steps, solver = jnp.asarray(fit.rho), steps + fit.steps, fit.solver
        if progress is not None:
            progress(Progress("encode", "fitted", step=len(targets) - 1 - k,
                              seconds=time.perf_counter() - start, value=fit.distance))
    return init, steps, solver


def shape_path(sphere, rho, ts) -> Float[Array, "T V 3"]:
    """The path ``t ↦ spin(sphere, t ρ)`` in shape space, at the times ``ts``."""
    return jnp.stack([from_sphere(sphere, t * jnp.asarray(rho)).vertices for t in ts])


def interpolate(a: Encoding, b: Encoding, ts) -> Float[Array, "T V 3"]:
    """``spin(sphere, (1 − t) ρ_a + t ρ_b)`` between two encodings on the same sphere.

    Straight lines in ρ are the linear structure of the half-densities (Ch. 3.1); the
    integrability condition is re-solved at every t, so every frame is a closed surface.
    """
    if a.topology != b.topology or not bool(jnp.all(a.sphere == b.sphere)):
        raise MeshError("interpolate needs two encodings on the same sphere "
                        "(encode the second with sphere=first)")
    return jnp.stack([from_sphere(a, (1 - t) * a.rho + t * b.rho).vertices for t in ts])


class ShapeFamily(eqx.Module):
    """Surfaces ``(ρ + γ_k)|df|`` of Fig. 3.3: one per eigenpair ``E(ρ) λ_k = γ_k M_V λ_k``.

    Attributes
    ----------
    vertices : (K, V, 3) the surface integrated from each eigenvector (``placement="area"``).
    eigenvalues : (K,) γ_k.
    residual : (K,) integrability (Poisson) residual of each: only k = 0 is nearly integrable
        on a mesh; the higher ones are the least-squares surfaces of Eq. 4.7.
    """

    vertices: Float[Array, "K V 3"]
    eigenvalues: Float[Array, " K"]
    residual: Float[Array, " K"]


def eigen_family(sphere, rho, k: int = 4) -> ShapeFamily:
    """The family ``(ρ + γ_k)`` of Fig. 3.3 from the k smallest eigenpairs of ``E(ρ)``.

    ``ρ`` is normalised as :func:`from_sphere` does ("mean"); the eigenpairs come from
    :func:`qsa_jax.spectral.dirac_spectrum`, and each eigenvector is integrated by Eqs.
    4.6–4.8 (the spin transformation's edge and Poisson stages).
    """
    from .spectral import dirac_spectrum
    from .spin import canonical_eigenvector

    mesh = _sphere_mesh(sphere)
    rho = normalize_rho(mesh, jnp.asarray(rho), normalize="mean")
    spec = dirac_spectrum(mesh, int(k), rho)
    mass = vertex_areas(mesh)
    verts, res = [], []
    for lam in spec.eigenvectors:
        lam = canonical_eigenvector(mass, jnp.asarray(lam))
        x, r = integrate_lambda(mesh, lam, placement="area")
        verts.append(x)
        res.append(r)
    return ShapeFamily(vertices=jnp.stack(verts), eigenvalues=jnp.asarray(spec.eigenvalues),
                       residual=jnp.stack(res))
