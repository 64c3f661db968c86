"""How well learned policies fit their own training labels, by the tip's distance to the goal.

``python scripts/action_fit_by_distance.py DATASET RUN [RUN ...] [--per-bin N] [--seed S]``

``DATASET`` is a state-only reach LeRobotDataset written by vitreo (``vitreo demos`` or a DAgger round's
aggregate, ``runs/NAME/data/round-NN``); each ``RUN`` is anything ``vitreo eval --policy`` takes (a BC or
DAgger run, a LeRobot ACT / Diffusion checkpoint). Frames are grouped by |goal − tip| (the state's
``tip_to_goal_*_mm`` entries) into :data:`BINS_MM`; in each bin the same ``N`` seeded frames are given to every
policy, fresh (``reset()`` before each, so a chunking policy predicts anew), and the table gives the mean
absolute error of its action against the dataset's label, the 90th percentile of its worst axis, and the
mean size of the label there. A reach succeeds within 0.05 mm of the goal, where the expert's commands are
smallest: a policy whose error there is as large as the command itself cannot stop on the goal.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

# chosen: the success bound (0.05 mm), the approach (0.2, 0.5 mm), the last 2 mm, and the rest
BINS_MM = ((0.0, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 2.0), (2.0, float("inf")))
TIP_TO_GOAL = ("tip_to_goal_x_mm", "tip_to_goal_y_mm", "tip_to_goal_z_mm")


def load_frames(dataset: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The dataset's states, action labels and |goal − tip| in mm."""
    import pandas as pd

    info_path = dataset / "meta" / "info.json"
    if not info_path.is_file():
        raise ValueError(f"{dataset} is not a LeRobotDataset (no meta/info.json)")
    names = json.loads(info_path.read_text())["features"]["observation.state"].get("names") or []
    if not all(n in names for n in TIP_TO_GOAL):
        raise ValueError(f"{dataset}: observation.state has no {', '.join(TIP_TO_GOAL)} (a reach task's state)")
    files = sorted((dataset / "data").glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{dataset} holds no data files")
    df = pd.concat([pd.read_parquet(f, columns=["observation.state", "action"]) for f in files])
    states = np.stack(df["observation.state"].to_numpy()).astype(np.float32)
    actions = np.stack(df["action"].to_numpy()).astype(np.float32)
    cols = [names.index(n) for n in TIP_TO_GOAL]
    return states, actions, np.linalg.norm(states[:, cols], axis=1)


def sample_bins(dist_mm: np.ndarray, per_bin: int, seed: int) -> list[np.ndarray]:
    """Up to ``per_bin`` frame indices of each bin, drawn without replacement (the same for every policy)."""
    rng = np.random.default_rng(seed)
    out = []
    for lo, hi in BINS_MM:
        idx = np.flatnonzero((dist_mm >= lo) & (dist_mm < hi))
        out.append(rng.choice(idx, size=min(per_bin, idx.size), replace=False) if idx.size else idx)
    return out


def fit(policy, states: np.ndarray, actions: np.ndarray, bins: list[np.ndarray]) -> list[dict]:
    """Per bin: frames, mean |a − a*|, p90 of the worst axis' error, mean |a*|."""
    rows = []
    for (lo, hi), idx in zip(BINS_MM, bins):
        if idx.size == 0:
            rows.append({"bin_mm": [lo, hi], "frames": 0})
            continue
        err = []
        for i in idx:
            policy.reset()
            err.append(np.abs(np.asarray(policy.act(states[i]), dtype=np.float64) - actions[i]))
        err = np.asarray(err)
        rows.append({"bin_mm": [lo, hi], "frames": int(idx.size), "mean_abs_error": float(err.mean()),
                     "p90_worst_axis_error": float(np.percentile(err.max(axis=1), 90)),
                     "mean_abs_label": float(np.abs(actions[idx]).mean())})
    return rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--per-bin", type=int, default=300, help="frames per distance bin (default: 300)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the frames' draw (default: 0)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    if args.per_bin < 1:
        ap.error("--per-bin must be at least 1")
    from vitreo.policies import load_policy

    try:
        states, actions, dist = load_frames(args.dataset)
        policies = {r: load_policy(r) for r in args.runs}
    except ValueError as exc:
        print(f"action_fit_by_distance: {exc}", file=sys.stderr)
        return 2
    bins = sample_bins(dist, args.per_bin, args.seed)
    result = {"dataset": str(args.dataset), "frames": int(len(states)),
              "frames_per_bin": [int(((dist >= lo) & (dist < hi)).sum()) for lo, hi in BINS_MM], "runs": {}}
    print(f"{args.dataset}: {len(states)} frames; |goal - tip| bins [mm] hold {result['frames_per_bin']}")
    for run, pol in policies.items():
        rows = fit(pol, states, actions, bins)
        result["runs"][run] = rows
        print(run)
        for r in rows:
            lo, hi = r["bin_mm"]
            if r["frames"]:
                print(f"  [{lo:g}, {hi:g}) mm, {r['frames']} frames: mean |a - a*| {r['mean_abs_error']:.4f}, "
                      f"p90 worst axis {r['p90_worst_axis_error']:.4f}; mean |a*| {r['mean_abs_label']:.4f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
