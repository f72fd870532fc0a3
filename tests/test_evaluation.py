"""Evaluation harness: Wilson intervals match published values, summaries count what they should,
trial randomisation is deterministic and follows the documented ranges, results files are written
and updated, and records do not depend on the number of worker processes."""

import dataclasses
import json

import numpy as np
import pytest

from envs import evaluation

# Published 95% Wilson score intervals (Newcombe 1998, Stat. Med. 17:857, Table I, method 3),
# given to 4 decimals.
_NEWCOMBE = [(81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611),
             (1, 29, 0.0061, 0.1718)]


@pytest.mark.parametrize("k,n,lo,hi", _NEWCOMBE)
def test_wilson_interval_matches_published_values(k, n, lo, hi):
    got = evaluation.wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=6e-5)


def test_wilson_interval_edges_and_errors():
    assert evaluation.wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = evaluation.wilson_interval(10, 10)
    assert hi == pytest.approx(1.0, abs=1e-12) and lo == pytest.approx(0.7225, abs=1e-4)
    with pytest.raises(ValueError):
        evaluation.wilson_interval(3, 2)


def _rec(g, pt, pp, stage="", tele_reason=""):
    return {"grasp_success": g, "place_success_teleport": pt, "place_success_physical": pp,
            "success_teleport": bool(g and pt), "success_physical": bool(g and pp),
            "failure_stage": stage, "teleport_reason": tele_reason}


def test_summarise_counts_rates_and_failures():
    recs = [_rec(True, True, True), _rec(True, False, False, "place_miss", "not_on_fixture"),
            _rec(False, True, None, "grasp_miss"), _rec(False, None, None, "no_cloud")]
    s = evaluation.summarise(recs)
    assert s["n"] == 4
    assert s["grasp"]["k"] == 2 and s["place_teleport"]["k"] == 2
    assert s["place_physical"]["k"] == 1 and s["overall_teleport"]["k"] == 1
    assert s["overall_physical"]["rate"] == 0.25
    assert s["failures"] == {"grasp_miss": 1, "no_cloud": 1, "place_miss": 1}
    assert s["teleport_failures"] == {"not_on_fixture": 1}
    assert s["grasp"]["ci95"] == list(evaluation.wilson_interval(2, 4))


def test_trials_are_deterministic_and_in_the_documented_ranges():
    a = evaluation.make_trials("mug", "arbitrary", 5, seed=3)
    b = evaluation.make_trials("mug", "arbitrary", 5, seed=3)
    assert a == b and all(1_000_000 <= t.instance_seed < 2_000_000 for t in a)  # test split
    verts = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.1], [0.0, 0.05, 0.05]])
    for t in a:
        T = evaluation.sample_start_pose(t, verts)
        np.testing.assert_array_equal(T, evaluation.sample_start_pose(t, verts))
        assert np.all(np.abs(T[:2, 3]) <= evaluation.TABLE_XY_HALF_M)
        low = np.min(verts @ T[:3, :3].T + T[:3, 3], axis=0)[2]
        assert evaluation.ARBITRARY_LIFT_M[0] - 1e-9 <= low <= evaluation.ARBITRARY_LIFT_M[1]
        tilt = np.degrees(np.arccos(T[2, 2]))
        assert tilt <= 90.0  # roll and pitch each within 60 degrees
    up = evaluation.make_trials("bowl", "upright", 3, seed=0)
    for t in up:
        T = evaluation.sample_start_pose(t, verts)
        assert T[2, 3] == 0.0 and np.allclose(T[:3, 2], [0, 0, 1])
    with pytest.raises(ValueError, match="pose"):
        evaluation.make_trials("mug", "sideways", 2, 0)


def test_write_results_json_and_table_row_replaced(tmp_path):
    cfg = evaluation.EvalConfig(task="bowl", pose="upright", trials=2, preset="cpu")
    recs = [_rec(True, True, True), _rec(False, True, None, "grasp_miss")]
    s = evaluation.summarise(recs)
    js, table = evaluation.write_results(cfg, recs, s, {"observe": 1.0}, out_dir=tmp_path)
    assert json.loads(js.read_text())["summary"]["grasp"]["k"] == 1
    evaluation.write_results(cfg, recs[:1], evaluation.summarise(recs[:1]), {}, out_dir=tmp_path)
    other = evaluation.EvalConfig(task="bowl", pose="upright", trials=2, preset="cpu",
                                  select=False)
    evaluation.write_results(other, recs, s, {}, out_dir=tmp_path)
    rows = [r for r in table.read_text().splitlines() if r.startswith("| bowl")]
    assert len(rows) == 2  # the rerun replaced its row; the no-select run has its own
    assert any("| 1 |" in r for r in rows)


