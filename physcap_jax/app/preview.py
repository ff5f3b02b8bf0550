"""Quick OpenCV preview videos of simulated or captured motion.

Host-side numpy + OpenCV only, so a preview can be written without JAX. The
renderer is a painter's-algorithm rasteriser of primitive shapes: good enough
to judge a motion (balance, contacts, penetration), not a photorealistic
render. Cameras are :class:`physcap_jax.io.camera.Camera` records (docs/formats.md,
"Cameras"): OpenCV pinhole, ``x_cam = R @ x_world + t``, x right, y down, z forward;
world z up, metres; the renderer does not apply lens distortion.

Camera modes (:data:`CAMERA_MODES`): "follow" (the default of :func:`render_preview`)
moves the camera with the body's centre of mass: its horizontal position smoothed by
:func:`follow_track` (a critically damped low-pass filter run forwards and backwards, so
without lag and without the jitter of the steps), the camera's orientation and distance
kept; "fixed" keeps one camera for the whole video.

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
from physcap_jax.vision.silhouettes import draw_label

__all__ = [
    "BOX",
    "CAMERA_MODES",
    "CAPSULE",
    "FOLLOW_TIME_CONSTANT",
    "SPHERE",
    "default_camera",
    "follow_cameras",
    "follow_track",
    "geoms_from_model",
    "geoms_from_objects",
    "project_points",
    "render_frame",
    "render_preview",
]


NEAR = 0.05  # m; geometry closer than this to the camera plane is clipped
CAMERA_MODES = ("follow", "fixed")
FOLLOW_TIME_CONSTANT = 0.5  # s; 1 / natural frequency of the follow camera's filter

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


# --------------------------------------------------------------------------- follow camera


def _fill_nonfinite(x: np.ndarray) -> np.ndarray:
    """(T, D): non-finite entries linearly interpolated from the finite ones of their column
    (held at the ends); a column without finite entries becomes 0."""
    x = np.array(x, dtype=np.float64)
    t = np.arange(len(x))
    for d in range(x.shape[1]):
        ok = np.isfinite(x[:, d])
        if not ok.all():
            x[:, d] = np.interp(t, t[ok], x[ok, d]) if ok.any() else 0.0
    return x


def _line_fit(x: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The least-squares line through the (m, D) samples ``x`` (at frames 0..m-1),
    evaluated at frames ``at``."""
    i = np.arange(len(x), dtype=np.float64)
    ic = i - i.mean()
    slope = (ic @ (x - x.mean(0))) / max(float(ic @ ic), 1e-300)
    return x.mean(0) + (np.asarray(at, np.float64)[:, None] - i.mean()) * slope


def _damped_pass(u: np.ndarray, h: float, w: float) -> np.ndarray:
    """One causal pass of the critically damped filter p'' = w^2 (u - p) - 2 w p' over
    (n, D) samples ``h`` apart (exact discretisation for u held over each interval),
    starting in the steady state of the straight line fitted to the first 6 / w seconds
    (a critically damped filter trails a ramp of slope s by 2 s / w)."""
    e = math.exp(-w * h)  # the state transition of the double pole at -w, closed form
    ad = e * np.array([[1.0 + w * h, h], [-w * w * h, 1.0 - w * h]])
    bd = np.array([1.0 - (1.0 + w * h) * e, w * w * h * e])
    k = int(min(len(u), max(2, round(6.0 / (w * h)))))
    tk = (np.arange(k) - 0.5 * (k - 1)) * h
    slope = (tk @ (u[:k] - u[:k].mean(0))) / max(float(tk @ tk), 1e-300)
    # the held input trails the line by h / 2 more
    p, v = u[:k].mean(0) + slope * (tk[0] - 2.0 / w - 0.5 * h), slope
    out = np.empty_like(u)
    for i in range(len(u)):
        out[i] = p
        p, v = ad[0, 0] * p + ad[0, 1] * v + bd[0] * u[i], \
            ad[1, 0] * p + ad[1, 1] * v + bd[1] * u[i]
    return out


