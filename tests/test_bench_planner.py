"""The planner benchmark's summary: success on reachable apples, with and without the clearance test."""

from __future__ import annotations

from pomona.bench import planner as bench


def _rec(ok: bool, reachable: bool, roomy: bool | None, ms: float = 10.0) -> dict:
    r = {"seed": 1, "apple_id": 0, "ok": ok, "reachable": reachable, "plan_ms": ms, "apple_plan_ms": ms,
         "checks": 10, "check_s": 0.001}
    if roomy is not None:
        r["reachable_with_clearance"] = roomy
    if ok:
        r.update(trajectory_s=2.0, lower_bound_s=1.6, path_length_rad=1.0, gt_hard=[], gt_soft=[])
    return r


def test_success_is_counted_on_both_definitions_of_reachable():
    recs = [_rec(True, True, True), _rec(False, True, False), _rec(False, True, False),
            _rec(True, True, True), _rec(False, True, True), _rec(True, False, False)]
    s = bench.summarise(recs)
    assert s["reachable"] == 5 and s["success_rate_reachable"] == 2 / 5
    assert s["reachable_with_clearance"] == 3 and s["success_rate_reachable_with_clearance"] == 2 / 3
    assert s["clearance_m"] == bench.CLEARANCE_M


def test_runs_without_the_clearance_field_report_none():
    s = bench.summarise([_rec(True, True, None), _rec(False, True, None)])
    assert s["success_rate_reachable"] == 0.5
    assert s["success_rate_reachable_with_clearance"] is None and s["reachable_with_clearance"] == 0
