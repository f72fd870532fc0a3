"""Episode logging to MCAP with Foxglove's well-known JSON schemas, and reading episodes back.

One episode (perception, pose optimisation, robot execution, outcome) is one `.mcap` file that
opens in Foxglove (3D, Image, Plot and Raw Messages panels) and loads back into NumPy arrays with
`read_episode`. See docs/LOGGING.md for the topics, schemas, encodings and frames.

Encoding: every channel uses JSON message encoding with a `jsonschema` schema. Foxglove schemas
are named `foxglove.<Name>`; ours are `ndfjax.JointState`, `ndfjax.Outcome`,
`ndfjax.PoseOptSummary`. Binary payloads (image pixels, point data) are base64 strings of packed
little-endian float32, so arrays round-trip bit-exactly. Other numbers are JSON numbers (Python's
float repr round-trips float64 exactly); non-finite numbers in JSON are written as `null` and read
back as NaN, because JSON has no NaN.

Time: every `log_time`, `publish_time` and Foxglove `timestamp` is nanoseconds of SIMULATED time;
the API takes seconds (`t`). Within one topic, times must not decrease (checked on write).

Crash safety: the file is written as `.<name>.partial` in the target folder and renamed to the
final name by `close()`. If the `with` block raises, the file is finalised (footer and index
written, plus a Metadata record "error") and kept as `<stem>.failed.mcap`; the exception
propagates. No partial file ever sits under the final name.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import os
import pathlib
import traceback
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from mcap import exceptions as mcap_exceptions
from mcap import records as mcap_records
from mcap import writer as mcap_writer
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.stream_reader import StreamReader, breakup_chunk

from ndfjax.cameras import CameraSpec

STAGES = ("grasp", "place")
WORLD_FRAME = "world"
# Rotation from the Foxglove/OpenCV optical camera frame (+x right, +y down, +z forward) to the
# MuJoCo camera frame of ndfjax.cameras (+x right, +y up, looks along -z).
_R_CAM_OPTICAL = np.diag([1.0, -1.0, -1.0])
_ROT_TOL = 1e-4  # rotation orthonormality; float32 poses from JAX are off by ~1e-7
_COMPRESSIONS = ("lz4", "zstd", "none")


class EpisodeLogError(ValueError):
    """An episode file is missing, truncated, corrupted or not an ndfjax episode."""


# --------------------------------------------------------------------------------------------
# JSON schemas (written from Foxglove's published field lists; JSON Schema draft 2020-12).
# --------------------------------------------------------------------------------------------


def _obj(title: str | None, properties: dict, required: Sequence[str] | None = None,
         description: str = "") -> dict:
    schema: dict[str, Any] = {"type": "object", "properties": properties,
                              "required": list(properties if required is None else required)}
    if title:
        schema["title"] = title
    if description:
        schema["description"] = description
    return schema


def _time_schema() -> dict:
    return {"type": "object", "title": "time", "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
        "required": ["sec", "nsec"]}


def _duration_schema() -> dict:
    return {"type": "object", "title": "duration", "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
        "required": ["sec", "nsec"]}


def _num() -> dict:
    return {"type": "number"}


def _vec3(title: str = "foxglove.Vector3") -> dict:
    return _obj(title, {"x": _num(), "y": _num(), "z": _num()})


def _quat() -> dict:
    return _obj("foxglove.Quaternion", {"x": _num(), "y": _num(), "z": _num(), "w": _num()})


def _pose() -> dict:
    return _obj("foxglove.Pose", {"position": _vec3(), "orientation": _quat()})


def _color() -> dict:
    return _obj("foxglove.Color", {"r": _num(), "g": _num(), "b": _num(), "a": _num()})


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


def _b64() -> dict:
    return {"type": "string", "contentEncoding": "base64"}


def _root(schema: dict) -> dict:
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


_NUMERIC_TYPES = ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32",
                  "FLOAT64")
_FLOAT32 = 7


def _packed_field() -> dict:
    return _obj("foxglove.PackedElementField", {
        "name": {"type": "string"},
        "offset": {"type": "integer", "minimum": 0},
        "type": {"title": "foxglove.NumericType",
                 "oneOf": [{"title": n, "const": i} for i, n in enumerate(_NUMERIC_TYPES)]}})


def _scene_entity() -> dict:
    arrow = _obj("foxglove.ArrowPrimitive", {
        "pose": _pose(), "shaft_length": _num(), "shaft_diameter": _num(), "head_length": _num(),
        "head_diameter": _num(), "color": _color()})
    cube = _obj("foxglove.CubePrimitive", {"pose": _pose(), "size": _vec3(), "color": _color()})
    sphere = _obj("foxglove.SpherePrimitive", {"pose": _pose(), "size": _vec3(), "color": _color()})
    cylinder = _obj("foxglove.CylinderPrimitive", {
        "pose": _pose(), "size": _vec3(), "bottom_scale": _num(), "top_scale": _num(),
        "color": _color()})
    line = _obj("foxglove.LinePrimitive", {
        "type": {"title": "foxglove.LineType", "oneOf": [
            {"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
            {"title": "LINE_LIST", "const": 2}]},
        "pose": _pose(), "thickness": _num(), "scale_invariant": {"type": "boolean"},
        "points": _array(_vec3("foxglove.Point3")), "color": _color(),
        "colors": _array(_color()),
        "indices": _array({"type": "integer", "minimum": 0})})
    triangles = _obj("foxglove.TriangleListPrimitive", {
        "pose": _pose(), "points": _array(_vec3("foxglove.Point3")), "color": _color(),
        "colors": _array(_color()), "indices": _array({"type": "integer", "minimum": 0})})
    text = _obj("foxglove.TextPrimitive", {
        "pose": _pose(), "billboard": {"type": "boolean"}, "font_size": _num(),
        "scale_invariant": {"type": "boolean"}, "color": _color(), "text": {"type": "string"}})
    model = _obj("foxglove.ModelPrimitive", {
        "pose": _pose(), "scale": _vec3(), "color": _color(),
        "override_color": {"type": "boolean"}, "url": {"type": "string"},
        "media_type": {"type": "string"}, "data": _b64()})
    return _obj("foxglove.SceneEntity", {
        "timestamp": _time_schema(), "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": _duration_schema(), "frame_locked": {"type": "boolean"},
        "metadata": _array(_obj("foxglove.KeyValuePair",
                                {"key": {"type": "string"}, "value": {"type": "string"}})),
        "arrows": _array(arrow), "cubes": _array(cube), "spheres": _array(sphere),
        "cylinders": _array(cylinder), "lines": _array(line), "triangles": _array(triangles),
        "texts": _array(text), "models": _array(model)})


def _build_schemas() -> dict[str, dict]:
    schemas = {
        "foxglove.RawImage": _obj("foxglove.RawImage", {
            "timestamp": _time_schema(), "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0}, "encoding": {"type": "string"},
            "step": {"type": "integer", "minimum": 0}, "data": _b64()}),
        "foxglove.CameraCalibration": _obj("foxglove.CameraCalibration", {
            "timestamp": _time_schema(), "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "distortion_model": {"type": "string"}, "D": _array(_num()),
            "K": {**_array(_num()), "minItems": 9, "maxItems": 9},
            "R": {**_array(_num()), "minItems": 9, "maxItems": 9},
            "P": {**_array(_num()), "minItems": 12, "maxItems": 12}}),
        "foxglove.FrameTransform": _obj("foxglove.FrameTransform", {
            "timestamp": _time_schema(), "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"}, "translation": _vec3(),
            "rotation": _quat()}),
        "foxglove.PointCloud": _obj("foxglove.PointCloud", {
            "timestamp": _time_schema(), "frame_id": {"type": "string"}, "pose": _pose(),
            "point_stride": {"type": "integer", "minimum": 0},
            "fields": _array(_packed_field()), "data": _b64()}),
        "foxglove.SceneUpdate": _obj("foxglove.SceneUpdate", {
            "deletions": _array(_obj("foxglove.SceneEntityDeletion", {
                "timestamp": _time_schema(),
                "type": {"title": "foxglove.SceneEntityDeletionType", "oneOf": [
                    {"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
                "id": {"type": "string"}})),
            "entities": _array(_scene_entity())}),
        "ndfjax.JointState": _obj("ndfjax.JointState", {
            "timestamp": _time_schema(), "names": _array({"type": "string"}),
            "positions": _array({"type": ["number", "null"]})},
            description="Robot joint positions (rad for hinges, m for slides) at one instant."),
        "ndfjax.PoseOptSummary": _obj("ndfjax.PoseOptSummary", {
            "timestamp": _time_schema(), "stage": {"type": "string", "enum": list(STAGES)},
            "n_starts": {"type": "integer", "minimum": 0},
            "n_query": {"type": "integer", "minimum": 0},
            "best_index": {"type": "integer", "minimum": 0},
            "final_energies": _array({"type": ["number", "null"]}),
            "energy_traj": {"type": ["array", "null"],
                            "items": _array({"type": ["number", "null"]})},
            "iteration_indices": {"type": ["array", "null"],
                                  "items": {"type": "integer", "minimum": 0}}},
            description="Multi-start pose optimisation of one stage: energies per start."),
        "ndfjax.Outcome": _obj("ndfjax.Outcome", {
            "timestamp": _time_schema(), "task": {"type": "string"}, "seed": {"type": "integer"},
            "grasp_success": {"type": ["boolean", "null"]},
            "place_success_teleport": {"type": ["boolean", "null"]},
            "place_success_physical": {"type": ["boolean", "null"]},
            "failure_reason": {"type": "string"},
            "timings": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
            "metadata": {"type": "object"}},
            description="Result of one episode; timings in seconds of wall-clock time."),
    }
    return {name: _root(s) for name, s in schemas.items()}


SCHEMAS: dict[str, dict] = _build_schemas()
"""JSON schema documents by schema name (`foxglove.RawImage`, ..., `ndfjax.Outcome`)."""


# --------------------------------------------------------------------------------------------
# Small helpers: time, poses, validation.
# --------------------------------------------------------------------------------------------


def _time_ns(t: float) -> int:
    t = float(t)
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f"sim time t={t!r} s must be finite and >= 0 (seconds of simulated time)")
    return int(round(t * 1e9))


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _check_pose(T: Any, what: str) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{what}: pose must be a (4, 4) homogeneous matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: pose contains NaN or inf; log only finite poses")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{what}: last row of the pose must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL) or np.linalg.det(R) < 0:
        raise ValueError(f"{what}: the 3x3 block is not a rotation (orthonormal, det +1)")
    return T


def _check_points(points: Any, what: str, ndim_shape: tuple) -> np.ndarray:
    """Checks a float array against a shape pattern where None matches any size."""
    arr = np.asarray(points)
    if arr.ndim != len(ndim_shape) or any(
            want is not None and got != want
            for got, want in zip(arr.shape, ndim_shape, strict=True)):
        pattern = "(" + ", ".join("N" if s is None else str(s) for s in ndim_shape) + ")"
        raise ValueError(f"{what}: expected shape {pattern}, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{what}: expected a numeric array, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: contains NaN or inf; drop invalid points before logging")
    return arr.astype(np.float32)


def mat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to a unit quaternion (x, y, z, w), Foxglove's order, w >= 0."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    # Shepperd's method: divide by the largest of the four candidate terms for accuracy.
    cands = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quat_xyzw_to_mat(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) to a rotation matrix (3, 3)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _pose_json(T: np.ndarray) -> dict:
    q = mat_to_quat_xyzw(T[:3, :3])
    return {"position": dict(zip("xyz", map(float, T[:3, 3]), strict=True)),
            "orientation": dict(zip("xyzw", map(float, q), strict=True))}


def _pose_from_json(position: Mapping, orientation: Mapping) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_mat([orientation[k] for k in "xyzw"])
    T[:3, 3] = [position[k] for k in "xyz"]
    return T


def _num_or_null(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _nan_if_null(values: Iterable) -> list[float]:
    return [float("nan") if v is None else float(v) for v in values]


def _jsonable(value: Any, what: str) -> Any:
    """Converts numpy scalars/arrays and tuples to JSON types; non-finite floats become None."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, f"{what}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, what) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), what)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _num_or_null(value)
    if value is None or isinstance(value, str):
        return value
    raise ValueError(f"{what}: value {value!r} of type {type(value).__name__} is not "
                     "JSON-serialisable; pass numbers, strings, bools, lists, dicts or arrays")


