"""The optimiser as a value (ndfjax.optim): a second optimiser runs through pose_opt and the
training step, Adam as the default gives exactly the numbers of the former hard-wired code path,
and checkpoints store any optimiser's state by its pytree paths while still loading the former
Adam-only format (format 1).

Tolerances: equality tests are bit-exact (the same float32 operations in the same order on the
same device); the SGD convergence test allows 1e-4 rad / 1e-5 m on a noise-free quadratic.
(Whole training steps were also compared bitwise against the pre-change code by hand, 3 steps
with a cosine schedule on CPU; a test cannot import the old code, so the tests pin the one thing
that changed in train_step, how the Adam update is reached.)
"""

from __future__ import annotations

import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import adam, checkpoint, don, optim, pose_opt, pretrained, se3, train

_SGD_ROT_TOL_RAD = 1e-4
_SGD_TRANS_TOL_M = 1e-5


def _sgd(lr: float) -> optim.Optimizer:
    """Plain gradient descent with a step counter, written here as an (init, update) pair."""

    def init(params):
        return {"count": jnp.zeros((), jnp.int32)}

    def update(grads, state):
        updates = jax.tree_util.tree_map(lambda g: -lr * g, grads)
        return updates, {"count": state["count"] + 1}

    return optim.Optimizer(init, update)


def _quadratic_problem():
    rng = np.random.default_rng(0)
    pts_q = jnp.asarray(rng.normal(size=(10, 3)) * np.array([1.0, 0.6, 0.3]), jnp.float32)
    T_true = se3.make_T(se3.exp_so3(jnp.array([0.2, -0.1, 0.15])), jnp.array([0.02, -0.01, 0.03]))
    target = se3.transform_points(T_true, pts_q)

    def energy_fn(T):
        return jnp.sum((se3.transform_points(T, pts_q) - target) ** 2)

    return energy_fn, T_true


def test_sgd_runs_through_pose_opt_with_pruning():
    energy_fn, T_true = _quadratic_problem()
    cfg = pose_opt.PoseOptConfig(n_starts=6, n_iters=300, prune_to=2, prune_after=100,
                                 init_trans_m=0.0)
    res = jax.jit(lambda k: pose_opt.optimize_poses(energy_fn, k, jnp.zeros(3), cfg,
                                                    optimizer=_sgd(0.04)))(jax.random.key(1))
    assert res.T_all.shape == (2, 4, 4)
    rot = float(se3.geodesic_distance(res.best_T[:3, :3], T_true[:3, :3]))
    trans = float(jnp.linalg.norm(res.best_T[:3, 3] - T_true[:3, 3]))
    assert rot < _SGD_ROT_TOL_RAD and trans < _SGD_TRANS_TOL_M, (rot, trans)


def _old_pose_opt(energy_fn, key, center, cfg):
    """The former code path: one Adam over the stacked (M, 3) leaves, shared count, pruning by
    rebuilding AdamState field by field (rewritten here as the reference)."""
    key_rot, key_trans = jax.random.split(key)
    M = cfg.n_starts
    R0 = jax.vmap(se3.random_rotation)(jax.random.split(key_rot, M))
    t = center + jax.random.uniform(key_trans, (M, 3), minval=-cfg.init_trans_m,
                                    maxval=cfg.init_trans_m)
    params = (jnp.zeros((M, 3), jnp.float32), t)

    def energy_one(p, R0_m):
        return energy_fn(se3.make_T(se3.exp_so3(p[0]) @ R0_m, p[1]))

    vg = jax.vmap(jax.value_and_grad(energy_one))

    def run(params, state, R0, n):
        def body(carry, _):
            params, state = carry
            _, g = vg(params, R0)
            u, state = adam.update(g, state, cfg.lr)
            return (adam.apply_updates(params, u), state), None

        return jax.lax.scan(body, (params, state), None, length=n)[0]

    params, state = run(params, adam.init(params), R0, cfg.prune_after)
    e_mid = jax.vmap(energy_one)(params, R0)
    _, keep = jax.lax.top_k(-e_mid, cfg.prune_to)
    take = lambda x: x[keep]  # noqa: E731
    state = adam.AdamState(state.count, jax.tree_util.tree_map(take, state.mu),
                           jax.tree_util.tree_map(take, state.nu))
    params, _ = run(jax.tree_util.tree_map(take, params), state, R0[keep],
                    cfg.n_iters - cfg.prune_after)
    return jax.vmap(lambda o, tt, r: se3.make_T(se3.exp_so3(o) @ r, tt))(*params, R0[keep])


