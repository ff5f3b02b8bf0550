"""Maximal-coordinate constraint simulator (thesis chapter 3): rigid bodies, constraint rows,
projected Gauss-Seidel on the lo-hi LCP, collision against a static environment.

The package exports the main records and entry points; the submodules (`model`, `step`,
`solver`, ...) keep their own names: no public name here shadows a submodule, so
``physcap_jax.sim.step`` is always the module (its one-world step function is
``physcap_jax.sim.step.step``).
"""

from physcap_jax.sim.model import Control, Model, State, build_model
from physcap_jax.sim.step import (
    Observation,
    StepInfo,
    constant_policy,
    rollout,
    rollout_batch,
    zero_info,
)

__all__ = [
    "Control",
    "Model",
    "Observation",
    "State",
    "StepInfo",
    "build_model",
    "constant_policy",
    "rollout",
    "rollout_batch",
    "zero_info",
]
