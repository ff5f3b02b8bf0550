"""`physcap bench sim|render`: the command-line halves of physcap_jax.bench.

Options, tables and summaries live here; the measurements are library functions
(:func:`physcap_jax.bench.sim.bench_sim`, :func:`physcap_jax.bench.render.bench_render`).
JAX is imported only when a benchmark runs, after the CPU devices are set up.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from physcap_jax.bench import render as brender
from physcap_jax.bench import sim as bsim
from physcap_jax.cli.args import int_list as _batches_arg
from physcap_jax.cli.args import paragraphs as _paragraphs
from physcap_jax.cli.args import positive_int as _positive_int
from physcap_jax.cli.args import text_table

__all__ = ["register"]


def register(bench_sub, fmt) -> None:
    """Adds `bench sim` and `bench render` to the `bench` subparsers."""
    bs = bench_sub.add_parser(
        "sim", formatter_class=fmt, help="batched simulation steps per second",
        description=_paragraphs(
            "Batched simulation throughput of vondrak18 (passive_fall, motor_stand) with "
            "jax.jit(jax.vmap(rollout)), against MuJoCo C (1 thread, 1024 worlds on all cores) "
            "and MJX (CPU, batch 1024) on humanoid_floorall.xml measured in the same run. "
            "Progress goes to stderr. See physcap_jax/bench/sim.py for the method."))
    add_sim_arguments(bs)
    bs.set_defaults(handler=lambda args: run_sim(args)[1])
    br = bench_sub.add_parser(
        "render", formatter_class=fmt, help="soft silhouette poses per second (160x90)",
        description=_paragraphs(
            "Soft silhouette rendering throughput of vondrak18 at 160x90 (thesis 5.6) for "
            "batches of random poses, with compile time and peak RSS, against a naive "
            "full-image 3-D ray-vs-capsule soft rasterizer measured in the same run. See "
            "physcap_jax/bench/render.py for the method."))
    add_render_arguments(br)
    br.set_defaults(handler=lambda args: run_render(args)[1])
    bt = bench_sub.add_parser(
        "track", formatter_class=fmt, help="tracking frames per second (thesis ch. 4)",
        description=_paragraphs(
            "Frames per second of physcap track's methods (physics-based particle filter, "
            "PF, APF 5) at 160x90 on an in-memory synthetic capture, with the split between "
            "motion model (control, simulation) and rendering + likelihood, compile time "
            "apart and peak RSS. Rows track/<method>/<views>v, batch = particles. See "
            "physcap_jax/bench/track.py for the method."))
    add_track_arguments(bt)
    bt.set_defaults(handler=lambda args: run_track(args)[1])
    bc = bench_sub.add_parser(
        "capture", formatter_class=fmt,
        help="controller-capture throughput (thesis ch. 5)",
        description=_paragraphs(
            "Runs `physcap capture --mocap` (no refinement) on the first --frames frames of "
            "a clip (default: CMU 02_01 of the shared data) in stages of --stage-frames "
            "frames, and reports from the stages after the first (which compiles) "
            "generations/s and candidate-steps/s, the shares of simulation and CMA-ES, the "
            "total time and the joint error reached. One row capture/mocap; batch = "
            "simulated worlds per generation. See physcap_jax/bench/capture.py."))
    bc.add_argument("--json", action="store_true",
                    help="print the JSON list of rows on stdout; default: a table")
    bc.add_argument("--clip", default=None, metavar="CLIP", help="mocap clip (default: "
                    "cmu/02_01.bvh of the shared data)")
    bc.add_argument("--frames", type=_positive_int, default=81, metavar="N",
                    help="frames of the clip (default: %(default)s)")
    bc.add_argument("--stage-frames", type=_positive_int, default=40, metavar="N",
                    help="frames per stage (default: %(default)s)")
    bc.add_argument("--generations", type=_positive_int, default=5, metavar="N",
                    help="CMA-ES generations per stage (default: %(default)s)")
    bc.add_argument("--seeds", type=_positive_int, default=3, metavar="K",
                    help="CMA-ES runs per variant (default: %(default)s)")
    bc.add_argument("--population", type=int, default=None, metavar="N",
                    help="candidates per CMA-ES run (default: pycma's)")
    bc.set_defaults(handler=lambda args: run_capture(args)[1])
    bp = bench_sub.add_parser(
        "replay", formatter_class=fmt, help="controlled steps per second (the walk)",
        description=_paragraphs(
            "Steps per second of a state-space controller (default: the bundled "
            "configs/controllers/walk.json) at each batch size, against the passive "
            "humanoid of `bench sim` in the same run (ratio = the control layer's cost: "
            "the controller solves twice per step, thesis Algorithm 3). See "
            "physcap_jax/bench/replay.py; the push test's wall time is `physcap "
            "push-test`'s summary."))
    bp.add_argument("--json", action="store_true",
                    help="print the JSON list of rows on stdout; default: a table")
    bp.add_argument("--controller", metavar="CONTROLLER.json", default=None,
                    help="controller to run (default: configs/controllers/walk.json)")
    bp.add_argument("--batches", type=_batches_arg, default=[1, 64, 1024],
                    metavar="B1,B2,...", help="comma-separated batch sizes (default: 1,64,1024)")
    bp.add_argument("--steps", type=_positive_int, default=60, metavar="N",
                    help="steps per compiled call (default: %(default)s)")
    bp.add_argument("--min-time", type=float, default=1.0, metavar="S",
                    help="seconds of timed calls per measurement (default: %(default)s)")
    bp.set_defaults(handler=lambda args: run_replay(args)[1])


def solver_overrides(text: str) -> dict:
    """argparse type of ``--solver``: `key=value,...` -> {key: value text}. Only the syntax
    is checked here (no JAX import before the CPU devices are set up); `typed_overrides`
    checks keys and values."""
    out = {}
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        key, eq, val = item.partition("=")
        if not eq or not key.strip():
            raise argparse.ArgumentTypeError(f"expected key=value, got {item!r}")
        out[key.strip()] = val.strip()
    return out


def sim_table(rows: list[dict]) -> str:
    """A readable table of the benchmark rows."""
    variants = any(r.get("solver") for r in rows)
    compilers = len({r.get("compiler") for r in rows if r.get("solver") is not None}) > 1
    head = ("name", "batch", "method", "steps/s", "compile s", "RSS MB", "ratio", "reference")
    lines = []
    for r in rows:
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.3g}"
        method = str(r.get("method") or "-")
        if variants and r.get("solver") is not None:
            method += " " + (",".join(f"{k}={v}" for k, v in r["solver"].items()) or "default")
        if r.get("compiler") and (compilers or r.get("solver") is None):
            method += f" [{r['compiler']} XLA]"
        lines.append((r["name"], str(r["batch"]), method,
                      f"{r['per_s']:.0f}", f"{r['compile_s']:.1f}", f"{r['peak_rss_mb']:.0f}",
                      ratio, r["reference"] or "-"))
    return text_table(head, lines, left=(0, 2, 7))


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `physcap bench sim` (shared with scripts/bench_sim.py)."""
    parser.add_argument("--json", action="store_true",
                        help="print the JSON list of rows on stdout (name, batch, per_s, "
                             "unit, compile_s, peak_rss_mb, reference, reference_per_s, ratio)"
                             "; default: a readable table")
    parser.add_argument("--batches", type=_batches_arg, default=list(bsim.DEFAULT_BATCHES),
                        metavar="B1,B2,...",
                        help="comma-separated batch sizes (default: "
                             f"{','.join(str(b) for b in bsim.DEFAULT_BATCHES)})")
    parser.add_argument("--steps", type=int, default=bsim.DEFAULT_STEPS, metavar="N",
                        help="simulation steps per compiled call (default: %(default)s)")
    parser.add_argument("--no-peers", action="store_true",
                        help="skip MuJoCo C / MJX on humanoid_floorall.xml (references null)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the per-world perturbations (default: %(default)s)")
    parser.add_argument("--solver", type=solver_overrides, action="append", default=None,
                        metavar="KEY=VALUE,...",
                        help="solver variant (sim.model.SolverOptions overrides, e.g. "
                             "nsweeps=20,momentum=0); repeat to measure several variants "
                             "side by side in one run (default: the defaults)")
    parser.add_argument("--compiler", choices=("tuned", "default"), action="append",
                        default=None,
                        help="XLA options the rollouts are compiled with: tuned (the "
                             "simulator's CPU options, sim.compile; the default) or default "
                             "(XLA's); repeat to measure both side by side, crossed with the "
                             "solver variants. MJX is measured with the default, the tuned "
                             "and the tuned options less the vector-width preference "
                             "whenever tuned is among them, and compared with the fastest")
    parser.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                        help="JAX CPU devices to split batched rollouts over (default: one "
                             "per core; sim.parallel.use_cpu_cores)")


