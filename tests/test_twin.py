"""The reconstruction's twin (envs/twin.py): its mass against closed forms, and the policy's
execution on it (grasp held or missed) in the robot scene."""

import numpy as np
import pytest

from envs import pipeline, sim_check, twin
from envs import scene as scene_lib
from ndfjax import reconstruct

_HALF = np.array([0.02, 0.02, 0.06])  # a 4 x 4 x 12 cm box: fits the 8 cm finger opening
_SPACING = 0.002


def _box_grid(centre: np.ndarray) -> reconstruct.Grid:
    """Occupancy 1 at cell centres inside the box (half sizes _HALF around centre), 0 outside."""
    lo = centre - _HALF - 4 * _SPACING
    n = np.ceil(2 * (_HALF + 4 * _SPACING) / _SPACING).astype(int) + 1
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1)
    p = lo + _SPACING * idx
    inside = np.all(np.abs(p - centre) <= _HALF, axis=-1)
    return reconstruct.Grid(inside.astype(np.float32), lo, _SPACING)


def _twin(centre):
    cfg = sim_check.SimCheckConfig(voxel_m=0.006)
    grid = _box_grid(centre)
    obj = sim_check.object_from_grid(grid, cfg)
    return twin.twin_from_grid(grid, obj, cfg.level), obj


def test_twin_volume_between_the_box_and_its_dilation():
    """The twin's surface (marching cubes at level 0.2 of a 0/1 grid) lies between the box's
    faces and one cell outside them, so its volume lies between the box's and the box dilated
    by one cell on every side (closed forms; the cells whose centres are inside reach at most
    one cell beyond the faces). Its collision pieces are the check's boxes, its frame at their
    centre."""
    import trimesh

    centre = np.array([0.01, -0.02, 0.06])
    tw, obj = _twin(centre)
    assert tw.mass_from == "surface"
    mesh = trimesh.Trimesh(tw.asset.vertices, tw.asset.faces)
    assert mesh.is_watertight
    v_box = float(np.prod(2 * _HALF))
    v_dilated = float(np.prod(2 * (_HALF + _SPACING)))
    assert v_box * 0.99 < mesh.volume < v_dilated, (mesh.volume, v_box, v_dilated)
    assert len(tw.asset.pieces) == len(obj.pieces)
    assert all(a is b for a, b in zip(tw.asset.pieces, obj.pieces, strict=True))
    np.testing.assert_allclose(tw.T_world_obj[:3, 3], obj.T_world_body[:3, 3], atol=0)
    np.testing.assert_allclose(tw.T_world_obj[:3, :3], np.eye(3), atol=0)
    # The mesh is in the twin's frame: centred on the box to a cell (the grid is symmetric).
    np.testing.assert_allclose(mesh.bounds.mean(0) + tw.T_world_obj[:3, 3], centre,
                               atol=_SPACING)


def test_box_union_volume_is_closed_form():
    """Two overlapping boxes (the mass fallback): union volume = a + b - overlap, to 1e-9."""
    from ndfjax import shapes

    a = shapes.CollisionPiece("box", np.zeros(3), np.array([1.0, 0, 0, 0]),
                              np.array([0.01, 0.01, 0.01]))
    b = shapes.CollisionPiece("box", np.array([0.01, 0.0, 0.0]), np.array([1.0, 0, 0, 0]),
                              np.array([0.01, 0.01, 0.01]))
    import trimesh

    v, f = twin._box_union([a, b])
    vol = trimesh.Trimesh(v, f).volume
    assert vol == pytest.approx(8e-6 + 8e-6 - 4e-6, rel=1e-9)


def _side_grasp(p_world, dx=0.0):
    """TCP approaching along world +x at p_world, fingers closing along world y."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    T[:3, 3] = p_world + np.array([dx, 0.0, 0.0])
    return T


@pytest.fixture(scope="module")
def box_twin_scene():
    centre = scene_lib.object_on_table_pose()[:3, 3] + np.array([0.0, 0.0, _HALF[2]])
    tw, _ = _twin(centre)
    return tw, twin.build(scene_lib.SceneConfig(task="bottle"), tw), centre


def test_execute_holds_the_twin_or_misses_it(box_twin_scene):
    """The executor grasps and lifts the twin as a real object: a side grasp at its centre
    passes the grasp check (the place, 15 cm above the table in mid-air, then fails at or
    after the place motion); the same grasp 15 cm beside it fails at the grasp."""
    tw, scene, centre = box_twin_scene
    T_g = _side_grasp(centre)
    T_p = T_g.copy()
    T_p[:3, 3] += np.array([0.0, 0.0, 0.15])
    held = pipeline.Choice(T_g, T_p, np.eye(4), 0.035, np.array([0.0, 0.0, 0.05]))
    out = twin.execute(scene, "bottle", tw, held)
    assert not out.success
    assert out.stage in ("place", "place_check"), out
    T_miss = T_g.copy()
    T_miss[:3, 3] += np.array([0.0, 0.15, 0.0])
    missed = held._replace(T_world_tcp_grasp=T_miss)
    out = twin.execute(scene, "bottle", tw, missed)
    assert not out.success
    assert out.stage in ("grasp", "grasp_check"), out
