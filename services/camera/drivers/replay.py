"""``replay``: frames from a folder written by ``pomona record``, or a RealSense recording.

``path`` is either a recorded folder (see :mod:`pomona.services.camera.folder`) or a file
recorded by the RealSense SDK (``.bag``, or ``.db3``, the rosbag2 format that pyrealsense2
>= 2.56 writes), played sensor by sensor with pyrealsense2 playback (every recorded pair, see
:mod:`.rs_playback`), not in real time, depth aligned to colour.

Frames come out as fast as they are read; the caller paces them (``paced_by_source = False``).
``loop=True`` starts again at the end, otherwise :class:`EndOfStream` is raised.
Stamps: by default a frame is re-stamped with the time it is replayed (so freshness and
``capture_after`` mean the same as for a live camera); ``restamp=False`` keeps the recorded
stamps (folder: ``stamp_ns``; SDK recording: its frame timestamp). Folder frames keep their
recorded ``camera_pose_world``; SDK recordings carry no arm pose (``None``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pomona.common.messages import RgbdFrame

from .base import FRAME_ID, CameraDriver, CameraNotFound, EndOfStream, now_ns
from .rs_playback import RsPlayback

SDK_SUFFIXES = (".bag", ".db3")
MAX_CACHED_FRAMES = 64  # decoded folder frames kept in memory when looping (about 1.5 MB each)


class ReplayDriver(CameraDriver):
    name = "replay"
    paced_by_source = False

    def __init__(self, path: str | Path, *, loop: bool = False, restamp: bool = True) -> None:
        super().__init__()
        self.path = Path(path)
        self.loop = loop
        self.restamp = restamp
        self._paths: list[Path] = []
        self._cache: dict[int, RgbdFrame] = {}
        self._index = 0
        self._rs: RsPlayback | None = None

    @property
    def is_sdk_recording(self) -> bool:
        return self.path.suffix.lower() in SDK_SUFFIXES

    def _start(self) -> None:
        from .. import folder

        if not self.path.exists():
            raise CameraNotFound(f"replay: {self.path} does not exist; expected a folder written by "
                                 f"`pomona record` or a RealSense {'/'.join(SDK_SUFFIXES)} file")
        self._index = 0
        if self.is_sdk_recording:
            self._rs = RsPlayback(str(self.path), repeat=self.loop)
            self._rs.open()
            return
        self._paths = folder.frame_paths(self.path)
        if not self._paths:
            raise EndOfStream(f"replay: {self.path} holds no frames")

    def _stop(self) -> None:
        if self._rs is not None:
            self._rs.close()
            self._rs = None
        self._cache.clear()

    def _read(self, timeout_s: float, seq: int) -> RgbdFrame:
        if self._rs is not None:
            f = self._rs.next(timeout_s)
            stamp = now_ns() if self.restamp else round(f.timestamp_ms * 1e6)
            return RgbdFrame(stamp_ns=stamp, seq=seq, frame_id=FRAME_ID, color=f.color_rgb, depth=f.depth,
                             depth_scale_m=self._rs.depth_scale_m, intrinsics=self._rs.intrinsics,
                             camera_pose_world=None, source=self.name)
        return self._read_folder(seq)

    def _read_folder(self, seq: int) -> RgbdFrame:
        from .. import folder

        if self._index >= len(self._paths):
            if not self.loop:
                raise EndOfStream(f"replay: end of {self.path} after {len(self._paths)} frames")
            self._index = 0
        i = self._index
        self._index += 1
        frame = self._cache.get(i)
        if frame is None:
            frame = folder.read_frame(self._paths[i])
            if self.loop and len(self._paths) <= MAX_CACHED_FRAMES:
                self._cache[i] = frame
        return dataclasses.replace(frame, stamp_ns=now_ns() if self.restamp else frame.stamp_ns, seq=seq,
                                   frame_id=FRAME_ID, source=self.name)
