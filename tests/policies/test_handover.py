"""The hand-over pixel policy (``vitreo train bc --image-feed handover``, issue #14's pixel row): which
estimate it acts on, the zoom heads' clipped targets, every part trained on a tiny cross-hair zoom dataset,
DAgger on the zoom heads, a resumed run ending with an uninterrupted run's weights, `vitreo eval` making the env it needs, and the
errors for data it cannot use."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vitreo.datasets.demos import DemosConfig, run as record
from vitreo.policies import load_policy
from vitreo.policies.handover import (AGREE_MM, FINE_MM, NEAR_MM, SWITCH_MM, HandoverPolicy, handover, load_handover,
                                      near_target)
from vitreo.runs import latest_checkpoint
from vitreo.train.bc import train
from vitreo.train.config import BCConfig
from vitreo.train.handover import marker_loss, part_plan, wide_marker_xy

STEPS = 20  # controller steps of the tiny runs: the heads get 6, 3 and 6


@pytest.fixture(scope="module")
def zoom_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("handover") / "px"
    record(DemosConfig(root=str(root), episodes=2, obs="pixels", zoom_view=True, target_marker="crosshair",
                       target_region="visible", progress=False))
    return root


def _cfg(ds, out, **kw):
    return BCConfig(dataset=str(ds), out=str(out), steps=STEPS, image_feed="handover", progress=False, save_every=4,
                    log_every=2, **kw)


def test_the_handover_picks_the_estimate_by_distance_and_agreement():
    tip = torch.tensor([1.0, 2.0])
    far = tip + torch.tensor([SWITCH_MM + 0.5, 0.0])
    near = torch.tensor([0.2, 0.0])  # in units of NEAR_MM: 0.3 mm
    g2t, which = handover(tip, far, near, near)
    assert which == "wide" and torch.allclose(g2t, far - tip)
    close = tip + torch.tensor([0.5 * SWITCH_MM, 0.0])
    fine = near + 0.5 * AGREE_MM / NEAR_MM  # agrees with the zoom head: the fine head's
    g2t, which = handover(tip, close, near, fine)
    assert which == "fine" and torch.allclose(g2t, fine * NEAR_MM)
    g2t, which = handover(tip, close, near, torch.zeros(2))  # the fine head reads 0, the zoom head 0.3 mm
    assert which == "zoom" and torch.allclose(g2t, near * NEAR_MM)
    beyond = torch.tensor([1.1 * FINE_MM / NEAR_MM, 0.0])  # the zoom head puts the target beyond FINE_MM
    assert handover(tip, close, beyond, beyond)[1] == "zoom"


def test_zoom_targets_are_clipped_to_the_unit_disc():
    d = torch.tensor([[0.3, -0.4], [3.0, 4.0]])
    t = near_target(d)
    assert torch.allclose(t[0], d[0] / NEAR_MM)  # inside: the offset itself
    assert torch.allclose(t[1].norm(), torch.tensor(1.0)) and torch.allclose(t[1] / t[1].norm(), d[1] / 5.0)


def test_the_marker_projection_lands_on_the_rendered_marker():
    """wide_marker_xy, from the state alone, against the marker as rendered: the centroid of what the target
    dot adds to the microscope image (rendered with and without it), on targets across the visible region."""
    import gymnasium as gym
    import numpy as np

    import vitreo.envs  # noqa: F401
    from vitreo.envs.retinal_reach import IORBIS_STATE_LABELS

    env = gym.make("vitreo/RetinalReach-iORBIS-v0", obs_mode="pixels", target_region="visible")
    u = env.unwrapped
    site = u._target_site
    offsets = []
    try:
        for seed in range(8):
            obs, _ = env.reset(seed=seed)
            with_dot = obs["pixels"].astype(np.float64)
            rgba = u.model.site_rgba[site].copy()
            u.model.site_rgba[site, 3] = 0.0
            without = u._renderer.render(u.data).astype(np.float64)
            u.model.site_rgba[site] = rgba
            w = np.abs(with_dot - without).sum(-1)
            assert w.max() > 50, "the dot is not in the image"
            rows, cols = np.nonzero(w > 0.2 * w.max())
            wt = w[rows, cols]
            centre = np.array([(cols * wt).sum(), (rows * wt).sum()]) / wt.sum() + 0.5  # pixel centres
            xy = wide_marker_xy(torch.as_tensor(obs["state"])[None], list(IORBIS_STATE_LABELS))[0].numpy()
            offsets.append(np.linalg.norm((xy + 1.0) / 2.0 * with_dot.shape[1] - centre))
    finally:
        env.close()
    assert max(offsets) < 0.5, offsets  # pixels (0.14 mm each)


def test_the_marker_loss_is_least_on_the_marker():
    """The cross-entropy is lowest for a map peaked at the marker's cell (one cell wide, as its target) and
    rises as the peak moves off it, in either direction."""
    xy = torch.tensor([[0.3, -0.5]])
    w = 64
    col, row = ((0.3 + 1) * w - 0.5) / 2, ((-0.5 + 1) * w - 0.5) / 2  # the marker's cell, fractional
    r, c = torch.meshgrid(torch.arange(w), torch.arange(w), indexing="ij")

    def loss(dr, dc):
        return float(marker_loss((-0.5 * ((r - row - dr) ** 2 + (c - col - dc) ** 2))[None], xy))

    along = [loss(0, d) for d in (0, 1, 3, 10)]
    assert along == sorted(along) and along[-1] > along[0] + 20, along
    assert loss(0, 0) < min(loss(0, -1), loss(-1, 0), loss(1, 0), loss(0.5, 0.5))


def test_every_part_trains_and_a_resumed_run_ends_with_the_same_weights(zoom_ds, tmp_path, monkeypatch):
    import csv

    import vitreo.train.handover as th

    monkeypatch.setattr(th, "HEAD_DAGGER_EPISODES", 2)  # the DAgger stages' rollouts: 2 episodes, not 100
    whole = tmp_path / "whole"
    r = train(_cfg(zoom_ds, whole))
    assert r["parts"] == dict(part_plan(STEPS)) == {"mlp": 20, "wide": 6, "zoom": 3, "fine": 6, "zoom_dagger": 3,
                                                    "fine_dagger": 3, "zoom_dagger2": 3, "fine_dagger2": 3}
    assert r["steps"] == 47
    rounds = [np.load(whole / th.frames_dir(k) / "g2t.npy") for k in (1, 2)]
    assert r["rollout_frames"] == sum(map(len, rounds)) and min(map(len, rounds)) > 2  # two rollouts a round
    assert not np.array_equal(rounds[0][:1], rounds[1][:1])  # each round rolls out its own episodes
    rows = list(csv.DictReader(open(whole / "log.csv")))
    assert [row["part"] for row in rows][:1] == ["mlp"] and {row["part"] for row in rows} == set(th.STAGES)
    net = load_handover(latest_checkpoint(whole))
    untrained = th.HandoverNet(net.cfg)
    for part in ("mlp", "wide", "zoom", "fine"):  # each part's weights moved from their initialisation
        a, b = getattr(net, part).state_dict(), getattr(untrained, part).state_dict()
        assert any(not torch.equal(a[k], b[k]) for k in a), part

    # the run stopped three times: in the middle of the zoom head (steps: mlp 1-20, wide 21-26, zoom 27-29, fine
    # 30-35, round 1: zoom_dagger 36-38, fine_dagger 39-41, round 2: zoom_dagger2 42-44, fine_dagger2 45-47; a
    # checkpoint every 4 steps and at each stage's end), just after its checkpoint at step 28, in the middle of
    # round 1's zoom stage (after the rollouts, at step 36), and at the end of round 2's zoom stage (step 44:
    # the fine stage then reads both rounds' frames back), each time resumed
    cut = tmp_path / "cut"
    real = th.save_checkpoint
    calls = []

    def stop_after(at):
        def save(run, step, write):
            out = real(run, step, write)
            calls.append(step)
            if step == at:
                raise KeyboardInterrupt
            return out
        return save

    monkeypatch.setattr(th, "save_checkpoint", stop_after(28))
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(zoom_ds, cut))
    assert calls[-1] == 28 and 20 in calls and 26 in calls  # the part boundaries are checkpoints
    with pytest.raises(ValueError, match="started with --steps 20"):
        train(BCConfig(**{**_cfg(zoom_ds, cut).__dict__, "steps": 40}), resume=True)
    monkeypatch.setattr(th, "save_checkpoint", stop_after(36))
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(zoom_ds, cut), resume=True)
    assert calls[-1] == 36 and 35 in calls and (cut / th.FRAMES_DIR / "done").is_file()
    monkeypatch.setattr(th, "save_checkpoint", stop_after(44))
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(zoom_ds, cut), resume=True)  # round 1's frames read back, not rolled out again
    assert calls[-1] == 44 and (cut / th.frames_dir(2) / "done").is_file()
    monkeypatch.setattr(th, "save_checkpoint", real)
    train(_cfg(zoom_ds, cut), resume=True)
    want, got = net.state_dict(), load_handover(latest_checkpoint(cut)).state_dict()
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=0)
    assert [r["step"] for r in csv.DictReader(open(cut / "log.csv"))] == [r["step"] for r in rows]


def test_eval_makes_the_env_the_policy_needs(zoom_ds, tmp_path, monkeypatch):
    import vitreo.train.handover as th
    from vitreo.eval.config import EvalConfig
    from vitreo.eval.run import run as evaluate

    monkeypatch.setattr(th, "HEAD_DAGGER_EPISODES", 1)
    out = tmp_path / "run"
    train(_cfg(zoom_ds, out))
    pol = load_policy(str(out))
    assert isinstance(pol, HandoverPolicy)
    assert pol.obs_mode == "pixels" and pol.env_kwargs == {"zoom_view": True, "target_marker": "crosshair"}
    m = evaluate(EvalConfig(policy=str(out), episodes=1, out=str(tmp_path / "eval"), progress=False))
    assert m["episodes"] == 1 and len(m["per_episode"]) == 1 and 0.0 <= m["success_rate"] <= 1.0
    import gymnasium as gym

    env = gym.make("vitreo/RetinalReach-iORBIS-v0", obs_mode="pixels", **pol.env_kwargs)
    obs, _ = env.reset(seed=0)
    a = pol.act(obs)
    env.close()
    assert a.shape == (4,) and bool((abs(a) <= 1).all()) and pol.last_estimate in ("wide", "zoom", "fine")
    with pytest.raises(ValueError, match="needs the microscope image and the zoom view"):
        pol.act({"state": [0.0] * pol.net.cfg.state_dim})


def test_data_it_cannot_use_is_refused_by_name(tmp_path):
    state_ds = tmp_path / "state"
    record(DemosConfig(root=str(state_ds), episodes=1, obs="state", progress=False))
    with pytest.raises(ValueError, match="needs the microscope image and the zoom view"):
        train(_cfg(state_ds, tmp_path / "x"))
    assert not (tmp_path / "x" / "checkpoints").exists()


def test_the_rounds_figure_is_drawn_from_eval_folders_and_a_missing_one_is_named(load_script, tmp_path):
    """scripts/plot_pixel_rounds.py (README point 9's figure) reads `vitreo eval` folders' metrics.json."""
    import json

    plot = load_script("plot_pixel_rounds")
    dirs = []
    for k, rate in enumerate((0.7, 0.85, 0.93)):
        d = tmp_path / f"eval{k}"
        d.mkdir()
        (d / "metrics.json").write_text(json.dumps({"success_rate": rate, "success_ci95": [rate - 0.05, rate + 0.04]}))
        dirs.append(str(d))
    out = tmp_path / "rounds.png"
    plot.main([str(out), "seed 0=" + ",".join(dirs)])
    assert out.stat().st_size > 5000 and out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit, match="nowhere/metrics.json does not exist"):
        plot.main([str(out), f"seed 0={dirs[0]},{tmp_path / 'nowhere'}"])
