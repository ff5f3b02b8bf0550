"""Tests of the peer-engine throughput benchmarks (MuJoCo C, MuJoCo batched, MJX)."""

import importlib.util
import json
import math
import os
from pathlib import Path

import numpy as np
import psutil
import pytest

pytest.importorskip("mujoco")

from physcap_jax.bench import peers  # noqa: E402
from physcap_jax.bench.sim import peak_rss_mb  # noqa: E402

_SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_peers.py"


@pytest.fixture(scope="module")
def xml() -> str:
    return str(peers.reference_model_path())


def _check_throughput(result: dict, reference: str) -> None:
    assert result["reference"] == reference
    assert math.isfinite(result["per_s"]) and result["per_s"] > 0
    assert result["compile_s"] == 0.0


def test_reference_model_path_default_is_shared_humanoid(xml):
    assert Path(xml).name == "humanoid_floorall.xml"
    assert Path(xml).is_file()


def test_reference_model_path_uses_env(monkeypatch, tmp_path):
    folder = tmp_path / "data" / "reference_models"
    folder.mkdir(parents=True)
    (folder / "box.xml").write_text("<mujoco/>")
    monkeypatch.setenv("PHYSCAP_SHARED", str(tmp_path))
    assert peers.reference_model_path("box.xml") == folder / "box.xml"
    with pytest.raises(FileNotFoundError, match="PHYSCAP_SHARED"):
        peers.reference_model_path("missing.xml")


def test_peak_rss_mb_is_at_least_current_rss():
    current_mb = psutil.Process().memory_info().rss / 2**20
    peak = peak_rss_mb()
    # a unit error (bytes or KiB) would be off by a factor of 1024
    assert current_mb * 0.99 <= peak < 100 * current_mb


def test_load_overrides_timestep(xml):
    assert peers.load_model(xml, None).opt.timestep == pytest.approx(0.005)
    assert peers.load_model(xml, 0.002).opt.timestep == pytest.approx(0.002)


def test_perturbed_qpos_moves_only_hinges_and_is_seeded(xml):
    model = peers.load_model(xml, None)
    qpos = peers.perturbed_qpos(model, 64)
    assert qpos.shape == (64, model.nq)
    np.testing.assert_array_equal(qpos[:, :7], np.tile(model.qpos0[:7], (64, 1)))
    noise = qpos[:, 7:] - model.qpos0[7:]
    assert 0.008 < noise.std() < 0.012
    np.testing.assert_array_equal(qpos, peers.perturbed_qpos(model, 64))


def test_mujoco_single_thread(xml):
    result = peers.mujoco_single_thread(xml, steps=300)
    _check_throughput(result, "mujoco-c-1thread humanoid_floorall.xml")


@pytest.mark.parametrize("method", ["auto", "threadpool"])
def test_mujoco_batch(xml, method):
    result = peers.mujoco_batch(xml, nworld=8, steps=20, method=method)
    _check_throughput(result, "mujoco-c-batch8 humanoid_floorall.xml")
    assert result["nthread"] == os.cpu_count()
    expected = "batch" if peers.has_batch_api() else "threadpool"
    assert result["method"] == (expected if method == "auto" else method)


def test_mujoco_batch_rejects_unknown_method(xml):
    with pytest.raises(ValueError, match="method"):
        peers.mujoco_batch(xml, nworld=2, steps=1, method="gpu")


def test_script_prints_one_json_object_per_line(capsys):
    spec = importlib.util.spec_from_file_location("bench_peers", _SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    argv = ["--single-steps", "200", "--steps", "5", "--batch", "4", "--skip-mjx"]
    assert script.main(argv) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["name"], r["batch"]) for r in rows] == [
        ("mujoco-c-1thread humanoid_floorall.xml", 1),
        ("mujoco-c-batch4 humanoid_floorall.xml", 4),
    ]
    for row in rows:
        assert row["unit"] == "steps" and row["per_s"] > 0 and row["peak_rss_mb"] > 0
    assert script.main(["--model", "missing.xml"]) == 2
    assert "missing.xml" in capsys.readouterr().err


@pytest.mark.slow
def test_mjx_batch(xml):
    jax = pytest.importorskip("jax")
    result = peers.mjx_batch(xml, batch=4, steps=5)
    assert result["reference"] == f"mjx-{jax.default_backend()}-batch4 humanoid_floorall.xml"
    assert math.isfinite(result["per_s"]) and result["per_s"] > 0
    assert result["compile_s"] > 0
