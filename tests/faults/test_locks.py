"""`vitreo.locks.folder_lock` on its own: re-entrant in one process, refusing a live holder in another,
and telling a dead holder's record from one on another host."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from vitreo.locks import FolderLocked, folder_lock, holder_state, lock_paths, read_holder


def test_nested_lock_in_one_process_and_clean_release(tmp_path):
    folder = tmp_path / "out"
    with folder_lock(folder, "outer"):
        with folder_lock(folder, "inner"):  # e.g. quickstart's folder, then a library call locking it again
            assert read_holder(folder)["command"] == "outer"
        assert lock_paths(folder)[1].is_file()  # still held by the outer block
    assert not lock_paths(folder)[0].exists() and not lock_paths(folder)[1].exists()


def test_a_live_holder_in_another_process_is_named(tmp_path):
    folder = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom vitreo.locks import folder_lock\n"
                               f"with folder_lock({str(folder)!r}, 'vitreo demos'):\n"
                               "    print('held', flush=True); time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderLocked) as exc:
            with folder_lock(folder, "second"):
                pass
        msg = str(exc.value)
        assert str(folder) in msg and f"pid {holder.pid} on host {socket.gethostname()}" in msg
        assert "`vitreo demos`" in msg and "\n" not in msg
    finally:
        holder.kill()
        holder.wait()
    with folder_lock(folder, "third"):  # the kernel released the dead holder's lock
        pass


def test_records_of_dead_and_foreign_holders(tmp_path, capsys):
    folder = tmp_path / "out"
    folder.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    rec = {"pid": int(dead.stdout), "host": socket.gethostname(), "started": "x", "command": "vitreo train bc"}
    assert holder_state(rec) == "gone"
    assert holder_state(dict(rec, host="another-host")) == "unknown"
    lock_paths(folder)[1].write_text(json.dumps(dict(rec, host="another-host")))
    with folder_lock(folder, "next"):
        pass
    err = capsys.readouterr().err
    assert "taking over the write lock" in err and "another-host" in err and "cannot be checked" in err
    assert len(err.strip().splitlines()) == 1
