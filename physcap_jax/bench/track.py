"""`physcap bench track`: frames per second of the trackers (thesis ch. 4) at 160x90.

Workload (built in memory, no files): vondrak18 at 1.75 m walking in place (a smooth
synthetic joint-angle motion at 30 fps, 3 s), rendered as hard silhouettes by the soft
rasterizer in V cameras on a ring 4 m away (60 degree field of view, 160x90); the same
motion is the prior data (exemplar database, noise scale). Each configuration builds a
tracker (`inference.tracker.build_tracker`) with P particles and runs ``2 + frames``
frames:

- ``compile_s``: the first call of the motion model plus the first call of the likelihood
  (compilation and one frame);
- ``per_s``: frames per second over the last ``frames`` frames (one motion-model call and
  one likelihood call per frame, all particles as one batch);
- the split per frame (seconds): ``motion_s`` (resampling, desired poses, control and
  simulation for the physics tracker; the prior step, or the annealing layers, for the
  baselines) and ``render_likelihood_s`` (forward kinematics, rasterizer, eq. 4.15);
  for the physics tracker also ``control_s`` (the tracking control of Algorithm 2 alone,
  once per simulator step for all particles: a separately compiled function timed the
  same way), ``knn_s`` (the exemplar regression alone) and ``sim_s`` = motion_s -
  control_s - knn_s (the simulator steps and the rest);
- ``state_mb``: bytes of the particle set (what the filter carries from frame to frame;
  independent of the sequence length: histories are kept as ancestor indices on the host).

Rows follow docs/formats.md ("Benchmark output"): ``name`` = ``track/<method>/<V>v``,
``batch`` = particles, ``unit`` = "frames", no reference.
"""

from __future__ import annotations

import time

__all__ = ["DEFAULT_METHODS", "DEFAULT_PARTICLES", "DEFAULT_VIEWS", "bench_track",
           "synthetic_workload"]

DEFAULT_METHODS = ("physics", "pf", "apf")
DEFAULT_PARTICLES = (250, 1000)
DEFAULT_VIEWS = (1, 4)
WIDTH, HEIGHT, FPS = 160, 90, 30.0


def synthetic_workload(views: int, n_frames: int, seed: int = 0):
    """(body, q (T, ndof) motion, masks (T, V, H, W) float32, cameras, fps)."""
    import jax.numpy as jnp
    import numpy as np

    from physcap_jax.body.kinematics import Kinematics
    from physcap_jax.body.models import get_body_model
    from physcap_jax.io.camera import Camera
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    body = get_body_model("vondrak18")
    kin = Kinematics(body)
    T = max(int(3 * FPS), n_frames)
    t = np.arange(T) / FPS
    q = np.tile(np.asarray(kin.stand_pose(), float), (T, 1))
    names = [p.name for p in body.parts]
    sl = body.dof_slices()
    rng = np.random.default_rng(seed)
    for side, ph in (("l", 0.0), ("r", np.pi)):
        q[:, sl[names.index(f"{side}_thigh")].start] = 0.4 * np.sin(2 * np.pi * t + ph) - 0.1
        q[:, sl[names.index(f"{side}_shin")].start] = 0.5 + 0.4 * np.sin(2 * np.pi * t + ph)
        arm = sl[names.index(f"{side}_upper_arm")].start
        q[:, arm] = 0.3 * np.sin(2 * np.pi * t + ph + np.pi)
    q[:, 6:] += 0.01 * rng.standard_normal(q[:, 6:].shape)
    q[:, 2] += 0.02  # feet clear of the ground
    ang = np.linspace(0, 2 * np.pi, views, endpoint=False)
    cams = [Camera.look_at([4.0 * np.cos(a), 4.0 * np.sin(a), 1.3], [0, 0, 0.9], WIDTH, HEIGHT,
                           fov_x_deg=60.0) for a in ang]
    masks = np.asarray(Rasterizer(body).masks_from_q(jnp.asarray(q[:n_frames], jnp.float32),
                                                     stack_cameras(cams), hard=True))
    return body, q, (masks > 0.5).astype(np.float32), cams, FPS


