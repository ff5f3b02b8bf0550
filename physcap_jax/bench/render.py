"""`physcap bench render`: soft silhouette throughput of vondrak18 at 160x90 (thesis 5.6).

Workload: random poses of vondrak18 (joint angles uniform within the limits, a uniformly
random root orientation, the pelvis at (0, 0, 1)) seen by one camera 3.6 m away (60 degree
horizontal field of view), rendered by :class:`physcap_jax.vision.raster.Rasterizer` from
body states (xpos, xquat), i.e. what a particle filter with the simulator's states needs,
to soft masks (batch, views, 90, 160) float32 at sharpness 2 px^-1.

Compilation is timed on its own (``lower().compile()``); the compiled call then runs once
untimed and is timed over repeated calls (at least ``min_time`` seconds), so
``per_s = batch * calls / seconds``. ``peak_rss_mb`` is the process peak so far.

Reference (``ratio = per_s / reference_per_s``, same run, same batch): the naive
full-image 3-D rasterizer ``raster.naive_ray_capsules``: every pixel's ray against every
part as a capsule (ray-to-segment distance), a sigmoid per part and pixel, union
1 - prod(1 - m). It is fused by XLA as well (per-component arrays), so it is a fair,
not a strawman, reference; it is also less exact (boxes as capsules).
"""

from __future__ import annotations

import time

__all__ = ["DEFAULT_BATCHES", "HEIGHT", "WIDTH", "bench_render"]

DEFAULT_BATCHES = (1, 64, 1024)
WIDTH, HEIGHT = 160, 90
SHARPNESS = 2.0
REFERENCE = "naive 3-D ray-vs-capsule soft rasterizer (same run)"


def _time_calls(fn, args, min_time: float) -> float:
    """Seconds per call of a compiled fn, after one untimed call."""
    fn(*args).block_until_ready()
    calls, t0 = 0, time.perf_counter()
    while True:
        out = fn(*args)
        calls += 1
        if time.perf_counter() - t0 >= min_time:
            out.block_until_ready()
            elapsed = time.perf_counter() - t0
            if elapsed >= min_time:
                return elapsed / calls


def bench_render(batches=DEFAULT_BATCHES, views: int = 1, seed: int = 0,
                 min_time: float = 1.0, reference: bool = True, progress=None) -> list[dict]:
    """Measures the rasterizer (and the naive reference) at each batch; benchmark rows
    (docs/formats.md, "Benchmark output")."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from physcap_jax.bench.machine import machine_fields
    from physcap_jax.bench.sim import peak_rss_mb
    from physcap_jax.body.models import get_body_model
    from physcap_jax.io.camera import Camera
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer, naive_ray_capsules, random_poses

    body = get_body_model("vondrak18")
    rz = Rasterizer(body)
    angles = np.linspace(0, 2 * np.pi, views, endpoint=False)
    cams = stack_cameras([Camera.look_at([3.6 * np.cos(a), 3.6 * np.sin(a), 1.3], [0, 0, 1.0],
                                         WIDTH, HEIGHT, fov_x_deg=60.0) for a in angles])
    sharp = jnp.float32(SHARPNESS)
    naive = naive_ray_capsules(body, WIDTH, HEIGHT) if reference else None
    fk = jax.jit(jax.vmap(rz.kin.forward))
    def log(msg):
        if progress:
            print(f"bench render: {msg}", file=progress, flush=True)

    rows = []
    for i, batch in enumerate(batches):
        step = f"batch {batch} ({i + 1}/{len(batches)})"
        q = jnp.asarray(random_poses(body, batch, seed=seed), jnp.float32)
        xpos, xquat = fk(q)
        log(f"{step}: compiling the rasterizer")
        t0 = time.perf_counter()
        compiled = rz._jit_masks.lower(xpos, xquat, cams, sharp, hard=False).compile()
        compile_s = time.perf_counter() - t0
        log(f"{step}: timing the rasterizer ({compile_s:.1f} s compiling; "
            f"{min_time:g} s of calls)")
        dt = _time_calls(compiled, (xpos, xquat, cams, sharp), min_time)
        ref_per_s = None
        if naive is not None:
            log(f"{step}: compiling the naive reference")
            t0 = time.perf_counter()
            ref_c = naive.lower(xpos, xquat, cams, sharp).compile()
            ref_compile = time.perf_counter() - t0
            log(f"{step}: timing the naive reference")
            ref_dt = _time_calls(ref_c, (xpos, xquat, cams, sharp), min_time)
            ref_per_s = batch / ref_dt
            rows.append({"name": f"naive ray-capsule vondrak18 {WIDTH}x{HEIGHT} {views} view",
                         "batch": batch, "per_s": ref_per_s, "unit": "poses",
                         "compile_s": ref_compile, "peak_rss_mb": peak_rss_mb(),
                         "reference": None, "reference_per_s": None, "ratio": None,
                         **machine_fields()})
        per_s = batch / dt
        rows.append({"name": f"raster vondrak18 {WIDTH}x{HEIGHT} {views} view", "batch": batch,
                     "per_s": per_s, "unit": "poses", "compile_s": compile_s,
                     "peak_rss_mb": peak_rss_mb(),
                     "reference": REFERENCE if ref_per_s else None,
                     "reference_per_s": ref_per_s,
                     "ratio": per_s / ref_per_s if ref_per_s else None,
                     **machine_fields()})
        ratio = f" ({per_s / ref_per_s:.2f}x reference)" if ref_per_s else ""
        log(f"{step}: {per_s:.0f} poses/s{ratio}")
    return rows



