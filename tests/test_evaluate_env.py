"""Penetration consistency (issue 16): ``physcap simulate`` stores the scene's static
environment in motion.npz (``env_planes``, ``env_boxes``) and ``physcap evaluate`` measures
penetration against it, so both report the same depth for the same motion; files without
the keys are measured against z = 0 as before.

- ``geom_clearance`` against a naive loop over the probes (capsule segments sampled
  densely, per-point signed distances written out face by face) on random poses near a
  tilted plane and rotated boxes;
- one short simulation (vondrak18 standing on a large tilted box, no ground plane: the
  body starts partly inside the box and is pushed out), gathered and streamed: evaluate's
  figure equals simulate's within 0.1 mm (per frame and the maximum), differs from the
  z = 0 figure, and the streamed file equals the gathered one bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from physcap_jax.app.simulate import simulate_scene
from physcap_jax.body.models import BOX, CAPSULE, SPHERE, get_body_model
from physcap_jax.io.motion import load_motion, save_motion
from physcap_jax.io.scene import parse_scene
from physcap_jax.math.rotations import quat_to_mat_np, rpy_to_mat_np
from physcap_jax.mocap.metrics import evaluate_files, geom_clearance, motion_environment

# ------------------------------------------------------------------- geometry


def _naive_box_sdf(pts, center, size, rpy):
    """Signed distance of points (N, 3) to one box, written out: outside the distance to
    the clamped point, inside minus the distance to the nearest of the six faces."""
    R = rpy_to_mat_np(np.asarray(rpy, float))
    q = (np.asarray(pts, float) - np.asarray(center, float)) @ R  # local coordinates
    h = 0.5 * np.asarray(size, float)
    inside = np.all(np.abs(q) <= h, axis=1)
    faces = np.concatenate([h - q, q + h], axis=1)  # distances to the six face planes
    outside = np.linalg.norm(q - np.clip(q, -h, h), axis=1)
    return np.where(inside, -faces.min(axis=1), outside)


def _naive_clearance(body, pos, quat, planes, boxes):
    """(B,) per part: min over its geoms' probe points of the least signed distance to
    any surface, minus the probe radius; capsules sampled at 20001 points."""
    out = np.full(len(body.parts), np.inf)
    R = quat_to_mat_np(quat)
    for i, part in enumerate(body.parts):
        for g in part.geoms:
            c = pos[i] + R[i] @ np.asarray(g.pos, float)
            Rg = R[i] @ quat_to_mat_np(np.asarray(g.quat, float)[None])[0]
            size = np.asarray(g.size, float)
            if g.type == SPHERE:
                pts, r = c[None], size[0]
            elif g.type == CAPSULE:
                s = np.linspace(-1.0, 1.0, 20001)[:, None]
                pts, r = c + s * size[1] * Rg[:, 2], size[0]
            elif g.type == BOX:
                signs = np.array([[a, b, e] for a in (-1, 1) for b in (-1, 1) for e in (-1, 1)])
                pts, r = c + (signs * size[:3]) @ Rg.T, 0.0
            else:
                continue
            d = np.full(len(pts), np.inf)
            for n_off in planes:
                n, off = n_off[:3] / np.linalg.norm(n_off[:3]), n_off[3] / np.linalg.norm(
                    n_off[:3])
                d = np.minimum(d, pts @ n - off)
            for b in boxes:
                d = np.minimum(d, _naive_box_sdf(pts, b[:3], b[3:6], b[6:9]))
            out[i] = min(out[i], float(d.min()) - r)
    return out


def test_geom_clearance_against_a_naive_loop():
    rng = np.random.default_rng(3)
    body = get_body_model("vondrak18")
    planes = np.array([[0.1, -0.05, 1.0, 0.02]])
    boxes = np.array([[0.0, 0.3, 0.05, 0.8, 0.3, 0.3, 0.1, -0.2, 0.5],
                      [0.1, -0.2, 0.0, 0.4, 0.4, 0.2, 0.0, 0.3, -0.1]])
    T, B = 3, len(body.parts)
    pos = rng.normal(scale=[0.3, 0.3, 0.15], size=(T, B, 3)) + np.array([0, 0, 0.25])
    quat = rng.normal(size=(T, B, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    got = geom_clearance(body, pos, quat, (planes, boxes))
    want = np.stack([_naive_clearance(body, pos[t], quat[t], planes, boxes) for t in range(T)])
    assert (got < 0).sum() > 10 and (got > 0).sum() > 10  # both sides are exercised
    np.testing.assert_allclose(got, want, atol=2e-5)  # the capsule sampling's resolution
    # with no surfaces nothing is near: inf everywhere
    assert np.all(np.isinf(geom_clearance(body, pos, quat, (np.zeros((0, 4)),
                                                            np.zeros((0, 9))))))


# ------------------------------------------------------------------- simulate vs evaluate

TILTED_BOX = {"body": "vondrak18", "duration": 0.25,
              "environment": {"ground": None,
                              "boxes": [{"center": [0.1, 0.0, -0.5], "size": [4, 4, 1],
                                         "rpy": [0.04, 0.02, 0.3]}]}}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The tilted-box scene gathered and streamed, in chunks of 8 steps (one compilation)."""
    d = tmp_path_factory.mktemp("env")
    scene = parse_scene(TILTED_BOX, "box.yaml")
    a = simulate_scene(scene, d / "gathered", progress=False, preview=False, stream=False,
                       chunk_steps=8)
    b = simulate_scene(scene, d / "streamed", progress=False, preview=False, stream=True,
                       chunk_steps=8)
    return d, a, b


