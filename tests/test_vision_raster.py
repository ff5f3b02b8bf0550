"""Soft silhouette rasterizer against exact ray casting, a naive per-pixel loop, finite
differences; the exact ray caster against trimesh's."""

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.models import BOX, CAPSULE, get_body_model
from physcap_jax.io.camera import Camera
from physcap_jax.vision.camera import stack_cameras
from physcap_jax.vision.raster import Rasterizer, random_poses, threshold
from physcap_jax.vision.raycast import exact_depth, exact_silhouettes, world_geoms


@pytest.fixture(scope="module")
def body():
    return get_body_model("vondrak18")


@pytest.fixture(scope="module")
def rz(body):
    return Rasterizer(body)


def _scene(body, rz, n, width, height, seed=0, fov=70.0):
    """n random poses (pelvis at (0, 0, 1)) and per pose a camera 3-4.5 m away looking at
    the body from a random direction; returns (xpos, xquat) float64 numpy and cameras."""
    q = random_poses(body, n, seed=seed)
    xpos, xquat = jax.vmap(rz.kin.forward)(jnp.asarray(q, jnp.float32))
    rng = np.random.default_rng(seed + 1)
    cams = []
    for _ in range(n):
        az, el, dist = rng.uniform(0, 2 * np.pi), rng.uniform(-0.2, 0.6), rng.uniform(3, 4.5)
        eye = np.array([dist * np.cos(az) * np.cos(el), dist * np.sin(az) * np.cos(el),
                        1.0 + dist * np.sin(el)])
        cams.append(Camera.look_at(eye, np.array([0, 0, 1.0]) + rng.uniform(-0.3, 0.3, 3),
                                   width, height, fov_x_deg=fov))
    return np.asarray(xpos, np.float64), np.asarray(xquat, np.float64), cams


def _ious(body, rz, n, width, height, seed=0, hard=False):
    """IoU of our mask (the soft mask thresholded at 0.5, or hard=True) with the exact one."""
    xpos, xquat, cams = _scene(body, rz, n, width, height, seed)
    ious, fill = [], []
    for i, cam in enumerate(cams):
        m = rz(jnp.asarray(xpos[i:i + 1], jnp.float32), jnp.asarray(xquat[i:i + 1],
               jnp.float32), stack_cameras(cam), sharpness=50.0, hard=hard)
        ours = np.asarray(threshold(m))[0, 0]
        exact = exact_silhouettes(body, xpos[i], xquat[i], cam)
        ious.append((ours & exact).sum() / max((ours | exact).sum(), 1))
        fill.append(exact.mean())
    return np.array(ious), np.array(fill)


def test_iou_against_exact_ray_casting_640x360(body, rz):
    ious, fill = _ious(body, rz, 3, 640, 360, seed=0)
    assert np.all(fill > 0.005)  # the body is in the image, not a speck
    assert ious.min() >= 0.97 and ious.mean() >= 0.99, ious


def test_iou_against_exact_ray_casting_160x90(body, rz):
    ious, _ = _ious(body, rz, 16, 160, 90, seed=10, hard=True)
    assert ious.min() >= 0.90 and ious.mean() >= 0.97, ious


@pytest.mark.slow
def test_iou_many_random_poses(body, rz):
    big, _ = _ious(body, rz, 100, 640, 360, seed=100)
    small, _ = _ious(body, rz, 300, 160, 90, seed=200)
    print(f"IoU 640x360: mean {big.mean():.4f} worst {big.min():.4f}; "
          f"160x90: mean {small.mean():.4f} worst {small.min():.4f}")
    assert big.min() >= 0.97 and small.min() >= 0.90


