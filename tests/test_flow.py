"""Curvature flow and the conformal shape space (qsa_jax.flow), against independent references:
the analytic W of a sphere, cMCF (benchmarks/_cmcf.py, SciPy), an independent eigensolver
(dirac_spectrum vs. LOBPCG), exact volumes, and a round trip through a known ρ."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from qsa_jax import Mesh, MeshError, spin_transform
from qsa_jax.cli import main
from qsa_jax.flow import (
    FlowError,
    FoldError,
    cmc_flow,
    decode,
    eigen_family,
    encode,
    from_sphere,
    interpolate,
    roundness,
    shape_path,
    to_sphere,
    willmore_energy,
    willmore_flow,
)
from qsa_jax.mesh import signed_volume, save_mesh

from conftest import REPO_ROOT, bumpy_mesh, icosphere


def _cmcf():
    spec = importlib.util.spec_from_file_location("_cmcf", REPO_ROOT / "benchmarks" / "_cmcf.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["_cmcf"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def bumpy():
    return bumpy_mesh()


@pytest.fixture(scope="module")
def flowed(bumpy):
    return willmore_flow(bumpy, max_steps=6, tol=None)


def test_willmore_energy_of_sphere_tends_to_4pi():
    # W = ∫ H² dA = 4π for every round sphere (H = 1/R, area 4πR²), independent of R
    errors = []
    for sub in (2, 3, 4):
        v, f = icosphere(sub, radius=3.0)
        errors.append(abs(float(willmore_energy(Mesh(v, f))) / (4 * np.pi) - 1))
    assert errors[2] < 2e-3
    assert errors[0] > errors[1] > errors[2]  # consistent discretisation
    v, f = icosphere(3)
    assert float(willmore_energy(Mesh(v, f))) == pytest.approx(
        float(willmore_energy(Mesh(3.0 * v, f))), rel=1e-12)


def test_roundness_measure():
    v, f = icosphere(3, radius=2.0)
    assert roundness(v + np.array([1.0, -2.0, 0.5])) < 1e-12
    v2 = v * np.array([1.0, 1.0, 1.01])
    # r = R(1 + ε cos²θ) to first order: best fit R(1 + ε/3), max deviation 2ε/3 at the poles
    assert roundness(v2) == pytest.approx(2 / 3 * 0.01, rel=0.05)


def test_flow_decreases_willmore_and_rounds(bumpy, flowed):
    w = np.asarray(flowed.willmore)
    assert flowed.steps == 6 and flowed.vertices.shape == (7, bumpy.n_vertices, 3)
    assert np.all(np.diff(w) < 0)  # monotone
    r = np.asarray(flowed.roundness)
    assert r[0] > 0.05 and r[-1] < 0.2 * r[0]
    assert abs(w[-1] / (4 * np.pi) - 1) < abs(w[0] / (4 * np.pi) - 1) / 5
    # conformal: the angles move far less than the shape; triangles do not degenerate
    assert float(flowed.angle_distortion_mean[-1]) < 5.0
    assert float(flowed.min_angle[-1]) > 0.5 * float(flowed.min_angle[0])
    assert np.all(np.asarray(flowed.residual) < 0.05)
    assert np.all(np.asarray(flowed.period_defect) == 0.0)  # a sphere has no cycles
    # area preserved (the default): the spin's placement keeps the input's total area
    from qsa_jax.geometry import face_areas
    a0 = float(face_areas(bumpy).sum())
    assert float(face_areas(flowed.mesh).sum()) == pytest.approx(a0, rel=1e-12)


def test_flow_agrees_with_cmcf_on_the_sphere(bumpy, flowed):
    cm = _cmcf().cmcf(np.asarray(bumpy.vertices), bumpy.faces, delta=1e-2, max_steps=60)
    r_cm = cm["roundness"][-1]
    r_fl = float(flowed.roundness[-1])
    assert r_cm < 0.02 and r_fl < 0.02
    # both are conformal maps to a sphere with the same centroid: directions agree up to a
    # rotation and a small Möbius part
    from qsa_jax.fit import procrustes_align

    def directions(x):
        x = np.asarray(x) - np.mean(x, axis=0)
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    a, b = directions(flowed.vertices[-1]), directions(cm["vertices"][-1])
    aligned, _ = procrustes_align(a, b, np.ones(len(a)))
    assert float(np.max(np.linalg.norm(np.asarray(aligned) - b, axis=1))) < 0.15


def test_preserve_volume(bumpy):
    path = willmore_flow(bumpy, max_steps=2, tol=None, preserve="volume")
    assert signed_volume(path.mesh) == pytest.approx(signed_volume(bumpy), rel=1e-10)


def test_fixed_region_keeps_its_shape_better(bumpy):
    from qsa_jax.fit import procrustes_align

    fixed = np.asarray(bumpy.vertices)[:, 2] > 0.6
    patch = np.flatnonzero(fixed)

    def patch_change(path):
        x0, x1 = np.asarray(bumpy.vertices)[patch], np.asarray(path.vertices[-1])[patch]
        aligned, _ = procrustes_align(x1, x0, np.ones(len(patch)))
        return float(np.sqrt(np.mean(np.sum((np.asarray(aligned) - x0) ** 2, axis=1))))

    free_path = willmore_flow(bumpy, max_steps=2, tol=None)
    fixed_path = cmc_flow(bumpy, max_steps=2, fixed=fixed)
    # measured: 0.62 of the free flow's change (λ still rotates and scales the patch unevenly)
    assert patch_change(fixed_path) < 0.75 * patch_change(free_path)
    fixed_w = willmore_flow(bumpy, max_steps=2, tol=None, fixed=patch)  # indices work too
    assert patch_change(fixed_w) < 0.75 * patch_change(free_path)


def test_to_sphere_reports_and_strict(bumpy):
    with pytest.warns(RuntimeWarning, match="roundness"):
        s = to_sphere(bumpy, max_steps=2, project_at=None)
    assert not s.converged and not s.projected
    assert s.roundness == pytest.approx(roundness(s.vertices))
    assert s.willmore_excess == pytest.approx(
        float(willmore_energy(s.mesh)) / (4 * np.pi) - 1, rel=1e-12)
    with pytest.raises(FlowError, match="roundness"):
        to_sphere(bumpy, max_steps=1, strict=True, project_at=1e-3)
    loose = to_sphere(bumpy, max_steps=10, round_tol=0.02, project_at=None)
    assert loose.converged and loose.roundness <= 0.02 and loose.path.steps < 10


def _sphere_fit(x):
    """Geometric least-squares sphere (scipy), independent of flow.roundness' algebraic fit."""
    from scipy.optimize import least_squares

    c0 = x.mean(axis=0)
    p0 = np.append(c0, np.linalg.norm(x - c0, axis=1).mean())
    fit = least_squares(lambda p: np.linalg.norm(x - p[:3], axis=1) - p[3], p0, xtol=1e-15,
                        ftol=1e-15, gtol=1e-15)
    c, r = fit.x[:3], fit.x[3]
    return float(np.max(np.abs(np.linalg.norm(x - c, axis=1) - r)) / r)


