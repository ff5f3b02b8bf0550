"""Object contacts (free objects against the character and each other,
SolverOptions.object_contacts) and attachments (loads merged into a part, sim.model.attach).

Against closed forms: momentum exchange of a sphere hitting a free box (restitution 0 and 1),
resting heights, momentum conservation between a thrown ball and the standing body, the
merged mass, centre of mass and inertia of an attachment (numerical integration), the
pairwise geometry against brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import BOX as BOX_GEOM
from physcap_jax.body.models import get_body_model
from physcap_jax.io.scene import Attachment, Environment, FreeObject, Ground
from physcap_jax.math.rotations import quat_to_mat, quat_to_mat_np
from physcap_jax.sim.collision import (
    box_pair_normal,
    point_box_distance,
    segment_box_points,
    segment_points,
)
from physcap_jax.sim.compile import jit
from physcap_jax.sim.model import (
    JointSpec,
    SolverOptions,
    attach,
    build_model,
    initial_state,
    part_positions,
    passive_control,
    replace,
)
from physcap_jax.sim.setup import start_world
from physcap_jax.sim.step import rollout

ON = SolverOptions(object_contacts=True)
G = 9.81


def _run(model, state, ctrl, n):
    """n steps; returns (final state, trajectory states, infos)."""
    final, (traj, infos) = jit(lambda s: rollout(model, s, ctrl, n))(state)
    return final, traj, infos


# --------------------------------------------------------------------------- geometry


def test_segment_points_match_brute_force_with_points():
    """Closest points of segments, some of zero length (a sphere's centre), against dense
    sampling."""
    rng = np.random.default_rng(1)
    p = rng.normal(size=(120, 4, 3))
    p[:30, 1] = p[:30, 0]  # first a point
    p[30:60, 3] = p[30:60, 2]  # second a point
    p[60:75, 1], p[60:75, 3] = p[60:75, 0], p[60:75, 2]  # both points
    p[75:90, 3] = p[75:90, 2] + 1e-3 * (p[75:90, 1] - p[75:90, 0])  # near-parallel
    c1, c2 = segment_points(*(jnp.asarray(p[:, k]) for k in range(4)))
    got = np.linalg.norm(np.asarray(c1 - c2), axis=-1)
    s = np.linspace(0, 1, 401)[:, None]
    a = p[:, None, 0] + s * (p[:, None, 1] - p[:, None, 0])  # (120, 401, 3)
    b = p[:, None, 2] + s * (p[:, None, 3] - p[:, None, 2])
    # the least sampled distance, one segment pair at a time (all at once: 460 MB, 4 s)
    brute = np.sqrt([np.min(np.sum((ai[:, None] - bi[None]) ** 2, -1)) for ai, bi in zip(a, b)])
    step = (np.linalg.norm(p[:, 1] - p[:, 0], axis=-1)
            + np.linalg.norm(p[:, 3] - p[:, 2], axis=-1)) / 400
    assert np.all(brute - step - 1e-6 <= got) and np.all(got <= brute + 1e-5)
    assert np.all(np.isfinite(np.asarray(jax.grad(
        lambda x: jnp.sum(segment_points(x, x, x + 1.0, x + 2.0)[0]))(jnp.ones(3)))))


def test_segment_box_points_pairwise_match_sampling():
    """Segment i against box i: the deepest point's signed distance equals the least
    sampled one within the search's resolution; a zero-length segment gives its point; a
    broken search (the segment's middle) is far off."""
    rng = np.random.default_rng(2)
    m = 40
    a = rng.uniform(-0.6, 0.6, (m, 3))
    b = a + rng.normal(size=(m, 3)) * 0.3
    b[:5] = a[:5]
    c = rng.uniform(-0.1, 0.1, (m, 3))
    rot = np.stack([quat_to_mat_np(q / np.linalg.norm(q)) for q in rng.normal(size=(m, 4))])
    h = rng.uniform(0.05, 0.3, (m, 3))
    args = [jnp.asarray(x, jnp.float32) for x in (c, rot, h)]
    # compiled: run op by op, the search and the 40 samplings took most of the test's time
    distance = jax.jit(point_box_distance)
    pts = jax.jit(segment_box_points)(jnp.asarray(a, jnp.float32),
                                      jnp.asarray(b, jnp.float32), *args)
    d, _ = distance(pts, *args)
    s = np.linspace(0, 1, 2001)[:, None]
    for i in range(m):
        samp = a[i] + s * (b[i] - a[i])
        ds, _ = distance(jnp.asarray(samp, jnp.float32),
                                   *(jnp.broadcast_to(x[i], (len(s),) + x.shape[1:])
                                     for x in args))
        # the sampling's own error and the search's (half its final spacing, 1/1024 of
        # the segment; the distance's slope along the segment is at most 1)
        length = np.linalg.norm(b[i] - a[i])
        lo, hi = float(jnp.min(ds)) - length / 2000, float(jnp.min(ds)) + length / 2048
        assert lo - 1e-6 <= float(d[i]) <= hi + 1e-6
    np.testing.assert_allclose(np.asarray(pts[:5]), a[:5], atol=1e-6)
    mid, _ = distance(jnp.asarray(0.5 * (a + b), jnp.float32), *args)
    assert float(jnp.max(mid - d)) > 0.05


def test_box_pair_normal_face_and_coincident_corners():
    """Separating-axis normal (from Y towards X): a box on a box of the same size (every
    corner and edge coincides) gets the face normal, a box beside another the side normal,
    two boxes meeting edge to edge (crossed at 90 degrees about x, one rotated 45 degrees)
    the cross product of their edges."""
    eye = jnp.eye(3)[None]
    h = jnp.array([[0.2, 0.2, 0.1]])
    n = box_pair_normal(jnp.array([[0.0, 0.0, 0.2]]), eye, h, jnp.zeros((1, 3)), eye, h)
    np.testing.assert_allclose(np.asarray(n), [[0, 0, 1]], atol=1e-6)
    n = box_pair_normal(jnp.array([[-0.39, 0.05, 0.0]]), eye, h, jnp.zeros((1, 3)), eye, h)
    np.testing.assert_allclose(np.asarray(n), [[-1, 0, 0]], atol=1e-6)
    # X: long along x, rotated 45 degrees about x (an edge pointing down along -z);
    # Y: long along y, rotated 45 degrees about y (an edge pointing up): the edges cross
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    rx = jnp.asarray([[[1, 0, 0], [0, c, -s], [0, s, c]]], jnp.float32)
    ry = jnp.asarray([[[c, 0, s], [0, 1, 0], [-s, 0, c]]], jnp.float32)
    hx, hy = jnp.array([[1.0, 0.1, 0.1]]), jnp.array([[0.1, 1.0, 0.1]])
    gap = 2 * 0.1 * np.sqrt(2) - 0.01  # the edges overlap by 1 cm
    n = box_pair_normal(jnp.array([[0.0, 0.0, gap]]), rx, hx, jnp.zeros((1, 3)), ry, hy)
    np.testing.assert_allclose(np.asarray(n), [[0, 0, 1]], atol=1e-5)


def test_pairs_layout_and_unchanged_worlds():
    """The row layout: object rows after the self-collision rows, root rows last; a world
    without objects, or with object contacts off, has the topology it had before; jointed
    objects do not collide; friction is the smaller, restitution the larger value."""
    body = get_body_model("vondrak18")
    off, _ = build_model(body, options=SolverOptions(root_motor=True))
    on, _ = build_model(body, options=SolverOptions(root_motor=True, object_contacts=True))
    assert off.topo == on.topo and not on.topo.obj_pairs
    ball = FreeObject("sphere", (0.1,), 2.0, pos=(1, 0, 1), friction=0.3, restitution=0.6)
    box = FreeObject("box", (0.2, 0.2, 0.2), 1.0, pos=(2, 0, 1), friction=0.8)
    cap = FreeObject("capsule", (0.05, 0.3), 1.0, pos=(3, 0, 1))
    m0, _ = build_model(body, None, (ball, box, cap), options=SolverOptions(root_motor=True))
    m1, _ = build_model(body, None, (ball, box, cap), options=SolverOptions(
        root_motor=True, object_contacts=True, self_collision=True))
    t0, t1 = m0.topo, m1.topo
    assert not t0.obj_pairs and t0.nobj == 0
    assert t1.contact_row_start == t0.contact_row_start
    assert t1.motor_row_start == t0.motor_row_start
    assert t1.obj_row_start == t1.contact_row_start + 3 * (t1.ncp + t1.nself)
    assert t1.nrows == t1.obj_row_start + 3 * t1.nobj + 3 and t1.root_row_start == t1.nrows - 3
    # 3 objects x 18 part geoms + 3 object pairs; box-part pairs 1 slot, box-box none here
    assert len(t1.obj_pairs) == 3 * 18 + 3
    kinds = [p[2] for p in t1.obj_pairs]
    n_box_parts = sum(g.type == BOX_GEOM for p in body.parts for g in p.geoms)
    assert kinds.count("bb") == n_box_parts and all(p[3] == 1 for p in t1.obj_pairs)
    assert kinds.count("pb") == n_box_parts + 1  # the ball against the box parts and the box
    nb = t1.nchar
    k = t1.obj_pairs.index((nb, nb + 1, "pb", 1))  # ball (X) against the box (Y)
    assert float(m1.obj_friction[k]) == pytest.approx(0.3)
    assert float(m1.obj_restitution[k]) == pytest.approx(0.6)
    # two capsules joined by a ball joint: no pair between them, one pair with the third
    objs = (cap, replace(cap, pos=(3, 0, 1.3)), replace(cap, pos=(5, 0, 1)))
    m2, _ = build_model(None, None, objs, joints=[JointSpec("ball", 1, 0, (3, 0, 1.15))],
                        options=ON)
    assert [(p[0], p[1]) for p in m2.topo.obj_pairs] == [(0, 2), (1, 2)]


# --------------------------------------------------------------------------- objects only


@pytest.mark.parametrize("e", [0.0, 1.0])
def test_sphere_hits_free_box_closed_form(e):
    """Frictionless head-on impact without gravity: final velocities
    v1 = (m1 - e m2) v / (m1 + m2), v2 = (1 + e) m1 v / (m1 + m2); momentum conserved;
    without object contacts the sphere passes through the box."""
    m1, m2, v = 1.0, 3.0, 2.0
    objs = (FreeObject("sphere", (0.1,), m1, pos=(0, 0, 0.5), vel=(v, 0, 0), friction=0.0,
                       restitution=e),
            FreeObject("box", (0.2, 0.2, 0.2), m2, pos=(0.5, 0, 0.5), friction=0.0))
    env = Environment(ground=None)
    model, info = build_model(None, env, objs, gravity=(0, 0, 0), options=ON)
    final, _, infos = _run(model, initial_state(model, info), passive_control(model), 40)
    vel = np.asarray(final.vel)
    np.testing.assert_allclose(vel[:, 0], [(m1 - e * m2) * v / (m1 + m2),
                                           (1 + e) * m1 * v / (m1 + m2)], atol=1e-3)
    np.testing.assert_allclose(vel[:, 1:], 0.0, atol=1e-6)
    assert m1 * vel[0, 0] + m2 * vel[1, 0] == pytest.approx(m1 * v, abs=1e-5)
    assert np.asarray(infos.pair_pushed).any(0).all()  # both bodies were pushed
    assert not np.asarray(infos.supported).any()  # no environment here
    # the peak normal force integrates to the momentum transferred
    assert float(jnp.sum(infos.pair_force)) * float(model.dt) == pytest.approx(
        m2 * vel[1, 0], rel=1e-3)
    free, finfo = build_model(None, env, objs, gravity=(0, 0, 0))
    ffinal, _, _ = _run(free, initial_state(free, finfo), passive_control(free), 40)
    np.testing.assert_allclose(np.asarray(ffinal.vel[:, 0]), [v, 0.0], atol=1e-6)


def test_impact_gradient_and_batch():
    """d (box velocity after the impact) / d (sphere mass) = (1 + e) v m2 / (m1 + m2)^2
    through the object contact rows (e = 1); a batch of worlds (batch-last solver) gives
    the closed-form velocities too."""
    m1, m2, v = 1.0, 3.0, 2.0
    objs = (FreeObject("sphere", (0.1,), m1, pos=(0, 0, 0.5), vel=(v, 0, 0), friction=0.0,
                       restitution=1.0),
            FreeObject("box", (0.2, 0.2, 0.2), m2, pos=(0.5, 0, 0.5), friction=0.0))
    model, info = build_model(None, Environment(ground=None), objs, gravity=(0, 0, 0),
                              options=ON)
    s0, ctrl = initial_state(model, info), passive_control(model)

    def box_speed(mass1):
        mm = replace(model, body_mass=model.body_mass.at[0].set(mass1))
        return rollout(mm, s0, ctrl, 24)[0].vel[1, 0]

    g = float(jax.jit(jax.jacfwd(box_speed))(jnp.float32(m1)))  # (forward mode: half the
    # compile time of jax.grad, which gives the same 0.7499 here)
    assert g == pytest.approx(2 * v * m2 / (m1 + m2) ** 2, rel=2e-3)
    from physcap_jax.sim.step import rollout_batch

    states = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), s0)
    final, _ = jax.jit(lambda s: rollout_batch(model, s, ctrl, 24, devices=None))(states)
    np.testing.assert_allclose(np.asarray(final.vel[:, :, 0]),
                               [[(m1 - m2) * v / (m1 + m2), 2 * m1 * v / (m1 + m2)]] * 2,
                               atol=1e-3)


