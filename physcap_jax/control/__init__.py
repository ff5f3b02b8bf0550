"""State-space controller of thesis 5.4.1 (see `control.policy` for how to use it)."""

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
