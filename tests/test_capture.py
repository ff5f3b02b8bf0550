"""Controller capture (inference.capture, inference.capture_objective, app.capture):
the parameter encoding and the prior of eq. 5.27, the CMA-ES batch driver on a known
problem, the refinement transforms, the chunked objective against a plain rollout of the
same controller, and (slow) a capture end to end through the command line."""

import json
import math

import numpy as np
import pytest

from physcap_jax.body.models import get_body_model
from physcap_jax.control.params import default_params, make_structure
from physcap_jax.inference import capture as cap
from physcap_jax.inference.capture import (
    Candidate,
    CaptureSettings,
    Codec,
    contact_events,
    contact_structure,
    host_params,
    loop_structure,
    prior_penalty,
)

BODY = get_body_model("vondrak18")


def _structure(m=3, kinds=None):
    return make_structure(BODY, kinds or ("time",) * m, stance="auto")


def _params(st):
    q0 = np.zeros(BODY.ndof)
    q0[2] = 1.0
    return host_params(default_params(st, q0, alpha=0.1, softness=1e-4, duration=0.25))


def test_codec_round_trip_and_ranges():
    st = _structure()
    p = _params(st)
    lay = st.layout
    codec = Codec((1, 2), False, st.ntarget, lay.ngroups, lay.ndof, (0.1,) * st.ntarget)
    v = codec.values(p)
    assert v.shape == (codec.size,) and codec.scale().shape == (codec.size,)
    rng = np.random.default_rng(0)
    v2 = v + 0.01 * rng.standard_normal(v.size)
    p2 = codec.apply(p, v2, clip=False)
    np.testing.assert_allclose(codec.values(p2), v2, rtol=1e-12, atol=1e-12)
    assert np.array_equal(p2["target"][0], p["target"][0])  # state 0 not optimised
    # clipping: alpha below its range, a negative duration
    v3 = v2.copy()
    nt, g = st.ntarget, lay.ngroups
    v3[nt + 3] = -1.0
    v3[codec.block - 1] = -0.5
    p3 = codec.apply(p, v3)
    assert p3["alpha"][1][0] == cap.ALPHA_RANGE[0] and p3["duration"][1] == 0.02
    # with q0, qdot0
    c0 = Codec((0,), True, st.ntarget, lay.ngroups, lay.ndof, (0.1,) * st.ntarget)
    assert c0.size == c0.block + 2 * lay.ndof
    del g


def test_prior_penalty_is_linear_outside_the_uniform_priors():
    st = _structure(1)
    lay = st.layout
    codec = Codec((0,), False, st.ntarget, lay.ngroups, lay.ndof, (0.1,) * st.ntarget)
    v = codec.values(_params(st))
    assert prior_penalty(codec, v) == 0.0  # alpha 0.1, softness 1e-4, phi 0.25, 0 balance
    nt, g = st.ntarget, lay.ngroups
    w = v.copy()
    w[nt + 3] = 0.5  # alpha 0.3 over its upper bound 0.2 (eq. 5.20)
    w[nt + 3 + 2 * g + 2] = -0.25  # vartheta_3 0.25 below 0 (eq. 5.25)
    w[codec.block - 1] = 1.5  # phi 0.5 over 1.0 (eq. 5.22)
    assert prior_penalty(codec, w) == pytest.approx(0.3 + 0.25 + 0.5)
    box = (np.full(nt, -0.1), np.full(nt, 0.1))
    w2 = v.copy()
    w2[:nt] = 0.0
    w2[0] = 0.3
    assert prior_penalty(codec, w2, box) == pytest.approx(0.2)


