"""Tracking a person through silhouettes (thesis ch. 4): the physics-based particle
filter and its kinematic baselines behind one interface.

:func:`build_tracker` sets up, once, everything a run needs: the body model scaled to the
subject and the initial pose (inverse kinematics of the capture's init.json markers,
`mocap.retarget.retarget_points`), the simulator world at dt = 1 / (fps steps) with
`steps` = round(120 / fps) simulator steps per frame, the early-rejection tables, the
soft rasterizer and the observations, the priors and the compiled per-frame functions.
:meth:`Tracker.run` filters the frames (one compiled motion-model call and one compiled
likelihood call per frame for all particles) and :func:`estimates` turns the result into
the reported trajectories:

- ``physics`` + ``plausible`` noise: the MAP history (4.2.4.1), a raw simulation;
- ``physics`` + ``hybrid`` noise, and the PF / APF baselines: the expected pose per frame
  (4.2.4.2; the thesis reports the expected pose for every method it compares).

Both the MAP and the expected trajectories are always computed and returned.

Two compiled functions per frame: the motion model (with the simulator's XLA options,
`sim.compile.jit`) and the likelihood (plain `jax.jit`: those options slow the
rasterizer down, docs/design.md), which also gives the time split of the benchmark.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import pickle
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.inference.checks import validity_check
from physcap_jax.inference.kinematic import (
    KinematicModel,
    KinematicParticles,
    apf_frame,
    initial_kinematic_particles,
    kinematic_propagate,
    kinematic_record,
    pose_delta,
)
from physcap_jax.inference.likelihood import (
    Observations,
    dynamic_pose_log_likelihood,
    predict_pose,
)
from physcap_jax.inference.pf import (
    FilterResult,
    lineage,
    map_index,
    run_filter,
    take,
)
from physcap_jax.inference.physics import (
    PhysicsModel,
    exemplar_velocities,
    initial_physics_particles,
    physics_propagate,
    physics_record,
)
from physcap_jax.inference.priors import PriorData, default_noise
from physcap_jax.inference.resampling import normalized_weights, resample
from physcap_jax.inference.settings import METHODS, NOISE_MODELS, TrackSettings

__all__ = ["METHODS", "NOISE_MODELS", "TrackSettings", "Tracker", "build_tracker",
           "estimates", "lift_out_of_ground", "mpjpe", "pose_arrays", "subject_from_init"]

SIM_RATE = 120.0


def subject_from_init(init_joints, fps: float, body_name: str = "vondrak18"):
    """Body model scaled to the 15 initial markers and the initial pose q0 (inverse
    kinematics, `mocap.retarget.retarget_points`): (BodyModel, q0 (ndof,), mean marker
    fit error (m), per-part scale (B, 3) relative to the height-scaled model)."""
    from physcap_jax.mocap.retarget import retarget_points

    res = retarget_points(body_name, {}, np.asarray(init_joints, float)[None], fps)
    return (res.body, np.asarray(res.q[0]), float(res.marker_error.mean()),
            np.asarray(res.body_scale))


def pose_arrays(body, q) -> dict:
    """motion.npz arrays of poses q (T, ndof): joints, body_pos, body_quat, com."""
    from physcap_jax.math.rotations import mat_to_quat_np

    kin = Kinematics(body)
    pos, mats = kin.forward_np(np.asarray(q, float))
    joints = pos[:, kin.markers_part] + np.einsum("tkij,kj->tki", mats[:, kin.markers_part],
                                                  kin.markers_local)
    masses = np.array([p.mass for p in body.parts])
    com = np.einsum("tbi,b->ti", pos, masses) / masses.sum()
    return {"joints": joints, "body_pos": pos, "body_quat": mat_to_quat_np(mats), "com": com}


def mpjpe(joints, truth) -> tuple[float, float]:
    """Mean per-joint position error (mm), absolute and pelvis-relative (marker 0)."""
    joints, truth = np.asarray(joints, float), np.asarray(truth, float)
    a = np.linalg.norm(joints - truth, axis=-1).mean()
    r = np.linalg.norm((joints - joints[:, :1]) - (truth - truth[:, :1]), axis=-1).mean()
    return 1000.0 * float(a), 1000.0 * float(r)


@dataclass(eq=False)
class Tracker:
    """A set-up tracking run (see :func:`build_tracker`); `run` filters the frames."""

    settings: TrackSettings
    body: object
    q0: np.ndarray
    fps: float
    steps: int
    obs: Observations
    motion: object  # PhysicsModel or KinematicModel
    init: object  # callable(key) -> particles
    propagate: object  # jitted (key, particles, logw, t) -> (particles, ancestors)
    loglik: object  # jitted (particles, t) -> (P,)
    record: object
    timings: dict = field(default_factory=dict)
    compiled: tuple = ()  # (propagate, loglik, init, record), shared by equal configurations
    devices: int = 1  # devices the particles are split over

    def update(self, key, particles, logw, t):
        """One frame: motion model (with resampling), then the likelihood."""
        t0 = time.perf_counter()
        parts, anc = self.propagate(key, particles, logw, t)
        jax.block_until_ready(parts)
        t1 = time.perf_counter()
        ll = self.loglik(parts, t)
        ll.block_until_ready()
        t2 = time.perf_counter()
        self.timings.setdefault("motion_s", []).append(t1 - t0)
        self.timings.setdefault("likelihood_s", []).append(t2 - t1)
        return parts, ll, anc

    def run(self, progress=None) -> FilterResult:
        """Filters all frames of the observations (deterministic for the seed)."""
        key = jax.random.PRNGKey(self.settings.seed)
        k_init, k_run = jax.random.split(key)
        parts = self.init(k_init)
        self.timings.clear()
        return run_filter(self.update, k_run, parts, self.obs.n_frames, self.record,
                          first_loglik=self.loglik, progress=progress)


def lift_out_of_ground(check, q0, clearance: float = 0.0):
    """q0 raised so that no collision candidate of the body is below the ground (an
    initial pose fitted to markers may put a toe a few centimetres into it)."""
    q0 = np.asarray(q0, float).copy()
    pos, mats = check.kin.forward_mats(jnp.asarray(q0, jnp.float32))
    low = float(_lowest(check.model, pos, mats))
    if low < clearance:
        q0[2] += clearance - low
    return q0


@jax.jit
def _lowest(model, pos, mats):
    """The smallest signed distance of the body's collision candidates to the world."""
    from physcap_jax.sim.collision import collide_bodies

    return jnp.min(collide_bodies(model, pos, mats).dist)


