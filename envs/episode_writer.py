"""Writing one episode to MCAP: EpisodeWriter and the entities of primitives and markers
(the primitives themselves: envs/episode_primitives.py).

Every channel uses JSON message encoding with a `jsonschema` schema (envs/episode_schemas.py).
Time: every `log_time`, `publish_time` and Foxglove `timestamp` is nanoseconds of SIMULATED time;
the API takes seconds (`t`). Within one topic, times must not decrease (checked on write).

Crash safety: the file is written as `.<name>.partial` in the target folder and renamed to the
final name by `close()`. If the `with` block raises, the file is finalised (footer and index
written, plus a Metadata record "error") and kept as `<stem>.failed.mcap`; the exception
propagates. No partial file ever sits under the final name.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pathlib
import traceback
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from mcap import writer as mcap_writer

from envs.episode_primitives import (  # noqa: F401  (re-exported)
    Box,
    Cylinder,
    Mesh,
    Primitive,
    body_geometry_from_mujoco,
    scene_primitives_from_mujoco,
)
from envs.episode_schemas import (
    COMPRESSIONS,
    FLOAT32_TYPE,
    IMAGE_FORMATS,
    R_CAM_OPTICAL,
    SCHEMAS,
    STAGES,
    WORLD_FRAME,
    check_points,
    check_pose,
    jsonable,
    num_or_null,
    pose_json,
    rgba_json,
    sim_time_ns,
    stamp_json,
)
from envs.provenance import ndfjax_version
from ndfjax.cameras import CameraSpec


def _empty_entity(entity_id: str, ns: int, frame_id: str = WORLD_FRAME,
                  frame_locked: bool = False) -> dict:
    return {"timestamp": stamp_json(ns), "frame_id": frame_id, "id": entity_id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": frame_locked, "metadata": [],
            "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
            "triangles": [], "texts": [], "models": []}


def _primitive_entity(prim: Primitive, ns: int) -> dict:
    ent = _empty_entity(prim.name, ns)
    _add_primitive(ent, prim)
    return ent


def _mesh_json(prim: Mesh) -> dict:
    T = check_pose(prim.T_world_mesh, f"Mesh {prim.name!r}")
    v = check_points(prim.vertices_m, f"Mesh {prim.name!r} vertices_m", (None, 3))
    f = np.asarray(prim.faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer) or (
            f.size and (f.min() < 0 or f.max() >= v.shape[0])):
        raise ValueError(f"Mesh {prim.name!r}: faces must be (F, 3) integer indices into the "
                         f"{v.shape[0]} vertices, got shape {f.shape} dtype {f.dtype}")
    return {"pose": pose_json(T),
            "points": [{"x": float(a), "y": float(b), "z": float(c)} for a, b, c in v],
            "color": rgba_json(prim.color), "colors": [],
            "indices": [int(i) for i in f.reshape(-1)]}


def _add_primitive(ent: dict, prim: Primitive) -> None:
    """Appends a Box, Cylinder (capsule) or Mesh to a SceneEntity dict."""
    if isinstance(prim, Mesh):
        ent["triangles"].append(_mesh_json(prim))
    elif isinstance(prim, Box):
        T = check_pose(prim.T_world_box, f"Box {prim.name!r}")
        half = np.asarray(prim.half_extents_m, np.float64)
        if half.shape != (3,) or np.any(half <= 0):
            raise ValueError(f"Box {prim.name!r}: half_extents_m must be 3 positive numbers")
        size = dict(zip("xyz", map(float, 2 * half), strict=True))
        ent["cubes"].append({"pose": pose_json(T), "size": size, "color": rgba_json(prim.color)})
    elif isinstance(prim, Cylinder):
        T = check_pose(prim.T_world_cyl, f"Cylinder {prim.name!r}")
        r, h = float(prim.radius_m), float(prim.half_length_m)
        if not (r > 0 and h >= 0):
            raise ValueError(f"Cylinder {prim.name!r}: need radius_m > 0 and half_length_m >= 0")
        ent["cylinders"].append({"pose": pose_json(T), "size": {"x": 2 * r, "y": 2 * r,
                                                                 "z": 2 * h},
                                 "bottom_scale": 1.0, "top_scale": 1.0,
                                 "color": rgba_json(prim.color)})
        if prim.capsule:
            for sign in (-1.0, 1.0):
                Tc = T.copy()
                Tc[:3, 3] = T[:3, 3] + sign * h * T[:3, 2]
                ent["spheres"].append({"pose": pose_json(Tc),
                                       "size": {"x": 2 * r, "y": 2 * r, "z": 2 * r},
                                       "color": rgba_json(prim.color)})
    else:
        raise ValueError(f"scene primitive must be Box, Cylinder or Mesh, got "
                         f"{type(prim).__name__}")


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
        ent["arrows"].append({"pose": pose_json(T_arrow), "shaft_length": 0.75 * length_m,
                              "shaft_diameter": 0.08 * length_m, "head_length": 0.25 * length_m,
                              "head_diameter": 0.18 * length_m,
                              "color": rgba_json((*colors[axis], alpha))})
    ent["cubes"].append({"pose": pose_json(T_world_x),
                         "size": {"x": 0.2 * length_m, "y": 0.2 * length_m, "z": 0.2 * length_m},
                         "color": rgba_json((0.95, 0.8, 0.1, alpha))})
    if label:
        T_text = T_world_x.copy()
        T_text[:3, 3] += np.array([0.0, 0.0, 1.3 * length_m])
        ent["texts"].append({"pose": pose_json(T_text), "billboard": True, "font_size": 14.0,
                             "scale_invariant": True, "color": rgba_json((1, 1, 1, 1)),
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
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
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
        self._mcap.start(profile="", library=f"ndfjax {ndfjax_version()} episode_log")
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last_ns: dict[str, int] = {}
        self._max_ns = 0
        self._closed = False
        self._camera_sizes: dict[str, tuple[int, int]] = {}  # name -> (width, height) logged
        self._depth_cameras: set[str] = set()
        meta = {"task": task, "seed": self.seed, "ndfjax_version": ndfjax_version(),
                "time_unit": "nanoseconds of simulated time", "frame": WORLD_FRAME}
        for key, value in (metadata or {}).items():
            meta[str(key)] = jsonable(value, f"metadata[{key!r}]")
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
        pose = pose_json(T)
        self._write(topic, "foxglove.FrameTransform", {
            "timestamp": stamp_json(ns), "parent_frame_id": parent, "child_frame_id": child,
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
        return {"timestamp": stamp_json(ns), "frame_id": frame, "pose": pose_json(np.eye(4)),
                "point_stride": 4 * len(cols),
                "fields": [{"name": n, "offset": 4 * i, "type": FLOAT32_TYPE}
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
        ns = sim_time_ns(t)
        name = camera_spec.name
        if not name or "/" in name:
            raise ValueError(f"camera name {name!r} must be non-empty and contain no '/'")
        if name in self._camera_sizes and name not in self._depth_cameras:
            raise ValueError(f"camera {name!r} already logs colour images; give the depth "
                             "camera its own name")
        self._depth_cameras.add(name)
        depth = np.asarray(depth_m)
        if depth.shape != (camera_spec.height, camera_spec.width):
            raise ValueError(f"depth image for camera {name!r} has shape {depth.shape}, expected "
                             f"(height, width) = ({camera_spec.height}, {camera_spec.width})")
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth image for camera {name!r} must be float metres, got "
                             f"dtype {depth.dtype}")
        optical = self._log_camera(camera_spec, ns)
        pixels = np.ascontiguousarray(depth, "<f4")
        self._write(f"/camera/{name}/depth", "foxglove.RawImage", {
            "timestamp": stamp_json(ns), "frame_id": optical, "width": int(camera_spec.width),
            "height": int(camera_spec.height), "encoding": "32FC1",
            "step": 4 * int(camera_spec.width),
            "data": base64.b64encode(pixels.tobytes()).decode()}, ns)

    def _log_camera(self, camera_spec: CameraSpec, ns: int) -> str:
        """Camera pose (world -> <cam> -> <cam>_optical) and calibration; returns the optical
        frame's name."""
        name = camera_spec.name
        T_world_cam = check_pose(camera_spec.T_world_cam, f"camera {name!r} T_world_cam")
        optical = f"{name}_optical"
        f = float(camera_spec.focal_px)
        # Pixel centres sit at integer coordinates in both ndfjax.cameras and OpenCV/Foxglove.
        cx, cy = 0.5 * camera_spec.width - 0.5, 0.5 * camera_spec.height - 0.5
        T_cam_optical = np.eye(4)
        T_cam_optical[:3, :3] = R_CAM_OPTICAL
        self._transform(f"/camera/{name}/tf", WORLD_FRAME, name, T_world_cam, ns)
        self._transform(f"/camera/{name}/tf", name, optical, T_cam_optical, ns)
        self._write(f"/camera/{name}/calibration", "foxglove.CameraCalibration", {
            "timestamp": stamp_json(ns), "frame_id": optical, "width": int(camera_spec.width),
            "height": int(camera_spec.height), "distortion_model": "plumb_bob",
            "D": [0.0] * 5, "K": [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
            "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "P": [f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0]}, ns)
        self._camera_sizes[name] = (int(camera_spec.width), int(camera_spec.height))
        return optical

    def log_rgb(self, camera_spec: CameraSpec, rgb: np.ndarray, t: float,
                image_format: str = "jpeg", jpeg_quality: int = 85) -> None:
        """Logs one colour image as foxglove.CompressedImage on /camera/<name>/rgb.

        The camera's pose and calibration (/camera/<name>/tf, /camera/<name>/calibration) are
        logged with its first image only: the cameras of a scene do not move. A camera logs
        either depth or colour images, not both (they would need two calibrations).

        Args:
          camera_spec: the camera (name, T_world_cam in MuJoCo convention, width, height, fovy).
          rgb: (H, W, 3) uint8, row 0 at the top.
          t: simulated time of the image, seconds.
          image_format: "jpeg" (small, lossy) or "png" (lossless).
          jpeg_quality: 1-95, JPEG only.
        """
        from PIL import Image

        ns = sim_time_ns(t)
        name = camera_spec.name
        if not name or "/" in name:
            raise ValueError(f"camera name {name!r} must be non-empty and contain no '/'")
        img = np.asarray(rgb)
        if img.shape != (camera_spec.height, camera_spec.width, 3) or img.dtype != np.uint8:
            raise ValueError(f"colour image for camera {name!r} must be uint8 (height, width, 3) "
                             f"= ({camera_spec.height}, {camera_spec.width}, 3), got "
                             f"{img.dtype} {img.shape}")
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
        if name in self._depth_cameras:
            raise ValueError(f"camera {name!r} already logs depth images; give the colour "
                             "camera its own name")
        if name not in self._camera_sizes:
            self._log_camera(camera_spec, ns)
        elif self._camera_sizes[name] != (camera_spec.width, camera_spec.height):
            raise ValueError(f"camera {name!r} changed size from {self._camera_sizes[name]} to "
                             f"{(camera_spec.width, camera_spec.height)}")
        buf = io.BytesIO()
        if image_format == "jpeg":
            Image.fromarray(img).save(buf, format="JPEG", quality=int(jpeg_quality))
        else:
            Image.fromarray(img).save(buf, format="PNG")
        self._write(f"/camera/{name}/rgb", "foxglove.CompressedImage", {
            "timestamp": stamp_json(ns), "frame_id": f"{name}_optical",
            "data": base64.b64encode(buf.getvalue()).decode(), "format": image_format}, ns)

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
        ns = sim_time_ns(t)
        pts = check_points(points, f"cloud on {topic}", (None, 3))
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
        ns = sim_time_ns(t)
        target = check_points(target_pts, f"{stage} target_pts", (None, 3))
        n_query = target.shape[0]
        final = check_points(starts_final, f"{stage} starts_final", (None, n_query, 3))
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
            init = check_points(starts_init, f"{stage} starts_init", (n_starts, n_query, 3))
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
            ib = check_points(iter_best, f"{stage} iter_best", (None, n_query, 3))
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
            "timestamp": stamp_json(ns), "stage": stage, "n_starts": n_starts, "n_query": n_query,
            "best_index": best, "final_energies": [num_or_null(v) for v in e],
            "energy_traj": None if traj is None else [[num_or_null(v) for v in row]
                                                      for row in traj],
            "iteration_indices": iters}, ns)

    def log_pose(self, name: str, T_world_x: np.ndarray, t: float = 0.0,
                 marker: bool = True) -> None:
        """Logs a chosen pose (e.g. "grasp", "place") as world -> <name> on /pose/<name>.

        With `marker`, an axes marker (x red, y green, z blue) is added on /markers/<name>.
        """
        if not name or "/" in name:
            raise ValueError(f"pose name {name!r} must be non-empty and contain no '/'")
        ns = sim_time_ns(t)
        T = check_pose(T_world_x, f"pose {name!r}")
        self._transform(f"/pose/{name}", WORLD_FRAME, name, T, ns)
        if marker:
            self._write(f"/markers/{name}", "foxglove.SceneUpdate", {
                "deletions": [], "entities": [_axes_entity(name, T, ns, label=name)]}, ns)

    def log_joint_state(self, names: Sequence[str], q: np.ndarray, t: float) -> None:
        """Logs joint positions (J,) with their names on /robot/joint_states."""
        ns = sim_time_ns(t)
        names = [str(n) for n in names]
        q = np.atleast_1d(np.asarray(q, np.float64))
        if q.ndim != 1 or q.shape[0] != len(names):
            raise ValueError(f"joint state: {len(names)} names but q has shape {np.shape(q)}")
        if not np.all(np.isfinite(q)):
            raise ValueError("joint state: q contains NaN or inf")
        self._write("/robot/joint_states", "ndfjax.JointState",
                    {"timestamp": stamp_json(ns), "names": names,
                     "positions": [float(v) for v in q]}, ns)

    def log_object_pose(self, T_world_obj: np.ndarray, t: float) -> None:
        """Logs the object pose as FrameTransform world -> object on /tf."""
        self._transform("/tf", WORLD_FRAME, "object", check_pose(T_world_obj, "T_world_obj"),
                        sim_time_ns(t))

    def log_tcp_pose(self, T_world_tcp: np.ndarray, t: float) -> None:
        """Logs the tool-centre-point pose as FrameTransform world -> tcp on /tf."""
        self._transform("/tf", WORLD_FRAME, "tcp", check_pose(T_world_tcp, "T_world_tcp"),
                        sim_time_ns(t))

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

    def log_body_geometry(self, frames: Mapping[str, Sequence[Primitive]], t: float = 0.0,
                          topic: str = "/robot/links") -> None:
        """Logs moving bodies (robot links, the object) as one foxglove.SceneUpdate.

        Each frame name becomes one entity with `frame_id` = that name and `frame_locked` true,
        holding the primitives (poses in that frame, e.g. from `body_geometry_from_mujoco`).
        Logged once; Foxglove then draws each entity wherever the frame is at the current time,
        so the bodies move with the poses logged by `log_body_poses` (or /tf for "object").
        """
        ns = sim_time_ns(t)
        ents = []
        for frame, prims in frames.items():
            if not frame or "/" in frame:
                raise ValueError(f"body frame name {frame!r} must be non-empty, without '/'")
            ent = _empty_entity(frame, ns, frame_id=frame, frame_locked=True)
            for prim in prims:
                _add_primitive(ent, prim)
            ents.append(ent)
        self._write(topic, "foxglove.SceneUpdate", {"deletions": [], "entities": ents}, ns)

    def log_body_poses(self, names: Sequence[str], T_world_bodies: np.ndarray, t: float,
                       topic: str = "/robot/tf") -> None:
        """Logs world -> <name> of several bodies at one time as one foxglove.FrameTransforms.

        Args:
          names: (B,) frame names (the `frames` of log_body_geometry).
          T_world_bodies: (B, 4, 4) poses.
          t: simulated time, seconds.
        """
        ns = sim_time_ns(t)
        T_all = np.asarray(T_world_bodies, np.float64)
        names = [str(n) for n in names]
        if T_all.shape != (len(names), 4, 4):
            raise ValueError(f"body poses: {len(names)} names but poses of shape {T_all.shape}, "
                             f"expected ({len(names)}, 4, 4)")
        transforms = []
        for name, T in zip(names, T_all, strict=True):
            pose = pose_json(check_pose(T, f"body pose {name!r}"))
            transforms.append({"timestamp": stamp_json(ns), "parent_frame_id": WORLD_FRAME,
                               "child_frame_id": name, "translation": pose["position"],
                               "rotation": pose["orientation"]})
        self._write(topic, "foxglove.FrameTransforms", {"transforms": transforms}, ns)

    def log_event(self, name: str, t: float) -> None:
        """Logs a named instant (e.g. "grasp", "final") on /episode/events (ndfjax.Event)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"event name must be a non-empty string, got {name!r}")
        ns = sim_time_ns(t)
        self._write("/episode/events", "ndfjax.Event", {"timestamp": stamp_json(ns),
                                                        "name": name}, ns)

    def log_scene(self, primitives: Sequence[Box | Cylinder], t: float = 0.0,
                  topic: str = "/scene") -> None:
        """Logs static context (table, rack, shelf) as one foxglove.SceneUpdate."""
        ns = sim_time_ns(t)
        ents = [_primitive_entity(p, ns) for p in primitives]
        ids = [e["id"] for e in ents]
        if len(set(ids)) != len(ids):
            raise ValueError(f"scene primitive names must be unique, got {ids}")
        self._write(topic, "foxglove.SceneUpdate", {"deletions": [], "entities": ents}, ns)

    _OUTCOME_KEYS = ("grasp_success", "place_success_teleport", "place_success_physical",
                     "failure_reason", "grasp_index", "place_index", "timings", "metadata")

    def log_outcome(self, outcome: Mapping[str, Any], t: float | None = None) -> None:
        """Logs the episode outcome on /episode/outcome (ndfjax.Outcome).

        Args:
          outcome: keys among grasp_success, place_success_teleport, place_success_physical
            (bool or None if not evaluated), failure_reason (str), grasp_index and
            place_index (the executed starts; None or a negative number: none executed),
            timings (name -> seconds), metadata (free-form dict). task and seed come from the
            writer.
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
        ns = self._max_ns if t is None else sim_time_ns(t)
        msg: dict[str, Any] = {"timestamp": stamp_json(ns), "task": self.task, "seed": self.seed}
        for key in ("grasp_success", "place_success_teleport", "place_success_physical"):
            v = outcome.get(key)
            if v is not None and not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"outcome {key} must be bool or None, got {v!r}")
            msg[key] = None if v is None else bool(v)
        reason = outcome.get("failure_reason", "")
        msg["failure_reason"] = "" if reason is None else str(reason)
        for key in ("grasp_index", "place_index"):
            v = outcome.get(key)
            if v is not None and (isinstance(v, (bool, np.bool_))
                                  or not isinstance(v, (int, np.integer))):
                raise ValueError(f"outcome {key} must be an integer start index or None, "
                                 f"got {v!r}")
            msg[key] = None if v is None or v < 0 else int(v)
        timings = jsonable(dict(outcome.get("timings") or {}), "timings")
        if any(v is not None and not isinstance(v, (int, float)) for v in timings.values()):
            raise ValueError("outcome timings must map names to seconds (numbers)")
        msg["timings"] = timings
        msg["metadata"] = jsonable(dict(outcome.get("metadata") or {}), "outcome metadata")
        self._write("/episode/outcome", "ndfjax.Outcome", msg, ns)
