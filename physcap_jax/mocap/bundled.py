"""Pose spaces bundled with the package (physcap_jax/mocap/priors/<activity>.npz): PCA
priors of controller capture per activity (thesis 5.4.1.2), fitted by
scripts/bundle_pose_spaces.py from motion capture of the shared data folder (SFU, SNU
and MASS clips; licences and attribution in README.md), disjoint from the clips the docs
evaluate captures on (CMU 02_01, CMU 131_03).

`physcap capture --prior walk` uses one; `--prior auto` runs the capture with each and
with the joint-angle targets (no space) and keeps the lowest objective.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["BUNDLED", "bundled_names", "bundled_path"]

# activity -> training clips (relative to the shared data's mocap/)
BUNDLED = {
    "walk": ("sfu/0005_Walking001.bvh", "snu/wd2_WalkForwardNormal00.bvh", "mass/walk.bvh"),
    "jump": ("snu/wd2_short_broad_jump.bvh",),
}


def bundled_names() -> tuple[str, ...]:
    """The activities with a bundled space file."""
    return tuple(n for n in BUNDLED if bundled_path(n).is_file())


def bundled_path(name: str) -> Path:
    """The space file of activity `name` (physcap_jax/mocap/priors/<name>.npz)."""
    return Path(str(resources.files("physcap_jax") / "mocap" / "priors" / f"{name}.npz"))
