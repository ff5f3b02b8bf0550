"""The two-pass tracking control of thesis 4.2.2.2 / Algorithm 2 (control.tracking):
pass 1 against a numpy least-squares solve with a finite-difference marker Jacobian,
limits and ground correction by their definitions, pass 2 through a simulator step."""

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.control.tracking import (
    TrackingCommand,
    correct_marker_targets,
    default_tracking_params,
    desired_velocities,
    marker_positions,
    pose_from_state,
    stance_targets,
    tracking_control,
    tracking_layout,
    wrap_angle,
)
from physcap_jax.sim.compile import jit
from physcap_jax.sim.model import joint_angles
from physcap_jax.sim.setup import standing_world
from physcap_jax.sim.step import step


@pytest.fixture(scope="module")
def world():
    w = standing_world("vondrak18")
    lay = tracking_layout(w.info.body)
    return w, lay


def _pose(world, seed=0, scale=0.15):
    w, lay = world
    rng = np.random.default_rng(seed)
    q = np.asarray(w.q, np.float64).copy()
    q[6:] += scale * rng.standard_normal(lay.nang)
    lim = np.asarray(w.model.dof_limits)
    q[6:] = np.clip(q[6:], lim[:, 0] + 0.05, lim[:, 1] - 0.05)
    return q


def test_pass_one_joint_targets_only(world):
    w, lay = world
    p = default_tracking_params(marker_weight=0.0)
    q = _pose(world, 0)
    q_d = _pose(world, 1)
    qdot = np.zeros_like(q)
    u = np.asarray(desired_velocities(lay, p, w.model, jnp.asarray(q, jnp.float32),
                                      jnp.asarray(qdot, jnp.float32),
                                      jnp.asarray(q_d, jnp.float32)))
    dt = float(w.model.dt)
    ref = -0.2 / dt * (q[6:] - q_d[6:])  # eq. (4.7), alpha_dof = 0.2
    lim = np.asarray(w.model.dof_limits)
    ref = np.clip(ref, np.minimum((lim[:, 0] - q[6:]) / dt, 0), np.maximum(
        (lim[:, 1] - q[6:]) / dt, 0))
    np.testing.assert_allclose(u, ref, rtol=1e-4, atol=1e-3)


def test_pass_one_least_squares_with_markers(world):
    """(I + w J^T J) u = v + w J^T v_m, J from finite differences of the toe markers."""
    w, lay = world
    wm = 2.0
    p = default_tracking_params(marker_weight=wm)
    q = _pose(world, 2, 0.05)
    q_d = _pose(world, 3, 0.05)
    q_d[2] -= 0.05  # push the desired toes into the ground: the target gets corrected
    dt = float(w.model.dt)
    f = lambda x: np.asarray(marker_positions(lay, jnp.asarray(x, jnp.float32)), np.float64)
    z = f(q)
    J = np.zeros((6, lay.nang))
    eps = 1e-3
    for k in range(lay.nang):
        a, b = q.copy(), q.copy()
        a[6 + k] += eps
        b[6 + k] -= eps
        J[:, k] = ((f(a) - f(b)) / (2 * eps)).reshape(-1)
    z_d = f(q_d)
    z_d[:, 2] = np.maximum(z_d[:, 2], 0.0)  # flat ground z = 0
    v = -0.2 / dt * (q[6:] - q_d[6:])
    vm = (-0.5 / dt * (z - z_d)).reshape(-1)
    ref = np.linalg.solve(np.eye(lay.nang) + wm * J.T @ J, v + wm * J.T @ vm)
    lim = np.asarray(w.model.dof_limits)
    ref = np.clip(ref, np.minimum((lim[:, 0] - q[6:]) / dt, 0), np.maximum(
        (lim[:, 1] - q[6:]) / dt, 0))
    u = np.asarray(desired_velocities(lay, p, w.model, jnp.asarray(q, jnp.float32),
                                      jnp.zeros(len(q), jnp.float32),
                                      jnp.asarray(q_d, jnp.float32)))
    # finite differences in float32 FK: a few per cent
    assert np.linalg.norm(u - ref) < 0.03 * np.linalg.norm(ref) + 1e-2
    # without the marker term the answer differs (the marker rows are really there)
    u0 = np.asarray(desired_velocities(lay, default_tracking_params(marker_weight=0.0),
                                       w.model, jnp.asarray(q, jnp.float32),
                                       jnp.zeros(len(q), jnp.float32),
                                       jnp.asarray(q_d, jnp.float32)))
    assert np.linalg.norm(u0 - ref) > 0.1 * np.linalg.norm(ref)