def _angle_change(a, b):
    from qsa_jax.geometry import corner_angles

    return np.degrees(np.abs(np.asarray(corner_angles(a)) - np.asarray(corner_angles(b))))


def test_to_sphere_is_round_to_1e4():
    s = to_sphere(bumpy_mesh(3), max_steps=10)
    flow_only = s.path.mesh
    assert s.converged and s.projected and s.steps <= 10
    assert s.flow_roundness > 1e-3  # the flow alone stalls: the projection does the last step
    assert _sphere_fit(np.asarray(s.vertices)) <= 1e-4
    # the projection is almost free in angles: measured 0.03° mean on this mesh
    change = _angle_change(s.mesh, flow_only)
    assert change.mean() == pytest.approx(s.angle_change_mean, rel=1e-9)
    assert change.mean() < 0.1 and change.max() < 2.0
    # and W/4π − 1 of the round mesh is its discretisation error, small (icosphere(3): ~4e-3)
    assert abs(s.willmore_excess) < 1e-2


def test_sphere_projection_solvers():
    from qsa_jax.flow import sphere_projection

    # a mesh on a sphere is a fixed point of both
    v, f = icosphere(3, radius=2.0)
    on = Mesh(v + 1.0, f)
    for solver in ("radial", "dirichlet"):
        p = sphere_projection(on, solver=solver)
        assert np.max(np.abs(np.asarray(p.vertices) - np.asarray(on.vertices))) < 1e-10
    # a nearly round mesh: both put it on the sphere; the Dirichlet one minimises the cotangent
    # energy of the displacement, so it is below the radial one's (SciPy cotangent matrix)
    near = willmore_flow(bumpy_mesh(2), max_steps=4, tol=None).mesh
    cm = _cmcf()
    C = cm.cotan_matrix(np.asarray(near.vertices), np.asarray(near.faces))
    energies = {}
    for solver in ("radial", "dirichlet"):
        p = sphere_projection(near, solver=solver)
        y = np.asarray(p.vertices)
        assert _sphere_fit(y) < 1e-12
        d = y - np.asarray(near.vertices)
        energies[solver] = float(np.sum(d * (C @ d)))
    assert p.converged and p.steps <= 10
    assert energies["dirichlet"] < energies["radial"]
    with pytest.raises(ValueError, match="solver"):
        sphere_projection(near, solver="snap")


