"""Two hosts on one machine: Linux network namespaces joined by a veth pair (needs root).

Layout (``n`` is derived from the process id, so parallel runs do not clash)::

    root namespace (the operator console: tests, benchmarks)
      │ veth  10.231.n.5/30  <->  10.231.n.6/30
    "pomona-robot-<pid>"  router (tcp/0.0.0.0:7447), sim, camera, planner, arm, orchestrator
      │ veth  10.231.n.2/30  <->  10.231.n.1/30           (the "cross-host" link)
    "pomona-gpu-<pid>"    perception

Every service is a zenoh client of the router: robot-side services connect to
``tcp/127.0.0.1:7447`` in their namespace, perception connects across the link to
``tcp/10.231.n.2:7447``, and the console to ``tcp/10.231.n.6:7447``. The leases are short
(``lease_ms``), so a link that goes down is noticed in about that time (zenoh's default is
10 s) and liveliness tokens across it vanish; clients retry forever and come back. Shared
memory is off (the namespaces share ``/dev/shm``; two hosts would not), so every byte
between the namespaces really crosses the veth.

:class:`TwoHosts` creates everything and removes it again (``with TwoHosts() as hosts:``),
also when the body raises. :class:`NetnsStack` runs ``pomona up``'s processes
(:mod:`pomona.launch`) with each service in its namespace.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from pomona.common.transport import TransportConfig

ROUTER_PORT = 7447
GPU_SERVICES = frozenset({"perception"})


class NetnsUnavailable(RuntimeError):  # noqa: N818 (reads as a condition)
    """Root or ``ip netns`` is missing; the message says which."""


def check_available() -> None:
    """Raise :class:`NetnsUnavailable` naming what is missing (root, iproute2, netns support)."""
    if sys.platform != "linux":
        raise NetnsUnavailable(f"network namespaces need Linux, this is {sys.platform}")
    if os.geteuid() != 0:
        raise NetnsUnavailable("network namespaces need root (run the netns tests as root, as CI does)")
    if shutil.which("ip") is None:
        raise NetnsUnavailable("the 'ip' command (iproute2) is not installed")
    probe = f"pomona-probe-{os.getpid()}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if res.returncode != 0:
        raise NetnsUnavailable(f"'ip netns add' failed: {res.stderr.strip()}")
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)


def remove_stale() -> list[str]:
    """Delete ``pomona-gpu-<pid>`` / ``pomona-robot-<pid>`` namespaces whose process is gone (a run
    that was killed before it could clean up); returns their names."""
    import re

    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    stale = []
    for line in out.splitlines():
        m = re.match(r"^(pomona-(?:gpu|robot)-(\d+))\b", line.strip())
        if m and not Path(f"/proc/{m.group(2)}").exists():
            subprocess.run(["ip", "netns", "del", m.group(1)], capture_output=True)
            stale.append(m.group(1))
    return stale


def _ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")


@dataclass
class TwoHosts:
    """The two namespaces, the link between them and the console link. See the module doc."""

    tag: str = field(default_factory=lambda: str(os.getpid()))
    subnet: int | None = None  # the n of 10.231.n.0/29; default from the pid
    lease_ms: int = 1000
    workdir: Path | None = None

    def __post_init__(self) -> None:
        if self.subnet is None:
            self.subnet = 16 + int(self.tag) % 224 if self.tag.isdigit() else 16 + sum(map(ord, self.tag)) % 224
        n = self.subnet
        self.gpu_ns, self.robot_ns = f"pomona-gpu-{self.tag}", f"pomona-robot-{self.tag}"
        self.gpu_if, self.robot_if = f"pg{self.tag}"[:15], f"pr{self.tag}"[:15]
        self.console_if, self.robot_console_if = f"pc{self.tag}"[:15], f"pk{self.tag}"[:15]
        self.gpu_ip, self.robot_ip = f"10.231.{n}.1", f"10.231.{n}.2"
        self.console_ip, self.robot_console_ip = f"10.231.{n}.5", f"10.231.{n}.6"
        self._created: list[str] = []
        self._own_workdir = self.workdir is None

    # ------------------------------------------------------------------ lifecycle
    def create(self) -> TwoHosts:
        check_available()
        remove_stale()
        if self.workdir is None:
            self.workdir = Path(tempfile.mkdtemp(prefix=f"pomona-netns-{self.tag}-"))
        try:
            for ns in (self.gpu_ns, self.robot_ns):
                _ip("netns", "add", ns)
                self._created.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            # the cross-host link: gpu <-> robot
            _ip("link", "add", self.gpu_if, "type", "veth", "peer", "name", self.robot_if)
            _ip("link", "set", self.gpu_if, "netns", self.gpu_ns)
            _ip("link", "set", self.robot_if, "netns", self.robot_ns)
            _ip("-n", self.gpu_ns, "addr", "add", f"{self.gpu_ip}/30", "dev", self.gpu_if)
            _ip("-n", self.robot_ns, "addr", "add", f"{self.robot_ip}/30", "dev", self.robot_if)
            _ip("-n", self.gpu_ns, "link", "set", self.gpu_if, "up")
            _ip("-n", self.robot_ns, "link", "set", self.robot_if, "up")
            # the console link: root namespace <-> robot
            _ip("link", "add", self.console_if, "type", "veth", "peer", "name", self.robot_console_if)
            self._created.append(f"link:{self.console_if}")
            _ip("link", "set", self.robot_console_if, "netns", self.robot_ns)
            _ip("addr", "add", f"{self.console_ip}/30", "dev", self.console_if)
            _ip("-n", self.robot_ns, "addr", "add", f"{self.robot_console_ip}/30", "dev", self.robot_console_if)
            _ip("link", "set", self.console_if, "up")
            _ip("-n", self.robot_ns, "link", "set", self.robot_console_if, "up")
        except BaseException:
            self.remove()
            raise
        return self

    def remove(self) -> None:
        """Delete what was created (namespaces take their veth ends with them). Never raises."""
        for item in reversed(self._created):
            if item.startswith("link:"):
                subprocess.run(["ip", "link", "del", item[5:]], capture_output=True)
            else:
                subprocess.run(["ip", "netns", "del", item], capture_output=True)
        self._created.clear()
        if self._own_workdir and self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> TwoHosts:
        return self.create()

    def __exit__(self, *_exc: object) -> None:
        self.remove()

    def exists(self) -> bool:
        out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        return any(line.split()[0] in (self.gpu_ns, self.robot_ns) for line in out.splitlines() if line.strip())

    # ------------------------------------------------------------------ the link
    def set_link(self, up: bool) -> None:
        """Take the cross-host link down (both ends lose carrier) or bring it back."""
        _ip("-n", self.robot_ns, "link", "set", self.robot_if, "up" if up else "down")

    # ------------------------------------------------------------------ zenoh
    @property
    def router_endpoint_for_gpu(self) -> str:
        return f"tcp/{self.robot_ip}:{ROUTER_PORT}"

    @property
    def router_endpoint_for_robot(self) -> str:
        return f"tcp/127.0.0.1:{ROUTER_PORT}"

    @property
    def router_endpoint_for_console(self) -> str:
        return f"tcp/{self.robot_console_ip}:{ROUTER_PORT}"

    def _zenoh_common(self) -> dict:
        # Shared memory off: namespaces share /dev/shm, so zenoh would hand large payloads over
        # shared memory and only a descriptor would cross the veth. Two real hosts cannot.
        return {"transport": {"link": {"tx": {"lease": self.lease_ms, "keep_alive": 4}},
                              "shared_memory": {"enabled": False}},
                "scouting": {"multicast": {"enabled": False}}}

    def client_config_file(self, endpoint: str) -> Path:
        assert self.workdir is not None, "create() first"
        conf = {"mode": "client",
                "connect": {"endpoints": [endpoint], "timeout_ms": -1, "exit_on_failure": False,
                            "retry": {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}},
                **self._zenoh_common()}
        path = self.workdir / f"client-{endpoint.replace('/', '_').replace(':', '_')}.json5"
        path.write_text(json.dumps(conf, indent=1), encoding="utf-8")
        return path

    def router_config_file(self) -> Path:
        assert self.workdir is not None, "create() first"
        conf = {"mode": "router", "listen": {"endpoints": [f"tcp/0.0.0.0:{ROUTER_PORT}"]}, **self._zenoh_common()}
        path = self.workdir / "router.json5"
        path.write_text(json.dumps(conf, indent=1), encoding="utf-8")
        return path

    def client_env(self, endpoint: str, base: dict[str, str] | None = None) -> dict[str, str]:
        env = dict(os.environ if base is None else base)
        env.update(POMONA_ZENOH_MODE="client", POMONA_ZENOH_CONNECT=endpoint, POMONA_ZENOH_MULTICAST="0",
                   POMONA_ZENOH_CONFIG=str(self.client_config_file(endpoint)), PYTHONUNBUFFERED="1")
        return env

    def console_config(self) -> TransportConfig:
        """For a zenoh session in this (root) namespace: a client of the router over the console link."""
        return TransportConfig(mode="client", connect=(self.router_endpoint_for_console,), multicast_scouting=False,
                               config_file=str(self.client_config_file(self.router_endpoint_for_console)))

    def popen(self, ns: str, cmd: list[str], env: dict[str, str], **kw: object) -> subprocess.Popen:
        """Start ``cmd`` inside namespace ``ns`` (``ip netns exec`` execs it: the pid is the process's)."""
        return subprocess.Popen(["ip", "netns", "exec", ns, *cmd], env=env, **kw)  # type: ignore[call-overload]

    def start_router(self, log_path: Path | None = None) -> subprocess.Popen:
        out = log_path.open("w") if log_path is not None else subprocess.DEVNULL
        return self.popen(self.robot_ns, [sys.executable, "-m", "pomona.cli", "router", "--config",
                                          str(self.router_config_file())],
                          dict(os.environ, PYTHONUNBUFFERED="1"), stdout=out, stderr=subprocess.STDOUT,
                          start_new_session=True)

    def wait_router(self, timeout_s: float = 30.0) -> None:
        """Until the router accepts TCP on the console link."""
        import socket

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with socket.create_connection((self.robot_console_ip, ROUTER_PORT), timeout=1.0):
                    return
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the router in {self.robot_ns} did not listen within {timeout_s} s") from None
                time.sleep(0.2)


def netns_stack(hosts: TwoHosts, cfg: object, **kw: object) -> object:
    """A :class:`pomona.launch.Stack` whose services run in ``hosts``' namespaces."""
    from pomona.common.transport import LivenessWatcher, open_session

    from pomona.launch import ServiceSpec, Stack

    class NetnsStack(Stack):
        def _popen(self, spec: ServiceSpec, **kw: object) -> subprocess.Popen:
            on_gpu = spec.name in GPU_SERVICES
            ns = hosts.gpu_ns if on_gpu else hosts.robot_ns
            endpoint = hosts.router_endpoint_for_gpu if on_gpu else hosts.router_endpoint_for_robot
            return hosts.popen(ns, spec.command(), hosts.client_env(endpoint, self.env()), **kw)

        def start(self) -> None:
            self._session = open_session(hosts.console_config())
            self._watcher = LivenessWatcher(self._session, self.ks, self._on_health)
            if self.log_dir is not None:
                self.log_dir.mkdir(parents=True, exist_ok=True)
            for spec in self.specs:
                self._spawn(spec)

    return NetnsStack(cfg, **kw)  # type: ignore[arg-type]