def follow_track(points, fps: float, time_constant: float = FOLLOW_TIME_CONSTANT
                 ) -> np.ndarray:
    """The smoothed horizontal path a follow camera looks along.

    A critically damped second-order low-pass filter (natural frequency
    1 / ``time_constant``) run forwards and then backwards over the frames: zero phase
    (no lag behind a steady walk), fourth order overall, so the sway of the steps
    (about 1-2 Hz) is attenuated about 100-fold at the default 0.5 s while a fall or a
    start is followed within about a second. Each end is extended by the straight line
    fitted to its ``2 * time_constant`` seconds (a steady motion continues straight), so the
    filter starts without a transient; non-finite frames (a diverged simulation) are
    interpolated from their neighbours.

    Args:
        points: (T, 2) or (T, 3) positions (world, m), e.g. the centre of mass; only x
            and y are used.
        fps: Frame rate (> 0).
        time_constant: 1 / natural frequency of the filter (s, > 0).

    Returns:
        (T, 2) smoothed x, y.
    """
    x = _fill_nonfinite(np.asarray(points, dtype=np.float64).reshape(len(points), -1)[:, :2])
    if not (fps > 0 and time_constant > 0):
        raise ValueError(f"follow_track: fps and time_constant must be > 0, got {fps}, "
                         f"{time_constant}")
    T = len(x)
    if T < 2:
        return x
    n = int(math.ceil(6.0 * time_constant * fps))
    m = int(min(T, max(2, round(2.0 * time_constant * fps))))
    padded = np.concatenate([_line_fit(x[:m], -np.arange(n, 0, -1)), x,
                             _line_fit(x[::-1][:m], -np.arange(n, 0, -1))[::-1]])
    h, w = 1.0 / fps, 1.0 / time_constant
    y = _damped_pass(padded, h, w)
    y = _damped_pass(y[::-1], h, w)[::-1]
    return y[n:n + T]


def follow_cameras(camera: Camera, targets) -> list[Camera]:
    """The cameras of a follow view: ``camera`` translated (same orientation, distance
    and intrinsics) so that it looks at ``targets[i]`` in frame i.

    The point of ``camera``'s optical axis nearest to ``targets[0]`` is the point it is
    taken to look at; frame i moves the camera by ``targets[i]`` minus that point.

    Args:
        camera: The view of frame 0 (before it is moved onto ``targets[0]``).
        targets: (T, 3) points looked at (world, m).

    Returns:
        T :class:`physcap_jax.io.camera.Camera` records.
    """
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    eye, fwd = camera.center, camera.forward
    look = eye + fwd * float(np.dot(targets[0] - eye, fwd))
    return [Camera(camera.width, camera.height, camera.K, camera.R,
                   camera.t - camera.R @ (p - look), camera.dist, camera.name)
            for p in targets]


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


class _GroundGrid:
    """The ground plane and its grid lines, fixed in the world: a quad and lines every
    ``spacing`` metres covering ``extent`` metres around every point in ``centres`` (all the
    points a follow camera looks at), so that nothing slides or pops as the camera moves.
    The grid lines through the world origin are drawn thicker."""

    def __init__(self, env: Environment | None, centres: np.ndarray, extent: float = 12.0,
                 spacing: float = 0.5):
        self.ground = None if env is None else env.ground
        if self.ground is None:
            return
        n = np.asarray(self.ground.normal, dtype=np.float64)
        u, v = _plane_basis(n)
        origin = self.ground.offset * n
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        c = c[np.isfinite(c).all(-1)]
        if not len(c):
            c = np.zeros((1, 3))
        cu, cv_ = c @ u, c @ v
        lo_u = math.floor((cu.min() - extent) / spacing)
        hi_u = math.ceil((cu.max() + extent) / spacing)
        lo_v = math.floor((cv_.min() - extent) / spacing)
        hi_v = math.ceil((cv_.max() + extent) / spacing)
        a_u, b_u, a_v, b_v = lo_u * spacing, hi_u * spacing, lo_v * spacing, hi_v * spacing
        self.quad = np.array([origin + su * u + sv * v
                              for su, sv in ((a_u, a_v), (b_u, a_v), (b_u, b_v), (a_u, b_v))])
        iu = np.arange(lo_u, hi_u + 1)
        iv = np.arange(lo_v, hi_v + 1)
        su, sv = iu[:, None] * spacing, iv[:, None] * spacing
        start = np.concatenate([origin + su * u + a_v * v, origin + sv * v + a_u * u])
        end = np.concatenate([origin + su * u + b_v * v, origin + sv * v + b_u * u])
        self.segments = np.stack([start, end], 1)  # (L, 2, 3)
        self.axis = np.concatenate([iu == 0, iv == 0])  # (L,) the lines through the origin

    def draw(self, view: _View) -> np.ndarray:
        img = np.empty((view.h, view.w, 3), np.uint8)
        img[:] = _BACKGROUND
        if self.ground is None:
            return img
        _fill_poly(img, view, self.quad, _GROUND)
        pc = view.to_cam(self.segments)  # (L, 2, 3)
        za, zb = pc[:, 0, 2], pc[:, 1, 2]
        keep = (za >= NEAR) | (zb >= NEAR)
        a, b = pc[keep, 0], pc[keep, 1]
        za, zb = za[keep], zb[keep]
        with np.errstate(divide="ignore", invalid="ignore"):  # one end behind: clip it
            sa = ((NEAR - za) / (zb - za))[:, None]
            sb = ((NEAR - zb) / (za - zb))[:, None]
            a, b = (np.where((za < NEAR)[:, None], a + sa * (b - a), a),
                    np.where((zb < NEAR)[:, None], b + sb * (a - b), b))
        axis = self.axis[keep]
        for thick in (False, True):
            sel = axis == thick
            if not sel.any():
                continue
            uv = _fix(view.proj(np.stack([a[sel], b[sel]], 1)))  # (L', 2, 2)
            cv2.polylines(img, list(uv.reshape(-1, 2, 1, 2)), False, _GRID, 2 if thick else 1,
                          cv2.LINE_AA, _SHIFT)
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


