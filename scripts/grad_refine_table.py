"""E before and after gradient refinement (`physcap_jax.inference.grad_refine`; beyond the
thesis) of a controller captured from motion capture.

Given a capture output directory (`physcap capture --mocap CLIP --out DIR`: its
controller.json and capture.json), the capture's `Problem` is rebuilt: the world from
controller.json, the reference part markers by retargeting the clip named in
capture.json (its frames A:B; `--clip` when it has moved), the settings from
capture.json. `grad_refine` then runs on the controller (every state of its chain) over
the whole window and the table gives the objective's terms before and after, whether
the result was accepted and the seconds (the first gradient's trace and compile
separately).

    .venv/bin/python scripts/grad_refine_table.py DIR [--steps 30] [--lr 0.1] [--window 10]
        [--batch 8] [--exact] [--smooth 0] [--robust] [--prior SPACE.npz]
        [--out refined.json] [--json]

Without a capture at hand, `--run-capture CLIP` first runs a tiny capture into DIR
(`--frames 0:41`, 1 seed, population 8, 4 generations, `--stage-frames`) and then
refines its result:

    .venv/bin/python scripts/grad_refine_table.py /tmp/cap --run-capture \\
        ../shared/data/mocap/cmu/02_01.bvh

A PCA controller (captured with `--prior`) needs the same `--prior` here for the
prior's target box and scale (else no box and unit scale).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

__all__ = ["load_problem", "main"]


def load_problem(cap_dir, clip=None, prior=None):
    """(Problem, Candidate, n_frames, report) of a mocap capture's output directory."""
    import numpy as np

    from physcap_jax.app.capture import load_prior
    from physcap_jax.app.controller import controller_from_file, controller_world
    from physcap_jax.inference.capture import (
        Candidate,
        CaptureSettings,
        Problem,
        host_params,
    )
    from physcap_jax.inference.capture_objective import part_markers_np
    from physcap_jax.io.controller import load_controller
    from physcap_jax.mocap.load import load_clip
    from physcap_jax.mocap.retarget import retarget_clip

    d = Path(cap_dir)
    rep = json.loads((d / "capture.json").read_text())
    if rep.get("kind") != "mocap":
        raise ValueError(f"{d}: a capture from motion capture is needed (kind "
                         f"{rep.get('kind')!r})")
    cf = load_controller(d / "controller.json")
    model, info = controller_world(cf)
    structure, params = controller_from_file(cf, info)
    a, b = rep["frames"]
    src = clip or rep["input"]
    res = retarget_clip(load_clip(src).frames(a, b))
    nchar = structure.layout.nchar
    ref = part_markers_np(res.body_pos[1:], res.body_quat[1:], nchar)
    fields = {f.name for f in dataclasses.fields(CaptureSettings)}
    s = CaptureSettings(**{k: (tuple(v) if isinstance(v, list) else v)
                           for k, v in rep["settings"].items() if k in fields})
    if structure.encoding == "pca":
        space = load_prior(prior) if prior else None
        box = None if space is None else (np.asarray(space.lo, float),
                                          np.asarray(space.hi, float))
        tscale = ((1.0,) * structure.ntarget if space is None
                  else tuple(float(x) for x in np.asarray(space.sigma)))
    else:
        box, tscale = None, (0.1,) * structure.ntarget
    problem = Problem(model, info, ref, int(rep["sim_steps_per_frame"]), float(rep["fps"]),
                      s, target_box=box, target_scale=tscale)
    obj = rep.get("objective") or {}
    cand = Candidate(structure, host_params(params), float(obj.get("energy", np.inf)), obj,
                     structure.nstates)
    return problem, cand, int(b - a - 1), rep


