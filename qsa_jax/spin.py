"""Spin transformations of connected meshes of any genus, with or without boundary (thesis Ch. 3.2, Sec. 4.5–4.6).

Pipeline of :func:`spin_transform`:

1. Normalise ρ (``normalize=``, below) and assemble ``E(ρ)`` (Eq. 4.5) on the mesh's fixed
   pattern.
2. Solve the generalised eigenproblem ``E λ = γ M_V λ`` for the smallest γ — the symmetric form
   of Eq. (4.4) with the mesh adjoint (errata 1) — to a residual tolerance, with LOBPCG on a
   cached CHOLMOD factor (:func:`qsa_jax.linalg.smallest_eigenpair`). ``generalized=False``
   solves ``E λ = γ λ`` as the thesis and Crane's code do.
3. Fix the eigenvector's free unit quaternion (``λ ↦ λ q``): λ is right-multiplied so that its
   M_V-weighted mean is real and positive. For ρ = 0 this gives λ ≡ const and returns the input.
4. Transform every edge by Eq. (4.6) and solve the Poisson problem (4.8) — the normal equations
   ``C f̃ = b`` of the least-squares problem (4.7) with cotangent weights. Its null space
   (constants) is handled by projecting ``b`` to zero sum and pinning one vertex; the
   Poisson factor depends only on the mesh and is reused for every ρ.
   On a surface of genus g > 0, or with holes, the transformed 1-form ẽ may also have
   periods around the homology generators (tree–cotree, :func:`qsa_jax.mesh.homology_generators`),
   which no Poisson solution can follow: their size is reported as ``period_defect``, and
   :func:`qsa_jax._closing.closing_projection` removes them from ρ to first order. On an
   open surface both (4.5) and (4.8) are the same assemblies on the open mesh, i.e. natural
   (Neumann) boundary conditions (``docs/boundary.md``).
5. Place the result (``placement=``): ``"area"`` (default) gives the input's centroid
   (area-weighted) and total area; ``"unit_radius"`` centres the area-weighted centroid at the
   origin with max distance 1; ``"spinxform"`` does the same about the plain mean of the
   vertices, as Crane's SpinXForm does; ``"none"`` returns the raw Poisson solution (zero mean).

Every stage is differentiable: ``jax.grad`` of a loss on ``spin_transform(...).vertices``
w.r.t. ρ (or the vertices) runs the implicit eigenvector VJP and one Poisson back-solve with the
cached factors.

ρ normalisation (``normalize=``):

* ``"mean"`` (default): remove the area-weighted mean. A constant added to ρ is (to first
  order) absorbed by the eigenvalue, so this removes a direction the output barely depends
  on. (Crane's SpinXForm uses ρ as given, ``"none"``; see ``conventions=``.)
* ``"project"``: remove the M_V-orthogonal projection onto ``{1, N_x, N_y, N_z}`` (vertex
  normals), as published curvature flows do; the normal components generate rigid motions and
  scaling only to first order.
* ``"none"``: use ρ as given.

Conventions (``conventions=``): ``"qsa_jax"`` (default) is ``generalized=True``,
``normalize="mean"``, ``placement="area"``: the mesh-adjoint eigenproblem converges under
refinement and the output stays where the input was, at its size. ``"spinxform"`` is Crane's
SpinXForm: ``E λ = γ λ``, ρ as given, the vertex mean at the origin and maximum radius 1.
SpinXForm stores ρ per face: pass ``rho_on="face"`` to reproduce it. Its eigensolver leaves
the free unit quaternion of λ arbitrary, so its output equals this one up to a rotation.
Options given explicitly override the preset.

Health check: non-finite output raises :class:`~qsa_jax.linalg.HealthError`; a Poisson
residual above :data:`POISSON_RESIDUAL_LIMIT` (the edges ẽ are then far from integrable and
the output is no longer a spin transformation of the input with this ρ) or an eigen residual
above :data:`EIGEN_RESIDUAL_LIMIT` warns with :class:`~qsa_jax.linalg.HealthWarning`, or
raises :class:`~qsa_jax.linalg.HealthError` with ``strict=True``. The check runs on concrete
results (not inside the caller's ``jit``).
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
from .dirac import check_rho, spin_matrix_blocks
from .geometry import (
    corner_angles,
    cotan_laplacian_values,
    cotan_weights,
    face_areas,
    face_normals,
    mean_curvature_half_density,
    vertex_areas,
    vertex_normals,
)
from ._homology import homology_basis, period_defect
from ._options import Progress, progress_callback, renamed
from ._patterns import scalar_pattern, vertex_pattern
from .mesh import Mesh, as_mesh, require_surface

__all__ = [
    "SpinResult",
    "spin_transform",
    "normalize_rho",
    "transform_edges",
    "poisson_rhs",
    "canonical_eigenvector",
    "spin_diagnostics",
    "integrate_lambda",
    "check_health",
    "CONVENTIONS",
]

_NORMALIZE = ("mean", "project", "none")
_PLACEMENT = ("area", "unit_radius", "spinxform", "none")
#: option presets of ``conventions=`` (module docstring)
CONVENTIONS = {
    "qsa_jax": dict(generalized=True, normalize="mean", placement="area"),
    "spinxform": dict(generalized=False, normalize="none", placement="spinxform"),
}
"""The presets of ``spin_transform(conventions=...)``: this library's defaults, and Crane's
SpinXForm (``E λ = γ λ``, ρ as given, unit radius about the vertex mean)."""
#: Poisson residual (relative, Eq. 4.7) above which a result fails the health check (the values
#: it separates are measured in docs/errors.md).
POISSON_RESIDUAL_LIMIT = 0.2
#: relative eigen residual above which a result fails the health check (far above the default
#: tolerance 1e-10 and its float64 floor, so only a loosened ``tol`` or ``on_fail`` trips it).
EIGEN_RESIDUAL_LIMIT = 1e-6


class SpinResult(eqx.Module):
    """Output of :func:`spin_transform` (a pytree: usable inside ``jit`` and ``grad``).

    Attributes
    ----------
    vertices : (V, 3) transformed positions, placed as requested.
    lam : (V, 4) the eigenvector λ in the canonical gauge: ``Σ m_i λ_i`` real positive and
        ``Σ m_i |λ_i|² = 1``, with ``m = M_V`` (``generalized=True``) or ``m = 1``.
    eigenvalue : γ, the smallest eigenvalue of ``E λ = γ M_V λ`` (or ``E λ = γ λ``).
    residual : relative eigen-residual reached (see :func:`qsa_jax.linalg.smallest_eigenpair`).
    steps : eigensolver iterations (``iterations``: deprecated alias).
    poisson_residual : ``sqrt(Σ w |df̃ − ẽ|² / Σ w |ẽ|²)``, the integrability defect of Eq. 4.7.
    period_defect : ``max_c |∮_c ẽ| / ∮_c |ẽ|`` over the 2g homology generators and the
        boundary loops: the closing defect (0 on a closed genus-0 mesh, which has no cycles).
    rho : the normalised potential actually used.
    """

    vertices: Float[Array, "V 3"]
    lam: Float[Array, "V 4"]
    eigenvalue: Array
    residual: Array
    steps: Array
    poisson_residual: Array
    period_defect: Array
    rho: Array
    topology: object = eqx.field(static=True)

    @property
    def iterations(self):
        """Deprecated alias of :attr:`steps`."""
        import warnings

        warnings.warn("SpinResult.iterations is deprecated; use SpinResult.steps", DeprecationWarning,
                      stacklevel=2)
        return self.steps

    @property
    def mesh(self) -> Mesh:
        """The transformed surface as a :class:`Mesh` with the source's connectivity."""
        return Mesh(self.vertices, self.topology, validate=False)


