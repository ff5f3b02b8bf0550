"""A generic vectorised particle filter (thesis 4.1.3, Algorithm 1).

All particles of a frame are one batch: a model supplies one function that moves the
whole particle set from frame t-1 to frame t (resample, propagate, weight) and the filter
calls it once per frame. The particle state is any pytree whose leaves have a leading
axis P; its memory does not grow with the sequence. The history of every particle is kept
compactly, as the thesis' "full history of the previous hypotheses" (4.1.3) without
copying histories at each resampling:

- ``ancestors[t, i]``: the index, at frame t-1, of the particle that particle i of frame
  t was propagated from (row 0 is the identity);
- ``records[t, i]``: what the model chooses to keep of particle i at frame t (the pose
  q and velocity, the policy flag, contacts), stored on the host.

A particle's trajectory is recovered by back-tracing its ancestors (:func:`lineage`);
the MAP trajectory (4.2.4.1) is the lineage of the final particle with the largest
cumulative log-likelihood sum_t log p(y_t | x_t^(lineage)); the expected trajectory
(4.2.4.2) is the per-frame weighted mean of the records (:func:`expected`).

Weights: resampling happens at every frame (Algorithm 1 line 1), so the weight of a
particle after a frame is its likelihood at that frame; ``loglik[t]`` are those
log-weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.inference.resampling import ess, normalized_weights, resample

__all__ = ["FilterResult", "expected", "filter_frame", "lineage", "map_index",
           "map_trajectory", "run_filter", "take"]


def take(tree, idx):
    """The particles `idx` (P',) of a particle pytree (leading axis P)."""
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


def filter_frame(key, particles, logw, t, propagate: Callable, log_likelihood: Callable,
                 resampling: str = "systematic"):
    """One frame of Algorithm 1 for the whole particle set (pure; jit it).

    Args:
        key: PRNG key of this frame.
        particles: pytree, leading axis P: the particle set of frame t-1.
        logw: (P,) its log-weights.
        t: int32 frame index (traced).
        propagate: ``propagate(key, particles, t) -> particles``, the motion model applied
            to all particles at once (lines 2-11).
        log_likelihood: ``log_likelihood(particles, t) -> (P,)`` (line 12); -inf rejects.
        resampling: "systematic", "stratified" or "multinomial" (static).

    Returns:
        (particles of frame t, log-likelihoods (P,), ancestors (P,) int32).
    """
    k_res, k_prop = jax.random.split(key)
    anc = resample(k_res, logw, resampling)
    new = propagate(k_prop, take(particles, anc), t)
    ll = log_likelihood(new, t)
    ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
    return new, ll, anc


@dataclass(frozen=True)
class FilterResult:
    """What a filter run keeps (host numpy arrays; T frames, P particles).

    Attributes:
        ancestors: (T, P) int32 parent index at frame t-1 (row 0: identity).
        loglik: (T, P) per-frame log-likelihoods (the weights after that frame).
        cumloglik: (T, P) log-likelihood summed along each particle's lineage.
        ess: (T,) effective sample size of each frame's weights (0: all rejected).
        records: pytree of (T, P, ...) arrays (the model's per-particle records).
        final: the particle set of the last frame (device pytree).
    """

    ancestors: np.ndarray
    loglik: np.ndarray
    cumloglik: np.ndarray
    ess: np.ndarray
    records: Any
    final: Any


def run_filter(update: Callable, key, particles, n_frames: int, record: Callable,
               first_loglik: Callable | None = None, progress: Callable | None = None,
               t0: int = 0) -> FilterResult:
    """Runs a filter over frames t0 .. t0 + n_frames - 1 (one `update` call per frame).

    Args:
        update: ``update(key, particles, logw, t) -> (particles, loglik, ancestors)``, e.g.
            :func:`filter_frame` with a model bound and jit-compiled.
        key: PRNG key.
        particles: the particle set of the first frame (already drawn around the initial
            pose), leading axis P.
        n_frames: T >= 1.
        record: ``record(particles) -> pytree`` of (P, ...) arrays kept per frame.
        first_loglik: ``first_loglik(particles, t) -> (P,)`` weights of the first frame;
            None: uniform (log-weights 0).
        progress: optional callable(t) after each frame.
        t0: index of the first frame.

    Returns:
        The :class:`FilterResult`.
    """
    P = jax.tree_util.tree_leaves(particles)[0].shape[0]
    if first_loglik is None:
        ll = jnp.zeros((P,), jnp.float32)
    else:
        ll = first_loglik(particles, jnp.asarray(t0, jnp.int32))
        ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
    anc = np.arange(P, dtype=np.int32)
    ancs, lls, recs, esss = [anc], [np.asarray(ll)], [jax.device_get(record(particles))], [
        float(ess(ll))]
    if progress is not None:
        progress(t0)
    keys = jax.random.split(key, max(n_frames - 1, 1))
    for i in range(1, n_frames):
        t = jnp.asarray(t0 + i, jnp.int32)
        particles, ll, anc = update(keys[i - 1], particles, ll, t)
        ancs.append(np.asarray(anc))
        lls.append(np.asarray(ll))
        recs.append(jax.device_get(record(particles)))
        esss.append(float(ess(ll)))
        if progress is not None:
            progress(t0 + i)
    ancestors = np.stack(ancs)
    loglik = np.stack(lls)
    cum = np.empty_like(loglik)
    cum[0] = loglik[0]
    for i in range(1, n_frames):
        cum[i] = cum[i - 1][ancestors[i]] + loglik[i]
    records = jax.tree_util.tree_map(lambda *x: np.stack(x), *recs)
    return FilterResult(ancestors, loglik, cum, np.asarray(esss), records, particles)


def lineage(ancestors, index: int) -> np.ndarray:
    """Indices (T,) of particle `index` of the last frame and of its ancestors at every
    earlier frame (back-tracing ``ancestors`` (T, P))."""
    ancestors = np.asarray(ancestors)
    T = ancestors.shape[0]
    out = np.empty(T, np.int64)
    out[-1] = index
    for t in range(T - 1, 0, -1):
        out[t - 1] = ancestors[t, out[t]]
    return out


def map_index(result: FilterResult) -> int:
    """The last-frame particle whose history has the largest cumulative log-likelihood."""
    c = np.where(np.isfinite(result.cumloglik[-1]), result.cumloglik[-1], -np.inf)
    return int(np.argmax(c))


def map_trajectory(result: FilterResult, records=None):
    """The records (T, ...) along the MAP lineage (4.2.4.1)."""
    records = result.records if records is None else records
    path = lineage(result.ancestors, map_index(result))
    T = path.shape[0]
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[np.arange(T), path], records)


def expected(records, loglik):
    """Per-frame weighted means (T, ...) of records (T, P, ...) under the weights
    exp(loglik) (T, P) (4.2.4.2); a frame with every particle rejected gets the plain
    mean."""
    w = np.asarray(jax.vmap(normalized_weights)(jnp.asarray(loglik)), np.float64)

    def mean(x):
        x = np.asarray(x, np.float64)
        return np.einsum("tp,tp...->t...", w, x)

    return jax.tree_util.tree_map(mean, records)
