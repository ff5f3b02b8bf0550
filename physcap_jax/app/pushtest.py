"""`physcap push-test CONTROLLER.json --out DIR`: the thesis' robustness protocol (5.6.1).

The character is pushed at the torso's centre of mass for `duration` seconds (0.4) every
`period` seconds (4), the first push at t = period, for `seconds` (40) in all; the force
comes from the front (pointing backwards, against the facing direction of the initial
pose), the rear, the left or the right. The controller survives a force if, over the
whole run,

- the head never drops below `FALL_FRACTION` of its initial height above the ground
  (`ground_height`: from the ground plane, so walking down a slope is not falling), the
  pelvis neither, and the state stays finite (it did not fall), and
- for a controller that walks (a loop, and an unpushed run that moves its centre of mass
  more than `WALK_PROGRESS` m in the last period), the pushed run still moves at least
  `KEEP_PROGRESS` of the unpushed run's distance in the last period (it still walks).

For each direction the largest surviving force is found by a search on [0, max_force]
to `tol` newtons: every round simulates `candidates` forces per direction, evenly spaced
inside the current bracket, for all directions at once as one batch of worlds
(`sim.step.rollout_batch` with per-world push forces, the controller's policy shared),
and the bracket shrinks to the interval between the largest survivor and the smallest
failure above it (a (candidates + 1)-ary bisection; with the default 3 candidates each
round divides the bracket by 4). The unpushed baseline is one more world of the first
round. A force is only reported as survived if it was simulated and survived.

The result is push.json (docs/formats.md: {"front": N, ..., "protocol": {...}}, plus
the search history) and push.png (every simulated force per direction, survived or
not).
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.app.progress import Compiling

__all__ = ["CHUNK_S", "FALL_FRACTION", "KEEP_PROGRESS", "PROTOCOL", "WALK_PROGRESS",
           "fall_heights", "ground_distance", "ground_height", "is_fallen", "plot_push_test",
           "push_test", "survives", "with_push_forces"]

PROTOCOL = {"seconds": 40.0, "period": 4.0, "duration": 0.4, "point": "torso_com"}
FALL_FRACTION = 0.6  # head or pelvis below this fraction of its initial height: fallen
WALK_PROGRESS = 0.5  # m in the last period: the unpushed controller walks
KEEP_PROGRESS = 0.5  # a pushed walk must keep this fraction of the unpushed progress
CHUNK_S = 0.25  # s between the checks of the head and pelvis heights


def _world(cf, n_push: int, period: float, duration: float):
    """The controller's world with `n_push` unit pushes at the torso (forces set per
    world later), its structure, parameters, initial states and facing direction."""
    import dataclasses

    import equinox as eqx

    from physcap_jax.app.controller import (
        controller_body,
        controller_from_file,
        controller_world,
        facing_direction,
        torso_push,
    )
    from physcap_jax.control.policy import initial_policy_state, initial_world_state

    body = controller_body(cf)
    facing = facing_direction(body, np.asarray(cf.q0))
    pushes = tuple(torso_push(body, "front", 1.0, period * (k + 1), duration, facing)
                   for k in range(n_push))
    model, info = controller_world(dataclasses.replace(cf, pushes=tuple(cf.pushes) + pushes))
    structure, params = controller_from_file(cf, info)
    state = initial_world_state(model, info, params)
    ps = initial_policy_state(structure, model, state, record=0)  # no trace
    ps = eqx.tree_at(lambda p: p.index, ps, jnp.asarray(cf.initial_state, jnp.int32))
    return model, info, structure, params, state, ps, facing, len(cf.pushes)


def survives(cf, forces, seconds: float, period: float, duration: float, log=None):
    """Simulate the controller under per-world push forces and say who survived.

    Args:
        cf: the controller file.
        forces: (B, 3) world force vectors (N) of the periodic torso pushes, one per world
            (the zero vector for an unpushed world).
        seconds, period, duration: the protocol.
        log: optional callable(str) for progress.

    Returns:
        dict of (B,) arrays: fallen (bool), min_head, min_pelvis (m above the ground,
        `ground_height`), progress (m the
        centre of mass covered on the ground, in any direction, over the last period),
        plus "head0".
    """
    from physcap_jax.sim.step import zero_info

    forces = np.asarray(forces, float)
    nb = len(forces)
    n_push = max(0, int(math.floor((seconds - 1e-9) / period)))
    model, info, structure, params, s0, ps0, _facing, n_own = _world(cf, n_push, period,
                                                                     duration)
    from physcap_jax.control.policy import controller_policy

    policy = controller_policy(structure)
    n_test = np.asarray(model.push_force).shape[0] - n_own
    model_b = with_push_forces(model, np.repeat(forces[:, None, :], n_test, 1))
    stack = lambda x: jnp.stack([x] * nb)
    states = jax.tree_util.tree_map(stack, s0)
    pstates = jax.tree_util.tree_map(stack, ps0)
    infos = jax.tree_util.tree_map(stack, zero_info(model))
    dt = float(model.dt)
    nchunk = max(1, int(round(CHUNK_S / dt)))
    nsteps = int(round(seconds / dt))

    run = _runner(policy, nchunk)

    names = info.body.part_names
    head = names.index("head")
    nchar = info.body.nbody
    mass = np.asarray(model.body_mass)[:nchar]
    h0 = fall_heights(model, np.asarray(s0.xpos), head)  # (2,) head, pelvis
    min_h = np.full((nb, 2), np.inf)
    bad = np.zeros(nb, bool)
    com_at = {}
    last_period_start = max(0.0, seconds - period)
    done = 0
    t_start = time.perf_counter()
    while done < nsteps:
        with Compiling("the controlled rollout", enabled=log is not None and done == 0):
            states, nonfinite, pstates, infos = run(model_b, states, pstates, infos, params,
                                                    jnp.asarray(done, jnp.int32))
            jax.block_until_ready(states)
        done += nchunk
        x = np.asarray(states.xpos)
        bad |= np.asarray(nonfinite).any(0)  # (steps, B)
        min_h = np.minimum(min_h, fall_heights(model, x, head))  # -inf where not finite
        t = done * dt
        com = np.einsum("b,nbi->ni", mass, x[:, :nchar]) / mass.sum()
        if "start" not in com_at and t >= last_period_start - 1e-9:
            com_at["start"] = com
        com_at["end"] = com
        if log is not None and done % (nchunk * 8) < nchunk:
            log(f"{t:.1f}/{seconds:g} s simulated ({nb} worlds, "
                f"{done * nb / (time.perf_counter() - t_start):.0f} world-steps/s)")
    moved = com_at["end"] - com_at.get("start", com_at["end"])
    progress = ground_distance(moved, np.asarray(model.gravity))
    fallen = bad | np.any(min_h < FALL_FRACTION * h0, 1)  # is_fallen of the lowest heights
    return {"fallen": fallen, "min_head": min_h[:, 0], "min_pelvis": min_h[:, 1],
            "progress": progress, "head0": float(h0[0])}


def fall_heights(model, xpos, head: int):
    """(..., 2) heights of the head (part `head`) and the pelvis (part 0) above the ground
    (`ground_height`) of world part positions `xpos` (..., nbody, 3); -inf where a
    position is not finite (a blown-up state counts as fallen)."""
    x = np.asarray(xpos, float)
    h = ground_height(model, x[..., [head, 0], :])
    ok = np.isfinite(x).all((-1, -2))[..., None]
    return np.where(ok & np.isfinite(h), h, -np.inf)


def is_fallen(model, xpos, head: int, heights0):
    """(...) bool: the fall criterion (module docstring) of positions `xpos`
    (..., nbody, 3) against the initial `fall_heights` `heights0` (..., 2): the head or
    the pelvis below `FALL_FRACTION` of its initial height, or a non-finite state."""
    h0 = np.asarray(heights0, float)
    return np.any(fall_heights(model, xpos, head) < FALL_FRACTION * h0, -1)


def ground_height(model, points):
    """Heights (...) of world points (..., 3) above the ground: their distance from the
    environment's first half-space (the ground plane: a slope's height counts from the
    slope), z without one. The fall criterion measures the head and pelvis with it."""
    p = np.asarray(points, float)
    if model.topo.nplane:
        n = np.asarray(model.plane_normal, float)[0]
        return p @ n - float(np.asarray(model.plane_offset)[0])
    return p[..., 2]


def ground_distance(moved, gravity):
    """(B,) lengths of the displacements `moved` (B, 3) perpendicular to `gravity` (3,):
    the distance covered on the ground in any direction (a walk that a push turned still
    walks), the progress of `survives`."""
    moved = np.asarray(moved, float)
    g = np.asarray(gravity, float)
    up = -g / max(float(np.linalg.norm(g)), 1e-9)
    return np.linalg.norm(moved - np.outer(moved @ up, up), axis=1)


@functools.lru_cache(maxsize=8)
def _runner(policy, nchunk: int):
    """The compiled chunk of `nchunk` controlled steps of a batch of worlds whose push
    forces differ (one program per policy and chunk length; new forces, parameters and
    batch contents reuse it)."""
    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.step import batch_axes, rollout_batch

    @jit
    def run(m, s, ps, inf, params, t0):
        axes = batch_axes(m, ("push_force",))
        return rollout_batch(m, s, None, nchunk, model_axes=axes, policy=policy,
                             params=params, policy_state=ps, info=inf, params_axes=None,
                             t0=t0)

    return run


def with_push_forces(model, forces):
    """`model` with its push forces batched over worlds: world b's last P pushes get the
    force vectors `forces[b]` (B, P, 3) (N), its other pushes keep theirs (the batch axis
    of `push_force` to map with `sim.step.batch_axes(model, ("push_force",))`)."""
    forces = np.asarray(forces, float)
    per_world = np.repeat(np.asarray(model.push_force)[None], len(forces), 0)
    if forces.shape[1]:
        per_world[:, -forces.shape[1]:] = forces
    return _set(model, "push_force", jnp.asarray(per_world, model.dt.dtype))


def _set(model, name, value):
    import equinox as eqx

    return eqx.tree_at(lambda m: getattr(m, name), model, value)


def push_test(cf, seconds: float = 40.0, period: float = 4.0, duration: float = 0.4,
              directions=("front", "rear", "left", "right"), max_force: float = 1000.0,
              tol: float = 5.0, candidates: int = 3, log=None, simulate=None) -> dict:
    """The push test of a controller file (module docstring); returns the push.json
    document: {direction: largest surviving force (N), "protocol": {...}, "walks": bool,
    "history": {direction: [[force, survived], ...]}, "timing_s": ...}.

    `simulate` (default `survives`) is called once per round with (cf, forces (B, 3),
    seconds, period, duration, log=...) and returns the dict of `survives`.

    Raises:
        ValueError: bad protocol values or an unknown direction.
    """
    simulate = survives if simulate is None else simulate
    from physcap_jax.app.controller import DIRECTIONS, push_directions

    for d in directions:
        if d not in DIRECTIONS:
            raise ValueError(f"--directions: must be among {', '.join(DIRECTIONS)}, got {d!r}")
    if not directions:
        raise ValueError("--directions: at least one direction")
    for name, v in (("seconds", seconds), ("period", period), ("duration", duration),
                    ("max-force", max_force), ("tol", tol)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"--{name}: must be > 0, got {v}")
    if duration >= period:
        raise ValueError(f"--duration: must be shorter than --period ({period:g} s)")
    if period > seconds:
        raise ValueError(f"--period: must be at most --seconds ({seconds:g} s)")
    if candidates < 1:
        raise ValueError(f"--candidates: must be >= 1, got {candidates}")
    t0 = time.perf_counter()
    from physcap_jax.app.controller import controller_body, facing_direction

    body = controller_body(cf)
    unit = push_directions(facing_direction(body, np.asarray(cf.q0)))
    lo = {d: 0.0 for d in directions}  # survived (0 N: assumed, checked by the baseline)
    hi = {d: float(max_force) for d in directions}  # not known to be survived
    top_checked = {d: False for d in directions}
    history = {d: [] for d in directions}
    baseline = None
    walks = False
    rounds = 0
    while True:
        todo = [d for d in directions if hi[d] - lo[d] > tol or not top_checked[d]]
        if not todo:
            break
        trial = []
        for d in todo:
            if not top_checked[d]:  # the first round also tries max_force itself
                fs = np.linspace(lo[d], hi[d], candidates + 1)[1:]
            else:
                fs = np.linspace(lo[d], hi[d], candidates + 2)[1:-1]
            trial += [(d, float(f)) for f in fs]
        vecs = [unit[d] * f for d, f in trial]
        with_base = baseline is None
        if with_base:
            vecs = [np.zeros(3)] + vecs
        # one batch size for every round (one compiled program): pad with unpushed worlds
        width = 1 + len(directions) * (candidates + 1)
        real = len(vecs)
        vecs = vecs + [np.zeros(3)] * (width - real)
        rounds += 1
        if log is not None:
            log(f"push-test round {rounds}: {len(vecs)} worlds "
                + ", ".join(f"{d} [{lo[d]:.0f}, {hi[d]:.0f}] N" for d in todo))
        res = simulate(cf, np.array(vecs), seconds, period, duration, log=log)
        res = {k: (v[:real] if isinstance(v, np.ndarray) and v.ndim else v)
               for k, v in res.items()}
        if with_base:
            baseline = {k: (v[0] if isinstance(v, np.ndarray) and v.ndim else v)
                        for k, v in res.items()}
            if bool(baseline["fallen"]):
                raise ValueError(f"{cf.source}: the controller falls without any push "
                                 f"(head {baseline['min_head']:.2f} m at its lowest); "
                                 "nothing to test")
            walks = cf.loop is not None and float(baseline["progress"]) > WALK_PROGRESS
            res = {k: (v[1:] if isinstance(v, np.ndarray) and v.ndim else v)
                   for k, v in res.items()}
        ok = ~res["fallen"]
        if walks:
            ok &= res["progress"] >= KEEP_PROGRESS * float(baseline["progress"])
        for d in todo:
            idx = [i for i, (dd, _) in enumerate(trial) if dd == d]
            fs = [trial[i][1] for i in idx]
            surv = [bool(ok[i]) for i in idx]
            history[d] += [[f, s] for f, s in zip(fs, surv)]
            # the bracket: the largest survivor below the smallest failure
            fail = [f for f, s in zip(fs, surv) if not s]
            first_fail = min(fail) if fail else None
            good = [f for f, s in zip(fs, surv) if s and (first_fail is None or f < first_fail)]
            if good:
                lo[d] = max(lo[d], max(good))
            if first_fail is not None:
                hi[d] = min(hi[d], first_fail)
            elif not top_checked[d]:
                lo[d] = hi[d]  # survived max_force itself
            top_checked[d] = True
    out = {d: lo[d] for d in directions}
    out["protocol"] = {"seconds": seconds, "period": period, "duration": duration,
                       "point": "torso_com"}
    out["walks"] = bool(walks)
    out["max_force"] = float(max_force)
    out["tol"] = float(tol)
    out["baseline"] = {"min_head_m": float(baseline["min_head"]),
                       "progress_last_period_m": float(baseline["progress"])}
    out["history"] = history
    out["rounds"] = rounds
    out["wall_s"] = time.perf_counter() - t0
    return out


def plot_push_test(result: dict, path) -> None:
    """push.png: every simulated force per direction (survived: filled, fell: open) and
    the largest survived force."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dirs = [d for d in ("front", "rear", "left", "right") if d in result]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for i, d in enumerate(dirs):
        h = np.array(result["history"][d], float).reshape(-1, 2)
        if len(h):
            s = h[:, 1] > 0
            ax.scatter(h[s, 0], np.full(s.sum(), i), c="tab:green",
                       label="survived" if i == 0 else None)
            ax.scatter(h[~s, 0], np.full((~s).sum(), i), facecolors="none",
                       edgecolors="tab:red", label="fell" if i == 0 else None)
        ax.plot([result[d]] * 2, [i - 0.3, i + 0.3], "k-", lw=2)
        ax.text(result[d], i + 0.35, f"{result[d]:.0f} N", ha="center", fontsize=8)
    ax.set_yticks(range(len(dirs)), dirs)
    ax.set_xlabel("push force (N), 0.4 s at the torso every 4 s")
    ax.set_ylim(-0.6, len(dirs) - 0.2)
    ax.legend(loc="lower right", fontsize=8)
    p = result["protocol"]
    ax.set_title(f"push test: {p['seconds']:g} s, a push every {p['period']:g} s for "
                 f"{p['duration']:g} s", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
