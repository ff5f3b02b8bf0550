"""`physcap bench sim` as on an AVX2-only CPU, run on a CPU with AVX-512, against the
same benchmark uncapped in the same run.

A CPU with AVX-512 can run the code an AVX2-only CPU would run: XLA's code generation is
limited with ``XLA_FLAGS=--xla_cpu_max_isa=AVX2`` (for the simulator's XLA programs and
for MJX alike, both in the benchmark's process), and the solve kernel is compiled once
more from the same source for x86-64-v3 (AVX2, FMA off as in the installed build) with
its per-width clones off (``-DPHYSCAP_CLONES=``), and loaded through
``PHYSCAP_NATIVE_LIB``. MuJoCo C is the same binary either way (its wheels do not use
AVX-512). What this cannot reproduce is an AVX2 CPU's own cache sizes, clocks and core
counts: it measures the code path, not another machine.

    python scripts/bench_isa_cap.py                          # batches 1, 64, 1024
    python scripts/bench_isa_cap.py --batches 1024 --json    # the rows as JSON

Prints per batch and configuration the steps/s of both runs and their ratios to the
peers (MuJoCo C, MJX) measured in the same process; the rows carry "isa_cap" and
"native_lib" (`physcap_jax.bench.machine.machine_fields`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "physcap_jax" / "sim" / "_native" / "pgs.cc"


def build_avx2_kernel(out_dir: Path) -> Path:
    """The solve kernel compiled for AVX2 only (a shared library in `out_dir`)."""
    import jaxlib

    include = Path(jaxlib.__file__).resolve().parent / "include"
    lib = out_dir / "_pgs_avx2.so"
    cmd = [os.environ.get("CXX", "g++"), "-std=c++17", "-O3", "-ffp-contract=off", "-w",
           "-march=x86-64-v3", "-DPHYSCAP_CLONES=", "-shared", "-fPIC",
           f"-I{include}", str(SOURCE), "-o", str(lib)]
    subprocess.run(cmd, check=True)
    return lib


def bench(batches: str, env_extra: dict) -> list[dict]:
    env = dict(os.environ, **env_extra)
    cmd = [sys.executable, "-m", "physcap_jax", "bench", "sim", "--batches", batches,
           "--json"]
    res = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return json.loads(res.stdout)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,64,1024")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        lib = build_avx2_kernel(Path(tmp))
        flags = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_max_isa=AVX2").strip()
        runs = {"native": bench(a.batches, {}),
                "avx2": bench(a.batches, {"XLA_FLAGS": flags,
                                          "PHYSCAP_NATIVE_LIB": str(lib)})}
    if a.json:
        print(json.dumps([dict(r, run=k) for k, rows in runs.items() for r in rows]))
        return 0
    cpu = runs["native"][0].get("cpu", "?")
    print(f"CPU: {cpu}, widest ISA {runs['native'][0].get('isa', '?')}; "
          "'avx2' = XLA capped to AVX2 + kernel built for AVX2")
    print(f"{'name':<32} {'batch':>6} {'run':>7} {'steps/s':>10} {'ratio':>7} reference")
    for k, rows in runs.items():
        for r in rows:
            ratio = "" if r.get("ratio") is None else f"{r['ratio']:.2f}"
            print(f"{r['name']:<32} {r['batch']:>6} {k:>7} {r['per_s']:>10.0f} {ratio:>7} "
                  f"{r.get('reference') or ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
