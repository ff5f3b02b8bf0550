"""`physcap render --size / --scale` and Qualisys cameras: the resized cameras (K against
the resize convention, projected points), the masks at the new size (against the renderer
on the resized cameras, and the silhouette area against the square of the scale), bad
input. Motions are the rest pose in numpy (no compilation)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from physcap_jax.app.synth import render_cameras, render_masks
from physcap_jax.body.models import get_body_model
from physcap_jax.cli.main import main
from physcap_jax.io.camera import Camera, load_cameras, save_cameras
from physcap_jax.io.capture import load_capture
from physcap_jax.io.motion import save_motion

QCA = Path("/work/shared/data/video/pose2sim/Calib.qca.txt")
need_qca = pytest.mark.skipif(not QCA.is_file(), reason="shared Qualisys file not present")
T = 2


def _cams():
    return [Camera.look_at((4.0, -2.0, 1.2), (0.0, 0.0, 0.9), 160, 90, name="front"),
            Camera.look_at((-1.0, 4.0, 1.5), (0.0, 0.0, 0.9), 160, 90, name="side")]


@pytest.fixture(scope="module")
def rest(tmp_path_factory):
    """The vondrak18 rest pose (parts at their rest centres of mass, unrotated) for T
    frames, stepping 5 cm along x, and a cameras.json of two 160x90 views."""
    d = tmp_path_factory.mktemp("rest")
    body = get_body_model("vondrak18", 1.75)
    pos = np.array([p.com for p in body.parts], float)[None].repeat(T, 0)
    pos[:, :, 0] += 0.05 * np.arange(T)[:, None]
    quat = np.tile([1.0, 0, 0, 0], (T, len(body.parts), 1))
    joints = np.stack([pos[:, i] + np.asarray(o) for i, o in body.markers], 1)
    mass = np.array([p.mass for p in body.parts])
    save_motion(d / "motion.npz", fps=30.0, body_model="vondrak18", joints=joints,
                q=np.zeros((T, body.ndof)), body_pos=pos, body_quat=quat,
                contact=np.zeros(pos.shape[:2], bool),
                com=np.einsum("b,tbi->ti", mass, pos) / mass.sum())
    save_cameras(d / "cameras.json", _cams())
    return d, body, pos, quat


def test_render_cameras_scale_K_and_points(rest):
    d, *_ = rest
    full = load_cameras(d / "cameras.json")
    half = render_cameras(d / "cameras.json", scale=0.5)
    exact = render_cameras(d / "cameras.json", size=(64, 48))
    pts = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.2], [-0.2, 0.4, 1.6]])
    for a, b, c in zip(full, half, exact):
        assert (b.width, b.height) == (80, 45) and (c.width, c.height) == (64, 48)
        for cam, sx, sy in ((b, 0.5, 0.5), (c, 64 / 160, 48 / 90)):
            np.testing.assert_allclose(cam.R, a.R)
            np.testing.assert_allclose(cam.t, a.t)
            # pixel centres map as u' = (u + 0.5) s - 0.5 (the cv2.resize convention)
            uv = _project(a, pts)
            np.testing.assert_allclose(_project(cam, pts), (uv + 0.5) * [sx, sy] - 0.5,
                                       atol=1e-9)
    with pytest.raises(ValueError, match="not both"):
        render_cameras(d / "cameras.json", size=(64, 48), scale=0.5)
    with pytest.raises(ValueError, match="at least 2x2"):
        render_cameras(d / "cameras.json", scale=0.01)
    with pytest.raises(ValueError, match="camera file not found"):
        render_cameras(d / "nope.json", scale=0.5)


def _project(cam, pts):
    p = pts @ cam.R.T + cam.t
    return (p[:, :2] / p[:, 2:]) @ cam.K[:2, :2].T + cam.K[:2, 2]


def test_render_size_writes_masks_and_cameras_at_that_size(rest, tmp_path, capsys):
    d, body, pos, quat = rest
    out = tmp_path / "cap"
    assert main(["render", str(d / "motion.npz"), "--camera", str(d / "cameras.json"),
                 "--out", str(out), "--size", "64x48", "--no-progress", "--no-preview"]) == 0
    assert "(64x48, 64x48)" in capsys.readouterr().out
    c = load_capture(out)
    assert c.masks.shape == (2, T, 48, 64)
    cams = render_cameras(d / "cameras.json", size=(64, 48))
    np.testing.assert_array_equal(c.masks, render_masks(body, pos, quat, cams))
    for got, want in zip(c.cameras, cams):
        np.testing.assert_allclose(got.K, want.K)
    full = render_masks(body, pos, quat, _cams())
    # the silhouette area scales with the pixel area (64 * 48) / (160 * 90)
    ratio = c.masks.sum() / full.sum()
    assert ratio == pytest.approx(64 * 48 / (160 * 90), rel=0.1)


@need_qca
def test_render_qualisys_cameras_scaled(rest, tmp_path, capsys):
    d, body, pos, quat = rest
    out = tmp_path / "cap"
    assert main(["render", str(d / "motion.npz"), "--camera", str(QCA), "--out", str(out),
                 "--scale", "0.1", "--no-progress", "--no-preview"]) == 0
    assert "4 view(s) (109x192, 109x192, 109x192, 109x192)" in capsys.readouterr().out
    c = load_capture(out)
    assert c.masks.shape == (4, T, 192, 109)
    assert [cam.name for cam in c.cameras] == ["cam01", "cam02", "cam03", "cam04"]
    area = c.masks.reshape(4, T, -1).sum(-1)
    assert (area > 100).all()  # the body at the lab's origin is seen by every camera
    half = render_masks(body, pos, quat, render_cameras(QCA, scale=0.05))
    ratio = half.reshape(4, T, -1).sum(-1) / area
    np.testing.assert_allclose(ratio, (54 * 96) / (109 * 192), rtol=0.15)


def test_render_bad_size_exit_2_nothing_written(rest, tmp_path, capsys):
    d, *_ = rest
    out = tmp_path / "cap"
    base = ["render", str(d / "motion.npz"), "--camera", str(d / "cameras.json"), "--out",
            str(out)]
    for extra, why in ((["--size", "64"], "expected WxH"), (["--size", "1x48"], ">= 2"),
                       (["--scale", "0"], "> 0"),
                       (["--size", "64x48", "--scale", "0.5"], "not allowed with")):
        with pytest.raises(SystemExit) as e:
            main(base + extra)
        err = capsys.readouterr().err
        assert e.value.code == 2 and why in err, err
    assert main(base + ["--scale", "0.001"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--scale 0.001" in err and "at least 2x2" in err
    assert not out.exists()
