"""The iORBIS robot with true assembly errors, run by the expert with the nominal, an estimated or the true
model (``IORBISReachExpert(model_errors=...)``); the RCM error is the environment's own measurement."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vitreo  # noqa: F401
from vitreo.robots.iorbis import kinematics as kin
from vitreo.eval.run import rollout
from vitreo.policies.iorbis_expert import IORBISReachExpert

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"
# True errors of the simulated robot (chosen: a sixth of Table 2's ranges, so the uncorrected robot still
# finishes its episodes and the comparison is about RCM error, not faults)
TRUE = kin.AssemblyErrors(phi=math.radians(0.5), delta=0.3e-3, epsilon=-0.3e-3)
# An estimate a few percent off (about the RMS errors `vitreo analyze assembly-errors` measures)
ESTIMATE = kin.AssemblyErrors(phi=math.radians(0.47), delta=0.27e-3, epsilon=-0.33e-3)
SEEDS = range(8)


def run(errors, model, action_mode="joint_stage"):
    env = gym.make(ENV_ID, assembly_errors=errors, action_mode=action_mode)
    expert = IORBISReachExpert(env, model_errors=model)
    recs = [rollout(env, expert, s, options=expert.reset_options()) for s in SEEDS]
    env.close()
    rcm = np.array([x for r in recs for x in r.rcm_error_mm])
    force = np.array([x for r in recs for x in r.scleral_force_mN])
    return recs, rcm, force


@pytest.fixture(scope="module")
def runs():
    return {name: run(TRUE, model) for name, model in
            (("nominal", None), ("estimated", ESTIMATE), ("true", TRUE))}


def test_true_errors_with_the_nominal_model_break_the_rcm_more_than_with_the_right_model(runs):
    _, rcm_nom, f_nom = runs["nominal"]
    _, rcm_est, f_est = runs["estimated"]
    _, rcm_true, f_true = runs["true"]
    for recs, _, _ in runs.values():
        assert all(r.success and r.fault is None for r in recs)
    # the nominal controller leaves the mechanism's offset (~0.4 mm at the home pose) to the eye, which the
    # sclera pushes round: tens of micrometres of RCM error and several mN all episode long
    assert rcm_nom.mean() > 0.03 and f_nom.mean() > 3.0
    # the right model holds the tool line on the trocar with the stage
    assert rcm_true.mean() < 0.1 * rcm_nom.mean() and f_true.mean() < 0.1 * f_nom.mean()
    assert rcm_true.max() < 0.02
    # an estimate a few percent off lands in between, far closer to the right model
    assert rcm_true.mean() < rcm_est.mean() < 0.3 * rcm_nom.mean()
    assert f_est.max() < f_nom.max()


def test_nominal_model_in_stage_mode_moves_nothing_but_the_joints():
    env = gym.make(ENV_ID, assembly_errors=TRUE, action_mode="joint_stage")
    expert = IORBISReachExpert(env)
    assert expert.reset_options() == {}
    obs, _ = env.reset(seed=3)
    for _ in range(20):
        a = expert.act(obs)
        assert a.shape == (7,) and np.all(a[4:] == 0.0)
        obs, *_ = env.step(a)


def test_default_expert_is_unchanged_by_the_option():
    env = gym.make(ENV_ID)
    a, b = IORBISReachExpert(env), IORBISReachExpert(env, model_errors=kin.NO_ERRORS)
    obs, _ = env.reset(seed=5)
    for _ in range(30):
        xa, xb = a.act(obs), b.act(obs)
        assert np.array_equal(xa, xb)
        obs, _, term, trunc, _ = env.step(xa)
        if term or trunc:
            break


def test_model_in_joint_mode_still_reaches_but_cannot_move_the_rcm():
    # without the stage the tool line is fixed by the joints the tip position dictates: the model changes
    # the path's joint mapping only, not the RCM error
    recs_m, rcm_m, _ = run(TRUE, TRUE, action_mode="joint")
    recs_n, rcm_n, _ = run(TRUE, None, action_mode="joint")
    assert all(r.success for r in recs_m) and all(r.success for r in recs_n)
    assert rcm_m.mean() == pytest.approx(rcm_n.mean(), rel=0.1)


def test_stage_offset_option_and_model_are_checked():
    env = gym.make(ENV_ID, action_mode="joint")
    with pytest.raises(ValueError, match="joint_stage"):
        env.reset(seed=0, options={"stage_offset_m": (0.0, 0.0, 0.0)})
    env = gym.make(ENV_ID, action_mode="joint_stage")
    with pytest.raises(ValueError, match="outside"):
        env.reset(seed=0, options={"stage_offset_m": (0.5, 0.0, 0.0)})
    with pytest.raises(ValueError, match="finite"):
        env.reset(seed=0, options={"stage_offset_m": (float("nan"), 0.0, 0.0)})
    with pytest.raises(ValueError, match="AssemblyErrors"):
        IORBISReachExpert(env, model_errors=(0.1, 0.0, 0.0))
    with pytest.raises(ValueError, match="shape"):
        env.reset(seed=0)
        env.step(np.zeros(4))


def test_joint_stage_mode_passes_gymnasiums_env_checker_and_is_deterministic():
    env = gym.make(ENV_ID, action_mode="joint_stage", assembly_errors=TRUE)
    check_env(env.unwrapped, skip_render_check=True)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=3, options={"stage_offset_m": (1e-3, -5e-4, 2e-4)})
        rng = np.random.default_rng(0)
        runs.append([env.step(rng.uniform(-1, 1, 7))[0] for _ in range(20)])
    assert np.array_equal(np.array(runs[0]), np.array(runs[1]))
