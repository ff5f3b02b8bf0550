"""`physcap replay` and `physcap push-test`: run a controller.json, in its own world or a
changed one, and measure how hard it can be pushed."""

from __future__ import annotations

from physcap_jax.cli.args import output_dir
from physcap_jax.cli.args import paragraphs as _paragraphs
from physcap_jax.cli.args import positive_float as _positive_float
from physcap_jax.cli.args import positive_int as _positive_int

__all__ = ["register"]

_REPLAY_OUTPUTS = ("motion.npz", "preview.mp4", "plot.png")
_PUSH_OUTPUTS = ("push.json", "push.png")


def register(sub, fmt) -> None:
    """Adds ``replay`` and ``push-test`` to the ``physcap`` subparsers."""
    r = sub.add_parser(
        "replay", formatter_class=fmt,
        help="run a controller.json (optionally in a changed world, pushed) -> motion.npz",
        description=_paragraphs(
            "Simulate a state-space controller (thesis 5.4) from its controller.json and "
            "write DIR/motion.npz, DIR/preview.mp4 (the camera follows the centre of mass "
            "unless --camera fixed) and DIR/plot.png (as `physcap plot`). Without --env "
            "the controller's own world is used and the replay is bit-identical on the "
            "same machine."),
        epilog=_paragraphs(
            "ENV.yaml: any of the scene-file keys environment, objects, pushes, attachments "
            "(docs/formats.md); they replace those parts of the controller's world, e.g. "
            "a slope, friction 0.3, a step, a carried weight.",
            "--push T,FORCE_N,DIRECTION[,DURATION_S]: a push at the torso's centre of mass "
            "at time T s, FORCE_N newtons, from the front, rear, left or right of the "
            "character (as it faces at the start; 'front' pushes backwards), lasting "
            "DURATION_S (default 0.4 s). Repeatable.",
            "motion.npz adds controller_state (T,) FSM state, stance (T,) 0 right 1 left, "
            "root_torque (T,3) to the simulate keys; a replay that turns non-finite keeps "
            "what came before and is flagged incomplete (exit status 1)."))
    r.add_argument("controller", metavar="CONTROLLER.json", help="controller file")
    r.add_argument("--out", metavar="DIR", required=True, help="output directory")
    r.add_argument("--env", metavar="ENV.yaml", default=None,
                   help="environment file replacing parts of the controller's world")
    r.add_argument("--push", metavar="T,FORCE_N,DIRECTION[,DURATION_S]", action="append",
                   default=[], help="a torso push (repeatable)")
    r.add_argument("--seconds", type=_positive_float, default=10.0, metavar="S",
                   help="simulated time (default: %(default)s)")
    r.add_argument("--max-duration", type=_positive_float, default=None, metavar="S",
                   help="longest --seconds accepted (default: 3600; above 600 s a warning, "
                        "and runs of more than 12000 steps stream their frames to disk)")
    r.add_argument("--fps", type=_positive_float, default=None, metavar="F",
                   help="frame rate of motion.npz, at most 1/dt (default: 1/dt)")
    r.add_argument("--no-preview", action="store_true", help="do not render preview.mp4")
    r.add_argument("--camera", choices=("follow", "fixed"), default="follow",
                   help="preview camera: follows the centre of mass, or one fixed view of "
                        "the whole motion (default: %(default)s)")
    r.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.set_defaults(handler=_replay, check=_check_replay)

    p = sub.add_parser(
        "push-test", formatter_class=fmt,
        help="largest survivable torso push per direction -> push.json",
        description=_paragraphs(
            "The robustness test of the thesis (5.6.1): a push at the torso's centre of mass "
            "for DURATION s every PERIOD s for SECONDS s; the controller survives a force if "
            "the head and pelvis stay above 60 % of their initial heights above the ground "
            "plane and, for a walk, "
            "it still covers half of its unpushed distance (in any direction) in the last "
            "period. The largest "
            "surviving force per direction is searched on [0, --max-force] to --tol "
            "newtons, all candidates of a round simulated as one batch."),
        epilog=_paragraphs("push.json: {front, rear, left, right: N, protocol: {seconds, "
                           "period, duration, point}, walks, history, ...}; push.png: "
                           "every force tried."))
    p.add_argument("controller", metavar="CONTROLLER.json", help="controller file")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("--seconds", type=_positive_float, default=40.0, metavar="S",
                   help="length of each run (default: %(default)s)")
    p.add_argument("--period", type=_positive_float, default=4.0, metavar="S",
                   help="time between pushes; the first at t = PERIOD (default: %(default)s)")
    p.add_argument("--duration", type=_positive_float, default=0.4, metavar="S",
                   help="length of each push (default: %(default)s)")
    p.add_argument("--directions", default="front,rear,left,right", metavar="D,...",
                   help="directions to test (default: %(default)s)")
    p.add_argument("--max-force", type=_positive_float, default=1000.0, metavar="N",
                   help="upper end of the search (default: %(default)s)")
    p.add_argument("--tol", type=_positive_float, default=5.0, metavar="N",
                   help="resolution of the search (default: %(default)s)")
    p.add_argument("--candidates", type=_positive_int, default=3, metavar="K",
                   help="forces per direction and round (default: %(default)s)")
    p.add_argument("--env", metavar="ENV.yaml", default=None,
                   help="environment file replacing parts of the controller's world")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.set_defaults(handler=_push_test, check=_check_push)