def test_woodbury_pass_one_equals_the_lu_solve(world):
    """TrackingLayout.solve = "woodbury" (the split tracker's) gives the desired rates of
    the default LU solve, with markers weighted in (w = 2) and pushed into the ground."""
    import dataclasses

    w, lay = world
    p = default_tracking_params(marker_weight=2.0)
    q = _pose(world, 2, 0.05)
    q_d = _pose(world, 3, 0.05)
    q_d[2] -= 0.05
    args = (p, w.model, jnp.asarray(q, jnp.float32), jnp.asarray(0.1 * q, jnp.float32),
            jnp.asarray(q_d, jnp.float32))
    lu = np.asarray(desired_velocities(lay, *args))
    wb = np.asarray(desired_velocities(dataclasses.replace(lay, solve="woodbury"), *args))
    np.testing.assert_allclose(wb, lu, rtol=1e-4, atol=1e-4 * np.abs(lu).max())
    assert np.abs(lu).max() > 1.0


def test_limits_bound_the_desired_velocity(world):
    w, lay = world
    p = default_tracking_params(marker_weight=0.0)
    lim = np.asarray(w.model.dof_limits)
    q = _pose(world, 4)
    q[6:] = lim[:, 1] - 1e-3  # at the upper limits
    q_d = q.copy()
    q_d[6:] = lim[:, 1] + 0.5  # far beyond them
    u = np.asarray(desired_velocities(lay, p, w.model, jnp.asarray(q, jnp.float32),
                                      jnp.zeros(len(q), jnp.float32),
                                      jnp.asarray(q_d, jnp.float32)))
    dt = float(w.model.dt)
    # the limit row allows exactly reaching the limit in one step
    assert np.all(q[6:] + dt * u <= lim[:, 1] + 1e-4)
    assert np.all(u >= 0)


def test_ground_correction(world):
    w, _ = world
    z = jnp.asarray([[0.1, 0.2, -0.03], [0.0, 0.0, 0.05]], jnp.float32)
    out = np.asarray(correct_marker_targets(w.model, z))
    np.testing.assert_allclose(out, [[0.1, 0.2, 0.0], [0.0, 0.0, 0.05]], atol=1e-7)


@pytest.fixture(scope="module")
def stepper(world):
    w, lay = world

    def one(state, cmd):
        ctrl = tracking_control(lay, w.model, state, cmd)
        s2, _ = step(w.model, state, ctrl)
        return s2, ctrl

    return jit(one)


def test_pass_two_motors_track_the_desired_rates(world, stepper):
    """A free-falling body (no ground contact): after one step the joint angles moved by
    about dt u; the passive policy leaves the motors off."""
    w, lay = world
    from physcap_jax.sim.model import initial_state

    q = _pose(world, 5, 0.1)
    q[2] += 1.0  # in the air: only the motors act on the joint angles
    state = initial_state(w.model, w.info, jnp.asarray(q, jnp.float32))
    q_d = _pose(world, 6, 0.1)
    q_d[2] += 1.0
    # strong motors (bounds far away): the rows' velocity targets are met up to the PGS
    # residual of 16 sweeps over the free-floating chain
    p = default_tracking_params(gamma=1e4, softness=1e-6)
    cmd = TrackingCommand(jnp.asarray(q_d, jnp.float32), jnp.asarray(1.0), p)
    s2, _ = stepper(state, cmd)
    qq, qd = pose_from_state(lay, state)
    u = np.asarray(desired_velocities(lay, p, w.model, qq, qd, cmd.q_d))
    dt_u = float(w.model.dt) * u
    moved = np.asarray(wrap_angle(joint_angles(w.model, s2) - joint_angles(w.model, state)))
    assert np.linalg.norm(moved - dt_u) < 0.25 * np.linalg.norm(dt_u)
    assert np.corrcoef(moved, dt_u)[0, 1] > 0.97
    # the thesis' bounded motors (gamma 120 N m/kg) saturate on this large request but
    # still move every joint the requested way
    cmdb = TrackingCommand(cmd.q_d, jnp.asarray(1.0), default_tracking_params())
    s2b, _ = stepper(state, cmdb)
    movedb = np.asarray(wrap_angle(joint_angles(w.model, s2b) - joint_angles(w.model, state)))
    assert np.corrcoef(movedb, dt_u)[0, 1] > 0.8
    # passive: motor bounds zero, the angles barely move (gravity only, free fall)
    cmdp = TrackingCommand(cmd.q_d, jnp.asarray(0.0), p)
    s3, ctrlp = stepper(state, cmdp)
    assert float(jnp.max(jnp.abs(ctrlp.active))) == 0.0
    movedp = np.asarray(wrap_angle(joint_angles(w.model, s3) - joint_angles(w.model, state)))
    assert np.abs(movedp).max() < 0.1 * np.abs(moved).max()


