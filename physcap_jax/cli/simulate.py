"""`physcap simulate` and `physcap demo`: scene files to motion.npz and preview.mp4."""

from __future__ import annotations

from pathlib import Path

from physcap_jax.cli.args import output_dir
from physcap_jax.cli.args import paragraphs as _paragraphs
from physcap_jax.cli.args import positive_float as _positive_float
from physcap_jax.cli.plot import write_plot

__all__ = ["register"]


def register(sub, fmt) -> None:
    """Adds ``simulate`` and ``demo`` to the ``physcap`` subparsers."""
    s = sub.add_parser(
        "simulate", formatter_class=fmt,
        help="run a scene file -> motion.npz, preview.mp4, plot.png",
        description=_paragraphs("Run a scene (body, environment, free objects, controller, "
                                "pushes) and write DIR/motion.npz, DIR/preview.mp4 and "
                                "DIR/plot.png."),
        epilog=_paragraphs(
            "SCENE.yaml: the scene format of docs/formats.md (every key has a default; "
            "unknown keys are an error), plus controller.passive_after: seconds after which "
            "the motors switch off (default null: never).",
            "motion.npz keys: fps, body_model, joints (T,15,3), q (T,ndof), body_pos (T,B,3), "
            "body_quat (T,B,4 wxyz), contact (T,B), com (T,3), grf (T,3), torque (T,nang), "
            "objects_pos (T,N,3), objects_quat (T,N,4), time (T,); frame i at t = i/fps.",
            "preview.mp4: an OpenCV rendering (mp4v), at most 60 frames/s; the camera "
            "follows the centre of mass smoothly (--camera fixed: one view that keeps the "
            "whole motion in the picture).",
            "plot.png: joint angles, centre-of-mass height and velocity, contacts and "
            "ground reaction force over time (as `physcap plot DIR/motion.npz`)."))
    s.add_argument("scene", metavar="SCENE.yaml", help="scene file (YAML)")
    s.add_argument("--out", metavar="DIR", default=None,
                   help="output directory, created if needed (default: runs/<scene name>)")
    s.add_argument("--fps", type=_positive_float, default=None, metavar="F",
                   help="frame rate of motion.npz, at most 1/dt (default: 1/dt, every step)")
    s.add_argument("--no-preview", action="store_true", help="do not render preview.mp4")
    s.add_argument("--max-duration", type=_positive_float, default=None, metavar="S",
                   help="longest scene duration accepted, in simulated seconds (default: "
                        "3600; a duration above 600 s prints a warning, and runs of more "
                        "than 12000 steps stream their frames to disk)")
    s.add_argument("--camera", choices=("follow", "fixed"), default="follow",
                   help="preview camera: follows the centre of mass, or one fixed view of "
                        "the whole motion (default: %(default)s)")
    s.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(handler=_simulate, check=_check_simulate)

    d = sub.add_parser(
        "demo", formatter_class=fmt,
        help="the main job end to end: silhouettes -> controller -> changed world",
        description=_paragraphs(
            "Render the silhouettes of a walk from motion capture (CMU 02_01 in the shared "
            "data folder, $PHYSCAP_SHARED or ../shared) seen by one side camera, capture a "
            "state-machine controller from them (physcap capture), and replay it in a "
            "changed world: half the friction and a side push (physcap replay). Writes "
            "DIR/camera.json, DIR/capture/, DIR/controller/ (controller.json, motion.npz, "
            "capture.json, overlay.mp4, preview.mp4, plots), DIR/changed_world.yaml, "
            "DIR/replay/ and DIR/demo.json.",
            "--scene runs the simulation demo instead: the bundled scene configs/demo.yaml, "
            "where the 18-part body stands with hold motors, is pushed at the thorax from "
            "the side, its motors switch off and it falls passively onto stairs beside it "
            "(DIR/motion.npz, DIR/preview.mp4, DIR/plot.png, DIR/scene.yaml)."))
    d.add_argument("--out", metavar="DIR", default="runs/demo",
                   help="output directory (default: %(default)s)")
    d.add_argument("--quick", action="store_true",
                   help="a small run: 10 frames captured with 1 seed, 8 candidates, 4 "
                        "generations, no refinement (with --scene: only the push and the "
                        "fall)")
    d.add_argument("--scene", action="store_true",
                   help="the simulation demo (push and passive fall onto stairs)")
    d.add_argument("--camera", choices=("follow", "fixed"), default="follow",
                   help="preview camera: follows the centre of mass, or one fixed view of "
                        "the whole motion (default: %(default)s)")
    d.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.set_defaults(handler=_demo, check=_check_demo)