@pytest.mark.parametrize("top", [((0.2, 0.2, 0.2), 2.0), ((0.4, 0.4, 0.2), 5.0),
                                 ((0.7, 0.25, 0.08), 3.0)],
                         ids=["small", "same_size", "plank_across"])
def test_box_resting_on_box(top):
    """A box on a box on the ground for 2 s: no sinking > 2 mm, no drift > 1 mm, no
    tilt; the plank across (narrower, longer) rests on the lower box's edges where no
    corner of either box touches the other."""
    size, mass = top
    objs = (FreeObject("box", (0.4, 0.4, 0.2), 5.0, pos=(0, 0, 0.1)),
            FreeObject("box", size, mass, pos=(0, 0, 0.2 + size[2] / 2)))
    model, info = build_model(None, Environment(ground=Ground()), objs, options=ON)
    _, traj, infos = _run(model, initial_state(model, info), passive_control(model), 240)
    z = np.asarray(traj.xpos[:, :, 2])
    sink = (z[:, 0] + 0.1) - (z[:, 1] - size[2] / 2)
    assert sink.max() < 2e-3
    assert np.abs(np.asarray(traj.xpos[:, :, :2])).max() < 1e-3
    tilt = np.abs(np.asarray(traj.xquat[:, :, 1:])).max()
    assert tilt < 2e-3
    # the upper box's weight goes through the pair contacts
    fz = float(jnp.sum(infos.pair_force[-1]))
    assert fz == pytest.approx(mass * G, rel=0.05)


