"""Shared fixtures: compiled rollouts are built once per session.

Compilation cache: the session keeps JAX's persistent compilation cache
(physcap_jax.sim.compile.enable_cache) in pytest's cache directory
(``.pytest_cache/d/physcap_xla``; ``pytest --cache-clear`` empties it), never in the
user's own cache directory: the `physcap` commands that tests run, in-process or as
subprocesses, see it as ``PHYSCAP_CACHE_DIR``. ``PHYSCAP_TEST_CACHE_DIR=off`` runs the
session without a cache (as does ``-p no:cacheprovider``), ``PHYSCAP_TEST_CACHE_DIR=DIR``
uses DIR.

Compiler optimisation: the default suite's time goes mostly to XLA compiling, so the
session compiles at XLA's optimisation level 0 (``--xla_backend_optimization_level=0``
in XLA_FLAGS, which the commands run as subprocesses inherit): about 35 % less time,
the same programs, results equal within float rounding (other instruction selection,
e.g. no fused multiply-adds). ``PHYSCAP_TEST_XLA_OPT=default`` (what ``make test-all``
sets) compiles as the `physcap` commands do; a test that compares bits with a reference
written at the default level reruns itself that way (fixture `at_default_optimisation`). A
session started with XLA_FLAGS already set keeps them.
"""

import os
import subprocess
import sys
from pathlib import Path

XLA_OPT_ENV = "PHYSCAP_TEST_XLA_OPT"  # "default", or an XLA optimisation level (0: default)
_OPT = os.environ.get(XLA_OPT_ENV, "0").strip()
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false" + (
    "" if _OPT == "default" else f" --xla_backend_optimization_level={int(_OPT)}"))

import pytest  # noqa: E402

TEST_CACHE_LIMIT = 1 << 30  # bytes; the oldest entries go first (every code change adds some)


def pytest_configure(config):
    from physcap_jax.sim.compile import CACHE_ENV, CACHE_OFF, enable_cache

    env = os.environ.get("PHYSCAP_TEST_CACHE_DIR", "").strip()
    cache = getattr(config, "cache", None)  # None with -p no:cacheprovider
    if env.lower() in CACHE_OFF or (not env and cache is None):
        path = "off"
    else:
        path = env or str(cache.mkdir("physcap_xla"))
    os.environ[CACHE_ENV] = path  # the commands under test use the same cache (or none)
    if enable_cache() is not None:
        _prune(Path(path), TEST_CACHE_LIMIT)


def lowered_optimisation() -> bool:
    """Whether this session compiles below XLA's default optimisation level."""
    return "--xla_backend_optimization_level" in os.environ.get("XLA_FLAGS", "")


def _rerun_at_default_optimisation(nodeid: str) -> None:
    """Runs the test `nodeid` in a new pytest process compiling at XLA's default
    optimisation level (the level of the `physcap` commands); fails with its output if
    it fails there."""
    env = dict(os.environ, **{XLA_OPT_ENV: "default"})
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_backend_optimization_level")]
    env["XLA_FLAGS"] = " ".join(flags)
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n0", "-m", "", nodeid],
                       cwd=root, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, f"{nodeid} at the default optimisation level:\n{r.stdout}{r.stderr}"


@pytest.fixture
def at_default_optimisation(request):
    """For tests that compare with a reference bit for bit: in a session compiling at a
    lowered optimisation level, runs the test again in a pytest process at XLA's default
    level and gives True (the test then returns: it has passed there); else False."""
    if not lowered_optimisation():
        return False
    _rerun_at_default_optimisation(request.node.nodeid)
    return True


def _prune(d: Path, limit: int) -> None:
    """Deletes the oldest cache entries until the directory holds at most `limit` bytes."""
    entries = []
    for p in d.iterdir():
        try:
            st = p.stat()
        except OSError:  # deleted meanwhile by a concurrent session
            continue
        entries.append((st.st_mtime, st.st_size, p))
    total = sum(e[1] for e in entries)
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= limit:
            break
        p.unlink(missing_ok=True)
        total -= size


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
