"""Scene files: parsing and validation of the YAML format of docs/formats.md.

A scene describes one simulation run: the body model and its scale, the static
environment (ground plane, static boxes), free rigid objects, the initial pose,
the controller, external pushes and attachments (rigid objects fixed to a body
part). Everything here is plain Python/numpy so that a bad file is reported
before any JAX compilation starts.

Every key has a default (see ``DEFAULTS`` and the docstrings of the record
types); unknown keys are an error. All errors are ``ValueError`` with a message
``"<file>: <field path>: <problem>"``, e.g.
``"scene.yaml: environment.boxes[1].size: must be 3 positive numbers"``.

Conventions (docs/formats.md): world z up, metres, seconds, kilograms; quaternions are
(w, x, y, z); ``rpy`` angles are radians applied roll, pitch, yaw about the
fixed x, y, z axes, i.e. ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

The ground is the plane ``{x : dot(normal, x) = offset}`` with ``normal``
normalised, so ``offset`` is the signed height of the plane along its normal.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import yaml

from physcap_jax.body.models import BODY_MODELS as _BODIES
from physcap_jax.math.rotations import mat_to_quat_np, rpy_to_mat_np

__all__ = [
    "BODY_MODELS",
    "MAX_ABS",
    "MAX_DURATION_S",
    "PART_ALIASES",
    "PART_NAMES",
    "Attachment",
    "ControllerSpec",
    "Environment",
    "FreeObject",
    "Ground",
    "InitialSpec",
    "Push",
    "Scene",
    "StaticBox",
    "WARN_DURATION_S",
    "attachments_from_list",
    "check_duration",
    "duration_warning",
    "environment_from_dict",
    "load_environment",
    "load_scene",
    "parse_scene",
    "resolve_part",
]

# Part names and their order (part of the external contract: motion.npz body_pos/body_quat/
# contact) and part aliases (the thesis pushes "the torso"; on vondrak18 that is the
# thorax) are the body models' own.
PART_NAMES: dict[str, tuple[str, ...]] = {n: b.part_names for n, b in _BODIES.items()}
PART_ALIASES: dict[str, dict[str, str]] = {n: dict(b.aliases) for n, b in _BODIES.items()}

# "none" simulates free objects only.
BODY_MODELS: tuple[str, ...] = (*_BODIES, "none")

SHAPE_SIZE_LEN: dict[str, int] = {"box": 3, "sphere": 1, "capsule": 2}

# Sizes used when a free object gives a shape but no size.
_DEFAULT_OBJECT_SIZE: dict[str, tuple[float, ...]] = {
    "box": (0.2, 0.2, 0.2),
    "sphere": (0.1,),
    "capsule": (0.05, 0.2),
}

# Long runs: a duration above MAX_DURATION_S is refused (before anything is built; the
# `max_duration` argument, `physcap simulate --max-duration`, raises the limit), one above
# WARN_DURATION_S gets a warning. An hour of simulated time is 432 000 steps at the default
# dt; the simulator's throughput (docs/performance.md) makes that hours of wall time.
MAX_DURATION_S = 3600.0
WARN_DURATION_S = 600.0
# Every number of a scene file is within +-MAX_ABS: larger finite values (1e308) overflow in
# the model's inertias and normalisations before the simulation starts.
MAX_ABS = 1e9

DEFAULTS: dict[str, Any] = {
    "body": "vondrak18",
    "height": 1.75,
    "mass": 75.0,
    "dt": 1.0 / 120.0,
    "duration": 5.0,
    "seed": 0,
}


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Ground:
    """Infinite ground plane ``dot(normal, x) = offset``.

    Attributes:
        normal: Unit normal pointing out of the ground (into free space).
        offset: Signed distance of the plane from the origin along ``normal`` (m).
        friction: Coulomb friction coefficient (>= 0).
        restitution: Coefficient of restitution in [0, 1].
    """

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0
    friction: float = 1.0
    restitution: float = 0.0


@dataclass(frozen=True)
class StaticBox:
    """Static (immovable) box, e.g. a stair step or a platform.

    Attributes:
        center: Box centre in world coordinates (m).
        size: Full extents along the box's local x, y, z (m).
        rpy: Roll, pitch, yaw (rad) about the fixed world x, y, z axes.
        friction: Coulomb friction coefficient (>= 0).
        restitution: Coefficient of restitution in [0, 1].
    """

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    friction: float = 1.0
    restitution: float = 0.0

    def rotation(self) -> np.ndarray:
        """Returns the (3, 3) local-to-world rotation matrix of the box."""
        return rpy_to_mat_np(self.rpy)


@dataclass(frozen=True)
class Environment:
    """Static world: an optional ground plane and static boxes."""

    ground: Ground | None = field(default_factory=Ground)
    boxes: tuple[StaticBox, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Returns a plain dict in the scene-file format (round-trips through
        :func:`environment_from_dict`), e.g. for embedding in controller.json."""
        return {
            "ground": None if self.ground is None else _plain(asdict(self.ground)),
            "boxes": [_plain(asdict(b)) for b in self.boxes],
        }