@pytest.mark.parametrize("axis, angle, z", [((1, 1, 0), 0.5, 0.42),
                                            ((1, 0, 0), float(np.arctan(1 / np.sqrt(2))), 0.45)],
                         ids=["tilted", "edge_down"])
def test_tilted_box_dropped_on_box_comes_to_rest(axis, angle, z):
    """A cube dropped tilted (or edge first) onto a larger box tumbles onto a face and
    comes to rest on it within 1.5 s: flat, still, no penetration (a contact set that
    rocks it between two edges every step would keep it moving)."""
    ax = np.asarray(axis, float) / np.linalg.norm(axis)
    q = (np.cos(angle / 2), *(np.sin(angle / 2) * ax))
    objs = (FreeObject("box", (0.4, 0.4, 0.2), 5.0, pos=(0, 0, 0.1)),
            FreeObject("box", (0.2, 0.2, 0.2), 2.0, pos=(0, 0, z), quat=q))
    model, info = build_model(None, Environment(ground=Ground()), objs, options=ON)
    final, traj, _ = _run(model, initial_state(model, info), passive_control(model), 240)
    last = slice(180, None)
    assert np.abs(np.asarray(traj.vel[last, 1])).max() < 1e-3
    assert np.abs(np.asarray(traj.angvel[last, 1])).max() < 1e-2
    np.testing.assert_allclose(np.asarray(traj.xpos[last, 1, 2]), 0.3, atol=1e-3)
    rot = np.asarray(quat_to_mat(final.xquat[1]))
    assert np.abs(rot[2]).max() > 1.0 - 1e-3  # face down: one box axis is vertical


