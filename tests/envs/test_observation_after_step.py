"""The observation after ``step()`` describes the state after the last physics substep, in every env.

``mj_step`` leaves body and site poses (and com velocities) from the start of its last substep; an env
that read them without bringing them up to date paired ``qpos`` at *t* with a tip one substep old (the
stale-state bug of Gymnasium's Reacher-v5 changelog). Here the state after a step is copied into fresh
``MjData`` and fully forwarded: the tip computed from its ``qpos`` and the env's whole observation computed
on it must equal what ``step`` returned."""

import mujoco
import numpy as np
import pytest

import vitreo  # noqa: F401
from vitreo.envs import ENV_IDS, make
from vitreo.policies import make_expert


def _tip_site(base) -> int:
    k = base.ee_instrument() if hasattr(base, "ee_instrument") else -1
    return base._inst_tip[k] if k >= 0 else base._probe.tip_site if hasattr(base, "_probe") else base._tip_sites[0]


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_observation_is_of_the_state_after_the_last_substep(env_id):
    env = make(env_id)
    base = env.unwrapped
    obs, _ = env.reset(seed=3)
    expert = make_expert(env_id, env)
    expert.reset(3)
    i_tip = base.STATE_LABELS.index("tip_x_mm")
    fresh = mujoco.MjData(base.model)
    moving = 0
    for _ in range(15):
        obs, _, term, trunc, _ = env.step(expert.act(obs))
        assert not (term or trunc)
        mujoco.mj_copyData(fresh, base.model, base.data)
        mujoco.mj_forward(base.model, fresh)
        # the tip from qpos, in the eye frame (mm)
        site = _tip_site(base)
        rot = fresh.xmat[base._eye_body].reshape(3, 3)
        tip_mm = (fresh.site_xpos[site] - fresh.xpos[base._eye_body]) @ rot * 1e3
        np.testing.assert_allclose(obs[i_tip:i_tip + 3], tip_mm, atol=2e-5)
        # the whole observation, computed by the env itself on the fully forwarded copy
        live = base.data
        try:
            base.data = fresh
            base._update_metrics()
            again = base._state_vector()
        finally:
            base.data = live
            base._update_metrics()
        np.testing.assert_allclose(obs, again, rtol=1e-6, atol=1e-6)
        moving += float(np.linalg.norm(base.data.qvel)) > 1e-4
    assert moving > 0, "the check is only meaningful while the robot moves"
    env.close()
