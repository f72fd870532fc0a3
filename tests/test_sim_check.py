"""The simulated place check (envs/sim_check.py): cases with a known physical answer, the
candidate order it gives the selection, the evaluation flag, and MJX against C MuJoCo."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from envs import evaluation, sim_check
from envs import scene as scene_lib
from envs.tasks import fixtures
from ndfjax import shapes

_ID = np.array([1.0, 0.0, 0.0, 0.0])
_HALF = 0.03  # a 6 cm cube
_SHELF = scene_lib.SceneConfig(task="bowl")
_RACK = scene_lib.SceneConfig(task="mug")


def _cube() -> sim_check.SimObject:
    return sim_check.object_from_pieces([shapes.CollisionPiece("box", np.zeros(3), _ID,
                                                               np.full(3, _HALF))])


def _cube_poses() -> np.ndarray:
    """On the shelf plate (1 mm above), and in mid-air 25 cm in front of the shelf."""
    x, y, top = _SHELF.shelf_pos_world
    T = np.tile(np.eye(4), (2, 1, 1))
    T[0, :3, 3] = [x, y + 0.02, top + _HALF + 0.001]
    T[1, :3, 3] = [x, y + 0.25, top + 0.15]
    return T


@pytest.mark.parametrize("approach_m", [0.0, 0.05])
def test_cube_on_shelf_stands_and_cube_in_mid_air_falls(approach_m):
    """Released on the plate (after a carried approach from above, or at rest), the cube
    stands: it passes; released in the air beside the shelf it falls to the table: fails."""
    cfg = sim_check.SimCheckConfig(approach_m=approach_m)
    cm = sim_check.build_model(_SHELF, "bowl", _cube(), cfg)
    on, air = sim_check.simulate(cm, _cube_poses(), [0.0, 0.0, 1.0], _SHELF, "bowl", cfg)
    assert on.success and on.reason == ""
    # It stayed where it was released: within 2 mm (contact settling), and did not turn.
    np.testing.assert_allclose(on.T_world_body_final[:3, 3], _cube_poses()[0, :3, 3], atol=2e-3)
    assert not air.success and air.reason == "not_on_fixture"
    assert air.T_world_body_final[2, 3] < _HALF + 0.005  # on the table top (z = 0)


def _ring_pieces() -> list:
    """A square ring (inner half width 2 cm) in its own frame, the hole along z."""
    a, t, w = 0.024, 0.004, 0.01
    return [shapes.CollisionPiece("box", np.array(p), _ID, np.array(s)) for p, s in (
        ((a, 0, 0), (t, a + t, w)), ((-a, 0, 0), (t, a + t, w)),
        ((0, a, 0), (a + t, t, w)), ((0, -a, 0), (a + t, t, w)))]


def _ring_on_peg_pose(shift_m: float) -> np.ndarray:
    """The ring's hole around the peg, 11 cm out from the pole, shifted across by shift_m."""
    origin, d = fixtures.peg_axis_world(_RACK.rack_pos_world)
    x = np.array([0.0, 0.0, 1.0]) - d[2] * d
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(d, x), d], axis=1)
    T[:3, 3] = origin + 0.11 * d + [shift_m, 0.0, 0.0]
    return T


def test_ring_around_the_peg_hangs_and_ring_beside_it_falls():
    """A ring released around the peg, after a carried approach along the peg, hangs (touches
    the rack, well above its base); the same ring 6 cm beside the peg falls."""
    cfg = sim_check.SimCheckConfig(approach_m=0.04)
    obj = sim_check.object_from_pieces(_ring_pieces())
    cm = sim_check.build_model(_RACK, "mug", obj, cfg)
    _, d = fixtures.peg_axis_world(_RACK.rack_pos_world)
    T = np.stack([_ring_on_peg_pose(0.0), _ring_on_peg_pose(0.06)])
    hung, beside = sim_check.simulate(cm, T, d, _RACK, "mug", cfg)
    assert hung.success, hung.reason
    assert not beside.success and beside.reason in ("fell_below_fixture", "touches_table",
                                                    "not_on_fixture")


