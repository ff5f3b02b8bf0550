"""The generic particle filter (inference.pf) against a Kalman filter on a linear-Gaussian
model, and its ancestor back-tracing against a naive filter that copies whole histories."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.inference.pf import (
    expected,
    filter_frame,
    lineage,
    map_index,
    map_trajectory,
    run_filter,
)
from physcap_jax.inference.resampling import systematic

A, Q, R, M0, P0 = 0.9, 0.3 ** 2, 0.5 ** 2, 0.5, 0.4 ** 2
T = 8


def _data(seed=0):
    rng = np.random.default_rng(seed)
    x = M0 + np.sqrt(P0) * rng.standard_normal()
    ys = []
    for _ in range(T):
        ys.append(x + np.sqrt(R) * rng.standard_normal())
        x = A * x + np.sqrt(Q) * rng.standard_normal()
    return np.array(ys)


def _kalman(ys):
    m, p = M0, P0
    means, vars_ = [], []
    for t, y in enumerate(ys):
        if t:
            m, p = A * m, A * A * p + Q
        k = p / (p + R)
        m, p = m + k * (y - m), (1 - k) * p
        means.append(m)
        vars_.append(p)
    return np.array(means), np.array(vars_)


def _model(ys):
    ys = jnp.asarray(ys, jnp.float32)

    def propagate(key, x, t):
        return {"x": A * x["x"] + jnp.sqrt(Q) * jax.random.normal(key, x["x"].shape)}

    def loglik(x, t):
        return -0.5 * (ys[t] - x["x"]) ** 2 / R

    return propagate, loglik


@pytest.mark.parametrize("method", ["systematic", "stratified"])
def test_matches_kalman_filter(method):
    ys = _data()
    km, kv = _kalman(ys)
    propagate, loglik = _model(ys)
    P = 20000
    upd = jax.jit(functools.partial(filter_frame, propagate=propagate, log_likelihood=loglik,
                                    resampling=method))
    x0 = {"x": M0 + np.sqrt(P0) * jax.random.normal(jax.random.PRNGKey(1), (P,))}
    res = run_filter(upd, jax.random.PRNGKey(2), x0, T, record=lambda x: x["x"],
                     first_loglik=loglik)
    mean = expected(res.records, res.loglik)
    second = expected(res.records ** 2, res.loglik)
    var = second - mean ** 2
    se = np.sqrt(kv / res.ess)
    assert np.all(np.abs(mean - km) < 5 * se + 1e-3), (mean, km, se)
    # variance: Monte-Carlo error of a sample variance ~ var sqrt(2 / n), plus the
    # degeneracy accumulated over frames
    assert np.all(np.abs(var - kv) < 0.08 * kv), (var, kv)
    assert np.all(res.ess > 0.3 * P)
    # a filter that forgets to weight (broken likelihood) is far off the Kalman mean
    upd0 = jax.jit(functools.partial(filter_frame, propagate=propagate,
                                     log_likelihood=lambda x, t: jnp.zeros_like(x["x"]),
                                     resampling=method))
    r0 = run_filter(upd0, jax.random.PRNGKey(2), x0, T, record=lambda x: x["x"])
    m0 = expected(r0.records, r0.loglik)
    assert np.max(np.abs(m0 - km)) > 10 * np.max(se)


def test_lineage_matches_copied_histories():
    """A naive filter that copies every particle's whole history at each resampling gives
    the same histories as back-tracing the stored ancestor indices."""
    ys = _data(3)
    propagate, loglik = _model(ys)
    P = 64
    x0 = {"x": jnp.linspace(-1.0, 1.0, P)}
    upd = jax.jit(functools.partial(filter_frame, propagate=propagate, log_likelihood=loglik))
    res = run_filter(upd, jax.random.PRNGKey(5), x0, T, record=lambda x: x["x"],
                     first_loglik=loglik)

    # naive loop with the same random numbers (filter_frame splits each frame key the same way)
    keys = jax.random.split(jax.random.PRNGKey(5), T - 1)
    hist = [[float(v)] for v in np.asarray(x0["x"])]
    cum = [float(v) for v in np.asarray(loglik(x0, 0))]
    x = np.asarray(x0["x"])
    ll = np.asarray(loglik(x0, 0))
    for i in range(1, T):
        k_res, k_prop = jax.random.split(keys[i - 1])
        anc = np.asarray(systematic(k_res, jnp.asarray(ll)))
        hist = [list(hist[a]) for a in anc]
        cum = [cum[a] for a in anc]
        x = np.asarray(propagate(k_prop, {"x": jnp.asarray(x[anc])}, i)["x"])
        ll = np.asarray(loglik({"x": jnp.asarray(x)}, i))
        for j in range(P):
            hist[j].append(float(x[j]))
            cum[j] += float(ll[j])
    hist = np.array(hist)  # (P, T)
    for j in (0, 17, P - 1):
        np.testing.assert_allclose(res.records[np.arange(T), lineage(res.ancestors, j)],
                                   hist[j], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(res.cumloglik[-1], cum, rtol=1e-4, atol=1e-4)
    best = int(np.argmax(cum))
    assert map_index(res) == best
    np.testing.assert_allclose(map_trajectory(res), hist[best], rtol=1e-6, atol=1e-6)


def test_rejected_particles_never_survive():
    """Particles with log-likelihood -inf (rejected states) have no offspring."""
    def propagate(key, x, t):
        return {"x": x["x"] + jax.random.normal(key, x["x"].shape)}

    def loglik(x, t):
        return jnp.where(x["x"] > 0, 0.0, -jnp.inf)

    upd = jax.jit(functools.partial(filter_frame, propagate=propagate, log_likelihood=loglik))
    x0 = {"x": jnp.linspace(-1, 1, 101)}
    res = run_filter(upd, jax.random.PRNGKey(0), x0, 4, record=lambda x: x["x"],
                     first_loglik=loglik)
    for t in range(1, 4):
        parents = res.records[t - 1][res.ancestors[t]]
        assert np.all(parents > 0)
    assert np.all(res.ess < 101)