def test_batch_op_minimises_a_known_function(monkeypatch):
    """The CMA-ES driver (one pycma instance per job, every generation one batch) finds
    the minimum of a quadratic in the targets: the simulator replaced by the function."""
    st = _structure(2)
    lay = st.layout
    p = _params(st)
    rng = np.random.default_rng(1)
    goal = rng.uniform(-0.3, 0.3, st.ntarget)
    calls = []

    def fake(problem, structure, plist, n_obs, batch=None):
        calls.append(len(plist))
        e = np.array([float(np.sum((q["target"][1] - goal) ** 2)) for q in plist])
        z = np.zeros(len(plist))
        return {"like": e, "stability": z, "contact": z, "torque": z,
                "failed": np.zeros(len(plist), bool), "energy": e}

    monkeypatch.setattr(cap, "evaluate", fake)
    s = CaptureSettings(seeds=2, population=16, generations=150, sigma=1.0)
    problem = cap.Problem(None, None, None, 1, 120.0, s, None, (0.1,) * st.ntarget)
    codec = Codec((1,), False, st.ntarget, lay.ngroups, lay.ndof, (0.1,) * st.ntarget)
    start = Candidate(st, p, math.inf, {}, 2)
    jobs = [(st, start, codec, k) for k in range(2)]
    best = cap.batch_op(problem, jobs, 10)
    e0 = float(np.sum((p["target"][1] - goal) ** 2))
    assert calls == [32] * 150  # both jobs' candidates in one batch per generation
    for b in best:
        assert b.energy < 1e-2 * e0
        np.testing.assert_allclose(b.params["target"][1], goal, atol=0.02)


def test_robust_choice_prefers_what_holds_under_perturbation(monkeypatch):
    """A candidate whose E is low only at its exact initial velocity (a stumble that
    happened not to happen) loses to one whose E holds when the velocity is perturbed;
    without the check (robust=0) the lowest E as evaluated wins. Every distinct
    candidate gets the same perturbations, evaluated with the given batch size."""
    st = _structure(2)
    p = _params(st)
    sharp = dict(p, target=p["target"] + 0.1)  # E 0 at qdot0 exactly, else 50
    smooth = dict(p, target=p["target"] - 0.1)  # E 1 + |dqdot0|
    calls, seen = [], []

    def fake(problem, structure, plist, n_obs, batch=None):
        calls.append((len(plist), batch))
        e = []
        for q in plist:
            dq = np.asarray(q["qdot0"]) - p["qdot0"]
            seen.append(dq)
            if q["target"][0, 0] > p["target"][0, 0]:
                e.append(0.0 if not np.any(dq) else 50.0)
            else:
                e.append(1.0 + float(np.linalg.norm(dq)))
        e = np.asarray(e)
        z = np.zeros(len(e))
        return {"like": e, "stability": z, "contact": z, "torque": z,
                "failed": np.zeros(len(e), bool), "energy": e}

    monkeypatch.setattr(cap, "evaluate", fake)
    s = CaptureSettings(robust=5, robust_noise=1e-3)
    problem = cap.Problem(None, None, None, 1, 120.0, s)
    a = Candidate(st, sharp, 0.0, {"prior": 0.0}, 2)
    b = Candidate(st, smooth, 1.0, {"prior": 0.0}, 2)
    best, log = cap.robust_choice(problem, [a, b, a], 10, 4, seed=3)
    assert best.params is smooth and best.robust is not None
    assert calls == [(10, 4)]  # evaluate splits it (test_evaluate_runs_batches_of_batch)
    assert len(log) == 2 and log[0]["perturbed_mean"] == 50.0
    assert 1.0 < log[1]["perturbed_mean"] < 1.0 + 1e-2
    np.testing.assert_array_equal(np.stack(seen[:5]), np.stack(seen[5:]))  # same noise
    assert 1e-4 < float(np.std(np.stack(seen))) < 1e-2
    best0, log0 = cap.robust_choice(problem.__class__(None, None, None, 1, 120.0,
                                                      CaptureSettings(robust=0)),
                                    [a, b], 10, 4, seed=3)
    assert best0.params is sharp and log0 == []


