"""The state-space controller as a closed-loop policy for `sim.step.rollout` and
`rollout_batch`.

    structure = make_structure(world.info, kinds=("time",), stance="auto")
    params = default_params(structure, q0)                  # ControllerParams
    policy = controller_policy(structure)                    # static; cached per structure
    s0 = initial_world_state(model, info, params)            # State from q0, qdot0
    ps0 = initial_policy_state(structure, model, s0, record=T)
    final, (states, infos), ps, last = rollout(model, s0, None, T, policy=policy,
                                               params=params, policy_state=ps0)
    ps.trace_index                                           # (T,) FSM state per step

A batch of candidates (CMA-ES): params with a leading axis B on every leaf, states and
policy states from `initial_world_states` / `initial_policy_states`, and
`rollout_batch(model, states, None, T, policy=policy, params=params,
policy_state=ps0, params_axes=0)`: one program for any parameter values. The model comes
from `Observation.model`, so worlds with per-world pushes or frictions
(`rollout_batch(..., model_axes=...)`) work as well.

Per-step outputs for replay: `initial_policy_state(..., record=R)` keeps the first R
steps' FSM state index, stance side, tau_error^root, centre of mass and centre of
pressure in the policy state (`PolicyState.trace_*`), so the final policy state of a
rollout of R steps holds them for every step (-1 / 0 in unused slots); a continued
rollout keeps writing after the last written step. With record=0 (the default) nothing
is kept.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.control.balance import center_of_mass
from physcap_jax.control.fsm import PolicyState
from physcap_jax.control.lowlevel import control_step
from physcap_jax.control.params import STANCES, ControllerParams, Structure
from physcap_jax.math.rotations import quat_to_mat
from physcap_jax.sim.collision import collide_bodies
from physcap_jax.sim.model import State

__all__ = [
    "TOUCH",
    "controller_policy",
    "initial_feet",
    "initial_policy_state",
    "initial_policy_states",
    "initial_world_state",
    "initial_world_states",
]

TOUCH = 2e-3  # m: a foot part this close to the environment counts as supported at start


@functools.lru_cache(maxsize=None)
def controller_policy(structure: Structure):
    """The policy `policy(params, policy_state, obs, t) -> (Control, policy_state)` of the
    controller `structure` (`control_step`; `params` a `ControllerParams`, the policy
    state a `PolicyState`). The same structure gives the same function object, so
    rollouts compiled for it are reused."""

    def policy(params: ControllerParams, pstate: PolicyState, obs, t):
        del t
        return control_step(structure, params, pstate, obs)

    policy.__name__ = policy.__qualname__ = f"controller_policy_{structure.nstates}_states"
    return policy


def initial_feet(structure: Structure, model, state, touch: float = TOUCH):
    """(2,) bool (right, left): some contact candidate of that foot's parts lies within
    `touch` metres of (or inside) the environment in `state`."""
    lay = structure.layout
    con = collide_bodies(model, state.xpos, quat_to_mat(state.xquat))
    cpb = np.asarray(model.topo.cp_body, int)
    flags = []
    for parts in lay.foot_parts:
        mask = jnp.asarray(np.isin(cpb, parts))
        flags.append(jnp.any(mask & (con.dist < touch)))
    return jnp.stack(flags)


def initial_policy_state(structure: Structure, model, state: State, record: int = 0,
                         touch: float = TOUCH) -> PolicyState:
    """The policy state at the start of a controlled rollout (one world).

    FSM state 0, time 0; the foot flags are the geometric contact of `state`
    (`initial_feet`): the first step's `StepInfo` (the rollout's `zero_info`) is not used
    for them. Stance: state 0's side; for "auto" the foot that touches alone, else the
    one nearer (on the ground plane) to the centre of mass. Heading: the yaw of the
    pelvis in `state` (the root targets' yaw is counted from it). `record`: steps of
    per-step trace to keep (module docstring)."""
    lay = structure.layout
    dtype = model.dt.dtype
    feet = initial_feet(structure, model, state, touch)
    com, _ = center_of_mass(model, state, lay.nchar)
    foot = jnp.stack([state.xpos[p[0]] for p in lay.foot_parts])
    dist = jnp.sum((foot[:, :2] - com[None, :2]) ** 2, -1)
    nearer = jnp.where(dist[1] < dist[0], 1, 0)
    auto = jnp.where(feet[0] & ~feet[1], 0, jnp.where(feet[1] & ~feet[0], 1, nearer))
    mode = STANCES.index(structure.stance[0])
    stance = auto if mode == 2 else jnp.asarray(mode)
    rot = quat_to_mat(state.xquat[0])
    heading = jnp.arctan2(rot[1, 0], rot[0, 0])
    r = int(record)
    return PolicyState(
        index=jnp.zeros((), jnp.int32), time=jnp.zeros((), dtype), feet=feet,
        stance=stance.astype(jnp.int32), cop=jnp.zeros(3, dtype), lam=state.lam,
        cop_valid=jnp.zeros((), bool), fresh=jnp.ones((), bool), heading=heading.astype(dtype),
        step=jnp.zeros((), jnp.int32), trace_index=jnp.full((r,), -1, jnp.int32),
        trace_stance=jnp.full((r,), -1, jnp.int32), trace_torque=jnp.zeros((r, 3), dtype),
        trace_com=jnp.zeros((r, 3), dtype), trace_cop=jnp.zeros((r, 3), dtype))


def initial_policy_states(structure: Structure, model, states: State, record: int = 0,
                          touch: float = TOUCH) -> PolicyState:
    """`initial_policy_state` of a batch of states (leading axis B) in one shared model."""
    return jax.vmap(lambda s: initial_policy_state(structure, model, s, record, touch))(states)


def initial_world_state(model, info, params: ControllerParams) -> State:
    """The simulator `State` of the pose q0 and velocity qdot0 of `params` (jit-, vmap-
    and grad-able, unlike `sim.model.initial_state`; no checks): the character's parts
    by forward kinematics, free objects at their own initial poses."""
    dtype = model.dt.dtype
    kin = info.kin
    q0 = jnp.asarray(params.q0, dtype)
    x, quat = kin.forward(q0)
    lin, ang = kin.forward_velocity(q0, jnp.asarray(params.qdot0, dtype))
    xs, qs, vs, ws = [x], [quat], [lin], [ang]
    for o in info.objects:
        qq = np.asarray(o.quat, float)
        xs.append(jnp.asarray([o.pos], dtype))
        qs.append(jnp.asarray([qq / np.linalg.norm(qq)], dtype))
        vs.append(jnp.asarray([o.vel], dtype))
        ws.append(jnp.asarray([o.angvel], dtype))
    return State(jnp.concatenate(xs), jnp.concatenate(qs), jnp.concatenate(vs),
                 jnp.concatenate(ws), jnp.zeros((), dtype), jnp.zeros(model.topo.nrows, dtype))


def initial_world_states(model, info, params: ControllerParams) -> State:
    """`initial_world_state` of a batch of parameters (leading axis B on every leaf)."""
    return jax.vmap(lambda p: initial_world_state(model, info, p))(params)
