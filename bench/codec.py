"""``pomona bench codec``: the message layer's cost on a 640x480 RGB-D frame.

Measured, each as the median of ``--n`` repetitions:

* ``encode`` / ``decode`` of an :class:`RgbdFrame`, raw (dtype + shape + bytes) and
  compressed (JPEG colour, PNG depth);
* ``raw zenoh``: ``Publisher.put(bytes)`` of the encoded frame's bytes to a subscriber in a
  second process (connected over TCP on 127.0.0.1), one message in flight: the time from
  ``put`` until that process's callback has the bytes and its tiny acknowledgement is back;
* ``ours``: ``TypedPublisher.put(frame)`` to a ``subscribe()`` callback in that process that
  has decoded the frame before acknowledging (encode + the same transport + decode), raw and
  compressed. The acknowledgement costs the same in both, so the ratio is fair.

Throughput is frame bytes (colour + depth, 1 536 000 B) per second, so every line is
comparable; the ratio ``ours / raw zenoh`` is the overhead of our layer. The frame is
synthetic but image-like (smooth colour with sensor noise, depth of planes and a sphere with
noise and holes), so JPEG/PNG work on realistic content.
"""

from __future__ import annotations

import argparse
import json
import platform
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pomona.common.keys import KeySpace
from pomona.common.messages import CameraIntrinsics, Pose, RgbdFrame
from pomona.common.transport import (
    LivenessWatcher,
    TransportConfig,
    TypedPublisher,
    declare_token,
    open_session,
    subscribe,
)
from tqdm import tqdm

H, W = 480, 640


def synthetic_frame(seed: int = 7) -> RgbdFrame:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    color = np.stack([110 + 80 * np.sin(x / 57.0) * np.cos(y / 83.0), 140 + 60 * np.cos(x / 31.0 + y / 97.0),
                      90 + 50 * np.sin((x - y) / 71.0)], axis=-1)
    color += rng.normal(0, 4, color.shape)  # sensor noise
    depth_m = 1.2 - 0.0004 * x + 0.0002 * y
    r2 = (x - 400) ** 2 + (y - 200) ** 2
    sphere = r2 < 90**2
    depth_m[sphere] = 0.6 - np.sqrt(np.maximum(0, 90**2 - r2[sphere])) * 0.0004
    depth = np.round(depth_m * 1000 + rng.normal(0, 2, depth_m.shape))
    depth[rng.random(depth.shape) < 0.02] = 0  # holes
    return RgbdFrame(stamp_ns=time.time_ns(), seq=seed, frame_id="camera_color_optical_frame",
                     color=np.clip(color, 0, 255).astype(np.uint8), depth=depth.astype(np.uint16),
                     intrinsics=CameraIntrinsics(width=W, height=H, fx=615.0, fy=615.0, cx=320.0, cy=240.0),
                     camera_pose_world=Pose(np.array([0.3, 0.1, 0.5]), np.array([0.0, 0.0, 0.0, 1.0])))


def frame_bytes(f: RgbdFrame) -> int:
    return f.color.nbytes + f.depth.nbytes


def time_it(fn: Callable[[], object], n: int, label: str) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in tqdm(range(n), desc=label, leave=False):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ECHO = "benchecho"
KEYS = {"raw": "raw", "ours": "ours", "z": "z"}


def _keys(ks: KeySpace) -> tuple[dict[str, str], str]:
    base = f"{ks.prefix}/@bench/codec"
    return {k: f"{base}/{v}" for k, v in KEYS.items()}, f"{base}/ack"


