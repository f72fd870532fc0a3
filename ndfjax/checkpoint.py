"""Files of a run: pytrees <-> flat .npz, configs <-> JSON, checksums, atomic writes, checkpoints.

One definition of how ndfjax writes arrays to disk, used by training (`ndfjax.train`,
`ndfjax.don`), the shipped weights (`ndfjax.pretrained`) and the mesh dataset cache:

* A pytree is stored as a flat dict keyed by its '/'-joined key paths (`flatten_tree`), read back
  against a template of the same structure (`unflatten_like`, which names the file and the
  differing leaf when shapes or dtypes disagree).
* Every file is written to a temporary name in the same folder, fsynced and `os.replace`d
  (`atomic_write_bytes`): a crash leaves the old file or the new one, never half of one.
* A checkpoint folder (`write_checkpoint`, `read_record`, `read_tree`) holds one
  `<name>-<step>.npz` per pytree (e.g. "params", "opt_state") and `state.json` (format, step,
  the SHA-256 of every array file, and the caller's own entries). `state.json` is written last:
  it is the commit point, and array files of older steps are deleted only after it is in place.

Optimiser state is stored like any other pytree (format 2): its leaves under their key paths
("count", "mu/<param path>", ... for Adam), so another optimiser needs no change here. Folders
of format 1 (Adam's moments in `opt_mu-`/`opt_nu-` files and its count in `state.json`) still
load through `read_opt_state`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

PyTree = Any

STATE_FILE = "state.json"
FORMAT = 2
LEGACY_FORMAT = 1  # Adam only: opt_mu/opt_nu files and "opt_count" in state.json
READABLE_FORMATS = (LEGACY_FORMAT, FORMAT)


def path_str(path) -> str:
    parts = []
    for k in path:
        if isinstance(k, jax.tree_util.DictKey):
            parts.append(str(k.key))
        elif isinstance(k, jax.tree_util.SequenceKey):
            parts.append(str(k.idx))
        elif isinstance(k, jax.tree_util.GetAttrKey):
            parts.append(str(k.name))
        elif isinstance(k, jax.tree_util.FlattenedIndexKey):
            parts.append(str(k.key))
        else:
            parts.append(str(k))
    return "/".join(parts)


def host(x) -> np.ndarray:
    """Host copy of a (replicated) array, also when other processes hold some of its devices."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(x.addressable_data(0))
    return np.asarray(x)


