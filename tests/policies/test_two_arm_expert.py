"""The two-arm reach expert's plain-float task-mode act() gives the numpy formulation's actions (issue #16)."""

import numpy as np

import vitreo  # noqa: F401
from vitreo.envs import make
from vitreo.envs import two_arm as ta
from vitreo.policies import make_expert
from vitreo.policies.two_arm_expert import APPROACH_GAIN


def expert_states(env, expert, seeds: int = 2, steps: int = 40) -> list[np.ndarray]:
    """The states the expert visits in the first ``steps`` steps of episodes with seeds 0..seeds-1."""
    states = []
    for seed in range(seeds):
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            states.append(obs)
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                break
    return states


def reference_act(expert, s) -> np.ndarray:
    """The task-mode reach action as computed before: numpy over the goal − tip vector."""
    s = np.asarray(s, dtype=float)
    err = s[ta.I_TIP_GOAL] * 1e-3
    dist = float(np.linalg.norm(err))
    vmax = expert.tip_speed_max
    v_eye = err * min(APPROACH_GAIN, vmax / dist) if dist > 0 else np.zeros(3)
    return np.append(v_eye / vmax, 0.0).astype(np.float32)


def test_task_mode_act_matches_the_numpy_formulation():
    env = make("vitreo/RetinalReach-TwoArm-v0")
    expert = make_expert("vitreo/RetinalReach-TwoArm-v0", env)
    rng = np.random.default_rng(0)
    states = expert_states(env, expert)
    for s in list(states):
        p = s.copy()
        p[ta.I_TIP_GOAL] = rng.normal(0.0, 3.0, 3) * rng.choice([1e-3, 1.0, 10.0])
        states.append(p)
    zero = states[0].copy()
    zero[ta.I_TIP_GOAL] = 0.0
    states.append(zero)
    assert len(states) >= 150
    for s in states:
        a = expert.act(s)
        assert a.dtype == np.float32 and a.shape == (4,)
        np.testing.assert_allclose(a, reference_act(expert, s), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(expert.act({"state": s, "pixels": None}), a)
    env.close()


def reference_eye_act(expert, s) -> np.ndarray:
    """The task-mode eye-rotation action as computed before: numpy rotation matrices."""
    from vitreo.policies.two_arm_expert import EYE_GAIN
    from vitreo.robots.two_arm import kinematics as kin

    s = np.asarray(s, dtype=float)
    eye_rot = kin.rotvec_to_matrix(s[ta.I_EYEROT])
    err_rot = kin.matrix_to_rotvec(kin.rotvec_to_matrix(s[ta.I_EYEGOAL]) @ eye_rot.T)
    ang = float(np.linalg.norm(err_rot))
    wmax = expert.eye_speed_max
    w_e = err_rot * min(EYE_GAIN, wmax / ang) if ang > 0 else np.zeros(3)
    return np.append(w_e / wmax, 0.0).astype(np.float32)


def test_eye_task_mode_act_matches_the_numpy_formulation():
    env = make("vitreo/EyeRotation-TwoArm-v0")
    expert = make_expert("vitreo/EyeRotation-TwoArm-v0", env)
    rng = np.random.default_rng(1)
    states = expert_states(env, expert)
    for s in list(states):
        p = s.copy()
        p[ta.I_EYEROT] = rng.normal(0.0, 0.2, 3)
        p[ta.I_EYEGOAL] = rng.normal(0.0, 0.4, 3)
        states.append(p)
    near_pi = states[0].copy()
    near_pi[ta.I_EYEROT] = 0.0
    near_pi[ta.I_EYEGOAL] = (0.0, np.pi - 1e-8, 0.0)  # the symmetric-part branch
    same = states[0].copy()
    same[ta.I_EYEGOAL] = same[ta.I_EYEROT]  # no error: a zero command
    states += [near_pi, same]
    assert len(states) >= 150
    for s in states:
        a = expert.act(s)
        assert a.dtype == np.float32 and a.shape == (4,)
        np.testing.assert_allclose(a, reference_eye_act(expert, s), rtol=1e-5, atol=1e-6)
    env.close()
