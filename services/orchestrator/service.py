"""``pomona orchestrator``: the harvest state machine as a service.

Waits for camera, perception, planner and arm (liveliness), then harvests until no apple is
left, printing one line per state change and a summary. Records go to ``--records`` (JSONL).
Answers ``ks.orchestrator_command`` (start | pause | resume | stop); the state is latched on
``ks.orchestrator_state``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time

from pomona.common.keys import KeySpace
from pomona.common.messages import FsmState, HarvestAttempt
from pomona.common.service import StopOnSignals, exit_watchdog
from pomona.common.transport import open_session

from . import fsm
from .runner import REQUIRED_SERVICES, Runner, RunnerConfig, Timeouts

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona orchestrator", description=__doc__.splitlines()[0])
    p.add_argument("--robot-id", default=os.environ.get("POMONA_ROBOT_ID", "default"))
    p.add_argument("--perceive", choices=fsm.PERCEIVE_POLICIES, default="batch",
                   help="batch: pick every queued apple per scene update (the thesis); every_pick: re-perceive")
    p.add_argument("--order", choices=fsm.ORDER_POLICIES, default="nearest")
    p.add_argument("--max-failures", type=int, default=2, help="failed tries before an apple is skipped")
    p.add_argument("--retry-refusals", action="store_true",
                   help="retry permanent planner refusals (no_ik, goal_in_collision, ...) like any failure, "
                   "--max-failures times (the earlier rule); default: skip such an apple at once")
    p.add_argument("--max-step-retries", type=int, default=2)
    p.add_argument("--max-scene-updates", type=int, default=40)
    p.add_argument("--records", default=None, help="JSONL file of harvest attempts")
    p.add_argument("--judge", action="store_true",
                   help="sim only: add the twin's ground truth to the records (judge data, never used to decide)")
    p.add_argument("--home-joints", default=None, help="6 comma-separated rad; default: where the arm is at start")
    p.add_argument("--views", type=int, default=len(DEFAULT_VIEW_OFFSETS_RAD),
                   help=f"observation poses to look from, 1 = the start pose only (the thesis); at most "
                   f"{len(DEFAULT_VIEW_OFFSETS_RAD)} built in")
    p.add_argument("--view-offsets", default=None,
                   help="explicit observation poses as joint offsets from the start pose: 'a,b,c,d,e,f;...' (rad)")
    p.add_argument("--survey", action=argparse.BooleanOptionalAction, default=True,
                   help="look from every view before the first pick, then harvest from view 0, so that (with the "
                   "planner's --scene-memory accumulate) even the first picks are planned in the map of all views "
                   "(default on; --no-survey picks what view 0 shows first, then moves on)")
    p.add_argument("--speed-scale", type=float, default=0.8)
    p.add_argument("--planner", default="RRTConnect")
    p.add_argument("--plan-timeout-s", type=float, default=2.0)
    p.add_argument("--scene-timeout-s", type=float, default=60.0)
    p.add_argument("--wait-services-s", type=float, default=120.0)
    p.add_argument("--require", default=",".join(REQUIRED_SERVICES))
    p.add_argument("--no-autostart", action="store_true", help="wait for a start command")
    p.add_argument("--base-xyz", default="0,0,0", help="base_link origin in world (for the reachability order)")
    p.add_argument("--summary", default=None, help="write the run's summary (JSON) to this file")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--log-level", default="WARNING")
    return p


# Observation poses as joint offsets from the start pose (rad), in the order they are visited.
# Chosen greedily by `pomona bench views` on held-out twin seeds that the harvest benchmark does not
# use (see docs/ARM.md): each next view adds the most reachable apples seen (>= 200 px) that the
# earlier views do not show. All but the start pose and the base pan are camera poses solved by IK
# (bench/views.py: CAMERA_TARGETS). The first four were chosen on seeds 1090-1097; the last two were
# added from `pomona bench views --seeds 1090-1105` (2026-12-17). Reachable apples seen on those 16
# seeds (141): start pose 37, +view 2: 102, +view 3: 118, +view 4: 122, +view 5: 129, +view 6: 132.
# The views before session 5 (start, wrist roll joint_4 +0.4, base pan joint_1 -0.6, wrist pitch
# joint_5 -0.4) showed 38 of the 67 reachable apples of seeds 1090-1097 (the first four now: 62).
DEFAULT_VIEW_OFFSETS_RAD: tuple[tuple[float, ...], ...] = (
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # the thesis's start pose
    (-1.18, -0.21, -1.22, 1.52, 0.8, -0.74),  # camera at (0, -0.05, 1.35) m, 35 deg down, at the row
    (-0.77, -0.05, -0.95, 1.63, 0.43, -0.74),  # the same point, 20 deg down, 30 deg to -x
    (-0.6, 0.0, 0.0, 0.0, 0.0, 0.0),  # base pan (joint_1 -0.6)
    (-1.58, -0.21, -1.23, 1.4, 0.81, -0.74),  # camera at (0, -0.05, 1.35) m, 35 deg down, 30 deg to +x
    (0.34, 0.05, -0.26, 1.02, 0.66, 0.04),  # camera at (0, 0.10, 1.15) m, 50 deg down, 30 deg to -x
    (0.0, 0.0, 0.0, -0.3, -0.5, 0.0),  # camera at (-0.05, 0.10, 1.29) m, 37 deg UP: the canopy front above the arm
)


def parse_view_offsets(text: str) -> tuple[tuple[float, ...], ...]:
    views = []
    for part in text.split(";"):
        vals = tuple(float(x) for x in part.split(",") if x.strip())
        if len(vals) != 6:
            raise SystemExit(f"--view-offsets: each view needs 6 values, got {part!r}")
        views.append(vals)
    return tuple(views)


def config_from_args(args: argparse.Namespace) -> RunnerConfig:
    home = None if args.home_joints is None else tuple(float(x) for x in args.home_joints.split(","))
    if home is not None and len(home) != 6:
        raise SystemExit(f"--home-joints needs 6 values, got {len(home)}")
    base = tuple(float(x) for x in args.base_xyz.split(","))
    if len(base) != 3:
        raise SystemExit(f"--base-xyz needs 3 values, got {len(base)}")
    if args.view_offsets:
        views = parse_view_offsets(args.view_offsets)
    else:
        if not 1 <= args.views <= len(DEFAULT_VIEW_OFFSETS_RAD):
            raise SystemExit(f"--views must be in 1..{len(DEFAULT_VIEW_OFFSETS_RAD)}, got {args.views}")
        views = DEFAULT_VIEW_OFFSETS_RAD[:args.views]
    try:
        fcfg = fsm.FsmConfig(n_views=len(views), perceive=args.perceive, order=args.order,
                             max_failures_per_apple=args.max_failures, skip_permanent_refusals=not args.retry_refusals,
                             survey=args.survey, max_step_retries=args.max_step_retries,
                             max_scene_updates=args.max_scene_updates, base_position_m=(base[0], base[1], base[2]))
    except ValueError as exc:
        raise SystemExit(f"pomona orchestrator: {exc}") from None
    return RunnerConfig(fsm=fcfg, timeouts=Timeouts(scene_s=args.scene_timeout_s), records_path=args.records,
                        judge=args.judge, home_rad=home, view_offsets_rad=views, speed_scale=args.speed_scale, planner=args.planner,
                        plan_timeout_s=args.plan_timeout_s, wait_services_s=args.wait_services_s,
                        required=tuple(s for s in args.require.split(",") if s), autostart=not args.no_autostart)


class LivePrinter:
    """One line per state change and per attempt, with the time since the start."""

    def __init__(self, out=sys.stdout) -> None:
        self.out = out
        self.t0 = time.monotonic()
        self._last = ""

    def state(self, s: FsmState) -> None:
        key = s.state + (s.detail if s.state in ("IDLE", "WAIT_SERVICES") else "")
        if key == self._last:
            return
        self._last = key
        apple = f" apple {s.apple_id}" if s.apple_id is not None else ""
        detail = f"  ({s.detail})" if s.detail else ""
        print(f"[{time.monotonic() - self.t0:7.2f} s] {s.state:<17}{apple}  placed {s.placed}/{s.attempts}"
              f"{detail}", file=self.out, flush=True)

    def attempt(self, a: HarvestAttempt) -> None:
        err = f", position error {1e3 * a.position_error_m:.1f} mm" if a.position_error_m is not None else ""
        print(f"           attempt {a.attempt_id}: apple {a.apple_id} {a.outcome.upper()}  motion "
              f"{a.motion_time_s:.2f} s (robot {a.robot_time_s:.2f} s + planning {a.plan_time_s:.2f} s), "
              f"hard contacts {a.hard_contacts}, soft {a.soft_contacts}{err}"
              + (f"  [{a.message}]" if a.message else ""), file=self.out, flush=True)


def summarize(runner: Runner) -> dict:
    atts = runner.attempts
    placed = [a for a in atts if a.placed]
    motion = [a.motion_time_s for a in placed]
    return {"final_state": runner.machine.phase.value, "detail": runner.machine.detail, "run_id": runner.run_id,
            "attempts": len(atts),
            "placed": len(placed), "skipped": sum(a.outcome == "skipped" for a in atts),
            "hard_collisions": sum(a.hard_contacts > 0 for a in atts),
            "mean_motion_time_s": sum(motion) / len(motion) if motion else None,
            "scene_updates": runner.machine.scene_updates, "stats": runner.stats.as_dict()}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s orchestrator %(levelname)s %(message)s")
    cfg = config_from_args(args)
    ks = KeySpace(args.robot_id)
    stop = threading.Event()
    signals = StopOnSignals(stop, "orchestrator").install()  # not Event.set() in the handler (see there)
    printer = LivePrinter()
    session = open_session()
    runner = Runner(session, ks, cfg, on_transition=None if args.quiet else printer.state,
                    on_attempt=None if args.quiet else printer.attempt)
    try:
        runner.start()
        m = runner.run(stop)
        summary = summarize(runner)
        print("summary: " + json.dumps({k: v for k, v in summary.items() if k != "stats"}), flush=True)
        if args.summary:
            with open(args.summary, "w", encoding="utf-8") as fh:
                json.dump(summary, fh, indent=1)
    finally:
        with exit_watchdog("orchestrator", 10.0):
            runner.close()
            session.close()
            left = runner.join_threads(3.0)
        signals.restore()
    rc = 0 if m.phase == fsm.Phase.DONE else 1
    if left:  # a thread still in zenoh would abort the interpreter's shutdown: leave without one
        log.warning("threads still running after the session closed: %s; exiting without the interpreter's "
                    "shutdown", ", ".join(left))
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc
