"""Balance feedback of the state-space controller (thesis 5.4.1.1, eqs. 5.10-5.11).

The feedback moves the target of the swing upper leg so that the swing foot goes where
it brings the centre of mass (COM) back over the centre of pressure (COP):

    d = vartheta_1 (COM - COP) + vartheta_2 (COM_dot - COP_dot)          (eq. 5.11)
    q_d^SUL = slerp(g(t_i)^SUL, orientation(d_perp), vartheta_3)          (eq. 5.10)

Definitions chosen here (the thesis leaves them open):

- COM and its velocity: the mass-weighted mean of the character parts' centres of mass
  and velocities.
- COP: the mean of the contact points of the character's contacts in the `StepInfo` of
  the previous step, weighted by their normal forces; when nothing touches, the stance
  foot's centre of mass. Its velocity is the finite difference of successive COPs (0 at
  the first step); it jumps when a contact is made or lost, as the COP itself does.
- d_perp: d minus its component along the ground normal (the first half-space of the
  environment, +z without one).
- orientation(d_perp): the upper leg's long axis (hip -> knee, straight down in the rest
  pose) pointing from the hip joint to the ground point below the hip (along gravity)
  displaced by d_perp: axis = normalise(d_perp - h u), u the direction against gravity
  and h the hip's height above the ground along it (at least 5 cm). On flat ground u is
  the ground normal; on a slope the leg's neutral direction stays vertical, as the body's
  balance is about gravity, not about the slope. With d = 0 the leg points straight
  down; a COM ahead of the COP swings it forward (it steps towards where the body
  falls).
- slerp: the spherical interpolation of the two long-axis directions (unit vectors); the
  saddle hip has two DOFs, so a leg orientation is its axis (no twist). The state's own
  target g(t_i)^SUL is turned into a world axis with the current pelvis orientation, and
  the blended axis back into the hip's two saddle angles with the same pelvis
  orientation (`saddle_angles`, closed form), so vartheta_3 = 0 gives g(t_i)^SUL
  exactly.
- The saddle hip (Euler "yx"): R_thigh = R_pelvis Ry(a) Rx(b), and its long axis in the
  pelvis frame is Ry(a) Rx(b) (0, 0, -1) = (-sin a cos b, sin b, -cos a cos b).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from physcap_jax.math.rotations import safe_norm, safe_normalize

__all__ = [
    "MIN_HIP_HEIGHT",
    "balance_offset",
    "center_of_mass",
    "center_of_pressure",
    "ground_plane",
    "leg_axis",
    "saddle_angles",
    "saddle_axis",
    "slerp_unit",
    "swing_hip_target",
]

MIN_HIP_HEIGHT = 0.05  # m: the hip height used by `leg_axis` is at least this


def center_of_mass(model, state, nchar: int):
    """COM (3,) and COM velocity (3,) of the first `nchar` bodies (the character)."""
    m = model.body_mass[:nchar]
    w = m / jnp.sum(m)
    return w @ state.xpos[:nchar], w @ state.vel[:nchar]


def center_of_pressure(model, info, nchar: int, fallback, eps: float = 1e-3):
    """Centre of pressure (3,) of the character's contacts and their total normal force
    () (N): contact points (`StepInfo.contact_point`) weighted by `contact_force`;
    `fallback` (3,) when the total force is below `eps` newtons."""
    body = np.asarray(model.topo.slot_body, int)
    mine = jnp.asarray(body < nchar)
    if body.size == 0:
        return jnp.asarray(fallback), jnp.zeros((), fallback.dtype)
    f = jnp.where(mine, info.contact_force, 0.0)
    total = jnp.sum(f)
    some = total > eps
    cop = (f @ info.contact_point) / jnp.where(some, total, 1.0)
    return jnp.where(some, cop, fallback), total


def ground_plane(model):
    """Ground normal (3,) and offset () (points x with n . x = offset lie on it): the
    environment's first half-space, or z = 0 without one."""
    if model.topo.nplane:
        return model.plane_normal[0], model.plane_offset[0]
    dtype = model.dt.dtype
    return jnp.array([0.0, 0.0, 1.0], dtype), jnp.zeros((), dtype)


