"""vitreo environments for LeRobot's own tools: an ``EnvConfig`` of type ``vitreo``.

``lerobot-eval --policy.path=<checkpoint> --env.type=vitreo [--env.task=RetinalReach-iORBIS-v0]
[--env.obs_type=state|pixels]`` evaluates a LeRobot policy trained on a ``vitreo demos`` dataset in the
vitreo environment (the plugin distribution ``lerobot_env_vitreo`` makes LeRobot import this module).
Observations are given in LeRobot's environment convention: ``agent_pos`` (the 23-D state),
``environment_state`` (its task part) and ``pixels: {"microscope": image}`` (and ``"microscope_zoom"``, the
zoom view over the tool tip, with ``--env.zoom_view=true``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from vitreo.keys import ENV_STATE_SLICE, env_state


class LeRobotObservation(gym.ObservationWrapper):
    """vitreo observation -> LeRobot's environment observation dict."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        state_space = space["state"] if isinstance(space, gym.spaces.Dict) else space
        n_env = len(range(*ENV_STATE_SLICE.indices(state_space.shape[0])))
        spaces = {"agent_pos": state_space,
                  "environment_state": gym.spaces.Box(-np.inf, np.inf, (n_env,), np.float32)}
        if isinstance(space, gym.spaces.Dict):
            spaces["pixels"] = gym.spaces.Dict({("microscope" if k == "pixels" else "microscope_zoom"): space[k]
                                                for k in ("pixels", "pixels_zoom") if k in space.spaces})
        self.observation_space = gym.spaces.Dict(spaces)

    def observation(self, obs):
        state = obs["state"] if isinstance(obs, dict) else obs
        out = {"agent_pos": state, "environment_state": env_state(state)}
        if isinstance(obs, dict):
            out["pixels"] = {"microscope": obs["pixels"]}
            if "pixels_zoom" in obs:
                out["pixels"]["microscope_zoom"] = obs["pixels_zoom"]
        return out


@EnvConfig.register_subclass("vitreo")
@dataclass
class VitreoEnvConfig(EnvConfig):
    task: str | None = "RetinalReach-iORBIS-v0"
    fps: int = 50
    obs_type: str = "state"
    episode_length: int = 400
    image_size: int = 128
    zoom_view: bool = False  # with obs_type pixels: the zoom view over the tool tip too
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=lambda: {
        "action": "action", "agent_pos": "observation.state",
        "environment_state": "observation.environment_state",
        "pixels/microscope": "observation.images.microscope",
        "pixels/microscope_zoom": "observation.images.microscope_zoom"})

    def __post_init__(self):
        self.features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
                         "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(23,)),
                         "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(12,))}
        if self.obs_type == "pixels":
            self.features["pixels/microscope"] = PolicyFeature(type=FeatureType.VISUAL,
                                                               shape=(self.image_size, self.image_size, 3))
            if self.zoom_view:
                self.features["pixels/microscope_zoom"] = self.features["pixels/microscope"]
        elif self.zoom_view:
            raise ValueError("--env.zoom_view=true is a second image: it needs --env.obs_type=pixels")

    @property
    def package_name(self) -> str:
        return "vitreo"

    @property
    def gym_id(self) -> str:
        return f"vitreo/{self.task}"

    @property
    def gym_kwargs(self) -> dict:
        kw = {"obs_mode": self.obs_type, "max_episode_steps": self.episode_length, "render_mode": "rgb_array"}
        if self.obs_type == "pixels":
            kw["image_size"] = self.image_size
            if self.zoom_view:
                kw["zoom_view"] = True
        return kw

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        import vitreo  # noqa: F401  (registers the ids)

        def make_one():
            return LeRobotObservation(gym.make(self.gym_id, **self.gym_kwargs))

        cls = gym.vector.AsyncVectorEnv if (use_async_envs and n_envs > 1) else gym.vector.SyncVectorEnv
        try:
            from gymnasium.vector import AutoresetMode

            vec = cls([make_one for _ in range(n_envs)], autoreset_mode=AutoresetMode.SAME_STEP)
        except ImportError:
            vec = cls([make_one for _ in range(n_envs)])
        return {self.type: {0: vec}}
