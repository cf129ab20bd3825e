"""Spin transformations of surfaces with boundary: natural boundary conditions (issue 12).

References, independent of the code under test:

* ``tests/_dense_spin.py`` on an open spherical cap: E = A† M_F A by sparse products on the open
  mesh, dense eigh, libigl's ``cotmatrix`` (which is the open-mesh, Neumann Laplacian);
* the natural boundary conditions themselves: the gradients of the two energies the pipeline
  minimises — the Rayleigh quotient of E and the Poisson least squares of Eq. 4.7 — vanish at the
  boundary vertices too (computed here densely);
* Thm 3.2 (|df̃|² = |λ|⁴ |df|²) on boundary and interior faces of real scans;
* the closing projection on the TOSCA cat (2 holes), as in tests/test_genus.py.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import icosphere, load_shared

import _dense_spin as ds
import qsa_jax  # noqa: F401  (float64)
from qsa_jax import quaternion as quat
from qsa_jax._closing import closing_projection
from qsa_jax.geometry import face_areas
from qsa_jax.mesh import Mesh, MeshError, homology_generators
from qsa_jax.spin import spin_transform


def open_cap(level: int, cut: float = 0.6):
    """An icosphere with the faces whose centroid has z ≥ cut removed: a disc, one boundary loop."""
    V, F = icosphere(level)
    F = F[V[F].mean(1)[:, 2] < cut]
    used = np.unique(F)
    new = np.full(len(V), -1)
    new[used] = np.arange(used.size)
    return V[used], new[F]


@functools.lru_cache(maxsize=None)
def _scan(name):
    raw = load_shared(name)
    V = np.asarray(raw.vertices)
    V = (V - V.mean(0)) / np.ptp(V, axis=0).max()
    return Mesh(V, raw.topology)


def _conformal_law(mesh, out):
    """Mean |Ã/A ÷ c|λ|⁴ − 1| on boundary faces and on the others (c: the median ratio)."""
    on_boundary = np.zeros(mesh.n_vertices, bool)
    on_boundary[np.concatenate(mesh.topology.boundary_loops)] = True
    boundary_face = on_boundary[mesh.faces].any(1)
    ratio = np.asarray(face_areas(out.mesh) / face_areas(mesh))
    lam4 = np.asarray(jnp.mean(quat.squared_norm(out.lam)[mesh.faces] ** 2, axis=1))
    rel = np.abs(ratio / (np.median(ratio / lam4) * lam4) - 1)
    return rel[boundary_face].mean(), rel[~boundary_face].mean()


def test_open_cap_against_dense_reference_and_natural_conditions():
    V, F = open_cap(3)
    mesh = Mesh(V, F)
    rho = 2.0 * np.sin(3 * V[:, 0]) * np.cos(2 * V[:, 1])
    out = spin_transform(mesh, rho, placement="none")
    ref = ds.spin_transform(V, F, rho, placement="none")
    err = np.max(np.abs(np.asarray(out.vertices) - ref["vertices"]))
    boundary = mesh.topology.boundary_loops[0]
    # natural conditions, checked densely on the boundary rows:
    # (1) the Rayleigh quotient's gradient (E − γ M) λ vanishes there
    E = ds.spin_matrix(V, F, np.asarray(out.rho))
    m = ds.vertex_areas(V, F)
    lam = np.asarray(out.lam).ravel()
    eig_rows = (E @ lam - float(out.eigenvalue) * np.repeat(m, 4) * lam).reshape(-1, 4)
    eig_scale = np.abs(E @ lam).max()
    # (2) the Poisson energy's gradient Gᵀ W (G f̃ − ẽ) vanishes there
    import igl

    L = igl.cotmatrix(np.ascontiguousarray(V), np.ascontiguousarray(F, dtype=np.int64)).tocsr()
    edges, new_edges = ref["edges"], ref["new_edges"]
    w = np.asarray(L[edges[:, 0], edges[:, 1]]).ravel()
    f = np.asarray(out.vertices)
    defect = w[:, None] * (f[edges[:, 1]] - f[edges[:, 0]] - new_edges)
    grad = np.zeros_like(f)
    np.add.at(grad, edges[:, 1], defect)
    np.add.at(grad, edges[:, 0], -defect)
    grad_scale = np.abs(w[:, None] * new_edges).max()
    vals = ref["eigenvalues"]
    print(f"\n[boundary] open cap ({mesh.n_vertices} V, boundary of {len(boundary)} edges): vertices "
          f"vs dense {err:.1e}; boundary rows: |(E − γM)λ| {np.abs(eig_rows[boundary]).max() / eig_scale:.1e}, "
          f"|∇ Poisson energy| {np.abs(grad[boundary]).max() / grad_scale:.1e}; γ = {vals[0]:.3e}, "
          f"γ₅/γ₁ = {vals[4] / vals[0]:.2f}; poisson residual {float(out.poisson_residual):.2e}, "
          f"period defect {float(out.period_defect):.2e}")
    assert (vals[3] - vals[0]) <= 1e-10 * vals[0] and vals[4] >= 1.05 * vals[0]
    assert err <= 1e-9
    assert np.abs(eig_rows[boundary]).max() <= 1e-8 * eig_scale
    assert np.abs(grad[boundary]).max() <= 1e-9 * grad_scale
    # one boundary loop of a disc: its period is the sum of the face circulations, not zero
    assert homology_generators(mesh.topology).n_cycles == 1
    assert 1e-4 < float(out.period_defect) < 0.1


def test_open_cap_eigenvalue_vanishes_under_refinement():
    # With boundary, (D − ρ)λ = 0 has infinitely many solutions in the smooth setting; the
    # discrete smallest eigenvalue tends to 0 like h² (closed: it tends to a positive limit).
    gammas = []
    for level in (2, 3, 4):
        V, F = open_cap(level)
        rho = 2.0 * np.sin(3 * V[:, 0]) * np.cos(2 * V[:, 1])
        gammas.append(float(spin_transform(Mesh(V, F), rho).eigenvalue))
    ratios = np.array(gammas[:-1]) / np.array(gammas[1:])
    print(f"\n[boundary] open cap levels 2-4: γ = {np.array2string(np.array(gammas), precision=3)}, "
          f"successive ratios {np.array2string(ratios, precision=2)} (h² predicts 4)")
    assert np.all((ratios > 3.0) & (ratios < 5.0))


@pytest.mark.slow
def test_open_bunny_scan():
    mesh = _scan("stanford_bunny_open.obj")
    t = mesh.topology
    V = np.asarray(mesh.vertices)
    zero = spin_transform(mesh, np.zeros(mesh.n_vertices))
    out = spin_transform(mesh, 1.0 * np.sin(5 * V[:, 0]) * np.cos(3 * V[:, 1]))
    boundary_err, interior_err = _conformal_law(mesh, out)
    print(f"\n[boundary] open bunny ({mesh.n_vertices} V, {len(t.boundary_loops)} holes): rho = 0 "
          f"max|f~ - f| = {float(jnp.max(jnp.abs(zero.vertices - mesh.vertices))):.1e}; smooth rho: "
          f"{int(out.steps)} iterations, residual {float(out.residual):.1e}, poisson "
          f"{float(out.poisson_residual):.3e}, period defect {float(out.period_defect):.3e}; "
          f"|Ã/A ÷ |λ|⁴ − 1| boundary faces {boundary_err:.2e}, interior {interior_err:.2e}")
    assert (mesh.n_vertices, len(t.boundary_loops), t.genus) == (34834, 5, 0)
    assert float(jnp.max(jnp.abs(zero.vertices - mesh.vertices))) <= 1e-10
    assert np.isfinite(np.asarray(out.vertices)).all() and float(out.residual) <= 1e-10
    assert float(out.poisson_residual) < 0.1 and 0 < float(out.period_defect) < 1.0
    assert interior_err <= 0.05 and boundary_err <= 0.5


@pytest.mark.slow
def test_tosca_cat_closes_around_its_holes():
    mesh = _scan("tosca_cat0.off")
    V = np.asarray(mesh.vertices)
    rho = 2.0 * np.sin(5 * V[:, 0]) * np.cos(3 * V[:, 1])
    raw = spin_transform(mesh, rho)
    closed = spin_transform(mesh, closing_projection(mesh, rho, max_steps=3), normalize="none")
    b_raw, i_raw = _conformal_law(mesh, raw)
    b_closed, i_closed = _conformal_law(mesh, closed)
    print(f"\n[boundary] tosca cat (2 holes of 38 edges): period defect {float(raw.period_defect):.2e}"
          f" -> {float(closed.period_defect):.2e} after the closing projection; poisson residual "
          f"{float(raw.poisson_residual):.2e} -> {float(closed.poisson_residual):.2e}; Thm 3.2 "
          f"misfit boundary/interior faces {b_raw:.1e}/{i_raw:.1e} -> {b_closed:.1e}/{i_closed:.1e}")
    assert [len(c) for c in homology_generators(mesh.topology).boundary] == [38, 38]
    assert float(raw.period_defect) > 1e-3
    assert float(closed.period_defect) <= 1e-5
    assert float(closed.poisson_residual) < float(raw.poisson_residual)


def test_features_that_need_a_sphere_still_refuse():
    from qsa_jax.fit import fit_curvature_potential
    from qsa_jax.aiap import aiap_spin_transform
    from qsa_jax.verify import spin_pair

    V, F = icosphere(1)
    opened = Mesh(V, F[1:])
    bob = load_shared("crane_bob.obj")
    for mesh, reason in ((opened, "1 boundary loops"), (bob, "genus is 1")):
        zero = np.zeros(mesh.n_vertices)
        for call in (lambda: fit_curvature_potential(mesh, mesh),
                     lambda: spin_pair(mesh, zero)):
            with pytest.raises(MeshError, match=reason):
                call()
    # AIAP takes holes (test_aiap.py::test_open_surface_aiap_identity_and_isometry), not handles
    with pytest.raises(MeshError, match="genus is 1"):
        aiap_spin_transform(bob, np.zeros(bob.n_vertices))


def test_cli_spin_reports_the_closing_defect(tmp_path, capsys):
    from qsa_jax.cli import main
    from qsa_jax.mesh import load_mesh, save_mesh

    V, F = open_cap(2)
    source = tmp_path / "cap.obj"
    save_mesh(source, Mesh(V, F))
    out = tmp_path / "spun.obj"
    assert main(["spin", str(source), "--rho", "sin(3*x)", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    line = next(l for l in printed.splitlines() if l.startswith("closing defect"))
    expected = spin_transform(Mesh(V, F), np.sin(3 * V[:, 0]))
    assert "0 handle and 1 boundary loops" in line
    assert float(line.split()[2]) == pytest.approx(float(expected.period_defect), rel=1e-3)
    written = load_mesh(out)
    assert np.max(np.abs(np.asarray(written.vertices) - np.asarray(expected.vertices))) <= 1e-9

