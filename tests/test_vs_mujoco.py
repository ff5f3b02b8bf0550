"""Cross-check of the simulator against MuJoCo (a test-only reference engine).

The same scenes are built in both engines; the trajectories must agree within the
tolerances of ``TOL`` (their comments give the measured values and what broken engines
give). Two MuJoCo references:

* ``euler``: MuJoCo's ``Euler`` integrator with our dt (1/120 s). MuJoCo's Euler is
  semi-implicit like ours (velocities first, positions with the new velocities).
* ``fine`` (articulated scenes only): MuJoCo's RK4 with dt / 10, a converged solution of
  the same ODE (it conserves energy to 1e-9), sampled half a step later (see
  ``FINE_SUBSTEPS``). It is the better judge after a few tenths of a second: MuJoCo's Euler
  in generalised coordinates gains energy on the chains (5 % of m g L in 1 s on the triple
  pendulum), ours does not, and the chains are chaotic.

How the MuJoCo models are set up so that the comparison tests the dynamics and nothing else:

* Mass properties: every MuJoCo body gets an explicit ``<inertial>`` with the mass and the
  diagonal inertia read back from our ``model.body_mass`` / ``model.body_inertia`` (our
  capsule inertia is a cylinder approximation, see ``_object_geom``), at our centre of
  mass and with our body axes, so both engines integrate the same rigid bodies.
* No joint damping, armature or frictionloss; gravity (0, 0, -9.81).
* Articulated scenes have no contacts (``<flag contact="disable"/>``; our engine collides
  bodies only with the environment, never with each other).
* Contact scenes: ``condim=3`` with the same friction coefficient on both geoms (MuJoCo
  combines with max, we with min, so both equal gives mu in both), the elliptic cone,
  ``impratio=1``, ``solref="2*dt 1"`` (MuJoCo clamps the time constant to 2 dt anyway) and
  ``solimp="0.95 0.99 0.001"``. MuJoCo's contacts are soft: they sink a fraction of a mm,
  creep under a tangential load, and at this dt a cube that starts sliding is launched a
  few cm by the first step (the friction demand inflates the normal force; softer
  friction references prevent it but weaken sliding friction, and finer MuJoCo steps
  still hop). So the contact comparisons use what MuJoCo gets right (stopping distance,
  acceleration, sticking) plus the analytic values; the tolerances on x(t) allow for the
  hop.

States are compared step for step: index k holds the state after k + 1 steps. Everything
runs in float32 here (our default); ``scripts/compare_mujoco.py`` prints every comparison
as a table of max/RMS differences, in float32 and float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from physcap_jax.io.scene import Environment, FreeObject, Ground  # noqa: E402
from physcap_jax.sim.model import (  # noqa: E402
    JointSpec,
    SolverOptions,
    build_model,
    initial_state,
    passive_control,
)
from physcap_jax.sim.step import rollout  # noqa: E402

DT = 1.0 / 120.0
G = 9.81
Y_AXIS = (0.0, 1.0, 0.0)

# --------------------------------------------------------------------------- scenarios


@dataclass(frozen=True)
class Scenario:
    """One scene for both engines.

    objects/joints/environment describe it for our engine; ``mj_bodies(mass, inertia)``
    returns the MuJoCo worldbody contents given our bodies' masses and inertias;
    ``mj_init(m, d)`` sets MuJoCo's initial qpos/qvel; ``contact`` switches MuJoCo's
    contact handling on.
    """

    name: str
    objects: tuple
    joints: tuple
    environment: Environment
    nsteps: int
    mj_bodies: object
    mj_init: object
    contact: bool = False
    ground: Ground | None = None
    extra: dict = field(default_factory=dict)


def _quat_y(phi: float) -> tuple[float, float, float, float]:
    """wxyz quaternion of a rotation by phi about world y."""
    return (math.cos(phi / 2), 0.0, math.sin(phi / 2), 0.0)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.17g}" for x in v)


def capsule_chain(name: str, n: int, joint: str, phi0: float, length: float, radius: float,
                  mass: float, pivot=(0.0, 0.0, 2.0), omega=(0.0, 0.0, 0.0),
                  nsteps: int = 120) -> Scenario:
    """A chain of n capsules hanging from a world pivot.

    All links start straight, rotated by phi0 about world y from the capsule's local z
    (phi0 = pi: hanging down, pi/2: horizontal along +x), and rotating rigidly about the
    pivot with world angular velocity omega. Link k's joint sits at the end of link k - 1
    (link 0: at the pivot); hinge axes are world y.
    """
    p0 = np.asarray(pivot, float)
    u = np.array([math.sin(phi0), 0.0, math.cos(phi0)])  # link direction (local z)
    w = np.asarray(omega, float)
    q0 = _quat_y(phi0)
    objects, joints = [], []
    for k in range(n):
        com = p0 + (k + 0.5) * length * u
        objects.append(FreeObject("capsule", (radius, length), mass, pos=tuple(com), quat=q0,
                                  vel=tuple(np.cross(w, com - p0)), angvel=tuple(w)))
        joints.append(JointSpec(joint, child=k, parent=k - 1, anchor=tuple(p0 + k * length * u),
                                axis=Y_AXIS))

    def mj_bodies(masses, inertias):
        xml, close = "", ""
        for k in range(n):
            pos = _fmt(p0) if k == 0 else f"0 0 {length!r}"
            quat = f' quat="{_fmt(q0)}"' if k == 0 else ""
            jnt = ('<joint type="hinge" axis="0 1 0"/>' if joint == "hinge"
                   else '<joint type="ball"/>')
            xml += (f'<body name="b{k}" pos="{pos}"{quat}>{jnt}'
                    f'<inertial pos="0 0 {0.5 * length!r}" mass="{float(masses[k])!r}" '
                    f'diaginertia="{_fmt(inertias[k])}"/>'
                    f'<geom type="capsule" fromto="0 0 0 0 0 {length!r}" size="{radius!r}"/>')
            close += "</body>"
        return xml + close

    def mj_init(m, d):
        if joint == "ball":
            # ball qvel: angular velocity relative to the parent, in the child's frame
            r0 = np.asarray(_quat_to_mat(np.asarray(q0)))
            d.qvel[0:3] = r0.T @ w
        elif np.any(w):
            d.qvel[0] = w[1]

    return Scenario(name, tuple(objects), tuple(joints), Environment(ground=None, boxes=()),
                    nsteps, mj_bodies, mj_init,
                    extra=dict(length=length, pivot=p0, n=n))


def box_on_plane(name: str, mu: float, tilt: float = 0.0, vel=(0.0, 0.0, 0.0),
                 size: float = 0.2, mass: float = 1.0, nsteps: int = 120) -> Scenario:
    """A cube resting on a ground plane tilted by `tilt` about world y (normal
    (sin tilt, 0, cos tilt); downhill is +x), with initial velocity `vel` (world)."""
    n = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    q0 = _quat_y(tilt)
    pos = 0.5 * size * n
    ground = Ground(normal=tuple(n), offset=0.0, friction=mu, restitution=0.0)
    obj = FreeObject("box", (size,) * 3, mass, pos=tuple(pos), quat=q0, vel=tuple(vel),
                     friction=mu, restitution=0.0)

    def mj_bodies(masses, inertias):
        return (f'<geom type="plane" size="0 0 1" zaxis="{_fmt(n)}" friction="{mu!r} 0 0"/>'
                f'<body name="b0" pos="{_fmt(pos)}" quat="{_fmt(q0)}"><freejoint/>'
                f'<inertial pos="0 0 0" mass="{float(masses[0])!r}" '
                f'diaginertia="{_fmt(inertias[0])}"/>'
                f'<geom type="box" size="{_fmt([0.5 * size] * 3)}" friction="{mu!r} 0 0"/>'
                f'</body>')

    def mj_init(m, d):
        d.qvel[0:3] = vel  # free joint: world linear velocity first

    return Scenario(name, (obj,), (), Environment(ground=ground, boxes=()), nsteps,
                    mj_bodies, mj_init, contact=True, ground=ground,
                    extra=dict(normal=n, downhill=np.array([math.cos(tilt), 0.0,
                                                            -math.sin(tilt)]),
                               size=size, mu=mu, tilt=tilt))


def scenarios() -> dict[str, Scenario]:
    """The compared scenes (horizons kept short for the test suite)."""
    return {
        # 1 m capsule (r 5 cm) hinged at its top cap centre, released 60 deg from hanging
        "pendulum": capsule_chain("pendulum", 1, "hinge", math.pi - math.radians(60.0),
                                  1.0, 0.05, 1.0, nsteps=360),
        # planar triple pendulum released from horizontal
        "hinge_chain": capsule_chain("hinge_chain", 3, "hinge", 0.5 * math.pi, 0.4, 0.04, 1.0,
                                     nsteps=120),
        # 3D chain of ball joints, horizontal, spinning about the vertical and its own axis
        "ball_chain": capsule_chain("ball_chain", 3, "ball", 0.5 * math.pi, 0.4, 0.04, 1.0,
                                    omega=(0.5, 0.0, 3.0), nsteps=120),
        "box_slide": box_on_plane("box_slide", 0.5, vel=(2.0, 0.0, 0.0)),
        "incline_stick": box_on_plane("incline_stick", 0.8, tilt=math.radians(30.0)),
        "incline_slide": box_on_plane("incline_slide", 0.3, tilt=math.radians(30.0)),
    }


# --------------------------------------------------------------------------- engines


def _quat_to_mat(q):
    """(..., 3, 3) rotation matrices of wxyz quaternions (numpy)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


