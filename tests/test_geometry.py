"""Tests of qsa_jax.geometry against analytic values, libigl, gpytoolbox and NumPy.

* (a) convergence on icospheres and ellipsoids (analytic mean curvature and area);
* (b) every shared mesh against libigl and gpytoolbox (cotangent matrix, barycentric mass, areas,
  mean curvature normal, normals, angles);
* (c) scale invariance of the mean curvature half-density; (d) rigid-motion invariance and the
  sign flip under reflection; (e) angles, cotangents, cotan weights and edge lengths.

Run with ``pytest -s`` to see the measured rates and errors.
"""

from __future__ import annotations

import json

import gpytoolbox
import igl
import numpy as np
import pytest
import scipy.integrate
import scipy.sparse as sp
import trimesh
from conftest import (
    CLOSED_MESHES,
    OPEN_MESHES,
    ellipsoid,
    icosphere,
    load_shared,
    random_rigid_motion,
    rel_max_err,
    to_scipy,
)
from scipy.special import elliprg

import qsa_jax  # noqa: F401
from qsa_jax import geometry as G
from qsa_jax.mesh import Mesh

LEVELS = (1, 2, 3, 4, 5)


# -- (a) convergence ------------------------------------------------------------------------------


def ellipsoid_mean_curvature(p, axes):
    """Analytic H of x²/a² + y²/b² + z²/c² = 1 (outward normal, H > 0): H = ½ div(∇F/|∇F|).

    With g = ∇F and the constant Hessian K = ∇²F, H = (|g|² tr K − gᵀ K g) / (2 |g|³).
    """
    inv2 = 1.0 / np.asarray(axes, dtype=float) ** 2
    g = 2.0 * p * inv2
    K = 2.0 * inv2
    ng = np.linalg.norm(g, axis=1)
    return (ng**2 * K.sum() - (g**2 * K).sum(1)) / (2.0 * ng**3)


def ellipsoid_area(axes):
    """Surface area 4π abc R_G(a⁻², b⁻², c⁻²) (Carlson's symmetric elliptic integral)."""
    a, b, c = axes
    return 4.0 * np.pi * a * b * c * float(elliprg(a**-2, b**-2, c**-2))


def ellipsoid_area_quadrature(axes):
    """Surface area by adaptive quadrature of |∂_θ r × ∂_φ r| (independent of the formula above)."""
    a, b, c = axes

    def element(phi, theta):
        st, ct, sp_, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
        n = np.array([b * c * st * st * cp, a * c * st * st * sp_, a * b * st * ct])
        return np.linalg.norm(n)

    val, _ = scipy.integrate.dblquad(element, 0.0, np.pi, 0.0, 2 * np.pi, epsabs=1e-12, epsrel=1e-12)
    return val


def _rates(errors):
    e = np.asarray(errors)
    return np.log2(e[:-1] / e[1:]).tolist()


def _convergence(axes):
    axes = np.asarray(axes, dtype=float)
    area_exact = ellipsoid_area(axes)
    rows = []
    for k in LEVELS:
        v, f = ellipsoid(k, axes)
        m = Mesh(v, f)
        H = np.asarray(G.mean_curvature(m))
        He = ellipsoid_mean_curvature(v, axes)
        A = np.asarray(G.vertex_areas(m))
        err = np.abs(H - He)
        rows.append(
            {
                "level": k,
                "V": m.n_vertices,
                "max": float(err.max() / np.abs(He).max()),
                "mean": float(err.mean() / np.abs(He).max()),
                "L2": float(np.sqrt((A * err**2).sum() / A.sum()) / np.abs(He).max()),
                "area": float(abs(A.sum() - area_exact) / area_exact),
            }
        )
    out = {"axes": axes.tolist(), "levels": rows}
    for key in ("max", "mean", "L2", "area"):
        out[f"rate_{key}"] = _rates([r[key] for r in rows])
    return out


def test_ellipsoid_area_formula_matches_quadrature():
    for axes in [(2.0, 2.0, 2.0), (1.0, 1.5, 2.5), (3.0, 3.0, 1.5)]:
        assert ellipsoid_area(axes) == pytest.approx(ellipsoid_area_quadrature(axes), rel=1e-10)
    assert ellipsoid_area((2.0, 2.0, 2.0)) == pytest.approx(16 * np.pi, rel=1e-14)
    # oblate spheroid, closed form 2πa²(1 + (1−e²)/e · artanh e)
    a, c = 3.0, 1.5
    e = np.sqrt(1 - c**2 / a**2)
    assert ellipsoid_area((a, a, c)) == pytest.approx(
        2 * np.pi * a**2 * (1 + (1 - e**2) / e * np.arctanh(e)), rel=1e-13
    )


