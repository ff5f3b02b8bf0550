"""Where the shared data folder is: ``$PHYSCAP_SHARED``, else ``../shared`` beside the
repository (its ``data/`` holds the mocap clips, videos and reference models that the
demo, the benchmarks and the tests read)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["shared_dir"]


def shared_dir() -> Path:
    """The shared folder holding data/ (``$PHYSCAP_SHARED``, else ../shared beside the
    repository)."""
    shared = os.environ.get("PHYSCAP_SHARED")
    return Path(shared) if shared else Path(__file__).resolve().parents[2].parent / "shared"
