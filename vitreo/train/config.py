"""The configurations of ``vitreo train`` (light: the command line reads its options from them; each run
saves its own as ``config.json`` in the run folder)."""

from __future__ import annotations

from dataclasses import dataclass, field

from vitreo.envs import DEFAULT_ENV_ID
from vitreo.options import option

_OUT = "run folder, e.g. runs/NAME"
_SEED = "seed of the run (weights, data order, environments)"


@dataclass
class BCConfig:
    dataset: str = option("", "LeRobotDataset folder of demonstrations")
    out: str = option("runs/bc", _OUT)
    steps: int = option(3000, "gradient steps", minimum=1)
    seed: int = option(0, _SEED, minimum=0)
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    chunk: int = 8
    hidden: int = 256
    layers: int = 3
    n_action_steps: int = 1
    save_every: int = 1000
    log_every: int = 100
    progress: bool = True


@dataclass
class LeRobotTrainConfig:
    policy: str = "act"
    dataset: str = option("", "LeRobotDataset folder of demonstrations")
    out: str = option("runs/act", _OUT)
    steps: int = option(1000, "training steps", minimum=1)
    seed: int = option(0, _SEED, minimum=0)
    batch_size: int = 8
    save_every: int = 500
    progress: bool = True
    extra_args: list[str] = field(default_factory=list)  # passed to lerobot-train as they are


@dataclass
class SB3Config:
    algo: str = "ppo"
    env_id: str = option(DEFAULT_ENV_ID, "environment id (see `vitreo envs`)", flag="env")
    out: str = option("runs/ppo", _OUT)
    steps: int = option(50_000, "environment steps", minimum=1)
    seed: int = option(0, _SEED, minimum=0)
    n_envs: int = 4
    residual: bool = option(False, "learn a residual on the analytic expert's action")
    safety_filter: bool = option(False, "project commands so the tool keeps the RCM and clears the retina")
    save_every: int = 10_000
    max_episode_steps: int = 400
    progress: bool = True
    # torch threads for the policy and its updates (chosen: 1). SB3's MLPs are small, and on a CPU a second
    # torch thread mostly contends with the simulation running in the same process: measured here, SB3 PPO
    # on gymnasium's Reacher-v5 ran at 3,466 steps/s with 1 thread and 1,878 with 2 on a 2-core machine.
    torch_threads: int = 1
