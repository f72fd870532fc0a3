"""Tests of experiments.point_transfer and experiments.point_transfer_stats: the multi-start
minimiser on analytic energies with known minimisers, keypoint errors against closed forms
(posing, the bowl rim's circle, a rotated mug's rim chord), self-transfer with the shipped
weights, and the whole batched pipeline on a tiny network (files written, every record there)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import point_transfer as pt
from experiments import point_transfer_stats as st
from ndfjax import data, occnet, pretrained, se3, shapes

# Adam's last steps are lr * lr_final_ratio = 0.1 mm at the defaults; 1 mm leaves room for the
# oscillation about a kink-free minimum, and is far below the 3 cm between the two wells.
_ARGMIN_TOL_M = 1e-3
# Posing with a float32 rotation (orthogonal to ~1e-7), undone in float64: ~1e-8 m at 0.5 m.
_POSE_TOL_M = 1e-6


def _two_wells(a, b, depth_b):
    """Smooth energy with minima at a (value 0) and b (value depth_b > 0)."""

    def energy_fn(x):
        return jnp.minimum(jnp.sum((x - a) ** 2), jnp.sum((x - b) ** 2) + depth_b)

    return energy_fn


def test_transfer_point_finds_global_minimum_of_two_wells():
    # Most of the cloud sits around the worse well b, a few points near a: the candidate
    # energies must pick a's side and Adam must converge onto a itself (off the cloud).
    a = jnp.array([0.10, -0.02, 0.05])
    b = a + jnp.array([0.03, 0.0, 0.0])
    rng = np.random.default_rng(0)
    near_b = np.asarray(b) + rng.normal(scale=0.01, size=(90, 3))
    near_a = np.asarray(a) + rng.normal(scale=0.01, size=(10, 3)) + np.array([0.0, 0.0, 0.01])
    cloud = jnp.asarray(np.concatenate([near_b, near_a]), jnp.float32)
    cfg = pt.TransferConfig(n_cloud_candidates=100, n_box_candidates=0, n_starts=4)
    res = jax.jit(lambda c, k: pt.transfer_point(_two_wells(a, b, 1e-3), k, c, cfg))(
        cloud, jax.random.PRNGKey(0)
    )
    assert float(jnp.linalg.norm(res.x - a)) < _ARGMIN_TOL_M
    assert float(res.energy) == pytest.approx(float(jnp.min(res.energy_all)))
    assert res.x_all.shape == (4, 3) and np.all(np.isfinite(np.asarray(res.energy_all)))


def test_transfer_point_reaches_minimum_inside_a_shell_cloud():
    # The cloud is a sphere of radius 4 cm around the minimiser (like a handle's hole centre,
    # seen only through the surface around it); the box candidates and Adam must reach it.
    centre = jnp.array([0.0, 0.3, 0.1])
    rng = np.random.default_rng(1)
    d = rng.normal(size=(200, 3))
    cloud = jnp.asarray(np.asarray(centre) + 0.04 * d / np.linalg.norm(d, axis=1, keepdims=True),
                        jnp.float32)

    def energy_fn(x):
        return jnp.sum(jnp.abs(x - centre))  # L1, kinked at the minimiser like the NDF energy

    cfg = pt.TransferConfig(n_cloud_candidates=64, n_box_candidates=64, n_starts=4)
    solve = jax.jit(lambda c, k: pt.transfer_point(energy_fn, k, c, cfg))
    res = solve(cloud, jax.random.PRNGKey(2))
    assert float(jnp.linalg.norm(res.x - centre)) < _ARGMIN_TOL_M


def test_transfer_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="n_starts"):
        pt.TransferConfig(n_starts=0)
    with pytest.raises(ValueError, match="sum >= n_starts"):
        pt.TransferConfig(n_cloud_candidates=2, n_box_candidates=1, n_starts=4)
    with pytest.raises(ValueError, match="lr"):
        pt.TransferConfig(lr=0.0)
    cloud = jnp.zeros((10, 3))
    with pytest.raises(ValueError, match="n_cloud_candidates"):
        pt.transfer_point(lambda x: jnp.sum(x**2), jax.random.PRNGKey(0), cloud,
                          pt.TransferConfig(n_cloud_candidates=20))


def _pose(seed):
    key = jax.random.PRNGKey(seed)
    T = se3.make_T(se3.random_rotation(key), jnp.array([0.1, -0.2, 0.3]))
    return np.asarray(T, np.float64)


@pytest.mark.parametrize("category", shapes.CATEGORIES)
def test_keypoint_error_is_zero_at_the_posed_true_point(category):
    params = shapes.sample_params(category, shapes.split_seeds("test", 1)[0])
    T = _pose(3)
    pts_world = pt.keypoints_world(params, T)
    assert pts_world.shape == (len(pt.KEYPOINTS[category]), 3)
    for name, x in zip(pt.KEYPOINTS[category], pts_world, strict=True):
        assert pt.keypoint_error_m(params, name, T, x) < _POSE_TOL_M
        # 1 cm off along the world x axis is 1 cm off (or less for the bowl rim's circle).
        err = pt.keypoint_error_m(params, name, T, x + np.array([0.01, 0.0, 0.0]))
        assert err <= 0.01 + _POSE_TOL_M
        if (category, name) != ("bowl", "rim"):
            assert err == pytest.approx(0.01, abs=_POSE_TOL_M)


def test_rim_error_about_the_axis_circle_for_bowls_chord_for_mugs():
    # Rotating the true rim point about the object axis by theta moves it along a chord of
    # length 2 r sin(theta / 2): zero error for the symmetric bowl rim, the chord for the mug's.
    theta = 1.1
    R = np.asarray(se3.rot_z(jnp.float32(theta)), np.float64)
    T = np.eye(4)
    for category in ("bowl", "mug"):
        params = shapes.sample_params(category, shapes.split_seeds("train", 1)[0])
        p = pt.keypoint_obj(params, "rim")
        err = pt.keypoint_error_m(params, "rim", T, R @ p)
        if category == "bowl":
            assert err < 1e-6  # rot_z is float32
        else:
            chord = 2.0 * np.hypot(p[0], p[1]) * np.sin(theta / 2.0)
            assert err == pytest.approx(chord, abs=1e-6)
    with pytest.raises(ValueError, match="no keypoint 'neck' for category 'mug'"):
        pt.keypoint_obj(shapes.sample_params("mug", 0), "neck")


def test_self_transfer_with_shipped_weights_lands_on_the_reference_point():
    # The energy is exactly 0 at the reference point itself when the cloud is the same, so the
    # argmin is x_ref; the optimiser must find it. Handle and hole only: on a mug's rim the
    # descriptor changes slowly along the rim (the energy valley is flat there, a few cm of
    # slide cost almost nothing), so the rim is not a sharp test of the argmin.
    try:
        net_cfg, params = pretrained.load_pretrained()
    except FileNotFoundError:
        pytest.skip("no shipped weights")
    mug = shapes.sample_params("mug", shapes.split_seeds("test", 1)[0])
    rng = np.random.default_rng(0)
    surface = np.asarray(shapes.mesh(mug).sample(1000, seed=0), np.float64)
    T = np.asarray(se3.make_T(se3.rot_z(jnp.float32(0.7)), jnp.array([0.02, -0.03, 0.0])))
    cloud = jnp.asarray(surface @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 1e-4, (1000, 3)),
                        jnp.float32)
    latent = occnet.encode(params, net_cfg, cloud)
    x_ref = jnp.asarray(pt.keypoints_world(mug, T)[:2], jnp.float32)  # handle, handle_hole
    cfg = pt.TransferConfig(n_cloud_candidates=256, n_box_candidates=256, n_starts=4)
    res = jax.jit(
        lambda prm, lat, x, c, k: pt.transfer_keypoints(prm, net_cfg, lat, x, lat, c, x, k, cfg)
    )(params, latent, x_ref, cloud, jax.random.PRNGKey(0))
    err = np.linalg.norm(np.asarray(res.x) - np.asarray(x_ref), axis=-1)
    # 5 mm: the energy's kink at x_ref is shallow in some directions (the descriptor changes
    # little over millimetres), so Adam stops within a few mm; a different part of the mug
    # would be centimetres away.
    assert np.all(err < 5e-3), err
    assert np.allclose(np.asarray(res.energy_at_true), 0.0, atol=1e-6)


def _tiny_setup():
    net_cfg = occnet.OccNetConfig.tiny()
    params = occnet.init(jax.random.PRNGKey(0), net_cfg)
    cloud_cfg = data.CloudConfig(n_points=32, n_rays_per_cam=16, n_steps=12, n_refine=2,
                                 crop_radius_m=0.2, min_valid_points=1)
    tcfg = pt.TransferConfig(n_cloud_candidates=8, n_box_candidates=8, n_starts=2, n_iters=3)
    return net_cfg, params, cloud_cfg, tcfg


def _check_outputs(tmp_path, cfg, payload, poses):
    stem = f"point_transfer_stats{cfg.tag}"
    records = json.loads((tmp_path / f"{stem}.json").read_text())["records"]
    assert len(records) == len(payload["records"]) == 3 * cfg.n_pairs * len(poses)
    for rec in records:
        assert rec["pose"] in poses
        assert set(rec["keypoints"]) == set(pt.KEYPOINTS[rec["category"]])
        for kp in rec["keypoints"].values():
            assert np.isfinite(kp["error_m"]) and np.isfinite(kp["energy"])
    # Pair i uses source i mod n_sources; distinct test instances per pair.
    mugs = [r for r in records if r["category"] == "mug" and r["pose"] == poses[0]]
    s0, s1 = shapes.split_seeds("train", 2)
    assert [r["src_seed"] for r in mugs] == [s0, s1, s0]
    assert len({r["tgt_seed"] for r in mugs}) == 3
    table = (tmp_path / f"{stem}.md").read_text()
    mug_rows = [line.split(" | ") for line in table.splitlines() if line.startswith("| mug |")]
    assert sum(row[2] in poses for row in mug_rows) == len(poses) * len(pt.KEYPOINTS["mug"])
    # Arbitrary poses are also split by the target's axis direction (an empty half has no row).
    n_split = sum(row[2].startswith("arbitrary, axis") for row in mug_rows)
    assert n_split == 0 if "arbitrary" not in poses else 4 <= n_split <= 8
    for cat in shapes.CATEGORIES:
        assert (tmp_path / f"point_transfer_hist_{cat}{cfg.tag}.png").stat().st_size > 0
    assert not list(tmp_path.glob(".*partial*"))


def test_stats_pipeline_runs_on_a_tiny_network(tmp_path):
    # One target pose, so one compilation of each stage (the ray caster's dominates).
    net_cfg, params, cloud_cfg, tcfg = _tiny_setup()
    cfg = st.StatsConfig(out_dir=str(tmp_path), seed=0, n_pairs=3, n_sources=2, chunk=2,
                         poses="upright", tag="_tiny")
    payload = st.run(cfg, net_cfg, params, "random", cloud_cfg=cloud_cfg, transfer_cfg=tcfg)
    _check_outputs(tmp_path, cfg, payload, ["upright"])
    # Rewriting from the saved JSON reproduces the table without recomputing anything.
    again = tmp_path / "again"
    st.main(st.StatsConfig(from_json=str(tmp_path / "point_transfer_stats_tiny.json"),
                           out_dir=str(again)))
    assert (again / "point_transfer_stats_tiny.md").read_text() == (
        tmp_path / "point_transfer_stats_tiny.md"
    ).read_text()


@pytest.mark.slow
def test_stats_pipeline_both_poses_on_a_tiny_network(tmp_path):
    net_cfg, params, cloud_cfg, tcfg = _tiny_setup()
    cfg = st.StatsConfig(out_dir=str(tmp_path), seed=0, n_pairs=3, n_sources=2, chunk=2,
                         tag="_tiny")
    payload = st.run(cfg, net_cfg, params, "random", cloud_cfg=cloud_cfg, transfer_cfg=tcfg)
    _check_outputs(tmp_path, cfg, payload, ["upright", "arbitrary"])


@pytest.mark.slow
def test_stats_pair_numbers_do_not_depend_on_chunking(tmp_path):
    net_cfg, params, cloud_cfg, tcfg = _tiny_setup()
    runs = []
    for chunk in (1, 3):
        cfg = st.StatsConfig(out_dir=str(tmp_path), seed=0, n_pairs=3, n_sources=2, chunk=chunk,
                             categories="bowl", poses="arbitrary", tag=f"_c{chunk}")
        runs.append(st.run(cfg, net_cfg, params, "random", cloud_cfg, tcfg)["records"])
    for r1, r2 in zip(*runs, strict=True):
        assert r1["keypoints"]["rim"]["x_transfer_world"] == pytest.approx(
            r2["keypoints"]["rim"]["x_transfer_world"], abs=1e-5
        )
