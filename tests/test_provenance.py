"""envs.provenance: the environment stamp of result files, and what readers do with it."""

import json

import numpy as np
import pytest

from envs import provenance


def test_environment_names_the_installed_versions():
    """Compared with importlib.metadata directly (the independent reference) for packages that
    are certainly installed here, and None for one that is not."""
    from importlib import metadata

    env = provenance.environment()
    for name in ("jax", "mujoco", "numpy", "trimesh"):
        assert env["packages"][name] == metadata.version(name)
    assert provenance.package_versions(("surely-not-a-package-ndfjax",)) == {
        "surely-not-a-package-ndfjax": None}
    json.dumps(env)  # plain JSON data


def test_differences_name_each_changed_package():
    env = provenance.environment()
    assert provenance.differences(env, env) == []
    old = json.loads(json.dumps(env))
    old["packages"]["mujoco"] = "0.0.1"
    old["packages"]["extra-package"] = "1.0"
    old["python"] = "2.7.18"
    diff = provenance.differences(old, env)
    assert diff == [f"mujoco 0.0.1 -> {env['packages']['mujoco']}", "extra-package 1.0 -> absent",
                    f"python 2.7.18 -> {env['python']}"]
    assert "written before" in provenance.differences(None, env)[0]
    assert provenance.describe_differences(env, env).startswith("recorded with the same")


def test_results_files_carry_the_environment(tmp_path):
    from envs import eval_results, evaluation

    cfg = evaluation.EvalConfig(task="mug", pose="upright", trials=1, seed=0)
    js = eval_results.write_results(cfg, [], {}, {}, out_dir=tmp_path)
    assert eval_results.read_results(js)["environment"] == provenance.environment()


class _Spec:
    instance_seed = 7


def _rec(T, name="test-7", seed=7):
    return {"trial": 0, "object_name": name, "instance_seed": seed,
            "poses": {"T_world_obj_start": T.tolist()}}


def test_replay_start_pose_rules(capsys, monkeypatch):
    """Same pose (to the tolerance): the rebuilt one, silently; the same object elsewhere: the
    recorded pose, with a warning giving the distance (1 mm, 90 deg here, exact) and the
    packages; another object: refused."""
    from envs import scene as scene_lib
    from experiments import replay_trial

    placed = []
    monkeypatch.setattr(scene_lib, "reset_to_home", lambda scene, T: placed.append(T))
    T = np.eye(4)
    near = T.copy()
    near[0, 3] += 0.5 * replay_trial.START_POSE_ATOL
    assert replay_trial.start_pose(_rec(T), _Spec, "test-7", near, None) is near
    assert placed == [] and capsys.readouterr().out == ""

    far = np.array([[0.0, -1, 0, 0.001], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    got = replay_trial.start_pose(_rec(T), _Spec, "test-7", far, None)
    np.testing.assert_array_equal(got, T)
    assert len(placed) == 1
    out = capsys.readouterr().out
    assert "1.000 mm and 90.000 deg" in out and "written before" in out

    with pytest.raises(SystemExit, match="another version of the trial randomisation"):
        replay_trial.start_pose(_rec(T, name="test-8", seed=8), _Spec, "test-7", T, None)


def test_ndfjax_version_and_commit():
    """The version is pyproject's whether or not ndfjax is installed (the GPU machine runs the
    checkout through PYTHONPATH); the commit is git's HEAD (a 40-hex-digit name, optionally
    "+changes") in a checkout, None elsewhere."""
    import pathlib
    import re
    import tomllib

    pyproject = pathlib.Path(provenance.__file__).resolve().parents[1] / "pyproject.toml"
    assert provenance.ndfjax_version() == tomllib.loads(pyproject.read_text())["project"]["version"]
    commit = provenance.git_commit()
    import shutil

    if (pyproject.parent / ".git").exists() and shutil.which("git"):
        assert re.fullmatch(r"[0-9a-f]{40}(\+changes)?", commit)
    assert provenance.differences({**provenance.environment(), "commit": "0" * 40},
                                  provenance.environment()) == []


def test_digests_note_names_the_differences():
    env = provenance.environment()
    assert provenance.digests_note(env, "record again") == ""
    old = json.loads(json.dumps(env))
    old["packages"]["mujoco"] = "0.0.1"
    note = provenance.digests_note(old, "record again")
    assert f"mujoco 0.0.1 -> {env['packages']['mujoco']}" in note
    assert note.endswith("record again, then compare")