@renamed(method="normalize")
def normalize_rho(mesh: Mesh, rho, *, rho_on: str = "vertex", normalize: str = "mean"):
    """Normalise a curvature potential (see the module docstring for the methods).

    Parameters
    ----------
    mesh : Mesh
    rho : (V,) or (F,)
    rho_on : {"vertex", "face"} — the inner product is M_V or M_F accordingly.
    normalize : {"mean", "project", "none"}

    Returns
    -------
    The normalised ρ, same shape.
    """
    if normalize not in _NORMALIZE:
        raise ValueError(f"normalize must be one of {_NORMALIZE}, not {normalize!r}")
    if normalize == "none":
        return rho
    weight = vertex_areas(mesh) if rho_on == "vertex" else face_areas(mesh)
    if normalize == "mean":
        return rho - jnp.sum(weight * rho) / jnp.sum(weight)
    normals = vertex_normals(mesh) if rho_on == "vertex" else face_normals(mesh)
    basis = jnp.concatenate([jnp.ones_like(rho)[:, None], normals], axis=1)
    gram = basis.T @ (weight[:, None] * basis)
    coeff = jnp.linalg.solve(gram, basis.T @ (weight * rho))
    return rho - basis @ coeff


def canonical_eigenvector(mass, lam):
    """Right-multiply λ by the unit quaternion that makes its M_V-weighted mean real positive.

    This fixes the eigenvector's gauge ``λ ↦ λ q`` smoothly, so everything downstream is a
    function of the eigenspace alone (the condition for the implicit eigen-VJP).
    """
    mean = jnp.sum(mass[:, None] * lam, axis=0)
    q = quat.conjugate(mean) / quat.norm(mean)
    return quat.multiply(lam, q)


