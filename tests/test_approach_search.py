"""The approach search of the simulated place check (envs/approach_search.py): the mug's variants
in closed form, the run layout and the choice rule, a search whose answer is known (a cube that
only a variant's release puts on the shelf), the selection and the execution using the chosen
variant, and the option's default (off: the earlier behaviour)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from envs import (
    approach_search,
    evaluation,
    motions,
    pipeline,
    policy_env,
    selection,
    sim_check,
    tasks,
)
from envs import scene as scene_lib
from envs.tasks import fixtures, mug_on_rack
from envs.tasks.protocol import ApproachVariant
from ndfjax import shapes
from tests.test_sim_check import _HALF, _ID, _RACK, _SHELF, _cube, _cube_poses

_TOL = 1e-12  # closed-form float64 geometry


def test_mug_variants_in_closed_form():
    """The nominal first (the task's pre-place offset, no release shift); the others: lengths
    along the peg, lines turned by the tilt angle within the stated planes, a start above, the
    release deeper along the peg (towards the pole) or lower."""
    d = fixtures.peg_axis_world(_RACK.rack_pos_world)[1]
    z = np.array([0.0, 0.0, 1.0])
    u = (z - d[2] * d) / np.linalg.norm(z - d[2] * d)
    s = np.cross(d, u)
    vs = {v.name: v for v in tasks.get("mug").variants(_RACK)}
    first = tasks.get("mug").variants(_RACK)[0]
    assert first.name == "nominal" and len(vs) == len(tasks.get("mug").variants(_RACK))
    np.testing.assert_allclose(first.preplace_offset_world,
                               tasks.get("mug").preplace_offset_world(_RACK), atol=_TOL)
    L = mug_on_rack.MUG_PREPLACE_ALONG_PEG_M
    for m in mug_on_rack.MUG_VARIANT_LENGTHS_M:
        np.testing.assert_allclose(vs[f"along_{1e2 * m:g}cm"].preplace_offset_world, m * d,
                                   atol=_TOL)
    tilt = np.deg2rad(mug_on_rack.MUG_VARIANT_TILT_DEG)
    for name, towards, across in (("up", u, s), ("down", -u, s), ("left", s, u),
                                  ("right", -s, u)):
        off = vs[f"tilt_{name}_{mug_on_rack.MUG_VARIANT_TILT_DEG:g}deg"].preplace_offset_world
        assert abs(np.linalg.norm(off) - L) < _TOL
        assert abs(np.arccos(np.dot(off, d) / L) - tilt) < 1e-9
        assert np.dot(off, towards) > 0 and abs(np.dot(off, across)) < _TOL
    np.testing.assert_allclose(vs["above_2cm"].preplace_offset_world,
                               L * d + [0, 0, mug_on_rack.MUG_VARIANT_ABOVE_M], atol=_TOL)
    np.testing.assert_allclose(vs["release_deeper_8mm"].release_shift_world,
                               -mug_on_rack.MUG_VARIANT_DEEPER_M * d, atol=_TOL)
    np.testing.assert_allclose(vs["release_lower_4mm"].release_shift_world,
                               [0, 0, -mug_on_rack.MUG_VARIANT_LOWER_M], atol=_TOL)
    # Deeper along the peg is towards the pole: the hole's distance from the pole axis shrinks.
    assert np.dot(vs["release_deeper_8mm"].release_shift_world, d) < 0
    # Shelf tasks define no variants: the nominal only.
    (only,) = tasks.get("bowl").variants(_SHELF)
    np.testing.assert_array_equal(only.preplace_offset_world,
                                  tasks.get("bowl").preplace_offset_world(_SHELF))


def test_a_task_whose_first_variant_is_not_nominal_is_refused():
    bad = dataclasses.replace(tasks.get("bowl"), approach_variants=lambda cfg: (
        ApproachVariant("x", np.array([0.0, 0.0, 0.2]), np.zeros(3)),))
    with pytest.raises(ValueError, match="must start with the nominal"):
        bad.variants(_SHELF)


def test_runs_are_candidates_by_variants_by_shifts():
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, 3] = [1.0, 2.0, 3.0]
    vs = (ApproachVariant("nominal", np.array([0.0, 0.0, 0.1]), np.zeros(3)),
          ApproachVariant("b", np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.01, 0.0])))
    shifts = sim_check.robust_shifts(0.005)
    T_runs, off = approach_search.variant_runs(T, vs, shifts)
    assert T_runs.shape == (2 * 2 * 7, 4, 4) and off.shape == (28, 3)
    for c in range(2):
        for v in range(2):
            for k in range(7):
                r = (c * 2 + v) * 7 + k
                want = T[c, :3, 3] + vs[v].release_shift_world + shifts[k]
                np.testing.assert_allclose(T_runs[r, :3, 3], want, atol=_TOL)
                np.testing.assert_array_equal(T_runs[r, :3, :3], T[c, :3, :3])
                np.testing.assert_array_equal(off[r], vs[v].preplace_offset_world)


def test_choice_rule():
    """Confirmed = the unshifted run passed; the most passing runs wins, the first on ties;
    none confirmed: the nominal, unconfirmed."""
    p = np.array([[True, False, False], [True, True, True], [False, True, True]])
    assert approach_search.choose(p) == (1, True)
    assert approach_search.choose(np.array([[True, True], [True, True]])) == (0, True)
    assert approach_search.choose(np.array([[False, True], [False, True]])) == (0, False)


def _bowl_with_onto_shelf_variant() -> tasks.Task:
    """The bowl task with one more variant: released moved from the mid-air pose onto the
    plate (a test task: an answer known in advance)."""
    on, air = _cube_poses()
    shift = on[:3, 3] - air[:3, 3]
    base = tasks.get("bowl")
    return dataclasses.replace(base, approach_variants=lambda cfg: (
        ApproachVariant("nominal", base.preplace_offset_world(cfg), np.zeros(3)),
        ApproachVariant("onto_shelf", base.preplace_offset_world(cfg), shift)))


def test_search_confirms_the_variant_that_puts_the_cube_on_the_shelf():
    """The cube planned on the shelf passes with the nominal approach (the shifted release
    would put it behind the shelf); planned in mid-air only the variant's release puts it on the
    plate: both candidates confirmed, the second with the variant, and apply_variants moves its
    T_rel there."""
    task = _bowl_with_onto_shelf_variant()
    obj = _cube()
    T_rel = _cube_poses() @ np.linalg.inv(obj.T_world_body)
    cfg = sim_check.SimCheckConfig(enabled=True, approach_search=True, search_robust_m=0.0)
    rank, summary, choice = approach_search.check_candidates(_SHELF, task, obj, T_rel,
                                                             np.array([0.2, 0.1]), cfg)
    assert rank.tolist() == [sim_check.RANK_PASSED, sim_check.RANK_PASSED]
    assert choice.variant_index.tolist() == [0, 1]
    assert summary["variant"] == {"0": "nominal", "1": "onto_shelf"}
    assert summary["confirmed"] == {"0": 1, "1": 1} and summary["n_runs"] == 4
    np.testing.assert_allclose((choice.T_rel[1] @ obj.T_world_body)[:3, 3],
                               _cube_poses()[0, :3, 3], atol=_TOL)
    np.testing.assert_array_equal(choice.T_rel[0], T_rel[0])
    np.testing.assert_array_equal(choice.preplace_offsets_world,
                                  np.stack([task.preplace_offset_world(_SHELF)] * 2))


def test_variant_offsets_match_the_nominal_call_bitwise():
    """simulate with every run's offset = approach_m along the direction reproduces the
    nominal call's final poses exactly (the search's path is the check's path)."""
    cfg = sim_check.SimCheckConfig(approach_m=0.05, settle_s=0.3)
    cm = sim_check.build_model(_SHELF, "bowl", _cube(), cfg)
    d = np.array([0.0, 0.0, 1.0])
    a = sim_check.simulate_c(cm, _cube_poses(), d, cfg)
    b = sim_check.simulate_c(cm, _cube_poses(), None, cfg, np.tile(0.05 * d, (2, 1)))
    np.testing.assert_array_equal(a, b)


def test_selection_plans_and_returns_the_chosen_offset(monkeypatch):
    """select_candidates returns the chosen place start's own offset (None without them), and
    the motion check plans each start with its own offset."""
    scene = scene_lib.build_scene(_SHELF, scene_lib.box_asset([0.03, 0.03, 0.03]))
    ik = selection.robot.ik_config_for_scene(scene)
    T_rel = np.tile(np.eye(4), (2, 1, 1))
    offs = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.08]])
    cfg = policy_env.SelectConfig(enabled=False)
    args = (scene, "bowl", np.eye(4)[None], np.zeros(1), T_rel, np.array([0.2, 0.1]),
            np.zeros((5, 3)), np.eye(4), cfg, ik)
    sel = policy_env.select_candidates(*args, preplace_offsets_world=offs)
    assert sel.place_index == 1
    np.testing.assert_array_equal(sel.preplace_offset_world, offs[1])
    assert policy_env.select_candidates(*args).preplace_offset_world is None
    seen = []
    monkeypatch.setattr(selection.robot, "place_waypoints",
                        lambda T, motion, off: (seen.append(off), (T, []))[1])
    monkeypatch.setattr(selection.robot, "entry_plan", lambda *a: (None, [], 0, None))
    motion = pipeline.motion_config(scene, pipeline.POLICY_MOTION)
    planner = selection._Planner(scene, policy_env.SelectConfig(), ik, motion, offs[0])
    planner.place(np.eye(4), None, 0.0, offs[1])
    planner.place(np.eye(4), None, 0.0)
    np.testing.assert_array_equal(seen[0], offs[1])
    np.testing.assert_array_equal(seen[1], offs[0])


