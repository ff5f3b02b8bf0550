"""The example scenes in configs/ and the bundled demo scene are valid scene files, and
configs/ holds examples that differ from the bundled one (one home for the demo scene)."""

from pathlib import Path

import pytest

from physcap_jax.io.scene import load_scene

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
PACKAGED = Path(__file__).resolve().parents[1] / "physcap_jax" / "configs" / "demo.yaml"


def test_there_are_examples():
    assert len(CONFIGS) >= 2


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_example_scene_loads_and_differs_from_the_demo(path):
    scene = load_scene(path)
    assert scene.duration > 0
    assert path.read_bytes() != PACKAGED.read_bytes()
    assert scene.to_dict() != load_scene(PACKAGED).to_dict()


def test_packaged_demo_is_the_one_the_demo_runs():
    from physcap_jax.app.simulate import demo_scene_path

    assert demo_scene_path().resolve() == PACKAGED.resolve()
    assert load_scene(demo_scene_path()).body == "vondrak18"
