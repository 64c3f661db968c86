"""The layout of a ``vitreo train`` run folder, as its readers see it (a leaf: only ``vitreo.fileio``
below it): ``config.json`` (the run's configuration, with ``kind``), ``checkpoints/step-NNNNNNNNN/`` and
``checkpoints/last`` naming the newest complete one. Training (``vitreo.train``) writes them; policies
(``vitreo.policies``) and evaluation read them."""

from __future__ import annotations

import json
from pathlib import Path

LAST = "last"  # text file in checkpoints/ naming the newest complete checkpoint folder


class CheckpointError(ValueError):
    """A checkpoint that is missing, incomplete or unreadable."""


def latest_checkpoint(run_dir: str | Path, required: tuple[str, ...] = ()) -> Path:
    """The newest complete checkpoint folder of a run, or a clear :class:`CheckpointError`."""
    run_dir = Path(run_dir)
    ck = run_dir / "checkpoints"
    last = ck / LAST
    if not run_dir.exists():
        raise CheckpointError(f"{run_dir} does not exist")
    if not last.is_file():
        raise CheckpointError(f"{run_dir} has no checkpoint (checkpoints/{LAST} is missing)")
    folder = ck / last.read_text().strip()
    if not folder.is_dir():
        raise CheckpointError(f"checkpoints/{LAST} names {folder.name}, which does not exist")
    for f in required:
        if not (folder / f).is_file():
            raise CheckpointError(f"checkpoint {folder} is incomplete: {f} is missing")
    return folder


def run_config(run_dir: str | Path) -> dict:
    """The run's ``config.json`` (``{}`` where there is none or it is not JSON)."""
    p = Path(run_dir) / "config.json"
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return {}
