"""Inference (thesis ch. 4): the particle filter, resampling, the physics motion model
and the kinematic baselines (PF / annealed PF with smooth, constant-velocity and mocap
priors)."""

__all__: list[str] = []
