"""Scene file parsing and validation (docs/formats.md, "Scene file")."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
import yaml

from physcap_jax.io.scene import (
    PART_NAMES,
    Environment,
    Ground,
    Scene,
    StaticBox,
    environment_from_dict,
    load_environment,
    load_scene,
    parse_scene,
    resolve_part,
)
from physcap_jax.math.rotations import rpy_to_mat_np

SPEC_EXAMPLE = """\
body: vondrak18            # vondrak13 | vondrak18 | none (objects only)
height: 1.75               # m, scales the body model
mass: 75.0                 # kg
dt: 0.0083333              # s
duration: 5.0              # s
seed: 0
environment:
  ground: {normal: [0, 0, 1], offset: 0.0, friction: 1.0, restitution: 0.0}
  boxes:                   # static boxes: stairs, ledges, platforms
    - {center: [1.0, 0, 0.1], size: [0.3, 1.0, 0.2], rpy: [0, 0, 0], friction: 1.0}
objects:                   # free rigid bodies besides the character
  - {shape: box, size: [0.2, 0.2, 0.2], mass: 1.0, pos: [0, 0, 1], quat: [1, 0, 0, 0],
     vel: [0, 0, 0], angvel: [0, 0, 0], friction: 1.0}
initial:                   # "stand" | {q: [...]} | {joints_file: init.json}
  pose: stand
  velocity: zero
controller:                # passive | hold | {file: controller.json}
  type: hold               # hold = motors keep the initial joint angles
  alpha: 0.1
  softness: 0.0001
  gamma: 120.0
pushes:
  - {body: torso, force: [0, 200, 0], start: 1.0, duration: 0.4}
