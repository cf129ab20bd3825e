"""Tests of qsa_jax.mesh: validation, topology (mesh_info), orientation and file I/O.

References: trimesh (euler_number, is_watertight, volume), the summary table of
../shared/data/README.md, a plain-text parse of the OBJ/OFF files, and NumPy counts.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from conftest import CLOSED_MESHES, OPEN_MESHES, data_path, icosphere, load_shared, readme_table

import qsa_jax  # noqa: F401
from qsa_jax.mesh import (
    Mesh,
    MeshError,
    MeshWarning,
    Topology,
    drop_unreferenced,
    load_mesh,
    mesh_info,
    orient_outward,
    require_sphere,
    save_mesh,
    signed_volume,
)


def _tetra(offset=(0.0, 0.0, 0.0), scale=1.0):
    """A closed, outward tetrahedron: vertex 0 at the origin (+offset)."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float) * scale + offset
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def _plain_obj(path):
    """v lines and the first index of each f token, parsed by hand (independent of trimesh)."""
    verts, faces = [], []
    with open(path) as fh:
        for line in fh:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                faces.append([int(tok.split("/")[0]) - 1 for tok in parts[1:]])
    return np.array(verts), np.array(faces)


def _boundary_loop_sizes(faces):
    """Edge count of every boundary loop, from edges used by exactly one face (NumPy + SciPy)."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    b = uniq[counts == 1]
    if len(b) == 0:
        return []
    n = faces.max() + 1
    g = sp.coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n, n))
    _, label = sp.csgraph.connected_components(g, directed=False)
    counts = np.bincount(label[b[:, 0]])
    return sorted(counts[counts > 0].tolist())


# -- validation -----------------------------------------------------------------------------------


def test_mesh_error_is_value_error():
    assert issubclass(MeshError, ValueError)


def test_valid_icosphere_builds():
    v, f = icosphere(2)
    m = Mesh(v, f)
    assert (m.n_vertices, m.n_faces) == (162, 320)
    assert len(m.topology.edges) == len(trimesh.Trimesh(v, f, process=False).edges_unique)
    assert m.vertices.dtype == np.float64


def test_rejects_quads():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    with pytest.raises(MeshError, match=r"\(F, 3\).*triangles only.*\(1, 4\)"):
        Mesh(v, np.array([[0, 1, 2, 3]]))


def test_rejects_bad_vertex_shape():
    with pytest.raises(MeshError, match=r"vertices must have shape \(V, 3\)"):
        Mesh(np.zeros((4, 2)), np.array([[0, 1, 2]]))


@pytest.mark.parametrize("n_nan, n_inf", [(1, 0), (2, 3)])
def test_rejects_nonfinite_coordinates(n_nan, n_inf):
    v, f = icosphere(1)
    rng = np.random.default_rng(0)
    rows = rng.choice(len(v), n_nan + n_inf, replace=False)
    v[rows[:n_nan], 0] = np.nan
    v[rows[n_nan:], 2] = -np.inf
    expected = int((~np.isfinite(v).all(1)).sum())
    assert expected == n_nan + n_inf
    with pytest.raises(MeshError, match=rf"^{expected} vertices have NaN or infinite coordinates"):
        Mesh(v, f)
    Mesh(v, f, validate=False)  # the coordinate check is the part validate=False switches off


def test_rejects_out_of_range_indices():
    v, f = icosphere(1)
    f = f.copy()
    f[3, 1] = len(v)
    f[7, 0] = -1
    with pytest.raises(MeshError, match=rf"2 faces index vertices outside \[0, {len(v)}\): faces 3, 7"):
        Mesh(v, f)


def test_rejects_repeated_vertex_in_face():
    v, f = icosphere(1)
    f = f.copy()
    f[5, 2] = f[5, 0]
    with pytest.raises(MeshError, match=r"1 degenerate faces repeat a vertex: faces 5"):
        Mesh(v, f)


def test_rejects_zero_area_faces():
    v, f = icosphere(2)
    a, b, c = f[10]
    v[a] = 0.5 * (v[b] + v[c])  # face 10 becomes collinear
    p = v[f]
    double_area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    longest = np.linalg.norm(p - p[:, [1, 2, 0]], axis=2).max(1)
    expected = np.flatnonzero(double_area <= 1e-12 * longest**2)
    assert 10 in expected
    with pytest.raises(MeshError, match=rf"^{len(expected)} faces have zero area.*collinear.*faces 10"):
        Mesh(v, f)


def test_rejects_non_manifold_edge():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # three faces on the edge (0, 1)
    with pytest.raises(MeshError, match=r"1 non-manifold edges .*more than two faces.*\(0, 1\)"):
        Mesh(v, f)


def test_rejects_non_manifold_vertex_two_tetrahedra():
    v1, f1 = _tetra()
    v2, f2 = _tetra(scale=-1.0)  # mirrored copy through the shared vertex 0 ...
    f2 = f2[:, ::-1]  # ... re-oriented outward
    v = np.vstack([v1, v2[1:]])
    f2 = np.where(f2 == 0, 0, f2 + 3)
    f = np.vstack([f1, f2])
    with pytest.raises(MeshError, match=r"^1 non-manifold vertices .*vertices 0;"):
        Mesh(v, f)


def test_rejects_bowtie():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], dtype=float)
    with pytest.raises(MeshError, match=r"non-manifold vertices .*vertices 0"):
        Mesh(v, np.array([[0, 1, 2], [0, 3, 4]]))


def test_rejects_inconsistent_orientation():
    v, f = icosphere(2)
    f = f.copy()
    f[17] = f[17, ::-1]
    with pytest.raises(MeshError, match=r"inconsistent orientation: 3 edges"):
        Mesh(v, f)


def test_topology_identity_and_with_vertices():
    v, f = icosphere(1)
    a, b = Topology(f, len(v)), Topology(f.copy(), len(v))
    assert a == b and hash(a) == hash(b)
    assert a != Topology(f[:, [1, 2, 0]], len(v))
    m = Mesh(v, f)
    m2 = m.with_vertices(2 * v)
    assert m2.topology is m.topology
    np.testing.assert_array_equal(np.asarray(m2.vertices), 2 * v)


# -- topology: mesh_info --------------------------------------------------------------------------


def test_mesh_info_icosphere():
    v, f = icosphere(3, radius=2.0)
    info = mesh_info(Mesh(v, f))
    tm = trimesh.Trimesh(v, f, process=False)
    assert (info.n_vertices, info.n_faces, info.n_edges) == (642, 1280, len(tm.edges_unique))
    assert info.euler_characteristic == tm.euler_number == 2
    assert info.genus == 0 and info.n_components == 1 and info.boundary_loops == ()
    assert info.orientation == "outward" and info.n_unreferenced == 0
    assert info.area == pytest.approx(tm.area, rel=1e-13)
    assert info.volume == pytest.approx(tm.volume, rel=1e-13)
    assert "genus         0" in str(info)


SHARED = CLOSED_MESHES + OPEN_MESHES + ["tosca_cat1.off"]  # every mesh in the README table


@pytest.mark.parametrize("name", SHARED)
def test_mesh_info_matches_readme_and_trimesh(name):
    row = readme_table()[name]
    mesh = load_shared(name, drop_unreferenced=False)
    info = mesh_info(mesh)
    tm = trimesh.load(data_path(name), process=False, maintain_order=True)
    assert (info.n_vertices, info.n_faces) == (row["V"], row["F"]) == (len(tm.vertices), len(tm.faces))
    assert info.euler_characteristic == row["chi"] == tm.euler_number
    assert info.genus == row["genus"]
    assert len(info.boundary_loops) == row["loops"]
    assert sorted(info.boundary_loops) == _boundary_loop_sizes(np.asarray(tm.faces))
    assert info.n_components == row["components"]
    assert (len(info.boundary_loops) == 0) == row["watertight"] == tm.is_watertight
    assert info.orientation == (row["orient"] if row["watertight"] else "open")
    if row["watertight"]:
        assert info.volume == pytest.approx(tm.volume, rel=1e-12)


def test_bob_is_genus_one():
    info = mesh_info(load_shared("crane_bob.obj"))
    assert (info.genus, info.euler_characteristic, info.boundary_loops) == (1, 0, ())


def test_cat_has_two_38_edge_loops():
    info = mesh_info(load_shared("tosca_cat0.off"))
    assert info.boundary_loops == (38, 38)
    assert (info.genus, info.euler_characteristic, info.orientation) == (0, 0, "open")


def test_bunny_open_unreferenced_vertices():
    path = data_path("stanford_bunny_open.obj")
    with pytest.warns(MeshWarning, match=r"1113 vertices are used by no face"):
        mesh = load_mesh(path)
    _, plain_faces = _plain_obj(path)
    n_plain = sum(1 for line in open(path) if line.startswith("v "))
    unused = np.setdiff1d(np.arange(n_plain), plain_faces)
    assert mesh.n_vertices == n_plain == 35947
    assert mesh.topology.unreferenced.size == unused.size == 1113
    np.testing.assert_array_equal(mesh.topology.unreferenced, unused)
    info = mesh_info(mesh)
    assert len(info.boundary_loops) == 5 and info.n_unreferenced == 1113
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshWarning)  # dropping them must not warn
        dropped = load_mesh(path, drop_unreferenced_vertices=True)
    assert dropped.n_vertices == 35947 - 1113 == 34834
    d2, keep = drop_unreferenced(mesh)
    np.testing.assert_array_equal(keep, np.setdiff1d(np.arange(n_plain), unused))
    np.testing.assert_array_equal(np.asarray(d2.vertices), np.asarray(mesh.vertices)[keep])
    np.testing.assert_array_equal(keep[d2.faces], mesh.faces)  # same triangles, renumbered
    np.testing.assert_array_equal(d2.faces, dropped.faces)
    assert mesh_info(dropped).euler_characteristic == mesh_info(mesh).euler_characteristic == -3


def _inward_sphere():
    v, f = icosphere(2)
    return Mesh(v, f[:, ::-1].copy())


def test_inward_sphere_reported_and_fixed(tmp_path):
    inward = _inward_sphere()
    info = mesh_info(inward)
    assert info.orientation == "inward"
    assert info.volume == pytest.approx(-trimesh.Trimesh(*icosphere(2), process=False).volume, rel=1e-13)
    fixed = orient_outward(inward)
    assert mesh_info(fixed).orientation == "outward"
    np.testing.assert_array_equal(fixed.faces, icosphere(2)[1])
    assert orient_outward(fixed) is fixed
    path = tmp_path / "inward.obj"
    save_mesh(path, inward)
    assert mesh_info(load_mesh(path)).orientation == "inward"
    loaded = load_mesh(path, orient="outward")
    assert mesh_info(loaded).orientation == "outward"
    assert signed_volume(loaded) == pytest.approx(-signed_volume(inward), rel=1e-15)
    with pytest.raises(ValueError, match="orient must be"):
        load_mesh(path, orient="inward")


def _two_spheres():
    v, f = icosphere(1)
    return Mesh(np.vstack([v, v + [3.0, 0, 0]]), np.vstack([f, f + len(v)]))


def test_two_spheres_two_components():
    m = _two_spheres()
    info = mesh_info(m)
    tm = trimesh.Trimesh(np.asarray(m.vertices), m.faces, process=False)
    assert info.n_components == len(tm.split(only_watertight=False)) == 2
    assert info.euler_characteristic == tm.euler_number == 4
    assert info.genus == 0


def test_require_sphere():
    require_sphere(Mesh(*icosphere(2)))
    require_sphere(load_shared("tosca_wolf0.off"))
    cases = [
        (load_shared("crane_bob.obj"), r"genus is 1"),
        (load_shared("tosca_cat0.off"), r"2 boundary loops \(38, 38 edges\)"),
        (_two_spheres(), r"2 components"),
        (_inward_sphere(), r"outward-facing"),
    ]
    for mesh, pattern in cases:
        with pytest.raises(MeshError, match=pattern):
            require_sphere(mesh, "spin transformation")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        bunny = load_shared("stanford_bunny_open.obj", drop_unreferenced=False)
    with pytest.raises(MeshError, match=r"5 boundary loops.*1113 vertices are unreferenced"):
        require_sphere(bunny)


# -- file I/O -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["crane_spot.obj", "crane_blub.obj", "crane_bob.obj"])
def test_textured_obj_not_split(name):
    path = data_path(name)
    row = readme_table()[name]
    mesh = load_shared(name)
    v, f = _plain_obj(path)
    assert mesh.n_vertices == len(v) == row["V"]
    np.testing.assert_array_equal(np.asarray(mesh.vertices), v)  # bitwise, same order
    np.testing.assert_array_equal(mesh.faces, f)
    # the pitfall the loader avoids: trimesh's default splits at UV seams
    assert len(trimesh.load(path, process=False).vertices) > row["V"]


def test_off_loads_exactly():
    path = data_path("tosca_wolf0.off")
    lines = open(path).read().split("\n")
    nv, nf = map(int, lines[1].split()[:2])
    v = np.loadtxt(lines[2 : 2 + nv])
    f = np.loadtxt(lines[2 + nv : 2 + nv + nf], dtype=np.int64)[:, 1:]
    mesh = load_shared("tosca_wolf0.off")
    np.testing.assert_array_equal(np.asarray(mesh.vertices), v)
    np.testing.assert_array_equal(mesh.faces, f)


@pytest.fixture
def random_mesh():
    v, f = icosphere(2, perturb=0.1, seed=3)
    v = v * np.pi + 1e-3 * np.e  # full-precision coordinates
    return Mesh(v, f)


@pytest.mark.parametrize("ext", [".obj", ".off"])
def test_save_roundtrip_exact(tmp_path, random_mesh, ext):
    path = tmp_path / f"m{ext}"
    save_mesh(path, random_mesh)
    back = load_mesh(path)
    np.testing.assert_array_equal(np.asarray(back.vertices), np.asarray(random_mesh.vertices))
    np.testing.assert_array_equal(back.faces, random_mesh.faces)
    tm = trimesh.load(path, process=False, maintain_order=True)  # a second reader agrees
    np.testing.assert_array_equal(np.asarray(tm.vertices), np.asarray(random_mesh.vertices))


def test_save_roundtrip_ply_is_float32(tmp_path, random_mesh):
    """trimesh writes PLY vertices as 32-bit floats: the round trip is exact to float32 rounding."""
    path = tmp_path / "m.ply"
    save_mesh(path, random_mesh)
    assert b"property float x" in path.read_bytes()[:400]
    back = load_mesh(path)
    v = np.asarray(random_mesh.vertices)
    np.testing.assert_array_equal(np.asarray(back.vertices), v.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(back.faces, random_mesh.faces)
    rel = np.abs(np.asarray(back.vertices) - v) / np.abs(v).max()
    assert 0 < rel.max() <= 2.0**-24


def test_save_roundtrip_stl_is_float32_per_corner(tmp_path, random_mesh):
    """STL has no shared vertex list: corners are float32 and merged on load (order not kept)."""
    path = tmp_path / "m.stl"
    save_mesh(path, random_mesh)
    back = load_mesh(path)
    assert (back.n_vertices, back.n_faces) == (random_mesh.n_vertices, random_mesh.n_faces)
    corners = np.asarray(random_mesh.vertices)[random_mesh.faces]
    np.testing.assert_array_equal(
        np.asarray(back.vertices)[back.faces], corners.astype(np.float32).astype(np.float64)
    )


def test_save_refuses_overwrite(tmp_path, random_mesh):
    path = tmp_path / "keep.off"
    save_mesh(path, random_mesh)
    before = path.read_bytes()
    other = random_mesh.with_vertices(2.0 * np.asarray(random_mesh.vertices))
    with pytest.raises(FileExistsError, match="overwrite=True"):
        save_mesh(path, other)
    assert path.read_bytes() == before
    save_mesh(path, other, overwrite=True)
    assert path.read_bytes() != before
    np.testing.assert_array_equal(np.asarray(load_mesh(path).vertices), np.asarray(other.vertices))


def test_save_refuses_overwriting_shared_input(tmp_path):
    """The mesh's own input file is never replaced: copy it to tmp and try."""
    src = data_path("stanford_bunny_closed.off")
    path = tmp_path / "bunny.off"
    path.write_bytes(src.read_bytes())
    mesh = load_mesh(path)
    with pytest.raises(FileExistsError):
        save_mesh(path, mesh)
    assert path.read_bytes() == src.read_bytes()


def test_quad_obj_names_line(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("# a quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4 2\n")
    with pytest.raises(MeshError, match=rf"{path}:7: face with 4 vertices"):
        load_mesh(path)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_mesh(tmp_path / "missing.obj")
    with pytest.raises(MeshError, match="unknown mesh format"):
        load_mesh(tmp_path / "mesh.xyz")
    with pytest.raises(MeshError, match="unknown mesh format"):
        save_mesh(tmp_path / "mesh.xyz", Mesh(*icosphere(0)))
