"""Run a scene file end to end: `physcap simulate SCENE.yaml --out DIR`.

Host-side orchestration of the simulator: validate the scene, build the world, choose the
initial state and the controller, step the world in jit-compiled chunks with a progress
bar, and write ``DIR/motion.npz`` (docs/formats.md, "Motion file") and ``DIR/preview.mp4``.

Output conventions (beyond the table of docs/formats.md):

- Frame 0 is the initial state at t = 0; frame i is the state at t = i / fps, the
  simulation state at the step nearest to that time (the simulation runs at 1/dt, the
  output rate ``fps`` must not exceed it). The last frame is at or before ``duration``.
- ``contact`` (T, B): the part is pushed by the environment during the step that led to
  the frame's state (frame 0: during the first step).
- ``grf`` (T, 3): total force of the environment (ground and static boxes; normal and
  friction) on the character during that step, from the momentum balance
  ``sum_b m_b dv_b / dt - (gravity + pushes)``; exact for the semi-implicit step because
  joint impulses cancel in pairs. ``grf_normal`` (extra key) is the sum of the normal
  contact forces times their normals only.
- ``torque`` (T, nang): the motor torques (N m) of the angular DOFs (motor impulse / dt);
  zero where the motors are off.
- extra keys: ``time`` (T,) seconds, ``grf_normal`` (T, 3), ``penetration`` (T,) deepest
  penetration (m) of a character contact point into the environment.
- objects-only scenes (``body: none``): B = 0, ``joints`` (T, 0, 3), ``q`` (T, 0), ``com``
  is the free objects' centre of mass and ``grf``/``torque`` are left out.
- free objects collide with the character and with each other
  (``SolverOptions(object_contacts=True)``); ``grf`` is then the force of everything
  outside the character on it, objects included.
- attachments are merged into their parts (``sim.model.attach``): ``body_pos``, ``joints``
  and ``q`` are those of the body model itself (each part's own centre of mass), ``com``
  and ``grf`` those of the body with its loads; the preview draws the loads with their
  parts.

- ``env_planes`` (P, 4) and ``env_boxes`` (K, 9): the scene's static environment (each
  ground plane's unit normal and offset; each static box's centre, full size and rpy), so
  that ``physcap evaluate`` measures penetration against the same surfaces
  (:func:`environment_arrays`); ``height`` and ``mass``: the subject's (body scenes).

Long runs (``io.scene.MAX_DURATION_S``, ``io.scene.WARN_DURATION_S``): a duration above the
limit is refused before anything is built (``max_duration`` raises the limit), one above
the warning threshold prints a line on stderr. A run of more than :data:`STREAM_STEPS`
steps streams its frames to disk: each chunk of steps becomes its frames at once, appended
to raw files in a temporary folder beside the output and assembled into motion.npz (in
pieces of :data:`WRITE_BYTES`) at the end, so the memory a run holds does not grow with
its duration (the per-step reports are never gathered; the summary keeps running maxima).
The numbers are those of the same run gathered in memory, bit for bit. A streamed run
whose preview would exceed :data:`MAX_PREVIEW_FRAMES` frames writes no preview.mp4 (a line says so).

Nothing is written when validation fails: every check runs before DIR is created, and
``motion.npz`` only appears (atomically) once the preview is rendered as well.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
from functools import partial
from importlib import resources
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.io.scene import Scene

__all__ = ["CHUNK_STEPS", "DEMO_QUICK_DURATION", "KIN_BATCH", "MAX_PREVIEW_FPS",
           "MAX_PREVIEW_FRAMES", "STREAM_STEPS", "WRITE_BYTES", "demo_scene_path",
           "environment_arrays", "run_demo", "simulate_scene"]

CHUNK_STEPS = 120  # steps per compiled chunk (1 s at the default dt)
MAX_PREVIEW_FPS = 60.0  # the preview video is subsampled by an integer factor above this
# runs of more steps stream their frames to disk chunk by chunk (stream=None): 100 s at the
# default dt; below it the frames are gathered in memory (the same numbers either way)
STREAM_STEPS = 12000
KIN_BATCH = 256  # frames per call of the compiled marker / inverse-kinematics function
MAX_PREVIEW_FRAMES = 36000  # 10 min at 60 frames/s: a longer streamed run writes no preview
WRITE_BYTES = 1 << 20  # a streamed motion.npz is written in pieces of at most this size
DEMO_SCENE = "demo.yaml"
DEMO_QUICK_DURATION = 1.5  # s: the push and the fall onto the stairs, without the settling


# --------------------------------------------------------------------------- validation


def _check_fps(scene: Scene, fps) -> float:
    sim_rate = 1.0 / scene.dt
    if fps is None:
        return sim_rate
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.number)):
        raise ValueError(f"--fps: must be a number, got {fps!r}")
    fps = float(fps)
    if not (math.isfinite(fps) and 0.0 < fps <= sim_rate * (1 + 1e-6)):
        raise ValueError(f"--fps: must be in (0, {sim_rate:g}] (the simulation rate 1/dt of "
                         f"{scene.source}), got {fps:g}")
    return fps


def _validate(scene: Scene, out_dir, fps):
    """All checks that need no JAX work; returns (fps, body model or None)."""
    src = scene.source
    fps = _check_fps(scene, fps)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"{out_dir}: --out exists and is not a directory")
    if scene.initial.joints_file is not None:
        raise ValueError(f"{src}: initial.joints_file: initial poses from a joints file are not "
                         "supported yet (use pose: stand or {q: [...]})")
    body = None
    if scene.body != "none":
        from physcap_jax.body.models import get_body_model

        body = get_body_model(scene.body, scene.height, scene.mass)
        if scene.initial.q is not None and len(scene.initial.q) != body.ndof:
            raise ValueError(f"{src}: initial.q: {scene.body} needs {body.ndof} values (root "
                             f"position 3, root rotation 3, {body.nang} joint angles), got "
                             f"{len(scene.initial.q)}")
    elif not scene.objects:
        raise ValueError(f"{src}: objects: body is none, so the scene needs at least one object")
    if scene.initial.q is not None and body is None:
        raise ValueError(f"{src}: initial.q: no body model (body is none)")
    return fps, body


# --------------------------------------------------------------------------- simulation


@functools.lru_cache(maxsize=8)
def _make_chunk(nsteps: int, structure=None):
    """Jitted function running `nsteps` steps and returning what motion.npz needs; with a
    controller `structure` (control.Structure) the steps are driven by the state-space
    controller (`control.lowlevel.control_terms`), whose parameters, policy state and
    last StepInfo come in `pol` and go out with the final state."""
    from physcap_jax.math.rotations import quat_to_mat
    from physcap_jax.sim.collision import collide_bodies
    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.step import Observation, external_wrench, step

    if structure is not None:
        from physcap_jax.control.lowlevel import control_terms

    @jit
    def chunk(model, state, ctrl, start_step, off_step, pol=None):
        t = model.topo
        nchar = t.nchar
        cpb = np.asarray(t.cp_body, int)
        char_cp = cpb < nchar  # candidates of the character
        char_slot = np.asarray(t.slot_body, int) < nchar  # contact slots of the character
        m0 = t.motor_row_start
        mass = model.body_mass[:nchar, None]

        def body(carry, k):
            s, ps, inf = carry
            extra = {}
            c = ctrl
            if structure is not None:
                terms = control_terms(structure, pol[0], ps, Observation(s, inf, model))
                c, ps = terms.ctrl, terms.pstate
                extra = {"controller_state": ps.index, "stance": ps.stance,
                         "root_torque": terms.tau_root}
            on = (start_step + k < off_step).astype(ctrl.active.dtype)
            c = eqx.tree_at(lambda c: (c.active, c.torque), c, (c.active * on, c.torque * on))
            mats = quat_to_mat(s.xquat)
            force, _ = external_wrench(model, s, c, mats)
            s2, info = step(model, s, c)
            # environment force on the character: momentum change minus applied forces
            grf = jnp.sum(mass * (s2.vel[:nchar] - s.vel[:nchar]) / model.dt - force[:nchar], 0)
            fn = info.contact_force[:, None] * info.contact_normal
            grf_n = jnp.sum(jnp.where(char_slot[:, None], fn, 0.0), 0)
            mats2 = quat_to_mat(s2.xquat)
            dist = collide_bodies(model, s2.xpos, mats2).dist
            pen = jnp.max(jnp.where(char_cp, -dist, 0.0), initial=0.0)
            out = {
                "xpos": s2.xpos, "xquat": s2.xquat, "supported": info.supported[:nchar],
                "grf": grf, "grf_normal": grf_n, "torque": s2.lam[m0:m0 + t.nang] / model.dt,
                "penetration": jnp.maximum(pen, 0.0), "impact": info.impact_speed,
                "residual": info.residual_max, "nonfinite": info.nonfinite, **extra,
            }
            return (s2, ps, info if structure is not None else None), out

        ps0, inf0 = (None, None) if pol is None else (pol[1], pol[2])
        (final, ps, inf), out = jax.lax.scan(body, (state, ps0, inf0), jnp.arange(nsteps))
        return (final, None if pol is None else (pol[0], ps, inf)), out

    return chunk


def _frame_steps(n_steps: int, dt: float, fps: float) -> np.ndarray:
    """Indices into the n_steps + 1 states (0 = initial) of the frames at t = i / fps."""
    n_frames = int(math.floor(n_steps * dt * fps + 1e-6)) + 1
    idx = np.rint(np.arange(n_frames) / (fps * dt)).astype(int)
    return np.clip(idx, 0, n_steps)


def _camera_for(body_pos: np.ndarray, obj_pos: np.ndarray, com: np.ndarray, size):
    """A :class:`physcap_jax.io.camera.Camera` of ``size`` (width, height) that keeps the
    whole motion in view, looking across the main direction of travel (so a fall or a push
    reads as motion in the image plane).

    Args:
        body_pos: (T, B, 3) part positions.
        obj_pos: (T, N, 3) free object positions.
        com: (T, 3) centre of mass.
        size: (width, height) in pixels.
    """
    from physcap_jax.app.preview import default_camera

    pts = np.concatenate([body_pos.reshape(-1, 3), obj_pos.reshape(-1, 3)])
    pts = pts[np.isfinite(pts).all(-1)]
    lo, hi = pts.min(0), pts.max(0)
    center = 0.5 * (lo + hi)
    center[2] = max(center[2], 0.5 * (hi[2] + max(lo[2], 0.0)))
    extent = float(np.max(hi - lo))
    direction = np.array([0.8, -1.0, 0.4])
    travel = com[-1, :2] - com[0, :2]
    if np.linalg.norm(travel) > 0.25:
        perp = np.array([-travel[1], travel[0]]) / np.linalg.norm(travel)
        # of the two perpendiculars, the one nearer the default three-quarter view
        if perp @ direction[:2] < 0:
            perp = -perp
        direction = np.array([perp[0], perp[1], 0.45])
    distance = max(3.5, 1.3 * extent / math.tan(math.radians(30.0)))
    return default_camera(center, int(size[0]), int(size[1]), distance=distance,
                          direction=direction)


def simulate_scene(scene: Scene, out_dir, fps: float | None = None, progress: bool = True,
                   preview: bool = True, preview_size=(640, 360), controller=None,
                   stop_on_nonfinite: bool = False, camera: str = "follow",
                   max_duration: float | None = None, stream: bool | None = None,
                   chunk_steps: int = CHUNK_STEPS) -> dict:
    """Simulate a scene and write DIR/motion.npz (and DIR/preview.mp4).

    Args:
        scene: A validated scene (:func:`physcap_jax.io.scene.load_scene`).
        out_dir: Output directory (created if needed; existing files of the same name
            are replaced atomically).
        fps: Output frame rate, in (0, 1/dt]; None = 1/dt (every simulation step).
        progress: Show tqdm progress bars (stderr).
        preview: Also render preview.mp4.
        preview_size: (width, height) of the preview video.
        controller: a loaded controller file (`io.controller.ControllerFile`) to drive
            the character, or None: the scene's own `controller` (a `file:` controller
            is loaded from its path). A controller brings its body model, scale, time
            step and initial pose (they must agree with the scene's body, height, mass
            and dt); the scene gives the world, the pushes and the duration.
        stop_on_nonfinite: on a non-finite state, write what was simulated before it as
            a valid motion.npz flagged ``incomplete`` (with ``nonfinite_step``) instead
            of raising.
        camera: preview camera: "follow" (follows the centre of mass,
            :func:`physcap_jax.app.preview.render_preview`) or "fixed" (one view that
            keeps the whole motion in the picture).
        max_duration: Longest duration (s) accepted; None: ``io.scene.MAX_DURATION_S``.
        stream: Write the frames to disk chunk by chunk (memory bounded whatever the
            duration); None: when the run has more than :data:`STREAM_STEPS` steps.
        chunk_steps: Simulation steps per compiled call (and per streamed chunk).

    Returns:
        A summary dict: out_dir, motion, preview (paths or None), frames, fps, steps,
        sim_s (wall seconds stepping, without compilation), compile_s, steps_per_s,
        max_penetration_m, max_impact_speed, max_residual, final_com, incomplete
        (the first non-finite step, or None).

    Raises:
        ValueError: Invalid scene or arguments ("<file>: <field>: <problem>"); nothing is
            written.
        FloatingPointError: The simulation became non-finite (names world and step);
            nothing is written (unless `stop_on_nonfinite`).
    """
    from physcap_jax.io.scene import check_duration, duration_warning

    out_dir = Path(out_dir)
    check_duration(scene.duration, scene.source, max_duration, dt=scene.dt)
    if isinstance(chunk_steps, bool) or not isinstance(chunk_steps, (int, np.integer)) or \
            chunk_steps < 1:
        raise ValueError(f"chunk_steps: must be an integer >= 1, got {chunk_steps!r}")
    fps, body = _validate(scene, out_dir, fps)
    warn = duration_warning(scene.duration, scene.source, dt=scene.dt)
    if warn:
        print(f"warning: {warn}", file=sys.stderr, flush=True)
    if stream is None:
        stream = scene.n_steps > STREAM_STEPS
    if controller is None and scene.controller.type == "file":
        from physcap_jax.io.controller import load_controller

        controller = load_controller(scene.controller.file)
    if controller is not None:
        _check_controller_scene(scene, controller)
        world, pol = _controlled_world(scene, controller)
    else:
        world, pol = _scene_world(scene, body), None
    if stream:
        return _simulate_streamed(scene, world, pol, out_dir, fps, progress, preview,
                                  preview_size, stop_on_nonfinite, int(chunk_steps), camera)
    steps, sim_s, compile_s, bad = _run_steps(scene, world, progress, pol, stop_on_nonfinite,
                                              int(chunk_steps))
    if bad is not None:
        scene = dataclasses.replace(scene, duration=max(bad, 1) * scene.dt)
        steps = {k: v[:max(bad, 1)] for k, v in steps.items()}
    if bad is not None:
        with np.errstate(all="ignore"):
            arrays = _finite_frames(_motion_arrays(scene, world, steps, fps))
        arrays["incomplete"] = True
        arrays["nonfinite_step"] = int(bad)
    else:
        arrays = _motion_arrays(scene, world, steps, fps)
    arrays.update(_static_arrays(scene))
    motion_path, preview_path = _write_outputs(out_dir, scene, world.info, arrays, fps,
                                               preview, preview_size, progress, camera)
    return _run_summary(out_dir, motion_path, preview_path, scene, arrays, fps, sim_s,
                        compile_s, steps, bad)


def _run_summary(out_dir, motion_path, preview_path, scene: Scene, arrays: dict, fps: float,
                 sim_s: float, compile_s: float, steps: dict, bad) -> dict:
    """The summary dict of `simulate_scene`; `steps` holds the per-step "penetration",
    "impact" and "residual" (or only their maxima)."""
    n_steps = scene.n_steps
    return {
        "out_dir": str(out_dir), "motion": str(motion_path),
        "preview": None if preview_path is None else str(preview_path),
        "body_model": scene.body, "frames": len(arrays["time"]), "fps": fps,
        "steps": n_steps, "duration_s": n_steps * scene.dt, "sim_s": sim_s,
        "compile_s": compile_s, "steps_per_s": n_steps / max(sim_s, 1e-9),
        "max_penetration_m": float(np.max(steps["penetration"])),
        "max_impact_speed": float(np.max(steps["impact"])),
        "max_residual": float(np.max(steps["residual"])),
        "final_com": [float(v) for v in arrays["com"][-1]],
        "incomplete": bad,
    }


def _simulate_streamed(scene: Scene, world, pol, out_dir: Path, fps: float, progress: bool,
                       preview: bool, preview_size, stop_on_nonfinite: bool,
                       chunk_steps: int, camera: str) -> dict:
    """`simulate_scene` with the frames streamed to disk (module docstring): each chunk's
    frames are computed as it arrives and appended to raw files of a temporary folder
    beside DIR, assembled into motion.npz at the end."""
    import shutil
    import tempfile

    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.frames-", dir=parent))
    try:
        sink = _FrameSink(scene, world, fps, tmp, stop_on_nonfinite)
        peaks, sim_s, compile_s, bad = _run_steps(scene, world, progress, pol,
                                                  stop_on_nonfinite, chunk_steps, sink.add)
        try:
            arrays = sink.finish(bad)
        finally:
            sink.close()
        arrays.update(_static_arrays(scene))
        if bad is not None:
            arrays["incomplete"] = True
            arrays["nonfinite_step"] = int(bad)
            scene = dataclasses.replace(scene, duration=max(bad, 1) * scene.dt)
        stride = max(1, int(math.ceil(fps / MAX_PREVIEW_FPS - 1e-6)))
        n_preview = -(-len(arrays["time"]) // stride)
        if preview and n_preview > MAX_PREVIEW_FRAMES:
            print(f"{out_dir / 'preview.mp4'}: not written: {n_preview} frames, more than "
                  f"{MAX_PREVIEW_FRAMES} (export a part of the motion instead)",
                  file=sys.stderr, flush=True)
            preview = False
        motion_path, preview_path = _write_outputs(out_dir, scene, world.info, arrays, fps,
                                                   preview, preview_size, progress, camera,
                                                   write=_write_npz)
        return {**_run_summary(out_dir, motion_path, preview_path, scene, arrays, fps,
                               sim_s, compile_s, peaks, bad), "streamed": True}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class _FrameSink:
    """Turns each chunk of per-step outputs into its frames (:func:`_frame_arrays`),
    validates them (``io.motion.validate_motion``) and appends them to raw files of
    ``directory``, one per key (plain writes: the pages go to the page cache, not into the
    process); holds no more than one chunk's frames. :meth:`finish` maps the files
    read-only."""

    def __init__(self, scene: Scene, world, fps: float, directory: Path,
                 stop_on_nonfinite: bool):
        self.scene, self.world, self.fps, self.dir = scene, world, fps, directory
        self.n_steps = scene.n_steps
        self.n_frames = int(math.floor(self.n_steps * scene.dt * fps + 1e-6)) + 1
        self.kin = _kinematics_fn(world)
        self.lenient = stop_on_nonfinite
        self.files: dict = {}  # key -> (open file, dtype, shape of a frame)
        self.count = 0  # frames written
        self.stopped = False  # a non-finite frame of an incomplete run: no more frames
        self.last = None  # (state index, xpos, xquat, reports) of the last state seen
        self.head = {"fps": fps, "body_model": scene.body, **_static_arrays(scene)}

    def _state_of(self, i: np.ndarray, n_steps: int) -> np.ndarray:
        return np.clip(np.rint(i / (self.fps * self.scene.dt)).astype(int), 0, n_steps)

    def add(self, done: int, out: dict) -> None:
        take = len(out["xpos"])
        if take == 0 or self.stopped:
            return
        lo, hi = (0 if done == 0 else done + 1), done + take
        rate = self.fps * self.scene.dt
        i0 = max(0, int(math.floor((lo - 1) * rate)) - 1)
        i1 = min(self.n_frames - 1, int(math.ceil((hi + 1) * rate)) + 1)
        cand = np.arange(i0, i1 + 1)
        sidx = self._state_of(cand, self.n_steps)
        sidx = sidx[(sidx >= lo) & (sidx <= hi)]
        j = np.maximum(sidx - 1 - done, 0)  # state s > 0 is step s - 1's; state 0: step 0's
        s0 = self.world.state
        xpos = np.asarray(out["xpos"])[j].astype(np.float64)
        xquat = np.asarray(out["xquat"])[j].astype(np.float64)
        first = sidx == 0
        xpos[first] = np.asarray(s0.xpos, np.float64)
        xquat[first] = np.asarray(s0.xquat, np.float64)
        reports = {k: np.asarray(v)[j] for k, v in out.items() if k not in ("xpos", "xquat")}
        last = take - 1
        self.last = (hi, np.asarray(out["xpos"])[last:].astype(np.float64),
                     np.asarray(out["xquat"])[last:].astype(np.float64),
                     {k: np.asarray(v)[last:] for k, v in out.items()
                      if k not in ("xpos", "xquat")})
        if len(sidx):
            self._write(sidx, xpos, xquat, reports)

    def _write(self, sidx, xpos, xquat, reports) -> None:
        from physcap_jax.io.motion import validate_motion

        with np.errstate(all="ignore" if self.lenient else "warn"):
            frames = _frame_arrays(self.scene, self.world, sidx, xpos, xquat, reports,
                                   self.kin)
        if self.lenient:  # an incomplete run: the frames before the first non-finite one
            n = len(sidx)
            keep = n
            for v in frames.values():
                if v.dtype.kind == "f":
                    bad = ~np.isfinite(v.reshape(n, -1)).all(-1)
                    if bad.any():
                        keep = min(keep, int(np.argmax(bad)))
            if self.count == 0:
                keep = max(keep, 1)
            if keep < n:
                self.stopped = True
                frames = {k: v[:keep] for k, v in frames.items()}
            if keep == 0:
                return
        frames = {k: v for k, v in validate_motion({**self.head, **frames},
                                                   self.scene.source).items()
                  if k in frames}
        if not self.files:
            for k, v in frames.items():
                self.files[k] = (open(self.dir / f"{k}.bin", "wb"), v.dtype, v.shape[1:])
        n = len(frames["time"])
        for k, v in frames.items():
            f, dtype, shape = self.files[k]
            if v.dtype != dtype or v.shape[1:] != shape:  # validate_motion normalises
                raise ValueError(f"{self.scene.source}: {k}: frames of another type")
            f.write(np.ascontiguousarray(v).tobytes())
        self.count += n

    def finish(self, bad: int | None) -> dict:
        """The frames written (mapped read-only), with an incomplete run's frames completed as
        `simulate_scene` gathers them (frames up to its last finite state)."""
        if bad is not None and not self.stopped and self.last is not None:
            n_steps = max(bad, 1)
            n_frames = int(math.floor(n_steps * self.scene.dt * self.fps + 1e-6)) + 1
            if self.count < n_frames:  # frames past the last state map onto it
                extra = n_frames - self.count
                s, xpos, xquat, rep = self.last
                self._write(np.full(extra, min(s, n_steps)), np.repeat(xpos, extra, 0),
                            np.repeat(xquat, extra, 0),
                            {k: np.repeat(v, extra, 0) for k, v in rep.items()})
        out = dict(self.head)
        for k, (f, dtype, shape) in self.files.items():
            f.close()
            full = (self.count,) + shape
            if self.count * int(np.prod(shape, dtype=np.int64)) == 0:
                out[k] = np.zeros(full, dtype)  # nothing to map (e.g. joints (T, 0, 3))
            else:
                out[k] = np.memmap(f.name, dtype=dtype, mode="r", shape=full)
        return out

    def close(self) -> None:
        for f, _, _ in self.files.values():
            f.close()


def _write_npz(path, arrays: dict) -> None:
    """motion.npz from arrays that may be memory-mapped (validated chunk by chunk as they
    were written), in the layout of ``np.savez_compressed`` (a deflated zip of .npy
    members), each array copied in pieces of at most :data:`WRITE_BYTES`: the memory it
    takes does not grow with the arrays."""
    import zipfile

    fmt = np.lib.format
    with open(path, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED,
                                                allowZip64=True) as zf:
        for k, v in arrays.items():
            a = np.str_(v) if isinstance(v, str) else np.asanyarray(v)
            if isinstance(v, float):
                a = np.float64(v)
            with zf.open(f"{k}.npy", "w", force_zip64=True) as m:
                if a.ndim == 0 or a.dtype.hasobject:
                    fmt.write_array(m, np.asarray(a), allow_pickle=False)
                    continue
                head = fmt.header_data_from_array_1_0(a)
                try:
                    fmt.write_array_header_1_0(m, head)
                except ValueError:  # a header beyond format 1.0's 64 KiB
                    fmt.write_array_header_2_0(m, head)
                row = max(1, a[:1].nbytes)
                step = max(1, WRITE_BYTES // row) * row
                if isinstance(a, np.memmap) and a.filename and a.offset == 0:
                    # read the file itself rather than through the mapping, whose pages
                    # would count in the process's memory
                    with open(a.filename, "rb") as src:
                        left = a.nbytes
                        while left > 0:
                            piece = src.read(min(step, left))
                            if not piece:
                                raise OSError(f"{a.filename}: shorter than its frames")
                            m.write(piece)
                            left -= len(piece)
                    continue
                rows = step // row
                for i in range(0, len(a), rows):
                    m.write(np.ascontiguousarray(a[i:i + rows]).tobytes())


def _finite_frames(arrays: dict) -> dict:
    """The frames before the first one with a non-finite value in any per-frame array
    (at least frame 0): an incomplete run's last steps can be finite in the state but
    overflow in what is derived from it (markers, pose angles)."""
    n = len(arrays["time"])
    keep = n
    for v in arrays.values():
        if isinstance(v, np.ndarray) and v.ndim and len(v) == n and v.dtype.kind == "f":
            bad = ~np.isfinite(v.reshape(n, -1)).all(-1)
            if bad.any():
                keep = min(keep, int(np.argmax(bad)))
    keep = max(keep, 1)
    return {k: (v[:keep] if isinstance(v, np.ndarray) and v.ndim and len(v) == n else v)
            for k, v in arrays.items()}


def _check_controller_scene(scene: Scene, cf) -> None:
    """A controller brings its own body, scale and step: the scene must agree."""
    for key in ("body", "height", "mass", "dt"):
        a, b = getattr(scene, key), getattr(cf, key)
        if a != b and not (isinstance(a, float) and abs(a - b) <= 1e-9 * max(1.0, abs(b))):
            raise ValueError(f"{scene.source}: {key}: {a!r} differs from the controller's "
                             f"{b!r} ({cf.source}); set {key}: {b!r} in the scene")


def _controlled_world(scene: Scene, cf):
    """(World, (structure, params, policy state, info)) of a controller in the scene's
    world: the controller's body and initial pose, the scene's environment, objects,
    pushes and attachments, the root-orientation rows on (thesis eq. 5.7)."""
    from physcap_jax.app.controller import controller_from_file, controller_world
    from physcap_jax.control.policy import initial_policy_state, initial_world_state
    from physcap_jax.sim.model import hold_control
    from physcap_jax.sim.setup import World
    from physcap_jax.sim.step import zero_info

    cf = dataclasses.replace(cf, environment=scene.environment, objects=scene.objects,
                             pushes=scene.pushes, attachments=scene.attachments)
    model, info = controller_world(cf)
    structure, params = controller_from_file(cf, info)
    state = initial_world_state(model, info, params)
    ps = initial_policy_state(structure, model, state)
    ps = eqx.tree_at(lambda p: p.index, ps, jnp.asarray(cf.initial_state, jnp.int32))
    ctrl = hold_control(model, params.q0[6:], gamma=params.gamma)  # unused by the steps
    world = World(model, info, state, ctrl, np.asarray(cf.q0))
    return world, (structure, params, ps, zero_info(model))


def _scene_world(scene: Scene, body):
    """The scene's world (:class:`physcap_jax.sim.setup.World`): its initial pose (the
    rest pose standing on the ground unless ``initial.q``) and its controller (hold
    motors on the initial joint angles, or passive)."""
    from physcap_jax.sim.model import SolverOptions, build_model
    from physcap_jax.sim.setup import start_world

    src = scene.source
    try:
        model, info = build_model(body, scene.environment, scene.objects, scene.pushes,
                                  dt=scene.dt, options=SolverOptions(object_contacts=True),
                                  attachments=scene.attachments)
    except ValueError as e:
        raise ValueError(f"{src}: {e}") from None
    ctl = scene.controller
    try:
        return start_world(model, info, q=scene.initial.q, hold=ctl.type == "hold",
                           alpha=ctl.alpha, softness=ctl.softness, gamma=ctl.gamma)
    except ValueError as e:
        raise ValueError(f"{src}: initial: {e}") from None


def _run_steps(scene: Scene, world, progress: bool, pol=None, stop_on_nonfinite=False,
               chunk_steps: int = CHUNK_STEPS, on_chunk=None):
    """Steps the world for ``scene.n_steps`` steps in compiled chunks of `chunk_steps`,
    driven by its hold/passive control or by the controller `pol` = (structure, params,
    policy state, last StepInfo).

    Args:
        on_chunk: None: gather the per-step outputs; else ``on_chunk(done, out)`` gets each
            chunk's outputs (steps done .. done + len - 1, on the host; an incomplete run's
            last chunk ends at its first non-finite step) and nothing is gathered.

    Returns:
        (per-step outputs of :func:`_make_chunk`, each (n_steps, ...), or with `on_chunk`
        only the maxima of "penetration", "impact" and "residual" (each (1,)); wall seconds
        stepping; seconds compiling; the first non-finite step with
        `stop_on_nonfinite`, else None).

    Raises:
        FloatingPointError: At the first non-finite step (without `stop_on_nonfinite`).
    """
    from tqdm import tqdm

    from physcap_jax.app.progress import Compiling
    from physcap_jax.sim.step import check_finite

    model, ctrl = world.model, world.ctrl
    n_steps = scene.n_steps
    off_step = n_steps + 1
    if scene.controller.passive_after is not None:
        off_step = int(math.ceil(scene.controller.passive_after / scene.dt - 1e-6))
    chunk_len = min(int(chunk_steps), n_steps)
    chunk = _make_chunk(chunk_len, None if pol is None else pol[0])
    carry = None if pol is None else pol[1:]
    t0 = time.perf_counter()
    start_arg = jnp.asarray(0, jnp.int32)
    with Compiling("the simulator", enabled=progress):
        compiled = chunk.lower(model, world.state, ctrl, start_arg, start_arg, carry).compile()
    compile_s = time.perf_counter() - t0
    bad = None
    pieces: list[dict] = []
    peaks: dict[str, float] = {}
    state = world.state
    t0 = time.perf_counter()
    with tqdm(total=n_steps, desc="simulate", unit="step", disable=not progress,
              leave=False) as bar:
        done = 0
        while done < n_steps:
            (state, carry), out = compiled(model, state, ctrl, jnp.asarray(done, jnp.int32),
                                           jnp.asarray(off_step, jnp.int32), carry)
            out = jax.device_get(out)
            take = min(chunk_len, n_steps - done)
            out = {k: v[:take] for k, v in out.items()}
            if stop_on_nonfinite and out["nonfinite"].any():
                bad = done + int(np.argmax(out["nonfinite"]))
                bar.write(f"{scene.source}: the simulation turned non-finite at step {bad} "
                          f"(t = {bad * scene.dt:.3f} s); keeping what came before it",
                          file=sys.stderr)
            elif out["nonfinite"].any():
                flags = np.concatenate([np.zeros(done, bool), out["nonfinite"]])
                check_finite(flags, f"{scene.source}: simulation")  # raises
            if on_chunk is None:
                pieces.append(out)
            else:
                keep = take if bad is None else max(bad, 1) - done  # as gathered below
                for k in ("penetration", "impact", "residual"):
                    if keep > 0:
                        peaks[k] = max(peaks.get(k, -np.inf), float(np.max(out[k][:keep])))
                on_chunk(done, {k: v[:keep] for k, v in out.items()})
            if bad is not None:
                break
            done += take
            bar.update(take)
    sim_s = time.perf_counter() - t0
    if on_chunk is not None:
        return ({k: np.array([peaks.get(k, 0.0)]) for k in ("penetration", "impact",
                                                             "residual")},
                sim_s, compile_s, bad)
    steps = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
    return steps, sim_s, compile_s, bad


def _per_state(a: np.ndarray) -> np.ndarray:
    """Per-step reports (n_steps, ...) -> per-state (n_steps + 1, ...): step k's report
    belongs to state k + 1; state 0 takes step 0's."""
    return np.concatenate([a[:1], a])


