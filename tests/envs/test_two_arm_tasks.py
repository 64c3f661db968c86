"""The two-arm tasks (EyeRotation / RetinalReach, Wei et al. 2007) and their eq. (32) expert."""

import math

import gymnasium as gym
import numpy as np
import pytest

import vitreo  # noqa: F401
from vitreo import eye as eyemod
from vitreo.envs import eye_rotation as er
from vitreo.envs import retinal_reach as rr
from vitreo.envs import two_arm as ta
from vitreo.robots.two_arm import control as ctl
from vitreo.policies import make_expert

REACH, EYE = "vitreo/RetinalReach-TwoArm-v0", "vitreo/EyeRotation-TwoArm-v0"


def run_expert(env_id, seed, **kwargs):
    env = gym.make(env_id, **kwargs)
    pol = make_expert(env_id, env)
    obs, info0 = env.reset(seed=seed)
    rcm, infos = [], []
    while True:
        obs, r, term, trunc, info = env.step(pol.act(obs))
        rcm.append(info["rcm_error_mm"])
        infos.append(info)
        if term or trunc:
            break
    return env.unwrapped, info0, info, max(rcm), infos


def test_reach_expert_succeeds_with_the_rcm_held_over_10_seeds():
    for seed in range(10):
        base, _, info, rcm_max, infos = run_expert(REACH, seed)
        assert info["is_success"] and "fault" not in info, (seed, info)
        assert info["tip_error_mm"] <= rr.SUCCESS_TIP_ERROR_MM
        assert rcm_max <= 0.05, (seed, rcm_max)  # both cannulas stay at their incisions
        assert max(i["eye_rotation_deg"] for i in infos) < 0.5  # the eye is steadied
        assert max(i["tip2_error_mm"] for i in infos) < 0.05  # arm 2 holds its tool


@pytest.mark.parametrize("mode", ["joint", "tip"])
def test_reach_expert_in_the_other_action_modes(mode):
    _, _, info, rcm_max, _ = run_expert(REACH, 3, action_mode=mode)
    assert info["is_success"] and rcm_max <= 0.05


def test_eye_rotation_expert_turns_the_eye_to_bring_the_target_into_view():
    for seed in (0, 1, 2):
        base, info0, info, rcm_max, infos = run_expert(EYE, seed)
        assert info0["target_visible"] == 0.0  # out of view at the start
        assert info["is_success"] and "fault" not in info, (seed, info)
        assert info["target_visible"] == 1.0
        assert 19.0 <= info["eye_rotation_deg"] <= 31.0  # the eye turned by 20-30 deg
        assert abs(info["view_angle_deg"] - er.VIEW_AIM_DEG) < 1.5
        # holding the eye against its orbit needs 50-100 mN per incision; through this robot's near-rigid
        # incisions (3000 N/m) that is < 0.05 mm of RCM error, the reach tasks' target
        assert rcm_max <= 0.05 and max(i["scleral_force_mN"] for i in infos) < 120


def test_state_ends_with_the_protocol_entries_of_the_primary_tool():
    env = gym.make(REACH)
    obs, _ = env.reset(seed=4)
    obs, *_ = env.step(np.array([0.3, -0.2, -0.5, 0.1]))
    base = env.unwrapped
    assert len(base.STATE_LABELS) == obs.shape[0] == 61
    assert base.STATE_LABELS[-12:] == ("goal_x_mm", "goal_y_mm", "goal_z_mm", "tip_to_goal_x_mm", "tip_to_goal_y_mm",
                                       "tip_to_goal_z_mm", "rcm_err_x_mm", "rcm_err_y_mm", "rcm_err_z_mm",
                                       "eye_rotvec_x_rad", "eye_rotvec_y_rad", "eye_rotvec_z_rad")
    np.testing.assert_allclose(obs[-12:-9], base.goal_eye * 1e3, rtol=1e-6)
    np.testing.assert_allclose(obs[-9:-6], (base.goal_eye - base._tip_eye) * 1e3, rtol=1e-5, atol=1e-5)
    tip = (base.data.site("arm0_tip").xpos - base.data.xpos[base.model.body("eye").id]) @ base._eye_rot
    np.testing.assert_allclose(obs[ta.I_TIP], tip * 1e3, rtol=1e-6)
    assert set(base.ACTION_NAMES) == {"task", "tip", "joint"} and len(base.ACTION_NAMES["joint"]) == 16


