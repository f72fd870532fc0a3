"""Evaluation harness: Wilson intervals match published values, summaries count what they should,
trial randomisation is deterministic and follows the documented ranges, results files are written
and updated, and records do not depend on the number of worker processes."""

import dataclasses
import hashlib
import json
import pathlib

import numpy as np
import pytest

from envs import evaluation
from ndfjax import pretrained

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


def test_wilson_interval_contains_its_rate_exactly():
    # The summary plot draws rate - low and high - rate as error bars, which must not be
    # negative: at k = n (25/25 gave 0.9999999999999999) and k = 0 the limits are exactly 1 and
    # 0 (closed form), and every interval holds k/n (compared exactly, no tolerance).
    for n in range(1, 301):
        assert evaluation.wilson_interval(n, n)[1] == 1.0
        assert evaluation.wilson_interval(0, n)[0] == 0.0
        for k in range(n + 1):
            lo, hi = evaluation.wilson_interval(k, n)
            assert lo <= k / n <= hi


def _rec(g, pt, pp, stage="", tele_reason=""):
    return {"grasp_success": g, "place_success_teleport": pt, "place_success_physical": pp,
            "success_teleport": bool(g and pt), "success_physical": bool(g and pp),
            "failure_stage": stage, "teleport_reason": tele_reason, "seed": 0,
            "object_name": "test-1000001", "detail": ""}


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


def test_summarise_lax_per_seed_per_object_and_errors():
    recs = [dict(_rec(True, False, False, "place_miss", "not_upright"), seed=1,
                 place_success_teleport_lax=True, success_teleport_lax=True,
                 object_name="a.obj@0.120m", mesh_path="/m/a.obj"),
            dict(_rec(True, True, True), seed=2, place_success_teleport_lax=True,
                 success_teleport_lax=True, object_name="a.obj@0.110m", mesh_path="/m/a.obj"),
            dict(_rec(False, None, None, "error"), seed=2, detail="error: boom",
                 place_success_teleport_lax=None, success_teleport_lax=False,
                 object_name="test-1000004", mesh_path="")]
    s = evaluation.summarise(recs)
    assert s["overall_teleport"]["k"] == 1 and s["overall_teleport_lax"]["k"] == 2
    assert s["seeds"] == [1, 2]
    assert s["per_seed"]["1"]["n"] == 1 and s["per_seed"]["2"]["overall_physical"]["k"] == 1
    assert set(s["per_object"]) == {"/m/a.obj", "test-1000004"}
    assert s["per_object"]["/m/a.obj"]["n"] == 2
    assert s["per_object"]["/m/a.obj"]["failures"] == {"place_miss": 1}
    assert s["errors"] == 1 and s["first_error"] == "error: boom"
    # Records written before the lax fields existed: the lax rate is unknown, not zero.
    assert evaluation.summarise([_rec(True, True, True)])["overall_teleport_lax"]["rate"] is None


def test_any_poses_are_uniform_on_so3_and_dropped_from_just_above_the_table():
    # E[R_zz] = 0 and E[R_zz^2] = 1/3 for a rotation uniform on SO(3) (the z axis is uniform on
    # the sphere); 2000 draws: standard errors 0.013 and 0.007, tolerances ~4 of them.
    trials = evaluation.make_trials("bottle", "any", 2000, seed=5)
    verts = np.array([[0.03, 0.0, 0.0], [-0.03, 0.0, 0.2], [0.0, 0.03, 0.1]])
    Ts = np.stack([evaluation.sample_start_pose(t, verts) for t in trials])
    zz = Ts[:, 2, 2]
    assert abs(zz.mean()) < 0.05 and abs((zz ** 2).mean() - 1 / 3) < 0.03
    np.testing.assert_allclose(np.einsum("nji,njk->nik", Ts[:, :3, :3], Ts[:, :3, :3]),
                               np.broadcast_to(np.eye(3), (2000, 3, 3)), atol=1e-12)
    low = np.min(np.einsum("nij,vj->nvi", Ts[:, :3, :3], verts)[..., 2], axis=1) + Ts[:, 2, 3]
    np.testing.assert_allclose(low, evaluation.ANY_DROP_M, atol=1e-12)


def test_any_pose_object_comes_to_rest_on_the_table():
    from envs import scene as scene_lib

    spec = evaluation.make_trials("bottle", "any", 1, seed=0)[0]
    scene, T, _ = evaluation.build_trial_scene(spec)
    assert scene_lib.is_held(scene)
    np.testing.assert_allclose(scene_lib.get_object_pose(scene), T, atol=1e-12)
    # Released again, it stays where it lies (at rest, touching the table): it moves less than
    # 5 mm in 0.5 s (a rolling object would cover centimetres), and touches the table.
    scene_lib.hold_object(scene, False)
    for _ in range(int(0.5 / scene.model.opt.timestep)):
        import mujoco
        mujoco.mj_step(scene.model, scene.data)
    T2 = scene_lib.get_object_pose(scene)
    assert np.linalg.norm(T2[:3, 3] - T[:3, 3]) < 0.005
    assert scene_lib.contacting_geoms(scene, scene.object_geoms, scene.table_geoms)


