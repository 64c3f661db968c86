"""The TUM expert's closed-form act() gives the actions of its numpy formulation (issue #16)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vitreo.envs.retinal_reach import TUM_S_ACTUATORS, TUM_S_EYE_ROT, TUM_S_TIP_TO_GOAL, RetinalReachTUMEnv
from vitreo.policies.tum_expert import APPROACH_FRACTION, MAX_STEP_M, TUMReachExpert
from vitreo.robots.tum import control as ctl
from vitreo.robots.tum import kinematics as kin
from vitreo.spatial import rotvec_to_matrix


def reference_act(expert: TUMReachExpert, observation) -> np.ndarray:
    """act() as it was before the closed form: numpy kinematics, J_ext built and solved (eqs. 9-11)."""
    s = observation["state"] if isinstance(observation, dict) else observation
    s = np.asarray(s, dtype=float)
    q = s[TUM_S_ACTUATORS] * 1e-3
    r_eye = expert.r_rest @ rotvec_to_matrix(s[TUM_S_EYE_ROT])
    to_b = expert.r_wb.T @ r_eye
    trocar_b = expert.r_wb.T @ (r_eye @ expert.trocar_eye - expert.base_pos)
    d_b = to_b @ (s[TUM_S_TIP_TO_GOAL] * 1e-3)
    tip_b = kin.tip(q, expert.geom)
    dist = float(np.linalg.norm(d_b))
    f = min(APPROACH_FRACTION, MAX_STEP_M / dist) if dist > 0 else 0.0
    waypoint = tip_b + f * d_b
    try:
        qd = expert.command(q, trocar_b, waypoint)
    except kin.AlgorithmicSingularityError:
        return np.zeros(5, dtype=np.float32)
    qd = expert.limit(q, qd)
    return np.clip(qd / expert.vmax, -1.0, 1.0).astype(np.float32)


def _states(env, expert, episodes, rng):
    """States the expert meets (its own rollouts) and perturbed copies over the travel and eye rotations."""
    out = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        for _ in range(60):
            out.append(obs)
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                break
    for s in list(out):
        p = s.copy()
        p[TUM_S_ACTUATORS] = rng.uniform(-14.0, 14.0, 5)
        p[TUM_S_EYE_ROT] = rng.normal(0.0, 0.15, 3)
        p[TUM_S_TIP_TO_GOAL] = rng.normal(0.0, 5.0, 3)
        out.append(p.astype(np.float32))
    return out


@pytest.mark.parametrize("kwargs", [{}, {"tilt_deg": 10.0, "eye_rotation_deg": (10.0, 5.0)}])
def test_closed_form_act_matches_the_numpy_formulation(kwargs):
    env = RetinalReachTUMEnv(**kwargs)
    expert = TUMReachExpert(env)
    states = _states(env, expert, 3, np.random.default_rng(0))
    assert len(states) >= 300
    stops = 0
    for s in states:
        new, old = expert.act(s), reference_act(expert, s)
        stops += int(expert.last_singular)
        assert new.dtype == np.float32 and new.shape == (5,)
        np.testing.assert_allclose(new, old, rtol=0, atol=1e-5)  # float32 actions: round-off
    assert stops < len(states)


def test_conditioning_decision_matches_the_svd():
    """The closed form stops exactly where the SVD test of extended_rates does, including near the
    algorithmic singularity (axis perpendicular to x_B) where its cheap bound defers to the SVD."""
    g, rng = kin.GEOM, np.random.default_rng(1)
    raised = kept = 0
    for phi in np.linspace(0.0, 1.57, 200):
        q = np.array([0.5 * g.b_a * phi, -0.5 * g.b_a * phi, *rng.uniform(-0.01, 0.01, 3)])
        trocar = kin.rcm_point(q, rng.uniform(0.3, 0.8)) + rng.normal(0.0, 1e-4, 3)
        wp = kin.tip(q) + rng.normal(0.0, 1e-4, 3)
        lam, p_rcm = ctl.rcm_state(q, trocar, g)
        rates, rho = ctl.waypoint_task_rates(q, trocar, wp, 50.0, g)
        try:
            old = ctl.extended_rates(q, lam, rates, 25.0 * (trocar - p_rcm), rho, g)
        except kin.AlgorithmicSingularityError:
            with pytest.raises(kin.AlgorithmicSingularityError, match="J_ext"):
                ctl.extended_waypoint_rates(q, trocar, wp, 50.0, 25.0, g)
            raised += 1
            continue
        new = ctl.extended_waypoint_rates(q, trocar, wp, 50.0, 25.0, g)
        np.testing.assert_allclose(new, old, rtol=1e-9, atol=1e-12)
        kept += 1
    assert raised > 0 and kept > 0
    assert math.isclose(ctl.SINGULAR_TOL, 5e-3)