def test_exact_ray_casting_matches_trimesh(body, rz):
    import trimesh

    xpos, xquat, cams = _scene(body, rz, 1, 320, 180, seed=3, fov=50.0)
    cam = cams[0]
    meshes = []
    for typ, c, rot, size in world_geoms(body, xpos[0], xquat[0]):
        if typ == CAPSULE:
            m = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[24, 24])
        elif typ == BOX:
            m = trimesh.creation.box(extents=2 * size)
        else:
            m = trimesh.creation.icosphere(4, size[0])
        tf = np.eye(4)
        tf[:3, :3], tf[:3, 3] = rot, c
        meshes.append(m.apply_transform(tf))
    # an independent rendering: every mesh triangle projected with cv2 and filled (1/256 px
    # precision; cv2 also sets pixels the triangle edges touch, so this is a slight superset)
    mesh = trimesh.util.concatenate(meshes)
    rvec, _ = cv2.Rodrigues(cam.R)
    uv, _ = cv2.projectPoints(mesh.vertices, rvec, cam.t, cam.K, cam.dist)
    tri = np.round(uv[:, 0][mesh.faces] * 256).astype(np.int32)
    img = np.zeros((cam.height, cam.width), np.uint8)
    for t in tri:
        cv2.fillConvexPoly(img, t, 1, lineType=cv2.LINE_8, shift=8)
    hit = img > 0
    exact = exact_silhouettes(body, xpos[0], xquat[0], cam)
    assert exact.sum() > 100
    # only boundary pixels may differ (tessellation, the fill rule of cv2)
    assert (exact & hit).sum() / (exact | hit).sum() > 0.9
    assert (exact & ~hit).sum() <= 0.01 * exact.sum()
    grown = cv2.dilate(exact.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert not np.any(hit & ~grown)
    depth = exact_depth(body, xpos[0], xquat[0], cam)
    assert np.all(depth[exact] > 2.0) and np.all(depth[exact] < 6.0)


# -- a naive per-pixel reference, built from cv2 and brute force ------------------------

def _ellipse_halfwidth(cam, c_world, r, across):
    """Half-width across `across` (2,) of the exact projection of a sphere, from points of
    its contour circle projected with cv2."""
    s = cam.R @ c_world + cam.t
    dd = s @ s
    centre = s * (1 - r * r / dd)
    rad = r * np.sqrt(dd - r * r) / np.sqrt(dd)
    e1 = np.cross(s, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(s / np.sqrt(dd), e1)
    a = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    pts = centre + rad * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.zeros(5))
    proj = uv[:, 0] @ across
    return 0.5 * (proj.max() - proj.min())


def _naive_distance(body, xpos, xquat, cam):
    """Signed distance (H, W) in pixels by a Python loop over pixels and primitives."""
    rvec, _ = cv2.Rodrigues(cam.R)
    prims = []
    for typ, c, rot, size in world_geoms(body, xpos, xquat):
        if typ == CAPSULE:
            ends = np.stack([c + rot[:, 2] * size[1], c - rot[:, 2] * size[1]])
            uv, _ = cv2.projectPoints(ends, rvec, cam.t, cam.K, cam.dist)
            uv = uv[:, 0]
            axis = (uv[1] - uv[0]) / np.linalg.norm(uv[1] - uv[0])
            across = np.array([-axis[1], axis[0]])
            r = [_ellipse_halfwidth(cam, e, size[0], across) for e in ends]
            t = np.linspace(0, 1, 4001)
            prims.append(("cap", uv[0] + t[:, None] * (uv[1] - uv[0]), r[0] + t * (r[1] - r[0])))
        else:
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                for sz in (-1, 1)]) * size @ rot.T + c
            uv, _ = cv2.projectPoints(corners, rvec, cam.t, cam.K, cam.dist)
            prims.append(("box", cv2.convexHull(uv[:, 0].astype(np.float32)), None))
    out = np.full((cam.height, cam.width), -np.inf)
    for v in range(cam.height):
        for u in range(cam.width):
            best = -np.inf
            for kind, a, b in prims:
                if kind == "cap":  # hull of two discs = union of the interpolated discs
                    d = np.max(b - np.hypot(u - a[:, 0], v - a[:, 1]))
                else:
                    d = cv2.pointPolygonTest(a, (float(u), float(v)), True)
                best = max(best, d)
            out[v, u] = best
    return out


