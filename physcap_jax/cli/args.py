"""Shared helpers of the `physcap` command modules: argparse value types, output path
checks, help-text paragraphs and plain-text tables. No heavy imports (``--help`` stays
fast)."""

from __future__ import annotations

import argparse
import math
import os
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["int_list", "nonneg_float", "nonneg_int", "output_dir", "output_file", "paragraphs",
           "positive_float", "positive_int", "text_table", "unit_interval", "whole_units"]


def paragraphs(*texts: str) -> str:
    """Help text: each argument a paragraph wrapped at 79 columns."""
    return "\n\n".join(textwrap.fill(t, 79) for t in texts)


def _number(kind, text: str):
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None


def positive_float(text: str) -> float:
    v = _number(float, text)
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    v = _number(float, text)
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def positive_int(text: str) -> int:
    v = _number(int, text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return v


def nonneg_int(text: str) -> int:
    v = _number(int, text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def unit_interval(text: str) -> float:
    v = _number(float, text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text!r}")
    return v


def int_list(text: str) -> list[int]:
    """Comma-separated integers >= 1, e.g. batch sizes ``1,64,1024``."""
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated integers, e.g. 1,64,1024, got {text!r}") from None
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"must be integers >= 1, got {text!r}")
    return vals


def text_table(head: Sequence[str], lines: Sequence[Sequence[str]], left=(0,)) -> str:
    """Columns padded to their widest cell; columns in `left` left-aligned, the rest
    right-aligned; a dashed rule under the header."""
    widths = [max(len(h), *(len(x[i]) for x in lines)) if lines else len(h)
              for i, h in enumerate(head)]

    def fmt(cells):
        return "  ".join(c.ljust(w) if i in left else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([fmt(head), fmt(["-" * w for w in widths])] + [fmt(x) for x in lines])


def whole_units(update: Callable[[int], object]) -> Callable[[float], None]:
    """A progress callback that takes fractional counts (``0.5`` frame per pass) and calls
    ``update`` (e.g. ``tqdm.update``) with whole ones, so a bar reads ``179/343``, never
    ``179.5/343``."""
    done = [0.0, 0]  # fractional total, whole units passed on

    def advance(n: float) -> None:
        done[0] += n
        whole = int(done[0] + 1e-6)
        if whole > done[1]:
            update(whole - done[1])
            done[1] = whole

    return advance


# ------------------------------------------------------------------------ output paths
#
# Every command checks where it will write before it loads or compiles anything, so a
# bad --out costs milliseconds and one line (ValueError: exit status 2), not a traceback
# after the work. Nothing is created here.


def _usable_dir(d: Path, option: str, given, target: bool = True) -> None:
    """``d`` is, or can be created as, a directory this process may write into (``target``:
    ``d`` is the path the user gave, not the directory of a file or of a directory)."""
    p = d
    while not p.exists():
        if p.is_symlink():
            raise ValueError(f"{option} {given}: {p} is a broken symbolic link")
        if p.parent == p:
            break
        p = p.parent
    if not p.is_dir():
        kind = "a file" if p.is_file() else "not a directory"
        where = "exists and is" if (target and p == d) else f"{p} is"
        raise ValueError(f"{option} {given}: {where} {kind}, not a directory")
    if not os.access(p, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {given}: {p} is not writable (permission denied)")


def output_dir(path: str | os.PathLike, option: str = "--out", files: Sequence[str] = (),
               replaced: bool = False) -> Path:
    """Checks an output directory before any work.

    Args:
        path: The directory a command writes into (created if needed).
        option: The option that named it, for the message.
        files: Names the command writes inside it (none may be a directory).
        replaced: The directory is written whole and renamed into place (a capture
            directory): its parent must be writable too.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: One line naming the path and why: it, or a directory above it, is a
            file; it cannot be written; one of ``files`` is a directory.
    """
    if not str(path).strip():
        raise ValueError(f"{option}: the path is empty")
    d = Path(path)
    _usable_dir(d, option, path)
    if replaced and d.exists():
        _usable_dir(d.parent, option, path, target=False)
    for name in files:
        if (d / name).is_dir():
            raise ValueError(f"{option} {path}: {d / name} is a directory, not a file")
    return d


def output_file(path: str | os.PathLike, option: str) -> Path:
    """Checks an output file before any work: not a directory, and its directory is (or
    can be created as) a writable directory. Files are written atomically (a temporary
    file renamed over the old one), so an existing file is replaced.

    Raises:
        ValueError: One line naming the path and why.
    """
    if not str(path).strip():
        raise ValueError(f"{option}: the path is empty")
    p = Path(path)
    if p.is_dir() or str(path).endswith(("/", os.sep)):
        raise ValueError(f"{option} {path}: is a directory, not a file")
    _usable_dir(p.parent, option, path, target=False)
    return p
