"""Data-parallel training on 4 fake CPU devices agrees with 1 device (data-parallel issue).

XLA's host device count must be set before JAX is imported, so the work runs in a subprocess
with `XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu`. In it, a tiny model
trains a few steps with the same global batch (4) on a 4-device mesh (1 example per device) and
on 1 device. What it proves:
  * the batch really is split over the 4 devices and the compiled step holds the gradient
    all-reduce;
  * the first step's loss (identical parameters and batch) agrees to _RTOL, and after 3 steps
    all but a _MAX_FRAC_OUTSIDE fraction of the parameter entries agree to _RTOL / _ATOL. They
    are not bit-identical: the 4-device run adds the per-device gradient partial sums in another
    order and float32 addition is not associative (~1e-7 relative). Adam divides by sqrt(v), so
    an entry whose gradient nearly cancels over the batch can flip sign and move by up to ~2 lr
    per step; those rare entries are bounded by what Adam can move in 3 steps.

Both tests are marked slow (run with `-m slow`). A second test runs the program with
`--coordinator-address localhost:PORT --num-processes 1 --process-id 0`, which is as much of
multi-host training as one machine can check.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

_REPO = Path(__file__).resolve().parents[1]
_RTOL = 1e-5  # float32 reduction order, see the module docstring
_ATOL = 1e-6
_LR = 1e-3
_MAX_FRAC_OUTSIDE = 0.01  # entries whose gradient cancelled, see test_four_devices_match_one_device

_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    import numpy as np
    from ndfjax import checkpoint, sharding, train

    assert len(jax.devices()) == 4, jax.devices()
    out = {}
    params = {}
    for mode in ("on", "off"):
        cfg = train.TrainConfig.tiny(batch_size=4, data_parallel=mode, lr=float(sys.argv[3]))
        mesh = sharding.make_mesh(cfg)
        state = sharding.put_replicated(train.init_state(cfg), mesh)
        bank = sharding.put_replicated(train.make_bank(cfg)[0], mesh)
        step = train.make_train_step(cfg, mesh)
        hlo = step.lower(state, bank).compile().as_text()
        out[mode + "_devices"] = int(mesh.devices.size)
        out[mode + "_all_reduce"] = "all-reduce" in hlo
        key = jax.random.fold_in(jax.random.wrap_key_data(state.key), 0)
        batch = jax.jit(lambda b: train.make_batch_in_step(cfg, b, key, mesh))(bank)
        out[mode + "_batch_shards"] = len(batch.cloud.addressable_shards)
        out[mode + "_batch_shard_rows"] = int(batch.cloud.addressable_shards[0].data.shape[0])
        losses = []
        for _ in range(3):
            state, m = step(state, bank)
            losses.append(float(m["loss"]))
        out[mode + "_losses"] = losses
        params[mode] = checkpoint.flatten_tree(state.params)
    rtol, atol = float(sys.argv[1]), float(sys.argv[2])
    on = np.concatenate([params["on"][k].ravel() for k in sorted(params["on"])])
    off = np.concatenate([params["off"][k].ravel() for k in sorted(params["off"])])
    diff = np.abs(on - off)
    out["max_abs_diff"] = float(diff.max())
    out["frac_outside_tol"] = float(np.mean(diff > atol + rtol * np.abs(off)))
    out["n_params"] = int(on.size)
    print("RESULT " + json.dumps(out))
    """
)


def _env(n_devices: int | None) -> dict:
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(_REPO) + os.pathsep + env.get("PYTHONPATH", "")
    if n_devices:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={n_devices}").strip()
    return env


@pytest.mark.slow  # two compilations of the step in a subprocess: ~2 CPU-minutes
def test_four_devices_match_one_device():
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(_RTOL), str(_ATOL), str(_LR)],
        env=_env(4), cwd=_REPO, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    out = json.loads(line[len("RESULT "):])
    print("RESULT", json.dumps(out))
    assert out["on_devices"] == 4 and out["off_devices"] == 1
    assert out["on_batch_shards"] == 4 and out["on_batch_shard_rows"] == 1
    assert out["on_all_reduce"], "no all-reduce in the 4-device step"
    # Step 1 runs on identical parameters: its loss differs only by reduction order.
    assert abs(out["on_losses"][0] - out["off_losses"][0]) <= _RTOL * abs(out["off_losses"][0])
    # Adam divides by sqrt(v): a gradient entry that cancels to ~1e-10 over the batch can change
    # sign with the reduction order, moving that entry by up to ~2 lr per step. Such entries are
    # rare; every other entry agrees to _RTOL / _ATOL, and no entry moves more than Adam allows.
    assert out["frac_outside_tol"] <= _MAX_FRAC_OUTSIDE, out
    assert out["max_abs_diff"] <= 2 * 3 * _LR * 3.0, out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_program_with_distributed_initialize_single_process(tmp_path):
    cmd = [
        sys.executable, "-m", "experiments.train_occnet", "--preset", "tiny",
        "--coordinator-address", f"localhost:{_free_port()}", "--num-processes", "1",
        "--process-id", "0", "--max-steps", "2", "--no-progress", "--no-final-eval",
        "--out", str(tmp_path / "run"),
    ]
    proc = subprocess.run(cmd, env=_env(None), cwd=_REPO, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    rec = json.loads((tmp_path / "run/ckpt/state.json").read_text())
    assert rec["step"] == 2
    start = [r for r in map(json.loads, (tmp_path / "run/train_log.jsonl").read_text().splitlines())
             if r.get("event") == "start"][0]
    assert start["processes"] == 1