def run_sim(args) -> tuple[list[dict], str]:
    """Run the bench for parsed arguments; print the rows; return them and a summary line."""
    t0 = time.perf_counter()
    rows = bsim.bench_sim(args.batches, args.steps, with_peers=not args.no_peers, seed=args.seed,
                     solvers=args.solver, compilers=args.compiler)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(sim_table(rows))
    ours = [r for r in rows if r["name"].startswith("vondrak18") and "vs mjx" not in r["name"]]
    best = max(ours, key=lambda r: r["per_s"])
    ratio = "" if best["ratio"] is None else f", {best['ratio']:.3g}x {best['reference']}"
    summary = (f"bench sim: {len(rows)} rows in {time.perf_counter() - t0:.0f} s; best "
               f"{best['per_s']:.0f} steps/s ({best['name']}, batch {best['batch']}{ratio})")
    return rows, summary


def render_table(rows: list[dict]) -> str:
    """A readable table of the rows."""
    head = ("name", "batch", "poses/s", "compile s", "RSS MB", "ratio")
    lines = [(r["name"], str(r["batch"]), f"{r['per_s']:.0f}", f"{r['compile_s']:.1f}",
              f"{r['peak_rss_mb']:.0f}", "-" if r["ratio"] is None else f"{r['ratio']:.2f}")
             for r in rows]
    return text_table(head, lines)


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `physcap bench render` (shared with scripts/bench_render.py)."""
    parser.add_argument("--json", action="store_true",
                        help="print the JSON list of rows on stdout; default: a table")
    parser.add_argument("--batches", type=_batches_arg, default=list(brender.DEFAULT_BATCHES),
                        metavar="B1,B2,...", help="comma-separated batch sizes (default: "
                        f"{','.join(str(b) for b in brender.DEFAULT_BATCHES)})")
    parser.add_argument("--views", type=_positive_int, default=1, metavar="V",
                        help="cameras per pose (default: %(default)s)")
    parser.add_argument("--min-time", type=float, default=1.0, metavar="S",
                        help="seconds of timed calls per measurement (default: %(default)s)")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the naive reference (reference fields null)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the random poses (default: %(default)s)")


def run_render(args) -> tuple[list[dict], str]:
    """Runs the bench for parsed arguments, prints the rows; returns them and a summary."""
    t0 = time.perf_counter()
    if not (args.min_time > 0):
        raise ValueError(f"--min-time must be > 0, got {args.min_time}")
    rows = brender.bench_render(args.batches, args.views, args.seed, args.min_time,
                        reference=not args.no_reference, progress=sys.stderr)
    print(json.dumps(rows, indent=1) if args.json else render_table(rows), flush=True)
    ours = [r for r in rows if r["name"].startswith("raster")]
    best = max(ours, key=lambda r: r["per_s"])
    ratio = "" if best["ratio"] is None else f", {best['ratio']:.2f}x the naive reference"
    summary = (f"bench render: {len(rows)} rows in {time.perf_counter() - t0:.0f} s; best "
               f"{best['per_s']:.0f} poses/s at batch {best['batch']} "
               f"({brender.WIDTH}x{brender.HEIGHT}, {args.views} view{ratio})")
    return rows, summary


def run_replay(args) -> tuple[list[dict], str]:
    """`bench replay` for parsed arguments: prints the rows; returns them and a summary."""
    from physcap_jax.bench.replay import bench_replay

    t0 = time.perf_counter()
    if not (args.min_time > 0):
        raise ValueError(f"--min-time must be > 0, got {args.min_time}")
    rows = bench_replay(args.controller, args.batches, args.steps, args.min_time,
                        log=lambda m: print(m, file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(rows, indent=1), flush=True)
    else:
        head = ("name", "batch", "steps/s", "passive steps/s", "ratio", "compile s")
        print(text_table(head, [(r["name"], str(r["batch"]), f"{r['per_s']:.0f}",
                                 f"{r['reference_per_s']:.0f}", f"{r['ratio']:.2f}",
                                 f"{r['compile_s']:.1f}") for r in rows]), flush=True)
    best = max(rows, key=lambda r: r["per_s"])
    return rows, (f"bench replay: {len(rows)} rows in {time.perf_counter() - t0:.0f} s; best "
                  f"{best['per_s']:.0f} controlled steps/s at batch {best['batch']} "
                  f"({best['ratio']:.2f}x the passive humanoid)")


def add_track_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `physcap bench track`."""
    from physcap_jax.bench import track as btrack

    parser.add_argument("--json", action="store_true",
                        help="print the JSON list of rows on stdout; default: a table")
    parser.add_argument("--methods", default=",".join(btrack.DEFAULT_METHODS),
                        metavar="M1,M2", help="methods among physics, pf, apf (default: "
                        "%(default)s)")
    parser.add_argument("--particles", type=_batches_arg,
                        default=list(btrack.DEFAULT_PARTICLES), metavar="P1,P2",
                        help="particle counts (default: "
                        f"{','.join(str(b) for b in btrack.DEFAULT_PARTICLES)})")
    parser.add_argument("--views", type=_batches_arg, default=list(btrack.DEFAULT_VIEWS),
                        metavar="V1,V2", help="camera counts (default: "
                        f"{','.join(str(b) for b in btrack.DEFAULT_VIEWS)})")
    parser.add_argument("--frames", type=_positive_int, default=3, metavar="N",
                        help="timed frames per configuration (default: %(default)s)")
    parser.add_argument("--prior", choices=("smooth", "constvel", "mocap"), default="smooth",
                        help="prior of pf / apf (default: %(default)s)")
    parser.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                        help="JAX CPU devices to split the particles over (default: one per "
                             "core)")
    parser.add_argument("--split", action="store_true",
                        help="split the particles over the CPU devices (`physcap track "
                             "--split`); default: one device")


