"""Activity-specific PCA pose spaces for controller target poses (thesis 5.4.1.2).

The thesis encodes the target pose q_d = g(t) = U t + b (eq. 5.12) with a linear basis U
learned by SVD from the motion capture of one activity, keeping the principal components
for 95 % of the variance, every angle encoded as [sin, cos] to avoid wrap-around (its
footnote 2), and a uniform prior keeping the coefficients within +-4 sigma. An
activity-independent space {U_0 = E, b_0 = 0} (the identity on the angles) is the
alternative.

Here:
- `fit_pca(angles)` learns a `PoseSpace` of kind "pca": features f = (sin a_1, cos a_1,
  sin a_2, cos a_2, ...) (2D,), b = mean feature, U = the first k right singular vectors of
  the centred feature matrix, k the smallest count with explained variance >= `variance`;
  coefficient t = U^T (f - b) (zero mean), sigma_j = S_j / sqrt(N - 1), box = +-`n_sigma`
  sigma. Reconstruction f' = U t + b, angles = atan2(f'_sin, f'_cos).
- `identity_space(n)` is the "identity" kind: t = the angles themselves (exact), box = the
  given limits (default +-pi).
- Which angles: `pose_angles(q, root=...)` takes "all" (q[3:], the thesis' [q^rot, q^ang]),
  "pitch_roll" (q[4:], heading-free: use it when the training clips turn) or "none" (q[6:],
  joint angles only); `full_pose` puts them back into a q vector.

`project`, `reconstruct`, `clip_box` and `in_box` are pure JAX functions of the space's
arrays (jit / vmap / grad-able; any leading batch shape). `save_space` / `load_space` write
and read an .npz (atomically).
"""

from __future__ import annotations

import os
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from physcap_jax.io.atomic import atomic_open
from physcap_jax.io.npz import read_npz

__all__ = [
    "PoseSpace", "fit_pca", "identity_space", "load_space", "pose_angles", "full_pose",
    "save_space", "ROOT_MODES",
]

ROOT_MODES = {"all": 3, "pitch_roll": 4, "none": 6}


