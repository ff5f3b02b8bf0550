"""Controller capture from motion capture (thesis 5.5.1): batch optimisation with CMA-ES
(Algorithm 4), incremental optimisation of a chain over an expanding window (Algorithm
5) and structure refinement (Algorithm 6).

The controller being estimated is a chain of "time" states. To keep one compiled
program for the whole incremental phase, the chain is held in a structure of
`max_states` states whose states past the current chain length M are never reached: the
M-th state's duration is set beyond the window (`INF_DURATION`), so it is the end of
the chain (the thesis' S_M). Adding a state (S_M+) is giving the M-th state a finite
duration. Refinement changes the transition kinds (a new structure, one more compile).

Parameter vectors (`Codec`): CMA-ES searches, in scaled units, the parameters of the
last one or two states of the chain (thesis: "each of the local optimizations only
optimizes the last one or two states"): per state the joint-angle targets (or PCA
coefficients), the root orientation target, alpha and log10 softness per DOF group, the
balance vartheta and the duration; and the initial pose and velocity while the first
state is among them (Algorithm 4 optimises q0 and qdot0; once the first state is fixed
they are fixed with it). Decoded values are clipped into the simulator's valid ranges;
E_prior (eq. 5.27) is the linear penalty of the unclipped values outside the thesis'
uniform priors (eqs. 5.20-5.26).

CMA-ES is the `cma` package (pycma, N. Hansen's reference implementation), one
instance per (variant, seed); the candidates of all instances of a stage are simulated
as ONE batch (`inference.capture_objective.run_window`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from physcap_jax.control.params import ControllerParams, Structure, make_structure
from physcap_jax.inference.capture_objective import Weights, run_window

__all__ = ["INF_DURATION", "CaptureSettings", "CaptureState", "Codec", "Candidate",
           "batch_op", "evaluate", "incremental", "prior_penalty", "refine", "robust_choice",
           "stack_params", "terms_of"]

INF_DURATION = 1e4  # s: a duration no window reaches (the end of the chain)
ALPHA_RANGE = (0.001, 0.2)  # eq. (5.20)
SOFTNESS_RANGE = (1e-5, 0.05)  # eq. (5.21)
DURATION_RANGE = (0.05, 1.0)  # eq. (5.22)
BALANCE_RANGE = ((-1.0, 1.0), (-1.0, 1.0), (0.0, 1.0))  # eqs. (5.23)-(5.25)


@dataclass(frozen=True)
class CaptureSettings:
    """Settings of a capture (defaults: the thesis' where it gives them).

    Attributes:
        stage_frames: T_s, frames added per stage (None: 0.33 s worth, the thesis' 40
            frames of 120 Hz data).
        seeds: CMA-ES runs per optimised variant (thesis: 3).
        population: candidates per CMA-ES run (None: pycma's default 4 + 3 ln n).
        generations: CMA-ES generations per BatchOp.
        sigma: CMA-ES initial step size in scaled units (`Codec.scale`).
        tail_s: Delta T of the stability term (s).
        lambdas: (like, stability, prior, contact, torque) weights of eq. (5.13).
        max_states: most states the chain may reach (None: one per stage).
        refine: run Algorithm 6's contact-transition and loop refinements.
        delta: refinement acceptance, E' < E (1 + delta) (thesis: 15 %).
        contact_window_s: a time transition within this of a contact event becomes a
            transition on that contact (thesis: 0.2 s).
        chunk: frames per compiled simulation call.
        new_state_target: where a state added at a stage starts: "previous" (a copy of
            the chain's last state), "reference" (the input's pose at the end of the
            stage's window, when the input has poses: mocap) or "auto" (reference when
            the input has poses, else previous).
        robust: worlds per candidate of the perturbation check (`robust_choice`) that
            picks each stage's and each refinement's result (0: the lowest E as
            evaluated, no check).
        robust_noise: standard deviation of the initial-velocity perturbations of that
            check (rad/s, m/s).
        grad_steps: Adam iterations of the gradient refinement after Algorithm 6
            (`inference.grad_refine`; 0: none).
        seed: random seed (CMA-ES seeds derive from it).
    """

    stage_frames: int | None = None
    seeds: int = 3
    population: int | None = None
    generations: int = 20
    sigma: float = 0.5
    tail_s: float = 0.1
    lambdas: tuple = (1.0, 1.0, 1.0, 1.0, 1e-4)
    max_states: int | None = None
    refine: bool = True
    delta: float = 0.15
    contact_window_s: float = 0.2
    chunk: int = 10
    new_state_target: str = "auto"
    robust: int = 8
    robust_noise: float = 1e-3
    grad_steps: int = 0
    seed: int = 0

    def check(self) -> None:
        """Raises ValueError naming the first setting out of range."""
        if self.stage_frames is not None and self.stage_frames < 1:
            raise ValueError(f"--stage-frames: must be >= 1, got {self.stage_frames}")
        if self.seeds < 1:
            raise ValueError(f"--seeds: must be >= 1, got {self.seeds}")
        if self.population is not None and self.population < 4:
            raise ValueError(f"--population: must be >= 4, got {self.population}")
        if self.generations < 1:
            raise ValueError(f"--generations: must be >= 1, got {self.generations}")
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise ValueError(f"sigma: must be > 0, got {self.sigma}")
        if not self.tail_s >= 0:
            raise ValueError(f"tail_s: must be >= 0, got {self.tail_s}")
        if self.new_state_target not in ("auto", "previous", "reference"):
            raise ValueError("--new-state-target: auto, previous or reference, got "
                             f"{self.new_state_target!r}")
        if self.grad_steps < 0:
            raise ValueError(f"--grad-steps: must be >= 0, got {self.grad_steps}")
        if self.robust < 0:
            raise ValueError(f"--robust: must be >= 0, got {self.robust}")
        if not (self.robust_noise >= 0 and math.isfinite(self.robust_noise)):
            raise ValueError(f"robust_noise: must be >= 0, got {self.robust_noise}")
        if len(self.lambdas) != 5 or any(not (v >= 0) for v in self.lambdas):
            raise ValueError("lambdas: five weights >= 0 (like, stability, prior, contact, "
                             "torque)")


# --------------------------------------------------------------------------- encoding


@dataclass(frozen=True)
class Codec:
    """Flat, scaled parameter vectors <-> the varied entries of `ControllerParams`.

    Attributes:
        states: the optimised FSM states (indices).
        initial: q0 and qdot0 are varied too.
        ntarget, ngroups, ndof: sizes.
        pca: targets are PCA coefficients (scale: `target_scale` each) else angles.
        target_scale: (nt,) scale of a target entry (rad, or coefficient sigma).
    """

    states: tuple
    initial: bool
    ntarget: int
    ngroups: int
    ndof: int
    target_scale: tuple

    # per-state block: target, root (3), alpha (G), log10 softness (G), balance (3),
    # duration (1)
    @property
    def block(self) -> int:
        return self.ntarget + 3 + 2 * self.ngroups + 3 + 1

    @property
    def size(self) -> int:
        return len(self.states) * self.block + (2 * self.ndof if self.initial else 0)

    def scale(self) -> np.ndarray:
        """(size,) the value change of one unit of each vector entry."""
        g = self.ngroups
        blk = np.concatenate([np.asarray(self.target_scale, float), np.full(3, 0.1),
                              np.full(g, 0.03), np.full(g, 0.5), np.full(3, 0.2), [0.05]])
        parts = [blk] * len(self.states)
        if self.initial:
            q = np.full(self.ndof, 0.05)
            q[:3] = 0.02
            qd = np.full(self.ndof, 0.3)
            qd[:3] = 0.1
            parts += [q, qd]
        return np.concatenate(parts)

    def values(self, p: dict) -> np.ndarray:
        """The unscaled values (size,) of host parameters `p` (numpy dict)."""
        out = []
        for i in self.states:
            d = p["duration"][i]
            out += [p["target"][i], p["root_target"][i], p["alpha"][i],
                    np.log10(np.maximum(p["softness"][i], 1e-12)), p["balance"][i],
                    [0.25 if d >= INF_DURATION else d]]  # an end-of-chain state's is unused
        if self.initial:
            out += [p["q0"], p["qdot0"]]
        return np.concatenate([np.asarray(v, float).ravel() for v in out])

    def split(self, v):
        """The raw fields of the values `v` (size,) (numpy or jnp): a list of (state index,
        target, root target (3,), alpha (G,), log10 softness (G,), balance (3,),
        duration ()) per varied state, and (q0, qdot0) (None without `initial`)."""
        nt, g = self.ntarget, self.ngroups
        blocks, o = [], 0
        for i in self.states:
            blk = v[o:o + self.block]
            o += self.block
            blocks.append((i, blk[:nt], blk[nt:nt + 3], blk[nt + 3:nt + 3 + g],
                           blk[nt + 3 + g:nt + 3 + 2 * g], blk[nt + 3 + 2 * g:nt + 6 + 2 * g],
                           blk[nt + 6 + 2 * g]))
        init = (v[o:o + self.ndof], v[o + self.ndof:o + 2 * self.ndof]) if self.initial else None
        return blocks, init

    def fields(self, v, clip: bool = True, xp=np):
        """`split` with the parameters' own values: softness 10^(log10 clipped to
        [-8, 0]) and, when `clip`, alpha, balance and duration clipped into their valid
        ranges; `xp` the array module (numpy, or jax.numpy to stay differentiable)."""
        blocks, init = self.split(v)
        out = []
        for i, t, r, a, logs, b, d in blocks:
            s = 10.0 ** xp.clip(logs, -8.0, 0.0)
            if clip:
                a = xp.clip(a, ALPHA_RANGE[0], 1.0)
                b = xp.stack([xp.clip(b[0], -2.0, 2.0), xp.clip(b[1], -2.0, 2.0),
                              xp.clip(b[2], 0.0, 1.0)])
                d = xp.maximum(d, 0.02)
            out.append((i, t, r, a, s, b, d))
        return out, init

    def apply(self, p: dict, v: np.ndarray, clip: bool = True) -> dict:
        """A copy of host parameters `p` with the entries of values `v` (size,) set,
        clipped into the valid ranges when `clip` (`fields`; a state whose duration is
        the end of the chain keeps it)."""
        p = {k: np.array(x, float, copy=True) for k, x in p.items()}
        blocks, init = self.fields(np.asarray(v, float), clip)
        for i, t, r, a, s, b, d in blocks:
            p["target"][i], p["root_target"][i] = t, r
            p["alpha"][i], p["softness"][i], p["balance"][i] = a, s, b
            if p["duration"][i] < INF_DURATION:
                p["duration"][i] = d
        if init is not None:
            p["q0"], p["qdot0"] = init
        return p


def prior_penalty(codec: Codec, v, target_box=None, xp=np):
    """E_prior (eq. 5.27) of the values v (size,): the linear penalty outside the uniform
    priors of eqs. (5.20)-(5.26) (`target_box`: (lo, hi) of the targets; None: no box).
    A float with numpy; with `xp` = jax.numpy a differentiable scalar."""
    def out(x, lo, hi):
        return xp.sum(xp.maximum(0.0, x - hi) + xp.maximum(0.0, lo - x))

    e = 0.0
    for _, t, _, a, logs, b, d in codec.split(v if xp is not np else np.asarray(v, float))[0]:
        if target_box is not None:
            e = e + out(t, target_box[0], target_box[1])
        e = e + out(a, *ALPHA_RANGE) + out(10.0 ** logs, *SOFTNESS_RANGE)
        for k in range(3):
            e = e + out(b[k], *BALANCE_RANGE[k])
        e = e + out(d, *DURATION_RANGE)
    return float(e) if xp is np else xp.asarray(e, v.dtype)


def host_params(params: ControllerParams) -> dict:
    """Numpy copies of a single controller's parameter leaves."""
    return {f.name: np.array(getattr(params, f.name), float)
            for f in dataclasses.fields(params)}


def stack_params(ps: list[dict]) -> ControllerParams:
    """A batched `ControllerParams` (leading axis B) of host parameter dicts."""
    return ControllerParams(**{k: jnp.asarray(np.stack([p[k] for p in ps]), jnp.float32)
                               for k in ps[0]})


# --------------------------------------------------------------------------- problem


@dataclass(eq=False)
class Problem:
    """What every evaluation needs: the world, the reference and the settings."""

    model: object
    info: object
    ref: np.ndarray  # (T, 3 nchar, 3) reference part markers, or (T, V, H, W) masks
    steps: int  # simulator steps per frame
    fps: float
    settings: CaptureSettings
    target_box: tuple | None = None
    target_scale: tuple = ()
    rast: object = None  # the body's Rasterizer when `ref` holds silhouettes
    cams: object = None  # their CameraArrays
    evaluations: int = 0
    sim_s: float = 0.0
    cma_s: float = 0.0

    @property
    def n_tail(self) -> int:
        return int(round(self.settings.tail_s * self.fps))

    def weights(self) -> Weights:
        lam = self.settings.lambdas
        return Weights(*(jnp.asarray(x, jnp.float32) for x in (lam[0], lam[1], lam[3],
                                                              lam[4])))


def evaluate(problem: Problem, structure: Structure, plist: list[dict], n_obs: int,
             batch: int | None = None) -> dict:
    """Objective terms of host parameter dicts over the first n_obs frames (one batch,
    padded to `batch` candidates with copies of the first so that the compiled program
    is reused; more than `batch` candidates: batches of `batch`, the terms concatenated)."""
    if batch and len(plist) > batch:
        outs = [evaluate(problem, structure, plist[o:o + batch], n_obs, batch)
                for o in range(0, len(plist), batch)]
        return {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}
    n = len(plist)
    pad = plist + [plist[0]] * max(0, (batch or n) - n)
    t0 = time.perf_counter()
    out = run_window(structure, problem.model, problem.info, stack_params(pad),
                     problem.ref, n_obs, problem.n_tail, problem.steps,
                     problem.settings.chunk, problem.weights(), problem.rast,
                     problem.cams)
    problem.sim_s += time.perf_counter() - t0
    problem.evaluations += n
    return {k: v[:n] for k, v in out.items()}


@dataclass
class Candidate:
    """A controller: structure, host parameters, objective value and its terms."""

    structure: Structure
    params: dict
    energy: float
    terms: dict = field(default_factory=dict)
    chain: int = 1  # states in use (the chain length M)
    robust: float | None = None  # the mean E of its perturbation check (`robust_choice`)


def terms_of(out: dict, j: int, prior: float, lam) -> dict:
    """The objective terms of candidate j of an `evaluate` result with its E_prior."""
    return {"like": float(out["like"][j]), "stability": float(out["stability"][j]),
            "prior": float(prior), "contact": float(out["contact"][j]),
            "torque": float(out["torque"][j]), "failed": bool(out["failed"][j]),
            "energy": float(out["energy"][j] + lam[2] * prior)}


def batch_op(problem: Problem, jobs: list[tuple], n_obs: int, batch: int | None = None,
             progress=None) -> list[Candidate]:
    """Algorithm 4 for several (structure, start Candidate, codec, seed) jobs at once:
    one pycma instance per job; every generation the candidates of all jobs are
    simulated as one batch. Returns the best candidate found by each job (the start
    itself when nothing better was found)."""
    import cma

    s = problem.settings
    lam = s.lambdas
    structure = jobs[0][0]
    if any(j[0] != structure for j in jobs):
        raise ValueError("batch_op: the jobs of one batch share one structure")
    es, best = [], []
    for _, start, codec, seed in jobs:
        x0 = np.zeros(codec.size)
        opts = {"seed": int(seed) + 1, "verbose": -9, "maxiter": s.generations}
        if s.population is not None:
            opts["popsize"] = int(s.population)
        es.append(cma.CMAEvolutionStrategy(x0, s.sigma, opts))
        best.append(start)
    base = [(codec.values(start.params), codec.scale()) for _, start, codec, _ in jobs]
    for gen in range(s.generations):
        t0 = time.perf_counter()
        asks = [e.ask() for e in es]
        plist, priors = [], []
        for (_, start, codec, _), (v0, sc), xs in zip(jobs, base, asks):
            for x in xs:
                v = v0 + sc * np.asarray(x)
                plist.append(codec.apply(start.params, v))
                priors.append(prior_penalty(codec, v, problem.target_box))
        problem.cma_s += time.perf_counter() - t0
        out = evaluate(problem, structure, plist, n_obs, batch)
        t0 = time.perf_counter()
        e_all = out["energy"] + lam[2] * np.asarray(priors)
        o = 0
        for k, (e, xs) in enumerate(zip(es, asks)):
            ek = e_all[o:o + len(xs)]
            e.tell(xs, [float(v) for v in ek])
            j = int(np.argmin(ek))
            if ek[j] < best[k].energy:
                best[k] = Candidate(structure, plist[o + j], float(ek[j]),
                                    terms_of(out, o + j, priors[o + j], lam), best[k].chain)
            o += len(xs)
        problem.cma_s += time.perf_counter() - t0
        if progress:
            progress(gen + 1, min(c.energy for c in best))
    return best


def robust_choice(problem: Problem, cands: list[Candidate], n_obs: int,
                  batch: int | None, seed: int) -> tuple[Candidate, list]:
    """The candidate of `cands` (sharing one structure) whose E, averaged over
    `settings.robust` copies with the initial velocity perturbed (N(0, robust_noise^2)
    per DOF, the same perturbations for every candidate), is lowest; returns it with its
    `robust` value set, and a log (per distinct candidate: E as evaluated, the mean and
    the largest perturbed E).

    Beyond the thesis: the simulated motion of a controller that balances on the edge
    of a stumble depends on perturbations as small as rounding, and the rounding of a
    world's floating-point operations depends on the batch it is simulated in (XLA's
    reductions and vector loops are arranged by shape), so the E that CMA-ES saw in a
    batch of candidates is not what a replay of that controller alone gives. Choosing by
    the perturbed mean picks the controller whose E holds in any batch. Every perturbed
    world is simulated in batches of `batch` (the stage's compiled batch size)."""
    s = problem.settings
    uniq = []
    for c in cands:
        if not any(c.params is u.params for u in uniq):
            uniq.append(c)
    if s.robust <= 0:
        return min(uniq, key=lambda c: c.energy), []
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((s.robust, len(uniq[0].params["qdot0"]))) * s.robust_noise
    plist = [dict(c.params, qdot0=np.asarray(c.params["qdot0"], float) + n)
             for c in uniq for n in noise]
    e = np.asarray(evaluate(problem, uniq[0].structure, plist, n_obs, batch)["energy"])
    e = e.reshape(len(uniq), s.robust)
    prior = np.array([s.lambdas[2] * c.terms.get("prior", 0.0) for c in uniq])
    mean = e.mean(1) + prior
    log = [{"energy": c.energy, "perturbed_mean": float(m), "perturbed_max": float(x + pr)}
           for c, m, x, pr in zip(uniq, mean, e.max(1), prior)]
    j = int(np.argmin(mean))
    return dataclasses.replace(uniq[j], robust=float(mean[j])), log


def _popsize(codec: Codec, s: CaptureSettings) -> int:
    return int(s.population) if s.population is not None else 4 + int(3 * math.log(codec.size))


# --------------------------------------------------------------------------- Algorithm 5


@dataclass
class CaptureState:
    """The result of the stages done so far (checkpointed by the app after each)."""

    stage: int
    current: Candidate
    history: list = field(default_factory=list)  # per stage: dict of what was tried


def _codec(problem: Problem, structure: Structure, states: tuple) -> Codec:
    lay = structure.layout
    return Codec(tuple(states), 0 in states, structure.ntarget, lay.ngroups, lay.ndof,
                 problem.target_scale)


def _with_chain(params: dict, m: int) -> dict:
    """Host parameters with state m - 1 the end of the chain (duration beyond any
    window) and states m .. copies of it (never reached)."""
    p = {k: np.array(v, float, copy=True) for k, v in params.items()}
    last = m - 1
    for k in ("target", "root_target", "alpha", "softness", "balance"):
        p[k][m:] = p[k][last]
    p["duration"][last:] = INF_DURATION
    return p


def _grow(params: dict, m: int, target=None, duration: float = 0.25) -> dict:
    """S_M -> S_M+: state m - 1 gets a duration (default the initial 0.25 s of Algorithm
    4, line 4) and state m (a copy of it, or with the joint-angle `target` when given)
    becomes the end of the chain."""
    p = _with_chain(params, m + 1)
    p["duration"][m - 1] = duration
    if target is not None:
        p["target"][m:] = target
    return p


def handover(problem: Problem, current: Candidate, n_obs: int, changed=None) -> float:
    """The duration the chain's last state gets when a state is added after it: it keeps
    the frames it was fitted to and hands over where the previous stage's window ended,
    or, when the current controller's contact state changes more than once in that time
    (`changed`: per frame, as `run_window` reports it), half a frame before the second of
    those changes, so that the state holds one (E_contact, eq. 5.28, costs 10 000
    otherwise) and as many of its frames as it can; within the duration prior of eq.
    (5.22)."""
    m = current.chain
    begin = float(np.sum(current.params["duration"][:m - 1]))
    end = max(n_obs - problem.settings.stage_frames, 0) / problem.fps
    if changed is not None:
        t = (np.flatnonzero(np.asarray(changed, bool)) + 1) / problem.fps
        t = t[(t > begin) & (t <= end)]
        if len(t) > 1:
            end = t[1] - 0.5 / problem.fps
    return float(np.clip(end - begin, DURATION_RANGE[0], DURATION_RANGE[1]))


def stage_jobs(problem: Problem, structure: Structure, current: Candidate, n_obs: int,
               seed: int, grow: bool, target=None, duration: float = 0.25
               ) -> tuple[list, list]:
    """The BatchOp jobs of one stage: re-optimise S_M and (grow) try S_M+ (the chain's
    last state getting `duration`, see `handover`), each with the last one and the last
    two states varied, each with `seeds` seeds; returns (jobs, labels)."""
    s = problem.settings
    jobs, labels = [], []
    variants = [("keep", current.chain, current.params)]
    if grow:
        variants.append(("add", current.chain + 1, _grow(current.params, current.chain,
                                                          target, duration)))
    for name, m, p in variants:
        for last in (1, 2):
            if last > m:
                continue
            states = tuple(range(m - last, m))
            codec = _codec(problem, structure, states)
            start = Candidate(structure, p, math.inf, {}, m)
            for k in range(s.seeds):
                jobs.append((structure, start, codec, seed + 1000 * len(jobs) + k))
                labels.append({"variant": name, "states": m, "optimised": list(states),
                               "seed": k})
    return jobs, labels


def incremental(problem: Problem, structure: Structure, init: dict, n_frames: int,
                state: CaptureState | None = None, on_stage=None, progress=None,
                target_hint=None) -> CaptureState:
    """Algorithm 5 from the start or from a checkpointed `state`: stages of T_s frames;
    at each stage re-optimise the chain and try adding a state (every variant one
    BatchOp, all in one batch), keep the lowest E.

    `target_hint(n)` (optional, joint-angle targets only): the initial target (nt,) of a
    state added at a stage whose window ends at frame n, e.g. the reference pose there
    (for mocap input; the thesis starts every state at the initial pose, Algorithm 4
    line 4). The first state starts at `init`'s target unless a hint is given.

    `on_stage(state)` is called after every finished stage (the app checkpoints there).
    """
    s = problem.settings
    ts = s.stage_frames
    nst = -(-n_frames // ts)
    m_max = structure.nstates
    if state is None:
        p0 = _with_chain(init, 1)
        if target_hint is not None:
            p0["target"][:] = target_hint(min(ts, n_frames))
        state = CaptureState(0, Candidate(structure, p0, math.inf, {}, 1))
    # one batch size for every stage: the largest stage's (2 variants x 2 x seeds jobs)
    codec2 = _codec(problem, structure, (0, 1))
    batch = 4 * s.seeds * _popsize(codec2, s)
    for i in range(state.stage, nst):
        n_obs = min((i + 1) * ts, n_frames)
        grow = i > 0 and state.current.chain < m_max
        hint = target_hint(n_obs) if (target_hint is not None and grow) else None
        t0 = time.perf_counter()
        # the current controller on the longer window (where its contacts change)
        cur = evaluate(problem, structure, [state.current.params], n_obs, batch)
        split = handover(problem, state.current, n_obs, cur["changed"][0])
        jobs, labels = stage_jobs(problem, structure, state.current, n_obs,
                                  s.seed + 7919 * i, grow, hint, split)
        # every BatchOp returns its start unless it finds something better: S_M+ as it
        # starts is evaluated too
        grown = [j[1].params for j in jobs if j[1].chain > state.current.chain][:1]
        ev_add = evaluate(problem, structure, grown, n_obs, batch) if grown else None
        scored = []
        for st_, start, codec, seed in jobs:
            ev = ev_add if start.chain > state.current.chain else cur
            pr = prior_penalty(codec, codec.values(start.params), problem.target_box)
            scored.append((st_, dataclasses.replace(
                start, energy=float(ev["energy"][0] + s.lambdas[2] * pr),
                terms=terms_of(ev, 0, pr, s.lambdas)), codec, seed))
        res = batch_op(problem, scored, n_obs, batch,
                       progress=(lambda g, e, i=i: progress(i, g, e)) if progress else None)
        keep = Candidate(structure, state.current.params, float(cur["energy"][0]),
                         terms_of(cur, 0, 0.0, s.lambdas), state.current.chain)
        best, rlog = robust_choice(problem, res + [keep], n_obs, batch, s.seed + 104729 * i)
        ncand = sum(_popsize(j[2], s) for j in jobs)
        state = CaptureState(i + 1, best, state.history + [{
            "stage": i + 1, "frames": n_obs, "seconds": time.perf_counter() - t0,
            "candidates": ncand, "batch": max(batch, ncand),
            "handover_s": split if grow else None,
            "tried": [{**lab, "energy": c.energy} for lab, c in zip(labels, res)],
            "robust": rlog, "chosen_states": best.chain, "energy": best.energy,
            "robust_energy": best.robust, "terms": best.terms}])
        if on_stage:
            on_stage(state)
    return state


# --------------------------------------------------------------------------- Algorithm 6


def contact_events(contact: np.ndarray, fps: float) -> list[tuple[float, str]]:
    """(time s, "left" | "right") of the frames where a foot becomes supported, from
    per-frame (T, 2) bool (right, left) foot support."""
    ev = []
    for side, name in ((0, "right"), (1, "left")):
        c = np.asarray(contact[:, side], bool)
        on = np.flatnonzero(c[1:] & ~c[:-1]) + 1
        ev += [(float(t) / fps, name) for t in on]
    return sorted(ev)


def contact_structure(structure: Structure, params: dict, chain: int, events, window: float
                      ) -> tuple[Structure, list]:
    """T_perp (thesis 5.5.1.3): the time transitions of the chain that happen within
    `window` s of exactly one foot-contact event become transitions on that contact.
    Returns the new structure and the states changed."""
    kinds = list(structure.kinds)
    t, changed = 0.0, []
    for i in range(chain - 1):
        t += float(params["duration"][i])
        near = [e for e in events if abs(e[0] - t) <= window]
        if len(near) == 1:
            kinds[i] = near[0][1]
            changed.append(i)
    return make_structure(structure.layout, kinds, structure.stance, structure.loop,
                          structure.encoding, structure.npc, structure.pca_sincos,
                          structure.pca_root, structure.heading,
                          structure.root_torque), changed


def _action_distance(p: dict, i: int, j: int) -> float:
    return float(np.max(np.abs(p["target"][i] - p["target"][j])))


def loop_structure(structure: Structure, params: dict, chain: int, tol: float = 0.1
                   ) -> tuple[Structure, dict, int] | None:
    """T_inf: the chain's last state loops back to the earliest state k whose action
    (transition kind and target pose within `tol` rad) matches the state after the last
    one; the chain is cut to that last state. None when no state qualifies."""
    if chain < 3:
        return None
    for cut in range(chain - 1, 1, -1):  # the new last state index: cut - 1
        nxt = cut  # the state that would follow
        for k in range(0, cut - 1):
            if (structure.kinds[k] == structure.kinds[nxt]
                    and _action_distance(params, k, nxt) < tol):
                kinds = structure.kinds[:cut]
                st = make_structure(structure.layout, kinds, structure.stance[:cut], k,
                                    structure.encoding, structure.npc,
                                    structure.pca_sincos, structure.pca_root,
                                    structure.heading, structure.root_torque)
                p = {key: (v[:cut] if np.ndim(v) >= 1 and key in
                           ("target", "root_target", "alpha", "softness", "balance",
                            "duration") else v) for key, v in params.items()}
                p["duration"] = np.array(params["duration"][:cut], float)
                return st, p, k
    return None


def trim(structure: Structure, params: dict, chain: int) -> tuple[Structure, dict]:
    """The controller with only its chain's states (the unreached padding states
    dropped)."""
    st = make_structure(structure.layout, structure.kinds[:chain], structure.stance[:chain],
                        structure.loop if structure.loop is not None and
                        structure.loop < chain else None,
                        structure.encoding, structure.npc, structure.pca_sincos,
                        structure.pca_root, structure.heading, structure.root_torque)
    p = {k: (np.array(v[:chain]) if k in ("target", "root_target", "alpha", "softness",
                                          "balance", "duration") else v)
         for k, v in params.items()}
    return st, p


def refine(problem: Problem, current: Candidate, n_frames: int, foot_contact: np.ndarray,
           progress=None) -> tuple[Candidate, list]:
    """Algorithm 6 lines 2-9 on the captured chain: T_perp, then T_inf, each re-optimised
    over the whole window (all chain states varied, `seeds` seeds in one batch) and
    accepted when E' < E (1 + delta). `foot_contact` (T, 2): the simulated chain's
    per-frame (right, left) support. Returns the result and a log of what was tried."""
    s = problem.settings
    log = []
    st0, p0 = trim(current.structure, current.params, current.chain)
    cur = Candidate(st0, p0, current.energy, current.terms, current.chain, current.robust)
    events = contact_events(foot_contact, problem.fps)
    st1, changed = contact_structure(st0, p0, cur.chain, events, s.contact_window_s)
    tries = []
    if changed:
        tries.append(("contact", st1, p0, {"states": changed}))
    for name, st, p, extra in tries:
        res = _reoptimise(problem, st, p, cur.chain, n_frames, progress)
        ok = _score(res) < _score(cur) * (1 + s.delta)
        log.append({"transform": name, **extra, "energy": res.energy,
                    "before": cur.energy, "robust": res.robust, "robust_before": cur.robust,
                    "accepted": bool(ok)})
        if ok:
            cur = res
    lp = loop_structure(cur.structure, cur.params, cur.chain)
    if lp is not None:
        st, p, k = lp
        res = _reoptimise(problem, st, p, st.nstates, n_frames, progress)
        ok = _score(res) < _score(cur) * (1 + s.delta)
        log.append({"transform": "loop", "to": k, "states": st.nstates,
                    "energy": res.energy, "before": cur.energy, "robust": res.robust,
                    "robust_before": cur.robust, "accepted": bool(ok)})
        if ok:
            cur = res
    else:
        log.append({"transform": "loop", "accepted": False, "reason": "no matching state"})
    return cur, log


def _reoptimise(problem: Problem, structure: Structure, params: dict, chain: int,
                n_frames: int, progress=None) -> Candidate:
    s = problem.settings
    states = tuple(range(max(0, chain - 2), chain))
    codec = _codec(problem, structure, states)
    start = Candidate(structure, params, math.inf, {}, chain)
    jobs = [(structure, start, codec, s.seed + 31 * k) for k in range(s.seeds)]
    batch = s.seeds * _popsize(codec, s)  # batch_op's: one compiled program
    res = batch_op(problem, jobs, n_frames, batch, progress)
    cur = evaluate(problem, structure, [params], n_frames, batch)
    keep = Candidate(structure, params, float(cur["energy"][0]),
                     terms_of(cur, 0, 0.0, s.lambdas), chain)
    return robust_choice(problem, res + [keep], n_frames, batch, s.seed + 31 * chain)[0]


def _score(c: Candidate) -> float:
    """What refinement compares: the perturbed mean E when the check ran, else E."""
    return c.robust if c.robust is not None else c.energy

