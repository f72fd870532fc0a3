"""The PointNet encoder option (`OccNetConfig.encoder="pointnet"`), the non-equivariant control.

What the tests prove:
  * the PointNet latent and descriptors are NOT rotation-equivariant (rotating the cloud changes
    the descriptors by far more than float32 rounding), while the VN model's are, on the same
    cloud and queries; the PointNet is still translation- and permutation-invariant;
  * the decoder is the VN model's (same parameters for the same key) and the parameter counts;
  * a bad encoder name is refused; configs saved before the field existed load as "vn";
  * `experiments.train_occnet --encoder pointnet --pose-mode upright` trains, checkpoints,
    resumes and exports; the weights load through `load_pretrained` and the evaluation's
    `load_policy`; the policy solves with a PointNet without a branch;
  * `experiments.equivariance` runs end to end on tiny models and writes its three files, and
    `experiments.evaluate --weights DIR` runs with PointNet weights (both slow).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import checkpoint, occnet, pointnet, policy, pretrained, train
from ndfjax.pose_opt import PoseOptConfig
from tests.rotations import random_rotation, rodrigues

_ROOT = Path(__file__).resolve().parents[1]
# VN: descriptors are unit vectors through ~10 float32 layers; observed changes ~1e-6 (as in
# tests/test_occnet.py), so 1e-4 leaves margin.
_TOL_EQUIVARIANT = 1e-4
# PointNet: the mean L2 change of the unit descriptors under a rotation must exceed this, 100x
# the VN tolerance. At initialisation it is ~0.1-0.2 on this cloud (the descriptors of two
# different points of the cloud are ~0.3 apart), so the bound is far from both.
_MIN_CHANGE_NOT_EQUIVARIANT = 1e-2

_VN = occnet.OccNetConfig.tiny()
_PN = dataclasses.replace(_VN, encoder="pointnet")


def _cloud_and_queries():
    """An anisotropic object-sized cloud (metres) away from the origin, and queries around it."""
    rng = np.random.default_rng(2)
    cloud = rng.standard_normal((64, 3)) * np.array([0.08, 0.05, 0.03]) + [0.3, -0.1, 0.2]
    query = cloud[:16] + rng.standard_normal((16, 3)) * 0.02
    return jnp.asarray(cloud, jnp.float32), jnp.asarray(query, jnp.float32)


def _descriptors(params, cfg, cloud, query):
    lat = occnet.encode(params, cfg, cloud)
    return np.asarray(occnet.point_descriptor_batch(params, cfg, lat, query)), lat


def _rotations():
    rng = np.random.default_rng(5)
    axis = rng.standard_normal(3)
    return [random_rotation(rng), random_rotation(rng), rodrigues(axis, np.pi - 1e-4),
            rodrigues(np.array([0.0, 0.0, 1.0]), 1.0)]  # a yaw


@pytest.mark.parametrize("R", _rotations(), ids=["random_a", "random_b", "near_180", "yaw"])
def test_pointnet_is_not_rotation_equivariant_but_vn_is(R):
    cloud, query = _cloud_and_queries()
    R32, t = jnp.asarray(R, jnp.float32), jnp.asarray([0.05, -0.2, 0.1], jnp.float32)
    cloud_m, query_m = cloud @ R32.T + t, query @ R32.T + t
    key = jax.random.key(0)
    changes = {}
    for cfg in (_VN, _PN):
        params = occnet.init(key, cfg)
        desc, lat = _descriptors(params, cfg, cloud, query)
        desc_m, lat_m = _descriptors(params, cfg, cloud_m, query_m)
        changes[cfg.encoder] = (np.linalg.norm(desc_m - desc, axis=-1),
                                np.linalg.norm(np.asarray(lat_m.z - lat.z @ R32.T)))
    print({k: (float(v[0].mean()), float(v[1])) for k, v in changes.items()})
    assert changes["vn"][0].max() < _TOL_EQUIVARIANT
    assert changes["pointnet"][0].mean() > _MIN_CHANGE_NOT_EQUIVARIANT
    # The latent itself does not turn with the cloud: the error is of the order of |z|.
    z_pn = occnet.encode(occnet.init(key, _PN), _PN, cloud).z
    assert changes["pointnet"][1] > 0.1 * float(jnp.linalg.norm(z_pn))


def test_pointnet_is_translation_and_permutation_invariant():
    """Centring makes translations exact; the max pool makes the points' order irrelevant."""
    cloud, query = _cloud_and_queries()
    params = occnet.init(jax.random.key(1), _PN)
    desc, lat = _descriptors(params, _PN, cloud, query)
    t = jnp.asarray([0.4, -0.3, 0.25], jnp.float32)
    desc_t, _ = _descriptors(params, _PN, cloud + t, query + t)
    np.testing.assert_allclose(desc_t, desc, atol=_TOL_EQUIVARIANT)
    perm = np.random.default_rng(0).permutation(cloud.shape[0])
    # Each point's features are computed alone and the max is order-free: equal up to the
    # float32 rounding of the mean (the centre) in another order.
    lat_p = occnet.encode(params, _PN, cloud[perm])
    np.testing.assert_allclose(np.asarray(lat_p.z), np.asarray(lat.z), atol=1e-5)


