"""Shipped occupancy-network weights: export from a training checkpoint, and load.

Two networks ship, each a folder under `ndfjax/weights/`, and can be named instead of a path
wherever a weights folder is taken (`NAMED`): "shipped" (also "v1"; the default) is `occnet/`,
trained on the v1 procedural family; "rich" is `occnet_rich/`, trained on the rich family (issue
13, docs/TRAINING.md "The rich-family run"). A name wins over a folder of the same name in the
working directory: write `./rich` for that.

Folder layout:

    params.npz        the network parameters, flat, keyed by '/'-joined pytree paths
    config.json       {"net": OccNetConfig fields, "train": the full TrainConfig, "step": int}
    SHA256SUMS        "<sha256>  <file>" per line, for every other file (sha256sum -c format)
    train_log.jsonl   the training log (JSON lines)
    curves.png        loss and IoU curves

`load_pretrained` needs params.npz and config.json (and their checksums); it verifies the
checksum of every listed file that is present before reading anything, so a truncated or
corrupted download fails loudly, naming the file and how to retrain. The log and the plot are
optional: a folder without them loads.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import jax

from ndfjax import checkpoint, occnet, train, train_log

WEIGHTS_ROOT = Path(__file__).resolve().parent / "weights"
DEFAULT_DIR = WEIGHTS_ROOT / "occnet"
NAMED = {"shipped": DEFAULT_DIR, "v1": DEFAULT_DIR, "rich": WEIGHTS_ROOT / "occnet_rich"}
CHECKSUM_FILE = "SHA256SUMS"
REQUIRED = ("params.npz", "config.json")

RETRAIN_HINT = (
    "Retrain and export with: python -m experiments.train_occnet --preset reference "
    "--out runs/occnet && python -m experiments.train_occnet --out runs/occnet "
    "--export-weights ndfjax/weights/occnet (see docs/TRAINING.md)."
)


def _read_checksums(folder: Path) -> dict[str, str]:
    path = folder / CHECKSUM_FILE
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights: {path} is missing. {RETRAIN_HINT}")
    sums = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2 or len(parts[0]) != 64:
            raise ValueError(f"pretrained weights: {path} has a malformed line {line!r}. "
                             f"{RETRAIN_HINT}")
        sums[parts[1].lstrip("*")] = parts[0]
    return sums


def resolve(path: str | os.PathLike | None = None) -> Path:
    """The folder a weights argument names: None or "" the default (shipped) weights, a key of
    `NAMED` its shipped folder, anything else the path itself (not checked here)."""
    if path is None or str(path) == "":
        return DEFAULT_DIR
    if isinstance(path, str) and path in NAMED:
        return NAMED[path]
    return Path(path)


def load_pretrained(path: str | os.PathLike | None = None) -> tuple[occnet.OccNetConfig, dict]:
    """Loads shipped VN-OccNet weights after verifying their checksums.

    Args:
      path: the weights folder, or a name of `NAMED` ("shipped", "v1", "rich"); None or "":
        the default, ndfjax/weights/occnet/.

    Returns:
      (OccNetConfig, params) ready for occnet.encode / occupancy_logit / point_descriptor.

    Raises:
      FileNotFoundError: naming the missing folder or file, with the command to retrain.
      ValueError: naming the file whose checksum, structure or content is wrong.
    """
    folder = resolve(path)
    if not folder.is_dir():
        raise FileNotFoundError(
            f"pretrained weights folder {folder} does not exist (names: {sorted(NAMED)}). "
            f"{RETRAIN_HINT}"
        )
    sums = _read_checksums(folder)
    for name in REQUIRED:
        if not (folder / name).is_file():
            raise FileNotFoundError(
                f"pretrained weights: {folder / name} is missing. {RETRAIN_HINT}"
            )
        if name not in sums:
            raise ValueError(f"pretrained weights: {folder / CHECKSUM_FILE} lists no checksum for "
                             f"{name}. {RETRAIN_HINT}")
    for name, expected in sums.items():
        f = folder / name
        if not f.is_file():
            if name in REQUIRED:
                raise FileNotFoundError(f"pretrained weights: {f} is missing. {RETRAIN_HINT}")
            continue  # the log and the plot are documentation; the weights load without them
        got = checkpoint.sha256_file(f)
        if got != expected:
            raise ValueError(
                f"pretrained weights: {f} is corrupted or truncated (SHA-256 {got[:16]}... "
                f"differs from {expected[:16]}... in {CHECKSUM_FILE}). {RETRAIN_HINT}"
            )
    try:
        meta = json.loads((folder / "config.json").read_text())
        net_cfg = checkpoint.dataclass_from_dict(occnet.OccNetConfig, meta["net"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"pretrained weights: {folder / 'config.json'} is invalid: {e}. "
                         f"{RETRAIN_HINT}") from e
    template = jax.eval_shape(lambda: occnet.init(jax.random.key(0), net_cfg))
    try:
        flat = checkpoint.load_npz_verified(folder / "params.npz", None)
        params = checkpoint.unflatten_like(template, flat, source=str(folder / "params.npz"))
    except ValueError as e:
        raise ValueError(f"{e} {RETRAIN_HINT}") from e
    return net_cfg, params


def weights_identity(path: str | os.PathLike | None = None) -> dict:
    """Which network a weights folder holds, for results files: the folder, the SHA-256 of
    params.npz as SHA256SUMS lists it, and from config.json the training step, shape family
    ("v1" for folders written before families existed) and parameter count.

    Raises:
      FileNotFoundError / ValueError: as `load_pretrained` for a missing or malformed folder.
    """
    folder = resolve(path)
    sums = _read_checksums(folder)
    if "params.npz" not in sums:
        raise ValueError(f"pretrained weights: {folder / CHECKSUM_FILE} lists no checksum for "
                         f"params.npz. {RETRAIN_HINT}")
    try:
        meta = json.loads((folder / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"pretrained weights: {folder / 'config.json'} is unreadable: {e}. "
                         f"{RETRAIN_HINT}") from e
    train_cfg = meta.get("train") or {}
    return {"folder": str(folder.resolve()), "params_sha256": sums["params.npz"],
            "step": meta.get("step"), "family": train_cfg.get("family", "v1"),
            "n_params": meta.get("n_params")}


def export_weights(ckpt_dir: str | os.PathLike, out_dir: str | os.PathLike) -> Path:
    """Writes the shipped-weights folder from a training checkpoint.

    The training log and curves are taken from the checkpoint's run folder (the parent of
    ckpt_dir) when present; curves.png is regenerated from the log.

    Args:
      ckpt_dir: a checkpoint folder written by train.save_checkpoint (e.g. runs/occnet/ckpt).
      out_dir: the weights folder to (re)write.

    Returns:
      out_dir as a Path.
    """
    ckpt_dir, out_dir = Path(ckpt_dir), Path(out_dir)
    state, cfg = train.load_checkpoint(ckpt_dir, params_only=True)  # any optimiser's run
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint.atomic_write_bytes(out_dir / "params.npz",
                             checkpoint.npz_bytes(checkpoint.flatten_tree(state.params)))
    meta = {
        "net": checkpoint.to_jsonable(cfg.to_dict()["net"]),
        "train": cfg.to_dict(),
        "step": int(state.step),
        "n_params": int(sum(a.size for a in checkpoint.flatten_tree(state.params).values())),
    }
    checkpoint.atomic_write_bytes(out_dir / "config.json", json.dumps(meta, indent=1).encode())
    files = ["params.npz", "config.json"]
    log = ckpt_dir.parent / "train_log.jsonl"
    if log.is_file():
        shutil.copyfile(log, out_dir / "train_log.jsonl")
        train_log.plot_curves(out_dir / "train_log.jsonl", out_dir / "curves.png")
        files += ["train_log.jsonl", "curves.png"]
    lines = [f"{checkpoint.sha256_file(out_dir / f)}  {f}" for f in files]
    checkpoint.atomic_write_bytes(out_dir / CHECKSUM_FILE, ("\n".join(lines) + "\n").encode())
    return out_dir
