"""``physcap export``: a motion.npz as BVH, animated glTF binary (GLB) or mp4 video.

BVH (:func:`export_bvh`): the body model's hierarchy (parts as joints at their rest-pose
joint centres, see :mod:`physcap_jax.mocap.bodyclip`), y up like common tools expect (the
inverse of the import rotation: world +x forward -> BVH +z, world +y left -> BVH +x, world
+z up -> BVH +y), centimetres, root with 6 channels, every joint's rotation relative to its
parent from ``body_quat``. Re-importing with :func:`physcap_jax.mocap.bvh.read_bvh` gives
the joint centres of the motion back (and, via the "ours" family, its body states and
markers). The subject height is the motion's ``height`` key if present, else the least
squares fit of the joint constraints (:func:`physcap_jax.mocap.bodyclip.infer_height`).
A simulated motion violates its joint constraints slightly (the two sides of a joint drift
apart, mm, more at impacts): joints that a rigid skeleton would misplace by more than
0.5 mm get 6 channels (positions first), so every joint centre re-imports within 0.5 mm;
``rigid=True``
(``--bvh-rigid``) writes a rigid skeleton instead (3 channels, positions off by the drift).

GLB (:func:`export_glb`): one node per part carrying that part's geometry (capsule, box
and sphere meshes from trimesh, in the part frame), under a root node that turns the z-up
world into glTF's y-up (rotation -90 degrees about x). One animation with, per part, a
LINEAR sampler for ``translation`` (= body_pos) and one for ``rotation`` (= body_quat as
glTF xyzw); times i / fps. The glTF JSON and binary buffer are written here with numpy
(trimesh writes no animations): float32 accessors with min/max, 4-byte aligned buffer
views, GLB container version 2.

MP4 (:func:`export_mp4`): the preview renderer (:func:`physcap_jax.app.preview.render_preview`),
at most 60 frames/s (every k-th frame), by default with the camera following the motion's
centre of mass (``com``). The world drawn is the one of a scene file, controller file or
environment file (:func:`load_world`): the ground grid, the static boxes and the free
objects (when the motion holds their states); without one, the motion's own static
environment (``env_planes``, ``env_boxes``) or the ground plane z = 0 (at the motion's
``ground_height`` when it has one, e.g. a retargeted clip's floor) (:func:`default_world`).
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from physcap_jax.math.rotations import quat_to_mat_np

__all__ = ["BVH_JOINT_TOL", "GLB_MAGIC", "MAX_JOINT_GAP", "MAX_VIDEO_FPS", "WORLD_FILE_NAME",
           "accessor_array", "assembled_body", "default_world", "export_bvh", "export_glb",
           "export_mp4", "glb_bytes", "joint_gaps", "load_world", "part_mesh", "read_glb"]

GLB_MAGIC = 0x46546C67  # "glTF"
_JSON_CHUNK = 0x4E4F534A
_BIN_CHUNK = 0x004E4942
_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
MAX_VIDEO_FPS = 60.0
BVH_JOINT_TOL = 0.5e-3  # m: joints a rigid BVH would misplace by more get position channels
MAX_JOINT_GAP = 0.05  # m: a larger gap between a joint's two sides means unassembled parts
WORLD_FILE_NAME = "scene.yaml"  # a scene file beside a motion (physcap demo writes one)


def assembled_body(motion: dict[str, Any], source: str = "<motion>"):
    """The body model of a motion (:func:`physcap_jax.mocap.bodyclip.motion_body`), checked
    to be assembled: every joint's two sides within ``MAX_JOINT_GAP`` in every frame.

    Raises:
        ValueError: Naming ``source``: no such body model, an implausible height, or the
            part and frame of the largest joint gap above ``MAX_JOINT_GAP``.
    """
    from physcap_jax.mocap.bodyclip import motion_body

    body = motion_body(motion, source)
    gap = joint_gaps(body, motion["body_pos"], motion["body_quat"])
    if gap.max() > MAX_JOINT_GAP:
        t, i = np.unravel_index(np.argmax(gap), gap.shape)
        child = body.parts[i + 1]
        raise ValueError(f"{source}: body_pos/body_quat: part {child.name!r} is "
                         f"{gap.max():.3g} m from its joint on "
                         f"{body.part_names[child.parent]!r} in frame {t} (more than "
                         f"{MAX_JOINT_GAP} m: parts not assembled)")
    return body


def joint_gaps(body, body_pos, body_quat) -> np.ndarray:
    """Distance between each joint's two anchor points (child and parent side).

    Args:
        body: The body model.
        body_pos: (T, B, 3) part centre-of-mass positions.
        body_quat: (T, B, 4) part orientations (w, x, y, z).

    Returns:
        (T, B - 1) gaps in metres, column i for the joint of part i + 1.
    """
    parents = np.array([p.parent for p in body.parts])
    anchor = np.array([p.anchor for p in body.parts], float)
    com = np.array([p.com for p in body.parts], float)
    R = quat_to_mat_np(body_quat)
    pos = np.asarray(body_pos, float)
    c, par = np.arange(1, len(parents)), parents[1:]
    child_side = pos[:, c] + np.einsum("tbij,bj->tbi", R[:, c], anchor[c] - com[c])
    parent_side = pos[:, par] + np.einsum("tbij,bj->tbi", R[:, par], anchor[c] - com[par])
    return np.linalg.norm(child_side - parent_side, axis=-1)


def export_bvh(motion: dict[str, Any], path: str | os.PathLike, source: str = "<motion>",
               rigid: bool = False) -> Path:
    """Writes the motion as a BVH (see module docstring).

    Args:
        rigid: Only the root carries position channels (a rigid skeleton; joint positions
            of a drifting simulation are then off by the drift). Default: joints that the
            rigid skeleton would misplace by more than ``BVH_JOINT_TOL`` (0.5 mm) in some
            frame get position channels too, so every joint re-imports within 0.5 mm.
    """
    from physcap_jax.mocap.bodyclip import body_clip
    from physcap_jax.mocap.bvh import write_bvh

    body = assembled_body(motion, source)
    clip = body_clip(body, motion["body_pos"], motion["body_quat"], motion["fps"],
                     name=Path(path).stem)
    return write_bvh(path, clip, unit=0.01,
                     joint_translations=False if rigid else BVH_JOINT_TOL)


def part_mesh(part, count: tuple[int, int] = (16, 8), subdivisions: int = 2
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle mesh of a part's geoms in the part frame (trimesh primitives).

    Args:
        part: A body model part (its ``geoms``: type, size, pos, quat).
        count: Capsule tessellation (around, along).
        subdivisions: Icosphere subdivisions of spheres.

    Returns:
        (V, 3) vertices, (V, 3) vertex normals, (F, 3) int64 triangles; empty arrays for
        a part without geoms.
    """
    import trimesh

    from physcap_jax.body.models import BOX, CAPSULE, SPHERE

    meshes = []
    for g in part.geoms:
        size = np.asarray(g.size, float)
        if g.type == SPHERE:
            m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=size[0])
        elif g.type == CAPSULE:
            m = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=list(count))
        elif g.type == BOX:
            m = trimesh.creation.box(extents=2 * size)
        else:
            continue
        tf = np.eye(4)
        tf[:3, :3] = quat_to_mat_np(np.asarray(g.quat, float)[None])[0]
        tf[:3, 3] = g.pos
        m.apply_transform(tf)
        meshes.append(m)
    if not meshes:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), int)
    m = trimesh.util.concatenate(meshes)
    return (np.asarray(m.vertices, float), np.asarray(m.vertex_normals, float),
            np.asarray(m.faces, np.int64))


