"""Cross-check of the simulator against MuJoCo (a test-only reference engine).

The same scenes are built in both engines and stepped with the same time step; the
trajectories must agree within the tolerances stated on each test.

How the MuJoCo models are set up so that the comparison tests the dynamics and nothing else:

* Mass properties: every MuJoCo body gets an explicit ``<inertial>`` with the mass and the
  diagonal inertia read back from our ``model.body_mass`` / ``model.body_inertia`` (our
  capsule inertia is a cylinder approximation, see ``_object_geom``), at our centre of
  mass and with our body axes, so both engines integrate the same rigid bodies.
* Integrator: ``Euler`` (MuJoCo's Euler is semi-implicit: velocities first, positions with
  the new velocities, which is our scheme), no joint damping, armature or frictionloss.
* Articulated scenes have no contacts (``<flag contact="disable"/>``; our engine collides
  bodies only with the environment, never with each other).
* Contact scenes: ``condim=3`` with the same friction coefficient on both geoms (MuJoCo
  combines with max, we with min, so both equal gives mu in both), the elliptic cone,
  ``impratio=1`` and ``solref="2*dt 1"`` (MuJoCo clamps the time constant to 2 dt anyway),
  ``solimp="0.95 0.99 0.001"``: MuJoCo's contacts are soft, so they sink a few mm and creep
  slowly under a tangential load; the tolerances on positions allow for that.

States are compared step for step: index k holds the state after k + 1 steps in both.
Everything runs in float32 here (our default); ``scripts/compare_mujoco.py`` prints the
same comparisons as a table, with float64 runs too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from physcap_jax.sim.model import (  # noqa: E402
    JointSpec,
    SolverOptions,
    build_model,
    initial_state,
    passive_control,
)
from physcap_jax.sim.scene import Environment, FreeObject, Ground  # noqa: E402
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
                f'<inertial pos="0 0 0" mass="{float(masses[0])!r}" diaginertia="{_fmt(inertias[0])}"/>'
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


def run_ours(scn: Scenario, dtype=jnp.float32, options: SolverOptions = DEFAULT_OPTIONS) -> Traj:
    """Our engine's trajectory of a scenario."""
    model, info = build_ours(scn, dtype, options)
    state = initial_state(model, info)
    _, (states, _) = _ROLLOUT(model, state, passive_control(model), scn.nsteps)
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
# reference at (k + 1.5) DT; this is second-order accurate, unshifted it is first-order.
FINE_SUBSTEPS = 10


