"""Two execution settings of the same evaluation cells, from one observation and solve each.

    python -m experiments.execution_ab --b grasp_tilt=false [--b-tag notilt] \
        --task mug --pose any --trials 100 --seeds 0 --preset cpu --out-dir results/grasp_tilt_dev

The evaluation's flags (`experiments.evaluate`) give the cells and setting A. Setting B is A with
the `--b FIELD=VALUE` changes, restricted to the EvalConfig fields that act only in phase 3
(selection, execution and checks: `EXECUTION_FIELDS`), so that both settings execute the very
same clouds and solutions: phases 1 and 2 (rendering, the batched solve), the costly part on a
CPU, run once per cell instead of twice. The records are those `experiments.evaluate` writes
for each setting on its own (the phases are the same functions, `envs.evaluation.solve_cell`
and `execute_cell`). Writes both result files per cell (B's with `--b-tag`, default made from
the changes), the pooled table of the folder, and prints the trial-by-trial comparison of
`experiments.compare_runs` (exact McNemar p). Tuning belongs on the development seed (0);
test seeds (1, 2, 3) measure a setting already chosen.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from envs import evaluation
from envs.timing import Stopwatch

# EvalConfig fields that change only phase 3 (the solve does not read them). The simulated check
# (and its approach search) ranks the solved candidates in phase 3 on a reconstruction made at
# the end of phase 2: the cell's solve makes it when either setting checks, and a setting with
# the check off ignores it.
EXECUTION_FIELDS = ("select", "max_ik_checks", "physical", "place_retry", "grasp_tilt",
                    "reobserve", "sim_check", "approach_search")


def setting_b(cfg: evaluation.EvalConfig, changes: list[str],
              tag: str = "") -> evaluation.EvalConfig:
    """`cfg` with the FIELD=VALUE `changes` (EXECUTION_FIELDS only, values parsed as the
    field's type) and the result-file tag `tag` (default: the changes, e.g. "grasp_tilt-false").

    Raises:
      ValueError: an entry without "=", a field outside EXECUTION_FIELDS, a bad value, or no
        change at all.
    """
    from envs.policy_overrides import parse_value

    if not changes:
        raise ValueError("--b needs at least one FIELD=VALUE change (e.g. grasp_tilt=false)")
    fields = {}
    for item in changes:
        name, eq, text = item.partition("=")
        if not eq or name not in EXECUTION_FIELDS:
            raise ValueError(f"--b {item!r}: expected FIELD=VALUE with FIELD one of "
                             f"{', '.join(EXECUTION_FIELDS)} (fields that act only after the "
                             "solve; other settings need two evaluate runs)")
        fields[name] = parse_value(text, getattr(cfg, name), f"--b {item!r}")
    tag = tag or "_".join(f"{k}-{str(v).lower()}" for k, v in fields.items())
    return dataclasses.replace(cfg, **fields, tag="_".join(t for t in (cfg.tag, tag) if t))


def run(cells_a: list[evaluation.EvalConfig], changes: list[str], tag: str = "",
        force: bool = False, policy=None) -> list[tuple[str, str]]:
    """Executes every cell with A and with B; returns the (A file, B file) pairs. `policy`:
    (params, net_cfg, policy_cfg), or None for `evaluation.load_policy(cells_a[0])`."""
    from experiments import eval_report

    cells_b = [setting_b(c, changes, tag) for c in cells_a]
    for c in cells_a + cells_b:
        evaluation.check_writable(c, overwrite=force)
    params, net_cfg, policy_cfg = policy or evaluation.load_policy(cells_a[0])
    pool = evaluation.worker_pool(max(c.workers for c in cells_a))
    pairs, cached = [], {}
    try:
        for a, b in zip(cells_a, cells_b, strict=True):
            key = (a.task, a.demos, a.method, a.don_weights)
            if key not in cached:
                cached[key] = evaluation.method_targets(a, params, net_cfg, policy_cfg)
            targets, T_fix = cached[key]
            wcfgs = [evaluation.worker_config(c, policy_cfg, targets) for c in (a, b)]
            watch = Stopwatch()
            # The solve of the setting that runs the simulated check, if one does (its
            # reconstruction is then made); phases 1 and 2 are otherwise the same for both.
            k = 1 if b.sim_check and not a.sim_check else 0
            trials, obs, sols = evaluation.solve_cell((a, b)[k], wcfgs[k], params, net_cfg,
                                                      policy_cfg, targets, T_fix, pool)
            shared_s = watch.elapsed()
            files = []
            for cfg, wcfg in zip((a, b), wcfgs, strict=True):
                watch = Stopwatch()
                records = evaluation.execute_cell(cfg, wcfg, trials, obs, sols, targets, pool)
                times = {"observe_and_solve_shared": shared_s, "execute": watch.elapsed()}
                files.append(str(evaluation.write_results(cfg, records,
                                                          evaluation.summarise(records), times)))
            pairs.append(tuple(files))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    for out_dir in sorted({c.out_dir for c in cells_a}):
        eval_report.write_report(out_dir)
    return pairs


def main(argv=None) -> int:
    from experiments import compare_runs, evaluate

    p = argparse.ArgumentParser(prog="python -m experiments.execution_ab", add_help=False,
                                description=__doc__.splitlines()[0])
    p.add_argument("--b", nargs="+", default=[], metavar="FIELD=VALUE",
                   help=f"setting B's changes; FIELD one of {', '.join(EXECUTION_FIELDS)}")
    p.add_argument("--b-tag", default="", help="tag of B's result files (default: the changes)")
    p.add_argument("-h", "--help", action="store_true")
    own, rest = p.parse_known_args(argv)
    if own.help:
        p.print_help()
        print("\nThe cells and setting A: the flags of python -m experiments.evaluate.")
        return 0
    cells = evaluate.parse_args(rest, use_compile_cache=True)
    force = "--force" in rest
    try:
        setting_b(cells[0], own.b, own.b_tag)
    except ValueError as err:
        p.error(str(err))
    pairs = run(cells, own.b, own.b_tag, force)
    for a, b in pairs:
        print(f"A {a}\nB {b}")
    print(compare_runs.compare(pairs, ["grasp", "overall_teleport", "overall_physical"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
