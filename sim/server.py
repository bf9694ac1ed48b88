"""``pomona sim``: the twin as its own process, answering on the ``@sim`` keys.

One world, one truth: a single thread owns the MuJoCo world (and its GL context); every
query is handed to it in arrival order, so the camera's and the arm's sim drivers see the
same arm pose, gripper, apples and wind. Queryables (schemas in ``common/messages.py``):

==========================  ============================================  ==================
key                         request                                       reply
==========================  ============================================  ==================
``ks.sim_render``           ``SimRequest(action="render", with_labels)``  ``SimRenderReply``
``ks.sim_execute``          ``SimExecuteRequest(trajectory, time_factor)``  ``SimExecuteReply``
``ks.sim_gripper``          ``SimGripperRequest(action, width_m)``        ``SimGripperReply``
``ks.sim_state``            ``SimRequest(action="state")``                ``SimState``
``ks.sim_ground_truth``     ``SimRequest(action="ground_truth")``         ``SimGroundTruth``
``ks.sim_reset``            ``SimRequest(action="reset", seed|scene_json)``  ``SimGroundTruth``
==========================  ============================================  ==================

A bad request gets an ``ErrorReply`` (``bad_request``) naming what was expected; the
twin keeps serving. A refused trajectory (wrong joints, outside the limits, not starting
at the current joints) is a ``SimExecuteReply`` with ``success=False`` and the reason.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import logging
import sys
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    RgbdFrame,
    SimExecuteReply,
    SimExecuteRequest,
    SimGripperReply,
    SimGripperRequest,
    SimGroundTruth,
    SimRenderReply,
    SimRequest,
    SimState,
)
from pomona.common.service import run_service, service_parser
from pomona.common.transport import ServiceError, serve

from . import judge
from .generate import generate_scene
from .noise import apply_depth_model
from .reachability import ReachabilityChecker
from .render import CameraRenderer, intrinsics_for
from .scene import Scene, SceneError, from_json, load_scene
from .world import World

log = logging.getLogger("pomona.sim")
T = TypeVar("T")
FRAME_ID = "camera_color_optical_frame"


class Twin:
    """The world plus its renderer and the frame counter; call only from the world thread."""

    def __init__(self, scene: Scene, *, reachability: bool = True) -> None:
        self.reachability = reachability
        self.renderer: CameraRenderer | None = None
        self._load(scene)

    def _load(self, scene: Scene) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.world = World(scene)
        if self.reachability:
            t0 = time.perf_counter()
            reach = ReachabilityChecker(self.world).check_all()
            self.world.reachable = {k: r.reachable for k, r in reach.items()}
            n = sum(self.world.reachable.values())
            log.info("scene %s: %d apples, %d reachable (%.1f s)", scene.scene_id, len(reach), n,
                     time.perf_counter() - t0)
        self.seq = 0
        s = scene.sensor
        self.intrinsics = intrinsics_for(s.width, s.height, s.fy_px)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    # handlers -----------------------------------------------------------------
    def render(self, req: SimRequest) -> SimRenderReply:
        _check_action(req, "render")
        w = self.world
        if self.renderer is None:
            self.renderer = CameraRenderer(w.built, self.intrinsics.width, self.intrinsics.height)
        w.apply_wind(w.sim_time_s)
        w.sync_for_render()
        out = self.renderer.render(w.data, labels=req.with_labels)
        seed = w.scene.seed if w.scene.seed >= 0 else 0
        rng = np.random.default_rng([seed, self.seq, 4242])
        depth = apply_depth_model(out.depth_m, w.scene.sensor, rng)
        frame = RgbdFrame(stamp_ns=time.time_ns(), seq=self.seq, frame_id=FRAME_ID, color=out.color, depth=depth,
                          depth_scale_m=0.001, intrinsics=self.intrinsics, camera_pose_world=w.camera_pose_world(),
                          source="sim")
        self.seq += 1
        return SimRenderReply(frame=frame, sim_time_s=w.sim_time_s, class_id=out.class_id, instance_id=out.instance_id)

    def execute(self, req: SimExecuteRequest) -> SimExecuteReply:
        if req.time_factor < 0:
            raise ServiceError(f"time_factor must be >= 0, got {req.time_factor}")
        j = judge.execute(self.world, req.trajectory, time_factor=req.time_factor)
        return SimExecuteReply(success=j.success, message=j.message, contacts=j.contacts,
                               final_joints_rad=j.final_joints_rad, sim_duration_s=j.sim_duration_s)

    def gripper(self, req: SimGripperRequest) -> SimGripperReply:
        if req.action == "close":
            g = self.world.close_gripper(req.width_m)
        elif req.action == "open":
            g = self.world.open_gripper(req.width_m)
        else:
            raise ServiceError(f"action must be 'open' or 'close', got {req.action!r}")
        if not g.success:
            raise ServiceError(g.message)
        return SimGripperReply(success=g.success, message=g.message, width_m=g.width_m,
                               grasped_apple_id=g.grasped_apple_id)

    def state(self, req: SimRequest) -> SimState:
        _check_action(req, "state")
        return self.world.state()

    def ground_truth(self, req: SimRequest) -> SimGroundTruth:
        _check_action(req, "ground_truth")
        return self.world.ground_truth()

    def reset(self, req: SimRequest) -> SimGroundTruth:
        _check_action(req, "reset")
        if req.seed is not None and req.scene_json is not None:
            raise ServiceError("reset takes seed or scene_json, not both")
        if req.scene_json is not None:
            try:
                scene = from_json(req.scene_json)
            except SceneError as exc:
                raise ServiceError(f"scene_json: {exc}") from None
        elif req.seed is not None:
            if req.seed < 0:
                raise ServiceError(f"seed must be >= 0, got {req.seed}")
            scene = generate_scene(req.seed)
        else:
            scene = self.world.scene  # same scene, fresh state
        self._load(scene)
        return self.world.ground_truth()


def _check_action(req: SimRequest, action: str) -> None:
    if req.action not in ("", action):
        raise ServiceError(f"action must be {action!r} on this key, got {req.action!r}")


class WorldThread:
    """A single thread that owns the Twin; ``call(fn, req)`` runs ``fn(req)`` there and waits."""

    def __init__(self, make: Callable[[], Twin]) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="world")
        self.twin: Twin = self._pool.submit(make).result()

    def call(self, fn: Callable[[T], object], req: T):
        return self._pool.submit(fn, req).result()

    def handler(self, method_name: str) -> Callable:
        def h(req):
            return self.call(getattr(self.twin, method_name), req)
        return h

    def close(self) -> None:
        self._pool.submit(self.twin.close).result()
        self._pool.shutdown(wait=True)


def scene_from_args(args: argparse.Namespace) -> Scene:
    if args.scene:
        return load_scene(args.scene)
    return generate_scene(args.seed)


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("sim", "The orchard digital twin: renders the wrist camera and judges every motion.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--seed", type=int, default=1, help="generate the scene from this seed (default 1)")
    src.add_argument("--scene", default=None, metavar="FILE", help="load a scene file (docs/SCENES.md)")
    p.add_argument("--no-reachability", action="store_true", help="skip the reachability ground truth (faster start)")
    p.add_argument("--log-level", default="INFO")
    return p


def build(session, ks: KeySpace, args: argparse.Namespace) -> list:
    scene = scene_from_args(args)
    wt = WorldThread(lambda: Twin(scene, reachability=not args.no_reachability))
    qs = [
        serve(session, ks.sim_render, SimRequest, wt.handler("render"), threaded=True, max_workers=2),
        serve(session, ks.sim_execute, SimExecuteRequest, wt.handler("execute"), threaded=True),
        serve(session, ks.sim_gripper, SimGripperRequest, wt.handler("gripper"), threaded=True),
        serve(session, ks.sim_state, SimRequest, wt.handler("state"), threaded=True, max_workers=2),
        serve(session, ks.sim_ground_truth, SimRequest, wt.handler("ground_truth"), threaded=True),
        serve(session, ks.sim_reset, SimRequest, wt.handler("reset"), threaded=True),
    ]
    return [wt, *qs]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")

    def ready(ctx) -> None:
        print(f"pomona sim: serving {ctx.ks.prefix}/@sim/* (ready)", flush=True)

    return run_service("sim", build, argv, parser=parser, ready=ready)
