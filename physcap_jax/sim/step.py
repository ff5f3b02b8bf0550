"""One simulation step (thesis 3.7) and fixed-length rollouts.

Semi-implicit (symplectic) Euler: external forces update the velocities, the constraint
solver applies impulses so that the velocity-level rows hold after the step, then the
positions and orientations advance with the new velocities.

Rollouts run either open loop (a fixed `Control`, or one per step) or closed loop under a
policy: a pure function

    policy(params, policy_state, obs, t) -> (Control, policy_state)

called before every step. `params` is any pytree of (traced) parameters, `policy_state` a
pytree carried from step to step, `obs` an `Observation` (the `State` before the step and
the `StepInfo` of the step that produced it) and `t` the int32 step index. The policy
function itself is static: a different function is a different program, different
`params` values are not (see docs/design.md). The simulator knows nothing about what the
policy does with its state (a state machine, a filter, a schedule).

The public functions (`step`, `step_batch`, `solve_impulses`, `rollout`, `rollout_batch`)
compile once: called from plain Python, each runs a program compiled for its static
arguments and array shapes (with the simulator's compiler options) and reused on the next
call; called inside the caller's own `jax.jit`/`vmap`/`grad`/`scan` they are traced
inline (`physcap_jax.sim.compile.compile_once`). The policy is a static argument: pass the
same function object to reuse the program (a new lambda on every call compiles again).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.math.rotations import quat_mul, quat_to_mat
from physcap_jax.sim.compile import compile_once
from physcap_jax.sim.model import Control, Model, State
from physcap_jax.sim.projection import project_limits
from physcap_jax.sim.rows import build_rows
from physcap_jax.sim.solver import solve

__all__ = ["Observation", "StepInfo", "batch_axes", "check_finite", "constant_policy",
           "external_wrench", "first_nonfinite", "pick_devices", "rollout", "rollout_batch",
           "solve_impulses", "step", "step_batch", "zero_info"]


class StepInfo(eqx.Module):
    """Per-step contact and solver report.

    contact_point (ncp, 3): world contact points of the candidates; contact_force (ncp,):
    normal force (N), 0 where not in contact; contact_normal (ncp, 3); supported (nb,):
    the body is pushed by the environment (the ground and static boxes; a contact with a
    free object or another part does not count: a foot standing on a free box is
    `pair_pushed`, not supported); impact_speed (): largest approach speed of an
    environment contact that received an impulse this step (m/s);
    residual_max/residual_rms: LCP residual after the last sweep; limit_correction ():
    largest position correction onto a joint limit this step (rad, `sim.projection`; what
    the velocity-level limit rows left over), 0 without projection; nonfinite (): the new
    state has a NaN/inf.

    Contacts between two dynamic bodies: pair_force (nself + nobj,): normal force (N) of
    every self-collision pair (`Topology.self_pairs`), then of every object contact slot
    (`Topology.obj_slot_bodies`, body X pushed along +n, body Y along -n), 0 where apart;
    pair_pushed (nb,): the body received a normal impulse from such a contact this step
    (a part hit by a free object, an object resting on a part or another object).
    """

    contact_point: jax.Array
    contact_force: jax.Array
    contact_normal: jax.Array
    supported: jax.Array
    impact_speed: jax.Array
    residual_max: jax.Array
    residual_rms: jax.Array
    limit_correction: jax.Array
    nonfinite: jax.Array
    pair_force: jax.Array
    pair_pushed: jax.Array


class Observation(eqx.Module):
    """What a policy sees before a step.

    state: the `State` before the step (one world). info: the `StepInfo` of the step that
    produced `state`; before the first step of a rollout it is the `info` passed to the
    rollout, by default `zero_info(model)` (no contacts, nothing supported). model: the
    `Model` of that world (in a batch, the world's own slice of the batched fields), so a
    policy can query the simulator (`solve_impulses`) in the world it acts in.
    """

    state: State
    info: StepInfo
    model: Model


def zero_info(model: Model) -> StepInfo:
    """The `StepInfo` a policy sees before the first step: the shapes and dtypes `step`
    reports for one world, all zero / False (no contact, no body supported, no impact,
    residuals 0, finite)."""
    topo = model.topo
    dtype = model.dt.dtype
    z = jnp.zeros((), dtype)
    return StepInfo(jnp.zeros((topo.ncp, 3), dtype), jnp.zeros((topo.ncp,), dtype),
                    jnp.zeros((topo.ncp, 3), dtype), jnp.zeros((topo.nbody,), bool), z, z, z,
                    z, jnp.zeros((), bool), jnp.zeros((topo.nself + topo.nobj,), dtype),
                    jnp.zeros((topo.nbody,), bool))


def constant_policy(params: Control, policy_state, obs: Observation, t):
    """The open-loop policy: `params` is the `Control` applied at every step. A rollout
    with `policy=constant_policy, params=ctrl` gives the fixed-`ctrl` rollout's states;
    the fixed-`ctrl` call itself does not go through the policy hook."""
    del obs, t
    return params, policy_state


def external_wrench(model: Model, state: State, ctrl: Control, mats):
    """Gravity, control forces and active pushes: world force and torque per body."""
    m = model.body_mass[:, None]
    force = m * model.gravity[None] + ctrl.force
    torque = ctrl.torque
    if model.push_force.shape[0]:
        t = state.time
        on = (t >= model.push_start) & (t < model.push_start + model.push_duration)
        f = model.push_force * on[:, None]  # (np, 3)
        body_mats = jnp.einsum("pb,bij->pij", model.push_onehot, mats)
        r = jnp.einsum("pij,pj->pi", body_mats, model.push_point)
        force = force + model.push_onehot.T @ f
        torque = torque + model.push_onehot.T @ jnp.cross(r, f)
    return force, torque


def _pre_solve(model: Model, state: State, ctrl: Control):
    """Forces, velocity prediction and the rows of the current state (one world)."""
    topo = model.topo
    dt = model.dt
    mats = quat_to_mat(state.xquat)
    inv_i = 1.0 / model.body_inertia
    iinv = jnp.einsum("bij,bj,bkj->bik", mats, inv_i, mats)
    force, torque = external_wrench(model, state, ctrl, mats)
    if topo.gyroscopic:
        iw = jnp.einsum("bij,bj,bkj->bik", mats, model.body_inertia, mats)
        torque = torque - jnp.cross(state.angvel, jnp.einsum("bij,bj->bi", iw, state.angvel))
    vel = state.vel + dt * force / model.body_mass[:, None]
    angvel = state.angvel + dt * jnp.einsum("bij,bj->bi", iinv, torque)
    rows, con, vn = build_rows(model, state, vel, angvel, ctrl)
    if topo.warmstart:
        # the warm start is a solver detail: without warmstart_grad, AD treats the last
        # step's impulses as constants (SolverOptions.warmstart_grad; forward unchanged)
        lam = state.lam if topo.warmstart_grad else jax.lax.stop_gradient(state.lam)
        lam0 = lam * model.warm_factor * jnp.asarray(topo.row_warm, dt.dtype)
    else:
        lam0 = jnp.zeros_like(state.lam)
    v = jnp.concatenate([vel, angvel], -1)
    return v, iinv, rows, lam0, (con, vn), (1.0 / model.body_mass, model.omega,
                                           model.momentum)


def _post_solve(model: Model, state: State, v, vp, lam, rmax, rrms, contact):
    """Integrate positions with the new velocities and report contacts (one world)."""
    topo = model.topo
    dt = model.dt
    con, vn = contact
    vel, angvel = v[:, :3], v[:, 3:]
    xpos = state.xpos + dt * (vel + vp[:, :3])
    wq = jnp.concatenate([jnp.zeros_like(angvel[:, :1]), angvel + vp[:, 3:]], -1)
    xquat = state.xquat + 0.5 * dt * quat_mul(wq, state.xquat)
    xquat = xquat / jnp.linalg.norm(xquat, axis=-1, keepdims=True)
    if topo.project_limits and topo.nang:
        with jax.named_scope("projection"):
            xpos, xquat, corr = project_limits(model, xpos, xquat)
    else:
        corr = jnp.zeros((), dt.dtype)
    new = State(xpos, xquat, vel, angvel, state.time + dt, lam)

    c0 = topo.contact_row_start
    lam_n = lam[c0::3][: topo.ncp] if topo.ncp else jnp.zeros((0,), dt.dtype)
    cpb = np.asarray(topo.slot_body, int)
    supported = jnp.zeros(topo.nbody, bool)
    impact = jnp.zeros((), dt.dtype)
    if topo.ncp:
        pressed = lam_n > 1e-6 * model.body_mass[cpb] * 9.81 * dt
        supported = supported.at[cpb].max(pressed)
        impact = jnp.max(jnp.where(pressed, -vn, 0.0))
    pair_lam, pair_pushed = _pair_report(model, lam)
    finite = jnp.array(True)
    for a in (xpos, xquat, vel, angvel):
        finite = finite & jnp.all(jnp.isfinite(a))
    info = StepInfo(con.point, lam_n / dt, con.normal, supported, impact, rmax, rrms, corr,
                    ~finite, pair_lam / dt, pair_pushed)
    return new, info


def _pair_report(model: Model, lam):
    """Normal impulses (nself + nobj,) of the contacts between two dynamic bodies
    (self-collision pairs, then object contact slots) and which bodies (nb,) they pushed
    (an impulse above 1e-6 of the lighter body's weight times dt)."""
    topo = model.topo
    dtype = model.dt.dtype
    pushed = jnp.zeros(topo.nbody, bool)
    n = topo.nself + topo.nobj
    if not n:
        return jnp.zeros((0,), dtype), pushed
    # the self rows and the object rows are contiguous: 3 rows per contact, normal first
    lam_n = lam[topo.self_row_start:topo.self_row_start + 3 * n:3]
    pairs = np.asarray(list(topo.self_pairs) + list(topo.obj_slot_bodies), int)
    m = jnp.minimum(model.body_mass[pairs[:, 0]], model.body_mass[pairs[:, 1]])
    pressed = lam_n > 1e-6 * m * 9.81 * model.dt
    pushed = pushed.at[pairs[:, 0]].max(pressed).at[pairs[:, 1]].max(pressed)
    return lam_n, pushed


@compile_once()
def step(model: Model, state: State, ctrl: Control) -> tuple[State, StepInfo]:
    """Advance one world by model.dt. Pure; jit once, vmap over worlds (or use
    `step_batch`, which solves a batch in the faster batch-last layout)."""
    v, iinv, rows, lam0, contact, (minv, omega, beta) = _pre_solve(model, state, ctrl)
    v, vp, lam, rmax, rrms = solve(model.topo, rows, v, minv, iinv, lam0, omega, beta)
    return _post_solve(model, state, v, vp, lam, rmax, rrms, contact)


@compile_once()
def solve_impulses(model: Model, state: State, ctrl: Control):
    """The row impulses (nrows,) (N s, flat layout of `model.topo`) that `step` would
    apply to one world, without integrating: an inverse-dynamics query. The controllers
    use it to measure the torques their motor and root rows ask for (thesis Algorithm 3);
    `Topology.motor_row_start` and `root_row_start` index the rows."""
    v, iinv, rows, lam0, _, (minv, omega, beta) = _pre_solve(model, state, ctrl)
    return solve(model.topo, rows, v, minv, iinv, lam0, omega, beta)[2]


def _last(x):
    return jnp.moveaxis(x, 0, -1)


def _first(x):
    return jnp.moveaxis(x, -1, 0)


@compile_once(("model_axes", "ctrl_axes"))
def step_batch(model: Model, states: State, ctrls: Control, model_axes=None, ctrl_axes=0):
    """`step` for a batch of worlds (leading axis B of `states`).

    model_axes / ctrl_axes: `jax.vmap` in_axes for the model and the controls (None:
    shared by all worlds; see `batch_axes` for a model with some per-world fields). The
    constraint solve runs batch-last so each row update is one vector operation over B.
    """
    pre = jax.vmap(_pre_solve, in_axes=(model_axes, 0, ctrl_axes))
    with jax.named_scope("pre_solve"):
        v, iinv, rows, lam0, contact, (minv, omega, beta) = pre(model, states, ctrls)
    rows = jax.tree_util.tree_map(_last, rows)
    with jax.named_scope("solve"):
        v, vp, lam, rmax, rrms = solve(model.topo, rows, _last(v), _last(minv),
                                       _last(iinv), _last(lam0), omega, beta)
    post = jax.vmap(_post_solve, in_axes=(model_axes, 0, 0, 0, 0, 0, 0, 0))
    with jax.named_scope("post_solve"):
        return post(model, states, _first(v), _first(vp), _first(lam), rmax, rrms, contact)


def batch_axes(model: Model, batched=()):
    """vmap in_axes for `model`: 0 for the field names in `batched`, None elsewhere."""
    axes = jax.tree_util.tree_map(lambda _: None, model)
    for name in batched:
        object.__setattr__(axes, name, 0)
    return axes


@compile_once(("nsteps", "model_axes", "ctrl_axes", "chunk", "collect", "devices", "policy",
               "params_axes"))
def rollout_batch(model: Model, states: State, ctrl: Control | None, nsteps: int,
                  model_axes=None, ctrl_axes=None, chunk: int | None = None,
                  collect: bool = False, devices="auto", *, policy=None, params=None,
                  policy_state=None, info: StepInfo | None = None, params_axes=0, t0=0):
    """`nsteps` steps of a batch of worlds, optionally in chunks of `chunk` worlds (each
    chunk runs its whole rollout while its working set stays in cache), split over
    devices.

    Args:
        model: the model (shared, or with per-world fields: `model_axes`).
        states: the initial states, leading axis B.
        ctrl: the fixed control of the open-loop rollout; None with a `policy`.
        nsteps: number of steps (static).
        model_axes / ctrl_axes: `jax.vmap` in_axes for the model and the controls (None:
            shared by all worlds; see `batch_axes` for a model with some per-world fields).
        chunk: worlds per chunk (B a multiple of it), None for all at once.
        collect: return the full `StepInfo` of every step instead of the non-finite flags.
        devices: "auto" (every local device when there are several and the batch divides
            evenly into chunks on each; see `physcap_jax.sim.parallel.use_cpu_cores` for
            several CPU devices), None (one device), or a sequence of devices. The worlds
            are split with `jax.shard_map`; each device runs its share in chunks.
        policy: closed loop: `policy(params, policy_state, obs, t) -> (Control,
            policy_state)` written for ONE world (`obs` an `Observation` of one world,
            `t` the int32 step index); rollout_batch vmaps it over the worlds. Static.
        params: the policy's parameters, a pytree (traced: new values do not recompile).
        policy_state: the policy's initial state, a pytree whose leaves have leading axis
            B (one per world); None for a stateless policy (the empty tuple).
        info: the `StepInfo` (leading axis B) the policy sees before the first step, e.g.
            the last one of a previous rollout being continued; None: `zero_info` for
            every world.
        params_axes: vmap in_axes of `params`: 0 (default: every leaf has leading axis B,
            one per world), None (shared by all worlds) or a pytree of 0/None.
        t0: step index of the first step (the policy sees t = t0, t0 + 1, ...).

    Returns:
        Without a policy: (final states, infos (T, B, ...)) if collect else (final states,
        nonfinite flags (T, B)). With a policy: (final states, infos or flags as above,
        final policy states (leading axis B), last StepInfo (leading axis B)).
    """
    nb = jax.tree_util.tree_leaves(states)[0].shape[0]
    devs = pick_devices(devices, nb, chunk)
    if policy is None:
        if len(devs) > 1:
            return _rollout_sharded(model, states, ctrl, nsteps, model_axes, ctrl_axes,
                                    chunk, collect, devs)
        return _rollout_local(model, states, ctrl, nsteps, model_axes, ctrl_axes, chunk,
                              collect)
    _check_closed_loop(ctrl, ctrl_axes=ctrl_axes)
    if info is None:
        info = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nb,) + x.shape),
                                      zero_info(model))
    pol = (policy, _full_axes(params, params_axes))
    pdata = (params, () if policy_state is None else policy_state, info,
             jnp.asarray(t0, jnp.int32))
    if len(devs) > 1:
        (final, ps, last), out = _rollout_sharded(model, states, (), nsteps, model_axes,
                                                  None, chunk, collect, devs, pol, pdata)
    else:
        (final, ps, last), out = _rollout_local(model, states, (), nsteps, model_axes, None,
                                                chunk, collect, pol, pdata)
    return final, out, ps, last


