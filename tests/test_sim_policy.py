"""Closed-loop rollouts (sim.step: policy hook): a contact-triggered switch against a naive
loop over `step`, batched worlds with per-world parameters against single-world rollouts,
no retrace for new parameter values, continuing a rollout, gradients through a policy,
and the open-loop path against its output saved before the hook existed."""

import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import physcap_jax.sim
from physcap_jax.io.scene import Environment, FreeObject, Ground
from physcap_jax.sim.model import (
    build_model,
    initial_state,
    passive_control,
    replace,
)
from physcap_jax.sim.step import (
    StepInfo,
    constant_policy,
    rollout,
    rollout_batch,
    step,
    zero_info,
)

N = 40  # steps of the drop scene (the box lands at step ~33, the sphere at ~23)
PART = 1  # the box: its landing triggers the switch
LIFTS = jnp.array([0.0, 0.03, 0.06, 0.09])  # per-world extra drop height
REF_LIFTS = jnp.array([0.0, 0.05, 0.1, 0.2])  # the same for the saved open-loop reference
REFERENCE = Path(__file__).parent / "data" / "sim_policy_reference.npz"
TRACES = []  # one entry per trace of `switch_policy`


def _scene():
    """A sphere (body 0, lands first) and a box (body 1) dropped onto the ground."""
    objs = [FreeObject("sphere", (0.1,), mass=1.0, pos=(0.0, 0.0, 0.3)),
            FreeObject("box", (0.2, 0.2, 0.2), mass=2.0, pos=(1.0, 0.0, 0.5))]
    model, info = build_model(None, Environment(ground=Ground()), objs)
    return model, initial_state(model, info)


def _pure_jax(model):
    """The model with the pure-JAX solve (`SolverOptions.native` off): the saved
    reference of `test_open_loop_unchanged` was written by it, and the compiled kernel
    rounds differently (equal to float32 round-off, not to the 1e-6 of the reference)."""
    import dataclasses

    return dataclasses.replace(model, topo=dataclasses.replace(model.topo, native=False))


def _lifted(s0, d):
    return replace(s0, xpos=s0.xpos.at[:, 2].add(d))


def switch_policy(params, switched, obs, t):
    """Push with force A until the box is first supported, then with force B; the policy
    state is the step at which it switched (-1 before)."""
    TRACES.append(1)
    hit = (switched < 0) & obs.info.supported[PART]
    switched = jnp.where(hit, t, switched)
    force = jnp.where(switched >= 0, params["b"], params["a"])
    return replace(params["base"], force=force), switched


def _forces(model, k):
    """Per-world push forces A and B (k, nb, 3): sideways, opposite after the switch."""
    nb = model.topo.nbody
    a = jnp.zeros((k, nb, 3)).at[:, :, 0].set(jnp.linspace(2.0, 5.0, k)[:, None])
    b = jnp.zeros((k, nb, 3)).at[:, :, 1].set(-jnp.linspace(3.0, 6.0, k)[:, None])
    return a, b


@pytest.fixture(scope="module")
def scene():
    model, s0 = _scene()
    a, b = _forces(model, len(LIFTS))
    params = {"a": a, "b": b, "base": passive_control(model)}
    single = jax.jit(lambda p, s: rollout(model, s, None, N, policy=switch_policy, params=p,
                                          policy_state=jnp.int32(-1)))
    return model, s0, params, single


def _world(params, i):
    return {"a": params["a"][i], "b": params["b"][i], "base": params["base"]}


def _naive(model, s0, params):
    """The same switch by hand: a Python loop over a jitted `step`."""
    one = jax.jit(lambda s, c: step(model, s, c))
    s, switched, supported = s0, -1, np.zeros(model.topo.nbody, bool)
    xs, sup = [], []
    for t in range(N):
        if switched < 0 and supported[PART]:
            switched = t
        f = params["b"] if switched >= 0 else params["a"]
        s, info = one(s, replace(params["base"], force=f))
        supported = np.asarray(info.supported)
        xs.append(np.asarray(s.xpos))
        sup.append(supported)
    return np.stack(xs), np.stack(sup), switched, s


def test_zero_info_matches_step_report():
    model, s0 = _scene()
    ref = jax.eval_shape(lambda s: step(model, s, passive_control(model))[1], s0)
    z = zero_info(model)
    assert jax.tree_util.tree_structure(z) == jax.tree_util.tree_structure(ref)
    for a, b in zip(jax.tree_util.tree_leaves(z), jax.tree_util.tree_leaves(ref)):
        assert (a.shape, a.dtype) == (b.shape, b.dtype)
        assert not np.any(np.asarray(a))
    free, info = build_model(None, Environment(ground=None), [FreeObject("sphere", (0.1,))])
    ref = jax.eval_shape(lambda s: step(free, s, passive_control(free))[1],
                         initial_state(free, info))
    assert [x.shape for x in jax.tree_util.tree_leaves(zero_info(free))] == \
        [x.shape for x in jax.tree_util.tree_leaves(ref)]


