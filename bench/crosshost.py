"""``pomona bench crosshost``: frame latency and scene-update time across a network link.

Sets up two Linux network namespaces joined by a veth pair (``pomona.bench._netns``, needs
root): a "robot" namespace with the zenoh router, the twin and the camera (sim driver),
and a "gpu" namespace. Every process is a zenoh client of the router.

1. **Frame latency**: the camera publishes ``RgbdFrame`` s (640x480, raw); one subscriber
   runs in the gpu namespace (across the link) and one in the robot namespace (same host),
   at the same time. Latency = arrival ``time.time_ns()`` - ``frame.stamp_ns`` (the twin's
   render time; both namespaces share one kernel clock).
2. **Scene update**: a querier in the robot namespace (where the orchestrator runs) calls
   ``perception/update_scene`` ``--updates`` times, first with perception in the gpu
   namespace (across the link), then with perception in the robot namespace (same host).

Writes ``OUT/crosshost.json`` and prints a Markdown table (medians, p90, ratio).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pomona.bench._netns import TwoHosts

RID = "xhost"


def _q(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _stats(values: list[float]) -> dict[str, float | int | None]:
    return {"n": len(values), "median": _q(values, 50), "p90": _q(values, 90), "min": min(values) if values else None,
            "max": max(values) if values else None}


# --------------------------------------------------------------------------- roles run inside a namespace

def _role_frames(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="crosshost _frames")
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--timeout-s", type=float, default=120.0)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    import threading

    from pomona.common.keys import KeySpace
    from pomona.common.messages import RgbdFrame
    from pomona.common.transport import open_session, subscribe

    lat_ms: list[float] = []
    done = threading.Event()

    def on_frame(f: RgbdFrame) -> None:
        lat_ms.append((time.time_ns() - f.stamp_ns) / 1e6)
        if len(lat_ms) >= args.count:
            done.set()

    session = open_session()
    sub = subscribe(session, KeySpace(RID).camera_frame, RgbdFrame, on_frame)
    done.wait(args.timeout_s)
    sub.undeclare()
    session.close()
    Path(args.out).write_text(json.dumps({"latency_ms": lat_ms[: args.count]}))
    return 0 if len(lat_ms) >= args.count else 1


def _role_updates(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="crosshost _updates")
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    from pomona.common.keys import KeySpace
    from pomona.common.messages import SceneUpdateRequest, SceneUpdateSummary
    from pomona.common.transport import LivenessWatcher, open_session, query

    ks = KeySpace(RID)
    session = open_session()
    watcher = LivenessWatcher(session, ks)
    watcher.wait_for(["perception", "camera"], 180.0)
    wall_ms: list[float] = []
    own_ms: list[float] = []
    capture_ms: list[float] = []
    try:
        query(session, ks.perception_update_scene, SceneUpdateRequest("warmup"), SceneUpdateSummary, 60.0)
        for i in range(args.count):
            t0 = time.perf_counter()
            rep = query(session, ks.perception_update_scene, SceneUpdateRequest(f"u{i}"), SceneUpdateSummary, 60.0)
            wall_ms.append(1e3 * (time.perf_counter() - t0))
            if rep.timings_ms and "total" in rep.timings_ms:
                own_ms.append(float(rep.timings_ms["total"]))
            if rep.timings_ms and "capture" in rep.timings_ms:
                capture_ms.append(float(rep.timings_ms["capture"]))
    finally:
        watcher.undeclare()
        session.close()
    Path(args.out).write_text(json.dumps({"update_ms": wall_ms, "perception_total_ms": own_ms,
                                           "capture_ms": capture_ms}))
    return 0


# --------------------------------------------------------------------------- the driver

class Runner:
    def __init__(self, hosts: TwoHosts, out: Path) -> None:
        self.hosts, self.out = hosts, out
        self.procs: list[subprocess.Popen] = []

    def spawn(self, ns: str, name: str, args: list[str]) -> subprocess.Popen:
        h = self.hosts
        endpoint = h.router_endpoint_for_gpu if ns == h.gpu_ns else h.router_endpoint_for_robot
        env = h.client_env(endpoint)
        env.setdefault("MUJOCO_GL", "osmesa")
        env["POMONA_ROBOT_ID"] = RID
        log = (self.out / f"{name}.log").open("w")
        proc = h.popen(ns, [sys.executable, "-m", "pomona.cli", *args], env, stdout=log, stderr=subprocess.STDOUT,
                       start_new_session=True)
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            self.stop(p)


def _wait(proc: subprocess.Popen, timeout_s: float, what: str) -> None:
    try:
        code = proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise RuntimeError(f"{what} did not finish in {timeout_s:.0f} s") from None
    if code != 0:
        raise RuntimeError(f"{what} exited with {code}")


def run(args: argparse.Namespace) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = out / "zenoh"
    work.mkdir(exist_ok=True)
    with TwoHosts(workdir=work) as hosts:
        r = Runner(hosts, out)
        try:
            router = hosts.start_router(out / "router.log")
            r.procs.append(router)
            hosts.wait_router()
            robot, gpu = hosts.robot_ns, hosts.gpu_ns
            r.spawn(robot, "sim", ["sim", "--robot-id", RID, "--seed", str(args.seed), "--no-reachability"])
            r.spawn(robot, "camera", ["camera", "--robot-id", RID, "--driver", "sim", "--rate", str(args.rate)])
            print(f"[crosshost] frames: {args.frames} per subscriber, gpu-ns and robot-ns at once", flush=True)
            subs = {where: r.spawn(ns, f"frames-{where}", ["bench", "crosshost", "_frames", "--count",
                                                           str(args.frames), "--out", str(out / f"frames-{where}.json")])
                    for where, ns in (("cross_host", gpu), ("same_host", robot))}
            for where, p in subs.items():
                _wait(p, 300.0, f"the {where} frame subscriber")
            frames = {w: json.loads((out / f"frames-{w}.json").read_text())["latency_ms"] for w in subs}
            updates: dict[str, dict] = {}
            perception = ["perception", "--robot-id", RID, "--mode", args.perception, "--threads", "1"]
            for where, ns in (("cross_host", gpu), ("same_host", robot)):
                print(f"[crosshost] scene updates: {args.updates}, perception {where}", flush=True)
                perc = r.spawn(ns, f"perception-{where}", perception)
                q = r.spawn(robot, f"updates-{where}", ["bench", "crosshost", "_updates", "--count", str(args.updates),
                                                       "--out", str(out / f"updates-{where}.json")])
                _wait(q, 600.0, f"the {where} update querier")
                r.stop(perc)
                time.sleep(1.5)  # its liveliness token is gone before the next one comes up
                updates[where] = json.loads((out / f"updates-{where}.json").read_text())
        finally:
            r.stop_all()
    result = {
        "machine": f"{os.cpu_count()} CPU cores, Linux netns + veth (no real NIC)",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "perception_mode": args.perception,
        "frame_latency_ms": {w: _stats(v) for w, v in frames.items()},
        "scene_update_ms": {w: _stats(v["update_ms"]) for w, v in updates.items()},
        "perception_own_total_ms": {w: _stats(v["perception_total_ms"]) for w, v in updates.items()},
        "perception_capture_ms": {w: _stats(v["capture_ms"]) for w, v in updates.items()},
    }
    (out / "crosshost.json").write_text(json.dumps(result, indent=1))
    return result


def markdown(res: dict) -> str:
    def ratio(block: dict) -> str:
        a, b = block["cross_host"]["median"], block["same_host"]["median"]
        return f"{a / b:.2f}x" if a and b else "-"

    rows = ["| measure | same host (median / p90) | across the link (median / p90) | ratio of medians | n |",
            "|---|---|---|---|---|"]
    for name, key in (("frame latency, camera stamp -> subscriber (ms)", "frame_latency_ms"),
                      (f"scene update, query from robot ns ({res['perception_mode']} perception) (ms)",
                       "scene_update_ms"),
                      ("  of which inside perception (ms)", "perception_own_total_ms"),
                      ("  of which fetching the fresh frame from the camera (ms)", "perception_capture_ms")):
        b = res[key]
        s, c = b["same_host"], b["cross_host"]
        if s["median"] is None or c["median"] is None:
            continue
        rows.append(f"| {name} | {s['median']:.1f} / {s['p90']:.1f} | {c['median']:.1f} / {c['p90']:.1f} | "
                    f"{ratio(b)} | {s['n']} / {c['n']} |")
    return "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pomona bench crosshost", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=150, help="frames per subscriber")
    p.add_argument("--rate", type=float, default=30.0, help="camera publish rate (Hz)")
    p.add_argument("--updates", type=int, default=15, help="scene updates per placement of perception")
    p.add_argument("--perception", choices=("model", "oracle"), default="oracle")
    p.add_argument("--seed", type=int, default=4)
    p.add_argument("--out", default="runs/crosshost")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "_frames":
        return _role_frames(argv[1:])
    if argv and argv[0] == "_updates":
        return _role_updates(argv[1:])
    args = build_parser().parse_args(argv)
    res = run(args)
    print(markdown(res))
    print(f"[crosshost] wrote {Path(args.out) / 'crosshost.json'}")
    return 0
