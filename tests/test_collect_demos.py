"""experiments/collect_demos.py never destroys demos: it refuses a folder with demos unless
--force, writes into a temporary folder swapped in only when complete, leaves the old demos intact
on an interrupted or incomplete run, and its stats.json lists exactly the files written. The
scripted episode is replaced by a stand-in (a synthetic demo per seed; every third seed fails),
so no physics runs."""

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from envs import demonstrator as demo_lib
from experiments import collect_demos
from tests.test_demonstrator import _synthetic_demo


def _fake_episode(task, seed, interrupt_after=None, calls=None):
    calls = [] if calls is None else calls
    calls.append(seed)
    if interrupt_after is not None and len(calls) > interrupt_after:
        raise KeyboardInterrupt
    ok = seed % 3 != 2
    demo = _synthetic_demo(task, seed=seed % 1000)
    return demo_lib.EpisodeResult(
        task=task, seed=seed, success=ok, grasp_success=ok, place_success_teleport=ok,
        place_success_physical=ok, reason="" if ok else "place_not_on_fixture", wall_s=0.01,
        timing={}, demo=demo, final_rgb=np.zeros((4, 4, 3), np.uint8))


def _cfg(tmp_path, **kw):
    return collect_demos.CollectConfig(task="bowl", n=3, out_dir=str(tmp_path / "bowl"),
                                       png=str(tmp_path / "final.png"), **kw)


def _folder_state(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_complete_collection_is_swapped_in_with_matching_stats(tmp_path, monkeypatch):
    monkeypatch.setattr(collect_demos, "_episode", _fake_episode)
    stats = collect_demos.main(_cfg(tmp_path))
    out = tmp_path / "bowl"
    files = sorted(p.name for p in out.glob("demo_*.npz"))
    on_disk = json.loads((out / "stats.json").read_text())
    assert files == on_disk["files"] == stats["files"] == ["demo_00.npz", "demo_01.npz",
                                                           "demo_02.npz"]
    assert on_disk["kept"] == len(files) == 3 and on_disk["attempts"] == len(on_disk["episodes"])
    assert len(demo_lib.load_demos(out, "bowl")) == 3
    assert (tmp_path / "final.png").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bowl", "final.png"]  # no temp left


def test_existing_demos_are_refused_without_force_and_replaced_with_it(tmp_path, monkeypatch):
    monkeypatch.setattr(collect_demos, "_episode", _fake_episode)
    collect_demos.main(_cfg(tmp_path))
    out = tmp_path / "bowl"
    before = _folder_state(out)
    with pytest.raises(FileExistsError, match="--force"):
        collect_demos.main(_cfg(tmp_path, seed=5))
    assert _folder_state(out) == before
    stats = collect_demos.main(_cfg(tmp_path, seed=5, force=True))
    assert _folder_state(out) != before
    assert sorted(p.name for p in out.glob("demo_*.npz")) == stats["files"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bowl", "final.png"]
    # A folder with other files is never replaced, even with --force.
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="other files"):
        collect_demos.main(_cfg(tmp_path, force=True))


def test_interrupted_and_incomplete_runs_leave_the_old_demos_intact(tmp_path, monkeypatch):
    monkeypatch.setattr(collect_demos, "_episode", _fake_episode)
    collect_demos.main(_cfg(tmp_path))
    out = tmp_path / "bowl"
    before = _folder_state(out)
    calls = []
    monkeypatch.setattr(collect_demos, "_episode", lambda t, s: _fake_episode(
        t, s, interrupt_after=2, calls=calls))
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C after 2 episodes
        collect_demos.main(_cfg(tmp_path, seed=7, force=True))
    assert _folder_state(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bowl", "final.png"]
    # Too few successes within max_attempts: nothing swapped in, the partial folder is kept.
    monkeypatch.setattr(collect_demos, "_episode", _fake_episode)
    stats = collect_demos.main(_cfg(tmp_path, seed=7, force=True, max_attempts=3))
    assert stats["kept"] < 3 and _folder_state(out) == before
    partial = [p for p in tmp_path.iterdir() if p.name.startswith(".bowl.partial-")]
    assert len(partial) == 1
    assert json.loads((partial[0] / "stats.json").read_text())["files"] == sorted(
        p.name for p in partial[0].glob("demo_*.npz"))
