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


# Coarse grids: these tests check reading, repair and sizing, not the voxelisation.
_FAST = {"grid_pitch_m": 0.006, "piece_pitch_m": 0.01}


def test_open_box_is_refused_then_capped_on_request(tmp_path):
    path = tmp_path / "open_box.stl"
    open_box = _box_with_one_face_removed()
    assert not open_box.is_watertight
    open_box.export(path)
    # The missing side is 16% of the surface: a missing part, not a scan hole.
    with pytest.raises(ValueError, match=r"open_box.stl is open: .* 16% .* max_fill_fraction"):
        mesh_io.load_mesh_instance(path, "bowl", size_m=0.06, size_axis="height")
    inst = mesh_io.load_mesh_instance(path, "bowl", size_m=0.06, size_axis="height",
                                      max_fill_fraction=1.0)
    assert inst.mesh.is_watertight
    assert abs(inst.mesh.volume - 0.04 * 0.05 * 0.06) < 1e-9
    np.testing.assert_allclose(
        inst.mesh.bounds, [[-0.02, -0.025, 0], [0.02, 0.025, 0.06]], atol=1e-9
    )


def test_small_hole_is_filled(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[1:], process=False)  # 1 of 1280 gone
    path = tmp_path / "holed.ply"
    holed.export(path)
    inst = mesh_io.load_mesh_instance(path, "bowl", **_FAST)
    assert inst.mesh.is_watertight
    # The cap (one flat fan) differs from the missing triangle by far less than 1e-3 of the volume.
    assert abs(inst.mesh.volume - sphere.volume) < 1e-3 * sphere.volume


def _cylinder_obj_text(n: int, radius: float, height: float, top: bool = True) -> str:
    """OBJ of a closed cylinder whose side carries a texture seam at angle 0: the seam's
    vertices appear twice (u = 0 and u = 1), as texture-mapped models store them."""
    lines = []
    for z in (0.0, height):  # rings of n + 1 vertices; vertex n repeats vertex 0's position
        for j in range(n + 1):
            a = 2 * np.pi * (j % n) / n
            lines.append(f"v {radius * np.cos(a):.10f} {radius * np.sin(a):.10f} {z:.10f}")
    lines += [f"v 0 0 {z}" for z in (0.0, height)]  # cap centres: 2n + 2, 2n + 3
    lines += [f"vt {j / n:.10f} {z}" for z in (0, 1) for j in range(n + 1)]
    lines += ["vt 0.5 0.5"]
    b = lambda j: j + 1  # noqa: E731  (1-based OBJ indices)
    t = lambda j: n + 2 + j  # noqa: E731
    cb, ct, cuv = 2 * n + 3, 2 * n + 4, 2 * n + 3
    for j in range(n):
        lines.append(f"f {b(j)}/{b(j)} {b(j + 1)}/{b(j + 1)} {t(j + 1)}/{t(j + 1)}")
        lines.append(f"f {b(j)}/{b(j)} {t(j + 1)}/{t(j + 1)} {t(j)}/{t(j)}")
        lines.append(f"f {cb}/{cuv} {b((j + 1) % n)}/{cuv} {b(j)}/{cuv}")
        if top:
            lines.append(f"f {ct}/{cuv} {t(j)}/{cuv} {t((j + 1) % n)}/{cuv}")
    return "\n".join(lines) + "\n"


def test_texture_seams_are_welded(tmp_path):
    path = tmp_path / "seam_cylinder.obj"
    path.write_text(_cylinder_obj_text(32, 0.04, 0.10))
    assert not trimesh.load(path, force="mesh").is_watertight  # as trimesh reads it: split
    inst = mesh_io.load_mesh_instance(path, "mug", **_FAST)
    assert inst.mesh.is_watertight
    prism = 0.5 * 32 * np.sin(2 * np.pi / 32) * 0.04**2 * 0.10  # exact volume of the 32-gon prism
    assert abs(inst.mesh.volume - prism) < 1e-9 * prism / 1e-6


