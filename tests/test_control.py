"""The state-space controller (physcap_jax.control, thesis 5.4.1): the state machine
against a naive Python loop on scripted contacts and times, the balance quantities
against numpy, the closed-form saddle inverse against forward kinematics, Algorithm 3's
internal torques (eq. 5.9) and the decay of a root error, batched candidates against
single rollouts without retracing, and the per-step trace of a continued rollout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.control import balance
from physcap_jax.control.fsm import PolicyState, foot_flags, transition, update_stance
from physcap_jax.control.lowlevel import control_terms, pass_one_impulses
from physcap_jax.control.params import (
    body_layout,
    check_params,
    default_params,
    make_structure,
    root_target_quat,
    state_targets,
)
from physcap_jax.control.policy import (
    controller_policy,
    initial_policy_state,
    initial_policy_states,
    initial_world_state,
    initial_world_states,
)
from physcap_jax.math.rotations import (
    euler_to_mat_np,
    quat_conj,
    quat_mul,
    quat_to_mat_np,
    quat_to_rotvec,
)
from physcap_jax.sim.compile import jit
from physcap_jax.sim.model import SolverOptions, hold_control, replace
from physcap_jax.sim.setup import standing_world
from physcap_jax.sim.step import (
    Observation,
    StepInfo,
    batch_axes,
    rollout,
    rollout_batch,
    solve_impulses,
    zero_info,
)

DT = 1.0 / 120.0


@pytest.fixture(scope="module")
def world():
    """vondrak18 standing in its rest pose, root-orientation rows built."""
    return standing_world(options=SolverOptions(root_motor=True))


NSTEPS = 20  # steps of the shared compiled rollouts
NREC = 2 * NSTEPS  # trace length (room for a continued rollout)


@pytest.fixture(scope="module")
def runner(world):
    """(structure, single): one-state standing controller (defaults: root torque through
    the supporting hips, yaw from the stance foot) and its jitted NSTEPS-step rollout
    single(params, state, policy_state, info)."""
    s = make_structure(world.info, "T")
    model = world.model
    single = jit(lambda p, st, ps, inf: rollout(model, st, None, NSTEPS,
                                                policy=controller_policy(s), params=p,
                                                policy_state=ps, info=inf))
    return s, single


# ---------------------------------------------------------------------------- params


def test_layout_groups_and_hips(world):
    lay = body_layout(world.info)
    names = world.info.body.dof_names()[6:]
    assert lay.group_names[0] == "root" and len(lay.dof_group) == lay.nang == len(names)
    # left and right share a group, and a group is one joint name
    for k, n in enumerate(names):
        joint = (n[2:] if n[:2] in ("l_", "r_") else n).rsplit("_", 1)[0]
        assert lay.group_names[lay.dof_group[k]] == joint, n
    hip = lay.group_names.index("hip")
    assert [names[k] for k in range(lay.nang) if lay.dof_group[k] == hip] == \
        ["r_hip_y", "r_hip_x", "l_hip_y", "l_hip_x"]
    assert [names[i] for side in lay.hip_dofs for i in side] == \
        ["r_hip_y", "r_hip_x", "l_hip_y", "l_hip_x"]
    parts = world.info.body.part_names
    assert [parts[i] for i in lay.thigh] == ["r_thigh", "l_thigh"]
    assert [[parts[i] for i in f] for f in lay.foot_parts] == [["r_foot", "r_toes"],
                                                               ["l_foot", "l_toes"]]
    with pytest.raises(ValueError, match="saddle hip"):
        body_layout(standing_world("vondrak13").info)


def test_structure_and_params_validation(world):
    s = make_structure(world.info, "TLR", loop=1)
    assert s.kinds == ("time", "left", "right") and s.next_states == (1, 2, 1)
    assert make_structure(world.info, "TT").next_states == (1, 1)
    assert make_structure(world.info, "TT").leaves == (True, False)
    for bad in (dict(kinds=("jump",)), dict(kinds=("time",), loop=3),
                dict(kinds=("time",), encoding="pca"), dict(kinds=("time",), stance="up")):
        with pytest.raises(ValueError):
            make_structure(world.info, **bad)
    p = default_params(s, world.q)
    with pytest.raises(ValueError, match="ControllerParams.alpha"):
        check_params(s, replace(p, alpha=p.alpha[:, :3]))
    # pca: U t + b decoded with atan2 of (sin, cos) pairs, root angles dropped
    sp = make_structure(world.info, "T", encoding="pca", npc=2, pca_root=3)
    ang = np.random.default_rng(0).uniform(-1, 1, 3 + s.layout.nang)
    feat = np.stack([np.sin(ang), np.cos(ang)], -1).reshape(-1)
    u = np.zeros((feat.size, 2))
    u[:, 0] = feat
    pp = default_params(sp, world.q, target=jnp.array([0.5, 0.0]), pca_basis=u,
                        pca_mean=0.5 * feat)
    np.testing.assert_allclose(np.asarray(state_targets(sp, pp, 0)), ang[3:], atol=1e-5)


def test_root_target_convention(world):
    p = default_params(make_structure(world.info, "T"), world.q)
    rpy = np.array([0.3, -0.2, 0.1])  # yaw, pitch, roll
    p = replace(p, root_target=jnp.asarray(rpy[None], jnp.float32))
    q = np.asarray(root_target_quat(p, 0, jnp.float32(0.25)))
    want = euler_to_mat_np(np.array([0.3 + 0.25, -0.2, 0.1]), "zyx")
    np.testing.assert_allclose(quat_to_mat_np(q), want, atol=1e-6)


# ------------------------------------------------------------------------------- fsm

KIND_LETTERS = {"time": "T", "left": "L", "right": "R"}


def _naive_fsm(kinds, stances, loop, durations, feet0, stance0, seq):
    """The thesis' transitions by hand: (state, stance, fired) at every step."""
    m = len(kinds)
    idx, time, prev, stance = 0, 0.0, tuple(feet0), stance0
    out = []
    for now in seq:
        now = tuple(bool(x) for x in now)
        kind = kinds[idx]
        if kind == "time":
            fire = time >= durations[idx] - 0.5 * DT
        else:
            side = 1 if kind == "left" else 0
            fire = now[side] and not prev[side]
        fire = fire and (idx + 1 < m or loop is not None)
        if fire:
            idx = idx + 1 if idx + 1 < m else loop
            time = 0.0
        mode = stances[idx]
        if mode == "auto":
            if now[0] and not now[1]:
                stance = 0
            elif now[1] and not now[0]:
                stance = 1
        else:
            stance = 0 if mode == "right" else 1
        out.append((idx, stance, fire))
        time += DT
        prev = now
    return np.array(out)


