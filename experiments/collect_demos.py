"""Collect scripted demonstrations of one task on training instances.

  python -m experiments.collect_demos --task mug --n 10 [--out demos/mug] [--seed 0] [--workers W]
      [--max-attempts 100] [--png results/demo_mug.png]

Runs envs.demonstrator.run_episode on the training seeds shapes.split_seeds("train", ...,
start=--seed) in order; a failed episode is skipped and the next seed tried, until N episodes
succeeded (grasp check and physical place check). The kept demos are the first N successes in
seed order, so the result does not depend on the number of worker processes (every episode's
randomness comes from its own seed). Writes <out>/demo_00.npz ... (existing demo_*.npz files in
<out> are replaced), <out>/stats.json (attempts, grasp / teleport place / physical place
successes, per-episode reasons and wall times), and an RGB image of the first kept demo's final
state (--png, default results/demo_<task>.png).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Attributes:
      task: one of envs.tasks.TASKS.
      n: demonstrations to keep.
      out_dir: output folder; default demos/<task>.
      seed: offset into the training seeds (the first episode uses split_seeds("train")[seed]).
      workers: worker processes (1 = run in this process).
      max_attempts: give up after this many episodes.
      png: path of the final-state image of the first kept demo; default results/demo_<task>.png;
        "" for none.
    """

    task: str = "mug"
    n: int = 10
    out_dir: str | None = None
    seed: int = 0
    workers: int = 1
    max_attempts: int = 100
    png: str | None = None

    def __post_init__(self):
        if self.n < 1 or self.max_attempts < self.n or self.workers < 1:
            raise ValueError(f"need n >= 1, max_attempts >= n and workers >= 1, got n={self.n}, "
                             f"max_attempts={self.max_attempts}, workers={self.workers}")


def _episode(task: str, seed: int):
    """Worker body (module level so that spawned processes can import it)."""
    from envs import demonstrator

    res = demonstrator.run_episode(seed, demonstrator.DemoConfig(task=task, render_final_rgb=True))
    return res


def _summary(res) -> dict:
    return {"seed": res.seed, "success": res.success, "reason": res.reason,
            "grasp_success": res.grasp_success,
            "place_success_teleport": res.place_success_teleport,
            "place_success_physical": res.place_success_physical,
            "wall_s": round(res.wall_s, 3), "plan": res.timing.get("plan", ""),
            "sim_s": round(float(res.timing.get("sim_s", 0.0)), 3)}


def _run_in_order(cfg: CollectConfig, seeds: list[int], on_result):
    """Runs episodes over `seeds` and calls on_result(res) in seed order until it returns True."""
    if cfg.workers == 1:
        for s in seeds:
            if on_result(_episode(cfg.task, s)):
                return
        return
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # no fork after JAX/MuJoCo/GL initialisation
    with ProcessPoolExecutor(cfg.workers, mp_context=ctx) as pool:
        pending, done, next_i, emit_i = {}, {}, 0, 0
        while emit_i < len(seeds):
            while next_i < len(seeds) and len(pending) < cfg.workers:
                pending[pool.submit(_episode, cfg.task, seeds[next_i])] = next_i
                next_i += 1
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                done[pending.pop(fut)] = fut.result()
            while emit_i in done:
                if on_result(done.pop(emit_i)):
                    for fut in pending:
                        fut.cancel()
                    return
                emit_i += 1


def main(cfg: CollectConfig) -> dict:
    """Collect the demos; returns the stats dict also written to <out>/stats.json."""
    import matplotlib.pyplot as plt
    from tqdm import tqdm

    from envs import demonstrator, tasks
    from ndfjax import shapes

    tasks.task_spec(cfg.task)
    out = pathlib.Path(cfg.out_dir or f"demos/{cfg.task}")
    png = pathlib.Path(f"results/demo_{cfg.task}.png" if cfg.png is None else cfg.png) \
        if cfg.png != "" else None
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("demo_*.npz"):
        old.unlink()
    seeds = shapes.split_seeds("train", cfg.max_attempts, start=cfg.seed)
    episodes, kept = [], []
    bar = tqdm(total=cfg.n, desc=f"{cfg.task} demos", unit="demo", file=sys.stdout)
    t0 = time.perf_counter()

    def on_result(res) -> bool:
        episodes.append(_summary(res))
        bar.set_postfix(attempts=len(episodes), last=res.reason or "ok")
        if res.success:
            path = demonstrator.save_demo(out / f"demo_{len(kept):02d}.npz", res.demo)
            kept.append(path)
            bar.update(1)
            if png is not None and len(kept) == 1 and res.final_rgb is not None:
                png.parent.mkdir(parents=True, exist_ok=True)
                plt.imsave(png, res.final_rgb)
        return len(kept) >= cfg.n

    _run_in_order(cfg, seeds, on_result)
    bar.close()
    n_att = len(episodes)
    stats = {
        "task": cfg.task, "requested": cfg.n, "kept": len(kept), "attempts": n_att,
        "grasp_successes": sum(e["grasp_success"] for e in episodes),
        "place_successes_teleport": sum(e["place_success_teleport"] for e in episodes),
        "place_successes_physical": sum(e["place_success_physical"] for e in episodes),
        "successes": sum(e["success"] for e in episodes),
        "success_rate": sum(e["success"] for e in episodes) / max(n_att, 1),
        "mean_episode_wall_s": sum(e["wall_s"] for e in episodes) / max(n_att, 1),
        "total_wall_s": time.perf_counter() - t0, "workers": cfg.workers,
        "failure_reasons": sorted({e["reason"] for e in episodes if not e["success"]}),
        "episodes": episodes, "files": [p.name for p in kept],
    }
    (out / "stats.json").write_text(json.dumps(stats, indent=2))
    print(f"{cfg.task}: kept {len(kept)}/{cfg.n} after {n_att} attempts; success rate "
          f"{stats['success_rate']:.2f} (grasp {stats['grasp_successes']}/{n_att}, place "
          f"teleport {stats['place_successes_teleport']}/{n_att}, physical "
          f"{stats['place_successes_physical']}/{n_att}); mean episode "
          f"{stats['mean_episode_wall_s']:.1f} s -> {out}")
    if len(kept) < cfg.n:
        print(f"warning: only {len(kept)} of {cfg.n} demos succeeded within {cfg.max_attempts} "
              "attempts; raise --max-attempts")
    return stats


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default=CollectConfig.task)
    parser.add_argument("--n", type=int, default=CollectConfig.n)
    parser.add_argument("--out", default=None)
    parser.add_argument("--seed", type=int, default=CollectConfig.seed)
    parser.add_argument("--workers", type=int, default=CollectConfig.workers)
    parser.add_argument("--max-attempts", type=int, default=CollectConfig.max_attempts)
    parser.add_argument("--png", default=None)
    args = parser.parse_args()
    # Headless GL for the depth cameras; must be set before mujoco is first imported.
    os.environ.setdefault("MUJOCO_GL", "egl")
    main(CollectConfig(task=args.task, n=args.n, out_dir=args.out, seed=args.seed,
                       workers=args.workers, max_attempts=args.max_attempts, png=args.png))