def test_raw_joint_motion_breaks_the_rcm_and_ends_in_a_fault():
    from vitreo.robots.two_arm import kinematics as kin

    env = gym.make(REACH, action_mode="joint")
    env.reset(seed=0)
    base = env.unwrapped
    g = base.setup.arms[0]
    forces = []
    for _ in range(200):
        # leg speeds that translate platform 1 sideways (perpendicular to its cannula) at 1 mm/s, eq. (1)
        p, r, _ = base.poses[0]
        z = kin.arm_frames(g, p, r, None).r_q[:, 2]
        v = np.cross(z, [0.0, 0.0, 1.0])
        v *= 1e-3 / np.linalg.norm(v)
        a = np.zeros(16)
        a[:6] = kin.stewart_jacobian(g, p, r) @ np.concatenate([v, np.zeros(3)]) / ctl.LEG_SPEED_MAX_M_S
        _, _, term, trunc, info = env.step(a)
        forces.append(info["scleral_force_mN"])
        if term or trunc:
            break
    assert term and info["fault"] in ("rcm_error", "scleral_force"), info
    n = len(forces)
    assert n > 10 and forces[2] < forces[n // 2] < forces[-1]  # the scleral force grows as the RCM breaks


def test_driving_the_tip_into_the_retina_is_a_fault():
    env = gym.make(REACH, action_mode="tip")
    env.reset(seed=0, options={"target_angles": (0.5, 5.5)})
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0, -1.0]))  # straight down in the eye frame
        if term or trunc:
            break
    assert term and info["fault"] == "retina_contact" and not info["is_success"]


def test_fixed_targets_and_bad_options():
    env = gym.make(REACH)
    env.reset(seed=0, options={"target_angles": (0.4, 5.3)})
    from vitreo.eye import retina_angles

    th, ph = retina_angles(env.unwrapped.target_eye)
    assert th == pytest.approx(0.4) and ph == pytest.approx(5.3 - 2 * math.pi)
    with pytest.raises(ValueError, match="target"):
        env.reset(seed=0, options={"target": [np.nan, 0, 0]})
    with pytest.raises(ValueError, match="action_mode"):
        gym.make(REACH, action_mode="eye")
    from vitreo.eye import EyeParams

    with pytest.raises(ValueError, match="two trocars"):
        gym.make(EYE, eye=EyeParams())


def test_pixels_show_the_retina_through_the_pupil():
    env = gym.make(EYE, obs_mode="pixels", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    img = obs["pixels"]
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    centre = img[32:96, 32:96].astype(int)
    reddish = centre[..., 0] > centre[..., 2] + 40
    assert reddish.mean() > 0.5 and img.std() > 10  # the retina seen through the pupil (tools cross it)
    np.testing.assert_array_equal(env.render(), img)


def test_eye_goal_rotation_brings_the_target_to_the_aim():
    rng = np.random.default_rng(0)
    for _ in range(20):
        th, ph = math.radians(rng.uniform(45, 55)), rng.uniform(math.pi, 2 * math.pi)
        p = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), -math.cos(th)])
        r = er.eye_goal_rotation(p, math.radians(25))
        assert math.degrees(eyemod.view_angle(p, r)) == pytest.approx(25.0)
        assert abs(r[2] @ [0, 0, 1]) > 0.8  # about a horizontal axis: the rotation's axis has no z part


def test_eye_rotation_keeps_the_legs_off_their_stops():
    # seed 7: a leg used to run into its Table I minimum and stall the eye; seed 17: the platform's twist
    # ran into a 0.6 rad stop of the model and the halted platform jerked the eye into an rcm_error fault;
    # seeds 129 and 154: arm 1's platform slide ran into a 30 mm stop of the model (inside Table I's reach)
    # and the halted platform jerked the eye (at 2000 N/m: 213 mN, a scleral_force fault for seed 129)
    for seed in (7, 17, 129, 154):
        _, _, info, rcm_max, infos = run_expert(EYE, seed)
        assert info["is_success"] and "fault" not in info, (seed, info)
        assert min(i["leg_limit_margin_mm"] for i in infos) > 2.0  # held near the 3 mm avoidance margin
        assert max(i["eye_speed_deg_s"] for i in infos) < 12.0  # no jerk (the expert asks for <= 8 deg/s)


def test_leg_limit_rows_push_legs_back_into_their_range():
    from vitreo.robots.two_arm import kinematics as kin

    mid = np.tile((kin.LEG_MIN_M + kin.LEG_MAX_M) / 2, 2)
    assert ctl.leg_limit_rows(mid) is None
    legs = mid.copy()
    legs[2] = kin.LEG_MAX_M[2] - 1e-3  # arm 1, leg 3: 1 mm from its maximum
    legs[7] = kin.LEG_MIN_M[1] + 0.5e-3  # arm 2, leg 2: 0.5 mm from its minimum
    a, b, w = ctl.leg_limit_rows(legs)
    assert a.shape == (2, 16) and a[0, 2] == 1.0 and a[1, 9] == 1.0  # eq. (32) order: arm 2's legs at 8..13
    assert b[0] == pytest.approx(-ctl.LEG_LIMIT_GAIN * 2e-3) and b[1] == pytest.approx(ctl.LEG_LIMIT_GAIN * 2.5e-3)
    assert np.all(w == ctl.W_ROW_LEG_LIMIT)
