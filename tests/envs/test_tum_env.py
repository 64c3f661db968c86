"""``vitreo/RetinalReach-TUM-v0`` and its software-RCM experts (Nasseri et al., eqs. 1-11)."""

import math

import gymnasium as gym
import numpy as np
import pytest

import vitreo  # noqa: F401  (registers the ids)
from vitreo.robots.tum import kinematics as kin
from vitreo.envs.retinal_reach import TUM_STATE_LABELS as STATE_LABELS
from vitreo.envs.retinal_reach import RetinalReachTUMEnv
from vitreo.policies import make_expert
from vitreo.policies.tum_expert import TUMReachExpert

ENV_ID = "vitreo/RetinalReach-TUM-v0"


def run_episode(env, expert, seed):
    obs, info = env.reset(seed=seed)
    expert.reset(seed)
    rcm_max, force_max, steps = 0.0, 0.0, 0
    while True:
        obs, _, term, trunc, info = env.step(expert.act(obs))
        steps += 1
        rcm_max = max(rcm_max, info["rcm_error_mm"])
        force_max = max(force_max, info["scleral_force_mN"])
        if term or trunc:
            return info, rcm_max, force_max, steps


def test_reset_state_layout_and_kinematics():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=3)
    base = env.unwrapped
    assert obs.shape == (len(STATE_LABELS),) == (25,) and env.action_space.shape == (5,)
    q = obs[0:5].astype(float) * 1e-3
    np.testing.assert_allclose(q, base.actuator_positions(), atol=1e-7)
    # the observed tip (eye frame) is the kinematics' tip of the observed actuator positions
    tip_w = base.placement.to_world(kin.tip(base.actuator_positions()))
    np.testing.assert_allclose(obs[10:13] * 1e-3, base._eye_rot.T @ tip_w, atol=1e-7)
    np.testing.assert_allclose(obs[16:19], obs[13:16] - obs[10:13], atol=1e-4)
    assert info["rcm_error_mm"] < 1e-6 and info["scleral_force_mN"] < 1e-3  # the start keeps the RCM
    assert np.all(np.abs(obs[0:5]) < 15.0)


def test_uncoordinated_joint_action_breaks_the_rcm_with_scleral_force():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    eye = env.unwrapped.eye
    a = np.array([1.0, 0.0, 0.0, 0.0, 0.0])  # actuator 1 alone: stage A turns and shifts, nothing compensates
    history = []
    for _ in range(100):
        _, r, term, trunc, info = env.step(a)
        history.append((info["rcm_error_mm"], info["scleral_force_mN"], info["eye_rotation_deg"], info["reward_rcm"]))
        if term:
            break
    rcm, force, rot, rew = np.array(history).T
    assert term and info["fault"] in ("rcm_error", "scleral_force")
    assert rcm[-1] > 0.9 and force[-1] > 100.0 and rot[-1] > 0.05  # the sclera is dragged, the eye turns
    assert np.all(np.diff(rcm[5:]) > 0)  # the error keeps growing while the actuator runs
    # the scleral force is the sclera's elastic reaction to the RCM error (130 N/m, eye.py)
    k = eye.sclera_stiffness_n_per_m
    np.testing.assert_allclose(force[10:], k * rcm[10:], rtol=0.1)
    assert rew[-1] == pytest.approx(-rcm[-1])


@pytest.mark.parametrize("method", ["extended", "task_priority"])
def test_expert_reaches_with_sub_50_um_rcm_error(method):
    env = gym.make(ENV_ID)
    expert = TUMReachExpert(env, method=method)
    for seed in range(10):
        info, rcm_max, force_max, _ = run_episode(env, expert, seed)
        assert info["is_success"], (method, seed, info)
        assert rcm_max <= 0.05, (method, seed, rcm_max)
        assert force_max < 10.0
        assert info["tip_error_mm"] <= 0.05


def test_expert_in_tip_mode_and_registered():
    env = gym.make(ENV_ID, action_mode="tip")
    expert = make_expert(ENV_ID, env)
    assert isinstance(expert, TUMReachExpert) and expert.method == "extended"
    for seed in range(3):
        info, rcm_max, _, _ = run_episode(env, expert, seed)
        assert info["is_success"] and rcm_max <= 0.05


