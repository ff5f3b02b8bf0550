"""`physcap bench sim`: batched simulation throughput of vondrak18, with peer engines.

Two workloads of the 18-part body at dt = 1/120 s on the ground plane:

- ``passive_fall``: the rest pose 0.3 m above the ground, no motors;
- ``motor_stand``: standing on the ground, hold motors on every DOF.

A batch of worlds that differ (each world its own ground friction, uniform in
[0.8, 1.2], and its own small random initial pose velocity qdot ~ N(0, 0.02)) runs
``steps`` steps per compiled call. Only the friction leaf of the Model carries a batch
axis (the rest is shared: ``in_axes=None``). Compilation is timed on its own
(``lower().compile()``; the two scenarios share one executable, so their rows report the
same compile time); the compiled call then runs once untimed and is timed on the next
calls (continuing from the state the previous call reached, repeated until at least
``min_time`` seconds), so ``per_s = batch * steps * calls / seconds``. ``peak_rss_mb`` is
the process's peak resident set so far (it includes the earlier measurements). The cost of
a step does not depend on the state (fixed PGS sweeps, every row always solved), so the
few steps measured are representative of a long run.

Methods (the row's ``method`` key):

- ``vmap``: ``jax.jit(jax.vmap(rollout of K steps))`` over the worlds;
- ``lax.map(batch_size=256)``: ``jax.lax.map`` over chunks of 256 vmapped worlds;
- ``step_batch`` / ``step_batch(chunk=64)``: ``sim.step.rollout_batch``, the batch-last
  solver (every row update one vector operation over the worlds), optionally run in
  chunks of 64 worlds.

Batch 1 measures vmap; batch 64 vmap, step_batch and step_batch(chunk=16); batch 1024
vmap, lax.map(256), step_batch(chunk=64) and step_batch(chunk=16); larger batches use
whichever was fastest at 1024. step_batch splits the worlds over all local devices (the
`physcap` command makes one CPU device per core; the row's ``devices``). What we found on
this project's 2-core VM (jax 0.10.2, motor_stand, idle, 2 CPU devices): at batch 1024
rollout_batch in chunks of 8 / 16 / 32 / 64 / 128 / 256 worlds ran 9-11k / 18.5k /
17-18k / 15.7k / 14.7k / 15.3k steps/s (chunks of 16 fill a few vector registers per row
update and stay in cache); vmap and lax.map are 3-4x slower (the batch-first layout
makes every row update a small strided operation).

References (same run, ``ratio = per_s / reference_per_s``), measured on MuJoCo's
``humanoid_floorall.xml`` (the closest MuJoCo analogue: every body geom collides with the
floor, no self collision) at that model's own time step (the cost of a step hardly depends
on dt, and the MJX-tuned model diverges at 1/120 s):

- our batch-1 rows against MuJoCo C on one thread (``mj_step``);
- our batch >= 64 rows against MuJoCo C stepping 1024 worlds on all cores;
- a second row set (name suffix `` vs mjx``): the fastest method of each scenario at each
  batch >= 1024 against MJX on CPU at batch 1024; both saturate the cores and both are
  JAX, which makes that comparison meaningful; smaller batches are not compared with MJX.

Solver variants (``--solver key=value,...``, repeatable; the row's ``solver`` key holds
the overrides of `sim.model.SolverOptions`, {} for the defaults): every variant is
measured at each batch and method right after the previous one, so variants compared in
one run share the machine's state (the way to A/B a solver setting on a noisy machine).

The peers themselves appear as rows with ``reference: null``. Without mujoco (it is only
in the ``dev`` extra) or the reference model, the peer rows are left out and every
``reference``/``reference_per_s``/``ratio`` is null.
"""

from __future__ import annotations

import resource
import sys
import time
from functools import partial

from physcap_jax.bench.machine import machine_fields

__all__ = ["DEFAULT_BATCHES", "SCENARIOS", "bench_sim", "peak_rss_mb", "typed_overrides"]

