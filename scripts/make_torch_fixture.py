"""Writes the PyTorch fixture of tests/test_torch_ckpt.py: a reference VN-OccNet state dict.

Needs PyTorch and NumPy (NOT ndfjax, NOT a project dependency: use a separate environment) and
the reference model code in <shared>/anchor/ndf_model (ndf_robot's VNNOccNet, MIT licence):

    python3.11 -m venv /tmp/torchvenv && /tmp/torchvenv/bin/pip install torch numpy
    /tmp/torchvenv/bin/python scripts/make_torch_fixture.py --out tests/data

It instantiates the original `VNNOccNet(latent_dim=L, model_type='pointnet', return_features=True,
sigmoid=True)` with random weights, saves its state dict with `torch.save` (zip format, and a copy
in the legacy format), plus a small dict of tensors of other dtypes and layouts
(torch_tensor_zoo.pth / .npz) for the reader, and records, for a fixed cloud and query points,
the reference's latent, occupancy and 'all'-layer descriptors in an .npz. The cloud follows the
reference's convention: the full cloud is centred on its own mean, then a random subset is fed
to the encoder.

Size. The reference encoder's first two layers are hard-coded to 128 channels (conv_pos 3 -> 128,
fc_pos 128 -> 2 hidden_dim); to keep the fixture small (< 1 MiB) the default run builds the
encoder (the same class) at hidden_dim=`--hidden` and replaces those two layers by the same
classes at width `--hidden`, so every module, name and code path is the reference's, only
narrower. `--hidden 128 --latent 256` gives the
unmodified published architecture (7 MB; do not commit it).

Weights. Every parameter is redrawn uniform in +-1/sqrt(fan_in) (the reference zero-initialises
each block's fc_1, which would hide a wrong mapping of those layers), and fc_c is rescaled so the
latent vectors have mean length ~1 (at plain init they are ~1e-4 and the decoder barely sees the
encoder).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def _import_reference(anchor: Path):
    sys.path.insert(0, str(anchor))
    from ndf_model import layers_equi  # noqa: PLC0415
    from ndf_model import vnn_occupancy_net_pointnet_dgcnn as vnn  # noqa: PLC0415

    if not torch.cuda.is_available():
        # layers_equi builds its kNN index offsets on torch.device('cuda'); on a CPU-only
        # machine give that module a torch whose 'cuda' device is the CPU.
        class _CpuTorch:
            def __getattr__(self, name):
                return getattr(torch, name)

            @staticmethod
            def device(*_args, **_kwargs):
                return torch.device("cpu")

        layers_equi.torch = _CpuTorch()
    return layers_equi, vnn


def build_model(vnn, layers_equi, latent: int, hidden: int) -> torch.nn.Module:
    model = vnn.VNNOccNet(latent_dim=latent, model_type="pointnet", return_features=True,
                          sigmoid=True)
    if hidden != 128:
        model.encoder = vnn.VNN_ResnetPointnet(c_dim=latent, hidden_dim=hidden)
        model.encoder.conv_pos = layers_equi.VNLinearLeakyReLU(
            3, hidden, negative_slope=0.2, share_nonlinearity=False, use_batchnorm=False)
        model.encoder.fc_pos = layers_equi.VNLinear(hidden, 2 * hidden)
    with torch.no_grad():
        for p in model.parameters():
            bound = 1.0 / np.sqrt(p.shape[-1]) if p.dim() > 1 else 0.1
            p.uniform_(-bound, bound)
    return model.eval()


def make_cloud(rng: np.random.Generator, n_full: int) -> np.ndarray:
    """A closed cup-like surface (cylinder wall + bottom + a handle), metres, off the origin."""
    n_wall, n_bottom = n_full // 2, n_full // 4
    n_handle = n_full - n_wall - n_bottom
    th = rng.uniform(0, 2 * np.pi, n_wall)
    wall = np.stack([0.04 * np.cos(th), 0.04 * np.sin(th), rng.uniform(0, 0.1, n_wall)], 1)
    r = 0.04 * np.sqrt(rng.uniform(0, 1, n_bottom))
    ph = rng.uniform(0, 2 * np.pi, n_bottom)
    bottom = np.stack([r * np.cos(ph), r * np.sin(ph), np.zeros(n_bottom)], 1)
    a = rng.uniform(-np.pi / 2, np.pi / 2, n_handle)
    handle = np.stack([0.04 + 0.03 * np.cos(a), 0.004 * rng.standard_normal(n_handle),
                       0.05 + 0.03 * np.sin(a)], 1)
    return np.concatenate([wall, bottom, handle]) + np.array([0.3, -0.1, 0.02])


def save_tensor_zoo(out: Path) -> None:
    """Tensors of other dtypes and layouts (views, strides, a scalar) and their values."""
    base = torch.arange(12, dtype=torch.float32).reshape(3, 4)
    zoo = {
        "transposed": base.t(),  # non-contiguous: strides (1, 4)
        "strided_slice": torch.arange(10, dtype=torch.float32)[2:9:3],  # offset 2, stride 3
        "float64": torch.linspace(-1, 1, 5, dtype=torch.float64),
        "int64": torch.tensor([-3, 0, 7], dtype=torch.int64),
        "float16": torch.tensor([0.5, -2.0, 1024.0], dtype=torch.float16),
        "bfloat16": torch.tensor([1.5, -2.25, 3.0e5], dtype=torch.bfloat16),
        "scalar": torch.tensor(3.5),
    }
    path = out / "torch_tensor_zoo.pth"
    torch.save(zoo, path.with_name(path.name + ".tmp"))
    os.replace(path.with_name(path.name + ".tmp"), path)
    expect = {k: v.to(torch.float64).numpy() if v.dtype == torch.bfloat16 else v.numpy()
              for k, v in zoo.items()}
    np.savez(out / "torch_tensor_zoo.tmp.npz", **expect)
    os.replace(out / "torch_tensor_zoo.tmp.npz", out / "torch_tensor_zoo.npz")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "tests" / "data")
    ap.add_argument("--anchor", type=Path, default=REPO.parent / "shared" / "anchor",
                    help="folder holding ndf_model/ (the reference model code)")
    ap.add_argument("--latent", type=int, default=16)
    ap.add_argument("--hidden", type=int, default=16)
    ap.add_argument("--n-full", type=int, default=400, help="points of the full cloud")
    ap.add_argument("--n-sub", type=int, default=200, help="random subset the encoder sees")
    ap.add_argument("--n-query", type=int, default=64)
    ap.add_argument("--name", default="vnoccnet_tiny")
    args = ap.parse_args()

    layers_equi, vnn = _import_reference(args.anchor)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    model = build_model(vnn, layers_equi, args.latent, args.hidden)

    cloud_full = make_cloud(rng, args.n_full).astype(np.float32)  # (n_full, 3) world
    center = cloud_full.astype(np.float64).mean(0).astype(np.float32)  # the FULL cloud's mean
    cloud_sub = cloud_full[rng.permutation(args.n_full)[: args.n_sub]]  # what the encoder sees
    query = (center + rng.uniform(-0.08, 0.08, (args.n_query, 3))).astype(np.float32)

    with torch.no_grad():
        pc = torch.from_numpy(cloud_sub - center)[None]
        q = torch.from_numpy(query - center)[None]
        z = model.extract_latent({"point_cloud": pc})  # rescale so |z_c| ~ 1 on average
        gain = 1.0 / float(z.norm(dim=-1).mean())
        model.encoder.fc_c.map_to_feat.weight.mul_(gain)
        z = model.extract_latent({"point_cloud": pc})
        out = model({"point_cloud": pc, "coords": q})

    args.out.mkdir(parents=True, exist_ok=True)
    save_tensor_zoo(args.out)
    state = model.state_dict()
    for suffix, zipfile_format in (("", True), ("_legacy", False)):
        path = args.out / f"{args.name}{suffix}.pth"
        tmp = path.with_name(path.name + ".tmp")
        torch.save(state, tmp, _use_new_zipfile_serialization=zipfile_format)
        os.replace(tmp, path)
    meta = {"torch": torch.__version__, "latent": args.latent, "hidden": args.hidden,
            "conv_pos_width": int(model.encoder.conv_pos.map_to_feat.weight.shape[0]),
            "fc_c_gain": gain, "script": "scripts/make_torch_fixture.py"}
    npz = args.out / f"{args.name}.npz"
    tmp = npz.with_name(npz.name + ".tmp.npz")
    np.savez(tmp, cloud_full_world=cloud_full, cloud_sub_world=cloud_sub, center_world=center,
             query_world=query, latent_z=z[0].numpy(), occupancy=out["occ"][0].numpy(),
             descriptors=out["features"][0].numpy(), meta=np.array(json.dumps(meta)))
    os.replace(tmp, npz)
    print(json.dumps({**meta, "files": sorted(p.name for p in args.out.glob("*"))}))


if __name__ == "__main__":
    main()
