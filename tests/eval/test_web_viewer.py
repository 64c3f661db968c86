"""The rerun web viewer, served by ``vitreo view --web``, renders an evaluation recording in a real browser.

Needs Chromium (Debian package ``chromium``); skipped where it is absent. Chromium runs headless with
SwiftShader (software WebGL), is driven over the Chrome DevTools Protocol, and the test passes when a
screenshot of the viewer shows the recording drawn, policy and baseline side by side (see
:func:`drawn_pixels`).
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
import time
import urllib.request

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
RENDER_TIMEOUT_S = 300  # SwiftShader renders on the CPU: 11-45 s (2 cores; 16 s in a full-suite run). The 125 s once
# measured late in a full run came from the test process having been left at real-time priority by the video
# encoder (see vitreo.datasets.store.kept_scheduling), which starved it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_http(url: str, timeout: float) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            urllib.request.urlopen(url, timeout=2).read(64)
            return
        except OSError:
            time.sleep(0.3)
    raise TimeoutError(url)


def drawn_pixels(png: bytes) -> tuple[int, int]:
    """Coloured pixels in the left and right halves of the viewer's panels (below the top bar and the
    first panel headers, right of the width of rerun's sources list).

    The recording draws, in colour, the tool trajectory, the trocar, the target and the time-series lines
    and legends — policy on the left, baseline on the right. Rerun's own pages (welcome screen, loading,
    notifications) are black, grey and white there (measured: 0 coloured pixels on the welcome screen,
    ~3,000-6,000 with the recording drawn)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)[90:, 200:]
    coloured = (img.max(axis=2) - img.min(axis=2)) > 60
    half = 440  # x = 640 in the 1280-wide window: the boundary between policy and baseline
    return int(coloured[:, :half].sum()), int(coloured[:, half:].sum())


def _screenshots(ws_url: str, page_url: str, timeout: float):
    """Navigate the page to ``page_url`` and screenshot it every few seconds until both halves are drawn or
    ``timeout`` has passed; returns (last screenshot, seconds until drawn or None).

    The synchronous websockets client, whose ``recv`` takes a timeout: nothing here can wait past the
    deadline (an asyncio version hung in CI once the deadline had passed)."""
    from websockets.sync.client import connect

    t0 = time.monotonic()
    deadline = t0 + timeout  # for everything: messages arriving while we wait for a reply do not extend it
    last = None
    # no proxy for localhost, no keep-alive pings (a busy software-rendering browser answers them late)
    with connect(ws_url, max_size=2**27, open_timeout=30, close_timeout=5, proxy=None, ping_interval=None) as ws:
        counter = 0

        def call(method, **params):
            nonlocal counter
            counter += 1
            ws.send(json.dumps({"id": counter, "method": method, "params": params}))
            while True:
                msg = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
                if msg.get("id") == counter:
                    return msg.get("result", {})

        try:
            call("Page.navigate", url=page_url)
            while time.monotonic() < deadline:
                time.sleep(4)
                shot = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
                last = shot
                left, right = drawn_pixels(shot)
                if left > 400 and right > 400:  # both sides drawn
                    return shot, time.monotonic() - t0
        except TimeoutError:  # the browser stopped answering before the deadline
            pass
    return last, None


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian package 'chromium')")
def test_web_viewer_renders_the_recording(tmp_path):
    from vitreo.eval.run import EvalConfig, run

    rrd = tmp_path / "run.rrd"
    run(EvalConfig(policy="analytic", baseline="analytic", episodes=1, out=str(tmp_path / "e"), rerun=str(rrd),
                   progress=False))
    web, grpc, cdp = _free_port(), _free_port(), _free_port()
    server = subprocess.Popen([sys.executable, "-m", "vitreo.cli", "view", str(rrd), "--web", "--port", str(web),
                               "--grpc-port", str(grpc)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True)
    browser = None
    try:
        _wait_http(f"http://127.0.0.1:{web}/", 60)
        browser = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--window-size=1280,800", f"--remote-debugging-port={cdp}", f"--user-data-dir={tmp_path / 'profile'}",
             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        _wait_http(f"http://127.0.0.1:{cdp}/json/version", 60)
        tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{cdp}/json", timeout=30))
        ws_url = next(t["webSocketDebuggerUrl"] for t in tabs if t["type"] == "page")
        page = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"
        shot, seconds = _screenshots(ws_url, page, RENDER_TIMEOUT_S)
        (tmp_path / "viewer.png").write_bytes(shot or b"")
        assert seconds is not None, (f"the viewer did not draw the recording within {RENDER_TIMEOUT_S} s "
                                     f"(coloured pixels left, right: {drawn_pixels(shot) if shot else None}; "
                                     f"screenshot in {tmp_path / 'viewer.png'})")
    finally:
        for p in (browser, server):  # each in its own session: stop the whole process group
            if p is not None:
                _stop_group(p)
    # `vitreo view --web` becomes the rerun server: stopping it leaves no server behind
    assert server.returncode is not None
    assert _group_gone(server.pid, 15), f"processes of the viewer's group {server.pid} outlived it"


def _group_gone(pgid: int, timeout: float) -> bool:
    """Whether every process of group ``pgid`` has exited (they may take a moment after the leader)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.2)
    return False


def _stop_group(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