def test_open_cup_is_refused(tmp_path):
    path = tmp_path / "open_cup.obj"
    path.write_text(_cylinder_obj_text(32, 0.04, 0.10, top=False))
    with pytest.raises(ValueError, match=r"open_cup.obj is open: .*single sheet.*Solidify"):
        mesh_io.load_mesh_instance(path, "mug", **_FAST)


def test_cubes_sharing_an_edge_are_non_manifold(tmp_path):
    a = trimesh.creation.box((0.04, 0.04, 0.04))
    b = trimesh.creation.box((0.04, 0.04, 0.04))
    b.apply_translation([0.04, 0.04, 0.0])  # touches a along the edge x = y = 0.02
    path = tmp_path / "two_cubes.stl"
    trimesh.util.concatenate([a, b]).export(path)
    with pytest.raises(ValueError, match=r"two_cubes.stl is non-manifold: 1 edge shared"):
        mesh_io.load_mesh_instance(path, "bowl", **_FAST)


def test_internal_wall_is_removed(tmp_path):
    """A box split in two by an internal wall (its rim edges shared by three triangles, as in
    robosuite's bottle) loads as the box."""
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * 0.02
    v = np.array([[x, y, z] for z in (-0.04, 0.0, 0.04) for x, y in corners])
    quads = [[0, 3, 2, 1], [8, 9, 10, 11], [4, 5, 6, 7]]  # bottom, top, the internal wall
    for level in (0, 4):
        quads += [[level + i, level + (i + 1) % 4, level + 4 + (i + 1) % 4, level + 4 + i]
                  for i in range(4)]
    faces = [[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads]
    path = tmp_path / "walled_box.ply"
    trimesh.Trimesh(v, faces, process=False).export(path)
    inst = mesh_io.load_mesh_instance(path, "bottle", size_m=0.08, **_FAST)
    assert inst.mesh.is_watertight and len(inst.mesh.faces) == 20
    assert abs(inst.mesh.volume - 0.04 * 0.04 * 0.08) < 1e-6 * 0.04 * 0.04 * 0.08  # float32 PLY


def test_touching_closed_parts_stay_separate():
    """Two closed boxes that touch along an edge, each with its own vertices, are valid as
    they are (not welded into a non-manifold mesh)."""
    a = trimesh.creation.box((0.04, 0.04, 0.04))
    b = a.copy()
    b.apply_translation([0.04, 0.04, 0.0])
    two = trimesh.Trimesh(np.vstack([a.vertices, b.vertices]),
                          np.vstack([a.faces, b.faces + 8]), process=False)
    m = mesh_io.repair_mesh(two)
    assert m.is_watertight and abs(m.volume - 2 * 0.04**3) < 1e-12


def test_degenerate_mesh(tmp_path):
    path = tmp_path / "line.obj"
    verts = "\n".join(f"v {0.01 * i} {0.02 * i} 0" for i in range(5))  # collinear
    path.write_text(verts + "\nf 1 2 3\nf 2 3 4\nf 3 4 5\nf 1 3 5\n")
    with pytest.raises(ValueError, match=r"line.obj is degenerate"):
        mesh_io.load_mesh_instance(path, "bowl", **_FAST)


def test_finned_mesh_is_non_manifold(tmp_path):
    box = trimesh.creation.box((0.04, 0.04, 0.04))
    # A fin: a third triangle on one edge makes the mesh non-manifold; hole filling cannot fix it.
    v0, v1 = box.vertices[box.faces[0][0]], box.vertices[box.faces[0][1]]
    fin = np.array([v0, v1, (v0 + v1) / 2 + [0.0, 0.0, 0.05]])
    finned = trimesh.Trimesh(
        np.vstack([box.vertices, fin]), np.vstack([box.faces, [[8, 9, 10]]]), process=False
    )
    path = tmp_path / "finned.ply"
    finned.export(path)
    with pytest.raises(ValueError,
                       match=r"finned.ply is non-manifold: 1 edge shared .*\(and 2 edges border"):
        mesh_io.load_mesh_instance(path, "mug", size_m=0.1)


def test_unreadable_files_raise_clear_errors(tmp_path):
    junk = tmp_path / "junk.stl"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 300, np.uint8).tobytes())
    with pytest.raises(ValueError, match=r"junk.stl: as binary STL its header announces") as e:
        mesh_io.load_mesh_instance(junk, "mug")
    assert "charset" not in str(e.value) and "Export the object again" in str(e.value)
    cut = tmp_path / "cut.stl"
    trimesh.creation.box((0.1, 0.1, 0.1)).export(cut)
    cut.write_bytes(cut.read_bytes()[:-20])
    with pytest.raises(ValueError, match=r"cut.stl: as binary STL .* 12 triangles"):
        mesh_io.load_mesh_instance(cut, "mug")
    junk_obj = tmp_path / "junk.obj"
    junk_obj.write_bytes(junk.read_bytes())
    with pytest.raises(ValueError, match=r"junk.obj: (it is not text|it holds no triangles)"):
        mesh_io.load_mesh_instance(junk_obj, "mug")
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.ply is empty"):
        mesh_io.load_mesh_instance(empty, "mug")
    with pytest.raises(ValueError, match="missing.obj does not exist"):
        mesh_io.load_mesh_instance(tmp_path / "missing.obj", "mug", size_m=0.1)
    (tmp_path / "mug.txt").write_text("v 0 0 0\n")
    with pytest.raises(ValueError, match="unknown extension"):
        mesh_io.load_mesh_instance(tmp_path / "mug.txt", "mug", size_m=0.1)
    with pytest.raises(ValueError, match="unknown category"):
        mesh_io.load_mesh_instance(junk, "teapot", size_m=0.1)
    with pytest.raises(ValueError, match="size_axis"):
        mesh_io.load_mesh_instance(junk, "mug", size_m=0.1, size_axis="width")


