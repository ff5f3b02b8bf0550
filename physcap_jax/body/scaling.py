"""Named rest points of a body model and per-segment scaling to a subject's bone lengths.

Used by retargeting (:mod:`physcap_jax.mocap.retarget`), by body clips
(:mod:`physcap_jax.mocap.bodyclip`) and wherever a body is scaled to a skeleton. Plain
numpy. The method is described in docs/mocap_retarget.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from physcap_jax.body.models import (
    BOX,
    CAPSULE,
    MARKER_NAMES,
    SPHERE,
    BodyModel,
    get_body_model,
)
from physcap_jax.math.rotations import quat_to_mat_np

__all__ = ["BONES", "MIN_END_LENGTH", "SIDES", "bone_lengths", "estimate_height", "rest_points",
           "scale_segments", "segment_scales"]


SIDES = ("l", "r")


# extra (non-marker) points: name -> (part per model, parent point, rest direction)
_EXTRA = {
    "toe": ({"vondrak18": "toes"}, None, None),
    "toe_end": ({"vondrak18": "toes"}, "toe", (1.0, 0.0, 0.0)),
    "hand_end": ({"vondrak18": "hand", "vondrak13": "forearm"}, "wrist", (0.0, 0.0, -1.0)),
}


# bones measured on both skeletons (canonical / marker names), left and right
BONES = {
    "thigh": ("hip", "knee"), "shin": ("knee", "ankle"), "upper_arm": ("shoulder", "elbow"),
    "forearm": ("elbow", "wrist"), "foot": ("ankle", "toe"), "toes": ("toe", "toe_end"),
    "hand": ("wrist", "hand_end"),
}


_HEIGHT_BONES = ("thigh", "shin", "upper_arm", "forearm", "trunk")


MIN_END_LENGTH = 0.02  # m: shorter end bones are ignored (zero-length end sites)


# ----------------------------------------------------------------------------------------
# geometry of our body model
def rest_points(body: BodyModel, bone_len: dict | None = None) -> dict:
    """Named points of `body` in the rest pose: name -> (part index, world position (3,)).

    Markers use their evaluation-marker names; extra points are `l_toe`, `l_toe_end`,
    `l_hand_end` (and `r_*`) where the model has the part. End points lie along the part's
    rest direction at the clip's bone length `bone_len[side_bone]` when given, else at the
    model's own.
    """
    com = np.array([p.com for p in body.parts])
    out = {}
    for name, (pi, off) in zip(MARKER_NAMES, body.markers):
        out[name] = (pi, com[pi] + np.asarray(off))
    names = body.part_names
    for s in SIDES:
        for extra, (parts, parent, direction) in _EXTRA.items():
            part = parts.get(body.name)
            if part is None or f"{s}_{part}" not in names:
                continue
            pi = names.index(f"{s}_{part}")
            if parent is None:  # joint centre of the part
                out[f"{s}_{extra}"] = (pi, np.asarray(body.parts[pi].anchor, float))
                continue
            base = out[f"{s}_{parent}"][1]
            bone = {"toe_end": "toes", "hand_end": "hand"}[extra]
            default = _default_end_length(body, extra)
            length = (bone_len or {}).get(f"{s}_{bone}", default)
            out[f"{s}_{extra}"] = (pi, base + length * np.asarray(direction))
    return out


def _default_end_length(body: BodyModel, extra: str) -> float:
    ls = body.height / 1.75
    return {"toe_end": 0.065, "hand_end": 0.19}[extra] * ls


def bone_lengths(points: dict) -> dict:
    """Median bone lengths (m) of a point set name -> (T, 3) (missing bones left out).

    Keys `l_thigh`, ..., plus `hip_width`, `shoulder_width` and `trunk` (hip-joint midpoint
    to shoulder-joint midpoint).
    """
    out = {}
    for s in SIDES:
        for bone, (a, b) in BONES.items():
            pa, pb = points.get(f"{s}_{a}"), points.get(f"{s}_{b}")
            if pa is not None and pb is not None:
                out[f"{s}_{bone}"] = float(np.median(np.linalg.norm(pb - pa, axis=-1)))
    if all(k in points for k in ("l_hip", "r_hip")):
        out["hip_width"] = float(np.median(np.linalg.norm(points["l_hip"] - points["r_hip"],
                                                          axis=-1)))
    if all(k in points for k in ("l_shoulder", "r_shoulder")):
        out["shoulder_width"] = float(np.median(np.linalg.norm(
            points["l_shoulder"] - points["r_shoulder"], axis=-1)))
    if all(k in points for k in ("l_hip", "r_hip", "l_shoulder", "r_shoulder")):
        hm = 0.5 * (points["l_hip"] + points["r_hip"])
        sm = 0.5 * (points["l_shoulder"] + points["r_shoulder"])
        out["trunk"] = float(np.median(np.linalg.norm(sm - hm, axis=-1)))
    return out


def _mean_lr(lengths: dict, bone: str) -> float | None:
    vals = [lengths[k] for k in (f"l_{bone}", f"r_{bone}", bone) if k in lengths]
    return float(np.mean(vals)) if vals else None


def estimate_height(points: dict, body_name: str = "vondrak18") -> float:
    """Subject height (m) from a skeleton: ratio of summed bone lengths to the 1.75 m model.

    Args:
        points: name -> (T, 3) world positions (canonical joint names, metres).
    """
    ref = get_body_model(body_name)
    ours = bone_lengths({k: v[None] for k, (_, v) in rest_points(ref).items()})
    theirs = bone_lengths(points)
    num = den = 0.0
    for b in _HEIGHT_BONES:
        a, o = _mean_lr(theirs, b), _mean_lr(ours, b)
        if a is not None and o is not None:
            num, den = num + a, den + o
    if den == 0.0:
        raise ValueError("cannot estimate height: the skeleton lacks hips/knees/ankles/"
                         "shoulders/elbows/wrists")
    return 1.75 * num / den


def segment_scales(body: BodyModel, lengths: dict) -> np.ndarray:
    """Per-part scale factors (B, 3) along the rest axes that give `body` the bone lengths.

    Args:
        body: the (height-scaled) model.
        lengths: `bone_lengths` of the clip.
    """
    ours = bone_lengths({k: v[None] for k, (_, v) in rest_points(body).items()})
    names = body.part_names
    scales = np.ones((body.nbody, 3))

    def ratio(key):
        a, o = lengths.get(key), ours.get(key)
        return None if a is None or o is None or o <= 0 else a / o

    for s in SIDES:
        for bone, part in (("thigh", "thigh"), ("shin", "shin"), ("upper_arm", "upper_arm"),
                           ("forearm", "forearm")):
            r = ratio(f"{s}_{bone}")
            if r is not None and f"{s}_{part}" in names:
                scales[names.index(f"{s}_{part}"), 2] = r
        r = ratio(f"{s}_foot")
        if r is not None and f"{s}_foot" in names:
            scales[names.index(f"{s}_foot")] = r
    r = ratio("hip_width")
    if r is not None:
        scales[0, 1] = r
    trunk_ours, trunk_clip = ours.get("trunk"), lengths.get("trunk")
    if trunk_ours and trunk_clip:
        # the pelvis part (hip joints -> lumbar joint) keeps its height; the parts above it
        # up to the shoulders absorb the difference
        z_hip = body.parts[names.index("l_thigh")].anchor[2]
        z_lumbar = body.parts[1].anchor[2]
        below = z_lumbar - z_hip
        r = max(trunk_clip - below, 0.3 * (trunk_ours - below)) / (trunk_ours - below)
        for p in ("abdomen", "thorax", "torso"):
            if p in names:
                scales[names.index(p), 2] = r
    r = ratio("shoulder_width")
    if r is not None:
        if "thorax" in names:
            scales[names.index("thorax"), 1] = r
        else:  # vondrak13: the clavicles carry the shoulders
            for s in SIDES:
                ci = names.index(f"{s}_clavicle")
                y_sc = abs(body.parts[ci].anchor[1])
                y_sh = abs(body.parts[names.index(f"{s}_upper_arm")].anchor[1])
                want = 0.5 * lengths["shoulder_width"]
                scales[ci, 1] = max(want - y_sc, 0.2 * (y_sh - y_sc)) / (y_sh - y_sc)
    return scales


def scale_segments(body: BodyModel, scales: np.ndarray) -> BodyModel:
    """`body` with every part i stretched by diag(scales[i]) about its joint centre.

    Points of part i (child joint anchors, CoM, geoms, markers) map by
    x -> o_i' + S_i (x - o_i), o_i the part's joint centre (root: its CoM) and o_i' its new
    position. Rest frames stay world-aligned, so the Euler-angle conventions are unchanged.
    Masses are kept; inertias scale with the square of the mean factor.
    """
    scales = np.asarray(scales, float)
    if scales.shape != (body.nbody, 3) or not np.all(scales > 0):
        raise ValueError(f"scale_segments: scales must be positive ({body.nbody}, 3)")
    parts = list(body.parts)
    origin = [np.asarray(p.anchor if p.parent >= 0 else p.com, float) for p in parts]
    new_origin = [None] * len(parts)
    new_parts = []

    def tf(i, x):
        return new_origin[i] + scales[i] * (np.asarray(x, float) - origin[i])

    for i, p in enumerate(parts):
        new_origin[i] = origin[i].copy() if p.parent < 0 else tf(p.parent, p.anchor)
        com = tf(i, p.com)
        s = scales[i]
        geoms = []
        for g in p.geoms:
            size = np.asarray(g.size, float)
            if g.type == BOX:
                size = size * s
            elif g.type == CAPSULE:
                axis = np.abs(quat_to_mat_np(g.quat)[:, 2])
                size = np.array([size[0] * np.sqrt(np.prod(s) / s[np.argmax(axis)]),
                                 size[1] * float(np.linalg.norm(s * axis)), 0.0])
            elif g.type == SPHERE:
                size = size * float(np.cbrt(np.prod(s)))
            geoms.append(dataclasses.replace(g, size=tuple(float(v) for v in size),
                                             pos=tuple(float(v) for v in s * np.asarray(g.pos))))
        m2 = float(np.mean(s)) ** 2
        new_parts.append(dataclasses.replace(
            p, anchor=tuple(float(v) for v in new_origin[i]) if p.parent >= 0 else
            tuple(float(v) for v in com), com=tuple(float(v) for v in com),
            inertia=tuple(float(v) * m2 for v in p.inertia), geoms=tuple(geoms)))
    markers = tuple((pi, tuple(float(v) for v in scales[pi] * np.asarray(off)))
                    for pi, off in body.markers)
    return dataclasses.replace(body, parts=tuple(new_parts), markers=markers)