def echo(port: int, robot_id: str) -> int:
    """The receiving process: acknowledge every frame (after decoding it, for ours / z)."""
    ks = KeySpace(robot_id)
    keys, ack_key = _keys(ks)
    s = open_session(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))
    ack = s.declare_publisher(ack_key)

    def raw_cb(sample) -> None:
        ack.put(str(len(sample.payload.to_bytes())).encode())

    def frame_cb(f: RgbdFrame) -> None:
        ack.put(str(f.seq).encode())

    entities = [s.declare_subscriber(keys["raw"], raw_cb), subscribe(s, keys["ours"], RgbdFrame, frame_cb),
                subscribe(s, keys["z"], RgbdFrame, frame_cb)]
    stop = threading.Event()
    entities.append(s.declare_subscriber(f"{ack_key}/stop", lambda _s: stop.set()))
    token = declare_token(s, ks.health(ECHO))
    stop.wait(600)
    token.undeclare()
    for e in entities:
        e.undeclare()
    ack.undeclare()
    s.close()
    return 0


class Loopback:
    """This process publishes; a second process (``echo``) receives and acknowledges."""

    def __init__(self) -> None:
        port = _free_port()
        self.ks = KeySpace(f"bench{port}")
        self.keys, ack_key = _keys(self.ks)
        self.tx = open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))
        self.arrived = threading.Event()
        self.acks: list[bytes] = []

        def on_ack(sample) -> None:
            self.acks.append(sample.payload.to_bytes())
            self.arrived.set()

        self._ack_sub = self.tx.declare_subscriber(ack_key, on_ack)
        self._stop_pub = self.tx.declare_publisher(f"{ack_key}/stop")
        self.proc = subprocess.Popen([sys.executable, "-m", "pomona.bench.codec", "--echo", str(port), self.ks.robot_id])
        watcher = LivenessWatcher(self.tx, self.ks)
        try:
            watcher.wait_for([ECHO], 60.0)
        finally:
            watcher.undeclare()
        time.sleep(0.3)

    def close(self) -> None:
        self._stop_pub.put(b"stop")
        try:
            self.proc.wait(10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._stop_pub.undeclare()
        self._ack_sub.undeclare()
        self.tx.close()


def one_in_flight(lb: Loopback, put: Callable[[], None], n: int, label: str, timeout_s: float = 10.0) -> list[float]:
    def once() -> None:
        lb.arrived.clear()
        put()
        if not lb.arrived.wait(timeout_s):
            raise TimeoutError(f"{label}: no acknowledgement within {timeout_s} s")

    # Warm-up: routes and buffers. The receiver's subscriber declaration can take a while to
    # reach this process on a loaded machine, and a sample published before it arrives is
    # dropped, so the first acknowledged put may need a few tries.
    deadline = time.monotonic() + timeout_s
    while True:
        lb.arrived.clear()
        put()
        if lb.arrived.wait(0.5):
            break
        if time.monotonic() > deadline:
            raise TimeoutError(f"{label}: no acknowledgement within {timeout_s} s")
    for _ in range(2):
        once()
    return time_it(once, n, label)


def bench_raw_zenoh(lb: Loopback, payload: bytes, n: int) -> list[float]:
    pub = lb.tx.declare_publisher(lb.keys["raw"])
    time.sleep(0.2)
    try:
        times = one_in_flight(lb, lambda: pub.put(payload), n, "raw zenoh put->sub")
    finally:
        pub.undeclare()
    if lb.acks[-1] != str(len(payload)).encode():
        raise RuntimeError(f"raw zenoh delivered {lb.acks[-1]!r} bytes, expected {len(payload)}")
    return times


def bench_ours(lb: Loopback, frame: RgbdFrame, n: int, compress: bool) -> list[float]:
    pub = TypedPublisher(lb.tx, lb.keys["z" if compress else "ours"], RgbdFrame, compress_images=compress)
    time.sleep(0.2)
    try:
        times = one_in_flight(lb, lambda: pub.put(frame), n,
                              f"ours put->decoded ({'compressed' if compress else 'raw'})")
    finally:
        pub.undeclare()
    if lb.acks[-1] != str(frame.seq).encode():
        raise RuntimeError(f"the receiver decoded {lb.acks[-1]!r}, expected frame seq {frame.seq}")
    return times


def summarise(times: list[float], nbytes: int) -> dict[str, float]:
    med = statistics.median(times)
    return {"median_ms": med * 1e3, "p90_ms": float(np.percentile(times, 90)) * 1e3,
            "mb_per_s": nbytes / med / 1e6}


def run(n: int) -> dict:
    frame = synthetic_frame()
    nbytes = frame_bytes(frame)
    raw_payload = frame.encode()
    z_payload = frame.encode(compress_images=True)
    res: dict[str, dict[str, float]] = {
        "encode_raw": summarise(time_it(lambda: frame.encode(), n, "encode raw"), nbytes),
        "decode_raw": summarise(time_it(lambda: RgbdFrame.decode(raw_payload), n, "decode raw"), nbytes),
        "encode_compressed": summarise(time_it(lambda: frame.encode(compress_images=True), n,
                                               "encode compressed"), nbytes),
        "decode_compressed": summarise(time_it(lambda: RgbdFrame.decode(z_payload), n, "decode compressed"),
                                       nbytes),
    }
    lb = Loopback()
    try:
        res["raw_zenoh_put_sub"] = summarise(bench_raw_zenoh(lb, raw_payload, n), nbytes)
        res["ours_put_sub_raw"] = summarise(bench_ours(lb, frame, n, compress=False), nbytes)
        res["ours_put_sub_compressed"] = summarise(bench_ours(lb, frame, n, compress=True), nbytes)
        res["raw_zenoh_put_sub_compressed_bytes"] = summarise(bench_raw_zenoh(lb, z_payload, n), nbytes)
    finally:
        lb.close()
    raw = res["raw_zenoh_put_sub"]["median_ms"]
    return {
        "n": n, "frame_bytes": nbytes, "encoded_raw_bytes": len(raw_payload),
        "encoded_compressed_bytes": len(z_payload), "results": res,
        "ratio_ours_raw_vs_raw_zenoh": res["ours_put_sub_raw"]["median_ms"] / raw,
        "ratio_ours_compressed_vs_raw_zenoh": res["ours_put_sub_compressed"]["median_ms"] / raw,
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
    }


def markdown(r: dict) -> str:
    res = r["results"]
    rows = [("encode, raw", "encode_raw"), ("decode, raw", "decode_raw"),
            ("encode, compressed (JPEG q90 + PNG)", "encode_compressed"),
            ("decode, compressed", "decode_compressed"),
            ("raw zenoh put -> subscriber (encoded raw bytes)", "raw_zenoh_put_sub"),
            ("ours: TypedPublisher.put -> subscribe() decoded, raw", "ours_put_sub_raw"),
            ("raw zenoh put -> subscriber (compressed bytes)", "raw_zenoh_put_sub_compressed_bytes"),
            ("ours: TypedPublisher.put -> subscribe() decoded, compressed", "ours_put_sub_compressed")]
    lines = ["| step | median | p90 | frame MB/s |", "|---|---|---|---|"]
    for label, key in rows:
        s = res[key]
        lines.append(f"| {label} | {s['median_ms']:.2f} ms | {s['p90_ms']:.2f} ms | {s['mb_per_s']:.0f} |")
    lines.append("")
    lines.append(f"Sizes: frame {r['frame_bytes']} B, encoded raw {r['encoded_raw_bytes']} B, "
                 f"compressed {r['encoded_compressed_bytes']} B "
                 f"({r['frame_bytes'] / r['encoded_compressed_bytes']:.1f}x smaller).")
    lines.append(f"Overhead of our layer over raw zenoh (median time ratio): raw "
                 f"**{r['ratio_ours_raw_vs_raw_zenoh']:.2f}x**, compressed "
                 f"**{r['ratio_ours_compressed_vs_raw_zenoh']:.2f}x**.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pomona bench codec", description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=50, help="repetitions per measurement (median reported)")
    p.add_argument("--out", type=Path, default=None, help="folder for codec.json")
    p.add_argument("--echo", nargs=2, metavar=("PORT", "ROBOT_ID"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.echo:
        return echo(int(a.echo[0]), a.echo[1])
    if a.n < 1:
        p.error("--n must be at least 1")
    r = run(a.n)
    print(markdown(r))
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "codec.json").write_text(json.dumps(r, indent=2))
        print(f"wrote {a.out / 'codec.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
