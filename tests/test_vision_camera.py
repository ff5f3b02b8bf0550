"""Cameras: files and validation, projection against cv2.projectPoints, Qualisys import."""

import json
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.io.camera import Camera, import_qualisys, load_cameras, save_cameras
from physcap_jax.vision.camera import project, stack_cameras

QCA = Path("/work/shared/data/video/pose2sim/Calib.qca.txt")


def _random_camera(rng, width=640, height=360, dist=True):
    eye = rng.uniform([-4, -4, 0.5], [4, 4, 2.5])
    target = rng.uniform([-0.3, -0.3, 0.6], [0.3, 0.3, 1.2])
    cam = Camera.look_at(eye, target, width, height, fov_x_deg=rng.uniform(40, 80))
    K = cam.K.copy()
    K[1, 1] *= rng.uniform(0.95, 1.05)
    K[:2, 2] += rng.uniform(-20, 20, 2)
    d = np.array([rng.uniform(-0.3, 0.1), rng.uniform(-0.1, 0.2), rng.uniform(-0.01, 0.01),
                  rng.uniform(-0.01, 0.01), rng.uniform(-0.05, 0.05)]) if dist else np.zeros(5)
    return Camera(width, height, K, cam.R, cam.t, d)


def _cv2_project(cam, pts):
    rvec, _ = cv2.Rodrigues(cam.R)
    uv, _ = cv2.projectPoints(np.asarray(pts, np.float64), rvec, cam.t, cam.K, cam.dist)
    return uv[:, 0]


def test_project_matches_cv2_project_points_float64():
    rng = np.random.default_rng(1)
    cams = [_random_camera(rng) for _ in range(3)]
    pts = rng.uniform([-1, -1, 0], [1, 1, 2], (200, 3))
    with jax.enable_x64(True):
        ca = stack_cameras(cams, dtype=jnp.float64)
        uv, depth = jax.jit(project)(ca, jnp.asarray(pts))
        uv, depth = np.asarray(uv), np.asarray(depth)
    assert uv.shape == (200, 3, 2) and depth.shape == (200, 3)
    for v, cam in enumerate(cams):
        ref = _cv2_project(cam, pts)
        np.testing.assert_allclose(uv[:, v], ref, atol=1e-8, rtol=0)
        np.testing.assert_allclose(depth[:, v], (pts @ cam.R.T + cam.t)[:, 2], atol=1e-12)


def test_skew_is_applied():
    """cv2.projectPoints ignores K[0, 1]; we apply it (u = fx x + s y + cx)."""
    cam = _random_camera(np.random.default_rng(9), dist=False)
    K = cam.K.copy()
    K[0, 1] = 3.0
    skewed = Camera(cam.width, cam.height, K, cam.R, cam.t)
    pts = np.random.default_rng(10).uniform(-0.5, 0.5, (5, 3))
    pc = pts @ cam.R.T + cam.t
    with jax.enable_x64(True):
        uv = np.asarray(project(stack_cameras(skewed, dtype=jnp.float64), jnp.asarray(pts))[0])
    np.testing.assert_allclose(uv[:, 0, 0] - _cv2_project(cam, pts)[:, 0],
                               3.0 * pc[:, 1] / pc[:, 2], atol=1e-9)


def test_project_float32_close_to_cv2_and_batch_shapes():
    rng = np.random.default_rng(2)
    cams = [_random_camera(rng) for _ in range(2)]
    pts = rng.uniform([-1, -1, 0], [1, 1, 2], (4, 5, 3))
    uv, depth = project(stack_cameras(cams), jnp.asarray(pts, jnp.float32))
    assert uv.shape == (4, 5, 2, 2) and depth.shape == (4, 5, 2)
    for v, cam in enumerate(cams):
        ref = _cv2_project(cam, pts.reshape(-1, 3)).reshape(4, 5, 2)
        np.testing.assert_allclose(np.asarray(uv[..., v, :]), ref, atol=0.02)


