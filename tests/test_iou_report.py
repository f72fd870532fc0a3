"""experiments.iou_report on a tiny network and a generated mesh folder (CPU).

What it proves: the program measures every model on the procedural families and on each mesh
at the asked number of poses, writes the JSON and the table, and refuses a folder without
category sub-folders with a message that says the layout; the mesh IoU is right where it has a
closed form (a network whose logit is +100 everywhere predicts every query point inside, so its
IoU is the fraction of the mesh's uniform points that are inside, read from the cache).
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
import trimesh

from experiments import iou_report
from ndfjax import checkpoint, pretrained, train


def _export(tmp_path, name, params, cfg):
    run = tmp_path / f"run_{name}"
    state = train.init_state(cfg)._replace(params=params)
    train.save_checkpoint(run / "ckpt", state, cfg)
    return str(pretrained.export_weights(run / "ckpt", tmp_path / name))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("iou")
    cfg = train.TrainConfig.tiny(eval_grid=8)
    params = train.init_state(cfg).params
    full = jax.tree_util.tree_map(lambda a: a, params)
    full["decoder"]["fc_out"]["W"] = np.zeros_like(params["decoder"]["fc_out"]["W"])
    full["decoder"]["fc_out"]["b"] = np.full_like(params["decoder"]["fc_out"]["b"], 100.0)
    meshes = tmp / "meshes" / "bottle"
    meshes.mkdir(parents=True)
    trimesh.creation.cylinder(radius=0.03, height=0.16, sections=32).export(meshes / "cyl.stl")
    weights = (("random", _export(tmp, "random", params, cfg)),
               ("full", _export(tmp, "full", full, cfg)))
    return tmp, weights


def test_report_and_closed_form(setup):
    tmp, weights = setup
    cfg = iou_report.IouReportConfig(weights=weights, families=("v1",),
                                     meshes=str(tmp / "meshes"), mesh_poses=2, instances=1,
                                     eval_grid=8, mesh_cache=str(tmp / "cache"),
                                     out=str(tmp / "out"))
    payload = iou_report.run(cfg)
    on_disk = json.loads((tmp / "out" / "iou_report.json").read_text())
    assert on_disk["models"].keys() == {"random", "full"}
    md = (tmp / "out" / "iou_report.md").read_text()
    assert "random (v1, 0 steps)" in md and "| bottle/cyl.stl upright |" in md
    for row in payload["models"].values():
        assert set(row["procedural"]["v1"]) >= {"mug/upright", "bottle/arbitrary"}
        for pose in ("upright", "arbitrary"):
            cell = row["meshes"]["bottle/cyl.stl"][pose]
            assert cell["n"] == 2 and 0.0 <= cell["min"] <= cell["iou"] <= 1.0
    # Closed form: everything predicted inside -> IoU = inside fraction of the uniform points.
    item = iou_report.prepare_meshes(cfg)[0]
    inside = float(np.mean(checkpoint.host(item["bank"].occ_uniform)[0]))
    full = payload["models"]["full"]["meshes"]["bottle/cyl.stl"]
    for pose in ("upright", "arbitrary"):
        assert full[pose]["iou"] == pytest.approx(inside, abs=1e-6)  # float32 counts


def test_bad_mesh_folder_says_the_layout(tmp_path):
    (tmp_path / "misc").mkdir()
    with pytest.raises(FileNotFoundError, match="DIR/<category>/"):
        iou_report.mesh_folders(str(tmp_path))
    with pytest.raises(SystemExit):
        iou_report.parse_args(["--weights", "no_equals_sign"])
