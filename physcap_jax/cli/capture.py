"""`physcap capture`: controller capture (thesis ch. 5) from a mocap clip or from the
silhouettes of a capture directory."""

from __future__ import annotations

from physcap_jax.cli.args import output_dir
from physcap_jax.cli.args import paragraphs as _paragraphs
from physcap_jax.cli.args import positive_int as _positive_int

__all__ = ["register"]

_OUTPUTS = ("controller.json", "motion.npz", "capture.json", "preview.mp4", "objective.png",
            "plot.png", "capture.ckpt")


def register(sub, fmt) -> None:
    """Adds ``capture`` to the ``physcap`` subparsers."""
    c = sub.add_parser(
        "capture", formatter_class=fmt,
        help="estimate a state-space controller from silhouettes or a mocap clip -> "
             "controller.json",
        description=_paragraphs(
            "Controller capture (thesis 5.5): from a capture directory (silhouettes, "
            "cameras, init.json; the image likelihood of eq. 5.14) or from a mocap clip "
            "(--mocap: retargeted onto the body model; the marker likelihood of eq. 5.18), "
            "fit a chain of time-transition states by CMA-ES over an expanding window "
            "(stages of --stage-frames frames; at each stage the last one or two states "
            "are re-optimised and a new state is tried, --seeds runs each, all candidates "
            "of a stage simulated as one batch), then refine the structure (transitions "
            "on foot contact, a loop) when that costs less than 15 % of the objective.",
            "With --prior the state targets are coefficients of a PCA pose space (U t + b, "
            "eq. 5.12) inside +-4 sigma (eq. 5.26); --prior auto runs a capture with each "
            "space and keeps the lowest objective. --grad-refine then descends the "
            "objective's gradient through the simulator (optax Adam) and keeps the result "
            "only when it lowers the objective."),
        epilog=_paragraphs(
            "Outputs in DIR: controller.json (replayable alone: `physcap replay "
            "DIR/controller.json --seconds S --fps F` gives DIR/motion.npz again), "
            "motion.npz (the controller's simulated motion in the input's coordinates; for "
            "a clip the ground at its floor height), preview.mp4, capture.json (structure, "
            "objective terms per stage, joint errors in mm against the clip or the "
            "capture's truth.npz, timings), "
            "objective.png, plot.png (as `physcap plot`), capture.ckpt (the checkpoint "
            "after every stage; --resume continues from it with the same inputs and "
            "options)."))
    c.add_argument("capture", metavar="CAPTURE", nargs="?", default=None,
                   help="capture directory (docs/formats.md); or give --mocap")
    c.add_argument("--mocap", metavar="CLIP", default=None,
                   help="mocap clip: .bvh, or .amc with its .asf beside it (or --asf)")
    c.add_argument("--views", default="all", metavar="V,...",
                   help="views of the capture to use (default: all)")
    c.add_argument("--image-width", type=_positive_int, default=80, metavar="W",
                   help="masks wider than W pixels are averaged down to W (default: "
                        "%(default)s)")
    c.add_argument("--asf", metavar="ASF", default=None, help="skeleton of an .amc clip")
    c.add_argument("--out", metavar="DIR", required=True, help="output directory")
    c.add_argument("--frames", metavar="A:B", default=None,
                   help="frames A (inclusive) to B (exclusive) of the clip (default: all)")
    c.add_argument("--stage-frames", type=_positive_int, default=None, metavar="N",
                   help="frames added per stage (default: 0.33 s worth, the thesis' 40 "
                        "frames at 120 Hz)")
    c.add_argument("--seeds", type=_positive_int, default=3, metavar="K",
                   help="CMA-ES runs per variant (default: %(default)s)")
    c.add_argument("--population", type=int, default=None, metavar="N",
                   help="candidates per CMA-ES run, >= 4 (default: 4 + 3 ln(dimension))")
    c.add_argument("--generations", type=_positive_int, default=20, metavar="N",
                   help="CMA-ES generations per stage (default: %(default)s)")
    c.add_argument("--prior", default="none", metavar="none|walk|jump|auto|SPACE.npz|CLIP,...",
                   help="PCA pose prior of the state targets (thesis 5.4.1.2): none (joint "
                        "angles, default), a bundled pose space (walk, jump), auto (a "
                        "capture with each of none, walk, jump into DIR/prior_auto/, the "
                        "lowest objective kept), a pose-space file (scripts/fit_priors.py), "
                        "or training clips to fit one from (disjoint from the input)")
    c.add_argument("--new-state-target", choices=("auto", "previous", "reference"),
                   default="auto",
                   help="a state added at a stage starts as a copy of the last state "
                        "(previous), or at the clip's pose where the stage ends (reference, "
                        "mocap only); auto (default): reference for mocap, else previous")
    c.add_argument("--robust", type=int, default=8, metavar="N",
                   help="each stage keeps the controller whose objective, averaged over N "
                        "copies with the initial velocity perturbed by 1e-3, is lowest (0: "
                        "the lowest objective as evaluated; default: %(default)s)")
    c.add_argument("--grad-refine", action="store_true",
                   help="after the refinement, optimise the continuous parameters by Adam "
                        "on the objective's gradient through the simulator, kept only if "
                        "it lowers the objective (beyond the thesis)")
    c.add_argument("--grad-steps", type=_positive_int, default=30, metavar="N",
                   help="iterations of --grad-refine (default: %(default)s)")
    c.add_argument("--no-refine", action="store_true",
                   help="skip the structure refinement (Algorithm 6)")
    c.add_argument("--quick", action="store_true",
                   help="a small run (1 seed, population 8, 4 generations) to try things out")
    c.add_argument("--resume", action="store_true",
                   help="continue from DIR/capture.ckpt")
    c.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    c.add_argument("--no-preview", action="store_true", help="do not render preview.mp4")
    c.add_argument("--no-progress", action="store_true", help="no progress lines")
    c.set_defaults(handler=_capture, check=_check)


