"""Ready-made controllers.

`stand(body)`: one-state quiet standing on both feet (thesis 5.4.1 with M = 1: a "time"
state that is never left), in a wide stance (ankles 0.4 m apart), the pelvis 5 cm lower
than in the rest pose, the centre of mass 1 cm ahead of the middle of the feet
(`stance_pose`). Balance comes from the root orientation held upright through the hips
of the supporting legs (Algorithm 3, `control.lowlevel`: the pelvis' tilt is corrected
against the ground) and the wide base; the foot-placement term of eq. (5.10) is 0,
because with both feet planted it can only tilt one leg against the other: measured, it
lowers the push the preset survives from the front from 65 N to 55 N (vartheta = (0.3,
0.1, 0.05)), and both upper legs moved together fall at 55 N.

Measured limits of `stand()` on vondrak18 (1.75 m, 75 kg), bisection to 5 N: a 0.4 s push
at the thorax's centre of mass 1 s after the start is survived (head above 1.4 m at 4 s)
up to 65 N from the front, 65 N from the rear, 160 N from the left and 160 N from the
right (`tests/test_control_presets.py` checks 60 / 150 N and that twice those fell).
Front and rear are bounded by the feet: the centre of pressure can move at most about
0.14 m from the centre of mass (heel to toe tip is 0.275 m), and a push F at the thorax
(1.28 m) balances the ankle torque only for F < 0.14 m g / 1.28 m = 80 N; for 0.4 s
the capture point of the linear inverted pendulum stays on the foot up to about 110 N.
A 150 N push from the front or rear needs a step, which a one-state standing controller
does not take.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import BodyModel, get_body_model
from physcap_jax.control.params import (
    ControllerParams,
    Structure,
    body_layout,
    default_params,
    make_structure,
)
from physcap_jax.math.rotations import quat_to_mat_np, so3_log_np

__all__ = ["stance_pose", "stand"]


def _body_model(body) -> BodyModel:
    if isinstance(body, str):
        return get_body_model(body)
    if isinstance(body, BodyModel):
        return body
    model = getattr(body, "body", None)
    if not isinstance(model, BodyModel):
        raise ValueError("stand: body must be a body model name, a BodyModel or a HostInfo")
    return model


def _lowest(kin, body, q):
    """Lowest point (z) of the body's geoms in pose q (capsule and sphere radii, box
    corners)."""
    x, r = kin.forward_np(q[None])
    x, r = x[0], r[0]
    low = np.inf
    for i, p in enumerate(body.parts):
        for g in p.geoms:
            rg = r[i] @ quat_to_mat_np(np.asarray(g.quat, float))
            c = x[i] + r[i] @ np.asarray(g.pos, float)
            if g.type == 2:  # box
                half = np.asarray(g.size[:3], float)
                corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                    for sz in (-1, 1)]) * half
                low = min(low, float(np.min(c[2] + corners @ rg.T[:, 2])))
            elif g.type == 1:  # capsule along local z
                ax = rg[:, 2] * g.size[1]
                low = min(low, float(min(c[2] + ax[2], c[2] - ax[2]) - g.size[0]))
            else:
                low = min(low, float(c[2] - g.size[0]))
    return low


def stance_pose(body="vondrak18", stagger: float = 0.0, width: float | None = None,
                crouch: float = 0.0, lean: float = 0.0):
    """A standing pose q (ndof,) with both feet flat on z = 0 and the pelvis upright.

    Args:
        body: body model (name, `BodyModel` or `HostInfo`).
        stagger: fore-aft distance (m) between the feet: the right foot this much ahead
            of the left one.
        width: lateral distance (m) between the ankles (default: the rest pose's).
        crouch: how much (m) lower the pelvis is than in the rest pose (knees bend).
        lean: fore-aft offset (m) of the centre of mass from the middle of the two feet
            (foot centres), positive forward.

    The leg joints come from inverse kinematics (hip, knee, ankle of each leg: ankle on
    its spot, foot flat and facing +x); the pelvis is placed so that the centre of mass
    lies `lean` ahead of the middle of the feet; the pose is then lowered until its lowest
    point touches z = 0.
    """
    model = _body_model(body)
    kin = Kinematics(model)
    body_layout(model)  # the saddle-hip legs the controller needs
    q = np.zeros(model.ndof)
    q[0:3] = kin.rest_com[0]
    q[2] -= crouch
    slices = model.dof_slices()
    names = model.part_names
    ankle0 = {}
    for s, side in (("r", 0), ("l", 1)):
        ankle0[side] = np.asarray(model.parts[names.index(f"{s}_foot")].anchor, float)
    rest_width = ankle0[1][1] - ankle0[0][1]
    width = rest_width if width is None else float(width)
    masses = np.array([p.mass for p in model.parts])
    offset = np.zeros(2)  # horizontal shift of both feet relative to the pelvis
    for _ in range(4):
        targets = {}
        for side, sign in ((0, 1.0), (1, -1.0)):
            t = ankle0[side].copy()
            t[0] = sign * 0.5 * stagger + offset[0]
            t[1] = (-0.5 if side == 0 else 0.5) * width + offset[1]
            targets[side] = t
        for s, side in (("r", 0), ("l", 1)):
            th = names.index(f"{s}_thigh")
            foot = names.index(f"{s}_foot")
            idx = np.r_[slices[th], slices[th + 1], slices[foot]]  # hip 2, knee 1, ankle 3

            def resid(v, idx=idx, foot=foot, target=targets[side]):
                qq = q.copy()
                qq[idx] = v
                x, r = kin.forward_np(qq[None])
                anchor = x[0, foot] + r[0, foot] @ kin.anchor_child[foot]
                # ankle at the target relative to the pelvis, foot flat
                rel = anchor - x[0, 0] - (target - np.asarray(kin.rest_com[0]))
                rel[2] -= crouch
                return np.concatenate([rel * 10.0, so3_log_np(r[0, foot])])

            sol = least_squares(resid, q[idx] + np.r_[0.0, 0.0, 0.1, -0.05, 0.0, 0.0],
                                xtol=1e-12, ftol=1e-12)
            q[idx] = sol.x
        x, _ = kin.forward_np(q[None])
        com = masses @ x[0] / masses.sum()
        mid = 0.5 * (x[0, names.index("r_foot")] + x[0, names.index("l_foot")])
        err = com[:2] - mid[:2] - np.array([lean, 0.0])
        offset += err
    q[2] -= _lowest(kin, model, q)
    return q


def stand(body="vondrak18", stagger: float = 0.0, width: float = 0.4, crouch: float = 0.05,
          lean: float = 0.01) -> tuple[Structure, ControllerParams]:
    """One-state quiet standing on both feet (see the module docstring).

    Returns:
        (Structure, ControllerParams): one "time" state that is never left, stance "auto",
        root torque through the supporting hips; the target is the stance pose
        (`stance_pose(body, stagger, width, crouch, lean)`), which is also q0.
    """
    model = _body_model(body)
    q0 = stance_pose(model, stagger, width, crouch, lean)
    structure = make_structure(model, ("time",), stance="auto", root_torque="support")
    # root softness 1e-2 (100x the motors'): standing on both feet the split of the root
    # torque between the legs is not unique, and stiffer root rows chatter
    params = default_params(structure, q0, alpha=0.2, softness=1e-4, root_alpha=0.2,
                            root_softness=1e-2, balance=(0.0, 0.0, 0.0), duration=1.0)
    return structure, params