class PoseSpace(eqx.Module):
    """A pose space: t (k,) <-> angles (D,). Arrays are traced; `kind`, sizes static.

    Attributes:
        basis: (2D, k) U (kind "pca"); (D, D) identity (kind "identity").
        mean: (2D,) b ("pca"); (D,) zeros ("identity").
        sigma: (k,) standard deviation of each coefficient over the training poses.
        lo, hi: (k,) the box of admissible coefficients (+-n_sigma sigma, or limits).
        explained: (k,) explained-variance ratio of each kept component (identity: ones/D).
        kind: "pca" | "identity".
        name: activity name (e.g. "walk").
        root: which q entries the angles are ("all", "pitch_roll", "none").
    """

    basis: jnp.ndarray
    mean: jnp.ndarray
    sigma: jnp.ndarray
    lo: jnp.ndarray
    hi: jnp.ndarray
    explained: jnp.ndarray
    kind: str = eqx.field(static=True, default="pca")
    name: str = eqx.field(static=True, default="")
    root: str = eqx.field(static=True, default="all")

    @property
    def dim(self) -> int:
        """Number of coefficients k."""
        return int(self.basis.shape[1])

    @property
    def n_angles(self) -> int:
        return int(self.basis.shape[0] // (2 if self.kind == "pca" else 1))

    def encode(self, angles):
        """Angles (..., D) -> features (..., 2D) [sin, cos] interleaved ("pca")."""
        if self.kind == "identity":
            return angles
        return jnp.stack([jnp.sin(angles), jnp.cos(angles)], -1).reshape(
            angles.shape[:-1] + (2 * angles.shape[-1],))

    def decode(self, features):
        """Features (..., 2D) -> angles (..., D) by atan2 ("pca")."""
        if self.kind == "identity":
            return features
        f = features.reshape(features.shape[:-1] + (-1, 2))
        return jnp.arctan2(f[..., 0], f[..., 1])

    def project(self, angles):
        """Angles (..., D) -> coefficients t (..., k)."""
        return (self.encode(angles) - self.mean) @ self.basis

    def reconstruct(self, t):
        """Coefficients t (..., k) -> angles (..., D): g(t) = U t + b (eq. 5.12), decoded."""
        return self.decode(t @ self.basis.T + self.mean)

    def clip_box(self, t):
        """t clipped to the box (the thesis' uniform prior on the coefficients)."""
        return jnp.clip(t, self.lo, self.hi)

    def in_box(self, t):
        """Whether every coefficient lies in the box, (...,) bool."""
        return jnp.all((t >= self.lo) & (t <= self.hi), -1)


def pose_angles(q, root: str = "all"):
    """The angles of pose vectors q (..., ndof) that a space models (see module doc)."""
    if root not in ROOT_MODES:
        raise ValueError(f"root must be one of {sorted(ROOT_MODES)}, got {root!r}")
    return q[..., ROOT_MODES[root]:]


def full_pose(angles, q_ref, root: str = "all"):
    """q_ref (..., ndof) with its modelled angles replaced by `angles` (..., D)."""
    k = ROOT_MODES[root]
    return jnp.concatenate([jnp.asarray(q_ref)[..., :k], angles], -1)


def fit_pca(angles, variance: float = 0.95, n_sigma: float = 4.0, name: str = "",
            root: str = "all") -> PoseSpace:
    """Learns a PCA pose space from training angles (N, D) (thesis 5.4.1.2).

    Args:
        angles: (N, D) radians, N >= 2.
        variance: fraction of the feature variance the kept components must explain.
        n_sigma: half-width of the coefficient box in standard deviations.
        name: activity name stored with the space.
        root: which q entries `angles` are (stored; see `pose_angles`).

    Returns:
        A PoseSpace of kind "pca".
    """
    a = np.asarray(angles, float)
    if a.ndim != 2 or a.shape[0] < 2 or a.shape[1] < 1:
        raise ValueError(f"fit_pca: angles must be (N >= 2, D >= 1), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("fit_pca: angles contain NaN or inf")
    if not 0.0 < variance <= 1.0:
        raise ValueError(f"fit_pca: variance must be in (0, 1], got {variance}")
    n = a.shape[0]
    f = np.stack([np.sin(a), np.cos(a)], -1).reshape(n, -1)
    mean = f.mean(0)
    _, s, vt = np.linalg.svd(f - mean, full_matrices=False)
    var = s ** 2 / (n - 1)
    total = var.sum()
    if total <= 0:
        ratio = np.zeros_like(var)
        k = 1
    else:
        ratio = var / total
        k = int(np.searchsorted(np.cumsum(ratio), variance - 1e-12) + 1)
        k = min(k, int(np.sum(var > 1e-12 * total)) or 1)
    sigma = np.sqrt(var[:k])
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return PoseSpace(basis=f32(vt[:k].T), mean=f32(mean), sigma=f32(sigma),
                     lo=f32(-n_sigma * sigma), hi=f32(n_sigma * sigma),
                     explained=f32(ratio[:k]), kind="pca", name=name, root=root)


def identity_space(n_angles: int, limits=None, name: str = "identity",
                   root: str = "all") -> PoseSpace:
    """The activity-independent space U_0 = E, b_0 = 0: t = the angles (exact).

    Args:
        n_angles: D.
        limits: (D, 2) box for the coefficients (e.g. joint limits); default +-pi.
    """
    d = int(n_angles)
    if d < 1:
        raise ValueError(f"identity_space: n_angles must be >= 1, got {n_angles}")
    lim = np.tile([-np.pi, np.pi], (d, 1)) if limits is None else np.asarray(limits, float)
    if lim.shape != (d, 2):
        raise ValueError(f"identity_space: limits must be ({d}, 2), got {lim.shape}")
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return PoseSpace(basis=f32(np.eye(d)), mean=f32(np.zeros(d)),
                     sigma=f32(np.full(d, np.nan)), lo=f32(lim[:, 0]), hi=f32(lim[:, 1]),
                     explained=f32(np.full(d, 1.0 / d)), kind="identity", name=name, root=root)


def save_space(path: str | os.PathLike, space: PoseSpace) -> Path:
    """Writes a space to an .npz atomically (keys: format, kind, name, root, basis, mean,
    sigma, lo, hi, explained)."""
    arrays = {"format": np.str_("physcap-posespace/1"), "kind": np.str_(space.kind),
              "name": np.str_(space.name), "root": np.str_(space.root)}
    for k in ("basis", "mean", "sigma", "lo", "hi", "explained"):
        arrays[k] = np.asarray(getattr(space, k))
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


def load_space(path: str | os.PathLike) -> PoseSpace:
    """Reads a space written by `save_space` (ValueError naming the file and key)."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise FileNotFoundError(f"{p}: pose space file not found")
    z = read_npz(p)
    need = ("format", "kind", "basis", "mean", "sigma", "lo", "hi", "explained")
    for k in need:
        if k not in z:
            raise ValueError(f"{p}: {k}: missing key")
    if str(z["format"]) != "physcap-posespace/1":
        raise ValueError(f"{p}: format: expected physcap-posespace/1, got {z['format']}")
    kind = str(z["kind"])
    if kind not in ("pca", "identity"):
        raise ValueError(f"{p}: kind: expected pca or identity, got {kind!r}")
    basis = np.asarray(z["basis"], float)
    k = basis.shape[1] if basis.ndim == 2 else -1
    for key, shape in (("mean", (basis.shape[0],)), ("sigma", (k,)), ("lo", (k,)),
                       ("hi", (k,)), ("explained", (k,))):
        if z[key].shape != shape:
            raise ValueError(f"{p}: {key}: expected shape {shape}, got {z[key].shape}")
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return PoseSpace(basis=f32(basis), mean=f32(z["mean"]), sigma=f32(z["sigma"]),
                     lo=f32(z["lo"]), hi=f32(z["hi"]), explained=f32(z["explained"]),
                     kind=kind, name=str(z["name"]) if "name" in z else "",
                     root=str(z["root"]) if "root" in z else "all")
