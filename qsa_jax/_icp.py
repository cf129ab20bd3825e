"""Correspondence-free fitting of ρ by an ICP-style outer loop on the Chamfer distance.

The symmetric Chamfer distance between the fitted surface ``x = spin_transform(source, ρ)``
(after a similarity) and a target (a mesh with any faces, or a point cloud) is

``f(ρ) = ½ min_{s,R,t} [ Σ_i w_i |s R x_i + t − π_T(s R x_i + t)|² + Σ_j a_j |s R π_X(y_j) + t − y_j|² ] / r²``

with ``π_T`` the closest point on the target surface (the nearest target point for a cloud),
``π_X(y_j)`` the closest point on the fitted surface, a barycentric combination of the corners
of one face, ``w`` the fit's vertex areas and ``a`` the target's (``1/M`` for a cloud), each
set summing to ½, and ``r`` the target's RMS radius. Held fixed, the assignment (closest
target points, faces and barycentric weights) makes ``f`` a weighted least-squares objective in
the fit's vertices, the form of :class:`qsa_jax.fit._Pairs`; by the envelope theorem its
gradient at the current ρ is the gradient of the true Chamfer distance (the closest point is a
minimiser). Each outer iteration assigns, measures that gradient (autodiff through
:func:`qsa_jax.spin_transform`), and runs a few steps of the fit's unreachable-target solver
(:func:`minimise_pairs`) on the fixed assignment; it stops stationary when the gradient has
fallen to ``gradient_tol`` of its value at the start.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from .geometry import rms_radius, vertex_areas
from .mesh import Mesh
from .spin import spin_transform

__all__ = []  # private: reached through qsa_jax.fit.fit_curvature_potential(loss="chamfer")


def closest_on_triangles(p, a, b, c):
    """Barycentric coordinates (Q, 3) of the closest point to ``p`` on triangles ``(a, b, c)``.

    All arrays (Q, 3), one triangle per query; the Voronoi-region tests of Ericson,
    *Real-Time Collision Detection* §5.1.5, vectorised. Degenerate triangles fall to a corner
    or an edge.
    """
    ab, ac, ap, bp, cp = b - a, c - a, p - a, p - b, p - c
    d1, d2 = np.einsum("qd,qd->q", ab, ap), np.einsum("qd,qd->q", ac, ap)
    d3, d4 = np.einsum("qd,qd->q", ab, bp), np.einsum("qd,qd->q", ac, bp)
    d5, d6 = np.einsum("qd,qd->q", ab, cp), np.einsum("qd,qd->q", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def safe(num, den):
        return num / np.where(np.abs(den) > 0, den, 1.0)

    total = va + vb + vc
    v, w = safe(vb, total), safe(vc, total)
    bary = np.stack([1 - v - w, v, w], axis=1)  # interior

    def edge(start, end, num, den):  # the point (1 − u) corner_start + u corner_end
        u = np.clip(safe(num, den), 0, 1)
        out = np.zeros((len(u), 3))
        out[:, start], out[:, end] = 1 - u, u
        return out

    # the regions in Ericson's order of precedence, assigned last-first
    regions = [
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), edge(1, 2, d4 - d3, (d4 - d3) + (d5 - d6))),  # BC
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), edge(0, 2, d2, d2 - d6)),  # AC
        ((d6 >= 0) & (d5 <= d6), np.array([0.0, 0.0, 1.0])),  # C
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), edge(0, 1, d1, d1 - d3)),  # AB
        ((d3 >= 0) & (d4 <= d3), np.array([0.0, 1.0, 0.0])),  # B
        ((d1 <= 0) & (d2 <= 0), np.array([1.0, 0.0, 0.0])),  # A
    ]
    for mask, value in regions:
        bary = np.where(mask[:, None], value, bary)
    return bary


class SurfaceProjector:
    """Closest points on a triangle mesh: the faces whose centres are the ``candidates``
    nearest to a query (a k-d tree on the face centres) are projected exactly, the closest kept.
    """

    def __init__(self, vertices, faces, candidates: int = 16):
        self.vertices, self.faces = np.asarray(vertices, np.float64), np.asarray(faces)
        self.k = min(int(candidates), len(self.faces))
        self.tree = cKDTree(self.vertices[self.faces].mean(axis=1))

    def __call__(self, queries):
        """``(face (Q,), bary (Q, 3), points (Q, 3))`` of the closest points to ``queries``."""
        q = np.asarray(queries, np.float64)
        _, cand = self.tree.query(q, k=self.k, workers=1)
        cand = cand.reshape(len(q), self.k)
        corners = self.vertices[self.faces[cand]]  # (Q, k, 3 corners, 3)
        flat = corners.reshape(-1, 3, 3)
        bary = closest_on_triangles(np.repeat(q, self.k, axis=0), flat[:, 0], flat[:, 1], flat[:, 2])
        points = np.einsum("nc,ncd->nd", bary, flat).reshape(len(q), self.k, 3)
        best = np.argmin(np.sum((points - q[:, None]) ** 2, axis=2), axis=1)
        rows = np.arange(len(q))
        return (cand[rows, best], bary.reshape(len(q), self.k, 3)[rows, best],
                points[rows, best])


class ChamferTarget:
    """A Chamfer target: its points (mesh vertices or a cloud) with weights summing to ½, its
    radius, and the map from a fit point to its closest target point."""

    def __init__(self, target):
        if isinstance(target, Mesh):
            self.points = np.asarray(target.vertices, np.float64)
            area = np.asarray(vertex_areas(target))
            self.weights = 0.5 * area / area.sum()
            surface = SurfaceProjector(self.points, target.faces)
            self.closest = lambda q: surface(q)[2]
            self.kind = f"mesh, {len(self.points)} vertices, {target.n_faces} faces"
        else:
            self.points = np.asarray(target, np.float64)
            self.weights = np.full(len(self.points), 0.5 / len(self.points))
            tree = cKDTree(self.points)
            self.closest = lambda q: self.points[tree.query(np.asarray(q), workers=1)[1]]
            self.kind = f"point cloud, {len(self.points)} points"
        self.radius = float(rms_radius(jnp.asarray(self.points), jnp.asarray(self.weights)))
        self.centre = (self.weights @ self.points) / self.weights.sum()


def assign(source: Mesh, aligned, target: ChamferTarget):
    """The :class:`qsa_jax.fit._Pairs` of the Chamfer assignment at the aligned fit ``aligned``.

    Rows: each fit vertex against its closest target point (weights: the fit's vertex areas,
    summing to ½), then each target point against its closest point on the fitted surface
    (barycentric in one face's corners). Every row is written in the barycentric form (a vertex
    row has weights (1, 0, 0) on a repeated index), so that one structure serves both halves.
    """
    from .fit import _Pairs

    V = source.n_vertices
    fitted = source.with_vertices(aligned)
    area = np.asarray(vertex_areas(fitted))
    face, bary, _ = SurfaceProjector(aligned, source.faces)(target.points)
    index = np.concatenate([np.repeat(np.arange(V)[:, None], 3, axis=1),
                            np.asarray(source.faces)[face]])
    weights = np.concatenate([np.tile([1.0, 0.0, 0.0], (V, 1)), bary])
    points = np.concatenate([target.closest(aligned), target.points])
    w = np.concatenate([0.5 * area / area.sum(), target.weights])
    return _Pairs(jnp.asarray(index, jnp.int32), jnp.asarray(points), jnp.asarray(w),
                  jnp.asarray(target.radius), jnp.asarray(weights)), face


def pairs_solvers() -> dict:
    """The fit's solvers of a fixed ``_Pairs`` objective, by ``solver=`` name. Each reaches the
    pairs only through ``_pairs_residual`` / ``_pairs_loss`` / ``_pairs_matrix``, so the
    barycentric form serves them all."""
    from . import fit
    from ._fit_newton_cg import reduced_gauss_newton

    return {"newton_cg": reduced_gauss_newton, "sparse_gauss_newton": fit._sparse_gauss_newton}


def minimise_pairs(source: Mesh, rho, pairs, *, solver: str, gradient_tol: float, g0: float,
                   max_steps: int, regularizer=None, **spin_options):
    """The fit's unreachable-target solver on a fixed :class:`qsa_jax.fit._Pairs` objective.

    The one place the ICP loop calls a pairs solver, so any solver of the
    ``(source, ρ₀, pairs, gradient_tol=, g0=, max_steps=)`` form plugs in.
    """
    solvers = pairs_solvers()
    if solver not in solvers:
        raise ValueError(f"loss='chamfer' solves its fixed-assignment steps with one of "
                         f"{tuple(solvers) + ('bfgs',)}, not {solver!r}")
    return solvers[solver](source, rho, pairs, regularizer=regularizer, gradient_tol=gradient_tol,
                           g0=g0, max_steps=max_steps, **spin_options)


def initial_pose(source: Mesh, x, target: ChamferTarget):
    """``(s, R, t)`` moving the fit onto the target's area-weighted centroid and RMS radius (no
    rotation: the target is assumed roughly posed in the source's orientation)."""
    w = np.asarray(vertex_areas(source.with_vertices(x)))
    w = w / w.sum()
    centre = w @ x
    s = target.radius / float(rms_radius(jnp.asarray(x), jnp.asarray(w)))
    return s, np.eye(3), target.centre - s * centre