def _ndfjax_version() -> str:
    try:
        from importlib.metadata import version
        return version("ndfjax")
    except Exception:  # not installed as a distribution: read the checkout's pyproject
        try:
            import tomllib
            pyproject = pathlib.Path(__file__).resolve().parents[1] / "pyproject.toml"
            return str(tomllib.loads(pyproject.read_text())["project"]["version"])
        except Exception:
            return "unknown"


def _rgba(color: Sequence[float]) -> dict:
    c = [float(v) for v in color]
    if len(c) == 3:
        c.append(1.0)
    if len(c) != 4:
        raise ValueError(f"color must be (r, g, b) or (r, g, b, a) in [0, 1], got {color!r}")
    return dict(zip("rgba", c, strict=True))


# --------------------------------------------------------------------------------------------
# Scene primitives (static context: table, rack, shelf) and gripper markers.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Box:
    """A box; sizes are half extents, as in MuJoCo's `size` for box geoms.

    Attributes:
      name: entity id shown in Foxglove.
      T_world_box: (4, 4) pose of the box centre.
      half_extents_m: (3,) half sizes along the box axes, metres.
      color: (r, g, b[, a]) in [0, 1].
    """

    name: str
    T_world_box: np.ndarray
    half_extents_m: tuple[float, float, float]
    color: tuple[float, ...] = (0.6, 0.45, 0.3, 1.0)


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """A cylinder along its local z axis (MuJoCo: size = (radius, half_length)).

    Attributes:
      name: entity id.
      T_world_cyl: (4, 4) pose of the cylinder centre, axis along local z.
      radius_m, half_length_m: metres.
      color: (r, g, b[, a]).
      capsule: if True, hemispherical caps are added (a capsule approximation).
    """

    name: str
    T_world_cyl: np.ndarray
    radius_m: float
    half_length_m: float
    color: tuple[float, ...] = (0.5, 0.5, 0.55, 1.0)
    capsule: bool = False


def scene_primitives_from_mujoco(model, data, geom_ids: Iterable[int]) -> list[Box | Cylinder]:
    """Box/Cylinder primitives for MuJoCo geoms (e.g. Scene.table_geoms | Scene.rack_geoms).

    Boxes, cylinders, capsules and spheres (a capsule of zero length) are converted at their
    current world pose (`data.geom_xpos/xmat`: run mujoco.mj_forward first); planes, meshes and
    other types are skipped. Colours come from the geom's material if it has one.

    Args:
      model, data: mujoco.MjModel and mujoco.MjData.
      geom_ids: geom ids to convert.

    Returns:
      Primitives named after the geoms (`geom<id>` for unnamed ones).
    """
    import mujoco

    gt = mujoco.mjtGeom
    prims: list[Box | Cylinder] = []
    for gid in sorted(int(g) for g in geom_ids):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid) or f"geom{gid}"
        T = np.eye(4)
        T[:3, :3] = np.asarray(data.geom_xmat[gid], np.float64).reshape(3, 3)
        T[:3, 3] = data.geom_xpos[gid]
        matid = int(model.geom_matid[gid])
        rgba = tuple(float(v) for v in (model.mat_rgba[matid] if matid >= 0
                                        else model.geom_rgba[gid]))
        size = np.asarray(model.geom_size[gid], np.float64)
        gtype = int(model.geom_type[gid])
        if gtype == gt.mjGEOM_BOX:
            prims.append(Box(name, T, tuple(size), rgba))
        elif gtype in (gt.mjGEOM_CYLINDER, gt.mjGEOM_CAPSULE):
            prims.append(Cylinder(name, T, size[0], size[1], rgba,
                                  capsule=gtype == gt.mjGEOM_CAPSULE))
        elif gtype == gt.mjGEOM_SPHERE:
            prims.append(Cylinder(name, T, size[0], 0.0, rgba, capsule=True))
    return prims


