"""scripts/action_fit_by_distance.py, behind the README's account of ACT's precision: the analytic expert
fits its own demonstrations exactly, a policy that always stops errs by the labels' size, and a folder that is
no dataset is a clear error."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import vitreo  # noqa: F401
from vitreo.datasets.demos import DemosConfig, run
from vitreo.policies import make_expert

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"


@pytest.fixture(scope="module")
def fitmod(load_script):
    return load_script("action_fit_by_distance")


class Still:
    """Commands nothing."""

    def reset(self, seed=None):
        pass

    def act(self, obs):
        return np.zeros(4, np.float32)


def test_the_expert_fits_its_own_labels_and_a_still_policy_does_not(fitmod, tmp_path):
    root = tmp_path / "demos"
    run(DemosConfig(root=str(root), episodes=3, progress=False))
    states, actions, dist = fitmod.load_frames(root)
    assert len(states) == len(actions) == len(dist) > 100 and dist.min() < 0.05  # the episodes end on the goal
    bins = fitmod.sample_bins(dist, 40, 0)
    expert = make_expert(ENV_ID, gym.make(ENV_ID))
    exact = fitmod.fit(expert, states, actions, bins)
    still = fitmod.fit(Still(), states, actions, bins)
    for e, s in zip(exact, still):
        if e["frames"]:
            assert e["mean_abs_error"] < 1e-5  # the recorded action is the expert's command at that state
            assert s["mean_abs_error"] == pytest.approx(s["mean_abs_label"], rel=1e-6)
    near = next(r for r in still if r["bin_mm"][0] == 0.0)
    far = next(r for r in still if r["bin_mm"][0] == 2.0)
    assert near["mean_abs_label"] < far["mean_abs_label"] / 5  # the expert's commands shrink at the goal


def test_a_folder_that_is_no_dataset_is_a_clear_error(fitmod, tmp_path, capsys):
    assert fitmod.main([str(tmp_path), "analytic"]) == 2
    assert "not a LeRobotDataset" in capsys.readouterr().err
