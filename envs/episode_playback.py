"""What an episode log needs so that a viewer (Foxglove) plays the execution back as it happened.

During execution, `PlaybackRecorder` (a `robot.TrajectoryLog`, passed to the Executor as its log)
keeps, at every trajectory sample, the world poses of the robot's bodies as MuJoCo computed them
(`data.xpos`, `data.xquat`, read only) and, a few times per second of sim time, a copy of `qpos`;
`on_phase` keeps the instants of the episode's phases ("grasp": the fingers have closed, ...).
`finish` adds one last sample at the end state. The physical check's settling is sampled too
(`tasks.check_place_physical(on_step=...)` feeds the same log), so the object's fall or swing
after the release plays back.

After execution, `log_playback` writes it all to an EpisodeWriter: the bodies' geometry once
(`/robot/links`, one entity per link attached to its frame, the object attached to `object`), the
link poses per sample (`/robot/tf`), the phase events (`/episode/events`) and colour frames of
the viewer camera (`/camera/viewer/rgb`, JPEG) rendered from a private MjData posed from the
copied qpos. Nothing here writes to the simulation's MjData, so recording changes no physics.

Colour frames need OpenGL (MUJOCO_GL=egl on a headless machine); without it they are left out
and `log_playback` says so in its return value, everything else is logged.
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs import episode_writer, render, robot

FRAME_HZ = 5.0  # colour frames per second of sim time: enough to follow the motion, ~80 per episode
FRAME_WH = (320, 240)  # colour frame size, pixels (keeps the 2-core main job's added time small)
JPEG_QUALITY = 80


def robot_bodies(model: mujoco.MjModel) -> list[int]:
    """Ids of the robot's bodies: the kinematic tree that holds panda_joint1 (base included)."""
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, robot.ARM_JOINTS[0])
    if jid < 0:
        raise ValueError(f"the model has no joint {robot.ARM_JOINTS[0]!r}; is the Panda in it?")
    root = int(model.body_rootid[int(model.jnt_bodyid[jid])])
    return [b for b in range(1, model.nbody) if int(model.body_rootid[b]) == root]


def _pose(xpos: np.ndarray, xquat_wxyz: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, xquat_wxyz)
    T[:3, :3], T[:3, 3] = R.reshape(3, 3), xpos
    return T


class PlaybackRecorder(robot.TrajectoryLog):
    """A TrajectoryLog that also keeps what `log_playback` needs (see the module docstring).

    Attributes (besides TrajectoryLog's):
      body_ids, body_names: the robot's bodies.
      xpos, xquat: per sample, (B, 3) positions and (B, 4) w-first quaternions of those bodies.
      frames: (sim time, qpos copy) at frame_hz.
      events: (name, sim time, qpos copy) per phase.
    """

    def __init__(self, model: mujoco.MjModel, hz: float = 50.0, frame_hz: float = FRAME_HZ):
        super().__init__(hz)
        if frame_hz <= 0:
            raise ValueError(f"frame_hz must be > 0, got {frame_hz}")
        self.body_ids = robot_bodies(model)
        self.body_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
                           for b in self.body_ids]
        self.frame_period = 1.0 / frame_hz
        self.next_frame_t = 0.0
        self.xpos: list[np.ndarray] = []
        self.xquat: list[np.ndarray] = []
        self.frames: list[tuple[float, np.ndarray]] = []
        self.events: list[tuple[str, float, np.ndarray]] = []

    def maybe_record(self, scene, idx: robot.RobotIndex) -> None:
        n = len(self.t)
        super().maybe_record(scene, idx)
        if len(self.t) == n:
            return
        d = scene.data
        self.xpos.append(d.xpos[self.body_ids].copy())
        self.xquat.append(d.xquat[self.body_ids].copy())
        if d.time + 1e-9 >= self.next_frame_t:
            self.next_frame_t = d.time + self.frame_period
            self.frames.append((float(d.time), d.qpos.copy()))

    def on_phase(self, name: str, scene) -> None:
        """`execute_and_check`'s on_phase callback: keeps the phase's time and qpos."""
        self.events.append((name, float(scene.data.time), scene.data.qpos.copy()))

    def finish(self, scene) -> None:
        """Records the end state (one more sample, a frame and the event "final")."""
        if self.t and scene.data.time > self.t[-1]:
            self.next_t = self.next_frame_t = float("-inf")
            self.maybe_record(scene, robot.robot_index(scene.model))
        self.events.append(("final", float(scene.data.time), scene.data.qpos.copy()))

    def T_world_bodies(self) -> np.ndarray:
        """(T, B, 4, 4) world poses of the robot's bodies at the samples."""
        return np.array([[_pose(p, q) for p, q in zip(ps, qs, strict=True)]
                         for ps, qs in zip(self.xpos, self.xquat, strict=True)]).reshape(
            len(self.xpos), len(self.body_ids), 4, 4)


def log_playback(writer: episode_writer.EpisodeWriter, scene, rec: PlaybackRecorder,
                 frame_wh: tuple[int, int] = FRAME_WH) -> str:
    """Writes the recorded bodies, link poses, events and colour frames (module docstring).

    Call after `writer.log_trajectory(rec.samples(), ...)` or before: topics are independent.

    Returns:
      "" when everything was logged, else why the colour frames were left out.
    """
    m = scene.model
    frames = {b: n for b, n in zip(rec.body_ids, rec.body_names, strict=True)}
    if getattr(scene, "has_object", False):
        frames[int(scene.object_body)] = "object"  # its pose is /tf's world -> object
    writer.log_body_geometry(episode_writer.body_geometry_from_mujoco(m, frames))
    for t, T in zip(rec.t, rec.T_world_bodies(), strict=True):
        writer.log_body_poses(rec.body_names, T, t)
    for name, t, _ in sorted(rec.events, key=lambda e: e[1]):
        writer.log_event(name, t)
    # The phase instants get a frame of their own, so figures show exactly the grasp and the end.
    shots = {round(t, 9): q for t, q in rec.frames}
    shots.update({round(t, 9): q for _, t, q in rec.events})
    try:
        cam = render.ColorCamera(m, render.viewer_camera(m, *frame_wh))
    except RuntimeError as err:
        return f"no colour frames: {err}"
    with cam:
        for t in sorted(shots):
            writer.log_rgb(cam.spec, cam.render(shots[t]), t, jpeg_quality=JPEG_QUALITY)
    return ""