@dataclass
class Traj:
    """A trajectory: (T, nb, ...) arrays of CoM position, wxyz orientation, world
    linear velocity of the CoM and world angular velocity, plus mass properties."""

    pos: np.ndarray
    quat: np.ndarray
    vel: np.ndarray
    angvel: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray

    @property
    def rot(self) -> np.ndarray:
        return _quat_to_mat(self.quat)

    def energy(self) -> np.ndarray:
        """(T,) kinetic plus potential energy (J)."""
        r = self.rot
        w_body = np.einsum("tbji,tbj->tbi", r, self.angvel)
        kin = 0.5 * np.sum(self.mass * np.sum(self.vel ** 2, -1), -1)
        rot = 0.5 * np.sum(np.sum(self.inertia * w_body ** 2, -1), -1)
        pot = np.sum(self.mass * G * self.pos[..., 2], -1)
        return kin + rot + pot


_ROLLOUT = jax.jit(rollout, static_argnums=3)
DEFAULT_OPTIONS = SolverOptions()


def build_ours(scn: Scenario, dtype=jnp.float32, options: SolverOptions = DEFAULT_OPTIONS):
    model, info = build_model(None, scn.environment, objects=scn.objects, joints=scn.joints,
                              dt=DT, options=options, dtype=dtype)
    return model, info


