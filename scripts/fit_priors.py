"""Train the motion priors from real mocap: activity PCA pose spaces (thesis 5.4.1.2) and
the exemplar database (thesis 4.2.2.1), from clips retargeted onto a body model.

    .venv/bin/python scripts/fit_priors.py --out runs/priors [--body vondrak18]
        [--activity walk=cmu/02_01.bvh,sfu/0005_Walking001.bvh ...] [--frames N]

Clip paths are relative to ../shared/data/mocap. Writes OUT/pca_<activity>.npz,
OUT/pca_identity.npz and OUT/exemplars.npz, and prints per activity the number of PCA
components for 95 % of the variance (angles q[3:] as in the thesis, and heading-free q[4:]).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax.numpy as jnp  # noqa: E402

from physcap_jax.mocap.exemplars import build_database, predict, save_database  # noqa: E402
from physcap_jax.mocap.load import load_clip  # noqa: E402
from physcap_jax.mocap.pca import fit_pca, identity_space, pose_angles, save_space  # noqa: E402
from physcap_jax.mocap.retarget import resample, retarget_clip  # noqa: E402

__all__ = ["main"]

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "mocap")
DEFAULT = {
    "walk": "cmu/02_01.bvh,sfu/0005_Walking001.bvh,snu/wd2_WalkForwardNormal00.bvh,"
            "mass/walk.bvh",
    "jog": "sfu/0005_Jogging001.bvh,mass/run.bvh,snu/wd2_1foot_contact_run.bvh",
    "jump": "cmu/131_03.bvh,snu/wd2_short_broad_jump.bvh",
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--body", default="vondrak18", choices=("vondrak18", "vondrak13"))
    ap.add_argument("--activity", action="append", default=None,
                    help="NAME=clip,clip (default: walk, jog, jump sets)")
    ap.add_argument("--frames", type=int, default=None, help="first N frames per clip")
    ap.add_argument("--fps", type=float, default=30.0,
                    help="common rate of the exemplar pairs (default: %(default)s)")
    ap.add_argument("--k", type=int, default=8, help="neighbours in the held-out check")
    args = ap.parse_args(argv)
    acts = dict(a.split("=", 1) for a in args.activity) if args.activity else DEFAULT
    os.makedirs(args.out, exist_ok=True)
    motions = []
    print(f"{'activity':9s} {'clips':>5s} {'frames':>6s} {'k(q[3:])':>9s} {'k(q[4:])':>9s} "
          f"{'marker err mm':>13s}")
    for name, clips in acts.items():
        qs, errs = [], []
        for rel in clips.split(","):
            clip = load_clip(os.path.join(DATA, rel))
            if args.frames:
                clip = clip.frames(0, min(args.frames, clip.n_frames))
            t0 = time.perf_counter()
            res = retarget_clip(clip, args.body)
            res.info["source"] = rel
            res = resample(res, args.fps)
            print(f"  {rel}: {clip.n_frames} frames, {res.marker_error.mean() * 1e3:.1f} mm, "
                  f"{time.perf_counter() - t0:.1f} s", flush=True)
            qs.append(res.q)
            errs.append(res.marker_error.mean())
            motions.append(res)
        q = np.concatenate(qs)
        sp = fit_pca(pose_angles(q, "all"), name=name, root="all")
        sp4 = fit_pca(pose_angles(q, "pitch_roll"), name=name, root="pitch_roll")
        save_space(os.path.join(args.out, f"pca_{name}.npz"), sp)
        print(f"{name:9s} {len(qs):5d} {len(q):6d} {sp.dim:9d} {sp4.dim:9d} "
              f"{np.mean(errs) * 1e3:13.1f}", flush=True)
    ndof = motions[0].q.shape[1]
    save_space(os.path.join(args.out, "pca_identity.npz"), identity_space(ndof - 3))
    db = build_database(motions)
    save_database(os.path.join(args.out, "exemplars.npz"), db)
    print(f"exemplars: {db.size} pairs, sigma {float(db.sigma):.3f} -> {args.out}")
    # held-out check: the second half of each clip, its next joint angles predicted by
    # kernel regression (eq. 4.4, k = --k) from a database of the other clips plus the clip's
    # first half, against holding the current pose (q_{t+1} = q_t)
    print(f"{'held-out 2nd half of':34s} {'pred rad':>9s} {'delta rad':>9s} {'hold rad':>9s}  "
          "(mean |q_t+1 - .| over joint angles)")
    for i, res in enumerate(motions):
        h = res.q.shape[0] // 2
        train = [m for j, m in enumerate(motions) if j != i] + [(res.q[:h], res.qdot[:h])]
        others = build_database(train)
        q = jnp.asarray(res.q[h:-1], jnp.float32)
        qd = jnp.asarray(res.qdot[h:-1], jnp.float32)
        pred = np.asarray(predict(others, q, qd, k=args.k))
        e_pred = np.mean(np.abs(pred[:, 6:] - res.q[h + 1:, 6:]))
        pred_d = np.asarray(predict(others, q, qd, k=args.k, mode="delta"))
        e_delta = np.mean(np.abs(pred_d[:, 6:] - res.q[h + 1:, 6:]))
        e_hold = np.mean(np.abs(res.q[h:-1, 6:] - res.q[h + 1:, 6:]))
        print(f"{res.info.get('source', str(i)):34s} {e_pred:9.4f} {e_delta:9.4f} {e_hold:9.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
