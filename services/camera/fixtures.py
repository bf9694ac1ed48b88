"""Deterministic synthetic RGB-D data for tests and benchmarks (no twin, no device needed).

* :func:`synthetic_frame`: a 640x480 frame with textured colour and a tilted depth plane, seeded.
* :func:`write_synthetic_folder`: a recorded folder of such frames (the ``pomona record`` format).
* :func:`write_sdk_recording`: a RealSense recording made by pyrealsense2 itself: a
  ``rs.software_device`` with a "Stereo Module" (depth z16, depth units) and an "RGB Camera"
  (colour rgb8) sensor, recorded by ``rs.recorder`` while known frames are injected.
  pyrealsense2 >= 2.56 writes rosbag2 (``.db3``) files; its playback reads those and ROS1 ``.bag``.
"""

from __future__ import annotations

import time
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pomona.common import frames
from pomona.common.messages import CameraIntrinsics, RgbdFrame

from . import folder
from .drivers.base import FRAME_ID

WARMUP_FRAMES = 2  # black frames recorded before the known ones (see write_sdk_recording)

D435I_LIKE = CameraIntrinsics(width=640, height=480, fx=615.3, fy=615.9, cx=321.4, cy=238.6,
                              model="brown_conrady", coeffs=[0.0, 0.0, 0.0, 0.0, 0.0])


def synthetic_color(seed: int, width: int = 640, height: int = 480) -> np.ndarray:
    """Smooth colour gradients plus seeded blobs and a little noise (compresses like a real image, roughly)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.empty((height, width, 3), np.float32)
    img[..., 0] = 90 + 60 * np.sin(x / 53.0 + seed)
    img[..., 1] = 120 + 70 * np.cos(y / 41.0 - 0.3 * seed)
    img[..., 2] = 60 + 40 * np.sin((x + y) / 97.0)
    for _ in range(25):
        cx, cy, r = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(8, 40)
        mask = (x - cx) ** 2 + (y - cy) ** 2 < r * r
        img[mask] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_depth_mm(seed: int, width: int = 640, height: int = 480) -> np.ndarray:
    """A tilted plane 0.8-1.4 m away with a seeded bump pattern; a zero (no-depth) border."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    depth = 800 + 0.6 * x + 0.4 * y + 30 * np.sin(x / 17.0 + seed) * np.cos(y / 23.0)
    depth = depth.astype(np.uint16)
    depth[:4, :] = 0
    depth[:, :4] = 0
    return depth


def synthetic_frame(seq: int, *, seed: int = 0, stamp_ns: int | None = None, with_pose: bool = True,
                    intrinsics: CameraIntrinsics = D435I_LIKE, source: str = "replay") -> RgbdFrame:
    pose = None
    if with_pose:
        pose = frames.matrix_to_pose(frames.make_transform(frames.rpy_to_matrix((-1.2, 0.1, 0.3 + 0.01 * seq)),
                                                           (0.3, 0.1 + 0.001 * seq, 0.5)))
    return RgbdFrame(stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns, seq=seq, frame_id=FRAME_ID,
                     color=synthetic_color(seed + seq, intrinsics.width, intrinsics.height),
                     depth=synthetic_depth_mm(seed + seq, intrinsics.width, intrinsics.height),
                     depth_scale_m=0.001, intrinsics=intrinsics, camera_pose_world=pose, source=source)


def write_synthetic_folder(out: str | Path, count: int, *, seed: int = 0) -> list[RgbdFrame]:
    """Write ``count`` synthetic frames as a recorded folder; returns the frames written."""
    folder.write_manifest(out, robot_id="synthetic", note=f"fixtures.write_synthetic_folder(seed={seed})")
    written = []
    for i in range(count):
        frame = synthetic_frame(i, seed=seed, stamp_ns=1_700_000_000_000_000_000 + i * 33_333_333)
        folder.write_frame(out, frame, i)
        written.append(frame)
    return written


@dataclass(frozen=True)
class SdkRecording:
    path: Path
    color_intrinsics: CameraIntrinsics
    depth_intrinsics: CameraIntrinsics
    depth_units_m: float
    serial: str
    colors: list[np.ndarray]
    depths: list[np.ndarray]
    timestamps_ms: list[float]


def _rs_intrinsics(rs: object, intr: CameraIntrinsics) -> object:
    out = rs.intrinsics()  # type: ignore[attr-defined]
    out.width, out.height = intr.width, intr.height
    out.fx, out.fy, out.ppx, out.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    out.model = rs.distortion.brown_conrady  # type: ignore[attr-defined]
    out.coeffs = [0.0] * 5
    return out


