"""Low-level motion control of the state-space controller: thesis Algorithm 3 (5.4.1.1).

`control_step(structure, params, pstate, obs)` is one controller step: it updates the
state machine (`control.fsm`), builds the adjusted target pose (the state's g(t_i) with
the swing upper leg's target moved by the balance feedback, `control.balance`), and
returns the `Control` of the real simulation step. Algorithm 3 with the simulator's
inverse-dynamics query (`sim.step.solve_impulses`):

1. Pass 1 (lines 1-2): motor rows on every angular DOF towards the adjusted targets
   (eq. 5.8: alpha and softness of the DOF's group, impulse bounds from gamma, eq. 3.188)
   and the three root-orientation rows towards the state's root target (eq. 5.7: group
   0's alpha and softness, bound gamma m_root). The solve returns the impulses the step
   would apply; the root rows' impulse over dt is tau_error^root: the torque the root
   received that no joint explains (the violation of eq. 5.9).
2. Pass 2 (lines 3-4, the `Control` returned): the root rows off; +tau_error^root on the
   pelvis and -tau_error^root on the upper leg(s) that take the reaction, i.e. a torque
   pair across the hip(s), so every actuation torque is internal and the net actuation
   torque on the world is zero (eq. 5.9 holds exactly). The motor rows of those hips are
   switched off and replaced by the pass-1 torque they needed (the same internal pair:
   +lambda_k w_k / dt on the thigh, -lambda_k w_k / dt on the pelvis for each of its
   DOFs, w_k the DOF's world axis): left on, they would hold the thigh at its target and
   take the pair straight back out of the pelvis. All other motor rows are solved again
   with the real step.

Which upper legs take the reaction (`Structure.root_torque`):

- "support" (the default): the thighs of the supported feet (split equally in double
  support), the swing thigh when neither foot is supported. The root torque must come
  from the ground, through a leg that stands on it; this is Yin et al.'s decomposition
  (SIMBICON, the thesis' [213]: the stance hip supplies the torso torque), which the
  thesis names as its method ("reaction torques applied at the thighs").
- "swing": the swing thigh, as the thesis' text of Algorithm 3 reads. With the swing
  foot in the air the pair only swings that leg, so the pelvis hardly turns:
  measured on vondrak18 standing on both feet with a root pitch target 0.1 rad away
  (alpha 0.2, softness 0), the error grows from 0.093 to 0.30 rad in 15 steps with
  "swing" and decays by 0.78-0.88 per step with "support" (alpha predicts 0.8).

Two details keep the pair well posed:

- Only the part of tau_error^root that the hip's two saddle DOFs can pass goes into the
  pair: the component about the saddle's locked axis (u_child x u_parent, the hip's
  twist) would go straight back into the pelvis through the joint rows. So the pelvis'
  yaw is not driven through the hips (vondrak18's hips have no twist DOF); the yaw target
  is counted from the stance foot's heading by default (`Structure.heading`), which the
  stance leg's joints hold. With heading "steer" the yaw is driven where a twist DOF
  exists: the stance ankle's twist target takes the pelvis' yaw error (`_steer`).
- Pass 1 warm-starts from its own previous impulses (`PolicyState.lam`), not from the
  real step's: with both feet down the split of a torque between the root rows and the
  legs is not unique, and the real step's impulses (which carry the pair through the
  legs) would feed back into tau_error^root step after step (measured: the roll torque
  of a standing body grew to 800 N m in 10 s with a roll error under 0.01 rad).

A root softness well above the motors' (e.g. 1e-2 against 1e-4) regularises the split
further: standing on both feet, alpha_root 0.2 with softness 1e-4 chatters (+-200 N m,
+-0.005 rad of roll) where softness 1e-2 keeps the root torque under 50 N m.

Batches: the policy is written for one world and `rollout_batch` vmaps it. Pass 1 goes
through `pass_one_impulses`, `solve_impulses` with a vmap rule that solves the worlds
together batch-last as `step_batch` does. A vmapped `solve_impulses` keeps the batch
first: the query alone measured 1.4-2.2x slower at 64 worlds, and the controlled walk at
1024 worlds ran at 0.21-0.28x the passive humanoid's steps/s against 0.41-0.59x with the
rule (`physcap bench replay`, three before/after pairs on a loaded 2-core CPU).

`tests/test_control.py` checks that the torques of the returned Control sum to zero, that
its root rows are off, and the decay of a root error standing on both feet.

Units: a row's impulse lambda (N m s) over one step is the torque lambda / dt.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.control.balance import (
    balance_offset,
    center_of_mass,
    center_of_pressure,
    ground_plane,
    swing_hip_target,
)
from physcap_jax.control.fsm import PolicyState, foot_flags, transition, update_stance
from physcap_jax.control.params import (
    ControllerParams,
    Structure,
    dof_gains,
    root_target_quat,
    state_targets,
)
from physcap_jax.math.rotations import quat_to_mat, safe_normalize
from physcap_jax.sim.model import Control, Model, State, dof_axes, joint_angles, replace
from physcap_jax.sim.step import Observation, solve_impulses, step_batch

__all__ = ["ControlTerms", "control_step", "control_terms", "pass_one_control",
           "pass_one_impulses"]


class ControlTerms(eqx.Module):
    """The intermediate quantities of one controller step (returned by `control_terms`
    for tests and diagnostics).

    Attributes:
        pstate: the updated `PolicyState` (its trace not yet written).
        targets: (nang,) adjusted joint targets (g(t_i) with the balance feedback).
        root_quat: (4,) wxyz root target.
        com, com_vel, cop, cop_vel: (3,) centre of mass and pressure and their velocities.
        d, d_perp: (3,) the balance offset of eq. (5.11) and its ground projection.
        swing: () int32 swing side (0 right, 1 left).
        ctrl1: the pass-1 `Control`; lam: (nrows,) its impulses (`solve_impulses`).
        tau_root: (3,) tau_error^root (N m, world).
        ctrl: the pass-2 `Control` returned to the simulator.
    """

    pstate: PolicyState
    targets: jax.Array
    root_quat: jax.Array
    com: jax.Array
    com_vel: jax.Array
    cop: jax.Array
    cop_vel: jax.Array
    d: jax.Array
    d_perp: jax.Array
    swing: jax.Array
    ctrl1: Control
    lam: jax.Array
    tau_root: jax.Array
    ctrl: Control


def _batched_query(axis_size, in_batched, model, state, ctrl):
    """vmap rule of `_query`: the worlds' pass-1 solves as one batch-last solve.

    `jax.vmap` of `solve_impulses` keeps the batch axis first, so every row update of the
    PGS sweeps is a small strided operation over the worlds; `step_batch` lays the rows out
    batch-last (one vector operation over the worlds per row update): measured 1.4-2.2x
    faster at 64 worlds. The impulses of `step_batch` are the new
    state's `lam`; its integration and contact report are not used and XLA drops them
    (the compiled query has the flops of the bare solve)."""
    mb, sb, cb = in_batched
    model_axes = jax.tree_util.tree_map(lambda b: 0 if b else None, mb)
    spread = lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
    state = jax.tree_util.tree_map(spread, state, sb)
    ctrl = jax.tree_util.tree_map(spread, ctrl, cb)
    new, _ = step_batch(model, state, ctrl, model_axes, 0)
    return new.lam, True


@jax.custom_jvp
@jax.custom_batching.custom_vmap
def _query(model, state, ctrl):
    """`solve_impulses` of one world, batched by `_batched_query` under `jax.vmap`."""
    return solve_impulses(model, state, ctrl)


_query.def_vmap(_batched_query)


@_query.defjvp
def _query_jvp(primals, tangents):
    # derivatives through the plain query (custom_vmap has no reverse mode): the same
    # arithmetic, per world under vmap
    return jax.jvp(solve_impulses, primals, tangents)


def pass_one_impulses(model: Model, state: State, ctrl: Control) -> jax.Array:
    """The row impulses (nrows,) of `sim.step.solve_impulses(model, state, ctrl)` for one
    world: pass 1 of Algorithm 3.

    The same function, with a batch rule: under `jax.vmap` (`rollout_batch` vmaps the
    policy over the worlds) the worlds are solved together batch-last as `step_batch`
    solves them, instead of the per-world layout a vmapped `solve_impulses` gets (the
    same arithmetic, equal to float32 round-off; measured bit-equal on the walk). JVPs
    and gradients go through `solve_impulses` itself (per world under vmap).
    """
    return _query(model, state, ctrl)


def _onehot_rows(n, rows, dtype):
    out = np.zeros((len(rows), n))
    for k, r in enumerate(rows):
        out[k, r] = 1.0
    return jnp.asarray(out, dtype)


def _steer(targets, lay, angles, yaw, stance, want):
    """Heading control through the stance ankle (`Structure.heading` "steer").

    The saddle hips and the hinge knee have no twist, so a leg standing on its foot holds
    the pelvis' yaw to the foot's, up to the ankle's twist: foot yaw = pelvis yaw + the
    ankle's twist angle (about the foot's up axis). The stance ankle's twist target is the
    angle that puts the pelvis at the wanted yaw `want` with the foot where it is: its
    current angle plus the pelvis' yaw error (wrapped to (-pi, pi]); the ankle group's
    alpha sets how fast the motor closes it. The swing foot lands with the pelvis' yaw
    (its own twist target unchanged), so each step starts from the corrected heading.
    `angles`: the current joint angles (nang,); `yaw`: the pelvis' current yaw."""
    tw = np.asarray(lay.ankle_twist, int)
    err = jnp.arctan2(jnp.sin(yaw - want), jnp.cos(yaw - want))
    now = angles[tw]  # (2,) twist angles of both ankles
    return targets.at[tw].set(jnp.where(stance == jnp.arange(2), now + err, targets[tw]))