def _motion_arrays(scene: Scene, world, steps: dict, fps: float) -> dict:
    """The motion.npz arrays (module docstring) at the output rate ``fps``."""
    s0 = world.state
    xpos = np.concatenate([np.asarray(s0.xpos)[None], steps["xpos"]]).astype(np.float64)
    xquat = np.concatenate([np.asarray(s0.xquat)[None], steps["xquat"]]).astype(np.float64)
    idx = _frame_steps(scene.n_steps, scene.dt, fps)
    reports = {k: _per_state(v)[idx] for k, v in steps.items() if k not in ("xpos", "xquat")}
    arrays = {"fps": fps, "body_model": scene.body}
    arrays.update(_frame_arrays(scene, world, idx, xpos[idx], xquat[idx], reports,
                                _kinematics_fn(world)))
    return arrays


def _frame_arrays(scene: Scene, world, idx: np.ndarray, sim_pos: np.ndarray,
                  quat: np.ndarray, reports: dict, kinematics) -> dict:
    """The per-frame arrays of motion.npz for frames at the states ``idx`` (F,): their
    simulated body positions (F, nb, 3) and orientations (F, nb, 4) (float64) and the
    per-step reports of the steps that led to them (:func:`_per_state`); ``kinematics``
    from :func:`_kinematics_fn`. Frame by frame: the same numbers for any grouping of the
    frames (gathered in memory or streamed in chunks)."""
    from physcap_jax.sim.model import part_positions

    nchar = world.model.topo.nchar
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    pos = part_positions(world.info, sim_pos, quat)  # the parts' own centres of mass
    arrays = {"time": idx * scene.dt,
              "body_pos": pos[:, :nchar], "body_quat": quat[:, :nchar],
              "objects_pos": pos[:, nchar:], "objects_quat": quat[:, nchar:],
              "contact": reports["supported"].astype(bool),
              "penetration": reports["penetration"].astype(np.float64)}
    masses = np.asarray(world.model.body_mass, np.float64)
    if world.info.kin is None:
        T = len(idx)
        arrays["joints"] = np.zeros((T, 0, 3))
        arrays["q"] = np.zeros((T, 0))
        m = masses[nchar:]
        arrays["com"] = np.einsum("b,tbi->ti", m, arrays["objects_pos"]) / m.sum()
        return arrays
    arrays["joints"], arrays["q"] = kinematics(arrays["body_pos"], arrays["body_quat"])
    m = masses[:nchar]  # with the attachments merged into their parts
    arrays["com"] = np.einsum("b,tbi->ti", m, sim_pos[:, :nchar]) / m.sum()
    for key in ("grf", "grf_normal", "torque"):
        arrays[key] = reports[key].astype(np.float64)
    for key in ("controller_state", "stance"):  # the state-space controller's
        if key in reports:
            arrays[key] = reports[key].astype(np.int32)
    if "root_torque" in reports:
        arrays["root_torque"] = reports["root_torque"].astype(np.float64)
    return arrays