SCENARIOS = ("passive_fall", "motor_stand")
DEFAULT_BATCHES = (1, 64, 1024, 4096)
DEFAULT_STEPS = 10
MAP_BATCH = 256  # lax.map chunk of vmapped worlds (see the module docstring)
STEP_BATCH_CHUNK = 64  # rollout_batch chunk of batch-last worlds
SMALL_CHUNK = 16  # a chunk of 16 worlds (two AVX-512 / four AVX2 vectors) runs fastest now
COMPARE_BATCH = 1024  # batch at which vmap and lax.map are compared
PEER_BATCH = 1024
FALL_HEIGHT = 0.3  # m
FRICTION_RANGE = (0.8, 1.2)
QDOT_NOISE = 0.02


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (Linux: ru_maxrss is KiB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10



def typed_overrides(raw: dict) -> dict:
    """{key: value text} -> SolverOptions overrides typed by the field; ValueError naming
    the key on an unknown key or a bad value."""
    import dataclasses

    from physcap_jax.sim.model import SolverOptions

    defaults = SolverOptions()
    names = [f.name for f in dataclasses.fields(SolverOptions)]
    out = {}
    for key, val in raw.items():
        if key not in names:
            raise ValueError(f"--solver: unknown key {key!r} (one of {', '.join(names)})")
        kind = type(getattr(defaults, key))
        try:
            if kind is bool:
                if str(val).lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out[key] = str(val).lower() in ("true", "1")
            else:
                out[key] = kind(val)
        except ValueError:
            raise ValueError(f"--solver: {key}: expected {kind.__name__}, got {val!r}") \
                from None
    return out


def _world(scenario: str, solver: dict | None = None):
    """The scenario's world (:class:`physcap_jax.sim.setup.World`): vondrak18 (1.75 m,
    75 kg) at dt = 1/120 s on the ground plane with the solver overrides `solver`."""
    from physcap_jax.sim.model import SolverOptions
    from physcap_jax.sim.setup import standing_world

    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r} (one of {', '.join(SCENARIOS)})")
    fall = scenario == "passive_fall"
    return standing_world("vondrak18", height=1.75, mass=75.0, dt=1.0 / 120.0,
                          options=SolverOptions(**(solver or {})),
                          lift=FALL_HEIGHT if fall else 0.0, hold=not fall)


def _batched_inputs(world, batch: int, seed: int):
    """Per-world ground friction (batch, nplane) and initial states (batch leading axis) of
    `batch` copies of `world` (:class:`physcap_jax.sim.setup.World`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    model, info, s0, q = world.model, world.info, world.state, world.q
    rng = np.random.default_rng(seed)
    lo, hi = FRICTION_RANGE
    friction = model.plane_friction[None] * jnp.asarray(
        rng.uniform(lo, hi, (batch, 1)), model.dt.dtype)
    qdot = jnp.asarray(QDOT_NOISE * rng.standard_normal((batch, q.shape[0])), model.dt.dtype)
    lin, ang = jax.vmap(lambda qd: info.kin.forward_velocity(q, qd))(qdot)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), s0)
    states = type(s0)(states.xpos, states.xquat, lin, ang, states.time, states.lam)
    return friction, states


def _rollout_final(model, friction, state, ctrl, nsteps: int):
    """`nsteps` steps of one world with its own ground friction; returns the final state and
    whether any step was non-finite (no per-step outputs, unlike sim.step.rollout)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from physcap_jax.sim.step import step

    m = eqx.tree_at(lambda m: m.plane_friction, model, friction)

    def body(carry, _):
        s, bad = carry
        s2, info = step(m, s, ctrl)
        return (s2, bad | info.nonfinite), None

    (s, bad), _ = jax.lax.scan(body, (state, jnp.array(False)), None, length=nsteps)
    return s, bad


def _compiler_options(compiler: str) -> dict:
    """jax.jit compiler options of a compiler variant: "tuned" (`sim.compile`, the
    simulator's CPU options) or "default" (XLA's defaults)."""
    if compiler == "default":
        return {}
    if compiler == "tuned":
        from physcap_jax.sim.compile import compiler_options

        return compiler_options()
    raise ValueError(f"--compiler: expected tuned or default, got {compiler!r}")