def transform_edges(mesh: Mesh, lam: Float[Array, "V 4"]) -> Float[Array, "E 3"]:
    """Transformed edges ẽ_ij (Eq. 4.6) for the topology's edges ``(i, j)``, directed i → j.

    ``ẽ = ⅓ λ̄_i e λ_i + ⅙ λ̄_i e λ_j + ⅙ λ̄_j e λ_i + ⅓ λ̄_j e λ_j`` with ``e = f_j − f_i``;
    the result is purely imaginary and returned as a vector of R³.
    """
    return _transformed_edge(*_edge_ends(mesh, lam))


def _edge_ends(mesh: Mesh, lam):
    """Per edge ``(i, j)``: its vector ``f_j − f_i`` as a quaternion, ``λ_i`` and ``λ_j``."""
    i, j = mesh.topology.edges[:, 0], mesh.topology.edges[:, 1]
    return quat.from_vector(mesh.vertices[j] - mesh.vertices[i]), lam[i], lam[j]


def _transformed_edge(e, li, lj):
    """ẽ (vector part) of edges ``e`` (quaternions) with end spinors ``li``, ``lj`` (Eq. 4.6)."""
    def sandwich(a, b):
        return quat.multiply(quat.multiply(quat.conjugate(a), e), b)

    t = (sandwich(li, li) + sandwich(lj, lj)) / 3.0 + (sandwich(li, lj) + sandwich(lj, li)) / 6.0
    return quat.vector_part(t)


def transformed_edge_jacobian(mesh: Mesh, lam: Float[Array, "V 4"]) -> Float[Array, "E 2 3 4"]:
    """``∂ẽ_ij/∂λ_i`` and ``∂ẽ_ij/∂λ_j`` of :func:`transform_edges` per edge (exact: ẽ is
    quadratic in the pair, Eq. 4.6), the local blocks of ``∂b/∂λ`` (:func:`poisson_rhs` is
    linear in ẽ)."""
    d = jax.vmap(jax.jacfwd(_transformed_edge, argnums=(1, 2)))(*_edge_ends(mesh, lam))
    return jnp.stack(d, axis=1)


