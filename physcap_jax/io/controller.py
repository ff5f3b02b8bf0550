"""controller.json: the state-space controller file of docs/formats.md, read and written.

A controller file is self-contained: the body model and its scale, the time step, the
world the controller was made for (the scene file's ``environment``, ``objects``,
``pushes`` and ``attachments``, same schema), the initial pose and velocity, the FSM
states (target pose, root orientation target, stabilisation alpha and softness per DOF
group, balance parameters, stance side, transition kind and duration), the loop, and the
PCA basis when the targets are PCA coefficients (thesis 5.4.1, eqs. 5.4-5.12)::

    {"format": "physcap-controller/1",
     "body": "vondrak18", "height": 1.75, "mass": 75.0, "dt": 0.008333333333333333,
     "body_scale": [[sx, sy, sz] x B], "marker_offsets": [[x, y, z] x 15],  (optional)
     "environment": {...}, "objects": [...], "pushes": [...], "attachments": [...],
     "gamma": 120.0,
     "groups": ["root", "spine", ...],
     "encoding": "angles",
     "initial": {"q": [... ndof], "qdot": [... ndof], "state": 0},
     "states": [{"name": "...", "target": [... nt], "root": [yaw, pitch, roll],
                 "alpha": [... G], "softness": [... G], "balance": [b1, b2, b3],
                 "stance": "auto", "transition": "time", "duration": 0.3}, ...],
     "loop": null}

``body_scale`` (optional) stretches each part of the height-scaled body model by its
three factors (`body.scaling.scale_segments`, the ``body_scale`` of a retargeted motion)
and ``marker_offsets`` (optional) puts the 15 evaluation markers at calibrated offsets in
their parts' frames: the subject a controller was captured for (`physcap capture`).

``encoding`` is ``"angles"`` (a target is the nang joint angles) or a mapping
``{"pca": {"basis": [[... npc] x nf], "mean": [... nf], "sincos": true, "root": 0}}``
(q_d = U t + b, eq. 5.12; ``sincos``: the features are (sin, cos) pairs decoded with
atan2; ``root``: root angles in front of the joint angles, 0, 2 or 3). ``groups`` names
the DOF groups of ``alpha`` and ``softness`` in order ("root" first, then one per joint
with the left and right side sharing a value); the reader checks the names against the
body model when the controller is built (`physcap_jax.app.replay`).

Everything here is plain Python and numpy: a bad file is reported before any
compilation, as one ``ValueError`` line ``"<file>: <field>: <problem>"`` (the command
line turns it into exit status 2). Unknown keys, wrong lengths, non-finite numbers,
negative durations, a loop to a missing state are all errors.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from physcap_jax.body.models import BODY_MODELS
from physcap_jax.io.atomic import atomic_write_text
from physcap_jax.io.scene import (
    MAX_ABS,
    Attachment,
    Environment,
    FreeObject,
    Push,
    Scene,
    parse_scene,
)

__all__ = [
    "CONTROLLER_FORMAT",
    "ControllerFile",
    "StateSpec",
    "WORLD_KEYS",
    "apply_env_file",
    "controller_to_dict",
    "json_ready",
    "load_controller",
    "load_env_file",
    "parse_controller",
    "save_controller",
]

CONTROLLER_FORMAT = "physcap-controller/1"
WORLD_KEYS = ("environment", "objects", "pushes", "attachments")
_TOP_KEYS = ("format", "body", "height", "mass", "dt", "body_scale", "marker_offsets",
             *WORLD_KEYS, "gamma", "groups", "encoding", "initial", "states", "loop",
             "heading", "ankles")
_HEADINGS = ("stance_foot", "initial", "steer")
_ANKLES = ("joint", "ground")
N_MARKERS = 15
_STATE_KEYS = ("name", "target", "root", "alpha", "softness", "balance", "stance",
               "transition", "duration")
_KINDS = ("time", "left", "right")
_STANCES = ("right", "left", "auto")


@dataclass(frozen=True)
class StateSpec:
    """One FSM state of a controller file (thesis eq. 5.6: a_i = [t_i, theta_i,
    vartheta_i], plus its transition kappa_i and duration phi_i)."""

    target: tuple
    root: tuple
    alpha: tuple
    softness: tuple
    balance: tuple
    stance: str = "auto"
    transition: str = "time"
    duration: float = 0.5
    name: str = ""


@dataclass(frozen=True)
class ControllerFile:
    """A validated controller file (plain Python; `physcap_jax.app.replay` builds the
    simulator world, `control.Structure` and `control.ControllerParams` from it)."""

    body: str
    height: float
    mass: float
    dt: float
    environment: Environment
    objects: tuple[FreeObject, ...]
    pushes: tuple[Push, ...]
    attachments: tuple[Attachment, ...]
    gamma: float
    groups: tuple[str, ...]
    encoding: str  # "angles" | "pca"
    q0: tuple
    qdot0: tuple
    states: tuple[StateSpec, ...]
    initial_state: int = 0
    loop: int | None = None
    pca_basis: tuple = ()  # (nf, npc) rows
    pca_mean: tuple = ()
    pca_sincos: bool = True
    pca_root: int = 0
    body_scale: tuple = ()  # (B, 3) per-part stretch of the height-scaled model, or ()
    marker_offsets: tuple = ()  # (15, 3) calibrated marker offsets in their parts, or ()
    heading: str = "stance_foot"  # the root yaw's reference (`control.Structure.heading`)
    ankles: str = "joint"  # the ankle pitch targets' reference (`control.Structure.ankles`)
    source: str = field(default="<controller>", compare=False)

    @property
    def nstates(self) -> int:
        """M."""
        return len(self.states)

    @property
    def npc(self) -> int:
        """PCA coefficients per target (0 for "angles")."""
        return len(self.pca_basis[0]) if self.encoding == "pca" and self.pca_basis else 0


class _Err:
    """Error context: the file and a field path."""

    def __init__(self, source: str, path: str = ""):
        self.source, self.path = source, path

    def key(self, k: str) -> _Err:
        return _Err(self.source, f"{self.path}.{k}" if self.path else k)

    def index(self, i: int) -> _Err:
        return _Err(self.source, f"{self.path}[{i}]")

    def __call__(self, msg: str) -> ValueError:
        where = f"{self.source}: {self.path}" if self.path else self.source
        return ValueError(f"{where}: {msg}")


def _keys(d: Any, err: _Err, allowed: tuple, required: tuple = ()) -> Mapping:
    if not isinstance(d, Mapping):
        raise err(f"must be a mapping, got {type(d).__name__}")
    for k in d:
        if k not in allowed:
            raise err.key(str(k))(f"unknown key (allowed: {', '.join(allowed)})")
    for k in required:
        if k not in d:
            raise err.key(k)("missing")
    return d


def _num(v: Any, err: _Err, lo: float | None = None, lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise err(f"must be a number, got {type(v).__name__} {v!r}"[:120])
    try:
        x = float(v)
    except OverflowError:  # an integer beyond float range
        x = math.inf
    if not math.isfinite(x):
        raise err(f"must be finite, got {v!r}"[:120])
    if abs(x) > MAX_ABS:  # finite but absurd (1e308): overflows in the float32 world
        raise err(f"must be within +-{MAX_ABS:g}, got {x:g}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise err(f"must be {'>' if lo_open else '>='} {lo:g}, got {x:g}")
    return x


def _vec(v: Any, err: _Err, n: int | None = None, lo: float | None = None) -> tuple:
    if not isinstance(v, (list, tuple)):
        raise err(f"must be a list of numbers, got {type(v).__name__}")
    if n is not None and len(v) != n:
        raise err(f"must have {n} numbers, got {len(v)}")
    return tuple(_num(x, err.index(i), lo) for i, x in enumerate(v))


def _rows(v: Any, err: _Err, n: int, lo: float | None = None, lo_open: bool = False
          ) -> tuple:
    """n rows of 3 numbers (each > lo with lo_open)."""
    if not isinstance(v, (list, tuple)) or len(v) != n:
        got = len(v) if isinstance(v, (list, tuple)) else type(v).__name__
        raise err(f"must be a list of {n} rows of 3 numbers, got {got}")
    out = []
    for i, r in enumerate(v):
        e = err.index(i)
        row = _vec(r, e, 3)
        out.append(tuple(_num(x, e.index(j), lo, lo_open) for j, x in enumerate(row)))
    return tuple(out)


def _int(v: Any, err: _Err, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise err(f"must be an integer, got {v!r}")
    if not lo <= v < hi:
        raise err(f"must be a state index in [{lo}, {hi}), got {v}")
    return int(v)


def _choice(v: Any, err: _Err, choices: tuple) -> str:
    if v not in choices:
        raise err(f"must be one of {', '.join(choices)}, got {v!r}")
    return str(v)


def _world(d: Mapping, source: str, body: str, height: float, mass: float, dt: float):
    """The world keys of a controller or environment file, validated by the scene
    schema (same field paths)."""
    sub = {k: d[k] for k in WORLD_KEYS if k in d}
    scene = parse_scene(dict(body=body, height=height, mass=mass, dt=dt, **sub), source)
    return scene.environment, scene.objects, scene.pushes, scene.attachments


def _encoding(v: Any, err: _Err) -> tuple:
    """(encoding, basis rows, mean, sincos, root)."""
    if v == "angles":
        return "angles", (), (), True, 0
    if not isinstance(v, Mapping) or list(v) != ["pca"]:
        raise err('must be "angles" or {"pca": {basis, mean, sincos, root}}')
    e = err.key("pca")
    p = _keys(v["pca"], e, ("basis", "mean", "sincos", "root"), ("basis", "mean"))
    basis = p["basis"]
    if not isinstance(basis, list) or not basis or not isinstance(basis[0], list):
        raise e.key("basis")("must be a non-empty list of rows")
    npc = len(basis[0])
    if npc < 1:
        raise e.key("basis")("rows must have at least one column")
    rows = tuple(_vec(r, e.key("basis").index(i), npc) for i, r in enumerate(basis))
    mean = _vec(p["mean"], e.key("mean"), len(rows))
    sincos = p.get("sincos", True)
    if not isinstance(sincos, bool):
        raise e.key("sincos")("must be true or false")
    root = p.get("root", 0)
    if root not in (0, 2, 3) or isinstance(root, bool):
        raise e.key("root")(f"must be 0, 2 or 3, got {root!r}")
    return "pca", rows, mean, sincos, int(root)


def _state(d: Any, err: _Err, nt: int, ng: int) -> StateSpec:
    d = _keys(d, err, _STATE_KEYS, ("target", "alpha", "softness"))
    name = d.get("name", "")
    if not isinstance(name, str):
        raise err.key("name")("must be a string")
    kind = _choice(d.get("transition", "time"), err.key("transition"), _KINDS)
    dur = _num(d.get("duration", 0.5), err.key("duration"), 0.0)
    if kind == "time" and dur <= 0:
        raise err.key("duration")(f"a time transition needs a duration > 0, got {dur:g}")
    alpha = _vec(d["alpha"], err.key("alpha"), ng, 0.0)
    if any(a > 1 for a in alpha):
        raise err.key("alpha")("values are fractions of the error removed per step: in [0, 1]")
    return StateSpec(
        target=_vec(d["target"], err.key("target"), nt),
        root=_vec(d.get("root", [0.0, 0.0, 0.0]), err.key("root"), 3),
        alpha=alpha, softness=_vec(d["softness"], err.key("softness"), ng, 0.0),
        balance=_vec(d.get("balance", [0.0, 0.0, 0.0]), err.key("balance"), 3),
        stance=_choice(d.get("stance", "auto"), err.key("stance"), _STANCES),
        transition=kind, duration=dur, name=name)


def parse_controller(d: Any, source: str = "<controller>") -> ControllerFile:
    """Validate a parsed controller document (the JSON object).

    Raises:
        ValueError: ``"<source>: <field>: <problem>"`` on the first invalid field.
    """
    err = _Err(source)
    d = _keys(d, err, _TOP_KEYS, ("format", "body", "initial", "states", "groups"))
    if d["format"] != CONTROLLER_FORMAT:
        raise err.key("format")(f"must be {CONTROLLER_FORMAT!r}, got {d['format']!r}")
    body = d["body"]
    if body not in BODY_MODELS:
        raise err.key("body")(f"unknown body model {body!r} (known: "
                              f"{', '.join(BODY_MODELS)})")
    height = _num(d.get("height", 1.75), err.key("height"), 0.5)
    mass = _num(d.get("mass", 75.0), err.key("mass"), 0.0, lo_open=True)
    dt = _num(d.get("dt", 1.0 / 120.0), err.key("dt"), 0.0, lo_open=True)
    body_scale = _rows(d["body_scale"], err.key("body_scale"), BODY_MODELS[body].nbody, 0.0,
                       lo_open=True) if d.get("body_scale") is not None else ()
    offsets = _rows(d["marker_offsets"], err.key("marker_offsets"), N_MARKERS) \
        if d.get("marker_offsets") is not None else ()
    env, objects, pushes, attachments = _world(d, source, body, height, mass, dt)
    gamma = _num(d.get("gamma", 120.0), err.key("gamma"), 0.0)
    groups = d["groups"]
    if (not isinstance(groups, list) or not groups
            or not all(isinstance(g, str) for g in groups)):
        raise err.key("groups")("must be a non-empty list of DOF group names")
    if groups[0] != "root" or len(set(groups)) != len(groups):
        raise err.key("groups")('must start with "root" and name each group once')
    enc, basis, mean, sincos, root = _encoding(d.get("encoding", "angles"), err.key("encoding"))
    bm = BODY_MODELS[body]
    ndof = bm.ndof
    e = err.key("initial")
    ini = _keys(d["initial"], e, ("q", "qdot", "state"), ("q",))
    q0 = _vec(ini["q"], e.key("q"), ndof)
    qdot0 = _vec(ini.get("qdot", [0.0] * ndof), e.key("qdot"), ndof)
    states = d["states"]
    if not isinstance(states, list) or not states:
        raise err.key("states")("must be a non-empty list of states")
    nt = len(basis[0]) if enc == "pca" else bm.nang
    specs = tuple(_state(s, err.key("states").index(i), nt, len(groups))
                  for i, s in enumerate(states))
    m = len(specs)
    init_state = _int(ini.get("state", 0), e.key("state"), 0, m)
    loop = d.get("loop")
    if loop is not None:
        loop = _int(loop, err.key("loop"), 0, m)
    heading = d.get("heading", "stance_foot")
    if heading not in _HEADINGS:
        raise err.key("heading")(f"must be one of {', '.join(_HEADINGS)}, got {heading!r}")
    ankles = d.get("ankles", "joint")
    if ankles not in _ANKLES:
        raise err.key("ankles")(f"must be one of {', '.join(_ANKLES)}, got {ankles!r}")
    if enc == "pca" and len(basis) != (2 if sincos else 1) * (root + bm.nang):
        raise err.key("encoding").key("pca").key("basis")(
            f"must have {(2 if sincos else 1) * (root + bm.nang)} rows for {body} "
            f"(sincos={sincos}, root={root}), got {len(basis)}")
    return ControllerFile(body=body, height=height, mass=mass, dt=dt, environment=env,
                          objects=objects, pushes=pushes, attachments=attachments,
                          gamma=gamma, groups=tuple(groups), encoding=enc, q0=q0,
                          qdot0=qdot0, states=specs, initial_state=init_state, loop=loop,
                          pca_basis=basis, pca_mean=mean, pca_sincos=sincos, pca_root=root,
                          body_scale=body_scale, marker_offsets=offsets, heading=heading,
                          ankles=ankles,
                          source=source)


def _read_json(path: str | os.PathLike, what: str) -> Any:
    src = os.fspath(path)
    try:
        with open(src, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else "not UTF-8 text"
        raise ValueError(f"{src}: cannot read {what} ({reason})") from None
    try:
        return json.loads(text, parse_constant=lambda c: float(c))
    except json.JSONDecodeError as e:
        raise ValueError(f"{src}: invalid JSON: {e.msg} (line {e.lineno}, column "
                         f"{e.colno})") from None


def load_controller(path: str | os.PathLike) -> ControllerFile:
    """Read and validate a controller.json (ValueError naming the file and field)."""
    src = os.fspath(path)
    return parse_controller(_read_json(src, "controller file"), src)


def json_ready(x):
    """`x` with numpy scalars as Python numbers, tuples as lists, dict keys as strings and
    non-finite floats as None (strict JSON), recursively; other values unchanged."""
    if isinstance(x, dict):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def controller_to_dict(c: ControllerFile) -> dict:
    """The JSON document of a controller (inverse of `parse_controller`)."""
    world = Scene(body=c.body, height=c.height, mass=c.mass, dt=c.dt,
                  environment=c.environment, objects=c.objects, pushes=c.pushes,
                  attachments=c.attachments).to_dict()
    enc: Any = "angles"
    if c.encoding == "pca":
        enc = {"pca": {"basis": [list(r) for r in c.pca_basis], "mean": list(c.pca_mean),
                       "sincos": c.pca_sincos, "root": c.pca_root}}
    states = [{"name": s.name, "target": list(s.target), "root": list(s.root),
               "alpha": list(s.alpha), "softness": list(s.softness),
               "balance": list(s.balance), "stance": s.stance, "transition": s.transition,
               "duration": s.duration} for s in c.states]
    scale = {}
    if c.body_scale:
        scale["body_scale"] = [list(r) for r in c.body_scale]
    if c.marker_offsets:
        scale["marker_offsets"] = [list(r) for r in c.marker_offsets]
    return json_ready({
        "format": CONTROLLER_FORMAT, "body": c.body, "height": c.height, "mass": c.mass,
        "dt": c.dt, **scale, **{k: world[k] for k in WORLD_KEYS}, "gamma": c.gamma,
        "groups": list(c.groups), "encoding": enc,
        "initial": {"q": list(c.q0), "qdot": list(c.qdot0), "state": c.initial_state},
        "states": states, "loop": c.loop,
        **({"heading": c.heading} if c.heading != "stance_foot" else {}),
        **({"ankles": c.ankles} if c.ankles != "joint" else {})})


def save_controller(path: str | os.PathLike, c: ControllerFile) -> str:
    """Write a controller.json atomically (floats with their full precision, so a saved
    controller replays bit for bit)."""
    d = controller_to_dict(c)
    parse_controller(d, os.fspath(path))  # never write a file that does not read back
    atomic_write_text(path, json.dumps(d, indent=1) + "\n")
    return os.fspath(path)


def load_env_file(path: str | os.PathLike, body: str, height: float = 1.75,
                  mass: float = 75.0, dt: float = 1.0 / 120.0) -> dict:
    """Read an environment file (``physcap replay --env``): a YAML mapping with any of
    ``environment``, ``objects``, ``pushes``, ``attachments`` (the scene file's schema;
    anything else is an error). Returns {key: parsed value} for the keys present."""
    import yaml

    src = os.fspath(path)
    try:
        with open(src, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except OSError as e:
        raise ValueError(f"{src}: cannot read environment file ({e.strerror})") from None
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ValueError(f"{src}: invalid YAML: {str(e).splitlines()[0]}") from None
    if data is None:
        raise ValueError(f"{src}: empty environment file (expected any of "
                         f"{', '.join(WORLD_KEYS)})")
    _keys(data, _Err(src), WORLD_KEYS)
    env, objects, pushes, attachments = _world(data, src, body, height, mass, dt)
    got = dict(environment=env, objects=objects, pushes=pushes, attachments=attachments)
    return {k: got[k] for k in WORLD_KEYS if k in data}


def apply_env_file(c: ControllerFile, env: dict) -> ControllerFile:
    """The controller in a changed world: the parts of `env` (`load_env_file`) replace
    the controller's own."""
    return replace(c, **env)
