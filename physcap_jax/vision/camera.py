"""Camera projection in JAX: V views stacked as traced arrays (OpenCV convention).

Convention (OpenCV): x right, y down, z forward in the camera; ``x_cam = R @ x_world + t``;
pixel ``(u, v)`` with the centre of the top-left pixel at (0, 0), u along the width.
Distortion ``dist = (k1, k2, p1, p2, k3)`` as in ``cv2.projectPoints``.

- :class:`CameraArrays` / :func:`stack_cameras`: V views as stacked JAX arrays (traced),
  image size static, from host :class:`physcap_jax.io.camera.Camera` records;
- :func:`project` maps world points to pixels in JAX.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.io.camera import Camera

__all__ = ["DEFAULT_NEAR", "CameraArrays", "project", "stack_cameras", "to_camera"]

DEFAULT_NEAR = 1e-3  # m: points at depth <= near are "behind" the camera
_MAX_NORMALISED = 1e3  # |x/z| clip: keeps the distortion polynomial finite in float32

class CameraArrays(eqx.Module):
    """V views stacked for JAX: every array field is traced, the image size is static.

    Attributes:
        K: (V, 3, 3) intrinsics.
        R: (V, 3, 3) world -> camera rotations.
        t: (V, 3) translations.
        dist: (V, 5) OpenCV distortion coefficients.
        width, height: shared image size (static).
    """

    K: jax.Array
    R: jax.Array
    t: jax.Array
    dist: jax.Array
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    @property
    def nview(self) -> int:
        return self.K.shape[0]


def stack_cameras(cams, width: int | None = None, height: int | None = None,
                  dtype=None) -> CameraArrays:
    """Stacks cameras into :class:`CameraArrays`.

    Args:
        cams: a Camera or a sequence of them.
        width, height: resize every camera to this image size first (both or neither);
            without them all cameras must share one size.
        dtype: array dtype (default: JAX's default float).

    Raises:
        ValueError: cameras of different image sizes and no target size given.
    """
    cams = [cams] if isinstance(cams, Camera) else list(cams)
    if not cams:
        raise ValueError("stack_cameras: no cameras")
    if (width is None) != (height is None):
        raise ValueError("stack_cameras: give both width and height, or neither")
    if width is not None:
        cams = [c.resized(width, height) for c in cams]
    sizes = {(c.width, c.height) for c in cams}
    if len(sizes) != 1:
        raise ValueError(f"stack_cameras: cameras have different image sizes {sorted(sizes)}; "
                         "pass width/height to resize them to one size")
    (w, h), = sizes
    dtype = dtype or jnp.asarray(0.0).dtype
    f = lambda key: jnp.asarray(np.stack([getattr(c, key) for c in cams]), dtype)  # noqa: E731
    return CameraArrays(f("K"), f("R"), f("t"), f("dist"), w, h)


def _distort(x, y, dist):
    """OpenCV distortion of normalised coordinates (..., V) with dist (V, 5)."""
    k1, k2, p1, p2, k3 = (dist[:, i] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
    return xd, yd


def to_camera(cams: CameraArrays, points_world):
    """World points (..., 3) -> camera-frame points (..., V, 3)."""
    return jnp.einsum("vij,...j->...vi", cams.R, points_world) + cams.t


def project(cams: CameraArrays, points_world, near: float = DEFAULT_NEAR):
    """Projects world points into every view (OpenCV model, as cv2.projectPoints).

    jit/vmap/grad safe. Points at depth <= ``near`` are projected as if at depth ``near``
    (and their normalised coordinates clipped to +-1e3), so every value and gradient
    stays finite; callers recognise them by ``depth <= near``.

    Args:
        cams: V views.
        points_world: (..., 3) world points.
        near: smallest depth treated as in front of the camera (m).

    Returns:
        uv: (..., V, 2) pixel coordinates; depth: (..., V) camera-frame z.
    """
    pc = to_camera(cams, points_world)
    z = pc[..., 2]
    ok = z > near
    zs = jnp.where(ok, z, near)  # double-where: no 1/z blow-up for points behind
    x = jnp.clip(pc[..., 0] / zs, -_MAX_NORMALISED, _MAX_NORMALISED)
    y = jnp.clip(pc[..., 1] / zs, -_MAX_NORMALISED, _MAX_NORMALISED)
    xd, yd = _distort(x, y, cams.dist)
    K = cams.K
    u = K[:, 0, 0] * xd + K[:, 0, 1] * yd + K[:, 0, 2]
    v = K[:, 1, 1] * yd + K[:, 1, 2]
    return jnp.stack([u, v], -1), z


# -- Qualisys ----------------------------------------------------------------------------


