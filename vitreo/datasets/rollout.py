"""Expert rollouts as in-memory episodes, ready to be written as LeRobotDataset episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vitreo.keys import ENV_STATE_KEY, IMAGE_KEY, METRIC_KEYS, REACH_TASK, STATE_KEY, ZOOM_IMAGE_KEY, env_state

MAX_ATTEMPTS = 50  # seeds tried per episode slot before giving up on finding a successful expert episode


def slot_seed(base_seed: int, slot: int, attempt: int) -> int:
    """The environment seed of ``attempt`` at episode ``slot``: deterministic, independent of workers."""
    if attempt == 0:
        return int(base_seed + slot)
    return int(np.random.SeedSequence([base_seed, slot, attempt]).generate_state(1)[0])


@dataclass
class Episode:
    """One recorded episode: per-frame arrays plus what the dataset's episode metadata needs."""

    seed: int
    slot: int
    task: str
    success: bool
    fault: str | None
    frames: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return len(self.frames["action"])


def record_episode(env, policy, seed: int, slot: int, task: str = REACH_TASK, labeler=None, beta: float = 0.0,
                   rng: np.random.Generator | None = None) -> Episode:
    """Run ``policy`` on ``env`` from ``seed`` and keep every frame (observation, commanded action,
    metrics of the observed state, reward/done/success of the step).

    The episode's task string is the environment's own when it sets one per episode (the unwrapped env's
    ``task_string`` after ``reset``, e.g. "change to instrument 2"), else ``task``.

    With a ``labeler`` (DAgger's relabelling): the recorded ``action`` of every frame is the labeler's
    action at that observation (the expert queried at the state the rollout visited), while the action
    executed is the labeler's with probability ``beta`` (drawn from ``rng`` each step) and ``policy``'s
    otherwise; reward, done and success are the outcome of the executed action."""
    obs, info = env.reset(seed=seed)
    task = getattr(env.unwrapped, "task_string", None) or task
    policy.reset(seed)
    if labeler is not None:
        labeler.reset(seed)
        if beta > 0 and rng is None:
            raise ValueError("record_episode: beta > 0 needs an rng")
    pixels = isinstance(obs, dict)
    cols: dict[str, list] = {k: [] for k in (STATE_KEY, "action", *METRIC_KEYS, "next.reward", "next.done",
                                             "next.success")}
    images = {}  # dataset key -> observation key
    if pixels:
        images[IMAGE_KEY] = "pixels"
        if "pixels_zoom" in obs:
            images[ZOOM_IMAGE_KEY] = "pixels_zoom"
    for k in images:
        cols[k] = []
    while True:
        state = obs["state"] if pixels else obs
        action = np.asarray(policy.act(obs), dtype=np.float32)
        label = action
        if labeler is not None:
            label = np.asarray(labeler.act(obs), dtype=np.float32)
            if beta > 0 and rng.random() < beta:
                action = label
        cols[STATE_KEY].append(state)
        for k, o in images.items():
            cols[k].append(obs[o])
        cols["action"].append(label)
        for k in METRIC_KEYS:
            cols[k].append(info[k])
        obs, reward, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        cols["next.reward"].append(reward)
        cols["next.done"].append(done)
        cols["next.success"].append(bool(info.get("is_success", False)))
        if done:
            break
    frames = {
        STATE_KEY: np.asarray(cols[STATE_KEY], dtype=np.float32),
        "action": np.asarray(cols["action"], dtype=np.float32),
        "next.reward": np.asarray(cols["next.reward"], dtype=np.float32)[:, None],
        "next.done": np.asarray(cols["next.done"], dtype=bool)[:, None],
        "next.success": np.asarray(cols["next.success"], dtype=bool)[:, None],
    }
    frames[ENV_STATE_KEY] = env_state(frames[STATE_KEY])
    for k in METRIC_KEYS:
        frames[k] = np.asarray(cols[k], dtype=np.float32)[:, None]
    for k in images:
        frames[k] = np.asarray(cols[k], dtype=np.uint8)
    return Episode(seed=seed, slot=slot, task=task, success=bool(info.get("is_success", False)),
                   fault=info.get("fault"), frames=frames)


NOISE_STREAM = 17  # chosen: the second word of the noise generator's seed, [episode seed, 17]


class NoisyCommands:
    """``policy``'s command plus Gaussian noise of standard deviation ``sigma`` per axis, clipped to [-1, 1]
    (the action space of every vitreo env): DART's executed command (``DemosConfig.action_noise``). The noise
    is drawn from a generator seeded by the episode's seed, so an episode is regenerated from its seed."""

    def __init__(self, policy, sigma: float) -> None:
        self.policy, self.sigma = policy, float(sigma)
        self.rng = np.random.default_rng(0)
        self.clean: np.ndarray | None = None  # the policy's own command of the last act()

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self.rng = np.random.default_rng([0 if seed is None else int(seed), NOISE_STREAM])
        self.clean = None

    def act(self, observation) -> np.ndarray:
        self.clean = np.asarray(self.policy.act(observation), dtype=np.float32)
        return np.clip(self.clean + self.rng.normal(0.0, self.sigma, self.clean.shape), -1.0, 1.0).astype(np.float32)

    def labeler(self) -> "_CleanCommand":
        """A labeler for :func:`record_episode` that gives the clean command of the step's ``act()``, so the
        policy is asked once per step (an expert with internal state, the tool change's state machine, must
        see each step once)."""
        return _CleanCommand(self)


class _CleanCommand:
    def __init__(self, noisy: NoisyCommands) -> None:
        self.noisy = noisy

    def reset(self, seed: int | None = None) -> None:
        pass  # the noisy wrapper resets the policy

    def act(self, observation) -> np.ndarray:
        return self.noisy.clean


def is_clean(ep: Episode) -> bool:
    """A successful, fault-free episode (the default filter of ``vitreo demos``)."""
    return ep.success and ep.fault is None


def check_finite(ep: Episode) -> None:
    """Refuse frames with NaN or inf before anything is written (LeRobot checks dtype and shape only)."""
    for key, arr in ep.frames.items():
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))
            frame = int(bad[0, 0])
            raise ValueError(f"episode (seed {ep.seed}) has a non-finite value in feature {key!r} at frame "
                             f"{frame}; nothing of this episode was written")


def mean_or_nan(x) -> float:
    x = [v for v in x if math.isfinite(v)]
    return float(np.mean(x)) if x else float("nan")
