"""Oracle mode: the segmentation comes from the twin's ground-truth labels, not from the model.

For testing planning without model error. It asks the twin (``ks.sim_render``,
``SimRequest(action="render", with_labels=True)``) for its per-pixel class and apple
instance ids. Everything built from it is labelled ``oracle``: the summary's ``mode``, the
detections' ``method`` (``oracle+robust``...), the ``Segmentation.source``.

Two frame sources:

* ``camera`` (default): the frame comes from the camera service as in model mode; the twin's
  labels are rendered for the same arm pose. The camera pose of the labels must match the
  frame's (else the arm moved in between, and :class:`OracleError` says so).
* ``sim``: the twin's own render (frame and labels from one render) replaces the capture.
"""

from __future__ import annotations

import numpy as np
import zenoh
from pomona.common import frames
from pomona.common.keys import KeySpace
from pomona.common.messages import RgbdFrame, SimRenderReply, SimRequest
from pomona.common.transport import query
from pomona.services.perception.masks import Segmentation

ORACLE = "oracle"
FRAME_SOURCES = ("camera", "sim")


class OracleError(RuntimeError):
    """The twin's labels cannot be used for this frame (missing, wrong size, other pose)."""


def segmentation_from_render(reply: SimRenderReply) -> Segmentation:
    """The oracle segmentation carried by a labelled render."""
    if reply.class_id is None or reply.instance_id is None:
        raise OracleError("the twin's render reply has no labels (was with_labels=True sent?)")
    return Segmentation(class_map=np.ascontiguousarray(reply.class_id, dtype=np.uint8),
                        instance_map=np.ascontiguousarray(reply.instance_id, dtype=np.int32),
                        confidence=None, source=ORACLE)


def check_same_view(frame: RgbdFrame, labels_frame: RgbdFrame, max_offset_m: float = 0.002,
                    max_angle_rad: float = 0.005) -> None:
    """Raise :class:`OracleError` unless both frames were taken from the same camera pose and size."""
    if frame.camera_pose_world is None or labels_frame.camera_pose_world is None:
        raise OracleError("oracle labels need the camera pose of both the frame and the twin's render")
    if frame.depth.shape != labels_frame.depth.shape:
        raise OracleError(f"frame is {frame.depth.shape}, the twin's labels are {labels_frame.depth.shape}")
    a = frames.pose_to_matrix(frame.camera_pose_world)
    b = frames.pose_to_matrix(labels_frame.camera_pose_world)
    offset = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    angle = frames.rotation_angle_between(a[:3, :3], b[:3, :3])
    if offset > max_offset_m or angle > max_angle_rad:
        raise OracleError(f"the camera moved between the capture and the oracle render "
                          f"({offset * 1e3:.1f} mm, {np.degrees(angle):.2f} deg)")


class OracleLabels:
    """Fetches the twin's labels over zenoh."""

    def __init__(self, session: zenoh.Session, keyspace: KeySpace, timeout_s: float = 10.0) -> None:
        self.session = session
        self.keyspace = keyspace
        self.timeout_s = timeout_s

    def render(self) -> SimRenderReply:
        return query(self.session, self.keyspace.sim_render, SimRequest(action="render", with_labels=True),
                     SimRenderReply, self.timeout_s)

    def segment(self, frame: RgbdFrame) -> Segmentation:
        """Labels for ``frame`` (taken by the camera from the twin's current arm pose)."""
        reply = self.render()
        check_same_view(frame, reply.frame)
        return segmentation_from_render(reply)
