"""The analytic iORBIS expert meets the foundation issue's thresholds."""

import gymnasium as gym
import numpy as np
import pytest

import vitreo  # noqa: F401
from vitreo.eval.metrics import summarize
from vitreo.eval.run import rollout
from vitreo.policies import make_expert, make_policy

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"


def run_expert(n, **kwargs):
    env = gym.make(ENV_ID, **kwargs)
    expert = make_expert(ENV_ID, env)
    return [rollout(env, expert, seed) for seed in range(n)]


def test_expert_over_200_seeded_episodes():
    recs = run_expert(200)
    s = summarize(recs)
    assert s["success_rate"] >= 0.99
    assert s["faults"] == {}
    assert s["tip_error_mm"]["max"] <= 0.02
    assert s["rcm_error_mm"]["max"] <= 0.01


def test_expert_in_tip_velocity_mode():
    s = summarize(run_expert(30, action_mode="tip"))
    assert s["success_rate"] == 1.0 and s["faults"] == {}
    assert s["rcm_error_mm"]["max"] <= 0.01


def test_expert_respects_speed_limits_and_never_reaches_past_the_goal():
    env = gym.make(ENV_ID)
    expert = make_expert(ENV_ID, env)
    base = env.unwrapped
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        goal_r = np.linalg.norm(base.goal_eye) * 1e3
        while True:
            a = expert.act(obs)
            assert np.all(np.abs(a) <= 1.0 + 1e-6)  # within Table 4's speeds
            obs, _, term, trunc, info = env.step(a)
            assert info["tip_radius_mm"] <= goal_r + 0.05  # the tip never goes deeper than the goal
            if term or trunc:
                break
        assert info["is_success"]


def test_expert_works_from_pixel_observations():
    env = gym.make(ENV_ID, obs_mode="pixels", image_size=32)
    rec = rollout(env, make_policy("analytic", ENV_ID, env), 0)
    assert rec.success


def test_unknown_policy_is_a_clear_error():
    env = gym.make(ENV_ID)
    with pytest.raises(ValueError, match="neither .analytic. nor an existing run folder"):
        make_policy("runs/none", ENV_ID, env)
