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

`enable_cache` turns on JAX's persistent compilation cache (the `physcap` command does it
for every run; library users call it once): compiled programs are kept on disk, so the
next process with the same configuration loads them instead of compiling again.
"""

from __future__ import annotations

import functools
import inspect
import os
import sys
import warnings
from pathlib import Path

import jax
import numpy as np

__all__ = ["CACHE_ENV", "CACHE_OFF", "CPU_OPTIONS", "cache_dir", "compile_once",
           "compiler_options", "default_cache_dir", "disable_cache", "enable_cache", "jit",
           "tracing"]

CACHE_ENV = "PHYSCAP_CACHE_DIR"  # the cache directory, or one of CACHE_OFF
CACHE_OFF = ("off", "none", "no", "0", "false")  # values of CACHE_ENV that disable the cache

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


def tracing(tree) -> bool:
    """Whether any leaf of `tree` is a JAX tracer (the call is inside a `jax.jit`,
    `jax.vmap`, `jax.grad`, `lax.scan`, ... being traced)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _staging() -> bool:
    """Whether a `jax.jit` (or another staging transformation) is being traced, even when
    the call at hand has only constant arguments: a new array is then a tracer."""
    return isinstance(jax.lax.full((), 0, np.int8), jax.core.Tracer)


def compile_once(static_argnames: tuple[str, ...] = (), options: bool = True):
    """Decorator for a public entry point: a call from plain Python runs one compiled
    program per static configuration (`jax.jit` with `static_argnames`, and the
    simulator's `compiler_options` when `options`), kept for the rest of the process
    (and on disk with `enable_cache`), so a second call with new array values but the
    same shapes, dtypes and static arguments does not compile again. A call inside a
    trace (its array arguments are tracers: the caller's own `jit`, `vmap`, `grad` or
    `scan`; or any call while a `jit` is being traced, even with constant arguments) runs
    the plain function, inlined in the caller's program as before.

    Static arguments must be hashable; lists and tuples of them are made tuples. A call
    whose static arguments cannot be hashed (e.g. an array where a static value belongs)
    runs the plain function uncompiled, as JAX would eagerly.

    The plain function stays reachable as ``wrapper.__wrapped__``; ``wrapper.cache_size()``
    counts the programs compiled so far.
    """
    static_argnames = tuple(static_argnames)

    def deco(fun):
        sig = inspect.signature(fun)
        compiled = []  # created at the first call: compiler_options() starts the backend

        @functools.wraps(fun)
        def wrapper(*args, **kwargs):
            bound = sig.bind(*args, **kwargs)
            bound.apply_defaults()
            a = bound.arguments
            dynamic = [v for k, v in a.items() if k not in static_argnames]
            if tracing(dynamic) or _staging():
                return fun(*args, **kwargs)
            for k in static_argnames:
                if isinstance(a.get(k), list):
                    a[k] = tuple(a[k])
            try:
                hash(tuple(a[k] for k in static_argnames))
            except TypeError:
                return fun(*args, **kwargs)
            if not compiled:
                jit_ = jit if options else jax.jit
                compiled.append(jit_(fun, static_argnames=static_argnames))
            try:
                return compiled[0](**a)
            except ValueError as e:  # inside a transformation that is not top level
                if "compiler_options" not in str(e):
                    raise
                return fun(*args, **kwargs)

        wrapper.cache_size = lambda: compiled[0]._cache_size() if compiled else 0
        return wrapper

    return deco


# ------------------------------------------------------------------ compilation cache


def default_cache_dir() -> Path:
    """The per-user cache directory of physcap's compiled programs:
    ``$XDG_CACHE_HOME/physcap_jax/xla`` (default ``~/.cache/physcap_jax/xla``) on Linux,
    ``~/Library/Caches/physcap_jax/xla`` on macOS, ``%LOCALAPPDATA%\\physcap_jax\\xla``
    on Windows."""
    if sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    elif os.name == "nt":
        base = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local")
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "physcap_jax" / "xla"


def cache_dir(path: str | os.PathLike | None = None) -> Path | None:
    """The cache directory `enable_cache` uses: ``path`` if given, else the environment
    variable ``PHYSCAP_CACHE_DIR`` (`CACHE_ENV`; one of `CACHE_OFF`, e.g. ``off``, means no
    cache: None), else the directory JAX already uses (``JAX_COMPILATION_CACHE_DIR`` or an
    earlier ``jax.config.update("jax_compilation_cache_dir", ...)``), else
    `default_cache_dir`. Nothing is created."""
    if path is None:
        env = os.environ.get(CACHE_ENV, "").strip()
        if env.lower() in CACHE_OFF:
            return None
        path = env or jax.config.jax_compilation_cache_dir or default_cache_dir()
    return Path(path).expanduser()


def enable_cache(path: str | os.PathLike | None = None, min_compile_time_s: float = 0.0
                 ) -> Path | None:
    """Turns on JAX's persistent compilation cache in this process.

    Compiled programs (keyed by the program, the compiler options, the devices and the
    JAX version) are written to the directory, and a later process compiling the same
    program loads it instead: a repeated ``physcap simulate`` of a scene skips most of its
    compilation (docs/performance.md). Call it before the first compilation; a later call
    applies to later compilations. The directory is created (mode 0700: JAX trusts its
    cache, so nobody else may write there); deleting it is always safe.

    Args:
        path: Cache directory; None: `cache_dir` (``PHYSCAP_CACHE_DIR``, ``off`` to
            disable, else the platform's per-user cache directory, `default_cache_dir`).
        min_compile_time_s: Only programs that took at least this long to compile are
            written (JAX's ``jax_persistent_cache_min_compile_time_secs``; its default, 1 s,
            leaves out the many small programs around a rollout, which add up to seconds).

    Returns:
        The directory in use, or None when the cache is off (``PHYSCAP_CACHE_DIR=off``) or
        the directory cannot be created or written (a warning says so; compilation then
        works as without a cache).
    """
    d = cache_dir(path)
    if d is None:
        disable_cache()
        return None
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not os.access(d, os.W_OK | os.X_OK):
            raise PermissionError(f"{d}: not writable")
    except OSError as e:
        warnings.warn(f"sim.compile: no compilation cache ({e}); compiling without one",
                      stacklevel=2)
        disable_cache()
        return None
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # no size limit
    _reset_cache()
    return d


def disable_cache() -> None:
    """Turns the persistent compilation cache off for later compilations in this process
    (programs already loaded stay loaded; nothing is deleted)."""
    jax.config.update("jax_compilation_cache_dir", None)
    _reset_cache()


def _reset_cache() -> None:
    # JAX decides once, at its first compilation, whether the cache is used; a reset makes
    # the next compilation look at the configuration again
    from jax.experimental.compilation_cache import compilation_cache

    compilation_cache.reset_cache()
