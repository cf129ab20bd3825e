"""The fit's reduced Gauss–Newton solver in ρ alone, matrix-free CG (``solver="newton_cg"``).

The residual is the aligned vertex distance ``r(ρ) = pairs_residual(x(λ(ρ)))`` (the
correspondences of :class:`qsa_jax.fit._Pairs`, Procrustes re-fitted inside, so its derivative
is the variable-projection one), ``x`` the spin transformation's vertices by λ (Eqs. 4.6–4.8,
:func:`qsa_jax.spin.integrate_lambda`) and λ the smallest eigenvector of ``E(ρ)`` (Eq. 4.4).
Its Jacobian is applied matrix-free:

``J v = (dr/dx)(dx/dλ) δλ``, ``δλ = −K B N v``

with ``N`` the normalisation of ρ (a linear projection: mean, mean and normals, or none),
``B = ∂(E(ρ)λ)/∂ρ`` sparse and ``K = Q (E − σm)⁻¹ Qᵀ`` from one factor of ``E − σm`` per step
(:class:`qsa_jax._eigen_tangent.EigenTangent`); ``(dr/dx)(dx/dλ)`` and its adjoint are JAX
JVPs/VJPs of the Poisson integration and the alignment. Each ``J v`` or ``Jᵀ y`` is one
back-substitution and one Poisson solve. The regulariser rows ``G ρ`` join the residual.

Levenberg–Marquardt with a trust radius on ``‖δ‖_M``: each step solves
``(JᵀJ + GᵀG + μ D) δ = −∇f`` by preconditioned CG (``D`` the area metric of ρ, ``∇f`` the
exact gradient of the true objective by autodiff through :func:`qsa_jax.spin_transform`), every
trial is an exact spin transformation accepted by the backtracking line search on the true
objective (:func:`qsa_jax._newton.backtrack`), and the fit stops when ``‖∇f‖`` has fallen to
``gradient_tol`` of its start. Each trial's eigensolve is shift-inverted just below the
linearised eigenvalue ``γ + δγ``, ``δγ = λᵀ B N δ`` (``spin_transform(..., shift=−σ)``, σ
as in AIAP's ``newton_cg``: :func:`qsa_jax._eigen_tangent.trial_shift`), so it converges in a
few solves, and the accepted trial's factor of ``E − σm`` is the next step's ``K`` when ``0 < γ′ − σ ≤ 10⁻²γ′``
(:class:`~qsa_jax._eigen_tangent.EigenTangent`'s ``shift=``). Derivation and measurements:
``docs/numerics.md`` ("Unreachable targets").
"""
from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from ._eigen_tangent import EigenTangent, rho_jacobian, trial_shift, truncated_cg
from ._newton import backtrack, trust_update
from .dirac import spin_matrix_blocks
from .fit import _AlignedOutcome, _pairs_residual, _Pairs, _TrueObjective
from .geometry import face_areas, vertex_areas
from .linalg._blas import limited
from .mesh import Mesh
from .spin import CONVENTIONS, integrate_lambda, normalize_rho, spin_transform

#: relative residual of the inner CG (an inexact Gauss–Newton step)
CG_TOL = 1e-2


def _shape_residual(lam, source: Mesh, pairs: _Pairs, placement: str, backend):
    x, _ = integrate_lambda(source, lam, placement=placement, backend=backend)
    return _pairs_residual(x, pairs)[0]


@functools.partial(jax.jit, static_argnames=("placement", "backend"))
def _shape_jvp(lam, dlam, source, pairs, placement, backend):
    """``(dr/dx)(dx/dλ) δλ`` (K, 3) at λ."""
    return jax.jvp(lambda z: _shape_residual(z, source, pairs, placement, backend),
                   (lam,), (dlam,))[1]


@functools.partial(jax.jit, static_argnames=("placement", "backend"))
def _shape_vjp(lam, y, source, pairs, placement, backend):
    """``((dr/dx)(dx/dλ))ᵀ y`` (V, 4) at λ."""
    _, pullback = jax.vjp(lambda z: _shape_residual(z, source, pairs, placement, backend), lam)
    return pullback(y)[0]


@functools.partial(jax.jit, static_argnames=("rho_on", "normalize"))
def _normalize_jvp(v, source, rho_on, normalize):
    return normalize_rho(source, v, rho_on=rho_on, normalize=normalize)


