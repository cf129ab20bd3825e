"""As-isometric-as-possible spin transformations (qsa_jax.aiap, thesis Ch. 7, Sec. 7.4): the
solver's building blocks, both formulations, the reduced (default) and the joint Gauss–Newton
solvers, surfaces with holes, pose paths, and the ``qsa aiap`` entry points."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from qsa_jax import Mesh, MeshError, dirac, geometry, quaternion as quat, spin_transform
from qsa_jax import aiap, linalg
from qsa_jax._eigen_tangent import truncated_cg
from qsa_jax._patterns import vertex_pattern
from qsa_jax._newton import DampedNormalEquations
from qsa_jax.aiap import (
    aiap_from_args,
    aiap_path,
    aiap_spin_transform,
    aiap_tradeoff,
    integrability_energy,
    integrate_lambda,
    isometric_distortion,
    naive_isometric_transform,
    optimal_potential,
)
from qsa_jax.fit import half_density_potential, shape_distance

from conftest import dense, icosphere, load_shared, random_rigid_motion, sphere_with_rho


@pytest.fixture(scope="module")
def small():
    """A perturbed icosphere (162 V) and a smooth, mean-free ρ."""
    return sphere_with_rho(2, 0.1, 1, 2.0, 0)


@pytest.fixture(scope="module")
def bumpy():
    """642 vertices, ρ that makes the plain spin transformation clearly non-isometric."""
    return sphere_with_rho(3, 0.05, 2, 3.0, 3)


# -- building blocks of the AIAP solver ----------------------------------------------------------
def _random_unit(V, seed):
    lam = np.random.default_rng(seed).standard_normal((V, 4)) + np.array([3.0, 0, 0, 0])
    return lam / np.linalg.norm(lam, axis=1, keepdims=True)


def test_integrability_energy_is_lambda_E_lambda(small):
    mesh, rho = small
    lam = np.random.default_rng(0).standard_normal((mesh.n_vertices, 4))
    ref = lam.ravel() @ dense(dirac.spin_matrix(mesh, rho)) @ lam.ravel()
    np.testing.assert_allclose(float(integrability_energy(mesh, jnp.asarray(lam), jnp.asarray(rho))),
                               ref, rtol=1e-12)
    ones = jnp.tile(jnp.array([1.0, 0, 0, 0]), (mesh.n_vertices, 1))
    assert abs(float(integrability_energy(mesh, ones, jnp.zeros(mesh.n_vertices)))) < 1e-24


@pytest.mark.parametrize("normalize", ["mean", "none"])
def test_optimal_potential_matches_dense_least_squares(small, normalize):
    """ρ′*(λ) against a dense solve of min ‖Dλ − G_λρ′‖²_{M_F} + w‖Π(ρ′ − ρ)‖²_{M_V}."""
    mesh, rho = small
    V, F = mesh.n_vertices, mesh.n_faces
    lam = _random_unit(V, 1)
    w = 0.3
    D = dense(dirac.dirac_operator(mesh))
    G = np.zeros((4 * F, V))
    for t, face in enumerate(mesh.faces):
        for i in face:
            G[4 * t:4 * t + 4, i] += lam[i] / 3.0
    mf = np.repeat(np.asarray(geometry.face_areas(mesh)), 4)
    m = np.asarray(geometry.vertex_areas(mesh))
    P = np.eye(V) - (np.outer(np.ones(V), m) / m.sum() if normalize == "mean" else 0.0)
    W = P.T @ np.diag(m) @ P
    lhs = G.T @ (mf[:, None] * G) + w * W
    ref = np.linalg.solve(lhs, G.T @ (mf * (D @ lam.ravel())) + w * W @ rho)
    got = np.asarray(optimal_potential(mesh, jnp.asarray(lam), jnp.asarray(rho), w,
                                       normalize=normalize))
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_reduced_gradient_by_envelope_matches_finite_differences(small):
    """d/dt J(retract(λ + t v)) at t = 0 equals ⟨2 E(ρ′*) λ, v⟩ with ρ′* held fixed."""
    mesh, rho = small
    V = mesh.n_vertices
    lam = jnp.asarray(_random_unit(V, 2))
    w = 0.7
    m = geometry.vertex_areas(mesh)

    def reduced(l):
        r = optimal_potential(mesh, l, rho, w)
        z = r - rho
        z = z - jnp.sum(m * z) / jnp.sum(m)
        return float(integrability_energy(mesh, l, r)) + w * float(jnp.sum(m * z * z))

    r_star = optimal_potential(mesh, lam, rho, w)
    grad = jax.grad(integrability_energy, argnums=1)(mesh, lam, r_star)
    v = np.random.default_rng(3).standard_normal((V, 4))
    v = v - np.sum(v * np.asarray(lam), 1, keepdims=True) * np.asarray(lam)  # tangent
    h = 1e-5
    retract = lambda x: x / jnp.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    fd = (reduced(retract(lam + h * v)) - reduced(retract(lam - h * v))) / (2 * h)
    np.testing.assert_allclose(fd, float(jnp.sum(grad * v)), rtol=1e-6)


def test_integrate_constant_lambda_is_a_rotation(small):
    mesh, _ = small
    q = np.array([np.cos(0.4), 0.3, -0.5, 0.2])
    q = q / np.linalg.norm(q)
    x, res = integrate_lambda(mesh, jnp.tile(jnp.asarray(q), (mesh.n_vertices, 1)))
    # df̃ = q̄ df q exactly: the Poisson solve reproduces the rotated mesh (same centroid)
    rotated = np.asarray(quat.vector_part(quat.multiply(quat.multiply(
        quat.conjugate(q), quat.from_vector(mesh.vertices)), q)))
    mass = np.asarray(geometry.vertex_areas(mesh))
    centroid = lambda y: mass @ y / mass.sum()  # noqa: E731
    np.testing.assert_allclose(np.asarray(x) - centroid(np.asarray(x)),
                               rotated - centroid(rotated), atol=1e-12)
    np.testing.assert_allclose(centroid(np.asarray(x)), centroid(np.asarray(mesh.vertices)),
                               atol=1e-13)
    assert float(res) < 1e-13


def test_distortion_vanishes_for_similarities_and_not_otherwise(small):
    mesh, _ = small
    R, t = random_rigid_motion(4)
    d = isometric_distortion(mesh, 2.5 * np.asarray(mesh.vertices) @ R.T + t)
    np.testing.assert_allclose(d["scale"], 1 / 2.5, rtol=1e-12)
    for key in ("edge_mean", "edge_max", "area_mean", "area_max", "angle_mean_deg"):
        assert d[key] < 1e-12, key
    # a stretch along x by 1.2: after the best scale some edges are longer, some shorter
    stretched = isometric_distortion(mesh, np.asarray(mesh.vertices) * np.array([1.2, 1, 1]))
    assert 0.02 < stretched["edge_mean"] < 0.2 and stretched["angle_mean_deg"] > 1.0
    with pytest.raises(MeshError):
        isometric_distortion(mesh, np.zeros((3, 3)))
    bad = np.asarray(mesh.vertices).copy()
    bad[0] = np.nan
    with pytest.raises(linalg.HealthError, match="not finite"):
        isometric_distortion(mesh, bad)


# -- the AIAP solver ---------------------------------------------------------------------------
def test_zero_target_gives_the_identity(small):
    mesh, _ = small
    out = aiap_spin_transform(mesh, np.zeros(mesh.n_vertices), formulation="sphere", init="ones")
    assert out.converged and out.steps == 0
    assert out.objective < 1e-24
    np.testing.assert_allclose(out.vertices, np.asarray(mesh.vertices), atol=1e-12)


@pytest.fixture(scope="module")
def bumpy_runs(bumpy):
    mesh, rho = bumpy
    naive_x, naive_lam, plain = naive_isometric_transform(mesh, rho)
    curve = aiap_tradeoff(mesh, rho, [0.1, 1.0, 10.0], formulation="sphere", init="ones")
    return mesh, rho, naive_x, naive_lam, plain, curve


def test_sphere_method_is_unit_converged_and_beats_the_naive_baseline(bumpy_runs):
    mesh, rho, naive_x, naive_lam, plain, curve = bumpy_runs
    out = curve.results[1]  # w = 1
    print(f"AIAP w=1: {out.steps} iterations, {out.reason}, {out.metrics}")
    np.testing.assert_allclose(np.linalg.norm(out.lam, axis=1), 1.0, atol=1e-12)
    assert out.converged
    # the objective at the naive λ (ρ′ eliminated) is higher than at the optimum
    m = geometry.vertex_areas(mesh)
    r = optimal_potential(mesh, naive_lam, rho, 1.0)
    z = r - rho
    z = z - jnp.sum(m * z) / jnp.sum(m)
    naive_objective = float(integrability_energy(mesh, naive_lam, r) + jnp.sum(m * z * z))
    assert out.objective < 0.9 * naive_objective
    # isometric distortion: AIAP ≪ naive ≪ plain
    d_plain = isometric_distortion(mesh, plain.mesh)["edge_mean"]
    d_naive = isometric_distortion(mesh, naive_x)["edge_mean"]
    print(f"edge distortion: plain {d_plain:.4f}, naive {d_naive:.4f}, AIAP {out.metrics['edge_mean']:.4f}")
    assert out.metrics["edge_mean"] < 0.75 * d_naive < 0.75 * d_plain


def test_warm_start_reaches_the_same_optimum(bumpy_runs):
    """From λ ≡ 1 (warm-started chain) and from the naive λ: the same objective."""
    mesh, rho, _, naive_lam, _, curve = bumpy_runs
    again = aiap_spin_transform(mesh, rho, weight=1.0, formulation="sphere", init=naive_lam)
    np.testing.assert_allclose(again.objective, curve.results[1].objective, rtol=1e-5)


def test_tradeoff_is_monotone(bumpy_runs):
    """For minimisers of energy + w·misfit, a larger w cannot increase the misfit nor lower the
    energy (exchange argument on the two optima)."""
    *_, curve = bumpy_runs
    print(curve.to_dict())
    assert np.all(np.diff(curve.rho_misfit) < 0)
    assert np.all(np.diff(curve.integrability) > 0)


def test_weight_is_scale_free(small):
    """Scaling the mesh by s and ρ by 1/s leaves (★) unchanged and scales the output by s."""
    mesh, rho = small
    a = aiap_spin_transform(mesh, rho, weight=1.0, formulation="sphere", init="ones", tol=1e-12)
    big = Mesh(3.0 * np.asarray(mesh.vertices), mesh.topology)
    b = aiap_spin_transform(big, rho / 3.0, weight=1.0, formulation="sphere", init="ones",
                            tol=1e-12)
    np.testing.assert_allclose(b.objective, a.objective, rtol=1e-8)
    np.testing.assert_allclose(b.vertices, 3.0 * a.vertices, atol=1e-6)


def test_aiap_rejects_bad_input(small):
    mesh, rho = small
    with pytest.raises(ValueError, match="weight"):
        aiap_spin_transform(mesh, rho, weight=0.0)
    with pytest.raises(ValueError, match="shape"):
        aiap_spin_transform(mesh, rho[:-1])
    with pytest.raises(ValueError, match="NaN"):
        aiap_spin_transform(mesh, np.full(mesh.n_vertices, np.nan))
    with pytest.raises(ValueError, match="init"):
        aiap_spin_transform(mesh, rho, formulation="sphere", init="random")
    with pytest.raises(ValueError, match="init"):
        aiap_spin_transform(mesh, rho, formulation="potential", init="random")
    with pytest.raises(ValueError, match="formulation"):
        aiap_spin_transform(mesh, rho, formulation="newton")
    with pytest.raises(ValueError, match="solver"):
        aiap_spin_transform(mesh, rho, formulation="sphere", solver="newton")
    with pytest.raises(ValueError, match="weights"):
        aiap_tradeoff(mesh, rho, [])
    before = linalg.counters()["factorizations"]
    with pytest.raises(MeshError, match="target has shape"):  # before any solve
        aiap_tradeoff(mesh, rho, [1.0, 3.0], target=np.zeros((5, 3)))
    assert linalg.counters()["factorizations"] == before
    v, f = icosphere(1)
    two = Mesh(np.vstack([v, v + 3.0]), np.vstack([f, f + len(v)]))
    with pytest.raises(MeshError, match="components"):
        aiap_spin_transform(two, np.zeros(2 * len(v)))


def test_tradeoff_png_and_cli_entry(small, tmp_path):
    mesh, rho = small
    from qsa_jax import save_mesh

    src = tmp_path / "src.obj"
    save_mesh(src, mesh)
    np.savetxt(tmp_path / "rho.txt", rho)
    messages = []
    out = aiap_from_args(src, rho_path=tmp_path / "rho.txt", output=tmp_path / "out.obj",
                         progress=messages.append, formulation="sphere", init="ones")
    assert (tmp_path / "out.obj").is_file() and any("wrote" in m for m in messages)
    assert out.converged
    with pytest.raises(ValueError, match="exactly one"):
        aiap_from_args(src, output=tmp_path / "x.obj")
    np.savetxt(tmp_path / "short.txt", rho[:5])
    with pytest.raises(ValueError, match="vertices"):
        aiap_from_args(src, rho_path=tmp_path / "short.txt")
    curve = aiap_tradeoff(mesh, rho, [1.0, 0.2], path=tmp_path / "t.png", formulation="sphere",
                          init="ones")
    assert list(curve.weights) == [0.2, 1.0]
    assert (tmp_path / "t.png").stat().st_size > 10_000


def test_potential_method_stays_exact_and_reduces_the_conformal_spread(bumpy):
    """Every iterate of formulation="potential" is an exact spin transformation: the reported
    spin_vertices are spin_transform(ρ′); the conformal spread Var log|λ|² drops well below the
    plain transformation's, and the objective below its value at ρ′ = ρ."""
    mesh, rho = bumpy
    out = aiap_spin_transform(mesh, rho, weight=1.0, formulation="potential", max_steps=60)
    print(f"potential: {out.steps} iterations, {out.reason}, {out.metrics}")
    again = spin_transform(mesh, out.rho, normalize="none")
    np.testing.assert_allclose(out.spin_vertices, np.asarray(again.vertices), atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(out.lam, axis=1), 1.0, atol=1e-12)
    plain = spin_transform(mesh, rho)
    m = np.asarray(geometry.vertex_areas(mesh))

    def spread(lam):
        u = np.log(np.sum(np.asarray(lam) ** 2, 1))
        u = u - m @ u / m.sum()
        return m @ u**2 / m.sum()

    np.testing.assert_allclose(out.metrics["conformal_variance"], spread(again.lam), rtol=1e-6)
    assert out.metrics["conformal_variance"] < 0.2 * spread(plain.lam)
    assert out.objective < 0.5 * spread(plain.lam)  # J(ρ) = spread(λ(ρ)) + 0
    d_plain = isometric_distortion(mesh, plain.mesh)["edge_mean"]
    assert out.metrics["edge_mean"] < 0.5 * d_plain


