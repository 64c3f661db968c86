"""LeRobot itself is the client: its own training code runs ACT and Diffusion Policy on our datasets."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vitreo.datasets.store import read_sidecar

LEROBOT_TRAIN = str(Path(sys.executable).with_name("lerobot-train"))


def train(dataset, policy, out, extra=()):
    cmd = [LEROBOT_TRAIN, f"--dataset.repo_id={read_sidecar(dataset)['repo_id']}", f"--dataset.root={dataset}",
           f"--policy.type={policy}", "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=2",
           "--batch_size=2", f"--output_dir={out}", "--save_freq=2", "--env_eval_freq=0", "--log_freq=1",
           "--wandb.enable=false", "--num_workers=0", *extra]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                       env=dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1"))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "config.json").is_file()
    return ckpt


# State-only datasets are trained by `vitreo train act|diffusion` (tests/train/test_lerobot_policies.py),
# which runs this same lerobot-train; here LeRobot is driven directly, on the video dataset.
@pytest.mark.slow
@pytest.mark.parametrize("policy", ["act", "diffusion"])
def test_lerobot_trains_on_the_pixels_dataset(policy, pixels_dataset, tmp_path):
    # offline: no ImageNet weights can be downloaded, so the ResNet backbone starts from scratch.
    # Diffusion's default UNet would write a 3 GB checkpoint (tests/train/test_lerobot_policies.py); a
    # quarter as wide is the same policy, smaller.
    small = ["--policy.down_dims=[128,256,512]"] if policy == "diffusion" else []
    train(pixels_dataset, policy, tmp_path / policy, ["--policy.pretrained_backbone_weights=null", *small])
