"""Early rejection (inference.checks): ground penetration, joint limits, self-penetration,
each against a pose built to break exactly that rule."""

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.inference.checks import valid_poses, validity_check
from physcap_jax.sim.setup import standing_world


@pytest.fixture(scope="module")
def setup():
    w = standing_world("vondrak18")
    return w, validity_check(w.model, w.info.body)


def test_rules(setup):
    w, check = setup
    q = np.asarray(w.q, np.float64)
    names = [p.name for p in w.info.body.parts]
    sl = w.info.body.dof_slices()
    poses = [q.copy() for _ in range(5)]
    poses[1][2] -= 0.10  # 10 cm into the ground
    poses[2][2] -= 0.01  # 1 cm: within the tolerance the simulator itself leaves
    knee = sl[names.index("l_shin")].start
    poses[3][knee] = float(w.model.dof_limits[knee - 6, 1]) + 0.3  # past the knee limit
    # thighs swung across each other (hip abduction/adduction past the other leg)
    hip_l, hip_r = sl[names.index("l_thigh")], sl[names.index("r_thigh")]
    poses[4][hip_l.start + 1] = -0.5
    poses[4][hip_r.start + 1] = 0.5
    ok = np.asarray(valid_poses(check, jnp.asarray(np.stack(poses), jnp.float32)))
    assert ok[0] and ok[2]
    assert not ok[1] and not ok[3]
    # the crossing thighs are inside the limits and above the ground: only the
    # self-penetration rule can reject them
    lim = np.asarray(w.model.dof_limits)
    assert np.all(poses[4][6:] >= lim[:, 0]) and np.all(poses[4][6:] <= lim[:, 1])
    assert not ok[4]
    nos = validity_check(w.model, w.info.body, self_collision=False)
    assert bool(valid_poses(nos, jnp.asarray(poses[4][None], jnp.float32))[0])
