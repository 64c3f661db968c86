"""The configurations of ``vitreo demos`` (light: the command line reads its options from them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from vitreo.envs import DEFAULT_ENV_ID
from vitreo.options import option


@dataclass
class DemosConfig:
    """Configuration of ``vitreo demos`` (saved as ``meta/vitreo_demos_config.json`` in the dataset)."""

    env_id: str = option(DEFAULT_ENV_ID, "environment id (see `vitreo envs`)", flag="env")
    episodes: int = option(50, "episodes to record (successful expert episodes unless --keep-failures)", minimum=1)
    root: str = option("outputs/demos", "dataset folder (created, or resumed when it exists)")
    obs: str = option("state", "observations to record", choices=("state", "pixels"))
    workers: int = option(1, "worker processes (each writes a shard; merged at the end)", minimum=1)
    seed: int = option(0, "seed of episode slot 0 (slot i records seed + i)", minimum=0)
    keep_failures: bool = option(False, "also keep failed expert episodes (flagged)")
    backend: str = option("local", "where the shard jobs run", choices=("local", "ray"))
    ray_address: str | None = option(None, "address of a running Ray cluster (default: a local one)")
    # A commit finalizes LeRobot's writer and reopens the dataset (~0.3 s here, the writing of 4-5
    # state-only reach episodes), so state-only recordings commit every 100 episodes; the time bound
    # keeps slow recordings (pixels, long tasks) committing at least every 30 s of recording, so a SIGKILL
    # or power cut loses at most that. Ctrl-C / SIGTERM always commit what is complete.
    commit_every: int = option(100, "commit (atomically) after this many episodes at most", minimum=1)
    commit_seconds: float = option(30.0, "... or after this many seconds of recording, whichever comes first "
                                         "(0: no time bound)", minimum=0)
    # the reach tasks' target region (recorded in meta/vitreo.json); only "patch" on the other tasks
    target_region: str = option("patch", "where the reach tasks draw their targets: the ±20° patch or the whole "
                                         "region the microscope sees", choices=("patch", "visible"))
    # what the recorded state holds (vitreo.envs.base, "Observation sets"; recorded in meta/vitreo.json)
    obs_set: str = option("privileged", "what the state holds: privileged (the simulator's truth) or sensors "
                                        "(what a real system measures; iORBIS and TUM reach)",
                          choices=("privileged", "sensors"))
    # DART (Laskey et al. 2017, "DART: Noise Injection for Robust Imitation Learning", CoRL): each executed
    # command is the expert's plus Gaussian noise of this standard deviation per axis (full-scale units,
    # clipped to the action space), while the recorded ``action`` is the expert's clean command at the state
    # the noisy rollout visited, so the data show the states around the expert's path and the way back from
    # them. 0 (default): the expert's own rollouts. With noise the tip rarely settles inside the reach's
    # success bound (measured on the iORBIS reach, visible region, sigma 0.1: 5 of 100 episodes succeed, none
    # faults), so an episode is kept when it has no fault; an unsuccessful one is flagged as a kept failure.
    # Measured (issue #14, README): LeRobot's Diffusion Policy on 100 such episodes (sigma 0.1) reached 338 of
    # the 338 grid targets (training seed 0; seeds 1, 2: 50/50 random targets) where on the expert's own demos
    # it reached 0-2.
    action_noise: float = option(0.0, "DART: standard deviation of Gaussian noise added to each executed expert "
                                      "command (full scale); the recorded action stays the expert's clean "
                                      "command; episodes are kept when fault-free", minimum=0.0)
    # a second image, the zoom view over the tool tip (vitreo.envs.base.ZoomRenderer; iORBIS and TUM reach)
    zoom_view: bool = option(False, "with --obs pixels: also record the zoom view over the tool tip "
                                    "(observation.images.microscope_zoom; iORBIS and TUM reach)")
    # how the microscope images mark the target (vitreo.envs.retinal_reach.TARGET_MARKERS; recorded in
    # meta/vitreo.json, and a BC policy trained on the images asks vitreo eval for the same)
    target_marker: str = option("dot", "how the images mark a reach task's target: dot, or crosshair (the dot and "
                                       "two lines through it that the instrument cannot hide)",
                                choices=("dot", "crosshair"))
    image_size: int = 128
    repo_id: str | None = None
    progress: bool = True
    env_kwargs: dict = field(default_factory=dict)  # extra environment arguments (e.g. max_episode_steps)

    def resolved_repo_id(self) -> str:
        return self.repo_id or f"vitreo/{Path(self.root).resolve().name}"


@dataclass
class CombinedDemosConfig:
    """Configuration of ``vitreo demos`` with several ``--env`` (saved in the dataset's ``meta/vitreo.json``)."""

    env_ids: list[str] = field(default_factory=lambda: [DEFAULT_ENV_ID, "vitreo/ToolChange-iORBIS-v0"])
    episodes: int = 10  # per environment
    root: str = "outputs/demos_combined"
    obs: str = "state"
    seed: int = 0
    keep_failures: bool = False
    commit_every: int = 100  # as DemosConfig's
    commit_seconds: float = 30.0
    image_size: int = 128
    repo_id: str | None = None
    progress: bool = True

    def resolved_repo_id(self) -> str:
        return self.repo_id or f"vitreo/{Path(self.root).resolve().name}"