def _stand_in_solution(obs):
    """Grasp and place candidates derived from the cloud only (a cheap stand-in for the solve:
    phase 2 runs in the main process, so it cannot depend on the workers anyway)."""
    c = obs["cloud"].mean(axis=0)
    Tg = np.tile(np.eye(4), (3, 1, 1))
    Tg[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    Tg[:, :3, 3] = c + np.array([[0.0, 0.0, 0.05], [0.03, 0.0, 0.1], [0.0, 0.03, 0.02]])
    T_rel = np.tile(np.eye(4), (2, 1, 1))
    T_rel[:, :3, 3] = [[0.05, -0.35, 0.2], [0.0, -0.3, 0.16]]
    return {"T_world_tcp_grasp": Tg, "grasp_energy": np.array([0.3, 0.1, 0.2]),
            "T_rel": T_rel, "place_energy": np.array([0.2, 0.1]), "solve_s": 0.0}


def _strip(rec):
    return {k: v for k, v in rec.items() if k != "timings"}


def test_records_do_not_depend_on_worker_count():
    trials = evaluation.make_trials("bottle", "arbitrary", 2, seed=1)
    wcfg = evaluation.WorkerConfig(n_cloud_points=64, render_backend="raycast",
                                   render_downscale=8, select={"max_ik_checks": 3},
                                   physical=False)
    results = {}
    for workers in (1, 2):
        obs = evaluation._map(evaluation.observe_trial, [(t, wcfg) for t in trials], workers,
                              "observe")
        sols = [None if o["cloud"] is None else _stand_in_solution(o) for o in obs]
        recs = evaluation._map(evaluation.execute_trial,
                               [(t, wcfg, o, s, None) for t, o, s in zip(trials, obs, sols,
                                                                          strict=True)],
                               workers, "execute")
        results[workers] = (obs, recs)
    (obs1, recs1), (obs2, recs2) = results[1], results[2]
    for a, b in zip(obs1, obs2, strict=True):
        np.testing.assert_array_equal(a["T_world_obj_start"], b["T_world_obj_start"])
        if a["cloud"] is None:
            assert b["cloud"] is None
        else:
            np.testing.assert_array_equal(a["cloud"], b["cloud"])
    assert [_strip(r) for r in recs1] == [_strip(r) for r in recs2]
    assert all(r["place_success_teleport"] in (True, False) or r["failure_stage"] == "no_cloud"
               for r in recs1)


def test_a_broken_trial_is_recorded_as_error_and_the_run_goes_on(tmp_path):
    bad = tmp_path / "not_a_mesh.obj"
    bad.write_text("this is not a mesh\n")
    spec = evaluation.make_trials("mug", "upright", 1, seed=0, meshes=[str(bad)])[0]
    wcfg = evaluation.WorkerConfig(n_cloud_points=64, render_backend="raycast",
                                   render_downscale=8)
    obs = evaluation.observe_trial((spec, wcfg))
    assert obs["cloud"] is None and obs["reason"].startswith("error:")
    rec = evaluation.execute_trial((spec, wcfg, obs, None, None))
    assert rec["failure_stage"] == "error" and not rec["success_physical"]


def test_run_cells_evaluates_every_cell_with_one_pool(tmp_path):
    """`--task bottle --pose all` end to end (tiny random network, shipped demos, 2 workers):
    every cell's JSON is written with one record per trial and the table has a row per cell."""
    import jax

    from experiments import evaluate as evaluate_cli
    from ndfjax import occnet, policy
    from ndfjax.pose_opt import PoseOptConfig

    net = occnet.OccNetConfig.tiny()
    pcfg = policy.PolicyConfig(grasp_opt=PoseOptConfig(n_starts=2, n_iters=2),
                               place_opt=PoseOptConfig(n_starts=2, n_iters=2),
                               n_query_points=16, n_cloud_points=64, solve_chunk=2)
    cfgs = evaluate_cli.parse_args(["--task", "bottle", "--pose", "all", "--trials", "2",
                                    "--workers", "2", "--teleport-only", "--render-backend",
                                    "raycast", "--out-dir", str(tmp_path), "--max-ik-checks", "2"])
    assert [(c.task, c.pose) for c in cfgs] == [("bottle", "upright"), ("bottle", "arbitrary")]
    cfgs = [dataclasses.replace(c, render_downscale=8) for c in cfgs]
    summaries = evaluate_cli.run_cells(cfgs, (occnet.init(jax.random.key(0), net), net, pcfg))
    assert [s["n"] for s in summaries] == [2, 2]
    for pose in ("upright", "arbitrary"):
        data = json.loads((tmp_path / f"eval_bottle_{pose}.json").read_text())
        assert len(data["records"]) == 2 and data["config"]["max_ik_checks"] == 2
        assert all(r["failure_stage"] != "error" for r in data["records"]), data["records"]
    table = (tmp_path / "RESULTS_TABLE.md").read_text()
    assert "| bottle upright gpu select |" in table and "| bottle arbitrary gpu select |" in table
    assert not list(tmp_path.glob(".*.partial"))
    # Replay: the recorded poses executed again give the recorded outcome (deterministic physics).
    from experiments import replay_trial

    rec = json.loads((tmp_path / "eval_bottle_upright.json").read_text())["records"][0]
    assert set(rec["poses"]) >= {"T_world_obj_start", "T_world_tcp_grasp", "T_world_tcp_place",
                                 "T_world_obj_place", "T_world_obj_final"}
    png = tmp_path / "replay.png"
    new = replay_trial.main([str(tmp_path / "eval_bottle_upright.json"), "--trial", "0",
                             "--out", str(png)])
    assert png.stat().st_size > 1000
    for k in ("grasp_success", "place_success_teleport", "failure_stage", "detail"):
        assert new[k] == rec[k], k
    np.testing.assert_allclose(new["poses"]["T_world_obj_final"], rec["poses"]["T_world_obj_final"],
                               atol=1e-6)
