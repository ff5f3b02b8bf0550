"""Synthetic captures for the tracking experiments (thesis 4.3): retargeted mocap clips
rendered with `physcap render` (app.synth.render_to_capture) into 160x90 capture
directories, monocular (a side view) and 4 views around the walk, clean and with
silhouette corruption.

    .venv/bin/python scripts/track_make_captures.py --out runs/track [--fps 30]
        [--clip walk=cmu/02_01.bvh] [--corrupt 0.5]

Clip paths are relative to ../shared/data/mocap. Writes OUT/<name>/motion.npz (the
retargeted clip) and OUT/<name>_<views>v[_noisy]/ capture directories; the cameras look
at the clip's mean pelvis position from 5 m, the first from the side of the mean walking
direction.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

__all__ = ["look_at_camera", "main", "ring_cameras"]

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "mocap")


def look_at_camera(centre, target, width=160, height=90, fov_deg=60.0) -> dict:
    """camera.json object of a pinhole camera at `centre` looking at `target` (z up)."""
    c, tg = np.asarray(centre, float), np.asarray(target, float)
    f = (tg - c) / np.linalg.norm(tg - c)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    fx = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    K = [[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]]
    return {"width": width, "height": height, "K": K, "R": R.tolist(),
            "t": (-R @ c).tolist(), "dist": [0.0] * 5}


def ring_cameras(q, n_views: int, distance: float = 5.0, height: float = 1.2):
    """Cameras around the motion's mean pelvis position, the first perpendicular to the
    mean walking direction."""
    target = q[:, :3].mean(0)
    target[2] = 0.9
    d = q[-1, :2] - q[0, :2]
    heading = np.arctan2(d[1], d[0]) if np.linalg.norm(d) > 0.2 else 0.0
    cams = []
    for v in range(n_views):
        a = heading - np.pi / 2 + 2 * np.pi * v / n_views
        centre = target + np.array([distance * np.cos(a), distance * np.sin(a), 0.0])
        centre[2] = height
        cams.append(look_at_camera(centre, target))
    return cams


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--clip", action="append", default=None, help="NAME=path (repeatable)")
    ap.add_argument("--corrupt", type=float, default=0.5)
    args = ap.parse_args(argv)
    from physcap_jax.app.synth import render_to_capture
    from physcap_jax.io.motion import save_motion
    from physcap_jax.mocap.load import load_clip
    from physcap_jax.mocap.retarget import retarget_clip

    clips = dict(c.split("=", 1) for c in args.clip) if args.clip else {"walk": "cmu/02_01.bvh"}
    for name, rel in clips.items():
        mdir = os.path.join(args.out, name)
        mpath = os.path.join(mdir, "motion.npz")
        if not os.path.isfile(mpath):
            os.makedirs(mdir, exist_ok=True)
            res = retarget_clip(load_clip(os.path.join(DATA, rel)), "vondrak18")
            arr = res.motion_arrays()
            # the capture's ground is z = 0 (docs/formats.md): move the clip's floor there
            g = arr["ground_height"]
            for key in ("joints", "body_pos", "com", "target_joints"):
                arr[key] = arr[key] - np.array([0.0, 0.0, g])
            arr["q"] = arr["q"].copy()
            arr["q"][:, 2] -= g
            arr["ground_height"] = 0.0
            save_motion(mpath, **arr)
        q = np.load(mpath)["q"]
        for nv in (1, 4):
            cams = ring_cameras(q, nv)
            cpath = os.path.join(args.out, f"{name}_cams{nv}.json")
            with open(cpath, "w") as fh:
                json.dump({"cameras": cams} if nv > 1 else cams[0], fh)
            for sev in (0.0, args.corrupt):
                out = os.path.join(args.out, f"{name}_{nv}v" + ("_noisy" if sev else ""))
                s = render_to_capture(mpath, cpath, out, fps=args.fps, corrupt=sev, seed=0,
                                      preview=False)
                print(f"{out}: {s['frames']} frames, {s['views']} views, mean area "
                      f"{s['mean_area']:.0f} px, empty {s['empty_frames']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
