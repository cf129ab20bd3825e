"""Fitting ρ from target shapes and the inverse problem E → ρ (thesis Ch. 3.4, 7.3)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from qsa_jax import Mesh, MeshError, spin_transform
from qsa_jax import dirac, geometry
from qsa_jax.fit import fit_curvature_potential, half_density_potential
from qsa_jax.geometry import procrustes_align, shape_distance
from qsa_jax.inverse import recover_curvature_potential

from conftest import load_shared as shared_mesh


def _unit(mesh: Mesh) -> Mesh:
    v = np.asarray(mesh.vertices)
    c = v.mean(0)
    return mesh.with_vertices((v - c) / np.abs(v - c).max())


def _smooth_rho(mesh: Mesh, amplitude=2.0):
    x, y, z = np.asarray(mesh.vertices).T
    return amplitude * (np.sin(2 * x) * np.cos(3 * y) + 0.5 * z)


@pytest.fixture(scope="module")
def bumpy():
    s = trimesh.creation.icosphere(3)
    x, y, _ = s.vertices.T
    return Mesh(s.vertices * (1 + 0.1 * np.sin(3 * x) * np.cos(2 * y))[:, None], s.faces)


# -- alignment --------------------------------------------------------------------------------
def test_procrustes_recovers_a_similarity():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((200, 3))
    rot = Rotation.random(random_state=1).as_matrix()
    y = 2.5 * x @ rot.T + np.array([1.0, -2.0, 0.5])
    w = rng.uniform(0.5, 2.0, 200)
    aligned, (s, r, t) = procrustes_align(x, y, w)
    np.testing.assert_allclose(np.asarray(aligned), y, atol=1e-12)
    np.testing.assert_allclose(float(s), 2.5, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(r), rot, atol=1e-13)
    assert float(shape_distance(x, y, w)) < 1e-13
    # a reflection is not a rotation: the distance stays positive
    assert float(shape_distance(x * np.array([1, 1, -1]), y, w)) > 0.1


# -- inverse problem (Sec. 7.3) ---------------------------------------------------------------
@pytest.mark.parametrize("name", ["crane_spot.obj", "tosca_wolf0.off"])
def test_recover_rho_from_spin_matrix(name):
    mesh = _unit(shared_mesh(name))
    rho = _smooth_rho(mesh, 3.0)
    for E in (dirac.spin_matrix(mesh, rho), dirac.spin_matrix_blocks(mesh, rho)):
        rec = recover_curvature_potential(mesh, E)
        err = np.abs(rec.rho - rho).max()
        print(f"{name}: |ρ − ρ_true|∞ = {err:.2e}, residual {rec.residual:.2e}, "
              f"initial {rec.initial_residual:.2e}, LM steps {rec.steps}")
        assert rec.valid and rec.residual < 1e-12
        assert err <= 1e-10


def test_perturbed_matrix_is_not_rho_valid():
    mesh = _unit(shared_mesh("crane_spot.obj"))
    blocks = np.asarray(dirac.spin_matrix_blocks(mesh, _smooth_rho(mesh)))
    noise = np.random.default_rng(0).standard_normal(blocks.shape) * 1e-4 * np.abs(blocks).mean()
    t = mesh.topology
    # keep it Hermitian: E_ji = conj(E_ij), so only the ρ-structure is broken
    rec = recover_curvature_potential(mesh, blocks + _hermitian(t, noise))
    print(f"perturbed E: {rec}")
    assert not rec.valid and rec.residual > 1e-7
    assert "NOT ρ-valid" in str(rec)


def _hermitian(t, noise):
    key = {(int(r), int(c)): p for p, (r, c) in enumerate(zip(t.pattern_rows, t.pattern_cols))}
    partner = np.array([key[(int(c), int(r))] for r, c in zip(t.pattern_rows, t.pattern_cols)])
    conj = noise[partner] * np.array([1, -1, -1, -1])
    sym = 0.5 * (noise + conj)
    sym[t.pattern_rows == t.pattern_cols, 1:] = 0
    return sym


def test_recover_rejects_bad_shapes(bumpy):
    with pytest.raises(ValueError, match="4V"):
        recover_curvature_potential(bumpy, np.zeros((10, 10)))


# -- fitting ----------------------------------------------------------------------------------
def test_half_density_initial_guess_is_eq_3_6(bumpy):
    """Eq. (3.6): H̃|df̃| − H|df| = ρ|df| holds to first order, so the guess tracks ρ."""
    rho = _smooth_rho(bumpy, 1.0)
    out = spin_transform(bumpy, rho)
    guess = np.asarray(half_density_potential(bumpy, out.mesh))
    corr = np.corrcoef(guess - guess.mean(), np.asarray(out.rho))[0, 1]
    print(f"correlation of the Eq. 3.6 guess with ρ: {corr:.4f}")
    assert corr > 0.99


def test_levenberg_marquardt_round_trip_on_a_sphere_like_mesh(bumpy):
    """ρ_true → target = spin(source, ρ_true) → fit by LM alone (no Newton), 642 vertices."""
    rho_true = 2 * np.sin(2 * bumpy.vertices[:, 0]) * np.cos(3 * bumpy.vertices[:, 1]) + bumpy.vertices[:, 2]
    target = spin_transform(bumpy, np.asarray(rho_true))
    fit = fit_curvature_potential(bumpy, target.mesh, solver="levenberg_marquardt",
                                  max_steps=18, cg_max_steps=60, precondition="laplacian",
                                  newton=False)
    rho_ref = np.asarray(target.rho)
    rel = np.sqrt(np.mean((fit.rho - rho_ref) ** 2) / np.mean(rho_ref**2))
    print(f"bumpy sphere round trip: {fit.steps} steps, distance {fit.distance:.2e}, "
          f"relative RMS error of ρ {rel:.2e}")
    assert fit.distance <= 1e-6  # measured 9.6e-7 after 16 steps
    assert rel < 0.1


@pytest.mark.parametrize("name", ["crane_spot.obj", "tosca_wolf0.off"])
def test_round_trip_on_real_meshes(name):
    """ρ_true → target = spin(source, ρ_true) → fit (Newton on ρ and λ): shape and ρ recovered."""
    source = _unit(shared_mesh(name))
    target = spin_transform(source, _smooth_rho(source, 1.5))
    # a rotated, shifted and scaled copy: the fit is up to similarity
    rot = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    moved = 1.7 * np.asarray(target.vertices) @ rot.T + np.array([0.5, -1.0, 2.0])
    fit = fit_curvature_potential(source, moved)
    rho_true = np.asarray(target.rho)  # ρ_true after the "mean" normalisation
    rho_err = np.abs(fit.rho - rho_true).max() / np.abs(rho_true).max()
    start = np.sqrt(2 * fit.history[0][2])
    print(f"{name}: distance {start:.2e} → {fit.distance:.2e} in {fit.steps} {fit.solver} steps, "
          f"joint residuals {[f'{r:.1e}' for r in fit.newton_residuals]}, "
          f"max |ρ − ρ_true| / max |ρ_true| = {rho_err:.2e}")
    assert start > 0.02 and fit.solver == "newton" and fit.converged
    assert fit.distance <= 1e-6  # measured ≤ 1.2e-12
    assert rho_err <= 1e-6  # measured ≤ 1e-9: ρ is identifiable up to its mean
    np.testing.assert_allclose(fit.vertices, moved, atol=1e-6 * np.abs(moved).max())


def test_levenberg_marquardt_on_a_real_mesh():
    """spot (2.9k V): eight LM steps from Eq. 3.6 take the distance from 5.6e-2 to ≈ 5e-5."""
    source = _unit(shared_mesh("crane_spot.obj"))
    target = spin_transform(source, _smooth_rho(source, 1.5))
    fit = fit_curvature_potential(source, target.mesh, solver="levenberg_marquardt", max_steps=8,
                                  newton=False)
    start = np.sqrt(2 * fit.history[0][2])
    print(f"spot: distance {start:.2e} → {fit.distance:.2e} in {fit.steps} steps")
    assert start > 0.05
    assert fit.distance < 2e-4


def test_damped_gauss_newton_step_matches_a_dense_solve():
    """One step of the matrix-free descent against (JᵀJ + λW)⁻¹Jᵀr computed densely."""
    import jax.numpy as jnp
    import lineax as lx
    import optimistix as optx

    from qsa_jax._descent import DampedGaussNewtonDescent

    rng = np.random.default_rng(3)
    J = rng.standard_normal((30, 12)) * np.logspace(0, -3, 12)  # sloppy columns
    r = rng.standard_normal(30)
    weight = rng.uniform(0.5, 2.0, 12)
    G = np.diag(rng.uniform(0.5, 2.0, 12)) + 0.1 * rng.standard_normal((12, 12))
    info = optx.FunctionInfo.ResidualJac(jnp.asarray(r), lx.MatrixLinearOperator(jnp.asarray(J)))
    for precondition in (False, True):
        extra = dict(precondition=lambda z: jnp.asarray(G) @ z,
                     precondition_t=lambda y: jnp.asarray(G).T @ y) if precondition else {}
        descent = DampedGaussNewtonDescent(jnp.asarray(weight), rtol=1e-14, max_steps=200, **extra)
        state = descent.query(jnp.zeros(12), info, None)
        step, _ = descent.step(jnp.asarray(0.5), state)  # damping λ = 2
        dense = -np.linalg.solve(J.T @ J + 2.0 * np.diag(weight), J.T @ r)
        np.testing.assert_allclose(np.asarray(step), dense, rtol=1e-8, atol=1e-12)


def test_distance2_coloring_separates_two_hop_neighbours(bumpy):
    import scipy.sparse as sp

    from qsa_jax._sparse_jacobian import distance2_coloring

    t = bumpy.topology
    adjacency = sp.coo_matrix((np.ones(len(t.pattern_rows)), (t.pattern_rows, t.pattern_cols)))
    colors = distance2_coloring(adjacency)
    # reference: all pairs within two hops, by breadth-first search with scipy
    hops = sp.csgraph.shortest_path(adjacency, unweighted=True)
    i, j = np.nonzero((hops > 0) & (hops <= 2))
    assert np.all(colors[i] != colors[j])
    print(f"{colors.max() + 1} colours for {len(colors)} vertices")
    assert colors.max() + 1 <= 40


def test_joint_jacobian_matches_dense_autodiff(bumpy):
    """The coloured sparse Jacobian of the spin equations (ρ, λ, γ) against dense jax.jacfwd."""
    import jax
    import jax.numpy as jnp

    from qsa_jax.fit import _SpinEquations

    V = bumpy.n_vertices
    rng = np.random.default_rng(5)
    rhs = jnp.asarray(rng.standard_normal((V, 3)))
    scales = jnp.array([0.7, 1.3])
    eqs = _SpinEquations(bumpy, "vertex", True)
    rho, lam = jnp.asarray(rng.standard_normal(V)), jnp.asarray(rng.standard_normal((V, 4)))

    def fn(z):
        return eqs.value(z[:V], z[V:-1].reshape(V, 4), z[-1], rhs, scales).reshape(-1)

    z = jnp.concatenate([rho, lam.reshape(-1), jnp.array([0.3])])
    value, J = eqs.linearize(rho, lam, 0.3, rhs, scales)
    dense = np.asarray(jax.jacfwd(fn)(z))
    direct = np.asarray(fn(z))
    np.testing.assert_allclose(value, direct, atol=1e-13 * np.abs(direct).max())
    np.testing.assert_allclose(J.toarray(), dense, rtol=1e-12, atol=1e-12 * np.abs(dense).max())


def test_jacobian_norm_is_the_largest_singular_value():
    import jax.numpy as jnp

    from qsa_jax.fit import _jacobian_norm

    rng = np.random.default_rng(4)
    A = rng.standard_normal((40, 15))
    A[:, 0] *= 10  # a clear gap, so that six power iterations suffice
    est = _jacobian_norm(lambda x: jnp.tanh(jnp.asarray(A) @ x), jnp.zeros(15), iterations=30)
    np.testing.assert_allclose(est, np.linalg.svd(A, compute_uv=False)[0], rtol=1e-8)


def test_fit_reports_an_honest_loss_on_noisy_targets(bumpy):
    rho_true = _smooth_rho(bumpy, 1.0)
    clean = np.asarray(spin_transform(bumpy, rho_true).vertices)
    radius = np.sqrt(np.mean(np.sum((clean - clean.mean(0)) ** 2, 1)))
    for sigma in (1e-3, 1e-2):
        noisy = clean + np.random.default_rng(1).standard_normal(clean.shape) * sigma * radius
        fit = fit_curvature_potential(bumpy, noisy, max_steps=12, solver="sparse_gauss_newton")
        # Newton on the spin equations stalls (no ρ reaches a noisy shape); the sparse
        # Gauss–Newton on the aligned distance goes on
        assert fit.solver == "newton+sparse_gauss_newton"
        # the clean shape is feasible: the fit ends at or below its distance to the target
        clean_to_noisy = float(shape_distance(clean, noisy, geometry.vertex_areas(
            Mesh(noisy, bumpy.topology))))
        assert fit.distance <= clean_to_noisy
        assert fit.newton_residuals[-1] > 10 * sigma * 1e-3
        # the reported distance is recomputed from the returned ρ
        recomputed = float(shape_distance(spin_transform(bumpy, fit.rho, normalize="none").vertices,
                                          noisy, geometry.vertex_areas(Mesh(noisy, bumpy.topology))))
        to_clean = float(shape_distance(fit.vertices, clean, np.ones(len(clean))))
        print(f"noise {sigma:.0e}: distance to noisy target {fit.distance:.2e}, to the clean "
              f"shape {to_clean:.2e}")
        assert abs(recomputed - fit.distance) <= 1e-9 + 1e-6 * fit.distance
        assert 0.3 * sigma < fit.distance < 2 * sigma  # cannot fit the noise, fits the shape
        assert to_clean < sigma


def test_target_outside_the_conformal_class_wolf_poses():
    """wolf0 → wolf1 is near-isometric, not conformal: fitted as well as possible, residual reported."""
    source = _unit(shared_mesh("tosca_wolf0.off"))
    target = shared_mesh("tosca_wolf1.off")
    fit = fit_curvature_potential(source, target, max_steps=3, cg_max_steps=20,
                                  solver="levenberg_marquardt")
    start = float(shape_distance(spin_transform(source, half_density_potential(
        source, Mesh(target.vertices, source.topology))).vertices, target.vertices,
        geometry.vertex_areas(target)))
    print(f"wolf0→wolf1: distance {fit.distance:.3e} after {fit.steps} steps (start {start:.3e})")
    assert fit.distance < start
    assert fit.distance > 1e-6  # not in the conformal class exactly
    assert np.isfinite(fit.loss) and fit.loss > 0


def test_bfgs_option_decreases_the_loss(bumpy):
    target = spin_transform(bumpy, _smooth_rho(bumpy, 1.0)).mesh
    fit = fit_curvature_potential(bumpy, target, solver="bfgs", init="zero", max_steps=25,
                                  newton=False)
    start = float(shape_distance(bumpy.vertices, target.vertices, geometry.vertex_areas(target)))
    print(f"BFGS from ρ = 0: distance {start:.3e} → {fit.distance:.3e} in {fit.steps} steps")
    assert fit.distance < 0.2 * start  # measured 0.326 → 0.041


def test_size_regulariser_shrinks_rho(bumpy):
    target = spin_transform(bumpy, _smooth_rho(bumpy, 1.0)).mesh
    plain = fit_curvature_potential(bumpy, target, max_steps=8)
    small = fit_curvature_potential(bumpy, target, size=1e-2, max_steps=8)
    m = np.asarray(geometry.vertex_areas(bumpy))
    norm = lambda r: np.sqrt(np.sum(m * r**2))  # noqa: E731
    assert norm(small.rho) < norm(plain.rho)
    assert small.distance > plain.distance


def test_fit_input_errors(bumpy):
    other = trimesh.creation.icosphere(2)
    with pytest.raises(MeshError, match="same connectivity"):
        fit_curvature_potential(bumpy, Mesh(other.vertices, other.faces))
    with pytest.raises(MeshError, match="shape"):
        fit_curvature_potential(bumpy, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="solver"):
        fit_curvature_potential(bumpy, bumpy, solver="adam")
    with pytest.raises(ValueError, match="precondition"):
        fit_curvature_potential(bumpy, bumpy, precondition="jacobi")
    with pytest.raises(ValueError, match="smoothness=0.1"):
        fit_curvature_potential(bumpy, bumpy, newton=True, smoothness=0.1)
    with pytest.raises(ValueError, match="loss"):
        fit_curvature_potential(bumpy, bumpy, loss="hausdorff")
    with pytest.raises(MeshError, match="point cloud"):
        fit_curvature_potential(bumpy, np.zeros((50, 3)), loss="varifold")
    with pytest.raises(MeshError, match=r"\(N, 3\)"):
        fit_curvature_potential(bumpy, np.zeros((50, 2)), loss="chamfer")
    with pytest.raises(ValueError, match="rho_on='face'"):
        fit_curvature_potential(bumpy, bumpy, rho_on="face", smoothness=0.1, newton=False)
    opened = Mesh(bumpy.vertices, bumpy.faces[1:])
    with pytest.raises(MeshError, match="boundary"):
        fit_curvature_potential(opened, opened)


# -- Newton for every spin option -------------------------------------------------------------
def _face_rho(mesh: Mesh, amplitude=1.0):
    c = np.asarray(mesh.vertices)[mesh.faces].mean(1)
    return amplitude * (np.sin(2 * c[:, 0]) * np.cos(3 * c[:, 1]) + 0.5 * c[:, 2])


@pytest.mark.parametrize("options", [
    dict(generalized=False),
    dict(normalize="none"),
    dict(normalize="project"),
    dict(generalized=False, normalize="none"),
    dict(rho_on="face"),
    dict(rho_on="face", normalize="project", generalized=False),
], ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()))
def test_newton_round_trip_for_every_spin_option(bumpy, options):
    """Target = similarity of spin(source, ρ_true, **options); Newton recovers shape and ρ."""
    rho = _face_rho(bumpy) if options.get("rho_on") == "face" else _smooth_rho(bumpy, 1.0)
    target = spin_transform(bumpy, rho, **options)
    rot = Rotation.from_euler("xyz", [0.2, 0.5, -0.7]).as_matrix()
    moved = 0.6 * np.asarray(target.vertices) @ rot.T + np.array([1.0, 0.0, -2.0])
    fit = fit_curvature_potential(bumpy, moved, **options)
    rho_true = np.asarray(target.rho)  # after the normalisation of `options`
    rho_err = np.abs(fit.rho - rho_true).max() / np.abs(rho_true).max()
    # independent check: re-run the forward map from the returned ρ and align with Procrustes
    again = spin_transform(bumpy, fit.rho, **options).vertices
    dist = float(shape_distance(again, moved, geometry.vertex_areas(Mesh(moved, bumpy.topology))))
    print(f"{options}: {fit.steps} Newton steps, distance {fit.distance:.1e} (recomputed "
          f"{dist:.1e}), relative ρ error {rho_err:.1e}, joint residuals "
          f"{[f'{r:.0e}' for r in fit.newton_residuals]}")
    assert fit.solver == "newton" and fit.converged and fit.steps <= 10
    assert fit.distance <= 1e-10 and dist <= 1e-10  # measured ≤ 1e-12
    assert rho_err <= 1e-8  # measured ≤ 5e-11


@pytest.mark.slow
def test_crane_convention_target_on_spot_is_reached_by_newton():
    """The issue's Crane-made target: spin(spot, ρ, generalized=False, normalize="none")."""
    source = _unit(shared_mesh("crane_spot.obj"))
    options = dict(generalized=False, normalize="none")
    target = spin_transform(source, _smooth_rho(source, 1.5), **options)
    fit = fit_curvature_potential(source, target.vertices, **options)
    err = np.abs(fit.rho - np.asarray(target.rho)).max() / np.abs(np.asarray(target.rho)).max()
    print(f"spot, Crane convention: {fit.steps} steps, distance {fit.distance:.1e}, ρ error "
          f"{err:.1e}, {fit.history[-1][1]:.1f} s")
    # measured: 4 steps, 4.8 s, distance 8.1e-10, ρ error 7.4e-10. The distance is recomputed
    # by spin_transform, whose eigensolve stops at its residual tolerance 1e-10 (the joint
    # residual itself falls below 1e-12); that sets the floor here
    assert fit.solver == "newton" and fit.converged and fit.steps <= 10
    assert fit.distance <= 2e-9
    assert err <= 1e-8


