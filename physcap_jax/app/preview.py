"""Quick OpenCV preview videos of simulated or captured motion.

Host-side numpy + OpenCV only, so a preview can be written without JAX. The
renderer is a painter's-algorithm rasteriser of primitive shapes: good enough
to judge a motion (balance, contacts, penetration), not a photorealistic
render. Cameras are :class:`physcap_jax.io.camera.Camera` records (docs/formats.md,
"Cameras"): OpenCV pinhole, ``x_cam = R @ x_world + t``, x right, y down, z forward;
world z up, metres; the renderer does not apply lens distortion.

Geometry input (``geoms``) is a dict of numpy arrays, G primitives:
    type (G,) int: 0 sphere, 1 capsule, 2 box.
    size (G, 3): sphere [r, 0, 0]; capsule [r, half_length, 0] (axis = local z);
        box half extents.
    body (G,) int: index of the body part (or free object) carrying the geom.
    pos (G, 3), quat (G, 4) wxyz: placement in the body frame (relative to
        its centre of mass).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from physcap_jax.body.models import BOX, CAPSULE, SPHERE
from physcap_jax.io.atomic import atomic_path
from physcap_jax.io.camera import Camera
from physcap_jax.io.scene import Environment, FreeObject
from physcap_jax.math.rotations import quat_to_mat_np

__all__ = [
    "BOX",
    "CAPSULE",
    "SPHERE",
    "default_camera",
    "geoms_from_model",
    "geoms_from_objects",
    "project_points",
    "render_frame",
    "render_preview",
]


NEAR = 0.05  # m; geometry closer than this to the camera plane is clipped

# Colours are BGR (OpenCV).
_BACKGROUND = (232, 222, 208)
_GROUND = (196, 205, 200)
_GRID = (160, 168, 164)
_OUTLINE = (40, 40, 40)
_CONTACT = (40, 40, 220)
_STATIC_BOX = (150, 170, 190)
_OBJECT = (60, 150, 230)
_PALETTE = np.array([
    (180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
    (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23),
], dtype=np.float64)
_LIGHT = np.array([0.3, -0.5, 1.0]) / np.linalg.norm([0.3, -0.5, 1.0])
_SHADOW_ALPHA = 0.35

_SHIFT = 4  # sub-pixel bits for OpenCV drawing (anti-aliased edges at fractional positions)
_SCALE = 1 << _SHIFT
_MAX_PX = 1e5  # clamp projected coordinates so that int32 drawing cannot overflow


# --------------------------------------------------------------------------- cameras


def default_camera(center, width: int = 640, height: int = 360, distance: float = 4.0,
                   direction=(0.8, -1.0, 0.4), hfov_deg: float = 60.0) -> Camera:
    """Three-quarter view of ``center`` from ``distance`` metres.

    The default ``direction`` (from the centre towards the camera) is -y and
    +x, raised by about 17 degrees: the body models stand facing +x with their
    left along +y, so the character is seen from its front-right, the sagittal
    plane (walking, falls, pushes along x) stays readable and the ground grid
    is visible. World z appears up in the image (in a view straight along z, world y
    does, or x when the view is close to y).

    Args:
        center: (3,) point looked at (world, m).
        width, height: Image size in pixels.
        distance: Camera-to-centre distance (m).
        direction: (3,) direction from the centre to the camera (normalised here).
        hfov_deg: Horizontal field of view (deg).

    Returns:
        A distortion-free :class:`physcap_jax.io.camera.Camera` of ``width`` x ``height``
        pixels (:meth:`Camera.look_at`) whose principal point is (width / 2, height / 2).
    """
    d = np.asarray(direction, dtype=np.float64)
    d /= np.linalg.norm(d)
    c = np.asarray(center, dtype=np.float64)
    eye = c + distance * d
    fwd = c - eye
    if np.linalg.norm(fwd) < 1e-12:
        raise ValueError("default_camera: distance must be > 0")
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(np.cross(fwd, up)) < 1e-9:  # looking along z: any image right will do
        up = np.array([0.0, 1.0, 0.0]) if abs(fwd[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    cam = Camera.look_at(eye, c, width, height, fov_x_deg=hfov_deg, up=up)
    K = cam.K.copy()
    K[:2, 2] = (width / 2, height / 2)
    return Camera(cam.width, cam.height, K, cam.R, cam.t)


def project_points(camera: Camera, pts) -> tuple[np.ndarray, np.ndarray]:
    """Projects world points as the renderer does (pinhole; distortion is not applied).

    Args:
        camera: The camera (its own image size; see :func:`render_preview` for rendering
            at another size).
        pts: (..., 3) world points.

    Returns:
        ``(uv, depth)``: (..., 2) pixel coordinates and (...,) camera-z depths.
        ``uv`` is NaN for points with depth <= 0 (behind the camera).
    """
    p = np.asarray(pts, dtype=np.float64) @ camera.R.T + camera.t
    depth = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p[..., :2] / depth[..., None]
    uv = xy @ camera.K[:2, :2].T + camera.K[:2, 2]
    uv[depth <= 0] = np.nan
    return uv, depth


# --------------------------------------------------------------------------- geometry input


def _empty_geoms() -> dict[str, np.ndarray]:
    return {"type": np.zeros(0, int), "size": np.zeros((0, 3)), "body": np.zeros(0, int),
            "pos": np.zeros((0, 3)), "quat": np.zeros((0, 4))}


def geoms_from_objects(objects: Sequence[FreeObject]) -> dict[str, np.ndarray]:
    """Geoms of the scene's free objects (geom i on object i, at its centre).

    Converts scene sizes (box full extents, capsule [r, segment length]) to the
    geom convention (box half extents, capsule [r, half length, 0]).
    """
    g = _empty_geoms()
    if not objects:
        return g
    types, sizes = [], []
    for o in objects:
        if o.shape == "box":
            types.append(BOX)
            sizes.append([0.5 * s for s in o.size])
        elif o.shape == "sphere":
            types.append(SPHERE)
            sizes.append([o.size[0], 0.0, 0.0])
        elif o.shape == "capsule":
            types.append(CAPSULE)
            sizes.append([o.size[0], 0.5 * o.size[1], 0.0])
        else:
            raise ValueError(f"unknown object shape {o.shape!r}")
    n = len(objects)
    return {"type": np.array(types), "size": np.array(sizes, dtype=np.float64),
            "body": np.arange(n), "pos": np.zeros((n, 3)),
            "quat": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))}


def geoms_from_model(model: Any) -> dict[str, np.ndarray]:
    """Geoms of a body model whose ``parts[i].geoms`` hold ``type, size, pos, quat``."""
    rows = [(i, g) for i, part in enumerate(model.parts) for g in part.geoms]
    if not rows:
        return _empty_geoms()
    return {
        "type": np.array([int(g.type) for _, g in rows]),
        "size": np.array([list(g.size) + [0.0] * (3 - len(g.size)) for _, g in rows], float),
        "body": np.array([i for i, _ in rows]),
        "pos": np.array([g.pos for _, g in rows], dtype=np.float64),
        "quat": np.array([g.quat for _, g in rows], dtype=np.float64),
    }


def _check_geoms(geoms: Mapping[str, Any], n_bodies: int, what: str) -> dict[str, np.ndarray]:
    try:
        g = {
            "type": np.asarray(geoms["type"], dtype=np.int64).reshape(-1),
            "size": np.asarray(geoms["size"], dtype=np.float64),
            "body": np.asarray(geoms["body"], dtype=np.int64).reshape(-1),
            "pos": np.asarray(geoms["pos"], dtype=np.float64),
            "quat": np.asarray(geoms["quat"], dtype=np.float64),
        }
    except KeyError as e:
        raise ValueError(f"{what}: missing key {e.args[0]!r} (need type, size, body, pos, "
                         "quat)") from None
    G = g["type"].shape[0]
    for k, shape in (("size", (G, 3)), ("body", (G,)), ("pos", (G, 3)), ("quat", (G, 4))):
        if g[k].shape != shape:
            raise ValueError(f"{what}.{k}: expected shape {shape}, got {g[k].shape}")
    if G and (g["body"].min() < 0 or g["body"].max() >= n_bodies):
        raise ValueError(f"{what}.body: indices must be in [0, {n_bodies}), got "
                         f"[{g['body'].min()}, {g['body'].max()}]")
    if G and not np.isin(g["type"], (SPHERE, CAPSULE, BOX)).all():
        raise ValueError(f"{what}.type: must be 0 (sphere), 1 (capsule) or 2 (box)")
    return g


def _check_frames(pos, quat, what: str) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(pos, dtype=np.float64)
    quat = np.asarray(quat, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise ValueError(f"{what} positions: expected shape (T, B, 3), got {pos.shape}")
    if quat.shape != pos.shape[:2] + (4,):
        raise ValueError(f"{what} quaternions: expected shape {pos.shape[:2] + (4,)}, "
                         f"got {quat.shape}")
    return pos, quat


# --------------------------------------------------------------------------- drawing


class _View:
    """Camera for one render: world -> camera transform, projection, clipping."""

    def __init__(self, camera: Camera, size: tuple[int, int]):
        if not isinstance(camera, Camera):
            raise TypeError(f"camera: expected a physcap_jax.io.camera.Camera, got "
                            f"{type(camera).__name__}")
        W, H = int(size[0]), int(size[1])
        self.K = np.diag([W / camera.width, H / camera.height, 1.0]) @ camera.K \
            if (camera.width, camera.height) != (W, H) else camera.K
        self.R, self.t, self.w, self.h = camera.R, camera.t, W, H
        self.f = 0.5 * (self.K[0, 0] + self.K[1, 1])
        self.eye = -self.R.T @ self.t

    def to_cam(self, p: np.ndarray) -> np.ndarray:
        return p @ self.R.T + self.t

    def proj(self, pc: np.ndarray) -> np.ndarray:
        """Camera-frame points (z > 0) -> pixel coordinates, clamped."""
        uv = pc[..., :2] / pc[..., 2:3] @ self.K[:2, :2].T + self.K[:2, 2]
        return np.clip(uv, -_MAX_PX, _MAX_PX)


def _fix(uv: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(uv) * _SCALE).astype(np.int32)


def _pt(uv) -> tuple[int, int]:
    a = _fix(uv)
    return int(a[0]), int(a[1])


def _clip_poly(pc: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon against z >= near."""
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def _clip_segment(a: np.ndarray, b: np.ndarray, near: float = NEAR):
    if a[2] < near and b[2] < near:
        return None
    if a[2] < near:
        a = a + (near - a[2]) / (b[2] - a[2]) * (b - a)
    elif b[2] < near:
        b = b + (near - b[2]) / (a[2] - b[2]) * (a - b)
    return a, b


