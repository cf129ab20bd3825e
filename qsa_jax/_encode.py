"""Exact encodings over a round sphere: Newton on the sphere's vertices as well (Ch. 3.4).

``spin(Y, ρ) = X`` posed on a fixed sphere ``Y`` has 7V equations (the eigen equation
``E(ρ) λ = γ M_V λ``, 4V rows, Eqs. 4.4–4.5; the Poisson equation ``L(Y) X = b(λ)`` with the
target's positions, 3V rows, Eqs. 4.6–4.8) for 5V + 1 unknowns (ρ, λ, γ): a real mesh is
generally not a spin transformation of its own flowed sphere. Letting the sphere's vertices
slide *on* the sphere adds 2V unknowns. The count then closes: 7V + 1 unknowns and one more
equation, the ``"mean"`` normalisation ``Σ m_i(Y) ρ_i = 0`` (with the sphere's own masses, as
:func:`qsa_jax.spin_transform` applies it), against 7V + 1 equations of which 3 are dependent
(the Poisson rows sum to 0) and 3 exact gauges (a rotation of ``Y`` with ``λ ↦ qλ``). The three
Möbius directions of the smooth theory are only nearly gauges on a mesh: the Jacobian has three
small singular values there (docs/flow.md), which the Levenberg damping holds. The sphere stays
exactly round (every iterate is projected onto it); what moves is where its vertices sit, i.e.
the discrete conformal structure.

Every equation is vertex-local (row i sees the 1-ring of i), so the Jacobian comes from coloured
JVPs (:mod:`qsa_jax._sparse_jacobian`) and a step is one sparse Cholesky solve
(:func:`qsa_jax._newton.constrained_gauss_newton`); the normalisation is its one dense row,
linearised in the sphere's positions too. A real mesh is reached by continuation: from the
sphere itself (ρ = 0) along a chain of targets (:func:`qsa_jax.flow.encode`: the mesh alone),
each segment followed on the straight line of vertex positions with an adaptive step. Where
the continuation stalls, a :class:`~qsa_jax.linalg.ConvergenceError` says so (never NaN).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from ._newton import constrained_gauss_newton, eigen_row_norm, spin_eigen_defect
from ._options import Progress
from ._sparse_jacobian import VertexLocalJacobian
from .geometry import apply_cotan_laplacian, procrustes_align, vertex_areas
from .linalg import ConvergenceError
from .mesh import Mesh
from .spin import poisson_rhs, scale_to_poisson_target, spin_transform, transform_edges

# per-vertex unknowns, vertex-major: two tangential coordinates of the sphere point, ρ, λ (4)
_WIDTH = 7


def _tangents(base):
    """Two unit tangents per point of a centred sphere (any orthonormal pair ⟂ the radius)."""
    n = base / np.linalg.norm(base, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return np.stack([t1, np.cross(n, t1)])


def _points(a, base, tangents, radius):
    """Sphere points moved by tangential coordinates ``a`` (V, 2), projected back radially."""
    p = base + a[:, :1] * tangents[0] + a[:, 1:2] * tangents[1]
    return radius * p / jnp.linalg.norm(p, axis=1, keepdims=True)


@jax.jit
def _equations(z, gamma, template: Mesh, base, tangents, radius, target, scales, root):
    """``[Poisson (3), eigen (4)]`` per vertex for ``z = (a, ρ, λ)`` (V, 7) and γ, each block
    M_V^{-1/2}-weighted and scaled to norm ~1 at the segment's start."""
    mesh = template.with_vertices(_points(z[:, :2], base, tangents, radius))
    lam = z[:, 3:]
    poisson = (poisson_rhs(mesh, transform_edges(mesh, lam))
               - apply_cotan_laplacian(mesh, target)) / root
    eigen = spin_eigen_defect(mesh, z[:, 2], lam, gamma, vertex_areas(mesh)) / root
    return jnp.concatenate([scales[0] * poisson, scales[1] * eigen], axis=1)


@jax.jit
def _gamma_column(z, gamma, *args):
    return jax.jvp(lambda g: _equations(z, g, *args), (gamma,), (jnp.ones_like(gamma),))[1]


def _mean_value(z, template: Mesh, base, tangents, radius):
    """``Σ m_i ρ_i / Σ m_i`` with the masses ``m = M_V`` of the moved sphere (the ``"mean"``
    normalisation of :func:`qsa_jax.spin.normalize_rho`)."""
    m = vertex_areas(template.with_vertices(_points(z[:, :2], base, tangents, radius)))
    return jnp.sum(m * z[:, 2]) / jnp.sum(m)


@jax.jit
def _mean_row(z, template: Mesh, base, tangents, radius):
    """The one dense row: the mean of ρ and its gradient (V, 7)."""
    return jax.value_and_grad(_mean_value)(z, template, base, tangents, radius)


