"""Body models (thesis tables 3.2, 3.3) and the pose vector maps of 3.5.1."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import DE_LEVA, get_body_model


@pytest.mark.parametrize("name,nbody,ndof", [("vondrak13", 13, 31), ("vondrak18", 18, 43)])
def test_model_structure(name, nbody, ndof):
    b = get_body_model(name)
    assert b.nbody == nbody and b.ndof == ndof
    assert abs(sum(p.mass for p in b.parts) - 75.0) < 1e-6
    assert len(b.markers) == 15
    lim = b.joint_limits()
    assert lim.shape == (ndof - 6, 2) and np.all(lim[:, 0] < lim[:, 1])


def test_table_3_3_joint_types():
    b = get_body_model("vondrak18")
    types = {p.joint_name: p.joint for p in b.parts}
    assert types["spine"] == types["clavicle"] == types["neck"] == "ball"
    assert types["r_hip"] == types["l_hip"] == "saddle"
    assert types["r_knee"] == types["r_elbow"] == types["r_ball"] == "hinge"
    assert types["r_ankle"] == types["r_wrist"] == types["r_shoulder"] == "ball"


def test_de_leva_masses_and_scaling():
    b = get_body_model("vondrak18", height=1.60, mass=60.0)
    thigh = b.parts[b.part_index("l_thigh")]
    assert abs(thigh.mass - DE_LEVA["thigh"][0] * 60.0) < 1e-9
    base = get_body_model("vondrak18")
    t0 = base.parts[base.part_index("l_thigh")]
    np.testing.assert_allclose(np.array(thigh.inertia) / np.array(t0.inertia),
                               (60 / 75) * (1.6 / 1.75) ** 2)
    k = Kinematics(b)
    x, q = k.forward(k.stand_pose())
    head = k.markers(x, q)[2]
    assert 1.40 < float(head[2]) < 1.50  # scaled stature
    with pytest.raises(ValueError, match="mass"):
        get_body_model("vondrak18", mass=-1.0)
    with pytest.raises(ValueError, match="unknown body model"):
        get_body_model("vondrak99")


def _random_pose(b, rng):
    lim = b.joint_limits()
    q = np.zeros(b.ndof)
    q[:3] = rng.normal(size=3)
    q[3:6] = rng.uniform(-1, 1, 3) * [3.0, 1.2, 3.0]
    q[6:] = rng.uniform(lim[:, 0], lim[:, 1]) * 0.95
    return q


@pytest.mark.parametrize("name", ["vondrak13", "vondrak18"])
def test_fk_ik_round_trip(name):
    b = get_body_model(name)
    k = Kinematics(b)
    fk = jax.jit(k.forward)
    ik = jax.jit(k.inverse)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = _random_pose(b, rng)
        x, quat = fk(jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(np.asarray(ik(x, quat)), q, atol=2e-4)


@pytest.mark.parametrize("name", ["vondrak13", "vondrak18"])
def test_pose_velocity_maps(name):
    """qdot -> body twists -> qdot (eqs. 3.161-3.163), and the twists against finite
    differences of forward kinematics."""
    b = get_body_model(name)
    k = Kinematics(b)
    rng = np.random.default_rng(2)
    q = jnp.asarray(_random_pose(b, rng), jnp.float32)
    qd = jnp.asarray(rng.normal(size=b.ndof), jnp.float32)
    x, quat = k.forward(q)
    lin, ang = k.forward_velocity(q, qd)
    np.testing.assert_allclose(np.asarray(k.velocity_inverse(quat, lin, ang, q)), qd,
                               atol=2e-4)
    # finite differences: joint angles advance by qd, the root rotates by omega = qd[3:6]
    h = 1e-3
    from physcap_jax.math.rotations import euler_to_mat, mat_to_euler

    r0 = euler_to_mat(q[3:6], "zyx")
    w = qd[3:6]
    wx = jnp.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    r1 = jax.scipy.linalg.expm(h * wx) @ r0
    q1 = q + h * qd
    q1 = q1.at[3:6].set(mat_to_euler(r1, "zyx"))
    x1, _ = k.forward(q1)
    np.testing.assert_allclose(np.asarray((x1 - x) / h), np.asarray(lin), atol=2e-2)


def test_markers_stand_pose():
    b = get_body_model("vondrak18")
    k = Kinematics(b)
    x, quat = k.forward(k.stand_pose())
    m = np.asarray(k.markers(x, quat))
    assert m.shape == (15, 3)
    assert m[1, 2] > m[0, 2] and m[2, 2] > m[1, 2]  # pelvis < thorax < head
    assert m[3, 1] > 0 and m[6, 1] < 0  # left is +y
    assert m[11, 2] < m[10, 2] < m[9, 2]  # ankle < knee < hip