def _empty_entity(entity_id: str, ns: int, frame_id: str = WORLD_FRAME) -> dict:
    return {"timestamp": _stamp(ns), "frame_id": frame_id, "id": entity_id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
            "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
            "triangles": [], "texts": [], "models": []}


def _primitive_entity(prim: Box | Cylinder, ns: int) -> dict:
    ent = _empty_entity(prim.name, ns)
    if isinstance(prim, Box):
        T = _check_pose(prim.T_world_box, f"Box {prim.name!r}")
        half = np.asarray(prim.half_extents_m, np.float64)
        if half.shape != (3,) or np.any(half <= 0):
            raise ValueError(f"Box {prim.name!r}: half_extents_m must be 3 positive numbers")
        size = dict(zip("xyz", map(float, 2 * half), strict=True))
        ent["cubes"].append({"pose": _pose_json(T), "size": size, "color": _rgba(prim.color)})
    elif isinstance(prim, Cylinder):
        T = _check_pose(prim.T_world_cyl, f"Cylinder {prim.name!r}")
        r, h = float(prim.radius_m), float(prim.half_length_m)
        if not (r > 0 and h >= 0):
            raise ValueError(f"Cylinder {prim.name!r}: need radius_m > 0 and half_length_m >= 0")
        ent["cylinders"].append({"pose": _pose_json(T), "size": {"x": 2 * r, "y": 2 * r,
                                                                 "z": 2 * h},
                                 "bottom_scale": 1.0, "top_scale": 1.0,
                                 "color": _rgba(prim.color)})
        if prim.capsule:
            for sign in (-1.0, 1.0):
                Tc = T.copy()
                Tc[:3, 3] = T[:3, 3] + sign * h * T[:3, 2]
                ent["spheres"].append({"pose": _pose_json(Tc),
                                       "size": {"x": 2 * r, "y": 2 * r, "z": 2 * r},
                                       "color": _rgba(prim.color)})
    else:
        raise ValueError(f"scene primitive must be Box or Cylinder, got {type(prim).__name__}")
    return ent


def _axes_entity(entity_id: str, T_world_x: np.ndarray, ns: int, length_m: float = 0.08,
                 label: str = "", alpha: float = 1.0) -> dict:
    """Three arrows (x red, y green, z blue) and a small cube at the origin of a pose."""
    ent = _empty_entity(entity_id, ns)
    # Arrows point along their local +x: rotate +x onto each axis of the pose.
    to_axis = {0: np.eye(3),
               1: np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
               2: np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])}
    colors = {0: (0.9, 0.1, 0.1), 1: (0.1, 0.8, 0.1), 2: (0.1, 0.3, 0.95)}
    for axis in range(3):
        T_arrow = T_world_x.copy()
        T_arrow[:3, :3] = T_world_x[:3, :3] @ to_axis[axis]
        ent["arrows"].append({"pose": _pose_json(T_arrow), "shaft_length": 0.75 * length_m,
                              "shaft_diameter": 0.08 * length_m, "head_length": 0.25 * length_m,
                              "head_diameter": 0.18 * length_m,
                              "color": _rgba((*colors[axis], alpha))})
    ent["cubes"].append({"pose": _pose_json(T_world_x),
                         "size": {"x": 0.2 * length_m, "y": 0.2 * length_m, "z": 0.2 * length_m},
                         "color": _rgba((0.95, 0.8, 0.1, alpha))})
    if label:
        T_text = T_world_x.copy()
        T_text[:3, 3] += np.array([0.0, 0.0, 1.3 * length_m])
        ent["texts"].append({"pose": _pose_json(T_text), "billboard": True, "font_size": 14.0,
                             "scale_invariant": True, "color": _rgba((1, 1, 1, 1)),
                             "text": label})
    return ent


# --------------------------------------------------------------------------------------------
# Writer.
# --------------------------------------------------------------------------------------------


class TrajectorySample(NamedTuple):
    """One sample of the executed robot trajectory.

    Attributes:
      t: simulated time, seconds.
      q: (J,) arm joint positions, rad.
      fingers: (F,) finger joint positions (or a scalar), m or rad as in the model.
      T_world_obj: (4, 4) object pose.
      T_world_tcp: (4, 4) tool-centre-point pose.
    """

    t: float
    q: np.ndarray
    fingers: Any
    T_world_obj: np.ndarray
    T_world_tcp: np.ndarray


def partial_path(path: str | os.PathLike) -> pathlib.Path:
    """The temporary name an episode is written under until it is closed."""
    p = pathlib.Path(path)
    return p.with_name(f".{p.name}.partial")


def failed_path(path: str | os.PathLike) -> pathlib.Path:
    """Where an episode goes if the `with` block raised: `<stem>.failed.mcap`."""
    p = pathlib.Path(path)
    return p.with_name(f"{p.stem}.failed{p.suffix or '.mcap'}")


