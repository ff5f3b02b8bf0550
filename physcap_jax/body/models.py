"""The two humanoid body models of the thesis: `vondrak13` (Table 3.2) and `vondrak18`
(Table 3.3), as host-side numpy tables.

Conventions: the character stands at the origin facing +x, its left is +y, z is up; in the
rest pose (all joint angles 0) every part frame is aligned with the world frame, arms
hanging at the sides. A part's frame origin is its centre of mass.

Anthropometry. Segment masses, centre-of-mass positions along the segments and radii of
gyration are those of de Leva (1996), "Adjustments to Zatsiorsky-Seluyanov's segment
inertia parameters", J. Biomech. 29(9):1223-1230, male table (mass % of body mass,
CoM % of segment length from the proximal end, radii of gyration % of segment length).
Joint-centre heights follow the usual stature fractions (Drillis & Contini 1966 / Winter,
"Biomechanics and Motor Control of Human Movement"). The default subject is 1.75 m, 75 kg;
`scaled()` scales lengths by height/1.75 and masses by mass/75 (inertias by both).

Joint limits are biomechanically plausible ranges (AAOS / Kapandji style values) in the
Euler orders chosen here; the middle Euler angle of each ball joint is the one with the
smallest range so the parameterisation stays away from gimbal lock.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

__all__ = ["BODY_MODELS", "BOX", "CAPSULE", "DE_LEVA", "GEOM_NAMES", "JOINT_DOFS",
           "MARKER_NAMES", "SPHERE", "BodyModel", "Geom", "Part", "get_body_model"]

D = np.pi / 180.0

# geom type codes shared by collision, rendering and I/O
SPHERE, CAPSULE, BOX = 0, 1, 2
GEOM_NAMES = {"sphere": SPHERE, "capsule": CAPSULE, "box": BOX}

# the 15 evaluation markers (docs/formats.md)
MARKER_NAMES = (
    "pelvis", "thorax", "head", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow",
    "r_wrist", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle",
)

JOINT_DOFS = {"root": 6, "ball": 3, "saddle": 2, "hinge": 1}


@dataclass(frozen=True)
class Geom:
    """A collision/image primitive fixed to a part.

    size: sphere (r, 0, 0); capsule (r, half segment length, 0) along local z; box half extents.
    pos/quat: placement in the part frame (relative to the part's centre of mass), wxyz.
    """

    type: int
    size: tuple
    pos: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Part:
    """One rigid part and the joint that connects it to its parent.

    anchor: world position of the joint centre in the rest pose (root: unused).
    order: Euler axes of the joint DOFs in the parent frame (ball 3, saddle 2, hinge 1);
        a leading '-' is not used: signs are carried by the limits.
    limits: (ndof, 2) radians, lower/upper per DOF in `order`.
    com: world position of the centre of mass in the rest pose.
    inertia: principal moments about the CoM along the part axes (kg m^2).
    """

    name: str
    parent: int
    joint: str
    anchor: tuple
    order: str
    limits: tuple
    mass: float
    com: tuple
    inertia: tuple
    geoms: tuple
    joint_name: str = ""


@dataclass(frozen=True)
class BodyModel:
    """A humanoid: parts in topological order (parent before child), markers, scale."""

    name: str
    parts: tuple
    markers: tuple  # (part index, offset from the part CoM in the part frame) per marker
    height: float = 1.75
    total_mass: float = 75.0
    aliases: dict = field(default_factory=dict)

    @property
    def nbody(self) -> int:
        return len(self.parts)

    @property
    def part_names(self) -> tuple:
        return tuple(p.name for p in self.parts)

    @property
    def ndof(self) -> int:
        return sum(JOINT_DOFS[p.joint] for p in self.parts)

    @property
    def nang(self) -> int:
        """Number of angular joint DOFs (motors), excluding the 6 root DOFs."""
        return self.ndof - 6

    def part_index(self, name: str) -> int:
        name = self.aliases.get(name, name)
        try:
            return self.part_names.index(name)
        except ValueError:
            raise ValueError(f"unknown body part {name!r} of {self.name}") from None

    def dof_slices(self) -> list:
        """Per part, the slice of its joint angles in q (root: slice(0, 6))."""
        out, k = [], 0
        for p in self.parts:
            n = JOINT_DOFS[p.joint]
            out.append(slice(k, k + n))
            k += n
        return out

    def joint_limits(self) -> np.ndarray:
        """(nang, 2) limits of the angular joint DOFs in q order."""
        return np.array([lim for p in self.parts[1:] for lim in p.limits], dtype=float)

    def dof_names(self) -> list:
        names = ["root_x", "root_y", "root_z", "root_rz", "root_ry", "root_rx"]
        for p in self.parts[1:]:
            names += [f"{p.joint_name}_{a}" for a in p.order]
        return names

    def scaled(self, height: float = 1.75, mass: float = 75.0) -> "BodyModel":
        """The same model for a subject of `height` (m) and `mass` (kg)."""
        if not (height > 0 and np.isfinite(height)):
            raise ValueError(f"{self.name}: height must be positive, got {height}")
        if not (mass > 0 and np.isfinite(mass)):
            raise ValueError(f"{self.name}: mass must be positive, got {mass}")
        ls = height / self.height
        ms = mass / self.total_mass

        def sc(v):
            return tuple(float(x) * ls for x in v)

        parts = []
        for p in self.parts:
            geoms = tuple(dataclasses.replace(g, size=sc(g.size), pos=sc(g.pos)) for g in p.geoms)
            parts.append(dataclasses.replace(
                p, anchor=sc(p.anchor), com=sc(p.com), mass=p.mass * ms,
                inertia=tuple(i * ms * ls * ls for i in p.inertia), geoms=geoms))
        markers = tuple((i, sc(o)) for i, o in self.markers)
        return dataclasses.replace(self, parts=tuple(parts), markers=markers, height=height,
                                   total_mass=mass)


# ----------------------------------------------------------------------------------------
# de Leva (1996) male: mass fraction, CoM fraction from proximal end, radii of gyration
# (sagittal, transverse, longitudinal) as fractions of segment length, segment length (m)
# for a 1.741 m subject.
DE_LEVA = {
    "head": (0.0694, 0.5002, (0.303, 0.315, 0.261), 0.2429),
    "upt": (0.1596, 0.5066, (0.505, 0.320, 0.465), 0.2421),
    "mpt": (0.1633, 0.4502, (0.482, 0.383, 0.468), 0.2155),
    "lpt": (0.1117, 0.6115, (0.615, 0.551, 0.587), 0.1457),
    "upper_arm": (0.0271, 0.5772, (0.285, 0.269, 0.158), 0.2817),
    "forearm": (0.0162, 0.4574, (0.276, 0.265, 0.121), 0.2689),
    "hand": (0.0061, 0.7900, (0.628, 0.513, 0.401), 0.0862),
    "thigh": (0.1416, 0.4095, (0.329, 0.329, 0.149), 0.4222),
    "shank": (0.0433, 0.4459, (0.255, 0.249, 0.103), 0.4340),
    "foot": (0.0137, 0.4415, (0.257, 0.245, 0.124), 0.2581),
}
H0, M0 = 1.75, 75.0


def _gyration_inertia(seg: str, mass: float, long_axis: int = 2) -> tuple:
    """Principal moments m (r L)^2; sagittal radius about y, transverse about the third."""
    _, _, (r_sag, r_tr, r_long), length = DE_LEVA[seg]
    length *= H0 / 1.741
    i_sag, i_tr, i_long = (mass * (r * length) ** 2 for r in (r_sag, r_tr, r_long))
    inertia = [0.0, 0.0, 0.0]
    inertia[long_axis] = i_long
    inertia[1] = i_sag
    inertia[3 - long_axis - 1] = i_tr
    return tuple(inertia)


def _box_inertia(mass: float, half: tuple) -> tuple:
    x, y, z = (2 * h for h in half)
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def _capsule(top, bottom, radius, com):
    """Capsule geom between two world points (rest pose), placed relative to `com`."""
    top, bottom, com = (np.asarray(v, float) for v in (top, bottom, com))
    centre = 0.5 * (top + bottom)
    axis = top - bottom
    half = 0.5 * np.linalg.norm(axis)
    axis = axis / np.linalg.norm(axis)
    quat = _quat_from_z(axis)
    return Geom(CAPSULE, (radius, half, 0.0), tuple(centre - com), quat)


def _quat_from_z(axis) -> tuple:
    """wxyz quaternion rotating +z onto unit `axis`."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, axis))
    if c > 1 - 1e-9:
        return (1.0, 0.0, 0.0, 0.0)
    if c < -1 + 1e-9:
        return (0.0, 1.0, 0.0, 0.0)
    v = np.cross(z, axis)
    w = 1.0 + c
    q = np.array([w, *v])
    return tuple(q / np.linalg.norm(q))


def _box(centre, size, com):
    centre, com = np.asarray(centre, float), np.asarray(com, float)
    return Geom(BOX, tuple(0.5 * np.asarray(size, float)), tuple(centre - com))


def _mirror_limits(order: str, limits):
    """Right-side limits from left-side ones: rotations about x and z change sign."""
    out = []
    for ax, (lo, hi) in zip(order, limits):
        out.append((-hi, -lo) if ax in "xz" else (lo, hi))
    return tuple(out)


def _lerp(a, b, t):
    return tuple(np.asarray(a, float) + t * (np.asarray(b, float) - np.asarray(a, float)))


# landmark heights/offsets for the 1.75 m subject (m)
Z_ANKLE, Z_KNEE, Z_HIP = 0.08, 0.50, 0.93
Z_LUMBAR, Z_XIPH, Z_NECK, Z_VERTEX = 1.05, 1.24, 1.48, 1.75
Z_SHOULDER, Z_ELBOW, Z_WRIST, Z_HAND_END = 1.43, 1.105, 0.85, 0.66
Y_HIP, Y_SHOULDER, Y_STERNO = 0.09, 0.185, 0.03

L_SHOULDER = ((-30 * D, 170 * D), (-80 * D, 80 * D), (-170 * D, 60 * D))  # order x z y
L_WRIST = ((-70 * D, 70 * D), (-25 * D, 25 * D), (-80 * D, 80 * D))  # order x y z
SPINE = ((-30 * D, 45 * D), (-30 * D, 30 * D), (-35 * D, 35 * D))  # order y x z
NECK = ((-60 * D, 70 * D), (-45 * D, 45 * D), (-80 * D, 80 * D))
L_HIP_SADDLE = ((-120 * D, 30 * D), (-30 * D, 45 * D))  # order y (pelvis) x (thigh)
L_HIP_BALL = ((-30 * D, 45 * D), (-45 * D, 45 * D), (-120 * D, 30 * D))  # order x z y
KNEE = ((-2 * D, 150 * D),)
ELBOW = ((-150 * D, 2 * D),)  # about y: flexion brings the forearm forward (negative)
L_ANKLE = ((-35 * D, 50 * D), (-25 * D, 25 * D), (-30 * D, 30 * D))  # order y x z
BALL = ((-60 * D, 30 * D),)
L_CLAVICLE = ((-15 * D, 40 * D), (-25 * D, 25 * D))  # order x (torso) z (clavicle)


def _limb_parts(side: str, parent_arm: int, parent_leg: int, hands: bool, feet: bool,
                leg_joint: str):
    """Arm and leg chains of one side (parents inside a chain are fixed by `_chain`)."""
    first = -1
    s = 1.0 if side == "l" else -1.0
    pre = side + "_"
    m = M0
    shoulder = (0.0, s * Y_SHOULDER, Z_SHOULDER)
    elbow = (0.0, s * Y_SHOULDER, Z_ELBOW)
    wrist = (0.0, s * Y_SHOULDER, Z_WRIST)
    hand_end = (0.0, s * Y_SHOULDER, Z_HAND_END)
    hip = (0.0, s * Y_HIP, Z_HIP)
    knee = (0.0, s * Y_HIP, Z_KNEE)
    ankle = (0.0, s * Y_HIP, Z_ANKLE)

    def lim(order, limits):
        return limits if side == "l" else _mirror_limits(order, limits)

    arms = []
    ua_m = DE_LEVA["upper_arm"][0] * m
    ua_com = _lerp(shoulder, elbow, DE_LEVA["upper_arm"][1])
    arms.append(Part(pre + "upper_arm", parent_arm, "ball", shoulder, "xzy",
                     lim("xzy", L_SHOULDER), ua_m, ua_com, _gyration_inertia("upper_arm", ua_m),
                     (_capsule(_lerp(shoulder, elbow, 0.08), _lerp(shoulder, elbow, 0.92), 0.045,
                               ua_com),), pre + "shoulder"))
    fa_frac = DE_LEVA["forearm"][0] + (0 if hands else DE_LEVA["hand"][0])
    fa_m = fa_frac * m
    fa_end = wrist if hands else hand_end
    fa_com = _lerp(elbow, wrist, DE_LEVA["forearm"][1]) if hands else _lerp(elbow, hand_end, 0.5)
    arms.append(Part(pre + "forearm", first, "hinge", elbow, "y", ELBOW, fa_m, fa_com,
                     _gyration_inertia("forearm", fa_m),
                     (_capsule(_lerp(elbow, fa_end, 0.06), _lerp(elbow, fa_end, 0.94), 0.035,
                               fa_com),), pre + "elbow"))
    if hands:
        h_m = DE_LEVA["hand"][0] * m
        h_com = _lerp(wrist, hand_end, 0.45)
        h_geom = _box(_lerp(wrist, hand_end, 0.5), (0.085, 0.03, 0.18), h_com)
        arms.append(Part(pre + "hand", first + 1, "ball", wrist, "xyz", lim("xyz", L_WRIST), h_m,
                         h_com, _box_inertia(h_m, h_geom.size), (h_geom,), pre + "wrist"))
    k0 = -1
    legs = []
    th_m = DE_LEVA["thigh"][0] * m
    th_com = _lerp(hip, knee, DE_LEVA["thigh"][1])
    if leg_joint == "saddle":
        hip_order, hip_lim = "yx", lim("yx", L_HIP_SADDLE)
    else:
        hip_order, hip_lim = "xzy", lim("xzy", L_HIP_BALL)
    legs.append(Part(pre + "thigh", parent_leg, leg_joint, hip, hip_order, hip_lim, th_m, th_com,
                     _gyration_inertia("thigh", th_m),
                     (_capsule(_lerp(hip, knee, 0.1), _lerp(hip, knee, 0.9), 0.065, th_com),),
                     pre + "hip"))
    sh_frac = DE_LEVA["shank"][0] + (0 if feet else DE_LEVA["foot"][0])
    sh_m = sh_frac * m
    sh_com = _lerp(knee, ankle, DE_LEVA["shank"][1])
    bottom = _lerp(knee, ankle, 0.88) if feet else (ankle[0], ankle[1], 0.045)
    legs.append(Part(pre + "shin", k0, "hinge", knee, "y", KNEE, sh_m, sh_com,
                     _gyration_inertia("shank", sh_m),
                     (_capsule(_lerp(knee, ankle, 0.08), bottom, 0.05 if feet else 0.045,
                               sh_com),), pre + "knee"))
    if feet:
        f_m = DE_LEVA["foot"][0] * m * 0.8
        t_m = DE_LEVA["foot"][0] * m * 0.2
        f_centre = (0.045, s * Y_HIP, 0.035)
        f_geom = _box(f_centre, (0.21, 0.09, 0.07), f_centre)
        legs.append(Part(pre + "foot", k0 + 1, "ball", ankle, "yxz", lim("yxz", L_ANKLE), f_m,
                         f_centre, _gyration_inertia("foot", f_m, long_axis=0), (f_geom,),
                         pre + "ankle"))
        t_centre = (0.1825, s * Y_HIP, 0.015)
        t_geom = _box(t_centre, (0.065, 0.09, 0.03), t_centre)
        legs.append(Part(pre + "toes", k0 + 2, "hinge", (0.15, s * Y_HIP, 0.02), "y", BALL, t_m,
                         t_centre, _box_inertia(t_m, t_geom.size), (t_geom,), pre + "ball"))
    return arms, legs


def _vondrak18() -> BodyModel:
    m = M0
    parts = []
    pel_top, pel_bot = Z_LUMBAR, Z_HIP
    pel_com = (0.0, 0.0, pel_top - DE_LEVA["lpt"][1] * (pel_top - pel_bot))
    pel_m = DE_LEVA["lpt"][0] * m
    pel_box = _box((0.0, 0.0, 0.5 * (pel_top + 0.87)), (0.20, 0.32, pel_top - 0.87), pel_com)
    parts.append(Part("pelvis", -1, "root", pel_com, "", (), pel_m, pel_com,
                      _gyration_inertia("lpt", pel_m), (pel_box,), "root"))
    ab_com = (0.0, 0.0, Z_XIPH - DE_LEVA["mpt"][1] * (Z_XIPH - Z_LUMBAR))
    ab_m = DE_LEVA["mpt"][0] * m
    ab_box = _box((0.0, 0.0, 0.5 * (Z_LUMBAR + Z_XIPH)), (0.19, 0.28, Z_XIPH - Z_LUMBAR), ab_com)
    parts.append(Part("abdomen", 0, "ball", (0.0, 0.0, Z_LUMBAR), "yxz", SPINE, ab_m, ab_com,
                      _gyration_inertia("mpt", ab_m), (ab_box,), "spine"))
    th_com = (0.0, 0.0, Z_NECK - DE_LEVA["upt"][1] * (Z_NECK - Z_XIPH))
    th_m = DE_LEVA["upt"][0] * m
    th_box = _box((0.0, 0.0, 0.5 * (Z_XIPH + Z_NECK)), (0.21, 0.34, Z_NECK - Z_XIPH), th_com)
    parts.append(Part("thorax", 1, "ball", (0.0, 0.0, Z_XIPH), "yxz", SPINE, th_m, th_com,
                      _gyration_inertia("upt", th_m), (th_box,), "clavicle"))
    hd_com = (0.0, 0.0, Z_VERTEX - DE_LEVA["head"][1] * (Z_VERTEX - Z_NECK))
    hd_m = DE_LEVA["head"][0] * m
    hd_box = _box((0.01, 0.0, 0.5 * (Z_NECK + Z_VERTEX) + 0.005), (0.2, 0.16, 0.26), hd_com)
    parts.append(Part("head", 2, "ball", (0.0, 0.0, Z_NECK), "yxz", NECK, hd_m, hd_com,
                      _gyration_inertia("head", hd_m), (hd_box,), "neck"))
    r_arm, r_leg = _limb_parts("r", 2, 0, True, True, "saddle")
    l_arm, l_leg = _limb_parts("l", 2, 0, True, True, "saddle")
    for chain in (r_arm, l_arm, r_leg, l_leg):
        parts += _chain(chain, len(parts))
    # the thesis pushes "the torso"; on vondrak18 that is the thorax (scene-file alias)
    return _finish("vondrak18", parts, {"torso": "thorax"})


def _chain(chain, start):
    """Number a parent-first chain from `start`: the first part keeps its parent."""
    out = [chain[0]]
    for i, p in enumerate(chain[1:]):
        out.append(dataclasses.replace(p, parent=start + i))
    return out


def _vondrak13() -> BodyModel:
    m = M0
    parts = []
    pel_com = (0.0, 0.0, Z_LUMBAR - DE_LEVA["lpt"][1] * (Z_LUMBAR - Z_HIP))
    pel_m = DE_LEVA["lpt"][0] * m
    pel_box = _box((0.0, 0.0, 0.5 * (Z_LUMBAR + 0.87)), (0.20, 0.32, Z_LUMBAR - 0.87), pel_com)
    parts.append(Part("pelvis", -1, "root", pel_com, "", (), pel_m, pel_com,
                      _gyration_inertia("lpt", pel_m), (pel_box,), "root"))
    clav_frac = 0.01
    to_m = (DE_LEVA["mpt"][0] + DE_LEVA["upt"][0] - 2 * clav_frac) * m
    to_com = (0.0, 0.0, 1.24)
    to_box = _box((0.0, 0.0, 0.5 * (Z_LUMBAR + Z_NECK)), (0.2, 0.32, Z_NECK - Z_LUMBAR), to_com)
    i_u = _gyration_inertia("upt", DE_LEVA["upt"][0] * m)
    i_m = _gyration_inertia("mpt", DE_LEVA["mpt"][0] * m)
    to_inertia = tuple(a + b + 0.5 * to_m * 0.1 ** 2 * (k < 2) for k, (a, b) in
                       enumerate(zip(i_u, i_m)))
    parts.append(Part("torso", 0, "saddle", (0.0, 0.0, Z_LUMBAR), "yx",
                      (SPINE[0], SPINE[1]), to_m, to_com, to_inertia, (to_box,), "spine"))
    hd_m = DE_LEVA["head"][0] * m
    hd_com = (0.0, 0.0, Z_VERTEX - DE_LEVA["head"][1] * (Z_VERTEX - Z_NECK))
    hd_geom = _capsule((0.01, 0.0, Z_VERTEX - 0.085), (0.01, 0.0, Z_NECK + 0.06), 0.085, hd_com)
    parts.append(Part("head", 1, "ball", (0.0, 0.0, Z_NECK), "yxz", NECK, hd_m, hd_com,
                      _gyration_inertia("head", hd_m), (hd_geom,), "neck"))
    for side in ("r", "l"):
        s = 1.0 if side == "l" else -1.0
        sc = (0.0, s * Y_STERNO, Z_SHOULDER + 0.01)
        sh = (0.0, s * Y_SHOULDER, Z_SHOULDER)
        c_m = clav_frac * m
        c_com = _lerp(sc, sh, 0.5)
        c_geom = _capsule(_lerp(sc, sh, 0.15), sh, 0.035, c_com)
        c_inertia = (c_m * 0.15 ** 2 / 12, c_m * 0.15 ** 2 / 12, c_m * 0.035 ** 2 / 2)
        lim = L_CLAVICLE if side == "l" else _mirror_limits("xz", L_CLAVICLE)
        ci = len(parts)
        parts.append(Part(side + "_clavicle", 1, "saddle", sc, "xz", lim, c_m, c_com, c_inertia,
                          (c_geom,), side + "_clavicle"))
        arm, _ = _limb_parts(side, ci, 0, False, False, "ball")
        parts += _chain(arm, len(parts))
    for side in ("r", "l"):
        _, leg = _limb_parts(side, 0, 0, False, False, "ball")
        parts += _chain(leg, len(parts))
    return _finish("vondrak13", parts, {})


def _finish(name, parts, aliases) -> BodyModel:
    names = [p.name for p in parts]
    idx = {n: i for i, n in enumerate(names)}
    by_joint = {p.joint_name: i for i, p in enumerate(parts)}

    def marker_at(part: str, world):
        p = parts[idx[part]]
        return (idx[part], tuple(np.asarray(world, float) - np.asarray(p.com, float)))

    hip_mid = (0.0, 0.0, Z_HIP)
    head_c = (0.0, 0.0, 0.5 * (Z_NECK + Z_VERTEX) + 0.005)
    wrist = "hand" if "l_hand" in idx else "forearm"
    z_wrist = Z_WRIST
    markers = [marker_at("pelvis", hip_mid),
               marker_at("thorax" if "thorax" in idx else "torso", (0.0, 0.0, Z_NECK)),
               marker_at("head", head_c)]
    for side in ("l", "r"):
        s = 1.0 if side == "l" else -1.0
        markers.append(marker_at(side + "_upper_arm", (0.0, s * Y_SHOULDER, Z_SHOULDER)))
        markers.append(marker_at(side + "_forearm", (0.0, s * Y_SHOULDER, Z_ELBOW)))
        markers.append(marker_at(side + "_" + wrist, (0.0, s * Y_SHOULDER, z_wrist)))
    for side in ("l", "r"):
        s = 1.0 if side == "l" else -1.0
        markers.append(marker_at(side + "_thigh", (0.0, s * Y_HIP, Z_HIP)))
        markers.append(marker_at(side + "_shin", (0.0, s * Y_HIP, Z_KNEE)))
        markers.append(marker_at(side + "_shin", (0.0, s * Y_HIP, Z_ANKLE)))
    del by_joint
    for i, p in enumerate(parts):
        if p.parent >= i:
            raise AssertionError(f"{name}: part {p.name} listed before its parent")
    return BodyModel(name, tuple(parts), tuple(markers), aliases=aliases)


BODY_MODELS = {"vondrak13": _vondrak13(), "vondrak18": _vondrak18()}


def get_body_model(name: str, height: float = 1.75, mass: float = 75.0) -> BodyModel:
    """Body model by name, scaled to a subject of `height` m and `mass` kg."""
    if name not in BODY_MODELS:
        raise ValueError(f"unknown body model {name!r}; known: {sorted(BODY_MODELS)}")
    return BODY_MODELS[name].scaled(height, mass)