def poisson_rhs(mesh: Mesh, new_edges: Float[Array, "E 3"]) -> Float[Array, "V 3"]:
    """Right-hand side ``b_i = −Σ_j w_ij ẽ_ij`` of ``C f̃ = b``, the normal equations of Eq. 4.7."""
    t = mesh.topology
    weighted = cotan_weights(mesh)[:, None] * new_edges
    b = jax.ops.segment_sum(-weighted, t.edges[:, 0], num_segments=t.n_vertices)
    return b + jax.ops.segment_sum(weighted, t.edges[:, 1], num_segments=t.n_vertices)


def scale_to_poisson_target(mesh: Mesh, lam: Float[Array, "V 4"],
                            target_rhs: Float[Array, "V 3"]) -> Float[Array, "V 4"]:
    """λ scaled so that its Poisson right-hand side ``b(λ)`` (Eqs. 4.6–4.7) best matches
    ``target_rhs`` (``C`` times the target's positions): ``λ ↦ sλ`` scales b by s², so
    ``s² = ⟨b, r⟩/⟨b, b⟩`` by least squares; where b points away from r (no s² > 0 fits) the
    norms are matched instead. The start of the Newton solves on ``(ρ, λ, ...)`` of the fit
    and of the exact encoding."""
    b = poisson_rhs(mesh, transform_edges(mesh, lam))
    s2 = jnp.vdot(b, target_rhs) / jnp.vdot(b, b)
    s2 = jnp.where(s2 > 0, s2, jnp.linalg.norm(target_rhs) / jnp.linalg.norm(b))
    return lam * jnp.sqrt(s2)


def _poisson_residual(mesh: Mesh, positions, new_edges):
    e = mesh.topology.edges
    # |w|: a negative cotangent weight (obtuse needles) would make the sum negative and its
    # square root NaN; |w| keeps it a norm and equals w on Delaunay meshes
    w = jnp.abs(cotan_weights(mesh))
    defect = positions[e[:, 1]] - positions[e[:, 0]] - new_edges
    return jnp.sqrt(jnp.sum(w * jnp.sum(defect**2, 1)) / jnp.sum(w * jnp.sum(new_edges**2, 1)))


def _place(mesh: Mesh, positions, placement: str):
    if placement == "none":
        return positions
    if placement == "spinxform":  # plain vertex mean, as SpinXForm's normalizeSolution
        centred = positions - jnp.mean(positions, axis=0)
        return centred / jnp.max(jnp.linalg.norm(centred, axis=1))
    moved = mesh.with_vertices(positions)
    mass = vertex_areas(moved)
    centred = positions - jnp.sum(mass[:, None] * positions, 0) / jnp.sum(mass)
    if placement == "unit_radius":
        return centred / jnp.max(jnp.linalg.norm(centred, axis=1))
    source_mass = vertex_areas(mesh)
    centroid = jnp.sum(source_mass[:, None] * mesh.vertices, 0) / jnp.sum(source_mass)
    scale = jnp.sqrt(jnp.sum(face_areas(mesh)) / jnp.sum(face_areas(moved)))
    return centroid + scale * centred


def _assemble(mesh, rho, rho_on, normalize):
    rho = normalize_rho(mesh, rho, rho_on=rho_on, normalize=normalize)
    return rho, spin_matrix_blocks(mesh, rho, rho_on)


def _eigen(mesh, values, generalized, tol, max_steps, backend, warm_start, shift=None):
    mass = vertex_areas(mesh)
    eig_mass = mass if generalized else jnp.ones_like(mass)
    lam, gamma, info = linalg.smallest_eigenpair(
        vertex_pattern(mesh.topology), values, eig_mass, tol=tol, max_iter=max_steps,
        backend=backend, warm_start=warm_start, shift=shift)
    return canonical_eigenvector(eig_mass, lam), gamma, info


def _edges(mesh, lam):
    new_edges = transform_edges(mesh, lam)
    return new_edges, poisson_rhs(mesh, new_edges)


