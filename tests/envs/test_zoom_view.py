"""The zoom view (``zoom_view=True``): a second microscope image, 4 mm across, kept over the tool tip, in
which the target marker is where the camera model puts it; and the cross-hair marker
(``target_marker="crosshair"``), whose lines give the target's image position where the tip hides the dot."""

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vitreo  # noqa: F401
from vitreo.envs.base import ZOOM_DISTANCE_M, ZOOM_FOVY_DEG
from vitreo.policies.experts import make_expert

IORBIS = "vitreo/RetinalReach-iORBIS-v0"


def test_zoom_view_is_over_the_tip_and_shows_the_marker_where_it_is():
    env = gym.make(IORBIS, obs_mode="pixels", zoom_view=True, target_region="visible")
    u = env.unwrapped
    fovy = u.model.vis.global_.fovy
    assert env.observation_space["pixels_zoom"].shape == (128, 128, 3)
    expert = make_expert(IORBIS, u)
    obs, _ = env.reset(seed=7)
    expert.reset(seed=7)
    start = obs["pixels_zoom"]
    assert start.shape == (128, 128, 3) and start.dtype == np.uint8
    for _ in range(400):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if term or trunc:
            break
    assert info["is_success"]
    img = obs["pixels_zoom"]
    centre = img[60:68, 60:68].reshape(-1, 3).astype(int)
    assert np.abs(centre[:, 0] - centre[:, 1]).mean() < 15  # the grey instrument tip, not the orange retina
    # the marker: green on the retina, where the zoom camera (ZOOM_DISTANCE_M straight above the tip,
    # ZOOM_FOVY_DEG) projects the target; partly hidden under the tip, so only inside its projected disc
    green = img[..., 1].astype(int) - img[..., 0].astype(int)
    rows, cols = np.nonzero(green > 100)
    assert len(rows) >= 10
    tip, target = u.data.site_xpos[u._tip_site], u.data.site_xpos[u._target_site]
    f = 64 / math.tan(math.radians(ZOOM_FOVY_DEG) / 2)  # focal length in pixels
    depth = tip[2] + ZOOM_DISTANCE_M - target[2]
    col = 63.5 + f * (target[0] - tip[0]) / depth
    row = 63.5 - f * (target[1] - tip[1]) / depth  # the image's up is the world's +y, as in the wide view
    radius = f * u.model.site_size[u._target_site][0] / depth  # 8 pixels: the 0.25 mm marker
    assert np.hypot(rows - row, cols - col).max() <= radius + 1.5
    assert not np.array_equal(start, img)  # the view follows the tip: another picture at the end
    assert u.model.vis.global_.fovy == fovy  # the free cameras' field of view is left as it was
    obs2 = (env.reset(seed=7)[0], env.reset(seed=7)[0])
    np.testing.assert_array_equal(obs2[0]["pixels_zoom"], obs2[1]["pixels_zoom"])  # deterministic


def test_zoom_view_on_the_tum_reach_and_where_it_is_refused():
    env = gym.make("vitreo/RetinalReach-TUM-v0", obs_mode="pixels", zoom_view=True, image_size=32)
    obs, _ = env.reset(seed=0)
    assert obs["pixels_zoom"].shape == (32, 32, 3) and obs["pixels_zoom"].std() > 5
    assert "pixels_zoom" not in gym.make(IORBIS, obs_mode="pixels").reset(seed=0)[0]  # off by default
    with pytest.raises(ValueError, match="needs obs_mode='pixels'"):
        gym.make(IORBIS, zoom_view=True)
    with pytest.raises(ValueError, match="not available for ToolChange"):
        gym.make("vitreo/ToolChange-iORBIS-v0", obs_mode="pixels", zoom_view=True)


def test_lerobot_adapter_passes_the_zoom_view_on():
    from vitreo.lerobot_env import LeRobotObservation, VitreoEnvConfig

    cfg = VitreoEnvConfig(obs_type="pixels", zoom_view=True, image_size=32)
    assert cfg.gym_kwargs["zoom_view"] and "pixels/microscope_zoom" in cfg.features
    assert cfg.features_map["pixels/microscope_zoom"] == "observation.images.microscope_zoom"
    env = LeRobotObservation(gym.make(IORBIS, **cfg.gym_kwargs))
    obs, _ = env.reset(seed=0)
    assert set(obs["pixels"]) == {"microscope", "microscope_zoom"} == set(env.observation_space["pixels"].spaces)
    assert obs["pixels"]["microscope_zoom"].shape == (32, 32, 3)
    with pytest.raises(ValueError, match="obs_type=pixels"):
        VitreoEnvConfig(zoom_view=True)


def _zoom_projection(u, point):
    """(row, column) of a world point in the zoom view of ``u`` (128 px), from the camera model."""
    tip = u.data.site_xpos[u._tip_site]
    f = 64 / math.tan(math.radians(ZOOM_FOVY_DEG) / 2)
    depth = tip[2] + ZOOM_DISTANCE_M - point[2]
    return 63.5 - f * (point[1] - tip[1]) / depth, 63.5 + f * (point[0] - tip[0]) / depth


@pytest.mark.parametrize("seed", [7, 300002])  # a target off the pole, and one at the pole under a vertical shaft
def test_crosshair_lines_give_the_target_where_the_tip_hides_the_dot(seed):
    env = gym.make(IORBIS, obs_mode="pixels", zoom_view=True, target_region="visible", target_marker="crosshair")
    u = env.unwrapped
    expert = make_expert(IORBIS, u)
    obs, _ = env.reset(seed=seed)
    expert.reset(seed=seed)
    for _ in range(400):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if term or trunc:
            break
    assert info["is_success"]
    img = obs["pixels_zoom"].astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    blue = (b > 200) & (b - r > 80) & (b - g > 60)  # the line along x (bright: not the cannula's darker blue)
    magenta = (r - g > 80) & (b - g > 80)  # the line along y: its columns are the target's column
    row, col = _zoom_projection(u, u.data.site_xpos[u._target_site])
    assert blue.sum() >= 40 and magenta.sum() >= 20
    assert abs(np.nonzero(blue)[0].mean() - row) <= 1.0
    assert abs(np.nonzero(magenta)[1].mean() - col) <= 1.0
    # the default marker, the dot, in the same state: no line
    plain = gym.make(IORBIS, obs_mode="pixels", zoom_view=True, target_region="visible").unwrapped
    plain.reset(seed=seed)
    plain.data.qpos[:] = u.data.qpos
    mujoco.mj_forward(plain.model, plain.data)
    img = plain._render_zoom().astype(int)
    assert not ((img[..., 2] > 200) & (img[..., 2] - img[..., 0] > 80) & (img[..., 2] - img[..., 1] > 60)).any()
    assert ((img[..., 1] - img[..., 0]) > 100).sum() > 0  # while its dot is in view
    with pytest.raises(ValueError, match="target_marker"):
        gym.make(IORBIS, target_marker="ring")
