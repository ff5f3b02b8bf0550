"""`physcap track`: the physics-based particle filter (thesis ch. 4) or a kinematic
baseline on a capture directory -> motion.npz, track.json, overlay.mp4, track.png."""

from __future__ import annotations

from physcap_jax.cli.args import nonneg_float as _nonnegative_float
from physcap_jax.cli.args import output_dir
from physcap_jax.cli.args import paragraphs as _paragraphs
from physcap_jax.cli.args import positive_float as _positive_float
from physcap_jax.cli.args import positive_int as _positive_int
from physcap_jax.cli.args import unit_interval as _unit_interval

__all__ = ["register"]

_OUTPUTS = ("motion.npz", "track.json", "overlay.mp4", "track.png")


def register(sub, fmt) -> None:
    """Adds ``track`` to the ``physcap`` subparsers (defaults: `TrackSettings`)."""
    from physcap_jax.inference.settings import KNN_MODES, TrackSettings

    d = TrackSettings()
    t = sub.add_parser(
        "track", formatter_class=fmt,
        help="particle-filter tracking (physics-based, PF or APF) -> motion.npz",
        description=_paragraphs(
            "Track the person of a capture directory (docs/formats.md: camera(s).json, "
            "masks.npz, init.json, optional truth.npz) with a particle filter. "
            "--method physics (thesis ch. 4): every particle is a simulated character "
            "whose desired pose comes from k-NN kernel regression over motion-capture "
            "exemplars (active policy) or none (passive policy), followed by the two-pass "
            "tracking control of Algorithm 2 in the simulator; --method pf / apf: the "
            "kinematic particle filter / annealed particle filter (5 layers) with the "
            "--prior smooth, constvel or mocap. All methods use the coupled silhouette "
            "likelihood of eq. (4.15), the same particle count and the same rejection of "
            "penetrating and limit-breaking poses."),
        epilog=_paragraphs(
            "Outputs in DIR: motion.npz (docs/formats.md keys for the estimate: the MAP "
            "history with --noise plausible, else the expected pose; plus joints_expected, "
            "joints_map, q_expected, q_map, ess, loglik, loglik_map, policy_active, "
            "valid_fraction, frame_index, height, body_scale, magic_root), track.json "
            "(settings, timings, per-frame ESS and log-likelihood, MPJPE absolute and "
            "pelvis-relative when the capture has truth.npz), overlay.mp4 (observed "
            "silhouettes, the estimate's outline and markers), track.png (ESS, "
            "likelihood, active policy, contacts).",
            "--prior-data: training clips of the same activity, never the tracked take: "
            "motion.npz files of vondrak18 (physcap retarget) or .bvh/.amc clips "
            "(retargeted on the fly). Required by --method physics and --prior mocap.",
            "Deterministic for a given --seed on one machine. Bad input (no init.json, "
            "masks of the wrong shape, fewer than 2 particles, frames out of range, a "
            "prior clip that cannot be used) exits 2 with nothing written."))
    t.add_argument("capture", metavar="CAPTURE", help="capture directory")
    t.add_argument("--out", metavar="DIR", required=True, help="output directory")
    t.add_argument("--method", choices=("physics", "pf", "apf"), default=d.method,
                   help="tracker (default: %(default)s)")
    t.add_argument("--prior", choices=("smooth", "constvel", "mocap"), default=d.prior,
                   help="temporal prior of pf / apf (default: %(default)s)")
    t.add_argument("--noise", choices=("plausible", "hybrid"), default=d.noise,
                   help="physics noise model: plausible (noise on desired poses only, "
                        "output the MAP simulation) or hybrid (split rho between desired "
                        "pose and simulated state, output the expected pose; default)")
    t.add_argument("--particles", type=int, default=d.particles, metavar="N",
                   help="particles, >= 2 (default: %(default)s)")
    t.add_argument("--views", default="all", metavar="all|0,2",
                   help="views of the capture to use (default: all)")
    t.add_argument("--frames", default=None, metavar="A:B",
                   help="frames A..B-1 of the capture (default: all)")
    t.add_argument("--prior-data", nargs="+", default=(), metavar="CLIP",
                   help="training clips (motion.npz of vondrak18, .bvh, .amc)")
    t.add_argument("--seed", type=int, default=d.seed, help="random seed (default: %(default)s)")
    t.add_argument("--rho", type=_unit_interval, default=d.rho,
                   help="hybrid noise split (default: %(default)s)")
    t.add_argument("--p-active", type=_unit_interval, default=d.p_active,
                   help="p(active policy | no impact) (default: %(default)s)")
    t.add_argument("--noise-scale", type=_positive_float, default=d.noise_scale,
                   help="noise std in units of the training data's per-frame change "
                        "(default: %(default)s)")
    t.add_argument("--likelihood-scale", type=_positive_float, default=d.likelihood_scale,
                   help="likelihood sharpness: log p = -scale x energy (default: "
                        "%(default)s)")
    t.add_argument("--knn-mode", choices=KNN_MODES, default=d.knn_mode,
                   help="target of the exemplar regression (active policy, mocap prior): "
                        "next = eq. 4.4, the exemplars' next poses; delta = their pose "
                        "changes added to the particle's own pose; accel = the particle's "
                        "own velocity carried on plus the exemplars' departure from theirs "
                        "(delta and accel are extensions; default: %(default)s)")
    t.add_argument("--knn-w", type=_unit_interval, default=d.knn_w,
                   help="pose weight w of the exemplar distance, eq. 4.5 (default: "
                        "%(default)s)")
    t.add_argument("--stance-balance", type=_nonnegative_float, default=d.stance_balance,
                   help="gain of the torso control through the hips of the legs on the "
                        "ground (physically valid, an extension; 0: off, the thesis' "
                        "control; default: %(default)s)")
    t.add_argument("--magic-root", action="store_true",
                   help="the thesis' magic root torques (default: off; recorded)")
    t.add_argument("--image-width", type=_positive_int, default=160,
                   help="track at this image width (masks area-resized; default: "
                        "%(default)s)")
    t.add_argument("--no-video", action="store_true", help="do not write overlay.mp4")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--split", action="store_true",
                   help="split the particles over the CPU devices (one per core) when they "
                        "divide evenly: faster; each device draws its own random numbers, "
                        "so the result differs from a one-device run of the same seed")
    t.set_defaults(handler=_track, check=_check)


