"""Property tests of qsa_jax.quaternion (thesis Ch. 2.1, Eq. 2.4 and 4.1).

Independent references: the Hamilton product in scalar/vector form written here with NumPy,
Hamilton's multiplication table, scipy.spatial.transform.Rotation, and the algebraic identities
themselves. Floats are bounded to [-10, 10]; tolerances are relative to the natural scale of each
expression (the product of the norms involved).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

import qsa_jax  # noqa: F401
from qsa_jax import quaternion as Q

RTOL = 1e-13
settings.register_profile("qsa", max_examples=60, deadline=None, derandomize=True)
settings.load_profile("qsa")

# bounded, and tiny magnitudes flushed to 0 (products of subnormals underflow and make any
# relative tolerance meaningless)
finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False).map(
    lambda x: 0.0 if abs(x) < 1e-8 else x
)
quats = arrays(np.float64, 4, elements=finite)
vecs = arrays(np.float64, 3, elements=finite)

# jit once so that hypothesis' many examples are cheap
mul = jax.jit(Q.multiply)
conj = jax.jit(Q.conjugate)
Lm = jax.jit(Q.left_matrix)
Rm = jax.jit(Q.right_matrix)
Cm = jax.jit(Q.complex_matrix)
to_c = jax.jit(Q.to_complex)
from_c = jax.jit(Q.from_complex)
rot = jax.jit(Q.rotate)
inv = jax.jit(Q.inverse)


def np_hamilton(p, q):
    """(p0 q0 − p·q, p0 q + q0 p + p × q): the vector form, independent of the library's components."""
    p, q = np.asarray(p), np.asarray(q)
    return np.concatenate(
        [[p[0] * q[0] - p[1:] @ q[1:]], p[0] * q[1:] + q[0] * p[1:] + np.cross(p[1:], q[1:])]
    )


def close(a, b, scale):
    a, b = np.asarray(a), np.asarray(b)
    assert np.max(np.abs(a - b), initial=0.0) <= RTOL * max(scale, 1e-300), (a, b)


def n(q):
    return float(np.linalg.norm(q))


# -- the product ----------------------------------------------------------------------------------


def test_hamilton_table():
    one, i, j, k = np.eye(4)
    table = [
        (i, i, -one), (j, j, -one), (k, k, -one),
        (i, j, k), (j, k, i), (k, i, j),
        (j, i, -k), (k, j, -i), (i, k, -j),
        (one, i, i), (j, one, j),
    ]
    for a, b, c in table:
        np.testing.assert_array_equal(np.asarray(Q.multiply(a, b)), c)
    np.testing.assert_array_equal(np.asarray(Q.multiply(Q.multiply(i, j), k)), -one)  # ijk = −1


@given(quats, quats)
def test_multiply_matches_vector_form(p, q):
    close(mul(p, q), np_hamilton(p, q), n(p) * n(q))


@given(quats, quats)
def test_multiply_matches_scipy_rotation_composition(p, q):
    assume(n(p) > 1e-3 and n(q) > 1e-3)
    pu, qu = p / n(p), q / n(q)
    # scipy uses scalar-last quaternions and the Hamilton product for composition r_p * r_q
    r = Rotation.from_quat(np.r_[pu[1:], pu[0]]) * Rotation.from_quat(np.r_[qu[1:], qu[0]])
    ref = r.as_quat()
    ref = np.r_[ref[3], ref[:3]]
    got = np.asarray(mul(pu, qu))
    sign = 1.0 if got @ ref >= 0 else -1.0  # a rotation fixes a unit quaternion up to sign
    assert np.max(np.abs(got - sign * ref)) <= 1e-12


@given(quats, quats, quats)
def test_associativity(p, q, r):
    close(mul(mul(p, q), r), mul(p, mul(q, r)), n(p) * n(q) * n(r))


@given(quats, quats)
def test_norm_is_multiplicative(p, q):
    got = float(Q.norm(mul(p, q)))
    assert abs(got - n(p) * n(q)) <= RTOL * n(p) * n(q) + 1e-300
    assert abs(float(Q.squared_norm(p)) - p @ p) <= RTOL * (p @ p)


@given(quats, quats)
def test_conjugate_reverses_products(p, q):
    close(conj(mul(p, q)), mul(conj(q), conj(p)), n(p) * n(q))
    close(mul(p, conj(p)), [p @ p, 0, 0, 0], p @ p)  # q q̄ = |q|²


@given(quats)
def test_inverse(q):
    assume(n(q) > 1e-3)
    close(mul(inv(q), q), [1.0, 0, 0, 0], 1.0)
    close(mul(q, inv(q)), [1.0, 0, 0, 0], 1.0)


@given(vecs)
def test_vector_roundtrip(v):
    qv = np.asarray(Q.from_vector(v))
    assert qv[0] == 0.0
    np.testing.assert_array_equal(np.asarray(Q.vector_part(qv)), v)


def test_broadcasting_matches_loop():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5, 7, 4))
    q = rng.normal(size=(7, 4))
    got = np.asarray(Q.multiply(p, q))
    ref = np.array([[np_hamilton(p[a, b], q[b]) for b in range(7)] for a in range(5)])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(ref).max())


# -- real matrix representations ------------------------------------------------------------------


@given(quats, quats)
def test_left_matrix_acts_and_is_homomorphism(p, q):
    close(Lm(p) @ q, np_hamilton(p, q), n(p) * n(q))
    close(Lm(p) @ Lm(q), Lm(mul(p, q)), n(p) * n(q))
    close(Lm(conj(p)), np.asarray(Lm(p)).T, n(p))  # L(q̄) = L(q)ᵀ
    close(np.asarray(Lm(p)).T @ Lm(p), (p @ p) * np.eye(4), p @ p)  # |q| times orthogonal


