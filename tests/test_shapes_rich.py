"""Tests of the rich shape family (ndfjax/shapes_rich*.py) through the family-aware ndfjax.shapes
API: distributions, the JAX SDF against independent trimesh meshes and queries, collision
pieces and semantic frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from ndfjax import shapes, shapes_rich

# Mesh vertices lie on the SDF's zero set and the tessellation's chord error is below 0.2 mm
# (shapes.MAX_CHORD_ERROR_M), so containment and the SDF's sign may differ only this close to the
# surface; the SDF may exceed the mesh distance by at most this much too.
_SURFACE_TOL_M = 3e-4
_JAX_VS_HOST_TOL_M = 1e-5  # float32 (JAX) against float64 (NumPy) of the same formulas
_N_PARAM_SEEDS = 40


def _first_seed(category, pred, start=1_000_000):
    """The first test seed whose rich params satisfy pred (e.g. a rectangular core)."""
    for seed in range(start, start + 200):
        p = shapes.sample_params(category, seed, family="rich")
        if pred(p):
            return seed, p
    raise AssertionError(f"no {category} seed satisfies the predicate")


def _has_core(p):
    return bool(np.any(p.core_half > 0))


@pytest.fixture(scope="module")
def cases():
    """(name, params, mesh): plain draws plus a square mug and a rectangular bottle."""
    out = []
    for cat in shapes.CATEGORIES:
        p = shapes.sample_params(cat, 1_000_000, family="rich")
        out.append((f"{cat}-1000000", p))
    for cat in ("mug", "bottle"):
        seed, p = _first_seed(cat, _has_core)
        out.append((f"{cat}-core-{seed}", p))
    return [(name, p, shapes.mesh(p)) for name, p in out]


def test_family_api_defaults_to_v1_and_dispatches():
    v1 = shapes.sample_params("mug", 7)
    assert isinstance(v1, shapes.ShapeParams) and shapes.family_of(v1) == "v1"
    explicit = shapes.sample_params("mug", 7, family="v1")
    assert all(np.array_equal(a, b) for a, b in zip(v1, explicit, strict=True))
    r = shapes.sample_params("mug", 7, family="rich")
    assert isinstance(r, shapes_rich.RichShapeParams) and shapes.family_of(r) == "rich"
    again = shapes.sample_params("mug", 7, family="rich")
    assert all(np.array_equal(a, b) for a, b in zip(r, again, strict=True))
    assert not np.array_equal(r.profile, shapes.sample_params("mug", 8, family="rich").profile)
    with pytest.raises(ValueError, match="family"):
        shapes.sample_params("mug", 7, family="v2")
    with pytest.raises(ValueError, match="category"):
        shapes.sample_params("teapot", 7, family="rich")
    structs = {
        str(jax.tree.map(lambda x: (np.shape(x), np.asarray(x).dtype),
                         shapes.sample_params(c, 0, family="rich")))
        for c in shapes.CATEGORIES
    }
    assert len(structs) == 1  # one structure: mixed batches stack and vmap


@pytest.mark.parametrize("category", shapes.CATEGORIES)
def test_sampled_params_lie_in_the_documented_ranges(category):
    """40 seeds: heights, widths and the task-relevant constraints of the module docstring."""
    for seed in range(_N_PARAM_SEEDS):
        p = shapes.sample_params(category, seed, family="rich")
        assert shapes.category_name(p) == category
        lo, hi = (np.asarray(b, np.float64) for b in shapes.bounding_box(p))
        height = float(np.max(p.profile[:, 1]))
        fr = shapes.semantic_frames(p)
        if category == "mug":
            assert 0.07 - 1e-6 <= height <= 0.14 + 1e-6
            r_top = p.profile[: int(p.n_vertices), 0].max()
            width = 2 * max((r_top + p.core_half[0, i]) * p.scale_xy[i] for i in (0, 1))
            assert 0.6 - 1e-6 <= width / height <= 1.5 + 1e-6
            assert fr["handle_hole_clearance"] >= shapes.PEG_RADIUS_M + shapes.HOLE_CLEARANCE_M
            assert p.has_handle == 1.0
        elif category == "bowl":
            diameter = max(hi[0] - lo[0], hi[1] - lo[1]) - 2e-3  # the box has a 1 mm margin
            assert 0.08 - 1e-6 <= diameter <= 0.22 + 1e-6
            assert fr["bottom_inner_z"] < fr["rim_height"]
        else:
            assert 0.10 - 1e-6 <= height <= 0.32 + 1e-6
            assert fr["neck_radius"] < fr["body_radius"] and fr["lip_radius"] < 0.025
            assert fr["shoulder_height"] < fr["neck_bottom_height"] < fr["neck_top_height"]


def test_jax_sdf_vmaps_mixed_batch_and_matches_host():
    plist = [shapes.sample_params(c, s, family="rich") for s in (0, 1) for c in shapes.CATEGORIES]
    batch = shapes.stack_params(plist)
    pts = np.random.default_rng(0).uniform([-0.12, -0.1, -0.01], [0.15, 0.1, 0.3], (6, 300, 3))
    pts[:, :2] = 0.0  # on the axis, where rho = 0 (the gradient's guards)
    pts[:, 1, 2] = 0.05

    @jax.jit
    def f(params, x):
        per_obj = jax.vmap(lambda p, xs: jax.vmap(
            lambda y: (shapes.sdf(p, y), shapes.occupancy(p, y), shapes.sdf_grad(p, y)))(xs))
        return per_obj(params, x)

    d, occ, g = f(batch, pts.astype(np.float32))
    for i, p in enumerate(plist):
        np.testing.assert_allclose(np.asarray(d[i]), shapes.sdf_np(p, pts[i]),
                                   atol=_JAX_VS_HOST_TOL_M)
    np.testing.assert_array_equal(np.asarray(occ), np.asarray(d) < 0)
    assert np.all(np.isfinite(np.asarray(g)))


def test_mesh_watertight_and_contains_agrees_with_sdf_sign(cases):
    """Uniform points in the box and points within 3 mm of the surface: trimesh containment
    equals sdf < 0 except within _SURFACE_TOL_M of the mesh surface."""
    rng = np.random.default_rng(4)
    for name, p, m in cases:
        assert m.is_watertight and m.volume > 0, name
        lo, hi = (np.asarray(b) for b in shapes.bounding_box(p))
        assert np.all(m.bounds[0] >= lo) and np.all(m.bounds[1] <= hi), name
        pts = np.concatenate([rng.uniform(lo, hi, (800, 3)),
                              m.sample(800, seed=1) + rng.normal(0, 0.0015, (800, 3))])
        bad = m.contains(pts) != (shapes.sdf_np(p, pts) < 0)
        if bad.any():
            _, dist, _ = trimesh.proximity.closest_point(m, pts[bad])
            assert dist.max() < _SURFACE_TOL_M, (name, dist.max())
        assert bad.mean() < 0.02, name


def test_sdf_is_a_conservative_bound_and_exact_for_solids_of_revolution(cases):
    rng = np.random.default_rng(5)
    for name, p, m in cases:
        pts = m.sample(300, seed=2) + rng.normal(0, 0.006, (300, 3))
        _, dist, _ = trimesh.proximity.closest_point(m, pts)
        d = np.abs(shapes.sdf_np(p, pts))
        assert np.all(d <= dist + _SURFACE_TOL_M), (name, (d - dist).max())
        assert np.median(d / np.maximum(dist, 1e-4)) > 0.6, name  # not uselessly loose
    # Without scaling and core, a bowl and a bottle are solids of revolution: exact distance.
    for cat in ("bowl", "bottle"):
        _, p = _first_seed(cat, lambda q: not _has_core(q))
        p = p._replace(scale_xy=np.ones(2, np.float32))
        m = shapes.mesh(p)
        pts = m.sample(300, seed=3) + rng.normal(0, 0.005, (300, 3))
        _, dist, _ = trimesh.proximity.closest_point(m, pts)
        np.testing.assert_allclose(np.abs(shapes.sdf_np(p, pts)), dist, atol=_SURFACE_TOL_M)


def test_collision_pieces_cover_the_mesh_and_keep_concavities(cases):
    """Mesh surface points lie within 1 mm of a piece (the wedges leave a strip next to the inner
    surface, rho (1 / cos(pi / 16) - 1) <= 2 mm wide, as in v1: those points are within 2 mm);
    deeper interior points are covered; points 3 mm outside are not (except under a foot);
    the cavity and a 1 cm peg through the handle hole stay free."""
    rng = np.random.default_rng(6)
    for name, p, m in cases:
        cat = shapes.category_name(p)
        pieces = shapes.collision_pieces(p)
        assert 1 <= len(pieces) <= 90, (name, len(pieces))
        surf = m.sample(2000, seed=4)
        near = shapes.points_in_pieces(pieces, surf, tol=1e-3)
        assert near.mean() > 0.97, (name, near.mean())
        assert shapes.points_in_pieces(pieces, surf, tol=2e-3).all(), name
        lo, hi = (np.asarray(b) for b in shapes.bounding_box(p))
        pts = rng.uniform(lo, hi, (6000, 3))
        d = shapes.sdf_np(p, pts)
        covered = shapes.points_in_pieces(pieces, pts)
        assert covered[d < -2e-3].all(), name
        foot = (pts[:, 2] < float(p.profile[0, 1]) + 1e-3)  # a foot ring's recess is filled
        assert not covered[(d > 3e-3) & ~foot].any(), name
        if cat in ("mug", "bowl"):
            cav = pts[(shapes_rich.cavity_sdf_np(p, pts) < -2e-3)
                      & (pts[:, 2] < float(np.max(p.profile[:, 1])) - 0.01)]
            assert len(cav) > 50 and not shapes.points_in_pieces(pieces, cav).any(), name
        if cat == "mug":
            T = shapes.semantic_frames(p)["T_obj_handle"]
            ang, rad = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, 0.01, 4))
            disk = (T[:3, 0] * (rad * np.cos(ang)).reshape(-1, 1)
                    + T[:3, 1] * (rad * np.sin(ang)).reshape(-1, 1))
            peg = (T[:3, 3] + disk[:, None] + np.linspace(-0.06, 0.06, 25)[None, :, None]
                   * T[:3, 2]).reshape(-1, 3)
            assert shapes.sdf_np(p, peg).min() > 0, name
            assert not shapes.points_in_pieces(pieces, peg).any(), name


def test_semantic_frames_have_v1_keys_and_make_sense(cases):
    for name, p, _ in cases:
        cat = shapes.category_name(p)
        fr = shapes.semantic_frames(p)
        ref = shapes.semantic_frames(shapes.sample_params(cat, 0))
        assert set(fr) == set(ref), name
        if cat == "mug":
            T = fr["T_obj_handle"]
            np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
            assert np.linalg.det(T[:3, :3]) > 0 and T[0, 0] > 0.7, name  # +x, out of the wall
            assert shapes.sdf_np(p, (fr["rim_grasp_point"] - [0, 0, 0.0015])[None])[0] < 0
            assert shapes.sdf_np(p, fr["handle_grasp_point"][None])[0] < 0
            assert fr["handle_hole_size"].min() >= 2 * shapes.PEG_RADIUS_M
        elif cat == "bowl":
            assert fr["rim_inner_radius"] < fr["rim_radius"]
            assert shapes.sdf_np(p, (fr["bottom_center"] + [0, 0, 1e-3])[None])[0] > 0
        else:
            for key in ("grasp_point_body", "grasp_point_neck"):
                assert shapes.sdf_np(p, fr[key][None])[0] < 0, (name, key)
            assert shapes.sdf_np(p, (fr["top_center"] + [0, 0, 1e-3])[None])[0] > 0


def test_builders_reject_degenerate_input():
    good = np.array([(0.0, 0.0), (0.03, 0.0), (0.03, 0.1), (0.0, 0.1)])
    shapes_rich.make_params("bottle", good)
    with pytest.raises(ValueError, match="axis"):
        shapes_rich.make_params("bottle", good[1:])
    with pytest.raises(ValueError, match="core"):
        shapes_rich.make_params("bottle", good, core_half=((0.01, 0.0), (0.01, 0.0)))
    with pytest.raises(ValueError, match="scale"):
        shapes_rich.make_params("bottle", good, scale_xy=(1.0, 0.0))
    with pytest.raises(ValueError, match="handle"):
        shapes_rich.make_params("mug", good, handle=dict(path=[(0.03, 0.02), (0.05, 0.02)]))


def test_rich_samples_feed_the_training_pipeline():
    """data.make_sample on rich params (jit, vmapped over a mixed batch): valid clouds on the
    surface and labels equal to shapes.occupancy."""
    from ndfjax import data, train

    cfg = train.TrainConfig.tiny(family="rich", train_instances_per_category=1)
    bank, _ = train.make_bank(cfg)
    assert isinstance(bank, shapes_rich.RichShapeParams)
    keys = jax.random.split(jax.random.key(0), 3)
    scfg = cfg.sample
    T = jnp.eye(4).at[:3, 3].set(jnp.array([0.02, -0.01, 0.0]))  # upright on the table
    # sample_at_pose (no pose retries) keeps the compile short; make_sample adds only the loop.
    batch = jax.jit(jax.vmap(lambda k, p: data.sample_at_pose(k, p, T, scfg)))(
        keys, jax.tree.map(jnp.asarray, bank))
    for i in range(3):
        p = jax.tree.map(lambda x, i=i: np.asarray(x)[i], bank)
        assert bool(batch.valid[i])
        T = np.asarray(batch.T_world_obj[i], np.float64)
        to_obj = lambda x, T=T: (np.asarray(x, np.float64) - T[:3, 3]) @ T[:3, :3]  # noqa: E731
        # Hits stop within hit_eps of the surface (1 mm), plus float32.
        assert np.abs(shapes.sdf_np(p, to_obj(batch.cloud[i]))).max() < 1.5e-3
        sdf_q = shapes.sdf_np(p, to_obj(batch.query[i]))
        agree = ((np.asarray(batch.occ[i]) > 0.5) == (sdf_q < 0)) | (
            np.abs(sdf_q) < _JAX_VS_HOST_TOL_M)  # float32 labels at points on the surface
        assert agree.all()
        assert 0.02 < float(np.mean(np.asarray(batch.occ[i]))) < 0.6  # both labels present
    with pytest.raises(ValueError, match="family"):
        train.TrainConfig.tiny(family="v3")
    old = train.TrainConfig().to_dict()
    del old["family"]  # a config saved before the field existed (the shipped weights')
    assert train.TrainConfig.from_dict(old).family == "v1"
