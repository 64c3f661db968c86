"""vitreo environments: the eye, the robots and the tasks, registered with gymnasium.

Importing ``vitreo`` (or ``vitreo.envs``) registers every environment id in :data:`ENV_IDS`.
"""

import gymnasium as gym

ENV_IDS = {
    "vitreo/RetinalReach-iORBIS-v0": "vitreo.envs.retinal_reach_iorbis:RetinalReachIORBISEnv",
    "vitreo/ToolChange-iORBIS-v0": "vitreo.envs.tool_change_iorbis:ToolChangeIORBISEnv",
    "vitreo/RetinalReach-TUM-v0": "vitreo.envs.retinal_reach_tum:RetinalReachTUMEnv",
    "vitreo/EyeRotation-TwoArm-v0": "vitreo.envs.two_arm_tasks:EyeRotationTwoArmEnv",
    "vitreo/RetinalReach-TwoArm-v0": "vitreo.envs.two_arm_tasks:RetinalReachTwoArmEnv",
}


def register_all() -> None:
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, disable_env_checker=True)


def make(env_id: str, **kwargs):
    """``gymnasium.make`` with a clear error for unknown vitreo ids."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown environment id {env_id!r}; known: {', '.join(sorted(ENV_IDS))}")
    return gym.make(env_id, **kwargs)


register_all()