@functools.lru_cache(maxsize=4)
def _jacobian(topology) -> VertexLocalJacobian:
    adjacency = sp.coo_matrix((np.ones(len(topology.pattern_rows)),
                               (topology.pattern_rows, topology.pattern_cols)))
    return VertexLocalJacobian(_equations, adjacency, _WIDTH)


class SphereSolve:
    """State of the Newton solve: the sphere ``Y`` (centred), ρ, λ, γ, and the current target.

    Parameters
    ----------
    sphere : Mesh whose vertices lie on a sphere; its vertices are put exactly on the sphere
        of ``centre`` and ``radius`` (default: the vertex mean and the RMS distance to it).
    rho, lam, gamma : start (ρ on vertices, λ (V, 4), the eigenvalue γ).
    target : (V, 3) positions ``X`` of the Poisson equation.
    centre, radius : the sphere, optional.
    """

    def __init__(self, sphere: Mesh, rho, lam, gamma, target, centre=None, radius=None):
        y = np.asarray(sphere.vertices, np.float64)
        self.centre = y.mean(0) if centre is None else np.asarray(centre, np.float64)
        y = y - self.centre
        self.radius = (float(np.sqrt(np.mean(np.sum(y**2, 1)))) if radius is None
                       else float(radius))
        self.base = y / np.linalg.norm(y, axis=1, keepdims=True) * self.radius
        self.topology = sphere.topology
        self.rho = np.asarray(rho, np.float64)
        self.lam = np.asarray(lam, np.float64)
        self.gamma = float(gamma)
        self.steps = 0
        self.set_target(target)

    @property
    def mesh(self) -> Mesh:
        """The current sphere (centred at the origin)."""
        return Mesh(self.base, self.topology, validate=False)

    def set_target(self, target):
        """A new target ``X``. Its scale is absorbed by λ's (least squares of the Poisson
        equation, as the fit's Newton); its rotation must be close to λ's (align it first)."""
        mesh = self.mesh
        self.target = jnp.asarray(target, jnp.float64)
        mass = vertex_areas(mesh)
        self.root = jnp.sqrt(mass)[:, None]
        rhs = apply_cotan_laplacian(mesh, self.target)
        self.lam = np.asarray(scale_to_poisson_target(mesh, jnp.asarray(self.lam), rhs))
        self.scales = jnp.stack((1.0 / jnp.linalg.norm(rhs / self.root),
                                 1.0 / eigen_row_norm(mesh, jnp.asarray(self.rho), self.lam,
                                                      self.root)))

    def solve(self, *, tol: float = 1e-12, max_steps: int = 30) -> bool:
        """Newton from the current state; True when the equations and the normalisation hold
        to ``tol`` (the state is updated either way; ``residuals`` holds the history)."""
        V = len(self.base)
        jac = _jacobian(self.topology)
        tangents = jnp.asarray(_tangents(self.base))
        args = (self.mesh, jnp.asarray(self.base), tangents, self.radius, self.target,
                self.scales, self.root)

        def split(x):
            return jnp.asarray(x[:-1].reshape(V, _WIDTH)), x[-1]

        def equations(x):
            z, g = split(x)
            return np.asarray(_equations(z, g, *args)).reshape(-1)

        def linearize(x):
            z, g = split(x)
            value, J = jac(z, g, *args)
            column = np.asarray(_gamma_column(z, jnp.asarray(g), *args)).reshape(-1, 1)
            return np.asarray(value).reshape(-1), sp.hstack([J, sp.csr_matrix(column)]).tocsr()

        def rows(x):
            z, _ = split(x)
            value, grad = _mean_row(z, args[0], args[1], tangents, self.radius)
            return np.atleast_1d(np.asarray(value)), np.append(np.asarray(grad), 0.0)[None, :]

        z0 = np.column_stack([np.zeros((V, 2)), self.rho, self.lam])
        x0 = np.append(z0.reshape(-1), self.gamma)
        out = constrained_gauss_newton(equations, linearize, x0, rows, tol=tol,
                                       max_steps=max_steps)
        z, g = split(out.x)
        z = np.asarray(z)
        if not (np.all(np.isfinite(z)) and np.isfinite(g)):
            return False
        self.base = np.asarray(_points(jnp.asarray(z[:, :2]), jnp.asarray(self.base), tangents,
                                       self.radius))
        self.rho, self.lam, self.gamma = z[:, 2], z[:, 3:], float(g)
        self.residuals = out.residuals
        self.steps += len(out.residuals) - 1
        return bool(out.converged)

    def _save(self):
        return (self.base.copy(), self.rho.copy(), self.lam.copy(), self.gamma)

    def _restore(self, saved):
        self.base, self.rho, self.lam, self.gamma = (saved[0].copy(), saved[1].copy(),
                                                    saved[2].copy(), saved[3])

    def follow(self, start, end, *, tol: float = 1e-12, path_tol: float = 1e-8,
               last: bool = True, max_steps: int = 30, min_step: float = 1.0 / 256,
               on_step=None) -> bool:
        """Continue a converged state from target ``start`` to ``end`` along the straight line
        of vertex positions, halving the step where Newton does not converge (and doubling it
        after a success). False (at the last converged state) if the step falls below
        ``min_step``.

        The first failure is followed by a probe at ``min_step``: where even that fails, the
        halvings in between could not succeed either, and False comes at once (on spot: after
        two attempts instead of nine)."""
        start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
        t, h, probed = 0.0, 1.0, False

        def attempt(t, h):
            saved = self._save()
            self.set_target((1 - t - h) * start + (t + h) * end)
            # points on the way only guide the next: solved to path_tol, the end to tol
            if self.solve(tol=tol if (t + h >= 1.0 and last) else path_tol,
                          max_steps=max_steps):
                if on_step is not None:
                    on_step(t + h, h)
                return True
            self._restore(saved)
            return False

        while t < 1.0:
            h = min(h, 1.0 - t)
            if attempt(t, h):
                t, h = t + h, 2 * h
                continue
            h /= 2
            stalled = h < min_step
            if not (stalled or probed) and 1.0 - t > min_step:
                probed = True
                if attempt(t, min_step):
                    t += min_step
                else:
                    stalled = True  # no step of at least min_step converges from here
            if stalled:
                self.set_target((1 - t) * start + t * end)
                return False
        return True


