"""motion.npz save/load (docs/formats.md, "Motion file") and atomic writing."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from physcap_jax.io.atomic import atomic_open, atomic_path, atomic_write_bytes, atomic_write_text
from physcap_jax.io.motion import load_motion, save_motion, validate_motion


def make_motion(T: int = 5, B: int = 18, ndof: int = 40, body_model: str = "vondrak18"):
    rng = np.random.default_rng(0)
    quat = rng.normal(size=(T, B, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    return {
        "fps": 30.0,
        "body_model": body_model,
        "joints": rng.normal(size=(T, 15, 3)),
        "q": rng.normal(size=(T, ndof)),
        "body_pos": rng.normal(size=(T, B, 3)),
        "body_quat": quat,
        "contact": rng.random((T, B)) > 0.5,
        "com": rng.normal(size=(T, 3)),
    }


def test_round_trip(tmp_path):
    m = make_motion()
    m["grf"] = np.ones((5, 3))
    m["torque"] = np.zeros((5, 34), np.float32)
    m["objects_pos"] = np.zeros((5, 2, 3))
    m["objects_quat"] = np.tile([1.0, 0, 0, 0], (5, 2, 1))
    m["note"] = np.array("extra keys are kept")
    m["weights"] = np.arange(5)
    path = tmp_path / "out" / "deeper" / "motion.npz"
    assert save_motion(path, **m) == path
    assert sorted(os.listdir(path.parent)) == ["motion.npz"]  # no temp files left
    got = load_motion(path)
    assert got["fps"] == 30.0 and isinstance(got["fps"], float)
    assert got["body_model"] == "vondrak18" and isinstance(got["body_model"], str)
    assert got["contact"].dtype == bool
    assert got["torque"].dtype == np.float32
    for k in ("joints", "q", "body_pos", "body_quat", "contact", "com", "grf", "torque",
              "objects_pos", "objects_quat", "weights"):
        np.testing.assert_array_equal(got[k], m[k])
    assert str(got["note"]) == "extra keys are kept"


def test_exact_path_no_suffix_appended(tmp_path):
    path = tmp_path / "motion.data"
    save_motion(path, **make_motion())
    assert sorted(os.listdir(tmp_path)) == ["motion.data"]
    assert load_motion(path)["joints"].shape == (5, 15, 3)


def test_vondrak13_and_integer_contact(tmp_path):
    m = make_motion(B=13, body_model="vondrak13")
    m["contact"] = m["contact"].astype(np.int8)
    save_motion(tmp_path / "m.npz", **m)
    assert load_motion(tmp_path / "m.npz")["contact"].dtype == bool


def test_objects_only(tmp_path):
    m = make_motion(B=0, ndof=0, body_model="none")
    m["joints"] = np.zeros((5, 0, 3))
    save_motion(tmp_path / "m.npz", **m)


def mutate(key, value):
    m = make_motion()
    m[key] = value
    return m


BAD = [
    ("fps", mutate("fps", 0.0)),
    ("fps", mutate("fps", float("nan"))),
    ("fps", mutate("fps", "30")),
    ("body_model", mutate("body_model", 3)),
    ("joints", mutate("joints", np.zeros((5, 14, 3)))),
    ("joints", mutate("joints", np.zeros((5, 15)))),
    ("joints", mutate("joints", np.zeros((0, 15, 3)))),
    ("q", mutate("q", np.zeros((4, 40)))),
    ("body_pos", mutate("body_pos", np.zeros((5, 17, 3)))),  # vondrak18 has 18 parts
    ("body_quat", mutate("body_quat", np.zeros((5, 18, 3)))),
    ("body_quat", mutate("body_quat", np.zeros((5, 18, 4)))),  # not unit quaternions
    ("contact", mutate("contact", np.zeros((5, 17), bool))),
    ("contact", mutate("contact", np.full((5, 18), 0.5))),
    ("com", mutate("com", np.zeros((5, 2)))),
    ("com", mutate("com", np.full((5, 3), np.inf))),
    ("grf", mutate("grf", np.zeros((5, 2)))),
    ("torque", mutate("torque", np.zeros((5,)))),
    ("joints", mutate("joints", np.full((5, 15, 3), np.nan))),
    ("joints", mutate("joints", np.full((5, 15, 3), "a"))),
    ("objects_quat", {**make_motion(), "objects_pos": np.zeros((5, 2, 3)),
                      "objects_quat": np.zeros((5, 3, 4))}),
    ("extra", mutate("extra", np.array([1.0, np.nan]))),
    ("extra", mutate("extra", np.array([{}, 1], dtype=object))),
]


@pytest.mark.parametrize("key,arrays", BAD, ids=[f"{k}{i}" for i, (k, _) in enumerate(BAD)])
def test_save_rejects(tmp_path, key, arrays):
    path = tmp_path / "motion.npz"
    with pytest.raises(ValueError) as info:
        save_motion(path, **arrays)
    msg = str(info.value)
    assert msg.startswith(f"{path}: {key}: "), msg
    assert os.listdir(tmp_path) == []  # nothing written, not even a temp file


@pytest.mark.parametrize("key", ["fps", "body_model", "joints", "q", "body_pos", "body_quat",
                                 "contact", "com"])
def test_missing_key(tmp_path, key):
    m = make_motion()
    del m[key]
    with pytest.raises(ValueError, match=rf"{key}: missing required key"):
        save_motion(tmp_path / "m.npz", **m)
    # The same file written without validation is caught on load.
    np.savez(tmp_path / "raw.npz", **m)
    with pytest.raises(ValueError, match=rf"raw\.npz: {key}: missing required key"):
        load_motion(tmp_path / "raw.npz")


def test_failed_save_keeps_old_file(tmp_path):
    path = tmp_path / "motion.npz"
    save_motion(path, **make_motion())
    before = path.read_bytes()
    with pytest.raises(ValueError):
        save_motion(path, **mutate("com", np.zeros(3)))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["motion.npz"]


def test_load_errors(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.npz: cannot read motion file"):
        load_motion(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match=r"junk\.npz: not a valid \.npz file"):
        load_motion(tmp_path / "junk.npz")
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"one\.npy: not a valid \.npz file"):
        load_motion(tmp_path / "one.npy")
    m = make_motion()
    m["joints"][2, 3, 1] = np.nan
    np.savez(tmp_path / "nan.npz", **m)
    with pytest.raises(ValueError, match=r"nan\.npz: joints: contains NaN"):
        load_motion(tmp_path / "nan.npz")
    np.savez(tmp_path / "pickled.npz", **{**make_motion(), "obj": np.array([{}], object)})
    with pytest.raises(ValueError, match=r"pickled\.npz: obj: object arrays"):
        load_motion(tmp_path / "pickled.npz")


def test_validate_motion_normalises():
    m = make_motion()
    m["fps"] = np.array(25)
    m["body_model"] = np.array("vondrak18")
    m["com"] = np.zeros((5, 3), int)
    out = validate_motion(m, "x.npz")
    assert out["fps"] == 25.0 and out["body_model"] == "vondrak18"
    assert out["com"].dtype == np.float64


# ----------------------------------------------------------------------------- atomic writes


def test_atomic_write_bytes(tmp_path):
    p = tmp_path / "a" / "b.bin"
    atomic_write_bytes(p, b"hello")
    assert p.read_bytes() == b"hello"
    atomic_write_text(p, "world")
    assert p.read_text() == "world"
    assert os.listdir(p.parent) == ["b.bin"]
    # Same permissions as a plain open() would give, not mkstemp's 0600.
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask


def test_atomic_path_success_and_extension(tmp_path):
    dest = tmp_path / "video.mp4"
    with atomic_path(dest) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".mp4" and tmp != dest
        tmp.write_bytes(b"x")
        assert not dest.exists()
    assert dest.read_bytes() == b"x" and not tmp.exists()


def test_atomic_path_failure_leaves_nothing(tmp_path):
    dest = tmp_path / "out.json"
    with pytest.raises(RuntimeError):
        with atomic_path(dest) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_atomic_open_failure_keeps_old(tmp_path):
    dest = tmp_path / "out.json"
    dest.write_text("old")
    with pytest.raises(KeyError):
        with atomic_open(dest) as f:
            f.write("new, half")
            raise KeyError("x")
    assert dest.read_text() == "old"
    assert os.listdir(tmp_path) == ["out.json"]
