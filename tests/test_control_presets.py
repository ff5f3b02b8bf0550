"""The stand preset (physcap_jax.control.presets): its pose stands flat-footed on the
ground with the centre of mass over the feet, it stands 10 s with the pelvis within 3 cm
of its start and the head above 1.4 m, and it survives 0.4 s pushes at the thorax's
centre of mass from the sides at 150 N and from the front and rear at 60 N (measured
limits, bisection to 5 N: 65 N front, 65 N rear, 160 N left, 160 N right)."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import get_body_model
from physcap_jax.control.policy import (
    controller_policy,
    initial_policy_state,
    initial_world_state,
)
from physcap_jax.control.presets import stance_pose, stand
from physcap_jax.math.rotations import quat_to_mat
from physcap_jax.sim.collision import collide_bodies
from physcap_jax.sim.compile import jit
from physcap_jax.sim.model import SolverOptions, replace
from physcap_jax.sim.setup import standing_world
from physcap_jax.sim.step import batch_axes, rollout, rollout_batch


@dataclass
class Push:
    body: str
    force: tuple
    start: float
    duration: float
    point: tuple = (0.0, 0.0, 0.0)


# pushes *from* the front point backwards (the character faces +x, its left is +y)
DIRECTIONS = {"front": (-1.0, 0.0, 0.0), "rear": (1.0, 0.0, 0.0), "left": (0.0, -1.0, 0.0),
              "right": (0.0, 1.0, 0.0)}


@pytest.fixture(scope="module")
def preset():
    w = standing_world(pushes=[Push("thorax", (0.0, 0.0, 0.0), 1.0, 0.4)],
                       options=SolverOptions(root_motor=True))
    structure, params = stand(w.info)
    s0 = initial_world_state(w.model, w.info, params)
    return w.model, w.info, structure, params, s0


def test_stance_pose_feet_flat_and_balanced():
    body = get_body_model("vondrak18")
    kin = Kinematics(body)
    q = stance_pose(body, width=0.4, crouch=0.05, lean=0.01)
    x, r = kin.forward_np(q[None])
    names = body.part_names
    masses = np.array([p.mass for p in body.parts])
    com = masses @ x[0] / masses.sum()
    feet = [names.index("r_foot"), names.index("l_foot")]
    mid = 0.5 * (x[0, feet[0]] + x[0, feet[1]])
    np.testing.assert_allclose(com[:2] - mid[:2], [0.01, 0.0], atol=1e-3)
    for f in feet:
        np.testing.assert_allclose(r[0, f], np.eye(3), atol=1e-6)  # flat, facing +x
    ankles = [x[0, f] + r[0, f] @ kin.anchor_child[f] for f in feet]
    assert ankles[1][1] - ankles[0][1] == pytest.approx(0.4, abs=1e-4)
    assert x[0, 0, 2] == pytest.approx(kin.rest_com[0][2] - 0.05, abs=2e-3)
    w = standing_world(options=SolverOptions(root_motor=True), q=q)
    dist = np.asarray(collide_bodies(w.model, w.state.xpos, quat_to_mat(w.state.xquat)).dist)
    cpb = np.asarray(w.model.topo.cp_body)
    for f in feet:  # every sole corner of both feet touches z = 0
        d = dist[cpb == f]
        assert np.sum(np.abs(d) < 1e-4) == 4 and d.min() > -1e-4


def test_stands_ten_seconds(preset):
    model, info, structure, params, s0 = preset
    ps0 = initial_policy_state(structure, model, s0)
    # the preset's world has a push at 1 s; switch it off
    free = replace(model, push_force=jnp.zeros_like(model.push_force))
    run = jit(lambda p, s, ps: rollout(free, s, None, 1200, policy=controller_policy(structure),
                                       params=p, policy_state=ps))
    _, (traj, infos), _, _ = run(params, s0, ps0)
    pelvis = np.asarray(traj.xpos[:, 0, 2])
    head = np.asarray(traj.xpos[:, 3, 2])
    assert np.abs(pelvis - float(s0.xpos[0, 2])).max() < 0.03
    assert head.min() > 1.4
    assert not np.asarray(infos.nonfinite).any()
    # both feet stay down
    lay = structure.layout
    sup = np.asarray(infos.supported)
    assert sup[:, list(lay.foot_parts[0])].any(1).all()
    assert sup[:, list(lay.foot_parts[1])].any(1).all()


@pytest.mark.slow  # about 2 min of CPU on 2 cores (one batched compile)
def test_survives_pushes(preset):
    """60 N from the front and rear, 150 N from the sides: survived; twice as much: not
    (so the pushes act and the check can fail)."""
    model, info, structure, params, s0 = preset
    forces = {"front": 60.0, "rear": 60.0, "left": 150.0, "right": 150.0}
    dirs = np.array([DIRECTIONS[k] for k in forces])
    mag = np.array(list(forces.values()))
    pf = np.concatenate([dirs * mag[:, None], 2.0 * dirs * mag[:, None]])[:, None, :]
    pushed = replace(model, push_force=jnp.asarray(pf, jnp.float32))
    axes = batch_axes(model, ("push_force",))
    ps0 = initial_policy_state(structure, model, s0)
    stack = lambda x: jnp.stack([x] * len(pf))
    run = jit(lambda p, s, ps, m: rollout_batch(m, s, None, 480, model_axes=axes,
                                                policy=controller_policy(structure),
                                                params=p, policy_state=ps, params_axes=None))
    final, nonfinite, _, _ = run(params, jax.tree_util.tree_map(stack, s0),
                                 jax.tree_util.tree_map(stack, ps0), pushed)
    head = np.asarray(final.xpos[:, 3, 2])
    assert not np.asarray(nonfinite).any()
    assert np.all(head[:4] > 1.4), dict(zip(forces, head[:4].round(2)))
    assert np.all(head[4:] < 1.0), dict(zip(forces, head[4:].round(2)))