def test_switch_at_contact_matches_naive_loop(scene):
    model, s0, params, single = scene
    p = _world(params, 2)
    final, (traj, infos), switched, last = single(p, s0)
    xs, sup, switched_ref, final_ref = _naive(model, s0, p)
    np.testing.assert_array_equal(np.asarray(infos.supported), sup)
    assert int(switched) == switched_ref
    # the box lands inside the horizon, after the sphere, and the switch follows it
    first = int(np.argmax(sup[:, PART]))
    assert sup[:, PART].any() and first > int(np.argmax(sup[:, 0]))
    assert switched_ref == first + 1
    np.testing.assert_allclose(np.asarray(traj.xpos), xs, atol=1e-6)
    np.testing.assert_allclose(np.asarray(final.xpos), np.asarray(final_ref.xpos), atol=1e-6)
    assert isinstance(last, StepInfo)
    np.testing.assert_array_equal(np.asarray(last.supported), sup[-1])
    # B really differs from A: the rolling sphere, pushed along +x, turns to -y after it
    assert float(final.vel[0, 1]) < -0.02 < 0.02 < float(traj.vel[switched_ref - 1, 0, 0])


@pytest.mark.parametrize("chunk", [None, 2])
def test_batched_worlds_match_single_world(scene, chunk):
    model, s0, params, single = scene
    k = len(LIFTS)
    states = jax.vmap(lambda d: _lifted(s0, d))(LIFTS)
    axes = {"a": 0, "b": 0, "base": None}
    batch = jax.jit(lambda p, s: rollout_batch(
        model, s, None, N, chunk=chunk, collect=True, devices=None, policy=switch_policy,
        params=p, policy_state=jnp.full(k, -1, jnp.int32), params_axes=axes))
    final, infos, switched, last = batch(params, states)
    assert infos.supported.shape == (N, k, model.topo.nbody)
    assert switched.shape == (k,) and last.supported.shape == (k, model.topo.nbody)
    for i in range(k):
        f1, (traj1, infos1), sw1, _ = single(_world(params, i), _lifted(s0, LIFTS[i]))
        assert int(switched[i]) == int(sw1)
        np.testing.assert_array_equal(np.asarray(infos.supported[:, i]),
                                      np.asarray(infos1.supported))
        np.testing.assert_allclose(np.asarray(final.xpos[i]), np.asarray(f1.xpos), atol=1e-5)
        np.testing.assert_allclose(np.asarray(infos.contact_force[:, i]),
                                   np.asarray(infos1.contact_force), rtol=1e-4, atol=1e-3)
    # the worlds differ (a mix-up between worlds would show): the higher drops switch later
    sw = np.asarray(switched)
    assert np.all(np.diff(sw) > 0) and sw[-1] < N, sw
    # new parameter values and states: no retrace (the policy is traced again only when
    # the jitted function is)
    n = len(TRACES)
    again = batch({"a": -params["a"], "b": 2 * params["b"], "base": params["base"]},
                  jax.vmap(lambda d: _lifted(s0, d))(LIFTS[::-1]))
    assert len(TRACES) == n and batch._cache_size() == 1
    np.testing.assert_array_equal(np.asarray(again[2]), sw[::-1])
    assert float(jnp.abs(again[0].xpos - final.xpos).max()) > 1e-2


def test_new_params_do_not_retrace_single_world(scene):
    model, s0, params, single = scene
    single(_world(params, 0), s0)
    n, size = len(TRACES), single._cache_size()
    out = single(_world(params, 3), s0)
    assert len(TRACES) == n and single._cache_size() == size
    assert int(out[2]) > 0


def test_continued_rollout_hands_over_the_last_info(scene):
    model, s0, params, single = scene
    p = _world(params, 1)
    final, (traj, _), switched, _ = single(p, s0)
    cut = int(switched)  # the step that sees the landing in the previous step's report
    f1, _, ps, last = rollout(model, s0, None, cut, policy=switch_policy, params=p,
                              policy_state=jnp.int32(-1))
    assert int(ps) == -1 and bool(last.supported[PART])
    rest = jax.jit(lambda s, ps, info, t0: rollout(
        model, s, None, N - cut, policy=switch_policy, params=p, policy_state=ps, info=info,
        t0=t0))
    f2, (traj2, _), ps2, _ = rest(f1, ps, last, cut)
    assert int(ps2) == cut
    np.testing.assert_allclose(np.asarray(traj2.xpos), np.asarray(traj.xpos[cut:]), atol=1e-6)
    # starting from zero_info (the default) instead, the landing is not seen at step `cut`
    f3, (traj3, _), ps3, _ = rest(f1, ps, zero_info(model), cut)
    assert int(ps3) != cut
    assert float(jnp.abs(traj3.xpos[-1] - traj.xpos[-1]).max()) > 1e-4