def _follow_targets(follow, body_pos: np.ndarray, obj_pos: np.ndarray, center: np.ndarray,
                    env: Environment | None, fps: float) -> np.ndarray:
    """(T, 3) points a follow camera looks at: the smoothed horizontal position of
    ``follow`` (default: the mean of the part positions, else of the objects), at the
    height of ``center`` plus the rise of a tilted ground under them."""
    T = len(body_pos)
    if follow is None:
        src = body_pos if body_pos.shape[1] else obj_pos
        if src.shape[1]:
            with np.errstate(invalid="ignore"):
                ok = np.isfinite(src).all(-1, keepdims=True)
                n = ok.sum(1)
                follow = np.where(n > 0, np.where(ok, src, 0.0).sum(1) / np.maximum(n, 1),
                                  np.nan)
        else:
            follow = np.repeat(center[None], T, 0)
    follow = np.asarray(follow, dtype=np.float64)
    if follow.shape != (T, 3):
        raise ValueError(f"follow: expected shape ({T}, 3), got {follow.shape}")
    xy = follow_track(follow, fps)
    z = np.full(T, float(center[2]))
    ground = None if env is None else env.ground
    if ground is not None and abs(ground.normal[2]) > 0.1:
        n = np.asarray(ground.normal, dtype=np.float64)
        h = (ground.offset - xy @ n[:2]) / n[2]  # ground height under the path
        z += h - h[0]
    return np.concatenate([xy, z[:, None]], 1)


def _follow_default_camera(targets: np.ndarray, body_pos: np.ndarray, W: int, H: int
                           ) -> Camera:
    """The view of a follow camera: :func:`default_camera` at the first target, turned
    across the main direction of travel (a walk crosses the image), at a distance that
    keeps the largest extent of ``body_pos`` (T, B, 3) in any frame in view."""
    direction = np.array([0.8, -1.0, 0.4])
    travel = targets[-1, :2] - targets[0, :2]
    if np.linalg.norm(travel) > 0.25:
        perp = np.array([-travel[1], travel[0]]) / np.linalg.norm(travel)
        if perp @ direction[:2] < 0:  # of the two sides, the one nearer the default view
            perp = -perp
        direction = np.array([perp[0], perp[1], 0.45])
    ok = np.isfinite(body_pos).all(-1)  # (T, B)
    extent = 0.0
    for t in np.flatnonzero(ok.any(1)):
        p = body_pos[t][ok[t]]
        extent = max(extent, float(np.max(p.max(0) - p.min(0))))
    distance = max(4.0, 1.3 * extent / math.tan(math.radians(30.0)))
    return default_camera(targets[0], W, H, distance=distance, direction=direction)


