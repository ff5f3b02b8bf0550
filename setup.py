"""Builds the optional CPU kernel of the PGS sweeps (physcap_jax/sim/_native/pgs.cc).

The kernel is an XLA FFI custom call: it needs the XLA FFI headers that jaxlib ships
(a build requirement, pyproject.toml) and a C++17 compiler. Without a compiler the
build of the kernel fails with a warning and the package installs without it: the
simulator then runs its pure-JAX sweeps (`physcap_jax.sim.native.available()` is False).

The row updates are compiled once per vector width (x86-64: AVX-512, AVX2 and the
baseline, chosen at run time by the CPU: `target_clones`), with floating-point
contraction off, so the result of a world does not depend on the CPU's vector width or
on its position in the batch.
"""

import os

from setuptools import Extension, setup


def _ffi_include() -> list[str]:
    try:
        import jaxlib
    except ImportError:  # no jaxlib in the build environment: the kernel is skipped
        return []
    return [os.path.join(os.path.dirname(jaxlib.__file__), "include")]


setup(
    ext_modules=[
        Extension(
            "physcap_jax.sim._native._pgs",
            sources=["physcap_jax/sim/_native/pgs.cc"],
            include_dirs=_ffi_include(),
            language="c++",
            extra_compile_args=["-std=c++17", "-O3", "-ffp-contract=off", "-w"],
            optional=True,
        )
    ]
)
