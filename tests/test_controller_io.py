"""io.controller: controller.json reads back what was written (bit for bit), and every
kind of bad field is one ValueError line naming the file and the field."""

import copy
import json

import numpy as np
import pytest

from physcap_jax.body.models import BODY_MODELS
from physcap_jax.io.controller import (
    CONTROLLER_FORMAT,
    apply_env_file,
    controller_to_dict,
    load_controller,
    load_env_file,
    parse_controller,
    save_controller,
)

BODY = BODY_MODELS["vondrak18"]
GROUPS = ["root", "spine", "clavicle", "neck", "shoulder", "elbow", "wrist", "hip", "knee",
          "ankle", "ball"]


def _doc():
    rng = np.random.default_rng(0)
    state = lambda kind, dur: {
        "name": kind, "target": rng.normal(0, 0.1, BODY.nang).tolist(),
        "root": [0.0, 0.05, 0.0], "alpha": [0.2] * len(GROUPS),
        "softness": [1e-4] * len(GROUPS), "balance": [0.5, 0.1, 0.3], "stance": "auto",
        "transition": kind, "duration": dur}
    return {
        "format": CONTROLLER_FORMAT, "body": "vondrak18", "height": 1.8, "mass": 70.0,
        "dt": 1.0 / 120.0,
        "environment": {"ground": {"normal": [0, 0, 1], "offset": 0.0, "friction": 0.8}},
        "objects": [], "pushes": [], "attachments": [], "gamma": 120.0, "groups": GROUPS,
        "encoding": "angles",
        "initial": {"q": (rng.normal(0, 0.1, BODY.ndof) + np.r_[0, 0, 1.0, [0] * (BODY.ndof - 3)])
                    .tolist(), "qdot": [0.0] * BODY.ndof, "state": 0},
        "states": [state("time", 0.3), state("left", 0.0), state("right", 0.0)],
        "loop": 1}


def test_round_trip_is_exact(tmp_path):
    doc = _doc()
    c = parse_controller(doc, "c.json")
    path = tmp_path / "controller.json"
    save_controller(path, c)
    back = load_controller(path)
    assert back == c  # every float to the last bit
    assert back.nstates == 3 and back.loop == 1 and back.environment.ground.friction == 0.8
    assert controller_to_dict(back)["states"][0]["target"] == doc["states"][0]["target"]


def test_pca_encoding(tmp_path):
    doc = _doc()
    npc, nf = 4, 2 * BODY.nang
    doc["encoding"] = {"pca": {"basis": np.ones((nf, npc)).tolist(), "mean": [0.0] * nf,
                               "sincos": True, "root": 0}}
    for s in doc["states"]:
        s["target"] = [0.1] * npc
    c = parse_controller(doc, "c.json")
    assert c.encoding == "pca" and c.npc == npc
    save_controller(tmp_path / "c.json", c)
    assert load_controller(tmp_path / "c.json") == c


def test_subject_body_round_trip(tmp_path):
    """body_scale and marker_offsets (a captured subject) read back exactly, and the
    controller's body model has those part lengths and markers."""
    from physcap_jax.app.controller import controller_body
    from physcap_jax.body.models import get_body_model

    doc = _doc()
    rng = np.random.default_rng(1)
    doc["body_scale"] = (1.0 + 0.1 * rng.random((BODY.nbody, 3))).tolist()
    doc["marker_offsets"] = (0.05 * rng.standard_normal((15, 3))).tolist()
    c = parse_controller(doc, "c.json")
    save_controller(tmp_path / "c.json", c)
    back = load_controller(tmp_path / "c.json")
    assert back == c and len(back.body_scale) == BODY.nbody
    body, plain = controller_body(back), get_body_model("vondrak18", 1.8, 70.0)
    np.testing.assert_allclose([o for _, o in body.markers], doc["marker_offsets"])
    # a stretched part: its child's anchor moves away from the parent's joint centre
    k = next(i for i, p in enumerate(plain.parts) if p.parent > 0)
    d_plain = np.linalg.norm(np.subtract(plain.parts[k].anchor,
                                         plain.parts[plain.parts[k].parent].anchor))
    d_body = np.linalg.norm(np.subtract(body.parts[k].anchor,
                                        body.parts[body.parts[k].parent].anchor))
    assert d_body > d_plain * 1.001
    assert "body_scale" not in controller_to_dict(parse_controller(_doc(), "c.json"))