def balance_offset(vartheta, com, com_vel, cop, cop_vel, normal):
    """d (3,) of eq. (5.11) and d_perp (3,), its projection onto the ground plane.

    vartheta: (3,) (only the first two are used here)."""
    d = vartheta[0] * (com - cop) + vartheta[1] * (com_vel - cop_vel)  # thesis eq. (5.11)
    return d, d - jnp.dot(d, normal) * normal


def leg_axis(d_perp, hip, normal, offset, up=None):
    """orientation(d_perp) of eq. (5.10) as a unit world axis (3,): from the hip joint
    `hip` (3,) to the ground point below it displaced by d_perp (module docstring).
    "Below" is along -`up` (the direction against gravity; default the ground normal):
    the point of the ground plane straight under the hip in the sense of gravity, so a
    tilted ground does not tilt the leg's neutral direction."""
    up = normal if up is None else up
    cos = jnp.maximum(jnp.dot(up, normal), 0.1)  # grounds steeper than 84 deg: clipped
    h = jnp.maximum((jnp.dot(hip, normal) - offset) / cos, MIN_HIP_HEIGHT)
    return safe_normalize(d_perp - h * up, -up)


def slerp_unit(a, b, t):
    """Spherical linear interpolation of unit vectors a, b (3,) by t: a at 0, b at 1
    (normalised linear interpolation where they are nearly parallel)."""
    c = jnp.clip(jnp.dot(a, b), -1.0, 1.0)
    s = safe_norm(jnp.cross(a, b))
    omega = jnp.arctan2(s, c)
    small = s < 1e-6
    sin_o = jnp.where(small, 1.0, jnp.sin(omega))
    wa = jnp.where(small, 1.0 - t, jnp.sin((1.0 - t) * omega) / sin_o)
    wb = jnp.where(small, t, jnp.sin(t * omega) / sin_o)
    return safe_normalize(wa * a + wb * b, a)


def saddle_axis(angles):
    """Long axis (..., 3) of a "yx" saddle child in its parent's frame, Ry(a) Rx(b) (0, 0,
    -1), for angles (..., 2) = (a, b)."""
    a, b = angles[..., 0], angles[..., 1]
    cb = jnp.cos(b)
    return jnp.stack([-jnp.sin(a) * cb, jnp.sin(b), -jnp.cos(a) * cb], -1)


def saddle_angles(axis):
    """Inverse of `saddle_axis`: the angles (..., 2) (a in (-pi, pi], b in [-pi/2,
    pi/2]) whose long axis is the unit vector `axis` (..., 3) (parent frame)."""
    ux, uy, uz = axis[..., 0], axis[..., 1], axis[..., 2]
    a = jnp.arctan2(-ux, -uz)
    b = jnp.arctan2(uy, safe_norm(jnp.stack([ux, uz], -1)))
    return jnp.stack([a, b], -1)


def swing_hip_target(hip_target, pelvis_mat, d_perp, hip, normal, offset, weight,
                     up=None):
    """The swing hip's saddle targets (2,) of eq. (5.10).

    Args:
        hip_target: (2,) the state's own hip angles g(t_i)^SUL.
        pelvis_mat: (3, 3) current world rotation of the pelvis.
        d_perp: (3,) the balance offset on the ground plane (`balance_offset`).
        hip: (3,) world position of the swing hip joint.
        normal, offset: the ground plane (`ground_plane`).
        weight: () vartheta_3, the slerp weight of the feedback orientation.
        up: (3,) the direction against gravity (`leg_axis`; default the ground normal).
    """
    own = pelvis_mat @ saddle_axis(hip_target)
    fb = leg_axis(d_perp, hip, normal, offset, up)
    axis = slerp_unit(own, fb, weight)  # thesis eq. (5.10)
    return saddle_angles(pelvis_mat.T @ axis)
