"""Harvest attempt records: one :class:`HarvestAttempt` per try, written as JSON lines.

In sim, the twin's ground truth (``ks.sim_ground_truth``) is the judge: the true centre of the
apple that was tried (the true apple nearest to the estimate, in the tree as it was at the scene
update) and whether that apple ended in the box. Such fields are *judge data*, marked by
``truth_source = "sim_ground_truth"``; the robot itself never reads them. Without a twin they
stay empty (``truth_source = ""``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pomona.common.messages import Contact, HarvestAttempt, SimApple, SimGroundTruth

from .fsm import RecordAttempt

TRUTH_SOURCE = "sim_ground_truth"


@dataclass(frozen=True)
class Judgement:
    """The twin's verdict on one try (judge data)."""

    true_centre_world_m: np.ndarray
    true_apple_id: int
    in_box: bool
    reachable: bool


def match_truth(estimate_world_m: tuple[float, float, float] | np.ndarray, truths: list[SimApple],
                max_distance_m: float = 0.08) -> SimApple | None:
    """The true apple nearest to an estimated centre, if within ``max_distance_m``."""
    est = np.asarray(estimate_world_m, dtype=float)
    best, best_d = None, max_distance_m
    for a in truths:
        d = float(np.linalg.norm(np.asarray(a.centre_world_m) - est))
        if d <= best_d:
            best, best_d = a, d
    return best


def judge(rec: RecordAttempt, at_scene_update: SimGroundTruth | None, now: SimGroundTruth | None) -> Judgement | None:
    """Compare a try with the twin's truth: the tree at the scene update and the world after the try."""
    if at_scene_update is None:
        return None
    tree = [a for a in at_scene_update.apples if not a.picked and not a.in_box]
    hit = match_truth(rec.apple.centre_world_m, tree)
    if hit is None:
        return None
    in_box = False
    if now is not None:
        in_box = any(a.apple_id == hit.apple_id and a.in_box for a in now.apples)
    return Judgement(np.asarray(hit.centre_world_m, dtype=float), hit.apple_id, in_box, hit.reachable)


def build_attempt(rec: RecordAttempt, *, scene_id: str, contacts: list[Contact],
                  judgement: Judgement | None, stamp_ns: int | None = None) -> HarvestAttempt:
    """The wire record of one try, from the state machine's record and (in sim) the judge."""
    est = np.asarray(rec.apple.centre_world_m, dtype=float)
    stages: dict[str, float] = {}
    for stage, seconds in rec.wall_s:
        stages[f"{stage}.wall_s"] = stages.get(f"{stage}.wall_s", 0.0) + seconds
    for stage, seconds in rec.robot_s:
        stages[f"{stage}.robot_s"] = stages.get(f"{stage}.robot_s", 0.0) + seconds
    outcome = rec.outcome
    true_c, err, in_box, source = None, None, None, ""
    if judgement is not None:
        true_c = judgement.true_centre_world_m
        err = float(np.linalg.norm(est - true_c))
        in_box = judgement.in_box
        source = TRUTH_SOURCE
        if outcome == "placed" and not in_box:
            outcome = "dropped"  # the robot let go over the box, the twin did not see the apple land in it
    return HarvestAttempt(
        attempt_id=rec.attempt_id, apple_id=rec.apple.apple_id, scene_id=scene_id, outcome=outcome,
        stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns, retries=rec.retries, stage_times_s=stages,
        plan_time_s=rec.plan_time_s, motion_time_s=rec.motion_time_s, grasp_success=rec.grasp_success,
        placed=rec.placed if in_box is None else bool(rec.placed and in_box), contacts=list(contacts),
        estimated_centre_world_m=est, true_centre_world_m=true_c, position_error_m=err, message=rec.message,
        robot_time_s=rec.robot_time_s, wall_time_s=rec.wall_time_s, hard_contacts=rec.hard_contacts,
        soft_contacts=rec.soft_contacts, scene_update_ms=rec.scene_update_ms, truth_source=source, in_box=in_box,
        true_apple_id=None if judgement is None else judgement.true_apple_id)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return [float(x) for x in v.tolist()]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):  # every field: a new one reaches the records too
        return {f.name: _jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def attempt_to_dict(a: HarvestAttempt) -> dict[str, Any]:
    out: dict[str, Any] = _jsonable(a)
    return out


class AttemptLog:
    """Appends one JSON line per attempt (flushed at once, so a crash loses nothing written)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._fh = self.path.open("a", encoding="utf-8")

    def write(self, a: HarvestAttempt) -> None:
        line = json.dumps(attempt_to_dict(a), sort_keys=True)
        with self._lock:
            self._fh.write(line + "\n")
            self._fh.flush()

    def close(self) -> None:
        with self._lock:
            self._fh.close()


def read_attempts(path: str | Path) -> list[dict[str, Any]]:
    out = []
    with Path(path).open(encoding="utf-8") as fh:
        for i, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{i}: not a JSON attempt record ({exc})") from None
    return out
