"""``vitreo dataset check DIR``: verify that a LeRobotDataset folder is complete and consistent."""

from __future__ import annotations

import contextlib
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from vitreo import fileio
from vitreo.datasets.columns import frame_columns
from vitreo.datasets.store import SIDECAR, read_sidecar


def _finite(x) -> bool:
    try:
        return bool(np.isfinite(np.asarray(x, dtype=float)).all())
    except (TypeError, ValueError):
        return True  # non-numeric stats entries (none expected) are not our concern here


def _count_video_frames(path: Path) -> int:
    import av

    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def duplicate_episodes(side: dict) -> list[str]:
    """Problems for episodes that ``meta/vitreo.json`` lists more than once: the same slot (of the same
    environment, in a combined dataset) recorded twice, or the same seed recorded in two slots."""
    problems = []
    by_slot: dict[tuple, list[int]] = defaultdict(list)
    by_seed: dict[tuple, list[int]] = defaultdict(list)
    for i, e in enumerate(side.get("episodes", [])):
        env = e.get("env_id", side.get("env_id"))
        by_slot[(env, e.get("slot"))].append(e.get("episode_index", i))
        by_seed[(env, e.get("seed"))].append(e.get("episode_index", i))
    for (env, slot), idx in by_slot.items():
        if len(idx) > 1:
            problems.append(f"slot {slot} ({env}) is recorded {len(idx)} times: episodes {idx} (two writers at once?)")
    for (env, seed), idx in by_seed.items():
        if len(idx) > 1:
            problems.append(f"seed {seed} ({env}) is recorded {len(idx)} times: episodes {idx}")
    return problems


def require_intact(root: str | Path, what: str = "--dataset") -> None:
    """Raise ``ValueError`` (one line naming the damage) unless the dataset at ``root`` passes
    :func:`check_dataset` (without decoding its videos: their files must exist). For commands that read a
    dataset, so that damage is named before anything is written."""
    problems, _ = check_dataset(root, decode_videos=False)
    if problems:
        first = " ".join(problems[0].split())
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise ValueError(f"{what} {root} is damaged: {first}{more}; `vitreo dataset check {root}` lists it all")


def _episode_files(eps, column: str, root: Path, template: str, **fmt) -> dict[Path, list[int]]:
    """The files the episode table names through its ``{column}/chunk_index`` and ``{column}/file_index``
    columns (formatted into ``template``, a path of ``meta/info.json``), each with the episodes it holds."""
    files: dict[Path, list[int]] = defaultdict(list)
    chunks, nums = eps.column(f"{column}/chunk_index").to_pylist(), eps.column(f"{column}/file_index").to_pylist()
    episodes = eps.column("episode_index").to_pylist() if "episode_index" in eps.column_names else range(len(nums))
    for e, ch, fl in zip(episodes, chunks, nums):
        files[root / template.format(chunk_index=ch, file_index=fl, **fmt)].append(e)
    return files


# episodes named in a missing file's problem line (the rest as "...": a file may hold thousands)
EPISODES_NAMED = 5


def _episodes_text(episodes: list[int]) -> str:
    shown = ", ".join(map(str, episodes[:EPISODES_NAMED]))
    return f"episode{'s' if len(episodes) > 1 else ''} {shown}{', ...' if len(episodes) > EPISODES_NAMED else ''}"


