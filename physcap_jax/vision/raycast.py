"""Exact silhouettes by ray casting (numpy, float64): the reference for the rasterizer.

One ray per pixel centre (u, v integer, OpenCV convention; distortion undone with
cv2.undistortPoints) from the camera centre, intersected exactly with every primitive of
the body model:

- sphere: the quadratic |o + t d - c|^2 = r^2;
- capsule: the finite cylinder |(o + t d)_xy| = r with |z| <= h, and the two end spheres;
- box: the slab test in the box frame.

The pixel is inside the silhouette iff some primitive is hit at t > 0. Nothing here is
approximated beyond sampling at pixel centres, so tests of the soft rasterizer
(raster.py) compare against this.
"""

from __future__ import annotations

import numpy as np

from physcap_jax.body.models import BOX, CAPSULE, SPHERE, BodyModel
from physcap_jax.math.rotations import quat_to_mat_np

__all__ = ["exact_depth", "exact_silhouettes", "pixel_rays", "world_geoms"]




def world_geoms(body: BodyModel, xpos, xquat) -> list:
    """Every primitive in world coordinates: (type, centre (3,), rotation (3, 3), size (3,)).

    Args:
        body: the body model.
        xpos: (B, 3) part CoM positions; xquat: (B, 4) part orientations, wxyz.
    """
    xpos = np.asarray(xpos, float)
    rot = quat_to_mat_np(xquat)
    out = []
    for i, part in enumerate(body.parts):
        for g in part.geoms:
            c = xpos[i] + rot[i] @ np.asarray(g.pos, float)
            r = rot[i] @ quat_to_mat_np(g.quat)
            out.append((g.type, c, r, np.asarray(g.size, float)))
    return out


def pixel_rays(camera):
    """Unit ray directions (H, W, 3) in world coordinates through every pixel centre, and
    the per-ray factor z_cam / t (H, W) that converts ray length to camera depth."""
    import cv2

    h, w = camera.height, camera.width
    v, u = np.mgrid[0:h, 0:w].astype(float)
    uv = np.stack([u, v], -1).reshape(-1, 1, 2)
    if np.any(camera.dist != 0):
        xy = cv2.undistortPoints(uv, camera.K, camera.dist,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                           50, 1e-12)).reshape(h, w, 2)
    else:
        Kinv = np.linalg.inv(camera.K)
        xy = (uv.reshape(-1, 2) @ Kinv[:2, :2].T + Kinv[:2, 2]).reshape(h, w, 2)
    d_cam = np.concatenate([xy, np.ones((h, w, 1))], -1)
    norm = np.linalg.norm(d_cam, axis=-1)
    d_cam /= norm[..., None]
    return d_cam @ camera.R, 1.0 / norm  # row vectors: R^T d


def _ray_sphere(o, d, c, r):
    """First hit t > 0 (inf if none) of unit rays o + t d (N, 3) with a sphere."""
    oc = o - c
    b = np.einsum("ij,ij->i", oc, d) if oc.ndim == 2 else d @ oc
    cc = oc @ oc - r * r if oc.ndim == 1 else np.einsum("ij,ij->i", oc, oc) - r * r
    disc = b * b - cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    t0, t1 = -b - sq, -b + sq
    t = np.where(t0 > 0, t0, np.where(t1 > 0, 0.0, np.inf))  # origin inside: t = 0
    return np.where(disc >= 0, t, np.inf)


def _ray_capsule(o, d, h, r):
    """Capsule along local z, centre 0, half segment h, radius r; o (3,), d (N, 3) local."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[0] * d[:, 0] + o[1] * d[:, 1]
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0 = np.where(a > 1e-15, (-b - sq) / a, np.inf)
    z0 = o[2] + t0 * d[:, 2]
    t_cyl = np.where((disc >= 0) & (t0 > 0) & (np.abs(z0) <= h), t0, np.inf)
    t_top = _ray_sphere(o, d, np.array([0.0, 0.0, h]), r)
    t_bot = _ray_sphere(o, d, np.array([0.0, 0.0, -h]), r)
    return np.minimum(t_cyl, np.minimum(t_top, t_bot))


def _ray_box(o, d, half):
    """Slab test: first hit t >= 0 (inf if none) with the box |x_k| <= half_k (local)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    # a ray parallel to a slab: inside it -> (-inf, inf), outside -> empty
    par = d == 0
    inside = np.abs(o) <= half
    lo = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    tn, tf = lo.max(-1), hi.min(-1)
    return np.where((tn <= tf) & (tf > 0), np.maximum(tn, 0.0), np.inf)


def exact_depth(body: BodyModel, xpos, xquat, camera) -> np.ndarray:
    """Camera depth z (H, W) of the first surface hit by each pixel's ray (inf: none).

    Args:
        body: the body model.
        xpos: (B, 3) part CoM positions; xquat: (B, 4) wxyz orientations (world).
        camera: a physcap_jax.io.camera.Camera.
    """
    dirs, zfac = pixel_rays(camera)
    h, w = zfac.shape
    d = dirs.reshape(-1, 3)
    origin = camera.center
    t = np.full(d.shape[0], np.inf)
    for typ, c, rot, size in world_geoms(body, xpos, xquat):
        # cull: only rays that pass within the primitive's bounding sphere are tested exactly
        if typ == SPHERE:
            bound = size[0]
        elif typ == CAPSULE:
            bound = size[0] + size[1]
        else:
            bound = float(np.linalg.norm(size))
        oc = c - origin
        along = d @ oc
        near_sq = oc @ oc - along * along
        sel = np.flatnonzero((near_sq <= (1.0001 * bound) ** 2) & (along > -bound))
        if sel.size == 0:
            continue
        o_loc = rot.T @ (origin - c)
        d_loc = d[sel] @ rot  # rows: R^T d
        if typ == SPHERE:
            ti = _ray_sphere(o_loc, d_loc, np.zeros(3), size[0])
        elif typ == CAPSULE:
            ti = _ray_capsule(o_loc, d_loc, size[1], size[0])
        elif typ == BOX:
            ti = _ray_box(o_loc, d_loc, size)
        else:
            raise ValueError(f"unknown geom type {typ}")
        t[sel] = np.minimum(t[sel], ti)
    return (t.reshape(h, w) * zfac)


def exact_silhouettes(body: BodyModel, xpos, xquat, camera) -> np.ndarray:
    """Exact binary silhouette (H, W) bool of the body seen by ``camera``.

    Args:
        body: the body model.
        xpos: (B, 3) part CoM positions; xquat: (B, 4) wxyz orientations (world).
        camera: a physcap_jax.io.camera.Camera.
    """
    return np.isfinite(exact_depth(body, xpos, xquat, camera))
