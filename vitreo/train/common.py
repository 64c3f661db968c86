"""What every training entry point shares: run folders, atomic checkpoints, RNG state, CSV logs."""

from __future__ import annotations

import csv
import os
import random
import shutil
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from vitreo import fileio
from vitreo.runs import LAST, CheckpointError, check_new_run_folder, latest_checkpoint  # noqa: F401  (the run-folder layout)

def prepare_run_dir(out: str | Path, resume: bool, config) -> Path:
    """Create ``out`` for a new run (refusing to overwrite one) or check it for ``--resume``."""
    out = Path(out)
    if resume:
        if not has_checkpoint(out):
            if not (out / "config.json").is_file():
                raise CheckpointError(f"--resume: {out} has no checkpoint to resume from (checkpoints/{LAST} missing)")
            # stopped before its first checkpoint: nothing to continue from, so it starts again from step 0
            print(f"--resume: {out} has no checkpoint yet; starting it from step 0", file=sys.stderr)
            write_json(out / "config.json", {"kind": type(config).__name__, **asdict(config)})
        return out
    check_new_run_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", {"kind": type(config).__name__, **asdict(config)})
    return out


def check_resumed_config(out: Path, saved: dict, cfg, keys: tuple[str, ...], older: dict | None = None) -> None:
    """``--resume``: a ``ValueError`` naming the first of ``keys`` whose value in the run's saved configuration
    (``saved``; a key it lacks, written before that option, counts as ``older[key]``) differs from ``cfg``'s."""
    older = older or {}
    for k in keys:
        was = saved.get(k, older.get(k))
        if was != getattr(cfg, k):
            raise ValueError(f"--resume: the run in {out} has {k} {was!r}, not {getattr(cfg, k)!r}")


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether the run has a latest checkpoint to resume from."""
    return (Path(run_dir) / "checkpoints" / LAST).is_file()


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


def load_latest_weights(out: Path, net: torch.nn.Module) -> dict:
    """``--resume``: load the latest checkpoint's ``model.safetensors`` into ``net`` and return its
    ``trainer.pt`` (optimizer, scheduler, generator, RNG and step); a clear error where either is unreadable."""
    ck = latest_checkpoint(out, ("model.safetensors", "bc_config.json", "trainer.pt"))
    try:
        from safetensors.torch import load_file

        net.load_state_dict(load_file(str(ck / "model.safetensors")))
        return torch.load(ck / "trainer.pt", weights_only=False)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"checkpoint {ck} is unreadable: {type(exc).__name__}: {exc}") from exc


def save_checkpoint(run_dir: Path, step: int, write) -> Path:
    """Write a checkpoint atomically: ``write(folder)`` fills a temporary folder, which is renamed into
    place, and only then does ``checkpoints/last`` point at it. A kill at any moment leaves the previous
    checkpoint as the latest one."""
    ck = Path(run_dir) / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:09d}"
    tmp = Path(tempfile.mkdtemp(dir=ck, prefix=f".{name}."))
    try:
        write(tmp)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)  # a half-written checkpoint (a full disk, say) is not kept
        if not isinstance(exc, Exception):
            raise
        last = (ck / LAST).read_text().strip() if (ck / LAST).is_file() else "none"
        # one error type whatever the writer (torch, safetensors, SB3) raised, naming what is kept
        raise OSError(f"could not write checkpoint {name} of {run_dir}: {' '.join(str(exc).split())}; the latest "
                      f"complete checkpoint is still {last}") from exc
    fileio.public_mode(tmp, directory=True)  # mkdtemp makes it owner-only
    final = ck / name
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    fileio.atomic_write(ck / LAST, name)
    return final


class CsvLog:
    """Append-only CSV log (``log.csv``) that survives resumes.

    ``keep_until``: the step the run continues from (its checkpoint's). Rows logged after it, by a run that
    was stopped before its next checkpoint, are dropped (the file is rewritten atomically), so a resumed run
    logs every step once. ``key``: the column that counts the steps (DAgger's log counts rounds)."""

    def __init__(self, path: Path, fields: list[str], keep_until: int | None = None, key: str = "step") -> None:
        self.path, self.fields, self.key = Path(path), fields, key
        if keep_until is not None and self.path.exists():
            self._truncate(keep_until)
        # a run killed right after creating the file may have left it empty (the header still buffered)
        new = not self.path.exists() or self.path.stat().st_size == 0
        if not new:
            self._upgrade_header()
        self.last_step = None if new else self._last_step()
        self._f = open(self.path, "w" if new else "a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=fields)
        if new:
            self._w.writeheader()
            self._f.flush()

    def _upgrade_header(self) -> None:
        """A log written with other columns (by an older version, resumed now) is rewritten with these (a
        column it lacks stays empty), so that appended rows line up with the header."""
        with open(self.path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames == self.fields:
                return
            rows = list(reader)
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        fileio.atomic_write(self.path, buf.getvalue())

    def _last_step(self):
        with open(self.path, newline="") as f:
            steps = [r.get("step") for r in csv.DictReader(f)]
        return steps[-1] if steps else None

    def _truncate(self, step: int) -> None:
        with open(self.path, newline="") as f:
            rows = list(csv.DictReader(f))
        keep = [r for r in rows if r.get(self.key) not in (None, "") and float(r[self.key]) <= step]
        if len(keep) == len(rows):
            return
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(keep)
        fileio.atomic_write(self.path, buf.getvalue())

    def write(self, **row) -> None:
        self._w.writerow({k: row.get(k, "") for k in self.fields})
        self._f.flush()
        self.last_step = str(row.get("step", ""))

    def close(self) -> None:
        self._f.close()


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity; the machine's count where that is unknown)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
