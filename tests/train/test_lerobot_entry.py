"""vitreo's entry to lerobot-train: the cached column read gives every sample exactly as LeRobot's reader
does (horizons with padding at the episodes' ends, an episode-filtered dataset), and runs only where asked."""

import sys

import pytest
import torch
from lerobot.datasets import dataset_reader
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from vitreo.train import lerobot_entry

FPS = 50
# Diffusion's context (2 observation steps, a 16-step action horizon from one step back) and ACT's chunk
HORIZONS = {"observation.state": [-1 / FPS, 0.0], "observation.environment_state": [-1 / FPS, 0.0],
            "action": [i / FPS for i in range(-1, 15)]}


def _samples(root, episodes=None):
    ds = LeRobotDataset("vitreo/test", root=root, delta_timestamps=HORIZONS, episodes=episodes)
    return [ds[i] for i in range(len(ds))]


def _same(a: dict, b: dict) -> bool:
    if set(a) != set(b):
        return False
    for k in a:
        if torch.is_tensor(a[k]):
            if not (torch.is_tensor(b[k]) and a[k].dtype == b[k].dtype and torch.equal(a[k], b[k])):
                return False
        elif a[k] != b[k]:
            return False
    return True


@pytest.fixture
def restore_reader():
    original = dataset_reader.DatasetReader._query_hf_dataset
    yield
    dataset_reader.DatasetReader._query_hf_dataset = original


def test_cached_columns_give_lerobots_samples(demos_small, restore_reader):
    full, part = _samples(demos_small), _samples(demos_small, episodes=[1, 2])
    assert any(s["action_is_pad"].any() for s in full)  # the horizon runs past an episode's end somewhere
    lerobot_entry.install_column_cache()
    lerobot_entry.install_column_cache()  # idempotent
    assert dataset_reader.DatasetReader._query_hf_dataset.vitreo_cached
    cached_full, cached_part = _samples(demos_small), _samples(demos_small, episodes=[1, 2])
    assert len(cached_full) == len(full) and all(_same(a, b) for a, b in zip(full, cached_full))
    assert len(cached_part) == len(part) < len(full) and all(_same(a, b) for a, b in zip(part, cached_part))
    # ... and a comparison that would see a difference does
    changed = dict(cached_full[5], action=cached_full[5]["action"] + 1e-6)
    assert not _same(full[5], changed)


def test_the_reader_is_patched_only_when_asked(monkeypatch, restore_reader):
    ran = []
    monkeypatch.setattr(sys, "argv", list(sys.argv))  # main() sets LeRobot's argv; restored after the test
    monkeypatch.setattr("lerobot.scripts.lerobot_train.main", lambda: ran.append(list(sys.argv)))
    lerobot_entry.main(["--vitreo.data_reader=lerobot", "--steps=3"])
    assert not getattr(dataset_reader.DatasetReader._query_hf_dataset, "vitreo_cached", False)
    assert ran[-1] == ["lerobot-train", "--steps=3"]  # vitreo's flag is not passed on to LeRobot's parser
    lerobot_entry.main(["--vitreo.data_reader=cached", "--steps=3"])
    assert dataset_reader.DatasetReader._query_hf_dataset.vitreo_cached
    with pytest.raises(SystemExit, match="data_reader"):
        lerobot_entry.main(["--vitreo.data_reader=fast"])
