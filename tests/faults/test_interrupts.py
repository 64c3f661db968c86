"""SIGTERM and SIGKILL at seeded random moments of ``vitreo train bc``, ``vitreo train ppo`` and ``vitreo
train dagger``; each time ``--resume`` continues, and in the end the log holds every row of an uninterrupted
run exactly once (and BC's and DAgger's weights are the uninterrupted run's).

The kill points are placed by the child's own progress bar (a training step, or a DAgger round's episode),
not by wall-clock time alone: on a loaded machine a run's duration varies by a factor of two or more, and a
kill timed from another run's duration may land after the run has finished."""

from __future__ import annotations

import csv
import math
import random
import re
import signal
import time

import pytest

from vitreo.locks import lock_paths
from vitreo.train.common import latest_checkpoint

SIGNALS = [signal.SIGTERM, signal.SIGKILL, signal.SIGTERM, signal.SIGKILL]


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _progress(child) -> int:
    """The step the child's progress bar last showed (0 before training starts)."""
    found = re.findall(r"(\d+)/\d+ \[", child.stderr)
    return int(found[-1]) if found else 0


def _reference(algo: str, ds, out) -> list[dict]:
    """The uninterrupted run, in this process, with one torch thread as the launched runs have."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _reference_run(algo, ds, out)
    finally:
        torch.set_num_threads(threads)


def _reference_run(algo: str, ds, out) -> list[dict]:
    if algo == "bc":
        from vitreo.train.bc import BCConfig, train

        train(BCConfig(dataset=str(ds), out=str(out), steps=600, save_every=150, progress=False))
    else:
        from vitreo.train.sb3 import SB3Config, train

        train(SB3Config(algo="ppo", out=str(out), steps=4096, save_every=1024, progress=False))
    return _rows(out / "log.csv")


@pytest.mark.parametrize("algo", ["bc", "ppo"])
def test_killed_runs_resume_without_duplicated_or_missing_rows(algo, fault_ds, launcher, tmp_path):
    t0 = time.monotonic()
    ref = _reference(algo, fault_ds, tmp_path / "reference")
    print(f"{algo} reference run {time.monotonic() - t0:.1f} s")
    out = tmp_path / "run"
    if algo == "bc":
        argv = ["train", "bc", "--dataset", fault_ds, "--out", out, "--steps", "600", "--save-every", "150"]
        total = 600
    else:
        argv = ["train", "ppo", "--out", out, "--steps", "4096", "--save-every", "1024"]
        total = 4096
    rng = random.Random(f"faults-{algo}")  # seeded kill points
    story = []
    t_start = time.monotonic()
    for sig in SIGNALS:
        resume = ["--resume"] if (out / "config.json").is_file() else []
        stale = lock_paths(out)[1].is_file()
        # a kill point: during start-up (a seeded delay after the start), or once training has passed a
        # seeded step (its progress bar says where it is; wall-clock times mean little on a loaded machine)
        target = int(rng.uniform(-0.25, 0.95) * total)
        delay = rng.uniform(0.05, 0.6)
        child = launcher.run(argv + resume)
        t0 = time.monotonic()
        story.append(f"[{time.monotonic() - t_start:.1f} s]")
        while child.alive() and (time.monotonic() - t0 < delay if target < 0 else _progress(child) < target):
            time.sleep(0.01)
        if not child.alive():
            story.append(f"finished before its {sig.name}")
        else:
            child.signal(sig)
            rc = child.wait(timeout=60)
            assert rc == -sig, (rc, child.stderr[-2000:])
            at = latest_checkpoint(out).name if (out / "checkpoints" / "last").is_file() else "no checkpoint"
            where = f"{delay:.2f} s after start" if target < 0 else f"step {_progress(child)}"
            story.append(f"{sig.name} at {where} (latest: {at})")
        if stale and resume and (_progress(child) > 0 or child.poll() == 0):
            # it got past the lock, and the killed run's lock record was there: the takeover is said
            assert "taking over the write lock" in child.stderr, child.stderr[-2000:]
    child = launcher.run(argv + ["--resume"])
    rc = child.wait(timeout=120)
    print(f"{algo}: " + "; ".join(story))
    assert rc == 0, child.stderr[-3000:]
    rows = _rows(out / "log.csv")
    steps = [r["step"] for r in rows]
    assert steps == [r["step"] for r in ref], (steps, [r["step"] for r in ref])
    if algo == "bc":  # a resumed BC run is bit-identical to an uninterrupted one
        for got, want in zip(rows, ref):
            assert math.isclose(float(got["loss"]), float(want["loss"]), rel_tol=1e-6), (got, want)
            assert math.isclose(float(got["lr"]), float(want["lr"]), rel_tol=1e-9, abs_tol=1e-15), (got, want)
    assert latest_checkpoint(out).name == latest_checkpoint(tmp_path / "reference").name
    assert not lock_paths(out)[1].exists(), "the finished run left its lock record"


def _dagger_stage(child) -> tuple[int, int]:
    """The (round, episode) DAgger's progress bar last showed ((-1, 0) before the first episode)."""
    found = re.findall(r"episode=(\d+)/\d+, round=(\d+)", child.stderr)
    return (int(found[-1][1]), int(found[-1][0])) if found else (-1, 0)


