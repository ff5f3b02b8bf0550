"""Worlds split over several CPU devices (sim.parallel, rollout_batch devices=...) give the
same results as one device. Runs in a subprocess: the device count is fixed when JAX starts."""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    from physcap_jax.sim.parallel import use_cpu_cores
    assert use_cpu_cores(2) == 2
    import equinox as eqx, jax, jax.numpy as jnp, numpy as np
    from physcap_jax.io.scene import FreeObject
    from physcap_jax.sim.model import State
    from physcap_jax.sim.setup import standing_world
    from physcap_jax.sim.step import batch_axes, rollout_batch
    assert jax.local_device_count() == 2, jax.local_devices()
    # a box dropped on the ground, sliding and spinning (contacts with friction; the split
    # does not depend on the world, and a box compiles in a fraction of a humanoid's time)
    box = FreeObject("box", (0.4, 0.3, 0.2), mass=5.0, pos=(0, 0, 0.099), vel=(1.0, 0.3, 0),
                     angvel=(0, 0, 2.0), friction=0.5)
    model, _, s0, ctrl, _ = standing_world(None, objects=(box,), dt=1 / 120)
    lifts = jnp.linspace(0.0, 0.2, 8)
    states = jax.vmap(lambda d: State(s0.xpos.at[:, 2].add(d), s0.xquat, s0.vel, s0.angvel,
                                      s0.time, s0.lam))(lifts)
    fric = jnp.linspace(0.2, 1.0, 8)
    models = eqx.tree_at(lambda m: m.plane_friction, model,
                         fric[:, None] * model.plane_friction[None])
    axes = batch_axes(model, ("plane_friction",))
    run = lambda devices: jax.jit(lambda m, s: rollout_batch(
        m, s, ctrl, 40, model_axes=axes, chunk=2, collect=True, devices=devices))(models, states)
    (f2, i2), (f1, i1) = run("auto"), run(None)
    assert len(f2.xpos.sharding.device_set) == 2, f2.xpos.sharding
    np.testing.assert_allclose(np.asarray(f2.xpos), np.asarray(f1.xpos), atol=1e-6)
    np.testing.assert_allclose(np.asarray(i2.contact_force), np.asarray(i1.contact_force),
                               atol=1e-3)
    assert i2.contact_force.shape == (40, 8, model.topo.ncp)
    # the worlds differ, so a wrong split (worlds mixed up between devices) would show
    assert float(jnp.abs(i1.contact_force[:, 0] - i1.contact_force[:, -1]).max()) > 10.0
    try:
        rollout_batch(models, states, ctrl, 2, model_axes=axes, chunk=3,
                      devices=jax.local_devices())
    except ValueError as e:
        assert "does not split" in str(e)
    else:
        raise AssertionError("expected a ValueError")
    print("OK")
""")


def test_rollout_split_over_two_cpu_devices_matches_one_device():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("OK")
