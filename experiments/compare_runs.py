"""Two evaluation runs of the same trials compared trial by trial: an A/B test of two settings.

    python -m experiments.compare_runs A.json[.gz] B.json[.gz] [A2 B2 ...]
        [--metrics overall_teleport overall_physical ...]

Runs of one seed and trial count hold the same objects and poses (`experiments.evaluate` draws
them from the seed), so a setting can be compared with another on the same trials rather than
by two rates with overlapping intervals: for each metric, the trials both succeed, only A, only
B, neither, and the exact McNemar p-value of the discordant split (`envs.eval_stats.paired`).
Give several pairs (A B A2 B2 ...: one per cell) to get one row per pair and their sum. Use it
on the development seed for tuning (docs/EVALUATION.md).
"""

from __future__ import annotations

import argparse
import sys

from envs import eval_results, eval_stats


def compare(pairs: list[tuple[str, str]], metrics) -> str:
    """A Markdown table: one row per (pair, metric), then each metric's sum over the pairs."""
    lines = ["| A | B | metric | n | A | B | both | A only | B only | neither | McNemar p |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    totals = {m: dict(n=0, a=0, b=0, both=0, a_only=0, b_only=0, neither=0) for m in metrics}

    def row(name_a, name_b, m, c):
        return (f"| {name_a} | {name_b} | {m} | {c['n']} | {c['a']} | {c['b']} | {c['both']} | "
                f"{c['a_only']} | {c['b_only']} | {c['neither']} | {c['p_mcnemar']:.3g} |")

    for path_a, path_b in pairs:
        ra, rb = eval_results.read_results(path_a), eval_results.read_results(path_b)
        name_a = eval_results.row_label(ra["config"])
        name_b = eval_results.row_label(rb["config"])
        for m in metrics:
            c = eval_stats.paired(ra["records"], rb["records"], m)
            lines.append(row(name_a, name_b, m, c))
            for k in totals[m]:
                totals[m][k] += c[k]
    if len(pairs) > 1:
        for m in metrics:
            t = totals[m]
            t["p_mcnemar"] = eval_stats.mcnemar_exact_p(t["a_only"], t["b_only"])
            lines.append(row("all", "all", m, t))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_runs",
                                description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="result files, in pairs: A B [A2 B2 ...]")
    p.add_argument("--metrics", nargs="+", default=["overall_teleport", "overall_physical"],
                   choices=eval_stats.METRICS)
    a = p.parse_args(argv)
    if len(a.runs) % 2:
        p.error(f"give the result files in pairs (A B [A2 B2 ...]); got {len(a.runs)} files")
    pairs = list(zip(a.runs[0::2], a.runs[1::2], strict=True))
    try:
        print(compare(pairs, a.metrics))
    except (ValueError, OSError) as err:
        print(f"compare_runs: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
