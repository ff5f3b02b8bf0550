"""Resampling of weighted particle sets and their effective sample size (thesis 4.1.3,
Algorithm 1 line 1).

Weights are passed as unnormalised log-weights ``logw`` (P,); a particle with
``logw = -inf`` (rejected: penetrating, past a joint limit, non-finite) is never drawn
unless every particle is rejected, in which case the weights fall back to uniform (the
filter then reports ESS = 0 for the frame, see :func:`ess`).

- :func:`systematic`: one uniform u ~ U[0, 1/P), positions u + i/P (Kitagawa 1996);
  the count of particle i is floor(P w_i) or ceil(P w_i), its expectation P w_i.
- :func:`stratified`: one uniform per stratum [i/P, (i+1)/P); unbiased, lower variance
  than multinomial.
- :func:`multinomial`: P independent draws (the reference the others improve on).

All return ancestor indices (P,) int32 in increasing order, so a particle's offspring
stay next to each other.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["RESAMPLERS", "ess", "log_normalize", "multinomial", "normalized_weights",
           "resample", "stratified", "systematic"]


@jax.jit
def log_normalize(logw):
    """Log-weights (P,) shifted so that logsumexp = 0; all -inf -> uniform."""
    logw = jnp.asarray(logw)
    ok = jnp.any(jnp.isfinite(logw))
    safe = jnp.where(ok, logw, jnp.zeros_like(logw))
    return safe - jax.scipy.special.logsumexp(safe)


@jax.jit
def normalized_weights(logw):
    """Weights w_i = exp(logw_i) / sum_j exp(logw_j) (P,), uniform if all are -inf."""
    return jnp.exp(log_normalize(logw))


@jax.jit
def ess(logw):
    """Effective sample size 1 / sum_i w_i^2 of normalised weights, in [1, P]; 0 when
    every particle is rejected (all log-weights -inf)."""
    logw = jnp.asarray(logw)
    w = normalized_weights(logw)
    return jnp.where(jnp.any(jnp.isfinite(logw)), 1.0 / jnp.sum(w * w), 0.0)


def _search(logw, u):
    """Ancestor index of each sorted position u (P,) in [0, 1) under the weights."""
    cdf = jnp.cumsum(normalized_weights(logw))
    idx = jnp.searchsorted(cdf, u * cdf[-1], side="right")
    return jnp.minimum(idx, logw.shape[0] - 1).astype(jnp.int32)


def systematic(key, logw):
    """Systematic resampling: positions (u + i) / P, i = 0..P-1, one u ~ U[0, 1).

    Args:
        key: PRNG key.
        logw: (P,) unnormalised log-weights.

    Returns:
        (P,) int32 ancestor indices (non-decreasing).
    """
    p = logw.shape[0]
    u = (jax.random.uniform(key, (), logw.dtype) + jnp.arange(p, dtype=logw.dtype)) / p
    return _search(logw, u)


def stratified(key, logw):
    """Stratified resampling: positions (u_i + i) / P with independent u_i ~ U[0, 1)."""
    p = logw.shape[0]
    u = (jax.random.uniform(key, (p,), logw.dtype) + jnp.arange(p, dtype=logw.dtype)) / p
    return _search(logw, u)


def multinomial(key, logw):
    """Multinomial resampling: P independent draws, returned sorted."""
    p = logw.shape[0]
    u = jnp.sort(jax.random.uniform(key, (p,), logw.dtype))
    return _search(logw, u)


RESAMPLERS = {"systematic": systematic, "stratified": stratified, "multinomial": multinomial}


def resample(key, logw, method: str = "systematic"):
    """Ancestor indices (P,) by `method` ("systematic", "stratified", "multinomial")."""
    if method not in RESAMPLERS:
        raise ValueError(f"resampling: unknown method {method!r} (expected one of "
                         f"{', '.join(RESAMPLERS)})")
    return RESAMPLERS[method](key, logw)
