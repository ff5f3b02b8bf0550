"""Retargeting motion capture onto the thesis body models (`vondrak13`, `vondrak18`).

Pipeline (see docs/mocap_retarget.md for the measured accuracy):

1. Correspondence. Every source skeleton is read through the canonical joint names of
   `physcap_jax.mocap.markers.canonical_joints` (pelvis, neck, l_shoulder, ..., l_toe_end).
   Targets are the 15 evaluation markers of the clip (`clip_markers`) matched to our
   15 markers, plus the extra points toe (ball of the foot), toe end and hand end where the
   body model has the part and the clip has the joint (end points only when the clip's bone
   to them is longer than 2 cm; CMU's zero-length end sites carry no information).
   Segment directions (thigh, shin, foot, toes, upper arm, forearm, hand, hip line,
   shoulder line, hip-mid -> shoulder-mid trunk axis) are matched as unit vectors too, so
   that short bones weigh as much as long ones.
2. Scaling (`scale=`):
   - "none": the 1.75 m default model (or `height`).
   - "height": `BodyModel.scaled(h)` with the height estimated from the skeleton:
     h = 1.75 m * (clip thigh + shin + trunk + upper arm + forearm) / (ours, same bones),
     trunk = hip-joint midpoint -> shoulder-joint midpoint; bone lengths are medians over
     frames, left/right averaged.
   - "segments" (default): the height-scaled model, then every part scaled along its rest
     axes to the clip's bone lengths (`scale_segments`): thigh, shin, upper arm, forearm
     along their long axis, foot isotropically, hip width and shoulder width laterally,
     abdomen+thorax (vondrak13: torso) vertically so that hip -> shoulder height matches.
     Masses stay those of the height-scaled model. The result is a subject-specific model
     (its per-part scales are written to motion.npz as `body_scale`).
3. Marker calibration (`calibrate=True`): pelvis, thorax and head markers are not joint
   centres and different skeletons put them at different places (CMU's `Hips` sits about
   10 cm above the hip joints, its cgspeed BVH `Neck` 12 cm low). After a first IK pass
   with these three markers down-weighted, each one's offset in its part's frame is set to
   the median over frames of the clip marker expressed in our fitted part frame (a rigid
   virtual-marker calibration, as in marker-based mocap), and IK runs again.
4. Inverse kinematics per frame: optimistix Levenberg-Marquardt on the residuals
   (weighted point differences in m; 0.1 m x unit-direction differences; optional 0.1 m x
   rotation-matrix differences for parts with orientation targets; 0.03 x (q - q_prev) for
   the rotational DOFs, a weak temporal prior that fixes unobservable twists; 1.0 x the
   joint-limit violation in rad). Frames run sequentially in `jax.lax.scan` chunks, each
   frame warm-started from the previous one's solution; the first frame is solved by
   repeating it through a whole chunk (from the rest pose placed at the clip's hips and
   heading).
5. Velocities: qdot by central differences (one-sided at the ends) of root position and
   joint angles; the root angular velocity (world axes, the `Kinematics` convention) from
   log(R_{t+1} R_{t-1}^T) / (2 dt).
6. Contacts: a part is in contact when the lowest point of its geoms is within
   `contact_height` (3 cm) of the ground plane z = `ground` and its CoM moves slower
   than `contact_speed` (0.4 m/s). `ground="auto"` (default) estimates the floor height
   as the median over frames of the body's lowest geom point (the stance foot), clipped
   to +-5 cm of z = 0 (our feet do not sit exactly on a clip's floor: 1.4 cm above it on
   CMU 02_01; with it, at least one foot is in contact in 99 % of that walk's frames,
   37 % with z = 0); it is written to motion.npz as `ground_height`.

The output stays in the clip's own world frame (no re-centring), so our markers can be
compared with the clip's markers directly.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from physcap_jax.body.kinematics import ROOT_ORDER, Kinematics
from physcap_jax.body.models import (
    CAPSULE,
    MARKER_NAMES,
    SPHERE,
    BodyModel,
    get_body_model,
)
from physcap_jax.body.scaling import (
    BONES,
    MIN_END_LENGTH,
    SIDES,
    bone_lengths,
    estimate_height,
    rest_points,
    scale_segments,
    segment_scales,
)
from physcap_jax.math.rotations import (
    euler_to_mat_np,
    mat_to_quat_np,
    quat_to_mat_np,
    so3_log_np,
)
from physcap_jax.mocap.markers import canonical_joints, canonical_positions, clip_markers

__all__ = [
    "RetargetResult", "Retargeter", "retarget_clip", "retarget_points", "pose_velocity",
    "contacts", "lowest_points", "resample", "make_problem", "get_retargeter",
]

CALIBRATED = ("pelvis", "thorax", "head")



# ----------------------------------------------------------------------------------------
# the IK problem
def _direction_pairs(names: list) -> list:
    """Index pairs (a, b) or pseudo-points for the direction residuals present in `names`."""
    idx = {n: i for i, n in enumerate(names)}
    pairs = []
    for s in SIDES:
        for a, b in BONES.values():
            if f"{s}_{a}" in idx and f"{s}_{b}" in idx:
                pairs.append(({idx[f"{s}_{a}"]: 1.0}, {idx[f"{s}_{b}"]: 1.0}))
    pairs.append(({idx["r_hip"]: 1.0}, {idx["l_hip"]: 1.0}))
    pairs.append(({idx["r_shoulder"]: 1.0}, {idx["l_shoulder"]: 1.0}))
    pairs.append(({idx["l_hip"]: 0.5, idx["r_hip"]: 0.5},
                  {idx["l_shoulder"]: 0.5, idx["r_shoulder"]: 0.5}))
    return pairs


@dataclass
class _Problem:
    """Host-side description of one clip's IK problem (arrays are traced in the solver)."""

    names: list
    part: np.ndarray  # (K,) int
    local: np.ndarray  # (K, 3) offsets in the part frame (from the CoM)
    weight: np.ndarray  # (K,)
    dir_mat: np.ndarray  # (nd, K): direction = dir_mat @ points
    dir_weight: np.ndarray  # (nd,)


