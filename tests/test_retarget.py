"""Retargeting: synthetic round trips through our own FK, real CMU/SFU walks, the CLI."""

import argparse
import os

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body import scaling as S
from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import MARKER_NAMES, get_body_model
from physcap_jax.math.rotations import mat_to_quat_np, quat_to_mat
from physcap_jax.mocap import retarget as R

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "mocap")
CMU = os.path.join(DATA, "cmu", "02_01.bvh")
SFU = os.path.join(DATA, "sfu", "0005_Walking001.bvh")
needs_data = pytest.mark.skipif(not (os.path.isfile(CMU) and os.path.isfile(SFU)),
                                reason="shared mocap data not available")


def _trajectory(body, T=24, fps=30.0, seed=0):
    """Smooth random poses inside the joint limits (shrunk to 60 % of each range)."""
    rng = np.random.default_rng(seed)
    lim = body.joint_limits()
    c, h = 0.5 * (lim[:, 0] + lim[:, 1]), 0.3 * (lim[:, 1] - lim[:, 0])
    t = np.arange(T) / fps
    ph = rng.uniform(0, 2 * np.pi, len(c))
    fr = rng.uniform(0.2, 1.0, len(c))
    q = np.zeros((T, body.ndof))
    q[:, 6:] = c + h * np.sin(2 * np.pi * fr * t[:, None] + ph)
    q[:, 0:3] = [1.0, -0.5, 1.0] + np.outer(t, [0.8, 0.3, 0.0])
    q[:, 3] = 0.7 + 0.6 * t
    q[:, 4] = 0.1 * np.sin(3 * t)
    q[:, 5] = -0.1
    return q


def _synthetic(body, q):
    """Our FK -> named points (canonical names), markers and part orientations."""
    xp, mats = Kinematics(body).forward_np(q)  # checked against Kinematics.forward below
    com = np.array([p.com for p in body.parts])
    pts = {n: xp[:, pi] + np.einsum("tij,j->ti", mats[:, pi], w - com[pi])
           for n, (pi, w) in S.rest_points(body).items()}
    markers = np.stack([pts[n] for n in MARKER_NAMES], 1)
    return pts, markers, mats


def test_forward_np_matches_kinematics(synthetic):
    body, q, _, markers, mats = synthetic
    kin = Kinematics(body)
    xp, xq = kin.forward(jnp.asarray(q[3], jnp.float32))
    np.testing.assert_allclose(kin.forward_np(q[3:4])[0][0], np.asarray(xp), atol=1e-5)
    np.testing.assert_allclose(mats[3], np.asarray(quat_to_mat(xq)), atol=1e-5)
    np.testing.assert_allclose(markers[3], np.asarray(kin.markers(xp, xq)), atol=1e-5)


@pytest.fixture(scope="module")
def synthetic():
    body = get_body_model("vondrak18")
    q = _trajectory(body)
    return (body, q) + _synthetic(body, q)


def test_round_trip_with_orientations(synthetic):
    body, q, pts, markers, mats = synthetic
    res = R.retarget_points("vondrak18", pts, markers, 30.0, scale="none", calibrate=False,
                            rotations=mats, rot_weight=np.ones(body.nbody))
    assert res.marker_error.max() < 1e-3
    err = np.abs(res.q - q)
    assert err[:, :3].max() < 2e-3  # root position (m)
    assert err[:, 3:].max() < 0.02  # every angle (rad), root rotation included