@pytest.mark.parametrize("rho_on, generalized", [("vertex", True), ("face", True),
                                                  ("vertex", False)])
def test_joint_newton_jacobian_matches_dense_autodiff(bumpy, rho_on, generalized):
    """The joint Newton's closed-form sparse Jacobian in (ρ, λ, γ), ρ per vertex or per face,
    both eigenproblems, against dense jax.jacfwd of the same equations at a random point."""
    import jax
    import jax.numpy as jnp

    from qsa_jax.fit import _SpinEquations, _spin_equations

    V = bumpy.n_vertices
    eqs = _SpinEquations(bumpy, rho_on, generalized)
    n_rho = V if rho_on == "vertex" else bumpy.n_faces
    rng = np.random.default_rng(6)
    rhs, scales = jnp.asarray(rng.standard_normal((V, 3))), jnp.array([0.7, 1.3])
    lam = jnp.asarray(rng.standard_normal((V, 4)))
    rho = jnp.asarray(rng.standard_normal(n_rho))
    value, J = eqs.linearize(rho, lam, 0.3, rhs, scales)
    args = eqs._args(rhs, scales)

    def rows(x):
        return _spin_equations(x[:n_rho], x[n_rho:-1].reshape(V, 4), x[-1], *args).reshape(-1)
    x = jnp.concatenate([rho, lam.reshape(-1), jnp.array([0.3])])
    dense = np.asarray(jax.jacfwd(rows)(x))
    np.testing.assert_allclose(value, np.asarray(rows(x)), rtol=1e-14, atol=1e-14)
    assert J.shape == dense.shape
    np.testing.assert_allclose(J.toarray(), dense, rtol=1e-12, atol=1e-12 * np.abs(dense).max())


