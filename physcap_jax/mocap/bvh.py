"""BVH (Biovision hierarchy) reading and writing.

Reading: a small parser of our own (no dependency): the HIERARCHY is tokenised line by
line, the MOTION block is converted with numpy in one go. It honours every joint's channel
list: any order of ``Xrotation/Yrotation/Zrotation`` (the listed order is the order of
intrinsic rotations, R = R_1(a_1) R_2(a_2) R_3(a_3), as in the BVH convention), position
channels on the root and on any other joint (their values replace the joint's OFFSET
components, as MotionBuilder and Blender interpret them; missing position channels keep
the OFFSET), and End Sites. The file is y up; the clip is turned into the z-up world
(:data:`physcap_jax.mocap.skeleton.Y_UP_TO_Z_UP`: file +z forward -> world +x, file +x ->
world +y, file +y up -> world +z) and into metres.

Why not a library: bvhio 1.5.4 parses all bundled files, but pulls PyGLM and
spatial-transform, has per-frame Python object FK, accepts a MOTION block whose lines do
not match the hierarchy's channel count without complaint and reports a truncated file as a
bare IndexError; `bvh` 0.3 is a tokenizer without FK. Errors here name file and line.

Writing (:func:`write_bvh`): standard syntax (HIERARCHY, ROOT/JOINT/End Site, OFFSET,
CHANNELS, MOTION, Frames, Frame Time), y up (the inverse of the import rotation, so a
written clip re-imports to the same world positions), root with 6 channels
``Xposition Yposition Zposition Zrotation Yrotation Xrotation``, other joints 3 rotation
channels in the same order (6 channels, positions first, on joints whose offset from the
parent changes over time), lengths in centimetres by default.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physcap_jax.math.rotations import axis_rot_np
from physcap_jax.mocap.skeleton import (
    Y_UP_TO_Z_UP,
    Clip,
    detect_family,
    detect_unit,
    forward_kinematics,
    snap_fps,
    unit_from_name,
)

__all__ = ["BvhData", "bvh_local_rotations", "parse_bvh", "read_bvh", "write_bvh"]

_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")


@dataclass
class BvhData:
    """The raw content of a BVH file (file axes and units).

    Attributes:
        names: (J,) joint names; parents: (J,) parent indices (-1 root).
        offsets: (J, 3) OFFSET values. channels: per joint the list of channel names.
        motion: (T, C) channel values in file order. frame_time: seconds.
        end_parents / end_offsets: End Sites (joint index, OFFSET) in file order.
        lines: (T,) 1-based line number of each frame (for messages).
    """

    path: str
    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    motion: np.ndarray
    frame_time: float
    end_parents: list[int] = field(default_factory=list)
    end_offsets: list[np.ndarray] = field(default_factory=list)
    lines: np.ndarray | None = None

    def channel_slices(self) -> list[slice]:
        out, k = [], 0
        for ch in self.channels:
            out.append(slice(k, k + len(ch)))
            k += len(ch)
        return out


class _Tokens:
    def __init__(self, path: str, lines: list[str]):
        self.path = path
        self.toks: list[tuple[str, int]] = []
        self.motion_line = None
        for i, line in enumerate(lines):
            s = line.split()
            if s and s[0] == "MOTION":
                self.motion_line = i
                break
            self.toks += [(t, i + 1) for t in s]
        self.i = 0

    def error(self, msg: str, line: int | None = None) -> ValueError:
        if line is None:
            line = self.toks[min(self.i, len(self.toks) - 1)][1] if self.toks else 1
        return ValueError(f"{self.path}:{line}: {msg}")

    def next(self, what: str) -> tuple[str, int]:
        if self.i >= len(self.toks):
            raise self.error(f"unexpected end of HIERARCHY, expected {what}")
        t = self.toks[self.i]
        self.i += 1
        return t

    def expect(self, word: str) -> int:
        t, ln = self.next(repr(word))
        if t != word:
            raise self.error(f"expected {word!r}, found {t!r}", ln)
        return ln

    def number(self, what: str) -> float:
        t, ln = self.next(what)
        try:
            v = float(t)
        except ValueError:
            raise self.error(f"expected a number for {what}, found {t!r}", ln) from None
        if not math.isfinite(v):
            raise self.error(f"{what} is {t}", ln)
        return v

    def name_rest_of_line(self, keyword_line: int) -> str:
        parts = []
        while self.i < len(self.toks) and self.toks[self.i][1] == keyword_line \
                and self.toks[self.i][0] != "{":
            parts.append(self.toks[self.i][0])
            self.i += 1
        if not parts:
            raise self.error("joint without a name", keyword_line)
        return "_".join(parts)


@dataclass
class _Hierarchy:
    """The HIERARCHY section as it is parsed (lists grow joint by joint, file order)."""

    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[list[float]] = field(default_factory=list)
    channels: list[list[str]] = field(default_factory=list)
    end_parents: list[int] = field(default_factory=list)
    end_offsets: list[np.ndarray] = field(default_factory=list)


def parse_bvh(path: str | os.PathLike) -> BvhData:
    """Parses a BVH file without converting axes or units.

    Raises:
        FileNotFoundError: no such file.
        ValueError: ``"<file>:<line>: <problem>"`` (syntax, channel count, truncated or
            non-finite motion data).
    """
    src, lines = _read_lines(path)
    tk = _Tokens(src, lines)
    h = _parse_hierarchy(tk)
    if tk.motion_line is None:
        raise ValueError(f"{src}:{len(lines)}: no MOTION section (file truncated?)")
    n_frames, frame_time, first = _parse_motion_header(src, lines, tk.motion_line + 1)
    data_lines = _frame_lines(src, lines, first, n_frames)
    motion = _parse_frames(src, data_lines, h)
    return BvhData(src, h.names, np.array(h.parents), np.array(h.offsets, float), h.channels,
                   motion, frame_time, h.end_parents, h.end_offsets,
                   np.array([ln for ln, _ in data_lines]))


def _read_lines(path: str | os.PathLike) -> tuple[str, list[str]]:
    """The file name and its lines."""
    src = os.fspath(path)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"{src}: BVH file not found")
    try:
        with open(src, encoding="utf-8", errors="replace") as f:
            return src, f.read().splitlines()
    except OSError as e:
        raise ValueError(f"{src}: cannot read BVH file ({e.strerror})") from None


# --------------------------------------------------------------------------- HIERARCHY


def _parse_hierarchy(tk: _Tokens) -> _Hierarchy:
    """``HIERARCHY ROOT name { ... }``: one root joint and everything below it."""
    if not tk.toks or tk.toks[0][0] != "HIERARCHY":
        raise ValueError(f"{tk.path}:1: not a BVH file (expected 'HIERARCHY')")
    tk.i = 1
    h = _Hierarchy()
    t, ln = tk.next("ROOT")
    if t != "ROOT":
        raise tk.error(f"expected ROOT, found {t!r}", ln)
    _parse_joint(tk, h, -1, ln)
    if tk.i < len(tk.toks):
        t, ln = tk.toks[tk.i]
        raise tk.error(f"unexpected {t!r} after the root joint (one ROOT per file is "
                       "supported)", ln)
    return h


def _parse_joint(tk: _Tokens, h: _Hierarchy, parent: int, kw_line: int) -> None:
    """A joint after its ROOT/JOINT keyword: name, ``{``, OFFSET, CHANNELS, then child
    joints and End Sites up to the closing ``}`` (recursive)."""
    name = tk.name_rest_of_line(kw_line)
    if name in h.names:
        raise tk.error(f"duplicate joint name {name!r}", kw_line)
    tk.expect("{")
    j = len(h.names)
    h.names.append(name)
    h.parents.append(parent)
    h.offsets.append(_parse_offset(tk))
    h.channels.append(_parse_channels(tk, name))
    while True:
        t, ln = tk.next("JOINT, End Site or '}'")
        if t == "}":
            return
        if t == "JOINT":
            _parse_joint(tk, h, j, ln)
        elif t == "End":
            tk.expect("Site")
            tk.expect("{")
            h.end_parents.append(j)
            h.end_offsets.append(np.array(_parse_offset(tk)))
            tk.expect("}")
        else:
            raise tk.error(f"joint {name!r}: unexpected {t!r}", ln)


def _parse_offset(tk: _Tokens) -> list[float]:
    """``OFFSET x y z``."""
    tk.expect("OFFSET")
    return [tk.number("OFFSET x"), tk.number("OFFSET y"), tk.number("OFFSET z")]


def _parse_channels(tk: _Tokens, name: str) -> list[str]:
    """``CHANNELS n c_1 ... c_n`` of joint ``name``: the channel names, checked against n
    and for repeats."""
    t, ln = tk.next("CHANNELS")
    if t != "CHANNELS":
        raise tk.error(f"joint {name!r}: expected CHANNELS, found {t!r}", ln)
    t, ln = tk.next("channel count")
    try:
        n = int(t)
    except ValueError:
        raise tk.error(f"joint {name!r}: channel count must be an integer, found {t!r}",
                       ln) from None
    ch = []
    while tk.i < len(tk.toks) and tk.toks[tk.i][0] in _CHANNELS:
        ch.append(tk.toks[tk.i][0])
        tk.i += 1
    if len(ch) != n:
        raise tk.error(f"joint {name!r}: CHANNELS declares {n} channels but lists "
                       f"{len(ch)} ({' '.join(ch) or 'none'})", ln)
    if len(set(ch)) != len(ch):
        raise tk.error(f"joint {name!r}: repeated channel in {' '.join(ch)}", ln)
    return ch


# --------------------------------------------------------------------------- MOTION


def _parse_motion_header(src: str, lines: list[str], start: int) -> tuple[int, float, int]:
    """``Frames: N`` and ``Frame Time: DT`` from line index ``start`` on.

    Returns:
        (N, DT, index of the line after the header).
    """
    i = start
    n_frames = frame_time = None
    while i < len(lines) and (n_frames is None or frame_time is None):
        s = lines[i].strip()
        i += 1
        if not s:
            continue
        key, _, val = s.partition(":")
        try:
            if key.strip() == "Frames":
                n_frames = int(val)
            elif key.strip() == "Frame Time":
                frame_time = float(val)
            else:
                raise ValueError
        except ValueError:
            raise ValueError(f"{src}:{i}: expected 'Frames: N' and 'Frame Time: DT', found "
                             f"{s[:40]!r}") from None
    if n_frames is None or frame_time is None:
        raise ValueError(f"{src}:{len(lines)}: MOTION section truncated before 'Frames' "
                         "and 'Frame Time'")
    if n_frames < 1:
        raise ValueError(f"{src}:{i}: Frames must be >= 1, got {n_frames}")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"{src}:{i}: Frame Time must be > 0, got {frame_time}")
    return n_frames, frame_time, i


def _frame_lines(src: str, lines: list[str], start: int, n_frames: int
                 ) -> list[tuple[int, list[str]]]:
    """(1-based line number, tokens) of the non-blank lines from index ``start``: exactly
    ``n_frames`` of them."""
    data_lines = []
    for k in range(start, len(lines)):
        s = lines[k].split()
        if s:
            data_lines.append((k + 1, s))
    if len(data_lines) < n_frames:
        last = data_lines[-1][0] if data_lines else start
        raise ValueError(f"{src}:{last}: motion section truncated: 'Frames: {n_frames}' but "
                         f"only {len(data_lines)} frame lines")
    if len(data_lines) > n_frames:
        raise ValueError(f"{src}:{data_lines[n_frames][0]}: more frame lines than "
                         f"'Frames: {n_frames}'")
    return data_lines


def _parse_frames(src: str, data_lines: list[tuple[int, list[str]]], h: _Hierarchy
                  ) -> np.ndarray:
    """(T, C) channel values of the frame lines: C per line as the hierarchy declares,
    numbers, finite."""
    n_ch = sum(len(c) for c in h.channels)
    for ln, s in data_lines:
        if len(s) != n_ch:
            raise ValueError(f"{src}:{ln}: frame has {len(s)} values but the hierarchy "
                             f"declares {n_ch} channels")
    try:
        motion = np.array([s for _, s in data_lines], dtype=np.float64)
    except ValueError:
        for ln, s in data_lines:
            for t in s:
                try:
                    float(t)
                except ValueError:
                    raise ValueError(f"{src}:{ln}: not a number: {t!r}") from None
        raise
    if not np.all(np.isfinite(motion)):
        f_, c_ = (int(v) for v in np.argwhere(~np.isfinite(motion))[0])
        j, k = _channel_owner(h.channels, c_)
        raise ValueError(f"{src}:{data_lines[f_][0]}: frame {f_}: NaN or inf in joint "
                         f"{h.names[j]!r} channel {h.channels[j][k]}")
    return motion


def _channel_owner(channels: list[list[str]], c: int) -> tuple[int, int]:
    for j, ch in enumerate(channels):
        if c < len(ch):
            return j, c
        c -= len(ch)
    raise IndexError(c)


def bvh_local_rotations(data: BvhData) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local rotations and local offsets in file axes and units.

    Returns:
        local_rot (T, J, 3, 3) (R = product of the joint's rotation channels in listed
        order), local_pos (T, J, 3) (OFFSET with position channels substituted).
    """
    T, J = data.motion.shape[0], len(data.names)
    rot = np.tile(np.eye(3), (T, J, 1, 1))
    pos = np.tile(data.offsets[None], (T, 1, 1))
    for j, sl in enumerate(data.channel_slices()):
        vals = data.motion[:, sl]
        for k, ch in enumerate(data.channels[j]):
            axis = "XYZ".index(ch[0])
            if ch.endswith("rotation"):
                rot[:, j] = rot[:, j] @ axis_rot_np(axis, np.deg2rad(vals[:, k]))
            else:
                pos[:, j, axis] = vals[:, k]
    return rot, pos


