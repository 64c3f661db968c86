"""`vitreo train act|diffusion` run LeRobot's training; the checkpoints load and act in the env."""

import tempfile

import gymnasium as gym
import numpy as np
import pytest
import torch

import vitreo  # noqa: F401
from vitreo.eval.run import rollout
from vitreo.policies import load_policy
from vitreo.train.lerobot_train import LeRobotTrainConfig, train

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["act", "diffusion"])
def test_train_load_act_and_same_actions(policy, demos_small, tmp_path, monkeypatch):
    out = tmp_path / policy
    # Diffusion denoises 100 times per prediction by default (~1 min on 2 CPU cores); 5 keeps the test short.
    # Its default UNet (down_dims 512/1024/2048, ~250M parameters) writes 953 MB of weights and 1.9 GB of
    # optimizer state per checkpoint; a UNet a quarter as wide is the same policy at ~1/16 of the size.
    extra = ["--policy.num_inference_steps=5", "--policy.down_dims=[128,256,512]"] if policy == "diffusion" else []
    r = train(LeRobotTrainConfig(policy=policy, dataset=str(demos_small), out=str(out), steps=4, save_every=2,
                                 batch_size=4, progress=False, extra_args=extra))
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert (out / "log.csv").is_file() and (out / "vitreo_config.json").is_file()
    assert np.isfinite(r["final_loss"])
    env = gym.make(ENV_ID, max_episode_steps=12)
    pol = load_policy(str(out))
    rec = rollout(env, pol, 0)  # acts in the env: valid actions every step
    assert rec.steps >= 1
    # save -> load -> same actions (Diffusion samples noise: same torch seed, same actions)
    obs, _ = env.reset(seed=2)
    outs = []
    for _ in range(2):
        p = load_policy(str(out))
        p.reset()
        torch.manual_seed(0)
        outs.append(p.act(obs))
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-6)
    if policy != "act":
        return  # the LeRobot-side checks below are the same for both policies; ACT is the cheaper one
    _lerobot_eval(out, tmp_path)
    # LeRobot's config loader leaves a temporary JSON file per load (550 gathered in /tmp); vitreo's load none
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    with monkeypatch.context() as m:
        m.setattr(tempfile, "tempdir", str(scratch))
        load_policy(str(out))
    assert list(scratch.iterdir()) == []
    # resume continues LeRobot's run to the new step budget
    train(LeRobotTrainConfig(policy=policy, dataset=str(demos_small), out=str(out), steps=6, save_every=2,
                             batch_size=4, progress=False), resume=True)
    assert (out / "checkpoints" / "000006").is_dir()


@pytest.mark.slow
def test_act_on_the_environment_state_alone_ignores_the_joint_state(demos_small, tmp_path):
    """``input_features="environment_state"``: the checkpoint's inputs are observation.environment_state
    alone, and the policy's action does not change when the joint positions and velocities do."""
    import json

    out = tmp_path / "act_env"
    small = dict(policy="act", dataset=str(demos_small), steps=3, save_every=3, batch_size=4, progress=False,
                 input_features="environment_state",
                 policy_options=["dim_model=64", "dim_feedforward=128", "n_encoder_layers=1"])
    train(LeRobotTrainConfig(out=str(out), data_workers=0, **small))
    cfg = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert set(cfg["input_features"]) == {"observation.environment_state"}
    # a data-loading process beside the training, reading through LeRobot's own reader (the run above: the
    # cached columns, in the training process), gives the same batches, so the same weights
    loaded = tmp_path / "act_env_loader"
    train(LeRobotTrainConfig(out=str(loaded), data_workers=1, data_reader="lerobot", **small))
    tc = json.loads((loaded / "checkpoints" / "last" / "pretrained_model" / "train_config.json").read_text())
    assert tc["num_workers"] == 1
    from safetensors.torch import load_file

    w0, w1 = (load_file(d / "checkpoints" / "last" / "pretrained_model" / "model.safetensors") for d in (out, loaded))
    assert w0.keys() == w1.keys() and all(torch.equal(w0[k], w1[k]) for k in w0)
    env = gym.make(ENV_ID, max_episode_steps=12)
    labels = env.unwrapped.STATE_LABELS
    robot = [i for i, n in enumerate(labels) if n.startswith(("theta", "d3"))]  # joint positions, velocities
    assert len(robot) == 8
    obs, _ = env.reset(seed=3)
    pol = load_policy(str(out))
    pol.reset()
    a = pol.act(obs)
    moved = obs.copy()
    moved[robot] += 0.5
    pol.reset()
    np.testing.assert_array_equal(pol.act(moved), a)
    moved[-12:-9] += 2.0  # the goal (observation.environment_state's first entries) does change it
    pol.reset()
    assert np.abs(pol.act(moved) - a).max() > 1e-6
    assert rollout(env, pol, 0).steps >= 1


