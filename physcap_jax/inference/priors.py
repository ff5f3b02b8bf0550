"""Training data of the tracking priors (thesis 4.2.2.1, 4.3.1): motion-capture clips of
the tracked activity, never the tracked take itself.

A prior clip is a ``motion.npz`` with ``q`` (``physcap retarget`` output, or any motion of
the same body model) or a raw ``.bvh`` / ``.amc`` clip, retargeted here onto the body
model (`mocap.retarget.retarget_clip`). Clips are resampled to the capture's frame rate,
because the exemplar pairs ([q_t, qdot_t], q_{t+1}) are one frame apart.

From them come

- the exemplar database of the active policy / kinematic mocap prior (eq. 4.4-4.5,
  `mocap.exemplars.build_database`);
- the noise scale: the per-DOF root-mean-square frame-to-frame change of q in the
  training data (the "maximum expected difference" the thesis sets Sigma
  proportional to, 4.2.4.1), with floors of 5 mm and 0.01 rad; the yaw change is wrapped;
- the velocity spread of the initial particles (per-DOF standard deviation of qdot).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physcap_jax.io.motion import load_motion

__all__ = ["PriorData", "default_noise", "load_prior_clip", "prior_data"]

POS_FLOOR, ANG_FLOOR = 0.005, 0.01


@dataclass(frozen=True)
class PriorData:
    """Training clips at one rate and what the trackers take from them.

    Attributes:
        clips: tuple of (q, qdot) arrays (T_i, ndof).
        fps: their common rate.
        sigma: (ndof,) per-frame noise scale (module docstring).
        qdot_std: (ndof,) standard deviation of the training velocities.
        names: the clip paths.
    """

    clips: tuple
    fps: float
    sigma: np.ndarray
    qdot_std: np.ndarray
    names: tuple


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def load_prior_clip(path: str | os.PathLike, body_name: str, fps: float):
    """(q, qdot) (T, ndof) of one prior clip at `fps` (module docstring).

    Raises:
        FileNotFoundError: a missing file.
        ValueError: a clip of another body model, one that cannot be retargeted, or one
            shorter than 2 frames at `fps`.
    """
    from physcap_jax.mocap.retarget import pose_velocity, resample, retarget_clip

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: prior clip not found")
    if p.suffix.lower() == ".npz":
        m = load_motion(p)
        if m["body_model"] != body_name:
            raise ValueError(f"{p}: body_model: {m['body_model']!r} is not the tracked body "
                             f"{body_name!r} (retarget the clip onto {body_name}: physcap "
                             "retarget)")
        q, src = np.asarray(m["q"], float), float(m["fps"])
        t_src = np.arange(len(q)) / src
        n = int(np.floor(t_src[-1] * fps + 1e-9)) + 1
        t = np.arange(n) / fps
        q = np.stack([np.interp(t, t_src, c) for c in q.T], -1)
        qd = pose_velocity(q, fps)
    else:
        from physcap_jax.mocap.load import load_clip

        clip = load_clip(p)
        try:
            res = retarget_clip(clip, body_name)
        except (ValueError, KeyError) as e:
            raise ValueError(f"{p}: cannot be retargeted onto {body_name}: {e}") from e
        res = resample(res, fps)
        q, qd = res.q, res.qdot
    if len(q) < 2:
        raise ValueError(f"{p}: fewer than 2 frames at {fps:g} fps")
    return q, qd


def prior_data(paths, body_name: str, fps: float) -> PriorData:
    """Loads the prior clips `paths` at `fps` (see :func:`load_prior_clip`)."""
    clips = tuple(load_prior_clip(p, body_name, fps) for p in paths)
    if not clips:
        raise ValueError("prior data: no clips given")
    d = np.concatenate([np.diff(q, axis=0) for q, _ in clips])
    d[:, 3] = _wrap(d[:, 3])
    d[:, 4:] = _wrap(d[:, 4:])
    sigma = np.sqrt(np.mean(d * d, 0))  # RMS: the expected size of a frame's change
    floor = np.full(sigma.shape, ANG_FLOOR)
    floor[:3] = POS_FLOOR
    sigma = np.maximum(sigma, floor)
    qdot_std = np.concatenate([qd for _, qd in clips]).std(0)
    return PriorData(clips, float(fps), sigma, qdot_std, tuple(str(p) for p in paths))


def default_noise(ndof: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Noise scale and velocity spread without training data (smooth / constant-velocity
    priors only): 1.2 m/s and 2 rad/s root motion, 3 rad/s joints, per frame at `fps`."""
    qdot_std = np.full(ndof, 3.0)
    qdot_std[:3] = 1.2
    qdot_std[3:6] = 2.0
    sigma = np.maximum(qdot_std / fps / 3.0, ANG_FLOOR)
    sigma[:3] = np.maximum(sigma[:3], POS_FLOOR)
    return sigma, qdot_std
