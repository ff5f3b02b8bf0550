"""physcap replay / push-test and controllers in scene files: a replay is bit-identical
to itself and to `simulate` with `controller: {file: ...}`, an environment file changes
the world, a non-finite replay keeps what came before, the push search finds known
thresholds with one batch per round, and bad input is one line with exit status 2."""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.app.controller import (
    WorldSpec,
    controller_file,
    controller_from_file,
    facing_direction,
    push_directions,
)
from physcap_jax.app.pushtest import push_test
from physcap_jax.app.replay import parse_push, replay
from physcap_jax.cli.main import main
from physcap_jax.control.params import default_params, make_structure
from physcap_jax.io.controller import load_controller, save_controller
from physcap_jax.sim.model import SolverOptions
from physcap_jax.sim.setup import standing_world

SECONDS = 0.25  # 30 steps: enough to see pushes, friction and blow-ups


@pytest.fixture(scope="module")
def stand_file(tmp_path_factory):
    """A one-state controller holding the rest pose (root rows and motors on)."""
    w = standing_world(options=SolverOptions(root_motor=True))
    st = make_structure(w.info, kinds=("time",), stance="auto")
    p = default_params(st, jnp.asarray(w.q), alpha=0.2, softness=1e-4, root_alpha=0.2)
    path = tmp_path_factory.mktemp("ctl") / "stand.json"
    save_controller(path, controller_file(st, p, WorldSpec(), names=["stand"]))
    return path


def _motion(d):
    with np.load(d / "motion.npz") as z:
        return {k: z[k] for k in z.files}


def test_file_round_trip_gives_the_same_params(stand_file):
    cf = load_controller(stand_file)
    st, p = controller_from_file(cf)
    cf2 = controller_file(st, p, WorldSpec(), names=["stand"], source=str(stand_file))
    assert cf2 == cf


def test_replay_is_bit_identical_and_matches_simulate(stand_file, tmp_path):
    a = replay(stand_file, tmp_path / "a", seconds=SECONDS, preview=False, progress=False)
    b = replay(stand_file, tmp_path / "b", seconds=SECONDS, preview=False, progress=False)
    ma, mb = _motion(tmp_path / "a"), _motion(tmp_path / "b")
    assert a["incomplete"] is None and a["frames"] == 31 and b["frames"] == 31
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
    assert set(ma) >= {"controller_state", "stance", "root_torque", "contact", "com", "grf",
                       "torque", "joints", "q"}
    scene = tmp_path / "scene.yaml"
    scene.write_text(f"duration: {SECONDS}\ncontroller: {{file: {stand_file}}}\n")
    assert main(["simulate", str(scene), "--out", str(tmp_path / "s"), "--no-preview",
                 "--no-progress"]) == 0
    ms = _motion(tmp_path / "s")
    for k in ma:
        np.testing.assert_array_equal(ma[k], ms[k], err_msg=k)


def test_env_and_push_change_the_world(stand_file, tmp_path):
    base = replay(stand_file, tmp_path / "a", seconds=SECONDS, preview=False, progress=False)
    pushed = replay(stand_file, tmp_path / "p", seconds=SECONDS, preview=False,
                    progress=False, pushes=[parse_push("0.0,300,front,0.2")])
    assert pushed["pushes"][0]["force"][0] == pytest.approx(-300.0)  # facing +x: backwards
    dx = pushed["final_com"][0] - base["final_com"][0]
    # a free 75 kg body would move 0.12 m back (300 N for 0.2 s, then 0.05 s coasting);
    # standing, the feet hold and the body tips about them
    assert -0.25 < dx < -0.03
    env = tmp_path / "env.yaml"
    env.write_text("environment:\n  ground: {normal: [0, 0, 1], offset: 0.1}\n")
    low = replay(stand_file, tmp_path / "e", seconds=SECONDS, preview=False, progress=False,
                 env=env)
    assert low["final_com"][2] - base["final_com"][2] > 0.05  # the floor is 0.1 m higher


def test_nonfinite_replay_keeps_what_came_before(stand_file, tmp_path):
    cf = load_controller(stand_file)
    wild = dataclasses.replace(cf, qdot0=(0.0,) * 3 + (3e38,) + (0.0,) * (len(cf.qdot0) - 4))
    r = replay(wild, tmp_path / "x", seconds=SECONDS, preview=False, progress=False)
    assert r["incomplete"] is not None
    m = _motion(tmp_path / "x")
    assert bool(m["incomplete"]) and int(m["nonfinite_step"]) == r["incomplete"]
    assert np.isfinite(m["body_pos"]).all() and len(m["time"]) >= 1


