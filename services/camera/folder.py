"""The recorded-frames folder written by ``pomona record`` and read by ``replay`` and the dataset tools.

Layout (``NNNNNN`` = zero-padded index in recording order, from 000000)::

    DIR/recording.json        {"format": "pomona-rgbd-folder", "version": 1, "created_ns": ..., "robot_id": ...}
    DIR/NNNNNN_color.png      colour, 8-bit RGB (stored as an ordinary PNG; OpenCV users read it as BGR)
    DIR/NNNNNN_depth.png      depth aligned to colour, 16-bit single-channel PNG, depth_scale_m per unit, 0 = none
    DIR/NNNNNN.json           metadata, e.g.
        {"index": 0, "stamp_ns": 1765612345000000000, "seq": 17, "frame_id": "camera_color_optical_frame",
         "source": "sim", "depth_scale_m": 0.001,
         "intrinsics": {"width": 640, "height": 480, "fx": ..., "fy": ..., "cx": ..., "cy": ...,
                        "model": "brown_conrady", "coeffs": [0, 0, 0, 0, 0] | null},
         "camera_pose_world": {"position_m": [x, y, z], "quaternion_xyzw": [x, y, z, w]} | null,
         "color": "000000_color.png", "depth": "000000_depth.png"}

``camera_pose_world`` is T_world_camera_color_optical_frame at capture, ``null`` when unknown.
Everything is lossless: a frame read back equals the frame written.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pomona.common.messages import CameraIntrinsics, Pose, RgbdFrame

FORMAT = "pomona-rgbd-folder"
VERSION = 1
MANIFEST = "recording.json"


class RecordingError(ValueError):
    """A recorded folder or one of its files is malformed; the message names the file and the field."""


def write_manifest(folder: str | os.PathLike[str], **extra: Any) -> None:
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format": FORMAT, "version": VERSION, "created_ns": time.time_ns(), **extra}
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")


def frame_metadata(frame: RgbdFrame, index: int) -> dict[str, Any]:
    intr = frame.intrinsics
    if intr is None:  # RgbdFrame refuses this already; kept for the type checker
        raise RecordingError(f"frame seq {frame.seq} has no intrinsics")
    pose = frame.camera_pose_world
    return {
        "index": index, "stamp_ns": frame.stamp_ns, "seq": frame.seq, "frame_id": frame.frame_id,
        "source": frame.source, "depth_scale_m": frame.depth_scale_m,
        "intrinsics": {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx,
                       "cy": intr.cy, "model": intr.model, "coeffs": intr.coeffs},
        "camera_pose_world": None if pose is None else {"position_m": pose.position_m.tolist(),
                                                        "quaternion_xyzw": pose.quaternion_xyzw.tolist()},
        "color": f"{index:06d}_color.png", "depth": f"{index:06d}_depth.png",
    }


def write_frame(folder: str | os.PathLike[str], frame: RgbdFrame, index: int) -> Path:
    """Write one frame as ``index``; returns the metadata path (written last, so its presence means complete)."""
    out = Path(folder)
    meta = frame_metadata(frame, index)
    if not cv2.imwrite(str(out / meta["color"]), np.ascontiguousarray(frame.color[:, :, ::-1])):
        raise RecordingError(f"{out / meta['color']}: could not write the colour PNG")
    if not cv2.imwrite(str(out / meta["depth"]), frame.depth):
        raise RecordingError(f"{out / meta['depth']}: could not write the depth PNG")
    path = out / f"{index:06d}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta) + "\n")
    tmp.replace(path)
    return path


def _field(meta: dict[str, Any], name: str, kind: type | tuple[type, ...], path: Path) -> Any:
    if name not in meta:
        raise RecordingError(f"{path}: field {name!r} is missing")
    value = meta[name]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise RecordingError(f"{path}: field {name!r} should be {kind}, got {type(value).__name__}")
    return value


def read_frame(meta_path: str | os.PathLike[str]) -> RgbdFrame:
    """Read one frame back from its metadata JSON (and the two PNGs it names)."""
    path = Path(meta_path)
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{path}: expected a JSON object")
    try:
        intr_raw = _field(meta, "intrinsics", dict, path)
        intr = CameraIntrinsics(**intr_raw)
        pose_raw = meta.get("camera_pose_world")
        pose = None if pose_raw is None else Pose(np.asarray(pose_raw["position_m"], dtype=np.float64),
                                                  np.asarray(pose_raw["quaternion_xyzw"], dtype=np.float64))
    except (TypeError, KeyError, ValueError) as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{path}: bad intrinsics or camera_pose_world ({exc})") from None
    color_bgr = cv2.imread(str(path.parent / _field(meta, "color", str, path)), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(path.parent / _field(meta, "depth", str, path)), cv2.IMREAD_UNCHANGED)
    if color_bgr is None or color_bgr.dtype != np.uint8:
        raise RecordingError(f"{path}: colour image {meta['color']!r} missing or not 8-bit")
    if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
        raise RecordingError(f"{path}: depth image {meta['depth']!r} missing or not 16-bit single-channel")
    try:
        return RgbdFrame(stamp_ns=_field(meta, "stamp_ns", int, path), seq=_field(meta, "seq", int, path),
                         frame_id=_field(meta, "frame_id", str, path),
                         color=np.ascontiguousarray(color_bgr[:, :, ::-1]), depth=depth,
                         depth_scale_m=float(_field(meta, "depth_scale_m", (int, float), path)),
                         intrinsics=intr, camera_pose_world=pose, source=_field(meta, "source", str, path))
    except ValueError as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{path}: inconsistent frame ({exc})") from None


def frame_paths(folder: str | os.PathLike[str]) -> list[Path]:
    """The metadata files of a recorded folder, in recording order; raises if it is not one."""
    root = Path(folder)
    manifest = root / MANIFEST
    if not manifest.is_file():
        raise RecordingError(f"{root}: not a recorded folder (no {MANIFEST}); expected the output of "
                             f"`pomona record --out {root}`")
    try:
        info = json.loads(manifest.read_text())
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{manifest}: not readable JSON ({exc})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT or info.get("version") != VERSION:
        raise RecordingError(f"{manifest}: expected format {FORMAT!r} version {VERSION}, got "
                             f"{info.get('format') if isinstance(info, dict) else info!r}")
    return sorted(p for p in root.glob("[0-9][0-9][0-9][0-9][0-9][0-9].json"))


def read_folder(folder: str | os.PathLike[str]) -> Iterator[RgbdFrame]:
    for path in frame_paths(folder):
        yield read_frame(path)