@dataclass(frozen=True)
class FreeObject:
    """Free rigid body besides the character.

    Attributes:
        shape: "box", "sphere" or "capsule".
        size: box: full extents (3,); sphere: (radius,); capsule: (radius,
            length of the segment between the cap centres), axis along local z.
        mass: Mass in kg (> 0).
        pos: Initial centre-of-mass position (m).
        quat: Initial orientation (w, x, y, z), normalised.
        vel: Initial linear velocity (m/s).
        angvel: Initial angular velocity (rad/s, world frame).
        friction: Coulomb friction coefficient (>= 0).
        restitution: Coefficient of restitution in [0, 1].
    """

    shape: str
    size: tuple[float, ...]
    mass: float = 1.0
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angvel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    friction: float = 1.0
    restitution: float = 0.0


@dataclass(frozen=True)
class Push:
    """Constant external force applied to one body part for a time interval.

    Attributes:
        body: Canonical part name of the scene's body model (aliases such as
            vondrak18's ``torso`` are already resolved to ``thorax``).
        force: Force in world coordinates (N).
        start: Start time (s, >= 0).
        duration: Duration (s, >= 0); the force acts on ``[start, start + duration)``.
        point: Point of application, offset from the part's centre of mass in
            the part's local frame (m).
    """

    body: str
    force: tuple[float, float, float]
    start: float
    duration: float
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Attachment:
    """Rigid object fixed to a body part (a carried load, skis under the feet).

    It moves rigidly with the part: the simulator merges it into the part (its mass
    counts in the part's mass, centre of mass and inertia, and its shape collides like the
    part's own geoms; docs/design.md, "Attachments").

    Attributes:
        body: Canonical part name of the scene's body model (aliases resolved); not the
            root part (the pelvis), whose centre of mass is the pose's root position.
        shape: "box", "sphere" or "capsule".
        size: As :class:`FreeObject` (box: full extents; sphere: (radius,); capsule:
            (radius, segment length), axis along the attachment's local z).
        mass: Mass in kg (> 0).
        offset: Centre of the attachment from the part's centre of mass, in the part's
            frame (m).
        quat: Orientation of the attachment's axes in the part's frame (w, x, y, z),
            normalised; the file gives ``quat`` or ``rpy`` (radians, roll-pitch-yaw about
            the part's x, y, z axes), default the part's axes.
        friction: Coulomb friction coefficient of its surface (>= 0).
        restitution: Coefficient of restitution of its surface in [0, 1].
    """

    body: str
    shape: str
    size: tuple[float, ...]
    mass: float = 1.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    friction: float = 1.0
    restitution: float = 0.0


@dataclass(frozen=True)
class ControllerSpec:
    """Which controller drives the character.

    Attributes:
        type: "passive" (no motors), "hold" (motors keep the initial joint
            angles) or "file" (a controller.json).
        alpha: Stabilisation alpha in (0, 1].
        softness: Constraint softness (>= 0).
        gamma: Balance/feedback gain (>= 0).
        file: Path of controller.json for type "file" (resolved against the
            scene file's directory), else None.
        passive_after: Time (s, >= 0) from which the motors are switched off and
            the character moves passively (a ragdoll), or None (default) to keep
            the controller on for the whole run. A step that starts at time
            ``t >= passive_after`` is unactuated.
    """

    type: str = "hold"
    alpha: float = 0.1
    softness: float = 1e-4
    gamma: float = 120.0
    file: str | None = None
    passive_after: float | None = None


@dataclass(frozen=True)
class InitialSpec:
    """Initial state of the character; exactly one of ``pose``, ``q``,
    ``joints_file`` is set.

    Attributes:
        pose: "stand" or None.
        q: Explicit pose vector (its length is checked by the body model).
        joints_file: init.json-style file with 15 joints (resolved against the
            scene file's directory).
        velocity: Only "zero" for now.
    """

    pose: str | None = "stand"
    q: tuple[float, ...] | None = None
    joints_file: str | None = None
    velocity: str = "zero"