@given(quats, quats, quats)
def test_right_matrix_anti_homomorphism_commutes_with_left(p, q, r):
    close(Rm(q) @ p, np_hamilton(p, q), n(p) * n(q))
    close(Rm(p) @ Rm(q), Rm(mul(q, p)), n(p) * n(q))
    close(Lm(p) @ Rm(q), Rm(q) @ Lm(p), n(p) * n(q))  # (p r) q = p (r q)
    close(Lm(p) @ Rm(q) @ r, np_hamilton(np_hamilton(p, r), q), n(p) * n(q) * n(r))


# -- complex representation -----------------------------------------------------------------------


def test_complex_matrix_of_basis():
    """1, i, j, k map to I, diag(i, −i), [[0, −1], [1, 0]], [[0, −i], [−i, 0]] (z1 = w + xi, z2 = y − zi)."""
    one, i, j, k = np.eye(4)
    expected = [
        np.eye(2),
        np.diag([1j, -1j]),
        np.array([[0, -1], [1, 0]]),
        np.array([[0, -1j], [-1j, 0]]),
    ]
    for b, ref in zip((one, i, j, k), expected):
        np.testing.assert_array_equal(np.asarray(Q.complex_matrix(b)), ref)


@given(quats, quats)
def test_complex_matrix_preserves_products_and_adjoints(p, q):
    close(Cm(mul(p, q)), Cm(p) @ Cm(q), n(p) * n(q))
    close(Cm(conj(q)), np.conj(np.asarray(Cm(q))).T, n(q))
    close(np.linalg.det(np.asarray(Cm(q))), q @ q, q @ q)  # det = |q|²
    close(Cm(p + q), np.asarray(Cm(p)) + np.asarray(Cm(q)), n(p) + n(q))  # real-linear


@given(quats, quats)
def test_to_complex_roundtrip_and_action(p, q):
    z = np.asarray(to_c(q))
    close(from_c(z), q, n(q))
    assert abs(np.linalg.norm(z) - n(q)) <= RTOL * n(q) + 1e-300  # isometry
    close(to_c(mul(p, q)), np.asarray(Cm(p)) @ z, n(p) * n(q))
    close(to_c(q), np.asarray(Cm(q))[:, 0], n(q))  # first column


# -- rotations ------------------------------------------------------------------------------------


@given(vecs, vecs, st.floats(-2 * np.pi, 2 * np.pi))
def test_rotate_matches_scipy_right_handed(v, axis, angle):
    assume(np.linalg.norm(axis) > 1e-2)
    u = axis / np.linalg.norm(axis)
    q = np.asarray(Q.from_axis_angle(axis, angle))
    assert abs(n(q) - 1.0) <= 1e-14
    ref = Rotation.from_rotvec(angle * u).apply(v)
    close(rot(v, q), ref, n(v))
    # the convention v ↦ q̄ v q, spelled out with the NumPy product
    close(rot(v, q), np_hamilton(np_hamilton(q * [1, -1, -1, -1], np.r_[0.0, v]), q)[1:], n(v))


@given(vecs, quats)
def test_rotate_scales_by_squared_norm(v, q):
    assume(n(q) > 1e-3)
    u = q / n(q)
    close(rot(v, q), (q @ q) * np.asarray(rot(v, u)), (q @ q) * n(v))


def test_rotate_quarter_turn_about_z():
    """Right-handed: +90° about z takes x to y."""
    q = Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(np.asarray(Q.rotate(np.array([1.0, 0, 0]), q)), [0, 1, 0], atol=1e-15)


@given(vecs, st.floats(1e-3, np.pi - 1e-3), st.booleans())
def test_to_axis_angle_inverts_from_axis_angle(axis, angle, negate):
    assume(np.linalg.norm(axis) > 1e-2)
    u = axis / np.linalg.norm(axis)
    q = np.asarray(Q.from_axis_angle(axis, angle))
    if negate:  # −q is the same rotation
        q = -q
    got_axis, got_angle = Q.to_axis_angle(q)
    assert abs(float(got_angle) - angle) <= 1e-12
    # the axis is −q_v / sin(θ/2): conditioned like 1/sin(θ/2) ≤ 2000 here
    np.testing.assert_allclose(np.asarray(got_axis), u, rtol=0, atol=1e-15 / np.sin(angle / 2) + 1e-14)
    # the rotation vector matches scipy's reading of the same rotation
    rv = Rotation.from_quat(np.r_[-q[1:], q[0]]).as_rotvec()  # our q is cos − sin·u
    np.testing.assert_allclose(float(got_angle) * np.asarray(got_axis), rv, rtol=0, atol=1e-10)


def test_to_axis_angle_identity():
    axis, angle = Q.to_axis_angle(np.array([2.0, 0, 0, 0]))
    assert float(angle) == 0.0
    np.testing.assert_array_equal(np.asarray(axis), [1.0, 0, 0])


def test_jit_vmap_grad():
    """Pure JAX: vmap over a batch equals the batched call; grad of |pq|² equals 2|q|² p."""
    rng = np.random.default_rng(1)
    p, q = rng.normal(size=(2, 6, 4))
    np.testing.assert_allclose(np.asarray(jax.vmap(Q.multiply)(p, q)), np.asarray(Q.multiply(p, q)), rtol=1e-15)
    g = jax.grad(lambda a: Q.squared_norm(Q.multiply(a, q[0])))(p[0])
    np.testing.assert_allclose(np.asarray(g), 2 * (q[0] @ q[0]) * p[0], rtol=1e-13)