def test_round_trip_positions_only(synthetic):
    body, q, pts, markers, _ = synthetic
    res = R.retarget_points("vondrak18", pts, markers, 30.0, scale="none", calibrate=False)
    assert res.marker_error.max() < 1e-3
    # what the points determine: knee and elbow angles, the hips' flexion difference (the
    # pelvis tilt about the hip line trades off against the spine and both hips alike; hand,
    # head and foot twists are unobservable from positions)
    dn = body.dof_names()
    hinge = [dn.index(n) for n in ("l_elbow_y", "r_elbow_y", "l_knee_y", "r_knee_y")]
    assert np.abs(res.q[:, hinge] - q[:, hinge]).max() < 0.01
    lh, rh = dn.index("l_hip_y"), dn.index("r_hip_y")
    diff = (res.q[:, lh] - res.q[:, rh]) - (q[:, lh] - q[:, rh])
    assert np.abs(diff).max() < 0.01
    # output in the input's world frame, body states consistent with q
    np.testing.assert_allclose(res.body_pos[:, 0], res.q[:, 0:3], atol=1e-6)
    assert res.contact.shape == (len(q), body.nbody)


def test_scaling_to_bone_lengths():
    ref = get_body_model("vondrak18")
    # a subject with other proportions: our model stretched per segment
    want = np.ones((ref.nbody, 3))
    for s in ("l", "r"):
        want[ref.part_index(f"{s}_thigh"), 2] = 1.1
        want[ref.part_index(f"{s}_shin"), 2] = 0.9
        want[ref.part_index(f"{s}_upper_arm"), 2] = 1.15
    want[ref.part_index("thorax"), 1] = 1.2
    subject = S.scale_segments(ref.scaled(1.62), want)
    pts = {n: w[None] for n, (_, w) in S.rest_points(subject).items()}
    lengths = S.bone_lengths(pts)
    h = S.estimate_height(pts, "vondrak18")
    assert 1.5 < h < 1.75
    fitted = S.scale_segments(ref.scaled(h), S.segment_scales(ref.scaled(h), lengths))
    got = S.bone_lengths({n: w[None] for n, (_, w) in S.rest_points(fitted).items()})
    for key in ("l_thigh", "r_shin", "l_upper_arm", "l_forearm", "shoulder_width", "hip_width",
                "trunk"):
        assert got[key] == pytest.approx(lengths[key], rel=1e-6), key
    # uniform scaling: the height estimate of a scaled model is its height
    pts2 = {n: w[None] for n, (_, w) in S.rest_points(ref.scaled(1.9)).items()}
    assert S.estimate_height(pts2) == pytest.approx(1.9, rel=1e-9)


def test_pose_velocity_central_differences():
    fps = 100.0
    t = np.arange(50) / fps
    q = np.zeros((50, 7))
    q[:, 0] = np.sin(t)
    q[:, 3] = 0.8 * t  # yaw rate 0.8 rad/s about world z
    q[:, 6] = t ** 2
    qd = R.pose_velocity(q, fps)
    np.testing.assert_allclose(qd[1:-1, 0], np.cos(t[1:-1]), atol=1e-4)
    np.testing.assert_allclose(qd[:, 5], 0.8, atol=1e-9)  # world angular velocity (z)
    np.testing.assert_allclose(qd[:, 3:5], 0.0, atol=1e-9)
    np.testing.assert_allclose(qd[1:-1, 6], 2 * t[1:-1], atol=1e-9)
    # pitched body yawing: angular velocity stays about world z, not the body axis
    q[:, 4] = 0.5
    qd = R.pose_velocity(q, fps)
    np.testing.assert_allclose(qd[:, 3:6], [[0.0, 0.0, 0.8]] * 50, atol=1e-6)


def test_contacts_standing():
    body = get_body_model("vondrak18")
    kin = Kinematics(body)
    q = np.zeros((5, body.ndof))
    q[:, 0:3] = kin.rest_com[0]
    pos, mats = kin.forward_np(q)
    quat = mat_to_quat_np(mats)
    c = R.contacts(body, pos, quat, 30.0)
    feet = [body.part_index(n) for n in ("l_foot", "r_foot", "l_toes", "r_toes")]
    assert c[:, feet].all() and c.sum() == 5 * len(feet)
    # lifted by 10 cm: nothing touches
    pos[:, :, 2] += 0.1
    assert not R.contacts(body, pos, quat, 30.0).any()


