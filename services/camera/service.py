"""``pomona camera``: publish RGB-D frames and answer capture queries.

    pomona camera --driver sim|realsense|replay [--rate HZ] [--path P] [--robot-id ID]

* publishes :class:`RgbdFrame` on ``ks.camera_frame`` at ``--rate`` Hz (default 30, and 1 for
  ``sim``; 0 = as fast as the driver delivers). ``sim`` renders one frame per period (back to
  back when the twin renders slower than the rate): the twin renders in software (~0.5 s a
  frame on a CPU), so streaming it at 30 Hz would keep a core and the twin's world thread busy
  and slow every judged motion; ``realsense`` reads every device frame and publishes up to the
  rate; ``replay`` is paced by the rate. Between published frames the loop sleeps, but a
  capture query wakes it at once.
* answers ``ks.camera_capture`` (``CaptureRequest`` -> ``RgbdFrame``) with a *fresh* frame:
  its ``stamp_ns`` is later than both the query's arrival and ``not_before_ns``. The reply
  comes from the frame loop (never from zenoh's callback thread), JPEG/PNG-compressed when
  the request says ``compress``. A malformed request, a bad ``timeout_s``, or no fresh frame
  within ``timeout_s`` is answered with an ``ErrorReply`` (``bad_request`` / ``timeout`` /
  ``unavailable``); the service keeps serving.
* runs under ``common/service.py``'s ``run_service``: the liveliness token
  ``ks.health("camera")`` is declared once the driver has started; SIGTERM/SIGINT
  undeclares everything, stops the driver and closes the session. The end of a replay
  with ``--once`` stops the service (status 0); a failing camera stops it with status 1;
  a camera that cannot start (no device, no such file) exits with status 2 and says why.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh
from pomona.common import frames
from pomona.common.codec import MessageError, decode
from pomona.common.keys import KeySpace
from pomona.common.messages import CaptureRequest, ErrorReply, RgbdFrame
from pomona.common.service import ServiceContext, run_service, service_parser
from pomona.common.transport import TypedPublisher

from .captures import CaptureBook, CaptureRequestError, PendingCapture
from .drivers import DRIVER_NAMES, CameraDriver, CameraError, EndOfStream, FrameTimeout
from .drivers.base import now_ns

log = logging.getLogger("pomona.camera")

SERVICE = "camera"
RETRY_AFTER_S = 0.2  # after a failed read
WARN_EVERY_S = 10.0
DEFAULT_RATE_HZ = 30.0  # publish rate of a real or replayed camera
SIM_DEFAULT_RATE_HZ = 1.0  # the twin renders in software: stream it slowly, captures are rendered on demand


class CameraService:
    """The frame loop (a thread) and the capture queryable around one driver."""

    def __init__(self, session: zenoh.Session, keyspace: KeySpace, driver: CameraDriver, *, rate_hz: float = 30.0,
                 compress: bool = False, read_timeout_s: float | None = None,
                 on_stopped: Callable[[], None] | None = None) -> None:
        if rate_hz < 0:
            raise ValueError(f"rate_hz must be >= 0 (0 = unlimited), got {rate_hz}")
        self.session = session
        self.keyspace = keyspace
        self.driver = driver
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.read_timeout_s = driver.default_read_timeout_s if read_timeout_s is None else read_timeout_s
        self.compress = compress
        self.published = 0
        self.captures_answered = 0
        self.error: BaseException | None = None
        self.stopped = threading.Event()
        self._on_stopped = on_stopped
        self._book: CaptureBook[zenoh.Query] = CaptureBook()
        self._wake = threading.Event()  # set when a capture arrives: read at once, not at the next period
        self._pub: TypedPublisher[RgbdFrame] | None = None
        self._queryable: Any = None
        self._thread: threading.Thread | None = None
        self._expiry: threading.Thread | None = None

    # ---------------------------------------------------------------- zenoh shell

    def start(self) -> None:
        self.driver.start()
        self._pub = TypedPublisher(self.session, self.keyspace.camera_frame, RgbdFrame, compress_images=self.compress)
        self._queryable = self.session.declare_queryable(self.keyspace.camera_capture, self._on_query)
        self._thread = threading.Thread(target=self._loop, name="camera-loop", daemon=True)
        self._thread.start()
        self._expiry = threading.Thread(target=self._expiry_loop, name="camera-expiry", daemon=True)
        self._expiry.start()

    def _reply(self, q: zenoh.Query, payload: bytes) -> None:
        try:
            q.reply(self.keyspace.camera_capture, payload)  # at the query's priority (zenoh's rule)
        finally:
            q.drop()

    def _error(self, q: zenoh.Query, code: str, message: str) -> None:
        self._reply(q, ErrorReply(code, message, CaptureRequest.SCHEMA).encode())

    def _on_query(self, q: zenoh.Query) -> None:
        arrival = now_ns()
        raw = q.payload.to_bytes() if q.payload is not None else b""
        try:
            req = decode(raw, CaptureRequest)
            if self.stopped.is_set():
                self._error(q, "unavailable", f"camera ({self.driver.name}) is not producing frames")
                return
            self._book.add(q, req, arrival)
            self._wake.set()
        except (MessageError, CaptureRequestError) as exc:
            self._error(q, "bad_request", str(exc))

    def _answer(self, pending: list[PendingCapture[zenoh.Query]], frame: RgbdFrame) -> None:
        raw: bytes | None = None
        for p in pending:
            if p.compress:
                payload = frame.encode(compress_images=True)
            else:
                raw = raw if raw is not None else frame.encode()
                payload = raw
            self._reply(p.token, payload)
            self.captures_answered += 1

    def _expire(self) -> None:
        for p in self._book.take_expired(now_ns()):
            self._error(p.token, "timeout", f"no frame captured after {p.after_ns} ns before the deadline "
                        f"(driver {self.driver.name})")

    def _expiry_loop(self) -> None:
        while not self.stopped.wait(0.05):
            self._expire()

    # ---------------------------------------------------------------- the frame loop

    def _loop(self) -> None:
        next_due = time.monotonic()
        last_warning = -float("inf")
        try:
            while not self.stopped.is_set():
                if not self.driver.paced_by_source and self.period_s:
                    # between published frames the loop sleeps, but a pending capture is read at once
                    # (a slow source such as the twin's software renderer then renders only what is needed)
                    wait = next_due - time.monotonic()
                    if wait > 0 and not len(self._book):
                        self._wake.wait(wait)
                    self._wake.clear()
                    if self.stopped.is_set():
                        break
                try:
                    frame = self.driver.read(self.read_timeout_s)
                except FrameTimeout as exc:
                    now = time.monotonic()
                    if now - last_warning >= WARN_EVERY_S:
                        log.warning("%s (retrying; this warning repeats every %g s at most)", exc, WARN_EVERY_S)
                        last_warning = now
                    self.stopped.wait(RETRY_AFTER_S)  # a missing source can fail at once: do not spin
                    continue
                self._answer(self._book.take_answered(frame), frame)
                now = time.monotonic()
                if (self.period_s == 0 or now + 0.2 * self.period_s >= next_due) and self._pub is not None:
                    self._pub.put(frame)
                    self.published += 1
                    next_due = max(next_due + self.period_s, now)
        except EndOfStream as exc:
            log.info("%s", exc)
        except CameraError as exc:
            log.error("%s", exc)
            self.error = exc
        finally:
            self.stopped.set()
            for p in self._book.take_all():
                self._error(p.token, "unavailable", f"camera ({self.driver.name}) stopped")
            if self._on_stopped is not None:
                self._on_stopped()

    def close(self) -> None:
        self.stopped.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self.read_timeout_s + 1.0)  # a daemon: cannot keep the process alive
        if self._expiry is not None:
            self._expiry.join(timeout=1.0)
        for obj in (self._queryable, self._pub):
            if obj is not None:
                obj.undeclare()
        for p in self._book.take_all():
            self._error(p.token, "unavailable", "camera service stopping")
        self.driver.stop()
        log.info("stopped after %d frames published, %d captures answered", self.published,
                 self.captures_answered)
        if self.error is not None:  # the exit status says the camera failed (run_service returns 1)
            raise self.error


# --------------------------------------------------------------------------- command line

def build_parser() -> argparse.ArgumentParser:
    p = service_parser(SERVICE, __doc__.split("\n\n")[0])
    p.add_argument("--driver", choices=DRIVER_NAMES, default="sim")
    p.add_argument("--rate", type=float, default=None,
                   help=f"publish rate in Hz (0 = as fast as frames come; default {SIM_DEFAULT_RATE_HZ:g} for sim, "
                   f"{DEFAULT_RATE_HZ:g} otherwise)")
    p.add_argument("--path", help="replay: a folder from `pomona record`, or a RealSense .bag/.db3 file; "
                   "realsense: a .bag/.db3 recording to open as the device (the device code path, offline)")
    p.add_argument("--once", action="store_true", help="replay: stop at the end instead of looping")
    p.add_argument("--serial", help="realsense: the device's serial number (default: the only one connected)")
    p.add_argument("--size", default="640x480", help="realsense: WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--fps", type=int, default=30, help="realsense: device frame rate (default 30)")
    p.add_argument("--base-xyz", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="realsense: base_link position in world (m), for the camera pose from joint states")
    p.add_argument("--compress", action="store_true", help="publish JPEG colour and PNG depth instead of raw")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def make_driver(args: argparse.Namespace, session: zenoh.Session, ks: KeySpace) -> tuple[CameraDriver, list[Any]]:
    """The driver named by ``args``, and the extra resources to close with it."""
    if args.driver == "sim":
        from .drivers.sim import SimDriver

        return SimDriver(session, ks), []
    if args.driver == "replay":
        from .drivers.replay import ReplayDriver

        if not args.path:
            raise CameraError("--driver replay needs --path (a folder from `pomona record`, or a .bag/.db3 file)")
        return ReplayDriver(args.path, loop=not args.once), []
    from .drivers.realsense import RealsenseDriver, StreamRequest
    from .pose import JointStatePose

    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise CameraError(f"--size must be WIDTHxHEIGHT, e.g. 640x480; got {args.size!r}") from None
    pose = JointStatePose(session, ks, base_pose_world=frames.make_transform(None, np.array(args.base_xyz)))
    return RealsenseDriver(serial=args.serial, request=StreamRequest(w, h, args.fps), pose_source=pose,
                           device_file=args.path, real_time=True, repeat=not args.once), [pose]


def build(ctx: ServiceContext) -> list[Any]:
    args = ctx.args
    driver, extras = make_driver(args, ctx.session, ctx.ks)
    rate_hz = args.rate if args.rate is not None else (SIM_DEFAULT_RATE_HZ if args.driver == "sim" else DEFAULT_RATE_HZ)
    service = CameraService(ctx.session, ctx.ks, driver, rate_hz=rate_hz, compress=args.compress,
                            on_stopped=ctx.stop)
    try:
        service.start()
    except BaseException:
        for e in extras:
            e.close()
        raise
    log.info("driver %s publishing %s at %s, answering %s", driver.name, ctx.ks.camera_frame,
             f"{args.rate:g} Hz" if args.rate else "full speed", ctx.ks.camera_capture)
    return [*extras, service]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args_list = sys.argv[1:] if argv is None else argv
    verbose = parser.parse_args(args_list).verbose
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s camera %(levelname)s %(message)s")
    try:
        return run_service(SERVICE, build, args_list, parser=parser, exit_timeout_s=15.0)
    except CameraError as exc:
        print(f"pomona camera: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
