"""What every training entry point shares: run folders, atomic checkpoints, RNG state, CSV logs."""

from __future__ import annotations

import csv
import os
import random
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from vitreo import fileio
from vitreo.runs import LAST, CheckpointError, latest_checkpoint  # noqa: F401  (the run-folder layout)

def prepare_run_dir(out: str | Path, resume: bool, config) -> Path:
    """Create ``out`` for a new run (refusing to overwrite one) or check it for ``--resume``."""
    out = Path(out)
    if resume:
        if not (out / "checkpoints" / LAST).is_file():
            raise CheckpointError(f"--resume: {out} has no checkpoint to resume from (checkpoints/{LAST} missing)")
        return out
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", {"kind": type(config).__name__, **asdict(config)})
    return out


def write_json(path: Path, obj) -> None:
    fileio.write_json(path, obj, default=str)


def rng_state() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def save_checkpoint(run_dir: Path, step: int, write) -> Path:
    """Write a checkpoint atomically: ``write(folder)`` fills a temporary folder, which is renamed into
    place, and only then does ``checkpoints/last`` point at it. A kill at any moment leaves the previous
    checkpoint as the latest one."""
    ck = Path(run_dir) / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:09d}"
    tmp = Path(tempfile.mkdtemp(dir=ck, prefix=f".{name}."))
    write(tmp)
    fileio.public_mode(tmp, directory=True)  # mkdtemp makes it owner-only
    final = ck / name
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    fileio.atomic_write(ck / LAST, name)
    return final


class CsvLog:
    """Append-only CSV log (``log.csv``) that survives resumes."""

    def __init__(self, path: Path, fields: list[str]) -> None:
        self.path, self.fields = Path(path), fields
        new = not self.path.exists()
        self._f = open(self.path, "a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=fields)
        if new:
            self._w.writeheader()

    def write(self, **row) -> None:
        self._w.writerow({k: row.get(k, "") for k in self.fields})
        self._f.flush()

    def close(self) -> None:
        self._f.close()
