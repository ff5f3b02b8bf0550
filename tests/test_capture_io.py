"""Capture directory (docs/formats.md): round trip, one-line errors naming file and field, atomic
writing."""

import json

import numpy as np
import pytest

from physcap_jax.io.camera import Camera
from physcap_jax.io.capture import load_capture, write_capture


def _cams(n=2, w=8, h=6):
    return [Camera.look_at((3.0, -1.0 + i, 1.2), (0, 0, 1.0), w, h, name=f"c{i}")
            for i in range(n)]


def _masks(v=2, t=3, h=6, w=8, seed=0):
    return (np.random.default_rng(seed).uniform(size=(v, t, h, w)) < 0.3).astype(np.uint8)


def _joints(t=None, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(15, 3) if t is None else (t, 15, 3))


def test_round_trip(tmp_path):
    cams, m, init, truth = _cams(), _masks(), _joints(), _joints(5)
    frames = [[np.full((6, 8, 3), 10 * i, np.uint8) for i in range(3)] for _ in range(2)]
    out = write_capture(tmp_path / "cap", cams, m, 30.0, init, truth, 60.0, frames=frames)
    assert sorted(p.name for p in out.iterdir()) == ["cameras.json", "frames", "init.json",
                                                     "masks.npz", "truth.npz"]
    c = load_capture(out)
    assert c.masks.dtype == np.uint8 and np.array_equal(c.masks, m)
    assert c.fps == 30.0 and c.n_views == 2 and c.n_frames == 3 and c.size == (8, 6)
    np.testing.assert_allclose(c.init_joints, init)
    np.testing.assert_allclose(c.truth_joints, truth)
    assert c.truth_fps == 60.0
    np.testing.assert_allclose(c.cameras[1].K, cams[1].K)
    assert (c.frames_dir / "view1" / "000002.png").is_file()
    # one camera -> camera.json; no init -> readable only with require_init=False
    one = write_capture(tmp_path / "one", cams[:1], m[:1], 25, None)
    assert (one / "camera.json").is_file() and not (one / "init.json").exists()
    with pytest.raises(FileNotFoundError, match="init.json"):
        load_capture(one)
    assert load_capture(one, require_init=False).init_joints is None


def _edit(d, name, **arrays):
    z = dict(np.load(d / name))
    z.update(arrays)
    np.savez(d / name, **z)


@pytest.mark.parametrize("what,match", [
    ("dtype", r"masks.npz: masks: expected dtype uint8"),
    ("shape", r"masks.npz: masks: expected shape \(V, T, H, W\)"),
    ("values", r"masks.npz: masks: values must be 0 or 1"),
    ("views", r"masks.npz: masks: 1 views \(V\) but 2 camera"),
    ("size", r"masks.npz: masks: image size \(H, W\) = \(5, 8\) differs from camera 0"),
    ("fps", r"masks.npz: fps: must be a finite number > 0"),
    ("init_nan", r"init.json: joints: contains NaN"),
    ("init_shape", r"init.json: joints: expected shape \(15, 3\)"),
    ("truth_nan", r"truth.npz: joints: contains NaN"),
    ("no_masks_key", r"masks.npz: masks: missing required key"),
    ("both_cams", r"both camera.json and cameras.json"),
    ("bad_cam", r"cameras.json: cameras\[1\].*'R'"),
])
def test_errors_name_file_and_field(tmp_path, what, match):
    d = write_capture(tmp_path / "cap", _cams(), _masks(), 30.0, _joints(), _joints(3))
    m = _masks()
    if what == "dtype":
        _edit(d, "masks.npz", masks=m.astype(np.float32))
    elif what == "shape":
        _edit(d, "masks.npz", masks=m[0])
    elif what == "values":
        _edit(d, "masks.npz", masks=m * 255)
    elif what == "views":
        _edit(d, "masks.npz", masks=m[:1])
    elif what == "size":
        _edit(d, "masks.npz", masks=m[:, :, :5])
    elif what == "fps":
        _edit(d, "masks.npz", fps=np.float64("nan"))
    elif what == "init_nan":
        j = _joints().tolist()
        j[3][1] = float("nan")
        (d / "init.json").write_text(json.dumps({"joints": j}))
    elif what == "init_shape":
        (d / "init.json").write_text(json.dumps({"joints": _joints()[:14].tolist()}))
    elif what == "truth_nan":
        t = _joints(3)
        t[1, 2, 0] = np.nan
        _edit(d, "truth.npz", joints=t)
    elif what == "no_masks_key":
        np.savez(d / "masks.npz", fps=30.0)
    elif what == "both_cams":
        (d / "camera.json").write_text(json.dumps(_cams()[0].to_dict()))
    elif what == "bad_cam":
        obj = json.loads((d / "cameras.json").read_text())
        obj["cameras"][1]["R"] = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]
        (d / "cameras.json").write_text(json.dumps(obj))
    with pytest.raises(ValueError, match=match) as e:
        load_capture(d)
    assert "\n" not in str(e.value)


def test_write_is_atomic_and_validates_first(tmp_path):
    d = tmp_path / "cap"
    with pytest.raises(ValueError, match="2 views"):
        write_capture(d, _cams(1), _masks(), 30.0)
    assert not d.exists() and list(tmp_path.iterdir()) == []

    # a failure while writing leaves the previous capture intact and no temp dirs
    write_capture(d, _cams(), _masks(seed=1), 30.0, _joints())
    before = np.load(d / "masks.npz")["masks"]

    def boom(tmp):
        (tmp / "preview.mp4").write_bytes(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_capture(d, _cams(), _masks(seed=2), 30.0, _joints(), extra=boom)
    assert np.array_equal(np.load(d / "masks.npz")["masks"], before)
    assert not (d / "preview.mp4").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["cap"]
    # replacing an existing capture works; a directory with foreign files is refused
    write_capture(d, _cams(), _masks(seed=3), 30.0, _joints())
    assert not np.array_equal(np.load(d / "masks.npz")["masks"], before)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "thesis.tex").write_text("keep me")
    with pytest.raises(ValueError, match="not part of a capture"):
        write_capture(tmp_path / "other", _cams(), _masks(), 30.0)
    assert (tmp_path / "other" / "thesis.tex").read_text() == "keep me"


def test_missing_directory_and_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="capture directory not found"):
        load_capture(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="camera.json"):
        load_capture(tmp_path / "empty")