def test_evaluate_runs_batches_of_batch(monkeypatch):
    """More candidates than `batch`: simulated in batches of exactly `batch` (the last
    padded with copies of its first), the terms of all candidates in order."""
    st = _structure(2)
    p = _params(st)
    plist = [dict(p, target=p["target"] + 0.01 * i) for i in range(10)]
    sizes = []

    def fake_run_window(structure, model, info, params, *args):
        t = np.asarray(params.target)[:, 0, 0]
        sizes.append(len(t))
        z = np.zeros(len(t))
        return {"like": t, "stability": z, "contact": z, "torque": z,
                "failed": np.zeros(len(t), bool), "energy": t}

    monkeypatch.setattr(cap, "run_window", fake_run_window)
    problem = cap.Problem(None, None, None, 1, 120.0, CaptureSettings())
    out = cap.evaluate(problem, st, plist, 10, batch=4)
    assert sizes == [4, 4, 4] and problem.evaluations == 10
    want = np.float32(p["target"][0, 0]) + np.float32(0.01) * np.arange(10, dtype=np.float32)
    np.testing.assert_allclose(out["energy"], want, rtol=1e-6)
    one = cap.evaluate(problem, st, plist[:3], 10, batch=4)
    assert sizes[-1] == 4 and len(one["energy"]) == 3


def test_contact_transitions_and_loop():
    st = _structure(4)
    p = _params(st)
    p["duration"][:] = [0.3, 0.3, 0.3, 1e4]
    fps = 100.0
    feet = np.zeros((120, 2), bool)
    feet[31:, 0] = True  # right foot down at 0.31 s: near the first transition (0.3 s)
    feet[45:, 1] = True  # left at 0.45 s: two events within 0.2 s of 0.6 s? no: 0.15 away
    ev = contact_events(feet, fps)
    assert ev == [(0.31, "right"), (0.45, "left")]
    st2, changed = contact_structure(st, p, 4, ev, 0.2)
    # t = 0.3: both events are within 0.2 s -> ambiguous, kept on time; t = 0.6: only the
    # left one (0.15 s away) -> "left"; t = 0.9: none
    assert changed == [1] and st2.kinds == ("time", "left", "time", "time")
    # loop: state 3 repeats state 1's action -> the chain 0, 1, 2 loops back to 1
    p["target"][3] = p["target"][1] + 0.01
    p["target"][2] = p["target"][1] + 0.5
    p["target"][0] = p["target"][1] - 0.5
    st3, p3, k = loop_structure(st, p, 4)
    assert k == 1 and st3.nstates == 3 and st3.loop == 1
    assert p3["target"].shape[0] == 3 and p3["duration"].shape == (3,)
    p["target"][3] = p["target"][1] + 0.5
    assert loop_structure(st, p, 4) is None


@pytest.fixture(scope="module")
def window_world():
    """A body dropped from 3 cm in a world with the controller's rows, one 2-state
    controller (the feet land during the first state)."""
    from physcap_jax.app.controller import WorldSpec, controller_file, controller_world
    from physcap_jax.control.presets import stance_pose

    st = _structure(2)
    q0 = np.asarray(stance_pose(BODY), float)
    q0[2] += 0.03
    params = default_params(st, q0, alpha=0.1, softness=1e-4, duration=0.15)
    cf = controller_file(st, params, WorldSpec())
    model, info = controller_world(cf)
    return st, host_params(params), model, info


