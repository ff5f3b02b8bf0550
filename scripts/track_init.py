"""init.json for a capture that has none (a real video): a rough first-frame pose for
`physcap track` / `physcap capture`.

    .venv/bin/python scripts/track_init.py CAPTURE [--frame 0] [--height 1.75]
        [--headings 24] [--force]

The body model (vondrak18, scaled to --height) in its rest pose, standing on z = 0 with
its pelvis above the point triangulated from the silhouette centroids of the frame in
all views (`eval_silhouettes.centroid_point`; needs >= 2 calibrated views), turned to
the one of --headings evenly spaced headings whose rendered silhouettes overlap the
observed ones best (mean IoU over the views, the hard rasterizer masks). Writes
CAPTURE/init.json (docs/formats.md: the 15 markers) and prints the heading, the IoU of
every heading tried and the centroid. The rest pose is only a start: the tracker's
initial particle spread and the likelihood do the rest, so a subject far from a standing
pose in the frame needs another frame or a hand-made init.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

__all__ = ["main", "rest_pose_at"]


def rest_pose_at(kin, xy, heading: float) -> np.ndarray:
    """q of the rest pose standing on z = 0 with the pelvis above `xy`, turned by
    `heading` (rad) about z."""
    q = np.asarray(kin.stand_pose(), float).copy()
    q[0:2] = xy
    q[3] = heading
    return q


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("capture")
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--height", type=float, default=1.75, help="subject height (m)")
    ap.add_argument("--headings", type=int, default=24)
    ap.add_argument("--force", action="store_true", help="replace an existing init.json")
    args = ap.parse_args(argv)
    import jax.numpy as jnp
    from eval_silhouettes import centroid_point

    from physcap_jax.body.kinematics import Kinematics
    from physcap_jax.body.models import get_body_model
    from physcap_jax.inference.tracker import pose_arrays
    from physcap_jax.io.atomic import atomic_open
    from physcap_jax.io.capture import load_capture
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    out = os.path.join(args.capture, "init.json")
    if os.path.exists(out) and not args.force:
        print(f"{out}: exists (--force replaces it)", file=sys.stderr)
        return 2
    c = load_capture(args.capture, require_init=False)
    if not 0 <= args.frame < c.masks.shape[1]:
        print(f"{args.capture}: --frame {args.frame} out of range 0..{c.masks.shape[1] - 1}",
              file=sys.stderr)
        return 2
    X, obs = centroid_point(c, args.frame)
    if X is None:
        print(f"{args.capture}: frame {args.frame}: silhouettes in fewer than 2 views",
              file=sys.stderr)
        return 2
    body = get_body_model("vondrak18", height=args.height)
    kin = Kinematics(body)
    heads = 2 * np.pi * np.arange(args.headings) / args.headings
    qs = np.stack([rest_pose_at(kin, X[:2], h) for h in heads])
    masks = np.asarray(Rasterizer(body).masks_from_q(jnp.asarray(qs, jnp.float32),
                                                     stack_cameras(c.cameras), hard=True))
    seen = c.masks[:, args.frame].astype(bool)[None]  # (1, V, H, W)
    mine = masks > 0.5
    iou = (mine & seen).sum((2, 3)) / np.maximum((mine | seen).sum((2, 3)), 1)
    score = iou.mean(1)
    best = int(np.argmax(score))
    joints = pose_arrays(body, qs[best][None])["joints"][0]  # the 15 markers
    with atomic_open(out, "w") as fh:
        json.dump({"joints": np.round(joints, 4).tolist()}, fh)
    print(f"{out}: rest pose at centroid ({X[0]:.2f}, {X[1]:.2f}) m (triangulated height "
          f"{X[2]:.2f} m), heading {np.degrees(heads[best]):.0f} deg, mean IoU "
          f"{score[best]:.3f} (per view {', '.join(f'{v:.2f}' for v in iou[best])}); "
          "IoU per heading: " + " ".join(f"{np.degrees(h):.0f}:{s:.2f}"
                                        for h, s in zip(heads, score)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