def _poisson(mesh, rhs, backend):
    t = mesh.topology
    return linalg.laplacian_solve(scalar_pattern(t), cotan_laplacian_values(mesh), rhs,
                                  backend=backend)


def _pipeline(mesh, rho, shift, *, rho_on, normalize, generalized, placement, tol, max_steps,
              backend, warm_start, stage=lambda name, f: f):
    """The spin transformation; ``stage(name, f)`` may wrap each stage (for timing)."""
    rho, values = stage("assemble", _assemble)(mesh, rho, rho_on, normalize)
    lam, gamma, info = stage("eigen", _eigen)(mesh, values, generalized, tol, max_steps, backend,
                                                warm_start, shift)
    new_edges, rhs = stage("edges", _edges)(mesh, lam)
    raw = stage("poisson", _poisson)(mesh, rhs, backend)
    return SpinResult(
        vertices=stage("place", _place)(mesh, raw, placement),
        lam=lam,
        eigenvalue=gamma,
        residual=info.residual,
        steps=info.iterations,
        poisson_residual=_poisson_residual(mesh, raw, new_edges),
        period_defect=period_defect(homology_basis(mesh.topology), new_edges),
        rho=rho,
        topology=mesh.topology,
    )


_OPTIONS = ("rho_on", "normalize", "generalized", "placement", "tol", "max_steps", "backend",
            "warm_start")
_spin_jit = jax.jit(_pipeline, static_argnames=_OPTIONS + ("stage",))


@functools.lru_cache(maxsize=None)
def _jitted_stage(f):
    # every stage's options are hashable Python values: mark all non-array arguments static,
    # except the eigensolve's run-time shift
    code = f.__code__
    return jax.jit(f, static_argnums=tuple(i for i in range(2, code.co_argcount)
                                           if code.co_varnames[i] != "shift"))


