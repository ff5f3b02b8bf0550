"""OpenCV preview renderer: projection and mp4 output."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
import pytest

from physcap_jax.app.preview import (
    BOX,
    CAPSULE,
    SPHERE,
    default_camera,
    geoms_from_objects,
    project_points,
    render_frame,
    render_preview,
)
from physcap_jax.io.camera import Camera
from physcap_jax.io.scene import Environment, FreeObject, Ground, StaticBox
from physcap_jax.math.rotations import quat_to_mat_np

ENV = Environment(Ground(), (StaticBox(center=(1.0, 0.5, 0.1), size=(0.3, 1.0, 0.2),
                                       rpy=(0.0, 0.0, 0.4)),))


def stick_figure(T: int = 6):
    """Three bodies (pelvis sphere, torso capsule, a box foot) swaying along x."""
    geoms = {
        "type": np.array([SPHERE, CAPSULE, BOX]),
        "size": np.array([[0.12, 0, 0], [0.1, 0.25, 0], [0.1, 0.05, 0.03]]),
        "body": np.array([0, 1, 2]),
        "pos": np.zeros((3, 3)),
        "quat": np.tile([1.0, 0, 0, 0], (3, 1)),
    }
    base = np.array([[0.0, 0, 0.9], [0.0, 0, 1.25], [0.05, 0, 0.03]])
    pos = np.repeat(base[None], T, 0)
    pos[:, :2, 0] += np.linspace(0, 0.3, T)[:, None]
    quat = np.tile([1.0, 0, 0, 0], (T, 3, 1))
    return pos, quat, geoms


def test_project_points_hand_computed():
    cam = Camera(100, 80, K=[[100, 0, 50], [0, 100, 40], [0, 0, 1]],
                 R=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], t=[0, 0, 2])
    uv, depth = project_points(cam, [[1.0, 2.0, 3.0], [0.0, 0.0, -3.0]])
    # (1, 2, 3) -> camera (1, 2, 5) -> (50 + 100 * 1/5, 40 + 100 * 2/5)
    np.testing.assert_allclose(uv[0], [70.0, 80.0])
    np.testing.assert_allclose(depth, [5.0, -1.0])
    assert np.isnan(uv[1]).all()  # behind the camera


def test_default_camera_geometry():
    # Camera 4 m along -y from (0, 0, 1), looking along +y: right = +x, down = -z.
    cam = default_camera((0.0, 0.0, 1.0), 640, 360, direction=(0, -1, 0))
    f = 320 / math.tan(math.radians(30))
    np.testing.assert_allclose(cam.K, [[f, 0, 320], [0, f, 180], [0, 0, 1]])
    np.testing.assert_allclose(cam.R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(cam.t, [0, 1, 4], atol=1e-12)  # t = -R @ eye
    uv, depth = project_points(cam, np.array([[1.0, 0.0, 1.5], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(depth, [4.0, 4.0])
    np.testing.assert_allclose(uv[0], [320 + f / 4, 180 - 0.5 * f / 4])
    np.testing.assert_allclose(uv[1], [320, 180])  # the centre is on the optical axis


def test_default_view_looks_at_center_from_distance():
    c = np.array([0.3, -0.2, 1.0])
    cam = default_camera(c, 320, 180)
    R = cam.R
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    eye = -R.T @ cam.t
    assert np.linalg.norm(eye - c) == pytest.approx(4.0)
    assert eye[1] < c[1] and eye[2] > c[2]  # from -y, above
    # World up projects to image up (negative v).
    uv, _ = project_points(cam, np.stack([c, c + [0, 0, 0.5]]))
    assert uv[1, 1] < uv[0, 1]
    np.testing.assert_allclose(uv[0], [160, 90])


def test_view_straight_down():
    # the camera at (0, 0, 5) looking down at the origin: world up is the view direction
    cam = default_camera((0, 0, 0), distance=5.0, direction=(0, 0, 1))
    _, depth = project_points(cam, [[0, 0, 0]])
    assert depth[0] == pytest.approx(5.0)


def test_rotation_of_the_renderer():
    # the renderer turns geoms with math.rotations.quat_to_mat_np
    q = [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]  # 90 degrees about z
    np.testing.assert_allclose(quat_to_mat_np(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert quat_to_mat_np(np.tile([1.0, 0, 0, 0], (2, 5, 1))).shape == (2, 5, 3, 3)


def test_camera_must_be_a_camera_record():
    pos, quat, geoms = stick_figure(1)
    cam = default_camera(pos[0].mean(0), 160, 90)
    with pytest.raises(TypeError, match="Camera"):
        render_frame(pos[0], quat[0], geoms, ENV, camera=cam.to_dict(), size=(160, 90))


def test_render_frame_draws_something():
    pos, quat, geoms = stick_figure(1)
    img = render_frame(pos[0], quat[0], geoms, ENV, size=(160, 90))
    assert img.shape == (90, 160, 3) and img.dtype == np.uint8
    empty = render_frame(np.zeros((0, 3)), np.zeros((0, 4)), None, None, size=(160, 90))
    assert len(np.unique(empty.reshape(-1, 3), axis=0)) == 1  # background only
    # The sphere at frame 0's mean position is near the image centre: not background.
    cam = default_camera(pos[0].mean(0), 160, 90)
    uv, _ = project_points(cam, pos[0, 0])
    u, v = np.round(uv).astype(int)
    assert not np.array_equal(img[v, u], empty[v, u])


def test_camera_K_scaled_to_output_size():
    pos, quat, geoms = stick_figure(1)
    cam_small = default_camera(pos[0].mean(0), 160, 90)
    cam_big = default_camera(pos[0].mean(0), 320, 180)
    a = render_frame(pos[0], quat[0], geoms, ENV, camera=cam_small, size=(320, 180))
    b = render_frame(pos[0], quat[0], geoms, ENV, camera=cam_big, size=(320, 180))
    assert np.mean(np.abs(a.astype(int) - b.astype(int))) < 1.0


def test_render_preview_frame_count(tmp_path):
    T = 7
    pos, quat, geoms = stick_figure(T)
    objs = (FreeObject("sphere", (0.1,), pos=(0.5, -0.5, 0.3)),
            FreeObject("capsule", (0.05, 0.3), pos=(-0.4, 0.2, 0.2)),
            FreeObject("box", (0.2, 0.2, 0.2), pos=(0.0, 0.6, 0.1)))
    objects = {"pos": np.tile(np.array([o.pos for o in objs]), (T, 1, 1)),
               "quat": np.tile(np.array([o.quat for o in objs]), (T, 1, 1)),
               "geoms": geoms_from_objects(objs)}
    contact = np.zeros((T, 3), bool)
    contact[:, 2] = True
    calls = []
    out = tmp_path / "sub" / "preview.mp4"
    got = render_preview(out, pos, quat, geoms, ENV, fps=30.0, size=(160, 96), objects=objects,
                         contact=contact, title="test", progress=lambda i, n: calls.append(i))
    assert got == out and out.stat().st_size > 0
    assert calls == list(range(1, T + 1))
    assert os.listdir(out.parent) == ["preview.mp4"]  # temp file renamed away
    cap = cv2.VideoCapture(str(out))
    try:
        assert cap.isOpened()
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T
        assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 160
        assert int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == 96
    finally:
        cap.release()


def test_render_preview_specs_and_nan(tmp_path):
    # A diverged simulation (NaN frames) still gives a preview; objects from scene specs.
    T = 3
    pos, quat, geoms = stick_figure(T)
    pos[1] = np.nan
    objs = (FreeObject("box", (0.2, 0.2, 0.2), pos=(0.0, 0.6, 0.1)),)
    objects = {"pos": np.zeros((T, 1, 3)) + objs[0].pos, "quat": np.tile([1.0, 0, 0, 0],
               (T, 1, 1)), "specs": objs}
    out = tmp_path / "p.mp4"
    render_preview(out, pos, quat, geoms, Environment(ground=None), 10.0, objects=objects,
                   size=(64, 48))
    cap = cv2.VideoCapture(str(out))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T
    cap.release()


def test_writer_failure_raises_and_leaves_nothing(tmp_path):
    pos, quat, geoms = stick_figure(2)
    # OpenCV cannot pick a container for an unknown extension, so the writer fails to open.
    with pytest.raises(RuntimeError, match="cannot open"):
        render_preview(tmp_path / "out.notavideo", pos, quat, geoms, ENV, 30.0, size=(64, 48))
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("kwargs,match", [
    ({"fps": 0.0}, "fps"),
    ({"body_quat": np.zeros((2, 3, 3))}, "quaternions"),
    ({"geoms": {"type": [0], "size": [[0.1, 0, 0]], "body": [5], "pos": [[0, 0, 0]],
                "quat": [[1, 0, 0, 0]]}}, r"geoms\.body"),
    ({"geoms": {"type": [0]}}, "missing key"),
])
def test_bad_input(tmp_path, kwargs, match):
    pos, quat, geoms = stick_figure(2)
    args = {"body_pos": pos, "body_quat": quat, "geoms": geoms, "env": ENV, "fps": 30.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        render_preview(tmp_path / "x.mp4", size=(64, 48), **args)
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- overlay text


def _ink_columns(img, background) -> np.ndarray:
    """Columns of the top band holding anything but the background colour."""
    diff = np.abs(img[:30].astype(int) - np.asarray(background)).max(-1)
    return np.flatnonzero(diff.max(0) > 0)


def test_overlay_text_leaves_nothing_after_it():
    # Two frames with different text, the longer one first: everything to the right of the
    # shorter text (its dark ink plus the one-pixel halo and anti-aliasing) is background.
    size = (320, 48)
    blank = render_frame(np.zeros((0, 3)), np.zeros((0, 4)), None, None, size=size)
    bg = blank[0, 0]
    assert (blank == bg).all()
    long = render_frame(np.zeros((0, 3)), np.zeros((0, 4)), None, None, size=size,
                        label="a_long_file_name.yaml  t =  10.00 s  frame 300/300")
    short = render_frame(np.zeros((0, 3)), np.zeros((0, 4)), None, None, size=size,
                         label="walk.yaml  t =   0.00 s  frame 1/30")
    for img in (long, short):
        dark = np.flatnonzero((img[:30].max(-1) < 100).any(0))  # the text's own ink
        assert len(dark) > 20
        ink = _ink_columns(img, bg)
        # the halo reaches at most 2 pixels past the last dark column (dilation + AA)
        assert ink.max() <= dark.max() + 2, (ink.max(), dark.max())
        assert ink.min() >= dark.min() - 2
    assert _ink_columns(long, bg).max() > _ink_columns(short, bg).max() + 50
    after = _ink_columns(short, bg).max() + 1
    assert (short[:, after:] == bg).all()
    assert (short[30:] == bg).all()


# --------------------------------------------------------------------------- follow camera


def test_follow_track_has_no_lag_on_a_steady_walk():
    from physcap_jax.app.preview import follow_track

    fps = 60.0
    t = np.arange(300) / fps
    ramp = np.stack([1.3 * t - 0.5, -0.2 * t + 0.1, np.full_like(t, 0.9)], 1)
    np.testing.assert_allclose(follow_track(ramp, fps), ramp[:, :2], atol=1e-5)  # 10 um
    # a 2 Hz sway of 5 cm is attenuated like the zero-phase filter's |H|^2 =
    # (1 + (W / w)^2)^-2 of the continuous critically damped pass (w = 1 / 0.5 s), measured
    # 8-12 s into a 20 s walk, far from the ends (where the fitted lines meet the sway)
    W, w = 2 * np.pi * 2.0, 2.0
    t = np.arange(1201) / fps
    ramp = np.stack([1.3 * t - 0.5, -0.2 * t + 0.1, np.full_like(t, 0.9)], 1)
    sway = ramp.copy()
    sway[:, 1] += 0.05 * np.sin(W * t)
    res = follow_track(sway, fps)[:, 1] - ramp[:, 1]
    mid = slice(480, 720)
    expect = 0.05 / (1 + (W / w) ** 2) ** 2
    got = np.max(np.abs(res[mid]))
    assert 0.7 * expect < got < 1.3 * expect, (got, expect)
    assert got < 1e-3 * 0.05 * 100  # the subject does not jitter: 0.1 % of the sway


def test_follow_track_follows_a_fall_and_skips_nan():
    from physcap_jax.app.preview import follow_track

    fps = 30.0
    x = np.zeros((120, 3))
    x[45:, 0] = 1.0  # the body falls 1 m forward at t = 1.5 s
    y = follow_track(x, fps)
    assert np.all(np.diff(y[:, 0]) >= -1e-9)  # monotone: no overshoot of a critical filter
    # zero phase: the response is symmetric about the step (y(t0 + s) + y(t0 - s) = 1)
    k = np.arange(40)
    np.testing.assert_allclose(y[45 + k, 0] + y[44 - k, 0], 1.0, atol=1e-3)
    assert y[45 + 44, 0] > 0.93 and y[0, 0] < 0.07  # within 7 cm 1.5 s either side
    np.testing.assert_allclose(y[:, 1], 0.0, atol=1e-12)
    x[50:60] = np.nan
    y2 = follow_track(x, fps)
    assert np.isfinite(y2).all()
    np.testing.assert_allclose(y2[-1], [1.0, 0.0], atol=0.02)


def test_follow_cameras_keep_the_target_at_one_pixel():
    from physcap_jax.app.preview import follow_cameras

    cam = default_camera((0.0, 0.0, 1.0), 160, 90)
    targets = np.array([[0.0, 0.0, 1.0], [1.0, 0.5, 1.0], [3.0, -2.0, 1.2]])
    cams = follow_cameras(cam, targets)
    for c, p in zip(cams, targets):
        np.testing.assert_allclose(c.R, cam.R)
        np.testing.assert_allclose(np.linalg.norm(c.center - p), 4.0)
        uv, _ = project_points(c, p)
        np.testing.assert_allclose(uv, [80.0, 45.0], atol=1e-9)


def _orange_pixels(frame) -> int:
    """Pixels of the torso capsule's colour (BGR (14, 127, 255), shaded or outlined)."""
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    return int(((hsv[..., 0] > 8) & (hsv[..., 0] < 22) & (hsv[..., 1] > 150)
                & (hsv[..., 2] > 120)).sum())


