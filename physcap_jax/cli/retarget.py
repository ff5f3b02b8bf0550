"""``physcap retarget CLIP --body vondrak18 --out DIR`` (docs/formats.md, "Command line").

Registered by :mod:`physcap_jax.cli.main`.
Heavy modules (JAX) are imported inside the handler so ``physcap --help`` stays fast.
"""

from __future__ import annotations

import time
from pathlib import Path

from physcap_jax.cli.args import output_dir, whole_units
from physcap_jax.cli.args import paragraphs as _p
from physcap_jax.cli.args import positive_float as _positive_float

__all__ = ["register", "retarget_command"]


def register(sub, fmt) -> None:
    """Adds ``retarget`` to the ``physcap`` subparsers."""
    r = sub.add_parser(
        "retarget", formatter_class=fmt, help="mocap clip (BVH, ASF/AMC) -> motion.npz of a body",
        description=_p(
            "Retarget a mocap clip onto a body model and write DIR/motion.npz, placed in the "
            "clip's own world frame (z up, metres; not re-centred). CLIP is a .bvh file, or "
            "an .amc file with its ASF skeleton (--asf, default <subject>.asf beside it).",
            "Method: the body is scaled to the subject (height from the skeleton, then every "
            "segment to the clip's bone lengths), the pelvis/thorax/head markers are "
            "calibrated to the skeleton, and per-frame inverse kinematics (Levenberg-"
            "Marquardt, warm-started from the previous frame) matches our 15 markers and "
            "extra points (toes, hand ends), segment directions and (second pass) the "
            "clip's segment orientations, with a joint-limit penalty. See "
            "physcap_jax/mocap/retarget.py and docs/mocap_retarget.md."),
        epilog=_p(
            "motion.npz keys: fps, body_model, joints (T,15,3: our markers), q (T,ndof), "
            "body_pos (T,B,3), body_quat (T,B,4 wxyz), contact (T,B: lowest geom point "
            "within 3 cm of the floor and CoM slower than 0.4 m/s), com (T,3); extras: "
            "ground_height (the floor: median over frames of the body's lowest point, within "
            "+-5 cm of z=0), qdot "
            "(T,ndof, central differences; root angular velocity in world axes), "
            "target_joints (T,15,3: the clip's markers), marker_error (T,15, m), "
            "marker_error_mean_m, height, mass, body_scale (B,3: per-part scale of the "
            "height-scaled model), marker_offsets (15,3: calibrated marker offsets in their "
            "parts' frames), source.",
            "The summary line gives the mean and max marker error (our markers vs the "
            "clip's 15 evaluation markers). Bad input exits with status 2 and writes nothing."))
    r.add_argument("clip", metavar="CLIP", help="mocap clip: .bvh, or .amc (with --asf)")
    r.add_argument("--body", default="vondrak18", choices=("vondrak18", "vondrak13"),
                   help="body model (default: %(default)s)")
    r.add_argument("--out", metavar="DIR", required=True,
                   help="output directory, created if needed (writes DIR/motion.npz)")
    r.add_argument("--unit", default="auto",
                   help="length unit of the file: auto (from the leg length), m, cm, inch, "
                        "cmu, or metres per unit (default: %(default)s)")
    r.add_argument("--asf", metavar="F", default=None,
                   help="ASF skeleton of an AMC clip (default: <subject>.asf beside it)")
    r.add_argument("--fps", metavar="F", type=_positive_float, default=None,
                   help="frame rate of motion.npz; q is resampled linearly (default: the "
                        "clip's rate)")
    r.add_argument("--no-scale", action="store_true",
                   help="do not scale the body to the subject (1.75 m, or --height)")
    r.add_argument("--height", metavar="H", type=_positive_float, default=None,
                   help="subject height in m (default: estimated from the skeleton)")
    r.add_argument("--mass", metavar="M", type=_positive_float, default=75.0,
                   help="subject mass in kg (default: %(default)s)")
    r.add_argument("--scale", choices=("segments", "height"), default="segments",
                   help="segments: every segment to the clip's bone lengths; height: uniform "
                        "BodyModel.scaled (default: %(default)s)")
    r.add_argument("--no-calibrate", action="store_true",
                   help="keep the body model's pelvis/thorax/head marker offsets")
    r.add_argument("--frames", metavar="N", type=int, default=None,
                   help="only the first N frames (default: all)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(handler=retarget_command, check=_check)


def _check(args) -> None:
    output_dir(args.out, files=("motion.npz",))


def retarget_command(args) -> str:
    """Handler of ``physcap retarget``: returns the one-line summary."""
    import numpy as np

    from physcap_jax.io.motion import save_motion
    from physcap_jax.mocap.load import default_asf_path, load_clip
    from physcap_jax.mocap.retarget import resample, retarget_clip

    clip_path = Path(args.clip)
    if not clip_path.is_file():
        raise FileNotFoundError(f"{clip_path}: mocap clip not found")
    if args.asf is not None and not Path(args.asf).is_file():
        raise FileNotFoundError(f"{args.asf}: --asf skeleton not found")
    if args.asf is None and clip_path.suffix.lower() == ".amc" and \
            not default_asf_path(clip_path).is_file():
        raise FileNotFoundError(f"{clip_path}: AMC needs its ASF skeleton; "
                                f"{default_asf_path(clip_path)} not found (give it with --asf)")
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    clip = load_clip(clip_path, asf=args.asf, unit=args.unit)
    if args.frames is not None:
        clip = clip.frames(0, args.frames)
    if not np.all(np.isfinite(clip.positions)):
        raise ValueError(f"{clip_path}: positions: contain NaN or inf")
    scale = "none" if args.no_scale else args.scale
    from physcap_jax.app.progress import compile_then_bar

    t0 = time.perf_counter()
    # the first chunk of frames compiles the solver: a compile line, then the bar
    # (retarget_clip counts fractions of frames, one per pass; the bar shows whole ones)
    with compile_then_bar("the retargeting solver", clip.positions.shape[0], "retarget",
                          enabled=not args.no_progress) as update:
        res = retarget_clip(clip, args.body, scale=scale, height=args.height, mass=args.mass,
                            calibrate=not args.no_calibrate, progress=whole_units(update))
    if args.fps is not None and abs(args.fps - res.fps) > 1e-9:
        res = resample(res, args.fps)
    arrays = res.motion_arrays()
    arrays["source"] = np.str_(str(clip_path))
    out = Path(args.out) / "motion.npz"
    save_motion(out, **arrays)
    err = res.marker_error
    T = res.q.shape[0]
    return (f"retarget: {clip_path.name} ({clip.skeleton}) -> {out}: {T} frames at "
            f"{res.fps:g} fps, {res.body.name} height {res.body.height:.3f} m ({scale}), "
            f"marker error mean {err.mean() * 1e3:.1f} mm, max {err.max() * 1e3:.1f} mm, "
            f"{time.perf_counter() - t0:.1f} s")

