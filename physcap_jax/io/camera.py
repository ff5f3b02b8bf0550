"""Camera records and camera files (docs/formats.md, "Cameras").

Convention (OpenCV): x right, y down, z forward in the camera; ``x_cam = R @ x_world + t``;
pixel ``(u, v)`` with the centre of the top-left pixel at (0, 0), u along the width.
Distortion ``dist = (k1, k2, p1, p2, k3)`` as in ``cv2.projectPoints``.

- :class:`Camera`: one camera on the host (numpy, float64), validated on load.
- :func:`load_cameras` / :func:`save_cameras`: ``camera.json`` (one camera) and
  ``cameras.json`` (``{"cameras": [...]}``).
- :func:`import_qualisys`: a Qualisys ``.qca.txt`` calibration (as used by Pose2Sim).

Projection in JAX (stacked cameras, traced) is :mod:`physcap_jax.vision.camera`.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physcap_jax.io.atomic import atomic_write_text

__all__ = ["Camera", "as_matrix", "check_K", "import_qualisys", "load_cameras",
           "save_cameras"]


ROTATION_TOL = 1e-4


def as_matrix(value, shape, source, name) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: field {name!r} must be numbers of shape {shape}") from None
    if a.shape != shape:
        raise ValueError(f"{source}: field {name!r} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{source}: field {name!r} must be finite")
    return a


def _positive_int(value, source, name) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value) or value != int(value) or int(value) <= 0:
        raise ValueError(f"{source}: field {name!r} must be a positive integer, got {value!r}")
    return int(value)


def check_K(K: np.ndarray, source: str, name: str = "K") -> None:
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-12):
        raise ValueError(f"{source}: field {name!r}: last row must be [0, 0, 1], got "
                         f"{K[2].tolist()}")
    with np.errstate(over="ignore", invalid="ignore"):
        det = abs(np.linalg.det(K))
    if not (K[0, 0] > 0 and K[1, 1] > 0) or K[1, 0] != 0 or not det >= 1e-12:
        raise ValueError(f"{source}: field {name!r}: must be upper triangular with positive "
                         f"focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g}")


def _check_R(R: np.ndarray, source: str, name: str = "R") -> None:
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: inf, refused below
        err = float(np.max(np.abs(R @ R.T - np.eye(3))))
    if not err <= ROTATION_TOL:
        raise ValueError(f"{source}: field {name!r} is not orthonormal "
                         f"(max |R R^T - I| = {err:.2g} > {ROTATION_TOL:g})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > ROTATION_TOL:
        raise ValueError(f"{source}: field {name!r} is not a rotation (det = {det:.6g}, "
                         "must be +1)")


@dataclass(frozen=True, eq=False)
class Camera:
    """One pinhole camera (OpenCV convention, metres, world z up).

    Attributes:
        width, height: image size in pixels.
        K: (3, 3) intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
        R: (3, 3) world -> camera rotation.
        t: (3,) translation, x_cam = R @ x_world + t.
        dist: (5,) OpenCV distortion (k1, k2, p1, p2, k3); zeros if absent.
        name: optional label (e.g. a camera serial); written to JSON only when set.
    """

    width: int
    height: int
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    name: str = ""

    def __post_init__(self):
        for key, shape in (("K", (3, 3)), ("R", (3, 3)), ("t", (3,)), ("dist", (5,))):
            value = getattr(self, key)
            if key == "dist" and value is not None and np.size(value) < 5:
                value = np.concatenate([np.ravel(np.asarray(value, float)),
                                        np.zeros(5 - np.size(value))])
            a = np.array(value, dtype=float).reshape(shape)
            a.setflags(write=False)
            object.__setattr__(self, key, a)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def center(self) -> np.ndarray:
        """Camera position in world coordinates (3,): -R^T t."""
        return -self.R.T @ self.t

    @property
    def forward(self) -> np.ndarray:
        """Viewing direction (camera +z) in world coordinates (3,)."""
        return self.R[2].copy()

    def resized(self, width: int, height: int) -> Camera:
        """The same camera for an image resized to ``width`` x ``height``.

        Pixel centres map as u' = (u + 0.5) * sx - 0.5 (the convention of cv2.resize), so
        fx, skew and cx scale by sx = width / self.width, fy and cy by sy.
        """
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera(int(width), int(height), K, self.R, self.t, self.dist, self.name)

    def to_dict(self) -> dict:
        """The camera.json object (docs/formats.md) (plain lists)."""
        d = {"width": self.width, "height": self.height, "K": self.K.tolist(),
             "R": self.R.tolist(), "t": self.t.tolist(), "dist": self.dist.tolist()}
        if self.name:
            d["name"] = self.name
        return d

    @classmethod
    def from_dict(cls, d, source: str = "<camera>") -> Camera:
        """Validated camera from a camera.json object.

        Raises:
            ValueError: naming ``source`` and the field: a missing or unknown key, a
                non-positive size, a non-finite or singular K (last row must be [0, 0, 1]),
                an R that is not a rotation (tolerance 1e-4), a wrong shape.
        """
        if not isinstance(d, dict):
            raise ValueError(f"{source}: a camera must be a JSON object, got {type(d).__name__}")
        known = {"width", "height", "K", "R", "t", "dist", "name"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{source}: unknown camera field {unknown[0]!r} "
                             f"(known: {', '.join(sorted(known))})")
        for key in ("width", "height", "K", "R", "t"):
            if key not in d:
                raise ValueError(f"{source}: missing camera field {key!r}")
        width = _positive_int(d["width"], source, "width")
        height = _positive_int(d["height"], source, "height")
        K = as_matrix(d["K"], (3, 3), source, "K")
        check_K(K, source)
        R = as_matrix(d["R"], (3, 3), source, "R")
        _check_R(R, source)
        t = as_matrix(d["t"], (3,), source, "t")
        dist = d.get("dist")
        if dist is None:
            dist = np.zeros(5)
        else:
            if isinstance(dist, list):
                try:
                    dist = np.ravel(np.asarray(dist, dtype=float))
                except (TypeError, ValueError):
                    raise ValueError(f"{source}: field 'dist' must be 4 or 5 numbers") from None
            n = np.size(dist)
            if n not in (4, 5):
                raise ValueError(f"{source}: field 'dist' must have 4 or 5 values "
                                 f"(k1, k2, p1, p2[, k3]), got {n}")
            dist = as_matrix(np.concatenate([np.ravel(dist), np.zeros(5 - n)]), (5,),
                              source, "dist")
        name = d.get("name", "")
        if not isinstance(name, str):
            raise ValueError(f"{source}: field 'name' must be a string")
        return cls(width, height, K, R, t, dist, name)

    @classmethod
    def look_at(cls, eye, target, width: int = 160, height: int = 90, fx: float | None = None,
                fov_x_deg: float = 60.0, up=(0.0, 0.0, 1.0), name: str = "") -> Camera:
        """A distortion-free camera at ``eye`` looking at ``target`` (world z up).

        Args:
            eye, target: (3,) world positions.
            width, height: image size.
            fx: focal length in pixels (fy = fx); default from ``fov_x_deg``.
            fov_x_deg: horizontal field of view when ``fx`` is None.
            up: world direction that appears up in the image.
        """
        eye = np.asarray(eye, float)
        z = np.asarray(target, float) - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, float))
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("look_at: viewing direction parallel to `up`")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        if fx is None:
            fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
        K = np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0, 0, 1.0]])
        return cls(width, height, K, R, -R @ eye, np.zeros(5), name)


def load_cameras(path) -> list[Camera]:
    """Cameras from ``camera.json`` (one object) or ``cameras.json`` ({"cameras": [...]}).

    Either form is accepted under any file name. A directory is searched for
    cameras.json, then camera.json.

    Raises:
        FileNotFoundError: no such file.
        ValueError: invalid JSON or camera (naming the file and field).
    """
    p = Path(path)
    if p.is_dir():
        for name in ("cameras.json", "camera.json"):
            if (p / name).is_file():
                p = p / name
                break
        else:
            raise FileNotFoundError(f"{path}: no cameras.json or camera.json in directory")
    if not p.is_file():
        raise FileNotFoundError(f"{p}: camera file not found")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    if isinstance(data, dict) and "cameras" in data:
        if set(data) - {"cameras"}:
            extra = sorted(set(data) - {"cameras"})[0]
            raise ValueError(f"{p}: unknown top-level field {extra!r} (only 'cameras')")
        items = data["cameras"]
        if not isinstance(items, list) or not items:
            raise ValueError(f"{p}: field 'cameras' must be a non-empty list")
        return [Camera.from_dict(c, f"{p}: cameras[{i}]") for i, c in enumerate(items)]
    return [Camera.from_dict(data, str(p))]


def save_cameras(path, cameras) -> Path:
    """Writes cameras atomically: the single-camera form if the file is named camera.json
    and there is one camera, else the ``{"cameras": [...]}`` form."""
    cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
    if not cams:
        raise ValueError(f"{path}: no cameras to write")
    p = Path(path)
    if p.name == "camera.json" and len(cams) == 1:
        obj = cams[0].to_dict()
    else:
        obj = {"cameras": [c.to_dict() for c in cams]}
    return atomic_write_text(p, json.dumps(obj, indent=1) + "\n")


_FLIP_YZ = np.diag([1.0, -1.0, -1.0])


def import_qualisys(path, binning_factor: int = 1) -> list[Camera]:
    """Cameras of a Qualisys calibration (``.qca.txt`` XML, millimetres), in metres.

    Interpretation as Pose2Sim's ``read_qca`` + ``calib_qca_fun`` (z-up world):

    - image size from ``fov_video``: width = right - left + 1, height = bottom - top + 1
      (divided by ``binning_factor``);
    - intrinsics: focalLengthU/V, centerPointU/V are in 1/64 pixel (divided by
      64 * binning_factor); the principal point is shifted by the fov_video left/top;
    - distortion: radialDistortion1..3 and tangentalDistortion1..2 divided by
      64 * binning_factor as Pose2Sim does (k3 = radialDistortion3, which Pose2Sim drops);
    - ``transform``: x, y, z is the camera centre (mm) and M = [[r11, r12, r13], ...]
      maps world axes to Qualisys camera axes, whose y is up and z backwards; OpenCV's
      camera frame is that rotated by pi about x, so R = diag(1, -1, -1) @ M and
      t = -R @ centre.

    Cameras are ordered by their serial (natural sort). Raises ValueError naming the file
    and the camera/field on a missing or malformed attribute.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: Qualisys calibration file not found")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{p}: not valid XML ({e})") from None
    except (LookupError, UnicodeError, ValueError) as e:  # e.g. a bad encoding declaration
        raise ValueError(f"{p}: not valid XML ({' '.join(str(e).split())})") from None
    tags = root.findall("cameras/camera")
    if not tags:
        raise ValueError(f"{p}: no cameras/camera elements")
    b = float(binning_factor)
    cams = []
    for i, tag in enumerate(tags):
        serial = tag.get("serial", f"cam{i + 1:02d}")
        src = f"{p}: camera {serial}"

        def num(elem_name, attr, src=src, tag=tag):
            elem = tag.find(elem_name)
            if elem is None or elem.get(attr) is None:
                raise ValueError(f"{src}: missing {elem_name}.{attr}")
            try:
                v = float(elem.get(attr))
            except ValueError:
                raise ValueError(f"{src}: {elem_name}.{attr} is not a number") from None
            if not math.isfinite(v):
                raise ValueError(f"{src}: {elem_name}.{attr} is not finite")
            return v

        left, top = num("fov_video", "left"), num("fov_video", "top")
        width = (num("fov_video", "right") - left + 1) / b
        height = (num("fov_video", "bottom") - top + 1) / b
        s = 64.0 * b
        fu, fv = num("intrinsic", "focalLengthU") / s, num("intrinsic", "focalLengthV") / s
        cu = num("intrinsic", "centerPointU") / s - left
        cv = num("intrinsic", "centerPointV") / s - top
        K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
        dist = np.array([num("intrinsic", "radialDistortion1"),
                         num("intrinsic", "radialDistortion2"),
                         num("intrinsic", "tangentalDistortion1"),
                         num("intrinsic", "tangentalDistortion2"),
                         num("intrinsic", "radialDistortion3")]) / s
        M = np.array([[num("transform", f"r{r}{c}") for c in (1, 2, 3)] for r in (1, 2, 3)])
        _check_R(M, src, "transform.r11..r33")
        centre = np.array([num("transform", a) for a in "xyz"]) / 1000.0
        R = _FLIP_YZ @ M
        cams.append(Camera(_positive_int(round(width), src, "fov_video width"),
                           _positive_int(round(height), src, "fov_video height"),
                           K, R, -R @ centre, dist, serial))
    return sorted(cams, key=lambda c: _natural_key(c.name))


def _natural_key(s: str):
    import re

    return [int(c) if c.isdigit() else c.lower() for c in re.split(r"(\d+)", s)]