def run_ours(scn: Scenario, dtype=jnp.float32, options: SolverOptions = DEFAULT_OPTIONS,
             patch=None) -> Traj:
    """Our engine's trajectory of a scenario. `patch(model) -> model` (optional) alters
    the simulated model only (e.g. to check that a broken engine fails the tolerances);
    the returned mass properties, which the MuJoCo model copies, are the unpatched ones."""
    model, info = build_ours(scn, dtype, options)
    sim = model if patch is None else patch(model)
    state = initial_state(sim, info)
    _, (states, _) = _ROLLOUT(sim, state, passive_control(sim), scn.nsteps)
    f = lambda a: np.asarray(a, np.float64)
    return Traj(f(states.xpos), f(states.xquat), f(states.vel), f(states.angvel),
                f(model.body_mass), f(model.body_inertia))


def mujoco_xml(scn: Scenario, masses, inertias, cone: str = "elliptic",
               integrator: str = "Euler", substeps: int = 1) -> str:
    """The MJCF of a scenario; the time step is DT / substeps."""
    flag = "" if scn.contact else '<flag contact="disable"/>'
    return (f'<mujoco model="{scn.name}">'
            f'<option timestep="{DT / substeps!r}" gravity="0 0 {-G!r}" '
            f'integrator="{integrator}" cone="{cone}" impratio="1">{flag}</option>'
            f'<default><joint damping="0" armature="0" frictionloss="0"/>'
            f'<geom condim="3" solref="{2 * DT!r} 1" solimp="0.95 0.99 0.001"/></default>'
            f'<worldbody>{scn.mj_bodies(masses, inertias)}</worldbody></mujoco>')


def run_mujoco(scn: Scenario, masses, inertias, cone: str = "elliptic",
               integrator: str = "Euler", substeps: int = 1, lead: int = 0) -> Traj:
    """MuJoCo's trajectory of a scenario (float64) with our mass properties, sampled every
    DT (every `substeps` MuJoCo steps of DT / substeps), after `lead` extra first steps
    (lead = substeps / 2 samples the times (k + 1.5) DT)."""
    m = mujoco.MjModel.from_xml_string(
        mujoco_xml(scn, masses, inertias, cone, integrator, substeps))
    d = mujoco.MjData(m)
    scn.mj_init(m, d)
    for _ in range(lead):
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    nb = m.nbody - 1
    T = scn.nsteps
    pos, quat = np.zeros((T, nb, 3)), np.zeros((T, nb, 4))
    vel, angvel = np.zeros((T, nb, 3)), np.zeros((T, nb, 3))
    res = np.zeros(6)
    for t in range(T):
        for _ in range(substeps):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)  # mj_step leaves the kinematics of the previous state
        pos[t] = d.xipos[1:]
        quat[t] = d.xquat[1:]
        for b in range(nb):
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b + 1, res, 0)
            angvel[t, b], vel[t, b] = res[:3], res[3:]
    return Traj(pos, quat, vel, angvel, np.asarray(masses, float), np.asarray(inertias, float))


# --------------------------------------------------------------------------- measurements


