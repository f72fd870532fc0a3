"""Load the reference implementation's VN-OccNet PyTorch checkpoints, without PyTorch.

The original Neural Descriptor Fields code publishes its weights as `.pth` files written by
`torch.save(model.state_dict(), path)` for `VNNOccNet(latent_dim=256, model_type='pointnet')`.
`load_torch_checkpoint(path)` reads such a file with NumPy alone and returns
`(OccNetConfig, params)` for `occnet.encode` / `occupancy` / `point_descriptor`.

Reading. A `.pth` is either a zip archive (`<name>/data.pkl`, a pickle of the state dict, plus
one raw little-endian file per tensor storage under `<name>/data/`; PyTorch >= 1.6) or the
legacy stream (several pickles followed by the raw storages; `_use_new_zipfile_serialization=
False`). The pickle is read by a restricted unpickler that knows only what a state dict of
tensors needs (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2` /
`_rebuild_parameter` and the `torch.*Storage` type tags, all mapped to NumPy) and refuses any
other global: unpickling an arbitrary object could run arbitrary code.

Mapping. Both frameworks store a linear map as (out, in), so weights copy over unchanged:
`encoder.X.map_to_feat.weight` -> `encoder/X/W` and `map_to_dir.weight` -> `U` for the Vector
Neuron layers (the decoder's `z_in` likewise), `decoder.blockI.fc_J.weight/bias` ->
`decoder/block_I/fc_J/W/b` and `decoder.fc_in` / `fc_out` -> `W` / `b`. The sizes are inferred
from the shapes; k (20), the input scaling (10.0), the LeakyReLU slope (0.2) and the VN epsilon
(1e-6) are not stored in a state dict and are the reference's constants.

The one convention to match. The reference centres an observed cloud on the mean of the FULL
cloud, then draws the random subset (1500 points) that the encoder sees, and shifts the query
points by that same mean. `occnet.encode` centres on the mean of the cloud it is given. Both are
exact for the whole cloud; to reproduce the reference's numbers on a subset, pass the full
cloud's mean as `center_world` to `encode_with_center` (the difference matters: the encoder sees
absolute positions in its centred frame, so a shifted centre changes the latent).
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import re
import struct
import zipfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import checkpoint, occnet

# The reference's constants that a state dict does not store (VNN_ResnetPointnet k=20,
# VNNOccNet scaling=10.0, LeakyReLU slope 0.2, layers_equi EPS=1e-6).
REFERENCE_K = 20
REFERENCE_SCALE = 10.0

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # torch.serialization's MAGIC_NUMBER
_HOW_TO_RESAVE = (
    "If you have PyTorch and the model, re-save the weights alone with "
    "torch.save(model.state_dict(), 'weights.pth')."
)


class TorchCheckpointError(ValueError):
    """A file that is not a readable VN-OccNet (pointnet) state dict."""


# ---------------------------------------------------------------------------------------------
# Reading a .pth with NumPy
# ---------------------------------------------------------------------------------------------


class _StorageType:
    """Stands in for a `torch.FloatStorage`-style class: just its element dtype."""

    def __init__(self, name: str, dtype: str):
        self.name, self.dtype = name, np.dtype(dtype)


_STORAGE_DTYPES = {
    "FloatStorage": "<f4", "DoubleStorage": "<f8", "HalfStorage": "<f2",
    "BFloat16Storage": "<u2", "LongStorage": "<i8", "IntStorage": "<i4", "ShortStorage": "<i2",
    "CharStorage": "i1", "ByteStorage": "u1", "BoolStorage": "?",
}


class _LazyStorage:
    def __init__(self, key: str, stype: _StorageType, numel: int):
        self.key, self.stype, self.numel = key, stype, numel


class _LazyTensor:
    """A tensor rebuilt from its storage once all storages are known (legacy files)."""

    def __init__(self, storage: _LazyStorage, offset: int, size: tuple, stride: tuple):
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


def _rebuild_tensor(storage, storage_offset, size, stride, requires_grad=False,
                    backward_hooks=None, metadata=None):
    del requires_grad, backward_hooks, metadata  # autograd bookkeeping only
    if not isinstance(storage, _LazyStorage):
        raise pickle.UnpicklingError("a tensor whose storage is not a torch storage")
    return _LazyTensor(storage, int(storage_offset), tuple(size), tuple(stride))


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    del requires_grad, backward_hooks
    return data


def _allowed_globals() -> dict:
    """The only globals a state dict needs, as NEW objects for each unpickler: a pickle can set
    attributes on what it loads (BUILD), and must not reach objects that outlive its load."""
    return {
        ("collections", "OrderedDict"): collections.OrderedDict,  # a type: attributes frozen
        ("torch._utils", "_rebuild_tensor_v2"): lambda *a, **k: _rebuild_tensor(*a, **k),
        ("torch._utils", "_rebuild_parameter"): lambda *a, **k: _rebuild_parameter(*a, **k),
        **{("torch", name): _StorageType(name, dt) for name, dt in _STORAGE_DTYPES.items()},
    }


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: Path, storages: dict | None = None):
        super().__init__(file)
        self._source = source
        self._storages = {} if storages is None else storages  # key -> _LazyStorage
        self._globals = _allowed_globals()

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._globals[(module, name)]
        except KeyError:
            raise TorchCheckpointError(
                f"{self._source}: the pickle asks for '{module}.{name}', which a state dict of "
                "tensors never needs; refusing to load it (unpickling arbitrary objects can run "
                f"arbitrary code). A whole pickled model or a TorchScript file is not supported. "
                f"{_HOW_TO_RESAVE}"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r:.80}")
        _, stype, key, _location, numel = pid[:5]
        if not isinstance(stype, _StorageType):
            raise pickle.UnpicklingError(f"storage of unknown type {stype!r:.80}")
        if len(pid) > 5 and pid[5] is not None:
            raise TorchCheckpointError(
                f"{self._source}: uses storage views (a pre-1.0 PyTorch file); not supported. "
                f"{_HOW_TO_RESAVE}"
            )
        return self._storages.setdefault(str(key), _LazyStorage(str(key), stype, int(numel)))


def _storage_array(raw: bytes, storage: _LazyStorage, big_endian: bool) -> np.ndarray:
    dtype = storage.stype.dtype.newbyteorder(">") if big_endian else storage.stype.dtype
    need = storage.numel * dtype.itemsize
    if len(raw) < need:
        raise ValueError(f"storage {storage.key} holds {len(raw)} bytes, needs {need}")
    arr = np.frombuffer(raw, dtype, count=storage.numel)
    if storage.stype.name == "BFloat16Storage":  # bfloat16 = the high half of a float32
        return (arr.astype(np.uint32) << 16).view(np.float32)
    return arr.astype(dtype.newbyteorder("="), copy=False)


def _tensor_array(t: _LazyTensor, data: np.ndarray) -> np.ndarray:
    if any(s < 0 for s in t.size) or any(s < 0 for s in t.stride):
        raise ValueError("negative size or stride")
    last = t.offset + sum((n - 1) * s for n, s in zip(t.size, t.stride, strict=True) if n > 0)
    if min(t.size, default=1) > 0 and last >= data.size:
        raise ValueError(f"a tensor reaches element {last} of a {data.size}-element storage")
    view = np.lib.stride_tricks.as_strided(
        data[t.offset:], shape=t.size, strides=[s * data.itemsize for s in t.stride]
    )
    return np.array(view)


def _materialise(obj: Any, storage_data) -> Any:
    """Replaces every _LazyTensor in dicts / lists / tuples by a NumPy array."""
    if isinstance(obj, _LazyTensor):
        return _tensor_array(obj, storage_data(obj.storage))
    if isinstance(obj, dict):
        return {k: _materialise(v, storage_data) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialise(v, storage_data) for v in obj)
    return obj


def _read_zip(path: Path) -> Any:
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        pkls = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
        if not pkls:
            kind = "a TorchScript archive" if any(n.endswith("constants.pkl") for n in names) \
                else "a zip archive"
            raise TorchCheckpointError(
                f"{path}: is {kind} without a top-level data.pkl, not a torch.save state dict. "
                f"{_HOW_TO_RESAVE}"
            )
        prefix = pkls[0][: -len("data.pkl")]
        big_endian = (prefix + "byteorder" in names
                      and zf.read(prefix + "byteorder").strip() == b"big")
        obj = _RestrictedUnpickler(io.BytesIO(zf.read(pkls[0])), path).load()
        cache: dict[str, np.ndarray] = {}

        def storage_data(s: _LazyStorage) -> np.ndarray:
            if s.key not in cache:
                name = f"{prefix}data/{s.key}"
                if name not in names:
                    raise ValueError(f"the archive lacks the storage file {name}")
                cache[s.key] = _storage_array(zf.read(name), s, big_endian)
            return cache[s.key]

        return _materialise(obj, storage_data)


def _read_legacy(path: Path) -> Any:
    with open(path, "rb") as f:
        magic = _RestrictedUnpickler(f, path).load()
        if magic != _LEGACY_MAGIC:
            raise TorchCheckpointError(f"{path}: is a pickle but not a torch.save file.")
        _RestrictedUnpickler(f, path).load()  # protocol version
        sys_info = _RestrictedUnpickler(f, path).load()
        big_endian = isinstance(sys_info, dict) and sys_info.get("little_endian") is False
        storages: dict[str, _LazyStorage] = {}
        obj = _RestrictedUnpickler(f, path, storages).load()
        keys = _RestrictedUnpickler(f, path).load()
        data = {}
        for key in keys:
            s = storages[str(key)]
            (numel,) = struct.unpack("<q", f.read(8))
            raw = f.read(numel * s.stype.dtype.itemsize)
            data[s.key] = _storage_array(raw, _LazyStorage(s.key, s.stype, numel), big_endian)
    return _materialise(obj, lambda s: data[s.key])


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads the tensors of a `torch.save` file as NumPy arrays, without importing torch.

    Args:
      path: a `.pth` / `.pt` file holding a state dict (zip or legacy format). A dict that
        wraps the state dict under 'state_dict' / 'model_state_dict' / 'model' is unwrapped.

    Returns:
      {parameter name: array} in the file's dtypes (names as PyTorch prints them).

    Raises:
      FileNotFoundError: the file does not exist.
      TorchCheckpointError: the file is not a torch.save file, is damaged or truncated, holds
        something other than tensors, or asks the unpickler for any other Python object.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PyTorch checkpoint {path} does not exist.")
    with open(path, "rb") as f:
        head = f.read(16)
    try:
        if head.startswith(b"PK\x03\x04"):
            obj = _read_zip(path)
        elif head[:1] == b"\x80":
            obj = _read_legacy(path)
        else:
            raise TorchCheckpointError(
                f"{path}: is not a PyTorch checkpoint (neither a zip archive nor a legacy "
                f"torch.save stream; it starts with {head[:8]!r}). Pass the .pth file that "
                "torch.save(model.state_dict(), path) wrote."
            )
    except TorchCheckpointError:
        raise
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, ValueError, KeyError,
            TypeError, AttributeError, IndexError, struct.error) as e:
        raise TorchCheckpointError(
            f"{path}: cannot be read as a torch.save file, it is damaged or truncated ({e}). "
            "Download it again."
        ) from e
    if isinstance(obj, dict):
        for wrapper in ("state_dict", "model_state_dict", "model"):
            if isinstance(obj.get(wrapper), dict):
                obj = obj[wrapper]
                break
    if not isinstance(obj, dict) or not obj:
        raise TorchCheckpointError(f"{path}: holds {type(obj).__name__}, not a state dict.")
    bad = [k for k, v in obj.items() if not isinstance(v, np.ndarray)]
    if bad:
        raise TorchCheckpointError(
            f"{path}: entries {bad[:5]} are not tensors; pass a model's state_dict().")
    return {str(k): v for k, v in obj.items()}


# ---------------------------------------------------------------------------------------------
# Mapping a reference state dict onto occnet parameters
# ---------------------------------------------------------------------------------------------


def _torch_name(our_path: str) -> str:
    """'encoder/block_0/fc_0/W' -> 'encoder.block_0.fc_0.map_to_feat.weight', etc."""
    *mods, leaf = our_path.split("/")
    if mods[0] == "decoder" and re.fullmatch(r"block_\d+", mods[1]):
        mods[1] = mods[1].replace("_", "")  # the reference's decoder names blocks block0..4
    vector_neuron = mods[0] == "encoder" or mods[1] == "z_in"
    if vector_neuron:
        suffix = {"W": "map_to_feat.weight", "U": "map_to_dir.weight"}[leaf]
    else:
        suffix = {"W": "weight", "b": "bias"}[leaf]
    return ".".join([*mods, suffix])


def _count_blocks(state: dict, pattern: str) -> int:
    found = {int(m.group(1)) for k in state if (m := re.match(pattern, k))}
    return len(found)


def infer_config(state: dict[str, np.ndarray], source: str = "state dict",
                 k: int = REFERENCE_K, scale: float = REFERENCE_SCALE) -> occnet.OccNetConfig:
    """The OccNetConfig whose parameter shapes a reference VN-OccNet state dict has.

    Args:
      state: from `read_state_dict`.
      source: named in error messages.
      k: kNN neighbours (not stored in a state dict; the reference uses 20).
      scale: input scaling (not stored; the reference uses 10.0).

    Raises:
      TorchCheckpointError: the state dict is not a VNNOccNet with the pointnet encoder.
    """
    if any(key.startswith("encoder.conv1.") for key in state):
        raise TorchCheckpointError(
            f"{source}: is a VNNOccNet with the DGCNN encoder; only the pointnet encoder (the "
            "one the published NDF weights use) is supported.")
    needed = ("encoder.fc_pos.map_to_feat.weight", "encoder.fc_c.map_to_feat.weight",
              "decoder.fc_in.weight")
    missing = [key for key in needed if key not in state]
    if missing:
        some = ", ".join(sorted(state)[:4])
        raise TorchCheckpointError(
            f"{source}: is not a VN-OccNet state dict (no {missing[0]}; its first keys are "
            f"{some}). Pass the weights of ndf_robot's VNNOccNet(model_type='pointnet').")
    fc_pos = state["encoder.fc_pos.map_to_feat.weight"]  # (2h, h_pos)
    hidden = fc_pos.shape[0] // 2
    if fc_pos.shape[1] != hidden:
        raise TorchCheckpointError(
            f"{source}: the encoder's first layer has {fc_pos.shape[1]} channels but its blocks "
            f"{hidden}; ndfjax's encoder needs them equal (they are, 128, in the reference).")
    return occnet.OccNetConfig(
        hidden_dim=int(hidden),
        latent_dim=int(state["encoder.fc_c.map_to_feat.weight"].shape[0]),
        k=k,
        n_encoder_blocks=_count_blocks(state, r"encoder\.block_(\d+)\."),
        decoder_hidden=int(state["decoder.fc_in.weight"].shape[0]),
        n_decoder_blocks=_count_blocks(state, r"decoder\.block(\d+)\."),
        scale=scale,
    )


def state_dict_to_params(state: dict[str, np.ndarray], source: str = "state dict",
                         k: int = REFERENCE_K,
                         scale: float = REFERENCE_SCALE) -> tuple[occnet.OccNetConfig, dict]:
    """Maps a reference VN-OccNet state dict onto the occnet parameter pytree (float32).

    Args:
      state: {torch parameter name: array}, from `read_state_dict`; names may carry the
        'module.' prefix of a model saved from torch.nn.DataParallel.
      source: named in error messages.
      k, scale: see `infer_config`.

    Returns:
      (OccNetConfig, params).

    Raises:
      TorchCheckpointError: a parameter is missing, unexpected or of the wrong shape.
    """
    if state and all(key.startswith("module.") for key in state):  # saved from DataParallel
        state = {key[len("module."):]: value for key, value in state.items()}
    cfg = infer_config(state, source, k, scale)
    template = jax.eval_shape(lambda: occnet.init(jax.random.key(0), cfg))
    names = {our: _torch_name(our) for our in checkpoint.flatten_tree(template)}
    missing = sorted(t for t in names.values() if t not in state)
    extra = sorted(set(state) - set(names.values()))
    if missing or extra:
        raise TorchCheckpointError(
            f"{source}: does not match a pointnet VNNOccNet of latent {cfg.latent_dim}, hidden "
            f"{cfg.hidden_dim}: missing {missing[:5]}, unexpected {extra[:5]}.")
    flat = {our: np.asarray(state[t], np.float32) for our, t in names.items()}
    try:
        params = checkpoint.unflatten_like(template, flat, source=source)
    except ValueError as e:
        raise TorchCheckpointError(str(e)) from e
    return cfg, jax.tree_util.tree_map(jnp.asarray, params)


def load_torch_checkpoint(path: str | os.PathLike, k: int = REFERENCE_K,
                          scale: float = REFERENCE_SCALE) -> tuple[occnet.OccNetConfig, dict]:
    """Loads a reference (ndf_robot) VN-OccNet `.pth` state dict, without PyTorch.

    Args:
      path: the `.pth` file (e.g. the published multi-category or mug weights).
      k, scale: see `infer_config` (the reference's 20 and 10.0 by default).

    Returns:
      (OccNetConfig, params) for occnet.encode / occupancy / point_descriptor. To reproduce the
      reference on a random subset of a cloud, encode with `encode_with_center` and the full
      cloud's mean (see the module docstring).

    Raises:
      FileNotFoundError: the file does not exist.
      TorchCheckpointError: the file is not a readable pointnet VN-OccNet state dict.
    """
    state = read_state_dict(path)
    return state_dict_to_params(state, source=str(path), k=k, scale=scale)


def encode_with_center(params: dict, cfg: occnet.OccNetConfig, cloud_world,
                       center_world) -> occnet.Latent:
    """Encodes a cloud in the frame centred on a given point (the reference's convention).

    Args:
      params, cfg: the network.
      cloud_world: (N, 3) points (e.g. a random subset of the observed cloud), metres.
      center_world: (3,) the centre, e.g. the mean of the FULL observed cloud, metres.

    Returns:
      Latent whose queries are taken relative to center_world, as in the reference.
    """
    occnet.validate_cloud(cloud_world, cfg)
    center_world = jnp.asarray(center_world, jnp.asarray(cloud_world).dtype)
    x = (jnp.asarray(cloud_world) - center_world) * cfg.scale
    return occnet.Latent(z=occnet._encode_network(params, cfg, x), center_world=center_world)
