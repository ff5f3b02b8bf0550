"""Canonical joints of every mocap skeleton family, the 15 evaluation markers (docs/formats.md), and
the three markers per body part of thesis eq. (5.18).

Canonical names: pelvis, spine, chest, neck, head, head_end, and per side (l_/r_)
clavicle, shoulder, elbow, wrist, hand_end, hip, knee, ankle, toe, toe_end. ``*_end`` are
end sites (BVH ``End Site`` / ASF leaf-bone ends); the others are joints.

Evaluation markers of a clip: pelvis = pelvis joint (Hips / ASF root); thorax = neck joint (the
base of the neck); head = midpoint of the head joint and its end site (the head joint
where a skeleton's head end site is degenerate, MASS); shoulder, elbow, wrist, hip, knee,
ankle = the joints of those names. Notes per family:

- cmu (cgspeed BVH): neck = ``Neck``, which sits at ``Spine1`` (the ASF thorax bone,
  11.7 cm, is dropped: see docs/mocap_io.md), so thorax/head/arm markers are that much
  lower than the ASF's.
- cmu131: the same conversion with other names; neck = ``lowerneck`` (zero offset from
  ``Chest2``, the analogue of cgspeed ``Neck``).
- asf: neck = ``lowerneck`` (start of the neck = end of the thorax bone).
- snu (woody2) has no neck joint: neck = ``Spine1`` (at shoulder level, where the neck
  starts); its ``Head`` joint is the top of the neck.
- mass: the head end site has zero length, so head = the ``Head`` joint; hand and toe end
  sites are degenerate or broken and are left out.
- ours (BVH written by ``physcap export``): the body model's own markers.
"""

from __future__ import annotations

import numpy as np

from physcap_jax.body.models import MARKER_NAMES
from physcap_jax.math.rotations import quat_to_mat
from physcap_jax.mocap.bodyclip import clip_body_states
from physcap_jax.mocap.skeleton import Clip

__all__ = [
    "CANONICAL", "CANONICAL_ENDS", "FAMILY_TABLES", "MARKER_NAMES", "body_markers",
    "canonical_end_sites", "canonical_joints", "canonical_positions", "clip_markers",
    "part_marker_offsets", "part_markers",
]

_SIDED = ("clavicle", "shoulder", "elbow", "wrist", "hand_end", "hip", "knee", "ankle", "toe",
          "toe_end")
CANONICAL = ("pelvis", "spine", "chest", "neck", "head", "head_end") + tuple(
    f"{s}_{n}" for s in ("l", "r") for n in _SIDED)
CANONICAL_ENDS = ("head_end", "l_hand_end", "r_hand_end", "l_toe_end", "r_toe_end")
# evaluation marker -> canonical joint (head is special: see clip_markers)
_MARKER_JOINT = {"pelvis": "pelvis", "thorax": "neck", "head": "head"}


def _sided(left: dict[str, str], right_of=None) -> dict[str, str]:
    """Both sides from the left side's names (``Left`` -> ``Right``, ``L`` -> ``R``...)."""
    out = {}
    for k, v in left.items():
        out["l_" + k] = v
        out["r_" + k] = right_of(v) if right_of else v.replace("Left", "Right")
    return out


def _lr(name: str) -> str:
    """ASF left -> right name: ``lfemur`` -> ``rfemur``, ``@lfingers`` -> ``@rfingers``."""
    at = "@" if name.startswith("@") else ""
    base = name[len(at):]
    return at + ("r" + base[1:] if base.startswith("l") else base)


