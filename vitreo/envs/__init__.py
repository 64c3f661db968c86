"""vitreo environments: the task base (:mod:`vitreo.envs.base`), the tasks (:mod:`~vitreo.envs.retinal_reach`,
:mod:`~vitreo.envs.tool_change`, :mod:`~vitreo.envs.eye_rotation`) and their registration with gymnasium.

Importing ``vitreo`` (or ``vitreo.envs``) registers every environment id in :data:`ENV_IDS`.
"""

import gymnasium as gym

DEFAULT_ENV_ID = "vitreo/RetinalReach-iORBIS-v0"  # the default of every command that takes --env

ENV_IDS = {
    "vitreo/RetinalReach-iORBIS-v0": "vitreo.envs.retinal_reach:RetinalReachIORBISEnv",
    "vitreo/ToolChange-iORBIS-v0": "vitreo.envs.tool_change:ToolChangeIORBISEnv",
    "vitreo/RetinalReach-TUM-v0": "vitreo.envs.retinal_reach:RetinalReachTUMEnv",
    "vitreo/EyeRotation-TwoArm-v0": "vitreo.envs.eye_rotation:EyeRotationTwoArmEnv",
    "vitreo/RetinalReach-TwoArm-v0": "vitreo.envs.retinal_reach:RetinalReachTwoArmEnv",
}


def register_all() -> None:
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, disable_env_checker=True)


def check_env_id(env_id: str) -> str:
    """``env_id`` if it is a registered vitreo id, else a ``ValueError`` naming the known ones."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown environment id {env_id!r}; known: {', '.join(sorted(ENV_IDS))}")
    return env_id


def env_class(env_id: str) -> type:
    """The task class of a registered vitreo id (without making an environment)."""
    import importlib

    module, _, cls = ENV_IDS[check_env_id(env_id)].partition(":")
    return getattr(importlib.import_module(module), cls)


def make(env_id: str, **kwargs):
    """``gymnasium.make`` with a clear error for unknown vitreo ids."""
    return gym.make(check_env_id(env_id), **kwargs)


register_all()
