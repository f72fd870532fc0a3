"""Bitwise IK check for refactors of the robot modules: solve a fixed set of IK problems, digest.

    python scripts/ik_check.py record results/ik_digests.json
    python scripts/ik_check.py compare results/ik_digests.json

The problems use only the model-keyed API that every version of `envs.robot` has
(`solve_ik`, `plan_cartesian_line`, `plan_entry`): FK targets of seeded random arm
configurations on the bare Panda (restarts included), an unreachable target, and targets next to
the table and the rack/shelf of built scenes with the scene's collision limit
(`ik_config_for_scene`), straight lines and entry plans. Per problem it stores the SHA-256 of
the result (joint values to the last bit, iteration and attempt counts, reasons). `compare` exits 1
naming every problem whose digest changed (with its success and attempts before and after), and
the packages that differ from the recording's (`envs.provenance`, kept in the file). Record before
the change and compare after, on the same machine and packages (rounding in the QP solver and
BLAS may differ elsewhere). To record from
another checkout, run this file with NDFJAX_CHECKOUT=<that checkout> (`envs` is imported from it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import sys

# Import `envs` from the checkout named by NDFJAX_CHECKOUT (to record from another one), else from
# the checkout holding this file.
_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, os.environ.get("NDFJAX_CHECKOUT", str(_ROOT)))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from envs import robot, tasks  # noqa: E402
from envs import scene as scene_lib  # noqa: E402


def _provenance():
    """envs.provenance of this file's checkout (the checkout recorded from may predate it)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_ndfjax_provenance",
                                                  _ROOT / "envs" / "provenance.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod

_PANDA_XML = _ROOT / "mjcf" / "panda.xml"


def _fixture_scenes() -> list[tuple[str, str]]:
    """(fixture name, the first registered task that uses it) for every registered fixture:
    one scene per fixture, its rows named by the fixture."""
    return [(f.name, next(n for n in tasks.names() if tasks.get(n).fixture is f))
            for f in tasks.registered_fixtures()]


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        is_array = isinstance(p, np.ndarray)
        h.update(np.ascontiguousarray(p).tobytes() if is_array else repr(p).encode())
    return h.hexdigest()


def _ik_row(name: str, res) -> dict:
    digest = _digest(res.q, res.success, res.iters, res.attempts, res.reason)
    return {"name": name, "digest": digest,
            "success": bool(res.success), "attempts": int(res.attempts)}


def _fk_targets(model, idx, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        T = robot.tcp_pose(model, rng.uniform(idx.arm_lower, idx.arm_upper))
        if T[2, 3] > 0.05 and np.linalg.norm(T[:2, 3]) > 0.25:
            out.append(T)
    return out


def _down(xyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = xyz
    return T


def problems() -> list[dict]:
    """Every problem's result row (name, digest, success, attempts), in a fixed order."""
    rows = []
    model = mujoco.MjModel.from_xml_path(str(_PANDA_XML))
    idx = robot.robot_index(model)
    cfg = robot.IKConfig()
    for i, T in enumerate(_fk_targets(model, idx, 25, seed=0)):
        rows.append(_ik_row(f"bare_fk_{i}", robot.solve_ik(model, T, idx.q_home, cfg)))
        rows.append(_ik_row(f"bare_fk_{i}_norestart",
                            robot.solve_ik(model, T, idx.q_home, cfg.without_restarts())))
    T = robot.tcp_pose(model, idx.q_home)
    T[:3, 3] = (2.0, 0.0, 0.5)
    rows.append(_ik_row("bare_unreachable", robot.solve_ik(model, T, idx.q_home, cfg)))
    for fixture, task in _fixture_scenes():
        scene_cfg = scene_lib.SceneConfig(task=task)
        sc = scene_lib.build_scene(scene_cfg, scene_lib.box_asset((0.02, 0.02, 0.06)))
        fix = tasks.get(task).fixture.position_world(scene_cfg)
        m = sc.model
        idx = robot.robot_index(m)
        ik = robot.ik_config_for_scene(sc)
        fix = np.asarray(fix)
        goals = [_down((0.1, 0.2, 0.0)), _down((0.1, 0.2, 0.03)), _down((0.45, 0.0, 0.12)),
                 _down(fix + (0.0, 0.0, 0.05)), _down(fix + (0.0, 0.0, 0.2))]
        for i, T in enumerate(goals):
            rows.append(_ik_row(f"{fixture}_coll_{i}", robot.solve_ik(m, T, idx.q_home, ik)))
            rows.append(_ik_row(f"{fixture}_coll_{i}_f0",
                                robot.solve_ik(m, T, idx.q_home, ik, 0.0)))
        for i, (a, b) in enumerate([(2, 1), (4, 3)]):
            q0 = robot.solve_ik(m, goals[a], idx.q_home, ik).q
            path = robot.plan_cartesian_line(m, q0, robot.tcp_pose(m, q0), goals[b], ik)
            rows.append({"name": f"{fixture}_line_{i}", "success": bool(path.success),
                         "attempts": 1,
                         "digest": _digest(path.q_knots, path.success, path.reason, path.iters)})
        T_home = robot.tcp_pose(m, idx.q_home)
        T_low, T_fwd = T_home.copy(), T_home.copy()
        T_low[2, 3] -= 0.15
        T_fwd[0, 3] += 0.12
        for i, (T_pre, lines) in enumerate([(goals[2], [goals[2], goals[1]]),
                                            (T_home, [T_low, T_fwd])]):
            q, paths, n_ok, iters = robot.plan_entry(m, T_pre, lines, idx.q_home, ik,
                                                     robot.GRIPPER_OPEN_M, 4)
            rows.append({"name": f"{fixture}_entry_{i}", "success": q is not None,
                         "attempts": int(n_ok),
                         "digest": _digest(q, n_ok, iters, *[p.q_knots for p in paths])})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mode", choices=("record", "compare"))
    p.add_argument("digests", help="JSON file of digests (written by record, read by compare)")
    a = p.parse_args(argv)
    out = pathlib.Path(a.digests)
    rows = problems()
    if a.mode == "record":
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"envs": str(pathlib.Path(envs.__file__).parent),
                                   "environment": _provenance().environment(),
                                   "problems": rows}, indent=1))
        tmp.replace(out)
        print(f"recorded {len(rows)} IK problems in {out}")
        return 0
    if not out.is_file():
        raise SystemExit(f"{out} does not exist: run `record` first (before the change)")
    recorded = json.loads(out.read_text())
    before = {r["name"]: r for r in recorded["problems"]}
    changed = [r for r in rows if before.get(r["name"], {}).get("digest") != r["digest"]]
    print(f"{len(rows) - len(changed)} of {len(rows)} IK problems bitwise identical")
    for r in changed:
        b = before.get(r["name"], {})
        was = f"success {b.get('success')}, {b.get('attempts')} attempts" if b else "new"
        print(f"  changed: {r['name']} ({was} -> success {r['success']}, "
              f"{r['attempts']} attempts)")
    note = _provenance().digests_note(recorded.get("environment"), "record on this machine "
                                      "from the commit before the change (NDFJAX_CHECKOUT)")
    if changed and note:
        print(note)
    return 1 if changed or len(rows) != len(before) else 0


if __name__ == "__main__":
    raise SystemExit(main())
