"""Silhouette likelihood of a particle set (thesis 4.2.3): the coupled dynamic-pose
likelihood of eq. (4.15), a product over views (eq. 4.14), on the soft rasterizer.

For particle poses q_t (P, ndof) and their constant-velocity predictions q_hat_{t+1}
(P, ndof), all 2P poses are posed by forward kinematics and rasterised in all V views
in one compiled call (chunks of `chunk` particles through ``lax.map``, so the image
memory stays O(chunk V H W) instead of O(P V H W)), and

    log p(y_t | [q_t, qdot_t]) = -scale [E_t(q_t) + w E_{t+1}(q_hat_{t+1})]

with E the per-frame energy sum_views A/(A+C) + B/(B+C) of
:mod:`physcap_jax.vision.likelihood` (eqs. 4.11-4.14). ``scale`` is a likelihood
sharpness: eq. (4.14) is written up to proportionality, and with scale 1 the weights of
1000 particles whose energies differ by a few tenths are nearly uniform; the tracker
uses a fixed scale (docs) and the annealed filter tempers it per layer. At the last
frame there is no I_{t+1} and the second factor is left out (w = 0).

The constant-velocity pose (eq. 4.15) moves the root position and joint angles by
dt qdot and turns the root by the angular velocity qdot[3:6] (world axes, the
`body.kinematics` convention): R_hat = exp(dt [omega]x) R.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from physcap_jax.body.kinematics import ROOT_ORDER
from physcap_jax.math.rotations import euler_to_mat, mat_to_euler
from physcap_jax.sim.compile import compile_once
from physcap_jax.vision.camera import CameraArrays
from physcap_jax.vision.likelihood import frame_energy
from physcap_jax.vision.raster import Rasterizer

__all__ = ["Observations", "chunked", "dynamic_pose_log_likelihood", "predict_pose"]


class Observations(eqx.Module):
    """The observed silhouettes of a sequence on the device.

    masks: (T, V, H, W) float32 in [0, 1] (soft where images were resized); cams: the V
    views at the masks' size.
    """

    masks: jax.Array
    cams: CameraArrays

    @property
    def n_frames(self) -> int:
        return int(self.masks.shape[0])


def _rotvec_mat(w):
    """Rodrigues: rotation matrix of the rotation vector w (3,)."""
    th = jnp.sqrt(jnp.sum(w * w) + 1e-24)
    k = w / th
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], w.dtype)
    return jnp.eye(3, dtype=w.dtype) + jnp.sin(th) * kx + (1 - jnp.cos(th)) * kx @ kx


def predict_pose(q, qdot, dt):
    """q_hat = q + dt qdot (eq. 4.15) for one pose (ndof,), the root turned by the world
    angular velocity qdot[3:6]."""
    r = euler_to_mat(q[3:6], ROOT_ORDER)
    r2 = _rotvec_mat(dt * qdot[3:6]) @ r
    out = q + dt * qdot
    return out.at[3:6].set(mat_to_euler(r2, ROOT_ORDER))


def chunked(fn, args, chunk: int):
    """``fn`` over the leading axis of the arrays `args` in chunks of `chunk` (lax.map;
    the batch padded to a multiple with copies of its first row); returns fn's (P, ...)
    output."""
    n = args[0].shape[0]
    if not chunk or n <= chunk:
        return fn(*args)
    m = -(-n // chunk)
    pad = m * chunk - n

    def split(x):
        if pad:
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])])
        return x.reshape((m, chunk) + x.shape[1:])

    out = jax.lax.map(lambda a: fn(*a), tuple(split(a) for a in args))
    return jax.tree_util.tree_map(lambda y: y.reshape((m * chunk,) + y.shape[2:])[:n], out)


@compile_once(("rast", "chunk"), options=False)
def dynamic_pose_log_likelihood(rast: Rasterizer, obs: Observations, q, q_next, t,
                                scale=1.0, weight_next=1.0, chunk: int = 64):
    """Eq. (4.15) with (4.14) for a particle set: (P,) log-likelihoods (<= 0).

    Args:
        rast: the soft rasterizer of the tracked body.
        obs: the observations.
        q: (P, ndof) poses at frame t.
        q_next: (P, ndof) their constant-velocity predictions for frame t + 1 (None: the
            kinematic likelihood of eq. (4.14) alone).
        t: int32 frame index (traced).
        scale: likelihood sharpness (multiplies the energies).
        weight_next: exponent of the second factor of eq. (4.15).
        chunk: particles per rasterizer chunk (static).

    Returns:
        (P,) log-likelihoods; -inf where a pose is not finite.

    Called from plain Python it runs one compiled program per rasterizer, chunk and
    shapes (`sim.compile.compile_once`); inside a trace it is inlined.
    """
    T = obs.masks.shape[0]
    m_t = jax.lax.dynamic_index_in_dim(obs.masks, t, 0, keepdims=False)
    t1 = jnp.minimum(t + 1, T - 1)
    m_n = jax.lax.dynamic_index_in_dim(obs.masks, t1, 0, keepdims=False)
    w = jnp.where(t + 1 < T, weight_next, 0.0)
    fk = jax.vmap(rast.kin.forward)

    def energy(qa, qb):
        if qb is None:
            xp, xq = fk(qa)
            return frame_energy(rast(xp, xq, obs.cams), m_t[None])
        xp, xq = fk(jnp.concatenate([qa, qb]))
        masks = rast(xp, xq, obs.cams)
        n = qa.shape[0]
        return frame_energy(masks[:n], m_t[None]) + w * frame_energy(masks[n:], m_n[None])

    if q_next is None:
        e = chunked(lambda a: energy(a, None), (q,), chunk)
    else:
        e = chunked(energy, (q, q_next), chunk)
    ok = jnp.all(jnp.isfinite(q), -1)
    if q_next is not None:
        ok = ok & jnp.all(jnp.isfinite(q_next), -1)
    return jnp.where(ok & jnp.isfinite(e), -scale * e, -jnp.inf)
