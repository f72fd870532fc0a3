"""What the SE(3) guarantee buys: VN-OccNet against a plain PointNet encoder, same decoder.

    python -m experiments.equivariance --weights pointnet-upright=DIR pointnet-mixed=DIR --seed 1
        [--instances 10] [--eval-grid 48] [--n-query 256] [--n-rotations 4] [--out-dir results]
        [--quick]

Each `--weights NAME=DIR` is a weights folder (`ndfjax.load_pretrained(DIR)`; DIR may name a shipped
one, `shipped` or `rich`: `pretrained.NAMED`). The entry "vn" is the shipped VN model unless
`--weights` names a "vn" itself; it comes first. Every model is measured on the same test-split
instances (`shapes.split_seeds("test", instances)`) of mug, bowl and bottle, each posed upright
(random yaw, on the table) and arbitrarily (uniform on SO(3), above the table), with poses and
clouds fixed by --seed, so the models see identical clouds:

(a) occupancy IoU: `ndfjax.train_eval.make_eval_fn`, the measure of the README's IoU table
    (p > 0.5 on an eval-grid^3 grid over the object's box), with the first model's cloud settings
    for all;
(b) equivariance error: the same cloud and query points moved by a rigid motion (a rotation about
    the cloud's centre, then a translation of up to 10 cm per axis), encoded and described again.
    Two kinds of rotation: "yaw" (about the vertical: the variation an upright-trained model has
    seen) and "so3" (uniform). Reported: the L2 distance between the unit descriptors (all layers)
    of each query point before and after, its "spread" for scale (the mean distance between the
    descriptors of two different query points of the same cloud), the occupancy change, and the
    latent's relative error |z(RP) - z(P) R^T| / |z(P)|. Computed at full float32 matmul
    precision (`jax.default_matmul_precision("highest")`), so on a GPU the VN model's error is
    float32 rounding (~1e-6), not TF32's.

The point-transfer error (`experiments.point_transfer_stats --weights DIR --tag _NAME`) and the
success rates (`experiments.evaluate --weights DIR --tag NAME`) are separate runs (see
`scripts/gpu_equivariance.sh` and docs/EVIDENCE.md, section 5).

Writes (atomically) into --out-dir: equivariance.json (settings, every model's numbers, timings),
equivariance.md (the two tables) and equivariance.png (IoU and equivariance error per model).
`--quick` is a small setting for CPU smoke tests (1 instance, a 12^3 grid, 16 queries, 2 motions).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.evaluation import write_atomic
from experiments.point_transfer import save_figure
from ndfjax import data, occnet, pretrained, se3, shapes, train, train_eval

POSES = train_eval.EVAL_POSES  # ("upright", "arbitrary")
ROTATIONS = ("yaw", "so3")
SHIPPED = "shipped"
_MAX_SHIFT_M = 0.1  # translation of the moved cloud, per axis


@dataclasses.dataclass(frozen=True)
class EquivarianceConfig:
    """Settings of one run (see the module docstring).

    Attributes:
      weights: (NAME, DIR) pairs in order; DIR may be a name of `pretrained.NAMED`.
      seed: fixes poses, clouds, queries and motions (1 for reported numbers).
      instances: test-split instances per category (for the IoU and the equivariance error).
      eval_grid: IoU grid points per axis (None: the first model's training config's).
      n_query: query points per cloud for the equivariance error.
      n_rotations: rigid motions per cloud and rotation kind.
      out_dir: output folder.
    """

    weights: tuple[tuple[str, str], ...] = (("vn", SHIPPED),)
    seed: int = 1
    instances: int = 10
    eval_grid: int | None = None
    n_query: int = 256
    n_rotations: int = 4
    out_dir: str = "results"

    def __post_init__(self):
        names = [n for n, _ in self.weights]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"--weights: model names must be given and distinct, got {names}.")
        for name, value in (("instances", self.instances), ("n_query", self.n_query),
                            ("n_rotations", self.n_rotations)):
            if value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}.")
        if self.eval_grid is not None and self.eval_grid < 2:
            raise ValueError(f"--eval-grid must be >= 2, got {self.eval_grid}.")

    @staticmethod
    def quick(**kw) -> EquivarianceConfig:
        base = dict(instances=1, eval_grid=12, n_query=16, n_rotations=2)
        base.update(kw)
        return EquivarianceConfig(**base)


# ---------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Model:
    name: str
    folder: str
    net_cfg: occnet.OccNetConfig
    params: dict
    train_cfg: train.TrainConfig
    step: int | None


def load_model(name: str, folder: str) -> Model:
    """A weights folder's network and the training config recorded beside it.

    Raises:
      FileNotFoundError / ValueError: from `load_pretrained`, or naming config.json when it
        holds no valid "train" entry.
    """
    path = pretrained.resolve(folder)
    net_cfg, params = pretrained.load_pretrained(path)
    meta_path = Path(path) / "config.json"
    meta = json.loads(meta_path.read_text())
    try:
        train_cfg = train.TrainConfig.from_dict(meta["train"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: no valid 'train' entry ({e}); export the weights with "
                         "`python -m experiments.train_occnet --export-weights`.") from e
    return Model(name, str(path), net_cfg, params, train_cfg, meta.get("step"))


# ---------------------------------------------------------------------------------------------
# (b) the equivariance error of one cloud
# ---------------------------------------------------------------------------------------------


def _motion(key: jax.Array, kind: str) -> tuple[jax.Array, jax.Array]:
    """A rotation of the given kind (3, 3) and a translation (3,) metres."""
    key_r, key_t = jax.random.split(key)
    if kind == "yaw":
        R = se3.rot_z(jax.random.uniform(key_r, (), minval=-jnp.pi, maxval=jnp.pi))
    else:
        R = se3.random_rotation(key_r)
    return R, jax.random.uniform(key_t, (3,), minval=-_MAX_SHIFT_M, maxval=_MAX_SHIFT_M)


def rigid_motion_errors(params: dict, net_cfg: occnet.OccNetConfig, cloud_world: jax.Array,
                        query_world: jax.Array, R: jax.Array, t: jax.Array) -> dict:
    """How much the network's outputs change when the cloud and the queries move rigidly.

    The motion rotates about the cloud's mean c and then shifts: x -> (x - c) R^T + c + t. An
    SE(3)-equivariant network gives zero (up to rounding) for every entry. Traceable.

    Args:
      params, net_cfg: the network.
      cloud_world: (N, 3) metres.
      query_world: (Q, 3) metres.
      R: (3, 3) rotation; t: (3,) metres.

    Returns:
      {"desc_l2": (Q,) |f(x' | P') - f(x | P)| of the unit descriptors,
       "occ_abs": (Q,) occupancy change, "z_rel": () |z(P') - z(P) R^T| / |z(P)|}.
    """
    c = jnp.mean(cloud_world, axis=0)

    def move(x):
        return (x - c) @ R.T + c + t

    lat = occnet.encode_unchecked(params, net_cfg, cloud_world)
    lat_m = occnet.encode_unchecked(params, net_cfg, move(cloud_world))
    desc = occnet.point_descriptor_batch(params, net_cfg, lat, query_world)  # (Q, D)
    desc_m = occnet.point_descriptor_batch(params, net_cfg, lat_m, move(query_world))
    occ = occnet.occupancy_batch(params, net_cfg, lat, query_world)
    occ_m = occnet.occupancy_batch(params, net_cfg, lat_m, move(query_world))
    z_err = jnp.linalg.norm(lat_m.z - lat.z @ R.T) / jnp.maximum(jnp.linalg.norm(lat.z), 1e-12)
    return {"desc_l2": jnp.linalg.norm(desc_m - desc, axis=-1),
            "occ_abs": jnp.abs(occ_m - occ), "z_rel": z_err}


def descriptor_spread(params: dict, net_cfg: occnet.OccNetConfig, cloud_world: jax.Array,
                      query_world: jax.Array) -> jax.Array:
    """Mean L2 distance between the descriptors of query i and query i+1 (different points of
    the same cloud): the scale against which a descriptor change is large or small."""
    lat = occnet.encode_unchecked(params, net_cfg, cloud_world)
    desc = occnet.point_descriptor_batch(params, net_cfg, lat, query_world)
    return jnp.mean(jnp.linalg.norm(desc - jnp.roll(desc, 1, axis=0), axis=-1))


class Clouds(NamedTuple):
    """The test clouds, queries and rigid motions, shared by every model (M instances).

    Attributes:
      cloud: (M, 2, N, 3) per instance and test pose (POSES), metres.
      query: (M, 2, n_query, 3) query points, metres.
      valid: (M, 2) bool, the cameras saw enough points.
      R: (M, 2, 2, n_rotations, 3, 3) per instance, test pose and rotation kind (ROTATIONS).
      t: (M, 2, 2, n_rotations, 3) metres.
    """

    cloud: jax.Array
    query: jax.Array
    valid: jax.Array
    R: jax.Array
    t: jax.Array


def make_clouds(cfg: EquivarianceConfig, scfg: data.SampleConfig, family: str = "v1") -> Clouds:
    """The clouds of `cfg.instances` test instances per category (mug, bowl, bottle, in that
    order), each posed upright and arbitrarily (`data.sample_pose`), seen as partial clouds
    (`data.sample_at_pose` with `scfg`), with query points drawn from the sample's occupancy
    queries and the rigid motions; all fixed by cfg.seed. One jit for everything."""
    seeds = shapes.split_seeds("test", cfg.instances)
    bank = shapes.stack_params([shapes.sample_params(c, int(s), family=family)
                                for c in shapes.CATEGORIES for s in seeds])
    n_bank = len(shapes.CATEGORIES) * len(seeds)

    def one(shape_params, key):
        k_pose, k_cloud, k_query, k_motion = jax.random.split(key, 4)
        rows = []
        for p_idx, pose in enumerate(POSES):
            T = data.sample_pose(jax.random.fold_in(k_pose, p_idx), shape_params, pose, scfg)
            s = data.sample_at_pose(jax.random.fold_in(k_cloud, p_idx), shape_params, T, scfg)
            pick = jax.random.choice(jax.random.fold_in(k_query, p_idx), s.query.shape[0],
                                     (cfg.n_query,), replace=s.query.shape[0] < cfg.n_query)
            motions = [jax.vmap(lambda k, kind=kind: _motion(k, kind))(jax.random.split(
                jax.random.fold_in(k_motion, 2 * p_idx + r_idx), cfg.n_rotations))
                for r_idx, kind in enumerate(ROTATIONS)]
            rows.append((s.cloud, s.query[pick], s.valid, jnp.stack([m[0] for m in motions]),
                         jnp.stack([m[1] for m in motions])))
        return Clouds(*(jnp.stack(x) for x in zip(*rows, strict=True)))

    def run(bank, key):
        keys = jax.random.split(key, n_bank)
        return jax.lax.map(lambda kp: one(kp[1], kp[0]), (keys, bank))

    key = jax.random.fold_in(jax.random.key(cfg.seed), 0xE0)
    return jax.tree_util.tree_map(np.asarray, jax.jit(run)(bank, key))


@functools.partial(jax.jit, static_argnums=1)
def _errors_jit(params: dict, net_cfg: occnet.OccNetConfig, clouds: Clouds) -> dict:
    """Every instance's errors: {"spread": (M, 2), "desc_l2": (M, 2, 2, R, Q), "occ_abs": same,
    "z_rel": (M, 2, 2, R)}."""

    def per_cloud(cloud, query, R, t):  # one pose: R (2, R, 3, 3)
        errs = jax.vmap(jax.vmap(
            lambda R_, t_: rigid_motion_errors(params, net_cfg, cloud, query, R_, t_)))(R, t)
        return {"spread": descriptor_spread(params, net_cfg, cloud, query), **errs}

    def per_instance(c: Clouds):
        return jax.vmap(per_cloud)(c.cloud, c.query, c.R, c.t)

    with jax.default_matmul_precision("highest"):  # rounding, not TF32, on GPUs
        return jax.lax.map(per_instance, clouds)


def equivariance_errors(model: Model, clouds: Clouds) -> dict:
    """Summary statistics of the equivariance error over the clouds of `make_clouds`.

    Returns:
      {pose: {"n_clouds": int, "spread_mean": float, kind: {"desc_l2_mean", "desc_l2_median",
       "desc_l2_max", "occ_abs_mean", "occ_abs_max", "z_rel_mean", "z_rel_max"} or None}}.
    """
    e = jax.tree_util.tree_map(np.asarray, _errors_jit(model.params, model.net_cfg, clouds))
    out = {}
    for p_idx, pose in enumerate(POSES):
        ok = clouds.valid[:, p_idx]
        entry = {"n_clouds": int(ok.sum()),
                 "spread_mean": float(e["spread"][ok, p_idx].mean()) if ok.any() else None}
        for r_idx, kind in enumerate(ROTATIONS):
            if not ok.any():
                entry[kind] = None
                continue
            d = e["desc_l2"][ok, p_idx, r_idx]
            o = e["occ_abs"][ok, p_idx, r_idx]
            z = e["z_rel"][ok, p_idx, r_idx]
            entry[kind] = {"desc_l2_mean": float(d.mean()), "desc_l2_median": float(np.median(d)),
                           "desc_l2_max": float(d.max()), "occ_abs_mean": float(o.mean()),
                           "occ_abs_max": float(o.max()), "z_rel_mean": float(z.mean()),
                           "z_rel_max": float(z.max())}
        out[pose] = entry
    return out


# ---------------------------------------------------------------------------------------------
# (a) IoU, the run, outputs
# ---------------------------------------------------------------------------------------------


def eval_train_config(base: train.TrainConfig, model: Model,
                      cfg: EquivarianceConfig) -> train.TrainConfig:
    """`base` (the first model's training config: clouds, family, precision) with this model's
    network and the run's evaluation settings: every model sees the same instances and clouds."""
    over = {"eval_instances_per_category": cfg.instances, "seed": cfg.seed,
            "categories": shapes.CATEGORIES}
    if cfg.eval_grid is not None:
        over["eval_grid"] = cfg.eval_grid
    return dataclasses.replace(base, net=model.net_cfg, **over)


def run(cfg: EquivarianceConfig) -> dict:
    """Measures every model; writes equivariance.{json,md,png}; returns the JSON payload."""
    models = [load_model(name, folder) for name, folder in cfg.weights]
    base = models[0].train_cfg
    scfg = train_eval.eval_sample_config(base.sample)
    t0 = time.perf_counter()
    clouds = make_clouds(cfg, scfg, base.family)
    t_clouds = time.perf_counter() - t0
    results = {}
    for m in models:
        t0 = time.perf_counter()
        iou = train_eval.make_eval_fn(eval_train_config(base, m, cfg))(m.params)
        t_iou = time.perf_counter() - t0
        eq = equivariance_errors(m, clouds)
        results[m.name] = {
            "weights": m.folder, "encoder": m.net_cfg.encoder,
            "param_count": occnet.param_count(m.params),
            "param_count_encoder": occnet.param_count(m.params["encoder"]),
            "train_pose_mode": m.train_cfg.sample.pose_mode, "train_step": m.step,
            "train_batch_size": m.train_cfg.batch_size, "iou": iou, "equivariance": eq,
            "wall_s": {"iou": t_iou, "equivariance": time.perf_counter() - t0 - t_iou},
        }
        print(f"{m.name}: IoU {json.dumps({k: round(v, 3) for k, v in iou.items()})}")
    payload = {"config": dataclasses.asdict(cfg), "backend": jax.default_backend(),
               "clouds_wall_s": t_clouds,
               "eval_grid": eval_train_config(base, models[0], cfg).eval_grid, "models": results}
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown(payload)
    write_atomic(out / "equivariance.json", json.dumps(payload, indent=1))
    write_atomic(out / "equivariance.md", table)
    plot(payload, out / "equivariance.png")
    print(table)
    return payload


def _mean_iou(iou: dict, pose: str) -> float:
    vals = [iou[f"{c}/{pose}"] for c in shapes.CATEGORIES if np.isfinite(iou[f"{c}/{pose}"])]
    return float(np.mean(vals)) if vals else float("nan")


def markdown(payload: dict) -> str:
    """The IoU table and the equivariance-error table."""
    cfg = payload["config"]
    lines = [f"# Equivariance: VN encoder against a plain PointNet (seed {cfg['seed']}, "
             f"{cfg['instances']} test instances per category, {payload['backend']})", "",
             f"## Occupancy IoU (p > 0.5, {payload['eval_grid']}^3 grid)", "",
             "| model | encoder | trained on | steps | "
             + " | ".join(f"{c} {p}" for c in shapes.CATEGORIES for p in POSES)
             + " | mean upright | mean arbitrary |",
             "|---|---|---|---|" + "---|" * (2 * len(shapes.CATEGORIES) + 2)]
    for name, r in payload["models"].items():
        cells = [f"{r['iou'][f'{c}/{p}']:.3f}" for c in shapes.CATEGORIES for p in POSES]
        cells += [f"{_mean_iou(r['iou'], p):.3f}" for p in POSES]
        lines.append(f"| {name} | {r['encoder']} | {r['train_pose_mode']} | {r['train_step']} | "
                     + " | ".join(cells) + " |")
    lines += ["", f"## Equivariance error ({cfg['n_rotations']} rigid motions x "
              f"{cfg['n_query']} query points per cloud)", "",
              "Descriptor change: L2 distance of the unit descriptors (all layers) of the same "
              "point before and after moving the cloud; spread: the mean distance between the "
              "descriptors of two different points of one cloud, for scale.", "",
              "| model | test pose | rotation | descriptor change mean | median | max | spread | "
              "occupancy change mean | latent rel. error mean |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, r in payload["models"].items():
        for pose in POSES:
            e = r["equivariance"][pose]
            for kind in ROTATIONS:
                s = e[kind]
                if s is None:
                    lines.append(f"| {name} | {pose} | {kind} | no valid cloud | | | | | |")
                    continue
                lines.append(f"| {name} | {pose} | {kind} | {s['desc_l2_mean']:.2e} | "
                             f"{s['desc_l2_median']:.2e} | {s['desc_l2_max']:.2e} | "
                             f"{e['spread_mean']:.2e} | {s['occ_abs_mean']:.2e} | "
                             f"{s['z_rel_mean']:.2e} |")
    return "\n".join(lines) + "\n"


def plot(payload: dict, path: Path) -> None:
    """Two panels: mean IoU per model and test pose; descriptor change per model and rotation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(payload["models"])
    x = np.arange(len(names))
    fig, (ax_iou, ax_eq) = plt.subplots(1, 2, figsize=(10, 3.8))
    for j, pose in enumerate(POSES):
        vals = [_mean_iou(payload["models"][n]["iou"], pose) for n in names]
        ax_iou.bar(x + (j - 0.5) * 0.38, vals, 0.38, label=f"{pose} test poses")
    ax_iou.set_xticks(x, names)
    ax_iou.set_ylabel("occupancy IoU (mean of 3 categories)")
    ax_iou.set_ylim(0, 1)
    ax_iou.legend(fontsize=8)
    combos = [(p, k) for p in POSES for k in ROTATIONS]
    w = 0.8 / len(combos)
    for j, (pose, kind) in enumerate(combos):
        vals = []
        for n in names:
            s = payload["models"][n]["equivariance"][pose][kind]
            vals.append(max(s["desc_l2_mean"], 1e-9) if s is not None else np.nan)
        ax_eq.bar(x + (j - (len(combos) - 1) / 2) * w, vals, w, label=f"{pose} cloud, {kind}")
    ax_eq.set_yscale("log")
    ax_eq.set_xticks(x, names)
    ax_eq.set_ylabel("descriptor change under a rigid motion")
    ax_eq.legend(fontsize=7)
    fig.suptitle(f"VN vs PointNet encoder (seed {payload['config']['seed']})", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def weights_arg(text: str) -> tuple[str, str]:
    name, sep, folder = text.partition("=")
    if not sep or not name or not folder:
        raise argparse.ArgumentTypeError(f"expected NAME=DIR (DIR may be a shipped name: "
                                         f"{sorted(pretrained.NAMED)}), got "
                                         f"{text!r}")
    return name, folder


def parse_args(argv=None) -> EquivarianceConfig:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", nargs="+", type=weights_arg, default=[],
                   metavar="NAME=DIR", help="weights folders; 'vn' defaults to the shipped ones")
    p.add_argument("--seed", type=int, default=EquivarianceConfig.seed)
    p.add_argument("--instances", type=int, default=None)
    p.add_argument("--eval-grid", type=int, default=None)
    p.add_argument("--n-query", type=int, default=None)
    p.add_argument("--n-rotations", type=int, default=None)
    p.add_argument("--out-dir", default=EquivarianceConfig.out_dir)
    p.add_argument("--quick", action="store_true", help="tiny settings for CPU smoke tests")
    a = p.parse_args(argv)
    weights = list(a.weights)
    if "vn" not in [n for n, _ in weights]:
        weights.insert(0, ("vn", SHIPPED))
    else:  # the VN model first: it is the reference of both tables
        weights.sort(key=lambda w: w[0] != "vn")
    over = {k: v for k, v in (("instances", a.instances), ("eval_grid", a.eval_grid),
                              ("n_query", a.n_query), ("n_rotations", a.n_rotations))
            if v is not None}
    make = EquivarianceConfig.quick if a.quick else EquivarianceConfig
    try:
        return make(weights=tuple(weights), seed=a.seed, out_dir=a.out_dir, **over)
    except ValueError as e:
        p.error(str(e))


def main(argv=None) -> dict:
    return run(parse_args(argv))


if __name__ == "__main__":
    main()
