"""The configurations of ``vitreo eval`` and ``vitreo bench`` (light: the command line reads its options
from them; an evaluation saves its own as ``config.json`` next to its outputs)."""

from __future__ import annotations

from dataclasses import dataclass, field

from vitreo.envs import DEFAULT_ENV_ID
from vitreo.options import option

_ENV = "environment id (see `vitreo envs`)"


@dataclass
class EvalConfig:
    """Configuration of one evaluation run (saved as ``config.json`` next to its outputs)."""

    env_id: str = option(DEFAULT_ENV_ID, _ENV, flag="env")
    policy: str = option("analytic", "'analytic' (the environment's expert), a `vitreo train` run folder or a "
                                     "LeRobot checkpoint")
    # e.g. "analytic": evaluated on the same seeds and targets
    baseline: str | None = option(None, "also evaluate the analytic expert on the same seeds and targets "
                                        "(default: none)",
                                  choices=("analytic", "none"))
    episodes: int = option(50, "episodes (random targets)", minimum=1)
    seed: int = option(0, "seed of episode 0 (episode i uses seed + i)", minimum=0)
    targets: str = option("random", "random: seeded targets; grid: the fixed grid of visible retinal points "
                                    "(coverage)", choices=("random", "grid"))
    out: str = option("outputs/eval", "output folder")
    env_kwargs: dict = field(default_factory=dict)
    workers: int = option(1, "worker processes", minimum=1)
    progress: bool = True
    # write a rerun recording (.rrd) of the first `rerun_episodes` episodes
    rerun: str | None = option(None, "record a rerun dashboard of the episodes to FILE.rrd")
    rerun_episodes: int = option(20, "episodes per policy in the dashboard", minimum=1)
    # the dashboard tab shown first: "summary" or "episode K" (default: episode 0)
    rerun_tab: str | None = option(None, "dashboard tab shown first: 'summary' or 'episode K' (default: episode 0)")


@dataclass
class BenchEnvConfig:
    env_id: str = option(DEFAULT_ENV_ID, _ENV, flag="env")
    control_steps: int = option(4000, "env: control steps to time", minimum=1, flag="steps")
    expert_episodes: int = option(20, "env: expert episodes whose act() calls are timed", minimum=1)
    seed: int = 0
    # env: every registered environment, one after the other (--env is then refused)
    all_envs: bool = option(False, "env: every registered environment (not with --env)", flag="all")


@dataclass
class BenchDemosConfig:
    env_id: str = option(DEFAULT_ENV_ID, _ENV, flag="env")
    rollout_episodes: int = 20
    state_episodes: int = 20
    pixel_episodes: int = 4
    speedup_episodes: int = option(100, "demos: episodes of the 1- vs 2-worker runs", minimum=1,
                                   flag="episodes")
    seed: int = 0


@dataclass
class BenchTrainConfig:
    env_id: str = option(DEFAULT_ENV_ID, _ENV, flag="env")
    demo_episodes: int = 20
    bc_steps: int = 1000
    ppo_steps: int = 8192
    ppo_warmup: int = 2048
    # PPO is timed in alternating rounds (ours, Reacher-v5, ours, ...) so that both see the same machine
    # load; each side's figure is its best round (the least disturbed), and every round is reported.
    ppo_rounds: int = 3
    # Diagnostic, not the shipped task: also time our task with fewer physics substeps per control step
    # (e.g. [15, 12, 10]) in the same rounds, to show how the ratio depends on the 1 kHz physics that
    # issue #2 requires (20 substeps at 50 Hz control). Empty: no sweep.
    substeps_sweep: list[int] = field(default_factory=list)
    seed: int = 0
    # issue #16: PPO steps/s with the environments in `workers` processes (None: one per core) over one
    # process, timed in the same alternating rounds; `scaling_only` measures just that figure
    workers: int | None = option(None, "train: environment processes of the scaling figure (default: one per "
                                       "core)", minimum=1)
    scaling_only: bool = option(False, "train: only the PPO worker-scaling figure (no BC, no Reacher-v5)")
    # issue #16 / #14: LeRobot training samples read per round, LeRobot's reader against the cached columns
    # of vitreo's lerobot-train entry (vitreo.train.lerobot_entry), alternating, ppo_rounds rounds
    reader_samples: int = 300


@dataclass
class DatasetViewConfig:
    """Configuration of ``vitreo dataset view``."""

    dir: str
    episode: int | None = option(None, "only this episode (default: the first --max-episodes)", minimum=0)
    max_episodes: int = option(20, "episodes shown", minimum=1)
    out: str | None = option(None, "recording to write (default: DIR.rrd beside the dataset folder)")


@dataclass
class BenchmarkConfig:
    """Configuration of ``vitreo benchmark`` (saved as ``config.json`` in ``--out``)."""

    # the suite file (TOML); None: the suite shipped with vitreo (vitreo/eval/suites/default.toml, or
    # quick.toml with --quick)
    suite: str | None = option(None, "suite file (TOML; default: the shipped default suite, see README)")
    out: str = option("outputs/benchmark", "output folder (resumed when it holds an earlier run of the suite)")
    backend: str = option("local", "where the cells run: local (one at a time, in this process) or ray (Ray "
                                   "tasks)", choices=("local", "ray"))
    ray_address: str | None = option(None, "address of a running Ray cluster (--backend ray; default: a local "
                                           "one)")
    workers: int = option(1, "cells run at the same time (--backend ray)", minimum=1)
    only: str | None = option(None, "only the cells whose name matches this glob pattern (comma-separated "
                                    "patterns: any of them)")
    quick: bool = option(False, "the tiny shipped suite (quick.toml: every policy family, minutes on 2 cores)")
    # read-only: no lock taken, so it may look at a folder that a running `vitreo benchmark` is writing
    status: bool = option(False, "print the table of what --out holds so far (finished, failed, running or "
                                 "pending cells) and exit: runs and writes nothing")
    progress: bool = True


@dataclass
class BenchBenchmarkConfig:
    """``vitreo bench benchmark``: the quick suite with ``--backend ray --workers 2`` against ``--backend local
    --workers 1``, each in a fresh temporary folder."""

    ray_workers: int = 2
    suite: str | None = None  # None: the shipped quick suite
    only: str | None = None
