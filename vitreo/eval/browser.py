"""Screenshots of a recording in the rerun web viewer, in headless Chromium (Debian package ``chromium``).

Used by the browser test (``tests/eval/test_web_viewer.py``) and by ``scripts/make_dashboard_screenshots.py``.
``vitreo view FILE --web`` serves the viewer and the recording on localhost; Chromium runs headless with
SwiftShader (software WebGL) and is driven over the Chrome DevTools Protocol. Both run in their own
process sessions, so stopping one stops its whole group, and every wait has a monotonic deadline.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            urllib.request.urlopen(url, timeout=2).read(64)
            return
        except OSError:
            time.sleep(0.3)
    raise TimeoutError(url)


def rgb(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def colour_mask(img: np.ndarray, colour, tol: int = 40) -> np.ndarray:
    """Pixels within ``tol`` (per channel) of ``colour``."""
    return (np.abs(img - np.asarray(colour)[None, None, :]) <= tol).all(axis=2)


def group_gone(pgid: int, timeout: float) -> bool:
    """Whether every process of group ``pgid`` has exited (they may take a moment after the leader)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.2)
    return False


def stop_group(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)


class Page:
    """A Chromium tab over the DevTools protocol (the synchronous websockets client, whose ``recv`` takes
    a timeout: nothing waits past a deadline)."""

    def __init__(self, ws) -> None:
        self.ws, self.counter = ws, 0

    def call(self, method: str, deadline: float, **params) -> dict:
        self.counter += 1
        self.ws.send(json.dumps({"id": self.counter, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self.counter:
                return msg.get("result", {})

    def screenshot(self, deadline: float) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", deadline, format="png")["data"])


@contextmanager
def viewer(rrd: str | Path, width: int = 1280, height: int = 800, profile: str | Path | None = None):
    """Serve ``rrd`` with ``vitreo view --web`` and open it in headless Chromium; yields
    ``(page, page_url, server)``. Stops both process groups on exit."""
    exe = chromium()
    if exe is None:
        raise RuntimeError("Chromium is not installed (Debian package 'chromium')")
    web, grpc, cdp = free_port(), free_port(), free_port()
    env = dict(os.environ, RERUN_ANALYTICS="false")
    server = subprocess.Popen([sys.executable, "-m", "vitreo.cli", "view", str(rrd), "--web", "--port", str(web),
                               "--grpc-port", str(grpc)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True, env=env)
    browser = None
    tmp = None
    if profile is None:
        tmp = tempfile.TemporaryDirectory(prefix="vitreo-chromium-")
        profile = tmp.name
    try:
        wait_http(f"http://127.0.0.1:{web}/", 60)
        browser = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--window-size={width},{height}", f"--remote-debugging-port={cdp}", f"--user-data-dir={profile}",
             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        wait_http(f"http://127.0.0.1:{cdp}/json/version", 60)
        tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{cdp}/json", timeout=30))
        ws_url = next(t["webSocketDebuggerUrl"] for t in tabs if t["type"] == "page")
        page_url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"
        from websockets.sync.client import connect

        # no proxy for localhost, no keep-alive pings (a busy software-rendering browser answers them late)
        with connect(ws_url, max_size=2**27, open_timeout=30, close_timeout=5, proxy=None,
                     ping_interval=None) as ws:
            page = Page(ws)
            page.call("Emulation.setDeviceMetricsOverride", time.monotonic() + 30, width=width, height=height,
                      deviceScaleFactor=1, mobile=False)
            yield page, page_url, server
    finally:
        for p in (browser, server):  # each in its own session: stop the whole process group
            if p is not None:
                stop_group(p)
        if tmp is not None:
            tmp.cleanup()


def screenshot_when(page: Page, page_url: str, done: Callable[[bytes], bool], timeout: float,
                    settle_s: float = 0.0, every_s: float = 4.0) -> tuple[bytes | None, float | None]:
    """Navigate to ``page_url`` and screenshot every ``every_s`` until ``done(png)`` or ``timeout``; then,
    after ``settle_s`` more, take the final one. Returns (last screenshot, seconds until done or None)."""
    t0 = time.monotonic()
    deadline = t0 + timeout
    last = None
    try:
        page.call("Page.navigate", deadline, url=page_url)
        while time.monotonic() < deadline:
            time.sleep(every_s)
            last = page.screenshot(deadline)
            if done(last):
                seconds = time.monotonic() - t0
                if settle_s > 0:
                    time.sleep(settle_s)
                    last = page.screenshot(time.monotonic() + 60)
                return last, seconds
    except TimeoutError:  # the browser stopped answering before the deadline
        pass
    return last, None
