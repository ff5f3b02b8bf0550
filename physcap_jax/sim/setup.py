"""Ready-to-step worlds: a body model standing on the ground, its pose held by motors.

The set-up shared by the benchmarks, the scene runner, the scripts and the tests:

- :func:`standing_world` builds the world (:func:`physcap_jax.sim.model.build_model`)
  and starts it (:func:`start_world`);
- :func:`start_world` chooses the initial state and the controller of a built world:
  the rest pose lifted so its lowest point touches the ground
  (:func:`physcap_jax.sim.model.stand_on_ground`), or a given pose ``q``, optionally
  raised by ``lift`` metres; hold motors on every angular DOF driving towards the
  initial joint angles (thesis eq. (3.186) bounds their torque by ``gamma``), or all
  motors off.

Pure JAX; imports only body/ and sim/.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from physcap_jax.body.models import BodyModel, get_body_model
from physcap_jax.sim.model import (
    Control,
    HostInfo,
    Model,
    SolverOptions,
    State,
    build_model,
    hold_control,
    initial_state,
    joint_angles,
    passive_control,
    stand_on_ground,
)

__all__ = ["DEFAULT_BODY", "World", "standing_world", "start_world"]

DEFAULT_BODY = "vondrak18"


class World(NamedTuple):
    """A built world and its starting point.

    Attributes:
        model: The traced parameters and static topology (:class:`Model`).
        info: Host-side data of the world (:class:`HostInfo`: body model, kinematics,
            geoms, free objects).
        state: Initial state (:class:`State`; nbody = character parts + free objects).
        ctrl: Controller (:class:`Control`): hold motors or all motors off.
        q: (ndof,) initial pose of the character (root position 3, root rotation 3,
            joint angles nang), or None for a world without a character.
    """

    model: Model
    info: HostInfo
    state: State
    ctrl: Control
    q: jax.Array | None


def start_world(model: Model, info: HostInfo, q=None, qdot=None, lift: float = 0.0,
                hold: bool = True, alpha=0.1, softness=1e-4, gamma=120.0) -> World:
    """Initial state and controller of a built world.

    Args:
        model: The world (:func:`physcap_jax.sim.model.build_model`).
        info: Its host information.
        q: (ndof,) initial character pose, used as given; None: the rest pose standing on
            the ground (:func:`physcap_jax.sim.model.stand_on_ground`). Ignored without a
            character.
        qdot: (ndof,) initial pose velocity; None: at rest.
        lift: Metres added to the root height of the pose (a drop from ``lift`` above the
            ground).
        hold: True: motors on every angular DOF hold the initial joint angles
            (:func:`physcap_jax.sim.model.hold_control`); False, or no character: all
            motors off (:func:`physcap_jax.sim.model.passive_control`).
        alpha, softness, gamma: Hold motor gain, softness and torque-bound factor
            (thesis eq. (3.186)); used when ``hold``.

    Returns:
        The :class:`World`.

    Raises:
        ValueError: A pose of the wrong size or a non-finite initial state.
    """
    if info.kin is None:
        state = initial_state(model, info)
        return World(model, info, state, passive_control(model), None)
    q = stand_on_ground(model, info) if q is None else jnp.asarray(q, model.dt.dtype)
    if lift:
        q = q.at[2].add(lift)
    state = initial_state(model, info, q, qdot)
    if hold and model.topo.nchar:
        ctrl = hold_control(model, joint_angles(model, state), alpha, softness, gamma)
    else:
        ctrl = passive_control(model)
    return World(model, info, state, ctrl, q)


def standing_world(body: str | BodyModel | None = DEFAULT_BODY, environment=None, objects=(),
                   pushes=(), *, height: float | None = None, mass: float | None = None,
                   dt: float = 1.0 / 120.0, options: SolverOptions | None = None, q=None,
                   qdot=None, lift: float = 0.0, hold: bool = True, alpha=0.1,
                   softness=1e-4, gamma=120.0) -> World:
    """A body model standing on the ground with hold motors, ready to step.

    Args:
        body: Body model name (:data:`physcap_jax.body.models.BODY_MODELS`), a scaled
            :class:`BodyModel`, or None for a world of free objects only.
        environment: Ground and static boxes (see :func:`build_model`); None: the ground
            plane z = 0.
        objects: Free rigid bodies.
        pushes: External pushes on named parts.
        height, mass: Subject size a named ``body`` is scaled to (m, kg); None: the body
            model's defaults (1.75 m, 75 kg). Not allowed with a :class:`BodyModel`.
        dt: Time step (s).
        options: Solver settings; None: the defaults.
        q, qdot, lift, hold, alpha, softness, gamma: As :func:`start_world`.

    Returns:
        The :class:`World`: model, info, state, ctrl and the initial pose q.

    Raises:
        ValueError: An unknown body model, sizes with a :class:`BodyModel`, an invalid
            world (:func:`build_model`) or initial state (:func:`start_world`).
    """
    if isinstance(body, str):
        size = {k: v for k, v in (("height", height), ("mass", mass)) if v is not None}
        body = get_body_model(body, **size)
    elif height is not None or mass is not None:
        raise ValueError("standing_world: height and mass scale a named body model only")
    model, info = build_model(body, environment, objects, pushes, dt=dt,
                              options=SolverOptions() if options is None else options)
    return start_world(model, info, q, qdot, lift, hold, alpha, softness, gamma)
