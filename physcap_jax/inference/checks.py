"""Early rejection of invalid states (thesis 4.2.1): a pose is invalid if it penetrates
the environment or the body itself, or breaks joint limits.

Checked on the pose q by forward kinematics, for every particle at once:

- environment: every collision candidate of the simulator (box corners, capsule and
  sphere centres with their radii; `sim.collision.collide_bodies`) deeper than
  `penetration` (m) below the surfaces of the world;
- self-penetration: the capsule pairs of non-adjacent parts that the simulator's
  self-collision uses (vondrak18: 22 pairs, `SolverOptions(self_collision=True)`) closer
  than the sum of their radii minus `penetration`;
- joint limits: an angular DOF more than `limit_slack` (rad) outside its range.

The tolerances allow what the simulator itself leaves (standing contacts sink about a
millimetre, impacts a centimetre or so; the limit projection corrects at most 0.2 rad per
step): a physically simulated particle is not rejected for the solver's residual.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import BodyModel
from physcap_jax.sim.collision import collide_bodies, segment_points
from physcap_jax.sim.model import Model, SolverOptions, build_model

__all__ = ["ValidityCheck", "validity_check", "valid_poses"]


@dataclass(frozen=True, eq=False)
class ValidityCheck:
    """Static tables of the check (see module docstring)."""

    model: Model
    kin: Kinematics
    pair_parts: np.ndarray  # (npair, 2)
    pair_seg: np.ndarray  # (npair, 2, 2, 3) segment ends in the parts' frames
    pair_radius: np.ndarray  # (npair, 2)
    limits: np.ndarray  # (nang, 2)
    nchar: int
    penetration: float
    limit_slack: float
    self_collision: bool


def validity_check(model: Model, body: BodyModel, environment=None, penetration: float = 0.03,
                   limit_slack: float = 0.05, self_collision: bool = True) -> ValidityCheck:
    """The check for a world `model` of `body` (the self-collision pairs come from a model
    of the same body built with self-collision on)."""
    if self_collision:
        sc, _ = build_model(body, environment, options=SolverOptions(self_collision=True))
        pairs = np.asarray(sc.topo.self_pairs, int).reshape(-1, 2)
        seg = np.asarray(sc.self_seg)
        rad = np.asarray(sc.self_radius)
    else:
        pairs, seg, rad = np.zeros((0, 2), int), np.zeros((0, 2, 2, 3)), np.zeros((0, 2))
    return ValidityCheck(model, Kinematics(body), pairs, seg, rad, np.asarray(model.dof_limits),
                         len(body.parts), float(penetration), float(limit_slack),
                         bool(self_collision) and len(pairs) > 0)


def _valid_one(check: ValidityCheck, q):
    pos, mats = check.kin.forward_mats(q)
    n = check.nchar
    nb = check.model.topo.nbody
    if nb > n:  # free objects of the world: not part of the pose, leave them far away
        pos = jnp.concatenate([pos, jnp.full((nb - n, 3), 1e3, pos.dtype)])
        mats = jnp.concatenate([mats, jnp.broadcast_to(jnp.eye(3, dtype=pos.dtype),
                                                       (nb - n, 3, 3))])
    con = collide_bodies(check.model, pos, mats)
    char = np.asarray(check.model.topo.cp_body) < n
    ok = jnp.all(jnp.where(char, con.dist, 0.0) > -check.penetration)
    ang = q[6:]
    lim = jnp.asarray(check.limits, q.dtype)
    ok = ok & jnp.all(ang >= lim[:, 0] - check.limit_slack) & jnp.all(
        ang <= lim[:, 1] + check.limit_slack)
    if check.self_collision:
        pa, pb = check.pair_parts[:, 0], check.pair_parts[:, 1]
        seg = jnp.asarray(check.pair_seg, q.dtype)
        ea = pos[pa][:, None] + jnp.einsum("nij,nkj->nki", mats[pa], seg[:, 0])
        eb = pos[pb][:, None] + jnp.einsum("nij,nkj->nki", mats[pb], seg[:, 1])
        ca, cb = segment_points(ea[:, 0], ea[:, 1], eb[:, 0], eb[:, 1])
        d = jnp.linalg.norm(ca - cb, axis=-1) - jnp.sum(jnp.asarray(check.pair_radius,
                                                                     q.dtype), -1)
        ok = ok & jnp.all(d > -check.penetration)
    return ok & jnp.all(jnp.isfinite(q))


def valid_poses(check: ValidityCheck, q):
    """(P,) True where the pose q (P, ndof) is valid (module docstring)."""
    return jax.vmap(lambda x: _valid_one(check, x))(q)