def _frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


def test_follow_camera_keeps_a_walk_in_the_picture(tmp_path):
    T = 40
    pos, quat, geoms = stick_figure(T)
    x = np.linspace(0.0, 4.0, T)  # 4 m in 1.3 s at 30 frames/s
    pos[:, :, 0] = pos[0, :, 0] + x[:, None]
    counts = {}
    for mode in ("fixed", "follow"):
        out = tmp_path / f"{mode}.mp4"
        render_preview(out, pos, quat, geoms, ENV, fps=30.0, size=(96, 64), camera_mode=mode)
        frames = _frames(out)
        assert len(frames) == T
        counts[mode] = [_orange_pixels(f) for f in frames]
    assert counts["fixed"][0] > 20 and counts["fixed"][-1] == 0  # the walk leaves the view
    assert min(counts["follow"]) > 20  # the follow camera keeps it in every frame
    with pytest.raises(ValueError, match="camera_mode"):
        render_preview(tmp_path / "x.mp4", pos, quat, geoms, ENV, 30.0, size=(64, 48),
                       camera_mode="orbit")


def test_follow_camera_climbs_with_a_sloped_ground(tmp_path):
    # 4 m up a 20 degree slope rises 1.46 m: more than the half-height of the view at 4 m
    # (about 1.2 m), so only a camera that also follows the ground height keeps it in view
    T = 40
    pos, quat, geoms = stick_figure(T)
    a = math.radians(20.0)
    x = np.linspace(0.0, 4.0, T)
    pos[:, :, 0] = pos[0, :, 0] + x[:, None]
    pos[:, :, 2] += (pos[:, :, 0] * math.tan(a))
    slope = Environment(Ground(normal=(-math.sin(a), 0.0, math.cos(a))))
    out = tmp_path / "slope.mp4"
    render_preview(out, pos, quat, geoms, slope, fps=30.0, size=(96, 64))
    counts = [_orange_pixels(f) for f in _frames(out)]
    assert len(counts) == T and min(counts) > 20, counts