def test_default_adam_in_pose_opt_equals_the_former_stacked_adam_bitwise():
    energy_fn, _ = _quadratic_problem()
    cfg = pose_opt.PoseOptConfig(n_starts=8, n_iters=60, prune_to=3, prune_after=20)
    key = jax.random.key(2)
    new = jax.jit(lambda k: pose_opt.optimize_poses(energy_fn, k, jnp.zeros(3), cfg))(key)
    old = jax.jit(lambda k: _old_pose_opt(energy_fn, k, jnp.zeros(3), cfg))(key)
    np.testing.assert_array_equal(np.asarray(new.T_all), np.asarray(old))


def test_default_train_optimizer_equals_adam_with_the_step_schedule_bitwise():
    # train_step's only change is how the optimiser is reached: the former code called
    # adam.update(grads, state, learning_rate(cfg, step), b1, b2, eps) with step == count.
    cfg = train.TrainConfig.tiny(lr=3e-3, lr_schedule="cosine", warmup_steps=2, steps=6,
                                 adam_b1=0.8, adam_b2=0.99, adam_eps=1e-7)
    params = {"w": jnp.zeros((5, 3)), "b": jnp.ones((2,))}
    opt = train.default_optimizer(cfg)

    @jax.jit
    def both(g, s_new, s_old, step):
        u_new, s_new = opt.update(g, s_new)
        u_old, s_old = adam.update(g, s_old, train.learning_rate(cfg, step), cfg.adam_b1,
                                   cfg.adam_b2, cfg.adam_eps)
        return u_new, s_new, u_old, s_old

    s_new, s_old = opt.init(params), adam.init(params)
    for step in range(6):
        key = jax.random.key(step)
        g = {"w": jax.random.normal(key, (5, 3)), "b": jax.random.normal(key, (2,))}
        u_new, s_new, u_old, s_old = both(g, s_new, s_old, jnp.int32(step))
        for a, b in zip(jax.tree_util.tree_leaves((u_new, s_new)),
                        jax.tree_util.tree_leaves((u_old, s_old)), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _recording_sgd(lr: float) -> optim.Optimizer:
    """SGD whose state keeps the last gradient it saw (so a test can check the update)."""

    def init(params):
        return {"count": jnp.zeros((), jnp.int32),
                "last_grads": jax.tree_util.tree_map(jnp.zeros_like, params)}

    def update(grads, state):
        updates = jax.tree_util.tree_map(lambda g: -lr * g, grads)
        return updates, {"count": state["count"] + 1, "last_grads": grads}

    return optim.Optimizer(init, update)


def test_sgd_through_train_step_and_its_checkpoint(tmp_path):
    cfg = train.TrainConfig.tiny()
    opt = _recording_sgd(0.1)
    state = train.init_state(cfg, opt)
    bank = train.make_bank(cfg)[0]
    new_state, m = jax.jit(lambda s, b: train.train_step(s, b, cfg, optimizer=opt))(state, bank)
    assert int(new_state.opt_state["count"]) == 1 and np.isfinite(float(m["loss"]))
    # The step applied exactly SGD: params moved by -0.1 * the gradient (float32 rounding of
    # p + u, |p| < ~1: 1e-6).
    p0, p1, g = (checkpoint.flatten_tree(t) for t in
                 (state.params, new_state.params, new_state.opt_state["last_grads"]))
    assert max(float(np.abs(v).max()) for v in g.values()) > 0
    for k in p0:
        np.testing.assert_allclose(p1[k], p0[k] - 0.1 * g[k], rtol=0, atol=1e-6, err_msg=k)
    # Its state is checkpointed by its key paths, whatever its structure.
    train.save_checkpoint(tmp_path, new_state, cfg)
    loaded, _ = train.load_checkpoint(tmp_path, optimizer=opt)
    for k, v in checkpoint.flatten_tree(new_state.opt_state).items():
        np.testing.assert_array_equal(checkpoint.flatten_tree(loaded.opt_state)[k], v, err_msg=k)
    with pytest.raises(ValueError, match="opt_state"):
        train.load_checkpoint(tmp_path)  # the default (Adam) does not fit SGD's state
    # Its weights export without knowing the optimiser.
    pretrained.export_weights(tmp_path, tmp_path / "weights")
    _, params = pretrained.load_pretrained(tmp_path / "weights")
    for k, v in checkpoint.flatten_tree(new_state.params).items():
        np.testing.assert_array_equal(checkpoint.flatten_tree(params)[k], v, err_msg=k)


def _write_format1(ckpt_dir, state, cfg, extra=None):
    """A checkpoint as the former code wrote it (format 1: Adam's moments in opt_mu/opt_nu files
    and its count in state.json)."""
    ckpt_dir.mkdir(parents=True)
    files = {}
    for name, tree in (("params", state.params), ("opt_mu", state.opt_state.mu),
                       ("opt_nu", state.opt_state.nu)):
        payload = checkpoint.npz_bytes(checkpoint.flatten_tree(tree))
        (ckpt_dir / f"{name}-00000001.npz").write_bytes(payload)
        files[name] = {"file": f"{name}-00000001.npz",
                       "sha256": hashlib.sha256(payload).hexdigest()}
    key = np.asarray(state.key)
    record = {"format": 1, "step": int(state.step), "key": [int(v) for v in key.reshape(-1)],
              "key_shape": list(key.shape), "opt_count": int(state.opt_state.count),
              "files": files, "config": cfg.to_dict(), **(extra or {})}
    (ckpt_dir / "state.json").write_text(json.dumps(record))


def test_format1_adam_checkpoint_still_loads(tmp_path):
    cfg = train.TrainConfig.tiny()
    state = train.init_state(cfg)
    # Non-trivial moments and count (no training needed to test the file format).
    rng = np.random.default_rng(0)
    noise = lambda x: rng.normal(size=x.shape).astype(x.dtype)  # noqa: E731
    state = state._replace(opt_state=adam.AdamState(
        count=jnp.int32(7), mu=jax.tree_util.tree_map(noise, state.params),
        nu=jax.tree_util.tree_map(lambda x: np.abs(noise(x)), state.params)), step=jnp.int32(7))
    _write_format1(tmp_path / "ckpt", state, cfg)
    loaded, cfg2 = train.load_checkpoint(tmp_path / "ckpt")
    assert cfg2 == cfg and int(loaded.opt_state.count) == 7 and int(loaded.step) == 7
    for a, b in ((state.opt_state, loaded.opt_state), (state.params, loaded.params)):
        fa, fb = checkpoint.flatten_tree(a), checkpoint.flatten_tree(b)
        assert fa.keys() == fb.keys()
        for k in fa:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    # A format-2 save of the same state stores the same leaves under the same paths.
    train.save_checkpoint(tmp_path / "ckpt2", loaded, cfg)
    rec = json.loads((tmp_path / "ckpt2/state.json").read_text())
    assert rec["format"] == checkpoint.FORMAT and set(rec["files"]) == {"params", "opt_state"}
    flat = checkpoint.load_npz_verified(tmp_path / "ckpt2" / rec["files"]["opt_state"]["file"],
                                        rec["files"]["opt_state"]["sha256"])
    assert set(flat) == set(checkpoint.flatten_tree(state.opt_state))
    loaded2, _ = train.load_checkpoint(tmp_path / "ckpt2")
    for k, v in checkpoint.flatten_tree(state.opt_state).items():
        np.testing.assert_array_equal(checkpoint.flatten_tree(loaded2.opt_state)[k], v, err_msg=k)


def test_format1_don_checkpoint_still_loads(tmp_path):
    cfg = don.DonTrainConfig.tiny(net=don.DonConfig(descriptor_dim=3, width=2, n_stages=1))
    state = don.init_state(cfg)
    state = state._replace(opt_state=state.opt_state._replace(count=jnp.int32(3)))
    _write_format1(tmp_path / "ckpt", state, cfg, extra={"kind": "don"})
    loaded, cfg2 = don.load_checkpoint(tmp_path / "ckpt")
    assert cfg2 == cfg and int(loaded.opt_state.count) == 3
    for a, b in ((state.opt_state, loaded.opt_state), (state.params, loaded.params)):
        fa, fb = checkpoint.flatten_tree(a), checkpoint.flatten_tree(b)
        assert fa.keys() == fb.keys()
        for k in fa:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    params_only, _ = don.load_checkpoint(tmp_path / "ckpt", params_only=True)
    assert params_only.opt_state is None
