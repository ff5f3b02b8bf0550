"""Low-level motion control of the tracking motion model: thesis 4.2.2.2, Algorithm 2.

The tracker's control loop (4.2.2) gives, once per frame, a desired kinematic pose q_d
(or none: the passive policy). This module turns q_d into the `Control` of every
simulation step, in two passes (Algorithm 2):

1. **Desired velocities** (lines 1-2). With the root velocity fixed at its current value
   (eq. 4.8), find joint angle rates u (nang,) that realise

   - joint targets, eq. (4.7): u_k = -alpha_dof (q_k - q_d,k) / dt, alpha_dof = 0.2;
   - toe-marker targets, eq. (4.6): zdot_j = -alpha_marker (z_j - z_d,j) / dt,
     alpha_marker = 0.5, with z_d,j the toe marker of q_d (forward kinematics) moved out
     of the ground plane (the "corrected" target of Fig. 4.7: the body is never driven
     against the ground);
   - joint limits, eq. (4.9): q_i + dt u_i within [q_min,i, q_max,i].

   alpha is a fraction of the error per simulation step dt (the simulator's units,
   docs/design.md). The objectives are first-order (velocity-level) constraints as in
   the thesis, but solved in reduced coordinates as one damped least-squares problem
   (I + w J^T J) u = v_dof + w J^T (v_marker - zdot_0), J = d zdot / d u the toe markers'
   velocity Jacobian (exact: zdot is linear in u), w = `marker_weight` playing the role of
   the softness ratio of the two kinds of rows, then u clipped to the velocity bounds of
   the limits (4.9) (the one-sided rows of a limit that is reached are active, the others
   inactive; the clip is that solution for the limit rows alone).
2. **Motors track u** (line 3, eq. 4.10): one motor row per angular DOF with target
   angle + dt u and alpha = 1, i.e. the row's velocity target is exactly u, with softness
   `softness` and bounds +-gamma (m_X + m_Y) / 2 (eqs. 3.186-3.187). The simulator's own
   PGS solve is the inverse-dynamics pass that finds the actuation impulses, and the
   step applies them.

The thesis' "magic" root torques (4.2.2.2: actuating the root orientation directly, not
physically correct) are an option: with `root_magic` = 1 and a model built with
`SolverOptions(root_motor=True)` the three root-orientation rows of eq. (5.7) drive the
pelvis towards q_d's root orientation. Off by default.

Pure JAX; imports only math, body and sim.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.body.kinematics import ROOT_ORDER, Kinematics
from physcap_jax.body.models import BOX, CAPSULE, BodyModel
from physcap_jax.math.rotations import (
    euler_to_mat,
    mat_to_euler,
    mat_to_quat,
    quat_to_mat,
)
from physcap_jax.sim.model import Control, Model, State, joint_angles

__all__ = ["ALPHA_DOF", "ALPHA_MARKER", "TrackingCommand", "TrackingLayout", "TrackingParams",
           "correct_marker_targets", "default_tracking_params", "desired_velocities",
           "marker_positions", "pose_from_state", "spd_solve", "stance_targets",
           "tracking_control",
           "tracking_layout",
           "tracking_policy", "velocity_control", "wrap_angle"]

ALPHA_DOF = 0.2  # thesis 4.2.2.2 footnote 3
ALPHA_MARKER = 0.5


@dataclass(frozen=True, eq=False)
class TrackingLayout:
    """Static tables of the tracking controller for one body model.

    Attributes:
        kin: the body's kinematics (pose vector <-> body states).
        nchar: character parts (the first `nchar` bodies of a world).
        ndof, nang: pose size and angular DOFs (ndof = 6 + nang).
        marker_part: parts carrying the tracked toe markers (2,) (vondrak18: the toes;
            a body without toes: the shins).
        marker_local: (2, 3) marker positions in those parts' frames (the bottom of the
            toe box / the lower end of the shin capsule).
        marker_dofs: indices (into the joint angles) of the DOFs that move the markers
            (the leg chains); the others have zero columns in the marker Jacobian.
        chain: the parts from the root to the marker parts, parents first (forward
            kinematics of the markers runs over these only).
        hip_part: the thighs (2,) in the order of `marker_part` (the legs); -1 entries
            (and no stance balance) for a body without them.
        hip_dofs: per leg, the indices (into the joint angles) of its hip DOFs.
        hip_order: per leg, the hip's Euler axes.
        foot_part: per leg, the part whose height says the leg is on the ground.
        foot_rest_height: per leg, that part's centre-of-mass height above its lowest
            point in the rest pose (its height standing on flat ground).
        solve: how pass 1 solves its system (I + w J^T J) u = r: "lu" (LAPACK's LU of
            the nang x nang matrix, batched over the particles) or "woodbury" (the same
            solution through a 6 x 6 positive definite system, `spd_solve`, no LAPACK
            call). LAPACK's batched LU runs its batch on the CPU client's thread pool and
            waits for it, which deadlocks when two CPU devices run it at once (the
            tracker's split over devices uses "woodbury"); the two round differently.
    """

    kin: Kinematics
    nchar: int
    ndof: int
    nang: int
    marker_part: tuple
    marker_local: tuple
    marker_dofs: tuple
    chain: tuple
    hip_part: tuple = (-1, -1)
    hip_dofs: tuple = ((), ())
    hip_order: tuple = ("", "")
    foot_part: tuple = (-1, -1)
    foot_rest_height: tuple = (0.0, 0.0)
    solve: str = "lu"


def _bottom_point(part) -> np.ndarray:
    g = part.geoms[0]
    pos = np.asarray(g.pos, float)
    if g.type == BOX:
        return pos - np.array([0.0, 0.0, g.size[2]])
    if g.type == CAPSULE:  # the lower end of the capsule (half segment size[1], radius size[0])
        w, x, y, z = np.asarray(g.quat, float) / np.linalg.norm(g.quat)
        axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        end = pos + axis * g.size[1] if axis[2] < 0 else pos - axis * g.size[1]
        return end - np.array([0.0, 0.0, g.size[0]])
    return pos - np.array([0.0, 0.0, g.size[0]])


def tracking_layout(body: BodyModel) -> TrackingLayout:
    """The controller tables of a body model (toe markers on l_toes / r_toes, or the
    shins of a body without feet)."""
    names = [p.name for p in body.parts]
    for cand in (("l_toes", "r_toes"), ("l_foot", "r_foot"), ("l_shin", "r_shin")):
        if all(c in names for c in cand):
            idx = tuple(names.index(c) for c in cand)
            break
    else:
        raise ValueError(f"{body.name}: no toe, foot or shin parts for the toe markers")
    local = tuple(tuple(_bottom_point(body.parts[i])) for i in idx)
    kin = Kinematics(body)
    chain = set()
    for i in idx:  # the parts between the root and each marker part
        while i > 0:
            chain.add(i)
            i = int(kin.parent[i])
    dofs = tuple(d - 6 for i in sorted(chain) for d in range(kin.slices[i].start,
                                                             kin.slices[i].stop))
    legs = {}
    for i in idx:  # per leg: the root's child on the way to the marker (the thigh)
        path = [i]
        while int(kin.parent[path[-1]]) > 0:
            path.append(int(kin.parent[path[-1]]))
        hip = path[-1]
        foot = next((j for j in path if "foot" in body.parts[j].name), i)
        if int(kin.parent[hip]) == 0 and body.parts[hip].order:
            legs[i] = (hip, foot)
    if len(legs) == 2:
        hips = tuple(legs[i][0] for i in idx)
        feet = tuple(legs[i][1] for i in idx)
        extra = dict(hip_part=hips,
                     hip_dofs=tuple(tuple(range(kin.slices[h].start - 6, kin.slices[h].stop - 6))
                                    for h in hips),
                     hip_order=tuple(body.parts[h].order for h in hips), foot_part=feet,
                     foot_rest_height=tuple(-float(_bottom_point(body.parts[f])[2])
                                            for f in feet))
    else:
        extra = {}
    return TrackingLayout(kin, len(body.parts), kin.ndof, kin.ndof - 6, idx, local, dofs,
                          (0,) + tuple(sorted(chain)), **extra)


class TrackingParams(eqx.Module):
    """Traced gains of the tracking controller (every field a scalar array).

    alpha_dof / alpha_marker: fraction of the joint / toe-marker error removed per
    simulation step (eqs. 4.6-4.7; 0.2 / 0.5). marker_weight: weight of the marker rows
    against the joint rows in pass 1. softness, gamma: motor rows of pass 2 (CFM, N m per
    kg). root_magic: 1 turns on the root-orientation rows (needs a model with
    `SolverOptions(root_motor=True)`), root_alpha / root_softness their gain.
    stance_balance: >= 0, the gain of the correction of the hips of the legs on the
    ground towards the desired root pitch and roll with the thighs where they are
    (`stance_targets`; 0: off, the thesis' control); stance_height: m above its rest
    height within which a foot counts as on the ground.
    """

    alpha_dof: jax.Array
    alpha_marker: jax.Array
    marker_weight: jax.Array
    softness: jax.Array
    gamma: jax.Array
    root_magic: jax.Array
    root_alpha: jax.Array
    root_softness: jax.Array
    stance_balance: jax.Array
    stance_height: jax.Array


def default_tracking_params(alpha_dof: float = ALPHA_DOF, alpha_marker: float = ALPHA_MARKER,
                            marker_weight: float = 1.0, softness: float = 1e-4,
                            gamma: float = 120.0, root_magic: bool = False,
                            root_alpha: float = 0.2, root_softness: float = 1e-4,
                            stance_balance: float = 0.0, stance_height: float = 0.03,
                            dtype=jnp.float32) -> TrackingParams:
    """The thesis' gains (alpha_dof 0.2, alpha_marker 0.5), magic root torques and stance
    balance off."""
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return TrackingParams(f(alpha_dof), f(alpha_marker), f(marker_weight), f(softness),
                          f(gamma), f(1.0 if root_magic else 0.0), f(root_alpha),
                          f(root_softness), f(stance_balance), f(stance_height))


class TrackingCommand(eqx.Module):
    """What the decision process hands to the low-level control for one frame (one
    world): the desired pose q_d (ndof,), active () 1.0 (active policy) or 0.0 (passive:
    motors off) and the gains."""

    q_d: jax.Array
    active: jax.Array
    params: TrackingParams


def wrap_angle(a):
    """Angles wrapped to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def pose_from_state(layout: TrackingLayout, state: State):
    """q (ndof,) and qdot (ndof,) of the character from body states (one world)."""
    n = layout.nchar
    q = layout.kin.inverse(state.xpos[:n], state.xquat[:n])
    qdot = layout.kin.velocity_inverse(state.xquat[:n], state.vel[:n], state.angvel[:n], q)
    return q, qdot


def _markers_from(layout, pos, mats):
    part = np.asarray(layout.marker_part)
    local = jnp.asarray(np.asarray(layout.marker_local), pos.dtype)
    return pos[part] + jnp.einsum("mij,mj->mi", mats[part], local)


def marker_positions(layout: TrackingLayout, q):
    """World toe-marker positions (2, 3) of the pose q (ndof,): forward kinematics of
    the leg chains only (`body.kinematics.Kinematics.forward_mats` restricted to them)."""
    kin = layout.kin
    pos, mats = {0: q[0:3]}, {0: euler_to_mat(q[3:6], ROOT_ORDER)}
    for i in layout.chain[1:]:
        p = int(kin.parent[i])
        r = mats[p] @ euler_to_mat(q[kin.slices[i]], kin.orders[i])
        pos[i] = pos[p] + mats[p] @ jnp.asarray(kin.anchor_parent[i], q.dtype) - r @ jnp.asarray(
            kin.anchor_child[i], q.dtype)
        mats[i] = r
    out = []
    for part, local in zip(layout.marker_part, layout.marker_local):
        out.append(pos[part] + mats[part] @ jnp.asarray(local, q.dtype))
    return jnp.stack(out)


def _state_markers(layout, state: State):
    """Toe markers (2, 3) of a simulator state (its body positions and orientations)."""
    part = np.asarray(layout.marker_part)
    local = jnp.asarray(np.asarray(layout.marker_local), state.xpos.dtype)
    return state.xpos[part] + jnp.einsum("mij,mj->mi", quat_to_mat(state.xquat[part]), local)


def correct_marker_targets(model: Model, z_d):
    """Marker targets (m, 3) moved out of the ground: a target below the first plane of
    the world (the ground) is projected onto it (Fig. 4.7, step 3); no plane: unchanged."""
    if not model.plane_normal.shape[0]:
        return z_d
    n, off = model.plane_normal[0], model.plane_offset[0]
    d = z_d @ n - off
    return z_d - jnp.minimum(d, 0.0)[:, None] * n[None]


def desired_velocities(layout: TrackingLayout, params: TrackingParams, model: Model, q, qdot,
                       q_d, z=None):
    """Pass 1 of Algorithm 2: joint angle rates u (nang,) for eqs. (4.6)-(4.9).

    Args:
        layout, params: the controller.
        model: the world (dt, ground plane, joint limits).
        q, qdot: (ndof,) current pose and velocity; the root velocity qdot[:6] is kept
            (eq. 4.8).
        q_d: (ndof,) desired pose.
        z: (2, 3) current toe markers if known (the simulator's body states); None:
            forward kinematics of q.

    Returns:
        (nang,) desired joint angle rates.
    """
    dt = model.dt
    ang = q[6:]
    v_dof = -params.alpha_dof / dt * wrap_angle(ang - q_d[6:])  # eq. (4.7)
    z = marker_positions(layout, q) if z is None else z
    z_d = correct_marker_targets(model, marker_positions(layout, q_d))
    v_m = (-params.alpha_marker / dt * (z - z_d)).reshape(-1)  # eq. (4.6)

    # toe-marker velocities with the root velocity fixed (eq. 4.8): zdot = zdot_0 + J u,
    # zdot_0 = v_root + omega_root x (z - x_root) the root's motion alone, J = dz/dq_ang
    # (only the leg DOFs move them)
    z0 = (qdot[None, 0:3] + jnp.cross(qdot[None, 3:6], z - q[None, 0:3])).reshape(-1)
    idx = np.asarray(layout.marker_dofs, int)

    def z_of(a):
        return marker_positions(layout, q.at[6 + idx].set(a)).reshape(-1)

    jac = jnp.zeros((z0.shape[0], ang.shape[0]), q.dtype).at[:, idx].set(
        jax.jacfwd(z_of)(ang[idx]))
    w = params.marker_weight
    rhs = v_dof + w * jac.T @ (v_m - z0)
    if layout.solve == "woodbury":
        # u = rhs - w J^T (I + w J J^T)^-1 J rhs: a 6 x 6 positive definite solve,
        # written out (`spd_solve`)
        small = jnp.eye(jac.shape[0], dtype=q.dtype) + w * jac @ jac.T
        u = rhs - w * jac.T @ spd_solve(small, jac @ rhs)
    else:
        u = jnp.linalg.solve(jnp.eye(ang.shape[0], dtype=q.dtype) + w * jac.T @ jac, rhs)
    lo, hi = model.dof_limits[:, 0], model.dof_limits[:, 1]  # eq. (4.9), velocity level
    return jnp.clip(u, jnp.minimum((lo - ang) / dt, 0.0), jnp.maximum((hi - ang) / dt, 0.0))


def spd_solve(a, b):
    """x with a x = b for a small symmetric positive definite a (n, n) and b (n,): a
    Cholesky factorisation and two triangular solves unrolled over n in plain array
    operations (no LAPACK call; vmaps to element-wise work over a batch)."""
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        d = a[j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        low[j][j] = jnp.sqrt(d)
        for i in range(j + 1, n):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) / low[i][i]
    return jnp.stack(x)


def velocity_control(model: Model, params: TrackingParams, angles, u, active, root_quat=None
                     ) -> Control:
    """Pass 2 of Algorithm 2 (eq. 4.10): motor rows whose velocity target is u.

    Args:
        model: the world.
        params: gains (softness, gamma, root options).
        angles: (nang,) current joint angles as the motor rows measure them
            (`sim.model.joint_angles`).
        u: (nang,) desired joint angle rates.
        active: () 1 to actuate, 0 for the passive policy (all motors and root rows off).
        root_quat: (4,) wxyz root target of the magic root rows; None: rows off.

    Returns:
        The `Control` of the step.
    """
    dtype = angles.dtype
    nang = angles.shape[0]
    one = jnp.ones(nang, dtype)
    zb = jnp.zeros((model.topo.nbody, 3), dtype)
    target = angles + model.dt * u  # alpha = 1: the row's velocity target is u (3.178)
    if root_quat is None:
        root = (jnp.array([1.0, 0.0, 0.0, 0.0], dtype), jnp.zeros((), dtype),
                jnp.zeros((), dtype), jnp.zeros((), dtype))
    else:
        root = (root_quat, params.root_alpha, params.root_softness,
                params.root_magic * active)
    return Control(target, one, one * params.softness, params.gamma, one * active, zb, zb,
                   *root)


def stance_targets(layout: TrackingLayout, params: TrackingParams, model: Model,
                   state: State, q_d):
    """q_d with the hip angles of the legs on the ground corrected towards the root
    orientation q_d asks for: each stance hip's q_d angles plus `params.stance_balance`
    times euler(R_d^T R_thigh) - euler(R_p^T R_thigh), the hip-angle change that, with the
    thigh held at its world orientation R_thigh, turns the pelvis from its orientation R_p
    to q_d's pitch and roll R_d (at the pelvis' own yaw). q_d's own hip motion is kept;
    with gain 1 and q_d's hips at the current angles the targets are exactly the angles
    that give R_d.

    The hip motors then turn the pelvis against the thigh, whose foot pushes on the
    ground: the torso control of SIMBICON (Yin et al. 2007) through the stance hips, a
    physically valid alternative to the magic root torques (internal joint torques only;
    an extension, not the thesis). A leg is on the ground when its foot part is within
    `params.stance_height` of its rest height above the ground plane (`plane_offset`
    along its normal; z without a plane). Saddle hips reach the pitch and roll, not the
    yaw."""
    if layout.hip_part[0] < 0:
        return q_d
    dtype = q_d.dtype
    # the desired pitch and roll at the pelvis' current yaw (the hips cannot turn it)
    yaw = mat_to_euler(quat_to_mat(state.xquat[0]), ROOT_ORDER)[0]
    r_d = euler_to_mat(q_d[3:6].at[0].set(yaw), ROOT_ORDER)
    if model.plane_normal.shape[0]:
        n, off = model.plane_normal[0], model.plane_offset[0]
    else:
        n, off = jnp.array([0.0, 0.0, 1.0], dtype), jnp.zeros((), dtype)
    r_p = quat_to_mat(state.xquat[0])
    for leg in range(2):
        dofs = np.asarray(layout.hip_dofs[leg], int) + 6
        h = state.xpos[layout.foot_part[leg]] @ n - off
        on = (h < layout.foot_rest_height[leg] + params.stance_height).astype(dtype)
        r_t = quat_to_mat(state.xquat[layout.hip_part[leg]])
        order = layout.hip_order[leg]
        # the hip-angle change that turns the pelvis from R_p to R_d, the thigh held
        fix = wrap_angle(mat_to_euler(r_d.T @ r_t, order) - mat_to_euler(r_p.T @ r_t, order))
        q_d = q_d.at[dofs].add(on * params.stance_balance * fix)
    return q_d


def tracking_control(layout: TrackingLayout, model: Model, state: State, cmd: TrackingCommand
                     ) -> Control:
    """Algorithm 2 for one world and one simulation step: the `Control` that moves the
    character from `state` towards `cmd.q_d` (passive when `cmd.active` is 0)."""
    # the parts of [q, qdot] that pass 1 needs, straight from the body states: the root
    # pose and velocity (eq. 4.8) and the joint angles as the motor rows measure them
    angles = joint_angles(model, state)
    root = mat_to_euler(quat_to_mat(state.xquat[0]), ROOT_ORDER)
    q = jnp.concatenate([state.xpos[0], root, angles])
    qdot = jnp.concatenate([state.vel[0], state.angvel[0], jnp.zeros_like(angles)])
    q_d = stance_targets(layout, cmd.params, model, state, cmd.q_d)
    u = desired_velocities(layout, cmd.params, model, q, qdot, q_d,
                           _state_markers(layout, state))
    u = u * cmd.active
    rq = None
    if model.topo.root_motor:
        rq = mat_to_quat(euler_to_mat(cmd.q_d[3:6], ROOT_ORDER))
    return velocity_control(model, cmd.params, angles, u, cmd.active, rq)


def tracking_policy(layout: TrackingLayout):
    """The tracking controller as a simulator policy (`sim.step.rollout_batch`):
    ``policy(cmd, policy_state, obs, t) -> (Control, policy_state)`` with `cmd` a
    :class:`TrackingCommand` (one per world, `params_axes=0`). The policy state is passed
    through unchanged."""

    def policy(cmd: TrackingCommand, policy_state, obs, t):
        del t
        return tracking_control(layout, obs.model, obs.state, cmd), policy_state

    return policy

