"""Synthetic captures (`physcap render`): exact silhouettes checked against projected
markers, the projected CoM and the soft rasterizer; the corruption model; resampling."""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.app import synth
from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import get_body_model
from physcap_jax.io.camera import Camera, save_cameras
from physcap_jax.io.capture import load_capture
from physcap_jax.io.motion import save_motion

HEIGHT = 1.8
T = 6


def _cams():
    return [Camera.look_at((4.0, -2.0, 1.2), (0.15, 0.0, 0.9), 160, 90, name="front"),
            Camera.look_at((-1.0, 4.0, 1.5), (0.15, 0.0, 0.9), 160, 90, name="side")]


@pytest.fixture(scope="module")
def motion(tmp_path_factory):
    """A 1.8 m vondrak18 in the stand pose walking along x and turning (via Kinematics)."""
    d = tmp_path_factory.mktemp("motion")
    body = get_body_model("vondrak18", HEIGHT)
    kin = Kinematics(body)
    q = np.repeat(np.asarray(kin.stand_pose(), np.float64)[None], T, 0)
    q[:, 0] += 0.06 * np.arange(T)
    q[:, 3] = 0.15 * np.arange(T)

    def fk(qi):
        x, r = kin.forward(qi)
        return x, r, kin.markers(x, r)

    pos, quat, joints = jax.jit(jax.vmap(fk))(jnp.asarray(q, jnp.float32))
    pos, quat, joints = (np.asarray(a, np.float64) for a in (pos, quat, joints))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    mass = np.array([p.mass for p in body.parts])
    com = np.einsum("b,tbi->ti", mass, pos) / mass.sum()
    save_motion(d / "motion.npz", fps=30.0, body_model="vondrak18", joints=joints, q=q,
                body_pos=pos, body_quat=quat, contact=np.zeros(pos.shape[:2], bool), com=com)
    save_cameras(d / "cameras.json", _cams())
    return d, body, pos, quat, joints, com


def test_height_is_recovered_from_the_motion(motion):
    d, body, *_ = motion
    mo = synth.load_render_motion(d / "motion.npz")
    assert mo["body"].height == pytest.approx(HEIGHT, abs=1e-3)


def test_parts_that_do_not_meet_at_their_joints_are_rejected(motion, tmp_path):
    """A motion whose hand drifted 8 cm off the forearm is not a vondrak18 motion."""
    d, body, pos, quat, joints, com = motion
    q = np.load(d / "motion.npz")["q"]
    bad = pos.copy()
    bad[:, body.part_names.index("l_hand")] += [0.0, 0.08, 0.0]
    save_motion(tmp_path / "m.npz", fps=30.0, body_model="vondrak18", joints=joints, q=q,
                body_pos=bad, body_quat=quat, contact=np.zeros(pos.shape[:2], bool), com=com)
    with pytest.raises(ValueError, match=r"m\.npz: body_pos/body_quat: joints of the "
                                         r"vondrak18 model are 8 cm apart"):
        synth.load_render_motion(tmp_path / "m.npz")


def test_masks_agree_with_markers_com_and_rasterizer(motion):
    d, body, pos, quat, joints, com = motion
    cams = _cams()
    masks = synth.render_masks(body, pos, quat, cams)
    assert masks.shape == (2, T, 90, 160) and masks.dtype == np.uint8
    from physcap_jax.vision.raster import Rasterizer

    ras = Rasterizer(body)
    from physcap_jax.vision.camera import stack_cameras

    hard = np.asarray(ras(jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32),
                          stack_cameras(cams), hard=True))  # (T, V, H, W)
    for v, cam in enumerate(cams):
        for t in range(T):
            m = masks[v, t] > 0
            assert 200 < m.sum() < 3000
            # every marker (joint centres inside the limbs) projects inside the silhouette
            uv = synth._project_np(cam, joints[t])
            ui, vi = np.round(uv).astype(int).T
            assert np.all(m[vi, ui]), (v, t)
            # the silhouette centroid lies near the projected centre of mass
            ys, xs = np.nonzero(m)
            c_uv = synth._project_np(cam, com[t][None])[0]
            assert np.hypot(xs.mean() - c_uv[0], ys.mean() - c_uv[1]) < 4.0
            # an independent renderer (2-D signed distances) gives the same silhouette
            h = hard[t, v] > 0
            assert (m & h).sum() / (m | h).sum() > 0.9


def test_corruption_identity_monotone_deterministic(motion):
    d, body, pos, quat, *_ = motion
    clean = synth.render_masks(body, pos, quat, _cams())
    assert np.array_equal(synth.corrupt_masks(clean, 0.0, seed=3), clean)
    ious = []
    for s in (0.0, 0.25, 0.5, 0.75, 1.0):
        c = synth.corrupt_masks(clean, s, seed=1)
        inter = np.logical_and(c, clean).sum()
        ious.append(inter / np.logical_or(c, clean).sum())
    assert ious[0] == 1.0
    assert all(a > b for a, b in zip(ious, ious[1:])), ious
    assert ious[-1] < 0.7 and ious[1] > 0.85, ious  # measured ~0.55 and ~0.93
    a = synth.corrupt_masks(clean, 0.6, seed=7)
    assert np.array_equal(a, synth.corrupt_masks(clean, 0.6, seed=7))
    assert not np.array_equal(a, synth.corrupt_masks(clean, 0.6, seed=8))
    assert a.dtype == np.uint8 and set(np.unique(a)) <= {0, 1}
    with pytest.raises(ValueError, match="severity"):
        synth.corrupt_masks(clean, 1.5)


