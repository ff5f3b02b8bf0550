"""The machine a benchmark ran on: CPU model and widest vector extension.

Every benchmark row carries ``cpu`` and ``isa`` (docs/formats.md, "Benchmark output"):
the same code runs at different speeds on CPUs with and without 512-bit vectors, so a
ratio is only comparable between rows of the same machine.
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

__all__ = ["ISA_ORDER", "cpu_flags", "cpu_model", "isa_cap", "machine_fields", "widest_isa"]

# widest first; x86 AVX-512 foundation, AVX2, AVX, SSE4.2; ARM SVE, NEON (asimd)
ISA_ORDER = ("avx512f", "avx2", "avx", "sse4_2", "sve", "asimd")


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return ""


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name ("model name" of /proc/cpuinfo; the platform's processor
    string elsewhere; "unknown" if neither says)."""
    text = _cpuinfo() if cpuinfo is None else cpuinfo
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("model name", "Model", "Processor") and value.strip():
            return value.strip()
    return platform.processor() or platform.machine() or "unknown"


def cpu_flags(cpuinfo: str | None = None) -> set[str]:
    """The CPU feature flags ("flags" on x86, "Features" on ARM) of /proc/cpuinfo."""
    text = _cpuinfo() if cpuinfo is None else cpuinfo
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return set(value.split())
    return set()


def widest_isa(flags: set[str]) -> str:
    """The widest vector extension in `flags` (ISA_ORDER), or "unknown"."""
    for isa in ISA_ORDER:
        if isa in flags:
            return isa
    return "unknown"


def isa_cap(xla_flags: str | None = None) -> str | None:
    """The ISA XLA's CPU code generation is limited to by ``--xla_cpu_max_isa=NAME`` in
    `xla_flags` (default ``$XLA_FLAGS``), lower case; None without that flag."""
    text = os.environ.get("XLA_FLAGS", "") if xla_flags is None else xla_flags
    cap = None
    for word in text.split():
        key, _, value = word.partition("=")
        if key.lstrip("-") == "xla_cpu_max_isa" and value:
            cap = value.lower()
    return cap


@functools.lru_cache(maxsize=1)
def machine_fields() -> dict:
    """{"cpu": model, "isa": widest vector extension} of this machine, plus "isa_cap"
    (XLA limited to an ISA, `isa_cap`) and "native_lib" (the solve kernel loaded from
    ``$PHYSCAP_NATIVE_LIB``) when the process runs that way (scripts/bench_isa_cap.py)."""
    out = {"cpu": cpu_model(), "isa": widest_isa(cpu_flags())}
    cap = isa_cap()
    if cap:
        out["isa_cap"] = cap
    from physcap_jax.sim.native import LIB_ENV

    lib = os.environ.get(LIB_ENV, "").strip()
    if lib:
        out["native_lib"] = Path(lib).name
    return out
