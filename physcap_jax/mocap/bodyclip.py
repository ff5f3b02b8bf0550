"""Body-model motions as mocap clips and back: the parts of a body model become the joints
of a skeleton (the BVH export of ``physcap export --bvh``).

Joint j is part j's joint centre (its rest-pose ``anchor``; the root's anchor is the pelvis
centre of mass); its frame is the part's frame (``body_quat``); rest offsets are the anchor
differences (all part frames are world aligned in the rest pose), so the clip's forward
kinematics reproduces the part poses exactly. Leaf parts (head, hands, toes; the forearms
and shins of vondrak13) get an End Site at com + (com - anchor), the far end of the
segment. A clip whose joint names are a body model's part names is recognised as family
"ours"; its subject height follows from the offsets (they scale with height).
"""

from __future__ import annotations

import numpy as np

from physcap_jax.body.models import BODY_MODELS, get_body_model
from physcap_jax.body.scaling import scale_segments
from physcap_jax.math.rotations import mat_to_quat_np, quat_to_mat_np
from physcap_jax.mocap.skeleton import Clip

__all__ = ["body_clip", "body_from_offsets", "clip_body_states", "infer_height",
           "joint_positions", "motion_body", "part_scales_from_offsets"]


def _rest(body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    parents = np.array([p.parent for p in body.parts])
    anchor = np.array([p.anchor for p in body.parts], float)
    com = np.array([p.com for p in body.parts], float)
    anchor[0] = com[0]
    return parents, anchor, com


def joint_positions(body, body_pos, body_quat) -> np.ndarray:
    """(T, B, 3) world joint centres of every part: body_pos + R (anchor - com)."""
    _, anchor, com = _rest(body)
    R = quat_to_mat_np(body_quat)
    return np.asarray(body_pos, float) + np.einsum("tbij,bj->tbi", R, anchor - com)


def infer_height(body, body_pos, body_quat) -> float:
    """Subject height that best explains the motion's joint constraints (least squares).

    The joints require body_pos[c] - body_pos[p] = s (R_p a_p - R_c a_c) with a the anchor
    offsets of the 1.75 m model and s = height / 1.75; s is solved in closed form.
    """

    ref = get_body_model(body.name)
    parents, anchor, com = _rest(ref)
    R = quat_to_mat_np(body_quat)
    pos = np.asarray(body_pos, float)
    c = np.arange(1, len(parents))
    p = parents[1:]
    a_p = anchor[c] - com[p]
    a_c = anchor[c] - com[c]
    g = np.einsum("tbij,bj->tbi", R[:, p], a_p) - np.einsum("tbij,bj->tbi", R[:, c], a_c)
    d = pos[:, c] - pos[:, p]
    s = float(np.sum(g * d) / np.sum(g * g))
    return 1.75 * s


def body_clip(body, body_pos, body_quat, fps: float, name: str = "motion") -> Clip:
    """A :class:`Clip` of a body-model motion (joints = parts, see module docstring).

    Args:
        body: BodyModel (already scaled to the subject).
        body_pos: (T, B, 3) part CoM positions; body_quat: (T, B, 4) wxyz.
        fps: Frame rate.
    """
    parents, anchor, com = _rest(body)
    pos = joint_positions(body, body_pos, body_quat)
    R = quat_to_mat_np(body_quat)
    offsets = np.zeros_like(anchor)
    offsets[1:] = anchor[1:] - anchor[parents[1:]]
    leaves = [i for i in range(len(parents)) if i not in parents[1:]]
    end_offsets, end_sites = {}, {}
    for i in leaves:
        o = com[i] - anchor[i]
        o = 2 * o if np.linalg.norm(o) > 1e-6 else np.array([0.0, 0.0, 0.1])
        end_offsets[body.part_names[i]] = o
        end_sites[body.part_names[i]] = pos[:, i] + np.einsum("tij,j->ti", R[:, i], o)
    return Clip(name=name, joint_names=tuple(body.part_names), parents=parents,
                offsets=offsets, positions=pos, rotations=R, fps=float(fps),
                end_sites=end_sites, unit=1.0, source=name, skeleton="ours",
                end_offsets=end_offsets, meta={"body_model": body.name, "body": body,
                                               "height": float(body.height)})


def part_scales_from_offsets(body_name: str, offsets: np.ndarray,
                             end_offsets: dict[str, np.ndarray]) -> np.ndarray:
    """(B, 3) per-part, per-axis scale factors of a (segment-)scaled body relative to the
    1.75 m model, from a skeleton's rest offsets (see :func:`body_from_offsets`).

    A child's offset from its parent's joint scales with the parent's factors, a leaf's
    end site with its own; axes along which a part has no offset component (e.g. x and y
    of a thigh) are undetermined by the skeleton and get the median of the determined
    factors (they only change geometry widths).
    """

    ref = get_body_model(body_name)
    parents, anchor, com = _rest(ref)
    B = len(parents)
    num = np.zeros((B, 3))
    den = np.zeros((B, 3))
    ref_off = np.zeros_like(anchor)
    ref_off[1:] = anchor[1:] - anchor[parents[1:]]
    for c in range(1, B):
        p = parents[c]
        num[p] += np.abs(offsets[c] * ref_off[c])
        den[p] += ref_off[c] ** 2
    for i, name in enumerate(ref.part_names):
        if name in end_offsets:
            o = com[i] - anchor[i]
            o = 2 * o if np.linalg.norm(o) > 1e-6 else np.array([0.0, 0.0, 0.1])
            num[i] += np.abs(np.asarray(end_offsets[name]) * o)
            den[i] += o ** 2
    ok = den > 1e-8
    scales = np.where(ok, num / np.where(ok, den, 1.0), np.nan)
    fill = float(np.median(scales[ok])) if ok.any() else 1.0
    return np.where(ok, scales, fill)


def body_from_offsets(body_name: str, offsets: np.ndarray,
                      end_offsets: dict[str, np.ndarray]):
    """The body model whose part hierarchy has these rest offsets (and leaf end sites).

    Uniformly scaled bodies (``get_body_model(name, height)``) and per-segment scaled ones
    (``physcap_jax.body.scaling.scale_segments``) are both recovered: the 1.75 m model is
    stretched per part by :func:`part_scales_from_offsets`.
    """

    scales = part_scales_from_offsets(body_name, offsets, end_offsets)
    k = float(np.median(scales))  # overall size: the reported height is 1.75 k
    base = get_body_model(body_name, height=1.75 * k)
    if np.allclose(scales, k, rtol=1e-6):
        return base
    return scale_segments(base, scales / k)


def clip_body_states(clip: Clip):
    """(body, body_pos (T, B, 3), body_quat (T, B, 4)) of a family-"ours" clip.

    The body model is the one whose part names are the clip's joint names; its geometry
    is ``clip.meta["body"]`` when the clip was made by :func:`body_clip`, else rebuilt
    from the rest offsets (:func:`body_from_offsets`).
    """

    name = clip.meta.get("body_model")
    if name is None:
        for n, b in BODY_MODELS.items():
            if tuple(b.part_names) == tuple(clip.joint_names):
                name = n
                break
    if name is None:
        raise ValueError(f"{clip.source or clip.name}: joint names are not the parts of a "
                         f"known body model ({', '.join(sorted(BODY_MODELS))})")
    body = clip.meta.get("body")
    if body is None:
        body = body_from_offsets(name, clip.offsets, clip.end_offsets)
    _, anchor, com = _rest(body)
    R = clip.rotations
    xpos = clip.positions + np.einsum("tbij,bj->tbi", R, com - anchor)
    return body, xpos, mat_to_quat_np(R)


def motion_body(motion, source: str = "<motion>"):
    """The body model of a motion dict: its ``body_model`` scaled by ``body_scale``
    (B, 3) per-part factors and ``height`` when present (``physcap retarget`` output), else
    uniformly to the height that fits the joint constraints (:func:`infer_height`)."""

    name = motion["body_model"]
    if name not in BODY_MODELS:
        raise ValueError(f"{source}: body_model: {name!r} has no parts (known: "
                         f"{', '.join(sorted(BODY_MODELS))})")
    h = motion.get("height")
    if h is not None and (np.shape(h) != () or np.asarray(h).dtype.kind not in "iuf"):
        raise ValueError(f"{source}: height: must be a number (m), got {h!r}"[:160])
    h = None if h is None else float(h)
    if h is not None and not (np.isfinite(h) and 0.5 < h < 3.0):
        raise ValueError(f"{source}: height: {h:.3g} m is not a plausible subject height "
                         "(0.5 to 3 m)")
    sc = motion.get("body_scale")
    if sc is not None:
        nb = BODY_MODELS[name].nbody
        if np.asarray(sc).dtype.kind not in "iuf":
            raise ValueError(f"{source}: body_scale: expected positive ({nb}, 3) factors, "
                             f"got dtype {np.asarray(sc).dtype}")
        sc = np.asarray(sc, float)
        if sc.shape != (nb, 3) or not np.all(sc > 0) or not np.all(np.isfinite(sc)):
            raise ValueError(f"{source}: body_scale: expected positive ({nb}, 3) factors, "
                             f"got shape {sc.shape}")
        if h is None:
            raise ValueError(f"{source}: height: required with body_scale")
        return scale_segments(get_body_model(name, height=h), sc)
    if h is None:
        h = infer_height(BODY_MODELS[name], motion["body_pos"], motion["body_quat"])
    if not (np.isfinite(h) and 0.5 < h < 3.0):
        raise ValueError(f"{source}: body_pos/body_quat: implied subject height {h:.3g} m is "
                         "not plausible (are the parts assembled?)")
    return get_body_model(name, height=float(h))
