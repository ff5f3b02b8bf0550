"""What `SolverOptions.contact_skip` changes: the same worlds simulated with every contact
slot free (inf, the default) and with far slots pinned to zero (``--skip D``).

For each of `physcap bench sim`'s scenarios, ``--worlds`` worlds (each its own friction and
initial velocity, as the benchmark makes them) run ``--steps`` steps both ways in
`rollout_batch`; the report gives how many worlds end with different positions and the
largest difference. For world 0 it also steps both ways one step at a time and reports
the first step whose impulses differ, and the largest normal impulse that the unpinned
solve gave, in that step, to a slot the pinned run had pinned.

Usage (the package installed, as ``make`` does)::

    python scripts/contact_skip_report.py [--skip 0.02] [--worlds 64] [--steps 600]
"""

from __future__ import annotations

import argparse
import sys

import equinox as eqx
import jax
import numpy as np

from physcap_jax.bench.sim import SCENARIOS, _batched_inputs, _world
from physcap_jax.sim.compile import jit
from physcap_jax.sim.step import _pre_solve, rollout_batch, step

__all__ = ["main", "report"]


def _worlds(scenario, skip, n):
    world = _world(scenario, {"contact_skip": skip})
    friction, states = _batched_inputs(world, n, 1)
    return world, friction, states


def _final_positions(scenario, skip, n, nsteps):
    world, friction, states = _worlds(scenario, skip, n)
    model = eqx.tree_at(lambda m: m.plane_friction, world.model, friction[0])
    run = jit(lambda s: rollout_batch(model, s, world.ctrl, nsteps, chunk=None)[0])
    return np.asarray(run(states).xpos)


def _first_difference(scenario, skip, nsteps):
    """(step, largest unpinned normal impulse on a pinned slot (N s)) for world 0, or None
    when the two runs agree for nsteps steps."""
    runs = []
    for d in (float("inf"), skip):
        world, friction, states = _worlds(scenario, d, 1)
        model = eqx.tree_at(lambda m: m.plane_friction, world.model, friction[0])
        runs.append((model, world.ctrl, jax.tree.map(lambda x: x[0], states)))
    (ma, ca, sa), (mb, cb, sb) = runs
    step_a, step_b = jit(lambda s: step(ma, s, ca)[0]), jit(lambda s: step(mb, s, cb)[0])
    pre_b = jit(lambda s: _pre_solve(mb, s, cb)[2])
    t = mb.topo
    c0, n = t.contact_row_start, t.ncp
    for k in range(nsteps):
        na, nb = step_a(sa), step_b(sb)
        if not np.array_equal(np.asarray(na.lam), np.asarray(nb.lam)):
            pinned = np.asarray(pre_b(sb).hi)[c0::3][:n] == 0
            lam_a = np.asarray(na.lam)[c0::3][:n]
            return k, float(lam_a[pinned].max(initial=0.0))
        sa, sb = na, nb
    return None


def report(skip=0.02, n=64, nsteps=600) -> dict:
    out = {"skip": skip, "worlds": n, "steps": nsteps, "scenarios": {}}
    for scenario in SCENARIOS:
        a = _final_positions(scenario, float("inf"), n, nsteps)
        b = _final_positions(scenario, skip, n, nsteps)
        d = np.abs(a - b).reshape(n, -1).max(1)
        first = _first_difference(scenario, skip, nsteps)
        out["scenarios"][scenario] = {
            "worlds_differing": int((d > 0).sum()), "max_position_difference_m": float(d.max()),
            "world0_first_difference": None if first is None else
            {"step": first[0], "impulse_on_pinned_slot_Ns": first[1]}}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--skip", type=float, default=0.02, help="contact_skip (m)")
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--steps", type=int, default=600)
    a = ap.parse_args(argv)
    if a.skip <= 0 or a.worlds < 1 or a.steps < 1:
        print("contact_skip_report.py: --skip must be > 0, --worlds and --steps >= 1",
              file=sys.stderr)
        return 2
    r = report(a.skip, a.worlds, a.steps)
    for name, s in r["scenarios"].items():
        first = s["world0_first_difference"]
        where = ("identical" if first is None else
                 f"first differs at step {first['step']}, where the unpinned solve gave a "
                 f"pinned slot {first['impulse_on_pinned_slot_Ns']:.3f} N s")
        print(f"{name}: contact_skip {a.skip} m, {s['worlds_differing']} of {a.worlds} worlds "
              f"differ after {a.steps} steps (largest {s['max_position_difference_m']:.3f} m); "
              f"world 0 {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