def _save(path, cf, structure, params: dict) -> None:
    import jax

    from physcap_jax.app.controller import WorldSpec, controller_file
    from physcap_jax.inference.capture import stack_params
    from physcap_jax.io.controller import save_controller

    p = jax.tree_util.tree_map(lambda a: a[0], stack_params([params]))
    world = WorldSpec(body=cf.body, height=cf.height, mass=cf.mass, dt=cf.dt,
                      environment=cf.environment, objects=cf.objects, pushes=cf.pushes,
                      attachments=cf.attachments)
    out = controller_file(structure, p, world, names=[s.name for s in cf.states],
                          initial_state=cf.initial_state, source=str(path),
                          body_scale=cf.body_scale or None,
                          marker_offsets=cf.marker_offsets or None)
    save_controller(path, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture", help="capture output directory (controller.json, capture.json)")
    ap.add_argument("--clip", help="the mocap clip, when not where capture.json says")
    ap.add_argument("--prior", help="the pose space of a PCA controller (.npz or clips)")
    ap.add_argument("--run-capture", metavar="CLIP",
                    help="first capture CLIP into the directory with tiny settings")
    ap.add_argument("--frames", default="0:41", help="--run-capture: frames A:B (0:41)")
    ap.add_argument("--stage-frames", type=int, default=20,
                    help="--run-capture: frames per stage (20: two states)")
    ap.add_argument("--steps", type=int, default=30, help="Adam iterations (30)")
    ap.add_argument("--lr", type=float, default=0.1, help="Adam step, scaled units (0.1)")
    ap.add_argument("--window", type=int, default=10,
                    help="frames of truncated back-propagation (10; 0: the whole window)")
    ap.add_argument("--states", default="chain", help="chain, last2 or indices 0,1,...")
    ap.add_argument("--batch", type=int, default=8, help="batch of the true-E evaluations")
    ap.add_argument("--smooth", type=int, default=0, help="perturbed copies per gradient (0)")
    ap.add_argument("--exact", action="store_true",
                    help="differentiate through the solver's warm starts (exact=True)")
    ap.add_argument("--robust", action="store_true",
                    help="also require the capture's perturbation check to prefer it")
    ap.add_argument("--out", help="write the refined controller file here (when accepted)")
    ap.add_argument("--no-cache", action="store_true", help="no persistent compile cache")
    ap.add_argument("--json", action="store_true", help="print the log as JSON")
    a = ap.parse_args(argv)

    from physcap_jax.sim.compile import enable_cache

    if not a.no_cache:
        enable_cache()
    t_cap = None
    if a.run_capture:
        from physcap_jax.app.capture import capture_mocap
        from physcap_jax.inference.capture import CaptureSettings

        t0 = time.perf_counter()
        capture_mocap(a.run_capture, a.capture, frames=a.frames,
                      settings=CaptureSettings(seeds=1, population=8, generations=4,
                                               stage_frames=a.stage_frames),
                      progress=True, preview=False)
        t_cap = time.perf_counter() - t0
    from physcap_jax.inference.grad_refine import grad_refine

    t0 = time.perf_counter()
    problem, cand, n_frames, rep = load_problem(a.capture, a.clip, a.prior)
    t_load = time.perf_counter() - t0
    states = a.states if a.states in ("chain", "last2") else tuple(
        int(x) for x in a.states.split(","))
    res, log = grad_refine(problem, cand, n_frames, steps=a.steps, lr=a.lr,
                           window=a.window or None, states=states, batch=a.batch,
                           smooth=a.smooth, exact=a.exact,
                           robust=a.robust)
    if a.out and log["accepted"]:
        from physcap_jax.io.controller import load_controller

        _save(a.out, load_controller(Path(a.capture) / "controller.json"), res.structure,
              res.params)
    if a.json:
        print(json.dumps({**log, "capture_s": t_cap, "load_s": t_load,
                          "capture_energy": cand.energy, "frames": n_frames}, indent=1))
        return 0
    obj = rep.get("objective") or {}
    terms = ("like", "stability", "torque", "contact", "prior", "energy")
    print(f"{a.capture}: {rep['input']} frames {rep['frames'][0]}:{rep['frames'][1]} "
          f"({n_frames} observed + {problem.n_tail} stability), "
          f"{res.structure.nstates} states, states refined {log['states']}, "
          f"window {a.window or 'all'}, {a.steps} steps at lr {a.lr}")
    print(f"| | {' | '.join(terms)} |")
    print("|---" * (len(terms) + 1) + "|")
    print("| capture.json | " + " | ".join(f"{obj.get(t, float('nan')):.4g}" for t in terms)
          + " |")
    before = {t: log["terms_before"].get(t, float("nan")) for t in terms}
    after = {t: log["terms_after"].get(t, float("nan")) for t in terms}
    print("| before | " + " | ".join(f"{before[t]:.4g}" for t in terms) + " |")
    print("| after | " + " | ".join(f"{after[t]:.4g}" for t in terms) + " |")
    print(f"accepted: {log['accepted']}  E {log['energy_before']:.5g} -> "
          f"{log['energy_after']:.5g}  best iteration {log['best_iteration']}")
    print(f"seconds: grad_refine {log['seconds']:.1f} (first gradient, trace and compile: "
          f"{log['compile_s']:.1f}; per iteration "
          f"{(log['seconds'] - log['compile_s']) / max(1, a.steps):.2f} incl. the E "
          f"evaluations), problem {t_load:.1f}"
          + (f", capture {t_cap:.1f}" if t_cap is not None else ""))
    if log["robust"]:
        print("perturbation check (refined, input):",
              [round(r["perturbed_mean"], 5) for r in log["robust"]])
    print("evaluated [iteration, E]:", [[i, round(e, 5)] for i, e in log["evaluated"]])
    print("gradient norms: first %.3g, max %.3g, last %.3g; non-finite at %s" % (
        log["grad_norms"][0], max(log["grad_norms"]), log["grad_norms"][-1],
        log["nonfinite"] or "none") if log["grad_norms"] else "no iterations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
