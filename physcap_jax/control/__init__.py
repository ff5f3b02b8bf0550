"""State-space controller of thesis 5.4.1 as a closed-loop simulator policy.

- `params`: `Structure` (static: states, transitions, stance sides, loop, target
  encoding, body layout) and `ControllerParams` (traced: targets, root target, alpha and
  softness per DOF group, balance vartheta, durations, gamma, q0, qdot0, PCA U and b);
- `fsm`: the state machine on time and foot contact, `PolicyState`;
- `balance`: COM, COP, eq. (5.11) and the swing-hip feedback of eq. (5.10);
- `lowlevel`: Algorithm 3 (`control_step`, `control_terms`);
- `policy`: `controller_policy`, initial policy and world states (usage example there);
- `presets`: `stand`, one-state quiet standing;
- `tracking`: the two-pass tracking control of Algorithm 2 (chapter 4).
"""

from physcap_jax.control.fsm import PolicyState
from physcap_jax.control.lowlevel import control_step
from physcap_jax.control.params import (
    BodyLayout,
    ControllerParams,
    Structure,
    body_layout,
    default_params,
    make_structure,
)
from physcap_jax.control.policy import (
    controller_policy,
    initial_policy_state,
    initial_policy_states,
    initial_world_state,
    initial_world_states,
)

__all__ = [
    "BodyLayout",
    "ControllerParams",
    "PolicyState",
    "Structure",
    "body_layout",
    "control_step",
    "controller_policy",
    "default_params",
    "initial_policy_state",
    "initial_policy_states",
    "initial_world_state",
    "initial_world_states",
    "make_structure",
]