def test_expand_meshes_takes_files_folders_and_globs(tmp_path):
    (tmp_path / "sub").mkdir()
    for name in ("b.obj", "a.STL", "sub/c.ply", "notes.txt"):
        (tmp_path / name).write_text("x")
    got = evaluation.expand_meshes([str(tmp_path)])
    assert [pathlib.Path(g).name for g in got] == ["a.STL", "b.obj", "c.ply"]
    assert evaluation.expand_meshes([str(tmp_path / "*.obj"), str(tmp_path / "b.obj")]) == (
        str(tmp_path / "b.obj"),)
    with pytest.raises(ValueError, match="matches no mesh"):
        evaluation.expand_meshes([str(tmp_path / "*.off")])
    with pytest.raises(ValueError, match="neither a file"):
        evaluation.expand_meshes([str(tmp_path / "missing.obj")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no mesh"):
        evaluation.expand_meshes([str(tmp_path / "empty")])


def test_results_per_seed_and_the_pooled_report(tmp_path):
    from experiments import eval_report

    recs = [_rec(True, True, True), _rec(False, True, None, "grasp_miss")]
    for seed in (0, 1, 2):
        cfg = evaluation.EvalConfig(task="bowl", pose="upright", trials=2, preset="cpu",
                                    seed=seed)
        rs = [dict(r, seed=seed) for r in recs]
        js = evaluation.write_results(cfg, rs, evaluation.summarise(rs), {}, out_dir=tmp_path)
        assert js.name == f"eval_bowl_upright_s{seed}.json"
        assert json.loads(js.read_text())["summary"]["grasp"]["k"] == 1
    # The network is named by its file's hash (checked against hashlib) and its training.
    shipped = json.loads(js.read_text())["weights"]
    params = pathlib.Path(pretrained.DEFAULT_DIR) / "params.npz"
    assert shipped["params_sha256"] == hashlib.sha256(params.read_bytes()).hexdigest()
    meta = json.loads((params.parent / "config.json").read_text())
    assert shipped["step"] == meta["step"]
    assert shipped["family"] == meta["train"].get("family", "v1")  # folders older than families
    other = evaluation.EvalConfig(task="bowl", pose="upright", trials=2, preset="cpu",
                                  select=False, seed=1)
    with pytest.raises(ValueError, match="give this one a --tag"):  # would overwrite seed 1
        evaluation.write_results(other, recs, evaluation.summarise(recs), {}, out_dir=tmp_path)
    other = dataclasses.replace(other, tag="noselect")
    evaluation.write_results(other, recs, evaluation.summarise(recs), {}, out_dir=tmp_path)
    groups = eval_report.group_runs(eval_report.load_runs(tmp_path))
    by = {(g.label, g.kind): g for g in groups}
    test = by[("bowl upright cpu select tilt", "test")]
    assert sorted(test.seeds) == [1, 2] and test.summary["n"] == 4
    assert by[("bowl upright cpu select tilt", "dev")].seeds == [0]  # never pooled with test seeds
    assert by[("bowl upright cpu noselect", "test")].summary["n"] == 2  # tag = its own word
    written = eval_report.write_report(tmp_path)
    assert {p.name for p in written} == {"RESULTS_TABLE.md", "eval_summary.png",
                                         "eval_failures.png"}
    rows = [r for r in (tmp_path / "RESULTS_TABLE.md").read_text().splitlines()
            if r.startswith("| bowl")]
    assert len(rows) == 3 and any("| test 1,2 | 4 |" in r for r in rows)
    assert all((tmp_path / n).stat().st_size > 1000 for n in ("eval_summary.png",
                                                               "eval_failures.png"))
    assert "Per object" not in (tmp_path / "RESULTS_TABLE.md").read_text()  # no meshes here
    # A run on external meshes gets a row per mesh.
    mesh_cfg = evaluation.EvalConfig(task="mug", pose="upright", trials=3, preset="cpu", seed=1,
                                     meshes=("/m/a.obj", "/m/b.stl"), tag="mine")
    mrecs = [dict(_rec(True, True, True), seed=1, mesh_path="/m/a.obj"),
             dict(_rec(True, False, False, "place_miss"), seed=1, mesh_path="/m/a.obj"),
             dict(_rec(False, None, None, "grasp_miss"), seed=1, mesh_path="/m/b.stl")]
    evaluation.write_results(mesh_cfg, mrecs, evaluation.summarise(mrecs), {}, out_dir=tmp_path)
    eval_report.write_report(tmp_path)
    text = (tmp_path / "RESULTS_TABLE.md").read_text()
    assert "| a.obj | 2 | 2/2 | 1/2 | 1/2 | place_miss 1 |" in text
    assert "| b.stl | 1 | 0/1 | 0/1 | 0/1 | grasp_miss 1 |" in text
    # The figure's title says which objects the bars are for; long settings wrap.
    groups = eval_report.group_runs(eval_report.load_runs(tmp_path))
    meshes = [g for g in groups if g.config.get("meshes")]
    procedural = [g for g in groups if not g.config.get("meshes")]
    assert eval_report.objects_phrase(meshes) == "external meshes"
    assert eval_report.objects_phrase(procedural) == "procedural test instances"
    assert eval_report.objects_phrase(groups) == "procedural test instances and external meshes"
    label = eval_report.tick_label(meshes[0], width=10)
    assert label.startswith("mug upright\n") and label.endswith("\nn=3")
    assert all(len(line) <= 10 for line in label.splitlines()[1:-1])
    # The same run twice is an error, not a silent double count.
    dup = json.loads((tmp_path / "eval_bowl_upright_s1.json").read_text())
    (tmp_path / "eval_bowl_upright_copy_s1.json").write_text(json.dumps(dup))
    with pytest.raises(ValueError, match="same run"):
        eval_report.group_runs(eval_report.load_runs(tmp_path))


def test_existing_results_are_replaced_only_with_force(tmp_path, capsys):
    from experiments import evaluate

    cfg = evaluation.EvalConfig(task="mug", pose="upright", trials=1, seed=1,
                                out_dir=str(tmp_path))
    recs = [dict(_rec(True, True, True), seed=1)]
    evaluation.write_results(cfg, recs, evaluation.summarise(recs), {})
    argv = ["--task", "mug", "--pose", "upright", "--seeds", "1", "--out-dir", str(tmp_path)]
    with pytest.raises(SystemExit):  # refused before anything runs
        evaluate.parse_args(argv)
    assert "pass --force to replace it" in capsys.readouterr().err
    assert [c.seed for c in evaluate.parse_args(argv + ["--force"])] == [1]
    with pytest.raises(ValueError, match="exists"):
        evaluate.run_cells([cfg], policy=(None, None, None))
    with pytest.raises(ValueError, match="exists"):
        evaluation.write_results(cfg, recs, evaluation.summarise(recs), {}, overwrite=False)
    assert json.loads(evaluation.result_path(cfg).read_text())["records"] == recs


def test_compressed_results_are_read_and_guarded(tmp_path):
    """Committed results are gzipped: the report and the replay read them unchanged, a new run
    of the same label is refused while the compressed copy is there (it would count twice), and
    a plain and a compressed copy of one run side by side are an error."""
    import gzip
    import shutil

    from experiments import eval_report, replay_trial

    cfg = evaluation.EvalConfig(task="bowl", pose="upright", trials=2, preset="cpu", seed=1,
                                out_dir=str(tmp_path))
    recs = [dict(_rec(True, True, True), seed=1, trial=i) for i in range(2)]
    js = evaluation.write_results(cfg, recs, evaluation.summarise(recs), {})
    plain = eval_report.table_markdown(eval_report.group_runs(eval_report.load_runs(tmp_path)))
    with open(js, "rb") as src, gzip.open(evaluation.gz_path(js), "wb") as dst:
        shutil.copyfileobj(src, dst)
    with pytest.raises(ValueError, match="same run"):
        eval_report.load_runs(tmp_path)
    js.unlink()
    runs = eval_report.load_runs(tmp_path)
    assert [r["records"] for r in runs] == [recs]
    assert eval_report.table_markdown(eval_report.group_runs(runs)) == plain
    with pytest.raises(ValueError, match="compressed"):
        evaluation.check_writable(cfg, overwrite=True)
    with pytest.raises(SystemExit, match="no trial 5"):  # replay reads .gz too
        replay_trial.load_trial(evaluation.gz_path(js), 5)
    evaluation.gz_path(js).write_bytes(b"not gzip")
    with pytest.raises(ValueError, match="not a valid results file"):
        eval_report.load_runs(tmp_path)


def test_ablation_runs_are_configured_and_labelled(tmp_path, capsys):
    """The paper's ablations (issue 17) reach the policy: --layers/--query-scale/--n-demos as
    PolicyConfig overrides, --random-weights an untrained network of the shipped size; each run
    gets its own row label (never pooled with the default run), and a bad scale is refused."""
    import jax

    import ndfjax
    from experiments import evaluate

    argv = ["--task", "mug", "--pose", "upright", "--seeds", "1", "--out-dir", str(tmp_path),
            "--layers", "first", "--query-scale", "2", "--n-demos", "5", "--random-weights",
            "--tag", "abl"]
    (cfg,) = evaluate.parse_args(argv)
    assert (cfg.layers, cfg.query_scale, cfg.n_demos, cfg.random_weights) == ("first", 2.0, 5,
                                                                               True)
    label = evaluation.row_label(dataclasses.asdict(cfg))
    assert all(w in label.split() for w in ("layers-first", "qscale-2", "demos-5",
                                            "random-weights"))
    assert label != evaluation.row_label(dataclasses.asdict(evaluation.EvalConfig(
        task="mug", pose="upright", seed=1)))
    params, net_cfg, pcfg = evaluation.load_policy(cfg)
    assert (pcfg.layers, pcfg.query_scale, pcfg.n_demos) == ("first", 2.0, 5)
    _, shipped = ndfjax.load_pretrained()
    leaves = zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(shipped),
                 strict=True)
    assert any(not np.array_equal(a, b) for a, b in leaves)  # not the trained weights
    _, _, default = evaluation.load_policy(evaluation.EvalConfig(task="mug", preset="cpu"))
    assert (default.layers, default.query_scale, default.n_demos) == ("all", 1.0, 0)
    with pytest.raises(SystemExit):
        evaluate.parse_args(argv[:-2] + ["--query-scale", "0"])
    assert "--query-scale must be > 0" in capsys.readouterr().err


def test_energy_flag_reaches_the_policy_and_the_label(tmp_path):
    """--energy selects the pose-energy implementation (issue 19's quality check on the dev
    seed); such a run gets its own row label; the default run's label and policy are unchanged."""
    from experiments import evaluate
    from ndfjax import fused_energy

    (cfg,) = evaluate.parse_args(["--task", "mug", "--pose", "upright", "--seeds", "0",
                                  "--out-dir", str(tmp_path), "--energy", "fused-bf16",
                                  "--tag", "bf16"])
    assert cfg.energy == "fused-bf16"
    assert "energy-fused-bf16" in evaluation.row_label(dataclasses.asdict(cfg)).split()
    default = evaluation.EvalConfig(task="mug", pose="upright", seed=0)
    assert "energy" not in evaluation.row_label(dataclasses.asdict(default))
    _, _, pcfg = evaluation.load_policy(cfg)
    assert pcfg.energy == fused_energy.VARIANTS["fused-bf16"]
    assert evaluation.load_policy(default)[2].energy == fused_energy.EnergyConfig()
    with pytest.raises(ValueError, match="EvalConfig.energy"):
        evaluation.EvalConfig(energy="triton")


def test_evaluate_cli_seeds_and_flag_validation(capsys, tmp_path):
    from experiments import evaluate

    # An empty --out-dir: the committed results/ holds these cells (replaced only with --force).
    out = ["--out-dir", str(tmp_path)]
    cfgs = evaluate.parse_args(["--task", "all", "--pose", "any", "--trials", "3", *out])
    assert [(c.task, c.seed) for c in cfgs] == [(t, s) for s in evaluation.TEST_SEEDS
                                                for t in ("mug", "bowl", "bottle")]
    assert {c.pose for c in cfgs} == {"any"}
    assert [c.seed for c in evaluate.parse_args(["--seed", "0", *out])] == [0]
    for bad in (["--workers", "0"], ["--workers", "-3"], ["--max-ik-checks", "-5"],
                ["--seeds", "-1"], ["--trials", "0"]):
        with pytest.raises(SystemExit):
            evaluate.parse_args(bad)
        assert "must be >=" in capsys.readouterr().err
    ok = {"n": 2, "errors": 0, "first_error": ""}
    assert evaluate.exit_status([ok]) == 0
    assert evaluate.exit_status([ok]) == 0
    assert evaluate.exit_status([ok, {"n": 3, "errors": 3, "first_error": "error: x"}]) == 1
    assert "3 of 5 trials ended in an error; the first: error: x" in capsys.readouterr().err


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


def test_array_digest_is_sha256_of_float32_values_and_shapes():
    """envs.episode_record.array_digest against hashlib directly: float64 data hashes as its
    float32 values, a reshape or a one-ulp change gives another digest."""
    import hashlib

    from envs.episode_record import array_digest

    a = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    h = hashlib.sha256(repr((5, 3)).encode() + a.tobytes()).hexdigest()[:16]
    assert array_digest(a) == h == array_digest(a.astype(np.float64))
    assert array_digest(a.reshape(3, 5)) != h
    b = a.copy()
    b[0, 0] = np.nextafter(b[0, 0], np.float32(np.inf))
    assert array_digest(b) != h
    assert array_digest(a, a) != h


def test_main_job_episode_observes_the_evaluation_trials_cloud(monkeypatch):
    """`policy_env.run_episode` (the main job, `pick_place --seed S`) on trial 0 of seed S's
    scene samples the cloud that `evaluation.observe_trial` samples for that trial (one render
    seed, `policy_env.render_seed`): bitwise, since both render the same scene and draw with the
    same generator. The episode is stopped after the observation (the solve is compared with
    the evaluation's in tests/test_policy.py)."""
    from envs import policy_env

    spec = evaluation.make_trials("bottle", "upright", 1, seed=3)[0]
    wcfg = evaluation.WorkerConfig(n_cloud_points=64, render_backend="raycast",
                                   render_downscale=8)
    want = evaluation.observe_trial((spec, wcfg))["cloud"]
    assert want is not None and want.shape == (64, 3)
    seen = []

    def spy(scene, render_cfg, seed):
        obs, _ = policy_env.pipeline.observe(scene, render_cfg, np.random.default_rng(seed))
        seen.append((seed, np.asarray(obs.points_world, np.float32)))
        return None, "stopped by the test after the observation"

    monkeypatch.setattr(policy_env, "observe", spy)
    scene, T0, name = evaluation.build_trial_scene(spec)
    rec = policy_env.EpisodeRecord(trial=0, seed=3, task="bottle", pose_mode="upright",
                                   object_name=name)
    policy_env.run_episode(scene, "bottle", None, None, None, None, T0, None, record=rec,
                           render_cfg=evaluation._render_cfg(wcfg))
    assert rec.failure_stage == "no_cloud" and len(seen) == 1
    assert seen[0][0] == evaluation._render_seed(spec)
    np.testing.assert_array_equal(seen[0][1], want)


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
                                    "raycast", "--out-dir", str(tmp_path), "--max-ik-checks", "2",
                                    "--seeds", "1"])
    assert [(c.task, c.pose) for c in cfgs] == [("bottle", "upright"), ("bottle", "arbitrary"),
                                                ("bottle", "any")]
    cfgs = [dataclasses.replace(c, render_downscale=8) for c in cfgs]
    summaries = evaluate_cli.run_cells(cfgs, (occnet.init(jax.random.key(0), net), net, pcfg))
    assert [s["n"] for s in summaries] == [2, 2, 2]
    for pose in ("upright", "arbitrary", "any"):
        data = json.loads((tmp_path / f"eval_bottle_{pose}_s1.json").read_text())
        assert len(data["records"]) == 2 and data["config"]["max_ik_checks"] == 2
        assert all(r["failure_stage"] != "error" for r in data["records"]), data["records"]
        assert all(r["instance_seed"] >= 1_000_000 for r in data["records"])
    table = (tmp_path / "RESULTS_TABLE.md").read_text()
    for pose in ("upright", "arbitrary", "any"):
        assert f"| bottle {pose} gpu select tilt | test 1 | 2 |" in table
    assert (tmp_path / "eval_summary.png").is_file()
    assert not list(tmp_path.glob(".*.partial"))
    # Replay: the recorded poses executed again give the recorded outcome (deterministic physics).
    from experiments import replay_trial

    rec = json.loads((tmp_path / "eval_bottle_upright_s1.json").read_text())["records"][0]
    assert set(rec["poses"]) >= {"T_world_obj_start", "T_world_tcp_grasp", "T_world_tcp_place",
                                 "T_world_obj_place", "T_world_obj_final"}
    png = tmp_path / "replay.png"
    new = replay_trial.main([str(tmp_path / "eval_bottle_upright_s1.json"), "--trial", "0",
                             "--out", str(png)])
    assert png.stat().st_size > 1000
    for k in ("grasp_success", "place_success_teleport", "failure_stage", "detail"):
        assert new[k] == rec[k], k
    np.testing.assert_allclose(new["poses"]["T_world_obj_final"], rec["poses"]["T_world_obj_final"],
                               atol=1e-6)


