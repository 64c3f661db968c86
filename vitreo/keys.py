"""Names shared by every layer that reads or writes vitreo data (a leaf: imports nothing of vitreo).

The LeRobotDataset feature keys vitreo writes, the default task string, and the slice of the state vector
that every vitreo env ends with (the env protocol of :mod:`vitreo.envs.base`)."""

from __future__ import annotations

import numpy as np

IMAGE_KEY = "observation.images.microscope"
# The zoom view over the tool tip (an env made with zoom_view=True: observation "pixels_zoom").
ZOOM_IMAGE_KEY = "observation.images.microscope_zoom"
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
# Per-frame diagnostics written next to the observations (the state of the frame's observation).
METRIC_KEYS = ("rcm_error_mm", "tip_error_mm", "scleral_force_mN")
# Per-frame outcome of the frame's action, in LeRobot's naming.
NEXT_KEYS = ("next.reward", "next.done", "next.success")
# The LeRobot task of an episode whose env has no ``task_string`` of its own.
REACH_TASK = "reach the retinal target"

# The environment state ACT and Diffusion Policy need when there is no image: the goal in the eye frame
# and the eye's rotation. Every vitreo env ends its state vector with these 12 entries (goal, goal - tip,
# RCM error vector, eye rotation vector; see the env protocol in vitreo.envs.base).
ENV_STATE_SLICE = slice(-12, None)


def env_state(state: np.ndarray) -> np.ndarray:
    """``observation.environment_state`` from the state vector: goal, goal − tip, RCM error, eye rotation."""
    return np.asarray(state, dtype=np.float32)[..., ENV_STATE_SLICE]
