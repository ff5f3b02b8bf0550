"""Collision of fixed contact candidate points against the static environment (thesis 3.4.1).

Every body carries a fixed set of candidate points with radii (box: its 8 corners with
radius 0; capsule: both cap centres and the segment midpoint with the capsule radius;
sphere: its centre). Each candidate is tested against every half-space (level or tilted
ground) and every static box, and keeps the closest surface: one contact per candidate,
so the number of contact rows is fixed by the body, not by the scene.

A capsule's middle candidate slides (docs/physics_collision.md): against each static box
it sits at the point of the capsule's segment closest to that box (a golden-section
search of the convex signed distance along the segment), so a box edge between the caps
is seen; against half-spaces it stays at the midpoint (a segment's distance to a plane is
linear, so the two cap centres already hold its minimum).

Contacts between two dynamic bodies (free objects against character parts and against
each other, `SolverOptions.object_contacts`) use pairwise geometry, one pair of geoms per
entry (`segment_points`, `segment_box_points`, `box_corners`, `facing_edges`,
`box_pair_normal`, `point_box_distance`): sphere/capsule against sphere/capsule at the
closest points of their segments, sphere/capsule against a box at the point of the segment
of least signed distance to the box, box against box at the corners of each box and the
deepest points of the edges of its face towards the other box, with one normal per pair
from the separating axis test (docs/physics_collision.md, "Contacts between dynamic
bodies").
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.math.rotations import safe_norm, safe_normalize

__all__ = [
    "BOX_EDGES",
    "BOX_SIGNS",
    "SEARCH_LEVELS",
    "SEARCH_POINTS",
    "SLIDE_ITERS",
    "SLIDE_TIE",
    "Contacts",
    "FACE_EDGES",
    "box_corners",
    "box_edges",
    "box_pair_normal",
    "candidate_geometry",
    "collide",
    "collide_bodies",
    "facing_edges",
    "point_box_distance",
    "segment_box_closest",
    "segment_box_points",
    "segment_points",
]


class Contacts(eqx.Module):
    """Per candidate: signed distance, world normal (from the surface to the body), world
    contact point on the body surface, combined friction and restitution."""

    dist: jax.Array
    normal: jax.Array
    point: jax.Array
    friction: jax.Array
    restitution: jax.Array


SLIDE_ITERS = 24  # golden-section steps: the bracket shrinks to 0.618^24 ~ 1e-5 of the segment
SLIDE_TIE = 1e-5  # m: tie-break towards the segment middle where the distance is flat
_GOLD = 0.5 * (5.0 ** 0.5 - 1.0)


def _box_distance(centres, box_center, box_rot, box_half):
    """Signed distance and outward normal from candidate centres to boxes (k, ...).

    centres: (n, 3), every centre against every box, or (n, k, 3), centre [i, j] against
    box j. Returns (n, k) distances and (n, k, 3) normals.
    """
    pts = centres[:, None, :] if centres.ndim == 2 else centres
    local = jnp.einsum("kji,nkj->nki", box_rot, pts - box_center[None])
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


def segment_box_closest(a, b, box_center, box_rot, box_half, iters=SLIDE_ITERS):
    """Points of segments [a, b] (m, 3) of least signed distance to boxes (k, ...).

    The signed distance of a convex set is convex, so along the segment parameter it has
    one minimum: a golden-section search of `iters` steps (fixed length, branch-free) plus
    both ends brackets it to 0.618^iters of the segment; a tie-break of at most SLIDE_TIE/4
    picks the point nearest the middle where the distance is flat (a segment parallel to
    a face). The parameter carries no gradient: the distance at the returned points has the
    gradient of the minimum (envelope theorem). Returns (m, k, 3) world points.
    """
    sa, sb = jax.lax.stop_gradient(a), jax.lax.stop_gradient(b)
    rot = jax.lax.stop_gradient(box_rot)
    la = jnp.einsum("kji,mkj->mki", rot, sa[:, None, :] - jax.lax.stop_gradient(box_center)[None])
    ld = jnp.einsum("kji,mj->mki", rot, sb - sa)
    half = jnp.broadcast_to(jax.lax.stop_gradient(box_half)[None], la.shape)
    # per axis (m, k) arrays: elementwise work vectorises better than reductions over 3
    la, ld, half = ([x[..., i] for i in range(3)] for x in (la, ld, half))

    def f(t):  # (m, k) -> signed distance plus tie-break
        q = [jnp.abs(la[i] + t * ld[i]) - half[i] for i in range(3)]
        out = jnp.sqrt(sum(jnp.maximum(qi, 0.0) ** 2 for qi in q))
        inner = jnp.minimum(jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)
        return out + inner + SLIDE_TIE * (t - 0.5) ** 2

    def shrink(_, c):
        lo, hi, x1, x2, f1, f2 = c
        left = f1 < f2  # the minimum is in [lo, x2]
        hi = jnp.where(left, x2, hi)
        lo = jnp.where(left, lo, x1)
        xn = jnp.where(left, hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo))
        fn = f(xn)
        return (lo, hi, jnp.where(left, xn, x2), jnp.where(left, x1, xn),
                jnp.where(left, fn, f2), jnp.where(left, f1, fn))

    zero = jnp.zeros_like(la[0])
    x1, x2 = zero + (1.0 - _GOLD), zero + _GOLD
    # a loop, not unrolled: XLA fuses an unrolled chain of this into a program that takes
    # minutes to compile
    _, _, x1, x2, f1, f2 = jax.lax.fori_loop(0, iters, shrink,
                                             (zero, zero + 1.0, x1, x2, f(x1), f(x2)))
    ts = jnp.stack([x1, x2, zero, zero + 1.0], -1)
    fs = jnp.stack([f1, f2, f(zero), f(zero + 1.0)], -1)
    t = jnp.take_along_axis(ts, jnp.argmin(fs, -1)[..., None], -1)  # (m, k, 1)
    return a[:, None, :] + t * (b - a)[:, None, :]


def candidate_geometry(model, xpos, mats):
    """World candidate centres (ncand, 3) (the fixed points: a sliding candidate's is its
    capsule's midpoint) and world segment ends (nslide, 2, 3) of the sliding candidates
    `model.cp_slide`, from body positions (nb, 3) and rotation matrices (nb, 3, 3)."""
    cand_body = np.asarray(model.topo.cp_body, int)
    centres = xpos[cand_body] + jnp.einsum("nij,nj->ni", mats[cand_body], model.cp_local)
    sb = cand_body[np.asarray(model.cp_slide, int)]
    seg = xpos[sb][:, None, :] + jnp.einsum("nij,nkj->nki", mats[sb], model.cp_seg)
    return centres, seg


def collide_bodies(model, xpos, mats):
    """Contacts of every candidate (fixed and sliding) of the bodies at xpos (nb, 3), mats
    (nb, 3, 3) (thesis 3.4.1): `collide` of `candidate_geometry`."""
    return collide(model, *candidate_geometry(model, xpos, mats))


def collide(model, centres, seg=None):
    """Contacts of candidate centres (ncand, 3) (world) with the environment.

    seg: world segment ends (nslide, 2, 3) of the sliding candidates `model.cp_slide`
    (`candidate_geometry`); against static boxes those candidates use their segment's
    closest point instead of their centre. None: every candidate is a fixed point.
    Returns per-candidate Contacts (ncand,): the closest surface of each."""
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
    surf_centre = None  # (n, surfaces, 3) where a sliding candidate moves
    if n_bx:
        d, nrm = _box_distance(centres, model.box_center, model.box_rot, model.box_half)
        if seg is not None and seg.shape[0]:
            idx = np.asarray(model.cp_slide, int)
            pts = segment_box_closest(seg[:, 0], seg[:, 1], model.box_center, model.box_rot,
                                      model.box_half)
            ds, ns = _box_distance(pts, model.box_center, model.box_rot, model.box_half)
            d, nrm = d.at[idx].set(ds), nrm.at[idx].set(ns)
            bc = jnp.broadcast_to(centres[:, None, :], d.shape + (3,)).at[idx].set(pts)
            surf_centre = jnp.concatenate(
                [jnp.broadcast_to(centres[:, None, :], (d.shape[0], n_pl, 3)), bc], 1)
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
    if surf_centre is not None:
        centres = jnp.take_along_axis(surf_centre, k[:, None, None], 1)[:, 0]
    point = centres - r[:, None] * normal
    return Contacts(dist, normal, point, friction, restitution)


# ----------------------------------------------------------------------------------------
# pairwise geometry of two dynamic bodies (object contacts)

# the 8 corner sign patterns of a box, in the order of the box candidates of sim.model
BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)
                      for sz in (-1.0, 1.0)])


def segment_points(p1, q1, p2, q2, eps=1e-12):
    """Closest points of segments [p1, q1] and [p2, q2] (m, 3), either of which may have
    zero length (a sphere's centre): returns (c1, c2) (m, 3).

    The clamped two-parameter minimisation of Ericson (Real-Time Collision Detection
    5.1.9) with its degenerate cases (a point against a segment, two points), branch-free
    and with guarded divisions so that it vmaps and differentiates."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = jnp.sum(d1 * d1, -1)
    e = jnp.sum(d2 * d2, -1)
    f = jnp.sum(d2 * r, -1)
    c = jnp.sum(d1 * r, -1)
    b = jnp.sum(d1 * d2, -1)
    a_ok, e_ok = a > eps, e > eps
    a_s = jnp.where(a_ok, a, 1.0)
    e_s = jnp.where(e_ok, e, 1.0)
    den = a * e - b * b
    par = den > 1e-9 * a_s * e_s  # not parallel (and both proper segments)
    s = jnp.where(par, jnp.clip((b * f - c * e) / jnp.where(par, den, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_s
    s = jnp.where(t < 0, jnp.clip(-c / a_s, 0.0, 1.0),
                  jnp.where(t > 1, jnp.clip((b - c) / a_s, 0.0, 1.0), s))
    t = jnp.clip(t, 0.0, 1.0)
    # segment 2 a point: t = 0, s its projection; segment 1 a point: s = 0
    s = jnp.where(e_ok, s, jnp.clip(-c / a_s, 0.0, 1.0))
    t = jnp.where(e_ok, t, 0.0)
    t = jnp.where(a_ok, t, jnp.clip(f / e_s, 0.0, 1.0))
    s = jnp.where(a_ok, s, 0.0)
    return p1 + s[..., None] * d1, p2 + t[..., None] * d2


def point_box_distance(pts, center, rot, half):
    """Signed distance (m,) and outward unit normal (m, 3) of points pts (m, 3) to boxes
    (centre (m, 3), rotation box -> world (m, 3, 3), half extents (m, 3)), point i against
    box i (`_box_distance` pairwise)."""
    d, n = _box_distance(pts[None], center, rot, half)
    return d[0], n[0]


# the search of `segment_box_points`: levels of a grid of SEARCH_POINTS intervals, each
# level's grid spanning two intervals of the last around its best point
SEARCH_LEVELS = 3
SEARCH_POINTS = 16


def segment_box_points(a, b, center, rot, half):
    """Point of segment [a, b] (m, 3) of least signed distance to box i (centre (m, 3),
    rotation box -> world (m, 3, 3), half extents (m, 3)), segment i against box i.

    The signed distance of a convex set is convex along the segment, so a grid search
    that narrows to the two grid intervals around its best point keeps the minimum in its
    bracket: SEARCH_LEVELS levels of SEARCH_POINTS intervals leave a final spacing of
    16^-1 8^-2 = 1/1024 of the segment (the distance is within half that times the segment
    length of its minimum; exact where the distance is flat or smooth at the minimum). All
    grids are evaluated at once per level, without a loop: unlike the golden-section loop
    of `segment_box_closest` (used against static boxes) it adds next to nothing to the
    compile time of a batched rollout. The tie-break of `segment_box_closest` picks the
    point nearest the middle where the distance is flat; a zero-length segment gives its
    point. The parameter carries no gradient (envelope theorem, as there). Returns (m, 3)."""
    sa, sb, c, r, h = (jax.lax.stop_gradient(x) for x in (a, b, center, rot, half))
    la = jnp.einsum("mji,mj->mi", r, sa - c)  # segment start in the box frame
    ld = jnp.einsum("mji,mj->mi", r, sb - sa)
    # per axis (m, 1) columns: elementwise work vectorises better than reductions over 3
    la, ld, h = ([x[:, i:i + 1] for i in range(3)] for x in (la, ld, h))
    grid = jnp.arange(SEARCH_POINTS + 1, dtype=a.dtype)[None] / SEARCH_POINTS

    def f(t):  # (m, k) -> signed distance plus tie-break
        q = [jnp.abs(la[i] + t * ld[i]) - h[i] for i in range(3)]
        out = jnp.sqrt(sum(jnp.maximum(qi, 0.0) ** 2 for qi in q))
        inner = jnp.minimum(jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)
        return out + inner + SLIDE_TIE * (t - 0.5) ** 2

    lo = jnp.zeros((a.shape[0], 1), a.dtype)
    width = jnp.ones_like(lo)
    for _ in range(SEARCH_LEVELS):
        best = jnp.argmin(f(lo + width * grid), -1)[:, None].astype(a.dtype)
        t = lo + width * best / SEARCH_POINTS
        step = width / SEARCH_POINTS
        lo = jnp.clip(t - step, 0.0, 1.0)
        width = jnp.clip(t + step, 0.0, 1.0) - lo
    return a + t * (b - a)


# the 12 edges of a box as sign patterns of their two ends (12, 2, 3): 4 along each axis
BOX_EDGES = np.array([[[(-1.0 if k == a else s1 if k == b else s2) for k in range(3)],
                       [(1.0 if k == a else s1 if k == b else s2) for k in range(3)]]
                      for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1))
                      for s1 in (-1.0, 1.0) for s2 in (-1.0, 1.0)])


# the 4 edges (indices into BOX_EDGES) of each face 2 k + (sign > 0) (outward normal
# sign * axis k): the edges along the other two axes whose coordinate k is sign
FACE_EDGES = np.array([[e for e in range(12) if BOX_EDGES[e, 0, k] == BOX_EDGES[e, 1, k] == sg]
                       for k in range(3) for sg in (-1.0, 1.0)])


def box_edges(center, rot, half):
    """World end points (m, 12, 2, 3) of the edges of boxes (centre (m, 3), rotation
    (m, 3, 3), half extents (m, 3)), in the order of `BOX_EDGES`."""
    local = half[:, None, None, :] * jnp.asarray(BOX_EDGES, half.dtype)[None]
    return center[:, None, None, :] + jnp.einsum("mij,mekj->meki", rot, local)


def facing_edges(center, rot, half, direction):
    """World end points (m, 4, 2, 3) of the 4 edges of each box's face whose outward
    normal is closest to `direction` (m, 3) (boxes: centre (m, 3), rotation (m, 3, 3),
    half extents (m, 3)). Against a box on that side, these hold the box's deepest edge
    points: at a face contact the edges that bound it, at an edge or corner contact the
    face holds the deepest edge or corner."""
    c = jnp.einsum("mji,mj->mi", rot, direction)  # direction in the box frame
    k = jnp.argmax(jnp.abs(c), -1)
    face = 2 * k + (jnp.take_along_axis(c, k[:, None], 1)[:, 0] > 0)
    idx = jnp.asarray(FACE_EDGES)[face]  # (m, 4)
    ends = jnp.asarray(BOX_EDGES, half.dtype)[idx]  # (m, 4, 2, 3)
    local = half[:, None, None, :] * ends
    return center[:, None, None, :] + jnp.einsum("mij,mekj->meki", rot, local)


# an edge-edge axis must overlap less than this fraction of the best face axis's overlap
# (less 0.1 mm) to be the contact normal: faces win near-ties, as in ODE's box-box test
EDGE_AXIS_FUDGE = 0.95


def box_pair_normal(cx, rx, hx, cy, ry, hy):
    """Contact normal (m, 3) of box pairs X, Y (centres (m, 3), rotations box -> world
    (m, 3, 3), half extents (m, 3)), from Y towards X: the separating axis test's axis of
    least overlap among the 3 + 3 face axes and the 9 edge-edge cross products (Gottschalk
    et al. 1996; an edge axis wins only if it overlaps less than EDGE_AXIS_FUDGE of the
    best face axis, as in ODE's dBoxBox). Unlike the signed-distance gradient of a single
    point it is defined where corners or edges of the two boxes coincide (two boxes of one
    size stacked). Constant for automatic differentiation."""
    cx, rx, hx, cy, ry, hy = (jax.lax.stop_gradient(a) for a in (cx, rx, hx, cy, ry, hy))
    ax = jnp.swapaxes(rx, 1, 2)  # (m, 3, 3): row k = X's axis k in world
    ay = jnp.swapaxes(ry, 1, 2)
    cross = jnp.cross(ax[:, :, None, :], ay[:, None, :, :]).reshape(-1, 9, 3)
    clen = jnp.sqrt(jnp.sum(cross * cross, -1))
    axes = jnp.concatenate([ax, ay, cross / jnp.maximum(clen, 1e-12)[..., None]], 1)
    d = cx - cy
    proj = lambda a, h: jnp.sum(h[:, None, :] * jnp.abs(jnp.einsum("mlj,mkj->mlk", axes, a)),
                                -1)  # (m, 15): a box's half extent along each axis
    overlap = proj(ax, hx) + proj(ay, hy) - jnp.abs(jnp.einsum("mlj,mj->ml", axes, d))
    face = jnp.min(overlap[:, :6], -1)
    kf = jnp.argmin(overlap[:, :6], -1)
    edge = jnp.where(clen > 1e-6, overlap[:, 6:], jnp.inf)
    ke = jnp.argmin(edge, -1)
    use_edge = jnp.min(edge, -1) < EDGE_AXIS_FUDGE * face - 1e-4
    k = jnp.where(use_edge, 6 + ke, kf)
    n = jnp.take_along_axis(axes, k[:, None, None], 1)[:, 0]
    return n * jnp.where(jnp.sum(n * d, -1) < 0, -1.0, 1.0)[:, None]


def box_corners(center, rot, half):
    """World corners (m, 8, 3) of boxes (centre (m, 3), rotation (m, 3, 3), half extents
    (m, 3)), in the sign order of `BOX_SIGNS`."""
    local = half[:, None, :] * jnp.asarray(BOX_SIGNS, half.dtype)[None]  # (m, 8, 3)
    return center[:, None, :] + jnp.einsum("mij,mkj->mki", rot, local)
