"""Tests for envs/episode_log.py: MCAP episode writer, reader, crash safety, schemas, rendering."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from mcap.reader import make_reader

from envs import episode_log as el
from ndfjax.cameras import CameraSpec, default_cameras, project_world

_POSE_TOL = 1e-12  # poses go through a float64 quaternion and back: ~1e-16 per entry

# Required fields of Foxglove's schemas, as listed in the foxglove-sdk JSON schemas.
FOXGLOVE_REQUIRED = {
    "foxglove.RawImage": ["timestamp", "frame_id", "width", "height", "encoding", "step", "data"],
    "foxglove.CameraCalibration": ["timestamp", "frame_id", "width", "height", "distortion_model",
                                   "D", "K", "R", "P"],
    "foxglove.FrameTransform": ["timestamp", "parent_frame_id", "child_frame_id", "translation",
                                "rotation"],
    "foxglove.PointCloud": ["timestamp", "frame_id", "pose", "point_stride", "fields", "data"],
    "foxglove.SceneUpdate": ["deletions", "entities"],
    "foxglove.CompressedImage": ["timestamp", "frame_id", "data", "format"],
    "foxglove.FrameTransforms": ["transforms"],
}
SCENE_ENTITY_REQUIRED = ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata",
                         "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                         "models"]


# ------------------------------------------------------------------------------------------
# A small JSON Schema checker (the jsonschema package is not installed): the keywords we use.
# ------------------------------------------------------------------------------------------

_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
_KEYWORDS = {"$schema", "title", "description", "type", "properties", "required", "items",
             "minimum", "maximum", "minItems", "maxItems", "const", "oneOf", "enum",
             "contentEncoding", "additionalProperties"}


def _type_ok(value, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _TYPES[name])


def validate(instance, schema, where="$"):
    """Raises AssertionError where `instance` breaks `schema`."""
    if "type" in schema:
        names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert any(_type_ok(instance, n) for n in names), f"{where}: {instance!r:.60} not {names}"
    if "const" in schema:
        assert instance == schema["const"], f"{where}: {instance!r} != {schema['const']!r}"
    if "enum" in schema:
        assert instance in schema["enum"], f"{where}: {instance!r} not in {schema['enum']}"
    if "oneOf" in schema:
        hits = 0
        for sub in schema["oneOf"]:
            try:
                validate(instance, sub, where)
                hits += 1
            except AssertionError:
                pass
        assert hits == 1, f"{where}: {instance!r} matches {hits} of oneOf"
    if "minimum" in schema and _type_ok(instance, "number"):
        assert instance >= schema["minimum"], f"{where}: {instance} < minimum"
    if "maximum" in schema and _type_ok(instance, "number"):
        assert instance <= schema["maximum"], f"{where}: {instance} > maximum"
    if isinstance(instance, dict):
        for key in schema.get("required", []):
            assert key in instance, f"{where}: missing required {key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in instance:
                validate(instance[key], sub, f"{where}.{key}")
        extra = schema.get("additionalProperties")
        if isinstance(extra, dict):
            for key, value in instance.items():
                if key not in schema.get("properties", {}):
                    validate(value, extra, f"{where}.{key}")
    if isinstance(instance, list):
        assert len(instance) >= schema.get("minItems", 0), f"{where}: too few items"
        assert len(instance) <= schema.get("maxItems", len(instance)), f"{where}: too many items"
        if "items" in schema:
            for i, item in enumerate(instance):
                validate(item, schema["items"], f"{where}[{i}]")


def check_schema_document(schema, where="$"):
    """Structural check of a JSON Schema document: known keywords, required within properties."""
    assert isinstance(schema, dict), where
    unknown = set(schema) - _KEYWORDS
    assert not unknown, f"{where}: unknown keywords {unknown}"
    if "type" in schema:
        names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert set(names) <= set(_TYPES) | {"integer", "number"}, f"{where}: bad type {names}"
    if "properties" in schema:
        assert schema.get("type") == "object", f"{where}: properties on a non-object"
        assert set(schema.get("required", [])) <= set(schema["properties"]), where
        for key, sub in schema["properties"].items():
            check_schema_document(sub, f"{where}.{key}")
    if "items" in schema:
        check_schema_document(schema["items"], f"{where}[]")
    for sub in schema.get("oneOf", []):
        check_schema_document(sub, f"{where}|oneOf")
    if isinstance(schema.get("additionalProperties"), dict):
        check_schema_document(schema["additionalProperties"], f"{where}.*")


# ------------------------------------------------------------------------------------------
# Fixtures: a small episode written by hand, so every logged value is known.
# ------------------------------------------------------------------------------------------


def _pose(rng, scale=0.3):
    q = rng.normal(size=4)
    T = np.eye(4)
    T[:3, :3] = el.quat_xyzw_to_mat(q / np.linalg.norm(q))
    T[:3, 3] = rng.uniform(-scale, scale, size=3)
    return T


def _small_cameras():
    return [CameraSpec(c.name, c.T_world_cam, width=8, height=6) for c in default_cameras()[:2]]


def _write_known(path, rng, chunk_size=1 << 20, raise_after_cloud=False, playback=False):
    """Writes a small episode and returns what was logged; with `playback` also colour frames,
    moving bodies and events (after the trajectory)."""
    cams = _small_cameras()
    logged = {"depth": {}, "queries": {}, "poses": {}}
    logged["cloud"] = rng.normal(size=(40, 3)).astype(np.float32)
    n_t = 30
    logged["t"] = np.arange(n_t) * 0.02
    logged["q"] = rng.normal(size=(n_t, 7))
    logged["fingers"] = rng.uniform(0, 0.04, size=(n_t, 2))
    logged["T_obj"] = np.stack([_pose(rng) for _ in range(n_t)])
    logged["T_tcp"] = np.stack([_pose(rng) for _ in range(n_t)])
    with el.EpisodeWriter(path, task="mug_on_rack", seed=7, chunk_size=chunk_size,
                          metadata={"object_category": "mug",
                                    "object_params": {"scale": 0.25, "n": 3}}) as w:
        w.log_scene([el.Box("table", np.eye(4), (0.6, 0.8, 0.01)),
                     el.Cylinder("pole", _pose(rng), 0.025, 0.19, capsule=True)])
        for cam in cams:
            depth = rng.uniform(0.3, 2.0, size=(cam.height, cam.width)).astype(np.float32)
            depth[0, 0], depth[1, 1] = np.nan, np.inf  # pixels without a return survive
            logged["depth"][cam.name] = depth
            w.log_depth(cam, depth, t=0.0)
        w.log_cloud("/cloud/object", logged["cloud"], t=0.0)
        if raise_after_cloud:
            raise RuntimeError("simulated crash in the policy")
        for stage, (m, q) in zip(el.STAGES, [(4, 12), (3, 9)], strict=True):
            rec = {"target": rng.normal(size=(q, 3)).astype(np.float32),
                   "final": rng.normal(size=(m, q, 3)).astype(np.float32),
                   "energies": rng.uniform(size=m), "init": rng.normal(size=(m, q, 3)),
                   "traj": rng.uniform(size=(m, 20)), "iter_best": rng.normal(size=(2, q, 3)),
                   "iter_index": [0, 10]}
            logged["queries"][stage] = rec
            w.log_query_points(stage, rec["target"], rec["final"], rec["energies"],
                               starts_init=rec["init"], energy_traj=rec["traj"],
                               iter_best=rec["iter_best"], iter_index=rec["iter_index"], t=0.0)
            logged["poses"][stage] = _pose(rng)
            w.log_pose(stage, logged["poses"][stage], t=0.0)
        samples = [el.TrajectorySample(*s) for s in zip(logged["t"], logged["q"],
                                                          logged["fingers"], logged["T_obj"],
                                                          logged["T_tcp"], strict=True)]
        w.log_trajectory(samples, joint_names=[f"j{i}" for i in range(7)],
                         finger_names=["fl", "fr"])
        if playback:
            _write_playback(w, rng, logged)
        logged["outcome"] = {"grasp_success": True, "place_success_teleport": False,
                             "place_success_physical": None, "failure_reason": "missed the peg",
                             "timings": {"optimisation": 1.5}, "metadata": {"k": [1, 2]}}
        w.log_outcome(logged["outcome"])
    return logged


def _write_playback(w, rng, logged):
    n_t = len(logged["t"])
    logged["links"] = np.stack([[_pose(rng), _pose(rng)] for _ in range(n_t)])  # (T, 2, 4, 4)
    w.log_body_geometry({"l1": [el.Box("b", _pose(rng), (0.1, 0.1, 0.1))],
                         "l2": [el.Cylinder("c", np.eye(4), 0.02, 0.1, capsule=True)]})
    for t, T in zip(logged["t"], logged["links"], strict=True):
        w.log_body_poses(["l1", "l2"], T, t)
    logged["rgb"] = rng.integers(0, 256, size=(3, 6, 8, 3), dtype=np.uint8)
    logged["rgb_t"] = [0.0, 0.3, 0.5]
    rgb_cam = CameraSpec("viewer", _pose(rng), width=8, height=6)
    for t, img in zip(logged["rgb_t"], logged["rgb"], strict=True):
        w.log_rgb(rgb_cam, img, t, image_format="png")
    w.log_event("grasp", 0.3)
    w.log_event("final", 0.58)


@pytest.fixture()
def known(tmp_path):
    path = tmp_path / "ep.mcap"
    logged = _write_known(path, np.random.default_rng(0), playback=True)
    return path, logged


# ------------------------------------------------------------------------------------------
# Round trip.
# ------------------------------------------------------------------------------------------


def test_round_trip_returns_what_was_written(known):
    """Every array comes back: float32 data bit-exact, poses to float64 rounding."""
    path, logged = known
    ep = el.read_episode(path)
    assert not ep.truncated and ep.problems == []
    for cam in _small_cameras():
        rec = ep.cameras[cam.name]
        np.testing.assert_array_equal(rec.depth_m, logged["depth"][cam.name])  # NaN == NaN here
        assert rec.depth_m.dtype == np.float32 and (rec.width, rec.height) == (8, 6)
        np.testing.assert_allclose(rec.T_world_cam, cam.T_world_cam, atol=_POSE_TOL)
        assert rec.K[0, 0] == pytest.approx(cam.focal_px) and rec.K[1, 1] == rec.K[0, 0]
    np.testing.assert_array_equal(ep.cloud, logged["cloud"])
    for stage, rec in logged["queries"].items():
        q = ep.queries[stage]
        np.testing.assert_array_equal(q.target, rec["target"])
        np.testing.assert_array_equal(q.starts_final, rec["final"])
        np.testing.assert_array_equal(q.starts_init, rec["init"].astype(np.float32))
        np.testing.assert_array_equal(q.iter_best, rec["iter_best"].astype(np.float32))
        np.testing.assert_array_equal(q.energies, rec["energies"])  # JSON float64 repr is exact
        np.testing.assert_array_equal(q.energy_traj, rec["traj"])
        np.testing.assert_array_equal(q.iter_index, rec["iter_index"])
        assert q.best_index == int(np.argmin(rec["energies"]))
        np.testing.assert_allclose(ep.poses[stage], logged["poses"][stage], atol=_POSE_TOL)
    np.testing.assert_array_equal(ep.joint_t, logged["t"])
    assert ep.joint_names == [f"j{i}" for i in range(7)] + ["fl", "fr"]
    np.testing.assert_array_equal(ep.joint_q, np.concatenate([logged["q"], logged["fingers"]], 1))
    np.testing.assert_allclose(ep.T_world_obj, logged["T_obj"], atol=_POSE_TOL)
    np.testing.assert_allclose(ep.T_world_tcp, logged["T_tcp"], atol=_POSE_TOL)
    np.testing.assert_array_equal(ep.object_t, logged["t"])
    assert ep.outcome == {"task": "mug_on_rack", "seed": 7, "grasp_index": None,
                          "place_index": None, **logged["outcome"]}
    np.testing.assert_array_equal(ep.rgb["viewer"].images, logged["rgb"])  # PNG is lossless
    np.testing.assert_array_equal(ep.rgb["viewer"].t, logged["rgb_t"])
    assert "viewer" not in ep.cameras  # a colour-only camera is not a depth CameraRecord
    assert ep.link_names == ["l1", "l2"]
    np.testing.assert_array_equal(ep.link_t, logged["t"])
    np.testing.assert_allclose(ep.T_world_links, logged["links"], atol=_POSE_TOL)
    assert [(e["id"], e["frame_id"], e["frame_locked"]) for e in ep.links] == [
        ("l1", "l1", True), ("l2", "l2", True)]
    assert ep.events == {"grasp": 0.3, "final": 0.58}
    assert ep.metadata["task"] == "mug_on_rack" and ep.metadata["seed"] == 7
    assert ep.metadata["object_params"] == {"scale": 0.25, "n": 3}
    assert [e["id"] for e in ep.scene] == ["table", "pole"]
    assert len(ep.scene[1]["spheres"]) == 2  # the capsule caps


def test_logged_calibration_and_optical_frame_project_like_cameras_py(known):
    """K and the world -> <cam> -> <cam>_optical chain reproduce cameras.project_world."""
    path, _ = known
    ep = el.read_episode(path)
    cam = _small_cameras()[0]
    rec = ep.cameras[cam.name]
    pts = np.random.default_rng(1).uniform(-0.2, 0.2, size=(20, 3))
    uv_ref, depth_ref = project_world(cam, pts)
    R_world_opt = rec.T_world_cam[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    p_opt = (pts - rec.T_world_cam[:3, 3]) @ R_world_opt  # optical: +z forward, +y down
    uvw = p_opt @ rec.K.T
    np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], uv_ref, atol=1e-9)
    np.testing.assert_allclose(p_opt[:, 2], depth_ref, atol=1e-12)


def test_synthetic_episode_reads_back_with_all_parts(tmp_path):
    path = el.write_synthetic_episode(tmp_path / "syn.mcap", seed=3, n_cameras=2,
                                      image_wh=(16, 12), n_starts=3, n_query=8, n_iters=10)
    ep = el.read_episode(path)
    assert set(ep.cameras) == {"cam0", "cam1"} and ep.cameras["cam0"].depth_m.shape == (12, 16)
    assert ep.queries["place"].starts_final.shape == (3, 8, 3)
    assert ep.outcome["place_success_physical"] is False
    assert ep.metadata["synthetic"] is True


# ------------------------------------------------------------------------------------------
# Crash safety.
# ------------------------------------------------------------------------------------------


def test_success_leaves_only_the_final_file(known):
    path, _ = known
    assert sorted(os.listdir(path.parent)) == ["ep.mcap"]


def test_exception_inside_with_keeps_a_finalised_failed_file(tmp_path):
    """The exception propagates; no file under the final name; the .failed.mcap is complete."""
    path = tmp_path / "ep.mcap"
    writer_ref = {}
    with pytest.raises(RuntimeError, match="simulated crash"):
        with el.EpisodeWriter(path, task="t", seed=1) as w:
            writer_ref["w"] = w
            w.log_cloud("/cloud/object", np.ones((5, 3)), t=0.0)
            raise RuntimeError("simulated crash in the policy")
    assert writer_ref["w"]._file.closed
    assert sorted(os.listdir(tmp_path)) == ["ep.failed.mcap"]
    ep = el.read_episode(el.failed_path(path))  # indexed read works: footer was written
    assert not ep.truncated
    np.testing.assert_array_equal(ep.cloud, np.ones((5, 3), np.float32))
    assert ep.error["type"] == "RuntimeError" and "simulated crash" in ep.error["message"]
    with pytest.raises(el.EpisodeLogError, match="no such episode"):
        el.read_episode(path)


def test_failed_rerun_does_not_touch_an_earlier_good_file(tmp_path, known):
    path, _ = known
    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        _write_known(path, np.random.default_rng(5), raise_after_cloud=True)
    assert path.read_bytes() == before
    assert el.failed_path(path).exists() and not el.partial_path(path).exists()


def test_writer_is_unusable_after_close(tmp_path):
    w = el.EpisodeWriter(tmp_path / "a.mcap", task="t", seed=0)
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.log_cloud("/cloud/object", np.zeros((1, 3)), t=0.0)


# ------------------------------------------------------------------------------------------
# Truncation and corruption.
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.5, 0.9])
def test_truncated_file_gives_clear_error_and_recovers_a_prefix(tmp_path, fraction):
    """Cut short: a named EpisodeLogError; recover=True returns the intact early records."""
    full = tmp_path / "full.mcap"
    logged = _write_known(full, np.random.default_rng(0), chunk_size=2048)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(fraction * len(data))])
    with pytest.raises(el.EpisodeLogError, match="cut.mcap") as info:
        el.read_episode(cut)
    assert "recover=True" in str(info.value)
    ep = el.read_episode(cut, recover=True)
    assert ep.truncated and ep.problems
    assert ep.metadata["task"] == "mug_on_rack"  # written first
    np.testing.assert_array_equal(ep.cameras["cam0"].depth_m, logged["depth"]["cam0"])
    np.testing.assert_array_equal(ep.cloud, logged["cloud"])
    n = ep.joint_t.shape[0]
    if n:  # whatever joint states survived are the first ones, unchanged
        np.testing.assert_array_equal(ep.joint_t, logged["t"][:n])
        np.testing.assert_array_equal(ep.joint_q[:, :7], logged["q"][:n])
    if fraction == 0.5:
        assert ep.outcome is None and n < len(logged["t"])  # the end of the episode is lost
    else:  # the cut falls in the index/summary (or late data): most of the episode survives
        assert n > 0 and "place" in ep.queries
        assert ep.outcome in (None, {"task": "mug_on_rack", "seed": 7, "grasp_index": None,
                                     "place_index": None, **logged["outcome"]})


def test_more_of_the_file_recovers_more(tmp_path):
    full = tmp_path / "full.mcap"
    _write_known(full, np.random.default_rng(0), chunk_size=2048)
    data = full.read_bytes()
    counts = []
    for fraction in (0.5, 0.7, 0.9):
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[: int(fraction * len(data))])
        counts.append(el.read_episode(cut, recover=True).object_t.shape[0])
    assert counts == sorted(counts) and counts[-1] > counts[0]


def test_corrupted_bytes_are_detected(tmp_path):
    full = tmp_path / "full.mcap"
    logged = _write_known(full, np.random.default_rng(0), chunk_size=2048)
    data = bytearray(full.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)  # zero a stretch inside a chunk
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(el.EpisodeLogError, match="bad.mcap"):
        el.read_episode(bad)
    ep = el.read_episode(bad, recover=True)
    # The index is intact, so only the damaged chunk is skipped; the rest is read unchanged.
    assert ep.truncated and any("skipped damaged chunk" in p for p in ep.problems)
    assert ep.metadata["seed"] == 7 and ep.outcome is not None
    n = ep.joint_t.shape[0]
    assert 0 < n < len(logged["t"])
    kept = np.isin(logged["t"], ep.joint_t)
    np.testing.assert_array_equal(ep.joint_q[:, :7], logged["q"][kept])


def test_hard_crash_partial_file_is_recoverable(tmp_path):
    """A process killed mid-episode leaves `.<name>.partial` without footer; it still reads."""
    path = tmp_path / "ep.mcap"
    w = el.EpisodeWriter(path, task="t", seed=3, chunk_size=1024)
    for i in range(50):
        w.log_joint_state(["a", "b"], [i, -i], t=i * 0.02)
    w.flush()
    snapshot = tmp_path / "killed.mcap"
    snapshot.write_bytes(el.partial_path(path).read_bytes())  # what a SIGKILL would leave
    w.close()
    with pytest.raises(el.EpisodeLogError, match="truncated"):
        el.read_episode(snapshot)
    ep = el.read_episode(snapshot, recover=True)
    assert ep.truncated and ep.metadata["seed"] == 3
    np.testing.assert_array_equal(ep.joint_q[:, 0], np.arange(50.0))


def test_not_an_mcap_file(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not mcap" * 10)
    with pytest.raises(el.EpisodeLogError, match="junk.mcap"):
        el.read_episode(junk)
    with pytest.raises(el.EpisodeLogError, match="nothing readable"):
        el.read_episode(junk, recover=True)
    assert issubclass(el.EpisodeLogError, ValueError)


# ------------------------------------------------------------------------------------------
# Schemas, encodings and timestamps in the file.
# ------------------------------------------------------------------------------------------


def test_schemas_are_json_schema_documents_with_foxglove_names_and_fields():
    for name, schema in el.SCHEMAS.items():
        check_schema_document(schema, name)
        assert schema["title"] == name and schema["type"] == "object"
        assert "timestamp" in schema["properties"] or name in ("foxglove.SceneUpdate",
                                                                "foxglove.FrameTransforms")
    for name, required in FOXGLOVE_REQUIRED.items():
        assert set(required) <= set(el.SCHEMAS[name]["required"]), name
    entity = el.SCHEMAS["foxglove.SceneUpdate"]["properties"]["entities"]["items"]
    assert entity["title"] == "foxglove.SceneEntity"
    assert set(SCENE_ENTITY_REQUIRED) <= set(entity["required"])
    data = el.SCHEMAS["foxglove.RawImage"]["properties"]["data"]
    assert data == {"type": "string", "contentEncoding": "base64"}
    for custom in ("ndfjax.JointState", "ndfjax.Outcome"):
        assert custom in el.SCHEMAS
    assert {"timestamp", "names", "positions"} <= set(el.SCHEMAS["ndfjax.JointState"]["required"])
    outcome_required = set(el.SCHEMAS["ndfjax.Outcome"]["required"])
    assert {"task", "seed", "grasp_success", "place_success_teleport", "place_success_physical",
            "failure_reason", "timings", "metadata"} <= outcome_required


def test_validator_rejects_a_broken_message():
    """The checker used below can fail: a RawImage without `step` and with a string width."""
    good = {"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "c", "width": 1, "height": 1,
            "encoding": "32FC1", "step": 4, "data": ""}
    validate(good, el.SCHEMAS["foxglove.RawImage"])
    with pytest.raises(AssertionError):
        validate({k: v for k, v in good.items() if k != "step"}, el.SCHEMAS["foxglove.RawImage"])
    with pytest.raises(AssertionError):
        validate({**good, "width": "1"}, el.SCHEMAS["foxglove.RawImage"])


def test_every_message_matches_its_schema_and_times_are_sim_times(known):
    path, logged = known
    per_topic: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.chunk_indexes  # indexed, so seeking readers work
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == el.SCHEMAS[schema.name]
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json"
            msg = json.loads(message.data)
            validate(msg, el.SCHEMAS[schema.name], channel.topic)
            assert message.publish_time == message.log_time
            stamp = (msg.get("timestamp") or (msg.get("transforms") or msg.get("entities"))[0][
                "timestamp"])
            assert stamp["sec"] * 10**9 + stamp["nsec"] == message.log_time
            per_topic.setdefault(channel.topic, []).append(message.log_time)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["episode"]["task"]) == "mug_on_rack"
    for topic, times in per_topic.items():
        assert times == sorted(times), f"{topic} not monotone"
    expected = [int(round(t * 1e9)) for t in logged["t"]]
    assert per_topic["/robot/joint_states"] == expected
    assert per_topic["/tf"] == [t for t in expected for _ in range(2)]  # object and tcp
    assert per_topic["/camera/cam0/depth"] == [0]
    assert per_topic["/episode/outcome"] == [expected[-1]]  # default: latest sim time


def test_time_going_backwards_on_a_topic_is_rejected(tmp_path):
    with el.EpisodeWriter(tmp_path / "a.mcap", task="t", seed=0) as w:
        w.log_joint_state(["a"], [0.0], t=1.0)
        with pytest.raises(ValueError, match="earlier than the previous"):
            w.log_joint_state(["a"], [0.0], t=0.5)
        w.log_object_pose(np.eye(4), t=0.2)  # other topics have their own clocks


# ------------------------------------------------------------------------------------------
# Bad input.
# ------------------------------------------------------------------------------------------


def test_bad_input_raises_value_error(tmp_path):
    cam = _small_cameras()[0]
    bad_T = np.eye(4)
    bad_T[0, 3] = np.nan
    with el.EpisodeWriter(tmp_path / "a.mcap", task="t", seed=0) as w:
        cases = [
            (lambda: w.log_cloud("/cloud/object", np.zeros((5, 2)), 0.0), "shape"),
            (lambda: w.log_cloud("/cloud/object", np.full((5, 3), np.nan), 0.0), "NaN"),
            (lambda: w.log_cloud("cloud", np.zeros((5, 3)), 0.0), "topic"),
            (lambda: w.log_depth(cam, np.zeros((5, 5), np.float32), 0.0), "shape"),
            (lambda: w.log_depth(cam, np.zeros((6, 8), np.int32), 0.0), "float"),
            (lambda: w.log_pose("grasp", bad_T, 0.0), "NaN"),
            (lambda: w.log_pose("grasp", np.eye(3), 0.0), r"\(4, 4\)"),
            (lambda: w.log_pose("grasp", np.diag([2.0, 1, 1, 1]), 0.0), "rotation"),
            (lambda: w.log_object_pose(np.eye(4), t=-1.0), ">= 0"),
            (lambda: w.log_joint_state(["a", "b"], [0.0], 0.0), "names"),
            (lambda: w.log_query_points("lift", np.zeros((4, 3)), np.zeros((2, 4, 3)),
                                        np.zeros(2)), "stage"),
            (lambda: w.log_query_points("grasp", np.zeros((4, 3)), np.zeros((2, 5, 3)),
                                        np.zeros(2)), "starts_final"),
            (lambda: w.log_query_points("grasp", np.zeros((4, 3)), np.zeros((2, 4, 3)),
                                        np.zeros(3)), "energies"),
            (lambda: w.log_query_points("grasp", np.zeros((4, 3)), np.zeros((2, 4, 3)),
                                        np.zeros(2), energy_traj=np.zeros((3, 9))),
             "energy_traj"),
            (lambda: w.log_outcome({"grasp_ok": True}), "unknown keys"),
            (lambda: w.log_outcome({"grasp_success": "yes"}), "bool"),
        ]
        for call, message in cases:
            with pytest.raises(ValueError, match=message):
                call()
    with pytest.raises(ValueError, match=".mcap"):
        el.EpisodeWriter(tmp_path / "a.txt", task="t", seed=0)
    with pytest.raises(ValueError, match="compression"):
        el.EpisodeWriter(tmp_path / "b.mcap", task="t", seed=0, compression="gzip")


def test_diverged_start_energy_round_trips_as_nan(tmp_path):
    """JSON has no NaN: a non-finite energy is written as null and read back as NaN."""
    path = tmp_path / "a.mcap"
    with el.EpisodeWriter(path, task="t", seed=0) as w:
        w.log_query_points("grasp", np.zeros((2, 3)), np.zeros((3, 2, 3)),
                           np.array([0.5, np.nan, 0.2]))
    q = el.read_episode(path).queries["grasp"]
    assert q.best_index == 2 and np.isnan(q.energies[1])


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_compression_options_round_trip(tmp_path, compression):
    path = tmp_path / f"{compression}.mcap"
    with el.EpisodeWriter(path, task="t", seed=0, compression=compression) as w:
        w.log_cloud("/cloud/object", np.arange(30.0).reshape(10, 3), t=0.0)
    np.testing.assert_array_equal(el.read_episode(path).cloud, np.arange(30.0).reshape(10, 3))


def test_scene_primitives_from_mujoco_match_the_geoms(tmp_path):
    """Sizes and poses of converted geoms equal the model's; planes are skipped."""
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string("""
    <mujoco><worldbody>
      <geom name="floor" type="plane" size="1 1 0.1"/>
      <geom name="top" type="box" size="0.6 0.8 0.01" pos="0 0 -0.01" rgba="1 0 0 1"/>
      <body pos="0.2 0.1 0" euler="0 30 10">
        <geom name="pole" type="capsule" size="0.025 0.19" pos="0 0 0.2"/>
        <geom name="ball" type="sphere" size="0.03" pos="0.1 0 0"/>
      </body>
    </worldbody></mujoco>""")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    prims = el.scene_primitives_from_mujoco(model, data, range(model.ngeom))
    assert [p.name for p in prims] == ["top", "pole", "ball"]
    top, pole, ball = prims
    assert top.half_extents_m == pytest.approx((0.6, 0.8, 0.01)) and top.color[:3] == (1, 0, 0)
    pid = model.geom("pole").id
    np.testing.assert_allclose(pole.T_world_cyl[:3, 3], data.geom_xpos[pid])
    np.testing.assert_allclose(pole.T_world_cyl[:3, :3], data.geom_xmat[pid].reshape(3, 3))
    assert pole.capsule and (pole.radius_m, pole.half_length_m) == pytest.approx((0.025, 0.19))
    assert ball.half_length_m == 0.0 and ball.radius_m == pytest.approx(0.03)
    with el.EpisodeWriter(tmp_path / "s.mcap", task="t", seed=0) as w:
        w.log_scene(prims)
    scene = el.read_episode(tmp_path / "s.mcap").scene
    assert scene[0]["cubes"][0]["size"] == pytest.approx({"x": 1.2, "y": 1.6, "z": 0.02})