def _batched_fn(nsteps: int, method: str, compiler: str = "tuned"):
    """Jitted f(model, friction (B, npl), states (B, ...), ctrl) -> (final states, bad (B,)).

    Methods: "vmap" (jax.vmap of the one-world rollout), "lax.map(batch_size=N)" (lax.map
    over chunks of N vmapped worlds), "step_batch" / "step_batch(chunk=N)"
    (sim.step.rollout_batch: the batch-last solver, optionally chunks of N worlds),
    compiled with the options of `compiler` (`_compiler_options`).
    """
    import equinox as eqx
    import jax

    jit = partial(jax.jit, compiler_options=_compiler_options(compiler) or None)

    one = partial(_rollout_final, nsteps=nsteps)
    if method == "vmap":
        return jit(jax.vmap(one, in_axes=(None, 0, 0, None)))
    if method.startswith("lax.map"):
        size = _method_size(method)

        def mapped(model, friction, states, ctrl):
            return jax.lax.map(lambda a: one(model, a[0], a[1], ctrl), (friction, states),
                               batch_size=size)

        return jit(mapped)
    if method.startswith("step_batch"):
        from physcap_jax.sim.step import batch_axes, rollout_batch

        chunk = _method_size(method)

        def batched(model, friction, states, ctrl):
            m = eqx.tree_at(lambda m: m.plane_friction, model, friction)
            axes = batch_axes(model, ("plane_friction",))
            final, bad = rollout_batch(m, states, ctrl, nsteps, model_axes=axes,
                                       ctrl_axes=None, chunk=chunk)
            return final, bad.any(0)

        return jit(batched)
    raise ValueError(f"unknown method {method!r}")


def _devices_used(method: str, batch: int) -> int:
    """Devices a method's rollout runs on (step_batch splits worlds over local devices)."""
    if not method.startswith("step_batch"):
        return 1
    from physcap_jax.sim.step import pick_devices

    return max(1, len(pick_devices("auto", batch, _method_size(method))))


def _method_size(method: str) -> int | None:
    """N of "name(batch_size=N)" / "name(chunk=N)"; None without a size."""
    if "=" not in method:
        return None
    return int(method.split("=")[1].rstrip(")"))


def _methods(batch: int, best_large: str | None) -> list[str]:
    """Methods measured at a batch size (see the module docstring)."""
    if batch == 1:
        return ["vmap"]
    if batch < COMPARE_BATCH:
        small = [f"step_batch(chunk={SMALL_CHUNK})"] if batch % SMALL_CHUNK == 0 else []
        return ["vmap", "step_batch"] + small
    if batch == COMPARE_BATCH:
        return ["vmap", f"lax.map(batch_size={MAP_BATCH})",
                f"step_batch(chunk={STEP_BATCH_CHUNK})", f"step_batch(chunk={SMALL_CHUNK})"]
    method = best_large or f"step_batch(chunk={STEP_BATCH_CHUNK})"
    size = _method_size(method)
    if method.startswith("step_batch") and size and batch % size:
        method = "step_batch"  # rollout_batch needs a whole number of chunks
    return [method]


def _measure(compiled, model, friction, states, ctrl, batch, nsteps, min_time):
    import jax
    import numpy as np

    out = jax.block_until_ready(compiled(model, friction, states, ctrl))  # untimed
    calls, elapsed, bad = 0, 0.0, np.asarray(out[1])
    state = out[0]
    while calls == 0 or elapsed < min_time:
        t0 = time.perf_counter()
        state, b = jax.block_until_ready(compiled(model, friction, state, ctrl))
        elapsed += time.perf_counter() - t0
        calls += 1
        bad = bad | np.asarray(b)
    return batch * nsteps * calls / elapsed, int(bad.sum())


def _peers(steps: int, log, compilers=("tuned",)) -> dict:
    """Peer throughputs keyed 'single', 'batch', 'mjx' (missing keys: not measured).

    MJX is measured with XLA's default options and, when "tuned" is among `compilers`,
    also with the simulator's compiler options (`sim.compile`) and with them less the
    vector-width preference; 'mjx' is the fastest (the peer gets the best of its
    settings), 'mjx_all' lists all."""
    try:
        from physcap_jax.bench import peers
    except ImportError as e:  # mujoco is only in the dev extra
        log(f"bench sim: peers skipped ({e}); install the dev extra for MuJoCo references")
        return {}
    try:
        xml = str(peers.reference_model_path())
    except FileNotFoundError as e:
        log(f"bench sim: peers skipped: {e}")
        return {}
    out = {}
    peer_steps = max(steps, 20)
    log("bench sim: MuJoCo C, one thread")
    out["single"] = (peers.mujoco_single_thread(xml, steps=5000), 1)
    log(f"bench sim: MuJoCo C, {PEER_BATCH} worlds on all cores")
    out["batch"] = (peers.mujoco_batch(xml, nworld=PEER_BATCH, steps=max(peer_steps, 50)),
                    PEER_BATCH)
    mjx = []
    variants = [("default", {})]
    tuned = _compiler_options("tuned") if "tuned" in compilers else {}
    if tuned:
        variants.append(("tuned", tuned))
        # the vector-width preference suits our 16-world chunks, perhaps not MJX's layout
        rest = {k: v for k, v in tuned.items() if k != "xla_cpu_prefer_vector_width"}
        if rest != tuned:
            variants.append(("tuned-no-vector-width", rest))
    for comp, opts in variants:
        log(f"bench sim: MJX (CPU), batch {PEER_BATCH}, {comp} compiler options")
        try:
            res = peers.mjx_batch(xml, batch=PEER_BATCH, steps=peer_steps,
                                  compiler_options=opts)
        except ImportError as e:
            log(f"bench sim: MJX skipped ({e})")
            break
        res["compiler"] = comp
        res["peak_rss_mb"] = peak_rss_mb()
        mjx.append((res, PEER_BATCH))
    for v in out.values():
        v[0]["peak_rss_mb"] = peak_rss_mb()
    if mjx:
        out["mjx"] = max(mjx, key=lambda v: v[0]["per_s"])
        out["mjx_all"] = mjx
    return out


