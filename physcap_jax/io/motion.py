"""The ``motion.npz`` file of docs/formats.md: validated, atomic save and load.

| key        | shape / type           |
|------------|------------------------|
| fps        | float > 0              |
| body_model | str                    |
| joints     | (T, 15, 3) float       |
| q          | (T, ndof) float        |
| body_pos   | (T, B, 3) float        |
| body_quat  | (T, B, 4) float (wxyz) |
| contact    | (T, B) bool            |
| com        | (T, 3) float           |
| grf        | (T, 3) float, optional |
| torque     | (T, nact) float, opt.  |

``simulate`` adds ``objects_pos`` (T, N, 3) and ``objects_quat`` (T, N, 4), and the
static environment of the scene: ``env_planes`` (P, 4) (unit normal n and offset of each
ground plane dot(n, x) = offset; free space on the side n points to) and ``env_boxes``
(K, 9) (each static box's centre, full size along its axes, and roll-pitch-yaw in radians,
R = Rz Ry Rx: the scene file's ``center``, ``size``, ``rpy``); all are checked when
present. ``physcap evaluate`` measures penetration against that environment (else
against z = 0). Other extra keys are allowed; float arrays must be finite
everywhere. For a known body model B is its number of parts (docs/formats.md order).
A ``body_model`` of "none" (objects-only scenes) may have B = 0, no joints
(``joints`` (T, 0, 3)) and ndof = 0.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from physcap_jax.body.models import BODY_MODELS, MARKER_NAMES
from physcap_jax.io.atomic import atomic_open
from physcap_jax.io.npz import read_npz

__all__ = ["N_JOINTS", "OPTIONAL_KEYS", "REQUIRED_KEYS", "load_motion", "read_npz", "save_motion",
           "validate_motion"]

REQUIRED_KEYS: tuple[str, ...] = (
    "fps", "body_model", "joints", "q", "body_pos", "body_quat", "contact", "com",
)
OPTIONAL_KEYS: tuple[str, ...] = ("grf", "torque", "objects_pos", "objects_quat", "env_planes",
                                   "env_boxes")

N_JOINTS = len(MARKER_NAMES)  # the evaluation markers

# Loose on purpose: a float32 simulation drifts a little; this catches xyzw/zero mistakes.
_QUAT_NORM_TOL = 1e-2


def _err(source: str, key: str, msg: str) -> ValueError:
    return ValueError(f"{source}: {key}: {msg}")


def _shape_str(dims: tuple) -> str:
    return str(tuple(int(d) for d in dims))


def _float_array(source: str, key: str, value: Any, ndim: int, dims: dict[int, int | None],
                 expect: str) -> np.ndarray:
    """Checks a float array's rank, fixed dimensions and finiteness.

    Args:
        dims: axis -> required size (None: any).
        expect: Human-readable expected shape for the message, e.g. "(T, 15, 3)".
    """
    try:
        a = np.asarray(value)
    except Exception:  # ragged lists etc.
        raise _err(source, key, f"expected a numeric array of shape {expect}") from None
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating)
                               or np.issubdtype(a.dtype, np.integer)):
        raise _err(source, key, f"expected a float array of shape {expect}, got dtype {a.dtype}")
    if a.ndim != ndim or any(n is not None and a.shape[ax] != n for ax, n in dims.items()):
        raise _err(source, key, f"expected shape {expect}, got {_shape_str(a.shape)}")
    if np.issubdtype(a.dtype, np.integer):
        a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise _err(source, key, f"contains NaN or inf (first at index {bad})")
    return a


def _scalar(value: Any) -> Any:
    a = np.asarray(value)
    if a.shape not in ((), (1,)):
        return None
    return a.reshape(()).item()


def validate_motion(arrays: Mapping[str, Any], source: str = "<motion>") -> dict[str, Any]:
    """Checks a motion mapping against docs/formats.md and returns a normalised copy.

    Normalisation: ``fps`` becomes a Python float, ``body_model`` a str,
    integer arrays of float keys become float64, ``contact`` becomes bool
    (0/1 integers are accepted), extra keys become numpy arrays.

    Args:
        arrays: Key -> value.
        source: File name for error messages.

    Returns:
        The normalised dict.

    Raises:
        ValueError: ``"<source>: <key>: <problem>"``.
    """
    for k in REQUIRED_KEYS:
        if k not in arrays:
            raise _err(source, k, "missing required key")
    out: dict[str, Any] = {}

    fps = _scalar(arrays["fps"])
    is_number = isinstance(fps, (int, float)) and not isinstance(fps, bool)
    if not is_number or not np.isfinite(fps) or fps <= 0:
        raise _err(source, "fps", f"must be a finite number > 0, got {arrays['fps']!r}")
    out["fps"] = float(fps)

    body_model = _scalar(arrays["body_model"])
    if not isinstance(body_model, str) or not body_model:
        raise _err(source, "body_model",
                   f"must be a non-empty string, got {arrays['body_model']!r}")
    out["body_model"] = body_model

    objects_only = body_model == "none"
    joints = _float_array(source, "joints", arrays["joints"], 3, {2: 3}, "(T, 15, 3)")
    if joints.shape[1] != N_JOINTS and not (objects_only and joints.shape[1] == 0):
        raise _err(source, "joints", f"expected shape (T, 15, 3), got {_shape_str(joints.shape)}")
    T = joints.shape[0]
    if T < 1:
        raise _err(source, "joints", "must have at least one frame (T >= 1)")
    out["joints"] = joints

    n_parts = BODY_MODELS[body_model].nbody if body_model in BODY_MODELS else None
    b_expect = f"(T={T}, B={n_parts}" if n_parts is not None else f"(T={T}, B"
    out["q"] = _float_array(source, "q", arrays["q"], 2, {0: T}, f"(T={T}, ndof)")
    out["body_pos"] = _float_array(source, "body_pos", arrays["body_pos"], 3,
                                   {0: T, 1: n_parts, 2: 3}, b_expect + ", 3)")
    B = out["body_pos"].shape[1]
    out["body_quat"] = _float_array(source, "body_quat", arrays["body_quat"], 3,
                                    {0: T, 1: B, 2: 4}, f"(T={T}, B={B}, 4)")
    _check_quat_norm(source, "body_quat", out["body_quat"])

    contact = np.asarray(arrays["contact"])
    if contact.shape != (T, B):
        raise _err(source, "contact", f"expected shape (T={T}, B={B}), got "
                                      f"{_shape_str(contact.shape)}")
    if contact.dtype != bool:
        # 0/1 integers are a common, harmless encoding (e.g. from JAX int8); floats are not.
        if not np.issubdtype(contact.dtype, np.integer) or not np.all((contact == 0)
                                                                      | (contact == 1)):
            raise _err(source, "contact", f"must be bool (or 0/1 integers), got dtype "
                                          f"{contact.dtype}")
        contact = contact.astype(bool)
    out["contact"] = contact

    out["com"] = _float_array(source, "com", arrays["com"], 2, {0: T, 1: 3}, f"(T={T}, 3)")
    if "grf" in arrays:
        out["grf"] = _float_array(source, "grf", arrays["grf"], 2, {0: T, 1: 3}, f"(T={T}, 3)")
    if "torque" in arrays:
        out["torque"] = _float_array(source, "torque", arrays["torque"], 2, {0: T},
                                     f"(T={T}, nact)")
    if "objects_pos" in arrays:
        out["objects_pos"] = _float_array(source, "objects_pos", arrays["objects_pos"], 3,
                                          {0: T, 2: 3}, f"(T={T}, N, 3)")
    if "objects_quat" in arrays:
        n_obj = out["objects_pos"].shape[1] if "objects_pos" in out else None
        n_str = "N" if n_obj is None else f"N={n_obj}"
        out["objects_quat"] = _float_array(source, "objects_quat", arrays["objects_quat"], 3,
                                           {0: T, 1: n_obj, 2: 4}, f"(T={T}, {n_str}, 4)")
        _check_quat_norm(source, "objects_quat", out["objects_quat"])
    if "env_planes" in arrays:
        planes = _float_array(source, "env_planes", arrays["env_planes"], 2, {1: 4}, "(P, 4)")
        with np.errstate(over="ignore"):
            bad = np.abs(np.linalg.norm(planes[:, :3], axis=1) - 1.0) > 1e-6
        if np.any(bad):
            raise _err(source, "env_planes", "each row must be a unit normal and an offset")
        out["env_planes"] = planes
    if "env_boxes" in arrays:
        boxes = _float_array(source, "env_boxes", arrays["env_boxes"], 2, {1: 9}, "(K, 9)")
        if not np.all(boxes[:, 3:6] > 0):
            raise _err(source, "env_boxes", "sizes (columns 3-5) must be positive")
        out["env_boxes"] = boxes

    for k, v in arrays.items():
        if k in out:
            continue
        if not isinstance(k, str) or not k or "/" in k:
            raise _err(source, repr(k), "extra keys must be non-empty strings without '/'")
        try:
            a = np.asarray(v)
        except Exception:
            raise _err(source, k, "must be convertible to a numpy array") from None
        if a.dtype == object:
            # Object arrays need pickle, which load_motion refuses for safety.
            raise _err(source, k, "object arrays are not allowed (use numeric or str arrays)")
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            raise _err(source, k, "contains NaN or inf")
        out[k] = a
    return out


def _check_quat_norm(source: str, key: str, q: np.ndarray) -> None:
    if q.size == 0:
        return
    with np.errstate(over="ignore"):  # huge components: an inf norm, reported below
        norm = np.linalg.norm(q, axis=-1)
    err = np.abs(norm - 1.0)
    if np.max(err) > _QUAT_NORM_TOL:
        idx = tuple(int(i) for i in np.unravel_index(np.argmax(err), err.shape))
        raise _err(source, key, f"quaternions must have unit norm (w, x, y, z); norm "
                                f"{norm[idx]:.4g} at index {idx}")


def save_motion(path: str | os.PathLike, **arrays: Any) -> Path:
    """Validates and writes a motion.npz atomically.

    The file is written to a temporary name in the same directory and renamed,
    so a failure leaves no partial file (and keeps an existing one). Parent
    directories are created.

    Args:
        path: Destination (written exactly there; no ".npz" is appended).
        **arrays: The required keys (see module docstring) plus any extra keys.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: ``"<path>: <key>: <problem>"`` if a key is missing or invalid.
    """
    src = os.fspath(path)
    data = validate_motion(arrays, src)
    data["fps"] = np.float64(data["fps"])
    data["body_model"] = np.str_(data["body_model"])
    # Writing through a file object stops np.savez from appending ".npz" to the temp name.
    with atomic_open(src, "wb") as f:
        np.savez_compressed(f, **data)
    return Path(src)


def load_motion(path: str | os.PathLike) -> dict[str, Any]:
    """Reads and validates a motion.npz.

    Args:
        path: The file.

    Returns:
        Dict with ``fps`` (float), ``body_model`` (str) and numpy arrays for
        all other keys (``contact`` as bool).

    Raises:
        ValueError: ``"<path>: cannot read motion file"``, ``"<path>: not a valid
            .npz file"`` or ``"<path>: <key>: <problem>"``.
    """
    src = os.fspath(path)
    if not os.path.isfile(src):
        raise ValueError(f"{src}: cannot read motion file")
    return validate_motion(read_npz(src), src)