def _kinematics_fn(world):
    """(body_pos (F, B, 3), body_quat (F, B, 4)) -> (joints (F, 15, 3), q (F, ndof)),
    float64, of the body model without its attachments: compiled once, run on batches of
    :data:`KIN_BATCH` frames (the last padded), so a frame's numbers do not depend on how
    many frames come with it."""
    if world.info.kin is None:
        return None
    from physcap_jax.body.kinematics import Kinematics

    kin = world.info.kin if not world.info.attachments else Kinematics(world.info.base_body)
    both = jax.jit(jax.vmap(lambda x, q: (kin.markers(x, q), kin.inverse(x, q))))

    def run(pos, quat):
        n = len(pos)
        joints, qs = [], []
        for i in range(0, n, KIN_BATCH):
            p, r = pos[i:i + KIN_BATCH], quat[i:i + KIN_BATCH]
            pad = KIN_BATCH - len(p)
            if pad:
                p = np.concatenate([p, np.repeat(p[-1:], pad, 0)])
                r = np.concatenate([r, np.repeat(r[-1:], pad, 0)])
            j, q = both(jnp.asarray(p, jnp.float32), jnp.asarray(r, jnp.float32))
            joints.append(np.asarray(j, np.float64)[:KIN_BATCH - pad])
            qs.append(np.asarray(q, np.float64)[:KIN_BATCH - pad])
        return np.concatenate(joints), np.concatenate(qs)

    return run


