"""The `physcap` command line: argparse front-ends only (:mod:`physcap_jax.cli.main`).

Each module is one command group; none computes anything itself, they call
:mod:`physcap_jax.app` and the library packages.
"""

__all__ = []
