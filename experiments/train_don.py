"""Train a Dense Object Nets descriptor network for one category (docs/DON.md).

    python -m experiments.train_don --category mug --out runs/don/mug --time-budget-s 1500
    python -m experiments.train_don --category mug --out runs/don/mug --resume --steps 40000
    python -m experiments.train_don --preset tiny --category mug --out /tmp/don --steps 3  # CPU

Renders the bank of training views (`envs.don_data.make_bank`, in --workers processes), then
trains (`ndfjax.don.train`): OUT/ckpt (atomic, checksummed), OUT/train_log.jsonl,
OUT/summary.json; every --eval-every steps the correspondence error on views of
--n-val-instances held-out training-split instances is logged. With --resume the checkpoint's
config is used (flags other than --steps, --time-budget-s and --workers are ignored) and the
same bank is rendered again (a pure function of the config). --export-weights DIR writes the
params alone (float16 by default: half the size, computed in float32), as ndfjax/weights/don/
ships them. Evaluate with `python -m experiments.evaluate --method don --don-weights OUT`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

_OVERRIDES = {  # flag -> (DonTrainConfig field or "net.<field>", type)
    "downscale": ("downscale", int), "n_instances": ("n_instances", int),
    "n_poses": ("n_poses", int), "batch_size": ("batch_size", int),
    "n_samples": ("n_samples", int), "lr": ("lr", float), "margin": ("margin", float),
    "seed": ("seed", int), "log_every": ("log_every", int), "ckpt_every": ("ckpt_every", int),
    "eval_every": ("eval_every", int), "n_val_instances": ("n_val_instances", int),
    "width": ("net.width", int), "n_stages": ("net.n_stages", int),
    "descriptor_dim": ("net.descriptor_dim", int),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train_don", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    from ndfjax import shapes

    p.add_argument("--category", default=shapes.CATEGORIES[0], choices=shapes.CATEGORIES)
    p.add_argument("--out", required=True, help="run folder (ckpt/, train_log.jsonl)")
    p.add_argument("--preset", default="default", choices=("default", "tiny"))
    p.add_argument("--steps", type=int, default=None, help="the run's target step count")
    p.add_argument("--time-budget-s", type=float, default=None,
                   help="stop cleanly, with a checkpoint, before this many seconds (incl. "
                        "rendering the bank)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt if present")
    p.add_argument("--workers", type=int, default=1, help="processes rendering the bank")
    p.add_argument("--use-depth", action="store_true", help="RGB-D input (default RGB)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--export-weights", default=None, metavar="DIR",
                   help="after training, write the params as inference-only weights to DIR "
                        "(what ndfjax/weights/don/<category>/ ships)")
    p.add_argument("--export-dtype", default="float16", choices=("float16", "float32"),
                   help="storage dtype of the exported weights (computed in float32)")
    for flag, (_, typ) in _OVERRIDES.items():
        p.add_argument(f"--{flag.replace('_', '-')}", dest=flag, type=typ, default=None)
    return p


def config_from_args(a: argparse.Namespace):
    """The DonTrainConfig of the flags (the checkpoint's with --resume and a checkpoint)."""
    from ndfjax import don

    ckpt = Path(a.out) / "ckpt"
    if a.resume and (ckpt / "state.json").is_file():
        _, cfg = don.load_checkpoint(ckpt, params_only=True)
        return cfg if a.steps is None else dataclasses.replace(cfg, steps=a.steps)
    top: dict = {"category": a.category}
    net: dict = {"use_depth": True} if a.use_depth else {}
    for flag, (field, _) in _OVERRIDES.items():
        v = getattr(a, flag)
        if v is not None:
            (net if field.startswith("net.") else top)[field.removeprefix("net.")] = v
    if a.steps is not None:
        top["steps"] = a.steps
    base = don.DonTrainConfig.tiny() if a.preset == "tiny" else don.DonTrainConfig()
    return dataclasses.replace(base, net=dataclasses.replace(base.net, **net), **top)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.workers < 1:
        raise SystemExit("--workers must be >= 1")
    t0 = time.monotonic()
    from envs import don_data
    from ndfjax import don
    from ndfjax import train as train_lib

    cfg = config_from_args(a)
    bank = don_data.make_bank(cfg, workers=a.workers, progress=not a.no_progress)
    val_bank = None
    if cfg.n_val_instances and cfg.eval_every:  # held out: the training seeds after the bank's
        val_cfg = dataclasses.replace(cfg, n_instances=cfg.n_val_instances,
                                      instance_start=cfg.instance_start + cfg.n_instances)
        val_bank = don_data.make_bank(val_cfg, workers=a.workers, progress=not a.no_progress)
    render_s = time.monotonic() - t0
    budget = None if a.time_budget_s is None else a.time_budget_s - render_s
    if budget is not None and budget <= 0:
        raise SystemExit(f"rendering the bank took {render_s:.0f} s, the whole budget")
    opts = train_lib.RunOptions(resume=a.resume, time_budget_s=budget,
                                progress=not a.no_progress)
    state, records = don.train(cfg, bank, a.out, opts, val_bank)
    summary = {"step": int(state.step), "steps_target": cfg.steps,
               "bank_views": int(bank.rgb.shape[0] * bank.rgb.shape[1]),
               "image_hw": list(bank.rgb.shape[2:4]), "render_s": render_s,
               "wall_s": time.monotonic() - t0,
               "last": next((r for r in reversed(records) if "loss" in r), None),
               "eval": next((r["eval"] for r in reversed(records) if "eval" in r), None),
               "params": don.param_count(state.params), "out": a.out}
    if a.export_weights:
        summary["exported"] = str(don.export_weights(Path(a.out) / "ckpt", a.export_weights,
                                                     a.export_dtype))
    train_lib.atomic_write_bytes(Path(a.out) / "summary.json",
                                 json.dumps(summary, indent=1).encode())
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
