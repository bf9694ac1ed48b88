"""The locked-down transport: TLS, user/password authentication and access control.

A real router process (``pomona router``) runs with ``deploy/zenoh/router.json5`` and
certificates made by ``deploy/zenoh/make-secrets.sh``; clients are real zenoh sessions.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from pomona.common import messages as m
from pomona.common.keys import KeySpace
from pomona.common.transport import QueryTimeout, TransportConfig, TypedPublisher, open_session, query, serve

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy" / "zenoh"
PASSWORDS = {"robot": "robot-test-pw", "dashboard": "dash-test-pw"}

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _materialise(template: Path, secrets: Path, out: Path) -> Path:
    """Copy a deploy config, pointing its relative ``secrets/`` paths at ``secrets``."""
    out.write_text(template.read_text().replace('"secrets/', f'"{secrets}/'))
    return out


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("secure")
    secrets = tmp / "secrets"
    secrets.mkdir()
    (secrets / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    subprocess.run(["bash", str(DEPLOY / "make-secrets.sh"), str(secrets), "localhost"], check=True,
                   capture_output=True)
    router_cfg = _materialise(DEPLOY / "router.json5", secrets, tmp / "router.json5")
    client_cfg = _materialise(DEPLOY / "client.json5", secrets, tmp / "client.json5")
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "pomona.cli", "router", "--config", str(router_cfg),
                             "--listen", f"tls/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if "listening" not in line:
        proc.kill()
        pytest.fail(f"router did not start: {line}")
    time.sleep(0.3)
    yield {"port": port, "client_cfg": client_cfg, "secrets": secrets}
    proc.terminate()
    proc.wait(timeout=10)


def _client(router: dict, user: str | None, password: str | None = None, scheme: str = "tls") -> zenoh.Session:
    extra: dict[str, object] = {"connect/timeout_ms": 2000}
    if user is not None:
        extra["transport/auth/usrpwd"] = {"user": user, "password": password}
    cfg = TransportConfig(mode="client", connect=(f"{scheme}/localhost:{router['port']}",),
                          multicast_scouting=False, config_file=str(router["client_cfg"]), extra_json5=extra)
    return open_session(cfg)


def test_session_without_credentials_cannot_connect(router):
    with pytest.raises(zenoh.ZError):
        _client(router, None)


def test_wrong_password_cannot_connect(router):
    with pytest.raises(zenoh.ZError):
        _client(router, "dashboard", "not-the-password")


def test_plain_tcp_cannot_reach_the_tls_endpoint(router):
    with pytest.raises(zenoh.ZError):
        _client(router, "robot", PASSWORDS["robot"], scheme="tcp")


def test_dashboard_watches_but_cannot_command(router):
    ks = KeySpace(f"sec{os.getpid()}")
    robot = _client(router, "robot", PASSWORDS["robot"])
    robot_caller = _client(router, "robot", PASSWORDS["robot"])
    dash = _client(router, "dashboard", PASSWORDS["dashboard"])
    hits: dict[str, int] = {}
    lock = threading.Lock()

    def counting(key: str, reply: m.Message):
        def handler(_req: m.Message) -> m.Message:
            with lock:
                hits[key] = hits.get(key, 0) + 1
            return reply
        return handler

    declared = [
        serve(robot, ks.arm_stop, m.StopRequest, counting("stop", m.StopReply(True, "stopped"))),
        serve(robot, ks.arm_gripper, m.GripperCommand, counting("gripper", m.GripperReply("g", True))),
        serve(robot, ks.orchestrator_command, m.OrchestratorCommand,
              counting("command", m.OrchestratorReply(True, "ok", "HOME"))),
        serve(robot, ks.orchestrator_state, m.SceneUpdateRequest,
              counting("state", m.FsmState(1, "HOME"))),
    ]
    received: list[m.FsmState] = []
    sub = dash.declare_subscriber(ks.orchestrator_state,
                                  lambda s: received.append(m.FsmState.decode(s.payload.to_bytes())))
    time.sleep(0.8)
    try:
        # The robot's own sessions can command.
        assert query(robot_caller, ks.arm_stop, m.StopRequest("test"), m.StopReply, 3.0).stopped
        assert query(robot_caller, ks.orchestrator_command, m.OrchestratorCommand("pause"),
                     m.OrchestratorReply, 3.0).accepted
        # The dashboard sees published states...
        pub = TypedPublisher(robot, ks.orchestrator_state, m.FsmState)
        for i in range(5):
            pub.put(m.FsmState(i + 1, "INIT"))
            time.sleep(0.05)
        deadline = time.time() + 3
        while len(received) < 5 and time.time() < deadline:
            time.sleep(0.05)
        assert [r.stamp_ns for r in received] == [1, 2, 3, 4, 5]
        # ...may fetch the latest state...
        assert query(dash, ks.orchestrator_state, m.SceneUpdateRequest(), m.FsmState, 3.0).state == "HOME"
        # ...but its commands never reach the services.
        before = dict(hits)
        for key, req, rep in ((ks.arm_stop, m.StopRequest("dash"), m.StopReply),
                              (ks.arm_gripper, m.GripperCommand("d", "open"), m.GripperReply),
                              (ks.orchestrator_command, m.OrchestratorCommand("start"), m.OrchestratorReply)):
            with pytest.raises(QueryTimeout):
                query(dash, key, req, rep, 1.0)
        assert hits == before
        # The twin's keys are the robot's only.
        with pytest.raises(QueryTimeout):
            query(dash, ks.sim_state, m.SimRequest("state"), m.SimState, 1.0)
    finally:
        sub.undeclare()
        for d in declared:
            d.undeclare()
        for s in (dash, robot_caller, robot):
            s.close()


def test_deploy_configs_are_valid_json5_for_zenoh():
    for name in ("router.json5", "client.json5"):
        zenoh.Config.from_file(str(DEPLOY / name))  # raises on a malformed file
