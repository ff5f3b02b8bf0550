"""Tests of the `physcap` command line: simulate, demo, bench sim (run in-process), the
messages of bad input, evaluate's frame counts, and the compilation cache."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from physcap_jax.app.simulate import demo_scene_path
from physcap_jax.cli.main import main
from physcap_jax.io.motion import load_motion
from physcap_jax.io.scene import PART_NAMES, load_scene

SPEC_BENCH_KEYS = {"name", "batch", "per_s", "unit", "compile_s", "peak_rss_mb", "reference",
                   "reference_per_s", "ratio", "cpu", "isa"}

# vondrak13 standing with hold motors, pushed at the torso, with a free sphere falling
TINY = """
body: vondrak13
duration: 0.1
objects:
  - {shape: sphere, size: [0.1], mass: 2.0, pos: [1.0, 0.0, 0.5]}
controller: {type: hold, passive_after: 0.05}
pushes:
  - {body: torso, force: [0, 100, 0], start: 0.0, duration: 0.05}
"""


def _write(tmp_path, text, name="scene.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One simulate run shared by the tests that inspect its output."""
    tmp = tmp_path_factory.mktemp("tiny")
    scene = _write(tmp, TINY)
    out = tmp / "out"
    rc = main(["simulate", str(scene), "--out", str(out), "--no-progress"])
    return rc, out


def test_simulate_writes_spec_motion(tiny_run, capsys):
    rc, out = tiny_run
    assert rc == 0
    m = load_motion(out / "motion.npz")  # validates the required keys and shapes
    T = 13  # 12 steps of 1/120 s plus the initial state
    B = len(PART_NAMES["vondrak13"])
    assert m["fps"] == pytest.approx(120.0)
    assert m["body_model"] == "vondrak13"
    assert m["joints"].shape == (T, 15, 3)
    assert m["q"].shape == (T, 31)
    assert m["body_pos"].shape == (T, B, 3) and m["body_quat"].shape == (T, B, 4)
    assert m["contact"].shape == (T, B) and m["contact"].dtype == bool
    assert m["com"].shape == (T, 3) and m["grf"].shape == (T, 3)
    assert m["objects_pos"].shape == (T, 1, 3) and m["objects_quat"].shape == (T, 1, 4)
    np.testing.assert_allclose(m["time"], np.arange(T) / 120.0, atol=1e-9)
    # standing: the feet (shins: the lowest parts of vondrak13) touch the ground
    names = PART_NAMES["vondrak13"]
    assert m["contact"][0, names.index("r_shin")] and m["contact"][0, names.index("l_shin")]
    assert not m["contact"][:, names.index("head")].any()
    # the free sphere falls freely: z(t) = z0 - g t^2 / 2 (semi-implicit Euler: + g dt t / 2)
    t = m["time"]
    z = 0.5 - 0.5 * 9.81 * t * (t + 1 / 120.0)
    np.testing.assert_allclose(m["objects_pos"][:, 0, 2], z, atol=2e-4)
    # the character's CoM starts at rest above the feet and the push moves it towards +y
    assert 0.8 < m["com"][0, 2] < 1.1
    assert m["com"][-1, 1] > m["com"][0, 1]
    # q is consistent with the part poses (root position = pelvis CoM)
    np.testing.assert_allclose(m["q"][:, :3], m["body_pos"][:, 0], atol=1e-5)
    # weight is carried by the ground once the body has settled on it
    assert m["grf"][-1, 2] == pytest.approx(75.0 * 9.81, rel=0.3)
    assert (out / "preview.mp4").stat().st_size > 1000


def test_simulate_fps_subsamples(tmp_path):
    scene = _write(tmp_path, "body: none\nduration: 0.1\nobjects:\n"
                             "  - {shape: box, size: [0.2, 0.2, 0.2], pos: [0, 0, 0.1]}\n")
    out = tmp_path / "o"
    assert main(["simulate", str(scene), "--out", str(out), "--fps", "30", "--no-preview",
                 "--no-progress"]) == 0
    m = load_motion(out / "motion.npz")
    assert m["fps"] == 30.0
    assert m["joints"].shape == (4, 0, 3) and m["body_pos"].shape == (4, 0, 3)
    np.testing.assert_allclose(m["time"], [0, 1 / 30, 2 / 30, 3 / 30], atol=1e-9)
    # a box resting on the ground stays there
    np.testing.assert_allclose(m["objects_pos"][:, 0, 2], 0.1, atol=2e-3)
    assert not (out / "preview.mp4").exists()