def test_metric_scale_rule():
    lo, hi = mesh_io.SIZE_RANGES_M["mug"]
    mid = 0.5 * (lo + hi)
    wide_short = np.array([mid, 0.6 * mid, 0.5 * mid])  # largest dimension in range
    assert mesh_io.metric_scale(wide_short, "mug")[0] == 1.0  # native, metres
    s_mm, how = mesh_io.metric_scale(1000 * wide_short, "mug")
    assert s_mm == 1e-3 and "mm" in how
    assert mesh_io.metric_scale(100 * wide_short, "mug")[0] == 1e-2
    assert mesh_io.metric_scale(wide_short / 0.0254, "mug")[0] == 0.0254
    # Out of range in every unit: the largest dimension goes to the nearer end, or to size_u.
    for ext, target in (([0.5, 0.3, 0.2], hi), ([0.03, 0.02, 0.01], lo)):
        scale, how = mesh_io.metric_scale(np.array(ext), "mug")
        assert abs(scale * max(ext) - target) < 1e-12 and "rescaled" in how
    scale, _ = mesh_io.metric_scale(np.array([0.5, 0.3, 0.2]), "mug", size_u=0.25)
    assert abs(scale * 0.5 - (lo + 0.25 * (hi - lo))) < 1e-12
    with pytest.raises(ValueError, match="size_u"):
        mesh_io.metric_scale(wide_short, "mug", size_u=1.5)


