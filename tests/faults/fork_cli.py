"""A warm launcher of ``vitreo`` command lines: each runs in a process of its own, forked from one that
has already imported vitreo's dependencies (torch, LeRobot, MuJoCo, stable-baselines3), so a command
starts in a fraction of a second instead of paying those imports each time.

``python fork_cli.py`` reads one JSON request per line on stdin, ``{"argv": [...], "cwd": DIR, "out": FILE,
"err": FILE, "rc": FILE}``, forks a child that runs ``vitreo.cli.main(argv)`` with file descriptors 0, 1
and 2 on /dev/null, ``out`` and ``err`` (so output of C libraries and the logging module counts too), and
answers ``{"pid": PID}``. As the console script does (``sys.exit(main())``), an uncaught exception prints
its traceback and exits 1. When a child ends, its exit status (negative: killed by that signal) is
written to ``rc``. The caller may signal a child by its pid. EOF on stdin: wait for the children, exit.

The launcher itself never runs torch or MuJoCo work, so no thread pool is live when it forks.
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import traceback


def _child(req: dict) -> None:  # pragma: no cover - runs in the forked child
    rc = 99
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        os.chdir(req.get("cwd") or os.getcwd())
        null = os.open(os.devnull, os.O_RDONLY)
        fo = os.open(req["out"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        fe = os.open(req["err"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(null, 0)
        os.dup2(fo, 1)
        os.dup2(fe, 2)
        sys.stdin = open(0, closefd=False)
        sys.stdout = open(1, "w", closefd=False, buffering=1)
        sys.stderr = open(2, "w", closefd=False, buffering=1)
        from vitreo.cli import main

        try:
            rc = main(req["argv"])
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except BaseException:  # noqa: BLE001 - what the interpreter prints for an uncaught exception
            traceback.print_exc()
            rc = 1
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(int(rc or 0))


def _reap(children: dict[int, str], block: bool = False) -> None:
    while children:
        try:
            pid, status = os.waitpid(-1, 0 if block else os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        path = children.pop(pid, None)
        if path:
            tmp = path + ".tmp"
            with open(tmp, "w") as f:
                f.write(str(os.waitstatus_to_exitcode(status)))
            os.replace(tmp, path)


def main() -> None:
    import vitreo.cli  # noqa: F401  and what the commands import lazily:
    import lerobot.datasets.lerobot_dataset  # noqa: F401
    import stable_baselines3  # noqa: F401
    import vitreo.datasets.demos  # noqa: F401
    import vitreo.eval.run  # noqa: F401
    import vitreo.train.bc  # noqa: F401
    import vitreo.train.sb3  # noqa: F401

    children: dict[int, str] = {}
    sys.stdout.write(json.dumps({"ready": os.getpid()}) + "\n")
    sys.stdout.flush()
    buf = b""
    while True:
        ready, _, _ = select.select([0], [], [], 0.02)
        _reap(children)
        if not ready:
            continue
        chunk = os.read(0, 65536)
        if not chunk:
            break
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            if not line.strip():
                continue
            req = json.loads(line)
            sys.stdout.flush()
            pid = os.fork()
            if pid == 0:
                _child(req)
            children[pid] = req["rc"]
            sys.stdout.write(json.dumps({"pid": pid}) + "\n")
            sys.stdout.flush()
    _reap(children, block=True)


if __name__ == "__main__":
    main()
