"""Train the VN occupancy network: `python -m experiments.train_occnet --out runs/occnet`.

Every TrainConfig field is a flag: top-level fields as `--lr`, `--batch-size`, ...; the network's
as `--net-<field>`, the sample generator's as `--sample-<field>` and its cloud's as
`--sample-cloud-<field>` (dashes for underscores;
tuples comma-separated; booleans true/false). `--preset tiny|reference` picks the base config
that the flags override. `--encoder vn|pointnet` and `--pose-mode upright|arbitrary|mixed` are
short for `--net-encoder` and `--sample-pose-mode`. See docs/TRAINING.md.

    python -m experiments.train_occnet --preset reference --out runs/occnet --time-budget-s 3300
    python -m experiments.train_occnet --out runs/occnet --resume            # continue
    python -m experiments.train_occnet --out runs/occnet --resume --steps 150000 \
        --lr-schedule cosine --decay-start 100000           # continue, annealing from 100k
    python -m experiments.train_occnet --preset reference --benchmark-steps 50
    python -m experiments.train_occnet --out runs/occnet --export-weights ndfjax/weights/occnet
    python -m experiments.train_occnet --meshes DIR --category mug --out runs/my_mugs  # own meshes
    python -m experiments.train_occnet --meshes DIR --category mug --init-weights rich \
        --lr 3e-5 --steps 5000 --out runs/my_mugs_ft       # fine-tune a shipped network on them
    python -m experiments.train_occnet --encoder pointnet --pose-mode upright --out runs/pn_up
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing


def _field_types(cls) -> dict:
    return typing.get_type_hints(cls)


def _parse_value(text: str, hint):
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        elem = args[0] if args else str
        return tuple(_parse_value(t.strip(), elem) for t in text.split(",") if t.strip())
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if text.lower() == "none":
            return None
        return _parse_value(text, args[0])
    if hint is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")
    if hint in (int, float, str):
        return hint(text)
    raise argparse.ArgumentTypeError(f"cannot parse a flag of type {hint}")


# Short spellings of often-used nested fields (the long ones work too).
_ALIASES = {
    "cfg__net__encoder": ("--encoder",),  # vn | pointnet (ndfjax.occnet.ENCODERS)
    "cfg__sample__pose_mode": ("--pose-mode",),  # upright | arbitrary | mixed (data.POSE_MODES)
}


def _add_flags(group, cls, prefix: str, dest_prefix: str) -> None:
    """One flag per leaf field of the (nested) dataclass cls (plus its `_ALIASES`)."""
    hints = _field_types(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            _add_flags(group, hint, f"{prefix}{f.name}-", f"{dest_prefix}{f.name}__")
            continue
        group.add_argument(
            f"--{prefix}{f.name}".replace("_", "-"),
            *_ALIASES.get(f"{dest_prefix}{f.name}", ()),
            dest=f"{dest_prefix}{f.name}",
            type=lambda t, h=hint: _parse_value(t, h),
            default=None,
            help=f"{cls.__name__}.{f.name}",
        )


def _config_flags(parser: argparse.ArgumentParser) -> None:
    from ndfjax import train

    group = parser.add_argument_group("TrainConfig (override the preset)")
    _add_flags(group, train.TrainConfig, "", "cfg__")


def _apply(cfg, overrides: dict):
    """dataclasses.replace, recursing into nested dataclass fields."""
    top = {}
    for name, value in overrides.items():
        top[name] = _apply(getattr(cfg, name), value) if isinstance(value, dict) else value
    return dataclasses.replace(cfg, **top)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train_occnet", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("tiny", "reference"), default="reference")
    p.add_argument("--out", default="runs/occnet", help="run folder (ckpt/, log, curves)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt if present")
    p.add_argument("--max-steps", type=int, default=None, help="steps in this invocation")
    p.add_argument("--time-budget-s", type=float, default=None,
                   help="stop cleanly, with a checkpoint, before this many seconds")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-final-eval", action="store_true", help="skip the evaluation at the end")
    p.add_argument("--benchmark-steps", type=int, default=None,
                   help="time this many steps after compilation, print steps/s, exit")
    p.add_argument("--export-weights", default=None, metavar="DIR",
                   help="export OUT/ckpt as a shipped-weights folder DIR, exit")
    p.add_argument("--init-weights", default=None, metavar="DIR",
                   help="start a new run from these weights (a weights folder or a shipped "
                        "name: shipped, rich) instead of random ones: fine-tuning; the network "
                        "config is theirs")
    p.add_argument("--coordinator-address", default=None, help="HOST:PORT (multi-host)")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    _mesh_flags(p)
    _config_flags(p)
    return p


def _mesh_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("your own meshes (docs/TRAINING.md, 'Your own meshes and categories')")
    g.add_argument("--meshes", metavar="DIR", default=None,
                   help="train on the mesh files below DIR (OBJ/STL/PLY/OFF/glTF, flat or "
                        "ShapeNet-style DIR/<id>/models/model_normalized.obj)")
    g.add_argument("--category", default=None,
                   help="any name for the meshes' category (default: DIR's folder name)")
    g.add_argument("--up-axis", default="z", choices=("x", "y", "z", "-x", "-y", "-z"),
                   help="file axis that points up (ShapeNet: y)")
    g.add_argument("--size-range-m", default=None, metavar="LO,HI",
                   help="range of the largest dimension, metres (needed for categories other "
                        "than mug, bowl, bottle)")
    g.add_argument("--grid-pitch-m", type=float, default=0.002,
                   help="voxel size of the ray-cast signed-distance grid")
    g.add_argument("--max-fill-fraction", type=float, default=None,
                   help="largest hole area capped automatically, as a fraction of the surface "
                        "(default ndfjax.mesh_io.MAX_FILL_FRACTION = 0.02)")
    g.add_argument("--mesh-cache", default=None, metavar="DIR",
                   help="preprocessing cache (default DIR/.ndfjax_cache)")
    g.add_argument("--heldout-fraction", type=float, default=0.1,
                   help="meshes held out for the IoU evaluation")
    g.add_argument("--prep-workers", type=int, default=1,
                   help="processes that preprocess meshes in parallel")
    g.add_argument("--prepare-only", action="store_true",
                   help="preprocess the meshes (cached), print the summary, exit")


def _mesh_source(args, cfg, out):
    """(DataSource or None with --prepare-only, cfg for a mesh run); writes OUT/mesh_data.json."""
    from pathlib import Path

    from ndfjax import mesh_dataset, train

    category = args.category or Path(args.meshes).resolve().name
    size_range = None
    if args.size_range_m:
        size_range = tuple(float(x) for x in args.size_range_m.split(","))
        if len(size_range) != 2:
            raise ValueError(f"--size-range-m wants LO,HI in metres, got {args.size_range_m!r}")
    fill = {} if args.max_fill_fraction is None else {"max_fill_fraction": args.max_fill_fraction}
    prep = mesh_dataset.MeshPrepConfig(category=category, up_axis=args.up_axis,
                                       size_range_m=size_range, grid_pitch_m=args.grid_pitch_m,
                                       **fill)
    if args.prepare_only:
        print(mesh_dataset.prepare(args.meshes, prep, args.mesh_cache, not args.no_progress,
                                   args.prep_workers).summary())
        return None, cfg
    source, prepared, split = mesh_dataset.build_source(
        args.meshes, prep, args.mesh_cache, args.heldout_fraction, not args.no_progress,
        args.prep_workers)
    print(prepared.summary())
    record = {"meshes": str(Path(args.meshes).resolve()), "cache": str(prepared.cache_dir),
              "settings": dataclasses.asdict(prep), "split": split,
              "skipped": dict(prepared.skipped)}
    out.mkdir(parents=True, exist_ok=True)
    train.atomic_write_bytes(out / "mesh_data.json", json.dumps(record, indent=1).encode())
    return source, dataclasses.replace(cfg, data_source="meshes", categories=(category,))


def _init_weights(args, cfg):
    """(cfg with the weights' network, their parameters) for --init-weights; ValueError when a
    --net-* flag asks for another network."""
    from ndfjax import pretrained

    net_cfg, params = pretrained.load_pretrained(args.init_weights)
    asked = {dest[len("cfg__net__"):]: v for dest, v in vars(args).items()
             if dest.startswith("cfg__net__") and v is not None}
    clash = {k: (v, getattr(net_cfg, k)) for k, v in asked.items() if getattr(net_cfg, k) != v}
    if clash:
        raise ValueError(f"the weights' network differs from the --net-* flags given "
                         f"(flag, weights): {clash}; drop those flags, the network is the "
                         "weights'.")
    return dataclasses.replace(cfg, net=net_cfg), params


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def config_from_args(args: argparse.Namespace):
    """The preset TrainConfig with every given flag applied."""
    from ndfjax import train

    cfg = train.TrainConfig.tiny() if args.preset == "tiny" else train.TrainConfig()
    overrides: dict = {}
    for dest, value in vars(args).items():
        if not dest.startswith("cfg__") or value is None:
            continue
        *parents, leaf = dest.split("__")[1:]
        node = overrides
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return _apply(cfg, overrides)


def resume_overrides(args: argparse.Namespace) -> tuple[str, ...]:
    """The TrainConfig fields given as flags that a resumed run takes (train.RESUME_OVERRIDABLE);
    prints a warning naming the given flags that a resumed run ignores."""
    from ndfjax import train

    given = [dest[len("cfg__"):] for dest, v in vars(args).items()
             if dest.startswith("cfg__") and v is not None and dest != "cfg__steps"]
    taken = tuple(g for g in given if g in train.RESUME_OVERRIDABLE)
    ignored = [g for g in given if g not in train.RESUME_OVERRIDABLE]
    if ignored:
        def flags(names):
            return ", ".join("--" + g.replace("__", "-").replace("_", "-") for g in names)

        print(f"warning: resuming keeps the checkpoint's config; ignored: {flags(ignored)}. (A "
              f"resumed run may change --steps, {flags(train.RESUME_OVERRIDABLE)}.)",
              file=sys.stderr)
    return taken


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.coordinator_address or args.num_processes is not None:
        import jax

        # Must run before any other JAX call so that every process sees the global devices.
        jax.distributed.initialize(
            coordinator_address=args.coordinator_address,
            num_processes=args.num_processes,
            process_id=args.process_id,
        )
    from pathlib import Path

    from ndfjax import pretrained, train

    try:
        # The configs check their ranges (docs/TRAINING.md): refuse bad flags before any work.
        cfg = config_from_args(args)
    except ValueError as err:
        parser.error(str(err))  # exits with status 2, nothing written
    out = Path(args.out)
    init = None
    if args.init_weights:
        try:
            cfg, init = _init_weights(args, cfg)
        except (OSError, ValueError) as err:
            print(f"error: --init-weights {args.init_weights}: {err}", file=sys.stderr)
            return 2
    if args.resume and args.cfg__steps is None and (out / "ckpt" / "state.json").is_file():
        # Resuming takes the checkpoint's config; keep its step target unless --steps is given.
        record = train.read_checkpoint_record(out / "ckpt")
        cfg = dataclasses.replace(cfg, steps=int(record["config"]["steps"]))
    if args.export_weights:
        folder = pretrained.export_weights(out / "ckpt", args.export_weights)
        print(f"exported {out / 'ckpt'} -> {folder}")
        return 0
    source = None
    if args.meshes:
        try:
            source, cfg = _mesh_source(args, cfg, out)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        if source is None:
            return 0
    elif args.resume and (out / "ckpt" / "state.json").is_file():
        if train.read_checkpoint_record(out / "ckpt")["config"].get("data_source") == "meshes":
            print(f"error: {out} was trained on meshes; pass --meshes DIR (and the same "
                  f"--category and preprocessing flags, see {out / 'mesh_data.json'}) to resume",
                  file=sys.stderr)
            return 2
    if args.benchmark_steps:
        result = train.benchmark(cfg, args.benchmark_steps, source)
        print(json.dumps(result, indent=1))
        return 0
    overrides = ()
    if args.resume and (out / "ckpt" / "state.json").is_file():
        overrides = resume_overrides(args)
    opts = train.RunOptions(
        resume=args.resume,
        resume_overrides=overrides,
        max_steps=args.max_steps,
        time_budget_s=args.time_budget_s,
        progress=not args.no_progress,
        eval_at_end=not args.no_final_eval,
        init_params=init,
        init_from=str(pretrained.resolve(args.init_weights)) if init is not None else "",
    )
    if init is not None and args.resume and (out / "ckpt" / "state.json").is_file():
        print(f"note: {out} has a checkpoint; resuming it, --init-weights is not used",
              file=sys.stderr)
    state, cfg, last_eval = train.train(cfg, out, opts, source=source)
    import jax

    if jax.process_index() == 0:
        print(json.dumps({"step": int(train._host(state.step)), "eval": last_eval,
                          "out": str(out)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