class _Buffer:
    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, arr: np.ndarray, gltf_type: str, target: int | None = None,
            minmax: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        comp = _UINT if arr.dtype == np.uint32 else _FLOAT
        if comp == _FLOAT:
            arr = arr.astype(np.float32)
        while len(self.data) % 4:
            self.data.append(0)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": arr.nbytes}
        if target is not None:
            view["target"] = target
        self.data += arr.tobytes()
        self.views.append(view)
        count = arr.shape[0]
        acc = {"bufferView": len(self.views) - 1, "componentType": comp, "count": int(count),
               "type": gltf_type}
        if minmax:
            flat = arr.reshape(count, -1)
            acc["min"] = [float(v) for v in flat.min(0)]
            acc["max"] = [float(v) for v in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def glb_bytes(motion: dict[str, Any], body) -> bytes:
    """The GLB file content of a motion (see module docstring)."""
    pos = np.asarray(motion["body_pos"], float)
    quat = np.asarray(motion["body_quat"], float)
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    T, B = pos.shape[:2]
    buf = _Buffer()
    times = np.arange(T, dtype=np.float64) / motion["fps"]
    t_acc = buf.add(times, "SCALAR", minmax=True)
    meshes, nodes, samplers, channels = [], [], [], []
    material = {"name": "body", "pbrMetallicRoughness": {
        "baseColorFactor": [0.75, 0.6, 0.45, 1.0], "metallicFactor": 0.0,
        "roughnessFactor": 0.8}}
    for i, part in enumerate(body.parts):
        node: dict[str, Any] = {"name": part.name,
                                "translation": [float(v) for v in pos[0, i]],
                                "rotation": [float(v) for v in quat[0, i, [1, 2, 3, 0]]]}
        v, n, f = part_mesh(part)
        if len(f):
            prim = {"attributes": {
                "POSITION": buf.add(v, "VEC3", _ARRAY_BUFFER, minmax=True),
                "NORMAL": buf.add(n, "VEC3", _ARRAY_BUFFER)},
                "indices": buf.add(f.reshape(-1).astype(np.uint32), "SCALAR",
                                   _ELEMENT_ARRAY_BUFFER),
                "material": 0}
            meshes.append({"name": part.name, "primitives": [prim]})
            node["mesh"] = len(meshes) - 1
        nodes.append(node)
        node_index = i + 1  # node 0 is the root
        for path, data in (("translation", (pos[:, i], "VEC3")),
                           ("rotation", (quat[:, i][:, [1, 2, 3, 0]], "VEC4"))):
            out_acc = buf.add(data[0], data[1])
            samplers.append({"input": t_acc, "output": out_acc, "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1,
                             "target": {"node": node_index, "path": path}})
    s = math.sqrt(0.5)
    root = {"name": "world_z_up", "rotation": [-s, 0.0, 0.0, s],
            "children": list(range(1, B + 1))}
    gltf = {
        "asset": {"version": "2.0", "generator": "physcap_jax export"},
        "scene": 0, "scenes": [{"name": motion.get("body_model", "motion"), "nodes": [0]}],
        "nodes": [root] + nodes, "meshes": meshes, "materials": [material],
        "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
        "buffers": [{"byteLength": 0}], "bufferViews": buf.views, "accessors": buf.accessors,
    }
    while len(buf.data) % 4:
        buf.data.append(0)
    gltf["buffers"][0]["byteLength"] = len(buf.data)
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(buf.data)
    return b"".join([struct.pack("<III", GLB_MAGIC, 2, total),
                     struct.pack("<II", len(js), _JSON_CHUNK), js,
                     struct.pack("<II", len(buf.data), _BIN_CHUNK), bytes(buf.data)])


def export_glb(motion: dict[str, Any], path: str | os.PathLike, source: str = "<motion>"
               ) -> Path:
    """Writes the motion as an animated GLB (atomically)."""
    from physcap_jax.io.atomic import atomic_write_bytes

    body = assembled_body(motion, source)
    return atomic_write_bytes(path, glb_bytes(motion, body))


def read_glb(path: str | os.PathLike) -> tuple[dict, bytes]:
    """(glTF JSON, binary chunk) of a GLB file; ValueError if the container is malformed."""
    data = Path(path).read_bytes()
    if len(data) < 20:
        raise ValueError(f"{path}: too short for a GLB file")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2 or total != len(data):
        raise ValueError(f"{path}: not a GLB 2.0 file (magic/version/length)")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != _JSON_CHUNK:
        raise ValueError(f"{path}: first chunk is not JSON")
    js = json.loads(data[20:20 + jlen].decode("utf-8"))
    off = 20 + jlen
    binary = b""
    if off < len(data):
        blen, btype = struct.unpack_from("<II", data, off)
        if btype != _BIN_CHUNK:
            raise ValueError(f"{path}: second chunk is not BIN")
        binary = data[off + 8: off + 8 + blen]
    return js, binary


def accessor_array(gltf: dict, binary: bytes, index: int) -> np.ndarray:
    """Decodes accessor ``index`` (tightly packed float32/uint32) to a numpy array."""
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    dt = {_FLOAT: np.float32, _UINT: np.uint32}[acc["componentType"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    a = np.frombuffer(binary, dtype=dt, count=acc["count"] * n, offset=start)
    return a.reshape(acc["count"], n) if n > 1 else a


def load_world(path: str | os.PathLike, body_model: str = "vondrak18"):
    """The world of a scene file, a controller file or an environment file.

    Args:
        path: SCENE.yaml (:func:`physcap_jax.io.scene.load_scene`), CONTROLLER.json (its
            own world) or ENV.yaml (the ``physcap replay --env`` schema: any of
            ``environment``, ``objects``, ``pushes``, ``attachments``; what it leaves out
            is the default: flat ground, no boxes, no objects).
        body_model: The body model that names parts in an environment file's pushes.

    Returns:
        ``(environment, objects)``: a :class:`physcap_jax.io.scene.Environment` and a tuple
        of :class:`physcap_jax.io.scene.FreeObject`.

    Raises:
        ValueError: The file's own one-line message (missing, unreadable, invalid).
    """
    import yaml

    from physcap_jax.io.controller import WORLD_KEYS, load_controller, load_env_file
    from physcap_jax.io.scene import Environment, load_scene

    src = os.fspath(path)
    if not os.path.isfile(src):
        raise ValueError(f"{src}: world file not found (a scene .yaml, controller .json or "
                         "environment .yaml)")
    if src.lower().endswith(".json"):
        cf = load_controller(src)
        return cf.environment, tuple(cf.objects)
    try:
        with open(src, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        data = None  # load_scene reports it
    if isinstance(data, dict) and data and set(data) <= set(WORLD_KEYS):
        env = load_env_file(src, body_model if body_model != "none" else "vondrak18")
        return env.get("environment", Environment()), tuple(env.get("objects", ()))
    scene = load_scene(src)
    return scene.environment, tuple(scene.objects)


def default_world(motion: dict[str, Any], source: str = "<motion>"):
    """The world drawn without a world file: the motion's own static environment when it
    holds one (``env_planes`` (P, 4): unit normal and offset of the ground plane;
    ``env_boxes`` (K, 9): centre, full size, rpy of each static box; as ``physcap
    simulate`` writes them), else the ground plane z = 0, or z = ``ground_height`` for a
    motion that has it (a retargeted clip's floor). No free objects (their shapes are not
    in a motion).

    Raises:
        ValueError: ``env_planes`` / ``env_boxes`` of the wrong shape, naming ``source``.
    """
    from physcap_jax.io.scene import Environment, Ground, StaticBox

    if "env_planes" in motion or "env_boxes" in motion:
        arrays = {}
        for key, n in (("env_planes", 4), ("env_boxes", 9)):
            a = np.asarray(motion.get(key, np.zeros((0, n))), dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != n or not np.isfinite(a).all():
                raise ValueError(f"{source}: {key}: expected finite rows of {n} numbers, got "
                                 f"shape {a.shape}")
            arrays[key] = a
        planes, boxes = arrays["env_planes"], arrays["env_boxes"]
        ground = None
        if len(planes):
            n = planes[0, :3] / np.linalg.norm(planes[0, :3])
            ground = Ground(normal=tuple(float(v) for v in n), offset=float(planes[0, 3]))
        return Environment(ground, tuple(
            StaticBox(center=tuple(float(v) for v in r[0:3]),
                      size=tuple(float(v) for v in r[3:6]),
                      rpy=tuple(float(v) for v in r[6:9])) for r in boxes)), ()
    h = motion.get("ground_height")
    h = float(np.asarray(h)) if h is not None and np.size(h) == 1 else 0.0
    return Environment(Ground(offset=h if math.isfinite(h) else 0.0)), ()


def export_mp4(motion: dict[str, Any], path: str | os.PathLike, source: str = "<motion>",
               size: tuple[int, int] = (640, 360), progress: bool = False,
               camera_mode: str = "follow", world=None) -> Path:
    """Renders the motion with the preview renderer (at most 60 frames/s).

    Args:
        size: (width, height) in pixels.
        progress: Show a tqdm progress bar (stderr).
        camera_mode: "follow" (the camera follows the smoothed horizontal position of the
            motion's ``com``) or "fixed" (the view of the first frame throughout).
        world: ``(environment, objects)`` as :func:`load_world` returns; default
            :func:`default_world`. Objects are drawn when the motion's ``objects_pos``
            and ``objects_quat`` hold one state per object.

    Raises:
        ValueError: A world whose objects do not match the motion's, or bad arguments.
    """
    from tqdm import tqdm

    from physcap_jax.app.preview import CAMERA_MODES, geoms_from_model, render_preview

    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera: must be one of {', '.join(CAMERA_MODES)}, got "
                         f"{camera_mode!r}")
    body = assembled_body(motion, source)
    env, objects = world if world is not None else default_world(motion, source)
    fps = float(motion["fps"])
    stride = max(1, int(math.ceil(fps / MAX_VIDEO_FPS - 1e-6)))
    sl = slice(None, None, stride)
    obj = None
    n_obj = motion["objects_pos"].shape[1] if "objects_pos" in motion else 0
    if objects and n_obj:
        if n_obj != len(objects) or "objects_quat" not in motion:
            raise ValueError(f"{source}: objects_pos: {n_obj} object(s), the world file has "
                             f"{len(objects)}")
        obj = {"pos": motion["objects_pos"][sl], "quat": motion["objects_quat"][sl],
               "specs": tuple(objects)}
    n = len(motion["body_pos"][sl])
    with tqdm(total=n, desc="mp4", unit="frame", disable=not progress, leave=False) as bar:
        return render_preview(path, motion["body_pos"][sl], motion["body_quat"][sl],
                              geoms_from_model(body), env, fps / stride, objects=obj,
                              contact=motion["contact"][sl], size=size,
                              title=Path(source).name, camera_mode=camera_mode,
                              follow=motion["com"][sl],
                              progress=lambda done, total: bar.update(done - bar.n))
