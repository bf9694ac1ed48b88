"""One side of tests/test_two_process.py, run as its own process.

``python tests/helper_msg_peer.py sender|receiver --robot-id R --port P``

Both sides regenerate every message from ``(schema, seed)`` (tests/msgfactory.py), so the
receiver compares what arrived with an independently built copy, never with the sender's
objects. Keys are test-only, under the verbatim chunk ``@test`` of the robot prefix.

* receiver (listens on tcp/127.0.0.1:P): subscribes to ``@test/pub/**``, declares the token
  ``health/rx``, waits for every schema twice (raw and ``compress_images=True``) and a
  640x480 frame, then queries ``@test/rpc/<schema>`` for every schema with the seed-2 message
  and expects the seed-3 message back. Prints one JSON line of results and exits.
* sender (connects to it): answers ``@test/rpc/<schema>`` (checking the request against its
  own seed-2 copy) and publishes every message until the receiver's token goes away.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np
from msgfactory import diff, seeded_message
from pomona.common import messages as m
from pomona.common.codec import SCHEMAS, MessageError, decode
from pomona.common.keys import KeySpace
from pomona.common.transport import (
    LivenessWatcher,
    RemoteError,
    ServiceError,
    TransportConfig,
    TypedPublisher,
    declare_token,
    open_session,
    query,
    serve,
)

PUB_SEED, REQ_SEED, REP_SEED = 1, 2, 3
BIG = "RgbdFrame@640x480"


def big_frame(seed: int) -> m.RgbdFrame:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:480, 0:640].astype(np.float64)
    phase = rng.uniform(0, 6, 3)
    color = np.stack([127 + 120 * np.sin(x / 41.0 + phase[0]), 127 + 120 * np.cos(y / 29.0 + phase[1]),
                      127 + 100 * np.sin((x + y) / 53.0 + phase[2])], axis=-1).astype(np.uint8)
    depth = rng.integers(0, 65536, (480, 640), dtype=np.uint16)
    return m.RgbdFrame(stamp_ns=int(rng.integers(0, 2**62)), seq=seed, frame_id="camera_color_optical_frame",
                       color=color, depth=depth,
                       intrinsics=m.CameraIntrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0),
                       camera_pose_world=m.Pose(rng.normal(size=3), np.array([0.0, 0.0, 0.0, 1.0])))


def pub_key(ks: KeySpace, name: str, variant: str) -> str:
    return f"{ks.prefix}/@test/pub/{name}/{variant}"


def rpc_key(ks: KeySpace, name: str) -> str:
    return f"{ks.prefix}/@test/rpc/{name}"


def sender(ks: KeySpace, port: int) -> int:
    s = open_session(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))
    entities: list = []

    def handler_for(name: str):
        def handle(req):
            problems = diff(seeded_message(name, REQ_SEED), req)
            if problems:
                raise ServiceError(f"request differs from the regenerated copy: {problems[:3]}")
            return seeded_message(name, REP_SEED)
        return handle

    for name, cls in SCHEMAS.items():
        entities.append(serve(s, rpc_key(ks, name), cls, handler_for(name)))
    pubs = []
    for name, cls in SCHEMAS.items():
        msg = seeded_message(name, PUB_SEED)
        pubs.append((TypedPublisher(s, pub_key(ks, name, "raw"), cls), msg))
        pubs.append((TypedPublisher(s, pub_key(ks, name, "z"), cls, compress_images=True), msg))
    pubs.append((TypedPublisher(s, pub_key(ks, BIG, "raw"), m.RgbdFrame), big_frame(PUB_SEED)))
    pubs.append((TypedPublisher(s, pub_key(ks, BIG, "z"), m.RgbdFrame, compress_images=True), big_frame(PUB_SEED)))
    watcher = LivenessWatcher(s, ks)
    try:
        watcher.wait_for(["rx"], 60.0)
        deadline = time.monotonic() + 120.0
        while watcher.is_alive("rx") and time.monotonic() < deadline:
            for pub, msg in pubs:
                pub.put(msg)
            time.sleep(0.3)
    finally:
        for e in [watcher, *entities, *(p for p, _ in pubs)]:
            e.undeclare()
        s.close()
    return 0


def receiver(ks: KeySpace, port: int) -> int:
    s = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))
    names = [*SCHEMAS, BIG]
    wanted = {pub_key(ks, n, v): (n, v) for n in names for v in ("raw", "z")}
    got: dict[str, bytes] = {}
    lock = threading.Lock()
    all_in = threading.Event()

    def on_sample(sample) -> None:
        key = str(sample.key_expr)
        with lock:
            if key in wanted and key not in got:
                got[key] = sample.payload.to_bytes()
                if len(got) == len(wanted):
                    all_in.set()

    sub = s.declare_subscriber(f"{ks.prefix}/@test/pub/**", on_sample)
    token = declare_token(s, ks.health("rx"))
    results: dict[str, dict[str, str]] = {n: {} for n in names}
    try:
        all_in.wait(90.0)
        for key, (name, variant) in wanted.items():
            if key not in got:
                results[name][variant] = "not received"
                continue
            cls = m.RgbdFrame if name == BIG else SCHEMAS[name]
            expected = big_frame(PUB_SEED) if name == BIG else seeded_message(name, PUB_SEED)
            try:
                back = decode(got[key], cls)
            except MessageError as exc:
                results[name][variant] = f"decode failed: {exc}"
                continue
            tol = None if variant == "raw" else (2.0 if name == BIG else 255.0)
            problems = diff(expected, back, jpeg_tol=tol)
            results[name][variant] = "ok" if not problems else "; ".join(problems[:3])
        for name, cls in SCHEMAS.items():
            try:
                rep = query(s, rpc_key(ks, name), seeded_message(name, REQ_SEED), cls, 10.0)
                problems = diff(seeded_message(name, REP_SEED), rep)
                results[name]["rpc"] = "ok" if not problems else "; ".join(problems[:3])
            except RemoteError as exc:
                if name == "ErrorReply":  # query() turns an ErrorReply reply into RemoteError, by design
                    problems = diff(seeded_message(name, REP_SEED), exc.reply)
                    results[name]["rpc"] = "ok" if not problems else "; ".join(problems[:3])
                else:
                    results[name]["rpc"] = f"remote error: {exc}"
    finally:
        token.undeclare()
        sub.undeclare()
        s.close()
    print(json.dumps(results), flush=True)
    return 0


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=("sender", "receiver"))
    p.add_argument("--robot-id", required=True)
    p.add_argument("--port", type=int, required=True)
    a = p.parse_args(argv)
    ks = KeySpace(a.robot_id)
    return sender(ks, a.port) if a.role == "sender" else receiver(ks, a.port)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