def _scripted_feet(n, seed):
    """(n, 2) bool foot-support flags that switch in blocks of 1-8 steps."""
    rng = np.random.default_rng(seed)
    out, cur = [], rng.integers(0, 2, 2).astype(bool)
    while len(out) < n:
        cur = cur.copy()
        cur[rng.integers(0, 2)] ^= True
        out += [cur.copy()] * int(rng.integers(1, 9))
    return np.array(out[:n])


CASES = [
    # (kinds, stances, loop, durations in steps)
    (("time", "left", "time", "right"), ("right", "auto", "left", "auto"), None, (6, 1, 4, 1)),
    (("time", "left", "time", "right"), ("auto",) * 4, 0, (3, 1, 5, 1)),
    (("left", "right", "time"), ("left", "right", "auto"), 1, (1, 1, 7)),
    (("time",), ("auto",), 0, (5,)),
    (("time", "time"), ("right", "left"), None, (4, 2)),
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_transitions_match_naive_loop(world, case):
    kinds, stances, loop, steps = CASES[case]
    s = make_structure(world.info, kinds, stances, loop)
    durations = np.array(steps) * DT
    seq = _scripted_feet(80, case)
    feet0 = np.array([True, False])

    def body(carry, now):
        idx, time, prev, stance = carry
        idx, time, fired = transition(s, idx, time, prev, now,
                                      jnp.asarray(durations, jnp.float32), jnp.float32(DT))
        stance = update_stance(s, idx, stance, now)
        return (idx, time + DT, now, stance), (idx, stance, fired)

    run = jax.jit(lambda q: jax.lax.scan(body, (jnp.int32(0), jnp.float32(0.0),
                                                jnp.asarray(feet0), jnp.int32(1)), q)[1])
    idx, stance, fired = run(jnp.asarray(seq))
    ref = _naive_fsm(kinds, stances, loop, durations, feet0, 1, seq)
    np.testing.assert_array_equal(np.asarray(idx), ref[:, 0])
    np.testing.assert_array_equal(np.asarray(stance), ref[:, 1])
    np.testing.assert_array_equal(np.asarray(fired), ref[:, 2])
    # the script exercises the transitions (a chain without a loop ends)
    assert ref[:, 2].sum() >= (3 if loop is not None else len(kinds) - 1)


def test_policy_state_machine_on_scripted_contacts(world):
    """control_step in a scan over scripted StepInfos: the first call keeps the initial
    geometric contact (both feet down), later ones follow the supported flags."""
    model, info = world.model, world.info
    lay = body_layout(info)
    s = make_structure(info, ("time", "left", "right"), ("right", "auto", "auto"), loop=0)
    p = replace(default_params(s, world.q, root_softness=1e-2),
                duration=jnp.asarray([3 * DT, 1.0, 1.0], jnp.float32))
    ps0 = initial_policy_state(s, model, world.state, record=60)
    np.testing.assert_array_equal(np.asarray(ps0.feet), [True, True])
    seq = _scripted_feet(60, 7)
    seq[0] = [False, False]  # what zero_info says at the first call: ignored
    sup = np.zeros((60, model.topo.nbody), bool)
    sup[:, lay.foot_parts[0][1]] = seq[:, 0]  # right toes
    sup[:, lay.foot_parts[1][0]] = seq[:, 1]  # left foot
    z = zero_info(model)

    def body(ps, flags):
        inf = replace(z, supported=flags)
        terms = control_terms(s, p, ps, Observation(world.state, inf, model))
        return terms.pstate, (terms.pstate.index, terms.pstate.stance)

    _, (idx, stance) = jit(lambda q: jax.lax.scan(body, ps0, q))(jnp.asarray(sup))
    script = np.concatenate([[[True, True]], seq[1:]])
    ref = _naive_fsm(s.kinds, s.stance, 0, np.asarray(p.duration), [True, True],
                     int(ps0.stance), script)
    np.testing.assert_array_equal(np.asarray(idx), ref[:, 0])
    np.testing.assert_array_equal(np.asarray(stance), ref[:, 1])
    assert {0, 1, 2} <= set(ref[:, 0].tolist())
    np.testing.assert_array_equal(np.asarray(foot_flags(lay, jnp.asarray(sup[5]))), seq[5])


# --------------------------------------------------------------------------- balance


def test_balance_quantities_match_numpy(world):
    model = world.model
    rng = np.random.default_rng(3)
    nb, ncp = model.topo.nbody, model.topo.ncp
    state = replace(world.state, xpos=world.state.xpos + jnp.asarray(
        rng.normal(0, 0.05, (nb, 3)), jnp.float32), vel=jnp.asarray(rng.normal(0, 0.5, (nb, 3)),
                                                                    jnp.float32))
    force = np.where(rng.uniform(size=ncp) < 0.3, rng.uniform(0, 200, ncp), 0.0)
    point = rng.normal(0, 0.3, (ncp, 3))
    inf = replace(zero_info(model), contact_force=jnp.asarray(force, jnp.float32),
                  contact_point=jnp.asarray(point, jnp.float32))
    nchar = world.info.body.nbody
    m = np.asarray(model.body_mass)[:nchar]
    com_ref = m @ np.asarray(state.xpos)[:nchar] / m.sum()
    vel_ref = m @ np.asarray(state.vel)[:nchar] / m.sum()
    com, vel = jax.jit(lambda s: balance.center_of_mass(model, s, nchar))(state)
    np.testing.assert_allclose(np.asarray(com), com_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(vel), vel_ref, atol=1e-5)
    mine = np.asarray(model.topo.slot_body) < nchar
    f = force * mine
    fallback = jnp.array([1.0, 2.0, 3.0])
    cop, total = balance.center_of_pressure(model, inf, nchar, fallback)
    np.testing.assert_allclose(np.asarray(cop), f @ point / f.sum(), atol=1e-5)
    assert float(total) == pytest.approx(f.sum(), rel=1e-5)
    cop0, _ = balance.center_of_pressure(model, zero_info(model), nchar, fallback)
    np.testing.assert_array_equal(np.asarray(cop0), [1.0, 2.0, 3.0])

    th = np.array([0.7, 0.3, 0.5])
    copv = rng.normal(0, 0.2, 3)
    n = np.array([0.0, 0.0, 1.0])
    d, dp = balance.balance_offset(jnp.asarray(th), com, vel, cop, jnp.asarray(copv),
                                   jnp.asarray(n))
    d_ref = th[0] * (com_ref - f @ point / f.sum()) + th[1] * (vel_ref - copv)
    np.testing.assert_allclose(np.asarray(d), d_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dp), d_ref * [1, 1, 0], atol=1e-5)
    # leg axis: from the hip to the ground point below it, displaced by d_perp
    hip = np.array([0.1, -0.1, 0.9])
    ax = np.asarray(balance.leg_axis(jnp.asarray(dp), jnp.asarray(hip), jnp.asarray(n),
                                     jnp.float32(0.0)))
    goal = np.array([hip[0], hip[1], 0.0]) + d_ref * [1, 1, 0]
    np.testing.assert_allclose(ax, (goal - hip) / np.linalg.norm(goal - hip), atol=1e-6)
    # on a slope "below" is along gravity: with d_perp = 0 the leg points straight down
    # (not along the tilted normal), at the slope's point under the hip
    tilt = np.array([np.sin(0.2), 0.0, np.cos(0.2)])
    up = jnp.asarray([0.0, 0.0, 1.0])
    ax0 = np.asarray(balance.leg_axis(jnp.zeros(3), jnp.asarray(hip), jnp.asarray(tilt),
                                      jnp.float32(0.0), up))
    np.testing.assert_allclose(ax0, [0.0, 0.0, -1.0], atol=1e-6)
    step = np.array([0.1, 0.05, 0.0])
    step = step - (step @ tilt) * tilt  # a displacement in the slope's plane
    ax1 = np.asarray(balance.leg_axis(jnp.asarray(step), jnp.asarray(hip),
                                      jnp.asarray(tilt), jnp.float32(0.0), up))
    below = hip - (hip @ tilt) / tilt[2] * np.array([0.0, 0.0, 1.0])  # on the slope
    assert abs(below @ tilt) < 1e-6
    goal = below + step
    np.testing.assert_allclose(ax1, (goal - hip) / np.linalg.norm(goal - hip), atol=1e-6)


