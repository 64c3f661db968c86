"""vitreo's entry to lerobot-train: the cached column read gives every sample exactly as LeRobot's reader
does (horizons with padding at the episodes' ends, an episode-filtered dataset), and runs only where asked."""

import pickle
import subprocess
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


def _drop_getstate():
    if "__getstate__" in dataset_reader.DatasetReader.__dict__:
        del dataset_reader.DatasetReader.__getstate__


@pytest.fixture
def restore_reader():
    cls = dataset_reader.DatasetReader
    original, getstate = cls._query_hf_dataset, cls.__dict__.get("__getstate__")
    yield
    cls._query_hf_dataset = original
    _drop_getstate()
    if getstate is not None:
        cls.__getstate__ = getstate


# a fresh interpreter, as LeRobot's data loaders are (multiprocessing "spawn"): is the reader patched before
# and after it unpickles a dataset, and the samples it then reads (pickled back)
_CHILD = """
import pickle, sys
from lerobot.datasets import dataset_reader
patched = lambda: getattr(dataset_reader.DatasetReader._query_hf_dataset, "vitreo_cached", False)
before = patched()
ds = pickle.load(sys.stdin.buffer)
after = patched()
pickle.dump((before, after, [ds[i] for i in (0, 7, len(ds) - 1)]), sys.stdout.buffer)
"""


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


def test_a_spawned_loader_reads_through_the_cache(demos_small, restore_reader):
    """LeRobot's loaders are spawned interpreters that unpickle the dataset: the patch must travel with it."""
    reference = _samples(demos_small)
    lerobot_entry.install_column_cache()
    ds = LeRobotDataset("vitreo/test", root=demos_small, delta_timestamps=HORIZONS)
    ds[3]  # this process has read its columns; they stay here
    out = subprocess.run([sys.executable, "-c", _CHILD], input=pickle.dumps(ds), capture_output=True, check=True)
    before, after, samples = pickle.loads(out.stdout)
    assert (before, after) == (False, True)
    assert all(_same(reference[i], s) for i, s in zip((0, 7, len(reference) - 1), samples))
    # without the patch a pickled dataset installs nothing in the receiving process
    _drop_getstate()
    out = subprocess.run([sys.executable, "-c", _CHILD], input=pickle.dumps(ds), capture_output=True, check=True)
    assert pickle.loads(out.stdout)[:2] == (False, False)