def test_tip_mode_holds_the_rcm_for_any_command():
    env = gym.make(ENV_ID, action_mode="tip")
    obs, _ = env.reset(seed=1)
    tip0 = obs[10:13].copy()
    for _ in range(25):
        obs, _, term, _, info = env.step(np.array([0.6, -0.4, -0.3]))
        assert not term and info["rcm_error_mm"] < 0.02
    moved = obs[10:13] - tip0
    d = np.array([0.6, -0.4, -0.3])
    assert moved @ d / (np.linalg.norm(moved) * np.linalg.norm(d)) > 0.98  # the tip went where commanded


def test_other_tilt_and_eye_rotation():
    env = RetinalReachTUMEnv(tilt_deg=10.0, eye_rotation_deg=(10.0, 5.0))
    expert = TUMReachExpert(env)
    info, rcm_max, _, _ = run_episode(env, expert, 7)
    assert info["is_success"] and rcm_max <= 0.05
    # the trocar moved with the eye: it is not where it is for the unrotated eye
    assert np.linalg.norm(env.rcm_world - RetinalReachTUMEnv().rcm_world) > 1e-3
    with pytest.raises(ValueError, match="tilt_deg"):
        RetinalReachTUMEnv(tilt_deg=-5.0)


def _near_singular():
    # phi = 1.5 rad (86°, beyond the ±15 mm travel): the tool axis almost perpendicular to x_B, where the
    # task row x is no longer independent of the RCM rows
    h = 0.015 * 1.5
    q = np.array([h, -h, 0.0, 0.0, 0.0])
    trocar = kin.rcm_point(q, 0.6)
    return q, trocar, kin.tip(q) + np.array([0.0, 0.0, 1e-4])


def test_algorithmic_singularity_raises_a_clear_error_or_stops():
    env = gym.make(ENV_ID)
    expert = TUMReachExpert(env, on_singularity="raise")
    q, trocar, wp = _near_singular()
    with pytest.raises(kin.AlgorithmicSingularityError, match="extended Jacobian J_ext .* rank deficient"):
        expert.command(q, trocar, wp)
    # well inside the travel the same call is regular
    q_ok = np.zeros(5)
    assert np.all(np.isfinite(expert.command(q_ok, kin.rcm_point(q_ok, 0.6), kin.tip(q_ok) + 1e-4)))
    # task priority is singular where the tip reaches the RCM
    tp = TUMReachExpert(env, method="task_priority", on_singularity="raise")
    with pytest.raises(kin.AlgorithmicSingularityError, match="J_tip N"):
        tp.command(q_ok, kin.tip(q_ok), kin.tip(q_ok) + 1e-4)
    # graceful stop: an observation in the singular configuration gives a zero command, flagged
    stopper = TUMReachExpert(env)
    obs = np.zeros(25, dtype=np.float32)
    h = 0.015 * 1.56  # phi = 89.4°: singular whatever the trocar
    obs[0:5] = np.array([h, -h, 0.0, 0.0, 0.0]) * 1e3
    obs[16:19] = (0.0, 0.0, -1.0)
    a = stopper.act(obs)
    assert stopper.last_singular and np.all(a == 0.0)
    with pytest.raises(ValueError, match="method"):
        TUMReachExpert(env, method="pseudo")


def test_expert_stops_at_the_travel_end_without_breaking_the_rcm():
    env = gym.make(ENV_ID)
    expert = TUMReachExpert(env)
    # a target far out on the side away from the trocar: the axis would need more travel than there is
    obs, _ = env.reset(seed=0, options={"target_angles": (math.radians(60.0), -math.pi / 2)})
    rcm_max = 0.0
    for _ in range(400):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        rcm_max = max(rcm_max, info["rcm_error_mm"])
        if term or trunc:
            break
    assert trunc and not info["is_success"] and "fault" not in info
    assert info["travel_margin_mm"] < 0.5 and rcm_max <= 0.05