def test_constrained_gauss_newton_meets_equations_and_constraints():
    """x0² = 4 and x1 + x2 = 3 (sparse equations), x1 − 2 x2 = 0 (a dense row): x = (2, 2, 1)."""
    import scipy.sparse as sp

    from qsa_jax._newton import constrained_gauss_newton

    def f(x):
        return np.array([x[0] ** 2 - 4.0, x[1] + x[2] - 3.0])

    def lin(x):
        return f(x), sp.csr_matrix(np.array([[2 * x[0], 0, 0], [0, 1.0, 1.0]]))

    out = constrained_gauss_newton(f, lin, np.array([1.0, 0.0, 0.0]), np.array([[0.0, 1.0, -2.0]]))
    print(out.residuals)
    assert out.converged and len(out.residuals) <= 10
    np.testing.assert_allclose(out.x, [2.0, 2.0, 1.0], atol=1e-12)

    # a linearisation that is not finite ends the solve (not converged) instead of a NaN step
    def bad(x):
        return f(x), sp.csr_matrix(np.array([[np.nan, 0, 0], [0, 1.0, 1.0]]))

    stuck = constrained_gauss_newton(f, bad, np.array([1.0, 0.0, 0.0]))
    assert not stuck.converged and stuck.residuals == [np.sqrt(9.0 + 9.0)]
    np.testing.assert_array_equal(stuck.x, [1.0, 0.0, 0.0])


