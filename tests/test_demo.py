"""`physcap demo`: the main job end to end (app.demo), in its own module so that the test
runner can run it beside the other command-line tests."""

import json

import numpy as np
import pytest

from physcap_jax.cli.main import main
from physcap_jax.io.motion import load_motion


def test_demo_quick_is_the_pipeline(tmp_path, capsys):
    """`physcap demo --quick`: silhouettes rendered from the bundled walk, a controller
    captured from them, replayed in the changed world; every output, the accuracy line."""
    import yaml

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", "--no-progress"]) == 0
    line = capsys.readouterr().out
    assert "mean joint error" in line and "demo.json" in line
    for f in ("camera.json", "changed_world.yaml", "demo.json", "capture/masks.npz",
              "capture/init.json", "capture/truth.npz", "controller/controller.json",
              "controller/motion.npz", "controller/capture.json", "controller/overlay.mp4",
              "controller/preview.mp4", "replay/motion.npz", "replay/preview.mp4"):
        assert (out / f).is_file(), f
    r = json.loads((out / "demo.json").read_text())
    assert r["captured_frames"] == [0, 11] and r["errors"]["frames_compared"] == 11
    assert 0 < r["errors"]["mean_joint_error_mm"] < 300.0
    env = yaml.safe_load((out / "changed_world.yaml").read_text())
    ctrl = json.loads((out / "controller" / "controller.json").read_text())
    assert env["environment"]["ground"]["friction"] == pytest.approx(
        0.5 * ctrl["environment"]["ground"]["friction"])
    w = r["changed_world"]
    rep = load_motion(out / "replay" / "motion.npz")
    assert rep["joints"].shape[0] == w["frames"] == 11
    head = rep["joints"][:, 2, 2]
    assert w["stayed_up"] == bool(np.all(head >= 0.6 * head[0]))
    assert (out / "controller" / "overlay.mp4").stat().st_size > 10_000
