"""scripts/grasp_energy_probe.py: where a recorded grasp lies in the object's frame."""

import importlib.util
import json
import pathlib

import numpy as np
import pytest

from ndfjax import se3

_PATH = pathlib.Path(__file__).resolve().parent.parent / "scripts" / "grasp_energy_probe.py"
_spec = importlib.util.spec_from_file_location("grasp_energy_probe", _PATH)
probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(probe)


def test_grasp_in_object_frame_matches_the_composed_pose():
    """A grasp built in the object's frame (TCP 0.02 m up, approach along +z: from below)
    and carried into the world by a random object pose reads back as built. Tolerance 1e-9:
    one 4x4 solve in float64."""
    rng = np.random.default_rng(0)
    R_w_o = np.asarray(se3.rpy_to_mat(*rng.uniform(-np.pi, np.pi, 3), xp=np), float)
    T_w_o = np.asarray(se3.make_T(R_w_o, rng.normal(size=3), xp=np), float)
    for approach_z, height in ((1.0, 0.02), (-1.0, 0.10)):
        # Columns: x along the object's x, z (approach) along +-z, y completing the frame.
        R_o_g = np.diag([1.0, -1.0, -1.0]) if approach_z < 0 else np.eye(3)
        T_o_g = np.asarray(se3.make_T(R_o_g, np.array([0.01, 0.0, height]), xp=np), float)
        rec = {"poses": {"T_world_obj_start": T_w_o.tolist(),
                         "T_world_tcp_grasp": (T_w_o @ T_o_g).tolist()}}
        got_h, got_z = probe.grasp_in_object_frame(rec)
        assert abs(got_h - height) < 1e-9 and abs(got_z - approach_z) < 1e-9
        assert (got_z > probe.FLIP_APPROACH_Z) == (approach_z > 0)


def _results(path: pathlib.Path, task: str, records: list) -> str:
    cfg = {"task": task, "pose": "arbitrary", "trials": 2, "seed": 0}
    path.write_text(json.dumps({"config": cfg, "records": records}))
    return str(path)


def test_probe_refuses_files_of_two_cells_and_files_without_grasps(tmp_path):
    """What the probe refuses before it loads a network: two cells, or no trial to probe."""
    mug = _results(tmp_path / "eval_mug_arbitrary_a_s0.json", "mug", [])
    bowl = _results(tmp_path / "eval_bowl_arbitrary_b_s0.json", "bowl", [])
    with pytest.raises(SystemExit, match="not one cell"):
        probe.main([mug, bowl])
    no_poses = [{"trial": 0, "poses": {}}, {"trial": 1, "poses": {}}]
    other = _results(tmp_path / "eval_mug_arbitrary_b_s0.json", "mug", no_poses)
    with pytest.raises(SystemExit, match="no trial to probe"):
        probe.main([mug, other, "--flipped-only"])
    with pytest.raises(SystemExit, match="does not exist"):
        probe.main([str(tmp_path / "missing.json"), mug])
