"""`physcap capture --mocap CLIP --out DIR` and `physcap capture CAPTURE --out DIR`:
controller capture from a motion-capture clip or from the silhouettes of a capture
directory (thesis ch. 5; `inference.capture`).

1. The clip (BVH, or AMC with its ASF) is retargeted onto the body model
   (`mocap.retarget.retarget_clip`: per-part scale, calibrated markers, the floor height).
   The controller's world is the clip's: its ground plane at the clip's floor height, the
   subject's scaled body (`body_scale`, `marker_offsets` in controller.json), so the
   simulated markers compare with the clip's frame by frame.
2. Incremental optimisation (Algorithm 5) over stages of `stage_frames` frames,
   checkpointed after every stage (DIR/capture.ckpt, written atomically; `resume`
   continues after the last finished stage).
3. Refinement (Algorithm 6): time transitions near foot-contact events become contact
   transitions; a loop back to a matching earlier state; each kept when E' < E (1 + 15 %).
4. Outputs: DIR/controller.json (replayable alone), DIR/motion.npz and preview.mp4 (the
   controller replayed by `physcap replay`'s code, so `physcap replay
   DIR/controller.json --seconds S --fps F` writes the same motion), DIR/capture.json
   (structure found, objective terms per stage, timings, errors), DIR/objective.png and
   DIR/plot.png (joint angles, contacts and ground reaction force over time, as
   `physcap plot`), DIR/overlay.mp4 (the input against the replayed motion: silhouettes
   with the simulated outline per view, or the clip's markers and the simulated ones
   from the side).

A capture directory gives the body and the initial pose from init.json; `prior` makes
the state targets PCA coefficients of a pose space (`load_prior`).
"""

from __future__ import annotations

import hashlib
import json
import pickle
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physcap_jax.io.controller import json_ready

__all__ = ["CHECKPOINT", "capture_images", "capture_mocap", "frame_range", "load_prior"]

CHECKPOINT = "capture.ckpt"
_CKPT_FORMAT = "physcap-capture-checkpoint/1"
SIM_RATE = 120.0


def frame_range(text: str | None, n: int) -> tuple[int, int]:
    """`app.track.parse_frames` ("A:B" within n frames) with at least 2 frames."""
    from physcap_jax.app.track import parse_frames

    a, b = parse_frames(text, n)
    if b - a < 2:
        raise ValueError(f"--frames {text!r}: need at least 2 frames")
    return a, b


def _digest(*arrays) -> str:
    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, np.float64)).tobytes())
    return h.hexdigest()


def _load_checkpoint(path: Path, key: dict):
    """The CaptureState of a checkpoint made with the same inputs and settings
    (ValueError with the reason otherwise)."""
    try:
        with open(path, "rb") as f:
            d = pickle.load(f)
    except Exception as e:  # noqa: BLE001 - any unreadable file is refused the same way
        raise ValueError(f"{path}: not a capture checkpoint ({type(e).__name__})") from None
    if not isinstance(d, dict) or d.get("format") != _CKPT_FORMAT:
        raise ValueError(f"{path}: not a capture checkpoint of this version")
    for k, v in key.items():
        if d.get("key", {}).get(k) != v:
            raise ValueError(f"{path}: made for another {k} (refusing to resume)")
    return d["state"]


def _save_checkpoint(path: Path, key: dict, state) -> None:
    from physcap_jax.io.atomic import atomic_write_bytes

    atomic_write_bytes(path, pickle.dumps({"format": _CKPT_FORMAT, "key": key,
                                           "state": state}))


@dataclass(eq=False)
class _Subject:
    """What a capture needs from its input, mocap or silhouettes."""

    kind: str  # "mocap" | "images"
    source: Path
    frames: tuple  # (A, B) of the input
    fps: float
    body: object  # the subject's scaled body model (with calibrated markers)
    body_scale: np.ndarray  # (B, 3) relative to the height-scaled model
    q0: np.ndarray
    qdot0: np.ndarray
    ground: float  # floor height (m)
    ref: np.ndarray  # frames 1 .. T - 1: part markers (T-1, 3 nchar, 3) or masks
    truth: np.ndarray | None  # (T, 15, 3) markers to report errors against
    q_ref: np.ndarray | None  # (T, ndof) reference poses (mocap): initial state targets
    retargeted: np.ndarray | None  # (T, 15, 3) the retargeted clip's own markers
    digest: str
    prep_s: float = 0.0
    info: dict = field(default_factory=dict)
    rast: object = None
    cams: object = None
    cam_list: tuple = ()  # the Camera of each view at the capture's image size

    @property
    def n_frames(self) -> int:
        return int(self.ref.shape[0]) + 1


