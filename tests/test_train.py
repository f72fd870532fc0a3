"""Tests of ndfjax.train and ndfjax.pretrained on a tiny network and tiny samples (CPU).

What they prove:
  * a tiny model's loss drops clearly within a few dozen steps (window means, fixed seed);
  * a checkpoint round-trips bit-exactly, and a truncated or corrupted file raises a ValueError
    naming the file;
  * resuming from a checkpoint at step k gives bit-identical parameters at step n to training
    straight through to n; a resumed run can take a new learning-rate schedule (closed form);
  * the evaluation IoU runs and lies in [0, 1];
  * exported weights load back exactly; missing and corrupted weight files raise clear errors;
  * the program's flags reach TrainConfig, and --time-budget-s stops cleanly with a checkpoint.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from ndfjax import checkpoint, pretrained, sharding, train, train_eval, train_log

# Loss-drop test: the mean loss of the last 8 of 40 steps must be below this fraction of the
# mean of the first 8 (a clear drop; measured numbers are in the report).
_DROP_RATIO = 0.85
# Parameter agreement of resume vs straight-through: bit-exact (same program, same device).
_RESUME_ATOL = 0.0


def _tiny_cfg(**kw) -> train.TrainConfig:
    return train.TrainConfig.tiny(**kw)


def _losses(cfg, n_steps):
    mesh = sharding.make_mesh(cfg)
    state = sharding.put_replicated(train.init_state(cfg), mesh)
    bank = sharding.put_replicated(train.make_bank(cfg)[0], mesh)
    step = train.make_train_step(cfg, mesh)
    losses = []
    for _ in range(n_steps):
        state, m = step(state, bank)
        losses.append(float(m["loss"]))
    return state, np.asarray(losses)


def _params_equal(a, b, atol=0.0):
    fa, fb = checkpoint.flatten_tree(a), checkpoint.flatten_tree(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_allclose(fa[k], fb[k], rtol=0, atol=atol, err_msg=k)


def test_loss_drops_on_tiny_model():
    cfg = _tiny_cfg()
    _, losses = _losses(cfg, 40)
    assert np.all(np.isfinite(losses))
    first, last = losses[:8].mean(), losses[-8:].mean()
    print(f"loss first8 {first:.4f} last8 {last:.4f}")
    assert last < _DROP_RATIO * first, (first, last, losses)


def test_bce_matches_naive_formula():
    logits = np.linspace(-8, 8, 17).astype(np.float32)
    for y in (0.0, 1.0):
        p = 1 / (1 + np.exp(-logits.astype(np.float64)))
        naive = -(y * np.log(p) + (1 - y) * np.log(1 - p))
        got = np.asarray(train.sigmoid_bce_with_logits(logits, np.full_like(logits, y)))
        np.testing.assert_allclose(got, naive, rtol=1e-5, atol=1e-6)


def test_lr_schedule_warmup_and_cosine():
    cfg = _tiny_cfg(lr=1.0, steps=100, warmup_steps=10, lr_schedule="cosine", min_lr_ratio=0.1)
    lrs = np.array([float(train.learning_rate(cfg, s)) for s in (0, 9, 10, 55, 99, 100)])
    assert lrs[0] == pytest.approx(0.1) and lrs[1] == pytest.approx(1.0)
    assert lrs[2] == pytest.approx(1.0)
    assert lrs[3] == pytest.approx(0.1 + 0.9 * 0.5, rel=1e-5)
    assert lrs[5] == pytest.approx(0.1, rel=1e-5)


def test_lr_schedule_decay_start():
    # Constant until decay_start, then the cosine over the rest, against the closed form.
    cfg = _tiny_cfg(lr=1.0, steps=100, lr_schedule="cosine", decay_start=60)
    lrs = [float(train.learning_rate(cfg, s)) for s in (0, 59, 60, 70, 80, 100)]
    want = [1.0, 1.0, 1.0, 0.5 * (1 + np.cos(np.pi * 10 / 40)), 0.5, 0.0]
    np.testing.assert_allclose(lrs, want, rtol=0, atol=1e-6)  # float32 arithmetic
    with pytest.raises(ValueError, match="decay_start"):
        _tiny_cfg(decay_start=-1)


def test_resume_with_a_new_schedule(tmp_path):
    # A run trained at a constant rate is annealed from the step it stopped at.
    cfg = _tiny_cfg(steps=8, ckpt_every=0, log_every=2, eval_every=0)
    opts = train.RunOptions(progress=False, eval_at_end=False)
    train.train(cfg, tmp_path, dataclasses.replace(opts, max_steps=4))
    anneal = dataclasses.replace(cfg, lr_schedule="cosine", decay_start=4, batch_size=2)
    train.train(anneal, tmp_path, dataclasses.replace(
        opts, resume=True, resume_overrides=("lr_schedule", "decay_start")))
    log = train_log.read_log(tmp_path / "train_log.jsonl")
    starts = [r for r in log if r.get("event") == "start"]
    assert starts[-1]["step"] == 4 and starts[-1]["config"]["lr_schedule"] == "cosine"
    assert starts[-1]["config"]["batch_size"] == cfg.batch_size  # not an override: kept
    lr_log = {r["step"]: r["lr"] for r in log if "lr" in r}
    closed = [cfg.lr * 0.5 * (1 + np.cos(np.pi * (s - 4) / 4)) for s in range(8)]
    assert lr_log[4] == pytest.approx(cfg.lr, rel=1e-6)  # before the resume: constant
    for end in (6, 8):  # a logged lr is the mean over its window of 2 steps
        assert lr_log[end] == pytest.approx(np.mean(closed[end - 2:end]), rel=1e-5)
    with pytest.raises(ValueError, match="batch_size"):
        train.RunOptions(resume_overrides=("batch_size",))


def test_program_resume_flags(tmp_path, capsys):
    from experiments import train_occnet

    args = train_occnet.parse_args(["--out", str(tmp_path), "--resume", "--lr-schedule",
                                    "cosine", "--decay-start", "100", "--batch-size", "32",
                                    "--net-hidden-dim", "64", "--steps", "200"])
    assert train_occnet.resume_overrides(args) == ("lr_schedule", "decay_start")
    err = capsys.readouterr().err
    ignored = err.split("ignored: ")[1].split(".")[0].split(", ")
    assert sorted(ignored) == ["--batch-size", "--net-hidden-dim"]


def test_checkpoint_round_trip_and_corruption(tmp_path):
    cfg = _tiny_cfg()
    state, _ = _losses(cfg, 3)
    ckpt = tmp_path / "ckpt"
    train.save_checkpoint(ckpt, state, cfg)
    loaded, cfg2 = train.load_checkpoint(ckpt)
    assert cfg2 == cfg
    _params_equal(state.params, loaded.params)
    _params_equal(state.opt_state.mu, loaded.opt_state.mu)
    _params_equal(state.opt_state.nu, loaded.opt_state.nu)
    assert int(loaded.step) == 3 and int(loaded.opt_state.count) == 3
    np.testing.assert_array_equal(np.asarray(state.key), loaded.key)
    assert loaded.key.dtype == np.uint32

    # A truncated array file is named in the error.
    rec = json.loads((ckpt / "state.json").read_text())
    mu_file = ckpt / rec["files"]["opt_state"]["file"]
    mu_file.write_bytes(mu_file.read_bytes()[:100])
    with pytest.raises(ValueError, match=mu_file.name):
        train.load_checkpoint(ckpt)
    # A truncated state.json too.
    train.save_checkpoint(ckpt, state, cfg)
    text = (ckpt / "state.json").read_text()
    (ckpt / "state.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match="state.json"):
        train.load_checkpoint(ckpt)
    # A checkpoint of another network config is rejected by structure.
    train.save_checkpoint(ckpt, state, cfg)
    rec = json.loads((ckpt / "state.json").read_text())
    rec["config"]["net"]["decoder_hidden"] += 1
    (ckpt / "state.json").write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="shape"):
        train.load_checkpoint(ckpt)


def test_resume_is_bit_identical(tmp_path):
    cfg = _tiny_cfg(steps=6, ckpt_every=0, log_every=3)
    opts = train.RunOptions(progress=False, eval_at_end=False)
    straight, _, _ = train.train(cfg, tmp_path / "a", opts)
    # 4 steps, stop (checkpoint at step 4), then resume to 6.
    train.train(cfg, tmp_path / "b", dataclasses.replace(opts, max_steps=4))
    assert json.loads((tmp_path / "b/ckpt/state.json").read_text())["step"] == 4
    resumed, _, _ = train.train(cfg, tmp_path / "b", dataclasses.replace(opts, resume=True))
    assert int(resumed.step) == int(straight.step) == 6
    _params_equal(straight.params, resumed.params, atol=_RESUME_ATOL)
    _params_equal(straight.opt_state.nu, resumed.opt_state.nu, atol=_RESUME_ATOL)
    log = train_log.read_log(tmp_path / "b/train_log.jsonl")
    assert [r["step"] for r in log if "loss" in r] == [3, 4, 6]
    assert (tmp_path / "b/curves.png").stat().st_size > 0


def test_eval_iou_in_unit_interval():
    cfg = _tiny_cfg()
    params = train.init_state(cfg).params
    ious = train_eval.make_eval_fn(cfg)(params)
    names = {f"{c}/{p}" for c in cfg.categories for p in train_eval.EVAL_POSES}
    assert set(ious) == names | {f"{n}/n" for n in names}
    for n in names:
        assert ious[f"{n}/n"] == 1, "the test instance was not seen by the cameras"
        assert 0.0 <= ious[n] <= 1.0, (n, ious[n])
    print(ious)


def test_batch_must_divide_devices():
    n = len(jax.devices())
    if n == 1:
        with pytest.raises(ValueError, match="more than one device"):
            sharding.make_mesh(_tiny_cfg(data_parallel="on"))
    else:
        with pytest.raises(ValueError, match="does not divide"):
            sharding.make_mesh(_tiny_cfg(batch_size=n + 1))


def test_export_and_load_pretrained(tmp_path):
    cfg = _tiny_cfg(steps=2, log_every=1)
    state, _, _ = train.train(cfg, tmp_path / "run",
                              train.RunOptions(progress=False, eval_at_end=False))
    out = tmp_path / "weights"
    pretrained.export_weights(tmp_path / "run/ckpt", out)
    for name in ("params.npz", "config.json", "SHA256SUMS", "train_log.jsonl", "curves.png"):
        assert (out / name).is_file(), name
    net_cfg, params = pretrained.load_pretrained(out)
    assert net_cfg == cfg.net
    _params_equal(state.params, params)
    # Corrupted parameters: named, with the retraining command.
    p = out / "params.npz"
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="params.npz") as e:
        pretrained.load_pretrained(out)
    assert "experiments.train_occnet" in str(e.value)
    # Missing file.
    p.unlink()
    with pytest.raises(FileNotFoundError, match="params.npz") as e:
        pretrained.load_pretrained(out)
    assert "experiments.train_occnet" in str(e.value)
    with pytest.raises(FileNotFoundError, match="experiments.train_occnet"):
        pretrained.load_pretrained(tmp_path / "nowhere")


def test_program_flags_and_time_budget(tmp_path):
    from experiments import train_occnet

    args = train_occnet.parse_args(
        ["--preset", "tiny", "--lr", "0.002", "--batch-size", "4", "--steps", "1000",
         "--categories", "mug,bowl", "--grad-clip-norm", "1.0", "--out", str(tmp_path)]
    )
    cfg = train_occnet.config_from_args(args)
    assert cfg.lr == 0.002 and cfg.steps == 1000 and cfg.categories == ("mug", "bowl")
    assert cfg.grad_clip_norm == 1.0 and cfg.net == train.occnet.OccNetConfig.tiny()
    # A budget far below 1000 steps stops early, cleanly, with a checkpoint.
    rc = train_occnet.main(
        ["--preset", "tiny", "--steps", "100000", "--time-budget-s", "8", "--no-progress",
         "--out", str(tmp_path / "run")]
    )
    assert rc == 0
    rec = json.loads((tmp_path / "run/ckpt/state.json").read_text())
    assert 0 < rec["step"] < 100000
    events = [r.get("event") for r in train_log.read_log(tmp_path / "run/train_log.jsonl")]
    assert "time_budget_stop" in events and events[-1] == "stop"


def test_fine_tune_from_weights(tmp_path, capsys):
    """--init-weights: a new run starts from exported weights, with a fresh Adam at step 0, so
    its first step moves no parameter by more than the learning rate (Adam's first update is
    lr * g / (|g| + eps) after bias correction); the log names where it started from."""
    import json

    from experiments import train_occnet

    cfg = _tiny_cfg(steps=2, log_every=1)
    train.train(cfg, tmp_path / "run", train.RunOptions(progress=False, eval_at_end=False))
    weights = pretrained.export_weights(tmp_path / "run/ckpt", tmp_path / "weights")
    _, init = pretrained.load_pretrained(weights)
    out = tmp_path / "ft"
    rc = train_occnet.main(["--preset", "tiny", "--init-weights", str(weights), "--steps", "1",
                            "--log-every", "1", "--out", str(out), "--no-progress",
                            "--no-final-eval"])
    assert rc == 0
    state, ft_cfg = train.load_checkpoint(out / "ckpt")
    assert int(state.step) == 1 and ft_cfg.net == cfg.net
    fa, fb = checkpoint.flatten_tree(init), checkpoint.flatten_tree(state.params)
    moved = max(float(np.max(np.abs(np.asarray(fa[k]) - np.asarray(fb[k])))) for k in fa)
    assert 0.0 < moved <= ft_cfg.lr * (1 + 1e-5)
    start = json.loads((out / "train_log.jsonl").read_text().splitlines()[0])
    assert start["event"] == "start" and start["init_from"] == str(weights)
    # Another network asked for by flag: refused before any work, naming the clash.
    rc = train_occnet.main(["--preset", "tiny", "--init-weights", str(weights),
                            "--net-hidden-dim", str(cfg.net.hidden_dim * 2), "--out",
                            str(tmp_path / "bad")])
    assert rc == 2 and "hidden_dim" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="shape"):
        wide = dataclasses.replace(cfg.net, hidden_dim=cfg.net.hidden_dim * 2)
        train.init_state(dataclasses.replace(cfg, net=wide), params=init)
