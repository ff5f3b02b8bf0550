"""Camera calibration from 2-D/3-D point correspondences (`physcap calibrate`), with OpenCV.

Input file (JSON or CSV, at least 6 correspondences, world metres, pixels in the
OpenCV convention of docs/formats.md "Cameras"):

- JSON: ``{"points": [{"world": [x, y, z], "image": [u, v]}, ...]}`` or
  ``{"world": [[x, y, z], ...], "image": [[u, v], ...]}``; optional keys ``width``,
  ``height`` (image size) and ``K`` (3x3 intrinsics, used as known).
- CSV: a header line naming the columns ``x,y,z,u,v`` (any order; other columns are
  ignored), one correspondence per line.

Methods:

- K known (``K`` in the file, ``--K`` file, or ``--fx``): ``cv2.solvePnP`` (SQPnP, then
  Levenberg-Marquardt refinement ``cv2.solvePnPRefineLM``) for R, t.
- K unknown, points not coplanar: the direct linear transform (SVD of the 2N x 12
  system on normalised coordinates) gives P = K [R | t]; ``cv2.decomposeProjectionMatrix``
  splits it, and ``cv2.calibrateCamera`` (CALIB_USE_INTRINSIC_GUESS, zero skew) refines
  fx, fy, cx, cy, R, t by minimising the reprojection error.
- K unknown, points coplanar (a single view of a planar target): ``cv2.calibrateCamera``
  with the principal point fixed at the image centre and fx = fy.

Distortion is zero unless ``distortion=True`` (then k1, k2 are estimated as well, which
needs many well-spread points). The result reports the RMS and maximum reprojection error.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physcap_jax.io.camera import Camera

__all__ = ["CalibrationResult", "calibrate", "load_correspondences", "reprojection_errors"]

MIN_POINTS = 6


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """A calibrated camera and its reprojection errors (pixels) per point."""

    camera: Camera
    errors: np.ndarray  # (N,)
    method: str

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.errors ** 2)))

    @property
    def max_error(self) -> float:
        return float(np.max(self.errors))


def load_correspondences(path):
    """(world (N, 3), image (N, 2), extras dict) from a JSON or CSV file (module docstring).

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file and field: unreadable, wrong shapes, non-finite values,
            fewer than 6 points.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: correspondence file not found")
    extras: dict = {}
    if p.suffix.lower() == ".csv":
        with open(p, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            cols = [c.strip().lower() for c in (reader.fieldnames or [])]
            missing = [c for c in "xyzuv" if c not in cols]
            if missing:
                raise ValueError(f"{p}: CSV header must name columns x,y,z,u,v; missing "
                                 f"{','.join(missing)}")
            rows = []
            for i, row in enumerate(reader, start=2):
                row = {k.strip().lower(): v for k, v in row.items() if k is not None}
                try:
                    rows.append([float(row[c]) for c in "xyzuv"])
                except (TypeError, ValueError):
                    raise ValueError(f"{p}: line {i}: x,y,z,u,v must be numbers") from None
        arr = np.array(rows, float).reshape(-1, 5)
        world, image = arr[:, :3], arr[:, 3:]
    else:
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{p}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{p}: must be a JSON object with 'points' or 'world'/'image'")
        if "points" in data:
            pts = data["points"]
            if not isinstance(pts, list):
                raise ValueError(f"{p}: field 'points' must be a list")
            try:
                world = np.array([q["world"] for q in pts], float)
                image = np.array([q["image"] for q in pts], float)
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{p}: field 'points': every item needs 'world' [x, y, z] and "
                                 "'image' [u, v]") from None
        elif "world" in data and "image" in data:
            try:
                world = np.array(data["world"], float)
                image = np.array(data["image"], float)
            except (TypeError, ValueError):
                raise ValueError(f"{p}: fields 'world'/'image' must be lists of numbers") from None
        else:
            raise ValueError(f"{p}: needs field 'points' or fields 'world' and 'image'")
        for key in ("width", "height", "K"):
            if key in data:
                extras[key] = data[key]
    if world.ndim != 2 or world.shape[1] != 3:
        raise ValueError(f"{p}: field 'world' must be N x 3, got shape {world.shape}")
    if image.ndim != 2 or image.shape[1] != 2 or len(image) != len(world):
        raise ValueError(f"{p}: field 'image' must be N x 2 with N = {len(world)} (as 'world'), "
                         f"got shape {image.shape}")
    if not (np.all(np.isfinite(world)) and np.all(np.isfinite(image))):
        raise ValueError(f"{p}: field 'world'/'image' must be finite")
    if len(world) < MIN_POINTS:
        raise ValueError(f"{p}: field 'points': at least {MIN_POINTS} correspondences needed, "
                         f"got {len(world)}")
    return world, image, extras