def test_execution_uses_the_chosen_offset(monkeypatch):
    """execute_and_check hands the Selection's own pre-place offset to the execution (the task's
    when it has none), and motions.place_waypoints starts the place line there."""
    scene = scene_lib.build_scene(_SHELF, scene_lib.box_asset([0.03, 0.03, 0.03]))
    got = []

    class _Stop(Exception):
        pass

    def fake_execute(scene, task, choice, *a, **k):
        got.append(choice.preplace_offset_world)
        raise _Stop

    monkeypatch.setattr(pipeline, "execute", fake_execute)
    T = scene_lib.get_object_pose(scene)
    off = np.array([0.03, -0.02, 0.09])
    for own in (off, None):
        sel = selection.Selection(0, 0, np.eye(4), np.eye(4), np.eye(4), T, False, {}, 0, own)
        rec = policy_env.EpisodeRecord(trial=0, seed=0, task="bowl", pose_mode="upright",
                                       object_name="box")
        with pytest.raises(_Stop):
            policy_env.execute_and_check(scene, "bowl", rec, sel, policy_env.EpisodeConfig(), T,
                                         np.zeros((5, 3)), preclose_m=0.01)
    np.testing.assert_array_equal(got[0], off)
    np.testing.assert_array_equal(got[1], tasks.get("bowl").preplace_offset_world(_SHELF))
    T_place = np.eye(4)
    T_pre, _ = motions.place_waypoints(T_place, motions.MotionConfig(), off)
    np.testing.assert_allclose(T_pre[:3, 3], off, atol=_TOL)