def _evaluate(source, rho, pose_pairs, target, spin_options):
    """The state at ρ: vertices, pose fitted on ``pose_pairs`` (or the initial pose), the
    assignment there, and the Chamfer value on it."""
    from .fit import _pairs_loss, _pairs_residual

    x = np.asarray(spin_transform(source, rho, **spin_options).vertices)
    if pose_pairs is None:
        s, rot, t = initial_pose(source, x, target)
    else:
        _, (s, rot, t) = _pairs_residual(jnp.asarray(x), pose_pairs)
        s, rot, t = float(s), np.asarray(rot), np.asarray(t)
    pairs, face = assign(source, s * x @ rot.T + t, target)
    value = float(_pairs_loss(jnp.asarray(x), pairs))
    return dict(rho=jnp.asarray(rho), x=x, pose=(s, rot, t), pairs=pairs, face=face, f=value)


def _anderson(rhos, images, memory):
    """Anderson extrapolation (type II) of the fixed-point map ρ ↦ G(ρ) from its last
    ``memory + 1`` iterates: ``G_k − ΔG γ`` with ``γ`` minimising ``‖F_k − ΔF γ‖``, F = G − ρ."""
    R, G = np.asarray(rhos[-memory - 1:]), np.asarray(images[-memory - 1:])
    F = G - R
    dF, dG = np.diff(F, axis=0).T, np.diff(G, axis=0).T
    gamma = np.linalg.lstsq(dF, F[-1], rcond=None)[0]
    return G[-1] - dG @ gamma


def fit_chamfer_icp(source: Mesh, target, rho0, *, solver: str, max_steps: int,
                    inner_steps: int, gradient_tol: float, record, on_outer=None,
                    memory: int = 5, **spin_options):
    """The ICP loop (module docstring), Anderson-accelerated.

    Each outer iteration maps ρ to ``G(ρ)``, the solver's result on the assignment at ρ (the
    plain ICP step); ICP converges linearly (the fixed assignment holds points in place
    along the surface, where the true distance does not), so the next iterate is the Anderson
    extrapolation of the last ``memory`` steps (as AA-ICP, Pavlov et al. 2018), kept where its
    Chamfer value is below the plain step's, else the plain step (and the memory restarts).
    Returns a dict: ρ, aligned vertices, value, gradient ratio, outer and inner step counts,
    reason (``"stationary"``, ``"settled"`` or ``"max_steps"``) and the history
    ``(outer, seconds, f, ratio, changed, accelerated)``.
    """
    from .fit import _pairs_residual, _TrueObjective

    clock = time.perf_counter()
    target = ChamferTarget(target)
    state = _evaluate(source, jnp.asarray(rho0), None, target, spin_options)
    history, g0, inner, previous, reason = [], None, 0, None, "max_steps"
    rhos, images, accelerated = [], [], False
    for outer in range(max_steps + 1):
        objective = _TrueObjective(source, state["pairs"], None, spin_options)
        value, gradient = objective.value_and_gradient(state["rho"])
        value, grad_norm = float(value), float(jnp.linalg.norm(gradient))
        g0 = grad_norm if g0 is None else g0
        ratio = grad_norm / g0 if g0 > 0 else 0.0
        face = state["face"]
        changed = None if previous is None else int(np.count_nonzero(face != previous[0]))
        history.append((outer, time.perf_counter() - clock, value, ratio, changed, accelerated))
        record(value)
        if on_outer:
            on_outer(outer, value, ratio, changed)
        if ratio <= gradient_tol:
            reason = "stationary"
            break
        if previous is not None and changed == 0 and abs(previous[1] - value) <= 1e-12 * value:
            reason = "settled"
            break
        if outer == max_steps:
            break
        previous = (face, value)
        out = minimise_pairs(source, state["rho"], state["pairs"], solver=solver,
                             gradient_tol=gradient_tol, g0=g0, max_steps=inner_steps,
                             **spin_options)
        inner += out.steps
        rhos.append(np.asarray(state["rho"]))
        images.append(np.asarray(out.rho))
        plain = _evaluate(source, out.rho, state["pairs"], target, spin_options)
        accelerated = False
        if memory and len(rhos) >= 2:
            trial = _evaluate(source, _anderson(rhos, images, memory), state["pairs"], target,
                              spin_options)
            accelerated = trial["f"] < plain["f"]
        if accelerated:
            state = trial
        else:
            state = plain
            rhos, images = rhos[-1:], images[-1:]
        del rhos[:-memory - 1], images[:-memory - 1]
    # the similarity of the reported value: Procrustes on the final assignment
    _, (s, rot, t) = _pairs_residual(jnp.asarray(state["x"]), state["pairs"])
    vertices = float(s) * state["x"] @ np.asarray(rot).T + np.asarray(t)
    return dict(rho=state["rho"], vertices=vertices, value=value, ratio=ratio,
                gradient=grad_norm, g0=g0, outer=outer, inner=inner, reason=reason,
                history=history, target=target)