def _devices(P: int, devices):
    """The local devices the particles are split over ([] for one)."""
    if devices is None:
        return []
    devs = list(jax.local_devices()) if devices == "auto" else list(devices)
    if len(devs) < 2 or P % len(devs):
        return []
    return devs


def _shard(fn, devs, keyed: bool):
    """`fn(key, parts, t, data)` or `fn(parts, t, obs)` split over devices along the
    particle axis (shard_map; the last argument replicated); the key is folded with the
    shard index so that shards draw different numbers."""
    if not devs:
        return fn
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as Ps

    mesh = Mesh(np.asarray(devs), ("p",))
    if keyed:
        def local(key, parts, t, data):
            return fn(jax.random.fold_in(key, jax.lax.axis_index("p")), parts, t, data)

        specs = (Ps(), Ps("p"), Ps(), Ps())
    else:
        local = fn
        specs = (Ps("p"), Ps(), Ps())
    return jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=Ps("p"),
                         check_vma=False)


def _loglik_fn(rast, s: TrackSettings, fps: float, kinematic: bool):
    def ll(parts, t, obs: Observations):
        if kinematic:
            q_next = parts.q + pose_delta(parts.q, parts.qprev)
        else:
            q_next = jax.vmap(lambda a, b: predict_pose(a, b, 1.0 / fps))(parts.q, parts.qdot)
        out = dynamic_pose_log_likelihood(rast, obs, parts.q, q_next, t,
                                          scale=s.likelihood_scale,
                                          weight_next=s.weight_next, chunk=s.chunk)
        return jnp.where(parts.valid, out, -jnp.inf)

    return ll


