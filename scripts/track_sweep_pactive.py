"""Thesis Table 4.1: tracking error of the physics-based particle filter as a function of
p(v_{t+1} = A | v_t, e = 0) (the probability of the active policy without an impact).

    .venv/bin/python scripts/track_sweep_pactive.py CAPTURE --prior-data CLIP...
        [--values 0.95,0.9,0.75,0.5,0.25,0.0] [--particles 250] [--frames 0:30]
        [--magic-root]

Prints one line per value: MPJPE absolute and relative (mm), mean active fraction, and
the thesis' error for that value (Table 4.1, its walk L1, 4 views).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

__all__ = ["THESIS_TABLE_4_1", "main"]

THESIS_TABLE_4_1 = {0.95: 32.1, 0.9: 30.2, 0.75: 35.0, 0.5: 37.1, 0.25: 38.3, 0.0: 70.8}  # mm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("capture")
    ap.add_argument("--prior-data", nargs="+", required=True)
    ap.add_argument("--values", default="0.95,0.9,0.75,0.5,0.25,0.0")
    ap.add_argument("--particles", type=int, default=250)
    ap.add_argument("--frames", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--magic-root", action="store_true", help="the thesis' root torques")
    args = ap.parse_args(argv)
    from physcap_jax.sim.parallel import use_cpu_cores

    use_cpu_cores(quiet=True)
    from physcap_jax.app.track import track_capture

    for v in (float(x) for x in args.values.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            r = track_capture(args.capture, tmp, method="physics", particles=args.particles,
                              frames=args.frames, prior_data=args.prior_data, seed=args.seed,
                              p_active=v, root_magic=args.magic_root, video=False,
                              plot=False, progress=False)
        thesis = THESIS_TABLE_4_1.get(round(v, 2))
        print(f"p_active {v:4.2f}: MPJPE {r.get('mpjpe_mm', float('nan')):7.1f} mm abs, "
              f"{r.get('mpjpe_rel_mm', float('nan')):7.1f} mm rel, active fraction "
              f"{r['mean_policy_active']:.2f}"
              + (f" (thesis {thesis:.1f} mm)" if thesis is not None else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