"""


def write(tmp_path, text: str, name: str = "scene.yaml") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_spec_example_parses(tmp_path):
    s = load_scene(write(tmp_path, SPEC_EXAMPLE))
    assert s.body == "vondrak18" and s.height == 1.75 and s.mass == 75.0
    assert s.dt == pytest.approx(0.0083333) and s.duration == 5.0 and s.seed == 0
    assert s.environment.ground == Ground((0.0, 0.0, 1.0), 0.0, 1.0, 0.0)
    (box,) = s.environment.boxes
    assert box.center == (1.0, 0.0, 0.1) and box.size == (0.3, 1.0, 0.2)
    (obj,) = s.objects
    assert obj.shape == "box" and obj.pos == (0.0, 0.0, 1.0) and obj.restitution == 0.0
    assert s.initial.pose == "stand" and s.initial.velocity == "zero"
    assert s.controller.type == "hold" and s.controller.softness == pytest.approx(1e-4)
    (push,) = s.pushes
    # `torso` is vondrak18's thorax (docs/formats.md) and is stored canonically.
    assert push.body == "thorax" and push.force == (0.0, 200.0, 0.0)
    assert push.start == 1.0 and push.duration == 0.4 and push.point == (0.0, 0.0, 0.0)
    assert s.source.endswith("scene.yaml")


def test_defaults_filled():
    s = parse_scene({}, "empty.yaml")
    assert s == Scene(source="empty.yaml")
    assert s.body == "vondrak18" and s.height == 1.75 and s.mass == 75.0
    assert s.dt == pytest.approx(1 / 120) and s.duration == 5.0 and s.seed == 0
    assert s.environment == Environment(Ground((0.0, 0.0, 1.0), 0.0, 1.0, 0.0), ())
    assert s.objects == () and s.pushes == ()
    assert s.initial.pose == "stand" and s.initial.q is None
    assert s.controller.type == "hold" and s.controller.alpha == 0.1
    assert s.controller.gamma == 120.0 and s.controller.file is None
    assert s.n_steps == 600


@pytest.mark.parametrize("dt,duration,steps", [
    (0.0083333, 5.0, 600),  # SPEC's rounded 1/120 s: 600.0024 steps -> 600
    (1 / 120, 5.0, 600), (0.01, 1.0, 100), (0.01, 1.005, 101), (0.03, 1.0, 34),
    (0.05, 0.01, 1)])
def test_step_count_rounds_only_within_a_hundredth_of_a_step(dt, duration, steps):
    s = parse_scene({"dt": dt, "duration": duration}, "steps.yaml")
    assert s.n_steps == steps


def test_item_defaults():
    s = parse_scene({
        "environment": {"boxes": [{"size": [1, 1, 1]}]},
        "objects": [{"shape": "sphere"}, {"shape": "capsule", "size": [0.1, 0.5]}],
        "pushes": [{"body": "head", "force": [1, 0, 0], "duration": 0.1}],
    }, "s.yaml")
    (box,) = s.environment.boxes
    assert box.center == (0.0, 0.0, 0.0) and box.rpy == (0.0, 0.0, 0.0)
    assert box.friction == 1.0 and box.restitution == 0.0
    assert s.objects[0].size == (0.1,) and s.objects[0].mass == 1.0
    assert s.objects[0].quat == (1.0, 0.0, 0.0, 0.0) and s.objects[0].vel == (0.0, 0.0, 0.0)
    assert s.objects[1].size == (0.1, 0.5)
    assert s.pushes[0].start == 0.0


def test_frozen():
    s = parse_scene({}, "s.yaml")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.height = 2.0  # type: ignore[misc]


def test_normalisation():
    s = parse_scene({
        "environment": {"ground": {"normal": [0, 0, 2], "offset": 0.5}},
        "objects": [{"shape": "box", "quat": [2, 0, 0, 0]}],
    }, "s.yaml")
    assert s.environment.ground.normal == (0.0, 0.0, 1.0)
    assert s.objects[0].quat == (1.0, 0.0, 0.0, 0.0)


def test_no_ground():
    s = parse_scene({"environment": {"ground": None}}, "s.yaml")
    assert s.environment.ground is None


def test_yaml_exponent_without_dot(tmp_path):
    # PyYAML reads 1e-4 as a string; it must still count as a number.
    s = load_scene(write(tmp_path, "controller: {softness: 1e-4}\n"))
    assert s.controller.softness == pytest.approx(1e-4)


def test_controller_forms(tmp_path):
    (tmp_path / "sub").mkdir()
    path = write(tmp_path, "controller: {file: ctrl.json}\n", "sub/scene.yaml")
    s = load_scene(path)
    assert s.controller.type == "file"
    assert s.controller.file == os.path.join(str(tmp_path), "sub", "ctrl.json")
    assert parse_scene({"controller": "passive"}, "s.yaml").controller.type == "passive"
    s = parse_scene({"controller": {"type": "file", "file": "/abs/c.json"}}, "s.yaml")
    assert s.controller.file == "/abs/c.json"


def test_initial_forms(tmp_path):
    s = parse_scene({"initial": {"pose": {"q": [0, 0, 1, 1, 0, 0, 0]}}}, "s.yaml")
    assert s.initial.pose is None and s.initial.q == (0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0)
    s = parse_scene({"initial": "stand"}, "s.yaml")
    assert s.initial.pose == "stand"
    s = parse_scene({"initial": {"q": [1, 2]}}, "s.yaml")
    assert s.initial.q == (1.0, 2.0)
    path = write(tmp_path, "initial: {pose: {joints_file: init.json}}\n")
    s = load_scene(path)
    assert s.initial.joints_file == os.path.join(str(tmp_path), "init.json")
    assert s.initial.pose is None


def test_vondrak13_parts():
    s = parse_scene({"body": "vondrak13", "pushes": [
        {"body": "torso", "force": [0, 1, 0], "duration": 0.1},
        {"body": "l_clavicle", "force": [0, 1, 0], "duration": 0.1, "point": [0, 0, 0.1]},
    ]}, "s.yaml")
    assert [p.body for p in s.pushes] == ["torso", "l_clavicle"]
    assert s.pushes[1].point == (0.0, 0.0, 0.1)


def test_part_names_and_resolve():
    # the SPEC part order (motion.npz body_pos/body_quat/contact), written out
    assert PART_NAMES["vondrak18"] == (
        "pelvis", "abdomen", "thorax", "head", "r_upper_arm", "r_forearm", "r_hand",
        "l_upper_arm", "l_forearm", "l_hand", "r_thigh", "r_shin", "r_foot", "r_toes",
        "l_thigh", "l_shin", "l_foot", "l_toes")
    assert PART_NAMES["vondrak13"] == (
        "pelvis", "torso", "head", "r_clavicle", "r_upper_arm", "r_forearm", "l_clavicle",
        "l_upper_arm", "l_forearm", "r_thigh", "r_shin", "l_thigh", "l_shin")
    assert resolve_part("vondrak18", "torso") == 2
    assert resolve_part("vondrak13", "torso") == 1
    assert resolve_part("vondrak18", "l_toes") == 17
    with pytest.raises(ValueError, match="r_toes"):
        resolve_part("vondrak13", "r_toes")


def test_rpy_convention():
    # Yaw of 90 degrees takes x to y.
    np.testing.assert_allclose(rpy_to_mat_np((0, 0, math.pi / 2)) @ [1, 0, 0], [0, 1, 0],
                               atol=1e-12)
    # Roll is applied first, then pitch, then yaw, all about fixed axes.
    r, p, y = 0.3, -0.2, 1.1
    rx = rpy_to_mat_np((r, 0, 0))
    ry = rpy_to_mat_np((0, p, 0))
    rz = rpy_to_mat_np((0, 0, y))
    np.testing.assert_allclose(rpy_to_mat_np((r, p, y)), rz @ ry @ rx, atol=1e-12)
    # a static box's rotation is its rpy's
    box = StaticBox(center=(0.0, 0.0, 0.0), size=(1.0, 1.0, 1.0), rpy=(r, p, y))
    np.testing.assert_array_equal(box.rotation(), rpy_to_mat_np((r, p, y)))
    c, s = math.cos(p), math.sin(p)
    np.testing.assert_allclose(ry, [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-15)


def test_to_dict_round_trip():
    s = parse_scene(yaml.safe_load(SPEC_EXAMPLE), "a.yaml")
    d = s.to_dict()
    s2 = parse_scene(yaml.safe_load(yaml.safe_dump(d)), "a.yaml")
    assert s2 == s
    env = environment_from_dict(s.environment.to_dict(), "c.json", "environment")
    assert env == s.environment


def test_environment_file(tmp_path):
    p = write(tmp_path, "ground: {offset: 0.1}\nboxes: [{size: [1, 1, 1]}]\n", "env.yaml")
    env = load_environment(p)
    assert env.ground.offset == 0.1 and len(env.boxes) == 1
    p = write(tmp_path, "environment: {ground: {friction: 0.2}}\n", "env2.yaml")
    assert load_environment(p).ground.friction == 0.2
    p = write(tmp_path, "ground: {frictoin: 0.2}\n", "env3.yaml")
    with pytest.raises(ValueError, match=r"env3\.yaml: ground\.frictoin: unknown key"):
        load_environment(p)


# (YAML text, field path that must be named in the message)
BAD_SCENES = [
    ("body: vondrak99\n", "body"),
    ("height: 0.5\n", "height"),
    ("height: 2.6\n", "height"),
    ("mass: -1\n", "mass"),
    ("mass: 0\n", "mass"),
    ("dt: 0\n", "dt"),
    ("dt: 0.1\n", "dt"),
    ("duration: 0\n", "duration"),
    ("duration: .nan\n", "duration"),
    ("height: .inf\n", "height"),
    ("seed: -1\n", "seed"),
    ("seed: 1.5\n", "seed"),
    ("mass: yes\n", "mass"),
    ("mass: heavy\n", "mass"),
    ("environment: {boxes: [{size: [1, 1, 1]}, {size: [1, -1, 1]}]}\n",
     "environment.boxes[1].size"),
    ("environment: {boxes: [{size: [1, 1]}]}\n", "environment.boxes[0].size"),
    ("environment: {boxes: [{center: [0, 0, 0]}]}\n", "environment.boxes[0].size"),
    ("environment: {boxes: [{size: [1, 1, 1], center: [0, .nan, 0]}]}\n",
     "environment.boxes[0].center"),
    ("environment: {boxes: [{size: [1, 1, 1], friction: -0.1}]}\n",
     "environment.boxes[0].friction"),
    ("environment: {boxes: {size: [1, 1, 1]}}\n", "environment.boxes"),
    ("environment: {ground: {normal: [0, 0, 0]}}\n", "environment.ground.normal"),
    ("environment: {ground: {restitution: 1.5}}\n", "environment.ground.restitution"),
    ("environment: {ground: {friction: -1}}\n", "environment.ground.friction"),
    ("environment: {ground: {offset: .inf}}\n", "environment.ground.offset"),
    ("objects: [{shape: cone}]\n", "objects[0].shape"),
    ("objects: [{size: [1]}]\n", "objects[0].shape"),
    ("objects: [{shape: sphere, size: [0.1, 0.2]}]\n", "objects[0].size"),
    ("objects: [{shape: capsule, size: [0.1]}]\n", "objects[0].size"),
    ("objects: [{shape: box, size: [0.1, 0.1, 0]}]\n", "objects[0].size"),
    ("objects: [{shape: box}, {shape: box, mass: 0}]\n", "objects[1].mass"),
    ("objects: [{shape: box, quat: [0, 0, 0, 0]}]\n", "objects[0].quat"),
    ("objects: [{shape: box, vel: [0, 0]}]\n", "objects[0].vel"),
    ("objects: [{shape: box, restitution: -0.5}]\n", "objects[0].restitution"),
    ("pushes: [{body: nose, force: [0, 1, 0], duration: 0.1}]\n", "pushes[0].body"),
    ("body: vondrak13\npushes: [{body: thorax, force: [0, 1, 0], duration: 0.1}]\n",
     "pushes[0].body"),
    ("pushes: [{body: head, force: [0, 1, 0], duration: -0.1}]\n", "pushes[0].duration"),
    ("pushes: [{body: head, force: [0, 1, 0], duration: 0.1, start: -1}]\n", "pushes[0].start"),
    ("pushes: [{body: head, force: [0, .nan, 0], duration: 0.1}]\n", "pushes[0].force"),
    ("pushes: [{body: head, duration: 0.1}]\n", "pushes[0].force"),
    ("pushes: [{body: head, force: [0, 1, 0], duration: 0.1, point: [0, 0]}]\n",
     "pushes[0].point"),
    ("body: none\npushes: [{body: head, force: [0, 1, 0], duration: 0.1}]\n", "pushes[0].body"),
    ("controller: {type: pd}\n", "controller.type"),
    ("controller: magic\n", "controller"),
    ("controller: {gamma: -1}\n", "controller.gamma"),
    ("controller: {alpha: 0}\n", "controller.alpha"),
    ("controller: {alpha: 1.5}\n", "controller.alpha"),
    ("controller: {softness: -1e-3}\n", "controller.softness"),
    ("controller: {type: file}\n", "controller.file"),
    ("controller: {type: hold, file: c.json}\n", "controller.file"),
    ("initial: {pose: sit}\n", "initial.pose"),
    ("initial: {velocity: fast}\n", "initial.velocity"),
    ("initial: {pose: {q: []}}\n", "initial.pose.q"),
    ("initial: {pose: {q: [0, .nan]}}\n", "initial.pose.q"),
    ("initial: {pose: stand, q: [1]}\n", "initial"),
    ("initial: {pose: {joints_file: 3}}\n", "initial.pose.joints_file"),
    # unknown keys, at every level
    ("bodyy: vondrak18\n", "bodyy"),
    ("environment: {grund: {}}\n", "environment.grund"),
    ("environment: {ground: {normall: [0, 0, 1]}}\n", "environment.ground.normall"),
    ("environment: {boxes: [{size: [1, 1, 1], colour: red}]}\n",
     "environment.boxes[0].colour"),
    ("objects: [{shape: box, color: red}]\n", "objects[0].color"),
    ("initial: {pose: stand, speed: 0}\n", "initial.speed"),
    ("initial: {pose: {q: [1], x: 2}}\n", "initial.pose.x"),
    ("controller: {type: hold, kp: 1}\n", "controller.kp"),
    ("pushes: [{body: head, force: [0, 1, 0], duration: 0.1, torque: [0, 0, 0]}]\n",
     "pushes[0].torque"),
]


@pytest.mark.parametrize("text,field", BAD_SCENES, ids=[f for _, f in BAD_SCENES])
def test_errors_name_file_and_field(tmp_path, text, field):
    path = write(tmp_path, text, "bad_scene.yaml")
    with pytest.raises(ValueError) as info:
        load_scene(path)
    msg = str(info.value)
    assert msg.startswith(path + ": "), msg
    assert f": {field}: " in msg, msg
    assert "\n" not in msg


def test_spec_error_message_format():
    d = {"environment": {"boxes": [{"size": [1, 1, 1]}, {"size": [1, 0, 1]}]}}
    with pytest.raises(ValueError) as info:
        parse_scene(d, "scene.yaml")
    assert str(info.value).startswith(
        "scene.yaml: environment.boxes[1].size: must be 3 positive numbers")


def test_unknown_key_lists_allowed_keys():
    with pytest.raises(ValueError, match=r"s\.yaml: massa: unknown key \(allowed: body,"):
        parse_scene({"massa": 1}, "s.yaml")


def test_missing_file(tmp_path):
    path = str(tmp_path / "nope.yaml")
    with pytest.raises(ValueError, match=rf"^{path}: cannot read scene file$"):
        load_scene(path)
    with pytest.raises(ValueError, match="cannot read scene file"):
        load_scene(str(tmp_path))  # a directory


@pytest.mark.parametrize("text", [
    "body: [vondrak18\n",       # syntax error
    "body: a\n  height: b\n",  # bad indentation
    "- body\n- height\n",       # top level is a list
    "just a string\n",
    "",                         # empty document
    "mass: 1\nmass: 2\n",       # duplicate key
])
def test_malformed_yaml(tmp_path, text):
    path = write(tmp_path, text, "broken.yaml")
    with pytest.raises(ValueError) as info:
        load_scene(path)
    msg = str(info.value)
    assert msg.startswith(path + ": "), msg
    assert "\n" not in msg


def test_environment_from_dict_field_prefix():
    with pytest.raises(ValueError, match=r"^x\.yaml: env\.boxes\[0\]\.size: "):
        environment_from_dict({"boxes": [{"size": [0, 1, 1]}]}, "x.yaml", "env")
    assert environment_from_dict(None, "x.yaml") == Environment()


# --------------------------------------------------------------------------- attachments

SPEC_ATTACHMENTS = SPEC_EXAMPLE + """\
attachments:               # rigid objects fixed to a body part (carried loads, skis)
  - {body: r_hand, shape: box, size: [0.2, 0.2, 0.2], mass: 13.0, offset: [0, 0, -0.1]}