def build_tracker(settings: TrackSettings, masks, cameras, fps: float, q0, body,
                  prior: PriorData | None = None, devices=None) -> Tracker:
    """Sets up a run.

    Args:
        settings: the run's settings.
        masks: (T, V, H, W) float observed silhouettes in [0, 1] (T >= 1).
        cameras: the V `io.camera.Camera` views at the masks' size.
        fps: frame rate of the masks.
        q0: (ndof,) initial pose; body: the scaled body model (`subject_from_init`).
        prior: training data (required for the physics method and the mocap prior).
        devices: None (one device, the default), "auto" (split the particles over every
            local device when P divides evenly, with shard_map) or a list of devices. Each
            device draws its own random numbers (the key folded with the shard index), so
            a split run differs from a one-device run of the same seed.

    Returns:
        The :class:`Tracker` (functions compile on first use, once per static
        configuration in a process: a later tracker with other masks, cameras, noise or
        training data of the same shapes, body, settings and frame rate reuses them).
    """
    from physcap_jax.control.tracking import default_tracking_params, tracking_layout
    from physcap_jax.mocap.exemplars import build_database
    from physcap_jax.sim.model import SolverOptions, build_model
    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    s = settings
    s.check()
    if s.uses_database and prior is None:
        raise ValueError(f"--prior-data: the {s.method} method"
                         + (" with the mocap prior" if s.method != "physics" else "")
                         + " needs training clips (motion.npz of the same body, or .bvh/.amc)")
    steps = max(1, int(round(SIM_RATE / fps)))
    dt = 1.0 / (fps * steps)
    masks = jnp.asarray(masks, jnp.float32)
    obs = Observations(masks, stack_cameras(list(cameras)))
    ndof = Kinematics(body).ndof
    if prior is not None:
        sigma, qdot_std = prior.sigma, prior.qdot_std
    else:
        sigma, qdot_std = default_noise(ndof, fps)
    sigma = jnp.asarray(s.noise_scale * np.asarray(sigma), jnp.float32)
    db = build_database(prior.clips, w=s.knn_w, seed=s.seed) if prior is not None else None
    q0j = jnp.asarray(q0, jnp.float32)
    rast = Rasterizer(body)
    model, _ = build_model(body, None, dt=dt, options=SolverOptions(root_motor=s.root_magic))
    check = validity_check(model, body)
    q0 = lift_out_of_ground(check, q0)
    q0j = jnp.asarray(q0, jnp.float32)
    P = s.particles
    devs = _devices(P, devices)
    # The compiled per-frame functions depend only on the static configuration (settings
    # but the seed, the scaled body, the frame rate, the devices, whether there is a
    # database): everything else (observations, noise, database) is an argument, so a
    # second tracker of the same configuration reuses the programs (`_COMPILED`).
    key = (dataclasses.replace(s, seed=0), _body_key(body), float(fps),
           tuple(str(d) for d in devs), db is None)
    if s.method == "physics":
        # several devices: pass 1 without LAPACK's batched LU (TrackingLayout.solve)
        layout = dataclasses.replace(tracking_layout(body),
                                     solve="woodbury" if devs else "lu")
        pm = PhysicsModel(model, layout, check, db,
                          default_tracking_params(root_magic=s.root_magic,
                                                  stance_balance=s.stance_balance),
                          sigma, steps,
                          float(fps), hybrid=s.noise == "hybrid", rho=s.rho,
                          velocity_noise=s.velocity_noise, p_active=s.p_active,
                          p_active_impact=s.p_active_impact, impact_speed=s.impact_speed,
                          k=s.k, knn_mode=s.knn_mode)
        if key not in _COMPILED:
            _COMPILED[key] = _physics_functions(pm, rast, s, fps, devs)
    else:
        pm = KinematicModel(s.prior, sigma, check, float(fps), db, s.k, s.knn_mode)
        if key not in _COMPILED:
            _COMPILED[key] = _kinematic_functions(pm, rast, s, fps, devs)
    prop_c, ll_c, init_c, record = _COMPILED[key]
    data = (pm.db, pm.sigma)
    qdot_std = jnp.asarray(qdot_std, jnp.float32)

    def init(key):
        return init_c(key, q0j, qdot_std, data)

    def propagate(key, parts, logw, t):
        return prop_c(key, parts, logw, t, data, obs)

    def loglik(parts, t):
        return ll_c(parts, t, obs)

    return Tracker(s, body, np.asarray(q0), float(fps), steps, obs, pm, init, propagate,
                   loglik, record, compiled=(prop_c, ll_c, init_c, record),
                   devices=max(1, len(devs)))


