"""Camera calibration from correspondences (physcap calibrate) on synthetic data."""

import json

import cv2
import numpy as np
import pytest

from physcap_jax.cli.main import main
from physcap_jax.io.camera import Camera, load_cameras
from physcap_jax.vision.calibrate import calibrate, load_correspondences


def _truth():
    cam = Camera.look_at([3.0, -2.0, 1.6], [0.0, 0.0, 1.0], 640, 360, fov_x_deg=60)
    K = cam.K.copy()
    K[1, 1] *= 1.02
    K[0, 2] += 7.0
    K[1, 2] -= 4.0
    return Camera(640, 360, K, cam.R, cam.t)


def _project(cam, world):
    uv, _ = cv2.projectPoints(world, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    return uv[:, 0]


def _rot_err_deg(a, b):
    c = (np.trace(a.T @ b) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    cam = _truth()
    world = rng.uniform([-1, -1, 0], [1, 1, 2], (20, 3))
    return cam, world, _project(cam, world), rng


def test_known_K_recovers_pose_exactly(data):
    cam, world, image, _ = data
    r = calibrate(world[:6], image[:6], 640, 360, K=cam.K)
    assert "solvePnP" in r.method
    assert _rot_err_deg(r.camera.R, cam.R) < 1e-6
    np.testing.assert_allclose(r.camera.t, cam.t, atol=1e-8)
    assert r.rms < 1e-6


def test_unknown_K_dlt_recovers_intrinsics_and_pose(data):
    cam, world, image, _ = data
    r = calibrate(world, image, 640, 360)
    assert "DLT" in r.method
    np.testing.assert_allclose(r.camera.K, cam.K, rtol=1e-5, atol=1e-3)
    assert _rot_err_deg(r.camera.R, cam.R) < 1e-4
    np.testing.assert_allclose(r.camera.center, cam.center, atol=1e-5)
    assert r.rms < 1e-3


def test_planar_target_unknown_focal(data):
    cam, world, _, _ = data
    square = Camera(640, 360, np.array([[cam.K[0, 0], 0, 319.5], [0, cam.K[0, 0], 179.5],
                                        [0, 0, 1]]), cam.R, cam.t)
    flat = world.copy()
    flat[:, 2] = 0.0  # points on the floor
    r = calibrate(flat, _project(square, flat), 640, 360)
    assert "planar" in r.method
    assert abs(r.camera.K[0, 0] - square.K[0, 0]) < 1e-2
    assert _rot_err_deg(r.camera.R, square.R) < 1e-4
    np.testing.assert_allclose(r.camera.t, square.t, atol=1e-5)


def test_pixel_noise(data):
    cam, world, image, rng = data
    world = rng.uniform([-1, -1, 0], [1, 1, 2], (60, 3))
    image = _project(cam, world) + rng.normal(0, 0.5, (60, 2))
    known = calibrate(world, image, 640, 360, K=cam.K)
    assert 0.4 < known.rms < 0.8  # ~ sigma * sqrt(2) * sqrt(1 - 6 / 120)
    assert _rot_err_deg(known.camera.R, cam.R) < 0.2
    assert np.linalg.norm(known.camera.center - cam.center) < 0.02
    free = calibrate(world, image, 640, 360)
    assert free.rms <= known.rms + 1e-9  # more parameters fit the noise at least as well
    assert abs(free.camera.K[0, 0] / cam.K[0, 0] - 1) < 0.02
    assert np.linalg.norm(free.camera.center - cam.center) < 0.1


def test_cli_json_and_csv(tmp_path, data):
    cam, world, image, _ = data
    pts = tmp_path / "points.json"
    pts.write_text(json.dumps({"width": 640, "height": 360, "points": [
        {"world": w.tolist(), "image": i.tolist()} for w, i in zip(world, image)]}))
    out = tmp_path / "out" / "camera.json"
    assert main(["calibrate", str(pts), "--out", str(out)]) == 0
    got = load_cameras(out)[0]
    np.testing.assert_allclose(got.K, cam.K, rtol=1e-5, atol=1e-3)
    assert _rot_err_deg(got.R, cam.R) < 1e-4
    csv = tmp_path / "points.csv"
    csv.write_text("name,u,v,x,y,z\n" + "".join(
        f"p{k},{float(i[0])!r},{float(i[1])!r},{float(w[0])!r},{float(w[1])!r},{float(w[2])!r}\n"
        for k, (w, i) in enumerate(zip(world, image))))
    kfile = tmp_path / "k.json"
    kfile.write_text(json.dumps(cam.resized(320, 180).to_dict()))  # resized back to 640x360
    out2 = tmp_path / "camera2.json"
    assert main(["calibrate", str(csv), "--width", "640", "--height", "360", "--K", str(kfile),
                 "--out", str(out2)]) == 0
    got = load_cameras(out2)[0]
    assert _rot_err_deg(got.R, cam.R) < 1e-6
    np.testing.assert_allclose(got.t, cam.t, atol=1e-6)


def test_cli_qualisys(tmp_path):
    from pathlib import Path

    qca = Path("/work/shared/data/video/pose2sim/Calib.qca.txt")
    if not qca.is_file():
        pytest.skip("pose2sim sample data not present")
    out = tmp_path / "cameras.json"
    assert main(["calibrate", "--qualisys", str(qca), "--out", str(out)]) == 0
    assert len(load_cameras(out)) == 4


@pytest.mark.parametrize("content, message", [
    ({"points": [{"world": [0, 0, 0], "image": [1, 2]}] * 5}, "at least 6"),
    ({"world": [[0, 0, 0]] * 6, "image": [[1, 2]] * 5}, "'image' must be N x 2"),
    ({"world": [[0, 0, float("nan")]] * 6, "image": [[1, 2]] * 6}, "finite"),
    ({"points": [{"world": [0, 0]}] * 6}, "'points'"),
    ({"foo": 1}, "needs field 'points'"),
])
def test_bad_points_file_exit_2_and_no_output(tmp_path, capsys, content, message):
    p = tmp_path / "pts.json"
    p.write_text(json.dumps(content))
    out = tmp_path / "camera.json"
    assert main(["calibrate", str(p), "--width", "64", "--height", "48", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(p) in err
    assert not out.exists()


def test_missing_size_and_missing_file(tmp_path, data, capsys):
    cam, world, image, _ = data
    p = tmp_path / "pts.json"
    p.write_text(json.dumps({"world": world.tolist(), "image": image.tolist()}))
    assert main(["calibrate", str(p), "--out", str(tmp_path / "c.json")]) == 2
    assert "width" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path / "nope.json"), "--width", "9", "--height", "9"]) == 2
    with pytest.raises(ValueError, match="line 2"):
        bad = tmp_path / "bad.csv"
        bad.write_text("x,y,z,u,v\n1,2,three,4,5\n")
        load_correspondences(bad)
