"""The exemplar database of the active motion policy (thesis 4.2.2.1).

Training pairs ([q_t, qdot_t], q_{t+1}) come from retargeted motion capture. For
invariance to global position and heading the corresponding DOFs are removed
(`dynamic_features`):

- pose features: q[4:] = root pitch and roll (the zyx Euler angles after the yaw, which are
  heading-free) and the joint angles; the root position q[0:3] and the yaw q[3] are dropped;
- velocity features: the root linear and angular velocity rotated into the heading frame
  (R_z(-yaw) v, R_z(-yaw) omega) and the joint angle rates qdot[6:];
- outputs q_{t+1} in the frame of frame t (`local_successor`): the root displacement
  R_z(-yaw_t) (p_{t+1} - p_t), the yaw change (wrapped to (-pi, pi]) and q_{t+1}[4:];
  `successor_to_world` maps them back to a query's world frame.

Similarity (eq. 4.5): d = w d_M(q, q*) + (1 - w) d_M(qdot, qdot*), w = 0.9, with Mahalanobis
distances whose covariances are the (ridge-regularised, `reg`) covariances of the database's
pose and velocity features; d_M(x, y) = |L^-1 (x - y)| with L the Cholesky factor, so the
database stores whitened features. Kernel: Gaussian K(d) = exp(-d^2 / (2 sigma^2)); sigma
defaults to the median distance of a database sample to its nearest other exemplar
(an "empirically determined" width; pass `sigma` to override). Regression (eq. 4.4):
q_d = sum_k K(d_k) q*_{t+1,k} / Z_K over the k nearest neighbours; `sample` draws one
neighbour's successor with probability K(d_k) / Z_K instead.

`query` is one jitted function for a whole batch of particles: whitened distances by
matrix products, `jax.lax.top_k` per database chunk and a running merge of the k best
(`jax.lax.scan` over chunks), so memory stays O(P x chunk) for large databases.
"""

from __future__ import annotations

import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.io.atomic import atomic_open
from physcap_jax.io.npz import read_npz

__all__ = [
    "PREDICT_MODES", "ExemplarDB", "build_database", "dynamic_features", "local_successor",
    "load_database", "query", "predict", "sample", "save_database", "successor_to_world",
    "training_pairs",
]

W_POSE = 0.9  # thesis 4.2.2.1


