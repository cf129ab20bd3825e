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

from conftest import similarity_residual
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


def _barycentric_areas(x, faces):
    """Vertex areas, a third of each adjacent face's area (NumPy)."""
    a = 0.5 * np.linalg.norm(np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]), axis=1)
    return np.bincount(faces.ravel(), np.repeat(a / 3.0, 3), minlength=len(x))


def _aligned_rms(x, y, w):
    """RMS (weights w) of y minus the best similarity image of x, over y's weighted RMS radius:
    the fit's ``distance``, by weighted Umeyama in NumPy."""
    err, yc = similarity_residual(x, y, w)
    return np.sqrt(np.sum(w * np.sum(err**2, 1)) / np.sum(w * np.sum(yc**2, 1)))


def test_smoothed_potential_is_one_implicit_heat_step():
    """``(M + tC)⁻¹ M ρ`` against a dense solve with libigl's cotangent and barycentric mass
    matrices (C = −igl.cotmatrix), and the damping 1/(1 + 2t) of a first spherical harmonic."""
    igl = pytest.importorskip("igl")
    from qsa_jax.fit import smoothed_potential

    s = trimesh.creation.icosphere(3)
    mesh = Mesh(s.vertices, s.faces)
    v, f = np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)
    C = -igl.cotmatrix(v, f).toarray()
    M = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_BARYCENTRIC).toarray()
    rho = np.random.default_rng(0).standard_normal(len(v))
    for t in (0.01, 0.3):
        dense = np.linalg.solve(M + t * C, M @ rho)
        np.testing.assert_allclose(np.asarray(smoothed_potential(mesh, rho, t)), dense,
                                   rtol=0, atol=1e-11 * np.abs(dense).max())
    np.testing.assert_array_equal(np.asarray(smoothed_potential(mesh, rho, 0.0)), rho)
    z = v[:, 2]  # −Δz = 2z on the unit sphere
    np.testing.assert_allclose(np.asarray(smoothed_potential(mesh, z, 0.5)), z / 2, atol=1e-2)
    for bad, match in (((rho[:5], 0.1), "shape"), ((rho, -1.0), "t must be"),
                       ((rho, np.nan), "t must be")):
        with pytest.raises(ValueError, match=match):
            smoothed_potential(mesh, *bad)


def _unit_spot():
    from conftest import load_shared

    spot = load_shared("crane_spot.obj")
    v = np.asarray(spot.vertices)
    v = v - v.mean(0)
    return Mesh(v / np.linalg.norm(v, axis=1).max(), spot.topology)


def test_auto_start_keeps_eq_3_6_on_smooth_targets():
    """Smooth targets keep Eq. (3.6). On an icosphere round trip and spot's Crane-convention
    target one heat step removes ≈ 20 % of its norm: no probe. On blub's Crane-convention
    target (thin fins) it removes ≈ 70 %: the probes are made, ρ = 0 has the least distance
    (every distance recomputed here in NumPy), but not half of Eq. (3.6)'s, and Eq. (3.6) is
    kept (on the benchmark's blub target it converges in 14 s, ρ = 0 in 50 steps to 1.2e-2)."""
    from conftest import load_shared
    from qsa_jax.fit import START_GAIN, _best_start, _start_candidates

    s = trimesh.creation.icosphere(3)
    blub = load_shared("crane_blub.obj")
    v = np.asarray(blub.vertices)
    v = v - v.mean(0)
    blub = Mesh(v / np.linalg.norm(v, axis=1).max(), blub.topology)
    crane = dict(generalized=False, normalize="none")
    for mesh, options, probed in ((Mesh(s.vertices, s.faces), {}, False),
                                  (_unit_spot(), crane, False), (blub, crane, True)):
        x, y, z = np.asarray(mesh.vertices).T
        target = np.asarray(spin_transform(mesh, 2.0 * (np.sin(2 * x) * np.cos(3 * y) + 0.5 * z),
                                           **options).vertices)
        w = _barycentric_areas(target, np.asarray(mesh.faces))
        candidates = _start_candidates(mesh, Mesh(target, mesh.topology))
        distances = {name: _aligned_rms(np.asarray(spin_transform(mesh, rho).vertices), target, w)
                     for name, rho in candidates}
        print(distances)
        assert (len(candidates) > 1) == probed
        assert _best_start(candidates, lambda rho: _aligned_rms(
            np.asarray(spin_transform(mesh, rho).vertices), target, w))[0] == "half_density"
        if probed:
            least = min(distances, key=distances.get)
            assert least != "half_density"
            assert distances[least] >= START_GAIN * distances["half_density"]


def test_noisy_spot_auto_start_ends_below_the_clean_distance():
    """spot (2.9k V) plus noise at 1e-3 of its radius: Eq. (3.6) differentiates the noise twice
    (its start is 10× ‖ρ‖ off), and the fit from it ends stationary above the clean shape's
    distance (3.9e-3 against 2.9e-3, docs/numerics.md). The default start is then the probe of
    least loss (every probe's distance recomputed here in NumPy), a smoothed Eq. (3.6), from
    which the fit ends stationary below the clean distance, a feasible point."""
    from qsa_jax.fit import _start_candidates

    source = _unit_spot()
    faces = np.asarray(source.faces)
    x, y, z = np.asarray(source.vertices).T
    clean = np.asarray(spin_transform(source, 2.0 * (np.sin(2 * x) * np.cos(3 * y) + 0.5 * z)).vertices)
    noisy = clean + 1e-3 * np.random.default_rng(0).standard_normal(clean.shape)
    w = _barycentric_areas(noisy, faces)
    clean_distance = _aligned_rms(clean, noisy, w)
    starts = {name: _aligned_rms(np.asarray(spin_transform(source, rho).vertices), noisy, w)
              for name, rho in _start_candidates(source, Mesh(noisy, source.topology))}
    fit = fit_curvature_potential(source, noisy)
    distance = _aligned_rms(np.asarray(fit.vertices), noisy, w)
    print(f"starts {starts}; clean {clean_distance:.4e}; fit {fit.solver} from {fit.start}: "
          f"{distance:.4e}, ratio {fit.gradient_ratio:.1e}, {fit.steps} steps")
    assert fit.start == min(starts, key=starts.get) != "half_density"
    assert starts[fit.start] < 0.5 * starts["half_density"]
    assert abs(fit.distance - distance) <= 1e-9
    assert fit.stationary and distance <= clean_distance


def test_best_start_replaces_eq_3_6_only_at_half_its_distance():
    """The selection rule on given distances: the first candidate stays unless the least
    distance is below START_GAIN (½) of its own; a probe whose spin transformation fails is
    skipped; if all fail, a HealthError that says what to check."""
    from qsa_jax import linalg
    from qsa_jax.fit import START_GAIN, _best_start

    def pick(*distances):
        def value(i):
            if distances[i] is None:
                raise linalg.FactorizationError("not positive definite")
            return distances[i]
        return _best_start([(f"c{i}", i) for i in range(len(distances))], value)[0]

    assert START_GAIN == 0.5
    assert pick(1.0, 0.6, 0.55) == "c0"
    assert pick(1.0, 0.45, 0.3) == "c2"
    assert pick(None, 2.0, 3.0) == "c1"  # Eq. (3.6) failed: its distance counts as infinite
    assert pick(1.0, None, 0.4) == "c2"
    assert pick(7.0) == "c0"  # a single candidate is not evaluated
    with pytest.raises(linalg.HealthError, match="no start"):
        pick(None, None)
