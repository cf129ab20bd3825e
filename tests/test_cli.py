"""The ``qsa`` command line: outputs against the library, one-line errors with exit status 2,
and inputs never overwritten."""

from __future__ import annotations

import hashlib
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from qsa_jax import geometry
from qsa_jax.cli import evaluate_expression, main
from qsa_jax.mesh import Mesh, load_mesh, mesh_info, save_mesh


@pytest.fixture
def sphere_file(tmp_path):
    s = trimesh.creation.icosphere(3)
    path = tmp_path / "sphere.obj"
    save_mesh(path, Mesh(s.vertices * 1.7, s.faces))
    return path


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_info_prints_topology(sphere_file, capsys):
    assert main(["info", str(sphere_file)]) == 0
    out = capsys.readouterr().out
    info = mesh_info(load_mesh(sphere_file))
    assert f"vertices      {info.n_vertices}" in out
    assert "genus         0" in out and "outward" in out
    assert abs(float(out.split("area")[1].split()[0]) - 4 * np.pi * 1.7**2) < 0.02 * 4 * np.pi * 1.7**2


def test_curvature_file_matches_library(sphere_file, tmp_path, capsys):
    out = tmp_path / "h.txt"
    assert main(["curvature", str(sphere_file), "-o", str(out)]) == 0
    mesh = load_mesh(sphere_file)
    np.testing.assert_allclose(np.loadtxt(out), np.asarray(geometry.mean_curvature(mesh)), rtol=1e-15)
    half = tmp_path / "hd.npy"
    assert main(["curvature", str(sphere_file), "-o", str(half), "--half-density"]) == 0
    np.testing.assert_allclose(np.load(half),
                               np.asarray(geometry.mean_curvature_half_density(mesh)), rtol=1e-15)


def test_errors_are_one_line_with_status_2(sphere_file, tmp_path, capsys):
    before = _digest(sphere_file)
    cases = [
        ["info", str(tmp_path / "missing.obj")],
        ["curvature", str(sphere_file), "-o", str(sphere_file)],  # would replace the input
        ["curvature", str(sphere_file), "-o", str(sphere_file), "--overwrite"],
        ["spin", str(sphere_file), "--rho", "__import__('os')", "-o", str(tmp_path / "a.obj")],
        ["spin", str(sphere_file), "--rho", "sin(x", "-o", str(tmp_path / "a.obj")],
        ["spin", str(sphere_file), "--rho", "log(x - 10)", "-o", str(tmp_path / "a.obj")],
    ]
    # unreadable fit targets: a missing cloud, a two-column cloud, a PLY that is not one
    (tmp_path / "two.xyz").write_text("1 2\n3 4\n")
    (tmp_path / "bad.ply").write_text("not a ply file\n")
    for name in ("missing.xyz", "two.xyz", "bad.ply"):
        cases.append(["fit", str(sphere_file), str(tmp_path / name), "--loss", "chamfer",
                      "-o", str(tmp_path / "rho.txt")])
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith(f"qsa {argv[0]}: error:"), err
        if argv[0] == "fit":  # the message names the file it could not read
            assert argv[2] in err[-1], err
    assert _digest(sphere_file) == before


def test_wrong_rho_length_and_open_mesh(tmp_path, capsys):
    s = trimesh.creation.icosphere(2)
    closed = tmp_path / "s.obj"
    save_mesh(closed, Mesh(s.vertices, s.faces))
    rho = tmp_path / "rho.txt"
    np.savetxt(rho, np.zeros(7))
    assert main(["spin", str(closed), "--rho", str(rho), "-o", str(tmp_path / "o.obj")]) == 2
    assert "7" in capsys.readouterr().err
    two = tmp_path / "two.obj"
    save_mesh(two, Mesh(np.vstack([s.vertices, s.vertices + 3.0]),
                        np.vstack([s.faces, s.faces + len(s.vertices)])))
    assert main(["spin", str(two), "--rho", "x", "-o", str(tmp_path / "o.obj")]) == 2
    assert "2 components" in capsys.readouterr().err


