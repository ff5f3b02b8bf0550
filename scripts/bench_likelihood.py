"""Throughput of soft silhouettes + the silhouette likelihood (thesis eq. 4.14).

For batches of random vondrak18 poses (joint angles uniform in their limits, random root
orientation, `raster.random_poses`) one jit-compiled function does forward kinematics,
soft rasterisation (`Rasterizer.masks_from_q`, sharpness 2/px) into V views of 160x90
and the per-pose energy sum_views A/(A+C) + B/(B+C) against a fixed observed mask
(the hard silhouette of another pose). Also timed: the rasterizer alone, and the
value-and-gradient of the summed energy with respect to the poses (``--grad``).

Prints the benchmark JSON list (docs/formats.md) (unit "poses"). Usage:

    .venv/bin/python scripts/bench_likelihood.py [--batch 64 1024] [--views 1] [--repeat 3] [--grad]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import psutil

__all__ = ["main"]


def _time(fn, *args, repeat: int):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, nargs="+", default=[64, 1024])
    p.add_argument("--views", type=int, default=1)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=90)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--grad", action="store_true",
                   help="also time value_and_grad (slow on CPU: minutes of compilation)")
    a = p.parse_args(argv)

    from physcap_jax.body.models import get_body_model
    from physcap_jax.io.camera import Camera
    from physcap_jax.vision import likelihood as L
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer, random_poses

    body = get_body_model("vondrak18")
    ras = Rasterizer(body)
    cams = stack_cameras([Camera.look_at((4.0 * np.cos(2.1 * v), 4.0 * np.sin(2.1 * v), 1.2),
                                         (0.0, 0.0, 1.0), a.width, a.height)
                          for v in range(a.views)])
    obs_q = jnp.asarray(random_poses(body, 1, seed=99), jnp.float32)
    obs = ras.masks_from_q(obs_q, cams, hard=True)[0]  # (V, H, W)
    sharp = jnp.float32(2.0)

    raster = jax.jit(lambda q: ras.masks_from_q(q, cams, sharp))
    energy = jax.jit(lambda q: L.frame_energy(ras.masks_from_q(q, cams, sharp), obs))
    grad = jax.jit(jax.value_and_grad(
        lambda q: jnp.sum(L.frame_energy(ras.masks_from_q(q, cams, sharp), obs))))

    rows = []
    for n in a.batch:
        q = jnp.asarray(random_poses(body, n, seed=n), jnp.float32)
        cases = [("raster", raster), ("raster+likelihood", energy)]
        if a.grad:
            cases.append(("raster+likelihood grad", grad))
        for name, fn in cases:
            c, t = _time(fn, q, repeat=a.repeat)
            rows.append({"name": f"{name} vondrak18 {a.views}x{a.width}x{a.height}",
                         "batch": n, "per_s": n / t, "unit": "poses", "compile_s": c,
                         "peak_rss_mb": psutil.Process().memory_info().rss / 2**20,
                         "reference": None, "reference_per_s": None, "ratio": None})
            print(f"{rows[-1]['name']:<48} batch {n:5d}: {n / t:9.0f} poses/s "
                  f"({1e3 * t:.1f} ms, compile {c:.1f} s)", file=sys.stderr)
    print(json.dumps(rows, indent=1))
    print(f"device: {jax.devices()[0].device_kind}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