# ------------------------------------------------------------------------------------------
# Rendering.
# ------------------------------------------------------------------------------------------


def test_render_writes_png(tmp_path):
    from experiments.render_episode import RenderConfig, main

    path = el.write_synthetic_episode(tmp_path / "syn.mcap", seed=0, n_cameras=2,
                                      image_wh=(16, 12), n_starts=3, n_query=10, n_iters=10)
    out = main(RenderConfig(path=str(path), out=str(tmp_path / "syn.png")))
    png = out.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_render_without_energy_trajectory_or_outcome(tmp_path):
    from experiments.render_episode import render

    path = tmp_path / "a.mcap"
    with el.EpisodeWriter(path, task="t", seed=0) as w:
        w.log_query_points("grasp", np.zeros((2, 3)), np.ones((3, 2, 3)), np.array([1, 2, 0.5]))
    out = render(el.read_episode(path), tmp_path / "a.png")
    assert out.read_bytes()[:4] == b"\x89PNG"


# ------------------------------------------------------------------------------------------
# Colour frames, moving bodies, executed starts, older files.
# ------------------------------------------------------------------------------------------


def test_jpeg_frames_decode_to_the_stated_size(tmp_path):
    cam = CameraSpec("viewer", np.eye(4), width=32, height=24)
    rows, cols = np.mgrid[0:24, 0:32]
    img = np.stack([cols * 8, rows * 10, np.full_like(rows, 128)], -1).astype(np.uint8)
    with el.EpisodeWriter(tmp_path / "a.mcap", task="t", seed=0) as w:
        w.log_rgb(cam, img, 0.1)
        w.log_rgb(cam, img[::-1].copy(), 0.2)
    rgb = el.read_episode(tmp_path / "a.mcap").rgb["viewer"]
    assert rgb.images.shape == (2, 24, 32, 3) and rgb.images.dtype == np.uint8
    assert rgb.format == "jpeg"
    # JPEG is lossy: a smooth gradient comes back within a few grey levels on average.
    assert np.abs(rgb.images[0].astype(int) - img).mean() < 4
    np.testing.assert_array_equal(rgb.at(0.19), rgb.images[1])
    np.testing.assert_allclose(rgb.K, [[cam.focal_px, 0, 15.5], [0, cam.focal_px, 11.5],
                                       [0, 0, 1]])