_COMPILED: dict = {}  # static configuration -> (propagate, loglik, init, record) programs


def _body_key(body) -> str:
    """A digest of the body model (its parts, geometry, markers and scale)."""
    return hashlib.sha1(pickle.dumps(body)).hexdigest()


def _with_data(model, data):
    """The motion model with its database and noise from the traced `data`."""
    db, sigma = data
    return dataclasses.replace(model, db=db, sigma=sigma)


def _resample_then(propagate, model, devs, resampling: str):
    """`prop(key, parts, logw, t, data, obs)`: resample, then `propagate(model with the
    data, key, parts, t)` (split over `devs`)."""
    def move(key, parts, t, data):
        return propagate(_with_data(model, data), key, parts, t)

    move = _shard(move, devs, keyed=True)

    def prop(key, parts, logw, t, data, obs):
        del obs
        k_res, k_prop = jax.random.split(key)
        anc = resample(k_res, logw, resampling)
        return move(k_prop, take(parts, anc), t, data), anc

    return prop


def _physics_functions(pm: PhysicsModel, rast, s: TrackSettings, fps: float, devs):
    """(propagate, loglik, init, record) of the physics tracker; `pm`'s database and
    noise are replaced by the arguments at each call."""
    from physcap_jax.sim.compile import jit as sim_jit

    prop = _resample_then(physics_propagate, pm, devs, s.resampling)
    ll = _shard(_loglik_fn(rast, s, fps, kinematic=False), devs, keyed=False)

    def init(key, q0, qdot_std, data):
        return initial_physics_particles(_with_data(pm, data), key, q0, s.particles, qdot_std,
                                         spread=s.init_spread)

    return sim_jit(prop), jax.jit(ll), jax.jit(init), jax.jit(physics_record)


def _kinematic_functions(km: KinematicModel, rast, s: TrackSettings, fps: float, devs):
    """(propagate, loglik, init, record) of the PF / APF baselines (see
    `_physics_functions`)."""
    ll_fn = _shard(_loglik_fn(rast, s, fps, kinematic=True), devs, keyed=False)

    def init(key, q0, qdot_std, data):
        del qdot_std
        return _kin_init(_with_data(km, data), q0, s.particles, s.init_spread, fps)(key)

    init = jax.jit(init)
    record = jax.jit(functools.partial(kinematic_record, fps=float(fps)))
    if s.method == "pf":
        return (jax.jit(_resample_then(kinematic_propagate, km, devs, s.resampling)),
                jax.jit(ll_fn), init, record)

    # APF: the layers need the likelihood inside the frame update: one compiled function
    # for the annealing (prior, layers), then the last layer's likelihood
    def prop_apf(key, parts, logw, t, data, obs):
        p, _, anc = apf_frame(_with_data(km, data), key, parts, logw, t,
                              lambda pp, tt: ll_fn(pp, tt, obs), layers=s.layers,
                              shrink=s.shrink, survival=s.survival,
                              resampling=s.resampling)
        return p, anc

    return jax.jit(prop_apf), jax.jit(ll_fn), init, record