def test_evaluation_trial_executes_the_chosen_variant(monkeypatch):
    """evaluation.execute_trial with the approach search: the mid-air candidate (lowest energy)
    is chosen with the variant that releases it on the shelf; the record names the variant,
    holds its pre-place offset and the moved place pose."""
    task = _bowl_with_onto_shelf_variant()
    monkeypatch.setitem(tasks.registry._REGISTRY, "bowl", task)
    spec = evaluation.make_trials("bowl", "upright", 1, seed=evaluation.DEV_SEED)[0]
    wcfg = evaluation.WorkerConfig(n_cloud_points=64, render_backend="raycast",
                                   render_downscale=8, select={"enabled": False},
                                   physical=False,
                                   sim_check={"enabled": True, "approach_search": True,
                                              "search_robust_m": 0.0})
    obs = evaluation.observe_trial((spec, wcfg))
    assert obs["cloud"] is not None
    c = obs["cloud"].mean(axis=0)
    obj = sim_check.object_from_pieces([shapes.CollisionPiece("box", c, _ID, np.full(3, _HALF))])
    T_rel = _cube_poses() @ np.linalg.inv(obj.T_world_body)
    Tg = np.eye(4)
    Tg[:3, :3] = np.diag([1.0, -1.0, -1.0])
    Tg[:3, 3] = c + [0.0, 0.0, 0.05]
    sol = {"T_world_tcp_grasp": Tg[None], "grasp_energy": np.zeros(1), "T_rel": T_rel,
           "place_energy": np.array([0.2, 0.1]), "solve_s": 0.0, "sim_object": obj,
           "sim_reconstruct_s": 0.0}
    rec = evaluation.execute_trial((spec, wcfg, obs, sol, None))
    assert rec["failure_stage"] != "error", rec["detail"]
    assert rec["place_index"] == 1 and rec["selection"]["approach_variant"] == "onto_shelf"
    np.testing.assert_allclose(rec["selection"]["preplace_offset_world"],
                               task.preplace_offset_world(_SHELF), atol=_TOL)
    # The executed place is the mid-air one moved by the variant's release shift (onto the plate).
    T0 = np.asarray(rec["poses"]["T_world_obj_start"])
    want = T_rel[1] @ T0
    want[:3, 3] += _cube_poses()[0, :3, 3] - _cube_poses()[1, :3, 3]
    np.testing.assert_allclose(rec["poses"]["T_world_obj_place"], want, atol=1e-9)


