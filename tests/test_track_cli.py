"""`physcap track` (app.track, cli.track): bad input exits 2 with nothing written; an end
to end run of the kinematic PF on a tiny synthetic capture writes the documented outputs;
MPJPE against truth.npz; the physics tracker end to end (slow)."""

import json

import numpy as np
import pytest

from physcap_jax.cli.main import main
from physcap_jax.io.camera import Camera
from physcap_jax.io.capture import write_capture

W, H = 40, 24


def _camera():
    # side view of a person standing near the origin, 6 m away
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    c = np.array([0.0, -6.0, 0.9])
    K = np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])
    return Camera(W, H, K, R, -R @ c, np.zeros(5))


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Three frames of the rest pose rendered by the soft rasterizer (hard masks), its
    markers as init and truth."""
    import jax.numpy as jnp

    from physcap_jax.body.kinematics import Kinematics
    from physcap_jax.body.models import get_body_model
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    body = get_body_model("vondrak18")
    kin = Kinematics(body)
    q = np.asarray(kin.stand_pose(), float)
    qs = np.stack([q + np.r_[0.03 * t, 0, 0, np.zeros(len(q) - 3)] for t in range(3)])
    cam = _camera()
    masks = np.asarray(Rasterizer(body).masks_from_q(jnp.asarray(qs, jnp.float32),
                                                     stack_cameras([cam]), hard=True))
    masks = (masks[:, 0] > 0.5).astype(np.uint8)[None]  # (1, T, H, W)
    pos, mats = kin.forward_np(qs)
    joints = pos[:, kin.markers_part] + np.einsum("tkij,kj->tki", mats[:, kin.markers_part],
                                                  kin.markers_local)
    d = tmp_path_factory.mktemp("cap") / "capture"
    write_capture(d, [cam], masks, 30.0, joints[0], joints, 30.0)
    return d


def _nothing_written(out):
    return not out.exists() or not any(out.iterdir())


def _run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize("extra, message", [
    (["--particles", "1"], "at least 2 particles"),
    (["--frames", "2:9"], "--frames"),
    (["--frames", "x"], "--frames"),
    (["--views", "0,3"], "--views"),
    (["--method", "physics"], "--prior-data"),
    (["--method", "pf", "--prior", "mocap"], "--prior-data"),
])
def test_bad_arguments_exit_2_and_write_nothing(capture, tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    rc, _, err = _run(["track", str(capture), "--out", str(out), "--no-progress",
                       "--method", "pf"] + extra, capsys)
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert _nothing_written(out)


def test_bad_captures(capture, tmp_path, capsys):
    import shutil

    # no init.json: says how to make one
    c1 = tmp_path / "noinit"
    shutil.copytree(capture, c1)
    (c1 / "init.json").unlink()
    out = tmp_path / "o1"
    rc, _, err = _run(["track", str(c1), "--out", str(out), "--method", "pf"], capsys)
    assert rc == 2 and "init.json" in err and "physcap render" in err
    assert _nothing_written(out)
    # masks of the wrong dtype / shape
    c2 = tmp_path / "badmasks"
    shutil.copytree(capture, c2)
    z = dict(np.load(c2 / "masks.npz"))
    np.savez(c2 / "masks.npz", masks=z["masks"].astype(np.float32) * 0.5, fps=z["fps"])
    out = tmp_path / "o2"
    rc, _, err = _run(["track", str(c2), "--out", str(out), "--method", "pf"], capsys)
    assert rc == 2 and "masks" in err
    assert _nothing_written(out)
    # a prior clip of another body model
    from physcap_jax.io.motion import save_motion

    other = tmp_path / "other.npz"
    T, nd = 5, 31
    save_motion(other, fps=30.0, body_model="vondrak13", joints=np.zeros((T, 15, 3)),
                q=np.zeros((T, nd)), body_pos=np.zeros((T, 13, 3)),
                body_quat=np.tile([1.0, 0, 0, 0], (T, 13, 1)),
                contact=np.zeros((T, 13), bool), com=np.zeros((T, 3)))
    out = tmp_path / "o3"
    rc, _, err = _run(["track", str(capture), "--out", str(out), "--method", "pf", "--prior",
                       "mocap", "--prior-data", str(other)], capsys)
    assert rc == 2 and "vondrak13" in err
    assert _nothing_written(out)


def test_pf_end_to_end(capture, tmp_path, capsys):
    from physcap_jax.io.motion import load_motion

    out = tmp_path / "run"
    rc, stdout, err = _run(["track", str(capture), "--out", str(out), "--method", "pf",
                            "--particles", "4", "--no-progress", "--image-width", "40"],
                           capsys)
    assert rc == 0, err
    assert "MPJPE" in stdout and "frames/s" in stdout
    m = load_motion(out / "motion.npz")
    T = 3
    assert m["joints"].shape == (T, 15, 3) and m["q"].shape[0] == T
    for k in ("joints_expected", "joints_map", "ess", "loglik", "policy_active",
              "valid_fraction"):
        assert k in m and len(m[k]) == T
    assert np.all((m["ess"] >= 0) & (m["ess"] <= 4 + 1e-6))
    rep = json.loads((out / "track.json").read_text())
    assert rep["particles"] == 4 and rep["frames"] == [0, 3] and len(rep["ess"]) == T
    # the summary's MPJPE is the markers' mean distance to truth.npz, pelvis-relative too
    truth = np.load(capture / "truth.npz")["joints"]
    a = 1000 * np.linalg.norm(m["joints"] - truth, axis=-1).mean()
    r = 1000 * np.linalg.norm((m["joints"] - m["joints"][:, :1]) - (truth - truth[:, :1]),
                              axis=-1).mean()
    assert rep["mpjpe_mm"] == pytest.approx(a, rel=1e-6)
    assert rep["mpjpe_rel_mm"] == pytest.approx(r, rel=1e-6)
    assert (out / "overlay.mp4").stat().st_size > 0 and (out / "track.png").is_file()
    iou = rep["silhouette_iou"]
    assert len(iou["per_frame"]) == T and len(iou["per_view"]) == len(rep["views"])
    assert 0.0 < iou["mean"] <= 1.0 and iou["mean"] == pytest.approx(
        np.mean(iou["per_frame"]), abs=1e-4)


def test_silhouette_iou_of_the_rendering_poses_is_one():
    """`app.track.silhouette_iou`: the poses that rendered the masks overlap them fully;
    a pose moved 10 cm sideways overlaps less, by the IoU counted directly."""
    import jax.numpy as jnp

    from physcap_jax.app.track import silhouette_iou
    from physcap_jax.body.kinematics import Kinematics
    from physcap_jax.body.models import get_body_model
    from physcap_jax.io.camera import Camera
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    body = get_body_model("vondrak18")
    q = np.repeat(np.asarray(Kinematics(body).stand_pose(), float)[None], 2, 0)
    cams = [Camera.look_at([0, -5, 1.0], [0, 0, 0.9], 48, 32, fov_x_deg=40.0),
            Camera.look_at([5, 0, 1.0], [0, 0, 0.9], 48, 32, fov_x_deg=40.0)]
    rast = Rasterizer(body)
    masks = np.asarray(rast.masks_from_q(jnp.asarray(q, jnp.float32), stack_cameras(cams),
                                         hard=True)) > 0.5  # (T, V, H, W)
    obs = np.moveaxis(masks, 0, 1).astype(np.uint8)
    np.testing.assert_array_equal(silhouette_iou(body, q, obs, cams), np.ones((2, 2)))
    moved = q.copy()
    moved[:, 0] += 0.1
    got = silhouette_iou(body, moved, obs, cams, chunk=1)
    hyp = np.asarray(rast.masks_from_q(jnp.asarray(moved, jnp.float32), stack_cameras(cams),
                                       hard=True)) > 0.5
    want = (hyp & masks).sum((2, 3)) / (hyp | masks).sum((2, 3))
    np.testing.assert_allclose(got, want)
    assert got[:, 0].max() < 0.95  # the side-on view sees the shift


def test_command_line_defaults_are_the_track_settings_defaults():
    # one home for each default: the parser reads them from TrackSettings
    import argparse

    from physcap_jax.cli import track as cli_track
    from physcap_jax.inference.settings import TrackSettings

    ap = argparse.ArgumentParser()
    cli_track.register(ap.add_subparsers(), argparse.HelpFormatter)
    args = ap.parse_args(["track", "CAP", "--out", "OUT"])
    d = TrackSettings()
    for name in ("method", "prior", "noise", "particles", "seed", "rho", "p_active",
                 "noise_scale", "likelihood_scale", "knn_mode", "knn_w", "stance_balance"):
        assert getattr(args, name) == getattr(d, name), name
    assert args.magic_root == d.root_magic
    off = ap.parse_args(["track", "CAP", "--out", "OUT", "--knn-mode", "next", "--knn-w", "0.5"])
    assert off.knn_mode == "next" and off.knn_w == 0.5
