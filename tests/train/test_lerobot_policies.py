"""`vitreo train act|diffusion` run LeRobot's training; the checkpoints load and act in the env."""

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
def test_train_load_act_and_same_actions(policy, demos_small, tmp_path):
    out = tmp_path / policy
    # Diffusion denoises 100 times per prediction by default (~1 min on 2 CPU cores); 5 keeps the test short
    extra = ["--policy.num_inference_steps=5"] if policy == "diffusion" else []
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
    # resume continues LeRobot's run to the new step budget
    train(LeRobotTrainConfig(policy=policy, dataset=str(demos_small), out=str(out), steps=6, save_every=2,
                             batch_size=4, progress=False), resume=True)
    assert (out / "checkpoints" / "000006").is_dir()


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
