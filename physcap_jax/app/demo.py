"""`physcap demo`: the main job end to end on bundled data (thesis ch. 5 from video).

1. ``DIR/capture/``: a synthetic monocular capture (`physcap render`): the exact
   silhouettes of a walk from motion capture (CMU 02_01, in ../shared/data) seen from
   the side by one 160 x 90 camera at 30 fps, with init.json (the first frame's markers)
   and truth.npz; ``DIR/camera.json`` is the camera.
2. ``DIR/controller/``: controller capture from those silhouettes (`physcap capture
   CAPTURE`): controller.json, motion.npz, capture.json, overlay.mp4 (the silhouettes
   against the simulated body), preview.mp4, objective.png, plot.png.
3. ``DIR/replay/``: the captured controller replayed in a changed world (`physcap
   replay --env DIR/changed_world.yaml --push ...`): half the ground friction and a
   side push, for the captured time.
4. ``DIR/demo.json``: what ran, the accuracy against the clip's markers, and whether the
   character was still up at the end of the changed-world replay.

``quick`` captures 0.33 s (10 frames, one stage) with 1 seed, 8 candidates and 4
generations and no refinement: a few minutes, most of it compilation. The full demo
captures 1 s with the capture's defaults.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from physcap_jax.io.shared import shared_dir

__all__ = ["DEMO_CLIP", "DEMO_FPS", "demo_camera", "demo_clip", "run_capture_demo"]

DEMO_CLIP = "mocap/cmu/02_01.bvh"  # under the shared data folder
DEMO_FPS = 30.0
DEMO_SIZE = (160, 90)
DEMO_FRAMES = {False: 31, True: 11}  # frames captured (full, quick)
PUSH = (0.4, 60.0, "left", 0.2)  # t s, N, direction, duration s of the changed world
FRICTION_SCALE = 0.5
UPRIGHT = 0.6  # still up: the head never below this share of its initial height (push-test)


def demo_clip() -> Path:
    """The demo's clip in the shared data folder (`io.shared.shared_dir`).

    Raises:
        FileNotFoundError: it is missing (set ``PHYSCAP_SHARED``).
    """
    path = shared_dir() / "data" / DEMO_CLIP
    if not path.is_file():
        raise FileNotFoundError(f"{path}: demo clip not found (set PHYSCAP_SHARED to the "
                                "shared folder that holds data/mocap/)")
    return path


def demo_camera(joints: np.ndarray, size: tuple = DEMO_SIZE):
    """A side camera (`io.camera.Camera`) seeing markers (T, 15, 3) whole: on the left of
    the pelvis path's principal horizontal direction, level with 1 m, the path and the
    body height filling the image with a margin."""
    from physcap_jax.io.camera import Camera

    W, H = size
    pel = joints[:, 0, :2]
    d = pel - pel.mean(0)
    u = np.linalg.svd(d, full_matrices=False)[2][0] if np.any(d) else np.array([1.0, 0.0])
    side = np.array([-u[1], u[0]])  # the camera looks along +side
    centre = np.array([*pel.mean(0), 1.0])
    span_h = float(np.ptp(joints[..., :2].reshape(-1, 2) @ u)) + 1.0
    span_v = float(np.max(joints[..., 2])) + 0.5
    f = min(W * 6.0 / span_h, H * 6.0 / span_v)  # seen from 6 m
    c = np.array([*(centre[:2] - 6.0 * side), 1.0])
    R = np.array([[u[0], u[1], 0.0], [0.0, 0.0, -1.0], [side[0], side[1], 0.0]])
    K = np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(W, H, K, R, -R @ c, np.zeros(5), name="demo-side")


def run_capture_demo(out_dir, quick: bool = False, progress: bool = True,
                     clip: str | os.PathLike | None = None) -> dict:
    """Runs the pipeline into `out_dir` (see the module docstring); returns demo.json's
    contents.

    Raises:
        FileNotFoundError: the clip is missing (set ``PHYSCAP_SHARED``).
    """
    import dataclasses

    from physcap_jax.app.capture import capture_images
    from physcap_jax.app.replay import replay
    from physcap_jax.app.synth import render_to_capture
    from physcap_jax.inference.capture import CaptureSettings
    from physcap_jax.io.atomic import atomic_write_text
    from physcap_jax.io.camera import save_cameras
    from physcap_jax.io.controller import load_controller
    from physcap_jax.mocap.load import load_clip
    from physcap_jax.mocap.markers import clip_markers

    path = Path(clip) if clip else demo_clip()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: demo clip not found")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    n = DEMO_FRAMES[bool(quick)]
    clip_data = load_clip(str(path))
    step = max(1, int(round(clip_data.fps / DEMO_FPS)))
    cam = demo_camera(np.asarray(clip_markers(clip_data), float)[:(n + 2) * step])
    save_cameras(out / "camera.json", [cam])
    def say(msg):
        if progress:
            print(f"demo: [{time.perf_counter() - t0:.0f} s] {msg}", flush=True)

    say(f"rendering the silhouettes of {path.name} -> {out / 'capture'}")
    rend = render_to_capture(path, out / "camera.json", out / "capture", fps=DEMO_FPS,
                             preview=True)
    s = CaptureSettings()
    if quick:
        s = dataclasses.replace(s, seeds=1, population=8, generations=4, refine=False)
    say(f"capturing a controller from frames 0:{n} -> {out / 'controller'}")
    cap = capture_images(out / "capture", out / "controller", frames=f"0:{n}", settings=s,
                         progress=progress, preview=True)
    ctrl = load_controller(out / "controller" / "controller.json")
    g = ctrl.environment.ground
    friction = FRICTION_SCALE * float(g.friction)
    env = out / "changed_world.yaml"
    atomic_write_text(env, "# the demo's changed world: the ground's friction halved\n"
                      "environment:\n"
                      f"  ground: {{normal: [{', '.join(f'{x:g}' for x in g.normal)}], "
                      f"offset: {g.offset:g}, friction: {friction:g}, "
                      f"restitution: {g.restitution:g}}}\n")
    seconds = (n - 1) / DEMO_FPS  # the captured time
    say(f"replaying it for {seconds:g} s with friction {friction:g} and a "
        f"{PUSH[1]:g} N {PUSH[2]} push at {PUSH[0]:g} s -> {out / 'replay'}")
    rep = replay(out / "controller" / "controller.json", out / "replay", env=env,
                 pushes=[PUSH], seconds=seconds, fps=DEMO_FPS, preview=True,
                 progress=False)
    with np.load(out / "replay" / "motion.npz", allow_pickle=False) as z:
        head = np.asarray(z["joints"], float)[:, 2, 2] - g.offset  # marker 2: the head
    up = bool(np.all(head >= UPRIGHT * head[0]))
    summary = {
        "clip": str(path), "rendered": {k: rend[k] for k in ("frames", "fps", "views",
                                                               "sizes")},
        "captured_frames": [0, n], "quick": bool(quick),
        "structure": cap["structure"], "errors": cap["errors"],
        "capture_seconds": cap["timings"]["total_s"],
        "changed_world": {"friction": friction, "push": {
            "t": PUSH[0], "force_n": PUSH[1], "direction": PUSH[2], "duration_s": PUSH[3]},
            "seconds": seconds, "frames": int(len(head)),
            "incomplete": bool(rep.get("incomplete")),
            "head_height_m": {"start": float(head[0]), "lowest": float(head.min()),
                              "end": float(head[-1])},
            "stayed_up": up},
        "seconds": time.perf_counter() - t0,
        "outputs": ["camera.json", "capture/", "controller/", "changed_world.yaml",
                    "replay/", "demo.json"],
    }
    atomic_write_text(out / "demo.json", json.dumps(summary, indent=1) + "\n")
    return summary