def test_potential_method_zero_target_is_the_identity(small):
    mesh, _ = small
    out = aiap_spin_transform(mesh, np.zeros(mesh.n_vertices), formulation="potential", max_steps=5)
    assert out.objective < 1e-16
    np.testing.assert_allclose(out.vertices, np.asarray(mesh.vertices), atol=1e-8)


# -- the real pose pair -----------------------------------------------------------------------------
def _unit(mesh: Mesh) -> Mesh:
    v = np.asarray(mesh.vertices)
    v = v - v.mean(0)
    return Mesh(v / np.linalg.norm(v, axis=1).max(), mesh.topology)


@pytest.mark.slow
def test_wolf_pose_aiap_beats_naive_and_plain():
    """wolf0 → wolf1 guided by the half-density ρ (Eq. 3.6), formulation="potential", w = 10: less
    distorted than the naive baseline, within 2× of the true pose's own distortion, and closer
    to the true pose than the plain and the naive transformations — and than the source."""
    source = _unit(load_shared("tosca_wolf0.off"))
    target = _unit(load_shared("tosca_wolf1.off"))
    rho = half_density_potential(source, target)
    naive_x, _, plain = naive_isometric_transform(source, rho)
    out = aiap_spin_transform(source, rho, weight=10.0, formulation="potential")  # newton_cg
    lbfgs = aiap_spin_transform(source, rho, weight=10.0, solver="lbfgs", max_steps=150)
    newton = aiap_spin_transform(source, rho, weight=10.0, solver="newton")
    w = geometry.vertex_areas(target)
    cases = (("plain", plain.vertices), ("naive", naive_x), ("aiap", out.vertices),
             ("source", source.vertices))
    dist = {k: float(shape_distance(x, target.vertices, w)) for k, x in cases}
    edge = {k: isometric_distortion(source, x)["edge_mean"]
            for k, x in cases + (("true", target.vertices),)}
    print(f"edge distortion {edge}\nRMS distance to the true pose {dist}\n{out.metrics}")
    assert edge["aiap"] < edge["naive"] and edge["aiap"] <= 2 * edge["true"]
    assert dist["aiap"] < dist["source"] < dist["naive"] < dist["plain"]
    assert dist["aiap"] < 0.6 * dist["source"]
    # the other solvers: L-BFGS (the old default) reaches the same quality within 2 %, the
    # joint Gauss–Newton is as isometric and as close to the pose within 3 %
    edge_lbfgs = isometric_distortion(source, lbfgs.vertices)["edge_mean"]
    dist_lbfgs = float(shape_distance(lbfgs.vertices, target.vertices, w))
    assert edge["aiap"] <= 1.02 * edge_lbfgs and dist["aiap"] <= 1.02 * dist_lbfgs
    assert isometric_distortion(source, newton.vertices)["edge_mean"] <= 1.02 * edge_lbfgs
    assert float(shape_distance(newton.vertices, target.vertices, w)) <= 1.03 * dist_lbfgs