def reprojection_errors(camera: Camera, world, image) -> np.ndarray:
    """Pixel distance (N,) between cv2.projectPoints of ``world`` and ``image``."""
    import cv2

    rvec, _ = cv2.Rodrigues(camera.R)
    uv, _ = cv2.projectPoints(np.asarray(world, np.float64), rvec, camera.t, camera.K,
                              camera.dist)
    return np.linalg.norm(uv[:, 0] - np.asarray(image, float), axis=1)


def _coplanar(world, tol=1e-6) -> bool:
    c = world - world.mean(0)
    s = np.linalg.svd(c, compute_uv=False)
    return s[2] <= tol * max(s[0], 1e-12)


def _dlt(world, image) -> np.ndarray:
    """P (3, 4) with image ~ P [world; 1], from normalised coordinates (Hartley)."""
    def norm(x):
        m = x.mean(0)
        s = np.sqrt(x.shape[1]) / np.mean(np.linalg.norm(x - m, axis=1))
        T = np.eye(x.shape[1] + 1)
        T[:-1, :-1] *= s
        T[:-1, -1] = -s * m
        return T, (x - m) * s

    Tw, w = norm(world)
    Ti, im = norm(image)
    rows = []
    for (X, Y, Z), (u, v) in zip(w, im):
        Xh = [X, Y, Z, 1.0]
        rows.append([*Xh, 0, 0, 0, 0, *(-u * np.array(Xh))])
        rows.append([0, 0, 0, 0, *Xh, *(-v * np.array(Xh))])
    _, _, vt = np.linalg.svd(np.array(rows))
    Pn = vt[-1].reshape(3, 4)
    return np.linalg.inv(Ti) @ Pn @ Tw


def _camera_from(width, height, K, rvec, tvec, dist) -> Camera:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))
    # re-orthonormalise (SVD) so that the rotation check of camera.json passes exactly
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    d = np.zeros(5)
    d[:min(5, np.size(dist))] = np.ravel(dist)[:5]
    return Camera(width, height, np.asarray(K, float), R, np.asarray(tvec, float).reshape(3), d)


