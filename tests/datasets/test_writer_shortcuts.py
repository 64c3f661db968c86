"""The shortcuts vitreo's dataset store takes through LeRobot's writer (vitreo.datasets.store) write what
LeRobot would: meta/info.json and meta/stats.json, written once per commit instead of after every episode,
cover every committed episode; the quantiles summed once per histogram are LeRobot's own, float for float;
the remembered task index is the table's; the episode table read into memory is the one LeRobot reads."""

import json

import numpy as np
import pandas as pd
import pytest

from vitreo.datasets.demos import DemosConfig, run
from vitreo.datasets.store import _episode_tables_in_memory, _memo_task_index, _one_cumsum_per_histogram


def test_info_and_stats_cover_every_episode_across_commits_and_a_resume(tmp_path):
    root = tmp_path / "demos"
    run(DemosConfig(root=str(root), episodes=5, commit_every=2, progress=False))  # commits after 2, 4, 5
    run(DemosConfig(root=str(root), episodes=7, commit_every=2, progress=False))  # resumes: 2 more
    info = json.loads((root / "meta" / "info.json").read_text())
    stats = json.loads((root / "meta" / "stats.json").read_text())
    data = pd.concat([pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet"))])
    episodes = pd.concat([pd.read_parquet(p) for p in sorted((root / "meta" / "episodes").rglob("*.parquet"))])
    assert info["total_episodes"] == 7 == len(episodes) == data["episode_index"].nunique()
    assert info["total_frames"] == len(data) == int(episodes["length"].sum())
    assert info["splits"] == {"train": "0:7"}
    action = np.stack(data["action"].to_numpy()).astype(np.float64)
    assert stats["action"]["count"] == [len(data)]
    np.testing.assert_allclose(stats["action"]["min"], action.min(axis=0))
    np.testing.assert_allclose(stats["action"]["max"], action.max(axis=0))
    np.testing.assert_allclose(stats["action"]["mean"], action.mean(axis=0), rtol=1e-6, atol=1e-12)
    assert stats["episode_index"]["max"] == [6]


def _batches(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = [rng.normal(size=(int(rng.integers(20, 300)), 5)) * rng.uniform(1e-6, 10, 5) for _ in range(5)]
    out.insert(2, np.full((30, 5), 0.25))  # a constant batch: empty bins and a zero-width range around it
    return out + [rng.normal(size=(40, 5)) * 100]  # a wider range: the histograms are re-binned


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_quantiles_from_one_sum_per_histogram_are_lerobots_own(seed):
    from lerobot.datasets.compute_stats import RunningQuantileStats

    _one_cumsum_per_histogram()
    ours = RunningQuantileStats._compute_quantiles
    lerobots = ours._vitreo_replaces
    stats = RunningQuantileStats(quantile_list=[0.0, 0.01, 0.1, 0.5, 0.9, 0.99, 1.0])
    for batch in _batches(seed):
        stats.update(batch)
        a, b = ours(stats), lerobots(stats)
        assert len(a) == len(b) == 7
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_a_remembered_task_index_is_the_tables_and_a_new_task_is_looked_up_again():
    class Meta:
        def __init__(self):
            self.table, self.lookups = {}, 0

        def get_task_index(self, task):
            self.lookups += 1
            return self.table.get(task)

    meta = Meta()
    _memo_task_index(meta)
    assert meta.get_task_index("reach") is None  # not registered yet: not remembered
    meta.table["reach"] = 0
    assert [meta.get_task_index("reach") for _ in range(5)] == [0] * 5
    assert meta.lookups == 2  # the miss, then one lookup for the five
    meta.table["change"] = 1
    assert meta.get_task_index("change") == 1 and meta.get_task_index("reach") == 0


@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_the_episode_table_read_into_memory_is_the_one_lerobot_reads(obs, tmp_path):
    from lerobot.datasets import dataset_metadata, io_utils

    root = tmp_path / obs
    run(DemosConfig(root=str(root), episodes=3, obs=obs, progress=False))
    _episode_tables_in_memory()
    ours = io_utils.load_episodes
    assert dataset_metadata.load_episodes is ours
    a, b = ours(root), ours._vitreo_replaces(root)
    assert a.features == b.features and a.column_names == b.column_names and a.num_rows == b.num_rows == 3
    assert not any(c.startswith("stats/") for c in a.column_names)
    assert [a[i] for i in range(3)] == [b[i] for i in range(3)]
    assert a.to_pandas().equals(b.to_pandas())
    assert a.cache_files == []  # nothing written to the datasets cache