class Retargeter:
    """Compiled per-frame IK for one body-model topology (any scale of it).

    The geometry (anchors, point offsets, weights) is passed as traced arrays, so a
    Retargeter compiles once per model and number of points and serves any clip, scale and
    marker calibration with the same point layout.

    Args:
        body_name: "vondrak13" or "vondrak18".
        chunk: frames per compiled `lax.scan` call.
        max_steps: Levenberg-Marquardt steps per frame.
    """

    def __init__(self, body_name: str = "vondrak18", chunk: int = 16, max_steps: int = 12,
                 prior_weight: float = 0.005, limit_weight: float = 1.0,
                 dir_weight: float = 0.1, rot_weight: float = 0.1):
        self.body_name = body_name
        self.template = get_body_model(body_name)
        self.kin = Kinematics(self.template)
        self.chunk = int(chunk)
        self.max_steps = int(max_steps)
        self.prior_weight = float(prior_weight)
        self.limit_weight = float(limit_weight)
        self.dir_weight = float(dir_weight)
        self.rot_weight = float(rot_weight)
        lim = self.template.joint_limits()
        self.lo, self.hi = lim[:, 0], lim[:, 1]
        self._solve_chunk = jax.jit(self._chunk_impl)

    # -- kinematics with traced geometry --------------------------------------------------
    def _points(self, geom, q):
        pos, mats = self.kin.forward_mats(q, geom["anchor_parent"], geom["anchor_child"])
        part = geom["part"]
        return pos[part] + jnp.einsum("kij,kj->ki", mats[part], geom["local"]), mats

    def _residual(self, q, args):
        geom, tgt, tdir, rot_tgt, q_prev = args
        pts, mats = self._points(geom, q)
        r_pos = geom["weight"][:, None] * (pts - tgt)
        d = geom["dir_mat"] @ pts
        u = d / jnp.sqrt(jnp.sum(d * d, -1, keepdims=True) + 1e-12)
        r_dir = self.dir_weight * geom["dir_weight"][:, None] * (u - tdir)
        r_rot = self.rot_weight * geom["rot_weight"][:, None, None] * (mats - rot_tgt)
        r_prior = self.prior_weight * (q[3:] - q_prev[3:])
        a = q[6:]
        r_lim = self.limit_weight * (jax.nn.relu(geom["lo"] - a) + jax.nn.relu(a - geom["hi"]))
        return jnp.concatenate([r_pos.ravel(), r_dir.ravel(), r_rot.ravel(), r_prior, r_lim])

    def _chunk_impl(self, geom, q_init, tgt, tdir, rot_tgt):
        # normal equations + Cholesky: ~5x faster than the default QR for 43 unknowns
        solver = optx.LevenbergMarquardt(rtol=1e-5, atol=1e-6,
                                         linear_solver=lx.Normal(lx.Cholesky()))
        fn = self._residual

        def step(q_prev, x):
            t, td, rt = x
            args = (geom, t, td, rt, q_prev)
            sol = optx.least_squares(fn, solver, q_prev, args, max_steps=self.max_steps,
                                     throw=False)
            q = sol.value
            r = fn(q, args)
            return q, (q, jnp.sum(r * r))

        _, (qs, cost) = jax.lax.scan(step, q_init, (tgt, tdir, rot_tgt))
        return qs, cost

    # -- host API -----------------------------------------------------------------------
    def geometry(self, body: BodyModel, prob: _Problem, rot_weight=None) -> dict:
        kin = Kinematics(body)
        self._names = list(prob.names)
        f = jnp.float32
        rw = np.zeros(body.nbody) if rot_weight is None else np.asarray(rot_weight, float)
        return {
            "anchor_parent": jnp.asarray(kin.anchor_parent, f),
            "anchor_child": jnp.asarray(kin.anchor_child, f),
            "part": jnp.asarray(prob.part, jnp.int32), "local": jnp.asarray(prob.local, f),
            "weight": jnp.asarray(prob.weight, f), "dir_mat": jnp.asarray(prob.dir_mat, f),
            "dir_weight": jnp.asarray(prob.dir_weight, f), "rot_weight": jnp.asarray(rw, f),
            "lo": jnp.asarray(self.lo, f), "hi": jnp.asarray(self.hi, f),
        }

    def solve(self, geom: dict, targets: np.ndarray, q0: np.ndarray, rot_targets=None,
              progress=None, first_frame=True) -> np.ndarray:
        """Sequential IK over frames.

        Args:
            geom: `geometry()` output.
            targets: (T, K, 3) target points.
            q0: (ndof,) initial guess for frame 0.
            rot_targets: (T, B, 3, 3) part orientation targets (used where rot_weight > 0).
            progress: optional callable(n_frames_done) for a progress bar.
            first_frame: solve frame 0 from several limb configurations first (each by
                repeating frame 0 through one chunk), keeping per limb the best one.

        Returns:
            q (T, ndof) and the final cost sum(r^2) per frame (T,).
        """
        T = targets.shape[0]
        C = self.chunk
        dm = np.asarray(geom["dir_mat"])
        d = np.einsum("dk,tkj->tdj", dm, targets)
        tdir = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        if rot_targets is None:
            rot_targets = np.broadcast_to(np.eye(3), (T, self.kin.nbody, 3, 3))
        f = np.float32
        run = self._solve_chunk
        q = jnp.asarray(q0, f)
        if first_frame:
            rep = lambda a: np.repeat(a[:1], C, 0).astype(f)
            args = (rep(targets), rep(tdir), rep(rot_targets))
            cands = [np.asarray(run(geom, jnp.asarray(c, f), *args)[0][-1])
                     for c in self._start_poses(np.asarray(q0, float))]
            q = jnp.asarray(self._best_limbs(geom, cands, targets[0]), f)
            q = run(geom, q, *args)[0][-1]
        out, costs = [], []
        for s in range(0, T, C):
            e = min(s + C, T)
            qs, cost = run(geom, q, *(_pad(a, s, e, C) for a in (targets, tdir, rot_targets)))
            out.append(np.asarray(qs[: e - s]))
            costs.append(np.asarray(cost[: e - s]))
            q = qs[e - s - 1]
            if progress is not None:
                progress(e - s)
        return np.concatenate(out, 0).astype(float), np.concatenate(costs, 0).astype(float)

    def _limb_dofs(self):
        """name -> (dof indices, point-name prefixes) for the four limbs."""
        names = self.template.part_names
        sl = self.template.dof_slices()
        out = {}
        for s in SIDES:
            for limb, parts in (("arm", ("clavicle", "upper_arm", "forearm", "hand")),
                                ("leg", ("thigh", "shin", "foot", "toes"))):
                idx = [i for p in parts if f"{s}_{p}" in names
                       for i in range(sl[names.index(f"{s}_{p}")].start,
                                      sl[names.index(f"{s}_{p}")].stop)]
                pts = ("elbow", "wrist", "hand_end") if limb == "arm" else (
                    "knee", "ankle", "toe", "toe_end")
                out[f"{s}_{limb}"] = (np.array(idx), tuple(f"{s}_{p}" for p in pts))
        return out

    def _start_poses(self, q0):
        """Frame-0 starting poses: the rest pose and arms abducted / forward / up, legs
        straight or flexed (joint angles by name; signs follow the rest-frame axes)."""
        dn = self.template.dof_names()
        cands = []
        for arm_x, arm_y, hip_y, knee in ((0, 0, 0, 0), (1.4, 0, -0.6, 1.0),
                                          (0, -1.4, 0, 0.3), (0.3, -2.6, -1.2, 1.5)):
            q = q0.copy()
            for s, sign in (("l", 1.0), ("r", -1.0)):
                for name, v in ((f"{s}_shoulder_x", sign * arm_x), (f"{s}_shoulder_y", arm_y),
                                (f"{s}_hip_y", hip_y), (f"{s}_knee_y", knee),
                                (f"{s}_elbow_y", -0.3)):
                    if name in dn:
                        q[dn.index(name)] = v
            cands.append(q)
        return cands

    def _best_limbs(self, geom, cands, target):
        """Combine candidate solutions: per limb the one with the smallest point error."""
        qs = np.stack(cands)
        pos, mats = self.kin.forward_np(qs, geom["anchor_parent"], geom["anchor_child"])
        part = np.asarray(geom["part"])
        pts = pos[:, part] + np.einsum("tkij,kj->tki", mats[:, part], np.asarray(geom["local"]))
        w = np.asarray(geom["weight"])
        err = np.sum(w * np.linalg.norm(pts - target[None], axis=-1), -1)
        best = qs[int(np.argmin(err))].copy()
        names = self._names
        for dofs, pnames in self._limb_dofs().values():
            k = [names.index(n) for n in pnames if n in names]
            e = np.sum(w[k] * np.linalg.norm(pts[:, k] - target[None, k], axis=-1), -1)
            best[dofs] = qs[int(np.argmin(e)), dofs]
        return best

    def forward(self, geom: dict, q: np.ndarray):
        """Body CoM positions (T, B, 3) and orientations wxyz (T, B, 4) of poses q (T, ndof)."""
        pos, mats = self.kin.forward_np(q, geom["anchor_parent"], geom["anchor_child"])
        return pos, mat_to_quat_np(mats)


