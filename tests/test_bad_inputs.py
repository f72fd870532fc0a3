"""Bad inputs at the public boundary fail loudly (issue 15): each probe of a careful new user is a
test asserting the error type and the key words of its message (what was wrong, where, what to
do). Tiny random network; no solve runs (the checks come before any jitted work), except where
a valid input must still be accepted."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses
import json
import pathlib
import shutil

import jax
import numpy as np
import pytest

from envs import demo_file, policy_env
from envs import demonstrator as demo_lib
from ndfjax import occnet, policy, pretrained, train, validate
from ndfjax.pose_opt import PoseOptConfig
from tests.test_demonstrator import _synthetic_demo

_NET = occnet.OccNetConfig.tiny()
_PARAMS = occnet.init(jax.random.key(0), _NET)
_CFG = policy.PolicyConfig(grasp_opt=PoseOptConfig(n_starts=2, n_iters=2),
                           place_opt=PoseOptConfig(n_starts=2, n_iters=2), n_query_points=8,
                           n_cloud_points=64, solve_chunk=1)
_ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cloud(n=64, seed=0):
    """A 6 cm blob of n points at 5 cm height: a plausible object cloud, metres."""
    return (np.random.default_rng(seed).normal(size=(n, 3)) * 0.03 + [0, 0, 0.05]).astype(
        np.float32)


@pytest.fixture(scope="module")
def targets():
    rng = np.random.default_rng(1)
    eye = np.stack([np.eye(4)] * 2)
    return policy.build_targets(_PARAMS, _NET, _CFG, [_cloud(seed=1), _cloud(seed=2)], eye,
                                rng.uniform(-0.05, 0.05, (8, 3)), eye, eye,
                                rng.uniform(-0.05, 0.05, (8, 3)))


def _solve(targets, cloud, T_fix=None):
    return policy.solve_trial(_PARAMS, _NET, _CFG, targets, cloud,
                              np.eye(4) if T_fix is None else T_fix, jax.random.key(0))


# ----------------------------------------------------------------------------------------------
# Clouds given to the solve


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_cloud_with_one_nan_or_inf_is_refused(targets, value):
    cloud = _cloud()
    cloud[5, 1] = value
    with pytest.raises(ValueError, match=r"1 of 64 points are NaN or inf \(first row 5\)"):
        _solve(targets, cloud)
    with pytest.raises(ValueError, match="NaN or inf"):
        policy.solve_jit(_PARAMS, _NET, _CFG, targets, cloud, np.eye(4), jax.random.key(0))
    with pytest.raises(ValueError, match="trial 0 cloud: 1 of 64 points are NaN"):
        policy.solve_trials(_PARAMS, _NET, _CFG, targets, cloud[None], np.eye(4),
                            policy.trial_keys(0, [0]))


def test_cloud_in_millimetres_is_refused_with_the_hint_to_convert(targets):
    with pytest.raises(ValueError, match="millimetres.*divide by 1000"):
        _solve(targets, _cloud() * 1000.0)


def test_three_points_or_copies_of_them_are_refused(targets):
    three = _cloud(3)
    with pytest.raises(ValueError, match=f"3 distinct points.*{_NET.k} needed"):
        _solve(targets, three)
    padded = three[np.arange(64) % 3]  # 3 points repeated to 64 rows
    with pytest.raises(ValueError, match=r"3 distinct points \(64 rows, with copies\)"):
        _solve(targets, padded)


def test_wrong_cloud_shapes_say_what_to_pass(targets):
    with pytest.raises(ValueError, match=r"shape \(N, 3\).*got \(64, 2\).*add a z column"):
        _solve(targets, _cloud()[:, :2])
    with pytest.raises(ValueError, match=r"batch of one cloud; pass cloud\[0\]"):
        _solve(targets, _cloud()[None])
    with pytest.raises(ValueError, match="for one .* cloud call solve_trial"):
        policy.solve_trials(_PARAMS, _NET, _CFG, targets, _cloud(), np.eye(4),
                            policy.trial_keys(0, [0]))


def test_fixture_pose_must_be_rigid(targets):
    T = np.eye(4)
    T[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="T_world_fixture: the rotation block is not orthonormal"):
        _solve(targets, _cloud(), T)


def test_valid_cloud_is_still_solved(targets):
    sol = _solve(targets, _cloud())
    assert sol.T_world_tcp_grasp.shape == (2, 4, 4) and np.all(np.isfinite(sol.grasp_energy))


def test_subsample_does_not_repeat_points_unless_asked():
    with pytest.raises(ValueError, match="900 points, fewer than the 1000 wanted.*replace=True"):
        policy.subsample_points(_cloud(900), 1000)
    out = policy.subsample_points(_cloud(900), 1000, replace=True)
    assert out.shape == (1000, 3)
    sub = policy.subsample_points(_cloud(900), 600)
    assert len(np.unique(sub, axis=0)) == 600  # a subset: no point drawn twice


# ----------------------------------------------------------------------------------------------
# Point cloud files


def test_point_cloud_files_fail_naming_the_file(tmp_path):
    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.npy.*empty or not a NumPy"):
        policy.load_point_cloud(empty)
    np.save(tmp_path / "flat.npy", np.zeros((50, 2)))
    with pytest.raises(ValueError, match=r"flat.npy.*\(N, 3\).*got \(50, 2\).*add a z column"):
        policy.load_point_cloud(tmp_path / "flat.npy")
    np.save(tmp_path / "batched.npy", _cloud()[None])
    with pytest.raises(ValueError, match=r"batched.npy.*\(1, 64, 3\), a batch of one cloud"):
        policy.load_point_cloud(tmp_path / "batched.npy")
    np.save(tmp_path / "mm.npy", _cloud() * 1000)
    with pytest.raises(ValueError, match="mm.npy.*millimetres.*scale=1e-3"):
        policy.load_point_cloud(tmp_path / "mm.npy")
    np.testing.assert_allclose(policy.load_point_cloud(tmp_path / "mm.npy", scale=1e-3), _cloud(),
                               rtol=1e-6)  # float32 round trip of x1000 / 1000


# ----------------------------------------------------------------------------------------------
# Demonstration files and sets


def _save(folder, name, demo):
    """Writes a demo bypassing save_demo's checks (a file as a careless tool might write it)."""
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / name, **demo_file._demo_arrays(demo))
    return folder / name


