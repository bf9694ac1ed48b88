"""Pure safety checks of the arm service: limits, start state, one motion at a time, heartbeat.

Nothing here talks to a driver or zenoh. :func:`check_trajectory` raises :class:`SafetyViolation`
naming the joint, the sample and the limit that a trajectory breaks; the service answers such a
request with status REFUSED and that reason, and never moves.

Velocity and acceleration are checked twice: the values the trajectory declares, and the values
its samples imply (``|Δq|/Δt`` is the mean velocity over an interval, so it can never exceed the
true maximum of a limit-respecting motion; likewise ``|Δv|/Δt`` for the acceleration), so a
trajectory that declares zeros but jumps is refused too.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pomona.common import robot_description as rd
from pomona.common.messages import JointTrajectory


class SafetyViolation(ValueError):  # noqa: N818 (reads as what it is)
    """A trajectory the arm must not execute; ``code`` is a short machine-readable reason."""

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(f"{code}: {message}")


@dataclass(frozen=True)
class Limits:
    names: tuple[str, ...]
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray
    acceleration_rad_s2: np.ndarray

    @classmethod
    def gen3_lite(cls) -> Limits:
        return cls(rd.ARM_JOINT_NAMES, rd.lower_limits_rad(), rd.upper_limits_rad(),
                   rd.velocity_limits_rad_s(), rd.acceleration_limits_rad_s2())


@dataclass(frozen=True)
class SafetyConfig:
    start_tolerance_rad: float = 0.03  # trajectory start vs measured joints, per joint
    position_margin_rad: float = 1e-6
    velocity_tolerance: float = 0.02  # relative slack on velocity limits
    acceleration_tolerance: float = 0.05  # relative slack on acceleration limits
    max_duration_s: float = 120.0
    max_points: int = 20000

    def __post_init__(self) -> None:
        if not self.start_tolerance_rad > 0:
            raise ValueError("start_tolerance_rad must be positive")
        if self.velocity_tolerance < 0 or self.acceleration_tolerance < 0:
            raise ValueError("tolerances must be non-negative")


def _worst(excess: np.ndarray) -> tuple[int, int]:
    i, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
    return int(i), int(j)


def check_trajectory(traj: JointTrajectory, current_rad: np.ndarray, limits: Limits | None = None,
                     config: SafetyConfig | None = None) -> None:
    """Raise :class:`SafetyViolation` unless ``traj`` is safe to execute from ``current_rad``."""
    limits = limits or Limits.gen3_lite()
    cfg = config or SafetyConfig()
    names = tuple(traj.joint_names)
    if names != limits.names:
        raise SafetyViolation("joint_names", f"expected {list(limits.names)}, got {list(names)}")
    q = np.asarray(traj.positions_rad, dtype=float)
    v = np.asarray(traj.velocities_rad_s, dtype=float)
    a = np.asarray(traj.accelerations_rad_s2, dtype=float)
    t = np.asarray(traj.times_s, dtype=float)
    if q.shape[0] > cfg.max_points:
        raise SafetyViolation("too_long", f"{q.shape[0]} points, at most {cfg.max_points}")
    if traj.duration_s > cfg.max_duration_s:
        raise SafetyViolation("too_long", f"lasts {traj.duration_s:.1f} s, at most {cfg.max_duration_s:.1f} s")
    for arr, what in ((q, "positions"), (v, "velocities"), (a, "accelerations"), (t, "times")):
        if not np.isfinite(arr).all():
            raise SafetyViolation("not_finite", f"{what} contain NaN or inf")
    current = np.asarray(current_rad, dtype=float)
    if current.shape != (len(limits.names),):
        raise SafetyViolation("state", f"current joints have shape {current.shape}, expected ({len(limits.names)},)")

    off = np.abs(q[0] - current)
    if off.max() > cfg.start_tolerance_rad:
        j = int(np.argmax(off))
        raise SafetyViolation("start_mismatch", f"{names[j]} starts at {q[0, j]:.4f} rad but is at {current[j]:.4f} rad "
                              f"(|diff| {off[j]:.4f} > tolerance {cfg.start_tolerance_rad:.4f})")

    lo = limits.lower_rad - cfg.position_margin_rad
    hi = limits.upper_rad + cfg.position_margin_rad
    bad = np.maximum(lo - q, q - hi)
    if bad.max() > 0:
        i, j = _worst(bad)
        raise SafetyViolation("position_limit", f"{names[j]} = {q[i, j]:.4f} rad at t = {t[i]:.3f} s is outside "
                              f"[{limits.lower_rad[j]:.3f}, {limits.upper_rad[j]:.3f}]")

    vmax = limits.velocity_rad_s * (1.0 + cfg.velocity_tolerance) + 1e-9
    amax = limits.acceleration_rad_s2 * (1.0 + cfg.acceleration_tolerance) + 1e-9
    dt = np.diff(t)[:, None]
    checks = (
        ("velocity_limit", "declared velocity", np.abs(v), vmax, t),
        ("velocity_limit", "velocity implied by positions", np.abs(np.diff(q, axis=0)) / dt, vmax, t[1:]),
        ("acceleration_limit", "declared acceleration", np.abs(a), amax, t),
        ("acceleration_limit", "acceleration implied by velocities", np.abs(np.diff(v, axis=0)) / dt, amax, t[1:]),
    )
    for code, what, values, limit, times in checks:
        ratio = values / limit
        if ratio.max() > 1.0:
            i, j = _worst(ratio)
            unit = "rad/s" if code == "velocity_limit" else "rad/s^2"
            raise SafetyViolation(code, f"{what} of {names[j]} is {values[i, j]:.4f} {unit} at t = {times[i]:.3f} s, "
                                  f"limit {limit[j] - 1e-9:.4f}")


class ExecutionSlot:
    """At most one trajectory executes at a time: ``acquire`` is non-blocking."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._owner: str | None = None

    def acquire(self, owner: str) -> bool:
        with self._lock:
            if self._owner is not None:
                return False
            self._owner = owner
            return True

    def release(self, owner: str) -> None:
        with self._lock:
            if self._owner != owner:
                raise RuntimeError(f"slot is held by {self._owner!r}, not {owner!r}")
            self._owner = None

    @property
    def owner(self) -> str | None:
        with self._lock:
            return self._owner


class HeartbeatWatchdog:
    """Expires when no :meth:`beat` came for ``timeout_s`` (``timeout_s <= 0``: never expires).

    ``clock`` returns seconds (monotonic); tests pass a fake one.
    """

    def __init__(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.timeout_s = float(timeout_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._last = clock()

    def beat(self) -> None:
        with self._lock:
            self._last = self._clock()

    def silence_s(self) -> float:
        with self._lock:
            return self._clock() - self._last

    def expired(self) -> bool:
        return self.timeout_s > 0 and self.silence_s() > self.timeout_s
