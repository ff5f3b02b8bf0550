"""Per-clip retargeting error table: our 15 markers vs the clip's 15 evaluation markers.

    .venv/bin/python scripts/retarget_report.py [--body vondrak18] [--frames N] [CLIP ...]

Default clips: every .bvh and .amc under ../shared/data/mocap (DeepMimic JSON is not a
skeleton clip). Prints one row per clip and mode: frames, height estimate, mean / 95th
percentile / max marker error (mm), IK time per frame (ms, after compilation; the first
clip also pays the compile) and the total wall time.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from physcap_jax.mocap.load import load_clip  # noqa: E402
from physcap_jax.mocap.retarget import retarget_clip  # noqa: E402

__all__ = ["main"]

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "mocap")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("clips", nargs="*")
    ap.add_argument("--body", default="vondrak18", choices=("vondrak18", "vondrak13"))
    ap.add_argument("--frames", type=int, default=None, help="first N frames only")
    ap.add_argument("--modes", default="segments+cal",
                    help="comma list of height, segments, segments+cal (default: %(default)s)")
    args = ap.parse_args(argv)
    clips = args.clips or sorted(glob.glob(os.path.join(DATA, "*", "*.bvh"))
                                 + glob.glob(os.path.join(DATA, "*", "*.amc")))
    print(f"{'clip':34s} {'mode':13s} {'frames':>6s} {'height':>6s} {'mean':>6s} {'p95':>6s} "
          f"{'max':>6s} {'ms/frame':>8s} {'wall_s':>6s}  (errors in mm)")
    means = []
    for path in clips:
        try:
            clip = load_clip(path)
        except (ValueError, FileNotFoundError) as e:
            print(f"{os.path.basename(path):34s} skipped: {e}")
            continue
        if args.frames:
            clip = clip.frames(0, min(args.frames, clip.n_frames))
        for mode in args.modes.split(","):
            scale = "segments" if mode.startswith("segments") else mode
            t0 = time.perf_counter()
            try:
                res = retarget_clip(clip, args.body, scale=scale, calibrate=mode.endswith("+cal"))
            except ValueError as e:
                print(f"{os.path.basename(path):34s} {mode:13s} failed: {e}")
                continue
            wall = time.perf_counter() - t0
            e = res.marker_error * 1e3
            means.append(e.mean())
            print(f"{clip.skeleton + '/' + os.path.basename(path):34s} {mode:13s} "
                  f"{clip.n_frames:6d} {res.body.height:6.3f} {e.mean():6.1f} "
                  f"{np.percentile(e, 95):6.1f} {e.max():6.1f} "
                  f"{res.info['ik_s_per_frame'] * 1e3:8.1f} {wall:6.1f}", flush=True)
    if means:
        print(f"mean over rows: {np.mean(means):.1f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
