"""Fuzzing of the file readers (issue 16): random mutations of valid files (byte flips,
truncation, deleted or duplicated lines, changed numbers, wrong types, NaN/inf, huge
values) must give either a valid result or the reader's one-line error, which the
command line turns into exit status 2 (``ValueError`` or ``OSError``, naming the file),
never another exception (a traceback) and never a warning (a second line on stderr).

The readers: scene YAML (``io.scene.load_scene``, ``load_environment``), camera.json /
cameras.json (``io.camera.load_cameras``), Qualisys calibrations
(``io.camera.import_qualisys``), controller.json (``io.controller.load_controller``), BVH
and ASF/AMC clips (``mocap.load.load_clip``), motion.npz (``io.motion.load_motion`` and
``physcap evaluate``'s ``mocap.metrics.evaluate_files``) and capture directories
(``io.capture.load_capture``). Each seed file is small and valid; hypothesis draws one to
three mutations. The default run is reproducible (``derandomize=True``) and short; the
``slow`` variants draw many more examples. A few subprocess tests check the whole path: a
mutated file given to the command gives exit status 2 and exactly one line on stderr.
"""

from __future__ import annotations

import functools
import io
import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from physcap_jax.io.camera import Camera, import_qualisys, load_cameras, save_cameras
from physcap_jax.io.capture import load_capture, write_capture
from physcap_jax.io.controller import load_controller
from physcap_jax.io.motion import load_motion, save_motion
from physcap_jax.io.scene import load_environment, load_scene
from physcap_jax.mocap.load import load_clip
from physcap_jax.mocap.metrics import evaluate_files

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
MOCAP = DATA / "mocap"
QCA = DATA / "video" / "pose2sim" / "Calib.qca.txt"
need_data = pytest.mark.skipif(not MOCAP.is_dir(), reason="shared mocap data not present")
need_qca = pytest.mark.skipif(not QCA.is_file(), reason="shared Qualisys file not present")

_COMMON = dict(deadline=None, derandomize=True, database=None,
               suppress_health_check=[HealthCheck.function_scoped_fixture,
                                      HealthCheck.too_slow])
FAST = settings(max_examples=60, **_COMMON)
SLOW = settings(max_examples=1500, **_COMMON)

# ------------------------------------------------------------------- seed files

SCENE = """\
body: vondrak18
height: 1.75
mass: 75.0
dt: 0.008333333333333333
duration: 0.5
seed: 0
environment:
  ground: {normal: [0, 0, 1], offset: 0.0, friction: 1.0, restitution: 0.0}
  boxes:
    - {center: [0.0, 0.55, 0.075], size: [1.6, 0.3, 0.15], rpy: [0, 0, 0.1]}
objects:
  - {shape: box, size: [0.2, 0.2, 0.2], mass: 1.0, pos: [1, 0, 1], quat: [1, 0, 0, 0]}
  - {shape: sphere, size: [0.1], pos: [2, 0, 1], vel: [0, 1, 0], angvel: [0, 0, 1]}
initial:
  pose: stand
  velocity: zero
controller:
  type: hold
  alpha: 0.1
  softness: 0.0001
  gamma: 120.0
  passive_after: 0.3
pushes:
  - {body: thorax, force: [0, 250, 0], start: 0.1, duration: 0.2, point: [0, 0, 0.1]}
attachments:
  - {body: l_hand, shape: capsule, size: [0.03, 0.2], mass: 2.0, offset: [0, 0, -0.1]}
"""

ENV = """\
ground: {normal: [0.1, 0, 1], offset: 0.05, friction: 0.8, restitution: 0.1}
boxes:
  - {center: [0.0, 0.55, 0.075], size: [1.6, 0.3, 0.15], rpy: [0, 0, 0.1]}
  - {center: [1.0, 0.0, 0.2], size: [0.5, 0.5, 0.4], friction: 0.5}
"""

VALUES = ("nan", "NaN", ".nan", "inf", "-inf", ".inf", "Infinity", "-Infinity", "1e308",
          "1e999", "-1e308", "99999999999999999999", "-1", "0", "-0", "1e-320", "0.5",
          "abc", "[]", "{}", "null", "true", '"x"', "[1, 2]", "-", "", "1e", "0x10",
          "4294967296", "-2147483649", "1.5", "2", "3", "1000000000")