def _ground_ankles(targets, lay, yaw, normal):
    """Ankle pitch targets relative to the ground's slope (`Structure.ankles` "ground").

    The ground rises along the pelvis' heading h (horizontal unit vector) by the angle
    s = asin(-n . h) (n the ground normal; 0 on level ground). A foot flat on it is
    pitched toes-up by s, so the ankle angle that gives the shank its level-ground
    inclination is the target minus s (ankle_y > 0 points the toes down), on both sides:
    the stance shank keeps its lean against gravity, the swing foot meets the slope flat.
    `yaw`: the pelvis' current yaw.
    """
    h = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)])
    rise = jnp.arcsin(jnp.clip(-jnp.dot(normal, h), -1.0, 1.0))
    pitch = np.asarray(lay.ankle_pitch, int)
    return targets.at[pitch].add(-rise)


def pass_one_control(structure: Structure, params: ControllerParams, index, targets,
                     root_quat, nbody: int, dtype) -> Control:
    """The pass-1 `Control` of state `index`: motor rows on every DOF towards `targets`
    (nang,) with the group gains (eq. 5.8), the root rows on towards `root_quat` (eq.
    5.7), no external force or torque."""
    alpha, soft, ra, rs = dof_gains(structure, params, index)
    zb = jnp.zeros((nbody, 3), dtype)
    one = jnp.ones((structure.layout.nang,), dtype)
    return Control(targets, alpha, soft, params.gamma, one, zb, zb, root_quat, ra, rs,
                   jnp.ones((), dtype))


