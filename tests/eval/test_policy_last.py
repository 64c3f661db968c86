"""`--policy runs/NAME/checkpoints/last`: the pointer file of a bc / dagger / ppo / sac run is the checkpoint it
names (it was refused as an incomplete checkpoint)."""

import json

import pytest
import torch

from vitreo.cli import main
from vitreo.policies import load_policy


def test_last_is_the_checkpoint_it_names(tmp_path):
    from vitreo.train.config import DAggerConfig
    from vitreo.train.dagger import train

    run = tmp_path / "dag"
    train(DAggerConfig(out=str(run), rounds=1, initial_episodes=1, episodes_per_round=1, bc_steps=5,
                       eval_episodes=0, coverage_spacing_deg=0.0, max_episode_steps=20, progress=False))
    last = run / "checkpoints" / "last"
    assert last.is_file() and last.read_text().strip() == "step-000000001"
    w_last, w_run = (load_policy(str(p)).net.state_dict() for p in (last, run))
    assert all(torch.equal(w_last[k], w_run[k]) for k in w_run)
    out = tmp_path / "ev"
    assert main(["eval", "--policy", str(last), "--baseline", "none", "--episodes", "1", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["episodes"] == 1
    last.write_text("step-000000007\n")  # a pointer to no checkpoint: named as such
    with pytest.raises(ValueError, match=r"names 'step-000000007', which is not a checkpoint folder"):
        load_policy(str(last))
