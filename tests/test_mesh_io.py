"""Tests of ndfjax.mesh_io: users' meshes get rescaled, framed, repaired, voxelised and boxed."""

import jax
import numpy as np
import pytest
import trimesh

from ndfjax import mesh_io, shapes

_PITCH = 0.002
_OCC_TOL_M = 0.5 * np.sqrt(3) * _PITCH + 2e-4  # nearest-voxel lookup + tessellation
_SDF_TOL_M = 1.5e-3  # distance transform on voxel centres: about one pitch


@pytest.fixture(scope="module")
def mug():
    p = shapes.sample_params("mug", 0)
    return p, shapes.mesh(p)


@pytest.mark.parametrize("fmt", ["obj", "stl", "ply"])
def test_reloaded_procedural_mug_matches_original(tmp_path, mug, fmt):
    """Exported y-up at 10x scale, reloaded: same volume, frame, occupancy, and the handle hole
    stays free in the box pieces while the walls are covered."""
    p, m = mug
    m2 = m.copy()
    m2.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # z -> y
    m2.apply_scale(10.0)
    path = tmp_path / f"mug.{fmt}"
    m2.export(path)
    inst = mesh_io.load_mesh_instance(
        path, "mug", size_m=float(m.extents[2]), up_axis="y", grid_pitch_m=_PITCH
    )
    assert inst.mesh.is_watertight
    assert abs(inst.scale - 0.1) < 1e-6
    assert abs(inst.mesh.volume - m.volume) < 1e-3 * m.volume
    lo, hi = inst.bounding_box()
    np.testing.assert_allclose(lo, m.bounds[0], atol=3e-4)
    np.testing.assert_allclose(hi, m.bounds[1], atol=3e-4)

    rng = np.random.default_rng(0)
    pts = np.concatenate(
        [rng.uniform(lo, hi, (800, 3)), m.sample(800, seed=0) + rng.normal(0, 0.003, (800, 3))]
    )
    d = shapes.sdf_np(p, pts)
    occ = np.asarray(jax.vmap(inst.occupancy)(pts.astype(np.float32)))
    assert np.all(np.abs(d[occ != (d < 0)]) < _OCC_TOL_M)
    covered = shapes.points_in_pieces(inst.pieces, pts)
    assert covered[d < -1e-3].all()
    assert not covered[d > 2 * 0.003 + 1e-3].any()  # at most one coarse voxel beyond the surface
    T = shapes.semantic_frames(p)["T_obj_handle"]
    ang, rad = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, 0.01, 4))
    disk = T[:3, 0] * (rad * np.cos(ang)).reshape(-1, 1) + T[:3, 1] * (rad * np.sin(ang)).reshape(
        -1, 1
    )
    peg = T[:3, 3] + disk[:, None, :] + np.linspace(-0.06, 0.06, 25)[None, :, None] * T[:3, 2]
    assert not shapes.points_in_pieces(inst.pieces, peg.reshape(-1, 3)).any()


def test_grid_sdf_close_to_exact_sdf(tmp_path):
    p = shapes.sample_params("bottle", 0)
    path = tmp_path / "bottle.stl"
    shapes.mesh(p).export(path)
    inst = mesh_io.load_mesh_instance(path, "bottle", size_m=float(shapes.mesh(p).extents[2]))
    rng = np.random.default_rng(1)
    lo, hi = inst.bounding_box()
    pts = rng.uniform(lo - 0.01, hi + 0.01, (1000, 3)).astype(np.float32)  # inside the grid
    d = jax.jit(jax.vmap(inst.sdf))(pts)
    assert np.abs(np.asarray(d) - shapes.sdf_np(p, pts)).max() < _SDF_TOL_M
    g = jax.grad(inst.sdf)(pts[0])
    assert np.all(np.isfinite(np.asarray(g)))


def _box_with_one_face_removed():
    box = trimesh.creation.box((0.04, 0.05, 0.06))
    top = box.face_normals[:, 2] > 0.5  # the two triangles of the +z side
    assert top.sum() == 2
    return trimesh.Trimesh(box.vertices, box.faces[~top], process=False)


def test_open_box_is_repaired(tmp_path):
    path = tmp_path / "open_box.stl"
    open_box = _box_with_one_face_removed()
    assert not open_box.is_watertight
    open_box.export(path)
    inst = mesh_io.load_mesh_instance(path, "bowl", size_m=0.06, size_axis="height")
    assert inst.mesh.is_watertight
    assert abs(inst.mesh.volume - 0.04 * 0.05 * 0.06) < 1e-9
    np.testing.assert_allclose(
        inst.mesh.bounds, [[-0.02, -0.025, 0], [0.02, 0.025, 0.06]], atol=1e-9
    )


def test_unrepairable_and_unreadable_files_raise(tmp_path):
    box = trimesh.creation.box((0.04, 0.04, 0.04))
    # A fin: a third triangle on one edge makes the mesh non-manifold; hole filling cannot fix it.
    v0, v1 = box.vertices[box.faces[0][0]], box.vertices[box.faces[0][1]]
    fin = np.array([v0, v1, (v0 + v1) / 2 + [0.0, 0.0, 0.05]])
    finned = trimesh.Trimesh(
        np.vstack([box.vertices, fin]), np.vstack([box.faces, [[8, 9, 10]]]), process=False
    )
    path = tmp_path / "finned.ply"
    finned.export(path)
    with pytest.raises(ValueError, match="finned.ply"):
        mesh_io.load_mesh_instance(path, "mug", size_m=0.1)
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"\x00\x01 this is not a mesh")
    with pytest.raises(ValueError, match="junk.stl"):
        mesh_io.load_mesh_instance(junk, "mug", size_m=0.1)
    with pytest.raises(ValueError):
        mesh_io.load_mesh_instance(tmp_path / "missing.obj", "mug", size_m=0.1)
    with pytest.raises(ValueError):
        mesh_io.load_mesh_instance(junk, "teapot", size_m=0.1)
    with pytest.raises(ValueError):
        mesh_io.load_mesh_instance(junk, "mug", size_m=0.1, size_axis="width")


def test_greedy_boxes_partition_voxels_exactly():
    occ = np.random.default_rng(2).uniform(size=(7, 6, 5)) < 0.6
    cover = np.zeros(occ.shape, int)
    for a, b in mesh_io._greedy_boxes(occ):
        cover[a[0] : b[0], a[1] : b[1], a[2] : b[2]] += 1
    np.testing.assert_array_equal(cover, occ.astype(int))