def test_fit_from_a_start_whose_edges_point_away_from_the_target():
    """On this 162-vertex sphere with a large ρ the Eq. 3.6 start's Poisson right-hand side is
    anti-correlated with the target's (⟨b, L y⟩ < 0), where the joint Newton's λ scale was the
    root of a negative number and the fit died on a NaN solve. It now runs to a finite fit no
    farther from the target than the start (shape_distance of the start, computed here)."""
    from conftest import sphere_with_rho
    from qsa_jax.spin import poisson_rhs, transform_edges
    from qsa_jax.geometry import apply_cotan_laplacian, vertex_areas

    mesh, rho = sphere_with_rho(2, 0.05, 2, 2.0, 1)
    target = spin_transform(mesh, 1.1 * np.asarray(rho)).vertices
    guess = half_density_potential(mesh, Mesh(target, mesh.topology))
    start = spin_transform(mesh, guess)
    w = vertex_areas(mesh)
    aligned, _ = procrustes_align(target, start.vertices, w)
    b = poisson_rhs(mesh, transform_edges(mesh, start.lam))
    assert float(np.vdot(np.asarray(b), np.asarray(apply_cotan_laplacian(mesh, aligned)))) < 0
    out = fit_curvature_potential(mesh, target, max_steps=3)
    d_start = float(shape_distance(start.vertices, target, w))
    print(f"start {d_start:.4f}, fit {float(out.distance):.4f} ({out.solver}, {out.steps} steps)")
    assert np.isfinite(float(out.distance)) and float(out.distance) <= d_start


