"""The tool-change experts act as they did before their throughput work (issue #16).

``data/tool_change_expert_actions.npz`` was recorded with the numpy formulation of both experts (commit
f5d5e14): the state machine (``ToolChangeExpert``) over whole episodes in both action modes, and the
feedback law DAgger queries (``ToolChangeFeedbackExpert``) on the states of its own rollouts and on
perturbed copies of them, the kind of states a learner drives to. The experts of now must give the same actions, float32 for float32.
Regenerate (only to re-baseline on purpose) with ``uv run python tests/policies/test_tool_change_expert_actions.py``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import vitreo  # noqa: F401
from vitreo.envs import make
from vitreo.policies.tool_change_expert import ToolChangeExpert, ToolChangeFeedbackExpert

ENV_ID = "vitreo/ToolChange-iORBIS-v0"
DATA = Path(__file__).parent / "data" / "tool_change_expert_actions.npz"
SEEDS = (0, 1, 2)
# perturbations of the recorded states (chosen: a few capture radii on the stage, the size of a learner's
# misses on the joints)
STAGE_NOISE_MM, ANGLE_NOISE_RAD, DEPTH_NOISE_MM = 1.0, 0.005, 0.5


def state_machine_actions(mode: str, seed: int) -> np.ndarray:
    env = make(ENV_ID, action_mode=mode)
    expert = ToolChangeExpert(env)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    out, done = [], False
    while not done:
        a = expert.act(obs)
        out.append(a)
        obs, _, term, trunc, _ = env.step(a)
        done = term or trunc
    env.close()
    return np.array(out)


def feedback_states(mode: str, seed: int) -> np.ndarray:
    """The states of the feedback law's own rollout (every phase), then each with its stage, joint and
    depth readings perturbed: off the law's path, beside corridors, short of seats."""
    env = make(ENV_ID, action_mode=mode)
    expert = ToolChangeFeedbackExpert(env)
    obs, _ = env.reset(seed=seed)
    states, done = [], False
    while not done:
        states.append(obs)
        obs, _, term, trunc, _ = env.step(expert.act(obs))
        done = term or trunc
    env.close()
    states = np.array(states)
    rng = np.random.default_rng(seed)
    moved = states.copy()
    moved[:, 8:11] += rng.normal(0.0, STAGE_NOISE_MM, (len(states), 3))
    moved[:, [0, 1, 3]] += rng.normal(0.0, ANGLE_NOISE_RAD, (len(states), 3))
    moved[:, 2] += rng.normal(0.0, DEPTH_NOISE_MM, len(states))
    return np.concatenate([states, moved]).astype(np.float32)


def feedback_actions(mode: str, states: np.ndarray) -> np.ndarray:
    env = make(ENV_ID, action_mode=mode)
    expert = ToolChangeFeedbackExpert(env)
    out = np.array([expert.act(s) for s in states])
    env.close()
    return out


def record() -> None:
    data = {}
    for mode in ("joint", "tip"):
        for seed in SEEDS:
            data[f"sm_{mode}_{seed}"] = state_machine_actions(mode, seed)
            states = feedback_states(mode, seed)
            data[f"fb_states_{mode}_{seed}"] = states
            data[f"fb_{mode}_{seed}"] = feedback_actions(mode, states)
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **data)


def test_state_machine_actions_are_those_recorded():
    ref = np.load(DATA)
    for mode in ("joint", "tip"):
        for seed in SEEDS:
            np.testing.assert_array_equal(state_machine_actions(mode, seed), ref[f"sm_{mode}_{seed}"],
                                          err_msg=f"{mode} seed {seed}")


def test_feedback_law_actions_are_those_recorded():
    ref = np.load(DATA)
    for mode in ("joint", "tip"):
        for seed in SEEDS:
            np.testing.assert_array_equal(feedback_actions(mode, ref[f"fb_states_{mode}_{seed}"]),
                                          ref[f"fb_{mode}_{seed}"], err_msg=f"{mode} seed {seed}")


if __name__ == "__main__":
    record()
