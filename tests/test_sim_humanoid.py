"""vondrak18 in the simulator: passive drop, motors, JAX contract (vmap, grad, retrace)."""

import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.models import get_body_model
from physcap_jax.sim.diagnostics import axis_errors, joint_gaps, limit_overshoot
from physcap_jax.sim.model import State, hold_control, joint_angles, passive_control
from physcap_jax.sim.setup import standing_world
from physcap_jax.sim.step import rollout, rollout_batch, step

CHUNK = 120  # steps (1 s) of one compiled rollout, shared by the tests below

# model, state and control are arguments: the drop, the standing body and both arm tests
# run on this one program (one XLA compile of the humanoid rollout instead of four)
_chunk = jax.jit(lambda m, s, c: rollout(m, s, c, CHUNK))


def _rollout(model, s, ctrl, nsteps):
    """`rollout(model, s, ctrl, nsteps)` as nsteps / CHUNK consecutive calls of one
    compiled program: (final state, (states, infos) stacked over all nsteps)."""
    assert nsteps % CHUNK == 0, nsteps
    outs = []
    for _ in range(nsteps // CHUNK):
        s, out = _chunk(model, s, ctrl)
        outs.append(out)
    return s, jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *outs)


@pytest.fixture(scope="session")
def humanoid():
    """vondrak18 standing on the ground, hold motors on every DOF (sim.setup.World)."""
    return standing_world()


@pytest.fixture(scope="session")
def drop(humanoid):
    """5 s passive drop from 0.3 m with a sideways drift and a spin."""
    model, s = humanoid.model, humanoid.state
    s = State(s.xpos.at[:, 2].add(0.3), s.xquat, s.vel.at[:, 1].add(0.3),
              s.angvel.at[:, 0].add(0.5), s.time, s.lam)
    _, (traj, infos) = _rollout(model, s, passive_control(model), 600)
    return traj, infos


def test_passive_drop_joints_hold(humanoid, drop):
    model = humanoid.model
    traj, infos = drop
    assert not bool(infos.nonfinite.any())
    gaps = jax.vmap(lambda x, q: joint_gaps(model, x, q))(traj.xpos, traj.xquat)
    rms = float(jnp.sqrt(jnp.mean(gaps**2)))
    assert rms < 2e-3, rms  # issue target: anchors within 2 mm RMS
    assert float(gaps.max()) < 0.05  # worst gap during impacts (docs/accuracy.md)
    ax = jax.vmap(lambda q: axis_errors(model, q))(traj.xquat)
    hinge_saddle = [j for j, t in enumerate(model.topo.jnt_type) if t != "ball"]
    assert float(jnp.sqrt(jnp.mean(ax[:, hinge_saddle] ** 2))) < np.deg2rad(1.0)
    # it fell and came to rest on the ground, nothing flew away
    assert float(traj.xpos[-1, 0, 2]) < 0.4
    assert float(jnp.max(jnp.abs(traj.vel[-60:]))) < 1.0
    assert float(jnp.max(jnp.abs(traj.xpos[..., :2]))) < 2.0
    assert float(infos.impact_speed.max()) > 1.0  # the landing registers as an impact
    # joint limits (issue target: overshoot < 1 degree). The velocity-level limit rows
    # leave some overshoot at impacts (16 momentum sweeps: 2.3 degrees at worst on this
    # drop, > 1 degree in 5 steps); the position projection at the end of each step
    # (sim.projection) takes out the rest, and reports how much it had to
    over = np.asarray(jax.vmap(lambda q: limit_overshoot(model, q))(traj.xquat))
    assert over.max() < np.deg2rad(1.0), np.rad2deg(over.max())
    corr = np.asarray(infos.limit_correction)
    assert corr.max() > 0.0  # the drop does run into its limits
    assert corr.max() < np.deg2rad(4.0), np.rad2deg(corr.max())  # the rows do most of it
    assert int(np.sum(corr > np.deg2rad(1.0))) <= 12, np.sum(corr > np.deg2rad(1.0))