def _cams(n=2, w=8, h=6):
    return [Camera.look_at((3.0, -1.0 + i, 1.2), (0, 0, 1.0), w, h, name=f"c{i}")
            for i in range(n)]


def _camera_json(n: int) -> bytes:
    buf = io.StringIO()
    cams = _cams(n)
    obj = cams[0].to_dict() if n == 1 else {"cameras": [c.to_dict() for c in cams]}
    json.dump(obj, buf, indent=1)
    return buf.getvalue().encode()


def _bvh_text() -> bytes:
    """02_01.bvh cut to 4 frames."""
    lines = (MOCAP / "cmu" / "02_01.bvh").read_text().splitlines()
    i = next(k for k, s in enumerate(lines) if s.startswith("Frames:"))
    lines[i] = "Frames: 4"
    return ("\n".join(lines[:i + 2 + 4]) + "\n").encode()


def _amc_text() -> bytes:
    """11_01.amc cut to 3 frames."""
    lines = (MOCAP / "cmu" / "11_01.amc").read_text().splitlines()
    starts = [k for k, s in enumerate(lines) if s.strip().isdigit()]
    return ("\n".join(lines[:starts[3]]) + "\n").encode()


def _motion_arrays() -> dict:
    """A small valid motion of vondrak18 (the rest pose, moving up slowly)."""
    from physcap_jax.body.models import get_body_model

    body = get_body_model("vondrak18")
    T, B = 4, body.nbody
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(B, 3)) * 0.3 + np.arange(T)[:, None, None] * np.array(
        [0.01, 0.0, 0.002])
    pos[..., 2] += 1.0
    quat = np.zeros((T, B, 4))
    quat[..., 0] = 1.0
    joints = rng.normal(size=(T, 15, 3)) * 0.3 + np.array([0.0, 0.0, 1.0])
    return {"fps": 30.0, "body_model": "vondrak18", "joints": joints,
            "q": rng.normal(size=(T, body.ndof)) * 0.1, "body_pos": pos, "body_quat": quat,
            "contact": np.zeros((T, B), bool), "com": pos.mean(1),
            "grf": rng.normal(size=(T, 3)), "time": np.arange(T) / 30.0,
            "penetration": np.zeros(T), "height": 1.75, "mass": 75.0}


# ------------------------------------------------------------------- mutations