def test_steer_heading_moves_the_stance_ankle_twist(world):
    """Structure heading "steer": the root yaw target counts from the initial heading,
    and the stance ankle's twist target is its current angle plus the pelvis' yaw error
    (wrapped); every other target is that of heading "initial"."""
    from physcap_jax.sim.model import joint_angles

    lay = body_layout(world.info)
    names = world.info.body.dof_names()[6:]
    assert [names[i] for i in lay.ankle_twist] == ["r_ankle_z", "l_ankle_z"]
    obs = Observation(world.state, zero_info(world.model), world.model)
    want = 0.3  # rad: the state's root yaw target
    terms = {}
    for mode in ("initial", "steer"):
        s = make_structure(world.info, "T", heading=mode)
        p = default_params(s, world.q)
        p = replace(p, root_target=jnp.asarray([[want, 0.0, 0.0]], jnp.float32))
        ps = initial_policy_state(s, world.model, world.state)
        terms[mode] = jit(lambda ps, s=s, p=p: control_terms(s, p, ps, obs))(ps)
    a, b = (np.asarray(terms[m].targets) for m in ("initial", "steer"))
    stance = int(terms["steer"].pstate.stance)
    tw = lay.ankle_twist[stance]
    r = quat_to_mat_np(np.asarray(world.state.xquat[0]))
    err = np.arctan2(r[1, 0], r[0, 0]) - float(terms["steer"].pstate.heading) - want
    now = float(jax.jit(joint_angles)(world.model, world.state)[tw])
    assert b[tw] == pytest.approx(now + np.arctan2(np.sin(err), np.cos(err)), abs=1e-5)
    assert abs(b[tw] - a[tw]) > 0.25  # the standing pelvis faces 0.3 rad off the target
    np.testing.assert_array_equal(np.delete(a, tw), np.delete(b, tw))
    np.testing.assert_array_equal(np.asarray(terms["initial"].root_quat),
                                  np.asarray(terms["steer"].root_quat))


