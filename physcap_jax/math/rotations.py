"""Quaternion (w, x, y, z) and rotation-matrix helpers, jit/vmap/grad safe.

jaxlie is used where a whole Lie-group object is convenient (host-side conversions);
the kernels use these few array functions directly so that they stay fusable.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

AXES = {"x": 0, "y": 1, "z": 2}


def quat_mul(a, b):
    """Hamilton product of wxyz quaternions (..., 4)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q):
    """Conjugate (inverse of a unit quaternion)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_to_mat(q):
    """Rotation matrix (..., 3, 3) of a unit wxyz quaternion (..., 4)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    r = jnp.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(m):
    """Unit wxyz quaternion of a rotation matrix (..., 3, 3); branch-free (Shepperd)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # four candidate solutions, pick the numerically largest denominator
    qw = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = jnp.argmax(qw, axis=-1)
    s = 0.5 / jnp.sqrt(jnp.maximum(jnp.take_along_axis(qw, k[..., None], -1)[..., 0], 1e-12))
    c0 = jnp.stack(
        [0.25 / s, (m[..., 2, 1] - m[..., 1, 2]) * s, (m[..., 0, 2] - m[..., 2, 0]) * s,
         (m[..., 1, 0] - m[..., 0, 1]) * s], -1)
    c1 = jnp.stack(
        [(m[..., 2, 1] - m[..., 1, 2]) * s, 0.25 / s, (m[..., 0, 1] + m[..., 1, 0]) * s,
         (m[..., 0, 2] + m[..., 2, 0]) * s], -1)
    c2 = jnp.stack(
        [(m[..., 0, 2] - m[..., 2, 0]) * s, (m[..., 0, 1] + m[..., 1, 0]) * s, 0.25 / s,
         (m[..., 1, 2] + m[..., 2, 1]) * s], -1)
    c3 = jnp.stack(
        [(m[..., 1, 0] - m[..., 0, 1]) * s, (m[..., 0, 2] + m[..., 2, 0]) * s,
         (m[..., 1, 2] + m[..., 2, 1]) * s, 0.25 / s], -1)
    q = jnp.choose(k[..., None], [c0, c1, c2, c3], mode="clip")
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def rotate(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def axis_rot(axis: int, angle):
    """Rotation matrices (..., 3, 3) about a principal axis (0, 1, 2)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, z = jnp.ones_like(angle), jnp.zeros_like(angle)
    if axis == 0:
        rows = [o, z, z, z, c, -s, z, s, c]
    elif axis == 1:
        rows = [c, z, s, z, o, z, -s, z, c]
    else:
        rows = [c, -s, z, s, c, z, z, z, o]
    return jnp.stack(rows, -1).reshape(jnp.shape(angle) + (3, 3))


def euler_to_mat(angles, order: str):
    """R = R_{order[0]}(a0) R_{order[1]}(a1) ... for 1-3 principal axes (intrinsic)."""
    r = None
    for i, ax in enumerate(order):
        ri = axis_rot(AXES[ax], angles[..., i])
        r = ri if r is None else r @ ri
    return r


def _parity(i: int, j: int, k: int) -> float:
    return 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0


def mat_to_euler(m, order: str):
    """Inverse of `euler_to_mat` for Tait-Bryan orders (3 distinct axes), 2 and 1 axes.

    For two axes (saddle joints) the rotation is assumed to have no component about the
    third axis; for one axis (hinge) the angle about that axis is returned.
    """
    if len(order) == 3:
        i, j, k = (AXES[a] for a in order)
        s = _parity(i, j, k)
        sb = jnp.clip(s * m[..., i, k], -1.0, 1.0)
        a = jnp.arctan2(-s * m[..., j, k], m[..., k, k])
        b = jnp.arcsin(sb)
        c = jnp.arctan2(-s * m[..., i, j], m[..., i, i])
        return jnp.stack([a, b, c], -1)
    if len(order) == 2:
        i, j = AXES[order[0]], AXES[order[1]]
        k = 3 - i - j
        s = _parity(i, j, k)
        # R = R_i(a) R_j(b): column j is R_i(a) e_j, row i is e_i^T R_j(b)
        a = jnp.arctan2(s * m[..., k, j], m[..., j, j])
        b = jnp.arctan2(s * m[..., i, k], m[..., i, i])
        return jnp.stack([a, b], -1)
    i = AXES[order[0]]
    j, k = (i + 1) % 3, (i + 2) % 3
    return jnp.arctan2(m[..., k, j], m[..., j, j])[..., None]


def euler_rate_matrix(angles, order: str):
    """E (..., 3, n) with omega_rel (parent frame) = E @ d(angles)/dt."""
    cols = []
    r = None
    for i, ax in enumerate(order):
        e = np.zeros(3)
        e[AXES[ax]] = 1.0
        e = jnp.asarray(e, dtype=angles.dtype)
        cols.append(e if r is None else r @ e)
        ri = axis_rot(AXES[ax], angles[..., i])
        r = ri if r is None else r @ ri
    cols = [jnp.broadcast_to(c, angles.shape[:-1] + (3,)) for c in cols]
    return jnp.stack(cols, -1)


def rpy_to_mat(rpy):
    """Roll-pitch-yaw (about x, then y, then z, extrinsic) -> matrix Rz Ry Rx."""
    rpy = jnp.asarray(rpy)
    return axis_rot(2, rpy[..., 2]) @ axis_rot(1, rpy[..., 1]) @ axis_rot(0, rpy[..., 0])


def safe_norm(x, axis=-1, keepdims=False, eps=1e-12):
    """Euclidean norm with a finite gradient at zero (double-where)."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    ok = sq > eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_normalize(x, fallback, axis=-1, eps=1e-12):
    """x / |x|, or `fallback` where |x|^2 <= eps; gradient-safe."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    ok = sq > eps
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return jnp.where(ok, x * inv, fallback)


def quat_to_mat_np(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of wxyz quaternions (..., 4), numpy float64 (host-side
    work: I/O, rendering, ray casting). Quaternions are normalised first (zero stays
    zero-safe)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(n > 0, n, 1.0)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