# -- correspondence-free losses: other connectivity, point clouds ------------------------------
def _surface_distance(points, mesh_vertices, faces):
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(np.asarray(points), np.asarray(mesh_vertices),
                                               np.asarray(faces, dtype=np.int64))
    return np.sqrt(d2)


@pytest.mark.parametrize("loss", ["chamfer", "varifold"])
def test_correspondence_free_fit_approaches_a_target_with_other_faces(loss):
    """Source: bumpy icosphere(2); target: spin of the finer icosphere(3) surface (other faces)
    as a sampled point cloud (chamfer) or as its mesh (varifold), moved by a similarity. The
    BFGS path (solver="bfgs"; the ICP default is tested in test_icp.py)."""
    from qsa_jax.losses import chamfer_distance, normalize_points

    def bumpy_sphere(level):
        s = trimesh.creation.icosphere(level)
        x, y, _ = s.vertices.T
        return Mesh(s.vertices * (1 + 0.1 * np.sin(3 * x) * np.cos(2 * y))[:, None], s.faces)

    source, fine = bumpy_sphere(2), bumpy_sphere(3)
    truth = np.asarray(spin_transform(fine, _smooth_rho(fine, 1.0)).vertices)
    rot = Rotation.from_euler("xyz", [0.05, -0.04, 0.03]).as_matrix()
    moved = 1.5 * truth @ rot.T + np.array([0.3, -0.2, 0.1])
    if loss == "chamfer":
        target = trimesh.sample.sample_surface(trimesh.Trimesh(moved, fine.faces, process=False),
                                               3000, seed=0)[0]
    else:
        target = Mesh(moved, fine.faces)
    fit = fit_curvature_potential(source, target, loss=loss, solver="bfgs", max_steps=25)
    radius = np.sqrt(np.mean(np.sum((moved - moved.mean(0)) ** 2, 1)))
    # the start (ρ = 0, no rotation), placed by centroid and RMS radius as the fit is
    src = np.asarray(source.vertices)
    placed = moved.mean(0) + (src - src.mean(0)) * radius / np.sqrt(
        np.mean(np.sum((src - src.mean(0)) ** 2, 1)))
    start = _surface_distance(placed, moved, fine.faces)
    end = _surface_distance(fit.vertices, moved, fine.faces)
    print(f"{loss}: {fit.steps} BFGS steps, loss {fit.history[0][2]:.2e} → {fit.loss:.2e}, "
          f"gradient ratio {fit.gradient_ratio:.2e}; fit → target surface: mean "
          f"{end.mean() / radius:.2e}, max {end.max() / radius:.2e} (start mean "
          f"{start.mean() / radius:.2e})")
    # BFGS makes modest progress in 25 steps and is not stationary (measured: chamfer
    # 1.30e-2 → 1.10e-2, gradient ratio 0.61; varifold 3.8e-3 → 3.4e-3, ratio 1.2); the
    # surface distance must still fall (measured mean 0.21 → 0.057 and 0.071 of the radius)
    assert fit.loss < 0.95 * fit.history[0][2]
    assert np.isfinite(fit.gradient_ratio) and fit.gradient_ratio > 0
    assert end.mean() < 0.5 * start.mean()
    if loss == "chamfer":  # the reported loss, recomputed densely
        x, y = np.asarray(normalize_points(fit.vertices)), np.asarray(normalize_points(target))
        d = np.sum((x[:, None] - y[None]) ** 2, 2)
        np.testing.assert_allclose(fit.loss, 0.5 * d.min(1).mean() + 0.5 * d.min(0).mean(),
                                   rtol=1e-9)
        assert abs(float(chamfer_distance(fit.vertices, target)) - fit.loss) < 1e-12



