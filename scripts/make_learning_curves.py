"""Draw the README's DAgger learning curves: ``python scripts/make_learning_curves.py OUT.png LABEL=RUN ...``.

Each ``RUN`` is a `vitreo train dagger` run folder; its ``log.csv`` gives each round's success on fixed seeds
and coverage of the coarse target grid against the expert labels aggregated so far (see
``vitreo.train.curves``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from vitreo.train.curves import learning_curve_png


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
    print(learning_curve_png(runs, Path(argv[0]), title=title))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