def test_policy_set_overrides_reach_the_policy_and_the_label(tmp_path):
    """--policy-set FIELD=VALUE (preset tuning on the dev seed, issue 19): nested and top-level
    PolicyConfig fields are set with their own types, the run gets its own row label, and a
    wrong name, type or form is refused with a message naming the entry."""
    from experiments import evaluate

    argv = ["--task", "mug", "--seeds", "0", "--preset", "cpu", "--out-dir", str(tmp_path),
            "--policy-set", "grasp_opt.n_starts=16", "place_opt.prune_after=10",
            "n_query_points=100", "grasp_refine=false", "--tag", "tune"]
    (cfg,) = evaluate.parse_args(argv)
    assert cfg.policy_set == ("grasp_opt.n_starts=16", "place_opt.prune_after=10",
                              "n_query_points=100", "grasp_refine=false")
    _, _, pcfg = evaluation.load_policy(cfg)
    assert (pcfg.grasp_opt.n_starts, pcfg.place_opt.prune_after, pcfg.n_query_points,
            pcfg.grasp_refine) == (16, 10, 100, False)
    _, _, base = evaluation.load_policy(evaluation.EvalConfig(preset="cpu"))
    assert (pcfg.place_opt.n_starts, pcfg.grasp_opt.n_iters) == (base.place_opt.n_starts,
                                                                  base.grasp_opt.n_iters)
    label = evaluation.row_label(dataclasses.asdict(cfg))
    assert "set-grasp_opt.n_starts=16" in label.split()
    for bad, says in [("n_starts=3", "unknown field 'n_starts'"),
                      ("grasp_opt.n_iters=1.5", "not of type int"),
                      ("n_query_points", "expected FIELD=VALUE"),
                      ("lr.x=1", "not a settings group")]:
        with pytest.raises(ValueError, match=says):
            evaluation.policy_overrides(base, [bad])


