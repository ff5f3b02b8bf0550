"""Silhouette likelihoods and energies of the thesis (Vondrak 2013).

Observed silhouettes ``M`` come from background subtraction (a capture's ``masks.npz``),
hypothesised silhouettes ``M_hat`` from projecting the posed body model (the soft
rasterizer, or exact ray casting). Per view the three pixel counts are

    C = sum M * M_hat            thesis eq. (4.11) / (5.15)   overlap
    A = sum M * (1 - M_hat)      thesis eq. (4.12) / (5.16)   observed, not explained
    B = sum (1 - M) * M_hat      thesis eq. (4.13) / (5.17)   hypothesised, not observed

and the per-view energy is ``A / (A + C) + B / (B + C)`` in [0, 2]: 0 for a perfect
fit, 2 when the silhouettes do not overlap at all. Views are independent, so the energy
of a frame is the sum over views, and the kinematic likelihood of eq. (4.14) is

    log p(I_t | q_t) = - sum_views [A / (A + C) + B / (B + C)]     (up to a constant).

The dynamic-pose likelihood of eq. (4.15) couples two frames,
``p(y_t | [q_t, qdot_t]) ~ p(I_t | q_t) p(I_{t+1} | q_t + dt qdot_t)``; the controller
objective sums the same energy over a sequence (eq. 5.14) and, for the stability term
(eq. 5.19), compares the *last observed* mask ``M_T`` with the simulated silhouettes of
the ``Delta T`` frames simulated after it.

Masks may be soft (float in [0, 1], differentiable: the counts are then expectations
under independent pixels) or hard (bool / {0, 1} integers). Array layout: the view axis
is ``-3`` and the image axes are ``(-2, -1) = (H, W)``; all leading axes (particles,
candidates, frames) broadcast between ``hyp`` and ``obs``, e.g. ``hyp (N, V, H, W)``
against ``obs (V, H, W)``, or ``hyp (N, T, V, H, W)`` against ``obs (T, V, H, W)``.

Degenerate views: a ratio whose denominator is 0 is defined as 0, i.e. an empty
observed mask contributes no A-term (there is nothing to explain) and an empty
hypothesis contributes no B-term; an empty hypothesis against a non-empty observation
still costs A / (A + C) = 1. The gradients stay finite in these cases (double ``where``).
A NaN hypothesis (a diverged simulation) gets energy +inf and log-likelihood -inf
(DESIGN.md: non-finite fitness never wins a selection).

Every public function is a `jax.jit` program (compiled once per input shape, inlined when
called inside a caller's own trace).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "SilhouetteCounts",
    "constant_velocity_pose",
    "dynamic_log_likelihood",
    "frame_energy",
    "log_likelihood",
    "sequence_energy",
    "silhouette_counts",
    "stability_energy",
    "view_energy",
]


class SilhouetteCounts(NamedTuple):
    """Per-view pixel counts (thesis eqs. 4.11-4.13 / 5.15-5.17), each shaped (..., V)."""

    C: jax.Array  # overlap, eq. (4.11) / (5.15)
    A: jax.Array  # observed but not hypothesised, eq. (4.12) / (5.16)
    B: jax.Array  # hypothesised but not observed, eq. (4.13) / (5.17)


def _as_float(x, like=None):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.floating):
        return x
    dt = like.dtype if like is not None and jnp.issubdtype(like.dtype, jnp.floating) \
        else jnp.float32
    return x.astype(dt)


def _check_images(hyp, obs):
    if hyp.ndim < 3 or obs.ndim < 3:
        raise ValueError(f"silhouette masks need (..., V, H, W) axes; got hyp {hyp.shape}, "
                         f"obs {obs.shape}")
    if hyp.shape[-2:] != obs.shape[-2:]:
        raise ValueError(f"silhouette masks: image size (H, W) differs: hyp {hyp.shape[-2:]}"
                         f" vs obs {obs.shape[-2:]}")


@jax.jit
def silhouette_counts(hyp, obs) -> SilhouetteCounts:
    """Counts C, A, B of thesis eqs. (4.11)-(4.13) = (5.15)-(5.17) per view.

    Computed as C = sum(M M_hat), A = sum(M) - C, B = sum(M_hat) - C, which is exact
    for soft masks too (the sums are linear in each mask).

    Args:
        hyp: (..., V, H, W) hypothesised masks M_hat, float in [0, 1] or bool/int.
        obs: (..., V, H, W) observed masks M, broadcastable against ``hyp``.

    Returns:
        ``SilhouetteCounts`` with arrays of shape broadcast(hyp, obs)[:-2] = (..., V).
    """
    obs = jnp.asarray(obs)
    hyp = jnp.asarray(hyp)
    _check_images(hyp, obs)
    hyp = _as_float(hyp, obs)
    obs = _as_float(obs, hyp)
    c = jnp.sum(obs * hyp, axis=(-2, -1))
    sum_obs = jnp.sum(obs, axis=(-2, -1))
    sum_hyp = jnp.sum(hyp, axis=(-2, -1))
    return SilhouetteCounts(C=c, A=sum_obs - c, B=sum_hyp - c)


def _ratio(num, den):
    """num / den, 0 where den == 0, with finite gradients (double where)."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