def test_sphere_resting_on_capsule():
    """A sphere dropped onto the middle of a free capsule lying on the ground rests on it
    at z = r_capsule + r_capsule + r_sphere (within 2 mm), and both stay put."""
    rc, rs = 0.05, 0.08
    q = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)  # capsule axis along x
    objs = (FreeObject("capsule", (rc, 0.4), 2.0, pos=(0, 0, rc), quat=q),
            FreeObject("sphere", (rs,), 0.5, pos=(0, 0, 2 * rc + rs + 0.05)))
    model, info = build_model(None, Environment(ground=Ground()), objs, options=ON)
    _, traj, infos = _run(model, initial_state(model, info), passive_control(model), 240)
    z = np.asarray(traj.xpos[-60:, :, 2])
    np.testing.assert_allclose(z[:, 1], 2 * rc + rs, atol=2e-3)
    np.testing.assert_allclose(z[:, 0], rc, atol=2e-3)
    assert np.abs(np.asarray(traj.xpos[:, :, :2])).max() < 1e-3
    assert float(infos.pair_force[-1, 0]) == pytest.approx(0.5 * G, rel=0.05)
    # without object contacts the sphere falls through onto the ground
    free, finfo = build_model(None, Environment(ground=Ground()), objs)
    _, ftraj, _ = _run(free, initial_state(free, finfo), passive_control(free), 240)
    assert float(ftraj.xpos[-1, 1, 2]) == pytest.approx(rs, abs=2e-3)