@needs_data
@pytest.mark.parametrize("path", [CMU, SFU], ids=["cmu_02_01", "sfu_walking"])
def test_real_walk_excerpt_meets_goal(path):
    from physcap_jax.mocap.load import load_clip

    clip = load_clip(path).frames(0, 48)
    res = R.retarget_clip(clip, "vondrak18")
    err = res.marker_error
    assert err.mean() < 0.01  # issue goal 2 cm; measured ~2 mm
    assert np.percentile(err, 95) < 0.02
    # in the clip's own world frame: our pelvis marker sits on the clip's Hips
    np.testing.assert_allclose(res.joints[:, 0], res.target[:, 0], atol=0.01)
    assert 1.4 < res.body.height < 1.9


@needs_data
def test_cli_handler_and_errors(tmp_path):
    from physcap_jax.cli.main import main
    from physcap_jax.cli.retarget import register
    from physcap_jax.io.motion import load_motion

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    register(sub, argparse.HelpFormatter)
    args = p.parse_args(["retarget", SFU, "--out", str(tmp_path / "a"), "--frames", "24",
                         "--fps", "60", "--no-progress"])
    summary = args.handler(args)
    assert "marker error mean" in summary and "\n" not in summary
    m = load_motion(tmp_path / "a" / "motion.npz")
    assert m["fps"] == 60.0 and m["body_model"] == "vondrak18"
    assert m["joints"].shape == (12, 15, 3) and m["q"].shape == (12, 43)
    assert m["qdot"].shape == (12, 43) and m["contact"].shape == (12, 18)
    assert float(m["marker_error_mean_m"]) < 0.01
    # bad input through the real CLI: exit 2, nothing written
    out = tmp_path / "b"
    assert main(["retarget", str(tmp_path / "missing.bvh"), "--out", str(out)]) == 2
    assert not out.exists()
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n")
    assert main(["retarget", str(bad), "--out", str(out)]) == 2
    assert not (out / "motion.npz").exists()


def test_marker_names_order():
    assert R.MARKER_NAMES == MARKER_NAMES


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("body", ["vondrak18", "vondrak13"])
@pytest.mark.parametrize("path", [CMU, SFU], ids=["cmu_02_01", "sfu_walking"])
def test_full_walks_meet_goal(path, body):
    from physcap_jax.mocap.load import load_clip

    res = R.retarget_clip(load_clip(path), body)
    assert res.marker_error.mean() < 0.02  # the goal: 2 cm mean


@pytest.mark.slow
def test_round_trip_vondrak13():
    body = get_body_model("vondrak13")
    q = _trajectory(body, seed=1)
    pts, markers, mats = _synthetic(body, q)
    res = R.retarget_points("vondrak13", pts, markers, 30.0, scale="none", calibrate=False,
                            rotations=mats, rot_weight=np.ones(body.nbody))
    assert res.marker_error.max() < 1e-3
    assert np.abs(res.q[:, 3:] - q[:, 3:]).max() < 0.02


def test_resample_halves_the_rate(synthetic):
    body, q, _, markers, _ = synthetic
    pos, quat, joints = R._states(body, q)
    res = R.RetargetResult(body, 30.0, q, R.pose_velocity(q, 30.0), joints, markers, pos, quat,
                           pos[:, 0], np.zeros(pos.shape[:2], bool), np.ones((body.nbody, 3)))
    half = R.resample(res, 15.0)
    np.testing.assert_allclose(half.q, q[::2], atol=1e-12)
    np.testing.assert_allclose(half.joints, joints[::2], atol=1e-9)
    np.testing.assert_allclose(half.target, markers[::2], atol=1e-12)
    assert half.fps == 15.0 and half.qdot.shape == half.q.shape
    mid = R.resample(res, 60.0)  # in-between frames: linear in q
    np.testing.assert_allclose(mid.q[1], 0.5 * (q[0] + q[1]), atol=1e-12)
    with pytest.raises(ValueError):
        R.resample(res, 0.0)
