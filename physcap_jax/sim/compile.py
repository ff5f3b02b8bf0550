"""XLA compiler options for simulator code on the CPU.

The PGS solve is a long chain of small reductions and element-wise updates. Five of XLA
CPU's settings are slow on this chain (measured, docs/performance.md, "XLA compiler
options"):

- the YNNPACK reduction fusions that XLA (jaxlib 0.10) gives the small set-up
  reductions (``xla_cpu_experimental_ynn_fusion_type=""`` turns them off);
- the MLIR fusion emitters (``xla_cpu_use_fusion_emitters=False`` falls back to the
  classic loop emitters);
- XLA's preference for 256-bit vectors: a batch-last chunk of 16 float32 worlds is one
  512-bit register (``xla_cpu_prefer_vector_width=512``; a preference, so a CPU without
  AVX-512 keeps its widest vectors);
- NaN-propagating min/max: every bound of the lo-hi LCP is a clip, lowered with NaN checks
  by default (``xla_cpu_enable_fast_min_max=True`` drops them; finite inputs give the same
  bits, and a NaN state is still a NaN state, since velocities and poses are updated by
  arithmetic, not by min/max — `StepInfo.nonfinite` still reports it);
- the copy insertion that does not look into loop regions
  (``xla_cpu_copy_insertion_use_region_analysis=True`` saves copies of the sweep loop's
  carried arrays; same results).

All five are per-compilation options (``jax.jit(..., compiler_options=...)``), so they apply
to the simulator's own executables only: the fusion emitters make other code, e.g. the
soft rasterizer, three to four times faster, so they are not switched off process-wide.
Use `jit` (or pass `compiler_options()` to your own `jax.jit`) for code whose time goes
to the simulator. On other backends, or a jaxlib that rejects the options, the options
are empty and `jit` is `jax.jit`.
"""

from __future__ import annotations

import functools
import warnings

import jax
import numpy as np

__all__ = ["CPU_OPTIONS", "compiler_options", "jit"]

CPU_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_prefer_vector_width": 512,
    "xla_cpu_enable_fast_min_max": True,
    "xla_cpu_copy_insertion_use_region_analysis": True,
}


@functools.lru_cache(maxsize=None)
def _accepted(backend: str) -> bool:
    """Whether this jaxlib compiles with `CPU_OPTIONS` on `backend` (the CPU only)."""
    if backend != "cpu":
        return False
    try:
        jax.jit(lambda x: x + 1, compiler_options=CPU_OPTIONS).lower(np.float32(0)).compile()
    except Exception as e:  # an XLA without these options
        warnings.warn(f"sim.compile: XLA rejected the simulator's CPU options ({e}); "
                      "compiling with the defaults", stacklevel=3)
        return False
    return True


def compiler_options() -> dict:
    """The options for `jax.jit(..., compiler_options=...)` of simulator code on the
    default backend: `CPU_OPTIONS` on the CPU (when this jaxlib accepts them), else {}.
    Starts the JAX backend (call `sim.parallel.use_cpu_cores` before, if at all)."""
    return dict(CPU_OPTIONS) if _accepted(jax.default_backend()) else {}


def jit(fun, **kwargs):
    """`jax.jit(fun, **kwargs)` with `compiler_options()` (explicit compiler_options in
    kwargs win over them)."""
    opts = {**compiler_options(), **(kwargs.pop("compiler_options", None) or {})}
    return jax.jit(fun, compiler_options=opts or None, **kwargs)
