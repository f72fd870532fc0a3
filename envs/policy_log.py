"""MCAP logging of a policy episode (envs.episode_log.EpisodeWriter): the observation, both
stages' starts and targets, the executed trajectory with what a viewer needs to play it back,
and the in-hand re-observation when it ran (docs/LOGGING.md).
"""

from __future__ import annotations

import pathlib
import warnings

import mujoco
import numpy as np

from envs import robot
from envs import scene as scene_lib
from envs.episode_record import EpisodeRecord
from envs.timing import StageTimer


def ensure_parent(path: str | pathlib.Path) -> pathlib.Path:
    """`path`, with its folder made."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def open_writer(path: str | pathlib.Path, record: EpisodeRecord):
    """An envs.episode_log.EpisodeWriter for a record's episode at `path` (its folder made), with
    the record's trial, object, object category and pose mode as metadata."""
    from envs import episode_log, tasks

    return episode_log.EpisodeWriter(
        ensure_parent(path), task=record.task, seed=int(record.seed),
        metadata={"trial": record.trial, "object": record.object_name,
                  "object_category": tasks.get(record.task).category,
                  "pose_mode": record.pose_mode})


def log_observation(writer, scene: scene_lib.Scene, images, cloud_world) -> None:
    """Scene primitives, depth images (CameraImages) and the cloud at sim time 0."""
    from envs import episode_log

    mujoco.mj_forward(scene.model, scene.data)
    geoms = scene.env_geoms
    writer.log_scene(episode_log.scene_primitives_from_mujoco(scene.model, scene.data, geoms))
    for img in images or ():
        writer.log_depth(img.camera, img.depth_m)
    if cloud_world is not None:
        writer.log_cloud("/cloud/object", np.asarray(cloud_world, np.float64))


def log_solution(writer, stage: str, query_pts_q: np.ndarray, T_all: np.ndarray,
                 energies: np.ndarray, target_pts_world: np.ndarray,
                 energy_traj: np.ndarray | None = None) -> None:
    """Every start's final query points and energy (and the target points) of one stage.

    Args:
      stage: "grasp" or "place".
      query_pts_q: (Q, 3) query points in their frame.
      T_all: (M, 4, 4) each start's final pose of that frame.
      energies: (M,).
      target_pts_world: (Q, 3) the target's query points (demo 0's, moved to the test cloud).
      energy_traj: optional (M, n_iters).
    """
    q = np.asarray(query_pts_q, np.float64)
    T = np.asarray(T_all, np.float64)
    starts = np.einsum("mij,qj->mqi", T[:, :3, :3], q) + T[:, None, :3, 3]  # (M, Q, 3)
    writer.log_query_points(stage, np.asarray(target_pts_world, np.float64), starts,
                            np.asarray(energies, np.float64),
                            energy_traj=None if energy_traj is None else np.asarray(energy_traj))


def log_execution(writer, scene: scene_lib.Scene, record: EpisodeRecord, playback) -> None:
    """The executed trajectory, and what a viewer needs to play it back (link poses, events,
    colour frames: envs/episode_playback.py), from an `episode_playback.PlaybackRecorder` that
    served as the Executor's log. The wall time taken goes to record.timings["log_playback"];
    colour frames that cannot be rendered (no OpenGL) are left out with a warning."""
    from envs import episode_playback

    with StageTimer(record.timings)("log_playback"):
        playback.finish(scene)
        if playback.t:
            writer.log_trajectory(playback.samples(), joint_names=robot.ARM_JOINTS,
                                  finger_names=robot.FINGER_JOINTS)
        why = episode_playback.log_playback(writer, scene, playback)
        if why:
            warnings.warn(f"{writer.path}: {why}", RuntimeWarning, stacklevel=2)


def log_stages(writer, targets, sol) -> None:
    """Both stages' starts and targets (the target drawn at the test cloud's mean)."""
    c = np.asarray(sol.center_world, np.float64)
    T_p = np.asarray(sol.T_world_fixture_hat) @ np.asarray(targets.T_fixture_p, np.float64)
    log_solution(writer, "grasp", np.asarray(targets.grasp_query_pts), sol.T_world_tcp_grasp,
                 sol.grasp_energy, np.asarray(targets.grasp_demo_pts) + c, sol.grasp_traj)
    log_solution(writer, "place", np.asarray(targets.place_query_pts), T_p, sol.place_energy,
                 np.asarray(targets.place_demo_pts) + c, sol.place_traj)


def log_reobservation(writer, seen) -> None:
    """The in-hand re-observation (envs/reobserve.py `Reobservation`, None: not run) at the
    simulation time it looked: its cloud on /cloud/object_in_hand and the place it chose to
    execute as the pose "place_reobserved"."""
    if seen is None:
        return
    t = float(seen.sim_time_s)
    if seen.cloud_world is not None:
        writer.log_cloud("/cloud/object_in_hand", np.asarray(seen.cloud_world, np.float64), t=t)
    writer.log_pose("place_reobserved", seen.T_world_tcp_place, t=t)
