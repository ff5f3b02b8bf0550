"""`physcap export` and `physcap evaluate` (docs/formats.md, command table).

Heavy modules are imported inside the handlers so ``physcap --help`` stays fast.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from physcap_jax.cli.args import output_dir, output_file
from physcap_jax.cli.args import paragraphs as _p

__all__ = ["register"]


def register(sub, fmt) -> None:
    """Adds ``export`` and ``evaluate`` to the ``physcap`` subparsers."""
    e = sub.add_parser(
        "export", formatter_class=fmt, help="motion.npz -> BVH / glTF (GLB) / mp4",
        description=_p(
            "Export a motion.npz of a body model (vondrak18, vondrak13) as a BVH file, an "
            "animated glTF binary (GLB) and/or an mp4 video. Give at least one of --bvh, "
            "--glb, --mp4, or --out DIR for all three (DIR/<motion name>.bvh/.glb/.mp4)."),
        epilog=_p(
            "BVH: the body model's hierarchy (parts as joints at their rest joint centres, "
            "End Sites at the far ends of leaf parts), Y UP (world +x forward -> BVH +z, "
            "world +y left -> BVH +x), centimetres, root Xposition Yposition Zposition "
            "Zrotation Yrotation Xrotation, other joints Zrotation Yrotation Xrotation "
            "(intrinsic, degrees), joint rotations relative to the parent from body_quat; "
            "joints that a rigid skeleton would misplace by more than 0.5 mm (simulation "
            "drift) get 6 channels, positions first, unless --bvh-rigid. "
            "Re-imports (physcap retarget, physcap evaluate, any BVH tool) to the same "
            "joint positions.",
            "GLB: glTF 2.0, one node per part with its capsule/box/sphere mesh, under a root "
            "node turning z-up into glTF's y-up; one animation with LINEAR translation and "
            "rotation samplers per part (t = i / fps).",
            "MP4: the preview renderer (OpenCV, mp4v), at most 60 frames/s; the camera "
            "follows the centre of mass (com) smoothly unless --camera fixed; the world "
            "drawn (ground grid, static boxes, free objects) is that of --scene, else of a "
            "scene.yaml beside MOTION.npz (physcap demo writes one), else the motion's own "
            "static environment (env_planes, env_boxes: ground and boxes, no objects), else "
            "the ground plane z = 0 (z = ground_height for a retargeted motion).",
            "Files are written atomically; bad input exits with status 2 and writes nothing."))
    e.add_argument("motion", metavar="MOTION.npz", help="motion file (motion.npz)")
    e.add_argument("--bvh", metavar="OUT.bvh", default=None, help="write a BVH file")
    e.add_argument("--glb", metavar="OUT.glb", default=None, help="write an animated GLB file")
    e.add_argument("--mp4", metavar="OUT.mp4", default=None, help="render an mp4 video")
    e.add_argument("--bvh-rigid", action="store_true",
                   help="BVH: position channels on the root only (default: also on joints "
                        "a rigid skeleton would misplace by more than 0.5 mm)")
    e.add_argument("--camera", choices=("follow", "fixed"), default="follow",
                   help="mp4: a camera that follows the centre of mass, or the fixed view "
                        "of the first frame (default: %(default)s)")
    e.add_argument("--scene", metavar="WORLD", default=None,
                   help="mp4: the world to draw: SCENE.yaml, CONTROLLER.json or ENV.yaml "
                        "(default: scene.yaml beside MOTION.npz if there is one, else the "
                        "motion's env_planes/env_boxes, else the ground plane)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar (mp4)")
    e.add_argument("--out", metavar="DIR", default=None,
                   help="directory for all three formats (names from MOTION; default: none)")
    e.set_defaults(handler=_export, check=_export_targets)

    v = sub.add_parser(
        "evaluate", formatter_class=fmt, help="pose errors and plausibility -> JSON on stdout",
        description=_p(
            "Compare a motion with a reference: a capture truth.npz (joints (T, 15, 3), "
            "fps), another motion.npz, or a mocap clip (.bvh, .amc with <subject>.asf "
            "beside it; its 15 evaluation markers). MOTION may be any of these too, e.g. an "
            ".npz of another tool with only joints and fps. Prints one JSON object on stdout, "
            "the summary on stderr, and a warning on stderr when the two cover different "
            "frames (only the common time span is compared)."),
        epilog=_p(
            "Keys: mpjpe_mm, mpjpe_rel_mm (pelvis subtracted), max_error_mm, per_marker_mm, "
            "frames (= frames_compared), frames_motion, frames_truth, frames_truth_used (truth "
            "frames within the compared span), frame_matching (index when the rates agree; "
            "else the truth is linearly interpolated at the motion's times, frames outside "
            "its time span dropped), "
            "fps, truth_fps, jitter_m_s2 and truth_jitter_m_s2 (mean marker acceleration, "
            "each at its own rate) and jitter_ratio; when body states are present: "
            "foot_skate_mm_s (mean horizontal foot speed while in contact; contact from the "
            "motion's contact array, or from a 2 cm height threshold: contact_source), "
            "foot_skate_frames, penetration_max_mm, penetration_mean_mm, penetration_frames "
            "(lowest collision geometry below z = 0; markers when there is no body), "
            "penetration_source; the same figures of the reference prefixed truth_.",
            "See physcap_jax/mocap/metrics.py for the definitions."))
    v.add_argument("motion", metavar="MOTION",
                   help="the motion to evaluate: motion.npz, .npz with joints and fps, "
                        ".bvh or .amc")
    v.add_argument("truth", metavar="TRUTH", help="truth.npz, motion.npz, .bvh or .amc")
    v.set_defaults(handler=_evaluate)


def _export_targets(args) -> dict[str, str | None]:
    """{format: output file or None}, checked (suffixes, writable paths)."""
    targets = {"bvh": args.bvh, "glb": args.glb, "mp4": args.mp4}
    option = {k: f"--{k}" for k in targets}
    if args.out is not None:
        output_dir(args.out)
        stem = Path(args.motion).stem
        for k in targets:
            if targets[k] is None:
                targets[k] = str(Path(args.out) / f"{stem}.{k}")
                option[k] = "--out"
    if all(v is None for v in targets.values()):
        raise ValueError("nothing to write: give --bvh, --glb, --mp4 or --out DIR")
    if args.scene is not None and not Path(args.scene).is_file():
        raise ValueError(f"--scene {args.scene}: file not found")
    for k, v in targets.items():
        if v is not None:
            output_file(v, option[k])
            if Path(v).suffix.lower() != "." + k:
                raise ValueError(f"--{k} {v}: the file name must end in .{k}")
    return targets


def _export(args) -> str:
    from physcap_jax.app.export import (
        WORLD_FILE_NAME,
        assembled_body,
        export_bvh,
        export_glb,
        export_mp4,
        load_world,
    )
    from physcap_jax.io.motion import load_motion

    targets = _export_targets(args)
    if not Path(args.motion).is_file():
        raise FileNotFoundError(f"{args.motion}: motion file not found")
    motion = load_motion(args.motion)
    body = assembled_body(motion, args.motion)  # validate before writing anything
    world, world_src = None, None
    if targets["mp4"] is not None:
        beside = Path(args.motion).parent / WORLD_FILE_NAME
        world_src = args.scene if args.scene is not None else (
            str(beside) if beside.is_file() else None)
        if world_src is not None:
            world = load_world(world_src, motion["body_model"])
    done = []
    writers = {"bvh": export_bvh, "glb": export_glb, "mp4": export_mp4}
    for k, v in targets.items():
        if v is not None:
            extra = {"bvh": {"rigid": args.bvh_rigid},
                     "mp4": {"progress": not args.no_progress, "camera_mode": args.camera,
                             "world": world}}.get(k, {})
            writers[k](motion, v, source=args.motion, **extra)
            done.append(v)
    T = motion["body_pos"].shape[0]
    drawn = ""
    if targets["mp4"] is not None:
        own = "env_planes" in motion or "env_boxes" in motion
        drawn = (f"; mp4: {args.camera} camera, world of " + (
            world_src if world_src else "the motion (env_planes, env_boxes)" if own
            else "none (ground plane only)"))
    return (f"export: {T} frames ({T / motion['fps']:.2f} s) of {body.name} "
            f"(height {body.height:.3f} m) -> {', '.join(done)}{drawn}")


def _evaluate(args) -> str:
    from physcap_jax.mocap.metrics import evaluate_files, length_warning

    res = evaluate_files(args.motion, args.truth)
    args.json = True  # the summary goes to stderr, stdout carries only the JSON
    print(json.dumps(res, indent=1), flush=True, file=sys.stdout)
    warning = length_warning(res)
    if warning is not None:
        print(f"physcap evaluate: warning: {warning}", file=sys.stderr, flush=True)
    return (f"evaluate: {res['frames']} frames ({res['frame_matching']}): MPJPE "
            f"{res['mpjpe_mm']:.1f} mm, pelvis-relative {res['mpjpe_rel_mm']:.1f} mm")
