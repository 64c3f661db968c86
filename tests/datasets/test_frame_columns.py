"""Whole frame columns are read in one batch (``vitreo.datasets.columns.frame_columns``), and
`vitreo dataset check`'s frame-level checks, which read them that way, still find damage in the frames."""

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vitreo.datasets.check import check_dataset
from vitreo.datasets.columns import frame_columns
from vitreo.train.bc import InMemoryDemos


def _hf(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/x", root=root, video_backend="pyav").hf_dataset


def test_frame_columns_are_the_rows_values(state_dataset):
    hf = _hf(state_dataset)
    keys = ["observation.state", "action", "episode_index", "timestamp"]
    cols = frame_columns(hf, keys + ["action"])  # a key named twice is read once
    assert list(cols) == keys
    rows = [hf[i] for i in range(len(hf))]  # the slow, row-by-row read
    for k in keys:
        want = np.stack([np.asarray(r[k]) for r in rows])
        assert cols[k].shape == want.shape and len(want) == len(hf) > 100
        np.testing.assert_array_equal(cols[k], want)
    assert cols["observation.state"].ndim == 2 and cols["observation.state"].shape[1] > 10
    demos = InMemoryDemos(state_dataset, chunk=1)  # BC's reader: the same values
    np.testing.assert_array_equal(demos.state.numpy(), cols["observation.state"].astype(np.float32))
    np.testing.assert_array_equal(demos.actions[:, 0].numpy(), cols["action"].astype(np.float32))
    with pytest.raises(KeyError, match="no frame column 'nope'"):
        frame_columns(hf, ["nope"])


def _damage(root, column, row, value):
    (path,) = sorted((root / "data").rglob("*.parquet"))
    table = pq.read_table(path)
    rows = table.to_pylist()
    if isinstance(rows[row][column], list):
        rows[row][column] = [value] * len(rows[row][column])
    else:
        rows[row][column] = value
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)


@pytest.mark.parametrize("column, value, expect", [
    ("observation.state", float("nan"), "feature 'observation.state' holds NaN or inf values"),
    ("frame_index", 7, "are not its frames"),
    ("index", 0, "the global frame index is not 0..N-1 in order"),
])
def test_dataset_check_finds_damaged_frames(state_dataset, tmp_path, column, value, expect):
    root = tmp_path / "ds"
    shutil.copytree(state_dataset, root)
    assert check_dataset(root, decode_videos=False)[0] == []
    _damage(root, column, 3, value)
    problems, _ = check_dataset(root, decode_videos=False)
    assert any(expect in p for p in problems), problems
