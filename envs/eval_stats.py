"""Statistics of evaluation records: success rates with 95% Wilson intervals, failure counts and
per-seed / per-object breakdowns (`summarise`). Used by envs/evaluation.py (each run's summary)
and experiments.eval_report (pooled tables).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

METRICS = ("grasp", "place_teleport", "place_physical", "overall_teleport", "overall_physical",
           "place_teleport_lax", "overall_teleport_lax")


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default z).

    Args:
      k: successes.
      n: trials (0 gives (0, 1)).
      z: standard normal quantile.

    Returns:
      (low, high) in [0, 1].
    """
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # At k = 0 and k = n the limits are exactly 0 and 1 in closed form; rounding would otherwise
    # put them a few ulps inside, so that the interval missed its own rate (25/25: 0.99999...).
    lo = 0.0 if k == 0 else max(0.0, min(p, centre - half))
    hi = 1.0 if k == n else min(1.0, max(p, centre + half))
    return lo, hi


_FLAG_OF_METRIC = {
    "grasp": "grasp_success", "place_teleport": "place_success_teleport",
    "place_physical": "place_success_physical", "overall_teleport": "success_teleport",
    "overall_physical": "success_physical", "place_teleport_lax": "place_success_teleport_lax",
    "overall_teleport_lax": "success_teleport_lax",
}


def _rates(records: Sequence[dict]) -> dict:
    n = len(records)
    out: dict[str, Any] = {"n": n}
    for m in METRICS:
        field = _FLAG_OF_METRIC[m]
        if records and not all(field in r for r in records):
            # Records written before this field existed: not measured (None), not a failure.
            out[m] = {"k": None, "rate": None, "ci95": [0.0, 1.0]}
            continue
        k = int(sum(bool(r[field]) for r in records))
        out[m] = {"k": k, "rate": (k / n) if n else None, "ci95": list(wilson_interval(k, n))}
    return out


def _count(values) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        if v:
            out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items()))


def object_key(record: dict) -> str:
    """The object a record is about: the mesh file, else `test-<procedural seed>`."""
    if record.get("mesh_path"):
        return str(record["mesh_path"])
    return str(record.get("object_name", "?")).split("@")[0]


def pairing_key(record: dict) -> str:
    """What makes two runs' trials the same object: `object_key`, except that an external mesh
    is named by its file name and the size it was drawn at (`object_name`, e.g.
    "mug.obj@0.122m"), so the same file read from another folder is the same object."""
    if record.get("mesh_path"):
        return str(record.get("object_name") or os.path.basename(str(record["mesh_path"])))
    return object_key(record)


def summarise(records: Sequence[dict]) -> dict:
    """Success rates with 95% Wilson intervals, failure counts and breakdowns of records.

    Every rate is over all trials (a stage not reached counts as a failure). Records of several
    seeds are pooled (the intervals count every trial); `per_seed` gives each seed's rates, so
    the spread between seeds shows.

    Returns:
      {"n": n, metric: {"k", "rate", "ci95"}, "failures": {stage: count},
       "teleport_failures": {reason: count}, "seeds": [...],
       "per_seed": {seed: {"n", metric: {...}}}, "per_object": {object: {"n", metric: {...},
       "failures": {...}}}, "errors": n, "first_error": str}.
    """
    out = _rates(records)
    out["failures"] = _count(r["failure_stage"] for r in records)
    out["teleport_failures"] = _count(r["teleport_reason"] for r in records
                                      if r["place_success_teleport"] is False)
    seeds = sorted({int(r["seed"]) for r in records})
    out["seeds"] = seeds
    out["per_seed"] = {str(sd): _rates([r for r in records if int(r["seed"]) == sd])
                       for sd in seeds}
    groups: dict[str, list] = {}
    for r in records:
        groups.setdefault(object_key(r), []).append(r)
    out["per_object"] = {k: {**_rates(v), "failures": _count(r["failure_stage"] for r in v)}
                         for k, v in sorted(groups.items())}
    errors = [r for r in records if r["failure_stage"] == "error"]
    out["errors"] = len(errors)
    out["first_error"] = errors[0]["detail"] if errors else ""
    return out



def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value of b and c discordant pairs (a binomial test of b of
    b + c at 1/2; 1.0 when there are none)."""
    if b < 0 or c < 0:
        raise ValueError(f"need b, c >= 0, got {b}, {c}")
    n, k = b + c, min(b, c)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def paired(records_a: Sequence[dict], records_b: Sequence[dict],
           metric: str = "overall_teleport") -> dict:
    """Two runs of the same trials compared trial by trial (an A/B test of two settings).

    Trials are matched by (seed, trial); both runs must hold the same trials on the same
    objects (same seeds and trial counts: `experiments.evaluate` draws them from the seed).

    Returns:
      {"n", "a", "b" (successes of each), "both", "a_only", "b_only", "neither",
       "p_mcnemar" (exact, two-sided: how surprising the discordant split is if the two
       settings succeed equally often)}.

    Raises:
      ValueError: the runs do not hold the same trials, or the metric is unknown.
    """
    if metric not in _FLAG_OF_METRIC:
        raise ValueError(f"unknown metric {metric!r}; choose one of {METRICS}.")
    field = _FLAG_OF_METRIC[metric]

    def index(records, name):
        out = {}
        for r in records:
            out[(int(r["seed"]), int(r["trial"]))] = r
        if len(out) != len(records):
            raise ValueError(f"run {name} holds a (seed, trial) twice.")
        return out

    a, b = index(records_a, "A"), index(records_b, "B")
    if a.keys() != b.keys():
        raise ValueError(f"the runs hold different trials ({len(a.keys() - b.keys())} only in "
                         f"A, {len(b.keys() - a.keys())} only in B): compare runs of the same "
                         "seeds and trial counts.")
    counts = {"both": 0, "a_only": 0, "b_only": 0, "neither": 0}
    for key, ra in a.items():
        rb = b[key]
        if pairing_key(ra) != pairing_key(rb):
            raise ValueError(f"trial {key}: objects differ ({pairing_key(ra)} against "
                             f"{pairing_key(rb)}): not the same trials.")
        sa, sb = bool(ra[field]), bool(rb[field])
        counts["both" if sa and sb else "a_only" if sa else "b_only" if sb else "neither"] += 1
    return {"n": len(a), "a": counts["both"] + counts["a_only"],
            "b": counts["both"] + counts["b_only"], **counts,
            "p_mcnemar": mcnemar_exact_p(counts["a_only"], counts["b_only"])}