def test_standing_with_motors_rests_on_ground(humanoid):
    model, s, ctrl = humanoid.model, humanoid.state, humanoid.ctrl  # hold motors, gamma 120
    _, (traj, infos) = _rollout(model, s, ctrl, 240)
    cp = infos.contact_point[-120:]
    pressed = infos.contact_force[-120:] > 0
    # issue target: a resting body penetrates < 2 mm. 75 kg on two light feet: plain PGS
    # left the deepest pressed corner ~6 mm down; with momentum (16 sweeps) 1.1-1.2 mm at
    # contact_erp 0.2 (1.8-2.0 mm at 0.3, depending on float rounding; docs/accuracy.md)
    assert float(jnp.min(jnp.where(pressed, cp[..., 2], 1.0))) > -2.0e-3
    assert bool(infos.supported[-1, 12]) and bool(infos.supported[-1, 16])  # both feet
    assert float(jnp.abs(traj.xpos[-1, 3, 2] - traj.xpos[0, 3, 2])) < 0.02  # head height kept
    total = float(infos.contact_force[-1].sum())
    np.testing.assert_allclose(total, 75.0 * 9.81, rtol=0.05)


def _arm_test(world, gamma):
    """Hold everything; the right shoulder targets 90 degrees of forward flexion."""
    model, s = world.model, world.state
    target = joint_angles(model, s)
    body = get_body_model("vondrak18")
    k = body.dof_names()[6:].index("r_shoulder_y")
    target = target.at[k].set(-np.pi / 2)
    ctrl = hold_control(model, target, alpha=0.2, gamma=120.0)
    # only the shoulder is weak; the rest of the body stays strong
    bound_scale = jnp.ones(model.topo.nang).at[k].set(gamma / 120.0)
    ctrl = eqx.tree_at(lambda c: c.active, ctrl, bound_scale)
    _, (traj, _) = _rollout(model, s, ctrl, 240)
    ang = jax.vmap(lambda x, q: joint_angles(model, State(x, q, x, x, 0.0, s.lam)))(
        traj.xpos, traj.xquat)
    return float(ang[-1, k]), k


def test_motor_holds_arm_against_gravity(humanoid):
    ang, _ = _arm_test(humanoid, gamma=120.0)
    assert abs(ang + np.pi / 2) < np.deg2rad(5.0), np.rad2deg(ang)


def test_weak_motor_cannot_hold_arm(humanoid):
    m = np.asarray(humanoid.model.body_mass)
    arm = m[4] + m[5] + m[6]
    # gravity torque of the horizontal arm about the shoulder exceeds the motor bound
    # gamma (m_thorax + m_upper_arm) / 2 (eq. 3.186) for gamma = 1
    torque_needed = arm * 9.81 * 0.25
    assert 1.0 * 0.5 * (m[2] + m[4]) < torque_needed
    ang, _ = _arm_test(humanoid, gamma=1.0)
    assert ang > -np.pi / 2 + np.deg2rad(30.0), np.rad2deg(ang)


def test_no_retrace_when_only_traced_values_change(humanoid):
    model, s, ctrl = humanoid.model, humanoid.state, humanoid.ctrl
    # a wrapper of its own: jit caches are shared by every jax.jit(step) in the session
    f = jax.jit(lambda m, st, c: step(m, st, c))
    f(model, s, ctrl)
    m2 = eqx.tree_at(lambda m: (m.body_mass, m.cp_friction, m.plane_friction),
                     model, (model.body_mass * 1.1, model.cp_friction * 0.3,
                             model.plane_friction * 0.5))
    c2 = eqx.tree_at(lambda c: (c.target, c.gamma, c.alpha),
                     ctrl, (ctrl.target + 0.1, ctrl.gamma * 2, ctrl.alpha * 0.5))
    f(m2, s, c2)
    f(m2, s.__class__(s.xpos + 0.01, s.xquat, s.vel, s.angvel, s.time, s.lam), c2)
    assert f._cache_size() == 1


