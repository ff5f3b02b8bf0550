"""The simulator against analytic physics (thesis ch. 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.io.scene import Environment, FreeObject, Ground
from physcap_jax.sim.model import (
    JointSpec,
    build_model,
    initial_state,
    passive_control,
)
from physcap_jax.sim.step import check_finite, rollout, step

G = 9.81
DT = 1.0 / 120.0


def run(model, state, n, ctrl=None):
    ctrl = passive_control(model) if ctrl is None else ctrl
    return jax.jit(lambda s: rollout(model, s, ctrl, n))(state)


def test_free_fall_matches_analytic():
    obj = FreeObject("sphere", (0.1,), mass=2.0, pos=(0, 0, 10.0), vel=(1.0, 0, 2.0),
                     angvel=(0, 0, 3.0))
    model, info = build_model(None, Environment(ground=None), [obj])
    n = 120
    _, (traj, infos) = run(model, initial_state(model, info), n)
    t = DT * np.arange(1, n + 1)
    z = np.asarray(traj.xpos[:, 0, 2])
    # semi-implicit Euler has the closed form z_n = z0 + v0 t_n - g dt^2 n (n + 1) / 2
    k = np.arange(1, n + 1)
    np.testing.assert_allclose(z, 10.0 + 2.0 * t - G * DT**2 * k * (k + 1) / 2, atol=2e-4)
    # and converges to the continuous solution at O(dt)
    assert np.max(np.abs(z - (10.0 + 2.0 * t - 0.5 * G * t**2))) < 0.6 * G * DT * t[-1]
    np.testing.assert_allclose(np.asarray(traj.xpos[:, 0, 0]), 1.0 * t, atol=1e-4)
    np.testing.assert_allclose(np.asarray(traj.angvel[:, 0, 2]), 3.0, rtol=1e-5)
    assert not bool(infos.supported.any())


def _rod_pendulum(theta0, length=1.0, radius=0.02, axis=(0, 1, 0)):
    """A capsule hanging from a world hinge at the origin, tilted by theta0 about y."""
    c, s = np.cos(theta0), np.sin(theta0)
    centre = (0.5 * length * s, 0.0, -0.5 * length * c)
    quat = (np.cos(theta0 / 2), 0.0, np.sin(theta0 / 2), 0.0)
    obj = FreeObject("capsule", (radius, length), mass=1.0, pos=centre, quat=quat)
    joint = JointSpec("hinge", 0, -1, (0.0, 0.0, 0.0), axis=axis)
    return build_model(None, Environment(ground=None), [obj], joints=[joint])


def _angle_about_y(xpos):
    return np.arctan2(np.asarray(xpos[:, 0, 0]), -np.asarray(xpos[:, 0, 2]))


def test_small_angle_pendulum_period():
    model, info = _rod_pendulum(0.05)
    n = 1200
    _, (traj, _) = run(model, initial_state(model, info), n)
    ang = _angle_about_y(traj.xpos)
    t = DT * np.arange(1, n + 1)
    # upward zero crossings, linearly interpolated
    idx = np.where((ang[:-1] < 0) & (ang[1:] >= 0))[0]
    tc = t[idx] - ang[idx] * DT / (ang[idx + 1] - ang[idx])
    period = np.mean(np.diff(tc))
    i_pivot = float(model.body_inertia[0, 1]) + float(model.body_mass[0]) * 0.5**2
    expected = 2 * np.pi * np.sqrt(i_pivot / (float(model.body_mass[0]) * G * 0.5))
    assert len(tc) >= 5
    assert abs(period / expected - 1) < 0.005, (period, expected)
    # the amplitude is kept (no numerical damping beyond 2%)
    assert abs(np.max(np.abs(ang[-240:])) / 0.05 - 1) < 0.02


def _chain_energy(model, traj):
    m = np.asarray(model.body_mass)
    inertia = np.asarray(model.body_inertia)
    from physcap_jax.math.rotations import quat_to_mat

    mats = np.asarray(quat_to_mat(traj.xquat))
    w_body = np.einsum("tbji,tbj->tbi", mats, np.asarray(traj.angvel))
    kin = 0.5 * np.sum(m * np.sum(np.asarray(traj.vel) ** 2, -1), -1) + 0.5 * np.sum(
        inertia * w_body**2, axis=(-1, -2))
    pot = np.sum(m * G * np.asarray(traj.xpos[..., 2]), -1)
    return kin + pot


def test_passive_pendulum_energy_drift():
    """A frictionless rod pendulum released at 60 degrees: energy drift < 1% in 10 s."""
    model, info = _rod_pendulum(np.pi / 3)
    _, (traj, _) = run(model, initial_state(model, info), 1200)
    e = _chain_energy(model, traj)
    swing = float(model.body_mass[0]) * G * 0.5 * (1 - np.cos(np.pi / 3))
    # drift = secular change: mean energy of the last second against the first; the
    # bounded O(dt) oscillation of symplectic Euler's energy is reported separately
    drift = abs(e[-120:].mean() - e[:120].mean()) / swing
    assert drift < 0.01, drift
    assert np.max(np.abs(e - e[0])) / swing < 0.03
    ang = _angle_about_y(traj.xpos)
    assert ang.min() < -1.0 and ang.max() > 1.0  # it swings both ways


def _box_on_incline(theta, mu, n):
    normal = (-np.sin(theta), 0.0, np.cos(theta))
    half = 0.1
    quat = (np.cos(theta / 2), 0.0, -np.sin(theta / 2), 0.0)  # tilt the box with the slope
    pos = np.array(normal) * (half + 1e-4)
    obj = FreeObject("box", (0.2, 0.2, 0.2), mass=1.0, pos=tuple(pos), quat=quat, friction=mu)
    env = Environment(ground=Ground(normal=normal, offset=0.0, friction=mu))
    model, info = build_model(None, env, [obj])
    _, (traj, infos) = run(model, initial_state(model, info), n)
    down = np.array([np.cos(theta), 0.0, np.sin(theta)])  # up-slope unit vector
    s = np.asarray(traj.xpos[:, 0]) @ down
    return s, traj, infos


@pytest.mark.parametrize("theta,mu", [(np.deg2rad(20), 0.5), (np.deg2rad(30), 0.8)])
def test_box_sticks_on_incline(theta, mu):
    assert np.tan(theta) < mu
    s, traj, infos = _box_on_incline(theta, mu, 240)
    assert abs(s[-1] - s[0]) < 2e-3
    assert bool(infos.supported[-1, 0])


@pytest.mark.parametrize("theta,mu", [(np.deg2rad(35), 0.5), (np.deg2rad(30), 0.3)])
def test_box_slides_on_incline(theta, mu):
    assert np.tan(theta) > mu
    n = 180
    s, traj, _ = _box_on_incline(theta, mu, n)
    t = DT * np.arange(1, n + 1)
    sel = t > 0.3  # after the settling of the first contact
    a_fit = 2 * np.polyfit(t[sel], s[sel], 2)[0]
    a_true = -G * (np.sin(theta) - mu * np.cos(theta))
    assert abs(a_fit / a_true - 1) < 0.02, (a_fit, a_true)
    # slides straight down the slope, without tipping
    assert np.max(np.abs(np.asarray(traj.xpos[:, 0, 1]))) < 1e-3
    assert np.max(np.abs(np.asarray(traj.angvel[sel, 0]))) < 0.05


def test_resting_box_penetrates_less_than_2mm():
    obj = FreeObject("box", (0.4, 0.3, 0.2), mass=20.0, pos=(0, 0, 0.11))
    model, info = build_model(None, None, [obj])
    _, (traj, infos) = run(model, initial_state(model, info), 360)
    bottom = np.asarray(traj.xpos[:, 0, 2]) - 0.1
    assert bottom[120:].min() > -2e-3
    assert bottom[-1] < 1e-3  # it did land
    # it carries its weight: total normal force = m g
    np.testing.assert_allclose(float(infos.contact_force[-1].sum()), 20.0 * G, rtol=0.02)


def test_restitution_bounce_height():
    obj = FreeObject("sphere", (0.1,), mass=1.0, pos=(0, 0, 1.1), restitution=0.5)
    env = Environment(ground=Ground(restitution=0.5))
    model, info = build_model(None, env, [obj])
    _, (traj, infos) = run(model, initial_state(model, info), 240)
    z = np.asarray(traj.xpos[:, 0, 2])
    first = int(np.argmax(np.asarray(infos.supported[:, 0])))
    apex = z[first:].max() - 0.1
    v_impact = np.sqrt(2 * G * 1.0)
    # e^2 h, up to the discretisation of the impact instant: the bounce starts from where
    # the step would reach the ground, at most v dt above it
    assert abs(apex - 0.25 * 1.0) < v_impact * DT
    assert abs(float(infos.impact_speed.max()) - v_impact) < G * DT + 0.05


def test_nonfinite_state_is_reported():
    obj = FreeObject("sphere", (0.1,), mass=1.0, pos=(0, 0, 1.0))
    model, info = build_model(None, None, [obj])
    s = initial_state(model, info)
    s = type(s)(s.xpos, s.xquat, s.vel.at[0, 0].set(jnp.nan), s.angvel, s.time, s.lam)
    _, info1 = jax.jit(step)(model, s, passive_control(model))
    assert bool(info1.nonfinite)
    flags = np.zeros((3, 10), bool)
    flags[2, 7] = True
    flags[1, 8] = True
    with pytest.raises(FloatingPointError, match="world 2 at step 7"):
        check_finite(flags)


def test_bad_model_inputs():
    with pytest.raises(ValueError, match="dt"):
        build_model(None, None, [FreeObject("sphere", (0.1,))], dt=0.0)
    with pytest.raises(ValueError, match="mass"):
        build_model(None, None, [FreeObject("sphere", (0.1,), mass=-1.0)])
    model, info = build_model(None, None, [FreeObject("sphere", (0.1,), pos=(0, 0, np.nan))])
    with pytest.raises(ValueError, match="not finite"):
        initial_state(model, info)
