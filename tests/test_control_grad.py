"""Gradients through a controlled rollout (physcap_jax.control) against central finite
differences, in float64 (a subprocess with jax_enable_x64, so the rest of the test
session keeps float32): vondrak18 in the air (no contacts within the horizon), the
one-state controller with balance feedback and the root torque through the hips, loss =
pelvis roll + head height after 10 steps, gradient with respect to three joint targets
and the root and hip alphas (measured: equal to the differences to 7 digits). The exact
derivative needs the warm starts differentiated (`SolverOptions(warmstart_grad=True)`),
as pass 1 of Algorithm 3 warm-starts from the previous pass."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = r"""
import json
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from physcap_jax.body.models import get_body_model
from physcap_jax.control.params import default_params, make_structure
from physcap_jax.control.policy import (controller_policy, initial_policy_state,
                                        initial_world_state)
from physcap_jax.math.rotations import quat_to_rotvec
from physcap_jax.sim.model import SolverOptions, build_model, replace
from physcap_jax.sim.setup import start_world
from physcap_jax.sim.step import rollout

model, info = build_model(get_body_model("vondrak18"),
                          options=SolverOptions(root_motor=True, warmstart_grad=True),
                          dtype=jnp.float64)
w = start_world(model, info)
s = make_structure(info, "T")
names = info.body.dof_names()[6:]
dofs = [names.index(n) for n in ("r_hip_y", "l_knee_y", "spine_y")]
hip = s.layout.group_names.index("hip")
rng = np.random.default_rng(0)
q0 = w.q.at[2].add(0.5).at[5].set(0.05)
base = default_params(s, q0, root_softness=1e-2, balance=(0.4, 0.1, 0.3), dtype=jnp.float64)
base = replace(base, target=base.target + jnp.asarray(rng.normal(0, 0.1, base.target.shape)),
               qdot0=jnp.asarray(rng.normal(0, 0.2, base.qdot0.shape)))
policy = controller_policy(s)


def loss(theta):
    p = replace(base, target=base.target.at[0, jnp.asarray(dofs)].add(theta[:3]),
                alpha=base.alpha.at[0, 0].add(theta[3]).at[0, hip].add(theta[4]))
    s0 = initial_world_state(model, info, p)
    ps = initial_policy_state(s, model, s0)
    final, _, _, _ = rollout(model, s0, None, 10, policy=policy, params=p, policy_state=ps)
    return quat_to_rotvec(final.xquat[0])[0] + final.xpos[3, 2]


theta = jnp.zeros(5)
vg = jax.jit(jax.value_and_grad(loss))  # one compile for the gradient and the differences
g = vg(theta)[1]
eps = 1e-5
fd = np.array([(float(vg(theta + eps * e)[0]) - float(vg(theta - eps * e)[0])) / (2 * eps)
               for e in np.eye(5)])
print(json.dumps({"g": np.asarray(g).tolist(), "fd": fd.tolist(),
                  "dtype": str(g.dtype)}))
"""


@pytest.mark.slow  # about 2.5 min of CPU: one float64 compile of the controlled rollout's gradient
def test_gradient_matches_central_differences_in_float64():
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=900, cwd=root)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    g, fd = np.array(res["g"]), np.array(res["fd"])
    assert res["dtype"] == "float64"
    assert np.all(np.isfinite(g))
    assert np.abs(fd).max() > 1e-3  # the parameters move the loss
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())