def _check(args) -> None:
    if args.particles < 2:
        raise ValueError(f"--particles: need at least 2 particles, got {args.particles}")
    output_dir(args.out, files=_OUTPUTS)


def _track(args) -> str:
    from physcap_jax.app.track import track_capture

    r = track_capture(args.capture, args.out, method=args.method, prior=args.prior,
                      noise=args.noise, particles=args.particles, views=args.views,
                      frames=args.frames, prior_data=args.prior_data, seed=args.seed,
                      image_width=args.image_width, video=not args.no_video,
                      progress=not args.no_progress, rho=args.rho, p_active=args.p_active,
                      noise_scale=args.noise_scale, likelihood_scale=args.likelihood_scale,
                      root_magic=args.magic_root, knn_mode=args.knn_mode,
                      stance_balance=args.stance_balance,
                      knn_w=args.knn_w, devices="auto" if args.split else None)
    what = r["method"] + (f" ({r['noise']})" if r["method"] == "physics" else
                          f" ({args.prior} prior)")
    tm = r["timing"]
    line = (f"track: {what}, {r['particles']} particles, {len(r['views'])} view(s), frames "
            f"{r['frames'][0]}:{r['frames'][1]} -> {r['out']}/motion.npz; "
            f"{tm['frames_per_s'] or 0:.2f} frames/s (+{tm['compile_s']:.0f} s compile), mean "
            f"ESS {r['mean_ess']:.0f}")
    line += f"; silhouette IoU {r['silhouette_iou']['mean']:.2f}"
    if "mpjpe_mm" in r:
        line += (f"; MPJPE {r['mpjpe_mm']:.1f} mm absolute, {r['mpjpe_rel_mm']:.1f} mm "
                 "relative")
    return line