@pytest.mark.parametrize(
    "axes", [(2.0, 2.0, 2.0), (1.0, 1.5, 2.5), (3.0, 3.0, 1.5)], ids=["sphere", "triaxial", "oblate"]
)
def test_convergence(axes):
    """Observed convergence under icosphere subdivision (h halves per level).

    Errors of H are relative to max |H_exact|. Observed (float64, trimesh icospheres 1..5):
    the area converges at O(h²) and the mean |H − H_exact| at about O(h^1.8); the area-weighted
    L2 error at O(h). The max-norm error does NOT converge: with the barycentric vertex area
    (errata 2) the cotan mean curvature is biased at irregular vertices (the 12 valence-5
    vertices of the icosphere on the sphere, ≈ 15 % there). That is a property of the
    discretisation, pinned here so that a change of vertex area shows up.
    """
    res = _convergence(axes)
    print(f"\nCONVERGENCE {json.dumps(res)}")
    rows = res["levels"]
    # area: O(h²), error ratio ≥ 3.5 per level (rate ≥ 1.8)
    assert min(res["rate_area"]) >= 1.8, res["rate_area"]
    # mean |H − H_exact|: ≥ 1.4 from level 2 on, ≥ 1.7 at the finest step
    assert min(res["rate_mean"][1:]) >= 1.4, res["rate_mean"]
    assert res["rate_mean"][-1] >= 1.7, res["rate_mean"]
    assert rows[-1]["mean"] < 2e-3
    # area-weighted L2: first order
    assert res["rate_L2"][-1] >= 0.85, res["rate_L2"]
    # max norm: bounded but stagnant
    assert all(r["max"] < 0.35 for r in rows[1:])
    assert 0.8 <= rows[-2]["max"] / rows[-1]["max"] <= 1.25


def test_sphere_valence5_bias_and_exact_cases():
    """On the sphere H is exact at valence-6 vertices only in the limit; the bias sits at valence 5.

    Also: HN points (nearly) along the outward radial direction, and on the icosahedron
    (level 0, all vertices alike) H is the same at all vertices (symmetry).
    """
    v, f = icosphere(4, radius=2.0)
    m = Mesh(v, f)
    H = np.asarray(G.mean_curvature(m))
    valence = np.bincount(f.ravel())
    err = np.abs(H - 0.5)
    assert set(np.flatnonzero(err > 0.5 * err.max())) <= set(np.flatnonzero(valence == 5))
    assert err[valence == 6].max() < 0.1 * err.max()
    HN = np.asarray(G.mean_curvature_normal(m))
    radial = v / np.linalg.norm(v, axis=1, keepdims=True)
    cos = np.sum(HN * radial, 1) / np.linalg.norm(HN, axis=1)
    assert cos[valence == 5].min() > 1 - 1e-12  # 5-fold symmetric there: exactly radial
    assert cos.min() > 1 - 1e-4  # elsewhere within a few milliradians (observed 0.99999)
    v0, f0 = icosphere(0)
    H0 = np.asarray(G.mean_curvature(Mesh(v0, f0)))
    assert np.ptp(H0) <= 1e-14 * H0.max()
    # integrated mean curvature Σ H_i A_i → ∫ H dA = 4πR
    vs, fs = icosphere(5, radius=2.0)
    ms = Mesh(vs, fs)
    total = float(np.sum(np.asarray(G.mean_curvature(ms)) * np.asarray(G.vertex_areas(ms))))
    assert total == pytest.approx(8 * np.pi, rel=1e-3)


# -- (b) libigl and gpytoolbox on every shared mesh ------------------------------------------------

ALL_SHARED = CLOSED_MESHES + OPEN_MESHES


