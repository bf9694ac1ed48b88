"""Camera drivers: one class per source of RGB-D frames, all behind :class:`CameraDriver`.

``sim`` renders the digital twin over zenoh, ``realsense`` reads a D435i through pyrealsense2
(imported lazily inside that driver only), ``replay`` plays a folder written by
``pomona record`` or a RealSense recording (``.bag`` / ``.db3``).
"""

from .base import (
    FRAME_ID,
    CameraDriver,
    CameraError,
    CameraNotFound,
    EndOfStream,
    FrameTimeout,
    frame_age_s,
)

DRIVER_NAMES: tuple[str, ...] = ("sim", "realsense", "replay")

__all__ = [
    "DRIVER_NAMES",
    "FRAME_ID",
    "CameraDriver",
    "CameraError",
    "CameraNotFound",
    "EndOfStream",
    "FrameTimeout",
    "frame_age_s",
]