def test_window_objective_matches_a_plain_rollout(window_world):
    """E_like, E_stability, E_torque and E_contact of `run_window` (chunks of K frames,
    padded) equal the same sums computed from one `sim.step.rollout` of the controller."""
    import jax

    from physcap_jax.control.policy import (
        controller_policy,
        initial_policy_state,
        initial_world_state,
    )
    from physcap_jax.inference.capture_objective import (
        CONTACT_PENALTY,
        contact_groups,
        part_markers_np,
        run_window,
    )
    from physcap_jax.sim.step import rollout

    st, hp, model, info = window_world
    steps, n_obs, n_tail, chunk = 2, 10, 2, 4
    nchar = st.layout.nchar
    rng = np.random.default_rng(3)
    p2 = {k: np.array(v) for k, v in hp.items()}
    # a second candidate whose landing is not near a contact switch: the batched window
    # program and the single rollout below round differently, and for some perturbations
    # the landing amplifies that to 1e-3 in E_stability (seen with seeds 3 and 4); with
    # this one the two agree to 4e-7 (the bookkeeping is what is tested)
    noise = np.random.default_rng(7).standard_normal(p2["target"].shape)
    p2["target"] = p2["target"] + 0.05 * noise
    cands = [hp, p2]
    ref = rng.normal(0, 0.02, (n_obs, 3 * nchar, 3)) + part_markers_np(
        np.zeros((1, nchar, 3)) + np.array([0, 0, 1.0]), np.tile([1.0, 0, 0, 0], (1, nchar, 1)),
        nchar)
    out = run_window(st, model, info, cap.stack_params(cands), ref, n_obs, n_tail, steps,
                     chunk)
    policy = controller_policy(st)
    m0 = model.topo.motor_row_start
    for j, hp_j in enumerate(cands):
        prm = cap.stack_params([hp_j])
        prm = jax.tree_util.tree_map(lambda x: x[0], prm)
        s0 = initial_world_state(model, info, prm)
        nst = (n_obs + n_tail) * steps
        ps0 = initial_policy_state(st, model, s0, record=nst)
        _, (states, infos), ps, _ = rollout(model, s0, None, nst, policy=policy,
                                            params=prm, policy_state=ps0)
        # E_contact by hand: grouped support and FSM state at every frame's last step
        ends = np.arange(steps - 1, nst, steps)
        sup = np.asarray(infos.supported)[ends]
        grp = np.stack([sup[:, list(g)].any(1) for g in contact_groups(st.layout)], 1)
        idx = np.asarray(ps.trace_index)[ends]
        pen, changes, seen_changes, prev_i = 0.0, 0, 0, 0
        for f in range(len(ends)):
            changed = f > 0 and bool(np.any(grp[f] != grp[f - 1]))
            assert out["changed"][j, f] == changed, f
            seen_changes += changed
            if idx[f] != prev_i:
                pen += CONTACT_PENALTY if changes > 1 else 0.0
                changes = 0
            changes += changed
            prev_i = idx[f]
        assert seen_changes >= 1 and idx[-1] == 1  # the feet landed; state 1 reached
        assert out["contact"][j] == pen
        xp = np.asarray(states.xpos)[steps - 1::steps]
        xq = np.asarray(states.xquat)[steps - 1::steps]
        mk = part_markers_np(xp, xq, nchar)
        like = np.sum((mk[:n_obs] - ref) ** 2)
        stab = np.sum((mk[n_obs:] - ref[-1]) ** 2)
        lam = np.asarray(states.lam)[steps - 1::steps][:n_obs, m0:m0 + st.layout.nang]
        torque = math.sqrt(np.sum((lam / float(model.dt)) ** 2))
        assert out["like"][j] == pytest.approx(like, rel=1e-4)
        assert out["stability"][j] == pytest.approx(stab, rel=1e-4)
        assert out["torque"][j] == pytest.approx(torque, rel=1e-3)
        assert not out["failed"][j]
    assert out["like"][0] != out["like"][1]


