"""Soft silhouettes of a body model in JAX (the image shapes of thesis 4.2.3 / 5.6).

Every primitive is projected to a 2-D shape whose signed distance (pixels, positive
inside) is evaluated at every pixel centre; the union of the parts is the maximum of the
distances and the soft mask is ``sigmoid(sharpness * d)``; ``sigmoid`` is monotonic, so
this equals the maximum of the per-part soft masks, with one sigmoid per pixel instead of
one per part and pixel. ``hard=True`` gives ``d > 0``, which is also what the soft mask
thresholded at 0.5 is, whatever the sharpness.

The 2-D shapes (docs/vision_core.md has the measured accuracy against exact ray casting):

- sphere -> a circle at the projected centre;
- capsule -> the convex hull of two circles ("round cone", exact 2-D distance) at the
  projected end centres. A sphere projects to an ellipse elongated radially (away from
  the principal point) by ~1/cos(angle off axis); each end's radius is that ellipse's
  half-width across the projected capsule axis, so the long sides of the limb are where
  the exact silhouette has them; only the caps are approximated;
- box -> the convex polygon bounded by the projections of its silhouette edges (the edges
  between a face turned toward the camera and one turned away; 4 or 6 of the 12), each
  oriented so that the projected box centre is inside: exact for a pinhole camera.

Approximations: lens distortion moves the projected points (ends, corners) but the shapes
between them are straight (polygon edges) or circular; a primitive with any point at
depth <= near (behind or at the camera) is left out of the image.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.body.kinematics import ROOT_ORDER, Kinematics
from physcap_jax.body.models import BOX, CAPSULE, SPHERE, BodyModel
from physcap_jax.math.rotations import mat_to_euler_np, quat_to_mat, quat_to_mat_np
from physcap_jax.vision.camera import DEFAULT_NEAR, CameraArrays, project

__all__ = ["DEFAULT_HEIGHT", "DEFAULT_SHARPNESS", "DEFAULT_WIDTH", "Rasterizer",
           "naive_ray_capsules", "random_poses", "threshold"]

DEFAULT_WIDTH, DEFAULT_HEIGHT = 160, 90  # thesis 5.6
DEFAULT_SHARPNESS = 2.0  # 1/pixel: the mask goes 0.12 -> 0.88 over one pixel
_FAR = 1e4  # px: "outside everything" distance
_EPS = 1e-9

# box edges: (axis a of the edge, sign b, sign c) with b, c the other two axes
_BOX_EDGES = [(a, sb, sc) for a in range(3) for sb in (-1, 1) for sc in (-1, 1)]


def threshold(masks, level: float = 0.5):
    """Binary masks (same shape, bool) from soft masks."""
    return masks > level


def _box_tables():
    """Corner signs (8, 3), and per edge: its two corner indices and the two faces
    (axis, sign) it joins."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                     float)
    ends, faces = [], []
    for a, sb, sc in _BOX_EDGES:
        b, c = [k for k in range(3) if k != a]
        idx = []
        for sa in (-1, 1):
            s = np.zeros(3)
            s[a], s[b], s[c] = sa, sb, sc
            idx.append(int(np.flatnonzero(np.all(signs == s, axis=1))[0]))
        ends.append(idx)
        faces.append([(b, sb), (c, sc)])
    return signs, np.array(ends), np.array(faces)  # faces (12, 2, 2): (axis, sign)


_CORNER_SIGNS, _EDGE_ENDS, _EDGE_FACES = _box_tables()