def test_check_candidates_ranks_and_selection_order():
    """check_candidates simulates the lowest-energy finite candidates (rank passed / failed),
    leaves the rest unchecked; select_candidates then takes the passing one although a failing
    one has lower energy (with selection off too: the rank goes before energy)."""
    from envs import policy_env, robot

    obj = _cube()
    T_good, T_air = _cube_poses() @ np.linalg.inv(obj.T_world_body)  # T_rel of the observed
    T_rel = np.stack([T_air, T_good, T_air, np.full((4, 4), np.nan)])
    energy = np.array([0.1, 0.2, 0.3, np.inf])
    cfg = sim_check.SimCheckConfig(enabled=True, approach_m=0.0, max_candidates=2)
    rank, summary = sim_check.check_candidates(_SHELF, "bowl", obj, T_rel, energy, cfg)
    assert rank.tolist() == [sim_check.RANK_FAILED, sim_check.RANK_PASSED,
                             sim_check.RANK_UNCHECKED, sim_check.RANK_UNCHECKED]
    assert summary["simulated"] == 2 and summary["passed"] == 1
    assert summary["reasons"] == {"0": "not_on_fixture", "1": ""}
    scene = scene_lib.build_scene(_SHELF, scene_lib.box_asset([0.03, 0.03, 0.03]))
    ik = robot.ik_config_for_scene(scene)
    grasp = np.eye(4)[None]
    cloud = np.zeros((10, 3)) + [0.0, 0.0, 0.03]
    for sel_cfg in (policy_env.SelectConfig(enabled=False),
                    policy_env.SelectConfig(check_ik=False, min_cloud_between_pads=0,
                                            max_cloud_in_hand=100, collision_margin_m=-1.0)):
        with_check = policy_env.select_candidates(scene, "bowl", grasp, np.zeros(1), T_rel,
                                                  energy, cloud, np.eye(4), sel_cfg, ik,
                                                  place_rank=rank)
        without = policy_env.select_candidates(scene, "bowl", grasp, np.zeros(1), T_rel, energy,
                                               cloud, np.eye(4), sel_cfg, ik)
        assert with_check.place_index == 1, sel_cfg
        assert without.place_index != 1, sel_cfg


def test_sim_check_flag_is_recorded_and_labelled(tmp_path):
    """--sim-check on reaches the EvalConfig, the result config and the row label; off (the
    default) keeps the old label; DON has no reconstruction and is refused."""
    from experiments import evaluate

    out = ["--out-dir", str(tmp_path), "--seed", "0"]
    (on,) = evaluate.parse_args(["--sim-check", "on", *out])
    (off,) = evaluate.parse_args(out)
    assert on.sim_check and not off.sim_check
    assert dataclasses.asdict(on)["sim_check"] is True
    label_on = evaluation.row_label(dataclasses.asdict(on))
    assert "simcheck" in label_on.split()
    assert evaluation.row_label(dataclasses.asdict(off)) == label_on.replace(" simcheck", "")
    with pytest.raises(ValueError, match="sim_check"):
        evaluation.EvalConfig(method="don", sim_check=True)


def test_config_and_box_budget_are_checked():
    with pytest.raises(ValueError, match="level"):
        sim_check.SimCheckConfig(level=1.0)
    with pytest.raises(ValueError, match="backend"):
        sim_check.SimCheckConfig(backend="gpu")
    with pytest.raises(ValueError, match="raise max_boxes"):
        sim_check.pad_pieces(_ring_pieces(), 3)
    # A grid with a 3 x 3 x 40 occupied column at a fine voxel: coarsened until it fits 2 boxes.
    occ = np.zeros((6, 6, 44), np.float32)
    occ[1:4, 1:4, 2:42] = 1.0
    from ndfjax import reconstruct

    grid = reconstruct.Grid(occ, np.zeros(3), 0.002)
    fine = sim_check.object_from_grid(grid, sim_check.SimCheckConfig(voxel_m=0.002))
    assert len(fine.pieces) == 1
    with pytest.raises(ValueError, match="nothing to simulate"):
        sim_check.object_from_grid(reconstruct.Grid(occ * 0, np.zeros(3), 0.002),
                                   sim_check.SimCheckConfig())


@pytest.mark.slow
def test_mjx_and_c_mujoco_agree_on_the_cubes():
    """The MJX backend (vmapped, padded to max_boxes) gives the same pass/fail as C MuJoCo."""
    pytest.importorskip("mujoco.mjx")
    cfg_c = sim_check.SimCheckConfig(approach_m=0.05, max_boxes=2, settle_s=1.0)
    cfg_x = dataclasses.replace(cfg_c, backend="mjx")
    obj, T = _cube(), _cube_poses()
    out_c = sim_check.simulate(sim_check.build_model(_SHELF, "bowl", obj, cfg_c), T,
                               [0.0, 0.0, 1.0], _SHELF, "bowl", cfg_c)
    cm_x = sim_check.build_model(_SHELF, "bowl", obj, cfg_x, n_pieces=cfg_x.max_boxes)
    out_x = sim_check.simulate(cm_x, T, [0.0, 0.0, 1.0], _SHELF, "bowl", cfg_x)
    assert [o.success for o in out_x] == [o.success for o in out_c] == [True, False]
    # Same resting place within 5 mm (MJX's solver differs from C MuJoCo's in detail).
    for a, b in zip(out_c, out_x, strict=True):
        np.testing.assert_allclose(a.T_world_body_final[:3, 3], b.T_world_body_final[:3, 3],
                                   atol=5e-3)