def test_same_decoder_and_parameter_counts():
    key = jax.random.key(3)
    p_vn, p_pn = occnet.init(key, _VN), occnet.init(key, _PN)
    # The same decoder, parameter for parameter: only the encoder differs.
    flat_vn = checkpoint.flatten_tree(p_vn["decoder"])
    flat_pn = checkpoint.flatten_tree(p_pn["decoder"])
    assert flat_vn.keys() == flat_pn.keys()
    for k in flat_vn:
        np.testing.assert_array_equal(flat_vn[k], flat_pn[k], err_msg=k)
    # Counted from the layer sizes (independent of the code's loops): 3 -> h -> 2h -> 4h -> 4h
    # with biases, then 4h -> 3c.
    h, c = _PN.hidden_dim, _PN.latent_dim
    widths = [3, h, 2 * h, 4 * h, 4 * h]
    expected = sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))
    expected += 4 * h * 3 * c + 3 * c
    assert occnet.param_count(p_pn["encoder"]) == expected
    # Default sizes (shapes only): the counts the docs give, same order as the VN encoder's.
    full = dataclasses.replace(occnet.OccNetConfig(), encoder="pointnet")
    shapes_pn = jax.eval_shape(lambda: occnet.init(jax.random.key(0), full))
    shapes_vn = jax.eval_shape(lambda: occnet.init(jax.random.key(0), occnet.OccNetConfig()))
    n_pn, n_vn = occnet.param_count(shapes_pn["encoder"]), occnet.param_count(shapes_vn["encoder"])
    assert (n_pn, n_vn) == (821_760, 901_888)
    assert occnet.param_count(shapes_pn["decoder"]) == occnet.param_count(shapes_vn["decoder"])
    z = jax.eval_shape(lambda: pointnet.encode(pointnet.init(jax.random.key(0), 128, 256),
                                               jnp.zeros((50, 3))))
    assert z.shape == (256, 3)


def test_encoder_name_is_checked_and_old_configs_load_as_vn():
    with pytest.raises(ValueError, match="encoder"):
        occnet.OccNetConfig(encoder="dgcnn")
    meta = json.loads((_ROOT / "ndfjax/weights/occnet/config.json").read_text())
    old_net = {k: v for k, v in meta["net"].items() if k != "encoder"}
    assert checkpoint.dataclass_from_dict(occnet.OccNetConfig, old_net).encoder == "vn"
    old_train = json.loads(json.dumps(meta["train"]))
    old_train["net"].pop("encoder", None)
    assert train.TrainConfig.from_dict(old_train).net.encoder == "vn"
    assert pretrained.load_pretrained()[0].encoder == "vn"  # the shipped weights


def test_old_checkpoint_without_the_field_loads_as_vn(tmp_path):
    cfg = train.TrainConfig.tiny()
    train.save_checkpoint(tmp_path / "ckpt", train.init_state(cfg), cfg)
    state_json = tmp_path / "ckpt" / checkpoint.STATE_FILE
    record = json.loads(state_json.read_text())
    del record["config"]["net"]["encoder"]  # as written before the field existed
    state_json.write_text(json.dumps(record))
    _, loaded = train.load_checkpoint(tmp_path / "ckpt")
    assert loaded.net == cfg.net and loaded.net.encoder == "vn"


