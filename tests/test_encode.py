"""Exact encoding of a mesh over a round sphere (qsa_jax._encode, ``encode(solver="exact")``),
against independent references: dense forward-mode and finite-difference Jacobians, NumPy
barycentric masses, a NumPy similarity alignment (Umeyama) of the decoded mesh, and a dense
SciPy generalised eigensolve of E(ρ) on the returned sphere."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from qsa_jax import Mesh
from qsa_jax import _encode
from qsa_jax.flow import decode, encode, from_sphere, to_sphere
from qsa_jax.linalg import ConvergenceError

from conftest import bumpy_mesh, icosphere, similarity_residual


def _umeyama_error(x, y, w):
    """Max distance / radius of y to the best similarity image of x (weights w), NumPy."""
    err = np.linalg.norm(similarity_residual(x, y, w)[0], axis=1)
    return err.max() / np.max(np.linalg.norm(y - y.mean(0), axis=1))


def _dense_smallest_eigenvalues(reference, mesh, rho):
    """The 5 smallest eigenvalues of ``E(ρ) λ = γ M_V λ``: E and M_V from the NumPy reference
    assembly (real form), solved densely by SciPy."""
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    E = reference.spin_matrix(V, F, np.asarray(rho)).toarray()
    m = np.repeat(reference.vertex_areas(V, F), 4)
    return sl.eigh(0.5 * (E + E.T), np.diag(m), eigvals_only=True, subset_by_index=[0, 4])


def test_equations_jacobian_matches_forward_mode_and_finite_differences(reference):
    # the coloured sparse Jacobian of the joint equations (sphere points, ρ, λ) against a dense
    # jacfwd; the γ column and the normalisation row against central differences
    v, f = icosphere(1)
    sphere = Mesh(v, f)
    rng = np.random.default_rng(0)
    V = len(v)
    target = v * (1 + 0.1 * np.sin(3 * v[:, 0]) * v[:, 1])[:, None]
    lam = np.column_stack([np.ones(V), 0.05 * rng.standard_normal((V, 3))])
    state = _encode.SphereSolve(sphere, 0.3 * v[:, 2], lam, 0.02, target)
    tangents = jnp.asarray(_encode._tangents(state.base))
    args = (state.mesh, jnp.asarray(state.base), tangents, state.radius, state.target,
            state.scales, state.root)
    z = jnp.asarray(np.column_stack([0.01 * rng.standard_normal((V, 2)), state.rho, state.lam]))
    g = jnp.asarray(0.02)
    _, J = _encode._jacobian(state.topology)(z, g, *args)
    dense = jax.jacfwd(lambda zz: _encode._equations(zz, g, *args).reshape(-1))(z)
    dense = np.asarray(dense).reshape(7 * V, 7 * V)
    assert np.abs(J.toarray() - dense).max() <= 1e-12 * np.abs(dense).max()
    h = 1e-6
    fd = (np.asarray(_encode._equations(z, g + h, *args))
          - np.asarray(_encode._equations(z, g - h, *args))).reshape(-1) / (2 * h)
    col = np.asarray(_encode._gamma_column(z, g, *args)).reshape(-1)
    assert np.abs(col - fd).max() <= 1e-7 * np.abs(col).max()
    # the mean of ρ with the moved sphere's masses (NumPy) and its gradient
    mean, grad = _encode._mean_row(z, state.mesh, jnp.asarray(state.base), tangents,
                                   state.radius)

    def numpy_mean(zz):
        pts = np.asarray(_encode._points(jnp.asarray(zz[:, :2]), jnp.asarray(state.base),
                                         tangents, state.radius))
        m = reference.vertex_areas(pts, f)
        return np.sum(m * zz[:, 2]) / m.sum()

    zn = np.asarray(z)
    assert float(mean) == pytest.approx(numpy_mean(zn), rel=1e-12)
    for i, k in ((3, 0), (10, 1), (20, 2)):
        dz = np.zeros_like(zn)
        dz[i, k] = h
        assert float(grad[i, k]) == pytest.approx(
            (numpy_mean(zn + dz) - numpy_mean(zn - dz)) / (2 * h), rel=1e-6, abs=1e-12)


@pytest.fixture(scope="module")
def bumpy_sphere():
    mesh = bumpy_mesh()
    return mesh, to_sphere(mesh, max_steps=10, strict=True)


def test_exact_encoding_reproduces_a_real_shape(bumpy_sphere, reference):
    # the 162-vertex bumpy sphere is not a spin transformation of its sphere (the fixed-sphere
    # fit leaves 2.8e-2, docs/flow.md); with the sphere's points as unknowns it is encoded to
    # rounding error, on a sphere that stays exactly round
    mesh, sphere = bumpy_sphere
    enc = encode(mesh, sphere=sphere)
    assert enc.solver == "exact" and enc.steps > 0
    y = np.asarray(enc.sphere)
    r = np.linalg.norm(y - np.asarray(sphere.centre), axis=1)
    assert np.max(np.abs(r - sphere.radius)) <= 1e-12 * sphere.radius
    assert np.max(np.abs(y - np.asarray(sphere.vertices))) > 1e-3  # the points did move
    # ρ is "mean"-normalised with the *returned* sphere's masses (NumPy)
    m = reference.vertex_areas(y, np.asarray(mesh.faces))
    rho = np.asarray(enc.rho)
    assert abs(np.sum(m * rho) / m.sum()) <= 1e-12 * np.abs(rho).max()
    spin = from_sphere(enc, enc.rho)
    x = np.asarray(mesh.vertices)
    assert _umeyama_error(np.asarray(spin.vertices), x,
                          reference.vertex_areas(x, np.asarray(mesh.faces))) <= 1e-9
    assert enc.max_error <= 1e-9
    assert np.max(np.linalg.norm(np.asarray(decode(enc)) - x, axis=1)) <= 1e-9
    # from_sphere's eigenpair is the smallest one of the dense problem (SciPy)
    dense = _dense_smallest_eigenvalues(reference, enc.mesh, enc.rho)
    assert float(spin.eigenvalue) == pytest.approx(dense[0], rel=1e-9)
    assert dense[4] - dense[0] > 1e-3 * abs(dense[4])  # separated: the quaternionic 4-fold


def test_exact_encoding_stall_is_a_named_error(bumpy_sphere):
    mesh, sphere = bumpy_sphere
    with pytest.raises(ConvergenceError, match="exact encoding"):
        _encode.exact_encoding(sphere.mesh, [np.asarray(mesh.vertices)], max_steps=1,
                               min_step=1.0, centre=sphere.centre, radius=sphere.radius)
    with pytest.raises(ValueError, match="solver"):
        encode(mesh, sphere=sphere, solver="round")
    with pytest.raises(ValueError, match="tol"):
        encode(mesh, sphere=sphere, tol=0.0)


def test_stalled_continuation_gives_up_after_probing_the_smallest_step(bumpy_sphere):
    # with one Newton step per attempt no attempt converges; each attempt is one step, so the
    # state's step count is the number of attempts: the full step and the probe at min_step
    # (a halving schedule from 1 to 1/256 would make nine)
    mesh, sphere = bumpy_sphere
    first = from_sphere(sphere, np.zeros(mesh.n_vertices))
    state = _encode.SphereSolve(sphere.mesh, first.rho, first.lam, first.eigenvalue,
                                first.vertices, centre=sphere.centre, radius=sphere.radius)
    assert state.solve(tol=1e-8)
    before = state.steps
    reached = state.follow(np.asarray(first.vertices), np.asarray(mesh.vertices), max_steps=1,
                           min_step=1.0 / 256)
    assert not reached and state.steps - before == 2


def test_gauss_newton_with_nonlinear_dense_rows():
    # callable constraints: F = x0 − x1 with the circle x0² + x1² = 2 as a dense row → (1, 1)
    import scipy.sparse as sp

    from qsa_jax._newton import constrained_gauss_newton

    def f(x):
        return np.array([x[0] - x[1]])

    def rows(x):
        return np.array([x[0] ** 2 + x[1] ** 2 - 2.0]), np.array([[2 * x[0], 2 * x[1]]])

    out = constrained_gauss_newton(f, lambda x: (f(x), sp.csr_matrix([[1.0, -1.0]])),
                                   np.array([2.0, 0.5]), rows)
    assert out.converged and len(out.residuals) <= 10
    np.testing.assert_allclose(out.x, [1.0, 1.0], atol=1e-12)
