"""`physcap calibrate`: a camera from 2-D/3-D correspondences, or a Qualisys import.

Heavy imports (JAX, OpenCV) happen inside the handlers so that ``--help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path

from physcap_jax.cli.args import output_file
from physcap_jax.cli.args import paragraphs as _paragraphs
from physcap_jax.cli.args import positive_float as _positive_float
from physcap_jax.cli.args import positive_int as _positive_int

__all__ = ["register"]


def register(sub, fmt) -> None:
    """Adds the vision subcommands to the `physcap` parser (see physcap_jax/cli/main.py)."""
    c = sub.add_parser(
        "calibrate", formatter_class=fmt,
        help="camera from >= 6 2-D/3-D correspondences -> camera.json",
        description=_paragraphs(
            "Estimate a camera (OpenCV convention, docs/formats.md) from at least 6 "
            "correspondences between world points (metres) and pixels, and write it as "
            "camera.json. With known intrinsics (--K, --fx, or 'K' in the points file) "
            "cv2.solvePnP finds R, t; otherwise the direct linear transform (non-coplanar "
            "points) or a planar calibration (coplanar points; principal point at the image "
            "centre, fx = fy), refined by cv2.calibrateCamera, finds K as well. Prints the "
            "RMS and maximum reprojection error."),
        epilog=_paragraphs(
            "POINTS.json: {\"points\": [{\"world\": [x, y, z], \"image\": [u, v]}, ...]} or "
            "{\"world\": [[x, y, z], ...], \"image\": [[u, v], ...]}, optionally with "
            "\"width\", \"height\" and \"K\".",
            "POINTS.csv: a header naming the columns x,y,z,u,v (any order, other columns "
            "ignored), one correspondence per line.",
            "--qualisys FILE.qca.txt converts a Qualisys calibration instead (Pose2Sim's "
            "interpretation; cameras.json with every camera; no POINTS)."))
    c.add_argument("points", metavar="POINTS", nargs="?", default=None,
                   help="correspondences (.json or .csv)")
    c.add_argument("--width", type=_positive_int, default=None,
                   help="image width in pixels (or 'width' in POINTS.json)")
    c.add_argument("--height", type=_positive_int, default=None,
                   help="image height in pixels (or 'height' in POINTS.json)")
    c.add_argument("--K", dest="K_file", metavar="CAM.json", default=None,
                   help="known intrinsics: a camera.json whose K (resized to --width/--height "
                        "if its size differs) is used")
    c.add_argument("--fx", type=_positive_float, default=None, metavar="F",
                   help="known focal length in pixels (fy = fx, principal point at the centre)")
    c.add_argument("--distortion", action="store_true",
                   help="also estimate k1, k2 (needs many well-spread points)")
    c.add_argument("--qualisys", metavar="FILE.qca.txt", default=None,
                   help="convert a Qualisys calibration file instead of calibrating")
    c.add_argument("--out", metavar="CAMERA.json", default="camera.json",
                   help="output file (default: %(default)s; cameras.json form unless the name "
                        "is camera.json and there is one camera)")
    c.set_defaults(handler=_calibrate, check=_check)


def _check(args) -> None:
    output_file(args.out, "--out")


def _calibrate(args) -> str:
    import numpy as np

    from physcap_jax.io.camera import import_qualisys, load_cameras, save_cameras

    out = Path(args.out)
    if args.qualisys is not None:
        if args.points is not None:
            raise ValueError("give POINTS or --qualisys, not both")
        cams = import_qualisys(args.qualisys)
        if out.name == "camera.json" and len(cams) > 1:
            out = output_file(out.with_name("cameras.json"), "--out")
        save_cameras(out, cams)
        return (f"calibrate: {len(cams)} Qualisys cameras "
                f"({', '.join(c.name for c in cams)}) from {args.qualisys} -> {out}")
    if args.points is None:
        raise ValueError("POINTS (a .json or .csv correspondence file) is required")
    from physcap_jax.vision.calibrate import calibrate, load_correspondences

    world, image, extras = load_correspondences(args.points)
    width = args.width or extras.get("width")
    height = args.height or extras.get("height")
    for name, v in (("width", width), ("height", height)):
        if v is None:
            raise ValueError(f"{args.points}: image {name} unknown: give --{name} or "
                             f"'{name}' in the points file")
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{args.points}: field {name!r} must be a positive integer")
    K = None
    if args.K_file is not None:
        if args.fx is not None:
            raise ValueError("give --K or --fx, not both")
        cam0 = load_cameras(args.K_file)[0]
        if (cam0.width, cam0.height) != (width, height):
            cam0 = cam0.resized(width, height)
        K = cam0.K
    elif args.fx is not None:
        K = np.array([[args.fx, 0, (width - 1) / 2], [0, args.fx, (height - 1) / 2], [0, 0, 1]])
    elif "K" in extras:
        from physcap_jax.io.camera import as_matrix, check_K

        K = as_matrix(extras["K"], (3, 3), str(args.points), "K")
        check_K(K, str(args.points))
    res = calibrate(world, image, width, height, K=K, distortion=args.distortion)
    save_cameras(out, [res.camera])
    return (f"calibrate: {len(world)} points, {res.method}: RMS reprojection error "
            f"{res.rms:.3g} px (max {res.max_error:.3g}) -> {out}")