def read_bvh(path: str | os.PathLike, unit: str | float = "auto") -> Clip:
    """Reads a BVH file into a :class:`Clip` (world z up, metres).

    Args:
        path: The file.
        unit: "auto" (from the rest skeleton's leg length), "m", "cm", "inch", "cmu" or
            metres per file unit.
    """
    data = parse_bvh(path)
    src = data.path
    u = unit_from_name(unit, src)
    if u is None:
        u, _ = detect_unit(data.parents, data.offsets, data.end_offsets, data.end_parents)
    P = Y_UP_TO_Z_UP
    end_sites, end_offsets = {}, {}
    with np.errstate(over="ignore", invalid="ignore"):  # huge numbers: checked below
        rot_f, pos_f = bvh_local_rotations(data)
        local_rot = P @ rot_f @ P.T
        local_pos = np.einsum("ij,tkj->tki", P, pos_f) * u
        offsets = (data.offsets @ P.T) * u
        offsets[0] = 0.0
        positions, rotations = forward_kinematics(data.parents, offsets, local_rot,
                                                  local_pos[:, 0], local_pos)
        for jp, off in zip(data.end_parents, data.end_offsets):
            name = data.names[jp]
            n_prev = sum(k.split("#")[0] == name for k in end_sites)
            key = name if n_prev == 0 else f"{name}#{n_prev}"
            o = (P @ off) * u
            end_offsets[key] = o
            end_sites[key] = positions[:, jp] + np.einsum("tij,j->ti", rotations[:, jp], o)
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(rotations))
            and all(np.all(np.isfinite(e)) for e in end_sites.values())):
        raise ValueError(f"{src}: joint positions overflow (offsets or position channels too "
                         "large)")
    return Clip(name=Path(src).stem, joint_names=tuple(data.names), parents=data.parents,
                offsets=offsets, positions=positions, rotations=rotations,
                fps=snap_fps(data.frame_time), end_sites=end_sites, unit=float(u),
                source=src, skeleton=detect_family(data.names), end_offsets=end_offsets)