def test_killed_dagger_resumes_to_the_uninterrupted_result(launcher, tmp_path):
    """SIGTERM and SIGKILL at seeded moments of ``vitreo train dagger`` (whatever it is doing: expert
    rollouts, a round's BC, relabelling, writing a round's dataset); ``--resume`` finishes every round once
    and ends with the weights of an uninterrupted run."""
    import torch

    from vitreo.policies.bc import load_bc
    from vitreo.train.config import DAggerConfig
    from vitreo.train.dagger import train

    small = {"rounds": 2, "initial_episodes": 2, "episodes_per_round": 2, "bc_steps": 40, "eval_episodes": 1,
             "coverage_spacing_deg": 0.0}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        t0 = time.monotonic()
        train(DAggerConfig(out=str(tmp_path / "reference"), progress=False, **small))
        took = time.monotonic() - t0
    finally:
        torch.set_num_threads(threads)
    def argv(out):
        return ["train", "dagger", "--out", out, "--steps", str(small["bc_steps"])] + [
            f"--{k.replace('_', '-')}={v}" for k, v in small.items() if k != "bc_steps"]

    out = tmp_path / "run"
    argv = argv(out)
    # kill points: one during start-up (a seeded delay after the start), the others a seeded delay after
    # the progress bar first shows a seeded (round, episode) -- so they fall in the expert rollouts, a
    # round's BC, the relabelling or the writing of a round's dataset. Sorted, so each resumed run is
    # killed further on; none is placed in the last round's last episode, which ends the run.
    per_round = [small["initial_episodes"]] + [small["episodes_per_round"]] * small["rounds"]
    stages = [(r, e) for r, n in enumerate(per_round) for e in range(1, n + 1)][:-1]
    rng = random.Random("faults-dagger")
    targets = [None] + sorted(rng.sample(stages, len(SIGNALS) - 1))
    story = []
    for sig, target in zip(SIGNALS, targets):
        resume = ["--resume"] if (out / "config.json").is_file() else []
        child = launcher.run(argv + resume)
        delay = rng.uniform(0.05, 0.6) if target is None else rng.uniform(0.0, 1.5)
        while child.alive() and target is not None and _dagger_stage(child) < target:
            time.sleep(0.01)
        t0 = time.monotonic()
        while child.alive() and time.monotonic() - t0 < delay:
            time.sleep(0.01)
        where = "start" if target is None else "round %d episode %d" % target
        if child.alive():
            child.signal(sig)
            assert child.wait(timeout=60) == -sig, child.stderr[-2000:]
            story.append(f"{sig.name} {delay:.2f} s after {where} (at {_dagger_stage(child)})")
        else:
            story.append(f"finished before its {sig.name} ({delay:.2f} s after {where})")
    child = launcher.run(argv + ["--resume"])
    rc = child.wait(timeout=300)
    print("dagger (the uninterrupted run %.1f s): " % took + "; ".join(story))
    assert rc == 0, child.stderr[-3000:]
    assert sum(not s.startswith("finished") for s in story) >= 2, story  # the kills hit running work
    assert [int(r["round"]) for r in _rows(out / "log.csv")] == [0, 1, 2]
    # every round's figures as the uninterrupted run logged them, a round collected before a kill included
    keys = ("episodes", "frames", "rollout_success", "eval_success", "eval_coverage")
    assert [{k: r[k] for k in keys} for r in _rows(out / "log.csv")] == \
        [{k: r[k] for k in keys} for r in _rows(tmp_path / "reference" / "log.csv")]
    want = load_bc(latest_checkpoint(tmp_path / "reference")).state_dict()
    got = load_bc(latest_checkpoint(out)).state_dict()
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=0)
    assert not lock_paths(out)[1].exists(), "the finished run left its lock record"


def test_ctrl_c_mid_training_is_one_line_and_the_run_resumes(fault_ds, launcher, tmp_path):
    """SIGINT (Ctrl-C) while `vitreo train bc` trains: exit status 130 and one line naming the interruption,
    no traceback; --resume then finishes the run."""
    out = tmp_path / "run"
    argv = ["train", "bc", "--dataset", fault_ds, "--out", out, "--steps", "800", "--save-every", "100"]
    child = launcher.run(argv)
    t0 = time.monotonic()
    while child.alive() and _progress(child) < 150 and time.monotonic() - t0 < 120:
        time.sleep(0.01)
    assert child.alive(), child.stderr[-2000:]
    child.signal(signal.SIGINT)
    rc = child.wait(timeout=60)
    err = child.stderr
    assert rc == 130, (rc, err[-2000:])
    assert "Traceback" not in err and "vitreo train: interrupted" in err.strip().splitlines()[-1], err[-2000:]
    assert (out / "checkpoints" / "last").is_file()
    child = launcher.run(argv + ["--resume"])
    assert child.wait(timeout=300) == 0, child.stderr[-2000:]
    assert latest_checkpoint(out).name == "step-000000800"