def test_non_rigid_or_non_metric_demo_files_are_refused(tmp_path):
    d = _synthetic_demo("bowl")
    scaled = d.T_world_tcp_grasp.copy()
    scaled[:3, :3] *= 2.0
    bottom = d.T_place_rel.copy()
    bottom[3] = 1.0
    cases = {
        "scaled.npz": (dataclasses.replace(d, T_world_tcp_grasp=scaled),
                       r"scaled.npz: T_world_tcp_grasp: the rotation block is not orthonormal"),
        "bottom.npz": (dataclasses.replace(d, T_place_rel=bottom),
                       r"bottom.npz: T_place_rel: the bottom row .* must be \[0, 0, 0, 1\]"),
        "mm.npz": (dataclasses.replace(d, cloud_world=d.cloud_world * 1000),
                   r"mm.npz: cloud_world: .*millimetres"),
    }
    for name, (demo, pattern) in cases.items():
        with pytest.raises(demo_lib.DemoFormatError, match=pattern):
            demo_lib.load_demo(_save(tmp_path, name, demo))
        with pytest.raises(demo_lib.DemoFormatError):
            demo_lib.save_demo(tmp_path / "out" / name, demo)  # nor written
    nan_q = d.query_pts_fixture.copy()
    nan_q[0] = np.nan
    with pytest.raises(demo_lib.DemoFormatError,
                       match=r"q.npz: query_pts_fixture: 1 of 500 query points are NaN"):
        demo_lib.load_demo(_save(tmp_path, "q.npz", dataclasses.replace(d,
                                                                        query_pts_fixture=nan_q)))


