"""``pomona record``: save the camera's frames to a folder that ``replay`` and the dataset tools read.

    pomona record --out DIR [--count N] [--duration S] [--robot-id ID]

Subscribes to ``ks.camera_frame`` and writes every frame it can keep up with (colour PNG,
16-bit depth PNG, metadata JSON; see :mod:`pomona.services.camera.folder`). PNG encoding
runs on a writer thread behind a small queue; when the writer falls behind, the *oldest*
queued frames are dropped and counted (recording keeps the newest). Stops after ``--count``
frames written, ``--duration`` seconds, or SIGINT/SIGTERM; exits 0 once at least one frame
was written. Prints a one-line summary as JSON on stdout.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import threading
import time
from pathlib import Path

from pomona.common.codec import MessageError
from pomona.common.keys import KeySpace
from pomona.common.messages import RgbdFrame
from pomona.common.service import StopOnSignals, exit_watchdog
from pomona.common.transport import TransportConfig, open_session, subscribe
from tqdm import tqdm

from . import folder

QUEUE_FRAMES = 8


class Recorder:
    """Queue of received frames (bounded, drop-oldest) and the writer that empties it."""

    def __init__(self, out: Path, count: int | None) -> None:
        self.out = out
        self.count = count
        self.written = 0
        self.dropped = 0
        self.decode_errors = 0
        self.done = threading.Event()
        self._queue: collections.deque[RgbdFrame] = collections.deque()
        self._cond = threading.Condition()

    def offer(self, frame: RgbdFrame) -> None:
        with self._cond:
            if self.done.is_set():
                return
            if len(self._queue) >= QUEUE_FRAMES:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(frame)
            self._cond.notify()

    def on_error(self, _exc: MessageError) -> None:
        self.decode_errors += 1

    def write_loop(self, progress: tqdm) -> None:
        while True:
            with self._cond:
                while not self._queue and not self.done.is_set():
                    self._cond.wait(0.2)
                if not self._queue:
                    return
                frame = self._queue.popleft()
            folder.write_frame(self.out, frame, self.written)
            self.written += 1
            progress.update(1)
            if self.count is not None and self.written >= self.count:
                self.done.set()
                return

    def stop(self) -> None:
        """Stop accepting frames; the writer still writes the ones already queued."""
        with self._cond:
            self.done.set()
            self._cond.notify_all()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona record", description="record camera frames to a folder")
    p.add_argument("--out", required=True, help="output folder (created; must not hold a recording already)")
    p.add_argument("--count", type=int, help="stop after this many frames")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--robot-id", default=os.environ.get("POMONA_ROBOT_ID", "default"))
    p.add_argument("--config", help="zenoh JSON5 config file")
    args = p.parse_args(argv)
    if args.count is not None and args.count < 1:
        p.error("--count must be >= 1")
    out = Path(args.out)
    if (out / folder.MANIFEST).exists():
        p.error(f"{out} already holds a recording; choose another --out")
    ks = KeySpace(args.robot_id)
    folder.write_manifest(out, robot_id=args.robot_id, key=ks.camera_frame)
    rec = Recorder(out, args.count)
    stop = threading.Event()
    signals = StopOnSignals(stop, "camera record").install()  # not Event.set() in the handler (see there)
    session = open_session(TransportConfig.from_env(base=TransportConfig(config_file=args.config)
                                                    if args.config else None))
    sub = subscribe(session, ks.camera_frame, RgbdFrame, rec.offer, on_error=rec.on_error)
    t0 = time.monotonic()
    progress = tqdm(total=args.count, unit="frame", desc=f"record {out}", file=sys.stderr,
                    disable=not sys.stderr.isatty())
    writer = threading.Thread(target=rec.write_loop, args=(progress,), name="record-writer", daemon=True)
    writer.start()
    try:
        while not stop.is_set() and not rec.done.is_set():
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            stop.wait(0.05)
    finally:
        with exit_watchdog("camera record", 20.0):  # the writer gets 10 s to write what it holds
            sub.undeclare()
            if not rec.done.is_set():
                rec.stop()
            writer.join(timeout=10)
            progress.close()
            session.close()
        signals.restore()
    print(json.dumps({"out": str(out), "written": rec.written, "dropped": rec.dropped,
                      "decode_errors": rec.decode_errors, "seconds": round(time.monotonic() - t0, 3)}))
    return 0 if rec.written > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
