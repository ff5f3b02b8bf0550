"""Constraint rows: one uniform representation for joints, limits, motors and contacts.

A row acts on two bodies (bx, by; index nbody = the static world), has a 1x6 Jacobian per
body ([linear, angular], world frame), a right-hand side `rhs` (the requested value of
J v after the step, thesis eqs. 3.103 and 3.105 with stabilisation), a softness `cfm`
(thesis 3.2.2.6: the diagonal of A^s = A + S, eq. 3.75) and bounds lo <= lambda <= hi on
the impulse; friction rows get their bounds +-mu lambda_n from their normal row during the
solve (3.4.4). All rows are velocity-level (impulses), the thesis' preferred formulation
(footnote 5 of 3.7): the solver never special-cases a kind of row (docs/design.md, "One
row type").

Flat order (`sim.model.Topology`): articulation rows (thesis 3.3.2), one limit row per
angular DOF (3.5.2), one motor row per angular DOF (3.6.1), three rows per contact slot
(3.4.2-3.4.4), three per self-collision pair, three per object contact slot (free objects
against the character and each other, `SolverOptions(object_contacts=True)`) and, in a
model built with `SolverOptions(root_motor=True)`, three root-orientation rows (thesis
eq. 5.7).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.math.rotations import (
    quat_conj,
    quat_mul,
    quat_to_mat,
    quat_to_rotvec,
    safe_normalize,
)
from physcap_jax.sim.collision import (
    box_corners,
    box_pair_normal,
    collide_bodies,
    facing_edges,
    point_box_distance,
    segment_box_points,
    segment_points,
)
from physcap_jax.sim.model import dof_axes, joint_angles
from physcap_jax.sim.projection import limit_correction

__all__ = [
    "BOX_PAIR_BIAS",
    "FACE_MARGIN",
    "INF",
    "Rows",
    "build_rows",
    "closest_segment_points",
    "contact_rows",
    "contact_slots",
    "joint_rows",
    "limit_rows",
    "motor_rows",
    "object_contacts",
    "object_rows",
    "root_rows",
    "select_contacts",
    "self_rows",
]

INF = 1e10  # the bound of an unbounded row


class Rows(eqx.Module):
    """Flat constraint rows (R = topo.nrows)."""

    jx: jax.Array  # (R, 6)
    jy: jax.Array  # (R, 6)
    rhs: jax.Array  # (R,) velocity target of the real velocities
    prhs: jax.Array  # (R,) position-error correction (split impulse, pseudo velocities)
    plo: jax.Array  # (R,) bounds of the pseudo impulses
    phi: jax.Array  # (R,)
    cfm: jax.Array  # (R,)
    lo: jax.Array  # (R,)
    hi: jax.Array  # (R,)
    mu: jax.Array  # (R,) friction coefficient of friction rows (0 elsewhere)


def _friction_direction(vt, n):
    """First friction direction: along the tangential sliding velocity `vt` (so sliding
    friction opposes the motion exactly), a fixed tangent of `n` when not sliding.

    A constant for automatic differentiation (`jax.lax.stop_gradient`): the direction only
    orients the friction pyramid, and its derivative, of size 1/|vt|, is huge for a contact
    at rest; through a standing humanoid's feet it made gradients of a 40-step rollout
    1e3-1e5 times too large (docs/design.md, "Gradients through rollouts")."""
    t1a, _ = _orthonormal(n)
    return jax.lax.stop_gradient(safe_normalize(vt, t1a, eps=1e-8))


def _orthonormal(n):
    """Two unit vectors completing n (..., 3) to a right-handed basis."""
    a = jnp.where(jnp.abs(n[..., :1]) < 0.57, jnp.array([1.0, 0.0, 0.0], n.dtype),
                  jnp.array([0.0, 1.0, 0.0], n.dtype))
    t1 = safe_normalize(jnp.cross(n, a), a)
    t2 = jnp.cross(n, t1)
    return t1, t2


def _matvec(m, v):
    """(n, 3, 3) @ (n, 3) written out (a broadcast sum would be a tiny matrix-product
    kernel of its own on CPU)."""
    return m[:, :, 0] * v[:, None, 0] + m[:, :, 1] * v[:, None, 1] + m[:, :, 2] * v[:, None, 2]


@functools.lru_cache(maxsize=64)
def _joint_row_plan(topo):
    """Static layout of the articulation rows: the joints of each kind, and where each of
    the computed rows (3 point rows per joint, then saddle rows, then hinge rows) goes in
    the flat joint-major order of the topology."""
    nj = topo.njnt
    sad = [j for j in range(nj) if topo.jnt_type[j] == "saddle"]
    hin = [j for j in range(nj) if topo.jnt_type[j] == "hinge"]
    src = []  # flat row -> index into concat([point (3 nj), saddle (ns), hinge (2 nh)])
    for j in range(nj):
        src += [3 * j + k for k in range(3)]
        if j in sad:
            src.append(3 * nj + sad.index(j))
        elif j in hin:
            src += [3 * nj + len(sad) + 2 * hin.index(j) + k for k in range(2)]
    return (np.asarray(topo.jnt_child, int), np.asarray(topo.jnt_parent, int),
            np.asarray(sad, int), np.asarray(hin, int), np.asarray(src, int))


def joint_rows(model, mats, xpos):
    """Articulation rows of every joint (thesis 3.3.2), stabilised with joint_erp (eq.
    3.103); all joints at once (per-joint code made hundreds of tiny kernels per step on
    CPU, docs/performance.md).

    Args:
        model: the Model.
        mats: (nb, 3, 3) world rotations of the bodies.
        xpos: (nb, 3) world CoM positions.

    Returns:
        jx, jy (njrows, 6) and the stabilisation term (njrows,) in the flat joint-major
        order: 3 point rows per joint (eqs. 3.107-3.110), a saddle's perpendicularity row
        (eqs. 3.117-3.118), a hinge's two alignment rows (eqs. 3.121-3.127).
    """
    t = model.topo
    dtype = xpos.dtype
    if not t.njnt:
        z = jnp.zeros((0, 6), dtype)
        return z, z, jnp.zeros((0,), dtype)
    beta = model.joint_erp / model.dt
    chi, par, sad, hin, src = _joint_row_plan(t)
    eye = jnp.eye(3, dtype=dtype)
    mats = jnp.concatenate([mats, eye[None]], 0)  # the static world body, at the origin
    xpos = jnp.concatenate([xpos, jnp.zeros((1, 3), dtype)], 0)
    # thesis: X = child (first), Y = parent (second)
    rc, rp = mats[chi], mats[par]
    rx = _matvec(rc, model.jnt_anchor_c)
    ry = _matvec(rp, model.jnt_anchor_p)
    err = (xpos[par] + ry) - (xpos[chi] + rx)  # C_p = p_Y - p_X (eq. 3.107)
    # point rows along the world axes e_k: J_X = [-e_k, -(r_X x e_k)], J_Y = [e_k, r_Y x e_k]
    e = jnp.broadcast_to(eye, (t.njnt, 3, 3))
    jx = [jnp.concatenate([-e, -jnp.cross(rx[:, None], e)], -1).reshape(-1, 6)]
    jy = [jnp.concatenate([e, jnp.cross(ry[:, None], e)], -1).reshape(-1, 6)]
    rhs = [(-beta * err).reshape(-1)]
    if sad.size or hin.size:
        ux = _matvec(rc, model.jnt_axis_c)
        uy = _matvec(rp, model.jnt_axis_p)
        cr = jnp.cross(ux, uy)
        z = jnp.zeros_like(ux)
    if sad.size:  # eqs. 3.117-3.118
        w = cr[sad]
        jx.append(jnp.concatenate([z[sad], -w], -1))
        jy.append(jnp.concatenate([z[sad], w], -1))
        rhs.append(beta * jnp.sum(ux[sad] * uy[sad], -1))
    if hin.size:  # eqs. 3.121-3.127
        g, h = _orthonormal(ux[hin])
        v = jnp.stack([g, h], 1)  # (nh, 2, 3)
        zz = jnp.zeros_like(v)
        jx.append(jnp.concatenate([zz, -v], -1).reshape(-1, 6))
        jy.append(jnp.concatenate([zz, v], -1).reshape(-1, 6))
        rhs.append((-beta * jnp.sum(v * cr[hin][:, None], -1)).reshape(-1))
    return (jnp.concatenate(jx)[src], jnp.concatenate(jy)[src], jnp.concatenate(rhs)[src])


def _dof_rows(model, state):
    """Per angular DOF (nang): its angle, world dual axis (nang, 3) and the parent and
    child body of its joint (static index arrays)."""
    t = model.topo
    angles = joint_angles(model, state)
    axes = dof_axes(model, state, angles)
    dj = t.dof_joints
    par = np.array([t.jnt_parent[j] for j in dj for _ in range(t.jnt_ndof[j])], int)
    chi = np.array([t.jnt_child[j] for j in dj for _ in range(t.jnt_ndof[j])], int)
    return angles, axes, par, chi


def limit_rows(model, angles, axes):
    """Joint-angle limit rows (thesis 3.5.2, eqs. 3.164-3.165): one one-sided row per DOF,
    on the side of the nearer limit. Speculative: far from the limit the row allows the
    approach that just reaches it in this step (so it is inactive), at or past it the error
    is stabilised (docs/design.md, "Joint limits: rows plus a position projection").

    angles (nang,), axes (nang, 3) world dual axes. Returns jx, jy (nang, 6), rhs, prhs
    (nang,)."""
    dt = model.dt
    lo_lim, hi_lim = model.dof_limits[:, 0], model.dof_limits[:, 1]
    c_lo = angles - lo_lim  # eq. 3.164
    c_hi = hi_lim - angles  # eq. 3.165
    # angles lie in (-pi, pi]: one past a limit can be nearer the other limit round the
    # circle (a knee at 180 degrees is 30 past its 150 limit, not 182 below its -2 one);
    # a violated DOF takes the side and depth the projection measures (d > 0: below lo)
    d = limit_correction(angles, lo_lim, hi_lim, jnp.inf)
    past = d != 0
    use_lo = jnp.where(past, d > 0, c_lo < c_hi)
    c = jnp.where(past, -jnp.abs(d), jnp.where(use_lo, c_lo, c_hi))
    sign = jnp.where(use_lo, 1.0, -1.0)[:, None]
    # rows act on (child, parent): qdot = w . (omega_child - omega_parent)
    jy = jnp.concatenate([jnp.zeros_like(axes), -sign * axes], -1)  # parent
    jx = jnp.concatenate([jnp.zeros_like(axes), sign * axes], -1)  # child
    rhs = jnp.where(c > 0, -c / dt, 0.0)
    prhs = jnp.where(c > 0, 0.0, -model.limit_erp / dt * c)
    return jx, jy, rhs, prhs


def motor_rows(model, angles, axes, ctrl, par, chi):
    """Actuation rows (thesis 3.6.1, eqs. 3.178-3.188): drive each DOF towards
    `ctrl.target`, removing the fraction alpha of the error per step, with softness
    `ctrl.softness` and impulse bounds +-gamma (m_X + m_Y)/2 dt (eqs. 3.186-3.187).

    angles (nang,), axes (nang, 3), par/chi (nang,) body indices. Returns jx, jy (nang,
    6), rhs, cfm, bound (nang,)."""
    dt = model.dt
    c = angles - ctrl.target  # eq. 3.178
    jx = jnp.concatenate([jnp.zeros_like(axes), axes], -1)  # child
    jy = jnp.concatenate([jnp.zeros_like(axes), -axes], -1)  # parent
    rhs = -ctrl.alpha / dt * c
    bound = ctrl.active * ctrl.gamma * 0.5 * (model.body_mass[chi] + model.body_mass[par]) * dt
    return jx, jy, rhs, ctrl.softness / dt, bound


def root_rows(model, state, ctrl):
    """Root-orientation stabilisation rows (thesis eq. 5.7): the root's world angular
    velocity about each world axis removes the fraction `root_alpha` of the orientation
    error q_root (x) q_d^-1 (a rotation vector) per step, with softness `root_softness`
    and impulse bounds +-gamma m_root dt (eq. 3.188 with the world's side counted as the
    root's mass), zero where `root_active` is 0. The rows act on body 0 and the world.

    Returns jx, jy (3, 6), rhs, cfm, bound (3,)."""
    dt = model.dt
    dtype = state.xpos.dtype
    err = quat_to_rotvec(quat_mul(state.xquat[0], quat_conj(ctrl.root_target)))
    eye = jnp.eye(3, dtype=dtype)
    jx = jnp.concatenate([jnp.zeros((3, 3), dtype), eye], -1)
    jy = jnp.zeros((3, 6), dtype)
    rhs = -ctrl.root_alpha / dt * err
    cfm = jnp.full((3,), 1.0, dtype) * ctrl.root_softness / dt
    bound = jnp.full((3,), 1.0, dtype) * (ctrl.root_active * ctrl.gamma * model.body_mass[0]
                                          * dt)
    return jx, jy, rhs, cfm, bound


def contact_slots(topo, dist):
    """Candidate index of every contact slot (ncp,): all candidates of a capsule or sphere,
    the `keep` deepest corners of a box (in corner order, so a resting box keeps its slots
    and their warm-start impulses from step to step). Boxes of the same size class are
    selected with one top_k."""
    if not topo.cp_groups:
        return jnp.zeros((0,), int)
    fixed, picked = [], {}  # picked: (n, keep) -> list of (group index, candidates)
    for g, (cand, keep) in enumerate(topo.cp_groups):
        if keep == len(cand):
            fixed.append((g, cand))
        else:
            picked.setdefault((len(cand), keep), []).append((g, cand))
    pieces, where = [], {}  # where: group index -> (piece, row)
    if fixed:
        pieces.append(jnp.asarray([c for _, cand in fixed for c in cand], int))
        off = 0
        for g, cand in fixed:
            where[g] = (0, off, len(cand))
            off += len(cand)
    for (_, keep), groups in picked.items():
        idx = np.asarray([cand for _, cand in groups], int)  # (G, n)
        _, top = jax.lax.top_k(-dist[idx], keep)
        pieces.append(jnp.take_along_axis(jnp.asarray(idx), jnp.sort(top, -1), 1).reshape(-1))
        for row, (g, _) in enumerate(groups):
            where[g] = (len(pieces) - 1, row * keep, keep)
    starts = np.cumsum([0] + [int(p.shape[0]) for p in pieces])
    order = np.concatenate([starts[where[g][0]] + where[g][1] + np.arange(where[g][2])
                            for g in range(len(topo.cp_groups))])
    return jnp.concatenate(pieces)[order]


def select_contacts(con, sel):
    """The contacts of the slots `sel` (ncp,) (indices into the candidates)."""
    return jax.tree_util.tree_map(lambda a: a[sel], con)


def contact_rows(model, state, vel, angvel, mats):
    """Contact rows (thesis 3.4.2-3.4.4): normal with restitution (eq. 3.141), two friction
    rows.

    The first friction direction follows the tangential sliding velocity when there is one
    (so sliding friction opposes the motion exactly, as Coulomb's law asks), otherwise a
    fixed basis of the normal. Every candidate is tested against the environment; the rows
    go to the contact slots (`contact_slots`). Returns jx (ncp, 3, 6), rhs, prhs (ncp, 3),
    the slots' Contacts and their normal approach speeds vn (ncp,).
    """
    t = model.topo
    dt = model.dt
    con = collide_bodies(model, state.xpos, mats)  # capsule middles slide (sim.collision)
    if t.ncp != t.ncand:
        con = select_contacts(con, contact_slots(t, con.dist))
    cpb = np.asarray(t.slot_body, int)
    n = con.normal
    r = con.point - state.xpos[cpb]
    vp = vel[cpb] + jnp.cross(angvel[cpb], r)
    vn = jnp.sum(vp * n, -1)
    vt = vp - vn[:, None] * n
    t1 = _friction_direction(vt, n)
    t2 = jnp.cross(n, t1)
    rows = []
    for d in (n, t1, t2):
        rows.append(jnp.concatenate([d, jnp.cross(r, d)], -1))
    dist = con.dist
    spec = jnp.where(dist > 0, -dist / dt, 0.0)
    prhs_n = jnp.where(dist > 0, 0.0, -model.contact_erp / dt * dist)
    # restitution (eq. 3.141): reverse the approach speed on touching contacts
    touching = dist < jnp.maximum(-vn, 0.0) * dt + 1e-3
    bounce = jnp.where(touching & (vn < -0.1), -con.restitution * vn, -INF)
    rhs_n = jnp.maximum(spec, bounce)
    jx = jnp.stack(rows, 1)  # (ncp, 3, 6)
    z = jnp.zeros_like(vn)
    rhs = jnp.stack([rhs_n, z, z], 1)
    prhs = jnp.stack([prhs_n, z, z], 1)
    return jx, rhs, prhs, con, vn


def closest_segment_points(p1, q1, p2, q2, eps=1e-9):
    """Closest points of segments [p1, q1] and [p2, q2] (..., 3): returns (c1, c2).

    The clamped two-parameter minimisation (Ericson, Real-Time Collision Detection 5.1.9),
    branch-free so it vmaps; both segments must have non-zero length."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = jnp.sum(d1 * d1, -1)
    e = jnp.sum(d2 * d2, -1)
    f = jnp.sum(d2 * r, -1)
    c = jnp.sum(d1 * r, -1)
    b = jnp.sum(d1 * d2, -1)
    den = a * e - b * b
    s = jnp.where(den > eps * a * e, jnp.clip((b * f - c * e) / jnp.maximum(den, eps), 0, 1),
                  0.0)
    t = (b * s + f) / e
    s = jnp.where(t < 0, jnp.clip(-c / a, 0, 1), jnp.where(t > 1, jnp.clip((b - c) / a, 0, 1),
                                                          s))
    t = jnp.clip(t, 0.0, 1.0)
    return p1 + s[..., None] * d1, p2 + t[..., None] * d2


def self_rows(model, state, vel, angvel, mats):
    """Self-collision rows between capsules of non-adjacent parts (X = part A, Y = part B):
    one contact per pair at the closest points of the two segments, a speculative normal
    row and two friction rows bounded by mu lambda_n (the rows of 3.4.2-3.4.4 with a
    second dynamic body). Returns jx, jy (npair, 3, 6), rhs, prhs (npair, 3), dist."""
    t = model.topo
    dt = model.dt
    pa = np.asarray([p[0] for p in t.self_pairs], int)
    pb = np.asarray([p[1] for p in t.self_pairs], int)
    seg = model.self_seg
    wa = state.xpos[pa][:, None] + jnp.einsum("nij,nkj->nki", mats[pa], seg[:, 0])
    wb = state.xpos[pb][:, None] + jnp.einsum("nij,nkj->nki", mats[pb], seg[:, 1])
    ca, cb = closest_segment_points(wa[:, 0], wa[:, 1], wb[:, 0], wb[:, 1])
    diff = ca - cb
    up = jnp.zeros_like(diff).at[:, 2].set(1.0)
    n = safe_normalize(diff, up, eps=1e-9)  # from B towards A
    ra, rb = model.self_radius[:, 0], model.self_radius[:, 1]
    dist = jnp.sum(diff * n, -1) - ra - rb
    xa = ca - ra[:, None] * n - state.xpos[pa]
    xb = cb + rb[:, None] * n - state.xpos[pb]
    vrel = (vel[pa] + jnp.cross(angvel[pa], xa)) - (vel[pb] + jnp.cross(angvel[pb], xb))
    vt = vrel - jnp.sum(vrel * n, -1)[:, None] * n
    t1 = _friction_direction(vt, n)
    t2 = jnp.cross(n, t1)
    jx = jnp.stack([jnp.concatenate([d, jnp.cross(xa, d)], -1) for d in (n, t1, t2)], 1)
    jy = jnp.stack([jnp.concatenate([-d, -jnp.cross(xb, d)], -1) for d in (n, t1, t2)], 1)
    z = jnp.zeros_like(dist)
    rhs = jnp.stack([jnp.where(dist > 0, -dist / dt, 0.0), z, z], 1)
    prhs = jnp.stack([jnp.where(dist > 0, 0.0, -model.contact_erp / dt * dist), z, z], 1)
    return jx, jy, rhs, prhs, dist


@functools.lru_cache(maxsize=64)
def _obj_plan(topo):
    """Static index plan of the object contacts: the pairs of each kind ("bb" pairs
    grouped by their number of slots), and where each computed slot (the "ss" slots, then
    "pb", "sb", then the kept candidates of each group of "bb" pairs) goes in the flat
    pair-by-pair slot order."""
    pairs = topo.obj_pairs
    kinds = {k: [i for i, p in enumerate(pairs) if p[2] == k] for k in ("ss", "pb", "sb")}
    bb = {}  # slots -> pairs
    for i, p in enumerate(pairs):
        if p[2] == "bb":
            bb.setdefault(p[3], []).append(i)
    pos = {}  # pair -> first index in the concatenated slot order
    off = 0
    for i in kinds["ss"] + kinds["pb"] + kinds["sb"] + [i for v in bb.values() for i in v]:
        pos[i] = off
        off += pairs[i][3]
    src = [pos[i] + j for i, p in enumerate(pairs) for j in range(p[3])]
    bx = np.asarray([p[0] for p in pairs], int)
    by = np.asarray([p[1] for p in pairs], int)
    groups = tuple((keep, np.asarray(v, int)) for keep, v in bb.items())
    return ({k: np.asarray(v, int) for k, v in kinds.items()}, groups, np.asarray(src, int),
            bx, by)


# ranking offsets (m) of the box-pair candidate groups: X's corners, Y's corners, X's
# edge points, Y's edge points
BOX_PAIR_BIAS = (0.0, 1e-3, 2e-3, 2e-3 + 1e-6)
# a point counts as over a box's face within this margin (m) of its edges (`_face_depth`)
FACE_MARGIN = 1e-3


def _face_depth(pts, c, r, h, side):
    """Signed distances (m, k) of the points pts (m, k, 3) of one box to the other box
    (centre c (m, 3), rotation r (m, 3, 3), half extents h (m, 3)), which they lie beside
    in the direction `side` (m, 3) (the pair normal, oriented from the box to the points).

    Where `side` is one of the box's face normals and a point lies over that face (within
    FACE_MARGIN of its edges), the distance is the point's height over the face plane:
    a corner that coincides with an edge or corner of the box (two boxes of one size
    stacked) then still measures its depth, where the signed distance is 0 on the box's
    side faces. Elsewhere it is the signed distance (`point_box_distance`)."""
    m, k = pts.shape[:2]
    rep = lambda a: jnp.repeat(a, k, 0)
    sd, _ = point_box_distance(pts.reshape(-1, 3), rep(c), rep(r), rep(h))
    sd = sd.reshape(m, k)
    local = jnp.einsum("mji,mkj->mki", r, pts - c[:, None, :])  # (m, k, 3)
    sl = jnp.einsum("mji,mj->mi", r, side)  # the direction in the box frame (m, 3)
    axis = jnp.argmax(jnp.abs(sl), -1)
    on_face = jnp.max(jnp.abs(sl), -1) > 1.0 - 1e-6
    tangent = jnp.abs(local) <= h[:, None, :] + FACE_MARGIN  # (m, k, 3)
    over = jnp.all(tangent | (jnp.arange(3) == axis[:, None])[:, None, :], -1)
    height = jnp.sum(local * sl[:, None, :], -1) - jnp.sum(h * jnp.abs(sl), -1)[:, None]
    return jnp.where(on_face[:, None] & over, height, sd)


def _box_pair_slots(cx, rx, hx, cy, ry, hy, n, epts, keep):
    """The `keep` deepest of the 24 contact candidates of box pairs X, Y (centres (m, 3),
    rotations (m, 3, 3), half extents (m, 3); normal n (m, 3) from Y towards X,
    `box_pair_normal`): the 8 corners of each box against the other, then the point of
    each of the 4 edges of each box's face towards the other of least signed distance to
    it (`epts` (8 m, 3): X's edges, then Y's, `segment_box_points` of `facing_edges`; so
    an edge crossing a face or an edge, a plank across a box, is seen), in that order,
    ranked by depth plus `BOX_PAIR_BIAS` per group: a box resting face down holds on the
    corners of one box (not on coinciding corners of both, or edge points on one line,
    which rock it from step to step), and edge points count only where the corners are
    2 mm shallower. All slots of a pair share the normal; a slot's distance is its
    point's signed distance to the other box, or its depth under the other box's face
    (`_face_depth`). Returns n, px, py (m * keep, 3) and dist (m * keep,)."""
    m = cx.shape[0]
    pts_x = jnp.concatenate([box_corners(cx, rx, hx), epts[:4 * m].reshape(m, 4, 3)], 1)
    pts_y = jnp.concatenate([box_corners(cy, ry, hy), epts[4 * m:].reshape(m, 4, 3)], 1)
    dx = _face_depth(pts_x, cy, ry, hy, n)  # X lies on the +n side of Y
    dy = _face_depth(pts_y, cx, rx, hx, -n)
    nn = n[:, None, :]
    # candidate order: X corners, Y corners, X edges, Y edges
    order = lambda a, b: jnp.concatenate([a[:, :8], b[:, :8], a[:, 8:], b[:, 8:]], 1)
    px = order(pts_x, pts_y + dy[..., None] * nn)
    py = order(pts_x - dx[..., None] * nn, pts_y)
    dist = order(dx, dy)
    bias = np.repeat(BOX_PAIR_BIAS, [8, 8, 4, 4])
    rank = jax.lax.stop_gradient(dist + jnp.asarray(bias, dist.dtype))
    if keep == 1:  # (an argmin is several times cheaper than top_k on a CPU)
        top = jnp.argmin(rank, -1)[:, None]
    else:
        top = jnp.sort(jax.lax.top_k(-rank, keep)[1], -1)  # (m, keep)
    pick_pt = lambda a: jnp.take_along_axis(a, top[..., None], 1).reshape(m * keep, 3)
    return (jnp.repeat(n, keep, 0), pick_pt(px), pick_pt(py),
            jnp.take_along_axis(dist, top, 1).reshape(-1))


def object_contacts(model, xpos, mats):
    """The object contact slots (`Topology.obj_pairs`) of bodies at xpos (nb, 3), mats
    (nb, 3, 3): per slot the unit normal n (nobj, 3) from body Y towards body X, the
    contact points on X and on Y (nobj, 3) and the signed distance (nobj,) between the
    two surfaces (negative: penetration), in the flat slot order.

    sphere/capsule pairs ("ss"): the closest points of the two segments (a sphere's is
    its centre) offset by the radii; a sphere against a box ("pb"): its centre's signed
    distance; a capsule against a box ("sb"): the point of X's segment of least signed
    distance to the box (`segment_box_points`); box against box ("bb"): the corners and the
    deepest points of the facing edges of each box against the other with the pair's
    separating-axis normal, the `slots` deepest kept in candidate order (so a resting pair
    keeps its slots and their warm-start impulses; `_box_pair_slots`)."""
    t = model.topo
    kinds, bb_groups, src, bx, by = _obj_plan(t)
    # world geom frames: centre (np, 2, 3), rotation (np, 2, 3, 3)
    body = np.stack([bx, by], 1)
    rb = mats[body]
    centre = xpos[body] + jnp.einsum("psij,psj->psi", rb, model.obj_geom_pos)
    rot = jnp.einsum("psij,psjk->psik", rb, model.obj_geom_rot)
    size = model.obj_geom_size
    out = []  # (n, px, py, dist) per kind

    def segment(i, side):
        """Segment ends (m, 3) of the sphere/capsule geoms on `side` of pairs i."""
        c, ax = centre[i, side], rot[i, side][:, :, 2] * size[i, side, 1:2]
        return c + ax, c - ax

    def against_box(i, pt):
        """Slots of spheres/capsules X of pairs i with their axis points pt (m, 3)."""
        d, n = point_box_distance(pt, centre[i, 1], rot[i, 1], size[i, 1])  # n towards X
        ra = size[i, 0, 0]
        return n, pt - ra[:, None] * n, pt - d[:, None] * n, d - ra

    i = kinds["ss"]
    if i.size:
        ca, cb = segment_points(*segment(i, 0), *segment(i, 1))
        diff = ca - cb
        up = jnp.zeros_like(diff).at[:, 2].set(1.0)
        n = safe_normalize(diff, up, eps=1e-9)  # from Y towards X
        ra, rb_ = size[i, 0, 0], size[i, 1, 0]
        dist = jnp.sum(diff * n, -1) - ra - rb_
        out.append((n, ca - ra[:, None] * n, cb + rb_[:, None] * n, dist))
    if kinds["pb"].size:
        out.append(against_box(kinds["pb"], centre[kinds["pb"], 0]))
    # every segment-box query (capsule segments, box edges) in one search
    queries, normals = [], []
    i = kinds["sb"]
    if i.size:
        queries.append((jnp.stack(segment(i, 0), 1), centre[i, 1], rot[i, 1], size[i, 1]))
    for _, j in bb_groups:
        cx, rx, hx, cy, ry, hy = (centre[j, 0], rot[j, 0], size[j, 0], centre[j, 1],
                                  rot[j, 1], size[j, 1])
        n = box_pair_normal(cx, rx, hx, cy, ry, hy)  # from Y towards X
        normals.append(n)
        ex = facing_edges(cx, rx, hx, -n).reshape(-1, 2, 3)
        ey = facing_edges(cy, ry, hy, n).reshape(-1, 2, 3)
        r4 = lambda a: jnp.repeat(a, 4, 0)
        queries.append((jnp.concatenate([ex, ey], 0), jnp.concatenate([r4(cy), r4(cx)]),
                        jnp.concatenate([r4(ry), r4(rx)]), jnp.concatenate([r4(hy), r4(hx)])))
    if queries:
        counts = np.cumsum([0] + [q[0].shape[0] for q in queries])
        seg, c, r, h = (jnp.concatenate([q[k] for q in queries], 0) for k in range(4))
        found = segment_box_points(seg[:, 0], seg[:, 1], c, r, h)
        found = [found[counts[k]:counts[k + 1]] for k in range(len(queries))]
    if i.size:
        out.append(against_box(i, found.pop(0)))
    for (keep, j), n in zip(bb_groups, normals):
        out.append(_box_pair_slots(centre[j, 0], rot[j, 0], size[j, 0], centre[j, 1],
                                   rot[j, 1], size[j, 1], n, found.pop(0), keep))
    n, px, py, dist = (jnp.concatenate([o[k] for o in out], 0)[src] for k in range(4))
    return n, px, py, dist


def object_rows(model, state, vel, angvel, mats):
    """Object contact rows (X = body X, Y = body Y of each slot, `Topology.obj_pairs`):
    per slot a speculative normal row with restitution (thesis eq. 3.141, the relative
    approach speed reversed on touching contacts) and two friction rows bounded by
    mu lambda_n (3.4.2-3.4.4), as the environment's contact rows but with a second dynamic
    body. Returns jx, jy (nobj, 3, 6), rhs, prhs (nobj, 3), dist (nobj,), the relative
    normal speed vn (nobj,) and the contact points on X (nobj, 3)."""
    t = model.topo
    dt = model.dt
    _, _, _, bx, by = _obj_plan(t)
    slots = np.asarray(t.obj_slot_bodies, int)
    sx, sy = slots[:, 0], slots[:, 1]
    per_pair = np.asarray([p for p, q in enumerate(t.obj_pairs) for _ in range(q[3])], int)
    n, px, py, dist = object_contacts(model, state.xpos, mats)
    xa = px - state.xpos[sx]
    xb = py - state.xpos[sy]
    vrel = (vel[sx] + jnp.cross(angvel[sx], xa)) - (vel[sy] + jnp.cross(angvel[sy], xb))
    vn = jnp.sum(vrel * n, -1)
    vt = vrel - vn[:, None] * n
    t1 = _friction_direction(vt, n)
    t2 = jnp.cross(n, t1)
    jx = jnp.stack([jnp.concatenate([d, jnp.cross(xa, d)], -1) for d in (n, t1, t2)], 1)
    jy = jnp.stack([jnp.concatenate([-d, -jnp.cross(xb, d)], -1) for d in (n, t1, t2)], 1)
    spec = jnp.where(dist > 0, -dist / dt, 0.0)
    prhs_n = jnp.where(dist > 0, 0.0, -model.contact_erp / dt * dist)
    # restitution (eq. 3.141): reverse the relative approach speed on touching contacts
    touching = dist < jnp.maximum(-vn, 0.0) * dt + 1e-3
    e = model.obj_restitution[per_pair]
    bounce = jnp.where(touching & (vn < -0.1), -e * vn, -INF)
    z = jnp.zeros_like(dist)
    rhs = jnp.stack([jnp.maximum(spec, bounce), z, z], 1)
    prhs = jnp.stack([prhs_n, z, z], 1)
    return jx, jy, rhs, prhs, dist, vn, px


def build_rows(model, state, vel, angvel, ctrl):
    """All rows of the current state in the flat layout of `model.topo`.

    Args:
        model, state, ctrl: one world.
        vel, angvel: (nb, 3) predicted velocities (after the external forces).

    Returns:
        (Rows, the contact slots' Contacts, their normal approach speeds vn (ncp,)).
    """
    t = model.topo
    mats = quat_to_mat(state.xquat)
    with jax.named_scope("joint_rows"):
        jjx, jjy, jrhs = joint_rows(model, mats, state.xpos)
    with jax.named_scope("dof_rows"):
        angles, axes, par, chi = _dof_rows(model, state)
    with jax.named_scope("limit_motor_rows"):
        ljx, ljy, lrhs, lprhs = limit_rows(model, angles, axes)
        mjx_, mjy, mrhs, mcfm, mb = motor_rows(model, angles, axes, ctrl, par, chi)
    with jax.named_scope("contact_rows"):
        cjx, crhs, cprhs, con, vn = contact_rows(model, state, vel, angvel, mats)
    ncp = t.ncp
    dtype = state.xpos.dtype
    jx = jnp.concatenate([jjx, ljx, mjx_, cjx.reshape(3 * ncp, 6)], 0)
    jy = jnp.concatenate([jjy, ljy, mjy, jnp.zeros((3 * ncp, 6), dtype)], 0)
    # joint rows: the stabilisation (eq. 3.103) is a position correction
    prhs = jnp.concatenate([jrhs, lprhs, jnp.zeros_like(mrhs), cprhs.reshape(-1)])
    rhs = jnp.concatenate([jnp.zeros_like(jrhs), lrhs, mrhs, crhs.reshape(-1)])
    jcfm = jnp.full(jrhs.shape, 1.0, dtype) * model.joint_cfm / model.dt
    ccfm = jnp.full((3 * ncp,), 1.0, dtype) * model.contact_cfm / model.dt
    cfm = jnp.concatenate([jcfm, jnp.zeros_like(lrhs), mcfm, ccfm])
    big = jnp.full(jrhs.shape, INF, dtype)
    lo = jnp.concatenate([-big, jnp.zeros_like(lrhs), -mb,
                          jnp.zeros(3 * ncp, dtype)])
    # a slot too far to be reached within the step, and without a warm start, is pinned
    # to zero (bounds [0, 0], friction 0), which the CPU kernel skips
    # (SolverOptions.contact_skip). Swept, such a slot nearly always keeps a zero impulse
    # too; not always, since the sweeps do not converge (docs/performance.md). A slot's
    # last impulse may belong to another corner of its box (contact_slots picks the
    # deepest), so a warm-started slot is swept as before
    near = con.dist <= model.contact_skip + model.dt * jnp.maximum(-vn, 0.0)
    if t.warmstart:
        c0 = t.contact_row_start
        near = near | (state.lam[c0:c0 + 3 * ncp:3] != 0.0)
    zc = jnp.zeros_like(con.dist)
    reach = jnp.stack([jnp.where(near, INF, 0.0).astype(dtype), zc, zc], 1).reshape(-1)
    hi = jnp.concatenate([big, jnp.full(lrhs.shape, INF, dtype), mb, reach])
    mu = jnp.concatenate([jnp.zeros(jrhs.shape[0] + 2 * t.nang, dtype),
                          (jnp.where(near, con.friction, 0.0)[:, None]
                           * jnp.array([0.0, 1.0, 1.0], dtype)).reshape(-1)])
    zl = jnp.zeros_like(lrhs)
    plo = jnp.concatenate([-big, zl, zl, jnp.zeros(3 * ncp, dtype)])
    phi = jnp.concatenate([big, zl + INF, zl, reach])
    if t.nself:  # self-collision rows after the environment contacts
        ns = t.nself
        sjx, sjy, srhs, sprhs, _ = self_rows(model, state, vel, angvel, mats)
        tri = lambda a, b, c: jnp.tile(jnp.array([a, b, c], dtype), ns)
        jx = jnp.concatenate([jx, sjx.reshape(3 * ns, 6)], 0)
        jy = jnp.concatenate([jy, sjy.reshape(3 * ns, 6)], 0)
        rhs = jnp.concatenate([rhs, srhs.reshape(-1)])
        prhs = jnp.concatenate([prhs, sprhs.reshape(-1)])
        cfm = jnp.concatenate([cfm, jnp.full((3 * ns,), 1.0, dtype) * model.contact_cfm
                               / model.dt])
        lo = jnp.concatenate([lo, jnp.zeros(3 * ns, dtype)])
        hi = jnp.concatenate([hi, tri(INF, 0.0, 0.0)])
        mu = jnp.concatenate([mu, (model.self_friction[:, None]
                                   * jnp.array([0.0, 1.0, 1.0], dtype)).reshape(-1)])
        plo = jnp.concatenate([plo, jnp.zeros(3 * ns, dtype)])
        phi = jnp.concatenate([phi, tri(INF, 0.0, 0.0)])
    if t.nobj:  # object contact rows after the self-collision rows (Topology.obj_row_start)
        no = t.nobj
        with jax.named_scope("object_rows"):
            ojx, ojy, orhs, oprhs, _, _, _ = object_rows(model, state, vel, angvel, mats)
        tri = lambda a, b, c: jnp.tile(jnp.array([a, b, c], dtype), no)
        per_pair = np.asarray([p for p, q in enumerate(t.obj_pairs) for _ in range(q[3])], int)
        jx = jnp.concatenate([jx, ojx.reshape(3 * no, 6)], 0)
        jy = jnp.concatenate([jy, ojy.reshape(3 * no, 6)], 0)
        rhs = jnp.concatenate([rhs, orhs.reshape(-1)])
        prhs = jnp.concatenate([prhs, oprhs.reshape(-1)])
        cfm = jnp.concatenate([cfm, jnp.full((3 * no,), 1.0, dtype) * model.contact_cfm
                               / model.dt])
        lo = jnp.concatenate([lo, jnp.zeros(3 * no, dtype)])
        hi = jnp.concatenate([hi, tri(INF, 0.0, 0.0)])
        mu = jnp.concatenate([mu, (model.obj_friction[per_pair][:, None]
                                   * jnp.array([0.0, 1.0, 1.0], dtype)).reshape(-1)])
        plo = jnp.concatenate([plo, jnp.zeros(3 * no, dtype)])
        phi = jnp.concatenate([phi, tri(INF, 0.0, 0.0)])
    if t.root_motor:  # root-orientation rows last (Topology.root_row_start)
        rjx, rjy, rrhs, rcfm, rb = root_rows(model, state, ctrl)
        z3 = jnp.zeros((3,), dtype)
        jx = jnp.concatenate([jx, rjx], 0)
        jy = jnp.concatenate([jy, rjy], 0)
        rhs = jnp.concatenate([rhs, rrhs])
        prhs = jnp.concatenate([prhs, z3])
        cfm = jnp.concatenate([cfm, rcfm])
        lo = jnp.concatenate([lo, -rb])
        hi = jnp.concatenate([hi, rb])
        mu = jnp.concatenate([mu, z3])
        plo = jnp.concatenate([plo, z3])
        phi = jnp.concatenate([phi, z3])
    if not t.split_impulse:  # Baumgarte: the correction goes into the real velocities
        rhs = rhs + prhs
        prhs = jnp.zeros_like(prhs)
    return Rows(jx, jy, rhs, prhs, plo, phi, cfm, lo, hi, mu), con, vn
