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


def test_analyses_per_pattern_are_bounded_in_steady_state():
    pattern, values, w = laplacian(40, seed=3)
    a = values(w) + jnp.where(jnp.arange(len(values(w))) >= 2 * len(w), 0.5, 0.0)
    b = np.ones(40)
    la.reset_counters()
    for s in range(1, 7):  # six different matrices on one pattern, cache of 4
        la.solve(pattern, a * s, b)
    c = la.counters()
    assert c["factorizations"] == 6 and c["analyses"] == 2  # per_structure=2 live factors, then recycled
    la.clear_cache()
    la.set_cache_size(4, per_structure=1)
    la.reset_counters()
    for s in range(1, 7):
        la.solve(pattern, a * s, b)
    assert la.counters()["analyses"] == 1
    with pytest.raises(ValueError):
        la.set_cache_size(4, per_structure=0)


@pytest.mark.parametrize("kind", ["real", "complex", "realform"])
def test_paired_structure_matches_generic_bit_for_bit(kind):
    from qsa_jax.linalg._pattern import _PairedStructure, _Structure, _block_coords

    pattern, qv, _ = quaternion_matrix(25, seed=4)
    rng = np.random.default_rng(4)
    qv = qv + 0.3 * rng.standard_normal(qv.shape)  # not Hermitian: the Hermitian part is taken
    n = pattern.n_blocks
    if kind == "real":
        p = la.SparsePattern(pattern.rows, pattern.cols, (n, n))
        entries, bs, get = qv[:, 0], 1, p.structure
    elif kind == "complex":
        p, entries, bs, get = pattern, pattern.complex_entries(qv), 2, pattern.complex_structure
    else:
        p, entries, bs, get = pattern, pattern.real_entries(qv), 4, pattern.real_structure
    for lower in (True, False):
        fast = get(lower)
        assert isinstance(fast, _PairedStructure)
        coords = (p.rows, p.cols) if bs == 1 else _block_coords(p.rows, p.cols, bs)
        ref = _Structure(*coords, bs * n, lower, fast.is_complex, "ref")
        diag = rng.random(bs * n)
        assert np.array_equal(fast.indptr, ref.indptr) and np.array_equal(fast.indices, ref.indices)
        for d in (None, diag):
            assert np.array_equal(fast.data(entries, d), ref.data(entries, d))
    # not paired (a missing transposed entry): the generic layout
    assert isinstance(la.SparsePattern([0, 1, 1], [0, 1, 0], (2, 2)).structure(True), _Structure)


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
    check_grads(lambda v, b: la.solve(pattern, v, b, backend=name), (a, b), order=1, modes=["fwd", "rev"])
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
    check_grads(lambda q, b: la.quaternion_solve(pattern, q, b, backend=name), (qv, b), order=1, modes=["fwd", "rev"])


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
    check_grads(
        lambda w, b: la.laplacian_solve(pattern, values(w), b, backend=name), (w, b), order=1, modes=["fwd", "rev"]
    )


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


def test_smallest_eigenpair_runtime_shift():
    # shift = -sigma just below gamma: the same pair (dense reference) in fewer solves, one
    # compilation for every shift under jit, an indefinite shift falls back to the default,
    # and the derivative does not depend on the shift
    pattern, qv, _ = quaternion_matrix(60, seed=4, connection=True, shift=0.05)
    mass = np.random.default_rng(4).random(60) + 0.5
    ev, _ = dense_eig(pattern, qv, mass)
    traces = []

    @jax.jit
    def pair(q, shift):
        traces.append(1)
        lam, gamma, info = la.smallest_eigenpair(pattern, q, mass, shift=shift, warm_start=False)
        return gamma, info.n_solves

    la.reset_counters()
    g_default, n_default = pair(qv, np.float64(np.nan))
    g_near, n_near = pair(qv, -(ev[0] - 1e-3 * (ev[4] - ev[0])))
    assert len(traces) == 1 and la.counters()["shift_fallbacks"] == 0
    for g in (g_default, g_near):
        assert abs(float(g) - ev[0]) <= 1e-9 * ev[0]
    assert int(n_near) <= 4 < int(n_default)
    g_bad, _ = pair(qv, -(ev[0] + 0.5 * (ev[4] - ev[0])))  # E - sigma M indefinite
    assert abs(float(g_bad) - ev[0]) <= 1e-9 * ev[0] and la.counters()["shift_fallbacks"] == 1
    grads = [jax.grad(lambda q, s=s: la.smallest_eigenpair(pattern, q, mass, shift=s)[1])(qv)
             for s in (None, -(ev[0] - 1e-3 * (ev[4] - ev[0])))]
    np.testing.assert_allclose(grads[1], grads[0], rtol=1e-7, atol=1e-10)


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
    _, g1, lob = la.smallest_eigenpair(pattern, qv, mass, method="lobpcg")
    _, g2, inv = la.smallest_eigenpair(pattern, qv, mass, method="inverse")
    _, g3, lan = la.smallest_eigenpair(pattern, qv, mass)  # default on the host: "lanczos"
    for g in (g1, g2, g3):
        assert abs(float(g) - ev[0]) <= 1e-9 * ev[0]
    assert float(lob.residual) <= 1e-10 and float(inv.residual) <= 1e-10 and float(lan.residual) <= 1e-10
    assert 3 * int(lob.n_solves) <= int(inv.n_solves), (int(lob.n_solves), int(inv.n_solves))
    assert int(lan.n_solves) <= int(lob.n_solves), (int(lan.n_solves), int(lob.n_solves))
    with pytest.raises(ValueError, match="lanczos"):
        la.smallest_eigenpair(pattern, qv, mass, method="lanczos", backend="jax")


