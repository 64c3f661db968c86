"""The rerun web viewer, served by ``vitreo view --web``, renders an evaluation recording in a real browser.

Needs Chromium (Debian package ``chromium``); skipped where it is absent. Chromium runs headless with
SwiftShader (software WebGL), is driven over the Chrome DevTools Protocol (``vitreo.eval.browser``), and the
test passes when a screenshot of the viewer shows the recording drawn, policy and baseline side by side (see
:func:`drawn_pixels`), with the RCM error in its own panel, below the 3D views and above the scleral force,
drawn in its own colour next to its 0.05 mm target line (see :func:`rcm_pixels`). The recording's
blueprint itself (every panel, title and origin) is checked in ``test_dashboard.py``.
"""

from __future__ import annotations

import io
import shutil

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
RENDER_TIMEOUT_S = 300  # SwiftShader renders on the CPU: 11-45 s (2 cores; 16 s in a full-suite run). The 125 s once
# measured late in a full run came from the test process having been left at real-time priority by the video
# encoder (see vitreo.datasets.store.kept_scheduling), which starved it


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


# the episode tab of the iORBIS reach: rows of the policy and baseline columns (dashboard.blueprint's shares):
# 3D view + microscope 3, RCM error 1.3, scleral force 1, tip error 1, eye rotation 1, actions/state tabs 1.4
ROW_SHARES = (3.0, 1.3, 1.0, 1.0, 1.0, 1.4)
TOP_PX, BOTTOM_PX = 60, 30  # rerun's top bar + tab bar, the collapsed time panel (measured at 1280 x 800)


def rcm_panel_band(height: int) -> tuple[float, float]:
    """Rows [px] of the RCM-error panels in the viewer's screenshot."""
    content = height - TOP_PX - BOTTOM_PX
    total = sum(ROW_SHARES)
    return TOP_PX + content * ROW_SHARES[0] / total, TOP_PX + content * sum(ROW_SHARES[:2]) / total


def rcm_pixels(png: bytes) -> dict:
    """Pixels of the RCM-error series colour (used by nothing else in the dashboard) and of the target
    line's colour, for the left (policy) and right (baseline) halves, and the rows of the former."""
    from vitreo.eval import browser, dashboard

    img = browser.rgb(png)
    h, w, _ = img.shape
    lo, hi = rcm_panel_band(h)
    rcm = browser.colour_mask(img, dashboard.RCM_COLOURS[0], 40)
    target = browser.colour_mask(img, dashboard.TARGET_COLOUR, 30)
    ys = np.nonzero(rcm)[0]
    band = slice(int(lo), int(hi))
    return {"rcm_left": int(rcm[:, : w // 2].sum()), "rcm_right": int(rcm[:, w // 2:].sum()),
            "rcm_rows": (int(ys.min()), int(ys.max())) if len(ys) else None, "band": (lo, hi),
            "target_left_in_band": int(target[band, : w // 2].sum()),
            "target_right_in_band": int(target[band, w // 2:].sum())}


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian package 'chromium')")
def test_web_viewer_renders_the_recording(tmp_path):
    from vitreo.eval import browser
    from vitreo.eval.run import EvalConfig, run

    rrd = tmp_path / "run.rrd"
    run(EvalConfig(policy="analytic", baseline="analytic", episodes=1, out=str(tmp_path / "e"), rerun=str(rrd),
                   progress=False))

    def drawn(png: bytes) -> bool:
        left, right = drawn_pixels(png)
        px = rcm_pixels(png)
        return left > 400 and right > 400 and px["rcm_left"] > 30 and px["rcm_right"] > 30

    with browser.viewer(rrd, 1280, 800, profile=tmp_path / "profile") as (page, url, server):
        shot, seconds = browser.screenshot_when(page, url, drawn, RENDER_TIMEOUT_S)
    (tmp_path / "viewer.png").write_bytes(shot or b"")
    assert seconds is not None, (f"the viewer did not draw the recording within {RENDER_TIMEOUT_S} s "
                                 f"(coloured pixels left, right: {drawn_pixels(shot) if shot else None}; "
                                 f"screenshot in {tmp_path / 'viewer.png'})")
    # the RCM error is drawn in its own panel, for the policy and the baseline, with its target line
    px = rcm_pixels(shot)
    lo, hi = px["band"]
    assert lo - 15 <= px["rcm_rows"][0] and px["rcm_rows"][1] <= hi + 15, px
    assert px["target_left_in_band"] > 50 and px["target_right_in_band"] > 50, px
    # `vitreo view --web` becomes the rerun server: stopping it leaves no server behind
    assert server.returncode is not None
    assert browser.group_gone(server.pid, 15), f"processes of the viewer's group {server.pid} outlived it"
