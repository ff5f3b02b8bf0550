"""Build the bundled walking controller configs/controllers/walk.json (thesis 5.4,
SIMBICON-style), and optionally search its parameters.

The controller has the thesis' 4-state cyclic structure (the order of SIMBICON, Yin et
al. 2007):

    0 "right_stance_early": right stance, left swing; leaves on time (phi_early)
    1 "right_stance_late":  right stance, left swing; leaves on left-foot contact
    2 "left_stance_early":  the mirror of 0
    3 "left_stance_late":   the mirror of 1; loops back to state 0

Its parameters are a short named vector `THETA` (joint-angle targets of the swing and
stance legs, root pitch, arm swing, alphas of the leg groups, the balance feedback
vartheta of eqs. 5.10-5.11, the early-state duration, the initial forward velocity);
`controller(theta)` expands it into the full per-state `ControllerParams` with the left
and right sides mirrored (y angles equal, x and z angles negated).

    python scripts/build_walk.py                  # writes configs/controllers/walk.json
    python scripts/build_walk.py --check 10       # also simulates 10 s and prints a summary
    python scripts/build_walk.py --search 12      # CMA-ES rounds around THETA (needs `cma`)
    python scripts/build_walk.py --search 40 --popsize 16 --seconds 13 --pushes 120 \
        --worlds slope_up5,slope_down5,carry13kg,friction03,step_down10
                                                  # ... scored pushed and in changed worlds
    python scripts/build_walk.py --theta best.json  # write walk.json from a found vector
    python scripts/build_walk.py --search 45 --heading steer --step-length 0.5
                                                  # ... with another Structure.heading,
                                                  # scoring the step length too

The default mode is deterministic: it writes the file from `THETA` alone. The search
mode simulates every CMA-ES population as ONE `rollout_batch` call (parameters with a
leading axis, `params_axes=0`) and prints the best vector found, to paste into `THETA`.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "configs" / "controllers" / "walk.json"
DT = 1.0 / 120.0
NAMES = ("right_stance_early", "right_stance_late", "left_stance_early", "left_stance_late")

# The tuned parameter vector (with HEADING "steer" and ANKLES "ground"), found by
# --search from the vector of scripts/walk_push_theta.json (configs/controllers/
# walk_push.json): on flat ground with --step-length 0.5 (10 s), then --worlds with all six
# worlds of scripts/walk_robustness.py (20 s, then 40 s), then with --ankles ground (40 s,
# twice), printed values rounded to 4 digits. Angles in rad, vondrak18 conventions:
# hip_y < 0 flexes the thigh forward, knee > 0 bends, ankle_y > 0 points the toes down.
THETA = {
    "phi_early": 0.1485,  # s in each early state
    "swh0": -1.0394,  # early swing hip, knee, ankle
    "swk0": 1.2232,
    "swa0": -0.5464,
    "swh1": -0.5721,  # late swing
    "swk1": 0.2784,
    "swa1": 0.5209,
    "sth0": -0.1327,  # early stance hip, knee, ankle
    "stk0": 0.1474,
    "sta0": -0.0589,
    "sth1": 0.1743,  # late stance
    "stk1": -0.2482,
    "sta1": -0.1356,
    "hipx": -0.1805,  # hip abduction (mirrored; > 0 moves the legs outwards)
    "pitch": 0.2514,  # root pitch target (> 0 leans forward), every state
    "spine": 0.2282,  # spine_y
    "arm": 0.2047,  # shoulder swing (the swing side's arm goes back)
    "elbow": -0.7515,  # elbow flexion
    "b1_0": 0.0721,  # early balance vartheta (COM-COP, velocity, slerp weight)
    "b2_0": 0.4235,
    "b3_0": 0.2652,
    "b1_1": -0.3406,  # late balance vartheta
    "b2_1": 0.2959,
    "b3_1": 0.6702,
    "a_root": 0.0856,  # alphas of the root rows and leg groups
    "a_hip": 0.1519,
    "a_knee": 0.1602,
    "a_ankle": 0.0671,
    "s_hip": -1.2103,  # log10 softness of the hip group
    "s_root": -4.5436,  # log10 softness of the root rows
    "vx0": 1.0105,  # initial forward velocity (m/s)
}
KEYS = tuple(THETA)
HEADING = "steer"  # Structure.heading of the walk (--heading)
ANKLES = "ground"  # Structure.ankles of the walk (--ankles)


def _layout_info():
    from physcap_jax.body.models import get_body_model
    from physcap_jax.control.params import body_layout

    body = get_body_model("vondrak18", 1.75, 75.0)
    return body, body_layout(body)


@functools.lru_cache(maxsize=1)
def _dof_index():
    body, _ = _layout_info()
    names = body.dof_names()
    return {n: i for i, n in enumerate(names)}


def _pose_targets(theta: dict, swing: str, phase: int) -> np.ndarray:
    """The nang joint targets of a state with `swing` ("l"/"r") side swinging."""
    idx = _dof_index()
    q = np.zeros(len(idx))
    stance = "r" if swing == "l" else "l"
    sign = {"r": 1.0, "l": -1.0}  # x and z angles mirror

    def put(name, v):
        q[idx[name]] = v

    put(f"{swing}_hip_y", theta[f"swh{phase}"])
    put(f"{swing}_knee_y", theta[f"swk{phase}"])
    put(f"{swing}_ankle_y", theta[f"swa{phase}"])
    put(f"{stance}_hip_y", theta[f"sth{phase}"])
    put(f"{stance}_knee_y", theta[f"stk{phase}"])
    put(f"{stance}_ankle_y", theta[f"sta{phase}"])
    for s in ("r", "l"):
        put(f"{s}_hip_x", -sign[s] * theta["hipx"])
        put(f"{s}_elbow_y", theta["elbow"])
    put("spine_y", theta["spine"])
    # arms swing against the legs: the arm on the swing side goes back
    put(f"{swing}_shoulder_y", theta["arm"])
    put(f"{stance}_shoulder_y", -theta["arm"])
    return q[6:]


def controller(theta: dict | None = None):
    """(Structure, ControllerParams, ControllerFile) of the walk for `theta` (default
    `THETA`); the params are the file's (`controller_from_file`), so what the search
    simulates is what walk.json replays."""
    import jax.numpy as jnp

    from physcap_jax.app.controller import WorldSpec, controller_file, controller_from_file
    from physcap_jax.control.params import ControllerParams, make_structure

    th = dict(THETA if theta is None else theta)
    body, lay = _layout_info()
    structure = make_structure(lay, ("time", "left", "time", "right"),
                               ("right", "right", "left", "left"), loop=0, heading=HEADING,
                               ankles=ANKLES)
    targets = np.stack([_pose_targets(th, "l", 0), _pose_targets(th, "l", 1),
                        _pose_targets(th, "r", 0), _pose_targets(th, "r", 1)])
    g = {n: i for i, n in enumerate(lay.group_names)}
    alpha = np.full((4, lay.ngroups), 0.2)
    alpha[:, g["root"]] = th["a_root"]
    alpha[:, g["hip"]] = th["a_hip"]
    alpha[:, g["knee"]] = th["a_knee"]
    alpha[:, g["ankle"]] = th["a_ankle"]
    alpha[:, g["ball"]] = th["a_ankle"]
    alpha = np.clip(alpha, 0.001, 1.0)
    softness = np.full((4, lay.ngroups), 1e-4)
    softness[:, g["hip"]] = 10.0 ** th["s_hip"]
    softness[:, g["root"]] = 10.0 ** th["s_root"]
    balance = np.array([[th["b1_0"], th["b2_0"], th["b3_0"]],
                        [th["b1_1"], th["b2_1"], th["b3_1"]]] * 2)
    balance[:, 2] = np.clip(balance[:, 2], 0.0, 1.0)
    duration = np.array([th["phi_early"], 10.0, th["phi_early"], 10.0])
    root = np.zeros((4, 3))
    root[:, 1] = th["pitch"]
    idx = _dof_index()
    q0 = np.zeros(lay.ndof)
    q0[idx["root_z"]] = 0.97662
    q0[6:] = 0.5 * (targets[0] + targets[3])  # between the last state and the first
    q0[idx["l_hip_y"]] = -0.15
    q0[idx["l_knee_y"]] = 0.30
    q0[idx["l_ankle_y"]] = -0.15
    q0[idx["r_hip_y"]] = 0.0
    q0[idx["r_knee_y"]] = 0.0
    q0[idx["r_ankle_y"]] = 0.0
    qdot0 = np.zeros(lay.ndof)
    qdot0[idx["root_x"]] = th["vx0"]
    f32 = jnp.float32
    params = ControllerParams(
        target=jnp.asarray(targets, f32), root_target=jnp.asarray(root, f32),
        alpha=jnp.asarray(alpha, f32), softness=jnp.asarray(softness, f32),
        balance=jnp.asarray(balance, f32), duration=jnp.asarray(duration, f32),
        gamma=jnp.asarray(120.0, f32), q0=jnp.asarray(q0, f32),
        qdot0=jnp.asarray(qdot0, f32), pca_basis=jnp.zeros((0, 0), f32),
        pca_mean=jnp.zeros((0,), f32))
    cf = controller_file(structure, params, WorldSpec(), names=list(NAMES),
                         source=str(OUT))
    structure, params = controller_from_file(cf)
    return structure, params, cf


def _stack(trees):
    import jax

    return jax.tree_util.tree_map(lambda *x: np.stack(x), *trees)


@functools.lru_cache(maxsize=4)
def _runner(structure, nchunk: int, pushed: bool = False):
    from physcap_jax.control.policy import controller_policy
    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.step import batch_axes, rollout_batch

    policy = controller_policy(structure)

    @jit
    def run(m, s, ps, inf, params, t0):
        axes = batch_axes(m, ("push_force",)) if pushed else None
        return rollout_batch(m, s, None, nchunk, model_axes=axes, policy=policy,
                             params=params, policy_state=ps, info=inf, params_axes=0,
                             t0=t0)

    return run


def simulate_batch(thetas, seconds: float, cf_world=None, chunk_s: float = 0.5,
                   push_forces=None):
    """Simulate a batch of parameter vectors (each a dict) for `seconds` in the world of
    the walk (or of the ControllerFile `cf_world`): ONE rollout_batch program, run in
    chunks of `chunk_s` seconds. With `push_forces` (B, P, 3), the world's last P pushes
    get these force vectors (N) per simulated world (the model's push forces batched).
    Returns a dict of (B,) arrays: t_fall (s, inf if it never fell: pelvis or head below
    60 % of their initial height, or non-finite), com (B, 3) final centre of mass,
    com_path (B, K, 3) the COM at the chunk ends, steps (B,) FSM transitions into a
    stance state (steps taken)."""
    import jax
    import jax.numpy as jnp

    from physcap_jax.app.controller import controller_world
    from physcap_jax.control.policy import initial_policy_states, initial_world_states
    from physcap_jax.sim.step import zero_info

    built = [controller(t) for t in thetas]
    structure = built[0][0]
    cf = built[0][2] if cf_world is None else cf_world
    model, info = controller_world(cf)
    if push_forces is not None:
        from physcap_jax.app.pushtest import with_push_forces

        model = with_push_forces(model, push_forces)
    params = _stack([b[1] for b in built])
    params = jax.tree_util.tree_map(jnp.asarray, params)
    nb = len(thetas)
    states = initial_world_states(model, info, params)
    nsteps = int(round(seconds / DT))
    # with TARGET_STEP the FSM state of every step is kept, to count every step taken
    ps = initial_policy_states(structure, model, states, record=nsteps if TARGET_STEP else 0)
    infos = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nb,) + x.shape),
                                   zero_info(model))
    nchunk = max(1, int(round(chunk_s / DT)))
    run = _runner(structure, nchunk, push_forces is not None)
    names = info.body.part_names
    head = names.index("head")
    nchar = info.body.nbody
    mass = np.asarray(model.body_mass)[:nchar]
    from physcap_jax.app.pushtest import fall_heights, is_fallen

    h0 = fall_heights(model, np.asarray(states.xpos), head)  # (B, 2)
    t_fall = np.full(nb, np.inf)
    path = []
    done = 0
    prev_index = np.asarray(ps.index)
    steps = np.zeros(nb, int)
    while done < nsteps:
        states, nonfinite, ps, infos = run(model, states, ps, infos, params,
                                           jnp.asarray(done, jnp.int32))
        done += nchunk
        x = np.asarray(states.xpos)
        idx = np.asarray(ps.index)
        steps += (idx != prev_index) & (idx % 2 == 0)
        prev_index = idx
        bad = np.asarray(nonfinite).any(0) | is_fallen(model, x, head, h0)
        t_fall = np.where(bad & ~np.isfinite(t_fall), done * DT, t_fall)
        path.append(np.einsum("b,nbi->ni", mass, np.nan_to_num(x[:, :nchar])) / mass.sum())
    path = np.stack(path, 1)
    if TARGET_STEP:  # every transition into a stance state, from the per-step trace
        tr = np.asarray(ps.trace_index)
        steps = np.sum((tr[:, 1:] != tr[:, :-1]) & (tr[:, 1:] % 2 == 0), 1)
    return {"t_fall": t_fall, "com": path[:, -1], "com_path": path, "steps": steps}


TARGET_STEP = None  # m: with --step-length, `score` also wants this step length


def score(res, seconds: float, target_speed: float = 1.0) -> np.ndarray:
    """Lower is better: staying up dominates, then forward progress (COM along +x),
    then, for those that stay up, speed near `target_speed` over the second half and
    little lateral drift; with `TARGET_STEP` set, also a step length (distance along +x
    over the steps taken) near it: 3 per 100 % of relative error."""
    t_fall = np.minimum(res["t_fall"], seconds)
    path = res["com_path"]
    k = path.shape[1] // 2
    x_end = path[:, -1, 0] - path[:, 0, 0]
    speed = (path[:, -1, 0] - path[:, k, 0]) / (seconds * (path.shape[1] - 1 - k)
                                                / path.shape[1])
    drift = np.abs(path[:, -1, 1] - path[:, 0, 1])
    alive = np.isinf(res["t_fall"])
    s = -10.0 * t_fall / seconds - 3.0 * np.clip(x_end / (seconds * target_speed), -1, 1)
    s = s + np.minimum(drift / (0.1 * seconds), 3.0)  # 1 per 0.1 m/s of lateral drift
    s = s + np.where(alive, 2.0 * np.abs(speed - target_speed), 0.0)
    if TARGET_STEP:
        step = x_end / np.maximum(res["steps"], 1)
        s = s + np.minimum(3.0 * np.abs(step - TARGET_STEP) / TARGET_STEP, 3.0)
    return s


@functools.lru_cache(maxsize=16)
def world_file(name: str):
    """The walk's ControllerFile in world `name`: "flat" (its own) or an environment file
    configs/envs/NAME.yaml."""
    from physcap_jax.io.controller import apply_env_file, load_env_file

    cf = controller()[2]
    if name == "flat":
        return cf
    env = load_env_file(ROOT / "configs" / "envs" / f"{name}.yaml", cf.body, cf.height,
                        cf.mass, cf.dt)
    return apply_env_file(cf, env)


PUSH_TIMES = (3.0, 6.6, 10.2)  # s: the pushes of a --pushes search world (0.4 s each)
PUSH_PHASES = (0.0, 0.15, 0.3, 0.45)  # s added to PUSH_TIMES: one world per offset


def push_scores(thetas, seconds: float, force: float, worlds=()):
    """Scores (lower is better) of candidates `thetas` under pushes: every candidate runs
    unpushed, and pushed at the torso from the front, rear, left and right with `force`
    newtons for 0.4 s at `PUSH_TIMES` (those ending at least 0.6 s before `seconds`)
    shifted by each offset of `PUSH_PHASES` (the push lands in another phase of the gait
    in each world), all of it ONE batch of (1 + 4 x len(PUSH_PHASES)) x len(thetas)
    worlds, plus one batch per world name of `worlds` (unpushed). Per candidate: the
    mean of its world scores (`score`) plus half the worst."""
    import dataclasses

    from physcap_jax.app.controller import (
        controller_body,
        facing_direction,
        push_directions,
        torso_push,
    )

    cf = controller()[2]
    body = controller_body(cf)
    facing = facing_direction(body, np.asarray(cf.q0))
    times = [t for t in PUSH_TIMES if t + 1.0 < seconds]
    slots = [(j, t + o) for j, o in enumerate(PUSH_PHASES) for t in times]
    unit = [torso_push(body, "front", 1.0, t, 0.4, facing) for _, t in slots]
    cf_p = dataclasses.replace(cf, pushes=tuple(cf.pushes) + tuple(unit))
    vec = push_directions(facing)
    kinds = [("none", None)] + [(d, j) for d in ("front", "rear", "left", "right")
                                for j in range(len(PUSH_PHASES))]
    nc, nw = len(thetas), len(kinds)
    forces = np.zeros((nc * nw, len(slots), 3))
    for w, (d, j) in enumerate(kinds):
        if d != "none":
            mine = [k for k, (jj, _) in enumerate(slots) if jj == j]
            forces[w * nc:(w + 1) * nc, mine] = np.asarray(vec[d]) * force
    res = simulate_batch(list(thetas) * nw, seconds, cf_p, chunk_s=0.25,
                         push_forces=forces)
    scores = score(res, seconds).reshape(nw, nc)
    first = {k: v[:nc] for k, v in res.items()}
    for w in worlds:
        rw = simulate_batch(thetas, seconds, world_file(w), chunk_s=0.25)
        scores = np.concatenate([scores, score(rw, seconds)[None]])
    alive = np.isinf(res["t_fall"]).reshape(nw, nc)
    per_dir = {}
    for (d, _), a in zip(kinds, alive):
        per_dir[d] = per_dir.get(d, 0) + int(a.sum())
    print("  pushed worlds survived per direction: "
          + ", ".join(f"{d} {n}" for d, n in per_dir.items()), flush=True)
    return scores.mean(0) + 0.5 * scores.max(0), first


def search(rounds: int, popsize: int, seconds: float, sigma: float, seed: int,
           start: dict | None = None, worlds=(), pushes: float = 0.0):
    """CMA-ES around `start` (default `THETA`) in scaled units; returns (score, theta).
    With `worlds` (names for `world_file`), every candidate runs in each world (one
    batch per world) and scores the mean plus half the worst of its world scores. With
    `pushes` (N), `push_scores` instead: the candidates are also pushed from four sides
    (the worlds, if any, are added unpushed)."""
    import cma

    base = dict(THETA if start is None else start)

    keys = [k for k in KEYS]
    scale = {k: (0.05 if k == "phi_early" else 0.1) for k in keys}
    scale.update(a_root=0.05, a_hip=0.05, a_knee=0.05, a_ankle=0.05, vx0=0.2,
                 b1_0=0.1, b1_1=0.1, b2_0=0.1, b2_1=0.1, s_hip=1.0, s_root=1.0)
    x0 = np.array([base[k] / scale[k] for k in keys])
    es = cma.CMAEStrategy if False else cma.CMAEvolutionStrategy
    opt = es(x0, sigma, {"popsize": popsize, "seed": seed, "verbose": -9})
    best = (np.inf, base)
    for r in range(rounds):
        xs = opt.ask()
        thetas = [{k: float(v * scale[k]) for k, v in zip(keys, x)} for x in xs]
        for t in thetas:
            t["phi_early"] = float(np.clip(t["phi_early"], 0.1, 0.6))
            for k in ("a_root", "a_hip", "a_knee", "a_ankle"):
                t[k] = float(np.clip(t[k], 0.005, 0.8))
            for k in ("s_hip", "s_root"):
                t[k] = float(np.clip(t[k], -5.0, 1.0))
            t["vx0"] = float(np.clip(t["vx0"], 0.0, 1.5))
        t0 = time.perf_counter()
        if pushes:
            sc, res = push_scores(thetas, seconds, pushes, worlds)
        elif worlds:
            scores = []
            for w in worlds:
                rw = simulate_batch(thetas, seconds, world_file(w), chunk_s=0.25)
                scores.append(score(rw, seconds))
                if w == worlds[0]:
                    res = rw
            scores = np.stack(scores)
            sc = scores.mean(0) + 0.5 * scores.max(0)
        else:
            res = simulate_batch(thetas, seconds, chunk_s=0.25)
            sc = score(res, seconds)
        opt.tell(xs, list(map(float, sc)))
        i = int(np.argmin(sc))
        if sc[i] < best[0]:
            best = (float(sc[i]), thetas[i])
        alive = np.isinf(res["t_fall"])
        print(f"round {r}: best {sc[i]:.3f} (overall {best[0]:.3f}), alive {alive.sum()}/"
              f"{len(xs)}, t_fall max {np.minimum(res['t_fall'], seconds).max():.1f} s, "
              f"x {res['com'][i, 0]:.2f} y {res['com'][i, 1]:.2f} m, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        print(json.dumps({k: round(v, 4) for k, v in best[1].items()}), flush=True)
    return best


def summary(theta=None, seconds: float = 10.0):
    res = simulate_batch([THETA if theta is None else theta], seconds)
    p = res["com_path"][0]
    return {"t_fall": float(res["t_fall"][0]), "com_end": p[-1].round(3).tolist(),
            "steps": int(res["steps"][0]),
            "speed_m_s": float((p[-1, 0] - p[0, 0]) / (seconds - 0.5))}


def main(argv=None):
    global TARGET_STEP, HEADING, ANKLES
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--check", type=float, default=0.0, help="simulate S seconds, print")
    ap.add_argument("--search", type=int, default=0, help="CMA-ES rounds")
    ap.add_argument("--popsize", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=10.0, help="search horizon (s)")
    ap.add_argument("--sigma", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--worlds", default="", help="comma-separated worlds for the search "
                    "(flat and configs/envs names); default flat only")
    ap.add_argument("--pushes", type=float, default=0.0, help="search under torso pushes "
                    "of this force (N) from four sides (`push_scores`)")
    ap.add_argument("--theta", help="JSON file of a parameter vector to write instead of "
                    "THETA")
    ap.add_argument("--start", help="JSON file of a parameter vector to start the search at")
    ap.add_argument("--step-length", type=float, default=0.0, help="search for this "
                    "step length (m) too (`score`)")
    from physcap_jax.control.params import ANKLES as ankle_modes
    from physcap_jax.control.params import HEADINGS

    ap.add_argument("--heading", default=HEADING, choices=HEADINGS,
                    help="the walk's Structure.heading (default %(default)s)")
    ap.add_argument("--ankles", default=ANKLES, choices=ankle_modes,
                    help="the walk's Structure.ankles (default %(default)s)")
    a = ap.parse_args(argv)
    TARGET_STEP = a.step_length or None
    HEADING = a.heading
    ANKLES = a.ankles
    from physcap_jax.sim.compile import enable_cache

    enable_cache()
    if a.search:
        start = json.loads(Path(a.start).read_text()) if a.start else None
        worlds = tuple(w for w in a.worlds.split(",") if w)
        best = search(a.search, a.popsize, a.seconds, a.sigma, a.seed, start, worlds,
                      a.pushes)
        print("best", json.dumps(best[1]))
        return 0
    from physcap_jax.io.controller import save_controller

    theta = json.loads(Path(a.theta).read_text()) if a.theta else None
    _, _, cf = controller(theta)
    cf = dataclasses.replace(cf, source=a.out)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    save_controller(a.out, cf)
    print(f"wrote {a.out}")
    if a.check:
        print(json.dumps(summary(theta, seconds=a.check)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
