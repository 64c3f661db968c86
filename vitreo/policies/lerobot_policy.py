"""A LeRobot checkpoint (ACT, Diffusion Policy, ...) acting in a vitreo environment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vitreo import fileio
from vitreo.keys import ENV_STATE_KEY, IMAGE_KEY, REACH_TASK, STATE_KEY, ZOOM_IMAGE_KEY, env_state


def resolve_pretrained(path: str | Path) -> Path:
    """Accept a run folder, a ``checkpoints/<step>`` folder or a ``pretrained_model`` folder."""
    p = Path(path)
    for cand in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            return cand
    raise ValueError(f"{p} is not a LeRobot checkpoint (no config.json and model.safetensors in it, its "
                     "pretrained_model/ or checkpoints/last/pretrained_model/)")


class LeRobotPolicy:
    """Loads a LeRobot policy with its saved pre/post-processors and maps vitreo observations onto its
    input features (``observation.state``, ``observation.environment_state``, the microscope image)."""

    def __init__(self, path: str | Path, task: str = REACH_TASK) -> None:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.path = resolve_pretrained(path)
        try:
            with fileio.scratch_tempdir():  # LeRobot's config loader leaves a temporary file per load
                cfg = PreTrainedConfig.from_pretrained(str(self.path))
                cfg.device = "cpu"
                self.policy = get_policy_class(cfg.type).from_pretrained(str(self.path), config=cfg)
                self.pre, self.post = make_pre_post_processors(
                    cfg, pretrained_path=str(self.path),
                    preprocessor_overrides={"device_processor": {"device": "cpu"}})
        except Exception as exc:  # noqa: BLE001 - broken checkpoints must be a clear error
            raise ValueError(f"LeRobot checkpoint {self.path} does not load: {type(exc).__name__}: {exc}") from exc
        self.policy.eval()
        self.name = cfg.type
        self.task = task
        self.input_features = set(cfg.input_features)

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset()

    @torch.no_grad()
    def act(self, observation) -> np.ndarray:
        state = observation["state"] if isinstance(observation, dict) else observation
        batch = {STATE_KEY: torch.as_tensor(np.asarray(state, dtype=np.float32))[None],
                 ENV_STATE_KEY: torch.as_tensor(env_state(state))[None], "task": [self.task]}
        if IMAGE_KEY in self.input_features:
            if not isinstance(observation, dict):
                raise ValueError(f"{self.path} needs the microscope image: make the env with obs_mode='pixels'")
            batch[IMAGE_KEY] = torch.as_tensor(observation["pixels"]).permute(2, 0, 1)[None].float() / 255.0
        if ZOOM_IMAGE_KEY in self.input_features:
            if not isinstance(observation, dict) or "pixels_zoom" not in observation:
                raise ValueError(f"{self.path} needs the zoom view: make the env with obs_mode='pixels', zoom_view=True")
            batch[ZOOM_IMAGE_KEY] = torch.as_tensor(observation["pixels_zoom"]).permute(2, 0, 1)[None].float() / 255.0
        # observation.state stays in the batch even where the policy does not read it (an ACT trained with
        # --input-features environment_state): LeRobot's ACT takes the device of its zero latent from it
        batch = {k: v for k, v in batch.items() if k in self.input_features or k in ("task", STATE_KEY)}
        action = self.post(self.policy.select_action(self.pre(batch)))
        return np.clip(action[0].cpu().numpy(), -1.0, 1.0).astype(np.float32)