def test_ablation_report_tables_beside_the_papers(tmp_path):
    """experiments.ablation_report (issue 17): one-setting ablation runs of the cell on the
    test seeds become rows of their table beside the paper's number; the default row counts
    only the seeds the ablations ran on; dev-seed runs, other cells and multi-setting runs are
    left out; no runs -> a clear error."""
    from experiments import ablation_report

    def run(seed, recs, **kw):
        cfg = evaluation.EvalConfig(task="mug", pose="upright", trials=len(recs), seed=seed,
                                    **kw)
        rs = [dict(r, seed=seed) for r in recs]
        evaluation.write_results(cfg, rs, evaluation.summarise(rs), {}, out_dir=tmp_path)

    ok, bad = _rec(True, True, True), _rec(True, False, False, "place_miss")
    with pytest.raises(ValueError, match="no ablation runs"):
        ablation_report.write(tmp_path)
    run(1, [ok, ok, ok, bad])                       # default, seed 1: 3/4
    run(2, [bad, bad])                              # default, seed 2: not in any ablation
    run(1, [ok, bad], layers="first", tag="layers-first")
    run(1, [bad], random_weights=True, tag="random")
    run(1, [ok], query_scale=0.1, tag="q")
    run(0, [ok], query_scale=2.0, tag="q2")         # dev seed: never reported
    run(1, [ok], query_scale=2.0, n_demos=5, tag="two")   # two settings: not a row
    paths = ablation_report.write(tmp_path)
    tables = json.loads(paths[0].read_text())["tables"]
    assert list(tables) == ["layers", "query scale"]
    layers = {r["setting"]: r for r in tables["layers"]}
    assert list(layers) == ["random weights", "first layer", "all layers"]
    assert layers["first layer"]["overall_teleport"]["k"] == 1 and layers["first layer"]["n"] == 2
    assert layers["all layers"]["n"] == 4 and layers["all layers"]["seeds"] == [1]
    assert layers["all layers"]["default_all_seeds"]["n"] == 6
    assert layers["random weights"]["paper_overall"] == 0.0
    assert [r["setting"] for r in tables["query scale"]] == ["0.1", "1"]
    md = paths[1].read_text()
    assert "| first layer | 1 | 2 |" in md and "0.65" in md
    assert paths[2].stat().st_size > 1000


