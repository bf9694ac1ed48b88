"""``pomona planner``: the motion-planner service.

* subscribes to ``ks.perception_cloud(cls)`` for every class (one LabeledPointCloud per class and update)
  and ``ks.perception_apples`` (AppleList); an apple list or cloud that pub/sub never delivered (put
  before this subscriber's route existed) is fetched from perception's latched publishers when a
  request needs it; a worker thread rebuilds the planning scene after each update and publishes a
  PlanningSceneSummary on ``ks.planner_scene``. ``--scene-memory accumulate`` (default) fuses the branch,
  wire and leaf clouds of the run's last updates in world (a cloud tagged with a new ``run_id`` starts an
  empty map); ``clear`` uses the newest update only (the thesis). Apples always come from the newest update;
* answers ``ks.planner_plan`` (PlanRequest -> PlanReply): segments [to_pregrasp, approach, retreat] for
  an apple, [to_box] for the box, [to_pose] / [to_goal] for a pose or joints; errors no_ik,
  start_in_collision, goal_in_collision, timeout, no_path, invalid_request, validation_failed;
  an undecodable request gets an ErrorReply (bad_request);
* publishes every returned segment on ``ks.planner_trajectory``; the scene summary is latched (a late
  joiner can fetch the last one);
* plans run on one worker thread (requests queue, up to 8; more are answered ``busy``);
* declares ``ks.health("planner")``; SIGTERM/SIGINT undeclares everything and closes the session.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import threading
import time
from dataclasses import replace

import numpy as np
from pomona.common.codec import MessageError
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    AppleList,
    JointTrajectory,
    LabeledPointCloud,
    PixelClass,
    PlanError,
    PlanningSceneSummary,
    PlanReply,
    PlanRequest,
)
from pomona.common.service import StallWatch, StopOnSignals, exit_watchdog
from pomona.common.transport import (
    LatchedPublisher,
    TransportConfig,
    TypedPublisher,
    declare_token,
    fetch_latest,
    open_session,
    serve,
    subscribe,
)
from pomona.services.planner.checker import CheckerConfig
from pomona.services.planner.core import PlanFailure, Planner, PlannerConfig, build_problem
from pomona.services.planner.scene import (
    SCENE_MEMORY_POLICIES,
    MemoryConfig,
    SceneConfig,
    SceneError,
    SceneMemory,
    base_pose,
    build_scene,
    cell_boxes,
)

log = logging.getLogger("pomona.planner")
APPLE_WAIT_S = 1.5  # how long a request may wait for the apple it names to reach the planning scene
APPLE_FETCH_S = 0.5  # ... of which this long for perception's latched apple list, if the apple is missing


class PlannerService:
    def __init__(self, session, ks: KeySpace, scene_config: SceneConfig, planner_config: PlannerConfig,
                 memory_config: MemoryConfig | None = None) -> None:
        self.session, self.ks = session, ks
        self.scene_config, self.planner_config = scene_config, planner_config
        self._lock = threading.Lock()
        self._memory = SceneMemory(memory_config)
        self._apples: AppleList | None = None
        self._dirty = threading.Event()
        self._builds = 0  # scenes built so far (a waiter can tell a newer one)
        self._stop = threading.Event()
        self.planner = Planner(build_scene(scene_config, [], None), planner_config)
        # the compiled loops (IK, free-space certificate) are loaded now, not in the first plan request's time
        log.info("compiled loops ready in %.2f s", self.planner.warm_up())
        self._plan_lock = threading.Lock()
        # a scene build, a checker preparation or a plan far past any request's timeout, or memory running
        # away, gets every thread's stack in the log (session 16: one planner grew to 20 GB and was killed)
        self._stall = StallWatch("planner", limit_s=30.0, rss_limit_mb=6144.0)
        self._scene_pub = LatchedPublisher(session, ks.planner_scene, PlanningSceneSummary)  # late joiners too
        self._traj_pub = TypedPublisher(session, ks.planner_trajectory, JointTrajectory)
        # one subscriber per class key: an empty cloud carries no class, its key does
        self._subs = [subscribe(session, ks.perception_cloud(cls), LabeledPointCloud,
                                functools.partial(self._on_cloud, int(cls))) for cls in PixelClass]
        self._subs.append(subscribe(session, ks.perception_apples, AppleList, self._on_apples))
        # plans take up to seconds: the handler runs on a worker thread, never on zenoh's
        self._queryable = serve(session, ks.planner_plan, PlanRequest, self.handle, threaded=True, max_pending=8)
        self._token = declare_token(session, ks.health("planner"))
        self._worker = threading.Thread(target=self._rebuild_loop, name="planner-scene", daemon=True)
        self._worker.start()

    def _on_cloud(self, cls: int, cloud: LabeledPointCloud) -> None:
        with self._lock:
            try:
                if not self._memory.add(cloud, cls):
                    log.info("cloud seq %d of an earlier run %r ignored", cloud.seq, cloud.run_id)
                    return
            except SceneError as exc:
                log.warning("cloud seq %d rejected: %s", cloud.seq, exc)
                return
        self._dirty.set()

    def _on_apples(self, apples: AppleList) -> None:
        with self._lock:
            self._apples = apples
        self._dirty.set()

    def _rebuild_loop(self) -> None:
        while not self._stop.is_set():
            if not self._dirty.wait(0.2):
                continue
            time.sleep(0.02)  # let the rest of one perception update arrive
            self._dirty.clear()
            t0 = time.perf_counter()
            with self._lock:
                clouds = self._memory.clouds()
                n_updates, run_id = self._memory.n_updates, self._memory.run_id
                apples = self._apples
            fuse_ms = (time.perf_counter() - t0) * 1e3
            try:
                with self._stall.busy(f"building scene of {n_updates} updates"):
                    scene = build_scene(self.scene_config, clouds, apples)
            except SceneError as exc:
                log.warning("scene update rejected: %s", exc)
                continue
            planner = Planner(scene, self.planner_config)
            with self._plan_lock:
                self.planner = planner
                self._builds += 1
            self._scene_pub.put(replace(scene.summary(), n_updates=n_updates, run_id=run_id,
                                        build_ms=scene.build_ms + fuse_ms))
            log.info("scene seq %d: %d hard voxels, %d leaf voxels, %d apples from %d updates of run %r, "
                     "built in %.1f ms (fusing %.1f ms)", scene.cloud_seq, scene.n_hard_voxels, scene.n_soft_voxels,
                     len(scene.apples), n_updates, run_id, scene.build_ms, fuse_ms)
            # build the per-apple checkers ahead of the queries, one apple at a time so queries interleave
            prep_ms = 0.0
            for aid in list(scene.apples):
                if self._stop.is_set() or self._dirty.is_set():
                    break
                with self._plan_lock:
                    if self.planner is not planner:
                        break
                    with self._stall.busy(f"preparing the checkers of apple {aid}"):
                        prep_ms += planner.prepare([aid])
            log.debug("scene seq %d: checkers prepared in %.0f ms", scene.cloud_seq, prep_ms)

    def _wait_for_apple(self, req: PlanRequest) -> None:
        """An apple named by a request may be in an apple list still in flight or in a scene still being
        built (the orchestrator hears perception's reply before the planner has its apple list): wait a
        little for it before the request is judged against the current scene."""
        if req.target_kind != "apple":
            return
        deadline = time.monotonic() + min(APPLE_WAIT_S, max(req.timeout_s, 0.0))
        fetch_s = min(APPLE_FETCH_S, max(req.timeout_s, 0.0))
        if req.apple_id not in self.planner.scene.apples:
            self._recover_apples(fetch_s)
        while req.apple_id not in self.planner.scene.apples and time.monotonic() < deadline:
            time.sleep(0.02)
        builds = self._builds
        if self._recover_clouds(fetch_s):  # the apple's update lacked a cloud: wait for a scene built with it
            while self._builds == builds and time.monotonic() < deadline:
                time.sleep(0.02)

    def _recover_clouds(self, timeout_s: float) -> bool:
        """Fetch from perception's latched publishers the clouds of the current apple list's update that
        never arrived (a put before this subscriber's route existed): planning without, say, that
        update's branch cloud would plan through those branches. True if one was recovered."""
        with self._lock:
            apples = self._apples
            missing = self._memory.missing_classes(apples.seq) if apples is not None else set()
        if apples is None or not missing:
            return False
        got = []
        for cls in sorted(missing):
            try:
                cloud = fetch_latest(self.session, self.ks.perception_cloud(PixelClass(cls)), LabeledPointCloud,
                                     timeout_s)
            except MessageError as exc:
                log.warning("perception's latched %s cloud does not decode: %s", PixelClass(cls).name, exc)
                continue
            if cloud is not None and cloud.seq == apples.seq:
                got.append((cls, cloud))
        for cls, cloud in got:
            log.info("%s cloud of update seq %d recovered from perception's latched value",
                     PixelClass(cls).name.lower(), cloud.seq)
            self._on_cloud(cls, cloud)
        return bool(got)

    def _recover_apples(self, timeout_s: float) -> None:
        """Ask perception's latched apple list for its last value: a list published before this
        subscriber's route existed (a restart, a slow start on a loaded host) never arrives by pub/sub,
        and every apple of that update would be refused as not in the scene."""
        try:
            latest = fetch_latest(self.session, self.ks.perception_apples, AppleList, timeout_s)
        except MessageError as exc:
            log.warning("perception's latched apple list does not decode: %s", exc)
            return
        if latest is None:
            return
        with self._lock:
            newer = self._apples is None or (latest.seq, latest.stamp_ns) > (self._apples.seq, self._apples.stamp_ns)
        if newer:
            log.info("apple list seq %d recovered from perception's latched value", latest.seq)
            self._on_apples(latest)

    def handle(self, req: PlanRequest) -> PlanReply:
        t0 = time.perf_counter()
        self._wait_for_apple(req)
        with self._plan_lock:
            planner = self.planner
            try:
                with self._stall.busy(f"planning {req.request_id} ({req.target_kind} {req.apple_id})"):
                    problem = build_problem(req, planner.scene, self.planner_config)
                    res = planner.solve(problem)
            except PlanFailure as exc:
                log.info("plan %s failed: %s", req.request_id, exc)
                return PlanReply(req.request_id, False, exc.error, exc.message,
                                 planning_time_ms=(time.perf_counter() - t0) * 1e3)
            except ValueError as exc:  # e.g. a malformed pose quaternion
                return PlanReply(req.request_id, False, PlanError.INVALID_REQUEST, str(exc),
                                 planning_time_ms=(time.perf_counter() - t0) * 1e3)
        brushed = (f"; last resort: the apples within {self.planner_config.brush_gap_m * 100:.0f} cm soft"
                   if res.info.get("brush") else "")
        if req.target_kind == "apple":
            log.info("plan %s: apple %s, %.2f s of motion, leaf cost %d on the approach line, %d in all%s",
                     req.request_id, req.apple_id, sum(s.duration_s for s in res.segments),
                     int(res.info.get("leaf_cost_approach", 0)), int(res.info.get("leaf_cost", 0)), brushed)
        elif brushed:
            log.info("plan %s (%s)%s", req.request_id, req.target_kind, brushed)
        for seg in res.segments:
            self._traj_pub.put(seg)
        return PlanReply(req.request_id, True, PlanError.NONE, "", res.segments,
                         (time.perf_counter() - t0) * 1e3, res.timings_ms)

    def close(self) -> None:
        self._stop.set()
        self._worker.join(timeout=2.0)
        self._stall.close()
        for s in self._subs:
            s.undeclare()
        for obj in (self._queryable, self._token, self._scene_pub, self._traj_pub):
            obj.undeclare()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona planner", description=__doc__.split("\n\n")[0])
    p.add_argument("--robot-id", default=os.environ.get("POMONA_ROBOT_ID", "default"))
    p.add_argument("--config", help="zenoh JSON5 config file (else POMONA_ZENOH_* environment variables)")
    p.add_argument("--base-xyz", type=float, nargs=3, default=(0.0, 0.0, 0.75), metavar=("X", "Y", "Z"),
                   help="base_link position in world (m); default: the twin's generated station")
    p.add_argument("--base-yaw", type=float, default=float(np.pi / 2), help="base_link yaw about world z (rad)")
    p.add_argument("--box-xyz", type=float, nargs=3, default=(0.35, 0.0, 0.76), metavar=("X", "Y", "Z"),
                   help="centre of the collection box's floor in world (m); default: the generated station")
    p.add_argument("--platform-centre-xy", type=float, nargs=2, default=(0.10, -0.15), metavar=("X", "Y"),
                   help="centre of the platform under the base in world (m); default: the generated station")
    p.add_argument("--platform-half", type=float, nargs=2, default=(0.42, 0.40), metavar=("HX", "HY"),
                   help="half sizes of the platform in world x and y (m); default: the generated station")
    p.add_argument("--resolution", type=float, default=0.01, help="hard voxel size (m)")
    p.add_argument("--max-range", type=float, default=1.1, help="drop points farther than this from the base (m)")
    p.add_argument("--scene-memory", choices=SCENE_MEMORY_POLICIES, default="accumulate",
                   help="accumulate: fuse the branch/wire/leaf clouds of a run's scene updates in world; "
                   "clear: rebuild from the newest update only (the thesis)")
    p.add_argument("--memory-max-updates", type=int, default=MemoryConfig.max_updates,
                   help="scene updates kept in the fused map (older ones are forgotten)")
    p.add_argument("--memory-max-age-s", type=float, default=MemoryConfig.max_age_s,
                   help="forget updates stamped this long before the newest (s)")
    p.add_argument("--pad-m", type=float, default=CheckerConfig.pad_m,
                   help="security margin of every robot-obstacle check (m)")
    p.add_argument("--line-pad-m", type=float, default=PlannerConfig.line_pad_m,
                   help="margin of the second, denser check of an approach/retreat line the padded check refused "
                   "(m; set it to --pad-m to turn that second chance off)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s planner %(levelname)s %(message)s")
    ks = KeySpace(args.robot_id)
    cfg = TransportConfig.from_env(base=TransportConfig(config_file=args.config) if args.config else None)
    bz = args.base_xyz[2]
    scene_config = SceneConfig(resolution_m=args.resolution, max_range_m=args.max_range,
                               base_pose_world=base_pose(tuple(args.base_xyz), args.base_yaw),
                               crop_below_base_m=bz - 0.02,
                               static_boxes=cell_boxes(bz, platform_centre_xy_m=tuple(args.platform_centre_xy),
                                                       platform_half_m=tuple(args.platform_half),
                                                       box_centre_m=tuple(args.box_xyz)),
                               box_drop_world_m=(args.box_xyz[0], args.box_xyz[1], args.box_xyz[2] + 0.25))
    try:
        memory_config = MemoryConfig(policy=args.scene_memory, max_updates=args.memory_max_updates,
                                     max_age_s=args.memory_max_age_s)
    except ValueError as exc:
        raise SystemExit(f"pomona planner: {exc}") from None
    if not (0 < args.line_pad_m <= args.pad_m):
        raise SystemExit(f"pomona planner: --line-pad-m must be in (0, --pad-m = {args.pad_m}], got {args.line_pad_m}")
    planner_config = PlannerConfig(line_pad_m=args.line_pad_m,
                                   checker=CheckerConfig(pad_m=args.pad_m, self_pad_m=args.pad_m))
    session = open_session(cfg)
    stop = threading.Event()
    signals = StopOnSignals(stop, "planner").install()  # not Event.set() in the handler (see there)
    service = PlannerService(session, ks, scene_config, planner_config, memory_config)
    log.info("answering %s", ks.planner_plan)
    try:
        while not stop.is_set():
            stop.wait(0.2)
    finally:
        with exit_watchdog("planner", 8.0):  # the worker gets 2 s to finish a plan
            service.close()
            session.close()
        signals.restore()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