@jax.jit
def view_energy(hyp, obs) -> jax.Array:
    """Per-view energy A / (A + C) + B / (B + C) (thesis eqs. 4.14, 5.14), in [0, 2].

    Args:
        hyp: (..., V, H, W) hypothesised masks.
        obs: (..., V, H, W) observed masks, broadcastable against ``hyp``.

    Returns:
        (..., V) energies; +inf for a view whose counts are not finite.
    """
    n = silhouette_counts(hyp, obs)
    # For soft masks rounding can make A or B a tiny negative number; clip at 0.
    a = jnp.maximum(n.A, 0.0)
    b = jnp.maximum(n.B, 0.0)
    e = _ratio(a, a + n.C) + _ratio(b, b + n.C)
    # NaN counts would fail `den > 0` and score 0 (a perfect fit): make them +inf
    ok = jnp.isfinite(n.C) & jnp.isfinite(n.A) & jnp.isfinite(n.B)
    return jnp.where(ok, e, jnp.inf)


@jax.jit
def frame_energy(hyp, obs) -> jax.Array:
    """Energy of one frame: the sum over views of :func:`view_energy` (eq. 4.14 exponent).

    Args:
        hyp: (..., V, H, W) hypothesised masks.
        obs: (..., V, H, W) observed masks, broadcastable against ``hyp``.

    Returns:
        (...) energies, in [0, 2 V]; +inf where a hypothesis is not finite (NaN
        masks from a diverged simulation), so that selection never prefers it.
    """
    return jnp.sum(view_energy(hyp, obs), axis=-1)


@jax.jit
def log_likelihood(hyp, obs) -> jax.Array:
    """log p(I_t | q_t) of thesis eq. (4.14) up to an additive constant: -frame_energy."""
    return -frame_energy(hyp, obs)


@jax.jit
def dynamic_log_likelihood(hyp_t, hyp_next, obs_t, obs_next, weight_next: float = 1.0
                           ) -> jax.Array:
    """Coupled-observation likelihood of a dynamic pose, thesis eq. (4.15), as a log.

    ``log p(y_t | [q_t, qdot_t]) = log p(I_t | q_t) + w log p(I_{t+1} | q_hat_{t+1})``
    with ``q_hat_{t+1} = q_t + dt qdot_t`` (see :func:`constant_velocity_pose`);
    ``hyp_next`` is the silhouette of the model posed at ``q_hat_{t+1}``. The thesis
    calls (4.15) a weighted product; ``weight_next`` = 1 is the plain product it writes.

    Args:
        hyp_t: (..., V, H, W) silhouettes of q_t.
        hyp_next: (..., V, H, W) silhouettes of q_hat_{t+1}.
        obs_t: (..., V, H, W) observed masks of frame t.
        obs_next: (..., V, H, W) observed masks of frame t + 1.
        weight_next: Exponent of the second factor.

    Returns:
        (...) log-likelihoods (<= 0).
    """
    return log_likelihood(hyp_t, obs_t) + weight_next * log_likelihood(hyp_next, obs_next)


def constant_velocity_pose(q, qdot, dt):
    """q_hat_{t+1} = q_t + dt * qdot_t, the constant-velocity prediction of eq. (4.15).

    Args:
        q: (..., ndof) pose vectors.
        qdot: (..., ndof) pose velocities.
        dt: Frame interval 1 / fps (s).
    """
    return jnp.asarray(q) + dt * jnp.asarray(qdot)


@jax.jit
def sequence_energy(hyp, obs) -> jax.Array:
    """E_like of thesis eq. (5.14): sum over frames t of the energy of M_hat_t vs M_t.

    Args:
        hyp: (..., T, V, H, W) simulated silhouettes M_hat_t, one per observed frame.
        obs: (T, V, H, W) observed masks M_t (or broadcastable against ``hyp``).

    Returns:
        (...) energies, in [0, 2 V T].
    """
    hyp = jnp.asarray(hyp)
    obs = jnp.asarray(obs)
    if hyp.ndim < 4 or obs.ndim < 4:
        raise ValueError(f"sequence_energy: need (..., T, V, H, W) masks; got hyp {hyp.shape}"
                         f", obs {obs.shape}")
    return jnp.sum(frame_energy(hyp, obs), axis=-1)


@jax.jit
def stability_energy(hyp_after, obs_last) -> jax.Array:
    """E_stability of thesis eq. (5.19): the simulation past the last observation.

    ``sum_{s=T+1}^{T+Delta T} B_{T,s} / (B_{T,s} + C_{T,s}) + A_{T,s} / (A_{T,s} + C_{T,s})``:
    every simulated frame s after the end of the video is compared with the *last*
    observed mask M_T, so a controller that ends in a stable posture (the one seen last)
    scores 0.

    Args:
        hyp_after: (..., S, V, H, W) simulated silhouettes of the S = Delta T frames
            after the last observed frame T.
        obs_last: (V, H, W) observed masks M_T of the last frame.

    Returns:
        (...) energies, in [0, 2 V S].
    """
    hyp_after = jnp.asarray(hyp_after)
    obs_last = jnp.asarray(obs_last)
    if hyp_after.ndim < 4 or obs_last.ndim != 3:
        raise ValueError(f"stability_energy: need hyp (..., S, V, H, W) and obs (V, H, W); "
                         f"got {hyp_after.shape}, {obs_last.shape}")
    return jnp.sum(frame_energy(hyp_after, obs_last[None]), axis=-1)