def test_bad_colour_and_body_input_raises_value_error(tmp_path):
    cam = CameraSpec("viewer", np.eye(4), width=8, height=6)
    img = np.zeros((6, 8, 3), np.uint8)
    with el.EpisodeWriter(tmp_path / "a.mcap", task="t", seed=0) as w:
        w.log_depth(_small_cameras()[0], np.ones((6, 8), np.float32))
        cases = [
            (lambda: w.log_rgb(cam, img.astype(np.float32), 0.0), "uint8"),
            (lambda: w.log_rgb(cam, img[:, :, :2], 0.0), r"\(6, 8, 3\)"),
            (lambda: w.log_rgb(cam, img, 0.0, image_format="bmp"), "image_format"),
            (lambda: w.log_rgb(_small_cameras()[0], img, 0.0), "depth images"),
            (lambda: w.log_body_poses(["a", "b"], np.stack([np.eye(4)] * 3), 0.0), "3, 4, 4"),
            (lambda: w.log_body_geometry({"a": [el.Mesh("m", np.eye(4), np.zeros((3, 3)),
                                                        np.array([[0, 1, 3]]))]}), "indices"),
            (lambda: w.log_event("", 0.0), "non-empty"),
            (lambda: w.log_outcome({"grasp_index": 1.5}), "integer start index"),
        ]
        for fn, pattern in cases:
            with pytest.raises(ValueError, match=pattern):
                fn()
        w.log_rgb(cam, img, 0.0)
        with pytest.raises(ValueError, match="changed size"):
            w.log_rgb(CameraSpec("viewer", np.eye(4), width=4, height=3),
                      np.zeros((3, 4, 3), np.uint8), 0.1)


