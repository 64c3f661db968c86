"""``python -m vitreo.train.lerobot_entry [--vitreo.data_reader=cached] ARGS``: LeRobot's ``lerobot-train``
(its ``main``, its parser, its training loop, unchanged), optionally with a faster read of training samples.

Why. LeRobot's reader builds a training sample of a policy with temporal context (an ACT action chunk,
Diffusion's observation and action horizons) by querying the Hugging Face dataset once per context key:
``hf_dataset[key][indices]``. Each such query makes a new ``datasets`` column view, which deep-copies the
dataset's ``Features``; measured here (the 100 visible-region iORBIS demos, Diffusion's horizons, one
loaded core) 7.1 ms per sample, 0.23 s per batch of 32, against ~0.18 s for the update itself: Diffusion
trained at 1.5 steps/s, three quarters of the time in the reader (cProfile of ``lerobot-train``).

What ``cached`` changes. The first query of a key reads that whole column once through the same path
(``hf_dataset[key]``, LeRobot's own torch transform) into one stacked tensor, kept on the reader; every
later query indexes that tensor with the same indices. The values, dtypes and shapes of every sample are
those of LeRobot's reader (``tests/train/test_lerobot_entry.py`` compares every sample of a dataset, with
the horizons' padding at episode ends and an episode-filtered dataset); only non-video columns are
cached (video frames are decoded as before). Memory: the cached columns of a state dataset, e.g.
125,000 frames x 23 float32 = 11 MB per data-loading process. The patch lives in this process and in its
data-loading processes only: ``lerobot-train`` run on its own is untouched. LeRobot starts its loaders
with ``spawn`` (``dataloader_multiprocessing_context``), fresh interpreters that re-import LeRobot
unpatched and receive the dataset pickled; a reader pickled under the patch therefore carries a token
whose unpickling installs the patch in the receiving process before the reader reads anything (without
it, measured here, the one default loader ran LeRobot's own reader at half a core while the training
process waited on it).
"""

from __future__ import annotations

import sys

DATA_READER_FLAG = "--vitreo.data_reader"
DATA_READERS = ("cached", "lerobot")
_TOKEN = "_vitreo_cached_reader"  # the attribute of a pickled reader's state that carries the patch along


class _CacheToken:
    """Pickled as a call of :func:`_installed_token`: whatever process unpickles it has the patch."""

    def __reduce__(self):
        return (_installed_token, ())


def _installed_token() -> _CacheToken:
    install_column_cache()
    return _CacheToken()


def install_column_cache() -> None:
    """Replace ``DatasetReader._query_hf_dataset`` with the cached read (idempotent)."""
    import torch
    from lerobot.datasets import dataset_reader

    cls = dataset_reader.DatasetReader
    if getattr(cls._query_hf_dataset, "vitreo_cached", False):
        return
    lerobot_query = cls._query_hf_dataset

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        if any(key in self._meta.image_keys for key in query_indices):
            return lerobot_query(self, query_indices)  # image columns: LeRobot's read (decoded per sample)
        held = self.__dict__.get("_vitreo_columns")
        if held is None or held[0] is not self.hf_dataset:  # a reloaded / re-filtered dataset: read afresh
            held = self._vitreo_columns = (self.hf_dataset, {})
        columns = held[1]
        result = {}
        for key, q_idx in query_indices.items():
            if key in self._meta.video_keys:
                continue
            relative = (q_idx if self._absolute_to_relative_idx is None
                        else [self._absolute_to_relative_idx[idx] for idx in q_idx])
            col = columns.get(key)
            if col is None:
                col = columns[key] = torch.stack(self.hf_dataset[key][:])
            result[key] = col[relative]
        return result

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_vitreo_columns", None)  # each process reads its own columns, not sent through a pipe
        state[_TOKEN] = _CacheToken()
        return state

    _query_hf_dataset.vitreo_cached = True
    cls._query_hf_dataset = _query_hf_dataset
    cls.__getstate__ = __getstate__


def main(argv: list[str] | None = None) -> int | None:
    args = list(sys.argv[1:] if argv is None else argv)
    reader = "lerobot"
    for a in [a for a in args if a.startswith(DATA_READER_FLAG + "=")]:
        args.remove(a)
        reader = a.split("=", 1)[1]
    if reader not in DATA_READERS:
        raise SystemExit(f"{DATA_READER_FLAG}: expected one of {', '.join(DATA_READERS)}, got {reader!r}")
    if reader == "cached":
        install_column_cache()
    from lerobot.scripts.lerobot_train import main as lerobot_main

    sys.argv = ["lerobot-train", *args]
    return lerobot_main()


if __name__ == "__main__":
    sys.exit(main())
