"""physcap export: BVH and GLB round trips of body-model motions, mp4, bad input."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.app.export import accessor_array, read_glb
from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import get_body_model
from physcap_jax.cli.main import main
from physcap_jax.io.motion import load_motion, save_motion
from physcap_jax.mocap.bodyclip import clip_body_states, infer_height, joint_positions
from physcap_jax.mocap.bvh import parse_bvh, read_bvh
from physcap_jax.mocap.markers import clip_markers


@functools.lru_cache(maxsize=8)
def _random_states(name: str, T: int, height: float, seed: int):
    body = get_body_model(name, height=height)
    kin = Kinematics(body)
    rng = np.random.default_rng(seed)
    lim = body.joint_limits()
    q = np.zeros((T, body.ndof))
    q[:, 0:3] = rng.uniform([-1, -1, 0.8], [1, 1, 1.2], (T, 3))
    q[:, 3:6] = rng.uniform(-np.pi, np.pi, (T, 3)) * [1, 0.4, 0.4]
    q[:, 6:] = rng.uniform(lim[:, 0], lim[:, 1], (T, len(lim)))
    # eager vmap (no jit): a few hundred op dispatches, no compile time
    pos, quat = jax.vmap(kin.forward)(jnp.asarray(q, jnp.float32))
    markers = jax.vmap(kin.markers)(pos, quat)
    pos, quat = np.asarray(pos, np.float64), np.asarray(quat, np.float64)
    return q, pos, quat / np.linalg.norm(quat, axis=-1, keepdims=True), np.asarray(markers,
                                                                                  np.float64)


def random_motion(name: str, T: int = 24, fps: float = 30.0, height: float = 1.75,
                  seed: int = 0) -> dict:
    """A motion.npz dict of random poses within the joint limits (body states from FK)."""
    q, pos, quat, markers = (a.copy() for a in _random_states(name, T, height, seed))
    return {"fps": fps, "body_model": name, "joints": markers, "q": q, "body_pos": pos,
            "body_quat": quat, "contact": np.zeros(pos.shape[:2], bool), "com": pos.mean(1)}


@pytest.fixture(scope="module", params=["vondrak18", "vondrak13"])
def motion_file(request, tmp_path_factory):
    m = random_motion(request.param, height=1.62 if request.param == "vondrak13" else 1.75)
    p = tmp_path_factory.mktemp("exp") / f"{request.param}.npz"
    save_motion(p, **m)
    return p, load_motion(p)


def test_bvh_round_trip_joint_positions(motion_file, tmp_path, capsys):
    p, m = motion_file
    out = tmp_path / "m.bvh"
    assert main(["export", str(p), "--bvh", str(out)]) == 0
    assert "export:" in capsys.readouterr().out
    body = get_body_model(m["body_model"])
    clip = read_bvh(out)
    assert clip.skeleton == "ours" and clip.unit == 0.01 and clip.fps == 30.0
    h = infer_height(body, m["body_pos"], m["body_quat"])
    ref = joint_positions(get_body_model(m["body_model"], height=h), m["body_pos"],
                          m["body_quat"])
    err = 1000 * np.linalg.norm(clip.positions - ref, axis=-1)
    assert err.max() < 1.0, err.max()
    # the markers and part states come back too
    assert 1000 * np.abs(clip_markers(clip) - m["joints"]).max() < 1.0
    b2, xpos, xquat = clip_body_states(clip)
    assert b2.height == pytest.approx(h, abs=1e-4)
    assert 1000 * np.abs(xpos - m["body_pos"]).max() < 1.0
    dots = np.abs(np.sum(xquat * m["body_quat"], -1))
    assert dots.min() > 1 - 1e-8
    # standard syntax: root 6 channels, others 3, one End Site per leaf part
    data = parse_bvh(out)
    assert len(data.channels[0]) == 6 and all(len(c) == 3 for c in data.channels[1:])
    n_leaves = sum(1 for i in range(len(body.parts)) if i not in [q.parent for q in body.parts])
    assert len(data.end_parents) == n_leaves
    text = out.read_text()
    assert text.startswith("HIERARCHY\nROOT pelvis\n{") and "\nMOTION\nFrames: 24\n" in text


def test_height_inferred_exactly():
    m = random_motion("vondrak13", height=1.62)
    assert infer_height(get_body_model("vondrak13"), m["body_pos"], m["body_quat"]) == \
        pytest.approx(1.62, abs=1e-4)


def test_glb_animation_matches_body_states(motion_file, tmp_path):
    import trimesh

    p, m = motion_file
    out = tmp_path / "m.glb"
    assert main(["export", str(p), "--glb", str(out)]) == 0
    gltf, binary = read_glb(out)
    B = m["body_pos"].shape[1]
    T = m["body_pos"].shape[0]
    assert gltf["asset"]["version"] == "2.0"
    assert len(gltf["nodes"]) == B + 1
    assert gltf["nodes"][0]["children"] == list(range(1, B + 1))
    anim = gltf["animations"][0]
    assert len(anim["samplers"]) == len(anim["channels"]) == 2 * B
    for v in gltf["bufferViews"]:
        assert v["byteOffset"] % 4 == 0
    t = accessor_array(gltf, binary, anim["samplers"][0]["input"])
    acc_t = gltf["accessors"][anim["samplers"][0]["input"]]
    assert acc_t["min"][0] == 0.0 and acc_t["max"][0] == pytest.approx((T - 1) / 30.0)
    np.testing.assert_allclose(t, np.arange(T) / 30.0, atol=1e-6)
    names = [n["name"] for n in gltf["nodes"][1:]]
    assert names == list(get_body_model(m["body_model"]).part_names)
    for ch in anim["channels"]:
        i = ch["target"]["node"] - 1
        vals = accessor_array(gltf, binary, anim["samplers"][ch["sampler"]]["output"])
        if ch["target"]["path"] == "translation":
            np.testing.assert_allclose(vals, m["body_pos"][:, i], atol=1e-6)
        else:
            np.testing.assert_allclose(vals, m["body_quat"][:, i][:, [1, 2, 3, 0]], atol=1e-6)
    # a generic glTF reader accepts it; the rest pose stands y-up with every part's mesh
    scene = trimesh.load(out)
    assert len(scene.geometry) == B


def test_mp4(tmp_path):
    import cv2

    m = random_motion("vondrak18", fps=120.0)
    p = tmp_path / "m.npz"
    save_motion(p, **m)
    out = tmp_path / "v.mp4"
    assert main(["export", str(p), "--mp4", str(out)]) == 0
    cap = cv2.VideoCapture(str(out))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    assert n == 12 and fps == pytest.approx(60.0)  # 120 fps -> every 2nd frame


def test_bad_input_exit_2_nothing_written(tmp_path, capsys):
    m = random_motion("vondrak18")
    p = tmp_path / "m.npz"
    save_motion(p, **m)
    out = tmp_path / "out"
    assert main(["export", str(p)]) == 2
    assert "nothing to write" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing.npz"), "--bvh", str(out / "a.bvh")]) == 2
    assert main(["export", str(p), "--bvh", str(out / "a.glb")]) == 2
    # parts that are not assembled (scrambled positions) have no consistent height
    bad = dict(m, body_pos=np.random.default_rng(1).normal(size=m["body_pos"].shape) * 5)
    q = tmp_path / "bad.npz"
    save_motion(q, **bad)
    assert main(["export", str(q), "--bvh", str(out / "a.bvh"), "--glb",
                 str(out / "a.glb")]) == 2
    err = capsys.readouterr().err
    assert "bad.npz" in err and err.count("\n") == 3
    nobody = dict(m, body_model="none")
    q2 = tmp_path / "none.npz"
    np.savez(q2, **nobody)
    assert main(["export", str(q2), "--out", str(out)]) == 2
    assert not out.exists()


def test_bvh_of_drifting_joints(tmp_path):
    """A simulation's joints drift apart a little: default BVH keeps every joint within
    0.5 mm (position channels where needed); --bvh-rigid writes a rigid skeleton."""
    m = random_motion("vondrak18")
    rng = np.random.default_rng(3)
    m["body_pos"] = m["body_pos"] + rng.normal(0, 0.003, m["body_pos"].shape)
    p = tmp_path / "drift.npz"
    save_motion(p, **m)
    body = get_body_model("vondrak18", height=infer_height(get_body_model("vondrak18"),
                                                           m["body_pos"], m["body_quat"]))
    ref = joint_positions(body, m["body_pos"], m["body_quat"])
    errs = {}
    for flag in ([], ["--bvh-rigid"]):
        out = tmp_path / f"d{len(flag)}.bvh"
        assert main(["export", str(p), "--bvh", str(out)] + flag) == 0
        errs[bool(flag)] = 1000 * np.linalg.norm(read_bvh(out).positions - ref, axis=-1).max()
        six = sum(len(c) == 6 for c in parse_bvh(out).channels[1:])
        assert (six == 0) == bool(flag)
    assert errs[False] < 0.5
    assert errs[True] > 3.0


def test_bvh_round_trip_segment_scaled_body(tmp_path):
    """A `physcap retarget`-style motion (height + per-part body_scale) re-imports with its
    own segment lengths: part states and markers within 1 mm."""
    from physcap_jax.body.scaling import scale_segments

    base = get_body_model("vondrak18", height=1.6)
    rng = np.random.default_rng(5)
    scales = rng.uniform(0.85, 1.2, (base.nbody, 3))
    body = scale_segments(base, scales)
    kin = Kinematics(body)
    q = np.asarray(_random_states("vondrak18", 24, 1.75, 0)[0])
    pos, quat = jax.vmap(kin.forward)(jnp.asarray(q, jnp.float32))
    markers = np.asarray(jax.vmap(kin.markers)(pos, quat), np.float64)
    pos, quat = np.asarray(pos, np.float64), np.asarray(quat, np.float64)
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    m = {"fps": 30.0, "body_model": "vondrak18", "joints": markers, "q": q, "body_pos": pos,
         "body_quat": quat, "contact": np.zeros(pos.shape[:2], bool), "com": pos.mean(1),
         "height": 1.6, "body_scale": scales}
    p = tmp_path / "seg.npz"
    save_motion(p, **m)
    out = tmp_path / "seg.bvh"
    assert main(["export", str(p), "--bvh", str(out)]) == 0
    clip = read_bvh(out)
    ref = joint_positions(body, pos, quat)
    assert 1000 * np.linalg.norm(clip.positions - ref, axis=-1).max() < 1.0
    b2, xpos, _ = clip_body_states(clip)
    assert 1000 * np.abs(xpos - pos).max() < 1.0
    assert 1000 * np.abs(clip_markers(clip) - markers).max() < 1.0
    # a uniform-height reading of the same motion would be centimetres off
    uni = joint_positions(get_body_model("vondrak18", height=1.6), pos, quat)
    assert 1000 * np.linalg.norm(uni - ref, axis=-1).max() > 20


# --------------------------------------------------------------------------- mp4 view


def _walk_motion(T: int = 20, distance: float = 4.0) -> dict:
    """One random pose carried ``distance`` metres along x over T frames at 30 fps."""
    m = random_motion("vondrak18", T=1)
    shift = np.zeros((T, 1, 3))
    shift[:, 0, 0] = np.linspace(0.0, distance, T)
    pos = m["body_pos"] - m["body_pos"][0, 0] * [1, 1, 0] + shift  # pelvis over the origin
    return dict(m, joints=np.repeat(m["joints"], T, 0) + shift - m["body_pos"][0, 0] * [1, 1, 0],
                q=np.repeat(m["q"], T, 0), body_pos=pos,
                body_quat=np.repeat(m["body_quat"], T, 0),
                contact=np.zeros((T, pos.shape[1]), bool), com=pos.mean(1))


def _video(path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def _saturated(frame) -> int:
    """Pixels of the body's palette colours (the ground, grid, background and static
    boxes are all nearly grey)."""
    import cv2

    return int((cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)[..., 1] > 100).sum())


def test_mp4_camera_follows_the_walk(tmp_path, capsys):
    p = tmp_path / "walk.npz"
    save_motion(p, **_walk_motion())
    seen = {}
    for mode in ("follow", "fixed"):
        out = tmp_path / f"{mode}.mp4"
        args = ["export", str(p), "--mp4", str(out), "--no-progress"]
        assert main(args + (["--camera", "fixed"] if mode == "fixed" else [])) == 0
        assert f"{mode} camera, world of none (ground plane only)" in capsys.readouterr().out
        frames = _video(out)
        assert len(frames) == 20 and frames[0].shape == (360, 640, 3)
        seen[mode] = [_saturated(f) for f in frames]
    assert seen["fixed"][0] > 500 and seen["fixed"][-1] < 0.02 * seen["fixed"][0]  # left it
    assert min(seen["follow"]) > 500  # in view throughout


def test_mp4_draws_the_world_of_a_scene(tmp_path, capsys):
    m = _walk_motion(T=6, distance=0.3)
    ball = {"shape": "sphere", "size": [0.25], "pos": [0.5, -0.8, 0.25]}
    m["objects_pos"] = np.tile([[0.5, -0.8, 0.25]], (6, 1, 1))
    m["objects_quat"] = np.tile([[1.0, 0, 0, 0]], (6, 1, 1))
    p = tmp_path / "run" / "motion.npz"
    p.parent.mkdir()
    save_motion(p, **m)
    box = {"center": [0.6, 0.9, 0.4], "size": [0.8, 0.8, 0.8]}
    env = tmp_path / "env.yaml"
    env.write_text(f"environment:\n  boxes: [{box}]\nobjects: [{ball}]\n")
    scene = tmp_path / "scene.yaml"
    scene.write_text(f"duration: 1.0\nenvironment:\n  boxes: [{box}]\nobjects: [{ball}]\n")
    videos = {}
    for name, extra in (("plain", []), ("env", ["--scene", str(env)]),
                        ("scene", ["--scene", str(scene)])):
        out = tmp_path / f"{name}.mp4"
        assert main(["export", str(p), "--mp4", str(out), "--no-progress"] + extra) == 0
        msg = capsys.readouterr().out
        assert ("ground plane only" in msg) == (name == "plain")
        videos[name] = _video(out)[0].astype(int)
    # the same world either way; the box and ball change many pixels of the plain view
    assert np.abs(videos["env"] - videos["scene"]).max() <= 2
    changed = (np.abs(videos["env"] - videos["plain"]).max(-1) > 30).sum()
    assert changed > 3000, changed
    # a motion that holds its static environment (as simulate writes it) draws it itself
    boxes_only = tmp_path / "boxes.yaml"
    boxes_only.write_text(f"environment:\n  boxes: [{box}]\n")
    own = tmp_path / "own" / "motion.npz"
    own.parent.mkdir()
    save_motion(own, **m, env_planes=np.array([[0.0, 0.0, 1.0, 0.0]]),
                env_boxes=np.array([box["center"] + box["size"] + [0.0, 0.0, 0.0]]))
    frames = {}
    for name, argv in (("own", [str(own)]), ("file", [str(p), "--scene", str(boxes_only)])):
        out = tmp_path / f"{name}.mp4"
        assert main(["export", *argv, "--mp4", str(out), "--no-progress"]) == 0
        msg = capsys.readouterr().out
        assert ("world of the motion (env_planes, env_boxes)" in msg) == (name == "own")
        frames[name] = _video(out)[0].astype(int)
    assert np.abs(frames["own"] - frames["file"]).max() <= 2
    assert (np.abs(frames["own"] - videos["plain"]).max(-1) > 30).sum() > 2000
    # a scene.yaml beside the motion is used by default
    (p.parent / "scene.yaml").write_text(scene.read_text())
    out = tmp_path / "beside.mp4"
    assert main(["export", str(p), "--mp4", str(out), "--no-progress"]) == 0
    assert "world of " + str(p.parent / "scene.yaml") in capsys.readouterr().out
    assert np.abs(_video(out)[0].astype(int) - videos["scene"]).max() <= 2


def test_mp4_bad_world_exit_2_nothing_written(tmp_path, capsys):
    m = _walk_motion(T=4, distance=0.2)
    p = tmp_path / "m.npz"
    save_motion(p, **m)
    out = tmp_path / "o" / "v.mp4"
    assert main(["export", str(p), "--mp4", str(out), "--scene",
                 str(tmp_path / "none.yaml")]) == 2
    assert "--scene" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("environment:\n  boxes: [{center: [0, 0, 0]}]\n")
    assert main(["export", str(p), "--mp4", str(out), "--scene", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.yaml" in err and "size" in err
    two = tmp_path / "two.yaml"
    two.write_text("objects: [{shape: sphere}, {shape: sphere}]\n")
    m1 = dict(m, objects_pos=np.zeros((4, 1, 3)), objects_quat=np.tile([1.0, 0, 0, 0],
                                                                      (4, 1, 1)))
    save_motion(p, **m1)
    assert main(["export", str(p), "--mp4", str(out), "--scene", str(two)]) == 2
    assert "objects_pos" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # argparse: choices
        main(["export", str(p), "--mp4", str(out), "--camera", "orbit"])
    assert e.value.code == 2 and "invalid choice: 'orbit'" in capsys.readouterr().err
    assert not out.parent.exists()