def _check(args) -> None:
    from pathlib import Path

    output_dir(args.out, files=_OUTPUTS)
    if (args.capture is None) == (args.mocap is None):
        raise ValueError("capture: give a CAPTURE directory or --mocap CLIP (one of them)")
    if args.mocap is not None and not Path(args.mocap).is_file():
        raise ValueError(f"{args.mocap}: --mocap: file not found")
    if args.capture is not None and not Path(args.capture).is_dir():
        raise ValueError(f"{args.capture}: not a capture directory")
    if args.population is not None and args.population < 4:
        raise ValueError(f"--population: must be >= 4, got {args.population}")
    if args.robust < 0:
        raise ValueError(f"--robust: must be >= 0, got {args.robust}")


def _settings(args):
    from physcap_jax.inference.capture import CaptureSettings

    s = CaptureSettings(stage_frames=args.stage_frames, seeds=args.seeds,
                        population=args.population, generations=args.generations,
                        refine=not args.no_refine, seed=args.seed,
                        new_state_target=args.new_state_target, robust=args.robust,
                        grad_steps=args.grad_steps if args.grad_refine else 0)
    if args.quick:
        import dataclasses

        s = dataclasses.replace(s, seeds=1, population=8, generations=4)
    return s


def _capture(args) -> str:
    from physcap_jax.app.capture import capture_images, capture_mocap

    common = dict(frames=args.frames, settings=_settings(args), resume=args.resume,
                  progress=not args.no_progress, preview=not args.no_preview,
                  prior=args.prior)
    if args.mocap is not None:
        r = capture_mocap(args.mocap, args.out, asf=args.asf, **common)
    else:
        r = capture_images(args.capture, args.out, views=args.views,
                           image_width=args.image_width, **common)
    st, e = r["structure"], r["errors"]
    loop = "" if st["loop"] is None else f", loop to state {st['loop']}"
    err = (f"mean joint error {e['mean_joint_error_mm']:.1f} mm over "
           f"{e['frames_compared']} frames" if e else "no truth to compare with")
    return (f"capture: {r['input']} -> {args.out}: {st['states']} state(s) "
            f"({', '.join(st['transitions'])}{loop}); {err}; "
            f"{r['timings']['total_s']:.0f} s")