def _open_output(out_dir, settings, resume: bool, prior: str | None = None):
    from physcap_jax.inference.capture import CaptureSettings

    s = settings or CaptureSettings()
    s.check()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: --out exists and is not a directory")
    ckpt = out / CHECKPOINT
    if prior == "auto":
        if resume and not (out / AUTO_DIR).is_dir():
            raise ValueError(f"{out / AUTO_DIR}: --resume: no --prior auto run to resume")
    elif resume and not ckpt.exists():
        raise ValueError(f"{ckpt}: --resume: no checkpoint to resume from")
    return s, out, ckpt


def capture_mocap(clip_path, out_dir, frames: str | None = None, settings=None,
                  resume: bool = False, progress: bool = True, preview: bool = True,
                  asf=None, prior: str | None = None) -> dict:
    """Capture a controller from a mocap clip into `out_dir`; returns the summary dict
    (also written to DIR/capture.json).

    Raises:
        ValueError: bad input (one line naming the file or option), before any output.
    """
    s, out, ckpt = _open_output(out_dir, settings, resume, prior)
    space = load_prior(prior, progress)
    from physcap_jax.mocap.load import load_clip

    clip = load_clip(clip_path, asf=asf)
    a, b = frame_range(frames, clip.n_frames)
    clip = clip.frames(a, b)
    fps = float(clip.fps)
    t_start = time.perf_counter()
    if progress:
        print(f"capture: retargeting {Path(clip_path).name} ({b - a} frames at {fps:g} fps)",
              file=sys.stderr, flush=True)
    from physcap_jax.inference.capture_objective import part_markers_np
    from physcap_jax.mocap.retarget import retarget_clip

    res = retarget_clip(clip)
    nchar = res.body.nbody
    sub = _Subject(
        "mocap", Path(clip_path), (a, b), fps, res.body, np.asarray(res.body_scale),
        np.asarray(res.q[0], float), np.asarray(res.qdot[0], float),
        float(res.info.get("contact_params", (0.0,))[0]),
        part_markers_np(res.body_pos[1:], res.body_quat[1:], nchar), np.asarray(res.target),
        np.asarray(res.q, float), np.asarray(res.joints), _digest(res.target),
        time.perf_counter() - t_start,
        {"retarget_marker_error_mm": 1000.0 * float(res.marker_error.mean())})
    return _run(sub, s, out, ckpt, resume, progress, preview, space)


def capture_images(capture_dir, out_dir, frames: str | None = None, settings=None,
                   resume: bool = False, progress: bool = True, preview: bool = True,
                   views: str | None = None, image_width: int | None = 80,
                   prior: str | None = None) -> dict:
    """Capture a controller from the silhouettes of a capture directory (SPEC: masks,
    cameras, init.json; truth.npz optional, for the reported errors) into `out_dir`.

    The subject's body and initial pose come from init.json (`inference.tracker.
    subject_from_init`); the initial velocity starts at 0 (Algorithm 4, line 3); the
    ground is z = 0. Masks wider than `image_width` are area-averaged down to it.
    """
    s, out, ckpt = _open_output(out_dir, settings, resume, prior)
    if s.new_state_target == "reference":
        raise ValueError("--new-state-target reference: silhouettes have no reference "
                         "poses (mocap input only); give previous or auto")
    space = load_prior(prior, progress)
    from physcap_jax.app.track import parse_views, prepare_masks, truth_for
    from physcap_jax.io.capture import load_capture

    try:
        cap = load_capture(capture_dir)
    except FileNotFoundError as e:
        if "init.json" not in str(e):
            raise
        raise FileNotFoundError(
            f"{Path(capture_dir) / 'init.json'}: file not found; capture needs the rough "
            "first-frame pose: write {\"joints\": [[x, y, z] x 15]} (docs/formats.md "
            "marker order), e.g. with physcap silhouettes --init-joints, or physcap "
            "render, which writes it from the motion's first frame") from None
    vsel = parse_views(views, cap.n_views)
    lo, hi = frame_range(frames, cap.n_frames)
    truth = truth_for(cap, lo, hi)
    if lo != 0 and truth is None:
        raise ValueError(f"--frames {frames}: init.json is the pose of frame 0; starting "
                         "later needs truth.npz (its markers at frame A) or --frames 0:B")
    init = cap.init_joints if lo == 0 else truth[0]
    t_start = time.perf_counter()
    from physcap_jax.inference.tracker import subject_from_init
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    body, q0, fit, body_scale = subject_from_init(init, cap.fps, "vondrak18")
    masks, cams = prepare_masks(cap.masks[vsel][:, lo:hi], [cap.cameras[v] for v in vsel],
                                image_width)
    sub = _Subject(
        "images", Path(capture_dir), (lo, hi), float(cap.fps), body,
        np.asarray(body_scale), np.asarray(q0, float), np.zeros_like(np.asarray(q0, float)),
        0.0, np.asarray(masks[1:], np.float32), truth, None, None, _digest(masks),
        time.perf_counter() - t_start,
        {"init_fit_error_mm": 1000.0 * float(fit), "views": vsel,
         "image_size": [int(masks.shape[-1]), int(masks.shape[-2])]},
        Rasterizer(body), stack_cameras(list(cams)), tuple(cams))
    return _run(sub, s, out, ckpt, resume, progress, preview, space)