@linalg.error_boundary
@renamed(max_iter="max_steps")
def spin_transform(
    mesh: Mesh,
    rho,
    *,
    rho_on: str = "vertex",
    normalize: str | None = None,
    generalized: bool | None = None,
    placement: str | None = None,
    tol: float = 1e-10,
    max_steps: int = 200,
    backend: str | None = None,
    warm_start: bool = True,
    shift=None,
    progress=None,
    conventions: str = "qsa_jax",
    strict: bool = False,
) -> SpinResult:
    """Spin-transform a mesh by a curvature potential ρ (Ch. 3.2, Sec. 4.5–4.6).

    Parameters
    ----------
    mesh : Mesh, trimesh.Trimesh or (vertices, faces)
        One connected surface; a closed one must be outward (else :class:`MeshError`; the
        topology is checked at trace time under ``jit`` too, the orientation on the device).
        Genus 0 and closed is the case of Thm 3.1; for genus g > 0 or with holes see
        ``period_defect`` and ``docs/boundary.md``.
    rho : (V,) or (F,) array
        Curvature potential per vertex (``rho_on="vertex"``, the thesis) or per face (Crane).
    rho_on : {"vertex", "face"}
    normalize : {"mean", "project", "none"}, optional
        How ρ is normalised first (module docstring); default (``conventions``) removes the
        area-weighted mean.
    generalized : bool, optional
        Solve ``E λ = γ M_V λ`` (default, the mesh adjoint) or ``E λ = γ λ`` (thesis, Crane).
    placement : {"area", "unit_radius", "spinxform", "none"}, optional
        Output placement: input centroid and total area (default), unit radius about the
        area-weighted centroid, unit radius about the vertex mean (SpinXForm), or raw.
    tol, max_steps :
        Eigensolver relative residual tolerance and iteration cap; non-convergence raises
        :class:`qsa_jax.linalg.ConvergenceError`.
    backend : factorisation back end for :mod:`qsa_jax.linalg` (default: best available).
    warm_start : bool
        Let the eigensolver start from the previous eigenvector (and precondition with the
        previous factor) when ρ is close to the last one, e.g. in an optimisation. Results then
        agree to ``tol`` but depend on the call history at that level; ``False`` makes every
        call independent of it (see :func:`qsa_jax.linalg.smallest_eigenpair`).
    shift : float or scalar array, optional
        Spectral shift τ of the eigensolve, in the sign convention of
        :func:`qsa_jax.linalg.smallest_eigenpair`: the eigensolver factors ``E + τ m`` (``m`` =
        M_V, or 1 with ``generalized=False``). Default (None): τ a tiny positive number, as
        E is positive semidefinite. Pass ``τ = −σ`` with σ a prediction of the smallest
        eigenvalue γ from below (e.g. a nearby problem's γ, slightly reduced): shift-invert
        Lanczos gains a factor ``(γ − σ)/(γ₂ − σ)`` per solve, so it converges in a few solves.
        A run-time value (traced under ``jit``; a new value does not recompile). On the host
        back ends, if ``E + τ m`` is not positive definite (σ above γ), the default shift is
        used instead, at the cost of the failed factorisation (counted in
        ``linalg.counters()["shift_fallbacks"]``); with ``backend="jax"`` keep σ below γ. The result and its derivatives do not depend
        on the shift beyond ``tol``.
    progress : None, True or callable ``(Progress)``, optional
        If given, the stages run one after another (not as one compiled program) and each
        reports a :class:`qsa_jax.Progress` with ``stage`` one of ``assemble``, ``eigen``,
        ``edges``, ``poisson``, ``place`` and its wall time ``seconds`` (``True`` prints them).
        Use it for progress output and profiling; leave it out for speed and inside ``jit``.
    conventions : {"qsa_jax", "spinxform"}
        Defaults of ``generalized``, ``normalize`` and ``placement``: this library's
        (``True, "mean", "area"``) or Crane's SpinXForm (``False, "none", "spinxform"``).
    strict : bool
        Raise :class:`~qsa_jax.linalg.HealthError` instead of warning when the result fails
        the health check (module docstring).

    Returns
    -------
    SpinResult

    Raises
    ------
    MeshError : several components, unreferenced vertices, or a closed inward mesh.
    ValueError : ρ has the wrong length, NaN/inf, complex or boolean entries, or an option is
        unknown.
    ConvergenceError, FactorizationError : the eigensolver or a factorisation failed.
    HealthError : non-finite output, or ``strict=True`` and a residual beyond its limit.

    Examples
    --------
    >>> import trimesh, numpy as np
    >>> s = trimesh.creation.icosphere(3); mesh = Mesh(s.vertices, s.faces)
    >>> x, y, z = s.vertices.T
    >>> out = spin_transform(mesh, 2 * np.sin(3 * x))
    >>> out.vertices.shape, float(out.residual) < 1e-10
    ((642, 3), True)
    """
    if conventions not in CONVENTIONS:
        raise ValueError(f"conventions must be one of {tuple(CONVENTIONS)}, not {conventions!r}")
    preset = CONVENTIONS[conventions]
    normalize = preset["normalize"] if normalize is None else normalize
    placement = preset["placement"] if placement is None else placement
    generalized = preset["generalized"] if generalized is None else generalized
    if normalize not in _NORMALIZE:
        raise ValueError(f"normalize must be one of {_NORMALIZE}, not {normalize!r}")
    if placement not in _PLACEMENT:
        raise ValueError(f"placement must be one of {_PLACEMENT}, not {placement!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, not {tol!r}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be at least 1, not {max_steps!r}")
    shift = _check_shift(shift)
    mesh = require_surface(as_mesh(mesh), "a spin transformation")
    rho = check_rho(mesh, rho, rho_on)
    options = dict(rho_on=rho_on, normalize=normalize, generalized=bool(generalized),
                   placement=placement, tol=float(tol), max_steps=int(max_steps), backend=backend,
                   warm_start=bool(warm_start))
    progress = progress_callback(progress, legacy=lambda event: (event.stage, event.seconds))
    if progress is None:
        return check_health(_spin_jit(mesh, rho, shift, **options), strict=strict)

    def stage(name, f):
        jitted = _jitted_stage(f)

        def timed(*args):
            start = time.perf_counter()
            out = jax.block_until_ready(jitted(*args))
            progress(Progress("spin", name, seconds=time.perf_counter() - start))
            return out

        return timed

    return check_health(_pipeline(mesh, rho, shift, stage=stage, **options), strict=strict)


