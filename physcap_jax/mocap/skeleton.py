"""Mocap clips: a skeleton (joint tree with rest offsets) and its per-frame world poses.

Every importer (BVH, ASF/AMC) returns a :class:`Clip` in the project's world convention
(docs/formats.md): right-handed, z up, metres. BVH and ASF files are y up; they are turned into the
z-up world by the proper rotation (a cyclic permutation of the axes, det = +1)

    world = Y_UP_TO_Z_UP @ file:  x_world = z_file, y_world = x_file, z_world = y_file,

so the file's forward axis +z becomes the world's +x (the facing direction of our body
models), the file's +x (the performer's left in CMU/SFU/SNU/MASS rest poses) becomes +y
(our left) and the file's up +y becomes +z.

Joint frames. ``rotations[t, j]`` is the world orientation of joint j's frame in world
axes: ``Y_UP_TO_Z_UP @ R_file @ Y_UP_TO_Z_UP.T`` with R_file the global rotation in the
file's axes, so the file's rest pose (all channels zero) has identity frames and
``positions[t, j] = positions[t, parent] + rotations[t, parent] @ offsets[j]``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CMU_UNIT", "FAMILIES", "UNITS", "Y_UP_TO_Z_UP", "Clip", "detect_family", "detect_unit",
    "forward_kinematics", "unit_from_name",
]

# metres per CMU length unit: (1 / 0.45) * 2.54 / 100 (ASF `:units length 0.45` in inches)
CMU_UNIT = 0.056444
UNITS = {"m": 1.0, "cm": 0.01, "inch": 0.0254, "cmu": CMU_UNIT}
FAMILIES = ("cmu", "cmu131", "sfu", "mass", "snu", "asf", "ours", "generic")

# world (z up) <- file (y up): a proper rotation (cyclic axis permutation, det +1)
Y_UP_TO_Z_UP = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

# A standing adult's hip-to-sole length is 0.75-1.0 m; the unit whose implied leg length is
# nearest (in log scale) to this wins. The candidates differ by factors >= 2.2, so a
# skeleton is unambiguous while its leg is within a factor ~1.5 of this value.
_LEG_REF_M = 0.9


@dataclass
class Clip:
    """A mocap clip in the world frame (z up, metres).

    Attributes:
        name: Clip name (file stem).
        joint_names: (J,) joint names in topological order (parent before child).
        parents: (J,) int parent index, -1 for the root.
        offsets: (J, 3) rest offset of each joint from its parent, in the parent's frame
            (world axes of the rest pose), metres. Root: 0.
        positions: (T, J, 3) world joint positions, metres.
        rotations: (T, J, 3, 3) world orientation of each joint's frame.
        fps: Frame rate (1 / frame time; snapped to the nearest integer within 0.1 %).
        end_sites: joint name -> (T, 3) world position of its end site (BVH ``End Site``,
            ASF end of a leaf bone).
        unit: Metres per file length unit.
        source: The file (and ASF, ``"clip.amc|skeleton.asf"``).
        skeleton: Family: one of FAMILIES ("cmu", "cmu131", "sfu", "mass", "snu", "asf",
            "ours", "generic").
        end_offsets: joint name -> (3,) rest offset of its end site (metres, world axes).
        meta: Extra information (e.g. {"body_model": "vondrak18", "height": 1.75} for
            BVH files written by :func:`physcap_jax.mocap.bvh.write_motion_bvh`).
    """

    name: str
    joint_names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray
    fps: float
    end_sites: dict[str, np.ndarray] = field(default_factory=dict)
    unit: float = 1.0
    source: str = ""
    skeleton: str = "generic"
    end_offsets: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def times(self) -> np.ndarray:
        """(T,) frame times in seconds, frame 0 at t = 0."""
        return np.arange(self.n_frames) / self.fps

    def index(self, name: str) -> int:
        """Index of a joint by name (ValueError naming the clip if unknown)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise ValueError(f"{self.source or self.name}: no joint named {name!r}") from None

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1) -> "Clip":
        """A copy restricted to frames ``start:stop:step`` (fps divided by ``step``)."""
        sl = slice(start, stop, step)
        pos = self.positions[sl]
        if pos.shape[0] == 0:
            raise ValueError(f"{self.source or self.name}: frames {start}:{stop} is empty")
        return dataclasses.replace(
            self, positions=pos, rotations=self.rotations[sl],
            end_sites={k: v[sl] for k, v in self.end_sites.items()}, fps=self.fps / step)


def snap_fps(frame_time: float) -> float:
    """1 / frame_time, snapped to the nearest integer when within 0.1 % (0.008333 -> 120)."""
    fps = 1.0 / frame_time
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) <= 1e-3 * r else float(fps)