def test_train_cli_pointnet_checkpoint_resume_and_export(tmp_path):
    from envs import evaluation
    from experiments import train_occnet

    run = tmp_path / "run"
    common = ["--no-progress", "--no-final-eval", "--out", str(run)]
    rc = train_occnet.main(["--preset", "tiny", "--encoder", "pointnet", "--pose-mode",
                            "upright", "--steps", "2", "--log-every", "1", *common])
    assert rc == 0
    record = json.loads((run / "ckpt/state.json").read_text())
    assert record["step"] == 2
    assert record["config"]["net"]["encoder"] == "pointnet"
    assert record["config"]["sample"]["pose_mode"] == "upright"
    # Resume one more step: the checkpoint's config (PointNet) is used.
    assert train_occnet.main(["--resume", "--steps", "3", *common]) == 0
    state, cfg = train.load_checkpoint(run / "ckpt")
    assert int(state.step) == 3 and cfg.net.encoder == "pointnet"
    assert "mlp_0" in state.params["encoder"]
    # Export -> load_pretrained -> the evaluation's loader: the PointNet, parameters exact.
    weights = tmp_path / "weights"
    assert train_occnet.main(["--out", str(run), "--export-weights", str(weights)]) == 0
    net_cfg, params = pretrained.load_pretrained(weights)
    assert net_cfg == cfg.net
    for k, v in checkpoint.flatten_tree(state.params).items():
        np.testing.assert_array_equal(checkpoint.flatten_tree(params)[k], v, err_msg=k)
    params_e, net_e, _ = evaluation.load_policy(evaluation.EvalConfig(weights=str(weights)))
    assert net_e == cfg.net
    for k, v in checkpoint.flatten_tree(params).items():
        np.testing.assert_array_equal(checkpoint.flatten_tree(params_e)[k], v, err_msg=k)


def test_policy_solves_with_a_pointnet():
    """Targets and the batched solve take a PointNet network with no branch of their own."""
    params_e, net_e = occnet.init(jax.random.key(4), _PN), _PN
    pcfg = policy.PolicyConfig(grasp_opt=PoseOptConfig(n_starts=2, n_iters=2),
                               place_opt=PoseOptConfig(n_starts=2, n_iters=2), n_query_points=8,
                               n_cloud_points=32, solve_chunk=2)
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(40, 3)) * 0.03 + [0.0, 0.0, 0.05] for _ in range(2)]
    eye = np.stack([np.eye(4)] * 2)
    q = rng.uniform(-0.05, 0.05, (8, 3))
    tg = policy.build_targets(params_e, net_e, pcfg, clouds, eye, q, eye, eye, q + [0, 0, 0.2])
    sol = policy.solve_trials(params_e, net_e, pcfg, tg, np.stack(clouds), np.eye(4),
                              policy.trial_keys(0, [0, 1]))
    assert sol.grasp_energy.shape == (2, 2) and np.all(np.isfinite(sol.grasp_energy))
    assert np.all(np.isfinite(sol.place_energy))


def test_equivariance_cli_arguments(tmp_path):
    from experiments import equivariance

    cfg = equivariance.parse_args(["--weights", "pn=/x", "--quick", "--out-dir", str(tmp_path)])
    assert cfg.weights == (("vn", "shipped"), ("pn", "/x")) and cfg.instances == 1
    cfg = equivariance.parse_args(["--weights", "pn=/x", "vn=/y", "--instances", "3"])
    assert cfg.weights == (("vn", "/y"), ("pn", "/x")) and cfg.instances == 3
    for bad in (["--weights", "no-equals-sign"], ["--weights", "a=/x", "a=/y"],
                ["--n-query", "0"]):
        with pytest.raises(SystemExit):
            equivariance.parse_args(bad)