def test_act_learning_rate_schedules(demos_small):
    """ACT's default schedule is the cosine decay (README, issue #14: 0.959 against 0.231 with the constant
    rate); "constant" is LeRobot's preset; Diffusion keeps LeRobot's own."""
    from vitreo.train.lerobot_train import lerobot_train_command

    def cmd(**kw):
        return lerobot_train_command(LeRobotTrainConfig(dataset=str(demos_small), out="runs/x", **kw), resume=False)

    cos = cmd(policy="act", steps=13000, policy_options=["optimizer_lr=3e-4"])
    for arg in ("--use_policy_training_preset=false", "--optimizer.type=adamw", "--optimizer.lr=0.0003",
                "--optimizer.weight_decay=0.0001", "--scheduler.type=cosine_decay_with_warmup",
                "--scheduler.num_warmup_steps=200", "--scheduler.num_decay_steps=13000", "--scheduler.peak_lr=0.0003",
                "--scheduler.decay_lr=3e-06"):
        assert arg in cos, arg
    assert "--scheduler.num_warmup_steps=5" in cmd(policy="act", steps=50)  # at most a tenth of a short run
    assert not any(a.startswith(("--scheduler", "--optimizer", "--use_policy"))
                   for a in cmd(policy="act", lr_schedule="constant") + cmd(policy="diffusion"))
    with pytest.raises(ValueError, match="only for act"):
        train(LeRobotTrainConfig(policy="diffusion", dataset=str(demos_small), out="runs/x", lr_schedule="cosine"))


def _lerobot_eval(run_dir, tmp_path):
    """LeRobot's own evaluation script runs the checkpoint on a vitreo env (EnvConfig type `vitreo`, from
    the plugin lerobot_env_vitreo)."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("lerobot-eval"))
    r = subprocess.run([exe, f"--policy.path={run_dir / 'checkpoints' / 'last' / 'pretrained_model'}",
                        "--env.type=vitreo", "--env.episode_length=10", "--eval.n_episodes=2", "--eval.batch_size=1",
                        "--policy.device=cpu", f"--output_dir={tmp_path / 'lerobot_eval'}"],
                       capture_output=True, text=True, timeout=600, env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    info = json.loads((tmp_path / "lerobot_eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2


def test_log_steps_past_a_thousand_are_exact():
    """LeRobot logs step 1010 as "1K" and 1500 as "2K" (it rounds); log.csv counts on from the previous row
    where that fits: read back from LeRobot's own formatting of every step of a run, the steps are exact."""
    from lerobot.utils.utils import format_big_number

    from vitreo.train.lerobot_train import _parse_step

    assert _parse_step("990") == 990
    assert _parse_step("1K", expected=1000) == 1000
    assert _parse_step("1K", expected=1010) == 1010
    assert _parse_step("2K", expected=1500) == 1500  # rounded up by LeRobot
    assert _parse_step("1.2K", expected=1210) == 1210
    assert _parse_step("2K", expected=1010) == 2000  # not what 1010 prints as: LeRobot's figure
    last = None
    for step in range(10, 20_001, 10):  # a 20k-step run logged every 10 steps
        last = _parse_step(format_big_number(step), last + 10 if last is not None else None)
        assert last == step