def test_mesh_entity_holds_the_vertices_and_faces(tmp_path):
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64) * 0.1
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    with el.EpisodeWriter(tmp_path / "a.mcap", task="t", seed=0) as w:
        w.log_body_geometry({"object": [el.Mesh("tet", np.eye(4), verts, faces)]})
    tri = el.read_episode(tmp_path / "a.mcap").links[0]["triangles"][0]
    np.testing.assert_allclose([[p[k] for k in "xyz"] for p in tri["points"]], verts, atol=1e-8)
    assert tri["indices"] == faces.reshape(-1).tolist()


def test_executed_index_comes_from_the_outcome_or_old_metadata(tmp_path):
    with el.EpisodeWriter(tmp_path / "new.mcap", task="t", seed=0) as w:
        w.log_outcome({"grasp_index": 6, "place_index": -1})
    ep = el.read_episode(tmp_path / "new.mcap")
    assert (ep.executed_index("grasp"), ep.executed_index("place")) == (6, None)
    # Before the outcome had these fields, the indices were only in its metadata; no colour
    # frames, body poses or events either. Such a file still reads.
    with el.EpisodeWriter(tmp_path / "old.mcap", task="t", seed=0) as w:
        w.log_joint_state(["a"], [0.0], t=0.0)
        w._write("/episode/outcome", "ndfjax.Outcome", {
            "timestamp": {"sec": 0, "nsec": 0}, "task": "t", "seed": 0, "grasp_success": True,
            "place_success_teleport": None, "place_success_physical": None,
            "failure_reason": "", "timings": {},
            "metadata": {"grasp_index": 6, "place_index": 2}}, 0)
    ep = el.read_episode(tmp_path / "old.mcap")
    assert (ep.executed_index("grasp"), ep.executed_index("place")) == (6, 2)
    assert ep.rgb == {} and ep.links == [] and ep.events == {}
    assert ep.T_world_links.shape == (0, 0, 4, 4) and ep.link_t.shape == (0,)
    with pytest.raises(ValueError, match="stage"):
        ep.executed_index("lift")