def _check_shift(shift):
    """The shift as a float64 scalar array (NaN: the eigensolver's default); traced values pass."""
    if shift is None:
        return jnp.asarray(jnp.nan, jnp.float64)
    if isinstance(shift, jax.core.Tracer):
        return jnp.asarray(shift, jnp.float64)
    value = np.asarray(shift)
    if value.shape != () or value.dtype.kind not in "fiu" or not np.isfinite(value):
        raise ValueError(f"shift must be a finite real number (τ of E + τ M) or None, not {shift!r}")
    return jnp.asarray(value, jnp.float64)


def check_health(result: SpinResult, *, strict: bool = False) -> SpinResult:
    """The health check of a spin transformation (module docstring); returns ``result``.

    Raises
    ------
    HealthError
        Non-finite vertices or λ; with ``strict=True`` also a Poisson residual above
        :data:`POISSON_RESIDUAL_LIMIT` or an eigen residual above :data:`EIGEN_RESIDUAL_LIMIT`.

    Warns
    -----
    HealthWarning
        Those residual limits exceeded, without ``strict``.
    """
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(result)):
        return result
    if not (np.isfinite(np.asarray(result.vertices)).all() and np.isfinite(np.asarray(result.lam)).all()):
        raise linalg.HealthError(
            "the spin transformation produced NaN or infinite vertices (the mesh is too "
            "irregular or ρ too large for the eigen or Poisson solve); reduce ρ or remesh")
    problems = []
    poisson, eigen = float(result.poisson_residual), float(result.residual)
    if not poisson <= POISSON_RESIDUAL_LIMIT:
        problems.append(f"Poisson residual {poisson:.3g} > {POISSON_RESIDUAL_LIMIT:g}: the "
                        "transformed edges are far from integrable, so the output is not a spin "
                        "transformation by this ρ (reduce ρ or refine the mesh)")
        t = result.topology
        if t.genus or t.boundary_loops:
            problems[-1] += (f"; with handles or holes the periods count too (period defect "
                             f"{float(result.period_defect):.3g}): qsa_jax._closing."
                             "closing_projection(mesh, rho) removes them")
    if not eigen <= EIGEN_RESIDUAL_LIMIT:
        problems.append(f"eigen residual {eigen:.3g} > {EIGEN_RESIDUAL_LIMIT:g}")
    if problems:
        message = "health check failed: " + "; ".join(problems)
        if strict:
            raise linalg.HealthError(message + " (strict=True)")
        warnings.warn(message, linalg.HealthWarning, stacklevel=4)  # the caller of spin_transform
    return result


@functools.partial(jax.jit, static_argnames=("placement", "backend"))
def _integrate(mesh: Mesh, lam, placement: str, backend):
    new_edges, rhs = _edges(mesh, lam)
    raw = _poisson(mesh, rhs, backend)
    return _place(mesh, raw, placement), _poisson_residual(mesh, raw, new_edges)


