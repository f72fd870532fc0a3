"""Bitwise behaviour check for refactors: replay recorded trials, digest, compare.

    python scripts/replay_check.py record results/replay_digests.json [--per-cell 3]
    python scripts/replay_check.py compare results/replay_digests.json

`record` picks the first `--per-cell` trials with chosen poses from every committed test-seed-1
result file of the shipped "gpu" preset (results/eval_<task>_<pose>_s1.json[.gz]: nine cells,
27 trials by default), re-executes each with `experiments.replay_trial.replay` (scene rebuilt
from the file, the recorded grasp and place poses executed and checked) and stores, per trial,
the SHA-256 of the replayed record (every outcome field, failure name, and every pose to the
last bit, the final object pose included; wall-clock timings left out) next to the outcome.
`compare` replays the same trials with the code as it is now and exits 1 naming every trial
whose digest changed. The file keeps the packages and machine it was recorded with
(`envs.provenance`); `compare` names those that differ when digests change. A refactor that
claims "behaviour unchanged" runs `record` before and `compare` after, on the same machine and
packages (the physics is deterministic for a given build and CPU).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from envs import evaluation, provenance, tasks  # noqa: E402
from experiments import replay_trial  # noqa: E402

CELLS = [(t, p) for t in tasks.PAPER_TASKS for p in evaluation.POSE_MODES]


def _digest(record: dict) -> str:
    # Wall-clock timings vary run to run; "digests" (the record's own digests of the cloud and
    # solve it was given, added in session 14) would make every older digest file mismatch.
    kept = {k: v for k, v in record.items() if k not in ("timings", "digests")}
    text = json.dumps(kept, sort_keys=True, default=lambda a: getattr(a, "tolist", lambda: a)())
    return hashlib.sha256(text.encode()).hexdigest()


def pick_trials(folder: pathlib.Path, per_cell: int) -> list[tuple[str, int]]:
    """(results file, trial index) pairs: the first `per_cell` trials of each cell that reached
    selection (they have poses to execute)."""
    picks = []
    for task, pose in CELLS:
        js = folder / f"eval_{task}_{pose}_s1.json"
        js = js if js.is_file() else evaluation.gz_path(js)
        if not js.is_file():
            raise SystemExit(f"{js} is missing: run the test-seed evaluation first")
        recs = [r for r in evaluation.read_results(js)["records"]
                if "T_world_tcp_place" in r.get("poses", {})]
        picks += [(str(js), int(r["trial"])) for r in recs[:per_cell]]
    return picks


def replay_digest(path: str, trial: int) -> dict:
    cfg, rec = replay_trial.load_trial(path, trial)
    new, _ = replay_trial.replay(cfg, rec)
    d = new.to_dict()
    return {"file": path, "trial": trial, "digest": _digest(d),
            "outcome": {k: d[k] for k in ("grasp_success", "place_success_physical",
                                          "failure_stage")}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mode", choices=("record", "compare"))
    p.add_argument("digests", help="JSON file of digests (written by record, read by compare)")
    p.add_argument("--results", default="results", help="folder of the result files")
    p.add_argument("--per-cell", type=int, default=3)
    a = p.parse_args(argv)
    out = pathlib.Path(a.digests)
    if a.mode == "record":
        todo = pick_trials(pathlib.Path(a.results), a.per_cell)
    else:
        if not out.is_file():
            raise SystemExit(f"{out} does not exist: run `record` first (before the change)")
        before = json.loads(out.read_text())
        todo = [(e["file"], e["trial"]) for e in before["trials"]]
    t0 = time.perf_counter()
    rows = [replay_digest(f, t) for f, t in todo]
    print(f"replayed {len(rows)} trials in {time.perf_counter() - t0:.0f} s")
    if a.mode == "record":
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.partial")
        tmp.write_text(json.dumps({"environment": provenance.environment(), "trials": rows},
                                  indent=1))
        tmp.replace(out)
        print(f"wrote {out}")
        return 0
    changed = [(b, r) for b, r in zip(before["trials"], rows, strict=True)
               if b["digest"] != r["digest"]]
    for b, r in changed:
        print(f"CHANGED {b['file']} trial {b['trial']}: {b['outcome']} -> {r['outcome']}")
    print(f"{len(rows) - len(changed)} of {len(rows)} replays bitwise identical")
    note = provenance.digests_note(before.get("environment"), "record the digests on this "
                                   "machine from the commit before the change")
    if changed and note:
        print(note)
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
