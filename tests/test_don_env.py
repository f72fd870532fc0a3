"""DON in the MuJoCo world: correspondences between renders of a known box, and the DON policy in
the evaluation (`--method don`) end to end with random weights. Needs OpenGL (MUJOCO_GL=egl)."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import don_data, don_policy
from envs import scene as scene_lib
from ndfjax import cameras, don

_PX_TOL = 1.0  # "within a pixel": the correspondence is rounded to a pixel (<= 0.71 px) and
# the rendered depth is float32 (sub-millimetre at 1 m, a few hundredths of a pixel)
HALF = np.array([0.05, 0.04, 0.03])  # the box's half extents, metres


def _pose(yaw, xy):
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:2, 3] = xy
    return T


def _view(views, v):
    return don.ViewGeom(*(jnp.asarray(getattr(views, f)[v]) for f in
                          ("depth_m", "mask", "T_world_cam", "T_world_obj")))


def _face_pixels(views, v, axis, sign):
    """Object pixels of view v whose ray meets the box face {x_axis = sign * half} first (ray /
    plane intersection in the object frame: geometry, not the rendered depth), away from the
    face's edges, with the face point (object frame)."""
    _, h, w = views.depth_m.shape
    cam = cameras.CameraSpec("c", views.T_world_cam[v].astype(np.float64), width=w, height=h)
    rows, cols = np.nonzero(views.mask[v])
    d_world = cameras.pixel_directions_cam(cam, np.stack([cols, rows], -1)) @ cam.R_world_cam.T
    T_obj_world = np.linalg.inv(views.T_world_obj[v].astype(np.float64))
    o = T_obj_world[:3, :3] @ cam.position_world + T_obj_world[:3, 3]
    d = d_world @ T_obj_world[:3, :3].T
    plane = HALF[axis] * sign + (HALF[2] if axis == 2 else 0.0)  # the box bottom is at z = 0
    t = (plane - o[axis]) / d[:, axis]
    p = o + t[:, None] * d  # object frame, box centre at (0, 0, HALF_z)
    q = np.abs(p - [0.0, 0.0, HALF[2]])
    others = [i for i in range(3) if i != axis]
    inside = np.all(q[:, others] < 0.7 * HALF[others], axis=1) & (t > 0)
    # The face is seen (not hidden behind another face) where its depth agrees with the render.
    depth = t * 1.0  # directions have camera z = -1, so t is the z-depth
    seen = np.abs(views.depth_m[v][rows, cols] - depth) < 2e-3
    keep = inside & seen
    return np.stack([cols[keep], rows[keep]], -1), p[keep]


def test_correspondences_between_two_renders_of_a_box_agree_with_geometry():
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="bowl"), scene_lib.box_asset(HALF))
    scene_lib.reset_to_home(scene, _pose(0.3, (0.02, -0.01)))
    va = don_data.render_views(scene, downscale=2)
    scene_lib.reset_to_home(scene, _pose(0.3 + np.pi, (-0.03, 0.02)))  # turned half a turn
    vb = don_data.render_views(scene, downscale=2)
    # Colour and mask come from one renderer: the mask's pixels have the object's red.
    rgb = va.rgb[0].astype(float)
    obj = rgb[va.mask[0]].mean(axis=0)
    assert obj[0] > 1.5 * obj[1] and obj[0] > 1.5 * obj[2], obj
    view_a, view_b = _view(va, 0), _view(vb, 0)
    _, h, w = va.depth_m.shape
    cam_b = cameras.CameraSpec("b", vb.T_world_cam[0].astype(np.float64), width=w, height=h)
    corr = jax.jit(jax.vmap(lambda uv: don.correspondence(uv, view_a, view_b, va.focal_px)))

    # The top face is seen in both views: every pixel corresponds, where geometry says.
    uv_a, p_obj = _face_pixels(va, 0, 2, +1)
    assert len(uv_a) > 50
    uv_b, ok = corr(jnp.asarray(uv_a, jnp.int32))
    assert bool(jnp.all(ok))
    uv_true, _ = cameras.project_world(cam_b, p_obj @ vb.T_world_obj[0][:3, :3].T
                                       + vb.T_world_obj[0][:3, 3])
    err = np.linalg.norm(np.asarray(uv_b) - uv_true, axis=1)
    assert err.max() <= _PX_TOL, err.max()

    # A side face seen in A faces away from the camera in B (half a turn): occluded, no match.
    hidden = 0
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        uv_a, _ = _face_pixels(va, 0, axis, sign)
        if len(uv_a) < 10:
            continue
        n_world_b = vb.T_world_obj[0][:3, :3] @ (np.eye(3)[axis] * sign)
        c_world_b = vb.T_world_obj[0][:3, :3] @ (np.eye(3)[axis] * sign * HALF[axis]
                                                 + [0, 0, HALF[2]]) + vb.T_world_obj[0][:3, 3]
        if n_world_b @ (cam_b.position_world - c_world_b) < 0:  # back-facing in B
            _, ok = corr(jnp.asarray(uv_a, jnp.int32))
            assert not bool(jnp.any(ok))
            hidden += len(uv_a)
    assert hidden > 10