def link_axis(tr: Traj) -> np.ndarray:
    """(T, nb, 3) world direction of each body's local z (a capsule's axis)."""
    return tr.rot[..., :, 2]


def swing_angles(tr: Traj) -> np.ndarray:
    """(T, nb) angle of each link from hanging straight down, about world y (rad), read
    from the body orientation and unwrapped over time."""
    u = link_axis(tr)
    return np.unwrap(np.arctan2(u[..., 0], -u[..., 2]), axis=0)


def tip(tr: Traj, length: float) -> np.ndarray:
    """(T, 3) free end of the last link of a chain."""
    return tr.pos[:, -1] + 0.5 * length * link_axis(tr)[:, -1]


def joint_gaps(tr: Traj, pivot, length: float) -> np.ndarray:
    """(T, nb) distance between the two bodies' copies of each joint centre (m)."""
    u = link_axis(tr)
    top = tr.pos - 0.5 * length * u
    bottom = tr.pos + 0.5 * length * u
    parent = np.concatenate([np.broadcast_to(np.asarray(pivot, float), top[:, :1].shape),
                             bottom[:, :-1]], 1)
    return np.linalg.norm(top - parent, axis=-1)


def angular_momentum(tr: Traj, about) -> np.ndarray:
    """(T, 3) total angular momentum about a fixed point."""
    r = tr.pos - np.asarray(about, float)
    orbital = np.cross(r, tr.vel) * tr.mass[:, None]
    w_body = np.einsum("tbji,tbj->tbi", tr.rot, tr.angvel)
    spin = np.einsum("tbij,tbj->tbi", tr.rot, tr.inertia * w_body)
    return np.sum(orbital + spin, 1)