def control_terms(structure: Structure, params: ControllerParams, pstate: PolicyState,
                  obs: Observation) -> ControlTerms:
    """One controller step with all its intermediate quantities (see `control_step`)."""
    model, state, info = obs.model, obs.state, obs.info
    lay = structure.layout
    topo = model.topo
    dtype = model.dt.dtype
    dt = model.dt
    nb = topo.nbody
    if not topo.root_motor:
        raise ValueError("the controller needs a model built with "
                         "SolverOptions(root_motor=True) (thesis eq. 5.7 rows)")

    # state machine (thesis 5.4.1.3); the first call keeps the geometric foot contact
    feet_now = jnp.where(pstate.fresh, pstate.feet, foot_flags(lay, info.supported))
    index, time, _ = transition(structure, pstate.index, pstate.time, pstate.feet, feet_now,
                                params.duration, dt)
    stance = update_stance(structure, index, pstate.stance, feet_now)
    swing = 1 - stance

    # balance feedback (eqs. 5.10-5.11)
    com, com_vel = center_of_mass(model, state, lay.nchar)
    foot_pos = jnp.stack([state.xpos[p[0]] for p in lay.foot_parts])  # (2, 3)
    cop, _ = center_of_pressure(model, info, lay.nchar, foot_pos[stance])
    valid = pstate.cop_valid & ~pstate.fresh
    cop_vel = jnp.where(valid, (cop - pstate.cop) / dt, 0.0)
    normal, offset = ground_plane(model)
    vartheta = params.balance[index]
    d, d_perp = balance_offset(vartheta, com, com_vel, cop, cop_vel, normal)

    targets = state_targets(structure, params, index)
    mats = quat_to_mat(state.xquat)
    hip_dofs = np.asarray(lay.hip_dofs, int)  # (2 sides, 2)
    hip_joint = np.asarray(lay.hip_joint, int)
    hip_pos = state.xpos[0][None] + model.jnt_anchor_p[hip_joint] @ mats[0].T  # (2, 3)
    hips = targets[hip_dofs]  # (2, 2)
    up = safe_normalize(-model.gravity, normal)  # against gravity (balance.leg_axis)
    new_hip = swing_hip_target(hips[swing], mats[0], d_perp, hip_pos[swing], normal,
                               offset, vartheta[2], up)
    sw = swing == jnp.arange(2)  # (2,) is this side the swing side
    hips = jnp.where(sw[:, None], new_hip[None], hips)
    targets = targets.at[hip_dofs.reshape(-1)].set(hips.reshape(-1))

    # pass 1: motors and root rows, inverse dynamics (Algorithm 3, lines 1-2)
    if structure.heading == "stance_foot":
        foot_rot = mats[np.asarray([p[0] for p in lay.foot_parts], int)][stance]
        heading = jnp.arctan2(foot_rot[1, 0], foot_rot[0, 0])
    else:
        heading = pstate.heading
    angles = joint_angles(model, state)
    pelvis_yaw = jnp.arctan2(mats[0][1, 0], mats[0][0, 0])
    if structure.heading == "steer":
        targets = _steer(targets, lay, angles, pelvis_yaw, stance,
                         heading + params.root_target[index, 0])
    if structure.ankles == "ground":
        targets = _ground_ankles(targets, lay, pelvis_yaw, normal)
    root_quat = root_target_quat(params, index, heading)
    ctrl1 = pass_one_control(structure, params, index, targets, root_quat, nb, dtype)
    # pass 1 warm-starts from its own previous impulses (PolicyState.lam), not from the
    # real step's: with both feet down the split of a torque between the root rows and the
    # legs is not unique, and the real step's impulses (which carry the torque pair through
    # the legs) would feed back into tau_root step after step
    lam = pass_one_impulses(model, replace(state, lam=pstate.lam), ctrl1)
    r0 = topo.root_row_start
    tau_root = lam[r0:r0 + 3] / dt  # world torque the root rows put on the pelvis

    # pass 2: root rows off, -tau on the swing thigh, +tau on the pelvis; the swing hip's
    # motor rows replaced by their pass-1 torque (Algorithm 3, lines 3-4)
    axes = dof_axes(model, state, angles)  # (nang, 3)
    m0 = topo.motor_row_start
    lam_hip = lam[m0 + hip_dofs]  # (2 sides, 2)
    tau_hip = jnp.einsum("sk,ski->si", lam_hip, axes[hip_dofs]) / dt  # on each thigh
    # the component of tau_root about the swing saddle's locked axis (u_child x
    # u_parent, the hip's twist) would go straight back into the pelvis through the
    # joint rows: the pair carries only what the hip's two DOFs can pass
    lock = jnp.cross(jnp.einsum("sij,sj->si", mats[np.asarray(lay.thigh, int)],
                                model.jnt_axis_c[hip_joint]),
                     model.jnt_axis_p[hip_joint] @ mats[0].T)  # (2, 3)
    lock = safe_normalize(lock, jnp.array([0.0, 0.0, 1.0], dtype))
    tau_pair = tau_root[None] - jnp.sum(tau_root[None] * lock, -1, keepdims=True) * lock
    if structure.root_torque == "swing":
        share = sw.astype(dtype)
    else:  # "support": the thighs of the supported feet, the swing thigh in flight
        sup = feet_now.astype(dtype)
        share = jnp.where(jnp.any(feet_now), sup / jnp.maximum(jnp.sum(sup), 1.0),
                          sw.astype(dtype))
    driven = share > 0  # (2,) hips whose motor rows are replaced by torques
    tau_thigh = jnp.where(driven[:, None], tau_hip - share[:, None] * tau_pair, 0.0)
    thighs = _onehot_rows(nb, lay.thigh, dtype)  # (2, nb)
    torque = thighs.T @ tau_thigh
    torque = torque.at[0].add(-jnp.sum(tau_thigh, 0))
    off = jnp.zeros((lay.nang,), bool).at[hip_dofs.reshape(-1)].set(
        jnp.repeat(driven, 2))
    ctrl = replace(ctrl1, active=jnp.where(off, 0.0, ctrl1.active), torque=torque,
                   root_active=jnp.zeros((), dtype))

    pstate = replace(pstate, index=index, time=time + dt, feet=feet_now, stance=stance,
                     cop=cop, lam=lam, cop_valid=~pstate.fresh, fresh=jnp.zeros((), bool))
    return ControlTerms(pstate=pstate, targets=targets, root_quat=root_quat, com=com,
                        com_vel=com_vel, cop=cop, cop_vel=cop_vel, d=d, d_perp=d_perp,
                        swing=swing, ctrl1=ctrl1, lam=lam, tau_root=tau_root, ctrl=ctrl)