@dataclass(frozen=True)
class Scene:
    """A validated scene file."""

    body: str = DEFAULTS["body"]
    height: float = DEFAULTS["height"]
    mass: float = DEFAULTS["mass"]
    dt: float = DEFAULTS["dt"]
    duration: float = DEFAULTS["duration"]
    seed: int = DEFAULTS["seed"]
    environment: Environment = field(default_factory=Environment)
    objects: tuple[FreeObject, ...] = ()
    initial: InitialSpec = field(default_factory=InitialSpec)
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    pushes: tuple[Push, ...] = ()
    attachments: tuple[Attachment, ...] = ()
    source: str = "<scene>"

    @property
    def n_steps(self) -> int:
        """Number of simulation steps covering ``duration`` (at least 1).

        A duration within 1 % of a step of a whole number of steps gets that number, so a
        rounded dt such as 0.0083333 s (the format's example) gives 600 steps for 5 s, not
        601."""
        n = self.duration / self.dt
        if abs(n - round(n)) < 0.01:
            return max(1, int(round(n)))
        return max(1, int(math.ceil(n)))

    def to_dict(self) -> dict[str, Any]:
        """Returns a plain dict in the scene-file format (without ``source``)."""
        init: dict[str, Any] = {"velocity": self.initial.velocity}
        if self.initial.q is not None:
            init["pose"] = {"q": list(self.initial.q)}
        elif self.initial.joints_file is not None:
            init["pose"] = {"joints_file": self.initial.joints_file}
        else:
            init["pose"] = self.initial.pose
        ctrl = _plain(asdict(self.controller))
        for k in ("file", "passive_after"):
            if ctrl[k] is None:
                del ctrl[k]
        return {
            "body": self.body,
            "height": self.height,
            "mass": self.mass,
            "dt": self.dt,
            "duration": self.duration,
            "seed": self.seed,
            "environment": self.environment.to_dict(),
            "objects": [_plain(asdict(o)) for o in self.objects],
            "initial": init,
            "controller": ctrl,
            "pushes": [_plain(asdict(p)) for p in self.pushes],
            "attachments": [_plain(asdict(a)) for a in self.attachments],
        }


# --------------------------------------------------------------------------- helpers


def _steps(duration: float, dt: float) -> str:
    n = duration / dt
    return f"{n:.3g} steps of {dt:.4g} s" if n >= 1e6 else f"{int(math.ceil(n - 1e-6))} steps"


def check_duration(duration: float, source: str, max_duration: float | None = None,
                   dt: float = DEFAULTS["dt"]) -> None:
    """Refuses a duration above the limit (``max_duration``, default
    :data:`MAX_DURATION_S`).

    Raises:
        ValueError: ``"<source>: duration: <d> s is above the limit of <lim> s ...; pass
            --max-duration <d> to run it anyway"``, or a bad ``max_duration``.
    """
    lim = MAX_DURATION_S if max_duration is None else max_duration
    if isinstance(lim, bool) or not isinstance(lim, (int, float)) or not (
            math.isfinite(lim) and lim > 0):
        raise ValueError(f"--max-duration: must be a finite number > 0, got {lim!r}")
    if duration > lim:
        raise ValueError(
            f"{source}: duration: {duration:g} s is above the limit of {lim:g} s of simulated "
            f"time ({_steps(duration, dt)}; time and disk grow with it); pass --max-duration "
            f"{duration:g} to run it anyway")


def duration_warning(duration: float, source: str, dt: float = DEFAULTS["dt"]) -> str | None:
    """A one-line warning for a duration above :data:`WARN_DURATION_S`, else None."""
    if duration <= WARN_DURATION_S:
        return None
    return (f"{source}: duration: {duration:g} s is long ({_steps(duration, dt)}, more than "
            f"{WARN_DURATION_S:g} s): expect a long run; its frames are streamed to disk")


def resolve_part(body_model: str, name: str) -> int:
    """Index of a part name (or alias) in the part order of a body model (docs/formats.md).

    Raises:
        ValueError: If the body model or part name is unknown.
    """
    if body_model not in PART_NAMES:
        raise ValueError(f"unknown body model {body_model!r}")
    name = PART_ALIASES.get(body_model, {}).get(name, name)
    try:
        return PART_NAMES[body_model].index(name)
    except ValueError:
        raise ValueError(
            f"unknown part {name!r} of {body_model} "
            f"(one of: {', '.join(PART_NAMES[body_model])})"
        ) from None


def _plain(d: dict[str, Any]) -> dict[str, Any]:
    # asdict keeps tuples; YAML/JSON writers want lists.
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


