"""Position projection onto the joint limits (sim.projection) against reduced-coordinate
forward kinematics: clamping a DOF of q and running FK is the independent oracle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.models import get_body_model
from physcap_jax.sim.diagnostics import joint_gaps, limit_overshoot
from physcap_jax.sim.model import SolverOptions, build_model, joint_angles
from physcap_jax.sim.projection import limit_correction, project_limits

D = np.pi / 180


@pytest.fixture(scope="module")
def setup():
    body = get_body_model("vondrak18")
    model, info = build_model(body)
    names = body.dof_names()
    proj = jax.jit(lambda x, q: project_limits(model, x, q))
    return model, info, names, proj


def test_limit_correction_values():
    lo = jnp.array([-2.0, -2.0, -2.0, -2.0, -jnp.inf, -2.0]) * D
    hi = jnp.array([150.0, 150.0, 150.0, 150.0, jnp.inf, jnp.inf]) * D
    a = jnp.array([10.0, -5.0, 153.0, -179.0, 170.0, -3.0]) * D
    d = np.asarray(limit_correction(a, lo, hi, 0.2)) / D
    # inside; below by 3; above by 3; -179 is 181, 31 past the high limit (capped at
    # 0.2 rad), not 177 below the low one; infinite limits; finite low, infinite high
    np.testing.assert_allclose(d, [0.0, 3.0, -3.0, -0.2 / D, 0.0, 1.0], atol=1e-4)


def _relative(model, xquat):
    from physcap_jax.math.rotations import quat_to_mat

    m = quat_to_mat(xquat)
    t = model.topo
    return jnp.stack([m[p].T @ m[c] for p, c in zip(t.jnt_parent, t.jnt_child)])


@pytest.mark.parametrize("dof,past", [("l_knee_y", 4.0), ("r_hip_y", -6.0),
                                      ("l_shoulder_x", 7.0), ("r_elbow_y", 30.0)])
def test_projection_matches_clamped_fk(setup, dof, past):
    model, info, names, proj = setup
    kin = info.kin
    k = names.index(dof)  # index in q (6 root DOFs first)
    lo, hi = np.asarray(model.dof_limits[k - 6])
    q = np.asarray(kin.stand_pose(jnp.float32), np.float64)
    q[k] = (hi if past > 0 else lo) + past * D
    x, xq = kin.forward(jnp.asarray(q, jnp.float32))
    x2, xq2, corr = proj(x, xq)
    cap = float(model.limit_projection)
    want = np.clip(abs(past) * D, 0, cap)
    assert abs(float(corr) - want) < 1e-5
    q_ref = q.copy()
    q_ref[k] -= np.sign(past) * want
    xr, xqr = kin.forward(jnp.asarray(q_ref, jnp.float32))
    np.testing.assert_allclose(x2, xr, atol=2e-5)
    np.testing.assert_allclose(jnp.abs(jnp.sum(xq2 * xqr, -1)), 1.0, atol=1e-5)
    # within the cap the DOF ends exactly on its limit, other DOFs keep their values
    a0, a2 = joint_angles_of(model, xq), joint_angles_of(model, xq2)
    other = np.arange(len(a0)) != k - 6
    np.testing.assert_allclose(a2[other], a0[other], atol=2e-5)
    if abs(past) * D <= cap:
        assert float(limit_overshoot(model, xq2).max()) < 1e-4
    else:  # capped: 30 degrees past is brought 0.2 rad back this step
        assert abs(float(limit_overshoot(model, xq2).max()) - (abs(past) * D - cap)) < 1e-4


def joint_angles_of(model, xquat):
    from physcap_jax.sim.model import State

    z = jnp.zeros((xquat.shape[0], 3), xquat.dtype)
    return np.asarray(joint_angles(model, State(z, xquat, z, z, jnp.zeros(()),
                                                jnp.zeros((0,)))))


def test_projection_keeps_gaps_and_unviolated_bodies(setup):
    """Anchor gaps and the relative rotations of uncorrected joints are kept; bodies
    outside the corrected subtree keep their state bit for bit; a pose inside its limits
    is returned unchanged."""
    model, info, names, proj = setup
    kin = info.kin
    q = np.asarray(kin.stand_pose(jnp.float32), np.float64)
    x, xq = kin.forward(jnp.asarray(q, jnp.float32))
    rng = np.random.default_rng(0)
    x = x + jnp.asarray(rng.normal(0, 3e-3, x.shape), x.dtype)  # open every joint a bit
    x1, xq1, c1 = proj(x, xq)
    assert float(c1) == 0.0
    assert bool(jnp.all(x1 == x)) and bool(jnp.all(xq1 == xq))
    k = names.index("l_knee_y")
    q[k] = float(model.dof_limits[k - 6, 1]) + 5 * D
    x0, xq0 = kin.forward(jnp.asarray(q, jnp.float32))
    x0 = x0 + jnp.asarray(rng.normal(0, 3e-3, x0.shape), x0.dtype)
    x2, xq2, _ = proj(x0, xq0)
    np.testing.assert_allclose(joint_gaps(model, x2, xq2), joint_gaps(model, x0, xq0),
                               atol=2e-6)
    t = model.topo
    knee = [j for j in range(t.njnt) if t.jnt_dof_start[j] == k - 6 and t.jnt_ndof[j]][0]
    r0, r2 = _relative(model, xq0), _relative(model, xq2)
    keep = np.arange(t.njnt) != knee
    np.testing.assert_allclose(r2[keep], r0[keep], atol=2e-6)
    # the subtree below the knee moved, everything else did not
    below = {t.jnt_child[knee]}
    for j in range(t.njnt):
        if t.jnt_parent[j] in below:
            below.add(t.jnt_child[j])
    for b in range(t.nbody):
        same = bool(jnp.all(x2[b] == x0[b]) and jnp.all(xq2[b] == xq0[b]))
        assert same == (b not in below), b


def test_projection_off_reports_zero(setup):
    model, info, _, _ = setup
    m0, _ = build_model(get_body_model("vondrak18"), options=SolverOptions(limit_projection=0))
    assert not m0.topo.project_limits and model.topo.project_limits


@pytest.mark.parametrize("dof,past", [("l_hip_y", 30.0), ("l_knee_y", 30.0),
                                      ("l_knee_y", 40.0)])
def test_step_brings_a_violating_pose_back_within_the_cap(setup, dof, past):
    """A rest pose with a DOF 30 degrees past its limit, in the air: each step corrects at
    most limit_projection (0.2 rad) by projection (reported in StepInfo), the rest comes
    from the limit row, and within a few steps the DOF is inside its limit. The knee at
    150 + 30 = 180 degrees sits on the wrap of the angle: its row must push it back the
    short way round too (before the circular measure it pushed it the long way)."""
    from physcap_jax.sim.model import initial_state, passive_control
    from physcap_jax.sim.step import step

    model, info, names, _ = setup
    k = names.index(dof)
    q = np.asarray(info.kin.stand_pose(jnp.float32), np.float64)
    q[2] += 0.5
    q[k] = float(model.dof_limits[k - 6, 1]) + past * D
    s = initial_state(model, info, jnp.asarray(q, jnp.float32))
    f = jax.jit(lambda s: step(model, s, passive_control(model)))
    over = [float(limit_overshoot(model, s.xquat)[k - 6])]
    corr = []
    for _ in range(4):
        s, inf = f(s)
        over.append(float(limit_overshoot(model, s.xquat)[k - 6]))
        corr.append(float(inf.limit_correction))
    assert abs(over[0] - past * D) < 1e-4
    assert corr[0] == pytest.approx(0.2, abs=1e-5)  # the cap
    assert over[1] < over[0] - 0.2 + 1e-4  # the rows help on top of the projection
    assert over[-1] < 1 * D and not bool(inf.nonfinite)
    # the whip of the fast correction can push a light distal DOF past its limit for a
    # step (the toe, after the knee); after four steps every DOF is within 1 degree
    assert float(limit_overshoot(model, s.xquat).max()) < 1 * D
