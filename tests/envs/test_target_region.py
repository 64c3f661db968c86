"""The reach tasks' target region: the ±20° patch by default, or the whole visible region."""


import numpy as np
import pytest

import vitreo.envs as venvs
from vitreo.envs.retinal_reach import in_region, region_spec
from vitreo.eye import is_visible, retina_angles, visible_target_grid

REACH = ["vitreo/RetinalReach-iORBIS-v0", "vitreo/RetinalReach-TUM-v0", "vitreo/RetinalReach-TwoArm-v0"]


def _targets(env, seeds):
    out = []
    for s in seeds:
        env.reset(seed=s)
        out.append(env.unwrapped.target_eye.copy())
    return np.array(out)


def test_default_is_the_patch_and_unchanged():
    a = venvs.make(REACH[0])
    b = venvs.make(REACH[0], target_region="patch")
    ta, tb = _targets(a, range(40)), _targets(b, range(40))
    assert np.array_equal(ta, tb)
    theta, _ = retina_angles(ta)
    assert np.degrees(theta).max() <= 20.0 + 1e-9
    assert a.unwrapped.target_region_spec() == {"name": "patch", "half_angle_deg": 20.0,
                                                "center_angles_rad": [0.0, 0.0]}


@pytest.mark.parametrize("env_id", REACH)
def test_visible_region_reaches_beyond_the_patch_and_stays_visible(env_id):
    env = venvs.make(env_id, target_region="visible")
    eye = env.unwrapped.eye
    t = _targets(env, range(200))
    assert is_visible(eye, t).all()
    theta = np.degrees(retina_angles(t)[0])
    # by area, (cos 20° - cos 30°) / (1 - cos 30°) = 55 % of the visible region of the Ø 24.2 mm eye lies beyond 20°
    assert (theta > 20.0).mean() > 0.4, (theta > 20.0).mean()
    grid = visible_target_grid(eye)
    assert theta.max() > 27.0 and theta.max() <= np.degrees(retina_angles(grid)[0]).max() + 3.0
    assert in_region(eye, env.unwrapped.target_region_spec(), t).all()


def test_grid_split_of_the_patch_and_bad_region():
    env = venvs.make(REACH[0])
    eye = env.unwrapped.eye
    grid = visible_target_grid(eye)
    assert int(in_region(eye, region_spec("patch"), grid).sum()) == 132  # the 132 of 338 within 20°
    assert len(grid) == 338 and in_region(eye, region_spec("visible"), grid).all()
    two = venvs.make(REACH[2]).unwrapped
    inside = in_region(two.eye, two.target_region_spec(), visible_target_grid(two.eye))
    assert 0 < inside.sum() < len(inside)  # the two-arm patch is off the pole: another part of the grid
    with pytest.raises(ValueError, match="target_region must be one of"):
        venvs.make(REACH[0], target_region="periphery")
    with pytest.raises(TypeError):  # the other tasks take no target region
        venvs.make("vitreo/ToolChange-iORBIS-v0", target_region="visible")
