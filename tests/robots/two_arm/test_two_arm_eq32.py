"""``kinematics.eq32_system`` (eq. 32 assembled from its block structure, what the two-arm task modes
solve every control step) is the system built from the paper's factor matrices: ``unified_system`` (the
hybrid Jacobians of eq. 13, K_i of eq. 40, F_i of eq. 28) with its right-hand side applied. Compared on
the states of expert and random-action rollouts of both two-arm tasks, with random tip twists, eye
angular velocities and incision corrections."""

import numpy as np
import pytest

import vitreo.envs as venvs
import vitreo.robots.two_arm.kinematics as kin
from vitreo.policies import make_expert


def paper_system(arms, incisions, tip_twists, w_e, rcm_velocity):
    """(L, b) as the paper writes them: L q' = Rhs [K_1 tw_1; K_2 tw_2; w_e], plus G_i rcm_velocity_i."""
    tips = [kin.arm_frames(g, p, r, q).g for g, p, r, q in arms]
    lhs, rhs = kin.unified_system(arms, tips, list(incisions))
    x = np.zeros(13)
    for i, (g, p, r, q) in enumerate(arms):
        x[5 * i:5 * i + 5] = kin.five_dof_matrix(kin.arm_frames(g, p, r, q).r_g[:, 2]) @ tip_twists[i]
    x[10:13] = w_e
    b = rhs @ x
    for i, (g, p, r, _) in enumerate(arms):
        b[10 + 2 * i:12 + 2 * i] += kin.arm_frames(g, p, r, None).r_q[:, :2].T @ rcm_velocity[i]
    return lhs, b


@pytest.mark.parametrize("env_id", ["vitreo/EyeRotation-TwoArm-v0", "vitreo/RetinalReach-TwoArm-v0"])
def test_block_assembly_is_the_papers_system(env_id):
    env = venvs.make(env_id)
    u = env.unwrapped
    expert = make_expert(env_id, env)
    rng = np.random.default_rng(0)
    n = 0
    for seed, policy in ((0, "expert"), (1, "random")):
        obs, _ = env.reset(seed=seed)
        for _ in range(80):
            arms = [(g, p, r, q) for g, (p, r, q) in zip(u.setup.arms, u.poses)]
            incisions = u.setup.incisions @ u._eye_rot.T
            tw = rng.normal(size=(2, 6)) * np.array([1e-3] * 3 + [0.1] * 3)
            w_e, rcm_v = rng.normal(size=3) * 0.1, rng.normal(size=(2, 3)) * 1e-3
            want_l, want_b = paper_system(arms, incisions, tw, w_e, rcm_v)
            got_l, got_b = kin.eq32_system(arms, incisions, tw, w_e, rcm_v)
            assert got_l.shape == (14, 16) and got_b.shape == (14,)
            np.testing.assert_allclose(got_l, want_l, rtol=0, atol=1e-12 * np.abs(want_l).max())
            np.testing.assert_allclose(got_b, want_b, rtol=0, atol=1e-12 * np.abs(want_b).max())
            # and the rates solved from them
            np.testing.assert_allclose(kin.solve_rates(got_l, got_b, damping=1e-4),
                                       kin.solve_rates(want_l, want_b, damping=1e-4), rtol=1e-9, atol=1e-12)
            n += 1
            a = expert.act(obs) if policy == "expert" else rng.uniform(-0.5, 0.5, env.action_space.shape)
            obs, _, term, trunc, _ = env.step(np.asarray(a, np.float32))
            if term or trunc:
                break
    env.close()
    assert n >= 100
