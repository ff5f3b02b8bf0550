"""Pose-error and physical-plausibility metrics (``physcap evaluate``).

Pose error (docs/formats.md): ``mpjpe_mm`` is the mean Euclidean distance over the 15 evaluation
markers and all matched frames; ``mpjpe_rel_mm`` the same after subtracting each pose's
pelvis marker. Frames are matched by time: frame i of a file is at t = i / fps (or its
``time`` key when present). With equal rates (within 1e-6) frames are paired by index over
the common length; otherwise the truth is linearly interpolated at the motion's times and
motion frames outside the truth's time span are left out. ``frames_compared`` (= ``frames``)
counts the compared frames, ``frames_motion`` and ``frames_truth`` the files' own frames,
``frames_truth_used`` the truth frames within the compared time span (paired, or between
the first and the last frame an interpolated time weighs in); :func:`length_warning` says
when frames were left out.

Either file may be a full motion.npz, any .npz with ``joints`` (T, 15, 3) and ``fps`` (the
output of another tool: no ``q`` needed), or a mocap clip (:func:`load_poses`).

Plausibility (when the motion has what they need; also reported for the truth):

- ``jitter_m_s2``: mean magnitude of the markers' acceleration (second central difference,
  each sequence at its own rate), with ``truth_jitter_m_s2`` and their ratio.
- ``foot_skate_mm_s``: mean horizontal speed of a foot while it is in contact, over frame
  pairs where it is in contact in both frames. Feet are the foot and toe parts (vondrak18)
  or the shins (vondrak13, whose shins carry the feet), tracked by their CoM; contact is
  the motion's ``contact`` array when it marks any foot contact, otherwise
  ``contact_source`` "height": a foot is in contact while its lowest point (geometry, or
  the ankle marker for marker-only data) is within ``CONTACT_HEIGHT`` = 2 cm of the ground
  (ankle marker: within 3 cm of the ankle's 5th-percentile height in the clip, the ankle
  being above the sole).
- ``penetration_max_mm`` / ``penetration_mean_mm``: depth of the deepest point below the
  ground per frame (max and mean over frames, 0 when above), from the body model's collision
  geometry placed by ``body_pos``/``body_quat`` (``penetration_source`` "geoms") or else
  from the markers ("markers"). The ground (``penetration_ground``) is the motion's own
  static environment when it carries one (``env_planes``/``env_boxes``, written by
  ``physcap simulate`` and ``replay``: "scene"), else the plane z = 0 ("z=0"). Against a
  scene a point's depth is its signed distance to the nearest surface (a plane, or a
  static box: distance outside, minus the distance to the nearest face inside), negated,
  for the geoms as the simulator probes them (a sphere's centre, a capsule's segment, a
  box's corners, less the radius), so it is the simulator's own ``penetration`` measured
  at the frames.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from physcap_jax.body.models import BODY_MODELS, BOX, CAPSULE, MARKER_NAMES, SPHERE
from physcap_jax.io.motion import REQUIRED_KEYS, validate_motion
from physcap_jax.io.npz import read_npz
from physcap_jax.math.rotations import quat_to_mat_np, rpy_to_mat_np
from physcap_jax.mocap.bodyclip import clip_body_states, motion_body
from physcap_jax.mocap.load import load_clip
from physcap_jax.mocap.markers import clip_markers

__all__ = ["CONTACT_HEIGHT", "evaluate", "evaluate_files", "foot_skate", "geom_clearance",
           "jitter", "length_warning", "load_poses", "load_truth", "lowest_geom_z",
           "match_frames", "motion_environment", "mpjpe", "penetration"]

CONTACT_HEIGHT = 0.02  # m
_ANKLE_MARGIN = 0.03  # m
_FEET = {"vondrak18": ("l_foot", "l_toes", "r_foot", "r_toes"),
         "vondrak13": ("l_shin", "r_shin")}


def _times(d: dict) -> np.ndarray:
    """Frame times: the ``time`` key when it has one per frame (finite and increasing),
    else i / fps."""
    T = d["joints"].shape[0]
    t = d.get("time")
    if t is not None and np.shape(t) == (T,) and np.asarray(t).dtype.kind in "iuf":
        t = np.asarray(t, float)
        if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise ValueError("time: must be finite and increasing")
        return t
    return np.arange(T) / d["fps"]


def match_frames(motion: dict, truth: dict) -> tuple[np.ndarray, np.ndarray, str]:
    """Motion markers and truth markers at common times.

    Returns:
        (pred (N, 15, 3), ref (N, 15, 3), how) with how "index" or "interpolated".
    """
    return _match(motion, truth)[:3]


def _match(motion: dict, truth: dict):
    """`match_frames` and the number of truth frames that take part."""
    a, b = motion["joints"], truth["joints"]
    ta, tb = _times(motion), _times(truth)
    n = min(len(a), len(b))
    if abs(motion["fps"] - truth["fps"]) <= 1e-6 * truth["fps"] and \
            np.allclose(ta[:n], tb[:n], rtol=0, atol=1e-6):
        return a[:n], b[:n], "index", n
    keep = (ta >= tb[0] - 1e-9) & (ta <= tb[-1] + 1e-9)
    ta = ta[keep]
    if len(tb) == 1:
        return a[keep], np.repeat(b, len(ta), 0), "interpolated", int(keep.any())
    k = np.clip(np.searchsorted(tb, ta, side="right") - 1, 0, len(tb) - 2)
    w = np.clip((ta - tb[k]) / (tb[k + 1] - tb[k]), 0.0, 1.0)
    # truth frames within the compared span: from the first to the last frame that weighs in
    used = np.concatenate([k[w < 1.0], k[w > 0.0] + 1])
    n_used = int(used.max() - used.min() + 1) if len(used) else 0
    w = w[:, None, None]
    return a[keep], (1 - w) * b[k] + w * b[k + 1], "interpolated", n_used


def mpjpe(pred: np.ndarray, ref: np.ndarray) -> dict[str, Any]:
    """Mean per-joint position errors (mm): absolute, pelvis-relative, per marker."""
    err = np.linalg.norm(pred - ref, axis=-1) * 1000
    rel = np.linalg.norm((pred - pred[:, :1]) - (ref - ref[:, :1]), axis=-1) * 1000
    return {"mpjpe_mm": float(err.mean()), "mpjpe_rel_mm": float(rel.mean()),
            "max_error_mm": float(err.max()),
            "per_marker_mm": {n: float(v) for n, v in zip(MARKER_NAMES, err.mean(0))}}


def jitter(joints: np.ndarray, fps: float) -> float | None:
    """Mean marker acceleration magnitude (m/s^2), second central differences."""
    if len(joints) < 3:
        return None
    acc = (joints[2:] - 2 * joints[1:-1] + joints[:-2]) * fps * fps
    return float(np.linalg.norm(acc, axis=-1).mean())


def _body_for(d: dict):
    if d.get("body") is not None:
        return d["body"]
    if d.get("body_model") not in BODY_MODELS or "body_pos" not in d:
        return None
    return motion_body(d)


def lowest_geom_z(body, body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """(T, B) lowest z of each part's collision geometry (inf for parts without geoms):
    its clearance above the plane z = 0 (`geom_clearance`)."""
    return geom_clearance(body, body_pos, body_quat, (_GROUND_Z0, np.zeros((0, 9))))


def foot_skate(d: dict, body=None) -> dict[str, Any] | None:
    """Horizontal foot speed while in contact (see module docstring), or None."""
    fps = d["fps"]
    if body is not None and body.name in _FEET:
        idx = [body.part_index(n) for n in _FEET[body.name]]
        pos = d["body_pos"][:, idx]
        contact = np.asarray(d["contact"])[:, idx] if "contact" in d else None
        source = "contact"
        if contact is None or not contact.any():
            contact = lowest_geom_z(body, d["body_pos"], d["body_quat"])[:, idx] \
                < CONTACT_HEIGHT
            source = "height"
    else:
        pos = d["joints"][:, [11, 14]]  # ankle markers
        z = pos[..., 2]
        contact = z < np.percentile(z, 5, axis=0) + _ANKLE_MARGIN
        source = "height"
    both = contact[1:] & contact[:-1]
    if len(pos) < 2 or not both.any():
        return {"foot_skate_mm_s": None, "foot_skate_frames": 0, "contact_source": source}
    v = np.linalg.norm(pos[1:, :, :2] - pos[:-1, :, :2], axis=-1) * fps * 1000
    return {"foot_skate_mm_s": float(v[both].mean()), "foot_skate_frames": int(both.sum()),
            "contact_source": source}


_Z0 = (np.array([[0.0, 0.0, 1.0, 0.0]]), np.zeros((0, 9)))  # the plane z = 0, no boxes
_TERNARY_ITERS = 60  # (2/3)^60 ~ 3e-11 of a capsule's segment


_GROUND_Z0 = np.array([[0.0, 0.0, 1.0, 0.0]])  # the plane z = 0 (normal, offset)


def motion_environment(d: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """The static environment a motion carries (``env_planes`` (P, 4): unit normal and
    offset of the planes dot(n, x) = offset; ``env_boxes`` (K, 9): centre, full size, rpy),
    or None when it has neither key (the ground is then z = 0)."""
    if "env_planes" not in d and "env_boxes" not in d:
        return None
    planes = np.asarray(d.get("env_planes", np.zeros((0, 4))), float).reshape(-1, 4)
    boxes = np.asarray(d.get("env_boxes", np.zeros((0, 9))), float).reshape(-1, 9)
    return planes, boxes


def _surfaces(env: tuple[np.ndarray, np.ndarray]):
    """(planes (P, 4) with unit normals, boxes (centre (K, 3), rotation (K, 3, 3), half
    extents (K, 3))) of ``env`` = (planes (P, 4), boxes (K, 9) centre, size, rpy)."""
    planes, bx = env
    norms = np.linalg.norm(planes[:, :3], axis=-1, keepdims=True)
    planes = planes / norms if len(planes) else planes
    return planes, (bx[:, :3], rpy_to_mat_np(bx[:, 6:9]), 0.5 * bx[:, 3:6])


def _box_sdf(p: np.ndarray, boxes: tuple) -> np.ndarray:
    """Signed distance (..., K) of points p (..., 3) to K boxes (centre (K, 3), rotation
    (K, 3, 3) local -> world, half extents (K, 3)): outside the distance, inside minus the
    distance to the nearest face."""
    c, R, h = boxes
    local = np.einsum("kji,...kj->...ki", R, p[..., None, :] - c)
    q = np.abs(local) - h
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)


def _surfaces_sdf(p: np.ndarray, planes: np.ndarray, boxes: tuple) -> np.ndarray:
    """Signed distance (...,) of points p (..., 3) to the nearest surface (inf: none)."""
    d = np.full(p.shape[:-1], np.inf)
    if len(planes):
        d = np.minimum(d, (p @ planes[:, :3].T - planes[:, 3]).min(-1))
    if len(boxes[0]):
        d = np.minimum(d, _box_sdf(p, boxes).min(-1))
    return d


def _segment_sdf(a: np.ndarray, b: np.ndarray, planes: np.ndarray, boxes: tuple) -> np.ndarray:
    """Least signed distance (T,) of the segments [a, b] (T, 3) to the surfaces: the ends
    against the planes (linear along a segment), a ternary search against each box (a
    convex set's signed distance is convex along a line)."""
    d = np.minimum(_surfaces_sdf(a, planes, boxes), _surfaces_sdf(b, planes, boxes))
    c, R, h = boxes
    for k in range(len(c)):
        one = (c[k:k + 1], R[k:k + 1], h[k:k + 1])
        lo, hi = np.zeros(len(a)), np.ones(len(a))

        def f(t, one=one):
            return _box_sdf(a + t[:, None] * (b - a), one)[:, 0]

        for _ in range(_TERNARY_ITERS):
            m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
            left = f(m1) <= f(m2)
            lo, hi = np.where(left, lo, m1), np.where(left, m2, hi)
        d = np.minimum(d, f(0.5 * (lo + hi)))
    return d


def geom_clearance(body, body_pos: np.ndarray, body_quat: np.ndarray,
                   env: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(T, B) least signed distance of each part's collision geometry to the environment
    ``env`` = (planes (P, 4), boxes (K, 9)) (inf for parts without geoms, or no surfaces),
    probed as the simulator's contact candidates are: a sphere by its centre, a capsule
    by its segment and a box by its corners, each less its radius (sim.model, thesis
    3.4.1). Negative: the part penetrates the environment by that much."""
    planes, boxes = _surfaces(env)
    T, B = body_pos.shape[:2]
    R = quat_to_mat_np(body_quat)  # (T, B, 3, 3)
    out = np.full((T, B), np.inf)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                       float)
    for i, part in enumerate(body.parts):
        for g in part.geoms:
            c = body_pos[:, i] + R[:, i] @ np.asarray(g.pos, float)
            Rg = R[:, i] @ quat_to_mat_np(np.asarray(g.quat, float)[None])[0]
            size = np.asarray(g.size, float)
            if g.type == SPHERE:
                d = _surfaces_sdf(c, planes, boxes) - size[0]
            elif g.type == CAPSULE:
                ax = size[1] * Rg[:, :, 2]
                d = _segment_sdf(c + ax, c - ax, planes, boxes) - size[0]
            elif g.type == BOX:
                pts = c[:, None] + np.einsum("tij,kj->tki", Rg, corners * size[:3])
                d = _surfaces_sdf(pts, planes, boxes).min(-1)
            else:
                continue
            out[:, i] = np.minimum(out[:, i], d)
    return out


def penetration(d: dict, body=None) -> dict[str, Any]:
    """Penetration depth (mm) below the ground, from geoms or markers: the motion's own
    environment when it has one (``penetration_ground`` "scene"), else z = 0 ("z=0")."""
    env = motion_environment(d)
    ground = "z=0" if env is None else "scene"
    env = _Z0 if env is None else env
    if body is not None:
        low = geom_clearance(body, d["body_pos"], d["body_quat"], env).min(axis=1)
        source = "geoms"
    else:
        low = _surfaces_sdf(d["joints"], *_surfaces(env)).min(axis=1)
        source = "markers"
    depth = np.maximum(0.0, -low) * 1000
    return {"penetration_max_mm": float(depth.max()), "penetration_mean_mm": float(depth.mean()),
            "penetration_frames": int((depth > 0).sum()), "penetration_source": source,
            "penetration_ground": ground}


def evaluate(motion: dict, truth: dict) -> dict[str, Any]:
    """All metrics of ``motion`` against ``truth`` (dicts with joints (T, 15, 3), fps and,
    for the plausibility figures, body_model/body_pos/body_quat/contact)."""
    pred, ref, how, truth_used = _match(motion, truth)
    if len(pred) == 0:
        raise ValueError("no frames of the motion fall inside the truth's time span")
    out: dict[str, Any] = {}
    out.update(mpjpe(pred, ref))
    out["frames"] = int(len(pred))
    out["frames_compared"] = int(len(pred))
    out["frames_motion"] = int(len(motion["joints"]))
    out["frames_truth"] = int(len(truth["joints"]))
    out["frames_truth_used"] = int(truth_used)
    out["frame_matching"] = how
    out["fps"] = float(motion["fps"])
    out["truth_fps"] = float(truth["fps"])
    jm, jt = jitter(motion["joints"], motion["fps"]), jitter(truth["joints"], truth["fps"])
    out["jitter_m_s2"] = jm
    out["truth_jitter_m_s2"] = jt
    out["jitter_ratio"] = (jm / jt) if (jm is not None and jt) else None
    for prefix, d in (("", motion), ("truth_", truth)):
        body = _body_for(d)
        fs = foot_skate(d, body)
        if fs is not None:
            out.update({prefix + k: v for k, v in fs.items()})
        out.update({prefix + k: v for k, v in penetration(d, body).items()})
    return out


def _evaluate_checked(motion: dict, truth: dict) -> dict[str, Any]:
    """`evaluate` of finite inputs whose figures overflow (coordinates near 1e300, a rate
    near 1e200): one ValueError instead of warnings and inf in the JSON."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        out = evaluate(motion, truth)

    def finite(v):
        if isinstance(v, dict):
            return all(finite(x) for x in v.values())
        return not isinstance(v, float) or np.isfinite(v)

    bad = [k for k, v in out.items() if not finite(v)]
    if bad:
        raise ValueError(f"{bad[0]}: not finite (coordinates or rates too large to compare)")
    return out


def length_warning(result: dict[str, Any]) -> str | None:
    """One line when `evaluate` left frames out (clips of different lengths or time spans),
    else None."""
    c, m = result["frames_compared"], result["frames_motion"]
    t, u = result["frames_truth"], result["frames_truth_used"]
    if c == m and u == t:
        return None
    return (f"compared {c} of {m} motion frames with {u} of {t} truth frames (the clips "
            f"differ in {'length' if result['frame_matching'] == 'index' else 'time span'}; "
            "the other frames are left out)")


def load_truth(path: str | os.PathLike) -> dict[str, Any]:
    """The reference of ``physcap evaluate``: a capture ``truth.npz`` (joints, fps), a
    ``motion.npz``, or a mocap clip (.bvh, .amc with its ASF; its evaluation markers)."""
    return load_poses(path, "truth")


def load_poses(path: str | os.PathLike, role: str = "truth") -> dict[str, Any]:
    """Either side of ``physcap evaluate``: a full ``motion.npz`` (validated by
    :func:`physcap_jax.io.motion.load_motion`), any other ``.npz`` with ``joints``
    (T, 15, 3) and ``fps`` (and optionally ``time`` (T,)), or a mocap clip (.bvh, .amc with
    its ASF: its evaluation markers, and body states for our own BVH exports).

    Args:
        path: The file.
        role: "truth" or "motion", for the messages.

    Raises:
        FileNotFoundError, ValueError: One line naming the file and the problem.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: {role} file not found")
    if p.suffix.lower() in (".bvh", ".amc"):
        clip = load_clip(p)
        d: dict[str, Any] = {"joints": clip_markers(clip), "fps": clip.fps}
        if clip.skeleton == "ours":
            body, xpos, xquat = clip_body_states(clip)
            d.update(body_model=body.name, body_pos=xpos, body_quat=xquat, body=body)
        return d
    raw = read_npz(str(p))  # eager, never unpickling; one line naming the file
    if set(REQUIRED_KEYS) <= set(raw):
        return validate_motion(raw, str(p))
    for k in ("joints", "fps"):
        if k not in raw:
            raw_keys = ", ".join(sorted(raw)) or "none"
            raise ValueError(f"{p}: {k}: missing (a {role} file needs joints (T, 15, 3) and "
                             f"fps, or all motion.npz keys; found {raw_keys})")
    j = np.asarray(raw["joints"])
    if j.ndim != 3 or j.shape[1:] != (15, 3) or j.shape[0] < 1 or j.dtype.kind not in "iuf":
        raise ValueError(f"{p}: joints: expected a float array of shape (T, 15, 3), got "
                         f"{j.dtype} {tuple(j.shape)}")
    j = j.astype(np.float64)
    if not np.all(np.isfinite(j)):
        raise ValueError(f"{p}: joints: contains NaN or inf (first at index "
                         f"{tuple(int(i) for i in np.argwhere(~np.isfinite(j))[0])})")
    fps = np.asarray(raw["fps"])
    if fps.shape not in ((), (1,)) or fps.dtype.kind not in "iuf" or \
            not (np.isfinite(float(fps.item())) and float(fps.item()) > 0):
        raise ValueError(f"{p}: fps: must be a finite number > 0, got {raw['fps']!r}")
    out = {"joints": j, "fps": float(fps.item())}
    t = np.asarray(raw.get("time", ()))
    if "time" in raw and t.shape == (len(j),) and t.dtype.kind in "iuf":
        t = t.astype(np.float64)
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError(f"{p}: time: must be finite and increasing")
        out["time"] = t
    return out


def evaluate_files(motion_path: str | os.PathLike, truth_path: str | os.PathLike
                   ) -> dict[str, Any]:
    """Loads a motion and a truth (each as :func:`load_poses` reads it) and evaluates."""
    motion = load_poses(motion_path, "motion")
    truth = load_poses(truth_path, "truth")
    if motion["joints"].shape[1] != len(MARKER_NAMES):
        raise ValueError(f"{motion_path}: joints: expected (T, {len(MARKER_NAMES)}, 3) "
                         f"markers, got "
                         f"{motion['joints'].shape}")
    try:
        return _evaluate_checked(motion, truth)
    except ValueError as e:
        raise ValueError(f"{motion_path} vs {truth_path}: {e}") from None
