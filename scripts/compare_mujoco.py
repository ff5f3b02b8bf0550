"""Compare the simulator with MuJoCo on the scenes of tests/test_vs_mujoco.py.

Prints one table row per scenario and comparison: the max (or the value) and the RMS over
time, in float32 and float64, and the tolerance that tests/test_vs_mujoco.py asserts
(in float32). Rows ending in ``_info`` and ``mujoco_*`` rows describe the references and are
not asserted unless a tolerance is shown. The scenes, the MuJoCo models and the metrics are
those of the test module, so the table is what the test measures.

Usage (with the dev extras installed, as ``make`` does)::

    python scripts/compare_mujoco.py [--dtype float32|float64|both] [--scenario NAME ...]
        [--option split_impulse=True] [--scale gravity=0.99] [--json]

``--option KEY=VALUE`` changes a ``SolverOptions`` field, ``--scale FIELD=FACTOR`` multiplies
an array field of our simulated Model (e.g. ``body_inertia``, ``gravity``, ``dt``,
``plane_friction``; MuJoCo keeps the unscaled values), to see how far a changed or broken
engine moves each number against its tolerance.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)  # float64 runs; float32 runs stay float32

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax.numpy as jnp  # noqa: E402

from physcap_jax.sim.model import SolverOptions, replace  # noqa: E402

__all__ = ["main"]

TEST_MODULE = Path(__file__).resolve().parent.parent / "tests" / "test_vs_mujoco.py"


def load_scenes():
    """Imports tests/test_vs_mujoco.py (the scenes, both engines' runs and the metrics)."""
    spec = importlib.util.spec_from_file_location("test_vs_mujoco", TEST_MODULE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _parse_value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(text)
    except ValueError:
        return float(text)


def _pairs(items: list[str], what: str) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"{what}: expected KEY=VALUE, got {item!r}")
        out[key] = _parse_value(value)
    return out


def _fmt(x) -> str:
    if x is None:
        return ""
    if isinstance(x, float) and math.isnan(x):
        return "nan"
    return f"{x:.3g}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dtype", choices=("float32", "float64", "both"), default="both")
    parser.add_argument("--scenario", nargs="*", default=None, help="scenario names")
    parser.add_argument("--option", action="append", default=[],
                        help="SolverOptions field, KEY=VALUE (repeatable)")
    parser.add_argument("--scale", action="append", default=[],
                        help="multiply a Model array field of ours, FIELD=FACTOR (repeatable)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")
    args = parser.parse_args(argv)

    T = load_scenes()
    fields = {f.name for f in dataclasses.fields(SolverOptions)}
    opts = _pairs(args.option, "--option")
    for k in opts:
        if k not in fields:
            raise SystemExit(f"--option: unknown SolverOptions field {k!r}")
    options = SolverOptions(**opts)
    scales = _pairs(args.scale, "--scale")
    patch = None
    if scales:
        def patch(model):
            return replace(model, **{k: getattr(model, k) * v for k, v in scales.items()})

    names = args.scenario or list(T.scenarios())
    unknown = set(names) - set(T.scenarios())
    if unknown:
        raise SystemExit(f"unknown scenario(s): {', '.join(sorted(unknown))}")
    dtypes = {"float32": [jnp.float32], "float64": [jnp.float64],
              "both": [jnp.float32, jnp.float64]}[args.dtype]

    results: dict[str, dict] = {}
    for dtype in dtypes:
        runs = T.Runs(dtype, options, patch)
        key = jnp.dtype(dtype).name
        for name in names:
            t0 = time.perf_counter()
            m = T.metrics(runs[name])
            results.setdefault(name, {})[key] = m
            print(f"# {name} {key}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)

    if args.json:
        print(json.dumps({"options": dataclasses.asdict(options), "scale": scales,
                          "results": results, "tolerances": T.TOL}, indent=1))
        return 0

    keys = [jnp.dtype(d).name for d in dtypes]
    head = ["scenario", "comparison"]
    for k in keys:
        head += [f"{k} max", f"{k} rms"]
    head += ["tolerance", "ok"]
    rows = []
    for name in names:
        first = results[name][keys[0]]
        for metric in first:
            row = [name, metric]
            for k in keys:
                v, rms = results[name][k][metric]
                row += [_fmt(v), _fmt(rms)]
            tol = T.TOL[name].get(metric)
            v32 = results[name][keys[0]][metric][0]
            row += [_fmt(tol), "" if tol is None else ("yes" if v32 < tol else "NO")]
            rows.append(row)
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) if i < 2 else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths)))
    print(f"dt = {T.DT:.6g} s; options: {options}; scale: {scales or 'none'}")
    print("ok: the first dtype's value against the test's tolerance "
          "(asserted in float32 by the test)")
    print(line(head))
    print(line(["-" * w for w in widths]))
    for r in rows:
        print(line(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
