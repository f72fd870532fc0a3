"""Training on a user's mesh folder (ndfjax/mesh_dataset.py) on meshes generated here: a box (OBJ in
a ShapeNet-style folder), a cylinder (STL), a mug-like cup with a handle (boolean union, OBJ in
millimetres), an open box and a junk file (both must be skipped with their reasons)."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from ndfjax import checkpoint, data, mesh_dataset, mesh_io, pretrained, train, train_eval, train_log

# A category that is none of mug / bowl / bottle, with its own size range.
_CFG = mesh_dataset.MeshPrepConfig(category="widget", size_range_m=(0.05, 0.20),
                                   n_uniform=2048, n_near=2048)
_BOX = (0.08, 0.06, 0.10)  # metres: native size (largest dimension in the range)
# Points nearer the surface than this may get either label (float64 ray tests of a surface
# point); farther ones must agree exactly with the reference.
_SURFACE_TOL_M = 1e-6


def _mug() -> trimesh.Trimesh:
    body = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=48)
    cavity = trimesh.creation.cylinder(radius=0.035, height=0.1, sections=48)
    cavity.apply_translation([0.0, 0.0, 0.01])
    handle = trimesh.creation.torus(0.025, 0.006, major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.045, 0.0, 0.0])
    cup = trimesh.boolean.difference([body, cavity], engine="manifold")
    return trimesh.boolean.union([cup, handle], engine="manifold")


@pytest.fixture(scope="module")
def mesh_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("meshes")
    (root / "box1" / "models").mkdir(parents=True)
    trimesh.creation.box(_BOX).export(root / "box1" / "models" / "model_normalized.obj")
    trimesh.creation.cylinder(radius=0.04, height=0.12, sections=48).export(root / "cyl.stl")
    mug = _mug()
    mug.apply_scale(1000.0)  # written in millimetres: native size must be detected
    mug.export(root / "mug_mm.obj")
    open_box = trimesh.creation.box((0.08, 0.08, 0.08))
    open_box.update_faces(np.arange(len(open_box.faces))[2:])  # one side missing
    open_box.export(root / "open.obj")
    (root / "junk.obj").write_bytes(b"this is not a mesh\n\x00\x01")
    return root


def _copy(mesh_root, tmp_path):
    dst = tmp_path / "meshes"
    shutil.copytree(mesh_root, dst, ignore=shutil.ignore_patterns(".ndfjax_cache"))
    return dst


def test_cache_reused_and_bad_meshes_skipped_with_reasons(mesh_root, tmp_path, monkeypatch):
    root = _copy(mesh_root, tmp_path)
    first = mesh_dataset.prepare(root, _CFG, progress=False)
    assert first.n_new == 3 and first.n_cached == 0
    assert [r for r, _ in first.ok] == ["box1/models/model_normalized.obj", "cyl.stl",
                                        "mug_mm.obj"]
    reasons = dict(first.skipped)
    assert set(reasons) == {"junk.obj", "open.obj"}
    assert "could not read" in reasons["junk.obj"] and "is open" in reasons["open.obj"]
    summary = first.summary()
    assert "2 skipped" in summary and "open.obj" in summary and "junk.obj" in summary
    manifest = json.loads((first.cache_dir / mesh_dataset.MANIFEST).read_text())
    assert manifest["meshes"]["open.obj"]["status"] == "skipped"
    assert "is open" in manifest["meshes"]["open.obj"]["reason"]
    assert "native size, file in mm" in manifest["meshes"]["mug_mm.obj"]["sizing"]
    for _, sha in first.ok:
        assert (first.cache_dir / f"{sha}.npz").is_file()

    calls = []
    real = mesh_dataset.preprocess_mesh
    monkeypatch.setattr(mesh_dataset, "preprocess_mesh",
                        lambda *a: calls.append(a[0]) or real(*a))
    again = mesh_dataset.prepare(root, _CFG, progress=False)
    assert calls == [] and again.n_cached == 3 and again.n_new == 0
    assert again.ok == first.ok and again.skipped == first.skipped

    # Changed content -> new SHA-256 -> preprocessed again; the others stay cached.
    trimesh.creation.cylinder(radius=0.03, height=0.12, sections=40).export(root / "cyl.stl")
    third = mesh_dataset.prepare(root, _CFG, progress=False)
    assert [p.name for p in calls] == ["cyl.stl"] and third.n_cached == 2


def test_interrupted_preprocessing_resumes(mesh_root, tmp_path, monkeypatch):
    root = _copy(mesh_root, tmp_path)
    real = mesh_dataset.preprocess_mesh
    calls = []

    def interrupted(path, *a):
        calls.append(path.name)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C during the second mesh
        return real(path, *a)

    monkeypatch.setattr(mesh_dataset, "preprocess_mesh", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mesh_dataset.prepare(root, _CFG, progress=False)
    folder = next((root / ".ndfjax_cache").iterdir())
    manifest = json.loads((folder / mesh_dataset.MANIFEST).read_text())
    assert list(manifest["meshes"]) == ["box1/models/model_normalized.obj"]
    assert not list(folder.glob("*.tmp-*")) and len(list(folder.glob("*.npz"))) == 1

    calls.clear()
    monkeypatch.setattr(mesh_dataset, "preprocess_mesh", lambda p, *a: calls.append(p.name)
                        or real(p, *a))
    resumed = mesh_dataset.prepare(root, _CFG, progress=False)
    assert calls == ["cyl.stl", "junk.obj", "mug_mm.obj", "open.obj"]
    assert resumed.n_cached == 1 and resumed.n_new == 2 and len(resumed.skipped) == 2


def test_labels_exact_against_analytic_box_and_trimesh(mesh_root, tmp_path):
    prepared = mesh_dataset.prepare(_copy(mesh_root, tmp_path), _CFG, progress=False)
    sha = dict(prepared.ok)
    bank = mesh_dataset.load_bank(prepared.cache_dir, prepared.ok)
    # The box: object frame = bottom centre, so the analytic box is known exactly.
    half = np.array(_BOX[:2]) / 2
    for name in ("query_uniform", "query_near"):
        q = getattr(bank, name)[0].astype(np.float64)
        occ = getattr(bank, name.replace("query", "occ"))[0]
        inside = np.all(np.abs(q[:, :2]) < half, 1) & (q[:, 2] > 0) & (q[:, 2] < _BOX[2])
        dist = np.min(np.abs(np.concatenate([np.abs(q[:, :2]) - half, q[:, 2:] - [0, _BOX[2]]],
                                            1)), 1)
        far = dist > _SURFACE_TOL_M + 1e-6  # float32 storage of the points: ~1e-8 m
        assert 0.05 < occ.mean() < 0.95
        np.testing.assert_array_equal(occ[far], inside[far])
    # The mug (boolean union, handle and cavity): against trimesh's own containment test.
    m = mesh_io.repair_mesh(mesh_io.read_mesh(prepared.root / "mug_mm.obj"))
    mug, _ = mesh_dataset._object_frame_mesh(m, _CFG, sha["mug_mm.obj"])
    i = [r for r, _ in prepared.ok].index("mug_mm.obj")
    q = np.concatenate([bank.query_uniform[i], bank.query_near[i]]).astype(np.float64)
    occ = np.concatenate([bank.occ_uniform[i], bank.occ_near[i]])
    ref = mug.contains(q)
    differ = np.nonzero(occ != ref)[0]
    if len(differ):
        _, d, _ = trimesh.proximity.closest_point(mug, q[differ])
        assert np.all(d < 1e-5), d  # float32-rounded points right at the surface only
    assert 0.02 < occ.mean() < 0.5


def test_clouds_lie_on_the_mesh(mesh_root, tmp_path):
    prepared = mesh_dataset.prepare(_copy(mesh_root, tmp_path), _CFG, progress=False)
    bank = mesh_dataset.load_bank(prepared.cache_dir, prepared.ok)
    i = [r for r, _ in prepared.ok].index("mug_mm.obj")
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a[i]), bank)
    cfg = train.TrainConfig.tiny().sample

    @jax.jit
    def posed_cloud(key, params):
        key_pose, key_cloud = jax.random.split(key)
        T = data.sample_pose(key_pose, params, "arbitrary", cfg, mesh_dataset.SHAPE_FNS)
        return T, *data.partial_cloud(key_cloud, params, T, cfg.cloud,
                                      shape_fns=mesh_dataset.SHAPE_FNS)

    T, cloud, n_valid = posed_cloud(jax.random.key(3), params)
    assert int(n_valid) >= cfg.cloud.min_valid_points
    cloud_obj = (np.asarray(cloud) - np.asarray(T[:3, 3])) @ np.asarray(T[:3, :3])
    m = mesh_io.repair_mesh(mesh_io.read_mesh(prepared.root / "mug_mm.obj"))
    mug, _ = mesh_dataset._object_frame_mesh(m, _CFG, dict(prepared.ok)["mug_mm.obj"])
    _, d, _ = trimesh.proximity.closest_point(mug, cloud_obj)
    # The grid's zero set lies within about one pitch of the mesh (module docstring).
    assert np.max(d) < _CFG.grid_pitch_m, np.max(d)


def _tiny_mesh_cfg(**kw):
    tiny = train.TrainConfig.tiny()
    # Upright poses only: a smaller program to compile (the evaluation covers both poses).
    return train.TrainConfig.tiny(data_source="meshes", categories=("widget",),
                                  sample=dataclasses.replace(tiny.sample, pose_mode="upright"),
                                  **kw)


def test_train_steps_on_meshes_write_a_checkpoint(mesh_root, tmp_path):
    src, prepared, split = mesh_dataset.build_source(_copy(mesh_root, tmp_path), _CFG,
                                                     heldout_fraction=0.34, progress=False)
    assert len(split["train"]) == 2 and len(split["heldout"]) == 1
    assert src.bank.sdf.shape[0] == 2 and src.bank.sdf.dtype == np.float16
    cfg = _tiny_mesh_cfg(steps=3)
    run = tmp_path / "run"
    state, _, _ = train.train(cfg, run, train.RunOptions(progress=False, eval_at_end=False),
                              source=src)
    assert int(state.step) == 3
    loaded, loaded_cfg = train.load_checkpoint(run / "ckpt")
    assert int(loaded.step) == 3 and loaded_cfg.categories == ("widget",)
    assert loaded_cfg.data_source == "meshes"
    log = train_log.read_log(run / "train_log.jsonl")
    assert all(np.isfinite(r["loss"]) for r in log if "loss" in r)
    # meshes -> weights: the folder `experiments.evaluate --weights` reads.
    pretrained.export_weights(run / "ckpt", tmp_path / "weights")
    net_cfg, params = pretrained.load_pretrained(tmp_path / "weights")
    assert net_cfg == cfg.net
    exported, trained = checkpoint.flatten_tree(params), checkpoint.flatten_tree(loaded.params)
    assert exported.keys() == trained.keys()
    for name, value in exported.items():
        np.testing.assert_array_equal(value, trained[name])
    with pytest.raises(ValueError, match="needs a DataSource"):
        train.train(cfg, tmp_path / "run2", train.RunOptions(progress=False))


def test_heldout_evaluation(mesh_root, tmp_path):
    src, _, split = mesh_dataset.build_source(_copy(mesh_root, tmp_path), _CFG,
                                              heldout_fraction=0.34, progress=False)
    cfg = _tiny_mesh_cfg()
    params = train.init_state(cfg).params
    result = src.make_eval(cfg, None)(params)
    assert set(result) == {"widget/upright", "widget/arbitrary", "widget/upright/n",
                           "widget/arbitrary/n"}
    for pose in train_eval.EVAL_POSES:
        assert result[f"widget/{pose}/n"] == len(split["heldout"]) == 1  # the cameras see it
        assert 0.0 <= result[f"widget/{pose}"] <= 1.0


def test_unknown_category_needs_a_size_range():
    with pytest.raises(ValueError, match="size range"):
        mesh_dataset.MeshPrepConfig(category="teapot")
    assert mesh_dataset.MeshPrepConfig(category="mug").size_range_m is None
    with pytest.raises(ValueError, match="subset"):
        train.TrainConfig.tiny(categories=("teapot",))  # procedural runs keep the three names


def test_program_prepare_only_and_clear_errors(mesh_root, tmp_path, capsys):
    from experiments import train_occnet

    root = _copy(mesh_root, tmp_path)
    args = ["--meshes", str(root), "--category", "widget", "--size-range-m", "0.05,0.20",
            "--no-progress", "--out", str(tmp_path / "run")]
    assert train_occnet.main([*args, "--prepare-only"]) == 0
    out = capsys.readouterr().out
    assert "3 usable" in out and "skipped open.obj" in out and "skipped junk.obj" in out
    # A category without a default size range and no --size-range-m: an error saying so.
    assert train_occnet.main(["--meshes", str(root), "--category", "teapot", "--no-progress",
                              "--prepare-only"]) == 2
    assert "size range" in capsys.readouterr().err


def test_worker_processes_give_the_same_cache(mesh_root, tmp_path):
    one = mesh_dataset.prepare(_copy(mesh_root, tmp_path / "a"), _CFG, progress=False)
    two = mesh_dataset.prepare(_copy(mesh_root, tmp_path / "b"), _CFG, progress=False, workers=2)
    assert two.ok == one.ok and two.n_new == one.n_new == 3
    assert [r for r, _ in two.skipped] == [r for r, _ in one.skipped]
    for _, sha in one.ok:
        with np.load(one.cache_dir / f"{sha}.npz") as a, np.load(two.cache_dir / f"{sha}.npz") as b:
            assert a.files == b.files
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k])