@pytest.mark.parametrize("name", ALL_SHARED)
def test_against_libigl_and_gpytoolbox(name):
    mesh = load_shared(name)
    V = np.asarray(mesh.vertices)
    F = np.ascontiguousarray(mesh.faces)
    errs = {}

    C = to_scipy(G.cotan_laplacian(mesh))
    L_igl = igl.cotmatrix(V, F)
    L_gpy = gpytoolbox.cotangent_laplacian(V, F)  # positive semidefinite convention, = C
    errs["C_igl"] = rel_max_err(C, -L_igl)
    errs["C_gpy"] = rel_max_err(C, L_gpy)

    Mv = np.asarray(G.vertex_areas(mesh))
    M_igl = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal()
    M_gpy = gpytoolbox.massmatrix(V, F, type="barycentric").diagonal()
    errs["MV_igl"] = rel_max_err(Mv, M_igl)
    errs["MV_gpy"] = rel_max_err(Mv, M_gpy)

    A = np.asarray(G.face_areas(mesh))
    errs["AF_igl"] = rel_max_err(A, igl.doublearea(V, F) / 2)
    errs["AF_gpy"] = rel_max_err(A, gpytoolbox.doublearea(V, F) / 2)

    HN = np.asarray(G.mean_curvature_normal(mesh))  # (C f)_i / (2 A_i), C = −igl L
    errs["HN_igl"] = rel_max_err(HN, -0.5 * (L_igl @ V) / M_igl[:, None])
    errs["HN_gpy"] = rel_max_err(HN, 0.5 * (L_gpy @ V) / M_gpy[:, None])

    N = np.asarray(G.face_normals(mesh))
    errs["NF_igl"] = rel_max_err(N, igl.per_face_normals(V, F))
    errs["NF_gpy"] = rel_max_err(N, gpytoolbox.per_face_normals(V, F))
    NV = np.asarray(G.vertex_normals(mesh))
    errs["NV_igl"] = rel_max_err(
        NV, igl.per_vertex_normals(V, F, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA)
    )

    ang = np.asarray(G.corner_angles(mesh))
    errs["angle_igl"] = rel_max_err(ang, igl.internal_angles(V, F))
    # gpytoolbox.tip_angles is inaccurate on some thin Igea faces (face 125720: its angles sum to
    # 3.134, off by 8e-3 rad; libigl and an extended-precision atan2 agree with qsa_jax), so the
    # second reference for the angles is NumPy long double instead.
    p = V[F].astype(np.longdouble)
    u, w = np.roll(p, -1, axis=1) - p, np.roll(p, -2, axis=1) - p
    ang_ld = np.arctan2(np.linalg.norm(np.cross(u, w), axis=2), np.sum(u * w, axis=2))
    errs["angle_longdouble"] = rel_max_err(ang, ang_ld.astype(np.float64))
    info = {"angle_gpy (not asserted)": rel_max_err(ang, gpytoolbox.tip_angles(V, F))}

    shown = {k: float(f"{v:.2e}") for k, v in {**errs, **info}.items()}
    print(f"\nLIBIGL/GPYTOOLBOX {name} V={mesh.n_vertices}: " + json.dumps(shown))
    assert max(errs.values()) <= 1e-10, errs


@pytest.mark.parametrize("name", ["crane_spot.obj", "tosca_cat0.off"])
def test_cotan_laplacian_structure(name):
    """Rows sum to zero, C is symmetric, f ↦ fᵀ C f is the Dirichlet energy (gpytoolbox's grad/mass)."""
    mesh = load_shared(name)
    V = np.asarray(mesh.vertices)
    F = np.ascontiguousarray(mesh.faces)
    C = to_scipy(G.cotan_laplacian(mesh))
    scale = abs(C).max()
    assert abs(C @ np.ones(mesh.n_vertices)).max() <= 1e-12 * scale
    assert abs(C - C.T).max() <= 1e-15 * scale
    rng = np.random.default_rng(0)
    u = rng.normal(size=mesh.n_vertices)
    Gm = gpytoolbox.grad(V, F)  # (3F × V), per-face gradients of hat functions
    area3 = np.tile(gpytoolbox.doublearea(V, F) / 2, 3)
    dirichlet = float((Gm @ u) @ (area3 * (Gm @ u)))
    assert float(u @ (C @ u)) == pytest.approx(dirichlet, rel=1e-10)


# -- (c) scale invariance -------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["sphere", "spot"])
@pytest.mark.parametrize("factor", [0.01, 100.0])
def test_half_density_scale_invariant(case, factor):
    mesh = load_shared("crane_spot.obj") if case == "spot" else Mesh(*icosphere(3, perturb=0.05))
    V = np.asarray(mesh.vertices)
    scaled = mesh.with_vertices(factor * V)
    hd, hd_s = (np.asarray(G.mean_curvature_half_density(m)) for m in (mesh, scaled))
    assert rel_max_err(hd_s, hd) <= 1e-12
    # and the pieces scale as they should: H ~ 1/s, A ~ s², C invariant
    assert rel_max_err(np.asarray(G.mean_curvature(scaled)) * factor, np.asarray(G.mean_curvature(mesh))) <= 1e-12
    assert rel_max_err(np.asarray(G.vertex_areas(scaled)) / factor**2, np.asarray(G.vertex_areas(mesh))) <= 1e-13
    assert rel_max_err(np.asarray(G.cotan_laplacian_values(scaled)), np.asarray(G.cotan_laplacian_values(mesh))) <= 1e-12


# -- (d) rigid motions and reflections ------------------------------------------------------------


