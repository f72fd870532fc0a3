"""Tests of the task registry and protocol (envs/tasks/): lookups and their errors, registering
a task, and properties every registered task must have (so a new task module is checked by
these tests without new code): the expert has candidates whose place pose passes the task's own
teleport check, and the expert's and the policy's pre-place approach are the task's one
definition. Also that no code outside the task modules branches on a task's name."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses
import pathlib
import re

import numpy as np
import pytest

from envs import demonstrator as demo_lib
from envs import policy_env, tasks
from envs import scene as scene_lib
from envs.tasks import registry
from ndfjax import shapes

_ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_lookup_by_name_and_by_value():
    for name, task in tasks.TASKS.items():
        assert tasks.get(name) is task and tasks.get(task) is task and task.name == name
    assert tasks.names()[:3] == tasks.PAPER_TASKS
    assert tasks.task_spec is tasks.get  # the former name keeps working


def test_unknown_task_error_lists_the_known_names():
    with pytest.raises(ValueError) as err:
        tasks.get("cup_on_saucer")
    for name in tasks.names():
        assert repr(name) in str(err.value)


def test_selected_reads_the_command_lines_task_word():
    assert tasks.selected(tasks.ALL) == tasks.PAPER_TASKS == ("mug", "bowl", "bottle")
    assert tasks.selected("mug_on_shelf") == ("mug_on_shelf",)
    with pytest.raises(ValueError, match="unknown task 'spoon'"):
        tasks.selected("spoon")


def test_register_adds_a_task_and_refuses_a_clash():
    new = dataclasses.replace(tasks.get("bowl"), name="test_bowl_copy")
    try:
        assert tasks.register(new) is new
        assert "test_bowl_copy" in tasks.TASKS and tasks.get("test_bowl_copy") is new
        assert scene_lib.SceneConfig(task="test_bowl_copy").task == "test_bowl_copy"
        tasks.register(new)  # the same value again is a no-op
        with pytest.raises(ValueError, match="registered already"):
            tasks.register(dataclasses.replace(new, density_kg_m3=1.0))
        with pytest.raises(TypeError):
            tasks.register("bowl")
    finally:
        registry._REGISTRY.pop("test_bowl_copy", None)
    assert "test_bowl_copy" not in tasks.TASKS


def _add_ledge(spec, scene_cfg):
    """A fixture of a kind the package does not have: a bare plate ("ledge_plate")."""
    import mujoco

    body = spec.worldbody.add_body(name="ledge", pos=[0.3, 0.3, 0.0])
    body.add_geom(name="ledge_plate", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.01],
                  pos=[0.0, 0.0, 0.1])


def test_a_task_with_a_new_fixture_needs_nothing_else():
    """A task bringing a fixture of its own: the scene builds it (alone, and among all the
    registered fixtures), the hand's avoidance sets take its geoms (IK, selection, logs read
    `Scene.env_geoms`), and the checks and query points find it through the task."""
    from envs import robot

    ledge = dataclasses.replace(tasks.SHELF, name="ledge", build=_add_ledge,
                                query_geoms=("ledge_plate",),
                                query_box=lambda lo, hi, cfg: (lo, hi))
    new = dataclasses.replace(tasks.get("bowl"), name="test_bowl_on_ledge", fixture=ledge)
    try:
        tasks.register(new)
        assert ledge in tasks.registered_fixtures()
        assert tasks.for_category("bowl").name == "bowl"  # the first registered stays first
        sc = scene_lib.build_scene(scene_lib.SceneConfig(task=new.name))
        plate = scene_lib.geoms_with_prefix(sc.model, "ledge_")
        assert plate and tasks.fixture_geoms(sc, new) == plate
        assert sc.fixture_geoms == plate and sc.env_geoms == sc.table_geoms | plate
        ik = robot.ik_config_for_scene(sc)
        assert set(plate) <= set(ik.env_collision_geoms)
        every = scene_lib.build_scene(scene_lib.SceneConfig(task="mug",
                                                            include_rack_and_shelf=True))
        assert every.fixture_geoms == (tasks.RACK.geoms(every) | tasks.SHELF.geoms(every)
                                       | scene_lib.geoms_with_prefix(every.model, "ledge_"))
        assert scene_lib.geoms_with_prefix(every.model, "ledge_")
        q = policy_env.fixture_query_points(sc, new, n=50)
        assert q.shape == (50, 3) and np.all(np.isfinite(q))
    finally:
        registry._REGISTRY.pop(new.name, None)
    with pytest.raises(ValueError, match="no registered task has category 'cup'"):
        tasks.for_category("cup")


def _first_instance_with_plans(task, cfg):
    for seed in shapes.split_seeds("train", 10):
        params = shapes.sample_params(task.category, seed)
        T0 = demo_lib.start_pose(seed)
        plans = demo_lib.candidate_plans(task.name, params, T0, cfg)
        if plans:
            return seed, params, T0, plans
    raise AssertionError(f"task {task.name!r}: no training instance of 10 has an expert plan")


@pytest.mark.parametrize("name", tasks.TASKS)
def test_every_task_has_expert_plans_that_its_teleport_check_accepts(name):
    """The first candidate's place pose passes the task's teleport check, its grasp and place
    poses are rigid, and every candidate approaches the place as the policy does."""
    task = tasks.get(name)
    cfg = scene_lib.SceneConfig(task=name)
    seed, params, T0, plans = _first_instance_with_plans(task, cfg)
    sc = scene_lib.build_scene(cfg, scene_lib.object_asset_from_shape(params))
    scene_lib.reset_to_home(sc, T0)
    for plan in plans:
        for T in (plan.T_world_tcp_grasp, plan.T_world_obj_place):
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        np.testing.assert_array_equal(plan.preplace_offset_world,
                                      policy_env.preplace_offset(sc, name))
    chk = tasks.check_place_teleport(sc, name, plans[0].T_world_obj_place)
    assert chk.success, (name, seed, chk.reason)
    assert tasks.fixture_geoms(sc, name) == task.fixture.geoms(sc)


# `task == "mug"`, `fixture == "rack"`, `cat in ("mug", ...)`, `"mug" == task`, and `task == "all"`
# (the command lines' word for the paper's three tasks: `tasks.selected` reads it).
_BRANCH = re.compile(r"""\b(task|fixture|category|cat)\s*[!=]=\s*["']"""
                     r"""|\bin\s*\(\s*["'](mug|bowl|bottle)["']"""
                     r"""|["'](mug|bowl|bottle|rack|shelf)["']\s*(==|!=)"""
                     # naming one fixture's geoms or the fixture itself: use Scene.env_geoms,
                     # Scene.fixture_geoms or the task's fixture
                     r"""|\.(rack|shelf)_geoms\b|\b(tasks|fixtures)\.(RACK|SHELF)\b"""
                     # tables keyed by a task or category name, or pairing one with a fixture:
                     # `{"mug": ...}`, `("mug", "handle"): ...`, `(("mug", RACK_POS_WORLD), ...)`
                     r"""|["'](mug|bowl|bottle|rack|shelf)["']\s*:"""
                     r"""|\(\s*["'](mug|bowl|bottle)["']\s*,\s*["']\w+["']\s*\)\s*:"""
                     r"""|\(\s*\(\s*["'](mug|bowl|bottle)["']\s*,"""
                     # a list of task names picked by hand (`("mug", "bottle")`): use the registry
                     r"""|\(\s*["'](mug|bowl|bottle)["']\s*,\s*["'](mug|bowl|bottle)["']""")


