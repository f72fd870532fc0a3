"""ndfjax.don without MuJoCo: loss, Kabsch, network shapes, pixel geometry, checkpoints, training.

The MuJoCo side (correspondences between renders, the policy in the evaluation) is in
tests/test_don_env.py.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import cameras, don
from ndfjax import train as train_lib

_GEOM_TOL_M = 1e-4  # float32 lifting/projection at ~1 m against the float64 camera module
_KABSCH_TOL = 1e-10  # float64 SVD of well-conditioned 3x3 problems


def _samples(n_px, match, nonmatch_b, ok_n, background_b=None):
    """PairSamples with matches at `match` (same pixel in both views)."""
    m = jnp.asarray(match, jnp.int32)
    nb = jnp.asarray(nonmatch_b, jnp.int32)
    bg = nb if background_b is None else jnp.asarray(background_b, jnp.int32)
    ones = jnp.ones((n_px,), bool)
    return don.PairSamples(m, m, ones, m, nb, jnp.asarray(ok_n), m, bg, jnp.zeros((n_px,), bool))


def test_contrastive_loss_zero_for_identical_matches_positive_for_close_nonmatches():
    desc = jax.random.normal(jax.random.key(0), (4, 5, 3))
    match = [[0, 0], [2, 1]]
    s = _samples(2, match, [[4, 3], [1, 2]], [True, True])
    loss_fn = jax.jit(lambda a, b: don.contrastive_loss(a, b, s, margin=0.5))
    # Identical descriptors at matching pixels: exactly zero match loss.
    loss, m = loss_fn(desc, desc)
    assert float(m["match"]) == 0.0
    # Non-matches: one at distance 0.1 (inside the margin 0.5), one at 1.0 (outside).
    d_a0, d_a1 = desc[0, 0], desc[1, 2]
    unit = jnp.array([1.0, 0.0, 0.0])
    desc_b = desc.at[3, 4].set(d_a0 + 0.1 * unit).at[2, 1].set(d_a1 + 1.0 * unit)
    loss, m = loss_fn(desc, desc_b)
    # Hard-negative scaling: the one hinge (0.5 - 0.1)^2 divided by ONE hard non-match, not two.
    np.testing.assert_allclose(float(m["nonmatch"]), 0.4 ** 2, rtol=1e-5)
    np.testing.assert_allclose(float(m["hard_fraction"]), 0.5)
    assert float(loss) > 0.0
    # The gradient is finite even where two descriptors coincide (guarded norm).
    g = jax.jit(jax.grad(lambda d: loss_fn(desc, d)[0]))(desc)
    assert np.all(np.isfinite(np.asarray(g)))


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


@pytest.mark.parametrize("angle", [None, np.pi - 1e-6, 1e-7])
def test_kabsch_recovers_a_known_rigid_transform(angle):
    rng = np.random.default_rng(3)
    if angle is None:
        R = _random_rotation(rng)
    else:  # near-180-degree and near-identity rotations about a random axis
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    t = rng.normal(size=3)
    src = rng.normal(size=(7, 3))
    dst = src @ R.T + t
    T, rms = don.kabsch(src, dst)
    np.testing.assert_allclose(T[:3, :3], R, atol=_KABSCH_TOL)
    np.testing.assert_allclose(T[:3, 3], t, atol=_KABSCH_TOL)
    assert rms < _KABSCH_TOL


def test_kabsch_never_returns_a_reflection_and_rejects_bad_input():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(6, 3))
    T, rms = don.kabsch(src, src * np.array([1.0, 1.0, -1.0]))  # a mirror image
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    assert rms > 0.1
    with pytest.raises(ValueError, match="N >= 3"):
        don.kabsch(src[:2], src[:2])
    with pytest.raises(ValueError, match="weights"):
        don.kabsch(src, src, weights=np.zeros(6))


def test_tiny_network_maps_an_image_to_a_descriptor_per_pixel():
    cfg = don.DonConfig.tiny()
    params = don.init(jax.random.key(0), cfg)
    rgb = jnp.zeros((12, 16, 3), jnp.uint8)
    out = jax.jit(don.descriptors, static_argnums=1)(
        params, cfg, don.network_input(rgb, jnp.ones((12, 16)), cfg))
    assert out.shape == (12, 16, cfg.descriptor_dim) and np.all(np.isfinite(np.asarray(out)))
    cfg_d = dataclasses.replace(cfg, use_depth=True)
    params_d = don.init(jax.random.key(0), cfg_d)
    x = don.network_input(rgb, jnp.ones((12, 16)), cfg_d)
    assert x.shape == (12, 16, 4)
    out = jax.eval_shape(lambda p, im: don.descriptors(p, cfg_d, im), params_d, x)
    assert out.shape == (12, 16, cfg.descriptor_dim)
    with pytest.raises(ValueError, match="divisible"):
        jax.eval_shape(lambda p, im: don.descriptors(p, cfg, im), params, jnp.zeros((10, 16, 3)))


def test_pixel_geometry_matches_the_camera_module():
    cam = cameras.default_cameras()[1]
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.6, 1.2, (cam.height, cam.width)).astype(np.float32)
    mask = np.zeros_like(depth, bool)
    rows, cols = rng.integers(0, cam.height, 20), rng.integers(0, cam.width, 20)
    mask[rows, cols] = True
    ref = cameras.depth_to_points_world(cam, depth, mask)  # in np.nonzero order
    r, c = np.nonzero(mask)
    T = jnp.asarray(cam.T_world_cam, jnp.float32)
    got = jax.vmap(lambda uv, d: don.lift_pixel(uv, d, T, cam.focal_px, cam.width, cam.height))(
        jnp.stack([c, r], -1).astype(jnp.float32), depth[r, c])
    np.testing.assert_allclose(np.asarray(got), ref, atol=_GEOM_TOL_M)
    uv_ref, z_ref = cameras.project_world(cam, ref)
    uv, z = jax.vmap(lambda p: don.project_point(p, T, cam.focal_px, cam.width, cam.height))(
        jnp.asarray(ref, jnp.float32))
    np.testing.assert_allclose(np.asarray(uv), uv_ref, atol=1e-2)  # pixels
    np.testing.assert_allclose(np.asarray(z), z_ref, atol=_GEOM_TOL_M)
    np.testing.assert_allclose(np.asarray(uv), np.stack([c, r], -1), atol=1e-2)


def test_a_view_corresponds_to_itself_and_samples_respect_the_masks():
    cam = cameras.default_cameras()[0]
    h, w = 24, 32
    cam = dataclasses.replace(cam, width=w, height=h)
    mask = np.zeros((h, w), bool)
    mask[8:16, 10:20] = True
    depth = np.where(mask, 0.9, cam.far_m).astype(np.float32)
    view = don.ViewGeom(jnp.asarray(depth), jnp.asarray(mask), jnp.asarray(cam.T_world_cam,
                                                                          jnp.float32),
                        jnp.eye(4))
    s = jax.jit(lambda k: don.sample_pair(k, view, view, cam.focal_px, 50))(jax.random.key(1))
    assert bool(jnp.all(s.match_ok))
    np.testing.assert_array_equal(np.asarray(s.match_a), np.asarray(s.match_b))
    for uv in (s.match_a, s.nonmatch_b):
        assert mask[np.asarray(uv)[:, 1], np.asarray(uv)[:, 0]].all()
    assert not mask[np.asarray(s.background_b)[:, 1], np.asarray(s.background_b)[:, 0]].any()
    far = np.linalg.norm(np.asarray(s.nonmatch_b - s.match_b, float), axis=1) > 5.0
    np.testing.assert_array_equal(np.asarray(s.nonmatch_ok), far)


def _synthetic_bank(h=16, w=16):
    """Two instances of 3 views: textured images, a square object, identity poses."""
    rng = np.random.default_rng(0)
    cam = cameras.default_cameras()[0]
    mask = np.zeros((2, 3, h, w), bool)
    mask[..., 4:12, 4:12] = True
    return don.Bank(rgb=rng.integers(0, 255, (2, 3, h, w, 3), np.uint8),
                    depth_m=np.where(mask, 0.9, 10.0).astype(np.float32), mask=mask,
                    T_world_cam=np.tile(cam.T_world_cam.astype(np.float32), (2, 3, 1, 1)),
                    T_world_obj=np.tile(np.eye(4, dtype=np.float32), (2, 3, 1, 1)),
                    focal_px=np.float32(0.5 * h / np.tan(np.deg2rad(30.0))))


def test_training_runs_resumes_and_checkpoints_are_checked(tmp_path):
    cfg = don.DonTrainConfig.tiny(net=don.DonConfig(descriptor_dim=3, width=2, n_stages=1),
                                  steps=2, n_samples=16, ckpt_every=0)
    bank = _synthetic_bank()
    state, recs = don.train(cfg, bank, tmp_path, train_lib.RunOptions(max_steps=1))
    assert int(state.step) == 1 and np.isfinite(recs[-1]["loss"])
    state, recs = don.train(cfg, bank, tmp_path, train_lib.RunOptions(resume=True),
                            val_bank=bank)
    assert int(state.step) == 2
    ev = recs[-1]["eval"]  # the correspondence error at the end
    assert ev["n"] > 0 and 0.0 <= ev["within_5px"] <= 1.0 and ev["median_px"] >= 0.0
    loaded, cfg2 = don.load_checkpoint(tmp_path / "ckpt")
    assert cfg2 == cfg and int(loaded.step) == 2
    for a, b in zip(jax.tree_util.tree_leaves(loaded.params),
                    jax.tree_util.tree_leaves(state.params), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    with pytest.raises(ValueError, match="another config"):
        don.train(dataclasses.replace(cfg, lr=1.0), bank, tmp_path,
                  train_lib.RunOptions(resume=True))
    f = next((tmp_path / "ckpt").glob("params-*.npz"))
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.raises(ValueError, match="corrupted or truncated"):
        don.load_checkpoint(tmp_path / "ckpt")


def test_exported_weights_are_float16_inference_only_and_load_as_float32(tmp_path):
    """don.export_weights: the params alone, stored as float16 (the shipped format), load as
    float32 equal to the float16 rounding of the trained ones (rounding is the only change:
    relative error <= 2**-11, float16's unit roundoff), give descriptors within 1e-2 of the
    float32 network's on a tiny image, and refuse to be resumed."""
    cfg = don.DonTrainConfig.tiny(category="bowl")
    state = don.init_state(cfg)
    don.save_checkpoint(tmp_path / "run" / "ckpt", state, cfg)
    don.export_weights(tmp_path / "run" / "ckpt", tmp_path / "ship")
    assert not list((tmp_path / "ship").glob("opt_state-*"))
    loaded, cfg2 = don.load_checkpoint(tmp_path / "ship", params_only=True)
    assert cfg2 == cfg
    for a, b in zip(jax.tree_util.tree_leaves(loaded.params),
                    jax.tree_util.tree_leaves(state.params), strict=True):
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, np.asarray(b).astype(np.float16).astype(np.float32))
        np.testing.assert_allclose(a, b, rtol=2.0 ** -11, atol=1e-7)
    img = jax.random.uniform(jax.random.key(3), (16, 16, 3)) - 0.5
    d32 = don.descriptors(state.params, cfg.net, img)
    d16 = don.descriptors(loaded.params, cfg.net, img)
    np.testing.assert_allclose(d16, d32, atol=1e-2)
    with pytest.raises(ValueError, match="exported weights"):
        don.load_checkpoint(tmp_path / "ship")
    with pytest.raises(ValueError, match="dtype must be"):
        don.export_weights(tmp_path / "run" / "ckpt", tmp_path / "x", "int8")
