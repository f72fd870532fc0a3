"""IK success rate and time per solve / per IK step on reachable targets, and one pick-and-place.

    python -m experiments.bench_ik [--n_targets 200] [--seed 0] [--json PATH] [--pick_place 3]

Targets are the TCP poses of random joint configurations (uniform within the joint limits), kept
when the TCP lies above the table in the workspace in front of the robot and the hand stays clear
of the table, rack and shelf at that configuration, so every target is reachable by construction.
Each target is solved from the `home` pose with and without restarts, with and without the
collision-avoidance limit. With `--pick_place N`, N full pick-and-place motions of a box stand-in
(top grasp at the table centre, place on the shelf) are timed, split into IK and physics.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import mujoco
import numpy as np

from envs import robot
from envs import scene as scene_lib


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Benchmark settings.

    Attributes:
        n_targets: number of reachable targets.
        seed: seed of the random joint configurations.
        json: path of the JSON result ("" = none); a Markdown table is written next to it.
        pick_place: number of timed pick-and-place motions (0 = skip).
        workspace_lo, workspace_hi: (3,) world box the target TCP positions must lie in (m).
    """

    n_targets: int = 200
    seed: int = 0
    json: str = ""
    pick_place: int = 3
    workspace_lo: tuple[float, float, float] = (-0.35, -0.45, 0.02)
    workspace_hi: tuple[float, float, float] = (0.35, 0.45, 0.45)


def reachable_targets(scene, cfg: BenchConfig, ik_cfg: robot.IKConfig) -> list[np.ndarray]:
    """(4, 4) TCP targets from FK of random configurations, filtered to the workspace."""
    m = scene.model
    idx = robot.robot_index(m)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(cfg.seed)
    lo, hi = np.asarray(cfg.workspace_lo), np.asarray(cfg.workspace_hi)
    fromto = np.zeros(6)
    targets: list[np.ndarray] = []
    while len(targets) < cfg.n_targets:
        q = rng.uniform(idx.arm_lower, idx.arm_upper)
        d.qpos[:] = m.qpos0
        d.qpos[idx.arm_qpos] = q
        d.qpos[idx.finger_qpos] = ik_cfg.finger_opening_m
        mujoco.mj_kinematics(m, d)
        p = d.site_xpos[idx.tcp_site]
        if np.any(p < lo) or np.any(p > hi):
            continue
        clear = all(
            mujoco.mj_geomDistance(m, d, int(a), int(b), 0.05, fromto)
            > ik_cfg.collision_min_distance_m
            for a in ik_cfg.robot_collision_geoms
            for b in ik_cfg.env_collision_geoms
        )
        if clear:
            T = np.eye(4)
            T[:3, :3] = d.site_xmat[idx.tcp_site].reshape(3, 3)
            T[:3, 3] = p
            targets.append(T)
    return targets


def bench_ik(model, targets, q_init, ik_cfg: robot.IKConfig) -> dict:
    solver = robot.IKSolver(model, ik_cfg)  # built once, as the selection and executor do
    solver.solve(targets[0], q_init)
    times, cpu, iters, ok, attempts = [], [], [], [], []
    for T in targets:
        t0, c0 = time.perf_counter(), time.process_time()
        res = solver.solve(T, q_init)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        iters.append(res.iters)
        ok.append(res.success)
        attempts.append(res.attempts)
    times_ms = 1e3 * np.asarray(times)
    return {
        "success_rate": float(np.mean(ok)),
        "mean_ms_per_solve": float(times_ms.mean()),
        "median_ms_per_solve": float(np.median(times_ms)),
        "max_ms_per_solve": float(times_ms.max()),
        "ms_per_ik_step": float(times_ms.sum() / max(1, sum(iters))),
        # CPU time of this process: less affected than wall time by other jobs on a shared machine.
        "mean_cpu_ms_per_solve": float(1e3 * np.mean(cpu)),
        "median_cpu_ms_per_solve": float(1e3 * np.median(cpu)),
        "cpu_ms_per_ik_step": float(1e3 * np.sum(cpu) / max(1, sum(iters))),
        "mean_steps_per_solve": float(np.mean(iters)),
        "mean_attempts": float(np.mean(attempts)),
    }


