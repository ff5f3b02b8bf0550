"""The momentum-accelerated PGS (sim.solver): same fixed point as plain PGS, faster
convergence on the hard case it was made for (a heavy body on light parts)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.sim.model import SolverOptions
from physcap_jax.sim.step import step


@pytest.fixture(scope="module")
def standing_step(drifting_stand):
    """One step of the standing humanoid with hold motors, a sideways drift and a spin
    (contacts, motors, joints and limits all active)."""

    # the model is an argument: momentum is traced, so both 16-sweep solves (plain and
    # accelerated) run on one program; one compile per number of sweeps
    one_step = jax.jit(lambda m, s, c: step(m, s, c))

    def run(nsweeps, momentum):
        opt = SolverOptions(nsweeps=nsweeps, momentum=momentum, warmstart=False)
        model, s, ctrl = drifting_stand(opt)
        s1, inf = one_step(model, s, ctrl)
        return (np.concatenate([np.asarray(s1.vel), np.asarray(s1.angvel)], 1),
                float(inf.residual_rms))

    return run


@pytest.fixture(scope="module")
def converged(standing_step):
    """Plain PGS run to convergence (1600 sweeps; residual RMS ~5e-4): the reference."""
    return standing_step(1600, 0.0)


def test_momentum_has_the_pgs_fixed_point(standing_step, converged):
    """The accelerated solve converges (400 sweeps) to the plain PGS solution."""
    v_plain, r_plain = converged
    v_mom, r_mom = standing_step(400, 0.8)
    assert r_plain < 2e-3 and r_mom < 2e-3, (r_plain, r_mom)
    # within the reference's own residual (max ~9e-3 after 1600 plain sweeps); the two
    # differ by ~1 m/s between 16-sweep solves (next test)
    np.testing.assert_allclose(v_mom, v_plain, atol=1e-2)


def test_momentum_converges_faster_than_plain_pgs(standing_step, converged):
    """At a fixed budget of 16 sweeps the accelerated solve is closer to the converged
    velocities (measured: 0.44 vs 1.13 m/s or rad/s worst component) and leaves a smaller
    residual (0.040 vs 0.100) than plain PGS (the last of the 16 sweeps is a plain one)."""
    v_ref, _ = converged
    v_plain, r_plain = standing_step(16, 0.0)
    v_mom, r_mom = standing_step(16, 0.8)
    err_plain = np.abs(v_plain - v_ref).max()
    err_mom = np.abs(v_mom - v_ref).max()
    assert err_mom < 0.5 * err_plain, (err_plain, err_mom)
    assert r_mom < r_plain, (r_plain, r_mom)


def _sliding_box(opt):
    """(model, state, ctrl): a box sliding and spinning on the ground (contact and
    friction rows; a small world that compiles fast)."""
    from physcap_jax.io.scene import FreeObject
    from physcap_jax.sim.setup import standing_world

    box = FreeObject("box", (0.4, 0.3, 0.2), mass=5.0, pos=(0, 0, 0.099), vel=(1.0, 0.3, 0),
                     angvel=(0, 0, 2.0), friction=0.5)
    w = standing_world(None, objects=(box,), options=opt)
    return w.model, w.state, w.ctrl


def test_momentum_per_world_without_recompiling():
    """momentum is a traced parameter: worlds of one batch may use different values (the
    sliding box with 3 sweeps, few enough that the momentum changes the result)."""
    import equinox as eqx

    from physcap_jax.sim.step import batch_axes, step_batch

    model, s, ctrl = _sliding_box(SolverOptions(nsweeps=3))
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), s)
    models = eqx.tree_at(lambda m: m.momentum, model, jnp.array([0.0, 0.8], jnp.float32))
    out, _ = jax.jit(lambda m, s: step_batch(m, s, ctrl, batch_axes(model, ("momentum",)),
                                             None))(models, states)
    one_world = jax.jit(lambda s, b: step(eqx.tree_at(lambda m: m.momentum, model, b), s,
                                          ctrl))  # one program for both values
    one = [one_world(s, jnp.float32(b))[0] for b in (0.0, 0.8)]
    for k in range(2):
        np.testing.assert_allclose(np.asarray(out.vel[k]), np.asarray(one[k].vel), atol=1e-4)
        np.testing.assert_allclose(np.asarray(out.angvel[k]), np.asarray(one[k].angvel),
                                   atol=1e-4)
    assert float(jnp.abs(out.vel[0] - out.vel[1]).max()) > 1e-6


@pytest.mark.parametrize("unroll", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_unrolled_sweep_loop_is_the_same_solver(unroll):
    """sweep_unroll only changes how the sweep loop is compiled (7 sweeps leave a
    remainder for either unroll), not the result: a box sliding and spinning on the
    ground (contact and friction rows; a small world that compiles fast)."""
    out = []
    for u in (1, unroll):
        model, s, ctrl = _sliding_box(SolverOptions(nsweeps=7, sweep_unroll=u,
                                                    warmstart=False))
        s1, _ = step(model, s, ctrl)
        out.append(np.concatenate([np.asarray(s1.vel), np.asarray(s1.angvel)], 1))
    np.testing.assert_allclose(out[1], out[0], atol=1e-5)
    assert np.abs(out[0][0] - [1.0, 0.3, 0, 0, 0, 2.0]).max() > 0.05  # friction acted
