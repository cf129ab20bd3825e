"""Correspondence-free fitting (loss="chamfer"): barycentric pairs, closest points, ICP loop.

References are independent: trimesh.proximity for closest points and distances, a dense NumPy
Umeyama alignment with central finite differences for gradients, and a known ρ for the solver.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import qsa_jax as qsa
from qsa_jax._icp import SurfaceProjector
from qsa_jax.fit import _pairs_loss, _pairs_matrix, _paired_points, _Pairs, _sparse_gauss_newton


def _bumpy(level):
    s = trimesh.creation.icosphere(level)
    x, y, _ = s.vertices.T
    return qsa.Mesh(s.vertices * (1 + 0.1 * np.sin(3 * x) * np.cos(2 * y))[:, None], s.faces)


def _rho(mesh):
    x, y, z = np.asarray(mesh.vertices).T
    return 1.5 * np.sin(2 * x) * np.cos(3 * y) + 0.8 * z


def _dense_aligned_loss(x, index, bary, points, w, scale):
    """½ min_{s,R,t} Σ w |s R x̄ + t − p|² / scale², Umeyama in NumPy."""
    xs = np.einsum("kc,kcd->kd", bary, x[index])
    w = w / w.sum()
    mx, my = w @ xs, w @ points
    xc, yc = xs - mx, points - my
    u, sv, vt = np.linalg.svd((w[:, None] * yc).T @ xc)
    sign = np.array([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = (u * sign) @ vt
    s = np.sum(sv * sign) / np.sum(w[:, None] * xc**2)
    r = s * xc @ rot.T + my - points
    return 0.5 * np.sum(w[:, None] * r**2) / scale**2


def _random_barycentric(mesh, n, rng):
    faces = np.asarray(mesh.faces)
    face = rng.integers(0, len(faces), n)
    bary = rng.dirichlet(np.ones(3), n)
    return faces[face], bary


def test_closest_points_match_trimesh_proximity():
    mesh = _bumpy(3)
    rng = np.random.default_rng(0)
    queries = rng.standard_normal((400, 3)) * rng.uniform(0.3, 1.6, (400, 1))
    face, bary, points = SurfaceProjector(mesh.vertices, mesh.faces)(queries)
    tm = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    _, dist, _ = trimesh.proximity.closest_point(tm, queries)
    got = np.linalg.norm(points - queries, axis=1)
    np.testing.assert_allclose(got, dist, atol=1e-10)
    # the point is the barycentric combination of its face's corners, inside the face
    corners = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[face]]
    np.testing.assert_allclose(np.einsum("qc,qcd->qd", bary, corners), points, atol=1e-14)
    assert bary.min() >= -1e-12 and np.allclose(bary.sum(1), 1)


def test_barycentric_pairs_loss_and_gradient_match_a_dense_reference():
    """``_pairs_loss`` on barycentric pairs: value against a dense Umeyama fit; its autodiff
    gradient (alignment held fixed) against central differences of the minimised loss."""
    mesh = _bumpy(1)
    rng = np.random.default_rng(1)
    x = np.asarray(mesh.vertices)
    index, bary = _random_barycentric(mesh, 60, rng)
    points = rng.standard_normal((60, 3))
    w = rng.uniform(0.5, 1.5, 60)
    w /= w.sum()
    pairs = _Pairs(jnp.asarray(index), jnp.asarray(points), jnp.asarray(w), jnp.asarray(1.3),
                   jnp.asarray(bary))
    ref = _dense_aligned_loss(x, index, bary, points, w, 1.3)
    assert abs(float(_pairs_loss(jnp.asarray(x), pairs)) - ref) < 1e-12 * max(1.0, ref)
    grad = np.asarray(jax.grad(_pairs_loss)(jnp.asarray(x), pairs))
    h = 1e-6
    for v, d in [(3, 0), (7, 2), (11, 1), (0, 2)]:
        e = np.zeros_like(x)
        e[v, d] = h
        fd = (_dense_aligned_loss(x + e, index, bary, points, w, 1.3)
              - _dense_aligned_loss(x - e, index, bary, points, w, 1.3)) / (2 * h)
        assert abs(grad[v, d] - fd) < 1e-7 * max(1.0, abs(fd)), (v, d, grad[v, d], fd)
    # the sparse interpolation matrix is the same map
    np.testing.assert_allclose(_pairs_matrix(pairs, mesh.n_vertices) @ x,
                               np.asarray(_paired_points(jnp.asarray(x), pairs)), atol=1e-14)


def test_sparse_gauss_newton_on_barycentric_pairs_recovers_a_reachable_shape():
    """Points at fixed barycentric positions of a spin-transformed shape (moved by a
    similarity): the all-at-once solver reaches it from ρ = 0, stationary."""
    source = _bumpy(2)
    true = qsa.spin_transform(source, _rho(source))
    rng = np.random.default_rng(2)
    index, bary = _random_barycentric(source, 400, rng)
    rot = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    points = 1.7 * np.einsum("kc,kcd->kd", bary, np.asarray(true.vertices)[index]) @ rot.T + 0.3
    pairs = _Pairs(jnp.asarray(index), jnp.asarray(points), jnp.full(400, 1 / 400),
                   jnp.asarray(1.7), jnp.asarray(bary))
    from qsa_jax.fit import _TrueObjective

    g0 = _TrueObjective(source, pairs, None, {}).gradient_norm(jnp.zeros(source.n_vertices))
    out = _sparse_gauss_newton(source, jnp.zeros(source.n_vertices), pairs, gradient_tol=1e-6,
                               g0=g0, max_steps=30)
    print(out.reason, out.steps, out.history[-1])
    assert out.reason == "stationary"
    assert out.history[-1][2] < 1e-14
    fitted = qsa.spin_transform(source, out.rho).rho
    np.testing.assert_allclose(np.asarray(fitted), np.asarray(true.rho), atol=1e-4)


def _vertex_areas(v, f):
    a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    return np.bincount(f.reshape(-1), np.repeat(a / 3, 3), minlength=len(v))


def _dense_chamfer(fit_v, faces, target_v, target_f=None):
    """The fit's Chamfer value, from trimesh proximity: ½ (Σ_i w_i d_i² + Σ_j a_j e_j²) / r²,
    w (fit vertex areas) and a (target vertex areas, or 1/M for a cloud) each summing to ½."""
    fit_tm = trimesh.Trimesh(fit_v, faces, process=False)
    e = trimesh.proximity.closest_point(fit_tm, target_v)[1]
    if target_f is None:
        a = np.full(len(target_v), 1.0 / len(target_v))
        d = np.min(np.linalg.norm(fit_v[:, None] - target_v[None], axis=2), axis=1)
    else:
        a = _vertex_areas(target_v, target_f)
        d = trimesh.proximity.closest_point(trimesh.Trimesh(target_v, target_f, process=False),
                                            fit_v)[1]
    w = _vertex_areas(fit_v, faces)
    a, w = 0.5 * a / a.sum(), 0.5 * w / w.sum()
    c = a @ target_v / a.sum()
    r2 = (a @ np.sum((target_v - c) ** 2, axis=1)) / a.sum()
    return 0.5 * (w @ d**2 + a @ e**2) / r2, e / np.sqrt(r2)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["mesh", "cloud"])
def test_chamfer_fit_to_other_faces_and_to_a_point_cloud(kind):
    """A spin-transformed bumpy sphere, subdivided (other faces) or sampled (a cloud), moved by
    a similarity: the ICP fit's reported value is the dense Chamfer value at its vertices, the
    target-to-fit distance falls well below the start's, and the gradient ratio is reported.
    Measured (12 assignments): target-to-fit mean 6.1e-2 → 1.3e-2 (mesh, gradient ratio 1.2e-2)
    and 5.2e-2 → 1.3e-2 (cloud, 9.2e-3): linear convergence, not yet stationary."""
    source = _bumpy(2)
    true = qsa.spin_transform(source, _rho(source)).mesh
    rng = np.random.default_rng(3)
    rot = trimesh.transformations.rotation_matrix(0.2, [1, 2, 3])[:3, :3]
    if kind == "mesh":
        tm = trimesh.Trimesh(np.asarray(true.vertices), np.asarray(true.faces)).subdivide()
        target_v, target_f = 2.0 * tm.vertices @ rot.T + 1.0, np.asarray(tm.faces)
        target = qsa.Mesh(target_v, target_f)
    else:
        tm = trimesh.Trimesh(np.asarray(true.vertices), np.asarray(true.faces))
        target_v = 2.0 * trimesh.sample.sample_surface(tm, 3000, seed=4)[0] @ rot.T + 1.0
        target_f, target = None, target_v
    fit = qsa.fit_curvature_potential(source, target, loss="chamfer", max_steps=12)
    print(fit.solver, fit.steps, fit.loss, fit.distance, fit.gradient_ratio)
    ref, e = _dense_chamfer(fit.vertices, np.asarray(source.faces), target_v, target_f)
    # closest points re-found at the returned vertices can only be closer
    assert ref <= fit.loss * (1 + 1e-9) and ref >= 0.9 * fit.loss
    # the start: ρ = 0 posed by the area-weighted centroid and radius, as the fit starts
    x0 = np.asarray(source.vertices)
    a = np.ones(len(target_v)) if target_f is None else _vertex_areas(target_v, target_f)
    m = _vertex_areas(x0, np.asarray(source.faces))
    a, m = a / a.sum(), m / m.sum()
    c, c0 = a @ target_v, m @ x0
    x0 = c + (x0 - c0) * np.sqrt((a @ np.sum((target_v - c) ** 2, 1))
                                 / (m @ np.sum((x0 - c0) ** 2, 1)))
    _, e0 = _dense_chamfer(x0, np.asarray(source.faces), target_v, target_f)
    print(f"target-to-fit mean {e0.mean():.3e} -> {e.mean():.3e}, max {e.max():.3e}")
    # a cloud's nearest samples leave a floor (sample spacing) the mesh target does not
    assert e.mean() < 0.3 * e0.mean()
    assert fit.gradient_ratio < 5e-2 and fit.stationary == (fit.gradient_ratio <= 1e-4)
    assert fit.solver == "icp+newton_cg (chamfer)"  # the fit's default solver on each assignment


def test_chamfer_fit_validates_before_computing():
    source = _bumpy(1)
    with pytest.raises(ValueError, match="loss=.chamfer. takes solver=.bfgs. or one of"):
        qsa.fit_curvature_potential(source, np.zeros((50, 3)), loss="chamfer",
                                    solver="levenberg_marquardt")
    with pytest.raises(ValueError, match="max_steps"):
        qsa.fit_curvature_potential(source, np.ones((50, 3)), loss="chamfer", max_steps=0)
    with pytest.raises(qsa.MeshError, match="NaN"):
        qsa.fit_curvature_potential(source, np.full((50, 3), np.nan), loss="chamfer")
