"""Capsules against the edges of static boxes: the sliding middle candidate
(sim.collision.segment_box_closest) against a brute-force reference, a capsule leaning on a
stair edge, and planes-only scenes unchanged."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.io.scene import Environment, FreeObject, Ground, StaticBox
from physcap_jax.math.rotations import quat_to_mat, quat_to_mat_np, rpy_to_mat_np
from physcap_jax.sim.collision import collide_bodies
from physcap_jax.sim.model import build_model, initial_state, passive_control
from physcap_jax.sim.step import rollout


def _box_sdf_np(p, box):
    """Exact signed distance of points p (..., 3) to a StaticBox (float64)."""
    loc = (p - np.asarray(box.center)) @ rpy_to_mat_np(box.rpy)  # R^T (p - c)
    q = np.abs(loc) - 0.5 * np.asarray(box.size)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)


def _capsule_axis(quat):
    return quat_to_mat_np(quat)[..., :, 2]


def _brute_distance(centre, axis, half_len, radius, boxes, n=2000):
    """Least surface distance of a capsule to the boxes: the exact point-to-box distance at
    n points along the segment, minus the radius."""
    s = np.linspace(-1.0, 1.0, n)[:, None]
    pts = centre + s * half_len * axis
    return min(_box_sdf_np(pts, b).min() for b in boxes) - radius


def _fixed_candidates(model):
    """The same model with the capsule middles as fixed points (the collision before the
    sliding candidate)."""
    return dataclasses.replace(model, cp_slide=(), cp_seg=jnp.zeros((0, 2, 3),
                                                                     model.dt.dtype))


def _run(model, state, n):
    ctrl = passive_control(model)
    return jax.jit(lambda s: rollout(model, s, ctrl, n))(state)


def _middle_contacts(model, xpos, quats):
    """Contacts of the one capsule's middle candidate for a batch of poses (vmapped)."""
    (mid,) = model.cp_slide or (1,)

    def one(x, q):
        con = collide_bodies(model, x[None], quat_to_mat(q[None]))
        return con.dist[mid], con.normal[mid], con.point[mid]
    return jax.vmap(one)(jnp.asarray(xpos, jnp.float32), jnp.asarray(quats, jnp.float32))


def _summed_distance(model, xpos, quats):
    return jnp.sum(_middle_contacts(model, xpos, quats)[0])


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_sliding_candidate_matches_brute_force_segment_box_distance():
    """Random capsules (segment 0.05-0.45 m, some crossing a box) near 3 random oriented
    boxes: the middle candidate's distance is the segment's least distance to any box, to
    1e-4 m (brute force: 2000 points; measured 5e-5, 3e-6 against 40001 points; the fixed
    midpoint is off by up to 0.15 m here), and
    its gradient w.r.t. the capsule position is the contact normal."""
    worst, fixed_worst = 0.0, 0.0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        boxes = tuple(StaticBox(center=tuple(rng.uniform(-0.4, 0.4, 3)),
                                size=tuple(rng.uniform(0.05, 0.6, 3)),
                                rpy=tuple(rng.uniform(-np.pi, np.pi, 3))) for _ in range(3))
        radius, length = float(rng.uniform(0.02, 0.08)), float(rng.uniform(0.05, 0.45))
        obj = FreeObject("capsule", (radius, length))
        model, _ = build_model(None, Environment(ground=None, boxes=boxes), [obj])
        assert model.cp_slide == (1,)
        n = 150
        near = np.asarray([boxes[i].center for i in rng.integers(0, 3, n)])
        xpos = near + rng.uniform(-0.4, 0.4, (n, 3))
        quats = _random_quats(rng, n)
        got, normal, point = jax.jit(_middle_contacts)(model, xpos, quats)
        fixed, _, _ = jax.jit(_middle_contacts)(_fixed_candidates(model), xpos, quats)
        axes = _capsule_axis(quats)
        ref = np.array([_brute_distance(xpos[i], axes[i], 0.5 * length, radius, boxes)
                        for i in range(n)])
        assert (ref < 0).any() and (ref > 0.05).any()  # penetrating and separated poses
        worst = max(worst, float(np.max(np.abs(np.asarray(got) - ref))))
        fixed_worst = max(fixed_worst, float(np.max(np.abs(np.asarray(fixed) - ref))))
        # the contact point is on the capsule's surface, radius from its segment
        c = np.asarray(point, float) + radius * np.asarray(normal, float)
        s = np.clip(np.sum((c - xpos) * axes, -1), -0.5 * length, 0.5 * length)
        np.testing.assert_allclose(np.linalg.norm(c - (xpos + s[:, None] * axes), axis=-1),
                                   0.0, atol=1e-4)
        # gradient (finite, and outside a box the outward normal at the closest point)
        grad = jax.jit(jax.grad(_summed_distance, argnums=1))(model, jnp.asarray(xpos,
                                                                        jnp.float32), quats)
        assert bool(jnp.all(jnp.isfinite(grad)))
        out = ref > 1e-3
        np.testing.assert_allclose(np.asarray(grad)[out], np.asarray(normal)[out], atol=1e-3)
    assert worst < 1e-4, worst
    assert fixed_worst > 0.02  # the poses do test the segment between the caps


