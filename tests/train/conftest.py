import pytest

from vitreo.datasets.demos import DemosConfig, run


@pytest.fixture(scope="session")
def demos50(tmp_path_factory):
    """50 expert demonstrations of the reach task (two workers)."""
    root = tmp_path_factory.mktemp("train") / "demos50"
    run(DemosConfig(root=str(root), episodes=50, workers=2, progress=False))
    return root


@pytest.fixture(scope="session")
def demos_small(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "demos_small"
    run(DemosConfig(root=str(root), episodes=3, progress=False))
    return root