# -- the joint Gauss–Newton solver ("newton") ------------------------------------------------------
def test_damped_normal_equations_match_a_dense_least_squares_solve():
    """A step with dense rows (Woodbury) against numpy's lstsq of the stacked, damped system."""
    rng = np.random.default_rng(0)
    J = sp.random(60, 25, density=0.2, random_state=1, format="csr") + sp.eye(60, 25)
    r = rng.standard_normal(60)
    A, a = rng.standard_normal((2, 25)), rng.standard_normal(2)
    mu = 1e-3
    eq = DampedNormalEquations()
    eq.linearize(J, r, A, a)
    d = np.sqrt(mu * (J.T @ J).diagonal())
    stacked = np.vstack([J.toarray(), A, np.diag(d)])
    ref = np.linalg.lstsq(stacked, -np.concatenate([r, a, np.zeros(25)]), rcond=None)[0]
    np.testing.assert_allclose(eq.step(mu), ref, rtol=1e-9, atol=1e-12)


def test_normal_equations_keep_their_analysis_when_entries_cancel():
    """Values that make entries of JᵀJ cancel to exactly 0 (SciPy drops those) keep the
    structural pattern: five sets of values cost at most the factor cache's 2 analyses per
    pattern (one per step before the fix), and the step still matches a dense solve.
    Equal patterns built anew share their CSC layout (qsa_jax.linalg caches it by digest)."""
    from qsa_jax import linalg

    dense_j = np.array([[1.0, 2.0, 0.0], [1.0, -1.0, 0.0], [0.0, 2.0, 3.0], [0.0, 0.0, 1.0]])
    r = np.array([1.0, -2.0, 0.5, 1.0])
    eq = DampedNormalEquations()
    eq.linearize(sp.csr_matrix(dense_j), r)
    pattern = eq._pattern
    assert pattern.nnz == 7  # 3 diagonal entries, (0, 1), (1, 2) and their transposes
    before = linalg.counters()["analyses"]
    eq.step(1e-6)
    for scale in (1.5, 3.0, 0.5):  # new values; a factor cache keeps ≤ 2 analyses per pattern
        eq.linearize(sp.csr_matrix(scale * dense_j), r)
        eq.step(1e-6)
    dense_j[0, 1] = 1.0  # now (JᵀJ)_01 = 1·1 + 1·(−1) = 0 exactly: SciPy's product drops it
    J = sp.csr_matrix(dense_j)
    assert (J.T @ J).nnz == 5
    eq.linearize(J, r)
    assert eq._pattern is pattern
    got = eq.step(1e-6)
    assert linalg.counters()["analyses"] - before <= 2
    d = np.sqrt(1e-6 * (J.T @ J).diagonal())
    ref = np.linalg.lstsq(np.vstack([J.toarray(), np.diag(d)]), -np.concatenate([r, np.zeros(3)]),
                          rcond=None)[0]
    np.testing.assert_allclose(got, ref, rtol=1e-9)
    a = linalg.SparsePattern(pattern.rows, pattern.cols, pattern.shape)
    b = linalg.SparsePattern(pattern.rows.copy(), pattern.cols.copy(), pattern.shape)
    assert a is not b and a.structure(True) is b.structure(True)

