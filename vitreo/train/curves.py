"""Learning curves of DAgger runs: success and coverage of each round's policy against the expert labels.

Every ``vitreo train dagger`` run writes ``learning_curve.png`` beside its ``log.csv`` after each round;
:func:`learning_curve_png` also draws several runs (seeds, settings) in one figure, as the README's curves.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path


def read_csv_numbers(path: Path) -> list[dict]:
    """The rows of a run's ``log.csv``, every entry as a float (an empty or non-numeric one as NaN)."""
    def num(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return math.nan

    with open(path, newline="") as f:
        return [{k: num(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _read_run_log(path: Path, column: str, kind: str) -> list[dict]:
    """The rows of a run's ``log.csv`` (``path``: the file or its run folder), checked to be a ``kind`` log
    by its ``column``."""
    path = Path(path)
    if path.is_dir():
        path = path / "log.csv"
    if not path.is_file():
        raise ValueError(f"{path} is missing: not a {kind} run folder")
    rows = read_csv_numbers(path)
    if rows and column not in rows[0]:
        raise ValueError(f"{path} is not a {kind} log (no {column!r} column)")
    return rows


def _save_png(fig, axes, out: Path, title: str, legend_loc: str) -> Path:
    """Legends on the panels that have lines, the title, then ``fig`` written to ``out`` atomically (a
    temporary file renamed into place) and closed."""
    import matplotlib.pyplot as plt

    for ax in axes:
        if ax.get_lines():
            ax.legend(fontsize=7, loc=legend_loc)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp")
    fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return out


def read_log(path: Path) -> list[dict]:
    """The rows of a DAgger ``log.csv`` (numbers as floats; an empty or missing entry is NaN)."""
    return _read_run_log(path, "frames", "DAgger")


def learning_curve_png(runs: dict[str, Path], out: Path, title: str = "") -> Path:
    """Draw ``eval_success`` and ``eval_coverage`` of each run's rounds against its expert labels (frames of
    the aggregate) into ``out`` (PNG); a column a run did not measure is left out of its panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharex=True)
    for i, (label, path) in enumerate(runs.items()):
        rows = read_log(path)
        x = [r["frames"] for r in rows]
        for ax, key in zip(axes, ("eval_success", "eval_coverage")):
            y = [r.get(key, math.nan) for r in rows]
            if any(not math.isnan(v) for v in y):
                ax.plot(x, y, marker="o", ms=3, label=label, color=f"C{i % 10}")  # one colour per run
    for ax, name in zip(axes, ("success (fixed seeds)", "coverage (coarse grid)")):
        ax.set_xlabel("expert labels (frames in the aggregate)")
        ax.set_ylabel(name)
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    return _save_png(fig, axes, out, title, "lower right")


def read_sb3_log(path: Path) -> list[dict]:
    """The rows of a `vitreo train ppo|sac` ``log.csv`` (numbers as floats)."""
    return _read_run_log(path, "mean_return", "`vitreo train ppo|sac`")


def rl_curve_png(runs: dict[str, Path], out: Path, title: str = "") -> Path:
    """Draw the training episodes' success rate and mean return (SB3's last 100 episodes) and the cumulative
    training faults of each `vitreo train ppo|sac` run against its environment steps into ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), sharex=True)
    for i, (label, path) in enumerate(runs.items()):
        rows = read_sb3_log(path)
        x = [r["step"] for r in rows]
        for ax, key in zip(axes, ("success_rate", "mean_return", "training_faults")):
            y = [r.get(key, math.nan) for r in rows]
            if any(not math.isnan(v) for v in y):
                ax.plot(x, y, label=label, color=f"C{i % 10}", linestyle=("-", "--", ":")[i // 10 % 3])
    for ax, name in zip(axes, ("success (last 100 training episodes)", "mean return (last 100)",
                               "training faults (cumulative)")):
        ax.set_xlabel("environment steps")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.03, 1.03)
    return _save_png(fig, axes, out, title, "best")