@pytest.mark.slow
def test_capture_end_to_end(tmp_path):
    """`physcap capture --mocap` on a short walk clip: every output, the controller
    replays to the same motion, the motion follows the clip, a bad resume is refused."""
    from physcap_jax.cli.main import main
    from physcap_jax.mocap.pca import fit_pca, save_space

    clip = "../shared/data/mocap/cmu/02_01.bvh"
    out = tmp_path / "cap"
    # a PCA prior (eq. 5.12) fitted to poses around the rest pose
    rng = np.random.default_rng(0)
    save_space(tmp_path / "space.npz", fit_pca(0.2 * rng.standard_normal((60, BODY.nang)),
                                               variance=0.6, root="none"))
    argv = ["capture", "--mocap", clip, "--out", str(out), "--frames", "0:25",
            "--prior", str(tmp_path / "space.npz"),
            "--stage-frames", "12", "--seeds", "1", "--population", "8",
            "--generations", "3", "--no-preview", "--no-progress"]
    assert main(argv) == 0
    for f in ("controller.json", "motion.npz", "capture.json", "objective.png", "plot.png",
              "capture.ckpt"):
        assert (out / f).is_file(), f
    rep = json.loads((out / "capture.json").read_text())
    assert rep["errors"]["frames_compared"] == 25
    assert 1 <= rep["prior"]["components"] < BODY.nang
    ctrl = json.loads((out / "controller.json").read_text())
    assert "pca" in ctrl["encoding"]
    assert len(ctrl["states"][0]["target"]) == rep["prior"]["components"]
    assert rep["errors"]["mean_joint_error_mm"] < 150.0
    # the replay gives what the optimiser saw: E_like recomputed from motion.npz
    assert rep["errors"]["replay_like"] == pytest.approx(rep["objective"]["like"], rel=0.05)
    assert len(rep["stages"]) == 2
    assert all(st["robust_energy"] is not None for st in rep["stages"])
    with np.load(out / "motion.npz") as z:
        joints = z["joints"]
    assert main(["replay", str(out / "controller.json"), "--out", str(tmp_path / "r"),
                 "--seconds", str(24 / 120.0), "--fps", "120", "--no-preview",
                 "--no-plot", "--no-progress"]) == 0
    with np.load(tmp_path / "r" / "motion.npz") as z:
        np.testing.assert_array_equal(z["joints"], joints)
    # resume with other settings: refused, nothing overwritten
    before = (out / "capture.json").read_bytes()
    assert main(argv[:-4] + ["--generations", "4", "--resume", "--no-preview",
                             "--no-progress"]) == 2
    assert (out / "capture.json").read_bytes() == before


@pytest.mark.slow
def test_capture_from_silhouettes_end_to_end(tmp_path):
    """`physcap capture CAPTURE` on a tiny synthetic capture of a standing body (hard
    masks of the soft rasterizer, one side view): the outputs, errors against truth.npz,
    the image objective reported per stage."""
    import jax.numpy as jnp

    from physcap_jax.body.kinematics import Kinematics
    from physcap_jax.cli.main import main
    from physcap_jax.control.presets import stance_pose
    from physcap_jax.io.camera import Camera
    from physcap_jax.io.capture import write_capture
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    W, H = 48, 32
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    c = np.array([0.0, -5.0, 0.9])
    K = np.array([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]])
    cam = Camera(W, H, K, R, -R @ c, np.zeros(5))
    kin = Kinematics(BODY)
    q = np.asarray(stance_pose(BODY), float)
    qs = np.tile(q, (7, 1))
    masks = np.asarray(Rasterizer(BODY).masks_from_q(jnp.asarray(qs, jnp.float32),
                                                     stack_cameras([cam]), hard=True))
    masks = (masks[:, 0] > 0.5).astype(np.uint8)[None]
    pos, mats = kin.forward_np(qs)
    joints = pos[:, kin.markers_part] + np.einsum("tkij,kj->tki", mats[:, kin.markers_part],
                                                  kin.markers_local)
    d = tmp_path / "capture"
    write_capture(d, [cam], masks, 30.0, joints[0], joints, 30.0)
    out = tmp_path / "cap"
    assert main(["capture", str(d), "--out", str(out), "--stage-frames", "3", "--seeds", "1",
                 "--population", "8", "--generations", "2", "--no-preview",
                 "--no-progress"]) == 0
    rep = json.loads((out / "capture.json").read_text())
    assert rep["kind"] == "images" and rep["errors"]["frames_compared"] == 7
    assert rep["errors"]["mean_joint_error_mm"] < 150.0  # a standing body stays near
    assert 0 <= rep["stages"][-1]["terms"]["like"] < 2.0 * 6  # <= 2 per view and frame
    assert (out / "controller.json").is_file() and (out / "motion.npz").is_file()


