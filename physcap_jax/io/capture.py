"""The capture directory of docs/formats.md: validated loading and atomic writing.

```
capture/
  camera.json | cameras.json   one view | {"cameras": [camera, ...]}
  masks.npz     masks: uint8 (V, T, H, W) in {0, 1}; fps: float > 0
  init.json     {"joints": [[x, y, z] x 15]}   rough first-frame pose, world metres
  truth.npz     optional: joints (T, 15, 3) world metres; fps
  frames/       optional: original images for overlays (view0/000000.png ...)
```

Checks made by :func:`load_capture` (each failure is one ``ValueError`` line naming the
file and the field): exactly one of camera.json / cameras.json; ``masks`` is uint8 (or
bool) of rank 4 with values in {0, 1}; its V equals the number of cameras and its
(H, W) each camera's (height, width); ``fps`` a finite number > 0; ``init.json`` holds
15 finite 3-vectors; ``truth.npz`` (if present) has finite ``joints`` (T', 15, 3) and a
finite ``fps`` > 0 (T' may differ from T: frames are matched by time).

``init.json`` is required for ``track``/``capture``; ``load_capture(...,
require_init=False)`` reads a directory without it (``physcap silhouettes`` writes one
only when it is given a pose: see docs/vision_data.md).

:func:`write_capture` writes everything into a hidden temporary directory beside the
destination and renames it into place at the end, so a failure never leaves a
half-written capture (an existing capture at the destination is replaced only after
the new one is complete).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physcap_jax.io.motion import N_JOINTS
from physcap_jax.io.npz import read_npz

__all__ = [
    "CAPTURE_FILES",
    "Capture",
    "atomic_dir",
    "load_capture",
    "load_init",
    "validate_joints",
    "validate_masks",
    "write_capture",
]

CAPTURE_FILES = ("camera.json", "cameras.json", "masks.npz", "init.json", "truth.npz",
                 "frames")


@dataclass(frozen=True)
class Capture:
    """A loaded capture directory.

    Attributes:
        path: The directory.
        cameras: One ``physcap_jax.io.camera.Camera`` per view (V).
        masks: (V, T, H, W) uint8 in {0, 1}.
        fps: Frame rate of the masks.
        init_joints: (15, 3) float64 rough first-frame pose (world, m), or None when the
            directory has no init.json (only with ``require_init=False``).
        truth_joints: (T', 15, 3) float64 reference markers, or None.
        truth_fps: Rate of ``truth_joints``, or None.
        frames_dir: ``path/frames`` if present, else None.
    """

    path: Path
    cameras: tuple
    masks: np.ndarray
    fps: float
    init_joints: np.ndarray | None
    truth_joints: np.ndarray | None = None
    truth_fps: float | None = None
    frames_dir: Path | None = None

    @property
    def n_views(self) -> int:
        return int(self.masks.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.masks.shape[1])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the masks."""
        return int(self.masks.shape[3]), int(self.masks.shape[2])


# ------------------------------------------------------------------------ validation


def _fps(source: str, value: Any) -> float:
    a = np.asarray(value)
    ok = a.shape in ((), (1,)) and (np.issubdtype(a.dtype, np.floating)
                                     or np.issubdtype(a.dtype, np.integer))
    v = float(a.reshape(())) if ok else float("nan")
    if not ok or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{source}: fps: must be a finite number > 0, got {value!r}")
    return v


def validate_masks(masks: Any, source: str = "masks.npz", cameras: Sequence | None = None
                   ) -> np.ndarray:
    """Checks a (V, T, H, W) mask array and returns it as uint8.

    Args:
        masks: The array (uint8 or bool, values in {0, 1}).
        source: File name for messages.
        cameras: If given, V must equal ``len(cameras)`` and (H, W) each camera's
            (height, width).

    Raises:
        ValueError: ``"<source>: masks: <problem>"``.
    """
    a = np.asarray(masks)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.dtype != np.uint8:
        raise ValueError(f"{source}: masks: expected dtype uint8 with values in {{0, 1}}, "
                         f"got {a.dtype}")
    if a.ndim != 4:
        raise ValueError(f"{source}: masks: expected shape (V, T, H, W), got {a.shape}")
    if min(a.shape) < 1:
        raise ValueError(f"{source}: masks: every dimension of (V, T, H, W) must be >= 1, "
                         f"got {a.shape}")
    if a.max() > 1:
        raise ValueError(f"{source}: masks: values must be 0 or 1, found {int(a.max())}")
    if cameras is not None:
        if len(cameras) != a.shape[0]:
            raise ValueError(f"{source}: masks: {a.shape[0]} views (V) but {len(cameras)} "
                             f"camera(s)")
        for v, cam in enumerate(cameras):
            if (int(cam.height), int(cam.width)) != a.shape[2:]:
                raise ValueError(f"{source}: masks: image size (H, W) = {a.shape[2:]} differs "
                                 f"from camera {v}'s height, width = ({cam.height}, "
                                 f"{cam.width})")
    return a


def validate_joints(value: Any, source: str, field: str, frames: bool) -> np.ndarray:
    """Checks 15 markers: (15, 3) or, with ``frames``, (T, 15, 3); finite floats."""
    expect = "(T, 15, 3)" if frames else "(15, 3)"
    try:
        a = np.asarray(value)
        if a.dtype.kind not in "iuf":  # complex, str, bool, object: not coordinates
            raise TypeError
        a = a.astype(np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: {field}: expected numbers of shape {expect}") from None
    shape_ok = a.ndim == (3 if frames else 2) and a.shape[-2:] == (N_JOINTS, 3)
    if not shape_ok or (frames and a.shape[0] < 1):
        raise ValueError(f"{source}: {field}: expected shape {expect}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise ValueError(f"{source}: {field}: contains NaN or inf (first at index {bad})")
    return a


def load_init(path: str | os.PathLike) -> np.ndarray:
    """Reads an init.json ``{"joints": [[x, y, z] x 15]}`` -> (15, 3) float64."""
    src = os.fspath(path)
    try:
        with open(src, encoding="utf-8") as f:
            d = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{src}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{src}: not valid JSON ({e})") from None
    if not isinstance(d, dict) or "joints" not in d:
        raise ValueError(f"{src}: joints: missing required key")
    return validate_joints(d["joints"], src, "joints", frames=False)


def _camera_file(d: Path) -> Path:
    single, multi = d / "camera.json", d / "cameras.json"
    if single.is_file() and multi.is_file():
        raise ValueError(f"{d}: both camera.json and cameras.json present; keep one")
    if single.is_file():
        return single
    if multi.is_file():
        return multi
    raise FileNotFoundError(f"{d}: camera.json / cameras.json: not found")


def load_capture(path: str | os.PathLike, require_init: bool = True) -> Capture:
    """Reads and validates a capture directory (module docstring).

    Args:
        path: The directory.
        require_init: Reject a directory without init.json (tracking and capture need it).

    Returns:
        The :class:`Capture`.

    Raises:
        FileNotFoundError: Missing directory or required file.
        ValueError: ``"<file>: <field>: <problem>"``.
    """
    from physcap_jax.io.camera import load_cameras

    d = Path(path)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: capture directory not found")
    cams = tuple(load_cameras(_camera_file(d)))
    if len(cams) < 1:
        raise ValueError(f"{_camera_file(d)}: cameras: need at least one camera")

    mpath = d / "masks.npz"
    if not mpath.is_file():
        raise FileNotFoundError(f"{mpath}: file not found")
    z = read_npz(str(mpath))
    for k in ("masks", "fps"):
        if k not in z:
            raise ValueError(f"{mpath}: {k}: missing required key")
    masks = validate_masks(z["masks"], str(mpath), cams)
    fps = _fps(str(mpath), z["fps"])

    ipath = d / "init.json"
    init = None
    if ipath.exists():
        init = load_init(ipath)
    elif require_init:
        raise FileNotFoundError(f"{ipath}: file not found (init.json holds the rough first-frame "
                                f"pose of the capture)")

    tj = tf = None
    tpath = d / "truth.npz"
    if tpath.exists():
        t = read_npz(str(tpath))
        for k in ("joints", "fps"):
            if k not in t:
                raise ValueError(f"{tpath}: {k}: missing required key")
        tj = validate_joints(t["joints"], str(tpath), "joints", frames=True)
        tf = _fps(str(tpath), t["fps"])
    frames = d / "frames"
    return Capture(path=d, cameras=cams, masks=masks, fps=fps, init_joints=init,
                   truth_joints=tj, truth_fps=tf,
                   frames_dir=frames if frames.is_dir() else None)


# ---------------------------------------------------------------------------- writing


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yields an empty temporary directory that becomes ``path`` when the block ends.

    On an exception the temporary directory is removed and ``path`` is untouched. An
    existing ``path`` is replaced only if it is empty or a capture directory (holds
    nothing but the files of a capture, previews and PNG images), so that ``--out .``
    cannot wipe unrelated files.

    Raises:
        ValueError: ``path`` exists and is not a directory, or holds other files.
    """
    dest = Path(path)
    if dest.exists():
        if not dest.is_dir():
            raise ValueError(f"{dest}: exists and is not a directory")
        foreign = [p.name for p in dest.iterdir() if not _capture_member(p)]
        if foreign:
            raise ValueError(f"{dest}: exists and holds files that are not part of a capture "
                             f"({', '.join(sorted(foreign)[:3])}); choose another --out")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}.tmp"))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if dest.exists():
            old = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}.old"))
            os.replace(dest, old / "x")
            os.replace(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _umask() -> int:
    m = os.umask(0o022)
    os.umask(m)
    return m


def _capture_member(p: Path) -> bool:
    if p.name in CAPTURE_FILES:
        return True
    return p.is_file() and p.suffix.lower() in (".mp4", ".png", ".json", ".txt")


def write_capture(path: str | os.PathLike, cameras: Sequence, masks: Any, fps: float,
                  init_joints: Any | None = None, truth_joints: Any | None = None,
                  truth_fps: float | None = None,
                  frames: Sequence[Sequence[np.ndarray]] | None = None,
                  extra: Callable[[Path], None] | None = None) -> Path:
    """Validates and writes a capture directory atomically.

    Args:
        path: Destination directory.
        cameras: V cameras (``physcap_jax.io.camera.Camera``); one camera is written
            as camera.json, several as cameras.json.
        masks: (V, T, H, W) uint8/bool in {0, 1}, (H, W) = each camera's (height, width).
        fps: Frame rate of the masks.
        init_joints: (15, 3) first-frame markers for init.json, or None (no init.json).
        truth_joints: Optional (T', 15, 3) reference markers for truth.npz.
        truth_fps: Their rate (default ``fps``).
        frames: Optional V sequences of BGR images for frames/view<v>/<i:06d>.png.
        extra: Optional callback ``extra(tmp_dir)`` that writes more files (a preview
            video) into the directory before it is renamed into place.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: Invalid content (nothing is written).
    """
    import cv2

    from physcap_jax.io.camera import save_cameras

    dest = Path(path)
    src = str(dest / "masks.npz")
    cams = list(cameras)
    if not cams:
        raise ValueError(f"{dest}: cameras: need at least one camera")
    m = validate_masks(masks, src, cams)
    fps = _fps(src, fps)
    init = None if init_joints is None else validate_joints(
        init_joints, str(dest / "init.json"), "joints", frames=False)
    truth = None if truth_joints is None else validate_joints(
        truth_joints, str(dest / "truth.npz"), "joints", frames=True)
    tfps = _fps(str(dest / "truth.npz"), fps if truth_fps is None else truth_fps)
    if frames is not None and len(frames) != len(cams):
        raise ValueError(f"{dest}: frames: {len(frames)} views but {len(cams)} camera(s)")

    with atomic_dir(dest) as tmp:
        save_cameras(tmp / ("camera.json" if len(cams) == 1 else "cameras.json"), cams)
        with open(tmp / "masks.npz", "wb") as f:
            np.savez_compressed(f, masks=m, fps=np.float64(fps))
        if init is not None:
            (tmp / "init.json").write_text(json.dumps({"joints": init.tolist()}) + "\n",
                                           encoding="utf-8")
        if truth is not None:
            with open(tmp / "truth.npz", "wb") as f:
                np.savez_compressed(f, joints=truth, fps=np.float64(tfps))
        if frames is not None:
            for v, imgs in enumerate(frames):
                vd = tmp / "frames" / f"view{v}"
                vd.mkdir(parents=True)
                for i, img in enumerate(imgs):
                    if not cv2.imwrite(str(vd / f"{i:06d}.png"), np.asarray(img)):
                        raise ValueError(f"{vd}: cannot write frame {i}")
        if extra is not None:
            extra(tmp)
    return dest
