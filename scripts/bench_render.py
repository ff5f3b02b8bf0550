"""Soft silhouette rendering throughput of vondrak18 at 160x90 against a naive 3-D
ray-vs-capsule rasterizer (same as ``physcap bench render``; see
physcap_jax/bench/render.py for the method).

Usage (with the package installed, as ``make`` does, or with ``PYTHONPATH=.``)::

    python scripts/bench_render.py [--json] [--batches 1,64,1024] [--views 1] [--no-reference]
"""

from __future__ import annotations

import sys

from physcap_jax.cli.main import main

__all__ = []

if __name__ == "__main__":
    sys.exit(main(["bench", "render", *sys.argv[1:]]))
