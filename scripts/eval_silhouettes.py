"""Accuracy of the background subtraction methods.

``synthetic``: IoU against the true masks of ``synth.moving_ellipse_video`` (lossy mp4v,
pixel noise 4 grey levels), for every method and threshold given, with the temporal
median or a clean plate as the background, over several seeds.

``multiview CAPTURE``: a calibration-based consistency check of a multi-view capture
without ground truth: per frame, the silhouette centroids of all views are triangulated
(DLT on undistorted centroids) and reprojected; the reprojection error (pixels of the
working resolution) is small only when the masks of all views agree with one 3-D body
and the cameras (import, crop, scaling) are right.

    .venv/bin/python scripts/eval_silhouettes.py synthetic [--seeds 0 1 2]
    .venv/bin/python scripts/eval_silhouettes.py multiview runs/pose2sim_capture
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

__all__ = ["centroid_point", "main"]


def synthetic(seeds, thresholds) -> list[dict]:
    from physcap_jax.app.synth import moving_ellipse_video
    from physcap_jax.vision import silhouettes as S

    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            gt = moving_ellipse_video(Path(d) / "v.mp4", seed=seed,
                                      plate_path=Path(d) / "plate.mp4") > 0
            frames = S.read_video(Path(d) / "v.mp4")[0]
            plate = S.read_video(Path(d) / "plate.mp4")[0][1]
            for method in S.METHODS:
                for thr in thresholds.get(method, [S.DEFAULT_THRESHOLD[method]]):
                    for name, bg in (("median", None), ("plate", plate)):
                        m = S.extract_masks(frames, bg, S.SilhouetteOptions(method=method,
                                                                            threshold=thr))
                        iou = (m & gt).sum((1, 2)) / (m | gt).sum((1, 2))
                        rows.append({"seed": seed, "method": method, "threshold": thr,
                                     "background": name, "iou_mean": float(iou.mean()),
                                     "iou_min": float(iou.min())})
                        print(f"seed {seed} {method:6s} thr {thr:7g} {name:6s}: IoU mean "
                              f"{iou.mean():.3f} min {iou.min():.3f}", file=sys.stderr)
    return rows


def centroid_point(c, t: int):
    """The world point (3,) triangulated (DLT) from the silhouette centroids of frame t in
    the views of capture `c` (`io.capture.Capture`), and [(camera, centroid uv)] of the
    views with foreground; (None, obs) with fewer than 2 such views."""
    rows, obs = [], []
    for v, cam in enumerate(c.cameras):
        ys, xs = np.nonzero(c.masks[v, t])
        if len(xs) == 0:
            continue
        uv = np.array([xs.mean(), ys.mean()])
        xy = cv2.undistortPoints(uv.reshape(1, 1, 2), cam.K, cam.dist).reshape(2)
        P = np.hstack([cam.R, cam.t[:, None]])
        rows += [xy[0] * P[2] - P[0], xy[1] * P[2] - P[1]]
        obs.append((cam, uv))
    if len(obs) < 2:
        return None, obs
    X = np.linalg.svd(np.array(rows))[2][-1]
    return X[:3] / X[3], obs


def multiview(path) -> dict:
    from physcap_jax.io.capture import load_capture

    c = load_capture(path, require_init=False)
    V, T = c.masks.shape[:2]
    if V < 2:
        raise SystemExit("multiview: needs a capture with >= 2 views")
    errs, pts = [], []
    for t in range(T):
        X, obs = centroid_point(c, t)
        if X is None:
            continue
        for cam, uv in obs:
            rv, _ = cv2.Rodrigues(cam.R)
            p, _ = cv2.projectPoints(X.reshape(1, 1, 3), rv, cam.t, cam.K, cam.dist)
            errs.append(float(np.linalg.norm(p.reshape(2) - uv)))
        pts.append(X)
    pts = np.array(pts)
    out = {"capture": str(path), "views": V, "frames": T, "size": list(c.size),
           "reproj_px_median": float(np.median(errs)),
           "reproj_px_p90": float(np.percentile(errs, 90)), "reproj_px_max": float(max(errs)),
           "centroid_z_median_m": float(np.median(pts[:, 2])),
           "centroid_path_m": float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("synthetic")
    s.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    s.add_argument("--sweep", action="store_true", help="several thresholds per method")
    m = sub.add_parser("multiview")
    m.add_argument("capture")
    a = p.parse_args(argv)
    if a.what == "synthetic":
        thr = ({"thesis": [4, 8, 12, 20], "mog2": [16, 32, 64], "knn": [400, 800, 1600]}
               if a.sweep else {})
        print(json.dumps(synthetic(a.seeds, thr), indent=1))
    else:
        print(json.dumps(multiview(a.capture), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
