"""obs_set="sensors" (issue #15): what a real system measures, next to the privileged state.

The sensor state is checked against the simulator's truth it stands for (the model's tip against the true
tip when the model is right, the force reading against the RCM error vector), against a wrong model (the
belief is off by the assembly errors' share), and the env's physics is checked to be untouched by it."""

import math

import numpy as np
import pytest

import vitreo.envs as venvs
from vitreo.envs import base
from vitreo.envs.retinal_reach import SS_AXIS, SS_FORCE, SS_GOAL, SS_TIP_TO_GOAL
from vitreo.eval.run import rollout
from vitreo.policies import make_expert
from vitreo.robots.iorbis import kinematics as ikin

REACH = ["vitreo/RetinalReach-iORBIS-v0", "vitreo/RetinalReach-TUM-v0"]
ERRORS = ikin.AssemblyErrors(phi=math.radians(0.3), delta=0.4e-3, epsilon=-0.3e-3)


def _model_tip(obs, labels):
    return np.array([obs[labels.index(f"model_tip_w_{a}_mm")] for a in "xyz"], dtype=float)


def _true_tip_rel(b):
    return (b.data.site_xpos[b._tip_site] - b.rcm_world) * 1e3


@pytest.mark.parametrize("env_id", REACH)
def test_sensor_state_matches_the_truth_when_the_model_is_right(env_id):
    env = venvs.make(env_id, obs_set="sensors")
    priv = venvs.make(env_id)
    b = env.unwrapped
    labels = list(b.STATE_LABELS)
    assert labels == list(b.SENSOR_LABELS) and env.observation_space.shape == (len(labels),)
    assert not any(n.startswith(("rcm_err", "eye_rotvec")) for n in labels)  # nothing a robot cannot measure
    obs, _ = env.reset(seed=5)
    obs_p, _ = priv.reset(seed=5)
    rng = np.random.default_rng(0)
    forces = []
    for _ in range(40):
        a = (rng.uniform(-0.4, 0.4, env.action_space.shape)).astype(np.float32)
        obs, _, term, trunc, info = env.step(a)
        obs_p, _, _, _, info_p = priv.step(a)
        # the physics does not depend on what is observed
        assert info["rcm_error_mm"] == info_p["rcm_error_mm"] and info["tip_error_mm"] == info_p["tip_error_mm"]
        np.testing.assert_allclose(_model_tip(obs, labels), _true_tip_rel(b), atol=2e-4)
        np.testing.assert_allclose(obs[SS_AXIS], b.data.xmat[b._tool_body].reshape(3, 3)[:, 2], atol=1e-6)
        r_eye = b.data.xmat[b._eye_body].reshape(3, 3)
        np.testing.assert_allclose(obs[SS_TIP_TO_GOAL], r_eye @ obs_p[-9:-6], atol=2e-4)  # goal - tip, world axes
        forces.append((obs[SS_FORCE].astype(float), r_eye @ obs_p[-6:-3].astype(float), info["scleral_force_mN"]))
        if term or trunc:
            break
    # where the force stands well above the sensor's noise, it points along the RCM error vector (towards
    # the incision) and has the true magnitude, to within the sensor's bias and noise
    big = [(f, r, m) for f, r, m in forces if m > 3.0]
    if env_id.endswith("TUM-v0"):
        assert big, "random actuator commands on the TUM robot load the sclera"
    for f, r, m in big:
        assert f @ r / (np.linalg.norm(f) * np.linalg.norm(r)) > 0.9
        assert abs(np.linalg.norm(f) - m) < 2.5


def test_a_wrong_kinematic_model_is_a_wrong_belief():
    """The iORBIS with assembly errors: the nominal model's tip is off the true tip by the errors' share of
    eqs. (2)-(4); a model with the true errors puts it back."""
    nominal = venvs.make("vitreo/RetinalReach-iORBIS-v0", obs_set="sensors", assembly_errors=ERRORS)
    exact = venvs.make("vitreo/RetinalReach-iORBIS-v0", obs_set="sensors", assembly_errors=ERRORS,
                       model_errors=ERRORS)
    for env in (nominal, exact):
        env.reset(seed=2)
    a = np.array([0.2, -0.3, 0.1, 0.0], np.float32)
    for _ in range(10):
        on, *_ = nominal.step(a)
        oe, *_ = exact.step(a)
    labels = list(nominal.unwrapped.STATE_LABELS)
    truth = _true_tip_rel(nominal.unwrapped)
    q = nominal.unwrapped.data.qpos[nominal.unwrapped._jnt_qpos]
    share = (ikin.tip_position(q, ERRORS) - ikin.tip_position(q)) * 1e3
    assert np.linalg.norm(share) > 0.3  # the errors matter at this pose
    np.testing.assert_allclose(_model_tip(oe, labels), truth, atol=2e-4)
    np.testing.assert_allclose(truth - _model_tip(on, labels), share, atol=2e-4)
    # the goal the microscope sees is the same in both; goal - tip differs by the same share
    np.testing.assert_allclose(on[SS_GOAL], oe[SS_GOAL], atol=1e-5)


