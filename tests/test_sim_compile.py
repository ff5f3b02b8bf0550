"""sim.compile: the simulator's XLA CPU options change code generation, not results."""

import jax
import numpy as np

from physcap_jax.sim.compile import CPU_OPTIONS, compiler_options, jit
from physcap_jax.sim.model import SolverOptions
from physcap_jax.sim.step import rollout


def test_options_active_on_this_cpu():
    """This jaxlib accepts the options, so simulator code is compiled with them."""
    assert jax.default_backend() != "cpu" or compiler_options() == CPU_OPTIONS


def test_tuned_compile_gives_the_same_rollout(drifting_stand):
    """The standing humanoid with contacts, motors and limits (warm started): one step of
    the tuned executable equals XLA's default one to float32 rounding; after 20 steps the
    poses still agree to 1e-4 (measured 2e-6 m, 7e-6; the velocities of light parts differ
    by up to 1e-2, rounding amplified by the unconverged warm-started solves)."""
    model, s, ctrl = drifting_stand(SolverOptions())
    run = lambda s: rollout(model, s, ctrl, 20)[1][0]  # the states after every step
    a, b = jax.jit(run)(s), jit(run)(s)
    first = jax.tree_util.tree_map(lambda x: x[0], (a, b))
    for x, y in zip(*map(jax.tree_util.tree_leaves, first)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-5, rtol=0)
    for x, y in ((a.xpos[-1], b.xpos[-1]), (a.xquat[-1], b.xquat[-1])):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-4, rtol=0)


def test_explicit_options_win():
    f = jit(lambda x: x * 2, compiler_options={"xla_cpu_use_fusion_emitters": True})
    assert float(f(np.float32(3))) == 6.0


def test_nan_is_still_reported_with_fast_min_max(drifting_stand):
    """The tuned options lower min/max without NaN checks (every LCP bound is a clip);
    a NaN that enters a world's state must still reach the state and be flagged, in the
    batch-last solver too, and leave the other worlds untouched."""
    import jax.numpy as jnp

    from physcap_jax.sim.model import State
    from physcap_jax.sim.step import first_nonfinite, rollout_batch

    model, s, ctrl = drifting_stand(SolverOptions())
    nb = 16
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nb,) + x.shape), s)
    states = State(states.xpos, states.xquat, states.vel.at[5, 3, 2].set(jnp.nan),
                   states.angvel, states.time, states.lam)
    final, bad = jit(lambda st: rollout_batch(model, st, ctrl, 3, chunk=16, devices=None))(
        states)
    assert first_nonfinite(np.asarray(bad).T) == (5, 0)
    assert np.asarray(bad)[:, 5].all() and not np.asarray(bad)[:, np.arange(nb) != 5].any()
    assert not np.isfinite(np.asarray(final.xpos[5])).all()
    ok = jax.jit(lambda st: rollout_batch(model, st, ctrl, 3, chunk=16, devices=None))(states)
    np.testing.assert_allclose(np.asarray(final.xpos[:5]), np.asarray(ok[0].xpos[:5]),
                               atol=1e-5, rtol=0)


def _ball():
    """(model, state, ctrl) of a ball bouncing on the ground: a world that compiles fast."""
    from physcap_jax.io.scene import FreeObject
    from physcap_jax.sim.setup import standing_world

    w = standing_world(None, objects=(FreeObject("sphere", (0.1,), mass=1.0,
                                                 pos=(0, 0, 0.3), vel=(1.0, 0, 0)),))
    return w.model, w.state, w.ctrl


def test_public_entry_points_compile_once():
    """Called from plain Python, `rollout_batch`, `rollout` and `step` trace (and compile)
    once per static configuration: a second call with new array values reuses the
    program and gives what the caller's own `jax.jit` of the same call gives (a ball
    bouncing on the ground: a small world, so the test compiles little)."""
    import jax.numpy as jnp

    from physcap_jax.sim.step import rollout_batch, step

    model, s, ctrl = _ball()
    traces = []

    def policy(g, ps, obs, t):  # counts its traces: a retrace appends again
        traces.append(1)
        return ctrl, ps + g  # the policy state integrates the parameter

    states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 2), s)
    kw = dict(policy=policy, devices=None, policy_state=jnp.zeros(2))
    for g in (jnp.array([1.0, 0.5]), jnp.array([0.25, 0.0])):
        out = rollout_batch(model, states, None, 3, params=g, **kw)
    assert len(traces) == 1
    np.testing.assert_allclose(np.asarray(out[2]), [0.75, 0.0])
    ref = jax.jit(lambda g: rollout_batch(model, states, None, 3, params=g, **kw))(g)
    np.testing.assert_allclose(np.asarray(out[0].xpos), np.asarray(ref[0].xpos), atol=1e-6)

    traces.clear()
    for g in (1.0, 0.7):
        last = rollout(model, s, None, 2, policy=policy, params=jnp.float32(g),
                       policy_state=jnp.float32(0))
    assert len(traces) == 1 and abs(float(last[2]) - 1.4) < 1e-6
    n0 = step.cache_size()
    a = step(model, s, ctrl)[0]
    b = step(model, a, ctrl)[0]  # same shapes: no new program, a different state
    assert step.cache_size() == n0 + (n0 == 0)
    assert not np.array_equal(np.asarray(a.xpos), np.asarray(b.xpos))
    c = jit(step)(model, a, ctrl)[0]
    np.testing.assert_array_equal(np.asarray(b.xpos), np.asarray(c.xpos))


def test_entry_points_inline_inside_a_jit_with_constant_arguments():
    """A rollout whose arguments are all constants of the caller's jit (nothing traced)
    is inlined there, and one under vmap over something else runs too."""
    import jax.numpy as jnp

    model, s, ctrl = _ball()
    inside = jax.jit(lambda: rollout(model, s, ctrl, 2)[0].xpos)()
    outside = rollout(model, s, ctrl, 2)[0].xpos
    np.testing.assert_allclose(np.asarray(inside), np.asarray(outside), atol=1e-6)
    scaled = jax.vmap(lambda x: rollout(model, s, ctrl, 2)[0].xpos[0, 2] * x)(jnp.ones(2))
    np.testing.assert_allclose(np.asarray(scaled), float(outside[0, 2]), atol=1e-6)
