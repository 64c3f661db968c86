"""`vitreo demos`: LeRobotDatasets written by LeRobot's own writer, crash-safe and resumable."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

import vitreo  # noqa: F401
from vitreo.datasets.columns import frame_columns
from vitreo.datasets.check import check_dataset
from vitreo.datasets.demos import DemosConfig, run
from vitreo.datasets.features import IMAGE_KEY
from vitreo.datasets.rollout import record_episode
from vitreo.datasets.store import DatasetStore, read_sidecar
from vitreo.policies import make_expert

ENV_ID = "vitreo/RetinalReach-iORBIS-v0"


def load(root):
    return LeRobotDataset(read_sidecar(root)["repo_id"], root=root, video_backend="pyav")


def test_state_dataset_loads_and_iterates(state_dataset):
    ds = load(state_dataset)
    assert ds.meta.info.codebase_version == "v3.0"
    assert ds.num_episodes == 4
    for key in ("observation.state", "observation.environment_state", "action", "rcm_error_mm", "tip_error_mm",
                "scleral_force_mN", "next.reward", "next.done", "next.success"):
        assert key in ds.features
    loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=0)
    n = 0
    for batch in loader:
        assert batch["observation.state"].shape[1:] == (23,) and batch["action"].shape[1:] == (4,)
        assert torch.isfinite(batch["observation.state"]).all()
        n += len(batch["action"])
    assert n == ds.num_frames
    assert ds[0]["task"] == "reach the retinal target"
    problems, _ = check_dataset(state_dataset)
    assert problems == []


def test_recorded_action_is_the_commanded_action(state_dataset):
    side = read_sidecar(state_dataset)
    ds = load(state_dataset)
    ep = side["episodes"][1]
    env = gym.make(ENV_ID)
    expert = make_expert(ENV_ID, env)
    obs, _ = env.reset(seed=ep["seed"])
    first = ds.meta.episodes["dataset_from_index"][1]
    np.testing.assert_allclose(ds[first]["observation.state"].numpy(), obs, atol=1e-6)
    np.testing.assert_allclose(ds[first]["action"].numpy(), expert.act(obs), atol=1e-6)
    # the last frame of a kept episode is the successful step, flagged done and success
    last = ds.meta.episodes["dataset_to_index"][1] - 1
    assert bool(ds[last]["next.done"]) and bool(ds[last]["next.success"])
    assert side["env_id"] == ENV_ID and len(side["model_hash"]) == 16
    assert [e["slot"] for e in side["episodes"]] == [0, 1, 2, 3]
    assert (state_dataset / "README.md").read_text().count("reach the retinal target") >= 1


def test_pixels_dataset_has_decodable_video(pixels_dataset):
    ds = load(pixels_dataset)
    assert ds.meta.video_keys == [IMAGE_KEY]
    item = ds[5]
    assert item[IMAGE_KEY].shape == (3, 128, 128)
    assert float(item[IMAGE_KEY].std()) > 0.02  # not blank: the retina through the pupil
    loader = torch.utils.data.DataLoader(ds, batch_size=16, num_workers=0)
    batch = next(iter(loader))
    assert batch[IMAGE_KEY].shape == (16, 3, 128, 128)
    problems, summary = check_dataset(pixels_dataset)
    assert problems == [], problems
    assert any("decoded" in line for line in summary)


def test_non_finite_frames_are_refused_before_writing(tmp_path):
    env = gym.make(ENV_ID)
    expert = make_expert(ENV_ID, env)
    from vitreo.datasets.features import features_for

    root = tmp_path / "nan"
    store = DatasetStore(root, "vitreo/nan", 50, features_for(env, "state"), ENV_ID, "x", "iorbis")
    good = record_episode(env, expert, 0, 0)
    store.add(good)
    store.commit()
    bad = record_episode(env, expert, 1, 1)
    bad.frames["scleral_force_mN"][7, 0] = np.nan
    with pytest.raises(ValueError, match="'scleral_force_mN' at frame 7"):
        store.add(bad)
    store.commit()
    assert load(root).num_episodes == 1


def test_rerun_resumes_to_n_without_duplicates(tmp_path):
    root = tmp_path / "resume"
    run(DemosConfig(root=str(root), episodes=2, progress=False))
    s = run(DemosConfig(root=str(root), episodes=5, progress=False))
    assert s["episodes"] == 5 and s["written_now"] == 3
    side = read_sidecar(root)
    assert [e["slot"] for e in side["episodes"]] == [0, 1, 2, 3, 4]
    assert [e["episode_index"] for e in side["episodes"]] == [0, 1, 2, 3, 4]
    assert check_dataset(root)[0] == []
    s = run(DemosConfig(root=str(root), episodes=5, progress=False))  # nothing left to do
    assert s["written_now"] == 0


def test_two_workers_write_the_same_episodes_as_one(tmp_path, state_dataset, capfd):
    root = tmp_path / "w2"
    run(DemosConfig(root=str(root), episodes=4, workers=2, progress=False))
    err = capfd.readouterr().err  # no third-party progress bars (LeRobot's merge has two)
    assert "Copy data and videos" not in err and "Validate all meta data" not in err
    a, b = read_sidecar(state_dataset)["episodes"], read_sidecar(root)["episodes"]
    assert [(e["seed"], e["length"]) for e in a] == [(e["seed"], e["length"]) for e in b]
    ds1, ds2 = load(state_dataset), load(root)
    np.testing.assert_array_equal(frame_columns(ds1.hf_dataset, ["action"])["action"],
                                  frame_columns(ds2.hf_dataset, ["action"])["action"])
    assert check_dataset(root)[0] == []
    assert not list(tmp_path.glob(".w2.shard-*"))  # shards merged and removed


def test_failures_are_dropped_or_kept_and_flagged(tmp_path):
    short = {"max_episode_steps": 30}  # too short for the expert: every episode truncates
    with pytest.raises(RuntimeError, match="--keep-failures"):
        run(DemosConfig(root=str(tmp_path / "drop"), episodes=1, env_kwargs=short, progress=False))
    run(DemosConfig(root=str(tmp_path / "keep"), episodes=2, env_kwargs=short, keep_failures=True, progress=False))
    side = read_sidecar(tmp_path / "keep")
    assert all(e["kept_failure"] and not e["success"] for e in side["episodes"])


def test_mismatched_folder_is_a_clear_error(tmp_path, state_dataset):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("hi")
    with pytest.raises(ValueError, match="not a LeRobotDataset"):
        run(DemosConfig(root=str(tmp_path / "junk"), episodes=1, progress=False))
    copy = tmp_path / "copy"
    shutil.copytree(state_dataset, copy)
    with pytest.raises(ValueError, match="features"):
        run(DemosConfig(root=str(copy), episodes=6, obs="pixels", progress=False))


def _start(root, n, commit_every):
    cmd = [sys.executable, "-m", "vitreo.cli", "demos", "--root", str(root), "--episodes", str(n),
           "--commit-every", str(commit_every)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, HF_HUB_OFFLINE="1"))


def _wait_for_episodes(root, at_least, proc, timeout=240):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (root / "meta" / "vitreo.json").exists() and len(read_sidecar(root)["episodes"]) >= at_least:
            return
        if proc.poll() is not None:
            raise AssertionError(f"demos exited early: {proc.stderr.read()[-2000:]}")
        time.sleep(0.2)
    raise AssertionError("no commit in time")


@pytest.mark.slow
def test_sigterm_commits_complete_episodes_and_the_same_command_resumes(tmp_path):
    root = tmp_path / "term"
    proc = _start(root, 40, commit_every=1)
    _wait_for_episodes(root, 2, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "run the same command again to resume" in err
    k = len(read_sidecar(root)["episodes"])
    assert 2 <= k < 40
    assert load(root).num_episodes == k  # loads right after the interruption
    assert not (tmp_path / ".term.staging").exists()
    run(DemosConfig(root=str(root), episodes=k + 3, progress=False, commit_every=1))
    side = read_sidecar(root)
    assert [e["slot"] for e in side["episodes"]] == list(range(k + 3))
    assert check_dataset(root)[0] == []


@pytest.mark.slow
def test_commits_come_after_commit_every_episodes_or_commit_seconds(tmp_path, monkeypatch):
    """A commit after `commit_every` episodes or `commit_seconds` of recording, whichever comes first."""
    import types

    from vitreo.datasets import store
    from vitreo.datasets.features import features_for

    # the store's clock, advanced by hand: a loaded machine's slow first write must not count as waiting
    now = [1000.0]
    monkeypatch.setattr(store, "time", types.SimpleNamespace(monotonic=lambda: now[0]))

    env = gym.make(ENV_ID)
    expert = make_expert(ENV_ID, env)
    eps = [record_episode(env, expert, i, i) for i in range(3)]
    feats = features_for(env, "state")
    by_count = DatasetStore(tmp_path / "count", "vitreo/count", 50, feats, ENV_ID, "x", "iorbis", commit_every=2)
    by_count.add(eps[0])
    assert not (tmp_path / "count").exists()  # nothing committed after 1 of 2
    by_count.add(eps[1])
    assert len(read_sidecar(tmp_path / "count")["episodes"]) == 2
    by_time = DatasetStore(tmp_path / "time", "vitreo/time", 50, feats, ENV_ID, "x", "iorbis", commit_every=100,
                           commit_seconds=0.5)
    now[0] += 0.2
    by_time.add(eps[0])
    assert not (tmp_path / "time").exists()  # 0.2 s: inside the 0.5 s
    now[0] += 0.4
    by_time.add(eps[1])  # 0.6 s since the writer opened: committed though 2 < 100
    assert len(read_sidecar(tmp_path / "time")["episodes"]) == 2
    now[0] += 0.4
    by_time.add(eps[2])  # 0.4 s since the commit: the clock restarted there
    assert len(read_sidecar(tmp_path / "time")["episodes"]) == 2
    by_time.close()
    assert load(tmp_path / "time").num_episodes == 3
    with pytest.raises(ValueError, match="--commit-seconds"):
        run(DemosConfig(root=str(tmp_path / "bad"), episodes=1, commit_seconds=-1, progress=False))


def test_sigkill_leaves_a_loadable_dataset_and_resumes(tmp_path):
    root = tmp_path / "kill"
    proc = _start(root, 40, commit_every=2)
    _wait_for_episodes(root, 2, proc)
    time.sleep(0.7)  # somewhere inside the next episodes, possibly mid-write
    proc.kill()
    proc.communicate(timeout=60)
    k = len(read_sidecar(root)["episodes"])
    ds = load(root)
    assert ds.num_episodes == k and len(ds.hf_dataset) == ds.num_frames
    s = run(DemosConfig(root=str(root), episodes=k + 2, progress=False))
    assert s["episodes"] == k + 2
    assert not (tmp_path / ".kill.staging").exists()
    side = read_sidecar(root)
    assert sorted(e["slot"] for e in side["episodes"]) == list(range(k + 2))
    assert [e["episode_index"] for e in side["episodes"]] == list(range(k + 2))
    assert check_dataset(root)[0] == []


@pytest.mark.slow
def test_ray_backend_on_a_local_instance(tmp_path, state_dataset):
    root = tmp_path / "ray"
    run(DemosConfig(root=str(root), episodes=4, workers=2, backend="ray", progress=False))
    a, b = read_sidecar(state_dataset)["episodes"], read_sidecar(root)["episodes"]
    assert [e["seed"] for e in a] == [e["seed"] for e in b]
    assert check_dataset(root)[0] == []


def test_dataset_check_reports_problems(tmp_path, pixels_dataset):
    bad = tmp_path / "bad"
    shutil.copytree(pixels_dataset, bad)
    info = json.loads((bad / "meta" / "info.json").read_text())
    info["total_frames"] += 3
    (bad / "meta" / "info.json").write_text(json.dumps(info))
    problems, _ = check_dataset(bad)
    assert any("total_frames" in p for p in problems)

    bad2 = tmp_path / "bad2"
    shutil.copytree(pixels_dataset, bad2)
    for mp4 in bad2.rglob("*.mp4"):
        mp4.write_bytes(mp4.read_bytes()[: len(mp4.read_bytes()) // 3])  # truncated video
    problems, _ = check_dataset(bad2)
    assert problems and any("video" in p or "load" in p for p in problems)

    r = subprocess.run([sys.executable, "-m", "vitreo.cli", "dataset", "check", str(bad)], capture_output=True,
                       text=True)
    assert r.returncode == 1 and "total_frames" in r.stderr
    r = subprocess.run([sys.executable, "-m", "vitreo.cli", "dataset", "check", str(tmp_path / "none")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no such dataset folder" in r.stderr  # a bad argument, not a damaged dataset


ROOT_ONLY = pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0,
                               reason="only root can take real-time priority (what SVT-AV1 does as root)")


@ROOT_ONLY
def test_kept_scheduling_gives_the_thread_its_policy_back():
    from vitreo.datasets.store import kept_scheduling

    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    with kept_scheduling():
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before


@ROOT_ONLY
def test_writing_a_video_dataset_leaves_the_caller_at_its_priority(tmp_path):
    # SVT-AV1 raises the encoding thread to SCHED_FIFO 99 as root; the processes a run starts afterwards
    # (a rerun viewer, a browser) would inherit it and could starve the machine
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    run(DemosConfig(root=str(tmp_path / "px"), episodes=1, obs="pixels", image_size=32, progress=False))
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before


def test_state_episodes_skip_the_embedding_pass_and_print_no_hf_bars(tmp_path, capfd):
    """Issue #16: LeRobot's per-frame image-embedding map is skipped where no feature needs it (the data is
    what it would have written: the pass returns the table unchanged), and LeRobot's loading on resume
    does not bring back Hugging Face's per-episode progress bars."""
    import pyarrow.parquet as pq
    from datasets.features.features import Image
    from lerobot.datasets import dataset_writer

    root = tmp_path / "r"
    run(DemosConfig(root=str(root), episodes=3, obs="state", commit_every=1, progress=False))  # resumes twice
    err = capfd.readouterr().err
    assert "Map" not in err and "examples/s" not in err
    assert getattr(dataset_writer.embed_images, "_vitreo_skips_needless", False)
    tables = [pq.read_table(f) for f in sorted((root / "data").glob("*/*.parquet"))]
    assert all("observation.state" in t.column_names for t in tables)
    assert check_dataset(root)[0] == []
    assert len(LeRobotDataset("vitreo/reach", root=root, video_backend="pyav")) == sum(t.num_rows for t in tables)
    # where a feature does need embedding, LeRobot's own pass still runs
    import datasets

    ds = datasets.Dataset.from_dict({"x": [1, 2]})
    assert dataset_writer.embed_images(ds) is ds
    img = datasets.Dataset.from_dict({"im": [None]}, features=datasets.Features({"im": Image()}))
    assert dataset_writer.embed_images(img) is not img