def test_vectorised_matches_naive_pixel_loop(body, rz):
    xpos, xquat, cams = _scene(body, rz, 2, 24, 16, seed=5, fov=40.0)
    xpos, xquat, cams = xpos[1:], xquat[1:], cams[1:]
    for i, cam in enumerate(cams):
        ref = _naive_distance(body, xpos[i], xquat[i], cam)
        with jax.enable_x64(True):
            ours = np.asarray(rz.distance(jnp.asarray(xpos[i:i + 1]), jnp.asarray(
                xquat[i:i + 1]), stack_cameras(cam, dtype=jnp.float64)))[0, 0]
        inside = ref > 0
        assert 20 < inside.sum() < inside.size - 20
        np.testing.assert_array_equal(ours > 0, inside)
        np.testing.assert_allclose(ours[inside], ref[inside], atol=2e-3)
        # outside, box distances are the max of edge-line distances: never farther
        assert np.all(ours >= ref - 2e-3)


def _fd_check(f, x, grad, idx, eps=1e-6, rtol=1e-5):
    """Central differences of f at x along the flat indices idx against grad."""
    x = np.asarray(x)
    for j in idx:
        d = np.zeros(x.size)
        d[j] = eps
        d = d.reshape(x.shape)
        fd = (float(f(x + d)) - float(f(x - d))) / (2 * eps)
        g = np.asarray(grad).reshape(-1)[j]
        assert abs(g - fd) <= rtol * max(1.0, abs(fd)), (j, g, fd)


def test_gradients_match_finite_differences_float64(body, rz):
    """jax.grad w.r.t. the body states (positions, quaternions) and the camera translation
    against central differences (float64); finite gradients with parts behind the camera
    (the same compiled function). Through q: the slow test below (chain rule with FK)."""
    q0 = random_poses(body, 1, seed=7)
    cam = _scene(body, rz, 1, 32, 18, seed=7, fov=45.0)[2][0]
    # a camera between the thighs looking up at the torso: parts behind and at the camera
    inside = Camera.look_at([0.0, 0.0, 0.75], [0.0, 0.05, 2.0], 32, 18, fov_x_deg=90,
                            up=(1.0, 0.0, 0.0))
    rng = np.random.default_rng(8)
    with jax.enable_x64(True):
        ca = stack_cameras(cam, dtype=jnp.float64)
        w = jnp.asarray(rng.standard_normal((1, 1, 18, 32)))
        vg = jax.jit(jax.value_and_grad(
            lambda xp, xq, c: jnp.sum(w * rz(xp, xq, c, sharpness=0.5)), argnums=(0, 1, 2)))
        xp, xq = jax.vmap(rz.kin.forward)(jnp.asarray(q0))
        _, (gx, gqt, gc) = vg(xp, xq, ca)
        assert np.abs(np.asarray(gx)).max() > 1e-3  # the masks do depend on the pose
        # positions of a box part (pelvis, thorax) and capsule parts (arms, legs)
        parts = [0, 2, 4, 5, 7, 10, 11]
        _fd_check(lambda x: vg(jnp.asarray(x), xq, ca)[0], xp, gx,
                  [3 * b + k for b in parts for k in range(3)])
        _fd_check(lambda x: vg(xp, jnp.asarray(x), ca)[0], xq, gqt,
                  [4 * b + k for b in (0, 4, 11) for k in range(4)])
        _fd_check(lambda t: vg(xp, xq, eqx.tree_at(lambda c: c.t, ca, jnp.asarray(t)))[0],
                  ca.t, gc.t, range(3))
        stand = jax.vmap(rz.kin.forward)(jnp.asarray(rz.kin.stand_pose(jnp.float64))[None])
        val, grads = vg(*stand, stack_cameras(inside, dtype=jnp.float64))
        assert np.isfinite(float(val))
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))


