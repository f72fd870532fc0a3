"""The failure names of an episode, in one place, for the scripted expert and the policy.

Two vocabularies are recorded, and both are kept because recorded files use them:

* Policy episodes (`EpisodeRecord.failure_stage`, results/eval_*.json, docs/EVALUATION.md): one
  of FAILURE_STAGES, in pipeline order ("" = success of the physical pipeline), with the failing
  step's own reason in `detail`. A motion phase reason of envs.robot maps to its stage by
  `stage_of_motion`.
* Expert episodes (`demonstrator.EpisodeResult.reason`, collect_demos' statistics): "" on
  success, NO_GRASP_CANDIDATE, IK_INFEASIBLE, a motion phase reason of envs.robot itself, or a
  check's reason prefixed by its check (`grasp_reason`, `place_reason`).
"""

from __future__ import annotations

# Policy episode stages, in pipeline order.
NO_CLOUD = "no_cloud"  # the cameras saw no object
OPTIMISATION = "optimisation"  # every start's energy is NaN/inf
IK = "ik"  # no IK solution for a grasp-side pose
BLOCKED = "blocked"  # a grasp-side motion line is blocked
GRASP_MISS = "grasp_miss"  # the fingers closed on nothing, or the grasp check failed
GRASP_SLIP = "grasp_slip"  # the object dropped out of the hand during the lift
IK_PLACE = "ik_place"  # no IK solution for a place-side pose
PLACE_BLOCKED = "place_blocked"  # a place-side motion line is blocked
PLACE_MISS = "place_miss"  # the place check failed
ERROR = "error"  # an exception in a trial (recorded by envs/evaluation.py, which goes on)
FAILURE_STAGES = (NO_CLOUD, OPTIMISATION, IK, BLOCKED, GRASP_MISS, GRASP_SLIP, IK_PLACE,
                  PLACE_BLOCKED, PLACE_MISS, ERROR)

# envs.robot motion phase reasons -> policy stage.
_MOTION_STAGE = {
    "ik_pregrasp": IK, "ik_grasp": IK, "ik_lift": IK, "pregrasp_blocked": BLOCKED,
    "grasp_blocked": BLOCKED, "lift_blocked": BLOCKED, "grasp_empty": GRASP_MISS,
    "lift_dropped": GRASP_SLIP, "ik_preplace": IK_PLACE, "ik_place": IK_PLACE,
    "ik_retreat": IK_PLACE, "preplace_blocked": PLACE_BLOCKED,
    "place_blocked": PLACE_BLOCKED, "retreat_blocked": PLACE_BLOCKED,
}


def stage_of_motion(reason: str, default: str) -> str:
    """The policy stage of an envs.robot motion phase reason (`default` for one not listed)."""
    return _MOTION_STAGE.get(reason, default)


# Expert episode reasons.
NO_GRASP_CANDIDATE = "no_grasp_candidate"  # the task proposes no candidate for this instance
IK_INFEASIBLE = "ik_infeasible"  # no candidate's key poses all have IK solutions


def grasp_reason(check_reason: str) -> str:
    """The expert's reason for a failed grasp check (envs.tasks.GraspCheck.reason)."""
    return f"grasp_{check_reason}"


def place_reason(check_reason: str) -> str:
    """The expert's reason for a failed physical place check (envs.tasks.PlaceCheck.reason)."""
    return f"place_{check_reason}"