def _check_closed_loop(ctrl, controls=None, ctrl_axes=None):
    """A policy supplies the controls: reject open-loop ones passed with it."""
    if ctrl is not None or controls is not None or ctrl_axes is not None:
        raise ValueError("with a policy, pass ctrl=None (and no controls / ctrl_axes): the "
                         "policy returns the control of every step (for a fixed control "
                         "use constant_policy with params=ctrl)")


def pick_devices(devices, nb: int, chunk: int | None) -> list:
    """The devices `rollout_batch` splits `nb` worlds over (chunks of `chunk` on each);
    [] means one device. See `rollout_batch` for the meaning of `devices`."""
    if devices is None:
        return []
    if isinstance(devices, str):
        if devices != "auto":
            raise ValueError(f"devices must be 'auto', None or a list, got {devices!r}")
        devs = jax.local_devices()
        per = chunk or 1
        if len(devs) < 2 or nb % (len(devs) * per):
            return []
        return devs
    devs = list(devices)
    if nb % len(devs) or (chunk and (nb // len(devs)) % chunk):
        raise ValueError(f"batch {nb} does not split into {len(devs)} devices"
                         + (f" x chunks of {chunk}" if chunk else ""))
    return devs


def _specs(tree, axes, spec_batched):
    from jax.sharding import PartitionSpec as P

    if axes is None:
        return jax.tree_util.tree_map(lambda _: P(), tree)
    if axes == 0:
        return jax.tree_util.tree_map(lambda _: spec_batched, tree)
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    ax = treedef.flatten_up_to(axes)
    return jax.tree_util.tree_unflatten(
        treedef, [P() if a is None else spec_batched for a in ax])


def _rollout_sharded(model, states, ctrl, nsteps, model_axes, ctrl_axes, chunk, collect,
                     devs, pol=None, pdata=None):
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.asarray(devs), ("worlds",))
    w = P("worlds")
    in_specs = (_specs(model, model_axes, w), _specs(states, 0, w), _specs(ctrl, ctrl_axes, w))
    args = (model, states, ctrl)
    if pdata is not None:
        params, ps, info, t0 = pdata
        in_specs += ((_specs(params, pol[1], w), _specs(ps, 0, w), _specs(info, 0, w), P()),)
        args += (pdata,)

    def local(m, s, c, *p):
        return _rollout_local(m, s, c, nsteps, model_axes, ctrl_axes, chunk, collect, pol,
                              *p)

    out_shape = jax.eval_shape(local, *args)
    out_specs = (_specs(out_shape[0], 0, w), jax.tree_util.tree_map(
        lambda _: P(None, "worlds"), out_shape[1]))
    f = jax.shard_map(local, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                      check_vma=False)
    return f(*args)


def _rollout_local(model, states, ctrl, nsteps, model_axes, ctrl_axes, chunk, collect,
                   pol=None, pdata=None):
    """The rollout on one device. Without a policy returns (final states, outputs); with
    one, `pol` = (policy, params_axes), `pdata` = (params, policy_state, info, t0) and
    returns ((final states, final policy states, last infos), outputs)."""
    if pol is None:
        def run(m, s, c, p):
            def body(st, _):
                st2, info = step_batch(m, st, c, model_axes, ctrl_axes)
                return st2, (info if collect else info.nonfinite)
            return jax.lax.scan(body, s, None, length=nsteps)
    else:
        policy, params_axes = pol
        obs_axes = Observation(0, 0, model_axes)
        vpolicy = jax.vmap(policy, in_axes=(params_axes, 0, obs_axes, None))

        def run(m, s, c, p):
            params, ps, info, t0 = p

            def body(carry, t):
                st, ps, info = carry
                c, ps = vpolicy(params, ps, Observation(st, info, m), t)
                st2, info2 = step_batch(m, st, c, model_axes, 0)
                return (st2, ps, info2), (info2 if collect else info2.nonfinite)
            return jax.lax.scan(body, (s, ps, info), t0 + jnp.arange(nsteps, dtype=jnp.int32))

    nb = jax.tree_util.tree_leaves(states)[0].shape[0]
    if chunk is None or chunk >= nb:
        return run(model, states, ctrl, pdata)
    if nb % chunk:
        raise ValueError(f"batch {nb} is not a multiple of chunk {chunk}")
    k = nb // chunk

    sp = lambda x: x.reshape((k, chunk) + x.shape[1:])
    s_chunks = jax.tree_util.tree_map(sp, states)
    m_chunks = _split_axes(model, model_axes, k, chunk)
    c_chunks = _split_axes(ctrl, ctrl_axes, k, chunk)
    if pdata is None:
        p_chunks = None
    else:
        params, ps, info, t0 = pdata
        p_chunks = (_split_axes(params, pol[1], k, chunk), jax.tree_util.tree_map(sp, ps),
                    jax.tree_util.tree_map(sp, info))

    def one(args):
        mc, sc, cc, pc = args
        p = None if pdata is None else (_merge(params, pc[0], pol[1]), pc[1], pc[2], t0)
        return run(_merge(model, mc, model_axes), sc, _merge(ctrl, cc, ctrl_axes), p)

    final, out = jax.lax.map(one, (m_chunks, s_chunks, c_chunks, p_chunks))
    join = lambda x: x.reshape((nb,) + x.shape[2:])
    final = jax.tree_util.tree_map(join, final)
    # (k, T, chunk, ...) -> (T, B, ...)
    out = jax.tree_util.tree_map(
        lambda x: jnp.moveaxis(x, 0, 1).reshape((x.shape[1], nb) + x.shape[3:]), out)
    return final, out


def _full_axes(tree, axes):
    """A vmap in_axes prefix (0 / None / a pytree of them, e.g. {"gain": 0, "base": None})
    expanded to the structure of `tree` (as `batch_axes` gives for the model)."""
    if axes is None or (isinstance(axes, int) and axes == 0):
        return axes
    full = jax.tree_util.tree_map(
        lambda a, sub: jax.tree_util.tree_map(lambda _: a, sub), axes, tree,
        is_leaf=lambda a: a is None)
    bad = [a for a in jax.tree_util.tree_leaves(full) if a != 0]
    if bad:
        raise ValueError(f"params_axes: every entry must be 0 or None, got {bad[0]!r}")
    return full


def _split_axes(tree, axes, k, chunk):
    """The per-world leaves of `tree` (axes 0) reshaped to (k, chunk, ...); others None."""
    if axes is None:
        return None
    if axes == 0:
        return jax.tree_util.tree_map(lambda x: x.reshape((k, chunk) + x.shape[1:]), tree)
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    ax = treedef.flatten_up_to(axes)
    return [None if a is None else x.reshape((k, chunk) + x.shape[1:])
            for x, a in zip(leaves, ax)]


def _merge(tree, chunked, axes):
    """Rebuild `tree` with the chunk's per-world leaves."""
    if axes is None:
        return tree
    if axes == 0:
        return chunked
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return jax.tree_util.tree_unflatten(
        treedef, [x if c is None else c for x, c in zip(leaves, chunked)])


@compile_once(("nsteps", "checkpoint", "policy"))
def rollout(model: Model, state: State, ctrl: Control | None, nsteps: int, controls=None,
            checkpoint: bool = False, *, policy=None, params=None, policy_state=None,
            info: StepInfo | None = None, t0=0):
    """`nsteps` steps of one world with a fixed control, `controls` with a leading time
    axis, or a policy (closed loop).

    Args:
        model, state: the model and the initial state of one world.
        ctrl: the fixed control; None with `controls` or a `policy`.
        nsteps: number of steps (static).
        controls: per-step controls (leading axis nsteps) instead of `ctrl`.
        checkpoint: rematerialise each step in reverse mode (memory O(1) per step).
        policy: `policy(params, policy_state, obs, t) -> (Control, policy_state)`, called
            before every step with the `Observation` of the state it acts on and the
            int32 step index t. Static (a new function recompiles).
        params: pytree of policy parameters (traced: new values do not recompile).
        policy_state: the policy's initial state (pytree; None: the empty tuple).
        info: the `StepInfo` the policy sees before the first step (None: `zero_info`);
            pass the last one of a previous rollout to continue it.
        t0: step index of the first step (the policy sees t = t0, t0 + 1, ...).

    Returns:
        (final state, (states stacked over time, infos stacked over time)); with a policy
        also the final policy state and the last StepInfo: (final state, (states, infos),
        policy state, info).
    """
    f = jax.checkpoint(step) if checkpoint else step
    if policy is None:
        def body(s, c):
            s2, info = f(model, s, ctrl if controls is None else c)
            return s2, (s2, info)

        return jax.lax.scan(body, state, controls, length=nsteps)

    _check_closed_loop(ctrl, controls)

    def closed(carry, t):
        s, ps, inf = carry
        c, ps = policy(params, ps, Observation(s, inf, model), t)
        s2, inf2 = f(model, s, c)
        return (s2, ps, inf2), (s2, inf2)

    carry = (state, () if policy_state is None else policy_state,
             zero_info(model) if info is None else info)
    ts = jnp.asarray(t0, jnp.int32) + jnp.arange(nsteps, dtype=jnp.int32)
    (final, ps, last), out = jax.lax.scan(closed, carry, ts)
    return final, out, ps, last


def first_nonfinite(nonfinite) -> tuple[int, int] | None:
    """(world, step) of the first non-finite state in a (batch, T) or (T,) flag array."""
    a = np.asarray(nonfinite)
    if a.ndim == 1:
        a = a[None]
    bad = np.argwhere(a)
    if bad.size == 0:
        return None
    k = np.lexsort((bad[:, 0], bad[:, 1]))[0]
    return int(bad[k, 0]), int(bad[k, 1])


def check_finite(nonfinite, what: str = "simulation"):
    """Raise FloatingPointError naming the world and step of the first non-finite state."""
    hit = first_nonfinite(nonfinite)
    if hit is not None:
        raise FloatingPointError(f"{what}: state became non-finite in world {hit[0]} at step "
                                 f"{hit[1]}")


