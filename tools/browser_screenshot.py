#!/usr/bin/env python
"""Screenshot a page that draws itself over time (the Rerun web viewer, the explorer) in headless Chromium.

A plain ``chromium --screenshot`` captures the first painted frame, which for the Rerun web
viewer is its loading screen. This drives Chromium over the DevTools protocol instead: it
opens the page, waits the given real time while the page loads its data and draws, and then
captures the viewport.

    python tools/browser_screenshot.py URL OUT.png [--wait 25] [--size 1600x1000]

With ``--serve-rrd FILE.rrd`` it first starts ``rerun --serve-web`` on the recording (web
viewer on --port, gRPC on --grpc-port) and opens the viewer page on it; ``--when frame@N``
adds the viewer's time-cursor fragment to the recording's URL.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

import websockets


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_http(url: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.3)
    raise SystemExit(f"nothing answered on {url} within {timeout:.0f} s")


async def _capture(ws_url: str, url: str, out: Path, wait_s: float, width: int, height: int,
                   script: str | None, clicks: tuple[tuple[int, int], ...] = ()) -> str | None:  # fmt: skip
    async with websockets.connect(ws_url, max_size=2**28) as ws:
        counter = 0

        async def call(method: str, **params):
            nonlocal counter
            counter += 1
            mine = counter
            await ws.send(json.dumps({"id": mine, "method": method, "params": params}))
            while True:
                msg = json.loads(await ws.recv())
                if msg.get("id") == mine:
                    if "error" in msg:
                        raise SystemExit(f"{method}: {msg['error']}")
                    return msg.get("result", {})

        await call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        await call("Page.enable")
        await call("Page.navigate", url=url)
        await asyncio.sleep(wait_s)
        result = None
        if script:
            value = await call("Runtime.evaluate", expression=script, returnByValue=True, awaitPromise=True)
            result = json.dumps(value.get("result", {}).get("value"))
            await asyncio.sleep(2.0)
        for x, y in clicks:  # a canvas app (the Rerun viewer) is driven by mouse events, not the DOM
            for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
                await call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
            await asyncio.sleep(3.0)
        shot = await call("Page.captureScreenshot", format="png")
        out.write_bytes(base64.b64decode(shot["data"]))
        return result


def screenshot(url: str, out: Path, wait_s: float = 25.0, size: tuple[int, int] = (1600, 1000),
               script: str | None = None, clicks: tuple[tuple[int, int], ...] = ()) -> str | None:  # fmt: skip
    """Open ``url`` in headless Chromium, wait ``wait_s`` real seconds, save the viewport to ``out``."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        raise SystemExit("no chromium on PATH (apt-get install chromium)")
    port = _free_port()
    profile = tempfile.mkdtemp(prefix="shot-profile-")
    proc = subprocess.Popen(
        [exe, "--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--enable-unsafe-swiftshader",
         "--use-angle=swiftshader", "--ignore-gpu-blocklist", f"--remote-debugging-port={port}",
         f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        _wait_http(f"http://127.0.0.1:{port}/json/version", 30)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        return asyncio.run(_capture(pages[0]["webSocketDebuggerUrl"], url, out, wait_s, size[0], size[1], script,
                                    clicks))  # fmt: skip
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("url", nargs="?", help="page to open (left out with --serve-rrd)")
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("--wait", type=float, default=25.0, help="real seconds to wait before the capture (default 25)")
    p.add_argument("--size", default="1600x1000", help="viewport WIDTHxHEIGHT (default 1600x1000)")
    p.add_argument("--serve-rrd", type=Path, help="serve this recording with rerun --serve-web and open it")
    p.add_argument("--when", help="time-cursor fragment for the recording, e.g. frame@0")
    p.add_argument("--port", type=int, default=9090)
    p.add_argument("--grpc-port", type=int, default=9876)
    p.add_argument("--script", help="JavaScript evaluated after the wait (its value is printed)")
    p.add_argument("--click", action="append", default=[], metavar="X,Y",
                   help="click at page pixel X,Y after the wait (repeatable, in order; 3 s after each)")
    a = p.parse_args()
    w, h = (int(x) for x in a.size.lower().split("x"))
    server = None
    url = a.url
    if a.serve_rrd is not None:
        server = subprocess.Popen(["rerun", "--serve-web", "--web-viewer-port", str(a.port), "--port",
                                   str(a.grpc_port), str(a.serve_rrd)], start_new_session=True)  # fmt: skip
        _wait_http(f"http://127.0.0.1:{a.port}", 60)
        rec = f"rerun+http://127.0.0.1:{a.grpc_port}/proxy"
        if a.when:
            rec += f"#when={a.when}"
        url = f"http://127.0.0.1:{a.port}/?url={urllib.parse.quote(rec, safe='')}"
    if url is None:
        p.error("give a URL or --serve-rrd")
    try:
        clicks = tuple(tuple(int(v) for v in c.split(",")) for c in a.click)
        value = screenshot(url, a.out, a.wait, (w, h), a.script, clicks)
        if value is not None:
            print(value)
    finally:
        if server is not None:
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=10)
    print(f"wrote {a.out} ({url})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
