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

from physcap_jax.mocap.skeleton import Clip

__all__ = ["body_clip", "clip_body_states", "infer_height", "joint_positions"]


def _quat_to_mat_np(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                  2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                  2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return r.reshape(q.shape[:-1] + (3, 3))


def _mat_to_quat_np(m: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    sh = m.shape[:-2]
    xyzw = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(sh + (4,))


def _rest(body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    parents = np.array([p.parent for p in body.parts])
    anchor = np.array([p.anchor for p in body.parts], float)
    com = np.array([p.com for p in body.parts], float)
    anchor[0] = com[0]
    return parents, anchor, com


def joint_positions(body, body_pos, body_quat) -> np.ndarray:
    """(T, B, 3) world joint centres of every part: body_pos + R (anchor - com)."""
    _, anchor, com = _rest(body)
    R = _quat_to_mat_np(body_quat)
    return np.asarray(body_pos, float) + np.einsum("tbij,bj->tbi", R, anchor - com)


def infer_height(body, body_pos, body_quat) -> float:
    """Subject height that best explains the motion's joint constraints (least squares).

    The joints require body_pos[c] - body_pos[p] = s (R_p a_p - R_c a_c) with a the anchor
    offsets of the 1.75 m model and s = height / 1.75; s is solved in closed form.
    """
    from physcap_jax.body.models import get_body_model

    ref = get_body_model(body.name)
    parents, anchor, com = _rest(ref)
    R = _quat_to_mat_np(body_quat)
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
    R = _quat_to_mat_np(body_quat)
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
                end_offsets=end_offsets, meta={"body_model": body.name,
                                               "height": float(body.height)})


def clip_body_states(clip: Clip):
    """(body, body_pos (T, B, 3), body_quat (T, B, 4)) of a family-"ours" clip.

    The body model is the one whose part names are the clip's joint names; its height is
    ``clip.meta["height"]`` or else follows from the rest offsets.
    """
    from physcap_jax.body.models import BODY_MODELS, get_body_model

    name = clip.meta.get("body_model")
    if name is None:
        for n, b in BODY_MODELS.items():
            if tuple(b.part_names) == tuple(clip.joint_names):
                name = n
                break
    if name is None:
        raise ValueError(f"{clip.source or clip.name}: joint names are not the parts of a "
                         f"known body model ({', '.join(sorted(BODY_MODELS))})")
    height = clip.meta.get("height")
    if height is None:
        ref = get_body_model(name)
        parents, anchor, _ = _rest(ref)
        ref_len = np.linalg.norm(anchor[1:] - anchor[parents[1:]], axis=-1).sum()
        height = 1.75 * np.linalg.norm(clip.offsets[1:], axis=-1).sum() / ref_len
    body = get_body_model(name, height=float(height))
    _, anchor, com = _rest(body)
    R = clip.rotations
    xpos = clip.positions + np.einsum("tbij,bj->tbi", R, com - anchor)
    return body, xpos, _mat_to_quat_np(R)
