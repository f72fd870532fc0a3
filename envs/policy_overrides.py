"""`--policy-set FIELD=VALUE` overrides of a PolicyConfig (`experiments.evaluate`,
`experiments.bench_solve`): each value parsed as the type of the field it replaces."""

from __future__ import annotations

import dataclasses


def parse_value(text: str, like, where: str):
    """`text` as the type of the current value `like` (bool, int, float or str)."""
    try:
        if isinstance(like, bool):
            if text.lower() not in ("true", "false", "1", "0", "on", "off"):
                raise ValueError(text)
            return text.lower() in ("true", "1", "on")
        if isinstance(like, (int, float, str)):
            return type(like)(text)
    except ValueError:
        raise ValueError(f"{where}: {text!r} is not of type {type(like).__name__}") from None
    raise ValueError(f"{where}: a {type(like).__name__} field cannot be set from text")


def policy_overrides(policy_cfg, items) -> object:
    """`policy_cfg` (a PolicyConfig) with "field=value" / "grasp_opt.field=value" entries
    applied, each value parsed as the type of the field's current value. The entries of one
    settings group are applied together (so "n_starts=4 prune_to=2" may lower both).

    Raises:
      ValueError: an entry without "=", an unknown field (listing the known ones), a value
        of the wrong type, or settings the config refuses.
    """
    groups: dict[str, dict] = {"": {}}
    for item in items:
        name, eq, text = item.partition("=")
        if not eq:
            raise ValueError(f"policy override {item!r}: expected FIELD=VALUE, e.g. "
                             "grasp_opt.n_starts=16")
        path = name.strip().split(".")
        if len(path) > 2:
            raise ValueError(f"policy override {item!r}: at most one dot (grasp_opt.FIELD)")
        group = path[0] if len(path) == 2 else ""
        inner = getattr(policy_cfg, group, None) if group else policy_cfg
        if inner is None or not dataclasses.is_dataclass(inner):
            raise ValueError(f"policy override {item!r}: {path[0]!r} is not a settings group; "
                             "use grasp_opt.FIELD or place_opt.FIELD")
        known = [f.name for f in dataclasses.fields(inner)]
        if path[-1] not in known:
            raise ValueError(f"policy override {item!r}: unknown field {path[-1]!r}; known: "
                             f"{', '.join(known)}")
        value = parse_value(text.strip(), getattr(inner, path[-1]), f"policy override {item!r}")
        groups.setdefault(group, {})[path[-1]] = value
    top = groups.pop("")
    for group, fields_ in groups.items():
        top[group] = dataclasses.replace(getattr(policy_cfg, group), **fields_)
    return dataclasses.replace(policy_cfg, **top)