def test_spin_writes_the_library_result(sphere_file, tmp_path, capsys):
    from qsa_jax.spin import spin_transform

    out = tmp_path / "spun.obj"
    expr = "2*sin(2*x)*cos(y)"
    assert main(["spin", str(sphere_file), "--rho", expr, "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "iterations" in text and "time per stage" in text
    mesh = load_mesh(sphere_file)
    expected = spin_transform(mesh, evaluate_expression(expr, np.asarray(mesh.vertices))).vertices
    np.testing.assert_allclose(np.asarray(load_mesh(out).vertices), np.asarray(expected),
                               atol=1e-9 * 1.7)
    # an existing output is kept unless --overwrite
    assert main(["spin", str(sphere_file), "--rho", expr, "-o", str(out)]) == 2


def test_expression_is_evaluated_exactly_and_safely():
    p = np.random.default_rng(0).standard_normal((50, 3))
    np.testing.assert_array_equal(evaluate_expression("4*sin(5*x)*sin(5*y)*sin(5*z)", p),
                                  4 * np.sin(5 * p[:, 0]) * np.sin(5 * p[:, 1]) * np.sin(5 * p[:, 2]))
    np.testing.assert_array_equal(evaluate_expression("2", p), np.full(50, 2.0))
    for bad in ["x.__class__", "open('f')", "[x for x in y]", "lambda: 1", "exp(1000*x)"]:
        with pytest.raises(ValueError):
            evaluate_expression(bad, p)


def test_demo_console_script(tmp_path):
    """`qsa demo` as installed (the README's demo command runs it)."""
    proc = subprocess.run([sys.executable, "-m", "qsa_jax.cli", "demo", "--output-dir",
                           str(tmp_path), "--subdivisions", "3"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    residual = float(proc.stdout.split("relative residual")[1].split(",")[0])
    assert residual <= 1e-10
    spun = load_mesh(tmp_path / "demo_spin.obj")
    assert spun.n_vertices == 642
    assert (tmp_path / "demo_spin.png").stat().st_size > 10_000


def test_fit_round_trip_from_files(sphere_file, tmp_path, capsys):
    """``qsa fit``: ρ from two mesh files, against the ρ that made the target."""
    from qsa_jax.spin import spin_transform

    target = tmp_path / "target.obj"
    expr = "sin(2*x)*cos(3*y) + 0.5*z"
    assert main(["spin", str(sphere_file), "--rho", expr, "-o", str(target)]) == 0
    digests = _digest(sphere_file), _digest(target)
    capsys.readouterr()
    rho_out, mesh_out = tmp_path / "rho.txt", tmp_path / "fitted.obj"
    assert main(["fit", str(sphere_file), str(target), "-o", str(rho_out),
                 "--out-mesh", str(mesh_out)]) == 0
    captured = capsys.readouterr()
    assert "evaluation" in captured.err  # per-step progress
    summary = captured.out.strip().splitlines()[-1]
    distance = float(summary.split("distance to target ")[1].split()[0])
    print(summary)
    assert summary.startswith("newton:") and distance < 1e-6
    mesh = load_mesh(sphere_file)
    rho_true = spin_transform(mesh, evaluate_expression(expr, np.asarray(mesh.vertices))).rho
    np.testing.assert_allclose(np.loadtxt(rho_out), np.asarray(rho_true), atol=1e-6)
    np.testing.assert_allclose(np.asarray(load_mesh(mesh_out).vertices),
                               np.asarray(load_mesh(target).vertices), atol=1e-6)
    assert (_digest(sphere_file), _digest(target)) == digests
    # a different connectivity: one error line, status 2, and no output file
    other = tmp_path / "other.obj"
    s = trimesh.creation.icosphere(2)
    save_mesh(other, Mesh(s.vertices, s.faces))
    assert main(["fit", str(sphere_file), str(other), "-o", str(tmp_path / "r2.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("qsa fit: error:") and "same connectivity" in err[-1]
    assert not (tmp_path / "r2.txt").exists()


def _start_chamfer(sphere, points):
    """The Chamfer value of the unit sphere posed by centroid and radius onto the cloud
    (trimesh proximity; the fit starts from ρ = 0 there)."""
    c = points.mean(0)
    r = np.sqrt(np.mean(np.sum((points - c) ** 2, axis=1)))
    v = c + sphere.vertices * r / np.sqrt(np.mean(np.sum(sphere.vertices**2, axis=1)))
    e = trimesh.proximity.closest_point(trimesh.Trimesh(v, sphere.faces, process=False), points)[1]
    d = np.min(np.linalg.norm(v[:, None] - points[None], axis=2), axis=1)
    return 0.5 * (0.5 * np.mean(d**2) + 0.5 * np.mean(e**2)) / r**2


def test_fit_to_a_point_file_with_the_chamfer_loss(sphere_file, tmp_path, capsys):
    """``qsa fit SOURCE cloud.xyz|cloud.ply --loss chamfer`` (the ICP loop) end to end; bad point
    files give one error line. The printed distance is checked against the written mesh by
    trimesh proximity and a dense nearest-point search."""
    s = trimesh.creation.icosphere(3)
    x, y, _ = s.vertices.T
    bumpy = s.vertices * (1 + 0.1 * np.sin(3 * x) * np.cos(2 * y))[:, None]
    points = trimesh.sample.sample_surface(trimesh.Trimesh(bumpy, s.faces), 1500, seed=1)[0]
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, points)
    ply = tmp_path / "cloud.ply"
    trimesh.PointCloud(points).export(ply)
    for path, steps in ((cloud, 2), (ply, 1)):
        rho_out, mesh_out = tmp_path / f"rho_{path.suffix[1:]}.txt", tmp_path / f"fit_{path.suffix[1:]}.obj"
        assert main(["fit", str(sphere_file), str(path), "--loss", "chamfer", "--max-steps",
                     str(steps), "-o", str(rho_out), "--out-mesh", str(mesh_out)]) == 0
        captured = capsys.readouterr()
        summary = captured.out.strip().splitlines()[-1]
        print(summary)
        assert summary.startswith("icp+newton_cg (chamfer):")
        assert f"assignment   {steps}:" in captured.err and "point cloud of 1500 points" in captured.err
        assert np.loadtxt(rho_out).shape == (642,)
        distance = float(summary.split("distance to target ")[1].split(" ")[0])
        fitted = load_mesh(mesh_out)
        v, f = np.asarray(fitted.vertices), np.asarray(fitted.faces)
        e = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), points)[1]
        d = np.min(np.linalg.norm(v[:, None] - points[None], axis=2), axis=1)
        a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        w = np.bincount(f.reshape(-1), np.repeat(a / 3, 3), minlength=len(v))
        r2 = np.mean(np.sum((points - points.mean(0)) ** 2, axis=1))
        ref = np.sqrt((0.5 * w @ d**2 / w.sum() + 0.5 * np.mean(e**2)) / r2)
        # the closest points re-found at the written vertices can only be closer (+ rounding
        # of the printed value and of the .obj coordinates)
        assert 0.9 * distance <= ref <= distance * 1.01 + 1e-6
        assert distance < 0.9 * float(np.sqrt(2 * _start_chamfer(s, points)))
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2\n3 4\n")
    for target, loss_name, words in ((bad, "chamfer", "x y z"), (cloud, "varifold", "point cloud")):
        assert main(["fit", str(sphere_file), str(target), "--loss", loss_name,
                     "-o", str(tmp_path / "r3.txt")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("qsa fit: error:") and words in err[-1]
    assert not (tmp_path / "r3.txt").exists()