def test_ground_ankles_follow_the_slope_along_the_heading(world):
    """Structure ankles "ground": both ankle pitch targets shift by minus the ground's
    rise along the pelvis' heading (toes up on an upward slope), nothing across the
    slope or on level ground, where the controller's targets are those of "joint" to
    the bit."""
    from physcap_jax.control.lowlevel import _ground_ankles

    lay = body_layout(world.info)
    names = world.info.body.dof_names()[6:]
    assert [names[i] for i in lay.ankle_pitch] == ["r_ankle_y", "l_ankle_y"]
    t = jnp.asarray(np.random.default_rng(4).normal(0, 0.2, lay.nang), jnp.float32)
    s5 = np.deg2rad(5.0)
    up5 = jnp.asarray([-np.sin(s5), 0.0, np.cos(s5)], jnp.float32)  # rises along +x
    for yaw, rise in ((0.0, s5), (np.pi, -s5), (np.pi / 2, 0.0), (np.pi / 4, None)):
        out = np.asarray(_ground_ankles(t, lay, jnp.float32(yaw), up5))
        if rise is None:  # along the diagonal: sin(rise) = sin(5 deg) cos(45 deg)
            rise = np.arcsin(np.sin(s5) * np.cos(np.pi / 4))
        d = out - np.asarray(t)
        np.testing.assert_allclose(d[list(lay.ankle_pitch)], -rise, atol=1e-6)
        np.testing.assert_array_equal(np.delete(d, lay.ankle_pitch), 0.0)
    obs = Observation(world.state, zero_info(world.model), world.model)
    got = []
    for mode in ("joint", "ground"):
        s = make_structure(world.info, "T", ankles=mode)
        p = default_params(s, world.q)
        ps = initial_policy_state(s, world.model, world.state)
        got.append(np.asarray(jit(lambda ps, s=s, p=p: control_terms(s, p, ps, obs))(ps)
                              .targets))
    np.testing.assert_array_equal(got[0], got[1])


