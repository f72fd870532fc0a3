"""The main job: one NDF pick-and-place episode per task with the shipped weights and demos.

    python -m experiments.pick_place [--tasks mug bowl bottle]
        [--preset auto|cpu-bf16|cpu|cpu-fast|gpu|reference]
        [--seed 0]
        [--pose upright|arbitrary] [--out-dir results] [--weights DIR] [--demos-root DIR]
        [--place-retry on|off] [--grasp-tilt on|off] [--compile-cache DIR|off]

For each task: targets from demos/<task>/, one unseen test instance at a random pose, observe
(4 depth cameras), solve (jitted; preset "auto" by default: "cpu-bf16", sized for 2 CPU cores, on a
CPU with bf16 instructions, else "cpu" in float32, "gpu" on a GPU; it prints which), select,
execute in MuJoCo, check. Prints what happened and writes results/pick_place_<task>.mcap and
results/pick_place_<task>.png (experiments/render_episode.py). Headless: set MUJOCO_GL=egl (else
rendering falls back to ray casting).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

import numpy as np

from envs.timing import Stopwatch


def _paper_tasks() -> tuple[str, ...]:
    from envs import tasks

    return tasks.PAPER_TASKS


@dataclasses.dataclass(frozen=True)
class PickPlaceConfig:
    """The main job's settings.

    Attributes:
      tasks: tasks to run, one episode each.
      preset: ndfjax.policy preset, or "auto" (`ndfjax.policy.auto_preset`: "cpu-bf16" on a
        CPU with bf16 instructions, "cpu" on one without, "gpu" on a GPU); "cpu-bf16": 2-core
        budget, bf16 matmuls; "cpu": the same in float32; "cpu-fast"; "gpu": the evaluation's;
        "reference" (`ndfjax.policy.PolicyConfig.preset`).
      seed: evaluation seed (instance, pose, render, solve key).
      pose: "upright" or "arbitrary".
      out_dir: where the MCAP logs and PNGs go.
      weights: weights folder ("" = shipped ndfjax/weights/occnet).
      demos_root: folder holding <task>/demo_*.npz ("" = shipped demos/).
      select: candidate selection on.
      max_ik_checks: IK feasibility checks allowed per episode in the selection (24: with 8
        surviving place starts, 12 were used up by the first grasp's unreachable places on the
        shelf, bowl seed 0, so no second grasp was ever tried).
      compile_cache: folder of JAX's persistent compilation cache, or "" / "off" to leave JAX as
        it is (`experiments.compile_cache`; the command line's default is
        `compile_cache.default_dir()`).
      place_retry: when the place line is blocked, back out and come in again from the task's
        retry approaches (envs.policy_env.EpisodeConfig.place_retry; the mug's).
      grasp_tilt: when no grasp start passes the selection, try their tilted copies
        (envs.selection.GRASP_TILTS_DEG; off: the lowest-energy fallback).
    """

    tasks: tuple[str, ...] = dataclasses.field(default_factory=lambda: _paper_tasks())
    preset: str = "auto"
    seed: int = 0
    pose: str = "upright"
    out_dir: str = "results"
    weights: str = ""
    demos_root: str = ""
    select: bool = True
    max_ik_checks: int = 24
    compile_cache: str = ""
    place_retry: bool = True
    grasp_tilt: bool = True

    def __post_init__(self):
        from envs import tasks  # (MuJoCo: imported when a config is made, not at import time)

        unknown = [t for t in self.tasks if t not in tasks.TASKS]
        if unknown or not self.tasks:
            raise ValueError(f"unknown tasks {unknown}; choose from {list(tasks.names())}.")
        from ndfjax import policy

        policy.resolve_preset(self.preset)  # ValueError naming the choices
        if self.pose not in ("upright", "arbitrary"):
            raise ValueError(f"pose must be 'upright' or 'arbitrary', got {self.pose!r}.")
        if self.seed < 0 or self.max_ik_checks < 1:
            raise ValueError(f"need seed >= 0 and max_ik_checks >= 1, got {self.seed}, "
                             f"{self.max_ik_checks}.")


def main(cfg: PickPlaceConfig) -> list[dict]:
    from envs import episode_log, evaluation, policy_env, selection
    from experiments import compile_cache, render_episode
    from ndfjax import policy, pretrained

    total = Stopwatch()
    compile_cache.enable(cfg.compile_cache)  # ValueError (a clear message) if unusable
    net_cfg, params = pretrained.load_pretrained(cfg.weights or None)
    preset, why = policy.resolve_preset(cfg.preset)
    print(f"preset {preset!r} ({why})")
    policy_cfg = policy.PolicyConfig.preset(preset).with_trajectory()  # energy curves
    root = pathlib.Path(cfg.demos_root) if cfg.demos_root else (
        pathlib.Path(__file__).resolve().parent.parent / "demos")
    out = pathlib.Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for task in cfg.tasks:
        watch = Stopwatch()
        targets, _ = evaluation.task_targets(task, str(root / task), params, net_cfg, policy_cfg)
        t_targets = watch.elapsed()
        spec = evaluation.make_trials(task, cfg.pose, 1, cfg.seed)[0]
        scene, T0, name = evaluation.build_trial_scene(spec)
        rec = policy_env.EpisodeRecord(trial=0, seed=cfg.seed, task=task, pose_mode=cfg.pose,
                                       object_name=name)
        rec.timings["targets"] = t_targets
        mcap = out / f"pick_place_{task}.mcap"
        ecfg = policy_env.EpisodeConfig(select=policy_env.SelectConfig(
            **selection.run_select_fields(cfg.select, cfg.max_ik_checks, cfg.grasp_tilt)),
            place_retry=cfg.place_retry)
        policy_env.run_episode(scene, task, params, net_cfg, policy_cfg, targets, T0,
                               policy.trial_key(cfg.seed, 0), record=rec, episode_cfg=ecfg,
                               mcap_path=mcap)
        png = render_episode.render(episode_log.read_episode(mcap), out / f"pick_place_{task}.png")
        wall = watch.elapsed()
        print(f"[{task}] object {name}, start xyz {np.round(T0[:3, 3], 3).tolist()}: "
              f"grasp {'OK' if rec.grasp_success else 'FAILED'}, place teleport "
              f"{rec.place_success_teleport}, place physical {rec.place_success_physical}, "
              f"stage '{rec.failure_stage or 'success'}' {rec.detail}")
        print(f"[{task}]   chosen grasp start {rec.grasp_index} (energy {rec.grasp_energy:.4g}), "
              f"place start {rec.place_index} (energy {rec.place_energy:.4g}); selection "
              f"{rec.selection}" if rec.grasp_index >= 0 else f"[{task}]   no candidate")
        print(f"[{task}]   times: " + ", ".join(f"{k} {v:.1f} s" for k, v in rec.timings.items())
              + f"; episode wall {wall:.1f} s; wrote {mcap} and {png}")
        records.append(rec.to_dict())
    print(f"total wall time {total.elapsed():.1f} s for {len(cfg.tasks)} tasks")
    return records


def parse_args(argv: list[str] | None = None) -> PickPlaceConfig:
    """The PickPlaceConfig of a command line (argparse exits with status 2 on a bad flag)."""
    from envs import tasks as tasks_lib
    from experiments import compile_cache
    from ndfjax import policy

    p = argparse.ArgumentParser(prog="python -m experiments.pick_place",
                                description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(tasks_lib.PAPER_TASKS),
                   choices=tasks_lib.names())
    p.add_argument("--preset", default=policy.AUTO, choices=(policy.AUTO, *policy.PRESETS))
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (>= 0)")
    p.add_argument("--pose", default="upright", choices=("upright", "arbitrary"))
    p.add_argument("--out-dir", default="results")
    p.add_argument("--weights", default="",
                   help="weights folder, or a shipped name: shipped (default) or rich")
    p.add_argument("--demos-root", default="")
    p.add_argument("--no-select", action="store_true")
    p.add_argument("--place-retry", default="on", choices=("on", "off"),
                   help="retry a blocked place line from the task's retry approaches "
                        "(default on; off: release where it stopped; docs/POLICY.md)")
    p.add_argument("--grasp-tilt", default="on", choices=("on", "off"),
                   help="when no grasp start passes the selection, try their copies tilted "
                        "about the closing line (default on; docs/POLICY.md)")
    compile_cache.add_argument(p)
    a = p.parse_args(argv)
    try:
        return PickPlaceConfig(tasks=tuple(a.tasks), preset=a.preset, seed=a.seed, pose=a.pose,
                               out_dir=a.out_dir, weights=a.weights, demos_root=a.demos_root,
                               select=not a.no_select, compile_cache=a.compile_cache,
                               place_retry=a.place_retry == "on",
                               grasp_tilt=a.grasp_tilt == "on")
    except ValueError as err:
        p.error(str(err))


if __name__ == "__main__":
    main(parse_args())
