"""Pure safety checks of the arm service."""

from __future__ import annotations

import numpy as np
import pytest
from pomona.common import robot_description as rd
from pomona.common.messages import JointTrajectory
from pomona.services.arm.safety import (
    ExecutionSlot,
    HeartbeatWatchdog,
    SafetyConfig,
    SafetyViolation,
    check_trajectory,
)
from traj_helpers import cosine_trajectory

HOME = np.array(rd.NAMED_POSES["home"])


def _with(traj: JointTrajectory, **arrays) -> JointTrajectory:
    fields = dict(label=traj.label, joint_names=list(traj.joint_names), times_s=traj.times_s,
                  positions_rad=traj.positions_rad, velocities_rad_s=traj.velocities_rad_s,
                  accelerations_rad_s2=traj.accelerations_rad_s2)
    fields.update(arrays)
    return JointTrajectory(**fields)


def test_a_limit_respecting_trajectory_passes():
    traj = cosine_trajectory(HOME, HOME + np.array([0.5, 0.2, -0.3, 0.4, 0.3, 1.0]), n=200)
    check_trajectory(traj, HOME)


def test_the_slowest_joint_sets_the_test_trajectory_and_it_is_near_its_limits():
    # the check is not vacuous: this trajectory is within 10 % of joint_3's acceleration limit
    traj = cosine_trajectory(HOME, HOME + np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0]), n=400, slack=0.9)
    ratio = np.abs(traj.accelerations_rad_s2[:, 2]).max() / rd.acceleration_limits_rad_s2()[2]
    assert 0.85 < ratio <= 0.9 + 1e-9
    check_trajectory(traj, HOME)


def test_start_away_from_the_current_state_is_refused():
    traj = cosine_trajectory(HOME, HOME + 0.3)
    with pytest.raises(SafetyViolation, match="start_mismatch: joint_2 starts at"):
        check_trajectory(traj, HOME + np.array([0, 0.05, 0, 0, 0, 0]))
    check_trajectory(traj, HOME + 0.02)  # within the default 0.03 rad tolerance
    with pytest.raises(SafetyViolation, match="start_mismatch"):
        check_trajectory(traj, HOME + 0.02, config=SafetyConfig(start_tolerance_rad=0.01))


def test_position_limit():
    q1 = HOME.copy()
    q1[2] = 2.7  # joint_3 upper limit 2.61
    traj = cosine_trajectory(HOME, q1)
    with pytest.raises(SafetyViolation, match=r"position_limit: joint_3 = 2.7000 rad .* outside \[-2.610, 2.610\]"):
        check_trajectory(traj, HOME)


def test_declared_velocity_over_the_limit():
    traj = cosine_trajectory(HOME, HOME + 0.3, slack=2.5)
    with pytest.raises(SafetyViolation, match=r"velocity_limit|acceleration_limit"):
        check_trajectory(traj, HOME)


def test_velocity_implied_by_positions_is_checked_even_when_declared_zero():
    traj = cosine_trajectory(HOME, HOME + np.array([1.0, 0, 0, 0, 0, 0]), duration_s=0.3)
    z = np.zeros_like(traj.velocities_rad_s)
    with pytest.raises(SafetyViolation, match="velocity_limit: velocity implied by positions of joint_1"):
        check_trajectory(_with(traj, velocities_rad_s=z, accelerations_rad_s2=z), HOME)


def test_acceleration_limits_declared_and_implied():
    traj = cosine_trajectory(HOME, HOME + np.array([0, 0, 0.4, 0, 0, 0]), n=200)
    a = traj.accelerations_rad_s2.copy()
    a[10, 2] = 0.5  # joint_3 limit 0.34
    with pytest.raises(SafetyViolation, match="acceleration_limit: declared acceleration of joint_3"):
        check_trajectory(_with(traj, accelerations_rad_s2=a), HOME)
    v = traj.velocities_rad_s.copy()
    v[100:, 2] += 0.05  # a velocity step: huge implied acceleration
    with pytest.raises(SafetyViolation, match="acceleration implied by velocities of joint_3"):
        check_trajectory(_with(traj, velocities_rad_s=v), HOME)


def test_wrong_joint_names_and_bad_state():
    traj = cosine_trajectory(HOME, HOME + 0.1)
    bad = JointTrajectory(label="x", joint_names=[f"j{i}" for i in range(6)], times_s=traj.times_s,
                          positions_rad=traj.positions_rad, velocities_rad_s=traj.velocities_rad_s,
                          accelerations_rad_s2=traj.accelerations_rad_s2)
    with pytest.raises(SafetyViolation, match="joint_names: expected"):
        check_trajectory(bad, HOME)
    with pytest.raises(SafetyViolation, match="current joints have shape"):
        check_trajectory(traj, HOME[:5])


def test_too_long_is_refused():
    traj = cosine_trajectory(HOME, HOME + 0.1, duration_s=200.0)
    with pytest.raises(SafetyViolation, match="too_long"):
        check_trajectory(traj, HOME)


def test_execution_slot_admits_one_owner():
    slot = ExecutionSlot()
    assert slot.acquire("a") and not slot.acquire("b") and slot.owner == "a"
    with pytest.raises(RuntimeError, match="held by 'a'"):
        slot.release("b")
    slot.release("a")
    assert slot.acquire("b")


def test_heartbeat_watchdog_with_a_fake_clock():
    now = [100.0]
    wd = HeartbeatWatchdog(0.5, clock=lambda: now[0])
    assert not wd.expired()
    now[0] += 0.4
    assert not wd.expired()
    wd.beat()
    now[0] += 0.45
    assert not wd.expired() and wd.silence_s() == pytest.approx(0.45)
    now[0] += 0.1
    assert wd.expired()
    never = HeartbeatWatchdog(0.0, clock=lambda: now[0])
    now[0] += 1e6
    assert not never.expired()


def test_bad_safety_config():
    with pytest.raises(ValueError, match="start_tolerance_rad"):
        SafetyConfig(start_tolerance_rad=0.0)
