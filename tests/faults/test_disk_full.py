"""The disk filling up during `vitreo demos` and during a checkpoint write (on a small tmpfs): a one-line
error, the last committed dataset / checkpoint still loads, and the same command resumes once space is
freed."""

from __future__ import annotations

import errno
import os
import subprocess

import pytest
from faultkit import lines, wait_for

from vitreo.datasets.check import check_dataset
from vitreo.datasets.store import read_sidecar
from vitreo.train.common import latest_checkpoint


@pytest.fixture
def small_disk(tmp_path):
    """A 32 MiB tmpfs (needs root, or a user namespace that may mount)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root here")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(disk) -> None:
    """Write a file until the filesystem is full (ENOSPC), down to the last 4 KiB block."""
    with open(disk / "filler", "wb", buffering=0) as f:
        for size in (1 << 20, 1 << 16, 1 << 12):
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc


def _disk_full_error(child) -> str:
    rc = child.wait(timeout=300)
    err = lines(child.stderr)
    assert rc == 2, (rc, child.stderr[-3000:])
    assert "Traceback" not in child.stderr, child.stderr[-3000:]
    assert "No space left on device" in err[-1] and err[-1].startswith("vitreo "), err[-3:]
    assert not [ln for ln in err[:-1] if "error" in ln.lower()], err  # the one error line is the last line
    return err[-1]


def test_disk_full_during_demos_keeps_the_committed_dataset_and_resumes(small_disk, launcher):
    root = small_disk / "ds"
    argv = ["demos", "--episodes", "8", "--root", str(root), "--seed", "0", "--commit-every", "1"]
    a = launcher.run(argv)
    wait_for(lambda: len(read_sidecar(root).get("episodes", [])) >= 2, 180, "two commits", alive=a.alive)
    fill(small_disk)
    print(_disk_full_error(a))
    side = read_sidecar(root)
    n = len(side["episodes"])
    assert 2 <= n < 8
    assert check_dataset(root, decode_videos=False)[0] == []  # the last commit loads and is consistent
    (small_disk / "filler").unlink()
    b = launcher.run(argv)
    assert b.wait(timeout=300) == 0, b.stderr[-3000:]
    slots = sorted(e["slot"] for e in read_sidecar(root)["episodes"])
    assert slots == list(range(8))  # resumed: every slot once, the committed ones kept
    assert [e["seed"] for e in read_sidecar(root)["episodes"][:n]] == [e["seed"] for e in side["episodes"]]
    assert check_dataset(root, decode_videos=False)[0] == []


def test_disk_full_during_a_checkpoint_keeps_the_last_one_and_resumes(small_disk, fault_ds, launcher):
    from vitreo.policies import load_policy

    run = small_disk / "bc"
    argv = ["train", "bc", "--dataset", str(fault_ds), "--out", str(run), "--steps", "900", "--save-every", "300"]
    a = launcher.run(argv)
    wait_for(lambda: (run / "checkpoints" / "step-000000300").is_dir(), 180, "a first checkpoint", alive=a.alive)
    fill(small_disk)
    print(_disk_full_error(a))
    kept = latest_checkpoint(run)
    assert kept.name != "step-000000900"
    load_policy(str(run))  # the last complete checkpoint loads
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")], "half-written checkpoint"
    (small_disk / "filler").unlink()
    b = launcher.run(argv + ["--resume"])
    assert b.wait(timeout=300) == 0, b.stderr[-3000:]
    assert latest_checkpoint(run).name == "step-000000900"
    steps = [ln.split(",")[0] for ln in (run / "log.csv").read_text().splitlines()[1:]]
    assert steps == [str(100 * i) for i in range(1, 10)]  # no row twice, none missing