def test_slerp_of_unit_vectors():
    rng = np.random.default_rng(4)
    for _ in range(5):
        a, b = rng.normal(size=(2, 3))
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        om = np.arccos(np.clip(a @ b, -1, 1))
        for t in (0.0, 0.3, 1.0):
            ref = (np.sin((1 - t) * om) * a + np.sin(t * om) * b) / np.sin(om)
            got = np.asarray(balance.slerp_unit(jnp.asarray(a), jnp.asarray(b), t))
            np.testing.assert_allclose(got, ref, atol=1e-5)
    a = jnp.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(np.asarray(balance.slerp_unit(a, a, 0.4)), a, atol=1e-7)


def test_saddle_inverse_matches_forward_kinematics(world):
    kin = world.info.kin
    lay = body_layout(world.info)
    rng = np.random.default_rng(5)
    qs = np.tile(np.asarray(world.q, float), (20, 1))
    qs[:, 3:6] = rng.uniform(-0.6, 0.6, (20, 3))  # pelvis orientation
    for side in range(2):
        qs[:, 6 + np.array(lay.hip_dofs[side])] = np.c_[rng.uniform(-2.0, 0.5, 20),
                                                        rng.uniform(-1.2, 1.2, 20)]
    x, r = kin.forward_np(qs)
    for side in range(2):
        th = lay.thigh[side]
        axis = r[:, th] @ np.array([0.0, 0.0, -1.0])  # the rest long axis points down
        local = np.einsum("nji,nj->ni", r[:, 0], axis)
        ang = qs[:, 6 + np.array(lay.hip_dofs[side])]
        np.testing.assert_allclose(np.asarray(balance.saddle_angles(jnp.asarray(local))), ang,
                                   atol=1e-5)
        np.testing.assert_allclose(np.asarray(balance.saddle_axis(jnp.asarray(ang))), local,
                                   atol=1e-6)
        # the knee sits on that axis
        knee = lay.thigh[side] + 1
        anchor = x[:, knee] + np.einsum("nij,j->ni", r[:, knee], kin.anchor_child[knee])
        hip = x[:, 0] + np.einsum("nij,j->ni", r[:, 0], kin.anchor_parent[th])
        along = (anchor - hip) / np.linalg.norm(anchor - hip, axis=1, keepdims=True)
        np.testing.assert_allclose(along, axis, atol=1e-6)
    # eq. (5.10): weight 0 keeps the state's target, weight 1 points the leg at d_perp
    pel = jnp.asarray(r[0, 0], jnp.float32)
    tgt = jnp.array([-0.3, 0.1])
    dp = jnp.array([0.2, -0.1, 0.0])
    hip = jnp.array([0.0, -0.09, 0.9])
    n, off = jnp.array([0.0, 0.0, 1.0]), jnp.float32(0.0)
    np.testing.assert_allclose(np.asarray(balance.swing_hip_target(tgt, pel, dp, hip, n, off,
                                                                   0.0)), tgt, atol=1e-6)
    full = balance.swing_hip_target(tgt, pel, dp, hip, n, off, 1.0)
    np.testing.assert_allclose(np.asarray(pel @ balance.saddle_axis(full)),
                               np.asarray(balance.leg_axis(dp, hip, n, off)), atol=1e-6)


# ----------------------------------------------------------------------- Algorithm 3


