"""Pose vectors q = (root position, root rotation, joint angles) of thesis 3.5.1 and their
maps to and from maximal-coordinate body states.

- root position q[0:3]: world position of the pelvis centre of mass;
- root rotation q[3:6]: Euler angles (z, y, x) of the pelvis frame (yaw, pitch, roll);
- joint angles: per part in model order, the Euler angles of R_parent^T R_child in the
  joint's axis order (ball 3, saddle 2, hinge 1).

Pose velocity (eqs. 3.161-3.163): qdot[0:3] = pelvis linear velocity, qdot[3:6] = pelvis
angular velocity in world axes (eq. 3.162: w_i . omega_root with w_i the world axes), and
each joint angle rate exactly d(angle)/dt = w_i . (omega_child - omega_parent) where w_i
is the dual (reciprocal) basis of the joint's Euler-rate axes, so motors and limits act on
the true Euler angles.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from physcap_jax.body.models import JOINT_DOFS, BodyModel
from physcap_jax.math.rotations import (
    euler_rate_matrix,
    euler_to_mat,
    euler_to_mat_np,
    mat_to_euler,
    mat_to_quat,
    quat_to_mat,
)

__all__ = ["MIN_COS", "ROOT_ORDER", "Kinematics"]

ROOT_ORDER = "zyx"
# the middle Euler angle's cosine is clamped away from 0 when inverting rate matrices
MIN_COS = 0.05


class Kinematics:
    """Static kinematic tables of a body model plus jit/vmap/grad-able maps."""

    def __init__(self, body: BodyModel):
        self.body = body
        parts = body.parts
        self.nbody = len(parts)
        self.ndof = body.ndof
        self.parent = np.array([p.parent for p in parts])
        com = np.array([p.com for p in parts], float)
        anchor = np.array([p.anchor for p in parts], float)
        self.anchor_child = anchor - com  # child frame (rest frames are world-aligned)
        self.anchor_parent = np.where(self.parent[:, None] >= 0,
                                      anchor - com[np.maximum(self.parent, 0)], 0.0)
        self.orders = [p.order for p in parts]
        self.joint_types = [p.joint for p in parts]
        self.slices = body.dof_slices()
        self.rest_com = com
        self.markers_part = np.array([i for i, _ in body.markers])
        self.markers_local = np.array([o for _, o in body.markers], float)

    # -- forward --------------------------------------------------------------------------
    def joint_rotations(self, q):
        """Relative rotation R_parent^T R_child per part (root: world rotation)."""
        rots = [euler_to_mat(q[3:6], ROOT_ORDER)]
        for i in range(1, self.nbody):
            rots.append(euler_to_mat(q[self.slices[i]], self.orders[i]))
        return rots

    def forward(self, q):
        """q (ndof,) -> body CoM positions (B, 3), orientations wxyz (B, 4)."""
        pos, mats = self.forward_mats(q)
        return pos, mat_to_quat(mats)

    def forward_mats(self, q, anchor_parent=None, anchor_child=None):
        """q (ndof,) -> body CoM positions (B, 3) and orientation matrices (B, 3, 3).

        Args:
            q: (ndof,) pose.
            anchor_parent, anchor_child: (B, 3) joint anchors in the parent and child
                frames of another (e.g. per-segment scaled) geometry of the same topology,
                possibly traced; default this model's.
        """
        ap = self.anchor_parent if anchor_parent is None else anchor_parent
        ac = self.anchor_child if anchor_child is None else anchor_child
        rel = self.joint_rotations(q)
        pos = [q[0:3]]
        mats = [rel[0]]
        for i in range(1, self.nbody):
            p = self.parent[i]
            r = mats[p] @ rel[i]
            x = pos[p] + mats[p] @ ap[i] - r @ ac[i]
            mats.append(r)
            pos.append(x)
        return jnp.stack(pos), jnp.stack(mats)

    def forward_np(self, q, anchor_parent=None, anchor_child=None):
        """Numpy twin of `forward` for a batch: host-side float64, no compilation.

        Args:
            q: (T, ndof) poses.
            anchor_parent, anchor_child: (B, 3) joint anchors in the parent and child
                frames of another (e.g. per-segment scaled) geometry of the same topology;
                default this model's.

        Returns:
            CoM positions (T, B, 3) and orientation matrices (T, B, 3, 3).
        """
        q = np.asarray(q, float)
        ap = self.anchor_parent if anchor_parent is None else np.asarray(anchor_parent, float)
        ac = self.anchor_child if anchor_child is None else np.asarray(anchor_child, float)
        pos = [q[:, 0:3]]
        mats = [euler_to_mat_np(q[:, 3:6], ROOT_ORDER)]
        for i in range(1, self.nbody):
            p = self.parent[i]
            r = mats[p] @ euler_to_mat_np(q[:, self.slices[i]], self.orders[i])
            pos.append(pos[p] + mats[p] @ ap[i] - r @ ac[i])
            mats.append(r)
        return np.stack(pos, 1), np.stack(mats, 1)

    def forward_velocity(self, q, qdot):
        """Body linear and angular velocities (B, 3) each from (q, qdot)."""
        rel = self.joint_rotations(q)
        mats = [rel[0]]
        lin = [qdot[0:3]]
        ang = [qdot[3:6]]
        for i in range(1, self.nbody):
            p = self.parent[i]
            r = mats[p] @ rel[i]
            a = q[self.slices[i]]
            e = euler_rate_matrix(a, self.orders[i])
            w = ang[p] + mats[p] @ (e @ qdot[self.slices[i]])
            rp = mats[p] @ self.anchor_parent[i]
            rc = r @ self.anchor_child[i]
            v = lin[p] + jnp.cross(ang[p], rp) - jnp.cross(w, rc)
            mats.append(r)
            lin.append(v)
            ang.append(w)
        return jnp.stack(lin), jnp.stack(ang)

    # -- inverse --------------------------------------------------------------------------
    def inverse(self, xpos, xquat):
        """Body states -> q. Exact for states that satisfy the joint constraints."""
        mats = quat_to_mat(xquat)
        parts = [xpos[0], mat_to_euler(mats[0], ROOT_ORDER)]
        for i in range(1, self.nbody):
            rel = mats[self.parent[i]].T @ mats[i]
            parts.append(mat_to_euler(rel, self.orders[i]))
        return jnp.concatenate(parts)

    def dof_axes_world(self, xquat, q=None):
        """Dual axes w_i (nang, 3) in world frame: qdot_i = w_i . (omega_child - omega_parent).

        Also returns the parent and child body index of every angular DOF.
        """
        mats = quat_to_mat(xquat)
        if q is None:
            q = self.inverse(jnp.zeros((self.nbody, 3), xquat.dtype), xquat)
        axes = []
        for i in range(1, self.nbody):
            a = q[self.slices[i]]
            e = euler_rate_matrix(a, self.orders[i])  # (3, n) in parent frame
            axes.append(_dual_rows(e) @ mats[self.parent[i]].T)
        return jnp.concatenate(axes, 0)

    def velocity_inverse(self, xquat, lin, ang, q=None):
        """Body twists -> qdot (eqs. 3.161-3.163)."""
        w = self.dof_axes_world(xquat, q)
        par, chi = self.dof_bodies()
        rel = ang[chi] - ang[par]
        return jnp.concatenate([lin[0], ang[0], jnp.sum(w * rel, -1)])

    def dof_bodies(self):
        """Parent and child body index of each angular DOF (numpy)."""
        par, chi = [], []
        for i in range(1, self.nbody):
            n = JOINT_DOFS[self.joint_types[i]]
            par += [self.parent[i]] * n
            chi += [i] * n
        return np.array(par), np.array(chi)

    # -- markers --------------------------------------------------------------------------
    def markers(self, xpos, xquat):
        """The 15 evaluation markers of docs/formats.md (15, 3) from body states."""
        mats = quat_to_mat(xquat[self.markers_part])
        return xpos[self.markers_part] + jnp.einsum("mij,mj->mi", mats, self.markers_local)

    def stand_pose(self, dtype=jnp.float32):
        """q of the rest pose standing on z = 0 (the pelvis CoM at its rest height)."""
        q = jnp.zeros(self.ndof, dtype)
        return q.at[0:3].set(jnp.asarray(self.rest_com[0], dtype))


def _dual_rows(e):
    """Rows w_k with w_k . e_j = delta_kj for the columns e_j of E (3, n), n = 1, 2, 3."""
    n = e.shape[-1]
    if n == 1:
        return e.T
    if n == 2:
        c = jnp.cross(e[:, 0], e[:, 1])
        full = jnp.stack([e[:, 0], e[:, 1], c], -1)
    else:
        full = e
    det = jnp.linalg.det(full)
    det = jnp.where(jnp.abs(det) < MIN_COS, jnp.where(det < 0, -MIN_COS, MIN_COS), det)
    # inverse via adjugate with the clamped determinant (finite at gimbal lock)
    c0, c1, c2 = full[:, 0], full[:, 1], full[:, 2]
    inv = jnp.stack([jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)]) / det
    return inv[:n]