def bench_pick_place(n: int) -> list[dict]:
    """Times n pick-and-place motions of a box (top grasp at the table centre, onto the shelf)."""
    t0 = time.perf_counter()
    scene = scene_lib.build_scene(
        scene_lib.SceneConfig(task="bottle"), scene_lib.box_asset((0.02, 0.02, 0.06))
    )
    build_s = time.perf_counter() - t0
    cfg = robot.MotionConfig(ik=robot.ik_config_for_scene(scene))
    out = []
    for i in range(n):
        scene_lib.reset_to_home(scene)
        T_obj = scene_lib.get_object_pose(scene)
        T_grasp = np.eye(4)
        T_grasp[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T_grasp[:3, 3] = T_obj[:3, 3] + (0.0, 0.0, 0.10)
        T_obj_place = np.eye(4)
        T_obj_place[:3, 3] = scene_lib.SHELF_POS_WORLD
        T_place = T_obj_place @ np.linalg.inv(T_obj) @ T_grasp
        c0 = time.process_time()
        res = robot.execute_pick_place(scene, T_grasp, T_place, cfg)
        row = dict(res.timing)
        row["cpu_s"] = time.process_time() - c0
        row.update(
            trial=i,
            success=bool(res.success),
            reason=res.reason,
            log_rows=int(res.log["t"].shape[0]),
            other_s=res.timing["wall_s"] - res.timing["ik_s"] - res.timing["physics_s"],
            other_cpu_s=row["cpu_s"] - res.timing["ik_cpu_s"] - res.timing["physics_cpu_s"],
            us_per_physics_step=1e6
            * res.timing["physics_s"]
            / max(1.0, res.timing["physics_steps"]),
            scene_build_s=build_s if i == 0 else 0.0,
        )
        out.append(row)
    return out


def _markdown(result: dict) -> str:
    lines = [
        "| mode | success | mean ms/solve | median ms/solve | max ms/solve | ms/IK step "
        "| CPU mean ms/solve | CPU median ms/solve | CPU ms/IK step | steps/solve |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, r in result["ik"].items():
        lines.append(
            f"| {mode} | {r['success_rate']:.3f} | {r['mean_ms_per_solve']:.1f} | "
            f"{r['median_ms_per_solve']:.1f} | {r['max_ms_per_solve']:.0f} | "
            f"{r['ms_per_ik_step']:.3f} | {r['mean_cpu_ms_per_solve']:.1f} | "
            f"{r['median_cpu_ms_per_solve']:.1f} | {r['cpu_ms_per_ik_step']:.3f} | "
            f"{r['mean_steps_per_solve']:.1f} |"
        )
    if result["pick_place"]:
        lines += [
            "",
            "| trial | success | wall s | IK s | physics s | other s | CPU s | IK CPU s "
            "| physics CPU s | other CPU s | physics steps | sim s |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in result["pick_place"]:
            lines.append(
                f"| {r['trial']} | {r['success']} {r['reason']} | {r['wall_s']:.3f} | "
                f"{r['ik_s']:.3f} | {r['physics_s']:.3f} | {r['other_s']:.3f} | "
                f"{r['cpu_s']:.3f} | {r['ik_cpu_s']:.3f} | {r['physics_cpu_s']:.3f} | "
                f"{r['other_cpu_s']:.3f} | {int(r['physics_steps'])} | {r['sim_s']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def main(cfg: BenchConfig) -> dict:
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="mug", include_rack_and_shelf=True))
    ik_coll = robot.ik_config_for_scene(scene)
    ik_free = robot.IKConfig()
    targets = reachable_targets(scene, cfg, ik_coll)
    q_home = robot.robot_index(scene.model).q_home
    modes = {
        "restarts+collision": ik_coll,
        "no_restarts+collision": ik_coll.without_restarts(),
        "restarts": ik_free,
        "no_restarts": ik_free.without_restarts(),
    }
    result = {
        "config": dataclasses.asdict(cfg),
        "n_targets": len(targets),
        "ik": {name: bench_ik(scene.model, targets, q_home, c) for name, c in modes.items()},
        "pick_place": bench_pick_place(cfg.pick_place) if cfg.pick_place > 0 else [],
    }
    md = _markdown(result)
    print(md)
    if cfg.json:
        path = pathlib.Path(cfg.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2))
        path.with_suffix(".md").write_text(md)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n_targets", type=int, default=BenchConfig.n_targets)
    parser.add_argument("--seed", type=int, default=BenchConfig.seed)
    parser.add_argument("--json", type=str, default=BenchConfig.json)
    parser.add_argument("--pick_place", type=int, default=BenchConfig.pick_place)
    args = parser.parse_args()
    main(
        BenchConfig(
            n_targets=args.n_targets, seed=args.seed, json=args.json, pick_place=args.pick_place
        )
    )