def test_force_sensor_bias_and_noise_are_the_published_figures():
    env = venvs.make("vitreo/RetinalReach-iORBIS-v0", obs_set="sensors", randomize_start=False)
    biases = []
    for seed in range(6):
        env.reset(seed=seed)
        readings = np.array([env.step(np.zeros(4, np.float32))[0][SS_FORCE] for _ in range(150)], dtype=float)
        # the tool at rest on the nominal robot: the true force is ~0 (< 0.01 mN), the reading is bias + noise
        tool = env.unwrapped.data.xmat[env.unwrapped._tool_body].reshape(3, 3)
        in_tool = readings @ tool[:, :2]  # back into the instrument's two sensing axes
        assert np.all(np.abs(readings @ tool[:, 2]) < 1e-5)  # a transverse sensor: nothing along the shaft
        assert np.std(in_tool, axis=0) == pytest.approx([base.FORCE_NOISE_STD_MN] * 2, rel=0.2)
        bias = in_tool.mean(axis=0)
        assert np.all(np.abs(bias) <= base.FORCE_BIAS_MAX_MN + 0.07)
        biases.append(bias)
    assert np.ptp(np.array(biases), axis=0).min() > 0.2  # a new bias per episode
    # the same seed, the same readings (the sensor's generator is seeded from the episode's seed)
    env.reset(seed=3)
    r1 = [env.step(np.zeros(4, np.float32))[0][SS_FORCE] for _ in range(5)]
    env.reset(seed=3)
    r2 = [env.step(np.zeros(4, np.float32))[0][SS_FORCE] for _ in range(5)]
    np.testing.assert_array_equal(np.array(r1), np.array(r2))


def test_sensor_noise_leaves_the_targets_alone():
    """The sensor draws from its own generator: the same seed gives the same target in both sets."""
    for env_id in REACH:
        a, b = venvs.make(env_id, obs_set="sensors"), venvs.make(env_id)
        for seed in (0, 7):
            a.reset(seed=seed)
            b.reset(seed=seed)
            np.testing.assert_array_equal(a.unwrapped.target_eye, b.unwrapped.target_eye)


def test_bad_observation_set_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="obs_set must be one of 'privileged', 'sensors'"):
        venvs.make("vitreo/RetinalReach-iORBIS-v0", obs_set="truth")
    for env_id in ("vitreo/ToolChange-iORBIS-v0", "vitreo/RetinalReach-TwoArm-v0", "vitreo/EyeRotation-TwoArm-v0"):
        with pytest.raises(ValueError, match="obs_set='sensors' is not available"):
            venvs.make(env_id, obs_set="sensors")
        venvs.make(env_id, obs_set="privileged").close()
    with pytest.raises(ValueError, match="model_errors"):
        venvs.make("vitreo/RetinalReach-iORBIS-v0", model_errors=ERRORS)


@pytest.mark.parametrize("env_id,kw", [("vitreo/RetinalReach-iORBIS-v0", {}),
                                       ("vitreo/RetinalReach-iORBIS-v0", {"action_mode": "joint_stage"}),
                                       ("vitreo/RetinalReach-TUM-v0", {})])
def test_the_analytic_experts_act_on_the_sensors(env_id, kw):
    env = venvs.make(env_id, obs_set="sensors", target_region="visible", **kw)
    expert = make_expert(env_id, env)
    recs = [rollout(env, expert, seed) for seed in range(8)]
    assert all(r.success for r in recs)
    assert max(max(r.rcm_error_mm) for r in recs) < 0.05
    # on the sensors the joint_stage expert reads the stage's position: it can label any state (DAgger)
    assert expert.stateless


def test_assembly_errors_drawn_per_episode_are_the_robot_the_kinematics_describe():
    env = venvs.make("vitreo/RetinalReach-iORBIS-v0", assembly_error_range=(1.0, 1.0))
    b = env.unwrapped
    drawn = {}
    for seed in (0, 1, 0):
        env.reset(seed=seed)
        e = b.config.errors
        assert abs(math.degrees(e.phi)) <= 1.0 and abs(e.delta) <= 1e-3 and abs(e.epsilon) <= 1e-3
        drawn.setdefault(seed, []).append(e)
        for _ in range(5):
            env.step(np.zeros(4, np.float32))
        # the simulated tip is where eqs. (2)-(4) with this episode's errors put it
        q = b.data.qpos[b._jnt_qpos]
        np.testing.assert_allclose(b.data.site_xpos[b._tip_site] - b.rcm_world, ikin.tip_position(q, e), atol=1e-7)
    assert drawn[0][0] == drawn[0][1] and drawn[0][0] != drawn[1][0]  # from the seed: the same robot again
    plain = venvs.make("vitreo/RetinalReach-iORBIS-v0")
    plain.reset(seed=1)
    env.reset(seed=1)
    np.testing.assert_array_equal(plain.unwrapped.target_eye, b.target_eye)  # the targets are not disturbed
    with pytest.raises(ValueError, match="beyond the range of Table 2"):
        venvs.make("vitreo/RetinalReach-iORBIS-v0", assembly_error_range=(5.0, 1.0))
    with pytest.raises(ValueError, match="not both"):
        venvs.make("vitreo/RetinalReach-iORBIS-v0", assembly_error_range=(1.0, 1.0), assembly_errors=ERRORS)