def _tilted(world, pitch, rt="support"):
    """Structure, params, policy state and obs of vondrak18 standing with a root pitch
    target `pitch` away from its upright pelvis (so tau_error^root is not zero)."""
    s = make_structure(world.info, "T", root_torque=rt)
    p = default_params(s, world.q, alpha=0.2, softness=1e-4, root_alpha=0.2,
                       root_softness=0.0)
    p = replace(p, root_target=jnp.asarray([[0.0, pitch, 0.0]], jnp.float32))
    ps = initial_policy_state(s, world.model, world.state)
    return s, p, ps


@pytest.mark.parametrize("rt", ["support", "swing"])
def test_actuation_is_internal(world, rt):
    s, p, ps = _tilted(world, 0.1, rt)
    obs = Observation(world.state, zero_info(world.model), world.model)
    terms = jit(lambda ps: control_terms(s, p, ps, obs))(ps)
    c, c1 = terms.ctrl, terms.ctrl1
    tau = np.asarray(terms.tau_root)
    assert np.linalg.norm(tau) > 50.0  # the root rows asked for a real torque
    torque = np.asarray(c.torque)
    # eq. (5.9): every actuation torque is internal, no root rows, no forces
    np.testing.assert_allclose(torque.sum(0), 0.0, atol=1e-4 * np.abs(torque).max())
    assert np.abs(torque).max() > 10.0
    np.testing.assert_array_equal(np.asarray(c.force), 0.0)
    assert float(c.root_active) == 0.0 and float(c1.root_active) == 1.0
    lay = s.layout
    driven = [0, 1] if rt == "support" else [int(terms.swing)]  # both feet are down
    hips = [i for side in driven for i in lay.hip_dofs[side]]
    active = np.asarray(c.active)
    np.testing.assert_array_equal(active[hips], 0.0)
    np.testing.assert_array_equal(np.delete(active, hips), 1.0)
    nonzero = {i for i in range(torque.shape[0]) if np.abs(torque[i]).max() > 0}
    assert nonzero == {0} | {lay.thigh[k] for k in driven}


def test_root_error_decays_as_alpha_asks(world, runner):
    """Standing on both feet with the pelvis 0.1 rad of pitch from its target: the real
    steps (root rows off, the torque through the hips) remove about alpha = 0.2 of the
    error per step."""
    s, p, _ = _tilted(world, 0.1)
    assert s == runner[0]
    ps = initial_policy_state(s, world.model, world.state, record=NREC)
    _, (traj, _), _, _ = runner[1](p, world.state, ps, zero_info(world.model))
    qt = root_target_quat(p, 0, jnp.float32(0.0))
    err = np.linalg.norm(np.asarray(quat_to_rotvec(quat_mul(traj.xquat[:, 0],
                                                             quat_conj(qt)[None]))), axis=1)
    ratio = err[1:] / err[:-1]
    assert err[13] < 0.12 * 0.1
    assert np.all((ratio[:10] > 0.7) & (ratio[:10] < 0.92)), ratio


# ------------------------------------------------------------- batches and the trace

TRACES = []


def _counting(structure):
    pol = controller_policy(structure)

    def policy(params, ps, obs, t):
        TRACES.append(1)
        return pol(params, ps, obs, t)

    return policy


@pytest.fixture(scope="module")
def candidates(world, runner):
    """(batch(seed) -> 3 candidate ControllerParams, batched rollout). The candidates start
    0.5 m above the ground (no contact within NSTEPS steps): standing on the ground, the
    split of the weight between the feet's corners makes even the plain simulator's
    batched and single rollouts drift apart (3e-4 m and 13 N in 40 steps of hold motors),
    and the root torque of the controller inherits that."""
    s = runner[0]
    base = default_params(s, world.q.at[2].add(0.5), root_softness=1e-2,
                          balance=(0.5, 0.1, 0.3))
    k = 3

    def batch(seed):
        r = np.random.default_rng(10 + seed)
        return replace(
            jax.tree_util.tree_map(lambda x: jnp.stack([x] * k), base),
            target=base.target[None] + jnp.asarray(r.normal(0, 0.1, (k,) + base.target.shape),
                                                   jnp.float32),
            alpha=jnp.asarray(r.uniform(0.1, 0.3, (k,) + base.alpha.shape), jnp.float32),
            balance=jnp.asarray(r.uniform(0.0, 1.0, (k,) + base.balance.shape), jnp.float32),
            qdot0=jnp.asarray(r.normal(0, 0.3, (k,) + base.qdot0.shape), jnp.float32))

    pol = _counting(s)
    model = world.model
    batched = jit(lambda p, st, ps: rollout_batch(model, st, None, NSTEPS, policy=pol,
                                                  params=p, policy_state=ps, params_axes=0))
    return batch, batched


