"""Tracking error of the physics-based particle filter against the PF / APF 5 baselines
(thesis 4.3.3-4.3.6, Fig. 4.15) on synthetic captures (scripts/track_make_captures.py).

    .venv/bin/python scripts/track_compare.py CAPTURE [CAPTURE ...] --prior-data CLIP...
        [--particles 250] [--frames 0:30] [--methods physics,pf:smooth,apf:mocap,...]
        [--seeds 0,1] [--json OUT.json]

A method is METHOD[:PRIOR][/SETTING=VALUE...], with SETTING a field of
`inference.settings.TrackSettings` and VALUE JSON (e.g. `physics/root_magic=true`,
`apf:smooth/likelihood_scale=10`). Every method runs on the same capture, particle count,
frames and seeds; the table gives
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
    ap.add_argument("--noise", default=None, help="physics noise model (default: "
                    "TrackSettings')")
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from physcap_jax.sim.parallel import use_cpu_cores

    use_cpu_cores(quiet=True)
    import tempfile

    from physcap_jax.app.track import track_capture

    rows = []
    for cap in args.captures:
        for m in args.methods.split(","):
            spec, *extra = m.split("/")
            method, _, prior = spec.partition(":")
            settings = {"prior": prior} if prior else {}
            if args.noise:
                settings["noise"] = args.noise
            for e in extra:
                key, _, val = e.partition("=")
                settings[key] = json.loads(val)
            for seed in (int(x) for x in args.seeds.split(",")):
                with tempfile.TemporaryDirectory() as tmp:
                    r = track_capture(cap, tmp, method=method, particles=args.particles,
                                      frames=args.frames, prior_data=args.prior_data,
                                      seed=seed, video=False, plot=False, progress=False,
                                      **settings)
                row = {"capture": cap, "method": m, "seed": seed, "particles": args.particles,
                       "mpjpe_mm": r.get("mpjpe_mm"), "mpjpe_rel_mm": r.get("mpjpe_rel_mm"),
                       "frames_per_s": r["timing"]["frames_per_s"], "mean_ess": r["mean_ess"],
                       "frames": r["frames"]}
                rows.append(row)
                print(f"{cap:32s} {m:14s} seed {seed} P={args.particles:5d} abs "
                      f"{row['mpjpe_mm']:7.1f} mm  rel {row['mpjpe_rel_mm']:7.1f} mm  "
                      f"{row['frames_per_s']:.2f} frames/s  ESS {row['mean_ess']:.0f}",
                      flush=True)
        # per method, the mean over seeds; physics (first physics method) vs the best
        # baseline
        means = {}
        for r in rows:
            if r["capture"] == cap:
                means.setdefault(r["method"], []).append(r)
        means = {m: {k: sum(x[k] for x in v) / len(v) for k in ("mpjpe_mm", "mpjpe_rel_mm")}
                 for m, v in means.items()}
        phys = [m for m in means if m.startswith("physics")]
        base = [m for m in means if not m.startswith("physics")]
        if phys and base:
            for key in ("mpjpe_mm", "mpjpe_rel_mm"):
                best = min(base, key=lambda m: means[m][key])
                p = means[phys[0]][key]
                gain = 100.0 * (1.0 - p / means[best][key])
                print(f"{cap}: {phys[0]} {key} {p:.1f} vs best baseline {best} "
                      f"{means[best][key]:.1f} (means over seeds): {gain:+.0f} %", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
