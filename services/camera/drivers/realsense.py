"""``realsense``: an Intel RealSense D435i through pyrealsense2 (imported here, lazily, only).

Streams colour ``rgb8`` and depth ``z16`` at 640x480 @ 30 fps (configurable), aligns depth to
colour with ``rs.align``, and reads the colour intrinsics and the depth scale from the
device's active profile. The camera pose comes from a ``pose_source`` (normally
:class:`~pomona.services.camera.pose.JointStatePose`: FK of the arm's newest joint state);
without one, or with no recent joint state, frames carry ``camera_pose_world = None``.

Stamps: a live device's frame timestamp when it is on the host clock (``global_time`` or
``system_time`` domain, which the D435i gives by default) and plausible; otherwise the host
time at which the frame set arrived.

:class:`RsPipeline` is the pyrealsense2 pipeline core (open, align, convert). The ``replay``
driver plays ``.bag``/``.db3`` files sensor by sensor instead (:mod:`.rs_playback`), because a
pipeline may drop pairs of a recording played at full speed. ``RealsenseDriver(device_file=...)``
runs the very same pipeline code path as a live device, on a recording (for tests without
hardware); like a live camera, it may skip frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pomona.common.messages import CameraIntrinsics, Pose, RgbdFrame

from .base import FRAME_ID, CameraDriver, CameraError, CameraNotFound, EndOfStream, FrameTimeout, now_ns

PoseSource = Callable[[], Pose | None]


def import_pyrealsense2() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise CameraError(f"pyrealsense2 is not importable ({exc}); install the 'realsense' extra and "
                          f"libusb-1.0-0") from None
    return rs


@dataclass(frozen=True)
class StreamRequest:
    width: int = 640
    height: int = 480
    fps: int = 30

    def describe(self) -> str:
        return f"{self.width}x{self.height} @ {self.fps} fps colour rgb8 + depth z16"


@dataclass
class RsFrames:
    color_rgb: np.ndarray
    depth: np.ndarray
    timestamp_ms: float
    host_clock: bool  # the timestamp is on the host clock (global_time / system_time domain)
    arrival_ns: int
    numbers: tuple[int, int]


def pair_tolerance_ms(fps: int) -> float:
    """Largest colour-depth timestamp gap of a true pair: a frame's nearest partner on another
    stream at ``fps`` is at most half a frame period away; the next one is a period away."""
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return 0.5 * 1000.0 / fps


def intrinsics_from_rs(intr: Any) -> CameraIntrinsics:
    return CameraIntrinsics(width=int(intr.width), height=int(intr.height), fx=float(intr.fx), fy=float(intr.fy),
                            cx=float(intr.ppx), cy=float(intr.ppy), model=str(intr.model.name),
                            coeffs=[float(c) for c in intr.coeffs])


def colour_formats(rs: Any) -> tuple[Any, ...]:
    """The colour stream formats :func:`to_rgb` converts."""
    return (rs.format.rgb8, rs.format.bgr8, rs.format.rgba8, rs.format.bgra8)


def to_rgb(rs: Any, color_frame: Any) -> np.ndarray:
    fmt = color_frame.get_profile().format()
    img = np.asanyarray(color_frame.get_data())
    if fmt == rs.format.rgb8:
        return np.ascontiguousarray(img)
    if fmt == rs.format.bgr8:
        return np.ascontiguousarray(img[:, :, ::-1])
    if fmt == rs.format.rgba8:
        return np.ascontiguousarray(img[:, :, :3])
    if fmt == rs.format.bgra8:
        return np.ascontiguousarray(img[:, :, 2::-1])
    raise CameraError(f"colour stream format {fmt} is not supported; expected rgb8, bgr8, rgba8 or bgra8")


class RsPipeline:
    """A pyrealsense2 pipeline with depth aligned to colour, from a live device or a recorded file."""

    def __init__(self, *, serial: str | None = None, device_file: str | None = None,
                 request: StreamRequest | None = StreamRequest(), repeat: bool = False,
                 real_time: bool = False) -> None:
        self.serial = serial
        self.device_file = device_file
        self.request = request
        self.repeat = repeat
        self.real_time = real_time
        self.intrinsics: CameraIntrinsics | None = None
        self.depth_scale_m = 0.0
        self.device_serial = ""
        self._rs: Any = None
        self._pipeline: Any = None
        self._align: Any = None
        self._playback: Any = None
        self._last_numbers: tuple[int, int] = (-1, -1)
        self._pair_tolerance_ms = 0.0

    def _wanted(self) -> str:
        what = self.request.describe() if self.request else "any colour + depth streams"
        if self.device_file:
            return f"recording {self.device_file!r} with {what}"
        return f"RealSense device{f' with serial {self.serial}' if self.serial else ''} streaming {what}"

    def open(self) -> None:
        rs = self._rs = import_pyrealsense2()
        cfg = rs.config()
        if self.device_file:
            cfg.enable_device_from_file(self.device_file, repeat_playback=self.repeat)
        else:
            connected = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
            if not connected or (self.serial and self.serial not in connected):
                raise CameraNotFound(f"no {self._wanted()} found; connected RealSense devices: "
                                     f"{', '.join(connected) or 'none'}")
            if self.serial:
                cfg.enable_device(self.serial)
        if self.request:
            r = self.request
            cfg.enable_stream(rs.stream.color, r.width, r.height, rs.format.rgb8, r.fps)
            cfg.enable_stream(rs.stream.depth, r.width, r.height, rs.format.z16, r.fps)
        else:
            cfg.enable_stream(rs.stream.color)
            cfg.enable_stream(rs.stream.depth)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            raise CameraNotFound(f"cannot start {self._wanted()}: {exc}") from None
        self._pipeline = pipeline
        device = profile.get_device()
        if self.device_file:
            self._playback = device.as_playback()
            self._playback.set_real_time(self.real_time)
        if device.supports(rs.camera_info.serial_number):
            self.device_serial = device.get_info(rs.camera_info.serial_number)
        self.intrinsics = intrinsics_from_rs(profile.get_stream(rs.stream.color).as_video_stream_profile()
                                             .get_intrinsics())
        self.depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)
        self._last_numbers = (-1, -1)
        fps = max(int(profile.get_stream(s).fps()) for s in (rs.stream.color, rs.stream.depth))
        self._pair_tolerance_ms = pair_tolerance_ms(fps)

    def next(self, timeout_s: float) -> RsFrames:
        """The next colour + aligned depth pair in which both frames are new."""
        rs = self._rs
        if self._pipeline is None:
            raise CameraError("RsPipeline.next() before open()")
        deadline = time.monotonic() + timeout_s
        while True:
            left_ms = int((deadline - time.monotonic()) * 1000)
            if left_ms <= 0:
                raise FrameTimeout(f"no frame set from {self._wanted()} within {timeout_s:.3g} s")
            # Short waits, so that the end of a recording is noticed at once.
            ok, frameset = self._pipeline.try_wait_for_frames(min(left_ms, 100))
            if not ok:
                if self._playback is not None and self._playback.current_status() == rs.playback_status.stopped:
                    raise EndOfStream(f"end of recording {self.device_file!r}")
                continue
            arrival = now_ns()
            color, depth = frameset.get_color_frame(), frameset.get_depth_frame()
            if not color or not depth:
                continue
            numbers = (int(color.get_frame_number()), int(depth.get_frame_number()))
            # Non-real-time playback can pair a new frame with the previous one of the other
            # stream; keep only sets where both frames are new.
            if numbers[0] == self._last_numbers[0] or numbers[1] == self._last_numbers[1]:
                continue
            # ... and it can pair colour k with depth k+1: keep only nearest partners
            if abs(float(color.get_timestamp()) - float(depth.get_timestamp())) > self._pair_tolerance_ms:
                continue
            self._last_numbers = numbers
            aligned = self._align.process(frameset)
            depth_aligned = aligned.get_depth_frame()
            domain = frameset.get_frame_timestamp_domain()
            return RsFrames(
                color_rgb=to_rgb(rs, aligned.get_color_frame()),
                depth=np.ascontiguousarray(np.asanyarray(depth_aligned.get_data()), dtype=np.uint16),
                timestamp_ms=float(frameset.get_timestamp()),
                host_clock=domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time),
                arrival_ns=arrival, numbers=numbers)

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None
                self._playback = None


class RealsenseDriver(CameraDriver):
    name = "realsense"
    paced_by_source = True

    def __init__(self, *, serial: str | None = None, request: StreamRequest = StreamRequest(),
                 pose_source: PoseSource | None = None, device_file: str | None = None,
                 real_time: bool = False, repeat: bool = False) -> None:
        """``device_file``: open a recording as the device; ``real_time`` plays it at its recorded
        pace (else as fast as it is read), ``repeat`` loops it."""
        super().__init__()
        self.request = request
        self.pose_source = pose_source
        self.live = device_file is None
        self._rs = RsPipeline(serial=serial, device_file=device_file, request=request, repeat=repeat,
                              real_time=real_time)

    @property
    def intrinsics(self) -> CameraIntrinsics | None:
        return self._rs.intrinsics

    def _start(self) -> None:
        self._rs.open()

    def _stop(self) -> None:
        self._rs.close()

    def _stamp(self, f: RsFrames) -> int:
        if self.live and f.host_clock:
            device_ns = int(f.timestamp_ms * 1e6)
            if f.arrival_ns - 2_000_000_000 < device_ns <= f.arrival_ns:
                return device_ns
        return f.arrival_ns

    def _read(self, timeout_s: float, seq: int) -> RgbdFrame:
        f = self._rs.next(timeout_s)
        pose = self.pose_source() if self.pose_source is not None else None
        return RgbdFrame(stamp_ns=self._stamp(f), seq=seq, frame_id=FRAME_ID, color=f.color_rgb, depth=f.depth,
                         depth_scale_m=self._rs.depth_scale_m, intrinsics=self._rs.intrinsics,
                         camera_pose_world=pose, source=self.name)
