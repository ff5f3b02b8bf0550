"""The physics-based motion model of the tracker (thesis 4.2.2, Algorithm 1 lines 2-11).

A particle is the model state [q, qdot, v] (4.2.1), held as the simulator's body states
(`sim.model.State`, so contacts and warm-start impulses carry over between frames) plus
the policy flag v (1 active, 0 passive), the impact indicator e of its last frame, its
supported parts and whether it passed the early rejection (`inference.checks`).

One frame for all particles at once:

1. desired pose (line 4, active policy): k-NN kernel regression over the exemplar
   database, q_d = pi^A([q, qdot]) (eqs. 4.4-4.5, `mocap.exemplars.predict`);
2. noise on the desired pose (line 5): q_d += eta_d, eta_d ~ N(0, Sigma_d);
3. simulation (line 9): `steps` simulator steps of `sim.step.rollout_batch` under the
   two-pass tracking control of Algorithm 2 (`control.tracking`), passive (motors off)
   for particles with v = P;
4. noise on the simulated state (line 10, hybrid only): [q, qdot] += eta_s;
5. next policy (line 11): v' = A with probability p_active (0.9) without an impact and
   p_active_impact (0) after one; an impact is a contact whose approach speed exceeded
   `impact_speed` (1 m/s) in any step of the frame (`StepInfo.impact_speed`);
6. early rejection: penetrating or limit-breaking poses and non-finite simulations get
   log-likelihood -inf.

Noise (4.2.4): "plausible": Sigma_d = Sigma, Sigma_s = 0 (every particle's history is one
simulation; the output is the MAP history); "hybrid": Sigma_d = rho Sigma, Sigma_s =
(1 - rho) Sigma (covariances; rho = 0.5 by default), and the output is the expected pose.
Sigma is diagonal with standard deviations `sigma` (per DOF, per frame; root position in
m, angles in rad); the velocity part of eta_s has standard deviation
`velocity_noise * fps * sigma_s`.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp

from physcap_jax.control.tracking import (
    TrackingCommand,
    TrackingLayout,
    TrackingParams,
    pose_from_state,
    tracking_policy,
)
from physcap_jax.inference.checks import ValidityCheck, valid_poses
from physcap_jax.inference.settings import TrackSettings
from physcap_jax.mocap.exemplars import ExemplarDB, predict
from physcap_jax.sim.model import Model, State
from physcap_jax.sim.step import rollout_batch

__all__ = ["PhysicsModel", "PhysicsParticles", "exemplar_velocities", "initial_physics_particles",
           "physics_propagate", "physics_record", "simulate_frame", "states_from_poses"]


class PhysicsParticles(eqx.Module):
    """The particle set of the physics tracker (leading axis P everywhere).

    state: simulator states; q, qdot: (P, ndof) the pose and velocity they represent;
    active: (P,) float 1/0 policy flag for the next frame; impact: (P,) bool impact in the
    last frame; contact: (P, nchar) bool supported parts; valid: (P,) bool passed the early
    rejection.
    """

    state: State
    q: jax.Array
    qdot: jax.Array
    active: jax.Array
    impact: jax.Array
    contact: jax.Array
    valid: jax.Array


@dataclass(frozen=True, eq=False)
class PhysicsModel:
    """Static configuration of the physics motion model (module docstring).

    Attributes:
        model: the simulator world (ground, body) at dt = 1 / (fps * steps).
        layout: tracking-control tables; check: the early-rejection tables.
        db: exemplar database of the active policy.
        params: tracking-control gains (traced pytree, shared by all particles).
        sigma: (ndof,) per-frame noise standard deviations (Sigma's diagonal).
        steps: simulator steps per frame; fps: frame rate.
        hybrid: hybrid noise (else physically plausible); rho: the split.
        velocity_noise: factor of the velocity part of eta_s.
        p_active, p_active_impact: p(v' = A | e = 0), p(v' = A | e = 1).
        impact_speed: impact threshold (m/s).
        k: neighbours of the kernel regression.
        knn_mode: the kernel regression's target (`mocap.exemplars.predict`): "next"
            (eq. 4.4, the neighbours' next poses), "delta" or "accel" (extensions: their
            pose changes, or their departures from constant velocity, added to the
            particle's own pose).
    """

    model: Model
    layout: TrackingLayout
    check: ValidityCheck
    db: ExemplarDB
    params: TrackingParams
    sigma: jax.Array
    steps: int
    fps: float
    # defaults: `TrackSettings`' (one home for each default)
    hybrid: bool = TrackSettings.noise == "hybrid"
    rho: float = TrackSettings.rho
    velocity_noise: float = TrackSettings.velocity_noise
    p_active: float = TrackSettings.p_active
    p_active_impact: float = TrackSettings.p_active_impact
    impact_speed: float = TrackSettings.impact_speed
    k: int = TrackSettings.k
    knn_mode: str = TrackSettings.knn_mode


def states_from_poses(pm: PhysicsModel, q, qdot, like: State | None = None) -> State:
    """Simulator states (P, ...) of poses q, qdot (P, ndof) (forward kinematics); time
    and warm-start impulses from `like` (zeros without it)."""
    kin = pm.layout.kin
    xpos, xquat = jax.vmap(kin.forward)(q)
    lin, ang = jax.vmap(kin.forward_velocity)(q, qdot)
    P = q.shape[0]
    if like is None:
        time = jnp.zeros((P,), q.dtype)
        lam = jnp.zeros((P, pm.model.topo.nrows), q.dtype)
    else:
        time, lam = like.time, like.lam
    return State(xpos, xquat, lin, ang, time, lam)


def exemplar_velocities(db: ExemplarDB, key, q0, n: int, fps: float, k: int = 32):
    """n initial velocities (n, ndof) for the pose q0 (ndof,), which carries none: the
    velocities of the training exemplars nearest to q0 (eq. 4.5 distance with zero query
    velocity), one drawn per particle with the kernel weights, from their successors'
    displacements times fps, turned into q0's heading (root linear velocity, yaw rate
    about z, joint angle rates)."""
    from physcap_jax.mocap.exemplars import query

    idx, _, wgt = query(db, q0[None], jnp.zeros_like(q0)[None], k)
    pick = jax.random.categorical(key, jnp.log(wgt[0]), shape=(n,))
    ex = idx[0][pick]
    out, cur = db.out[ex], db.cur[ex]
    c, s = jnp.cos(q0[3]), jnp.sin(q0[3])
    d = out[:, 0:3]
    lin = jnp.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
    yaw = jnp.stack([jnp.zeros(n), jnp.zeros(n), out[:, 3]], -1)
    joints = jnp.arctan2(jnp.sin(out[:, 4:] - cur), jnp.cos(out[:, 4:] - cur))[:, 2:]
    return fps * jnp.concatenate([lin, yaw, joints], -1).astype(q0.dtype)


def initial_physics_particles(pm: PhysicsModel, key, q0, n: int, qdot_std,
                              spread: float = 1.0) -> PhysicsParticles:
    """n particles around the initial pose q0 (ndof,): q ~ N(q0, (spread sigma)^2);
    velocities from the exemplars nearest to q0 (:func:`exemplar_velocities`) plus
    N(0, (qdot_std / 4)^2) (the coupled likelihood of the first frames picks among them),
    policies active with probability p_active."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    nd = q0.shape[0]
    q = q0[None] + spread * pm.sigma[None] * jax.random.normal(k1, (n, nd), q0.dtype)
    qdot = exemplar_velocities(pm.db, k4, q0, n, pm.fps) + 0.25 * jnp.asarray(
        qdot_std, q0.dtype)[None] * jax.random.normal(k2, (n, nd), q0.dtype)
    state = states_from_poses(pm, q, qdot)
    active = (jax.random.uniform(k3, (n,)) < pm.p_active).astype(q0.dtype)
    valid = valid_poses(pm.check, q)
    nchar = pm.layout.nchar
    return PhysicsParticles(state, q, qdot, active, jnp.zeros((n,), bool),
                            jnp.zeros((n, nchar), bool), valid)


def physics_propagate(pm: PhysicsModel, key, parts: PhysicsParticles, t) -> PhysicsParticles:
    """Lines 2-11 of Algorithm 1 for all particles (module docstring); pure, jit it."""
    del t
    k_d, k_s, k_v, k_pol = jax.random.split(key, 4)
    P, nd = parts.q.shape
    dtype = parts.q.dtype
    sd = pm.sigma.astype(dtype)
    sd_d = sd * (jnp.sqrt(pm.rho) if pm.hybrid else 1.0)
    # line 4: desired pose from the kernel regression (eq. 4.4); line 5: its noise
    q_pred = predict(pm.db, parts.q, parts.qdot, pm.k, mode=pm.knn_mode, fps=pm.fps)
    q_d = q_pred + sd_d[None] * jax.random.normal(k_d, (P, nd), dtype)
    # line 9: simulate one frame under Algorithm 2
    final, infos, last = simulate_frame(pm, parts.state, q_d, parts.active)
    impact = jnp.max(infos.impact_speed, 0) > pm.impact_speed
    nonfinite = jnp.any(infos.nonfinite, 0)
    q1, qd1 = jax.vmap(lambda s: pose_from_state(pm.layout, s))(final)
    state = final
    if pm.hybrid:  # line 10: noise on the simulated state
        sd_s = sd * jnp.sqrt(1.0 - pm.rho)
        q1 = q1 + sd_s[None] * jax.random.normal(k_s, (P, nd), dtype)
        qd1 = qd1 + (pm.velocity_noise * pm.fps) * sd_s[None] * jax.random.normal(
            k_v, (P, nd), dtype)
        state = states_from_poses(pm, q1, qd1, final)
    # line 11: next policy from the impact indicator
    p_a = jnp.where(impact, pm.p_active_impact, pm.p_active)
    active = (jax.random.uniform(k_pol, (P,)) < p_a).astype(dtype)
    valid = valid_poses(pm.check, q1) & ~nonfinite
    contact = last.supported[:, :pm.layout.nchar]
    return PhysicsParticles(state, q1, qd1, active, impact, contact, valid)


def simulate_frame(pm: PhysicsModel, state: State, q_d, active):
    """One frame (`pm.steps` simulator steps) of all worlds under the tracking control of
    Algorithm 2 towards the desired poses q_d (P, ndof), motors on where active (P,) is 1:
    (final states, per-step `StepInfo` (steps, P, ...), the last step's info)."""
    P = q_d.shape[0]
    params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (P,) + x.shape), pm.params)
    cmd = TrackingCommand(q_d, active, params)
    final, infos, _, last = rollout_batch(pm.model, state, None, pm.steps,
                                          policy=tracking_policy(pm.layout), params=cmd,
                                          collect=True, chunk=_chunk(P), devices=None)
    return final, infos, last


def _chunk(P: int, size: int = 16):
    """Batch-last chunks of 16 worlds (their working set stays in cache, as in
    docs/performance.md), or the whole batch when it does not divide."""
    return size if P > size and P % size == 0 else None


def physics_record(parts: PhysicsParticles) -> dict:
    """What the filter keeps of every particle per frame."""
    return {"q": parts.q, "qdot": parts.qdot, "active": parts.active > 0.5,
            "contact": parts.contact, "valid": parts.valid, "impact": parts.impact}
