"""The LeRobotDataset features vitreo writes for an environment."""

from __future__ import annotations

import numpy as np

from vitreo.keys import (ENV_STATE_KEY, ENV_STATE_SLICE, IMAGE_KEY, METRIC_KEYS, NEXT_KEYS, STATE_KEY,  # noqa: F401
                         ZOOM_IMAGE_KEY, env_state)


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
        if getattr(base, "zoom_view", False):
            feats[ZOOM_IMAGE_KEY] = dict(feats[IMAGE_KEY])
    return feats
