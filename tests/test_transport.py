"""transport.py and service.py against real zenoh sessions on loopback (no mocks)."""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from pomona.common import transport
from pomona.common.codec import SCHEMAS, Message, register
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    CameraIntrinsics,
    ErrorReply,
    FsmState,
    HarvestAttempt,
    Heartbeat,
    RgbdFrame,
    StopReply,
    StopRequest,
)
from pomona.common.service import (
    Periodic,
    StallWatch,
    exit_watchdog,
    rss_mb,
    run_service,
    service_parser,
    transport_config_from_args,
)
from pomona.common.transport import (
    LatchedPublisher,
    Latest,
    LivenessWatcher,
    QueryTimeout,
    RemoteError,
    ServiceError,
    ServicesMissing,
    TransportConfig,
    TypedPublisher,
    declare_token,
    fetch_latest,
    open_session,
    query,
    serve,
    subscribe,
)

HERE = Path(__file__).parent
_n = itertools.count()


def robot_id() -> str:
    return f"t{os.getpid()}x{next(_n)}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_pair(**server_extra) -> tuple[zenoh.Session, zenoh.Session, int]:
    port = free_port()
    a = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False, **server_extra))
    b = open_session(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))
    return a, b, port


@pytest.fixture
def pair():
    a, b, _ = loopback_pair()
    yield a, b, KeySpace(robot_id())
    b.close()
    a.close()


def wait_until(cond, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.02)


# --------------------------------------------------------------------------- configuration

def test_config_from_env_covers_every_variable(tmp_path: Path) -> None:
    files = {n: tmp_path / n for n in ("ca.pem", "me.pem", "me.key", "pw", "users", "z.json5")}
    for p in files.values():
        p.write_text("{}\n" if p.suffix == ".json5" else "x\n")
    files["pw"].write_text("s3cret\nignored\n")
    env = {"POMONA_ZENOH_MODE": "client", "POMONA_ZENOH_CONNECT": "tls/a:1, tcp/b:2",
           "POMONA_ZENOH_LISTEN": "tcp/0.0.0.0:7447", "POMONA_ZENOH_MULTICAST": "0",
           "POMONA_ZENOH_CONFIG": str(files["z.json5"]), "POMONA_ZENOH_TLS_ROOT_CA": str(files["ca.pem"]),
           "POMONA_ZENOH_TLS_CERT": str(files["me.pem"]), "POMONA_ZENOH_TLS_KEY": str(files["me.key"]),
           "POMONA_ZENOH_TLS_MTLS": "1", "POMONA_ZENOH_USER": "dash",
           "POMONA_ZENOH_PASSWORD_FILE": str(files["pw"]), "POMONA_ZENOH_USERS_FILE": str(files["users"])}
    cfg = TransportConfig.from_env(env)
    assert (cfg.mode, cfg.connect, cfg.listen, cfg.multicast_scouting) == (
        "client", ("tls/a:1", "tcp/b:2"), ("tcp/0.0.0.0:7447",), False)
    assert (cfg.user, cfg.password, cfg.tls_mtls) == ("dash", "s3cret", True)
    assert "s3cret" not in repr(cfg)
    z = cfg.to_zenoh()
    tls = json.loads(z.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(files["ca.pem"]) and tls["enable_mtls"] is True
    assert tls["connect_certificate"] == tls["listen_certificate"] == str(files["me.pem"])
    auth = json.loads(z.get_json("transport/auth/usrpwd"))
    assert auth == {"user": "dash", "password": "s3cret", "dictionary_file": str(files["users"])}
    assert json.loads(z.get_json("mode")) == "client"


def test_config_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mode"):
        TransportConfig.from_env({"POMONA_ZENOH_MODE": "mesh"})
    with pytest.raises(ValueError, match="POMONA_ZENOH_MULTICAST"):
        TransportConfig.from_env({"POMONA_ZENOH_MULTICAST": "yes"})
    with pytest.raises(ValueError, match="together"):
        TransportConfig.from_env({"POMONA_ZENOH_USER": "u"})
    with pytest.raises(ValueError, match="tcp/127"):
        TransportConfig(connect=("127.0.0.1:7447",))
    with pytest.raises(FileNotFoundError, match="tls_root_ca"):
        TransportConfig(tls_root_ca=str(tmp_path / "none.pem")).to_zenoh()
    with pytest.raises(FileNotFoundError, match="POMONA_ZENOH_PASSWORD_FILE"):
        TransportConfig.from_env({"POMONA_ZENOH_USER": "u", "POMONA_ZENOH_PASSWORD_FILE": "/nonexistent"})


def test_command_line_overrides_environment() -> None:
    args = service_parser("x").parse_args(["--robot-id", "r1", "--zenoh-mode", "client",
                                           "--connect", "tcp/h:1", "--connect", "tcp/h:2"])
    cfg = transport_config_from_args(args, env={"POMONA_ZENOH_MODE": "peer", "POMONA_ZENOH_LISTEN": "tcp/l:3"})
    assert (args.robot_id, cfg.mode, cfg.connect, cfg.listen) == ("r1", "client", ("tcp/h:1", "tcp/h:2"),
                                                                  ("tcp/l:3",))


def test_user_password_authentication(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("robot:pw-robot\n")
    port = free_port()
    ks = KeySpace(robot_id())
    srv = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False,
                                       users_file=str(users)))
    q = serve(srv, ks.arm_stop, StopRequest, lambda r: StopReply(True, "ok"))
    try:
        base = TransportConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
        good = open_session(TransportConfig(**{**base.__dict__, "user": "robot", "password": "pw-robot"}))
        assert query(good, ks.arm_stop, StopRequest(), StopReply, 3.0).stopped
        good.close()
        for creds in ({}, {"user": "robot", "password": "wrong"}):
            with pytest.raises(zenoh.ZError):
                open_session(TransportConfig(**{**base.__dict__, **creds}))
    finally:
        q.undeclare()
        srv.close()