def integrate_lambda(mesh: Mesh, lam: Float[Array, "V 4"], *, placement: str = "area",
                     backend: str | None = None):
    """Vertices of the spin transformation by a given λ: edges by Eq. (4.6), Poisson problem (4.8).

    The last two stages of :func:`spin_transform`, for any λ (not necessarily an eigenvector,
    e.g. a vertex-wise normalised one): ``C f̃ = b`` with the cotangent matrix (constants
    projected out, one vertex pinned), then placed.

    Parameters
    ----------
    mesh : Mesh
    lam : (V, 4) quaternions ``(w, x, y, z)``; edges transform as ``ẽ = λ̄ e λ`` (Eq. 4.6).
    placement : {"area", "unit_radius", "spinxform", "none"} — as in :func:`spin_transform`.
    backend : factorisation back end of :mod:`qsa_jax.linalg`.

    Returns
    -------
    vertices : (V, 3)
    poisson_residual : ``sqrt(Σ w |df̃ − ẽ|² / Σ w |ẽ|²)``, the integrability defect of Eq. 4.7.

    Examples
    --------
    >>> import trimesh
    >>> s = trimesh.creation.icosphere(2); mesh = Mesh(s.vertices, s.faces)
    >>> x, res = integrate_lambda(mesh, jnp.tile(jnp.array([1.0, 0, 0, 0]), (162, 1)))
    >>> bool(jnp.allclose(x, mesh.vertices)), float(res) < 1e-12
    (True, True)
    """
    if placement not in _PLACEMENT:
        raise ValueError(f"placement must be one of {_PLACEMENT}, not {placement!r}")
    lam = jnp.asarray(lam, jnp.float64)
    if lam.shape != (mesh.n_vertices, 4):
        raise ValueError(f"lam must have shape {(mesh.n_vertices, 4)}, got {lam.shape}")
    return _integrate(mesh, lam, placement, backend)


def spin_diagnostics(source: Mesh, result: SpinResult) -> dict[str, float]:
    """Theory checks on a spin transformation's output (Thm 3.2, Eq. 3.6, conformality).

    The checks, by key of the returned dict:

    * ``area_ratio_error``: relative (area-weighted RMS) difference between the face-area
      ratio ``Ã_t / A_t`` and ``|λ|⁴`` (corner mean), both normalised to mean 1 — Thm 3.2
      says ``|df̃|² = |λ|⁴ |df|²``.
    * ``half_density_error``: relative RMS misfit of ``H̃|df̃| − H|df|`` against
      ``(ρ + c)|df|`` (Eq. 3.6) with the best constant ``c`` (the eigenvalue's shift), and
      ``half_density_shift`` = that ``c``.
    * ``angle_change_deg``: mean absolute change of the corner angles, in degrees.
    * ``poisson_residual`` and ``eigen_residual``.

    Returns
    -------
    dict
        The numbers above, as floats.
    """
    target = result.mesh
    ratio = face_areas(target) / face_areas(source)
    lam4 = jnp.mean(quat.squared_norm(result.lam)[source.faces] ** 2, axis=1)
    w = face_areas(source)
    ratio, lam4 = ratio / jnp.sum(w * ratio) * jnp.sum(w), lam4 / jnp.sum(w * lam4) * jnp.sum(w)
    area_err = jnp.sqrt(jnp.sum(w * (ratio - lam4) ** 2) / jnp.sum(w))

    sqrt_a = jnp.sqrt(vertex_areas(source))
    delta = mean_curvature_half_density(target) - mean_curvature_half_density(source)
    rho = result.rho if result.rho.shape[0] == source.n_vertices else None
    out = {}
    if rho is not None:
        # least-squares shift c in delta ≈ (rho + c) sqrt(A)
        c = jnp.sum((delta - rho * sqrt_a) * sqrt_a) / jnp.sum(sqrt_a**2)
        misfit = delta - (rho + c) * sqrt_a
        out["half_density_error"] = float(jnp.linalg.norm(misfit) / jnp.linalg.norm(delta))
        out["half_density_shift"] = float(c)
    angles = jnp.abs(corner_angles(target) - corner_angles(source))
    out.update(
        area_ratio_error=float(area_err),
        angle_change_deg=float(jnp.degrees(jnp.mean(angles))),
        poisson_residual=float(result.poisson_residual),
        eigen_residual=float(result.residual),
    )
    return out