def write_bvh(path: str | os.PathLike, clip: Clip, unit: float = 0.01,
              decimals: int = 6, joint_translations: bool | float | None = None) -> Path:
    """Writes a clip as a y-up BVH (atomically).

    Joint rotations relative to the parent come from ``clip.rotations``; offsets from
    ``clip.offsets``; the root's position channels carry ``clip.positions[:, 0]``, so the
    written file re-imports (``read_bvh(path, unit=unit)``) to the same joint positions.

    Args:
        path: Output file.
        clip: The clip (world z up, metres).
        unit: Metres per written length unit (default 0.01: centimetres).
        decimals: Digits after the decimal point.
        joint_translations: Position channels on non-root joints: None (default) for
            joints that the rigid skeleton (``clip.offsets``) would place more than 1
            micrometre off their position in some frame, a float for another tolerance
            (metres), so every joint is written within the tolerance,
            False never (a rigid skeleton from ``clip.offsets``), True always.
    """
    from scipy.spatial.transform import Rotation

    from physcap_jax.io.atomic import atomic_open

    names = [n.replace(" ", "_") for n in clip.joint_names]
    parents = np.asarray(clip.parents)
    if len(set(names)) != len(names) or parents[0] != -1 or np.any(parents[1:] < 0) or \
            np.any(parents >= np.arange(len(parents))):
        raise ValueError(f"{path}: clip joints must be a tree in topological order with "
                         "unique names")
    P = Y_UP_TO_Z_UP
    T, J = clip.positions.shape[:2]
    R = clip.rotations
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(clip.positions))):
        raise ValueError(f"{path}: clip {clip.name!r} has NaN or inf positions/rotations")
    local = np.empty_like(R)
    local[:, 0] = R[:, 0]
    local[:, 1:] = np.swapaxes(R[:, parents[1:]], -1, -2) @ R[:, 1:]
    local_file = P.T @ local @ P
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock: the matrix is still reproduced
        eul = Rotation.from_matrix(local_file.reshape(-1, 3, 3)).as_euler("ZYX", degrees=True)
    eul = eul.reshape(T, J, 3)
    root = (clip.positions[:, 0] @ P) / unit
    # joints whose offset changes over time (BVH position channels on non-root joints)
    rel = clip.positions[:, 1:] - clip.positions[:, parents[1:]]
    local_off = np.einsum("tjki,tjk->tji", R[:, parents[1:]], rel)
    moving = np.zeros(J, bool)
    if isinstance(joint_translations, bool):
        moving[1:] = joint_translations
    else:
        # top-down: a joint becomes moving when the rigid placement from its (possibly
        # corrected) parent misses its true position by more than tol in some frame, so
        # errors cannot accumulate along a chain beyond tol
        tol = 1e-6 if joint_translations is None else float(joint_translations)
        rec = clip.positions.copy()
        for j in range(1, J):
            p = parents[j]
            rigid = rec[:, p] + np.einsum("tij,j->ti", R[:, p], clip.offsets[j])
            if np.linalg.norm(rigid - clip.positions[:, j], axis=-1).max() > tol:
                moving[j] = True
            else:
                rec[:, j] = rigid
    local_off_file = np.zeros((T, J, 3))
    local_off_file[:, 1:] = (local_off @ P) / unit
    fmt = f"{{:.{decimals}f}}"

    def vec(v):
        return " ".join(fmt.format(float(x)) + "" for x in v)

    children: dict[int, list[int]] = {j: [] for j in range(J)}
    for j in range(1, J):
        children[int(parents[j])].append(j)
    ends: dict[int, list[np.ndarray]] = {}
    for k, off in clip.end_offsets.items():
        base = k.split("#")[0]
        if base in clip.joint_names:
            ends.setdefault(clip.joint_names.index(base), []).append(np.asarray(off))
    out = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        out.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        out.append(ind + "{")
        off = np.zeros(3) if j == 0 else (P.T @ clip.offsets[j]) / unit
        out.append(f"{ind}  OFFSET {vec(off)}")
        if j == 0 or moving[j]:
            out.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation "
                       "Xrotation")
        else:
            out.append(f"{ind}  CHANNELS 3 Zrotation Yrotation Xrotation")
        for c in children[j]:
            emit(c, depth + 1)
        for e in ends.get(j, []):
            out.append(f"{ind}  End Site")
            out.append(f"{ind}  {{")
            out.append(f"{ind}    OFFSET {vec((P.T @ e) / unit)}")
            out.append(f"{ind}  }}")
        out.append(ind + "}")

    emit(0, 0)
    out.append("MOTION")
    out.append(f"Frames: {T}")
    out.append(f"Frame Time: {1.0 / clip.fps:.8f}")
    cols = [root, eul[:, 0]]
    for j in range(1, J):
        if moving[j]:
            cols.append(local_off_file[:, j])
        cols.append(eul[:, j])
    vals = np.concatenate(cols, axis=1)
    body = "\n".join(" ".join(fmt.format(v) for v in row) for row in vals.tolist())
    with atomic_open(path, "w") as f:
        f.write("\n".join(out) + "\n" + body + "\n")
    return Path(path)
