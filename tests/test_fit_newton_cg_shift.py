"""Shifted trial eigensolves of the fit's ``solver="newton_cg"`` and the reuse of their factor.

References: central differences of the exact eigenvalue (δγ), the unshifted eigensolve (the
trial's eigenpair), the linalg counters (solves, factorisations), and the unshifted solver's
own end point (``shifted_trials=False``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from qsa_jax import Mesh, linalg, spin_transform
from qsa_jax._fit_newton_cg import ReducedGaussNewton, _options, reduced_gauss_newton
from qsa_jax._eigen_tangent import trial_shift
from qsa_jax.fit import _pairs_residual, _TrueObjective, half_density_potential

from test_fit_newton_cg import OPTIONS, _pairs, crane_target, ico  # noqa: F401 (fixtures)


def _state(source, target, spin_options, shift=None, rho=None):
    if rho is None:
        rho = np.asarray(half_density_potential(source, Mesh(target, source.topology)))
        if spin_options.get("rho_on") == "face":
            rho = rho[np.asarray(source.faces)].mean(1)
    res = spin_transform(source, rho, warm_start=False, shift=shift, **spin_options)
    return dict(rho=res.rho, lam=res.lam, gamma=res.eigenvalue, shift=shift), res


@pytest.mark.parametrize("spin_options", OPTIONS, ids=["default", "face-crane", "project"])
def test_linearised_eigenvalue_matches_finite_differences(ico, crane_target, spin_options):
    state, _ = _state(ico, crane_target, spin_options)
    system = ReducedGaussNewton(ico, state, _pairs(ico, crane_target), None, _options(spin_options))
    v = np.random.default_rng(0).standard_normal(state["rho"].shape[0])
    h = 1e-5
    gamma = lambda t: float(spin_transform(ico, state["rho"] + t * v, warm_start=False,  # noqa: E731
                                           **spin_options).eigenvalue)
    fd = (gamma(h) - gamma(-h)) / (2 * h)
    print(f"\n{spin_options}: dgamma {system.dgamma(v):+.10e}, central difference {fd:+.10e}")
    assert abs(system.dgamma(v) - fd) <= 1e-6 * abs(fd)


def test_trial_below_the_linearised_eigenvalue_converges_in_fewer_solves_and_its_factor_is_reused(
        ico, crane_target):
    pairs = _pairs(ico, crane_target)
    state, _ = _state(ico, crane_target, {})
    system = ReducedGaussNewton(ico, state, pairs, None, _options({}))
    objective = _TrueObjective(ico, pairs, None, {})
    gradient = np.asarray(objective.value_and_gradient(state["rho"])[1])
    # a descent step late in a fit: one that moves γ by 0.5 %
    delta = -gradient / np.linalg.norm(gradient)
    delta *= 5e-3 * float(state["gamma"]) / abs(system.dgamma(delta))
    trial_rho = np.asarray(state["rho"]) + delta
    shift = trial_shift(float(state["gamma"]), system.dgamma(delta))
    cold = spin_transform(ico, trial_rho, warm_start=False)
    before = linalg.counters()
    shifted = spin_transform(ico, trial_rho, warm_start=False, shift=shift)
    after = linalg.counters()
    gamma = float(cold.eigenvalue)
    print(f"\ntrial: gamma {gamma:.8g}, sigma {-shift:.8g} ((γ − σ)/γ = {(gamma + shift) / gamma:.1e}); "
          f"solves {int(cold.steps)} cold, {int(shifted.steps)} shifted")
    assert 0 < gamma + shift <= 1e-2 * gamma  # σ below γ′, within the reuse window
    assert after["shift_fallbacks"] == before["shift_fallbacks"]
    assert abs(float(shifted.eigenvalue) - gamma) <= 1e-10 * gamma
    np.testing.assert_allclose(np.asarray(shifted.vertices), np.asarray(cold.vertices), atol=1e-9)
    assert int(shifted.steps) <= int(cold.steps) // 2
    # the next step's K: no factorisation with the trial's shift, one without it
    counts = []
    for s in (shift, None):
        state = dict(rho=shifted.rho, lam=shifted.lam, gamma=shifted.eigenvalue, shift=s)
        before = linalg.counters()["factorizations"]
        nxt = ReducedGaussNewton(ico, state, pairs, None, _options({}))
        counts.append(linalg.counters()["factorizations"] - before)
        if s is not None:
            reused = nxt
    assert counts == [0, 1]
    # the reused K gives J v to within (γ − σ)/(γ₂ − σ) of the freshly factored one
    v = np.random.default_rng(1).standard_normal(ico.n_vertices)
    fresh, approx = nxt.jv(v), reused.jv(v)
    rel = np.linalg.norm(approx - fresh) / np.linalg.norm(fresh)
    print(f"J v with the trial's factor against a fresh K: {rel:.1e}")
    assert rel <= 2e-2


def test_shifted_trials_end_where_the_unshifted_solver_ends(ico, crane_target):
    pairs = _pairs(ico, crane_target)
    rho0 = np.asarray(half_density_potential(ico, Mesh(crane_target, ico.topology)))
    objective = _TrueObjective(ico, pairs, None, {})
    g0 = float(jnp.linalg.norm(objective.value_and_gradient(jnp.asarray(rho0))[1]))
    out = {}
    for shifted in (False, True):
        before = linalg.counters()
        run = reduced_gauss_newton(ico, rho0, pairs, gradient_tol=1e-4, g0=g0, max_steps=30,
                                   shifted_trials=shifted)
        after = linalg.counters()
        x = spin_transform(ico, run.rho).vertices
        distance = float(np.sqrt(np.sum(np.asarray(_pairs_residual(x, pairs)[0]) ** 2)))
        out[shifted] = (run, distance, after["factorizations"] - before["factorizations"],
                        after["shift_fallbacks"] - before["shift_fallbacks"])
        print(f"\nshifted_trials={shifted}: {run.reason} after {run.steps} steps, distance "
              f"{distance:.6e}, gradient ratio {run.gradient / g0:.1e}, factorisations "
              f"{out[shifted][2]}, fallbacks {out[shifted][3]}")
    for run, _, _, _ in out.values():
        assert run.reason == "stationary" and run.gradient <= 1e-4 * g0
    assert abs(out[True][1] - out[False][1]) <= 2e-2 * out[False][1]
