"""Two separate processes exchange every message type over zenoh on loopback.

tests/helper_msg_peer.py runs as a sender and a receiver. Every registered schema goes
through publish/subscribe (raw and with image compression), and through a query and its
reply, and a 640x480 RGB-D frame is published too. Each side decodes with the schema module
and compares with its own copy regenerated from the same seed.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pomona.common.codec import SCHEMAS

HERE = Path(__file__).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_every_message_type_crosses_two_processes() -> None:
    rid, port = f"t{os.getpid()}two", _free_port()
    cmd = [sys.executable, str(HERE / "helper_msg_peer.py")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    rx = subprocess.Popen([*cmd, "receiver", "--robot-id", rid, "--port", str(port)], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tx = subprocess.Popen([*cmd, "sender", "--robot-id", rid, "--port", str(port)], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = rx.communicate(timeout=150)
        assert rx.returncode == 0, err[-3000:]
        _, tx_err = tx.communicate(timeout=30)
        assert tx.returncode == 0, tx_err[-3000:]
    finally:
        for p in (rx, tx):
            if p.poll() is None:
                p.kill()
    results = json.loads(out.strip().splitlines()[-1])
    assert set(SCHEMAS) <= set(results) and "RgbdFrame@640x480" in results
    failures = {name: r for name, r in results.items()
                if any(v != "ok" for v in r.values()) or len(r) < (2 if "@" in name else 3)}
    assert not failures, failures
