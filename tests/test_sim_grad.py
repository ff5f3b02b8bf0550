"""Gradients through rollouts with ground contact (the JAX contract of the physics core):
jax.grad of a standing humanoid's pose after N steps with respect to its motor targets,
against central differences of the same float32 simulation.

The simulation is not smooth everywhere (contacts switch, 16 sweeps do not converge), so
differences are only a reference where two step sizes agree; the comparison is made on
those DOFs. Before the friction direction and the warm start were detached from AD
(sim.rows._friction_direction, SolverOptions.warmstart_grad) the 40-step gradients were
1e3-1e5 times too large, with random signs.
"""

import jax
import numpy as np
import pytest

from physcap_jax.sim.compile import jit
from physcap_jax.sim.model import SolverOptions, hold_control, joint_angles
from physcap_jax.sim.setup import standing_world
from physcap_jax.sim.step import rollout


def _head(xpos):
    """The loss: head forward + head height (xpos (..., nb, 3) -> (...))."""
    return xpos[..., 3, 0] + xpos[..., 3, 2]


def _standing(nsteps, **options):
    """(model, s0, tgt0, loss): vondrak18 standing on both feet with hold motors;
    loss(targets) = `_head` after nsteps with those motor targets."""
    world = standing_world(options=SolverOptions(**options))
    model, s0 = world.model, world.state

    def loss(tgt):
        final, _ = rollout(model, s0, hold_control(model, tgt), nsteps)
        return _head(final.xpos)

    return model, s0, joint_angles(model, s0), loss


def _grad_and_differences(nsteps, **options):
    _, _, tgt0, loss = _standing(nsteps, **options)
    g = np.asarray(jit(jax.grad(loss))(tgt0))
    eye = np.eye(tgt0.shape[0], dtype=np.float32)
    many = jit(jax.vmap(loss))
    fd = {e: (np.asarray(many(tgt0 + e * eye)) - np.asarray(many(tgt0 - e * eye))) / (2 * e)
          for e in (1e-2, 3e-3)}
    smooth = np.abs(fd[1e-2] - fd[3e-3]) < 0.2 * np.abs(fd[1e-2]) + 0.05
    rel = np.abs(g - fd[1e-2]) / (np.abs(fd[1e-2]) + 0.05)
    return g, fd[1e-2], smooth, rel


@pytest.fixture(scope="module")
def detached_40():
    return _grad_and_differences(40)


def test_contact_rollout_gradient_is_finite_and_bounded(detached_40):
    g, fd, smooth, _ = detached_40
    assert np.all(np.isfinite(g))
    # measured max |g| 0.78 (differences: 1.4); without the detachments 5.5e3
    assert np.abs(g).max() < 5.0, np.abs(g).max()
    assert smooth.sum() >= 25, smooth.sum()  # measured 35 of 37 DOFs


def test_contact_rollout_gradient_matches_differences(detached_40):
    """40 steps (1/3 s) standing on both feet: measured median relative error 0.11, worst
    0.52, over the DOFs where the differences are smooth; signs all right."""
    g, fd, smooth, rel = detached_40
    assert np.median(rel[smooth]) < 0.3, np.median(rel[smooth])
    assert rel[smooth].max() < 1.0, rel[smooth].max()
    big = smooth & (np.abs(fd) > 0.2)
    assert big.sum() >= 5 and np.all(np.sign(g[big]) == np.sign(fd[big])), (g[big], fd[big])


@pytest.mark.slow  # a second compile of the gradient (45 s)
def test_exact_warmstart_gradient_over_a_few_steps():
    """warmstart_grad=True differentiates the computed solve exactly: over 10 steps it
    equals the differences (measured median relative error 0.008)."""
    g, fd, smooth, rel = _grad_and_differences(10, warmstart_grad=True)
    assert np.all(np.isfinite(g)) and smooth.sum() >= 30
    assert np.median(rel[smooth]) < 0.05, np.median(rel[smooth])
    big = smooth & (np.abs(fd) > 0.05)
    assert big.sum() >= 5 and np.all(np.sign(g[big]) == np.sign(fd[big]))


@pytest.mark.slow  # two gradient compiles (~90 s)
def test_gradient_through_the_batch_last_solver():
    """jax.grad through rollout_batch (chunks of 16 worlds, batch-last solver) is finite,
    bounded, and agrees with the per-world gradients (vmap of grad of rollout) to rounding
    in the median. Measured: median relative difference 0.003; the largest batch-last
    gradient 0.36, while one per-world entry blew up to 7.7 (docs/design.md, "Gradients
    through rollouts")."""
    import jax.numpy as jnp

    from physcap_jax.sim.step import rollout_batch

    nb, nsteps = 16, 20
    model, s0, tgt0, one_loss = _standing(nsteps)
    rng = np.random.default_rng(0)
    tg = jnp.asarray(tgt0[None] + 0.05 * rng.standard_normal((nb, tgt0.shape[0])),
                     tgt0.dtype)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nb,) + x.shape), s0)

    def batch_loss(tg):
        ctrl = jax.vmap(lambda t: hold_control(model, t))(tg)
        final, _ = rollout_batch(model, states, ctrl, nsteps, ctrl_axes=0, chunk=16,
                                 devices=None)
        return jnp.sum(_head(final.xpos))

    gb = np.asarray(jit(jax.grad(batch_loss))(tg))
    g1 = np.asarray(jit(jax.vmap(jax.grad(one_loss)))(tg))
    assert np.all(np.isfinite(gb)) and np.abs(gb).max() < 5.0, np.abs(gb).max()
    rel = np.abs(gb - g1) / (np.abs(g1) + 0.05)
    assert np.median(rel) < 0.02, np.median(rel)


