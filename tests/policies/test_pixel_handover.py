"""scripts/pixel_handover.py, the modular pixel policy of the README's issue #14 point 6: which estimate the
policy acts on (the hand-over from the wide view to the zoom heads), the zoom head's clipped targets, and
every part trained and rolled out end to end on a tiny cross-hair zoom dataset."""

from __future__ import annotations

import json

import pytest
import torch

from vitreo.datasets.demos import DemosConfig, run as record


@pytest.fixture(scope="module")
def ph(load_script):
    return load_script("pixel_handover")


def test_the_handover_picks_the_estimate_by_distance_and_agreement(ph):
    tip = torch.tensor([1.0, 2.0])
    far = tip + torch.tensor([ph.SWITCH_MM + 0.5, 0.0])
    near = torch.tensor([0.2, 0.0])  # in units of NEAR_MM
    g2t, which = ph.handover(tip, far, near, near)
    assert which == "wide" and torch.allclose(g2t, far - tip)
    close = tip + torch.tensor([0.5 * ph.SWITCH_MM, 0.0])
    g2t, which = ph.handover(tip, close, near, near + 0.01 / ph.NEAR_MM)  # they agree: the fine head's
    assert which == "fine" and torch.allclose(g2t, (near + 0.01 / ph.NEAR_MM) * ph.NEAR_MM)
    g2t, which = ph.handover(tip, close, near, torch.zeros(2))  # the fine head reads ~0, the zoom head 0.3 mm
    assert which == "zoom" and torch.allclose(g2t, near * ph.NEAR_MM)
    out = torch.tensor([0.9, 0.0])  # the zoom head puts the target beyond FINE_MM: it keeps the estimate
    assert ph.handover(tip, close, out, out)[1] == "zoom"


def test_zoom_targets_are_clipped_to_the_unit_disc(ph):
    d = torch.tensor([[0.3, -0.4], [3.0, 4.0]])
    t = ph.near_target(d)
    assert torch.allclose(t[0], d[0] / ph.NEAR_MM)  # inside: the offset itself
    assert torch.allclose(t[1].norm(), torch.tensor(1.0)) and torch.allclose(t[1] / t[1].norm(), d[1] / 5.0)


def test_every_part_trains_and_the_policy_rolls_out(ph, tmp_path):
    data = tmp_path / "px"
    record(DemosConfig(root=str(data), episodes=2, obs="pixels", zoom_view=True, target_marker="crosshair",
                       target_region="visible", progress=False))
    run = tmp_path / "run"
    with pytest.raises(ValueError, match="has no mlp.pt"):
        ph.evaluate(data, run, 1, 0)
    for part in ("mlp", "wide", "zoom", "fine"):
        ph.main([part, str(data), str(run), "--steps", "3"])
        assert (run / f"{part}.pt").is_file()
        assert json.loads((run / f"{part}.json").read_text())["pool_mm"] == {"zoom": 2.8, "fine": 1.5}.get(part, 0.0)
    summary = ph.evaluate(data, run, 1, 0)
    assert summary["episodes"] == 1 and len(summary["rows"]) == 1
    assert set(summary["rows"][0]) >= {"success", "final_tip_error_mm", "coarse_error_mm_median", "near_share"}
    assert (run / "eval-seed0-1.json").is_file()
