"""Draw the README's learning curves: ``python scripts/make_learning_curves.py OUT.png LABEL=RUN ...``.

Each ``RUN`` is a `vitreo train dagger` run folder — its ``log.csv`` gives each round's success on fixed seeds
and coverage of the coarse target grid against the expert labels aggregated so far — or, all of them, a
`vitreo train ppo|sac` run folder: success and return of the training episodes and the training faults
against environment steps (see ``vitreo.train.curves``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from vitreo.train.curves import learning_curve_png, read_csv_numbers, rl_curve_png


def main(argv: list[str]) -> int:
    if len(argv) < 2 or any("=" not in a for a in argv[1:]):
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        return 2
    title = ""
    runs = {}
    for a in argv[1:]:
        k, _, v = a.partition("=")
        if k == "title":
            title = v
        else:
            runs[k] = Path(v)
    def is_sb3(p: Path) -> bool:
        log = p / "log.csv" if p.is_dir() else p
        rows = read_csv_numbers(log) if log.is_file() else []
        return bool(rows) and "mean_return" in rows[0]

    draw = rl_curve_png if runs and all(is_sb3(p) for p in runs.values()) else learning_curve_png
    print(draw(runs, Path(argv[0]), title=title))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