def file_problems(root: Path, info: dict) -> list[str]:
    """What can be checked without loading the dataset through LeRobot (which, when files are missing or
    counts disagree, goes looking for them on the Hub and fails, offline, without saying what is wrong):
    the episode table exists and every parquet file is readable, ``meta/info.json`` agrees with it and with
    the data files' row counts, and every data, task and video file it names exists."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    problems = []
    data_files = sorted((root / "data").rglob("*.parquet"))
    ep_files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not ep_files:
        problems.append("meta/episodes/ holds no episode table (no parquet file under it): the dataset's "
                        "episodes are unknown")
    for p in data_files + ep_files:
        try:
            pq.read_metadata(p)
        except Exception as exc:  # noqa: BLE001 - any failure to read is the finding
            problems.append(f"{p.relative_to(root)} is not a readable parquet file ({type(exc).__name__}: "
                            f"{' '.join(str(exc).split())})")
    if problems or not ep_files:
        return problems
    eps = pa.concat_tables([pq.read_table(p) for p in ep_files])
    if info.get("total_episodes") != eps.num_rows:
        problems.append(f"info.json total_episodes={info.get('total_episodes')} but meta/episodes has "
                        f"{eps.num_rows} rows")
    if "length" in eps.column_names and info.get("total_frames") != sum(eps.column("length").to_pylist()):
        problems.append(f"info.json total_frames={info.get('total_frames')} but the episodes' lengths add up to "
                        f"{sum(eps.column('length').to_pylist())}")
    if "data/chunk_index" in eps.column_names and "data_path" in info:
        for path, episodes in sorted(_episode_files(eps, "data", root, info["data_path"]).items()):
            if not path.is_file():
                problems.append(f"data file {path.relative_to(root)} ({_episodes_text(episodes)}) is missing")
    if not data_files and not problems:  # (a table that names its data files has named the missing ones)
        problems.append("data/ holds no data file (no parquet file under it)")
    rows = sum(pq.read_metadata(p).num_rows for p in data_files)
    if not problems and info.get("total_frames") != rows:
        problems.append(f"info.json total_frames={info.get('total_frames')} but the data files hold {rows} rows")
    if info.get("total_tasks", 0) > 0 and not (root / "meta" / "tasks.parquet").is_file():
        problems.append("meta/tasks.parquet (the episodes' task names) is missing")
    for key, ft in info.get("features", {}).items():
        col = f"videos/{key}/chunk_index"
        if ft.get("dtype") != "video" or col not in eps.column_names or "video_path" not in info:
            continue
        files = _episode_files(eps, f"videos/{key}", root, info["video_path"], video_key=key)
        for path, _ in sorted(files.items()):
            if not path.is_file():
                problems.append(f"video file {path.relative_to(root)} is missing")
    return problems


@contextlib.contextmanager
def local_only():
    """Within the block, Hugging Face Hub requests fail at once (``huggingface_hub``'s offline mode):
    LeRobot, loading a dataset whose local files fall short of what its metadata promises, asks the Hub for
    them; a vitreo dataset is local, and reading one must never reach for the network."""
    from huggingface_hub import constants

    old = constants.HF_HUB_OFFLINE
    constants.HF_HUB_OFFLINE = True
    try:
        yield
    finally:
        constants.HF_HUB_OFFLINE = old


def check_dataset(root: str | Path, repo_id: str | None = None,
                  decode_videos: bool = True) -> tuple[list[str], list[str]]:
    """Check the dataset at ``root``. Returns ``(problems, summary_lines)``; no problems means OK.
    ``decode_videos=False`` only checks that the video files exist (fast)."""
    root = Path(root)
    problems: list[str] = []
    summary: list[str] = []
    info_path = root / "meta" / "info.json"
    if not root.is_dir():
        return [f"{root} does not exist or is not a folder"], summary
    if not info_path.is_file():
        return [f"{root} is not a LeRobotDataset: meta/info.json is missing"], summary
    try:
        info = fileio.read_json(info_path, "meta/info.json")
        if (root / SIDECAR).is_file():
            fileio.read_json(root / SIDECAR, SIDECAR)  # vitreo's record of the episodes
    except ValueError as exc:
        return [str(exc)], summary
    side = read_sidecar(root)
    repo_id = repo_id or side.get("repo_id") or f"local/{root.resolve().name}"
    early = file_problems(root, info)
    if early:
        return early, summary

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from huggingface_hub.errors import OfflineModeIsEnabled

    try:
        with local_only():
            ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
        hf = ds.hf_dataset
    except OfflineModeIsEnabled:
        return [f"LeRobotDataset({repo_id!r}, root={str(root)!r}) finds its local files incomplete (it asked the "
                "Hub for more; vitreo datasets are local only)"], summary
    except Exception as exc:  # noqa: BLE001 - any failure to load is the finding
        return [f"LeRobotDataset({repo_id!r}, root={str(root)!r}) does not load: {type(exc).__name__}: {exc}"], summary

    fps = info["fps"]
    eps = ds.meta.episodes
    n_eps, n_rows = len(eps), len(hf)
    summary.append(f"{root}: {n_eps} episodes, {n_rows} frames at {fps} fps, codebase {info.get('codebase_version')}")
    if info["total_episodes"] != n_eps:
        problems.append(f"info.json total_episodes={info['total_episodes']} but meta/episodes has {n_eps} rows")
    if info["total_frames"] != n_rows:
        problems.append(f"info.json total_frames={info['total_frames']} but the data files hold {n_rows} rows")
    lengths = list(eps["length"])
    if sum(lengths) != n_rows:
        problems.append(f"episode lengths add up to {sum(lengths)}, not to the {n_rows} data rows")
    ep_idx = list(eps["episode_index"])
    if ep_idx != list(range(n_eps)):
        problems.append(f"episode indices are not contiguous 0..{n_eps - 1}: {ep_idx[:10]}...")

    # frame-level columns
    float_keys = [key for key, ft in info["features"].items()
                  if ft["dtype"] in ("float32", "float64") and key in hf.column_names]
    cols = frame_columns(hf, ["timestamp", "frame_index", "episode_index", "index", *float_keys])
    ts = np.asarray(cols["timestamp"], dtype=float)
    fi = np.asarray(cols["frame_index"], dtype=int)
    ei = np.asarray(cols["episode_index"], dtype=int)
    idx = np.asarray(cols["index"], dtype=int)
    tol = ds.tolerance_s
    bad_ts = np.flatnonzero(np.abs(ts - fi / fps) > tol)
    if bad_ts.size:
        problems.append(f"{bad_ts.size} frames have timestamp != frame_index / fps (first at row {bad_ts[0]})")
    if not np.array_equal(idx, np.arange(n_rows)):
        problems.append("the global frame index is not 0..N-1 in order")
    start = 0
    for e, n in zip(ep_idx, lengths):
        seg_e, seg_f = ei[start:start + n], fi[start:start + n]
        if not (np.all(seg_e == e) and np.array_equal(seg_f, np.arange(n))):
            problems.append(f"episode {e}: rows {start}..{start + n - 1} are not its frames 0..{n - 1}")
            break
        start += n
    for key in float_keys:
        if not np.isfinite(np.asarray(cols[key], dtype=float)).all():
            problems.append(f"feature {key!r} holds NaN or inf values")

    # videos: every file decodes with as many frames as the episodes it holds
    for vkey in ds.meta.video_keys:
        per_file: dict[Path, int] = defaultdict(int)
        for e in range(n_eps):
            ch, fl = eps[f"videos/{vkey}/chunk_index"][e], eps[f"videos/{vkey}/file_index"][e]
            path = root / ds.meta.video_path.format(video_key=vkey, chunk_index=ch, file_index=fl)
            per_file[path] += lengths[e]
            t0, t1 = eps[f"videos/{vkey}/from_timestamp"][e], eps[f"videos/{vkey}/to_timestamp"][e]
            if not math.isclose((t1 - t0) * fps, lengths[e], abs_tol=0.5):
                problems.append(f"episode {e}: video span {t1 - t0:.3f} s does not match its {lengths[e]} frames")
        for path, expected in sorted(per_file.items()):
            if not path.is_file():
                problems.append(f"video file {path.relative_to(root)} is missing")
                continue
            if not decode_videos:
                continue
            try:
                got = _count_video_frames(path)
            except Exception as exc:  # noqa: BLE001
                problems.append(f"video file {path.relative_to(root)} does not decode: {exc}")
                continue
            if got != expected:
                problems.append(f"video file {path.relative_to(root)} has {got} frames, its episodes have {expected}")
        summary.append(f"video {vkey}: {len(per_file)} file(s) {'decoded' if decode_videos else 'present'}")

    # statistics
    stats = ds.meta.stats or {}
    if not stats:
        problems.append("meta/stats.json is missing or empty")
    for key, st in stats.items():
        for name, val in st.items():
            if not _finite(val):
                problems.append(f"stats of {key!r} ({name}) are not finite")

    if side:
        if len(side.get("episodes", [])) != n_eps:
            problems.append(f"meta/vitreo.json lists {len(side['episodes'])} episodes, the dataset has {n_eps}")
        problems += duplicate_episodes(side)
        summary.append(f"env {side.get('env_id')}, model hash {side.get('model_hash')}")
    return problems, summary
