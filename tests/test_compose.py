"""docker-compose.yml, tested without Docker: its settings, and every service's exact command
and environment run as local processes against a local router.

The ``router`` service (``eclipse/zenoh``) is replaced by ``pomona router --listen
tcp/127.0.0.1:<free port>``; ``router:7447`` becomes ``127.0.0.1:<port>`` in the environment
and in a materialised copy of ``deploy/zenoh/compose-client.json5``; paths under ``/app`` map
to the checkout (or, for volumes, to a temporary folder). Everything else (the command,
client mode, multicast off, the retry settings) is taken from the file as it is.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from pomona.common.keys import KeySpace
from pomona.common.transport import LivenessWatcher, ServicesMissing, TransportConfig, open_session

REPO = Path(__file__).resolve().parents[1]
COMPOSE = REPO / "docker-compose.yml"
APP = "/app"  # WORKDIR of the Dockerfile
SHIPPED_WEIGHTS = "models/pomona_segnet.pt"  # perception's default --weights


def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))  # expands the x-pomona anchors


def _services() -> dict[str, dict]:
    return _compose()["services"]


def _gpu_only(svc: dict) -> bool:
    return "gpu" in svc.get("profiles", [])


def _json5_to_json(text: str) -> dict:
    """Enough JSON5 for our config files: // comments, unquoted keys, trailing commas."""
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r"([{,]\s*)([A-Za-z_][A-Za-z0-9_]*)\s*:", r'\1"\2":', text)
    text = re.sub(r",(\s*[}\]])", r"\1", text)
    return json.loads(text)


def _client_config_path(svc: dict) -> Path:
    path = svc["environment"]["POMONA_ZENOH_CONFIG"]
    assert path.startswith(APP + "/"), path
    return REPO / path[len(APP) + 1:]


# --------------------------------------------------------------------------- the file itself

def test_router_image_is_pinned_to_the_python_binding() -> None:
    router = _services()["router"]
    image, _, tag = router["image"].partition(":")
    assert image == "eclipse/zenoh"
    assert tag == importlib.metadata.version("eclipse-zenoh")
    assert router.get("init") is True


def test_every_service_is_a_client_with_infinite_retry_init_and_host_ipc() -> None:
    services = _services()
    assert set(services) >= {"router", "sim", "camera", "perception", "perception-gpu", "planner", "arm",
                             "orchestrator"}
    for name, svc in services.items():
        if name == "router":
            continue
        assert svc.get("init") is True, name
        assert svc.get("ipc") == "host", name
        assert svc["command"][0] == "pomona", name
        env = svc["environment"]
        assert env["POMONA_ZENOH_MODE"] == "client", name
        assert env["POMONA_ZENOH_MULTICAST"] == "0", name
        assert env["POMONA_ZENOH_CONNECT"] == "tcp/router:7447", name
        assert "router" in svc.get("depends_on", []), name
        conf = _json5_to_json(_client_config_path(svc).read_text(encoding="utf-8"))
        assert conf["mode"] == "client"
        assert conf["connect"]["timeout_ms"] == -1, "retry the router forever"
        assert conf["connect"]["exit_on_failure"] is False
        assert conf["connect"]["endpoints"] == ["tcp/router:7447"]


def test_gpu_profile_gives_perception_an_nvidia_device() -> None:
    services = _services()
    gpu = services["perception-gpu"]
    assert gpu["profiles"] == ["gpu"]
    assert "--device" in gpu["command"] and gpu["command"][gpu["command"].index("--device") + 1] == "cuda"
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert any(d.get("driver") == "nvidia" and "gpu" in d.get("capabilities", []) for d in devices)
    assert services["perception"]["profiles"] == ["cpu"]
    assert "COMPOSE_PROFILES=cpu" in (REPO / ".env").read_text(encoding="utf-8")


def test_planner_and_orchestrator_get_the_twins_station() -> None:
    """The scene's station (base pose, box, start pose) must reach the planner and the
    orchestrator, as ``pomona up`` passes it (pomona/launch.py: station_flags)."""
    from pomona.launch import StackConfig, station_flags

    services = _services()
    sim = services["sim"]["command"]
    seed = int(sim[sim.index("--seed") + 1])
    want = station_flags(StackConfig(seed=seed))
    for name in ("planner", "orchestrator"):
        cmd = services[name]["command"]
        flags = want[name]
        for i in range(0, len(flags)):
            if flags[i].startswith("--"):
                assert flags[i] in cmd, f"{name}: {flags[i]} missing from the compose command"
                j = cmd.index(flags[i])
                n = next((k for k in range(i + 1, len(flags)) if flags[k].startswith("--")), len(flags)) - i - 1
                got = [float(v) for a in cmd[j + 1:j + 1 + n] for v in a.split(",")]
                exp = [float(v) for a in flags[i + 1:i + 1 + n] for v in a.split(",")]
                assert got == pytest.approx(exp, abs=1e-5), f"{name} {flags[i]}: {got} != {exp}"


