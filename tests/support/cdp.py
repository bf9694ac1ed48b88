"""A screenshot of a page in headless Chromium after *real* seconds, through the DevTools protocol.

``chromium --screenshot`` fires at the load event (or after a *virtual* time budget, which
does not advance while WebAssembly compiles), so a wasm app like Rerun's web viewer is
still on its loading screen. Here Chromium runs with ``--remote-debugging-port``, we wait
in real time and then ask for ``Page.captureScreenshot``.
"""

from __future__ import annotations

import base64
import json
import subprocess
import time
import urllib.request
from pathlib import Path

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader")


class Cdp:
    """Calls over one open DevTools websocket (``websockets.sync`` connection)."""

    def __init__(self, ws: object) -> None:
        self._ws = ws
        self._id = 0

    def call(self, method: str, timeout_s: float = 30.0, **params: object) -> dict:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            msg = json.loads(self._ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def evaluate(self, expression: str) -> object:
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return res.get("result", {}).get("value")


def screenshot(browser: str, url: str, png: Path, profile: Path, port: int, *, wait_s: float = 20.0,
               size: tuple[int, int] = (1280, 800)) -> dict[str, object]:
    """Open ``url``, wait ``wait_s`` real seconds, write a PNG; returns what the page reported
    (title, whether a WebGL/WebGPU context could be created)."""
    cmd = [browser, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--remote-debugging-port={port}",
           f"--window-size={size[0]},{size[1]}", url]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        pages: list[dict] = []
        while time.monotonic() < deadline and not pages:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as resp:
                    pages = [p for p in json.load(resp) if p.get("type") == "page"]
            except OSError:
                time.sleep(0.3)
        if not pages:
            raise RuntimeError("chromium's DevTools endpoint did not come up")
        from websockets.sync.client import connect

        with connect(pages[0]["webSocketDebuggerUrl"], max_size=64 * 2**20, open_timeout=10) as ws:
            cdp = Cdp(ws)
            time.sleep(wait_s)
            info = {
                "title": cdp.evaluate("document.title"),
                "webgl": cdp.evaluate("!!document.createElement('canvas').getContext('webgl2')"),
                "webgpu": cdp.evaluate("!!navigator.gpu"),
            }
            shot = cdp.call("Page.captureScreenshot", format="png")
            png.write_bytes(base64.b64decode(shot["data"]))
            return info
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
