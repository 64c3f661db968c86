"""`vitreo train ppo|sac --steps N`: SB3 trains whole rollouts, so N is rounded up to one (PPO: 256 steps x
n_envs; SAC: n_envs) -- the run says so before it trains, and the linear learning rate stays at 0 past N
instead of turning negative (SB3's progress 1 - steps done / N is below 0 in the last rollout)."""

import json

from vitreo.train.config import SB3Config


def test_the_steps_that_run_are_whole_rollouts():
    from vitreo.train.sb3 import steps_that_run

    ppo = SB3Config(algo="ppo", n_envs=4)
    assert steps_that_run(SB3Config(algo="ppo", steps=10)) == 1024  # one rollout: 256 steps x 4 environments
    assert steps_that_run(SB3Config(algo="ppo", steps=1024)) == 1024
    assert steps_that_run(SB3Config(algo="ppo", steps=2_000_000)) == 2_000_896  # the README's budget: 1,954 rollouts
    assert steps_that_run(SB3Config(algo="ppo", steps=1500), done=1024) == 2048  # a resumed run, from its checkpoint
    assert steps_that_run(SB3Config(algo="ppo", steps=1500), done=2048) == 2048  # already past --steps: nothing runs
    assert steps_that_run(SB3Config(algo="ppo", steps=10, n_envs=1)) == 256
    assert steps_that_run(SB3Config(algo="sac", steps=10)) == 12  # every environment steps at once
    assert ppo.steps == 50_000 and steps_that_run(ppo) == 50_176


def test_the_linear_rate_is_zero_past_the_budget():
    from vitreo.train.sb3 import LEARNING_RATE, learning_rate

    lr = learning_rate(SB3Config(algo="ppo", lr_schedule="linear"))
    assert lr(1.0) == LEARNING_RATE and lr(0.5) == LEARNING_RATE / 2
    assert lr(1.0 - 1024 / 10) == 0.0  # --steps 10: SB3's progress after the one rollout is -101.4


def test_a_budget_below_one_rollout_says_how_many_steps_run(tmp_path, capsys):
    from vitreo.train.sb3 import train

    out = tmp_path / "ppo"
    r = train(SB3Config(algo="ppo", out=str(out), steps=10, n_envs=1, workers=1, progress=False))
    err = capsys.readouterr().err
    assert ("vitreo train ppo: note: --steps 10 ends at step 256: PPO trains whole rollouts of 256 steps x 1 "
            "environments") in err, err
    assert r["steps"] == 256
    assert json.loads((out / "config.json").read_text())["steps"] == 10  # the budget given, as the note says