# -- unreachable targets: the all-at-once sparse Gauss–Newton ---------------------------------
def _fd_gradient_norm(source, target, rho, h=1e-6):
    """‖∇_ρ ½ d²‖ by central differences of the true objective (shape_distance), per entry."""
    w = geometry.vertex_areas(Mesh(target, source.topology))

    def f(r):
        return 0.5 * float(shape_distance(spin_transform(source, r, warm_start=False).vertices,
                                          target, w)) ** 2

    grad = np.empty(len(rho))
    for i in range(len(rho)):
        e = np.zeros(len(rho))
        e[i] = h
        grad[i] = (f(rho + e) - f(rho - e)) / (2 * h)
    return np.linalg.norm(grad)


@pytest.fixture(scope="module")
def crane_target_ico2():
    """An icosphere (162 V) and a Crane-convention target: E λ = γ λ, ρ as given, which no ρ
    reaches exactly with the default (generalised) options."""
    s = trimesh.creation.icosphere(2)
    source = Mesh(s.vertices, s.faces)
    rho = _smooth_rho(source, 2.0)
    target = spin_transform(source, rho, generalized=False, normalize="none").vertices
    return source, np.asarray(target)


def test_true_objective_gradient_matches_finite_differences(crane_target_ico2):
    from qsa_jax.fit import _Pairs, _TrueObjective

    source, target = crane_target_ico2
    w = geometry.vertex_areas(Mesh(target, source.topology))
    pairs = _Pairs(np.arange(source.n_vertices), target, w / np.sum(w),
                   geometry.rms_radius(target, w))
    rho = np.asarray(half_density_potential(source, Mesh(target, source.topology)))
    value, grad = _TrueObjective(source, pairs, None, {}).value_and_gradient(rho)
    d = float(shape_distance(spin_transform(source, rho).vertices, target, w))
    np.testing.assert_allclose(float(value), 0.5 * d**2, rtol=1e-10)
    rng = np.random.default_rng(3)
    for _ in range(3):
        v = rng.standard_normal(len(rho))
        h = 1e-5
        fd = (0.5 * float(shape_distance(spin_transform(source, rho + h * v).vertices, target, w))**2
              - 0.5 * float(shape_distance(spin_transform(source, rho - h * v).vertices, target, w))**2) / (2 * h)
        np.testing.assert_allclose(float(np.asarray(grad) @ v), fd, rtol=1e-5)


