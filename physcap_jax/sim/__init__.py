"""Maximal-coordinate constraint simulator (thesis chapter 3): rigid bodies, constraint rows,
projected Gauss-Seidel on the lo-hi LCP, collision against a static environment."""

from physcap_jax.sim.model import Control, Model, State, build_model
from physcap_jax.sim.step import StepInfo, rollout, step

__all__ = ["Control", "Model", "State", "StepInfo", "build_model", "rollout", "step"]
