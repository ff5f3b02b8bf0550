"""The `physcap` command line (docs/formats.md, "Command line").

Thin: parse, validate, call the package, report. Bad input (ValueError, OSError such as
FileNotFoundError) prints one line on stderr and exits with status 2; a simulation that
becomes non-finite prints one line and exits with status 1. Every command ends with a
one-line summary (on stderr where stdout carries JSON). Heavy modules (JAX) are imported
only when a command runs, so ``--help`` is fast.

Each command group is a module of this package with ``register(sub, fmt)``,
which adds its argparse parsers and sets ``handler=`` (args -> one-line summary) and, for
a command that writes files, ``check=`` (args -> None: checks its output paths with
:func:`physcap_jax.cli.args.output_dir` / :func:`physcap_jax.cli.args.output_file`; run
before JAX is even imported, so a bad ``--out`` fails at once). A new group is one more
entry in `COMMAND_GROUPS`.

Compiled programs are kept in JAX's persistent compilation cache
(:func:`physcap_jax.sim.compile.enable_cache`): ``$PHYSCAP_CACHE_DIR``, else the per-user
cache directory (``~/.cache/physcap_jax/xla`` on Linux); ``--no-cache`` or
``PHYSCAP_CACHE_DIR=off`` turns it off.
"""

from __future__ import annotations

import argparse
import sys

from physcap_jax import __version__
from physcap_jax.cli import (
    bench,
    capture,
    mocap,
    plot,
    replay,
    retarget,
    simulate,
    track,
    vision,
    vision_data,
)

__all__ = ["main"]

COMMAND_GROUPS = (simulate, replay, vision_data, vision, retarget, mocap, plot, track,
                  capture)

_NO_CACHE_HELP = ("do not use the compilation cache (default: $PHYSCAP_CACHE_DIR, else "
                  "~/.cache/physcap_jax/xla; PHYSCAP_CACHE_DIR=off also turns it off)")


class _CommandParser(argparse.ArgumentParser):
    """The parser of a command: ``--no-cache`` after the command too (``physcap simulate
    S.yaml --no-cache``); SUPPRESS keeps the global option's value when it is not given.
    Nested commands (``bench sim``) are parsers of this class too."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS,
                          help=_NO_CACHE_HELP)


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="physcap", formatter_class=fmt,
        description="Physics-based human motion capture in JAX (Vondrak 2013).",
        epilog="Run `physcap COMMAND --help` for the options of a command. Exit status: 0 "
               "ok, 1 simulation failure, 2 bad input.")
    p.add_argument("--version", action="version", version=f"physcap {__version__}")
    p.add_argument("--no-cache", action="store_true", help=_NO_CACHE_HELP)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True,
                           parser_class=_CommandParser)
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
    try:
        if getattr(args, "check", None) is not None:
            args.check(args)  # output paths, before anything is loaded or compiled
        _set_up_jax(args)
        summary = args.handler(args)
    except (ValueError, OSError) as e:  # OSError: a path the checks could not foresee
        print(f"physcap {args.command}: error: {_one_line(e, args.command)}", file=sys.stderr)
        return 2
    except FloatingPointError as e:
        print(f"physcap {args.command}: error: {_one_line(e, args.command)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"physcap {args.command}: interrupted", file=sys.stderr)
        return 130
    json_out = getattr(args, "json", False)
    print(summary, file=sys.stderr if json_out else sys.stdout, flush=True)
    return 0


def _set_up_jax(args) -> None:
    # one CPU device per core, so batched rollouts can use them all (sim.parallel); must
    # happen before JAX starts, which the commands' lazy imports allow
    from physcap_jax.sim.parallel import use_cpu_cores

    use_cpu_cores(getattr(args, "cpu_devices", None), quiet=True)
    from physcap_jax.sim.compile import disable_cache, enable_cache

    if args.no_cache:
        disable_cache()
    else:
        enable_cache()


def _one_line(e: BaseException, command: str) -> str:
    """The message on one line, without a leading ``<command>: `` (library functions name
    themselves, e.g. "calibrate: ...", and the line already starts with the command)."""
    if isinstance(e, OSError) and e.strerror and e.filename is not None:
        text = f"{e.filename}: {e.strerror[:1].lower()}{e.strerror[1:]}"  # errno errors
    else:
        text = str(e) or type(e).__name__
    text = " ".join(text.split())
    prefix = f"{command}: "
    while text.startswith(prefix):
        text = text[len(prefix):]
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
