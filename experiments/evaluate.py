"""Evaluate the NDF policy on unseen test instances: success rates with 95% Wilson intervals.

    python -m experiments.evaluate --task mug --pose upright --trials 100 --seeds 1 2 3 \
        [--workers W] [--preset gpu|cpu-bf16|cpu|cpu-fast|reference|auto] \
        [--no-select] [--grasp-refine] \
        [--log-mcap DIR] [--mesh PATH|DIR|GLOB ...] [--up-axis z] [--demos DIR] \
        [--weights DIR] [--teleport-only] [--tag NAME] [--method ndf|don --don-weights DIR] \
        [--layers all|first|last] [--query-scale S] [--n-demos N] [--random-weights] \
        [--policy-set grasp_opt.n_starts=16 ...] \
        [--reobserve on|off] [--place-retry on|off] [--grasp-tilt on|off] \
        [--energy reference|fused|fused-bf16]
    python -m experiments.evaluate --task all --pose all --trials 100 --seeds 1 2 3 --workers 15

Seeds: 0 is the development seed (replays, tuning, ablations); the test seeds 1, 2, 3 (the
default) are for reported numbers only (docs/EVALUATION.md). Phases: (1) workers build scenes
and render clouds, (2) the main process solves all trials in batched jitted calls, (3) workers
select, execute and check. Each (cell, seed) writes results/eval_<task>_<pose>[_<tag>]_s<seed>.json;
then the report (`experiments.eval_report`) pools the seeds of every run in the folder into
RESULTS_TABLE.md, eval_summary.png and eval_failures.png. `all` runs every task and/or pose in
one process (one compilation, one worker pool). Exits with status 1 when any trial ended in an
error (printing the first). Headless machines: set MUJOCO_GL=egl (else ray casting).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from envs import evaluation
from envs import tasks as tasks_lib
from envs.timing import Stopwatch


def main(cfg: evaluation.EvalConfig) -> dict:
    """One cell; returns its summary."""
    return run_cells([cfg])[0]


def run_cells(cfgs: list[evaluation.EvalConfig], policy=None, report: bool = True,
              force: bool = False) -> list[dict]:
    """Evaluates several cells (same weights and preset) in one process and one worker pool.

    Args:
      cfgs: the cells (one per task, pose and seed).
      policy: (params, net_cfg, policy_cfg), or None for `evaluation.load_policy(cfgs[0])`.
      report: rebuild the pooled table and figures of each output folder afterwards.
      force: replace result files of the same runs (checked before anything runs: without it an
        existing file stops the whole call, so no result is lost and no time spent).
    """
    for cfg in cfgs:
        evaluation.check_writable(cfg, overwrite=force)
    t_all = Stopwatch()
    params, net_cfg, policy_cfg = policy or evaluation.load_policy(cfgs[0])
    pool = evaluation.worker_pool(max(c.workers for c in cfgs))
    targets: dict = {}
    summaries = []
    try:
        for cfg in cfgs:
            watch = Stopwatch()
            key = (cfg.task, cfg.demos, cfg.method, cfg.don_weights)
            if key not in targets:
                targets[key] = evaluation.method_targets(cfg, params, net_cfg, policy_cfg)
            records, summary, times = evaluation.evaluate(cfg, params, net_cfg, policy_cfg,
                                                          *targets[key], pool=pool)
            times["total"] = watch.elapsed()
            js = evaluation.write_results(cfg, records, summary, times)
            brief = {k: v for k, v in summary.items() if k not in ("per_object", "per_seed")}
            print(f"== {cfg.task} {cfg.pose} seed {cfg.seed}")
            print(json.dumps(brief, indent=1))
            print("  ".join(f"{phase} {s:.1f} s" for phase, s in times.items()))
            print(f"wrote {js}")
            summaries.append(summary)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    if report:
        from experiments import eval_report

        for out_dir in sorted({c.out_dir for c in cfgs}):
            for path in eval_report.write_report(out_dir):
                print(f"wrote {path}")
    if len(cfgs) > 1:
        print(f"all {len(cfgs)} cells: {t_all.elapsed():.1f} s wall")
    for cfg, s in zip(cfgs, summaries, strict=True):
        print(f"{cfg.task:6s} {cfg.pose:9s} seed {cfg.seed}: grasp {s['grasp']['rate']:.2f}  "
              f"overall teleport {s['overall_teleport']['rate']:.2f} (lax "
              f"{s['overall_teleport_lax']['rate']:.2f})  physical "
              f"{s['overall_physical']['rate']:.2f}  failures {s['failures']}")
    return summaries


def expand(cfg: evaluation.EvalConfig, task: str, pose: str,
           seeds=None) -> list[evaluation.EvalConfig]:
    """The cells of `--task` x `--pose` x `--seeds` ("all" = the reference's three tasks,
    envs.tasks.PAPER_TASKS, and every pose; another registered task is named on its own)."""
    tasks = tasks_lib.selected(task)
    poses = evaluation.POSE_MODES if pose == "all" else (pose,)
    seeds = (cfg.seed,) if seeds is None else tuple(seeds)
    return [dataclasses.replace(cfg, task=t, pose=p, seed=s)
            for s in seeds for t in tasks for p in poses]


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v
    parse.__name__ = f"integer >= {lo}"
    return parse


def _add_cell_args(p: argparse.ArgumentParser) -> None:
    """Which cells, trials and objects; where the results go."""
    p.add_argument("--task", default="mug", choices=(*tasks_lib.TASKS, tasks_lib.ALL),
                   help="a registered task, or all = the reference's three (mug bowl bottle)")
    p.add_argument("--pose", default="upright", choices=(*evaluation.POSE_MODES, "all"))
    p.add_argument("--trials", type=_int_at_least(1), default=100, help="per cell and seed")
    p.add_argument("--seeds", type=_int_at_least(0), nargs="+",
                   default=list(evaluation.TEST_SEEDS),
                   help="evaluation seeds (default: the test seeds 1 2 3; 0 = development)")
    p.add_argument("--seed", type=_int_at_least(0), default=None,
                   help="one seed (same as --seeds N)")
    p.add_argument("--workers", type=_int_at_least(1), default=1)
    p.add_argument("--mesh", nargs="*", default=[],
                   help="external test meshes: files (OBJ/STL/PLY/OFF/GLB), folders, globs")
    p.add_argument("--up-axis", default="z", choices=("x", "y", "z", "-x", "-y", "-z"),
                   help="which axis of the mesh files points up")
    p.add_argument("--out-dir", default="results")
    p.add_argument("--tag", default="", help="suffix of the result files")
    p.add_argument("--force", action="store_true",
                   help="replace existing result files of the same runs")
    p.add_argument("--log-mcap", default="", help="folder for one MCAP log per trial")
    p.add_argument("--render-backend", default="gl", choices=("gl", "raycast"))


def _add_policy_args(p: argparse.ArgumentParser) -> None:
    """What proposes the poses: network, demos, preset and its overrides, method."""
    from ndfjax import policy

    p.add_argument("--preset", default="gpu", choices=(*policy.PRESETS, policy.AUTO),
                   help="default gpu (the tables'); auto: this machine's (policy.auto_preset)")
    p.add_argument("--grasp-refine", action="store_true", help="grasp post-process on")
    p.add_argument("--demos", default="", help="demo folder (default demos/<task>)")
    p.add_argument("--weights", default="",
                   help="weights folder, or a shipped network's name: shipped (the default, "
                        "v1 family) or rich (the rich family; ndfjax.pretrained.NAMED)")
    p.add_argument("--solve-chunk", type=_int_at_least(1), default=None,
                   help="trials per jitted call")
    p.add_argument("--place-frame", default=None, choices=("object", "query"),
                   help="origin of the place query frame (default: the policy's, object)")
    p.add_argument("--method", default="ndf", choices=evaluation.METHODS,
                   help="who supplies the candidates: NDF, or the Dense Object Nets baseline")
    p.add_argument("--don-weights", default="",
                   help="DON networks: a train_don run, or a folder of one run per category "
                        "(default: the shipped ndfjax/weights/don/)")
    p.add_argument("--energy", default=None, choices=("reference", "fused", "fused-bf16"),
                   help="how the solve computes pose energies (default: the preset's, the "
                        "reference; give other runs their own --tag; BENCHMARKS.md)")
    ab = p.add_argument_group("ablations (the paper's; give each run its own --tag)")
    ab.add_argument("--layers", default=None, choices=("all", "first", "last"),
                    help="descriptor layers (default: the preset's, all)")
    ab.add_argument("--query-scale", type=float, default=None,
                    help="scale of the query-point boxes (default 1)")
    ab.add_argument("--n-demos", type=_int_at_least(1), default=None,
                    help="use the first N demos (default: all)")
    ab.add_argument("--random-weights", action="store_true",
                    help="an untrained network of the same size (key 0)")
    p.add_argument("--policy-set", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="PolicyConfig overrides, e.g. grasp_opt.n_starts=16 n_query_points=100 "
                        "(tuning a preset on the development seed; give the run a --tag)")


# The execution's on/off switches: (flag, default, help).
_SWITCHES = (
    ("--sim-check", "off", "order place starts by a simulated place check on the reconstructed "
                           "shape (envs/sim_check.py; default off)"),
    ("--approach-search", "off", "with --sim-check on: also simulate each place start with the "
                                 "task's approach variants and execute the confirmed one "
                                 "(envs/approach_search.py; default off)"),
    ("--reobserve", "off", "after the lift, re-observe the object in the hand and correct the "
                           "place (envs/reobserve.py; default off)"),
    ("--place-retry", "on", "when the place line is blocked, back out and come in again from "
                            "the task's retry approaches (the mug's; envs.motions.place; default "
                            "on; off: release where it stopped, as the runs before session 12)"),
    ("--grasp-tilt", "on", "when no grasp start passes the selection, try their copies tilted "
                           "about the closing line (envs.selection.GRASP_TILTS_DEG; default on; "
                           "off: the fallback, as the runs before session 13)"),
)


def _add_execution_args(p: argparse.ArgumentParser) -> None:
    """How the chosen poses are selected, checked and executed."""
    p.add_argument("--no-select", action="store_true", help="lowest energy, no selection")
    p.add_argument("--teleport-only", action="store_true", help="skip the physical execution")
    p.add_argument("--max-ik-checks", type=_int_at_least(1), default=24,
                   help="per episode, in the selection")
    for flag, default, text in _SWITCHES:
        p.add_argument(flag, default=default, choices=("on", "off"), help=text)


def _checked_meshes(p: argparse.ArgumentParser, a: argparse.Namespace) -> tuple[str, ...]:
    """Refuses inconsistent flags (p.error: status 2); returns the expanded --mesh files."""
    if a.query_scale is not None and not a.query_scale > 0:
        p.error(f"--query-scale must be > 0, got {a.query_scale}")
    if a.method == "don" and not a.don_weights:
        from envs import don_policy

        if not don_policy.SHIPPED_DIR.is_dir():
            p.error(f"--method don needs --don-weights DIR (python -m experiments.train_don): "
                    f"no shipped DON weights in {don_policy.SHIPPED_DIR}")
    if a.approach_search == "on" and a.sim_check != "on":
        p.error("--approach-search on chooses among the places the simulated check confirms: "
                "add --sim-check on")
    if a.mesh and len(tasks_lib.selected(a.task)) > 1:
        p.error("--mesh needs one --task (the category of the meshes)")
    try:
        return evaluation.expand_meshes(a.mesh)
    except ValueError as err:
        p.error(f"--mesh: {err}")


def _resolved_preset(name: str, solve_chunk: int | None) -> str:
    """The preset a run uses, saying what `auto` chose, or that `gpu` on a CPU is slow."""
    from ndfjax import policy

    preset, why = policy.resolve_preset(name)
    if name == policy.AUTO:
        print(f"preset {preset!r} ({why})")
    elif preset == "gpu" and solve_chunk is None and (here := policy.auto_preset()[0]) != "gpu":
        print(f"note: preset 'gpu' (the default, the tables') on a CPU: slow, and its batched "
              f"solve may need tens of GB; --preset auto picks {here!r} here, "
              "--solve-chunk N bounds the memory", file=sys.stderr)
    return preset


def _config(a: argparse.Namespace, meshes, seed: int, preset: str) -> evaluation.EvalConfig:
    """The EvalConfig of the flags (task and pose: placeholders that `expand` replaces)."""
    return evaluation.EvalConfig(
        task=tasks_lib.PAPER_TASKS[0], pose=evaluation.POSE_MODES[0], trials=a.trials,
        seed=seed, workers=a.workers,
        preset=preset, select=not a.no_select, grasp_refine=True if a.grasp_refine else None,
        physical=not a.teleport_only, meshes=meshes, demos=a.demos, weights=a.weights,
        log_mcap=a.log_mcap, out_dir=a.out_dir, tag=a.tag, render_backend=a.render_backend,
        solve_chunk=a.solve_chunk, max_ik_checks=a.max_ik_checks, place_frame=a.place_frame,
        up_axis=a.up_axis, method=a.method, don_weights=a.don_weights, layers=a.layers,
        query_scale=a.query_scale, n_demos=a.n_demos, random_weights=a.random_weights,
        policy_set=tuple(a.policy_set), reobserve=a.reobserve == "on", energy=a.energy,
        sim_check=a.sim_check == "on", approach_search=a.approach_search == "on",
        place_retry=a.place_retry == "on", grasp_tilt=a.grasp_tilt == "on")


def parse_args(argv=None, *, use_compile_cache: bool = False) -> list[evaluation.EvalConfig]:
    """The cells of a command line (argparse exits with status 2 on a bad flag). With
    `use_compile_cache` (the program's own call) `--compile-cache` is applied to JAX."""
    from experiments import compile_cache

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for add in (_add_cell_args, _add_policy_args, _add_execution_args, compile_cache.add_argument):
        add(p)
    a = p.parse_args(argv)
    meshes = _checked_meshes(p, a)
    seeds = [a.seed] if a.seed is not None else a.seeds
    preset = _resolved_preset(a.preset, a.solve_chunk)
    cfgs = expand(_config(a, meshes, seeds[0], preset), a.task, a.pose, seeds)
    for c in cfgs:
        try:
            evaluation.check_writable(c, overwrite=a.force)
        except ValueError as err:
            p.error(str(err))
    if use_compile_cache:
        try:
            compile_cache.enable(a.compile_cache)
        except ValueError as err:
            p.error(str(err))
    return cfgs


def exit_status(summaries: list[dict]) -> int:
    """1 when any trial ended in an error (the first error printed to stderr), else 0."""
    errors = [(s["errors"], s["first_error"]) for s in summaries if s["errors"]]
    if not errors:
        return 0
    n = sum(e for e, _ in errors)
    total = sum(s["n"] for s in summaries)
    print(f"evaluate: {n} of {total} trials ended in an error; the first: {errors[0][1]}",
          file=sys.stderr)
    return 1


if __name__ == "__main__":
    # parse_args refused existing result files unless --force: what is left may be replaced.
    sys.exit(exit_status(run_cells(parse_args(use_compile_cache=True), force=True)))
