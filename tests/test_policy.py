"""The NDF policy: targets equal a direct computation, the place inversion recovers a known object
motion, the equivariance shortcut gives the same place target, the batched solve equals the
single-trial solve, selection rejects a hand in the table and an unreachable grasp, point clouds
load from .npy/.ply, and one tiny episode runs the whole pipeline to a well-formed record."""

import dataclasses
import pathlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import fields, occnet, policy
from ndfjax.fused_energy import EnergyConfig
from ndfjax.pose_opt import PoseOptConfig

_NET = occnet.OccNetConfig.tiny()
_PARAMS = occnet.init(jax.random.key(0), _NET)
_CFG = policy.PolicyConfig(grasp_opt=PoseOptConfig(n_starts=2, n_iters=3),
                           place_opt=PoseOptConfig(n_starts=2, n_iters=3), n_query_points=16,
                           n_cloud_points=64, solve_chunk=2)
# float32 descriptors through ~10 tiny layers; differences observed ~1e-6.
_TOL = 1e-5


def _rand_T(rng, trans_scale=0.2):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.uniform(-trans_scale, trans_scale, 3)
    return T


def _demo_arrays(rng, k=2, n=40):
    clouds = [rng.normal(size=(n + 3 * i, 3)) * 0.03 + [0.0, 0.0, 0.05] for i in range(k)]
    T_grasp = np.stack([_rand_T(rng) for _ in range(k)])
    T_rel = np.stack([_rand_T(rng) for _ in range(k)])
    T_fix = np.stack([_rand_T(rng) for _ in range(k)])
    q_g = rng.uniform(-0.05, 0.05, (16, 3))
    q_f = rng.uniform(-0.05, 0.05, (16, 3)) + [0.0, 0.0, 0.2]
    return clouds, T_grasp, T_rel, T_fix, q_g, q_f


_encode = jax.jit(lambda c: occnet.encode(_PARAMS, _NET, c))
_pose_desc = jax.jit(lambda lat, T, q: fields.pose_descriptor(_PARAMS, _NET, lat, T, q))