# --------------------------------------------------------------------------- the character

BALL = FreeObject("sphere", (0.11,), 5.0, friction=0.5)
BOX = FreeObject("box", (0.2, 0.2, 0.2), 1.0, friction=0.5)
TRAY = Attachment("r_hand", "box", (0.3, 0.3, 0.02), mass=0.5, offset=(0.0, 0.0, -0.1))
N_HUMANOID = 48


@pytest.fixture(scope="module")
def humanoid():
    """vondrak18 standing with hold motors, a tray (a thin box) attached under the right
    hand, a 5 kg ball and a 1 kg box (parked far away unless a test places them); one
    compiled rollout for every placement, control and traced parameter (friction,
    gravity)."""
    objs = (replace(BALL, pos=(-3.0, 0.0, 0.11)), replace(BOX, pos=(3.0, 0.0, 0.1)))
    body = get_body_model("vondrak18")
    model, info = build_model(body, None, objs, options=ON, attachments=[TRAY])
    world = start_world(model, info)
    run = jit(lambda m, s, c: rollout(m, s, c, N_HUMANOID))
    return world, run


def _place(state, k, pos, vel=(0.0, 0.0, 0.0)):
    return replace(state, xpos=state.xpos.at[k].set(jnp.asarray(pos)),
                   vel=state.vel.at[k].set(jnp.asarray(vel)))


def test_ball_thrown_at_standing_body(humanoid):
    """A 5 kg ball at 5 m/s hits the thorax of the standing body (hold motors, frictionless
    ground, so nothing else acts horizontally): the body's horizontal momentum changes by
    what the ball lost; the thorax is pushed by an object, not supported; the feet stay
    supported."""
    world, run = humanoid
    model = replace(world.model, plane_friction=jnp.zeros_like(world.model.plane_friction))
    nb = model.topo.nchar
    s0 = _place(world.state, nb, (0.45, 0.0, 1.36), (-5.0, 0.0, 0.0))
    final, (traj, infos) = run(model, s0, world.ctrl)
    m = np.asarray(model.body_mass)
    p_body = lambda s: np.einsum("b,bi->i", m[:nb], np.asarray(s.vel[:nb], np.float64))
    d_body = p_body(final) - p_body(s0)
    d_ball = m[nb] * (np.asarray(final.vel[nb], np.float64) - np.asarray(s0.vel[nb]))
    assert d_ball[0] > 0.3 * 25.0  # the ball lost at least 30 % of its 25 N s
    np.testing.assert_allclose(d_body[:2], -d_ball[:2], atol=0.02)
    thorax = world.info.body.part_index("thorax")
    pushed = np.asarray(infos.pair_pushed)
    assert pushed[:, thorax].any() and pushed[:, nb].any()
    assert not np.asarray(infos.supported)[:, thorax].any()
    feet = [world.info.body.part_index(n) for n in ("l_foot", "r_foot")]
    assert np.asarray(infos.supported)[:, feet].all()


def test_box_pushed_by_moving_foot(humanoid):
    """A 1 kg box on the floor just in front of the right toes: the right hip motor swings
    the leg forward, the toes push the box along +x; a box beside the swing stays put."""
    world, run = humanoid
    nb = world.model.topo.nchar
    body = world.info.body
    hip = body.dof_names().index("r_hip_y") - 6
    ctrl = replace(world.ctrl, target=world.ctrl.target.at[hip].set(-0.5))
    toes = body.parts[body.part_index("r_toes")]
    front = toes.com[0] + toes.geoms[0].size[0]
    start = (front + 0.1 + 0.01, toes.com[1], 0.1)
    final, (traj, infos) = run(world.model, _place(world.state, nb + 1, start), ctrl)
    moved = np.asarray(final.xpos[nb + 1]) - np.asarray(start)
    assert moved[0] > 0.03
    pushed = np.asarray(infos.pair_pushed)
    leg = [body.part_index(n) for n in ("r_foot", "r_toes", "r_shin")]
    assert pushed[:, leg].any() and pushed[:, nb + 1].any()
    aside = (start[0], start[1] - 0.5, 0.1)
    final2, _ = run(world.model, _place(world.state, nb + 1, aside), ctrl)
    np.testing.assert_allclose(np.asarray(final2.xpos[nb + 1]), aside, atol=1e-3)