class _Scene:
    """Everything a frame needs, prepared once per video."""

    def __init__(self, body_pos, body_quat, geoms, env, camera, size, objects, colors, contact,
                 camera_mode: str = "fixed", fps: float = 30.0, follow=None):
        if camera_mode not in CAMERA_MODES:
            raise ValueError(f"camera_mode: must be one of {', '.join(CAMERA_MODES)}, got "
                             f"{camera_mode!r}")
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
        obj_pos = np.zeros((T, 0, 3))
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
            obj_pos = opos
        self.kinds = np.concatenate(self.kinds)
        self.sizes = np.concatenate(self.sizes)
        self.centres = np.concatenate(self.centres, axis=1)
        self.rots = np.concatenate(self.rots, axis=1)
        self.colors = np.concatenate(self.colors)

        pts = np.concatenate(pts0)
        pts = pts[np.isfinite(pts).all(-1)]
        center = pts.mean(0) if len(pts) else np.array([0.0, 0.0, 1.0])
        W, H = int(size[0]), int(size[1])
        if camera_mode == "fixed":
            if camera is None:
                camera = default_camera(center, W, H)
            cameras = [camera]
            looked_at = center[None]
        else:
            looked_at = _follow_targets(follow, body_pos, obj_pos, center, env, fps)
            if camera is None:
                camera = _follow_default_camera(
                    looked_at, body_pos if body_pos.shape[1] else obj_pos, W, H)
            cameras = follow_cameras(camera, looked_at)
        self.views = [_View(c, (W, H)) for c in cameras]
        self.env = env
        self.grid = _GroundGrid(env, looked_at)
        self.background = self.grid.draw(self.views[0]) if len(self.views) == 1 else None
        self.boxes = []
        if env is not None:
            for b in env.boxes:
                self.boxes.append((np.asarray(b.center, dtype=np.float64), b.rotation(),
                                   0.5 * np.asarray(b.size, dtype=np.float64)))

    def frame(self, i: int, label: str | None) -> np.ndarray:
        view = self.views[i if len(self.views) > 1 else 0]
        img = self.background.copy() if self.background is not None else self.grid.draw(view)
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
            items.append((float(view.to_cam(box[0])[2]), 0, j))
        items.sort(key=lambda it: -it[0])
        for _, is_geom, k in items:
            if not is_geom:
                c, rot, half = self.boxes[k]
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
            draw_label(img, label, (int(8 * scale / 0.5), int(24 * scale / 0.5)), scale)
        return img


def render_frame(body_pos, body_quat, geoms, env: Environment | None,
                 camera: Camera | None = None,
                 size: tuple[int, int] = (640, 360), objects=None, colors=None, contact=None,
                 label: str | None = None) -> np.ndarray:
    """Renders one frame (BGR uint8 image of shape (height, width, 3)) with a fixed camera.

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
                   camera_mode: str = "follow", follow=None,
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
            (width / 2, height / 2) stays there). With ``camera_mode="follow"`` it is
            moved onto the followed point in every frame (:func:`follow_cameras`).
            Default: "fixed": :func:`default_camera` at the mean position of frame 0;
            "follow": :func:`default_camera` at the followed point, looking across the
            main direction of travel, at least 4 m away (farther for a body whose
            extent in some frame needs it).
        size: (width, height) of the video in pixels.
        objects: Free objects: ``{"pos": (T, N, 3), "quat": (T, N, 4),
            "geoms": geoms with body = object index}``; instead of ``geoms``,
            ``"specs"``: the scene's FreeObject tuple.
        colors: Optional (G, 3) BGR colours of the body geoms.
        contact: Optional (T, B) bool; parts in contact are tinted red.
        title: Optional text shown before the frame counter.
        camera_mode: "follow" (the camera moves with the smoothed horizontal position of
            ``follow``, :func:`follow_track`) or "fixed" (one camera for all frames).
        follow: Optional (T, 3) point a follow camera tracks, the body's centre of mass
            (default: the mean of the part positions; of the objects without parts).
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
    scene = _Scene(body_pos, body_quat, geoms, env, camera, (W, H), objects, colors, contact,
                   camera_mode=camera_mode, fps=float(fps), follow=follow)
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