def test_batch_of_different_worlds_matches_single_worlds(humanoid):
    """vmapped worlds with different friction and initial heights: the batched (batch-last)
    solver gives the same result as running each world alone."""
    model, s0 = humanoid.model, humanoid.state
    lifts = jnp.array([0.0, 0.05, 0.1, 0.2])
    states = jax.vmap(lambda d: State(s0.xpos.at[:, 2].add(d), s0.xquat, s0.vel, s0.angvel,
                                      s0.time, s0.lam))(lifts)
    fric = jnp.array([1.0, 0.5, 0.2, 0.8])
    models = eqx.tree_at(lambda m: m.plane_friction, model,
                         fric[:, None] * model.plane_friction[None])
    from physcap_jax.sim.step import batch_axes

    axes = batch_axes(model, ("plane_friction",))
    ctrl = passive_control(model)
    final, flags = jax.jit(lambda m, s: rollout_batch(m, s, ctrl, 30, model_axes=axes,
                                                      chunk=2))(models, states)
    assert not bool(flags.any())
    single = jax.jit(lambda m, s: rollout(m, s, ctrl, 30))  # one program for both worlds
    for i in (0, 3):
        mi = eqx.tree_at(lambda m: m.plane_friction, model, models.plane_friction[i])
        si = jax.tree_util.tree_map(lambda a, i=i: a[i], states)
        fi, _ = single(mi, si)
        np.testing.assert_allclose(np.asarray(final.xpos[i]), np.asarray(fi.xpos), atol=2e-4)


GRAD_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    from physcap_jax.sim.model import JointSpec, build_model, initial_state, passive_control
    from physcap_jax.io.scene import Environment, FreeObject
    from physcap_jax.sim.step import rollout
    objs = [FreeObject("capsule", (0.03, 0.4), mass=1.0, pos=(0.25, 0, 0),
                       quat=(np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0)),
            FreeObject("capsule", (0.03, 0.4), mass=0.5, pos=(0.75, 0, 0),
                       quat=(np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0))]
    joints = [JointSpec("ball", 0, -1, (0, 0, 0)), JointSpec("ball", 1, 0, (0.5, 0, 0))]
    model, info = build_model(None, Environment(ground=None), objs, joints=joints,
                              dtype=jnp.float64)
    s0 = initial_state(model, info)
    ctrl = passive_control(model)
    def loss(params):
        w0, m1 = params
        m = model.__class__.__new__(model.__class__)
        import equinox as eqx
        mm = eqx.tree_at(lambda t: t.body_mass, model, model.body_mass.at[1].set(m1))
        s = s0.__class__(s0.xpos, s0.xquat, s0.vel, s0.angvel.at[0].set(w0), s0.time, s0.lam)
        final, _ = rollout(mm, s, ctrl, 60)
        return jnp.sum(final.xpos[1] * jnp.array([1.0, 2.0, 3.0]))
    p = (jnp.array([0.3, -0.5, 0.2]), jnp.array(0.5))
    g = jax.jit(jax.grad(loss))(p)
    eps = 1e-6
    fd_w = [(loss((p[0].at[i].add(eps), p[1])) - loss((p[0].at[i].add(-eps), p[1]))) / (2 * eps)
            for i in range(3)]
    fd_m = (loss((p[0], p[1] + eps)) - loss((p[0], p[1] - eps))) / (2 * eps)
    out = np.concatenate([np.asarray(g[0]), [float(g[1])], np.asarray(fd_w), [float(fd_m)]])
    print(" ".join(repr(float(v)) for v in out))
""")


def test_gradients_of_contact_free_rollout_match_finite_differences():
    """float64 (in a subprocess, x64 is process-wide): jax.grad through 60 steps of a
    3-D double pendulum against central differences."""
    out = subprocess.run([sys.executable, "-c", GRAD_SCRIPT], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    vals = np.array([float(v) for v in out.stdout.split()[-8:]])
    g, fd = vals[:4], vals[4:]
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6)
    assert np.max(np.abs(g)) > 1e-3  # a real dependence, not zero == zero
