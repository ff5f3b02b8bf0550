"""Tracking error of the physics-based particle filter against the PF / APF 5 baselines
(thesis 4.3.3-4.3.6, Fig. 4.15) on synthetic captures (scripts/track_make_captures.py).

    .venv/bin/python scripts/track_compare.py CAPTURE [CAPTURE ...] --prior-data CLIP...
        [--particles 250] [--frames 0:30] [--methods physics,pf:smooth,apf:mocap,...]
        [--json OUT.json]

Every method runs on the same capture, particle count, frames and seed; the table gives
MPJPE absolute and pelvis-relative (mm) of each method's reported estimate, frames/s
(excluding compilation) and mean ESS. The last line compares the physics tracker with
the best baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

__all__ = ["DEFAULT_METHODS", "main"]

DEFAULT_METHODS = ("physics", "pf:smooth", "pf:constvel", "pf:mocap", "apf:smooth",
                   "apf:constvel", "apf:mocap")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("captures", nargs="+")
    ap.add_argument("--prior-data", nargs="+", required=True)
    ap.add_argument("--particles", type=int, default=250)
    ap.add_argument("--frames", default=None)
    ap.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    ap.add_argument("--noise", default="hybrid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from physcap_jax.sim.parallel import use_cpu_cores

    use_cpu_cores(quiet=True)
    import tempfile

    from physcap_jax.app.track import track_capture

    rows = []
    for cap in args.captures:
        for m in args.methods.split(","):
            method, _, prior = m.partition(":")
            with tempfile.TemporaryDirectory() as tmp:
                r = track_capture(cap, tmp, method=method, prior=prior or "smooth",
                                  noise=args.noise, particles=args.particles,
                                  frames=args.frames, prior_data=args.prior_data,
                                  seed=args.seed, video=False, plot=False, progress=False)
            row = {"capture": cap, "method": m, "particles": args.particles,
                   "mpjpe_mm": r.get("mpjpe_mm"), "mpjpe_rel_mm": r.get("mpjpe_rel_mm"),
                   "frames_per_s": r["timing"]["frames_per_s"], "mean_ess": r["mean_ess"],
                   "frames": r["frames"]}
            rows.append(row)
            print(f"{cap:32s} {m:14s} P={args.particles:5d} abs {row['mpjpe_mm']:7.1f} mm  "
                  f"rel {row['mpjpe_rel_mm']:7.1f} mm  {row['frames_per_s']:.2f} frames/s  "
                  f"ESS {row['mean_ess']:.0f}", flush=True)
        phys = [r for r in rows if r["capture"] == cap and r["method"] == "physics"]
        base = [r for r in rows if r["capture"] == cap and r["method"] != "physics"]
        if phys and base:
            for key in ("mpjpe_mm", "mpjpe_rel_mm"):
                best = min(base, key=lambda r: r[key])
                gain = 100.0 * (1.0 - phys[0][key] / best[key])
                print(f"{cap}: physics {key} {phys[0][key]:.1f} vs best baseline "
                      f"{best['method']} {best[key]:.1f}: {gain:+.0f} %", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