# --------------------------------------------------------------------------- attachments

WEIGHT = Attachment("r_hand", "box", (0.12, 0.06, 0.2), mass=13.0, offset=(0.0, 0.0, -0.15))


def test_attach_merges_mass_com_inertia():
    """The merged part against a numerical integration of part + box (the part as its
    principal inertia at its centre of mass, the box sampled on a grid): mass, centre of
    mass, the diagonal of the inertia tensor; geoms and markers move with the origin."""
    body = get_body_model("vondrak18")
    rpy_quat = (np.cos(0.2), np.sin(0.2), 0.0, 0.0)  # rotated 0.4 rad about x
    att = replace(WEIGHT, offset=(0.0, 0.0, -0.15), quat=rpy_quat)
    merged, off = attach(body, [att])
    i = body.part_index("r_hand")
    p, q = body.parts[i], merged.parts[i]
    # grid of the box volume, in the part frame
    n = 24
    g = (np.arange(n) + 0.5) / n - 0.5
    local = np.stack(np.meshgrid(*(g * s for s in att.size), indexing="ij"), -1).reshape(-1, 3)
    pts = local @ quat_to_mat_np(np.asarray(rpy_quat)).T + np.asarray(att.offset)
    w = att.mass / len(pts)
    total = p.mass + att.mass
    com = (att.mass * pts.mean(0)) / total  # the part's own centre of mass at 0
    d = -com
    tensor = np.diag(p.inertia) + p.mass * (d @ d * np.eye(3) - np.outer(d, d))
    r = pts - com
    tensor += w * (np.sum(r * r) * np.eye(3) - r.T @ r)
    assert q.mass == pytest.approx(total)
    np.testing.assert_allclose(np.asarray(q.com) - np.asarray(p.com), com, atol=1e-9)
    np.testing.assert_allclose(q.inertia, np.diag(tensor), rtol=3e-3)
    np.testing.assert_allclose(off[i], -com, atol=1e-12)
    assert not np.any(np.delete(off, i, 0))
    assert len(q.geoms) == 2 and q.geoms[1].type == BOX_GEOM
    np.testing.assert_allclose(q.geoms[0].pos, np.asarray(p.geoms[0].pos) - com, atol=1e-12)
    np.testing.assert_allclose(q.geoms[1].size, np.asarray(att.size) / 2)
    # the markers of the hand are where they were
    for (bi, o0), (_, o1) in zip(body.markers, merged.markers):
        shift = off[bi]
        np.testing.assert_allclose(np.asarray(o1) - shift, o0, atol=1e-12)
    # a push given at the hand's own centre of mass acts there, off the merged one
    from physcap_jax.io.scene import Push

    model, _ = build_model(body, pushes=[Push("r_hand", (0, 1, 0), 0.0, 1.0)],
                           attachments=[att])
    np.testing.assert_allclose(np.asarray(model.push_point[0]), -com, atol=1e-7)
    for bad, field in ((replace(att, body="tail"), "body"), (replace(att, body="pelvis"), "body"),
                       (replace(att, mass=0.0), "mass"), (replace(att, size=(0.1, 0.1)), "size"),
                       (replace(att, shape="cone"), "shape")):
        with pytest.raises(ValueError, match=rf"attachments\[0\]\.{field}"):
            attach(body, [bad])


def _skis(body):
    """Skis (1.6 x 0.1 x 0.02 m, 1.75 kg each) under both feet of `body`, 1 cm below the
    soles."""
    foot = body.parts[body.part_index("r_foot")]
    z = -(foot.geoms[0].size[2] - foot.geoms[0].pos[2]) - 0.01
    return [Attachment(f"{s}_foot", "box", (1.6, 0.1, 0.02), mass=1.75, offset=(0.0, 0.0, z))
            for s in ("r", "l")]


