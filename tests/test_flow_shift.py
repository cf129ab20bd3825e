"""The flow's predicted eigensolve shifts (qsa_jax.flow._ShiftPredictor): the Rayleigh quotient
it starts from against a dense eigh, and a flow with them against the same flow without."""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

import _dense_spin as ds
import jax.numpy as jnp
from qsa_jax import Mesh, linalg, spin_transform
from qsa_jax.flow import _ShiftPredictor, _curvature_flow, _rayleigh_quotient, _zero
from qsa_jax.geometry import mean_curvature

from conftest import bumpy_mesh, icosphere


def test_rayleigh_quotient_against_dense_eigh():
    V, F = icosphere(2, perturb=0.1, seed=1)
    mesh = Mesh(V, F)
    rho = -0.5 * np.asarray(mean_curvature(mesh))
    E = ds.spin_matrix(V, F, rho)  # real form (4V × 4V), E = A† M_F A
    m = np.repeat(ds.vertex_areas(V, F), 4)
    values, vectors = sla.eigh(E, np.diag(m))
    out = spin_transform(mesh, rho, normalize="none")
    # at the eigenvector: θ = γ, the dense smallest eigenvalue
    theta = float(_rayleigh_quotient(mesh, jnp.asarray(rho), out.lam))
    assert abs(theta - values[0]) <= 1e-9 * values[0]
    # at any λ: the generalised Rayleigh quotient xᵀEx / xᵀMx of the dense matrices, ≥ γ
    lam = np.asarray(out.lam) + 0.1 * np.random.default_rng(0).standard_normal(out.lam.shape)
    x = lam.reshape(-1)
    dense = float(x @ E @ x / (x @ (m * x)))
    theta = float(_rayleigh_quotient(mesh, jnp.asarray(rho), jnp.asarray(lam)))
    print(f"\ngamma {values[0]:.10g}; perturbed λ: θ {theta:.10g}, dense {dense:.10g}")
    assert abs(theta - dense) <= 1e-10 * dense and theta > values[0]


def _flow(mesh, predict_shift, eigen_tol):
    linalg.clear_cache()  # no result-cache hits from the other run
    before = linalg.counters()
    path = _curvature_flow(mesh, h0=_zero, max_steps=10, tau=1.0, adaptive=True, tol=None,
                           round_tol=None, preserve="area", fixed=None, min_angle=None,
                           tau_min=1e-3, tau_max=None, growth=2.0, max_residual=0.05,
                           eigen_tol=eigen_tol, progress=None, backend=None, what="willmore_flow",
                           predict_shift=predict_shift)
    after = linalg.counters()
    return path, {k: after[k] - before[k] for k in ("solves", "factorizations", "shift_fallbacks")}


def test_predicted_shifts_give_the_same_flow_in_fewer_solves():
    mesh = bumpy_mesh(3)  # 642 vertices
    # at the default eigen_tol (1e-7) this small mesh's solves take 2–3 solves either way
    plain, c_plain = _flow(mesh, False, 1e-10)
    shifted, c_shift = _flow(mesh, True, 1e-10)
    radius = float(np.max(np.linalg.norm(np.asarray(mesh.vertices), axis=1)))
    moved = float(np.max(np.abs(np.asarray(shifted.vertices) - np.asarray(plain.vertices)))) / radius
    w_err = float(np.max(np.abs(np.asarray(shifted.willmore) / np.asarray(plain.willmore) - 1)))
    print(f"\nbumpy ico3: {plain.steps} steps (rejected {plain.rejected}); solves {c_plain['solves']} "
          f"-> {c_shift['solves']}, factorisations {c_plain['factorizations']} -> "
          f"{c_shift['factorizations']}, fallbacks {c_shift['shift_fallbacks']}; vertices differ "
          f"{moved:.1e} of the radius, W {w_err:.1e}")
    assert shifted.steps == plain.steps and shifted.rejected == plain.rejected
    np.testing.assert_array_equal(np.asarray(shifted.tau), np.asarray(plain.tau))
    # both eigensolves reach the tolerance: the paths agree to it
    assert moved <= 1e-8 and w_err <= 1e-10
    assert c_shift["shift_fallbacks"] == 0  # every predicted σ was below γ
    assert c_shift["factorizations"] == c_plain["factorizations"]
    assert c_shift["solves"] < c_plain["solves"]


def test_a_prediction_above_the_eigenvalue_falls_back_and_widens_the_margin():
    mesh = bumpy_mesh(2)
    rho = -0.5 * mean_curvature(mesh)
    exact = spin_transform(mesh, rho, normalize="none")
    predictor = _ShiftPredictor()
    # a stale eigenvector with a calibration of 1: σ = 0.95 θ, far above γ
    predictor.lam = exact.lam + 0.2 * np.random.default_rng(0).standard_normal(exact.lam.shape)
    predictor.tau, predictor.ratio, predictor.ratio_tau = 1.0, 1.0, 1.0
    shift = predictor.shift(mesh, rho, 1.0)
    assert -shift > float(exact.eigenvalue)
    before = linalg.counters()["shift_fallbacks"]
    out = spin_transform(mesh, rho, normalize="none", shift=shift, warm_start=False)
    fallback = linalg.counters()["shift_fallbacks"] > before
    predictor.update(out, 1.0, fallback)
    assert fallback and predictor.margin == 0.1
    assert abs(float(out.eigenvalue) / float(exact.eigenvalue) - 1) <= 1e-9
    # the next prediction on the same problem, calibrated by this solve, lies below γ
    assert 0 < float(exact.eigenvalue) + predictor.shift(mesh, rho, 1.0)