def test_targets_equal_direct_computation():
    rng = np.random.default_rng(0)
    clouds, T_grasp, T_rel, T_fix, q_g, q_f = _demo_arrays(rng)
    tg = policy.build_targets(_PARAMS, _NET, _CFG, clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    grasp, place = [], []
    for c, Tg, Tr, Tf in zip(clouds, T_grasp, T_rel, T_fix, strict=True):
        lat = _encode(jnp.asarray(c, jnp.float32))
        grasp.append(_pose_desc(lat, jnp.asarray(Tg, jnp.float32), jnp.asarray(q_g, jnp.float32)))
        T_q = np.linalg.inv(Tr) @ Tf  # fixture relative to the object at its start
        place.append(_pose_desc(lat, jnp.asarray(T_q, jnp.float32), jnp.asarray(q_f, jnp.float32)))
    np.testing.assert_allclose(tg.grasp_target, np.mean(grasp, 0), atol=_TOL)
    np.testing.assert_allclose(tg.place_target, np.mean(place, 0), atol=_TOL)
    # The place query frame is the fixture frame shifted to where the demo objects' cloud
    # centres were at placement (mean over demos, fixture frame); the points are the same.
    placed = [np.linalg.inv(Tf) @ Tr @ np.append(c.mean(0), 1)
              for c, Tr, Tf in zip(clouds, T_rel, T_fix, strict=True)]
    np.testing.assert_allclose(tg.T_fixture_p[:3, 3], np.mean(placed, 0)[:3], atol=1e-5)
    np.testing.assert_allclose(tg.place_query_pts + tg.T_fixture_p[:3, 3], q_f, atol=1e-5)
    # "query": the centroid of the query points; the targets do not depend on the frame.
    cfg_q = dataclasses.replace(_CFG, place_frame="query")
    tq = policy.build_targets(_PARAMS, _NET, cfg_q, clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    np.testing.assert_allclose(tq.T_fixture_p[:3, 3], q_f.mean(0), atol=1e-6)
    np.testing.assert_allclose(tq.place_target, tg.place_target, atol=_TOL)


def test_ablation_settings_query_scale_and_n_demos():
    """The paper's ablations as PolicyConfig fields: query_scale scales both point sets about
    their box centre (the box's extent scales exactly, its centre stays; float32 rounding:
    1e-6 m), n_demos=k equals building from the first k demos alone (same code path: exact),
    and asking for more demos than given is an error naming both numbers."""
    rng = np.random.default_rng(4)
    clouds, T_grasp, T_rel, T_fix, q_g, q_f = _demo_arrays(rng, k=3)
    base = policy.build_targets(_PARAMS, _NET, _CFG, clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    big = policy.build_targets(_PARAMS, _NET, dataclasses.replace(_CFG, query_scale=2.0),
                               clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    for a, b in ((base.grasp_query_pts, big.grasp_query_pts),
                 (base.place_query_pts + base.T_fixture_p[:3, 3],
                  big.place_query_pts + big.T_fixture_p[:3, 3])):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(np.ptp(b, axis=0), 2.0 * np.ptp(a, axis=0), atol=1e-6)
        np.testing.assert_allclose(b.min(0) + b.max(0), a.min(0) + a.max(0), atol=1e-6)
    assert not np.allclose(big.grasp_target, base.grasp_target)
    one = policy.build_targets(_PARAMS, _NET, dataclasses.replace(_CFG, n_demos=1),
                               clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    alone = policy.build_targets(_PARAMS, _NET, _CFG, clouds[:1], T_grasp[:1], q_g, T_rel[:1],
                                 T_fix[:1], q_f)
    for f in ("grasp_target", "place_target", "T_fixture_p", "place_query_pts"):
        np.testing.assert_array_equal(getattr(one, f), getattr(alone, f))
    with pytest.raises(ValueError, match="n_demos=5 but only 3"):
        policy.build_targets(_PARAMS, _NET, dataclasses.replace(_CFG, n_demos=5), clouds,
                             T_grasp, q_g, T_rel, T_fix, q_f)
    for bad in ({"query_scale": 0.0}, {"n_demos": -1}):
        with pytest.raises(ValueError, match="query_scale must be > 0"):
            dataclasses.replace(_CFG, **bad)


def test_equivariance_shortcut_gives_the_same_place_target():
    """Encoding the cloud moved by T_place_rel and describing the fixture where it is equals
    describing the fixture at inv(T_place_rel) @ T_world_fixture with the start cloud."""
    rng = np.random.default_rng(1)
    clouds, _, T_rel, T_fix, _, q_f = _demo_arrays(rng, k=1)
    c = clouds[0]
    lat_start = _encode(jnp.asarray(c, jnp.float32))
    a = _pose_desc(lat_start, jnp.asarray(np.linalg.inv(T_rel[0]) @ T_fix[0], jnp.float32),
                   jnp.asarray(q_f, jnp.float32))
    moved = c @ T_rel[0][:3, :3].T + T_rel[0][:3, 3]
    lat_moved = _encode(jnp.asarray(moved, jnp.float32))
    b = _pose_desc(lat_moved, jnp.asarray(T_fix[0], jnp.float32), jnp.asarray(q_f, jnp.float32))
    np.testing.assert_allclose(a, b, atol=1e-4)  # SE(3) equivariance in float32


def test_place_inversion_recovers_a_known_object_motion():
    rng = np.random.default_rng(2)
    T_world_obj_now, T_world_fixture = _rand_T(rng), _rand_T(rng)
    T_rel_true = _rand_T(rng)
    T_world_tcp_grasp = _rand_T(rng)
    # The fixture relative to the object as it stands, if the object were moved by T_rel_true.
    T_hat = np.linalg.inv(T_rel_true) @ T_world_fixture
    T_rel = np.asarray(policy.object_motion(jnp.asarray(T_world_fixture), jnp.asarray(T_hat)))
    np.testing.assert_allclose(T_rel, T_rel_true, atol=1e-5)
    T_obj_place, T_tcp_place = policy.place_poses(T_rel, T_world_obj_now, T_world_tcp_grasp)
    np.testing.assert_allclose(T_obj_place, T_rel_true @ T_world_obj_now, atol=1e-5)
    # The hand keeps its grasp on the object: the object in the TCP frame is unchanged.
    np.testing.assert_allclose(np.linalg.inv(T_tcp_place) @ T_obj_place,
                               np.linalg.inv(T_world_tcp_grasp) @ T_world_obj_now, atol=1e-5)


def test_batched_solve_equals_single_trial_and_shapes():
    rng = np.random.default_rng(3)
    clouds, T_grasp, T_rel, T_fix, q_g, q_f = _demo_arrays(rng)
    tg = policy.build_targets(_PARAMS, _NET, _CFG, clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    test_clouds = np.stack([clouds[0][:40], clouds[1][:40], clouds[0][:40] + 0.1])
    keys = policy.trial_keys(7, [0, 1, 2])
    sol = policy.solve_trials(_PARAMS, _NET, _CFG, tg, test_clouds, T_fix[0], keys)
    assert sol.T_world_tcp_grasp.shape == (3, 2, 4, 4)
    assert sol.T_rel.shape == (3, 2, 4, 4) and sol.place_energy.shape == (3, 2)
    # Chunk of 2 with the third trial padded: trial 2 must equal its own batch-of-one result.
    one = policy.solve_trials(_PARAMS, _NET, _CFG, tg, test_clouds[2:], T_fix[0], keys[2:])
    np.testing.assert_allclose(one.grasp_energy[0], sol.grasp_energy[2], rtol=1e-5)
    np.testing.assert_allclose(one.T_rel[0], sol.T_rel[2], atol=1e-5)
    # T_rel is the inversion of the returned fixture poses.
    np.testing.assert_allclose(sol.T_rel[1, 0], T_fix[0] @ np.linalg.inv(
        sol.T_world_fixture_hat[1, 0]), atol=1e-4)


def test_fused_energy_solve_follows_the_reference_solve():
    """PolicyConfig.energy selects the fused energy; 3 iterations give the same poses."""
    rng = np.random.default_rng(3)
    clouds, T_grasp, T_rel, T_fix, q_g, q_f = _demo_arrays(rng)
    tg = policy.build_targets(_PARAMS, _NET, _CFG, clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    cfg_fused = dataclasses.replace(_CFG, energy=EnergyConfig(impl="fused", point_chunk=5))
    keys = policy.trial_keys(7, [0])
    ref = policy.solve_trials(_PARAMS, _NET, _CFG, tg, clouds[0][None, :40], T_fix[0], keys)
    got = policy.solve_trials(_PARAMS, _NET, cfg_fused, tg, clouds[0][None, :40], T_fix[0], keys)
    np.testing.assert_allclose(got.grasp_energy, ref.grasp_energy, rtol=1e-4)
    np.testing.assert_allclose(got.place_energy, ref.place_energy, rtol=1e-4)
    np.testing.assert_allclose(got.T_rel, ref.T_rel, atol=1e-4)


def test_main_job_and_evaluation_return_the_same_poses():
    """The main job's solve (`solve_trial`, which `policy_env.run_episode` calls) and the
    evaluation's (`evaluation.solve_phase` -> `solve_trials`) give bitwise the same poses and
    energies for the same cloud, key and config: both run the same jitted chunk of
    cfg.solve_chunk trials, and a trial's lanes of the vmapped computation do not mix with the
    other trials of its chunk (here trial 1 shares a chunk with trial 0, alone it is padded with
    itself). Bitwise, not a tolerance: any rounding difference grows to centimetres over the
    optimisation (the issue saw 1.9 cm between solve_jit and solve_trials)."""
    from envs import evaluation

    rng = np.random.default_rng(4)
    clouds, T_grasp, T_rel, T_fix, q_g, q_f = _demo_arrays(rng)
    test_clouds = [clouds[0][:40], clouds[1][:40] @ _rand_T(rng)[:3, :3].T, clouds[0][:40] + 0.1]
    obs = [{"cloud": c, "index": i} for i, c in enumerate(test_clouds)]
    names = ("T_world_tcp_grasp", "grasp_energy", "T_world_fixture_hat", "T_rel", "place_energy")
    for chunk in (2, 1):  # vmapped chunks; one trial per call (the "cpu" preset's, unbatched)
        cfg = dataclasses.replace(_CFG, grasp_refine=True, solve_chunk=chunk)
        tg = policy.build_targets(_PARAMS, _NET, cfg, clouds, T_grasp, q_g, T_rel, T_fix, q_f)
        evaluated = evaluation.solve_phase(obs, _PARAMS, _NET, cfg, tg, T_fix[0], seed=5)
        for i in (1, 2):
            one = policy.solve_trial(_PARAMS, _NET, cfg, tg, test_clouds[i], T_fix[0],
                                     policy.trial_key(5, i))
            for name in names:
                np.testing.assert_array_equal(getattr(one, name), evaluated[i][name],
                                              err_msg=f"chunk {chunk} trial {i} {name}")
    # With one trial per call the program is the unbatched solve_jit's: bitwise equal too.
    ref = policy.solve_jit(_PARAMS, _NET, cfg, tg, test_clouds[2], T_fix[0], policy.trial_key(5, 2))
    for name in names:
        np.testing.assert_array_equal(np.asarray(getattr(ref, name)), evaluated[2][name])


def test_a_bad_cloud_fails_its_own_trial_not_the_batch():
    # Fewer distinct points than the encoder's k (a barely visible object): that trial becomes
    # no_cloud with the reason, the others are solved as if it were not there.
    from envs import evaluation

    rng = np.random.default_rng(5)
    clouds, T_grasp, T_rel, T_fix, q_g, q_f = _demo_arrays(rng)
    tg = policy.build_targets(_PARAMS, _NET, _CFG, clouds, T_grasp, q_g, T_rel, T_fix, q_f)
    few = clouds[0][: _NET.k - 1]
    obs = [{"cloud": clouds[0][:40], "index": 0, "reason": ""},
           {"cloud": few, "index": 1, "reason": ""}]
    out = evaluation.solve_phase(obs, _PARAMS, _NET, _CFG, tg, T_fix[0], seed=5)
    assert out[1] is None and obs[1]["cloud"] is None
    assert obs[1]["reason"].startswith("cloud rejected:") and "trial 1" in obs[1]["reason"]
    one = policy.solve_trial(_PARAMS, _NET, _CFG, tg, clouds[0][:40], T_fix[0],
                             policy.trial_key(5, 0))
    np.testing.assert_array_equal(one.grasp_energy, out[0]["grasp_energy"])


def test_build_targets_mean_is_the_float64_mean_of_the_demo_descriptors():
    # The demo mean is taken on the host in float64 (XLA's CPU mean depends on the thread count;
    # NumPy's does not), then rounded once to float32.
    d = [np.random.default_rng(i).normal(size=(7, 5)).astype(np.float32) for i in range(3)]
    got = np.asarray(policy._host_mean(d))
    want = np.mean(np.stack(d).astype(np.float64), axis=0).astype(np.float32)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, want)


def test_refine_grasp_centres_on_a_thin_wall():
    # A wall of points at y = 0.01 (TCP frame = world): the TCP moves along y onto it.
    pts = np.stack(np.meshgrid(np.linspace(-0.01, 0.01, 5), [0.01],
                               np.linspace(-0.01, 0.01, 5)), -1).reshape(-1, 3)
    T = np.asarray(policy.refine_grasp(jnp.eye(4), jnp.asarray(pts), 0.03, 5))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.01, 0.0], atol=1e-6)
    T_none = np.asarray(policy.refine_grasp(jnp.eye(4), jnp.asarray(pts) + 1.0, 0.03, 5))
    np.testing.assert_allclose(T_none, np.eye(4))


def test_load_point_cloud_npy_ply_and_errors(tmp_path):
    import trimesh

    pts = (np.random.default_rng(4).normal(size=(30, 3)) * 0.05).astype(np.float32)  # metres
    with_nan = np.concatenate([pts, np.full((2, 3), np.nan, np.float32)])
    np.save(tmp_path / "c.npy", np.concatenate([with_nan, np.ones((32, 3), np.float32)], 1))
    np.testing.assert_allclose(policy.load_point_cloud(tmp_path / "c.npy"), pts)
    trimesh.PointCloud(pts).export(tmp_path / "c.ply")
    np.testing.assert_allclose(policy.load_point_cloud(tmp_path / "c.ply"), pts, atol=1e-6)
    (tmp_path / "c.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="unsupported"):
        policy.load_point_cloud(tmp_path / "c.txt")
    np.save(tmp_path / "bad.npy", np.zeros((5, 2)))
    with pytest.raises(ValueError, match="shape"):
        policy.load_point_cloud(tmp_path / "bad.npy")


def test_preset_and_config_validation():
    ref, gpu, cpu = (policy.PolicyConfig.preset(n) for n in ("reference", "gpu", "cpu"))
    assert ref.grasp_opt.n_iters == 500 and ref.grasp_opt.n_starts == 10
    assert ref.n_cloud_points == 1500 and not ref.grasp_refine
    # The network was trained and the demos recorded on 1000-point clouds.
    assert gpu.n_cloud_points == cpu.n_cloud_points == 1000 and gpu.grasp_refine
    def work(c, o):  # start-iterations x query points of one stage (pruned starts stop early)
        its = (o.n_starts * o.prune_after + o.n_final * (o.n_iters - o.prune_after)
               if o.prune_to is not None else o.n_starts * o.n_iters)
        return its * c.n_query_points

    for stage in ("grasp_opt", "place_opt"):  # "cpu" is several times cheaper than the others
        assert 4 * work(cpu, getattr(cpu, stage)) < work(ref, getattr(ref, stage))
        assert 4 * work(cpu, getattr(cpu, stage)) < work(gpu, getattr(gpu, stage))
        assert getattr(gpu, stage).n_starts > getattr(cpu, stage).n_starts
    # "cpu-fast" is "cpu" with less work per stage (fewer query points and iterations; the
    # starts and pruning kept) on the fused energy, the same math as the reference's.
    fast = policy.PolicyConfig.preset("cpu-fast")
    assert fast.energy.impl == "fused" and cpu.energy.impl == "reference"
    for stage in ("grasp_opt", "place_opt"):
        f, c = getattr(fast, stage), getattr(cpu, stage)
        assert (f.n_starts, f.prune_to, f.prune_after) == (c.n_starts, c.prune_to, c.prune_after)
        assert 1.5 * work(fast, f) < work(cpu, c)
    # "cpu-bf16" is "cpu" with the same search and the fused energy in bf16 matmuls.
    bf16 = policy.PolicyConfig.preset("cpu-bf16")
    assert (bf16.energy.impl, bf16.energy.precision) == ("fused", "bf16")
    assert dataclasses.replace(bf16, energy=cpu.energy) == cpu
    assert set(policy.PRESETS) == {"gpu", "cpu-bf16", "cpu", "cpu-fast", "reference"}
    with pytest.raises(ValueError, match="preset"):
        policy.PolicyConfig.preset("tpu")
    with pytest.raises(ValueError, match="metric"):
        dataclasses.replace(gpu, metric="cosine")


def test_auto_preset_follows_the_backend_and_the_cpu_flags():
    """The rule, on given inputs (exact): an accelerator gets "gpu"; a CPU with either bf16 flag
    "cpu-bf16"; without, "cpu". `cpu_flags` reads this machine's flags line (checked against a
    direct read of /proc/cpuinfo where it exists); `resolve_preset` passes names through."""
    assert policy.auto_preset("gpu", frozenset())[0] == "gpu"
    assert policy.auto_preset("cpu", frozenset({"avx2", "amx_bf16"}))[0] == "cpu-bf16"
    assert policy.auto_preset("cpu", frozenset({"avx512_bf16"}))[0] == "cpu-bf16"
    name, why = policy.auto_preset("cpu", frozenset({"avx2", "fma", "avx512f"}))
    assert name == "cpu" and "no bf16" in why
    assert policy.resolve_preset("reference") == ("reference", "asked for")
    assert policy.resolve_preset(policy.AUTO) == policy.auto_preset()
    with pytest.raises(ValueError, match="auto"):
        policy.resolve_preset("tpu")
    cpuinfo = pathlib.Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        line = next((ln for ln in cpuinfo.read_text().splitlines() if ln.startswith("flags")), "")
        assert policy.cpu_flags() == frozenset(line.partition(":")[2].split())


def test_command_lines_take_auto(tmp_path):
    """The main job defaults to "auto" (resolved when it runs); evaluate resolves it before
    its configs are made, so result files name the preset that ran."""
    from experiments import evaluate, pick_place

    assert pick_place.parse_args([]).preset == policy.AUTO
    with pytest.raises(ValueError, match="unknown preset"):
        pick_place.PickPlaceConfig(preset="fast")
    cfgs = evaluate.parse_args(["--preset", "auto", "--trials", "1", "--seeds", "0",
                                "--out-dir", str(tmp_path)])
    assert [c.preset for c in cfgs] == [policy.auto_preset()[0]]


# ----------------------------------------------------------------------------------------------
# Host side (MuJoCo)


@pytest.fixture(scope="module")
def mug_scene():
    from envs import scene as scene_lib
    from ndfjax import shapes

    params = shapes.sample_params("mug", shapes.split_seeds("train", 1)[0])
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"),
                                  scene_lib.object_asset_from_shape(params))
    return scene, params


def _down_grasp(p):
    """TCP pointing straight down (z = -world z) at p."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = p
    return T


def test_selection_rejects_hand_in_table_and_unreachable(mug_scene):
    from envs import policy_env, robot

    scene, _ = mug_scene
    cloud = np.random.default_rng(5).normal(size=(50, 3)) * 0.01 + [0.0, 0.0, 0.05]
    T_bad_table = _down_grasp([0.0, -0.15, 0.01])  # fingers reach 9 mm below the TCP: in the table
    T_unreachable = _down_grasp([0.6, 0.0, 0.25])  # 1.15 m from the base: beyond the Panda's reach
    T_good = _down_grasp([0.0, -0.15, 0.15])
    T_all = np.stack([T_bad_table, T_unreachable, T_good])
    energy = np.array([0.1, 0.2, 0.3])  # the bad ones are preferred by energy
    T_rel = np.eye(4)[None]
    T_rel[0, 2, 3] = 0.02
    ik = robot.ik_config_for_scene(scene)
    sel = policy_env.select_candidates(scene, "mug", T_all, energy, T_rel, np.zeros(1), cloud,
                                       np.eye(4),
                                       policy_env.SelectConfig(max_ik_checks=8,
                                                               min_cloud_between_pads=0), ik)
    assert sel.grasp_index == 2 and not sel.fallback
    assert sel.rejected["hand_env"] == 1 and sel.rejected["ik_grasp"] == 1
    off = policy_env.select_candidates(scene, "mug", T_all, energy, T_rel, np.zeros(1), cloud,
                                       np.eye(4), policy_env.SelectConfig(enabled=False), ik)
    assert off.grasp_index == 0  # the reference's rule: lowest energy


def test_selection_plans_the_grasp_lift_and_place_motions(mug_scene, monkeypatch):
    """With the motion settings given, a grasp whose lift line fails is rejected (IK at the
    poses alone would accept it), and the place is planned from pre-place through the place to
    the retreat, starting where the lift ended."""
    from envs import policy_env, robot

    scene, _ = mug_scene
    motion = robot.MotionConfig(ik=robot.ik_config_for_scene(scene))
    calls = []
    q_end = np.full(7, 0.123)

    def fake_entry_plan(solver, T_start, goals, q_from, finger_m, n_cand):
        assert isinstance(solver, robot.IKSolver)  # the selection holds its solvers
        calls.append((np.array(T_start), [np.array(g) for g in goals], np.array(q_from)))
        first_grasp = len(calls) == 1
        path = robot.CartesianPath(np.stack([q_from, q_end]), True, "ok", 3)
        return np.zeros(7), [path, path], (1 if first_grasp else 2), 0

    monkeypatch.setattr(robot, "entry_plan", fake_entry_plan)
    cloud = np.random.default_rng(5).normal(size=(50, 3)) * 0.01 + [0.0, 0.0, 0.05]
    T_a, T_b = _down_grasp([0.0, -0.15, 0.15]), _down_grasp([0.02, -0.15, 0.15])
    T_rel = np.eye(4)[None]
    T_rel[0, 2, 3] = 0.02
    off = np.array([0.0, 0.05, 0.1])
    sel = policy_env.select_candidates(
        scene, "mug", np.stack([T_a, T_b]), np.array([0.1, 0.2]), T_rel, np.zeros(1), cloud,
        np.eye(4), policy_env.SelectConfig(max_ik_checks=8, min_cloud_between_pads=0), motion.ik,
        motion.pregrasp_offset_m, motion=motion, preplace_offset_world=off)
    assert sel.grasp_index == 1 and not sel.fallback and sel.rejected["ik_grasp"] == 1
    assert len(calls) == 3  # grasp a (lift fails), grasp b, place of b
    T_start, (T_goal, T_lift), _ = calls[1]
    np.testing.assert_allclose(T_goal, T_b, atol=1e-9)
    np.testing.assert_allclose(T_lift[:3, 3], T_b[:3, 3] + [0, 0, motion.lift_height_m],
                               atol=1e-9)
    np.testing.assert_allclose(T_start[:3, 3], T_b[:3, 3] - 0.10 * T_b[:3, 2], atol=1e-9)
    T_pre, (T_place, T_retreat), q_from = calls[2]
    np.testing.assert_allclose(T_place, T_rel[0] @ T_b, atol=1e-9)
    np.testing.assert_allclose(T_pre[:3, 3], T_place[:3, 3] + off, atol=1e-9)
    np.testing.assert_allclose(T_retreat[:3, 3],
                               T_place[:3, 3] - motion.retreat_offset_m * T_place[:3, 2],
                               atol=1e-9)
    np.testing.assert_allclose(q_from, q_end)  # the place is planned from the lift's end


def test_selection_rejects_hand_through_cloud_and_place_into_table(mug_scene):
    from envs import policy_env, robot

    scene, _ = mug_scene
    T = _down_grasp([0.0, 0.0, 0.2])
    boxes = policy_env.hand_boxes(scene.model)
    between = np.array([[0.0, 0.0, 0.2]])  # between the fingers: allowed
    in_finger = np.array([[0.0, -0.05, 0.2]])  # the TCP y is world -y here; finger at |y|~0.05
    assert policy_env.cloud_points_in_hand(T, between, boxes) == 0
    assert policy_env.cloud_points_in_hand(T, in_finger, boxes) == 1
    cloud = np.random.default_rng(6).normal(size=(50, 3)) * 0.01 + [0.0, -0.15, 0.05]
    T_rel = np.tile(np.eye(4), (2, 1, 1))
    T_rel[0, 2, 3] = -0.2  # moves the object 20 cm down: into the table
    sel = policy_env.select_candidates(
        scene, "mug", _down_grasp([0.0, -0.15, 0.2])[None], np.zeros(1), T_rel,
        np.array([0.0, 1.0]), cloud, np.eye(4),
        policy_env.SelectConfig(check_ik=False, min_cloud_between_pads=0),
        robot.ik_config_for_scene(scene))
    assert sel.place_index == 1 and sel.rejected["place_table"] == 1


def test_selection_rejects_grasps_that_close_on_air(mug_scene):
    from envs import policy_env, robot

    scene, _ = mug_scene
    boxes = policy_env.hand_boxes(scene.model)
    T_air, T_wall = _down_grasp([0.0, -0.15, 0.2]), _down_grasp([0.05, -0.15, 0.2])
    # A 4 mm thick wall across the closing axis (world y here) at the second grasp's TCP.
    g = np.random.default_rng(7).uniform(-1, 1, size=(200, 3)) * [0.03, 0.002, 0.03]
    cloud = g + [0.05, -0.15, 0.2]
    assert policy_env.cloud_points_between_pads(T_air, cloud, boxes) == 0
    assert policy_env.cloud_points_between_pads(T_wall, cloud, boxes) > 10
    # Points only at one open pad face (38 mm from the TCP) do not count.
    assert policy_env.cloud_points_between_pads(T_wall, cloud + [0, 0.038, 0], boxes) == 0
    sel = policy_env.select_candidates(
        scene, "mug", np.stack([T_air, T_wall]), np.array([0.0, 1.0]), np.eye(4)[None],
        np.zeros(1), cloud, np.eye(4), policy_env.SelectConfig(check_ik=False),
        robot.ik_config_for_scene(scene))
    assert sel.grasp_index == 1 and sel.rejected["hand_empty"] == 1


def test_grasp_variants_pinch_the_same_points():
    """A tilt about the closing line keeps the tcp, the closing line and so the pads' centres
    (tcp -+ w y: closed form, to float64 rounding); the approach turns by the tilt."""
    from envs import policy_env

    T = _down_grasp([0.1, -0.2, 0.05])
    cfg = policy_env.SelectConfig(approach_tilts_deg=(30.0, -60.0, 0.0))
    named = dict(policy_env.grasp_variants(T, cfg))
    assert set(named) == {"tilt+30", "tilt-60"}  # a zero tilt is the grasp itself: not listed
    assert policy_env.grasp_variants(T, policy_env.SelectConfig(approach_tilts_deg=())) == []
    assert [n for n, _ in policy_env.grasp_variants(T, policy_env.SelectConfig())] == [
        f"tilt{t:+.0f}" for t in policy_env.GRASP_TILTS_DEG]  # the default's
    for name, V in named.items():
        np.testing.assert_allclose(V[:3, :3] @ V[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(V[:3, 3], T[:3, 3], atol=1e-15)
        np.testing.assert_allclose(V[:3, 1], T[:3, 1], atol=1e-12)
        tilt = np.deg2rad(float(name[4:]))
        np.testing.assert_allclose(V[:3, 2] @ T[:3, 2], np.cos(tilt), atol=1e-12)
        # the sign: +tilt turns z towards +x of the grasp frame (right-handed about y)
        np.testing.assert_allclose(V[:3, 2] @ T[:3, 0], np.sin(tilt), atol=1e-12)


def test_selection_tilts_a_grasp_whose_hand_meets_the_table(mug_scene):
    """A side grasp low over the table: as solved its palm (behind the fingers) is in the
    table; tilted down about the closing line the palm rises and the grasp passes. The first
    pass is unchanged: without tilts (approach_tilts_deg=()) the same call falls back."""
    from envs import policy_env, robot

    scene, _ = mug_scene
    T = np.eye(4)  # approach along world +x, closing line world y, tcp x = world -z
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    T[:3, 3] = [0.0, -0.15, 0.025]
    cloud = np.random.default_rng(5).normal(size=(50, 3)) * 0.01 + [0.3, 0.3, 0.3]
    args = (scene, "mug", T[None], np.zeros(1), np.eye(4)[None], np.zeros(1), cloud, np.eye(4))
    ik = robot.ik_config_for_scene(scene)
    base = policy_env.SelectConfig(check_ik=False, min_cloud_between_pads=0,
                                   approach_tilts_deg=())
    plain = policy_env.select_candidates(*args, base, ik)
    assert plain.fallback and plain.rejected["hand_env"] == 1 and plain.grasp_variant == ""
    cfg = policy_env.SelectConfig(check_ik=False, min_cloud_between_pads=0,
                                  approach_tilts_deg=(-50.0, 50.0))
    tilted = policy_env.select_candidates(*args, cfg, ik)
    assert not tilted.fallback and tilted.grasp_variant in ("tilt-50", "tilt+50")
    variants = dict(policy_env.grasp_variants(T, cfg))
    np.testing.assert_allclose(tilted.T_world_tcp_grasp, variants[tilted.grasp_variant],
                               atol=1e-12)  # the returned grasp is the variant's pose
    assert tilted.T_world_tcp_grasp[2, 2] < 0  # it comes in from above: the palm rose


def _synthetic_demo(task, seed, render_cfg):
    """A demonstration without execution: the expert's first plan and the rendered cloud."""
    from envs import demonstrator, policy_env, tasks
    from envs import scene as scene_lib
    from ndfjax import shapes

    params = shapes.sample_params(task, seed)
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task=task),
                                  scene_lib.object_asset_from_shape(params))
    T0 = scene_lib.object_on_table_pose(0.3, (0.0, 0.0))
    scene_lib.reset_to_home(scene, T0)
    obs, why = policy_env.observe(scene, render_cfg, seed)
    assert obs is not None, why
    plan = demonstrator.candidate_plans(task, params, T0, scene.cfg)[0]
    return {"cloud_world": obs.points_world, "T_world_tcp_grasp": plan.T_world_tcp_grasp,
            "T_world_obj_start": T0, "T_world_obj_place": plan.T_world_obj_place,
            "T_world_fixture": tasks.T_world_fixture(scene, task)}, scene


def test_small_episode_runs_to_a_well_formed_record(tmp_path, monkeypatch):
    """The whole pipeline on the CPU with a tiny random network: it need not succeed. Its solve is
    the evaluation's: one `solve_trials` call, whose chosen energies equal those of
    `evaluation.solve_phase` on the logged cloud with the same key."""
    from envs import episode_log, evaluation, policy_env, render, tasks
    from envs import scene as scene_lib
    from ndfjax import shapes

    rcfg = render.RenderConfig(backend="raycast", downscale=8, n_points=_CFG.n_cloud_points)
    demo, _ = _synthetic_demo("mug", shapes.split_seeds("train", 2)[1], rcfg)
    demos = policy_env.demo_set_from_records([demo])
    params = shapes.sample_params("mug", shapes.split_seeds("test", 1)[0])
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"),
                                  scene_lib.object_asset_from_shape(params))
    T0 = scene_lib.object_on_table_pose(-0.4, (0.03, -0.02))
    scene_lib.reset_to_home(scene, T0)
    # The records carry no query points: the fallback is used, and said (not silent).
    with pytest.warns(policy_env.FallbackQueryPointsWarning) as got:
        targets = policy_env.targets_from_demos(_PARAMS, _NET, _CFG, demos, scene, "mug")
    assert [("gripper" in str(w.message), "functional" in str(w.message)) for w in got] == [
        (True, False), (False, True)]
    own = policy_env.demo_set_from_records([{
        **demo, "query_pts_gripper_tcp": np.asarray(targets.grasp_query_pts),
        "query_pts_fixture": policy_env.fixture_query_points(scene, "mug", _CFG.n_query_points)}])
    with warnings.catch_warnings():
        warnings.simplefilter("error", policy_env.FallbackQueryPointsWarning)
        again = policy_env.targets_from_demos(_PARAMS, _NET, _CFG, own, scene, "mug")
    np.testing.assert_array_equal(np.asarray(again.place_demo_pts),
                                  np.asarray(targets.place_demo_pts))  # the same points, given
    rec = policy_env.EpisodeRecord(trial=0, seed=0, task="mug", pose_mode="upright",
                                   object_name="test")
    path = tmp_path / "ep.mcap"
    ecfg = policy_env.EpisodeConfig(select=policy_env.SelectConfig(max_ik_checks=4))
    calls = []
    solve_trials = policy.solve_trials

    def spy(*args, **kwargs):
        calls.append(np.shape(args[4]))
        return solve_trials(*args, **kwargs)

    monkeypatch.setattr(policy, "solve_trials", spy)
    rec = policy_env.run_episode(scene, "mug", _PARAMS, _NET, _CFG, targets, T0,
                                 policy.trial_key(0, 0), record=rec, episode_cfg=ecfg,
                                 render_cfg=rcfg, mcap_path=path)
    assert calls == [(1, _CFG.n_cloud_points, 3)]
    d = rec.to_dict()
    print(d)
    assert d["failure_stage"] in ("",) + policy_env.FAILURE_STAGES
    assert d["success_physical"] == (d["grasp_success"] and bool(d["place_success_physical"]))
    assert (d["failure_stage"] == "") == d["success_physical"]
    assert d["place_success_teleport"] in (True, False)
    assert 0 <= d["grasp_index"] < 2 and 0 <= d["place_index"] < 2
    assert all(np.isfinite(v) for v in d["timings"].values())
    ep = episode_log.read_episode(path)
    assert ep.queries["grasp"].starts_final.shape == (2, 16, 3)
    assert ep.outcome["grasp_success"] == d["grasp_success"]
    assert "grasp" in ep.poses and ep.cloud.shape == (64, 3)
    # The logged cloud is the float32 cloud the solve saw; the evaluation's solve of it agrees.
    evaluated = evaluation.solve_phase([{"cloud": ep.cloud, "index": 0}], _PARAMS, _NET, _CFG,
                                       targets, tasks.T_world_fixture(scene, "mug"), seed=0)[0]
    assert rec.grasp_energy == float(evaluated["grasp_energy"][rec.grasp_index])
    assert rec.place_energy == float(evaluated["place_energy"][rec.place_index])
    # The record's digests name that cloud and that solve (the solve bitwise the evaluation's,
    # test_main_job_and_evaluation_return_the_same_poses).
    assert d["digests"]["cloud"] == policy_env.array_digest(ep.cloud)
    assert d["digests"]["solve"] == policy_env.array_digest(
        evaluated["T_world_tcp_grasp"], evaluated["grasp_energy"], evaluated["T_rel"],
        evaluated["place_energy"])


def test_bench_solve_times_the_main_jobs_solve(tmp_path):
    """experiments.bench_solve (issue 19): one task, two calls of the main job's solve with
    --policy-set overrides (tiny budgets, so the test is fast); the JSON records the settings
    and positive, finite times, the first call including compilation, and each call's best grasp
    and place energies (finite)."""
    import json

    from experiments import bench_solve

    out = tmp_path / "b.json"
    assert bench_solve.main(["--tasks", "bottle", "--repeats", "2", "--json", str(out),
                             "--policy-set", "grasp_opt.n_starts=4", "grasp_opt.prune_to=2",
                             "place_opt.n_starts=4", "place_opt.prune_to=2",
                             "grasp_opt.n_iters=30", "place_opt.n_iters=30"]) == 0
    rec = json.loads(out.read_text())
    # the default "auto" is recorded as what it resolved to on this machine
    assert rec["preset"] == policy.auto_preset()[0] and "grasp_opt.n_starts=4" in rec["policy_set"]
    (row,) = rec["rows"]
    assert row["task"] == "bottle" and len(row["times_s"]) == 2
    assert all(t > 0 for t in row["times_s"])
    for key in ("best_grasp_energy", "best_place_energy"):  # one per call (per key)
        assert len(row[key]) == 2 and np.all(np.isfinite(row[key])), key
