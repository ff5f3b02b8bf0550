"""Where a simulator step's time goes: the constraint solve against the XLA parts around it.

Times, for one world (or a batch of worlds in `step_batch`'s batch-last layout) of
`physcap bench sim`'s scenarios, each part of `sim.step.step` on its own, compiled with
the simulator's options, as a `lax.scan` of ``--steps`` iterations per compiled call
(repeated for at least ``--min-time`` seconds):

- ``step``: the whole step (what `physcap bench sim` measures);
- ``pre_solve``: forces, velocity prediction, collision and the rows
  (`sim.step._pre_solve`); each iteration feeds a zero multiple of its rows back into
  the state, so XLA cannot hoist it out of the loop;
- ``solve``: the constraint solve alone (`sim.solver.solve`) on the rows of the
  scenario's state after ``--settle`` steps, each iteration warm-started from the last
  one's impulses; once with the compiled CPU kernel (``native``) and once pure JAX;
- ``post_solve``: integration, joint-limit projection and the contact report
  (`sim.step._post_solve`).

It also counts the operations XLA launches per step: the instructions of the optimised
HLO outside fusions (fusions, custom calls, copies, ...; parameters, constants, tuples
and bitcasts left out), in the step's loop body.

Usage (the package installed, as ``make`` does)::

    python scripts/profile_step.py [--scenario motor_stand] [--batch 1] [--steps 100]
        [--solver K=V,...]... [--rounds 1] [--json]

With several ``--solver`` variants, each round times every part of every variant in
turn, and the medians over ``--rounds`` rounds are reported, so variants compared in one
run share the machine's state.

The parts' times need not add up to the step's exactly (each part compiled alone fuses
differently), but they say which one bounds the step. Batches above one use one device.
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import statistics
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp

from physcap_jax.bench.machine import machine_fields
from physcap_jax.bench.sim import SCENARIOS, _batched_inputs, _world, typed_overrides
from physcap_jax.sim import compile as sim_compile
from physcap_jax.sim.solver import solve
from physcap_jax.sim.step import _last, _post_solve, _pre_solve, step

__all__ = ["count_launches", "main", "profile"]

_SKIP = ("parameter", "constant", "get-tuple-element", "tuple", "bitcast")


def count_launches(hlo_text: str) -> dict:
    """Operations launched by the optimised HLO `hlo_text`: per non-fused computation
    (the entry, loop bodies and conditions), the instructions that are not parameters,
    constants, tuples or bitcasts; also the custom calls among them. Returns
    {"largest": the largest such count (a scan's body: one step), "custom_calls": in
    that computation}."""
    best = (0, 0)
    name, ops, calls, fused = None, 0, 0, False
    for line in hlo_text.splitlines() + ["}"]:
        head = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if head:
            name, ops, calls = head.group(2), 0, 0
            fused = "fused" in name or "fusion" in name
            continue
        if line.startswith("}"):
            if name is not None and not fused:
                best = max(best, (ops, calls))
            name = None
            continue
        if name is None or fused:
            continue
        m = re.match(r"\s*(ROOT )?%?[\w.\-]+ = \S+ ([\w\-]+)\(", line)
        if not m:
            m = re.match(r"\s*(ROOT )?%?[\w.\-]+ = \([^=]*\) ([\w\-]+)\(", line)
        if not m or m.group(2) in _SKIP:
            continue
        ops += 1
        calls += m.group(2) == "custom-call"
    return {"largest": best[0], "custom_calls": best[1]}


class _Timer:
    """A compiled fn(carry, *rest) -> carry; `rate()`: steps (worlds x iterations) per
    second, continuing from its own result for at least min_time seconds."""

    def __init__(self, fn, args, nsteps, batch, min_time):
        self.compiled = sim_compile.jit(fn).lower(*args).compile()
        self.args, self.work, self.min_time = args, batch * nsteps, min_time
        self.carry = jax.block_until_ready(self.compiled(*args))  # untimed

    def rate(self) -> float:
        calls, elapsed = 0, 0.0
        while calls == 0 or elapsed < self.min_time:
            t0 = time.perf_counter()
            self.carry = jax.block_until_ready(self.compiled(self.carry, *self.args[1:]))
            elapsed += time.perf_counter() - t0
            calls += 1
        return self.work * calls / elapsed


def _scan(body, nsteps):
    def run(carry, *rest):
        def it(c, _):
            return body(c, *rest), None

        return jax.lax.scan(it, carry, None, length=nsteps)[0]

    return run


def _maybe_vmap(f, one):
    return f if one else jax.vmap(f)


def _parts(native, scenario, batch, nsteps, settle, min_time, seed, out, solver):
    """The parts' timers with the kernel on (all parts) or off (the solve only)."""
    timer = functools.partial(_Timer, nsteps=nsteps, batch=batch, min_time=min_time)
    world = _world(scenario, {**solver, "native": native})
    model, ctrl = world.model, world.ctrl
    friction, states = _batched_inputs(world, batch, seed)
    model = eqx.tree_at(lambda m: m.plane_friction, model, friction[0])
    topo = model.topo
    one = batch == 1
    s0 = jax.tree.map(lambda x: x[0], states) if one else states

    def step_body(s, m, c):
        return _maybe_vmap(lambda x: step(m, x, c)[0], one)(s)

    settled = jax.jit(_scan(step_body, settle))(s0, model, ctrl)
    parts = {}
    if native:
        parts["step"] = timer(_scan(step_body, nsteps), (settled, model, ctrl))
        out["launches_step"] = count_launches(parts["step"].compiled.as_text())

        def pre_body(s, m, c):
            v, iinv, rows, lam0, _, _ = _maybe_vmap(lambda x: _pre_solve(m, x, c), one)(s)
            z = 0.0 * (jnp.sum(rows.rhs) + jnp.sum(v) + jnp.sum(iinv) + jnp.sum(lam0))
            return type(s)(s.xpos, s.xquat, s.vel + z, s.angvel, s.time, s.lam)

        parts["pre_solve"] = timer(_scan(pre_body, nsteps), (settled, model, ctrl))
        out["launches_pre_solve"] = count_launches(parts["pre_solve"].compiled.as_text())

    v, iinv, rows, lam0, contact, (minv, omega, beta) = jax.jit(
        _maybe_vmap(lambda x: _pre_solve(model, x, ctrl), one))(settled)
    if one:
        args = (lam0, rows, v, minv, iinv)
    else:  # step_batch's layout: the worlds last
        args = (_last(lam0), jax.tree.map(_last, rows), _last(v), _last(minv), _last(iinv))

    def solve_all(lam, rows, v, minv, iinv):
        return solve(topo, rows, v, minv, iinv, lam, omega, beta)

    parts["solve_native" if native else "solve_pure_jax"] = timer(
        _scan(lambda *a: solve_all(*a)[2], nsteps), args)
    if native:
        vn, vp, lam, rmax, rrms = jax.jit(solve_all)(*args)
        if not one:
            vn, vp, lam = (jnp.moveaxis(x, -1, 0) for x in (vn, vp, lam))

        def post_body(s, m, vn, vp, lam, rmax, rrms, contact):
            post = _maybe_vmap(lambda *a: _post_solve(m, *a), one)
            return post(s, vn, vp, lam, rmax, rrms, contact)[0]

        parts["post_solve"] = timer(_scan(post_body, nsteps),
                                    (settled, model, vn, vp, lam, rmax, rrms, contact))
        out["launches_post_solve"] = count_launches(parts["post_solve"].compiled.as_text())
    out["nrows"] = int(topo.nrows)
    out["nsweeps"] = int(topo.nsweeps)
    return parts


def profile(scenario="motor_stand", batch=1, nsteps=100, settle=60, min_time=1.0,
            seed=0, solvers=({},), rounds=1) -> dict:
    """The parts' throughputs (steps/s, the median over `rounds` rounds in which every
    variant of `solvers` (`SolverOptions` overrides; `native` is the script's) is timed
    in turn) and the launch counts; see the module docstring."""
    out = {"scenario": scenario, "batch": batch, "steps_per_call": nsteps, "rounds": rounds,
           **machine_fields(), "variants": []}
    timers = []
    for solver in solvers:
        parts = {}
        for native in (True, False):
            parts.update(_parts(native, scenario, batch, nsteps, settle, min_time, seed,
                                out, dict(solver)))
        timers.append(parts)
    rates = [{k: [] for k in parts} for parts in timers]
    for _ in range(rounds):
        for parts, r in zip(timers, rates):
            for k, t in parts.items():
                r[k].append(t.rate())
    for solver, r in zip(solvers, rates):
        med = {k: statistics.median(v) for k, v in r.items()}
        out["variants"].append({"solver": dict(solver),
                                "steps_per_s": {k: round(v, 1) for k, v in med.items()},
                                "us_per_step": {k: round(1e6 / v, 2) for k, v in med.items()}})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="motor_stand", choices=SCENARIOS)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--steps", type=int, default=100, help="iterations per compiled call")
    ap.add_argument("--settle", type=int, default=60,
                    help="steps simulated before the rows of the solve are taken")
    ap.add_argument("--min-time", type=float, default=1.0)
    ap.add_argument("--solver", action="append", metavar="K=V,...",
                    help="SolverOptions overrides, as `physcap bench sim --solver`; "
                         "repeat to compare variants, timed in turn")
    ap.add_argument("--rounds", type=int, default=1,
                    help="rounds of timing every variant in turn (medians reported)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.batch < 1 or a.steps < 1 or a.settle < 0 or a.rounds < 1:
        print("profile_step.py: --batch, --steps and --rounds must be >= 1, --settle >= 0",
              file=sys.stderr)
        return 2
    try:
        solvers = [typed_overrides(dict(kv.split("=", 1) for kv in text.split(",") if kv))
                   for text in (a.solver or [""])]
    except ValueError as e:
        print(f"profile_step.py: {e}", file=sys.stderr)
        return 2
    r = profile(a.scenario, a.batch, a.steps, a.settle, a.min_time, solvers=solvers,
                rounds=a.rounds)
    if a.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{r['scenario']}, batch {r['batch']}, {r['nrows']} rows, {r['nsweeps']} sweeps; "
          f"cpu {r['cpu']!r}, isa {r['isa']}; medians of {r['rounds']} round(s)")
    for v in r["variants"]:
        print(f" solver {v['solver'] or 'defaults'}:")
        for k, us in v["us_per_step"].items():
            print(f"  {k:16s} {us:9.2f} us/step   ({v['steps_per_s'][k]:10.1f} steps/s)")
    for k in ("step", "pre_solve", "post_solve"):
        n = r[f"launches_{k}"]
        print(f"  XLA launches per iteration, {k}: {n['largest']} "
              f"({n['custom_calls']} custom calls)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
