"""``sim``: frames rendered by the digital twin (``pomona sim``) over zenoh.

Each ``read()`` sends ``SimRequest(action="render")`` to ``ks.sim_render`` and takes
``SimRenderReply.frame``; the twin renders from the camera pose of the arm's current joint
state, so the pose it returns is the one at capture. Stamp: the twin's own stamp when it
lies between sending the query and receiving the reply, otherwise the send time (the twin
rendered a world state that is at least that new), so ``capture_after(t)`` is never fooled
by a twin clock that differs from ours.
"""

from __future__ import annotations

import dataclasses

import zenoh
from pomona.common.keys import KeySpace
from pomona.common.messages import RgbdFrame, SimRenderReply, SimRequest
from pomona.common.transport import QueryTimeout, TransportError, query

from .base import FRAME_ID, CameraDriver, CameraError, FrameTimeout, now_ns


class SimDriver(CameraDriver):
    name = "sim"
    paced_by_source = False  # one render per read(); the caller paces
    default_read_timeout_s = 10.0  # CPU (osmesa) renders take about a second

    def __init__(self, session: zenoh.Session, keyspace: KeySpace, *, render_timeout_s: float = 10.0) -> None:
        super().__init__()
        self.session = session
        self.keyspace = keyspace
        self.render_timeout_s = render_timeout_s

    def _start(self) -> None:
        pass  # the twin is a separate process; a missing twin shows as a timeout on the first read

    def _stop(self) -> None:
        pass

    def _read(self, timeout_s: float, seq: int) -> RgbdFrame:
        key = self.keyspace.sim_render
        t_send = now_ns()
        try:
            reply = query(self.session, key, SimRequest(action="render"), SimRenderReply,
                          min(timeout_s, self.render_timeout_s))
        except QueryTimeout as exc:
            waited_s = (now_ns() - t_send) * 1e-9
            why = (f"no reply within {exc.timeout_s:.3g} s" if waited_s >= 0.9 * exc.timeout_s
                   else "nothing answers that key")
            raise FrameTimeout(f"sim driver: the twin did not answer {key} ({why}); is `pomona sim "
                               f"--robot-id {self.keyspace.robot_id}` running?") from None
        except TransportError as exc:
            raise CameraError(f"sim driver: render query failed: {exc}") from None
        t_recv = now_ns()
        frame = reply.frame
        stamp = frame.stamp_ns if t_send <= frame.stamp_ns <= t_recv else t_send
        return dataclasses.replace(frame, stamp_ns=stamp, seq=seq, frame_id=FRAME_ID, source=self.name)
