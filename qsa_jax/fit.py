"""Fitting curvature potentials to target shapes (thesis Ch. 3.4).

:func:`fit_curvature_potential` finds ρ such that ``spin_transform(source, ρ)`` reproduces a
target with the source's connectivity, up to a similarity. The residual is the M_V-weighted
distance after Procrustes alignment (:func:`qsa_jax.geometry.procrustes_align`), relative to
the target's radius; the alignment is held fixed under differentiation and its motions are
projected out of the Jacobian (variable projection).

Solvers:

* Newton's method on ρ and the spinor λ jointly (``newton=None`` uses it where it applies):
  the local equations ``C y = b(λ)`` (Poisson, Eq. 4.8, with the target in it) and
  ``E(ρ) λ = γ M_V λ`` (Eq. 4.4), a sparse Jacobian from coloured JVPs, one sparse Cholesky
  solve per step. Host-side code: it factors a sparse matrix, which optimistix descents cannot.
* ``solver="newton_cg"`` (default after a Newton stall, i.e. for targets no spin
  transformation reaches): Levenberg–Marquardt on the aligned distance in ρ alone, each step a
  matrix-free CG, ``J v`` by implicit differentiation of the eigenvector (one factorisation per
  step) and JAX JVPs of the Poisson integration (:mod:`qsa_jax._fit_newton_cg`); every trial an
  exact spin transformation accepted by the true objective; it stops where ``‖∇_ρ f‖`` has
  fallen to ``gradient_tol`` of its start.
* ``solver="sparse_gauss_newton"``: Gauss–Newton on the aligned distance, all at once in ρ, λ, γ
  and the positions (the Poisson and eigen equations as heavily weighted local rows), one
  sparse Cholesky solve per step, exact trials, the same stopping rule
  (:func:`_sparse_gauss_newton`).
* ``"levenberg_marquardt"``, ``"gauss_newton"`` and ``"bfgs"``: optimistix, matrix-free
  (:mod:`qsa_jax._descent`).

Sign conventions are those of :func:`qsa_jax.spin_transform`. Measurements and the reasons for
these choices are in ``docs/numerics.md`` ("Fitting").
"""
from __future__ import annotations

import dataclasses
import functools
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.sparse as sp

from . import linalg
from . import quaternion as quat
from .dirac import check_rho, spin_matrix_blocks
from ._descent import DampedGaussNewtonDescent, TruncatedCG, _identity, _LevenbergMarquardt
from ._options import Progress, moved, progress_callback, renamed
from .geometry import (
    apply_cotan_laplacian,
    cotan_laplacian_values,
    cotan_weights,
    edge_lengths,
    face_areas,
    face_normals,
    mean_curvature_half_density,
    procrustes_align,
    project_off_similarities,
    rms_radius,
    shape_distance,
    vertex_areas,
    vertex_normals,
)
from ._newton import (DampedNormalEquations, backtrack, constrained_gauss_newton,
                      eigen_row_norm, spin_eigen_defect)
from ._eigen_tangent import rho_jacobian
from ._patterns import diagonal_entries, scalar_pattern
from .mesh import Mesh, MeshError, as_mesh, require_sphere
from .spin import (CONVENTIONS, normalize_rho, poisson_rhs, scale_to_poisson_target,
                   spin_transform, transform_edges, transformed_edge_jacobian)

__all__ = [
    "FitResult",
    "fit_curvature_potential",
    "half_density_potential",
    "smoothed_potential",
]

_SOLVERS = ("newton_cg", "sparse_gauss_newton", "levenberg_marquardt", "gauss_newton", "bfgs", "newton")
#: the gradient ratio at or below which a fit counts as stationary
STATIONARY_RATIO = 1e-4


