"""Attempt records, the sim judge, the bench's figures and the launch plan (pure parts)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pomona.bench import harvest
from pomona.common.messages import Contact, HarvestAttempt, SimApple, SimGroundTruth
from pomona.services.orchestrator import fsm, records

from pomona.launch import StackConfig, plan_services


def _rec(outcome="placed", centre=(0.3, 0.5, 0.6)) -> fsm.RecordAttempt:
    a = fsm.Apple(4, centre, 0.04, 0.5, 0.9)
    return fsm.RecordAttempt(attempt_id=1, apple=a, outcome=outcome, retries=0,
                             wall_s=(("GET_APPLE_POSE", 0.01), ("PLAN_AND_EXECUTE", 0.2), ("GRASP", 0.1)),
                             robot_s=(("PLAN_AND_EXECUTE", 1.5), ("GRASP", 0.6), ("GRASP", 0.4)),
                             plan_time_s=0.05, grasp_success=True, placed=outcome == "placed", hard_contacts=0,
                             soft_contacts=3, scene_update_ms=90.0)


def _gt(in_box: bool, moved: bool = False) -> SimGroundTruth:
    c1 = np.array([0.31, 0.5, 0.6]) if not moved else np.array([0.0, -0.4, 0.2])
    return SimGroundTruth("s1", 1, [
        SimApple(10, c1, 0.04, reachable=True, picked=moved, in_box=in_box),
        SimApple(11, np.array([0.5, 0.5, 0.6]), 0.04, reachable=False),
    ])


def test_match_truth_picks_the_nearest_within_range():
    gt = _gt(False)
    assert records.match_truth((0.3, 0.5, 0.6), gt.apples).apple_id == 10
    assert records.match_truth((0.49, 0.5, 0.6), gt.apples).apple_id == 11
    assert records.match_truth((2.0, 0.5, 0.6), gt.apples) is None


def test_judged_attempt_has_truth_error_and_box_verdict():
    j = records.judge(_rec(), _gt(False), _gt(True, moved=True))
    a = records.build_attempt(_rec(), scene_id="s1", contacts=[], judgement=j, stamp_ns=5)
    assert a.truth_source == "sim_ground_truth" and a.in_box and a.placed and a.outcome == "placed"
    assert a.true_apple_id == 10
    assert a.position_error_m == pytest.approx(0.01)
    assert a.motion_time_s == pytest.approx(0.05 + 2.5) and a.robot_time_s == pytest.approx(2.5)
    assert a.stage_times_s["GRASP.robot_s"] == pytest.approx(1.0)
    assert a.stage_times_s["PLAN_AND_EXECUTE.wall_s"] == pytest.approx(0.2)


def test_released_over_the_box_but_not_in_it_is_dropped():
    j = records.judge(_rec(), _gt(False), _gt(False))
    a = records.build_attempt(_rec(), scene_id="s1", contacts=[], judgement=j)
    assert a.outcome == "dropped" and not a.placed and a.in_box is False


def test_without_a_twin_there_is_no_judge_data():
    a = records.build_attempt(_rec(), scene_id="", contacts=[], judgement=None)
    assert a.truth_source == "" and a.true_centre_world_m is None and a.in_box is None and a.placed


def test_jsonl_round_trip(tmp_path):
    c = Contact(0.5, "forearm_link", "branch_3", "branch", True, 0.002, segment="to_box")
    a = records.build_attempt(_rec(), scene_id="s1", contacts=[c], judgement=records.judge(_rec(), _gt(False), _gt(True)))
    log = records.AttemptLog(tmp_path / "x" / "a.jsonl")
    log.write(a)
    log.write(a)
    log.close()
    back = records.read_attempts(tmp_path / "x" / "a.jsonl")
    assert len(back) == 2 and back[0]["contacts"][0]["object_class"] == "branch"
    assert back[0]["estimated_centre_world_m"] == [0.3, 0.5, 0.6]
    # every field of the schema is in the record
    assert set(back[0]) == {f for f in HarvestAttempt.__dataclass_fields__}
    assert set(back[0]["contacts"][0]) == {f for f in Contact.__dataclass_fields__}
    assert back[0]["contacts"][0]["segment"] == "to_box"
    (tmp_path / "bad.jsonl").write_text('{"a": 1}\nnot json\n')
    with pytest.raises(ValueError, match=r"bad\.jsonl:2"):
        records.read_attempts(tmp_path / "bad.jsonl")
    json.dumps(back)


# --------------------------------------------------------------------------- bench figures


@pytest.mark.parametrize("text,expected", [("1-5", [1, 2, 3, 4, 5]), ("4,8,15", [4, 8, 15]), ("1-3,2,7", [1, 2, 3, 7]),
                                           ("30", [30])])
def test_parse_seeds(text, expected):
    assert harvest.parse_seeds(text) == expected


@pytest.mark.parametrize("text", ["", "a-b", "5-1", "x"])
def test_parse_seeds_refuses_nonsense(text):
    with pytest.raises(ValueError):
        harvest.parse_seeds(text)


def _att(placed, motion, hard=0, soft=1, err=0.004, true_id=1, est=(0.3, 0.5, 0.6)):
    return {"placed": placed, "motion_time_s": motion, "hard_contacts": hard, "soft_contacts": soft,
            "position_error_m": err, "outcome": "placed" if placed else "grasp_failed", "true_apple_id": true_id,
            "estimated_centre_world_m": list(est), "plan_time_s": 0.1,
            "stage_times_s": {"PLAN_AND_EXECUTE.robot_s": motion / 2}}


def test_metrics_follow_the_thesis_definitions():
    summary = {"stats": {"robot_s": 20.0, "planning_s": 1.0,
                         "scene_updates": [{"update_ms": 100.0, "n_apples": 3}, {"update_ms": 200.0, "n_apples": 0}]}}
    atts = [_att(True, 4.0), _att(True, 6.0, true_id=2), _att(False, 1.0, hard=1, est=(0.32, 0.5, 0.6))]
    m = harvest.metrics([harvest.SceneRun("s", 5, 4, summary, atts, 30.0, reachable_ids=(1, 2, 3, 4))])
    assert m["attempts"] == 3 and m["placed"] == 2 and m["reachable"] == 4
    assert m["success_rate_attempts"] == pytest.approx(2 / 3) and m["success_rate_reachable"] == pytest.approx(0.5)
    assert m["placed_reachable"] == 2 and m["placed_unreachable"] == 0
    assert m["hard_collision_rate"] == pytest.approx(1 / 3) and m["soft_contacts"] == 3
    assert m["motion_time_s"]["mean"] == pytest.approx(5.0) and m["motion_time_s"]["std"] == pytest.approx(np.std([4, 6], ddof=1))
    assert m["scene_update_ms"]["median"] == pytest.approx(150.0)
    # lower: one scene update per apple; upper: the update shared by the 3 apples it found
    assert m["apples_per_min"]["lower"] == pytest.approx(60 / (5.0 + 0.15))
    assert m["apples_per_min"]["upper"] == pytest.approx(60 / (5.0 + 0.15 / 3))
    assert m["cycle_time_s"]["mean"] == pytest.approx((20 + 1 + 0.3) / 2)
    assert m["position_error_mm"]["median"] == pytest.approx(4.0)
    assert m["repeatability_std_cm"]["x"] == pytest.approx(1.0)  # apple 1 estimated at x 0.30 and 0.32
    table = harvest.markdown_table({"model": m})
    assert "| motion time, mean [s] | 9.9832 | ≤ 6 | 5.00 |" in table
    assert "success rate [% of attempts] | 79.21 |" in table


def test_success_counts_only_the_apples_the_twin_calls_reachable():
    summary = {"stats": {"scene_updates": [{"update_ms": 100.0, "n_apples": 2}]}}
    # apple 7 is placed but the twin calls it unreachable: placed, yet not a success on a reachable apple
    atts = [_att(True, 4.0, true_id=1), _att(True, 5.0, true_id=7), _att(False, 1.0, true_id=2)]
    m = harvest.metrics([harvest.SceneRun("s", 9, 3, summary, atts, 10.0, reachable_ids=(1, 2, 3))])
    assert m["placed"] == 2 and m["placed_reachable"] == 1 and m["placed_unreachable"] == 1
    assert m["success_rate_reachable"] == pytest.approx(1 / 3)
    assert "| placed apples the twin calls unreachable (not in the rate above) | — |  | 1 |" in harvest.markdown_table({"model": m})
    with pytest.raises(ValueError, match="reachable_ids"):
        harvest.metrics([harvest.SceneRun("s", 9, 3, summary, atts, 10.0)])


def test_thesis_grasping_rate_definitions_reproduce_its_table():
    t = harvest.THESIS
    lower = 60 / (t["motion_time_s"]["mean"] + t["scene_update_s"]["mean"])
    assert lower == pytest.approx(t["apples_per_min"]["lower"], abs=1e-3)
    k = t["scene_update_s"]["mean"] / (60 / t["apples_per_min"]["upper"] - t["motion_time_s"]["mean"])
    assert 5.0 < k < 5.6  # the thesis's upper bound amortises one inference over ~5.3 apples


def test_plots_are_written(tmp_path):
    summary = {"stats": {"robot_s": 8.0, "planning_s": 0.2, "scene_updates": [{"update_ms": 100.0, "n_apples": 2}]}}
    atts = [_att(True, 4.0), _att(True, 5.0)]
    m = harvest.metrics([harvest.SceneRun("s", 2, 2, summary, atts, 10.0, reachable_ids=(1, 2))])
    files = harvest.plots({"oracle": m}, {"oracle": atts}, tmp_path)
    for f in files:
        assert (tmp_path / f).stat().st_size > 1000


# --------------------------------------------------------------------------- launch plan


def test_sim_stack_has_every_service_with_the_sim_drivers():
    specs = plan_services(StackConfig(robot_id="r1", seed=7, perception="oracle", time_factor=0.0))
    names = [s.name for s in specs]
    assert names == ["sim", "camera", "perception", "planner", "arm", "orchestrator"]
    by = {s.name: s.args for s in specs}
    assert by["sim"][-2:] == ("--seed", "7") and by["camera"][3:5] == ("--driver", "sim")
    assert "--mode" in by["perception"] and by["perception"][-1] == "oracle"
    assert by["arm"][3:5] == ("--driver", "sim") and "--judge" in by["orchestrator"]
    assert all(s.args[1:3] == ("--robot-id", "r1") for s in specs)
    # the scene's station goes to the planner and the orchestrator (start pose = the thesis's fixed pose)
    from pomona.sim.generate import generate_scene

    st = generate_scene(7).station
    planner = by["planner"]
    i = planner.index("--base-yaw")
    assert float(planner[i + 1]) == pytest.approx(st.base_yaw_rad)
    j = by["orchestrator"].index("--home-joints")
    assert [float(v) for v in by["orchestrator"][j + 1].split(",")] == pytest.approx(st.start_joints_rad)


def test_hardware_stack_has_no_twin_and_no_judge():
    specs = plan_services(StackConfig(hardware=True))
    by = {s.name: s.args for s in specs}
    assert "sim" not in by and by["camera"][-1] == "realsense" and by["arm"][-1] == "kortex"
    assert "--judge" not in by["orchestrator"]


def test_bad_stack_config():
    with pytest.raises(ValueError, match="perception"):
        StackConfig(perception="magic")