def test_chain_markers_match_full_kinematics_and_states(world):
    """The markers of the leg-chain forward kinematics equal those of the whole body's
    forward kinematics and of the simulator state built from the pose."""
    w, lay = world
    from physcap_jax.sim.model import initial_state

    q = jnp.asarray(_pose(world, 7, 0.3), jnp.float32)
    pos, mats = lay.kin.forward_mats(q)
    part = np.asarray(lay.marker_part)
    full = pos[part] + jnp.einsum("mij,mj->mi", mats[part],
                                  jnp.asarray(np.asarray(lay.marker_local), jnp.float32))
    np.testing.assert_allclose(np.asarray(marker_positions(lay, q)), np.asarray(full),
                               atol=1e-6)
    state = initial_state(w.model, w.info, q)
    from physcap_jax.math.rotations import quat_to_mat

    st = state.xpos[part] + jnp.einsum("mij,mj->mi", quat_to_mat(state.xquat[part]),
                                       jnp.asarray(np.asarray(lay.marker_local), jnp.float32))
    np.testing.assert_allclose(np.asarray(st), np.asarray(full), atol=1e-5)


def test_stance_targets_turn_the_pelvis_through_the_stance_hips(world):
    """With both feet on the ground and a desired pelvis pitch 0.1 rad off, gain 1 sets
    the hip targets to the angles whose forward kinematics, from the desired root
    orientation, keeps both thighs where they are; gain 0, or the body in the air, leaves
    q_d alone; the other DOFs never change."""
    w, lay = world
    from physcap_jax.math.rotations import quat_to_mat
    from physcap_jax.sim.model import initial_state

    q = np.asarray(w.q, np.float64).copy()
    q[4:6] = 0.0  # upright: a pure pitch change is a rotation the saddle hips can undo
    state = initial_state(w.model, w.info, jnp.asarray(q, jnp.float32))
    q_d = q.copy()
    q_d[4] += 0.1
    q_d = jnp.asarray(q_d, jnp.float32)
    off = np.asarray(stance_targets(lay, default_tracking_params(), w.model, state, q_d))
    np.testing.assert_array_equal(off, np.asarray(q_d))
    p = default_tracking_params(stance_balance=1.0)
    out = np.asarray(stance_targets(lay, p, w.model, state, q_d))
    hips = np.concatenate([np.asarray(d) + 6 for d in lay.hip_dofs])
    rest = np.setdiff1d(np.arange(lay.ndof), hips)
    np.testing.assert_array_equal(out[rest], np.asarray(q_d)[rest])
    assert np.abs(out[hips] - np.asarray(q_d)[hips]).max() > 0.05
    _, mats = lay.kin.forward_mats(jnp.asarray(out, jnp.float32))
    for h in lay.hip_part:
        np.testing.assert_allclose(np.asarray(mats[h]), np.asarray(quat_to_mat(state.xquat[h])),
                                   atol=2e-5)
    q_air = q.copy()
    q_air[2] += 0.5
    air = initial_state(w.model, w.info, jnp.asarray(q_air, jnp.float32))
    q_d_air = q_d.at[2].add(0.5)
    np.testing.assert_array_equal(np.asarray(stance_targets(lay, p, w.model, air, q_d_air)),
                                  np.asarray(q_d_air))


@pytest.mark.parametrize("n", [1, 3, 6])
def test_spd_solve_matches_numpy_on_a_batch(n):
    """`spd_solve` (the unrolled Cholesky of pass 1's 6 x 6 Woodbury system) against
    numpy's LU solve, vmapped over 50 random positive definite systems of the form
    I + w J J^T, w up to 100."""
    import jax

    from physcap_jax.control.tracking import spd_solve

    rng = np.random.default_rng(n)
    j = rng.normal(size=(50, n, 37))
    w = rng.uniform(0.0, 100.0, size=(50, 1, 1))
    a = np.eye(n) + w * j @ np.swapaxes(j, 1, 2)
    b = rng.normal(size=(50, n)) * 10
    ref = np.linalg.solve(a, b[..., None])[..., 0]
    got = np.asarray(jax.jit(jax.vmap(spd_solve))(jnp.asarray(a, jnp.float32),
                                                  jnp.asarray(b, jnp.float32)))
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=2e-4 * np.abs(ref).max())