def test_policy_rejects_open_loop_controls(scene):
    model, s0, params, _ = scene
    with pytest.raises(ValueError, match="ctrl=None"):
        rollout(model, s0, params["base"], 2, policy=switch_policy, params=_world(params, 0))
    with pytest.raises(ValueError, match="0 or None"):
        rollout_batch(model, jax.vmap(lambda d: _lifted(s0, d))(LIFTS), None, 2,
                      policy=switch_policy, params=params, params_axes={"a": 1, "b": 0,
                                                                        "base": None})


def test_gradient_through_policy_matches_finite_differences():
    """A free ball under a feedback force (no contacts, smooth): d loss / d gains against
    central differences (float32, loose tolerance)."""
    model, info = build_model(None, Environment(ground=None),
                              [FreeObject("sphere", (0.1,), mass=1.0, pos=(0.0, 0.0, 1.0),
                                          vel=(0.5, 0.0, 0.0))])
    s0 = initial_state(model, info)
    base = passive_control(model)

    def pd(params, impulse, obs, t):
        """Holds height 1.2 and damps x with gains params (2,); the policy state sums the
        applied vertical impulse."""
        x, v = obs.state.xpos[0], obs.state.vel[0]
        f = jnp.stack([-params[1] * v[0], 0.0, params[0] * (1.2 - x[2]) + 9.81 - v[2]])
        return replace(base, force=base.force.at[0].set(f)), impulse + f[2] * model.dt

    def loss(params):
        final, _, impulse, _ = rollout(model, s0, None, 60, policy=pd, params=params,
                                       policy_state=jnp.zeros(()))
        return final.xpos[0, 2] + final.xpos[0, 0] + 0.1 * impulse

    p = jnp.array([20.0, 2.0])
    g = jax.jit(jax.grad(loss))(p)
    f = jax.jit(loss)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).min()) > 1e-3
    for i in range(2):
        e = jnp.zeros(2).at[i].set(0.05 * p[i])
        fd = (f(p + e) - f(p - e)) / (2 * e[i])
        np.testing.assert_allclose(float(g[i]), float(fd), rtol=2e-2, atol=1e-4)


@pytest.mark.slow
def test_gradient_through_contact_switch_is_finite(scene):
    model, s0, params, _ = scene
    p = _world(params, 2)

    def loss(b):
        q = dict(p, b=b)
        final, _, _, _ = rollout(model, s0, None, N, policy=switch_policy, params=q,
                                 policy_state=jnp.int32(-1))
        return final.xpos[0, 1]

    g = np.asarray(jax.jit(jax.grad(loss))(p["b"]))
    assert np.all(np.isfinite(g))
    # force B acts on the rolling sphere after the switch: d y / d F_y > 0; the box's B
    # (1 m away, no contact between them) does not move the sphere
    assert g[0, 1] > 0.0 and abs(g[0, 1]) > 10 * abs(g[1, 1])


def _open_loop(model, s0, ctrl, policy):
    """The reference case: a fixed push, one world and 4 worlds in chunks of 2."""
    states = jax.vmap(lambda d: _lifted(s0, d))(REF_LIFTS)
    if policy:
        kw = dict(policy=constant_policy, params=ctrl)
        final, (traj, infos), _, _ = jax.jit(lambda s: rollout(model, s, None, N, **kw))(s0)
        bfinal, binfos, _, _ = jax.jit(lambda s: rollout_batch(
            model, s, None, N, chunk=2, collect=True, params_axes=None, **kw))(states)
    else:
        final, (traj, infos) = jax.jit(lambda s: rollout(model, s, ctrl, N))(s0)
        bfinal, binfos = jax.jit(lambda s: rollout_batch(model, s, ctrl, N, chunk=2,
                                                         collect=True))(states)
    return dict(xpos=traj.xpos, vel=traj.vel, xquat=traj.xquat, force=infos.contact_force,
                supported=infos.supported, final_xpos=final.xpos, final_lam=final.lam,
                b_xpos=bfinal.xpos, b_vel=bfinal.vel, b_lam=bfinal.lam,
                b_force=binfos.contact_force, b_supported=binfos.supported)


@pytest.mark.parametrize("policy", [False, pytest.param(True, marks=pytest.mark.slow)],
                         ids=["fixed_control", "constant_policy"])
