"""Frames of a video stacked into one image (the figures of docs/tracking.md).

    .venv/bin/python scripts/overlay_frames.py VIDEO 0,50,99 OUT.png [--colours 16]

Reads the frames with OpenCV, stacks them top to bottom and writes a PNG quantised to
--colours colours (the overlays have few; 0 keeps full colour).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("video")
    ap.add_argument("frames", help="comma-separated frame indices")
    ap.add_argument("out")
    ap.add_argument("--colours", type=int, default=16)
    args = ap.parse_args(argv)
    import cv2
    from PIL import Image

    want = [int(f) for f in args.frames.split(",")]
    cap = cv2.VideoCapture(args.video)
    got, i = {}, 0
    while len(got) < len(want):
        ok, frame = cap.read()
        if not ok:
            break
        if i in want:
            got[i] = frame
        i += 1
    missing = [f for f in want if f not in got]
    if missing:
        print(f"{args.video}: frames {missing} not found ({i} frames)", file=sys.stderr)
        return 2
    im = Image.fromarray(np.concatenate([got[f] for f in want], 0)[..., ::-1])
    if args.colours:
        im = im.quantize(args.colours)
    im.save(args.out, optimize=True)
    print(f"{args.out}: frames {args.frames} of {args.video}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
