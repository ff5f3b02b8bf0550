"""`physcap bench replay`: the state-space controller's cost per simulated step.

For each batch size, `steps` steps of B copies of a controller's world (the bundled walk
by default) run under the controller (thesis 5.4.1: state machine, balance feedback and
Algorithm 3's two solves: an inverse-dynamics query with the root-orientation rows, then
the real step) in one compiled `sim.step.rollout_batch` call, and the same number of
steps of the passive humanoid of `physcap bench sim` (vondrak18 standing, no motors, the
same step and solver) in the same run: ``ratio`` = controlled / passive steps per second,
the control layer's overhead (about 0.5 at best: every controlled step solves twice).
Compilation is timed apart (the first call of each); the two are then called in
alternation until each has had `min_time` seconds, so both see the same load. Rows follow
docs/formats.md ("Benchmark output"), with ``cpu`` and ``isa``.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

__all__ = ["DEFAULT_BATCHES", "bench_replay", "default_controller"]

DEFAULT_BATCHES = (1, 64, 1024)


def default_controller() -> Path | None:
    """The bundled walk (configs/controllers/walk.json of a source checkout), else None."""
    p = Path(__file__).resolve().parents[2] / "configs" / "controllers" / "walk.json"
    return p if p.is_file() else None


def _stack(x, n):
    import jax.numpy as jnp

    return jnp.stack([x] * n)


def _time_pair(a, b, min_time):
    """Compile seconds and mean seconds per call of two (fn, args) pairs, timed in
    alternation (a, b, a, b, ...) until each has had `min_time` seconds and one call:
    on a shared machine both see the same load, so their ratio is steadier than that of
    two measurements one after the other."""
    import jax

    compile_s, elapsed, calls = [], [0.0, 0.0], [0, 0]
    for fn, args in (a, b):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        compile_s.append(time.perf_counter() - t0)
    while min(calls) == 0 or min(elapsed) < min_time:
        for k, (fn, args) in enumerate((a, b)):
            if calls[k] and elapsed[k] >= min_time:
                continue
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            elapsed[k] += time.perf_counter() - t0
            calls[k] += 1
    return compile_s, [e / c for e, c in zip(elapsed, calls)]


def bench_replay(controller=None, batches=DEFAULT_BATCHES, steps: int = 60,
                 min_time: float = 1.0, log=None) -> list[dict]:
    """Benchmark rows: controlled steps/s per batch size with the passive humanoid as the
    reference measured in the same run.

    Args:
        controller: controller.json path (default: `default_controller()`).
        batches: batch sizes (worlds per call).
        steps: steps per compiled call.
        min_time: timed seconds per configuration (after the compiling call).
        log: callable(str) for progress lines.

    Raises:
        ValueError: no controller file, a batch below 1 or steps below 1.
    """
    import jax

    from physcap_jax.app.controller import controller_from_file, controller_world
    from physcap_jax.bench.machine import machine_fields
    from physcap_jax.bench.sim import peak_rss_mb
    from physcap_jax.control.policy import (
        controller_policy,
        initial_policy_states,
        initial_world_states,
    )
    from physcap_jax.io.controller import load_controller
    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.model import SolverOptions, passive_control
    from physcap_jax.sim.setup import standing_world
    from physcap_jax.sim.step import rollout_batch, zero_info

    controller = controller or default_controller()
    if controller is None:
        raise ValueError("bench replay: no controller (pass --controller; the bundled "
                         "configs/controllers/walk.json is only in a source checkout)")
    batches = [int(b) for b in batches]
    if not batches or min(batches) < 1 or steps < 1:
        raise ValueError(f"bench replay: batches and steps must be >= 1, got {batches}, "
                         f"{steps}")
    cf = load_controller(controller)
    model, info = controller_world(cf)
    structure, params = controller_from_file(cf, info)
    policy = controller_policy(structure)
    passive = standing_world(cf.body, height=cf.height, mass=cf.mass, dt=cf.dt,
                             options=SolverOptions(), hold=False)
    pctrl = passive_control(passive.model)

    @jit
    def controlled(s, ps, inf, p):
        return rollout_batch(model, s, None, steps, policy=policy, params=p,
                             policy_state=ps, info=inf, params_axes=0)[0].xpos

    @jit
    def reference(s):
        return rollout_batch(passive.model, s, pctrl, steps)[0].xpos

    rows = []
    name = Path(str(controller)).stem
    for b in batches:
        stack = functools.partial(_stack, n=b)
        pb = jax.tree_util.tree_map(stack, params)
        states = initial_world_states(model, info, pb)
        ps = initial_policy_states(structure, model, states, record=0)
        infos = jax.tree_util.tree_map(stack, zero_info(model))
        ref_states = jax.tree_util.tree_map(stack, passive.state)
        (c_compile, r_compile), (c_dt, r_dt) = _time_pair(
            (controlled, (states, ps, infos, pb)), (reference, (ref_states,)), min_time)
        per_s, ref_per_s = b * steps / c_dt, b * steps / r_dt
        if log is not None:
            log(f"bench replay: batch {b}: {per_s:.0f} controlled steps/s, passive "
                f"{ref_per_s:.0f} ({per_s / ref_per_s:.2f}x)")
        rows.append({"name": f"replay {name} vondrak18", "batch": b, "per_s": per_s,
                     "unit": "steps", "compile_s": c_compile, "peak_rss_mb": peak_rss_mb(),
                     "reference": "passive vondrak18 (bench sim passive humanoid)",
                     "reference_per_s": ref_per_s, "ratio": per_s / ref_per_s,
                     "reference_compile_s": r_compile, "steps": steps, **machine_fields()})
    return rows
