"""Quaternion (w, x, y, z) and rotation-matrix conversions: one of each, a JAX version
(jit/vmap/grad safe, used inside kernels) and a numpy float64 twin (suffix ``_np``, for
host-side work: file I/O, retargeting, rendering, ray casting) computing the same formula.

Conventions used throughout the package:

- quaternions are wxyz, unit norm; conversions from matrices return ``w >= 0``;
- ``axis_rot(axis, a)`` is the right-handed rotation by ``a`` radians about principal axis
  0, 1, 2 (x, y, z);
- ``euler_to_mat(angles, order)`` is the intrinsic product ``R_order[0](a0) R_order[1](a1)
  ...`` (the joint parameterisation of thesis 3.5.1; BVH channel lists read the same way);
- ``rpy_to_mat((roll, pitch, yaw))`` is ``Rz(yaw) Ry(pitch) Rx(roll)`` (fixed axes, the
  scene-file ``rpy`` of docs/formats.md).

tests/test_rotations.py checks every pair against scipy and jaxlie.

JAX is imported on the first use of a JAX function, so host-side users of the numpy twins
(scene files, BVH/ASF readers) load without it (importing jax.numpy takes seconds).
"""

from __future__ import annotations

import importlib

import numpy as np


class _Lazy:
    """A module imported on first attribute access; attributes are cached on the proxy."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr):
        value = getattr(importlib.import_module(self._name), attr)
        setattr(self, attr, value)
        return value


jnp = _Lazy("jax.numpy")

__all__ = [
    "AXES",
    "axis_parity",
    "axis_rot",
    "axis_rot_np",
    "euler_rate_matrix",
    "euler_to_mat",
    "euler_to_mat_np",
    "mat_to_euler",
    "mat_to_euler_np",
    "mat_to_quat",
    "mat_to_quat_np",
    "quat_conj",
    "quat_mul",
    "quat_to_rotvec",
    "quat_to_mat",
    "quat_to_mat_np",
    "rotate",
    "rpy_to_mat",
    "rpy_to_mat_np",
    "safe_norm",
    "safe_normalize",
    "so3_log_np",
]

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


def axis_parity(i: int, j: int, k: int) -> float:
    """+1 for a cyclic axis order (i, j, k), -1 for an anticyclic one."""
    return 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0


def mat_to_euler(m, order: str):
    """Inverse of `euler_to_mat` for Tait-Bryan orders (3 distinct axes), 2 and 1 axes.

    For two axes (saddle joints) the rotation is assumed to have no component about the
    third axis; for one axis (hinge) the angle about that axis is returned.
    """
    if len(order) == 3:
        i, j, k = (AXES[a] for a in order)
        s = axis_parity(i, j, k)
        sb = jnp.clip(s * m[..., i, k], -1.0, 1.0)
        a = jnp.arctan2(-s * m[..., j, k], m[..., k, k])
        b = jnp.arcsin(sb)
        c = jnp.arctan2(-s * m[..., i, j], m[..., i, i])
        return jnp.stack([a, b, c], -1)
    if len(order) == 2:
        i, j = AXES[order[0]], AXES[order[1]]
        k = 3 - i - j
        s = axis_parity(i, j, k)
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


def quat_to_rotvec(q):
    """Rotation vector (..., 3) (axis times angle in [0, pi]) of unit wxyz quaternions
    (..., 4); the shorter way round (q and -q give the same vector), gradient-safe at the
    identity."""
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)
    u = q[..., 1:]
    s = safe_norm(u, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    # angle / sin(angle / 2) -> 2 at the identity
    ok = s > 1e-6
    scale = jnp.where(ok, angle / jnp.where(ok, s, 1.0), 2.0)
    return u * scale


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


# --------------------------------------------------------------------------- numpy twins


def quat_to_mat_np(q) -> np.ndarray:
    """Numpy twin of `quat_to_mat`: rotation matrices (..., 3, 3) of wxyz quaternions
    (..., 4), float64. Quaternions are normalised first (a zero quaternion stays zero)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(n > 0, n, 1.0)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def mat_to_quat_np(m) -> np.ndarray:
    """Numpy twin of `mat_to_quat`: unit wxyz quaternions (..., 4) with w >= 0 of rotation
    matrices (..., 3, 3), float64 (Shepperd: the largest of the four denominators)."""
    m = np.asarray(m, float)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    cand = np.stack([1 + tr, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                     1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
                     1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1)
    k = np.argmax(cand, -1)
    s = 0.5 / np.sqrt(np.maximum(cand[np.arange(len(k)), k], 1e-12))

    def d(i, j):
        return m[:, i, j] - m[:, j, i]

    def a(i, j):
        return m[:, i, j] + m[:, j, i]

    opts = [np.stack([0.25 / s, d(2, 1) * s, d(0, 2) * s, d(1, 0) * s], -1),
            np.stack([d(2, 1) * s, 0.25 / s, a(0, 1) * s, a(0, 2) * s], -1),
            np.stack([d(0, 2) * s, a(0, 1) * s, 0.25 / s, a(1, 2) * s], -1),
            np.stack([d(1, 0) * s, a(0, 2) * s, a(1, 2) * s, 0.25 / s], -1)]
    q = np.choose(k[:, None], opts)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(shape + (4,))


def axis_rot_np(axis: int, angle) -> np.ndarray:
    """Numpy twin of `axis_rot`: rotations (..., 3, 3) about principal axis 0, 1, 2 by
    ``angle`` (...) radians, float64."""
    c, s = np.cos(angle), np.sin(angle)
    r = np.zeros(np.shape(angle) + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r[..., axis, axis] = 1.0
    r[..., i, i] = c
    r[..., j, j] = c
    r[..., i, j] = -s
    r[..., j, i] = s
    return r


def euler_to_mat_np(angles, order: str) -> np.ndarray:
    """Numpy twin of `euler_to_mat`: R = R_{order[0]}(a0) R_{order[1]}(a1) ... (intrinsic)
    for angles (..., len(order)) radians, order of 1-3 lower-case axes, float64."""
    angles = np.asarray(angles, float)
    r = None
    for k, ax in enumerate(order):
        rk = axis_rot_np(AXES[ax], angles[..., k])
        r = rk if r is None else r @ rk
    return r


def mat_to_euler_np(m, order: str) -> np.ndarray:
    """Numpy twin of `mat_to_euler`: angles (..., len(order)) of matrices (..., 3, 3)."""
    m = np.asarray(m, float)
    if len(order) == 3:
        i, j, k = (AXES[a] for a in order)
        s = axis_parity(i, j, k)
        sb = np.clip(s * m[..., i, k], -1.0, 1.0)
        a = np.arctan2(-s * m[..., j, k], m[..., k, k])
        b = np.arcsin(sb)
        c = np.arctan2(-s * m[..., i, j], m[..., i, i])
        return np.stack([a, b, c], -1)
    if len(order) == 2:
        i, j = AXES[order[0]], AXES[order[1]]
        k = 3 - i - j
        s = axis_parity(i, j, k)
        a = np.arctan2(s * m[..., k, j], m[..., j, j])
        b = np.arctan2(s * m[..., i, k], m[..., i, i])
        return np.stack([a, b], -1)
    i = AXES[order[0]]
    j, k = (i + 1) % 3, (i + 2) % 3
    return np.arctan2(m[..., k, j], m[..., j, j])[..., None]


def rpy_to_mat_np(rpy) -> np.ndarray:
    """Numpy twin of `rpy_to_mat`: Rz(yaw) Ry(pitch) Rx(roll) of rpy (..., 3) radians."""
    rpy = np.asarray(rpy, float)
    return axis_rot_np(2, rpy[..., 2]) @ axis_rot_np(1, rpy[..., 1]) @ axis_rot_np(0, rpy[..., 0])


def so3_log_np(r) -> np.ndarray:
    """Rotation vectors (..., 3) (axis times angle in [0, pi]) of rotation matrices
    (..., 3, 3), the SO(3) logarithm; float64. The axis comes from the antisymmetric part,
    so it loses accuracy as the angle approaches pi (used for frame-to-frame increments)."""
    r = np.asarray(r, float)
    tr = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(tr)
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                  r[..., 1, 0] - r[..., 0, 1]], -1)
    s = np.sin(ang)
    fac = np.where(s > 1e-8, ang / np.where(s > 1e-8, 2 * s, 1.0), 0.5)
    return v * fac[..., None]
