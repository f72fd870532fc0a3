"""The record of one policy episode (`EpisodeRecord`, JSON-ready) and its MCAP outcome.

Written by envs/policy_env.py (`run_episode`, `run_host_episode`, `execute_and_check`), read by
the evaluation (envs/evaluation.py: results/eval_*.json), experiments.replay_trial and
scripts/replay_check.py. Failure names: envs/failures.py.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np


@dataclasses.dataclass
class EpisodeRecord:
    """Outcome of one episode (JSON-ready via `to_dict`).

    Attributes:
      trial: trial index; seed: the evaluation seed; task; pose_mode (evaluation.POSE_MODES);
      object_name: instance label (e.g. "test-1000003" or a mesh file name).
      instance_seed: ndfjax.shapes seed of a procedural object (-1: an external mesh).
      mesh_path: the external mesh file ("" for a procedural object).
      grasp_success: the grasp check after lifting.
      place_success_teleport: the teleport check, upright where the task requires it (None: not
        evaluated).
      place_success_teleport_lax: the reference's teleport check (no upright condition).
      place_success_physical: the full execution's check (None: not reached).
      place_success_physical_lax: the same without the upright condition.
      success_teleport: grasp AND teleport place. success_physical: grasp AND physical place.
      success_teleport_lax: grasp AND the reference's teleport place.
      failure_stage: "" when the physical pipeline succeeded, else one of
        envs.failures.FAILURE_STAGES.
      detail: the failing step's own reason (motion phase reason, check reason, error).
      grasp_index, place_index: chosen starts (-1: none). grasp_energy, place_energy: theirs.
      selection: {"enabled", "fallback", "rejected" {reason: n}, "ik_checks"}, and with the
        in-hand re-observation on, "reobserve" (`envs.reobserve.Reobservation.summary`, plus
        "measured": the in-hand pose errors without and with it; docs/POLICY.md).
      teleport_reason, physical_reason: the place checks' reasons ("" on success).
      timings: seconds per step ("render", "solve", "select", "teleport", "execute", ...).
      digests: `array_digest`s of what the host side was given, "cloud" (the observed cloud)
        and "solve" (every start's grasp pose and energy, place motion and energy): two runs of
        one trial whose records differ tell from these whether the observation, the solve or
        only the execution differed (empty where no solve reached the host side).
      poses: 4x4 nested lists, world frame: "T_world_obj_start", the chosen "T_world_tcp_grasp",
        "T_world_tcp_place" and "T_world_obj_place", and the object's pose at the end of the
        episode, "T_world_obj_final" (enough to replay the execution:
        `python -m experiments.replay_trial`); with the re-observation on also
        "T_world_tcp_reobserve", "T_motion_reobserved", "T_world_tcp_place_reobserved" (the
        executed place), "T_rel_place_alternatives" ((K, 4, 4)) and, for measurement only,
        "T_world_obj_reobserve_true".
    """

    trial: int
    seed: int
    task: str
    pose_mode: str
    object_name: str
    instance_seed: int = -1
    mesh_path: str = ""
    grasp_success: bool = False
    place_success_teleport: bool | None = None
    place_success_teleport_lax: bool | None = None
    place_success_physical: bool | None = None
    place_success_physical_lax: bool | None = None
    success_teleport: bool = False
    success_teleport_lax: bool = False
    success_physical: bool = False
    failure_stage: str = ""
    detail: str = ""
    grasp_index: int = -1
    place_index: int = -1
    grasp_energy: float | None = None
    place_energy: float | None = None
    selection: dict = dataclasses.field(default_factory=dict)
    teleport_reason: str = ""
    physical_reason: str = ""
    timings: dict = dataclasses.field(default_factory=dict)
    digests: dict = dataclasses.field(default_factory=dict)
    poses: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)




def outcome_dict(record: EpisodeRecord) -> dict:
    """The EpisodeWriter outcome of a record."""
    timings = {k: float(v) for k, v in record.timings.items() if v is not None}
    return {"grasp_success": bool(record.grasp_success),
            "place_success_teleport": record.place_success_teleport,
            "place_success_physical": record.place_success_physical,
            "failure_reason": (record.failure_stage + (f": {record.detail}" if record.detail
                                                       else "")) if record.failure_stage else "",
            "grasp_index": record.grasp_index, "place_index": record.place_index,  # executed
            "timings": timings,
            "metadata": {"object": record.object_name, "pose_mode": record.pose_mode,
                         "grasp_index": record.grasp_index, "place_index": record.place_index,
                         "selection": record.selection,
                         "success_teleport": record.success_teleport,
                         "success_physical": record.success_physical,
                         "teleport_reason": record.teleport_reason,
                         "physical_reason": record.physical_reason,
                         "detail": record.detail}}


def array_digest(*arrays) -> str:
    """The first 16 hex digits of the SHA-256 of the arrays' float32 values and shapes: equal
    for bitwise-equal float32 data, whatever the arrays' dtype (float32 is the precision the
    cloud and the solve have)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, np.float32))
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]