def test_failed_and_other_task_demos_do_not_join_a_set(tmp_path):
    mug_root = _ROOT / "demos" / "mug"
    folder = tmp_path / "mug"
    folder.mkdir()
    for f in sorted(mug_root.glob("demo_0[0-2].npz")):
        shutil.copy(f, folder / f.name)
    assert len(policy_env.load_demo_set(folder).clouds_world) == 3
    bowl = tmp_path / "bowl_demo.npz"
    shutil.copy(_ROOT / "demos" / "bowl" / "demo_00.npz", bowl)
    shutil.copy(bowl, folder / "demo_09.npz")
    with pytest.raises(demo_lib.DemoFormatError, match=r"demo_09.npz \(bowl\).*another task"):
        policy_env.load_demo_set(folder)  # no task given: still one task per set
    with pytest.raises(demo_lib.DemoFormatError, match=r"demo_09.npz \(bowl\).*not 'mug'"):
        policy_env.load_demo_set(folder, "mug")
    (folder / "demo_09.npz").unlink()
    failed = dataclasses.replace(demo_lib.load_demo(folder / "demo_00.npz"),
                                 place_success_physical=False)
    demo_lib.save_demo(folder / "demo_08.npz", failed)
    with pytest.raises(demo_lib.DemoFormatError, match=r"demo_08.npz.*marked failed"):
        policy_env.load_demo_set(folder, "mug")
    with pytest.raises(ValueError, match="unknown task 'spoon'.*mug"):
        policy_env.load_demo_set(folder, "spoon")


def test_in_memory_demo_records_are_checked():
    rec = {"cloud_world": _cloud(), "T_world_tcp_grasp": np.eye(4), "T_place_rel": np.eye(4),
           "T_world_fixture": np.eye(4), "task": "bowl"}
    assert policy_env.demo_set_from_records([rec]).task == "bowl"
    with pytest.raises(ValueError, match="demonstration 1 is a 'bowl' demonstration, not 'mug'"):
        policy_env.demo_set_from_records([dict(rec, task="mug"), rec])
    with pytest.raises(ValueError, match="demonstration 0 is marked failed"):
        policy_env.demo_set_from_records([dict(rec, grasp_success=False)])
    with pytest.raises(ValueError, match="demonstration 0 T_place_rel: the bottom row"):
        policy_env.demo_set_from_records([dict(rec, T_place_rel=np.ones((4, 4)))])
    with pytest.raises(ValueError, match="demonstration 0 cloud: .*millimetres"):
        policy_env.demo_set_from_records([dict(rec, cloud_world=_cloud() * 1000)])


