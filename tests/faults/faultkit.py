"""Helpers of the fault-injection suite: run ``vitreo`` as real processes and wait on what they write."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VITREO = str(Path(sys.executable).with_name("vitreo"))
# one torch thread: on a machine whose cores are shared, two threads meeting at OpenMP barriers ran BC
# ~15x slower here than one (measured: 600 steps in 80 s instead of ~3 s while other jobs ran)
ENV = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1",
           OMP_NUM_THREADS="1")


def start(args: list[str], **kw) -> subprocess.Popen:
    """``vitreo ARGS`` started from scratch, as a user would (stdout/stderr captured)."""
    return subprocess.Popen([VITREO, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            **kw)


def wait_for(pred, timeout: float, what: str, alive=None, poll: float = 0.05) -> None:
    """Wait until ``pred()``; fail after ``timeout`` s, or at once when ``alive()`` says the writer ended."""
    t0 = time.monotonic()
    while not pred():
        if alive is not None and not alive():
            raise AssertionError(f"the process ended before {what}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def lines(text: str) -> list[str]:
    """The non-empty lines of ``text``, with tqdm's carriage-return redraws taken as line breaks."""
    return [ln for ln in text.replace("\r", "\n").splitlines() if ln.strip()]


class Child:
    """A ``vitreo`` command started by :class:`Launcher`."""

    def __init__(self, pid: int, argv: list[str], out: Path, err: Path, rc: Path) -> None:
        self.pid, self.argv, self._out, self._err, self._rc = pid, argv, out, err, rc

    def poll(self) -> int | None:
        return int(self._rc.read_text()) if self._rc.is_file() else None

    def alive(self) -> bool:
        return self.poll() is None

    def wait(self, timeout: float = 300) -> int:
        wait_for(lambda: self.poll() is not None, timeout, f"vitreo {' '.join(self.argv)} to end")
        return self.poll()

    def signal(self, sig: int) -> None:
        try:
            os.kill(self.pid, sig)
        except ProcessLookupError:
            pass

    @property
    def stdout(self) -> str:
        return self._out.read_text() if self._out.is_file() else ""

    @property
    def stderr(self) -> str:
        return self._err.read_text() if self._err.is_file() else ""


class Launcher:
    """``fork_cli.py`` running: ``run(argv)`` starts a command in a process of its own in ~0.1 s."""

    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="vitreo-faults-"))
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("fork_cli.py"))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV)
        hello = json.loads(self.proc.stdout.readline())
        assert "ready" in hello, hello
        self._n = itertools.count()
        self.children: list[Child] = []

    def run(self, argv: list[str], cwd: str | Path | None = None) -> Child:
        i = next(self._n)
        out, err, rc = self.dir / f"{i}.out", self.dir / f"{i}.err", self.dir / f"{i}.rc"
        req = {"argv": [str(a) for a in argv], "cwd": str(cwd or os.getcwd()), "out": str(out), "err": str(err),
               "rc": str(rc)}
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        pid = json.loads(self.proc.stdout.readline())["pid"]
        self.children.append(Child(pid, req["argv"], out, err, rc))
        return self.children[-1]

    def close(self) -> None:
        for c in self.children:  # a test that failed half-way may leave one running
            if c.alive():
                c.signal(9)
        self.proc.stdin.close()
        self.proc.wait(timeout=120)
        shutil.rmtree(self.dir, ignore_errors=True)  # the children's captured output (read by the tests by now)