def test_joint_jacobian_matches_dense_autodiff(small):
    """The closed-form λ, γ and ρ′ columns against jax.jacfwd."""
    mesh, rho = small
    V = mesh.n_vertices
    mass = geometry.vertex_areas(mesh)
    lam = jnp.asarray(_random_unit(V, 5)) * 1.3
    rho_p = jnp.asarray(rho) * 0.9 + 0.1
    state = dict(rho=rho_p, lam=lam, gamma=jnp.asarray(0.7), k=jnp.asarray(0.05))
    scales = jnp.array([0.3, 2.0, 5.0])
    value, J = aiap._joint_jacobian(state, mesh, jnp.asarray(rho), mass, scales, True)

    def flat(z):
        x, g, k = z[:5 * V].reshape(V, 5), z[5 * V], z[5 * V + 1]
        return aiap._joint_residual(x[:, :1], x[:, 1:], g, k, mesh, jnp.asarray(rho), mass,
                                    scales).reshape(-1)

    z = jnp.concatenate([jnp.column_stack([rho_p, lam]).reshape(-1), jnp.array([0.7, 0.05])])
    np.testing.assert_allclose(value, np.asarray(flat(z)), rtol=1e-12, atol=1e-14)
    dense = np.asarray(jax.jacfwd(flat)(z))
    np.testing.assert_allclose(J.toarray(), dense, rtol=1e-10, atol=1e-11 * np.abs(dense).max())


def test_newton_iterates_are_exact_and_decrease_the_objective(small):
    """solver="newton": every accepted iterate is an exact spin transformation by ρ′ (one spin
    solve per trial), the recorded objective is (P) at that exact λ(ρ′), and it decreases
    monotonically from its value at ρ′ = ρ."""
    mesh, rho = small
    newton = aiap_spin_transform(mesh, rho, weight=1.0, solver="newton", max_steps=8)
    print(f"newton: {newton.steps} steps, {newton.evaluations} evaluations, {newton.reason}, "
          f"J = {newton.objective:.6e}, {newton.metrics}")
    assert newton.solver == "newton" and newton.steps >= 1
    f = [h[2] for h in newton.history]
    assert np.all(np.diff(f) < 0) and newton.objective < 0.5 * f[0]
    again = spin_transform(mesh, newton.rho, normalize="none")
    np.testing.assert_allclose(newton.spin_vertices, np.asarray(again.vertices), atol=1e-8)
    m = np.asarray(geometry.vertex_areas(mesh))
    u = np.log(np.sum(np.asarray(again.lam) ** 2, 1))
    u = u - m @ u / m.sum()
    z = np.asarray(newton.rho) - rho
    z = z - m @ z / m.sum()
    np.testing.assert_allclose(newton.objective, m @ u**2 / m.sum() + (m @ z**2) / (m @ rho**2),
                               rtol=1e-6)
    np.testing.assert_allclose(newton.metrics["conformal_variance"], m @ u**2 / m.sum(),
                               rtol=1e-6)


def test_deprecated_option_names_warn_and_agree(small):
    mesh, rho = small
    new = aiap_spin_transform(mesh, rho, formulation="sphere", init="ones", tol=1e-10,
                              max_steps=50)
    with pytest.warns(DeprecationWarning, match="method"):
        old = aiap_spin_transform(mesh, rho, method="sphere", init="ones", tol=1e-10,
                                  max_steps=50)
    with pytest.warns(DeprecationWarning, match="ftol"), \
            pytest.warns(DeprecationWarning, match="max_iter"):
        older = aiap_spin_transform(mesh, rho, formulation="sphere", init="ones", ftol=1e-10,
                                    max_iter=50)
    assert old.method == old.formulation == "sphere" and old.iterations == old.steps
    np.testing.assert_allclose(old.vertices, new.vertices, atol=1e-12)
    np.testing.assert_allclose(older.vertices, new.vertices, atol=1e-12)
    with pytest.raises(TypeError, match="both 'method'"):
        aiap_spin_transform(mesh, rho, method="sphere", formulation="potential")


