"""`physcap replay CONTROLLER.json --out DIR`: run a controller, in its own world or a
changed one, optionally pushed.

The controller file is self-contained (`physcap_jax.io.controller`): without `env` the
replay is the controller's own world, bit for bit on the same machine. An environment
file (`env`, the scene schema's ``environment``, ``objects``, ``pushes``,
``attachments``) replaces those parts of the world: a slope, a slippery floor, a step,
a carried weight, objects to collide with. Pushes (`pushes`: (time s, force N,
direction, duration s) with direction one of front, rear, left, right relative to the
way the character faces at the start) act at the torso's centre of mass, as in the
thesis' robustness tests (5.6.1); they are added to the world's own pushes.

The run itself is `physcap_jax.app.simulate.simulate_scene` with the controller (one
code path for `simulate` with ``controller: {file: ...}`` and `replay`): DIR/motion.npz
gets the controller's FSM state, stance side and root torque per frame besides the
usual keys, and DIR/preview.mp4. A state that turns non-finite stops the replay: what
was simulated before it is written as a valid motion.npz flagged ``incomplete``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from physcap_jax.io.controller import apply_env_file, load_controller, load_env_file
from physcap_jax.io.scene import ControllerSpec, Scene

__all__ = ["DEFAULT_PUSH_DURATION", "DEFAULT_SECONDS", "parse_push", "replay",
           "replay_scene"]

DEFAULT_SECONDS = 10.0
DEFAULT_PUSH_DURATION = 0.4  # s, the thesis' push protocol (5.6.1)


def parse_push(text: str) -> tuple[float, float, str, float]:
    """"T,FORCE_N,DIRECTION[,DURATION_S]" -> (t, force, direction, duration); ValueError
    with the text on a bad one."""
    from physcap_jax.app.controller import DIRECTIONS

    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) not in (3, 4):
        raise ValueError(f"--push {text!r}: expected T,FORCE_N,DIRECTION[,DURATION_S]")
    try:
        t, force = float(parts[0]), float(parts[1])
        dur = float(parts[3]) if len(parts) == 4 else DEFAULT_PUSH_DURATION
    except ValueError:
        raise ValueError(f"--push {text!r}: T, FORCE_N and DURATION_S must be numbers") \
            from None
    if parts[2] not in DIRECTIONS:
        raise ValueError(f"--push {text!r}: direction must be one of "
                         f"{', '.join(DIRECTIONS)}, got {parts[2]!r}")
    if not (np.isfinite(t) and t >= 0):
        raise ValueError(f"--push {text!r}: T must be >= 0 s")
    if not (np.isfinite(force) and force >= 0):
        raise ValueError(f"--push {text!r}: FORCE_N must be >= 0")
    if not (np.isfinite(dur) and dur > 0):
        raise ValueError(f"--push {text!r}: DURATION_S must be > 0")
    return t, force, parts[2], dur


def replay_scene(controller, env=None, pushes=(), seconds: float = DEFAULT_SECONDS):
    """(Scene, ControllerFile) of a replay: the controller's world with `env`'s parts
    replaced and the torso `pushes` ((t, force, direction, duration) tuples) added.

    Raises:
        ValueError: a bad controller, environment file or push ("<file>: <field>: ...").
    """
    from physcap_jax.app.controller import controller_body, facing_direction, torso_push

    cf = load_controller(controller) if isinstance(controller, (str, Path)) else controller
    if env is not None:
        cf = apply_env_file(cf, load_env_file(env, cf.body, cf.height, cf.mass, cf.dt))
    if not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"--seconds: must be > 0, got {seconds}")
    body = controller_body(cf)
    facing = facing_direction(body, np.asarray(cf.q0))
    extra = tuple(torso_push(body, d, f, t, dur, facing) for t, f, d, dur in pushes)
    cf = dataclasses.replace(cf, pushes=tuple(cf.pushes) + extra)
    scene = Scene(body=cf.body, height=cf.height, mass=cf.mass, dt=cf.dt, duration=seconds,
                  environment=cf.environment, objects=cf.objects, pushes=cf.pushes,
                  attachments=cf.attachments,
                  controller=ControllerSpec(type="file", file=cf.source), source=cf.source)
    return scene, cf


def replay(controller, out_dir, env=None, pushes=(), seconds: float = DEFAULT_SECONDS,
           fps: float | None = None, preview: bool = True, progress: bool = True,
           camera: str = "follow", max_duration: float | None = None) -> dict:
    """Replay a controller into `out_dir` (motion.npz, preview.mp4); returns the summary
    of `simulate_scene` plus the pushes applied.

    Args:
        controller: path of a controller.json, or a loaded `ControllerFile`.
        out_dir: output directory.
        env: optional environment file replacing parts of the controller's world.
        pushes: (t s, force N, direction, duration s) torso pushes (`parse_push`).
        seconds: simulated time (s).
        fps: output frame rate (default: the simulation rate).
        preview, progress: write preview.mp4; show progress bars.
        camera: preview camera, "follow" or "fixed" (`simulate_scene`).
        max_duration: longest `seconds` accepted (None: ``io.scene.MAX_DURATION_S``).
    """
    from physcap_jax.app.simulate import simulate_scene

    scene, cf = replay_scene(controller, env, pushes, seconds)
    summary = simulate_scene(scene, out_dir, fps=fps, progress=progress, preview=preview,
                             controller=cf, stop_on_nonfinite=True, camera=camera,
                             max_duration=max_duration)
    summary["pushes"] = [dataclasses.asdict(p) for p in cf.pushes]
    return summary