def _fill_poly(img, view: _View, world_poly: np.ndarray, color, outline=None) -> None:
    pc = _clip_poly(view.to_cam(world_poly))
    if len(pc) < 3:
        return
    pts = _fix(view.proj(pc)).reshape(-1, 1, 2)
    cv2.fillPoly(img, [pts], color, cv2.LINE_AA, _SHIFT)
    if outline is not None:
        cv2.polylines(img, [pts], True, outline, 1, cv2.LINE_AA, _SHIFT)


def _line(img, view: _View, a, b, color, thickness: int = 1) -> None:
    seg = _clip_segment(view.to_cam(np.asarray(a)), view.to_cam(np.asarray(b)))
    if seg is None:
        return
    uv = view.proj(np.stack(seg))
    cv2.line(img, _pt(uv[0]), _pt(uv[1]), color, thickness, cv2.LINE_AA, _SHIFT)


def _shade(color, normal) -> tuple[float, float, float]:
    k = 0.6 + 0.4 * max(0.0, float(np.dot(normal, _LIGHT)))
    return tuple(float(c) * k for c in color)


def _darker(color, k: float = 0.55) -> tuple[float, float, float]:
    return tuple(float(c) * k for c in color)


# Faces of the box with corners ordered by the bits (x, y, z) of their index.
_BOX_SIGNS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]) * 2 - 1
_BOX_FACES = (  # (corner indices in cyclic order, local outward normal)
    ((0, 2, 6, 4), (-1, 0, 0)), ((1, 5, 7, 3), (1, 0, 0)),
    ((0, 4, 5, 1), (0, -1, 0)), ((2, 3, 7, 6), (0, 1, 0)),
    ((0, 1, 3, 2), (0, 0, -1)), ((4, 6, 7, 5), (0, 0, 1)),
)