def _summary(r: dict, what: str) -> str:
    files = "motion.npz" + (", preview.mp4" if r["preview"] else "") + (
        ", plot.png" if r.get("plot") else "")
    return (f"{what}: {r['frames']} frames ({r['duration_s']:.2f} s at {r['fps']:g} fps) of "
            f"{r['body_model']} -> {r['out_dir']}/{{{files}}}; {r['steps']} steps at "
            f"{r['steps_per_s']:.0f} steps/s (+{r['compile_s']:.1f} s compile), max "
            f"penetration {1000 * r['max_penetration_m']:.1f} mm")


_OUTPUTS = ("motion.npz", "preview.mp4", "plot.png")


def _out(args) -> str:
    return args.out if args.out is not None else str(Path("runs") / Path(args.scene).stem)


def _check_simulate(args) -> None:
    output_dir(_out(args), files=_OUTPUTS)


def _check_demo(args) -> None:
    if args.scene:
        output_dir(args.out, files=_OUTPUTS + ("scene.yaml",))
    else:
        from physcap_jax.app.demo import demo_clip

        output_dir(args.out, files=("camera.json", "changed_world.yaml", "demo.json"))
        for sub_dir in ("capture", "controller", "replay"):
            if (Path(args.out) / sub_dir).is_file():
                raise ValueError(f"--out {args.out}: {Path(args.out) / sub_dir} is a file, "
                                 "not a directory")
        demo_clip()


def _simulate(args) -> str:
    from physcap_jax.app.simulate import simulate_scene
    from physcap_jax.io.scene import load_scene

    if not Path(args.scene).is_file():
        raise FileNotFoundError(f"{args.scene}: scene file not found")
    scene = load_scene(args.scene, max_duration=args.max_duration)
    r = simulate_scene(scene, _out(args), fps=args.fps, progress=not args.no_progress,
                       max_duration=args.max_duration,
                       preview=not args.no_preview, camera=args.camera)
    if not args.no_plot:
        write_plot(r["motion"], Path(r["out_dir"]) / "plot.png")
        r["plot"] = True
    return _summary(r, "simulate")


def _demo(args) -> str:
    if not args.scene:
        return _capture_demo(args)
    from physcap_jax.app.simulate import run_demo

    r = run_demo(args.out, quick=args.quick, progress=not args.no_progress,
                 camera=args.camera)
    if not args.no_plot:
        write_plot(r["motion"], Path(r["out_dir"]) / "plot.png")
        r["plot"] = True
    return _summary(r, "demo")


def _capture_demo(args) -> str:
    from physcap_jax.app.demo import run_capture_demo

    r = run_capture_demo(args.out, quick=args.quick, progress=not args.no_progress)
    e, w = r["errors"], r["changed_world"]
    kinds = ", ".join(r["structure"]["transitions"])
    return (f"demo: {r['captured_frames'][1]} frames of {Path(r['clip']).name} silhouettes "
            f"-> controller of {r['structure']['states']} state(s) ({kinds}), mean joint "
            f"error {e['mean_joint_error_mm']:.1f} mm (pelvis-relative "
            f"{e['mean_joint_error_pelvis_relative_mm']:.1f} mm); replayed {w['seconds']:.2f} s "
            f"with friction {w['friction']:g} and a {w['push']['force_n']:g} N "
            f"{w['push']['direction']} push: "
            f"{'stayed up' if w['stayed_up'] else 'fell'} -> {args.out}/demo.json "
            f"({r['seconds']:.0f} s)")