def _tiny_weights(root, category):
    cfg = don.DonTrainConfig.tiny(category=category)
    don.save_checkpoint(root / category / "ckpt", don.init_state(cfg), cfg)
    return cfg


def test_don_policy_keypoints_and_candidates(tmp_path):
    from envs import demonstrator, don_policy

    _tiny_weights(tmp_path, "mug")
    params, cfg = don_policy.load_weights(tmp_path, "mug")
    with pytest.raises(ValueError, match="not 'bowl'"):
        don_policy.load_weights(tmp_path / "mug", "bowl")
    with pytest.raises(ValueError, match="no DON checkpoint"):
        don_policy.load_weights(tmp_path, "bowl")
    demo = demonstrator.load_demos("demos/mug", "mug")[0]
    names, pts, desc, ok = don_policy.demo_keypoints(demo, params, cfg.net, 4, "mug")
    assert len(names) == len(pts) == len(desc) == len(ok) and ok.sum() >= 3
    # Snapped keypoints are seen object points, near their semantic positions.
    _, kp_obj = don_policy.semantic_keypoints(demo.params)
    kp = kp_obj @ demo.T_world_obj_start[:3, :3].T + demo.T_world_obj_start[:3, 3]
    assert np.all(np.linalg.norm(pts - kp, axis=1)[ok] < don_policy.SNAP_MAX_M)
    # Registration of the demo onto itself (same views): the identity, zero residual, and the
    # demonstrated grasp comes back unchanged.
    targets = don_policy.DonTargets(params, cfg.net, 4, names, pts[None], desc[None], ok[None],
                                    demo.T_world_tcp_grasp[None], demo.T_place_rel[None])
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"),
                                  scene_lib.object_asset_from_shape(demo.params))
    scene_lib.reset_to_home(scene, demo.T_world_obj_start)
    sol = don_policy.solve_trial(targets, don_data.render_views(scene, 4))
    assert sol["T_world_tcp_grasp"].shape == (1, 4, 4) and sol["place_energy"].shape == (1,)
    if sol["grasp_energy"][0] < 1e-6:  # random weights: every keypoint found its own pixel
        np.testing.assert_allclose(sol["T_world_tcp_grasp"][0], demo.T_world_tcp_grasp,
                                   atol=1e-6)
    assert np.all(np.isfinite(sol["grasp_energy"]))


def test_evaluate_method_don_one_trial_end_to_end(tmp_path, monkeypatch):
    from envs import don_policy
    from experiments import evaluate as evaluate_cli

    _tiny_weights(tmp_path / "w", "mug")
    demos = tmp_path / "demos"
    demos.mkdir()
    for f in ("demo_00.npz", "demo_01.npz"):
        shutil.copy(f"demos/mug/{f}", demos / f)
    out = tmp_path / "res"
    cfgs = evaluate_cli.parse_args(["--task", "mug", "--pose", "upright", "--trials", "1",
                                    "--seeds", "1", "--teleport-only", "--method", "don",
                                    "--don-weights", str(tmp_path / "w"), "--demos", str(demos),
                                    "--render-backend", "raycast", "--max-ik-checks", "2",
                                    "--out-dir", str(out)])
    cfgs = [dataclasses.replace(c, render_downscale=8) for c in cfgs]
    monkeypatch.setattr(don_policy, "SHIPPED_DIR", tmp_path / "none")
    with pytest.raises(SystemExit):
        evaluate_cli.parse_args(["--method", "don"])  # no --don-weights, none shipped
    [summary] = evaluate_cli.run_cells(cfgs)
    assert summary["n"] == 1 and summary["errors"] == 0, summary["first_error"]
    data = json.loads((out / "eval_mug_upright_don_s1.json").read_text())
    assert data["config"]["method"] == "don" and len(data["records"]) == 1
    # "retry tilt": the mug's place retries and the grasp tilts are on by default (row_label).
    assert ("| don mug upright gpu select retry tilt | test 1 | 1 |"
            in (out / "RESULTS_TABLE.md").read_text())


