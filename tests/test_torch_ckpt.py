"""Loading the reference's PyTorch VN-OccNet checkpoints without PyTorch (ndfjax.torch_ckpt).

The fixtures in tests/data/ were written by PyTorch 2.13 running the ORIGINAL ndf_robot model
code (scripts/make_torch_fixture.py; see its docstring for the narrower widths): a state dict
saved by torch.save in both file formats, and the reference network's latent, occupancy and
'all'-layer descriptors for a fixed cloud and query points. These tests need no torch.
"""

import io
import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

import ndfjax
from ndfjax import occnet, torch_ckpt

DATA = Path(__file__).resolve().parent / "data"
PTH = DATA / "vnoccnet_tiny.pth"
PTH_LEGACY = DATA / "vnoccnet_tiny_legacy.pth"
# float32 on both sides (eps 6e-8) through ~15 layers whose channel sums reorder differently in
# the two frameworks: agreement is ~1e-6 (measured), a wrong mapping differs by ~0.1.
_TOL = 1e-5


@pytest.fixture(scope="module")
def ref():
    return np.load(DATA / "vnoccnet_tiny.npz")


@pytest.fixture(scope="module")
def loaded():
    return ndfjax.load_torch_checkpoint(PTH)


def test_fixtures_are_small():
    assert sum(p.stat().st_size for p in DATA.iterdir()) < 1 << 20


def test_config_inferred_from_shapes(ref, loaded):
    cfg, params = loaded
    meta = json.loads(str(ref["meta"]))
    assert cfg.latent_dim == meta["latent"] and cfg.hidden_dim == meta["hidden"]
    assert (cfg.n_encoder_blocks, cfg.n_decoder_blocks) == (5, 5)  # hard-coded in the reference
    assert cfg.decoder_hidden == meta["latent"]  # VNNOccNet: decoder hidden_size = latent_dim
    assert (cfg.k, cfg.scale) == (20, 10.0)
    assert occnet.param_count(params) == sum(
        a.size for a in torch_ckpt.read_state_dict(PTH).values())


def test_outputs_match_pytorch(ref, loaded):
    cfg, params = loaded
    latent = torch_ckpt.encode_with_center(params, cfg, ref["cloud_sub_world"],
                                           ref["center_world"])
    z_ref = ref["latent_z"]
    np.testing.assert_allclose(np.asarray(latent.z), z_ref, atol=_TOL * np.abs(z_ref).max())
    occ = occnet.occupancy_batch(params, cfg, latent, ref["query_world"])
    np.testing.assert_allclose(np.asarray(occ), ref["occupancy"], atol=_TOL)
    desc = occnet.point_descriptor_batch(params, cfg, latent, ref["query_world"])
    np.testing.assert_allclose(np.asarray(desc), ref["descriptors"], atol=_TOL)
    # The fixture is informative: occupancy varies across the queries.
    assert np.ptp(ref["occupancy"]) > 100 * _TOL


def test_centring_convention_matters(ref, loaded):
    """occnet.encode centres on the subset's own mean; the reference on the full cloud's."""
    cfg, params = loaded
    latent = occnet.encode(params, cfg, ref["cloud_sub_world"])
    desc = occnet.point_descriptor_batch(params, cfg, latent, ref["query_world"])
    assert np.abs(np.asarray(desc) - ref["descriptors"]).max() > 100 * _TOL
    # Encoding the full cloud: its own mean IS the reference's centre.
    full = occnet.encode(params, cfg, ref["cloud_full_world"])
    np.testing.assert_allclose(np.asarray(full.center_world), ref["center_world"], atol=1e-7)


def test_legacy_format_gives_the_same_parameters(loaded):
    _, params = loaded
    _, params_legacy = torch_ckpt.load_torch_checkpoint(PTH_LEGACY)
    flat = ndfjax.checkpoint.flatten_tree(params)
    flat_legacy = ndfjax.checkpoint.flatten_tree(params_legacy)
    assert flat.keys() == flat_legacy.keys()
    for k in flat:
        np.testing.assert_array_equal(flat[k], flat_legacy[k])


def test_dtypes_and_layouts():
    """Views, strides, offsets, a scalar, float64/16, bfloat16 and int64 read exactly."""
    got = torch_ckpt.read_state_dict(DATA / "torch_tensor_zoo.pth")
    want = np.load(DATA / "torch_tensor_zoo.npz")
    assert set(got) == set(want.files)
    for k in want.files:
        assert got[k].shape == want[k].shape, k
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_junk_file(tmp_path):
    junk = tmp_path / "weights.pth"
    junk.write_bytes(b"this is not a checkpoint\x00\x01" * 10)
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="not a PyTorch checkpoint"):
        torch_ckpt.load_torch_checkpoint(junk)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        torch_ckpt.load_torch_checkpoint(tmp_path / "missing.pth")