def environment_arrays(env) -> dict:
    """``env_planes`` (P, 4) (unit normal, offset of each ground plane dot(n, x) = offset)
    and ``env_boxes`` (K, 9) (centre, full size, rpy of each static box) of an
    ``io.scene.Environment``: the motion.npz keys of the static world."""
    planes = np.zeros((0, 4))
    if env.ground is not None:
        n = np.asarray(env.ground.normal, np.float64)
        norm = np.linalg.norm(n)
        planes = np.concatenate([n / norm, [float(env.ground.offset) / norm]])[None]
    boxes = np.array([[*b.center, *b.size, *b.rpy] for b in env.boxes],
                     np.float64).reshape(-1, 9)
    return {"env_planes": planes, "env_boxes": boxes}


def _static_arrays(scene: Scene) -> dict:
    """The motion.npz keys that are not per frame: the environment, the subject's height
    and mass."""
    out = environment_arrays(scene.environment)
    if scene.body != "none":
        out["height"] = float(scene.height)
        out["mass"] = float(scene.mass)
    return out


def _write_outputs(out_dir: Path, scene: Scene, info, arrays: dict, fps: float,
                   preview: bool, preview_size, progress: bool, camera: str = "follow",
                   write=None):
    """Writes DIR/preview.mp4 (when ``preview``), then renames DIR/motion.npz into place
    (both atomic); on failure removes DIR again if it was created here and is empty.
    ``write(path, arrays)`` writes motion.npz (default: ``io.motion.save_motion``, which
    validates). Returns (motion path, preview path or None)."""
    from physcap_jax.io.atomic import atomic_path
    from physcap_jax.io.motion import save_motion

    motion_path = out_dir / "motion.npz"
    preview_path = out_dir / "preview.mp4" if preview else None
    created = not out_dir.exists()
    try:
        with atomic_path(motion_path) as tmp:
            if write is None:
                save_motion(tmp, **arrays)
            else:
                write(tmp, arrays)
            if preview:
                _render(preview_path, scene, info, arrays, fps, preview_size, progress,
                        camera)
    except BaseException:
        if created:
            try:
                out_dir.rmdir()  # only if we made it and nothing else is in it
            except OSError:
                pass
        raise
    return motion_path, preview_path


