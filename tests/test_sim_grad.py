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