@pytest.mark.parametrize("text, field", [
    ("body: vondrak13\ninitial: {q: [0, 0, 1]}\n", "initial.q"),
    ("body: vondrak13\nmass: -3\n", "mass"),
    ("controller: {type: bogus}\n", "controller.type"),
    ("body: vondrak13\nduration: 0.1\nbogus: 1\n", "bogus"),
    ("body: none\n", "objects"),
])
def test_bad_scene_exit_2_and_no_output(tmp_path, capsys, text, field):
    scene = _write(tmp_path, text)
    out = tmp_path / "never"
    assert main(["simulate", str(scene), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(scene) in err and field in err
    assert not out.exists()


def test_missing_scene_and_bad_fps(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["simulate", str(tmp_path / "missing.yaml"), "--out", str(out)]) == 2
    assert "missing.yaml" in capsys.readouterr().err
    scene = _write(tmp_path, "body: none\nduration: 0.1\nobjects: [{shape: sphere}]\n")
    assert main(["simulate", str(scene), "--out", str(out), "--fps", "500"]) == 2
    assert "--fps" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit) as e:
        main(["simulate", str(scene), "--fps", "-1"])
    assert e.value.code == 2


def test_nonfinite_simulation_exit_1_and_no_output(tmp_path, capsys):
    # numbers within the scene's bounds (1e9) whose gyroscopic torque, omega x I omega
    # ~ 1e9 * 1e9 * 1e9^2, overflows float32 in the first step
    scene = _write(tmp_path, "body: none\nduration: 0.1\nobjects:\n"
                             "  - {shape: box, size: [1.0e+9, 1.0e+8, 1.0e+7], mass: 1.0e+9,"
                             " pos: [0, 0, 1.0e+8], vel: [1.0e+9, 0, -1.0e+9],"
                             " angvel: [1.0e+9, 1.0e+9, 1.0e+9]}\n")
    out = tmp_path / "never"
    assert main(["simulate", str(scene), "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "non-finite" in err and "step 0" in err
    assert not out.exists()


def test_help_names_formats_and_defaults(capsys):
    for argv in (["--help"], ["simulate", "--help"], ["demo", "--help"],
                 ["bench", "sim", "--help"], ["capture", "--help"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
    text = capsys.readouterr().out
    for word in ("simulate", "demo", "bench", "motion.npz", "preview.mp4", "runs/demo",
                 "1,64,1024,4096", "--json", "passive_after"):
        assert word in text
    # controller capture is offered, with its inputs and outputs named
    assert "    capture " in text
    for word in ("--mocap", "CAPTURE", "controller.json", "capture.json", "--resume"):
        assert word in text


def test_demo_scene_is_bundled_and_valid():
    path = demo_scene_path()
    assert path.is_file()
    scene = load_scene(path)
    assert scene.body == "vondrak18" and scene.controller.type == "hold"
    assert scene.controller.passive_after is not None
    assert scene.pushes and scene.pushes[0].body == "thorax"
    assert len(scene.environment.boxes) >= 2
    # one copy of the demo scene: the packaged one (configs/ holds other examples)
    assert not (Path(__file__).resolve().parents[1] / "configs" / "demo.yaml").exists()


def test_passive_after_parsed_and_round_trips(tmp_path):
    scene = load_scene(_write(tmp_path, "controller: {type: hold, passive_after: 0.5}\n"))
    assert scene.controller.passive_after == 0.5
    assert scene.to_dict()["controller"]["passive_after"] == 0.5
    assert "passive_after" not in load_scene(_write(tmp_path, "{}\n", "b.yaml")).to_dict()[
        "controller"]
    with pytest.raises(ValueError, match="controller.passive_after"):
        load_scene(_write(tmp_path, "controller: {passive_after: -1}\n", "c.yaml"))


def test_bench_sim_json_and_compiler_variants(capsys):
    """The SPEC's JSON rows of `bench sim`, for the XLA defaults and the simulator's tuned
    compiler options (two programs per scene: one run covers both)."""
    rc = main(["bench", "sim", "--batches", "1", "--steps", "5", "--no-peers", "--json",
               "--compiler", "default", "--compiler", "tuned"])
    assert rc == 0
    cap = capsys.readouterr()
    rows = json.loads(cap.out)
    assert [r["compiler"] for r in rows] == ["default"] * 2 + ["tuned"] * 2
    assert [r["name"] for r in rows] == ["vondrak18 passive_fall", "vondrak18 motor_stand"] * 2
    for r in rows:
        assert SPEC_BENCH_KEYS <= set(r)
        assert r["batch"] == 1 and r["unit"] == "steps"
        assert math.isfinite(r["per_s"]) and r["per_s"] > 0
        assert r["compile_s"] > 0 and r["peak_rss_mb"] > 0
        assert r["reference"] is None and r["ratio"] is None
        assert r["nonfinite_worlds"] == 0
    assert "bench sim:" in cap.err  # the summary goes to stderr when stdout is JSON


def test_bench_sim_solver_variants(capsys):
    rc = main(["bench", "sim", "--batches", "1", "--steps", "2", "--no-peers", "--json",
               "--solver", "nsweeps=4,momentum=0", "--solver", "limit_projection=0"])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["solver"] for r in rows] == [{"nsweeps": 4, "momentum": 0.0}] * 2 + [
        {"limit_projection": 0.0}] * 2


@pytest.mark.parametrize("bad", ["sweeps=4", "nsweeps=four", "nsweeps", "warmstart=maybe"])
def test_bench_sim_bad_solver_option(capsys, bad):
    try:  # a syntax error stops argparse (SystemExit 2), a bad key or value the command
        rc = main(["bench", "sim", "--batches", "1", "--no-peers", "--solver", bad])
    except SystemExit as e:
        rc = e.code
    assert rc == 2
    lines = capsys.readouterr().err.strip().splitlines()
    err = lines[-1]  # argparse prints its usage line first; a bad key or value is one line
    assert err.startswith("physcap bench") and ": error: " in err
    assert "--solver" in err and bad.split("=")[0] in err
    if "=" in bad:  # a bad key or value: one line, however long the list of keys grows
        assert len(lines) == 1
    else:  # a syntax error: argparse's usage, then the line
        assert lines[0].startswith("usage: physcap bench sim ")
        assert all(x.startswith(" ") for x in lines[1:-1])


def test_demo_scene_quick(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--scene", "--out", str(out), "--quick", "--no-progress"]) == 0
    m = load_motion(out / "motion.npz")
    assert m["body_model"] == "vondrak18" and m["joints"].shape[1:] == (15, 3)
    assert (out / "preview.mp4").is_file() and (out / "scene.yaml").is_file()
    assert (out / "plot.png").stat().st_size > 10_000
    # pushed towards +y, motors off: it has fallen sideways towards the stairs
    assert m["com"][-1, 1] > 0.3 and m["com"][-1, 2] < 0.8


def test_python_dash_m_is_the_physcap_command():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "physcap_jax", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "usage: physcap" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "physcap_jax", "simulate", "missing.yaml"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "missing.yaml" in bad.stderr


def test_version(capsys):
    from physcap_jax import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"physcap {__version__}"


# ------------------------------------------------------------------ messages and wording


def test_export_nothing_to_write_says_it_once(capsys):
    assert main(["export", "m.npz"]) == 2
    assert capsys.readouterr().err == (
        "physcap export: error: nothing to write: give --bvh, --glb, --mp4 or --out DIR\n")


def test_amc_without_its_asf_names_the_option_not_a_keyword(tmp_path, capsys):
    amc = tmp_path / "07_01.amc"
    amc.write_text(":FULLY-SPECIFIED\n:DEGREES\n1\nroot 0 0 0 0 0 0\n")
    asf = tmp_path / "07.asf"
    assert main(["retarget", str(amc), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == (
        f"physcap retarget: error: {amc}: AMC needs its ASF skeleton; {asf} not found "
        "(give it with --asf)\n")
    # evaluate has no --asf: the clip's own directory is where the skeleton must be
    motion = tmp_path / "m.npz"
    np.savez(motion, joints=np.zeros((4, 15, 3)), fps=30.0)
    assert main(["evaluate", str(motion), str(amc)]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == (
        f"physcap evaluate: error: {amc}: AMC needs its ASF skeleton; {asf} not found (put "
        "it beside the clip)\n")
    assert not (tmp_path / "o").exists()


def test_library_messages_lose_the_repeated_command_name(tmp_path, capsys):
    # vision.calibrate names itself ("calibrate: OpenCV failed (...)", six identical points
    # with a known focal length); the line names it once
    pts = tmp_path / "points.json"
    pts.write_text(json.dumps({"world": [[0, 0, 0]] * 6, "image": [[1, 1]] * 6}))
    assert main(["calibrate", str(pts), "--width", "64", "--height", "48", "--fx", "50",
                 "--out", str(tmp_path / "camera.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("physcap calibrate: error: OpenCV failed (")
    assert err.count("calibrate:") == 1 and err.count("\n") == 1
    assert not (tmp_path / "camera.json").exists()
    assert main(["calibrate", str(pts), "--qualisys", "x.qca.txt"]) == 2
    assert capsys.readouterr().err == (
        "physcap calibrate: error: give POINTS or --qualisys, not both\n")


def test_silhouettes_of_a_file_that_is_not_a_video_one_line(tmp_path):
    # at the file descriptor: FFmpeg inside OpenCV prints "moov atom not found" itself
    # unless its log is silenced
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"this is not a video\n" * 10)
    out = tmp_path / "cap"
    r = subprocess.run([sys.executable, "-m", "physcap_jax", "silhouettes", str(bad), "--out",
                        str(out), "--no-progress"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == (f"physcap silhouettes: error: {bad}: cannot read video (not a video "
                        "file OpenCV can open)\n")
    assert not out.exists()


def test_open_video_silences_ffmpeg_after_it_started(tmp_path):
    # in a process where FFmpeg already logs at its default level (the first open was a
    # plain cv2.VideoCapture), open_video still keeps its line off stderr
    bad = tmp_path / "x.mp4"
    bad.write_bytes(b"\0" * 64)
    code = ("import sys, cv2; cv2.VideoCapture(sys.argv[1]); print('--', file=sys.stderr, "
            "flush=True); from physcap_jax.vision.silhouettes import open_video; "
            "print(open_video(sys.argv[1]).isOpened())")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    r = subprocess.run([sys.executable, "-c", code, str(bad)], capture_output=True, text=True,
                       timeout=120, env=env)
    assert r.stdout == "False\n"
    before, after = r.stderr.split("--\n")
    assert "moov atom not found" in before  # the plain open prints it (the check's control)
    assert after == ""


# ------------------------------------------------------------------------------ evaluate


def _joints(T, seed=0):
    return np.random.default_rng(seed).normal(size=(T, 15, 3))


def test_evaluate_reports_frames_and_warns_when_lengths_differ(tmp_path, capsys):
    # another tool's motion: only joints and fps (no q, no body states)
    m, t = tmp_path / "theirs.npz", tmp_path / "truth.npz"
    jm, jt = _joints(40), _joints(50, seed=1)
    np.savez(m, joints=jm, fps=30.0)
    np.savez(t, joints=jt, fps=30.0)
    assert main(["evaluate", str(m), str(t)]) == 0
    cap = capsys.readouterr()
    r = json.loads(cap.out)
    assert (r["frames"], r["frames_compared"], r["frames_motion"], r["frames_truth"],
            r["frames_truth_used"]) == (40, 40, 40, 50, 40)
    naive = np.mean([np.linalg.norm(jm[i, j] - jt[i, j]) for i in range(40) for j in range(15)])
    assert r["mpjpe_mm"] == pytest.approx(1000 * naive, rel=1e-9)
    lines = cap.err.strip().splitlines()
    assert lines[0] == ("physcap evaluate: warning: compared 40 of 40 motion frames with 40 of "
                        "50 truth frames (the clips differ in length; the other frames are "
                        "left out)")
    assert lines[1].startswith("evaluate: 40 frames") and len(lines) == 2
    # equal lengths: no warning
    assert main(["evaluate", str(m), str(m)]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["frames_compared"] == 40 and "warning" not in cap.err


def test_evaluate_frames_at_different_rates(tmp_path, capsys):
    # the same 1 s at 30 and 120 fps: every frame takes part, no warning; a motion that goes
    # on 0.5 s longer than the truth: 15 motion frames are left out
    m, t, longer = tmp_path / "m.npz", tmp_path / "t.npz", tmp_path / "l.npz"
    np.savez(m, joints=_joints(31), fps=30.0)
    np.savez(t, joints=_joints(121, 1), fps=120.0)
    np.savez(longer, joints=_joints(46, 2), fps=30.0)
    assert main(["evaluate", str(m), str(t)]) == 0
    cap = capsys.readouterr()
    r = json.loads(cap.out)
    assert r["frame_matching"] == "interpolated"
    assert (r["frames_compared"], r["frames_motion"], r["frames_truth"],
            r["frames_truth_used"]) == (31, 31, 121, 121)
    assert "warning" not in cap.err
    assert main(["evaluate", str(longer), str(t)]) == 0
    cap = capsys.readouterr()
    r = json.loads(cap.out)
    assert (r["frames_compared"], r["frames_motion"], r["frames_truth_used"]) == (31, 46, 121)
    assert "warning: compared 31 of 46 motion frames with 121 of 121 truth frames (the clips " \
           "differ in time span" in cap.err


def test_evaluate_motion_without_joints_names_what_is_missing(tmp_path, capsys):
    m = tmp_path / "m.npz"
    np.savez(m, fps=30.0, q=np.zeros((3, 7)))
    assert main(["evaluate", str(m), str(m)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"physcap evaluate: error: {m}: joints: missing (a motion file "
                          "needs joints (T, 15, 3) and fps")
    assert err.count("\n") == 1


# ------------------------------------------------------------------- compilation cache


def test_cache_dir_resolution(tmp_path, monkeypatch):
    from physcap_jax.sim import compile as C

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("PHYSCAP_CACHE_DIR", raising=False)
    if sys.platform.startswith("linux"):
        assert C.default_cache_dir() == tmp_path / "xdg" / "physcap_jax" / "xla"
    assert C.cache_dir(tmp_path / "given") == tmp_path / "given"
    monkeypatch.setenv("PHYSCAP_CACHE_DIR", str(tmp_path / "env"))
    assert C.cache_dir() == tmp_path / "env"
    for off in ("off", "OFF", "none", "0"):
        monkeypatch.setenv("PHYSCAP_CACHE_DIR", off)
        assert C.cache_dir() is None
    assert not (tmp_path / "xdg").exists() and not (tmp_path / "env").exists()


_CACHE_PROBE = """
import sys
import jax, jax.numpy as jnp
from physcap_jax.sim.compile import enable_cache
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
print(enable_cache(sys.argv[1]))
f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 3.0) @ x)
print(float(f(jnp.arange(7.0))), len(hits))
"""


def test_enable_cache_reuses_programs_across_processes(tmp_path):
    d = tmp_path / "xla"

    def run():
        r = subprocess.run([sys.executable, "-c", _CACHE_PROBE, str(d)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return r.stdout.split()

    first = run()
    entries = sorted(p.name for p in d.iterdir())
    second = run()
    assert first[0] == str(d) and first[2] == "0"  # compiled, written
    assert entries and (d.stat().st_mode & 0o777) == 0o700
    assert second[1] == first[1] and int(second[2]) >= 1  # loaded: a cache hit
    assert sorted(p.name for p in d.iterdir()) == entries  # nothing new to write


def test_cli_cache_dir_and_no_cache(tmp_path):
    scene = _write(tmp_path, "body: none\nduration: 0.02\nobjects:\n"
                             "  - {shape: sphere, pos: [0, 0, 0.5]}\n")
    env = {**os.environ, "PHYSCAP_CACHE_DIR": str(tmp_path / "cache")}
    argv = [sys.executable, "-m", "physcap_jax", "simulate", str(scene), "--out",
            str(tmp_path / "o"), "--no-preview", "--no-progress"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "cache").iterdir())) > 3  # the simulator's programs
    env["PHYSCAP_CACHE_DIR"] = str(tmp_path / "unused")
    r = subprocess.run(argv + ["--no-cache"], capture_output=True, text=True, timeout=300,
                       env=env)
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "unused").exists()


def test_progress_counts_whole_frames():
    from physcap_jax.cli.args import whole_units

    calls = []
    advance = whole_units(calls.append)
    for n in [0.5] * 7 + [1 / 3] * 3 + [2.0]:  # two passes of half frames, thirds, a jump
        advance(n)
    assert all(isinstance(c, int) and c > 0 for c in calls)
    # running totals 1, 2, 3 (halves), 4 (three thirds after 3.5: 4.5 less rounding), 6
    assert calls == [1, 1, 1, 1, 2] and sum(calls) == int(7 * 0.5 + 1 + 2.0)
