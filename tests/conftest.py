"""Shared fixtures: compiled rollouts are built once per session."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def drifting_stand():
    """make(options) -> (model, state, ctrl): vondrak18 in its rest pose on the ground,
    drifting sideways at 0.3 m/s and spinning at 0.5 rad/s, with hold motors (contacts,
    motors, joints and limits all active in one step)."""

    def make(options):
        from physcap_jax.sim.model import State
        from physcap_jax.sim.setup import standing_world

        world = standing_world(options=options)
        s = world.state
        s = State(s.xpos, s.xquat, s.vel.at[:, 1].add(0.3), s.angvel.at[:, 0].add(0.5),
                  s.time, s.lam)
        return world.model, s, world.ctrl

    return make
