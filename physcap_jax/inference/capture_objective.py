"""The controller-capture objective (thesis 5.5, eq. 5.13) for a batch of candidate
controllers, evaluated on the simulator in fixed-length chunks of frames.

E = lambda_l E_like + lambda_s E_stability + lambda_p E_prior + lambda_c E_contact
    + lambda_t E_torque

- E_like, images (eq. 5.14): per observed frame the silhouette energy
  A / (A + C) + B / (B + C) of every view (`vision.likelihood.frame_energy`), the
  simulated body drawn by the soft rasterizer, summed over frames and views.
- E_like, motion capture (eq. 5.18): the squared distances between three markers per
  body part of the simulated character and of the reference motion, summed over the
  observed frames. The three markers of a part are its centre of mass and the points
  `MARKER_ARM` metres along its local x and y axes (the thesis does not say where its
  markers sit; these see the part's position and orientation).
- E_stability (eq. 5.19): the same energy (or distances) between the simulated frames
  T + 1 .. T + Delta T after the window and the last observed frame T.
- E_contact (eq. 5.28): 10 000 for every completed FSM state during which the contact
  state of the character changed more than once. The contact state is sampled at every
  frame: per foot whether any of its parts (foot, toes) is supported by the environment,
  and for every other part whether it is (`contact_groups`): a foot rolling from heel to
  toes is one contact, not two changes.
- E_torque (eq. 5.29): sqrt(sum_t ||tau_t||^2) of the motor torques (the motor rows'
  impulses / dt) at the observed frames.
- E_prior (eq. 5.27) is computed on the host from the parameter vectors
  (`inference.capture`), not here.

A window of n frames runs as ceil(n / K) calls of one compiled chunk of K frames (per
controller structure and batch size): the window length never recompiles. Each call
continues the simulator states, policy states, step infos and accumulators of the
previous one; the per-frame weights (1 observed / 1 stability / 0 padding) are traced.
A candidate whose state turns non-finite gets E = `FAILED`.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.control.policy import (
    controller_policy,
    initial_policy_states,
    initial_world_states,
)
from physcap_jax.math.rotations import quat_to_mat
from physcap_jax.sim.step import rollout_batch, zero_info

__all__ = ["CONTACT_PENALTY", "FAILED", "MARKER_ARM", "Accumulators", "Weights",
           "contact_groups", "grouped_contact", "part_markers", "part_markers_np",
           "initial_batch", "run_window"]

MARKER_ARM = 0.1  # m: the second and third marker of a part, along its local x and y
CONTACT_PENALTY = 10_000.0  # eq. (5.28)
FAILED = 1e9  # the objective of a candidate whose simulation broke down


class Weights(eqx.Module):
    """lambda_l, lambda_s, lambda_c, lambda_t of eq. (5.13) (lambda_p is applied on the
    host); traced scalars."""

    like: jax.Array
    stability: jax.Array
    contact: jax.Array
    torque: jax.Array


class Accumulators(eqx.Module):
    """Per candidate (B,): the running sums of the window's terms and what E_contact
    needs from frame to frame."""

    like: jax.Array  # sum of squared marker distances, observed frames
    stability: jax.Array  # the same after the window, against the last observed frame
    torque_sq: jax.Array  # sum of ||tau||^2 at observed frames
    contact: jax.Array  # E_contact so far
    changes: jax.Array  # (B,) int32 contact changes in the current FSM state
    prev_contact: jax.Array  # (B, G) bool contact state at the previous frame
    prev_index: jax.Array  # (B,) int32 FSM state at the previous frame
    failed: jax.Array  # (B,) bool a non-finite state was met
    seen: jax.Array  # (B,) bool prev_contact holds a simulated frame (not the start)


def contact_groups(layout) -> tuple:
    """The contact groups of a body layout: one tuple of part indices per group, first
    the right foot's parts, then the left foot's, then every other character part alone."""
    feet = [tuple(int(i) for i in p) for p in layout.foot_parts]
    used = {i for f in feet for i in f}
    return tuple(feet) + tuple((i,) for i in range(layout.nchar) if i not in used)


def grouped_contact(supported, groups):
    """(..., G) bool: per group whether any of its parts is in `supported` (..., nb)."""
    return jnp.stack([jnp.any(supported[..., list(g)], -1) for g in groups], -1)


def _offsets(dtype=jnp.float32):
    return jnp.asarray([[0.0, 0.0, 0.0], [MARKER_ARM, 0.0, 0.0], [0.0, MARKER_ARM, 0.0]],
                       dtype)


def part_markers(xpos, xquat, nchar: int):
    """(..., 3 nchar, 3) markers of the parts 0 .. nchar - 1 of states xpos (..., nb, 3),
    xquat (..., nb, 4): per part its centre of mass and the points MARKER_ARM along its
    local x and y axes."""
    rot = quat_to_mat(xquat[..., :nchar, :])  # (..., nchar, 3, 3)
    m = xpos[..., :nchar, None, :] + jnp.einsum("...ij,kj->...ki", rot,
                                                _offsets(xpos.dtype))
    return m.reshape(m.shape[:-3] + (3 * nchar, 3))


def part_markers_np(body_pos, body_quat, nchar: int) -> np.ndarray:
    """:func:`part_markers` of numpy arrays (T, B, 3), (T, B, 4) -> (T, 3 nchar, 3)."""
    from physcap_jax.math.rotations import quat_to_mat_np

    rot = quat_to_mat_np(np.asarray(body_quat, float)[:, :nchar])
    off = np.asarray(_offsets(), float)
    m = np.asarray(body_pos, float)[:, :nchar, None, :] + np.einsum("tbij,kj->tbki", rot, off)
    return m.reshape(m.shape[0], 3 * nchar, 3)


@functools.lru_cache(maxsize=16)
def _chunk_fn(structure, frames: int, steps: int, rast=None, devices: tuple = ()):
    """The compiled chunk: `frames` frames of `steps` simulator steps for a batch; with
    a rasterizer `rast` the references are silhouettes (image likelihood); with several
    `devices` the batch is split evenly over them (shard_map: no communication, the
    worlds are independent)."""
    from physcap_jax.sim.compile import jit
    from physcap_jax.vision.likelihood import frame_energy

    policy = controller_policy(structure)
    nchar = structure.layout.nchar
    nang = structure.layout.nang
    groups = contact_groups(structure.layout)

    def distances(states, ref_t, stab_ref, cams):
        if rast is None:
            mk = part_markers(states.xpos, states.xquat, nchar)  # (B, K, 3)
            return (jnp.sum((mk - ref_t[None]) ** 2, (-1, -2)),
                    jnp.sum((mk - stab_ref[None]) ** 2, (-1, -2)))
        hyp = rast(states.xpos[:, :nchar], states.xquat[:, :nchar], cams)  # (B, V, H, W)
        return frame_energy(hyp, ref_t), frame_energy(hyp, stab_ref)

    def chunk(model, states, ps, info, acc: Accumulators, params, ref, w_obs, w_stab,
              stab_ref, cams):
        m0 = model.topo.motor_row_start

        def frame(carry, xs):
            states, ps, info, acc = carry
            ref_t, wo, ws = xs
            states, nonfinite, ps, info = rollout_batch(
                model, states, None, steps, policy=policy, params=params, policy_state=ps,
                info=info, params_axes=0, devices=None)
            live = (wo + ws) > 0
            d_obs, d_stab = distances(states, ref_t, stab_ref, cams)
            tau = states.lam[:, m0:m0 + nang] / model.dt
            bad = jnp.any(nonfinite, 0) | ~jnp.all(jnp.isfinite(states.xpos), (1, 2))
            sup = grouped_contact(info.supported, groups)
            changed = jnp.any(sup != acc.prev_contact, -1) & live & acc.seen
            trans = (ps.index != acc.prev_index) & live
            pen = jnp.where(trans & (acc.changes > 1), CONTACT_PENALTY, 0.0)
            changes = jnp.where(trans, 0, acc.changes) + changed.astype(jnp.int32)
            acc = Accumulators(
                like=acc.like + wo * jnp.nan_to_num(d_obs, nan=FAILED, posinf=FAILED),
                stability=acc.stability + ws * jnp.nan_to_num(d_stab, nan=FAILED,
                                                              posinf=FAILED),
                torque_sq=acc.torque_sq + wo * jnp.nan_to_num(jnp.sum(tau ** 2, -1),
                                                              nan=0.0, posinf=0.0),
                contact=acc.contact + pen, changes=changes,
                prev_contact=jnp.where(live, sup.T, acc.prev_contact.T).T,
                prev_index=jnp.where(live, ps.index, acc.prev_index),
                failed=acc.failed | (bad & live), seen=acc.seen | live)
            return (states, ps, info, acc), changed

        (states, ps, info, acc), changed = jax.lax.scan(frame, (states, ps, info, acc),
                                                        (ref, w_obs, w_stab))
        return states, ps, info, acc, changed

    if len(devices) > 1:
        from jax.sharding import Mesh
        from jax.sharding import PartitionSpec as Ps

        b, r = Ps("w"), Ps()
        chunk = jax.shard_map(chunk, mesh=Mesh(np.asarray(devices), ("w",)),
                              in_specs=(r, b, b, b, b, b, r, r, r, r, r),
                              out_specs=(b, b, b, b, Ps(None, "w")), check_vma=False)
    # the rasterizer runs faster without the simulator's XLA options (docs/design.md),
    # but one program holds both here; the simulator's options are kept
    return jit(chunk)


_INITIAL: dict = {}


def _initial(structure, model, info, params):
    """Batched initial states, policy states, step infos and accumulators (compiled
    once per structure and world)."""
    key = (structure, id(info))
    if key not in _INITIAL:
        _INITIAL[key] = (info, jax.jit(functools.partial(initial_batch, structure,
                                                         info=info)))
    return _INITIAL[key][1](model, params)


def initial_batch(structure, model, params, info):
    """Batched initial states, policy states, step infos and accumulators of a batch of
    controllers `params` (leading axis B) in world (model, info); traceable."""
    states = initial_world_states(model, info, params)
    ps = initial_policy_states(structure, model, states)
    nb = states.xpos.shape[0]
    inf = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nb,) + x.shape),
                                 zero_info(model))
    ngroups = len(contact_groups(structure.layout))
    z = jnp.zeros((nb,), states.xpos.dtype)
    acc = Accumulators(like=z, stability=z, torque_sq=z, contact=z,
                       changes=jnp.zeros((nb,), jnp.int32),
                       prev_contact=jnp.zeros((nb, ngroups), bool), prev_index=ps.index,
                       failed=jnp.zeros((nb,), bool), seen=jnp.zeros((nb,), bool))
    return states, ps, inf, acc


def run_window(structure, model, info, params, ref, n_obs: int, n_tail: int, steps: int,
               chunk: int, weights: Weights | None = None, rast=None, cams=None,
               split: bool = True):
    """The window's objective terms for a batch of candidates.

    Args:
        structure: the controller structure (static).
        model, info: the capture world (`app.controller.controller_world`).
        params: `ControllerParams` with leading axis B on every leaf.
        ref: (>= n_obs, 3 nchar, 3) reference markers of the frames 1 .. n_obs (frame 0
            is the initial pose; ref[t - 1] is compared after t frames of simulation).
        n_obs: observed frames T; n_tail: frames Delta T of the stability term.
        steps: simulator steps per frame; chunk: frames per compiled call K.
        weights: lambda_l, lambda_s, lambda_c, lambda_t (default all 1).
        rast, cams: the body's `vision.raster.Rasterizer` and the V views
            (`CameraArrays`) for silhouette references; None for markers.
        split: split the batch over the local devices when there are several and B
            divides evenly (the `physcap` command makes one CPU device per core:
            `sim.parallel.use_cpu_cores`).

    Returns:
        dict of (B,) numpy arrays: like, stability, contact, torque (eq. 5.29), failed,
        and energy (the weighted sum of those terms; FAILED where failed); and changed,
        (B, n_obs + n_tail) bool: whether the contact state (`contact_groups`) changed
        at each frame (frame f: after f + 1 frames of simulation).
    """
    ref = jnp.asarray(ref, jnp.float32)
    total = n_obs + n_tail
    nchunks = -(-total // chunk)
    nfr = nchunks * chunk
    idx = np.minimum(np.arange(nfr), n_obs - 1)
    w_obs = (np.arange(nfr) < n_obs).astype(np.float32)
    w_stab = ((np.arange(nfr) >= n_obs) & (np.arange(nfr) < total)).astype(np.float32)
    refs = ref[jnp.asarray(idx)]
    stab_ref = ref[n_obs - 1]
    nb = jax.tree_util.tree_leaves(params)[0].shape[0]
    devs = jax.local_devices()
    devs = tuple(devs) if (split and len(devs) > 1 and nb % len(devs) == 0) else ()
    fn = _chunk_fn(structure, int(chunk), int(steps), rast, devs)
    states, ps, inf, acc = _initial(structure, model, info, params)
    changed = []
    for c in range(nchunks):
        sl = slice(c * chunk, (c + 1) * chunk)
        states, ps, inf, acc, ch = fn(model, states, ps, inf, acc, params, refs[sl],
                                      jnp.asarray(w_obs[sl]), jnp.asarray(w_stab[sl]),
                                      stab_ref, cams)
        changed.append(np.asarray(ch))
    w = weights or Weights(*(jnp.ones(()),) * 4)
    like = np.asarray(acc.like, np.float64)
    stab = np.asarray(acc.stability, np.float64)
    cont = np.asarray(acc.contact, np.float64)
    torque = np.sqrt(np.asarray(acc.torque_sq, np.float64))
    failed = np.asarray(acc.failed) | ~np.isfinite(like) | ~np.isfinite(stab)
    energy = (float(w.like) * like + float(w.stability) * stab + float(w.contact) * cont
              + float(w.torque) * torque)
    energy = np.where(failed, FAILED, energy)
    return {"like": like, "stability": stab, "contact": cont, "torque": torque,
            "failed": failed, "energy": energy,
            "changed": np.concatenate(changed, 0).T[:, :total]}