def test_cloud_cells_are_added_to_the_network_occupancy():
    """with_cloud sets cells holding >= min_points observed points to 1 (a thin handle the
    network misses), leaves the others, ignores points outside the grid; 0 changes nothing."""
    from ndfjax import reconstruct

    occ = np.full((4, 4, 4), 0.1, np.float32)
    grid = reconstruct.Grid(occ, np.zeros(3), 0.01)
    cloud = np.array([[0.0, 0.0, 0.0], [0.001, 0.0, 0.0], [0.02, 0.01, 0.03], [0.5, 0.5, 0.5]])
    one = sim_check.with_cloud(grid, cloud, 1).occ
    assert one[0, 0, 0] == 1.0 and one[2, 1, 3] == 1.0 and np.sum(one == 1.0) == 2
    two = sim_check.with_cloud(grid, cloud, 2).occ
    assert two[0, 0, 0] == 1.0 and np.sum(two == 1.0) == 1
    np.testing.assert_array_equal(sim_check.with_cloud(grid, cloud, 0).occ, occ)


def test_robust_check_rejects_a_place_at_the_shelf_edge():
    """A cube whose centre is 2 cm inside the plate's front edge stands; moved 2.5 cm forward
    (one of the robust runs) its centre is past the edge and it tips off: robust_m = 0.025
    rejects the place, robust_m = 0 accepts it."""
    obj = _cube()
    x, y, top = _SHELF.shelf_pos_world
    T = np.eye(4)
    T[:3, 3] = [x, y + scene_lib.SHELF_PLATE_HALF[1] - 0.02, top + _HALF + 0.001]
    T_rel = (T @ np.linalg.inv(obj.T_world_body))[None]
    for robust_m, want in ((0.0, sim_check.RANK_PASSED), (0.025, sim_check.RANK_FAILED)):
        cfg = sim_check.SimCheckConfig(approach_m=0.0, robust_m=robust_m)
        rank, _ = sim_check.check_candidates(_SHELF, "bowl", obj, T_rel, np.zeros(1), cfg)
        assert rank[0] == want, robust_m


def test_evaluation_trial_runs_the_check_and_records_it():
    """evaluation.execute_trial with WorkerConfig.sim_check on: the place start the simulation
    passes is executed although the failing one has lower energy, and the record holds the
    check's summary and time. (A cube stands in for the reconstruction, as a stand-in solution
    for the solve: phase 2 runs in the main process.)"""
    spec = evaluation.make_trials("bowl", "upright", 1, seed=evaluation.DEV_SEED)[0]
    wcfg = evaluation.WorkerConfig(n_cloud_points=64, render_backend="raycast",
                                   render_downscale=8, select={"enabled": False},
                                   physical=False, sim_check={"enabled": True,
                                                              "approach_m": 0.0})
    obs = evaluation.observe_trial((spec, wcfg))
    assert obs["cloud"] is not None
    c = obs["cloud"].mean(axis=0)
    obj = sim_check.object_from_pieces([shapes.CollisionPiece("box", c, _ID, np.full(3, _HALF))])
    T_rel = _cube_poses() @ np.linalg.inv(obj.T_world_body)  # [on the shelf, in mid-air]
    Tg = np.eye(4)
    Tg[:3, :3] = np.diag([1.0, -1.0, -1.0])
    Tg[:3, 3] = c + [0.0, 0.0, 0.05]
    sol = {"T_world_tcp_grasp": Tg[None], "grasp_energy": np.zeros(1), "T_rel": T_rel,
           "place_energy": np.array([0.2, 0.1]), "solve_s": 0.0, "sim_object": obj,
           "sim_reconstruct_s": 0.0}
    rec = evaluation.execute_trial((spec, wcfg, obs, sol, None))
    assert rec["failure_stage"] != "error", rec["detail"]
    assert rec["place_index"] == 0  # energy alone would take 1
    assert rec["selection"]["sim_check"]["reasons"] == {"1": "not_on_fixture", "0": ""}
    assert "sim_check" in rec["timings"]


def _peg_frame_pose(offset_across_m: float) -> np.ndarray:
    """A pose whose axes are (u: up across the peg, d x u, d: along the peg), 11 cm out on the
    peg and offset_across_m above its axis along u."""
    T = _ring_on_peg_pose(0.0)
    T[:3, 3] += offset_across_m * T[:3, 0]
    return T