def track_table(rows: list[dict]) -> str:
    """A readable table of the rows."""
    head = ("name", "particles", "frames/s", "motion s", "render+lik s", "control s",
            "sim s", "compile s", "RSS MB")
    f = lambda r, k: "-" if r.get(k) is None else f"{r[k]:.3f}"  # noqa: E731
    lines = [(r["name"], str(r["batch"]), f"{r['per_s']:.2f}", f(r, "motion_s"),
              f(r, "render_likelihood_s"), f(r, "control_s"), f(r, "sim_s"),
              f"{r['compile_s']:.0f}", f"{r['peak_rss_mb']:.0f}") for r in rows]
    return text_table(head, lines)


def run_track(args) -> tuple[list[dict], str]:
    """Run `bench track` for parsed arguments; print the rows; return them and a summary."""
    from physcap_jax.bench import track as btrack

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in ("physics", "pf", "apf")]
    if bad or not methods:
        raise ValueError(f"--methods: expected physics, pf or apf, got {args.methods!r}")
    t0 = time.perf_counter()
    rows = btrack.bench_track(methods, args.particles, args.views, frames=args.frames,
                              prior=args.prior, progress=sys.stderr,
                              devices="auto" if args.split else None)
    print(json.dumps(rows, indent=1) if args.json else track_table(rows))
    best = max(rows, key=lambda r: r["per_s"])
    return rows, (f"bench track: {len(rows)} rows in {time.perf_counter() - t0:.0f} s; "
                  f"fastest {best['per_s']:.2f} frames/s ({best['name']}, {best['batch']} "
                  "particles)")


def run_capture(args) -> tuple[list[dict], str]:
    """Run `bench capture` for parsed arguments; print the rows; return them and a
    summary."""
    from physcap_jax.bench.capture import bench_capture

    if args.population is not None and args.population < 4:
        raise ValueError(f"--population: must be >= 4, got {args.population}")
    rows = bench_capture(args.clip, args.frames, args.stage_frames, args.population,
                         args.generations, args.seeds, progress=sys.stderr)
    r = rows[0]
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        head = ("name", "worlds", "cand-steps/s", "gen/s", "sim share", "CMA share",
                "total s", "error mm")
        print(text_table(head, [(r["name"], str(r["batch"]), f"{r['per_s']:.0f}",
                                 f"{r['generations_per_s']:.3f}",
                                 f"{r['simulation_share']:.2f}", f"{r['cma_share']:.3f}",
                                 f"{r['total_s']:.0f}", f"{r['mean_joint_error_mm']:.1f}")]))
    return rows, (f"bench capture: {r['frames']} frames in {r['total_s']:.0f} s; "
                  f"{r['per_s']:.0f} candidate-steps/s on {r['cpu']} ({r['isa']})")