class _Ctx:
    """Error context: the source name and a dotted field path."""

    __slots__ = ("source", "path")

    def __init__(self, source: str, path: str = ""):
        self.source = source
        self.path = path

    def key(self, k: str) -> _Ctx:
        return _Ctx(self.source, f"{self.path}.{k}" if self.path else k)

    def index(self, i: int) -> _Ctx:
        return _Ctx(self.source, f"{self.path}[{i}]")

    def error(self, msg: str) -> ValueError:
        where = f"{self.source}: {self.path}" if self.path else self.source
        return ValueError(f"{where}: {msg}")


def _mapping(value: Any, ctx: _Ctx, allowed: tuple[str, ...]) -> Mapping[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ctx.error(f"must be a mapping, got {_describe(value)}")
    for k in value:
        if not isinstance(k, str):
            raise ctx.error(f"keys must be strings, got {k!r}")
        if k not in allowed:
            raise ctx.key(k).error(f"unknown key (allowed: {', '.join(allowed)})")
    return value


def _describe(value: Any) -> str:
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"


def _to_float(value: Any) -> tuple[float, str | None]:
    """Returns (number, None) or (nan, problem) for a scalar from YAML."""
    # bool is an int subclass and YAML turns yes/no/on/off into bools: reject.
    if isinstance(value, bool):
        return math.nan, f"must be a number, got {_describe(value)}"
    if isinstance(value, (int, float, np.integer, np.floating)):
        x = float(value)
    elif isinstance(value, str):
        # PyYAML (YAML 1.1) reads "1e-4" (no dot) as a string; accept it.
        try:
            x = float(value)
        except ValueError:
            return math.nan, f"must be a number, got {_describe(value)}"
    else:
        return math.nan, f"must be a number, got {_describe(value)}"
    if not math.isfinite(x):
        return x, f"must be finite, got {value!r}"
    if abs(x) > MAX_ABS:
        return x, f"must be within +-{MAX_ABS:g} (metres, kilograms, seconds, newtons), got {x:g}"
    return x, None


def _number(value: Any, ctx: _Ctx) -> float:
    x, problem = _to_float(value)
    if problem:
        raise ctx.error(problem)
    return x


def _vector(value: Any, ctx: _Ctx, n: int | None, what: str = "numbers") -> tuple[float, ...]:
    count = f"{n} " if n is not None else ""
    if n == 1:
        what = what.rstrip("s")  # "1 positive number"
    if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
        raise ctx.error(f"must be {count}{what}, got {_describe(value)}")
    out = []
    for i, v in enumerate(value):
        x, problem = _to_float(v)
        if problem:
            raise ctx.error(f"must be {count}{what}; element {i} {problem}")
        out.append(x)
    return tuple(out)


def _range(x: float, ctx: _Ctx, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False) -> float:
    ok = True
    if lo is not None:
        ok &= x > lo if lo_open else x >= lo
    if hi is not None:
        ok &= x < hi if hi_open else x <= hi
    if not ok:
        if hi is None:
            msg = f"must be {'>' if lo_open else '>='} {lo:g}"
        elif lo is None:
            msg = f"must be {'<' if hi_open else '<='} {hi:g}"
        else:
            msg = f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise ctx.error(f"{msg}, got {x:g}")
    return x


def _get_number(d: Mapping, key: str, default: float, ctx: _Ctx, **rng) -> float:
    c = ctx.key(key)
    x = _number(d[key], c) if key in d else float(default)
    return _range(x, c, **rng)


def _get_choice(d: Mapping, key: str, default: str, choices: tuple[str, ...], ctx: _Ctx) -> str:
    c = ctx.key(key)
    v = d.get(key, default)
    if not isinstance(v, str) or v not in choices:
        raise c.error(f"must be one of {', '.join(choices)}, got {_describe(v)}")
    return v


def _get_path(d: Mapping, key: str, ctx: _Ctx, base_dir: str | None) -> str:
    c = ctx.key(key)
    v = d[key]
    if not isinstance(v, str) or not v.strip():
        raise c.error(f"must be a file path, got {_describe(v)}")
    v = os.path.expanduser(v)
    if base_dir is not None and not os.path.isabs(v):
        v = os.path.normpath(os.path.join(base_dir, v))
    return v


def _friction(d: Mapping, ctx: _Ctx) -> float:
    return _get_number(d, "friction", 1.0, ctx, lo=0.0)


def _restitution(d: Mapping, ctx: _Ctx) -> float:
    return _get_number(d, "restitution", 0.0, ctx, lo=0.0, hi=1.0)


def _require(d: Mapping, key: str, ctx: _Ctx) -> None:
    if key not in d:
        raise ctx.key(key).error("missing required key")


# --------------------------------------------------------------------------- sections


def _parse_ground(value: Any, ctx: _Ctx) -> Ground | None:
    # `ground: null` (or false) removes the ground, e.g. for a free-fall test.
    if value is None or value is False:
        return None
    d = _mapping(value, ctx, ("normal", "offset", "friction", "restitution"))
    n = _vector(d["normal"], ctx.key("normal"), 3) if "normal" in d else (0.0, 0.0, 1.0)
    norm = math.sqrt(sum(x * x for x in n))
    if norm < 1e-12:
        raise ctx.key("normal").error("must be a non-zero vector")
    return Ground(
        normal=tuple(x / norm for x in n),
        offset=_get_number(d, "offset", 0.0, ctx),
        friction=_friction(d, ctx),
        restitution=_restitution(d, ctx),
    )


def _parse_box(value: Any, ctx: _Ctx) -> StaticBox:
    d = _mapping(value, ctx, ("center", "size", "rpy", "friction", "restitution"))
    if not isinstance(value, Mapping):
        raise ctx.error("must be a mapping")
    _require(d, "size", ctx)
    size = _vector(d["size"], ctx.key("size"), 3, "positive numbers")
    if min(size) <= 0:
        raise ctx.key("size").error(f"must be 3 positive numbers, got {list(size)}")
    return StaticBox(
        center=_vector(d["center"], ctx.key("center"), 3) if "center" in d else (0.0, 0.0, 0.0),
        size=size,
        rpy=_vector(d["rpy"], ctx.key("rpy"), 3) if "rpy" in d else (0.0, 0.0, 0.0),
        friction=_friction(d, ctx),
        restitution=_restitution(d, ctx),
    )


def _list(value: Any, ctx: _Ctx) -> list:
    if value is None:
        return []
    if not isinstance(value, (list, tuple)):
        raise ctx.error(f"must be a list, got {_describe(value)}")
    return list(value)


def _parse_environment(value: Any, ctx: _Ctx) -> Environment:
    d = _mapping(value, ctx, ("ground", "boxes"))
    ground = _parse_ground(d["ground"], ctx.key("ground")) if "ground" in d else Ground()
    bctx = ctx.key("boxes")
    boxes = tuple(_parse_box(b, bctx.index(i)) for i, b in enumerate(_list(d.get("boxes"), bctx)))
    return Environment(ground=ground, boxes=boxes)


def _parse_object(value: Any, ctx: _Ctx) -> FreeObject:
    d = _mapping(value, ctx, ("shape", "size", "mass", "pos", "quat", "vel", "angvel",
                              "friction", "restitution"))
    if not isinstance(value, Mapping):
        raise ctx.error("must be a mapping")
    shape, size = _shape_size(d, ctx)
    quat = (1.0, 0.0, 0.0, 0.0)
    if "quat" in d:
        quat = _vector(d["quat"], ctx.key("quat"), 4)
        qn = math.sqrt(sum(x * x for x in quat))
        if qn < 1e-12:
            raise ctx.key("quat").error("must be a non-zero quaternion (w, x, y, z)")
        quat = tuple(x / qn for x in quat)

    def vec3(key: str, default=(0.0, 0.0, 0.0)) -> tuple[float, ...]:
        return _vector(d[key], ctx.key(key), 3) if key in d else default

    return FreeObject(
        shape=shape,
        size=size,
        mass=_get_number(d, "mass", 1.0, ctx, lo=0.0, lo_open=True),
        pos=vec3("pos"),
        quat=quat,
        vel=vec3("vel"),
        angvel=vec3("angvel"),
        friction=_friction(d, ctx),
        restitution=_restitution(d, ctx),
    )


def _shape_size(d: Mapping, ctx: _Ctx) -> tuple[str, tuple[float, ...]]:
    """The required ``shape`` and its ``size`` (default per shape) of an object or an
    attachment."""
    _require(d, "shape", ctx)
    shape = _get_choice(d, "shape", "box", tuple(SHAPE_SIZE_LEN), ctx)
    n = SHAPE_SIZE_LEN[shape]
    if "size" not in d:
        return shape, _DEFAULT_OBJECT_SIZE[shape]
    size = _vector(d["size"], ctx.key("size"), n, "positive numbers")
    if min(size) <= 0:
        what = "1 positive number" if n == 1 else f"{n} positive numbers"
        raise ctx.key("size").error(f"must be {what}, got {list(size)}")
    return shape, size


def _part_name(d: Mapping, ctx: _Ctx, body_model: str, what: str) -> str:
    """The canonical part name of ``d["body"]`` (required) for a push or an attachment."""
    _require(d, "body", ctx)
    bctx = ctx.key("body")
    name = d["body"]
    if not isinstance(name, str):
        raise bctx.error(f"must be a body part name, got {_describe(name)}")
    if body_model not in PART_NAMES:
        raise bctx.error(f"{what} need a body model (body is {body_model!r})")
    canon = PART_ALIASES.get(body_model, {}).get(name, name)
    if canon not in PART_NAMES[body_model]:
        raise bctx.error(f"unknown part {name!r} of {body_model} "
                         f"(one of: {', '.join(PART_NAMES[body_model])})")
    return canon


def _parse_attachment(value: Any, ctx: _Ctx, body_model: str) -> Attachment:
    d = _mapping(value, ctx, ("body", "shape", "size", "mass", "offset", "quat", "rpy",
                              "friction", "restitution"))
    if not isinstance(value, Mapping):
        raise ctx.error("must be a mapping")
    body = _part_name(d, ctx, body_model, "attachments")
    if body == PART_NAMES[body_model][0]:
        raise ctx.key("body").error(f"the root part {body} cannot carry an attachment (its "
                                    "centre of mass is the pose's root position); attach "
                                    "to a part above or below it")
    shape, size = _shape_size(d, ctx)
    if "quat" in d and "rpy" in d:
        raise ctx.error("give only one of quat, rpy")
    quat = (1.0, 0.0, 0.0, 0.0)
    if "quat" in d:
        quat = _vector(d["quat"], ctx.key("quat"), 4)
        qn = math.sqrt(sum(x * x for x in quat))
        if qn < 1e-12:
            raise ctx.key("quat").error("must be a non-zero quaternion (w, x, y, z)")
        quat = tuple(x / qn for x in quat)
    elif "rpy" in d:
        rpy = _vector(d["rpy"], ctx.key("rpy"), 3)
        quat = tuple(float(x) for x in mat_to_quat_np(rpy_to_mat_np(rpy)))
    return Attachment(
        body=body,
        shape=shape,
        size=size,
        mass=_get_number(d, "mass", 1.0, ctx, lo=0.0, lo_open=True),
        offset=_vector(d["offset"], ctx.key("offset"), 3) if "offset" in d else (0.0, 0.0, 0.0),
        quat=quat,
        friction=_friction(d, ctx),
        restitution=_restitution(d, ctx),
    )


def _parse_attachments(value: Any, ctx: _Ctx, body_model: str) -> tuple[Attachment, ...]:
    return tuple(_parse_attachment(a, ctx.index(i), body_model)
                 for i, a in enumerate(_list(value, ctx)))


def _parse_initial(value: Any, ctx: _Ctx, base_dir: str | None) -> InitialSpec:
    # Accepted forms: `initial: stand`, `initial: {pose: stand|{q: ..}|{joints_file: ..},
    # velocity: zero}` and the shorthand `initial: {q: [...]}` / `{joints_file: ...}`.
    if isinstance(value, str):
        value = {"pose": value}
    d = _mapping(value, ctx, ("pose", "velocity", "q", "joints_file"))
    velocity = _get_choice(d, "velocity", "zero", ("zero",), ctx)
    given = [k for k in ("pose", "q", "joints_file") if k in d]
    if len(given) > 1:
        raise ctx.error(f"give only one of pose, q, joints_file (got {', '.join(given)})")
    pose_ctx = ctx
    spec: Mapping[str, Any] = d
    if "pose" in d:
        pose = d["pose"]
        pose_ctx = ctx.key("pose")
        if isinstance(pose, str) or pose is None:
            if pose not in (None, "stand"):
                raise pose_ctx.error(
                    f"must be 'stand', {{q: [...]}} or {{joints_file: ...}}, got {pose!r}")
            return InitialSpec(pose="stand", velocity=velocity)
        spec = _mapping(pose, pose_ctx, ("q", "joints_file"))
        if len(spec) != 1:
            raise pose_ctx.error("must have exactly one of q, joints_file")
    if "q" in spec:
        qc = pose_ctx.key("q")
        q = spec["q"]
        if not isinstance(q, (list, tuple)) or len(q) == 0:
            raise qc.error(f"must be a non-empty list of numbers, got {_describe(q)}")
        return InitialSpec(pose=None, q=_vector(q, qc, None), velocity=velocity)
    if "joints_file" in spec:
        return InitialSpec(pose=None, joints_file=_get_path(spec, "joints_file", pose_ctx,
                                                            base_dir), velocity=velocity)
    return InitialSpec(pose="stand", velocity=velocity)


_CONTROLLER_TYPES = ("passive", "hold", "file")


def _parse_controller(value: Any, ctx: _Ctx, base_dir: str | None) -> ControllerSpec:
    # Accepted forms: `controller: passive|hold`, `controller: {file: c.json}` and the full
    # mapping `{type, alpha, softness, gamma, file, passive_after}`.
    if isinstance(value, str):
        if value not in ("passive", "hold"):
            raise ctx.error(f"must be passive, hold or {{file: ...}}, got {value!r}")
        value = {"type": value}
    d = _mapping(value, ctx, ("type", "alpha", "softness", "gamma", "file", "passive_after"))
    default_type = "file" if "file" in d else "hold"
    ctype = _get_choice(d, "type", default_type, _CONTROLLER_TYPES, ctx)
    file = None
    if ctype == "file":
        _require(d, "file", ctx)
        file = _get_path(d, "file", ctx, base_dir)
    elif "file" in d:
        raise ctx.key("file").error(f"only allowed with type: file (type is {ctype})")
    return ControllerSpec(
        type=ctype,
        alpha=_get_number(d, "alpha", 0.1, ctx, lo=0.0, hi=1.0, lo_open=True),
        softness=_get_number(d, "softness", 1e-4, ctx, lo=0.0),
        gamma=_get_number(d, "gamma", 120.0, ctx, lo=0.0),
        file=file,
        # null (the default) keeps the motors on for the whole run
        passive_after=(None if d.get("passive_after") is None
                       else _get_number(d, "passive_after", 0.0, ctx, lo=0.0)),
    )


def _parse_push(value: Any, ctx: _Ctx, body_model: str) -> Push:
    d = _mapping(value, ctx, ("body", "force", "start", "duration", "point"))
    if not isinstance(value, Mapping):
        raise ctx.error("must be a mapping")
    for k in ("body", "force", "duration"):
        _require(d, k, ctx)
    name = _part_name(d, ctx, body_model, "pushes")
    return Push(
        body=name,
        force=_vector(d["force"], ctx.key("force"), 3),
        start=_get_number(d, "start", 0.0, ctx, lo=0.0),
        duration=_get_number(d, "duration", 0.0, ctx, lo=0.0),
        point=_vector(d["point"], ctx.key("point"), 3) if "point" in d else (0.0, 0.0, 0.0),
    )


# --------------------------------------------------------------------------- public API

_SCENE_KEYS = ("body", "height", "mass", "dt", "duration", "seed", "environment", "objects",
               "initial", "controller", "pushes", "attachments")


def environment_from_dict(d: Any, source: str, field: str = "environment") -> Environment:
    """Validates an environment mapping ``{ground: ..., boxes: [...]}``.

    Args:
        d: The mapping (None gives the default environment: the ground z = 0).
        source: File name used in error messages.
        field: Field path of ``d`` inside the file, used in error messages
            ("" when the mapping is the whole document).

    Returns:
        The environment.

    Raises:
        ValueError: ``"<source>: <field>.<key>: <problem>"`` on invalid input.
    """
    return _parse_environment(d, _Ctx(source, field))


def attachments_from_list(value: Any, source: str, body_model: str,
                          field: str = "attachments") -> tuple[Attachment, ...]:
    """Validates a list of attachments ``[{body, shape, size, mass, offset, quat | rpy,
    friction, restitution}, ...]`` of a body model (e.g. from an environment file).

    Args:
        value: The list (None: no attachments).
        source: File name used in error messages.
        body_model: Name of the body model whose parts they attach to.
        field: Field path of the list inside the file, used in error messages.

    Returns:
        The attachments (part names canonical).

    Raises:
        ValueError: ``"<source>: <field>[i].<key>: <problem>"`` on invalid input (an
            unknown or root part, a bad shape, size, mass, offset, quat or rpy).
    """
    return _parse_attachments(value, _Ctx(source, field), body_model)


def parse_scene(d: Any, source: str = "<scene>", base_dir: str | None = None,
                max_duration: float | None = None) -> Scene:
    """Validates a scene mapping (the parsed YAML document) and fills defaults.

    Args:
        d: The top-level mapping.
        source: File name used in error messages and stored in ``Scene.source``.
        base_dir: Directory against which relative paths (controller.file,
            initial joints_file) are resolved; None leaves them unchanged.
        max_duration: Longest ``duration`` accepted (s); None: :data:`MAX_DURATION_S`
            (:func:`check_duration`).

    Returns:
        The validated scene.

    Raises:
        ValueError: ``"<source>: <field path>: <problem>"`` on invalid input.
    """
    ctx = _Ctx(source)
    if d is None:
        raise ctx.error("empty scene file (expected a mapping of scene keys, e.g. body: ...)")
    if not isinstance(d, Mapping):
        raise ctx.error(f"top level must be a mapping of scene keys, got {_describe(d)}")
    d = _mapping(d, ctx, _SCENE_KEYS)

    body = _get_choice(d, "body", DEFAULTS["body"], BODY_MODELS, ctx)
    height = _get_number(d, "height", DEFAULTS["height"], ctx, lo=0.5, hi=2.5, lo_open=True)
    mass = _get_number(d, "mass", DEFAULTS["mass"], ctx, lo=0.0, lo_open=True)
    dt = _get_number(d, "dt", DEFAULTS["dt"], ctx, lo=0.0, hi=0.05, lo_open=True)
    duration = _get_number(d, "duration", DEFAULTS["duration"], ctx, lo=0.0, lo_open=True)
    check_duration(duration, source, max_duration, dt=dt)

    seed = d.get("seed", DEFAULTS["seed"])
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ctx.key("seed").error(f"must be a non-negative integer, got {_describe(seed)}")

    env = _parse_environment(d.get("environment"), ctx.key("environment"))
    octx = ctx.key("objects")
    objects = tuple(_parse_object(o, octx.index(i))
                    for i, o in enumerate(_list(d.get("objects"), octx)))
    initial = _parse_initial(d.get("initial"), ctx.key("initial"), base_dir)
    controller = _parse_controller(d.get("controller"), ctx.key("controller"), base_dir)
    pctx = ctx.key("pushes")
    pushes = tuple(_parse_push(p, pctx.index(i), body)
                   for i, p in enumerate(_list(d.get("pushes"), pctx)))
    attachments = _parse_attachments(d.get("attachments"), ctx.key("attachments"), body)

    return Scene(body=body, height=height, mass=mass, dt=dt, duration=duration, seed=int(seed),
                 environment=env, objects=objects, initial=initial, controller=controller,
                 pushes=pushes, attachments=attachments, source=source)


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate keys (PyYAML silently keeps the last)."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False):
    loader.flatten_mapping(node)
    seen: set = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            dup = key in seen
        except TypeError:  # unhashable key; let the base constructor report it
            break
        if dup:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _read_yaml(path: str | os.PathLike, what: str) -> Any:
    src = os.fspath(path)
    try:
        with open(src, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError):
        raise ValueError(f"{src}: cannot read {what}") from None
    try:
        return yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass
    except yaml.YAMLError as e:
        # One line: the problem and its position.
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise ValueError(f"{src}: invalid YAML: {problem}{where}") from None


def load_scene(path: str | os.PathLike, max_duration: float | None = None) -> Scene:
    """Reads and validates a scene file.

    Relative paths in the file are resolved against the file's directory.

    Args:
        path: The YAML scene file.
        max_duration: Longest ``duration`` accepted (s); None: :data:`MAX_DURATION_S`.

    Returns:
        The validated scene (``source`` is ``path`` as given).

    Raises:
        ValueError: ``"<path>: cannot read scene file"``, ``"<path>: invalid YAML: ..."``
            or ``"<path>: <field>: <problem>"``.
    """
    src = os.fspath(path)
    data = _read_yaml(src, "scene file")
    base_dir = os.path.dirname(os.path.abspath(src))
    return parse_scene(data, source=src, base_dir=base_dir, max_duration=max_duration)


def load_environment(path: str | os.PathLike) -> Environment:
    """Reads an environment file (for ``physcap replay --env``).

    The file is either a mapping ``{ground: ..., boxes: [...]}`` or a mapping
    with a single ``environment:`` key (so a scene-style file cut down to its
    environment also works).

    Raises:
        ValueError: As :func:`load_scene`.
    """
    src = os.fspath(path)
    data = _read_yaml(src, "environment file")
    if not isinstance(data, Mapping):
        raise ValueError(f"{src}: top level must be a mapping, got {_describe(data)}")
    if "environment" in data:
        _mapping(data, _Ctx(src), ("environment",))
        return environment_from_dict(data["environment"], src, "environment")
    return environment_from_dict(data, src, "")
