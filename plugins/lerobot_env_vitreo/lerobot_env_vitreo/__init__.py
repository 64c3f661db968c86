"""LeRobot discovers installed distributions named ``lerobot_env_*`` and imports them; importing this one
registers vitreo's ``EnvConfig`` (type ``vitreo``), so ``lerobot-eval --env.type=vitreo`` works."""

from vitreo.lerobot_env import VitreoEnvConfig  # noqa: F401
