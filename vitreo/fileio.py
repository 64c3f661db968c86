"""Writing vitreo's output files: atomically, with ordinary permissions, and as strict JSON.

- :func:`atomic_write` writes to a temporary file beside the target and renames it into place, so a
  reader (or a kill) never sees half a file. ``tempfile.mkstemp`` creates files readable by the owner
  only; the file gets the permissions the user's umask gives a new file (0644 under the usual 022).
- :func:`json_text` turns NaN and infinities (a mean over no episodes, a ratio over an empty set) into
  ``null``: JSON has no NaN, and strict parsers (JavaScript's ``JSON.parse``, many others) reject it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def public_mode(path: str | Path, directory: bool = False) -> None:
    """Give ``path`` the permissions of a newly created file (or folder) under the current umask."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
        public_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _finite(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def json_text(obj, default=None, indent: int = 2) -> str:
    """Strict JSON of ``obj``: NaN and infinities become ``null``; ``default`` converts other objects."""
    if default is not None:
        obj = json.loads(json.dumps(obj, default=default))  # convert numpy scalars, arrays, dataclasses
    return json.dumps(_finite(obj), indent=indent, allow_nan=False)


def write_json(path: str | Path, obj, default=None) -> Path:
    """:func:`atomic_write` of :func:`json_text`."""
    return atomic_write(path, json_text(obj, default=default))


def read_json(path: str | Path, shown: str | None = None):
    """The JSON document in ``path``, or a ``ValueError`` naming the file (as ``shown``, default the path) where
    it is not one (empty, truncated, not UTF-8): the decoder's own message names neither the file nor what was
    expected."""
    path = Path(path)
    name = shown or str(path)
    try:
        return json.loads(path.read_text())
    except UnicodeDecodeError as exc:
        raise ValueError(f"{name} is not a JSON file (not UTF-8 text: {exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{name} is not valid JSON ({'empty' if not exc.doc.strip() else exc}); it may have been "
                         "cut short or damaged") from None


@contextlib.contextmanager
def scratch_tempdir(prefix: str = "vitreo-tmp-"):
    """A private temporary folder that :mod:`tempfile` uses inside the block, removed with whatever was left
    in it when the block ends. (Not passed on as a child process's ``TMPDIR``: its longer path broke
    multiprocessing's sockets in lerobot-train, whose AF_UNIX paths are limited to 108 bytes.) For
    third-party code that leaves files behind: LeRobot's ``PreTrainedConfig.from_pretrained`` writes its
    parsed config to a ``NamedTemporaryFile(delete=False)`` on every load and never removes it (lerobot 0.6.1,
    ``configs/policies.py``; 550 such files gathered in /tmp here). Not for threads that use tempfile meanwhile."""
    folder = tempfile.mkdtemp(prefix=prefix)
    before = tempfile.tempdir
    tempfile.tempdir = folder
    try:
        yield folder
    finally:
        tempfile.tempdir = before
        shutil.rmtree(folder, ignore_errors=True)