def test_resample_by_time():
    Tn = 5
    pos = np.zeros((Tn, 2, 3))
    pos[:, :, 0] = np.arange(Tn)[:, None]  # x = frame index at 10 fps -> x = 10 t
    ang = 0.2 * np.arange(Tn)
    quat = np.zeros((Tn, 2, 4))
    quat[:, :, 0] = np.cos(ang / 2)[:, None]
    quat[:, :, 3] = np.sin(ang / 2)[:, None]
    joints = np.repeat(pos[:, :1], 15, axis=1)
    p, q, j = synth.resample_motion(10.0, 25.0, pos, quat, joints)
    n = int(np.floor(0.4 * 25)) + 1
    assert p.shape == (n, 2, 3) and q.shape == (n, 2, 4) and j.shape == (n, 15, 3)
    t = np.arange(n) / 25.0
    np.testing.assert_allclose(p[:, 0, 0], 10 * t, atol=1e-12)
    # slerp of a constant-rate rotation about z is exact: angle 2 rad/s
    np.testing.assert_allclose(2 * np.arctan2(q[:, 0, 3], q[:, 0, 0]), 2.0 * t, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)


def _run(argv):
    p = argparse.ArgumentParser(prog="physcap")
    sub = p.add_subparsers(dest="command", required=True)
    from physcap_jax.cli.vision_data import register

    register(sub, argparse.RawDescriptionHelpFormatter)
    args = p.parse_args(argv)
    try:
        return 0, args.handler(args)
    except (ValueError, FileNotFoundError) as e:
        return 2, str(e)


def test_render_command_capture(motion, tmp_path):
    d, body, pos, quat, joints, _ = motion
    out = tmp_path / "cap"
    rc, msg = _run(["render", str(d / "motion.npz"), "--camera", str(d / "cameras.json"),
                    "--out", str(out), "--fps", "60", "--corrupt", "0.3", "--seed", "2",
                    "--no-progress"])
    assert rc == 0, msg
    c = load_capture(out)
    Tn = 2 * T - 1
    assert c.masks.shape == (2, Tn, 90, 160) and c.fps == 60.0 and c.truth_fps == 60.0
    np.testing.assert_allclose(c.truth_joints[::2], joints, atol=1e-9)
    np.testing.assert_allclose(c.init_joints, joints[0], atol=1e-9)
    # the even frames at 60 fps are the 30 fps poses: corrupted versions of their masks
    clean = synth.render_masks(body, pos, quat, _cams())
    iou = (c.masks[:, ::2] & clean).sum() / (c.masks[:, ::2] | clean).sum()
    assert 0.6 < iou < 0.99, iou
    assert (out / "preview.mp4").stat().st_size > 1000
    # deterministic: the same command gives the same masks
    rc, _ = _run(["render", str(d / "motion.npz"), "--camera", str(d / "cameras.json"),
                  "--out", str(tmp_path / "cap2"), "--fps", "60", "--corrupt", "0.3",
                  "--seed", "2", "--no-progress", "--no-preview"])
    assert rc == 0
    np.testing.assert_array_equal(load_capture(tmp_path / "cap2").masks, c.masks)


def test_render_bad_input(motion, tmp_path):
    d, *_ = motion
    out = tmp_path / "cap"
    rc, msg = _run(["render", str(tmp_path / "nope.npz"), "--camera", str(d / "cameras.json"),
                    "--out", str(out)])
    assert rc == 2 and "nope.npz" in msg
    cams = [Camera.look_at((4, 0, 1), (0, 0, 1), 160, 90), Camera.look_at((4, 0, 1), (0, 0, 1),
                                                                            80, 45)]
    save_cameras(tmp_path / "mixed.json", cams)
    rc, msg = _run(["render", str(d / "motion.npz"), "--camera", str(tmp_path / "mixed.json"),
                    "--out", str(out)])
    assert rc == 2 and "one image size" in msg
    rc, msg = _run(["render", str(tmp_path / "clip.bvh"), "--camera", str(d / "cameras.json"),
                    "--out", str(out)])
    assert rc == 2 and "clip.bvh" in msg
    assert not out.exists()


BVH = "/work/shared/data/mocap/cmu/02_01.bvh"


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").path.isfile(BVH), reason="CMU clip not available")
def test_render_bvh_clip_through_retargeting(motion, tmp_path):
    """A CMU BVH clip is retargeted to vondrak18 and rendered (~1-2 min: IK compile)."""
    from physcap_jax.mocap.load import load_clip
    from physcap_jax.mocap.markers import clip_markers

    d, *_ = motion
    out = tmp_path / "cap"
    rc, msg = _run(["render", BVH, "--camera", str(d / "cameras.json"), "--out", str(out),
                    "--fps", "10", "--no-progress", "--no-preview"])
    assert rc == 0, msg
    c = load_capture(out)
    clip = load_clip(BVH)
    ref = np.asarray(clip_markers(clip))
    n = c.truth_joints.shape[0]
    assert n == int(np.floor((len(ref) - 1) / clip.fps * 10 + 1e-9)) + 1
    idx = np.round(np.arange(n) * clip.fps / 10).astype(int)
    err = np.linalg.norm(c.truth_joints - ref[idx], axis=-1)
    assert err.mean() < 0.03  # retargeting error, m
    assert c.masks.sum(axis=(2, 3)).min() > 0  # the body is in view in every frame