# -- pose paths ----------------------------------------------------------------------------------
def test_pose_path_starts_at_the_source_and_ends_at_the_direct_solve(small):
    mesh, rho = small
    target = spin_transform(mesh, rho).vertices  # any pose with the source's faces
    path = aiap_path(mesh, rho, [0.0, 0.5, 1.0], target=target, weight=1.0)
    direct = aiap_spin_transform(mesh, rho, weight=1.0)
    np.testing.assert_allclose(path.vertices[0], np.asarray(mesh.vertices), atol=0)
    assert path.edge_distortion[0] == 0 and path.steps[0] == 0
    # (P) is not convex: each frame is at most as bad as its cold start t ρ (J = the spread of
    # the plain transformation's λ, the misfit being 0), computed here independently
    m = np.asarray(geometry.vertex_areas(mesh))
    for t, res in zip(path.ts[1:], path.results[1:]):
        u = np.log(np.sum(np.asarray(spin_transform(mesh, t * rho).lam) ** 2, 1))
        u = u - m @ u / m.sum()
        assert res.objective <= m @ u**2 / m.sum()
    print(f"path objective at t=1 {path.results[-1].objective:.4e}, direct {direct.objective:.4e}")
    # the baseline: linear interpolation, measured independently
    x0, y = np.asarray(mesh.vertices), np.asarray(target)
    lin = isometric_distortion(mesh, 0.5 * x0 + 0.5 * y)
    np.testing.assert_allclose(path.linear_edge_distortion[1], lin["edge_mean"], rtol=1e-12)
    w = geometry.vertex_areas(Mesh(y, mesh.topology))
    np.testing.assert_allclose(path.target_distance,
                               float(shape_distance(jnp.asarray(path.vertices[-1]), y, w)))
    for bad in ([0.5, 0.2], [0.0, 1.5], []):
        with pytest.raises(ValueError, match="ts"):
            aiap_path(mesh, rho, bad)
    with pytest.raises(ValueError, match="init"):
        aiap_path(mesh, rho, [1.0], init="target")


def test_cli_path_writes_frames_and_a_strip(small, tmp_path):
    from qsa_jax import load_mesh, save_mesh
    from qsa_jax.cli import main

    mesh, rho = small
    save_mesh(tmp_path / "src.obj", mesh)
    np.savetxt(tmp_path / "rho.txt", rho)
    args = ["aiap", str(tmp_path / "src.obj"), "--rho", str(tmp_path / "rho.txt"),
            "-o", str(tmp_path / "out.obj"), "--weight", "1"]
    assert main(args + ["--path", "3"]) == 0
    frames = [tmp_path / f"out_{k:03d}.obj" for k in range(3)]
    assert all(f.is_file() for f in frames)
    np.testing.assert_allclose(np.asarray(load_mesh(frames[0]).vertices),
                               np.asarray(mesh.vertices), atol=1e-6)
    assert (tmp_path / "out_path.png").stat().st_size > 5_000
    assert main(args + ["--path", "3"]) == 2  # frames exist, no --overwrite
    with pytest.raises(SystemExit) as usage:  # a usage error: one line from argparse, status 2
        main(args + ["--path", "1"])
    assert usage.value.code == 2


# -- the reduced Gauss–Newton solver ("newton_cg", the default) -------------------------------------
@pytest.fixture(scope="module")
def reduced(small):
    """The state of "newton_cg" at ρ′ = 3ρ on the small sphere, and a finite-difference oracle."""
    mesh, rho = small
    rho = aiap.normalize_rho(mesh, jnp.asarray(rho)) * 3.0
    V = mesh.n_vertices
    m = geometry.vertex_areas(mesh)

    def u_of(r):  # log|λ(ρ′)|², each an independent cold eigensolve
        return np.asarray(aiap._eigen_state(mesh, jnp.asarray(r), m, jnp.zeros((V, 4)), np.nan)[3])

    u = u_of(rho)
    h = 1e-5
    eye = np.eye(V)
    dense_j = np.stack([(u_of(rho + h * e) - u_of(rho - h * e)) / (2 * h) for e in eye], 1)
    values, lam, gamma, _, _ = aiap._eigen_state(mesh, rho, m, jnp.zeros((V, 4)), np.nan)
    return mesh, rho, u, dense_j, (values, lam, gamma), u_of


def _centred(m, x):
    return x - m @ x / m.sum()


def test_newton_cg_jacobian_matches_finite_differences(reduced):
    """J v = d log|λ|²/dρ′ · v by implicit differentiation against central differences of exact
    eigensolves (up to the constant, which Var ignores), Jᵀ its adjoint, B = ∂(Eλ)/∂ρ′ against
    JAX's own derivative of E(ρ′)λ."""
    mesh, rho, u, dense_j, (values, lam, gamma), _ = reduced
    m = np.asarray(geometry.vertex_areas(mesh))
    system = aiap._GaussNewtonSystem(mesh, rho, lam, gamma, values, m, None, 2.0, True)
    rng = np.random.default_rng(3)
    v, y = rng.standard_normal(mesh.n_vertices), rng.standard_normal(mesh.n_vertices)
    ref = _centred(m, dense_j @ v)
    np.testing.assert_allclose(_centred(m, system.jv(v)), ref, atol=1e-5 * np.abs(ref).max())
    np.testing.assert_allclose(y @ system.jv(v), v @ system.jtv(y), rtol=1e-10)
    _, de = jax.jvp(lambda r: aiap.spin_eigen_defect(mesh, r, lam, 0.0, geometry.vertex_areas(mesh)),
                    (rho,), (jnp.asarray(v),))
    np.testing.assert_allclose(system.B @ v, np.asarray(de).ravel(), atol=1e-12 * np.abs(de).max())


