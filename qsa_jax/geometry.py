"""Discrete differential geometry of triangle meshes (thesis Sec. 4.4, 4.7, Eq. 4.9–4.12).

Conventions (see ``errata.md``):

* Faces are counter-clockwise seen from outside; face normals point outward.
* The vertex area is the *barycentric* area ``(M_V)_ii = Σ_{t∋i} A_t / 3`` (the thesis calls it
  "Voronoi"; the barycentric area is the one for which Thm 6.4 holds).
* :func:`cotan_laplacian` is the *positive-semidefinite* cotangent matrix ``C``:
  ``C_ij = −½ (cot α_ij + cot β_ij)`` for neighbours and ``C_ii = −Σ_{j≠i} C_ij``.
  So ``C ≈ −M_V Δ`` with Δ the (negative) Laplace–Beltrami operator.
* Mean curvature is the average of the principal curvatures, positive on an outward sphere
  (``H = 1/R``).

All functions are jit-compiled and differentiable with respect to the vertex positions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import sparse
from jaxtyping import Array, Float

from ._assembly import edge_vectors, scalar_bcoo, scatter_local
from .mesh import Mesh, require_referenced

__all__ = [
    "face_areas",
    "face_normals",
    "vertex_areas",
    "vertex_normals",
    "corner_angles",
    "cotangents",
    "cotan_weights",
    "cotan_laplacian_values",
    "cotan_laplacian",
    "apply_cotan_laplacian",
    "mean_curvature_normal",
    "mean_curvature",
    "mean_curvature_half_density",
    "edge_lengths",
    "procrustes_align",
    "project_off_similarities",
    "rms_radius",
    "shape_distance",
]


def _cross_and_edges(mesh: Mesh):
    e = edge_vectors(mesh.vertices, mesh.faces)
    # e[2] × (−e[1]) = (f1 − f0) × (f2 − f0): twice the area along the outward normal
    return jnp.cross(e[:, 2], -e[:, 1]), e


@jax.jit
def face_areas(mesh: Mesh) -> Float[Array, " F"]:
    """Triangle areas ``A_t`` (the diagonal of ``M_F``).

    Examples
    --------
    >>> import trimesh
    >>> s = trimesh.creation.icosphere(3)
    >>> float(face_areas(Mesh(s.vertices, s.faces)).sum())  # → 4π as the sphere is refined
    12.50...
    """
    n, _ = _cross_and_edges(mesh)
    return 0.5 * jnp.linalg.norm(n, axis=-1)


@jax.jit
def face_normals(mesh: Mesh) -> Float[Array, "F 3"]:
    """Outward unit normals ``N_t`` of the faces (right-hand rule on the corner order)."""
    n, _ = _cross_and_edges(mesh)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


@jax.jit
def vertex_areas(mesh: Mesh) -> Float[Array, " V"]:
    """Barycentric vertex areas ``(M_V)_ii = Σ_{t∋i} A_t / 3`` (Sec. 4.4)."""
    a = jnp.repeat(face_areas(mesh) / 3.0, 3)
    return jax.ops.segment_sum(a, mesh.faces.reshape(-1), num_segments=mesh.n_vertices)


@jax.jit
def vertex_normals(mesh: Mesh) -> Float[Array, "V 3"]:
    """Area-weighted vertex normals, normalised."""
    n, _ = _cross_and_edges(mesh)
    s = jax.ops.segment_sum(jnp.repeat(n, 3, axis=0), mesh.faces.reshape(-1),
                            num_segments=mesh.n_vertices)
    return s / jnp.linalg.norm(s, axis=-1, keepdims=True)


@jax.jit
def edge_lengths(mesh: Mesh) -> Float[Array, " E"]:
    """Lengths of the topology's unique edges, in the order of ``mesh.topology.edges``."""
    e = mesh.topology.edges
    return jnp.linalg.norm(mesh.vertices[e[:, 1]] - mesh.vertices[e[:, 0]], axis=-1)


@jax.jit
def cotangents(mesh: Mesh) -> Float[Array, "F 3"]:
    """Cotangent of the interior angle at each face corner."""
    n, e = _cross_and_edges(mesh)
    double_area = jnp.linalg.norm(n, axis=-1)
    # the corner c lies between the edges −e[c+1] and e[c+2]
    dots = -jnp.sum(e[:, [1, 2, 0]] * e[:, [2, 0, 1]], axis=-1)
    return dots / double_area[:, None]


@jax.jit
def corner_angles(mesh: Mesh) -> Float[Array, "F 3"]:
    """Interior angle (radians) at each face corner; each row sums to π."""
    n, e = _cross_and_edges(mesh)
    double_area = jnp.linalg.norm(n, axis=-1)
    dots = -jnp.sum(e[:, [1, 2, 0]] * e[:, [2, 0, 1]], axis=-1)
    return jnp.arctan2(double_area[:, None], dots)


