"""`physcap plot`: a motion.npz over time as one figure (joint angles, centre of mass,
contacts, ground reaction force). matplotlib is imported inside the handler so that
``--help`` stays fast."""

from __future__ import annotations

from pathlib import Path

from physcap_jax.cli.args import output_file
from physcap_jax.cli.args import paragraphs as _paragraphs

__all__ = ["PLOT_SUFFIXES", "default_plot_path", "register", "write_plot"]

PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def register(sub, fmt) -> None:
    """Adds ``plot`` to the ``physcap`` subparsers."""
    p = sub.add_parser(
        "plot", formatter_class=fmt,
        help="motion.npz -> figure of joint angles, centre of mass, contacts, forces",
        description=_paragraphs(
            "Plot a motion.npz over time: joint angles of the legs, arms and trunk (q, "
            "degrees; right solid, left dashed), centre-of-mass height and velocity (com), "
            "foot and other contacts (contact) and the ground reaction force (grf, with the "
            "body weight when the motion holds its mass)."),
        epilog=_paragraphs(
            "Only fps is required: a panel whose key is absent (grf of a retargeted motion, "
            "or what another tool's .npz leaves out) says so, and the summary line lists "
            "what was left out. physcap simulate and physcap replay write the same figure "
            "as DIR/plot.png (--no-plot skips it).",
            "Exit status 2 (nothing written) for a missing or unreadable file, a key of the "
            "wrong shape, or an --out that cannot be written."))
    p.add_argument("motion", metavar="MOTION.npz", help="motion file")
    p.add_argument("--out", metavar="FILE.png", default=None,
                   help="output figure (.png, .pdf or .svg; default: MOTION with the suffix "
                        ".png, e.g. runs/walk/motion.png)")
    p.set_defaults(handler=_plot, check=_check)


def default_plot_path(motion: str) -> Path:
    """MOTION.npz -> MOTION.png beside it."""
    return Path(motion).with_suffix(".png")


def _out(args) -> Path:
    return Path(args.out) if args.out is not None else default_plot_path(args.motion)


def _check(args) -> None:
    out = _out(args)
    output_file(out, "--out")
    if out.suffix.lower() not in PLOT_SUFFIXES:
        raise ValueError(f"--out {out}: the file name must end in "
                         f"{', '.join(PLOT_SUFFIXES)}")
    if Path(args.motion).resolve() == out.resolve():
        raise ValueError(f"--out {out}: would overwrite the motion file")


def write_plot(motion_path: str, out: str | Path) -> list[str]:
    """Reads ``motion_path`` (:func:`physcap_jax.app.plot.load_plot_motion`) and writes its
    figure to ``out``; returns the notes about what was left out."""
    from physcap_jax.app.plot import load_plot_motion, plot_motion

    return plot_motion(load_plot_motion(motion_path), out, source=str(motion_path))


def _plot(args) -> str:
    from physcap_jax.app.plot import load_plot_motion, plot_motion

    out = _out(args)
    m = load_plot_motion(args.motion)
    notes = plot_motion(m, out, source=args.motion)
    what = f"{m['T']} frames ({(m['T'] - 1) / m['fps']:.2f} s at {m['fps']:g} fps)"
    return f"plot: {what} of {args.motion} -> {out}" + (
        f"; left out: {'; '.join(notes)}" if notes else "")