@pytest.fixture(scope="module")
def loaded():
    """vondrak18 with hold motors standing on skis with a 13 kg weight in the right hand,
    1 s; the same body without attachments (not stepped)."""
    body = get_body_model("vondrak18")
    plain = start_world(*build_model(body))
    model, info = build_model(body, attachments=[WEIGHT] + _skis(body))
    world = start_world(model, info)
    _, traj, infos = _run(model, world.state, world.ctrl, 120)
    return plain, world, traj, infos


def test_weight_in_the_right_hand(loaded):
    """A 13 kg weight in the right hand (and 3.5 kg of skis): total mass + 16.5 kg, the
    standing body's centre of mass (with the loads) shifts towards the right hand by 13 kg
    x its lateral offset / 91.5 kg and stays there for 1 s of standing; the weight stays at
    its offset from the hand (exactly: it is part of the hand's rigid body), the loaded
    wrist opens < 1 mm, and the hand's own centre of mass follows the body model's
    kinematics of the simulated pose."""
    plain, world, traj, infos = loaded
    model, info = world.model, world.info
    assert float(jnp.sum(model.body_mass)) == pytest.approx(75.0 + 16.5, abs=1e-3)
    assert info.base_body.parts == plain.info.body.parts
    m = np.asarray(model.body_mass)
    com = np.einsum("b,tbi->ti", m, np.asarray(traj.xpos)) / m.sum()
    m0 = np.asarray(plain.model.body_mass)
    com0 = np.einsum("b,bi->i", m0, np.asarray(plain.state.xpos)) / m0.sum()
    hand = info.body.part_index("r_hand")
    expect = 13.0 * info.base_body.parts[hand].com[1] / 91.5  # the plain CoM is at y = 0
    assert com0[1] == pytest.approx(0.0, abs=1e-4)
    np.testing.assert_allclose(com[:, 1], expect, atol=5e-3)
    assert expect < -0.02
    # still standing: the pelvis does not drop
    assert abs(float(traj.xpos[-1, 0, 2] - world.state.xpos[0, 2])) < 0.02
    # the weight stays at its offset in the hand's own frame (the body model's hand centre
    # of mass, `part_positions`), and the wrist holds the loaded hand on the forearm
    g = info.geoms
    gi = np.flatnonzero(g["body"] == hand)[-1]
    rh = np.asarray(quat_to_mat(traj.xquat[:, hand]))
    got = np.asarray(traj.xpos[:, hand]) + rh @ g["pos"][gi]
    own = part_positions(info, traj.xpos, traj.xquat)[:, hand]
    assert np.abs(got - (own + rh @ np.asarray(WEIGHT.offset))).max() < 1e-5
    fore = info.body.parts[hand].parent
    rf = np.asarray(quat_to_mat(traj.xquat[:, fore]))
    wrist_h = np.asarray(traj.xpos[:, hand]) + rh @ info.kin.anchor_child[hand]
    wrist_f = np.asarray(traj.xpos[:, fore]) + rf @ info.kin.anchor_parent[hand]
    assert np.linalg.norm(wrist_h - wrist_f, axis=-1).max() < 1e-3
    # the hand's own centre of mass from the body model's kinematics of the simulated pose
    base = Kinematics(info.base_body)
    fk = jax.jit(jax.vmap(lambda x, q: base.forward(info.kin.inverse(x, q))[0]))
    pos = fk(traj.xpos, traj.xquat)
    assert np.abs(np.asarray(pos[:, hand]) - own).max() < 3e-3


