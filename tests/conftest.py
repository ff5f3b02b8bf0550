"""Shared fixtures: compiled rollouts are built once per session.

Compilation cache: the session keeps JAX's persistent compilation cache
(physcap_jax.sim.compile.enable_cache) in pytest's cache directory
(``.pytest_cache/d/physcap_xla``; ``pytest --cache-clear`` empties it), never in the
user's own cache directory: the `physcap` commands that tests run, in-process or as
subprocesses, see it as ``PHYSCAP_CACHE_DIR``. ``PHYSCAP_TEST_CACHE_DIR=off`` runs the
session without a cache (a cold run), ``PHYSCAP_TEST_CACHE_DIR=DIR`` uses DIR.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import pytest  # noqa: E402


def pytest_configure(config):
    from physcap_jax.sim.compile import CACHE_ENV, CACHE_OFF, enable_cache

    env = os.environ.get("PHYSCAP_TEST_CACHE_DIR", "").strip()
    if env.lower() in CACHE_OFF:
        path = "off"
    else:
        path = env or str(config.cache.mkdir("physcap_xla"))
    os.environ[CACHE_ENV] = path  # the commands under test use the same cache (or none)
    enable_cache()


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