def _draw_box(img, view: _View, center, rot, half, color) -> None:
    corners = center + (_BOX_SIGNS * half) @ rot.T
    for idx, n_local in _BOX_FACES:
        n = rot @ np.asarray(n_local, dtype=np.float64)
        face = corners[list(idx)]
        # Back-face culling: in a convex box the visible faces never overlap.
        if np.dot(n, view.eye - face.mean(0)) <= 0:
            continue
        _fill_poly(img, view, face, _shade(color, n), _darker(color))


def _draw_capsule(img, view: _View, a, b, r, color) -> None:
    seg = _clip_segment(view.to_cam(a), view.to_cam(b))
    if seg is None:
        return
    ca, cb = seg
    uv = view.proj(np.stack([ca, cb]))
    ra, rb = view.f * r / ca[2], view.f * r / cb[2]
    rm = view.f * r / (0.5 * (ca[2] + cb[2]))
    # Thick lines are the cylinder, circles the caps; the outline pass draws everything
    # one pixel larger in a dark colour first so that overlapping limbs stay distinguishable.
    for col, grow in ((_darker(color, 0.45), 1.0), (color, 0.0)):
        th = int(np.clip(round(2 * rm + 2 * grow), 1, 2000))
        cv2.line(img, _pt(uv[0]), _pt(uv[1]), col, th, cv2.LINE_AA, _SHIFT)
        for c, rr in ((uv[0], ra), (uv[1], rb)):
            rad = int(np.clip(round((rr + grow) * _SCALE), 1, _MAX_PX))
            cv2.circle(img, _pt(c), rad, col, -1, cv2.LINE_AA, _SHIFT)