@pytest.fixture(scope="module")
def sphere_mesh():
    v, f = icosphere(2)
    return Mesh(v, f)


def test_encode_decode_round_trip(sphere_mesh):
    # a spin transformation of the sphere is encoded exactly: Newton recovers ρ, and the
    # decoded mesh (with the stored similarity) is the input to ≤ 1e-9
    x, y, z = np.asarray(sphere_mesh.vertices).T
    rho_true = 2.0 * np.sin(2 * x) * y
    target = spin_transform(sphere_mesh, rho_true).mesh
    # move it: the encoding must absorb a similarity
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    target = target.with_vertices(1.7 * np.asarray(target.vertices) @ rot.T + [1.0, 2.0, -3.0])
    enc = encode(target, sphere=sphere_mesh, solver="fixed")
    assert enc.solver == "newton"
    err = np.max(np.linalg.norm(np.asarray(decode(enc)) - np.asarray(target.vertices), axis=1))
    assert err <= 1e-9 * 1.7
    assert enc.max_error <= 1e-9
    rho_mean = rho_true - np.average(rho_true, weights=np.asarray(
        __import__("qsa_jax").geometry.vertex_areas(sphere_mesh)))
    assert np.max(np.abs(np.asarray(enc.rho) - rho_mean)) < 1e-7


def test_shape_space_paths_and_family(sphere_mesh):
    x, y, z = np.asarray(sphere_mesh.vertices).T
    ra, rb = 2.0 * np.sin(2 * x) * y, 1.5 * z * x
    a = spin_transform(sphere_mesh, ra).mesh
    b = spin_transform(sphere_mesh, rb).mesh
    ea = encode(a, sphere=sphere_mesh, solver="fixed")
    eb = encode(b, sphere=sphere_mesh, solver="fixed")
    frames = np.asarray(interpolate(ea, eb, [0.0, 0.5, 1.0]))
    assert np.allclose(frames[0], from_sphere(sphere_mesh, ea.rho).vertices, atol=1e-12)
    mid = spin_transform(sphere_mesh, 0.5 * (np.asarray(ea.rho) + np.asarray(eb.rho))).vertices
    assert np.allclose(frames[1], mid, atol=1e-9)
    path = np.asarray(shape_path(sphere_mesh, ea.rho, [0.0, 1.0]))
    assert np.allclose(path[0], sphere_mesh.vertices, atol=1e-9)  # ρ = 0 gives the input
    # Fig. 3.3 family: member 0 is the spin transformation itself (independent eigensolvers)
    fam = eigen_family(sphere_mesh, ea.rho, k=3)
    spin = from_sphere(sphere_mesh, ea.rho)
    assert float(fam.eigenvalues[0]) == pytest.approx(float(spin.eigenvalue), rel=1e-7)
    assert np.allclose(np.asarray(fam.vertices[0]), np.asarray(spin.vertices), atol=1e-6)
    assert np.all(np.diff(np.asarray(fam.eigenvalues)) > 0)
    assert float(fam.residual[1]) > float(fam.residual[0])
    other = encode(a, sphere=bumpy_mesh(), solver="fixed")
    with pytest.raises(MeshError, match="same sphere"):
        interpolate(ea, other, [0.5])


def test_named_errors(bumpy, tmp_path):
    import trimesh

    torus = trimesh.creation.torus(1.0, 0.3)
    with pytest.raises(MeshError, match="genus"):  # the flow takes any genus, to_sphere not
        to_sphere(Mesh(torus.vertices, torus.faces))
    with pytest.raises(ValueError, match="fixed"):
        willmore_flow(Mesh(torus.vertices, torus.faces), fixed=[0])
    open_faces = np.asarray(bumpy.faces)[1:]  # one triangle removed: a hole
    with pytest.raises(MeshError, match="boundary"):
        willmore_flow(Mesh(np.asarray(bumpy.vertices), open_faces))
    with pytest.raises(ValueError, match="project_at"):
        to_sphere(bumpy, project_at=0.0)
    with pytest.raises(ValueError, match="solver"):
        to_sphere(bumpy, solver="snap")
    with pytest.raises(ValueError, match="tau"):
        willmore_flow(bumpy, tau=-1.0)
    with pytest.raises(ValueError, match="preserve"):
        willmore_flow(bumpy, preserve="mass")
    with pytest.raises(ValueError, match="fixed"):
        willmore_flow(bumpy, fixed=np.ones(bumpy.n_vertices, bool))
    # a huge fixed step folds the mesh: a named error, never NaN
    with pytest.raises(FoldError, match="step 1"):
        willmore_flow(bumpy, tau=40.0, adaptive=False, tol=None, max_steps=1)