def _time(fn, args, repeat: int = 3) -> float:
    import jax

    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeat):
        jax.block_until_ready(fn(*args))
    return (time.perf_counter() - t0) / repeat


def _state_mb(parts) -> float:
    import jax

    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(parts)) / 2 ** 20


def _physics_split(tr, P: int, motion_s: float) -> dict:
    """control_s, knn_s and sim_s of the physics tracker (module docstring)."""
    import jax
    import jax.numpy as jnp

    from physcap_jax.control.tracking import TrackingCommand, tracking_control
    from physcap_jax.mocap.exemplars import predict
    from physcap_jax.sim.compile import jit as sim_jit

    pm = tr.motion
    parts = tr.init(jax.random.PRNGKey(1))
    prm = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (P,)), pm.params)
    cmd = TrackingCommand(parts.q, parts.active, prm)
    ctl = sim_jit(jax.vmap(lambda st, c: tracking_control(pm.layout, pm.model, st, c)))
    control_s = _time(ctl, (parts.state, cmd)) * tr.steps
    knn = jax.jit(lambda a, b: predict(pm.db, a, b, pm.k))
    knn_s = _time(knn, (parts.q, parts.qdot))
    return {"control_s": control_s, "knn_s": knn_s,
            "sim_s": max(motion_s - control_s - knn_s, 0.0)}


def bench_track(methods=DEFAULT_METHODS, particles=DEFAULT_PARTICLES, views=DEFAULT_VIEWS,
                frames: int = 3, prior: str = "smooth", seed: int = 0, devices=None,
                progress=None) -> list[dict]:
    """Measures every (method, views, particles) configuration; benchmark rows."""
    import jax
    import numpy as np

    from physcap_jax.bench.machine import machine_fields
    from physcap_jax.bench.sim import peak_rss_mb
    from physcap_jax.inference.priors import PriorData
    from physcap_jax.inference.tracker import TrackSettings, build_tracker
    from physcap_jax.mocap.retarget import pose_velocity

    rows = []
    n = frames + 2
    for V in views:
        body, q, masks, cams, fps = synthetic_workload(V, n, seed)
        qd = pose_velocity(q, fps)
        d = np.diff(q, axis=0)
        prior_data = PriorData(((q, qd),), fps, np.maximum(d.std(0), 0.01), qd.std(0),
                               ("synthetic",))
        for method in methods:
            for P in particles:
                s = TrackSettings(method=method, prior=prior, particles=int(P), seed=seed)
                tr = build_tracker(s, masks[:n], cams, fps, q[0], body, prior_data,
                                   devices=devices)
                res = tr.run()
                del res
                mo = np.asarray(tr.timings["motion_s"])
                li = np.asarray(tr.timings["likelihood_s"])
                # frame 0: likelihood compile; frame 1: motion-model compile
                compile_s = float(mo[0] + li[0])
                steady_m, steady_l = float(mo[1:].mean()), float(li[1:].mean())
                if len(mo) > 2:
                    steady_m, steady_l = float(mo[2:].mean()), float(li[1:].mean())
                    compile_s = float(mo[0] + li[0] + max(mo[1] - steady_m, 0.0))
                row = {"name": f"track/{method}/{V}v", "batch": int(P),
                       "per_s": 1.0 / (steady_m + steady_l), "unit": "frames",
                       "compile_s": compile_s, "peak_rss_mb": peak_rss_mb(),
                       "reference": None, "reference_per_s": None, "ratio": None,
                       "motion_s": steady_m, "render_likelihood_s": steady_l,
                       "views": int(V), "width": WIDTH, "height": HEIGHT,
                       "sim_steps_per_frame": tr.steps,
                       "devices": tr.devices,
                       "state_mb": _state_mb(tr.init(jax.random.PRNGKey(0))),
                       **machine_fields()}
                if method == "physics":
                    row.update(_physics_split(tr, int(P), steady_m))
                rows.append(row)
                if progress:
                    print(f"bench track: {row['name']} {P} particles: {row['per_s']:.2f} "
                          f"frames/s (+{compile_s:.0f} s compile)", file=progress, flush=True)
    return rows
