"""Collect scripted demonstrations of one task on training instances.

  python -m experiments.collect_demos --task mug --n 10 [--out demos/mug] [--seed 0] [--workers W]
      [--max-attempts 100] [--png results/demo_mug.png]

Runs envs.demonstrator.run_episode on the training seeds shapes.split_seeds("train", ...,
start=--seed) in order; a failed episode is skipped and the next seed tried, until N episodes
succeeded (grasp check and physical place check). The kept demos are the first N successes in
seed order, so the result does not depend on the number of worker processes (every episode's
randomness comes from its own seed). Writes <out>/demo_00.npz ..., <out>/stats.json (attempts,
grasp / teleport place / physical place successes, per-episode reasons and wall times, and the
files written), and an RGB image of the first kept demo's final state (--png, default
results/demo_<task>.png).

Nothing is lost on a failed or interrupted run: the demos are written into a temporary folder
next to <out> (.<name>.partial-*) and swapped in only when all N are collected; an interrupted
run (Ctrl-C, an error) removes it, a run that ends with fewer than N successes keeps it (its
path is printed) and leaves <out> untouched. A folder that already holds demos (the shipped
demos/<task>/ by default) is replaced only with --force; one holding other files than
demo_*.npz and stats.json is never replaced.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import sys
import tempfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from envs.timing import Stopwatch


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Attributes:
      task: a registered task name (envs.tasks.TASKS).
      n: demonstrations to keep.
      out_dir: output folder; default demos/<task>.
      seed: offset into the training seeds (the first episode uses split_seeds("train")[seed]).
      workers: worker processes (1 = run in this process).
      max_attempts: give up after this many episodes.
      png: path of the final-state image of the first kept demo; default results/demo_<task>.png;
        "" for none.
      force: replace an output folder that already holds demos.
    """

    task: str = "mug"
    n: int = 10
    out_dir: str | None = None
    seed: int = 0
    workers: int = 1
    max_attempts: int = 100
    png: str | None = None
    force: bool = False

    def __post_init__(self):
        if self.n < 1 or self.max_attempts < self.n or self.workers < 1 or self.seed < 0:
            raise ValueError(f"need n >= 1, max_attempts >= n, workers >= 1 and seed >= 0, got "
                             f"n={self.n}, max_attempts={self.max_attempts}, "
                             f"workers={self.workers}, seed={self.seed}")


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


_OWN_FILES = ("stats.json",)  # besides demo_*.npz, what a collection writes into <out>


def check_output_folder(out: pathlib.Path, force: bool) -> None:
    """Refuses an output folder that holds demos (unless force) or files of anything else.

    Raises:
      FileExistsError: naming the folder, what is in it, and what to do.
    """
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder; choose another --out")
    entries = sorted(p.name for p in out.iterdir())
    foreign = [e for e in entries if not (e.startswith("demo_") and e.endswith(".npz"))
               and e not in _OWN_FILES]
    if foreign:
        raise FileExistsError(f"--out {out} holds other files than demos ({foreign[:5]}); it "
                              "is never replaced: choose an empty or new --out")
    demos = [e for e in entries if e.startswith("demo_")]
    if demos and not force:
        raise FileExistsError(f"--out {out} already holds {len(demos)} demos (shipped demos live "
                              "in demos/<task>/); pass --force to replace them once the new "
                              "collection is complete, or choose another --out")


def _swap_in(tmp: pathlib.Path, out: pathlib.Path) -> None:
    """Moves the complete collection `tmp` to `out` (renames; the old folder goes last)."""
    if out.exists():
        old = pathlib.Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
        os.replace(out, old / out.name)
        os.replace(tmp, out)
        shutil.rmtree(old)
    else:
        os.replace(tmp, out)


