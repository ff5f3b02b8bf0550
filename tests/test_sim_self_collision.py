"""Optional self-collision (SolverOptions.self_collision): capsules of non-adjacent parts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.models import get_body_model
from physcap_jax.math.rotations import quat_to_mat
from physcap_jax.sim.model import (
    SolverOptions,
    build_model,
    hold_control,
    initial_state,
    joint_angles,
)
from physcap_jax.sim.rows import closest_segment_points
from physcap_jax.sim.step import rollout


def test_closest_segment_points_match_brute_force():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(200, 4, 3))
    p[:20, 3] = p[:20, 2] + 1e-3 * (p[:20, 1] - p[:20, 0])  # near-parallel segments
    c1, c2 = closest_segment_points(*(jnp.asarray(p[:, k]) for k in range(4)))
    got = np.linalg.norm(np.asarray(c1 - c2), axis=-1)
    s = np.linspace(0, 1, 801)
    for i in range(200):
        a = p[i, 0] + s[:, None] * (p[i, 1] - p[i, 0])
        b = p[i, 2] + s[:, None] * (p[i, 3] - p[i, 2])
        # >= the true minimum (min of squares, then one root: the same value, half the time)
        brute = np.sqrt(np.min(np.sum((a[:, None] - b[None]) ** 2, -1)))
        step = (np.linalg.norm(p[i, 1] - p[i, 0]) + np.linalg.norm(p[i, 3] - p[i, 2])) / 800
        assert brute - step <= got[i] <= brute + 1e-5
    # the points lie on their segments
    for c, (a0, a1) in ((np.asarray(c1), (p[:, 0], p[:, 1])), (np.asarray(c2), (p[:, 2], p[:, 3]))):
        d = a1 - a0
        t = np.sum((c - a0) * d, -1) / np.sum(d * d, -1)
        assert np.all((t > -1e-4) & (t < 1 + 1e-4))
        np.testing.assert_allclose(a0 + t[:, None] * d, c, atol=1e-4)


def _thigh_gap(body, xpos, xquat):
    """Surface distance of the two thigh capsules."""
    segs = []
    for name in ("l_thigh", "r_thigh"):
        b = body.part_index(name)
        g = body.parts[b].geoms[0]
        rot = quat_to_mat(xquat[b])
        ax = rot @ quat_to_mat(jnp.asarray(g.quat))[:, 2] * g.size[1]
        c = xpos[b] + rot @ jnp.asarray(g.pos)
        segs.append((c + ax, c - ax, g.size[0]))
    ca, cb = closest_segment_points(segs[0][0], segs[0][1], segs[1][0], segs[1][1])
    return jnp.linalg.norm(ca - cb) - segs[0][2] - segs[1][2]


@pytest.mark.parametrize("self_collision", [False, True])
def test_motors_crossing_the_thighs(self_collision):
    """Weightless body, hip motors drive both thighs towards each other to their adduction
    limits (which cross them): without self-collision they pass through each other, with
    it they stop at contact."""
    body = get_body_model("vondrak18")
    model, info = build_model(body, environment=None, gravity=(0.0, 0.0, 0.0),
                              options=SolverOptions(self_collision=self_collision))
    pair = tuple(sorted((body.part_index("l_thigh"), body.part_index("r_thigh"))))
    assert (pair in model.topo.self_pairs) == self_collision
    s0 = initial_state(model, info)
    target = joint_angles(model, s0)
    names = body.dof_names()[6:]
    lim = np.asarray(model.dof_limits)
    for k, n in enumerate(names):
        if n == "l_hip_x":
            target = target.at[k].set(lim[k, 0])  # left thigh towards -y
        if n == "r_hip_x":
            target = target.at[k].set(lim[k, 1])  # right thigh towards +y
    ctrl = hold_control(model, target, alpha=0.2, gamma=120.0)
    _, (traj, infos) = jax.jit(lambda s: rollout(model, s, ctrl, 120))(s0)
    assert not bool(infos.nonfinite.any())
    gap = np.asarray(jax.vmap(lambda x, q: _thigh_gap(body, x, q))(traj.xpos, traj.xquat))
    assert gap[0] > 0.02
    if self_collision:
        assert gap.min() > -0.005  # stopped at contact (within 5 mm)
    else:
        assert gap.min() < -0.05  # they pass through each other
