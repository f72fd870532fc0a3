"""Evaluation result files: names, the overwrite rule, atomic writing and reading (plain or
gzip-compressed JSON). `experiments.eval_report` pools the files into tables and figures.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import TYPE_CHECKING

import numpy as np

from envs import provenance

if TYPE_CHECKING:
    from envs.evaluation import EvalConfig


def row_label(cfg: dict) -> str:
    """The table label of a run (its config as a dict): the method (when not NDF), task, pose,
    preset, selection, options and tag, without the seed (runs that differ only in their seed
    are pooled)."""
    method = cfg.get("method", "ndf")
    parts = ([] if method == "ndf" else [method]) + [
        cfg["task"], cfg["pose"], cfg["preset"], "select" if cfg["select"] else "noselect"]
    if cfg.get("grasp_refine"):
        parts.append("refine")
    if cfg.get("place_frame"):
        parts.append(f"{cfg['place_frame']}-frame")
    if cfg.get("meshes"):
        parts.append("meshes")
    if cfg.get("layers"):
        parts.append(f"layers-{cfg['layers']}")
    if cfg.get("query_scale") is not None:
        parts.append(f"qscale-{cfg['query_scale']:g}")
    if cfg.get("n_demos"):
        parts.append(f"demos-{cfg['n_demos']}")
    if cfg.get("random_weights"):
        parts.append("random-weights")
    parts.extend(f"set-{item}" for item in cfg.get("policy_set") or ())
    if cfg.get("reobserve"):
        parts.append("reobserve")
    if cfg.get("energy"):
        parts.append(f"energy-{cfg['energy']}")
    if cfg.get("sim_check"):
        parts.append("simcheck")
    if cfg.get("approach_search"):
        parts.append("approach")
    if cfg.get("place_retry") and _retries_apply(cfg["task"]):
        parts.append("retry")
    if cfg.get("grasp_tilt") and cfg.get("select", True):
        parts.append("tilt")
    tag = cfg.get("tag", "")
    if tag and tag not in parts and f"{tag}-frame" not in parts:
        parts.append(tag)
    return " ".join(parts)


def _retries_apply(task: str) -> bool:
    """Whether `place_retry` can change a run of this task: it has retry approaches
    (`Task.place_retries`; a task not registered in this process is assumed to have some), so
    that a bowl run is labelled and pooled as before whether the option is on or off."""
    from envs import tasks

    try:
        return bool(tasks.get(task).place_retries)
    except ValueError:
        return True


def result_path(cfg: EvalConfig, out_dir: str | pathlib.Path | None = None) -> pathlib.Path:
    """results/eval_<task>_<pose>[_<method>][_<tag>]_s<seed>.json of a run (no method part for
    NDF)."""
    out = pathlib.Path(out_dir if out_dir is not None else cfg.out_dir)
    name = (f"eval_{cfg.task}_{cfg.pose}" + ("" if cfg.method == "ndf" else f"_{cfg.method}")
            + (f"_{cfg.tag}" if cfg.tag else "") + f"_s{cfg.seed}")
    return out / f"{name}.json"


def check_writable(cfg: EvalConfig, out_dir: str | pathlib.Path | None = None,
                   overwrite: bool = False) -> pathlib.Path:
    """The run's result path, after checking that writing it destroys nothing: an existing file
    of the same run is replaced only with `overwrite` (`--force`), one of another run never.
    Call it before the run, so that a refusal costs no computation.

    Raises:
      ValueError: the file exists (and overwrite is off) or holds another run.
    """
    js = result_path(cfg, out_dir)
    for f in (js, gz_path(js)):
        if not f.is_file():
            continue
        try:
            old = row_label(read_results(f)["config"])
        except (ValueError, KeyError, OSError):
            old = None
        if old is not None and old != row_label(dataclasses.asdict(cfg)):
            raise ValueError(f"{f} holds another run ({old}); give this one a --tag so that it "
                             "does not overwrite it")
        if f != js:  # a compressed copy would be pooled with the new file: never both
            raise ValueError(f"{f} exists (results of this run, seed {cfg.seed}, compressed); "
                             "move it away first, or --out-dir another folder")
        if not overwrite:
            raise ValueError(f"{js} exists (results of this run, seed {cfg.seed}); pass --force "
                             "to replace it, or --out-dir another folder")
    return js


def gz_path(js: str | pathlib.Path) -> pathlib.Path:
    """The gzip-compressed name of a results file (`x.json` -> `x.json.gz`): the committed
    results are kept compressed (`gzip results/eval_*.json`); every reader takes both."""
    return pathlib.Path(f"{js}.gz")


def read_results(path: str | pathlib.Path) -> dict:
    """One results file as written by `write_results`, plain (`.json`) or gzip-compressed
    (`.json.gz`).

    Raises:
      FileNotFoundError: there is no such file, naming it and what writes one.
      ValueError: the file is not valid JSON (or not valid gzip), naming it.
    """
    import gzip

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: give a results file written by "
                                "python -m experiments.evaluate "
                                "(results/eval_<task>_<pose>[_<tag>]_s<seed>.json[.gz])")
    try:
        raw = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, gzip.BadGzipFile, EOFError) as err:
        raise ValueError(f"{path} is not a valid results file ({err}); rerun that evaluation "
                         "or move the file away") from None


# Options of EvalConfig that result files written before they existed lack, with the value those
# runs had: a file is read as what it ran, whatever the option's default is now.
ABSENT_OPTIONS = {"place_retry": False, "grasp_tilt": False}


def config_of(payload: dict) -> EvalConfig:
    """The EvalConfig of a results file (`read_results`): its recorded fields (fields of other
    versions left out, `meshes` as a tuple), options it predates as `ABSENT_OPTIONS`."""
    from envs.evaluation import EvalConfig

    known = EvalConfig.__dataclass_fields__
    fields = {**ABSENT_OPTIONS, **{k: v for k, v in payload["config"].items() if k in known}}
    fields["meshes"] = tuple(fields.get("meshes", ()))
    return EvalConfig(**fields)


def write_results(cfg: EvalConfig, records: list[dict], summary: dict, times: dict,
                  out_dir: str | pathlib.Path | None = None,
                  overwrite: bool = True) -> pathlib.Path:
    """Writes one run's results/eval_<task>_<pose>[_<tag>]_s<seed>.json (config, summary, phase
    wall times, every record, and the packages and machine that made it:
    `envs.provenance.environment()`), atomically. `experiments.eval_report` pools runs into tables
    and figures. `overwrite=False` refuses to replace an existing file (`check_writable`).

    Returns:
      The JSON path.
    """
    js = check_writable(cfg, out_dir, overwrite)  # another run's file is never replaced
    js.parent.mkdir(parents=True, exist_ok=True)
    payload = {"config": dataclasses.asdict(cfg), "summary": summary, "phase_wall_s": times,
               "environment": provenance.environment(), "weights": _weights(cfg),
               "records": records}
    write_atomic(js, json.dumps(payload, indent=1, default=_json_default))
    return js


def _weights(cfg: EvalConfig) -> dict | None:
    """The NDF network's identity (`pretrained.weights_identity`); None where the run used
    none (DON, or freshly initialised weights)."""
    from ndfjax import pretrained  # jax: only where a results file is written

    if cfg.method != "ndf" or cfg.random_weights:
        return None
    return pretrained.weights_identity(cfg.weights or None)


def write_atomic(path: pathlib.Path, text: str) -> None:
    """Writes a temporary file beside `path` and renames it (no half-written results)."""
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
