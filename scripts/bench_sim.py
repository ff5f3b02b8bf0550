"""Batched simulation throughput of vondrak18 against MuJoCo C and MJX (same as
``physcap bench sim``; see physcap_jax/bench/sim.py for the method).

Usage (with the package installed, as ``make`` does, or with ``PYTHONPATH=.``)::

    python scripts/bench_sim.py [--json] [--batches 1,64,1024,4096] [--steps 10] [--no-peers]
"""

from __future__ import annotations

import sys

from physcap_jax.cli.main import main

__all__ = []

if __name__ == "__main__":
    sys.exit(main(["bench", "sim", *sys.argv[1:]]))