def _leaning_capsule(radius=0.04, length=0.4, step=0.2, at=0.3, gap=0.005):
    """A capsule (mass 2 kg) leaning on the edge of a stair step (x < 0, height `step`),
    its lower cap on the ground; the edge touches it `at` m from the lower cap centre, i.e.
    between the middle and the upper cap centre (the upper cap overhangs the step's top).
    Starts `gap` above the edge, at rest."""
    th = np.arcsin((step - radius) / at)
    for _ in range(50):  # the axis at perpendicular distance `radius` above the edge
        th = np.arcsin((step - radius + radius * np.cos(th)) / at)
    u = np.array([-np.cos(th), 0.0, np.sin(th)])  # axis, lower cap -> upper cap
    n = np.array([np.sin(th), 0.0, np.cos(th)])
    lower = np.array([0.0, 0.0, step]) + (radius + gap) * n - at * u
    a = np.arctan2(u[0], u[2])  # rotation about y taking local z to u
    box = StaticBox(center=(-0.5, 0.0, 0.5 * step), size=(1.0, 1.0, step))
    obj = FreeObject("capsule", (radius, length), mass=2.0, pos=tuple(lower + 0.5 * length * u),
                     quat=(np.cos(a / 2), 0.0, np.sin(a / 2), 0.0), friction=1.0)
    model, info = build_model(None, Environment(ground=Ground(), boxes=(box,)), [obj])
    return model, info, box, radius, length


def _edge_penetration(traj, box, radius, length, steps):
    xpos = np.asarray(traj.xpos[:, 0], float)
    axes = _capsule_axis(np.asarray(traj.xquat[:, 0], float))
    return np.array([-_brute_distance(xpos[i], axes[i], 0.5 * length, radius, [box])
                     for i in steps])


def test_capsule_leaning_on_a_stair_edge_does_not_sink_into_it():
    """A shin across a stair edge. Before the sliding candidate (three fixed candidate
    spheres) the edge, between two of them, sank 48.7 mm into the 40 mm capsule (past its
    axis) until the middle sphere caught on the riser; now it rests on the edge with
    < 5 mm penetration (measured: < 0.1 mm)."""
    model, info, box, radius, length = _leaning_capsule()
    n = 480
    state = initial_state(model, info)
    _, (traj, infos) = _run(model, state, n)
    pen = _edge_penetration(traj, box, radius, length, range(0, n, 4))
    assert pen.max() < 5e-3, pen.max()
    assert pen[-1] > -2e-3  # still leaning on the edge, not slid off
    assert float(jnp.max(jnp.abs(traj.vel[-30:]))) < 0.01  # at rest
    assert bool(infos.supported[-1, 0])
    # the same scene with fixed candidates: the edge sinks in (48.7 mm measured)
    _, (traj0, _) = _run(_fixed_candidates(model), state, n)
    assert _edge_penetration(traj0, box, radius, length, [n - 1])[0] > 0.03


def test_capsule_on_a_plane_is_unchanged():
    """Planes only (and a box too far to touch): the sliding candidate changes nothing, the
    rollout is bit for bit that of fixed candidates, and the capsule rests at z = radius."""
    radius, length = 0.05, 0.4
    q = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)  # axis along x: lying
    obj = FreeObject("capsule", (radius, length), mass=2.0, pos=(0.0, 0.0, 0.08), quat=q,
                     vel=(0.3, 0.0, 0.0), angvel=(0.0, 0.0, 0.5))
    far = StaticBox(center=(5.0, 5.0, 0.5), size=(1.0, 1.0, 1.0))
    for env in (Environment(), Environment(boxes=(far,))):
        model, info = build_model(None, env, [obj])
        assert model.cp_slide == (1,)
        state = initial_state(model, info)
        _, (traj, infos) = _run(model, state, 240)
        _, (ref, rinfo) = _run(_fixed_candidates(model), state, 240)
        for a, b in ((traj.xpos, ref.xpos), (traj.xquat, ref.xquat), (traj.vel, ref.vel),
                     (infos.contact_force, rinfo.contact_force)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_allclose(float(traj.xpos[-1, 0, 2]), radius, atol=2e-3)
        assert float(jnp.max(jnp.abs(traj.vel[-1]))) < 0.01
