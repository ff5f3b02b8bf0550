"""Accuracy figures of the physics core on vondrak18 (docs/accuracy.md):

- 5 s passive drops from 0.3 m with a sideways and a spinning velocity in `--drops`
  directions (one batch): joint-anchor gaps (RMS and worst), hinge/saddle axis errors,
  joint-limit overshoot (worst overall, median over the drops of each drop's worst),
  largest impact speed;
- a 2 s stand with hold motors: penetration of the supporting contacts into the ground.

Usage::

    python scripts/drop_report.py [--sweeps 16] [--box-contacts 4] [--omega 1] [--warm 0.8]
                                  [--momentum 0.8] [--limit-projection 0.2]
                                  [--dt 0.00833] [--drops 8]
                                  [--json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

__all__ = ["main"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweeps", type=int, default=16, help="PGS sweeps (default: 16)")
    p.add_argument("--box-contacts", type=int, default=4,
                   help="contact rows per box: its deepest corners (default: 4)")
    p.add_argument("--omega", type=float, default=1.0,
                   help="PGS over-relaxation (default: 1.0)")
    p.add_argument("--warm", type=float, default=0.8,
                   help="warm-start fraction of last step's impulses (default: 0.8)")
    p.add_argument("--momentum", type=float, default=0.8,
                   help="heavy-ball momentum between sweeps, 0 = plain PGS (default: 0.8)")
    p.add_argument("--dt", type=float, default=1.0 / 120.0,
                   help="time step in seconds (default: 1/120)")
    p.add_argument("--drops", type=int, default=8,
                   help="drops in different directions, run as one batch (default: 8)")
    p.add_argument("--limit-projection", type=float, default=0.2,
                   help="largest position correction onto a joint limit per DOF and step "
                        "(rad), 0 = velocity-level limit rows only (default: 0.2)")
    p.add_argument("--contact-erp", type=float, default=None,
                   help="contact stabilisation (fraction of a penetration corrected per "
                        "step; default: SolverOptions' default)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    a = p.parse_args()

    import jax
    import jax.numpy as jnp

    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.diagnostics import axis_errors, joint_gaps, limit_overshoot
    from physcap_jax.sim.model import SolverOptions, State, passive_control
    from physcap_jax.sim.setup import standing_world
    from physcap_jax.sim.step import rollout

    opt = SolverOptions(nsweeps=a.sweeps, box_contacts=a.box_contacts, omega=a.omega,
                        warm_factor=a.warm, momentum=a.momentum,
                        limit_projection=a.limit_projection,
                        **({} if a.contact_erp is None else {"contact_erp": a.contact_erp}))
    # vondrak18 standing on the ground with hold motors: the start of the drops (lifted
    # below) and of the standing test
    world = standing_world(options=opt, dt=a.dt)
    model, s = world.model, world.state
    n5, n2, n1 = (round(t / a.dt) for t in (5.0, 2.0, 1.0))
    # drop k: from 0.3 m, drifting at 0.3 m/s and spinning at 0.5 rad/s in horizontal
    # directions turned by k * 360 / drops degrees (drop 0: drift along +y, spin about +x)
    th = 2 * np.pi * np.arange(a.drops) / a.drops
    drift = 0.3 * np.stack([-np.sin(th), np.cos(th), 0 * th], 1)
    spin = 0.5 * np.stack([np.cos(th), np.sin(th), 0 * th], 1)
    dtype = s.xpos.dtype
    starts = State(jnp.broadcast_to(s.xpos.at[:, 2].add(0.3), (a.drops,) + s.xpos.shape),
                   jnp.broadcast_to(s.xquat, (a.drops,) + s.xquat.shape),
                   s.vel[None] + jnp.asarray(drift, dtype)[:, None],
                   s.angvel[None] + jnp.asarray(spin, dtype)[:, None],
                   jnp.zeros(a.drops, dtype), jnp.broadcast_to(s.lam, (a.drops,) + s.lam.shape))
    ctrl = passive_control(model)

    def one_drop(s):
        _, (traj, inf) = rollout(model, s, ctrl, n5)
        gaps = jax.vmap(lambda x, q: joint_gaps(model, x, q))(traj.xpos, traj.xquat)
        ax = jax.vmap(lambda q: axis_errors(model, q))(traj.xquat)
        ov = jax.vmap(lambda q: limit_overshoot(model, q))(traj.xquat)
        return gaps, ax, ov, inf

    gaps, ax, ov, inf = jit(jax.vmap(one_drop))(starts)  # (drops, T, ...)
    hs = [j for j, t in enumerate(model.topo.jnt_type) if t != "ball"]
    deg = 180 / jnp.pi
    per_drop_limit = deg * ov.max((1, 2))

    _, (_, sinf) = jit(lambda s: rollout(model, s, world.ctrl, n2))(world.state)
    pressed = sinf.contact_force[-n1:] > 0
    depth = jnp.where(pressed, -sinf.contact_point[-n1:, :, 2], 0.0)
    out = {
        "sweeps": a.sweeps, "box_contacts": a.box_contacts, "omega": a.omega,
        "warm": a.warm, "momentum": a.momentum, "dt": a.dt,
        "limit_projection": a.limit_projection, "contact_erp": opt.contact_erp,
        "drops": a.drops,
        "drop_gap_rms_mm": 1e3 * float(jnp.sqrt(jnp.mean(gaps ** 2))),
        "drop_gap_worst_mm": 1e3 * float(gaps.max()),
        "drop_gap_worst_per_drop_mm": [round(1e3 * float(x), 1) for x in gaps.max((1, 2))],
        "drop_axis_rms_deg": float(deg * jnp.sqrt(jnp.mean(ax[..., hs] ** 2))),
        "drop_axis_worst_deg": float(deg * ax.max()),
        "drop_limit_rms_deg": float(deg * jnp.sqrt(jnp.mean(ov ** 2))),
        "drop_limit_worst_deg": float(per_drop_limit.max()),
        "drop_limit_worst_median_deg": float(jnp.median(per_drop_limit)),
        "drop_limit_worst_per_drop_deg": [round(float(x), 2) for x in per_drop_limit],
        "drop_steps_limit_over_1deg": int(jnp.sum(ov.max(2) > jnp.pi / 180)),
        "drop_impact_max_m_s": float(inf.impact_speed.max()),
        "drop_nonfinite": bool(inf.nonfinite.any()),
        "stand_penetration_mean_mm": 1e3 * float(depth.sum() / jnp.maximum(pressed.sum(), 1)),
        "stand_penetration_max_mm": 1e3 * float(depth.max()),
    }
    if a.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:30s} {v:.3g}" if isinstance(v, float) else f"{k:30s} {v}")


if __name__ == "__main__":
    main()
