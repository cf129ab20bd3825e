"""``spin_transform(..., shift=τ)``: the eigensolve factors ``E + τ M`` (smallest_eigenpair's sign).

References: the dense NumPy/SciPy pipeline of ``tests/_dense_spin.py`` (``scipy.linalg.eigh``),
the unshifted solve, and central finite differences. The solve counts are the eigensolver's own
(``SpinResult.steps``: one back-substitution per Lanczos step at block size 1).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import icosphere, smooth_field

import _dense_spin as ds
from qsa_jax import linalg
from qsa_jax.mesh import Mesh
from qsa_jax.spin import _spin_jit, spin_transform


@functools.lru_cache(maxsize=None)
def _case():
    V, F = icosphere(3, perturb=0.05, seed=5)
    rho = 2.0 * smooth_field(V, seed=6)
    return V, F, Mesh(V, F), rho, ds.spin_transform(V, F, rho)


def _errors(V, out, ref):
    radius = float(np.max(np.linalg.norm(V - V.mean(0), axis=1)))
    return (np.max(np.abs(np.asarray(out.vertices) - ref["vertices"])) / radius,
            abs(float(out.eigenvalue) - ref["gamma"]) / ref["gamma"],
            np.max(np.abs(np.asarray(out.lam) - ref["lam"])) / np.max(np.abs(ref["lam"])))


def test_shift_below_the_eigenvalue_matches_dense_eigh_in_fewer_solves():
    V, F, mesh, rho, ref = _case()
    gamma = ref["gamma"]  # the dense eigh's smallest eigenvalue, an independent prediction
    plain = spin_transform(mesh, rho, warm_start=False)
    rows = {"default": plain}
    for frac in (1e-1, 1e-2):
        # σ = (1 − frac) γ below the eigenvalue: τ = −σ
        rows[frac] = spin_transform(mesh, rho, warm_start=False, shift=-(1 - frac) * gamma)
    print(f"\n[shift] ico3+noise (642 V), dense gamma {gamma:.10g}, gap gamma_5/gamma_1 = "
          f"{ref['eigenvalues'][4] / gamma:.3f}")
    for key, out in rows.items():
        e_v, e_g, e_l = _errors(V, out, ref)
        print(f"  shift {key}: solves {int(out.steps)}, vertices {e_v:.1e}, gamma {e_g:.1e}, "
              f"lam {e_l:.1e}")
        assert e_v <= 1e-8 and e_g <= 1e-10 and e_l <= 1e-8
    # shift-invert gains (γ − σ)/(γ₂ − σ) a solve instead of γ/γ₂
    assert int(rows[1e-1].steps) < int(plain.steps)
    assert int(rows[1e-2].steps) <= int(plain.steps) // 2


def test_shift_above_the_eigenvalue_falls_back_to_the_default():
    V, F, mesh, rho, ref = _case()
    before = linalg.counters()["shift_fallbacks"]
    # σ = 1.5 γ: E − σ M is indefinite, so the factorisation fails and the default shift is used
    out = spin_transform(mesh, rho, warm_start=False, shift=-1.5 * ref["gamma"])
    assert linalg.counters()["shift_fallbacks"] == before + 1
    e_v, e_g, e_l = _errors(V, out, ref)
    print(f"\n[shift] fallback: vertices {e_v:.1e}, gamma {e_g:.1e}")
    assert e_v <= 1e-8 and e_g <= 1e-10 and e_l <= 1e-8


def test_a_new_shift_does_not_recompile():
    V, F, mesh, rho, ref = _case()
    spin_transform(mesh, rho, shift=-0.9 * ref["gamma"])
    size = _spin_jit._cache_size()
    for frac in (0.8, 0.95, 0.99):
        spin_transform(mesh, rho, shift=-frac * ref["gamma"])
    assert _spin_jit._cache_size() == size
    # traced inside the caller's jit as well: one compilation for every value
    f = jax.jit(lambda s: spin_transform(mesh, rho, shift=s).eigenvalue)
    values = [float(f(-frac * ref["gamma"])) for frac in (0.9, 0.99)]
    assert f._cache_size() == 1
    assert max(abs(v - ref["gamma"]) for v in values) <= 1e-10 * ref["gamma"]


def test_shifted_gradient_equals_unshifted_and_finite_differences():
    V, F, mesh, rho, ref = _case()
    W = np.random.default_rng(0).standard_normal(V.shape)
    sigma = 0.99 * ref["gamma"]

    def loss(r, shift):
        return jnp.sum(W * spin_transform(mesh, r, shift=shift, warm_start=False).vertices)

    grad = jax.jit(jax.grad(loss))
    g_plain = np.asarray(jax.grad(lambda r: jnp.sum(
        W * spin_transform(mesh, r, warm_start=False).vertices))(jnp.asarray(rho)))
    g_shift = np.asarray(grad(jnp.asarray(rho), -sigma))
    rel = np.max(np.abs(g_shift - g_plain)) / np.max(np.abs(g_plain))
    d = smooth_field(V, seed=11)
    h = 1e-4
    value = lambda t: float(loss(jnp.asarray(rho + t * d), -sigma))  # noqa: E731
    fd1 = (value(h) - value(-h)) / (2 * h)
    fd2 = (value(h / 2) - value(-h / 2)) / h
    rich = (4 * fd2 - fd1) / 3
    fd_err = abs(float(g_shift @ d) - rich) / abs(rich)
    print(f"\n[shift] gradient shifted vs unshifted {rel:.1e}; vs Richardson FD {fd_err:.1e}")
    assert rel <= 1e-7
    assert fd_err <= 1e-6


def test_staged_path_takes_the_shift():
    V, F, mesh, rho, ref = _case()
    out = spin_transform(mesh, rho, warm_start=False, shift=-0.99 * ref["gamma"],
                         progress=lambda event: None)
    e_v, e_g, _ = _errors(V, out, ref)
    assert e_v <= 1e-8 and e_g <= 1e-10 and int(out.steps) <= 5


@pytest.mark.parametrize("bad", [np.nan, np.inf, "0.1", [0.1, 0.2], 1j])
def test_rejects_bad_shift(bad):
    V, F, mesh, rho, _ = _case()
    with pytest.raises(ValueError, match="shift must be"):
        spin_transform(mesh, rho, shift=bad)