def _pad(a, s, e, n):
    """Frames a[s:e] padded to n by repeating the last one (float32)."""
    return np.concatenate([a[s:e], np.repeat(a[e - 1:e], n - (e - s), 0)]).astype(np.float32)


def make_problem(body: BodyModel, available: dict, bone_len: dict | None = None,
                 weights: dict | None = None) -> tuple[_Problem, dict]:
    """Correspondence table for `body`: our points vs the clip's points of the same name.

    Args:
        body: the (scaled) body model.
        available: name -> bool, whether the clip provides the point.
        bone_len: clip bone lengths (placement of virtual end points).
        weights: per-name weight overrides.

    Returns:
        The problem and the rest points of `body` (name -> (part, world)).
    """
    pts = rest_points(body, bone_len)
    com = np.array([p.com for p in body.parts])
    names = list(MARKER_NAMES) + [n for n in pts if n not in MARKER_NAMES]
    part = np.array([pts[n][0] for n in names])
    local = np.array([pts[n][1] - com[pts[n][0]] for n in names])
    w = np.array([(1.0 if n in MARKER_NAMES else 0.5) * bool(available.get(n, False))
                  for n in names])
    for n, v in (weights or {}).items():
        if n in names:
            w[names.index(n)] *= v
    pairs = _direction_pairs(names)
    dm = np.zeros((len(pairs), len(names)))
    dw = np.zeros(len(pairs))
    for r, (a, b) in enumerate(pairs):
        for k, v in a.items():
            dm[r, k] -= v
        for k, v in b.items():
            dm[r, k] += v
        dw[r] = float(all(w[k] > 0 for k in list(a) + list(b)))
    return _Problem(names, part, local, w, dm, dw), pts


