import pytest

from vitreo.datasets.demos import DemosConfig, run


@pytest.fixture(scope="session")
def state_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "reach_state"
    run(DemosConfig(root=str(root), episodes=4, obs="state", progress=False))
    return root


@pytest.fixture(scope="session")
def pixels_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "reach_pixels"
    run(DemosConfig(root=str(root), episodes=3, obs="pixels", progress=False))
    return root