def test_adaptive_tau_backs_off(bumpy):
    lines = []
    path = willmore_flow(bumpy, tau=40.0, tol=None, max_steps=2, progress=lines.append)
    assert path.rejected >= 1 and float(path.tau[0]) < 40.0
    assert any("rejected" in l for l in lines) and len(lines) == path.steps + path.rejected
    assert np.all(np.diff(np.asarray(path.willmore)) < 0)


def test_cli_flow(tmp_path, bumpy):
    src = tmp_path / "bumpy.obj"
    save_mesh(src, bumpy)
    out, png = tmp_path / "round.obj", tmp_path / "strip.png"
    assert main(["flow", str(src), "-o", str(out), "--steps", "2", "--png", str(png)]) == 0
    from qsa_jax import load_mesh

    result = load_mesh(out)
    assert roundness(result.vertices) < roundness(bumpy.vertices)
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[1] > 2 * img.shape[0]  # a strip of frames
    assert main(["flow", str(src), "-o", str(out)]) == 2  # exists, no --overwrite
    with pytest.raises(SystemExit) as usage:  # validated by argparse: one line, status 2
        main(["flow", str(src), "-o", str(tmp_path / "x.obj"), "--tau", "-1"])
    assert usage.value.code == 2
    assert not (tmp_path / "x.obj").exists()


@pytest.mark.slow
def test_spot_round_to_1e4_in_10_steps():
    from conftest import load_shared

    spot = load_shared("crane_spot.obj")
    s = to_sphere(spot, max_steps=10)
    assert s.converged and s.steps <= 10  # measured: 4 flow steps + the projection
    assert _sphere_fit(np.asarray(s.vertices)) <= 1e-4
    assert s.angle_change_mean < 0.1  # measured 0.02°
    assert np.all(np.diff(np.asarray(s.path.willmore)) < 0)


@pytest.mark.slow
def test_bunny_round_to_1e4_in_10_steps():
    """The ears' residual grows faster than linearly in τ, so doubling τ is rejected there; the
    retry lands between the last accepted τ and the rejected one instead of back at the last
    (measured: 9 flow steps + the projection, 3 rejections; halving took 10 + 1, 7)."""
    from conftest import load_shared

    bunny = load_shared("stanford_bunny_closed.off")
    s = to_sphere(bunny, max_steps=10)
    assert s.converged and s.steps <= 10
    assert _sphere_fit(np.asarray(s.vertices)) <= 1e-4
    assert np.all(np.diff(np.asarray(s.path.willmore)) < 0)
    tau = np.asarray(s.path.tau)
    # a retried τ: neither the start 0.25 nor a power-of-two multiple of it
    assert np.any(np.abs(np.log2(tau / tau[0]) - np.round(np.log2(tau / tau[0]))) > 0.05)
    assert s.path.rejected < 7


@pytest.mark.slow
def test_spot_rounder_in_10_steps_than_cmcf_in_40():
    from conftest import load_shared

    spot = load_shared("crane_spot.obj")
    path = willmore_flow(spot, max_steps=10, tol=None)
    cm = _cmcf().cmcf(np.asarray(spot.vertices), spot.faces, delta=1e-2, max_steps=40)
    assert np.all(np.diff(np.asarray(path.willmore)) < 0)
    assert float(path.roundness[-1]) < 0.01
    assert float(path.roundness[-1]) < cm["roundness"][-1]
    assert float(path.angle_distortion_mean[-1]) < 5.0
    assert float(path.min_angle[-1]) > 0.9 * float(path.min_angle[0])


def test_area_ratio_and_crowding_error(bumpy, flowed):
    cm = _cmcf()
    for k in (0, len(flowed.area_ratio) - 1):
        a = cm.mass_diagonal(np.asarray(flowed.vertices[k]), np.asarray(bumpy.faces))
        assert float(flowed.area_ratio[k]) == pytest.approx(a.max() / a.min(), rel=1e-10)
    limit = 0.999 * float(flowed.area_ratio[1])  # just below what step 1 reaches
    with pytest.raises(FlowError, match="crowd"):
        willmore_flow(bumpy, max_steps=1, tol=None, max_area_ratio=limit)
    with pytest.raises(ValueError, match="max_area_ratio"):
        willmore_flow(bumpy, max_area_ratio=0.5)


@pytest.mark.slow
def test_wolf0_stops_with_a_crowding_error():
    from conftest import load_shared

    wolf = load_shared("tosca_wolf0.off")
    # measured: vertex areas span 1.5e3 in the input, 5e6, 8e10, 1.6e13, 2.8e14, 1.7e15 after
    # steps 1..5 (most of the body shrinks); step 4 or 5 trips the default limit 1e15
    with pytest.raises(FlowError, match="step [3-6] would crowd"):
        willmore_flow(wolf, max_steps=10, tol=None)
