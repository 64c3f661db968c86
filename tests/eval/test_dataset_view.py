"""``vitreo dataset view`` and LeRobot's own ``lerobot-dataset-viz`` on a (small) dataset of ours."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from vitreo.eval.dashboard import blueprint_views as views
from vitreo.eval.dashboard import rrd_print as rrd_text


def verify(rrd: Path) -> None:
    exe = str(Path(sys.executable).with_name("rerun"))
    v = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, RERUN_ANALYTICS="false"))
    assert v.returncode == 0 and "verified without error" in v.stdout + v.stderr, v.stderr[-2000:]


@pytest.fixture(scope="module")
def pixels_dataset(tmp_path_factory):
    from vitreo.datasets.demos import DemosConfig, run

    root = tmp_path_factory.mktemp("dsv") / "reach_pixels"
    run(DemosConfig(root=str(root), episodes=2, obs="pixels", progress=False))
    return root


def test_dataset_view_writes_the_dashboard_layout(pixels_dataset, tmp_path):
    from vitreo.cli import main
    from vitreo.eval.dashboard import entity_paths

    rrd = tmp_path / "ds.rrd"
    assert main(["dataset", "view", str(pixels_dataset), "--episode", "1", "--out", str(rrd), "--no-open"]) == 0
    verify(rrd)
    text = rrd_text(rrd)
    for path in entity_paths("demonstration", 1):
        assert path in text, path
    assert "/demonstration/episode_000" not in text  # --episode 1 only
    vs = views(text)
    o = "/demonstration/episode_001"
    assert vs[f"{o}/plots/rcm_error"] == ("TimeSeries", "dataset reach_pixels: RCM error [mm] (tool inside)")
    assert f"{o}/actions/theta1_vel_norm" in text and f"{o}/state/mm/d3_mm" in text
    assert re.search(r"\[episode 1 \(seed 1\)\]", text)
    assert main(["dataset", "view", str(pixels_dataset), "--episode", "5", "--out", str(rrd), "--no-open"]) == 2


def test_lerobot_dataset_viz_works_on_our_folders(pixels_dataset, tmp_path):
    exe = Path(sys.executable).with_name("lerobot-dataset-viz")
    env = dict(os.environ, RERUN_ANALYTICS="false", HF_HUB_OFFLINE="1")
    p = subprocess.run([str(exe), "--repo-id", "vitreo/reach_pixels", "--root", str(pixels_dataset),
                        "--episode-index", "1", "--save", "1", "--output-dir", str(tmp_path), "--num-workers", "0"],
                       capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    rrds = list(tmp_path.glob("*.rrd"))
    assert len(rrds) == 1, (rrds, p.stderr[-2000:])
    verify(rrds[0])
    text = rrd_text(rrds[0])
    for entity in ("/observation.images.microscope", "/action", "/state", "/next.reward"):
        assert entity in text, entity
    assert "frame_index" in text