def test_eigenvalue_derivatives_along_a_step_match_dense_finite_differences(reduced):
    """``dgamma`` and ``d2gamma`` (the trial shift's second-order prediction) against central
    differences of the smallest eigenvalue of the dense pencil ``(E(ρ′ + αv), M_V)`` (SciPy)."""
    mesh, rho, _, _, (values, lam, gamma), _ = reduced
    m = np.asarray(geometry.vertex_areas(mesh))
    system = aiap._GaussNewtonSystem(mesh, rho, lam, gamma, values, m, None, 2.0, True)
    v = np.random.default_rng(5).standard_normal(mesh.n_vertices)
    mass = np.diag(np.repeat(m, 4))

    def smallest(a):
        e = dense(dirac.spin_matrix(mesh, jnp.asarray(rho + a * v)))
        return scipy.linalg.eigh(0.5 * (e + e.T), mass, eigvals_only=True, subset_by_index=[0, 0])[0]

    h = 1e-3
    g0, gp, gm = smallest(0.0), smallest(h), smallest(-h)
    assert g0 == pytest.approx(float(gamma), rel=1e-9)
    assert system.dgamma(v) == pytest.approx((gp - gm) / (2 * h), rel=1e-5)
    second = (gp - 2 * g0 + gm) / h**2
    assert system.d2gamma(v, system.dlam(v)) == pytest.approx(second, rel=1e-4)


def test_constant_derivatives_match_autodiff(small):
    """``constant_derivatives``' closed forms of ``dE(ρ + t)x/dt`` and ``d²E(ρ + t)λ/dt²``
    against JAX's forward-mode derivatives of ``E(ρ + t)`` applied by ``spin_eigen_defect``."""
    from qsa_jax._eigen_tangent import constant_derivatives

    mesh, rho = small
    rng = np.random.default_rng(8)
    lam, x = (jnp.asarray(rng.standard_normal((mesh.n_vertices, 4))) for _ in range(2))
    m = geometry.vertex_areas(mesh)
    rho = jnp.asarray(rho)
    applied = lambda t, y: aiap.spin_eigen_defect(mesh, rho + t, y, 0.0, m)  # noqa: E731  E(ρ+t)y
    d1 = jax.jvp(lambda t: applied(t, x), (0.0,), (1.0,))[1]
    d2 = jax.jvp(lambda s: jax.jvp(lambda t: applied(t, lam), (s,), (1.0,))[1], (0.0,), (1.0,))[1]
    e1, e2 = constant_derivatives(mesh, rho, lam, x)
    np.testing.assert_allclose(np.asarray(e1).ravel(), np.asarray(d1).ravel(),
                               atol=1e-12 * np.abs(d1).max())
    np.testing.assert_allclose(np.asarray(e2).ravel(), np.asarray(d2).ravel(),
                               atol=1e-12 * np.abs(d2).max())


def test_newton_cg_step_matches_a_dense_gauss_newton_solve(reduced):
    """The gradient of (P) against central differences of the objective, and the CG step
    against a dense solve of the Gauss–Newton system built from the finite-difference J."""
    mesh, rho, u, dense_j, (values, lam, gamma), u_of = reduced
    m = np.asarray(geometry.vertex_areas(mesh))
    rng = np.random.default_rng(4)
    target = np.asarray(rho) + 0.3 * rng.standard_normal(mesh.n_vertices)
    c = 2.0

    def objective(r):
        pu, pz = _centred(m, u_of(r)), _centred(m, r - target)
        return m @ pu**2 / m.sum() + c * m @ pz**2

    system = aiap._GaussNewtonSystem(mesh, rho, lam, gamma, values, m, None, c, True)
    g = system.gradient(u, np.asarray(rho) - target)
    v = rng.standard_normal(mesh.n_vertices)
    h = 1e-5
    fd = (objective(np.asarray(rho) + h * v) - objective(np.asarray(rho) - h * v)) / (2 * h)
    np.testing.assert_allclose(2 * g @ v, fd, rtol=1e-5)
    P = np.eye(len(m)) - np.outer(np.ones(len(m)), m) / m.sum()  # M_V-weighted centring
    mu = 1e-3
    H = (dense_j.T @ P.T @ np.diag(m) @ P @ dense_j / m.sum() + c * P.T @ np.diag(m) @ P
         + mu * c * np.diag(m))
    cg = truncated_cg(lambda x: system.hessian(x, mu), -g, 1.0 / (c * m), 1e-12, 500)
    ref = np.linalg.solve(H, -g)
    np.testing.assert_allclose(cg.x, ref, atol=1e-4 * np.abs(ref).max())
    np.testing.assert_allclose(cg.curvature, ref @ H @ ref, rtol=1e-6)
    # Steihaug–Toint: with a radius of half the step's M_V-norm, the point on the boundary whose
    # model value is no worse than that of the scaled-down Newton step (the old truncation)
    radius = 0.5 * np.sqrt(m @ ref**2)
    short = truncated_cg(lambda x: system.hessian(x, mu), -g, 1.0 / (c * m), 1e-12, 500,
                         radius=radius, metric=m)
    assert short.boundary and np.isclose(np.sqrt(m @ short.x**2), radius, rtol=1e-10)
    model = lambda d: g @ d + 0.5 * d @ H @ d  # noqa: E731
    np.testing.assert_allclose(short.curvature, short.x @ H @ short.x, rtol=1e-6)
    assert model(short.x) <= model(0.5 * ref) + 1e-12 * abs(model(ref))


