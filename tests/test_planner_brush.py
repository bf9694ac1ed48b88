"""The planner's last resort: the apples near the target soft (``PlannerConfig.brush_apples``).

Seed 1002, apple 17 (the planner benchmark): the twin calls it reachable (it counts every apple as soft),
but every pre-grasp and approach line of it meets apples 10, 25 and 30, whose surfaces are 9.5-12 cm from
its own, beyond the 8 cm of ``cluster_gap_m``. Without the last resort it is refused; with it, it is
planned with those apples soft, no hard contact in the twin, and the move to the box that holds it is
planned from the retreat's end.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from planner_scenes import oracle_scene, twin_contacts
from pomona.common.messages import PlanError, PlanRequest
from pomona.services.planner.core import PlanFailure, Planner, PlannerConfig, build_problem
from pomona.sim.generate import START_JOINTS_RAD

SEED, AID = 1002, 17
Q_START = np.array(START_JOINTS_RAD)


@pytest.fixture(scope="module")
def scene():
    return oracle_scene(SEED)


def _solve(planner: Planner, req: PlanRequest):
    try:
        return planner.solve(build_problem(req, planner.scene, planner.config))
    except PlanFailure as exc:
        return exc


def _gap(ps, a: int, b: int) -> float:
    A, B = ps.apples[a], ps.apples[b]
    return float(np.linalg.norm(A.centre_base_m - B.centre_base_m) - A.radius_m - B.radius_m)


def test_brush_zone_is_the_apples_within_brush_gap_of_the_target(scene):
    _, _, _, ps = scene
    planner = Planner(ps)
    cfg = planner.config
    zone = planner.soft_apples(AID, cluster_soft=True, brush=True)
    mates = planner.soft_apples(AID, cluster_soft=True, brush=False)
    assert set(mates) < set(zone)  # the cluster mates (8 cm) and more
    others = [a for a in ps.apples if a != AID]
    assert set(zone) == {a for a in others if _gap(ps, AID, a) < cfg.brush_gap_m}
    assert any(_gap(ps, AID, a) >= cfg.brush_gap_m for a in others)  # some stay hard
    assert planner.soft_apples(None, True, True) == ()  # no target: no zone
    assert planner.checker(AID, brush=True).soft_apple_ids == zone


def test_an_apple_behind_its_neighbours_is_refused_without_the_last_resort(scene):
    _, _, _, ps = scene
    off = Planner(ps, PlannerConfig(brush_apples=False))
    res = _solve(off, PlanRequest("1002-17", Q_START, "apple", apple_id=AID, timeout_s=5.0))
    assert isinstance(res, PlanFailure) and res.error is PlanError.GOAL_IN_COLLISION, res


def test_the_last_resort_plans_it_brushing_only_apples_and_the_box_move_follows(scene):
    sc, _, _, ps = scene
    planner = Planner(ps)
    res = _solve(planner, PlanRequest("1002-17", Q_START, "apple", apple_id=AID, timeout_s=5.0))
    assert not isinstance(res, PlanFailure), res
    assert res.info["brush"] == 1.0 and res.info["tight_pass"] == 1.0
    assert [s.label for s in res.segments] == ["to_pregrasp", "approach", "retreat"]
    box = _solve(planner, PlanRequest("1002-17-box", res.segments[-1].positions_rad[-1], "box", apple_id=AID,
                                      timeout_s=5.0))
    assert not isinstance(box, PlanFailure), box
    hard, soft = twin_contacts(sc, [*res.segments, *box.segments])
    assert hard == []
    # what it brushes are apples (and leaves), and only apples of the zone besides the target
    zone = set(planner.soft_apples(AID, True, True))
    touched = {int(c.rsplit("apple_", 1)[1]) for c in soft if "~apple_" in c}
    assert touched <= zone | {AID}


def test_an_apple_planned_without_the_last_resort_keeps_its_plan(scene):
    _, _, _, ps = scene
    on, off = Planner(ps), Planner(ps, PlannerConfig(brush_apples=False))
    for aid in sorted(ps.apples):
        a = _solve(off, PlanRequest(f"1002-{aid}", Q_START, "apple", apple_id=aid, timeout_s=5.0))
        if isinstance(a, PlanFailure) or a.info.get("ompl"):  # (OMPL draws from one stream per process)
            continue
        b = _solve(on, PlanRequest(f"1002-{aid}", Q_START, "apple", apple_id=aid, timeout_s=5.0))
        assert not isinstance(b, PlanFailure) and "brush" not in b.info
        for sa, sb in zip(a.segments, b.segments, strict=True):
            np.testing.assert_array_equal(sa.positions_rad, sb.positions_rad)
        return
    pytest.fail("no apple of seed 1002 was planned without OMPL")


def test_no_wider_zone_no_retry(scene):
    _, _, _, ps = scene
    same = Planner(ps, dataclasses.replace(PlannerConfig(), brush_gap_m=PlannerConfig().cluster_gap_m))
    assert same.soft_apples(AID, True, True) == same.soft_apples(AID, True, False)
    off = Planner(ps, PlannerConfig(brush_apples=False))
    req = PlanRequest("1002-17", Q_START, "apple", apple_id=AID, timeout_s=5.0)
    a, b = _solve(same, req), _solve(off, req)
    assert isinstance(a, PlanFailure) and isinstance(b, PlanFailure)
    assert (a.error, a.message) == (b.error, b.message)  # the same search, not run twice


@pytest.mark.parametrize("bad", [{"brush_gap_m": 0.05}, {"brush_gap_m": float("nan")}, {"brush_gap_m": -1.0}])
def test_brush_gap_is_checked(bad):
    with pytest.raises(ValueError, match="brush_gap_m"):
        PlannerConfig(**bad)


def test_the_last_resort_reaches_an_apple_under_a_neighbour_with_more_seeds(scene):
    """Apple 30 of the same scene, approached from below: its only free pre-grasps (the twin's approach,
    from the start's tool towards the apple) are on the other side of the shoulder, which the 3 fresh IK
    seeds per tilted axis of the usual search miss, and the upper wrist there meets apple 10 (23 cm from
    it, inside brush_gap_m)."""
    sc, _, _, ps = scene
    req = PlanRequest("1002-30", Q_START, "apple", apple_id=30, timeout_s=5.0)
    few = PlannerConfig(tight_random_seeds=3)
    res = _solve(Planner(ps, few), req)
    assert isinstance(res, PlanFailure) and res.error is PlanError.GOAL_IN_COLLISION, res
    planner = Planner(ps)
    res = _solve(planner, req)
    assert not isinstance(res, PlanFailure), res
    assert res.info["brush"] == 1.0
    box = _solve(planner, PlanRequest("1002-30-box", res.segments[-1].positions_rad[-1], "box", apple_id=30,
                                      timeout_s=5.0))
    assert not isinstance(box, PlanFailure), box
    hard, soft = twin_contacts(sc, [*res.segments, *box.segments])
    assert hard == []
    touched = {int(c.rsplit("apple_", 1)[1]) for c in soft if "~apple_" in c}
    assert 10 in planner.soft_apples(30, True, True)
    assert touched <= set(planner.soft_apples(30, True, True)) | {30}


def test_the_last_resort_reuses_the_tight_pass_ik_and_lines(scene, monkeypatch):
    """The pre-grasp candidates and approach lines do not depend on the checker: the last resort gets the
    tight pass's from the request's memo, so it solves no IK of its own and tracks no line twice."""
    from pomona.services.planner import core

    _, _, _, ps = scene
    calls: list[int] = []
    real = Planner._pregrasp_candidates

    def counted(self, *args, **kwargs):
        calls.append(1)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Planner, "_pregrasp_candidates", counted)
    lines: list[bytes] = []
    real_line = core.straight_line

    def counted_line(ik, q, pre, grasp, **kwargs):
        lines.append(q.tobytes() + grasp.approach_base.tobytes() + repr(kwargs).encode())
        return real_line(ik, q, pre, grasp, **kwargs)

    monkeypatch.setattr(core, "straight_line", counted_line)
    req = PlanRequest("1002-17", Q_START, "apple", apple_id=AID, timeout_s=5.0)
    assert isinstance(_solve(Planner(ps, PlannerConfig(brush_apples=False)), req), PlanFailure)
    n_calls = len(calls)
    calls.clear()
    lines.clear()
    res = _solve(Planner(ps), req)
    assert not isinstance(res, PlanFailure) and res.info["brush"] == 1.0
    assert len(calls) == n_calls > 0  # the usual search's and the tight pass's, none more
    assert lines and len(set(lines)) == len(lines)  # every line tracked once in the request
