"""Every frame of a RealSense recording, in order, depth aligned to colour (pyrealsense2 playback).

``rs.pipeline`` playback is built for live-like streaming: its syncer pairs whatever frames
are at hand, so at full speed (``set_real_time(False)``) it may pair colour k with depth k+1
and drop whole pairs (librealsense issue #1180; our fixture lost one pair in about 20 plays).
A replay must give every recorded pair, so :class:`RsPlayback` reads the playback device's
sensors directly, as librealsense's maintainers advise:

- each sensor's callback puts its frames in a bounded queue; with real-time playback off the
  SDK's playback thread waits while a queue is full, so a slow reader loses nothing;
- playback is paused while the sensors start: it begins with the first sensor started, and
  the first frames of a sensor started later were lost (a whole pair now and then, under load);
- colour and depth are paired by timestamp: the heads of the two queues form a pair when they
  are within half a frame period of each other (:func:`~.realsense.pair_tolerance_ms`), otherwise the older one has no partner and
  is counted in ``unpaired_frames`` and skipped;
- each pair becomes one composite frame (a ``rs.processing_block``) so that ``rs.align``
  aligns depth to colour exactly as it does for a live frameset.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import numpy as np
from pomona.common.messages import CameraIntrinsics

from .base import CameraError, CameraNotFound, EndOfStream, FrameTimeout, now_ns
from .realsense import (
    RsFrames,
    colour_formats,
    import_pyrealsense2,
    intrinsics_from_rs,
    pair_tolerance_ms,
    to_rgb,
)

QUEUE_FRAMES = 4  # frames held per stream before the playback thread waits
_PUT_POLL_S = 0.05  # how often a waiting sensor callback checks for close()
_END_GRACE_S = 0.2  # after playback stops, how long the last frames may take to reach the queues


class RsPlayback:
    """Sensor-level playback of a ``.bag`` / ``.db3`` file: :meth:`next` gives each colour + depth pair once."""

    def __init__(self, path: str, *, repeat: bool = False) -> None:
        self.path = path
        self.repeat = repeat
        self.intrinsics: CameraIntrinsics | None = None
        self.depth_scale_m = 0.0
        self.device_serial = ""
        self.unpaired_frames = 0
        self._rs: Any = None
        self._device: Any = None
        self._playback: Any = None
        self._sensors: list[Any] = []
        self._queues: dict[str, queue.Queue[Any]] = {}
        self._closing = threading.Event()
        self._align: Any = None
        self._compose: Any = None
        self._composed: Any = None
        self._pending_depth: Any = None
        self._peeked: dict[str, Any] = {}  # queue heads taken but not yet paired, kept across next() calls
        self._pair_tolerance_ms = 0.0

    # ---------------------------------------------------------------- open / close

    def open(self) -> None:
        rs = self._rs = import_pyrealsense2()
        try:
            device = rs.context().load_device(self.path)
        except RuntimeError as exc:
            raise CameraNotFound(f"cannot open RealSense recording {self.path!r}: {exc}") from None
        self._device = device
        self._playback = device.as_playback()
        self._playback.set_real_time(False)  # as fast as read, and the SDK waits for the reader
        chosen = self._choose_profiles(rs, device)
        if device.supports(rs.camera_info.serial_number):
            self.device_serial = device.get_info(rs.camera_info.serial_number)
        color_profile = chosen["color"][1]
        self.intrinsics = intrinsics_from_rs(color_profile.as_video_stream_profile().get_intrinsics())
        self.depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
        fps = max(int(p.fps()) for _, p in chosen.values())
        self._pair_tolerance_ms = pair_tolerance_ms(fps)
        self._align = rs.align(rs.stream.color)
        self._composed = rs.frame_queue(2)
        self._compose = rs.processing_block(self._make_composite)
        self._compose.start(self._composed)
        self._closing.clear()
        self._peeked = {}
        self._queues = {"color": queue.Queue(QUEUE_FRAMES), "depth": queue.Queue(QUEUE_FRAMES)}
        self._sensors = []
        for _kind, (sensor, profile) in chosen.items():
            sensor.open(profile)
            self._sensors.append(sensor)
        # Playback begins when the first sensor starts: hold it until every callback is in place,
        # or the first frames of the sensors started later are lost.
        self._playback.pause()
        for kind, (sensor, _profile) in chosen.items():
            sensor.start(lambda f, q=self._queues[kind]: self._enqueue(q, f))
        self._playback.resume()

    def _choose_profiles(self, rs: Any, device: Any) -> dict[str, tuple[Any, Any]]:
        chosen: dict[str, tuple[Any, Any]] = {}
        for sensor in device.query_sensors():
            for profile in sensor.get_stream_profiles():
                if profile.stream_type() == rs.stream.color and profile.format() in colour_formats(rs):
                    chosen.setdefault("color", (sensor, profile))
                elif profile.stream_type() == rs.stream.depth and profile.format() == rs.format.z16:
                    chosen.setdefault("depth", (sensor, profile))
        missing = [k for k in ("color", "depth") if k not in chosen]
        if missing:
            raise CameraNotFound(f"RealSense recording {self.path!r} has no {' or '.join(missing)} stream; "
                                 f"expected colour (rgb8/bgr8/rgba8/bgra8) and depth (z16)")
        if chosen["color"][0] == chosen["depth"][0]:
            raise CameraError(f"RealSense recording {self.path!r}: colour and depth come from one sensor; "
                              f"expected them on separate sensors, as a D400 records them")
        return chosen

    def close(self) -> None:
        self._closing.set()
        for q in self._queues.values():  # free callbacks that wait on a full queue
            while not q.empty():
                q.get_nowait()
        try:
            for sensor in self._sensors:
                sensor.stop()
                sensor.close()
        finally:
            self._sensors = []
            self._device = self._playback = None
            self._pending_depth = None
            self._peeked = {}

    # ---------------------------------------------------------------- SDK threads

    def _enqueue(self, q: queue.Queue[Any], frame: Any) -> None:
        frame.keep()
        while not self._closing.is_set():
            try:
                q.put(frame, timeout=_PUT_POLL_S)
                return
            except queue.Full:
                continue

    def _make_composite(self, color: Any, source: Any) -> None:
        source.frame_ready(source.allocate_composite_frame([self._pending_depth, color]))

    # ---------------------------------------------------------------- frames

    def _finished(self) -> bool:
        rs = self._rs
        return bool(self._playback is not None and self._playback.current_status() == rs.playback_status.stopped)

    def _head(self, kind: str, deadline: float) -> Any:
        """The oldest frame of ``kind`` not yet used; raises at the end of the recording or the deadline."""
        peeked = self._peeked
        if kind in peeked:
            return peeked[kind]
        q = self._queues[kind]
        ended_at: float | None = None
        while True:
            try:
                peeked[kind] = q.get(timeout=0.02)
                return peeked[kind]
            except queue.Empty:
                pass
            if self._finished():
                ended_at = ended_at if ended_at is not None else time.monotonic()
                if time.monotonic() - ended_at > _END_GRACE_S:
                    raise EndOfStream(f"end of recording {self.path!r}")
            if time.monotonic() > deadline:
                raise FrameTimeout(f"no {kind} frame from recording {self.path!r} in time")

    def next(self, timeout_s: float) -> RsFrames:
        """The next colour frame and the depth frame recorded with it (aligned to colour)."""
        if self._device is None:
            raise CameraError("RsPlayback.next() before open()")
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                color = self._head("color", deadline)
                depth = self._head("depth", deadline)
            except EndOfStream:
                if not self.repeat:
                    raise
                self.unpaired_frames += len(self._peeked)
                self.close()
                self.open()
                continue
            dt_ms = float(color.get_timestamp()) - float(depth.get_timestamp())
            if abs(dt_ms) <= self._pair_tolerance_ms:
                break
            # the older frame has no partner: the other stream's next frame is later still
            self._peeked.pop("color" if dt_ms < 0 else "depth")
            self.unpaired_frames += 1
        self._peeked = {}
        arrival = now_ns()
        self._pending_depth = depth
        self._compose.invoke(color)
        aligned = self._align.process(self._composed.wait_for_frame(1000).as_frameset())
        rs = self._rs
        domain = color.get_frame_timestamp_domain()
        return RsFrames(
            color_rgb=to_rgb(rs, aligned.get_color_frame()),
            depth=np.ascontiguousarray(np.asanyarray(aligned.get_depth_frame().get_data()), dtype=np.uint16),
            timestamp_ms=float(color.get_timestamp()),
            host_clock=domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time),
            arrival_ns=arrival, numbers=(int(color.get_frame_number()), int(depth.get_frame_number())))
