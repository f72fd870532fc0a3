"""Point transfer at scale: keypoint errors over many instance pairs, upright and arbitrary poses.

    python -m experiments.point_transfer_stats [--seed 1] [--n-pairs 100] [--n-sources 10]
        [--categories mug,bowl,bottle] [--poses upright,arbitrary] [--out-dir results]
        [--chunk 10] [--n-starts 4] [--n-iters 100] [--n-rays-per-cam 1024] [--weights DIR]
        [--random-weights] [--tag SUFFIX] [--from-json results/point_transfer_stats.json.gz]

For each category, pair i couples source instance i mod n_sources from the training split
(`split_seeds("train", n_sources, start=seed * n_sources)`, upright at a random yaw: a
demonstration) with target instance i of the test split (`split_seeds("test", n_pairs,
start=seed * n_pairs)`, a different one for every pair), observed once
upright and once in an arbitrary pose (a rotation uniform on SO(3), held above the table;
`ndfjax.data.sample_pose`). Both are seen as partial clouds of the four scene cameras, ray cast
(`experiments.point_transfer.observe`, 1000 points, 0.2 m crop, as the policy's cloud). Every
keypoint of the category (`experiments.point_transfer.KEYPOINTS`) is transferred from the source
to the target cloud by minimising the point-descriptor energy (`transfer_point`), and its error is
the distance to the target's true keypoint, known from the procedural parameters
(`ndfjax.shapes.semantic_frames`).

Seeds: the transfer settings (`TransferConfig`) were chosen on seed 0 (development); the committed
numbers come from seed 1, on which nothing was tuned. Everything is batched: `--chunk` pairs at a
time through one jitted observe/encode and one jitted transfer (vmapped over pairs and keypoints).

Writes (atomically) into --out-dir: point_transfer_stats.json (config, summary, timings, every
pair's numbers), point_transfer_stats.md (the table; arbitrary poses also split by whether the
target's axis points up or down) and point_transfer_hist_<category>.png (a histogram panel per
keypoint, upright and arbitrary overlaid). `--from-json` rewrites those from a saved JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.evaluation import read_results, write_atomic
from experiments import point_transfer as pt
from ndfjax import occnet, shapes

POSES = ("upright", "arbitrary")
THRESHOLDS_M = (0.01, 0.02)


@dataclasses.dataclass(frozen=True)
class StatsConfig:
    """Settings of one run (see the module docstring).

    Attributes:
      out_dir: folder for the JSON, Markdown and PNG outputs.
      seed: 1 for reported numbers; 0 is the development seed the settings were tuned on.
      n_pairs: source/target pairs per category (each a different test instance).
      n_sources: source (demonstration) instances per category; pair i uses source
        i mod n_sources (10, as the policy's 10 demonstrations; n_pairs for all-distinct pairs).
      categories: comma-separated subset of mug,bowl,bottle.
      poses: comma-separated subset of upright,arbitrary (the target's pose).
      chunk: pairs per jitted batch (memory: about 0.1 GB per pair while encoding).
      n_rays_per_cam: random pixels ray cast per camera (the cloud's 1000 points are drawn from
        the hits; fewer rays draw them from fewer hits, same distribution, less time).
      n_starts, n_iters: `TransferConfig` overrides (the rest of it is its defaults).
      weights: folder of trained weights; None: the shipped ones.
      random_weights: use an untrained network (a control: errors should be large).
      tag: suffix of the output names (point_transfer_stats<tag>.json, ...); "" by default.
      from_json: a saved run's JSON: only rewrite its summary, table and histograms into
        out_dir (e.g. after a change to the summary), computing nothing.
    """

    out_dir: str = "results"
    seed: int = 1
    n_pairs: int = 100
    n_sources: int = 10
    categories: str = "mug,bowl,bottle"
    poses: str = "upright,arbitrary"
    chunk: int = 10
    n_starts: int = pt.TransferConfig.n_starts
    n_iters: int = pt.TransferConfig.n_iters
    n_rays_per_cam: int = 1024
    weights: str | None = None
    random_weights: bool = False
    tag: str = ""
    from_json: str | None = None

    def category_list(self) -> list[str]:
        cats = [c for c in self.categories.split(",") if c]
        bad = [c for c in cats if c not in shapes.CATEGORIES]
        if bad or not cats:
            raise ValueError(
                f"--categories {self.categories!r}: use names from {shapes.CATEGORIES}"
            )
        return cats

    def pose_list(self) -> list[str]:
        poses = [p for p in self.poses.split(",") if p]
        if not poses or any(p not in POSES for p in poses):
            raise ValueError(f"--poses {self.poses!r}: use names from {POSES}")
        return poses

    def cloud_config(self):
        return dataclasses.replace(pt.OBSERVE_CLOUD, n_rays_per_cam=self.n_rays_per_cam)

    def transfer_config(self) -> pt.TransferConfig:
        return pt.TransferConfig(n_starts=self.n_starts, n_iters=self.n_iters)


# What each key is for; keys come from (seed, category, use, index) alone, so a pair's numbers do
# not depend on --chunk.
_KEY_USES = ("source_view", "upright_view", "arbitrary_view", "upright_transfer",
             "arbitrary_transfer")


def _keys(seed: int, category: str, use: str, idx: np.ndarray) -> jax.Array:
    """(B,) keys for one use (`_KEY_USES`) and the given source or pair indices."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), shapes.CATEGORIES.index(category))
    base = jax.random.fold_in(base, _KEY_USES.index(use))
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(idx, jnp.int32))


def _chunks(n: int, chunk: int):
    """(real indices, indices padded to `chunk` by repeating the last) for range(n)."""
    for lo in range(0, n, chunk):
        idx = np.arange(lo, min(lo + chunk, n))
        yield idx, np.concatenate([idx, np.full(chunk - len(idx), idx[-1])])


def make_batched_fns(net_cfg: occnet.OccNetConfig, tcfg: pt.TransferConfig, cloud_cfg):
    """The two jitted stages: observe+encode a batch of objects, transfer a batch of pairs."""

    def observe_encode(params, keys, shape_params, mode):
        T, cloud, n_valid = jax.vmap(lambda k, p: pt.observe(k, p, mode, cloud_cfg))(
            keys, shape_params
        )
        latent = jax.vmap(lambda c: occnet.encode_unchecked(params, net_cfg, c))(cloud)
        return T, cloud, n_valid, latent

    def transfer(params, latent_src, x_ref, latent_tgt, cloud_tgt, x_true, keys):
        return jax.vmap(
            lambda ls, x, lt, c, xt, k: pt.transfer_keypoints(
                params, net_cfg, ls, x, lt, c, xt, k, tcfg
            )
        )(latent_src, x_ref, latent_tgt, cloud_tgt, x_true, keys)

    return jax.jit(observe_encode, static_argnums=3), jax.jit(transfer)


def _timed(timings: dict, name: str, fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
    return out


def _record(category, i, pose, seeds, n_valid, T_tgt, names, res, x_ref, x_true, params_tgt):
    rec = {
        "category": category, "pair": int(i), "pose": pose,
        "src_seed": seeds[0], "tgt_seed": seeds[1],
        "n_valid_src": int(n_valid[0]), "n_valid_tgt": int(n_valid[1]),
        "T_world_tgt": T_tgt.tolist(), "keypoints": {},
    }
    for k, name in enumerate(names):
        x = np.asarray(res.x[k], np.float64)
        rec["keypoints"][name] = {
            "error_m": pt.keypoint_error_m(params_tgt, name, T_tgt, x),
            "energy": float(res.energy[k]),
            "energy_at_true": float(res.energy_at_true[k]),
            "x_transfer_world": x.tolist(),
            "x_true_world": x_true[k].tolist(),
            "x_ref_world": x_ref[k].tolist(),
        }
    return rec


def _observe_sources(cfg, category, src_params, params, observe_encode, timings):
    """Upright source (demonstration) views: T (S, 4, 4), n_valid (S,), latents, x_ref (S, K, 3)."""
    Ts, ns, lats = [], [], []
    for idx, pad in _chunks(len(src_params), cfg.chunk):
        keys = _keys(cfg.seed, category, "source_view", pad)
        P = shapes.stack_params([src_params[i] for i in pad])
        T, _, n_valid, lat = _timed(
            timings, "observe_encode_s", observe_encode, params, keys, P, "upright"
        )
        m = len(idx)
        Ts.append(np.asarray(T, np.float64)[:m])
        ns.append(np.asarray(n_valid)[:m])
        lats.append(jax.tree_util.tree_map(lambda a, m=m: a[:m], lat))
    T_src = np.concatenate(Ts)
    lat_src = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *lats)
    x_ref = np.stack([pt.keypoints_world(p, T) for p, T in zip(src_params, T_src, strict=True)])
    return T_src, np.concatenate(ns), lat_src, x_ref


def run_category(cfg: StatsConfig, category: str, params, fns, timings) -> list[dict]:
    """Every pair's record for one category (each requested target pose)."""
    from tqdm import tqdm

    observe_encode, transfer = fns
    names = pt.KEYPOINTS[category]
    n, n_src = cfg.n_pairs, cfg.n_sources
    src_seeds = shapes.split_seeds("train", n_src, start=cfg.seed * n_src)
    tgt_seeds = shapes.split_seeds("test", n, start=cfg.seed * n)
    src_params = [shapes.sample_params(category, s) for s in src_seeds]
    tgt_params = [shapes.sample_params(category, s) for s in tgt_seeds]
    _, n_valid_src, lat_src_all, x_ref_all = _observe_sources(
        cfg, category, src_params, params, observe_encode, timings
    )
    records = []
    for idx, pad in tqdm(list(_chunks(n, cfg.chunk)), desc=category):
        src = pad % n_src  # pair i's source: source i mod n_sources
        lat_src = jax.tree_util.tree_map(lambda a, s=src: a[s], lat_src_all)
        x_ref = x_ref_all[src]
        P_tgt = shapes.stack_params([tgt_params[i] for i in pad])
        for pose in cfg.pose_list():
            T_tgt, cloud, n_tgt, lat_tgt = _timed(
                timings, "observe_encode_s", observe_encode, params,
                _keys(cfg.seed, category, f"{pose}_view", pad), P_tgt, pose,
            )
            T_tgt = np.asarray(T_tgt, np.float64)
            x_true = np.stack(
                [pt.keypoints_world(tgt_params[i], T_tgt[j]) for j, i in enumerate(pad)]
            )
            keys = _keys(cfg.seed, category, f"{pose}_transfer", pad)
            res = _timed(
                timings, "transfer_s", transfer, params, lat_src,
                jnp.asarray(x_ref, jnp.float32), lat_tgt, cloud,
                jnp.asarray(x_true, jnp.float32), keys,
            )
            res = jax.tree_util.tree_map(np.asarray, res)
            for j, i in enumerate(idx):
                res_j = jax.tree_util.tree_map(lambda a, j=j: a[j], res)
                records.append(_record(
                    category, i, pose, (src_seeds[src[j]], tgt_seeds[i]),
                    (n_valid_src[src[j]], n_tgt[j]), T_tgt[j], names, res_j, x_ref[j],
                    x_true[j], tgt_params[i],
                ))
    return records


def _row(category: str, name: str, label: str, sel: list[dict]) -> dict:
    """Statistics of one keypoint over the selected records whose clouds were both seen."""
    seen = [r for r in sel if r["n_valid_src"] > 0 and r["n_valid_tgt"] > 0]
    kps = [r["keypoints"][name] for r in seen]
    err = np.array([k["error_m"] for k in kps])
    row = {"category": category, "keypoint": name, "pose": label, "n": len(seen),
           "n_unseen": len(sel) - len(seen)}
    if len(err):
        row.update(
            median_m=float(np.median(err)), mean_m=float(np.mean(err)),
            p90_m=float(np.percentile(err, 90)),
            **{f"within_{int(t * 100)}cm": float(np.mean(err <= t)) for t in THRESHOLDS_M},
            # Energy at the true point below the found point's: the optimiser missed it.
            true_lower=float(np.mean([k["energy_at_true"] < k["energy"] for k in kps])),
        )
    return row


def axis_up(record: dict) -> bool:
    """Whether the target's object z axis (its up, from base to top) points above horizontal."""
    return record["T_world_tgt"][2][2] > 0.0


def summarise(records: list[dict]) -> list[dict]:
    """One row per (category, keypoint, pose), and the arbitrary poses split by `axis_up`."""
    rows = []
    cats = sorted({r["category"] for r in records}, key=shapes.CATEGORIES.index)
    for cat in cats:
        for name in pt.KEYPOINTS[cat]:
            for pose in POSES:
                sel = [r for r in records if r["category"] == cat and r["pose"] == pose]
                if sel:
                    rows.append(_row(cat, name, pose, sel))
    for cat in cats:
        for name in pt.KEYPOINTS[cat]:
            arb = [r for r in records if r["category"] == cat and r["pose"] == "arbitrary"]
            for label, up in (("arbitrary, axis up", True), ("arbitrary, axis down", False)):
                sel = [r for r in arb if axis_up(r) == up]
                if sel:
                    rows.append(_row(cat, name, label, sel))
    return rows


def markdown_table(rows: list[dict], cfg: StatsConfig, which: str) -> str:
    lines = [
        f"# Point transfer: keypoint error (seed {cfg.seed}, {which} weights)",
        "",
        f"Command: `python -m experiments.point_transfer_stats --seed {cfg.seed} "
        f"--n-pairs {cfg.n_pairs} --n-sources {cfg.n_sources} --n-starts {cfg.n_starts} "
        f"--n-iters {cfg.n_iters} --n-rays-per-cam {cfg.n_rays_per_cam}`. Source (demonstration) "
        "instances: training split, upright; targets: test split, a different instance per pair. "
        "Errors in cm; the bowl's rim error is to the rim circle (the bowl is symmetric).",
        "",
        "Last column: fraction of pairs whose true point has a lower energy than the "
        "transferred one (the optimiser missed it; otherwise the descriptors prefer the wrong "
        "point).",
        "",
        "| category | keypoint | target pose | pairs | median | mean | 90th pct | <= 1 cm "
        "| <= 2 cm | E(true) < E(found) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    header_at = len(lines) - 2
    split_done = False
    for r in rows:
        if r["pose"].startswith("arbitrary, ") and not split_done:
            split_done = True
            lines += [
                "",
                "Arbitrary target poses split by the direction of the target's axis (base to "
                "top): above or below horizontal.",
                "",
                *lines[header_at : header_at + 2],
            ]
        if r["n"] == 0:
            lines.append(f"| {r['category']} | {r['keypoint']} | {r['pose']} | 0 | - | - | - | - "
                         "| - | - |")
            continue
        lines.append(
            f"| {r['category']} | {r['keypoint']} | {r['pose']} | {r['n']} | "
            f"{r['median_m'] * 100:.2f} | {r['mean_m'] * 100:.2f} | {r['p90_m'] * 100:.2f} | "
            f"{r['within_1cm']:.2f} | {r['within_2cm']:.2f} | {r['true_lower']:.2f} |"
        )
    unseen = sum(r["n_unseen"] for r in rows)
    if unseen:
        lines += ["", f"Rows exclude {unseen} (pair, keypoint) cases whose cloud nobody saw."]
    return "\n".join(lines) + "\n"


def plot_histograms(records: list[dict], category: str, path: Path, which: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = pt.KEYPOINTS[category]
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.2), squeeze=False)
    bins = np.linspace(0.0, 10.0, 41)  # cm; larger errors go in the last bin
    for ax, name in zip(axes[0], names, strict=True):
        for pose, colour in zip(POSES, ("tab:blue", "tab:orange"), strict=True):
            err = [100 * r["keypoints"][name]["error_m"] for r in records
                   if r["category"] == category and r["pose"] == pose and r["n_valid_tgt"] > 0]
            if err:
                ax.hist(np.clip(err, 0, bins[-1]), bins=bins, alpha=0.55, color=colour,
                        label=f"{pose} (median {np.median(err):.1f} cm)")
        ax.set_title(f"{category}: {name}")
        ax.set_xlabel("transfer error (cm, last bin: >= 10)")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("pairs")
    fig.suptitle(f"point transfer error, {category} ({which} weights)", fontsize=10)
    fig.tight_layout()
    pt.save_figure(fig, path)


def run(
    cfg: StatsConfig,
    net_cfg: occnet.OccNetConfig,
    params: dict,
    which: str,
    cloud_cfg=None,
    transfer_cfg: pt.TransferConfig | None = None,
) -> dict:
    """Runs every category and writes the outputs; returns the JSON payload.

    Args:
      cfg: the run's settings.
      net_cfg, params: the network; which: "trained" or "random" (for the titles).
      cloud_cfg: partial-cloud settings; default `cfg.cloud_config()`.
      transfer_cfg: transfer settings; default `cfg.transfer_config()`.
    """
    cats, _ = cfg.category_list(), cfg.pose_list()
    if min(cfg.n_pairs, cfg.n_sources, cfg.chunk) < 1:
        raise ValueError(
            f"--n-pairs, --n-sources and --chunk must be >= 1, got {cfg.n_pairs}, "
            f"{cfg.n_sources}, {cfg.chunk}"
        )
    cloud_cfg = cfg.cloud_config() if cloud_cfg is None else cloud_cfg
    tcfg = cfg.transfer_config() if transfer_cfg is None else transfer_cfg
    fns = make_batched_fns(net_cfg, tcfg, cloud_cfg)
    timings = {"observe_encode_s": 0.0, "transfer_s": 0.0}
    t_start = time.perf_counter()
    records = []
    for cat in cats:
        records += run_category(cfg, cat, params, fns, timings)
    timings["total_s"] = time.perf_counter() - t_start
    payload = {
        "config": dataclasses.asdict(cfg), "cloud": dataclasses.asdict(cloud_cfg),
        "transfer": dataclasses.asdict(tcfg), "weights": which, "timings": timings,
        "jax": jax.__version__, "records": records,
    }
    write_outputs(cfg, payload)
    print(json.dumps(timings))
    return payload


def write_outputs(cfg: StatsConfig, payload: dict) -> None:
    """Summary, histograms, JSON and Markdown of a run's payload (records), written atomically."""
    records, which = payload["records"], payload["weights"]
    payload["summary"] = summarise(records)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload["pngs"] = []
    for cat in sorted({r["category"] for r in records}, key=shapes.CATEGORIES.index):
        png = out / f"point_transfer_hist_{cat}{cfg.tag}.png"
        plot_histograms(records, cat, png, which)
        payload["pngs"].append(str(png))
    table = markdown_table(payload["summary"], cfg, which)
    stem = f"point_transfer_stats{cfg.tag}"
    write_atomic(out / f"{stem}.json", json.dumps(payload, indent=1))
    write_atomic(out / f"{stem}.md", table)
    print(table)


def rewrite_from_json(path: str, out_dir: str | None = None) -> dict:
    """Re-derives the summary, table and histograms of a saved run (no recomputation); the
    JSON plain or gzip-compressed (the committed one is `results/point_transfer_stats.json.gz`)."""
    payload = read_results(path)
    fields = {f.name for f in dataclasses.fields(StatsConfig)}
    saved = {k: v for k, v in payload["config"].items() if k in fields}
    cfg = StatsConfig(**{**saved, "out_dir": out_dir or saved["out_dir"], "from_json": None})
    write_outputs(cfg, payload)
    return payload


def main(cfg: StatsConfig) -> dict:
    if cfg.from_json:
        return rewrite_from_json(cfg.from_json, cfg.out_dir)
    net_cfg, params, which = pt.load_network(cfg.weights, cfg.random_weights, cfg.seed)
    return run(cfg, net_cfg, params, which)


def parse_args(argv=None) -> StatsConfig:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = StatsConfig()
    for f in dataclasses.fields(StatsConfig):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        if isinstance(default, bool):
            p.add_argument(flag, action="store_true")
        else:
            p.add_argument(flag, type=str if default is None else type(default), default=default)
    return StatsConfig(**vars(p.parse_args(argv)))


if __name__ == "__main__":
    main(parse_args())
