"""Tests of qsa_jax.linalg against independent references (dense numpy/scipy, finite differences)."""
import jax

jax.config.update("jax_enable_x64", True)

import warnings  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg  # noqa: E402
from jax.test_util import check_grads  # noqa: E402
from scipy.spatial import Delaunay  # noqa: E402

import qsa_jax.linalg as la  # noqa: E402

HOST_BACKENDS = [
    "cholmod",
    "superlu",
    pytest.param(
        "scikit", marks=pytest.mark.skipif(not la.CholmodScikit.available(), reason="scikit-sparse not installed")
    ),
]
ALL_BACKENDS = HOST_BACKENDS + ["jax"]


# --- independent references ------------------------------------------------------------------


def mesh_edges(n, seed=0):
    """Edges of a Delaunay triangulation of random points: a planar, mesh-like graph."""
    tri = Delaunay(np.random.default_rng(seed).random((n, 2))).simplices
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def left_matrix(q):
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def hamilton(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def dense_real_form(rows, cols, qv, n):
    a = np.zeros((4 * n, 4 * n))
    for r, c, q in zip(rows, cols, qv):
        a[4 * r : 4 * r + 4, 4 * c : 4 * c + 4] += left_matrix(q)
    return a


def dense_scalar(rows, cols, v, n):
    a = np.zeros((n, n))
    np.add.at(a, (rows, cols), v)
    return a


CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def quaternion_matrix(n, seed=0, shift=0.1, connection=False, flat=False):
    """Quaternionic Hermitian matrix on a mesh pattern, both triangles stored.

    ``connection``: a connection Laplacian ``sum w_e |x_a - u_e x_b|^2`` (+ shift),
    whose smallest eigenvalues have mesh-Laplacian-like small gaps; ``flat``
    sets ``u_e = 1`` so that the kernel (shift 0) is the constant quaternions.
    """
    rng = np.random.default_rng(seed)
    e = mesh_edges(n, seed)
    if connection:
        u = np.tile([1.0, 0, 0, 0], (len(e), 1)) if flat else rng.standard_normal((len(e), 4))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        q = -(rng.random(len(e)) + 0.5)[:, None] * u
    else:
        q = rng.standard_normal((len(e), 4))
    d = np.zeros(n)
    np.add.at(d, e[:, 0], np.linalg.norm(q, axis=1))
    np.add.at(d, e[:, 1], np.linalg.norm(q, axis=1))
    rows = np.concatenate([e[:, 0], e[:, 1], np.arange(n)])
    cols = np.concatenate([e[:, 1], e[:, 0], np.arange(n)])
    qv = np.concatenate([q, q * CONJ, np.stack([d + shift, 0 * d, 0 * d, 0 * d], -1)])
    return la.QuaternionPattern(rows, cols, n), qv, e


def hermitian_direction(pattern, n_edges, rng):
    """Perturbation of qvalues that keeps E quaternionic Hermitian."""
    d = rng.standard_normal((pattern.nnz, 4))
    d[n_edges : 2 * n_edges] = d[:n_edges] * CONJ
    d[2 * n_edges :, 1:] = 0.0
    return d


def laplacian(n, seed=0):
    e = mesh_edges(n, seed)
    rows = np.concatenate([e[:, 0], e[:, 1], np.arange(n)])
    cols = np.concatenate([e[:, 1], e[:, 0], np.arange(n)])
    w = np.random.default_rng(seed).random(len(e)) + 0.5

    def values(w):
        deg = jnp.zeros(n).at[e[:, 0]].add(w).at[e[:, 1]].add(w)
        return jnp.concatenate([-w, -w, deg])

    return la.SparsePattern(rows, cols, (n, n)), values, w


@pytest.fixture(autouse=True)
def _fresh_cache():
    la.clear_cache()
    la.set_cache_size(4)
    yield
    la.clear_cache()
    la.set_cache_size(4)


# --- patterns ---------------------------------------------------------------------------------


def test_pattern_hash_eq_immutable():
    r, c = np.array([0, 1, 1]), np.array([0, 1, 0])
    p1, p2 = la.SparsePattern(r, c, (2, 2)), la.SparsePattern(r.copy(), c.copy(), (2, 2))
    assert p1 == p2 and hash(p1) == hash(p2) and len({p1, p2}) == 1
    assert p1 != la.SparsePattern(c, r, (2, 2))
    assert p1 != la.QuaternionPattern(r, c, 2)
    with pytest.raises(AttributeError):
        p1.rows = c
    with pytest.raises(ValueError):
        p1.rows[0] = 1
    with pytest.raises(ValueError):
        la.SparsePattern([0, 2], [0, 0], (2, 2))


def test_pattern_sums_duplicates_and_takes_symmetric_part():
    rng = np.random.default_rng(0)
    n = 7
    rows, cols = rng.integers(0, n, 40), rng.integers(0, n, 40)  # with duplicates
    v = rng.standard_normal(40)
    a = dense_scalar(rows, cols, v, n)
    p = la.SparsePattern(rows, cols, (n, n))
    np.testing.assert_allclose(p.to_csc(v).toarray(), 0.5 * (a + a.T), atol=1e-15)
    low = p.structure(lower=True).csc(v).toarray()
    np.testing.assert_allclose(low, np.tril(0.5 * (a + a.T)), atol=1e-15)


def test_quaternion_forms_follow_conventions():
    pattern, qv, _ = quaternion_matrix(12, seed=1)
    rng = np.random.default_rng(1)
    qv = qv + 0.3 * rng.standard_normal(qv.shape)  # also non-Hermitian values
    n = pattern.n_blocks
    dense = dense_real_form(pattern.rows, pattern.cols, qv, n)
    np.testing.assert_allclose(pattern.real_form(qv).toarray(), 0.5 * (dense + dense.T), atol=1e-14)
    x = rng.standard_normal((n, 4))
    # (A x)_r = sum_k q_k * x_{c_k} with the Hamilton product
    ax = np.zeros((n, 4))
    for r, c, q in zip(pattern.rows, pattern.cols, qv):
        ax[r] += hamilton(q, x[c])
    np.testing.assert_allclose(dense @ x.ravel(), ax.ravel(), atol=1e-13)
    # the complex form intertwines with the real form under x -> (w + x i, y - z i)
    herm = 0.5 * (dense + dense.T) @ x.ravel()
    z = la.quaternion_to_complex(x)
    np.testing.assert_allclose(z[::2], x[:, 0] + 1j * x[:, 1])
    np.testing.assert_allclose(z[1::2], x[:, 2] - 1j * x[:, 3])
    np.testing.assert_allclose(pattern.complex_form(qv) @ z, la.quaternion_to_complex(herm.reshape(n, 4)), atol=1e-13)
    np.testing.assert_allclose(la.complex_to_quaternion(z), x)


# --- factorization back ends ------------------------------------------------------------------


@pytest.mark.parametrize("name", HOST_BACKENDS)
def test_backend_factor_solve(name):
    backend = la.get_backend(name)
    pattern, qv, _ = quaternion_matrix(25, seed=2)
    rng = np.random.default_rng(2)
    lower = backend.triangle == "lower"
    for structure, entries in [
        (pattern.complex_structure(lower), pattern.complex_entries(qv)),
        (pattern.real_structure(lower), pattern.real_entries(qv)),
    ]:
        a = structure.csc(entries)
        dense = pattern.complex_form(qv).toarray() if structure.is_complex else pattern.real_form(qv).toarray()
        factor = backend.factor(backend.init(structure), a)
        for b in [rng.standard_normal(a.shape[0]), rng.standard_normal((a.shape[0], 3)) + 1j * rng.standard_normal((a.shape[0], 3))]:
            np.testing.assert_allclose(factor.solve(b), np.linalg.solve(dense, b), atol=1e-12)


@pytest.mark.parametrize("name", HOST_BACKENDS)
def test_backend_rejects_indefinite(name):
    backend = la.get_backend(name)
    pattern, qv, _ = quaternion_matrix(20, seed=3, shift=0.0)
    qv = qv.copy()
    qv[-1, 0] = -5.0  # one negative diagonal entry: indefinite
    structure = pattern.complex_structure(backend.triangle == "lower")
    with pytest.raises(la.FactorizationError, match="not positive definite"):
        backend.factor(backend.init(structure), structure.csc(pattern.complex_entries(qv)))
    with pytest.raises(la.FactorizationError):
        la.quaternion_solve(pattern, qv, np.ones((20, 4)), backend=name)


def test_factorization_error_under_jit_names_the_error():
    pattern, qv, _ = quaternion_matrix(10, seed=3, shift=0.0)
    qv[-1, 0] = -5.0
    f = jax.jit(lambda q: la.quaternion_solve(pattern, q, jnp.ones((10, 4))))
    with pytest.raises(Exception, match="FactorizationError"):
        f(qv).block_until_ready()


def test_get_backend():
    assert isinstance(la.get_backend(), la.CholmodCvxopt)
    assert isinstance(la.get_backend("superlu"), la.SuperLU)
    assert isinstance(la.get_backend("jax"), la.JaxPCG)
    with pytest.raises(ValueError, match="unknown backend"):
        la.get_backend("mumps")
    if not la.CholmodScikit.available():
        with pytest.raises(ImportError):
            la.get_backend("scikit")


def test_factor_cache_reuses_symbolic_and_numeric():
    pattern, values, w = laplacian(40)
    a = values(w) + jnp.where(jnp.arange(len(values(w))) >= 2 * len(w), 0.5, 0.0)  # SPD
    b = np.random.default_rng(4).standard_normal(40)
    la.reset_counters()
    x = la.solve(pattern, a, b)
    la.solve(pattern, a, b)
    assert la.counters()["factorizations"] == 1 and la.counters()["analyses"] == 1
    g = jax.grad(lambda v: jnp.sum(la.solve(pattern, v, b) ** 2))(a)
    c = la.counters()
    assert c["factorizations"] == 1 and c["solves"] == 4 and c["cache_hits"] >= 2
    # reference gradient: d/dA_rc of |A^-1 b|^2 on the symmetric part
    dense = np.asarray(pattern.to_csc(np.asarray(a)).toarray())
    bbar = np.linalg.solve(dense, 2 * np.asarray(x))
    ref = -0.5 * (bbar[pattern.rows] * np.asarray(x)[pattern.cols] + bbar[pattern.cols] * np.asarray(x)[pattern.rows])
    np.testing.assert_allclose(g, ref, atol=1e-12)
    # new values reuse the analysis once the cache recycles symbolic objects
    la.set_cache_size(1)
    for s in (2.0, 3.0, 4.0, 5.0):
        la.solve(pattern, a * s, b)
    c2 = la.counters()
    assert c2["factorizations"] == 5 and c2["analyses"] == 1


# --- differentiable solves --------------------------------------------------------------------


@pytest.mark.parametrize("name", ALL_BACKENDS)
def test_solve(name):
    pattern, values, w = laplacian(30, seed=5)
    n = 30
    a = values(w) + jnp.where(jnp.arange(pattern.nnz) >= 2 * len(w), 0.3, 0.0)
    rng = np.random.default_rng(5)
    dense = dense_scalar(pattern.rows, pattern.cols, np.asarray(a), n)
    for b in [rng.standard_normal(n), rng.standard_normal((n, 3))]:
        x = la.solve(pattern, a, b, backend=name)
        assert x.shape == b.shape
        np.testing.assert_allclose(x, np.linalg.solve(dense, b), atol=1e-10)
    check_grads(lambda v, b: la.solve(pattern, v, b, backend=name), (a, b), order=1, modes=["rev"])
    xj = jax.jit(lambda v, b: la.solve(pattern, v, b, backend=name))(a, b)
    np.testing.assert_allclose(xj, np.linalg.solve(dense, b), atol=1e-10)


def test_solve_vmap_is_one_multi_column_solve():
    pattern, values, w = laplacian(30, seed=6)
    a = values(w) + jnp.where(jnp.arange(pattern.nnz) >= 2 * len(w), 0.3, 0.0)
    bs = np.random.default_rng(6).standard_normal((5, 30))
    la.reset_counters()
    xs = jax.jit(jax.vmap(lambda b: la.solve(pattern, a, b)))(bs)
    dense = dense_scalar(pattern.rows, pattern.cols, np.asarray(a), 30)
    np.testing.assert_allclose(xs, np.linalg.solve(dense, bs.T).T, atol=1e-12)
    assert la.counters()["solves"] == 1 and la.counters()["solve_columns"] == 5
    # batched matrices: one factorization each
    scales = jnp.array([1.0, 2.0, 3.0])
    xs = jax.vmap(lambda s: la.solve(pattern, s * a, bs[0]))(scales)
    np.testing.assert_allclose(xs, np.linalg.solve(dense, bs[0])[None] / np.asarray(scales)[:, None], atol=1e-12)


@pytest.mark.parametrize("name", ALL_BACKENDS)
def test_quaternion_solve(name):
    pattern, qv, _ = quaternion_matrix(20, seed=7)
    rng = np.random.default_rng(7)
    dense = dense_real_form(pattern.rows, pattern.cols, qv, 20)
    for b in [rng.standard_normal((20, 4)), rng.standard_normal((20, 4, 2))]:
        x = la.quaternion_solve(pattern, qv, b, backend=name)
        assert x.shape == b.shape
        ref = np.linalg.solve(dense, b.reshape(80, -1)).reshape(b.shape)
        np.testing.assert_allclose(x, ref, atol=1e-10)
    # raw (not Hermitian-preserving) directions too: the operator is the Hermitian part
    check_grads(lambda q, b: la.quaternion_solve(pattern, q, b, backend=name), (qv, b), order=1, modes=["rev"])


@pytest.mark.parametrize("name", ALL_BACKENDS)
def test_laplacian_solve(name):
    n = 30
    pattern, values, w = laplacian(n, seed=8)
    rng = np.random.default_rng(8)
    b = rng.standard_normal((n, 2))
    dense = dense_scalar(pattern.rows, pattern.cols, np.asarray(values(w)), n)
    ref = np.linalg.pinv(dense) @ (b - b.mean(0))
    x = la.laplacian_solve(pattern, values(w), b, backend=name)
    np.testing.assert_allclose(x, ref, atol=1e-10)
    np.testing.assert_allclose(la.laplacian_solve(pattern, values(w), b[:, 0], backend=name, pin=7), ref[:, 0], atol=1e-10)
    # gradients along Laplacians (edge weights) and in b
    check_grads(lambda w, b: la.laplacian_solve(pattern, values(w), b, backend=name), (w, b), order=1, modes=["rev"])


# --- eigenpairs -------------------------------------------------------------------------------


def dense_eig(pattern, qv, mass):
    n = pattern.n_blocks
    a = pattern.real_form(qv).toarray()
    return scipy.linalg.eigh(a, np.diag(np.repeat(mass, 4)))


@pytest.mark.parametrize("name", ALL_BACKENDS)
def test_smallest_eigenpair_matches_dense(name):
    pattern, qv, _ = quaternion_matrix(40, seed=9, connection=True, shift=0.05)
    mass = np.random.default_rng(9).random(40) + 0.5
    lam, gamma, info = la.smallest_eigenpair(pattern, qv, mass, backend=name)
    ev, evec = dense_eig(pattern, qv, mass)
    np.testing.assert_allclose(ev[:4], ev[0], rtol=1e-10)  # real multiplicity 4
    assert abs(float(gamma) - ev[0]) <= 1e-9 * ev[0]
    lam = np.asarray(lam).ravel()
    mvec = np.repeat(mass, 4)
    np.testing.assert_allclose(lam @ (mvec * lam), 1.0, rtol=1e-12)
    u = evec[:, :4]  # M-orthonormal basis of the eigenspace
    assert np.linalg.norm(lam - u @ (u.T @ (mvec * lam))) < 1e-8
    # the reported residual is the documented one
    a = pattern.real_form(qv).toarray()
    r = a @ lam - float(gamma) * mvec * lam
    res = np.sqrt(r @ (r / mvec)) / max(abs(float(gamma)), 1 / mass.sum())
    assert float(info.residual) <= 1e-10
    np.testing.assert_allclose(float(info.residual), res, rtol=1e-3)
    assert int(info.iterations) > 0 and int(info.n_solves) >= int(info.iterations)


def test_smallest_eigenpair_singular_operator():
    # flat connection, no shift: E is singular with kernel = constant quaternions
    pattern, qv, _ = quaternion_matrix(30, seed=10, connection=True, flat=True, shift=0.0)
    mass = np.random.default_rng(10).random(30) + 0.5
    lam, gamma, info = la.smallest_eigenpair(pattern, qv, mass)
    assert abs(float(gamma)) < 1e-12 and float(info.residual) <= 1e-10
    # gauge: sum m lam is a positive real, so lam = 1 / sqrt(sum m) * (1, 0, 0, 0)
    np.testing.assert_allclose(lam, np.tile([1.0, 0, 0, 0], (30, 1)) / np.sqrt(mass.sum()), atol=1e-9)


def test_lobpcg_needs_several_times_fewer_solves_than_inverse_iteration():
    pattern, qv, _ = quaternion_matrix(120, seed=11, connection=True, shift=0.0)
    mass = np.random.default_rng(11).random(120) + 0.5
    ev = dense_eig(pattern, qv, mass)[0]
    assert 0.7 < ev[0] / ev[4] < 0.9  # a small gap, like bumpy meshes (mu1 / mu5 ~ 0.78)
    _, g1, lob = la.smallest_eigenpair(pattern, qv, mass)
    _, g2, inv = la.smallest_eigenpair(pattern, qv, mass, method="inverse")
    for g in (g1, g2):
        assert abs(float(g) - ev[0]) <= 1e-9 * ev[0]
    assert float(lob.residual) <= 1e-10 and float(inv.residual) <= 1e-10
    assert 3 * int(lob.n_solves) <= int(inv.n_solves), (int(lob.n_solves), int(inv.n_solves))


def test_smallest_eigenpair_convergence_policy():
    pattern, qv, _ = quaternion_matrix(30, seed=12, connection=True)
    mass = np.ones(30)
    with pytest.raises(la.ConvergenceError, match="raise max_iter or loosen tol"):
        la.smallest_eigenpair(pattern, qv, mass, max_iter=2)
    with pytest.warns(la.ConvergenceWarning):
        lam, _, info = la.smallest_eigenpair(pattern, qv, mass, max_iter=2, on_fail="warn")
    assert int(info.iterations) == 2 and float(info.residual) > 1e-10 and np.all(np.isfinite(lam))
    # the backward PCG follows the same policy
    f = lambda q: jnp.sum(la.smallest_eigenpair(pattern, q, mass, adjoint_max_iter=1)[0] ** 4)  # noqa: E731
    with pytest.raises(la.ConvergenceError, match="raise adjoint_max_iter"):
        jax.grad(f)(qv)
    with pytest.raises(la.FactorizationError, match="non-finite"):
        la.quaternion_solve(pattern, qv, np.full((30, 4), np.nan))


def _invariant_loss(edges, rng):
    """A loss of lam invariant under lam -> lam q (|q| = 1), and of gamma."""
    from qsa_jax.linalg._quaternion import qconj, qmul

    n_edges = len(edges)
    c = jnp.asarray(rng.standard_normal(edges.max() + 1))
    wts = jnp.asarray(rng.standard_normal(n_edges))
    e = rng.standard_normal((n_edges, 4))
    e[:, 0] = 0.0  # pure imaginary edge quaternions
    a, b = edges[:, 0], edges[:, 1]

    def loss(lam, gamma):
        l2 = jnp.sum(lam**2, axis=-1)
        spin = qmul(qmul(qconj(lam[a]), jnp.asarray(e)), lam[b])  # conj(lam_a) e lam_b
        return (
            jnp.sum(c * l2**2)
            + jnp.sum(wts * jnp.sum(lam[a] * lam[b], axis=-1))  # Re(conj(lam_a) lam_b)
            + 3.0 * jnp.sum(spin**2)
            + 0.1 * gamma
        )

    return loss


def _richardson(f, h):
    d = lambda h: (f(h) - f(-h)) / (2 * h)  # noqa: E731
    return (4 * d(h) - d(2 * h)) / 3


def test_smallest_eigenpair_vjp_matches_finite_differences():
    pattern, qv, edges = quaternion_matrix(30, seed=13, connection=True, shift=0.05)
    rng = np.random.default_rng(13)
    mass = rng.random(30) + 0.5
    loss = _invariant_loss(edges, rng)
    directions = [
        (hermitian_direction(pattern, len(edges), rng), np.zeros(30)),
        (np.zeros_like(qv), rng.standard_normal(30)),
        (rng.standard_normal(qv.shape), np.zeros(30)),  # raw: acts through the Hermitian part
    ]

    def f(q, m):
        lam, gamma, _ = la.smallest_eigenpair(pattern, q, m, tol=1e-13)
        return loss(lam, gamma)

    la.reset_counters()
    gq, gm = jax.grad(f, argnums=(0, 1))(qv, mass)
    c = la.counters()
    assert c["factorizations"] == 1 and c["cache_hits"] >= 1  # backward reused the forward factor
    assert 3 <= c["adjoint_iterations"] <= 40
    for dq, dm in directions:
        fd = _richardson(lambda t: float(f(qv + t * dq, mass + t * dm)), 1e-4)
        ad = float(jnp.sum(gq * dq) + jnp.sum(gm * dm))
        assert abs(ad - fd) <= 1e-6 * abs(fd), (ad, fd)


def test_eigenvalue_gradient_matches_perturbation_theory():
    pattern, qv, edges = quaternion_matrix(25, seed=14, connection=True, shift=0.05)
    rng = np.random.default_rng(14)
    mass = rng.random(25) + 0.5
    dq, dm = hermitian_direction(pattern, len(edges), rng), rng.standard_normal(25)
    gq, gm = jax.grad(lambda q, m: la.smallest_eigenpair(pattern, q, m)[1], argnums=(0, 1))(qv, mass)
    ev, evec = dense_eig(pattern, qv, mass)
    u = evec[:, :1]
    de = pattern.real_form(dq).toarray()
    ref = (u.T @ (de - ev[0] * np.diag(np.repeat(dm, 4))) @ u).item()
    np.testing.assert_allclose(float(jnp.sum(gq * dq) + jnp.sum(gm * dm)), ref, rtol=1e-8)


def test_jax_backend_eigenpair_gradient_matches_cholmod():
    # same problem as test_smallest_eigenpair_matches_dense: the device forward compiles once
    pattern, qv, edges = quaternion_matrix(40, seed=9, connection=True, shift=0.05)
    rng = np.random.default_rng(9)
    mass = rng.random(40) + 0.5
    loss = _invariant_loss(edges, rng)

    def f(q, m, backend):
        lam, gamma, _ = la.smallest_eigenpair(pattern, q, m, backend=backend)
        return loss(lam, gamma)

    ref = jax.grad(f, argnums=(0, 1))(qv, mass, "cholmod")
    got = jax.grad(f, argnums=(0, 1))(qv, mass, "jax")
    for r, g in zip(ref, got):
        np.testing.assert_allclose(g, r, rtol=1e-6, atol=1e-8)


def test_smallest_eigenpair_under_jit_and_warm_start():
    pattern, qv, _ = quaternion_matrix(30, seed=16, connection=True)
    mass = np.random.default_rng(16).random(30) + 0.5
    lam, gamma, info = la.smallest_eigenpair(pattern, qv, mass)
    lam_j, gamma_j, _ = jax.jit(lambda q, m: la.smallest_eigenpair(pattern, q, m))(qv, mass)
    np.testing.assert_allclose(gamma_j, gamma, rtol=1e-12)
    np.testing.assert_allclose(lam_j, lam, atol=1e-8)
    _, gamma_w, info_w = la.smallest_eigenpair(pattern, qv * 1.001, mass, x0=lam)
    assert int(info_w.iterations) < int(info.iterations)
    np.testing.assert_allclose(gamma_w, 1.001 * gamma, rtol=1e-9)


def test_jax_backend_reports_nonconvergence():
    pattern, values, w = laplacian(30, seed=17)
    with pytest.raises(la.ConvergenceError, match="raise JaxPCG"):
        la.laplacian_solve(pattern, values(w), np.ones(30) * np.arange(30), backend=la.JaxPCG(max_iter=2))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        la.laplacian_solve(pattern, values(w), np.arange(30.0), backend=la.JaxPCG(max_iter=2, on_fail="warn"))
    assert any(issubclass(r.category, la.ConvergenceWarning) for r in rec)