@functools.partial(jax.jit, static_argnames=("rho_on", "normalize"))
def _normalize_vjp(y, source, rho_on, normalize):
    return jax.linear_transpose(
        lambda v: normalize_rho(source, v, rho_on=rho_on, normalize=normalize), y)(y)[0]


class ReducedGaussNewton:
    """The Gauss–Newton matrix of the fit at an exact state, matrix-free, on the host.

    Parameters
    ----------
    source : Mesh
    state : dict with ``rho`` (normalised), ``lam`` and ``gamma`` of ``spin_transform``, and
        ``shift``, the τ its eigensolve factored (None: the default), whose factor of
        ``E + τm`` then serves ``K`` if τ lies just below ``−γ``.
    pairs : the objective's correspondences.
    regularizer : sparse ``G`` (rows of the residual ``G ρ``) or None.
    options : dict with ``rho_on``, ``normalize``, ``generalized``, ``placement``, ``backend``.
    """

    def __init__(self, source: Mesh, state, pairs: _Pairs, regularizer, options):
        self.source, self.pairs, self.options = source, pairs, options
        rho_on = options["rho_on"]
        self.lam = jnp.asarray(state["lam"])
        mass = vertex_areas(source) if options["generalized"] else jnp.ones(source.n_vertices)
        values = spin_matrix_blocks(source, state["rho"], rho_on)
        B = rho_jacobian(source, state["rho"], state["lam"], rho_on)
        self.tangent = EigenTangent(source, state["lam"], values, state["gamma"], B, mass,
                                    "newton_cg", shift=state.get("shift"))
        self.B = B
        n = state["rho"].shape[0]
        self.G = sp.csr_matrix((0, n)) if regularizer is None else sp.csr_matrix(regularizer)

    def _n(self, v):
        o = self.options
        if o["normalize"] == "none":
            return np.asarray(v)
        return np.asarray(_normalize_jvp(jnp.asarray(v), self.source, o["rho_on"], o["normalize"]))

    def _nt(self, y):
        o = self.options
        if o["normalize"] == "none":
            return np.asarray(y)
        return np.asarray(_normalize_vjp(jnp.asarray(y), self.source, o["rho_on"], o["normalize"]))

    def dgamma(self, v) -> float:
        """``δγ = λᵀ B N v`` (Σ m|λ|² = 1), the first-order change of the eigenvalue along ρ + v."""
        return float(np.sum(np.asarray(self.lam).ravel() * (self.B @ self._n(v))))

    def jv(self, v):
        """``J v`` (K, 3): the change of the aligned residual along ρ + v (first order)."""
        dlam = self.tangent.dlam(self._n(v))
        o = self.options
        return np.asarray(_shape_jvp(self.lam, jnp.asarray(dlam), self.source, self.pairs,
                                     o["placement"], o["backend"]))

    def jtv(self, y):
        """``Jᵀ y`` (n_ρ,) for ``y`` of the residual's shape (K, 3)."""
        o = self.options
        w = _shape_vjp(self.lam, jnp.asarray(y), self.source, self.pairs, o["placement"],
                       o["backend"])
        return self._nt(self.tangent.dlam_adjoint(np.asarray(w)))

    def hessian(self, v, damping):
        """``(JᵀJ + GᵀG) v + damping · v`` (``damping`` an array: μ D)."""
        return self.jtv(self.jv(v)) + self.G.T @ (self.G @ v) + damping * v


def _options(spin_options) -> dict:
    preset = CONVENTIONS[spin_options.get("conventions", "qsa_jax")]

    def pick(name):
        value = spin_options.get(name)
        return preset[name] if value is None else value

    return dict(rho_on=spin_options.get("rho_on", "vertex"), normalize=pick("normalize"),
                generalized=bool(pick("generalized")), placement=pick("placement"),
                backend=spin_options.get("backend"))