def test_smallest_eigenpair_convergence_policy():
    pattern, qv, _ = quaternion_matrix(30, seed=12, connection=True)
    mass = np.ones(30)
    with pytest.raises(la.ConvergenceError, match=r"raise max_iter \(max_steps of spin_transform\) or loosen tol"):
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
    gq, gm = jax.jit(jax.grad(f, argnums=(0, 1)))(qv, mass)  # (jit: eager op-by-op dispatch is slow)
    c = la.counters()
    assert c["factorizations"] == 1 and c["cache_hits"] >= 1  # backward reused the forward factor
    assert 3 <= c["adjoint_iterations"] <= 40
    f_jit = jax.jit(f)
    jvp = jax.jit(lambda q, m, dq, dm: jax.jvp(f, (q, m), (dq, dm))[1])
    for dq, dm in directions:
        fd = _richardson(lambda t: float(f_jit(qv + t * dq, mass + t * dm)), 1e-4)
        ad = float(jnp.sum(gq * dq) + jnp.sum(gm * dm))
        assert abs(ad - fd) <= 1e-6 * abs(fd), (ad, fd)
        fwd = float(jvp(qv, mass, dq, dm))  # forward mode: the same derivative
        assert abs(fwd - fd) <= 1e-6 * abs(fd), (fwd, fd)


def test_eigenvalue_gradient_matches_perturbation_theory():
    pattern, qv, edges = quaternion_matrix(25, seed=14, connection=True, shift=0.05)
    rng = np.random.default_rng(14)
    mass = rng.random(25) + 0.5
    dq, dm = hermitian_direction(pattern, len(edges), rng), rng.standard_normal(25)
    gq, gm = jax.jit(jax.grad(lambda q, m: la.smallest_eigenpair(pattern, q, m)[1], argnums=(0, 1)))(qv, mass)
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

    grad = jax.jit(jax.grad(f, argnums=(0, 1)), static_argnums=2)
    ref = grad(qv, mass, "cholmod")
    got = grad(qv, mass, "jax")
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


# --- forward mode, transposition, batching, higher order ---------------------------------------


def _small_problems(seed):
    pattern, values, w = laplacian(25, seed=seed)
    a = values(w) + jnp.where(jnp.arange(pattern.nnz) >= 2 * len(w), 0.3, 0.0)
    rng = np.random.default_rng(seed)
    b = rng.standard_normal((25, 2))
    pq, qv, edges = quaternion_matrix(20, seed=seed, connection=True, shift=0.05)
    mass = rng.random(20) + 0.5
    return pattern, values, w, a, b, pq, qv, edges, mass


def test_linearize_transpose_matches_vjp():
    pattern, values, w, a, b, pq, qv, _, mass = _small_problems(18)
    rng = np.random.default_rng(18)
    cases = [
        ("solve", lambda v, b: la.solve(pattern, v, b), (a, b)),
        ("eigen", lambda q, m: la.smallest_eigenpair(pq, q, m)[:2], (qv, mass)),
    ]
    for name, f, args in cases:
        y, lin = jax.linearize(f, *args)
        ct = jax.tree_util.tree_map(lambda t: jnp.asarray(rng.standard_normal(t.shape)), y)
        la.reset_counters()
        got = jax.jit(jax.linear_transpose(lin, *args))(ct)  # (jit: faster than eager dispatch)
        if name == "solve":
            assert la.counters()["solves"] == 1  # the transpose is one solve with the cached factor
        else:
            assert la.counters()["factorizations"] == 0  # one projected PCG with the forward factor
        ref = jax.vjp(f, *args)[1](ct)
        for g, r in zip(got, ref):
            np.testing.assert_allclose(g, r, rtol=1e-9, atol=1e-12, err_msg=name)


