"""The test suite keeps the `datasets` library's Arrow cache out of the home folder (tests/conftest.py)."""

import os
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from vitreo.datasets.store import read_sidecar


def _files(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()} if folder.is_dir() else set()


def test_a_dataset_load_writes_its_arrow_cache_in_the_suites_own_folder(state_dataset):
    cache = Path(os.environ["HF_DATASETS_CACHE"])
    home_cache = Path.home() / ".cache" / "huggingface" / "datasets"
    assert cache != home_cache and cache.is_dir()
    home_before = _files(home_cache)
    ds = LeRobotDataset(read_sidecar(state_dataset)["repo_id"], root=state_dataset, video_backend="pyav")
    assert len(ds) > 0
    # this load's copy, or an earlier test's of the same files (a second load reuses it)
    assert any(p.suffix == ".arrow" for p in _files(cache)), f"no Arrow cache file under {cache}"
    assert _files(home_cache) - home_before == set(), f"the load wrote into {home_cache}"
