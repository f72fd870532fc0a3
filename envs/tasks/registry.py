"""The task registry: names -> `protocol.Task` values.

`envs.tasks` fills it at import: first the reference's three tasks (PAPER_TASKS, in this order),
then every other module of the package that defines a module-level `TASK`, by module name. A
user's task elsewhere is added with `register(task)`.
"""

from __future__ import annotations

import types

from envs.tasks.protocol import Task

_REGISTRY: dict[str, Task] = {}
# Read-only, live view: names (iteration, `in`) -> Task, in registration order.
TASKS = types.MappingProxyType(_REGISTRY)


def register(task: Task) -> Task:
    """Adds a task to the registry (and returns it).

    Raises:
      TypeError: not a Task.
      ValueError: another task of that name is registered already.
    """
    if not isinstance(task, Task):
        raise TypeError(f"register needs an envs.tasks.Task, got {type(task).__name__}")
    old = _REGISTRY.get(task.name)
    if old is not None and old is not task:
        raise ValueError(f"a task named {task.name!r} is registered already; choose another "
                         f"name (registered: {', '.join(_REGISTRY)})")
    _REGISTRY[task.name] = task
    return task


def names() -> tuple[str, ...]:
    """The registered task names, in registration order."""
    return tuple(_REGISTRY)


def get(task: str | Task) -> Task:
    """The Task of a name (a Task is returned as it is).

    Raises:
      ValueError: an unknown name; the message lists the registered ones.
    """
    if isinstance(task, Task):
        return task
    try:
        return _REGISTRY[task]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {task!r}; choose one of {names()} (a new task is a "
                         f"module of envs/tasks/ defining TASK, or envs.tasks.register(...))"
                         ) from None


def registered_fixtures() -> tuple:
    """The fixtures of the registered tasks, each once, in registration order (a task with a
    fixture of its own brings it; `SceneConfig.include_rack_and_shelf` builds them all)."""
    out = []
    for task in _REGISTRY.values():
        if all(f is not task.fixture for f in out):
            out.append(task.fixture)
    return tuple(out)


def for_category(category: str) -> Task:
    """The first registered task whose objects are of `category` (e.g. a scene for a category's
    objects, as the DON baseline's training views need).

    Raises:
      ValueError: no registered task has that category.
    """
    for task in _REGISTRY.values():
        if task.category == category:
            return task
    raise ValueError(f"no registered task has category {category!r}; categories: "
                     f"{sorted({t.category for t in _REGISTRY.values()})}")