def test_sizing_keeps_proportions(tmp_path):
    """A short wide mug keeps its native size (not stretched to a drawn height); a bottle too
    tall for its range is scaled uniformly."""
    mug = trimesh.creation.box((0.12, 0.08, 0.07))  # 7 cm tall, 12 cm wide, metres
    for units, factor in (("m", 1.0), ("mm", 1000.0)):
        path = tmp_path / f"mug_{units}.stl"
        mug.copy().apply_scale(factor).export(path)
        inst = mesh_io.load_mesh_instance(path, "mug", size_u=0.9, **_FAST)
        np.testing.assert_allclose(inst.mesh.extents, [0.12, 0.08, 0.07], rtol=1e-6)
        assert f"file in {units}" in inst.sizing
    # A vertex that no triangle uses does not count in the size.
    stray = trimesh.Trimesh(np.vstack([mug.vertices, [5.0, 5.0, 5.0]]), mug.faces, process=False)
    np.testing.assert_allclose(np.ptp(mesh_io.repair_mesh(stray).vertices, axis=0),
                               [0.12, 0.08, 0.07], rtol=1e-9)
    tall = trimesh.creation.box((0.07, 0.07, 0.62))  # 62 cm (or 62 mm): outside in every unit
    path = tmp_path / "tall.stl"
    tall.export(path)
    inst = mesh_io.load_mesh_instance(path, "bottle", **_FAST)
    hi = mesh_io.SIZE_RANGES_M["bottle"][1]
    np.testing.assert_allclose(inst.mesh.extents, np.array([0.07, 0.07, 0.62]) * hi / 0.62,
                               rtol=1e-6)
    assert "rescaled" in inst.sizing


def _box_with_tiny_edge(edge_m: float):
    """A box whose top corner triangle is split by a vertex `edge_m` from the corner."""
    box = trimesh.creation.box((0.04, 0.05, 0.06))
    corner = int(np.argmax(box.vertices @ [1.0, 1.0, 1.0]))  # (0.02, 0.025, 0.03)
    i = int(np.nonzero((box.faces == corner).any(1) & (box.face_normals[:, 2] > 0.5))[0][0])
    f = list(box.faces[i])
    k = f.index(corner)
    a, b, c = f[k], f[(k + 1) % 3], f[(k + 2) % 3]
    u = box.vertices[[b, c]] - box.vertices[a]
    bisector = (u / np.linalg.norm(u, axis=1, keepdims=True)).sum(0)
    p = box.vertices[a] + edge_m * bisector / np.linalg.norm(bisector)
    n = len(box.vertices)
    faces = np.vstack([np.delete(box.faces, i, 0), [[a, b, n], [b, c, n], [c, a, n]]])
    return trimesh.Trimesh(np.vstack([box.vertices, p]), faces, process=False)


def test_export_keeps_small_edges(tmp_path):
    tiny = _box_with_tiny_edge(5e-7)
    assert tiny.is_watertight
    for suffix in (".obj", ".ply"):
        path = tmp_path / f"tiny{suffix}"
        mesh_io.export_mesh(tiny, path)
        back = mesh_io.repair_mesh(mesh_io.read_mesh(path), path)
        assert len(back.vertices) == 9 and back.is_watertight
        # OBJ: decimals resolve the shortest edge to 1e-3 of it; PLY: float64, exact.
        assert np.abs(np.sort(back.edges_unique_length)[0] - 5e-7) < 1e-3 * 5e-7
    with pytest.raises(ValueError, match="float32"):
        mesh_io.export_mesh(_box_with_tiny_edge(1e-10), tmp_path / "tiny.stl")


def test_collapsed_small_edge_is_still_accepted(tmp_path):
    """Written with 6 decimals the sub-micrometre edge collapses; the degenerate triangles it
    leaves are dropped instead of the mesh being rejected."""
    path = tmp_path / "six_decimals.obj"
    path.write_text(trimesh.exchange.obj.export_obj(_box_with_tiny_edge(5e-7), digits=6))
    assert len(trimesh.load(path, force="mesh").vertices) == 8  # the edge collapsed
    inst = mesh_io.load_mesh_instance(path, "bowl", size_m=0.06, **_FAST)
    assert inst.mesh.is_watertight
    assert abs(inst.mesh.volume - 0.04 * 0.05 * 0.06) < 1e-9


def testgreedy_boxes_partition_voxels_exactly():
    occ = np.random.default_rng(2).uniform(size=(7, 6, 5)) < 0.6
    cover = np.zeros(occ.shape, int)
    for a, b in mesh_io.greedy_boxes(occ):
        cover[a[0] : b[0], a[1] : b[1], a[2] : b[2]] += 1
    np.testing.assert_array_equal(cover, occ.astype(int))
