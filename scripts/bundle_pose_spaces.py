"""Fit the pose spaces bundled with the package (physcap_jax/mocap/priors/<activity>.npz): the
PCA priors of controller capture (thesis 5.4.1.2, `physcap capture --prior walk|jump|auto`).

    .venv/bin/python scripts/bundle_pose_spaces.py [--out physcap_jax/mocap/priors]

Each space is `app.capture.load_prior` of its training clips (retargeted onto vondrak18;
PCA of the (sin, cos) features of the joint angles q[6:], 95 % of the variance, box
+-4 sigma). The clips are disjoint from the clips the docs evaluate captures on (CMU
02_01 for walks, CMU 131_03 for jumps). Clip paths are relative to ../shared/data/mocap
($PHYSCAP_SHARED/data/mocap).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from physcap_jax.app.capture import load_prior  # noqa: E402
from physcap_jax.io.shared import shared_dir  # noqa: E402
from physcap_jax.mocap.bundled import BUNDLED  # noqa: E402
from physcap_jax.mocap.pca import save_space  # noqa: E402

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "physcap_jax"
                                         / "mocap" / "priors"))
    args = ap.parse_args(argv)
    data = shared_dir() / "data" / "mocap"
    for name, clips in BUNDLED.items():
        t0 = time.perf_counter()
        sp = load_prior(",".join(str(data / c) for c in clips))
        sp = dataclasses.replace(sp, name=name)
        path = save_space(Path(args.out) / f"{name}.npz", sp)
        print(f"{name}: {len(clips)} clips ({', '.join(clips)}), {sp.dim} components "
              f"-> {path} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
