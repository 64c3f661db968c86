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

``--vitreo.action_range=space`` (``vitreo train act|diffusion --action-range``, default ``space``): the
action's ``min`` / ``max`` in the statistics the policy's normalizer is built from are the bounds of every
vitreo env's action space, [-1, 1] (``vitreo.envs.base``), instead of the demonstrations' observed range
(``data``, LeRobot's own). Why: a policy that normalizes its actions by min / max (Diffusion Policy; its
denoised samples are clipped to [-1, 1] in normalized units, ``clip_sample``) can then command anything
the robot accepts, where with the data's range it can command only what the demonstrations did. Measured
here on the 100 visible-region iORBIS demos: the insertion axis never exceeds -0.0112 of full scale in
them (the expert decelerates onto the goal and the episode ends), so Diffusion could neither stop nor
back out and crept into the retina on 336-338 of the 338 grid targets. ACT normalizes actions by mean /
std, which the option leaves alone. The mean / std of the action and every observation statistic are
LeRobot's.
"""

from __future__ import annotations

import sys

DATA_READER_FLAG = "--vitreo.data_reader"
DATA_READERS = ("cached", "lerobot")
ACTION_RANGE_FLAG = "--vitreo.action_range"
ACTION_RANGES = ("space", "data")
# the action space of every vitreo env (vitreo.envs.base: gym.spaces.Box(-1, 1)), in full-scale units
ACTION_SPACE_BOUNDS = (-1.0, 1.0)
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


def space_action_stats(stats: dict) -> dict:
    """``stats`` (a LeRobotDataset's ``meta.stats``) with the action's min / max set to the action space's
    bounds; refuses a dataset whose actions lie outside them (not a vitreo env's actions)."""
    import numpy as np

    act = stats.get("action")
    if act is None or "min" not in act or "max" not in act:
        raise ValueError(f"{ACTION_RANGE_FLAG}=space: the dataset's statistics have no action min / max")
    lo, hi = ACTION_SPACE_BOUNDS
    amin, amax = np.asarray(act["min"], dtype=float), np.asarray(act["max"], dtype=float)
    if (amin < lo - 1e-6).any() or (amax > hi + 1e-6).any():
        raise ValueError(f"{ACTION_RANGE_FLAG}=space: the dataset's actions span [{amin.min():g}, {amax.max():g}], "
                         f"outside the action space [{lo:g}, {hi:g}] of vitreo's envs; use {ACTION_RANGE_FLAG}=data")
    out = dict(stats)
    out["action"] = {**act, "min": np.full(amin.shape, lo, dtype=np.asarray(act["min"]).dtype),
                     "max": np.full(amax.shape, hi, dtype=np.asarray(act["max"]).dtype)}
    return out


def install_space_action_range() -> None:
    """Make ``lerobot-train``'s datasets carry the action space's bounds as the action's min / max
    (idempotent; in this process only: the normalizer is built here, not in the data loaders)."""
    from lerobot.scripts import lerobot_train

    make = lerobot_train.make_train_eval_datasets
    if getattr(make, "vitreo_space_range", False):
        return

    def make_train_eval_datasets(*args, **kwargs):
        datasets = make(*args, **kwargs)
        for ds in datasets if isinstance(datasets, tuple) else (datasets,):
            meta = getattr(ds, "meta", None)
            if meta is not None and getattr(meta, "stats", None) is not None:
                meta.stats = space_action_stats(meta.stats)
        return datasets

    make_train_eval_datasets.vitreo_space_range = True
    lerobot_train.make_train_eval_datasets = make_train_eval_datasets


def _take_flag(args: list[str], flag: str, default: str, choices: tuple[str, ...]) -> str:
    value = default
    for a in [a for a in args if a.startswith(flag + "=")]:
        args.remove(a)
        value = a.split("=", 1)[1]
    if value not in choices:
        raise SystemExit(f"{flag}: expected one of {', '.join(choices)}, got {value!r}")
    return value


def main(argv: list[str] | None = None) -> int | None:
    args = list(sys.argv[1:] if argv is None else argv)
    reader = _take_flag(args, DATA_READER_FLAG, "lerobot", DATA_READERS)
    action_range = _take_flag(args, ACTION_RANGE_FLAG, "data", ACTION_RANGES)
    if reader == "cached":
        install_column_cache()
    if action_range == "space":
        install_space_action_range()
    from lerobot.scripts.lerobot_train import main as lerobot_main

    sys.argv = ["lerobot-train", *args]
    return lerobot_main()


if __name__ == "__main__":
    sys.exit(main())
