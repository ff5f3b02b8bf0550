"""Reading a mocap clip of any supported format: ``.bvh``, or ``.amc`` with its ASF."""

from __future__ import annotations

import os
import re
from pathlib import Path

from physcap_jax.mocap.asf import read_amc, read_asf
from physcap_jax.mocap.bvh import read_bvh
from physcap_jax.mocap.skeleton import Clip

__all__ = ["default_asf_path", "load_clip"]


def load_clip(path: str | os.PathLike, asf: str | os.PathLike | None = None,
              unit: str | float = "auto") -> Clip:
    """Reads a mocap clip: ``.bvh``, or ``.amc`` with its ASF skeleton.

    Args:
        path: The clip.
        asf: For an AMC file, its ASF; default ``<subject>.asf`` beside it (``01_01.amc`` ->
            ``01.asf``, else ``<stem>.asf``).
        unit: "auto" (detected from the leg length), "m", "cm", "inch", "cmu" or metres per
            file unit.

    Returns:
        The :class:`Clip` (world z up, metres).

    Raises:
        FileNotFoundError: missing file (or missing ASF for an AMC).
        ValueError: ``"<file>:<line>: <problem>"`` for malformed input.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: mocap clip not found")
    ext = p.suffix.lower()
    if ext == ".bvh":

        return read_bvh(p, unit=unit)
    if ext == ".amc":

        asf_path = Path(asf) if asf is not None else default_asf_path(p)
        if not asf_path.is_file():
            hint = " (put it beside the clip)" if asf is None else ""
            raise FileNotFoundError(
                f"{p}: AMC needs its ASF skeleton; {asf_path} not found{hint}")
        return read_amc(p, read_asf(asf_path, unit=unit))
    if ext == ".asf":
        raise ValueError(f"{p}: an ASF holds only a skeleton; load the .amc motion with it")
    raise ValueError(f"{p}: unknown mocap format {ext!r} (expected .bvh or .amc)")


def default_asf_path(amc: str | os.PathLike) -> Path:
    """``<subject>.asf`` beside an AMC: ``01_01.amc`` -> ``01.asf``; else ``<stem>.asf``."""
    p = Path(amc)
    m = re.match(r"^(.+?)_[^_]+$", p.stem)
    cand = p.with_name(m.group(1) + ".asf") if m else p.with_suffix(".asf")
    if m and not cand.is_file() and p.with_suffix(".asf").is_file():
        return p.with_suffix(".asf")
    return cand
