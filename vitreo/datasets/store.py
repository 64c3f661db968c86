"""Crash-safe writing of LeRobotDatasets through LeRobot's own writer.

LeRobot's writer keeps parquet and video files open between episodes and completes them in
``finalize()``; a process killed before that leaves files a reader cannot open. vitreo therefore never
writes into the dataset folder the user named. It writes into a *staging* twin next to it — made of hard
links to the committed data and video files (LeRobot appends new episodes to new files, never to
finalized ones) and copies of the small ``meta/`` files it rewrites — and *commits* by finalizing the
staging dataset and atomically exchanging the two folders (``renameat2(RENAME_EXCHANGE)``).

So the named folder always holds the last committed dataset, complete and loadable. A commit happens
after ``commit_every`` episodes or ``commit_seconds`` seconds since the last one, whichever comes first,
and when the writer is closed; Ctrl-C and SIGTERM close it, so only the episode in progress is lost. After
SIGKILL (or a power cut) at most the episodes since the last commit are lost, and the leftover staging
folder is discarded by the next run.

Alongside LeRobot's metadata, ``meta/vitreo.json`` (vitreo's own file) holds the environment id, the
hash of the compiled model, the writer's dataset-wide facts (``meta=``: e.g. the reach task's
``target_region``) and, per episode, its seed, slot, success and fault.
"""

from __future__ import annotations

import ctypes
import contextlib
import json
import os
import shutil
import threading
import time
from pathlib import Path

from vitreo import fileio
from vitreo.datasets.features import IMAGE_KEY
from vitreo.datasets.rollout import Episode, check_finite

SIDECAR = "meta/vitreo.json"
# dataset-wide facts of a sidecar written before the fact was recorded: what such a dataset holds
META_BEFORE_RECORDED = {"action_noise": 0.0, "obs_set": "privileged", "target_marker": "dot"}


def check_recorded_facts(root: Path, sidecar: dict, env_id: str, meta: dict) -> None:
    """``ValueError`` where a dataset that already holds episodes (``sidecar``, its ``meta/vitreo.json``) was
    recorded for another env or with other dataset-wide facts (``meta``: the target region, the seed, DART's
    noise, ...) than a writer now asks for: they must not change mid-way."""
    if sidecar.get("env_id") != env_id:
        raise ValueError(f"{root} holds episodes of {sidecar.get('env_id')!r}, not {env_id!r}; use another folder")
    for k, v in meta.items():
        old = sidecar.get(k, META_BEFORE_RECORDED.get(k))
        if old is not None and old != v:
            raise ValueError(f"{root} was recorded with {k} {old!r}, not {v!r}; use another folder")
