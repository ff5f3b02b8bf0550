"""Joint angles of all angular joints at once (vectorised over joints).

The joints of a body model use different Euler orders (ball joints yxz / xzy / xyz,
saddles yx, hinges y, ...). Computing them joint by joint makes a chain of tiny
operations per joint; on CPU each is a kernel of its own, and in the simulation step they
added up to a large share of the fixed cost. Here the relative rotations of all joints are
one array, and the Euler angles of all joints with the same number of axes come from one
set of gathers: the formulas of `math.rotations.mat_to_euler` with per-joint static axis
indices.

Every joint is also given three padded Euler slots (axis one-hot, angle; unused slots have
angle 0), so per-joint rotations such as E(a) can be built for all joints uniformly.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from physcap_jax.body.kinematics import MIN_COS
from physcap_jax.math.rotations import AXES, axis_parity, quat_mul, rotate

__all__ = [
    "JointPlan",
    "dof_axes_world",
    "euler_angles",
    "euler_quats",
    "joint_plan",
    "padded",
    "relative_rotations",
]


class JointPlan:
    """Static index plan of the angular joints of a topology (numpy): the joints with
    limit and motor rows (thesis 3.5.1 pose representation), their bodies, the matrix
    entries each Euler order reads, and the three padded Euler slots per joint."""

    def __init__(self, topo):
        dj = tuple(topo.dof_joints)
        self.joints = np.asarray(dj, int)
        self.nj = len(dj)
        self.par = np.asarray([topo.jnt_parent[j] for j in dj], int)
        self.chi = np.asarray([topo.jnt_child[j] for j in dj], int)
        nang = topo.nang
        # groups by number of Euler axes: per joint the flat indices (into its 3x3 relative
        # rotation) of the matrix entries the formulas read, and the parity
        self.groups = []
        pos = {}  # dof index -> position in the concatenated group outputs
        off = 0
        for n in (3, 2, 1):
            members = [q for q, j in enumerate(dj) if len(topo.jnt_order[j]) == n]
            if not members:
                continue
            ent, par = [], []
            for q in members:
                order = topo.jnt_order[dj[q]]
                if n == 3:
                    i, j, k = (AXES[a] for a in order)
                    s = axis_parity(i, j, k)
                    ent.append([3 * i + k, 3 * j + k, 3 * k + k, 3 * i + j, 3 * i + i])
                elif n == 2:
                    i, j = AXES[order[0]], AXES[order[1]]
                    k = 3 - i - j
                    s = axis_parity(i, j, k)
                    ent.append([3 * k + j, 3 * j + j, 3 * i + k, 3 * i + i])
                else:
                    i = AXES[order[0]]
                    j, k = (i + 1) % 3, (i + 2) % 3
                    s = 1.0
                    ent.append([3 * k + j, 3 * j + j])
                par.append(s)
                start = topo.jnt_dof_start[dj[q]]
                for a in range(n):
                    pos[start + a] = off + len(ent) - 1 + a * len(members)
            self.groups.append((n, np.asarray(members, int), np.asarray(ent, int),
                                np.asarray(par, float)))
            off += n * len(members)
        self.nout = off
        # angle of every DOF (dof order) in the concatenated group outputs
        self.dof_from = np.asarray([pos[d] for d in range(nang)], int)
        # three padded slots per joint: DOF index (nang = padding) and axis one-hot; an
        # unused slot turns about an axis the joint does not use (angle 0, so no turn; see
        # `dof_axes_world` for why its axis matters)
        slot_dof = np.full((self.nj, 3), nang, int)
        slot_axis = np.zeros((self.nj, 3, 3))
        for q, j in enumerate(dj):
            order = topo.jnt_order[j]
            used = [AXES[a] for a in order]
            free = [a for a in range(3) if a not in used]
            for a in range(3):
                if a < len(order):
                    slot_dof[q, a] = topo.jnt_dof_start[j] + a
                    slot_axis[q, a, used[a]] = 1.0
                else:
                    slot_axis[q, a, free[a - len(order)]] = 1.0
        self.slot_dof = slot_dof
        self.slot_axis = slot_axis
        self.ndof = np.asarray([len(topo.jnt_order[j]) for j in dj], int)
        # (joint, slot) of every DOF in DOF order
        where = {int(d): (q, a) for q in range(self.nj) for a in range(3)
                 if (d := slot_dof[q, a]) < nang}
        self.dof_slot = np.asarray([where[d][0] * 3 + where[d][1] for d in range(nang)], int)


@functools.lru_cache(maxsize=64)
def joint_plan(topo) -> JointPlan:
    """The static joint plan of a topology (Topology is hashable), built once."""
    return JointPlan(topo)


def relative_rotations(topo, mats):
    """R_parent^T R_child (nj, 3, 3) of the angular joints; mats (nb, 3, 3) world
    rotations (the static world, index nb, is the identity)."""
    plan = joint_plan(topo)
    eye = jnp.eye(3, dtype=mats.dtype)
    mats_e = jnp.concatenate([mats, eye[None]], 0)
    rp = mats_e[plan.par]
    rc = mats_e[plan.chi]
    # written out over k (a broadcast sum becomes a slow tiny matrix-product kernel on CPU)
    return sum(rp[:, k, :, None] * rc[:, k, None, :] for k in range(3))


def euler_angles(topo, rel):
    """Joint angles (nang,) in DOF order from the relative rotations (nj, 3, 3), as
    `mat_to_euler` computes them joint by joint."""
    plan = joint_plan(topo)
    flat = rel.reshape(plan.nj, 9)
    outs = []
    for n, members, ent, par in plan.groups:
        e = flat[members[:, None], ent]  # (ng, entries)
        s = jnp.asarray(par, rel.dtype)
        if n == 3:
            a = jnp.arctan2(-s * e[:, 1], e[:, 2])
            b = jnp.arcsin(jnp.clip(s * e[:, 0], -1.0, 1.0))
            c = jnp.arctan2(-s * e[:, 3], e[:, 4])
            outs += [a, b, c]
        elif n == 2:
            outs += [jnp.arctan2(s * e[:, 0], e[:, 1]), jnp.arctan2(s * e[:, 2], e[:, 3])]
        else:
            outs.append(jnp.arctan2(e[:, 0], e[:, 1]))
    if not outs:
        return jnp.zeros((0,), rel.dtype)
    return jnp.concatenate(outs)[plan.dof_from]


def padded(topo, per_dof, fill):
    """Per-DOF values (nang, ...) laid out in the three Euler slots of every joint
    (nj, 3, ...), `fill` in the unused slots."""
    plan = joint_plan(topo)
    pad = jnp.full((1,) + per_dof.shape[1:], fill, per_dof.dtype)
    return jnp.concatenate([per_dof, pad], 0)[plan.slot_dof]


def euler_quats(topo, slots):
    """Quaternions (nj, 4) of E(a) = R_{axis0}(a0) R_{axis1}(a1) R_{axis2}(a2) for the
    padded Euler slots (nj, 3) of every joint."""
    q = _slot_quats(topo, slots)
    return quat_mul(quat_mul(q[:, 0], q[:, 1]), q[:, 2])


def _slot_quats(topo, slots):
    """Quaternions (nj, 3, 4) of the single-axis turns of the padded Euler slots."""
    axis = jnp.asarray(joint_plan(topo).slot_axis, slots.dtype)  # (nj, 3, 3)
    h = 0.5 * slots
    return jnp.concatenate([jnp.cos(h)[..., None], jnp.sin(h)[..., None] * axis], -1)


def dof_axes_world(topo, mats, angles):
    """World dual axes (nang, 3) of the angular DOFs: rows w_k with w_k . e_j = delta_kj
    for the columns e_j of the Euler rate matrix (omega_rel = E qdot), as
    `body.kinematics._dual_rows` and `math.rotations.euler_rate_matrix` compute them per
    joint. For one or two DOFs the third column is e_0 x e_1, which the unused slots'
    axes make orthogonal to the DOF axes."""
    plan = joint_plan(topo)
    dtype = mats.dtype
    axis = jnp.asarray(plan.slot_axis, dtype)  # (nj, 3, 3)
    q = _slot_quats(topo, padded(topo, angles, 0.0))
    c0 = axis[:, 0]
    c1 = rotate(q[:, 0], axis[:, 1])
    c2 = rotate(quat_mul(q[:, 0], q[:, 1]), axis[:, 2])
    c2 = jnp.where(jnp.asarray(plan.ndof < 3)[:, None], jnp.cross(c0, c1), c2)
    r0, r1, r2 = jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)
    det = jnp.sum(c0 * r0, -1, keepdims=True)
    det = jnp.where(jnp.abs(det) < MIN_COS, jnp.where(det < 0, -MIN_COS, MIN_COS), det)
    dual = jnp.stack([r0, r1, r2], 1) / det[:, None]  # (nj, 3 rows, 3) parent frame
    eye = jnp.eye(3, dtype=dtype)
    rp = jnp.concatenate([mats, eye[None]], 0)[plan.par]  # (nj, 3, 3)
    world = sum(dual[:, :, k, None] * rp[:, None, :, k] for k in range(3))  # R_p w
    return world.reshape(plan.nj * 3, 3)[plan.dof_slot]