MUTATIONS = ("flip", "truncate", "delete_line", "dup_line", "number", "insert", "swap_lines")
_NUM = re.compile(rb"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


def mutation():
    return st.tuples(st.sampled_from(MUTATIONS), st.integers(0, 2**31), st.integers(0, 255),
                     st.sampled_from(VALUES))


def mutate_bytes(data: bytes, muts) -> bytes:
    """Applies (kind, position, byte, value) mutations; positions are taken modulo the
    size of what they index."""
    for kind, pos, byte, value in muts:
        v = value.encode()
        lines = data.splitlines(keepends=True)
        if kind == "flip" and data:
            p = pos % len(data)
            data = data[:p] + bytes([byte]) + data[p + 1:]
        elif kind == "truncate":
            data = data[:pos % (len(data) + 1)]
        elif kind == "delete_line" and lines:
            del lines[pos % len(lines)]
            data = b"".join(lines)
        elif kind == "dup_line" and lines:
            i = pos % len(lines)
            lines.insert(i, lines[i])
            data = b"".join(lines)
        elif kind == "swap_lines" and len(lines) > 1:
            i = pos % (len(lines) - 1)
            lines[i], lines[i + 1] = lines[i + 1], lines[i]
            data = b"".join(lines)
        elif kind == "number":
            nums = list(_NUM.finditer(data))
            if nums:
                m = nums[pos % len(nums)]
                data = data[:m.start()] + v + data[m.end():]
        elif kind == "insert":
            p = pos % (len(data) + 1)
            data = data[:p] + v + data[p:]
    return data


NPZ_MUTATIONS = ("nan", "inf", "huge", "zero", "negative", "dtype_str", "dtype_bool",
                 "dtype_int", "dtype_complex", "object", "scalar", "empty", "slice",
                 "extra_dim", "transpose", "delete", "extra_key", "bytes", "uncompressed")


def npz_mutation():
    return st.tuples(st.sampled_from(NPZ_MUTATIONS), st.integers(0, 2**31),
                     st.integers(0, 255), st.sampled_from(VALUES))


def _mutate_array(a: np.ndarray, kind: str, pos: int):
    with np.errstate(all="ignore"):  # casts of NaN to int etc. are part of the damage
        return _mutated(np.array(a), kind, pos)


def _mutated(a: np.ndarray, kind: str, pos: int):
    if kind in ("nan", "inf", "huge", "zero", "negative"):
        a = a.astype(np.float64) if a.dtype.kind in "biuf" else np.zeros(a.shape)
        if a.size:
            val = {"nan": np.nan, "inf": np.inf, "huge": 1e300, "zero": 0.0,
                   "negative": -1.0}[kind]
            a.flat[pos % a.size] = val
        elif a.ndim == 0:
            a = np.float64(np.nan)
        return a
    if kind == "dtype_str":
        return a.astype(str)
    if kind == "dtype_bool":
        return a.astype(bool) if a.dtype.kind in "biuf" else np.ones(a.shape, bool)
    if kind == "dtype_int":
        return a.astype(np.int64) if a.dtype.kind in "biuf" else np.ones(a.shape, np.int64)
    if kind == "dtype_complex":
        return a.astype(complex) if a.dtype.kind in "biuf" else np.ones(a.shape, complex)
    if kind == "object":
        return np.array([None, 1], dtype=object)
    if kind == "scalar":
        return np.float64(pos % 7)
    if kind == "empty":
        return np.zeros((0,) + a.shape[1:], a.dtype) if a.ndim else np.zeros(0)
    if kind == "slice":
        if a.ndim == 0:
            return a.reshape(1)
        ax = pos % a.ndim
        n = a.shape[ax]
        return np.take(a, range(max(0, n - 1 - pos % max(n, 1))), axis=ax)
    if kind == "extra_dim":
        return a[..., None]
    if kind == "transpose":
        return a.T
    return a


def write_npz(path: Path, arrays: dict, muts, compressed: bool = True) -> None:
    """Writes ``arrays`` to ``path`` after the semantic mutations (a key chosen modulo
    the keys) and then the byte mutations ("bytes": one byte overwritten)."""
    arrays = dict(arrays)
    flips = []
    for kind, pos, byte, value in muts:
        keys = sorted(arrays)
        if kind == "bytes":
            flips.append((pos, byte))
            continue
        if kind == "uncompressed":
            compressed = False
            continue
        if kind == "extra_key":
            arrays[f"extra{pos % 3}"] = np.asarray(value)
            continue
        if not keys:
            continue
        k = keys[pos % len(keys)]
        if kind == "delete":
            del arrays[k]
        else:
            arrays[k] = _mutate_array(np.asarray(arrays[k]), kind, pos // 7)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    data = bytearray(buf.getvalue())
    for pos, byte in flips:
        data[pos % len(data)] = byte
    path.write_bytes(bytes(data))


# ------------------------------------------------------------------- the check


def check_reader(fn, path, *args, names=None, **kwargs):
    """Calls ``fn(path, ...)``: a result, or a one-line ValueError / OSError that names
    a file (``names``: acceptable substrings, default the file's name); no other
    exception and no warning."""
    names = names or [Path(path).name]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            fn(path, *args, **kwargs)
        except (ValueError, OSError) as e:
            text = str(e)
            assert text.strip(), f"empty message of {type(e).__name__}"
            assert any(n in text for n in names), f"message names no file: {text!r}"
            # the command prints " ".join(text.split()): one line however it is wrapped,
            # but a reader's message should be one line already
            assert "\n" not in text.strip(), f"multi-line message: {text!r}"
            _event(f"{fn.__name__}: refused")
            return e
    _event(f"{fn.__name__}: read")
    return None


def _event(text: str) -> None:
    """Counts outcomes for ``pytest --hypothesis-show-statistics`` (inside @given only)."""
    try:
        event(text)
    except Exception:  # outside a hypothesis test
        pass


# ------------------------------------------------------------------- text readers


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _scene_case(work, muts):
    d = work / "scene"
    d.mkdir(exist_ok=True)
    p = d / "scene.yaml"
    p.write_bytes(mutate_bytes(SCENE.encode(), muts))
    check_reader(load_scene, p)
    e = d / "env.yaml"
    e.write_bytes(mutate_bytes(ENV.encode(), muts))
    check_reader(load_environment, e)


@FAST
@given(st.lists(mutation(), min_size=1, max_size=3))
def test_fuzz_scene(work, muts):
    _scene_case(work, muts)


@pytest.mark.slow
@SLOW
@given(st.lists(mutation(), min_size=1, max_size=4))
def test_fuzz_scene_slow(work, muts):
    _scene_case(work, muts)


def _camera_case(work, n, muts):
    d = work / f"cam{n}"
    d.mkdir(exist_ok=True)
    p = d / ("camera.json" if n == 1 else "cameras.json")
    p.write_bytes(mutate_bytes(_camera_json(n), muts))
    cams = check_reader(load_cameras, p)
    if not isinstance(cams, Exception) and cams is not None:
        save_cameras(d / "again.json", cams)  # what was read is a valid camera


@FAST
@given(st.sampled_from((1, 2)), st.lists(mutation(), min_size=1, max_size=3))
def test_fuzz_cameras(work, n, muts):
    _camera_case(work, n, muts)


@pytest.mark.slow
@SLOW
@given(st.sampled_from((1, 2)), st.lists(mutation(), min_size=1, max_size=4))
def test_fuzz_cameras_slow(work, n, muts):
    _camera_case(work, n, muts)


def _qualisys_case(work, muts):
    p = work / "Calib.qca.txt"
    p.write_bytes(mutate_bytes(QCA.read_bytes(), muts))
    check_reader(import_qualisys, p)


@need_qca
@FAST
@given(st.lists(mutation(), min_size=1, max_size=3))
def test_fuzz_qualisys(work, muts):
    _qualisys_case(work, muts)


@need_qca
@pytest.mark.slow
@SLOW
@given(st.lists(mutation(), min_size=1, max_size=4))
def test_fuzz_qualisys_slow(work, muts):
    _qualisys_case(work, muts)


def _controller_case(work, muts):
    p = work / "controller.json"
    p.write_bytes(mutate_bytes((REPO / "configs" / "controllers" / "stand.json").read_bytes(),
                               muts))
    check_reader(load_controller, p)


@FAST
@given(st.lists(mutation(), min_size=1, max_size=3))
def test_fuzz_controller(work, muts):
    _controller_case(work, muts)


@pytest.mark.slow
@SLOW
@given(st.lists(mutation(), min_size=1, max_size=4))
def test_fuzz_controller_slow(work, muts):
    _controller_case(work, muts)


@functools.cache
def bvh_seed():
    return _bvh_text()


@functools.cache
def asf_seed():
    return (MOCAP / "cmu" / "11.asf").read_bytes(), _amc_text()


def _bvh_case(work, seed, unit, muts):
    p = work / "clip.bvh"
    p.write_bytes(mutate_bytes(seed, muts))
    check_reader(load_clip, p, unit=unit)


@need_data
@FAST
@given(st.sampled_from(("auto", "cm")), st.lists(mutation(), min_size=1, max_size=3))
def test_fuzz_bvh(work, unit, muts):
    _bvh_case(work, bvh_seed(), unit, muts)


@need_data
@pytest.mark.slow
@SLOW
@given(st.sampled_from(("auto", "cm")), st.lists(mutation(), min_size=1, max_size=4))
def test_fuzz_bvh_slow(work, unit, muts):
    _bvh_case(work, bvh_seed(), unit, muts)


def _asf_case(work, seed, which, muts):
    asf, amc = seed
    d = work / "asfamc"
    d.mkdir(exist_ok=True)
    (d / "11.asf").write_bytes(mutate_bytes(asf, muts) if which == "asf" else asf)
    (d / "11_01.amc").write_bytes(mutate_bytes(amc, muts) if which == "amc" else amc)
    check_reader(load_clip, d / "11_01.amc", names=["11.asf", "11_01.amc"])


@need_data
@FAST
@given(st.sampled_from(("asf", "amc")), st.lists(mutation(), min_size=1, max_size=3))
def test_fuzz_asf_amc(work, which, muts):
    _asf_case(work, asf_seed(), which, muts)


@need_data
@pytest.mark.slow
@SLOW
@given(st.sampled_from(("asf", "amc")), st.lists(mutation(), min_size=1, max_size=4))
def test_fuzz_asf_amc_slow(work, which, muts):
    _asf_case(work, asf_seed(), which, muts)


# ------------------------------------------------------------------- npz readers


@functools.cache
def motion_seed():
    return _motion_arrays()


def _motion_case(work, seed, muts):
    d = work / "motion"
    d.mkdir(exist_ok=True)
    p = d / "motion.npz"
    write_npz(p, seed, muts)
    check_reader(load_motion, p)
    truth = d / "truth.npz"
    if not truth.exists():
        save_motion(truth, **seed)
    # evaluate reads either side with its own reader (any npz with joints and fps)
    check_reader(evaluate_files, p, truth, names=["motion.npz"])
    check_reader(evaluate_files, truth, p, names=["motion.npz"])


@FAST
@given(st.lists(npz_mutation(), min_size=1, max_size=3))
def test_fuzz_motion(work, muts):
    _motion_case(work, motion_seed(), muts)


@pytest.mark.slow
@SLOW
@given(st.lists(npz_mutation(), min_size=1, max_size=4))
def test_fuzz_motion_slow(work, muts):
    _motion_case(work, motion_seed(), muts)


@pytest.fixture(scope="module")
def capture_seed(tmp_path_factory):
    rng = np.random.default_rng(0)
    masks = (rng.uniform(size=(2, 3, 6, 8)) < 0.3).astype(np.uint8)
    d = tmp_path_factory.mktemp("capseed") / "cap"
    write_capture(d, _cams(), masks, 30.0, rng.normal(size=(15, 3)),
                  rng.normal(size=(4, 15, 3)), 60.0)
    return d


CAPTURE_MEMBERS = ("cameras.json", "init.json", "masks.npz", "truth.npz")


def _capture_case(work, seed, member, text_muts, npz_muts, remove):
    d = work / "cap"
    if d.exists():
        shutil.rmtree(d)
    shutil.copytree(seed, d)
    p = d / member
    if remove:
        p.unlink()
    elif member.endswith(".json"):
        p.write_bytes(mutate_bytes(p.read_bytes(), text_muts))
    else:
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        write_npz(p, arrays, npz_muts)
    check_reader(load_capture, d, names=[member, "cap"])


@FAST
@given(st.sampled_from(CAPTURE_MEMBERS), st.lists(mutation(), min_size=1, max_size=3),
       st.lists(npz_mutation(), min_size=1, max_size=3), st.booleans().map(lambda b: False))
def test_fuzz_capture(work, capture_seed, member, text_muts, npz_muts, remove):
    _capture_case(work, capture_seed, member, text_muts, npz_muts, remove)


@pytest.mark.slow
@SLOW
@given(st.sampled_from(CAPTURE_MEMBERS), st.lists(mutation(), min_size=1, max_size=4),
       st.lists(npz_mutation(), min_size=1, max_size=4), st.integers(0, 9).map(lambda i: i == 0))
def test_fuzz_capture_slow(work, capture_seed, member, text_muts, npz_muts, remove):
    _capture_case(work, capture_seed, member, text_muts, npz_muts, remove)


# ------------------------------------------------------------------- the mutations work


def test_mutations_change_files_and_hit_errors(work):
    """The mutators are not no-ops: each kind changes a file, and the readers do reject
    the typical damage with their own message."""
    seed = SCENE.encode()
    for kind in MUTATIONS:
        assert mutate_bytes(seed, [(kind, 12345, 7, "nan")]) != seed, kind
    p = work / "bad.yaml"
    p.write_bytes(mutate_bytes(seed, [("number", 3, 0, "nan")]))  # mass: nan
    e = check_reader(load_scene, p)
    assert isinstance(e, ValueError) and "must be finite" in str(e)
    p = work / "bad_motion.npz"
    write_npz(p, motion_seed(), [("nan", 4 * 7, 0, "")])  # a NaN somewhere in a float key
    e = check_reader(load_motion, p)
    assert isinstance(e, ValueError) and "NaN" in str(e)


# ------------------------------------------------------------------- the command line


def test_commands_turn_damaged_files_into_one_line(tmp_path):
    """One damaged file per reader family, each given to a command that reads it: exit
    status 2, nothing on stdout, exactly one line on stderr naming the file (the
    commands run side by side: each costs seconds of imports)."""
    good_motion = tmp_path / "good.npz"
    save_motion(good_motion, **motion_seed())
    scene = tmp_path / "scene.yaml"
    scene.write_bytes(mutate_bytes(SCENE.encode(), [("number", 2, 0, "1e999")]))  # mass: inf
    motion = tmp_path / "motion.npz"
    write_npz(motion, motion_seed(), [("bytes", 200, 0x7F, "")])
    cap = tmp_path / "cap"
    rng = np.random.default_rng(1)
    write_capture(cap, _cams(), (rng.uniform(size=(2, 3, 6, 8)) < 0.3).astype(np.uint8), 30.0,
                  rng.normal(size=(15, 3)))
    cams = cap / "cameras.json"
    cams.write_bytes(mutate_bytes(cams.read_bytes(), [("number", 9, 0, "Infinity")]))
    cases = {"scene": (["simulate", str(scene), "--out", str(tmp_path / "sim"), "--no-preview",
                        "--no-progress"], scene.name),
             "motion": (["evaluate", str(motion), str(good_motion)], motion.name),
             "capture": (["track", str(cap), "--out", str(tmp_path / "trk"), "--method", "pf",
                          "--prior", "smooth"], "cameras.json")}
    if MOCAP.is_dir():
        bvh = tmp_path / "clip.bvh"
        bvh.write_bytes(mutate_bytes(bvh_seed(), [("delete_line", 20, 0, "")]))  # a "{"
        cases["bvh"] = (["evaluate", str(good_motion), str(bvh)], bvh.name)
        d = tmp_path / "asf"
        d.mkdir()
        asf, amc = asf_seed()
        i = asf.index(b"begin")  # the first bone's length
        i = asf.index(b"length ", i) + len(b"length ")
        (d / "11.asf").write_bytes(asf[:i] + b"nan" + asf[asf.index(b"\n", i):])
        (d / "11_01.amc").write_bytes(amc)
        cases["asf"] = (["evaluate", str(good_motion), str(d / "11_01.amc")], "11.asf")
    if QCA.is_file():
        qca = tmp_path / "Calib.qca.txt"
        qca.write_bytes(QCA.read_bytes().replace(b'r11="0.5536', b'r11="x0.5536', 1))
        cases["qualisys"] = (["calibrate", "--qualisys", str(qca), "--out",
                              str(tmp_path / "cameras.json")], qca.name)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = {k: subprocess.Popen([sys.executable, "-m", "physcap_jax", *argv],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=env, cwd=tmp_path)
             for k, (argv, _) in cases.items()}
    for k, p in procs.items():
        out, err = p.communicate(timeout=300)
        command, name = cases[k][0][0], cases[k][1]
        assert p.returncode == 2, (k, p.returncode, err[-2000:])
        assert out == "", (k, out)
        lines = err.splitlines()
        assert len(lines) == 1 and err.endswith("\n"), (k, err)
        assert lines[0].startswith(f"physcap {command}: error: ") and name in lines[0], (k, err)
        assert "Traceback" not in err
    assert not (tmp_path / "sim").exists() and not (tmp_path / "trk").exists()


def test_scene_numbers_are_bounded(work):
    """Finite but absurd numbers (1e308: overflow in the inertias and normalisations of the
    model build) are refused by the reader, naming the field."""
    p = work / "huge.yaml"
    p.write_text(SCENE.replace("size: [0.1]", "size: [1e308]"))
    e = check_reader(load_scene, p)
    assert isinstance(e, ValueError) and "objects[1].size" in str(e) and "1e+09" in str(e)


def _scene_build_case(work, muts):
    """A mutated scene that loads goes through simulate's host-side checks and the world
    build (everything before compilation) with one-line errors only."""
    from physcap_jax.app import simulate as sim_app

    d = work / "build"
    d.mkdir(exist_ok=True)
    p = d / "scene.yaml"
    p.write_bytes(mutate_bytes(SCENE.encode(), muts))

    def build(path):
        scene = load_scene(path)
        _, body = sim_app._validate(scene, d / "out", None)
        sim_app._scene_world(scene, body)

    check_reader(build, p)


@pytest.mark.slow
@settings(max_examples=300, **_COMMON)
@given(st.lists(mutation(), min_size=1, max_size=2))
def test_fuzz_scene_build_slow(work, muts):
    _scene_build_case(work, muts)