def test_truncated_file(tmp_path):
    cut = tmp_path / "cut.pth"
    cut.write_bytes(PTH.read_bytes()[: PTH.stat().st_size // 2])
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="damaged or truncated"):
        torch_ckpt.load_torch_checkpoint(cut)
    cut.write_bytes(PTH_LEGACY.read_bytes()[:5000])
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="damaged or truncated"):
        torch_ckpt.load_torch_checkpoint(cut)


def _zip_with_pickle(path: Path, payload: bytes) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", payload)


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_foreign_globals_are_refused(tmp_path, capsys):
    bad = tmp_path / "evil.pth"
    _zip_with_pickle(bad, pickle.dumps({"w": _Evil()}, protocol=2))
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="refusing"):
        torch_ckpt.load_torch_checkpoint(bad)
    assert "must never run" not in capsys.readouterr().out


def test_a_pickle_cannot_alter_the_loader(tmp_path, loaded):
    """BUILD on an allowed global (here: replacing the tensor rebuilder's defaults) touches only
    that load's own copy, never the loader's functions; the next load is unaffected."""
    defaults = torch_ckpt._rebuild_tensor.__defaults__
    payload = (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n"  # GLOBAL
               b"N}X\x0c\x00\x00\x00__defaults__(K\x01ts\x86b.")  # (None, {...}) BUILD STOP
    bad = tmp_path / "tamper.pth"
    _zip_with_pickle(bad, payload)
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="not a state dict"):
        torch_ckpt.load_torch_checkpoint(bad)
    assert torch_ckpt._rebuild_tensor.__defaults__ == defaults
    _, params = torch_ckpt.load_torch_checkpoint(PTH)
    np.testing.assert_array_equal(params["decoder"]["fc_out"]["W"],
                                  loaded[1]["decoder"]["fc_out"]["W"])


def test_not_a_state_dict(tmp_path):
    other = tmp_path / "other.pth"
    _zip_with_pickle(other, pickle.dumps({"epoch": 3, "lr": 0.1}, protocol=2))
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="not tensors"):
        torch_ckpt.load_torch_checkpoint(other)
    no_pkl = tmp_path / "nopkl.pth"
    with zipfile.ZipFile(no_pkl, "w") as zf:
        zf.writestr("a/readme.txt", "hello")
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="without a top-level data.pkl"):
        torch_ckpt.load_torch_checkpoint(no_pkl)


def test_wrong_network(tmp_path):
    state = torch_ckpt.read_state_dict(PTH)
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="not a VN-OccNet"):
        torch_ckpt.state_dict_to_params({"fc.weight": np.zeros((2, 2), np.float32)}, "x.pth")
    dgcnn = {**state, "encoder.conv1.map_to_feat.weight": np.zeros((64, 2), np.float32)}
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="DGCNN"):
        torch_ckpt.state_dict_to_params(dgcnn, "x.pth")
    missing = {k: v for k, v in state.items() if k != "decoder.block2.fc_1.weight"}
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="decoder.block2.fc_1.weight"):
        torch_ckpt.state_dict_to_params(missing, "x.pth")
    bad_shape = {**state, "decoder.z_in.map_to_feat.weight": np.zeros((3, 3), np.float32)}
    with pytest.raises(torch_ckpt.TorchCheckpointError, match="z_in"):
        torch_ckpt.state_dict_to_params(bad_shape, "x.pth")


def test_data_parallel_prefix(loaded):
    state = torch_ckpt.read_state_dict(PTH)
    _, params = torch_ckpt.state_dict_to_params({f"module.{k}": v for k, v in state.items()})
    np.testing.assert_array_equal(params["encoder"]["fc_c"]["W"], loaded[1]["encoder"]["fc_c"]["W"])


def test_wrapped_state_dict_is_unwrapped(tmp_path, loaded):
    """A training checkpoint {'model_state_dict': ..., 'epoch': ...} loads too."""
    with zipfile.ZipFile(PTH) as src, zipfile.ZipFile(tmp_path / "w.pth", "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name.endswith("/data.pkl"):
                # Wrap the pickled state dict: {'epoch': 1, 'model_state_dict': <original>}.
                buf = io.BytesIO()
                buf.write(b"\x80\x02}(X\x05\x00\x00\x00epochK\x01X\x10\x00\x00\x00"
                          b"model_state_dict")
                buf.write(data[2:-1])  # the original pickle without PROTO and STOP
                buf.write(b"u.")
                data = buf.getvalue()
            dst.writestr(name, data)
    _, params = torch_ckpt.load_torch_checkpoint(tmp_path / "w.pth")
    np.testing.assert_array_equal(params["decoder"]["fc_out"]["W"],
                                  loaded[1]["decoder"]["fc_out"]["W"])