def test_targets_name_the_demo_folder():
    """A demo set whose fixture query points are bad: the message names the folder and field."""
    demos = policy_env.load_demo_set(_ROOT / "demos" / "mug", "mug")
    bad = demos._replace(query_pts_fixture=np.full((500, 3), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"demos/mug: query_pts_fixture: 500 of 500 query points"):
        policy_env.targets_from_demos(_PARAMS, _NET, _CFG, bad, None, "mug")
    with pytest.raises(ValueError, match="demos/mug are 'mug' demonstrations, not 'bowl'"):
        policy_env.targets_from_demos(_PARAMS, _NET, _CFG, demos, None, "bowl")


# ----------------------------------------------------------------------------------------------
# Configs and command lines


@pytest.mark.parametrize("flag, message", [
    (["--lr", "-1"], "TrainConfig.lr must be > 0, got -1.0"),
    (["--net-hidden-dim", "0"], "OccNetConfig.hidden_dim must be > 0, got 0"),
    (["--log-every", "0"], "TrainConfig.log_every must be > 0"),
    (["--sample-n-query", "0"], "SampleConfig.n_query must be > 0"),
    (["--sample-cloud-n-points", "0"], "CloudConfig.n_points must be > 0"),
])
def test_train_occnet_refuses_bad_flags_before_writing(tmp_path, capsys, flag, message):
    from experiments import train_occnet

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        train_occnet.main(["--preset", "tiny", "--out", str(out), *flag])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_config_ranges():
    with pytest.raises(ValueError, match="OccNetConfig.k must be > 0"):
        occnet.OccNetConfig(k=0)
    with pytest.raises(ValueError, match=r"OccNetConfig.negative_slope must lie in \[0.0, 1.0\)"):
        occnet.OccNetConfig(negative_slope=1.5)
    with pytest.raises(ValueError, match="TrainConfig.adam_b2 must lie"):
        train.TrainConfig.tiny(adam_b2=1.0)
    with pytest.raises(ValueError, match="grasp_refine_min_points must be >= 0"):
        policy.PolicyConfig(grasp_refine_min_points=-1)
    with pytest.raises(ValueError, match="lr must be > 0"):
        PoseOptConfig(lr=-1.0)
    # The shipped weights' configs are in range.
    meta = json.loads((_ROOT / "ndfjax/weights/occnet/config.json").read_text())
    train.TrainConfig.from_dict(meta["train"])


def test_pick_place_lists_the_valid_tasks(capsys):
    from experiments import pick_place

    with pytest.raises(SystemExit):
        pick_place.parse_args(["--tasks", "spoon"])
    err = capsys.readouterr().err
    assert "invalid choice: 'spoon'" in err and "'mug', 'bowl', 'bottle'" in err
    with pytest.raises(SystemExit):
        pick_place.parse_args(["--seed", "-1"])
    assert "seed >= 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"unknown tasks \['spoon'\]; choose from"):
        pick_place.PickPlaceConfig(tasks=("spoon",))


def test_replay_tools_name_a_missing_results_file(tmp_path):
    """Results files are read through one function (envs.eval_results.read_results): a missing
    one is named with what writes one; the sim-check replay programs (approach_replay,
    carry_agreement, bench_sim_check, place_retry_replay) say so, or that the file is not
    valid, without a traceback."""
    from envs import evaluation
    from experiments import sim_check_agreement

    missing = tmp_path / "eval_mug_upright_s0.json"
    expected = r"eval_mug_upright_s0.json does not exist: give a results file written by python"
    with pytest.raises(FileNotFoundError, match=expected):
        evaluation.read_results(missing)
    with pytest.raises(SystemExit, match=expected):
        sim_check_agreement._trials(str(missing))
    missing.write_text("{not json")
    with pytest.raises(SystemExit, match="is not a valid results file"):
        sim_check_agreement._trials(missing)


# ----------------------------------------------------------------------------------------------
# Weights


def test_weights_load_without_the_plot_and_log(tmp_path):
    folder = tmp_path / "occnet"
    shutil.copytree(_ROOT / "ndfjax/weights/occnet", folder)
    (folder / "curves.png").unlink()
    (folder / "train_log.jsonl").unlink()
    net_cfg, _ = pretrained.load_pretrained(folder)
    assert net_cfg.k >= 1
    # A present file is still verified; a missing required one still fails.
    (folder / "config.json").write_text((folder / "config.json").read_text() + " ")
    with pytest.raises(ValueError, match="config.json is corrupted"):
        pretrained.load_pretrained(folder)
    (folder / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json is missing"):
        pretrained.load_pretrained(folder)


def test_validate_messages_say_where():
    with pytest.raises(ValueError, match=r"^demo 3: the rotation block is a reflection"):
        validate.rigid_transform(np.diag([1.0, 1.0, -1.0, 1.0]), where="demo 3")
    with pytest.raises(ValueError, match="reaches 500, more than 10 m.*millimetres"):
        validate.rigid_transform(np.array([[1, 0, 0, 500.0], [0, 1, 0, 0], [0, 0, 1, 0],
                                           [0, 0, 0, 1]]), max_translation_m=10.0)
    with pytest.raises(ValueError, match="less than 1 mm: a single point repeated"):
        validate.point_cloud(np.zeros((30, 3)), where="x")
