"""Canonical joints and SPEC markers of every skeleton family; body-model markers; the
three markers per part of thesis eq. (5.18)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import get_body_model
from physcap_jax.mocap.load import load_clip
from physcap_jax.mocap.markers import (
    CANONICAL,
    MARKER_NAMES,
    body_markers,
    canonical_end_sites,
    canonical_joints,
    canonical_positions,
    clip_markers,
    part_marker_offsets,
    part_markers,
)

DATA = Path("/work/shared/data/mocap")
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="shared mocap data not present")
ONE_PER_FAMILY = ["cmu/02_01.bvh", "cmu/131_01.bvh", "sfu/0005_Walking001.bvh",
                  "mass/walk.bvh", "snu/wd2_WalkForwardNormal00.bvh", "cmu/11_01.amc"]
FAMILY = {"cmu/02_01.bvh": "cmu", "cmu/131_01.bvh": "cmu131",
          "sfu/0005_Walking001.bvh": "sfu", "mass/walk.bvh": "mass",
          "snu/wd2_WalkForwardNormal00.bvh": "snu", "cmu/11_01.amc": "asf"}


@pytest.fixture(scope="module")
def clips():
    return {n: load_clip(DATA / n) for n in ONE_PER_FAMILY}


def _seg(m, a, b):
    i, j = MARKER_NAMES.index(a), MARKER_NAMES.index(b)
    return np.linalg.norm(m[:, i] - m[:, j], axis=-1)


@pytest.mark.parametrize("name", ONE_PER_FAMILY)
def test_markers_are_anatomical(name, clips):
    """Limb segments between the markers are rigid, human-sized and left/right symmetric;
    left markers are on the left. A wrong table entry (a neighbour joint, a swapped side)
    fails one of these."""
    c = clips[name]
    assert c.skeleton == FAMILY[name]
    m = clip_markers(c)
    lengths = {}
    for seg, lo, hi in (("shoulder-elbow", 0.22, 0.40), ("elbow-wrist", 0.18, 0.35),
                        ("hip-knee", 0.33, 0.55), ("knee-ankle", 0.33, 0.55)):
        a, b = seg.split("-")
        for side in "lr":
            d = _seg(m, f"{side}_{a}", f"{side}_{b}")
            assert d.std() < 1e-3, (seg, side)  # rigid
            assert lo < d.mean() < hi, (seg, side, d.mean())
            lengths[seg, side] = d.mean()
        assert abs(lengths[seg, "l"] - lengths[seg, "r"]) < 0.03
    # left is left: the pelvis-frame lateral direction is the same for hips and shoulders
    hips = m[:, 9] - m[:, 12]
    shoulders = m[:, 3] - m[:, 6]
    assert np.mean(np.sum(hips * shoulders, -1) > 0) > 0.95
    # the performer's left is +y of the rest skeleton
    cj = canonical_joints(c)
    rest = c.offsets[cj["l_hip"]] - c.offsets[cj["r_hip"]]
    assert rest[1] > 0
    # thorax above pelvis, head above thorax along the trunk, over the whole clip
    up = m[:, 1] - m[:, 0]
    assert np.all(np.sum((m[:, 2] - m[:, 1]) * up, -1) > 0)
    # (cgspeed CMU: 0.22 m, its neck joint sits 11.7 cm low, see docs/mocap_io.md)
    assert 0.2 < np.linalg.norm(up, axis=-1).mean() < 0.7
    # shoulders are near the thorax marker (the base of the neck), hips near the pelvis
    assert np.linalg.norm(m[:, 3] - m[:, 1], axis=-1).mean() < 0.3
    assert np.linalg.norm(m[:, 9] - m[:, 0], axis=-1).mean() < 0.2


def test_canonical_tables_cover_families(clips):
    for name, c in clips.items():
        got = set(canonical_positions(c))
        missing = set(CANONICAL) - got
        if c.skeleton == "mass":
            # degenerate head/hand/toe end sites are left out on purpose
            assert missing == {"head_end", "l_hand_end", "r_hand_end", "l_toe_end",
                               "r_toe_end"}
        else:
            assert missing == set(), (name, missing)


def test_head_marker_is_midpoint_of_head_and_end_site(clips):
    c = clips["sfu/0005_Walking001.bvh"]
    m = clip_markers(c)
    head = c.positions[:, c.index("Head")]
    np.testing.assert_allclose(m[:, 2], 0.5 * (head + c.end_sites["Head"]))
    np.testing.assert_allclose(m[:, 1], c.positions[:, c.index("Neck")])
    np.testing.assert_allclose(m[:, 5], c.positions[:, c.index("LeftHand")])
    # MASS: degenerate head end site -> the head joint itself
    c = clips["mass/walk.bvh"]
    np.testing.assert_allclose(clip_markers(c)[:, 2], c.positions[:, c.index("Character1_Head")])
    assert "head_end" not in canonical_end_sites(c)


@pytest.fixture(scope="module", params=["vondrak18", "vondrak13"])
def random_states(request):
    body = get_body_model(request.param, height=1.8)
    kin = Kinematics(body)
    rng = np.random.default_rng(1)
    lim = body.joint_limits()
    T = 24  # the shapes of test_export: eager jax ops compiled there are reused
    q = np.zeros((T, body.ndof))
    q[:, :3] = rng.normal(0, 1, (T, 3))
    q[:, 3:6] = rng.uniform(-1, 1, (T, 3))
    q[:, 6:] = rng.uniform(lim[:, 0], lim[:, 1], (T, len(lim)))
    pos, quat = jax.vmap(kin.forward)(jnp.asarray(q, jnp.float32))
    return body, kin, np.asarray(pos, np.float64), np.asarray(quat, np.float64)


def test_body_markers_equal_kinematics_markers(random_states):
    body, kin, pos, quat = random_states
    ref = np.stack([np.asarray(kin.markers(jnp.asarray(p), jnp.asarray(q)))
                    for p, q in zip(pos, quat)])
    np.testing.assert_allclose(body_markers(body, pos, quat), ref, atol=1e-5)


def test_part_markers_eq_5_18(random_states):
    body, kin, pos, quat = random_states
    B = body.nbody
    pm = np.asarray(part_markers(body, pos, quat))
    assert pm.shape == (len(pos), B, 3, 3)
    # unbatched call
    assert np.asarray(part_markers(body, pos[0], quat[0])).shape == (B, 3, 3)
    off = part_marker_offsets(body)
    # three non-collinear markers per part
    for i in range(B):
        a, b, c = off[i]
        assert np.linalg.norm(np.cross(b - a, c - a)) > 1e-4
    # rigid: the triangle of each part keeps its shape in every pose
    def sides(x):
        return np.linalg.norm(x - np.roll(x, 1, axis=-2), axis=-1)
    np.testing.assert_allclose(sides(pm), np.broadcast_to(sides(off), pm.shape[:-1]),
                               atol=1e-5)
    # marker 0 of a child part is its joint centre: the same point seen from the parent
    for i, part in enumerate(body.parts[1:], 1):
        from physcap_jax.math.rotations import quat_to_mat_np

        p = part.parent
        anchor_in_parent = np.asarray(part.anchor) - np.asarray(body.parts[p].com)
        Rp = quat_to_mat_np(quat[:, p])
        from_parent = pos[:, p] + np.einsum("tij,j->ti", Rp, anchor_in_parent)
        np.testing.assert_allclose(pm[:, i, 0], from_parent, atol=1e-5)
    # the markers determine the pose: Kabsch on the triangle recovers the orientation
    for t in range(len(pos)):
        for i in range(B):
            X = off[i] - off[i].mean(0)
            Y = pm[t, i] - pm[t, i].mean(0)
            U, _, Vt = np.linalg.svd(Y.T @ X)
            D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
            R = U @ D @ Vt
            Rq = quat_to_mat_np(quat[t, i][None])[0]
            np.testing.assert_allclose(R, Rq, atol=1e-4)


def test_part_and_body_markers_jit_and_grad(random_states):
    body, kin, pos, quat = random_states
    f = jax.jit(lambda p, q: part_markers(body, p, q))
    np.testing.assert_allclose(np.asarray(f(jnp.asarray(pos[0]), jnp.asarray(quat[0]))),
                               np.asarray(part_markers(body, pos[0], quat[0])), atol=1e-5)
    g = jax.grad(lambda p, q: jnp.sum(part_markers(body, p, q) ** 2)
                 + jnp.sum(body_markers(body, p, q) ** 2))(jnp.asarray(pos[0]),
                                                           jnp.asarray(quat[0]))
    assert g.shape == pos[0].shape and bool(jnp.all(jnp.isfinite(g)))