def test_rigid_carry_stops_where_the_box_meets_the_peg():
    """A cube (1 cm half side, faces across the peg) carried rigidly from 6 cm above the peg
    straight down onto its axis is blocked: released at the last pose whose penetration is
    within block_depth_m, i.e. its centre R + h - block_depth_m from the peg axis, to one step
    of the line (closed form: a box face against the capsule's side). Without blocking it is
    set at the goal (inside the peg)."""
    h, depth, n = 0.01, 0.002, 300
    obj = sim_check.object_from_pieces([shapes.CollisionPiece("box", np.zeros(3), _ID,
                                                              np.full(3, h))])
    cfg = sim_check.SimCheckConfig(carry="rigid", block_depth_m=depth)
    cm = sim_check.build_model(_RACK, "mug", obj, cfg)
    T_goal = _peg_frame_pose(0.0)
    T_start = _peg_frame_pose(0.06)
    q0, q1 = sim_check._pose_qpos(T_start), sim_check._pose_qpos(T_goal)
    d = sim_check.mujoco.MjData(cm.model)
    steps = sim_check.carry_rigid(cm, d, q0, q1, n, depth)
    assert 0 < steps < n
    across = float(np.dot(d.qpos[cm.qpos_adr:cm.qpos_adr + 3] - T_goal[:3, 3], T_goal[:3, 0]))
    want, step = scene_lib.RACK_PEG_RADIUS + h - depth, 0.06 / n
    assert want - 1e-6 <= across <= want + step + 1e-6, (across, want)
    assert not d.qvel.any()  # released at rest
    d2 = sim_check.mujoco.MjData(cm.model)
    assert sim_check.carry_rigid(cm, d2, q0, q1, n, 0.0) == n
    np.testing.assert_allclose(d2.qpos[cm.qpos_adr:cm.qpos_adr + 7], q1)


def test_rigid_carry_threads_a_ring_along_the_peg_and_is_blocked_across_it():
    """The ring carried along the peg (its hole clear of the peg all the way) is not blocked
    and hangs; carried sideways across the peg (in its own plane), its side bar meets the peg:
    blocked beside it, released there, and the ring falls past the peg; not blocked, the same
    line sets it at its place through the peg, where it hangs (docs/SIM_CHECK.md "Carry
    models")."""
    cfg = sim_check.SimCheckConfig(carry="rigid", block_depth_m=0.003, approach_m=0.04)
    obj = sim_check.object_from_pieces(_ring_pieces())
    cm = sim_check.build_model(_RACK, "mug", obj, cfg)
    T = np.stack([_ring_on_peg_pose(0.0)] * 2)
    _, d = fixtures.peg_axis_world(_RACK.rack_pos_world)
    offsets = np.stack([0.12 * d, 0.08 * T[1, :3, 1]])  # along the peg; from 8 cm beside it
    along, across = sim_check.simulate(cm, T, None, _RACK, "mug", cfg, offsets)
    assert along.success, along.reason
    assert not across.success
    # Not blocked, the rigid ring is set at its place through the peg, and hangs there.
    rigid_unblocked = dataclasses.replace(cfg, block_depth_m=0.0)
    assert sim_check.simulate(cm, T[1:], None, _RACK, "mug", rigid_unblocked,
                              offsets[1:])[0].success


def test_carry_options_are_checked():
    with pytest.raises(ValueError, match="carry"):
        sim_check.SimCheckConfig(carry="stiff")
    with pytest.raises(ValueError, match="block_depth_m needs carry='rigid'"):
        sim_check.SimCheckConfig(block_depth_m=0.003)
    with pytest.raises(ValueError, match="C backend only"):
        sim_check.SimCheckConfig(carry="rigid", backend="mjx")


def test_mesh_pieces_simulate_as_the_box_and_are_refused_padded():
    """build_model takes a convex mesh piece (the true-shape diagnostic): a cube given as its 8
    vertices stands on the shelf and falls in mid-air as the box cube does, and comes to rest
    where the box does (2 mm: contact settling); padding (MJX) refuses non-box pieces."""
    corners = _HALF * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)],
                               np.float64)
    mesh = sim_check.SimObject((shapes.CollisionPiece("mesh", np.zeros(3), _ID, np.zeros(3),
                                                      corners),), np.eye(4), 0.0)
    cfg = sim_check.SimCheckConfig(approach_m=0.0)
    out_mesh = sim_check.simulate(sim_check.build_model(_SHELF, "bowl", mesh, cfg),
                                  _cube_poses(), [0.0, 0.0, 1.0], _SHELF, "bowl", cfg)
    out_box = sim_check.simulate(sim_check.build_model(_SHELF, "bowl", _cube(), cfg),
                                 _cube_poses(), [0.0, 0.0, 1.0], _SHELF, "bowl", cfg)
    assert [o.success for o in out_mesh] == [o.success for o in out_box] == [True, False]
    np.testing.assert_allclose(out_mesh[0].T_world_body_final[:3, 3],
                               out_box[0].T_world_body_final[:3, 3], atol=2e-3)
    with pytest.raises(ValueError, match="mesh"):
        sim_check.build_model(_SHELF, "bowl", mesh, cfg, n_pieces=4)