"""


def test_attachments_parse():
    from physcap_jax.io.scene import Attachment, attachments_from_list

    s = parse_scene(yaml.safe_load(SPEC_ATTACHMENTS), "a.yaml")
    (a,) = s.attachments
    assert a == Attachment("r_hand", "box", (0.2, 0.2, 0.2), 13.0, (0.0, 0.0, -0.1))
    assert a.quat == (1.0, 0.0, 0.0, 0.0) and a.friction == 1.0 and a.restitution == 0.0
    assert parse_scene(yaml.safe_load(yaml.safe_dump(s.to_dict())), "a.yaml") == s
    assert parse_scene({}, "e.yaml").attachments == ()
    # aliases resolve, rpy becomes the quaternion of R = Rz Ry Rx, shapes get default sizes
    (b, c) = attachments_from_list(
        [{"body": "torso", "shape": "capsule", "rpy": [0.3, 0, 0], "friction": 0.2},
         {"body": "l_foot", "shape": "sphere", "quat": [2, 0, 0, 0]}], "env.yaml", "vondrak18")
    assert b.body == "thorax" and b.size == (0.05, 0.2) and b.friction == 0.2
    np.testing.assert_allclose(b.quat, [math.cos(0.15), math.sin(0.15), 0, 0], atol=1e-12)
    assert c.quat == (1.0, 0.0, 0.0, 0.0) and c.size == (0.1,) and c.mass == 1.0
    assert attachments_from_list(None, "env.yaml", "vondrak13") == ()


BAD_ATTACHMENTS = [
    ("attachments: [{body: tail, shape: box}]\n", "attachments[0].body"),
    ("attachments: [{shape: box}]\n", "attachments[0].body"),
    ("attachments: [{body: 3, shape: box}]\n", "attachments[0].body"),
    ("attachments: [{body: pelvis, shape: box}]\n", "attachments[0].body"),
    ("body: none\nobjects: [{shape: box}]\nattachments: [{body: r_hand, shape: box}]\n",
     "attachments[0].body"),
    ("body: vondrak13\nattachments: [{body: r_foot, shape: box}]\n", "attachments[0].body"),
    ("attachments: [{body: r_hand}]\n", "attachments[0].shape"),
    ("attachments: [{body: r_hand, shape: cone}]\n", "attachments[0].shape"),
    ("attachments: [{body: r_hand, shape: box, size: [0.1, 0.1]}]\n", "attachments[0].size"),
    ("attachments: [{body: r_hand, shape: sphere, size: [-0.1]}]\n", "attachments[0].size"),
    ("attachments: [{body: r_hand, shape: box}, {body: r_hand, shape: box, mass: 0}]\n",
     "attachments[1].mass"),
    ("attachments: [{body: r_hand, shape: box, mass: -13}]\n", "attachments[0].mass"),
    ("attachments: [{body: r_hand, shape: box, offset: [0, 0]}]\n", "attachments[0].offset"),
    ("attachments: [{body: r_hand, shape: box, quat: [0, 0, 0, 0]}]\n", "attachments[0].quat"),
    ("attachments: [{body: r_hand, shape: box, rpy: [0, .nan, 0]}]\n", "attachments[0].rpy"),
    ("attachments: [{body: r_hand, shape: box, rpy: [0, 0, 0], quat: [1, 0, 0, 0]}]\n",
     "attachments[0]"),
    ("attachments: [{body: r_hand, shape: box, friction: -1}]\n", "attachments[0].friction"),
    ("attachments: [{body: r_hand, shape: box, restitution: 2}]\n",
     "attachments[0].restitution"),
    ("attachments: [{body: r_hand, shape: box, colour: red}]\n", "attachments[0].colour"),
    ("attachments: {body: r_hand, shape: box}\n", "attachments"),
    ("attachments: [box]\n", "attachments[0]"),
]


@pytest.mark.parametrize("text,field", BAD_ATTACHMENTS, ids=[f for _, f in BAD_ATTACHMENTS])
def test_attachment_errors_name_file_and_field(tmp_path, text, field):
    path = write(tmp_path, text, "bad_scene.yaml")
    with pytest.raises(ValueError) as info:
        load_scene(path)
    msg = str(info.value)
    assert msg.startswith(path + ": "), msg
    assert f": {field}: " in msg, msg
    assert "\n" not in msg
