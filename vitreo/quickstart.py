"""``vitreo quickstart``: the whole loop on built-in defaults — analytic-expert demonstrations, behaviour
cloning on them, and an evaluation of the BC policy against the analytic baseline on the grid of visible
retinal targets."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vitreo.datasets.config import DemosConfig
from vitreo.envs import DEFAULT_ENV_ID
from vitreo.eval.config import EvalConfig
from vitreo.locks import folder_lock
from vitreo.options import option
from vitreo.train.config import BCConfig


@dataclass
class QuickstartConfig:
    episodes: int = option(30, "expert demonstrations to record", minimum=1)
    bc_steps: int = option(2000, "behaviour-cloning training steps", minimum=1)
    seed: int = option(0, "seed of the demonstrations, the training and the evaluation", minimum=0)
    # Where the demonstrations draw their targets. The evaluation's grid covers the whole region the
    # microscope sees (out to 30°), so the demonstrations do too: measured here (30 demos, 2000 BC steps,
    # velocities left out, seed 0) the BC policy covers 0.893 of the grid from visible-region demos and
    # 0.432 from the ±20° patch (0.992 inside it, 0.073 beyond).
    target_region: str = option("visible", "where the demonstrations draw their targets: the whole visible "
                                "region or the ±20° patch", choices=("visible", "patch"))
    out: str = option("outputs/quickstart", "output folder")
    workers: int = 2  # demonstrations and evaluation in two processes (the development machine's cores)


def run(cfg: QuickstartConfig) -> int:
    """Run the loop into ``cfg.out`` and print the side-by-side table; 0 when the baseline succeeds."""
    with folder_lock(Path(cfg.out), "vitreo quickstart"):
        return _run(cfg)


OPTIONS_FILE = "quickstart.json"  # the options an output folder was made with (a rerun resumes or reuses it)
_STAGE_OPTIONS = ("episodes", "bc_steps", "seed", "target_region")


def _check_same_options(cfg: QuickstartConfig, out: Path) -> None:
    """A rerun into the same ``--out`` resumes or reuses what is there, so it must ask for what was made: other
    options are refused by name (rather than a figure printed for a dataset or policy of other settings).
    A folder from before the options were recorded is compared through its BC run (the dataset itself
    refuses another seed or target region)."""
    from vitreo.fileio import write_json
    from vitreo.runs import run_config

    want = {k: getattr(cfg, k) for k in _STAGE_OPTIONS}
    f = out / OPTIONS_FILE
    if f.is_file():
        import json

        had = json.loads(f.read_text())
    else:
        rc = run_config(out / "bc")
        had = {"bc_steps": rc.get("steps"), "seed": rc.get("seed")} if rc else {}
    diff = [k for k in _STAGE_OPTIONS if had.get(k) is not None and had[k] != want[k]]
    if diff:
        said = ", ".join(f"--{k.replace('_', '-')} {had[k]}" for k in diff)
        raise ValueError(f"{out} was made with {said}; use another --out (or delete it) for other options")
    out.mkdir(parents=True, exist_ok=True)
    write_json(f, want)


def _run(cfg: QuickstartConfig) -> int:
    from vitreo.datasets.demos import run as run_demos
    from vitreo.eval.run import run as run_eval
    from vitreo.train.bc import train as train_bc

    out = Path(cfg.out)
    _check_same_options(cfg, out)
    print(f"vitreo quickstart -> {out}/  ({DEFAULT_ENV_ID})")
    print(f"[1/3] {cfg.episodes} analytic-expert demonstrations ({cfg.target_region} region) -> {out}/demos "
          "(LeRobotDataset)")
    run_demos(DemosConfig(env_id=DEFAULT_ENV_ID, episodes=cfg.episodes, root=str(out / "demos"),
                          workers=cfg.workers, seed=cfg.seed, target_region=cfg.target_region))
    bc_dir = out / "bc"
    print(f"[2/3] behaviour cloning, {cfg.bc_steps} steps, joint velocities left out -> {bc_dir}")
    if (bc_dir / "checkpoints" / "last").exists():
        print("      (already trained; delete the folder to train again)")
    else:
        # velocities out of the policy's input: with them in, BC copies its last command and stops short of
        # the goal (BCConfig.drop_velocities; here 0.893 coverage without them)
        train_bc(BCConfig(dataset=str(out / "demos"), out=str(bc_dir), steps=cfg.bc_steps, seed=cfg.seed,
                          save_every=cfg.bc_steps, drop_velocities=True))
    print(f"[3/3] BC vs the analytic baseline on the grid of visible retinal targets -> {out}/eval")
    m = run_eval(EvalConfig(env_id=DEFAULT_ENV_ID, policy=str(bc_dir), baseline="analytic", targets="grid",
                            seed=cfg.seed, out=str(out / "eval"), workers=cfg.workers))
    print(open(out / "eval" / "report.md").read())
    print(f"outputs: dataset {out}/demos, BC run {bc_dir}, metrics {out}/eval/metrics.json, "
          f"report {out}/eval/report.md, coverage map {out}/eval/coverage_map.png")
    return 0 if m["baseline_summary"]["success_rate"] > 0 else 1
