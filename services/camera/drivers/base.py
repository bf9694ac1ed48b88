"""The camera driver interface (in the style of lerobot's cameras).

A driver is a source of :class:`~pomona.common.messages.RgbdFrame`: colour (RGB, uint8) with
depth aligned to it (uint16, ``depth_scale_m`` metres per unit, 0 = no depth), the colour
intrinsics, a capture stamp, a sequence number and, when known, the camera pose in the world
at capture (``camera_pose_world = None`` means *unknown*; it is never faked as identity).

Life cycle: ``start()``, then ``read()`` as often as wanted, then ``stop()``; drivers are also
context managers. ``read()`` blocks until the *next* frame exists and never returns the same
frame twice. Freshness: ``frame.stamp_ns`` is the capture time (ns since the Unix epoch, host
clock), :func:`frame_age_s` says how old a frame is, and :meth:`CameraDriver.capture_after`
returns the first frame captured strictly after a given time.

Each driver numbers its frames itself (``seq`` = 0, 1, 2, ... from ``start()``) and sets
``frame_id = "camera_color_optical_frame"`` and ``source`` to its name.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import ClassVar

from pomona.common.messages import RgbdFrame

FRAME_ID = "camera_color_optical_frame"


class CameraError(RuntimeError):
    """A camera driver could not deliver a frame; the message says which source and why."""


class CameraNotFound(CameraError):  # noqa: N818 (reads like FileNotFoundError)
    """The device or file a driver was asked to open does not exist."""


class FrameTimeout(CameraError):  # noqa: N818 (like transport.QueryTimeout)
    """No (fresh enough) frame arrived in time."""


class EndOfStream(CameraError):  # noqa: N818
    """A replay source has no more frames (and was not asked to loop)."""


def now_ns() -> int:
    return time.time_ns()


def frame_age_s(frame: RgbdFrame, at_ns: int | None = None) -> float:
    """Seconds between the frame's capture and ``at_ns`` (default: now)."""
    return ((now_ns() if at_ns is None else at_ns) - frame.stamp_ns) * 1e-9


class CameraDriver(ABC):
    """A source of RGB-D frames. Subclasses implement :meth:`_start`, :meth:`_read` and :meth:`_stop`."""

    name: ClassVar[str] = ""
    paced_by_source: ClassVar[bool] = True
    """True when frames come at the source's own rate (a device streaming at 30 fps), so the
    caller must keep reading; False when a frame is made on request (a twin render, a replay),
    so the caller paces its reads to the rate it wants."""
    default_read_timeout_s: ClassVar[float] = 2.0

    def __init__(self) -> None:
        self._started = False
        self._seq = 0
        self.last_frame: RgbdFrame | None = None

    # ---------------------------------------------------------------- life cycle

    def start(self) -> None:
        if self._started:
            return
        self._start()
        self._started = True
        self._seq = 0

    def stop(self) -> None:
        if not self._started:
            return
        self._started = False
        self._stop()

    @property
    def started(self) -> bool:
        return self._started

    def __enter__(self) -> CameraDriver:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------- frames

    def read(self, timeout_s: float = 5.0) -> RgbdFrame:
        """The next frame (blocking up to ``timeout_s``); raises :class:`FrameTimeout`, :class:`EndOfStream`."""
        if not self._started:
            raise CameraError(f"{self.name} driver: read() before start()")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        frame = self._read(timeout_s, self._seq)
        if frame.seq != self._seq or frame.frame_id != FRAME_ID or frame.source != self.name:
            raise CameraError(f"{self.name} driver built frame seq={frame.seq} frame_id={frame.frame_id!r} "
                              f"source={frame.source!r}; expected seq={self._seq}, {FRAME_ID!r}, {self.name!r}")
        self._seq += 1
        self.last_frame = frame
        return frame

    def capture_after(self, t_ns: int, timeout_s: float = 2.0) -> RgbdFrame:
        """The first frame whose capture stamp is strictly later than ``t_ns``."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise FrameTimeout(f"{self.name} driver: no frame captured after {t_ns} ns within {timeout_s:.3g} s")
            frame = self.read(left)
            if frame.stamp_ns > t_ns:
                return frame

    @abstractmethod
    def _start(self) -> None: ...

    @abstractmethod
    def _read(self, timeout_s: float, seq: int) -> RgbdFrame:
        """Build the next frame with ``seq``, ``frame_id=FRAME_ID`` and ``source=self.name``."""

    @abstractmethod
    def _stop(self) -> None: ...