# Values are joint names; for *_end canonicals, the joint whose end site is meant
# (``"@Joint"``) or a joint used as the end point; "a|b" lists alternatives in order.
FAMILY_TABLES: dict[str, dict[str, str]] = {
    "cmu": {"pelvis": "Hips", "spine": "Spine", "chest": "Spine1", "neck": "Neck",
            "head": "Head", "head_end": "@Head",
            **_sided({"clavicle": "LeftShoulder", "shoulder": "LeftArm", "elbow": "LeftForeArm",
                      "wrist": "LeftHand", "hip": "LeftUpLeg", "knee": "LeftLeg",
                      "ankle": "LeftFoot", "toe": "LeftToeBase", "toe_end": "@LeftToeBase"}),
            "l_hand_end": "@LFingers|@LeftHandIndex1", "r_hand_end": "@RFingers|@RightHandIndex1"},
    "cmu131": {"pelvis": "Hips", "spine": "Chest", "chest": "Chest2", "neck": "lowerneck",
               "head": "Head", "head_end": "@Head",
               **_sided({"clavicle": "LeftCollar", "shoulder": "LeftShoulder",
                         "elbow": "LeftElbow", "wrist": "LeftWrist", "hip": "LeftHip",
                         "knee": "LeftKnee", "ankle": "LeftAnkle", "toe": "LeftToe",
                         "toe_end": "@LeftToe"}),
               "l_hand_end": "@LFingers", "r_hand_end": "@RFingers"},
    "sfu": {"pelvis": "Hips", "spine": "Spine", "chest": "Spine1", "neck": "Neck",
            "head": "Head", "head_end": "@Head",
            **_sided({"clavicle": "LeftShoulder", "shoulder": "LeftArm", "elbow": "LeftForeArm",
                      "wrist": "LeftHand", "hip": "LeftUpLeg", "knee": "LeftLeg",
                      "ankle": "LeftFoot", "toe": "LeftToeBase", "toe_end": "@LeftToeBase"}),
            "l_hand_end": "L_Wrist_End", "r_hand_end": "R_Wrist_End"},
    "mass": {"pelvis": "Character1_Hips", "spine": "Character1_Spine",
             "chest": "Character1_Spine1", "neck": "Character1_Neck",
             "head": "Character1_Head",
             **_sided({"clavicle": "Character1_LeftShoulder", "shoulder": "Character1_LeftArm",
                       "elbow": "Character1_LeftForeArm", "wrist": "Character1_LeftHand",
                       "hip": "Character1_LeftUpLeg", "knee": "Character1_LeftLeg",
                       "ankle": "Character1_LeftFoot", "toe": "Character1_LeftToeBase"})},
    "snu": {"pelvis": "Hips", "spine": "Spine", "chest": "Spine1", "neck": "Spine1",
            "head": "Head", "head_end": "@Head",
            **_sided({"clavicle": "LeftShoulder1", "shoulder": "LeftArm",
                      "elbow": "LeftForeArm", "wrist": "LeftHand", "hand_end": "@LeftHand",
                      "hip": "LeftUpLeg", "knee": "LeftLeg", "ankle": "LeftFoot",
                      "toe": "LeftToes", "toe_end": "@LeftToes"})},
    "asf": {"pelvis": "root", "spine": "upperback", "chest": "thorax", "neck": "lowerneck",
            "head": "head", "head_end": "@head",
            **_sided({"clavicle": "lclavicle", "shoulder": "lhumerus", "elbow": "lradius",
                      "wrist": "lwrist", "hand_end": "@lfingers", "hip": "lfemur",
                      "knee": "ltibia", "ankle": "lfoot", "toe": "ltoes", "toe_end": "@ltoes"},
                     _lr)},
}
# The SNU right clavicle is "RightShoulder" (no "1").
FAMILY_TABLES["snu"]["r_clavicle"] = "RightShoulder"
# generic: try every table's names
_GENERIC_ORDER = ("cmu", "sfu", "cmu131", "snu", "mass", "asf")


def _candidates(clip: Clip, canon: str) -> list[str]:
    fams = [clip.skeleton] if clip.skeleton in FAMILY_TABLES else list(_GENERIC_ORDER)
    return [c for f in fams if canon in FAMILY_TABLES[f]
            for c in FAMILY_TABLES[f][canon].split("|")]


def canonical_joints(clip: Clip) -> dict[str, int]:
    """Canonical joint name -> joint index, for the canonical joints the clip has."""
    if clip.skeleton == "ours":
        raise ValueError(f"{clip.source or clip.name}: a body-model BVH has no canonical "
                         "joint table; use clip_markers")
    names = {n: i for i, n in enumerate(clip.joint_names)}
    out = {}
    for c in CANONICAL:
        for cand in _candidates(clip, c):
            if not cand.startswith("@") and cand in names:
                out[c] = names[cand]
                break
    return out


def canonical_end_sites(clip: Clip) -> dict[str, np.ndarray]:
    """Canonical end name (head_end, l_hand_end, ...) -> (T, 3) world positions."""
    names = {n: i for i, n in enumerate(clip.joint_names)}
    out = {}
    for c in CANONICAL_ENDS:
        for cand in _candidates(clip, c):
            if cand.startswith("@") and cand[1:] in clip.end_sites:
                out[c] = clip.end_sites[cand[1:]]
                break
            if not cand.startswith("@") and cand in names:
                out[c] = clip.positions[:, names[cand]]
                break
    return out


