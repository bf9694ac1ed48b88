"""``pomona up``: start every service as its own process, show their health, stop them all cleanly.

In sim (the default) the processes are the twin (``pomona sim``), ``camera --driver sim``,
``perception``, ``planner``, ``arm --driver sim`` and ``orchestrator``. With ``--hardware`` the
twin is left out and the camera and arm use their ``realsense`` and ``kortex`` drivers. Every
process gets the same ``POMONA_ROBOT_ID`` and zenoh settings (``POMONA_ZENOH_*``: peer mode on
loopback by default, or a router if configured). Health comes from liveliness tokens
(``ks.health(<service>)``). Ctrl-C or SIGTERM sends SIGTERM to every child (the orchestrator
first, the twin last), waits, then kills what is left.

The :class:`Stack` class is what ``pomona demo``, ``pomona bench harvest`` and the end-to-end
test use to run the same processes.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from pomona.common.keys import KeySpace
from pomona.common.service import StopOnSignals
from pomona.common.transport import LivenessWatcher, open_session

SERVICE_ORDER = ("sim", "camera", "perception", "planner", "arm", "orchestrator")


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    args: tuple[str, ...]  # after ``pomona``: the subcommand and its flags

    def command(self) -> list[str]:
        return [sys.executable, "-m", "pomona.cli", *self.args]


@dataclass(frozen=True)
class StackConfig:
    robot_id: str = "default"
    hardware: bool = False
    seed: int | None = 1
    scene_file: str | None = None
    perception: str = "model"  # model | oracle
    time_factor: float = 0.0
    orchestrator: bool = True
    orchestrator_args: tuple[str, ...] = ()
    extra: dict[str, tuple[str, ...]] = field(default_factory=dict)  # more flags per service
    log_dir: str | None = None
    echo: tuple[str, ...] = SERVICE_ORDER  # whose output goes to the console
    show_health: bool = True  # print a line when a service's liveliness changes

    def __post_init__(self) -> None:
        if self.perception not in ("model", "oracle"):
            raise ValueError(f"perception must be 'model' or 'oracle', got {self.perception!r}")
        if self.time_factor < 0:
            raise ValueError("time_factor must be >= 0")


def station_flags(cfg: StackConfig) -> dict[str, tuple[str, ...]]:
    """In sim, the scene's station (base pose, box, start pose) as flags for the planner and the
    orchestrator, so a hand-written scene with its own station is planned for correctly."""
    if cfg.hardware:
        return {}
    from pomona.sim import scene as sim_scene

    if cfg.scene_file:
        st = sim_scene.load_scene(cfg.scene_file).station
    else:
        from pomona.sim.generate import generate_scene

        st = generate_scene(cfg.seed if cfg.seed is not None else 1).station
    bx, by, bz = (f"{v:.6f}" for v in st.base_m)
    box = tuple(f"{v:.6f}" for v in st.box.centre_m)
    home = ",".join(f"{v:.6f}" for v in st.start_joints_rad)
    plat = (*(f"{v:.6f}" for v in st.platform_centre_xy_m),)
    half = (*(f"{v:.6f}" for v in st.platform_half_m),)
    return {"planner": ("--base-xyz", bx, by, bz, "--base-yaw", f"{st.base_yaw_rad:.6f}", "--box-xyz", *box,
                        "--platform-centre-xy", *plat, "--platform-half", *half),
            "orchestrator": ("--home-joints", home, "--base-xyz", f"{bx},{by},{bz}")}


def plan_services(cfg: StackConfig) -> list[ServiceSpec]:
    """The processes of one robot, in start order (a function of the config and, in sim, the scene)."""
    rid = ("--robot-id", cfg.robot_id)
    station = station_flags(cfg)
    specs: list[ServiceSpec] = []
    if not cfg.hardware:
        scene = ("--scene", cfg.scene_file) if cfg.scene_file else ("--seed", str(cfg.seed if cfg.seed is not None else 1))
        specs.append(ServiceSpec("sim", ("sim", *rid, *scene)))
    specs.append(ServiceSpec("camera", ("camera", *rid, "--driver", "realsense" if cfg.hardware else "sim")))
    specs.append(ServiceSpec("perception", ("perception", *rid, "--mode", cfg.perception)))
    specs.append(ServiceSpec("planner", ("planner", *rid)))
    arm = ("arm", *rid, "--driver", "kortex") if cfg.hardware else ("arm", *rid, "--driver", "sim", "--time-factor",
                                                                      str(cfg.time_factor))
    specs.append(ServiceSpec("arm", arm))
    if cfg.orchestrator:
        orch = ("orchestrator", *rid, *cfg.orchestrator_args)
        if not cfg.hardware and "--judge" not in orch:
            orch = (*orch, "--judge")
        specs.append(ServiceSpec("orchestrator", orch))
    return [ServiceSpec(s.name, s.args + station.get(s.name, ()) + cfg.extra.get(s.name, ())) for s in specs]


class Stack:
    """The running processes of one robot, with their health."""

    def __init__(self, cfg: StackConfig, *, printer: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.ks = KeySpace(cfg.robot_id)
        self.specs = plan_services(cfg)
        self.procs: dict[str, subprocess.Popen] = {}
        self.print = printer or (lambda line: print(line, flush=True))
        self._threads: list[threading.Thread] = []
        self._logs: dict[str, IO[str]] = {}
        self._session = None
        self._watcher: LivenessWatcher | None = None
        self.log_dir = Path(cfg.log_dir) if cfg.log_dir else None

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["POMONA_ROBOT_ID"] = self.cfg.robot_id
        env.setdefault("MUJOCO_GL", "osmesa")
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def start(self) -> None:
        self._session = open_session()
        self._watcher = LivenessWatcher(self._session, self.ks, self._on_health)
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        for spec in self.specs:
            self._spawn(spec)

    def _popen(self, spec: ServiceSpec, **kw: Any) -> subprocess.Popen:
        """Start one service's process; subclasses change where (e.g. in a network namespace)."""
        return subprocess.Popen(spec.command(), env=self.env(), **kw)

    def _spawn(self, spec: ServiceSpec) -> None:
        proc = self._popen(spec, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                           start_new_session=True)
        self.procs[spec.name] = proc
        fh = None
        if self.log_dir is not None:
            fh = (self.log_dir / f"{spec.name}.log").open("w", encoding="utf-8")
            self._logs[spec.name] = fh
        th = threading.Thread(target=self._pump, args=(spec.name, proc, fh), daemon=True)
        th.start()
        self._threads.append(th)

    def _pump(self, name: str, proc: subprocess.Popen, fh: IO[str] | None) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if fh is not None:
                fh.write(line)
                fh.flush()
            if name in self.cfg.echo:
                self.print(line.rstrip("\n") if name == "orchestrator" and len(self.cfg.echo) == 1
                           else f"[{name}] {line.rstrip()}")

    def _on_health(self, service: str, up: bool) -> None:
        if self.cfg.show_health and (service in self.procs or service in SERVICE_ORDER):
            self.print(f"[up] {service} {'UP' if up else 'DOWN'}   up now: {', '.join(self.up())}")

    def up(self) -> list[str]:
        alive = self._watcher.alive() if self._watcher else frozenset()
        return [s for s in SERVICE_ORDER if s in alive]

    def wait_healthy(self, services: list[str] | None = None, timeout_s: float = 120.0) -> list[str]:
        """Wait until ``services`` (default: all but the orchestrator) are up; returns the missing."""
        assert self._watcher is not None
        wanted = services or [s.name for s in self.specs if s.name != "orchestrator"]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            missing = [s for s in wanted if not self._watcher.is_alive(s)]
            if not missing:
                return []
            dead = [s for s in missing if self.procs[s].poll() is not None]
            if dead:
                return dead
            time.sleep(0.2)
        return [s for s in wanted if not self._watcher.is_alive(s)]

    def exited(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def wait_for_exit(self, name: str, timeout_s: float | None = None) -> int | None:
        try:
            return self.procs[name].wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 8.0) -> dict[str, int]:
        """SIGTERM every child in reverse start order, wait, SIGKILL the rest; returns exit codes."""
        for spec in reversed(self.specs):
            p = self.procs.get(spec.name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int] = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.print(f"[up] {name} did not stop in {timeout_s:.0f} s: killed")
                p.kill()
                codes[name] = p.wait()
        for th in self._threads:
            th.join(1.0)
        for fh in self._logs.values():
            fh.close()
        if self._watcher is not None:
            self._watcher.undeclare()
        if self._session is not None:
            self._session.close()
            self._session = None
        return codes


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona up", description=__doc__.splitlines()[0])
    p.add_argument("--robot-id", default=os.environ.get("POMONA_ROBOT_ID", "default"))
    p.add_argument("--hardware", action="store_true", help="real camera (realsense) and arm (kortex), no twin")
    p.add_argument("--seed", type=int, default=1, help="sim: generated scene seed")
    p.add_argument("--scene", default=None, help="sim: a scene file instead of a generated one")
    p.add_argument("--perception", choices=("model", "oracle"), default="model")
    p.add_argument("--time-factor", type=float, default=1.0, help="sim arm: 1 = real time, 0 = as fast as possible")
    p.add_argument("--no-orchestrator", action="store_true", help="start the services only")
    p.add_argument("--logs", default=None, help="also write each service's output to DIR/<service>.log")
    p.add_argument("--quiet", action="store_true", help="show only health changes and the orchestrator")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = StackConfig(robot_id=args.robot_id, hardware=args.hardware, seed=args.seed, scene_file=args.scene,
                      perception=args.perception, time_factor=args.time_factor, orchestrator=not args.no_orchestrator,
                      log_dir=args.logs, echo=("orchestrator",) if args.quiet else SERVICE_ORDER)
    stop = threading.Event()
    signals = StopOnSignals(stop, "up").install()  # not Event.set() in the handler (see there)
    stack = Stack(cfg)
    print(f"[up] starting {', '.join(s.name for s in stack.specs)} (robot {cfg.robot_id}); Ctrl-C stops all",
          flush=True)
    stack.start()
    try:
        while not stop.wait(0.5):
            gone = {n: c for n, c in stack.exited().items() if n != "orchestrator"}
            if gone:
                print(f"[up] exited: {gone}; stopping the others", flush=True)
                break
    finally:
        codes = stack.stop()
        signals.restore()
        print(f"[up] stopped: {codes}", flush=True)
    return 0