def flatten_tree(tree: PyTree) -> dict[str, np.ndarray]:
    """Pytree -> {'/'-joined key path: host array}."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = path_str(path)
        if name in flat:
            raise ValueError(f"two leaves share the path {name!r}; cannot flatten uniquely.")
        flat[name] = host(leaf)
    return flat


def unflatten_like(template: PyTree, flat: Mapping[str, np.ndarray], source: str = "") -> PyTree:
    """{'path': array} -> a pytree with the structure, shapes and dtypes of `template`.

    `template` may hold arrays or jax.ShapeDtypeStruct leaves (e.g. from jax.eval_shape).

    Raises:
      ValueError: naming `source`, if keys are missing or extra, or a shape or dtype differs.
    """
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(template)
    names = [path_str(p) for p, _ in leaves_with_path]
    missing = sorted(set(names) - set(flat))
    extra = sorted(set(flat) - set(names))
    if missing or extra:
        raise ValueError(
            f"{source}: the stored arrays do not match the expected structure "
            f"(missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {extra[:5]}{'...' if len(extra) > 5 else ''}). Was it written for a "
            "different network config?"
        )
    out = []
    for name, (_, t) in zip(names, leaves_with_path, strict=True):
        a = np.asarray(flat[name])
        if tuple(a.shape) != tuple(t.shape) or a.dtype != np.dtype(t.dtype):
            raise ValueError(
                f"{source}: array {name!r} has shape {a.shape} dtype {a.dtype}, expected "
                f"{tuple(t.shape)} {np.dtype(t.dtype)}."
            )
        out.append(a)
    return jax.tree_util.tree_unflatten(treedef, out)


def to_jsonable(x):
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    return x


def _to_tuples(x):
    if isinstance(x, list):
        return tuple(_to_tuples(v) for v in x)
    return x


def dataclass_from_dict(cls, d: Mapping):
    """Rebuilds a (nested) frozen dataclass from `dataclasses.asdict`-style JSON data.

    Lists become tuples; nested dataclass fields are rebuilt recursively.

    Raises:
      ValueError: on keys that `cls` does not have.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"expected a JSON object for {cls.__name__}, got {type(d).__name__}.")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}; the config file is from a "
                         "different version of ndfjax.")
    kwargs = {}
    for name, value in d.items():
        hint = hints.get(name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[name] = dataclass_from_dict(hint, value)
        else:
            kwargs[name] = _to_tuples(value)
    return cls(**kwargs)




def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path: str | os.PathLike, payload: bytes) -> None:
    """Writes `payload` to a temporary file in the same folder, fsyncs, then os.replace()s."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def npz_bytes(flat: Mapping[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **flat)
    return buf.getvalue()


def load_npz_verified(path: Path, expected_sha256: str | None) -> dict[str, np.ndarray]:
    """Loads an .npz after checking its SHA-256.

    Raises:
      ValueError: naming the file, if it is missing, its checksum differs or it cannot be read.
    """
    if not path.is_file():
        raise ValueError(f"checkpoint file {path} is missing.")
    if expected_sha256 is not None:
        got = sha256_file(path)
        if got != expected_sha256:
            raise ValueError(
                f"checkpoint file {path} is corrupted or truncated: SHA-256 {got[:16]}... does not "
                f"match the recorded {expected_sha256[:16]}.... Restore it, or delete the "
                "checkpoint folder and retrain."
            )
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any read failure means a bad file
        raise ValueError(f"checkpoint file {path} cannot be read as .npz: {e}") from e


def write_checkpoint(ckpt_dir: str | os.PathLike, step: int, trees: Mapping[str, PyTree],
                     record: Mapping) -> Path:
    """Writes one checkpoint: `<name>-<step>.npz` per tree, then `state.json` (the commit point).

    Args:
      ckpt_dir: the folder (created if needed).
      step: the step number, in the file names and in state.json.
      trees: {name: pytree of arrays}, e.g. {"params": ..., "opt_state": ...}.
      record: the caller's JSON-ready entries of state.json (config, PRNG key, ...).

    Returns:
      The path of state.json.
    """
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, tree in trees.items():
        fname = f"{name}-{step:08d}.npz"
        payload = npz_bytes(flatten_tree(tree))
        atomic_write_bytes(ckpt_dir / fname, payload)
        files[name] = {"file": fname, "sha256": hashlib.sha256(payload).hexdigest()}
    full = {"format": FORMAT, "step": int(step), **record, "files": files}
    atomic_write_bytes(ckpt_dir / STATE_FILE, json.dumps(full, indent=1).encode())
    keep = {f["file"] for f in files.values()}
    for old in ckpt_dir.glob("*-*.npz"):
        if old.name not in keep:
            old.unlink()
    return ckpt_dir / STATE_FILE


def read_record(ckpt_dir: str | os.PathLike, required: tuple[str, ...] = ()) -> dict:
    """The parsed state.json of a checkpoint folder.

    Raises:
      ValueError: naming the file, if it is missing, unreadable, of an unknown format or lacks
        one of `required` (or "format", "step", "files").
    """
    path = Path(ckpt_dir) / STATE_FILE
    if not path.is_file():
        raise ValueError(f"no checkpoint at {ckpt_dir}: {path} is missing.")
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"checkpoint file {path} is corrupted or truncated: {e}") from e
    if not isinstance(record, dict):
        raise ValueError(f"checkpoint file {path} does not hold a JSON object.")
    for k in ("format", "step", "files", *required):
        if k not in record:
            raise ValueError(f"checkpoint file {path} lacks the entry {k!r}.")
    if record["format"] not in READABLE_FORMATS:
        raise ValueError(f"checkpoint file {path} has format {record['format']}, this code reads "
                         f"{READABLE_FORMATS}.")
    return record


def _read_flat(ckpt_dir: Path, record: Mapping, name: str) -> tuple[dict, Path]:
    entry = record["files"].get(name)
    if entry is None:
        raise ValueError(f"checkpoint file {ckpt_dir / STATE_FILE} lists no {name!r} file.")
    path = ckpt_dir / entry["file"]
    return load_npz_verified(path, entry["sha256"]), path


def read_tree(ckpt_dir: str | os.PathLike, record: Mapping, name: str,
              template: PyTree) -> PyTree:
    """The tree `name` of a checkpoint, checksum-verified, shaped like `template`.

    Raises:
      ValueError: naming the file when it is missing, corrupted or of another structure.
    """
    ckpt_dir = Path(ckpt_dir)
    flat, path = _read_flat(ckpt_dir, record, name)
    return unflatten_like(template, flat, source=str(path))


def read_opt_state(ckpt_dir: str | os.PathLike, record: Mapping, template: PyTree) -> PyTree:
    """The optimiser state of a checkpoint, shaped like `template` (e.g.
    `jax.eval_shape(optimizer.init, params)`), from either format.

    Format 1 stored Adam's moments as two trees and its count in state.json; they are mapped to
    Adam's key paths ("count", "mu/...", "nu/..."), so they load into an Adam template only.
    """
    ckpt_dir = Path(ckpt_dir)
    if record["format"] != LEGACY_FORMAT:
        return read_tree(ckpt_dir, record, "opt_state", template)
    if "opt_count" not in record:
        raise ValueError(f"checkpoint file {ckpt_dir / STATE_FILE} lacks the entry 'opt_count'.")
    flat = {"count": np.asarray(record["opt_count"], np.int32)}
    for name, prefix in (("opt_mu", "mu"), ("opt_nu", "nu")):
        moments, _ = _read_flat(ckpt_dir, record, name)
        flat.update({f"{prefix}/{k}": v for k, v in moments.items()})
    return unflatten_like(template, flat,
                          source=f"{ckpt_dir} (format-1 Adam state: opt_mu, opt_nu, opt_count)")
