"""Long rollouts (issue 16): a duration above the limit is refused before anything is
compiled (one line, exit status 2, the limit and how to raise it), one above the warning
threshold warns, and a streamed run (frames written to disk chunk by chunk) equals the run
gathered in memory bit for bit while its memory does not grow with the duration.

Scenes: free objects only (a sphere and a box falling onto a tilted static box), whose
simulator compiles in seconds; the body path of the streaming is checked in
tests/test_evaluate_env.py on the simulation it runs anyway."""

from __future__ import annotations

import subprocess
import sys
import time
import tracemalloc

import numpy as np
import pytest

from physcap_jax.app import simulate as sim_app
from physcap_jax.app.simulate import simulate_scene
from physcap_jax.io.motion import load_motion
from physcap_jax.io.scene import (
    MAX_DURATION_S,
    WARN_DURATION_S,
    check_duration,
    duration_warning,
    load_scene,
    parse_scene,
)

OBJECTS = {"body": "none",
           "environment": {"boxes": [{"center": [0, 0, 0.1], "size": [1, 1, 0.2],
                                      "rpy": [0, 0.1, 0]}]},
           "objects": [{"shape": "sphere", "size": [0.1], "pos": [0, 0, 0.45],
                        "vel": [0.5, 0, 0]},
                       {"shape": "box", "size": [0.2, 0.2, 0.2], "pos": [2, 0, 0.3],
                        "angvel": [0, 1, 0]}]}
CHUNK = 5  # steps per compiled chunk in these tests (one compilation for all of them)


def _scene(duration: float):
    return parse_scene({**OBJECTS, "duration": duration}, "objects.yaml")


def _same(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert np.array_equal(x, y), k  # bit for bit (no NaN in a valid motion)


# ------------------------------------------------------------------- limits


def test_limits_are_documented_numbers():
    assert WARN_DURATION_S < MAX_DURATION_S
    check_duration(MAX_DURATION_S, "s.yaml")  # the limit itself is allowed
    with pytest.raises(ValueError) as e:
        check_duration(1e6, "s.yaml")
    msg = str(e.value)
    assert msg.startswith("s.yaml: duration: 1e+06 s is above the limit of 3600 s")
    assert "--max-duration 1e+06" in msg and "\n" not in msg
    check_duration(1e6, "s.yaml", max_duration=2e6)  # raised limit
    assert duration_warning(WARN_DURATION_S, "s.yaml") is None
    w = duration_warning(700.0, "s.yaml", dt=1 / 120)
    assert w.startswith("s.yaml: duration: 700 s is long (84000 steps")


def test_scene_loader_refuses_a_huge_duration(tmp_path):
    p = tmp_path / "long.yaml"
    p.write_text("body: none\nduration: 1e6\nobjects: [{shape: sphere, pos: [0, 0, 1]}]\n")
    with pytest.raises(ValueError, match=r"long.yaml: duration: 1e\+06 s is above the limit"):
        load_scene(p)
    assert load_scene(p, max_duration=1e7).duration == 1e6


def test_huge_duration_refused_before_any_compilation(tmp_path, monkeypatch):
    """simulate_scene checks the duration before it builds or compiles anything (a scene
    made in code, not read from a file, as `replay --seconds` makes one)."""
    import dataclasses

    def boom(*a, **k):
        raise AssertionError("compiled or built before the duration check")

    monkeypatch.setattr(sim_app, "_make_chunk", boom)
    monkeypatch.setattr(sim_app, "_scene_world", boom)
    scene = dataclasses.replace(_scene(0.1), duration=1e6)
    with pytest.raises(ValueError, match="above the limit of 3600 s"):
        simulate_scene(scene, tmp_path / "out", progress=False, preview=False)
    with pytest.raises(ValueError, match="above the limit of 100 s"):
        simulate_scene(dataclasses.replace(scene, duration=101.0), tmp_path / "out",
                       progress=False, preview=False, max_duration=100.0)
    assert not (tmp_path / "out").exists()


def test_command_refuses_a_huge_duration_in_one_line(tmp_path):
    p = tmp_path / "long.yaml"
    p.write_text("body: vondrak18\nduration: 1e6\n")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "physcap_jax", "simulate", str(p), "--out",
                        str(tmp_path / "out"), "--no-progress"], capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    wall = time.perf_counter() - t0
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == (f"physcap simulate: error: {p}: duration: 1e+06 s is above the limit "
                        "of 3600 s of simulated time (1.2e+08 steps of 0.008333 s; time and "
                        "disk grow with it); pass --max-duration 1e+06 to run it anyway\n")
    assert not (tmp_path / "out").exists()
    assert wall < 60  # imports only: compiling the simulator takes longer than this


