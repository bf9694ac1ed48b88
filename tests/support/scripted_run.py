"""A short scripted harvest, published as real messages on real zenoh keys (for the viz tests).

Every message is a schema from ``pomona.common.messages``; nothing here mocks a service,
it only plays the part of the publishers (camera, perception, arm, planner, orchestrator).
"""

from __future__ import annotations

import time

import numpy as np
from pomona.common import frames
from pomona.common import robot_description as rd
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    AppleDetection,
    AppleList,
    CameraIntrinsics,
    FsmState,
    HarvestAttempt,
    JointState,
    JointTrajectory,
    LabeledPointCloud,
    LabelImage,
    PixelClass,
    RgbdFrame,
)
from pomona.common.transport import TypedPublisher

W, H = 160, 120
APPLE_IDS = (3, 7)


def camera_frame(seq: int, stamp_ns: int) -> RgbdFrame:
    yy, xx = np.mgrid[0:H, 0:W]
    color = np.repeat((90 + yy * 100 // H).astype(np.uint8)[..., None], 3, axis=2)  # grey: the overlay shows
    color[(xx - 60) ** 2 + (yy - 60) ** 2 < 15**2] = (40, 40, 40)
    depth = np.full((H, W), 800, np.uint16)
    k = CameraIntrinsics(W, H, 140.0, 140.0, W / 2, H / 2)
    T = frames.look_at([0.0, 0.1, 0.9], [0.0, 0.6, 1.2])
    return RgbdFrame(stamp_ns, seq, "camera_color_optical_frame", color, depth, 0.001, k,
                     frames.matrix_to_pose(T), "script")


def label_image(seq: int, stamp_ns: int) -> LabelImage:
    cls = np.full((H // 2, W // 2), int(PixelClass.LEAVES), np.uint8)
    yy, xx = np.mgrid[0 : H // 2, 0 : W // 2]
    cls[(xx - 30) ** 2 + (yy - 30) ** 2 < 8**2] = int(PixelClass.APPLE)
    cls[:, 50:52] = int(PixelClass.BRANCH)
    cls[10, :] = int(PixelClass.METAL_WIRE)
    inst = (cls == int(PixelClass.APPLE)).astype(np.uint16) * APPLE_IDS[0]
    return LabelImage(stamp_ns, seq, cls, inst)


def cloud(cls: PixelClass, seq: int, stamp_ns: int, n: int = 200, seed: int = 0) -> LabeledPointCloud:
    rng = np.random.default_rng(seed + int(cls))
    xyz = (np.array([0.0, 0.65, 1.1]) + rng.normal(0, 0.08, (n, 3))).astype(np.float32)
    inst = np.full(n, APPLE_IDS[0] if cls == PixelClass.APPLE else -1, np.int32)
    return LabeledPointCloud(stamp_ns, seq, "world", xyz, np.full(n, int(cls), np.uint8), inst)


def apples(seq: int, stamp_ns: int) -> AppleList:
    dets = [AppleDetection(i, np.array([0.05 * k, 0.62, 1.05 + 0.05 * k]), np.array([0.0, 0.0, 0.0, 1.0]),
                           radius_m=0.04, distance_to_camera_m=0.5, confidence=0.9, n_points=100)
            for k, i in enumerate(APPLE_IDS)]
    return AppleList(stamp_ns, seq, dets)


def joint_state(q: np.ndarray, stamp_ns: int) -> JointState:
    z = np.zeros(6)
    return JointState(stamp_ns, list(rd.ARM_JOINT_NAMES), np.asarray(q, float), z, z)


def trajectory(label: str, q0: np.ndarray, q1: np.ndarray, n: int = 12) -> JointTrajectory:
    s = np.linspace(0.0, 1.0, n)[:, None]
    q = q0 + s * (q1 - q0)
    return JointTrajectory(label, list(rd.ARM_JOINT_NAMES), np.linspace(0.0, 1.5, n), q,
                           np.zeros_like(q), np.zeros_like(q))


def publish_run(session, ks: KeySpace, *, n_frames: int = 5, period_s: float = 0.15,
                match_timeout_s: float = 10.0) -> dict[str, int]:
    """Publish a few frames and one pick, once a subscriber matches every key (or after
    ``match_timeout_s``); returns how many messages of each kind went out."""
    q_home = np.array(rd.NAMED_POSES["home"], float) if "home" in rd.NAMED_POSES else np.zeros(6)
    q_goal = q_home + np.array([0.3, -0.2, 0.2, 0.0, 0.3, 0.0])
    pubs = {
        "frame": TypedPublisher(session, ks.camera_frame, RgbdFrame),
        "labels": TypedPublisher(session, ks.perception_labels, LabelImage),
        "apples": TypedPublisher(session, ks.perception_apples, AppleList),
        "joints": TypedPublisher(session, ks.arm_joint_state, JointState),
        "trajectory": TypedPublisher(session, ks.planner_trajectory, JointTrajectory),
        "fsm": TypedPublisher(session, ks.orchestrator_state, FsmState),
        "attempt": TypedPublisher(session, ks.orchestrator_attempt, HarvestAttempt),
    }
    clouds = {c: TypedPublisher(session, ks.perception_cloud(c), LabeledPointCloud)
              for c in (PixelClass.LEAVES, PixelClass.APPLE, PixelClass.BRANCH, PixelClass.METAL_WIRE)}
    sent = dict.fromkeys([*pubs, "cloud"], 0)
    # a put made before the subscriber's declaration reaches this session is lost: wait until every
    # key is matched. (FSM states and attempts are events, published with congestion control BLOCK,
    # so a frame burst on a loaded machine cannot drop one either: CI once recorded 5 of 6 states.)
    deadline = time.monotonic() + match_timeout_s
    while not all(p.matched() for p in [*pubs.values(), *clouds.values()]) and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        states = ["HOME", "INIT", "GET_APPLE_POSE", "PLAN_AND_EXECUTE", "GRASP", "PLACE"]
        prev = "SETUP"
        for i in range(n_frames):
            now = time.time_ns()
            pubs["frame"].put(camera_frame(i, now))
            pubs["joints"].put(joint_state(q_home + (q_goal - q_home) * i / max(1, n_frames - 1), now))
            sent["frame"] += 1
            sent["joints"] += 1
            if i == 1:
                pubs["labels"].put(label_image(i, now))
                for c, pub in clouds.items():
                    pub.put(cloud(c, i, now))
                    sent["cloud"] += 1
                pubs["apples"].put(apples(i, now))
                sent["labels"] += 1
                sent["apples"] += 1
            if i == 2:
                pubs["trajectory"].put(trajectory("to_pregrasp", q_home, q_goal))
                sent["trajectory"] += 1
            for state in states[i * len(states) // n_frames:(i + 1) * len(states) // n_frames]:
                pubs["fsm"].put(FsmState(time.time_ns(), state, prev, "script", APPLE_IDS[0], "", 1, 0))
                prev = state
                sent["fsm"] += 1
            time.sleep(period_s)
        pubs["attempt"].put(HarvestAttempt(0, APPLE_IDS[0], "script", "placed", time.time_ns(), motion_time_s=4.2,
                                           plan_time_s=0.004, grasp_success=True, placed=True))
        sent["attempt"] += 1
        time.sleep(period_s)
    finally:
        for pub in [*pubs.values(), *clouds.values()]:
            pub.undeclare()
    return sent
