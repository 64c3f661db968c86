"""The rerun dashboards: the recording's own blueprint (views, titles, origins), entity paths and
timelines, read back from the ``.rrd`` with ``rerun rrd print``; the microscope's target marker."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

RERUN = str(Path(sys.executable).with_name("rerun"))
ENV = dict(os.environ, RERUN_ANALYTICS="false")


def rrd_text(rrd: Path) -> str:
    from vitreo.eval.dashboard import rrd_print

    return rrd_print(rrd)


def views(text: str) -> dict[str, tuple[str, str]]:
    from vitreo.eval.dashboard import blueprint_views

    return blueprint_views(text)


def verify(rrd: Path) -> None:
    v = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120, env=ENV)
    assert v.returncode == 0 and "verified without error" in v.stdout + v.stderr, v.stderr[-2000:]


def test_evaluation_dashboard_has_the_panels_timelines_and_entities(tmp_path):
    from vitreo.eval.dashboard import entity_paths
    from vitreo.eval.run import EvalConfig, run

    rrd = tmp_path / "run.rrd"
    # the policy reads state: the microscope image is rendered for the recording anyway
    run(EvalConfig(policy="analytic", baseline="analytic", episodes=2, rerun_episodes=2, out=str(tmp_path / "e"),
                   rerun=str(rrd), env_kwargs={"max_episode_steps": 30}, progress=False))
    verify(rrd)
    text = rrd_text(rrd)
    vs = views(text)
    for role, label in (("policy", "analytic expert"), ("baseline", "analytic expert (baseline)")):
        for ep in (0, 1):
            o = f"/{role}/episode_{ep:03d}"
            for path in entity_paths(role, ep):
                assert path in text, path
            # one panel per quantity, its unit in the title, the policy's name first
            for panel, title in (("rcm_error", "RCM error [mm]"), ("scleral_force", "scleral force [mN]"),
                                 ("tip_error", "tip error [mm]"), ("eye_rotation", "eye rotation [deg]")):
                cls, name = vs[f"{o}/plots/{panel}"]
                assert cls == "TimeSeries" and name.startswith(f"{label}: {title}"), (panel, cls, name)
            assert vs[f"{o}/actions"][1].startswith(f"{label}: actions")
            assert vs[f"{o}/microscope"][0] == "2D"
            assert vs[o][0] == "3D"
            for unit in ("rad", "mm", "rad_per_s", "mm_per_s"):
                assert f"{o}/state/{unit}" in vs, unit
            # actions and state entries by the env's names
            for name in ("theta1_vel_norm", "d3_vel_norm"):
                assert f"{o}/actions/{name}" in text
            for name in ("mm/d3_mm", "rad/theta1_rad", "mm/rcm_err_x_mm"):
                assert f"{o}/state/{name}" in text
            assert "/actions/a0" not in text
    for origin in ("/summary/outcomes", "/summary/figure", "/summary/coverage_map"):
        assert origin in vs, origin
    assert any(name == "summary" for name in re.findall(r"\[(summary)\]", text))
    assert re.search(r"\[episode 0 \(seed 0\)\]", text) and re.search(r"\[episode 1 \(seed 1\)\]", text)
    for timeline in ("sim_time", "step", "episode"):
        assert timeline in text, timeline
    assert "/microscope/image" in text and "EncodedImage" in text


def test_two_arm_and_tool_change_recordings_show_their_specifics(tmp_path):
    from vitreo.eval.dashboard import entity_paths
    from vitreo.eval.run import EvalConfig, run

    two = tmp_path / "two.rrd"
    run(EvalConfig(env_id="vitreo/EyeRotation-TwoArm-v0", policy="analytic", episodes=1, out=str(tmp_path / "t"),
                   rerun=str(two), env_kwargs={"max_episode_steps": 15}, progress=False))
    text = rrd_text(two)
    for path in entity_paths("policy", 0, two_tools=True):
        assert path in text, path
    for series in ("eye_rotation_error_deg", "view_angle_deg", "limit_success"):
        assert f"/policy/episode_000/plots/eye_rotation/{series}" in text, series
    assert "incision 2" in text

    tc = tmp_path / "tc.rrd"
    # 200 steps (4 s): the expert has handed the old instrument to its holder and taken the new one
    run(EvalConfig(env_id="vitreo/ToolChange-iORBIS-v0", policy="analytic", episodes=1, out=str(tmp_path / "c"),
                   rerun=str(tc), env_kwargs={"max_episode_steps": 200}, progress=False))
    text = rrd_text(tc)
    for path in entity_paths("policy", 0, tool_change=True):
        assert path in text, path
    assert "holder 2" in text
    events = re.findall(r"clamp: instrument (\d) (taken from holder|handed over to holder) (\d)", text)
    assert len(events) == 2, events  # one hand-over to the shelf, one pick-up


def test_microscope_target_marker_sits_on_the_rendered_target():
    """The ring drawn on the microscope image is where MuJoCo renders the target site (green)."""
    from PIL import Image

    import vitreo.envs as venvs
    from vitreo.eval.dashboard import Tracer

    for env_id in ("vitreo/RetinalReach-iORBIS-v0", "vitreo/RetinalReach-TwoArm-v0"):
        env = venvs.make(env_id)
        env.reset(seed=3)
        tr = Tracer(env)
        tr.start()
        a = np.zeros(env.action_space.shape, np.float32)
        obs, r, _, _, info = env.step(a)
        tr.step(obs, a, info, r)
        t = tr.finish()
        env.close()
        im = t["images"][0]
        img = np.asarray(Image.open(io.BytesIO(im["jpeg"]))).astype(int)
        assert img.shape == (256, 256, 3)
        u, v = (round(x) for x in im["target_px"])
        assert 0 <= u < 256 and 0 <= v < 256
        px = img[v, u]
        assert px[1] > 200 and px[0] < 130 and px[2] < 150, (env_id, px)  # the green target site
        far = img[(v + 40) % 256, u]
        assert not (far[1] > 200 and far[0] < 130), far  # the retina around it is not green


@pytest.mark.parametrize("limit", [0.0019, 0.8])
def test_rcm_panel_range_shows_the_target_or_the_fault(limit):
    """The RCM panel's y range: up to 1.2 x the 0.05 mm target for a small error, up to the fault line
    when the error comes near it; the same range for both roles."""
    from vitreo.eval import dashboard

    meta = dashboard.EnvMeta(env_id="x", state_labels=[], action_names=[], control_dt=0.02, eye_radius_mm=12.1,
                             trocars_mm=[[0, 0, 12]], rcm_fault_mm=1.0, force_fault_mN=200.0, tip_success_mm=0.05,
                             rotation_success_deg=None, eye_rotation_stop_deg=35.0, tool_change=False)
    small = {"info": {"rcm_error_mm": [0.0, 0.001], "scleral_force_mN": [1.0, 2.0], "tip_error_mm": [3.0, 1.0],
                      "eye_rotation_deg": [0.0, 0.1]}}
    big = {"info": {**small["info"], "rcm_error_mm": [0.0, limit]}}
    panels = {p["id"]: p for p in dashboard._panels(meta, [small, big])}
    lo, hi = panels["rcm_error"]["range"]
    assert lo == 0.0
    if limit < 0.05:
        assert hi == pytest.approx(0.06)
    else:
        assert hi == pytest.approx(1.1)
    names = [n for n, _, _ in panels["rcm_error"]["limits"]]
    assert names == ["target 0.05 mm", "fault 1 mm"]


def test_policy_names_in_titles(tmp_path):
    import json

    from vitreo.eval.dashboard import policy_label

    run = tmp_path / "runs" / "bc_seed0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"kind": "BCConfig", "steps": 10}))
    assert policy_label(str(run)) == "bc (runs/bc_seed0)"
    (run / "config.json").write_text(json.dumps({"kind": "SB3Config", "algo": "ppo"}))
    assert policy_label(str(run)) == "ppo (runs/bc_seed0)"
    assert policy_label("analytic") == "analytic expert"
