"""Acclaim ASF (skeleton) and AMC (motion) files, as in the CMU motion capture database.

Kinematics (Acclaim convention, written for column vectors): a bone b has an ``axis``
rotation C_b (its local frame in the rest pose, from ``axis ax ay az ORDER``) and per frame
the motion M_b (the AMC values of its ``dof`` list). With the Acclaim row-vector order
``v' = v R_1 R_2 R_3`` an order "XYZ" is the column-vector product Rz Ry Rx, both for C
and for M (dof "rx ry rz"). The bone's world rotation is

    R_b = R_parent(b) C_b M_b C_b^-1,   root: R_root = C_root M_root C_root^-1,

its start is its parent's end (the root position for the root's children) and its end is
start + R_b (length_b direction_b): ``direction`` is given in world axes of the rest pose.
The clip's joints are the bone starts (joint "root" = the AMC root translation) with the
frames R_b; leaf bones' ends are end sites. Axes and units become the z-up metre world of
:mod:`physcap_jax.mocap.skeleton` (ASF files are y up like BVH). The length unit is
detected from the leg length like for BVH; for CMU (``:units length 0.45``, i.e. lengths
in inches / 0.45) it is 0.0254 / 0.45 = 0.056444 m.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physcap_jax.math.rotations import axis_rot_np
from physcap_jax.mocap.skeleton import (
    Y_UP_TO_Z_UP,
    Clip,
    detect_unit,
    forward_kinematics,
    unit_from_name,
)

__all__ = ["AsfSkeleton", "read_amc", "read_asf"]


@dataclass
class AsfSkeleton:
    """An ASF skeleton in file axes and units (``unit`` metres per length unit).

    names: "root" then the bones, parent first; parents: (J,) indices; direction (J, 3)
    unit vectors, length (J,); axis (J, 3, 3) the rotations C; dofs: per joint the AMC
    channel names ("rx", ...; root: the ``order`` list, e.g. TX TY TZ RX RY RZ).
    """

    path: str
    names: list[str]
    parents: np.ndarray
    direction: np.ndarray
    length: np.ndarray
    axis: np.ndarray
    dofs: list[list[str]]
    unit: float
    angle_deg: bool = True
    fps: float = 120.0


_ROOT_DOFS = ("TX", "TY", "TZ", "RX", "RY", "RZ")


def _euler_column(order: str, angles_deg) -> np.ndarray:
    """Acclaim order "XYZ" (row vectors, v R_x R_y R_z) as a column-vector matrix: the
    reversed intrinsic product R_z R_y R_x of `physcap_jax.math.rotations` (angles in
    degrees)."""
    R = np.eye(3)
    for ax, a in zip(order.upper(), angles_deg):
        R = axis_rot_np("XYZ".index(ax), np.deg2rad(a)) @ R
    return R


def read_asf(path: str | os.PathLike, unit: str | float = "auto") -> AsfSkeleton:
    """Parses an ASF skeleton.

    Raises:
        FileNotFoundError: no such file.
        ValueError: ``"<file>:<line>: <problem>"``.
    """
    src = os.fspath(path)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"{src}: ASF file not found")
    with open(src, encoding="utf-8", errors="replace") as f:
        lines = f.read().splitlines()
    section = None
    bones: dict[str, dict] = {}
    cur: dict | None = None
    root = {"order": ["TX", "TY", "TZ", "RX", "RY", "RZ"], "axis": "XYZ",
            "orientation": [0.0, 0.0, 0.0]}
    hierarchy: list[tuple[int, list[str]]] = []
    angle_deg = True
    fps = 120.0

    def err(ln: int, msg: str) -> ValueError:
        return ValueError(f"{src}:{ln}: {msg}")

    def floats(ln: int, toks: list[str], n: int, what: str) -> list[float]:
        try:
            v = [float(t) for t in toks[:n]]
        except ValueError:
            raise err(ln, f"{what}: expected {n} numbers, found {' '.join(toks)!r}") from None
        if len(v) != n or not all(math.isfinite(x) for x in v):
            raise err(ln, f"{what}: expected {n} finite numbers, found {' '.join(toks)!r}")
        return v

    def order(ln: int, text: str, what: str) -> str:
        o = text.upper()
        if len(o) != 3 or sorted(o) != ["X", "Y", "Z"]:
            raise err(ln, f"{what}: rotation order must be a permutation of XYZ, got {text!r}")
        return o

    for ln, line in enumerate(lines, 1):
        s = line.split("#", 1)[0].split()
        if not s:
            continue
        if s[0].startswith(":"):
            section = s[0][1:].lower()
            continue
        key = s[0].lower()
        if len(s) < 2 and key in ("angle", "samplerate", "framerate", "order", "axis",
                                  "orientation", "name", "direction", "length"):
            raise err(ln, f"{key}: value missing")
        if section == "units":
            if key == "angle":
                angle_deg = s[1].lower().startswith("deg")
            elif key == "samplerate" or key == "framerate":
                fps = floats(ln, s[1:], 1, key)[0]
                if not fps > 0:
                    raise err(ln, f"{key}: must be > 0, got {fps:g}")
        elif section == "root":
            if key == "order":
                root["order"] = [t.upper() for t in s[1:]]
                bad = [t for t in root["order"] if t not in _ROOT_DOFS]
                if bad or len(set(root["order"])) != len(root["order"]):
                    raise err(ln, "root order: each of TX TY TZ RX RY RZ at most once, got "
                                  f"{' '.join(s[1:])!r}")
            elif key == "axis":
                root["axis"] = order(ln, s[1], "root axis")
            elif key == "orientation":
                root["orientation"] = floats(ln, s[1:], 3, "root orientation")
        elif section == "bonedata":
            if key == "begin":
                cur = {"line": ln, "dof": [], "axis": np.eye(3), "length": 0.0,
                       "direction": np.zeros(3)}
            elif key == "end":
                if cur is None or "name" not in cur:
                    raise err(ln, "bone without a name")
                bones[cur["name"]] = cur
                cur = None
            elif cur is None:
                continue
            elif key == "name":
                cur["name"] = s[1]
            elif key == "direction":
                cur["direction"] = np.array(floats(ln, s[1:], 3, "direction"))
            elif key == "length":
                cur["length"] = floats(ln, s[1:], 1, "length")[0]
            elif key == "axis":
                a = floats(ln, s[1:], 3, "axis")
                o = order(ln, s[4], "axis") if len(s) > 4 else "XYZ"
                cur["axis"] = _euler_column(o, a)
            elif key == "dof":
                dof = [t.lower() for t in s[1:]]
                bad = [d for d in dof if d not in ("rx", "ry", "rz")]
                if bad:
                    raise err(ln, f"bone {cur.get('name', '?')!r}: unsupported dof {bad[0]!r} "
                                  "(only rx, ry, rz)")
                if len(set(dof)) != len(dof):
                    raise err(ln, f"bone {cur.get('name', '?')!r}: a dof appears twice")
                cur["dof"] = dof
        elif section == "hierarchy":
            if key in ("begin", "end"):
                continue
            hierarchy.append((ln, s))
    if not bones:
        raise err(len(lines), "no :bonedata bones (not an ASF file?)")
    if not hierarchy:
        raise err(len(lines), "no :hierarchy section")
    children: dict[str, list[str]] = {}
    for ln, s in hierarchy:
        for c in [s[0]] + s[1:]:
            if c != "root" and c not in bones:
                raise err(ln, f"hierarchy names unknown bone {c!r}")
        children.setdefault(s[0], []).extend(s[1:])
    names, parents = ["root"], [-1]
    stack = [(c, 0) for c in reversed(children.get("root", []))]
    while stack:
        b, p = stack.pop()
        if b in names:
            raise err(hierarchy[0][0], f"bone {b!r} appears twice in the hierarchy")
        names.append(b)
        parents.append(p)
        j = len(names) - 1
        stack += [(c, j) for c in reversed(children.get(b, []))]
    J = len(names)
    direction = np.zeros((J, 3))
    length = np.zeros(J)
    axis = np.tile(np.eye(3), (J, 1, 1))
    dofs: list[list[str]] = [list(root["order"])]
    axis[0] = _euler_column(root["axis"], root["orientation"])
    for j, b in enumerate(names[1:], 1):
        d = bones[b]
        with np.errstate(over="ignore"):
            n = np.linalg.norm(d["direction"])
        if not np.isfinite(n):
            raise err(d["line"], f"bone {b!r}: direction too large")
        if d["length"] > 0 and not n > 0:
            raise err(d["line"], f"bone {b!r}: zero direction")
        direction[j] = d["direction"] / n if n > 0 else 0.0
        length[j] = d["length"]
        axis[j] = d["axis"]
        dofs.append(d["dof"])
    u = unit_from_name(unit, src)
    if u is None:
        offs = np.zeros((J, 3))
        for j in range(1, J):
            if parents[j] > 0:
                offs[j] = direction[parents[j]] * length[parents[j]]
        ends = [j for j in range(1, J) if j not in parents]
        u, _ = detect_unit(np.array(parents), offs,
                           [direction[j] * length[j] for j in ends], ends)
    return AsfSkeleton(src, names, np.array(parents), direction, length, axis, dofs, u,
                       angle_deg, fps)


def read_amc(path: str | os.PathLike, skel: AsfSkeleton) -> Clip:
    """Reads an AMC motion of ``skel`` into a :class:`Clip` (world z up, metres).

    Raises:
        FileNotFoundError: no such file.
        ValueError: ``"<file>:<line>: <problem>"``: unknown bone, wrong value count,
            missing bones in a frame (truncated file), non-numeric or NaN values.
    """
    src = os.fspath(path)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"{src}: AMC file not found")
    with open(src, encoding="utf-8", errors="replace") as f:
        lines = f.read().splitlines()
    index = {n: j for j, n in enumerate(skel.names)}
    frames: list[dict[int, list[str]]] = []
    frame_lines: list[int] = []
    deg = skel.angle_deg
    for ln, line in enumerate(lines, 1):
        s = line.split("#", 1)[0].split()
        if not s:
            continue
        if s[0].startswith(":"):
            if s[0].upper() == ":RADIANS":
                deg = False
            elif s[0].upper() == ":DEGREES":
                deg = True
            continue
        if len(s) == 1 and s[0].isdigit():
            frames.append({})
            frame_lines.append(ln)
            continue
        if not frames:
            raise ValueError(f"{src}:{ln}: bone values before the first frame number")
        j = index.get(s[0])
        if j is None:
            raise ValueError(f"{src}:{ln}: unknown bone {s[0]!r} (not in {skel.path})")
        if len(s) - 1 != len(skel.dofs[j]):
            raise ValueError(f"{src}:{ln}: bone {s[0]!r} has {len(s) - 1} values, its ASF dof "
                             f"declares {len(skel.dofs[j])}")
        if j in frames[-1]:
            raise ValueError(f"{src}:{ln}: bone {s[0]!r} twice in frame {len(frames)}")
        frames[-1][j] = (ln, s[1:])
    if not frames:
        raise ValueError(f"{src}:{len(lines)}: no frames")
    J = len(skel.names)
    need = [j for j in range(J) if skel.dofs[j]]
    for k, fr in enumerate(frames):
        if len(fr) != len(need):
            miss = [skel.names[j] for j in need if j not in fr]
            ln = frame_lines[k + 1] - 1 if k + 1 < len(frames) else len(lines)
            raise ValueError(f"{src}:{ln}: frame {k + 1} (line {frame_lines[k]}) lacks bones "
                             f"{', '.join(miss[:4])}{' ...' if len(miss) > 4 else ''}"
                             f"{' (file truncated?)' if k + 1 == len(frames) else ''}")
    T = len(frames)
    root_pos = np.zeros((T, 3))
    local = np.tile(np.eye(3), (T, J, 1, 1))
    for j in need:
        try:
            vals = np.array([fr[j][1] for fr in frames], dtype=np.float64)
        except ValueError:
            for fr in frames:
                ln, toks = fr[j]
                for t in toks:
                    try:
                        float(t)
                    except ValueError:
                        raise ValueError(f"{src}:{ln}: not a number: {t!r}") from None
            raise
        if not np.all(np.isfinite(vals)):
            k = int(np.argwhere(~np.isfinite(vals))[0, 0])
            raise ValueError(f"{src}:{frames[k][j][0]}: NaN or inf in bone "
                             f"{skel.names[j]!r}")
        M = np.tile(np.eye(3), (T, 1, 1))
        for c, d in enumerate(skel.dofs[j]):
            d = d.lower()
            if d.startswith("t"):
                root_pos[:, "xyz".index(d[1])] = vals[:, c]
                continue
            a = np.deg2rad(vals[:, c]) if deg else vals[:, c]
            M = axis_rot_np("xyz".index(d[1]), a) @ M
        C = skel.axis[j]
        local[:, j] = C @ M @ C.T
    P, u = Y_UP_TO_Z_UP, skel.unit
    offsets = np.zeros((J, 3))
    for j in range(1, J):
        p = skel.parents[j]
        if p > 0:
            offsets[j] = P @ (skel.direction[p] * skel.length[p]) * u
    local_w = P @ local @ P.T
    end_sites, end_offsets = {}, {}
    with np.errstate(over="ignore", invalid="ignore"):  # checked below
        positions, rotations = forward_kinematics(skel.parents, offsets, local_w,
                                                  root_pos @ P.T * u)
        for j in range(1, J):
            if j in skel.parents:
                continue
            o = P @ (skel.direction[j] * skel.length[j]) * u
            end_offsets[skel.names[j]] = o
            end_sites[skel.names[j]] = positions[:, j] + np.einsum("tij,j->ti", rotations[:, j],
                                                                   o)
    if not (np.all(np.isfinite(positions)) and all(np.all(np.isfinite(e))
                                                   for e in end_sites.values())):
        raise ValueError(f"{src}: joint positions overflow (lengths or root positions too "
                         f"large in it or {skel.path})")
    return Clip(name=Path(src).stem, joint_names=tuple(skel.names), parents=skel.parents,
                offsets=offsets, positions=positions, rotations=rotations, fps=skel.fps,
                end_sites=end_sites, unit=u, source=f"{src}|{skel.path}", skeleton="asf",
                end_offsets=end_offsets)
