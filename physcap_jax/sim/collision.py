"""Collision of fixed contact candidate points against the static environment (thesis 3.4.1).

Every body carries a fixed set of candidate points with radii (box: its 8 corners with
radius 0; capsule: both cap centres and the segment midpoint with the capsule radius;
sphere: its centre). Each candidate is tested against every half-space (level or tilted
ground) and every static box, and keeps the closest surface: one contact per candidate,
so the number of contact rows is fixed by the body, not by the scene.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from physcap_jax.math.rotations import safe_norm, safe_normalize


class Contacts(eqx.Module):
    """Per candidate: signed distance, world normal (from the surface to the body), world
    contact point on the body surface, combined friction and restitution."""

    dist: jax.Array
    normal: jax.Array
    point: jax.Array
    friction: jax.Array
    restitution: jax.Array


def _box_distance(centres, box_center, box_rot, box_half):
    """Signed distance and outward normal from candidate centres (n, 3) to boxes (k, ...).

    Returns (n, k) distances and (n, k, 3) normals.
    """
    local = jnp.einsum("kji,nkj->nki", box_rot, centres[:, None, :] - box_center[None])
    q = jnp.abs(local) - box_half[None]
    outside = jnp.maximum(q, 0.0)
    out_len = safe_norm(outside)
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    dist = out_len + inside
    # outside: direction from the closest point; inside: the face of least penetration
    closest = jnp.clip(local, -box_half[None], box_half[None])
    face = jnp.argmax(q, axis=-1)
    face_n = jnp.eye(3, dtype=local.dtype)[face] * jnp.sign(
        jnp.take_along_axis(local, face[..., None], -1))
    n_local = jnp.where((out_len > 0)[..., None], safe_normalize(local - closest, face_n), face_n)
    n_world = jnp.einsum("kij,nkj->nki", box_rot, n_local)
    return dist, n_world


def collide(model, centres):
    """Contacts of candidate centres (ncp, 3) (world) with the environment."""
    n_pl = model.plane_normal.shape[0]
    n_bx = model.box_center.shape[0]
    r = model.cp_radius
    dists, normals, fr, re = [], [], [], []
    if n_pl:
        d = centres @ model.plane_normal.T - model.plane_offset[None]  # (n, npl)
        dists.append(d)
        normals.append(jnp.broadcast_to(model.plane_normal[None], d.shape + (3,)))
        fr.append(jnp.broadcast_to(model.plane_friction[None], d.shape))
        re.append(jnp.broadcast_to(model.plane_restitution[None], d.shape))
    if n_bx:
        d, nrm = _box_distance(centres, model.box_center, model.box_rot, model.box_half)
        dists.append(d)
        normals.append(nrm)
        fr.append(jnp.broadcast_to(model.box_friction[None], d.shape))
        re.append(jnp.broadcast_to(model.box_restitution[None], d.shape))
    ncp = centres.shape[0]
    if not dists:
        big = jnp.full((ncp,), 1e6, centres.dtype)
        z = jnp.zeros((ncp, 3), centres.dtype).at[:, 2].set(1.0)
        return Contacts(big, z, centres, jnp.zeros(ncp, centres.dtype),
                        jnp.zeros(ncp, centres.dtype))
    d = jnp.concatenate(dists, 1)
    nrm = jnp.concatenate(normals, 1)
    k = jnp.argmin(d, axis=1)
    take = lambda a: jnp.take_along_axis(a, k[:, None], 1)[:, 0]
    dist = take(d) - r
    normal = jnp.take_along_axis(nrm, k[:, None, None], 1)[:, 0]
    friction = jnp.minimum(take(jnp.concatenate(fr, 1)), model.cp_friction)
    restitution = jnp.maximum(take(jnp.concatenate(re, 1)), model.cp_restitution)
    point = centres - r[:, None] * normal
    return Contacts(dist, normal, point, friction, restitution)
