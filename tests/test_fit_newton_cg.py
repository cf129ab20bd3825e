"""The fit's reduced Gauss–Newton solver in ρ alone (``solver="newton_cg"``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from qsa_jax import Mesh, geometry, spin_transform
from qsa_jax._fit_newton_cg import ReducedGaussNewton, _options
from qsa_jax.fit import (
    _Pairs,
    _pairs_residual,
    _regularizer_rows,
    _TrueObjective,
    fit_curvature_potential,
    half_density_potential,
)
from qsa_jax.geometry import shape_distance

from test_fit import _fd_gradient_norm, _smooth_rho


@pytest.fixture(scope="module")
def ico():
    s = trimesh.creation.icosphere(2)
    return Mesh(s.vertices, s.faces)


@pytest.fixture(scope="module")
def ico1():
    s = trimesh.creation.icosphere(1)
    return Mesh(s.vertices, s.faces)


@pytest.fixture(scope="module")
def crane_target(ico):
    """A Crane-convention target (E λ = γ λ, ρ as given): no ρ reaches it with the defaults."""
    rho = _smooth_rho(ico, 2.0)
    return np.asarray(spin_transform(ico, rho, generalized=False, normalize="none").vertices)


def _pairs(source, target):
    w = geometry.vertex_areas(Mesh(target, source.topology))
    return _Pairs(jnp.arange(source.n_vertices), jnp.asarray(target), w / jnp.sum(w),
                  geometry.rms_radius(jnp.asarray(target), w))


OPTIONS = [dict(), dict(rho_on="face", generalized=False, normalize="none"),
           dict(generalized=False, normalize="project")]


@pytest.mark.parametrize("spin_options", OPTIONS, ids=["default", "face-crane", "project"])
def test_reduced_jacobian_matches_finite_differences_and_dense_autodiff(ico1, spin_options):
    """J v against central differences of the aligned residual through exact spin transforms,
    Jᵀ y against a dense jacfwd of it (the eigensolver's own implicit derivative), Jᵀ r
    against the true objective's autodiff gradient, with the regulariser rows G."""
    source = ico1
    target = np.asarray(spin_transform(source, _smooth_rho(source, 1.5), generalized=False,
                                       normalize="none").vertices)
    pairs = _pairs(source, target)
    rho_on = spin_options.get("rho_on", "vertex")
    rho = np.asarray(half_density_potential(source, Mesh(target, source.topology)))
    if rho_on == "face":
        rho = rho[np.asarray(source.faces)].mean(1)
    res = spin_transform(source, rho, warm_start=False, **spin_options)
    state = dict(rho=res.rho, lam=res.lam, gamma=res.eigenvalue)
    G = _regularizer_rows(source, 0.1 * np.ones(len(source.topology.edges)),
                          0.05 * np.ones(source.n_vertices)) if rho_on == "vertex" else None
    system = ReducedGaussNewton(source, state, pairs, G, _options(spin_options))

    def residual(r):
        x = spin_transform(source, r, warm_start=False, **spin_options).vertices
        return _pairs_residual(x, pairs)[0]

    rng = np.random.default_rng(0)
    v = rng.standard_normal(len(rho))
    h = 1e-5
    fd = (np.asarray(residual(jnp.asarray(res.rho + h * v)))
          - np.asarray(residual(jnp.asarray(res.rho - h * v)))) / (2 * h)
    jv = system.jv(v)
    np.testing.assert_allclose(jv, fd, atol=1e-5 * np.abs(fd).max())
    dense = np.asarray(jax.jacfwd(residual)(jnp.asarray(res.rho))).reshape(-1, len(rho))
    y = rng.standard_normal(jv.shape)
    ref = dense.T @ y.ravel()
    np.testing.assert_allclose(system.jtv(y), ref, atol=1e-5 * np.abs(ref).max())
    np.testing.assert_allclose(float(np.vdot(y, jv)), float(v @ system.jtv(y)), rtol=1e-9)
    # the gradient of f = ½‖r‖² + ½‖Gρ‖² as JᵀGN pieces, against autodiff of the true objective
    r = np.asarray(residual(jnp.asarray(res.rho)))
    grad = np.asarray(_TrueObjective(source, pairs, G, spin_options).value_and_gradient(res.rho)[1])
    gn = system.jtv(r) + (0 if G is None else G.T @ (G @ np.asarray(res.rho)))
    np.testing.assert_allclose(gn, grad, atol=1e-5 * np.abs(grad).max())
    # the damped Gauss–Newton product against the dense matrix
    dense_h = dense.T @ dense + (0 if G is None else (G.T @ G).toarray())
    np.testing.assert_allclose(system.hessian(v, 0.0), dense_h @ v,
                               atol=1e-5 * np.abs(dense_h @ v).max())


def test_unreachable_target_stationary_and_near_the_sparse_gauss_newton_result(ico, crane_target):
    """Default options on the Crane target: Newton stalls, the default newton_cg stops
    stationary (the ratio checked by finite differences of the true objective), every accepted
    step a decrease, within 5 % of the distance where sparse_gauss_newton stops (measured:
    1.216e-4 and 1.161e-4; both stop on the sloppy descent to this case's optimum, 7.4e-5,
    which both reach at gradient_tol=1e-5, docs/numerics.md)."""
    source, target = ico, crane_target
    rho0 = np.asarray(half_density_potential(source, Mesh(target, source.topology)))
    fit = fit_curvature_potential(source, target)
    sgn = fit_curvature_potential(source, target, solver="sparse_gauss_newton")
    print(f"newton_cg {fit.distance:.6e} ratio {fit.gradient_ratio:.1e} {fit.steps} steps; "
          f"sparse_gauss_newton {sgn.distance:.6e} ratio {sgn.gradient_ratio:.1e} {sgn.steps}")
    assert fit.solver == "newton+newton_cg"
    assert fit.stationary and fit.converged and fit.gradient_ratio <= 1e-4
    assert sgn.stationary and fit.distance <= 1.05 * sgn.distance
    ratio = _fd_gradient_norm(source, target, fit.rho) / _fd_gradient_norm(source, target, rho0)
    assert ratio <= 1e-4
    losses = [loss for _, _, loss in fit.history]
    assert losses[-1] == min(losses)


@pytest.mark.parametrize("sigma, max_steps", [(1e-3, 50), pytest.param(1e-2, 6, marks=pytest.mark.slow)])
def test_noisy_target_ends_at_or_below_the_clean_distance(ico, sigma, max_steps):
    """The clean shape is feasible: the fit of a noisy copy ends at or below its distance.
    At noise 1e-3 it stops stationary; at 1e-2 Gauss–Newton creeps on, fitting the noise
    (gradient ratio 2e-2 after 15 steps, docs/numerics.md): a step limit there."""
    clean = np.asarray(spin_transform(ico, _smooth_rho(ico, 1.0)).vertices)
    radius = np.sqrt(np.mean(np.sum((clean - clean.mean(0)) ** 2, 1)))
    noisy = clean + np.random.default_rng(1).standard_normal(clean.shape) * sigma * radius
    fit = fit_curvature_potential(ico, noisy, max_steps=max_steps)
    clean_to_noisy = float(shape_distance(clean, noisy, geometry.vertex_areas(
        Mesh(noisy, ico.topology))))
    print(f"noise {sigma:.0e}: {fit.solver} {fit.distance:.4e} (clean {clean_to_noisy:.4e}), "
          f"ratio {fit.gradient_ratio:.1e}, {fit.steps} steps")
    assert fit.solver == "newton+newton_cg"
    assert fit.distance <= clean_to_noisy
    assert fit.stationary == (sigma < 5e-3)


@pytest.mark.slow
@pytest.mark.parametrize("spin_options", OPTIONS[1:], ids=["face-crane", "project"])
def test_other_spin_options_and_regulariser_on_an_unreachable_target(ico, crane_target,
                                                                     spin_options):
    """On a target no spin option reaches (the Crane target stretched): "project" with a
    smoothness regulariser stops stationary (measured: 26 steps); ρ per face with Crane's
    eigenproblem (320 unknowns on 162 vertices) descends fast and then creeps (measured:
    8.5e-2 → 2.9e-3, ratio 1.8e-2 after 50 steps; 1.6e-2 after 8), so under a step limit: a
    4× decrease, every accepted step a decrease."""
    face = "rho_on" in spin_options
    extra = dict(max_steps=8) if face else dict(smoothness=1e-4)
    target = crane_target * np.array([1.0, 1.1, 0.9])
    fit = fit_curvature_potential(ico, target, solver="newton_cg", **extra, **spin_options)
    rho0 = np.asarray(half_density_potential(ico, Mesh(target, ico.topology)))
    if face:
        rho0 = rho0[np.asarray(ico.faces)].mean(1)
    start = float(shape_distance(spin_transform(ico, rho0, **spin_options).vertices, target,
                                 geometry.vertex_areas(Mesh(target, ico.topology))))
    print(f"{spin_options}: {fit.solver} {start:.3e} → {fit.distance:.3e}, ratio "
          f"{fit.gradient_ratio:.1e} in {fit.steps} steps")
    assert fit.distance < 0.25 * start if face else fit.distance < start
    if not face:
        assert fit.stationary and fit.gradient_ratio <= 1e-4
    losses = [loss for _, _, loss in fit.history]
    assert losses[-1] == min(losses)