def test_capture_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    from physcap_jax.cli.main import main

    out = tmp_path / "out"
    for argv, msg in (
            (["capture", "--out", str(out)], "give a CAPTURE directory or --mocap"),
            (["capture", str(tmp_path), "--mocap", "x.bvh", "--out", str(out)],
             "one of them"),
            (["capture", "--mocap", str(tmp_path / "no.bvh"), "--out", str(out)],
             "file not found"),
            (["capture", str(tmp_path / "nodir"), "--out", str(out)],
             "not a capture directory"),
            (["capture", "--mocap", "../shared/data/mocap/cmu/02_01.bvh", "--out", str(out),
              "--population", "3"], "--population: must be >= 4"),
            (["capture", "--mocap", "../shared/data/mocap/cmu/02_01.bvh", "--out", str(out),
              "--frames", "5:2"], "--frames"),
            (["capture", "--mocap", "../shared/data/mocap/cmu/02_01.bvh", "--out", str(out),
              "--resume"], "no checkpoint to resume from"),
            (["capture", "--mocap", "../shared/data/mocap/cmu/02_01.bvh", "--out", str(out),
              "--prior", "swim"], "--prior swim: not a bundled pose space"),
            (["capture", "--mocap", "../shared/data/mocap/cmu/02_01.bvh", "--out", str(out),
              "--prior", str(tmp_path / "walk.npz")], "--prior: file not found"),
            (["capture", "--mocap", "../shared/data/mocap/cmu/02_01.bvh", "--out", str(out),
              "--prior", "a.bvh,b.bvh"], "a.bvh: --prior: training clip not found")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
        assert not out.exists()
    # a capture directory without init.json: the message says how to make one
    from physcap_jax.io.camera import Camera
    from physcap_jax.io.capture import write_capture

    cam = Camera.look_at([0, -6, 1.0], [0, 0, 0.9], 16, 12, fov_x_deg=40.0)
    d = tmp_path / "cap"
    write_capture(d, [cam], np.zeros((1, 3, 12, 16), np.uint8), 30.0, np.zeros((15, 3)))
    assert main(["capture", str(d), "--out", str(out), "--new-state-target", "reference"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--new-state-target reference: silhouettes" in err[0], err
    assert not out.exists()
    (d / "init.json").unlink()
    assert main(["capture", str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "init.json: file not found" in err[0] and "render" in err[0]
    assert not out.exists()


SPLIT_SCRIPT = """
from physcap_jax.sim.parallel import use_cpu_cores
assert use_cpu_cores(2) == 2
import jax
import numpy as np
from physcap_jax.app.controller import WorldSpec, controller_file, controller_world
from physcap_jax.body.models import get_body_model
from physcap_jax.control.params import default_params, make_structure
from physcap_jax.control.presets import stance_pose
from physcap_jax.inference.capture import host_params, stack_params
from physcap_jax.inference.capture_objective import part_markers_np, run_window
assert jax.local_device_count() == 2
body = get_body_model("vondrak18")
st = make_structure(body, ("time", "time"), stance="auto")
q0 = np.asarray(stance_pose(body), float)
q0[2] += 0.03
params = default_params(st, q0, alpha=0.1, softness=1e-4, duration=0.05)
model, info = controller_world(controller_file(st, params, WorldSpec()))
hp = host_params(params)
rng = np.random.default_rng(0)
cands = []
for _ in range(4):
    p = {k: np.array(v) for k, v in hp.items()}
    p["target"] = p["target"] + 0.1 * rng.standard_normal(p["target"].shape)
    cands.append(p)
n = st.layout.nchar
ref = rng.normal(0, 0.02, (6, 3 * n, 3)) + part_markers_np(
    np.zeros((1, n, 3)) + np.array([0, 0, 1.0]), np.tile([1.0, 0, 0, 0], (1, n, 1)), n)
a = run_window(st, model, info, stack_params(cands), ref, 6, 2, 2, 4, split=True)
b = run_window(st, model, info, stack_params(cands), ref, 6, 2, 2, 4, split=False)
for k in ("contact", "failed", "changed"):
    assert np.array_equal(a[k], b[k]), (k, a[k], b[k])
for k in ("like", "stability", "torque", "energy"):  # batches of 2 and 4: round-off
    np.testing.assert_allclose(a[k], b[k], rtol=1e-5, err_msg=k)
assert len(set(np.round(a["like"], 3))) == 4  # four different candidates
print("OK")
"""


@pytest.mark.slow  # 47 s (a subprocess, two compiles); the default suite's rollout and
# policy-rollout splits (test_sim_parallel, test_sim_policy) cover the shard_map mechanism
def test_window_objective_split_over_two_cpu_devices_is_the_same():
    """`run_window` with the batch split over two CPU devices (the `physcap` command's
    default on a 2-core machine) gives the same terms as one device, to float32
    round-off (XLA compiles a batch of 2 per device, of 4 on one). In a subprocess:
    the device count is fixed when JAX starts."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", SPLIT_SCRIPT], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("OK")


def test_prior_auto_keeps_the_lowest_objective_and_resumes(tmp_path, monkeypatch):
    """`--prior auto` (app.capture._run): one capture per space into DIR/prior_auto/<name>/,
    the lowest objective (the perturbed mean where it ran) copied into DIR; on --resume a
    finished one is not run again. The captures themselves are replaced by a stand-in."""
    from physcap_jax.app import capture as app

    scores = {"none": (5.0, 6.0), "walk": (4.0, 9.0), "jump": (7.0, 5.5)}  # (E, robust)
    runs = []

    def fake(sub, s, out, ckpt, resume, progress, preview, space):
        name = out.name
        runs.append((name, resume, space is None))
        out.mkdir(parents=True, exist_ok=True)
        ckpt.write_bytes(b"x")
        for f in app._WINNER_FILES:
            (out / f).write_text(name)
        e, r = scores[name]
        rep = {"objective": {"energy": e}, "robust_energy": r, "structure": {"states": 1},
               "timings": {"total_s": 10.0},
               "errors": {}, "outputs": ["controller.json", "motion.npz", "capture.json"]}
        (out / "capture.json").write_text(json.dumps(rep))
        return rep

    monkeypatch.setattr(app, "_capture", fake)
    spaces = [("none", None), ("walk", object()), ("jump", object())]
    out = tmp_path / "cap"
    rep = app._run(None, None, out, out / "capture.ckpt", False, False, False, spaces)
    assert [r[0] for r in runs] == ["none", "walk", "jump"]
    assert rep["prior_auto"]["chosen"] == "jump"  # lowest perturbed mean, not lowest E
    assert rep["timings"]["total_s"] == 30.0 and rep["timings"]["chosen_total_s"] == 10.0
    assert (out / "controller.json").read_text() == "jump"
    assert json.loads((out / "capture.json").read_text())["prior_auto"]["chosen"] == "jump"
    assert not (out / "prior_auto" / "walk" / "capture.ckpt").exists()  # finished
    # resume: walk was interrupted (its checkpoint is there), the others finished
    (out / "prior_auto" / "walk" / "capture.ckpt").write_bytes(b"x")
    runs.clear()
    app._run(None, None, out, out / "capture.ckpt", True, False, False, spaces)
    assert runs == [("walk", True, False)]
