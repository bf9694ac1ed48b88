"""The zenoh shell of ``pomona viz``: subscribe to the robot's keys, log to a Rerun recording.

Frames, labels, clouds, apples and the joint state keep only their newest sample
(:class:`~pomona.common.transport.Latest`, a ring of one): a 30 Hz camera never queues up
behind a slow viewer. Trajectory segments, FSM transitions and attempt records are all
kept (a FIFO each), since every one of them matters. A single thread (:class:`Periodic`,
``--rate-hz``) converts what changed with :mod:`pomona.viz.convert` and logs it, so the
zenoh callbacks never touch Rerun.
"""

from __future__ import annotations

import argparse
import logging
import queue
from collections.abc import Callable
from functools import partial
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import zenoh

from pomona.common import frames
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    AppleList,
    FsmState,
    HarvestAttempt,
    JointState,
    JointTrajectory,
    LabeledPointCloud,
    LabelImage,
    PixelClass,
    RgbdFrame,
)
from pomona.common.robot import Gen3Lite
from pomona.common.service import Periodic, ServiceContext, run_service, service_parser
from pomona.common.transport import Latest, subscribe

from . import convert

log = logging.getLogger("pomona.viz")

APP_ID = "pomona"
# The planner's defaults (services/planner/service.py): base_link in world.
DEFAULT_BASE_XYZ_M = (0.0, 0.0, 0.60)
DEFAULT_BASE_YAW_RAD = float(np.pi / 2)


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("viz", "dashboard bridge: subscribe to the robot's keys and show them in Rerun")
    p.add_argument("--serve", action="store_true",
                   help="serve Rerun's web viewer locally and print its URL (default when --save is not given)")
    p.add_argument("--save", metavar="FILE.rrd", default=None, help="write the recording to this .rrd file")
    p.add_argument("--web-port", type=int, default=9090, help="--serve: HTTP port of the web viewer")
    p.add_argument("--grpc-port", type=int, default=9876, help="--serve: port of Rerun's gRPC data server")
    p.add_argument("--bind", default="127.0.0.1",
                   help="--serve: address of the gRPC data server (0.0.0.0 to let other hosts connect)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="how often new data is logged")
    p.add_argument("--base-xyz", type=float, nargs=3, default=DEFAULT_BASE_XYZ_M, metavar=("X", "Y", "Z"),
                   help="base_link origin in world (m), as given to the planner")
    p.add_argument("--base-yaw", type=float, default=DEFAULT_BASE_YAW_RAD, help="base_link yaw about world z (rad)")
    return p


def viewer_url(web_port: int, grpc_uri: str) -> str:
    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_uri, safe='')}"


