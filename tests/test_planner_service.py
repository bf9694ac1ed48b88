"""The planner as its own process, queried over zenoh on loopback."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from pomona.bench import planner as bench
from pomona.common.keys import KeySpace
from pomona.common.messages import (
    AppleList,
    JointTrajectory,
    LabeledPointCloud,
    PixelClass,
    PlanError,
    PlanningSceneSummary,
    PlanReply,
    PlanRequest,
    StopRequest,
)
from pomona.common.transport import (
    Latest,
    QueryTimeout,
    RemoteError,
    TransportConfig,
    TypedPublisher,
    open_session,
    query,
)
from pomona.sim.generate import START_JOINTS_RAD, generate_scene


@pytest.mark.slow
def test_service_plans_and_rejects_bad_requests():
    rid = f"t{os.getpid()}p"
    ks = KeySpace(rid)
    proc = subprocess.Popen([sys.executable, "-m", "pomona.services.planner.service", "--robot-id", rid],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    session = open_session(TransportConfig.from_env())
    try:
        summary = Latest(session, ks.planner_scene, PlanningSceneSummary)
        q0 = np.array(START_JOINTS_RAD)
        deadline = time.monotonic() + 30
        while True:  # wait for the service to answer
            try:
                rep = query(session, ks.planner_plan, PlanRequest("j", q0, "joints", joints_rad=q0 + 0.1),
                            PlanReply, 5.0)
                break
            except Exception:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.5)
        assert rep.success and rep.segments and rep.segments[0].label == "to_goal"
        # bad requests: an apple that is not in the scene, a wrong schema, an unknown planner
        rep = query(session, ks.planner_plan, PlanRequest("a", q0, "apple", apple_id=5), PlanReply, 5.0)
        assert not rep.success and rep.error is PlanError.INVALID_REQUEST and "not in the planning scene" in rep.message
        with pytest.raises(RemoteError) as ei:
            query(session, ks.planner_plan, StopRequest("x"), PlanReply, 5.0)
        assert ei.value.reply.code == "bad_request"
        rep = query(session, ks.planner_plan, PlanRequest("p", q0, "joints", joints_rad=q0, planner="Foo"),
                    PlanReply, 5.0)
        assert rep.error is PlanError.INVALID_REQUEST and "unknown planner" in rep.message
        rep = query(session, ks.planner_plan,
                    PlanRequest("s", np.array([0.0, 2.6, -2.6, 0, 0, 0]), "joints", joints_rad=q0), PlanReply, 5.0)
        assert rep.error is PlanError.START_IN_COLLISION
        # a scene update: oracle clouds of a twin scene; then plan to an apple
        sc = generate_scene(1010)
        clouds, apples = bench.oracle_perception(sc)
        pubs = {ks.perception_cloud(PixelClass(int(c.class_id[0]))): TypedPublisher(
            session, ks.perception_cloud(PixelClass(int(c.class_id[0]))), LabeledPointCloud) for c in clouds}
        apples_pub = TypedPublisher(session, ks.perception_apples, AppleList)
        time.sleep(0.5)  # let the new publishers' routes settle before the first put
        end = time.monotonic() + 40
        s = None
        # (re)publish one perception update until the planner shows all of it: the first put on a fresh
        # publisher can go before its route exists, so a scene may be built without one of the clouds
        def complete(summ: PlanningSceneSummary | None) -> bool:
            return summ is not None and summ.n_apples == len(sc.apples) and summ.n_hard_voxels > 1000

        while time.monotonic() < end and not complete(s):
            for c in clouds:
                pubs[ks.perception_cloud(PixelClass(int(c.class_id[0])))].put(c)
            apples_pub.put(apples)
            try:
                s = summary.wait(8.0, newer_than=summary.count)
                while not complete(s):
                    s = summary.wait(4.0, newer_than=summary.count)
            except QueryTimeout:
                continue
        assert s is not None
        assert s.n_apples == len(sc.apples) and s.n_hard_voxels > 1000
        traj = Latest(session, ks.planner_trajectory, JointTrajectory)
        rep = query(session, ks.planner_plan, PlanRequest("x9", q0, "apple", apple_id=9, timeout_s=30.0),
                    PlanReply, 60.0)
        assert rep.success, rep.message
        assert [g.label for g in rep.segments] == ["to_pregrasp", "approach", "retreat"]
        np.testing.assert_allclose(rep.segments[0].positions_rad[0], q0)
        assert traj.wait(5.0).label in ("to_pregrasp", "approach", "retreat")
        rep = query(session, ks.planner_plan, PlanRequest("b9", rep.segments[-1].positions_rad[-1], "box",
                                                          apple_id=9, timeout_s=30.0), PlanReply, 60.0)
        assert rep.success and [g.label for g in rep.segments] == ["to_box"], rep.message
        # an apple out of reach: a clear refusal
        far = max(sc.apples, key=lambda a: np.linalg.norm(np.array(a.centre_m) - np.array(sc.station.base_m)))
        rep = query(session, ks.planner_plan, PlanRequest("f", q0, "apple", apple_id=far.apple_id), PlanReply, 60.0)
        assert not rep.success and rep.error is PlanError.NO_IK and f"apple {far.apple_id}" in rep.message
    finally:
        session.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out.decode()[-2000:]


@pytest.mark.slow
def test_an_apple_list_put_before_the_planner_subscribed_is_recovered_from_the_latched_value():
    """Perception's apple list was put before the planner existed (as after a planner restart, or when
    its subscriber's route is late on a loaded host), so pub/sub never delivers it; a plan request for
    one of its apples still finds it: the planner asks perception's latched publisher."""
    from pomona.common.transport import LatchedPublisher

    rid = f"t{os.getpid()}r"
    ks = KeySpace(rid)
    session = open_session(TransportConfig.from_env())
    sc = generate_scene(1010)
    clouds, apples = bench.oracle_perception(sc)
    latched = LatchedPublisher(session, ks.perception_apples, AppleList)
    latched.put(apples)  # nobody subscribes yet
    proc = subprocess.Popen([sys.executable, "-m", "pomona.services.planner.service", "--robot-id", rid],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        summary = Latest(session, ks.planner_scene, PlanningSceneSummary)
        pubs = {c.class_id[0]: TypedPublisher(session, ks.perception_cloud(PixelClass(int(c.class_id[0]))),
                                              LabeledPointCloud) for c in clouds}
        q0 = np.array(START_JOINTS_RAD)
        deadline = time.monotonic() + 40
        s = None
        while time.monotonic() < deadline and (s is None or s.n_hard_voxels <= 1000):  # clouds only, no apples
            for c in clouds:
                pubs[c.class_id[0]].put(c)
            try:
                s = summary.wait(4.0, newer_than=summary.count)
            except QueryTimeout:
                continue
        assert s is not None and s.n_hard_voxels > 1000 and s.n_apples == 0
        rep = query(session, ks.planner_plan, PlanRequest("r9", q0, "apple", apple_id=9, timeout_s=30.0),
                    PlanReply, 60.0)
        assert rep.success, rep.message
        assert summary.wait(5.0).n_apples == len(sc.apples)  # the recovered list is in the scene
    finally:
        session.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out.decode()[-2000:]
    assert b"recovered from perception's latched value" in out


@pytest.mark.slow
def test_a_branch_cloud_put_before_the_planner_subscribed_is_recovered_before_planning():
    """The branch cloud of an update was put before the planner existed; the other clouds and the
    apple list arrive. Before planning for an apple of that update the planner fetches the missing
    cloud from perception's latched publisher, so it does not plan through those branches."""
    from pomona.common.transport import LatchedPublisher

    rid = f"t{os.getpid()}c"
    ks = KeySpace(rid)
    session = open_session(TransportConfig.from_env())
    sc = generate_scene(1010)
    clouds, apples = bench.oracle_perception(sc)
    by_cls = {PixelClass(int(c.class_id[0])): c for c in clouds}
    pubs = {cls: LatchedPublisher(session, ks.perception_cloud(cls), LabeledPointCloud) for cls in by_cls}
    pubs[PixelClass.BRANCH].put(by_cls[PixelClass.BRANCH])  # nobody subscribes yet: lost for pub/sub
    apples_pub = TypedPublisher(session, ks.perception_apples, AppleList)
    proc = subprocess.Popen([sys.executable, "-m", "pomona.services.planner.service", "--robot-id", rid],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        summary = Latest(session, ks.planner_scene, PlanningSceneSummary)
        q0 = np.array(START_JOINTS_RAD)
        deadline = time.monotonic() + 40
        s = None
        while time.monotonic() < deadline and (s is None or s.n_apples != len(sc.apples)):
            for cls, c in by_cls.items():
                if cls is not PixelClass.BRANCH:
                    pubs[cls].put(c)
            apples_pub.put(apples)
            try:
                s = summary.wait(4.0, newer_than=summary.count)
            except QueryTimeout:
                continue
        assert s is not None and s.n_apples == len(sc.apples)
        without = s.n_hard_voxels  # wires only
        rep = query(session, ks.planner_plan, PlanRequest("c9", q0, "apple", apple_id=9, timeout_s=30.0),
                    PlanReply, 60.0)
        assert rep.success, rep.message
        end = time.monotonic() + 5.0  # the summary of the scene with the branches is put just after its swap
        while (summary.get() is None or summary.get().n_hard_voxels <= without + 1000) and time.monotonic() < end:
            time.sleep(0.05)
        assert summary.get().n_hard_voxels > without + 1000, (without, summary.get())
    finally:
        session.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out.decode()[-2000:]
    assert b"branch cloud of update seq" in out and b"recovered from perception's latched value" in out