# ----------------------------------------------------------------------------------------
@dataclass
class RetargetResult:
    """A retargeted motion in the clip's world frame (arrays are numpy)."""

    body: BodyModel
    fps: float
    q: np.ndarray  # (T, ndof)
    qdot: np.ndarray  # (T, ndof)
    joints: np.ndarray  # (T, 15, 3) our markers
    target: np.ndarray  # (T, 15, 3) the clip's markers
    body_pos: np.ndarray  # (T, B, 3)
    body_quat: np.ndarray  # (T, B, 4)
    com: np.ndarray  # (T, 3)
    contact: np.ndarray  # (T, B) bool
    body_scale: np.ndarray  # (B, 3) per-part scale relative to the height-scaled model
    info: dict = field(default_factory=dict)

    @property
    def marker_error(self) -> np.ndarray:
        """(T, 15) Euclidean distance (m) between our and the clip's markers."""
        return np.linalg.norm(self.joints - self.target, axis=-1)

    def motion_arrays(self) -> dict:
        """The motion.npz keys (docs/formats.md) plus qdot, target_joints, errors, scale."""
        err = self.marker_error
        return {
            "fps": float(self.fps), "body_model": self.body.name, "joints": self.joints,
            "q": self.q, "qdot": self.qdot, "body_pos": self.body_pos,
            "body_quat": self.body_quat, "contact": self.contact, "com": self.com,
            "height": float(self.body.height), "mass": float(self.body.total_mass),
            "body_scale": self.body_scale, "target_joints": self.target,
            "marker_error": err, "marker_error_mean_m": float(err.mean()),
            "marker_offsets": np.array([o for _, o in self.body.markers]),
            "ground_height": float(self.info.get("contact_params", (0.0,))[0]),
        }


