"""Gradient refinement of a captured controller through the differentiable simulator.

Beyond the thesis: chapter 5 (5.5.1, Algorithms 4-6) optimises controllers with
CMA-ES only. Here the continuous parameters of the best CMA-ES controller (per state
the joint-angle targets or PCA coefficients, the root orientation target, alpha and
log10 softness per DOF group, the balance vartheta) are optimised further by Adam on
`jax.grad` of the capture objective through the simulator, and the result is kept only
if it lowers the true objective E (`inference.capture.evaluate` plus the prior), so a
refinement never makes a capture worse.

    cand, log = grad_refine(problem, best, n_frames, steps=30)
    log["energy_before"], log["energy_after"], log["accepted"]

What is differentiated (`refine_loss`): the objective of `run_window` for ONE
candidate (or a small batch of perturbed copies, `smooth`): lambda_l E_like +
lambda_s E_stability + lambda_t E_torque, plus lambda_p E_prior of the unclipped values
(its linear penalty, eq. 5.27, written in jnp), simulated from the candidate's q0, qdot0
with `rollout_batch` and the controller policy, one `lax.scan` over the frames in one
`jit`. Differences from the true E:

- E_contact (eq. 5.28) is left out: it is piecewise constant (its gradient is zero
  wherever it is defined); the true E that decides keeps it.
- The durations phi_i are not varied: a time transition is a comparison, so E is
  piecewise constant in them too. q0 and qdot0 are fixed (Algorithm 5 fixes them with
  the first state).
- `window` (frames, default 10): truncated back-propagation. The simulator state (and
  the policy state, the last `StepInfo`) is detached from AD every `window` frames, so
  a frame's error is differentiated only through the dynamics of the last <= `window`
  frames (plus through the parameters, which act in every frame). docs/design.md
  ("Gradients through rollouts") measures gradients through contact rollouts to be
  bounded and of the right sign over 40 steps but blowing up on single worlds, and
  advises short windows or smoothed objectives; the forward value is unchanged (the
  loss equals E minus E_contact, up to the rounding of a batch of one).
- `smooth` (>= 2, even): the gradient of a Gaussian-smoothed objective, the mean over
  `smooth` antithetic copies with the scaled parameters perturbed by N(0, sigma^2) (new
  noise every iteration), in one batch. 0 (default): the candidate alone.
- Non-finite gradients are zeroed and the gradient is clipped to a global norm (the
  thesis' FAILED candidates have no useful gradient).

The optimiser is optax's Adam on the scaled vector x (v = v0 + scale x, the units
CMA-ES searches in, `Codec.scale`); any optax `GradientTransformation` may be passed as
`optimizer` instead. The true E is evaluated
with `capture.evaluate` (in batches of the caller's `batch`, so the compiled programs
of the capture are reused) on the input, on the iterate of lowest loss, on the final
iterate and on every `eval_every`-th, all in the same batch; the lowest wins when it is
below the input's.

Measured (2-core CPU shared with other jobs, float32):

- Cost: the first gradient traces for about 27 s (JAX's AD of the controller step; the
  persistent compilation cache does not keep traces) and compiles for 40-75 s more
  without a cached program; then 0.3 s per iteration at 18 frames, 0.9-1.1 s at 52
  frames (40 observed + 12 stability), one candidate.
- vondrak18 dropped 3 cm, a 2-state controller, the reference its own motion, targets
  perturbed by N(0, 0.05^2) rad: E 0.43 -> 0.053 in 15 iterations
  (tests/test_grad_refine.py).
- A tiny capture of CMU 02_01 (frames 0:41, 2 states, 1 seed, population 8, 4
  generations; scripts/grad_refine_table.py): E 9.93 -> 3.77 in 30 iterations (E_like
  5.65 -> 2.84, E_stability 4.05 -> 0.73, E_torque 2359 -> 1953), the perturbed mean
  of `robust_choice` 10.05 -> 3.93. Iterates of lower loss hit E_contact's 10 000 now
  and then (see eval_every).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.inference.capture import (
    INF_DURATION,
    Candidate,
    Codec,
    evaluate,
    prior_penalty,
    stack_params,
    terms_of,
)

__all__ = ["continuous_mask", "decode", "grad_refine", "prior_penalty_jnp",
           "refine_codec", "refine_loss"]


# --------------------------------------------------------------------------- decoding


def decode(codec: Codec, base, v, clip: bool = True):
    """`Codec.apply` in jnp (differentiable in `v`): the `ControllerParams` `base` (ONE
    controller, no batch axis; jnp leaves) with the entries of the values `v` (size,)
    set, clipped into the valid ranges when `clip` (`Codec.fields`, the mapping of the
    numpy `Codec.apply`; a state whose duration is the end of the chain keeps it)."""
    dtype = base.target.dtype
    v = jnp.asarray(v, dtype)
    target, root, alpha = base.target, base.root_target, base.alpha
    soft, bal, dur = base.softness, base.balance, base.duration
    blocks, init = codec.fields(v, clip, xp=jnp)
    for i, t, r, a, s, b, d in blocks:
        target = target.at[i].set(t)
        root = root.at[i].set(r)
        alpha = alpha.at[i].set(a)
        soft = soft.at[i].set(s.astype(dtype))
        bal = bal.at[i].set(b)
        dur = dur.at[i].set(jnp.where(dur[i] < INF_DURATION, d, dur[i]))
    kw = {"target": target, "root_target": root, "alpha": alpha, "softness": soft,
          "balance": bal, "duration": dur}
    if init is not None:
        kw["q0"], kw["qdot0"] = init
    return dataclasses.replace(base, **kw)


def prior_penalty_jnp(codec: Codec, v, target_box=None):
    """`capture.prior_penalty` (E_prior, eq. 5.27) in jnp (differentiable): the linear
    penalty of the unclipped values `v` (size,) outside the uniform priors."""
    return prior_penalty(codec, v, target_box, xp=jnp)


def refine_codec(problem, candidate: Candidate, states="chain") -> Codec:
    """The Codec of the states refined: "chain" (every state of the chain), "last2" (the
    chain's last one or two, as Algorithm 5's stages vary) or a tuple of indices; q0 and
    qdot0 are not varied."""
    m = int(candidate.chain)
    if states == "chain":
        sel = tuple(range(m))
    elif states == "last2":
        sel = tuple(range(max(0, m - 2), m))
    else:
        sel = tuple(int(i) for i in states)
    lay = candidate.structure.layout
    return Codec(sel, False, candidate.structure.ntarget, lay.ngroups, lay.ndof,
                 tuple(problem.target_scale))


def continuous_mask(codec: Codec) -> np.ndarray:
    """(size,) 1.0 on the entries the gradient moves (targets, root targets, alpha, log10
    softness, balance), 0.0 on the durations and on q0, qdot0."""
    blk = np.ones(codec.block)
    blk[-1] = 0.0  # duration
    parts = [blk] * len(codec.states)
    if codec.initial:
        parts.append(np.zeros(2 * codec.ndof))
    return np.concatenate(parts)


# --------------------------------------------------------------------------- the loss


_LOSS: dict = {}


def _single(params):
    return jax.tree_util.tree_map(lambda a: a[0], params)


def _loss_fn(structure, codec: Codec, info, steps: int, nbatch: int, rast=None,
             has_box: bool = False):
    """The compiled value_and_grad of `refine_loss` (one per structure, codec, batch of
    copies and world; the window length and the truncation frames are traced or shapes,
    so JAX's own cache keeps one program per length)."""
    key = (structure, codec, id(info), steps, nbatch, rast, has_box)
    if key in _LOSS:
        return _LOSS[key][1]
    from physcap_jax.control.policy import controller_policy
    from physcap_jax.inference.capture_objective import initial_batch, part_markers
    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.step import rollout_batch

    policy = controller_policy(structure)
    nchar, nang = structure.layout.nchar, structure.layout.nang

    def distances(states, ref_t, stab_ref, cams):
        if rast is None:
            mk = part_markers(states.xpos, states.xquat, nchar)
            return (jnp.sum((mk - ref_t[None]) ** 2, (-1, -2)),
                    jnp.sum((mk - stab_ref[None]) ** 2, (-1, -2)))
        from physcap_jax.vision.likelihood import frame_energy

        hyp = rast(states.xpos[:, :nchar], states.xquat[:, :nchar], cams)
        return frame_energy(hyp, ref_t), frame_energy(hyp, stab_ref)

    def loss(x, model, base, v0, scale, noise, refs, w_obs, w_stab, cut, stab_ref,
             weights, lam_prior, box, cams):
        from physcap_jax.inference.capture_objective import FAILED

        vs = v0[None] + scale[None] * (x[None] + noise)  # (B, size)
        params = jax.vmap(lambda v: decode(codec, base, v))(vs)
        states, ps, inf, _ = initial_batch(structure, model, params, info)
        m0 = model.topo.motor_row_start
        dt = model.dt
        zero = jnp.zeros((nbatch,), v0.dtype)

        def frame(carry, xs):
            states, ps, inf, like, stab, tsq, bad = carry
            ref_t, wo, ws, c = xs
            # truncated back-propagation: detach the dynamic state every `window` frames
            states, ps, inf = jax.tree_util.tree_map(
                lambda a: jnp.where(c, jax.lax.stop_gradient(a), a), (states, ps, inf))
            states, nonfinite, ps, inf = rollout_batch(
                model, states, None, steps, policy=policy, params=params, policy_state=ps,
                info=inf, params_axes=0, devices=None)
            d_obs, d_stab = distances(states, ref_t, stab_ref, cams)
            tau = states.lam[:, m0:m0 + nang] / dt
            bad = bad | jnp.any(nonfinite, 0) | ~jnp.all(jnp.isfinite(states.xpos), (1, 2))
            like = like + wo * jnp.nan_to_num(d_obs, nan=FAILED, posinf=FAILED)
            stab = stab + ws * jnp.nan_to_num(d_stab, nan=FAILED, posinf=FAILED)
            tsq = tsq + wo * jnp.nan_to_num(jnp.sum(tau ** 2, -1), nan=0.0, posinf=0.0)
            mk = (part_markers(states.xpos, states.xquat, nchar) if rast is None
                  else jnp.zeros((nbatch, 0, 3), states.xpos.dtype))
            return (states, ps, inf, like, stab, tsq, bad), jax.lax.stop_gradient(mk)

        init = (states, ps, inf, zero, zero, zero, jnp.zeros((nbatch,), bool))
        (_, _, _, like, stab, tsq, bad), mks = jax.lax.scan(frame, init,
                                                            (refs, w_obs, w_stab, cut))
        torque = jnp.sqrt(tsq + 1e-12)
        e = weights.like * like + weights.stability * stab + weights.torque * torque
        prior = jax.vmap(lambda v: prior_penalty_jnp(codec, v, box if has_box else None))(vs)
        total = e + lam_prior * prior
        aux = {"like": like, "stability": stab, "torque": torque, "prior": prior,
               "failed": bad, "energy": total, "markers": mks}
        return jnp.mean(total), aux

    fn = jit(jax.value_and_grad(loss, has_aux=True))
    _LOSS[key] = (info, fn)  # info kept alive: its id is in the key
    return fn


def refine_loss(problem, structure, codec: Codec, base_params: dict, n_frames: int,
                window: int | None = 10, smooth: int = 0, exact: bool = False):
    """The differentiable objective of `grad_refine` (module docstring) as a function
    `f(x, noise=None) -> ((loss, aux), grad)` of the scaled offset x (size,) (values
    v = v0 + scale x, v0 = codec.values(base_params)), evaluated over the first
    `n_frames` observed frames and the stability tail. `window`: frames of truncated
    back-propagation (None: through the whole window). `smooth`: copies in the batch
    (0: one, the candidate itself; `noise` (B, size) then perturbs them, in scaled
    units). `exact`: AD through the solver's warm starts
    (`SolverOptions.warmstart_grad`; the world's model with that static flag set, so a
    program of its own; the forward values are the same; default False, the simulator's
    own default: the warm starts are constants to AD).

    aux: per copy (B,) like, stability, torque, prior, failed, energy (the loss terms,
    weighted sum in energy), and markers (frames, B, 3 nchar, 3), the simulated part
    markers (empty for silhouette references). The attributes f.v0, f.scale (numpy) and
    f.batch hold the start values, the codec's scale and B."""
    model = problem.model
    if exact and not model.topo.warmstart_grad:
        from physcap_jax.sim.model import replace

        model = replace(model, topo=dataclasses.replace(model.topo, warmstart_grad=True))
    n_obs = int(n_frames)
    total = n_obs + problem.n_tail
    win = total if window is None else max(1, int(window))
    nb = max(1, int(smooth))
    ref = jnp.asarray(problem.ref, jnp.float32)
    idx = np.minimum(np.arange(total), n_obs - 1)
    refs = ref[jnp.asarray(idx)]
    stab_ref = ref[n_obs - 1]
    w_obs = jnp.asarray((np.arange(total) < n_obs).astype(np.float32))
    w_stab = jnp.asarray((np.arange(total) >= n_obs).astype(np.float32))
    cut = jnp.asarray((np.arange(total) % win == 0) & (np.arange(total) > 0))
    box = problem.target_box
    has_box = box is not None
    boxj = ((jnp.asarray(box[0], jnp.float32), jnp.asarray(box[1], jnp.float32))
            if has_box else None)
    base = _single(stack_params([base_params]))
    v0 = jnp.asarray(codec.values(base_params), jnp.float32)
    scale = jnp.asarray(codec.scale(), jnp.float32)
    lam_prior = jnp.asarray(problem.settings.lambdas[2], jnp.float32)
    weights = problem.weights()
    fn = _loss_fn(structure, codec, problem.info, int(problem.steps), nb, problem.rast,
                  has_box)

    def f(x, noise=None):
        if noise is None:
            noise = jnp.zeros((nb, codec.size), jnp.float32)
        return fn(jnp.asarray(x, jnp.float32), model, base, v0, scale,
                  jnp.asarray(noise, jnp.float32), refs, w_obs, w_stab, cut, stab_ref,
                  weights, lam_prior, boxj, problem.cams)

    f.v0, f.scale, f.batch = np.asarray(codec.values(base_params)), codec.scale(), nb
    return f


# --------------------------------------------------------------------------- optimiser


# --------------------------------------------------------------------------- driver


def _true_energy(problem, structure, codec, plist, vlist, n_frames, batch):
    """E (with the prior of `codec`'s entries) of host parameter dicts, in batches of
    `batch`; returns (energies, terms per candidate)."""
    out = evaluate(problem, structure, plist, n_frames, batch)
    terms = [terms_of(out, j, prior_penalty(codec, v, problem.target_box),
                      problem.settings.lambdas) for j, v in enumerate(vlist)]
    return np.asarray([t["energy"] for t in terms]), terms


def grad_refine(problem, candidate: Candidate, n_frames: int, steps: int = 30,
                lr: float = 0.1, window: int | None = 10, seed: int = 0,
                states="chain", batch: int | None = None, smooth: int = 0,
                sigma: float = 0.05, clip_norm: float = 10.0,
                eval_every: int | None = None, exact: bool = False,
                optimizer=None, robust: bool = False) -> tuple[Candidate, dict]:
    """Refine the continuous parameters of `candidate` by Adam on the gradient of the
    capture objective through the simulator; keep the result only if it lowers E.

    Beyond the thesis (its chapter 5 optimises controllers with CMA-ES only; module
    docstring for how the loss differs from E).

    Args:
        problem: the capture `Problem` (world, reference, settings).
        candidate: the controller (e.g. the result of `incremental` or `refine`).
        n_frames: observed frames T of the objective (the stability tail follows).
        steps: Adam iterations.
        lr: Adam's learning rate in scaled units (`Codec.scale`: 0.1 rad of target per
            unit without a PCA prior).
        window: frames of truncated back-propagation (None: the whole window).
        seed: seed of the smoothing noise.
        states: which states are varied, "chain", "last2" or indices (`refine_codec`).
        batch: the batch size of the true-E evaluations (the caller's compiled batch).
        smooth: 0, or an even number >= 2 of antithetic perturbed copies per gradient
            (Gaussian smoothing with `sigma`, scaled units).
        clip_norm: global-norm clipping of the (scaled) gradient.
        eval_every: also evaluate the true E of every eval_every-th iterate (None: as
            often as one batch of `batch` holds, with the input and the iterate of lowest
            loss; every 5th without a batch). E_contact, which the loss does not see,
            makes iterates of lower loss worse in E now and then: the more are scored,
            the better the pick.
        exact: differentiate through the solver's warm starts within a window
            (`SolverOptions.warmstart_grad`: the exact derivative of the float32
            simulation; in the air it equals central differences to 0.3 %, where the
            default detached warm starts are 8-11 % off). Through contacts the exact
            chain grows even within a window: on a 2-state controller captured from a
            walk (40 frames, window 10) its gradient norms reached 842 and Adam
            diverged after 11 iterations (E 9.93 -> 6.52 at best), where the default
            kept them under 17 and lowered E steadily (9.93 -> 3.77 in 30 iterations).
        optimizer: an optax `GradientTransformation` (default `optax.adam(lr)`).
        robust: also require the refined controller to win `capture.robust_choice`
            against the input (the perturbed-velocity check that picks the capture's
            results, `settings.robust` worlds each, in batches of `batch`); its result
            is then returned with `robust` set.

    Returns:
        (Candidate, log): the refined candidate when its true E is below the input's
        (both evaluated here, in one batch), else `candidate` itself; log: energy_before,
        energy_after (of what is returned), accepted, iterations, seconds, compile_s
        (the first gradient, compile included), terms_before / terms_after (like,
        stability, prior, contact, torque, failed, energy), grad_norms (per iteration,
        before clipping), losses (the differentiated loss per iterate), nonfinite
        (iterations whose gradient had non-finite entries), evaluated ([iteration, E] of
        every iterate evaluated; -1 the input), best_iteration (of what is returned;
        None when not accepted), lowest_loss_iteration, states, window, smooth, lr,
        robust (the `robust_choice` log, refined first, or None).
    """
    t_start = time.perf_counter()
    if smooth and (smooth < 2 or smooth % 2):
        raise ValueError(f"grad_refine: smooth must be 0 or even >= 2, got {smooth}")
    structure = candidate.structure
    codec = refine_codec(problem, candidate, states)
    f = refine_loss(problem, structure, codec, candidate.params, n_frames, window, smooth,
                    exact)
    mask = continuous_mask(codec)
    if eval_every is None:
        eval_every = (max(1, math.ceil(steps / max(1, batch - 2))) if batch else 5)
    import optax

    opt = optimizer if optimizer is not None else optax.adam(lr)
    rng = np.random.default_rng(seed)
    x = np.zeros(codec.size)
    ostate = opt.init(x)
    snaps = {}  # iteration -> x
    losses, norms, nonfinite = [], [], []
    best_loss, best_it, best_x = math.inf, -1, None
    compile_s = None
    for it in range(steps + 1):
        noise = None
        if smooth:
            h = rng.standard_normal((smooth // 2, codec.size)) * sigma * mask
            noise = np.concatenate([h, -h])
        t0 = time.perf_counter()
        (loss, aux), g = f(x, noise)
        loss = float(loss)
        g = np.asarray(g, float) * mask
        if compile_s is None:
            compile_s = time.perf_counter() - t0
        losses.append(loss)
        if math.isfinite(loss) and not bool(np.any(np.asarray(aux["failed"]))) \
                and loss < best_loss:
            best_loss, best_it, best_x = loss, it, x.copy()
        if it % max(1, eval_every) == 0 or it == steps:
            snaps[it] = x.copy()
        if it == steps:
            break  # the last iterate is scored, not stepped
        fin = np.isfinite(g)
        if not fin.all():
            nonfinite.append(it)
            g = np.where(fin, g, 0.0)
        n = float(np.linalg.norm(g))
        norms.append(n)
        if n > clip_norm:
            g = g * (clip_norm / n)
        upd, ostate = opt.update(g, ostate, x)
        x = x + np.asarray(upd, float) * mask
    if best_it > 0:
        snaps[best_it] = best_x
    # the true E: the input first, then the snapshots, in one batch
    v0, scale = f.v0, f.scale
    its = sorted(i for i in snaps if i > 0)
    vlist = [v0] + [v0 + scale * snaps[i] for i in its]
    plist = [candidate.params] + [codec.apply(candidate.params, v) for v in vlist[1:]]
    es, terms = _true_energy(problem, structure, codec, plist, vlist, n_frames, batch)
    j = int(np.argmin(es))
    accepted = bool(j > 0 and es[j] < es[0])
    rlog = None
    if accepted:
        out = dataclasses.replace(candidate, params=plist[j], energy=float(es[j]),
                                  terms=terms[j], robust=None)
        if robust and problem.settings.robust > 0:
            from physcap_jax.inference.capture import robust_choice

            cin = dataclasses.replace(candidate, energy=float(es[0]), terms=terms[0])
            win, rlog = robust_choice(problem, [out, cin], n_frames, batch, seed + 1)
            accepted = win.params is out.params
            out = win if accepted else candidate
    else:
        out = candidate
    log = {"energy_before": float(es[0]), "energy_after": float(es[j] if accepted else es[0]),
           "accepted": accepted, "iterations": int(steps),
           "terms_before": terms[0], "terms_after": terms[j] if accepted else terms[0],
           "seconds": time.perf_counter() - t_start, "compile_s": compile_s,
           "grad_norms": norms, "losses": losses, "nonfinite": nonfinite,
           "evaluated": [[-1, float(es[0])]] + [[i, float(e)] for i, e in zip(its, es[1:])],
           "best_iteration": int(its[j - 1]) if accepted else None,
           "lowest_loss_iteration": int(best_it), "states": list(codec.states),
           "window": window, "smooth": int(smooth), "lr": float(lr),
           "robust": rlog}
    return out, log