def test_option_is_off_by_default_and_needs_the_sim_check(tmp_path):
    """--approach-search off (default): the config, the worker's check settings and the row
    label are the earlier ones; on: recorded and labelled; without --sim-check on: refused."""
    from experiments import evaluate

    out = ["--out-dir", str(tmp_path), "--seed", "0"]
    (sc,) = evaluate.parse_args(["--sim-check", "on", *out])
    (both,) = evaluate.parse_args(["--sim-check", "on", "--approach-search", "on", *out])
    assert not sc.approach_search and both.approach_search
    assert evaluation._sim_check_fields(sc) == {"enabled": True}  # the earlier dict
    assert sim_check.SimCheckConfig(**evaluation._sim_check_fields(both)).approach_search
    assert not sim_check.SimCheckConfig().approach_search
    label = evaluation.row_label(dataclasses.asdict(both))
    assert "approach" in label.split()
    assert evaluation.row_label(dataclasses.asdict(sc)) == label.replace(" approach", "")
    with pytest.raises(ValueError, match="needs sim_check"):
        evaluation.EvalConfig(approach_search=True)
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--approach-search", "on", *out])
    with pytest.raises(ValueError, match="robust_m"):
        sim_check.SimCheckConfig(approach_search=True, robust_m=0.01)


@pytest.mark.slow
def test_mjx_runs_the_variants_as_more_rows():
    """The search's runs (candidates x variants, own offsets) in MJX give the same pass/fail as
    in C MuJoCo (the compile is most of the time on a CPU)."""
    pytest.importorskip("mujoco.mjx")
    task = _bowl_with_onto_shelf_variant()
    obj = _cube()
    T_rel = _cube_poses() @ np.linalg.inv(obj.T_world_body)
    cfg = sim_check.SimCheckConfig(enabled=True, approach_search=True, search_robust_m=0.0,
                                   max_boxes=2, settle_s=1.0)
    outs = [approach_search.check_candidates(_SHELF, task, obj, T_rel, np.array([0.2, 0.1]),
                                             dataclasses.replace(cfg, backend=b))
            for b in ("c", "mjx")]
    (rank_c, summ_c, _), (rank_x, summ_x, _) = outs
    assert rank_c.tolist() == rank_x.tolist() == [sim_check.RANK_PASSED] * 2
    assert summ_c["variant"] == summ_x["variant"] == {"0": "nominal", "1": "onto_shelf"}