def bench_sim(batches=DEFAULT_BATCHES, steps: int = DEFAULT_STEPS, with_peers: bool = True,
              seed: int = 0, min_time: float = 0.3, log=None,
              solvers: list[dict] | None = None,
              compilers: list[str] | None = None) -> list[dict]:
    """Measure the simulator (and the peers) and return the benchmark rows
    (docs/performance.md).

    Args:
        batches: Batch sizes (worlds per call), each >= 1.
        steps: Steps per compiled call, >= 1.
        with_peers: Also measure MuJoCo C / MJX and fill the reference fields.
        seed: Seed of the per-world friction and velocity perturbations.
        min_time: Minimum timed seconds per configuration (calls are repeated).
        log: Callable for progress lines (default: print to stderr).
        solvers: SolverOptions overrides, one dict per variant (default: [{}], the
            defaults); each variant is measured right after the previous one.
        compilers: compiler variants, "tuned" (`sim.compile` options, the default) and/or
            "default" (XLA's defaults), crossed with the solver variants.

    Returns:
        A list of dicts with the benchmark keys (name, batch, per_s, unit, compile_s,
        peak_rss_mb, reference, reference_per_s, ratio, cpu, isa) plus method, steps,
        nonfinite_worlds, devices, solver and compiler.

    Raises:
        ValueError: On a batch or steps below 1, an unknown solver key or compiler.
    """
    if log is None:
        log = partial(print, file=sys.stderr, flush=True)
    batches, solvers, compilers = _checked_args(batches, steps, solvers, compilers)
    rows = _measure_batches(batches, steps, seed, min_time, log, solvers, compilers)
    peer = _peers(steps, log, compilers) if with_peers else {}
    return [dict(r, **machine_fields()) for r in _with_references(rows, peer) + _peer_rows(peer)]


def _checked_args(batches, steps: int, solvers, compilers):
    """(sorted distinct batches, typed solver overrides, distinct compilers); ValueError
    on a bad one."""
    batches = [int(b) for b in batches]
    if not batches or min(batches) < 1:
        raise ValueError(f"--batches: must be integers >= 1, got {batches}")
    if steps < 1:
        raise ValueError(f"--steps: must be >= 1, got {steps}")
    solvers = [typed_overrides(v) for v in (solvers or [{}])]
    compilers = list(dict.fromkeys(compilers or ["tuned"]))
    for c in compilers:
        _compiler_options(c)  # validates the name
    return sorted(set(batches)), solvers, compilers


def _measure_batches(batches, steps, seed, min_time, log, solvers, compilers) -> list[dict]:
    """Rows of our simulator: every batch, method (`_methods`), solver and compiler variant
    and scenario, in that nesting. The methods of batches above COMPARE_BATCH depend on
    which was fastest at COMPARE_BATCH."""
    variants = [(k, v, c) for k, v in enumerate(solvers) for c in compilers]
    worlds = {(k, s): _world(s, v) for k, v in enumerate(solvers) for s in SCENARIOS}
    tagged = (len(solvers) > 1, len(compilers) > 1)
    rows: list[dict] = []
    best_large = None
    compare: dict[str, list[float]] = {}  # method -> per_s at COMPARE_BATCH (first variant)
    for batch in batches:
        for method in _methods(batch, best_large):
            for k, solver, comp in variants:
                new = _measure_scenarios(worlds, k, solver, comp, method, batch, steps, seed,
                                         min_time, log, tagged)
                rows += new
                if batch == COMPARE_BATCH and k == 0 and comp == compilers[0]:
                    compare.setdefault(method, []).extend(r["per_s"] for r in new)
        if batch == COMPARE_BATCH:
            best_large = max(compare, key=lambda m: sum(compare[m]))
            log(f"bench sim: mean at batch {batch}: " + ", ".join(
                f"{m} {sum(v) / len(v):.0f} steps/s" for m, v in compare.items())
                + f"; using {best_large} for larger batches")
    return rows