_RETARGETERS: dict = {}


def get_retargeter(body_name: str) -> Retargeter:
    """Shared compiled Retargeter per body model (compiles once per process)."""
    if body_name not in _RETARGETERS:
        _RETARGETERS[body_name] = Retargeter(body_name)
    return _RETARGETERS[body_name]


def _initial_pose(kin: Kinematics, target_markers: np.ndarray) -> np.ndarray:
    """Rest pose placed at the clip's hip midpoint with the clip's heading (frame 0)."""
    m = target_markers
    l_hip, r_hip = m[MARKER_NAMES.index("l_hip")], m[MARKER_NAMES.index("r_hip")]
    y = l_hip - r_hip
    yaw = np.arctan2(-y[0], y[1])
    body = kin.body
    rest_hip_mid = 0.5 * (np.asarray(body.parts[body.part_index("l_thigh")].anchor)
                          + np.asarray(body.parts[body.part_index("r_thigh")].anchor))
    off = np.asarray(body.parts[0].com) - rest_hip_mid
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    q = np.zeros(kin.ndof)
    q[0:3] = 0.5 * (l_hip + r_hip) + rz @ off
    q[3] = yaw
    return q


def retarget_points(body_name: str, points: dict, markers: np.ndarray, fps: float, *,
                    scale: str = "segments", height: float | None = None, mass: float = 75.0,
                    calibrate: bool = True, frames: dict | None = None,
                    orient_weight: float = 0.3, rotations: np.ndarray | None = None,
                    rot_weight: np.ndarray | None = None, ground: float | str = "auto",
                    contact_height: float = 0.03, contact_speed: float = 0.4,
                    retargeter: Retargeter | None = None, progress=None) -> RetargetResult:
    """Retargets named 3D points onto a body model.

    Args:
        body_name: "vondrak13" | "vondrak18".
        points: canonical joint name -> (T, 3) world positions (m, z up). Used for bone
            lengths and the extra points (l_toe, l_toe_end, l_hand_end, ...).
        markers: (T, 15, 3) the clip's 15 evaluation markers (targets of our markers).
        fps: frame rate.
        scale: "none" | "height" | "segments" (module docstring).
        height: subject height in m; None estimates it from the skeleton (unless "none",
            which then means 1.75 m).
        calibrate: calibrate the pelvis/thorax/head marker offsets (module docstring).
        frames: optional canonical joint name -> (T, 3, 3) world orientations of the clip's
            joint frames; with `calibrate`, parts rigidly tied to one (`ORIENT_JOINT`) get
            orientation targets R_clip C in the second pass, C = the rotation nearest to
            sum_t R_clip^T R_ours over the first pass (parts whose first-pass misfit after
            alignment exceeds 15 degrees median are left out).
        orient_weight: weight of those orientation residuals.
        rotations: optional (T, B, 3, 3) world orientation targets of our parts, used where
            `rot_weight` (B,) > 0 (synthetic tests; real clips leave it None).
        progress: optional callable(n) called with frames done.

    Returns:
        A RetargetResult.
    """
    if scale not in ("none", "height", "segments"):
        raise ValueError(f"scale must be none, height or segments, got {scale!r}")
    markers = np.asarray(markers, float)
    T = markers.shape[0]
    if markers.shape != (T, 15, 3) or T < 1:
        raise ValueError(f"markers: expected shape (T, 15, 3), got {markers.shape}")
    if not np.all(np.isfinite(markers)):
        raise ValueError("markers: contain NaN or inf")
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    pts = {n: markers[:, i] for i, n in enumerate(MARKER_NAMES)}
    for k, v in points.items():
        if k == "head" or k in MARKER_NAMES:
            continue
        v = np.asarray(v, float)
        if v.shape != (T, 3) or not np.all(np.isfinite(v)):
            raise ValueError(f"points: {k}: expected finite ({T}, 3) positions, got shape "
                             f"{v.shape}")
        pts[k] = v
    for k in ("l_hip", "r_hip", "l_knee", "r_knee", "l_shoulder", "r_shoulder"):
        pts.setdefault(k, markers[:, MARKER_NAMES.index(k)])
    lengths = bone_lengths(pts)
    if height is None:
        height = 1.75 if scale == "none" else estimate_height(pts, body_name)
    body = get_body_model(body_name, height=height, mass=mass)
    scales = np.ones((body.nbody, 3))
    if scale == "segments":
        scales = segment_scales(body, lengths)
        body = scale_segments(body, scales)
    available = {n: True for n in MARKER_NAMES}
    for s in SIDES:
        if f"{s}_toe" in pts:
            available[f"{s}_toe"] = True
        for end, bone in (("toe_end", "toes"), ("hand_end", "hand")):
            if f"{s}_{end}" in pts and lengths.get(f"{s}_{bone}", 0.0) > MIN_END_LENGTH:
                available[f"{s}_{end}"] = True
    rt = retargeter or get_retargeter(body_name)
    if rt.body_name != body_name:
        raise ValueError(f"retargeter is for {rt.body_name}, not {body_name}")
    w_first = {n: 0.2 for n in CALIBRATED} if calibrate else None
    prob, _ = make_problem(body, available, lengths, w_first)
    targets = np.stack([pts.get(n, np.zeros((T, 3))) for n in prob.names], 1)
    geom = rt.geometry(body, prob, rot_weight)
    q0 = _initial_pose(Kinematics(body), markers[0])
    t0 = time.perf_counter()
    info_orient = {}
    n_pass = 2 if calibrate else 1
    prog = None if progress is None else (lambda n: progress(n / n_pass))
    q, cost = rt.solve(geom, targets, q0, rotations, progress=prog)
    if calibrate:
        pos, mats = rt.kin.forward_np(q, geom["anchor_parent"], geom["anchor_child"])
        new_markers = list(body.markers)
        for n in CALIBRATED:
            k = MARKER_NAMES.index(n)
            pi = body.markers[k][0]
            local = np.einsum("tji,tj->ti", mats[:, pi], markers[:, k] - pos[:, pi])
            new_markers[k] = (pi, tuple(float(v) for v in np.median(local, 0)))
        body = dataclasses.replace(body, markers=tuple(new_markers))
        prob, _ = make_problem(body, available, lengths)
        if frames and rotations is None and orient_weight > 0:
            rotations, rot_weight, spread = _orientation_targets(body, mats, frames,
                                                                 orient_weight)
            info_orient = {body.part_names[i]: float(v) for i, v in spread.items()}
        geom = rt.geometry(body, prob, rot_weight)
        q, cost = rt.solve(geom, targets, q[0], rotations, progress=prog, first_frame=False)
    ik_time = time.perf_counter() - t0
    pos, quat, joints = _states(body, q)
    masses = np.array([p.mass for p in body.parts])
    com = np.einsum("tbi,b->ti", pos, masses) / masses.sum()
    qdot = pose_velocity(q, fps)
    if isinstance(ground, str):
        if ground != "auto":
            raise ValueError(f"ground must be a height in m or 'auto', got {ground!r}")
        low = lowest_points(body, pos, quat).min(1)
        ground = float(np.clip(np.percentile(low, GROUND_PERCENTILE), -0.05, 0.05))
    contact = contacts(body, pos, quat, fps, ground, contact_height, contact_speed)
    info = {"height": float(height), "scale": scale, "calibrated": bool(calibrate),
            "bone_lengths": lengths, "ik_s": ik_time, "ik_s_per_frame": ik_time / (T * n_pass),
            "orientation_misfit_deg": info_orient, "cost": cost,
            "contact_params": (float(ground), contact_height, contact_speed),
            "points": [n for n, w in zip(prob.names, prob.weight) if w > 0]}
    return RetargetResult(body, float(fps), q, qdot, joints, markers, pos, quat, com, contact,
                          scales, info)


