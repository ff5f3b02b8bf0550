"""The `physcap` command line (docs/formats.md, "Command line").

Thin: parse, validate, call the package, report. Bad input (ValueError,
FileNotFoundError) prints one line on stderr and exits with status 2; a simulation that
becomes non-finite prints one line and exits with status 1. Every command ends with a
one-line summary (on stderr where stdout carries JSON). Heavy modules (JAX) are imported
only when a command runs, so ``--help`` is fast.

Each command group is a module of this package with ``register(sub, fmt)``,
which adds its argparse parsers and sets ``handler=`` (args -> one-line summary).
"""

from __future__ import annotations

import argparse
import sys

from physcap_jax import __version__
from physcap_jax.cli import bench, mocap, retarget, simulate, vision, vision_data

__all__ = ["main"]

COMMAND_GROUPS = (simulate, vision_data, vision, retarget, mocap)


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="physcap", formatter_class=fmt,
        description="Physics-based human motion capture in JAX (Vondrak 2013).",
        epilog="Run `physcap COMMAND --help` for the options of a command. Exit status: 0 "
               "ok, 1 simulation failure, 2 bad input.")
    p.add_argument("--version", action="version", version=f"physcap {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for group in COMMAND_GROUPS:
        group.register(sub, fmt)
    b = sub.add_parser("bench", formatter_class=fmt, help="throughput benchmarks",
                       description="Throughput benchmarks; --json prints the JSON list of rows.")
    bench.register(b.add_subparsers(dest="target", metavar="TARGET", required=True), fmt)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `physcap` console script.

    Args:
        argv: Arguments without the program name; None reads sys.argv.

    Returns:
        The exit status (0 ok, 1 simulation failure, 2 bad input). argparse errors and
        ``--help`` raise SystemExit (status 2 and 0).
    """
    args = _parser().parse_args(argv)
    # one CPU device per core, so batched rollouts can use them all (sim.parallel); must
    # happen before JAX starts, which the commands' lazy imports allow
    from physcap_jax.sim.parallel import use_cpu_cores

    use_cpu_cores(getattr(args, "cpu_devices", None), quiet=True)
    try:
        summary = args.handler(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"physcap {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except FloatingPointError as e:
        print(f"physcap {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"physcap {args.command}: interrupted", file=sys.stderr)
        return 130
    json_out = getattr(args, "json", False)
    print(summary, file=sys.stderr if json_out else sys.stdout, flush=True)
    return 0


def _one_line(e: BaseException) -> str:
    text = str(e) or type(e).__name__
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