def test_batch_equals_single_and_does_not_retrace(world, runner, candidates):
    s, single = runner
    batch, batched = candidates
    model, info = world.model, world.info
    p = batch(0)
    states = initial_world_states(model, info, p)
    ps0 = initial_policy_states(s, model, states, record=NREC)
    final, _, ps, _ = batched(p, states, ps0)
    for i in range(3):
        pi = jax.tree_util.tree_map(lambda x, i=i: x[i], p)
        si = initial_world_state(model, info, pi)
        f1, _, ps1, _ = single(pi, si, initial_policy_state(s, model, si, record=NREC),
                               zero_info(model))
        # the batch solves the real steps batch-last: the same arithmetic in another order
        np.testing.assert_allclose(np.asarray(final.xpos[i]), np.asarray(f1.xpos), atol=2e-5)
        np.testing.assert_allclose(np.asarray(final.angvel[i]), np.asarray(f1.angvel),
                                   atol=2e-3)
        np.testing.assert_allclose(np.asarray(ps.trace_torque[i]),
                                   np.asarray(ps1.trace_torque), rtol=1e-3, atol=0.05)
        np.testing.assert_array_equal(np.asarray(ps.trace_stance[i]),
                                      np.asarray(ps1.trace_stance))
    # the candidates differ far more than the batch and the single rollouts do
    assert float(jnp.abs(final.xpos[0] - final.xpos[1]).max()) > 1e-2
    assert float(jnp.abs(ps.trace_torque).max()) > 10.0
    n = len(TRACES)
    p2 = batch(1)
    states2 = initial_world_states(model, info, p2)
    final2, _, _, _ = batched(p2, states2, initial_policy_states(s, model, states2,
                                                                 record=NREC))
    assert len(TRACES) == n  # new parameter values: no retrace
    assert float(jnp.abs(final2.xpos - final.xpos).max()) > 1e-2


def test_trace_of_a_continued_rollout(world, runner, candidates):
    s, single = runner
    model, info = world.model, world.info
    p = jax.tree_util.tree_map(lambda x: x[0], candidates[0](0))
    s0 = initial_world_state(model, info, p)
    ps0 = initial_policy_state(s, model, s0, record=NREC)
    # NSTEPS + NSTEPS steps with a 2 NSTEPS trace: continuing writes after the first part
    f1, _, ps1, last = single(p, s0, ps0, zero_info(model))
    assert int(ps1.step) == NSTEPS
    np.testing.assert_array_equal(np.asarray(ps1.trace_index[NSTEPS:]), -1)
    f2, (traj, _), ps2, _ = single(p, f1, ps1, last)
    assert int(ps2.step) == NREC
    np.testing.assert_array_equal(np.asarray(ps2.trace_index), 0)
    assert set(np.asarray(ps2.trace_stance).tolist()) <= {0, 1}
    # the trace's COM of step k is the COM of the state that step acted on
    m = np.asarray(model.body_mass)[:s.layout.nchar]
    com_ref = np.einsum("b,tbi->ti", m / m.sum(), np.asarray(traj.xpos)[:, :s.layout.nchar])
    np.testing.assert_allclose(np.asarray(ps2.trace_com)[NSTEPS + 1:], com_ref[:-1], atol=1e-5)
    assert isinstance(ps2, PolicyState) and isinstance(last, StepInfo)


# ------------------------------------------------------ the batched pass-1 query