def _solve_inputs(batch=None, **options):
    """The inputs of `solver._sweeps` for the standing world's first step: (topo, plan,
    cols, v_ext, omega, momentum); `batch`: that many copies of the world, batch-last
    with the motor targets perturbed (the layout `step_batch` solves in)."""
    import jax.numpy as jnp

    from physcap_jax.sim import solver
    from physcap_jax.sim import step as sim_step

    model, s0, tgt0, _ = _standing(1, **options)
    if batch is None:
        states, ctrls = s0, hold_control(model, tgt0)
        pre_solve = sim_step._pre_solve
        last = lambda x: x
    else:
        tg = tgt0[None] + 0.05 * jnp.asarray(
            np.random.default_rng(1).standard_normal((batch, tgt0.shape[0])), tgt0.dtype)
        states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape),
                                        s0)
        ctrls = jax.vmap(lambda t: hold_control(model, t))(tg)
        pre_solve = jax.vmap(sim_step._pre_solve, in_axes=(None, 0, 0))
        last = lambda x: jnp.moveaxis(x, 0, -1)
    plans = []  # the colour plan (static), set while the arrays are traced

    def arrays(model, states, ctrls):
        v, iinv, rows, lam0, _, (minv, omega, beta) = pre_solve(model, states, ctrls)
        v, iinv, lam0, minv = last(v), last(iinv), last(lam0), last(minv)
        rows = jax.tree_util.tree_map(last, rows)
        plans.append(solver._plan(model.topo, v.shape[0]))
        v_ext, minv_ext, iinv_ext = solver._with_world(v, minv, iinv)
        jac, scal = solver._row_arrays(rows, lam0)
        cols, v_ext = solver._set_up_colours(plans[-1], jac, scal, minv_ext, iinv_ext, v_ext)
        dtype = v.dtype
        return cols, v_ext, jnp.asarray(omega, dtype), jnp.asarray(beta, dtype)

    # one compile of the set-up (run op by op it took ~35 s for three worlds)
    cols, v_ext, omega, beta = jit(arrays)(model, states, ctrls)
    return model.topo, plans[-1], cols, v_ext, omega, beta


@pytest.mark.parametrize("batch,options", [
    (3, {"split_impulse": True}),  # batch-last with the pseudo rows: the widest case
    pytest.param(None, {}, marks=pytest.mark.slow), pytest.param(3, {}, marks=pytest.mark.slow),
    pytest.param(None, {"split_impulse": True}, marks=pytest.mark.slow)])
def test_compact_sweeps_equal_the_unrolled_sweeps(batch, options):
    """The loops that derivatives go through (`_sweeps_compact`: a scan over all columns
    per sweep) compute the sweeps of the forward program (`_sweeps`, unrolled columns)
    to float32 round-off: one world, three worlds batch-last, and with the split-impulse
    pseudo rows. Measured: largest difference 1.7e-6 on velocities of order 1."""
    from physcap_jax.sim import solver

    topo, plan, cols, v_ext, omega, beta = _solve_inputs(batch, **options)
    run = lambda f: jit(lambda c, v: f(topo, plan, c, v, omega, beta))(cols, v_ext)
    ref, got = run(solver._sweeps), run(solver._sweeps_compact)
    ref_l, got_l = jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)
    assert len(ref_l) == len(got_l)
    for a, b in zip(ref_l, got_l):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * (np.abs(a).max() + 1e-3))
    if options.get("split_impulse"):  # the pseudo velocities are exercised
        assert np.abs(np.asarray(ref[1])).max() > 0


@pytest.mark.slow  # forward-mode AD through the unrolled sweeps (a long compile)
def test_sweep_derivative_equals_the_unrolled_derivative():
    """The derivative rule of the sweeps (`_sweeps_jvp`, through the compact loops) equals
    automatic differentiation of the unrolled forward program (`_sweeps.fun`), along a
    random direction of all inputs (Jacobians, fields, velocities, omega, momentum)."""
    from physcap_jax.sim import solver

    topo, plan, cols, v_ext, omega, beta = _solve_inputs()
    primals = (cols, v_ext, omega, beta)
    leaves, tree = jax.tree_util.tree_flatten(primals)
    rng = np.random.default_rng(2)
    tangents = jax.tree_util.tree_unflatten(tree, [
        (0.01 * rng.standard_normal(np.shape(x)) * (np.abs(np.asarray(x)).max() + 1e-3)
         ).astype(np.float32) for x in leaves])

    def jvp(f):
        g = lambda p, t: jax.jvp(lambda *a: f(topo, plan, *a), p, t)
        return jit(g)(primals, tangents)

    (_, t_ref), (_, t_got) = jvp(solver._sweeps.fun), jvp(solver._sweeps)
    for a, b in zip(jax.tree_util.tree_leaves(t_ref), jax.tree_util.tree_leaves(t_got)):
        a, b = np.asarray(a), np.asarray(b)
        assert np.all(np.isfinite(b))
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-3 * (np.abs(a).max() + 1e-6))