def test_points_behind_camera_are_finite_and_flagged_with_finite_gradients():
    cam = _random_camera(np.random.default_rng(3), dist=True)
    ca = stack_cameras(cam)
    # behind, exactly at the camera centre, and at the near plane
    behind = cam.center - 0.5 * cam.forward
    pts = jnp.asarray(np.stack([behind, cam.center, cam.center + 1e-4 * cam.forward,
                                cam.center + 2.0 * cam.forward]), jnp.float32)
    uv, depth = jax.jit(project)(ca, pts)
    assert np.all(np.isfinite(np.asarray(uv)))
    np.testing.assert_array_equal(np.asarray(depth[:, 0] <= 1e-3), [True, True, True, False])
    g = jax.jit(jax.grad(lambda p: jnp.sum(project(ca, p)[0] ** 2)))(pts)
    assert np.all(np.isfinite(np.asarray(g)))
    gc = jax.jit(jax.grad(lambda c: jnp.sum(project(c, pts)[0])))(ca)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(gc))


def test_project_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    cam = _random_camera(rng)
    pts = rng.uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 1.5], (6, 3))
    with jax.enable_x64(True):
        ca = stack_cameras(cam, dtype=jnp.float64)
        w = jnp.asarray(rng.standard_normal((6, 1, 2)))
        f = jax.jit(lambda p: jnp.sum(w * project(ca, p)[0]))
        g = np.asarray(jax.grad(f)(jnp.asarray(pts)))
        eps = 1e-6
        fd = np.zeros_like(pts)
        for i in range(6):
            for j in range(3):
                d = np.zeros_like(pts)
                d[i, j] = eps
                fd[i, j] = (f(jnp.asarray(pts + d)) - f(jnp.asarray(pts - d))) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6)


def test_vmap_over_camera_sets():
    rng = np.random.default_rng(5)
    sets = [stack_cameras([_random_camera(rng) for _ in range(2)]) for _ in range(3)]
    batched = jax.tree.map(lambda *x: jnp.stack(x), *sets)
    pts = jnp.asarray(rng.uniform(-0.5, 0.5, (7, 3)), jnp.float32)
    uv, _ = jax.jit(jax.vmap(project, in_axes=(0, None)))(batched, pts)
    for k in range(3):
        np.testing.assert_allclose(np.asarray(uv[k]), np.asarray(project(sets[k], pts)[0]),
                                   atol=1e-4, rtol=1e-5)


def test_resized_matches_resampled_pixel_centres():
    cam = _random_camera(np.random.default_rng(6), 640, 360, dist=False)
    small = cam.resized(160, 90)
    assert (small.width, small.height) == (160, 90)
    pts = np.random.default_rng(7).uniform(-0.5, 0.5, (20, 3))
    big_uv, small_uv = _cv2_project(cam, pts), _cv2_project(small, pts)
    # pixel centres: u_small = (u_big + 0.5) / 4 - 0.5
    np.testing.assert_allclose(small_uv, (big_uv + 0.5) / 4 - 0.5, atol=1e-9)
    np.testing.assert_allclose(cam.resized(160, 90).resized(640, 360).K, cam.K, atol=1e-9)


def test_center_and_look_at():
    cam = Camera.look_at([3.0, -2.0, 1.5], [0.0, 0.0, 1.0], 160, 90)
    np.testing.assert_allclose(cam.center, [3.0, -2.0, 1.5], atol=1e-12)
    uv = _cv2_project(cam, np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]))
    np.testing.assert_allclose(uv[0], [79.5, 44.5], atol=1e-9)
    assert uv[1, 1] < uv[0, 1]  # world up is image up


def test_save_load_roundtrip_both_forms(tmp_path):
    rng = np.random.default_rng(8)
    cams = [_random_camera(rng) for _ in range(3)]
    one = save_cameras(tmp_path / "camera.json", cams[:1])
    assert "cameras" not in json.loads(one.read_text())
    many = save_cameras(tmp_path / "cameras.json", cams)
    assert len(json.loads(many.read_text())["cameras"]) == 3
    for path, ref in ((one, cams[:1]), (many, cams), (tmp_path, cams)):
        got = load_cameras(path)
        assert len(got) == len(ref)
        for a, b in zip(got, ref):
            for k in ("K", "R", "t", "dist"):
                np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
            assert (a.width, a.height) == (b.width, b.height)
    assert not list(tmp_path.glob(".*tmp*"))