def _render(path, scene, info, arrays, fps, size, progress, camera="follow"):
    from tqdm import tqdm

    from physcap_jax.app.preview import render_preview

    nchar = arrays["body_pos"].shape[1]
    stride = max(1, int(math.ceil(fps / MAX_PREVIEW_FPS - 1e-6)))
    sl = slice(None, None, stride)
    g = dict(info.geoms)
    char = g["body"] < nchar
    if info.com_offset is not None:  # relative to the parts' own centres of mass (body_pos)
        g["pos"] = g["pos"] - info.com_offset[g["body"]]
    geoms = {k: v[char] for k, v in g.items()}
    objects = None
    if arrays["objects_pos"].shape[1]:
        og = {k: v[~char] for k, v in g.items()}
        og["body"] = og["body"] - nchar
        objects = {"pos": arrays["objects_pos"][sl], "quat": arrays["objects_quat"][sl],
                   "geoms": og}
    mode = camera
    camera = (_camera_for(arrays["body_pos"], arrays["objects_pos"], arrays["com"], size)
              if mode == "fixed" else None)  # "follow": render_preview's follow view
    n = len(arrays["body_pos"][sl])
    with tqdm(total=n, desc="preview", unit="frame", disable=not progress, leave=False) as bar:
        render_preview(path, arrays["body_pos"][sl], arrays["body_quat"][sl], geoms,
                       scene.environment, fps / stride, camera=camera, size=size,
                       objects=objects, contact=arrays["contact"][sl],
                       title=f"{Path(scene.source).name}", camera_mode=mode,
                       follow=arrays["com"][sl], progress=partial(_bar_to, bar))