# ------------------------------------------------------------------- streaming


@pytest.fixture(scope="module")
def gathered_and_streamed(tmp_path_factory):
    """The objects scene (0.3 s, 36 steps) at 50 frames/s (frames fall unevenly across the
    chunks of 5 steps), gathered in memory and streamed."""
    d = tmp_path_factory.mktemp("stream")
    scene = _scene(0.3)
    a = simulate_scene(scene, d / "gathered", fps=50, progress=False, preview=False,
                       stream=False, chunk_steps=CHUNK)
    b = simulate_scene(scene, d / "streamed", fps=50, progress=False, preview=False,
                       stream=True, chunk_steps=CHUNK)
    return d, a, b


def test_streamed_equals_gathered_bit_for_bit(gathered_and_streamed):
    d, a, b = gathered_and_streamed
    assert b["streamed"] and "streamed" not in a
    ma, mb = load_motion(d / "gathered" / "motion.npz"), load_motion(d / "streamed" /
                                                                        "motion.npz")
    _same(ma, mb)
    for k in ("frames", "steps", "max_penetration_m", "max_impact_speed", "max_residual",
              "final_com"):
        assert a[k] == b[k], k
    # the frames are those of t = i / fps (i = 0 .. 15), each at the nearest step
    assert len(ma["time"]) == 16
    np.testing.assert_allclose(ma["time"], np.rint(np.arange(16) / 50 * 120) / 120)
    # the objects fell: the streamed run is a real simulation, not frame 0 repeated
    assert ma["objects_pos"][-1, 0, 2] < ma["objects_pos"][0, 0, 2] - 0.05
    # no temporary frame folder is left beside the output
    assert sorted(p.name for p in d.iterdir()) == ["gathered", "streamed"]


def test_streaming_is_the_default_for_long_runs(monkeypatch, tmp_path):
    monkeypatch.setattr(sim_app, "STREAM_STEPS", 10)
    r = simulate_scene(_scene(0.1), tmp_path / "auto", progress=False, preview=False,
                       chunk_steps=CHUNK)
    assert r.get("streamed") and r["steps"] == 12


def _peak_bytes(scene, out, stream: bool) -> int:
    tracemalloc.start()
    try:
        simulate_scene(scene, out, fps=None, progress=False, preview=False, stream=stream,
                       chunk_steps=CHUNK)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_streamed_memory_does_not_grow_with_the_duration(tmp_path, monkeypatch):
    """Peak of the host allocations (numpy's included: tracemalloc) of a run 20 times as
    long (480 steps): the streamed run's stays the same (motion.npz written in pieces of
    4 KiB here), the gathered run's grows with the steps it holds (the control)."""
    monkeypatch.setattr(sim_app, "WRITE_BYTES", 4096)
    short, long_ = _scene(0.2), _scene(4.0)
    _peak_bytes(short, tmp_path / "warm", True)  # imports and compilation out of the way
    s_short = _peak_bytes(short, tmp_path / "s1", True)
    s_long = _peak_bytes(long_, tmp_path / "s2", True)
    g_short = _peak_bytes(short, tmp_path / "g1", False)
    g_long = _peak_bytes(long_, tmp_path / "g2", False)
    assert g_long - g_short > 100_000, (g_short, g_long)  # the gathered run holds every step
    assert s_long - s_short < 0.2 * (g_long - g_short), (s_short, s_long, g_short, g_long)
    assert len(load_motion(tmp_path / "s2" / "motion.npz")["time"]) == 481


def test_help_states_the_limits(capsys):
    from physcap_jax.cli.main import main

    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default: {MAX_DURATION_S:g}; a duration above {WARN_DURATION_S:g} s prints a " \
           f"warning, and runs of more than {sim_app.STREAM_STEPS} steps stream" in text
