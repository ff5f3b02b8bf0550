"""`physcap bench capture`: the throughput of controller capture (thesis 5.5.1).

The benchmark runs `physcap capture --mocap` (`app.capture.capture_mocap`, refinement
off) on the first `frames` frames of a clip with stages of `stage_frames` frames, at
least two stages. The first stage pays the compilation of the objective's program; the
later stages reuse it (the chain's structure and the batch size never change during the
incremental phase), so the steady rates come from the later stages:

- generations/s: CMA-ES generations of all a stage's jobs together per second;
- candidate-steps/s: candidates x simulator steps (window + stability frames) per
  second, counting only real candidates (the batch is padded to one size for all
  stages; `world_steps_per_s` counts the padding too);
- the split of the whole run between simulation (the objective's compiled calls) and
  CMA-ES (pycma's ask/tell and the host-side parameter decoding), and the total time.

There is no peer: the thesis reports about 3 hours on 8 cores for its captures (5.6), a
figure for its whole pipeline, not a rate; `capture_s_per_frame` lets the two be
compared roughly.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

__all__ = ["DEFAULT_CLIP", "bench_capture"]

DEFAULT_CLIP = "mocap/cmu/02_01.bvh"


def bench_capture(clip: str | None = None, frames: int = 81, stage_frames: int = 40,
                  population: int | None = None, generations: int = 5, seeds: int = 3,
                  progress=None) -> list[dict]:
    """Measures one capture; returns one benchmark row (docs/formats.md)."""
    from physcap_jax.app.capture import capture_mocap
    from physcap_jax.bench.machine import machine_fields
    from physcap_jax.bench.sim import peak_rss_mb
    from physcap_jax.inference.capture import CaptureSettings

    if frames < 2 * stage_frames + 1:
        raise ValueError(f"--frames: at least two stages are needed, 2 x {stage_frames} + 1 "
                         f"= {2 * stage_frames + 1} frames, got {frames}")
    from physcap_jax.io.shared import shared_dir

    path = Path(clip) if clip else shared_dir() / "data" / DEFAULT_CLIP
    if not path.is_file():
        raise FileNotFoundError(f"{path}: clip not found (--clip; or set PHYSCAP_SHARED to "
                                "the shared folder that holds data/mocap/)")
    s = CaptureSettings(stage_frames=stage_frames, seeds=seeds, population=population,
                        generations=generations, refine=False)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        r = capture_mocap(path, d, frames=f"0:{frames}", settings=s, preview=False,
                          progress=progress is not None)
    wall = time.perf_counter() - t0
    later = r["stages"][1:]
    steps = r["sim_steps_per_frame"]
    tail = int(round(s.tail_s * r["fps"]))
    secs = sum(h["seconds"] for h in later)
    cand = sum(h["candidates"] * generations * (h["frames"] + tail) * steps for h in later)
    worlds = sum(h["batch"] * generations * (h["frames"] + tail) * steps for h in later)
    t = r["timings"]
    first = r["stages"][0]["seconds"]
    steady_first = first - (r["stages"][0]["candidates"] * generations
                            * (r["stages"][0]["frames"] + tail) * steps) / (cand / secs)
    return [{
        "name": "capture/mocap", "batch": int(later[0]["batch"]),
        "per_s": cand / secs, "unit": "candidate-steps",
        "generations_per_s": len(later) * generations / secs,
        "world_steps_per_s": worlds / secs,
        "compile_s": max(steady_first, 0.0),
        "frames": frames - 1, "stage_frames": stage_frames, "stages": len(r["stages"]),
        "population": population, "seeds": seeds, "generations": generations,
        "simulation_share": t["simulation_s"] / wall, "cma_share": t["cma_s"] / wall,
        "prepare_s": t["prepare_s"], "total_s": wall,
        "capture_s_per_frame": wall / (frames - 1),
        "mean_joint_error_mm": r["errors"]["mean_joint_error_mm"],
        "peak_rss_mb": peak_rss_mb(), "reference": None, "reference_per_s": None,
        "ratio": None, **machine_fields()}]