@pytest.mark.parametrize("name", ["crane_spot.obj", "tosca_wolf0.off"])
def test_rigid_motion_invariance(name):
    mesh = load_shared(name)
    V = np.asarray(mesh.vertices)
    R, t = random_rigid_motion(seed=7, scale=0.5 * np.ptp(V, axis=0).max())
    assert np.linalg.det(R) == pytest.approx(1.0)
    moved = mesh.with_vertices(V @ R.T + t)
    quantities = {
        "H": G.mean_curvature,
        "MV": G.vertex_areas,
        "AF": G.face_areas,
        "C": G.cotan_laplacian_values,
        "w": G.cotan_weights,
        "len": G.edge_lengths,
        "angles": G.corner_angles,
    }
    errs = {k: rel_max_err(np.asarray(fn(moved)), np.asarray(fn(mesh))) for k, fn in quantities.items()}
    # equivariant vectors: HN and normals rotate with the mesh
    errs["HN"] = rel_max_err(np.asarray(G.mean_curvature_normal(moved)), np.asarray(G.mean_curvature_normal(mesh)) @ R.T)
    errs["NF"] = rel_max_err(np.asarray(G.face_normals(moved)), np.asarray(G.face_normals(mesh)) @ R.T)
    print(f"\nRIGID {name}: " + json.dumps({k: float(f"{v:.2e}") for k, v in errs.items()}))
    assert max(errs.values()) <= 1e-12, errs


def test_reflection_flips_mean_curvature_sign():
    mesh = load_shared("crane_spot.obj")
    V = np.asarray(mesh.vertices)
    S = np.diag([-1.0, 1.0, 1.0])
    H = np.asarray(G.mean_curvature(mesh))
    mirrored = mesh.with_vertices(V @ S)  # same faces: now inward-oriented
    assert rel_max_err(np.asarray(G.mean_curvature(mirrored)), -H) <= 1e-12
    assert rel_max_err(np.asarray(G.vertex_areas(mirrored)), np.asarray(G.vertex_areas(mesh))) <= 1e-13
    reoriented = Mesh(V @ S, mesh.faces[:, ::-1].copy())  # mirrored and re-oriented outward
    assert rel_max_err(np.asarray(G.mean_curvature(reoriented)), H) <= 1e-12
    assert (H > 0).mean() > 0.5  # a closed outward shape is mostly convex-curved: sign is meaningful


# -- (e) angles, cotangents, cotan weights, edge lengths ------------------------------------------


@pytest.mark.parametrize("name", ["sphere", "crane_bob.obj", "tosca_cat0.off"])
def test_angles_cotangents_weights_lengths(name):
    mesh = Mesh(*icosphere(2, perturb=0.1)) if name == "sphere" else load_shared(name)
    V = np.asarray(mesh.vertices)
    F = mesh.faces
    ang = np.asarray(G.corner_angles(mesh))
    assert np.abs(ang.sum(1) - np.pi).max() <= 1e-13
    assert np.all(ang > 0)
    # angle at corner c from the law of cosines (NumPy)
    p = V[F]
    a = np.linalg.norm(p[:, [2, 0, 1]] - p[:, [1, 2, 0]], axis=2)  # side opposite corner c
    b, c = np.roll(a, -1, axis=1), np.roll(a, -2, axis=1)
    law = np.arccos(np.clip((b**2 + c**2 - a**2) / (2 * b * c), -1, 1))
    assert np.abs(ang - law).max() <= 1e-6  # arccos is ill-conditioned near 0 and π
    cot = np.asarray(G.cotangents(mesh))
    assert rel_max_err(cot, 1.0 / np.tan(ang)) <= 1e-12
    # cotan weights are minus the off-diagonal entries of C, edge by edge
    E = mesh.topology.edges
    w = np.asarray(G.cotan_weights(mesh))
    C = to_scipy(G.cotan_laplacian(mesh))
    assert rel_max_err(w, -np.asarray(C[E[:, 0], E[:, 1]]).ravel()) <= 1e-14
    assert rel_max_err(w, -np.asarray(C[E[:, 1], E[:, 0]]).ravel()) <= 1e-14
    assert C.nnz == mesh.n_vertices + 2 * len(E)
    # edge lengths: NumPy on the topology's edges, and trimesh's unique edges matched by key
    lengths = np.asarray(G.edge_lengths(mesh))
    assert rel_max_err(lengths, np.linalg.norm(V[E[:, 1]] - V[E[:, 0]], axis=1)) <= 1e-15
    tm = trimesh.Trimesh(V, F, process=False)
    keys_tm = tm.edges_unique[:, 0] * len(V) + tm.edges_unique[:, 1]
    order = np.argsort(keys_tm)
    assert np.array_equal(keys_tm[order], E[:, 0] * len(V) + E[:, 1])
    assert rel_max_err(lengths, tm.edges_unique_length[order]) <= 1e-15
