"""The whole stack as separate processes on one seeded scene: apples end in the box.

Twin, camera (sim driver), perception (oracle: the twin's labels, so the test checks the
loop, not the model), planner, arm (sim driver) and orchestrator, each its own process,
talking only over zenoh on loopback.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    FsmState,
    OrchestratorCommand,
    OrchestratorReply,
    PlanningSceneSummary,
    SimGroundTruth,
    SimRequest,
)
from pomona.common.transport import LivenessWatcher, fetch_latest, open_session, query, subscribe
from pomona.services.orchestrator.records import read_attempts

from pomona.launch import SERVICE_ORDER, Stack, StackConfig

pytestmark = pytest.mark.slow

SEED = int(os.environ.get("POMONA_E2E_SEED", "4"))


def test_whole_stack_harvests_a_seeded_scene_into_the_box(tmp_path):
    records, summary = tmp_path / "attempts.jsonl", tmp_path / "summary.json"
    cfg = StackConfig(robot_id=f"t{os.getpid()}e2e", seed=SEED, perception="oracle", time_factor=0.0,
                      orchestrator_args=("--records", str(records), "--summary", str(summary), "--no-autostart",
                                         "--quiet", "--max-scene-updates", "4", "--views", "1",
                                         "--plan-timeout-s", "10"),  # a loaded CI machine plans slowly
                      log_dir=str(tmp_path / "logs"), echo=(), show_health=False)
    stack = Stack(cfg)
    stack.start()
    try:
        missing = stack.wait_healthy(timeout_s=180.0)
        assert not missing, f"not up: {missing}; logs in {tmp_path / 'logs'}"
        assert not stack.wait_healthy(["orchestrator"], 60.0)
        s = stack._session
        before = query(s, stack.ks.sim_ground_truth, SimRequest(action="ground_truth"), SimGroundTruth, 10.0)
        reachable = [a for a in before.apples if a.reachable]
        assert reachable, "the seeded scene must have reachable apples"
        assert not any(a.in_box for a in before.apples)
        # a late joiner gets the orchestrator's current state from its latched publisher
        idle = fetch_latest(s, stack.ks.orchestrator_state, FsmState, 5.0)
        assert idle is not None and idle.state == "IDLE"
        seen: list[str] = []
        states = subscribe(s, stack.ks.orchestrator_state, FsmState, lambda m: seen.append(m.state))
        rep = query(s, stack.ks.orchestrator_command, OrchestratorCommand("start"), OrchestratorReply, 10.0)
        assert rep.accepted
        code = stack.wait_for_exit("orchestrator", 600.0)
        assert code == 0, f"orchestrator exit {code}; see {tmp_path / 'logs' / 'orchestrator.log'}"
        after = query(s, stack.ks.sim_ground_truth, SimRequest(action="ground_truth"), SimGroundTruth, 10.0)
        deadline = time.monotonic() + 5.0  # the last state may still be in flight when the process has exited
        while (not seen or seen[-1] != "DONE") and time.monotonic() < deadline:
            time.sleep(0.05)
        states.undeclare()
        atts = read_attempts(records)
        placed = [a for a in atts if a["placed"]]
        assert placed, f"nothing placed: {[(a['outcome'], a['message']) for a in atts]}"
        # the thesis's states, in order, each published on its transition
        firsts = [seen.index(x) for x in ("SETUP", "HOME", "INIT", "GET_APPLE_POSE", "PLAN_AND_EXECUTE", "GRASP",
                                          "PLACE")]
        assert firsts == sorted(firsts) and seen[-1] == "DONE", seen
        in_box = [a for a in after.apples if a.in_box]
        assert len(in_box) == len(placed)  # the twin's box holds exactly the apples the records say
        assert {a["true_apple_id"] for a in placed} == {a.apple_id for a in in_box}
        assert all(a["truth_source"] == "sim_ground_truth" for a in atts)
        assert all(a["motion_time_s"] > 0 and a["robot_time_s"] > 0 for a in placed)
        # every contact the twin reported names the segment it happened in (a placed apple was touched)
        contacts = [c for a in placed for c in a["contacts"]]
        assert contacts and all(c["segment"] in {"to_pregrasp", "approach", "retreat", "to_box"} or
                                c["segment"].endswith("_escape") for c in contacts), {c["segment"] for c in contacts}
        # the planner's map is this run's (the orchestrator's run_id reached it through perception's
        # clouds) and fuses every scene update of the run
        run = json.loads(summary.read_text())
        want = min(16, len(run["stats"]["scene_updates"]))
        deadline = time.monotonic() + 10.0  # the planner fuses the last update on its own thread
        scene = fetch_latest(s, stack.ks.planner_scene, PlanningSceneSummary, 5.0)
        while scene is not None and scene.n_updates < want and time.monotonic() < deadline:
            time.sleep(0.2)
            scene = fetch_latest(s, stack.ks.planner_scene, PlanningSceneSummary, 5.0)
        assert scene is not None and run["run_id"] and scene.run_id == run["run_id"]
        assert scene.n_updates == want >= 1, (scene.n_updates, want)
    finally:
        codes = stack.stop()
    assert all(c == 0 for n, c in codes.items()), f"unclean exits: {codes}"


def test_pomona_up_starts_every_service_shows_health_and_stops_all_on_sigint(tmp_path):
    rid = f"t{os.getpid()}up"
    env = dict(os.environ, POMONA_ROBOT_ID=rid, MUJOCO_GL=os.environ.get("MUJOCO_GL", "osmesa"))
    proc = subprocess.Popen([sys.executable, "-m", "pomona.cli", "up", "--robot-id", rid, "--no-orchestrator",
                             "--perception", "oracle", "--seed", str(SEED), "--quiet"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    s = open_session()
    watcher = LivenessWatcher(s, KeySpace(rid))
    try:
        wanted = [n for n in SERVICE_ORDER if n != "orchestrator"]
        deadline = time.monotonic() + 180.0
        while not set(wanted) <= watcher.alive():
            assert proc.poll() is None, f"pomona up exited {proc.returncode}: {''.join(lines)[-3000:]}"
            assert time.monotonic() < deadline, f"not up: {set(wanted) - watcher.alive()}; {''.join(lines)[-3000:]}"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
        reader.join(5)
        out = "".join(lines)
        assert proc.returncode == 0, out[-3000:]
        assert "[up] arm UP" in out and "stopped:" in out
        deadline = time.monotonic() + 10
        while watcher.alive() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not watcher.alive(), f"still up after Ctrl-C: {watcher.alive()}"
        stopped = out.rsplit("stopped:", 1)[1]
        assert "killed" not in out, out[-2000:]
        assert all(f"'{n}': 0" in stopped for n in wanted), stopped
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        watcher.undeclare()
        s.close()


def test_orchestrator_reports_missing_services_and_gives_up(tmp_path):
    rid = f"t{os.getpid()}miss"
    summary = tmp_path / "s.json"
    proc = subprocess.run([sys.executable, "-m", "pomona.cli", "orchestrator", "--robot-id", rid, "--wait-services-s",
                           "2", "--summary", str(summary)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "waiting for services: arm, camera, perception, planner" in proc.stdout
    assert "services missing after 2 s: arm, camera, perception, planner" in proc.stdout
