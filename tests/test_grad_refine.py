"""Gradient refinement of a captured controller (inference.grad_refine; beyond the
thesis): the jnp decode against `Codec.apply`, the loss gradient against central
differences (a body in the air: no contacts within the window), and `grad_refine` never
returning a controller of higher true E, lowering E of a controller whose targets were
perturbed away from the one that made the reference.

The fast simulation tests share one compiled gradient program (18 frames of 120 Hz,
vondrak18, a 2-state controller, the default warm starts detached): the truncation is
traced, the pose and the controller are arguments; they are marked slow (that program
compiles for about 80 s from a cold cache; `make test-all` runs them). The exact
derivative (`exact=True`) is a second program."""

import math

import numpy as np
import pytest

from physcap_jax.body.models import get_body_model
from physcap_jax.control.params import default_params, make_structure
from physcap_jax.inference import grad_refine as gr
from physcap_jax.inference.capture import (
    Candidate,
    CaptureSettings,
    Codec,
    Problem,
    host_params,
    stack_params,
)

BODY = get_body_model("vondrak18")
N_OBS = 12  # observed frames; CaptureSettings(tail_s=0.05): 6 stability frames at 120 Hz


def _structure(m=2):
    return make_structure(BODY, ("time",) * m, stance="auto")


def _params(st, q0=None, **kw):
    if q0 is None:
        q0 = np.zeros(BODY.ndof)
        q0[2] = 1.0
    kw = {"alpha": 0.1, "softness": 1e-4, "duration": 0.25, **kw}
    return host_params(default_params(st, q0, **kw))


def _inside(codec, rng):
    """Random values (size,) inside the priors' ranges (eqs. 5.20-5.26)."""
    from physcap_jax.inference.capture import (
        ALPHA_RANGE,
        BALANCE_RANGE,
        DURATION_RANGE,
        SOFTNESS_RANGE,
    )

    nt, g = codec.ntarget, codec.ngroups
    parts = []
    for _ in codec.states:
        parts += [rng.normal(0, 0.3, nt), rng.normal(0, 0.2, 3), rng.uniform(*ALPHA_RANGE, g),
                  rng.uniform(*np.log10(SOFTNESS_RANGE), g),
                  [rng.uniform(*r) for r in BALANCE_RANGE], [rng.uniform(*DURATION_RANGE)]]
    if codec.initial:
        parts += [rng.normal(0, 0.3, codec.ndof), rng.normal(0, 0.5, codec.ndof)]
    return np.concatenate([np.asarray(x, float) for x in parts])


def test_jnp_decode_equals_codec_apply():
    """`decode` (jnp, differentiable) is `Codec.apply` (numpy): inside the valid ranges,
    outside them (clipped and unclipped), with q0 / qdot0, and a state at the end of the
    chain keeps its duration."""
    import jax
    import jax.numpy as jnp

    st = _structure(3)
    p = _params(st)
    p["duration"][2] = 1e4  # the end of the chain
    lay = st.layout
    base = jax.tree_util.tree_map(lambda a: a[0], stack_params([p]))
    rng = np.random.default_rng(0)
    for states, initial in (((0, 1, 2), False), ((1, 2), False), ((0,), True)):
        codec = Codec(states, initial, st.ntarget, lay.ngroups, lay.ndof,
                      (0.1,) * st.ntarget)
        v0 = codec.values(p)
        # inside the valid ranges, then well outside them
        for v in (_inside(codec, rng), v0 + 3.0 * codec.scale() * rng.standard_normal(codec.size)):
            for clip in (True, False):
                want = codec.apply(p, v, clip=clip)
                got = gr.decode(codec, base, jnp.asarray(v, jnp.float32), clip=clip)
                for name, w in want.items():
                    g = np.asarray(getattr(got, name), float)
                    np.testing.assert_allclose(g, w, rtol=2e-6, atol=2e-6,
                                               err_msg=f"{states} {name} clip={clip}")
                assert float(np.asarray(got.duration)[2]) == 1e4
        # the jnp prior is capture.prior_penalty
        from physcap_jax.inference.capture import prior_penalty

        v = v0 + 3.0 * codec.scale() * rng.standard_normal(codec.size)
        box = (np.full(st.ntarget, -0.2), np.full(st.ntarget, 0.2))
        for b in (None, box):
            want = prior_penalty(codec, v, b)
            jb = None if b is None else tuple(jnp.asarray(x, jnp.float32) for x in b)
            got = float(gr.prior_penalty_jnp(codec, jnp.asarray(v, jnp.float32), jb))
            assert want > 0 and got == pytest.approx(want, rel=1e-5)