def test_open_loop_unchanged(policy, at_default_optimisation):
    """The fixed-control rollouts against their output saved before the policy hook was
    added (tests/data/sim_policy_reference.npz; bit-identical on the machine that wrote
    it, 1e-6 here for other CPUs), and `constant_policy` giving the same. Compiled at
    XLA's default optimisation level, as the reference was (conftest)."""
    if at_default_optimisation:
        return
    model, s0 = _scene()
    model = _pure_jax(model)
    ctrl = passive_control(model)
    ctrl = replace(ctrl, force=ctrl.force.at[:, 0].set(jnp.array([3.0, -4.0])))
    out = _open_loop(model, s0, ctrl, policy)
    ref = np.load(REFERENCE)
    assert set(ref.files) == set(out)
    for k in ref.files:
        np.testing.assert_allclose(np.asarray(out[k]), ref[k], rtol=1e-6, atol=1e-6,
                                   err_msg=k)
    assert ref["supported"].any() and not ref["supported"].all()


def test_step_module_is_not_shadowed():
    import importlib

    import physcap_jax.sim.step as s

    assert callable(s.rollout) and callable(s.step)
    assert isinstance(physcap_jax.sim.step, type(sys))
    subs = {p.stem for p in Path(physcap_jax.sim.__file__).parent.glob("*.py")}
    assert not set(physcap_jax.sim.__all__) & subs
    for name in physcap_jax.sim.__all__:
        assert getattr(physcap_jax.sim, name) is not None
    assert importlib.import_module("physcap_jax.sim.step") is s


SHARDED = textwrap.dedent("""
    from physcap_jax.sim.parallel import use_cpu_cores
    assert use_cpu_cores(2) == 2
    import jax, jax.numpy as jnp, numpy as np
    import tests.test_sim_policy as t
    assert jax.local_device_count() == 2
    model, s0 = t._scene()
    a, b = t._forces(model, 4)
    params = {"a": a, "b": b, "base": t.passive_control(model)}
    states = jax.vmap(lambda d: t._lifted(s0, d))(t.LIFTS)
    run = lambda devices, chunk: jax.jit(lambda p, s: t.rollout_batch(
        model, s, None, t.N, chunk=chunk, collect=True, devices=devices,
        policy=t.switch_policy, params=p, policy_state=jnp.full(4, -1, jnp.int32),
        params_axes={"a": 0, "b": 0, "base": None}))(params, states)
    one = run(None, None)
    for chunk in (None, 1):
        two = run("auto", chunk)
        assert len(two[0].xpos.sharding.device_set) == 2
        assert len(two[2].sharding.device_set) == 2
        np.testing.assert_array_equal(np.asarray(two[2]), np.asarray(one[2]))
        np.testing.assert_allclose(np.asarray(two[0].xpos), np.asarray(one[0].xpos), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(two[3].supported),
                                      np.asarray(one[3].supported))
    assert len(set(np.asarray(one[2]).tolist())) == 4
    print("OK")
""")


@pytest.mark.slow
def test_policy_rollout_split_over_two_cpu_devices():
    root = Path(__file__).parent.parent
    out = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True,
                         timeout=600, cwd=root)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("OK")


@pytest.mark.slow
def test_motor_target_switch_on_humanoid_matches_naive_loop():
    """vondrak13 dropped from 5 cm: hold the rest angles until the right shin is supported,
    then drive every DOF 0.2 rad away from them; against a Python loop over `step` doing the
    same."""
    from physcap_jax.body.models import get_body_model
    from physcap_jax.sim.model import hold_control, joint_angles

    body = get_body_model("vondrak13")
    model, info = build_model(body)
    shin = [p.name for p in body.parts].index("r_shin")
    s0 = _lifted(initial_state(model, info), 0.05)
    target_a = joint_angles(model, s0)
    target_b = target_a + 0.2
    base = hold_control(model, target_a)
    n = 30

    def policy(params, switched, obs, t):
        hit = (switched < 0) & obs.info.supported[shin]
        switched = jnp.where(hit, t, switched)
        target = jnp.where(switched >= 0, params[1], params[0])
        return replace(base, target=target), switched

    params = jnp.stack([target_a, target_b])
    final, (traj, infos), switched, _ = jax.jit(lambda p: rollout(
        model, s0, None, n, policy=policy, params=p, policy_state=jnp.int32(-1)))(params)
    one = jax.jit(lambda s, c: step(model, s, c))
    s, sw, sup, xs = s0, -1, False, []
    for t in range(n):
        if sw < 0 and sup:
            sw = t
        s, inf = one(s, replace(base, target=target_b if sw >= 0 else target_a))
        sup = bool(inf.supported[shin])
        xs.append(np.asarray(s.xpos))
    assert 0 < sw < n and int(switched) == sw
    np.testing.assert_allclose(np.asarray(traj.xpos), np.stack(xs), atol=1e-5)
    # the switch changed the motion: the same drop holding target A differs afterwards
    hold = jax.jit(lambda: rollout(model, s0, base, n))()[0]
    assert float(jnp.abs(hold.xquat - final.xquat).max()) > 1e-3
