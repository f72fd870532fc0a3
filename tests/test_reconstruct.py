"""The network's own shape (ndfjax/reconstruct.py): marching cubes, boxes, Chamfer, end to end."""

import numpy as np
import pytest
import trimesh

from ndfjax import reconstruct


def _sphere_grid(radius=0.03, spacing=0.002, n=40) -> reconstruct.Grid:
    lo = -0.5 * spacing * (n - 1) * np.ones(3)
    axes = [lo[i] + spacing * np.arange(n) for i in range(3)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    # a smooth occupancy: 0.5 exactly on the sphere, a logistic of the signed distance
    occ = 1.0 / (1.0 + np.exp((np.linalg.norm(p, axis=-1) - radius) / 0.002))
    return reconstruct.Grid(occ.astype(np.float32), lo, spacing)


def test_marching_cubes_recovers_a_sphere():
    """Closed form: vertices on the 0.5 level of a smooth field lie on the sphere to within
    linear-interpolation error (a small fraction of the 2 mm cell: 0.2 mm allowed), and the
    closed surface's volume (trimesh, an independent computation) is 4/3 pi r^3 to 2% (the
    polygonal surface cuts inside the sphere between vertices)."""
    r = 0.03
    v, f = reconstruct.mesh_from_grid(_sphere_grid(r), 0.5)
    assert np.abs(np.linalg.norm(v, axis=1) - r).max() < 2e-4
    m = trimesh.Trimesh(v, f)
    assert m.is_watertight
    assert m.volume == pytest.approx(4.0 / 3.0 * np.pi * r ** 3, rel=0.02)  # outward winding


def test_surface_is_closed_where_the_object_meets_the_grid_side():
    g = reconstruct.Grid(np.ones((6, 6, 6), np.float32), np.zeros(3), 0.01)
    v, f = reconstruct.mesh_from_grid(g, 0.5)
    assert trimesh.Trimesh(v, f).is_watertight


def test_empty_grid_is_a_clear_error():
    g = reconstruct.Grid(np.zeros((8, 8, 8), np.float32), np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="no grid cell has occupancy"):
        reconstruct.mesh_from_grid(g)


def test_small_specks_are_dropped():
    g = _sphere_grid()
    occ = g.occ.copy()
    occ[1:3, 1:3, 1:3] = 1.0  # a speck far from the sphere, a few faces
    v, f = reconstruct.mesh_from_grid(g._replace(occ=occ), 0.5, min_component_frac=0.05)
    assert len(trimesh.Trimesh(v, f).split(only_watertight=False)) == 1
    v2, f2 = reconstruct.mesh_from_grid(g._replace(occ=occ), 0.5, min_component_frac=0.0)
    assert len(trimesh.Trimesh(v2, f2).split(only_watertight=False)) == 2


def _rasterise(pieces, corner, side, shape):
    """Voxels whose centres lie inside any box (the independent reference for the boxes)."""
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    centres = corner + side * (idx + 0.5)
    inside = np.zeros(shape, int)
    for pc in pieces:
        inside += np.all(np.abs(centres - pc.pos) < pc.size, axis=-1)
    return inside


@pytest.mark.parametrize("kind", ["cup", "random"])
def test_boxes_cover_exactly_the_occupied_voxels_once(kind):
    """The boxes are a partition of the occupied voxels: rasterised back, every occupied voxel
    is covered exactly once and no free one is (exact: integer voxel counts)."""
    rng = np.random.default_rng(0)
    n = 12
    if kind == "cup":  # a hollow, open-topped box: concave, as a mug or a bowl
        occ = np.zeros((n, n, n), bool)
        occ[2:10, 2:10, 1:9] = True
        occ[3:9, 3:9, 2:9] = False
    else:
        occ = rng.random((n, n, n)) < 0.3
    side = 0.005
    g = reconstruct.Grid(occ.astype(np.float32), np.full(3, 0.5 * side), side)
    pieces = reconstruct.box_pieces(g, 0.5, voxel_m=side)
    covered = _rasterise(pieces, np.zeros(3), side, occ.shape)
    assert covered.max() == 1
    np.testing.assert_array_equal(covered.astype(bool), occ)
    assert all(pc.kind == "box" for pc in pieces)
    if kind == "cup":
        assert len(pieces) <= 12  # merged, not one box per voxel (5 slabs suffice; greedy: more)


def test_boxes_pool_thin_walls_into_coarse_voxels():
    """A one-cell wall (1 mm) survives pooling to 4 mm voxels, and the pieces can be expressed
    relative to an origin (a body placed at the cloud's mean)."""
    occ = np.zeros((16, 16, 16), np.float32)
    occ[5, :, :] = 1.0
    g = reconstruct.Grid(occ, np.full(3, 0.0005), 0.001)
    origin = np.array([0.1, 0.2, 0.3])
    pieces = reconstruct.box_pieces(g, 0.5, voxel_m=0.004, origin_world=origin)
    assert len(pieces) == 1
    np.testing.assert_allclose(pieces[0].size, [0.002, 0.008, 0.008], atol=1e-12)
    np.testing.assert_allclose(pieces[0].pos + origin, [0.006, 0.008, 0.008], atol=1e-12)


def test_nearest_distances_against_a_kd_tree():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3000, 3)), rng.normal(size=(2500, 3))
    np.testing.assert_allclose(reconstruct.nearest_distances(a, b, chunk=700),
                               cKDTree(b).query(a)[0], rtol=1e-9, atol=1e-9)