def _kin_init(km: KinematicModel, q0, P: int, spread: float, fps: float):
    """Initial kinematic particles; with training data their previous poses are set back
    by the velocities of the exemplars nearest to q0 (as the physics tracker's initial
    velocities, `inference.physics.exemplar_velocities`), else they start at rest."""
    def init(key):
        k1, k2 = jax.random.split(key)
        parts = initial_kinematic_particles(km, k1, q0, P, spread)
        if km.db is None:
            return parts
        qd = exemplar_velocities(km.db, k2, q0, P, fps)
        return KinematicParticles(parts.q, parts.q - qd / fps, parts.valid)

    return init


def _expected_q(q, loglik):
    """Weighted mean poses (T, ndof) of q (T, P, ndof), angles averaged as wrapped
    offsets from each frame's most likely particle."""
    w = np.asarray(jax.vmap(normalized_weights)(jnp.asarray(loglik)), np.float64)
    best = np.argmax(w, 1)
    ref = q[np.arange(q.shape[0]), best]
    d = q - ref[:, None]
    d[..., 3:] = np.arctan2(np.sin(d[..., 3:]), np.cos(d[..., 3:]))
    return ref + np.einsum("tp,tpd->td", w, d), w


def estimates(tracker: Tracker, result: FilterResult) -> dict:
    """The reported trajectories of a run: MAP and expected poses and their markers,
    per-frame ESS, log-likelihoods, active-policy fraction and contacts.

    Returns a dict with q, joints (the method's estimate: MAP for physics + plausible,
    else expected), q_map, q_expected, joints_map, joints_expected, ess, loglik (weighted
    mean log-likelihood per frame), loglik_map (along the MAP lineage), policy_active
    (weighted fraction of active particles; physics only, else zeros), contact (T, B),
    valid_fraction (T,), estimate ("map" | "expected").
    """
    from physcap_jax.mocap.retarget import contacts as geometric_contacts

    rec = result.records
    q = np.asarray(rec["q"], np.float64)
    T = q.shape[0]
    path = lineage(result.ancestors, map_index(result))
    q_map = q[np.arange(T), path]
    q_exp, w = _expected_q(q, result.loglik)
    ll = np.where(np.isfinite(result.loglik), result.loglik, np.nan)
    loglik = np.nansum(np.where(np.isfinite(ll), w * np.nan_to_num(ll), 0.0), 1)
    body = tracker.body
    use_map = tracker.settings.reports_map
    q_est = q_map if use_map else q_exp
    est = pose_arrays(body, q_est)
    out = {"q": q_est, "q_map": q_map, "q_expected": q_exp,
           "joints_map": pose_arrays(body, q_map)["joints"],
           "joints_expected": pose_arrays(body, q_exp)["joints"],
           "ess": np.asarray(result.ess), "loglik": loglik,
           "loglik_map": result.loglik[np.arange(T), path],
           "valid_fraction": np.asarray(rec["valid"]).mean(1),
           "estimate": "map" if use_map else "expected"}
    out.update(est)
    if "active" in rec:
        act = np.asarray(rec["active"], np.float64)
        out["policy_active"] = np.einsum("tp,tp->t", w, act)
        con = np.asarray(rec["contact"], np.float64)
        out["contact"] = (con[np.arange(T), path] > 0.5) if use_map else (
            np.einsum("tp,tpb->tb", w, con) > 0.5)
    else:
        out["policy_active"] = np.zeros(T)
        out["contact"] = geometric_contacts(body, est["body_pos"], est["body_quat"],
                                            tracker.fps)
    return out