@pytest.mark.slow
def test_gradients_through_q_match_finite_differences_float64(body, rz):
    q0 = random_poses(body, 1, seed=7)
    cam = _scene(body, rz, 1, 32, 18, seed=7, fov=45.0)[2][0]
    with jax.enable_x64(True):
        ca = stack_cameras(cam, dtype=jnp.float64)
        w = jnp.asarray(np.random.default_rng(8).standard_normal((1, 1, 18, 32)))
        vg = jax.jit(jax.value_and_grad(
            lambda q: jnp.sum(w * rz.masks_from_q(q, ca, sharpness=0.5))))
        _, g = vg(jnp.asarray(q0))
        _fd_check(lambda q: vg(jnp.asarray(q))[0], q0, g, [0, 2, 3, 5, 8, 12, 20, 30])


def test_batch_views_hard_mode_and_no_retrace(body, rz):
    xpos, xquat, cams = _scene(body, rz, 3, 40, 24, seed=9)
    ca = stack_cameras(cams[:2])
    xp, xq = jnp.asarray(xpos, jnp.float32), jnp.asarray(xquat, jnp.float32)
    soft = rz(xp, xq, ca, sharpness=3.0)
    assert soft.shape == (3, 2, 24, 40)
    s = np.asarray(soft)
    assert s.min() >= 0 and s.max() <= 1 and s.max() > 0.9 and s.min() < 0.01
    # per pose and view: the same as with the poses and views in another order
    swapped = rz(xp[::-1], xq[::-1], stack_cameras(cams[1::-1]), sharpness=3.0)
    np.testing.assert_allclose(np.asarray(swapped)[::-1, ::-1], s, atol=1e-6)
    n = rz._jit_masks._cache_size()
    rz(xp * 1.01, xq, stack_cameras(cams[1:3]), sharpness=7.0)
    assert rz._jit_masks._cache_size() == n  # new cameras, poses, sharpness: no retrace


def test_bench_render_rows(capsys):
    """`physcap bench render --json` prints SPEC rows (tiny run, no reference)."""
    import json

    from physcap_jax.cli.main import main

    assert main(["bench", "render", "--json", "--batches", "2", "--min-time", "0.05",
                 "--no-reference"]) == 0
    out = capsys.readouterr()
    rows = json.loads(out.out)
    assert len(rows) == 1
    r = rows[0]
    assert set(r) >= {"name", "batch", "per_s", "unit", "compile_s", "peak_rss_mb",
                      "reference", "reference_per_s", "ratio"}
    assert r["batch"] == 2 and r["unit"] == "poses" and r["per_s"] > 0 and r["compile_s"] > 0
    assert r["reference"] is None and r["ratio"] is None
    assert "bench render" in out.err


@pytest.mark.slow
def test_bench_render_with_reference(capsys):
    import json

    from physcap_jax.cli.main import main

    assert main(["bench", "render", "--json", "--batches", "1,64", "--min-time", "0.2"]) == 0
    rows = json.loads(capsys.readouterr().out)
    ours = [r for r in rows if r["reference"] is not None]
    assert len(ours) == 2 and len(rows) == 4
    for r in ours:
        assert abs(r["ratio"] - r["per_s"] / r["reference_per_s"]) < 1e-9 * r["ratio"]


def test_spheres_and_vondrak13_against_exact():
    """The sphere path (vondrak13 with a spherical head and a sphere on the pelvis) and
    rotated capsules (the clavicles)."""
    import dataclasses

    from physcap_jax.body.models import SPHERE, Geom

    base = get_body_model("vondrak13")
    parts = list(base.parts)
    parts[2] = dataclasses.replace(parts[2], geoms=(Geom(SPHERE, (0.11, 0, 0), (0.01, 0, 0)),))
    parts[0] = dataclasses.replace(parts[0], geoms=parts[0].geoms + (
        Geom(SPHERE, (0.12, 0, 0), (0, 0.05, 0)),))
    body = dataclasses.replace(base, parts=tuple(parts))
    rz = Rasterizer(body)
    assert (rz.nsphere, rz.ncapsule, rz.nbox) == (2, 10, 2)
    ious, _ = _ious(body, rz, 6, 160, 90, seed=21, hard=True)
    assert ious.min() >= 0.95 and ious.mean() >= 0.98, ious