def test_rigid_motion_errors_match_a_direct_computation():
    """The program's error measure against descriptors computed here, PointNet and VN."""
    from experiments import equivariance

    cloud, query = _cloud_and_queries()
    R = jnp.asarray(random_rotation(np.random.default_rng(9)), jnp.float32)
    t = jnp.asarray([0.02, 0.03, -0.01], jnp.float32)
    for cfg in (_VN, _PN):
        params = occnet.init(jax.random.key(2), cfg)
        err = equivariance.rigid_motion_errors(params, cfg, cloud, query, R, t)
        c = cloud.mean(0)
        desc, _ = _descriptors(params, cfg, cloud, query)
        desc_m, _ = _descriptors(params, cfg, (cloud - c) @ R.T + c + t, (query - c) @ R.T + c + t)
        np.testing.assert_allclose(err["desc_l2"], np.linalg.norm(desc_m - desc, axis=-1),
                                   atol=1e-6)
        if cfg.encoder == "vn":
            assert float(err["desc_l2"].max()) < _TOL_EQUIVARIANT
        else:
            assert float(err["desc_l2"].mean()) > _MIN_CHANGE_NOT_EQUIVARIANT


def _tiny_weights(folder: Path, encoder: str) -> Path:
    cfg = train.TrainConfig.tiny()
    cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, encoder=encoder))
    train.save_checkpoint(folder / "ckpt", train.init_state(cfg), cfg)
    return pretrained.export_weights(folder / "ckpt", folder / "weights")


@pytest.mark.slow
def test_equivariance_program_end_to_end(tmp_path):
    """Tiny untrained VN and PointNet models (~50 s on 2 CPU cores: ray casting and the IoU grid
    compile per model): the three files, every model and pose in them, VN's error at rounding,
    the PointNet's large."""
    from experiments import equivariance

    vn = _tiny_weights(tmp_path / "vn", "vn")
    pn = _tiny_weights(tmp_path / "pn", "pointnet")
    out = tmp_path / "results"
    payload = equivariance.main(["--weights", f"pointnet={pn}", f"vn={vn}", "--quick",
                                 "--out-dir", str(out)])
    for name in ("equivariance.json", "equivariance.md", "equivariance.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 100, name
    assert not list(out.glob(".*partial*"))
    saved = json.loads((out / "equivariance.json").read_text())
    assert list(saved["models"]) == ["vn", "pointnet"] == list(payload["models"])
    for name, model in saved["models"].items():
        assert model["encoder"] == ("vn" if name == "vn" else "pointnet")
        for key in ("mug/upright", "bowl/arbitrary", "bottle/upright"):
            assert 0.0 <= model["iou"][key] <= 1.0
        for pose in equivariance.POSES:
            assert model["equivariance"][pose]["n_clouds"] == 3  # one per category
    eq_vn, eq_pn = (saved["models"][n]["equivariance"] for n in ("vn", "pointnet"))
    for pose in equivariance.POSES:
        for kind in equivariance.ROTATIONS:
            assert eq_vn[pose][kind]["desc_l2_max"] < _TOL_EQUIVARIANT
            assert eq_pn[pose][kind]["desc_l2_mean"] > _MIN_CHANGE_NOT_EQUIVARIANT
    table = (out / "equivariance.md").read_text()
    assert "| vn | vn | mixed |" in table and "| pointnet | pointnet | mixed |" in table


@pytest.mark.slow
def test_evaluate_cli_runs_with_pointnet_weights(tmp_path):
    """`experiments.evaluate --weights DIR` with an (untrained, tiny) PointNet: two teleport
    trials of the mug on the development seed run to records without errors (~30 s)."""
    from experiments import evaluate as evaluate_cli

    weights = _tiny_weights(tmp_path / "pn", "pointnet")
    cfgs = evaluate_cli.parse_args([
        "--weights", str(weights), "--task", "mug", "--pose", "upright", "--trials", "2",
        "--seeds", "0", "--tag", "pn", "--workers", "1", "--teleport-only", "--preset", "cpu",
        "--render-backend", "raycast", "--max-ik-checks", "2", "--out-dir", str(tmp_path)])
    (summary,) = evaluate_cli.run_cells(cfgs)
    assert summary["n"] == 2 and summary["errors"] == 0
    data = json.loads((tmp_path / "eval_mug_upright_pn_s0.json").read_text())
    assert data["config"]["weights"] == str(weights) and len(data["records"]) == 2