def _world(sub: _Subject, steps: int):
    """The capture world: (WorldSpec, marker offsets (15, 3))."""
    from physcap_jax.app.controller import WorldSpec
    from physcap_jax.io.scene import Environment, Ground

    body = sub.body
    env = Environment(ground=Ground(offset=sub.ground))
    world = WorldSpec(body=body.name, height=float(body.height),
                      mass=float(body.total_mass), dt=1.0 / (sub.fps * steps),
                      environment=env)
    return world, np.array([o for _, o in body.markers], float)


def load_prior(prior: str | None, progress: bool = False):
    """The PCA pose space of `prior`: None / "none" (joint-angle targets), the name of a
    bundled space (`mocap.bundled`: walk, jump), a space file written by
    `mocap.pca.save_space` (.npz; e.g. scripts/fit_priors.py), or comma-separated
    training clips (.bvh / .amc), retargeted onto vondrak18 and fitted here
    (`mocap.pca.fit_pca` of the joint angles q[6:], 95 % of the variance, box +-4 sigma).
    "auto" gives the list of (name, space) to try: none and every bundled space."""
    from physcap_jax.mocap.bundled import bundled_names, bundled_path

    if prior is None or prior == "none":
        return None
    if prior == "auto":
        return [("none", None)] + [(n, load_prior(n)) for n in bundled_names()]
    from physcap_jax.mocap import pca

    if prior in bundled_names():
        return pca.load_space(bundled_path(prior))

    if prior.endswith(".npz"):
        if not Path(prior).is_file():
            raise ValueError(f"{prior}: --prior: file not found")
        return pca.load_space(prior)
    clips = [c.strip() for c in prior.split(",") if c.strip()]
    for c in clips:
        if not Path(c).is_file():
            if len(clips) == 1 and not Path(c).suffix:
                raise ValueError(f"--prior {c}: not a bundled pose space (bundled: "
                                 f"{', '.join(bundled_names()) or 'none'}), a .npz file or "
                                 "training clips")
            raise ValueError(f"{c}: --prior: training clip not found")
    from physcap_jax.mocap.load import load_clip
    from physcap_jax.mocap.retarget import retarget_clip

    angles = []
    for c in clips:
        if progress:
            print(f"capture: prior: retargeting {Path(c).name}", file=sys.stderr, flush=True)
        res = retarget_clip(load_clip(c))
        angles.append(np.asarray(pca.pose_angles(res.q, "none")))
    return pca.fit_pca(np.concatenate(angles), name=",".join(Path(c).stem for c in clips),
                       root="none")


AUTO_DIR = "prior_auto"  # DIR/prior_auto/<name>/: the captures of --prior auto
_WINNER_FILES = ("controller.json", "motion.npz", "objective.png", "plot.png")


