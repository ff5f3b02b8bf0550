"""Synthetic captures: a body motion rendered as silhouettes, optionally corrupted.

:func:`render_to_capture` (``physcap render``) poses the body model of a motion.npz
(its ``body_pos``/``body_quat``), renders exact hard silhouettes at every camera's
resolution with the ray caster of :mod:`physcap_jax.vision.raycast` (one ray per pixel
centre, so the masks are the ground truth that the soft rasterizer approximates), and
writes a capture directory with truth.npz (the motion's ``joints``), init.json (its
first frame) and a preview.

The body's size: a motion.npz stores only the model's name, so the subject height is
taken from a ``height`` key when present (retargeted motions have it, with per-part
``body_scale``), else solved from the joint constraints of the motion itself
(``physcap_jax.mocap.bodyclip.infer_height``, least squares, exact for a rigid motion).

:func:`corrupt_masks` imitates background subtraction errors (module-level constants
give the magnitudes at severity 1; all scale linearly with the severity s and are
relative to the silhouette's equivalent radius r = sqrt(area / pi)):

- boundary noise: the signed distance to the boundary plus a smooth random field of
  amplitude 0.08 r s (correlation length 0.15 r): a ragged outline;
- erosion/dilation: the same signed distance thresholded at a per-frame offset uniform
  in +-0.1 r s (too thin or too fat silhouettes);
- holes: up to 4 ellipses inside the silhouette, each present with probability s,
  radius up to 0.25 r s (foreground that looks like background);
- spurious blobs: up to 4 ellipses anywhere in the image, each present with probability
  s, radius up to 0.25 r s (moving background, shadows);
- missing limbs: the thin parts of the silhouette (what an opening with a disc of radius
  0.2 r removes, i.e. arms and legs) are dropped one connected part at a time, each with
  probability 0.5 s.

All random numbers are drawn per (seed, view, frame) before the severity is applied
(common random numbers), so for one seed a larger severity only enlarges the same
defects: the IoU with the clean mask falls monotonically in expectation, and s = 0
returns the masks unchanged.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from physcap_jax.app.export import MAX_JOINT_GAP, joint_gaps

__all__ = [
    "corrupt_mask",
    "moving_ellipse_video",
    "corrupt_masks",
    "load_render_motion",
    "render_cameras",
    "render_masks",
    "render_to_capture",
    "resample_motion",
]

NOISE_AMP = 0.08
NOISE_CORR = 0.15
OFFSET_AMP = 0.1
N_HOLES = 4
N_BLOBS = 4
BLOB_RADIUS = 0.25
LIMB_OPEN = 0.2
LIMB_PROB = 0.5


# --------------------------------------------------------------------------- motion


def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Slerp of (..., 4) unit quaternions with weights a (...,) (shortest arc)."""
    dot = np.sum(q0 * q1, -1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-6
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / np.where(small, 1.0, s))
    w1 = np.where(small, a, np.sin(a * theta) / np.where(small, 1.0, s))
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample_motion(fps: float, new_fps: float, body_pos: np.ndarray, body_quat: np.ndarray,
                    joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resamples a motion by time: frame k of the result is at t = k / new_fps.

    Positions (and joints) are interpolated linearly, orientations by slerp; frames run
    while t <= (T - 1) / fps.

    Args:
        fps, new_fps: Old and new rates (> 0).
        body_pos: (T, B, 3); body_quat: (T, B, 4) wxyz; joints: (T, 15, 3).
    """
    T = len(body_pos)
    if new_fps == fps or T == 1:
        return body_pos, body_quat, joints
    n = int(math.floor((T - 1) / fps * new_fps + 1e-9)) + 1
    x = np.arange(n) * fps / new_fps  # fractional old frame index
    i0 = np.clip(np.floor(x).astype(int), 0, T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    a = x - i0
    lerp = lambda arr: (arr[i0] * (1 - a)[:, None, None] + arr[i1] * a[:, None, None])  # noqa: E731
    aq = np.broadcast_to(a[:, None], (n, body_quat.shape[1]))
    return lerp(body_pos), _slerp(body_quat[i0], body_quat[i1], aq), lerp(joints)


def load_render_motion(path: str | os.PathLike) -> dict:
    """The body model, poses and markers to render from a motion.npz or a mocap clip.

    Returns:
        dict(body (BodyModel), body_pos (T, B, 3), body_quat (T, B, 4), joints (T, 15, 3),
        fps, body_model (str)).

    Raises:
        ValueError: A motion without a body (body_model "none"), an unknown body model,
            body states that do not fit the model's joints, or a .bvh/.amc clip when the
            mocap importer or its retargeting is not available.
    """
    from physcap_jax.body.models import BODY_MODELS, get_body_model

    src = os.fspath(path)
    suffix = Path(src).suffix.lower()
    if suffix in (".bvh", ".amc"):
        return _load_clip(src)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"{src}: motion file not found")
    from physcap_jax.io.motion import load_motion

    m = load_motion(src)
    name = m["body_model"]
    if name not in BODY_MODELS:
        raise ValueError(f"{src}: body_model: {name!r} cannot be rendered (known: "
                         f"{', '.join(sorted(BODY_MODELS))})")
    pos, quat = m["body_pos"], m["body_quat"]
    if "height" in m and np.ndim(m["height"]) == 0 and float(m["height"]) > 0:
        height = float(m["height"])
    else:
        from physcap_jax.mocap.bodyclip import infer_height

        height = infer_height(BODY_MODELS[name], pos, quat)
    if not (0.5 < height < 3.0):
        raise ValueError(f"{src}: body_pos: implies a subject height of {height:.2f} m "
                         f"(not a {name} motion?)")
    body = get_body_model(name, height)
    if "body_scale" in m:
        from physcap_jax.body.scaling import scale_segments

        body = scale_segments(body, np.asarray(m["body_scale"], float))
    _check_joint_fit(src, body, pos, quat)
    return {"body": body, "body_pos": pos, "body_quat": quat, "joints": m["joints"],
            "fps": m["fps"], "body_model": name}


def _check_joint_fit(src: str, body, pos: np.ndarray, quat: np.ndarray) -> None:
    """Rejects body states whose joint anchors do not meet (wrong model or scale)."""
    gap = float(np.max(joint_gaps(body, pos, quat)))
    if gap > MAX_JOINT_GAP:
        raise ValueError(f"{src}: body_pos/body_quat: joints of the {body.name} model are "
                         f"{100 * gap:.0f} cm apart (not a {body.name} motion?)")


def _load_clip(src: str) -> dict:
    try:
        from physcap_jax.mocap.load import load_clip
        from physcap_jax.mocap.markers import clip_markers
        from physcap_jax.mocap.retarget import retarget_clip
    except ImportError:
        raise ValueError(f"{src}: rendering a mocap clip needs the mocap importer and "
                         f"retargeting (physcap_jax.mocap); retarget it to a motion.npz "
                         f"first") from None
    if not os.path.isfile(src):
        raise FileNotFoundError(f"{src}: clip file not found")
    clip = load_clip(src)
    r = retarget_clip(clip, "vondrak18")
    # truth = the markers of the rendered (retargeted) body, consistent with the masks;
    # the clip's own markers differ from them by the retargeting error (reported).
    err = np.linalg.norm(np.asarray(r.joints) - np.asarray(clip_markers(clip)), axis=-1)
    return {"body": r.body, "body_pos": np.asarray(r.body_pos, float),
            "body_quat": np.asarray(r.body_quat, float),
            "joints": np.asarray(r.joints, float), "fps": float(r.fps),
            "body_model": r.body.name, "retarget_error_mm": float(1000 * err.mean())}


# ------------------------------------------------------------------------ rendering


def render_masks(body, body_pos: np.ndarray, body_quat: np.ndarray, cameras: Sequence,
                 progress: bool = False) -> np.ndarray:
    """Exact hard silhouettes (V, T, H, W) uint8 of a motion in every camera.

    Args:
        body: The body model.
        body_pos: (T, B, 3) part CoM positions; body_quat: (T, B, 4) wxyz.
        cameras: V cameras of one image size (H, W).
    """
    from tqdm import tqdm

    from physcap_jax.vision.raycast import exact_silhouettes

    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f"cameras: all views of a capture share one image size, got "
                         f"{sorted(sizes)}")
    (W, H), = sizes
    T = len(body_pos)
    out = np.zeros((len(cameras), T, H, W), np.uint8)
    with tqdm(total=T * len(cameras), desc="render", unit="view", disable=not progress,
              leave=False) as bar:
        for t in range(T):
            for v, cam in enumerate(cameras):
                out[v, t] = exact_silhouettes(body, body_pos[t], body_quat[t], cam)
                bar.update(1)
    return out


# ----------------------------------------------------------------------- corruption


def _signed_distance(m: np.ndarray) -> np.ndarray:
    """Pixels to the boundary, positive inside (float32)."""
    m8 = m.astype(np.uint8)
    inside = cv2.distanceTransform(m8, cv2.DIST_L2, 3)
    outside = cv2.distanceTransform(1 - m8, cv2.DIST_L2, 3)
    return np.where(m8 > 0, inside, -outside + 1.0).astype(np.float32) - 0.5


def corrupt_mask(mask: np.ndarray, severity: float, rng: np.random.Generator) -> np.ndarray:
    """One (H, W) mask corrupted as in the module docstring (draws from ``rng``)."""
    H, W = mask.shape
    m = mask > 0
    # draw everything first (common random numbers for every severity)
    noise_u = rng.standard_normal((H, W)).astype(np.float32)
    offset_u = rng.uniform(-1.0, 1.0)
    hole_u = rng.uniform(size=(N_HOLES, 6))
    blob_u = rng.uniform(size=(N_BLOBS, 6))
    limb_u = rng.uniform(size=64)
    s = float(severity)
    if s <= 0:
        return mask.astype(np.uint8).copy()
    area = int(m.sum())
    r = math.sqrt(max(area, 1) / math.pi) if area else 0.05 * math.hypot(H, W)
    out = m.copy()
    if area:
        corr = NOISE_CORR * r
        field = cv2.GaussianBlur(noise_u, (0, 0), corr) if corr > 0.5 else noise_u
        sd = float(field.std())
        field = field / sd if sd > 0 else field
        sdist = _signed_distance(m) + NOISE_AMP * r * s * field
        out = sdist > OFFSET_AMP * r * s * offset_u
        # missing limbs: thin parts, one connected part at a time
        k = max(3, int(round(2 * LIMB_OPEN * r)) | 1)
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        core = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, disc) > 0
        thin = (m & ~core).astype(np.uint8)
        n, lab = cv2.connectedComponents(thin, connectivity=8)
        for j in range(1, min(n, len(limb_u) + 1)):
            if limb_u[j - 1] < LIMB_PROB * s:
                out &= lab != j
        # holes inside the silhouette
        ys, xs = np.nonzero(m)
        for u in hole_u:
            if u[0] >= s:
                continue
            i = min(int(u[1] * len(ys)), len(ys) - 1)
            ax = (max(1, int(round(BLOB_RADIUS * r * s * (0.3 + 0.7 * u[2])))),
                  max(1, int(round(BLOB_RADIUS * r * s * (0.3 + 0.7 * u[3])))))
            hole = np.zeros((H, W), np.uint8)
            cv2.ellipse(hole, (int(xs[i]), int(ys[i])), ax, 180 * u[4], 0, 360, 1, -1)
            out &= hole == 0
    for u in blob_u:  # spurious blobs anywhere
        if u[0] >= s:
            continue
        ax = (max(1, int(round(BLOB_RADIUS * r * s * (0.3 + 0.7 * u[3])))),
              max(1, int(round(BLOB_RADIUS * r * s * (0.3 + 0.7 * u[4])))))
        blob = np.zeros((H, W), np.uint8)
        cv2.ellipse(blob, (int(u[1] * W), int(u[2] * H)), ax, 180 * u[5], 0, 360, 1, -1)
        out |= blob > 0
    return out.astype(np.uint8)


def corrupt_masks(masks: np.ndarray, severity: float, seed: int = 0) -> np.ndarray:
    """Corrupted copy of (V, T, H, W) masks; deterministic in (seed, view, frame).

    Args:
        masks: (V, T, H, W) uint8/bool silhouettes.
        severity: In [0, 1]; 0 returns the masks unchanged.
        seed: Random seed.
    """
    s = float(severity)
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"--corrupt: severity must lie in [0, 1], got {severity}")
    masks = np.asarray(masks)
    out = np.empty(masks.shape, np.uint8)
    for v in range(masks.shape[0]):
        for t in range(masks.shape[1]):
            rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, v, t]))
            out[v, t] = corrupt_mask(masks[v, t], s, rng)
    return out


# ------------------------------------------------------------------------- command


def _preview_frame(clean: np.ndarray, noisy: np.ndarray, joints_uv: np.ndarray | None,
                   height: int, label: str) -> np.ndarray:
    h, w = clean.shape
    scale = max(1, int(round(height / h)))
    img = np.full((h, w, 3), 70, np.uint8)
    img[noisy > 0] = (235, 235, 235)
    img = cv2.resize(img, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    c8 = cv2.resize(clean.astype(np.uint8), (w * scale, h * scale),
                    interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(c8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, contours, -1, (60, 200, 60), 1, cv2.LINE_AA)
    if joints_uv is not None:
        for u, v in joints_uv:
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(img, (int(round((u + 0.5) * scale - 0.5)),
                                 int(round((v + 0.5) * scale - 0.5))),
                           max(1, scale // 2), (40, 40, 230), -1, cv2.LINE_AA)
    cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 160, 255), 1,
                cv2.LINE_AA)
    return img


def _project_np(cam, pts: np.ndarray) -> np.ndarray:
    """(N, 3) world -> (N, 2) pixels with cv2.projectPoints (NaN behind the camera)."""
    pc = pts @ cam.R.T + cam.t
    rvec, _ = cv2.Rodrigues(cam.R)
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, cam.t.reshape(3, 1), cam.K,
                              cam.dist)
    uv = uv.reshape(-1, 2)
    uv[pc[:, 2] <= 1e-3] = np.nan
    return uv


def render_cameras(camera: str | os.PathLike, size: tuple[int, int] | None = None,
                   scale: float | None = None) -> list:
    """The cameras of ``physcap render``: a camera.json, cameras.json or Qualisys
    ``.qca.txt`` calibration (:func:`physcap_jax.vision.silhouettes.load_camera_arg`, as
    ``physcap silhouettes --camera``), each resized to ``size`` = (W, H) or by ``scale``
    (to round(width * scale) x round(height * scale)); K follows with
    :meth:`physcap_jax.io.camera.Camera.resized` (fx, skew, cx scaled by the width ratio,
    fy, cy by the height ratio).

    Raises:
        ValueError: Both ``size`` and ``scale``, a non-positive scale, or an image smaller
            than 2 x 2 pixels.
    """
    from physcap_jax.vision.silhouettes import load_camera_arg

    if size is not None and scale is not None:
        raise ValueError("--size, --scale: give one of them, not both")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale {scale}: must be a finite number > 0")
    if size is not None and (int(size[0]) < 2 or int(size[1]) < 2):
        raise ValueError(f"--size {size[0]}x{size[1]}: width and height must be >= 2")
    if not os.path.isfile(camera):
        raise ValueError(f"{camera}: camera file not found")
    cams = list(load_camera_arg(camera))
    if size is not None:
        return [c.resized(int(size[0]), int(size[1])) for c in cams]
    if scale is not None:
        out = []
        for i, c in enumerate(cams):
            w, h = round(c.width * scale), round(c.height * scale)
            if w < 2 or h < 2:
                raise ValueError(f"--scale {scale:g}: camera {c.name or i} would be {w}x{h} "
                                 f"pixels (at least 2x2)")
            out.append(c.resized(w, h))
        return out
    return cams


def render_to_capture(motion: str | os.PathLike, camera: str | os.PathLike,
                      out: str | os.PathLike, *, fps: float | None = None,
                      corrupt: float = 0.0, seed: int = 0, write_frames: bool = False,
                      preview: bool = True, progress: bool = False,
                      size: tuple[int, int] | None = None, scale: float | None = None) -> dict:
    """``physcap render``: a synthetic capture directory from a motion.

    Args:
        motion: motion.npz (or a .bvh/.amc clip, see :func:`load_render_motion`).
        camera: camera.json / cameras.json / Qualisys .qca.txt (:func:`render_cameras`);
            all cameras must share one image size (after ``size`` / ``scale``).
        out: Capture directory (written atomically).
        fps: Resample the motion to this rate (default: its own).
        corrupt: Corruption severity in [0, 1].
        seed: Corruption seed.
        write_frames: Also write frames/view<v>/<i>.png (the rendered clean silhouettes).
        preview: Write preview.mp4 (grey: written mask, green: clean outline, red: the
            projected truth joints).
        progress: tqdm bars on stderr.
        size, scale: Render at (W, H) or at ``scale`` times each camera's own size, K
            scaled accordingly (:func:`render_cameras`); default: the cameras' own sizes.

    Returns:
        Summary dict.
    """
    from physcap_jax.io.capture import write_capture

    if not 0.0 <= float(corrupt) <= 1.0:
        raise ValueError(f"--corrupt: severity must lie in [0, 1], got {corrupt}")
    cams = render_cameras(camera, size, scale)
    sizes = {(c.width, c.height) for c in cams}
    if len(sizes) != 1:
        raise ValueError(f"{camera}: cameras: all views of a capture share one image size "
                         f"(masks are (V, T, H, W)), got {sorted(sizes)}")
    mo = load_render_motion(motion)
    pos, quat, joints = mo["body_pos"], mo["body_quat"], mo["joints"]
    rate = mo["fps"] if fps is None else float(fps)
    pos, quat, joints = resample_motion(mo["fps"], rate, pos, quat, joints)
    clean = render_masks(mo["body"], pos, quat, cams, progress)
    masks = corrupt_masks(clean, corrupt, seed) if corrupt > 0 else clean
    V, T = masks.shape[:2]

    def extra(tmp: Path) -> None:
        if not preview:
            return
        uv = [np.stack([_project_np(c, joints[t]) for t in range(T)]) for c in cams]
        H = masks.shape[2]
        height = max(H, 240)
        first = np.concatenate([_preview_frame(clean[v, 0], masks[v, 0], uv[v][0], height,
                                               "") for v in range(V)], 1)
        size = (first.shape[1] // 2 * 2, first.shape[0] // 2 * 2)
        wr = cv2.VideoWriter(str(tmp / "preview.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                             float(min(rate, 60.0)), size)
        if not wr.isOpened():
            raise RuntimeError(f"{out}/preview.mp4: cannot open an mp4 writer")
        try:
            for t in range(T):
                img = np.concatenate([_preview_frame(clean[v, t], masks[v, t], uv[v][t],
                                                     height, f"view {v} t={t / rate:.2f}s")
                                      for v in range(V)], 1)
                wr.write(np.ascontiguousarray(img[:size[1], :size[0]]))
        finally:
            wr.release()

    frames = None
    if write_frames:
        frames = [[np.repeat(255 * clean[v, t, :, :, None], 3, axis=2) for t in range(T)]
                  for v in range(V)]
    write_capture(out, cams, masks, rate, joints[0], joints, rate, frames=frames,
                  extra=extra)
    area = masks.reshape(V, T, -1).sum(-1)
    return {"frames": T, "fps": rate, "views": V, "body_model": mo["body_model"],
            "retarget_error_mm": mo.get("retarget_error_mm"),
            "sizes": [(c.width, c.height) for c in cams], "mean_area": float(area.mean()),
            "empty_frames": int((area == 0).sum()), "out": str(out)}


# -------------------------------------------------------------- test/benchmark videos


def moving_ellipse_video(path: str | os.PathLike, frames: int = 30, width: int = 192,
                         height: int = 128, seed: int = 0, noise: float = 4.0,
                         plate_path: str | os.PathLike | None = None,
                         codec: str = "mp4v") -> np.ndarray:
    """A synthetic video with known silhouettes, for testing background subtraction.

    A rotating ellipse (semi-axes 14 x 30 px, its own noisy colour) moves across a
    smooth random texture; every frame gets Gaussian pixel noise (``noise`` grey levels)
    and is written lossily with cv2.VideoWriter (``codec``). ``plate_path`` optionally
    receives a 3-frame video of the background alone through the same noise and codec
    (a clean plate as a camera would record it).

    Returns:
        The true masks (frames, height, width) uint8.
    """
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (height, width, 3)).astype(np.float32),
                           (0, 0), 2.0)
    tex = (tex - tex.mean()) * 3 + 120
    masks = np.zeros((frames, height, width), np.uint8)
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), 30.0, (width, height))
    if not wr.isOpened():
        raise RuntimeError(f"{path}: cannot open a video writer ({codec})")
    try:
        for t in range(frames):
            img = tex + rng.normal(0, noise, tex.shape)
            m = np.zeros((height, width), np.uint8)
            centre = (int(30 + 4.5 * t), int(height / 2 + 15 * np.sin(t / 5)))
            cv2.ellipse(m, centre, (14, 30), 10 * t % 180, 0, 360, 1, -1)
            fg = np.array([40.0, 90.0, 200.0]) + rng.normal(0, 8, tex.shape)
            img[m > 0] = fg[m > 0]
            wr.write(np.clip(img, 0, 255).astype(np.uint8))
            masks[t] = m
    finally:
        wr.release()
    if plate_path is not None:
        wr = cv2.VideoWriter(str(plate_path), cv2.VideoWriter_fourcc(*codec), 30.0,
                             (width, height))
        try:
            for _ in range(3):
                wr.write(np.clip(tex + rng.normal(0, noise, tex.shape), 0, 255)
                         .astype(np.uint8))
        finally:
            wr.release()
    return masks