class EpisodeWriter:
    """Writes one episode to an MCAP file; use as a context manager.

    Args:
      path: final file name (`.mcap`); its folder must exist.
      task: task name, e.g. "mug_on_rack".
      seed: the episode's integer seed.
      metadata: extra episode metadata (object category, shape parameters, config...); values
        are stored JSON-encoded in the MCAP Metadata record "episode".
      compression: "lz4" (default; the `lz4` package is installed), "zstd" (needs the
        `zstandard` package) or "none".
      chunk_size: MCAP chunk size in bytes; smaller chunks lose less data on a crash.

    Raises:
      ValueError: bad arguments, or a compression whose package is missing.
    """

    def __init__(self, path: str | os.PathLike, *, task: str, seed: int,
                 metadata: Mapping[str, Any] | None = None, compression: str = "lz4",
                 chunk_size: int = 1 << 20):
        self.path = pathlib.Path(path)
        if self.path.suffix != ".mcap":
            raise ValueError(f"episode path {str(self.path)!r} must end in .mcap")
        if not self.path.parent.is_dir():
            raise ValueError(f"folder {str(self.path.parent)!r} does not exist; create it first")
        if compression not in _COMPRESSIONS:
            raise ValueError(f"compression must be one of {_COMPRESSIONS}, got {compression!r}")
        if compression == "zstd" and mcap_writer.zstandard is None:
            raise ValueError("compression='zstd' needs the 'zstandard' package (pip install "
                             "zstandard); use compression='lz4' or 'none'")
        if compression == "lz4" and mcap_writer.lz4 is None:
            raise ValueError("compression='lz4' needs the 'lz4' package (pip install lz4)")
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.task, self.seed = task, int(seed)
        self._tmp = partial_path(self.path)
        self._file = open(self._tmp, "wb")
        ctype = {"lz4": mcap_writer.CompressionType.LZ4, "zstd": mcap_writer.CompressionType.ZSTD,
                 "none": mcap_writer.CompressionType.NONE}[compression]
        self._mcap = mcap_writer.Writer(self._file, chunk_size=int(chunk_size), compression=ctype)
        self._mcap.start(profile="", library=f"ndfjax {_ndfjax_version()} episode_log")
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last_ns: dict[str, int] = {}
        self._max_ns = 0
        self._closed = False
        meta = {"task": task, "seed": self.seed, "ndfjax_version": _ndfjax_version(),
                "time_unit": "nanoseconds of simulated time", "frame": WORLD_FRAME}
        for key, value in (metadata or {}).items():
            meta[str(key)] = _jsonable(value, f"metadata[{key!r}]")
        self._mcap.add_metadata("episode", {k: json.dumps(v) for k, v in meta.items()})

    # -- context manager ----------------------------------------------------------------------

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort(exc)
        return False  # never swallow the exception

    def close(self) -> pathlib.Path:
        """Writes the index and footer and renames the file to its final name."""
        if self._closed:
            return self.path
        self._closed = True
        try:
            self._mcap.finish()
        finally:
            self._file.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self, exc: BaseException | None = None) -> pathlib.Path:
        """Finalises the file under the failed name, recording `exc` in a Metadata record."""
        if self._closed:
            return failed_path(self.path)
        self._closed = True
        try:
            err = {"type": type(exc).__name__ if exc else "aborted",
                   "message": str(exc) if exc else "",
                   "traceback": "".join(traceback.format_exception(exc)) if exc else ""}
            self._mcap.add_metadata("error", err)
            self._mcap.finish()
        finally:
            self._file.close()
        target = failed_path(self.path)
        os.replace(self._tmp, target)
        return target

    def flush(self) -> None:
        """Ends the current chunk and pushes it to the OS, so a crash loses less."""
        self._require_open()
        self._mcap.flush()
        self._file.flush()

    # -- low level ----------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._closed:
            raise ValueError(f"episode writer for {str(self.path)!r} is closed; open a new one")

    def _channel(self, topic: str, schema_name: str) -> int:
        if topic in self._channels:
            return self._channels[topic]
        if schema_name not in self._schema_ids:
            self._schema_ids[schema_name] = self._mcap.register_schema(
                name=schema_name, encoding="jsonschema",
                data=json.dumps(SCHEMAS[schema_name]).encode())
        self._channels[topic] = self._mcap.register_channel(
            topic=topic, message_encoding="json", schema_id=self._schema_ids[schema_name])
        return self._channels[topic]

    def _write(self, topic: str, schema_name: str, message: dict, ns: int) -> None:
        self._require_open()
        if not (isinstance(topic, str) and topic.startswith("/")):
            raise ValueError(f"topic {topic!r} must be a string starting with '/'")
        last = self._last_ns.get(topic)
        if last is not None and ns < last:
            raise ValueError(f"topic {topic}: time {ns / 1e9:.9f} s is earlier than the previous "
                             f"message at {last / 1e9:.9f} s; log each topic in time order")
        channel_id = self._channel(topic, schema_name)
        data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
        self._mcap.add_message(channel_id=channel_id, log_time=ns, publish_time=ns, data=data)
        self._last_ns[topic] = ns
        self._max_ns = max(self._max_ns, ns)

    def _transform(self, topic: str, parent: str, child: str, T: np.ndarray, ns: int) -> None:
        pose = _pose_json(T)
        self._write(topic, "foxglove.FrameTransform", {
            "timestamp": _stamp(ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": pose["position"], "rotation": pose["orientation"]}, ns)

    @staticmethod
    def _cloud_message(points: np.ndarray, ns: int, frame: str,
                       fields: Mapping[str, np.ndarray] | None) -> dict:
        cols = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
        for name, values in (fields or {}).items():
            if name in cols:
                raise ValueError(f"extra point field {name!r} clashes with x, y, z")
            v = np.asarray(values)
            if v.shape != (points.shape[0],):
                raise ValueError(f"point field {name!r}: expected shape ({points.shape[0]},), "
                                 f"got {v.shape}")
            cols[name] = v
        packed = np.stack([np.asarray(c, "<f4") for c in cols.values()], axis=1)  # (N, F)
        return {"timestamp": _stamp(ns), "frame_id": frame, "pose": _pose_json(np.eye(4)),
                "point_stride": 4 * len(cols),
                "fields": [{"name": n, "offset": 4 * i, "type": _FLOAT32}
                           for i, n in enumerate(cols)],
                "data": base64.b64encode(np.ascontiguousarray(packed).tobytes()).decode()}

    # -- public logging API -------------------------------------------------------------------

    def log_depth(self, camera_spec: CameraSpec, depth_m: np.ndarray, t: float = 0.0) -> None:
        """Logs one depth image with its calibration and the camera pose.

        Args:
          camera_spec: the camera (name, T_world_cam in MuJoCo convention, width, height).
          depth_m: (H, W) metric z-depth, metres; stored as float32 ("32FC1"). NaN/inf allowed
            (pixels without a return).
          t: simulated time of the image, seconds.
        """
        ns = _time_ns(t)
        name = camera_spec.name
        if not name or "/" in name:
            raise ValueError(f"camera name {name!r} must be non-empty and contain no '/'")
        depth = np.asarray(depth_m)
        if depth.shape != (camera_spec.height, camera_spec.width):
            raise ValueError(f"depth image for camera {name!r} has shape {depth.shape}, expected "
                             f"(height, width) = ({camera_spec.height}, {camera_spec.width})")
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth image for camera {name!r} must be float metres, got "
                             f"dtype {depth.dtype}")
        T_world_cam = _check_pose(camera_spec.T_world_cam, f"camera {name!r} T_world_cam")
        optical = f"{name}_optical"
        f = float(camera_spec.focal_px)
        # Pixel centres sit at integer coordinates in both ndfjax.cameras and OpenCV/Foxglove.
        cx, cy = 0.5 * camera_spec.width - 0.5, 0.5 * camera_spec.height - 0.5
        T_cam_optical = np.eye(4)
        T_cam_optical[:3, :3] = _R_CAM_OPTICAL
        self._transform(f"/camera/{name}/tf", WORLD_FRAME, name, T_world_cam, ns)
        self._transform(f"/camera/{name}/tf", name, optical, T_cam_optical, ns)
        self._write(f"/camera/{name}/calibration", "foxglove.CameraCalibration", {
            "timestamp": _stamp(ns), "frame_id": optical, "width": int(camera_spec.width),
            "height": int(camera_spec.height), "distortion_model": "plumb_bob",
            "D": [0.0] * 5, "K": [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
            "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "P": [f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0]}, ns)
        pixels = np.ascontiguousarray(depth, "<f4")
        self._write(f"/camera/{name}/depth", "foxglove.RawImage", {
            "timestamp": _stamp(ns), "frame_id": optical, "width": int(camera_spec.width),
            "height": int(camera_spec.height), "encoding": "32FC1",
            "step": 4 * int(camera_spec.width),
            "data": base64.b64encode(pixels.tobytes()).decode()}, ns)

    def log_cloud(self, topic: str, points: np.ndarray, t: float = 0.0, frame: str = WORLD_FRAME,
                  fields: Mapping[str, np.ndarray] | None = None) -> None:
        """Logs a point cloud as foxglove.PointCloud (packed float32 fields x, y, z, extras).

        Args:
          topic: e.g. "/cloud/object".
          points: (N, 3) metres in `frame`.
          t: simulated time, seconds.
          frame: frame id of the points.
          fields: optional extra per-point float32 fields, name -> (N,).
        """
        ns = _time_ns(t)
        pts = _check_points(points, f"cloud on {topic}", (None, 3))
        self._write(topic, "foxglove.PointCloud", self._cloud_message(pts, ns, frame, fields), ns)

    def log_query_points(self, stage: str, target_pts: np.ndarray, starts_final: np.ndarray,
                         energies: np.ndarray, starts_init: np.ndarray | None = None,
                         energy_traj: np.ndarray | None = None,
                         iter_best: np.ndarray | None = None,
                         iter_index: Sequence[int] | None = None, t: float = 0.0) -> None:
        """Logs the multi-start pose optimisation of one stage.

        Topics: /query/<stage>/target, /query/<stage>/starts (one cloud of M*Q points, start-major,
        extra float32 fields "start" and "energy"), /query/<stage>/starts_init (same layout),
        /query/<stage>/iterations (fields "iteration" and "start" = best start index),
        /query/<stage>/summary (ndfjax.PoseOptSummary).

        Args:
          stage: "grasp" or "place".
          target_pts: (Q, 3) world points of the demonstration target.
          starts_final: (M, Q, 3) world query points of every start after optimisation.
          energies: (M,) final energy per start (NaN/inf allowed: a diverged start).
          starts_init: optional (M, Q, 3) initial query points.
          energy_traj: optional (M, n_iters) energy per start and iteration.
          iter_best: optional (K, Q, 3) best start's query points at recorded iterations.
          iter_index: (K,) iteration numbers of `iter_best` (required with it).
          t: simulated time of the optimisation, seconds.
        """
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        ns = _time_ns(t)
        target = _check_points(target_pts, f"{stage} target_pts", (None, 3))
        n_query = target.shape[0]
        final = _check_points(starts_final, f"{stage} starts_final", (None, n_query, 3))
        n_starts = final.shape[0]
        e = np.asarray(energies, np.float64)
        if e.shape != (n_starts,):
            raise ValueError(f"{stage} energies: expected shape ({n_starts},) (one per start), "
                             f"got {e.shape}")
        if n_starts == 0:
            raise ValueError(f"{stage}: starts_final has no starts")
        finite_e = np.where(np.isfinite(e), e, np.inf)
        best = int(np.argmin(finite_e))
        start_idx = np.repeat(np.arange(n_starts, dtype=np.float32), n_query)  # (M*Q,)
        self.log_cloud(f"/query/{stage}/target", target, t)
        self._write(f"/query/{stage}/starts", "foxglove.PointCloud", self._cloud_message(
            final.reshape(-1, 3), ns, WORLD_FRAME,
            {"start": start_idx, "energy": np.repeat(e.astype(np.float32), n_query)}), ns)
        if starts_init is not None:
            init = _check_points(starts_init, f"{stage} starts_init", (n_starts, n_query, 3))
            self._write(f"/query/{stage}/starts_init", "foxglove.PointCloud", self._cloud_message(
                init.reshape(-1, 3), ns, WORLD_FRAME, {"start": start_idx}), ns)
        traj = None
        if energy_traj is not None:
            traj = np.asarray(energy_traj, np.float64)
            if traj.ndim != 2 or traj.shape[0] != n_starts:
                raise ValueError(f"{stage} energy_traj: expected shape ({n_starts}, n_iters), got "
                                 f"{traj.shape}")
        iters = None
        if iter_best is not None:
            ib = _check_points(iter_best, f"{stage} iter_best", (None, n_query, 3))
            if iter_index is None or np.shape(iter_index) != (ib.shape[0],):
                raise ValueError(f"{stage}: iter_index must give one iteration number per "
                                 f"iter_best entry ({ib.shape[0]})")
            iters = [int(i) for i in iter_index]
            increasing = all(b > a for a, b in zip(iters, iters[1:], strict=False))
            if any(i < 0 for i in iters) or not increasing:
                raise ValueError(f"{stage}: iter_index must be increasing iteration numbers >= 0, "
                                 f"got {iters}")
            self._write(f"/query/{stage}/iterations", "foxglove.PointCloud", self._cloud_message(
                ib.reshape(-1, 3), ns, WORLD_FRAME,
                {"iteration": np.repeat(np.asarray(iters, np.float32), n_query)}), ns)
        elif iter_index is not None:
            raise ValueError(f"{stage}: iter_index given without iter_best")
        self._write(f"/query/{stage}/summary", "ndfjax.PoseOptSummary", {
            "timestamp": _stamp(ns), "stage": stage, "n_starts": n_starts, "n_query": n_query,
            "best_index": best, "final_energies": [_num_or_null(v) for v in e],
            "energy_traj": None if traj is None else [[_num_or_null(v) for v in row]
                                                      for row in traj],
            "iteration_indices": iters}, ns)

    def log_pose(self, name: str, T_world_x: np.ndarray, t: float = 0.0,
                 marker: bool = True) -> None:
        """Logs a chosen pose (e.g. "grasp", "place") as world -> <name> on /pose/<name>.

        With `marker`, an axes marker (x red, y green, z blue) is added on /markers/<name>.
        """
        if not name or "/" in name:
            raise ValueError(f"pose name {name!r} must be non-empty and contain no '/'")
        ns = _time_ns(t)
        T = _check_pose(T_world_x, f"pose {name!r}")
        self._transform(f"/pose/{name}", WORLD_FRAME, name, T, ns)
        if marker:
            self._write(f"/markers/{name}", "foxglove.SceneUpdate", {
                "deletions": [], "entities": [_axes_entity(name, T, ns, label=name)]}, ns)

    def log_joint_state(self, names: Sequence[str], q: np.ndarray, t: float) -> None:
        """Logs joint positions (J,) with their names on /robot/joint_states."""
        ns = _time_ns(t)
        names = [str(n) for n in names]
        q = np.atleast_1d(np.asarray(q, np.float64))
        if q.ndim != 1 or q.shape[0] != len(names):
            raise ValueError(f"joint state: {len(names)} names but q has shape {np.shape(q)}")
        if not np.all(np.isfinite(q)):
            raise ValueError("joint state: q contains NaN or inf")
        self._write("/robot/joint_states", "ndfjax.JointState",
                    {"timestamp": _stamp(ns), "names": names, "positions": [float(v) for v in q]},
                    ns)

    def log_object_pose(self, T_world_obj: np.ndarray, t: float) -> None:
        """Logs the object pose as FrameTransform world -> object on /tf."""
        self._transform("/tf", WORLD_FRAME, "object", _check_pose(T_world_obj, "T_world_obj"),
                        _time_ns(t))

    def log_tcp_pose(self, T_world_tcp: np.ndarray, t: float) -> None:
        """Logs the tool-centre-point pose as FrameTransform world -> tcp on /tf."""
        self._transform("/tf", WORLD_FRAME, "tcp", _check_pose(T_world_tcp, "T_world_tcp"),
                        _time_ns(t))

    def log_trajectory(self, samples: Iterable[TrajectorySample | tuple], *,
                       joint_names: Sequence[str],
                       finger_names: Sequence[str] | None = None) -> None:
        """Logs (t, q, fingers, T_world_obj, T_world_tcp) samples in time order.

        Joint states carry `joint_names + finger_names` (default finger names: finger0, ...).
        """
        for i, sample in enumerate(samples):
            s = TrajectorySample(*sample)
            fingers = np.atleast_1d(np.asarray(s.fingers, np.float64))
            names_f = (list(finger_names) if finger_names is not None
                       else [f"finger{k}" for k in range(fingers.shape[0])])
            q = np.asarray(s.q, np.float64)
            if q.ndim != 1 or q.shape[0] != len(joint_names):
                raise ValueError(f"trajectory sample {i}: q has shape {q.shape}, expected "
                                 f"({len(joint_names)},) to match joint_names")
            self.log_joint_state(list(joint_names) + names_f, np.concatenate([q, fingers]), s.t)
            self.log_object_pose(s.T_world_obj, s.t)
            self.log_tcp_pose(s.T_world_tcp, s.t)

    def log_scene(self, primitives: Sequence[Box | Cylinder], t: float = 0.0,
                  topic: str = "/scene") -> None:
        """Logs static context (table, rack, shelf) as one foxglove.SceneUpdate."""
        ns = _time_ns(t)
        ents = [_primitive_entity(p, ns) for p in primitives]
        ids = [e["id"] for e in ents]
        if len(set(ids)) != len(ids):
            raise ValueError(f"scene primitive names must be unique, got {ids}")
        self._write(topic, "foxglove.SceneUpdate", {"deletions": [], "entities": ents}, ns)

    _OUTCOME_KEYS = ("grasp_success", "place_success_teleport", "place_success_physical",
                     "failure_reason", "timings", "metadata")

    def log_outcome(self, outcome: Mapping[str, Any], t: float | None = None) -> None:
        """Logs the episode outcome on /episode/outcome (ndfjax.Outcome).

        Args:
          outcome: keys among grasp_success, place_success_teleport, place_success_physical
            (bool or None if not evaluated), failure_reason (str), timings (name -> seconds),
            metadata (free-form dict). task and seed come from the writer.
          t: simulated time; default: the latest time logged so far.
        """
        unknown = set(outcome) - set(self._OUTCOME_KEYS) - {"task", "seed"}
        if unknown:
            raise ValueError(f"outcome has unknown keys {sorted(unknown)}; allowed: "
                             f"{self._OUTCOME_KEYS}; put free-form entries under 'metadata'")
        for key in ("task", "seed"):
            if key in outcome and outcome[key] != getattr(self, key):
                raise ValueError(f"outcome {key}={outcome[key]!r} differs from the writer's "
                                 f"{getattr(self, key)!r}")
        ns = self._max_ns if t is None else _time_ns(t)
        msg: dict[str, Any] = {"timestamp": _stamp(ns), "task": self.task, "seed": self.seed}
        for key in ("grasp_success", "place_success_teleport", "place_success_physical"):
            v = outcome.get(key)
            if v is not None and not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"outcome {key} must be bool or None, got {v!r}")
            msg[key] = None if v is None else bool(v)
        reason = outcome.get("failure_reason", "")
        msg["failure_reason"] = "" if reason is None else str(reason)
        timings = _jsonable(dict(outcome.get("timings") or {}), "timings")
        if any(v is not None and not isinstance(v, (int, float)) for v in timings.values()):
            raise ValueError("outcome timings must map names to seconds (numbers)")
        msg["timings"] = timings
        msg["metadata"] = _jsonable(dict(outcome.get("metadata") or {}), "outcome metadata")
        self._write("/episode/outcome", "ndfjax.Outcome", msg, ns)


# --------------------------------------------------------------------------------------------
# Reader.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class CameraRecord:
    """One depth image with its camera.

    Attributes:
      depth_m: (H, W) float32 metric z-depth.
      K: (3, 3) intrinsics (pixel centres at integer coordinates, OpenCV convention).
      width, height: pixels.
      T_world_cam: (4, 4) camera pose, MuJoCo convention (looks along -z), as in CameraSpec.
      t: simulated time of the image, seconds.
    """

    depth_m: np.ndarray
    K: np.ndarray
    width: int
    height: int
    T_world_cam: np.ndarray | None
    t: float


@dataclasses.dataclass
class QueryRecord:
    """The pose optimisation of one stage (see EpisodeWriter.log_query_points)."""

    target: np.ndarray | None = None  # (Q, 3) float32
    starts_final: np.ndarray | None = None  # (M, Q, 3) float32
    energies: np.ndarray | None = None  # (M,) float64
    best_index: int | None = None
    starts_init: np.ndarray | None = None  # (M, Q, 3) float32
    energy_traj: np.ndarray | None = None  # (M, n_iters) float64
    iter_best: np.ndarray | None = None  # (K, Q, 3) float32
    iter_index: np.ndarray | None = None  # (K,) int


@dataclasses.dataclass
class Episode:
    """An episode loaded back from an MCAP file. Times are seconds of simulated time.

    Attributes:
      path: the file read.
      cameras: camera name -> CameraRecord (the last image of each camera).
      cloud: (N, 3) float32 object cloud (world frame) or None.
      clouds: every PointCloud topic logged with log_cloud, topic -> (N, 3) float32.
      queries: stage -> QueryRecord.
      poses: name -> (4, 4) chosen pose (last on /pose/<name>), e.g. "grasp", "place".
      joint_t, joint_names, joint_q: (T,), [J], (T, J) joint states.
      object_t, T_world_obj: (T,), (T, 4, 4).
      tcp_t, T_world_tcp: (T,), (T, 4, 4).
      scene: list of foxglove.SceneEntity dicts from /scene.
      outcome: the ndfjax.Outcome message (without timestamp) or None.
      metadata: the "episode" Metadata record, values JSON-decoded.
      error: the "error" Metadata record of a failed episode, or None.
      truncated: True if the file was damaged and only its intact part was read.
      problems: what was wrong with the file (empty for a good file).
    """

    path: str
    cameras: dict[str, CameraRecord] = dataclasses.field(default_factory=dict)
    cloud: np.ndarray | None = None
    clouds: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    queries: dict[str, QueryRecord] = dataclasses.field(default_factory=dict)
    poses: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    joint_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    joint_names: list[str] = dataclasses.field(default_factory=list)
    joint_q: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    object_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    T_world_obj: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 4)))
    tcp_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    T_world_tcp: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 4)))
    scene: list[dict] = dataclasses.field(default_factory=list)
    outcome: dict | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    error: dict | None = None
    truncated: bool = False
    problems: list[str] = dataclasses.field(default_factory=list)


