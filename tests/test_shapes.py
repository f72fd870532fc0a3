"""Tests of ndfjax.shapes: parameter distributions, the JAX SDF against an independent mesh, and
the concavity-preserving collision pieces."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from ndfjax import shapes

_AGREE_TOL_M = 1e-3  # occupancy/mesh disagreements must lie this close to the surface (brief)
_FD_TOL = 2e-3  # float32 finite differences (step 1e-4 m) of an SDF with |grad| <= 1
_N_PARAM_SEEDS = 200
_MESH_SEEDS = {"mug": [0, 1_000_001], "bowl": [3, 1_000_004], "bottle": [5]}


@pytest.fixture(scope="module")
def meshes():
    out = {}
    for cat, seeds in _MESH_SEEDS.items():
        for s in seeds:
            p = shapes.sample_params(cat, s)
            out[(cat, s)] = (p, shapes.mesh(p))
    return out


def test_splits_are_disjoint_and_named():
    train, test = shapes.split_seeds("train", 100), shapes.split_seeds("test", 100, start=5)
    assert not set(train) & set(test)
    assert all(shapes.split_of(s) == "train" for s in train)
    assert all(shapes.split_of(s) == "test" for s in test)
    with pytest.raises(ValueError):
        shapes.split_seeds("val", 3)
    with pytest.raises(ValueError):
        shapes.split_of(-1)


def test_sample_params_deterministic_and_same_structure():
    a, b = shapes.sample_params("mug", 7), shapes.sample_params("mug", 7)
    c = shapes.sample_params("mug", 8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a.profile, c.profile)
    structs = [
        jax.tree.map(lambda x: (np.shape(x), np.asarray(x).dtype), shapes.sample_params(cat, 0))
        for cat in shapes.CATEGORIES
    ]
    assert structs[0] == structs[1] == structs[2]
    with pytest.raises(ValueError):
        shapes.sample_params("teapot", 0)


@pytest.mark.parametrize("category", shapes.CATEGORIES)
def test_sampled_params_satisfy_constraints(category):
    """200 seeds per category: documented size ranges and the task-relevant clearances hold."""
    for seed in range(_N_PARAM_SEEDS):
        p = shapes.sample_params(category, seed)
        assert shapes.category_name(p) == category
        prof = p.profile[: int(p.n_vertices)]
        height, r_max = prof[:, 1].max(), prof[:, 0].max()
        assert prof[:, 1].min() == 0.0 and np.all(prof[:, 0] >= 0)
        if category == "mug":
            assert 0.07 - 1e-6 <= height <= 0.13 + 1e-6
            assert 0.03 <= r_max <= 0.06
            outer, inner = shapes._outer_wall(p), shapes._inner_wall(p)
            assert np.all(outer[:, 0] - inner[:, 0] >= 0.003 - 1e-6)  # horizontal >= normal
            assert p.has_handle == 1.0
            hole = shapes._handle_hole(p)
            assert hole["clearance"] >= shapes.PEG_RADIUS_M + shapes.HOLE_CLEARANCE_M
            assert hole["depth"] >= 0.025 and hole["height"] >= 0.03
        elif category == "bowl":
            assert 0.10 - 1e-6 <= 2 * r_max <= 0.20 + 1e-6
            assert p.has_handle == 0.0
        else:
            assert 0.15 - 1e-6 <= height <= 0.30 + 1e-6
            assert 0.03 - 1e-6 <= r_max <= 0.05
            assert shapes.semantic_frames(p)["neck_radius"] < 0.04  # an 8 cm gripper fits


def test_degenerate_parameters_raise():
    good = dict(
        height=0.1,
        radius_bottom=0.04,
        radius_top=0.045,
        bulge=0.0,
        wall=0.004,
        bottom=0.006,
        chamfer=0.002,
        handle_chord=0.06,
        handle_center_z=0.05,
        handle_protrusion=0.04,
        handle_half_angle_deg=95,
        handle_thickness=0.0045,
        handle_width=0.006,
    )
    shapes.mug_params(**good)
    for change in (
        dict(wall=-0.001),
        dict(handle_protrusion=0.02),
        dict(handle_chord=0.12),
        dict(wall=0.04),
        dict(handle_thickness=0.012),
    ):
        with pytest.raises(ValueError):
            shapes.mug_params(**{**good, **change})
    with pytest.raises(ValueError):
        shapes.bowl_params(
            radius=0.06, height=0.04, bottom_radius=0.07, rim_angle_deg=80, wall=0.004
        )
    with pytest.raises(ValueError):
        shapes.bottle_params(
            height=0.2,
            body_radius=0.03,
            bottom_radius=0.03,
            body_height=0.1,
            neck_radius=0.04,
            neck_height=0.05,
            lip_radius=0.042,
            lip_height=0.005,
            shoulder_exponent=2,
            chamfer=0.003,
        )


def test_jax_sdf_matches_host_and_vmaps_mixed_batch():
    plist = [shapes.sample_params(c, s) for s in (0, 1) for c in shapes.CATEGORIES]
    batch = shapes.stack_params(plist)
    pts = np.random.default_rng(0).uniform([-0.1, -0.1, -0.01], [0.12, 0.1, 0.3], (6, 257, 3))
    d = jax.jit(jax.vmap(jax.vmap(shapes.sdf, (None, 0)), (0, 0)))(batch, pts.astype(np.float32))
    for i, p in enumerate(plist):
        np.testing.assert_allclose(np.asarray(d[i]), shapes.sdf_np(p, pts[i]), atol=2e-6)
    occ = jax.vmap(jax.vmap(shapes.occupancy, (None, 0)), (0, 0))(batch, pts.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(occ), np.asarray(d) < 0)


def test_sdf_grad_finite_everywhere_and_matches_finite_differences():
    p = shapes.sample_params("mug", 0)
    grad = jax.jit(shapes.sdf_grad)
    origin = np.array([p.handle_origin[0], 0.0, p.handle_origin[1]])
    special = np.array(
        [
            [0, 0, 0],
            [0, 0, 0.05],
            [0, 0, -0.02],
            origin,
            origin - [p.handle_major_radius * np.cos(p.handle_half_angle), 0, 0],
        ],
        np.float32,
    )
    for x in special:
        assert np.all(np.isfinite(np.asarray(grad(p, jnp.asarray(x)))))
    rng = np.random.default_rng(1)
    f = jax.jit(shapes.sdf)
    checked = 0
    for x in rng.uniform([-0.08, -0.08, 0.0], [0.1, 0.08, 0.14], (40, 3)).astype(np.float32):
        g = np.asarray(grad(p, x))
        h = 1e-4
        fd = np.array([(f(p, x + h * e) - f(p, x - h * e)) / (2 * h) for e in np.eye(3)])
        if np.linalg.norm(fd - g) < _FD_TOL:
            checked += 1
    assert checked >= 36  # a few points may straddle a kink of the distance field (medial axis)


@pytest.mark.parametrize("category", ["bowl", "bottle"])
def test_sdf_is_exact_against_mesh_distance(meshes, category):
    """Bowl and bottle: |sdf| equals the distance to the (independent) mesh within tessellation."""
    key = next(k for k in meshes if k[0] == category)
    p, m = meshes[key]
    rng = np.random.default_rng(2)
    pts = np.concatenate(
        [
            m.sample(150, seed=0) + rng.normal(0, 0.005, (150, 3)),
            rng.uniform(*[np.asarray(b) for b in shapes.bounding_box(p)], (150, 3)),
        ]
    )
    _, dist, _ = trimesh.proximity.closest_point(m, pts)
    np.testing.assert_allclose(np.abs(shapes.sdf_np(p, pts)), dist, atol=3e-4)


def test_mug_sdf_is_conservative(meshes):
    p, m = meshes[("mug", 0)]
    rng = np.random.default_rng(3)
    pts = m.sample(200, seed=1) + rng.normal(0, 0.006, (200, 3))
    _, dist, _ = trimesh.proximity.closest_point(m, pts)
    assert np.all(np.abs(shapes.sdf_np(p, pts)) <= dist + 3e-4)  # 0.3 mm: tessellation


def test_occupancy_agrees_with_mesh_contains(meshes):
    """Uniform and near-surface points: every disagreement lies within 1 mm of the surface."""
    rng = np.random.default_rng(4)
    for (cat, seed), (p, m) in meshes.items():
        assert m.is_watertight and m.volume > 0
        lo, hi = [np.asarray(b) for b in shapes.bounding_box(p)]
        assert np.all(m.bounds[0] >= lo) and np.all(m.bounds[1] <= hi)
        pts = np.concatenate(
            [
                rng.uniform(lo, hi, (500, 3)),
                m.sample(500, seed=seed) + rng.normal(0, 0.002, (500, 3)),
            ]
        )
        occ = np.asarray(jax.vmap(shapes.occupancy, (None, 0))(p, pts.astype(np.float32)))
        bad = m.contains(pts) != occ
        if bad.any():
            _, dist, _ = trimesh.proximity.closest_point(m, pts[bad])
            assert dist.max() < _AGREE_TOL_M, (cat, seed, dist.max())
        assert abs(shapes.volume(p) - m.volume) < 1e-12


def test_mug_is_one_body_and_handle_keeps_out_of_cavity(meshes):
    """The handle ends sink into the wall (one connected body); no handle point is in the cavity."""
    for (cat, _), (p, m) in meshes.items():
        if cat != "mug":
            continue
        assert len(m.split(only_watertight=False)) == 1
        surf, caps = shapes._handle_surface_points(p)
        cav = shapes._cavity_polygon(p)
        q = np.concatenate([surf, caps])
        rz = np.stack([np.hypot(q[:, 0], q[:, 1]), q[:, 2]], -1)
        assert shapes._polygon_sdf(np, cav, rz, skip_axis=False).min() > 0


def test_point_in_piece_primitives():
    I = np.array([1.0, 0, 0, 0])
    box = shapes.CollisionPiece("box", np.array([1.0, 0, 0]), I, np.array([0.1, 0.2, 0.3]))
    assert shapes.point_in_piece(box, [[1.05, 0.15, -0.25], [1.2, 0, 0]]).tolist() == [True, False]
    # Capsule along world x (rotated 90 degrees about y).
    q = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    cap = shapes.CollisionPiece("capsule", np.zeros(3), q, np.array([0.1, 0.5, 0]))
    assert shapes.point_in_piece(cap, [[0.55, 0, 0.05], [0, 0, 0.15], [0.65, 0, 0]]).tolist() == [
        True,
        False,
        False,
    ]
    sph = shapes.CollisionPiece("sphere", np.zeros(3), I, np.array([0.1, 0, 0]))
    assert shapes.point_in_piece(sph, [[0.0, 0.09, 0], [0.0, 0.11, 0]]).tolist() == [True, False]
    cube = shapes.CollisionPiece(
        "mesh",
        np.zeros(3),
        I,
        np.zeros(3),
        np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T,
    )
    assert shapes.point_in_piece(cube, [[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]]).tolist() == [True, False]


def _in_foot_recess(p, pts):
    """Points under a footed bowl, which the bottom piece fills on purpose."""
    pre = p.profile[: int(p.wall_start)]
    if len(pre) < 2:
        return np.zeros(len(pts), bool)
    return (np.hypot(pts[:, 0], pts[:, 1]) < pre[1, 0]) & (pts[:, 2] < pre[0, 1])


@pytest.mark.parametrize("category", shapes.CATEGORIES)
def test_collision_pieces_cover_object_and_keep_concavities(category):
    """Coverage: every interior point deeper than `deep` (1.5 mm; bowls 2 mm, whose 16 wedges
    leave up to 2 mm uncovered next to the inner surface of a 20 cm bowl) lies in a piece and
    >= 90% of all interior points do; no point more than 3 mm outside the object is in a piece
    (except a foot recess); a 1 cm peg through the handle hole, cavity points and bowl-inside
    points (at least the ring tolerance + 0.5 mm from the wall) are outside every piece."""
    for seed in (0, 1_000_002):
        p = shapes.sample_params(category, seed)
        pieces = shapes.collision_pieces(p)
        assert 1 <= len(pieces) < 80
        assert {pc.kind for pc in pieces} <= {"box", "capsule", "sphere", "mesh"}
        lo, hi = [np.asarray(b, np.float64) for b in shapes.bounding_box(p)]
        pts = np.random.default_rng(seed).uniform(lo, hi, (8000, 3))
        d = shapes.sdf_np(p, pts)
        covered = shapes.points_in_pieces(pieces, pts)
        deep = 2e-3 if category == "bowl" else 1.5e-3
        assert covered[d < -deep].all()
        assert covered[d < 0].mean() >= 0.90
        far_out = (d > 3e-3) & ~_in_foot_recess(p, pts)
        assert not covered[far_out].any()
        fr = shapes.semantic_frames(p)
        if category == "mug":
            T = fr["T_obj_handle"]
            ang, rad = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, 0.01, 4))
            y = np.linspace(-0.06, 0.06, 25)
            disk = T[:3, 0] * (rad * np.cos(ang)).reshape(-1, 1) + T[:3, 1] * (
                rad * np.sin(ang)
            ).reshape(-1, 1)
            peg = T[:3, 3] + disk[:, None, :] + y[None, :, None] * T[:3, 2]
            peg = peg.reshape(-1, 3)
            assert shapes.sdf_np(p, peg).min() > 0
            assert not shapes.points_in_pieces(pieces, peg).any()
        if category in ("mug", "bowl"):
            margin = shapes.RING_TOL_M[category] + 5e-4
            cav = pts[(d > margin) & _in_cavity(p, pts, margin=margin)]
            assert len(cav) > 100
            assert not shapes.points_in_pieces(pieces, cav).any()


def _in_cavity(p, pts, margin):
    cav = shapes._cavity_polygon(p)
    rz = np.stack([np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]], -1)
    inside = shapes._polygon_sdf(np, cav, rz, skip_axis=False) < -margin
    return inside & (pts[:, 2] < cav[-2, 1] - 0.05)  # below the rim


def test_semantic_frames_are_consistent():
    p = shapes.sample_params("mug", 3)
    fr = shapes.semantic_frames(p)
    T = fr["T_obj_handle"]
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    assert np.linalg.det(T[:3, :3]) > 0 and T[0, 0] > 0.9  # x points away from the mug (+x)
    assert fr["handle_hole_clearance"] >= 0.0115
    below_rim = fr["rim_grasp_point"] - [0, 0, 0.002]
    assert shapes.sdf_np(p, below_rim[None])[0] < 0  # the grasp point is on the wall
    assert shapes.sdf_np(p, fr["handle_grasp_point"][None])[0] < 0
    b = shapes.semantic_frames(shapes.sample_params("bowl", 3))
    assert b["rim_inner_radius"] < b["rim_radius"] and b["bottom_inner_z"] < b["rim_height"]
    bt = shapes.semantic_frames(shapes.sample_params("bottle", 3))
    assert bt["neck_radius"] < bt["lip_radius"] < bt["body_radius"]
    assert bt["shoulder_height"] < bt["neck_bottom_height"] < bt["neck_top_height"]
    assert bt["neck_top_height"] < bt["top_height"]


@pytest.mark.slow
def test_benchmark_sdf_throughput():
    """Timing only (run on the GPU with -m slow -s): a 16-object batch x 1500 points, and 4096
    rays x 64 sphere-tracing steps, as data.py uses them."""
    import time

    plist = [shapes.sample_params(shapes.CATEGORIES[i % 3], i) for i in range(16)]
    batch = jax.tree.map(jnp.asarray, shapes.stack_params(plist))
    pts = jax.random.uniform(jax.random.key(0), (16, 1500, 3), minval=-0.1, maxval=0.2)
    f = jax.jit(jax.vmap(jax.vmap(shapes.sdf, (None, 0)), (0, 0)))
    f(batch, pts).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(20):
        f(batch, pts).block_until_ready()
    t_query = (time.perf_counter() - t0) / 20

    def trace(params, origin, direction):
        def step(t, _):
            return t + jnp.maximum(shapes.sdf(params, origin + t * direction), 1e-4), None

        t, _ = jax.lax.scan(step, 0.0, None, length=64)
        return t

    dirs = jax.random.normal(jax.random.key(1), (4096, 3))
    dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    origins = jnp.array([0.0, 0.0, 0.06]) - 0.5 * dirs
    g = jax.jit(jax.vmap(trace, (None, 0, 0)))
    p0 = jax.tree.map(lambda x: x[0], batch)
    g(p0, origins, dirs).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(5):
        g(p0, origins, dirs).block_until_ready()
    t_trace = (time.perf_counter() - t0) / 5
    print(
        f"\n{jax.devices()[0]}: 16 x 1500 sdf queries {t_query * 1e3:.3f} ms; "
        f"4096 rays x 64 steps {t_trace * 1e3:.3f} ms"
    )
    assert np.isfinite(t_query) and np.isfinite(t_trace)
