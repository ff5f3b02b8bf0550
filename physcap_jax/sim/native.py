"""The constraint solve of a step as one compiled CPU kernel (an XLA FFI custom call).

The pure-JAX solve (`physcap_jax.sim.solver`) is a chain of about 130 small XLA kernels
per sweep, 16 sweeps per step, and its cost is the number of kernels, not their size
(docs/performance.md). `_native/pgs.cc` (built with the package by `setup.py`) does the
row set-up, the sweeps and the residual of the pure-JAX solve, the row updates in the
same order (`solver._solve_jax` with its compact sweeps), for a whole batch of worlds in
one call: tiles of 8 worlds whose rows stay in cache for all sweeps, every operation
vectorised over the tile's worlds (a single world in a tile of one), skipping the
structural zeros of the rows. It reads the batch where it is: the trailing axis of
`step_batch`'s batch-last arrays, or the leading axis that `jax.vmap` of a single-world
step adds.

Used by `solver.solve` when the topology asks for it (`SolverOptions.native`, on by
default), the arrays are float32 and the program runs on a CPU
(`jax.lax.platform_dependent`: other platforms run the pure-JAX solve of the same
program). Derivatives never go through the kernel: `solver._solve_native` has a custom
JVP rule on the pure-JAX solve. `jax.vmap` of a step moves the mapped axis into the
kernel's batch of worlds (`jax.custom_batching.custom_vmap`), so a vmapped single-world
step is one kernel call too.

`available()` says whether the kernel was built and loads; ``PHYSCAP_NATIVE=0`` in the
environment turns it off for the process (the pure-JAX solve everywhere), and
``PHYSCAP_NATIVE_LIB=PATH`` loads another build of the same source instead of the
installed one (scripts/bench_isa_cap.py: the kernel compiled for AVX2 only).
"""

from __future__ import annotations

import ctypes
import functools
import importlib.machinery
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ENV", "LIB_ENV", "available", "library_path", "solve"]

ENV = "PHYSCAP_NATIVE"  # "0", "off", "no" or "false": never use the kernel
LIB_ENV = "PHYSCAP_NATIVE_LIB"  # a kernel library to load instead of the installed one
_TARGET = "physcap_pgs_solve"
_HERE = Path(__file__).resolve().parent / "_native"


def library_path() -> Path | None:
    """The kernel library to load: ``$PHYSCAP_NATIVE_LIB`` when set (it must exist), else
    the built one (`physcap_jax/sim/_native/_pgs*.so`), or None."""
    override = os.environ.get(LIB_ENV, "").strip()
    if override:
        p = Path(override)
        if not p.is_file():
            raise FileNotFoundError(f"{LIB_ENV}: no such kernel library: {override}")
        return p
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = _HERE / f"_pgs{suffix}"
        if p.is_file():
            return p
    return None


@functools.lru_cache(maxsize=1)
def _load() -> bool:
    if os.environ.get(ENV, "").strip().lower() in ("0", "off", "no", "false"):
        return False
    path = library_path()
    if path is None:
        return False
    try:
        lib = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(_TARGET, jax.ffi.pycapsule(lib.PhyscapPgsSolve),
                                    platform="cpu")
    except (OSError, AttributeError):
        return False
    return True


def available() -> bool:
    """True when the kernel is built, loads, and is not turned off by ``PHYSCAP_NATIVE``."""
    return _load()


def _call(nsweeps, index, last, *args):
    """The custom call on arrays whose batch is one axis W: leading (batch-first) or,
    with `last`, trailing (batch-last)."""
    jx, _, _, v0 = args[:4]
    w, r = (jx.shape[2], jx.shape[0]) if last else jx.shape[:2]
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
    out = (f32(*v0.shape), f32(*v0.shape), f32(r, w) if last else f32(w, r), f32(w), f32(w))
    return jax.ffi.ffi_call(_TARGET, out)(
        *args, *(jnp.asarray(a, jnp.int32) for a in index), nsweeps=np.int64(nsweeps),
        batch_last=np.int64(last))


def _kernel(nsweeps, index, last):
    """`_call` for this plan, with a vmap rule: the mapped axis joins the worlds (merged
    with W, in front of it) and is split off again in the results."""

    @jax.custom_batching.custom_vmap
    def kernel(*args):
        return _call(nsweeps, index, last, *args)

    @kernel.def_vmap
    def rule(axis_size, in_batched, *args):
        full = []
        for a, b in zip(args, in_batched):
            if not b:
                a = jnp.broadcast_to(a, (axis_size,) + a.shape)
            if last:  # (L, ..., W) -> (..., L * W): world l * W + w
                a = jnp.moveaxis(a, 0, -2)
                a = a.reshape(a.shape[:-2] + (-1,))
            else:  # (L, W, ...) -> (L * W, ...)
                a = a.reshape((-1,) + a.shape[2:])
            full.append(a)
        outs = kernel(*full)
        if last:
            res = tuple(jnp.moveaxis(o.reshape(o.shape[:-1] + (axis_size, -1)), -2, 0)
                        for o in outs)
        else:
            res = tuple(o.reshape((axis_size, -1) + o.shape[1:]) for o in outs)
        return res, (True,) * len(res)

    return kernel


def solve(nsweeps, index, jx, jy, scal, v, minv, iinv, omega, momentum):
    """The constraint solve of `solver._solve_jax` (set-up, `nsweeps` accelerated sweeps,
    residual) as one kernel call.

    Arrays are float32, batch-last with any trailing batch axes `bs` (the solver's
    layout): jx, jy (R, 6, *bs), scal (R, 9, *bs) (the fields `solver._SCALARS` and the
    initial impulse), v (nb, 6, *bs), minv (nb, *bs), iinv (nb, 3, 3, *bs); omega and
    momentum () or (*bs). The kernel reads them as they are, the batch axes merged into
    one (a reshape, no copy); a single world (bs = ()) is one world, and `jax.vmap` of it
    a batch-first batch (the mapped axis in front). `index` = (row, bx, by, norm, split)
    per entry of the sweep order (static numpy, `solver._entries`). Returns (v, p, lam
    (R, *bs), residual max (*bs), rms (*bs)).
    """
    if not _load():
        raise RuntimeError("the physcap_jax CPU kernel is not available "
                           f"(built: {library_path() is not None}; ${ENV}: "
                           f"{os.environ.get(ENV, 'unset')})")
    bs = v.shape[2:]
    nb = v.shape[0]
    if not bs:  # one world: a batch of one, batch-first (vmap adds worlds in front)
        one = lambda a: a[None]
        outs = _kernel(int(nsweeps), index, False)(
            one(jx), one(jy), one(scal), one(v), one(minv), one(iinv.reshape(nb, 9)),
            one(jnp.asarray(omega, jnp.float32)), one(jnp.asarray(momentum, jnp.float32)))
        return tuple(o[0] for o in outs)
    w = int(np.prod(bs))
    merge = lambda a, k: a.reshape(a.shape[:k] + (w,))  # (item axes, *bs) -> (items, W)
    per_world = lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), bs).reshape(w)
    outs = _kernel(int(nsweeps), index, True)(
        merge(jx, 2), merge(jy, 2), merge(scal, 2), merge(v, 2), merge(minv, 1),
        iinv.reshape((nb, 9, w)), per_world(omega), per_world(momentum))
    return tuple(o.reshape(o.shape[:-1] + bs) for o in outs)