def test_motion_carries_the_environment(runs):
    d, _, _ = runs
    m = load_motion(d / "gathered" / "motion.npz")
    assert m["env_planes"].shape == (0, 4)  # ground: null
    np.testing.assert_array_equal(m["env_boxes"], [[0.1, 0.0, -0.5, 4, 4, 1, 0.04, 0.02, 0.3]])
    assert float(m["height"]) == 1.75 and float(m["mass"]) == 75.0
    planes, boxes = motion_environment(m)
    assert planes.shape == (0, 4) and boxes.shape == (1, 9)


def test_evaluate_measures_what_simulate_measures(runs, tmp_path):
    d, summary, _ = runs
    path = d / "gathered" / "motion.npz"
    m = load_motion(path)
    e = evaluate_files(path, path)
    assert e["penetration_ground"] == "scene" and e["penetration_source"] == "geoms"
    sim_mm = 1000 * summary["max_penetration_m"]
    assert sim_mm > 3.0  # the body starts partly inside the tilted box
    assert abs(e["penetration_max_mm"] - sim_mm) < 0.1
    # frame by frame (frame 0's `penetration` is the first step's, as documented)
    from physcap_jax.mocap.bodyclip import motion_body

    low = geom_clearance(motion_body(m), m["body_pos"], m["body_quat"],
                         motion_environment(m)).min(1)
    np.testing.assert_allclose(np.maximum(-low, 0.0)[1:], m["penetration"][1:], atol=1e-4)
    # the same motion without the environment keys (an older file): z = 0, another figure
    old = {k: v for k, v in m.items() if k not in ("env_planes", "env_boxes")}
    save_motion(tmp_path / "old.npz", **old)
    z = evaluate_files(tmp_path / "old.npz", tmp_path / "old.npz")
    assert z["penetration_ground"] == "z=0"
    assert abs(z["penetration_max_mm"] - sim_mm) > 1.0
    assert z["mpjpe_mm"] == e["mpjpe_mm"] == 0.0


def test_streamed_body_run_equals_gathered_bit_for_bit(runs):
    d, a, b = runs
    ma = load_motion(d / "gathered" / "motion.npz")
    mb = load_motion(d / "streamed" / "motion.npz")
    assert sorted(ma) == sorted(mb)
    for k in ma:
        x, y = np.asarray(ma[k]), np.asarray(mb[k])
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), k
    assert a["max_penetration_m"] == b["max_penetration_m"]
    assert a["final_com"] == b["final_com"]