def canonical_positions(clip: Clip) -> dict[str, np.ndarray]:
    """Canonical name -> (T, 3) world positions, joints and end sites together."""
    out = {c: clip.positions[:, j] for c, j in canonical_joints(clip).items()}
    out.update(canonical_end_sites(clip))
    return out


def clip_markers(clip: Clip) -> np.ndarray:
    """The 15 evaluation markers (docs/formats.md) of a clip, (T, 15, 3) world metres.

    Raises:
        ValueError: naming the clip, the marker and the joint names tried, if the
            skeleton has no joint for one of them (unknown joint names).
    """
    if clip.skeleton == "ours":

        body, xpos, xquat = clip_body_states(clip)
        return body_markers(body, xpos, xquat)
    joints = canonical_joints(clip)
    out = np.empty((clip.n_frames, len(MARKER_NAMES), 3))
    for k, m in enumerate(MARKER_NAMES):
        c = _MARKER_JOINT.get(m, m)
        if c not in joints:
            tried = ", ".join(sorted(set(_candidates(clip, c)))) or "none"
            raise ValueError(
                f"{clip.source or clip.name}: skeleton {clip.skeleton!r}: no joint for marker "
                f"{m!r} (canonical {c!r}; tried joint names {tried}); joints are "
                f"{', '.join(clip.joint_names[:8])}{' ...' if clip.n_joints > 8 else ''}")
        out[:, k] = clip.positions[:, joints[c]]
    ends = canonical_end_sites(clip)
    if "head_end" in ends:
        out[:, 2] = 0.5 * (out[:, 2] + ends["head_end"])
    return out


def body_markers(body, xpos, xquat):
    """The 15 evaluation markers of a body model from part states, any leading batch shape.

    Args:
        body: A BodyModel.
        xpos: (..., B, 3) part CoM positions; xquat: (..., B, 4) wxyz.

    Returns:
        (..., 15, 3), identical to ``Kinematics(body).markers`` per frame.
    """

    part = np.array([i for i, _ in body.markers])
    local = np.array([o for _, o in body.markers], float)
    xp = np.asarray(xpos) if isinstance(xpos, np.ndarray) else xpos
    R = quat_to_mat(xquat[..., part, :])
    res = xp[..., part, :] + (R @ local[:, :, None])[..., 0]
    return np.asarray(res) if isinstance(xpos, np.ndarray) else res


def part_marker_offsets(body) -> np.ndarray:
    """(B, 3, 3) three markers per part in the part frame (thesis eq. 5.18).

    The thesis attaches three markers to every body part without giving their places; we
    take, in the rest pose, (0) the part's proximal joint centre (its anchor), (1) the
    point opposite the anchor through the centre of mass (com + (com - anchor), on the
    segment axis near the distal end), (2) com + r f, with f the part's forward axis (+x;
    +z for parts whose segment runs along x, the feet and toes) and r the segment half
    length, which fixes the twist about the segment. For the root (anchor = com) the
    segment axis is +z with half length 0.1 m x height / 1.75. Three non-collinear points
    per part determine the part's full pose.
    """
    out = np.zeros((body.nbody, 3, 3))
    s = body.height / 1.75
    for i, p in enumerate(body.parts):
        com, anchor = np.asarray(p.com, float), np.asarray(p.anchor, float)
        v = com - anchor
        if np.linalg.norm(v) < 1e-6:
            v = np.array([0.0, 0.0, 0.1 * s])
        half = np.linalg.norm(v)
        seg = v / half
        f = np.array([1.0, 0.0, 0.0]) if abs(seg[0]) < 0.7 else np.array([0.0, 0.0, 1.0])
        f = f - np.dot(f, seg) * seg
        f /= np.linalg.norm(f)
        out[i] = [-v, v, half * f]
    return out


def part_markers(body, xpos, xquat):
    """World positions of the three markers of every part, (..., B, 3, 3) (eq. 5.18).

    Args:
        body: A BodyModel; xpos (..., B, 3), xquat (..., B, 4) wxyz.
    """

    off = part_marker_offsets(body)
    R = quat_to_mat(xquat)  # (..., B, 3, 3)
    res = xpos[..., :, None, :] + (R[..., :, None, :, :] @ off[..., None])[..., 0]
    return np.asarray(res) if isinstance(xpos, np.ndarray) else res