def test_vmap_over_derivatives():
    pattern, values, w, a, b, pq, qv, edges, mass = _small_problems(19)
    f = lambda v, b: la.solve(pattern, v, b)  # noqa: E731
    la.reset_counters()
    jf = jax.jit(jax.jacfwd(f, argnums=1))(a, b)
    c = la.counters()
    assert c["solves"] == 1 and c["solve_columns"] == b.size * b.shape[1]  # all tangents in one solve
    np.testing.assert_allclose(jf, jax.jacrev(f, argnums=1)(a, b), atol=1e-12)
    # vmap(grad) and grad(vmap) of eigenpair losses
    wts = jnp.asarray(np.random.default_rng(19).standard_normal(20))

    def g(q, m, c):
        lam, gamma, _ = la.smallest_eigenpair(pq, q, m)
        return c * (jnp.sum(wts * jnp.sum(lam**2, axis=-1) ** 2) + 0.1 * gamma)  # invariant under lam -> lam q

    cs = jnp.array([1.0, -2.0])
    batched = jax.jit(jax.vmap(jax.grad(g), in_axes=(None, None, 0)))(qv, mass, cs)
    single = jax.jit(jax.grad(g))(qv, mass, 1.0)
    np.testing.assert_allclose(batched, cs[:, None, None] * single[None], rtol=1e-8, atol=1e-12)
    scales = jnp.array([1.0, 1.5])
    gv = jax.jit(jax.grad(lambda m: jnp.sum(jax.vmap(lambda s: la.smallest_eigenpair(pq, s * qv, m)[1])(scales))))(mass)
    grad_s = jax.jit(jax.grad(lambda m, s: la.smallest_eigenpair(pq, s * qv, m)[1]))
    ref = grad_s(mass, 1.0) + grad_s(mass, 1.5)
    np.testing.assert_allclose(gv, ref, rtol=1e-8, atol=1e-12)


def test_second_derivatives():
    pattern, values, w, a, b, pq, qv, _, mass = _small_problems(20)
    rng = np.random.default_rng(20)
    da, db = rng.standard_normal(a.shape), rng.standard_normal(25)
    # Hessian-vector products (forward over reverse) against differences of gradients
    for fun, x, dx in [
        (lambda v: jnp.sum(la.solve(pattern, v, b[:, 0]) ** 3), a, da),
        (lambda u: jnp.sum(la.laplacian_solve(pattern, values(w), u) ** 3), b[:, 0], db),
        (lambda m: la.smallest_eigenpair(pq, qv, m, tol=1e-13)[1], mass, rng.standard_normal(20)),
    ]:
        grad = jax.jit(jax.grad(fun))
        hv = jax.jit(lambda x, dx: jax.jvp(jax.grad(fun), (x,), (dx,))[1])(x, dx)
        fd = (grad(x + 1e-5 * dx) - grad(x - 1e-5 * dx)) / 2e-5
        np.testing.assert_allclose(hv, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())
    # d2 lam would need the derivative of the eigen pseudo-inverse: not implemented, and says so
    with pytest.raises(NotImplementedError, match="second and higher order"):
        jax.jvp(jax.grad(lambda m: jnp.sum(la.smallest_eigenpair(pq, qv, m)[0] ** 4)), (mass,), (mass,))


def test_tangent_maps_tolerate_zero_filled_placeholders():
    # optimistix's Gauss-Newton family zero-fills a linearisation for its initial state and
    # evaluates it (the result is discarded): the tangent maps must not raise on it
    from qsa_jax.linalg._eigen import _PseudoInverse, _EigenProblem
    from qsa_jax.linalg._linear import apply_symmetric
    from qsa_jax.linalg._solve import _SolveOp, _SolveProblem

    pattern, values, w, a, b, pq, qv, _, mass = _small_problems(21)
    op = _SolveOp(_SolveProblem(pattern, la.get_backend(), "real"))
    t = jnp.ones((25, 1))
    assert not np.any(jax.jit(lambda v, t: apply_symmetric(op, (v,), t))(jnp.zeros(pattern.nnz), t))
    problem = _EigenProblem(pq, la.get_backend(), 1e-10, 200, 1, "lanczos", "raise", False, 1e-10, 500)
    res = (jnp.zeros_like(qv), jnp.zeros(20), jnp.asarray(jnp.nan), jnp.zeros((20, 4)), jnp.zeros(()))
    assert not np.any(jax.jit(lambda r, t: apply_symmetric(_PseudoInverse(problem), r, t))(res, jnp.ones((20, 4))))
    with pytest.raises(la.FactorizationError):  # the primal still raises
        la.solve(pattern, jnp.zeros(pattern.nnz), np.ones(25))