@pytest.mark.slow
def test_tls_with_a_private_ca(tmp_path: Path) -> None:
    def run(*cmd: str) -> None:
        subprocess.run(cmd, cwd=tmp_path, check=True, capture_output=True)

    run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=pomona-test-ca")
    run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", "srv.key", "-out", "srv.csr",
        "-subj", "/CN=localhost")
    (tmp_path / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("openssl", "x509", "-req", "-in", "srv.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "srv.pem", "-days", "2", "-extfile", "ext.cnf")
    run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "other.key", "-out", "other.pem",
        "-days", "2", "-subj", "/CN=someone-else")
    port = free_port()
    ks = KeySpace(robot_id())
    srv = open_session(TransportConfig(listen=(f"tls/127.0.0.1:{port}",), multicast_scouting=False,
                                       tls_cert=str(tmp_path / "srv.pem"), tls_key=str(tmp_path / "srv.key")))
    q = serve(srv, ks.arm_stop, StopRequest, lambda r: StopReply(True, "tls"))
    try:
        env = {"POMONA_ZENOH_MODE": "client", "POMONA_ZENOH_CONNECT": f"tls/localhost:{port}",
               "POMONA_ZENOH_MULTICAST": "0", "POMONA_ZENOH_TLS_ROOT_CA": str(tmp_path / "ca.pem")}
        cli = open_session(TransportConfig.from_env(env))
        assert query(cli, ks.arm_stop, StopRequest(), StopReply, 3.0).message == "tls"
        cli.close()
        with pytest.raises(zenoh.ZError):  # a CA that did not sign the server's certificate
            open_session(TransportConfig.from_env({**env, "POMONA_ZENOH_TLS_ROOT_CA": str(tmp_path / "other.pem")}))
    finally:
        q.undeclare()
        srv.close()


# --------------------------------------------------------------------------- pub/sub

def test_publisher_knows_when_a_subscriber_matches(pair) -> None:
    a, b, ks = pair
    pub = TypedPublisher(a, ks.orchestrator_attempt, HarvestAttempt)
    try:
        assert not pub.matched()  # nobody listens on this key yet
        sub = subscribe(b, ks.orchestrator_attempt, HarvestAttempt, lambda m: None)
        wait_until(pub.matched)
        sub.undeclare()
        wait_until(lambda: not pub.matched())
    finally:
        pub.undeclare()


def test_only_stream_messages_may_be_dropped() -> None:
    streams = {name for name, cls in SCHEMAS.items() if cls.DROP_WHEN_CONGESTED}
    assert streams == {"RgbdFrame", "JointState", "GripperState", "Heartbeat"}
    for cls in SCHEMAS.values():
        want = zenoh.CongestionControl.DROP if cls.DROP_WHEN_CONGESTED else zenoh.CongestionControl.BLOCK
        assert transport.congestion_control_for(cls) == want, cls.SCHEMA


def _burst(a: zenoh.Session, b: zenoh.Session, ks: KeySpace, n: int = 40) -> list[int]:
    """n large camera frames, each followed by an FSM state, while the subscribing session is
    stalled (its first frame callback holds zenoh's receiving thread up to 2 s), so the link
    congests for certain; returns the stamps of the FSM states that arrived."""
    got: list[int] = []
    release, first = threading.Event(), threading.Event()

    def stall_once(_sample: zenoh.Sample) -> None:
        if not first.is_set():
            first.set()
            release.wait(2.0)

    # indirect=False: the callback runs on the network thread itself (not a Python worker fed
    # by a queue), so while it waits nothing more is read from the link
    stalled = b.declare_subscriber(ks.camera_frame, zenoh.handlers.Callback(stall_once, indirect=False))
    sub = subscribe(b, ks.orchestrator_state, FsmState, lambda m: got.append(m.stamp_ns))
    # frames go out pre-encoded, with a stream's congestion control; FSM states through the
    # TypedPublisher under test; the last state (-1) on a BLOCK publisher marks the end: the
    # link keeps order, so once it is in, every state that survived is in
    frames = a.declare_publisher(ks.camera_frame, congestion_control=transport.congestion_control_for(RgbdFrame))
    states = TypedPublisher(a, ks.orchestrator_state, FsmState)
    end = a.declare_publisher(ks.orchestrator_state, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        wait_until(lambda: states.matched())
        k = CameraIntrinsics(640, 480, 600.0, 600.0, 320.0, 240.0)
        rng = np.random.default_rng(0)  # incompressible: each frame is 1.5 MB on the wire
        frame = RgbdFrame(0, 0, "camera_color_optical_frame", rng.integers(0, 255, (480, 640, 3), np.uint8),
                          rng.integers(0, 4000, (480, 640), np.uint16), 0.001, k).encode()
        for i in range(n):
            frames.put(frame)
            states.put(FsmState(stamp_ns=i, state="HOME"))
        release.set()
        end.put(FsmState(stamp_ns=-1, state="HOME").encode())
        wait_until(lambda: got[-1:] == [-1], timeout_s=10.0)
    finally:
        release.set()
        for e in (stalled, sub, frames, states, end):
            e.undeclare()
    return got[:-1]


def test_events_survive_a_burst_of_frames(pair) -> None:
    """A congested link may drop camera frames, never FSM transitions (BLOCK for events)."""
    a, b, ks = pair
    assert _burst(a, b, ks) == list(range(40))


def test_the_burst_does_congest_the_link(pair, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same burst with zenoh's default for the events too (DROP) loses some: so the test
    above checks the congestion control, not a link that never fills."""
    a, b, ks = pair
    monkeypatch.setattr(transport, "congestion_control_for", lambda _t: zenoh.CongestionControl.DROP)
    got = _burst(a, b, ks)
    assert len(got) < 40


def test_traffic_classes_and_their_priorities() -> None:
    by_class = {t: {n for n, cls in SCHEMAS.items() if t == cls.TRAFFIC} for t in ("control", "bulk")}
    assert by_class == {"control": {"Heartbeat", "StopRequest", "StopReply"}, "bulk": {"RgbdFrame"}}
    assert transport.priority_for(Heartbeat) == zenoh.Priority.INTERACTIVE_HIGH
    assert transport.priority_for(FsmState) == zenoh.Priority.DATA  # zenoh's default: events as before
    assert transport.priority_for(RgbdFrame) == zenoh.Priority.DATA_LOW
    with pytest.raises(TypeError, match=r"Urgent.TRAFFIC: expected one of \('control', 'normal', 'bulk'\)"):
        @register
        class Urgent(Message):
            SCHEMA = "UrgentForTest"
            TRAFFIC = "urgent"


def test_samples_and_replies_carry_their_class_priority(pair) -> None:
    a, b, ks = pair
    got: dict[str, zenoh.Priority] = {}
    sub_hb = b.declare_subscriber(ks.arm_heartbeat, lambda s: got.setdefault("hb", s.priority))
    sub_state = b.declare_subscriber(ks.orchestrator_state, lambda s: got.setdefault("state", s.priority))
    hb = TypedPublisher(a, ks.arm_heartbeat, Heartbeat)
    state = TypedPublisher(a, ks.orchestrator_state, FsmState)
    stop = serve(a, ks.arm_stop, StopRequest, lambda r: StopReply(True))
    try:
        wait_until(lambda: hb.matched() and state.matched())
        hb.put(Heartbeat("test", 1))
        state.put(FsmState(stamp_ns=1, state="HOME"))
        wait_until(lambda: len(got) == 2)
        assert got == {"hb": zenoh.Priority.INTERACTIVE_HIGH, "state": zenoh.Priority.DATA}
        replies = list(b.get(ks.arm_stop, payload=StopRequest("test").encode(), timeout=5.0,
                             priority=transport.priority_for(StopRequest)))
        assert replies[0].ok is not None and replies[0].ok.priority == zenoh.Priority.INTERACTIVE_HIGH
        assert query(b, ks.arm_stop, StopRequest("test"), StopReply, 5.0).stopped
    finally:
        for e in (sub_hb, sub_state, hb, state, stop):
            e.undeclare()


def _heartbeat_during_a_stall(a: zenoh.Session, b: zenoh.Session, ks: KeySpace, n: int = 40) -> tuple[bool, bool]:
    """n large camera frames fill the link while the subscribing session is stalled (as in
    :func:`_burst`); then a heartbeat is put from another thread. Returns (whether that put returned
    while the link was still stalled, whether the heartbeat arrived). The frames are put with BLOCK,
    not their DROP, so that the link stays full; their priority is their class's."""
    release, first, received = threading.Event(), threading.Event(), threading.Event()

    def on_frame(_sample: zenoh.Sample) -> None:
        if not first.is_set():
            first.set()
            release.wait(5.0)

    stalled = b.declare_subscriber(ks.camera_frame, zenoh.handlers.Callback(on_frame, indirect=False))
    sub = subscribe(b, ks.arm_heartbeat, Heartbeat, lambda m: received.set())
    frames = a.declare_publisher(ks.camera_frame, congestion_control=zenoh.CongestionControl.BLOCK,
                                 priority=transport.priority_for(RgbdFrame))
    hb = TypedPublisher(a, ks.arm_heartbeat, Heartbeat)
    payload = np.random.default_rng(0).integers(0, 255, 1_500_000, np.uint8).tobytes()  # 1.5 MB on the wire
    putter = threading.Thread(target=lambda: [frames.put(payload) for _ in range(n)])  # blocks once full
    beat = threading.Thread(target=lambda: hb.put(Heartbeat("test", 1)))
    try:
        wait_until(hb.matched)
        putter.start()
        wait_until(first.is_set)
        time.sleep(0.3)  # 40 frames (60 MB) are more than the link's buffers hold: it is full now
        beat.start()
        beat.join(1.0)
        put_returned = not beat.is_alive()
        release.set()
        putter.join(10.0)
        beat.join(10.0)
        arrived = received.wait(5.0)
    finally:
        release.set()
        for e in (stalled, sub, frames, hb):
            e.undeclare()
    return put_returned, arrived


def test_a_heartbeat_is_not_held_up_by_queued_frames(pair) -> None:
    """A heartbeat ("control") put while camera frames ("bulk") fill a congested link goes into a
    queue of its own: the put returns at once, and the heartbeat arrives."""
    a, b, ks = pair
    assert _heartbeat_during_a_stall(a, b, ks) == (True, True)


def test_without_priorities_the_heartbeat_waits_for_the_link(pair, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same burst with one priority for all: the heartbeat's put is held until the link drains
    (seen: the whole stall), so the test above can fail. Every heartbeat of that thread waits too,
    and the arm's watchdog stops the motion after heartbeat_timeout_s."""
    a, b, ks = pair
    monkeypatch.setattr(transport, "priority_for", lambda _t: zenoh.Priority.DATA)
    put_returned, _ = _heartbeat_during_a_stall(a, b, ks)
    assert not put_returned


def test_typed_publish_subscribe_and_latest(pair) -> None:
    a, b, ks = pair
    got: list[FsmState] = []
    errors = []
    sub = subscribe(b, ks.orchestrator_state, FsmState, got.append, on_error=errors.append)
    latest = Latest(b, ks.orchestrator_state, FsmState)
    pub = TypedPublisher(a, ks.orchestrator_state, FsmState)
    raw_pub = a.declare_publisher(ks.orchestrator_state)
    time.sleep(0.3)
    for i in range(5):
        pub.put(FsmState(stamp_ns=i, state="HOME"))
    raw_pub.put(b"not msgpack")
    wait_until(lambda: len(got) == 5 and errors and latest.decode_errors == 1)
    assert [s.stamp_ns for s in got] == list(range(5))
    assert latest.get().stamp_ns == 4 and latest.count == 5 and latest.age_s() < 5
    assert latest.wait(1.0, newer_than=4).stamp_ns == 4
    with pytest.raises(QueryTimeout):
        latest.wait(0.1, newer_than=5)
    with pytest.raises(TypeError, match="FsmState"):
        pub.put(StopRequest())  # type: ignore[arg-type]
    for e in (sub, latest, pub, raw_pub):
        e.undeclare()


def test_latched_publisher_serves_late_joiners(pair) -> None:
    a, b, ks = pair
    pub = LatchedPublisher(a, ks.orchestrator_state, FsmState)
    time.sleep(0.2)
    assert fetch_latest(b, ks.orchestrator_state, FsmState, 1.0) is None
    pub.put(FsmState(stamp_ns=1, state="INIT"))
    pub.put(FsmState(stamp_ns=2, state="GET_APPLE_POSE"))
    late = Latest(b, ks.orchestrator_state, FsmState, initial_timeout_s=2.0)
    assert late.get() == FsmState(stamp_ns=2, state="GET_APPLE_POSE") and pub.last == late.get()
    pub.put(FsmState(stamp_ns=3, state="GRASP"))
    assert late.wait(2.0, newer_than=1).stamp_ns == 3
    late.undeclare()
    pub.undeclare()


# --------------------------------------------------------------------------- queries

def test_serve_replies_errors_and_keeps_serving(pair) -> None:
    a, b, ks = pair

    def handler(req: StopRequest) -> StopReply:
        if req.reason == "refuse":
            raise ServiceError("not now", code="busy")
        if req.reason == "bug":
            raise ZeroDivisionError("oops")
        return StopReply(stopped=True, message=req.reason)

    q = serve(a, ks.arm_stop, StopRequest, handler)
    time.sleep(0.2)
    assert query(b, ks.arm_stop, StopRequest("x"), StopReply, 2.0).message == "x"
    with pytest.raises(RemoteError) as info:
        query(b, ks.arm_stop, ErrorReply("a", "b"), StopReply, 2.0)  # wrong request schema
    assert info.value.code == "bad_request" and "'StopRequest'" in info.value.reply.message
    with pytest.raises(RemoteError) as info:
        query(b, ks.arm_stop, StopRequest("refuse"), StopReply, 2.0)
    assert (info.value.code, info.value.reply.message) == ("busy", "not now")
    with pytest.raises(RemoteError) as info:
        query(b, ks.arm_stop, StopRequest("bug"), StopReply, 2.0)
    assert info.value.code == "internal" and "ZeroDivisionError" in info.value.reply.message
    assert query(b, ks.arm_stop, StopRequest("still here"), StopReply, 2.0).message == "still here"
    with pytest.raises(QueryTimeout):
        query(b, ks.arm_gripper, StopRequest(), StopReply, 0.3)  # nobody serves it
    q.undeclare()


def test_threaded_serve_never_blocks_zenoh(pair) -> None:
    a, b, ks = pair
    release = threading.Event()
    started = threading.Event()

    def slow(req: StopRequest) -> StopReply:
        started.set()
        if not release.wait(10.0):
            raise AssertionError("never released")
        return StopReply(stopped=True, message="slow done")

    slow_q = serve(a, ks.arm_execute, StopRequest, slow, threaded=True, max_workers=1, max_pending=1)
    fast_q = serve(a, ks.arm_stop, StopRequest, lambda r: StopReply(True, "fast"))
    time.sleep(0.2)
    results: dict[str, object] = {}

    def call(name: str) -> None:
        try:
            results[name] = query(b, ks.arm_execute, StopRequest(name), StopReply, 10.0).message
        except RemoteError as exc:
            results[name] = exc.code

    first = threading.Thread(target=call, args=("first",))
    first.start()
    assert started.wait(5.0)
    # while the slow handler runs, zenoh still answers other queries on the same session
    assert query(b, ks.arm_stop, StopRequest(), StopReply, 2.0).message == "fast"
    second = threading.Thread(target=call, args=("second",))
    second.start()
    wait_until(lambda: slow_q._pending.qsize() == 1)
    call("third")  # one running + one queued: the third is turned away at once
    assert results["third"] == "busy" and "first" not in results
    release.set()
    first.join(10)
    second.join(10)
    assert results["first"] == results["second"] == "slow done"
    assert slow_q.handled == 2
    fast_q.undeclare()
    slow_q.undeclare()


def test_threaded_undeclare_answers_queued_queries(pair) -> None:
    a, b, ks = pair
    gate = threading.Event()
    started = threading.Event()

    def handler(_req: StopRequest) -> StopReply:
        started.set()
        gate.wait(5.0)
        return StopReply(True, "")

    q = serve(a, ks.arm_execute, StopRequest, handler, threaded=True, max_pending=2)
    time.sleep(0.2)
    codes: list[str] = []

    def call() -> None:
        try:
            query(b, ks.arm_execute, StopRequest(), StopReply, 5.0)
            codes.append("ok")
        except RemoteError as exc:
            codes.append(exc.code)

    threads = [threading.Thread(target=call) for _ in range(3)]
    threads[0].start()
    wait_until(started.is_set)  # the worker holds the first query...
    for t in threads[1:]:
        t.start()
    wait_until(lambda: q._pending.qsize() == 2)  # ...and the other two wait in the queue
    stopper = threading.Thread(target=q.undeclare)
    stopper.start()
    time.sleep(0.2)
    gate.set()
    stopper.join(5)
    for t in threads:
        t.join(5)
    assert sorted(codes) == ["ok", "unavailable", "unavailable"]


# --------------------------------------------------------------------------- liveliness

def test_liveness_watcher(pair) -> None:
    a, b, ks = pair
    early = declare_token(b, ks.health("camera"))
    time.sleep(0.2)
    changes: list[tuple[str, bool]] = []
    w = LivenessWatcher(a, ks, on_change=lambda s, up: changes.append((s, up)))
    w.wait_for(["camera"], 3.0)  # history: a token declared before the watcher is seen
    late = declare_token(b, ks.health("planner"))
    w.wait_for({"camera", "planner"}, 3.0)
    with pytest.raises(ServicesMissing) as info:
        w.wait_for(["camera", "arm", "perception"], 0.3)
    assert info.value.missing == ("arm", "perception") and "arm, perception" in str(info.value)
    other = declare_token(b, KeySpace(robot_id()).health("arm"))  # another robot: not ours
    early.undeclare()
    w.wait_gone("camera", 3.0)
    assert w.alive() == {"planner"} and not w.is_alive("arm")
    assert changes[:2] == [("camera", True), ("planner", True)] and ("camera", False) in changes
    for e in (late, other, w):
        e.undeclare()


# --------------------------------------------------------------------------- service lifecycle

def _start_echo(ks: KeySpace, port: int, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "POMONA_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}", "POMONA_ZENOH_MULTICAST": "0",
           "PYTHONFAULTHANDLER": "1"}  # a SIGABRT (see _communicate_or_abort) writes every thread's stack
    return subprocess.Popen([sys.executable, str(HERE / "helper_echo_service.py"), "--robot-id", ks.robot_id,
                             *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _communicate_or_abort(proc: subprocess.Popen, timeout_s: float) -> tuple[str, str]:
    """``proc.communicate``; if it has not exited in time, SIGABRT it and fail with the stacks faulthandler wrote."""
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        pytest.fail(f"the service did not exit within {timeout_s} s of the signal; its stderr:\n{err[-12000:]}")


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_service_process_lifecycle(sig: signal.Signals) -> None:
    port = free_port()
    ks = KeySpace(robot_id())
    me = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))
    w = LivenessWatcher(me, ks)
    proc = _start_echo(ks, port, "--slow-s", "0.2")
    try:
        w.wait_for(["echo"], 20.0)
        assert query(me, ks.arm_stop, StopRequest("hi"), StopReply, 5.0).message == "echo:hi"
        state = Latest(me, ks.orchestrator_state, FsmState, initial_timeout_s=2.0)
        n0 = state.wait(3.0).attempts
        assert state.wait(3.0, newer_than=state.count).attempts > n0  # the Periodic publishes
        proc.send_signal(sig)
        w.wait_gone("echo", 5.0)  # the token goes first
        out, err = _communicate_or_abort(proc, 10)
        assert proc.returncode == 0, err
        assert "READY" in out
        state.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
        w.undeclare()
        me.close()


@pytest.mark.slow
def test_service_exit_watchdog_when_release_hangs() -> None:
    port = free_port()
    ks = KeySpace(robot_id())
    me = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))
    w = LivenessWatcher(me, ks)
    proc = _start_echo(ks, port, "--hang-on-exit")
    try:
        w.wait_for(["echo"], 20.0)
        proc.terminate()
        _, err = _communicate_or_abort(proc, 15)
        # 70: the watchdog's timer; 1: its GIL-free backstop, if a native call held the GIL (a binding bug)
        assert (proc.returncode == 70 and "shutdown took more than" in err) or \
            (proc.returncode == 1 and "Timeout (" in err), (proc.returncode, err[-4000:])
        assert "most recent call first" in err, err[-2000:]  # the threads' stacks, for the log
    finally:
        if proc.poll() is None:
            proc.kill()
        w.undeclare()
        me.close()


_HANG_IN_WATCHDOG = """
import sys, threading
from pomona.common.service import exit_watchdog
with exit_watchdog("hangs", float(sys.argv[1])):
    if sys.argv[2] == "hang":
        threading.Event().wait()
print("closed")
"""


_SIGNAL_WHILE_WAITING = """
import os, random, signal, sys, threading
from pomona.common.service import StopOnSignals
rng = random.Random(1)
for i in range(int(sys.argv[1])):
    ev = threading.Event()
    with StopOnSignals(ev, "t"):
        threading.Timer(rng.uniform(0.0, 0.003), os.kill, (os.getpid(), signal.SIGTERM)).start()
        while not ev.wait(0):  # the main thread in and out of the event's lock, as a service's loop is
            any(x < 0 for x in range(20))
print("stopped", i + 1)
"""


def test_stop_on_signals_never_deadlocks_a_main_thread_waiting_on_the_event() -> None:
    """SIGTERM lands while the main thread is inside ``Event.wait`` on the event it stops: the relay sets the
    event every time. (A handler calling ``Event.set()`` itself, as the services did, hung this loop in 10 runs
    of 10, within its first 50 signals in the 4 that counted them; and a service about once in 20 shutdowns.)"""
    run = subprocess.run([sys.executable, "-c", _SIGNAL_WHILE_WAITING, "300"], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0 and run.stdout.split() == ["stopped", "300"], run.stderr[-3000:]


def test_stop_on_signals_second_signal_exits_and_restore_puts_the_handlers_back() -> None:
    code = """
import os, signal, threading, time
from pomona.common.service import StopOnSignals
before = signal.getsignal(signal.SIGTERM)
ev = threading.Event()
with StopOnSignals(ev, "t", second_exit_code=130) as s:
    assert signal.getsignal(signal.SIGTERM) == s._on_signal
    os.kill(os.getpid(), signal.SIGTERM)
    assert ev.wait(5.0) and s.received == 1
assert signal.getsignal(signal.SIGTERM) is before
ev2 = threading.Event()
StopOnSignals(ev2, "t", second_exit_code=130).install()
os.kill(os.getpid(), signal.SIGTERM)
ev2.wait(5.0)
print("first", flush=True)
os.kill(os.getpid(), signal.SIGTERM)
time.sleep(5.0)
print("not reached")
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 130 and run.stdout.split() == ["first"], (run.returncode, run.stdout, run.stderr)


def test_exit_watchdog_ends_a_hung_shutdown_with_the_stacks() -> None:
    hung = subprocess.run([sys.executable, "-c", _HANG_IN_WATCHDOG, "0.5", "hang"], capture_output=True,
                          text=True, timeout=60)
    assert hung.returncode == 70, hung.stderr
    assert "pomona hangs: shutdown took more than 0.5 s" in hung.stderr
    assert "most recent call first" in hung.stderr and "wait" in hung.stderr  # the hung thread's stack
    quick = subprocess.run([sys.executable, "-c", _HANG_IN_WATCHDOG, "0.5", "go"], capture_output=True,
                           text=True, timeout=60)
    assert quick.returncode == 0 and quick.stdout.strip() == "closed", quick.stderr
    with pytest.raises(ValueError, match="timeout_s must be > 0"), exit_watchdog("x", 0.0):
        pass


_HOLD_GIL_IN_WATCHDOG = """
import ctypes, sys
from pomona.common.service import exit_watchdog
with exit_watchdog("outer", 0.5):
    with exit_watchdog("inner", 0.2):  # a nested one has the timer only, and leaves the outer's backstop armed
        pass
    ctypes.PyDLL(None).sleep(60)  # a native call that blocks holding the GIL: the timer cannot run
print("closed")
"""


def test_exit_watchdog_backstop_ends_a_shutdown_hung_with_the_gil_held() -> None:
    t0 = time.monotonic()
    hung = subprocess.run([sys.executable, "-c", _HOLD_GIL_IN_WATCHDOG], capture_output=True, text=True, timeout=60)
    took_s = time.monotonic() - t0
    assert hung.returncode == 1, hung.stderr  # faulthandler's exit status
    assert "Timeout (0:00:02" in hung.stderr and "most recent call first" in hung.stderr, hung.stderr
    assert 'File "<string>", line 7' in hung.stderr  # where the main thread was stuck
    assert "shutdown took more than" not in hung.stderr and "closed" not in hung.stdout
    assert took_s < 30.0  # 0.5 s + EXIT_BACKSTOP_S, far from the 60 s sleep


def test_run_service_in_process_and_bad_build(monkeypatch: pytest.MonkeyPatch) -> None:
    port = free_port()
    ks = KeySpace(robot_id())
    argv = ["--robot-id", ks.robot_id, "--listen", f"tcp/127.0.0.1:{port}"]
    seen: dict[str, object] = {}
    ticks: list[int] = []

    def build(session, ks_):
        seen["ks"] = ks_
        return [Periodic(0.01, lambda: ticks.append(1)), lambda: seen.setdefault("released", True)]

    def ready(ctx):
        seen["up"] = True
        wait_until(lambda: len(ticks) > 3)
        ctx.stop()

    monkeypatch.setenv("POMONA_ZENOH_MULTICAST", "0")
    assert run_service("t", build, argv, ready=ready) == 0
    assert seen["ks"] == ks and seen["up"] and seen["released"]
    with pytest.raises(TypeError, match="neither undeclare"):
        run_service("t", lambda s, k: [42], argv)


def test_a_failing_periodic_task_stops_the_service(monkeypatch: pytest.MonkeyPatch) -> None:
    argv = ["--robot-id", robot_id(), "--listen", f"tcp/127.0.0.1:{free_port()}"]

    def boom() -> None:
        raise ZeroDivisionError("tick failed")

    monkeypatch.setenv("POMONA_ZENOH_MULTICAST", "0")
    assert run_service("t", lambda s, k: [Periodic(0.01, boom)], argv) == 1


def test_stall_watch_reports_long_work_and_memory_once_with_the_stacks(capsys: pytest.CaptureFixture[str]) -> None:
    watch = StallWatch("t", limit_s=0.2, rss_limit_mb=1e9, period_s=0.05)
    try:
        with watch.busy("a quick job"):
            pass
        time.sleep(0.3)
        assert watch.reports == 0  # finished work is never reported
        with watch.busy("a slow job"):
            time.sleep(0.6)
        err = capsys.readouterr().err
        assert watch.reports == 1 and "pomona t: busy longer than 0.2 s: a slow job" in err
        assert "test_stall_watch_reports_long_work" in err  # this thread's stack, at the sleep
    finally:
        watch.close()
    memory = StallWatch("m", limit_s=60.0, rss_limit_mb=1.0, period_s=0.05)  # any process is over 1 MB
    try:
        time.sleep(0.4)
        assert memory.reports == 1 and "resident memory" in capsys.readouterr().err
    finally:
        memory.close()
    assert rss_mb() > 1.0
    with pytest.raises(ValueError, match="must be > 0"):
        StallWatch("x", limit_s=0.0)
