"""One simulation step (thesis 3.7) and fixed-length rollouts.

Semi-implicit (symplectic) Euler: external forces update the velocities, the constraint
solver applies impulses so that the velocity-level rows hold after the step, then the
positions and orientations advance with the new velocities.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.math.rotations import quat_mul, quat_to_mat, rotate
from physcap_jax.sim.model import Control, Model, State
from physcap_jax.sim.rows import build_rows
from physcap_jax.sim.solver import solve


class StepInfo(eqx.Module):
    """Per-step contact and solver report.

    contact_point (ncp, 3): world contact points of the candidates; contact_force (ncp,):
    normal force (N), 0 where not in contact; contact_normal (ncp, 3); supported (nb,):
    the body is pushed by the environment; impact_speed (): largest approach speed of a
    contact that received an impulse this step (m/s); residual_max/residual_rms: LCP
    residual after the last sweep; nonfinite (): the new state has a NaN/inf.
    """

    contact_point: jax.Array
    contact_force: jax.Array
    contact_normal: jax.Array
    supported: jax.Array
    impact_speed: jax.Array
    residual_max: jax.Array
    residual_rms: jax.Array
    nonfinite: jax.Array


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


def step(model: Model, state: State, ctrl: Control) -> tuple[State, StepInfo]:
    """Advance one step of model.dt. Pure; jit once, vmap over worlds."""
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
    lam0 = state.lam * model.warm_factor * jnp.asarray(topo.row_warm, dt.dtype) \
        if topo.warmstart else jnp.zeros_like(state.lam)
    v, lam, rmax, rrms = solve(topo, rows, jnp.concatenate([vel, angvel], -1),
                               1.0 / model.body_mass, iinv, lam0, model.omega)
    vel, angvel = v[:, :3], v[:, 3:]
    xpos = state.xpos + dt * vel
    wq = jnp.concatenate([jnp.zeros_like(angvel[:, :1]), angvel], -1)
    xquat = state.xquat + 0.5 * dt * quat_mul(wq, state.xquat)
    xquat = xquat / jnp.linalg.norm(xquat, axis=-1, keepdims=True)
    new = State(xpos, xquat, vel, angvel, state.time + dt, lam)

    c0 = topo.contact_row_start
    lam_n = lam[c0::3][: topo.ncp] if topo.ncp else jnp.zeros((0,), dt.dtype)
    cpb = np.asarray(topo.cp_body, int)
    pressed = lam_n > 1e-6 * model.body_mass[cpb] * 9.81 * dt
    supported = jnp.zeros(topo.nbody, bool).at[cpb].max(pressed) if topo.ncp else \
        jnp.zeros(topo.nbody, bool)
    impact = jnp.max(jnp.where(pressed, -vn, 0.0), initial=0.0)
    finite = jnp.array(True)
    for a in (xpos, xquat, vel, angvel):
        finite = finite & jnp.all(jnp.isfinite(a))
    info = StepInfo(con.point, lam_n / dt, con.normal, supported, impact, rmax, rrms, ~finite)
    return new, info


def rollout(model: Model, state: State, ctrl: Control, nsteps: int, controls=None,
            checkpoint: bool = False):
    """`nsteps` steps with a fixed control (or `controls` with a leading time axis).

    Returns (final state, (states stacked over time, infos stacked over time)).
    `checkpoint=True` rematerialises each step in reverse mode (memory O(1) per step).
    """
    f = jax.checkpoint(step) if checkpoint else step

    def body(s, c):
        s2, info = f(model, s, ctrl if controls is None else c)
        return s2, (s2, info)

    return jax.lax.scan(body, state, controls, length=nsteps)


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


_ = rotate
