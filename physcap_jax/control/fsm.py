"""The controller's state machine as arrays (thesis 5.4.1, 5.4.1.3).

The policy state (`PolicyState`) is a fixed-shape pytree carried through the rollout's
scan: the current state index, the time spent in it, the foot-support flags of the
previous step, the stance side, the previous centre of pressure (for its velocity), the
heading the root target's yaw is counted from, and an optional per-step trace.

Transitions (`transition`) happen before the control of a step is computed, at most one
per step:

- "time": when the time already spent in the state reaches phi_i (within half a step:
  the state lasts round(phi_i / dt) steps, at least one);
- "left" / "right": when that foot becomes supported: one of its parts (foot, toes) is
  supported in the `StepInfo` the policy sees now and none of them was in the one it saw
  at the previous step;
- the last state of a chain (`Structure.loop` None) is never left; with `loop=k` its
  transition goes to state k.

The new state starts with time 0; the step's control comes from the new state, and the
time in state grows by dt after it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.control.params import KINDS, STANCES, BodyLayout, Structure

__all__ = ["PolicyState", "foot_flags", "transition", "update_stance"]


class PolicyState(eqx.Module):
    """What the controller carries from step to step (one world; all arrays).

    Attributes:
        index: () int32 current FSM state.
        time: () time (s) spent in the current state before this step.
        feet: (2,) bool (right, left) foot supported at the previous step.
        stance: () int32 stance side (0 right, 1 left); the swing side is 1 - stance.
        cop: (3,) centre of pressure at the previous step (for its velocity).
        lam: (nrows,) the pass-1 impulses of the previous step (pass 1 of Algorithm 3
            warm-starts from them, `control.lowlevel`).
        cop_valid: () bool whether `cop` came from a real step (else the COP velocity
            is taken as 0).
        fresh: () bool True before the first step: the `StepInfo` the policy sees then
            is the rollout's initial one (`zero_info`, nothing supported), so the foot
            flags keep the initial state's geometric contact instead.
        heading: () yaw (rad) of the pelvis at the start: the root target's yaw is
            counted from it.
        step: () int32 policy calls so far (the trace index).
        trace_index: (R,) int32 FSM state used at each step (R = `record`; -1 unused).
        trace_stance: (R,) int32 stance side at each step.
        trace_torque: (R, 3) tau_error^root of Algorithm 3 (N m, world) at each step.
        trace_com: (R, 3) centre of mass of the character at each step.
        trace_cop: (R, 3) centre of pressure at each step.
    """

    index: jax.Array
    time: jax.Array
    feet: jax.Array
    stance: jax.Array
    cop: jax.Array
    lam: jax.Array
    cop_valid: jax.Array
    fresh: jax.Array
    heading: jax.Array
    step: jax.Array
    trace_index: jax.Array
    trace_stance: jax.Array
    trace_torque: jax.Array
    trace_com: jax.Array
    trace_cop: jax.Array


def foot_flags(layout: BodyLayout, supported):
    """(2,) bool (right, left): any part of that foot supported; supported (nb,) bool."""
    return jnp.stack([jnp.any(supported[np.asarray(p, int)]) for p in layout.foot_parts])


def transition(structure: Structure, index, time, feet_prev, feet_now, duration, dt):
    """One FSM update (thesis 5.4.1.3).

    Args:
        structure: the controller structure (static).
        index: () int32 current state; time: () time spent in it.
        feet_prev, feet_now: (2,) bool (right, left) foot support at the previous and the
            current step.
        duration: (M,) phi; dt: () step.

    Returns:
        (index, time, fired): the state after the update, its time in state (0 after a
        transition) and whether the transition fired.
    """
    kind = jnp.asarray([KINDS.index(k) for k in structure.kinds], jnp.int32)[index]
    nxt = jnp.asarray(structure.next_states, jnp.int32)[index]
    leaves = jnp.asarray(structure.leaves, bool)[index]
    rising = feet_now & ~feet_prev
    on_time = time >= duration[index] - 0.5 * dt
    # KINDS = ("time", "left", "right"); feet are (right, left)
    fire = jnp.where(kind == 0, on_time, jnp.where(kind == 1, rising[1], rising[0])) & leaves
    return (jnp.where(fire, nxt, index).astype(jnp.int32), jnp.where(fire, 0.0, time)
            .astype(time.dtype), fire)


def update_stance(structure: Structure, index, stance, feet_now):
    """Stance side () int32 of state `index`: its fixed side, or for "auto" the foot that
    is supported alone (the previous stance while both or neither are)."""
    mode = jnp.asarray([STANCES.index(s) for s in structure.stance], jnp.int32)[index]
    only_r = feet_now[0] & ~feet_now[1]
    only_l = feet_now[1] & ~feet_now[0]
    auto = jnp.where(only_r, 0, jnp.where(only_l, 1, stance))
    # STANCES = ("right", "left", "auto")
    return jnp.where(mode == 2, auto, mode).astype(jnp.int32)
