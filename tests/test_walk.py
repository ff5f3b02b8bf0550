"""The bundled walking controller configs/controllers/walk.json (thesis 5.4,
SIMBICON-style): its file is what scripts/build_walk.py writes, its structure is the
thesis' 4-state cycle with mirrored sides, and a short `physcap replay` walks forward
without falling. The 40 s checks in the changed worlds of configs/envs/ are
`@pytest.mark.slow` (scripts/walk_robustness.py prints them as a table)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from physcap_jax.app.controller import controller_from_file
from physcap_jax.app.replay import replay
from physcap_jax.body.models import get_body_model
from physcap_jax.io.controller import controller_to_dict, load_controller

ROOT = Path(__file__).resolve().parents[1]
WALK = ROOT / "configs" / "controllers" / "walk.json"
ENVS = ("slope_up5", "slope_down5", "friction03", "step_down10", "carry13kg")


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def walk():
    return load_controller(WALK)


def test_file_is_what_the_build_script_writes(walk):
    _, _, cf = _script("build_walk").controller()
    built = json.loads(json.dumps(controller_to_dict(cf)))
    on_disk = json.loads(WALK.read_text())
    assert built == on_disk


def test_push_variant_is_what_the_build_script_writes():
    """configs/controllers/walk_push.json: the parameter vector of
    scripts/walk_push_theta.json with heading "stance_foot" and ankles "joint"."""
    bw = _script("build_walk")
    bw.HEADING, bw.ANKLES = "stance_foot", "joint"
    theta = json.loads((ROOT / "scripts" / "walk_push_theta.json").read_text())
    _, _, cf = bw.controller(theta)
    on_disk = json.loads((ROOT / "configs" / "controllers" / "walk_push.json").read_text())
    assert json.loads(json.dumps(controller_to_dict(cf))) == on_disk
    assert "heading" not in on_disk and "ankles" not in on_disk


def _mirror(names, v):
    """Swap r_/l_ DOFs; x and z angles change sign (the sagittal plane is x-z)."""
    idx = {n: i for i, n in enumerate(names)}
    out = np.empty_like(v)
    for n, i in idx.items():
        m = "l_" + n[2:] if n.startswith("r_") else "r_" + n[2:] if n.startswith("l_") else n
        sign = 1.0 if n.endswith("_y") else -1.0
        out[idx[m]] = sign * v[i]
    return out


def test_structure_is_the_thesis_cycle_with_mirrored_sides(walk):
    st, p = controller_from_file(walk)
    assert st.kinds == ("time", "left", "time", "right")
    assert st.stance == ("right", "right", "left", "left")
    assert st.loop == 0 and st.encoding == "angles"
    names = get_body_model("vondrak18").dof_names()[6:]
    t = np.asarray(p.target, float)
    # the non-sagittal DOFs of the spine, neck, clavicle are 0, so mirroring is exact
    np.testing.assert_allclose(t[2], _mirror(names, t[0]), atol=1e-6)
    np.testing.assert_allclose(t[3], _mirror(names, t[1]), atol=1e-6)
    for k in ("alpha", "softness", "balance", "root_target"):
        a = np.asarray(getattr(p, k))
        np.testing.assert_array_equal(a[0], a[2], err_msg=k)
        np.testing.assert_array_equal(a[1], a[3], err_msg=k)
    d = np.asarray(p.duration)
    assert d[0] == d[2] and 0.1 <= d[0] <= 0.6
    # it starts moving forward (+x, the way the body faces)
    assert np.asarray(p.qdot0)[0] > 0.3


@pytest.fixture(scope="module")
def short_walk(tmp_path_factory):
    out = tmp_path_factory.mktemp("walk")
    replay(WALK, out, seconds=5.0, preview=False, progress=False)
    with np.load(out / "motion.npz") as z:
        return {k: z[k] for k in z.files}


def test_short_replay_walks_forward_without_falling(short_walk):
    m = short_walk
    com = m["com"]
    head = m["body_pos"][:, get_body_model("vondrak18").part_names.index("head")]
    assert np.isfinite(com).all()
    assert head[:, 2].min() > 0.6 * head[0, 2]  # the push test's fall criterion
    # >= 3.5 m of horizontal travel in 5 s from the start (0.7 m/s including the first
    # step; standing or falling cannot pass; measured: 7.17 m, 7.07 m of it forward)
    assert np.linalg.norm(com[-1, :2] - com[0, :2]) >= 3.5
    assert com[-1, 0] - com[0, 0] >= 3.0  # mostly forward (+x, the way it faces)
    # it steps: the FSM goes through all four states, both feet take turns
    assert set(np.unique(m["controller_state"])) == {0, 1, 2, 3}


@pytest.mark.slow
@pytest.mark.parametrize("world", ("flat",) + ENVS)
def test_walks_40_s_in_changed_worlds(world):
    rob = _script("walk_robustness")
    env = None if world == "flat" else ROOT / "configs" / "envs" / f"{world}.yaml"
    row = rob.run_world(WALK, env, 40.0)
    assert row["up"], row
    assert row["distance_m"] > 10.0, row  # still walking, not standing



def test_push_test_progress_counts_any_direction_on_the_ground():
    """The push test's walk progress (`app.pushtest.ground_distance`) is the distance
    covered on the ground whatever the direction: sideways or backwards counts as much
    as forwards, height does not count, and gravity decides what "the ground" is."""
    from physcap_jax.app.pushtest import ground_distance

    g = np.array([0.0, 0.0, -9.81])
    moved = np.array([[3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [-3.0, 0.0, 0.5], [0.0, 0.0, 2.0],
                      [3.0, 4.0, -1.0]])
    np.testing.assert_allclose(ground_distance(moved, g), [3.0, 3.0, 3.0, 0.0, 5.0])
    # gravity along -x: motion along x is vertical
    np.testing.assert_allclose(ground_distance(moved, [-9.81, 0.0, 0.0]),
                               [0.0, 3.0, 0.5, 2.0, np.hypot(4.0, 1.0)])


def test_fall_heights_count_from_the_ground_plane():
    """`app.pushtest.ground_height`: a point's height above a sloped ground is its
    distance from that plane (a walk down a slope loses world z, not height), z without
    a plane."""
    from types import SimpleNamespace

    from physcap_jax.app.pushtest import ground_height

    a = np.deg2rad(5.0)
    slope = SimpleNamespace(topo=SimpleNamespace(nplane=1),
                            plane_normal=np.array([[np.sin(a), 0.0, np.cos(a)]]),
                            plane_offset=np.array([0.0]))
    # 1.5 m above the slope's surface, 10 m down the slope
    x = 10.0
    surface = np.array([x, 0.0, -x * np.tan(a)])
    p = surface + 1.5 * slope.plane_normal[0]
    np.testing.assert_allclose(ground_height(slope, p[None]), [1.5], atol=1e-12)
    assert p[2] < 0.6 * 1.5  # by world z it would count as fallen
    flat = SimpleNamespace(topo=SimpleNamespace(nplane=0))
    np.testing.assert_allclose(ground_height(flat, p[None]), [p[2]])