class FitResult(eqx.Module):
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
    solver : name of the solver: ``"newton"``, ``"newton+<solver>"`` when Newton stalled and
        the least-squares solver went on, or the solver alone (``newton=False``).
    newton_residuals : relative joint residual after each Newton step, or None.
    gradient_ratio : ``‖∇_ρ f‖`` of the true objective ``f`` (the loss) at the end over its
        value at the initial ρ, through ``spin_transform``'s autodiff.
    stationary : ``gradient_ratio ≤ 1e-4`` (:data:`STATIONARY_RATIO`): the fit ended at a
        stationary point of the loss (a local minimum, as every step decreased it).
    start : the initial ρ taken (``init``): ``"half_density"``, ``"half_density smoothed at
        t = … h̄²"``, ``"zero"`` or ``"init"`` (an array given).
    """

    rho: np.ndarray
    vertices: np.ndarray
    loss: float
    distance: float
    steps: int
    converged: bool
    history: list
    solver: str
    newton_residuals: list | None = None
    gradient_ratio: float | None = None
    stationary: bool | None = None
    start: str | None = None


def _jacobian_norm(fn, x, iterations: int = 6) -> float:
    """Largest singular value of the Jacobian of ``fn`` at ``x`` (power iteration on JᵀJ)."""
    r, jvp = jax.linearize(fn, x)
    vjp = jax.linear_transpose(jvp, x)
    # a random start: constants are in the null space of the fit (the "mean" normalisation)
    v = jnp.asarray(np.random.default_rng(0).standard_normal(x.shape))
    v = v / jnp.linalg.norm(v)
    sigma2 = 0.0
    for _ in range(iterations):
        w = vjp(jvp(v))[0]
        sigma2 = float(jnp.linalg.norm(w))
        if not sigma2 > 0:
            raise ValueError("the fit's Jacobian is zero at the initial ρ: nothing to fit")
        v = w / sigma2
    return float(np.sqrt(sigma2))


def _preconditioner(mesh: Mesh, mass, kind):
    """CG preconditioner ``(G, Gᵀ)`` of the Levenberg–Marquardt steps (``δ = G z``).

    ``"area"``: ``G = mean(m)/m``, the column scaling of ``J`` (a change of ρ at a vertex moves
    the shape in proportion to its area). ``"laplacian"``: ``G = M⁻¹(C + κM)M^{-1/2}``,
    κ = 8π/area (the first sphere eigenvalue 2/R²): with ``J ≈ S (C + κM)⁻¹ M`` (shape from ρ
    through an inverse Laplacian) and M_V-weighted residuals, ``Gᵀ JᵀJ G ≈ I``.
    """
    if kind is None:
        return _identity, _identity
    if kind == "area":
        scale = jnp.mean(mass) / mass
        return (lambda z: scale * z), (lambda y: scale * y)
    kappa = 8.0 * jnp.pi / jnp.sum(mass)
    sq = jnp.sqrt(mass / jnp.mean(mass))

    def G(z):
        u = z / sq
        return (apply_cotan_laplacian(mesh, u) + kappa * mass * u) / mass

    def Gt(y):
        return (apply_cotan_laplacian(mesh, y / mass) + kappa * y) / sq

    return G, Gt


def half_density_potential(source: Mesh, target: Mesh) -> jax.Array:
    """Eq. (3.6): ρ = (H̃|df̃| − H|df|) / |df|, with |df| = √(M_V) per vertex."""
    delta = mean_curvature_half_density(target) - mean_curvature_half_density(source)
    return delta / jnp.sqrt(vertex_areas(source))


#: smoothing times of the starts that ``init="auto"`` tries when Eq. (3.6) is noise, in units
#: of h̄² (h̄ the source's mean edge length)
START_SMOOTHING = (4.0, 16.0, 64.0, 256.0)
#: the share of Eq. (3.6)'s norm that one heat step at ``START_SMOOTHING[0]`` must remove for
#: ``init="auto"`` to probe other starts (0.18–0.70 on smooth spot and blub targets, 0.45–0.92
#: on wolf round trips, 0.94–0.98 on noisy spot and on wolf0 → wolf1)
NOISE_SHARE = 0.5
#: the distance ratio to Eq. (3.6) below which a probe replaces it as the start (noisy spot:
#: 0.34 and 0.16; smooth targets, whatever their share: ≥ 0.8, docs/numerics.md)
START_GAIN = 0.5


def smoothed_potential(mesh: Mesh, rho, t: float) -> jax.Array:
    """One implicit heat step ``(M_V + t C)⁻¹ M_V ρ`` of a vertex function (C the cotangent
    Laplacian, Eq. 4.9): it damps the components of eigenvalue κ of ``M_V⁻¹C`` by 1/(1 + tκ)
    and keeps the M_V-weighted mean. The time t ≥ 0 is in area units (t = 0: ρ itself).

    Example
    -------
    >>> import trimesh
    >>> s = trimesh.creation.icosphere(3); mesh = Mesh(s.vertices, s.faces)
    >>> rho = jnp.asarray(s.vertices[:, 2])   # a first spherical harmonic, κ = 2
    >>> bool(jnp.allclose(smoothed_potential(mesh, rho, 0.5), rho / 2, atol=1e-2))
    True
    """
    rho = check_rho(mesh, rho)
    if not (np.isfinite(t) and t >= 0):
        raise ValueError(f"t must be a finite number ≥ 0, not {t!r}")
    if t == 0:
        return rho
    mass = vertex_areas(mesh)
    values = (t * cotan_laplacian_values(mesh)).at[diagonal_entries(mesh.topology)].add(mass)
    return linalg.solve(scalar_pattern(mesh.topology), values, mass * rho)


def _start_candidates(source: Mesh, target: Mesh):
    """``init="auto"``'s starts, ``(name, ρ per vertex)``, Eq. (3.6) first: alone, unless one
    heat step at ``START_SMOOTHING[0]`` h̄² removes more than :data:`NOISE_SHARE` of its
    M_V-norm (mean removed), i.e. its energy lies at the mesh's own scale (Eq. 3.6
    differentiates the target twice, which amplifies noise in it by h̄⁻²). Then also Eq. (3.6)
    smoothed at each :data:`START_SMOOTHING` time, and ρ = 0, as probes."""
    h2 = float(jnp.mean(edge_lengths(source) ** 2))
    raw = half_density_potential(source, target)
    first = smoothed_potential(source, raw, START_SMOOTHING[0] * h2)
    mass = vertex_areas(source)
    norm = lambda r: jnp.sqrt(mass @ normalize_rho(source, r) ** 2)  # noqa: E731
    if not float(norm(raw - first)) > NOISE_SHARE * float(norm(raw)):
        return [("half_density", raw)]
    return [("half_density", raw)] + [(f"half_density smoothed at t = {c:g} h̄²",
             first if k == 0 else smoothed_potential(source, raw, c * h2))
            for k, c in enumerate(START_SMOOTHING)] + [("zero", jnp.zeros(source.n_vertices))]


def _best_start(candidates, value):
    """``(name, ρ)`` of the start: the first candidate, unless another's finite ``value(ρ)``
    (the distance) is below :data:`START_GAIN` times the first's; then the one of least value. A
    single candidate is taken as it is. The candidates are probes: one whose spin
    transformation fails is skipped, and their health warnings are not shown (the fit's own
    iterates still warn)."""
    if len(candidates) == 1:
        return candidates[0]
    values = []
    for name, rho in candidates:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", linalg.HealthWarning)
            try:
                values.append(float(value(rho)))
            except (linalg.FactorizationError, linalg.ConvergenceError, linalg.HealthError,
                    MeshError):
                values.append(np.nan)
    values = np.where(np.isfinite(values), values, np.inf)
    if not np.isfinite(values.min()):
        raise linalg.HealthError("no start of the fit gives a finite distance (Eq. 3.6, smoothed "
                                 "or not, and ρ = 0): check the target for NaN and for a mesh "
                                 "that matches the source vertex by vertex")
    best = int(np.argmin(values))
    return candidates[best if values[best] < START_GAIN * values[0] else 0]


def _as_target(source: Mesh, target) -> Mesh:
    if isinstance(target, Mesh) or type(target).__name__ == "Trimesh" or (
            isinstance(target, (tuple, list)) and len(target) == 2):
        target = as_mesh(target, "target")
        if target.topology != source.topology:
            same_size = (target.n_vertices, target.n_faces) == (source.n_vertices, source.n_faces)
            if same_size and np.array_equal(target.faces[:, ::-1], source.faces):
                reason = ("its faces are the source's with the opposite orientation; flip them "
                          "(qsa_jax.orient_outward)")
                raise MeshError(f"target must have the same connectivity as the source: {reason}")
            elif same_size:
                reason = (f"both have V={source.n_vertices}, F={source.n_faces}, but the faces "
                          "differ (another vertex order or triangulation)")
            else:
                reason = (f"got V={target.n_vertices}, F={target.n_faces} against "
                          f"V={source.n_vertices}, F={source.n_faces}")
            raise MeshError(
                "target must have the same connectivity as the source (identical faces): "
                f"{reason}. Remesh one onto the other first."
            )
        return target
    target = np.asarray(target, dtype=np.float64)
    if target.shape != (source.n_vertices, 3):
        raise MeshError(f"target vertices must have shape {(source.n_vertices, 3)}, "
                        f"got {target.shape}")
    return Mesh(target, source.topology)


_LOSSES = ("vertices", "chamfer", "varifold")


@linalg.error_boundary
@renamed(rtol="tol")
def fit_curvature_potential(
    source: Mesh,
    target,
    *,
    loss: str = "vertices",
    init=None,
    solver: str = "newton_cg",
    smoothness: float = 0.0,
    size: float = 0.0,
    tol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 50,
    gradient_tol: float = 1e-4,
    cg_max_steps: int = 100,
    initial_damping: float = 1e-3,
    precondition: str | None = "area",
    newton: bool | None = None,
    progress=None,
    **spin_options,
) -> FitResult:
    """Fit ρ so that ``spin_transform(source, ρ)`` matches ``target`` up to similarity.

    Parameters
    ----------
    source : Mesh, closed genus 0.
    target : Mesh or (N, 3) array
        ``loss="vertices"``: a Mesh with the source's faces, or its (V, 3) vertices.
        ``"chamfer"``: any Mesh or point cloud; ``"varifold"``: any Mesh.
    loss : {"vertices", "chamfer", "varifold"}
        ``"vertices"`` (default): the M_V-weighted vertex distance after Procrustes alignment
        (same connectivity). ``"chamfer"``: the symmetric Chamfer distance after a similarity
        (Procrustes with scale), each fit vertex against its closest point on the target
        surface (nearest point of a cloud) and each target point against its closest point on
        the fitted surface, area-weighted, relative to the target's RMS radius
        (:mod:`qsa_jax._icp`); minimised by an ICP loop: the assignment held fixed, a few
        steps of ``solver`` (``"newton_cg"`` or ``"sparse_gauss_newton"``) on it, re-assigned (Anderson
        extrapolation across assignments), ``max_steps`` assignments at most, stationary when
        the true Chamfer gradient has fallen to ``gradient_tol`` of its start. The target
        must be roughly posed: the start matches centroids and radii, not orientations.
        ``solver="bfgs"`` with ``"chamfer"``, and ``"varifold"``: BFGS over ρ and a rotation
        of the transformed source (a unit quaternion, from the identity) on
        :func:`qsa_jax.losses.chamfer_distance` / :func:`qsa_jax.losses.varifold_distance`;
        the varifold costs O(F_source · F_target) kernel evaluations per evaluation (in
        blocks, so memory stays linear): decimate large targets first. ``newton`` and the
        regularisers apply to ``"vertices"`` only.
    init : {"auto", "half_density", "zero"}, (V,) array or None
        ``"half_density"``: Eq. (3.6), ρ = (H̃|df̃| − H|df|)/|df| (:func:`half_density_potential`);
        ``"zero"``: ρ = 0. ``"auto"``: Eq. (3.6), unless it is noise: Eq. (3.6) differentiates
        the target twice, which amplifies noise in it by h̄⁻² (h̄ the source's mean edge
        length). Where one implicit heat step (:func:`smoothed_potential`, t = 4 h̄²) removes
        more than half of its norm (:data:`NOISE_SHARE`), Eq. (3.6) smoothed at t = 4, 16, 64
        and 256 h̄² (:data:`START_SMOOTHING`) and ρ = 0 are probed (six spin transformations),
        and the one of least loss is the start if its distance is below half of Eq. (3.6)'s
        (:data:`START_GAIN`). ``FitResult.start`` names the one taken.
        None: "auto" for ``loss="vertices"``, "zero" for the others.
    solver : {"newton_cg", "sparse_gauss_newton", "levenberg_marquardt", "gauss_newton", "bfgs", "newton"}
        The solver that continues where the joint Newton method stalls (the target is not
        reachable: noise, another model, another pose), or ``"newton"``: Newton alone (its best
        iterate is returned, ``converged`` False if it stalled). ``"newton_cg"`` (default):
        Gauss–Newton on the aligned distance in ρ alone, matrix-free CG, the eigenvector's
        derivative by implicit differentiation with one factorisation per step
        (:mod:`qsa_jax._fit_newton_cg`). ``"sparse_gauss_newton"``: Gauss–Newton all at once
        in ρ, λ, γ and the positions with one sparse factorisation per step
        (:func:`_sparse_gauss_newton`). Both keep every iterate an exact spin transformation
        and stop at a stationary point (``gradient_tol``). The others are optimistix's,
        matrix-free.
    smoothness, size : float
        Optional regularisers added to the residual: ``smoothness · Σ_edges w_ij (ρ_i − ρ_j)²``
        (cotangent Dirichlet energy) and ``size · ‖ρ‖²_{M_V}`` (both relative to the area).
    tol, atol, max_steps : optimistix termination (relative and absolute tolerance, step limit);
        ``max_steps`` is also the step limit of ``"sparse_gauss_newton"``.
    gradient_tol : float
        ``"newton_cg"`` and ``"sparse_gauss_newton"`` stop when ``‖∇_ρ f‖`` falls to ``gradient_tol`` times its
        value at the initial ρ (``gradient_ratio``).
    cg_max_steps : CG iterations per (damped) Gauss–Newton step (truncated CG: :class:`TruncatedCG`,
        and the CG of ``"newton_cg"``).
    initial_damping : float
        Levenberg–Marquardt's first damping, relative to ``‖J‖²`` at the initial point.
    precondition : {"area", "laplacian", None}
        Preconditioner of the CG in each Levenberg–Marquardt step (the damping stays in ρ):
        ``"area"`` scales ρ at each vertex by mean area / its area (the column scaling of J);
        ``"laplacian"`` also undoes the smoothing of the ρ → shape map (singular values falling
        like 1/λ_k over the Laplacian eigenvalues), ``G = M⁻¹(C + κM)M^{-1/2}``. Measured (README,
        "Fitting"): "laplacian" reaches 1e-6 in 16 steps on a near-uniform 642-vertex sphere,
        where the others stall near 2e-6; on spot and the Stanford bunny it is far slower than
        no preconditioner (bunny after 20 steps: 3.8e-4 against 2.7e-5). "area" beats None on
        spot (after 15 steps: 1.9e-5 against 2.7e-5) and equals it on uniform meshes.
    newton : bool or None
        First try Newton's method on ρ and the spinor λ jointly (:func:`_joint_newton`): it
        converges quadratically when the target is a spin transformation of the source
        (measured: 4–8 steps to a distance ≤ 1e-11 on spot, wolf0, blub and the bunny). If the
        joint residual stalls (noise, another conformal class), ``solver`` continues from the
        better of ``init`` and Newton's ρ. It applies to every spin option (ρ per vertex or
        face, each ``normalize``, ``generalized`` either way). ``None`` (default): use it where
        the joint equations hold, i.e. without regularisers; ``True`` raises with them.
    progress : None, True (print to stderr) or callable ``(Progress)``
        Called after every loss evaluation with ``stage="evaluation"``, ``step`` (its count),
        ``seconds`` since the start and ``value`` (the loss).
    **spin_options : passed to :func:`qsa_jax.spin_transform` (``normalize``, ``tol``, ...).

    Returns
    -------
    FitResult

    Examples
    --------
    >>> fit = fit_curvature_potential(source, target)  # doctest: +SKIP
    >>> fit.distance < 1e-6  # doctest: +SKIP
    True
    """
    if loss not in _LOSSES:
        raise ValueError(f"loss must be one of {_LOSSES}, not {loss!r}")
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {_SOLVERS}, not {solver!r}")
    if loss != "vertices":
        return _fit_correspondence_free(source, target, loss, "zero" if init is None else init,
                                        solver, tol, atol, max_steps, gradient_tol, progress,
                                        spin_options)
    init = "auto" if init is None else init
    if precondition not in ("area", "laplacian", None):
        raise ValueError(f"precondition must be 'area', 'laplacian' or None, not {precondition!r}")
    for name, value in (("smoothness", smoothness), ("size", size)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, not {value!r}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be at least 1, not {max_steps!r}")
    if not (np.isfinite(gradient_tol) and 0 < gradient_tol < 1):
        raise ValueError(f"gradient_tol must be a number in (0, 1), not {gradient_tol!r}")
    if solver == "newton":
        if newton is False or loss != "vertices":
            raise ValueError("solver='newton' is the joint Newton method alone; it needs "
                             "loss='vertices' and newton not False")
        newton = True
    newton = _newton_applies(newton, smoothness, size)
    rho_on = spin_options.get("rho_on", "vertex")
    if rho_on == "face" and (smoothness or size or precondition == "laplacian"):
        raise ValueError("smoothness, size and precondition='laplacian' are defined for ρ per "
                         "vertex; with rho_on='face' leave them out")
    source = require_sphere(as_mesh(source, "source"), "fitting a curvature potential")
    target = _as_target(source, target)
    if isinstance(init, str):
        if init not in ("auto", "half_density", "zero"):
            raise ValueError(f"init must be 'auto', 'half_density', 'zero' or an array, not "
                             f"{init!r}")
        if init == "auto":
            candidates = _start_candidates(source, target)
        elif init == "half_density":
            candidates = [("half_density", half_density_potential(source, target))]
        else:
            candidates = [("zero", jnp.zeros(source.n_vertices))]
        if rho_on == "face":  # the corner mean of the vertex values
            candidates = [(k, jnp.mean(r[source.faces], axis=1)) for k, r in candidates]
    else:
        candidates = [("init", check_rho(source, init, rho_on))]
    progress = progress_callback(progress, legacy=lambda e: (e.step, e.seconds, e.value))

    weights = vertex_areas(target)
    w = weights / jnp.sum(weights)
    y = target.vertices
    radius = rms_radius(y, weights)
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
        moved = project_off_similarities(s * (x - x_fixed) @ rot.T, aligned, w)
        parts = [(jnp.sqrt(w)[:, None] * (aligned - y + moved) / radius).reshape(-1)]
        if smoothness:
            parts.append(edge_w * (rho[edges[:, 0]] - rho[edges[:, 1]]))
        if size:
            parts.append(size_w * rho)
        return jnp.concatenate(parts)

    history, record = _recorder(progress)

    def residual_logged(rho, args):
        r = residual(rho, args)
        jax.debug.callback(record, 0.5 * jnp.sum(r**2))
        return r

    def loss_logged(rho, args):
        r = residual(rho, args)
        loss = 0.5 * jnp.sum(r**2)
        jax.debug.callback(record, loss)
        return loss

    # compared by the residual's norm (the distance, with the regulariser rows if any)
    start, rho0 = _best_start(candidates, lambda rho: float(jnp.linalg.norm(residual(rho, None))))
    mass = vertex_areas(source) if rho_on == "vertex" else face_areas(source)
    pairs = _Pairs(jnp.arange(source.n_vertices), y, w, radius)
    regularizer = _regularizer_rows(source, edge_w, size_w) if (smoothness or size) else None
    objective = _TrueObjective(source, pairs, regularizer, spin_options)
    g0 = objective.gradient_norm(rho0)
    newton_residuals, steps, name = None, 0, solver
    if newton:
        record(0.5 * jnp.sum(residual(rho0, None)**2))
        outcome = _joint_newton(source, y, rho0, max_steps=min(20, int(max_steps)),
                                on_step=lambda rho: record(0.5 * jnp.sum(residual(rho, None)**2)),
                                **spin_options)
        newton_residuals, steps = outcome.residuals, len(outcome.residuals) - 1
        if outcome.converged or solver == "newton":
            return _fit_result(source, outcome.rho, residual, y, weights, steps,
                               outcome.converged, history, "newton", newton_residuals,
                               spin_options, objective, g0, start)
        name = f"newton+{solver}"
        # the better start: a stalled Newton iterate can be worse than the initial guess
        if float(jnp.sum(residual(jnp.asarray(outcome.rho), None)**2)) < float(
                jnp.sum(residual(rho0, None)**2)):
            rho0 = jnp.asarray(outcome.rho)
    if solver in ("newton_cg", "sparse_gauss_newton"):
        if solver == "newton_cg":
            from ._fit_newton_cg import reduced_gauss_newton as run
            extra = dict(cg_max_steps=int(cg_max_steps))
        else:
            run, extra = _sparse_gauss_newton, {}
        out = run(source, rho0, pairs, regularizer=regularizer, gradient_tol=gradient_tol, g0=g0,
                  max_steps=int(max_steps), on_step=lambda rho, f, ratio: record(f), **extra,
                  **spin_options)
        return _fit_result(source, out.rho, residual, y, weights, steps + out.steps,
                           out.reason == "stationary", history, name, newton_residuals,
                           spin_options, objective, g0, start, gradient=out.gradient)
    if solver == "bfgs":
        sol = optx.minimise(loss_logged, optx.BFGS(rtol=tol, atol=atol), rho0,
                            max_steps=max_steps, throw=False)
    else:
        linear = lx.Normal(TruncatedCG(rtol=1e-8, atol=1e-14, max_steps=cg_max_steps))
        if solver == "levenberg_marquardt":
            # optimistix starts from the damping λ = 1; scale the residual so that this is
            # `initial_damping` ‖J‖² (the Jacobian is ~1e-2 here: λ = 1 meant ~20 wasted steps)
            alpha = np.sqrt(1.0 / initial_damping) / _jacobian_norm(lambda u: residual(u, None), rho0)
            G, Gt = _preconditioner(source, mass, precondition)
            descent = DampedGaussNewtonDescent(mass / jnp.mean(mass), G, Gt, max_steps=cg_max_steps)
            opt = _LevenbergMarquardt(tol, atol, descent)
        else:
            alpha = 1.0
            opt = optx.GaussNewton(rtol=tol, atol=atol, linear_solver=linear)

        def scaled(u, a):
            return alpha * residual_logged(u, a)

        sol = optx.least_squares(scaled, opt, rho0, max_steps=max_steps, throw=False)
    return _fit_result(source, sol.value, residual, y, weights,
                       steps + int(sol.stats["num_steps"]), sol.result == optx.RESULTS.successful,
                       history, name, newton_residuals, spin_options, objective, g0, start)


def _recorder(progress):
    """``(history, record)``: ``record(loss)`` appends ``(evaluation, seconds, loss)`` and reports."""
    history, start = [], time.perf_counter()

    def record(value):
        entry = (len(history), time.perf_counter() - start, float(value))
        history.append(entry)
        if progress:
            progress(Progress("fit", "evaluation", step=entry[0], seconds=entry[1], value=entry[2]))

    return history, record


def _initial_rho(source: Mesh, init, rho_on: str):
    if isinstance(init, str):
        if init != "zero":
            raise ValueError(f"init must be 'zero' or an array for a target with other faces, "
                             f"not {init!r}")
        return jnp.zeros(source.n_vertices if rho_on == "vertex" else source.n_faces)
    return check_rho(source, init, rho_on)


def _frame(points, weights):
    """Weighted centroid and RMS radius (the frame :func:`qsa_jax.losses.normalize_points` removes)."""
    w = jnp.ones(points.shape[0]) if weights is None else weights
    w = w / jnp.sum(w)
    centre = jnp.sum(w[:, None] * points, axis=0)
    return centre, jnp.sqrt(jnp.sum(w * jnp.sum((points - centre) ** 2, axis=1)))


def _fit_correspondence_free(source, target, loss, init, solver, tol, atol, max_steps,
                             gradient_tol, progress, spin_options) -> FitResult:
    """Fit ρ to a target with other faces or a point cloud (``loss`` "chamfer" or "varifold").

    ``"chamfer"`` with ``solver="newton_cg"`` or ``"sparse_gauss_newton"``: the ICP loop of :mod:`qsa_jax._icp`
    (assignment held fixed, the unreachable-target solver on it, re-assigned; stationary in
    the true Chamfer distance). ``solver="bfgs"`` and ``"varifold"``: BFGS on (ρ, q), q a
    rotation of the transformed source (the nearest neighbours re-found at every evaluation).
    """
    from . import losses

    source = require_sphere(as_mesh(source, "source"), "fitting a curvature potential")
    if isinstance(target, Mesh) or type(target).__name__ == "Trimesh" or (
            isinstance(target, (tuple, list)) and len(target) == 2):
        target = as_mesh(target, "target")
        points = target.vertices
    elif loss == "varifold":
        raise MeshError("loss='varifold' compares surfaces: pass the target as a Mesh (a point "
                        "cloud has no normals; use loss='chamfer')")
    else:
        points = jnp.asarray(np.asarray(target, dtype=np.float64))
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 4:
            raise MeshError(f"a point-cloud target must have shape (N, 3) with N ≥ 4, got "
                            f"{tuple(points.shape)}")
        if not np.all(np.isfinite(np.asarray(points))):
            raise MeshError("the point-cloud target has NaN or infinite coordinates")
        target = np.asarray(points)
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be at least 1, not {max_steps!r}")
    if not (np.isfinite(gradient_tol) and 0 < gradient_tol < 1):
        raise ValueError(f"gradient_tol must be a number in (0, 1), not {gradient_tol!r}")
    from ._icp import pairs_solvers

    if loss == "chamfer" and solver != "bfgs" and solver not in pairs_solvers():
        raise ValueError(f"loss='chamfer' takes solver='bfgs' or one of "
                         f"{tuple(pairs_solvers())} (the ICP loop), not {solver!r}")
    if loss == "chamfer" and solver != "bfgs":
        return _fit_chamfer(source, target, init, solver, max_steps, gradient_tol, progress,
                            spin_options)
    rho0 = _initial_rho(source, init, spin_options.get("rho_on", "vertex"))
    progress = progress_callback(progress, legacy=lambda e: (e.step, e.seconds, e.value))
    target_elements = losses.surface_elements(target) if loss == "varifold" else None

    def posed(theta):
        x = spin_transform(source, theta[:-4], **spin_options).vertices
        q = theta[-4:] / quat.norm(theta[-4:])
        return quat.rotate(x, q)

    def objective(theta, _):
        x = posed(theta)
        if loss == "chamfer":
            return losses.chamfer_distance(x, points)
        return losses.varifold_distance(source.with_vertices(x), target_elements)

    history, record = _recorder(progress)

    def logged(theta, args):
        value = objective(theta, args)
        jax.debug.callback(record, value)
        return value

    theta0 = jnp.concatenate([rho0, jnp.array([1.0, 0.0, 0.0, 0.0])])
    gradient = jax.grad(lambda t: objective(t, None))
    g0 = float(jnp.linalg.norm(gradient(theta0)[:-4]))
    sol = optx.minimise(logged, optx.BFGS(rtol=tol, atol=atol), theta0, max_steps=max_steps,
                        throw=False)
    theta = sol.value
    value = float(objective(theta, None))
    g1 = float(jnp.linalg.norm(gradient(theta)[:-4]))
    # place the fit in the target's frame by the normalisation the loss applies to both
    x = posed(theta)
    if loss == "chamfer":
        (cx, rx), (cy, ry) = _frame(x, None), _frame(jnp.asarray(points), None)
    else:
        fitted = losses.surface_elements(source.with_vertices(x))
        (cx, rx), (cy, ry) = _frame(*fitted[:2]), _frame(*target_elements[:2])
    placed = cy + (x - cx) * (ry / rx)
    final = spin_transform(source, theta[:-4], **spin_options)
    return FitResult(
        rho=np.asarray(final.rho), vertices=np.asarray(placed), loss=value,
        distance=float(np.sqrt(max(value, 0.0))), steps=int(sol.stats["num_steps"]),
        converged=bool(sol.result == optx.RESULTS.successful), history=history,
        solver=f"bfgs ({loss})", gradient_ratio=g1 / g0 if g0 > 0 else 0.0,
        stationary=bool((g1 / g0 if g0 > 0 else 0.0) <= STATIONARY_RATIO),
        start="zero" if isinstance(init, str) else "init")


def _fit_chamfer(source, target, init, solver, max_steps, gradient_tol, progress,
                 spin_options) -> FitResult:
    """The Chamfer fit by the ICP loop (:func:`qsa_jax._icp.fit_chamfer_icp`)."""
    from ._icp import fit_chamfer_icp

    rho0 = _initial_rho(source, init, spin_options.get("rho_on", "vertex"))
    report = progress_callback(progress, legacy=lambda e: (e.step, e.seconds, e.value))
    history, record = _recorder(None)
    clock = time.perf_counter()

    def on_outer(outer, value, ratio, changed):
        if report:  # one report per assignment: the Chamfer value on it
            report(Progress("fit", "assignment", step=outer, seconds=time.perf_counter() - clock,
                            value=value))

    out = fit_chamfer_icp(source, target, rho0, solver=solver, max_steps=int(max_steps),
                          inner_steps=_ICP_INNER_STEPS, gradient_tol=gradient_tol,
                          record=record, on_outer=on_outer, **spin_options)
    final = spin_transform(source, out["rho"], **spin_options)
    return FitResult(
        rho=np.asarray(final.rho), vertices=np.asarray(out["vertices"]), loss=out["value"],
        distance=float(np.sqrt(2 * max(out["value"], 0.0))), steps=out["outer"] + out["inner"],
        converged=out["reason"] == "stationary", history=history,
        solver=f"icp+{solver} (chamfer)", gradient_ratio=float(out["ratio"]),
        stationary=bool(out["ratio"] <= gradient_tol),
        start="zero" if isinstance(init, str) else "init")


#: Gauss–Newton steps on each fixed Chamfer assignment before re-assigning
_ICP_INNER_STEPS = 2


def _fit_result(source, rho, residual, y, weights, steps, converged, history, solver,
                newton_residuals, spin_options, objective, g0, start, gradient=None) -> FitResult:
    final = spin_transform(source, rho, **spin_options)
    gradient = objective.gradient_norm(jnp.asarray(rho)) if gradient is None else gradient
    ratio = gradient / g0 if g0 > 0 else 0.0
    r = residual(jnp.asarray(rho), None)
    aligned, _ = procrustes_align(final.vertices, y, weights)
    return FitResult(
        rho=np.asarray(final.rho),
        vertices=np.asarray(aligned),
        loss=float(0.5 * jnp.sum(r**2)),
        distance=float(shape_distance(final.vertices, y, weights)),
        steps=int(steps),
        converged=bool(converged),
        history=history,
        solver=solver,
        newton_residuals=newton_residuals,
        gradient_ratio=float(ratio),
        stationary=bool(ratio <= STATIONARY_RATIO),
        start=start,
    )


def _newton_applies(newton, smoothness, size) -> bool:
    """Whether the joint Newton method is used (see ``newton`` in fit_curvature_potential)."""
    blockers = [f"{k}={v}" for k, v in (("smoothness", smoothness), ("size", size)) if v]
    if newton and blockers:
        raise ValueError("newton=True solves the unregularised spin equations; got "
                         + ", ".join(blockers) + ". Pass newton=False (or None).")
    return bool(newton if newton is not None else not blockers)


# -- joint Newton polish -----------------------------------------------------------------------
@jax.jit
def _spin_equations(rho, lam, gamma, source: Mesh, rhs_target, mass, eig_mass, scales):
    """Residuals of the spin transformation as equations in ρ (V or F), λ (V, 4) and γ.

    Row i: ``[b_i(λ) − (C y)_i, (E(ρ) λ)_i − γ m_i λ_i] / √M_i``, scaled per block, with
    ``m = eig_mass`` (M_V for the generalised eigenproblem, 1 for ``E λ = γ λ``). ``b`` is the
    Poisson right-hand side of the transformed edges (Eqs. 4.6–4.8), ``E`` is Eq. (4.5) on the
    fixed pattern, with ρ per vertex or per face (told apart by its length: F = 2V − 4 ≠ V).
    Both are local: row i sees the 1-ring of vertex i (and its faces) only.
    """
    root = jnp.sqrt(mass)[:, None]
    shape = (poisson_rhs(source, transform_edges(source, lam)) - rhs_target) / root
    rho_on = "vertex" if rho.shape[0] == source.n_vertices else "face"
    eigen = spin_eigen_defect(source, rho, lam, gamma, eig_mass, rho_on) / root
    return jnp.concatenate([scales[0] * shape, scales[1] * eigen], axis=1)


@functools.partial(jax.jit, static_argnames="rho_on")
def _local_blocks(rho, lam, gamma, source: Mesh, rhs_target, mass, eig_mass, scales,
                  rho_on: str):
    """:func:`_spin_equations` and the λ- and γ-columns of its Jacobian (one dispatch: E's blocks
    serve both), exact and local: the shape
    rows' ``∂b_a/∂λ`` per edge ``a → b`` (±w ∂ẽ/∂λ, Eqs. 4.6–4.7; (E, 4, 3, 4) for the row/column
    pairs (a, a), (a, b), (b, a), (b, b)), the eigen rows' ``L(E_ij) − γ m_i δ_ij`` per pattern
    entry (E is linear in λ: its blocks' real form, Eq. 4.1) and their γ-column ``−m λ``, each
    row divided by √M_i and scaled as its block."""
    t = source.topology
    inv_root = 1.0 / jnp.sqrt(mass)
    a, b = t.edges[:, 0], t.edges[:, 1]
    w = cotan_weights(source)[:, None, None, None]
    d = transformed_edge_jacobian(source, lam)  # (E, 2, 3, 4): ∂ẽ/∂λ_a, ∂ẽ/∂λ_b
    sign = jnp.array([-1.0, -1.0, 1.0, 1.0])[None, :, None, None]
    row_scale = (scales[0] * inv_root[jnp.stack([a, a, b, b], 1)])[..., None, None]
    shape = sign * w * jnp.concatenate([d, d], axis=1) * row_scale
    i = t.pattern_rows
    diagonal = jnp.asarray(i == t.pattern_cols)[:, None, None] * jnp.eye(4)
    blocks = (quat.left_matrix(spin_matrix_blocks(source, rho, rho_on))
              - gamma * eig_mass[i][:, None, None] * diagonal)
    eigen = (scales[1] * inv_root[i])[:, None, None] * blocks
    value = _spin_equations(rho, lam, gamma, source, rhs_target, mass, eig_mass, scales)
    return value, shape, eigen, -(scales[1] * eig_mass * inv_root)[:, None] * lam


class _SpinEquations:
    """The local spin equations of :func:`_spin_equations` with their sparse Jacobian.

    Prepared once per source and options (the Jacobian's index layout); ``linearize`` returns
    the rows (V, 7) and their Jacobian in ``(ρ, λ, γ)`` (7V × (n_ρ + 4V + 1)), ρ per vertex or
    per face, ``m = M_V`` (generalised) or 1 in the eigen rows. Every block is exact and
    closed-form (:func:`_local_blocks`; the ρ-columns are ``B = ∂(E(ρ)λ)/∂ρ``,
    :func:`qsa_jax._eigen_tangent.rho_jacobian`): no coloured JVPs over the whole mesh.
    """

    def __init__(self, source: Mesh, rho_on: str, generalized: bool):
        t = source.topology
        self.source, self.V = source, source.n_vertices
        self.mass = vertex_areas(source)
        self.eig_mass = self.mass if generalized else jnp.ones_like(self.mass)
        self.root = jnp.sqrt(self.mass)[:, None]
        self.rho_on = rho_on
        self.n_rho = self.V if rho_on == "vertex" else source.n_faces
        # row 7i + r (shape r < 3, eigen 3 + r), column n_ρ + 4j + c for λ_j, n_ρ + 4V for γ
        lam_col = lambda j: self.n_rho + 4 * np.asarray(j)[..., None, None] + np.arange(4)  # noqa: E731
        a, b = (np.asarray(t.edges[:, k]) for k in (0, 1))
        rows_of = np.stack([a, a, b, b], 1)[..., None, None]
        cols_of = np.stack([a, b, a, b], 1)
        shape_rows = np.broadcast_to(7 * rows_of + np.arange(3)[:, None], (len(a), 4, 3, 4))
        shape_cols = np.broadcast_to(lam_col(cols_of)[:, :, None, 0, :], (len(a), 4, 3, 4))
        i, j = np.asarray(t.pattern_rows), np.asarray(t.pattern_cols)
        eigen_rows = np.broadcast_to(7 * i[:, None, None] + 3 + np.arange(4)[:, None], (len(i), 4, 4))
        eigen_cols = np.broadcast_to(lam_col(j)[:, 0, :][:, None, :], (len(i), 4, 4))
        vid = np.arange(self.V)
        self._rows = np.concatenate([shape_rows.ravel(), eigen_rows.ravel(),
                                     (7 * vid[:, None] + 3 + np.arange(4)).ravel()])
        self._cols = np.concatenate([shape_cols.ravel(), eigen_cols.ravel(),
                                     np.full(4 * self.V, self.n_rho + 4 * self.V)])

    def scales(self, rho, lam, rhs):
        """Per-block scales making each block's typical size 1 (shape rows, eigen rows)."""
        return jnp.stack((1.0 / jnp.linalg.norm(rhs / self.root),
                          1.0 / eigen_row_norm(self.source, rho, lam, self.root, self.rho_on)))

    def _args(self, rhs, scales):
        return (self.source, rhs, self.mass, self.eig_mass, scales)

    def value(self, rho, lam, gamma, rhs, scales):
        return _spin_equations(rho, lam, gamma, *self._args(rhs, scales))

    def linearize(self, rho, lam, gamma, rhs, scales):
        value, shape, eigen, d_gamma = _local_blocks(
            rho, lam, gamma, *self._args(rhs, scales), rho_on=self.rho_on)
        B = rho_jacobian(self.source, rho, lam, self.rho_on).tocoo()  # rows 4i + r
        row_scale = np.asarray(scales[1] / self.root[:, 0])[B.row // 4]
        rows = np.concatenate([self._rows, 7 * (B.row // 4) + 3 + B.row % 4])
        cols = np.concatenate([self._cols, B.col])
        vals = np.concatenate([np.asarray(v).ravel() for v in (shape, eigen, d_gamma)]
                              + [B.data * row_scale])
        J = sp.csr_matrix((vals, (rows, cols)), shape=(7 * self.V, self.n_rho + 4 * self.V + 1))
        return np.asarray(value).reshape(-1), J


@dataclasses.dataclass
class _NewtonOutcome:
    rho: np.ndarray
    residuals: list  # joint residual norm (relative) after each accepted step
    converged: bool


def _normalization_rows(source: Mesh, rho_on: str, normalize: str) -> np.ndarray:
    """Rows ``A`` with ``A ρ = 0`` exactly for the normalised ρ of ``normalize_rho``."""
    if normalize == "none":
        return np.zeros((0, source.n_vertices if rho_on == "vertex" else source.n_faces))
    weight = np.asarray(vertex_areas(source) if rho_on == "vertex" else face_areas(source))
    basis = np.ones((weight.size, 1))
    if normalize == "project":
        normals = vertex_normals(source) if rho_on == "vertex" else face_normals(source)
        basis = np.column_stack([basis, np.asarray(normals)])
    rows = (basis * weight[:, None]).T
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def _joint_newton(source: Mesh, target_vertices, rho, *, tol: float = 1e-12,
                  max_steps: int = 20, on_step=None, **spin_options) -> _NewtonOutcome:
    """Newton's method on ``(ρ, λ, γ)`` jointly ("all at once") for a reachable target.

    The reduced fit ρ ↦ shape is sloppy (its Jacobian spans 7 decades on spot, and the weak
    directions are curved), so Levenberg–Marquardt creeps below ~1e-5. Written as equations in
    ρ *and* the spinor λ, the problem is local and polynomial: the target satisfies the Poisson
    equation ``C y = b(λ)`` (Eqs. 4.6–4.8; λ's free scale and rotation absorb the similarity)
    and λ is an eigenvector, ``E(ρ) λ = γ M_V λ`` (Eq. 4.4, generalised form) or
    ``E(ρ) λ = γ λ`` (``generalized=False``). ρ lives on vertices or faces (``rho_on``). Its
    Jacobian is sparse and exact in closed form (:class:`_SpinEquations`), and damped
    Gauss–Newton with a sparse Cholesky solve converges quadratically
    (:func:`qsa_jax._newton.constrained_gauss_newton`). The normalisation of ρ enters as
    dense rows ``A ρ = 0`` (Woodbury): its mean (``"mean"``), its mean and normal components
    (``"project"``), nothing (``"none"``: ρ is then determined by the shape alone). A target
    that no spin transformation reaches leaves a residual: the iteration stops when it stalls
    and reports ``converged=False``. ``spin_options`` (the above, tolerance, back end,
    placement) go to the spin transformation of the start. The normal equations are always
    factored on the host (CHOLMOD): they are too ill-conditioned for ``backend="jax"``.
    """
    rho_on = spin_options.get("rho_on", "vertex")
    preset = CONVENTIONS[spin_options.get("conventions", "qsa_jax")]
    generalized = spin_options.get("generalized")
    generalized = preset["generalized"] if generalized is None else generalized
    start = spin_transform(source, rho, **spin_options)
    eqs = _SpinEquations(source, rho_on, generalized)
    aligned, _ = procrustes_align(jnp.asarray(target_vertices), start.vertices, eqs.mass)
    rhs_target = apply_cotan_laplacian(source, aligned)
    lam = scale_to_poisson_target(source, start.lam, rhs_target)
    scales = eqs.scales(start.rho, lam, rhs_target)
    V, n_rho = source.n_vertices, start.rho.shape[0]
    rows = _normalization_rows(source, rho_on, spin_options.get("normalize") or preset["normalize"])
    constraints = np.hstack([rows, np.zeros((len(rows), 4 * V + 1))])

    def split(x):
        return jnp.asarray(x[:n_rho]), jnp.asarray(x[n_rho:-1].reshape(V, 4)), x[-1]

    def equations(x):
        return np.asarray(eqs.value(*split(x), rhs_target, scales)).reshape(-1)

    def linearize(x):
        return eqs.linearize(*split(x), rhs_target, scales)

    x0 = np.concatenate([np.asarray(start.rho), np.asarray(lam).reshape(-1),
                         [float(start.eigenvalue)]])
    outcome = constrained_gauss_newton(
        equations, linearize, x0, constraints, tol=tol, max_steps=max_steps,
        on_step=None if on_step is None else (lambda x: on_step(jnp.asarray(x[:n_rho]))))
    return _NewtonOutcome(outcome.x[:n_rho], outcome.residuals, outcome.converged)


# -- all-at-once sparse Gauss–Newton on the aligned distance -----------------------------------
class _Pairs(eqx.Module):
    """The objective's correspondences: a point of the fit against ``points[k]``.

    ``½ min_{s,R,t} Σ_k w_k |s R x̄_k + t − p_k|² / scale²`` with ``Σ w = 1``, where the fit's
    point is ``x̄_k = x_{index_k}`` (vertex form, ``index`` (K,), ``bary`` None: the
    M_V-weighted vertex distance, or a Chamfer assignment of fit vertices) or the barycentric
    combination ``x̄_k = Σ_c bary_kc x_{index_kc}`` of a face's corners (``index`` and ``bary``
    (K, 3): a target point against its closest point on the fitted surface, the weights held
    fixed). The fit's points are linear in ``x``: ``x̄ = P x`` (:func:`_pairs_matrix`).
    """

    index: jax.Array
    points: jax.Array
    weights: jax.Array
    scale: jax.Array
    bary: jax.Array | None = None


def _paired_points(x, pairs: _Pairs):
    """The fit's points ``x̄ = P x`` (K, 3) of the pairs."""
    if pairs.bary is None:
        return x[pairs.index]
    return jnp.einsum("kc,kcd->kd", pairs.bary, x[pairs.index])


def _pairs_matrix(pairs: _Pairs, n_vertices: int) -> sp.csr_matrix:
    """The sparse (K, V) matrix ``P`` with ``x̄ = P x`` (a selection, or barycentric rows)."""
    index = np.asarray(pairs.index)
    K = index.shape[0]
    if pairs.bary is None:
        return sp.csr_matrix((np.ones(K), (np.arange(K), index)), shape=(K, n_vertices))
    rows = np.repeat(np.arange(K), index.shape[1])
    return sp.csr_matrix((np.asarray(pairs.bary).reshape(-1), (rows, index.reshape(-1))),
                         shape=(K, n_vertices))


@jax.jit
def _pairs_residual(x, pairs: _Pairs):
    """Aligned residual rows (K, 3) and the alignment ``(s, R, t)`` (Procrustes, optimal)."""
    xs = _paired_points(x, pairs)
    aligned, similarity = procrustes_align(xs, pairs.points, pairs.weights)
    return jnp.sqrt(pairs.weights)[:, None] * (aligned - pairs.points) / pairs.scale, similarity


def _pairs_loss(x, pairs: _Pairs):
    """``½ Σ w |A x̄ − p|² / scale²`` at the optimal similarity ``A``. Held fixed under
    differentiation, which gives the exact gradient: ``A`` is a minimiser (envelope theorem)."""
    xs = _paired_points(x, pairs)
    _, (s, rot, t) = procrustes_align(jax.lax.stop_gradient(xs), pairs.points, pairs.weights)
    r = jnp.sqrt(pairs.weights)[:, None] * (s * xs @ rot.T + t - pairs.points) / pairs.scale
    return 0.5 * jnp.sum(r**2)


@functools.lru_cache(maxsize=16)
def _objective_gradient(spin_items: tuple):
    """``ρ ↦ (f, ∇_ρ f)`` of the true objective ``f = pairs loss(spin_transform(ρ)) + ½‖Gρ‖²``
    (autodiff through the spin transformation), compiled once per spin options."""
    spin_options = dict(spin_items)

    def f(rho, source, pairs, reg_rows, reg_cols, reg_vals, reg_zero):
        x = spin_transform(source, rho, **spin_options).vertices
        reg = reg_zero.at[reg_rows].add(reg_vals * rho[reg_cols])  # G ρ
        return _pairs_loss(x, pairs) + 0.5 * jnp.sum(reg**2)

    return jax.jit(jax.value_and_grad(f))


class _TrueObjective:
    """The fit's objective ``f(ρ)`` with the regulariser rows ``G`` (sparse, or None)."""

    def __init__(self, source: Mesh, pairs: _Pairs, regularizer, spin_options):
        G = sp.coo_matrix((0, 1)) if regularizer is None else sp.coo_matrix(regularizer)
        self._args = (source, pairs, jnp.asarray(G.row, jnp.int32),
                      jnp.asarray(G.col, jnp.int32), jnp.asarray(G.data, jnp.float64),
                      jnp.zeros(G.shape[0]))
        self._value_and_grad = _objective_gradient(tuple(sorted(spin_options.items())))

    def value_and_gradient(self, rho):
        return self._value_and_grad(jnp.asarray(rho), *self._args)

    def gradient_norm(self, rho) -> float:
        return float(jnp.linalg.norm(self.value_and_gradient(rho)[1]))


def _regularizer_rows(source: Mesh, edge_w, size_w) -> sp.csr_matrix:
    """Rows ``G`` with ``G ρ`` the regulariser part of the residual (edges, then vertices)."""
    edges = np.asarray(source.topology.edges)
    ew, V = np.asarray(edge_w), source.n_vertices
    k = np.arange(len(edges))
    smooth = sp.csr_matrix((np.concatenate([ew, -ew]), (np.concatenate([k, k]),
                            np.concatenate([edges[:, 0], edges[:, 1]]))), shape=(len(edges), V))
    return sp.vstack([smooth, sp.diags(np.asarray(size_w))]).tocsr()


@dataclasses.dataclass
class _AlignedOutcome:
    rho: np.ndarray
    steps: int
    history: list  # (step, seconds, objective) after every accepted step
    gradient: float  # ‖∇_ρ f‖ at the returned ρ
    reason: str


def _sparse_gauss_newton(source: Mesh, rho0, pairs: _Pairs, *, regularizer=None,
                         gradient_tol: float, g0: float, max_steps: int = 100,
                         constraint_weight: float = 1e6, on_step=None,
                         **spin_options) -> _AlignedOutcome:
    """Minimise the aligned distance ``f(ρ)`` over exact spin transformations (Gauss–Newton).

    All at once (unknowns ρ, λ, γ and the positions x): the objective rows
    ``√w (s R x + t − p) / scale`` (similarity ``(s, R, t)`` from the current Procrustes
    alignment, held fixed over a step: λ's free scale and rotation and the translation of x
    move the shape by every similarity, so none is lost), the Poisson equation
    ``C x = b(λ)`` (Eq. 4.8) and the eigen equation ``E(ρ) λ = γ m λ`` (Eq. 4.4) as local rows
    weighted by ``constraint_weight`` relative to the objective, the regulariser rows ``G ρ``
    and the normalisation ``A ρ = 0`` (dense, Woodbury). One sparse Cholesky solve of the damped
    normal equations per step (:class:`qsa_jax._newton.DampedNormalEquations`), the damping
    on ρ alone in the M_V metric (the constraint rows would freeze any column they are
    damped in). Only the step in ρ is kept: each trial ρ is projected by an exact
    :func:`spin_transform` and accepted by a backtracking line search on the true objective
    ``f``, so every iterate is an exact spin transformation. Stops when
    ``‖∇_ρ f‖ ≤ gradient_tol · g0`` (stationary), when a step no longer decreases ``f``, or
    after ``max_steps``. The similarity is re-fitted at every trial (variable projection).
    """
    clock = time.perf_counter()
    rho_on = spin_options.get("rho_on", "vertex")
    preset = CONVENTIONS[spin_options.get("conventions", "qsa_jax")]
    generalized = spin_options.get("generalized")
    generalized = preset["generalized"] if generalized is None else generalized
    normalize = spin_options.get("normalize") or preset["normalize"]
    eqs = _SpinEquations(source, rho_on, generalized)
    V = source.n_vertices
    n_rho = V if rho_on == "vertex" else source.n_faces
    t = source.topology
    G = sp.csr_matrix((0, n_rho)) if regularizer is None else sp.csr_matrix(regularizer)
    objective = _TrueObjective(source, pairs, regularizer, spin_options)
    laplacian = sp.csr_matrix((np.asarray(cotan_laplacian_values(source)),
                               (t.pattern_rows, t.pattern_cols)), shape=(V, V))
    rows = _normalization_rows(source, rho_on, normalize)
    n = n_rho + 4 * V + 1 + 3 * V
    constraints = np.hstack([rows, np.zeros((len(rows), n - n_rho))])
    rho_mass = np.asarray(eqs.mass if rho_on == "vertex" else face_areas(source))
    rho_mass = rho_mass / rho_mass.sum()
    root = np.sqrt(np.asarray(eqs.mass))

    def project(rho):
        """The exact state at ρ: spin transformation, λ scaled to its raw positions, f."""
        res = spin_transform(source, rho, **spin_options)
        x = res.vertices
        rhs = apply_cotan_laplacian(source, x)
        lam = scale_to_poisson_target(source, res.lam, rhs)  # C x = b(λ) exactly
        r, similarity = _pairs_residual(x, pairs)
        value = 0.5 * float(jnp.sum(r**2)) + 0.5 * float(np.sum((G @ np.asarray(res.rho))**2))
        return dict(rho=res.rho, lam=lam, gamma=res.eigenvalue, x=x, rhs=rhs, r=r,
                    similarity=similarity, f=value)

    def linearize(state, weight):
        """The damped normal equations of the all-at-once rows at an exact state."""
        s, rot, _ = state["similarity"]
        scales = eqs.scales(state["rho"], state["lam"], state["rhs"])
        # the constraint rows, weighted so that their x-columns weigh weight² times
        # the objective's (per vertex, the median)
        pois = np.asarray(laplacian.power(2).T @ (1.0 / np.asarray(eqs.mass))) * float(scales[0])**2
        c = weight * np.sqrt(np.median(count[count > 0]) * float(s)**2 / np.median(pois))
        value, J_spin = eqs.linearize(state["rho"], state["lam"], state["gamma"], state["rhs"],
                                      c * scales)
        # the shape rows' x-block: −c s₀ C / √M per coordinate
        J_x = sp.kron((sp.diags(-c * float(scales[0]) / root) @ laplacian), sp.eye(3))
        # rows of J_spin are vertex-major (7 per vertex): embed the x-block in the first 3
        J_x7 = _embed_rows(J_x, V, 7, 3)
        J_con = sp.hstack([J_spin, J_x7]).tocsr()
        # rows 3k + a, columns 3v + b: √w_k P_kv s R_ab
        J_obj = sp.hstack([sp.csr_matrix((3 * K, n_rho + 4 * V + 1)),
                           sp.kron(weighted_P, float(s) * np.asarray(rot))])
        J_reg = sp.hstack([G, sp.csr_matrix((G.shape[0], n - n_rho))])
        J = sp.vstack([J_con, J_obj, J_reg]).tocsr()
        residual = np.concatenate([value, np.asarray(state["r"]).reshape(-1),
                                   G @ np.asarray(state["rho"])])
        damping = np.zeros(n)
        damping[:n_rho] = float(s)**2 * rho_mass  # objective rows per unit radius
        z = np.concatenate([np.asarray(state["rho"]), np.asarray(state["lam"]).reshape(-1),
                            [float(state["gamma"])], np.asarray(state["x"]).reshape(-1)])
        normal.linearize(J, residual, rows=constraints, row_values=constraints @ z,
                         damping=damping, floor=0.0)

    state = project(jnp.asarray(rho0))
    # f depends on ρ only through its normalisation: iterate on the normalised ρ
    gradient = objective.value_and_gradient(state["rho"])[1]
    grad_norm = float(jnp.linalg.norm(gradient))
    history = [(0, time.perf_counter() - clock, state["f"])]
    normal = DampedNormalEquations()
    sqrt_w = np.sqrt(np.asarray(pairs.weights)) / float(pairs.scale)
    weighted_P = (sp.diags(sqrt_w) @ _pairs_matrix(pairs, V)).tocsr()
    K = weighted_P.shape[0]
    count = np.asarray(weighted_P.power(2).sum(axis=0)).ravel()  # objective weight per vertex
    mu, reason, steps = 1e-2, "max_steps", 0
    for steps in range(1, max_steps + 1):
        if grad_norm <= gradient_tol * g0:
            reason, steps = "stationary", steps - 1
            break
        boost = 1.0
        linearize(state, constraint_weight)
        trial = None
        while trial is None:
            d_rho = None
            if boost is not None:
                d_rho = jnp.asarray(normal.step(mu)[:n_rho])
                if float(gradient @ d_rho) >= 0:
                    # an ascent direction: the step left the constraints (eigenvalues of E
                    # close to γ make λ cheap to move); weight them harder and solve again,
                    # as far as the factorisation stays positive definite
                    boost = boost * 100 if boost < 1e4 else None
                    try:
                        if boost is not None:
                            linearize(state, boost * constraint_weight)
                            normal.step(mu)  # factors now: an indefinite matrix raises here
                            continue
                    except linalg.FactorizationError:
                        boost = None
                    linearize(state, constraint_weight)
                    d_rho = None
            if d_rho is None:  # steepest descent in the M_V metric, 10 % of ρ's size at most
                d_rho = -gradient / rho_mass
                d_rho = d_rho * 0.1 * max(1.0, float(jnp.abs(state["rho"]).max())) / float(
                    jnp.abs(d_rho).max())
            alpha, candidate, _ = backtrack(lambda a: project(state["rho"] + a * d_rho),
                                            state["f"], 6, 0.5)
            if candidate["f"] < state["f"]:
                trial = candidate
            if trial is None:
                if mu >= 1e6 or boost is None:
                    break
                mu *= 100  # damp harder (one more solve of the same factorisation pattern)
        if trial is None:
            reason, steps = "no_decrease", steps - 1
            break
        mu = max(mu / 10, 1e-12) if alpha == 1.0 else min(mu * 10, 1e6)
        state = trial
        gradient = objective.value_and_gradient(state["rho"])[1]
        grad_norm = float(jnp.linalg.norm(gradient))
        history.append((steps, time.perf_counter() - clock, state["f"]))
        if on_step:
            on_step(state["rho"], state["f"], grad_norm / g0)
    return _AlignedOutcome(np.asarray(state["rho"]), steps, history, grad_norm, reason)


def _embed_rows(block: sp.spmatrix, V: int, width: int, first: int) -> sp.csr_matrix:
    """Place the rows of ``block`` (V·first rows, vertex-major) as the first ``first`` of
    ``width`` rows per vertex."""
    coo = sp.coo_matrix(block)
    rows = (coo.row // first) * width + coo.row % first
    return sp.csr_matrix((coo.data, (rows, coo.col)), shape=(V * width, block.shape[1]))


__getattr__ = moved(__name__, {"RecoveryResult": "qsa_jax.inverse",
                               "recover_curvature_potential": "qsa_jax.inverse",
                               "TruncatedCG": "qsa_jax._descent",
                               "DampedGaussNewtonDescent": "qsa_jax._descent"})
