"""Silhouette energies (thesis eqs. 4.11-4.15, 5.14-5.19) against naive loops and hand
computations; gradients on soft masks against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.vision import likelihood as L


def naive_view_energy(hyp, obs):
    """Pixel loop over one (H, W) view, straight from eqs. (4.11)-(4.14)."""
    C = A = B = 0.0
    H, W = obs.shape
    for y in range(H):
        for x in range(W):
            m, mh = float(obs[y, x]), float(hyp[y, x])
            C += m * mh
            A += m * (1 - mh)
            B += mh * (1 - m)
    ea = A / (A + C) if A + C > 0 else 0.0
    eb = B / (B + C) if B + C > 0 else 0.0
    return ea + eb


def test_hand_computed_counts_and_energy():
    obs = np.zeros((1, 3, 4), np.uint8)
    hyp = np.zeros((1, 3, 4), np.uint8)
    obs[0, 0:2, 0:2] = 1  # 4 observed pixels
    hyp[0, 1:3, 1:3] = 1  # 4 hypothesised, overlap = 1 pixel (1, 1)
    n = L.silhouette_counts(hyp, obs)
    assert (float(n.C[0]), float(n.A[0]), float(n.B[0])) == (1.0, 3.0, 3.0)
    e = float(L.frame_energy(hyp, obs))
    assert e == pytest.approx(3 / 4 + 3 / 4)
    # perfect fit, disjoint, and the degenerate definitions of the module docstring
    assert float(L.frame_energy(obs, obs)) == 0.0
    dis = np.zeros_like(hyp)
    dis[0, 2, 3] = 1
    assert float(L.frame_energy(dis, obs)) == pytest.approx(2.0)
    empty = np.zeros_like(obs)
    assert float(L.frame_energy(empty, obs)) == pytest.approx(1.0)  # A/(A+C) = 1, B = 0
    assert float(L.frame_energy(obs, empty)) == pytest.approx(1.0)  # B/(B+C) = 1
    assert float(L.frame_energy(empty, empty)) == 0.0
    assert float(L.log_likelihood(hyp, obs)) == pytest.approx(-1.5)


def test_matches_naive_loop_batched_over_particles_and_views():
    rng = np.random.default_rng(0)
    N, V, H, W = 5, 3, 7, 9
    hyp = rng.uniform(size=(N, V, H, W))  # soft
    obs = (rng.uniform(size=(V, H, W)) < 0.4).astype(np.uint8)  # hard
    got = np.asarray(L.frame_energy(jnp.asarray(hyp, jnp.float32), obs))
    ref = np.array([sum(naive_view_energy(hyp[n, v], obs[v]) for v in range(V))
                    for n in range(N)])
    assert got.shape == (N,)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    per_view = np.asarray(L.view_energy(hyp.astype(np.float32), obs))
    assert per_view.shape == (N, V)
    np.testing.assert_allclose(per_view[2, 1], naive_view_energy(hyp[2, 1], obs[1]),
                               rtol=1e-5)
    # hard masks (bool) give the same as their 0/1 float version
    hb = hyp > 0.5
    np.testing.assert_allclose(np.asarray(L.frame_energy(hb, obs)),
                               np.asarray(L.frame_energy(hb.astype(np.float32),
                                                         obs.astype(np.float32))))


def test_sequence_and_stability_energies():
    rng = np.random.default_rng(1)
    N, T, V, H, W = 3, 4, 2, 6, 5
    hyp = rng.uniform(size=(N, T, V, H, W)).astype(np.float32)
    obs = (rng.uniform(size=(T, V, H, W)) < 0.5).astype(np.uint8)
    got = np.asarray(L.sequence_energy(hyp, obs))
    ref = np.array([sum(naive_view_energy(hyp[n, t, v], obs[t, v])
                        for t in range(T) for v in range(V)) for n in range(N)])
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    # eq. (5.19): every simulated frame after T against the LAST observed mask M_T
    S = 3
    after = rng.uniform(size=(N, S, V, H, W)).astype(np.float32)
    got = np.asarray(L.stability_energy(after, obs[-1]))
    ref = np.array([sum(naive_view_energy(after[n, s, v], obs[-1, v])
                        for s in range(S) for v in range(V)) for n in range(N)])
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    # a simulation that stays in the last observed pose costs nothing
    still = np.broadcast_to(obs[-1], (S, V, H, W)).astype(np.float32)
    assert float(L.stability_energy(still, obs[-1])) == 0.0


def test_dynamic_likelihood_couples_two_frames():
    rng = np.random.default_rng(2)
    V, H, W = 2, 5, 6
    o0, o1 = ((rng.uniform(size=(2, V, H, W)) < 0.5)).astype(np.uint8)
    h0, h1 = rng.uniform(size=(2, 4, V, H, W)).astype(np.float32)
    got = np.asarray(L.dynamic_log_likelihood(h0, h1, o0, o1, weight_next=0.5))
    ref = np.array([-sum(naive_view_energy(h0[n, v], o0[v]) for v in range(V))
                    - 0.5 * sum(naive_view_energy(h1[n, v], o1[v]) for v in range(V))
                    for n in range(4)])
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    q = jnp.array([1.0, 2.0])
    np.testing.assert_allclose(np.asarray(L.constant_velocity_pose(q, jnp.array([3.0, -1.0]),
                                                                   0.5)), [2.5, 1.5])


def test_gradient_matches_finite_differences_float64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        V, H, W = 2, 6, 7
        obs = jnp.asarray((rng.uniform(size=(V, H, W)) < 0.5).astype(np.float64))
        hyp = jnp.asarray(rng.uniform(0.05, 0.95, size=(V, H, W)))
        f = jax.jit(lambda h: L.frame_energy(h, obs))
        g = np.asarray(jax.grad(f)(hyp))
        assert np.all(np.isfinite(g)) and np.max(np.abs(g)) > 1e-3
        eps = 1e-6
        idx = [(0, 0, 0), (1, 3, 4), (0, 5, 6), (1, 2, 1)]
        for i in idx:
            d = jnp.zeros_like(hyp).at[i].set(eps)
            fd = (float(f(hyp + d)) - float(f(hyp - d))) / (2 * eps)
            assert g[i] == pytest.approx(fd, rel=1e-6, abs=1e-9)
        # Direction check on the whole image: d/dh along a random direction.
        u = jnp.asarray(rng.normal(size=hyp.shape))
        fd = (float(f(hyp + eps * u)) - float(f(hyp - eps * u))) / (2 * eps)
        assert float(jnp.sum(jnp.asarray(g) * u)) == pytest.approx(fd, rel=1e-6)
        # Raising the hypothesis where the observation is on lowers the energy.
        on = np.asarray(obs) > 0.5
        assert np.all(g[on] < 0) and np.all(g[~on] > 0)


def test_gradient_finite_on_degenerate_views():
    obs = jnp.zeros((1, 4, 4))
    g = jax.grad(lambda h: L.frame_energy(h, obs))(jnp.zeros((1, 4, 4)))
    assert np.all(np.isfinite(np.asarray(g)))


def test_shape_errors():
    with pytest.raises(ValueError, match="image size"):
        L.frame_energy(np.zeros((1, 4, 5)), np.zeros((1, 4, 6)))
    with pytest.raises(ValueError, match="V, H, W"):
        L.frame_energy(np.zeros((4, 5)), np.zeros((4, 5)))


def test_nan_hypothesis_loses_and_vmap_jit_agree():
    rng = np.random.default_rng(4)
    obs = (rng.uniform(size=(2, 5, 6)) < 0.5).astype(np.float32)
    hyp = rng.uniform(size=(3, 2, 5, 6)).astype(np.float32)
    hyp[1, 0, 2, 3] = np.nan
    e = np.asarray(L.frame_energy(hyp, obs))
    assert np.isinf(e[1]) and e[1] > 0 and np.all(np.isfinite(e[[0, 2]]))
    assert float(L.log_likelihood(hyp, obs)[1]) == -np.inf
    # vmap over particles and jit give the batched result
    f = jax.jit(jax.vmap(lambda h: L.frame_energy(h, obs)))
    np.testing.assert_allclose(np.asarray(f(hyp[[0, 2]])), e[[0, 2]], rtol=1e-6)