def _run(sub: _Subject, s, out: Path, ckpt: Path, resume: bool, progress: bool,
         preview: bool, space) -> dict:
    """One capture, or for `space` a list (--prior auto) one capture per pose space into
    DIR/prior_auto/<name>/ (each checkpointed; a finished one is not run again on
    --resume), the one with the lowest objective (its perturbed mean where the check
    ran) copied into DIR with the comparison in capture.json's `prior_auto`."""
    if not isinstance(space, list):
        return _capture(sub, s, out, ckpt, resume, progress, preview, space)
    import shutil

    tried, seconds = [], []
    for name, sp in space:
        d = out / AUTO_DIR / name
        if resume and (d / "capture.json").is_file() and not (d / CHECKPOINT).is_file():
            r = json.loads((d / "capture.json").read_text())
        else:
            if progress:
                print(f"capture: --prior auto: {name}", file=sys.stderr, flush=True)
            r = _capture(sub, s, d, d / CHECKPOINT, resume and (d / CHECKPOINT).is_file(),
                         progress, False, sp)
            (d / CHECKPOINT).unlink(missing_ok=True)  # finished: capture.json says so
        e = r.get("robust_energy")
        seconds.append(float(r.get("timings", {}).get("total_s", 0.0)))
        tried.append({"prior": name, "energy": r["objective"]["energy"],
                      "robust_energy": e, "score": e if e is not None else
                      r["objective"]["energy"], "structure": r["structure"],
                      "errors": r["errors"], "dir": str(d)})
    best = min(tried, key=lambda t: t["score"])
    src = Path(best["dir"])
    out.mkdir(parents=True, exist_ok=True)
    for f in _WINNER_FILES:
        shutil.copyfile(src / f, out / f)
    summary = json.loads((src / "capture.json").read_text())
    summary["prior_auto"] = {"chosen": best["prior"], "tried": tried}
    timings = summary.setdefault("timings", {})
    timings["chosen_total_s"] = timings.get("total_s")
    timings["total_s"] = float(sum(seconds))  # every capture of the comparison
    if preview:
        from physcap_jax.app.replay import replay
        from physcap_jax.io.atomic import atomic_path

        seconds = (sub.n_frames - 1) / sub.fps
        replay(out / "controller.json", out, seconds=seconds, fps=sub.fps, preview=True,
               progress=False)
        with np.load(out / "motion.npz", allow_pickle=False) as z:
            motion = {k: z[k] for k in z.files}
        with atomic_path(out / "overlay.mp4") as tmp:
            _overlay(tmp, sub, motion)
        summary["outputs"] = summary["outputs"][:3] + ["preview.mp4", "overlay.mp4"] \
            + summary["outputs"][3:]
    from physcap_jax.io.atomic import atomic_write_text

    atomic_write_text(out / "capture.json", json.dumps(json_ready(summary), indent=1) + "\n")
    return summary


