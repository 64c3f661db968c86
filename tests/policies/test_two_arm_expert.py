"""The two-arm reach expert's plain-float task-mode act() gives the numpy formulation's actions (issue #16)."""

import numpy as np

import vitreo  # noqa: F401
from vitreo.envs import make
from vitreo.envs import two_arm as ta
from vitreo.policies import make_expert
from vitreo.policies.two_arm_expert import APPROACH_GAIN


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
    states = []
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        for _ in range(40):
            states.append(obs)
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                break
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