class Runs:
    """Lazily computed, cached trajectories of every scenario (one compile per topology)."""

    def __init__(self, dtype=jnp.float32, options: SolverOptions = DEFAULT_OPTIONS):
        self.dtype = dtype
        self.options = options
        self.scn = scenarios()
        self._cache: dict = {}

    def __getitem__(self, name: str) -> dict:
        if name not in self._cache:
            scn = self.scn[name]
            ours = run_ours(scn, self.dtype, self.options)
            out = dict(scn=scn, ours=ours, euler=run_mujoco(scn, ours.mass, ours.inertia))
            if not scn.contact:
                out["fine"] = run_mujoco(scn, ours.mass, ours.inertia, integrator="RK4",
                                         substeps=FINE_SUBSTEPS, lead=FINE_SUBSTEPS // 2)
            self._cache[name] = out
        return self._cache[name]


def window(scn: Scenario, tmax: float) -> np.ndarray:
    """Mask of the recorded states with time <= tmax."""
    return times(scn.nsteps) <= tmax + 1e-9


def chain_errors(r: dict, ref: str, tmax: float) -> dict[str, float]:
    """Max and RMS tip distance (m) and max body rotation difference (rad) of ours against
    a reference trajectory ("euler" or "fine") up to time tmax."""
    scn = r["scn"]
    k = window(scn, tmax)
    length = scn.extra["length"]
    dtip = np.linalg.norm(tip(r["ours"], length) - tip(r[ref], length), axis=-1)[k]
    drot = rot_angle(r["ours"], r[ref])[k]
    dpos = np.linalg.norm(r["ours"].pos - r[ref].pos, axis=-1)[k]
    return dict(tip_max=float(dtip.max()), tip_rms=float(np.sqrt(np.mean(dtip ** 2))),
                rot_max=float(drot.max()), rot_rms=float(np.sqrt(np.mean(drot ** 2))),
                com_max=float(dpos.max()))


def energy_scale(scn: Scenario, tr: Traj) -> float:
    """Energy scale of an articulated scene: total m g times the chain length (J)."""
    return float(np.sum(tr.mass) * G * scn.extra["length"] * scn.extra["n"])


# --------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def runs() -> Runs:
    return Runs(jnp.float32)


def test_mujoco_reference_is_converged(runs):
    """Sanity of the references: the fine MuJoCo run conserves energy (and so can judge
    ours), and the mass properties in the MJCF are ours."""
    for name in ("pendulum", "hinge_chain", "ball_chain"):
        r = runs[name]
        e = r["fine"].energy()
        assert np.ptp(e) < 1e-6 * energy_scale(r["scn"], r["fine"]), name
    m = mujoco.MjModel.from_xml_string(
        mujoco_xml(runs.scn["hinge_chain"], runs["hinge_chain"]["ours"].mass,
                   runs["hinge_chain"]["ours"].inertia))
    np.testing.assert_allclose(m.body_inertia[1:], runs["hinge_chain"]["ours"].inertia)
    np.testing.assert_allclose(m.body_mass[1:], runs["hinge_chain"]["ours"].mass)


def test_pendulum_angle_and_period(runs):
    """Capsule pendulum released at 60 deg, 3 s.

    Tolerances: swing angle within 0.5 deg of MuJoCo's Euler at the same dt and of the
    converged reference over the whole 3 s (measured ~0.22 deg and ~0.21 deg); period
    within 0.2 % of the exact physical-pendulum period (measured 0.04 %; 1 % less gravity
    gives 0.5 %, 10 % more inertia 1.3 %); amplitude within 0.2 deg of 60 deg; the pivot
    holds to 2 mm.
    """
    r = runs["pendulum"]
    scn, ours = r["scn"], r["ours"]
    th = swing_angles(ours)[:, 0]
    for ref in ("euler", "fine"):
        diff = np.degrees(np.abs(th - swing_angles(r[ref])[:, 0]))
        assert diff.max() < 0.5, (ref, diff.max())
    t = times(scn.nsteps)
    cross = zero_crossings(t, th)
    assert len(cross) >= 3
    period = 2.0 * float(np.mean(np.diff(cross)))
    exact = pendulum_period(float(ours.mass[0]), float(ours.inertia[0, 0]),
                            0.5 * scn.extra["length"], math.radians(60.0))
    assert abs(period / exact - 1.0) < 2e-3, (period, exact)
    # half-swings alternate sides with the initial amplitude (no energy gain or loss)
    assert abs(np.degrees(th.max()) - 60.0) < 0.2
    assert abs(np.degrees(-th.min()) - 60.0) < 0.2
    assert joint_gaps(ours, scn.extra["pivot"], scn.extra["length"]).max() < 2e-3
    assert np.abs(ours.pos[..., 1]).max() < 1e-5  # stays in its plane


def test_hinge_chain_matches(runs):
    """Planar triple pendulum released from horizontal, 1 s (chaotic).

    Tolerances: against the converged reference over 1 s the tip stays within 2 cm and
    every link's orientation within 2 deg (measured ~1.0 cm, ~1.1 deg; the tip falls
    ~1 m); against MuJoCo's Euler at the same dt within 1 cm and 1 deg over the first
    0.3 s (measured ~0.3 cm, 0.4 deg). After that MuJoCo's Euler drifts off itself: it
    gains ~3 % energy in 1 s (generalised-coordinate semi-implicit Euler is not
    symplectic with a configuration-dependent mass matrix), ours stays within 1.5 % of
    m g L (measured ~0.6 %) of its initial energy; the motion stays in the plane.
    """
    r = runs["hinge_chain"]
    scn, ours = r["scn"], r["ours"]
    fine = chain_errors(r, "fine", 1.0)
    assert fine["tip_max"] < 0.02, fine
    assert np.degrees(fine["rot_max"]) < 2.0, fine
    early = chain_errors(r, "euler", 0.3)
    assert early["tip_max"] < 0.01, early
    assert np.degrees(early["rot_max"]) < 1.0, early
    # the scene is not trivial: the tip falls and the links fold
    drop = scn.extra["pivot"][2] - tip(r["fine"], scn.extra["length"])[:, 2]
    assert drop.max() > 0.8
    e = ours.energy()
    assert np.abs(e - e[0]).max() < 0.015 * energy_scale(scn, ours)
    assert np.abs(ours.pos[..., 1]).max() < 1e-4
    assert np.abs(ours.angvel[..., [0, 2]]).max() < 1e-3
    assert joint_gaps(ours, scn.extra["pivot"], scn.extra["length"]).max() < 1e-2


def test_ball_chain_matches(runs):
    """3D chain of ball joints, horizontal, spinning about the vertical (3 rad/s) and
    about its axis (0.5 rad/s), 1 s.

    Tolerances: against the converged reference over 1 s tip within 4 cm and link
    orientations within 3 deg (measured ~2.4 cm, ~1.7 deg; without the gyroscopic term
    3.9 deg); against MuJoCo's Euler at the same dt within 1.5 cm and 1.5 deg over the
    first 0.3 s (measured 0.8 cm, 0.7 deg). The vertical angular momentum about the pivot
    is conserved exactly by the continuous dynamics: ours keeps it to 0.1 % (measured
    0.05 %; no gyroscopic term 0.3 %, 4 PGS sweeps 0.25 %). Energy within 1.5 % of m g L.
    """
    r = runs["ball_chain"]
    scn, ours = r["scn"], r["ours"]
    fine = chain_errors(r, "fine", 1.0)
    assert fine["tip_max"] < 0.04, fine
    assert np.degrees(fine["rot_max"]) < 3.0, fine
    early = chain_errors(r, "euler", 0.3)
    assert early["tip_max"] < 0.015, early
    assert np.degrees(early["rot_max"]) < 1.5, early
    # it really moves out of the x-z plane
    assert np.abs(r["fine"].pos[..., 1]).max() > 0.5
    assert np.abs(ours.pos[..., 1]).max() > 0.5
    lz = angular_momentum(ours, scn.extra["pivot"])[:, 2]
    lz_ref = angular_momentum(r["fine"], scn.extra["pivot"])[:, 2]
    assert np.ptp(lz_ref) < 1e-6 * abs(lz_ref[0])
    assert abs(lz[0] / lz_ref[0] - 1.0) < 1e-3
    assert np.abs(lz - lz[0]).max() < 1e-3 * abs(lz[0])
    e = ours.energy()
    assert np.abs(e - e[0]).max() < 0.015 * energy_scale(scn, ours)
    assert joint_gaps(ours, scn.extra["pivot"], scn.extra["length"]).max() < 1e-2


def test_box_slide_stops(runs):
    """Cube sliding at 2 m/s on level ground, mu 0.5.

    Tolerances: stopping distance within v0 dt of the continuous v0^2 / (2 mu g) = 0.408 m
    (a first-order integrator's bias: measured 0.399 m, exactly the semi-implicit Euler
    value, 0.5 v0 dt short) and within 2 mm of MuJoCo at the same dt (measured 0.03 mm);
    deceleration within 0.5 % of mu g; stopping time (speed < 1 cm/s) within 1.5 dt of
    v0 / (mu g) and 3 dt of MuJoCo (whose soft contact launches the cube ~3 cm on the
    first sliding step and rocks it, measured 3 dt); no rotation (< 0.05 deg), no
    penetration or lift (< 0.5 mm), no sideways drift; the trajectory x(t) within 2.5 cm
    of MuJoCo's (measured 1.7 cm, all from MuJoCo's hop; 10 % less friction: ~4 cm).
    """
    r = runs["box_slide"]
    scn = r["scn"]
    mu, v0 = scn.extra["mu"], 2.0
    ours, mj = slide_metrics(scn, r["ours"]), slide_metrics(scn, r["euler"])
    exact = v0 ** 2 / (2 * mu * G)
    assert abs(ours["distance"] - exact) < v0 * DT, ours["distance"]
    assert abs(ours["distance"] - mj["distance"]) < 2e-3, (ours["distance"], mj["distance"])
    t = times(scn.nsteps)
    k = (t > 0.05) & (t < 0.35)
    decel = -np.polyfit(t[k], r["ours"].vel[k, 0, 0], 1)[0]
    assert abs(decel / (mu * G) - 1.0) < 5e-3, decel
    assert abs(ours["stop_time"] - v0 / (mu * G)) < 1.5 * DT, ours["stop_time"]
    assert abs(ours["stop_time"] - mj["stop_time"]) < 3.01 * DT, (ours["stop_time"],
                                                                 mj["stop_time"])
    assert math.degrees(ours["rot_max"]) < 0.05
    assert -5e-4 < ours["h_min"] and ours["h_max"] < 5e-4, (ours["h_min"], ours["h_max"])
    assert ours["lateral"] < 1e-4
    assert np.abs(ours["x"] - mj["x"]).max() < 0.025


def test_incline_sticks(runs):
    """Cube at rest on a 30 deg incline with mu 0.8 > tan 30: both engines hold it.

    Tolerances: ours moves < 0.5 mm in 1 s, MuJoCo < 2 mm (its soft friction creeps,
    measured 0.85 mm), the two within 2 mm; no rotation (< 0.05 deg) or sinking (< 0.5 mm)
    in ours.
    """
    r = runs["incline_stick"]
    scn = r["scn"]
    ours, mj = slide_metrics(scn, r["ours"]), slide_metrics(scn, r["euler"])
    assert np.abs(ours["x"]).max() < 5e-4
    assert np.abs(mj["x"]).max() < 2e-3
    assert np.abs(ours["x"] - mj["x"]).max() < 2e-3
    assert math.degrees(ours["rot_max"]) < 0.05
    assert -5e-4 < ours["h_min"] and ours["h_max"] < 5e-4


def test_incline_slides(runs):
    """Cube released on a 30 deg incline with mu 0.3 < tan 30 slides with
    a = g (sin 30 - mu cos 30) = 2.356 m/s^2.

    Tolerances: ours within 0.5 % of the analytic acceleration (measured 0.005 %), MuJoCo
    within 3 % (measured 0.8 %; its soft contact rocks the cube); the displacement x(t)
    of the two within 1 cm over 1 s (measured 3.5 mm); ours does not rotate (< 0.05 deg)
    or sink or lift (< 0.5 mm).
    """
    r = runs["incline_slide"]
    scn = r["scn"]
    th, mu = scn.extra["tilt"], scn.extra["mu"]
    exact = G * (math.sin(th) - mu * math.cos(th))
    ours, mj = slide_metrics(scn, r["ours"]), slide_metrics(scn, r["euler"])
    assert abs(ours["accel"] / exact - 1.0) < 5e-3, ours["accel"]
    assert abs(mj["accel"] / exact - 1.0) < 3e-2, mj["accel"]
    assert np.abs(ours["x"] - mj["x"]).max() < 0.01
    assert math.degrees(ours["rot_max"]) < 0.05
    assert -5e-4 < ours["h_min"] and ours["h_max"] < 5e-4