def test_pass_one_query_batched_equals_per_world(world):
    """`pass_one_impulses` under vmap (one batch-last solve, as `step_batch` runs it)
    against the plain per-world query `solve_impulses`, world by world: the same impulses
    to float32 round-off, with a per-world model field (contact friction), a control
    with per-world targets and shared gains, and per-world warm starts. The vmapped query
    does run batch-last: its Jacobians are one (R+1, 12, B) array (`sim.solver`), which
    `jax.vmap(solve_impulses)` (batch first) does not have."""
    model, b = world.model, 4
    nrows, nang = model.topo.nrows, model.topo.nang
    r = np.random.default_rng(3)
    fr = jnp.asarray(np.asarray(model.cp_friction)[None] * r.uniform(0.3, 1.2, (b, 1)),
                     jnp.float32)
    mb = replace(model, cp_friction=fr)
    maxes = batch_axes(model, ("cp_friction",))
    st = jax.tree_util.tree_map(lambda x: jnp.stack([x] * b), world.state)
    st = replace(st, vel=st.vel + jnp.asarray(r.normal(0, 0.3, st.vel.shape), jnp.float32),
                 angvel=st.angvel + jnp.asarray(r.normal(0, 1.0, st.angvel.shape),
                                                jnp.float32),
                 lam=jnp.asarray(r.normal(0, 0.05, (b, nrows)), jnp.float32))
    targets = jnp.asarray(np.asarray(world.q[6:])[None] + r.normal(0, 0.2, (b, nang)),
                          jnp.float32)
    ctrl = replace(hold_control(model, world.q[6:]), target=targets)
    caxes = replace(jax.tree_util.tree_map(lambda _: None, hold_control(model, world.q[6:])),
                    target=0)
    query = lambda m, s, c: pass_one_impulses(m, s, c)
    batched = jax.vmap(query, in_axes=(maxes, 0, caxes))
    lam = np.asarray(jit(batched)(mb, st, ctrl))
    single = jit(solve_impulses)
    for i in range(b):
        pick = lambda x, i=i: x[i]
        want = np.asarray(single(replace(model, cp_friction=fr[i]),
                                 jax.tree_util.tree_map(pick, st),
                                 replace(ctrl, target=targets[i])))
        assert np.abs(want).max() > 1.0  # contacts and motors carry real impulses
        np.testing.assert_allclose(lam[i], want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    assert np.abs(lam[0] - lam[1]).max() > 1e-3  # the worlds differ
    sig = f"f32[{nrows + 1},12,{b}]"
    assert sig in str(jax.make_jaxpr(batched)(mb, st, ctrl))
    plain = jax.vmap(solve_impulses, in_axes=(maxes, 0, caxes))
    assert sig not in str(jax.make_jaxpr(plain)(mb, st, ctrl))


@pytest.mark.slow  # a regression guard (never reproduced): two controlled-batch compiles
def test_record_zero_under_vmap(world, candidates):
    """`initial_policy_state(..., record=0)` vmapped (`initial_policy_states`) and a batched
    controlled rollout from it: empty traces (B, 0), the step count kept, and the same
    motion as with a trace (the trace does not act on the dynamics)."""
    s = make_structure(world.info, "T")
    batch, batched = candidates
    model, info = world.model, world.info
    p = batch(0)
    states = initial_world_states(model, info, p)
    ps0 = initial_policy_states(s, model, states, record=0)
    single0 = jax.vmap(lambda x: initial_policy_state(s, model, x))(states)
    for ps in (ps0, single0):
        assert ps.trace_index.shape == (3, 0) and ps.trace_torque.shape == (3, 0, 3)
    final0, _, ps, _ = batched(p, states, ps0)
    assert ps.trace_index.shape == (3, 0)
    np.testing.assert_array_equal(np.asarray(ps.step), NSTEPS)
    final, _, psr, _ = batched(p, states, initial_policy_states(s, model, states, record=NREC))
    np.testing.assert_array_equal(np.asarray(final0.xpos), np.asarray(final.xpos))
    np.testing.assert_array_equal(np.asarray(ps.lam), np.asarray(psr.lam))


@pytest.mark.slow  # two gradient compiles of the solve (about 35 s of CPU under load)
def test_pass_one_query_gradients_under_vmap(world):
    """Reverse mode through the batched query (custom_vmap alone has none): grad of a
    vmapped `pass_one_impulses` and a vmapped grad of it equal the same derivatives of
    the plain `solve_impulses` (measured bit-equal), with respect to the motor targets."""
    model, b = world.model, 2
    st = jax.tree_util.tree_map(lambda x: jnp.stack([x] * b), world.state)
    c = hold_control(model, world.q[6:])
    tg = jnp.stack([world.q[6:]] * b) + jnp.asarray([[0.1], [-0.05]], jnp.float32)

    def loss(f, t, s):
        return jnp.sum(f(model, s, replace(c, target=t)) ** 2)

    def grad_of_vmap(f):
        return jit(jax.grad(lambda t: jnp.sum(jax.vmap(lambda ti, si: loss(f, ti, si))(t, st))))

    want = np.asarray(grad_of_vmap(solve_impulses)(tg))
    assert np.abs(want).max() > 1.0
    got = np.asarray(grad_of_vmap(pass_one_impulses)(tg))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
    per = np.asarray(jit(jax.vmap(jax.grad(lambda t, s: loss(pass_one_impulses, t, s))))(tg, st))
    np.testing.assert_allclose(per, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