class Rasterizer:
    """Soft silhouette renderer of one body model; static geometry, jit-compiled calls.

    Build once; calls with the same shapes reuse the compiled function (the cameras are
    traced, only their image size and number of views are static).

    The per-pixel stage is a ``lax.scan`` over the primitives of each kind (one compiled
    step per kind: compile time and the gradient graph stay small) and batches larger
    than ``chunk`` poses run as ``lax.map`` over chunks (the scan's carry stays in cache);
    docs/vision_core.md has the measurements behind these choices.

    Args:
        body: the body model (its capsules, boxes and spheres).
        near: primitives with a point at camera depth <= near are not drawn (m).
        unroll: ``lax.scan`` unroll of the primitive loop (True: fully unrolled, ~10-50 %
            faster forward at large batches, several times the compile time).
        chunk: poses per ``lax.map`` chunk (0: one vmap over the whole batch).
    """

    def __init__(self, body: BodyModel, near: float = DEFAULT_NEAR, unroll: int | bool = 1,
                 chunk: int = 32):
        self.body = body
        self.chunk = int(chunk)
        self.unroll = unroll
        self.near = float(near)
        self.kin = Kinematics(body)
        caps, sph, boxes = [], [], []
        for i, part in enumerate(body.parts):
            for g in part.geoms:
                rot = quat_to_mat_np(g.quat)
                if g.type == CAPSULE:
                    caps.append((i, np.asarray(g.pos, float), rot[:, 2] * g.size[1], g.size[0]))
                elif g.type == SPHERE:
                    sph.append((i, np.asarray(g.pos, float), g.size[0]))
                elif g.type == BOX:
                    boxes.append((i, np.asarray(g.pos, float), rot, np.asarray(g.size, float)))
                else:
                    raise ValueError(f"{body.name}: part {part.name}: unknown geom type {g.type}")
        self.ncapsule, self.nsphere, self.nbox = len(caps), len(sph), len(boxes)
        self.cap_part = np.array([c[0] for c in caps], np.int32)
        self.cap_pos = np.array([c[1] for c in caps]).reshape(-1, 3)
        self.cap_half = np.array([c[2] for c in caps]).reshape(-1, 3)  # half segment vector
        self.cap_radius = np.array([c[3] for c in caps], float)
        self.sph_part = np.array([s[0] for s in sph], np.int32)
        self.sph_pos = np.array([s[1] for s in sph]).reshape(-1, 3)
        self.sph_radius = np.array([s[2] for s in sph], float)
        self.box_part = np.array([b[0] for b in boxes], np.int32)
        self.box_pos = np.array([b[1] for b in boxes]).reshape(-1, 3)
        self.box_rot = np.array([b[2] for b in boxes]).reshape(-1, 3, 3)
        self.box_half = np.array([b[3] for b in boxes]).reshape(-1, 3)
        self._jit_distance = jax.jit(self._distances)
        self._jit_masks = jax.jit(self._masks, static_argnames=("hard",))
        self._jit_q = jax.jit(self._masks_q, static_argnames=("hard",))

    # -- per pose: primitives -> 2-D shape parameters ----------------------------------------
    def shapes(self, xpos, xquat, cams: CameraArrays):
        """2-D shape parameters of one pose (B parts) in V views.

        Returns a dict of arrays with a leading view axis V:
        ``cap``: (V, nc, 6) rows (u1, v1, u2, v2, r1, r2) in pixels, ``sph``: (V, ns, 3)
        rows (u, v, r), ``box``: (V, nb, 6, 3) silhouette edge lines (a, b, c) with
        a u + b v + c the signed distance in pixels (positive inside; unused edges have
        c = +_FAR), and ``*_visible``: (V, n) bool.
        """
        dtype = xpos.dtype
        rot = quat_to_mat(xquat)  # (B, 3, 3)
        out = {}
        f = jnp.sqrt(cams.K[:, 0, 0] * cams.K[:, 1, 1])  # (V,)
        centre = -jnp.einsum("vji,vj->vi", cams.R, cams.t)  # camera centres (V, 3)

        def ellipse_axes(c_world, r):
            """Radial and tangential semi-axes (V, n) of the ellipse that a sphere (n, 3) of
            radius r (n,) projects to, and the camera-frame centres (V, n, 3)."""
            pc = jnp.einsum("vij,nj->vni", cams.R, c_world) + cams.t[:, None]
            z = pc[..., 2]
            dd = jnp.sum(pc * pc, -1)
            r2 = r * r
            zr = jnp.maximum(z * z - r2, _EPS)
            b = f[:, None] * r / jnp.sqrt(zr)  # tangential semi-axis
            a = b * jnp.sqrt(jnp.maximum(dd - r2, _EPS) / zr)  # radial semi-axis
            return a, b, pc

        def ellipse_radius(c_world, r, across):
            """Half-width across direction ``across`` (V, n, 2 unit) of the ellipse that a
            sphere (n, 3) of radius r (n,) projects to; (V, n)."""
            a, b, pc = ellipse_axes(c_world, r)
            z = pc[..., 2]
            # radial direction in the image: from the principal point toward the centre
            radial = pc[..., :2] / jnp.maximum(z, _EPS)[..., None]
            rn = jnp.sum(radial * radial, -1, keepdims=True)
            ok = rn > 1e-12
            radial = jnp.where(ok, radial * jax.lax.rsqrt(jnp.where(ok, rn, 1.0)), 0.0)
            cr2 = jnp.sum(radial * across, -1) ** 2
            return jnp.sqrt(a * a * cr2 + b * b * (1.0 - cr2)), z

        if self.ncapsule:
            cr = rot[self.cap_part]  # (nc, 3, 3)
            c = xpos[self.cap_part] + jnp.einsum("nij,nj->ni", cr, self.cap_pos.astype(dtype))
            hv = jnp.einsum("nij,nj->ni", cr, self.cap_half.astype(dtype))
            ends = jnp.stack([c + hv, c - hv], 1)  # (nc, 2, 3)
            uv, depth = project(cams, ends, self.near)  # (nc, 2, V, 2), (nc, 2, V)
            uv = jnp.moveaxis(uv, 2, 0)  # (V, nc, 2, 2)
            axis = uv[:, :, 1] - uv[:, :, 0]
            al = jnp.sum(axis * axis, -1, keepdims=True)
            ok = al > 1e-12
            axis = jnp.where(ok, axis * jax.lax.rsqrt(jnp.where(ok, al, 1.0)),
                             jnp.array([0.0, 1.0], dtype))
            across = jnp.stack([-axis[..., 1], axis[..., 0]], -1)
            rad = jnp.asarray(self.cap_radius, dtype)
            r1, z1 = ellipse_radius(ends[:, 0], rad, across)
            r2, z2 = ellipse_radius(ends[:, 1], rad, across)
            out["cap"] = jnp.concatenate([uv[:, :, 0], uv[:, :, 1], r1[..., None],
                                          r2[..., None]], -1)
            out["cap_visible"] = jnp.all(jnp.moveaxis(depth, 2, 0) > self.near + rad[:, None],
                                         -1)
        if self.nsphere:
            c = xpos[self.sph_part] + jnp.einsum("nij,nj->ni", rot[self.sph_part],
                                                 self.sph_pos.astype(dtype))
            uv, depth = project(cams, c, self.near)  # (ns, V, 2)
            rad = jnp.asarray(self.sph_radius, dtype)
            # area-preserving circle of the projected ellipse: sqrt(a b)
            a, b, _ = ellipse_axes(c, rad)
            r = jnp.sqrt(a * b)
            out["sph"] = jnp.concatenate([jnp.moveaxis(uv, 1, 0), r[..., None]], -1)
            out["sph_visible"] = depth.T > self.near + rad
        if self.nbox:
            br = jnp.einsum("nij,njk->nik", rot[self.box_part], self.box_rot.astype(dtype))
            c = xpos[self.box_part] + jnp.einsum("nij,nj->ni", rot[self.box_part],
                                                 self.box_pos.astype(dtype))
            half = jnp.asarray(self.box_half, dtype)
            corners = c[:, None] + jnp.einsum("nij,knj->nki", br,
                                              _CORNER_SIGNS[:, None] * half[None])
            uvc, depth = project(cams, corners, self.near)  # (nb, 8, V, 2), (nb, 8, V)
            uv0, _ = project(cams, c, self.near)  # (nb, V, 2)
            # camera centre in each box frame -> which faces look at the camera
            p = jnp.einsum("nji,vnj->vni", br, centre[:, None] - c[None])  # (V, nb, 3)
            fa, fs = _EDGE_FACES[..., 0], _EDGE_FACES[..., 1]  # (12, 2)
            front = fs * p[..., fa] > half[:, fa][None]  # (V, nb, 12, 2)
            sil = front[..., 0] != front[..., 1]
            uvc = jnp.moveaxis(uvc, 2, 0)  # (V, nb, 8, 2)
            p1, p2 = uvc[:, :, _EDGE_ENDS[:, 0]], uvc[:, :, _EDGE_ENDS[:, 1]]  # (V, nb, 12, 2)
            e = p2 - p1
            el = jnp.sum(e * e, -1)
            ok = el > 1e-12
            inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, el, 1.0)), 0.0)
            nrm = jnp.stack([-e[..., 1], e[..., 0]], -1) * inv[..., None]
            cc = -jnp.sum(nrm * p1, -1)
            centre_uv = jnp.moveaxis(uv0, 1, 0)[:, :, None]  # (V, nb, 1, 2)
            side = jnp.sum(nrm * centre_uv, -1) + cc
            sgn = jnp.where(side < 0, -1.0, 1.0).astype(dtype)
            lines = jnp.concatenate([nrm * sgn[..., None], (cc * sgn)[..., None]], -1)
            unused = ~(sil & ok)
            lines = jnp.where(unused[..., None], jnp.array([0.0, 0.0, _FAR], dtype), lines)
            # a box seen from outside has 4 or 6 silhouette edges: keep 6 lines (stable sort
            # puts the used ones first; a 4-edge outline keeps two unused +_FAR lines)
            order = jnp.argsort(unused, axis=-1, stable=True)[..., :6]
            out["box"] = jnp.take_along_axis(lines, order[..., None], axis=-2)
            out["box_visible"] = jnp.all(jnp.moveaxis(depth, 2, 0) > self.near, -1)
        return out

    # -- per pixel ------------------------------------------------------------------------
    def _distance_one(self, xpos, xquat, cams: CameraArrays):
        """Signed distance (V, H, W) in pixels of one pose, positive inside."""
        s = self.shapes(xpos, xquat, cams)
        dtype = xpos.dtype
        u = jnp.arange(cams.width, dtype=dtype)[None, None, :]
        v = jnp.arange(cams.height, dtype=dtype)[None, :, None]
        d = jnp.full((cams.nview, cams.height, cams.width), -_FAR, dtype)

        def cols(p, n):  # (V, n) parameters -> n arrays (V, 1, 1)
            return [p[:, j][:, None, None] for j in range(n)]

        def cap_step(d, p):  # p (V, 10): _cone_params
            return jnp.maximum(d, _cone_eval(u, v, *cols(p, 10))), None

        def sph_step(d, p):  # p (V, 3)
            cu, cv, r = cols(p, 3)
            du, dv = u - cu, v - cv
            return jnp.maximum(d, r - _safe_sqrt(du * du + dv * dv)), None

        def box_step(d, lines):  # lines (V, 6, 3)
            dk = None
            for j in range(lines.shape[1]):
                a, b, c = cols(lines[:, j], 3)
                lj = a * u + b * v + c
                dk = lj if dk is None else jnp.minimum(dk, lj)
            return jnp.maximum(d, dk), None

        # invisible primitives: radii / line offsets pushed to -_FAR (never the maximum)
        scan = partial(jax.lax.scan, unroll=self.unroll)
        if self.ncapsule:
            cap = _cone_params(*(s["cap"][..., j] for j in range(6)))  # (V, nc, 10)
            cap = cap.at[..., 8:].set(jnp.where(s["cap_visible"][..., None], cap[..., 8:],
                                                -_FAR))
            d, _ = scan(cap_step, d, jnp.moveaxis(cap, 1, 0))
        if self.nsphere:
            sph = s["sph"].at[..., 2].set(jnp.where(s["sph_visible"], s["sph"][..., 2], -_FAR))
            d, _ = scan(sph_step, d, jnp.moveaxis(sph, 1, 0))
        if self.nbox:
            box = s["box"].at[..., 2].set(jnp.where(s["box_visible"][..., None],
                                                    s["box"][..., 2], -_FAR))
            d, _ = scan(box_step, d, jnp.moveaxis(box, 1, 0))
        return d

    def _distances(self, xpos, xquat, cams):
        """(N, V, H, W): vmapped over poses; large batches in chunks of ``chunk`` poses (the
        batch padded to a multiple), so that the per-primitive scan's carry stays in cache."""
        one = jax.vmap(self._distance_one, in_axes=(0, 0, None))
        n, chunk = xpos.shape[0], self.chunk
        if not chunk or n <= chunk:
            return one(xpos, xquat, cams)
        m = -(-n // chunk)
        pad = m * chunk - n

        def split(x):
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]) if pad else x
            return x.reshape((m, chunk) + x.shape[1:])

        d = jax.lax.map(lambda a: one(a[0], a[1], cams), (split(xpos), split(xquat)))
        return d.reshape((m * chunk,) + d.shape[2:])[:n]

    def _masks(self, xpos, xquat, cams, sharpness, hard=False):
        d = self._distances(xpos, xquat, cams)
        if hard:
            return (d > 0).astype(xpos.dtype)
        return jax.nn.sigmoid(sharpness * d)

    def _masks_q(self, q, cams, sharpness, hard=False):
        xpos, xquat = jax.vmap(self.kin.forward)(q)
        return self._masks(xpos, xquat, cams, sharpness, hard)

    # -- public -----------------------------------------------------------------------------
    def distance(self, xpos, xquat, cams: CameraArrays):
        """Signed distance to the silhouette (N, V, H, W) in pixels, positive inside.

        Args:
            xpos: (N, B, 3) part positions; xquat: (N, B, 4) part orientations (wxyz).
            cams: V views (image size static).
        """
        return self._jit_distance(jnp.asarray(xpos), jnp.asarray(xquat), cams)

    def __call__(self, xpos, xquat, cams: CameraArrays, sharpness=DEFAULT_SHARPNESS,
                 hard: bool = False):
        """Soft masks (N, V, H, W) in [0, 1] (jit-compiled; differentiable in the pose,
        the cameras and the sharpness).

        Args:
            xpos: (N, B, 3) part CoM positions; xquat: (N, B, 4) orientations, wxyz.
            cams: V views (CameraArrays).
            sharpness: sigmoid slope in 1/pixel (traced: changing it does not recompile).
            hard: binary masks (0/1 floats, d > 0) instead; no useful gradient.
        """
        xpos, xquat = jnp.asarray(xpos), jnp.asarray(xquat)
        return self._jit_masks(xpos, xquat, cams, jnp.asarray(sharpness, xpos.dtype),
                               hard=hard)

    def masks_from_q(self, q, cams: CameraArrays, sharpness=DEFAULT_SHARPNESS,
                     hard: bool = False):
        """Soft masks (N, V, H, W) of poses q (N, ndof) (forward kinematics inside the same
        compiled function)."""
        q = jnp.asarray(q)
        return self._jit_q(q, cams, jnp.asarray(sharpness, q.dtype), hard=hard)


