"""Controller files and the simulator: a controller.json (`physcap_jax.io.controller`)
becomes a world, a `control.Structure` and `control.ControllerParams`, and back.

- :func:`controller_world` builds the controller's world: its body model scaled to the
  file's height and mass, its environment, free objects, pushes and attachments, with
  the root-orientation rows the controller needs (`SolverOptions(root_motor=True)`,
  thesis eq. 5.7) and object contacts when there are objects.
- :func:`controller_from_file` gives the structure and parameters; the file's DOF groups
  must be the body model's (`control.params.body_layout`).
- :func:`controller_file` is the inverse: what `physcap capture` and the bundled
  controllers write.
- :func:`push_directions` and :func:`torso_push` turn the thesis' push protocol (a force
  at the torso's centre of mass, from the front, rear, left or right of the character)
  into simulator pushes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from physcap_jax.body.models import get_body_model
from physcap_jax.control.params import ControllerParams, Structure, body_layout, make_structure
from physcap_jax.io.controller import ControllerFile, StateSpec
from physcap_jax.io.scene import Push
from physcap_jax.sim.model import SolverOptions, build_model

__all__ = [
    "DIRECTIONS",
    "PUSH_BODY",
    "WorldSpec",
    "controller_body",
    "controller_file",
    "controller_from_file",
    "controller_world",
    "facing_direction",
    "push_directions",
    "torso_push",
]

DIRECTIONS = ("front", "rear", "left", "right")
PUSH_BODY = "torso"  # the thesis pushes the torso at its centre of mass (5.6.1)


@dataclass(frozen=True)
class WorldSpec:
    """The world part of a controller file: body model and scale, step, environment,
    free objects, pushes, attachments (scene-file records)."""

    body: str = "vondrak18"
    height: float = 1.75
    mass: float = 75.0
    dt: float = 1.0 / 120.0
    environment: object = None
    objects: tuple = ()
    pushes: tuple = ()
    attachments: tuple = ()


def controller_body(cf: ControllerFile):
    """The controller's body model: `cf.body` at its height and mass, each part stretched
    by `cf.body_scale` and the markers at `cf.marker_offsets` when the file has them."""
    body = get_body_model(cf.body, cf.height, cf.mass)
    if cf.body_scale:
        from physcap_jax.body.scaling import scale_segments

        body = scale_segments(body, np.asarray(cf.body_scale, float))
    if cf.marker_offsets:
        off = np.asarray(cf.marker_offsets, float)
        body = replace(body, markers=tuple((int(p), off[i])
                                           for i, (p, _) in enumerate(body.markers)))
    return body


def controller_world(cf: ControllerFile, options: SolverOptions | None = None):
    """(Model, HostInfo) of the controller's world (ValueError naming the file on a world
    the simulator rejects)."""
    body = controller_body(cf)
    if options is None:
        options = SolverOptions(root_motor=True, object_contacts=bool(cf.objects))
    elif not options.root_motor:
        options = replace(options, root_motor=True)
    try:
        return build_model(body, cf.environment, cf.objects, cf.pushes, dt=cf.dt,
                           options=options, attachments=cf.attachments)
    except ValueError as e:
        raise ValueError(f"{cf.source}: {e}") from None


def controller_from_file(cf: ControllerFile, info=None, dtype=None) -> tuple[Structure,
                                                                             ControllerParams]:
    """The structure and parameters of a controller file.

    Args:
        cf: a validated controller file.
        info: the world's HostInfo (default: the file's scaled body model).
        dtype: array dtype (default float32).

    Raises:
        ValueError: "<file>: groups: ..." when the DOF groups are not the body model's.
    """
    import jax.numpy as jnp

    dtype = dtype or jnp.float32
    body = info if info is not None else controller_body(cf)
    layout = body_layout(body)
    if tuple(cf.groups) != tuple(layout.group_names):
        raise ValueError(f"{cf.source}: groups: must be the DOF groups of {cf.body} in "
                         f"order: {', '.join(layout.group_names)}")
    structure = make_structure(layout, [s.transition for s in cf.states],
                               [s.stance for s in cf.states], cf.loop, cf.encoding,
                               cf.npc, cf.pca_sincos, cf.pca_root, heading=cf.heading,
                               ankles=cf.ankles)
    a = lambda key: jnp.asarray(np.array([getattr(s, key) for s in cf.states], float), dtype)
    nf = structure.nfeatures
    params = ControllerParams(
        target=a("target"), root_target=a("root"), alpha=a("alpha"),
        softness=a("softness"), balance=a("balance"), duration=a("duration"),
        gamma=jnp.asarray(cf.gamma, dtype), q0=jnp.asarray(cf.q0, dtype),
        qdot0=jnp.asarray(cf.qdot0, dtype),
        pca_basis=jnp.asarray(np.array(cf.pca_basis, float).reshape(
            (nf, structure.npc) if nf else (0, 0)), dtype),
        pca_mean=jnp.asarray(np.array(cf.pca_mean, float).reshape(nf), dtype))
    return structure, params


def controller_file(structure: Structure, params: ControllerParams, world: WorldSpec,
                    names=None, initial_state: int = 0, source: str = "<controller>",
                    body_scale=None, marker_offsets=None) -> ControllerFile:
    """The controller file of a structure, its (unbatched) parameters and its world
    (`body_scale` (B, 3), `marker_offsets` (15, 3): the subject's body, optional)."""
    p = {k: np.asarray(getattr(params, k), np.float64) for k in
         ("target", "root_target", "alpha", "softness", "balance", "duration", "q0",
          "qdot0", "pca_basis", "pca_mean")}
    names = names or [f"state{i}" for i in range(structure.nstates)]
    tup = lambda x: tuple(float(v) for v in x)
    states = tuple(StateSpec(target=tup(p["target"][i]), root=tup(p["root_target"][i]),
                             alpha=tup(p["alpha"][i]), softness=tup(p["softness"][i]),
                             balance=tup(p["balance"][i]), stance=structure.stance[i],
                             transition=structure.kinds[i],
                             duration=float(p["duration"][i]), name=names[i])
                   for i in range(structure.nstates))
    from physcap_jax.io.scene import Environment

    return ControllerFile(
        body=world.body, height=float(world.height), mass=float(world.mass),
        dt=float(world.dt),
        environment=world.environment if world.environment is not None else Environment(),
        objects=tuple(world.objects), pushes=tuple(world.pushes),
        attachments=tuple(world.attachments), gamma=float(np.asarray(params.gamma)),
        groups=tuple(structure.layout.group_names), encoding=structure.encoding,
        q0=tup(p["q0"]), qdot0=tup(p["qdot0"]), states=states, initial_state=initial_state,
        loop=structure.loop,
        pca_basis=tuple(tup(r) for r in p["pca_basis"]) if structure.nfeatures else (),
        pca_mean=tup(p["pca_mean"]) if structure.nfeatures else (),
        pca_sincos=structure.pca_sincos, pca_root=structure.pca_root,
        body_scale=() if body_scale is None else tuple(tup(r) for r in body_scale),
        marker_offsets=() if marker_offsets is None else tuple(tup(r) for r in marker_offsets),
        heading=structure.heading, ankles=structure.ankles, source=source)


def facing_direction(body, q0) -> np.ndarray:
    """(3,) unit horizontal direction the character faces in pose q0: from the midpoint
    of the feet to the midpoint of the toes (the toes point forward), on the ground
    plane. `body`: a BodyModel, or anything with `.body` (a HostInfo)."""
    from physcap_jax.body.kinematics import Kinematics
    from physcap_jax.body.models import BodyModel

    body = body if isinstance(body, BodyModel) else body.body
    names = body.part_names
    xpos = Kinematics(body).forward_np(np.asarray(q0, float)[None])[0][0]
    mid = lambda a, b: 0.5 * (xpos[names.index(a)] + xpos[names.index(b)])
    d = mid("r_toes", "l_toes") - mid("r_foot", "l_foot")
    d[2] = 0.0
    n = np.linalg.norm(d)
    if n < 1e-9:
        raise ValueError("facing_direction: the toes are above the feet")
    return d / n


def push_directions(facing) -> dict:
    """{direction: (3,) unit force direction}: a push *from* the front points backwards
    (against the facing direction, SPEC push.json), from the rear forwards, from the
    left towards the character's right, from the right towards its left."""
    f = np.asarray(facing, float)
    left = np.cross([0.0, 0.0, 1.0], f)
    return {"front": -f, "rear": f, "left": -left, "right": left}


def torso_push(body, direction: str, force_n: float, start: float, duration: float,
               facing) -> Push:
    """A push of `force_n` newtons at the centre of mass of the torso of `body` (a
    BodyModel; its "torso" alias resolved) from `direction`."""
    if direction not in DIRECTIONS:
        raise ValueError(f"push direction must be one of {', '.join(DIRECTIONS)}, got "
                         f"{direction!r}")
    if not (np.isfinite(force_n) and force_n >= 0):
        raise ValueError(f"push force must be a finite number >= 0 N, got {force_n}")
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"push duration must be > 0 s, got {duration}")
    if not (np.isfinite(start) and start >= 0):
        raise ValueError(f"push time must be >= 0 s, got {start}")
    v = push_directions(facing)[direction] * float(force_n)
    part = body.aliases.get(PUSH_BODY, PUSH_BODY)
    return Push(body=part, force=tuple(float(x) for x in v), start=float(start),
                duration=float(duration))