def _draw_sphere(img, view: _View, c, r, color) -> None:
    cc = view.to_cam(c)
    if cc[2] < NEAR:
        return
    uv = view.proj(cc)
    rad = view.f * r / cc[2]
    cv2.circle(img, _pt(uv), int(np.clip(round((rad + 1) * _SCALE), 1, _MAX_PX)),
               _darker(color, 0.45), -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(img, _pt(uv), int(np.clip(round(rad * _SCALE), 1, _MAX_PX)), color, -1,
               cv2.LINE_AA, _SHIFT)
    # A small highlight towards the light makes spheres read as 3-D.
    hl = uv + np.array([-0.35, -0.35]) * rad
    cv2.circle(img, _pt(hl), int(np.clip(round(0.3 * rad * _SCALE), 1, _MAX_PX)),
               tuple(min(255.0, 0.5 * c + 127.5) for c in color), -1, cv2.LINE_AA, _SHIFT)


def _plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Keep the grid aligned with world x/y when the ground is (nearly) horizontal.
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = a - np.dot(a, n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _ground_layer(view: _View, env: Environment | None, center: np.ndarray,
                  extent: float = 12.0, spacing: float = 0.5) -> np.ndarray:
    img = np.empty((view.h, view.w, 3), np.uint8)
    img[:] = _BACKGROUND
    if env is None or env.ground is None:
        return img
    n = np.asarray(env.ground.normal, dtype=np.float64)
    u, v = _plane_basis(n)
    origin = env.ground.offset * n
    # Grid anchored to the world (not the camera) so that it does not slide between runs.
    cu = round(float(np.dot(center, u)) / spacing) * spacing
    cv_ = round(float(np.dot(center, v)) / spacing) * spacing
    o = origin + cu * u + cv_ * v
    quad = np.array([o + sx * extent * u + sy * extent * v
                     for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    _fill_poly(img, view, quad, _GROUND)
    k = int(round(extent / spacing))
    for i in range(-k, k + 1):
        s = i * spacing
        th = 2 if i == 0 else 1
        _line(img, view, o + s * u - extent * v, o + s * u + extent * v, _GRID, th)
        _line(img, view, o + s * v - extent * u, o + s * v + extent * u, _GRID, th)
    return img


def _world_geoms(pos: np.ndarray, quat: np.ndarray, g: dict[str, np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """World centres (T, G, 3) and rotations (T, G, 3, 3) of all geoms in all frames."""
    rb = quat_to_mat_np(quat)[:, g["body"]]  # (T, G, 3, 3)
    rg = quat_to_mat_np(g["quat"])  # (G, 3, 3)
    centres = pos[:, g["body"]] + np.einsum("tgij,gj->tgi", rb, g["pos"])
    return centres, rb @ rg


def _shadow(img, view: _View, ground, kind: int, c, rot, size) -> None:
    n = np.asarray(ground.normal, dtype=np.float64)

    def flat(p):  # orthographic projection onto the plane: light straight along -normal
        return p - (p @ n - ground.offset)[..., None] * n

    if kind == CAPSULE:
        axis = rot[:, 2] * size[1]
        seg = _clip_segment(view.to_cam(flat(c - axis)), view.to_cam(flat(c + axis)))
        if seg is None:
            return
        uv = view.proj(np.stack(seg))
        th = int(np.clip(round(2 * view.f * size[0] / (0.5 * (seg[0][2] + seg[1][2]))),
                         1, 2000))
        cv2.line(img, _pt(uv[0]), _pt(uv[1]), (0, 0, 0), th, cv2.LINE_AA, _SHIFT)
        return
    if kind == SPHERE:
        pts = c + size[0] * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                                      [0.7, 0.7, 0], [-0.7, 0.7, 0], [0.7, -0.7, 0],
                                      [-0.7, -0.7, 0]])
    else:
        pts = c + (_BOX_SIGNS * size) @ rot.T
    pc = view.to_cam(flat(pts))
    if (pc[:, 2] < NEAR).any():
        return
    hull = cv2.convexHull(_fix(view.proj(pc)).reshape(-1, 1, 2))
    cv2.fillPoly(img, [hull], (0, 0, 0), cv2.LINE_AA, _SHIFT)


def _text(img, text: str, org: tuple[int, int], scale: float) -> None:
    th = max(1, int(round(scale * 2)))
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), th + 2,
                cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), th, cv2.LINE_AA)


class _Scene:
    """Everything a frame needs, prepared once per video."""

    def __init__(self, body_pos, body_quat, geoms, env, camera, size, objects, colors, contact):
        body_pos, body_quat = _check_frames(body_pos, body_quat, "body")
        T, B = body_pos.shape[:2]
        if T < 1:
            raise ValueError("render_preview: need at least one frame")
        self.T = T
        g = _check_geoms(geoms if geoms is not None else _empty_geoms(), B, "geoms")
        self.kinds = [g["type"]]
        self.sizes = [g["size"]]
        centres, rots = _world_geoms(body_pos, body_quat, g)
        self.centres, self.rots = [centres], [rots]
        if colors is None:
            cols = _PALETTE[g["body"] % len(_PALETTE)]
        else:
            cols = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
            if len(cols) != len(g["type"]):
                raise ValueError(f"colors: expected shape ({len(g['type'])}, 3), got "
                                 f"{cols.shape}")
        self.colors = [cols]
        self.contact = None
        if contact is not None:
            c = np.asarray(contact, dtype=bool)
            if c.shape != (T, B):
                raise ValueError(f"contact: expected shape ({T}, {B}), got {c.shape}")
            self.contact = c[:, g["body"]]  # (T, G)
        self.n_body_geoms = len(g["type"])

        pts0 = [body_pos[0]]
        if objects is not None:
            opos, oquat = _check_frames(objects["pos"], objects["quat"], "objects")
            if opos.shape[0] != T:
                raise ValueError(f"objects: {opos.shape[0]} frames, body has {T}")
            og = objects.get("geoms")
            if og is None:
                og = geoms_from_objects(objects["specs"])
            og = _check_geoms(og, opos.shape[1], "objects.geoms")
            oc, orot = _world_geoms(opos, oquat, og)
            self.kinds.append(og["type"])
            self.sizes.append(og["size"])
            self.centres.append(oc)
            self.rots.append(orot)
            self.colors.append(np.tile(_OBJECT, (len(og["type"]), 1)).astype(np.float64))
            pts0.append(opos[0])
        self.kinds = np.concatenate(self.kinds)
        self.sizes = np.concatenate(self.sizes)
        self.centres = np.concatenate(self.centres, axis=1)
        self.rots = np.concatenate(self.rots, axis=1)
        self.colors = np.concatenate(self.colors)

        pts = np.concatenate(pts0)
        pts = pts[np.isfinite(pts).all(-1)]
        center = pts.mean(0) if len(pts) else np.array([0.0, 0.0, 1.0])
        W, H = int(size[0]), int(size[1])
        if camera is None:
            camera = default_camera(center, W, H)
        self.view = _View(camera, (W, H))
        self.env = env
        self.background = _ground_layer(self.view, env, center)
        self.boxes = []
        if env is not None:
            for b in env.boxes:
                c = np.asarray(b.center, dtype=np.float64)
                self.boxes.append((float(self.view.to_cam(c)[2]), c, b.rotation(),
                                   0.5 * np.asarray(b.size, dtype=np.float64)))

    def frame(self, i: int, label: str | None) -> np.ndarray:
        view = self.view
        img = self.background.copy()
        c_all, r_all = self.centres[i], self.rots[i]
        ok = np.isfinite(c_all).all(-1) & np.isfinite(r_all).all((-1, -2))
        if self.env is not None and self.env.ground is not None:
            shadow = img.copy()
            for k in np.flatnonzero(ok):
                _shadow(shadow, view, self.env.ground, int(self.kinds[k]), c_all[k], r_all[k],
                        self.sizes[k])
            cv2.addWeighted(shadow, _SHADOW_ALPHA, img, 1 - _SHADOW_ALPHA, 0, dst=img)

        # Painter's algorithm: far items first, depth of each item's centre.
        items: list[tuple[float, int, Any]] = []
        depth = view.to_cam(np.where(ok[:, None], c_all, 0.0))[:, 2]
        for k in np.flatnonzero(ok):
            items.append((float(depth[k]), 1, k))
        for j, box in enumerate(self.boxes):
            items.append((box[0], 0, j))
        items.sort(key=lambda it: -it[0])
        for _, is_geom, k in items:
            if not is_geom:
                _, c, rot, half = self.boxes[k]
                _draw_box(img, view, c, rot, half, _STATIC_BOX)
                continue
            color = tuple(float(c) for c in self.colors[k])
            if self.contact is not None and k < self.n_body_geoms and self.contact[i, k]:
                color = tuple(float(c) for c in 0.4 * np.asarray(color)
                              + 0.6 * np.asarray(_CONTACT))
            kind, size, c, rot = int(self.kinds[k]), self.sizes[k], c_all[k], r_all[k]
            if kind == CAPSULE:
                axis = rot[:, 2] * size[1]
                _draw_capsule(img, view, c - axis, c + axis, size[0], color)
            elif kind == SPHERE:
                _draw_sphere(img, view, c, size[0], color)
            else:
                _draw_box(img, view, c, rot, size, color)
        if label:
            scale = max(0.35, view.h / 720)
            _text(img, label, (int(8 * scale / 0.5), int(24 * scale / 0.5)), scale)
        return img


def render_frame(body_pos, body_quat, geoms, env: Environment | None,
                 camera: Camera | None = None,
                 size: tuple[int, int] = (640, 360), objects=None, colors=None, contact=None,
                 label: str | None = None) -> np.ndarray:
    """Renders one frame (BGR uint8 image of shape (height, width, 3)).

    Args:
        body_pos: (B, 3) part centre-of-mass positions.
        body_quat: (B, 4) part orientations (w, x, y, z).
        geoms, env, camera, size, colors: As :func:`render_preview`.
        objects: As :func:`render_preview` with ``pos`` (N, 3) and ``quat`` (N, 4).
        contact: Optional (B,) bool; parts in contact are tinted red.
        label: Optional text drawn in the top-left corner.
    """
    if objects is not None:
        objects = dict(objects, pos=np.asarray(objects["pos"])[None],
                       quat=np.asarray(objects["quat"])[None])
    scene = _Scene(np.asarray(body_pos)[None], np.asarray(body_quat)[None], geoms, env, camera,
                   size, objects, colors, None if contact is None else np.asarray(contact)[None])
    return scene.frame(0, label)


def render_preview(path_mp4: str | os.PathLike, body_pos, body_quat, geoms,
                   env: Environment | None, fps: float, camera: Camera | None = None,
                   size: tuple[int, int] = (640, 360), objects: Mapping[str, Any] | None = None,
                   *, colors=None, contact=None, title: str | None = None,
                   progress: Callable[[int, int], None] | None = None) -> Path:
    """Draws every frame with OpenCV and writes an mp4 (codec 'mp4v').

    The video is written to a temporary name next to ``path_mp4`` and renamed
    when complete, so a failure leaves no partial file.

    Args:
        path_mp4: Output file (parent directories are created).
        body_pos: (T, B, 3) part centre-of-mass positions (world, m).
        body_quat: (T, B, 4) part orientations (w, x, y, z).
        geoms: Geometry of the parts (module docstring), or None for none.
        env: Static environment (ground grid, static boxes), or None.
        fps: Video frame rate (> 0); frame i is labelled t = i / fps.
        camera: The view (:class:`physcap_jax.io.camera.Camera`; distortion is not
            applied). For a camera of another image size the rows of K are scaled by
            the width and height ratios (a principal point at the image centre
            (width / 2, height / 2) stays there). Default: :func:`default_camera` at
            the mean position of frame 0.
        size: (width, height) of the video in pixels.
        objects: Free objects: ``{"pos": (T, N, 3), "quat": (T, N, 4),
            "geoms": geoms with body = object index}``; instead of ``geoms``,
            ``"specs"``: the scene's FreeObject tuple.
        colors: Optional (G, 3) BGR colours of the body geoms.
        contact: Optional (T, B) bool; parts in contact are tinted red.
        title: Optional text shown before the frame counter.
        progress: Optional callback ``progress(frames_done, T)``.

    Returns:
        ``path_mp4`` as a Path.

    Raises:
        ValueError: Inconsistent shapes or bad ``fps``/``size``.
        RuntimeError: If OpenCV cannot open an mp4 writer.
    """
    if not (isinstance(fps, (int, float, np.number)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"render_preview: fps must be a finite number > 0, got {fps!r}")
    W, H = (int(s) for s in size)
    if W < 2 or H < 2:
        raise ValueError(f"render_preview: size must be at least (2, 2), got {size!r}")
    scene = _Scene(body_pos, body_quat, geoms, env, camera, (W, H), objects, colors, contact)
    path = Path(path_mp4)
    with atomic_path(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
        if not writer.isOpened():
            raise RuntimeError(f"{path}: cannot open an mp4 video writer (OpenCV, 'mp4v')")
        try:
            prefix = f"{title}  " if title else ""
            for i in range(scene.T):
                label = f"{prefix}t = {i / fps:6.2f} s  frame {i + 1}/{scene.T}"
                writer.write(scene.frame(i, label))
                if progress is not None:
                    progress(i + 1, scene.T)
        finally:
            writer.release()
    return path
