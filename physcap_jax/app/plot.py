"""``physcap plot``: a motion.npz over time as one figure (matplotlib, Agg).

Panels, sharing the time axis t = i / fps:

- joint angles (degrees) of the legs, the arms and the trunk, from ``q`` (the angular
  DOFs after the six root DOFs; the root's pitch and roll with the trunk, its heading left
  out); DOF names from the body model (``BodyModel.dof_names``); right side solid, left
  dashed in the same colour;
- centre-of-mass height (``com`` z, m) and velocity (central differences of ``com``:
  horizontal speed and vertical velocity, m/s);
- contacts: one row per body part that is in contact in some frame (``contact``), the
  feet first (a gait diagram);
- ground reaction force (``grf``, N: x, y, z and the horizontal magnitude), with the body
  weight when the motion holds its ``mass``.

Only ``fps`` is required. A panel whose key is absent (``grf`` of a retargeted motion, or
anything another tool's .npz leaves out) holds a one-line note instead, and the note is
returned; the keys that are present are checked (shape, frame count, finite values) and a
bad one is reported as ``"<file>: <key>: <problem>"``. A motion of more than
:data:`MAX_CURVE_POINTS` frames draws its curves at every k-th frame (said in a note);
the contact spans use every frame.

The figure is drawn with matplotlib's object-oriented API on an Agg canvas, so the
process's pyplot backend is left alone.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["G", "MAX_CURVE_POINTS", "PLOT_FORMATS", "check_plot_motion", "com_velocity",
           "dof_groups", "load_plot_motion", "motion_figure", "plot_motion"]

G = 9.81  # m/s^2, for the body-weight line
MAX_CURVE_POINTS = 20000  # a longer motion draws its curves at every k-th frame
PLOT_FORMATS = (".png", ".pdf", ".svg")
_PLOTTED = ("q", "com", "contact", "grf")
_LEG = ("hip", "knee", "ankle", "ball")
_ARM = ("shoulder", "elbow", "wrist", "clavicle")


def _err(source: str, key: str, msg: str) -> ValueError:
    return ValueError(f"{source}: {key}: {msg}")


def _frames(source: str, key: str, value: Any, T: int | None, ncol: int | None,
            what: str) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim != 2 or (ncol is not None and a.shape[1] != ncol) or \
            (T is not None and a.shape[0] != T):
        t = "T" if T is None else f"T={T}"
        raise _err(source, key, f"expected shape ({t}, {what}), got "
                                f"({', '.join(str(d) for d in a.shape)})")
    if key != "contact":
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise _err(source, key, f"must be numbers, got dtype {a.dtype}")
        a = a.astype(np.float64)
        if not np.isfinite(a).all():
            raise _err(source, key, "contains NaN or inf")
    return a


def load_plot_motion(path: str | os.PathLike) -> dict[str, Any]:
    """Reads the keys the plot uses from a motion.npz (or any .npz with ``fps``).

    Returns:
        ``{"fps": float, "body_model": str or None, "T": frames, "mass": float or None}``
        plus ``q`` (T, ndof), ``com`` (T, 3), ``contact`` (T, B) bool, ``grf`` (T, 3) for
        those present.

    Raises:
        FileNotFoundError: No such file.
        ValueError: ``"<file>: <problem>"`` or ``"<file>: <key>: <problem>"``: not an .npz
            file, no usable ``fps``, a key of the wrong shape, dtype or frame count, or none
            of q, com, contact, grf.
    """
    from physcap_jax.io.npz import read_npz

    src = os.fspath(path)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"{src}: motion file not found")
    raw = read_npz(src)
    return check_plot_motion(raw, src)


def check_plot_motion(raw: Mapping[str, Any], source: str = "<motion>") -> dict[str, Any]:
    """:func:`load_plot_motion` on a mapping already in memory (same checks)."""
    if "fps" not in raw:
        raise _err(source, "fps", "missing required key (the frame rate)")
    fps = np.asarray(raw["fps"])
    try:
        fps = float(fps) if fps.size == 1 else float("nan")
    except (TypeError, ValueError):
        fps = float("nan")
    if not (np.isfinite(fps) and fps > 0):
        raise _err(source, "fps", f"must be a finite number > 0, got {raw['fps']!r}")
    out: dict[str, Any] = {"fps": fps, "body_model": None, "mass": None}
    if "body_model" in raw:
        bm = np.asarray(raw["body_model"])
        if bm.dtype.kind not in "US" or bm.size != 1:
            raise _err(source, "body_model", f"must be a string, got {raw['body_model']!r}")
        out["body_model"] = str(bm.reshape(()))
    if "mass" in raw:
        m = np.asarray(raw["mass"])
        if m.size == 1 and np.issubdtype(m.dtype, np.number) and np.isfinite(m) and m > 0:
            out["mass"] = float(m)
    present = [k for k in _PLOTTED if k in raw]
    if not present:
        raise ValueError(f"{source}: nothing to plot: none of the keys "
                         f"{', '.join(_PLOTTED)}")
    T = None
    for k in present:
        ncol, what = {"q": (None, "ndof"), "com": (3, "3"), "contact": (None, "B"),
                      "grf": (3, "3")}[k]
        a = _frames(source, k, raw[k], T, ncol, what)
        if k == "contact":
            if a.dtype != bool:
                if not np.issubdtype(a.dtype, np.integer) or not np.isin(a, (0, 1)).all():
                    raise _err(source, k, f"must be bool (or 0/1 integers), got dtype "
                                          f"{a.dtype}")
                a = a.astype(bool)
        out[k] = a
        T = a.shape[0]
    if T < 1:
        raise _err(source, present[0], "must have at least one frame")
    out["T"] = T
    return out


def com_velocity(com: np.ndarray, fps: float) -> np.ndarray:
    """(T, 3) centre-of-mass velocity by central differences (one-sided at the ends;
    zero for a single frame)."""
    com = np.asarray(com, dtype=np.float64)
    if len(com) < 2:
        return np.zeros_like(com)
    return np.gradient(com, 1.0 / fps, axis=0)


def dof_groups(names: list[str]) -> dict[str, list[int]]:
    """Indices of the angular DOFs (index into ``names``, the full q order) per panel:
    ``legs``, ``arms`` and ``trunk`` (spine, neck, an unsided clavicle, and the root's
    pitch ``root_ry`` and roll ``root_rx``)."""
    groups: dict[str, list[int]] = {"legs": [], "arms": [], "trunk": []}
    for i, n in enumerate(names):
        if n in ("root_x", "root_y", "root_z", "root_rz"):
            continue
        sided = n.startswith(("r_", "l_"))
        if sided and any(j in n for j in _LEG):
            groups["legs"].append(i)
        elif sided and any(j in n for j in _ARM):
            groups["arms"].append(i)
        else:
            groups["trunk"].append(i)
    return groups


def _dof_names(body_model: str | None, ndof: int) -> list[str]:
    from physcap_jax.body.models import BODY_MODELS

    if body_model in BODY_MODELS and BODY_MODELS[body_model].ndof == ndof:
        return list(BODY_MODELS[body_model].dof_names())
    names = [f"q[{i}]" for i in range(ndof)]
    names[:6] = ["root_x", "root_y", "root_z", "root_rz", "root_ry", "root_rx"][:min(6, ndof)]
    return names


def _part_names(body_model: str | None, B: int) -> list[str]:
    from physcap_jax.body.models import BODY_MODELS

    if body_model in BODY_MODELS and BODY_MODELS[body_model].nbody == B:
        return list(BODY_MODELS[body_model].part_names)
    return [f"part {i}" for i in range(B)]


def _note(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center",
            color="0.35", fontsize=9)
    ax.set_yticks([])


def motion_figure(motion: Mapping[str, Any], source: str = "<motion>"):
    """The figure of a motion (:func:`check_plot_motion`'s dict, or a raw mapping).

    Returns:
        ``(figure, notes)``: a matplotlib ``Figure`` (on an Agg canvas) and the one-line
        notes about what could not be plotted.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    m = motion if "T" in motion else check_plot_motion(motion, source)
    T, fps = m["T"], m["fps"]
    t = np.arange(T) / fps
    notes: list[str] = []
    # a long run: the curves at every k-th frame (the contact spans use every frame)
    k = max(1, -(-T // MAX_CURVE_POINTS))
    s = slice(None, None, k)
    if k > 1:
        notes.append(f"curves drawn from 1 frame in {k} (of {T})")
    fig = Figure(figsize=(10, 13), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(7, 1, sharex=True, height_ratios=[1.3, 1.3, 1.1, 0.8, 0.9, 0.8, 1.0])
    title = Path(source).name if source else "motion"
    extra = f" ({m['body_model']})" if m["body_model"] else ""
    fig.suptitle(f"{title}{extra}: {T} frames at {fps:g} fps", fontsize=11)

    # joint angles
    panels = (("legs", "legs (deg)"), ("arms", "arms (deg)"),
              ("trunk", "trunk, root pitch\nand roll (deg)"))
    if "q" in m and m["q"].shape[1] > 6:
        q = m["q"]
        names = _dof_names(m["body_model"], q.shape[1])
        groups = dof_groups(names)
        from matplotlib import colormaps

        colours: dict[str, Any] = {}
        cmap = list(colormaps["tab10"].colors) + list(colormaps["Dark2"].colors)
        for ax, (key, label) in zip(axes[:3], panels):
            ax.set_ylabel(label)
            if not groups[key]:
                _note(ax, f"no {key} joints in q")
                continue
            for i in groups[key]:
                base = names[i][2:] if names[i].startswith(("r_", "l_")) else names[i]
                col = colours.setdefault(f"{key}:{base}", cmap[len(
                    [c for c in colours if c.startswith(key + ":")]) % len(cmap)])
                ax.plot(t[s], np.degrees(q[s, i]), color=col, lw=1.0, label=names[i],
                        ls="--" if names[i].startswith("l_") else "-")
            ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7, ncol=1
                      if len(groups[key]) <= 12 else 2, frameon=False)
    else:
        why = ("no q key: joint angles not plotted" if "q" not in m else
               "q has no joint angles (only the root): joint angles not plotted")
        notes.append(why)
        for ax, (_, label) in zip(axes[:3], panels):
            ax.set_ylabel(label)
            _note(ax, why)

    # centre of mass
    ax_h, ax_v = axes[3], axes[4]
    ax_h.set_ylabel("COM height (m)")
    ax_v.set_ylabel("COM velocity (m/s)")
    if "com" in m:
        com = m["com"]
        vel = com_velocity(com, fps)
        ax_h.plot(t[s], com[s, 2], color="C0", lw=1.2, label="height")
        ax_v.plot(t[s], np.linalg.norm(vel[s, :2], axis=1), color="C1", lw=1.2,
                  label="horizontal speed")
        ax_v.plot(t[s], vel[s, 2], color="C2", lw=1.2, label="vertical velocity")
        ax_v.axhline(0.0, color="0.6", lw=0.6)
        ax_v.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7, frameon=False)
    else:
        notes.append("no com key: centre of mass not plotted")
        _note(ax_h, notes[-1])
        _note(ax_v, notes[-1])

    # contacts
    ax_c = axes[5]
    ax_c.set_ylabel("contacts")
    if "contact" in m and m["contact"].any():
        c = m["contact"]
        parts = _part_names(m["body_model"], c.shape[1])
        used = [b for b in range(c.shape[1]) if c[:, b].any()]
        feet = [b for b in used if any(k in parts[b] for k in ("foot", "toe", "shin"))]
        rows = feet + [b for b in used if b not in feet]
        dt = 1.0 / fps
        for r, b in enumerate(rows):
            on = np.flatnonzero(np.diff(np.concatenate([[0], c[:, b].astype(int), [0]])))
            spans = [(t[s] - 0.5 * dt, (e - s) * dt) for s, e in zip(on[::2], on[1::2])]
            ax_c.broken_barh(spans, (r - 0.4, 0.8), color="C3" if parts[b].startswith("r_")
                             else "C0" if parts[b].startswith("l_") else "0.45")
        ax_c.set_yticks(range(len(rows)), [parts[b] for b in rows], fontsize=7)
        ax_c.set_ylim(-0.6, len(rows) - 0.4)
        ax_c.invert_yaxis()
    else:
        notes.append("no contact key: contacts not plotted" if "contact" not in m else
                     "no part is in contact in any frame")
        _note(ax_c, notes[-1])

    # ground reaction force
    ax_f = axes[6]
    ax_f.set_ylabel("ground reaction\nforce (N)")
    if "grf" in m:
        f = m["grf"]
        for j, (lab, col) in enumerate((("x", "C0"), ("y", "C1"), ("z", "C2"))):
            ax_f.plot(t[s], f[s, j], color=col, lw=1.0, label=lab)
        ax_f.plot(t[s], np.linalg.norm(f[s, :2], axis=1), color="0.4", lw=0.8, ls=":",
                  label="horizontal")
        if m["mass"] is not None:
            ax_f.axhline(m["mass"] * G, color="k", lw=0.8, ls="--",
                         label=f"body weight ({m['mass']:g} kg)")
        ax_f.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7, frameon=False)
    else:
        notes.append("no grf key: ground reaction force not plotted")
        _note(ax_f, notes[-1])
    ax_f.set_xlabel("time (s)")
    if T > 1:
        ax_f.set_xlim(t[0], t[-1])
    for ax in axes:
        ax.grid(True, lw=0.3, color="0.85")
    return fig, notes


def plot_motion(motion: Mapping[str, Any], path: str | os.PathLike,
                source: str = "<motion>") -> list[str]:
    """Writes the figure of :func:`motion_figure` to ``path`` (atomically; the format from
    the suffix: .png, .pdf or .svg).

    Returns:
        The notes about what could not be plotted.

    Raises:
        ValueError: A bad motion (see :func:`check_plot_motion`) or suffix; nothing is
            written.
    """
    from physcap_jax.io.atomic import atomic_path

    p = Path(path)
    fmt = p.suffix.lower()
    if fmt not in PLOT_FORMATS:
        raise ValueError(f"{p}: the file name must end in {', '.join(PLOT_FORMATS)}")
    fig, notes = motion_figure(motion, source)
    with atomic_path(p) as tmp:
        fig.savefig(tmp, format=fmt[1:])
    return notes
