"""Episode logging to MCAP with Foxglove's well-known JSON schemas, and reading episodes back.

One episode (perception, pose optimisation, robot execution, outcome) is one `.mcap` file that
opens in Foxglove (3D, Image, Plot and Raw Messages panels) and loads back into NumPy arrays with
`read_episode`. See docs/LOGGING.md for the topics, schemas, encodings and frames.

This module is the public entry point; the work is done in three modules: envs/episode_schemas.py
(message schemas and JSON conversions), envs/episode_writer.py (EpisodeWriter) and
envs/episode_reader.py (read_episode); envs/episode_synthetic.py writes a synthetic episode (the
tests, the `--demo` mode of experiments.render_episode, size measurements).

Encoding: every channel uses JSON message encoding with a `jsonschema` schema. Foxglove schemas
are named `foxglove.<Name>`; ours are `ndfjax.JointState`, `ndfjax.Outcome`,
`ndfjax.PoseOptSummary`. Binary payloads (image pixels, point data) are base64 strings of packed
little-endian float32, so arrays round-trip bit-exactly. Other numbers are JSON numbers (Python's
float repr round-trips float64 exactly); non-finite numbers in JSON are written as `null` and read
back as NaN, because JSON has no NaN.

Time (simulated, nanoseconds in the file, seconds in the API) and crash safety (written as
`.<name>.partial`, renamed on close, kept as `<stem>.failed.mcap` on an exception): see
envs/episode_writer.py.
"""


from __future__ import annotations

from envs.episode_reader import (
    CameraRecord,
    Episode,
    QueryRecord,
    RgbRecord,
    decode_point_cloud,
    read_episode,
)
from envs.episode_schemas import (
    SCHEMAS,
    STAGES,
    WORLD_FRAME,
    EpisodeLogError,
    mat_to_quat_xyzw,
    quat_xyzw_to_mat,
)
from envs.episode_synthetic import write_synthetic_episode
from envs.episode_writer import (
    Box,
    Cylinder,
    EpisodeWriter,
    Mesh,
    Primitive,
    TrajectorySample,
    body_geometry_from_mujoco,
    failed_path,
    partial_path,
    scene_primitives_from_mujoco,
)

__all__ = [
    "SCHEMAS",
    "STAGES",
    "WORLD_FRAME",
    "Box",
    "CameraRecord",
    "Cylinder",
    "Episode",
    "EpisodeLogError",
    "EpisodeWriter",
    "Mesh",
    "Primitive",
    "QueryRecord",
    "RgbRecord",
    "TrajectorySample",
    "body_geometry_from_mujoco",
    "decode_point_cloud",
    "failed_path",
    "mat_to_quat_xyzw",
    "partial_path",
    "quat_xyzw_to_mat",
    "read_episode",
    "scene_primitives_from_mujoco",
    "write_synthetic_episode",
]