def test_optimistix_levenberg_marquardt_matrix_free_through_eigenpair():
    # jac="fwd" (the default): jax.linearize, and lineax's Normal(CG) transposes the linearisation
    import lineax as lx
    import optimistix as optx

    n = 24
    pattern, qv, _ = quaternion_matrix(n, seed=21, connection=True, shift=0.05)
    rng = np.random.default_rng(21)
    mass = rng.random(n) + 0.5
    phi = jnp.asarray(rng.random((2, n)))
    diag = np.flatnonzero(pattern.rows == pattern.cols)

    def residual(theta, target):
        q = jnp.asarray(qv).at[diag, 0].add((jnp.exp(theta) @ phi)[pattern.rows[diag]])
        lam, _, _ = la.smallest_eigenpair(pattern, q, mass)
        return jnp.sum(lam**2, axis=-1) * jnp.sqrt(mass.sum()) - target  # |lam_i|^2: gauge invariant

    theta_true = jnp.array([0.3, -0.5])
    target = residual(theta_true, 0.0)
    # (tolerances above the eigensolver's noise: with the automatic warm start, evaluations
    # depend on the history at the tol = 1e-10 level, and LM never accepts a step below it)
    solver = optx.LevenbergMarquardt(
        rtol=1e-6, atol=1e-8, linear_solver=lx.Normal(lx.CG(rtol=1e-10, atol=1e-12, max_steps=200))
    )
    la.reset_counters()
    sol = optx.least_squares(residual, solver, jnp.zeros(2), args=target, max_steps=50)
    np.testing.assert_allclose(sol.value, theta_true, atol=1e-6)
    assert la.counters()["adjoint_iterations"] > 0  # the tangent maps ran (matrix-free)


# --- eigensolver performance features ----------------------------------------------------------


def test_lanczos_warm_start_stale_factor_and_result_cache():
    pattern, qv, edges = quaternion_matrix(80, seed=22, connection=True, shift=0.05)
    rng = np.random.default_rng(22)
    mass = rng.random(80) + 0.5
    la.reset_counters()
    lam0, g0, info0 = la.smallest_eigenpair(pattern, qv, mass)
    c = la.counters()
    assert c["warm_starts"] == 0 and c["factorizations"] == 1
    # an identical call is answered from the result cache
    lam1, g1, info1 = la.smallest_eigenpair(pattern, qv, mass)
    c = la.counters()
    assert c["eigen_cache_hits"] == 1 and c["factorizations"] == 1 and c["solves"] == int(info0.n_solves)
    assert np.array_equal(lam1, lam0) and float(g1) == float(g0)
    # nearby values: warm start from the last eigenvector, preconditioned by the cached factor
    d = hermitian_direction(pattern, len(edges), rng)
    q2 = qv + 2e-4 * np.linalg.norm(qv) / np.linalg.norm(d) * d
    la.reset_counters()
    lam2, g2, info2 = la.smallest_eigenpair(pattern, q2, mass)
    c = la.counters()
    assert c["warm_starts"] == 1 and c["factorizations"] == 0
    assert int(info2.iterations) < int(info0.iterations) and float(info2.residual) <= 1e-10
    ev = dense_eig(pattern, q2, mass)[0]
    assert abs(float(g2) - ev[0]) <= 1e-9 * ev[0]
    # its gradient reuses the factor the forward pass used
    loss = _invariant_loss(edges, rng)
    f = lambda q: loss(*la.smallest_eigenpair(pattern, q, mass)[:2])  # noqa: E731
    la.reset_counters()
    grad = jax.jit(jax.grad(f))
    g_warm = grad(q2)
    assert la.counters()["factorizations"] == 0
    la.clear_cache()
    g_cold = grad(q2)
    np.testing.assert_allclose(g_warm, g_cold, rtol=1e-6, atol=1e-9)
    # far values: a cold start
    la.reset_counters()
    la.smallest_eigenpair(pattern, 1.1 * q2, mass)
    assert la.counters()["warm_starts"] == 0 and la.counters()["factorizations"] == 1


def test_set_blas_threads():
    la.set_blas_threads(None)
    pattern, qv, _ = quaternion_matrix(20, seed=23, connection=True)
    _, g, _ = la.smallest_eigenpair(pattern, qv, np.ones(20))
    la.set_blas_threads(1)
    la.clear_cache()
    _, g1, _ = la.smallest_eigenpair(pattern, qv, np.ones(20))
    np.testing.assert_allclose(g1, g, rtol=1e-12)
    with pytest.raises(ValueError):
        la.set_blas_threads(0)