def test_episode_tables_skip_the_content_hash_and_write_the_same_bytes(tmp_path, monkeypatch):
    """Issue #16: inside DatasetStore.add's save_episode a new Hugging Face dataset gets a random fingerprint
    (two identical tables, two fingerprints) rather than a content hash (outside: one); the parquet files
    written are byte for byte those written with the hash."""
    import contextlib

    import datasets

    from vitreo.datasets import store

    from datasets import arrow_dataset

    drawn = []
    random_fp = arrow_dataset.generate_random_fingerprint
    monkeypatch.setattr(arrow_dataset, "generate_random_fingerprint", lambda: drawn.append(1) or random_fp())
    run(DemosConfig(root=str(tmp_path / "a"), episodes=2, obs="state", progress=False))
    assert len(drawn) >= 2  # one episode table each, at least
    with store.unhashed_episode_tables():
        inside = {datasets.Dataset.from_dict({"x": [1, 2]})._fingerprint for _ in range(2)}
    outside = {datasets.Dataset.from_dict({"x": [1, 2]})._fingerprint for _ in range(2)}
    assert len(inside) == 2 and len(outside) == 1
    monkeypatch.setattr(store, "unhashed_episode_tables", contextlib.nullcontext)
    run(DemosConfig(root=str(tmp_path / "b"), episodes=2, obs="state", progress=False))
    files = {r: sorted((tmp_path / r / "data").glob("*/*.parquet")) for r in ("a", "b")}
    assert len(files["a"]) == len(files["b"]) > 0
    assert [f.read_bytes() for f in files["a"]] == [f.read_bytes() for f in files["b"]]
