"""Two writers on one folder: the second is refused at once, naming the folder and the holder, whichever
starts first (the first is paused with SIGSTOP while it holds the lock, so that the second cannot miss it); a writer that was killed leaves a lock the next one takes over, saying so; and `vitreo
dataset check` reports an episode recorded twice (what two unlocked writers used to leave)."""

from __future__ import annotations

import json
import signal

from faultkit import lines, start, wait_for

from vitreo.datasets.check import check_dataset
from vitreo.datasets.store import read_sidecar
from vitreo.locks import lock_paths, read_holder


def _holder_is(folder, pid: int):
    return lambda: (read_holder(folder) or {}).get("pid") == pid


def _refused(child, folder, holder_pid: int) -> None:
    rc = child.wait(timeout=120)
    err = lines(child.stderr)
    assert rc == 2, (rc, child.stderr[-2000:])
    assert len(err) == 1 and "Traceback" not in child.stderr, child.stderr[-2000:]
    assert str(folder) in err[0] and f"pid {holder_pid} " in err[0] and "being written" in err[0], err[0]


def _seeds(root) -> list[int]:
    return sorted(e["seed"] for e in read_sidecar(root)["episodes"])


def test_two_demos_on_one_root_in_either_order(launcher, tmp_path):
    root = tmp_path / "ds"
    three = ["demos", "--episodes", "3", "--root", str(root), "--seed", "3", "--commit-every", "1"]
    five = ["demos", "--episodes", "5", "--root", str(root), "--seed", "3", "--commit-every", "1"]
    # 1. the 3-episode command first (a real `vitreo` process, started as a user would), the 5 second
    first = start(three)
    wait_for(_holder_is(root, first.pid), 120, "the first writer's lock", alive=lambda: first.poll() is None)
    first.send_signal(signal.SIGSTOP)  # paused while it holds the lock, so the test does not race it
    _refused(launcher.run(five), root, first.pid)
    first.send_signal(signal.SIGCONT)
    out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err[-3000:]
    assert "Traceback" not in err and err.count("torchcodec") <= 1, err[-3000:]  # FFmpeg noise: one line at most
    assert _seeds(root) == [3, 4, 5]
    # 2. the 5-episode command first (it resumes to 5), the 3 second
    second = launcher.run(five)
    wait_for(_holder_is(root, second.pid), 120, "the second writer's lock", alive=second.alive)
    second.signal(signal.SIGSTOP)
    _refused(launcher.run(three), root, second.pid)
    second.signal(signal.SIGCONT)
    assert second.wait(timeout=300) == 0, second.stderr[-3000:]
    assert _seeds(root) == [3, 4, 5, 6, 7]  # each seed once: nothing recorded twice
    problems, _ = check_dataset(root, decode_videos=False)
    assert problems == []
    assert not lock_paths(root)[0].exists() and not lock_paths(root)[1].exists()


def test_two_trainings_on_one_run_folder_and_two_evals_on_one_out(fault_ds, launcher, tmp_path):
    run = tmp_path / "bc"
    train = ["train", "bc", "--dataset", str(fault_ds), "--out", str(run), "--steps", "1000"]
    a = launcher.run(train)
    # paused once it trains: while it loads the dataset it holds Hugging Face datasets' cache lock, which
    # every reader of the dataset (the second command's check of it, too) waits for
    wait_for(lambda: _holder_is(run, a.pid)() and (run / "log.csv").is_file(), 120, "the training", alive=a.alive)
    a.signal(signal.SIGSTOP)
    _refused(launcher.run(train), run, a.pid)
    _refused(launcher.run(train + ["--resume"]), run, a.pid)  # a retried job resuming a run that still runs
    a.signal(signal.SIGCONT)
    out = tmp_path / "eval"
    ev = ["eval", "--episodes", "3", "--out", str(out)]
    e = launcher.run(ev)
    wait_for(_holder_is(out, e.pid), 120, "the evaluation's lock", alive=e.alive)
    e.signal(signal.SIGSTOP)
    _refused(launcher.run(["eval", "--episodes", "1", "--out", str(out)]), out, e.pid)
    e.signal(signal.SIGCONT)
    assert e.wait(timeout=300) == 0, e.stderr[-3000:]
    assert json.loads((out / "metrics.json").read_text())["episodes"] == 3  # the first writer's outputs
    assert a.wait(timeout=300) == 0, a.stderr[-3000:]
    steps = [ln.split(",")[0] for ln in (run / "log.csv").read_text().splitlines()[1:]]
    assert steps == [str(100 * i) for i in range(1, 11)]


def test_a_killed_writers_lock_is_taken_over_with_a_warning(launcher, tmp_path):
    root = tmp_path / "ds"
    argv = ["demos", "--episodes", "4", "--root", str(root), "--seed", "11", "--commit-every", "1"]
    a = launcher.run(argv)
    wait_for(lambda: len(read_sidecar(root).get("episodes", [])) >= 1, 120, "a first commit", alive=a.alive)
    a.signal(signal.SIGKILL)
    assert a.wait(timeout=60) == -signal.SIGKILL
    assert (read_holder(root) or {}).get("pid") == a.pid  # the dead writer's record is still there
    b = launcher.run(argv)
    assert b.wait(timeout=300) == 0, b.stderr[-3000:]
    warn = [ln for ln in lines(b.stderr) if "taking over the write lock" in ln]
    assert len(warn) == 1 and f"pid {a.pid} " in warn[0] and "gone" in warn[0], b.stderr[-3000:]
    assert _seeds(root) == [11, 12, 13, 14]
    assert check_dataset(root, decode_videos=False)[0] == []


def test_dataset_check_reports_an_episode_recorded_twice(tmp_path):
    import vitreo.envs as venvs
    from vitreo.datasets.features import features_for
    from vitreo.datasets.rollout import record_episode
    from vitreo.datasets.store import DatasetStore
    from vitreo.policies import make_expert

    env_id = "vitreo/RetinalReach-iORBIS-v0"
    env = venvs.make(env_id)
    base = env.unwrapped
    store = DatasetStore(tmp_path / "ds", "vitreo/ds", fps=base.metadata["render_fps"],
                         features=features_for(env, "state"), env_id=env_id, model_hash=base.model_hash(),
                         robot_type=base.robot)
    ep = record_episode(env, make_expert(env_id, env), 3, 0)
    store.add(ep)
    store.add(ep)  # the same seed into the same slot: what two unlocked writers left behind
    store.commit()
    env.close()
    problems, _ = check_dataset(tmp_path / "ds")
    assert any("slot 0" in p and "recorded 2 times" in p for p in problems), problems
    assert any("seed 3" in p and "recorded 2 times" in p for p in problems), problems
