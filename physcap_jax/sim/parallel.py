"""Using every CPU core for batched rollouts.

XLA runs one computation on one CPU device, and a chain of small vector operations (the
PGS solve) does not spread over cores by itself. Several host devices do: with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` JAX shows N CPU devices and
`physcap_jax.sim.step.rollout_batch` (devices="auto") splits the worlds over them with
`jax.shard_map`. The flag must be set before JAX starts its CPU backend, so call
`use_cpu_cores` first thing (the `physcap` command does); on a GPU machine it changes
nothing for the GPU. Measured speed-ups: docs/performance.md.
"""

from __future__ import annotations

import os
import re
import sys
import warnings

__all__ = ["use_cpu_cores"]

_FLAG = "--xla_force_host_platform_device_count"


def _backend_started() -> bool:
    """Whether JAX has already created its backends (XLA_FLAGS no longer take effect)."""
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(xb is not None and getattr(xb, "_backends", None))


def use_cpu_cores(n: int | None = None, quiet: bool = False) -> int:
    """Ask JAX for `n` CPU devices (default: the cores this process may use).

    Returns the number requested. An explicit device count already in XLA_FLAGS is kept.
    Warns (unless quiet) and changes nothing when the JAX backend has already started.
    """
    if n is None:
        try:
            n = len(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not Linux
            n = os.cpu_count() or 1
    n = max(1, int(n))
    flags = os.environ.get("XLA_FLAGS", "")
    m = re.search(_FLAG + r"=(\d+)", flags)
    if m:
        return int(m.group(1))
    if _backend_started():
        if quiet:
            return 1
        warnings.warn("use_cpu_cores: the JAX backend has already started; set XLA_FLAGS="
                      f"{_FLAG}={n} before importing jax to use {n} CPU devices",
                      stacklevel=2)
        return 1
    os.environ["XLA_FLAGS"] = (flags + f" {_FLAG}={n}").strip()
    return n
