"""Prediction error against the prediction horizon (thesis 4.3.2, Figs. 4.13-4.14): from
true dynamic poses [q_s, qdot_s] of a held-out clip, predict the pose h frames ahead with

- no motion (the smooth prior's mean): q_s;
- constant velocity: q_s + h dt qdot_s (root turned by its angular velocity);
- motion capture (kinematic prior, eq. 4.16 without noise): the exemplar regression
  iterated h times;
- active physics: the simulator under the tracking control of Algorithm 2 following the
  exemplar regression (policy always active, no noise);
- passive physics: the simulator with the motors off;
- physics tracking the truth: the same control with the clip's true next pose as the
  desired pose of every frame (how well Algorithm 2 follows ideal targets: the error of
  the control and simulation alone, without the exemplar regression's);

and report the mean marker error (mm) absolute and pelvis-relative at each horizon,
averaged over start frames (every `--stride` frames, all as one batch).

    .venv/bin/python scripts/track_prediction.py --clip runs/track/walk/motion.npz
        --prior-data runs/track/walk_sfu/motion.npz ... [--fps 30] [--horizon 15]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

__all__ = ["main"]


def _markers(kin, q):
    pos, mats = kin.forward_np(np.asarray(q, float))
    return pos[:, kin.markers_part] + np.einsum("tkij,kj->tki", mats[:, kin.markers_part],
                                                kin.markers_local)


def _err(kin, q, truth_q):
    a, b = _markers(kin, q), _markers(kin, truth_q)
    ab = np.linalg.norm(a - b, axis=-1).mean()
    rel = np.linalg.norm((a - a[:, :1]) - (b - b[:, :1]), axis=-1).mean()
    return 1000 * ab, 1000 * rel


def _prop_with(pm, key, parts):
    from physcap_jax.inference.physics import physics_propagate

    return physics_propagate(pm, key, parts, 0)


def _follow(pm, state, q_d):
    """One frame of the tracking control towards the given desired poses (P, ndof)."""
    import jax
    import jax.numpy as jnp

    from physcap_jax.control.tracking import pose_from_state
    from physcap_jax.inference.physics import simulate_frame

    final, _, _ = simulate_frame(pm, state, q_d, jnp.ones((q_d.shape[0],), q_d.dtype))
    q1, _ = jax.vmap(lambda s: pose_from_state(pm.layout, s))(final)
    return final, q1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clip", required=True, help="held-out motion.npz (vondrak18)")
    ap.add_argument("--prior-data", nargs="+", required=True)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--horizon", type=int, default=15, help="frames (default 15: 0.5 s)")
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--magic-root", action="store_true")
    ap.add_argument("--knn-mode", choices=("next", "delta", "accel"), default="next",
                    help="target of the exemplar regression (mocap.exemplars.predict)")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from physcap_jax.control.tracking import default_tracking_params, tracking_layout
    from physcap_jax.inference.checks import validity_check
    from physcap_jax.inference.kinematic import pose_velocity_world
    from physcap_jax.inference.likelihood import predict_pose
    from physcap_jax.inference.physics import (
        PhysicsModel,
        PhysicsParticles,
        states_from_poses,
    )
    from physcap_jax.inference.priors import load_prior_clip, prior_data
    from physcap_jax.io.motion import load_motion
    from physcap_jax.mocap.bodyclip import motion_body
    from physcap_jax.mocap.exemplars import build_database, predict
    from physcap_jax.sim.compile import jit as sim_jit
    from physcap_jax.sim.model import SolverOptions, build_model

    fps, H = args.fps, args.horizon
    body = motion_body(load_motion(args.clip), args.clip)
    q, qd = load_prior_clip(args.clip, "vondrak18", fps)
    pdata = prior_data(args.prior_data, "vondrak18", fps)
    db = build_database(pdata.clips)
    from physcap_jax.body.kinematics import Kinematics

    kin = Kinematics(body)
    starts = np.arange(0, len(q) - H, args.stride)
    P = len(starts)
    q0 = jnp.asarray(q[starts], jnp.float32)
    qd0 = jnp.asarray(qd[starts], jnp.float32)
    steps = int(round(120 / fps))
    model, _ = build_model(body, None, dt=1.0 / (fps * steps),
                           options=SolverOptions(root_motor=args.magic_root))
    pm = PhysicsModel(model, tracking_layout(body), validity_check(model, body), db,
                      default_tracking_params(root_magic=args.magic_root),
                      jnp.zeros(kin.ndof, jnp.float32), steps, fps, hybrid=False,
                      p_active=1.0, p_active_impact=1.0, knn_mode=args.knn_mode)
    prop = sim_jit(functools.partial(_prop_with, pm))
    knn = jax.jit(lambda a, b: predict(db, a, b, mode=args.knn_mode, fps=fps))
    vel = jax.jit(jax.vmap(lambda a, b: pose_velocity_world(a, b, fps)))
    cv = jax.jit(jax.vmap(lambda a, b, h: predict_pose(a, b, h / fps), in_axes=(0, 0, None)))
    preds = {"no motion": [], "constant velocity": [], "motion capture": [],
             "active physics": [], "passive physics": [], "physics tracking the truth": []}
    # kinematic mocap prior: iterate the regression
    cur, prev_vel = q0, qd0
    nd = kin.ndof
    for active, name in ((1.0, "active physics"), (0.0, "passive physics")):
        st = states_from_poses(pm, q0, qd0)
        parts = PhysicsParticles(st, q0, qd0, jnp.full((P,), active), jnp.zeros(P, bool),
                                 jnp.zeros((P, pm.layout.nchar), bool), jnp.ones(P, bool))
        if active == 0.0:
            pm2 = PhysicsModel(**{**pm.__dict__, "p_active": 0.0, "p_active_impact": 0.0})
            prop2 = sim_jit(functools.partial(_prop_with, pm2))
        else:
            prop2 = prop
        for h in range(1, H + 1):
            parts = prop2(jax.random.PRNGKey(h), parts)
            preds[name].append(np.asarray(parts.q))
    follow = sim_jit(functools.partial(_follow, pm))
    st = states_from_poses(pm, q0, qd0)
    for h in range(1, H + 1):
        st, qh = follow(st, jnp.asarray(q[starts + h], jnp.float32))
        preds["physics tracking the truth"].append(np.asarray(qh))
    for h in range(1, H + 1):
        preds["no motion"].append(np.asarray(q0))
        preds["constant velocity"].append(np.asarray(cv(q0, qd0, float(h))))
        nxt = knn(cur, prev_vel)
        prev_vel = vel(nxt, cur)
        cur = nxt
        preds["motion capture"].append(np.asarray(cur))
    print(f"clip {args.clip}: {P} start frames, horizon 1..{H} frames at {fps:g} fps; "
          "marker error mm (absolute / relative)")
    hs = [h for h in (2, 3, 6, 9, 12, 15) if h <= H]
    print(f"{'predictor':26s} " + " ".join(f"{h / fps:>11.2f}s" for h in hs))
    for name, seq in preds.items():
        cells = []
        for h in hs:
            truth = q[starts + h]
            a, r = _err(kin, np.asarray(seq[h - 1], float).reshape(P, nd), truth)
            cells.append(f"{a:5.0f}/{r:5.0f}")
        print(f"{name:26s} " + " ".join(f"{c:>12s}" for c in cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