def _oracle_descriptors(params, net_cfg, views):
    """Perfect descriptors: each pixel's object-frame coordinates (what a trained DON aims at)."""
    _, h, w = views.depth_m.shape
    rows, cols = np.mgrid[0:h, 0:w]
    out = []
    for v in range(views.depth_m.shape[0]):
        cam = cameras.CameraSpec("c", views.T_world_cam[v].astype(np.float64), width=w, height=h)
        p_cam = cameras.pixel_directions_cam(cam, np.stack([cols, rows], -1)) * \
            views.depth_m[v][..., None]
        p_world = p_cam @ cam.R_world_cam.T + cam.position_world
        T_obj_world = np.linalg.inv(views.T_world_obj[v])
        out.append(p_world @ T_obj_world[:3, :3].T + T_obj_world[:3, 3])
    return np.stack(out).astype(np.float32)


def test_don_policy_with_perfect_descriptors_carries_the_demo_to_the_moved_object(monkeypatch):
    """With descriptors that are object coordinates, registration recovers the object's motion,
    and the candidates put the gripper where it grasped the demo object and the object where
    the demo placed it."""
    from envs import demonstrator, don_policy

    monkeypatch.setattr(don_policy, "view_descriptors", _oracle_descriptors)
    demo = demonstrator.load_demos("demos/mug", "mug")[0]
    names, pts, desc, ok = don_policy.demo_keypoints(demo, None, None, 2, "mug")
    targets = don_policy.DonTargets(None, None, 2, names, pts[None], desc[None], ok[None],
                                    demo.T_world_tcp_grasp[None], demo.T_place_rel[None])
    motion = _pose(0.6, (0.04, -0.03))  # world-frame motion of the object: a yaw and a shift
    T_test = motion @ demo.T_world_obj_start
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"),
                                  scene_lib.object_asset_from_shape(demo.params))
    scene_lib.reset_to_home(scene, T_test)
    sol = don_policy.solve_trial(targets, don_data.render_views(scene, 2))
    # Tolerances: keypoints are pixels of 320x240 views (~4 mm at 0.9 m), some seen from
    # another side after the yaw; a centimetre and a few degrees is a pick-and-place scale.
    T_est = sol["T_test_demo"][0]
    np.testing.assert_allclose(T_est[:3, 3], motion[:3, 3], atol=0.01)
    ang = np.degrees(np.arccos(np.clip((np.trace(T_est[:3, :3].T @ motion[:3, :3]) - 1) / 2,
                                       -1, 1)))
    assert ang < 5.0, ang
    assert sol["grasp_energy"][0] < 0.01
    T_obj_tcp_demo = np.linalg.inv(demo.T_world_obj_start) @ demo.T_world_tcp_grasp
    T_obj_tcp = np.linalg.inv(T_test) @ sol["T_world_tcp_grasp"][0]
    np.testing.assert_allclose(T_obj_tcp[:3, 3], T_obj_tcp_demo[:3, 3], atol=0.015)
    T_place = sol["T_rel"][0] @ T_test
    np.testing.assert_allclose(T_place[:3, 3], demo.T_world_obj_place[:3, 3], atol=0.015)


def test_shipped_networks_load_and_find_correspondences_on_unseen_instances():
    """The shipped DON weights (ndfjax/weights/don/, trained on the GPU in session 15): each
    category's network loads as float32 with its own category, and the mug's finds true
    correspondences between renders of two training-split instances it never saw (after the
    training bank and the held-out check's instances). The reference is geometry, not the
    network: the true match of each sampled pixel comes from depth and the known object motion
    (`don.correspondence_error`). Measured on this draw of pairs: 31.5 % of the 219 true matches
    within 5 px for the shipped network (median 8.0 px), 9.6 % for a random one (12.1 px); the
    bar, twice the random network's fraction, lies 3.9 binomial standard deviations (0.031)
    below the shipped value."""
    for cat in ("mug", "bowl", "bottle"):
        params, cfg = don_policy.load_weights("", cat)
        assert cfg.category == cat
        assert all(a.dtype == np.float32 for a in jax.tree_util.tree_leaves(params))
    params, cfg = don_policy.load_weights("", "mug")
    unseen = dataclasses.replace(cfg, n_instances=2, n_poses=2,
                                 instance_start=cfg.n_instances + cfg.n_val_instances)
    bank = jax.tree_util.tree_map(jnp.asarray, don_data.make_bank(unseen, progress=False))
    err = jax.jit(lambda p: don.correspondence_error(p, unseen, bank, jax.random.key(0),
                                                     n_pairs=4, n_samples=128))
    shipped, rand = err(params), err(don.init(jax.random.key(0), cfg.net))
    assert int(shipped["n"]) > 100  # enough true matches for the fractions to mean something
    assert float(shipped["within_5px"]) > 2.0 * float(rand["within_5px"]), (shipped, rand)
    assert float(shipped["median_px"]) < float(rand["median_px"]), (shipped, rand)
