"""experiments/in_hand_motion.py: the in-hand error against closed forms, and one replayed
trial read in the right frames."""

import pathlib

import numpy as np
import pytest

from experiments import in_hand_motion as ihm
from ndfjax import se3


def test_error_is_translation_and_rotation_of_the_difference():
    """Closed form: a 3-4-0 mm shift and a 30 deg turn about any axis give (5 mm, 30 deg)."""
    T = se3.make_T(se3.rot_x(0.3, xp=np), np.array([0.01, 0.0, 0.02]), xp=np)
    U = T.copy()
    U[:3, 3] += [0.003, 0.004, 0.0]
    U[:3, :3] = U[:3, :3] @ se3.exp_so3(np.array([0.0, 0.6, 0.8]) * np.radians(30), xp=np)
    mm, deg = ihm._error(T, U)
    assert mm == pytest.approx(5.0, abs=1e-9)
    assert deg == pytest.approx(30.0, abs=1e-9)


def test_summary_splits_by_place_outcome():
    rows = [{"task": "mug", "grasp_mm": 1.0, "grasp_deg": 0.1, "lift_mm": m, "lift_deg": 1.0,
             "place_physical": ok} for m, ok in ((2.0, True), (4.0, True), (10.0, False))]
    s = {x["task"]: x for x in ihm.summarise(rows)}["mug"]
    assert s["n"] == 3 and s["lift_mm"]["mean"] == pytest.approx(16.0 / 3)
    assert s["lift_mm_place_ok"]["mean"] == pytest.approx(3.0)
    assert s["lift_mm_place_failed"]["n"] == 1
    assert s["lift_mm_place_failed"]["p90"] == pytest.approx(10.0)


def test_a_replayed_trial_reads_the_object_in_the_tcp_frame():
    """Test seed 1, upright mug, the first trial whose grasp held (committed results): the
    replay repeats the recorded outcome, and right after closing the object sits within 1 cm
    and 5 deg of where the plan put it (a wrong frame would be off by the grasp's own offset,
    centimetres and tens of degrees)."""
    from envs import evaluation

    js = str(pathlib.Path(__file__).resolve().parents[1] / "results"
             / "eval_mug_upright_s1.json.gz")
    rec = next(r for r in evaluation.read_results(js)["records"] if r["grasp_success"])
    row = ihm.measure_trial(js, int(rec["trial"]))
    assert row is not None and row["replay_matches_record"]
    assert row["grasp_mm"] < 10.0 and row["grasp_deg"] < 5.0


def test_reobserve_summary_and_table_count_the_replays():
    rows = [{"task": "mug", "grasp_mm": 1.0, "grasp_deg": 0.1, "lift_mm": 10.0, "lift_deg": 8.0,
             "place_physical": off, "place_physical_reobserve": on, "reobs_used": used,
             "reobs_before_mm": 10.0, "reobs_before_deg": 8.0, "reobs_after_mm": after,
             "reobs_after_deg": 1.0}
            for off, on, used, after in ((False, True, True, 1.0), (True, True, True, 3.0),
                                         (True, False, False, float("nan")))]
    s = {x["task"]: x for x in ihm.summarise(rows)}["mug"]
    assert (s["place_physical_off"], s["place_physical_on"], s["reobs_used"]) == (2, 2, 2)
    assert s["reobs_after_mm"]["n"] == 2 and s["reobs_after_mm"]["mean"] == pytest.approx(2.0)
    table = ihm.reobserve_markdown(ihm.summarise(rows), 0, 3, "results")
    assert "| mug | 3 | 10.0 (10.0) | 8.0 (8.0) | 2.0 (2.8) | 1.0 (1.0) | 2 | 2 | 2 |" in table


def test_results_file_takes_an_older_run_of_the_same_seed(tmp_path):
    import json

    (tmp_path / "eval_mug_upright.json").write_text(json.dumps({"config": {"seed": 0}}))
    assert ihm.results_file(str(tmp_path), "mug", "upright", 0).name == "eval_mug_upright.json"
    with pytest.raises(SystemExit, match="seed 1"):
        ihm.results_file(str(tmp_path), "mug", "upright", 1)
