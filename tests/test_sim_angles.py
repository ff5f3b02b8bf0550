"""Vectorised joint angles and dual axes (sim.angles) against the per-joint formulas
(math.rotations.mat_to_euler, euler_rate_matrix and body.kinematics._dual_rows), joint by
joint in a plain loop, on random poses of both body models."""

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.kinematics import _dual_rows
from physcap_jax.body.models import get_body_model
from physcap_jax.math.rotations import (
    euler_rate_matrix,
    euler_to_mat,
    mat_to_euler,
    quat_to_mat,
)
from physcap_jax.sim.angles import dof_axes_world, euler_angles, relative_rotations
from physcap_jax.sim.model import build_model


def _loop_reference(model, mats):
    t = model.topo
    ang, axes = [], []
    for j in t.dof_joints:
        rel = mats[t.jnt_parent[j]].T @ mats[t.jnt_child[j]]
        a = mat_to_euler(rel, t.jnt_order[j])
        ang.append(a)
        e = euler_rate_matrix(a, t.jnt_order[j])
        axes.append(_dual_rows(e) @ mats[t.jnt_parent[j]].T)
    return jnp.concatenate(ang), jnp.concatenate(axes, 0)


@pytest.mark.parametrize("name", ["vondrak18", "vondrak13"])
def test_vectorised_angles_and_axes_match_per_joint_loop(name):
    model, info = build_model(get_body_model(name))
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = np.asarray(info.kin.stand_pose(jnp.float32), np.float64)
        q[3:] += rng.normal(0.0, 0.6, q.shape[0] - 3)
        _, xq = info.kin.forward(jnp.asarray(q, jnp.float32))
        mats = quat_to_mat(xq)
        a_ref, ax_ref = _loop_reference(model, mats)
        a = euler_angles(model.topo, relative_rotations(model.topo, mats))
        np.testing.assert_allclose(a, a_ref, atol=5e-5)
        ax = dof_axes_world(model.topo, mats, a_ref)
        scale = np.maximum(1.0, np.abs(np.asarray(ax_ref)))
        np.testing.assert_array_less(np.abs(np.asarray(ax) - np.asarray(ax_ref)) / scale, 1e-4)
        # and they reproduce each joint's relative rotation (FK poses satisfy the joints)
        rel = relative_rotations(model.topo, mats)
        t = model.topo
        for k, j in enumerate(t.dof_joints):
            s = t.jnt_dof_start[j]
            e = euler_to_mat(a[s:s + t.jnt_ndof[j]], t.jnt_order[j])
            np.testing.assert_allclose(e, rel[k], atol=1e-5)