# our part -> the canonical joint whose frame carries that segment
ORIENT_JOINT = {"pelvis": "pelvis", "abdomen": "spine", "thorax": "chest", "torso": "chest",
                "head": "head"}
for _s in SIDES:
    ORIENT_JOINT.update({f"{_s}_{a}": f"{_s}_{b}" for a, b in (
        ("clavicle", "clavicle"), ("upper_arm", "shoulder"), ("forearm", "elbow"),
        ("hand", "wrist"), ("thigh", "hip"), ("shin", "knee"), ("foot", "ankle"),
        ("toes", "toe"))})
MAX_ORIENT_MISFIT_DEG = 15.0
GROUND_PERCENTILE = 50.0  # of the body's per-frame lowest point: the stance foot


def _orientation_targets(body: BodyModel, mats: np.ndarray, frames: dict, weight: float):
    """Orientation targets R_clip C per part from a first IK pass (see retarget_points).

    Returns:
        targets (T, B, 3, 3), weights (B,), and per used part the median misfit (deg).
    """
    T, B = mats.shape[:2]
    tgt = np.broadcast_to(np.eye(3), (T, B, 3, 3)).copy()
    w = np.zeros(B)
    spread = {}
    for i, name in enumerate(body.part_names):
        c = ORIENT_JOINT.get(name)
        if c is None or c not in frames:
            continue
        rc = np.asarray(frames[c], float)
        u, _, vt = np.linalg.svd(np.einsum("tji,tjk->ik", rc, mats[:, i]))
        d = np.sign(np.linalg.det(u @ vt))
        align = u @ np.diag([1.0, 1.0, d]) @ vt
        pred = rc @ align
        rel = np.einsum("tji,tjk->tik", pred, mats[:, i])
        ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
        med = float(np.median(ang))
        spread[i] = med
        if med <= MAX_ORIENT_MISFIT_DEG:
            tgt[:, i] = pred
            w[i] = weight
    return tgt, w, spread


