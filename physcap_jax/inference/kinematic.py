"""The kinematic baselines of thesis 4.3.1: particle filter (PF) and annealed particle
filter (APF, Deutscher et al. 2000) with three temporal priors on the pose q:

- smooth (eq. 4.2): q_t ~ N(q_{t-1}, Sigma);
- constant velocity (eq. 4.3): q_t ~ N(q_{t-1} + gamma_{t-1}, Sigma), gamma_{t-1} =
  q_{t-1} - q_{t-2};
- kinematic mocap (eq. 4.16): q_t ~ N(pi^A([q_{t-1}, qdot_{t-1}]), Sigma), the same
  kernel regression as the physics tracker's active policy, with qdot_{t-1} the finite
  difference of the last two poses (root angular velocity from R_{t-1} R_{t-2}^T).

The same likelihood (eq. 4.15, with the state's own velocity q_{t-1} - q_{t-2} for the
constant-velocity prediction), the same particle counts and the same early rejection of
penetrating and limit-breaking poses (`inference.checks`) as the physics tracker.

APF with L layers (thesis: 5): after the prior step every layer m = 1..L-1 weights the
particles with p(y | x)^beta_m, resamples and diffuses them with the prior's noise scaled
by `shrink`^m (0.5); beta_m is chosen so that the weights keep a survival rate (ESS / P)
of `survival` (0.5, Deutscher's alpha), capped at 1; the last layer's weights are the full
likelihood. Ancestors compose over the layers, so a particle's lineage runs through whole
frames as in the PF.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp

from physcap_jax.body.kinematics import ROOT_ORDER
from physcap_jax.inference.checks import ValidityCheck, valid_poses
from physcap_jax.inference.pf import take
from physcap_jax.inference.resampling import ess, resample
from physcap_jax.inference.settings import PRIORS, TrackSettings
from physcap_jax.math.rotations import euler_to_mat, mat_to_quat, quat_to_rotvec
from physcap_jax.mocap.exemplars import ExemplarDB, predict

__all__ = ["PRIORS", "KinematicModel", "KinematicParticles", "anneal_beta",
           "initial_kinematic_particles", "kinematic_propagate", "kinematic_record",
           "pose_delta", "pose_velocity_world", "apf_frame"]



class KinematicParticles(eqx.Module):
    """q: (P, ndof) pose at frame t; qprev: (P, ndof) at t-1; valid: (P,) bool."""

    q: jax.Array
    qprev: jax.Array
    valid: jax.Array


@dataclass(frozen=True, eq=False)
class KinematicModel:
    """prior: "smooth" | "constvel" | "mocap"; sigma: (ndof,) noise std per frame; check:
    the early rejection; db: exemplars (mocap prior); fps; k: neighbours."""

    prior: str
    sigma: jax.Array
    check: ValidityCheck
    fps: float
    db: ExemplarDB | None = None
    k: int = TrackSettings.k  # defaults: `TrackSettings`'
    knn_mode: str = TrackSettings.knn_mode


def _wrap(a):
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def pose_delta(q, qprev):
    """q - qprev (..., ndof) with the angles (q[3:]) wrapped to (-pi, pi]."""
    d = q - qprev
    return jnp.concatenate([d[..., :3], _wrap(d[..., 3:])], -1)


def pose_velocity_world(q, qprev, fps):
    """qdot (ndof,) in the `body.kinematics` convention from two poses one frame apart:
    root linear velocity, root world angular velocity log(R R_prev^T) fps, joint rates."""
    r = euler_to_mat(q[3:6], ROOT_ORDER)
    rp = euler_to_mat(qprev[3:6], ROOT_ORDER)
    w = quat_to_rotvec(mat_to_quat(r @ rp.T)) * fps
    d = pose_delta(q, qprev) * fps
    return d.at[3:6].set(w)


def initial_kinematic_particles(km: KinematicModel, key, q0, n: int, spread: float = 1.0
                                ) -> KinematicParticles:
    """n particles q ~ N(q0, (spread sigma)^2) at rest (qprev = q)."""
    q = q0[None] + spread * km.sigma[None] * jax.random.normal(key, (n, q0.shape[0]), q0.dtype)
    return KinematicParticles(q, q, valid_poses(km.check, q))


def _mean(km: KinematicModel, parts: KinematicParticles):
    if km.prior == "smooth":
        return parts.q
    if km.prior == "constvel":
        return parts.q + pose_delta(parts.q, parts.qprev)
    if km.prior == "mocap":
        if km.db is None:
            raise ValueError("the mocap prior needs an exemplar database (prior data)")
        qd = jax.vmap(lambda a, b: pose_velocity_world(a, b, km.fps))(parts.q, parts.qprev)
        return predict(km.db, parts.q, qd, km.k, mode=km.knn_mode, fps=km.fps)
    raise ValueError(f"unknown prior {km.prior!r} (expected one of {', '.join(PRIORS)})")


def kinematic_propagate(km: KinematicModel, key, parts: KinematicParticles, t,
                        noise: float = 1.0) -> KinematicParticles:
    """One prior step for all particles (module docstring); pure, jit it."""
    del t
    mean = _mean(km, parts)
    q = mean + noise * km.sigma[None] * jax.random.normal(key, mean.shape, mean.dtype)
    return KinematicParticles(q, parts.q, valid_poses(km.check, q))


def _diffuse(km: KinematicModel, key, parts: KinematicParticles, noise):
    q = parts.q + noise * km.sigma[None] * jax.random.normal(key, parts.q.shape, parts.q.dtype)
    return KinematicParticles(q, parts.qprev, valid_poses(km.check, q))


def kinematic_record(parts: KinematicParticles, fps: float) -> dict:
    """What the filter keeps per particle and frame: q, qdot (finite difference), valid."""
    qd = jax.vmap(lambda a, b: pose_velocity_world(a, b, fps))(parts.q, parts.qprev)
    return {"q": parts.q, "qdot": qd, "valid": parts.valid}


def anneal_beta(ll, survival: float = 0.5, iters: int = 30):
    """The exponent beta in (0, 1] with ESS(beta ll) = survival P (bisection on log beta;
    1 if even the full likelihood keeps that many)."""
    P = ll.shape[0]
    target = survival * P

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        big = ess(jnp.exp(mid) * ll) < target
        return jnp.where(big, lo, mid), jnp.where(big, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iters, body, (jnp.asarray(-20.0, ll.dtype),
                                                 jnp.asarray(0.0, ll.dtype)))
    full_ok = ess(ll) >= target
    return jnp.where(full_ok, 1.0, jnp.exp(lo))


def apf_frame(km: KinematicModel, key, parts: KinematicParticles, logw, t, log_likelihood,
              layers: int = 5, shrink: float = 0.5, survival: float = 0.5,
              resampling: str = "systematic"):
    """One frame of the annealed particle filter (module docstring).

    Returns (particles, log-likelihoods (P,), composed ancestors (P,))."""
    k0, k1, k_layers = jax.random.split(key, 3)
    anc = resample(k0, logw, resampling)
    parts = kinematic_propagate(km, k1, take(parts, anc), t)
    ll = log_likelihood(parts, t)

    def layer(m, carry):  # one annealing layer (compiled once, looped layers - 1 times)
        parts, ll, anc = carry
        ka, kb = jax.random.split(jax.random.fold_in(k_layers, m))
        beta = anneal_beta(ll, survival)
        a = resample(ka, beta * ll, resampling)
        parts = _diffuse(km, kb, take(parts, a), jnp.asarray(shrink, ll.dtype) ** m)
        return parts, log_likelihood(parts, t), anc[a]

    if layers > 1:
        parts, ll, anc = jax.lax.fori_loop(1, layers, layer, (parts, ll, anc))
    return parts, ll, anc
