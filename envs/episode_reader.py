"""Reading an episode MCAP back into NumPy arrays: read_episode, Episode and its records.

A good file is read through its index; with `recover=True` a damaged one is read chunk by chunk
(skipping damaged chunks) or record by record up to the damage. See docs/LOGGING.md.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from mcap import exceptions as mcap_exceptions
from mcap import records as mcap_records
from mcap import writer as mcap_writer
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.stream_reader import StreamReader, breakup_chunk

from envs.episode_schemas import (
    STAGES,
    WORLD_FRAME,
    EpisodeLogError,
    nan_if_null,
    pose_from_json,
)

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


RECOVER_HINT = "Pass recover=True"
"""How EpisodeLogError messages name the way out; command lines replace it with their flag."""


@dataclasses.dataclass
class RgbRecord:
    """The colour images of one camera (EpisodeWriter.log_rgb), decoded.

    Attributes:
      t: (T,) simulated times, seconds.
      images: (T, H, W, 3) uint8, row 0 at the top.
      format: "jpeg" or "png" (of the first image).
      K: (3, 3) intrinsics, or NaN when no calibration was logged.
      T_world_cam: (4, 4) camera pose (MuJoCo convention), or None.
    """

    t: np.ndarray
    images: np.ndarray
    format: str
    K: np.ndarray
    T_world_cam: np.ndarray | None

    def at(self, t: float) -> np.ndarray:
        """The image logged nearest to sim time `t` (H, W, 3)."""
        if not len(self.t):
            raise ValueError("no images logged")
        return self.images[int(np.argmin(np.abs(self.t - float(t))))]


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
      rgb: camera name -> RgbRecord (colour images during execution; empty in older files).
      links: foxglove.SceneEntity dicts from /robot/links (moving bodies, one per frame).
      link_t, link_names, T_world_links: (T,), [B], (T, B, 4, 4) poses of those frames from
        /robot/tf (empty in older files).
      events: event name -> sim time, seconds (/episode/events; "grasp", "final", ...).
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
    rgb: dict[str, RgbRecord] = dataclasses.field(default_factory=dict)
    links: list[dict] = dataclasses.field(default_factory=list)
    link_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    link_names: list[str] = dataclasses.field(default_factory=list)
    T_world_links: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0, 4, 4)))
    events: dict[str, float] = dataclasses.field(default_factory=dict)
    outcome: dict | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    error: dict | None = None
    truncated: bool = False
    problems: list[str] = dataclasses.field(default_factory=list)

    def executed_index(self, stage: str) -> int | None:
        """The start of `stage` ("grasp" or "place") the robot executed, or None.

        From the outcome's `grasp_index` / `place_index`; files written before those fields
        existed carry them in the outcome's metadata (-1 there: none executed).
        """
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        o = self.outcome or {}
        key = f"{stage}_index"
        v = o[key] if key in o else (o.get("metadata") or {}).get(key)
        return None if v is None or int(v) < 0 else int(v)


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
        self.rgb: dict[str, list[tuple[int, dict]]] = {}
        self.links: list[tuple[int, list[str], np.ndarray]] = []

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
            elif kind == "rgb":
                self.rgb.setdefault(cam, []).append((ns, msg))
            elif kind == "calibration":
                self.calib[cam] = msg
            elif kind == "tf" and msg["parent_frame_id"] == WORLD_FRAME:
                self.cam_tf[cam] = pose_from_json(msg["translation"], msg["rotation"])
        elif parts[0] == "query" and len(parts) == 3 and parts[1] in STAGES:
            q = self._query(parts[1])
            if parts[2] == "summary":
                q.energies = np.asarray(nan_if_null(msg["final_energies"]))
                q.best_index = int(msg["best_index"])
                if msg.get("energy_traj") is not None:
                    q.energy_traj = np.asarray([nan_if_null(r) for r in msg["energy_traj"]])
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
            self.ep.poses[parts[1]] = pose_from_json(msg["translation"], msg["rotation"])
        elif topic == "/robot/joint_states":
            self.joints.append((ns, list(msg["names"]), nan_if_null(msg["positions"])))
        elif topic == "/tf":
            child = msg["child_frame_id"]
            self.tf.setdefault(child, []).append(
                (ns, pose_from_json(msg["translation"], msg["rotation"])))
        elif topic == "/scene":
            self.ep.scene = list(msg["entities"])
        elif topic == "/robot/links":
            self.ep.links = list(msg["entities"])
        elif topic == "/robot/tf":
            tfs = msg["transforms"]
            self.links.append((ns, [m["child_frame_id"] for m in tfs],
                               np.stack([pose_from_json(m["translation"], m["rotation"])
                                         for m in tfs]) if tfs else np.zeros((0, 4, 4))))
        elif topic == "/episode/events":
            self.ep.events[str(msg["name"])] = ns / 1e9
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
        for cam, frames in self.rgb.items():
            ep.rgb[cam] = self._rgb_record(cam, frames)
        if self.links:
            ep.link_names = self.links[0][1]
            if any(names != ep.link_names for _, names, _ in self.links):
                ep.problems.append("body frame names change over time on /robot/tf; "
                                   "T_world_links uses the first set")
            keep = [k for k in self.links if k[1] == ep.link_names]
            ep.link_t = np.array([k[0] for k in keep]) / 1e9
            ep.T_world_links = np.stack([k[2] for k in keep])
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


    def _rgb_record(self, cam: str, frames: list[tuple[int, dict]]) -> RgbRecord:
        from PIL import Image

        images = []
        for _, msg in frames:
            with Image.open(io.BytesIO(base64.b64decode(msg["data"]))) as img:
                images.append(np.asarray(img.convert("RGB")))
        shapes = {im.shape for im in images}
        if len(shapes) > 1:
            raise EpisodeLogError(f"{self.ep.path}: colour images of camera {cam!r} change "
                                  f"size ({sorted(shapes)})")
        calib = self.calib.get(cam)
        K = (np.asarray(calib["K"], np.float64).reshape(3, 3) if calib
             else np.full((3, 3), np.nan))
        return RgbRecord(t=np.array([ns for ns, _ in frames]) / 1e9, images=np.stack(images),
                         format=str(frames[0][1]["format"]), K=K,
                         T_world_cam=self.cam_tf.get(cam))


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
            f"was cut short, e.g. a crash or a full disk). {RECOVER_HINT} to read its intact "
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
                f"truncated or corrupted. {RECOVER_HINT} to read its intact part.") from err
        if summary is None or not summary.chunk_indexes:
            raise EpisodeLogError(f"{path}: MCAP file has no chunk index; it was not written by "
                                  f"EpisodeWriter or its summary is damaged. {RECOVER_HINT}.")
        try:
            for record in reader.iter_metadata():
                builder.add_metadata(record.name, record.metadata)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                schema_name, ns, msg = _decode(channel, schema, message)
                builder.add_message(channel.topic, schema_name, ns, msg)
        except Exception as err:
            raise EpisodeLogError(
                f"{path}: damaged data ({type(err).__name__}: {err}). {RECOVER_HINT} to read "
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