# ----------------------------------------------------------------------------------------------
# Paired comparison of two runs (envs.eval_stats.paired, experiments.compare_runs)


def test_mcnemar_exact_matches_scipy_binomial_test():
    # The exact McNemar test is a two-sided binomial test of b of b + c at 1/2; scipy's
    # binomtest is the independent reference (agreement to 1e-12: both sum the same terms).
    from scipy import stats

    from envs import eval_stats

    for b, c in [(0, 5), (1, 9), (13, 15), (20, 22), (7, 0), (3, 3), (40, 12)]:
        want = stats.binomtest(b, b + c, 0.5).pvalue
        assert eval_stats.mcnemar_exact_p(b, c) == pytest.approx(want, abs=1e-12), (b, c)
    assert eval_stats.mcnemar_exact_p(0, 0) == 1.0
    assert eval_stats.mcnemar_exact_p(0, 5) == pytest.approx(2 / 32, abs=1e-15)  # closed form


def _trial_rec(trial, ok_tele, ok_phys, seed=0, obj=None):
    return dict(seed=seed, trial=trial, object_name=obj or f"test-{trial}@x", mesh_path="",
                success_teleport=ok_tele, success_physical=ok_phys)


def test_mesh_trials_pair_by_file_name_and_size_not_folder():
    """The same mesh file read from two folders is the same object; another size or file is
    not."""
    from envs import eval_stats

    def rec(path, name):
        return dict(seed=0, trial=0, object_name=name, mesh_path=path, success_teleport=True,
                    success_physical=False)

    a = [rec("/tmp/real/mug/mug.obj", "mug.obj@0.122m")]
    assert eval_stats.paired(a, [rec(".realmeshes/mug/mug.obj", "mug.obj@0.122m")])["n"] == 1
    for other in (rec(".realmeshes/mug/mug.obj", "mug.obj@0.100m"),
                  rec("/tmp/real/mug/cup.obj", "cup.obj@0.122m")):
        with pytest.raises(ValueError, match="objects differ"):
            eval_stats.paired(a, [other])