def test_heading_and_ankles_round_trip(tmp_path):
    """The optional "heading" and "ankles" (`control.Structure.heading`, `.ankles`):
    absent means the default ("stance_foot", "joint") and is not written; another value
    reads back and reaches the controller's structure."""
    from physcap_jax.app.controller import controller_from_file

    assert parse_controller(_doc(), "c.json").heading == "stance_foot"
    assert "heading" not in controller_to_dict(parse_controller(_doc(), "c.json"))
    doc = _doc()
    doc["heading"] = "steer"
    doc["ankles"] = "ground"
    c = parse_controller(doc, "c.json")
    save_controller(tmp_path / "c.json", c)
    back = load_controller(tmp_path / "c.json")
    assert back == c and back.heading == "steer"
    assert json.loads((tmp_path / "c.json").read_text())["heading"] == "steer"
    st = controller_from_file(back)[0]
    assert st.heading == "steer" and st.ankles == "ground"
    assert "ankles" not in controller_to_dict(parse_controller(_doc(), "c.json"))


def _set(doc, path, value):
    d = doc
    for k in path[:-1]:
        d = d[k]
    if value is KeyError:
        del d[path[-1]]
    else:
        d[path[-1]] = value


BAD = [
    (("format",), "physcap-controller/0", "format"),
    (("body",), "robot", "body: unknown body model"),
    (("extra",), 1, "extra: unknown key"),
    (("states", 0, "target"), [0.0] * 5, "states[0].target: must have 37"),
    (("states", 1, "alpha", 2), float("nan"), "states[1].alpha[2]: must be finite"),
    (("states", 0, "duration"), -0.1, "states[0].duration: must be >= 0"),
    (("states", 0, "duration"), 0.0, "states[0].duration: a time transition needs"),
    (("states", 2, "transition"), "jump", "states[2].transition: must be one of"),
    (("states", 2, "stance"), "middle", "states[2].stance"),
    (("states", 0, "wobble"), 1, "states[0].wobble: unknown key"),
    (("loop",), 3, "loop: must be a state index in [0, 3)"),
    (("initial", "q"), [0.0] * 10, "initial.q: must have 43"),
    (("initial", "state"), 7, "initial.state"),
    (("groups",), ["hip"], "groups: must start with"),
    (("environment", "boxes"), [{"center": [0, 0, 0], "size": [1, -1, 1]}],
     "environment.boxes[0].size"),
    (("initial",), KeyError, "initial: missing"),
    (("states", 0, "alpha", 0), 1.5, "states[0].alpha: values are fractions"),
    (("body_scale",), [[1.0, 1.0, 1.0]] * 3, "body_scale: must be a list of 18 rows"),
    (("body_scale",), [[1.0, 0.0, 1.0]] * 18, "body_scale[0][1]: must be > 0"),
    (("marker_offsets",), [[0.0, 0.0]] * 15, "marker_offsets[0]: must have 3"),
    (("heading",), "north", "heading: must be one of stance_foot, initial, steer"),
    (("ankles",), "knees", "ankles: must be one of joint, ground"),
]


@pytest.mark.parametrize("path,value,msg", BAD, ids=[m.split(":")[0] for *_, m in BAD])
def test_bad_fields(tmp_path, path, value, msg):
    doc = copy.deepcopy(_doc())
    _set(doc, path, value)
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(ValueError) as e:
        load_controller(f)
    text = str(e.value)
    assert text.startswith(f"{f}: ") and msg in text and "\n" not in text, text


def test_not_json(tmp_path):
    f = tmp_path / "c.json"
    f.write_text("{not json")
    with pytest.raises(ValueError, match="invalid JSON"):
        load_controller(f)
    with pytest.raises(ValueError, match="cannot read controller file"):
        load_controller(tmp_path / "missing.json")


def test_env_file_replaces_parts(tmp_path):
    c = parse_controller(_doc(), "c.json")
    env = tmp_path / "env.yaml"
    env.write_text("environment:\n  ground: {normal: [0.0871557, 0, 0.9961947], friction: 0.3}\n"
                   "pushes:\n  - {body: torso, force: [0, 100, 0], start: 1.0, duration: 0.2}\n")
    parts = load_env_file(env, c.body, c.height, c.mass, c.dt)
    assert set(parts) == {"environment", "pushes"}
    c2 = apply_env_file(c, parts)
    assert c2.environment.ground.friction == 0.3 and len(c2.pushes) == 1
    assert c2.states == c.states and c2.objects == c.objects
    env.write_text("gravity: [0, 0, -1]\n")
    with pytest.raises(ValueError, match=r"env.yaml: gravity: unknown key"):
        load_env_file(env, c.body)