def _check_replay(args) -> None:
    from physcap_jax.app.replay import parse_push

    output_dir(args.out, files=_REPLAY_OUTPUTS)
    for text in args.push:
        parse_push(text)


def _check_push(args) -> None:
    from physcap_jax.app.controller import DIRECTIONS

    output_dir(args.out, files=_PUSH_OUTPUTS)
    dirs = [d.strip() for d in args.directions.split(",") if d.strip()]
    bad = [d for d in dirs if d not in DIRECTIONS]
    if bad or not dirs:
        raise ValueError(f"--directions {args.directions}: must be a comma-separated list of "
                         f"{', '.join(DIRECTIONS)}")


def _load(path, env):
    from pathlib import Path

    from physcap_jax.io.controller import apply_env_file, load_controller, load_env_file

    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: controller file not found")
    cf = load_controller(path)
    if env is not None:
        if not Path(env).is_file():
            raise FileNotFoundError(f"{env}: environment file not found")
        cf = apply_env_file(cf, load_env_file(env, cf.body, cf.height, cf.mass, cf.dt))
    return cf


def _replay(args) -> str:
    from physcap_jax.app.replay import parse_push, replay

    cf = _load(args.controller, args.env)
    pushes = [parse_push(t) for t in args.push]
    r = replay(cf, args.out, pushes=pushes, seconds=args.seconds, fps=args.fps,
               preview=not args.no_preview, progress=not args.no_progress,
               camera=args.camera, max_duration=args.max_duration)
    if not args.no_plot:  # also for an incomplete replay: its finite frames
        from pathlib import Path

        from physcap_jax.cli.plot import write_plot

        write_plot(r["motion"], Path(r["out_dir"]) / "plot.png")
    files = "motion.npz" + (", preview.mp4" if r["preview"] else "") + (
        "" if args.no_plot else ", plot.png")
    end = r["final_com"]
    line = (f"replay: {r['frames']} frames ({r['duration_s']:.2f} s) of {args.controller} -> "
            f"{r['out_dir']}/{{{files}}}; {r['steps_per_s']:.0f} steps/s "
            f"(+{r['compile_s']:.1f} s compile); final centre of mass "
            f"({end[0]:.2f}, {end[1]:.2f}, {end[2]:.2f}) m")
    if r["incomplete"] is not None:
        raise FloatingPointError(f"{line}; INCOMPLETE: non-finite at step {r['incomplete']}")
    return line


def _push_test(args) -> str:
    import json
    import sys
    from pathlib import Path

    from physcap_jax.app.pushtest import plot_push_test, push_test
    from physcap_jax.io.atomic import atomic_path, atomic_write_text

    cf = _load(args.controller, args.env)
    dirs = tuple(d.strip() for d in args.directions.split(",") if d.strip())
    log = None if args.no_progress else (lambda s: print(s, file=sys.stderr, flush=True))
    r = push_test(cf, seconds=args.seconds, period=args.period, duration=args.duration,
                  directions=dirs, max_force=args.max_force, tol=args.tol,
                  candidates=args.candidates, log=log)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "push.png") as tmp:
        plot_push_test(r, tmp)
    atomic_write_text(out / "push.json", json.dumps(r, indent=1) + "\n")
    forces = ", ".join(f"{d} {r[d]:.0f} N" for d in dirs)
    return (f"push-test: {forces} ({'walking' if r['walks'] else 'standing'}; "
            f"{r['rounds']} rounds in {r['wall_s']:.0f} s) -> {out}/{{push.json, push.png}}")
