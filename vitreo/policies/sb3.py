"""A trained stable-baselines3 run (``vitreo train ppo|sac``) as a vitreo policy."""

from __future__ import annotations

import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np

from vitreo.policies.wrappers import with_fine_inputs, wrap_for_training
from vitreo.runs import CheckpointError, latest_checkpoint, run_config


class SB3Policy:
    """A trained SB3 run as a vitreo policy: observation normalization as in training, deterministic.
    ``cfg`` is the run's ``config.json`` (``algo``, ``residual``, ``safety_filter``, ...)."""

    def __init__(self, model, obs_rms, clip_obs: float, epsilon: float, cfg: dict) -> None:
        self.model, self.obs_rms, self.clip_obs, self.epsilon, self.cfg = model, obs_rms, clip_obs, epsilon, cfg
        self.name = cfg.get("algo", "sb3")
        self.obs_mode = "state"
        self.fine_rows = None  # --fine-inputs task: the env's fine-input table, read by wrap_env

    @classmethod
    def load(cls, run_dir: str | Path, checkpoint: str | Path | None = None) -> "SB3Policy":
        from stable_baselines3 import PPO, SAC

        run_dir = Path(run_dir)
        cfg = run_config(run_dir)
        if cfg.get("kind") != "SB3Config":
            raise CheckpointError(f"{run_dir} is not a vitreo SB3 run (its config.json has no kind 'SB3Config')")
        ck = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir, ("model.zip", "vecnormalize.pkl"))
        try:
            model = (PPO if cfg.get("algo") == "ppo" else SAC).load(ck / "model.zip", device="cpu")
            with open(ck / "vecnormalize.pkl", "rb") as f:
                vn = pickle.load(f)
        except Exception as exc:  # noqa: BLE001
            raise CheckpointError(f"checkpoint {ck} is unreadable: {type(exc).__name__}: {exc}") from exc
        return cls(model, vn.obs_rms, vn.clip_obs, vn.epsilon, cfg)

    def wrap_env(self, env: gym.Env) -> gym.Env:
        """The wrappers the policy was trained with (residual / safety filter), around an evaluation env; a run
        trained with ``--fine-inputs task`` reads the env's fine-input table here (:meth:`act` appends them)."""
        if self.cfg.get("fine_inputs", "none") == "task":
            self.fine_rows = env.unwrapped.fine_input_table()
        return wrap_for_training(env, residual=bool(self.cfg.get("residual")),
                                 safety_filter=bool(self.cfg.get("safety_filter")),
                                 safety_penalty=float(self.cfg.get("safety_penalty") or 0.0))

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, observation) -> np.ndarray:
        observation = np.asarray(observation)
        if self.cfg.get("fine_inputs", "none") == "task":
            if self.fine_rows is None:
                raise ValueError("this run was trained with --fine-inputs task: pass its environment through "
                                 "wrap_env(env) first (it reads the task's fine-input table)")
            observation = with_fine_inputs(observation, self.fine_rows)
        obs = np.clip((observation - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon),
                      -self.clip_obs, self.clip_obs)
        a, _ = self.model.predict(obs.astype(np.float32), deterministic=True)
        return np.asarray(a, dtype=np.float32)
