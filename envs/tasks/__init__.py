"""Tasks as values: one module per task, a registry, and the success checks they share.

Tasks (`TASKS`: name -> `Task`; `get(name)`):
  mug     hang a mug on the rack's peg by its handle (mug_on_rack.py);
  bowl    put a bowl upright on the shelf (bowl_on_shelf.py);
  bottle  put a bottle upright on the shelf (bottle_on_shelf.py);
the reference's three (PAPER_TASKS: the evaluation's `--task all` and the committed tables), and
any other task module of this package (docs/TASKS.md lists them). Each is a `protocol.Task`
(fixture, place rule, pre-place approach, the expert's candidates, the checks' rules, camera
view, ...); fixtures.py holds the rack and the shelf, grasps.py the expert's grasp geometry,
keypoints.py the DON baseline's keypoints and checks.py the grasp and place checks.

A new task is one module here that defines `TASK = Task(...)` (found at import, after the
paper's three, by module name), or `register(Task(...))` from anywhere. Code outside the task
modules reads the Task's attributes; it never branches on a task's name.
"""

from __future__ import annotations

import importlib
import pkgutil

from envs.tasks import bottle_on_shelf, bowl_on_shelf, mug_on_rack
from envs.tasks.checks import (  # noqa: F401  (the checks' public API)
    GRASP_MIN_RAISE_M,
    GRASP_PAD_TOL_M,
    PHYSICAL_SETTLE_S,
    TELEPORT_DURATION_S,
    UPRIGHT_MAX_TILT_DEG,
    GraspCheck,
    PlaceCheck,
    T_world_fixture,
    check_grasp,
    check_place_physical,
    check_place_teleport,
    evaluate_place,
    fixture_geoms,
)
from envs.tasks.fixtures import (  # noqa: F401
    FIXTURES,
    PLACE_DROP_M,
    RACK,
    SHELF,
    SHELF_WALL_CLEARANCE_M,
    peg_axis_world,
    shelf_place_pose,
)
from envs.tasks.mug_on_rack import (  # noqa: F401
    MUG_HOLE_ALONG_PEG_M,
    MUG_PREPLACE_ALONG_PEG_M,
    mug_place_pose,
)
from envs.tasks.protocol import CameraView, Fixture, Task  # noqa: F401
from envs.tasks.registry import (  # noqa: F401
    TASKS,
    for_category,
    get,
    names,
    register,
    registered_fixtures,
)

PAPER_TASKS = ("mug", "bowl", "bottle")  # the reference's tasks, in its order
ALL = "all"  # the command lines' word for PAPER_TASKS


def selected(name: str) -> tuple[str, ...]:
    """The tasks a command line's `--task NAME` means: ALL is PAPER_TASKS, any other name the
    one registered task (ValueError, listing the names, if there is none)."""
    return PAPER_TASKS if name == ALL else (get(name).name,)

# Modules of this package that are not tasks.
_FRAMEWORK = frozenset({"checks", "fixtures", "grasps", "keypoints", "protocol", "registry"})

for _module in (mug_on_rack, bowl_on_shelf, bottle_on_shelf):
    register(_module.TASK)
for _info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
    if _info.name not in _FRAMEWORK:
        _task = getattr(importlib.import_module(f"{__name__}.{_info.name}"), "TASK", None)
        if _task is not None:
            register(_task)

# The former names of the Task type and the lookup.
TaskSpec = Task
task_spec = get