def _bar_to(bar, done, total):
    bar.update(done - bar.n)


# --------------------------------------------------------------------------- demo


def demo_scene_path() -> Path:
    """Path of the bundled demo scene (package data physcap_jax/configs/demo.yaml)."""
    return Path(str(resources.files("physcap_jax") / "configs" / DEMO_SCENE))


def run_demo(out_dir, quick: bool = False, progress: bool = True,
             camera: str = "follow") -> dict:
    """Simulates the bundled demo scene into ``out_dir`` (motion.npz, preview.mp4) and
    writes the scene used as ``out_dir/scene.yaml``; returns :func:`simulate_scene`'s
    summary. ``quick`` shortens it to :data:`DEMO_QUICK_DURATION` seconds; ``camera``:
    the preview camera ("follow" or "fixed")."""
    import dataclasses

    import yaml

    from physcap_jax.io.atomic import atomic_write_text
    from physcap_jax.io.scene import load_scene

    scene = load_scene(demo_scene_path())
    if quick:
        scene = dataclasses.replace(scene, duration=min(scene.duration, DEMO_QUICK_DURATION))
    r = simulate_scene(scene, out_dir, fps=None, progress=progress, preview=True,
                       camera=camera)
    atomic_write_text(Path(out_dir) / "scene.yaml",
                      yaml.safe_dump(scene.to_dict(), sort_keys=False))
    return r