def exact_encoding(source: Mesh, targets, *, tol: float = 1e-12, path_tol: float = 1e-8,
                   max_steps: int = 30,
                   min_step: float = 1.0 / 256, centre=None, radius=None, progress=None):
    """ρ and the sphere's vertex positions with ``spin(sphere, ρ) = targets[-1]`` exactly.

    Parameters
    ----------
    source : Mesh on a round sphere (the flow's sphere).
    targets : sequence of (V, 3) positions, the last one the mesh to encode: the continuation
        starts at ρ = 0 on ``source`` and follows them in order (each aligned by a similarity
        onto the previous one, whose frame λ carries).
    tol : tolerance of the scaled equations and of the normalisation of ρ at the end.
    path_tol : the same on the way (points that only guide the next step).
    max_steps : Newton steps per continuation step.
    min_step : smallest continuation step (fraction of a segment) before giving up.
    centre, radius : the sphere (default: :class:`SphereSolve`'s).
    progress : callable of one :class:`Progress` or None.

    Returns
    -------
    (vertices, rho, steps) : the sphere's new vertices (on the sphere of ``source``: same centre
        and radius), ρ (``"mean"``-normalised with their masses) and the Newton steps done.

    Raises
    ------
    ConvergenceError
        When a continuation step would have to fall below ``min_step``.

    Example
    -------
    >>> y, rho, steps = exact_encoding(sphere.mesh, [mesh.vertices])  # doctest: +SKIP
    >>> spin_transform(sphere.mesh.with_vertices(y), rho).vertices  # ≃ mesh  # doctest: +SKIP
    """
    start = time.perf_counter()
    first = spin_transform(source, jnp.zeros(source.n_vertices))
    state = SphereSolve(source, first.rho, first.lam, first.eigenvalue, first.vertices,
                        centre=centre, radius=radius)
    if not state.solve(tol=path_tol, max_steps=max_steps):
        raise ConvergenceError("exact encoding: Newton did not converge on the sphere itself "
                               "(ρ = 0); is the source a round sphere with a good "
                               "triangulation?")
    previous = np.asarray(first.vertices)
    weights = vertex_areas(source)
    for k, target in enumerate(targets):
        target, _ = procrustes_align(jnp.asarray(target, jnp.float64), jnp.asarray(previous),
                                     weights)
        target = np.asarray(target)

        def report(t, h, k=k):
            if progress is not None:
                progress(Progress("encode", f"segment {k + 1}/{len(targets)} t={t:.4g}",
                                  step=state.steps, seconds=time.perf_counter() - start,
                                  value=float(state.residuals[-1])))

        if not state.follow(previous, target, tol=tol, path_tol=path_tol,
                            last=k == len(targets) - 1, max_steps=max_steps,
                            min_step=min_step, on_step=report):
            raise ConvergenceError(
                f"exact encoding: the continuation stalled on segment {k + 1} of "
                f"{len(targets)} (Newton does not converge for steps ≥ {min_step:g} of it); "
                "the straight-line homotopy from the sphere does not reach this mesh (on "
                "strongly crowded spheres, e.g. spot's, see docs/flow.md); lower min_step, or "
                "use solver='fixed' for a least-squares encoding")
        previous = target
    return state.base + state.centre, state.rho, state.steps