@jax.jit
def cotan_weights(mesh: Mesh) -> Float[Array, " E"]:
    """Edge weights ``w_ij = ½ (cot α_ij + cot β_ij)`` in the order of ``topology.edges``.

    A boundary edge has only one opposite angle.
    """
    half_cot = 0.5 * cotangents(mesh).reshape(-1)
    return jax.ops.segment_sum(half_cot, mesh.topology.face_edges.reshape(-1),
                               num_segments=len(mesh.topology.edges))


@jax.jit
def cotan_laplacian_values(mesh: Mesh) -> Float[Array, " P"]:
    """Values of :func:`cotan_laplacian` on ``mesh.topology``'s pattern (for solvers)."""
    cot = cotangents(mesh)
    # local 3×3 matrix of a face: off-diagonal (a, b) gets −½ cot of the third corner
    off = -0.5 * cot[:, [[0, 2, 1], [2, 0, 0], [1, 0, 0]]]
    mask = 1.0 - jnp.eye(3)
    local = off * mask
    local = local - jnp.eye(3) * jnp.sum(local, axis=2, keepdims=True)
    return scatter_local(mesh.topology, local)


def cotan_laplacian(mesh: Mesh) -> sparse.BCOO:
    """Positive-semidefinite cotangent Laplacian ``C`` (V×V BCOO), Eq. (4.9) / Thm 6.4 corrected.

    ``C_ij = −½ (cot α_ij + cot β_ij)`` for neighbours, ``C_ii = −Σ_{j≠i} C_ij``; its rows sum
    to zero. This is minus libigl's ``cotmatrix``.

    Examples
    --------
    >>> import trimesh, numpy as np
    >>> s = trimesh.creation.icosphere(2); mesh = Mesh(s.vertices, s.faces)
    >>> C = cotan_laplacian(mesh).todense()
    >>> bool(np.allclose(C.sum(1), 0))
    True
    """
    return scalar_bcoo(mesh.topology, cotan_laplacian_values(mesh))


def apply_cotan_laplacian(mesh: Mesh, x):
    """``C @ x`` for x of shape (V,) or (V, k), without forming the matrix (differentiable)."""
    t = mesh.topology
    values = cotan_laplacian_values(mesh)
    prod = values.reshape((-1,) + (1,) * (x.ndim - 1)) * x[t.pattern_cols]
    return jax.ops.segment_sum(prod, t.pattern_rows, num_segments=t.n_vertices,
                               indices_are_sorted=True)


@jax.jit
def mean_curvature_normal(mesh: Mesh) -> Float[Array, "V 3"]:
    """Mean curvature normal ``H_i N_i`` (Eq. 4.9) with the barycentric area.

    ``H_i N_i = −1/(4 A_i) Σ_j (cot α_ij + cot β_ij)(f_j − f_i) = (C f)_i / (2 A_i)``;
    on an outward sphere of radius ``R`` it tends to ``N / R``.

    Raises :class:`~qsa_jax.mesh.MeshError` (at trace time) if a vertex is in no face: its
    area is zero and the curvature undefined there.
    """
    require_referenced(mesh, "mean curvature")
    return apply_cotan_laplacian(mesh, mesh.vertices) / (2.0 * vertex_areas(mesh)[:, None])


@jax.jit
def mean_curvature(mesh: Mesh) -> Float[Array, " V"]:
    """Mean curvature ``H_i = ⟨N_i, H_i N_i⟩`` (Eq. 4.10), positive on an outward sphere."""
    return jnp.sum(vertex_normals(mesh) * mean_curvature_normal(mesh), axis=-1)


@jax.jit
def mean_curvature_half_density(mesh: Mesh) -> Float[Array, " V"]:
    """Mean curvature half-density ``(H|df|)_i = H_i √A_i`` (Eq. 4.12), invariant under scaling."""
    return mean_curvature(mesh) * jnp.sqrt(vertex_areas(mesh))


# -- similarity alignment ------------------------------------------------------------------------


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

    Examples
    --------
    >>> import numpy as np
    >>> x = jnp.asarray(np.random.default_rng(0).standard_normal((10, 3)))
    >>> aligned, (s, R, t) = procrustes_align(x, 2.0 * x + 1.0, jnp.ones(10))
    >>> round(float(s), 12)
    2.0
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


def project_off_similarities(dx, points, w):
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


def rms_radius(target, weights):
    """Weighted RMS distance of the points from their weighted centroid."""
    w = weights / jnp.sum(weights)
    centred = target - w @ target
    return jnp.sqrt(jnp.sum(w[:, None] * centred**2))


@jax.jit
def shape_distance(x, target, weights):
    """Weighted RMS distance after similarity alignment, relative to the target's RMS radius."""
    aligned, _ = procrustes_align(x, target, weights)
    w = weights / jnp.sum(weights)
    return jnp.sqrt(jnp.sum(w[:, None] * (aligned - target) ** 2)) / rms_radius(target, weights)
