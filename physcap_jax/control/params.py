"""Static structure and traced parameters of a state-space controller (thesis 5.4.1).

- `BodyLayout` (static, hashable): what the controller needs to know about the body
  model: DOF groups (thesis 5.4.1.1: the root, then one group per joint with the left and
  right side sharing values), the parts of each foot, the thighs and their saddle hips.
- `Structure` (static, hashable; a new one recompiles): the controller structure S_M of
  eq. (5.4): M states, per state its transition kind kappa_i ("time", "left", "right"),
  its stance side ("left", "right", "auto") and the chain i -> i + 1 whose last state
  stays or loops back (`loop`), plus the target encoding ("angles": t_i are the nang
  joint angles; "pca": q_d = U t_i + b, eq. 5.12) and the body layout.
- `ControllerParams` (an `equinox.Module` of traced arrays only): Theta of eq. (5.5) and
  the initial pose: per state target t_i, root orientation target, alpha and softness per
  DOF group (theta_i, eq. 3.190), balance vartheta_i (eq. 5.11), duration phi_i; gamma
  (eq. 3.188), q0, qdot0 and, for "pca", U and b. A batch of candidates is the same
  module with a leading axis on every leaf (`rollout_batch(..., params_axes=0)`).

Root orientation target (M, 3): (yaw, pitch, roll) in the convention of the pose
vector's root rotation q[3:6] (`body.kinematics`, Euler zyx: R = Rz(yaw) Ry(pitch)
Rx(roll), pitch and roll in the heading frame), with the yaw counted from a heading
(`Structure.heading`): by default the yaw of the current stance foot, so (0, 0, 0) holds
the pelvis upright, facing where the stance foot points. (The hips of vondrak18 have no
twist DOF, so the root's yaw cannot be driven through them; counting it from the stance
foot keeps the yaw target consistent with what the stance leg's joints hold.)
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.body.models import JOINT_DOFS, BodyModel
from physcap_jax.math.rotations import quat_mul

__all__ = [
    "ANKLES",
    "ENCODINGS",
    "HEADINGS",
    "ROOT_TORQUES",
    "KINDS",
    "SIDES",
    "STANCES",
    "BodyLayout",
    "ControllerParams",
    "Structure",
    "body_layout",
    "check_params",
    "default_params",
    "dof_gains",
    "make_structure",
    "pca_structure_fields",
    "root_target_quat",
    "state_targets",
]

KINDS = ("time", "left", "right")  # transition kinds kappa_i (thesis 5.4.1.3)
STANCES = ("right", "left", "auto")  # stance side of a state; "auto": the supported foot
SIDES = ("right", "left")  # side index 0 = right, 1 = left (everywhere in control/)
ENCODINGS = ("angles", "pca")
HEADINGS = ("stance_foot", "initial", "steer")  # the root target's yaw reference
ROOT_TORQUES = ("swing", "support")  # which thighs take the reaction of tau_root
ANKLES = ("joint", "ground")  # what the ankles' pitch targets are relative to
_PCA_ROOT = {"all": 3, "pitch_roll": 2, "none": 0}  # mocap.pca root modes -> root angles


@dataclass(frozen=True)
class BodyLayout:
    """Static facts of a body model that the controller uses (hashable).

    Attributes:
        nchar: character parts (bodies 0 .. nchar - 1 of the world; 0 = the pelvis).
        ndof: pose-vector length (6 root + nang).
        nang: angular joint DOFs (motor rows, in `BodyModel.dof_names()[6:]` order).
        group_names: DOF groups, "root" first, then one per joint name with the side
            prefix removed ("hip" holds r_hip and l_hip).
        dof_group: (nang,) group index (>= 1) of every angular DOF.
        thigh: part index of the (right, left) upper leg.
        foot_parts: per side (right, left) the part indices of the foot (foot, toes).
        hip_dofs: per side the two angular DOF indices of the saddle hip (y, x).
        hip_joint: per side the joint index of the hip (`Topology` joint order).
        part_names: the body model's part names.
        ankle_twist: per side the angular DOF index of the ankle's twist (`*_ankle_z`,
            about the foot's up axis), or -1 where the body has none (`Structure`'s
            heading "steer" needs it).
        ankle_pitch: per side the angular DOF index of the ankle's pitch (`*_ankle_y`),
            or -1 (`Structure.ankles` "ground" needs it).
    """

    nchar: int
    ndof: int
    nang: int
    group_names: tuple
    dof_group: tuple
    thigh: tuple
    foot_parts: tuple
    hip_dofs: tuple
    hip_joint: tuple
    part_names: tuple
    ankle_twist: tuple = (-1, -1)
    ankle_pitch: tuple = (-1, -1)

    @property
    def ngroups(self) -> int:
        """G: DOF groups including the root."""
        return len(self.group_names)


def _strip_side(name: str) -> str:
    return name[2:] if name[:2] in ("l_", "r_") else name


def body_layout(body) -> BodyLayout:
    """The `BodyLayout` of a body model (a `BodyModel`, or anything with `.body`, e.g.
    `sim.model.HostInfo`).

    The body needs saddle hips with Euler order "yx" (flexion about the pelvis' y axis,
    then abduction about the thigh's x axis) whose upper leg points straight down (-z) in
    the rest pose (vondrak18); the closed-form leg orientation of `control.balance`
    relies on it.

    Raises:
        ValueError: a body without feet parts, saddle hips or a vertical rest thigh.
    """
    model = body if isinstance(body, BodyModel) else getattr(body, "body", None)
    if not isinstance(model, BodyModel):
        raise ValueError("body_layout needs a BodyModel (or a HostInfo with a body model)")
    parts = model.parts
    names = model.part_names
    groups = ["root"]
    dof_group = []
    for p in parts[1:]:
        g = _strip_side(p.joint_name)
        if g not in groups:
            groups.append(g)
        dof_group += [groups.index(g)] * JOINT_DOFS[p.joint]
    starts = np.cumsum([0] + [JOINT_DOFS[p.joint] for p in parts[1:]])

    def part(n):
        if n not in names:
            raise ValueError(f"{model.name}: the controller needs a part {n!r}")
        return names.index(n)

    thigh, feet, hips, hip_joint = [], [], [], []
    for s in ("r", "l"):
        th = part(f"{s}_thigh")
        p = parts[th]
        if p.joint != "saddle" or p.order != "yx":
            raise ValueError(f"{model.name}: {p.name}: the controller needs a saddle hip with "
                             f"Euler order 'yx', got {p.joint} {p.order!r}")
        knee = [c for c in parts if c.parent == th]
        if len(knee) != 1:
            raise ValueError(f"{model.name}: {p.name} needs exactly one child (the shin)")
        axis = np.asarray(knee[0].anchor, float) - np.asarray(p.anchor, float)
        axis /= np.linalg.norm(axis)
        if abs(axis[2] + 1.0) > 1e-6:
            raise ValueError(f"{model.name}: {p.name}: the rest upper leg must point "
                             f"straight down (-z), got {axis}")
        foot = tuple(part(n) for n in (f"{s}_foot", f"{s}_toes") if n in names)
        if not foot:
            raise ValueError(f"{model.name}: no foot parts on side {s!r}")
        thigh.append(th)
        feet.append(foot)
        hips.append((int(starts[th - 1]), int(starts[th - 1]) + 1))
        hip_joint.append(th - 1)
    ang = list(model.dof_names()[6:])
    twist = tuple(ang.index(f"{s}_ankle_z") if f"{s}_ankle_z" in ang else -1
                  for s in ("r", "l"))
    pitch = tuple(ang.index(f"{s}_ankle_y") if f"{s}_ankle_y" in ang else -1
                  for s in ("r", "l"))
    return BodyLayout(nchar=len(parts), ndof=model.ndof, nang=model.nang,
                      group_names=tuple(groups), dof_group=tuple(dof_group),
                      thigh=tuple(thigh), foot_parts=tuple(feet), hip_dofs=tuple(hips),
                      hip_joint=tuple(hip_joint), part_names=tuple(names),
                      ankle_twist=twist, ankle_pitch=pitch)


@dataclass(frozen=True)
class Structure:
    """Controller structure S_M (thesis eq. 5.4) for one body layout. Static: a new
    structure is a new program.

    Attributes:
        layout: the body's `BodyLayout`.
        kinds: per state the transition kind kappa_i: "time" (leave after `duration`
            seconds in the state), "left" / "right" (leave when that foot becomes
            supported: one of its parts supported now and none of them at the previous
            step, per `StepInfo.supported`).
        stance: per state the stance side "right", "left" or "auto" (the foot that is
            supported alone; unchanged while both or neither are); the swing side is the
            other one. The swing upper leg gets the balance feedback (eq. 5.10) and the
            root torque (Algorithm 3).
        loop: None: the chain ends in the last state, which is never left; k: the last
            state's transition goes to state k.
        encoding: "angles" (t_i are the nang joint angles) or "pca" (t_i are `npc`
            coefficients, q_d = U t_i + b, eq. 5.12).
        npc: PCA coefficients per state ("pca").
        pca_sincos: the PCA features are (sin, cos) pairs of every angle, decoded with
            atan2 (as `mocap.pca` fits them; the thesis' footnote 2); False: the
            features are the angles.
        pca_root: root angles in front of the joint angles in the decoded vector (3 for
            a space fitted on q[3:], 2 on q[4:], 0 on q[6:]); they are not used (the root
            target is `ControllerParams.root_target`).
        heading: what the root target's yaw is counted from: "stance_foot" (the yaw of
            the current stance foot; default), "initial" (the pelvis' yaw when the
            controller started, `PolicyState.heading`) or "steer": counted from the
            initial yaw as with "initial", and the stance ankle's twist target is moved
            by the pelvis' yaw error, so the stance foot turns the body towards the
            target heading (`control.lowlevel`; needs `BodyLayout.ankle_twist`).
        root_torque: which upper legs take the reaction of the root torque in Algorithm
            3: "support" (the supported feet's, default) or "swing" (`control.lowlevel`).
        ankles: "joint" (default: the ankles' pitch targets are joint angles, foot
            against shank) or "ground": both ankles' pitch targets are shifted by the
            ground's slope along the pelvis' heading, so on a slope the shank keeps the
            inclination to gravity the target gives it on flat ground, and the swing foot
            lands parallel to the slope (`control.lowlevel`; no change on level ground).
    """

    layout: BodyLayout
    kinds: tuple
    stance: tuple
    loop: int | None = None
    encoding: str = "angles"
    npc: int = 0
    pca_sincos: bool = True
    pca_root: int = 0
    heading: str = "stance_foot"
    root_torque: str = "support"
    ankles: str = "joint"

    def __post_init__(self):
        m = len(self.kinds)
        if m < 1:
            raise ValueError("Structure: at least one state")
        bad = [k for k in self.kinds if k not in KINDS]
        if bad:
            raise ValueError(f"Structure: transition kinds must be in {KINDS}, got {bad[0]!r}")
        if len(self.stance) != m:
            raise ValueError(f"Structure: {m} states but {len(self.stance)} stance sides")
        bad = [s for s in self.stance if s not in STANCES]
        if bad:
            raise ValueError(f"Structure: stance must be in {STANCES}, got {bad[0]!r}")
        if self.loop is not None and not (0 <= self.loop < m):
            raise ValueError(f"Structure: loop must be a state index in [0, {m}), got "
                             f"{self.loop}")
        if self.encoding not in ENCODINGS:
            raise ValueError(f"Structure: encoding must be in {ENCODINGS}, got "
                             f"{self.encoding!r}")
        if self.encoding == "pca" and self.npc < 1:
            raise ValueError("Structure: a 'pca' encoding needs npc >= 1")
        if self.heading not in HEADINGS:
            raise ValueError(f"Structure: heading must be in {HEADINGS}, got {self.heading!r}")
        if self.heading == "steer" and min(self.layout.ankle_twist) < 0:
            raise ValueError("Structure: heading 'steer' needs ankles with a twist DOF "
                             "(*_ankle_z)")
        if self.root_torque not in ROOT_TORQUES:
            raise ValueError(f"Structure: root_torque must be in {ROOT_TORQUES}, got "
                             f"{self.root_torque!r}")
        if self.ankles not in ANKLES:
            raise ValueError(f"Structure: ankles must be in {ANKLES}, got {self.ankles!r}")
        if self.ankles == "ground" and min(self.layout.ankle_pitch) < 0:
            raise ValueError("Structure: ankles 'ground' needs ankles with a pitch DOF "
                             "(*_ankle_y)")
        if self.pca_root not in (0, 2, 3):
            raise ValueError(f"Structure: pca_root must be 0, 2 or 3, got {self.pca_root}")

    @property
    def nstates(self) -> int:
        """M."""
        return len(self.kinds)

    @property
    def ntarget(self) -> int:
        """Length of a state's target vector t_i."""
        return self.npc if self.encoding == "pca" else self.layout.nang

    @property
    def nfeatures(self) -> int:
        """Rows of U ("pca"): 2 (pca_root + nang) with sin/cos features, else
        pca_root + nang; 0 for "angles"."""
        if self.encoding != "pca":
            return 0
        n = self.pca_root + self.layout.nang
        return 2 * n if self.pca_sincos else n

    def next_state(self, i: int) -> int:
        """The state the transition of state i leads to (i itself: never left)."""
        if i + 1 < self.nstates:
            return i + 1
        return i if self.loop is None else self.loop

    @property
    def next_states(self) -> tuple:
        return tuple(self.next_state(i) for i in range(self.nstates))

    @property
    def leaves(self) -> tuple:
        """Per state whether its transition can fire (False for the end of a chain)."""
        return tuple(i + 1 < self.nstates or self.loop is not None
                     for i in range(self.nstates))


def make_structure(body, kinds, stance=None, loop=None, encoding="angles", npc=0,
                   pca_sincos=True, pca_root=0, heading="stance_foot",
                   root_torque="support", ankles="joint") -> Structure:
    """A `Structure` for a body (a `BodyModel`, a `HostInfo` or a `BodyLayout`).

    kinds: a sequence of "time" / "left" / "right" (or the letters "T", "L", "R" of eq.
    5.4). stance: a sequence of sides or one side for every state (default "auto")."""
    layout = body if isinstance(body, BodyLayout) else body_layout(body)
    letters = {"T": "time", "L": "left", "R": "right"}
    kinds = tuple(letters.get(k, k) for k in kinds)
    if stance is None or isinstance(stance, str):
        stance = (stance or "auto",) * len(kinds)
    return Structure(layout, kinds, tuple(stance), loop, encoding, int(npc), bool(pca_sincos),
                     int(pca_root), heading, root_torque, ankles)


def pca_structure_fields(space) -> dict:
    """`make_structure` keyword arguments for a pose space of `mocap.pca` (duck-typed:
    `.kind`, `.root`, `.basis`): encoding, npc, pca_sincos, pca_root. U and b are the
    space's `basis` and `mean` (`ControllerParams.pca_basis`, `pca_mean`)."""
    return dict(encoding="pca", npc=int(np.shape(space.basis)[1]),
                pca_sincos=space.kind == "pca", pca_root=_PCA_ROOT[space.root])


class ControllerParams(eqx.Module):
    """Controller parameters Theta (thesis eq. 5.5) and the initial pose; traced arrays
    only (M states, G DOF groups, nt target length, ndof pose length).

    Attributes:
        target: (M, nt) t_i: joint angles ("angles") or PCA coefficients ("pca").
        root_target: (M, 3) root orientation target q_d^rot: (yaw relative to the initial
            heading, pitch, roll), Euler zyx as q[3:6] (module docstring).
        alpha: (M, G) stabilisation alpha per DOF group (group 0 = the root rows, eq.
            5.7; the others the motor rows, eq. 5.8): fraction of the error removed per
            step.
        softness: (M, G) softness s (CFM) per DOF group.
        balance: (M, 3) vartheta_i: COM-COP gain, velocity gain (eq. 5.11), slerp weight
            of the feedback orientation of the swing upper leg (eq. 5.10).
        duration: (M,) phi_i: time (s) in a "time" state before its transition.
        gamma: () motor strength, N m per kg (eq. 3.188; the thesis uses 120).
        q0: (ndof,) initial pose; qdot0: (ndof,) initial pose velocity.
        pca_basis: (nf, npc) U; pca_mean: (nf,) b ("pca"; (0, 0) and (0,) otherwise).
    """

    target: jax.Array
    root_target: jax.Array
    alpha: jax.Array
    softness: jax.Array
    balance: jax.Array
    duration: jax.Array
    gamma: jax.Array
    q0: jax.Array
    qdot0: jax.Array
    pca_basis: jax.Array
    pca_mean: jax.Array


def default_params(structure: Structure, q0, target=None, alpha=0.2, softness=1e-4,
                   root_alpha=None, root_softness=None, balance=(0.0, 0.0, 0.0),
                   duration=0.5, gamma=120.0, qdot0=None, pca_basis=None, pca_mean=None,
                   dtype=jnp.float32) -> ControllerParams:
    """`ControllerParams` with every state holding the same values.

    Args:
        structure: the controller structure.
        q0: (ndof,) initial pose; with `target` None, every state's target is its joint
            angles ("angles") or zeros ("pca").
        target: (M, nt) or (nt,) targets.
        alpha, softness: one value or (G,) per group for every state; root_alpha /
            root_softness override group 0.
        balance: (3,) or (M, 3); duration: () or (M,); gamma: ().
        qdot0: (ndof,), default zeros; pca_basis, pca_mean: U (nf, npc), b (nf,).
    """
    m, lay = structure.nstates, structure.layout
    q0 = jnp.asarray(q0, dtype)
    if target is None:
        target = q0[6:] if structure.encoding == "angles" else jnp.zeros(structure.npc, dtype)
    target = jnp.broadcast_to(jnp.asarray(target, dtype), (m, structure.ntarget))

    def groups(v, root):
        v = jnp.broadcast_to(jnp.asarray(v, dtype), (lay.ngroups,))
        if root is not None:
            v = v.at[0].set(root)
        return jnp.broadcast_to(v, (m, lay.ngroups))

    nf = structure.nfeatures
    basis = jnp.zeros((nf, structure.npc) if nf else (0, 0), dtype) if pca_basis is None \
        else jnp.asarray(pca_basis, dtype)
    mean = jnp.zeros((nf,), dtype) if pca_mean is None else jnp.asarray(pca_mean, dtype)
    params = ControllerParams(
        target=target, root_target=jnp.zeros((m, 3), dtype),
        alpha=groups(alpha, root_alpha), softness=groups(softness, root_softness),
        balance=jnp.broadcast_to(jnp.asarray(balance, dtype), (m, 3)),
        duration=jnp.broadcast_to(jnp.asarray(duration, dtype), (m,)),
        gamma=jnp.asarray(gamma, dtype), q0=q0,
        qdot0=jnp.zeros_like(q0) if qdot0 is None else jnp.asarray(qdot0, dtype),
        pca_basis=basis, pca_mean=mean)
    check_params(structure, params)
    return params


def check_params(structure: Structure, params: ControllerParams, batch: tuple = ()):
    """Raise ValueError naming the first field whose shape does not fit `structure`
    (`batch`: leading batch shape of every leaf)."""
    m, lay = structure.nstates, structure.layout
    nf = structure.nfeatures
    want = dict(target=(m, structure.ntarget), root_target=(m, 3), alpha=(m, lay.ngroups),
                softness=(m, lay.ngroups), balance=(m, 3), duration=(m,), gamma=(),
                q0=(lay.ndof,), qdot0=(lay.ndof,),
                pca_basis=(nf, structure.npc) if nf else (0, 0), pca_mean=(nf,))
    for k, shape in want.items():
        got = tuple(np.shape(getattr(params, k)))
        if got != tuple(batch) + shape:
            raise ValueError(f"ControllerParams.{k}: expected shape {tuple(batch) + shape}, "
                             f"got {got}")


def state_targets(structure: Structure, params: ControllerParams, index):
    """Joint-angle targets g(t_i) (nang,) of FSM state `index` (int32 ()): t_i itself
    ("angles") or U t_i + b decoded (eq. 5.12; atan2 of the (sin, cos) features, the
    leading `pca_root` root angles dropped)."""
    t = params.target[index]
    if structure.encoding == "angles":
        return t
    f = params.pca_basis @ t + params.pca_mean
    if structure.pca_sincos:
        f = jnp.arctan2(f[0::2], f[1::2])
    return f[structure.pca_root:]


def dof_gains(structure: Structure, params: ControllerParams, index):
    """Per angular DOF alpha and softness (nang,) and the root rows' alpha and softness
    () of state `index`: the group values (left and right share them, thesis 5.4.1.1)."""
    g = np.asarray(structure.layout.dof_group, int)
    a, s = params.alpha[index], params.softness[index]
    return a[g], s[g], a[0], s[0]


def _axis_quat(axis: int, angle):
    h = 0.5 * angle
    v = [jnp.zeros_like(h)] * 3
    v[axis] = jnp.sin(h)
    return jnp.stack([jnp.cos(h)] + v, -1)


def root_target_quat(params: ControllerParams, index, heading):
    """World wxyz target (4,) of the pelvis for state `index`: Rz(heading + yaw) Ry(pitch)
    Rx(roll) of `params.root_target[index]` = (yaw, pitch, roll)."""
    yaw, pitch, roll = params.root_target[index]
    return quat_mul(quat_mul(_axis_quat(2, heading + yaw), _axis_quat(1, pitch)),
                    _axis_quat(0, roll))