def test_push_directions_follow_the_facing(stand_file):
    cf = load_controller(stand_file)
    from physcap_jax.app.controller import controller_world

    _, info = controller_world(cf)
    f = facing_direction(info, np.asarray(cf.q0))
    np.testing.assert_allclose(f, [1, 0, 0], atol=1e-6)
    d = push_directions(f)
    np.testing.assert_allclose(d["front"], [-1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(d["left"], [0, -1, 0], atol=1e-6)  # from its left (+y)
    np.testing.assert_allclose(d["right"], [0, 1, 0], atol=1e-6)


def test_push_search_finds_known_thresholds(stand_file):
    """The search against a survival rule with a known threshold per direction (the
    simulation replaced by the rule): every round is one call with all directions, the
    reported force was tried and survived, and it is within tol of the threshold."""
    cf = load_controller(stand_file)
    thresholds = {"front": 210.0, "rear": 294.0, "left": 37.0, "right": 999.0}
    unit = push_directions([1.0, 0.0, 0.0])
    calls = []

    def rule(cf, forces, seconds, period, duration, log=None):
        calls.append(len(forces))
        ok = []
        for f in forces:
            n = np.linalg.norm(f)
            if n == 0:
                ok.append(True)
                continue
            d = max(unit, key=lambda k: unit[k] @ f / n)
            ok.append(n <= thresholds[d])
        fallen = ~np.array(ok)
        return {"fallen": fallen, "min_head": np.where(fallen, 0.3, 1.6),
                "min_pelvis": np.ones(len(forces)), "progress": np.zeros(len(forces)),
                "head0": 1.6}

    r = push_test(cf, seconds=8, period=4, duration=0.4, max_force=1000, tol=5,
                  candidates=3, simulate=rule)
    assert len(set(calls)) == 1  # one batch size: one compiled program
    for d, t in thresholds.items():
        tried = {f: s for f, s in r["history"][d]}
        assert tried[r[d]] is True and t - 5 <= r[d] <= t + 1e-9
    assert r["rounds"] == len(calls) <= 5


@pytest.mark.parametrize("argv,msg", [
    (["replay", "missing.json", "--out", "{o}"], "missing.json: controller file not found"),
    (["replay", "{c}", "--out", "{o}", "--push", "1,2"], "expected T,FORCE_N,DIRECTION"),
    (["replay", "{c}", "--out", "{o}", "--env", "{bad_env}"], "gravity: unknown key"),
    (["push-test", "{c}", "--out", "{o}", "--directions", "up"], "--directions up"),
    (["replay", "{bad_ctl}", "--out", "{o}"], "states[0].target: must have 37"),
    (["replay", "{c}", "--out", "{o}", "--seconds", "1e6"], "pass --max-duration 1e+06"),
    (["replay", "{c}", "--out", "{o}", "--seconds", "5000", "--max-duration", "4000"],
     "above the limit of 4000 s"),
])
def test_bad_input(stand_file, tmp_path, capsys, argv, msg):
    bad_env = tmp_path / "env.yaml"
    bad_env.write_text("gravity: [0, 0, -1]\n")
    doc = json.loads(stand_file.read_text())
    doc["states"][0]["target"] = [0.0] * 3
    bad_ctl = tmp_path / "bad.json"
    bad_ctl.write_text(json.dumps(doc))
    out = tmp_path / "out"
    argv = [a.format(c=stand_file, o=out, bad_env=bad_env, bad_ctl=bad_ctl) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and "\n" not in err, err
    assert not out.exists()


BUNDLED = __import__("pathlib").Path(__file__).resolve().parents[1] / "configs" / "controllers"


def test_bundled_stand_is_the_preset():
    """configs/controllers/stand.json is what scripts/build_stand.py writes from
    control.presets.stand (regenerating it changes nothing)."""
    from physcap_jax.control.presets import stand

    st, p = stand("vondrak18")
    cf = load_controller(BUNDLED / "stand.json")
    assert controller_file(st, p, WorldSpec(), names=["stand"], source=cf.source) == cf


@pytest.mark.slow
def test_bundled_stand_stands_and_takes_pushes(tmp_path):
    """stand.json stands 10 s and takes 0.4 s torso pushes of 60 N from the front and
    150 N from the left (control/presets.py has the measured limits)."""
    r = replay(BUNDLED / "stand.json", tmp_path / "s", seconds=10.0, preview=False,
               progress=False, pushes=[(2.0, 60.0, "front", 0.4), (6.0, 150.0, "left", 0.4)])
    m = _motion(tmp_path / "s")
    head = m["body_pos"][:, 3, 2]
    assert r["incomplete"] is None and head.min() > 1.4, head.min()
