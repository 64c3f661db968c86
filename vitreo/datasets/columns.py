"""Frame columns of a loaded LeRobotDataset as numpy arrays, read in one batch.

``datasets`` 4 returns ``hf_dataset[key]`` as a lazy ``Column``; ``np.asarray`` of it walks the rows one at
a time through the row formatter (measured here: 0.2 ms a row for a 61-float state column, 0.58 s for
2,957 rows, against 5 ms for the same column read as one slice). Every reader of whole columns goes
through :func:`frame_columns` instead.
"""

from __future__ import annotations

import numpy as np


def frame_columns(hf_dataset, keys) -> dict[str, np.ndarray]:
    """``{key: array}`` for the frame-level columns ``keys`` (a column of fixed-size lists becomes an
    ``N x D`` array), read as one numpy-formatted slice of just those columns."""
    keys = list(dict.fromkeys(keys))  # each column once
    missing = [k for k in keys if k not in hf_dataset.column_names]
    if missing:
        raise KeyError(f"the dataset has no frame column {missing[0]!r} (columns: {hf_dataset.column_names})")
    if len(hf_dataset) == 0:
        return {k: np.zeros((0,)) for k in keys}
    batch = hf_dataset.select_columns(keys).with_format("numpy")[:]
    return {k: np.asarray(batch[k]) for k in keys}