def control_step(structure: Structure, params: ControllerParams, pstate: PolicyState,
                 obs: Observation) -> tuple[Control, PolicyState]:
    """One step of the state-space controller (thesis 5.4.1, Algorithm 3).

    Args:
        structure: the controller structure (static).
        params: the controller parameters (one world).
        pstate: the policy state (`control.policy.initial_policy_state`).
        obs: the `Observation` of the state the step acts on (its model must be built
            with `SolverOptions(root_motor=True)`).

    Returns:
        (the pass-2 `Control` of the real step, the new policy state with this step
        written into its trace).
    """
    terms = control_terms(structure, params, pstate, obs)
    ps = terms.pstate
    k = ps.step
    if ps.trace_index.shape[0] == 0:  # record=0: no trace
        return terms.ctrl, replace(ps, step=k + 1)
    ps = replace(
        ps, step=k + 1, trace_index=ps.trace_index.at[k].set(ps.index, mode="drop"),
        trace_stance=ps.trace_stance.at[k].set(ps.stance, mode="drop"),
        trace_torque=ps.trace_torque.at[k].set(terms.tau_root, mode="drop"),
        trace_com=ps.trace_com.at[k].set(terms.com, mode="drop"),
        trace_cop=ps.trace_cop.at[k].set(terms.cop, mode="drop"))
    return terms.ctrl, ps
