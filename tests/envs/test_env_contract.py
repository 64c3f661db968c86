"""Contract tests over every registered vitreo environment id."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import vitreo  # noqa: F401  (registers the ids)
from vitreo.envs import ENV_IDS, make

ALL_IDS = sorted(ENV_IDS)


@pytest.mark.parametrize("env_id", ALL_IDS)
@pytest.mark.parametrize("kwargs", [{}, {"action_mode": "tip"}, {"obs_mode": "pixels", "image_size": 64}])
def test_gymnasium_and_sb3_check_env(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)
    env.close()


@pytest.mark.parametrize("env_id", ["vitreo/RetinalReach-iORBIS-v0", "vitreo/RetinalReach-TUM-v0"])
@pytest.mark.parametrize("kwargs", [{}, {"action_mode": "tip"}, {"obs_mode": "pixels", "image_size": 64}])
def test_the_sensors_observation_set_passes_the_checkers(env_id, kwargs):
    env = gym.make(env_id, obs_set="sensors", **kwargs)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)
    env.close()


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_same_seed_gives_identical_rollouts(env_id):
    def rollout(seed):
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        traj = [obs]
        for _ in range(60):
            obs, r, term, trunc, info = env.step(rng.uniform(-0.3, 0.3, env.action_space.shape))
            traj.append(np.append(obs, [r, info["rcm_error_mm"], info["scleral_force_mN"]]))
            if term or trunc:
                break
        return traj

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])  # another seed, another target


def _bad_action(kind: str, n: int):
    """A bad action for an action space of ``n`` entries (envs differ in their action dimension)."""
    if kind == "string":
        return "fast"
    if kind == "short":
        return np.zeros(n - 1)
    if kind == "column":
        return np.zeros((n, 1))
    if kind == "none":
        return None
    if kind == "complex":
        return np.zeros(n, dtype=complex)
    a = np.zeros(n)
    a[0 if kind == "nan0" else 2] = np.nan if kind == "nan0" else np.inf
    return a


@pytest.mark.parametrize("env_id", ALL_IDS)
@pytest.mark.parametrize("kind, match", [
    ("nan0", "NaN or inf at index \\[0\\]"),
    ("inf2", "NaN or inf at index \\[2\\]"),
    ("short", "shape"),
    ("column", "shape"),
    ("string", "numeric array"),
    ("none", "real numeric array .* got NoneType"),  # before: "got shape ()" (None became NaN)
    ("complex", "got ndarray \\(complex\\)"),  # before: accepted, numpy's ComplexWarning
])
def test_bad_actions_raise_a_clear_value_error(env_id, kind, match):
    env = gym.make(env_id)
    env.reset(seed=0)
    bad = _bad_action(kind, env.action_space.shape[0])
    q_before = env.unwrapped.data.qpos.copy()
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    np.testing.assert_array_equal(env.unwrapped.data.qpos, q_before)  # nothing reached the simulator


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_out_of_range_actions_are_clipped(env_id):
    outs = []
    for scale in (1.0, 7.5):
        env = gym.make(env_id)
        env.reset(seed=5)
        a = np.resize([-1.0, 1.0, 1.0, -1.0], env.action_space.shape) * scale
        outs.append(env.step(a)[0])
    np.testing.assert_array_equal(outs[0], outs[1])


def test_unknown_env_id_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown environment id 'vitreo/Nope-v0'"):
        make("vitreo/Nope-v0")


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_forced_instability_ends_the_episode_with_a_fault(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    d = env.unwrapped.data
    d.qvel[:] = 1e12  # a blown-up state: MuJoCo flags it, the env must not carry on silently
    obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
    assert terminated and not truncated
    assert info["fault"] in ("instability", "non_finite_state")
    assert np.isfinite(obs).all() and math.isfinite(reward)

    env.reset(seed=0)
    d.qpos[7] = np.nan
    _, _, terminated, _, info = env.step(np.zeros(env.action_space.shape))
    assert terminated and info["fault"] in ("instability", "non_finite_state")


def test_retina_contact_and_rcm_faults():
    env = gym.make("vitreo/RetinalReach-iORBIS-v0")
    env.reset(seed=0)
    # drive the insertion joint down at full speed: the tip hits the retina
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.array([0, 0, -1.0, 0]))
        if term or trunc:
            break
    assert term and info["fault"] == "retina_contact" and not info["is_success"]

    # move the robot's (locked) stage sideways with the tool inserted: the RCM breaks and the episode ends
    env.reset(seed=0)
    m = env.unwrapped.model
    stage = m.body("stage").id
    for _ in range(200):
        m.body_pos[stage, 0] += 0.4e-3  # 20 mm/s sideways, a control step at a time: the sclera is dragged
        _, _, term, trunc, info = env.step(np.zeros(4))
        if term:
            break
    assert term and info["fault"] in ("rcm_error", "scleral_force")
    assert info["scleral_force_mN"] > 100 or info["rcm_error_mm"] > 1.0


def test_info_carries_reward_terms_that_sum_to_the_reward():
    env = gym.make("vitreo/RetinalReach-iORBIS-v0")
    env.reset(seed=1)
    _, r, _, _, info = env.step(env.action_space.sample())
    terms = [k for k in info if k.startswith("reward_")]
    assert set(terms) == {"reward_progress", "reward_tip", "reward_rcm", "reward_force", "reward_action",
                          "reward_success", "reward_fault"}
    assert sum(info[k] for k in terms) == pytest.approx(r)
    for k in ("is_success", "rcm_error_mm", "tip_error_mm", "scleral_force_mN"):
        assert k in info


def test_pixels_observation_shows_the_retina():
    env = gym.make("vitreo/RetinalReach-iORBIS-v0", obs_mode="pixels", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    img = obs["pixels"]
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    c = img[64, 64].astype(int)
    assert c[0] > c[2] + 40  # the centre of the view is the reddish retina seen through the pupil
    assert img.std() > 10  # not blank
    np.testing.assert_array_equal(env.render(), img)


def test_fixed_targets_through_options():
    env = gym.make("vitreo/RetinalReach-iORBIS-v0")
    env.reset(seed=0, options={"target_angles": (0.1, 1.0)})
    from vitreo.eye import retina_angles

    th, ph = retina_angles(env.unwrapped.target_eye)
    assert th == pytest.approx(0.1) and ph == pytest.approx(1.0)
    with pytest.raises(ValueError, match="target"):
        env.reset(seed=0, options={"target": [np.nan, 0, 0]})


def test_truncation_at_the_time_limit():
    env = gym.make("vitreo/RetinalReach-iORBIS-v0", max_episode_steps=5)
    env.reset(seed=0)
    for i in range(5):
        _, _, term, trunc, _ = env.step(np.zeros(4))
    assert trunc and not term


@pytest.mark.parametrize("env_id, retract", [
    ("vitreo/RetinalReach-iORBIS-v0", [0.0, 0.0, 1.0, 0.0]),  # d3 grows: the tool backs out along its axis
    ("vitreo/RetinalReach-TUM-v0", [0.0, 0.0, 0.0, 0.0, -1.0]),  # the axial actuator backs out
])
def test_pulling_the_tool_out_is_tool_left_eye_not_retina_contact(env_id, retract):
    # on the way out the tip crosses the scleral wall at the incision, beyond the retina's radius: that is
    # the tool leaving the eye, not the tip touching the retina
    env = gym.make(env_id)
    env.reset(seed=0)
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.array(retract, np.float32))
        if term or trunc:
            break
    assert term and info["fault"] == "tool_left_eye", info
    assert info["trocar_depth_mm"] <= 0.0


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_a_misspelt_or_malformed_reset_option_is_a_clear_error(env_id):
    """A misspelt reset option ("targets" for "target") would draw a random target without a word; a malformed
    target is named with the value given (not numpy's or an unpacking error); other software's options
    (LeRobot's evaluation passes one) are left alone."""
    env = make(env_id)
    with pytest.raises(ValueError, match=r"unknown reset option 'targets' for \w+ \(did you mean '\w+'\?\); "
                                         r"it takes '"):
        env.reset(seed=0, options={"targets": [0.0, 0.0, -1.0]})
    env.reset(seed=0, options={"lerobot_new_rollout": True})  # another program's option: left alone
    if env_id == "vitreo/ToolChange-iORBIS-v0":  # no retinal target: refused by name
        with pytest.raises(ValueError, match="has no retinal target to choose"):
            env.reset(seed=0, options={"target": [0.0, 0.0, -1.0]})
        env.reset(seed=0, options={"start_instrument": 0, "request": 1})
        return
    with pytest.raises(ValueError, match=r"options\['target'\] must be .* got 'x'"):
        env.reset(seed=0, options={"target": "x"})
    with pytest.raises(ValueError, match=r"options\['target_angles'\] must be two finite angles .* got \(0.1,\)"):
        env.reset(seed=0, options={"target_angles": (0.1,)})
    env.reset(seed=0, options={"target_angles": (0.1, 0.2)})
