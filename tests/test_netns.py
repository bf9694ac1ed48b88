"""Two hosts made real: perception in a "gpu" network namespace, everything else (router, twin,
camera, planner, arm, orchestrator) in a "robot" namespace, joined by a veth pair; every
service a zenoh client of the router. Needs root and ``ip netns`` (CI has both); skipped,
saying why, otherwise. The namespaces are created and removed by the test itself.

1. The full harvest (oracle perception, a seeded scene) works across the link.
2. The link goes down for a few seconds in the middle of a harvest: the orchestrator sees
   perception vanish (liveliness), reports it, holds the arm still, re-perceives and
   carries on when the link is back; no apple is lost from the records or picked twice.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pomona.common.messages import (
    FsmState,
    JointState,
    OrchestratorCommand,
    OrchestratorReply,
    SimGroundTruth,
    SimRequest,
)
from pomona.common.transport import LivenessWatcher, query, subscribe
from pomona.services.orchestrator.records import read_attempts
from support.netns import TwoHosts, netns_stack, require_netns

from pomona.launch import StackConfig

pytestmark = [pytest.mark.netns, pytest.mark.slow]

SEED = int(os.environ.get("POMONA_NETNS_SEED", "4"))
LINK_DOWN_S = 5.0


def _config(tmp: Path, rid: str) -> StackConfig:
    orch = ("--records", str(tmp / "attempts.jsonl"), "--summary", str(tmp / "summary.json"), "--no-autostart",
            "--quiet", "--views", "4", "--max-scene-updates", "6")  # a survey of 4 views, then 2 updates to pick
    return StackConfig(robot_id=rid, seed=SEED, perception="oracle", time_factor=0.0, orchestrator_args=orch,
                       log_dir=str(tmp / "logs"), echo=())


def _netns_of(pid: int) -> str:
    return subprocess.run(["ip", "netns", "identify", str(pid)], capture_output=True, text=True).stdout.strip()


def _link_bytes(hosts: TwoHosts) -> tuple[int, int]:
    """(tx, rx) bytes of the robot's end of the cross-host link."""
    stats = f"/sys/class/net/{hosts.robot_if}/statistics"
    out = subprocess.run(["ip", "netns", "exec", hosts.robot_ns, "cat", f"{stats}/tx_bytes", f"{stats}/rx_bytes"],
                         capture_output=True, text=True, check=True).stdout.split()
    return int(out[0]), int(out[1])