def retarget_clip(clip, body_name: str = "vondrak18", **kwargs) -> RetargetResult:
    """Retargets a `physcap_jax.mocap.skeleton.Clip` (any importer) onto a body model.

    Keyword arguments go to `retarget_points`. The clip's 15 evaluation markers
    (`clip_markers`) are the targets of ours; other canonical joints give the extra points.
    """

    markers = np.asarray(clip_markers(clip), float)
    points, frames = {}, {}
    if clip.skeleton != "ours":
        points = canonical_positions(clip)
        frames = {c: clip.rotations[:, j] for c, j in canonical_joints(clip).items()}
    kwargs.setdefault("frames", frames)
    return retarget_points(body_name, points, markers, float(clip.fps), **kwargs)


def _states(body: BodyModel, q: np.ndarray):
    """Part positions (T, B, 3), quaternions wxyz (T, B, 4) and the 15 markers (T, 15, 3)."""
    pos, mats = Kinematics(body).forward_np(q)
    part = np.array([i for i, _ in body.markers])
    off = np.array([o for _, o in body.markers], float)
    joints = pos[:, part] + np.einsum("tkij,kj->tki", mats[:, part], off)
    return pos, mat_to_quat_np(mats), joints


def resample(res: RetargetResult, fps: float) -> RetargetResult:
    """The result at another frame rate: q and the clip's markers linearly interpolated at
    t = i / fps within the clip's time span, then FK, velocities and contacts recomputed."""
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    T = res.q.shape[0]
    t_src = np.arange(T) / res.fps
    n = int(np.floor(t_src[-1] * fps + 1e-9)) + 1
    t = np.arange(n) / fps
    interp = lambda a: np.stack([np.interp(t, t_src, c) for c in a.reshape(T, -1).T], -1
                                ).reshape((n,) + a.shape[1:])
    q = interp(res.q)
    target = interp(res.target)
    pos, quat, joints = _states(res.body, q)
    masses = np.array([p.mass for p in res.body.parts])
    com = np.einsum("tbi,b->ti", pos, masses) / masses.sum()
    ci = res.info.get("contact_params", (0.0, 0.03, 0.4))
    return dataclasses.replace(
        res, fps=float(fps), q=q, qdot=pose_velocity(q, fps), joints=joints, target=target,
        body_pos=pos, body_quat=quat, com=com, contact=contacts(res.body, pos, quat, fps, *ci))