def _write(tmp_path, obj, name="camera.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("K"), "missing camera field 'K'"),
    (lambda d: d.update(width=0), "'width' must be a positive integer"),
    (lambda d: d.update(height=9.5), "'height' must be a positive integer"),
    (lambda d: d.update(K=[[100, 0, 80], [0, 100, 45], [0, 0, 2]]), "last row"),
    (lambda d: d.update(K=[[0, 0, 80], [0, 100, 45], [0, 0, 1]]), "'K'"),
    (lambda d: d.update(K=[[100, 0, 80], [0, float("nan"), 45], [0, 0, 1]]), "finite"),
    (lambda d: d.update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 1.01]]), "not orthonormal"),
    (lambda d: d.update(R=[[-1, 0, 0], [0, 1, 0], [0, 0, 1]]), "det"),
    (lambda d: d.update(t=[0, 0]), "'t' must have shape"),
    (lambda d: d.update(dist=[0.1, 0.2]), "'dist'"),
    (lambda d: d.update(focal=3), "unknown camera field 'focal'"),
])
def test_invalid_camera_files_name_file_and_field(tmp_path, change, message):
    d = Camera.look_at([3, 0, 1], [0, 0, 1]).to_dict()
    change(d)
    p = _write(tmp_path, d)
    with pytest.raises(ValueError, match=message) as e:
        load_cameras(p)
    assert str(p) in str(e.value)


def test_invalid_cameras_list_names_index_and_missing_file(tmp_path):
    good = Camera.look_at([3, 0, 1], [0, 0, 1]).to_dict()
    bad = dict(good, R=[[1, 0, 0], [0, 0, 1], [0, 1, 0]])  # det -1
    p = _write(tmp_path, {"cameras": [good, bad]}, "cameras.json")
    with pytest.raises(ValueError, match=r"cameras\[1\].*'R'"):
        load_cameras(p)
    with pytest.raises(FileNotFoundError):
        load_cameras(tmp_path / "nope.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_cameras(tmp_path / "broken.json")


def test_stack_requires_one_image_size():
    a = Camera.look_at([3, 0, 1], [0, 0, 1], 160, 90)
    b = Camera.look_at([0, 3, 1], [0, 0, 1], 320, 180)
    with pytest.raises(ValueError, match="different image sizes"):
        stack_cameras([a, b])
    s = stack_cameras([a, b], 160, 90)
    assert s.K.shape == (2, 3, 3) and (s.width, s.height) == (160, 90)
    np.testing.assert_allclose(np.asarray(s.K[1]), b.resized(160, 90).K, rtol=1e-6)


@pytest.mark.skipif(not QCA.is_file(), reason="pose2sim sample data not present")
def test_import_qualisys_lab_geometry():
    cams = import_qualisys(QCA)
    assert [c.name for c in cams] == ["cam01", "cam02", "cam03", "cam04"]
    centres = np.stack([c.center for c in cams])
    dist_xy = np.linalg.norm(centres[:, :2], axis=1)
    assert np.all((dist_xy > 1.5) & (dist_xy < 6.0)), centres
    assert np.all((centres[:, 2] > 1.0) & (centres[:, 2] < 3.0)), centres  # above the floor
    volume_centre = np.array([0.0, 0.0, 1.0])
    for c in cams:
        assert (c.width, c.height) == (1088, 1920)
        assert 1600 < c.K[0, 0] < 1750 and abs(c.K[0, 2] - 544) < 40
        to_centre = volume_centre - c.center
        cos = c.forward @ to_centre / np.linalg.norm(to_centre)
        assert cos > 0.9, (c.name, cos)  # looks toward the capture volume
        assert -c.R[1] @ [0, 0, 1] > 0.8  # image up is world up (z-up world)
    uv, depth = project(stack_cameras(cams), jnp.asarray([volume_centre, [0, 0, 0.05],
                                                          [0, 0, 1.8]], jnp.float32))
    uv, depth = np.asarray(uv), np.asarray(depth)
    assert np.all(depth > 1.0)
    assert np.all((uv[..., 0] > 0) & (uv[..., 0] < 1088) & (uv[..., 1] > 0) & (uv[..., 1] < 1920))
    # a standing person's feet are below the head in every image
    assert np.all(uv[1, :, 1] > uv[2, :, 1])


def test_import_qualisys_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        import_qualisys(tmp_path / "missing.qca.txt")
    p = tmp_path / "bad.qca.txt"
    p.write_text("<calibration><cameras><camera serial='c1'><fov_video left='0' top='0' "
                 "right='99' bottom='99'/></camera></cameras></calibration>")
    with pytest.raises(ValueError, match="camera c1: missing intrinsic.focalLengthU"):
        import_qualisys(p)
