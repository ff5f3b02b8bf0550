"""The `physcap` command line (SPEC.md, "Command line").

Thin: parse, validate, call the package, report. Bad input (ValueError,
FileNotFoundError) prints one line on stderr and exits with status 2; a simulation that
becomes non-finite prints one line and exits with status 1. Every command ends with a
one-line summary (on stderr where stdout carries JSON). Heavy modules (JAX) are imported
only when a command runs, so ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
from importlib import resources
from pathlib import Path

from physcap_jax.cli_args import paragraphs as _paragraphs
from physcap_jax.cli_args import positive_float as _positive_float

__all__ = ["demo_scene_path", "main"]

DEMO_SCENE = "demo.yaml"
QUICK_DURATION = 1.5  # s: the push and the fall onto the stairs, without the settling


def demo_scene_path() -> Path:
    """Path of the bundled demo scene (package data physcap_jax/configs/demo.yaml)."""
    return Path(str(resources.files("physcap_jax") / "configs" / DEMO_SCENE))


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="physcap", formatter_class=fmt,
        description="Physics-based human motion capture in JAX (Vondrak 2013).",
        epilog="Run `physcap COMMAND --help` for the options of a command. Exit status: 0 "
               "ok, 1 simulation failure, 2 bad input.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    s = sub.add_parser(
        "simulate", formatter_class=fmt, help="run a scene file -> motion.npz, preview.mp4",
        description=_paragraphs("Run a scene (body, environment, free objects, controller, "
                                "pushes) and write DIR/motion.npz and DIR/preview.mp4."),
        epilog=_paragraphs(
            "SCENE.yaml: the scene format of SPEC.md (every key has a default; unknown keys "
            "are an error), plus controller.passive_after: seconds after which the motors "
            "switch off (default null: never).",
            "motion.npz keys: fps, body_model, joints (T,15,3), q (T,ndof), body_pos (T,B,3), "
            "body_quat (T,B,4 wxyz), contact (T,B), com (T,3), grf (T,3), torque (T,nang), "
            "objects_pos (T,N,3), objects_quat (T,N,4), time (T,); frame i at t = i/fps.",
            "preview.mp4: an OpenCV rendering (mp4v), at most 60 frames/s."))
    s.add_argument("scene", metavar="SCENE.yaml", help="scene file (YAML)")
    s.add_argument("--out", metavar="DIR", default=None,
                   help="output directory, created if needed (default: runs/<scene name>)")
    s.add_argument("--fps", type=_positive_float, default=None, metavar="F",
                   help="frame rate of motion.npz, at most 1/dt (default: 1/dt, every step)")
    s.add_argument("--no-preview", action="store_true", help="do not render preview.mp4")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")

    d = sub.add_parser(
        "demo", formatter_class=fmt, help="the bundled demo: push, passive fall onto stairs",
        description=_paragraphs(
            "Simulate the bundled scene configs/demo.yaml: the 18-part body stands with hold "
            "motors, is pushed at the thorax from the side, its motors switch off and it falls "
            "passively onto stairs beside it. Writes DIR/motion.npz, DIR/preview.mp4 and "
            "DIR/scene.yaml (the scene used)."))
    d.add_argument("--out", metavar="DIR", default="runs/demo",
                   help="output directory (default: %(default)s)")
    d.add_argument("--quick", action="store_true",
                   help=f"shorten the scene to {QUICK_DURATION:g} s (default: the scene's 3 s)")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")

    b = sub.add_parser("bench", formatter_class=fmt, help="throughput benchmarks",
                       description="Throughput benchmarks; --json prints the SPEC JSON list.")
    bsub = b.add_subparsers(dest="target", metavar="TARGET", required=True)
    from physcap_jax.bench.sim import add_arguments

    bs = bsub.add_parser(
        "sim", formatter_class=fmt, help="batched simulation steps per second",
        description=_paragraphs(
            "Batched simulation throughput of vondrak18 (passive_fall, motor_stand) with "
            "jax.jit(jax.vmap(rollout)), against MuJoCo C (1 thread, 1024 worlds on all cores) "
            "and MJX (CPU, batch 1024) on humanoid_floorall.xml measured in the same run. "
            "Progress goes to stderr. See physcap_jax/bench/sim.py for the method."))
    add_arguments(bs)
    for mod in _plugin_modules():
        mod.register(sub, bsub, fmt)
    return p


# Feature packages add their own subcommands (and `bench` targets) here: each module
# defines `register(sub, bench_sub, formatter_class)`, which adds argparse parsers and
# sets `handler=` (a function args -> one-line summary str) with `set_defaults`.
PLUGIN_MODULES = ("physcap_jax.vision.commands", "physcap_jax.mocap.commands")


def _plugin_modules():
    import importlib

    mods = []
    for name in PLUGIN_MODULES:
        try:
            mods.append(importlib.import_module(name))
        except ModuleNotFoundError as e:
            if e.name is not None and name.startswith(e.name):
                continue  # feature package not present
            raise
    return mods


def _run_scene(scene, out_dir, fps, preview, progress, what: str) -> str:
    from physcap_jax.sim.run import simulate_scene

    r = simulate_scene(scene, out_dir, fps=fps, progress=progress, preview=preview)
    files = "motion.npz" + (", preview.mp4" if r["preview"] else "")
    return (f"{what}: {r['frames']} frames ({r['duration_s']:.2f} s at {r['fps']:g} fps) of "
            f"{r['body_model']} -> {r['out_dir']}/{{{files}}}; {r['steps']} steps at "
            f"{r['steps_per_s']:.0f} steps/s (+{r['compile_s']:.1f} s compile), max "
            f"penetration {1000 * r['max_penetration_m']:.1f} mm")


def _simulate(args) -> str:
    from physcap_jax.sim.scene import load_scene

    if not Path(args.scene).is_file():
        raise FileNotFoundError(f"{args.scene}: scene file not found")
    scene = load_scene(args.scene)
    out = args.out if args.out is not None else str(Path("runs") / Path(args.scene).stem)
    return _run_scene(scene, out, args.fps, not args.no_preview, not args.no_progress,
                      "simulate")


def _demo(args) -> str:
    import yaml

    from physcap_jax.io.atomic import atomic_write_text
    from physcap_jax.sim.scene import load_scene

    scene = load_scene(demo_scene_path())
    if args.quick:
        scene = dataclasses.replace(scene, duration=min(scene.duration, QUICK_DURATION))
    summary = _run_scene(scene, args.out, None, True, not args.no_progress, "demo")
    d = copy.deepcopy(scene.to_dict())
    atomic_write_text(Path(args.out) / "scene.yaml", yaml.safe_dump(d, sort_keys=False))
    return summary


def _bench(args) -> str:
    from physcap_jax.bench.sim import run_from_args

    _, summary = run_from_args(args)
    return summary


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `physcap` console script.

    Args:
        argv: Arguments without the program name; None reads sys.argv.

    Returns:
        The exit status (0 ok, 1 simulation failure, 2 bad input). argparse errors and
        ``--help`` raise SystemExit (status 2 and 0).
    """
    args = _parser().parse_args(argv)
    # one CPU device per core, so batched rollouts can use them all (sim.parallel); must
    # happen before JAX starts, which the commands' lazy imports allow
    from physcap_jax.sim.parallel import use_cpu_cores

    use_cpu_cores(getattr(args, "cpu_devices", None), quiet=True)
    commands = {"simulate": _simulate, "demo": _demo, "bench": _bench}
    handler = getattr(args, "handler", None) or commands[args.command]
    try:
        summary = handler(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"physcap {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except FloatingPointError as e:
        print(f"physcap {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"physcap {args.command}: interrupted", file=sys.stderr)
        return 130
    json_out = getattr(args, "json", False)
    print(summary, file=sys.stderr if json_out else sys.stdout, flush=True)
    return 0


def _one_line(e: BaseException) -> str:
    text = str(e) or type(e).__name__
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