def main(cfg: CollectConfig) -> dict:
    """Collect the demos; returns the stats dict also written to <out>/stats.json.

    Raises:
      FileExistsError: the output folder holds demos (without cfg.force) or other files.
    """
    from envs import tasks

    tasks.get(cfg.task)
    out = pathlib.Path(cfg.out_dir or f"demos/{cfg.task}")
    png = pathlib.Path(f"results/demo_{cfg.task}.png" if cfg.png is None else cfg.png) \
        if cfg.png != "" else None
    check_output_folder(out, cfg.force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    try:
        stats = _collect(cfg, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if stats["kept"] < cfg.n:
        print(f"warning: only {stats['kept']} of {cfg.n} demos succeeded within "
              f"{cfg.max_attempts} attempts; raise --max-attempts. {out} is unchanged; the "
              f"partial collection is in {tmp}")
        return stats
    check_output_folder(out, cfg.force)  # nothing appeared there meanwhile
    _swap_in(tmp, out)
    if png is not None and (out / _PNG_NAME).is_file():
        png.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(out / _PNG_NAME, png)
    print(f"{cfg.task}: kept {stats['kept']}/{cfg.n} after {stats['attempts']} attempts; success "
          f"rate {stats['success_rate']:.2f} (grasp {stats['grasp_successes']}/"
          f"{stats['attempts']}, place teleport {stats['place_successes_teleport']}/"
          f"{stats['attempts']}, physical {stats['place_successes_physical']}/"
          f"{stats['attempts']}); mean episode {stats['mean_episode_wall_s']:.1f} s -> {out}")
    return stats


_PNG_NAME = "final_state.png"  # in the temporary folder until the swap, then moved to --png


def _collect(cfg: CollectConfig, folder: pathlib.Path) -> dict:
    """Runs the episodes, writing the demos, stats.json and the image into `folder`."""
    import matplotlib.pyplot as plt
    from tqdm import tqdm

    from envs import demonstrator
    from ndfjax import shapes

    seeds = shapes.split_seeds("train", cfg.max_attempts, start=cfg.seed)
    episodes, kept = [], []
    bar = tqdm(total=cfg.n, desc=f"{cfg.task} demos", unit="demo", file=sys.stdout)
    watch = Stopwatch()

    def on_result(res) -> bool:
        episodes.append(_summary(res))
        bar.set_postfix(attempts=len(episodes), last=res.reason or "ok")
        if res.success:
            path = demonstrator.save_demo(folder / f"demo_{len(kept):02d}.npz", res.demo)
            kept.append(path)
            bar.update(1)
            if cfg.png != "" and len(kept) == 1 and res.final_rgb is not None:
                plt.imsave(folder / _PNG_NAME, res.final_rgb)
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
        "total_wall_s": watch.elapsed(), "workers": cfg.workers,
        "failure_reasons": sorted({e["reason"] for e in episodes if not e["success"]}),
        "episodes": episodes, "files": [p.name for p in kept],
    }
    tmp_stats = folder / "stats.json.tmp"
    tmp_stats.write_text(json.dumps(stats, indent=2))
    os.replace(tmp_stats, folder / "stats.json")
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
    parser.add_argument("--force", action="store_true",
                        help="replace an --out folder that already holds demos (once complete)")
    args = parser.parse_args()
    # Headless GL for the depth cameras; must be set before mujoco is first imported.
    os.environ.setdefault("MUJOCO_GL", "egl")
    from envs import tasks as tasks_lib

    if args.task not in tasks_lib.TASKS:
        parser.error(f"unknown --task {args.task!r}; choose one of {list(tasks_lib.names())}")
    try:
        cfg = CollectConfig(task=args.task, n=args.n, out_dir=args.out, seed=args.seed,
                            workers=args.workers, max_attempts=args.max_attempts, png=args.png,
                            force=args.force)
    except ValueError as err:
        parser.error(str(err))
    try:
        result = main(cfg)
    except FileExistsError as err:
        parser.error(str(err))
    sys.exit(0 if result["kept"] >= cfg.n else 1)