def test_paired_counts_discordant_trials_and_refuses_other_trials(tmp_path, capsys):
    from envs import eval_stats
    from experiments import compare_runs

    a = [_trial_rec(0, True, True), _trial_rec(1, True, False), _trial_rec(2, False, False),
         _trial_rec(3, True, True)]
    b = [_trial_rec(3, True, False), _trial_rec(2, True, True), _trial_rec(1, True, False),
         _trial_rec(0, False, False)]
    got = eval_stats.paired(a, b, "overall_teleport")  # order of records does not matter
    assert got == dict(n=4, a=3, b=3, both=2, a_only=1, b_only=1, neither=0, p_mcnemar=1.0)
    got = eval_stats.paired(a, b, "overall_physical")
    assert (got["both"], got["a_only"], got["b_only"], got["neither"]) == (0, 2, 1, 1)
    with pytest.raises(ValueError, match="different trials"):
        eval_stats.paired(a, b[:3])
    with pytest.raises(ValueError, match="objects differ"):
        eval_stats.paired(a, [_trial_rec(3, True, True, obj="test-99@x"), *b[1:]])
    with pytest.raises(ValueError, match="unknown metric"):
        eval_stats.paired(a, b, "speed")
    # The program: result files in pairs, one row per pair and metric, then the sums.
    cfg = dict(task="mug", pose="upright", preset="cpu", select=True, tag="")
    paths = []
    for name, recs in (("a", a), ("b", b)):
        path = tmp_path / f"eval_{name}.json"
        path.write_text(json.dumps(dict(config={**cfg, "tag": name}, records=recs)))
        paths.append(str(path))
    assert compare_runs.main([*paths, *paths, "--metrics", "overall_teleport"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 + 2 + 1 and out[-1].startswith("| all | all | overall_teleport | 8 |")
    with pytest.raises(SystemExit):  # an odd number of files is refused (argparse: status 2)
        compare_runs.main(paths[:1])
    assert "in pairs" in capsys.readouterr().err


def test_place_retry_replays_a_blocked_dev_trial_with_its_retries():
    """Development seed 0, upright mug, trial 1 (committed results; its handle met the peg and
    the recorded policy released there): replayed with `place_retry` off the release happens
    where the line stopped and no retry is recorded (the old files read as off); on, the line
    backs out and the task's first retry approaches are tried, in order, and recorded. Asserts
    the attempts, not the hang: physics differ in the last bits between CPUs."""
    import dataclasses as dc

    from envs import tasks as tasks_lib
    from experiments import replay_trial

    js = (pathlib.Path(__file__).resolve().parents[1] / "results" / "eval_v3_seed0"
          / "eval_mug_upright.json.gz")
    cfg, rec = replay_trial.load_trial(js, 1)
    assert cfg.place_retry is False  # written before the option existed
    off, _ = replay_trial.replay(cfg, rec, render_frames=False)
    assert "place_blocked_released" in off.detail and "place_attempts" not in off.selection
    on, _ = replay_trial.replay(dc.replace(cfg, place_retry=True), rec, render_frames=False)
    names = [a[0] for a in on.selection["place_attempts"]]
    assert names == list(tasks_lib.get("mug").place_retries[:len(names)]) and names
    assert all(o in ("ik", "place_blocked") for _, o in on.selection["place_attempts"][:-1])


def test_place_retry_is_on_by_default_labelled_where_it_acts_and_old_files_read_as_off(tmp_path):
    """--place-retry: on by default (parse_args and EvalConfig), off on request; the row label
    says "retry" for a mug run (its task has retry approaches) and not for a bowl run (nothing
    changes, so it pools with the runs before the option); a results file that predates the
    option is read as off (`config_of`), one that records it as recorded."""
    from envs import eval_results
    from experiments import evaluate

    cfgs = evaluate.parse_args(["--task", "all", "--seeds", "1", "--out-dir", str(tmp_path)])
    assert cfgs and all(c.place_retry for c in cfgs)
    off = evaluate.parse_args(["--task", "mug", "--seeds", "1", "--place-retry", "off",
                               "--out-dir", str(tmp_path)])
    assert [c.place_retry for c in off] == [False]
    mug = evaluation.EvalConfig(task="mug", seed=1)
    assert "retry" in evaluation.row_label(dataclasses.asdict(mug)).split()
    assert "retry" not in evaluation.row_label(
        dataclasses.asdict(dataclasses.replace(mug, place_retry=False)))
    assert "retry" not in evaluation.row_label(dataclasses.asdict(
        evaluation.EvalConfig(task="bowl", seed=1)))
    payload = {"config": {k: v for k, v in dataclasses.asdict(mug).items()
                          if k not in eval_results.ABSENT_OPTIONS}}
    assert evaluation.config_of(payload).place_retry is False
    payload["config"].update(place_retry=True, grasp_tilt=True)
    payload["config"]["a_field_of_another_version"] = 1
    assert evaluation.config_of(payload) == mug


def test_grasp_tilt_is_on_by_default_reaches_the_selection_and_is_labelled(tmp_path,
                                                                           monkeypatch):
    """--grasp-tilt: on by default, off on request; an "on" run hands the selection
    `GRASP_TILTS_DEG` (captured where the workers get their config), an "off" run no tilts;
    the row label says "tilt" only when on; files that predate the option read as off."""
    import types

    from envs import selection
    from experiments import evaluate

    base = ["--task", "mug", "--seeds", "0", "--out-dir", str(tmp_path)]
    (on,) = evaluate.parse_args(base)
    (off,) = evaluate.parse_args(base + ["--grasp-tilt", "off"])
    assert not off.grasp_tilt and on.grasp_tilt and evaluation.EvalConfig().grasp_tilt
    assert "tilt" in evaluation.row_label(dataclasses.asdict(on)).split()
    assert "tilt" not in evaluation.row_label(dataclasses.asdict(off)).split()
    payload = {"config": {k: v for k, v in dataclasses.asdict(on).items() if k != "grasp_tilt"}}
    assert evaluation.config_of(payload).grasp_tilt is False

    class Stop(Exception):
        pass

    seen = []

    def first_phase(fn, items, workers, desc, pool=None):
        seen.append(items[0][1].select)
        raise Stop

    monkeypatch.setattr(evaluation, "_map", first_phase)
    policy_cfg = types.SimpleNamespace(n_cloud_points=64)
    for cfg in (off, on):
        with pytest.raises(Stop):
            evaluation.evaluate(dataclasses.replace(cfg, trials=1), object(), None, policy_cfg,
                                object(), None)
    assert [s["approach_tilts_deg"] for s in seen] == [(), selection.GRASP_TILTS_DEG]
    assert selection.SelectConfig(**seen[1]).approach_tilts_deg == selection.GRASP_TILTS_DEG


@pytest.mark.parametrize("changes,tag", [
    (["grasp_tilt=off", "place_retry=false"], "grasp_tilt-false_place_retry-false"),
    (["sim_check=true"], "sim_check-true")])
def test_execution_ab_gives_the_records_of_two_evaluate_runs(tmp_path, changes, tag):
    """experiments.execution_ab executes one observation and solve with settings A and B; B's
    records equal those of `run_cells` evaluating B on its own (independent phases 1-2), all
    fields but the timings; B may change only fields that act after the solve. With B's
    simulated check on, the shared solve makes B's reconstruction (B's records hold the check's
    summary, A's none)."""
    import jax

    from experiments import evaluate as evaluate_cli
    from experiments import execution_ab
    from ndfjax import occnet, policy
    from ndfjax.pose_opt import PoseOptConfig

    net = occnet.OccNetConfig.tiny()
    pcfg = policy.PolicyConfig(grasp_opt=PoseOptConfig(n_starts=2, n_iters=2),
                               place_opt=PoseOptConfig(n_starts=2, n_iters=2),
                               n_query_points=16, n_cloud_points=64, solve_chunk=2)
    pol = (occnet.init(jax.random.key(0), net), net, pcfg)
    (cell,) = evaluate_cli.parse_args(["--task", "mug", "--pose", "upright", "--trials", "2",
                                       "--render-backend", "raycast", "--max-ik-checks", "2",
                                       "--seeds", "0", "--out-dir", str(tmp_path / "ab")])
    cell = dataclasses.replace(cell, render_downscale=8)
    [(file_a, file_b)] = execution_ab.run([cell], changes, policy=pol)
    b = execution_ab.setting_b(cell, changes)
    assert b.tag == tag
    assert file_b.endswith(f"eval_mug_upright_{tag}_s0.json")
    evaluate_cli.run_cells([dataclasses.replace(b, out_dir=str(tmp_path / "ref"))], pol,
                           report=False)
    ref = evaluation.read_results(tmp_path / "ref" / pathlib.Path(file_b).name)
    got = evaluation.read_results(file_b)
    assert evaluation.config_of(got) == dataclasses.replace(evaluation.config_of(ref),
                                                            out_dir=str(tmp_path / "ab"))

    def strip(records):
        return [{k: v for k, v in r.items() if k != "timings"} for r in records]

    assert strip(got["records"]) == strip(ref["records"])
    cfg_a = evaluation.config_of(evaluation.read_results(file_a))
    assert (cfg_a.grasp_tilt, cfg_a.sim_check) == (True, False)
    if b.sim_check:
        recs_a = evaluation.read_results(file_a)["records"]
        solved = [r for r in got["records"] if r.get("failure_stage") != "no_cloud"]
        assert solved and all("sim_check" in r["selection"] for r in solved)
        assert not any("sim_check" in r.get("selection", {}) for r in recs_a)
    for bad in ([], ["seed=3"], ["grasp_tilt"], ["max_ik_checks=many"]):
        with pytest.raises(ValueError):
            execution_ab.setting_b(cell, bad)


def test_solve_out_of_memory_says_what_to_change(monkeypatch):
    """XLA's RESOURCE_EXHAUSTED from the batched solve becomes a MemoryError naming the chunk
    and the flags that bound it (--solve-chunk, --preset auto); other errors pass unchanged."""
    import types

    from ndfjax import policy

    obs = [{"index": 0, "cloud": np.zeros((8, 3), np.float32)}]
    monkeypatch.setattr(policy, "check_solve_inputs", lambda *a, **k: None)
    pcfg = types.SimpleNamespace(solve_chunk=25)

    def oom(*a, **k):
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 48372485224 bytes.")

    monkeypatch.setattr(policy, "solve_trials", oom)
    with pytest.raises(MemoryError, match=r"25 trials per call.*--solve-chunk \(e\.g\. 6\).*"
                                          r"--preset auto") as info:
        evaluation.solve_phase(obs, None, None, pcfg, None, None, 0)
    assert "48372485224 bytes" in str(info.value)

    def other(*a, **k):
        raise RuntimeError("something else")

    monkeypatch.setattr(policy, "solve_trials", other)
    with pytest.raises(RuntimeError, match="something else"):
        evaluation.solve_phase(obs, None, None, pcfg, None, None, 0)