_NUMPY_TYPES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}


def decode_point_cloud(msg: Mapping) -> dict[str, np.ndarray]:
    """Decodes a foxglove.PointCloud JSON message into field name -> (N,) arrays."""
    raw = base64.b64decode(msg["data"])
    stride = int(msg["point_stride"])
    if stride <= 0 or len(raw) % stride:
        raise ValueError(f"point cloud data length {len(raw)} is not a multiple of stride {stride}")
    dtype = np.dtype({"names": [f["name"] for f in msg["fields"]],
                      "formats": [_NUMPY_TYPES[int(f["type"])] for f in msg["fields"]],
                      "offsets": [int(f["offset"]) for f in msg["fields"]], "itemsize": stride})
    rec = np.frombuffer(raw, dtype=dtype)
    return {name: np.array(rec[name]) for name in dtype.names}


def _xyz(fields: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.stack([fields["x"], fields["y"], fields["z"]], axis=1)


class _Builder:
    """Accumulates decoded messages into an Episode."""

    def __init__(self, path: str):
        self.ep = Episode(path=path)
        self.calib: dict[str, dict] = {}
        self.cam_tf: dict[str, np.ndarray] = {}
        self.images: dict[str, tuple[dict, int]] = {}
        self.joints: list[tuple[int, list[str], list[float]]] = []
        self.tf: dict[str, list[tuple[int, np.ndarray]]] = {"object": [], "tcp": []}

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        if name == "episode":
            for k, v in data.items():
                try:
                    self.ep.metadata[k] = json.loads(v)
                except json.JSONDecodeError:
                    self.ep.metadata[k] = v
        elif name == "error":
            self.ep.error = dict(data)

    def _query(self, stage: str) -> QueryRecord:
        return self.ep.queries.setdefault(stage, QueryRecord())

    def add_message(self, topic: str, schema_name: str, ns: int, msg: dict) -> None:
        parts = topic.strip("/").split("/")
        if parts[0] == "camera" and len(parts) == 3:
            cam, kind = parts[1], parts[2]
            if kind == "depth":
                self.images[cam] = (msg, ns)
            elif kind == "calibration":
                self.calib[cam] = msg
            elif kind == "tf" and msg["parent_frame_id"] == WORLD_FRAME:
                self.cam_tf[cam] = _pose_from_json(msg["translation"], msg["rotation"])
        elif parts[0] == "query" and len(parts) == 3 and parts[1] in STAGES:
            q = self._query(parts[1])
            if parts[2] == "summary":
                q.energies = np.asarray(_nan_if_null(msg["final_energies"]))
                q.best_index = int(msg["best_index"])
                if msg.get("energy_traj") is not None:
                    q.energy_traj = np.asarray([_nan_if_null(r) for r in msg["energy_traj"]])
                if msg.get("iteration_indices") is not None:
                    q.iter_index = np.asarray(msg["iteration_indices"], int)
                return
            f = decode_point_cloud(msg)
            pts = _xyz(f)
            if parts[2] == "target":
                q.target = pts
            elif parts[2] in ("starts", "starts_init"):
                n_starts = int(f["start"].max()) + 1 if pts.shape[0] else 0
                arr = pts.reshape(n_starts, -1, 3) if n_starts else pts.reshape(0, 0, 3)
                setattr(q, "starts_final" if parts[2] == "starts" else "starts_init", arr)
            elif parts[2] == "iterations":
                n_iter = np.unique(f["iteration"]).shape[0]
                q.iter_best = pts.reshape(n_iter, -1, 3)
        elif schema_name == "foxglove.PointCloud":
            pts = _xyz(decode_point_cloud(msg))
            self.ep.clouds[topic] = pts
            if topic == "/cloud/object":
                self.ep.cloud = pts
        elif parts[0] == "pose" and len(parts) == 2:
            self.ep.poses[parts[1]] = _pose_from_json(msg["translation"], msg["rotation"])
        elif topic == "/robot/joint_states":
            self.joints.append((ns, list(msg["names"]), _nan_if_null(msg["positions"])))
        elif topic == "/tf":
            child = msg["child_frame_id"]
            self.tf.setdefault(child, []).append(
                (ns, _pose_from_json(msg["translation"], msg["rotation"])))
        elif topic == "/scene":
            self.ep.scene = list(msg["entities"])
        elif topic == "/episode/outcome":
            self.ep.outcome = {k: v for k, v in msg.items() if k != "timestamp"}

    def finish(self) -> Episode:
        ep = self.ep
        for cam, (msg, ns) in self.images.items():
            if msg["encoding"] != "32FC1":
                ep.problems.append(f"camera {cam}: unsupported encoding {msg['encoding']!r}")
                continue
            w, h, step = int(msg["width"]), int(msg["height"]), int(msg["step"])
            raw = base64.b64decode(msg["data"])
            rows = np.frombuffer(raw, "<f4").reshape(h, step // 4)
            calib = self.calib.get(cam)
            K = (np.asarray(calib["K"], np.float64).reshape(3, 3) if calib
                 else np.full((3, 3), np.nan))
            ep.cameras[cam] = CameraRecord(depth_m=np.array(rows[:, :w], np.float32), K=K,
                                           width=w, height=h, T_world_cam=self.cam_tf.get(cam),
                                           t=ns / 1e9)
        if self.joints:
            ep.joint_names = self.joints[0][1]
            if any(names != ep.joint_names for _, names, _ in self.joints):
                ep.problems.append("joint names change over time; joint_q uses the first set")
            keep = [j for j in self.joints if j[1] == ep.joint_names]
            ep.joint_t = np.array([j[0] for j in keep]) / 1e9
            ep.joint_q = np.array([j[2] for j in keep], np.float64)
        for child, attr_t, attr_T in (("object", "object_t", "T_world_obj"),
                                      ("tcp", "tcp_t", "T_world_tcp")):
            samples = self.tf.get(child, [])
            if samples:
                setattr(ep, attr_t, np.array([s[0] for s in samples]) / 1e9)
                setattr(ep, attr_T, np.stack([s[1] for s in samples]))
        return ep


def _decode(channel: mcap_records.Channel, schema: mcap_records.Schema | None,
            message: mcap_records.Message) -> tuple[str, int, dict]:
    if channel.message_encoding != "json":
        raise ValueError(f"topic {channel.topic}: message encoding {channel.message_encoding!r} "
                         "is not json")
    return (schema.name if schema else ""), message.log_time, json.loads(message.data)


def read_episode(path: str | os.PathLike, recover: bool = False) -> Episode:
    """Loads an episode file into NumPy arrays.

    Args:
      path: an `.mcap` file written by EpisodeWriter (also a `.failed.mcap` or `.partial` file).
      recover: if True, a truncated or corrupted file is read record by record up to the damage
        and what was intact is returned with `truncated=True` and the damage in `problems`.

    Returns:
      The Episode.

    Raises:
      EpisodeLogError: the file is missing, not MCAP, or damaged (and `recover` is False).
    """
    path = str(path)
    if not os.path.isfile(path):
        raise EpisodeLogError(f"{path}: no such episode file")
    try:
        return _read_indexed(path)
    except EpisodeLogError as err:
        if not recover:
            raise
        problem = str(err)
    try:  # the index is intact: skip only the damaged chunks
        return _read_chunks_skipping_damage(path, problem)
    except EpisodeLogError:
        pass
    return _read_stream(path, problem)


def _check_magic(path: str) -> None:
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(max(size - 8, 0))
        tail = f.read(8)
    if head != mcap_writer.MCAP0_MAGIC:
        raise EpisodeLogError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    if size < 16 or tail != mcap_writer.MCAP0_MAGIC:
        raise EpisodeLogError(
            f"{path}: the MCAP file is truncated (it does not end with the MCAP magic: the write "
            "was cut short, e.g. a crash or a full disk). Pass recover=True to read its intact "
            "part.")


def _read_indexed(path: str) -> Episode:
    _check_magic(path)
    builder = _Builder(path)
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
        except Exception as err:  # mcap raises McapError, EndOfFile, struct.error, ...
            raise EpisodeLogError(
                f"{path}: not a complete MCAP file ({type(err).__name__}: {err}); it may be "
                "truncated or corrupted. Pass recover=True to read its intact part.") from err
        if summary is None or not summary.chunk_indexes:
            raise EpisodeLogError(f"{path}: MCAP file has no chunk index; it was not written by "
                                  "EpisodeWriter or its summary is damaged. Pass recover=True.")
        try:
            for record in reader.iter_metadata():
                builder.add_metadata(record.name, record.metadata)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                schema_name, ns, msg = _decode(channel, schema, message)
                builder.add_message(channel.topic, schema_name, ns, msg)
        except Exception as err:
            raise EpisodeLogError(
                f"{path}: damaged data ({type(err).__name__}: {err}). Pass recover=True to read "
                "the intact records.") from err
    return builder.finish()


def _read_chunks_skipping_damage(path: str, problem: str) -> Episode:
    """Reads chunk by chunk through an intact index, skipping chunks that fail to decode."""
    _check_magic(path)
    builder = _Builder(path)
    builder.ep.problems.append(problem)
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
        except Exception as err:
            raise EpisodeLogError(f"{path}: summary unreadable ({err})") from err
        if summary is None or not summary.chunk_indexes:
            raise EpisodeLogError(f"{path}: no chunk index")
        try:
            for record in reader.iter_metadata():
                builder.add_metadata(record.name, record.metadata)
        except Exception as err:
            builder.ep.problems.append(f"{path}: metadata unreadable ({err})")
        for index in summary.chunk_indexes:
            try:
                f.seek(index.chunk_start_offset + 1 + 8)
                chunk = mcap_records.Chunk.read(ReadDataStream(f))
                decoded = []
                for record in breakup_chunk(chunk, validate_crc=True):
                    if isinstance(record, mcap_records.Message):
                        channel = summary.channels[record.channel_id]
                        decoded.append((channel.topic,
                                        *_decode(channel, summary.schemas.get(channel.schema_id),
                                                 record)))
            except Exception as err:
                builder.ep.problems.append(
                    f"{path}: skipped damaged chunk at byte {index.chunk_start_offset} "
                    f"(sim time {index.message_start_time / 1e9:.3f}-"
                    f"{index.message_end_time / 1e9:.3f} s; {type(err).__name__}: {err})")
                continue
            for topic, schema_name, ns, msg in decoded:
                builder.add_message(topic, schema_name, ns, msg)
    ep = builder.finish()
    ep.truncated = True
    return ep


def _read_stream(path: str, problem: str) -> Episode:
    """Reads records in file order until the first damaged one."""
    builder = _Builder(path)
    schemas: dict[int, mcap_records.Schema] = {}
    channels: dict[int, mcap_records.Channel] = {}
    n_messages = 0
    complete = False
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, mcap_records.Schema):
                    schemas[record.id] = record
                elif isinstance(record, mcap_records.Channel):
                    channels[record.id] = record
                elif isinstance(record, mcap_records.Metadata):
                    builder.add_metadata(record.name, record.metadata)
                elif isinstance(record, mcap_records.Message):
                    channel = channels[record.channel_id]
                    schema_name, ns, msg = _decode(channel, schemas.get(channel.schema_id),
                                                   record)
                    builder.add_message(channel.topic, schema_name, ns, msg)
                    n_messages += 1
                elif isinstance(record, mcap_records.Footer):
                    complete = True
        except Exception as err:  # whatever the damage looks like, keep what came before it
            kind = "ends early" if isinstance(err, mcap_exceptions.EndOfFile) else "is damaged"
            builder.ep.problems.append(problem)
            builder.ep.problems.append(
                f"{path}: file {kind} after {n_messages} intact messages "
                f"({type(err).__name__}: {err})")
    ep = builder.finish()
    ep.truncated = not complete or bool(ep.problems)
    if n_messages == 0 and not builder.ep.metadata:
        raise EpisodeLogError(f"{path}: nothing readable; " + "; ".join(ep.problems))
    return ep


# --------------------------------------------------------------------------------------------
# Synthetic episode (tests, the --demo mode of experiments.render_episode, size measurements).
# --------------------------------------------------------------------------------------------


def _synthetic_depth(cam: CameraSpec, sphere_center: np.ndarray, radius: float) -> np.ndarray:
    """Z-depth of a 1.2 x 1.6 m table top (z = 0) and a sphere, far plane elsewhere."""
    from ndfjax.cameras import pixel_directions_cam

    rows, cols = np.mgrid[0:cam.height, 0:cam.width]
    d_cam = pixel_directions_cam(cam, np.stack([cols, rows], axis=-1))  # (H, W, 3), d_z = -1
    d_world = d_cam @ cam.R_world_cam.T
    o = cam.position_world
    depth = np.full((cam.height, cam.width), cam.far_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_table = -o[2] / d_world[..., 2]  # ray parameter = z-depth since d_z(cam) = -1
    hit = o + s_table[..., None] * d_world
    on_table = (s_table > 0) & (np.abs(hit[..., 0]) < 0.6) & (np.abs(hit[..., 1]) < 0.8)
    depth = np.where(on_table, s_table, depth)
    oc = o - sphere_center
    a = np.einsum("hwi,hwi->hw", d_world, d_world)
    b = 2.0 * d_world @ oc
    c = oc @ oc - radius**2
    disc = b * b - 4 * a * c
    s_sph = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    depth = np.where((disc > 0) & (s_sph > 0), np.minimum(depth, s_sph), depth)
    return depth.astype(np.float32)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return quat_xyzw_to_mat(q)


def write_synthetic_episode(path: str | os.PathLike, *, seed: int = 0, n_cameras: int = 4,
                            image_wh: tuple[int, int] = (64, 48), n_cloud: int = 300,
                            n_starts: int = 5, n_query: int = 50, n_iters: int = 40,
                            record_every: int = 10, duration_s: float = 1.0, rate_hz: float = 50.0,
                            compression: str = "lz4", chunk_size: int = 1 << 20) -> pathlib.Path:
    """Writes a plausible fake episode (a sphere on the table) through EpisodeWriter.

    Nothing here is physics; it exercises every logging call with the shapes of a real episode.
    Realistic size: image_wh=(640, 480), n_cloud=1000, n_starts=10, n_query=500,
    duration_s=5, rate_hz=50.

    Returns:
      The final path.
    """
    from ndfjax.cameras import default_cameras

    rng = np.random.default_rng(seed)
    radius = 0.05
    center = np.array([0.02, -0.03, radius])
    cams = [CameraSpec(c.name, c.T_world_cam, width=image_wh[0], height=image_wh[1])
            for c in default_cameras()[:n_cameras]]
    dirs = rng.normal(size=(n_cloud, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[:, 2] = np.abs(dirs[:, 2])  # the visible upper half
    cloud = center + radius * dirs
    T_world_obj0 = np.eye(4)
    T_world_obj0[:3, 3] = center - np.array([0.0, 0.0, radius])
    joint_names = [f"joint{i + 1}" for i in range(7)]
    meta = {"object_category": "mug", "object_params": {"scale": 0.25, "radius": radius},
            "synthetic": True}
    with EpisodeWriter(path, task="mug_on_rack", seed=seed, metadata=meta,
                       compression=compression, chunk_size=chunk_size) as w:
        w.log_scene([
            Box("table", _translate([0.0, 0.0, -0.01]), (0.6, 0.8, 0.01)),
            Cylinder("rack_pole", _translate([0.25, 0.2, 0.19]), 0.025, 0.19),
            Cylinder("rack_peg", _peg_pose(), 0.01, 0.075, capsule=True)])
        for cam in cams:
            w.log_depth(cam, _synthetic_depth(cam, center, radius), t=0.0)
        w.log_cloud("/cloud/object", cloud, t=0.0)
        for k, stage in enumerate(STAGES):
            target = center + rng.normal(scale=0.03, size=(n_query, 3))
            target[:, 2] += 0.06 * (k + 1)
            offsets = rng.normal(scale=0.08, size=(n_starts, 1, 3))
            init = np.stack([(target - target.mean(0)) @ _random_rotation(rng).T
                             + target.mean(0) for _ in range(n_starts)]) + offsets
            shrink = np.exp(-np.linspace(0, 4, n_iters))[None, :]  # (1, n_iters)
            e0 = rng.uniform(0.5, 1.5, size=(n_starts, 1))
            e_inf = rng.uniform(0.02, 0.3, size=(n_starts, 1))
            traj = e_inf + (e0 - e_inf) * shrink + 0.01 * rng.normal(size=(n_starts, n_iters))
            final_mix = np.clip(1.0 - e_inf[:, :, None] * 3, 0.0, 1.0)  # good starts end close
            final = final_mix * target[None] + (1.0 - final_mix) * init
            best = int(np.argmin(traj[:, -1]))
            iters = list(range(0, n_iters, record_every))
            iter_best = np.stack([init[best] + (final[best] - init[best]) * (1 - shrink[0, i])
                                  for i in iters])
            w.log_query_points(stage, target, final, traj[:, -1], starts_init=init,
                               energy_traj=traj, iter_best=iter_best, iter_index=iters, t=0.0)
            T = np.eye(4)
            T[:3, :3] = _rot_z(0.3 + k)
            T[:3, 3] = final[best].mean(0)
            w.log_pose(stage, T, t=0.0)
        n_t = int(round(duration_s * rate_hz))
        samples = []
        for i in range(n_t):
            t = i / rate_hz
            q = 0.4 * np.sin(2 * np.pi * 0.3 * t + np.arange(7))
            fingers = np.full(2, 0.04 * (i < n_t // 2))
            T_obj = T_world_obj0.copy()
            T_obj[2, 3] += 0.1 * max(0.0, t - 0.5 * duration_s)
            T_tcp = T_obj.copy()
            T_tcp[2, 3] += 0.12
            samples.append(TrajectorySample(t, q, fingers, T_obj, T_tcp))
        w.log_trajectory(samples, joint_names=joint_names, finger_names=["finger_l", "finger_r"])
        w.log_outcome({"grasp_success": True, "place_success_teleport": True,
                       "place_success_physical": False,
                       "failure_reason": "object slipped off the peg",
                       "timings": {"perception": 0.8, "optimisation": 12.5},
                       "metadata": {"note": "synthetic episode"}})
    return pathlib.Path(path)


def _translate(p: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _peg_pose() -> np.ndarray:
    """A peg tilted 50 degrees above horizontal (about world y), as on the reference rack."""
    tilt = np.deg2rad(90.0 - 50.0)
    c, s = np.cos(tilt), np.sin(tilt)
    T = _translate([0.25 - 0.075 * s, 0.2, 0.3 + 0.075 * c])
    T[:3, :3] = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    return T