# ----------------------------------------------------------------------------------------
def pose_velocity(q: np.ndarray, fps: float) -> np.ndarray:
    """qdot (T, ndof) of a pose trajectory by central differences (one-sided at the ends).

    Root angular velocity (q-dot[3:6]) is the world angular velocity of the pelvis,
    log(R_{t+1} R_{t-1}^T) / (2 dt), the `Kinematics` convention; the other entries are
    time derivatives of q.
    """
    q = np.asarray(q, float)
    T = q.shape[0]
    if T < 2:
        return np.zeros_like(q)
    dt = 1.0 / fps
    qd = np.gradient(q, dt, axis=0)
    rot = euler_to_mat_np(q[:, 3:6], ROOT_ORDER)
    nxt = np.concatenate([rot[1:], rot[-1:]])
    prv = np.concatenate([rot[:1], rot[:-1]])
    span = np.full(T, 2.0 * dt)
    span[0] = span[-1] = dt
    rel = np.einsum("tij,tkj->tik", nxt, prv)  # R_next R_prev^T (world-frame increment)
    qd[:, 3:6] = so3_log_np(rel) / span[:, None]
    return qd


def contacts(body: BodyModel, pos: np.ndarray, quat: np.ndarray, fps: float,
             ground: float = 0.0, height: float = 0.03, speed: float = 0.4) -> np.ndarray:
    """(T, B) bool: the part's lowest geom point within `height` of z = `ground` and its
    CoM speed (central differences) below `speed` m/s."""
    T, B = pos.shape[:2]
    low = lowest_points(body, pos, quat)
    v = np.linalg.norm(np.gradient(pos, 1.0 / fps, axis=0), axis=-1) if T > 1 else np.zeros(
        (T, B))
    return (low - ground < height) & (v < speed)


def lowest_points(body: BodyModel, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(T, B) height of the lowest point of each part's geoms."""
    T, B = pos.shape[:2]
    mats = quat_to_mat_np(quat)
    low = np.full((T, B), np.inf)
    for i, p in enumerate(body.parts):
        for g in p.geoms:
            gm = np.einsum("tij,jk->tik", mats[:, i], quat_to_mat_np(g.quat))
            c = pos[:, i] + np.einsum("tij,j->ti", mats[:, i], np.asarray(g.pos))
            if g.type == SPHERE:
                z = c[:, 2] - g.size[0]
            elif g.type == CAPSULE:
                a = gm[:, 2, 2] * g.size[1]
                z = c[:, 2] - np.abs(a) - g.size[0]
            else:
                z = c[:, 2] - np.abs(gm[:, 2, :]) @ np.asarray(g.size)
            low[:, i] = np.minimum(low[:, i], z)
    return low
