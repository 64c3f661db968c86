"""The microscope stream of a pixel dataset keeps the target marker: the frames a policy is trained on show
it as the environment renders it (LeRobot's default AV1 / yuv420p / crf 30 erased it; see
``vitreo.datasets.store.microscope_encoder``)."""

import gymnasium as gym
import numpy as np

import vitreo  # noqa: F401
from vitreo.datasets.demos import DemosConfig, run
from vitreo.train.bc import InMemoryDemos


def _marker(img: np.ndarray) -> tuple[int, np.ndarray]:
    """Peak green - red (the marker is green on an orange retina) and where it is (row, column)."""
    g = img[..., 1].astype(int) - img[..., 0].astype(int)
    return int(g.max()), np.array(np.unravel_index(g.argmax(), g.shape))


def test_recorded_frames_show_the_marker_as_rendered(tmp_path, capfd):
    root = tmp_path / "px"
    run(DemosConfig(root=str(root), episodes=1, obs="pixels", target_region="visible", seed=7, progress=False))
    assert "libx264" not in capfd.readouterr().err  # the encoder's per-episode statistics are not printed
    frames = InMemoryDemos(root, 1).images.permute(0, 2, 3, 1).numpy()
    env = gym.make("vitreo/RetinalReach-iORBIS-v0", obs_mode="pixels", target_region="visible")
    obs, _ = env.reset(seed=7)  # slot 0 of the dataset records seed 7
    rendered, (recorded_peak, recorded_at) = _marker(obs["pixels"]), _marker(frames[0])
    assert rendered[0] > 150  # the marker is there in the render
    assert recorded_peak > 0.85 * rendered[0], (recorded_peak, rendered[0])
    assert np.abs(recorded_at - rendered[1]).max() <= 1, (recorded_at, rendered[1])
