"""Camera -> subscriber latency and throughput of 640x480 RGB-D frames over zenoh on loopback.

    pomona bench camera [--path FOLDER] [--seconds S] [--rate HZ] [--out results.json]

The camera service runs as its own process (``pomona camera --driver replay``) replaying a
recorded folder (default: 30 synthetic 640x480 frames from ``services/camera/fixtures.py``,
written to a temporary folder). This process subscribes with a plain zenoh subscriber:

* latency: ``stamp_ns`` (set by the driver when the frame is read, before the service encodes
  and publishes it) to the moment the sample reaches our callback (``receive``), and to the
  moment it is decoded into an ``RgbdFrame`` (``decoded``); camera paced at ``--rate`` Hz;
* throughput: the camera publishes as fast as it can (``--rate 0``); frames/s and MB/s of
  payload received, and the raw-image-equivalent MB/s (640*480*(3+2) bytes per frame), once
  receiving only and once decoding every frame in the callback (``-decoded``). zenoh drops
  samples under congestion, so frames/s is what arrives, not what was published.

Both for raw frames and compressed ones (``--compress``: JPEG q90 colour, PNG depth).
Both clocks are this host's ``time.time_ns()``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from pomona.common.codec import decode
from pomona.common.keys import KeySpace
from pomona.common.messages import RgbdFrame
from pomona.common.transport import LivenessWatcher, open_session
from tqdm import tqdm

RAW_BYTES_PER_FRAME = 640 * 480 * 3 + 640 * 480 * 2


class Collector:
    def __init__(self, decode_frames: bool) -> None:
        self.decode_frames = decode_frames
        self.lock = threading.Lock()
        self.receive_ms: list[float] = []
        self.decoded_ms: list[float] = []
        self.frames = 0
        self.bytes = 0
        self.recording = False

    def on_sample(self, sample) -> None:  # zenoh callback
        t_recv = time.time_ns()
        payload = sample.payload.to_bytes()
        if not self.recording:
            return
        if self.decode_frames:
            frame = decode(payload, RgbdFrame)
            t_dec = time.time_ns()
            with self.lock:
                self.receive_ms.append((t_recv - frame.stamp_ns) / 1e6)
                self.decoded_ms.append((t_dec - frame.stamp_ns) / 1e6)
        with self.lock:
            self.frames += 1
            self.bytes += len(payload)


def _start_camera(path: Path, robot_id: str, rate: float, compress: bool) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "pomona.cli", "camera", "--driver", "replay", "--path", str(path),
           "--robot-id", robot_id, "--rate", str(rate)] + (["--compress"] if compress else [])
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run_case(session, path: Path, *, rate: float, compress: bool, seconds: float, decode_frames: bool,
             tag: str) -> dict:
    robot_id = f"bench{os.getpid()}{tag}"
    ks = KeySpace(robot_id)
    col = Collector(decode_frames)
    sub = session.declare_subscriber(ks.camera_frame, col.on_sample)
    watcher = LivenessWatcher(session, ks)
    proc = _start_camera(path, robot_id, rate, compress)
    try:
        watcher.wait_for(["camera"], 30.0)
        time.sleep(1.0)  # warm-up
        col.recording = True
        t0 = time.monotonic()
        with tqdm(total=int(seconds), desc=tag, unit="s", file=sys.stderr) as bar:
            while (el := time.monotonic() - t0) < seconds:
                time.sleep(min(1.0, seconds - el))
                bar.n = int(time.monotonic() - t0)
                bar.refresh()
        col.recording = False
        elapsed = time.monotonic() - t0
    finally:
        _stop(proc)
        sub.undeclare()
        watcher.undeclare()
    out = {"case": tag, "rate_hz": rate, "compress": compress, "seconds": round(elapsed, 2), "frames": col.frames,
           "frames_per_s": col.frames / elapsed, "payload_MB_per_s": col.bytes / elapsed / 1e6,
           "image_MB_per_s": col.frames * RAW_BYTES_PER_FRAME / elapsed / 1e6,
           "payload_bytes_per_frame": col.bytes / max(col.frames, 1)}
    if decode_frames and col.receive_ms:
        for name, values in (("receive", col.receive_ms), ("decoded", col.decoded_ms)):
            arr = np.asarray(values)
            out[f"{name}_ms_median"] = float(np.median(arr))
            out[f"{name}_ms_p90"] = float(np.quantile(arr, 0.9))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona bench camera", description=__doc__.split("\n\n")[0])
    p.add_argument("--path", help="recorded folder to replay (default: 30 synthetic frames)")
    p.add_argument("--seconds", type=float, default=8.0, help="measuring time per case")
    p.add_argument("--rate", type=float, default=30.0, help="camera rate for the latency cases")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args(argv)
    with contextlib.ExitStack() as stack:
        if args.path:
            path = Path(args.path)
        else:
            from pomona.services.camera import fixtures

            path = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_camera_")))
            fixtures.write_synthetic_folder(path, 30)
        session = open_session()
        stack.callback(session.close)
        results = []
        for compress in (False, True):
            kind = "compressed" if compress else "raw"
            results.append(run_case(session, path, rate=args.rate, compress=compress, seconds=args.seconds,
                                    decode_frames=True, tag=f"latency-{kind}"))
            for decode_frames in (False, True):
                results.append(run_case(session, path, rate=0.0, compress=compress, seconds=args.seconds,
                                        decode_frames=decode_frames,
                                        tag=f"throughput-{kind}{'-decoded' if decode_frames else ''}"))
    report = {"bench": "camera", "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
              "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cpus", "path": args.path or
              "synthetic 30 frames", "results": results}
    text = json.dumps(report, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