def _measure_scenarios(worlds, k, solver, comp, method, batch, steps, seed, min_time, log,
                       tagged) -> list[dict]:
    """One row per scenario for one batch, method, solver variant `k` and compiler; the
    scenarios share one executable when their argument shapes agree."""
    import jax

    fn = _batched_fn(steps, method, comp)
    compiled, compile_s, sig = None, 0.0, None
    tag = (f" solver {solver}" if tagged[0] else "") + (f" compiler {comp}" if tagged[1]
                                                          else "")
    rows = []
    for scenario in SCENARIOS:
        world = worlds[(k, scenario)]
        friction, states = _batched_inputs(world, batch, seed)
        args = (world.model, friction, states, world.ctrl)
        new_sig = str(jax.tree.map(lambda x: (x.shape, str(x.dtype)), args)) + str(
            world.model.topo)
        if compiled is None or new_sig != sig:  # scenarios share one executable
            log(f"bench sim: compiling batch {batch} ({method}){tag}")
            t0 = time.perf_counter()
            compiled = fn.lower(*args).compile()
            compile_s = time.perf_counter() - t0
            sig = new_sig
        log(f"bench sim: vondrak18 {scenario} batch {batch} ({method}){tag}")
        per_s, bad = _measure(compiled, *args, batch, steps, min_time)
        if bad:
            log(f"bench sim: warning: {bad} of {batch} worlds became non-finite")
        rows.append({
            "name": f"vondrak18 {scenario}", "batch": batch, "per_s": per_s,
            "unit": "steps", "compile_s": compile_s, "peak_rss_mb": peak_rss_mb(),
            "reference": None, "reference_per_s": None, "ratio": None,
            "method": method, "steps": steps, "nonfinite_worlds": bad,
            "devices": _devices_used(method, batch), "solver": solver,
            "compiler": comp,
        })
    return rows


def _peer_rows(peer: dict) -> list[dict]:
    """Rows of the peers themselves (`_peers` output), with ``reference: null``."""
    listed = [(m, peer[k]) for k, m in (("single", "mj_step"), ("batch", None))
              if k in peer] + [("jax.vmap", v) for v in peer.get("mjx_all", [])]
    return [{
        "name": res["reference"], "batch": b, "per_s": res["per_s"], "unit": "steps",
        "compile_s": res["compile_s"], "peak_rss_mb": res["peak_rss_mb"],
        "reference": None, "reference_per_s": None, "ratio": None,
        "method": method or res.get("method"), "steps": None, "nonfinite_worlds": None,
        "devices": 1, "solver": None, "compiler": res.get("compiler"),
    } for method, (res, b) in listed]


def _referenced(row: dict, peer: dict, key: str | None) -> dict:
    """`row` with the reference fields of peer `key` (unchanged without that peer)."""
    if key not in peer:
        return row
    res = peer[key][0]
    return dict(row, reference=res["reference"], reference_per_s=res["per_s"],
                ratio=row["per_s"] / res["per_s"])


def _with_references(rows: list[dict], peer: dict) -> list[dict]:
    """Our rows against MuJoCo C (batch 1: one thread; batch >= 64: many worlds), then
    the fastest method of each scenario, batch >= PEER_BATCH and variant against MJX
    (name suffix `` vs mjx``) when MJX was measured."""
    out = [_referenced(row, peer, "single" if row["batch"] == 1 else
                       "batch" if row["batch"] >= 64 else None) for row in rows]
    if "mjx" in peer:
        best: dict = {}
        for row in rows:
            key = (row["name"], row["batch"], str(row["solver"]), row["compiler"])
            if row["batch"] >= PEER_BATCH and (key not in best
                                               or row["per_s"] > best[key]["per_s"]):
                best[key] = row
        out += [_referenced(dict(r, name=r["name"] + " vs mjx"), peer, "mjx")
                for r in best.values()]
    return out