def test_unreachable_target_is_fitted_to_a_stationary_point(crane_target_ico2):
    """Default options on a Crane-convention target: Newton stalls, the sparse Gauss–Newton
    stops stationary; the gradient ratio against finite differences of the true objective."""
    source, target = crane_target_ico2
    rho0 = np.asarray(half_density_potential(source, Mesh(target, source.topology)))
    fit = fit_curvature_potential(source, target, solver="sparse_gauss_newton")
    start = float(shape_distance(spin_transform(source, rho0).vertices, target,
                                 geometry.vertex_areas(Mesh(target, source.topology))))
    print(f"{fit.solver}: distance {start:.3e} → {fit.distance:.3e}, gradient ratio "
          f"{fit.gradient_ratio:.2e} in {fit.steps} steps")
    assert fit.solver == "newton+sparse_gauss_newton"
    assert fit.stationary and fit.converged and fit.gradient_ratio <= 1e-4
    assert fit.distance < 0.1 * start
    ratio = _fd_gradient_norm(source, target, fit.rho) / _fd_gradient_norm(source, target, rho0)
    assert ratio <= 1e-4
    np.testing.assert_allclose(ratio, fit.gradient_ratio, rtol=0.05)
    # every accepted step decreased the loss
    losses = [loss for _, _, loss in fit.history]
    assert losses[-1] == min(losses)



def test_normal_matrix_keeps_the_structural_pattern():
    """JᵀJ against the dense product, on a pattern that does not depend on zero values."""
    import scipy.sparse as sp

    from qsa_jax._newton import DampedNormalEquations

    J = sp.random(300, 80, density=0.05, random_state=1, format="csr")
    zeroed = J.copy()
    zeroed.data[::7] = 0.0  # stored zeros: SciPy's product would drop their entries
    first, second = DampedNormalEquations(), DampedNormalEquations()
    first.linearize(J, np.zeros(300))
    second.linearize(zeroed, np.zeros(300))
    a, b = first._pattern, second._pattern
    np.testing.assert_array_equal(a.rows, b.rows)
    np.testing.assert_array_equal(a.cols, b.cols)
    got = sp.coo_matrix((second._normal, (b.rows, b.cols)), shape=b.shape).toarray()
    np.testing.assert_allclose(got, zeroed.toarray().T @ zeroed.toarray(), atol=1e-14)
