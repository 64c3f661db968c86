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
        raise CheckpointError(f"{run_dir}: checkpoints/{LAST} names {folder.name}, which does not exist")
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


def folder_kind(folder: str | Path) -> str | None:
    """What ``folder`` holds that a command writing its output there would damage: ``"a training run"``
    (``checkpoints/``, or a ``config.json`` with a training configuration's ``kind``; LeRobot runs:
    ``checkpoints/``), ``"a LeRobotDataset"`` (``meta/info.json``), or ``None``."""
    folder = Path(folder)
    if (folder / "meta" / "info.json").is_file():
        return "a LeRobotDataset"
    if (folder / "checkpoints").is_dir() or str(run_config(folder).get("kind", "")).endswith("Config"):
        return "a training run"
    return None


def enclosing_kind(path: str | Path, levels: int = 6) -> tuple[Path, str] | None:
    """The nearest folder above ``path`` (at most ``levels`` up) that :func:`folder_kind` names, with its kind;
    ``None`` where there is none."""
    for parent in list(Path(path).absolute().parents)[:levels]:
        kind = folder_kind(parent)
        if kind is not None:
            return parent, kind
    return None


def check_new_run_folder(out: str | Path) -> None:
    """A new training run's ``--out``: missing or empty, or left by a start that was refused before anything
    ran (its ``config.json`` alone, which the new run replaces). Otherwise a ``ValueError`` saying what is
    there: a run (use ``--resume``), a dataset, or other files."""
    out = Path(out)
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"--out {out}: a file is there, not a folder; choose another --out")
    names = sorted(p.name for p in out.iterdir())
    if not names:
        return
    kind = folder_kind(out)
    if names == ["config.json"] and kind == "a training run":
        return  # a refused start (e.g. an option the environment refused): nothing ran, nothing to keep
    if kind == "a training run":
        raise ValueError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if kind is not None:
        raise ValueError(f"--out {out} is {kind}, not a run folder; choose another --out")
    shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
    raise ValueError(f"--out {out} is not empty (it holds {shown}); a new run needs an empty or new folder")


PROVENANCE_PACKAGES = ("mujoco", "torch", "lerobot", "stable-baselines3", "gymnasium", "numpy")


def provenance() -> dict:
    """Where a result was computed: vitreo's git commit (``None`` outside a git checkout) and whether tracked
    files differed from it, the versions of the libraries that decide the figures, and the machine (its name,
    CPUs, processor model and the instruction set torch's kernels use). A
    benchmark that runs for hours across several invocations records it per cell, so a table assembled from
    cells run at different commits says so."""
    import os
    import platform
    import subprocess
    from importlib import metadata

    here = Path(__file__).resolve().parent
    commit, dirty = None, None
    try:
        git = ["git", "-C", str(here)]
        commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                                check=True).stdout.strip() or None
        status = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no", "--", "."],
                                capture_output=True, text=True, timeout=10, check=True).stdout
        dirty = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    versions = {}
    for name in PROVENANCE_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"commit": commit, "dirty": dirty, "versions": versions, "python": platform.python_version(),
            "host": platform.node(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "cpu": cpu_model(), "torch_cpu_capability": torch_cpu_capability()}


def cpu_model() -> str | None:
    """The processor's model name (Linux's /proc/cpuinfo; elsewhere what ``platform.processor()`` says)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() or None
    except OSError:
        pass
    return platform.processor() or None


def torch_cpu_capability() -> str | None:
    """The instruction set torch's CPU kernels use here (``"AVX512"``, ``"AVX2"``, ...; the environment variable
    ATEN_CPU_CAPABILITY lowers it). Recorded because learning runs can depend on it: the same DAgger run on
    the TUM reach, same code and seed, covered 296/338 grid targets with torch's AVX-512 kernels and 320/338
    with its AVX2 ones (README, "TUM joint-mode DAgger")."""
    try:
        import torch

        return str(torch.backends.cpu.get_cpu_capability())
    except (ImportError, AttributeError):
        return None
