"""One writer per output folder: :func:`folder_lock`.

Every vitreo command that writes a folder (a dataset root, a run folder, an ``--out``) holds an exclusive
lock on it for as long as it writes::

    from vitreo.locks import folder_lock

    with folder_lock(root, "vitreo demos"):
        ...  # write into root

A second writer on the same folder fails at once with :class:`FolderLocked`, whose one-line message names
the folder and the holder (pid, host, start time, command). Readers take no lock and are never blocked.

How it works:

- The lock is an OS file lock (``flock``) from the ``filelock`` library on ``.<name>.lock`` *beside* the
  folder, not inside it (a dataset commit swaps the whole folder atomically, and LeRobot wants to create a
  run folder itself); it is removed again, with the side file, when the writer ends normally. The kernel drops the lock when its process ends, however it ends (SIGKILL, a
  crash), so a lock can never be held by a process that is gone.
- Who holds it is recorded in a side file, ``.<name>.lock.json`` (pid, host, boot id, the process's start
  time, the command), written atomically after the lock is taken and removed before it is released. A
  side file that is still there when the lock is free was left by a writer that did not finish — killed,
  crashed, or on a machine that has since rebooted. The next writer takes over and says so in one line on
  stderr (naming the dead holder and whether it is known to be gone: same host and its pid no longer runs,
  or runs a different process, or the machine rebooted), never silently.
- Re-entrant within one process: a nested ``folder_lock`` on a folder this process already holds is a
  no-op, so a command may lock a folder and call library functions that lock it again.

This module imports nothing else of vitreo but :mod:`vitreo.fileio`; any future writer (``vitreo train
dagger`` rounds into a dataset root, say) wraps its writing part in ``folder_lock(path, command)``.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

from filelock import FileLock, Timeout

from vitreo import fileio

_HELD: dict[Path, int] = {}  # folders this process holds -> nesting depth
_HELD_LOCK = threading.Lock()


class FolderLocked(RuntimeError):
    """Another live process holds the write lock of the folder."""


def lock_paths(folder: str | Path) -> tuple[Path, Path]:
    """The lock file and the holder's side file of ``folder`` (both beside it)."""
    folder = Path(folder).resolve()
    return folder.parent / f".{folder.name}.lock", folder.parent / f".{folder.name}.lock.json"


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _proc_stat(pid: int) -> tuple[str, int] | None:
    """State letter and start time (clock ticks since boot) of process ``pid`` (Linux), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        fields = stat[stat.rindex(")") + 2:].split()
        return fields[0], int(fields[19])
    except (OSError, ValueError, IndexError):
        return None


def _proc_start_ticks(pid: int) -> int | None:
    st = _proc_stat(pid)
    return st[1] if st else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # runs, under another account
        return True
    return True


def holder_record(command: str) -> dict:
    """What the side file says about this process."""
    return {"pid": os.getpid(), "host": socket.gethostname(), "boot_id": _boot_id(),
            "proc_start_ticks": _proc_start_ticks(os.getpid()),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": command}


def describe(rec: dict) -> str:
    """``pid 123 on host h, `vitreo demos`, since 2026-01-01T10:00:00+0000``."""
    return (f"pid {rec.get('pid', '?')} on host {rec.get('host', '?')}, `{rec.get('command') or '?'}`, "
            f"since {rec.get('started', '?')}")


def holder_state(rec: dict) -> str:
    """Whether the writer a side file names is ``'gone'``, ``'running'`` or ``'unknown'`` (another host)."""
    if rec.get("host") != socket.gethostname():
        return "unknown"
    if rec.get("boot_id") and _boot_id() and rec["boot_id"] != _boot_id():
        return "gone"  # the machine has rebooted since
    pid = rec.get("pid")
    if not isinstance(pid, int) or not _pid_alive(pid):
        return "gone"
    st = _proc_stat(pid)
    if st is not None and st[0] in ("Z", "X"):
        return "gone"  # exited, not yet reaped by its parent
    ticks = rec.get("proc_start_ticks")
    if st is not None and ticks is not None and st[1] != ticks:
        return "gone"  # the pid was reused by another process
    return "running"


def read_holder(folder: str | Path) -> dict | None:
    """The side file of ``folder``'s lock, or None (no writer recorded, or an unreadable record)."""
    info = lock_paths(folder)[1]
    try:
        rec = json.loads(info.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


@contextlib.contextmanager
def folder_lock(folder: str | Path, command: str = "vitreo"):
    """Hold the exclusive write lock of ``folder`` for the block (see the module docstring).

    Raises :class:`FolderLocked` at once when another live process holds it; creates the folder's parent
    (an unwritable location is an ``OSError`` here, before any work)."""
    folder = Path(folder).resolve()
    with _HELD_LOCK:
        if folder in _HELD:
            _HELD[folder] += 1
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield folder
        finally:
            with _HELD_LOCK:
                _HELD[folder] -= 1
        return
    lock_file, info = lock_paths(folder)
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        os.close(os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644))  # filelock would report this as "held"
    except FileExistsError:
        raise NotADirectoryError(f"cannot write {folder}: a file is in the way of its folder {folder.parent}") \
            from None
    except OSError as exc:
        raise OSError(f"cannot write {folder}: {exc.strerror or exc} (creating {exc.filename or lock_file})") \
            from None
    lock = FileLock(lock_file, timeout=0, thread_local=False)
    try:
        lock.acquire(blocking=False)
    except Timeout:
        rec = None
        for _ in range(20):  # the holder writes its record right after taking the lock
            rec = read_holder(folder)
            if rec is not None:
                break
            time.sleep(0.05)
        who = describe(rec) if rec else "a process that has not recorded itself yet"
        raise FolderLocked(f"{folder} is being written by another process ({who}); wait for it to finish, "
                           "stop it, or choose another folder") from None
    try:
        old = read_holder(folder)
        if old is not None and old.get("pid") != os.getpid():
            state = holder_state(old)
            why = {"gone": "which is gone (killed, crashed or the machine rebooted)",
                   "running": "whose pid runs but no longer holds the lock (a reused pid?)",
                   "unknown": "on another host, which cannot be checked from here; its lock was free"}[state]
            print(f"vitreo: warning: taking over the write lock of {folder} from {describe(old)}, {why}; "
                  "what it committed is kept and resumed from (episodes, checkpoints, finished cells); what it "
                  "had not committed is done again", file=sys.stderr, flush=True)
        fileio.write_json(info, holder_record(command))
        with _HELD_LOCK:
            _HELD[folder] = 1
        try:
            yield folder
        finally:
            with _HELD_LOCK:
                _HELD.pop(folder, None)
            rec = read_holder(folder)
            if rec is not None and rec.get("pid") == os.getpid():
                info.unlink(missing_ok=True)
            # unlinked while still held, so no other process can hold the old file's lock at the same time
            # as one on a new file (filelock re-checks that its file is still linked after locking)
            lock_file.unlink(missing_ok=True)
    finally:
        lock.release()