class Harvest:
    """Router + stack in the two namespaces, with the console's view of states and joints."""

    def __init__(self, hosts: TwoHosts, tmp: Path, rid: str) -> None:
        self.hosts, self.tmp = hosts, tmp
        self.router = hosts.start_router(tmp / "router.log")
        hosts.wait_router()
        self.stack = netns_stack(hosts, _config(tmp, rid))
        self.stack.start()
        s = self.stack._session
        self.lock = threading.Lock()
        self.states: list[tuple[float, FsmState]] = []
        self.joints: list[tuple[float, np.ndarray]] = []
        self.health: list[tuple[float, str, bool]] = []
        self._subs = [subscribe(s, self.stack.ks.orchestrator_state, FsmState, self._on_state),
                      subscribe(s, self.stack.ks.arm_joint_state, JointState, self._on_joints)]
        self._watch = LivenessWatcher(s, self.stack.ks, self._on_health)

    def _on_state(self, m: FsmState) -> None:
        with self.lock:
            self.states.append((time.monotonic(), m))

    def _on_joints(self, m: JointState) -> None:
        with self.lock:
            self.joints.append((time.monotonic(), np.asarray(m.position_rad[:6], float)))

    def _on_health(self, service: str, up: bool) -> None:
        with self.lock:
            self.health.append((time.monotonic(), service, up))

    def truth(self) -> SimGroundTruth:
        return query(self.stack._session, self.stack.ks.sim_ground_truth, SimRequest(action="ground_truth"),
                     SimGroundTruth, 10.0)

    def start(self) -> SimGroundTruth:
        missing = self.stack.wait_healthy(timeout_s=180.0)
        assert not missing, f"not up: {missing}; logs in {self.tmp / 'logs'}"
        assert not self.stack.wait_healthy(["orchestrator"], 60.0)
        before = self.truth()
        query(self.stack._session, self.stack.ks.orchestrator_command, OrchestratorCommand("start"),
              OrchestratorReply, 10.0)
        return before

    def wait_state(self, name: str, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                hit = [t for t, m in self.states if m.state == name]
            if hit:
                return hit[0]
            if self.stack.procs["orchestrator"].poll() is not None:
                break
            time.sleep(0.05)
        pytest.fail(f"the orchestrator never reached {name}; states: {[m.state for _, m in self.states]}")

    def finish(self, timeout_s: float = 400.0) -> int | None:
        return self.stack.wait_for_exit("orchestrator", timeout_s)

    def close(self) -> dict[str, int]:
        for sub in self._subs:
            sub.undeclare()
        self._watch.undeclare()
        codes = self.stack.stop()
        self.router.terminate()
        try:
            self.router.wait(10)
        except subprocess.TimeoutExpired:
            self.router.kill()
            self.router.wait()
        return codes


def _check_records_against_the_twin(tmp: Path, after: SimGroundTruth) -> list[dict]:
    atts = read_attempts(tmp / "attempts.jsonl")
    assert atts, "no attempt records"
    ids = [a["attempt_id"] for a in atts]
    assert len(set(ids)) == len(ids), f"attempt ids repeat: {ids}"
    placed = [a for a in atts if a["placed"]]
    placed_true = [a["true_apple_id"] for a in placed]
    assert len(set(placed_true)) == len(placed_true), f"an apple was placed twice: {placed_true}"
    in_box = {a.apple_id for a in after.apples if a.in_box}
    assert set(placed_true) == in_box, f"records say placed {sorted(placed_true)}, the twin's box holds {sorted(in_box)}"
    # every apple that left its tree (picked) shows up in a record
    picked = {a.apple_id for a in after.apples if a.picked or a.in_box}
    recorded = {a["true_apple_id"] for a in atts if a.get("true_apple_id") is not None}
    assert picked <= recorded, f"apples moved by the arm but missing from the records: {sorted(picked - recorded)}"
    return atts


@pytest.fixture
def hosts(tmp_path: Path):
    require_netns()
    (tmp_path / "zenoh").mkdir()
    with TwoHosts(workdir=tmp_path / "zenoh") as h:
        yield h
    assert not h.exists(), "the namespaces were not removed"


def test_full_harvest_across_two_namespaces(hosts: TwoHosts, tmp_path: Path) -> None:
    run = Harvest(hosts, tmp_path, f"t{os.getpid()}ns")
    codes: dict[str, int] = {}
    try:
        tx0, rx0 = _link_bytes(hosts)
        before = run.start()
        assert not any(a.in_box for a in before.apples)
        # each service runs where it should
        for name, proc in run.stack.procs.items():
            want = hosts.gpu_ns if name == "perception" else hosts.robot_ns
            assert _netns_of(proc.pid) == want, f"{name} runs in {_netns_of(proc.pid)!r}, expected {want}"
        code = run.finish()
        assert code == 0, f"orchestrator exit {code}; see {tmp_path / 'logs' / 'orchestrator.log'}"
        after = run.truth()
        atts = _check_records_against_the_twin(tmp_path, after)
        assert any(a["placed"] for a in atts), f"nothing placed: {[(a['outcome'], a['message']) for a in atts]}"
        # the camera's frames went to perception across the veth, and its clouds and apples came back
        tx, rx = _link_bytes(hosts)
        assert tx - tx0 > 1_000_000 and rx - rx0 > 10_000, (tx - tx0, rx - rx0)
    finally:
        codes = run.close()
    assert all(c == 0 for c in codes.values()), f"unclean exits: {codes}"


def test_link_down_mid_harvest_holds_the_arm_and_carries_on(hosts: TwoHosts, tmp_path: Path) -> None:
    run = Harvest(hosts, tmp_path, f"t{os.getpid()}nf")
    codes: dict[str, int] = {}
    try:
        run.start()
        # the arm is moving on a decision that came from perception: cut the link now
        run.wait_state("PLAN_AND_EXECUTE", 240.0)
        t_down = time.monotonic()
        hosts.set_link(False)
        time.sleep(LINK_DOWN_S)
        t_up = time.monotonic()
        hosts.set_link(True)
        code = run.finish()
        assert code == 0, f"orchestrator exit {code}; see {tmp_path / 'logs' / 'orchestrator.log'}"
        after = run.truth()
        with run.lock:
            states = list(run.states)
            joints = list(run.joints)
            health = list(run.health)

        # 1. liveliness: perception went down after the cut and came back after the repair
        downs = [t for t, s, up in health if s == "perception" and not up and t >= t_down]
        assert downs, f"the console never saw perception go down: {health}"
        ups = [t for t, s, up in health if s == "perception" and up and t > downs[0]]
        assert ups and ups[0] >= t_up, (f"perception did not come back after the link: {health}; down at {t_down:.3f}, "
                                        f"up at {t_up:.3f}; states {[(round(t, 3), m.state, m.detail) for t, m in states]}")
        # (the orchestrator's own token goes when it exits at the end, with status 0)
        assert all(not (t >= t_down and s not in ("perception", "orchestrator") and not up) for t, s, up in health), \
            f"a robot-side service went down: {health}"

        # 2. the orchestrator reported it
        waits = [(t, m) for t, m in states if m.state == "WAIT_SERVICES" and "perception" in m.detail]
        assert waits, f"no WAIT_SERVICES for perception: {[(m.state, m.detail) for _, m in states]}"
        t_wait = waits[0][0]
        assert t_down <= t_wait <= t_up + 3.0
        leave = next((t for t, m in states if t > t_wait and m.state != "WAIT_SERVICES"), None)
        assert leave is not None and leave >= ups[0] - 0.5

        # 3. no stale decision moves the arm: still from shortly after the stop until the services are back
        held = [q for t, q in joints if t_wait + 1.0 <= t <= leave]
        assert len(held) > 10, "no joint states while waiting"
        drift = float(np.max(np.abs(np.asarray(held) - held[0])))
        assert drift < 1e-3, f"the arm moved {drift:.4f} rad while perception was gone"
        after_states = [m.state for t, m in states if t >= leave]
        assert after_states[0] == "SETUP", after_states[:5]
        if "PLAN_AND_EXECUTE" in after_states:  # it re-perceived before planning again
            assert "INIT" in after_states[: after_states.index("PLAN_AND_EXECUTE")], after_states

        # 4. it carried on to the end, and the records match the twin
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["final_state"] == "DONE", summary
        atts = _check_records_against_the_twin(tmp_path, after)
        before_wait = [m for t, m in states if t < t_wait]
        if before_wait and before_wait[-1].apple_id is not None and before_wait[-1].state in ("GRASP", "PLACE"):
            # with the apple in the hand the try needs no perception: it went on and is recorded as it
            # ended (checked above against the twin's box), and only then did the machine wait
            rec = next((a for a in atts if a["attempt_id"] == before_wait[-1].attempts), None)
            assert rec is not None and rec["outcome"] in ("placed", "place_failed", "grasp_failed"), \
                (before_wait[-1], rec)
        elif before_wait and before_wait[-1].apple_id is not None:  # a try was in flight: it is recorded
            aborted = [a for a in atts if a["outcome"] == "aborted" and "perception" in a["message"]]
            assert aborted, f"the interrupted try is not recorded: {[(a['outcome'], a['message']) for a in atts]}"
    finally:
        codes = run.close()
    assert all(c == 0 for c in codes.values()), f"unclean exits: {codes}"