@pytest.fixture(scope="module")
def drop_world():
    """vondrak18 dropped from 3 cm in a capture world, a 2-state controller whose first
    state ends (6 frames) before the feet land (about 9 frames): no FSM state completes
    with contact changes, so E_contact stays 0; the reference markers are the controller's
    own simulated motion (from the compiled loss, which the other tests reuse). Returns
    (problem, structure, params)."""
    from physcap_jax.app.controller import WorldSpec, controller_file, controller_world
    from physcap_jax.control.presets import stance_pose

    st = _structure(2)
    q0 = np.asarray(stance_pose(BODY), float)
    q0[2] += 0.03
    params = default_params(st, q0, alpha=0.1, softness=1e-4, duration=0.05,
                            balance=(0.1, 0.05, 0.3))
    model, info = controller_world(controller_file(st, params, WorldSpec()))
    hp = host_params(params)
    s = CaptureSettings(tail_s=0.05, chunk=10)
    nchar = st.layout.nchar
    problem = Problem(model, info, np.zeros((N_OBS, 3 * nchar, 3)), 1, 120.0, s, None,
                      (0.1,) * st.ntarget)
    assert problem.n_tail == 6
    codec = gr.refine_codec(problem, Candidate(st, hp, math.inf, {}, 2))
    f = gr.refine_loss(problem, st, codec, hp, N_OBS, window=None)
    (_, aux), g = f(np.zeros(codec.size))
    problem.ref = np.asarray(aux["markers"])[:N_OBS, 0]
    return problem, st, hp


def _air_directions(drop_world, exact):
    """(name, g . d, central difference) in three unit directions of the scaled vector
    (the targets; the root targets; every continuous entry) for the body 0.5 m up in the
    air (no contact within the 18 frames), targets perturbed, no truncation."""
    from physcap_jax.control.presets import stance_pose

    problem, st, hp = drop_world
    q = np.asarray(stance_pose(BODY), float)
    q[2] += 0.5
    rng = np.random.default_rng(0)
    p = dict(hp, q0=q)
    p["target"] = p["target"] + 0.03 * rng.standard_normal(p["target"].shape)
    ref0 = problem.ref
    problem.ref = ref0 + rng.normal(0, 0.01, ref0.shape) + np.array([0.0, 0.0, 0.5])
    try:
        codec = gr.refine_codec(problem, Candidate(st, p, math.inf, {}, 2))
        f = gr.refine_loss(problem, st, codec, p, N_OBS, window=None, exact=exact)
        (loss, aux), g = f(np.zeros(codec.size))
        assert not bool(np.asarray(aux["failed"])[0])
        mask = gr.continuous_mask(codec)
        g = np.asarray(g, float) * mask
        assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
        nt = codec.ntarget

        def entries(a, b):
            x = np.zeros(codec.block)
            x[a:b] = 1.0
            return np.tile(x, len(codec.states))

        out = []
        for name, m in (("targets", entries(0, nt)), ("root", entries(nt, nt + 3)),
                        ("all", mask)):
            d = rng.standard_normal(codec.size) * m
            d /= np.linalg.norm(d)
            eps = 1e-2
            fd = (float(f(eps * d)[0][0]) - float(f(-eps * d)[0][0])) / (2 * eps)
            out.append((name, float(g @ d), fd))
        return out
    finally:
        problem.ref = ref0


