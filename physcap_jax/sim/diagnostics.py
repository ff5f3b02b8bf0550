"""Constraint-quality measurements of simulated trajectories (used by tests and benches):
how far the articulation (thesis 3.3.2) and the joint-angle limits (3.5.2) are from
holding, for one state (vmap over a trajectory). docs/accuracy.md reports them."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from physcap_jax.math.rotations import quat_to_mat
from physcap_jax.sim.angles import euler_angles, relative_rotations
from physcap_jax.sim.projection import limit_correction

__all__ = ["axis_errors", "joint_gaps", "limit_overshoot"]


def joint_gaps(model, xpos, xquat):
    """Anchor separation (nj,) of every joint (|C_p| of thesis eq. 3.107) for one state:
    xpos (nb, 3), xquat (nb, 4)."""
    t = model.topo
    mats = jnp.concatenate([quat_to_mat(xquat), jnp.eye(3, dtype=xquat.dtype)[None]], 0)
    xpos = jnp.concatenate([xpos, jnp.zeros((1, 3), xpos.dtype)], 0)
    c = np.asarray(t.jnt_child, int)
    p = np.asarray(t.jnt_parent, int)
    pc = xpos[c] + jnp.einsum("jab,jb->ja", mats[c], model.jnt_anchor_c)
    pp = xpos[p] + jnp.einsum("jab,jb->ja", mats[p], model.jnt_anchor_p)
    return jnp.linalg.norm(pc - pp, axis=-1)


def axis_errors(model, xquat):
    """Misalignment (radians) of hinge axes (thesis eqs. 3.121-3.127) and of saddle axis
    perpendicularity (eqs. 3.117-3.118) (nj,) for orientations xquat (nb, 4); 0 for ball
    joints."""
    t = model.topo
    mats = jnp.concatenate([quat_to_mat(xquat), jnp.eye(3, dtype=xquat.dtype)[None]], 0)
    out = []
    for j in range(t.njnt):
        ux = mats[t.jnt_child[j]] @ model.jnt_axis_c[j]
        uy = mats[t.jnt_parent[j]] @ model.jnt_axis_p[j]
        if t.jnt_type[j] == "hinge":
            out.append(jnp.arccos(jnp.clip(jnp.dot(ux, uy), -1.0, 1.0)))
        elif t.jnt_type[j] == "saddle":
            out.append(jnp.abs(jnp.arcsin(jnp.clip(jnp.dot(ux, uy), -1.0, 1.0))))
        else:
            out.append(jnp.zeros((), xquat.dtype))
    return jnp.stack(out)


def limit_overshoot(model, xquat):
    """Violation (radians, >= 0) of every angular DOF's limits (nang,) for one state's
    orientations (the angles measured as the limit rows measure them, in (-pi, pi]; a
    violation is measured round the circle to the nearer limit, as the limit rows and
    the projection do)."""
    t = model.topo
    if not t.nang:
        return jnp.zeros((0,), xquat.dtype)
    a = euler_angles(t, relative_rotations(t, quat_to_mat(xquat)))
    lo, hi = model.dof_limits[:, 0], model.dof_limits[:, 1]
    return jnp.abs(limit_correction(a, lo, hi, jnp.inf))