def test_no_code_outside_the_task_modules_branches_on_a_task_name():
    hits = []
    for folder in ("envs", "experiments", "scripts"):
        for path in sorted((_ROOT / folder).glob("*.py")):
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if _BRANCH.search(line):
                    hits.append(f"{path.relative_to(_ROOT)}:{i}: {line.strip()}")
    assert not hits, "branch on a task outside envs/tasks/ (use the Task's attributes):\n" + \
        "\n".join(hits)


def test_place_retries_name_pre_place_variants_of_the_task():
    """The mug's retries resolve to its approach variants' pre-place offsets (the same arrays);
    the shelf tasks have none; an unknown name, or a variant that moves the release, is refused
    with a message naming the task."""
    cfg = scene_lib.SceneConfig()
    mug = tasks.get("mug")
    by_name = {v.name: v for v in mug.variants(cfg)}
    got = mug.retry_approaches(cfg)
    assert [n for n, _ in got] == list(mug.place_retries) and got
    for name, off in got:
        np.testing.assert_array_equal(off, by_name[name].preplace_offset_world)
    assert tasks.get("bowl").retry_approaches(cfg) == ()
    with pytest.raises(ValueError, match="'mug'.*not one of its approach variants"):
        dataclasses.replace(mug, place_retries=("sideways",)).retry_approaches(cfg)
    with pytest.raises(ValueError, match="moves the release"):
        dataclasses.replace(mug, place_retries=("release_lower_4mm",)).retry_approaches(cfg)