def test_png_labels_the_executed_start_and_the_lowest_energy_one(tmp_path):
    from experiments.render_episode import figure

    path = el.write_synthetic_episode(tmp_path / "syn.mcap", seed=3, n_cameras=1,
                                      image_wh=(16, 12), n_starts=4, n_query=10, n_iters=10)
    ep = el.read_episode(path)
    fig = figure(ep)
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    legends = [t.get_text() for ax in fig.axes if ax.get_legend()
               for t in ax.get_legend().get_texts()]
    titles = [ax.get_title() for ax in fig.axes]
    import matplotlib.pyplot as plt

    plt.close(fig)
    for stage in el.STAGES:
        executed, lowest = ep.executed_index(stage), ep.queries[stage].best_index
        assert executed is not None and executed != lowest  # the synthetic episode's setup
        # In the 3D panel and the curves of this stage (and of the other if its index is the same).
        same = sum(ep.executed_index(s) == executed for s in el.STAGES)
        assert legends.count(f"executed start #{executed}") == 2 * same
        same = sum(ep.queries[s].best_index == lowest for s in el.STAGES)
        assert legends.count(f"lowest energy #{lowest} (not executed)") == 2 * same
        assert any(f"{stage}: executed start #{executed} (energy" in t for t in texts)
    assert not any("best start" in t for t in legends + texts)
    assert any("at the grasp" in t for t in titles) and any("final state" in t for t in titles)


def test_png_of_an_episode_without_the_executed_start_says_so(tmp_path):
    from experiments.render_episode import figure

    path = tmp_path / "a.mcap"
    with el.EpisodeWriter(path, task="t", seed=0) as w:
        w.log_query_points("grasp", np.zeros((2, 3)), np.ones((3, 2, 3)), np.array([1, 2, 0.5]))
    fig = figure(el.read_episode(path))
    titles = [ax.get_title() for ax in fig.axes]
    import matplotlib.pyplot as plt

    plt.close(fig)
    assert any("lowest energy #2 (executed start not logged)" in t for t in titles)


def test_render_cli_names_the_recover_flag(tmp_path):
    from experiments.render_episode import RenderConfig, main

    path = el.write_synthetic_episode(tmp_path / "syn.mcap", n_cameras=1, image_wh=(16, 12),
                                      n_starts=2, n_query=5, n_iters=5)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(SystemExit, match="--recover") as err:
        main(RenderConfig(path=str(path), out=str(tmp_path / "a.png")))
    assert "recover=True" not in str(err.value)
    out = main(RenderConfig(path=str(path), out=str(tmp_path / "a.png"), recover=True))
    assert out.read_bytes()[:4] == b"\x89PNG"