def zero_crossings(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Times where x changes sign (linear interpolation)."""
    k = np.nonzero(np.sign(x[1:]) != np.sign(x[:-1]))[0]
    return t[k] - x[k] * (t[k + 1] - t[k]) / (x[k + 1] - x[k])


def pendulum_period(mass: float, inertia_cm: float, d: float, amplitude: float) -> float:
    """Exact period of a physical pendulum (complete elliptic integral)."""
    from scipy.special import ellipk

    w0 = math.sqrt(mass * G * d / (inertia_cm + mass * d * d))
    return 4.0 / w0 * float(ellipk(math.sin(0.5 * amplitude) ** 2))


def rot_angle(a: Traj, b: Traj) -> np.ndarray:
    """(T, nb) angle of the relative rotation between two trajectories' bodies (rad)."""
    tr = np.einsum("tbij,tbij->tb", a.rot, b.rot)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def times(n: int) -> np.ndarray:
    """Times of the n recorded states (state k is after k + 1 steps)."""
    return DT * np.arange(1, n + 1)


def rotation_from(tr: Traj, quat0) -> np.ndarray:
    """(T, nb) angle of each body's rotation away from the orientation quat0 (rad)."""
    r0 = _quat_to_mat(np.asarray(quat0, float))
    tr_ = np.einsum("ij,tbij->tb", r0, tr.rot)
    return np.arccos(np.clip(0.5 * (tr_ - 1.0), -1.0, 1.0))


def first_time(t: np.ndarray, cond: np.ndarray) -> float:
    """First time where cond holds (nan if never)."""
    return float(t[np.argmax(cond)]) if np.any(cond) else math.nan


def slide_metrics(scn: Scenario, tr: Traj) -> dict[str, float]:
    """Box scenes: displacement along the downhill direction x(t), its velocity, the height
    of the centre above the plane minus half the box, rotation and spin."""
    d, n = scn.extra["downhill"], scn.extra["normal"]
    t = times(scn.nsteps)
    x = (tr.pos[:, 0] - np.asarray(scn.objects[0].pos)) @ d
    v = tr.vel[:, 0] @ d
    h = tr.pos[:, 0] @ n - 0.5 * scn.extra["size"]
    return dict(
        distance=float(x[-1]),
        stop_time=first_time(t, np.abs(v) < 0.01),
        accel=float(2.0 * np.polyfit(t, x, 2)[0]),  # quadratic fit of x(t) over the run
        h_min=float(h.min()), h_max=float(h.max()),
        rot_max=float(rotation_from(tr, scn.objects[0].quat).max()),
        spin_max=float(np.abs(tr.angvel).max()),
        lateral=float(np.abs(tr.pos[:, 0, 1] - scn.objects[0].pos[1]).max()),
        x=x,
    )


# --------------------------------------------------------------------------- runs

# The converged reference of the articulated scenes: MuJoCo's RK4 with DT / FINE_SUBSTEPS.
# Semi-implicit Euler (ours and MuJoCo's Euler) follows the exact flow half a step ahead
# (its first step applies a full step of gravity to the position: x_1 = x_0 + dt v_0 +
# dt^2 a_0 instead of dt^2 a_0 / 2), so state k (time (k + 1) DT) is compared with the
# reference at (k + 1.5) DT; this is second-order accurate, unshifted it is first-order
# (a constant ~dt/2 phase lead: ~0.9 deg on the pendulum).
FINE_SUBSTEPS = 10
ARTICULATED = ("pendulum", "hinge_chain", "ball_chain")
CONTACT = ("box_slide", "incline_stick", "incline_slide")


class Runs:
    """Lazily computed, cached trajectories of every scenario: ours, MuJoCo's Euler at the
    same dt ("euler") and, for the articulated scenes, the converged reference ("fine").
    One compile per topology (the three box scenes share theirs)."""

    def __init__(self, dtype=jnp.float32, options: SolverOptions = DEFAULT_OPTIONS,
                 patch=None):
        self.dtype = dtype
        self.options = options
        self.patch = patch
        self.scn = scenarios()
        self._cache: dict = {}

    def __getitem__(self, name: str) -> dict:
        if name not in self._cache:
            scn = self.scn[name]
            ours = run_ours(scn, self.dtype, self.options, self.patch)
            out = dict(scn=scn, ours=ours, euler=run_mujoco(scn, ours.mass, ours.inertia))
            if not scn.contact:
                out["fine"] = run_mujoco(scn, ours.mass, ours.inertia, integrator="RK4",
                                         substeps=FINE_SUBSTEPS, lead=FINE_SUBSTEPS // 2)
            self._cache[name] = out
        return self._cache[name]


def window(scn: Scenario, tmax: float) -> np.ndarray:
    """Mask of the recorded states with time <= tmax."""
    return times(scn.nsteps) <= tmax + 1e-9


def _max_rms(x) -> tuple[float, float]:
    x = np.abs(np.asarray(x, float))
    return float(x.max()), float(np.sqrt(np.mean(x ** 2)))


def chain_errors(r: dict, ref: str, tmax: float) -> dict[str, tuple[float, float]]:
    """(max, RMS) over time <= tmax of the tip distance (m) and of the largest link
    orientation difference (deg), ours against a reference ("euler" or "fine")."""
    scn = r["scn"]
    k = window(scn, tmax)
    length = scn.extra["length"]
    dtip = np.linalg.norm(tip(r["ours"], length) - tip(r[ref], length), axis=-1)[k]
    drot = np.degrees(rot_angle(r["ours"], r[ref])).max(1)[k]
    return dict(tip=_max_rms(dtip), rot=_max_rms(drot))


def energy_drift(scn: Scenario, tr: Traj) -> float:
    """max |E(t) - E(0)| over the run, relative to the scene's energy scale: the total
    m g times the chain length."""
    e = tr.energy()
    scale = float(np.sum(tr.mass) * G * scn.extra["length"] * scn.extra["n"])
    return float(np.abs(e - e[0]).max() / scale)


def metrics(r: dict) -> dict[str, tuple[float, float | None]]:
    """Named comparisons of one scenario: (max or value, RMS over time or None).

    Error metrics are absolute errors; the entries named ``*_info`` and ``mujoco_*`` are
    reported by scripts/compare_mujoco.py but not asserted (they describe the reference).
    """
    scn, ours, eul = r["scn"], r["ours"], r["euler"]
    out: dict[str, tuple[float, float | None]] = {}
    if not scn.contact:
        length, pivot = scn.extra["length"], scn.extra["pivot"]
        out["energy_drift"] = (energy_drift(scn, ours), None)
        out["mujoco_euler_energy_drift"] = (energy_drift(scn, eul), None)
        out["joint_gap_m"] = (float(joint_gaps(ours, pivot, length).max()), None)
    if scn.name == "pendulum":
        th = swing_angles(ours)[:, 0]
        out["swing_vs_euler_deg"] = _max_rms(np.degrees(th - swing_angles(eul)[:, 0]))
        out["swing_vs_fine_deg"] = _max_rms(np.degrees(th - swing_angles(r["fine"])[:, 0]))
        out["tip_vs_fine_m"] = chain_errors(r, "fine", 3.0)["tip"]
        cross = zero_crossings(times(scn.nsteps), th)
        period = 2.0 * float(np.mean(np.diff(cross))) if len(cross) >= 3 else math.nan
        exact = pendulum_period(float(ours.mass[0]), float(ours.inertia[0, 0]),
                                0.5 * length, math.radians(60.0))
        out["period_rel_err"] = (abs(period / exact - 1.0), None)
        amp = max(abs(np.degrees(th.max()) - 60.0), abs(np.degrees(-th.min()) - 60.0))
        out["amplitude_err_deg"] = (float(amp), None)
        out["out_of_plane_m"] = (float(np.abs(ours.pos[..., 1]).max()), None)
    elif scn.name in ("hinge_chain", "ball_chain"):
        fine = chain_errors(r, "fine", 1.0)
        out["tip_vs_fine_1s_m"] = fine["tip"]
        out["rot_vs_fine_1s_deg"] = fine["rot"]
        for tmax in (0.3, 0.5):
            e = chain_errors(r, "euler", tmax)
            out[f"tip_vs_euler_{tmax}s_m"] = e["tip"]
            out[f"rot_vs_euler_{tmax}s_deg"] = e["rot"]
        e = chain_errors(r, "euler", 1.0)
        out["tip_vs_euler_1s_m_info"] = e["tip"]
        out["rot_vs_euler_1s_deg_info"] = e["rot"]
        # MuJoCo's own Euler error at this dt, for scale
        e = chain_errors(dict(r, ours=eul), "fine", 1.0)
        out["mujoco_euler_tip_vs_fine_1s_m"] = e["tip"]
        out["mujoco_euler_rot_vs_fine_1s_deg"] = e["rot"]
        if scn.name == "hinge_chain":
            out["out_of_plane_m"] = (float(np.abs(ours.pos[..., 1]).max()), None)
            out["out_of_plane_angvel"] = (float(np.abs(ours.angvel[..., [0, 2]]).max()), None)
        else:
            lz = angular_momentum(ours, pivot)[:, 2]
            lz_fine = angular_momentum(r["fine"], pivot)[:, 2]
            lz_eul = angular_momentum(eul, pivot)[:, 2]
            out["lz_drift_rel"] = (float(np.abs(lz - lz[0]).max() / abs(lz_fine[0])), None)
            out["mujoco_euler_lz_drift_rel"] = (
                float(np.abs(lz_eul - lz_eul[0]).max() / abs(lz_fine[0])), None)
    else:
        so, sm = slide_metrics(scn, ours), slide_metrics(scn, eul)
        out["x_vs_mujoco_m"] = _max_rms(so["x"] - sm["x"])
        out["rot_deg"] = (math.degrees(so["rot_max"]), None)
        out["height_m"] = (max(-so["h_min"], so["h_max"]), None)
        out["lateral_m"] = (so["lateral"], None)
        out["mujoco_rot_deg"] = (math.degrees(sm["rot_max"]), None)
        out["mujoco_height_m"] = (max(-sm["h_min"], sm["h_max"]), None)
        mu, th = scn.extra["mu"], scn.extra["tilt"]
        if scn.name == "box_slide":
            v0 = float(np.linalg.norm(scn.objects[0].vel))
            t = times(scn.nsteps)
            k = (t > 0.05) & (t < 0.35)  # sliding
            decel = -np.polyfit(t[k], ours.vel[k, 0] @ scn.extra["downhill"], 1)[0]
            out["distance_m_info"] = (so["distance"], None)
            out["distance_vs_analytic_m"] = (abs(so["distance"] - v0 ** 2 / (2 * mu * G)), None)
            out["distance_vs_mujoco_m"] = (abs(so["distance"] - sm["distance"]), None)
            out["decel_rel_err"] = (abs(decel / (mu * G) - 1.0), None)
            out["stop_time_vs_analytic_s"] = (abs(so["stop_time"] - v0 / (mu * G)), None)
            out["stop_time_vs_mujoco_s"] = (abs(so["stop_time"] - sm["stop_time"]), None)
        elif scn.name == "incline_stick":
            out["displacement_m"] = (float(np.abs(so["x"]).max()), None)
            out["mujoco_displacement_m"] = (float(np.abs(sm["x"]).max()), None)
        else:
            exact = G * (math.sin(th) - mu * math.cos(th))
            out["accel_rel_err"] = (abs(so["accel"] / exact - 1.0), None)
            out["mujoco_accel_rel_err"] = (abs(sm["accel"] / exact - 1.0), None)
            out["accel_vs_mujoco_rel"] = (abs(so["accel"] / sm["accel"] - 1.0), None)
    return out


# Asserted tolerances. Comments: the value measured in float32 (our default; MuJoCo 4.0.1,
# dt = 1/120) | what a broken or mis-set engine gives (scripts/compare_mujoco.py --option /
# --scale; MuJoCo keeps the true values): split = split_impulse=True, g = gravity scaled,
# I = inertia scaled, dt = our dt scaled, mu = friction scaled, erp0 = joint_erp 0,
# sweeps4 = 4 PGS sweeps, nogyro = no gyroscopic term. Lengths m, angles deg.
TOL: dict[str, dict[str, float]] = {
    "pendulum": {
        "swing_vs_euler_deg": 0.5,     # 0.22    | g -0.5 %: 1.8, I +5 %: 4.1, split: 3.3
        "swing_vs_fine_deg": 0.5,      # 0.21    | dt +1 %: 6.2, erp0: 3.4
        "tip_vs_fine_m": 0.01,         # 0.0036  | g -0.5 %: 0.031, split: 0.058
        "period_rel_err": 2e-3,        # 3.6e-4  | g -0.5 %: 2.9e-3, I +5 %: 6.7e-3, split: 3.2e-3
        "amplitude_err_deg": 0.2,      # 0.014   | split: 0.93, erp0: 0.92
        "energy_drift": 0.01,          # 0.0040  | split: 0.024, erp0: 0.059
        "joint_gap_m": 2e-3,           # 0.0005  | erp0: 0.036
        "out_of_plane_m": 1e-5,        # 0
    },
    "hinge_chain": {
        "tip_vs_fine_1s_m": 0.02,      # 0.010   | g -1 %: 0.029, dt +1 %: 0.035, split: 0.061
        "rot_vs_fine_1s_deg": 2.0,     # 1.08    | sweeps4: 2.1, I +5 %: 4.5, split: 10
        "tip_vs_euler_0.3s_m": 0.01,   # 0.0032  | dt +1 %: 0.011
        "rot_vs_euler_0.3s_deg": 1.0,  # 0.43    | I +10 %: 1.09
        "tip_vs_euler_0.5s_m": 0.04,   # 0.025
        "rot_vs_euler_0.5s_deg": 3.0,  # 1.56
        "energy_drift": 0.015,         # 0.0062  | split: 0.055, erp0: 0.082 (MuJoCo Euler 0.055)
        "joint_gap_m": 0.01,           # 0.0040  | erp0: 0.032
        "out_of_plane_m": 1e-4,        # 0
        "out_of_plane_angvel": 1e-3,   # 0
    },
    "ball_chain": {
        "tip_vs_fine_1s_m": 0.04,      # 0.024   | I +10 %: 0.051, split: 0.18
        "rot_vs_fine_1s_deg": 3.0,     # 1.68    | nogyro: 3.9, g -1 %: 3.2, I +5 %: 5.1
        "tip_vs_euler_0.3s_m": 0.015,  # 0.0083  | erp0: 0.028, split: 0.016
        "rot_vs_euler_0.3s_deg": 1.5,  # 0.73
        "tip_vs_euler_0.5s_m": 0.04,   # 0.024
        "rot_vs_euler_0.5s_deg": 3.0,  # 1.56
        "lz_drift_rel": 1e-3,          # 5.2e-4  | nogyro: 3.3e-3, sweeps4: 2.5e-3, split: 0.072
        "energy_drift": 0.015,         # 0.0057  | split: 0.069, erp0: 0.097 (MuJoCo Euler 0.031)
        "joint_gap_m": 0.01,           # 0.0021  | erp0: 0.024
    },
    "box_slide": {
        # against the continuous v0^2 / (2 mu g): semi-implicit Euler stops 0.5 v0 dt short
        "distance_vs_analytic_m": 2.0 * DT,   # 0.0083 (= 0.5 v0 dt)
        "distance_vs_mujoco_m": 2e-3,         # 3e-5   | g -0.5 %: 0.0021, mu -5 %: 0.022
        "decel_rel_err": 5e-3,                # 1e-7   | g -0.5 %: 5e-3, mu -5 %: 0.05
        "stop_time_vs_analytic_s": 1.5 * DT,  # 0.07 dt | mu -5 %: 3 dt
        "stop_time_vs_mujoco_s": 3.01 * DT,   # 0 (MuJoCo's cube hops and rocks, see the test)
        "x_vs_mujoco_m": 0.025,               # 0.017 (all from MuJoCo's hop)
        "rot_deg": 0.05,                      # 0.002  | sweeps4: 0.052
        "height_m": 5e-4,                     # 1e-7
        "lateral_m": 1e-4,                    # 1e-6
    },
    "incline_stick": {
        "displacement_m": 5e-4,               # 2e-6
        "mujoco_displacement_m": 2e-3,        # 0.00085 (MuJoCo's soft friction creeps)
        "x_vs_mujoco_m": 2e-3,                # 0.00085
        "rot_deg": 0.05,                      # 0.001  | sweeps4: 0.42
        "height_m": 5e-4,                     # 2e-7
    },
    "incline_slide": {
        "accel_rel_err": 5e-3,                # 1e-5   | g -1 %: 0.01, mu -5 %: 0.054
        "mujoco_accel_rel_err": 3e-2,         # 0.0077
        "accel_vs_mujoco_rel": 3e-2,          # 0.0078
        "x_vs_mujoco_m": 0.01,                # 0.0036 | g -1 %: 0.012, mu -5 %: 0.064
        "rot_deg": 0.05,                      # 0.008  | sweeps4: 0.31
        "height_m": 5e-4,                     # 1e-7
    },
}


def check(runs: Runs, name: str) -> dict:
    """Asserts every tolerance of a scenario, reporting all violations at once."""
    m = metrics(runs[name])
    bad = [f"{k} = {m[k][0]:.4g} (tolerance {tol:.4g})" for k, tol in TOL[name].items()
           if not m[k][0] < tol]  # also catches nan
    assert not bad, f"{name}: " + "; ".join(bad)
    return m


# --------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def runs() -> Runs:
    return Runs(jnp.float32)


def test_references_are_sound(runs):
    """The converged reference conserves energy and angular momentum (so it can judge
    ours), and the MJCF carries our mass properties."""
    for name in ARTICULATED:
        r = runs[name]
        assert energy_drift(r["scn"], r["fine"]) < 1e-6, name
    r = runs["ball_chain"]
    lz = angular_momentum(r["fine"], r["scn"].extra["pivot"])[:, 2]
    assert np.ptp(lz) < 1e-6 * abs(lz[0])
    r = runs["hinge_chain"]
    m = mujoco.MjModel.from_xml_string(mujoco_xml(r["scn"], r["ours"].mass, r["ours"].inertia))
    np.testing.assert_allclose(m.body_inertia[1:], r["ours"].inertia)
    np.testing.assert_allclose(m.body_mass[1:], r["ours"].mass)


def test_pendulum(runs):
    """Capsule pendulum (1 m, r 5 cm, hinged at a cap centre) released at 60 deg, 3 s: the
    swing angle (from the body orientation) against MuJoCo's Euler and the converged
    reference, the period against the exact physical-pendulum period (elliptic integral),
    the amplitude, energy, and the pivot."""
    check(runs, "pendulum")


def test_hinge_chain(runs):
    """Planar triple pendulum (3 x 0.4 m capsules, hinges about y) released from
    horizontal, 1 s; chaotic. Against the converged reference over 1 s, against MuJoCo's
    Euler at the same dt over the first 0.3 s only: after that MuJoCo's Euler drifts off
    itself (it gains ~3 % of m g L in 1 s: semi-implicit Euler in generalised coordinates
    is not symplectic with a configuration-dependent mass matrix; ours stays within
    0.6 %). The motion stays in its plane."""
    check(runs, "hinge_chain")
    r = runs["hinge_chain"]
    drop = r["scn"].extra["pivot"][2] - tip(r["fine"], r["scn"].extra["length"])[:, 2]
    assert drop.max() > 0.8  # the scene is not trivial: the tip falls, the links fold


def test_ball_chain(runs):
    """3D chain of ball joints (3 x 0.4 m), horizontal, spinning about the vertical
    (3 rad/s) and about its axis (0.5 rad/s), 1 s. The vertical angular momentum about
    the pivot is conserved by the continuous dynamics; MuJoCo's Euler gains 3.7 % of it
    in 1 s, ours keeps it to 0.05 %."""
    check(runs, "ball_chain")
    r = runs["ball_chain"]
    assert np.abs(r["fine"].pos[..., 1]).max() > 0.5  # it really leaves the x-z plane
    assert np.abs(r["ours"].pos[..., 1]).max() > 0.5


def test_box_slide(runs):
    """Cube (0.2 m, 1 kg) sliding at 2 m/s on level ground, mu 0.5, 1 s: stopping
    distance against v0^2 / (2 mu g) = 0.408 m and MuJoCo, deceleration mu g, stopping
    time (speed < 1 cm/s) against v0 / (mu g) and MuJoCo; no rotation, penetration, lift
    or sideways drift. MuJoCo's soft contact launches the cube ~3 cm on the first sliding
    step at this dt (its friction demand inflates the normal force; any solref/solimp
    that prevents it weakens sliding friction) and rocks it, which bounds how closely
    x(t) and the stopping time can agree; its stopping distance agrees to 0.03 mm."""
    check(runs, "box_slide")


def test_incline_sticks(runs):
    """Cube at rest on a 30 deg incline, mu 0.8 > tan 30: both engines hold it for 1 s
    (MuJoCo's soft friction creeps ~1 mm/s)."""
    check(runs, "incline_stick")


def test_incline_slides(runs):
    """Cube released on a 30 deg incline, mu 0.3 < tan 30: it slides with
    a = g (sin 30 - mu cos 30) = 2.356 m/s^2 (quadratic fit of x(t) over 1 s)."""
    check(runs, "incline_slide")