AT_FDCWD = -100
RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> None:
    """Atomically swap two directories (Linux ``renameat2``); fall back to two renames elsewhere."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        fn = None
    if fn is not None:
        fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
        if fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
            return
        err = ctypes.get_errno()
        if err not in (22, 38):  # EINVAL / ENOSYS: not supported here
            raise OSError(err, f"could not exchange {a} and {b}: {os.strerror(err)}")
    tmp = b.with_name(b.name + ".old")
    os.rename(b, tmp)
    os.rename(a, b)
    os.rename(tmp, a)


def staging_path(root: Path) -> Path:
    return root.parent / f".{root.name}.staging"


def is_dataset(root: Path) -> bool:
    return (root / "meta" / "info.json").is_file()


def require_dataset(root: str | Path, option: str = "--dataset") -> None:
    """A ``ValueError`` where ``root`` is no LeRobotDataset, saying whether the folder is missing or lacks
    ``meta/info.json``."""
    root = Path(root)
    if not is_dataset(root):
        why = "not a LeRobotDataset (meta/info.json is missing)" if root.exists() else "no such dataset folder"
        raise ValueError(f"{option} {root}: {why}")


def read_sidecar(root: Path) -> dict:
    p = root / SIDECAR
    return fileio.read_json(p) if p.is_file() else {}


def _link_tree(src: Path, dst: Path) -> None:
    """Hard-link the data and video files of ``src`` into ``dst``; copy ``meta/`` and top-level files."""
    for dirpath, _, files in os.walk(src):
        rel = Path(dirpath).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        mutable = rel.parts[:1] == ("meta",) or rel == Path(".")
        for f in files:
            s, d = Path(dirpath) / f, dst / rel / f
            if mutable:
                shutil.copy2(s, d)
            else:
                os.link(s, d)


@contextlib.contextmanager
def kept_scheduling():
    """Run the block and give the calling thread back the scheduling policy and priority it had.

    LeRobot encodes the microscope video with SVT-AV1 (PyAV's ``libsvtav1``), which, run as root, raises the
    thread that calls the encoder to real-time ``SCHED_FIFO`` priority 99 and leaves it there (measured:
    policy 0 -> 1 after one ``save_episode``). Every process started afterwards inherits it: in a test run
    the rerun server and Chromium of the web-viewer test then held both cores at real-time priority and
    starved the test itself for minutes. Writing a dataset must not change how the caller is scheduled."""
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):  # not on Linux / not permitted: nothing to keep
        yield
        return
    try:
        yield
    finally:
        try:
            if os.sched_getscheduler(0) != policy or os.sched_getparam(0) != param:
                os.sched_setscheduler(0, policy, param)
        except OSError:
            pass


def microscope_encoder():
    """LeRobot's encoder settings for the microscope stream: H.264 at full colour resolution (yuv444p), crf 10.

    LeRobot's default (AV1, yuv420p, crf 30) halves the colour resolution and quantizes hard; the target
    marker is a few pixels wide and told from the retina only by its colour, and that default erases it.
    Measured here on 10 rendered 128 x 128 frames (``/`` = encoded then decoded against the render): marker
    peak green - red 80 / 222 and the peak moved by 21 pixels on average (the marker lost among artefacts);
    with these settings 219 / 222 and 0.28 pixels, at 1.5 KiB per frame against 0.9."""
    from lerobot.configs.video import RGBEncoderConfig

    return RGBEncoderConfig(vcodec="h264", pix_fmt="yuv444p", crf=MICROSCOPE_CRF)


MICROSCOPE_CRF = 10  # chosen: the marker survives (above); 0 (lossless) costs 3.9 KiB per frame for 0.28 px less


def _quiet_libav() -> None:
    """libav's own messages at warnings and above only: LeRobot's video encoder hands libav's log back to its
    default printer when an episode's video is done, and libx264 then prints ~10 lines of statistics per
    episode to the terminal."""
    import av.logging

    av.logging.set_libav_level(av.logging.WARNING)


def _quiet_hf_datasets() -> None:
    """No progress bars of Hugging Face ``datasets`` (vitreo's own bar covers the run). Called again after
    every call into LeRobot that loads a dataset: LeRobot's ``SuppressProgressBars`` *enables* them on
    exit whatever they were before, and each episode then printed a ``Map`` bar."""
    import datasets as hf_datasets

    hf_datasets.disable_progress_bars()


def _skip_needless_embedding() -> None:
    """Make LeRobot's writer skip the image-embedding pass where no feature has anything to embed.

    ``DatasetWriter._save_episode_data`` passes every episode through ``embed_images``: a Hugging Face
    ``datasets.map(embed_table_storage, batched=False)``, one Python call per frame that rebuilds the
    features from the Arrow schema (several ms a frame here, most of the 12x between a state-only
    episode written and its rollout). ``embed_table_storage`` only changes columns whose feature
    ``require_storage_embed`` (``Image``, ``Audio``, ... — LeRobot's ``image`` dtype); vitreo's datasets
    hold numbers and videos, so the pass returns the table it was given. This wraps LeRobot's function (once per process) to return the
    episode unchanged in that case and to call it as before otherwise; what is written is the same."""
    from datasets.features.features import require_storage_embed
    from lerobot.datasets import dataset_writer

    embed = dataset_writer.embed_images
    if getattr(embed, "_vitreo_skips_needless", False):
        return

    def embed_images(dataset):
        if any(require_storage_embed(f) for f in dataset.features.values()):
            return embed(dataset)
        return dataset

    embed_images._vitreo_skips_needless = True
    dataset_writer.embed_images = embed_images


# Episode metadata rows LeRobot's writer buffers before it writes them (a commit's finalize flushes the rest;
# chosen: 10, LeRobot's own default, the one its resume, which takes no such argument, always used; a new
# dataset was written a row at a time before 24 December). Measured (`vitreo bench demos`, written / rollout
# frames, 3 runs alternating): 0.326-0.343 against 0.285-0.317 a row at a time.
METADATA_BUFFER = 10
_UNHASHED = threading.local()  # .on: inside DatasetStore.add's save_episode (see unhashed_episode_tables)


def _skip_episode_fingerprints() -> None:
    """Let the tables LeRobot's writer builds for one episode skip Hugging Face's content hash.

    ``DatasetWriter._save_episode_data`` turns each episode into a ``datasets.Dataset.from_dict`` only to write
    its Arrow table to the parquet file and drop it. ``Dataset.__init__`` fingerprints every new dataset by
    pickling its whole state with dill and hashing it (``datasets.fingerprint.generate_fingerprint``), a key
    for caching ``map`` results that this throw-away table never uses (under cProfile, 2.5 s of the 8.4 s that
    100 iORBIS episodes' ``save_episode`` took; `vitreo bench demos`, written ÷ rollout frames/s, 5 runs
    alternating with and without it: 0.28-0.30 against 0.23-0.26). While :func:`unhashed_episode_tables` is
    on, the fingerprint is the random one ``datasets`` itself gives a dataset it cannot hash
    (``generate_random_fingerprint``); outside it the hash is computed as before. The bytes written are the
    same."""
    from datasets import arrow_dataset

    hashed = arrow_dataset.generate_fingerprint
    if getattr(hashed, "_vitreo_skips_episode_tables", False):
        return

    def generate_fingerprint(dataset):
        if getattr(_UNHASHED, "on", False):
            return arrow_dataset.generate_random_fingerprint()
        return hashed(dataset)

    generate_fingerprint._vitreo_skips_episode_tables = True
    arrow_dataset.generate_fingerprint = generate_fingerprint


@contextlib.contextmanager
def unhashed_episode_tables():
    """Within it (this thread), a new ``datasets.Dataset`` gets a random fingerprint, not a content hash."""
    _UNHASHED.on = True
    try:
        yield
    finally:
        _UNHASHED.on = False


def _replace_once(owner, name: str, make) -> None:
    """Set ``owner.<name>`` to ``make(original)`` once per process; the replacement keeps the original as its
    ``_vitreo_replaces`` (the shortcuts below call it, and the tests compare the two)."""
    original = getattr(owner, name)
    if getattr(original, "_vitreo_replaces", None) is not None:
        return
    replacement = make(original)
    replacement._vitreo_replaces = original
    setattr(owner, name, replacement)


_DEFERRED = threading.local()  # .on: inside DatasetStore.add's save_episode (see deferred_meta_files)


def _defer_meta_files() -> None:
    """Let LeRobot's per-episode rewrite of ``meta/info.json`` and ``meta/stats.json`` wait for the commit.

    ``LeRobotDatasetMetadata.save_episode`` writes both files whole after every episode (the counters, and
    the stats aggregated over all episodes so far, as indented JSON). A :class:`DatasetStore` writes into a
    staging copy that a killed run throws away and a commit replaces the dataset with, so only the files as
    they stand at the commit are ever read; under cProfile these two writes were 0.87 s of the 3.4 s that
    40 iORBIS episodes' ``save_episode`` took. While :func:`deferred_meta_files` is on (this thread), the
    module's ``write_info`` / ``write_stats`` do nothing and :meth:`DatasetStore.commit` writes them once,
    from the same in-memory info and stats, before it finalizes; outside it they write as before. What is
    committed is the same (stats.json's key order differs from one process to the next with LeRobot's
    own writes too)."""
    from lerobot.datasets import dataset_metadata

    def make(write):
        def deferred(obj, root):
            if getattr(_DEFERRED, "on", False):
                return None
            return write(obj, root)

        return deferred

    for name in ("write_info", "write_stats"):
        _replace_once(dataset_metadata, name, make)


@contextlib.contextmanager
def deferred_meta_files():
    """Within it (this thread), LeRobot's metadata does not rewrite info.json / stats.json (see above)."""
    _DEFERRED.on = True
    try:
        yield
    finally:
        _DEFERRED.on = False


def _write_meta_files(meta) -> None:
    """Write ``meta``'s info.json and stats.json as LeRobot's own ``save_episode`` does."""
    from lerobot.datasets import dataset_metadata

    for name, obj in (("write_info", meta.info), ("write_stats", meta.stats)):
        if obj is None:
            continue
        write = getattr(dataset_metadata, name)
        (getattr(write, "_vitreo_replaces", None) or write)(obj, meta.root)


def _one_cumsum_per_histogram() -> None:
    """Make LeRobot's running statistics sum each histogram once for all its quantiles.

    ``RunningQuantileStats._compute_quantiles`` (each episode's stats: every feature dimension has a
    5000-bin histogram) calls ``_compute_single_quantile`` per quantile and dimension, and that takes
    ``np.cumsum`` of the whole histogram each time: five identical sums per dimension (under cProfile 0.21 s
    of the 1.4 s that 40 iORBIS episodes' ``save_episode`` took once the meta files were deferred). This
    replacement takes the sum once per dimension and then does what ``_compute_single_quantile`` does with
    it, step for step (the same searchsorted, bin edges and interpolation), so every quantile is the same
    float. Applied once per process."""
    import numpy as np
    from lerobot.datasets import compute_stats


    def quantile(cumsum, edges, target_count):
        idx = np.searchsorted(cumsum, target_count)
        if idx == 0:
            return edges[0]
        if idx >= len(cumsum):
            return edges[-1]
        count_before = cumsum[idx - 1]
        count_in_bin = cumsum[idx] - count_before
        if count_in_bin == 0:
            return edges[idx]
        fraction = (target_count - count_before) / count_in_bin
        return edges[idx] + fraction * (edges[idx + 1] - edges[idx])

    def _compute_quantiles(self) -> list:
        sums = [np.cumsum(hist) for hist in self._histograms]
        return [np.array([quantile(c, edges, q * self._count) for c, edges in zip(sums, self._bin_edges, strict=True)])
                for q in self._quantile_list]

    _replace_once(compute_stats.RunningQuantileStats, "_compute_quantiles", lambda original: _compute_quantiles)


def _episode_tables_in_memory() -> None:
    """Make LeRobot read a dataset's episode table (meta/episodes/) straight into memory.

    ``io_utils.load_episodes`` (every ``LeRobotDatasetMetadata`` load: each shard and the result of a
    merge, the writer after each finalize) reads the whole table with ``datasets.Dataset.from_parquet``, which
    first writes an Arrow copy of it into the ``datasets`` cache folder (~/.cache/huggingface/datasets,
    never removed), and then drops the ``stats/`` columns: ~140 of the ~150 columns of a vitreo dataset.
    This replacement reads only the columns kept, with pyarrow, into an in-memory ``datasets.Dataset``: the
    same features, columns and rows (checked in tests/datasets/test_writer_shortcuts.py), ~0.06 s instead of
    0.3-0.6 s per load measured under load, and nothing left in the cache. The table is one row per
    episode, so memory is no concern. Applied once per process, to the name in each module that imported it."""
    from lerobot.datasets import dataset_metadata, dataset_writer, io_utils

    original = io_utils.load_episodes
    if getattr(original, "_vitreo_replaces", None) is not None:
        return

    def load_episodes(local_dir: Path):
        import datasets as hf_datasets
        import pyarrow as pa
        import pyarrow.parquet as pq

        folder = Path(local_dir) / "meta" / "episodes"
        paths = sorted(folder.glob("*/*.parquet"))
        if not paths:
            return original(local_dir)  # LeRobot's own error for a missing table
        keep = [n for n in pq.read_schema(paths[0]).names if not n.startswith("stats/")]
        tables = [pq.read_table(p, columns=keep) for p in paths]
        return hf_datasets.Dataset(pa.concat_tables(tables) if len(tables) > 1 else tables[0])

    for module in (io_utils, dataset_metadata, dataset_writer):  # each module that imported the name
        if getattr(module, "load_episodes", None) is original:
            _replace_once(module, "load_episodes", lambda _: load_episodes)


def _memo_task_index(meta) -> None:
    """Remember ``meta.get_task_index``'s answers for this metadata object.

    LeRobot's writer looks up every frame's task index in the tasks table (a pandas ``.loc`` per frame,
    ~90 us each under cProfile: 0.36 s of 40 iORBIS episodes' ``save_episode``), though a task's index never
    changes once assigned. Only found indices are kept (a task not yet registered is looked up again)."""
    if getattr(meta.get_task_index, "_vitreo_memo", False):
        return
    lookup, known = meta.get_task_index, {}

    def get_task_index(task: str) -> int | None:
        index = known.get(task)
        if index is None:
            index = lookup(task)
            if index is not None:
                known[task] = index
        return index

    get_task_index._vitreo_memo = True
    meta.get_task_index = get_task_index


class DatasetStore:
    """Append episodes to a LeRobotDataset at ``root`` with atomic commits (see the module docstring)."""

    def __init__(self, root: str | Path, repo_id: str, fps: int, features: dict, env_id: str, model_hash: str,
                 robot_type: str, commit_every: int = 10, image_writer_threads: int = 4,
                 meta: dict | None = None, commit_seconds: float = 0.0) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset  # heavy import, only when writing

        _quiet_hf_datasets()  # one progress bar (vitreo's), not one per episode
        _skip_needless_embedding()
        _skip_episode_fingerprints()
        _defer_meta_files()
        _one_cumsum_per_histogram()
        _episode_tables_in_memory()

        self._LeRobotDataset = LeRobotDataset
        self.root = Path(root).resolve()
        self.repo_id, self.fps, self.features = repo_id, fps, features
        self.robot_type, self.commit_every = robot_type, max(1, int(commit_every))
        self.commit_seconds = max(0.0, float(commit_seconds))
        self._since = time.monotonic()  # when the episodes now pending began to be recorded
        self.image_writer_threads = image_writer_threads if IMAGE_KEY in features else 0
        if IMAGE_KEY in features:
            _quiet_libav()
        self.stage = staging_path(self.root)
        self._ds = None
        self._pending = 0
        self._staged: list[dict] = []
        self.card = None  # optional callable(sidecar) -> README text written at each commit
        if self.root.exists() and not is_dataset(self.root):
            if any(self.root.iterdir()):
                raise ValueError(f"{self.root} exists and is not a LeRobotDataset (no meta/info.json); "
                                 "choose another --root or remove it")
            self.root.rmdir()
        self.sidecar = read_sidecar(self.root) if is_dataset(self.root) else {}
        meta = dict(meta or {})
        if self.sidecar:
            check_recorded_facts(self.root, self.sidecar, env_id, meta)
            self._check_features()
            self.sidecar = {**meta, **self.sidecar}
        else:
            self.sidecar = {"format": "vitreo-demos/1", "env_id": env_id, "model_hash": model_hash,
                            "repo_id": repo_id, **meta, "episodes": []}
        if self.sidecar.get("model_hash") != model_hash:
            self.sidecar.setdefault("model_hashes", [self.sidecar.get("model_hash")])
            if model_hash not in self.sidecar["model_hashes"]:
                self.sidecar["model_hashes"].append(model_hash)

    # -------------------------------------------------------------- state
    @property
    def committed_episodes(self) -> list[dict]:
        return self.sidecar["episodes"]

    def _check_features(self) -> None:
        info = fileio.read_json(self.root / "meta" / "info.json")
        have = set(info["features"]) - {"timestamp", "frame_index", "episode_index", "index", "task_index"}
        if have != set(self.features):
            raise ValueError(f"{self.root} has features {sorted(have)}, but this run writes "
                             f"{sorted(self.features)} (another --obs mode?); use another --root")

    def _open(self):
        if self._ds is not None:
            return self._ds
        if self.stage.exists():
            shutil.rmtree(self.stage)  # left over from a killed run: never committed
        # video_backend: LeRobot's default probes torchcodec, which without system FFmpeg logs a long
        # library-loading traceback; vitreo decodes with PyAV anyway
        kw = {"image_writer_threads": self.image_writer_threads, "video_backend": "pyav",
              "rgb_encoder": microscope_encoder()}
        if is_dataset(self.root):
            _link_tree(self.root, self.stage)
            self._ds = self._LeRobotDataset.resume(self.repo_id, root=self.stage, **kw)
        else:
            self._ds = self._LeRobotDataset.create(self.repo_id, fps=self.fps, features=self.features,
                                                   root=self.stage, robot_type=self.robot_type,
                                                   use_videos=True, metadata_buffer_size=METADATA_BUFFER, **kw)
        _quiet_hf_datasets()  # LeRobot's loading turned them back on
        _memo_task_index(self._ds.meta)
        return self._ds

    # -------------------------------------------------------------- writing
    def add(self, ep: Episode, kept_failure: bool = False, extra: dict | None = None) -> None:
        """Write one episode (validated first: nothing is written if any value is NaN or inf). ``extra``
        entries go into the episode's record in ``meta/vitreo.json`` (e.g. its env id in a combined dataset)."""
        check_finite(ep)
        ds = self._open()
        n = ep.length
        keys = list(self.features)
        for i in range(n):
            frame = {k: ep.frames[k][i] for k in keys}
            frame["task"] = ep.task
            ds.add_frame(frame)
        try:
            # kept_scheduling: the video encoder may raise this thread to real-time priority
            with kept_scheduling(), unhashed_episode_tables(), deferred_meta_files():
                ds.save_episode()
        except BaseException:
            # a failed write (a full disk, say) leaves LeRobot's writer half-way (its episode buffer, open
            # files), so nothing staged can be committed safely: drop it; the root keeps its last commit
            self.discard()
            raise
        entry = {"episode_index": len(self.committed_episodes) + self._pending, "seed": ep.seed, "slot": ep.slot,
                 "task": ep.task, "length": n, "success": ep.success, "fault": ep.fault}
        if kept_failure:
            entry["kept_failure"] = True
        if extra:
            entry.update(extra)
        self._staged.append(entry)
        self._pending += 1
        if self._pending >= self.commit_every or (
                self.commit_seconds and time.monotonic() - self._since >= self.commit_seconds):
            self.commit()

    def commit(self) -> None:
        """Finalize the staging dataset and make it the dataset at ``root`` atomically."""
        if self._ds is None:
            return
        ds, self._ds = self._ds, None
        if ds.has_pending_frames():
            ds.clear_episode_buffer()
        if self._pending:
            _write_meta_files(ds.meta)  # deferred by add (deferred_meta_files)
        with kept_scheduling():
            ds.finalize()
        if self._pending == 0:
            shutil.rmtree(self.stage, ignore_errors=True)
            self._since = time.monotonic()
            return
        sidecar = dict(self.sidecar, episodes=self.committed_episodes + self._staged)
        (self.stage / SIDECAR).write_text(json.dumps(sidecar, indent=1))
        if self.card is not None:
            (self.stage / "README.md").write_text(self.card(sidecar, self.stage))
        if self.root.exists():
            _exchange(self.stage, self.root)
            shutil.rmtree(self.stage)
        else:
            os.rename(self.stage, self.root)
        self.sidecar = sidecar
        self._staged = []
        self._pending = 0
        self._since = time.monotonic()

    def discard(self) -> None:
        """Drop everything not yet committed (the episode in progress and staged episodes)."""
        ds, self._ds = self._ds, None
        if ds is not None:
            try:
                ds.writer.cancel_pending_videos()
                with kept_scheduling():
                    ds.finalize()
            except Exception:  # noqa: BLE001 - the staging folder is deleted anyway
                pass
        shutil.rmtree(self.stage, ignore_errors=True)
        self._staged = []
        self._pending = 0

    def close(self) -> None:
        self.commit()
