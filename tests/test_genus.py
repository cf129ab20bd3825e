"""Surfaces of genus g > 0: homology basis, spin transformations, closing conditions (issue 12).

References, independent of the code under test:

* homology: winding numbers of the loops in the (θ, φ) grid of a generated torus (a basis of
  H₁(T²) = Z² has a winding matrix of determinant ±1); closedness and independence from the
  face boundaries checked with a face–edge incidence matrix built here from the faces (sparse
  least squares: a loop independent of the boundaries has a non-zero residual, and the residuals
  of the 2g loops have a non-singular Gram matrix);
* the spin transformation of a small torus against ``tests/_dense_spin.py`` (dense eigh,
  libigl cotmatrix), and its periods summed here along the loops' vertex sequences;
* central finite differences of the periods for their autodiff Jacobian; the O(|ρ|) → O(|ρ|²)
  scaling of the periods after the closing projection;
* analytic torus facts: the torus of revolution with R/r = √2 has W = ∫H² dA = 2π² (the
  Clifford torus up to a Möbius map, the minimum of W for genus 1); a round sphere 4π.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from conftest import icosphere, load_shared

import _dense_spin as ds
import qsa_jax  # noqa: F401  (float64)
from qsa_jax._closing import closing_constraints, closing_projection, rho_periods
from qsa_jax.geometry import mean_curvature, vertex_areas, vertex_normals
from qsa_jax.mesh import Mesh, MeshError, homology_generators, require_surface
from qsa_jax.spin import normalize_rho, spin_transform


# -- meshes -------------------------------------------------------------------------------------


def torus_grid(n: int, m: int, R: float = np.sqrt(2.0), r: float = 1.0):
    """Torus of revolution on an n × m (θ, φ) grid: vertices, faces (outward), grid (u, v)."""
    u, v = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    th, ph = 2 * np.pi * u.ravel() / n, 2 * np.pi * v.ravel() / m
    V = np.stack([(R + r * np.cos(ph)) * np.cos(th), (R + r * np.cos(ph)) * np.sin(th),
                  r * np.sin(ph)], axis=1)
    idx = lambda i, j: (i % n) * m + (j % m)  # noqa: E731
    F = []
    for i in range(n):
        for j in range(m):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            F += [[a, b, c], [a, c, d]]
    return V, np.asarray(F), np.stack([u.ravel(), v.ravel()], 1)


@functools.lru_cache(maxsize=None)
def _torus(n=40, m=24):
    V, F, grid = torus_grid(n, m)
    return V, F, grid, Mesh(V, F)


@functools.lru_cache(maxsize=None)
def _torus_constraints():
    return closing_constraints(_torus()[3])


@functools.lru_cache(maxsize=None)
def _bumpy_torus(n=40, m=24):
    V, F, grid, mesh = _torus(n, m)
    th, ph = 2 * np.pi * grid[:, 0] / n, 2 * np.pi * grid[:, 1] / m
    bump = 0.08 * np.sin(3 * th) * np.cos(2 * ph) + 0.05 * np.cos(5 * th + ph)
    return Mesh(V + bump[:, None] * np.asarray(vertex_normals(mesh)), mesh.topology)


@functools.lru_cache(maxsize=None)
def _bob():
    raw = load_shared("crane_bob.obj")
    V = np.asarray(raw.vertices)
    V = (V - V.mean(0)) / np.ptp(V, axis=0).max()
    return Mesh(V, raw.topology)


def willmore(mesh) -> float:
    """W = Σ H_i² A_i (barycentric areas), the discrete ∫ H² dA."""
    return float(jnp.sum(mean_curvature(mesh) ** 2 * vertex_areas(mesh)))


# -- independent helpers ------------------------------------------------------------------------


def _edge_index(F):
    edges = ds.unique_edges(F)
    return edges, {(int(a), int(b)): k for k, (a, b) in enumerate(edges)}


def _chain(cycle, index, n_edges):
    """Signed edge chain (E,) of a vertex cycle, built from the vertex sequence."""
    c = np.zeros(n_edges)
    for a, b in zip(cycle, np.roll(cycle, -1)):
        a, b = int(a), int(b)
        c[index[(min(a, b), max(a, b))]] += 1.0 if a < b else -1.0
    return c


def _face_boundaries(F, index, n_edges):
    """∂₂: (F, E) signed incidence of every counter-clockwise face boundary."""
    rows, cols, vals = [], [], []
    for t, f in enumerate(F):
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            rows.append(t)
            cols.append(index[(min(a, b), max(a, b))])
            vals.append(1.0 if a < b else -1.0)
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(F), n_edges))


def _vertex_coboundary(edges, n_vertices):
    """∂₁ᵀ: (E, V), edge (a, b) ↦ b − a."""
    k = np.arange(len(edges))
    return sp.csr_matrix((np.r_[-np.ones(len(k)), np.ones(len(k))], (np.r_[k, k], np.r_[edges[:, 0], edges[:, 1]])),
                         shape=(len(edges), n_vertices))


def _residual_off_boundaries(B, chains):
    """Residual of the chains after least-squares removal of span(rows of ∂₂) (one face pinned)."""
    BBt = (B @ B.T).tocsc()[1:, 1:]
    rhs = B[1:] @ chains.T
    y = spla.spsolve(BBt, rhs)
    y = np.vstack([np.zeros((1, chains.shape[0])), np.reshape(y, (-1, chains.shape[0]))])
    return chains.T - B.T @ y


def _check_basis(mesh, label):
    t = mesh.topology
    basis = homology_generators(t)
    edges, index = _edge_index(t.faces)
    chains = np.array([_chain(c, index, len(edges)) for c in basis.loops])
    assert chains.shape[0] == 2 * t.genus
    closed = np.abs(chains @ _vertex_coboundary(edges, t.n_vertices)).max()
    # consecutive loop vertices are mesh edges (else the index lookup above raises KeyError)
    B = _face_boundaries(t.faces, index, len(edges))
    R = _residual_off_boundaries(B, chains)
    gram = R.T @ R
    s = np.linalg.svd(gram, compute_uv=False)
    # the residual is orthogonal to every face boundary (a true least-squares residual)
    orth = np.abs(B @ R).max()
    print(f"\n[homology] {label}: {len(basis.loops)} loops of {[len(c) for c in basis.loops]} "
          f"edges; max |∂ loop| = {closed:.1e}; residual off ∂₂ (Gram singular values) "
          f"{np.array2string(s, precision=3)}; |∂₂ · residual| = {orth:.1e}")
    assert closed == 0.0
    assert orth <= 1e-9
    assert s.min() >= 1e-3 * s.max() and s.min() > 0.1
    # the library's flattened signed chains are the same cycles
    M = basis.chain_matrix(len(edges)).toarray()
    assert np.array_equal(M[: len(basis.loops)], chains)
    return basis


# -- 1. homology basis --------------------------------------------------------------------------


def test_torus_generators_wind_once_around_each_circle():
    n, m = 40, 24
    V, F, grid, mesh = _torus(n, m)
    basis = _check_basis(mesh, f"torus {n}x{m}")
    windings = []
    for cycle in basis.loops:
        g = grid[cycle]
        step = np.roll(g, -1, axis=0) - g
        step[:, 0] = (step[:, 0] + n // 2) % n - n // 2  # wrapped grid steps
        step[:, 1] = (step[:, 1] + m // 2) % m - m // 2
        windings.append([step[:, 0].sum() / n, step[:, 1].sum() / m])
    W = np.array(windings)
    print(f"[homology] torus winding numbers (θ, φ) of the loops: {W.tolist()}")
    assert np.array_equal(W, np.round(W))
    assert abs(round(np.linalg.det(W))) == 1


def test_bob_has_two_independent_generators():
    basis = _check_basis(_bob(), "crane_bob (5344 V)")
    assert basis.genus == 1 and basis.boundary == ()


def _double_torus():
    """Connected sum of two 12×8 tori: a face removed from each, the holes joined by a tube."""
    V, F, _ = torus_grid(12, 8)
    holed = Mesh(V, F[1:])
    a = homology_generators(holed.topology).boundary[0]  # oriented along the faces
    b = a + len(V)
    tube = []
    for i in range(3):
        # quad a_{i+1} → a_i → b_{-i} → b_{-i-1}: runs against both holes' face orientation
        q = [a[(i + 1) % 3], a[i], b[(-i) % 3], b[(-i - 1) % 3]]
        tube += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
    shift = np.array([6.0, 0.0, 0.0])
    return Mesh(np.vstack([V, -V + shift]), np.vstack([F[1:], F[1:] + len(V), tube]),
                validate=False)


def test_double_torus_has_four_independent_generators():
    mesh = _double_torus()
    assert (mesh.topology.genus, mesh.topology.euler_characteristic) == (2, -2)
    basis = _check_basis(mesh, "double torus (connected sum)")
    assert len(basis.loops) == 4 and basis.boundary == ()


def test_torus_with_a_hole_and_dense_rank():
    V, F, _ = torus_grid(8, 6)
    mesh = Mesh(V, F[1:])  # one face removed
    basis = homology_generators(mesh.topology)
    edges, index = _edge_index(mesh.faces)
    chains = np.array([_chain(c, index, len(edges)) for c in basis.loops + basis.boundary])
    B = _face_boundaries(mesh.faces, index, len(edges)).toarray()
    rank_B = np.linalg.matrix_rank(B)
    rank_all = np.linalg.matrix_rank(np.vstack([B, chains]))
    print(f"\n[homology] torus 8x6 minus a face: genus {basis.genus}, {len(basis.loops)} loops + "
          f"{len(basis.boundary)} boundary loop of {len(basis.boundary[0])} edges; rank ∂₂ = "
          f"{rank_B}, with the loops {rank_all}")
    assert (basis.genus, len(basis.loops), len(basis.boundary)) == (1, 2, 1)
    assert len(basis.boundary[0]) == 3
    # an open surface's faces are independent; the two handles add 2, the boundary loop none
    # (it is the boundary of all faces together)
    assert rank_B == len(mesh.faces) and rank_all == rank_B + 2
    # the boundary loop runs along its face's orientation: it is −∂(removed face)
    removed = _face_boundaries(F[:1], index, len(edges)).toarray()[0]
    assert np.array_equal(chains[2], -removed)


def test_homology_with_parallel_dual_edges():
    # a square of two triangles (each has two edges on the one hole) and a two-triangle pillow
    # (its faces share all three edges): the dual graph has parallel edges
    square = Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]]), [[0, 1, 2], [0, 2, 3]])
    pillow = Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), [[0, 1, 2], [0, 2, 1]],
                  validate=False)
    b = homology_generators(square.topology)
    assert (len(b.loops), [len(c) for c in b.boundary]) == (0, [4])
    assert list(b.boundary[0]) in ([0, 1, 2, 3], [1, 2, 3, 0], [2, 3, 0, 1], [3, 0, 1, 2])
    p = homology_generators(pillow.topology)
    assert (p.genus, len(p.loops), len(p.boundary)) == (0, 0, 0)


def test_homology_refuses_several_components():
    V, F = icosphere(1)
    two = Mesh(np.vstack([V, V + 3.0]), np.vstack([F, F + len(V)]))
    with pytest.raises(MeshError, match="2 components"):
        homology_generators(two.topology)
    with pytest.raises(MeshError, match="2 components"):
        require_surface(two, "a spin transformation")
    with pytest.raises(MeshError, match="2 components"):
        spin_transform(two, np.zeros(two.n_vertices))


# -- 2. spin transformations of a torus ---------------------------------------------------------


def test_small_torus_against_dense_reference():
    V, F, _ = torus_grid(12, 8)
    mesh = Mesh(V, F)
    rho = 0.8 * np.sin(V[:, 0]) * np.cos(2 * V[:, 1]) + 0.3 * V[:, 2]
    out = spin_transform(mesh, rho)
    ref = ds.spin_transform(V, F, rho)
    vals = ref["eigenvalues"]
    err = np.max(np.abs(np.asarray(out.vertices) - ref["vertices"])) / np.ptp(V)
    # periods of the reference's edge form around the library's loops (vertex sequences)
    basis = homology_generators(mesh.topology)
    _, index = _edge_index(F)
    periods = np.array([_chain(c, index, len(ref["edges"])) @ ref["new_edges"] for c in basis.loops])
    lengths = np.array([np.abs(_chain(c, index, len(ref["edges"])))
                        @ np.linalg.norm(ref["new_edges"], axis=1) for c in basis.loops])
    defect = np.max(np.linalg.norm(periods, axis=1) / lengths)
    print(f"\n[torus dense] 96 V: vertices {err:.2e}; poisson residual {float(out.poisson_residual):.4f} "
          f"(dense {ref['poisson_residual']:.4f}); period defect {float(out.period_defect):.4e} "
          f"(dense {defect:.4e}); 4-fold spread {(vals[3] - vals[0]) / vals[0]:.1e}, gap {vals[4] / vals[0]:.2f}")
    assert (vals[3] - vals[0]) <= 1e-10 * vals[0] and vals[4] >= 1.05 * vals[0]
    assert err <= 1e-8
    assert abs(float(out.poisson_residual) - ref["poisson_residual"]) <= 1e-7 * ref["poisson_residual"]
    assert abs(float(out.period_defect) - defect) <= 1e-7 * defect
    assert defect > 1e-3  # a real closing defect: the unprojected ρ does not close up


def test_zero_rho_on_genus_one_is_the_identity():
    mesh = _bob()
    out = spin_transform(mesh, np.zeros(mesh.n_vertices))
    err = np.max(np.abs(np.asarray(out.vertices) - np.asarray(mesh.vertices)))
    print(f"\n[bob] rho = 0: max|f~ - f| = {err:.1e}, poisson {float(out.poisson_residual):.1e}, "
          f"period defect {float(out.period_defect):.1e}")
    assert err <= 1e-10
    assert float(out.poisson_residual) <= 1e-11 and float(out.period_defect) <= 1e-11


def test_period_jacobian_matches_finite_differences():
    V, F, _, mesh = _torus()
    cons = _torus_constraints()
    x, y, z = V.T
    d = np.cos(3 * y) * x + 0.2 * z
    h = 1e-4
    fd = (np.asarray(rho_periods(mesh, h * d)) - np.asarray(rho_periods(mesh, -h * d))).ravel() / (2 * h)
    jd = np.asarray(cons.period_jacobian @ d)
    err = np.max(np.abs(fd - jd)) / np.max(np.abs(fd))
    print(f"\n[closing] torus 960 V: |J d - FD| / |FD| = {err:.1e} (|FD| = {np.abs(fd).max():.3e}); "
          f"rank of the constraints {cons.rank} (4 + 6 expected)")
    assert err <= 1e-6
    assert cons.period_jacobian.shape == (6, mesh.n_vertices) and cons.rank == 10


def test_closing_projection_makes_the_periods_quadratic():
    V, F, _, mesh = _torus()
    cons = _torus_constraints()
    x, y, z = V.T
    base = np.sin(2 * x) * np.cos(y) + 0.5 * z
    rows = []
    for s in (0.1, 0.3):
        raw = spin_transform(mesh, s * base, normalize="none")
        proj = spin_transform(mesh, closing_projection(mesh, s * base, constraints=cons),
                              normalize="none")
        chord = spin_transform(mesh, closing_projection(mesh, s * base, constraints=cons,
                                                        max_steps=5), normalize="none")
        rows.append([float(r.period_defect) for r in (raw, proj, chord)]
                    + [float(proj.poisson_residual), float(raw.poisson_residual)])
    rows = np.array(rows)
    print(f"\n[closing] torus: scale 0.1 / 0.3 -> period defect raw {rows[:, 0]}, projected "
          f"{rows[:, 1]}, +chord {rows[:, 2]}; poisson residual projected {rows[:, 3]} vs raw "
          f"{rows[:, 4]}")
    raw_ratio, proj_ratio = rows[1, 0] / rows[0, 0], rows[1, 1] / rows[0, 1]
    assert 2.0 <= raw_ratio <= 4.5  # O(|ρ|): ×3
    assert 6.0 <= proj_ratio <= 12.0  # O(|ρ|²): ×9
    assert np.all(rows[:, 1] <= 0.02 * rows[:, 0])
    assert np.all(rows[:, 2] <= 1e-8)
    assert np.all(rows[:, 3] <= 0.1 * rows[:, 4])


def test_closing_projection_on_genus_zero_is_the_sphere_projection():
    V, F = icosphere(3, perturb=0.05, seed=3)
    mesh = Mesh(V, F)
    rho = np.sin(3 * V[:, 0]) + V[:, 1] ** 2
    got = np.asarray(closing_projection(mesh, rho))
    ref = ds.normalize_rho(V, F, rho, "vertex", "project")
    cons = closing_constraints(mesh)
    assert cons.rank == 4 and cons.period_jacobian.shape[0] == 0
    assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))
    assert np.max(np.abs(got - np.asarray(normalize_rho(mesh, rho, normalize="project")))) <= 1e-12


def test_closing_projection_validates_its_options():
    V, F = icosphere(2)
    mesh = Mesh(V, F)
    cons = closing_constraints(mesh)
    with pytest.raises(ValueError, match="max_steps must be a non-negative integer"):
        closing_projection(mesh, np.zeros(len(V)), constraints=cons, max_steps=-1)
    with pytest.raises(ValueError, match="constraints were built for rho_on='vertex'"):
        closing_projection(mesh, np.zeros(len(F)), rho_on="face", constraints=cons)
    with pytest.raises(ValueError, match="rho_on must be"):
        closing_constraints(mesh, rho_on="edge")
    with pytest.raises(MeshError, match="outward"):
        closing_constraints(Mesh(V, F[:, ::-1].copy()))
    # per-face potentials: the projection removes the M_F-projection on {1, face normals}
    rho_f = np.sin(3 * V[F].mean(1)[:, 0])
    got = np.asarray(closing_projection(mesh, rho_f, rho_on="face"))
    ref = ds.normalize_rho(V, F, rho_f, "face", "project")
    assert np.max(np.abs(got - ref)) <= 1e-12


def test_bob_closes_after_projection():
    mesh = _bob()
    V = np.asarray(mesh.vertices)
    rho = 1.5 * np.sin(5 * V[:, 0]) * np.cos(3 * V[:, 1])
    raw = spin_transform(mesh, rho)
    closed = spin_transform(mesh, closing_projection(mesh, rho, max_steps=4), normalize="none")
    print(f"\n[bob] period defect raw {float(raw.period_defect):.3e} -> projected + chord "
          f"{float(closed.period_defect):.2e}; poisson residual {float(raw.poisson_residual):.3e} "
          f"-> {float(closed.poisson_residual):.3e}")
    assert float(raw.period_defect) > 1e-2
    assert float(closed.period_defect) <= 1e-8
    assert np.isfinite(np.asarray(closed.vertices)).all()


# -- 3. flow-like steps: W toward the Clifford torus ---------------------------------------------


def test_willmore_of_round_sphere_and_clifford_torus():
    V, F = icosphere(4)
    w_sphere = willmore(Mesh(V, F))
    w_torus = willmore(_torus()[3])
    print(f"\n[willmore] icosphere(4): W/4π = {w_sphere / (4 * np.pi):.5f}; torus R/r=√2 40x24: "
          f"W/2π² = {w_torus / (2 * np.pi**2):.5f}")
    assert abs(w_sphere / (4 * np.pi) - 1) <= 2e-3
    assert abs(w_torus / (2 * np.pi**2) - 1) <= 0.02


@pytest.mark.slow
def test_curvature_steps_flow_the_bumpy_torus_to_the_clifford_torus():
    cur = _bumpy_torus()
    W = [willmore(cur)]
    defects = []
    for _ in range(6):
        rho = closing_projection(cur, -0.7 * mean_curvature(cur), max_steps=2)
        out = spin_transform(cur, rho, normalize="none")
        cur = out.mesh
        W.append(willmore(cur))
        defects.append(float(out.period_defect))
    W = np.array(W)
    target = 2 * np.pi**2
    print(f"\n[willmore] bumpy torus, 6 steps rho = -0.7 H (closing-projected): W/2π² = "
          f"{np.array2string(W / target, precision=4)}; period defects "
          f"{np.array2string(np.array(defects), precision=1)}")
    assert np.all(np.diff(W) < 0)
    assert W[0] / target > 1.5
    assert abs(W[-1] / target - 1) <= 0.01
    assert max(defects) <= 1e-2 and defects[-1] <= 1e-5


# -- 4. the flow itself on genus 1 (qsa_jax.flow.willmore_flow with the genus-g projection) -------


def test_willmore_flow_takes_the_bumpy_torus_to_the_clifford_torus():
    from qsa_jax.flow import willmore_flow

    start = _bumpy_torus()
    path = willmore_flow(start, max_steps=6, tol=None)
    W = np.asarray(path.willmore)
    target = 2 * np.pi**2
    defects = np.asarray(path.period_defect)
    print(f"\n[flow genus 1] W/2π² {np.array2string(W / target, precision=4)}; period defects "
          f"{np.array2string(defects, precision=1)}; tau {np.asarray(path.tau)}")
    assert W[0] == pytest.approx(willmore(start), rel=1e-12)
    assert np.all(np.diff(W) < 0) and W[0] / target > 1.5
    # the analytic minimum 2π², up to this grid's discretisation (the unbumped 40×24 torus: 0.988)
    assert abs(W[-1] / target - 1) <= 0.02
    assert abs(W[-1] / willmore(_torus()[3]) - 1) <= 0.02
    # the first (largest) step keeps a second-order period; later steps close to ~1e-7
    assert defects.shape == (path.steps,) and defects[0] <= 1e-2 and np.all(defects[1:] <= 1e-4)
    # the same first step with the genus-0 projection only leaves periods ~50× larger
    from qsa_jax.flow import _closing_projection

    tau0 = float(path.tau[0])
    rho0 = _closing_projection(start, -tau0 * mean_curvature(start))  # {1, N} only
    sphere_only = spin_transform(start, rho0, normalize="none", tol=1e-7, max_steps=1000)
    assert float(sphere_only.period_defect) > 20 * defects[0]


@pytest.mark.slow
def test_willmore_flow_on_bob_reports_small_period_defects():
    from qsa_jax.flow import willmore_flow

    path = willmore_flow(_bob(), max_steps=3, tol=None)
    W = np.asarray(path.willmore) / (2 * np.pi**2)
    defects = np.asarray(path.period_defect)
    print(f"\n[flow bob] W/2π² {np.array2string(W, precision=4)}; period defects "
          f"{np.array2string(defects, precision=1)}")
    assert np.all(np.diff(W) < 0)
    assert W[-1] > 1.0  # W ≥ 2π² for every torus (Marques–Neves): bob's class stays above
    assert W[-1] < 0.6 * W[0]
    assert np.all(defects <= 1e-2) and defects[-1] <= 1e-5
