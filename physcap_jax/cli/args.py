"""Shared helpers of the `physcap` command modules: argparse value types, help-text
paragraphs and plain-text tables. No heavy imports (``--help`` stays fast)."""

from __future__ import annotations

import argparse
import math
import textwrap
from collections.abc import Sequence

__all__ = ["int_list", "nonneg_int", "paragraphs", "positive_float", "positive_int",
           "text_table", "unit_interval"]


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