def test_skis_support_the_body(loaded):
    """Skis under both feet: the body stands on them, 2 cm higher than without; the skis'
    corners carry the weight, the feet's own boxes do not touch the ground, the ski
    corners sink < 2 mm; the feet count as supported."""
    plain, world, traj, infos = loaded
    model, info = world.model, world.info
    body = info.base_body
    lift = float(traj.xpos[-1, 0, 2] - plain.state.xpos[0, 2])
    assert lift == pytest.approx(0.02, abs=3e-3)
    # which contact slot belongs to which geom (a group per geom, in geom order)
    t = model.topo
    slot_geom = np.concatenate([[g] * keep for g, (_, keep) in enumerate(t.cp_groups)])
    g = info.geoms
    ski_geoms = [np.flatnonzero(g["body"] == body.part_index(f"{s}_foot"))[-1] for s in "rl"]
    on_ski = np.isin(slot_geom, ski_geoms)
    force = np.asarray(infos.contact_force[-30:])
    total = force.sum(1).mean()
    assert total == pytest.approx(float(jnp.sum(model.body_mass)) * G, rel=0.05)
    assert force[:, on_ski].sum(1).mean() > 0.98 * total
    # the ski corners' depth (only in the slots that carry force)
    from physcap_jax.sim.collision import collide_bodies
    from physcap_jax.sim.rows import contact_slots, select_contacts

    con = collide_bodies(model, traj.xpos[-1], quat_to_mat(traj.xquat[-1]))
    con = select_contacts(con, contact_slots(t, con.dist))
    assert -float(jnp.min(jnp.where(on_ski, con.dist, 1.0))) < 2e-3
    assert float(jnp.min(jnp.where(on_ski, 1.0, con.dist))) > 5e-3
    assert np.asarray(infos.supported)[:, [body.part_index("r_foot"),
                                           body.part_index("l_foot")]].all()


def test_object_lands_on_attachment(humanoid):
    """The 5 kg ball flies up into the tray under the right hand of the passive body
    without gravity (the ground cannot pull it back): the body gains the vertical momentum
    the ball lost, through the hand, which now has two geoms paired with each object."""
    world, run = humanoid
    model = replace(world.model, gravity=jnp.zeros(3))
    nb = model.topo.nchar
    hand = world.info.body.part_index("r_hand")
    s0 = _place(world.state, nb, (0.0, -0.3, 0.3), (0.0, 0.0, 2.0))
    final, (traj, infos) = run(model, s0, passive_control(model))
    m = np.asarray(model.body_mass)
    p = lambda s: np.einsum("b,bi->i", m[:nb], np.asarray(s.vel[:nb], np.float64))
    ball_loss = m[nb] * (2.0 - float(final.vel[nb, 2]))
    assert ball_loss > 3.0
    assert p(final)[2] - p(s0)[2] == pytest.approx(ball_loss, abs=2e-3)
    pushed = np.asarray(infos.pair_pushed)
    assert pushed[:, hand].any() and not pushed[:, :nb].any(0)[np.arange(nb) != hand].any()
    k = [i for i, pr in enumerate(model.topo.obj_pairs) if pr[1] == hand and pr[0] == nb]
    assert len(k) == 2  # the ball against the hand's own box and against the tray


def test_scene_with_attachments_writes_the_body_models_frames(tmp_path):
    """`physcap simulate` of a scene with a weight in the right hand and skis: motion.npz
    holds the body model's own part frames (body_pos = each part's centre of mass, q and
    joints consistent with them through the body model's kinematics), com includes the
    loads, the feet stand on the skis."""
    from physcap_jax.app.simulate import simulate_scene
    from physcap_jax.io.motion import load_motion
    from physcap_jax.io.scene import parse_scene

    text = {"body": "vondrak18", "duration": 0.05,
            "attachments": [dict(body="r_hand", shape="box", size=[0.12, 0.06, 0.2],
                                 mass=13.0, offset=[0, 0, -0.15])]
            + [dict(body=f"{s}_foot", shape="box", size=[1.6, 0.1, 0.02], mass=1.75,
                    offset=[0, 0, -0.045]) for s in "lr"]}
    scene = parse_scene(text, "skis.yaml")
    simulate_scene(scene, tmp_path / "out", progress=False, preview=False)
    m = load_motion(tmp_path / "out" / "motion.npz")
    body = get_body_model("vondrak18")
    kin = Kinematics(body)
    pos, _ = jax.vmap(kin.forward)(jnp.asarray(m["q"], jnp.float32))
    # (the forward kinematics ignore the joint gaps of the loaded arm: 0.25 mm)
    np.testing.assert_allclose(np.asarray(pos), m["body_pos"], atol=1e-3)
    hand = body.part_index("r_hand")
    # standing on the skis: every part 2 cm above its rest height
    np.testing.assert_allclose(m["body_pos"][0, :, 2] - np.array([p.com[2] for p in body.parts]),
                               0.02, atol=2e-3)
    assert m["body_pos"][0, hand, 1] == pytest.approx(body.parts[hand].com[1], abs=1e-4)
    assert m["com"][0, 1] == pytest.approx(13.0 * body.parts[hand].com[1] / 91.5, abs=2e-3)
    assert m["contact"][:, [body.part_index("l_foot"), body.part_index("r_foot")]].all()