def _capture(sub: _Subject, s, out: Path, ckpt: Path, resume: bool, progress: bool,
             preview: bool, space=None) -> dict:
    import dataclasses

    from physcap_jax.app.controller import controller_body, controller_file, controller_world
    from physcap_jax.control.params import default_params, make_structure
    from physcap_jax.inference.capture import (
        Problem,
        host_params,
        incremental,
        refine,
        trim,
    )

    fps = sub.fps
    steps = max(1, int(round(SIM_RATE / fps)))
    ts = s.stage_frames if s.stage_frames is not None else max(1, int(round(0.33 * fps)))
    s = dataclasses.replace(s, stage_frames=int(ts))
    world, offsets = _world(sub, steps)
    n_frames = sub.n_frames - 1  # frames simulated after the initial pose
    nst = -(-n_frames // s.stage_frames)
    m_max = s.max_states or max(2, nst)
    q0, qd0 = sub.q0, sub.qdot0
    if space is None:
        structure = make_structure(sub.body, ("time",) * m_max, stance="auto")
        params = default_params(structure, q0, alpha=0.1, softness=1e-4, duration=0.25,
                                qdot0=qd0)
        box, tscale = None, (0.1,) * structure.ntarget

        def encode(q):
            return np.asarray(q, float)[6:]
    else:
        from physcap_jax.control.params import pca_structure_fields
        from physcap_jax.mocap.pca import pose_angles

        if space.n_angles != len(pose_angles(q0, space.root)):
            raise ValueError(f"--prior: the pose space models {space.n_angles} angles, the "
                             f"body {len(pose_angles(q0, space.root))} (root {space.root!r})")
        structure = make_structure(sub.body, ("time",) * m_max, stance="auto",
                                   **pca_structure_fields(space))

        def encode(q):  # Algorithm 4, line 1: t = U^T (g(q) - b)
            return np.asarray(space.project(pose_angles(np.asarray(q, np.float32),
                                                        space.root)), float)

        params = default_params(structure, q0, target=encode(q0), alpha=0.1, softness=1e-4,
                                duration=0.25, qdot0=qd0, pca_basis=space.basis,
                                pca_mean=space.mean)
        box = (np.asarray(space.lo, float), np.asarray(space.hi, float))
        tscale = tuple(float(x) for x in np.asarray(space.sigma))
    hp = host_params(params)
    hp["root_target"][:] = [0.0, q0[4], q0[5]]
    cf0 = controller_file(structure, params, world, body_scale=sub.body_scale,
                          marker_offsets=offsets, source=str(out / "controller.json"))
    sim_body = controller_body(cf0)
    if not np.allclose([p.com for p in sim_body.parts], [p.com for p in sub.body.parts],
                       atol=1e-9):
        raise RuntimeError("capture: the controller file does not rebuild the subject's "
                           "body")
    model, info = controller_world(cf0)
    problem = Problem(model, info, sub.ref, steps, fps, s, target_box=box,
                      target_scale=tscale, rast=sub.rast, cams=sub.cams)
    key = {"input": sub.digest, "frames": list(sub.frames), "settings": repr(s),
           "prior": None if space is None else _digest(space.basis, space.mean)}
    out.mkdir(parents=True, exist_ok=True)
    state = _load_checkpoint(ckpt, key) if resume else None
    if progress and state is not None:
        print(f"capture: resuming after stage {state.stage} of {nst}", file=sys.stderr,
              flush=True)

    bar = _StageBar(nst, s.generations) if progress else None

    def on_stage(st):
        _save_checkpoint(ckpt, key, st)
        if bar:
            bar.stage_done(st)

    t0 = time.perf_counter()
    hint = None
    if sub.q_ref is not None and s.new_state_target in ("auto", "reference"):
        def hint(n):  # a new state aims at the reference pose where its window ends
            return encode(sub.q_ref[min(n, len(sub.q_ref) - 1)])
    state = incremental(problem, structure, hp, n_frames, state, on_stage,
                        bar.generation if bar else None, target_hint=hint)
    incr_s = time.perf_counter() - t0
    best = state.current
    refine_log = []
    seconds = n_frames / fps
    st_chain, p_chain = trim(best.structure, best.params, best.chain)
    more = (s.refine and best.chain >= 1) or s.grad_steps > 0  # what may change it
    motion = _replay(st_chain, p_chain, world, sub, offsets, out, seconds, fps,
                     preview and not more)
    chain_err = _errors(motion, sub)
    if s.refine and best.chain >= 1:
        t1 = time.perf_counter()
        feet = _foot_contact(motion, structure.layout)
        refined, refine_log = refine(problem, best, n_frames, feet)
        refine_s = time.perf_counter() - t1
        final = refined
    else:
        refine_s = 0.0
        final = best
    grad_log, grad_s = None, 0.0
    if s.grad_steps > 0:
        from physcap_jax.inference.grad_refine import grad_refine

        t2 = time.perf_counter()
        if progress:
            print(f"capture: gradient refinement ({s.grad_steps} iterations)",
                  file=sys.stderr, flush=True)
        batch = state.history[-1]["batch"] if final.structure == structure else None
        final, grad_log = grad_refine(problem, final, n_frames, steps=s.grad_steps,
                                      batch=batch, seed=s.seed, robust=s.robust > 0)
        grad_s = time.perf_counter() - t2
    st_f, p_f = trim(final.structure, final.params, final.chain) \
        if final.structure.nstates > final.chain else (final.structure, final.params)
    if final is not best or (more and preview):  # else DIR holds its replay already
        motion = _replay(st_f, p_f, world, sub, offsets, out, seconds, fps, preview)
    err = _errors(motion, sub)
    if preview:
        from physcap_jax.io.atomic import atomic_path

        with atomic_path(out / "overlay.mp4") as tmp:
            _overlay(tmp, sub, motion)
    if sub.kind == "mocap":  # what the optimiser saw vs what the replay gives
        err["replay_like"] = _replay_like(motion, sub, structure.layout.nchar)
    summary = {
        "input": str(sub.source), "kind": sub.kind, "frames": list(sub.frames), "fps": fps,
        "sim_steps_per_frame": steps, "ground_height": sub.ground, **sub.info,
        "prior": None if space is None else {"name": space.name, "components": space.dim,
                                             "root": space.root},
        "structure": {"states": st_f.nstates, "transitions": list(st_f.kinds),
                      "loop": st_f.loop},
        "chain_structure": {"states": st_chain.nstates, "transitions": list(st_chain.kinds)},
        "objective": final.terms, "robust_energy": final.robust, "stages": state.history,
        "refinement": refine_log, "grad_refine": grad_log,
        "errors": err, "chain_errors": chain_err,
        "settings": {k: (list(v) if isinstance(v, tuple) else v)
                     for k, v in dataclasses.asdict(s).items()},
        "timings": {"prepare_s": sub.prep_s, "incremental_s": incr_s, "refine_s": refine_s,
                    "grad_refine_s": grad_s,
                    "simulation_s": problem.sim_s, "cma_s": problem.cma_s,
                    "evaluations": problem.evaluations,
                    "total_s": sub.prep_s + incr_s + refine_s + grad_s},
        "outputs": ["controller.json", "motion.npz", "capture.json"]
        + (["preview.mp4", "overlay.mp4"] if preview else []) + ["objective.png", "plot.png"],
    }
    from physcap_jax.io.atomic import atomic_write_text

    atomic_write_text(out / "capture.json", json.dumps(json_ready(summary), indent=1) + "\n")
    _plot(state.history, out / "objective.png")
    from physcap_jax.app.plot import load_plot_motion, plot_motion

    plot_motion(load_plot_motion(out / "motion.npz"), out / "plot.png",
                source=str(out / "motion.npz"))  # contacts and ground forces over time
    return summary


def _replay(structure, params: dict, world, sub, offsets, out: Path, seconds: float,
            fps: float, preview: bool):
    """Writes DIR/controller.json and replays it into DIR (motion.npz); returns the
    motion arrays."""
    import jax.numpy as jnp

    from physcap_jax.app.controller import controller_file
    from physcap_jax.app.replay import replay
    from physcap_jax.control.params import ControllerParams
    from physcap_jax.io.controller import load_controller, save_controller

    cp = ControllerParams(**{k: jnp.asarray(v, jnp.float32) for k, v in params.items()})
    names = [f"state{i}" for i in range(structure.nstates)]
    cf = controller_file(structure, cp, world, names=names, body_scale=sub.body_scale,
                         marker_offsets=offsets, source=str(out / "controller.json"))
    save_controller(out / "controller.json", cf)
    cf = load_controller(out / "controller.json")
    replay(cf, out, seconds=seconds, fps=fps, preview=preview, progress=False)
    with np.load(out / "motion.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _errors(motion: dict, sub) -> dict:
    """Mean 15-marker distances (mm) of the simulated motion to the input's markers (the
    clip's, or truth.npz of a capture), frame by frame from the first frame, and for
    mocap to the retargeted motion's; {} when there is nothing to compare with."""
    if sub.truth is None:
        return {}
    j = np.asarray(motion["joints"], float)
    n = min(len(j), len(sub.truth))
    d = np.linalg.norm(j[:n] - sub.truth[:n], axis=-1)
    rel = np.linalg.norm((j[:n] - j[:n, :1]) - (sub.truth[:n] - sub.truth[:n, :1]), axis=-1)
    out = {"frames_compared": int(n), "mean_joint_error_mm": 1000.0 * float(d.mean()),
           "mean_joint_error_pelvis_relative_mm": 1000.0 * float(rel.mean()),
           "final_frame_error_mm": 1000.0 * float(d[-1].mean())}
    if sub.retargeted is not None:
        ret = np.linalg.norm(j[:n] - sub.retargeted[:n], axis=-1)
        out["mean_joint_error_vs_retargeted_mm"] = 1000.0 * float(ret.mean())
    return out


def _overlay(path: Path, sub, motion: dict) -> None:
    """overlay.mp4 of the input against the replayed motion: for silhouettes, per view
    the observed mask (grey) with the simulated body's outline (red) and markers (green),
    frames 1 .. T - 1 (`app.track`'s overlay); for mocap, the clip's 15 markers (green)
    and the simulated ones (red) seen from the side of the walking direction."""
    if sub.kind == "images":
        from physcap_jax.app.track import mask_overlay

        mask_overlay(path, sub.body, np.asarray(motion["q"])[1:],
                     np.moveaxis(np.asarray(sub.ref), 0, 1), list(sub.cam_list), sub.fps,
                     np.asarray(motion["joints"], float)[1:])
        return
    _marker_overlay(path, np.asarray(sub.truth, float), np.asarray(motion["joints"], float),
                    sub.fps, sub.ground)


def _marker_overlay(path: Path, truth: np.ndarray, sim: np.ndarray, fps: float,
                    ground: float, size: tuple = (640, 360)) -> None:
    """A side view (orthographic, the horizontal axis along the pelvis path's principal
    direction) of two marker sets (T, 15, 3): truth green, simulated red, the floor grey."""
    import cv2

    n = min(len(truth), len(sim))
    pel = truth[:n, 0, :2]
    d = pel - pel.mean(0)
    u = np.linalg.svd(d, full_matrices=False)[2][0] if n > 1 and np.any(d) else \
        np.array([1.0, 0.0])
    h = lambda x: x[..., :2] @ u  # noqa: E731 - horizontal coordinate
    allh = np.concatenate([h(truth[:n]).ravel(), h(sim[:n]).ravel()])
    allz = np.concatenate([truth[:n, :, 2].ravel(), sim[:n, :, 2].ravel(), [ground]])
    W, H = size
    lo_h, hi_h = float(allh.min()) - 0.3, float(allh.max()) + 0.3
    lo_z, hi_z = float(allz.min()) - 0.2, float(allz.max()) + 0.3
    sc = min(W / (hi_h - lo_h), H / (hi_z - lo_z))
    px = lambda x: np.stack([(h(x) - lo_h) * sc, H - (x[..., 2] - lo_z) * sc], -1)  # noqa: E731
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(min(fps, 60.0)),
                         (W, H))
    if not wr.isOpened():
        raise RuntimeError(f"{path}: cannot open an mp4 writer")
    gy = int(H - (ground - lo_z) * sc)
    try:
        for t in range(n):
            img = np.full((H, W, 3), 255, np.uint8)
            cv2.line(img, (0, gy), (W - 1, gy), (160, 160, 160), 1)
            for pts, col in ((truth[t], (0, 160, 0)), (sim[t], (0, 0, 220))):
                for x, y in px(pts):
                    cv2.circle(img, (int(x), int(y)), 3, col, -1)
            err = 1000.0 * float(np.linalg.norm(truth[t] - sim[t], axis=-1).mean())
            cv2.putText(img, f"t={t / fps:.2f}s  green: input  red: simulated  {err:.0f} mm",
                        (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
            wr.write(img)
    finally:
        wr.release()


def _replay_like(motion: dict, sub, nchar: int) -> float:
    """E_like (eq. 5.18, `capture_objective`) of the replayed motion against the mocap
    reference: the sum over the observed frames of the squared part-marker distances."""
    from physcap_jax.inference.capture_objective import part_markers_np

    mk = part_markers_np(motion["body_pos"], motion["body_quat"], nchar)
    n = min(len(mk) - 1, len(sub.ref))
    return float(np.sum((mk[1:n + 1] - np.asarray(sub.ref[:n], float)) ** 2))


def _foot_contact(motion: dict, layout) -> np.ndarray:
    c = np.asarray(motion["contact"], bool)
    return np.stack([c[:, list(p)].any(1) for p in layout.foot_parts], 1)


def _plot(history: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from physcap_jax.io.atomic import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6, 3.2))
    st = [h["stage"] for h in history]
    for k in ("like", "stability", "torque"):
        ax.plot(st, [h["terms"].get(k, np.nan) for h in history], marker="o", label=k)
    ax.set_xlabel("stage")
    ax.set_ylabel("objective term")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("controller capture: objective terms of the chosen controller")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


class _StageBar:
    """One progress line per generation: stage, generation, best E so far."""

    def __init__(self, stages: int, generations: int):
        self.stages, self.generations = stages, generations
        self.t0 = time.perf_counter()

    def generation(self, stage: int, gen: int, energy: float) -> None:
        el = time.perf_counter() - self.t0
        print(f"\rcapture: stage {stage + 1}/{self.stages} generation {gen}/"
              f"{self.generations} best E {energy:.4g} ({el:.0f} s)", end="",
              file=sys.stderr, flush=True)

    def stage_done(self, st) -> None:
        print(f"\rcapture: stage {st.stage}/{self.stages} done: {st.current.chain} "
              f"state(s), E {st.current.energy:.4g}" + " " * 20, file=sys.stderr,
              flush=True)