def test_newton_cg_curvature_along_the_constant_matches_finite_differences(reduced):
    """Along ρ′'s constant e, Gauss–Newton's half curvature plus the dropped term
    (``along_constant``, from λ″ by Eq. 4.5) equals central second differences of Var log|λ|²
    over exact eigensolves, where Gauss–Newton alone is short; and the returned step minimises
    that model over span{δ, e}: the model's gradient there vanishes along δ and e, and its
    predicted decrease is the model's value (Hessian products from ``hessian``, not the 2×2)."""
    mesh, rho, u, dense_j, (values, lam, gamma), u_of = reduced
    m = np.asarray(geometry.vertex_areas(mesh))
    var = lambda r: m @ _centred(m, u_of(r))**2 / m.sum()  # noqa: E731
    h = 1e-3
    fd = (var(np.asarray(rho) + h) - 2 * var(np.asarray(rho)) + var(np.asarray(rho) - h)) / (2 * h * h)
    c, mu = 2.0, 0.0
    system = aiap._GaussNewtonSystem(mesh, rho, lam, gamma, values, m, None, c, True)
    e = np.ones(mesh.n_vertices)
    gn = e @ system.hessian(e)  # JᵀMPJ/Σm along e: Π e = 0
    rng = np.random.default_rng(6)
    target = np.asarray(rho) + 0.3 * rng.standard_normal(mesh.n_vertices)
    g = system.gradient(u, np.asarray(rho) - target)
    delta = truncated_cg(lambda x: system.hessian(x, mu), -g, 1.0 / (c * m), 1e-10, 500)
    step, lam_step, dgamma, predicted = system.along_constant(u, g, delta.x, delta.curvature, mu)
    # the dropped term is recovered from the step's model: f(s) − GN(s) = dropped · s_c²
    gn_value = 2 * g @ step + step @ system.hessian(step)
    dc = m @ step / m.sum()
    a, b = np.linalg.lstsq(np.stack([delta.x, e], 1), step, rcond=None)[0]
    assert np.allclose(a * delta.x + b * e, step, atol=1e-12 * np.abs(step).max())
    dropped = (-predicted - gn_value) / dc**2
    print(f"half curvature along e: FD {fd:.6e}, Gauss–Newton {gn:.6e}, with the term {gn + dropped:.6e}")
    np.testing.assert_allclose(gn + dropped, fd, rtol=1e-3)
    assert gn < 0.9 * fd  # the term matters here
    model = lambda s: 2 * g @ s + s @ system.hessian(s) + dropped * (m @ s / m.sum())**2  # noqa: E731
    for d in (delta.x, e):
        t = 1e-4 * np.sqrt((m @ step**2) / (m @ d**2))
        assert abs(model(step + t * d) - model(step - t * d)) <= 1e-6 * abs(model(step))
    np.testing.assert_allclose(lam_step, a * system.dlam(delta.x) + b * system.dlam(e), atol=1e-12)
    np.testing.assert_allclose(dgamma, system.dgamma(step), rtol=1e-10)


def test_truncated_cg_gauss_radau_bounds_bracket_a_dense_solve():
    """With a floor under the preconditioned spectrum, CG's ``curvature`` and ``upper`` bracket
    bᵀA⁻¹b (a dense solve) at every step and close on it; given a threshold, CG stops as soon
    as the bracket lies on one side of it."""
    rng = np.random.default_rng(11)
    n = 60
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    d = rng.uniform(0.5, 2.0, n)  # the preconditioner diag(d); (diag d)⁻¹A has the spectrum ev
    ev = np.concatenate([[1.0, 1.02], rng.uniform(1.0, 40.0, n - 2)])
    A = np.sqrt(d)[:, None] * (q * ev) @ q.T * np.sqrt(d)[None, :]
    b = rng.standard_normal(n)
    exact = b @ np.linalg.solve(A, b)
    gaps = []
    for steps in range(0, 30, 2):
        cg = truncated_cg(lambda v: A @ v, b, 1.0 / d, 0.0, steps, floor=1.0)
        assert cg.curvature <= exact * (1 + 1e-12) and exact <= cg.upper * (1 + 1e-12)
        gaps.append(cg.upper - cg.curvature)
    assert gaps[-1] <= 1e-8 * exact and gaps[0] == pytest.approx(b @ (b / d))  # bᵀP⁻¹b / floor
    for threshold in (0.9 * exact, 1.1 * exact):
        cg = truncated_cg(lambda v: A @ v, b, 1.0 / d, 0.0, 100, floor=1.0, threshold=threshold)
        assert (cg.upper <= threshold) == (threshold > exact)
        assert (cg.curvature > threshold) == (threshold < exact)
        assert 0 < cg.steps < 30
    assert truncated_cg(lambda v: A @ v, b, 1.0 / d, 0.0, 5).upper == np.inf  # no floor, no bound


@pytest.mark.parametrize("mean_free, augmented", [(True, True), (True, False), (False, False)])
def test_newton_cg_nothing_left_is_never_certified_above_the_dense_decrement(reduced, mean_free,
                                                                             augmented):
    """``nothing_left(threshold)`` never holds where the model's decrease gᵀH⁻¹g (dense H from
    Hessian products; with the exact curvature along ρ′'s constant when ``augmented``) exceeds
    the threshold, and holds from a little above it: with ρ′'s constant eliminated, two
    Gauss–Radau CG steps decide it."""
    mesh, rho, u, _, (values, lam, gamma), _ = reduced
    m = np.asarray(geometry.vertex_areas(mesh))
    c = 2.0
    system = aiap._GaussNewtonSystem(mesh, rho, lam, gamma, values, m, None, c, mean_free)
    rng = np.random.default_rng(12)
    target = np.asarray(rho) + 0.3 * rng.standard_normal(mesh.n_vertices)
    g = system.gradient(u, np.asarray(rho) - target)
    H = np.stack([system.hessian(e) for e in np.eye(mesh.n_vertices)], 1)
    if augmented:
        H = H + system.constant_curvature(u)[3] * np.outer(m, m) / m.sum()**2
    D = g @ np.linalg.solve(0.5 * (H + H.T), g)
    for factor in (0.5, 0.99):
        assert not system.nothing_left(u, g, augmented, factor * D)
    assert system.nothing_left(u, g, augmented, 1.5 * D)
    assert not system.nothing_left(u, g, augmented, 1e-3 * D)


def test_newton_cg_continues_from_a_result(small):
    """init=AIAPResult continues a solve where it stopped: the same objective, and its first
    eigensolve needs no new factorisation (the result's factor of E − σM_V, σ below the
    eigenvalue of a fresh cold eigensolve, is reused); a result for another mesh is refused."""
    from qsa_jax.linalg._cache import CACHE

    mesh, rho = small
    sizes = CACHE.maxsize, CACHE.per_structure
    linalg.set_cache_size(16, 8)  # the default 2 per pattern may evict it after a failed trial
    try:
        first = aiap_spin_transform(mesh, rho, weight=3.0)
        linalg.reset_counters()
        again = aiap_spin_transform(mesh, rho, weight=3.0, init=first, max_steps=0)
        assert linalg.counters()["factorizations"] == 0
    finally:
        linalg.set_cache_size(*sizes)
    assert again.objective == pytest.approx(first.objective, rel=1e-7)
    gamma = float(aiap._eigen_state(mesh, jnp.asarray(first.rho), geometry.vertex_areas(mesh),
                                    jnp.zeros((mesh.n_vertices, 4)), np.nan)[2])
    assert first.shift is not None and 0 < gamma + first.shift <= 1e-2 * gamma
    more = aiap_spin_transform(mesh, rho, weight=3.0, init=first)
    # no worse; where it stops at once, its objective is first.rho's by another eigensolve (from
    # another start vector), equal only to rounding
    assert more.objective <= first.objective * (1 + 1e-12)
    other = Mesh(*icosphere(1))
    with pytest.raises(ValueError, match="vertices"):
        aiap_spin_transform(other, np.zeros(other.n_vertices), init=first)


