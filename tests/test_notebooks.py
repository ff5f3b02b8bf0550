"""The tutorial notebooks (notebooks/*.ipynb) run top to bottom without an error, in a
kernel on this interpreter, and the numbers they print satisfy their checks.

Each notebook's last cell asserts its own checks and prints ``RESULTS {json}``; the tests
read that line back and assert the same bounds here, so a notebook whose checks were
loosened or removed still fails. The notebooks are stored without outputs.
"""

import json
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"

# appended to every executed copy: which interpreter, package and backend the kernel used
_PROBE = """import json as _json, sys as _sys
import matplotlib as _mpl, physcap_jax as _pj
print("KERNEL " + _json.dumps({"prefix": _sys.prefix, "executable": _sys.executable,
                               "package": _pj.__file__, "backend": _mpl.get_backend()}))"""


def _kernel_manager(spec_root: Path):
    """A KernelManager whose "python3" kernel is this interpreter's ipykernel (a kernelspec
    written under spec_root, so that a user-level "python3" spec cannot shadow it)."""
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    spec = spec_root / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "physcap_jax tests", "language": "python"}))
    ksm = KernelSpecManager(kernel_dirs=[str(spec_root)], ensure_native_kernel=False)
    return KernelManager(kernel_name="python3", kernel_spec_manager=ksm)


def _tagged(outputs, tag):
    """The JSON object printed on a line "TAG {...}" in a cell's stream outputs."""
    for out in outputs:
        if out.get("output_type") == "stream" and out.get("name") == "stdout":
            for line in out["text"].splitlines():
                if line.startswith(tag + " "):
                    return json.loads(line[len(tag) + 1:])
    raise AssertionError(f"no {tag} line in the cell's output: {outputs}")


def run_notebook(name: str, tmp_path, monkeypatch):
    """Execute notebooks/<name> in a fresh kernel; returns (RESULTS dict, seconds)."""
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    for cell in nb.cells:  # stored without outputs (they would be stale and bloat git)
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, (name, cell.source[:60])
    nb.cells.append(nbformat.v4.new_code_cell(_PROBE))
    client = NotebookClient(nb, timeout=600, kernel_name="python3",
                            km=_kernel_manager(tmp_path / "kernels"),
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    t = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first failing cell
    seconds = time.perf_counter() - t
    code = [c for c in nb.cells if c.cell_type == "code"]
    for cell in code:
        errors = [o for o in cell.outputs if o.get("output_type") == "error"]
        assert not errors, (name, cell.source[:60], errors)
        assert cell.execution_count is not None, (name, cell.source[:60])
    kernel = _tagged(code[-1].outputs, "KERNEL")
    assert Path(kernel["prefix"]).resolve() == Path(sys.prefix).resolve(), kernel
    assert Path(kernel["package"]).resolve().is_relative_to(ROOT / "physcap_jax"), kernel
    assert kernel["backend"].lower() == "agg", kernel
    print(f"{name}: executed in {seconds:.1f} s by {kernel['executable']}")
    return _tagged(code[-2].outputs, "RESULTS"), seconds


@pytest.mark.slow
def test_simulate_and_differentiate_notebook(tmp_path, monkeypatch):
    r, _ = run_notebook("01_simulate_and_differentiate.ipynb", tmp_path, monkeypatch)
    assert r["nonfinite"] is False
    # on ice (mu 0.1) the body slides upright: pelvis x within 10 % of the sliding block
    # v0 T - mu g T^2 / 2, and the ground carries the body weight within 5 %
    assert r["slide_error"] < 0.10, r
    assert abs(r["support_ratio"] - 1.0) < 0.05, r
    # ... and stays upright, while on the grippiest ground (mu 1) it tips over its toes
    assert abs(r["pelvis_z_slippery"] - r["pelvis_z_start"]) < 0.05, r
    assert r["pelvis_z_grippy"] < r["pelvis_z_start"] - 0.3, r
    # jax.grad through 15 contact steps against a central difference (eps 1e-2), and
    # between 0 and the frictionless derivative 15 dt
    assert r["grad_rel_error"] < 0.05, r
    assert 0.0 < r["grad_ad"] < r["grad_bound"], r
    assert r["grad_bound"] == pytest.approx(15 / 120)


@pytest.mark.slow
def test_vision_notebook(tmp_path, monkeypatch):
    r, _ = run_notebook("02_vision.ipynb", tmp_path, monkeypatch)
    # soft silhouettes thresholded at 0.5 against exact ray casting, 160 x 90
    assert r["iou_min"] >= 0.95 and r["iou_mean"] >= 0.98, r
    # the likelihood landscape along one joint angle peaks at the true angle (grid step
    # 0.025 rad) for every mask sharpness, and falls off on both sides
    assert len(r["peak_offset"]) >= 2, r
    for off in r["peak_offset"].values():
        assert abs(off) <= 0.03, r
    for drop in r["drop_at_edges"].values():
        assert min(drop) > 0.02, r
