"""Position projection of the joint-angle limits after a step (post-stabilisation).

The limit rows (thesis 3.5.2) are velocity-level: they hold only as well as the solver
converges. At impacts the fixed number of PGS sweeps leaves them short (humanoid drops
overshot limits by 1-2 degrees at 16 momentum sweeps, up to 10 in one of 32 drops, and
by 2.4 at 80 plain sweeps; the linearised angle prediction of the solved velocities
matched the measured overshoot, so it is the velocity solve, not the integration; see
docs/design.md, "Joint limits: rows plus a position projection"), and Baumgarte
stabilisation then takes several steps to bring the joint back. Here the positions are
projected onto the limits at the end of each step instead, as in post-stabilisation
(Cline and Pai, "Post-stabilization for rigid body simulation with contact and
constraints", ICRA 2003) and the position pass of Box2D: every angular DOF past a limit
is clamped to it, and the child's whole subtree is turned rigidly about the joint anchor
by the joint's correction. The relative rotations and anchor gaps of all other joints
stay as they were (the projection moves no joint apart), velocities are untouched (the
limit row of the next step stops the approach from exactly the limit), and a DOF inside
its limits is not moved.

The correction of one DOF per step is bounded by `Model.limit_projection` (radians), so
a badly violating initial pose is brought back over several steps instead of jumping.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from physcap_jax.math.rotations import quat_conj, quat_mul, quat_to_mat, rotate
from physcap_jax.sim.angles import euler_angles, euler_quats, joint_plan, padded, relative_rotations

__all__ = ["limit_correction", "project_limits"]


@functools.lru_cache(maxsize=64)
def _ancestors(topo):
    """(nb, depth): the angular joints (index into the joint plan) from each body towards
    the root, nearest first; the padding index nj stands for "no joint". Joints without
    angular DOFs pass their parent's correction on unchanged."""
    plan = joint_plan(topo)
    slot = {int(j): q for q, j in enumerate(plan.joints)}
    parent_joint = {}
    for j, c in enumerate(topo.jnt_child):
        if c in parent_joint:
            raise ValueError(f"body {c} is the child of two joints; limit projection needs a "
                             "tree")
        parent_joint[c] = j
    chains = []
    for b in range(topo.nbody):
        chain, seen, cur = [], set(), b
        while cur in parent_joint:
            if cur in seen:
                raise ValueError("the joints form a loop; limit projection needs a tree")
            seen.add(cur)
            j = parent_joint[cur]
            if j in slot:
                chain.append(slot[j])
            cur = topo.jnt_parent[j]
        chains.append(chain)
    depth = max((len(c) for c in chains), default=0)
    anc = np.full((topo.nbody, max(depth, 1)), plan.nj, int)
    for b, c in enumerate(chains):
        anc[b, :len(c)] = c
    return anc


def limit_correction(angles, lo, hi, cap):
    """Signed change that brings each angle back to its nearer violated limit, measured
    around the circle (an angle just past +180 degrees is near a high limit, not far
    below a low one), bounded by +-cap; 0 inside the limits and for infinite limits.

    angles, lo, hi: arrays of one shape (e.g. (nang,)) (the limits of thesis eqs.
    3.164-3.165); cap: scalar. Returns the change, of the angles' shape."""
    two_pi = 2.0 * jnp.pi
    below = lo - angles  # > 0: under the low limit
    above = angles - hi  # > 0: over the high limit
    fin_lo, fin_hi = jnp.isfinite(lo), jnp.isfinite(hi)
    # the other way round the circle: down to the high limit / up to the low limit
    alt_b = jnp.where(fin_hi, angles + two_pi - hi, jnp.inf)
    alt_a = jnp.where(fin_lo, lo + two_pi - angles, jnp.inf)
    d_b = jnp.where(below <= alt_b, below, -alt_b)
    d_a = jnp.where(above <= alt_a, -above, alt_a)
    d = jnp.where(fin_lo & (below > 0), d_b, jnp.where(fin_hi & (above > 0), d_a, 0.0))
    return jnp.clip(d, -cap, cap)


def project_limits(model, xpos, xquat):
    """Project the orientations (nb, 4) and positions (nb, 3) of one world onto the joint
    limits (see the module docstring). Returns (xpos, xquat, largest |correction| (rad)).

    Joint j with Euler rotation E(a) gets the turn C_j = E(a + d) E(a)^T of its relative
    rotation, in world axes G_j = R_p C_j R_p^T about the child anchor P_j (both from the
    poses before the projection). A body's correction is the composition of the turns of
    the joints on its path to the root, nearest first: then R_p'^T R_c' = C_j R_p^T R_c
    for every joint and each anchor gap turns with its parent. All joints are handled at
    once (vectorised; per-joint code made hundreds of tiny kernels on CPU)."""
    t = model.topo
    plan = joint_plan(t)
    dtype = xpos.dtype
    mats = quat_to_mat(xquat)
    ang = euler_angles(t, relative_rotations(t, mats))
    slots = padded(t, ang, 0.0)  # (nj, 3)
    lo = padded(t, model.dof_limits[:, 0], -jnp.inf)
    hi = padded(t, model.dof_limits[:, 1], jnp.inf)
    d = limit_correction(slots, lo, hi, model.limit_projection)
    corrected = jnp.any(d != 0, 1)  # (nj,)
    qc = quat_mul(euler_quats(t, slots + d), quat_conj(euler_quats(t, slots)))
    ident = jnp.array([1.0, 0.0, 0.0, 0.0], dtype)
    qp = jnp.concatenate([xquat, ident[None]], 0)[plan.par]
    qg = quat_mul(quat_mul(qp, qc), quat_conj(qp))
    qg = jnp.where(corrected[:, None], qg, ident)
    anchor = xpos[plan.chi] + rotate(xquat[plan.chi], model.jnt_anchor_c[plan.joints])
    anchor = jnp.where(corrected[:, None], anchor, 0.0)
    # the padding joint nj: no turn
    qg = jnp.concatenate([qg, ident[None]], 0)
    anchor = jnp.concatenate([anchor, jnp.zeros((1, 3), dtype)], 0)
    anc = _ancestors(t)
    x, q = xpos, xquat
    for i in range(anc.shape[1]):
        g, p = qg[anc[:, i]], anchor[anc[:, i]]
        x = p + rotate(g, x - p)
        q = quat_mul(g, q)
    moved = jnp.any(jnp.concatenate([corrected, jnp.zeros((1,), bool)])[anc], 1)[:, None]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    # bodies below no corrected joint keep their state bit for bit
    xpos = jnp.where(moved, x, xpos)
    xquat = jnp.where(moved, q, xquat)
    largest = jnp.max(jnp.abs(d)) if plan.nj else jnp.zeros((), dtype)
    return xpos, xquat, largest
