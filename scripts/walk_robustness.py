"""Robustness of the bundled walk (configs/controllers/walk.json) in changed worlds and
under pushes: prints one table (the numbers for docs).

    python scripts/walk_robustness.py                     # 40 s per world + push test
    python scripts/walk_robustness.py --seconds 10 --no-push

Worlds: the controller's own (flat ground), and each environment file of configs/envs/
(slope_up5, slope_down5, friction03, step_down10, carry13kg), each simulated for
`--seconds` (40) with `physcap_jax.app.replay.replay_scene` (the world `physcap replay
--env` builds) as one controlled rollout. Per world: whether it stayed up (head and
pelvis above 60 % of their initial heights above the ground plane, as in the push test),
the time of the fall, the distance walked (centre of mass along the initial facing
direction), the mean speed over the run after the first second, lateral drift, steps
taken (FSM transitions into a stance state), step length (distance / steps) and cadence
(steps per minute).

Then the thesis' push test (`physcap push-test`: a 0.4 s torso push every 4 s for 40 s,
largest surviving force per direction by bisection to 5 N), against the thesis' numbers
(210 N front, 294 N rear, 273 N right, 294 N left).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WALK = ROOT / "configs" / "controllers" / "walk.json"
ENVS = ("slope_up5", "slope_down5", "friction03", "step_down10", "carry13kg")
THESIS_PUSH = {"front": 210.0, "rear": 294.0, "right": 273.0, "left": 294.0}


def run_world(controller, env=None, seconds: float = 40.0, chunk_s: float = 0.5) -> dict:
    """Simulate the walk for `seconds` in its own world or with environment file `env`;
    returns the row of the table (module docstring)."""
    import jax
    import jax.numpy as jnp

    from physcap_jax.app.controller import (
        controller_from_file,
        controller_world,
        facing_direction,
    )
    from physcap_jax.app.pushtest import fall_heights, is_fallen
    from physcap_jax.app.replay import replay_scene
    from physcap_jax.control.policy import (
        controller_policy,
        initial_policy_state,
        initial_world_state,
    )
    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.step import rollout, zero_info

    _, cf = replay_scene(controller, env, (), seconds)
    model, info = controller_world(cf)
    structure, params = controller_from_file(cf, info)
    s = initial_world_state(model, info, params)
    nsteps = int(round(seconds / float(model.dt)))
    ps = initial_policy_state(structure, model, s, record=nsteps)  # FSM state per step
    inf = zero_info(model)
    facing = facing_direction(info, np.asarray(cf.q0))
    side = np.cross([0.0, 0.0, 1.0], facing)
    dt = float(model.dt)
    n = max(1, int(round(chunk_s / dt)))
    policy = controller_policy(structure)

    @jit
    def run(s, ps, inf, t0):
        final, _, ps, last = rollout(model, s, None, n, policy=policy, params=params,
                                     policy_state=ps, info=inf, t0=t0)
        return final, ps, last

    names = info.body.part_names
    head = names.index("head")
    nchar = info.body.nbody
    mass = np.asarray(model.body_mass)[:nchar]
    x0 = np.asarray(s.xpos)
    h0 = fall_heights(model, x0, head)
    com = lambda x: mass @ x[:nchar] / mass.sum()
    c0 = com(x0)
    # heights count from the ground plane (`app.pushtest.ground_height`: a slope's from
    # the slope, the step-down world's from its lower ground, 0.1 m below the start)
    done = 0
    t_fall = None
    c1 = None
    path = []
    t_wall = time.perf_counter()
    while done < nsteps:
        s, ps, inf = run(s, ps, inf, jnp.asarray(done, jnp.int32))
        done += n
        x = np.asarray(s.xpos)
        c = com(x)
        path.append(c)
        if abs(done * dt - 1.0) < 0.5 * n * dt:
            c1 = c
        if is_fallen(model, x, head, h0):
            t_fall = done * dt
            break
    jax.block_until_ready(s.xpos)
    wall = time.perf_counter() - t_wall
    trace = np.asarray(ps.trace_index)[:done]
    # a step: entering an early state (0 or 2) from another state
    steps = int(np.sum((trace[1:] != trace[:-1]) & (trace[1:] % 2 == 0)))
    c_end = path[-1]
    dist = float((c_end - c0) @ facing)
    t_end = done * dt
    speed = float((c_end - (c1 if c1 is not None else c0)) @ facing / max(t_end - 1.0, dt))
    return {"world": "flat" if env is None else Path(env).stem, "up": t_fall is None,
            "t_fall_s": t_fall, "seconds": t_end, "distance_m": round(dist, 2),
            "speed_m_s": round(speed, 3), "drift_m": round(float((c_end - c0) @ side), 2),
            "steps": steps, "step_length_m": round(dist / steps, 3) if steps else None,
            "cadence_per_min": round(60.0 * steps / t_end, 1) if t_end else None,
            "wall_s": round(wall, 1)}


def table(rows, push=None) -> str:
    head = ("world", "up", "fell at s", "distance m", "speed m/s", "drift m", "steps",
            "step m", "steps/min")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join(str(v) for v in (
            r["world"], "yes" if r["up"] else "no", r["t_fall_s"] or "-", r["distance_m"],
            r["speed_m_s"], r["drift_m"], r["steps"], r["step_length_m"],
            r["cadence_per_min"])) + " |")
    if push is not None:
        lines += ["", "| push from | survived N (0.4 s every 4 s, 40 s) | thesis N |",
                  "|---|---|---|"]
        for d in ("front", "rear", "right", "left"):
            if d in push:
                lines.append(f"| {d} | {push[d]:.0f} | {THESIS_PUSH[d]:.0f} |")
        lines.append(f"\npush test wall time: {push['wall_s']:.0f} s, {push['rounds']} "
                     "rounds")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default=str(WALK))
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--worlds", default="flat," + ",".join(ENVS))
    ap.add_argument("--no-push", action="store_true")
    ap.add_argument("--json", help="also write the rows and the push result here")
    a = ap.parse_args(argv)
    from physcap_jax.sim.compile import enable_cache

    enable_cache()
    rows = []
    for w in a.worlds.split(","):
        env = None if w == "flat" else ROOT / "configs" / "envs" / f"{w}.yaml"
        r = run_world(a.controller, env, a.seconds)
        print(json.dumps(r), flush=True)
        rows.append(r)
    push = None
    if not a.no_push:
        from physcap_jax.app.pushtest import push_test
        from physcap_jax.io.controller import load_controller

        try:
            push = push_test(load_controller(a.controller),
                             log=lambda m: print(m, flush=True))
            print(json.dumps({k: v for k, v in push.items() if k != "history"}), flush=True)
        except ValueError as e:  # it falls without any push: nothing to test
            print(f"push test: {e}", flush=True)
    print()
    print(table(rows, push))
    if a.json:
        Path(a.json).write_text(json.dumps({"worlds": rows, "push": push}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