def unit_from_name(unit: str | float, source: str = "") -> float | None:
    """Metres per file unit from a name ("m", "cm", "inch", "cmu"), a number, or "auto"."""
    if isinstance(unit, (int, float)) and not isinstance(unit, bool):
        if not (np.isfinite(unit) and unit > 0):
            raise ValueError(f"{source}: unit must be a positive number of metres, got {unit}")
        return float(unit)
    u = str(unit).strip().lower()
    if u == "auto":
        return None
    aliases = {"metre": "m", "meter": "m", "metres": "m", "meters": "m", "centimetre": "cm",
               "centimeter": "cm", "in": "inch", "inches": "inch"}
    u = aliases.get(u, u)
    if u in UNITS:
        return UNITS[u]
    try:
        return unit_from_name(float(u), source)
    except ValueError:
        raise ValueError(f"{source}: unit: expected auto, m, cm, inch, cmu or metres per "
                         f"unit, got {unit!r}") from None


def rest_positions(parents: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(J, 3) joint positions of the rest pose (all rotations identity), root at 0."""
    pos = np.zeros_like(offsets)
    for j, p in enumerate(parents):
        if p >= 0:
            pos[j] = pos[p] + offsets[j]
    return pos


def detect_unit(parents: np.ndarray, offsets_file: np.ndarray, end_offsets_file=(),
                end_parents=(), up_axis: int = 1) -> tuple[float, float]:
    """Guesses metres per file unit from the rest skeleton's leg length.

    The leg length is the depth of the lowest joint or end site below the root along the
    file's up axis in the rest pose (hip to sole). The candidate unit (metre, centimetre,
    inch, CMU unit) whose implied length is nearest to 0.9 m in log scale is returned.

    Args:
        parents: (J,) parent indices.
        offsets_file: (J, 3) offsets in file units and axes.
        end_offsets_file: (E, 3) end-site offsets; end_parents: (E,) their joints.
        up_axis: The file's up axis (1 for y-up BVH/ASF).

    Returns:
        (metres per unit, leg length in file units).
    """
    with np.errstate(over="ignore", invalid="ignore"):  # absurd offsets: the reader checks
        rest = rest_positions(np.asarray(parents), np.asarray(offsets_file, float))
        pts = [rest[:, up_axis]]
        if len(end_parents):
            ends = rest[np.asarray(end_parents)] + np.asarray(end_offsets_file, float)
            pts.append(ends[:, up_axis])
        leg = float(-np.min(np.concatenate(pts)))
    if not (leg > 0 and math.isfinite(leg)):
        return 1.0, leg
    names = list(UNITS)
    err = [abs(np.log(leg * UNITS[n] / _LEG_REF_M)) for n in names]
    return UNITS[names[int(np.argmin(err))]], leg


_FAMILY_RULES = (
    ("ours", lambda s: {"pelvis", "l_thigh", "r_thigh", "head"} <= s),
    ("mass", lambda s: any(n.startswith("Character1_") for n in s)),
    ("cmu131", lambda s: {"LeftHip", "LeftKnee", "LeftAnkle"} <= s),
    ("cmu", lambda s: {"LHipJoint", "LeftUpLeg", "Neck1"} <= s),
    ("snu", lambda s: {"LeftShoulder1", "LeftToes"} <= s or {"RightToes", "LeftUpLeg"} <= s),
    ("sfu", lambda s: {"LeftUpLeg", "LeftToeBase", "Neck"} <= s and "LHipJoint" not in s),
    ("asf", lambda s: {"lfemur", "ltibia", "lhumerus"} <= s),
)


def detect_family(joint_names) -> str:
    """Skeleton family ("cmu", "cmu131", "sfu", "mass", "snu", "asf", "ours", "generic")."""
    s = set(joint_names)
    for fam, rule in _FAMILY_RULES:
        if rule(s):
            return fam
    return "generic"


def forward_kinematics(parents: np.ndarray, offsets: np.ndarray, local_rot: np.ndarray,
                       root_pos: np.ndarray, local_pos: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions and frames, vectorised over frames.

    Args:
        parents: (J,) parent indices, topological order.
        offsets: (J, 3) rest offsets (parent frame).
        local_rot: (T, J, 3, 3) rotation of each joint relative to its parent (root: world).
        root_pos: (T, 3) world root positions.
        local_pos: optional (T, J, 3): per-frame offsets replacing ``offsets`` (joints with
            position channels); NaN entries fall back to ``offsets``.

    Returns:
        positions (T, J, 3), rotations (T, J, 3, 3).
    """
    T, J = local_rot.shape[:2]
    pos = np.empty((T, J, 3))
    rot = np.empty((T, J, 3, 3))
    for j, p in enumerate(parents):
        if p < 0:
            pos[:, j] = root_pos
            rot[:, j] = local_rot[:, j]
            continue
        off = offsets[j] if local_pos is None else local_pos[:, j]
        pos[:, j] = pos[:, p] + np.einsum("tij,tj->ti", rot[:, p], np.broadcast_to(off, (T, 3)))
        rot[:, j] = rot[:, p] @ local_rot[:, j]
    return pos, rot



