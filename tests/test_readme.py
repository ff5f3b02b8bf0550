"""The README's library example runs exactly as written and prints what it says."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_readme_has_one_library_example():
    assert len(_python_blocks()) == 1


@pytest.mark.slow
def test_readme_example_runs():
    out = subprocess.run([sys.executable, "-c", _python_blocks()[0]], capture_output=True,
                         text=True, timeout=900, check=True).stdout.split("\n")
    head, grad_shape = out[0].split(" ", 1)
    assert 1.5 < float(head) < 1.7 and grad_shape == "(37,)"   # standing head height, 37 DOFs
    heights = [float(x) for x in out[1].strip("[] ").split()]
    assert len(heights) == 4
    assert all(a < b for a, b in zip(heights[:3], heights[1:3])), heights
    assert heights[0] < 1.3 < 1.6 < heights[3]   # motors off early: fallen; never off: stands
    shape, ll = out[2].split(") ", 1)
    assert shape == "(4, 1, 90, 160"
    ll = [float(x) for x in ll.strip("[] ").split()]
    assert ll[0] < ll[1] < ll[2] and ll[3] == max(ll)  # the closer to world 4, the likelier
    errs = [float(x) for x in out[3].strip("[] ").split(",")]
    assert errs[0] > errs[1] > errs[2] and errs[0] > 200 and errs[2] < 20  # mm