def write_sdk_recording(path: str | Path, count: int = 5, *, seed: int = 0,
                        color_intrinsics: CameraIntrinsics = D435I_LIKE,
                        depth_intrinsics: CameraIntrinsics | None = None, depth_units_m: float = 0.001,
                        fps: int = 30, serial: str = "000011112222",
                        constant_depth_mm: int | None = None,
                        colour_only: Collection[int] = ()) -> SdkRecording:
    """Record ``count`` known colour + depth frames from a pyrealsense2 software device to ``path`` (.db3).

    Depth and colour share the same optical centre (identity extrinsics), so a constant
    depth (``constant_depth_mm``, frame k holds ``constant_depth_mm + k``) stays exactly that
    value after ``rs.align`` wherever the depth field of view covers the colour image.
    Known frames whose index is in ``colour_only`` are recorded without their depth frame.
    """
    from .drivers.realsense import import_pyrealsense2

    rs = import_pyrealsense2()
    path = Path(path)
    if path.suffix != ".db3":
        raise ValueError(f"pyrealsense2's recorder writes rosbag2 files; name them .db3, got {path.name!r}")
    depth_intrinsics = depth_intrinsics or color_intrinsics
    w, h = color_intrinsics.width, color_intrinsics.height
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Intel RealSense D435I (software)")
    dev.register_info(rs.camera_info.serial_number, serial)
    depth_sensor = dev.add_sensor("Stereo Module")
    color_sensor = dev.add_sensor("RGB Camera")
    depth_sensor.add_read_only_option(rs.option.depth_units, depth_units_m)

    def video_stream(kind: object, uid: int, fmt: object, bpp: int, intr: CameraIntrinsics) -> object:
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = kind, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = intr.width, intr.height, fps, bpp, fmt
        vs.intrinsics = _rs_intrinsics(rs, intr)
        return vs

    depth_profile = depth_sensor.add_video_stream(video_stream(rs.stream.depth, 0, rs.format.z16, 2, depth_intrinsics))
    color_profile = color_sensor.add_video_stream(video_stream(rs.stream.color, 1, rs.format.rgb8, 3, color_intrinsics))
    extrinsics = rs.extrinsics()
    extrinsics.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    extrinsics.translation = [0.0, 0.0, 0.0]
    depth_profile.register_extrinsics_to(color_profile, extrinsics)

    colors, depths, stamps = [], [], []
    recorder = rs.recorder(str(path), dev)
    sink = rs.frame_queue(2 * count + 2)
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    depth_sensor.start(sink)
    color_sensor.start(sink)
    # Make the images first: real-time playback replays the pace at which frames were injected.
    for k in range(count):
        colors.append(synthetic_color(seed + k, w, h))
        if constant_depth_mm is None:
            depths.append(synthetic_depth_mm(seed + k, depth_intrinsics.width, depth_intrinsics.height))
        else:
            depths.append(np.full((depth_intrinsics.height, depth_intrinsics.width), constant_depth_mm + k,
                                  np.uint16))
        stamps.append(1000.0 + (k + WARMUP_FRAMES) * 1000.0 / fps)
    # A pipeline playing the file may lose the first frames of a stream (it starts one sensor
    # before the other), so black warm-up frames go first; tests skip them.
    warmup_color = np.zeros_like(colors[0]) if count else np.zeros((h, w, 3), np.uint8)
    warmup_depth = np.zeros((depth_intrinsics.height, depth_intrinsics.width), np.uint16)
    sequence: list[tuple[np.ndarray, np.ndarray | None, float]] = [
        (warmup_color, warmup_depth, 1000.0 + i * 1000.0 / fps) for i in range(WARMUP_FRAMES)]
    sequence += [(c, None if k in colour_only else d, t)
                 for k, (c, d, t) in enumerate(zip(colors, depths, stamps, strict=True))]
    time.sleep(0.2)  # frames injected right after start() are often lost
    t_start = time.monotonic()
    for k, (color, depth, stamp_ms) in enumerate(sequence):
        time.sleep(max(0.0, t_start + k / fps - time.monotonic()))
        for sensor, profile, pixels, bpp in ((depth_sensor, depth_profile, depth, 2),
                                             (color_sensor, color_profile, color, 3)):
            if pixels is None:
                continue
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(pixels)
            f.bpp = bpp
            f.stride = pixels.shape[1] * bpp
            f.timestamp = stamp_ms
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = k
            f.profile = profile.as_video_stream_profile()
            if sensor is depth_sensor:
                f.depth_units = depth_units_m
            sensor.on_video_frame(f)
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    recorder.pause()
    del recorder, dev  # the file is complete once the recorder is destroyed
    return SdkRecording(path, color_intrinsics, depth_intrinsics, depth_units_m, serial, colors, depths, stamps)