@pytest.mark.slow  # the gradient program: about 80 s cold
def test_loss_gradient_matches_central_differences(drop_world):
    """The gradient of the loss (default: the solver's warm starts detached from AD, as
    the simulator does) in the air against central differences (step 1e-2 in scaled
    units): finite, right signs, within 20 % + 1e-3. Measured: 8-11 % low at |fd|
    0.08-0.34, the bias of the detached warm starts (docs/design.md, "Gradients through
    rollouts"; the exact derivative matches to 0.3 %, the slow test below). Directions of
    alpha, softness or balance alone move this loss by about 1e-3 per unit, where the
    float32 differences at steps 1e-2 and 3e-3 disagree by 10-80 %: not compared."""
    for name, gd, fd in _air_directions(drop_world, exact=False):
        assert abs(fd) > 0.02, (name, fd)  # a direction that moves the loss
        assert np.sign(gd) == np.sign(fd), (name, gd, fd)
        assert abs(gd - fd) <= 0.2 * abs(fd) + 1e-3, (name, gd, fd)


@pytest.mark.slow  # a second gradient program (exact): about 40 s warm, 90 s cold
def test_exact_loss_gradient_matches_central_differences(drop_world):
    """With the exact derivative (`exact=True`: AD through the warm starts) the same
    directional derivatives equal the differences to 3 % + 1e-3, the tolerance of the
    float32 simulation: measured 0.1-0.3 %, while the differences at steps 1e-2 and 3e-3
    differ by 0.2-1.3 %."""
    for name, gd, fd in _air_directions(drop_world, exact=True):
        assert abs(fd) > 0.02, (name, fd)
        assert abs(gd - fd) <= 0.03 * abs(fd) + 1e-3, (name, gd, fd)


@pytest.mark.slow  # the gradient program: about 80 s cold
def test_grad_refine_lowers_energy_of_perturbed_targets(drop_world):
    """Targets 0.05 rad (per DOF, N(0, 0.05^2)) away from the controller that made the
    reference: 15 Adam steps (truncated windows of 10 frames) lower the true E several
    times over (measured: 0.40 -> 0.05 in 15 steps, 0.023 in 30; the good controller's E
    is 0.018, mostly E_torque), the capture's perturbation check prefers the result, and
    only the continuous entries change."""
    problem, st, hp = drop_world
    rng = np.random.default_rng(0)
    bad = {k: np.array(v) for k, v in hp.items()}
    bad["target"] = bad["target"] + 0.05 * rng.standard_normal(bad["target"].shape)
    cand = Candidate(st, bad, math.inf, {}, 2)
    res, log = gr.grad_refine(problem, cand, N_OBS, steps=15, lr=0.1, window=10, batch=4,
                              eval_every=5, robust=True)
    assert log["accepted"] and res is not cand
    assert log["energy_after"] < 0.5 * log["energy_before"], log["evaluated"]
    assert res.energy == log["energy_after"] and not res.terms["failed"]
    # the capture's perturbation check (8 worlds, qdot0 + N(0, 1e-3^2)) prefers it too
    assert res.robust is not None and len(log["robust"]) == 2
    assert log["robust"][0]["perturbed_mean"] < log["robust"][1]["perturbed_mean"]
    assert len(log["grad_norms"]) == 15 and len(log["losses"]) == 16
    assert all(np.isfinite(log["grad_norms"])) and log["nonfinite"] == []
    for k in ("duration", "q0", "qdot0", "gamma"):
        np.testing.assert_array_equal(res.params[k], bad[k])
    assert np.abs(res.params["target"] - bad["target"]).max() > 1e-3
    # what the log reports is what evaluate gives for the returned controller
    from physcap_jax.inference.capture import evaluate

    e = evaluate(problem, st, [res.params], N_OBS, 4)["energy"][0]
    assert e == pytest.approx(log["energy_after"], rel=1e-4)


@pytest.mark.slow  # the gradient program: about 80 s cold
def test_grad_refine_never_returns_a_higher_energy(drop_world):
    """A step size far too large makes every iterate worse: the input comes back, not
    accepted, with E before = E after."""
    problem, st, hp = drop_world
    cand = Candidate(st, hp, math.inf, {}, 2)
    res, log = gr.grad_refine(problem, cand, N_OBS, steps=3, lr=5.0, batch=4, eval_every=1)
    assert not log["accepted"] and res is cand
    assert log["energy_after"] == log["energy_before"]
    assert all(e > log["energy_before"] for i, e in log["evaluated"] if i >= 0), \
        log["evaluated"]
