"""`physcap silhouettes` and `physcap render`: the commands that make capture directories.

Registered by :mod:`physcap_jax.cli.main`; heavy
modules (OpenCV, JAX) are imported inside the handlers so that ``--help`` stays fast.
"""

from __future__ import annotations

import argparse

from physcap_jax.cli.args import nonneg_int as _nonneg_int
from physcap_jax.cli.args import output_dir
from physcap_jax.cli.args import paragraphs as _paragraphs
from physcap_jax.cli.args import positive_float as _positive_float
from physcap_jax.cli.args import positive_int as _positive_int
from physcap_jax.cli.args import unit_interval as _unit_interval

__all__ = ["register", "run_render", "run_silhouettes"]


def _roi(text: str) -> tuple[int, int, int, int]:
    try:
        v = tuple(int(round(float(s))) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,w,h integers, got {text!r}") from None
    if len(v) != 4 or v[2] < 2 or v[3] < 2 or v[0] < 0 or v[1] < 0:
        raise argparse.ArgumentTypeError(f"expected x,y,w,h with x, y >= 0, w, h >= 2, "
                                         f"got {text!r}")
    return v


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(s) for s in text.lower().replace(",", "x").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 160x90, got {text!r}") from None
    if w < 2 or h < 2:
        raise argparse.ArgumentTypeError(f"width and height must be >= 2, got {text!r}")
    return w, h


def register(sub, fmt) -> None:
    """Adds the `silhouettes` and `render` sub-commands."""
    s = sub.add_parser(
        "silhouettes", formatter_class=fmt,
        help="background subtraction of videos -> capture directory",
        description=_paragraphs(
            "Background subtraction of one video per camera (synchronised, same frame "
            "rate) into a capture directory (docs/formats.md): masks.npz (uint8 (V, T, H, W) in "
            "{0, 1}, fps), camera.json or cameras.json (K cropped to --roi and scaled to "
            "the working resolution), init.json only with --init, preview.mp4 (the masks "
            "over the video) and, with --frames, frames/view<v>/<i:06d>.png at the working "
            "resolution.",
            "Methods: thesis (thesis 5.5: mean colour image and intensity gradient of the "
            "background, one 5-D covariance over the image, Mahalanobis threshold), mog2 "
            "and knn (OpenCV, primed with the background image, then one online pass that "
            "learns while it labels). Background: --background (clean "
            "plate) or the per-pixel temporal median of the video."),
        epilog=_paragraphs(
            "Without --camera a level pinhole camera is assumed (--hfov, --camera-height; "
            "its name in camera.json says so): fine for 2-D inspection, not a calibration. "
            "Without --init no init.json is written: `track` and `capture` need one, so "
            "give the first-frame pose (the 15 evaluation markers, in order) when it is known.",
            "Exit status 2 (nothing written) on an unreadable or empty video, a camera "
            "count that differs from the number of videos, or a bad option."))
    s.add_argument("videos", nargs="+", metavar="VIDEO", help="video files, one per camera")
    s.add_argument("--out", required=True, metavar="CAPTURE", help="capture directory")
    s.add_argument("--camera", metavar="CAM", default=None,
                   help="camera.json | cameras.json | Calib.qca.txt (Qualisys), cameras in "
                        "the order of the videos (default: an assumed level camera)")
    s.add_argument("--method", choices=("thesis", "mog2", "knn"), default="thesis",
                   help="background subtraction method (default: %(default)s)")
    s.add_argument("--threshold", type=_positive_float, default=None, metavar="X",
                   help="thesis: Mahalanobis distance (default 12); mog2: varThreshold "
                        "(default 64); knn: dist2Threshold (default 1600)")
    s.add_argument("--background", nargs="+", metavar="IMG", default=None,
                   help="clean plate image(s) or video(s), one per video (first frame "
                        "used; default: temporal median of each video)")
    s.add_argument("--roi", type=_roi, action="append", default=None, metavar="x,y,w,h",
                   help="region of interest in video pixels; once for all videos or once "
                        "per video (default: the whole image)")
    s.add_argument("--largest", action="store_true",
                   help="keep only the largest connected component (and those >= 1/4 of "
                        "its area)")
    s.add_argument("--open", type=_nonneg_int, default=3, metavar="PX", dest="open_px",
                   help="morphological opening kernel at the processing resolution "
                        "(default: %(default)s; 0 off)")
    s.add_argument("--close", type=_nonneg_int, default=7, metavar="PX", dest="close_px",
                   help="morphological closing kernel (default: %(default)s; 0 off)")
    s.add_argument("--no-fill", action="store_true", help="do not fill holes in silhouettes")
    s.add_argument("--proc-width", type=_positive_int, default=640, metavar="PX",
                   help="width at which the subtraction runs (default: %(default)s, "
                        "never upscaled)")
    s.add_argument("--width", type=_positive_int, default=160, metavar="W",
                   help="working (mask) width; the height keeps the ROI's aspect ratio "
                        "(default: %(default)s, i.e. 160x90 for 16:9)")
    s.add_argument("--size", type=_size, default=None, metavar="WxH",
                   help="exact working size instead of --width (K scaled per axis)")
    s.add_argument("--fps", type=_positive_float, default=None,
                   help="frame rate (default: the video's)")
    s.add_argument("--start", type=_nonneg_int, default=0, help="first frame (default 0)")
    s.add_argument("--max-frames", type=_positive_int, default=None, metavar="N",
                   help="at most N frames (default: all)")
    s.add_argument("--init", metavar="INIT.json", default=None,
                   help="first-frame pose {\"joints\": 15 x [x, y, z]} to copy into the "
                        "capture (validated)")
    s.add_argument("--hfov", type=_positive_float, default=60.0, metavar="DEG",
                   help="assumed horizontal field of view without --camera (default 60)")
    s.add_argument("--camera-height", type=_positive_float, default=1.6, metavar="M",
                   help="assumed camera height without --camera (default 1.6 m)")
    s.add_argument("--frames", action="store_true",
                   help="also write frames/ at the working resolution")
    s.add_argument("--no-preview", action="store_true", help="do not write preview.mp4")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(handler=run_silhouettes, check=_check_silhouettes)

    r = sub.add_parser(
        "render", formatter_class=fmt,
        help="synthetic capture directory from a motion (or mocap clip)",
        description=_paragraphs(
            "Render the body model of MOTION.npz (body_pos, body_quat of its parts) as hard "
            "silhouettes at each camera's resolution and write a capture directory: "
            "masks.npz, camera(s).json, truth.npz (the motion's 15 joints), init.json "
            "(first-frame joints), preview.mp4.",
            "--corrupt SEVERITY in [0, 1] imitates background subtraction: boundary "
            "noise, erosion/dilation, holes, spurious blobs and missing limbs, growing "
            "with SEVERITY (0 = the clean masks); deterministic for a given --seed.",
            "CLIP.bvh (or .amc with its .asf beside it) is read by physcap_jax.mocap and "
            "retargeted to vondrak18 (as `physcap retarget`) before rendering; truth.npz "
            "then holds the retargeted body's markers (consistent with the masks), and "
            "the summary reports their mean distance to the clip's own markers.",
            "--size WxH or --scale S render below the cameras' own resolution (the time "
            "grows with the pixel count: --scale 0.25 renders a 1088x1920 lab camera at "
            "272x480, about 20 times faster); the cameras written to the capture are the "
            "resized ones (K scaled per axis)."))
    r.add_argument("motion", metavar="MOTION.npz|CLIP.bvh",
                   help="motion file (motion.npz, .bvh or .amc)")
    r.add_argument("--camera", required=True, metavar="CAM",
                   help="camera.json | cameras.json | Calib.qca.txt (Qualisys), one view per "
                        "camera; masks at each camera's width x height unless --size or "
                        "--scale")
    scale = r.add_mutually_exclusive_group()
    scale.add_argument("--size", type=_size, default=None, metavar="WxH",
                       help="render every view at W x H pixels (K scaled per axis, as "
                            "`silhouettes --size`)")
    scale.add_argument("--scale", type=_positive_float, default=None, metavar="S",
                       help="render every view at S times its camera's size (K scaled; e.g. "
                            "0.25 turns 1088x1920 into 272x480)")
    r.add_argument("--out", required=True, metavar="CAPTURE", help="capture directory")
    r.add_argument("--fps", type=_positive_float, default=None,
                   help="resample the motion by time to this rate (linear positions, "
                        "slerp orientations; default: the motion's fps)")
    r.add_argument("--corrupt", type=_unit_interval, default=0.0, metavar="SEVERITY",
                   help="silhouette corruption severity in [0, 1] (default 0: clean)")
    r.add_argument("--seed", type=int, default=0, help="corruption seed (default 0)")
    r.add_argument("--frames", action="store_true",
                   help="also write frames/ (the clean silhouettes as images)")
    r.add_argument("--no-preview", action="store_true", help="do not write preview.mp4")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.set_defaults(handler=run_render, check=_check_capture)


def _check_capture(args) -> None:
    output_dir(args.out, replaced=True)


def _check_silhouettes(args) -> None:
    _check_capture(args)
    if args.proc_width < 8:
        raise ValueError(f"--proc-width: must be >= 8, got {args.proc_width}")


def run_silhouettes(args) -> str:
    """Handler of `physcap silhouettes`; returns the one-line summary."""
    from physcap_jax.vision.silhouettes import SilhouetteOptions, silhouettes_to_capture

    opts = SilhouetteOptions(method=args.method, threshold=args.threshold,
                             open_px=args.open_px, close_px=args.close_px,
                             fill_holes=not args.no_fill, largest=args.largest,
                             proc_width=args.proc_width)
    r = silhouettes_to_capture(
        args.videos, args.out, camera=args.camera, opts=opts, backgrounds=args.background,
        roi=args.roi, width=args.width, size=args.size, fps=args.fps, start=args.start,
        max_frames=args.max_frames, init=args.init, hfov_deg=args.hfov,
        camera_height=args.camera_height, write_frames=args.frames,
        preview=not args.no_preview, progress=not args.no_progress)
    fg = ", ".join(f"{100 * f:.1f}%" for f in r["fg_fraction"])
    notes = []
    if not r["init"]:
        notes.append("no init.json (give --init before track/capture)")
    if r["assumed_camera"]:
        notes.append("assumed camera (no --camera)")
    if r["truncated_from"]:
        notes.append(f"views truncated to {r['frames']} frames (lengths {r['truncated_from']})")
    w, h = r["size"]
    return (f"silhouettes ({r['method']}): {r['views']} view(s) x {r['frames']} frames at "
            f"{r['fps']:g} fps, {w}x{h} -> {r['out']}; foreground {fg}; "
            f"{r['empty_frames']} empty mask(s)" + ("; " + "; ".join(notes) if notes else ""))


def run_render(args) -> str:
    """Handler of `physcap render`; returns the one-line summary."""
    from physcap_jax.app.synth import render_to_capture

    r = render_to_capture(args.motion, args.camera, args.out, fps=args.fps,
                          corrupt=args.corrupt, seed=args.seed, write_frames=args.frames,
                          preview=not args.no_preview, progress=not args.no_progress,
                          size=args.size, scale=args.scale)
    w = ", ".join(f"{c}x{h}" for c, h in r["sizes"])
    rt = r.get("retarget_error_mm")
    rt = "" if rt is None else f"; retargeted (markers {rt:.0f} mm from the clip's)"
    return (f"render: {r['frames']} frames at {r['fps']:g} fps of {r['body_model']}, "
            f"{r['views']} view(s) ({w}) -> {r['out']}; corruption {args.corrupt:g} "
            f"(seed {args.seed}); silhouette area {r['mean_area']:.0f} px/view/frame; "
            f"{r['empty_frames']} empty mask(s){rt}")
