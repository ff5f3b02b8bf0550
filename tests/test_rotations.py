"""math.rotations: every conversion against scipy.spatial.transform.Rotation and jaxlie
(independent implementations), JAX versions against their numpy twins, round trips, and
body.kinematics forward kinematics (JAX) against its numpy twin. Property tests
(hypothesis) draw the inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from physcap_jax.body.kinematics import ROOT_ORDER, Kinematics
from physcap_jax.body.models import BODY_MODELS
from physcap_jax.math import rotations as M

FAST = settings(max_examples=50, deadline=None)
# every Euler order the body models and the root use
ORDERS = sorted({ROOT_ORDER} | {p.order for b in BODY_MODELS.values() for p in b.parts[1:]})
TAIT_BRYAN = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"]

angle = st.floats(-np.pi + 1e-3, np.pi - 1e-3)


@st.composite
def quats(draw, n=8):
    """(n, 4) unit wxyz quaternions (not close to zero before normalising)."""
    q = draw(arrays(np.float64, (n, 4), elements=st.floats(-1.0, 1.0)))
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 1e-2, q, [1.0, 0.0, 0.0, 0.0])
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _scipy(q_wxyz) -> Rotation:
    return Rotation.from_quat(np.asarray(q_wxyz)[..., [1, 2, 3, 0]])


def test_orders_cover_the_models():
    assert "zyx" in ORDERS and {len(o) for o in ORDERS} == {1, 2, 3}


# --------------------------------------------------------------------------- quaternions


@FAST
@given(quats())
def test_quat_to_mat_matches_scipy_and_jaxlie(q):
    m = M.quat_to_mat_np(q)
    np.testing.assert_allclose(m, _scipy(q).as_matrix(), atol=1e-12)
    lie = np.stack([np.asarray(jaxlie.SO3(wxyz=jnp.asarray(x)).as_matrix()) for x in q])
    np.testing.assert_allclose(m, lie, atol=1e-6)
    np.testing.assert_allclose(np.asarray(M.quat_to_mat(jnp.asarray(q, jnp.float32))), m,
                               atol=1e-6)
    # the numpy twin normalises its input
    np.testing.assert_allclose(M.quat_to_mat_np(2.5 * q), m, atol=1e-12)


@FAST
@given(quats())
def test_rotation_matrices_are_orthonormal(q):
    m = M.quat_to_mat_np(q)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)


@FAST
@given(quats())
def test_quat_mat_round_trip_up_to_sign(q):
    back = M.mat_to_quat_np(M.quat_to_mat_np(q))
    assert np.all(back[:, 0] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, 1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-12)
    # scipy's matrix -> quaternion with the same sign rule (w >= 0; at w = 0 exactly the
    # sign is a free choice and the two may differ)
    ref = _scipy(q).as_quat()[:, [3, 0, 1, 2]]
    ref *= np.where(ref[:, :1] < 0, -1.0, 1.0)
    ref *= np.where((np.abs(ref[:, :1]) < 1e-12) & (np.sum(ref * back, 1, keepdims=True) < 0),
                    -1.0, 1.0)
    np.testing.assert_allclose(back, ref, atol=1e-12)
    # JAX twin (float32)
    bj = np.asarray(M.mat_to_quat(jnp.asarray(M.quat_to_mat_np(q), jnp.float32)))
    np.testing.assert_allclose(np.abs(np.sum(bj * q, 1)), 1.0, atol=1e-5)
    lie = np.stack([np.asarray(jaxlie.SO3.from_matrix(jnp.asarray(m, jnp.float32)).wxyz)
                    for m in M.quat_to_mat_np(q)])
    np.testing.assert_allclose(np.abs(np.sum(lie * back, 1)), 1.0, atol=1e-5)


def test_mat_to_quat_half_turns():
    # w = 0: the largest-denominator branch of every axis and diagonal
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1],
                     [1, 1, 1], [1, -1, 1]], float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    m = Rotation.from_rotvec(np.pi * axes).as_matrix()
    q = M.mat_to_quat_np(m)
    np.testing.assert_allclose(np.abs(q[:, 0]), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(q[:, 1:] * axes, 1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(M.quat_to_mat_np(q), m, atol=1e-12)


@FAST
@given(quats(), arrays(np.float64, (8, 3), elements=st.floats(-2.0, 2.0)))
def test_rotate_and_quat_mul(q, v):
    qj = jnp.asarray(q, jnp.float32)
    np.testing.assert_allclose(np.asarray(M.rotate(qj, jnp.asarray(v, jnp.float32))),
                               _scipy(q).apply(v), atol=1e-5)
    p = np.roll(q, 1, axis=0)
    prod = np.asarray(M.quat_mul(qj, jnp.asarray(p, jnp.float32)))
    np.testing.assert_allclose(M.quat_to_mat_np(prod),
                               M.quat_to_mat_np(q) @ M.quat_to_mat_np(p), atol=1e-5)
    ident = np.asarray(M.quat_mul(qj, M.quat_conj(qj)))
    np.testing.assert_allclose(ident, np.broadcast_to([1.0, 0, 0, 0], ident.shape), atol=1e-6)


# --------------------------------------------------------------------------- Euler angles


@FAST
@given(st.integers(0, 2), arrays(np.float64, (6,), elements=st.floats(-7.0, 7.0)))
def test_axis_rot_matches_scipy(axis, a):
    ref = Rotation.from_rotvec(np.outer(a, np.eye(3)[axis])).as_matrix()
    np.testing.assert_allclose(M.axis_rot_np(axis, a), ref, atol=1e-12)
    np.testing.assert_allclose(np.asarray(M.axis_rot(axis, jnp.asarray(a, jnp.float32))), ref,
                               atol=1e-5)


@pytest.mark.parametrize("order", ORDERS + [o for o in TAIT_BRYAN if o not in ORDERS])
@FAST
@given(data=st.data())
def test_euler_to_mat_matches_scipy(order, data):
    a = data.draw(arrays(np.float64, (4, len(order)), elements=st.floats(-7.0, 7.0)))
    m = M.euler_to_mat_np(a, order)
    # scipy: upper-case axes are intrinsic rotations, R = R_0 R_1 R_2
    ref = Rotation.from_euler(order.upper(), a).as_matrix()
    np.testing.assert_allclose(m, ref, atol=1e-12)
    np.testing.assert_allclose(np.asarray(M.euler_to_mat(jnp.asarray(a, jnp.float32), order)),
                               m, atol=1e-5)


@pytest.mark.parametrize("order", ORDERS + [o for o in TAIT_BRYAN if o not in ORDERS])
@FAST
@given(data=st.data())
def test_euler_round_trip(order, data):
    """mat -> Euler -> mat for angles inside the ranges where the angles are unique:
    (-pi, pi), the middle one of three within (-pi/2, pi/2) (away from gimbal lock)."""
    a = data.draw(arrays(np.float64, (4, len(order)), elements=angle))
    if len(order) == 3:
        a[:, 1] = np.clip(a[:, 1], -np.pi / 2 + 1e-2, np.pi / 2 - 1e-2)
    m = M.euler_to_mat_np(a, order)
    back = M.mat_to_euler_np(m, order)
    np.testing.assert_allclose(back, a, atol=1e-9)
    bj = np.asarray(M.mat_to_euler(jnp.asarray(m, jnp.float32), order))
    np.testing.assert_allclose(bj, a, atol=2e-3)  # float32 near the range ends
    np.testing.assert_allclose(M.euler_to_mat_np(bj, order), m, atol=1e-5)


@FAST
@given(arrays(np.float64, (8, 3), elements=st.floats(-7.0, 7.0)))
def test_rpy_composition(rpy):
    m = M.rpy_to_mat_np(rpy)
    rx, ry, rz = (M.axis_rot_np(k, rpy[:, k]) for k in range(3))
    np.testing.assert_array_equal(m, rz @ ry @ rx)
    # scipy: lower-case axes are extrinsic (fixed) rotations applied x, then y, then z
    np.testing.assert_allclose(m, Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)
    lie = np.stack([np.asarray(jaxlie.SO3.from_rpy_radians(*r).as_matrix()) for r in rpy])
    np.testing.assert_allclose(m, lie, atol=1e-5)
    np.testing.assert_allclose(np.asarray(M.rpy_to_mat(jnp.asarray(rpy, jnp.float32))), m,
                               atol=1e-5)
    # rpy is the reversed intrinsic zyx product: the root's Euler angles
    np.testing.assert_allclose(M.euler_to_mat_np(rpy[:, ::-1], "zyx"), m, atol=1e-12)


@FAST
@given(arrays(np.float64, (8, 3), elements=st.floats(-1.0, 1.0)),
       arrays(np.float64, (8,), elements=st.floats(0.0, np.pi - 1e-3)))
def test_so3_log_matches_scipy_and_jaxlie(axis, ang):
    n = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = np.where(n > 1e-2, axis / np.where(n > 1e-2, n, 1.0), [1.0, 0.0, 0.0])
    rotvec = axis * ang[:, None]
    m = Rotation.from_rotvec(rotvec).as_matrix()
    log = M.so3_log_np(m)
    # the axis comes from the antisymmetric part: accurate unless the angle is close to pi
    tol = 1e-9 / np.maximum(np.sin(ang), 1e-3)
    assert np.all(np.linalg.norm(log - rotvec, axis=1) <= tol + 1e-12)
    lie = np.stack([np.asarray(jaxlie.SO3.from_matrix(jnp.asarray(r, jnp.float32)).log())
                    for r in m])
    np.testing.assert_allclose(log, lie, atol=2e-3)


# --------------------------------------------------------------------------- kinematics


_COMPILED: dict = {}


def _compiled(name):
    """(kin, jitted forward, jitted inverse) of a body model, built once."""
    if name not in _COMPILED:
        kin = Kinematics(BODY_MODELS[name])
        _COMPILED[name] = (kin, jax.jit(kin.forward), jax.jit(kin.inverse))
    return _COMPILED[name]


@pytest.mark.parametrize("name", sorted(BODY_MODELS))
@FAST
@given(data=st.data())
def test_forward_kinematics_jax_matches_numpy(name, data):
    kin, forward, inverse = _compiled(name)
    lim = kin.body.joint_limits()
    u = data.draw(arrays(np.float64, (kin.ndof,), elements=st.floats(0.0, 1.0)))
    q = np.empty(kin.ndof)
    q[0:3] = 2 * u[0:3] - 1
    q[3:6] = (2 * u[3:6] - 1) * np.pi
    q[4] = (2 * u[4] - 1) * (np.pi / 2 - 0.05)  # root pitch away from gimbal lock
    q[6:] = lim[:, 0] + u[6:] * (lim[:, 1] - lim[:, 0])
    pos, mats = kin.forward_np(q[None])
    xp, xq = forward(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(pos[0], np.asarray(xp), atol=2e-5)
    np.testing.assert_allclose(mats[0], M.quat_to_mat_np(np.asarray(xq)), atol=2e-5)
    # joints meet: each child's anchor is where its parent's is
    for i in range(1, kin.nbody):
        p = kin.parent[i]
        np.testing.assert_allclose(pos[0, p] + mats[0, p] @ kin.anchor_parent[i],
                                   pos[0, i] + mats[0, i] @ kin.anchor_child[i], atol=1e-12)
    # the root orientation comes back from the body states
    back = np.asarray(inverse(jnp.asarray(pos[0], jnp.float32),
                              jnp.asarray(M.mat_to_quat_np(mats[0]), jnp.float32)))
    np.testing.assert_allclose(M.euler_to_mat_np(back[3:6], ROOT_ORDER), mats[0, 0], atol=1e-5)
