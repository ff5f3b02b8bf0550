"""Kinematic baselines (inference.kinematic): prior means by their definitions, the
finite-difference pose velocity against the kinematics' convention, the APF's tempering
exponent against its survival-rate definition."""

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.inference.kinematic import (
    KinematicModel,
    KinematicParticles,
    anneal_beta,
    kinematic_propagate,
    pose_delta,
    pose_velocity_world,
)
from physcap_jax.inference.resampling import ess
from physcap_jax.math.rotations import euler_to_mat_np


def test_pose_delta_wraps_angles():
    a = jnp.asarray([0.0, 0, 0, 3.1, 0, -3.1], jnp.float32)
    b = jnp.asarray([0.0, 0, 0, -3.1, 0, 3.1], jnp.float32)
    d = np.asarray(pose_delta(a, b))
    np.testing.assert_allclose(d[3:], [6.2 - 2 * np.pi, 0, 2 * np.pi - 6.2], atol=1e-5)


def test_pose_velocity_world_root_rotation():
    rng = np.random.default_rng(0)
    q0 = rng.normal(size=10) * 0.3
    w = np.array([0.4, -0.2, 0.7])  # rad/s world angular velocity
    fps = 30.0
    r0 = euler_to_mat_np(q0[3:6], "zyx")
    th = np.linalg.norm(w) / fps
    k = w / np.linalg.norm(w)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r1 = (np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx) @ r0
    from physcap_jax.math.rotations import mat_to_euler_np

    q1 = q0.copy()
    q1[3:6] = mat_to_euler_np(r1, "zyx")
    q1[:3] += np.array([0.1, 0.0, -0.05])
    q1[6:] += 0.01
    v = np.asarray(pose_velocity_world(jnp.asarray(q1, jnp.float32),
                                       jnp.asarray(q0, jnp.float32), fps))
    np.testing.assert_allclose(v[3:6], w, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(v[:3], [3.0, 0.0, -1.5], atol=1e-4)
    np.testing.assert_allclose(v[6:], 0.3, atol=1e-3)


def test_prior_means_without_noise():
    from physcap_jax.inference.checks import validity_check
    from physcap_jax.sim.setup import standing_world

    w = standing_world("vondrak18")
    check = validity_check(w.model, w.info.body, self_collision=False)
    q = np.asarray(w.q, np.float32)
    qprev = q.copy()
    qprev[0] -= 0.04
    qprev[10] -= 0.02
    parts = KinematicParticles(jnp.asarray(q[None]), jnp.asarray(qprev[None]),
                               jnp.ones((1,), bool))
    zero = jnp.zeros(len(q), jnp.float32)
    for prior, want in (("smooth", q), ("constvel", 2 * q - qprev)):
        km = KinematicModel(prior, zero, check, 30.0)
        new = kinematic_propagate(km, jax.random.PRNGKey(0), parts, 0)
        np.testing.assert_allclose(np.asarray(new.q[0]), want, atol=1e-6)
        np.testing.assert_allclose(np.asarray(new.qprev[0]), q, atol=0)


def test_anneal_beta_hits_the_survival_rate():
    rng = np.random.default_rng(1)
    ll = jnp.asarray(-rng.gamma(2.0, 10.0, size=500), jnp.float32)
    beta = float(anneal_beta(ll, 0.5))
    assert 0 < beta < 1
    assert float(ess(beta * ll)) == np.float32(250.0) or abs(float(ess(beta * ll)) - 250) < 2
    # a flat likelihood keeps every particle at beta = 1
    assert float(anneal_beta(jnp.zeros(100), 0.5)) == 1.0


def test_apf_layers_concentrate_on_the_peak():
    """With a Gaussian likelihood around a target pose, 5 annealing layers bring the
    particles closer to it than one layer (the plain PF step); ancestors index the
    previous frame's particles."""
    from physcap_jax.inference.checks import validity_check
    from physcap_jax.inference.kinematic import apf_frame
    from physcap_jax.sim.setup import standing_world

    w = standing_world("vondrak18")
    check = validity_check(w.model, w.info.body, self_collision=False)
    q0 = np.asarray(w.q, np.float32)
    target = q0.copy()
    target[6:] += 0.08
    sig = np.full(len(q0), 0.05, np.float32)
    sig[:6] = 0.0
    km = KinematicModel("smooth", jnp.asarray(sig), check, 30.0)
    P = 400
    parts = KinematicParticles(jnp.tile(q0, (P, 1)), jnp.tile(q0, (P, 1)),
                               jnp.ones(P, bool))

    def ll(p, t):
        return -0.5 * jnp.sum((p.q - target) ** 2, -1) / 0.03 ** 2

    dist = {1: 0.0, 5: 0.0}
    for seed in range(3):
        for layers in (1, 5):
            new, lik, anc = apf_frame(km, jax.random.PRNGKey(seed), parts, jnp.zeros(P), 0,
                                      ll, layers=layers)
            anc = np.asarray(anc)
            assert anc.shape == (P,) and anc.min() >= 0 and anc.max() < P
            w_ = np.exp(np.asarray(lik) - np.asarray(lik).max())
            mean = (w_[:, None] * np.asarray(new.q)).sum(0) / w_.sum()
            dist[layers] += np.linalg.norm(mean[6:] - target[6:]) / 3
    # 37 DOFs, 400 particles: the layers' gain is modest but systematic
    assert dist[5] < 0.95 * dist[1]