def test_chamfer_of_two_offset_planes_is_the_offset():
    """Closed form: dense samples of two parallel squares 3 mm apart: both directions ~3 mm
    (each point's nearest neighbour is the one straight across: exact up to rounding)."""
    g = np.stack(np.meshgrid(np.linspace(0, 0.1, 41), np.linspace(0, 0.1, 41)), -1)
    g = g.reshape(-1, 2)
    a = np.c_[g, np.zeros(len(g))]
    b = np.c_[g, np.full(len(g), 0.003)]
    c = reconstruct.chamfer_mm(a, b)
    for k in ("accuracy", "completeness", "chamfer"):
        assert c[k] == pytest.approx(3.0, abs=1e-6)


def test_surface_points_lie_on_the_mesh_uniformly():
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    pts = reconstruct.surface_points(box.vertices, box.faces, 20000, seed=3)
    d = np.abs(trimesh.proximity.signed_distance(box, pts))
    assert d.max() < 1e-9
    # area-weighted: the two 0.2 x 0.3 faces (x = +-0.05) carry 2 x 0.06 of the 0.22 m^2
    frac = np.mean(np.isclose(np.abs(pts[:, 0]), 0.05))
    assert frac == pytest.approx(0.12 / 0.22, abs=0.015)  # 4 sigma of a binomial at n=20000


def test_config_is_checked():
    for bad in ({"resolution": 4}, {"level": 1.0}, {"margin_m": -0.1}, {"piece_voxel_m": 0.0},
                {"min_component_frac": 1.0}):
        with pytest.raises(ValueError, match="ReconConfig"):
            reconstruct.ReconConfig(**bad)


def test_shipped_network_completes_a_partial_mug():
    """End to end with the shipped weights on a procedural test mug seen by the four scene
    cameras: the reconstruction (from the partial cloud only) covers the true surface better
    than the observed points do (the unseen back is filled in), and its Chamfer distance stays
    under 6 mm (2.9 mm at resolution 48, measured at this seed; the bound catches a broken grid
    or frame, not small changes of the network)."""
    import jax

    import ndfjax
    from ndfjax import data, shapes

    net_cfg, params = ndfjax.load_pretrained()
    p = shapes.sample_params("mug", shapes.split_seeds("test", 1)[0])
    T = np.eye(4)
    cloud, n = data.partial_cloud(jax.random.key(0), p, T)
    cloud = np.asarray(cloud, np.float64)
    rec = reconstruct.reconstruct(params, net_cfg, cloud,
                                  reconstruct.ReconConfig(resolution=24, chunk=4096))
    mesh = shapes.mesh(p)
    true_pts = reconstruct.surface_points(mesh.vertices, mesh.faces, 3000, seed=0)
    rec_pts = reconstruct.surface_points(rec.vertices, rec.faces, 3000, seed=1)
    c = reconstruct.chamfer_mm(rec_pts, true_pts)
    assert c["chamfer"] < 6.0
    assert c["completeness"] < reconstruct.nearest_distances(true_pts, cloud).mean() * 1e3