@limited()  # many small BLAS calls outside linalg's callbacks (docs/numerics.md, "BLAS threads")
def reduced_gauss_newton(source: Mesh, rho0, pairs: _Pairs, *, regularizer=None,
                         gradient_tol: float, g0: float, max_steps: int = 100,
                         cg_max_steps: int = 100, on_step=None, shifted_trials: bool = True,
                         **spin_options) -> _AlignedOutcome:
    """Minimise the aligned distance ``f(ρ)`` over exact spin transformations: Levenberg–
    Marquardt in ρ alone, each step a matrix-free CG on the Gauss–Newton system of
    :class:`ReducedGaussNewton` (module docstring). Stops when ``‖∇_ρ f‖ ≤ gradient_tol · g0``
    (``"stationary"``), when no damped step decreases ``f`` (``"no_decrease"``) or after
    ``max_steps``. ``shifted_trials=False`` solves every trial with the default shift and
    factors ``K`` anew each step (the earlier path, kept for the benchmark's comparison).
    """
    clock = time.perf_counter()
    options = _options(spin_options)
    objective = _TrueObjective(source, pairs, regularizer, spin_options)
    G = None if regularizer is None else sp.csr_matrix(regularizer)
    rho_mass = np.asarray(vertex_areas(source) if options["rho_on"] == "vertex"
                          else face_areas(source))
    rho_mass = rho_mass / rho_mass.sum()

    def project(rho, shift=None):
        res = spin_transform(source, rho, shift=shift, **spin_options)
        r, _ = _pairs_residual(res.vertices, pairs)
        value = 0.5 * float(jnp.sum(r**2))
        if G is not None:
            value += 0.5 * float(np.sum((G @ np.asarray(res.rho))**2))
        return dict(rho=res.rho, lam=res.lam, gamma=res.eigenvalue, f=value, shift=shift)

    state = project(jnp.asarray(rho0))
    gradient = np.asarray(objective.value_and_gradient(state["rho"])[1])
    grad_norm = float(np.linalg.norm(gradient))
    history = [(0, time.perf_counter() - clock, state["f"])]
    # trust radius on ‖δ‖_M (ρ's area metric): a step past it can jump to another eigenvector
    radius = max(float(np.sqrt(rho_mass @ np.asarray(state["rho"])**2)), 1e-2)
    mu, reason, steps = None, "max_steps", 0
    for steps in range(1, max_steps + 1):
        if grad_norm <= gradient_tol * g0:
            reason, steps = "stationary", steps - 1
            break
        system = ReducedGaussNewton(source, state, pairs, regularizer, options)
        if mu is None:  # damping relative to the curvature along the gradient's direction
            p = gradient / rho_mass
            mu = 1e-3 * float(p @ system.hessian(p, 0.0) / (p @ (rho_mass * p)))
        trial = None
        for _ in range(4):  # damp harder until a step decreases f
            delta = truncated_cg(lambda v: system.hessian(v, mu * rho_mass), -gradient,
                                 1.0 / rho_mass, CG_TOL, cg_max_steps).x
            gd, md = float(gradient @ delta), float(mu * (rho_mass @ delta**2))
            norm = float(np.sqrt(rho_mass @ delta**2))
            scale = min(1.0, radius / norm) if norm > 0 else 1.0
            delta, norm = scale * delta, scale * norm
            # CG from 0 keeps δᵀH_μδ = −gᵀδ, so the model decrease needs no further product
            predicted = -(scale * gd + 0.5 * scale**2 * (-gd - md))
            gamma = float(state["gamma"])
            dgamma = system.dgamma(delta) if shifted_trials else None
            alpha, candidate, _ = backtrack(
                lambda a: project(state["rho"] + a * jnp.asarray(delta), None if dgamma is None
                                  else trial_shift(gamma, a * dgamma)), state["f"], 4, 0.25)
            if candidate["f"] < state["f"]:
                trial = candidate
                break
            mu, radius = mu * 16, 0.25 * norm
        if trial is None:
            reason, steps = "no_decrease", steps - 1
            break
        ratio = (state["f"] - trial["f"]) / max(predicted, 1e-300) if alpha == 1.0 else 0.0
        mu, radius = trust_update(ratio, alpha, norm, mu, radius, down=8.0, floor=1e-14,
                                  cap=np.inf)
        state = trial
        gradient = np.asarray(objective.value_and_gradient(state["rho"])[1])
        grad_norm = float(np.linalg.norm(gradient))
        history.append((steps, time.perf_counter() - clock, state["f"]))
        if on_step:
            on_step(state["rho"], state["f"], grad_norm / g0)
    return _AlignedOutcome(np.asarray(state["rho"]), steps, history, grad_norm, reason)