# --------------------------------------------------------------------------- run it

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _localise(value: str, port: int, volumes: dict[str, Path]) -> str:
    value = value.replace("router:7447", f"127.0.0.1:{port}")
    for inside, outside in volumes.items():
        value = value.replace(inside, str(outside))
    if value.startswith(APP + "/"):
        value = str(REPO / value[len(APP) + 1:])
    return value


def local_command(name: str, svc: dict, port: int, tmp: Path) -> tuple[list[str], dict[str, str]]:
    """The compose service's exact command and environment, for a process on this machine."""
    volumes: dict[str, Path] = {}
    for vol in svc.get("volumes", []):
        _host, inside = vol.split(":")[:2]
        volumes[inside] = tmp / name / Path(inside).name
        volumes[inside].mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    for k, v in svc.get("environment", {}).items():
        env[k] = _localise(str(v), port, volumes)
    conf_in = _client_config_path(svc)
    conf_out = tmp / f"{name}-{conf_in.name}"
    conf_out.write_text(conf_in.read_text(encoding="utf-8").replace("router:7447", f"127.0.0.1:{port}"),
                        encoding="utf-8")
    env["POMONA_ZENOH_CONFIG"] = str(conf_out)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONFAULTHANDLER"] = "1"  # a SIGABRT writes every thread's stack to the log (a hung service)
    cmd = [_localise(str(a), port, volumes) for a in svc["command"]]
    assert cmd[0] == "pomona"
    return [sys.executable, "-m", "pomona.cli", *cmd[1:]], env


def _robot_id(services: dict[str, dict]) -> str:
    ids = {s["command"][s["command"].index("--robot-id") + 1] for n, s in services.items() if n != "router"}
    assert len(ids) == 1, f"every service must use one --robot-id, got {ids}"
    return ids.pop()


@pytest.mark.slow
def test_compose_commands_come_up_and_stop_cleanly(tmp_path: Path) -> None:
    services = _services()
    port = _free_port()
    ks = KeySpace(_robot_id(services))
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}

    def spawn(name: str, cmd: list[str], env: dict[str, str]) -> None:
        logs[name] = tmp_path / f"{name}.log"
        procs[name] = subprocess.Popen(cmd, env=env, stdout=logs[name].open("w"), stderr=subprocess.STDOUT,
                                       cwd=tmp_path, start_new_session=True)

    def tail(name: str, n_chars: int = 3000) -> str:
        return f"--- {name} ---\n" + logs[name].read_text(errors="replace")[-n_chars:]

    to_run = {n: s for n, s in services.items() if n != "router" and not _gpu_only(s)}
    perception = to_run["perception"]["command"]
    if "--weights" not in perception and "oracle" not in perception and not (REPO / SHIPPED_WEIGHTS).exists():
        pytest.skip(f"compose's perception runs the shipped model, and {SHIPPED_WEIGHTS} is not in this checkout")
    # Start the clients first: with infinite retry, the start order must not matter.
    for name, svc in to_run.items():
        spawn(name, *local_command(name, svc, port, tmp_path))
    time.sleep(2.0)
    spawn("router", [sys.executable, "-m", "pomona.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
          dict(os.environ, PYTHONUNBUFFERED="1"))
    session = open_session(TransportConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",),
                                           multicast_scouting=False,
                                           extra_json5={"connect/timeout_ms": -1}))
    watcher = LivenessWatcher(session, ks)
    try:
        deadline = time.monotonic() + 180.0
        while True:
            try:
                watcher.wait_for(to_run, timeout_s=0.5)
                break
            except ServicesMissing as exc:
                dead = {n: p.poll() for n, p in procs.items() if p.poll() is not None}
                if dead or time.monotonic() > deadline:
                    pytest.fail(f"not up: {exc.missing}; exited: {dead}\n" +
                                "\n".join(tail(n) for n in set(exc.missing) | set(dead)))
        # Stop every service (not the router): each must undeclare and close its session promptly.
        t0 = time.monotonic()
        for name in to_run:
            procs[name].send_signal(signal.SIGTERM)
        codes: dict[str, int | None] = {}
        for name in to_run:
            try:
                codes[name] = procs[name].wait(timeout=max(0.5, 15.0 - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                codes[name] = None
        slow = [n for n, c in codes.items() if c is None]
        for name in slow:  # leave the hung service's stacks in its log (faulthandler), then report
            procs[name].send_signal(signal.SIGABRT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                procs[name].wait(timeout=5.0)
        assert not slow, "did not exit within 15 s of SIGTERM: " + ", ".join(slow) + "\n" + \
            "\n".join(tail(n, 12000) for n in slow)
        # 70/130 are run_service's watchdog exits, negative codes a signal death; the
        # orchestrator returns 1 when stopped before it finished (not DONE).
        bad = {n: c for n, c in codes.items() if c != 0 and not (n == "orchestrator" and c == 1)}
        assert not bad, f"exit codes {bad}\n" + "\n".join(tail(n) for n in bad)
        deadline = time.monotonic() + 10.0
        while watcher.alive() & set(to_run) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not (watcher.alive() & set(to_run)), f"tokens still up: {watcher.alive()}"
    finally:
        watcher.undeclare()
        session.close()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
