"""Resampling (inference.resampling) against its definition: unbiased counts, the
systematic floor/ceil property, ESS, rejected particles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.inference.resampling import ess, multinomial, resample, stratified, systematic

W = np.array([0.05, 0.3, 0.0, 0.15, 0.25, 0.05, 0.2, 0.0])


def _counts(fn, logw, n_draws, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), n_draws)
    idx = jax.jit(jax.vmap(fn, in_axes=(0, None)))(keys, logw)
    P = logw.shape[0]
    return np.stack([np.bincount(np.asarray(i), minlength=P) for i in idx])


@pytest.mark.parametrize("fn", [systematic, stratified, multinomial])
def test_counts_are_unbiased(fn):
    logw = jnp.log(jnp.asarray(W, jnp.float32))
    c = _counts(fn, logw, 4000)
    P = len(W)
    mean = c.mean(0)
    # Monte-Carlo error of the mean count: at most sqrt(P w (1 - w) / n) per particle
    se = np.sqrt(P * W * (1 - W) / c.shape[0]) + 1e-9
    assert np.all(np.abs(mean - P * W) < 5 * se + 1e-6), (mean, P * W)
    assert np.all(c[:, W == 0] == 0)  # zero weight: never drawn
    assert np.all(c.sum(1) == P)


def test_systematic_counts_are_floor_or_ceil():
    rng = np.random.default_rng(1)
    w = rng.dirichlet(np.ones(50))
    c = _counts(systematic, jnp.log(jnp.asarray(w, jnp.float32)), 200)
    lo, hi = np.floor(50 * w) - 1e-4, np.ceil(50 * w) + 1e-4
    # float32 cumulative sums may move a boundary by a rounding step
    assert np.all((c >= np.floor(lo)) & (c <= np.ceil(hi)))
    # multinomial does not have the property (a broken systematic would look like it)
    cm = _counts(multinomial, jnp.log(jnp.asarray(w, jnp.float32)), 200)
    assert np.any((cm < np.floor(lo)) | (cm > np.ceil(hi)))


def test_indices_sorted_and_unnormalised_weights():
    with np.errstate(divide="ignore"):
        logw = jnp.asarray(np.log(W) + 123.0, jnp.float32)  # shift: same distribution
    idx = np.asarray(systematic(jax.random.PRNGKey(3), logw))
    assert np.all(np.diff(idx) >= 0)
    idx0 = np.asarray(systematic(jax.random.PRNGKey(3), logw - 123.0))
    np.testing.assert_array_equal(idx, idx0)


def test_ess():
    P = 10
    assert float(ess(jnp.zeros(P))) == pytest.approx(P, rel=1e-5)
    one = jnp.full(P, -jnp.inf).at[3].set(0.0)
    assert float(ess(one)) == pytest.approx(1.0)
    w = np.random.default_rng(0).random(P)
    ref = w.sum() ** 2 / (w ** 2).sum()
    assert float(ess(jnp.log(jnp.asarray(w, jnp.float32)))) == pytest.approx(ref, rel=1e-5)
    # every particle rejected: ESS 0, resampling falls back to uniform
    dead = jnp.full(P, -jnp.inf)
    assert float(ess(dead)) == 0.0
    idx = np.asarray(systematic(jax.random.PRNGKey(0), dead))
    np.testing.assert_array_equal(idx, np.arange(P))


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown method"):
        resample(jax.random.PRNGKey(0), jnp.zeros(4), "residual")
