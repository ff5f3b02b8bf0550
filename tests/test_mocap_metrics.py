"""physcap evaluate: pose errors, frame matching by time, jitter, foot skate, penetration."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import get_body_model
from physcap_jax.cli.main import main
from physcap_jax.io.motion import save_motion
from physcap_jax.mocap.metrics import evaluate, lowest_geom_z

T = 24  # shapes shared with test_export / test_mocap_markers (eager jax op cache)


def _states(body, q):
    kin = Kinematics(body)
    pos, quat = jax.vmap(kin.forward)(jnp.asarray(q, jnp.float32))
    markers = jax.vmap(kin.markers)(pos, quat)
    return (np.asarray(pos, np.float64), np.asarray(quat, np.float64),
            np.asarray(markers, np.float64))


@pytest.fixture(scope="module")
def sliding():
    """vondrak18 standing on z = 0 and sliding along x at 0.5 m/s, 60 fps."""
    body = get_body_model("vondrak18")
    kin = Kinematics(body)
    q = np.tile(np.asarray(kin.stand_pose()), (T, 1)).astype(np.float64)
    q[:, 0] += 0.5 * np.arange(T) / 60.0
    pos, quat, markers = _states(body, q)
    return {"fps": 60.0, "body_model": "vondrak18", "joints": markers, "q": q,
            "body_pos": pos, "body_quat": quat / np.linalg.norm(quat, axis=-1, keepdims=True),
            "contact": np.zeros((T, body.nbody), bool), "com": pos.mean(1)}


def _truth(joints, fps):
    return {"joints": joints, "fps": fps}


def test_mpjpe_known_offsets():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(50, 15, 3))
    d = rng.normal(size=(15, 3))
    d = 0.01 * d / np.linalg.norm(d, axis=-1, keepdims=True)  # 10 mm per marker
    r = evaluate(_truth(ref + d, 30.0), _truth(ref, 30.0))
    assert r["mpjpe_mm"] == pytest.approx(10.0, abs=1e-9)
    assert r["frames"] == 50 and r["frame_matching"] == "index"
    expect_rel = 1000 * np.linalg.norm(d - d[0], axis=-1).mean()
    assert r["mpjpe_rel_mm"] == pytest.approx(expect_rel, abs=1e-9)
    # a rigid translation is all absolute error, no relative error
    r = evaluate(_truth(ref + [0.0, 0.03, 0.04], 30.0), _truth(ref, 30.0))
    assert r["mpjpe_mm"] == pytest.approx(50.0, abs=1e-9)
    assert r["mpjpe_rel_mm"] == pytest.approx(0.0, abs=1e-9)
    assert r["per_marker_mm"]["l_knee"] == pytest.approx(50.0, abs=1e-9)


def _traj(t):
    """A smooth (T, 15, 3) trajectory."""
    k = np.arange(15)[None, :, None]
    ax = np.arange(3)[None, None, :]
    return 0.3 * np.sin(2.0 * t[:, None, None] + k + ax) + 0.1 * k


def test_frames_matched_by_time_when_rates_differ():
    t_truth = np.arange(121) / 120.0  # 1 s at 120 Hz
    t_mot = np.arange(40) / 30.0  # 1.3 s at 30 Hz: the last 9 frames have no truth
    truth = _truth(_traj(t_truth), 120.0)
    motion = _truth(_traj(t_mot) + [0, 0, 0.02], 30.0)
    r = evaluate(motion, truth)
    assert r["frame_matching"] == "interpolated"
    assert r["frames"] == 31
    # linear interpolation of a sine at 120 Hz: error <= w^2 h^2 / 8 * 0.3 ~ 4 um
    assert r["mpjpe_mm"] == pytest.approx(20.0, abs=0.01)
    # pairing by index instead would be wrong by the 4x rate factor
    wrong = 1000 * np.linalg.norm(_traj(t_mot[:31]) + [0, 0, 0.02] - _traj(t_truth[:31]),
                                  axis=-1).mean()
    assert wrong > 100


def test_jitter_of_constant_acceleration():
    t = np.arange(30) / 100.0
    a = np.array([0.0, 3.0, -4.0])  # |a| = 5 m/s^2
    j = np.broadcast_to(0.5 * a * t[:, None, None] ** 2, (30, 15, 3)).copy()
    r = evaluate(_truth(j, 100.0), _truth(np.zeros_like(j), 100.0))
    assert r["jitter_m_s2"] == pytest.approx(5.0, rel=1e-6)
    assert r["truth_jitter_m_s2"] == 0.0 and r["jitter_ratio"] is None


def test_foot_skate_from_contact_and_from_height(sliding):
    m = dict(sliding)
    still = dict(m, body_pos=np.repeat(m["body_pos"][:1], T, 0),
                 body_quat=np.repeat(m["body_quat"][:1], T, 0),
                 joints=np.repeat(m["joints"][:1], T, 0))
    body = get_body_model("vondrak18")
    feet = [body.part_index(n) for n in ("l_foot", "l_toes", "r_foot", "r_toes")]
    m_contact = dict(m, contact=np.zeros_like(m["contact"]))
    m_contact["contact"][:, feet] = True
    r = evaluate(m_contact, _truth(m["joints"], 60.0))
    assert r["contact_source"] == "contact"
    assert r["foot_skate_mm_s"] == pytest.approx(500.0, rel=1e-3)
    assert r["foot_skate_frames"] == 4 * (T - 1)
    r = evaluate(m, _truth(m["joints"], 60.0))  # no contact flags: height threshold
    assert r["contact_source"] == "height"
    assert r["foot_skate_mm_s"] == pytest.approx(500.0, rel=1e-3)
    r = evaluate(still, _truth(m["joints"], 60.0))
    assert r["foot_skate_mm_s"] == pytest.approx(0.0, abs=1e-3)
    # lifted 5 cm: no foot is within the contact height, no skate figure
    up = dict(m, body_pos=m["body_pos"] + [0, 0, 0.05])
    r = evaluate(up, _truth(m["joints"], 60.0))
    assert r["foot_skate_mm_s"] is None and r["foot_skate_frames"] == 0
    # marker-only truth: ankle markers near their lowest height
    assert r["truth_contact_source"] == "height"
    assert r["truth_foot_skate_mm_s"] == pytest.approx(500.0, rel=1e-3)


def test_penetration_from_geoms(sliding):
    m = dict(sliding)
    r = evaluate(m, _truth(m["joints"], 60.0))
    assert r["penetration_source"] == "geoms"
    assert r["penetration_max_mm"] < 0.01  # the stand pose rests on z = 0
    down = dict(m, body_pos=m["body_pos"] - [0, 0, 0.03])
    r = evaluate(down, _truth(m["joints"], 60.0))
    assert r["penetration_max_mm"] == pytest.approx(30.0, abs=0.01)
    assert r["penetration_mean_mm"] == pytest.approx(30.0, abs=0.01)
    assert r["penetration_frames"] == T
    assert r["truth_penetration_source"] == "markers"


def test_lowest_geom_z_matches_meshes():
    """Analytic lowest points of boxes/capsules vs the vertices of trimesh meshes."""
    from physcap_jax.app.export import part_mesh
    from physcap_jax.math.rotations import quat_to_mat_np

    for name in ("vondrak18", "vondrak13"):
        body = get_body_model(name)
        rng = np.random.default_rng(2)
        lim = body.joint_limits()
        q = np.zeros((T, body.ndof))
        q[:, 2] = 1.0
        q[:, 3:6] = rng.uniform(-np.pi, np.pi, (T, 3))
        q[:, 6:] = rng.uniform(lim[:, 0], lim[:, 1], (T, len(lim)))
        pos, quat, _ = _states(body, q)
        pos, quat = pos[:8], quat[:8]
        low = lowest_geom_z(body, pos, quat)
        R = quat_to_mat_np(quat)
        for i, part in enumerate(body.parts):
            v, _, _ = part_mesh(part, count=(64, 32), subdivisions=4)
            mesh_low = (pos[:, i, None, :] + np.einsum("tij,vj->tvi", R[:, i], v))[..., 2]
            mesh_low = mesh_low.min(1)
            # a mesh lies inside its shape; the fine tessellation is within 0.5 mm
            assert np.all(low[:, i] <= mesh_low + 1e-6), part.name
            assert np.all(mesh_low - low[:, i] < 5e-4), part.name


def test_cli_evaluate_json_on_stdout(tmp_path, capsys, sliding):
    mp = tmp_path / "motion.npz"
    save_motion(mp, **sliding)
    tp = tmp_path / "truth.npz"
    np.savez(tp, joints=sliding["joints"][::2] + [0.01, 0, 0], fps=30.0)
    assert main(["evaluate", str(mp), str(tp)]) == 0
    cap = capsys.readouterr()
    r = json.loads(cap.out)
    assert r["frames"] == 23 and r["frame_matching"] == "interpolated"
    assert 9.0 < r["mpjpe_mm"] < 11.0
    assert "evaluate:" in cap.err and "MPJPE" in cap.err
    # a motion.npz as the truth, and the motion's own BVH export as the truth
    assert main(["evaluate", str(mp), str(mp)]) == 0
    assert json.loads(capsys.readouterr().out)["mpjpe_mm"] == 0.0
    bvh = tmp_path / "m.bvh"
    assert main(["export", str(mp), "--bvh", str(bvh)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(mp), str(bvh)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["mpjpe_mm"] < 1.0 and r["frames"] == T
    assert r["truth_penetration_source"] == "geoms"


@pytest.mark.parametrize("bad,field", [
    ({"joints": "nan", "fps": 30.0}, "joints"),
    ({"joints": (5, 14, 3), "fps": 30.0}, "joints"),
    ({"joints": (5, 15, 3)}, "fps"),
    ({"joints": (5, 15, 3), "fps": -1.0}, "fps"),
])
def test_cli_evaluate_bad_truth(tmp_path, capsys, sliding, bad, field):
    mp = tmp_path / "motion.npz"
    save_motion(mp, **sliding)
    tp = tmp_path / "truth.npz"
    arrays = {}
    for k, v in bad.items():
        if v == "nan":
            a = np.zeros((5, 15, 3))
            a[2, 3, 1] = np.nan
            arrays[k] = a
        elif isinstance(v, tuple):
            arrays[k] = np.zeros(v)
        else:
            arrays[k] = v
    np.savez(tp, **arrays)
    assert main(["evaluate", str(mp), str(tp)]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert f"truth.npz: {field}" in cap.err and cap.err.count("\n") == 1


def test_cli_evaluate_missing_files(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "a.npz"), str(tmp_path / "b.npz")]) == 2
    assert "a.npz: motion file not found" in capsys.readouterr().err
    bad = tmp_path / "x.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n")
    mp = tmp_path / "m.npz"
    np.savez(mp, fps=30.0)
    assert main(["evaluate", str(mp), str(bad)]) == 2
    assert "m.npz: joints: missing" in capsys.readouterr().err