def calibrate(world, image, width: int, height: int, K=None,
              distortion: bool = False) -> CalibrationResult:
    """Estimates a camera from N >= 6 correspondences (methods: module docstring).

    Args:
        world: (N, 3) world points (m); image: (N, 2) their pixels.
        width, height: image size.
        K: (3, 3) known intrinsics, or None to estimate them.
        distortion: also estimate k1, k2.

    Returns:
        The camera, per-point reprojection errors and the method used.

    Raises:
        ValueError: too few points, or a degenerate configuration (OpenCV fails).
    """
    import cv2

    world = np.ascontiguousarray(world, np.float64)
    image = np.ascontiguousarray(image, np.float64)
    if len(world) < MIN_POINTS:
        raise ValueError(f"calibrate: at least {MIN_POINTS} correspondences needed, "
                         f"got {len(world)}")
    size = (int(width), int(height))
    no_dist = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    dist_flags = (cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST) if distortion else no_dist
    try:
        if K is not None:
            K = np.asarray(K, np.float64)
            dist0 = np.zeros(5)
            ok, rvec, tvec = cv2.solvePnP(world, image, K, dist0, flags=cv2.SOLVEPNP_SQPNP)
            if not ok:
                raise ValueError("calibrate: cv2.solvePnP failed (degenerate points?)")
            rvec, tvec = cv2.solvePnPRefineLM(world, image, K, dist0, rvec, tvec)
            cam = _camera_from(width, height, K, rvec, tvec, dist0)
            method = "solvePnP (SQPnP + LM), K given"
            if distortion:
                flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_FOCAL_LENGTH | \
                    cv2.CALIB_FIX_PRINCIPAL_POINT | dist_flags
                _, K, dist, rv, tv = cv2.calibrateCamera(
                    [world.astype(np.float32)], [image.astype(np.float32)], size, K.copy(),
                    np.zeros(5), [rvec], [tvec], flags=flags)
                cam = _camera_from(width, height, K, rv[0], tv[0], dist)
                method += ", k1 k2 estimated"
        elif not _coplanar(world):
            P = _dlt(world, image)
            if np.mean(np.c_[world, np.ones(len(world))] @ P[2]) < 0:
                P = -P  # the scale of P is free up to sign: the points are in front
            K0, R0, c_h = cv2.decomposeProjectionMatrix(P)[:3]
            K0 = K0 / K0[2, 2]
            D = np.diag(np.sign(np.diag(K0)))  # RQ may give negative focal lengths
            K0, R0 = K0 @ D, D @ R0
            if np.linalg.det(R0) < 0:
                raise ValueError("calibrate: the DLT solution is not a rotation "
                                 "(degenerate points?)")
            c = (c_h[:3] / c_h[3]).ravel()
            rvec0, _ = cv2.Rodrigues(R0)
            tvec0 = -R0 @ c
            K0[0, 1] = 0.0
            flags = cv2.CALIB_USE_INTRINSIC_GUESS | dist_flags
            _, K, dist, rv, tv = cv2.calibrateCamera(
                [world.astype(np.float32)], [image.astype(np.float32)], size, K0, np.zeros(5),
                [rvec0], [tvec0.reshape(3, 1)], flags=flags | cv2.CALIB_USE_EXTRINSIC_GUESS,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12))
            cam = _camera_from(width, height, K, rv[0], tv[0], dist)
            method = "DLT + calibrateCamera refinement"
        else:
            f0 = float(max(width, height))
            K0 = np.array([[f0, 0, (width - 1) / 2], [0, f0, (height - 1) / 2], [0, 0, 1]])
            flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
                     | cv2.CALIB_FIX_ASPECT_RATIO | dist_flags)
            # calibrateCamera wants the planar target at z = 0 of its own frame
            m = world.mean(0)
            _, _, vt = np.linalg.svd(world - m)
            B = vt if np.linalg.det(vt) > 0 else vt * np.array([[1], [1], [-1]])
            local = (world - m) @ B.T
            local[:, 2] = 0.0
            _, K, dist, rv, tv = cv2.calibrateCamera(
                [local.astype(np.float32)], [image.astype(np.float32)], size, K0, np.zeros(5),
                flags=flags)
            Rl, _ = cv2.Rodrigues(rv[0])
            R = Rl @ B  # world -> local -> camera
            t = tv[0].ravel() - R @ m
            cam = _camera_from(width, height, K, cv2.Rodrigues(R)[0], t, dist)
            method = "planar calibrateCamera (principal point at the centre, fx = fy)"
    except cv2.error as e:
        raise ValueError(f"calibrate: OpenCV failed ({str(e).strip().splitlines()[-1]})") from None
    if not (np.all(np.isfinite(cam.K)) and np.all(np.isfinite(cam.t))):
        raise ValueError("calibrate: no finite solution (degenerate points?)")
    return CalibrationResult(cam, reprojection_errors(cam, world, image), method)
