"""Measure the peer engines (MuJoCo C, MuJoCo batched, MJX) on a reference model.

Prints one JSON object per measurement and line as soon as it is measured, or with ``--json``
one JSON list at the end, in the format of ``physcap bench --json``. The peers are references
themselves, so ``reference``, ``reference_per_s`` and ``ratio`` are null. ``peak_rss_mb`` is the
process's peak so far, so it includes the measurements before it.

Usage (with the package installed, as ``make`` does, or with ``PYTHONPATH=.``)::

    python scripts/bench_peers.py [--steps 100] [--batch 1024] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from physcap_jax.bench import peers
from physcap_jax.bench.sim import peak_rss_mb

__all__ = ["main"]


def _row(result: dict, batch: int, method: str) -> dict:
    """Format one peer measurement as a benchmark-output object."""
    return {
        "name": result["reference"],
        "batch": batch,
        "per_s": result["per_s"],
        "unit": "steps",
        "compile_s": result["compile_s"],
        "peak_rss_mb": peak_rss_mb(),
        "method": method,
        "reference": None,
        "reference_per_s": None,
        "ratio": None,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the peer benchmarks and print their results.

    Args:
        argv: Command-line arguments; None reads ``sys.argv``.

    Returns:
        The exit status: 0 on success, 2 for a missing model or a bad argument value.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model",
        default="humanoid_floorall.xml",
        help="MJCF path, or a file name in the shared reference_models folder",
    )
    parser.add_argument("--steps", type=int, default=100, help="steps of each batched world")
    parser.add_argument("--single-steps", type=int, default=5000, help="single-thread steps")
    parser.add_argument("--batch", type=int, default=1024, help="worlds per batched run")
    parser.add_argument("--dt", type=float, default=None, help="time step (default: model's)")
    parser.add_argument("--skip-mjx", action="store_true", help="do not run the MJX benchmark")
    parser.add_argument("--json", action="store_true", help="print one JSON list at the end")
    args = parser.parse_args(argv)
    if min(args.steps, args.single_steps, args.batch) < 1:
        print("bench_peers: --steps, --single-steps and --batch must be >= 1", file=sys.stderr)
        return 2
    try:
        path = Path(args.model)
        xml = str(path if path.is_file() else peers.reference_model_path(args.model))
        rows = []

        def emit(row: dict) -> None:
            rows.append(row)
            if not args.json:
                print(json.dumps(row), flush=True)

        single = peers.mujoco_single_thread(xml, steps=args.single_steps, dt=args.dt)
        emit(_row(single, 1, "mj_step"))
        batched = peers.mujoco_batch(xml, nworld=args.batch, steps=args.steps, dt=args.dt)
        emit(_row(batched, args.batch, batched["method"]))
        if not args.skip_mjx:
            mjx = peers.mjx_batch(xml, batch=args.batch, steps=args.steps, dt=args.dt)
            emit(_row(mjx, args.batch, "jax.vmap"))
    except (FileNotFoundError, ValueError) as err:
        print(f"bench_peers: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