class Bridge:
    """Holds the subscriptions and turns what arrived into Rerun log calls (on one thread)."""

    def __init__(self, session: zenoh.Session, ks: KeySpace, rec: rr.RecordingStream,
                 T_world_base: np.ndarray) -> None:
        self.rec = rec
        self.T_world_base = T_world_base
        self.model = Gen3Lite()  # used on the logging thread only (not thread-safe)
        self.logged: dict[str, int] = {}
        self.errors = 0
        self._seen: dict[str, int] = {}
        self._image_hw: tuple[int, int] | None = None
        self._T_world_camera: np.ndarray | None = None
        self.frame = Latest(session, ks.camera_frame, RgbdFrame)
        self.labels = Latest(session, ks.perception_labels, LabelImage)
        self.apples = Latest(session, ks.perception_apples, AppleList)
        self.joints = Latest(session, ks.arm_joint_state, JointState)
        self.clouds = {c.name.lower(): Latest(session, ks.perception_cloud(c), LabeledPointCloud) for c in PixelClass}
        self.fsm = Latest(session, ks.orchestrator_state, FsmState, initial_timeout_s=0.3)
        self._fifo: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._subs = [
            subscribe(session, ks.planner_trajectory, JointTrajectory, lambda m: self._fifo.put(("trajectory", m))),
            subscribe(session, ks.orchestrator_state, FsmState, lambda m: self._fifo.put(("fsm", m))),
            subscribe(session, ks.orchestrator_attempt, HarvestAttempt, lambda m: self._fifo.put(("attempt", m))),
        ]
        for item in (convert.world_axes(), convert.annotation_context()):
            self._log(item, None)
        first = self.fsm.get()
        if first is not None:  # a late joiner: the latched state
            self._emit("fsm", first.stamp_ns, lambda: convert.fsm_items(first))

    # ------------------------------------------------------------------ logging
    def _log(self, item: convert.LogItem, stamp_ns: int | None) -> None:
        if stamp_ns is not None and not item.static:
            self.rec.set_time("stamp", timestamp=np.datetime64(int(stamp_ns), "ns"))
        self.rec.log(item.path, item.archetype, static=item.static)
        self.logged[item.path] = self.logged.get(item.path, 0) + 1

    def _emit(self, what: str, stamp_ns: int, make: Callable[[], list[convert.LogItem]]) -> None:
        try:
            items = make()
        except convert.VizError as exc:  # a message we cannot show: say so, keep the rest going
            self.errors += 1
            log.warning("viz: cannot show %s: %s", what, exc)
            return
        for item in items:
            self._log(item, stamp_ns)

    def _fresh(self, name: str, latest: Latest) -> Any | None:
        n = latest.count
        if n == self._seen.get(name, 0):
            return None
        self._seen[name] = n
        return latest.get()

    def tick(self) -> None:
        """Log everything new since the last tick."""
        frame = self._fresh("frame", self.frame)
        if frame is not None:
            self._image_hw = tuple(frame.color.shape[:2])
            if frame.camera_pose_world is not None:
                self._T_world_camera = frames.pose_to_matrix(frame.camera_pose_world)
            self._emit("frame", frame.stamp_ns, lambda: convert.frame_items(frame))
        labels = self._fresh("labels", self.labels)
        if labels is not None:
            self._emit("labels", labels.stamp_ns, lambda: convert.labels_items(labels, self._image_hw))
        for name, latest in self.clouds.items():
            cloud = self._fresh(f"cloud/{name}", latest)
            if cloud is not None:
                self._emit(f"cloud {name}", cloud.stamp_ns,
                           partial(convert.cloud_items, cloud, name, self._T_world_camera))
        apples = self._fresh("apples", self.apples)
        if apples is not None:
            self._emit("apples", apples.stamp_ns, lambda: convert.apples_items(apples))
        joints = self._fresh("joints", self.joints)
        if joints is not None:
            self._emit("joint state", joints.stamp_ns,
                       lambda: convert.robot_items(joints, self.model, self.T_world_base))
        while True:
            try:
                kind, msg = self._fifo.get_nowait()
            except queue.Empty:
                break
            if kind == "trajectory":
                stamp = self._last_stamp()
                self._emit("trajectory", stamp, partial(convert.trajectory_items, msg, self.model, self.T_world_base))
            elif kind == "fsm":
                self._emit("fsm", msg.stamp_ns, partial(convert.fsm_items, msg))
            else:
                self._emit("attempt", msg.stamp_ns or self._last_stamp(), partial(convert.attempt_items, msg))

    def _last_stamp(self) -> int:
        """JointTrajectory has no stamp: use the newest joint-state or frame stamp we saw."""
        for latest in (self.joints, self.frame):
            msg = latest.get()
            if msg is not None:
                return int(msg.stamp_ns)
        return 0

    def undeclare(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for latest in (self.frame, self.labels, self.apples, self.joints, self.fsm, *self.clouds.values()):
            latest.undeclare()


def open_recording(args: argparse.Namespace) -> tuple[rr.RecordingStream, str | None]:
    """The recording stream with its sinks (file and/or served web viewer); returns the viewer URL."""
    rec = rr.RecordingStream(APP_ID)
    sinks: list[Any] = []
    if args.save:
        sinks.append(rr.FileSink(args.save))
    server = None
    if args.serve or not args.save:
        server = rr.GrpcServerSink(args.bind, args.grpc_port)
        sinks.append(server)
    rec.set_sinks(*sinks, default_blueprint=convert.default_blueprint())
    if server is None:
        return rec, None
    grpc_uri = server.uri
    rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=grpc_uri)
    return rec, viewer_url(args.web_port, grpc_uri)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()

    def build(ctx: ServiceContext) -> list[Any]:
        args = ctx.args
        if args.rate_hz <= 0:
            raise SystemExit("pomona viz: --rate-hz must be positive")
        rec, url = open_recording(args)
        T_world_base = convert.base_transform(tuple(args.base_xyz), args.base_yaw)
        bridge = Bridge(ctx.session, ctx.ks, rec, T_world_base)
        if url is not None:
            print(f"[viz] Rerun web viewer: {url}", flush=True)
        if args.save:
            print(f"[viz] recording to {args.save}", flush=True)

        def finish() -> None:
            bridge.tick()  # what arrived since the last tick
            rec.flush()
            rec.disconnect()
            print(f"[viz] logged {sum(bridge.logged.values())} items on {len(bridge.logged)} entities", flush=True)

        periodic = Periodic(1.0 / args.rate_hz, bridge.tick, name="viz-log")
        return [finish, bridge, periodic]  # released in reverse: stop the ticks, undeclare, then flush

    return run_service("viz", build, argv, parser=parser)