def random_poses(body: BodyModel, n: int, seed: int = 0, centre=(0.0, 0.0, 1.0)) -> np.ndarray:
    """n random poses q (n, ndof): joint angles uniform within the joint limits, a uniformly
    random root orientation, the pelvis at ``centre`` (for tests and benchmarks)."""
    rng = np.random.default_rng(seed)
    lim = body.joint_limits()
    q = np.zeros((n, body.ndof))
    q[:, 0:3] = centre
    # uniform rotation -> zyx Euler angles of the root
    quat = rng.standard_normal((n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    q[:, 3:6] = mat_to_euler_np(quat_to_mat_np(quat), ROOT_ORDER)
    q[:, 6:] = rng.uniform(lim[:, 0], lim[:, 1], (n, len(lim)))
    return q


def _safe_sqrt(x):
    # sqrt(max(x, eps)): a finite gradient at 0. (A double-where version gave wrong
    # gradients inside lax.scan with jax 0.10.2; tests/test_vision_raster.py checks this.)
    return jnp.sqrt(jnp.maximum(x, _EPS))


def _cone_params(u1, v1, u2, v2, r1, r2):
    """Per-primitive constants of the round cone (..., 10): centre 1 (cu, cv), unit axis
    (eu, ev), the side-normal components a, b, the axis length hh, a * hh, radii rr1, rr2.
    Computed once per primitive, outside the per-pixel loop."""
    du, dv = u2 - u1, v2 - v1
    h = _safe_sqrt(du * du + dv * dv)
    # one circle inside the other (or a capsule seen end-on): just the larger circle
    contained = jnp.abs(r1 - r2) >= h - 1e-6
    big1 = r1 >= r2
    cu = jnp.where(contained & ~big1, u2, u1)
    cv = jnp.where(contained & ~big1, v2, v1)
    rr1 = jnp.where(contained, jnp.maximum(r1, r2), r1)
    rr2 = jnp.where(contained, jnp.maximum(r1, r2), r2)
    hh = jnp.where(contained, 0.0, h)
    degenerate = contained | (h <= _EPS)
    inv = jnp.where(degenerate, 0.0, 1.0 / jnp.where(h > _EPS, h, 1.0))
    eu = du * inv
    ev = jnp.where(degenerate, 1.0, dv * inv)
    b = jnp.where(hh > 0, (rr1 - rr2) / jnp.where(hh > 0, hh, 1.0), 0.0)
    a = jnp.sqrt(jnp.maximum(1.0 - b * b, 0.0))
    return jnp.stack([cu, cv, eu, ev, a, b, hh, a * hh, rr1, rr2], -1)


def _cone_eval(u, v, cu, cv, eu, ev, a, b, hh, ah, rr1, rr2):
    """Signed distance (positive inside) to the round cone of `_cone_params` at pixels
    (u, v) (broadcast against the parameters)."""
    pu, pv = u - cu, v - cv
    # pixel in the cone frame: y along the axis from centre 1, x across (abs)
    y = pu * eu + pv * ev
    x = jnp.abs(pu * ev - pv * eu)
    k = a * y - b * x
    below = k < 0.0
    above = k > ah
    yy = jnp.where(below, y, y - hh)
    corner = _safe_sqrt(x * x + yy * yy) - jnp.where(below, rr1, rr2)
    side = a * x + b * y - rr1
    return -jnp.where(below | above, corner, side)


def naive_ray_capsules(body: BodyModel, width: int = DEFAULT_WIDTH,
                       height: int = DEFAULT_HEIGHT):
    """The benchmark reference: a naive full-image 3-D soft rasterizer.

    Every pixel's ray against every part as a capsule (boxes as the capsule along their
    longest axis, radius the mean of the other two half extents), the soft mask from the
    ray-to-segment distance, sigmoid per part, union 1 - prod(1 - m). Returns a jitted
    f(xpos (N, B, 3), xquat (N, B, 4), cams, sharpness) -> (N, V, H, W).
    """
    seg_part, seg_pos, seg_half, seg_r = [], [], [], []
    for i, part in enumerate(body.parts):
        for g in part.geoms:
            rot = quat_to_mat_np(g.quat)
            if g.type == BOX:
                ax = int(np.argmax(g.size))
                others = [g.size[k] for k in range(3) if k != ax]
                half = rot[:, ax] * max(g.size[ax] - np.mean(others), 0.0)
                r = float(np.mean(others))
            elif g.type == CAPSULE:
                half, r = rot[:, 2] * g.size[1], g.size[0]
            else:
                half, r = np.zeros(3), g.size[0]
            seg_part.append(i)
            seg_pos.append(np.asarray(g.pos, float))
            seg_half.append(half)
            seg_r.append(r)
    seg_part = np.array(seg_part)
    seg_pos, seg_half, seg_r = np.array(seg_pos), np.array(seg_half), np.array(seg_r)

    def one(xpos, xquat, cams, sharpness):
        dtype = xpos.dtype
        rot = quat_to_mat(xquat)[seg_part]
        c = xpos[seg_part] + jnp.einsum("nij,nj->ni", rot, seg_pos.astype(dtype))
        hv = jnp.einsum("nij,nj->ni", rot, seg_half.astype(dtype))
        u = jnp.arange(width, dtype=dtype)[None, None, :]
        v = jnp.arange(height, dtype=dtype)[None, :, None]
        kinv = jnp.linalg.inv(cams.K)
        x = kinv[:, 0, 0, None, None] * u + kinv[:, 0, 1, None, None] * v + kinv[:, 0, 2, None,
                                                                                  None]
        y = kinv[:, 1, 1, None, None] * v + kinv[:, 1, 2, None, None]
        x, y = jnp.broadcast_arrays(x, y)
        inv_n = jax.lax.rsqrt(x * x + y * y + 1.0)
        # unit ray directions in world axes, one (V, H, W) array per component
        R = cams.R
        d = [(R[:, 0, i, None, None] * x + R[:, 1, i, None, None] * y + R[:, 2, i, None, None])
             * inv_n for i in range(3)]
        o = -jnp.einsum("vji,vj->vi", R, cams.t)  # (V, 3)
        f = jnp.sqrt(cams.K[:, 0, 0] * cams.K[:, 1, 1])[:, None, None]
        keep = jnp.ones(x.shape, dtype)
        for k in range(len(seg_part)):
            # closest points of the ray o + s d (s >= 0) and the segment p0 + t e (t in [0, 1])
            p0, e = c[k] - hv[k], 2 * hv[k]
            w0 = [(o[:, i] - p0[i])[:, None, None] for i in range(3)]
            b = d[0] * e[0] + d[1] * e[1] + d[2] * e[2]
            dd = d[0] * w0[0] + d[1] * w0[1] + d[2] * w0[2]
            ee = w0[0] * e[0] + w0[1] * e[1] + w0[2] * e[2]
            cc = jnp.dot(e, e) + 1e-12
            t = jnp.clip((ee - b * dd) / jnp.maximum(cc - b * b, 1e-12), 0.0, 1.0)
            s = jnp.maximum(b * t - dd, 0.0)
            dist2 = sum((w0[i] + s * d[i] - t * e[i]) ** 2 for i in range(3))
            px = f * (seg_r[k] - jnp.sqrt(dist2 + 1e-12)) / jnp.maximum(s, 1e-3)
            keep = keep * (1.0 - jax.nn.sigmoid(sharpness * px))
        return 1.0 - keep

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None, None)))
