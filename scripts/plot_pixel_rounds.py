"""Grid success of the hand-over pixel policy against its training stages, one line per training seed, with
the 95 % Wilson intervals that `vitreo eval` writes (README issue #14 point 9's figure).

    uv run python scripts/plot_pixel_rounds.py OUT.png LABEL=EVAL_DIR,EVAL_DIR,EVAL_DIR [LABEL=...]

Each EVAL_DIR is a `vitreo eval --out` folder (its metrics.json): the four parts (the run's step-35000
checkpoint with --steps 20000), after DAgger round 1 (step 41000) and after round 2 (the run itself).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

STAGES = ("four parts", "DAgger round 1", "round 2")
TARGET = 0.8  # issue #14's pixel row: success >= 0.8


def main(argv: list[str]) -> None:
    if len(argv) < 2 or any("=" not in a for a in argv[1:]):
        raise SystemExit(__doc__)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    for arg in argv[1:]:
        label, dirs = arg.split("=", 1)
        xs, ys, err = [], [], [[], []]
        for x, d in enumerate(dirs.split(",")):
            path = Path(d) / "metrics.json"
            if not path.is_file():
                raise SystemExit(f"{path} does not exist: give `vitreo eval --out` folders")
            m = json.loads(path.read_text())
            lo, hi = m["success_ci95"]
            xs.append(x)
            ys.append(m["success_rate"])
            err[0].append(m["success_rate"] - lo)
            err[1].append(hi - m["success_rate"])
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=label)
    ax.axhline(TARGET, color="k", ls="--", lw=0.8, label=f"target {TARGET}")
    ax.set_xticks(range(len(STAGES)), STAGES)
    ax.set_ylabel("success on the 338 grid targets")
    ax.set_ylim(0.5, 1.0)
    ax.grid(alpha=0.3)
    ax.set_title("iORBIS reach from pixels: the hand-over policy (95 % CI)", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(argv[0])
    print("wrote", argv[0])


if __name__ == "__main__":
    main(sys.argv[1:])
