"""Simulator containers and the host-side builder.

Static vs traced (docs/design.md, "Static and traced"): everything in `Topology` is static
(Python ints/tuples, part of the compiled program: body count, joint types, row layout,
sweep count); every `jax.Array` field of `Model`, `State` and `Control` is traced, so
masses, inertias, friction, restitution, limits, gains, targets, pushes, gravity and dt can
differ between vmapped worlds without recompiling.

`build_model` turns a body model, an environment, free objects, pushes, extra joints and
attachments into a `Model`: bodies and geoms, contact candidates (thesis 3.4.1), object
contacts (free objects against the character's geoms and each other,
`SolverOptions.object_contacts`), joints (3.3.2) with their limit (3.5.2) and motor
(3.6.1) DOFs, the flat row layout and its colouring for the solver (`sim.solver`, thesis
3.2.2.7).

Attachments (rigid loads fixed to a part: a carried weight, skis) are merged into their
part: its mass, centre of mass and inertia become those of the part plus its loads, and
each load adds a collision geom to the part (`attach`; docs/design.md, "Attachments").
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import BOX, CAPSULE, JOINT_DOFS, SPHERE, BodyModel, Geom
from physcap_jax.math.rotations import quat_to_mat, quat_to_mat_np, rpy_to_mat
from physcap_jax.sim.angles import dof_axes_world, euler_angles, relative_rotations

__all__ = [
    "JOINT_ROWS",
    "SELF_MIN_GAP",
    "Control",
    "HostInfo",
    "JointSpec",
    "Model",
    "SolverOptions",
    "State",
    "Topology",
    "attach",
    "build_model",
    "dof_axes",
    "hold_control",
    "initial_state",
    "joint_angles",
    "part_positions",
    "passive_control",
    "replace",
    "stand_on_ground",
]

# articulation rows per joint type: 3 point rows (thesis eq. 3.107), plus 1 for a saddle
# (eqs. 3.117-3.118) and 2 for a hinge (eqs. 3.121-3.127)
JOINT_ROWS = {"ball": 3, "saddle": 4, "hinge": 5}


@dataclass(frozen=True)
class Topology:
    """Static structure of a simulated world (hashable; changing it recompiles)."""

    nbody: int  # dynamic bodies (character parts first, then free objects)
    nchar: int  # character parts
    # joints (one per non-root character part): (parent, child, type, euler order)
    jnt_parent: tuple
    jnt_child: tuple
    jnt_type: tuple
    jnt_order: tuple
    jnt_dof_start: tuple  # index of the joint's first angular DOF
    jnt_ndof: tuple  # angular DOFs with limit/motor rows (0 for extra articulation-only joints)
    nang: int
    # contact candidate points (every candidate is tested against the environment) and
    # contact slots (the candidates that get rows: all of a capsule's or sphere's, the
    # `keep` deepest of a box's corners, chosen each step)
    cp_body: tuple
    cp_groups: tuple  # per geom: (candidate indices tuple, keep)
    # self-collision: capsule pairs of non-adjacent character parts, one contact each
    self_pairs: tuple
    nplane: int
    # row layout
    nrows: int
    row_friction_of: tuple  # flat index of the normal row bounding a friction row, or -1
    row_warm: tuple  # 1 where warm starting applies (not friction rows)
    colours: tuple  # per colour: (bx tuple, by tuple, idx rows (n_c, m_c) nested tuples,
    #                 local friction index (n_c, m_c) nested tuples)
    nsweeps: int = 16
    warmstart: bool = True
    gyroscopic: bool = True
    split_impulse: bool = False
    project_limits: bool = True  # position projection onto the joint limits (sim.projection)
    sweep_unroll: int = 1  # PGS sweeps per iteration of the compiled sweep loop
    warmstart_grad: bool = False  # differentiate through the warm-start impulses
    root_motor: bool = False  # three root-orientation rows at the end of the flat layout
    native: bool = True  # the sweeps as the compiled CPU kernel (sim.native) where it runs
    # object contacts (`SolverOptions.object_contacts`): per pair of geoms of two dynamic
    # bodies (body X, body Y, kind, contact slots); kind "ss" sphere/capsule against
    # sphere/capsule, "pb" a sphere (X) against a box (Y), "sb" a capsule (X) against a box
    # (Y), "bb" box against box (its `slots` deepest corner and edge points,
    # sim.rows.object_contacts); 3 rows per slot after the self-collision rows
    obj_pairs: tuple = ()

    @property
    def njnt(self) -> int:
        """Joints (character joints, then extra articulation-only joints)."""
        return len(self.jnt_child)

    @property
    def dof_joints(self) -> tuple:
        """Indices of the joints whose DOFs carry limit and motor rows."""
        return tuple(j for j in range(self.njnt) if self.jnt_ndof[j] > 0)

    @property
    def ncand(self) -> int:
        """Contact candidates tested against the environment."""
        return len(self.cp_body)

    @property
    def slot_body(self) -> tuple:
        """Body of every contact slot (one slot = one contact with 3 rows)."""
        return tuple(self.cp_body[g[0][0]] for g in self.cp_groups for _ in range(g[1]))

    @property
    def nself(self) -> int:
        """Self-collision contacts (3 rows each, after the environment contacts)."""
        return len(self.self_pairs)

    @property
    def nobj(self) -> int:
        """Object contact slots (3 rows each, after the self-collision contacts)."""
        return sum(p[3] for p in self.obj_pairs)

    @property
    def obj_slot_bodies(self) -> tuple:
        """(body X, body Y) of every object contact slot (the normal pushes X along +n)."""
        return tuple((p[0], p[1]) for p in self.obj_pairs for _ in range(p[3]))

    @property
    def self_row_start(self) -> int:
        """First self-collision row (after three rows per contact slot)."""
        return self.contact_row_start + 3 * self.ncp

    @property
    def obj_row_start(self) -> int:
        """First object contact row (after three rows per self-collision pair)."""
        return self.self_row_start + 3 * self.nself

    @property
    def ncp(self) -> int:
        """Contact slots (rows come in threes: normal, two friction)."""
        return sum(g[1] for g in self.cp_groups)

    @property
    def njrows(self) -> int:
        """Articulation rows (the first rows of the flat layout, joint by joint)."""
        return sum(JOINT_ROWS[t] for t in self.jnt_type)

    @property
    def motor_row_start(self) -> int:
        """First motor row (after the articulation rows and one limit row per DOF)."""
        return self.njrows + self.nang

    @property
    def contact_row_start(self) -> int:
        """First contact row (after one motor row per DOF)."""
        return self.njrows + 2 * self.nang

    @property
    def root_row_start(self) -> int:
        """First of the three root-orientation rows (the last rows of the flat layout), or
        -1 without them (`SolverOptions.root_motor`)."""
        return self.nrows - 3 if self.root_motor else -1


class Model(eqx.Module):
    """Traced physical parameters plus the static topology."""

    topo: Topology = eqx.field(static=True)
    body_mass: jax.Array  # (nb,)
    body_inertia: jax.Array  # (nb, 3) principal moments in the body frame
    gravity: jax.Array  # (3,)
    dt: jax.Array  # ()
    jnt_anchor_p: jax.Array  # (nj, 3) joint centre in the parent frame
    jnt_anchor_c: jax.Array  # (nj, 3) joint centre in the child frame
    jnt_axis_p: jax.Array  # (nj, 3) saddle: parent axis; hinge: axis (parent frame)
    jnt_axis_c: jax.Array  # (nj, 3) saddle: child axis; hinge: axis (child frame)
    dof_limits: jax.Array  # (nang, 2)
    self_seg: jax.Array  # (npair, 2, 2, 3) capsule segment ends (part A, part B) in body frames
    self_radius: jax.Array  # (npair, 2)
    self_friction: jax.Array  # (npair,)
    cp_local: jax.Array  # (ncp, 3) candidate point in its body frame
    cp_radius: jax.Array  # (ncp,)
    cp_friction: jax.Array  # (ncp,)
    cp_restitution: jax.Array  # (ncp,)
    # sliding candidates (a capsule's middle one, see sim.collision): candidate indices
    # (static) and their capsule's segment ends in the body frame (nslide, 2, 3)
    cp_slide: tuple = eqx.field(static=True)
    cp_seg: jax.Array
    plane_normal: jax.Array  # (npl, 3) unit; solid side is normal . x < offset
    plane_offset: jax.Array  # (npl,)
    plane_friction: jax.Array
    plane_restitution: jax.Array
    box_center: jax.Array  # (nbx, 3)
    box_rot: jax.Array  # (nbx, 3, 3) box frame -> world
    box_half: jax.Array  # (nbx, 3)
    box_friction: jax.Array
    box_restitution: jax.Array
    push_onehot: jax.Array  # (npush, nb) which body each push acts on
    push_force: jax.Array  # (npush, 3) world force (N)
    push_point: jax.Array  # (npush, 3) application point offset from the CoM, body frame
    push_start: jax.Array  # (npush,)
    push_duration: jax.Array  # (npush,)
    joint_erp: jax.Array  # () fraction of joint error removed per step (3.2.4.1)
    joint_cfm: jax.Array  # () softness of joint rows (3.2.2.6)
    limit_erp: jax.Array
    contact_erp: jax.Array
    contact_cfm: jax.Array
    contact_skip: jax.Array  # () far contacts pinned to zero (SolverOptions.contact_skip)
    omega: jax.Array  # () PGS over-relaxation
    momentum: jax.Array  # () heavy-ball momentum between PGS sweeps (sim.solver)
    warm_factor: jax.Array  # () fraction of last step's impulses used as a warm start
    limit_projection: jax.Array  # () largest limit correction per DOF and step (rad)
    # object contacts (`Topology.obj_pairs`): per pair, the two geoms (X, Y) in their body
    # frames: centre (nop, 2, 3), rotation geom -> body (nop, 2, 3, 3), size (nop, 2, 3)
    # (sphere (r, 0, 0), capsule (r, half segment, 0) along its z, box half extents), and
    # the combined friction (smaller) and restitution (larger) (nop,)
    obj_geom_pos: jax.Array
    obj_geom_rot: jax.Array
    obj_geom_size: jax.Array
    obj_friction: jax.Array
    obj_restitution: jax.Array


class State(eqx.Module):
    """Maximal-coordinate state: per-body CoM position, orientation, twist."""

    xpos: jax.Array  # (nb, 3)
    xquat: jax.Array  # (nb, 4) wxyz
    vel: jax.Array  # (nb, 3) world linear velocity of the CoM
    angvel: jax.Array  # (nb, 3) world angular velocity
    time: jax.Array  # ()
    lam: jax.Array  # (nrows,) last impulses (warm start)


class Control(eqx.Module):
    """Per-step actuation (thesis 3.6.1): one motor row per angular joint DOF.

    target: desired joint angles q_d^ang (nang,); alpha: stabilisation as a fraction of the
    error removed per step (rate alpha / dt); softness: CFM s of the motor rows; gamma:
    strength, bounds +-gamma (m_X + m_Y)/2 (eq. 3.186-3.187, N m per kg); active: 1 for
    driven DOFs, 0 for passive ones. force/torque: extra world force/torque on each body's
    CoM for this step (nb, 3).

    root_target (4,) wxyz, root_alpha (), root_softness (), root_active (): the
    root-orientation stabilisation of thesis eq. (5.7), three rows between the root part
    and the world that drive its world orientation towards `root_target`, bounds +-gamma
    m_root (eq. 3.188 with the world's side taken as the root's mass). Used only by a
    model built with `SolverOptions(root_motor=True)`; the controllers of `control/`
    solve with them on to measure the root torque and then off (thesis Algorithm 3).
    """

    target: jax.Array
    alpha: jax.Array
    softness: jax.Array
    gamma: jax.Array
    active: jax.Array
    force: jax.Array
    torque: jax.Array
    root_target: jax.Array
    root_alpha: jax.Array
    root_softness: jax.Array
    root_active: jax.Array


def _root_off(dtype):
    """Root-orientation fields of a `Control` with those rows off."""
    z = jnp.zeros((), dtype)
    return jnp.array([1.0, 0.0, 0.0, 0.0], dtype), z, z, z


def passive_control(model: Model) -> Control:
    """All motors off, no external force."""
    t = model.topo
    z = jnp.zeros(t.nang, model.dt.dtype)
    zb = jnp.zeros((t.nbody, 3), model.dt.dtype)
    return Control(z, z + 0.1, z, jnp.zeros((), z.dtype), z, zb, zb, *_root_off(z.dtype))


def hold_control(model: Model, target, alpha=0.1, softness=1e-4, gamma=120.0) -> Control:
    """Motors on every DOF driving towards `target` (nang,)."""
    t = model.topo
    dtype = model.dt.dtype
    target = jnp.asarray(target, dtype)
    one = jnp.ones(t.nang, dtype)
    zb = jnp.zeros((t.nbody, 3), dtype)
    return Control(target, one * alpha, one * softness, jnp.asarray(gamma, dtype), one, zb, zb,
                   *_root_off(dtype))


# ----------------------------------------------------------------------------------------
# builder

@dataclass(frozen=True)
class SolverOptions:
    """Solver settings. Static: nsweeps, warmstart, gyroscopic, split_impulse, sweep_unroll,
    warmstart_grad, root_motor and whether limit_projection > 0. Traced: the
    rest (erp: fraction of a position error corrected per step; cfm: softness).

    split_impulse: position errors of joints, limits and contacts are corrected by pseudo
    velocities that move the bodies but are not kept (Bullet's split impulse, Box2D's
    relax pass), so stabilisation adds no energy; False (the default) gives Baumgarte
    stabilisation (thesis eq. 3.103) in the real velocities. Measured: split impulse
    holds joint limits worse in a 5 s humanoid drop (docs/design.md, "Stabilisation and
    softness"), so it is off by default.
    momentum: heavy-ball acceleration of the sweeps (each sweep starts from
    x_k + momentum (x_k - x_{k-1}), except the last sweep, which is plain); 0 = plain
    PGS. Measured on batches of humanoid drops (docs/design.md, "Solver: projected
    Gauss-Seidel"; scripts/drop_report.py): 0.8 at 20 sweeps holds limits and contacts
    about as well as 80 plain sweeps.
    warmstart_grad: False (the default): automatic differentiation treats the previous
    step's impulses, which start this step's solve, as constants (`jax.lax.stop_gradient`;
    the simulation itself is unchanged). The 16 sweeps do not converge, so the exact
    derivative of the computed solve runs back through every earlier step's impulses, and
    through a standing humanoid's contacts that chain grows without bound (40 steps:
    gradients 1e3-1e5 against central differences of 1). Detached, gradients stay of the
    size of the differences with the right signs over 1 s (docs/design.md, "Gradients
    through rollouts"; docs/accuracy.md, "Gradients"). True: the
    exact derivative, the better choice over a few steps (10 steps: equal to the
    differences).
    """

    nsweeps: int = 16
    warmstart: bool = True
    gyroscopic: bool = True
    split_impulse: bool = False
    box_contacts: int = 4  # corners of a box that get contact rows (its deepest; 8 = all)
    self_collision: bool = False  # capsule-capsule contacts between non-adjacent parts
    omega: float = 1.0
    momentum: float = 0.8
    warm_factor: float = 0.8
    joint_erp: float = 0.5
    joint_cfm: float = 1e-6
    limit_erp: float = 0.5
    contact_erp: float = 0.2  # standing: deepest corner 1.1 mm (0.3: 1.8-2.0 mm; docs/design.md)
    contact_cfm: float = 1e-6
    # a contact slot farther from the environment than this (m) plus its approach within
    # the step (dist > contact_skip + dt max(-v_n, 0)), and not warm-started, gets no
    # impulse this step: its rows are pinned to zero, which the CPU kernel leaves out of
    # its sweeps (faster: docs/performance.md). inf (the default) pins none. Off by default
    # because the 16 sweeps do not converge: during an impact a separating slot a few cm
    # away can take an impulse that a pinned one does not, and a chaotic motion then
    # diverges (scripts/contact_skip_report.py: 0.3 m drops differ, standing worlds keep
    # their bits)
    contact_skip: float = float("inf")
    limit_projection: float = 0.2
    sweep_unroll: int = 1  # sweeps per iteration of the compiled loop (static; speed only)
    warmstart_grad: bool = False  # static; AD through the warm-start impulses (see above)
    root_motor: bool = False  # static; root-orientation rows (`Control.root_*`, eq. 5.7)
    # static; the PGS sweeps as one compiled CPU kernel (`physcap_jax.sim.native`) when it
    # is built and the program runs on a CPU in float32; False: the pure-JAX sweeps (the
    # reference, and what every other platform runs). Same row updates, equal to float32
    # round-off
    native: bool = True
    # static; contacts of free objects with the character's geoms and with each other (off:
    # objects collide with the environment only). Off by default like self_collision: every
    # pair is a block of its own that shares the object, so an object adds about one solver
    # colour per character geom (docs/design.md, "Contacts between dynamic bodies")
    object_contacts: bool = False
    # static; contact slots of a box-box pair of an object and a part (its deepest corner
    # and edge points; two objects' box pairs get box_contacts): each slot lengthens the
    # object's chain of rows in every sweep
    object_box_contacts: int = 1


@dataclass(frozen=True)
class JointSpec:
    """An extra articulation-only joint (no limit or motor rows), e.g. a pendulum pivot.

    child/parent: body indices (parent -1 = the static world); anchor: world position of the
    joint centre in the initial state; axis: hinge axis or saddle parent axis (world);
    axis2: saddle child axis (world, perpendicular to axis).
    """

    type: str
    child: int
    parent: int
    anchor: tuple
    axis: tuple = (0.0, 1.0, 0.0)
    axis2: tuple = (1.0, 0.0, 0.0)


@dataclass
class HostInfo:
    """Host-side description kept beside the Model (names, geoms for rendering).

    body: the simulated body model (with its attachments merged, `attach`), kin its
    kinematics (pose q <-> the simulated body frames); base_body: the body model as given
    (without attachments); com_offset (nb, 3): the part's own centre of mass (the origin of
    `base_body`'s part frame) in the simulated body frame, zero for parts without
    attachments and for objects (`part_positions`)."""

    body: BodyModel | None
    kin: Kinematics | None
    body_names: tuple
    geoms: dict  # type, size, body, pos, quat arrays (render/IO convention)
    objects: tuple
    attachments: tuple = ()
    base_body: BodyModel | None = None
    com_offset: np.ndarray | None = None


def _geom_points(gtype, size, pos, quat):
    """Contact candidate points (local to the body), radii and segments of one geom.

    segments: per candidate, None (a fixed point) or the capsule's segment ends (2, 3)
    (local) for the sliding middle candidate of a capsule (sim.collision)."""
    rot = np.asarray(quat_to_mat(jnp.asarray(quat, jnp.float32)), float)
    pos = np.asarray(pos, float)
    if gtype == SPHERE:
        return [pos], [size[0]], [None]
    if gtype == CAPSULE:
        r, h = size[0], size[1]
        ax = rot[:, 2]
        ends = np.stack([pos + h * ax, pos - h * ax])
        return [pos + h * ax, pos, pos - h * ax], [r, r, r], [None, ends, None]
    half = np.asarray(size[:3], float)
    pts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                pts.append(pos + rot @ (half * np.array([sx, sy, sz])))
    return pts, [0.0] * 8, [None] * 8


def _object_geom(obj):
    shape = {"sphere": SPHERE, "capsule": CAPSULE, "box": BOX}[obj.shape]
    s = tuple(float(v) for v in obj.size)
    if shape == SPHERE:
        size = (s[0], 0.0, 0.0)
        m = obj.mass
        inertia = (0.4 * m * s[0] ** 2,) * 3
    elif shape == CAPSULE:
        r, length = s[0], s[1]
        size = (r, 0.5 * length, 0.0)
        m = obj.mass
        ix = m * (3 * r * r + length * length) / 12 + 0.25 * m * r * r
        inertia = (ix, ix, 0.5 * m * r * r)
    else:
        size = tuple(0.5 * v for v in s)
        x, y, z = s
        m = obj.mass
        inertia = (m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12)
    return shape, size, inertia


# ----------------------------------------------------------------------------------------
# attachments: rigid loads merged into their part

_SIZE_LEN = {"sphere": 1, "capsule": 2, "box": 3}


def _steiner(d):
    """Parallel-axis term |d|^2 E - d d^T (3, 3) of a unit mass at offset d (3,)."""
    d = np.asarray(d, float)
    return float(d @ d) * np.eye(3) - np.outer(d, d)


def _attachment(k, a):
    """Validated attachment k: (geom type, geom size, principal inertia (3,) in its own
    frame, offset (3,), rotation attachment -> part (3, 3), unit quat (4,), mass)."""
    shape = getattr(a, "shape", None)
    if shape not in _SIZE_LEN:
        raise ValueError(f"attachments[{k}].shape: must be box, sphere or capsule, got "
                         f"{shape!r}")
    size = np.asarray(getattr(a, "size", ()), float).reshape(-1)
    if size.shape != (_SIZE_LEN[shape],) or not np.all(np.isfinite(size)) or size.min() <= 0:
        raise ValueError(f"attachments[{k}].size: a {shape} needs {_SIZE_LEN[shape]} positive "
                         f"numbers, got {getattr(a, 'size', None)!r}")
    mass = float(getattr(a, "mass", 0.0))
    if not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"attachments[{k}].mass: must be positive, got {mass}")
    offset = np.asarray(getattr(a, "offset", (0.0, 0.0, 0.0)), float).reshape(-1)
    if offset.shape != (3,) or not np.all(np.isfinite(offset)):
        raise ValueError(f"attachments[{k}].offset: must be 3 finite numbers")
    quat = np.asarray(getattr(a, "quat", (1.0, 0.0, 0.0, 0.0)), float).reshape(-1)
    if quat.shape != (4,) or not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-12:
        raise ValueError(f"attachments[{k}].quat: must be a non-zero quaternion (w, x, y, z)")
    quat = quat / np.linalg.norm(quat)
    gtype, gsize, inertia = _object_geom(a)
    return gtype, gsize, np.asarray(inertia, float), offset, quat_to_mat_np(quat), quat, mass


def attach(body: BodyModel, attachments) -> tuple[BodyModel, np.ndarray]:
    """The body model with rigid loads merged into their parts (host side).

    Each attachment (`body` part name, `shape`, `size` (as a free object's), `mass`,
    `offset` of its centre from the part's centre of mass in the part frame, `quat` wxyz
    of its axes in the part frame; `friction`, `restitution` are not used here) becomes
    part of its part's rigid body: the part's mass is the sum, its centre of mass the
    combined one, its inertia the combined inertia tensor about that centre (parallel-axis
    theorem) in the part's axes, and the load's shape is a collision geom of the part. The
    part axes stay the principal axes: the products of inertia of the combined tensor are
    dropped (zero when the loads are centred on the part's axes through its centre of
    mass, e.g. offsets along one part axis). Exact rigidity and no extra rows, unlike a
    separate body held by a weld joint (docs/design.md, "Attachments").

    The part frames of the returned model have their origins at the combined centres of
    mass; joint anchors (world rest positions) are unchanged, geoms and markers are moved
    with the origin. The root part (the pose's root position is its centre of mass) takes
    no attachments.

    Args:
        body: the body model.
        attachments: records with the fields above.

    Returns:
        (merged BodyModel, com_offset (nbody, 3): each part's own centre of mass in its
        merged frame; zero for parts without attachments).

    Raises:
        ValueError: "attachments[k].<field>: ..." for an unknown part, the root part, a
            bad shape, size, mass, offset or quat.
    """
    nb = body.nbody
    shift = np.zeros((nb, 3))
    if not attachments:
        return body, shift
    loads: dict = {}
    for k, a in enumerate(attachments):
        name = getattr(a, "body", None)
        try:
            i = body.part_index(name)
        except (ValueError, TypeError):
            raise ValueError(f"attachments[{k}].body: unknown part {name!r} of {body.name} "
                             f"(one of: {', '.join(body.part_names)})") from None
        if i == 0:
            raise ValueError(f"attachments[{k}].body: the root part {body.parts[0].name} "
                             "cannot carry an attachment (the pose's root position is its "
                             "centre of mass)")
        loads.setdefault(i, []).append(_attachment(k, a))
    parts = list(body.parts)
    for i, items in loads.items():
        p = parts[i]
        cp = np.asarray(p.com, float)
        total = p.mass + sum(it[6] for it in items)
        com = (p.mass * cp + sum(it[6] * (cp + it[3]) for it in items)) / total
        tensor = np.diag(np.asarray(p.inertia, float)) + p.mass * _steiner(cp - com)
        geoms = []
        d = cp - com  # the part's own centre of mass in the merged frame
        for g in p.geoms:
            geoms.append(dataclasses.replace(g, pos=tuple(float(v) for v in
                                                          np.asarray(g.pos, float) + d)))
        for gtype, gsize, inertia, off, rot, quat, m in items:
            tensor += rot @ np.diag(inertia) @ rot.T + m * _steiner(cp + off - com)
            geoms.append(Geom(gtype, tuple(float(v) for v in gsize),
                              tuple(float(v) for v in off + d), tuple(float(v) for v in quat)))
        parts[i] = dataclasses.replace(p, mass=float(total), com=tuple(float(v) for v in com),
                                       inertia=tuple(float(v) for v in np.diag(tensor)),
                                       geoms=tuple(geoms))
        shift[i] = d
    markers = tuple((i, tuple(float(v) for v in np.asarray(o, float) + shift[i]))
                    for i, o in body.markers)
    return dataclasses.replace(body, parts=tuple(parts), markers=markers), shift


def part_positions(info: HostInfo, xpos, xquat) -> np.ndarray:
    """Centres of mass of the parts of `info.base_body` (the body model without its
    attachments) from simulated body positions (..., nb, 3) and orientations (..., nb, 4)
    (host side, numpy): xpos + R com_offset. Equal to xpos without attachments."""
    xpos = np.asarray(xpos, float)
    off = info.com_offset
    if off is None or not np.any(off):
        return xpos
    rot = quat_to_mat_np(np.asarray(xquat, float))
    return xpos + np.einsum("...ij,...j->...i", rot, np.broadcast_to(off, xpos.shape))


SELF_MIN_GAP = 0.01  # m: capsule pairs closer than this in the rest pose are not checked


def _segment_distance_np(p1, q1, p2, q2):
    """Distance between segments [p1, q1] and [p2, q2] (numpy, by dense sampling of one
    segment and exact projection onto the other: build time only)."""
    s = np.linspace(0.0, 1.0, 201)[:, None]
    a = p1 + s * (q1 - p1)
    d = q2 - p2
    t = np.clip(((a - p2) @ d) / max(d @ d, 1e-12), 0.0, 1.0)[:, None]
    return float(np.min(np.linalg.norm(a - (p2 + t * d), axis=1)))


def _self_pairs(body, kin):
    """Capsule pairs of parts that are not parent and child, apart by at least
    SELF_MIN_GAP in the rest pose; their segment ends in the part frames and radii."""
    caps = []
    for i, p in enumerate(body.parts):
        for g in p.geoms:
            if g.type != CAPSULE:
                continue
            rot = np.asarray(quat_to_mat(jnp.asarray(g.quat, jnp.float32)), float)
            ax = rot[:, 2] * g.size[1]
            pos = np.asarray(g.pos, float)
            caps.append((i, np.stack([pos + ax, pos - ax]), float(g.size[0]),
                         np.asarray(p.com, float)))
    pairs, segs, rads = [], [], []
    for ia in range(len(caps)):
        for ib in range(ia + 1, len(caps)):
            a, sa, ra, ca = caps[ia]
            b, sb, rb, cb = caps[ib]
            if a == b or body.parts[a].parent == b or body.parts[b].parent == a:
                continue
            # rest pose: part frames are world-aligned, origins at the part CoMs
            gap = _segment_distance_np(ca + sa[0], ca + sa[1], cb + sb[0], cb + sb[1]) - ra - rb
            if gap < SELF_MIN_GAP:
                continue
            pairs.append((a, b))
            segs.append(np.stack([sa, sb]))
            rads.append((ra, rb))
    return tuple(pairs), segs, rads


def _colour_blocks(blocks, nbody):
    """Greedy colouring: blocks (list of (bx, by, rows, kind)) so no two in a colour share a
    dynamic body and all blocks of a colour are of one kind (`sim.solver` runs the blocks
    of a colour at once)."""
    colours = []
    for blk in blocks:
        bodies = {b for b in blk[:2] if b < nbody}
        for col in colours:
            if not (col["bodies"] & bodies) and col["kind"] == blk[3]:
                col["blocks"].append(blk)
                col["bodies"] |= bodies
                break
        else:
            colours.append({"bodies": set(bodies), "blocks": [blk], "kind": blk[3]})
    return colours


@dataclass
class _Bodies:
    """Host lists of the dynamic bodies (character parts, then free objects) and their
    geoms (render/IO convention)."""

    nchar: int = 0
    mass: list = dataclasses.field(default_factory=list)
    inertia: list = dataclasses.field(default_factory=list)
    name: list = dataclasses.field(default_factory=list)
    g_type: list = dataclasses.field(default_factory=list)
    g_size: list = dataclasses.field(default_factory=list)
    g_body: list = dataclasses.field(default_factory=list)
    g_pos: list = dataclasses.field(default_factory=list)
    g_quat: list = dataclasses.field(default_factory=list)

    @property
    def nbody(self) -> int:
        return len(self.mass)

    def add_geom(self, gtype, size, body, pos, quat):
        self.g_type.append(gtype)
        self.g_size.append(size)
        self.g_body.append(body)
        self.g_pos.append(pos)
        self.g_quat.append(quat)

    def geom_arrays(self) -> dict:
        """The geoms as arrays (`HostInfo.geoms`)."""
        return {"type": np.array(self.g_type, int),
                "size": np.array(self.g_size, float).reshape(-1, 3),
                "body": np.array(self.g_body, int),
                "pos": np.array(self.g_pos, float).reshape(-1, 3),
                "quat": np.array(self.g_quat, float).reshape(-1, 4)}


def _collect_bodies(body, objects) -> _Bodies:
    """Masses, principal inertias, names and geoms of the character parts, then of the
    free objects (validated: positive masses, inertias and sizes)."""
    out = _Bodies()
    if body is not None:
        for i, p in enumerate(body.parts):
            if p.mass <= 0 or min(p.inertia) <= 0:
                raise ValueError(f"{body.name}: part {p.name}: mass and inertia must be positive")
            out.mass.append(p.mass)
            out.inertia.append(p.inertia)
            out.name.append(p.name)
            for g in p.geoms:
                if min(g.size[:1]) <= 0:
                    raise ValueError(f"{body.name}: part {p.name}: geom size must be positive")
                out.add_geom(g.type, g.size, i, g.pos, g.quat)
    out.nchar = len(out.mass)
    for k, obj in enumerate(objects):
        shape, size, inertia = _object_geom(obj)
        if obj.mass <= 0:
            raise ValueError(f"objects[{k}].mass: must be positive")
        out.mass.append(obj.mass)
        out.inertia.append(inertia)
        out.name.append(f"object{k}")
        out.add_geom(shape, size, out.nchar + k, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    if out.nbody == 0:
        raise ValueError("a world needs at least one body (a body model or an object)")
    return out


@dataclass
class _Candidates:
    """Host lists of the contact candidates (thesis 3.4.1, docs/physics_collision.md)."""

    body: list = dataclasses.field(default_factory=list)
    local: list = dataclasses.field(default_factory=list)
    radius: list = dataclasses.field(default_factory=list)
    friction: list = dataclasses.field(default_factory=list)
    restitution: list = dataclasses.field(default_factory=list)
    groups: list = dataclasses.field(default_factory=list)  # `Topology.cp_groups`
    slide: list = dataclasses.field(default_factory=list)  # `Model.cp_slide`
    seg: list = dataclasses.field(default_factory=list)  # `Model.cp_seg`

    def slot_body(self) -> list:
        """Body of every contact slot (`Topology.slot_body`)."""
        return [self.body[g[0][0]] for g in self.groups for _ in range(g[1])]


def _geom_surfaces(bodies: _Bodies, objects, body_friction, body, attachments):
    """Friction and restitution of every geom's surface (two lists over the geoms): the
    character's geoms `body_friction` and 0, an attachment's geom (the last geoms of its
    part in the merged body model, `attach`) and a free object's geom their own values."""
    nchar = bodies.nchar
    fric, rest = [], []
    for b in bodies.g_body:
        o = objects[b - nchar] if b >= nchar else None
        fric.append(body_friction if o is None else getattr(o, "friction", 1.0))
        rest.append(0.0 if o is None else getattr(o, "restitution", 0.0))
    if attachments:
        first = np.cumsum([0] + [len(p.geoms) for p in body.parts])
        loads: dict = {}
        for a in attachments:
            loads.setdefault(body.part_index(a.body), []).append(a)
        for i, items in loads.items():
            g0 = first[i + 1] - len(items)
            for j, a in enumerate(items):
                fric[g0 + j] = float(getattr(a, "friction", 1.0))
                rest[g0 + j] = float(getattr(a, "restitution", 0.0))
    return fric, rest


def _contact_candidates(bodies: _Bodies, surfaces, box_contacts) -> _Candidates:
    """Candidate points of every geom with their friction and restitution (`surfaces`,
    `_geom_surfaces`); per geom the group of its candidates and how many of them get
    contact slots (a box: its `box_contacts` deepest corners; every other geom: all)."""
    if not 1 <= int(box_contacts) <= 8:
        raise ValueError(f"options.box_contacts must be in 1..8, got {box_contacts}")
    out = _Candidates()
    for gi, gtype in enumerate(bodies.g_type):
        pts, radii, segs = _geom_points(gtype, bodies.g_size[gi], bodies.g_pos[gi],
                                        bodies.g_quat[gi])
        b = bodies.g_body[gi]
        fr, re = surfaces[0][gi], surfaces[1][gi]
        keep = min(int(box_contacts), len(pts)) if gtype == BOX else len(pts)
        out.groups.append((tuple(range(len(out.body), len(out.body) + len(pts))), keep))
        for p, r, sg in zip(pts, radii, segs):
            if sg is not None:
                out.slide.append(len(out.body))
                out.seg.append(sg)
            out.body.append(b)
            out.local.append(p)
            out.radius.append(r)
            out.friction.append(fr)
            out.restitution.append(re)
    return out


@dataclass
class _ObjPairs:
    """Host lists of the object contacts (`Topology.obj_pairs`, `Model.obj_*`)."""

    pairs: list = dataclasses.field(default_factory=list)
    pos: list = dataclasses.field(default_factory=list)
    rot: list = dataclasses.field(default_factory=list)
    size: list = dataclasses.field(default_factory=list)
    friction: list = dataclasses.field(default_factory=list)
    restitution: list = dataclasses.field(default_factory=list)


def _object_pairs(bodies: _Bodies, surfaces, joints, box_contacts,
                  part_box_contacts) -> _ObjPairs:
    """Geom pairs of the object contacts: every free object's geom against every geom of
    the character (attachments included) and against every other object's geom, except
    bodies joined by an extra joint. Sphere/capsule pairs and sphere/capsule-box pairs get
    one contact slot, box-box pairs the deepest of their 24 candidates (the corners and
    facing edge points of each box against the other, `sim.rows.object_contacts`): `box_contacts`
    of them between two objects, `part_box_contacts` between an object and a part;
    friction is the smaller of the two surfaces' values, restitution the larger."""
    nchar, nbody = bodies.nchar, bodies.nbody
    jointed = {frozenset((js.child, js.parent)) for js in joints}
    fric, rest = surfaces
    geoms_of: dict = {}
    for gi, b in enumerate(bodies.g_body):
        geoms_of.setdefault(b, []).append(gi)
    out = _ObjPairs()

    def add(ga, gb):
        if bodies.g_type[ga] == BOX and bodies.g_type[gb] != BOX:
            ga, gb = gb, ga  # X is the sphere/capsule
        boxes = (bodies.g_type[ga] == BOX) + (bodies.g_type[gb] == BOX)
        keep = part_box_contacts if min(bodies.g_body[ga], bodies.g_body[gb]) < nchar \
            else box_contacts
        kind, slots = (("ss", 1), ("sb", 1), ("bb", int(keep)))[boxes]
        if kind == "sb" and bodies.g_type[ga] == SPHERE:
            kind = "pb"  # a sphere's centre against the box: no search along a segment
        bx, by = bodies.g_body[ga], bodies.g_body[gb]
        out.pairs.append((bx, by, kind, slots))
        out.pos.append([bodies.g_pos[ga], bodies.g_pos[gb]])
        out.rot.append([quat_to_mat_np(np.asarray(bodies.g_quat[g], float)) for g in (ga, gb)])
        out.size.append([bodies.g_size[ga], bodies.g_size[gb]])
        out.friction.append(min(fric[ga], fric[gb]))
        out.restitution.append(max(rest[ga], rest[gb]))

    for o in range(nchar, nbody):
        for go in geoms_of.get(o, []):
            for b in range(nchar):
                for gb in geoms_of.get(b, []):
                    add(go, gb)
    for o1 in range(nchar, nbody):
        for o2 in range(o1 + 1, nbody):
            if frozenset((o1, o2)) in jointed:
                continue
            for g1 in geoms_of.get(o1, []):
                for g2 in geoms_of.get(o2, []):
                    add(g1, g2)
    return out


@dataclass
class _Joints:
    """Host lists of the joints (`Topology.jnt_*`, `Model.jnt_*`, `Model.dof_limits`)."""

    parent: list = dataclasses.field(default_factory=list)
    child: list = dataclasses.field(default_factory=list)
    type: list = dataclasses.field(default_factory=list)
    order: list = dataclasses.field(default_factory=list)
    dof_start: list = dataclasses.field(default_factory=list)
    ndof: list = dataclasses.field(default_factory=list)
    anchor_p: list = dataclasses.field(default_factory=list)
    anchor_c: list = dataclasses.field(default_factory=list)
    axis_p: list = dataclasses.field(default_factory=list)
    axis_c: list = dataclasses.field(default_factory=list)
    limits: list = dataclasses.field(default_factory=list)
    nang: int = 0

    def add(self, parent, child, jtype, order, ndof, anchor_p, anchor_c, axis_p, axis_c):
        self.parent.append(parent)
        self.child.append(child)
        self.type.append(jtype)
        self.order.append(order)
        self.dof_start.append(self.nang)
        self.ndof.append(ndof)
        self.nang += ndof
        self.anchor_p.append(anchor_p)
        self.anchor_c.append(anchor_c)
        self.axis_p.append(axis_p)
        self.axis_c.append(axis_c)


def _character_joints(body, kin, nchar) -> _Joints:
    """One joint per non-root character part, with limit and motor rows on its angular
    DOFs; saddle axes (thesis eqs. 3.117-3.118) and hinge axes (eqs. 3.121-3.127) are the
    first Euler axes of the joint's order (part frames are world-aligned at rest)."""
    out = _Joints()
    if body is None:
        return out
    e = np.eye(3)
    for i in range(1, nchar):
        p = body.parts[i]
        if p.joint == "saddle":
            ax_p, ax_c = e["xyz".index(p.order[0])], e["xyz".index(p.order[1])]
        elif p.joint == "hinge":
            ax_p = ax_c = e["xyz".index(p.order[0])]
        else:
            ax_p, ax_c = np.zeros(3), np.zeros(3)
        out.add(p.parent, i, p.joint, p.order, JOINT_DOFS[p.joint], kin.anchor_parent[i],
                kin.anchor_child[i], ax_p, ax_c)
        out.limits += list(p.limits)
    return out


def _add_extra_joints(out: _Joints, joints, objects, nchar, nbody):
    """Append the articulation-only `JointSpec`s (no limit or motor rows): anchors and
    axes from world to the body frames of the objects' initial poses."""
    for k, js in enumerate(joints):
        if js.type not in JOINT_ROWS:
            raise ValueError(f"joints[{k}].type: unknown joint type {js.type!r}")
        if not (0 <= js.child < nbody) or not (-1 <= js.parent < nbody):
            raise ValueError(f"joints[{k}]: body index out of range")
        frames = []
        for b in (js.child, js.parent):
            if b < 0:
                frames.append((np.zeros(3), np.eye(3)))
            elif b < nchar:
                raise ValueError(f"joints[{k}]: extra joints connect free objects only")
            else:
                o = objects[b - nchar]
                qq = np.asarray(o.quat, float)
                rot = np.asarray(quat_to_mat(jnp.asarray(qq / np.linalg.norm(qq))), float)
                frames.append((np.asarray(o.pos, float), rot))
        (xc, rc), (xp, rp) = frames
        anchor = np.asarray(js.anchor, float)
        a1 = np.asarray(js.axis, float) / np.linalg.norm(js.axis)
        a2 = np.asarray(js.axis2, float) / np.linalg.norm(js.axis2)
        out.add(nbody if js.parent < 0 else js.parent, js.child, js.type, "", 0,
                rp.T @ (anchor - xp), rc.T @ (anchor - xc), rp.T @ a1,
                rc.T @ (a1 if js.type == "hinge" else a2))


def _environment(environment):
    """Half-spaces (normal, offset, friction, restitution) and static boxes of the
    environment; None: the ground plane z = 0."""
    planes, boxes = [], []
    if environment is None:
        planes.append(((0.0, 0.0, 1.0), 0.0, 1.0, 0.0))
        return planes, boxes
    gnd = environment.ground
    if gnd is not None:
        n = np.asarray(gnd.normal, float)
        planes.append((tuple(n / np.linalg.norm(n)), float(gnd.offset), float(gnd.friction),
                       float(gnd.restitution)))
    boxes.extend(environment.boxes)
    return planes, boxes


def _row_layout(jnt: _Joints, slot_body, pairs, world, root_motor=False, obj_pairs=()):
    """The flat row order and the blocks of rows that act on the same two bodies.

    Flat order: the articulation rows of every joint, then one limit row per angular DOF,
    one motor row per angular DOF, three rows per contact slot (normal, two friction rows
    bounded by it: thesis 3.4.4), three per self-collision pair, three per object contact
    slot (`Topology.obj_pairs`, pair by pair), then (`root_motor`) three root-orientation
    rows (thesis eq. 5.7) between body 0 and the world. Returns (nrows, friction_of (flat
    index of the normal row bounding each friction row, or -1), warm (1 where warm
    starting applies: not friction rows), blocks (bx, by, rows, kind)).

    An object pair is a block of its own (two dynamic bodies, like a self-collision pair,
    and coloured with them); its blocks enter the colouring longest first, so that the
    box-box pairs (several slots) share colours and the one-slot pairs fill others.
    """
    friction_of, warm = [], []

    def joint_row_ranges(counts):
        """Append `counts[j]` rows for joint j; their flat index ranges."""
        out = []
        for n in counts:
            r = len(friction_of)
            out.append(list(range(r, r + n)))
            friction_of.extend([-1] * n)
            warm.extend([1] * n)
        return out

    def contact_rows():
        """Append one contact's normal and friction rows; their flat indices."""
        r = len(friction_of)
        friction_of.extend([-1, r, r])
        warm.extend([1, 0, 0])
        return [r, r + 1, r + 2]

    jrows = joint_row_ranges([JOINT_ROWS[t] for t in jnt.type])
    lim_rows = joint_row_ranges(jnt.ndof)
    mot_rows = joint_row_ranges(jnt.ndof)
    # Gauss-Seidel order inside a joint block: motors, joint rows, then the limits (the rows
    # solved last in a sweep hold best)
    blocks = [(c, p, mot_rows[j] + jrows[j] + lim_rows[j], "joint")
              for j, (c, p) in enumerate(zip(jnt.child, jnt.parent))]
    per_body = {}
    for b in slot_body:
        per_body.setdefault(b, []).extend(contact_rows())
    blocks += [(b, world, rows, "contact") for b, rows in sorted(per_body.items())]
    blocks += [(a, b, contact_rows(), "self") for a, b in pairs]  # two dynamic bodies
    obj_blocks = [(bx, by, [r for _ in range(slots) for r in contact_rows()], "self")
                  for bx, by, _, slots in obj_pairs]
    blocks += sorted(obj_blocks, key=lambda b: -len(b[2]))  # stable: pair order within
    if root_motor:
        blocks.append((0, world, joint_row_ranges([3])[0], "joint"))
    return len(friction_of), friction_of, warm, blocks


def _colour_layout(blocks, nbody, nrows, friction_of) -> tuple:
    """`Topology.colours`: per colour the blocks' bodies, their rows padded to the
    colour's longest block (padding index nrows), and the position inside its block of
    the normal row bounding each friction row (-1 elsewhere)."""
    # contacts first, joints last: the rows solved last in a sweep hold best, and a broken
    # joint or limit is worse than a contact that is a little soft
    order = {"contact": 0, "self": 1, "joint": 2}
    colours = []
    for col in sorted(_colour_blocks(blocks, nbody), key=lambda c: order[c["kind"]]):
        blks = col["blocks"]
        m = max(len(b[2]) for b in blks)
        idx, floc = [], []
        for b in blks:
            rows = list(b[2]) + [nrows] * (m - len(b[2]))
            idx.append(tuple(rows))
            pos = {rr: k for k, rr in enumerate(b[2])}
            floc.append(tuple(pos[friction_of[rr]] if rr < nrows and friction_of[rr] >= 0
                              else -1 for rr in rows))
        colours.append((tuple(b[0] for b in blks), tuple(b[1] for b in blks), tuple(idx),
                        tuple(floc)))
    return tuple(colours)


def _array(x, dtype, shape=None):
    a = jnp.asarray(np.asarray(x, float), dtype)
    return a.reshape(shape) if shape is not None else a


def _push_onehot(body, pushes, nbody):
    """(npush, nbody): the body each push acts on (a part name, or a body index without a
    body model)."""
    onehot = np.zeros((len(pushes), nbody))
    for k, pu in enumerate(pushes):
        bi = body.part_index(pu.body) if body is not None else int(pu.body)
        onehot[k, bi] = 1.0
    return onehot


def _environment_arrays(planes, boxes, dtype) -> dict:
    """`Model` fields of the half-spaces and static boxes."""
    box_rot = [np.asarray(rpy_to_mat(jnp.asarray(b.rpy, dtype)), float) for b in boxes]
    npl, nbx = len(planes), len(boxes)
    return dict(
        plane_normal=_array([p[0] for p in planes], dtype, (npl, 3)),
        plane_offset=_array([p[1] for p in planes], dtype),
        plane_friction=_array([p[2] for p in planes], dtype),
        plane_restitution=_array([p[3] for p in planes], dtype),
        box_center=_array([b.center for b in boxes], dtype, (nbx, 3)),
        box_rot=_array(box_rot, dtype, (nbx, 3, 3)),
        box_half=_array([0.5 * np.asarray(b.size, float) for b in boxes], dtype, (nbx, 3)),
        box_friction=_array([getattr(b, "friction", 1.0) for b in boxes], dtype),
        box_restitution=_array([getattr(b, "restitution", 0.0) for b in boxes], dtype))


def _option_arrays(options: SolverOptions, dtype) -> dict:
    """`Model` fields of the traced solver settings."""
    names = ("joint_erp", "joint_cfm", "limit_erp", "contact_erp", "contact_cfm",
             "contact_skip", "omega",
             "momentum", "warm_factor", "limit_projection")
    return {k: _array(getattr(options, k), dtype) for k in names}


def build_model(
    body: BodyModel | None,
    environment=None,
    objects=(),
    pushes=(),
    dt: float = 1.0 / 120.0,
    gravity=(0.0, 0.0, -9.81),
    options: SolverOptions = SolverOptions(),
    dtype=jnp.float32,
    body_friction: float = 1.0,
    joints=(),
    attachments=(),
) -> tuple[Model, HostInfo]:
    """Build the static topology and traced parameters of a world.

    Args:
        body: a (scaled) body model, or None for objects only.
        environment: an object with `ground` (normal, offset, friction, restitution, or
            None) and `boxes` (center, size (full extents), rpy, friction, restitution);
            None means the default ground plane z = 0.
        objects: free rigid bodies (shape, size, mass, friction, restitution, ...).
        pushes: objects with body (part name), force (3), start, duration, point (3).
        dt: step (s), > 0.
        gravity: (3,) world gravity (m/s^2).
        options: solver settings (static and traced, see `SolverOptions`).
        dtype: floating-point type of the traced arrays.
        body_friction: friction coefficient of the character's geoms.
        joints: extra `JointSpec`s between free objects or an object and the world.
        attachments: rigid loads fixed to parts (`body` part name, `shape`, `size`,
            `mass`, `offset`, `quat`, `friction`, `restitution`), merged into their parts
            (`attach`); they collide like the part's own geoms.

    Returns:
        (Model, HostInfo).
    """
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"dt must be positive and finite, got {dt}")
    base_body = body
    attachments = tuple(attachments)
    if attachments and body is None:
        raise ValueError("attachments need a body model")
    if body is not None:
        body, com_offset = attach(body, attachments)
    kin = Kinematics(body) if body is not None else None
    bodies = _collect_bodies(body, objects)
    if body is None:
        com_offset = np.zeros((0, 3))
    com_offset = np.concatenate([com_offset, np.zeros((bodies.nbody - bodies.nchar, 3))])
    nbody = bodies.nbody
    surfaces = _geom_surfaces(bodies, objects, body_friction, body, attachments)
    cand = _contact_candidates(bodies, surfaces, options.box_contacts)
    jnt = _character_joints(body, kin, bodies.nchar)
    _add_extra_joints(jnt, joints, objects, bodies.nchar, nbody)
    planes, boxes = _environment(environment)
    pairs, pair_seg, pair_rad = (_self_pairs(body, kin) if options.self_collision
                                 and body is not None else ((), [], []))
    if options.root_motor and bodies.nchar == 0:
        raise ValueError("root_motor needs a body model (the root part is body 0)")
    if not 1 <= int(options.object_box_contacts) <= 8:
        raise ValueError("options.object_box_contacts must be in 1..8, got "
                         f"{options.object_box_contacts}")
    obj = (_object_pairs(bodies, surfaces, joints, options.box_contacts,
                         options.object_box_contacts)
           if options.object_contacts else _ObjPairs())
    nrows, friction_of, warm, blocks = _row_layout(jnt, cand.slot_body(), pairs, nbody,
                                                   bool(options.root_motor), obj.pairs)
    topo = Topology(
        nbody=nbody, nchar=bodies.nchar, jnt_parent=tuple(jnt.parent),
        jnt_child=tuple(jnt.child), jnt_type=tuple(jnt.type), jnt_order=tuple(jnt.order),
        jnt_dof_start=tuple(jnt.dof_start), jnt_ndof=tuple(jnt.ndof), nang=jnt.nang,
        cp_body=tuple(cand.body), cp_groups=tuple(cand.groups), self_pairs=tuple(pairs),
        nplane=len(planes), nrows=nrows, row_friction_of=tuple(friction_of),
        row_warm=tuple(warm), colours=_colour_layout(blocks, nbody, nrows, friction_of),
        nsweeps=int(options.nsweeps), warmstart=bool(options.warmstart),
        gyroscopic=bool(options.gyroscopic), split_impulse=bool(options.split_impulse),
        project_limits=bool(options.limit_projection > 0),
        sweep_unroll=int(options.sweep_unroll), warmstart_grad=bool(options.warmstart_grad),
        root_motor=bool(options.root_motor), obj_pairs=tuple(obj.pairs),
        native=bool(options.native))
    nj, npair, npush, ncand = len(jnt.child), len(pairs), len(pushes), len(cand.body)
    nop = len(obj.pairs)
    onehot = _push_onehot(body, pushes, nbody)
    arr = functools.partial(_array, dtype=dtype)
    model = Model(
        topo=topo,
        body_mass=arr(bodies.mass), body_inertia=arr(bodies.inertia, shape=(nbody, 3)),
        gravity=arr(gravity), dt=arr(dt),
        jnt_anchor_p=arr(jnt.anchor_p, shape=(nj, 3)),
        jnt_anchor_c=arr(jnt.anchor_c, shape=(nj, 3)),
        jnt_axis_p=arr(jnt.axis_p, shape=(nj, 3)), jnt_axis_c=arr(jnt.axis_c, shape=(nj, 3)),
        dof_limits=arr(jnt.limits, shape=(jnt.nang, 2)),
        self_seg=arr(pair_seg, shape=(npair, 2, 2, 3)),
        self_radius=arr(pair_rad, shape=(npair, 2)),
        self_friction=arr([body_friction] * npair),
        cp_local=arr(cand.local, shape=(ncand, 3)), cp_radius=arr(cand.radius),
        cp_friction=arr(cand.friction), cp_restitution=arr(cand.restitution),
        cp_slide=tuple(cand.slide), cp_seg=arr(cand.seg, shape=(len(cand.slide), 2, 3)),
        **_environment_arrays(planes, boxes, dtype),
        push_onehot=arr(onehot, shape=(npush, nbody)),
        push_force=arr([p.force for p in pushes], shape=(npush, 3)),
        # a push point is given from the part's own centre of mass (moved by attachments)
        push_point=arr(np.reshape([getattr(p, "point", (0.0, 0.0, 0.0)) for p in pushes],
                                  (npush, 3)) + onehot @ com_offset, shape=(npush, 3)),
        push_start=arr([p.start for p in pushes]),
        push_duration=arr([p.duration for p in pushes]),
        **_option_arrays(options, dtype),
        obj_geom_pos=arr(obj.pos, shape=(nop, 2, 3)),
        obj_geom_rot=arr(obj.rot, shape=(nop, 2, 3, 3)),
        obj_geom_size=arr(obj.size, shape=(nop, 2, 3)),
        obj_friction=arr(obj.friction), obj_restitution=arr(obj.restitution),
    )
    info = HostInfo(body, kin, tuple(bodies.name), bodies.geom_arrays(), tuple(objects),
                    attachments, base_body, com_offset)
    return model, info


def initial_state(model: Model, info: HostInfo, q=None, qdot=None) -> State:
    """State from a character pose (q, qdot; default: standing at rest) and the objects'
    own initial poses/velocities."""
    t = model.topo
    dtype = model.dt.dtype
    xs, qs, vs, ws = [], [], [], []
    if info.kin is not None:
        kin = info.kin
        if q is None:
            q = stand_on_ground(model, info)
        q = jnp.asarray(q, dtype)
        if q.shape != (kin.ndof,):
            raise ValueError(f"initial q: expected {kin.ndof} values, got {q.shape}")
        qdot = jnp.zeros_like(q) if qdot is None else jnp.asarray(qdot, dtype)
        x, quat = kin.forward(q)
        lin, ang = kin.forward_velocity(q, qdot)
        xs.append(x)
        qs.append(quat)
        vs.append(lin)
        ws.append(ang)
    for o in info.objects:
        xs.append(jnp.asarray([o.pos], dtype))
        qq = np.asarray(o.quat, float)
        qs.append(jnp.asarray([qq / np.linalg.norm(qq)], dtype))
        vs.append(jnp.asarray([o.vel], dtype))
        ws.append(jnp.asarray([o.angvel], dtype))
    state = State(jnp.concatenate(xs), jnp.concatenate(qs), jnp.concatenate(vs),
                  jnp.concatenate(ws), jnp.zeros((), dtype), jnp.zeros(t.nrows, dtype))
    for name in ("xpos", "xquat", "vel", "angvel"):
        if not bool(jnp.all(jnp.isfinite(getattr(state, name)))):
            raise ValueError(f"initial state: {name} is not finite")
    return state


def stand_on_ground(model: Model, info: HostInfo, q=None):
    """The pose q (default: the rest pose) lifted so its lowest point touches the ground
    plane (or z = 0 without a ground)."""
    kin = info.kin
    dtype = model.dt.dtype
    q = kin.stand_pose(dtype) if q is None else jnp.asarray(q, dtype)
    x, quat = kin.forward(q)
    mats = quat_to_mat(quat)
    cp_body = np.array(model.topo.cp_body)
    char = cp_body < model.topo.nchar
    pts = x[cp_body[char]] + jnp.einsum("nij,nj->ni", mats[cp_body[char]],
                                        model.cp_local[char])
    low = pts[:, 2] - model.cp_radius[char]
    if model.topo.nplane:
        n = model.plane_normal[0]
        d = pts @ n - model.cp_radius[char] - model.plane_offset[0]
        lift = -jnp.min(d) / jnp.maximum(n[2], 1e-3)
    else:
        lift = -jnp.min(low)
    return q.at[2].add(lift)


def joint_angles(model: Model, state: State):
    """Current angular DOF values (nang,) from body orientations (inverse kinematics of the
    joint rotations), computed in the same way the limit and motor rows measure them
    (`math.rotations.mat_to_euler` of R_parent^T R_child, all joints at once:
    `sim.angles`)."""
    t = model.topo
    if not t.nang:
        return jnp.zeros((0,), state.xpos.dtype)
    return euler_angles(t, relative_rotations(t, quat_to_mat(state.xquat)))


def dof_axes(model: Model, state: State, angles):
    """World dual axes (nang, 3) of the angular DOFs (see body.kinematics), all joints at
    once (`sim.angles.dof_axes_world`)."""
    t = model.topo
    if not t.nang:
        return jnp.zeros((0, 3), state.xpos.dtype)
    return dof_axes_world(t, quat_to_mat(state.xquat), angles)


def replace(obj, **kw):
    """dataclasses.replace for equinox modules."""
    return dataclasses.replace(obj, **kw) if dataclasses.is_dataclass(obj) else eqx.tree_at(
        lambda o: [getattr(o, k) for k in kw], obj, list(kw.values()))