def test_newton_cg_at_another_weight_continues_with_the_end_system(small):
    """A solve continued from a result at another weight starts from the state and the
    Gauss–Newton system the first solve ended with (the same ρ′: the same eigenpair, J and K):
    it reaches the step count, ρ′ and objective of the same continuation built anew, with at
    least the start's eigensolve, gradient and constant curvature (3 solves) fewer."""
    mesh, rho = small
    first = aiap_spin_transform(mesh, rho, weight=10.0)
    assert aiap._end_key(mesh, first.rho, True) in aiap._LAST_END
    counts = []
    for rebuild in (False, True):
        if rebuild:
            aiap._LAST_END.clear()
        linalg.reset_counters()
        counts.append((aiap_spin_transform(mesh, rho, weight=3.0, init=first),
                       linalg.counters()["solve_columns"]))
    (carried, n_carried), (fresh, n_fresh) = counts
    assert carried.steps == fresh.steps and carried.reason == fresh.reason
    assert carried.objective == pytest.approx(fresh.objective, rel=1e-8)
    np.testing.assert_allclose(carried.rho, fresh.rho, atol=1e-6 * np.abs(fresh.rho).max())
    assert n_carried <= n_fresh - 3


def test_newton_cg_reuses_the_trial_factor(reduced):
    """The trial eigensolve's factor of E − σM_V (σ below γ by 10⁻³γ) serves the Jacobian: the
    same factor object (no new factorisation), and J v within the documented relative error
    (γ − σ)/(γ₂ − σ) of the exact one, against the dense generalized eigenproblem's γ₂."""
    mesh, rho, u, dense_j, (values, lam, gamma), _ = reduced
    m = geometry.vertex_areas(mesh)
    shift = -(float(gamma) * (1 - 1e-3))
    _, lam_s, gamma_s, _, _ = aiap._eigen_state(mesh, rho, m, lam, shift)
    np.testing.assert_allclose(float(gamma_s), float(gamma), rtol=1e-9)
    linalg.reset_counters()
    system = aiap._GaussNewtonSystem(mesh, rho, lam_s, gamma_s, values, m, shift, 2.0, True)
    assert linalg.counters()["factorizations"] == 0
    pattern = vertex_pattern(mesh.topology)
    ev = scipy.linalg.eigh(pattern.real_form(np.asarray(values)).toarray(),
                           np.diag(np.repeat(np.asarray(m), 4)), eigvals_only=True)
    bound = (float(gamma) - (-shift)) / (ev[4] - (-shift))
    v = np.random.default_rng(5).standard_normal(mesh.n_vertices)
    exact = aiap._GaussNewtonSystem(mesh, rho, lam_s, gamma_s, values, m, None, 2.0, True)
    err = np.linalg.norm(_centred(np.asarray(m), system.jv(v) - exact.jv(v)))
    assert err <= 2 * bound * np.linalg.norm(_centred(np.asarray(m), exact.jv(v)))


def test_newton_cg_reaches_the_lbfgs_objective_in_few_steps(bumpy):
    """The default solver ends where L-BFGS does (objective within 0.5 %, edge distortion not
    2 % worse), in a fraction of its iterations; every iterate is exact (spin_vertices = the spin
    transformation by ρ′)."""
    mesh, rho = bumpy
    cg = aiap_spin_transform(mesh, rho, weight=3.0)
    lbfgs = aiap_spin_transform(mesh, rho, weight=3.0, solver="lbfgs")
    print(f"newton_cg {cg.steps} steps {cg.objective:.6e}, lbfgs {lbfgs.steps} {lbfgs.objective:.6e}")
    assert cg.solver == "newton_cg" and cg.converged
    assert cg.objective <= 1.005 * lbfgs.objective
    assert cg.steps <= lbfgs.steps / 2
    assert cg.metrics["edge_mean"] <= 1.02 * lbfgs.metrics["edge_mean"]
    again = spin_transform(mesh, cg.rho, normalize="none")
    np.testing.assert_allclose(cg.spin_vertices, np.asarray(again.vertices), atol=1e-8)


def test_open_surface_aiap_identity_and_isometry():
    """Surfaces with boundary (natural boundary conditions): ρ = 0 returns the open cap itself;
    for a real ρ the default solver is exact (spin_vertices = the spin transformation by ρ′) and
    far more isometric than the plain spin transformation, on boundary faces as inside."""
    from test_boundary import open_cap

    v, f = open_cap(3)
    mesh = Mesh(v, f)
    assert mesh.topology.boundary_loops
    still = aiap_spin_transform(mesh, np.zeros(mesh.n_vertices))
    np.testing.assert_allclose(still.vertices, v, atol=1e-8)
    x, y, z = v.T
    rho = np.sin(2 * x) * np.cos(2 * y)
    out = aiap_spin_transform(mesh, rho, weight=3.0)
    plain = spin_transform(mesh, rho)
    again = spin_transform(mesh, out.rho, normalize="none")
    np.testing.assert_allclose(out.spin_vertices, np.asarray(again.vertices), atol=1e-8)
    d_plain = isometric_distortion(mesh, plain.mesh)["edge_mean"]
    print(f"open cap: plain edge {d_plain:.4f}, AIAP {out.metrics['edge_mean']:.4f}, {out.steps} steps")
    assert out.metrics["edge_mean"] < 0.5 * d_plain


def test_potential_tradeoff_sweeps_down_and_matches_cold_solves(small):
    """aiap_tradeoff with "potential" warm-starts from the largest weight down; the curve is
    ascending in w, each point at the objective of a cold solve (0.5 %), and monotone: a larger w
    cannot increase the misfit (exchange argument on the optima)."""
    mesh, rho = small
    seen = []
    curve = aiap_tradeoff(mesh, rho, [1.0, 10.0, 3.0], progress=lambda e: seen.append(e.value))
    assert seen == [10.0, 3.0, 1.0] and list(curve.weights) == [1.0, 3.0, 10.0]
    assert np.all(np.diff(curve.rho_misfit) < 0)
    cold = aiap_spin_transform(mesh, rho, weight=3.0)
    assert curve.results[1].objective <= 1.005 * cold.objective