def _rz_t(yaw, v):
    """R_z(-yaw) v for v (..., 3)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1],
                      v[..., 2]], -1)


def _rz(yaw, v):
    """R_z(yaw) v."""
    return _rz_t(-yaw, v)


def _wrap(a):
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def dynamic_features(q, qdot):
    """Heading- and position-free features of dynamic poses.

    Args:
        q: (..., ndof) poses (root pos, root zyx Euler, joint angles).
        qdot: (..., ndof) velocities (`Kinematics` convention: world root angular velocity).

    Returns:
        pose features (..., ndof - 4) and velocity features (..., ndof).
    """
    q, qdot = jnp.asarray(q), jnp.asarray(qdot)
    yaw = q[..., 3]
    pose = q[..., 4:]
    vel = jnp.concatenate([_rz_t(yaw, qdot[..., 0:3]), _rz_t(yaw, qdot[..., 3:6]),
                           qdot[..., 6:]], -1)
    return pose, vel


def local_successor(q_t, q_next):
    """q_{t+1} (..., ndof) in the frame of q_t: (R_z(-yaw) dp, dyaw, q_{t+1}[4:])."""
    q_t, q_next = jnp.asarray(q_t), jnp.asarray(q_next)
    dp = _rz_t(q_t[..., 3], q_next[..., 0:3] - q_t[..., 0:3])
    dyaw = _wrap(q_next[..., 3] - q_t[..., 3])[..., None]
    return jnp.concatenate([dp, dyaw, q_next[..., 4:]], -1)


def successor_to_world(local, q_t):
    """Inverse of `local_successor`: a local successor placed after the world pose q_t."""
    local, q_t = jnp.asarray(local), jnp.asarray(q_t)
    p = q_t[..., 0:3] + _rz(q_t[..., 3], local[..., 0:3])
    yaw = (q_t[..., 3] + local[..., 3])[..., None]
    return jnp.concatenate([p, yaw, local[..., 4:]], -1)


def training_pairs(q, qdot):
    """Pairs of one clip: pose/velocity features of frames 0..T-2 and local successors."""
    q, qdot = np.asarray(q, float), np.asarray(qdot, float)
    if q.ndim != 2 or q.shape != qdot.shape or q.shape[0] < 2:
        raise ValueError(f"training_pairs: q and qdot must be (T >= 2, ndof), got {q.shape} "
                         f"and {qdot.shape}")
    return tuple(np.asarray(a) for a in _pairs(q, qdot))


@jax.jit
def _pairs(q, qdot):
    pose, vel = dynamic_features(q[:-1], qdot[:-1])
    return pose, vel, local_successor(q[:-1], q[1:])


class ExemplarDB(eqx.Module):
    """Whitened exemplars and their successors (arrays traced, sizes static).

    Attributes:
        zp, zv: (N, Dp), (N, Dv) whitened pose / velocity features L^-1 (x - mean).
        zp_sq, zv_sq: (N,) their squared norms.
        out: (N, ndof) local successors q_{t+1}.
        cur: (N, ndof - 4) the exemplars' own q_t[4:] (for delta predictions).
        mean_p, mean_v: feature means; chol_p, chol_v: Cholesky factors of the covariances.
        w: pose weight (0.9); sigma: kernel width.
    """

    zp: jnp.ndarray
    zv: jnp.ndarray
    zp_sq: jnp.ndarray
    zv_sq: jnp.ndarray
    out: jnp.ndarray
    cur: jnp.ndarray
    mean_p: jnp.ndarray
    mean_v: jnp.ndarray
    chol_p: jnp.ndarray
    chol_v: jnp.ndarray
    w: jnp.ndarray
    sigma: jnp.ndarray

    @property
    def size(self) -> int:
        return int(self.zp.shape[0])

    def whiten(self, pose, vel):
        """Query features (..., Dp), (..., Dv) -> whitened (same shapes)."""
        tri = jax.scipy.linalg.solve_triangular
        flat_p = (pose - self.mean_p).reshape(-1, pose.shape[-1])
        flat_v = (vel - self.mean_v).reshape(-1, vel.shape[-1])
        zp = tri(self.chol_p, flat_p.T, lower=True).T.reshape(pose.shape)
        zv = tri(self.chol_v, flat_v.T, lower=True).T.reshape(vel.shape)
        return zp, zv


def _cholesky(x: np.ndarray, reg: float) -> tuple[np.ndarray, np.ndarray]:
    mean = x.mean(0)
    cov = np.atleast_2d(np.cov(x, rowvar=False))
    # ridge relative to the mean variance keeps constant features (e.g. a locked joint)
    # from making the covariance singular
    cov = cov + reg * max(float(np.trace(cov)) / cov.shape[0], 1e-12) * np.eye(cov.shape[0])
    return mean, np.linalg.cholesky(cov)


def build_database(clips, w: float = W_POSE, sigma: float | None = None, reg: float = 0.1,
                   seed: int = 0) -> ExemplarDB:
    """Exemplar database from training clips.

    Args:
        clips: iterable of (q, qdot) pairs of arrays (T, ndof) (retargeted motions), or
            `RetargetResult`s / motion dicts with q and qdot (and fps: all clips must share
            one frame rate, the rate of the filter that queries the database).
        w: pose-term weight of eq. 4.5 (thesis 0.9).
        sigma: Gaussian kernel width; None: median nearest-other-exemplar distance of up to
            500 random exemplars.
        reg: covariance ridge, relative to the mean feature variance. Full-covariance
            whitening amplifies near-constant directions (noise); 0.1 halves the held-out
            one-step error of 1e-3 on the walks (docs/mocap_retarget.md).

    Returns:
        The database (float32).
    """
    ps, vs, os_, rates = [], [], [], set()
    for c in clips:
        if isinstance(c, dict):
            q, qd = c["q"], c["qdot"]
            if "fps" in c:
                rates.add(float(c["fps"]))
        elif hasattr(c, "q") and hasattr(c, "qdot"):
            q, qd = c.q, c.qdot
            if hasattr(c, "fps"):
                rates.add(float(c.fps))
        else:
            q, qd = c
        p, v, o = training_pairs(q, qd)
        ps.append(p)
        vs.append(v)
        os_.append(o)
    if not ps:
        raise ValueError("build_database: no training clips")
    if len(rates) > 1:
        # successors q_{t+1} are one frame ahead: mixing rates mixes time steps
        raise ValueError(f"build_database: clips have different frame rates {sorted(rates)}; "
                         "resample them to one rate (retarget.resample)")
    pose, vel, out = (np.concatenate(a, 0) for a in (ps, vs, os_))
    if pose.shape[0] < 2:
        raise ValueError("build_database: need at least 2 exemplars")
    if not (0.0 <= w <= 1.0):
        raise ValueError(f"build_database: w must be in [0, 1], got {w}")
    cur = pose.copy()
    mp, lp = _cholesky(pose, reg)
    mv, lv = _cholesky(vel, reg)
    zp = np.linalg.solve(lp, (pose - mp).T).T
    zv = np.linalg.solve(lv, (vel - mv).T).T
    f = lambda x: jnp.asarray(x, jnp.float32)
    db = ExemplarDB(zp=f(zp), zv=f(zv), zp_sq=f(np.sum(zp ** 2, 1)),
                    zv_sq=f(np.sum(zv ** 2, 1)), out=f(out), cur=f(cur), mean_p=f(mp),
                    mean_v=f(mv),
                    chol_p=f(lp), chol_v=f(lv), w=f(w), sigma=f(1.0))
    if sigma is None:
        rng = np.random.default_rng(seed)
        idx = rng.choice(db.size, min(500, db.size), replace=False)
        sigma = float(_median_nearest_other(db, jnp.asarray(idx)))
        sigma = sigma if sigma > 0 else 1.0
    if not (sigma > 0 and np.isfinite(sigma)):
        raise ValueError(f"build_database: sigma must be positive, got {sigma}")
    return eqx.tree_at(lambda t: t.sigma, db, f(sigma))


@jax.jit
def _median_nearest_other(db: ExemplarDB, idx):
    """Median over the exemplars `idx` of the distance to the nearest other exemplar."""
    d = _distances(db, db.zp[idx], db.zv[idx])
    d = d.at[jnp.arange(idx.shape[0]), idx].set(jnp.inf)
    return jnp.median(jnp.min(d, 1))


def _distances(db: ExemplarDB, zp, zv, lo: int = 0, n: int | None = None):
    """Eq. 4.5 distances (P, n) of whitened queries to exemplars lo:lo+n."""
    n = db.size if n is None else n
    sl = lambda a: jax.lax.dynamic_slice_in_dim(a, lo, n, 0)
    dp2 = jnp.sum(zp ** 2, -1)[:, None] + sl(db.zp_sq)[None] - 2.0 * zp @ sl(db.zp).T
    dv2 = jnp.sum(zv ** 2, -1)[:, None] + sl(db.zv_sq)[None] - 2.0 * zv @ sl(db.zv).T
    return db.w * jnp.sqrt(jnp.maximum(dp2, 0.0)) + (1 - db.w) * jnp.sqrt(jnp.maximum(dv2, 0.0))


@eqx.filter_jit
def query(db: ExemplarDB, q, qdot, k: int = 8, chunk: int = 8192):
    """k nearest exemplars of a batch of dynamic poses.

    Args:
        db: the database.
        q, qdot: (P, ndof) query poses and velocities (any world position / heading).
        k: number of neighbours (static).
        chunk: exemplars per distance block (static); the database is padded to a multiple.

    Returns:
        idx (P, k) int32 exemplar indices (nearest first), dist (P, k) eq. 4.5 distances,
        weight (P, k) normalised Gaussian kernel weights K(d) / Z_K.
    """
    pose, vel = dynamic_features(q, qdot)
    zp, zv = db.whiten(pose, vel)
    n = db.size
    k = min(int(k), n)
    c = min(max(int(chunk), k), n)
    n_chunks = -(-n // c)
    P = zp.shape[0]

    def body(carry, i):
        best_d, best_i = carry
        lo = jnp.minimum(i * c, n - c)  # the last block overlaps instead of running past n
        d = _distances(db, zp, zv, lo, c)
        ids = lo + jnp.arange(c)
        # indices below i*c were already seen by an earlier block (the overlap)
        d = jnp.where(ids[None] >= i * c, d, jnp.inf)
        neg, j = jax.lax.top_k(-d, k)
        cand_d = jnp.concatenate([best_d, -neg], 1)
        cand_i = jnp.concatenate([best_i, (lo + j).astype(jnp.int32)], 1)
        neg2, j2 = jax.lax.top_k(-cand_d, k)
        return (-neg2, jnp.take_along_axis(cand_i, j2, 1)), None

    init = (jnp.full((P, k), jnp.inf, zp.dtype), jnp.zeros((P, k), jnp.int32))
    (dist, idx), _ = jax.lax.scan(body, init, jnp.arange(n_chunks))
    # kernel weights relative to the nearest neighbour (same normalised result, no
    # underflow when every distance is many sigmas)
    logk = -(dist ** 2 - dist[:, :1] ** 2) / (2.0 * db.sigma ** 2)
    wgt = jnp.exp(logk)
    return idx, dist, wgt / jnp.sum(wgt, 1, keepdims=True)


PREDICT_MODES = ("next", "delta", "accel")


def predict(db: ExemplarDB, q, qdot, k: int = 8, chunk: int = 8192, world: bool = True,
            mode: str = "next", fps: float | None = None):
    """Kernel regression q_d (eq. 4.4) for a batch (P, ndof), in the queries' world frames
    (or local with world=False). `mode`:

    - "next": eq. 4.4, the weighted mean of the neighbours' successors q*_{t+1};
    - "delta" (an extension): the weighted mean of the neighbours' changes
      q*_{t+1}[4:] - q*_t[4:] added to the query's own q[4:], which keeps the query's pose
      offset from the exemplars instead of snapping to their poses;
    - "accel" (an extension; needs `fps`): a second-order step, the query's own velocity
      carried one frame plus the neighbours' departure from theirs,
      q_{t+1} = q_t + qdot_t / fps + sum_k w_k (q*_{t+1} - q*_t - qdot*_t / fps): with
      central-difference training velocities the bracket is half the exemplar's
      acceleration times dt^2, so a query no exemplar resembles still moves on at its
      own velocity (constant velocity) instead of stopping (delta) or jumping to another
      pose (next). Root position and yaw use the heading-frame linear velocity and the
      angular velocity's z component; root pitch and roll use "delta"'s change.
    """
    if mode not in PREDICT_MODES:
        raise ValueError(f"predict: mode must be one of {', '.join(PREDICT_MODES)}, got "
                         f"{mode!r}")
    idx, _, wgt = query(db, q, qdot, k, chunk)
    mean = lambda x: jnp.einsum("pk,pk...->p...", wgt, x)
    out = db.out[idx]
    q = jnp.asarray(q)
    if mode == "next":
        local = mean(out)
    elif mode == "delta":
        local = mean(out).at[..., 4:].set(q[..., 4:] + mean(out[..., 4:] - db.cur[idx]))
    else:
        if fps is None:
            raise ValueError("predict: mode 'accel' needs the frame rate fps")
        dt = 1.0 / float(fps)
        vel_ex = jnp.einsum("ij,pkj->pki", db.chol_v, db.zv[idx]) + db.mean_v  # raw features
        _, vel_q = dynamic_features(q, qdot)
        root_vel = lambda v: jnp.concatenate([v[..., 0:3], v[..., 5:6]], -1)  # dp, yaw rate
        res_root = out[..., 0:4] - dt * root_vel(vel_ex)
        res_pr = out[..., 4:6] - db.cur[idx][..., 0:2]
        res_j = out[..., 6:] - db.cur[idx][..., 2:] - dt * vel_ex[..., 6:]
        root = dt * root_vel(vel_q) + mean(res_root)
        local = jnp.concatenate([root, q[..., 4:6] + mean(res_pr),
                                 q[..., 6:] + dt * jnp.asarray(qdot)[..., 6:] + mean(res_j)],
                                -1)
    return successor_to_world(local, q) if world else local


def sample(db: ExemplarDB, key, q, qdot, k: int = 8, chunk: int = 8192, world: bool = True):
    """Draws, per query, one neighbour with probability K(d_k) / Z_K and returns its
    successor (P, ndof) (world frame of the query unless world=False) and its index (P,)."""
    idx, _, wgt = query(db, q, qdot, k, chunk)
    choice = jax.random.categorical(key, jnp.log(wgt), axis=1)
    pick = jnp.take_along_axis(idx, choice[:, None], 1)[:, 0]
    local = db.out[pick]
    return (successor_to_world(local, q) if world else local), pick


_KEYS = ("zp", "zv", "zp_sq", "zv_sq", "out", "cur", "mean_p", "mean_v", "chol_p", "chol_v", "w",
         "sigma")


def save_database(path: str | os.PathLike, db: ExemplarDB) -> Path:
    """Writes the database to an .npz atomically."""
    arrays = {"format": np.str_("physcap-exemplars/2")}
    arrays.update({k: np.asarray(getattr(db, k)) for k in _KEYS})
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


def load_database(path: str | os.PathLike) -> ExemplarDB:
    """Reads a database written by `save_database`."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise FileNotFoundError(f"{p}: exemplar database not found")
    z = read_npz(p)
    for k in ("format",) + _KEYS:
        if k not in z:
            raise ValueError(f"{p}: {k}: missing key")
    if str(z["format"]) != "physcap-exemplars/2":
        raise ValueError(f"{p}: format: expected physcap-exemplars/2")
    return ExemplarDB(**{k: jnp.asarray(z[k]) for k in _KEYS})
