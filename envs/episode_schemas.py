"""JSON schemas of the episode log's messages and the helpers that turn arrays into JSON.

Foxglove's well-known schemas (`foxglove.<Name>`, written from Foxglove's published field lists,
JSON Schema draft 2020-12) and ours (`ndfjax.<Name>`); time stamps, poses (x, y, z, w
quaternions), base64 payloads and NaN-as-null conversions shared by the writer
(envs/episode_writer.py) and the reader (envs/episode_reader.py). See docs/LOGGING.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ndfjax import se3

STAGES = ("grasp", "place")
IMAGE_FORMATS = ("jpeg", "png")  # CompressedImage formats we write (Foxglove also reads webp, avif)
WORLD_FRAME = "world"
# Rotation from the Foxglove/OpenCV optical camera frame (+x right, +y down, +z forward) to the
# MuJoCo camera frame of ndfjax.cameras (+x right, +y up, looks along -z).
R_CAM_OPTICAL = np.diag([1.0, -1.0, -1.0])
_ROT_TOL = 1e-4  # rotation orthonormality; float32 poses from JAX are off by ~1e-7
COMPRESSIONS = ("lz4", "zstd", "none")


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
FLOAT32_TYPE = 7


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


def _frame_transform() -> dict:
    return _obj("foxglove.FrameTransform", {
        "timestamp": _time_schema(), "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"}, "translation": _vec3(), "rotation": _quat()})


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
        "foxglove.CompressedImage": _obj("foxglove.CompressedImage", {
            "timestamp": _time_schema(), "frame_id": {"type": "string"}, "data": _b64(),
            "format": {"type": "string", "enum": list(IMAGE_FORMATS)}}),
        "foxglove.FrameTransform": _frame_transform(),
        "foxglove.FrameTransforms": _obj("foxglove.FrameTransforms", {
            "transforms": _array(_frame_transform())}),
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
            "grasp_index": {"type": ["integer", "null"]},
            "place_index": {"type": ["integer", "null"]},
            "timings": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
            "metadata": {"type": "object"}},
            description="Result of one episode; grasp_index and place_index are the executed "
                        "starts (null: none executed); timings in seconds of wall-clock time."),
        "ndfjax.Event": _obj("ndfjax.Event", {
            "timestamp": _time_schema(), "name": {"type": "string"}},
            description="A named instant of the episode (e.g. 'grasp': the fingers have "
                        "closed; 'final': the end state)."),
    }
    return {name: _root(s) for name, s in schemas.items()}


SCHEMAS: dict[str, dict] = _build_schemas()
"""JSON schema documents by schema name (`foxglove.RawImage`, ..., `ndfjax.Outcome`)."""


# --------------------------------------------------------------------------------------------
# Small helpers: time, poses, validation.
# --------------------------------------------------------------------------------------------


def sim_time_ns(t: float) -> int:
    t = float(t)
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f"sim time t={t!r} s must be finite and >= 0 (seconds of simulated time)")
    return int(round(t * 1e9))


def stamp_json(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def check_pose(T: Any, what: str) -> np.ndarray:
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


def check_points(points: Any, what: str, ndim_shape: tuple) -> np.ndarray:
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
    """Rotation matrix (3, 3) to a unit quaternion (x, y, z, w), Foxglove's order, w >= 0
    (`ndfjax.se3.mat_to_quat`, reordered)."""
    return np.roll(se3.mat_to_quat(np.asarray(R, np.float64), xp=np), -1)


def quat_xyzw_to_mat(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) to a rotation matrix (3, 3) (`ndfjax.se3.quat_to_mat`)."""
    return se3.quat_to_mat(np.roll(np.asarray(q, np.float64), 1), xp=np)


def pose_json(T: np.ndarray) -> dict:
    q = mat_to_quat_xyzw(T[:3, :3])
    return {"position": dict(zip("xyz", map(float, T[:3, 3]), strict=True)),
            "orientation": dict(zip("xyzw", map(float, q), strict=True))}


def pose_from_json(position: Mapping, orientation: Mapping) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_mat([orientation[k] for k in "xyzw"])
    T[:3, 3] = [position[k] for k in "xyz"]
    return T


def num_or_null(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def nan_if_null(values: Iterable) -> list[float]:
    return [float("nan") if v is None else float(v) for v in values]


def jsonable(value: Any, what: str) -> Any:
    """Converts numpy scalars/arrays and tuples to JSON types; non-finite floats become None."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, f"{what}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, what) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist(), what)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return num_or_null(value)
    if value is None or isinstance(value, str):
        return value
    raise ValueError(f"{what}: value {value!r} of type {type(value).__name__} is not "
                     "JSON-serialisable; pass numbers, strings, bools, lists, dicts or arrays")




def rgba_json(color: Sequence[float]) -> dict:
    c = [float(v) for v in color]
    if len(c) == 3:
        c.append(1.0)
    if len(c) != 4:
        raise ValueError(f"color must be (r, g, b) or (r, g, b, a) in [0, 1], got {color!r}")
    return dict(zip("rgba", c, strict=True))
