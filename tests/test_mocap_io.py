"""Mocap import: BVH (all bundled skeleton variants) and CMU ASF/AMC.

References: the same CMU take as BVH and as ASF/AMC (independent files and kinematics
conventions), a naive per-frame, per-joint forward kinematics with scipy's Euler angles,
and write/read round trips.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physcap_jax.mocap.bvh import parse_bvh, read_bvh, write_bvh
from physcap_jax.mocap.load import default_asf_path, load_clip
from physcap_jax.mocap.markers import FAMILY_TABLES, canonical_joints, clip_markers
from physcap_jax.mocap.skeleton import CMU_UNIT, Y_UP_TO_Z_UP, rest_positions

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"
if not DATA.is_dir():  # the repo may be checked out elsewhere
    DATA = Path("/work/shared/data/mocap")
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="shared mocap data not present")

BVH_FILES = sorted(DATA.glob("*/*.bvh"))
AMC_FILES = sorted(DATA.glob("cmu/*.amc"))
# ../shared/data/README.md "Units and frame rates" table
README_UNIT = {"cmu": CMU_UNIT, "sfu": 0.0254, "mass": 0.01, "snu": 0.01}
README_FPS = {"cmu": 120.0, "sfu": 120.0, "mass": 120.0, "snu": 30.0}


@pytest.fixture(scope="session")
def cmu_pair():
    """01_01 as BVH (its added T-pose frame 0 dropped) and as ASF/AMC."""
    bvh = load_clip(DATA / "cmu" / "01_01.bvh")
    amc = load_clip(DATA / "cmu" / "01_01.amc")
    return bvh, amc


@pytest.fixture(scope="session")
def all_clips():
    return {p.name: load_clip(p) for p in BVH_FILES + AMC_FILES}


LOWER = [("root", "Hips"), ("lhipjoint", "LHipJoint"), ("lfemur", "LeftUpLeg"),
         ("ltibia", "LeftLeg"), ("lfoot", "LeftFoot"), ("ltoes", "LeftToeBase"),
         ("rfemur", "RightUpLeg"), ("rtibia", "RightLeg"), ("rfoot", "RightFoot"),
         ("rtoes", "RightToeBase"), ("upperback", "Spine"), ("thorax", "Spine1")]
UPPER = [("lowerneck", "Neck"), ("upperneck", "Neck1"), ("head", "Head"),
         ("lclavicle", "LeftShoulder"), ("lhumerus", "LeftArm"), ("lradius", "LeftForeArm"),
         ("lwrist", "LeftHand"), ("rclavicle", "RightShoulder"), ("rhumerus", "RightArm"),
         ("rradius", "RightForeArm"), ("rwrist", "RightHand")]


def _dist_mm(a, b):
    return 1000 * np.linalg.norm(a - b, axis=-1)


def test_bvh_frame0_is_added_tpose(cmu_pair):
    bvh, amc = cmu_pair
    assert bvh.n_frames == amc.n_frames + 1 == 2752
    # frame 0 does not match AMC frame 0, frame 1 does
    i = bvh.index("LeftFoot")
    j = amc.index("lfoot")
    assert _dist_mm(bvh.positions[0, i], amc.positions[0, j]) > 50
    assert _dist_mm(bvh.positions[1, i], amc.positions[0, j]) < 1


def test_bvh_vs_asf_lower_body_within_1mm(cmu_pair):
    bvh, amc = cmu_pair
    b = bvh.frames(1)
    for an, bn in LOWER:
        d = _dist_mm(amc.positions[:, amc.index(an)], b.positions[:, b.index(bn)])
        assert d.max() < 1.0, (an, bn, d.max())
    for side in "lr":
        key = "LeftToeBase" if side == "l" else "RightToeBase"
        d = _dist_mm(amc.end_sites[side + "toes"], b.end_sites[key])
        assert d.max() < 1.0
    # joint frames agree too (same rotations, within 0.01 degrees)
    for an, bn in LOWER + UPPER:
        rel = np.swapaxes(amc.rotations[:, amc.index(an)], -1, -2) @ b.rotations[:, b.index(bn)]
        ang = np.degrees(Rotation.from_matrix(rel).magnitude())
        assert ang.max() < 0.01, (an, bn)


def test_bvh_vs_asf_upper_body_differs_by_thorax_bone_only(cmu_pair):
    bvh, amc = cmu_pair
    b = bvh.frames(1)
    th = amc.index("thorax")
    # the ASF thorax bone in metres, world axes of the rest pose (parent frame of lowerneck)
    bone = amc.offsets[amc.index("lowerneck")]
    assert abs(np.linalg.norm(bone) - 2.06488 * CMU_UNIT) < 1e-9  # 11.65 cm
    shift = np.einsum("tij,j->ti", amc.rotations[:, th], bone)  # in the chest frame
    for an, bn in UPPER:
        a = amc.positions[:, amc.index(an)]
        raw = _dist_mm(a, b.positions[:, b.index(bn)])
        # uncorrected: off by exactly the bone length in every frame
        assert np.all(np.abs(raw - 1000 * np.linalg.norm(bone)) < 0.05), (an, raw.min())
        fixed = _dist_mm(a, b.positions[:, b.index(bn)] + shift)
        assert fixed.max() < 1.0, (an, bn, fixed.max())
    # the head end site as well
    d = _dist_mm(amc.end_sites["head"], b.end_sites["Head"] + shift)
    assert d.max() < 1.0


def test_cgspeed_hand_also_drops_the_wrist_bone(cmu_pair):
    """cgspeed also drops the ASF lwrist bone: LeftFingerBase sits on LeftHand."""
    bvh, amc = cmu_pair
    b = bvh.frames(1)
    assert np.allclose(b.offsets[b.index("LeftFingerBase")], 0)
    th, wr = amc.index("thorax"), amc.index("lwrist")
    shift = np.einsum("tij,j->ti", amc.rotations[:, th], amc.offsets[amc.index("lowerneck")])
    shift_w = np.einsum("tij,j->ti", amc.rotations[:, wr], amc.offsets[amc.index("lhand")])
    d = _dist_mm(amc.positions[:, amc.index("lhand")],
                 b.positions[:, b.index("LeftFingerBase")] + shift + shift_w)
    assert d.max() < 1.0


def test_markers_bvh_vs_asf(cmu_pair):
    """The SPEC markers of both files: legs/pelvis equal, the upper body 11.65 cm apart."""
    bvh, amc = cmu_pair
    mb, ma = clip_markers(bvh.frames(1)), clip_markers(amc)
    d = _dist_mm(mb, ma).max(axis=0)
    legs = [0, 9, 10, 11, 12, 13, 14]
    upper = [1, 2, 3, 4, 5, 6, 7, 8]
    assert d[legs].max() < 1.0
    assert np.all(np.abs(d[upper] - 116.55) < 0.1)


@pytest.mark.parametrize("path", BVH_FILES + AMC_FILES, ids=lambda p: p.name)
def test_every_clip_loads_plausibly(path, all_clips):
    c = all_clips[path.name]
    fam_dir = path.parent.name
    assert c.unit == pytest.approx(README_UNIT[fam_dir], rel=1e-9)
    assert c.fps == README_FPS[fam_dir]
    assert c.n_frames > 50
    assert np.all(np.isfinite(c.positions))
    # standing height of the rest skeleton: lowest point to the head (end site if any)
    rest = rest_positions(c.parents, c.offsets)
    ends = np.array([rest[c.index(k.split("#")[0])] + o for k, o in c.end_offsets.items()])
    low = min(rest[:, 2].min(), ends[:, 2].min())
    tab = FAMILY_TABLES[c.skeleton]
    top = rest[canonical_joints(c)["head"]]
    if "head_end" in tab:
        top = top + c.end_offsets[tab["head_end"][1:]]
    stature = top[2] - low
    if c.skeleton in ("cmu", "cmu131"):
        # cgspeed drops the 2.06-unit thorax bone (README quirk): add it back
        stature += 2.06 * CMU_UNIT
    assert 1.4 < stature < 2.0, stature
    # frame 0: the lowest foot point (ankle, toe, toe end) is near the ground z = 0
    m = clip_markers(c)
    assert m.shape == (c.n_frames, 15, 3)
    cj = canonical_joints(c)
    feet = [c.positions[0, cj[k]] for k in ("l_ankle", "r_ankle", "l_toe", "r_toe")]
    lowest = min(p[2] for p in feet)
    assert -0.02 < lowest < 0.1, lowest
    # head above pelvis above ankles in frame 0 (z up)
    assert m[0, 2, 2] > m[0, 0, 2] > m[0, 11, 2]


def test_units_explicit_and_auto(tmp_path):
    p = DATA / "sfu" / "0005_Walking001.bvh"
    a = read_bvh(p)
    b = read_bvh(p, unit="cm")
    assert a.unit == 0.0254 and b.unit == 0.01
    np.testing.assert_allclose(b.positions, a.positions * (0.01 / 0.0254), atol=1e-9)
    c = read_bvh(p, unit=0.0254)
    np.testing.assert_allclose(c.positions, a.positions)
    with pytest.raises(ValueError, match="unit"):
        read_bvh(p, unit="furlong")


def test_axes_forward_and_left():
    """File +z (forward) -> world +x, file +x (left) -> world +y, file +y -> world +z."""
    P = Y_UP_TO_Z_UP
    assert np.linalg.det(P) == pytest.approx(1.0)
    np.testing.assert_array_equal(P @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_array_equal(P @ [1, 0, 0], [0, 1, 0])
    np.testing.assert_array_equal(P @ [0, 1, 0], [0, 0, 1])
    c = read_bvh(DATA / "sfu" / "0005_Walking001.bvh")
    cj = canonical_joints(c)
    # the left hip is on +y of the right hip in the rest skeleton
    assert c.offsets[cj["l_hip"], 1] > 0 > c.offsets[cj["r_hip"], 1]


def _naive_fk(data, unit):
    """Per frame, per joint, with scipy intrinsic Euler angles: independent reference."""
    T = data.motion.shape[0]
    J = len(data.names)
    out = np.zeros((T, J, 3))
    for t in range(T):
        k = 0
        glob_r, glob_p = [None] * J, [None] * J
        for j in range(J):
            ch = data.channels[j]
            vals = data.motion[t, k:k + len(ch)]
            k += len(ch)
            off = data.offsets[j].copy()
            axes, angles = "", []
            for c, v in zip(ch, vals):
                if c.endswith("position"):
                    off["XYZ".index(c[0])] = v
                else:
                    axes += c[0]
                    angles.append(v)
            r = Rotation.from_euler(axes, angles, degrees=True) if axes else Rotation.identity()
            p = data.parents[j]
            if p < 0:
                glob_r[j], glob_p[j] = r, off
            else:
                glob_r[j] = glob_r[p] * r
                glob_p[j] = glob_p[p] + glob_r[p].apply(off)
            out[t, j] = glob_p[j]
    return out @ Y_UP_TO_Z_UP.T * unit


@pytest.mark.parametrize("name", ["cmu/02_01.bvh", "cmu/131_01.bvh", "sfu/0005_Walking001.bvh",
                                  "mass/run.bvh", "snu/wd2_n_kick.bvh"])
def test_vectorised_fk_equals_naive(name):
    path = DATA / name
    data = parse_bvh(path)
    data.motion = data.motion[::17][:12]  # a few frames are enough for a per-joint check
    clip = read_bvh(path)
    ref = _naive_fk(data, clip.unit)
    np.testing.assert_allclose(clip.positions[::17][:12], ref, atol=1e-9)


SYNTH = """HIERARCHY
ROOT Hips
{
  OFFSET 1 2 3
  CHANNELS 6 Zrotation Xposition Yrotation Yposition Xrotation Zposition
  JOINT LeftUpLeg
  {
    OFFSET 10 -5 0
    CHANNELS 6 Xposition Yposition Zposition Xrotation Zrotation Yrotation
    JOINT LeftLeg
    {
      OFFSET 0 -40 0
      CHANNELS 2 Yrotation Xrotation
      End Site
      {
        OFFSET 0 -40 5
      }
    }
  }
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 1 Zposition
    End Site
    {
      OFFSET 0 30 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
"""


def _synth_rows(rng, n):
    return "\n".join(" ".join(f"{v:.5f}" for v in rng.uniform(-90, 90, 15)) for _ in range(n))


def test_channel_orders_and_nonroot_position_channels(tmp_path):
    rng = np.random.default_rng(0)
    p = tmp_path / "synth.bvh"
    p.write_text(SYNTH + _synth_rows(rng, 3) + "\n")
    clip = read_bvh(p, unit="cm")
    data = parse_bvh(p)
    np.testing.assert_allclose(clip.positions, _naive_fk(data, 0.01), atol=1e-12)
    assert clip.fps == 30.0
    assert set(clip.end_sites) == {"LeftLeg", "Spine"}
    # round trip through the writer keeps every joint and end site
    q = tmp_path / "rt.bvh"
    write_bvh(q, clip)
    back = read_bvh(q, unit="cm")
    np.testing.assert_allclose(back.positions, clip.positions, atol=1e-7)
    for k in clip.end_sites:
        np.testing.assert_allclose(back.end_sites[k], clip.end_sites[k], atol=1e-7)


@pytest.mark.parametrize("name", ["cmu/02_01.bvh", "cmu/131_03.bvh", "sfu/0005_Walking001.bvh",
                                  "mass/walk.bvh", "snu/wd2_n_kick.bvh"])
def test_write_read_round_trip_real(tmp_path, name, all_clips):
    clip = all_clips[Path(name).name]
    out = tmp_path / "rt.bvh"
    write_bvh(out, clip)
    back = read_bvh(out)
    assert back.unit == 0.01  # written in centimetres, detected as such
    assert back.joint_names == clip.joint_names
    assert _dist_mm(back.positions, clip.positions).max() < 0.01
    assert back.fps == clip.fps


def test_amc_round_trip_through_bvh(tmp_path, cmu_pair):
    _, amc = cmu_pair
    out = tmp_path / "asf.bvh"
    write_bvh(out, amc.frames(0, 200))
    back = read_bvh(out)
    assert _dist_mm(back.positions, amc.positions[:200]).max() < 0.01


def test_default_asf_path(tmp_path):
    assert default_asf_path(DATA / "cmu" / "01_01.amc") == DATA / "cmu" / "01.asf"
    assert default_asf_path(tmp_path / "walk.amc") == tmp_path / "walk.asf"


# --- bad input --------------------------------------------------------------------------
def _good_text():
    return (DATA / "cmu" / "02_01.bvh").read_text()


def test_truncated_motion_names_file_and_line(tmp_path):
    lines = _good_text().splitlines()
    p = tmp_path / "trunc.bvh"
    p.write_text("\n".join(lines[:-10]) + "\n")
    with pytest.raises(ValueError, match=r"trunc\.bvh:\d+: motion section truncated"):
        load_clip(p)
    p.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2] + "\n")
    with pytest.raises(ValueError, match=r"trunc\.bvh:\d+: frame has \d+ values but the "
                                         r"hierarchy declares 96 channels"):
        load_clip(p)
    p.write_text("\n".join(lines[:20]) + "\n")
    with pytest.raises(ValueError, match=r"trunc\.bvh:\d+: unexpected end of HIERARCHY"):
        load_clip(p)


def test_channel_count_disagrees_with_hierarchy(tmp_path):
    text = _good_text()
    bad = text.replace("CHANNELS 3 Zrotation Yrotation Xrotation", "CHANNELS 3 Zrotation "
                       "Yrotation", 1)
    p = tmp_path / "chan.bvh"
    p.write_text(bad)
    with pytest.raises(ValueError, match=r"chan\.bvh:\d+: joint 'LHipJoint': CHANNELS declares "
                                         r"3 channels but lists 2"):
        load_clip(p)
    # a hierarchy with one channel fewer than the data lines carry
    bad = text.replace("CHANNELS 3 Zrotation Yrotation Xrotation", "CHANNELS 2 Zrotation "
                       "Yrotation", 1)
    p.write_text(bad)
    with pytest.raises(ValueError, match=r"chan\.bvh:\d+: frame has 96 values but the "
                                         r"hierarchy declares 95 channels"):
        load_clip(p)


def test_nan_values_name_line_joint_channel(tmp_path):
    lines = _good_text().splitlines()
    k = next(i for i, s in enumerate(lines) if s.startswith("Frame Time")) + 5
    vals = lines[k].split()
    vals[7] = "nan"
    lines[k] = " ".join(vals)
    p = tmp_path / "nan.bvh"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"nan\.bvh:{k + 1}: frame 4: NaN or inf in joint "
                                         r"'LHipJoint' channel Yrotation"):
        load_clip(p)


def test_amc_errors(tmp_path):
    amc_text = (DATA / "cmu" / "11_01.amc").read_text()
    p = tmp_path / "05_01.amc"
    p.write_text(amc_text)
    with pytest.raises(FileNotFoundError, match=r"05_01\.amc: AMC needs its ASF skeleton; "
                                                r".*05\.asf not found"):
        load_clip(p)
    asf = DATA / "cmu" / "11.asf"
    lines = amc_text.splitlines()
    p.write_text("\n".join(lines[:200]) + "\n")  # ends inside a frame
    with pytest.raises(ValueError, match=r"05_01\.amc:\d+: frame \d+ .*lacks bones .*truncated"):
        load_clip(p, asf=asf)
    k = next(i for i, s in enumerate(lines) if s.startswith("lfemur"))
    bad = list(lines)
    bad[k] = "lfemur 1 2"
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=rf"05_01\.amc:{k + 1}: bone 'lfemur' has 2 values, "
                                         r"its ASF dof declares 3"):
        load_clip(p, asf=asf)
    bad[k] = "lfemur 1 nan 3"
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=rf"05_01\.amc:{k + 1}: NaN or inf in bone 'lfemur'"):
        load_clip(p, asf=asf)
    bad[k] = "lfemurx 1 2 3"
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=rf"05_01\.amc:{k + 1}: unknown bone 'lfemurx'"):
        load_clip(p, asf=asf)


def test_unknown_joint_names_in_markers(tmp_path):
    text = _good_text().replace("LeftLeg", "KneeL")
    p = tmp_path / "odd.bvh"
    p.write_text(text)
    clip = load_clip(p)
    assert clip.skeleton == "cmu"
    with pytest.raises(ValueError, match=r"odd\.bvh: skeleton 'cmu': no joint for marker "
                                         r"'l_knee' \(canonical 'l_knee'; tried joint names "
                                         r"LeftLeg\)"):
        clip_markers(clip)
    p.write_text(text.replace("LHipJoint", "HipJointL").replace("Neck", "Nck"))
    clip = load_clip(p)
    assert clip.skeleton == "generic"
    with pytest.raises(ValueError, match=r"odd\.bvh: skeleton 'generic': no joint for marker "
                                         r"'l_knee' .*LeftKnee.*LeftLeg"):
        clip_markers(clip)


def test_writer_leaves_nothing_on_bad_clip(tmp_path, all_clips):
    clip = all_clips["02_01.bvh"].frames(0, 5)
    clip.positions = clip.positions.copy()
    clip.positions[2, 3, 0] = np.nan
    out = tmp_path / "x.bvh"
    with pytest.raises(ValueError, match="NaN"):
        write_bvh(out, clip)
    assert list(tmp_path.iterdir()) == []


def test_cli_bad_clip_exit_2(tmp_path, capsys):
    """Bad clips given to a command (evaluate's reference) exit 2 with file and line."""
    from physcap_jax.cli.main import main

    lines = _good_text().splitlines()
    p = tmp_path / "trunc.bvh"
    p.write_text("\n".join(lines[:-10]) + "\n")
    from physcap_jax.io.motion import save_motion

    m = tmp_path / "m.npz"
    T = 5  # a markers-only motion of a body model without parts
    save_motion(m, fps=30.0, body_model="markers", joints=np.zeros((T, 15, 3)),
                q=np.zeros((T, 0)), body_pos=np.zeros((T, 0, 3)),
                body_quat=np.zeros((T, 0, 4)), contact=np.zeros((T, 0), bool),
                com=np.zeros((T, 3)))
    assert main(["evaluate", str(m), str(p)]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err.count("\n") == 1
    assert re.search(r"trunc\.bvh:\d+: motion section truncated", cap.err)
    amc = tmp_path / "07_01.amc"
    amc.write_text((DATA / "cmu" / "11_01.amc").read_text()[:5000])
    assert main(["evaluate", str(m), str(amc)]) == 2
    assert re.search(r"07_01\.amc: AMC needs its ASF skeleton; .*07\.asf not found",
                     capsys.readouterr().err)


def test_crlf_and_tabs(tmp_path, all_clips):
    text = _good_text().replace("\n", "\r\n").replace("  ", "\t")
    p = tmp_path / "crlf.bvh"
    p.write_bytes(text.encode())
    np.testing.assert_array_equal(load_clip(p).positions, all_clips["02_01.bvh"].positions)


def test_asf_axis_rotation_is_acclaim_order():
    """ASF ``axis ax ay az XYZ`` (row vectors, v R_x R_y R_z) is scipy's extrinsic "xyz"."""
    from physcap_jax.mocap.asf import _euler_column

    rng = np.random.default_rng(5)
    for order in ("XYZ", "ZYX", "YZX", "XZY", "ZXY", "YXZ"):
        for a in rng.uniform(-180, 180, (20, 3)):
            np.testing.assert_allclose(_euler_column(order, a),
                                       Rotation.from_euler(order.lower(), a, degrees=True)
                                       .as_matrix(), atol=1e-12)
