"""The LeRobotDataset features vitreo writes for an environment."""

from __future__ import annotations

import numpy as np

IMAGE_KEY = "observation.images.microscope"
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
# Per-frame diagnostics written next to the observations (the state of the frame's observation).
METRIC_KEYS = ("rcm_error_mm", "tip_error_mm", "scleral_force_mN")
# Per-frame outcome of the frame's action, in LeRobot's naming.
NEXT_KEYS = ("next.reward", "next.done", "next.success")

# The environment state ACT and Diffusion Policy need when there is no image: the goal in the eye frame
# and the eye's rotation. Every vitreo env ends its state vector with these 12 entries (goal, goal - tip,
# RCM error vector, eye rotation vector; see the env protocol in vitreo.envs.common).
ENV_STATE_SLICE = slice(-12, None)


def env_state(state: np.ndarray) -> np.ndarray:
    """``observation.environment_state`` from the state vector: goal, goal − tip, RCM error, eye rotation."""
    return np.asarray(state, dtype=np.float32)[..., ENV_STATE_SLICE]


def features_for(env, obs_mode: str) -> dict:
    """Feature specification (LeRobot format) for ``env`` recorded with ``obs_mode``."""
    base = env.unwrapped
    labels = list(base.STATE_LABELS)
    n_act = int(np.prod(env.action_space.shape))
    act_names = list(base.ACTION_NAMES[base.action_mode])
    feats = {
        STATE_KEY: {"dtype": "float32", "shape": (len(labels),), "names": labels},
        ENV_STATE_KEY: {"dtype": "float32", "shape": (len(labels[ENV_STATE_SLICE]),),
                        "names": labels[ENV_STATE_SLICE]},
        "action": {"dtype": "float32", "shape": (n_act,), "names": act_names[:n_act]},
    }
    for k in METRIC_KEYS:
        feats[k] = {"dtype": "float32", "shape": (1,), "names": None}
    feats["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    if obs_mode == "pixels":
        s = base.image_size
        feats[IMAGE_KEY] = {"dtype": "video", "shape": (s, s, 3), "names": ["height", "width", "channels"]}
    return feats
