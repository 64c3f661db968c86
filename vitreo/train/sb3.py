"""``vitreo train ppo|sac``: stable-baselines3 on a vitreo environment.

Observations are normalized by ``VecNormalize`` (its statistics are checkpointed); rewards are the
environment's own, unscaled. ``--residual`` makes the agent add to the analytic expert's action;
``--safety-filter`` projects every command so the tool keeps the RCM and stays clear of the retina, and
the run reports how often and how much it intervened.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

# SB3Config: the configuration of this entry point
from vitreo.train.config import FINE_INPUT_CHOICES, PPO_ROLLOUT_STEPS, SB3Config  # noqa: F401
import vitreo.envs as venvs
from vitreo.locks import folder_lock
from vitreo.policies.sb3 import SB3Policy  # noqa: F401  (the policy of a run of this trainer)
from vitreo.policies.wrappers import (SAFETY_CORRECTION_PENALTY, FineInputsWrapper, check_correction_penalty,
                                     wrap_for_training)
from vitreo.runs import run_config
from vitreo.train.common import (CheckpointError, CsvLog, check_resumed_config, has_checkpoint, latest_checkpoint,
                                 prepare_run_dir, rng_state, save_checkpoint, seed_everything, set_rng_state, write_json)

ALGOS = ("ppo", "sac")




def env_kwargs(cfg: SB3Config) -> dict:
    """The environment arguments of a run: episode length, observation set and, where given, the action
    mode and the per-episode assembly-error range."""
    kw = {"max_episode_steps": cfg.max_episode_steps, "obs_set": cfg.obs_set}
    if cfg.action_mode:
        kw["action_mode"] = cfg.action_mode
    if cfg.assembly_errors:
        from vitreo.options import float_pair

        kw["assembly_error_range"] = float_pair(cfg.assembly_errors, "--assembly-errors")
    return kw


def make_env_fn(cfg: SB3Config, rank: int):
    def thunk():
        from stable_baselines3.common.monitor import Monitor

        env = wrap_for_training(venvs.make(cfg.env_id, **env_kwargs(cfg)), residual=cfg.residual,
                                safety_filter=cfg.safety_filter, safety_penalty=cfg.safety_penalty or 0.0)
        if cfg.fine_inputs == "task":  # what the policy sees, outside the robot's wrappers (the expert reads the env's)
            env = FineInputsWrapper(env)
        env = Monitor(env, info_keywords=("is_success",))
        env.reset(seed=cfg.seed + rank)
        return env

    return thunk


def resolved_workers(cfg: SB3Config) -> int:
    """The number of environment processes of a run: ``cfg.workers``, or one per core (at most ``n_envs``)."""
    from vitreo.train.vec_env import default_workers

    if cfg.workers is None:
        return default_workers(cfg.n_envs)
    if not 1 <= cfg.workers <= cfg.n_envs:
        raise ValueError(f"--workers must be between 1 and the number of environments ({cfg.n_envs}), "
                         f"got {cfg.workers}")
    return int(cfg.workers)


def make_vec_env(cfg: SB3Config, workers: int | None = None):
    """The run's ``n_envs`` environments: in this process (``DummyVecEnv``) for 1 worker, else split over
    ``workers`` processes (:func:`vitreo.train.vec_env.grouped_subproc_vec_env`)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from vitreo.train.vec_env import grouped_subproc_vec_env

    k = resolved_workers(cfg) if workers is None else workers
    fns = [make_env_fn(cfg, i) for i in range(cfg.n_envs)]
    return DummyVecEnv(fns) if k == 1 else grouped_subproc_vec_env(fns, k)


def count_episode_ends(infos, dones, counters: dict) -> None:
    """Count the episodes that ended in this vectorized step (``counters["episodes_done"]``) and their faults
    by kind (``counters["faults"]``), from the step's ``infos`` and ``dones``."""
    faults = counters.setdefault("faults", {})
    for info, done in zip(infos, dones):
        if done:
            counters["episodes_done"] = counters.get("episodes_done", 0) + 1
            if info.get("fault"):
                faults[info["fault"]] = faults.get(info["fault"], 0) + 1


LEARNING_RATE = 3e-4  # PPO and SAC (SB3's defaults)
# The initial log standard deviation of the policy's Gaussian actions (SB3's log_std_init) of a run that names
# none. PPO: SB3's 0 (a standard deviation of 1 in [-1, 1] actions); SAC: SB3's own -3. A residual PPO (chosen,
# issue #15): -2. Its actions are scaled by RESIDUAL_SCALE (0.3) onto the expert's, so SB3's std of 1 is noise of
# +-30 % of full speed on top of the expert's commands. Measured here on the nominal iORBIS reach at the command's
# 50k steps: with std 1 no training episode ended slow enough for the task's success rule (0 of 124) and the
# policy reached 0.34 of 50 episodes (the expert 1.00; its misses stalled 0.1-0.2 mm from the target); over the
# default suite's three training seeds (200 episodes each) log std -1 gave 0.782 +- 0.249, -2 and -3 1.000 +- 0.
# Less noise also explores less: on the miscalibrated iORBIS (assembly errors <= 3 deg / 3 mm, joint_stage,
# sensors; 500k steps) the RCM error p95 fell from the nominal expert's 0.485 mm to 0.173 (log std 0), 0.174
# (-1) and 0.269 (-1.5), and not with -2 (0.587) or -3 (0.505). -2 is the largest noise measured that keeps a
# correct expert's success on every seed; a run whose expert cannot succeed wants more (--log-std-init 0: the
# default suite's miscalibrated cell; README, issue #15).
DEFAULT_LOG_STD_INIT = {"ppo": 0.0, "sac": -3.0}
RESIDUAL_PPO_LOG_STD_INIT = -2.0


def default_log_std_init(cfg: SB3Config) -> float:
    """The initial log standard deviation of a new run of ``cfg`` that names none (see DEFAULT_LOG_STD_INIT)."""
    return RESIDUAL_PPO_LOG_STD_INIT if cfg.algo == "ppo" and cfg.residual else DEFAULT_LOG_STD_INIT[cfg.algo]


# the schedule of a run that names none (SB3Config.lr_schedule, with the measurements behind it)
DEFAULT_LR_SCHEDULE = {"ppo": "linear", "sac": "constant"}


def resolved_config(cfg: SB3Config, resume: bool = False) -> SB3Config:
    """``cfg`` with the options it leaves at None filled in: each from the resumed run's saved configuration
    (runs saved before an option: the constant rate, no penalty, SB3's log_std_init), else its default (the
    learning-rate schedule: :data:`DEFAULT_LR_SCHEDULE`; the safety penalty: :data:`SAFETY_CORRECTION_PENALTY`
    with ``--safety-filter``, else 0; the initial log std: :func:`default_log_std_init`). A clear error for a
    penalty without the filter or a negative one."""
    if cfg.safety_penalty is not None:
        if not cfg.safety_filter:
            raise ValueError("--safety-penalty: only with --safety-filter (it prices the filter's corrections)")
        check_correction_penalty(cfg.safety_penalty, "--safety-penalty")
    saved = run_config(Path(cfg.out)) if resume and has_checkpoint(cfg.out) else {}
    if saved.get("kind") == "SB3Config":
        defaults = {"lr_schedule": saved.get("lr_schedule", "constant"),
                    "safety_penalty": float(saved.get("safety_penalty") or 0.0),
                    "log_std_init": float(saved.get("log_std_init", DEFAULT_LOG_STD_INIT[cfg.algo])),
                    "fine_inputs": saved.get("fine_inputs") or "none"}
    else:
        defaults = {"lr_schedule": DEFAULT_LR_SCHEDULE[cfg.algo],
                    "safety_penalty": SAFETY_CORRECTION_PENALTY if cfg.safety_filter else 0.0,
                    "log_std_init": default_log_std_init(cfg), "fine_inputs": "none"}
    return replace(cfg, **{k: v if getattr(cfg, k) is None else getattr(cfg, k) for k, v in defaults.items()})


def steps_unit(cfg: SB3Config) -> tuple[int, str]:
    """The environment steps SB3 trains in whole multiples of, and what they are: one PPO rollout
    (PPO_ROLLOUT_STEPS x n_envs), one step of every environment for SAC."""
    if cfg.algo == "ppo":
        return PPO_ROLLOUT_STEPS * cfg.n_envs, (f"PPO trains whole rollouts of {PPO_ROLLOUT_STEPS} steps x "
                                                f"{cfg.n_envs} environments")
    return cfg.n_envs, f"SAC steps all {cfg.n_envs} environments at once"


def steps_that_run(cfg: SB3Config, done: int = 0) -> int:
    """The step a run at step ``done`` ends at for ``cfg.steps``: ``cfg.steps`` rounded up to whole units
    (:func:`steps_unit`) beyond ``done``; ``done`` itself where it has reached ``cfg.steps``."""
    unit, _ = steps_unit(cfg)
    remaining = cfg.steps - done
    return done + (-(-remaining // unit) * unit if remaining > 0 else 0)


def learning_rate(cfg: SB3Config):
    """The run's learning rate: a constant, or SB3's schedule of the remaining progress (1 at the start, 0 at
    ``cfg.steps``; a resumed run continues it, SB3 computing the progress from ``num_timesteps / steps``).
    The rate is 0 from ``cfg.steps`` on: the last rollout may end past it (:func:`steps_that_run`), where SB3's
    progress is negative (at --steps 10, -101: a rate of -0.03, gradient ascent)."""
    if (cfg.lr_schedule or DEFAULT_LR_SCHEDULE[cfg.algo]) == "linear":  # a configuration not resolved: its default
        return lambda progress_remaining: LEARNING_RATE * max(progress_remaining, 0.0)
    return LEARNING_RATE


def _silent_logger(model):
    """Give ``model`` a logger that writes nothing. Without one, each ``learn()`` call makes SB3 configure its
    default logger, which creates an empty folder ``SB3-<date-time>`` in the system's temporary folder (and
    never removes it) even with ``verbose=0``; vitreo writes its own log (log.csv) into the run folder."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _new_model(cfg: SB3Config, venv):
    from stable_baselines3 import PPO, SAC

    kw = {"policy_kwargs": {"log_std_init": default_log_std_init(cfg) if cfg.log_std_init is None
                            else float(cfg.log_std_init)}}
    if cfg.algo == "ppo":
        # 256 steps x n_envs per rollout, 4 epochs of minibatches of 256: a fast-updating setting for
        # short CPU budgets (chosen)
        return _silent_logger(PPO("MlpPolicy", venv, n_steps=PPO_ROLLOUT_STEPS, batch_size=256, n_epochs=4,
                                  learning_rate=learning_rate(cfg), gamma=0.99, gae_lambda=0.95, ent_coef=0.0,
                                  seed=cfg.seed, verbose=0, device="cpu", **kw))
    return _silent_logger(SAC("MlpPolicy", venv, learning_starts=1000, batch_size=256, buffer_size=200_000,
                              learning_rate=learning_rate(cfg), train_freq=1, gradient_steps=1, gamma=0.99,
                              seed=cfg.seed, verbose=0, device="cpu", **kw))


def _load_model(cfg: SB3Config, folder: Path, venv):
    from stable_baselines3 import PPO, SAC

    cls = PPO if cfg.algo == "ppo" else SAC
    try:
        model = cls.load(folder / "model.zip", env=venv, device="cpu")
        if cfg.algo == "sac":
            model.load_replay_buffer(folder / "replay_buffer.pkl")
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"checkpoint {folder} is unreadable: {type(exc).__name__}: {exc}") from exc
    return _silent_logger(model)


def train(cfg: SB3Config, resume: bool = False) -> dict:
    if cfg.algo not in ALGOS:
        raise ValueError(f"unknown SB3 algorithm {cfg.algo!r}; use one of {ALGOS}")
    if cfg.env_id not in venvs.ENV_IDS:
        raise ValueError(f"unknown environment id {cfg.env_id!r}; known: {', '.join(sorted(venvs.ENV_IDS))}")
    if cfg.assembly_errors is not None:
        from vitreo.envs.retinal_reach import check_assembly_error_env

        check_assembly_error_env(cfg.env_id)
    cfg = resolved_config(cfg, resume)
    if cfg.fine_inputs not in FINE_INPUT_CHOICES:
        raise ValueError(f"--fine-inputs must be one of {', '.join(FINE_INPUT_CHOICES)}, got {cfg.fine_inputs!r}")
    if cfg.fine_inputs == "task":
        venvs.env_class(cfg.env_id).fine_inputs_of(cfg.obs_set)  # a task without them: refused before any write
    if cfg.steps < 1:
        raise ValueError("--steps must be at least 1")
    if cfg.torch_threads < 1:
        raise ValueError("torch_threads must be at least 1")
    if cfg.save_every < 1:
        raise ValueError("--save-every must be at least 1")
    resolved_workers(cfg)  # a bad --workers is refused before anything is written
    with folder_lock(cfg.out, f"vitreo train {cfg.algo}"):
        return _train(cfg, resume)


def _train(cfg: SB3Config, resume: bool) -> dict:
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    out = prepare_run_dir(cfg.out, resume, cfg)
    resume = resume and has_checkpoint(out)
    rc = run_config(out)
    if resume and rc.get("kind") == "SB3Config":  # the checkpoint's environment, or a clear error (not SB3's)
        check_resumed_config(out, rc, cfg, ("algo", "env_id", "obs_set", "action_mode", "assembly_errors", "residual",
                                            "safety_filter", "safety_penalty", "n_envs", "lr_schedule", "log_std_init",
                                            "fine_inputs"),
                             older={"obs_set": "privileged", "lr_schedule": "constant", "safety_penalty": 0.0,
                                    "log_std_init": DEFAULT_LOG_STD_INIT[cfg.algo],
                                    "fine_inputs": "none"})  # runs before the options
    torch.set_num_threads(cfg.torch_threads)
    seed_everything(cfg.seed)
    venv = make_vec_env(cfg)
    if resume:
        ck = latest_checkpoint(out, ("model.zip", "vecnormalize.pkl", "trainer.pt"))
        try:
            venv = VecNormalize.load(str(ck / "vecnormalize.pkl"), venv)
            state = torch.load(ck / "trainer.pt", weights_only=False)
        except Exception as exc:  # noqa: BLE001
            raise CheckpointError(f"checkpoint {ck} is unreadable: {type(exc).__name__}: {exc}") from exc
        model = _load_model(cfg, ck, venv)
        set_rng_state(state["rng"])
        counters = state["counters"]
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0)
        model = _new_model(cfg, venv)
        counters = {"interventions": 0, "filtered_steps": 0, "correction_sum": 0.0}
    # faults of the training episodes themselves, by kind (issue #15: a safety filter's worth is the faults it
    # prevents while the policy explores); a checkpoint written before this count has none
    faults: dict[str, int] = counters.setdefault("faults", {})
    log = CsvLog(out / "log.csv", ["step", "episodes", "mean_return", "success_rate", "intervention_rate",
                                   "training_episodes", "training_faults", "steps_per_s"],
                 keep_until=model.num_timesteps)

    def write_ck(folder: Path) -> None:
        model.save(folder / "model.zip")
        venv.save(str(folder / "vecnormalize.pkl"))
        if cfg.algo == "sac":
            model.save_replay_buffer(folder / "replay_buffer.pkl")
        torch.save({"rng": rng_state(), "counters": dict(counters), "step": model.num_timesteps},
                   folder / "trainer.pt")

    bar = tqdm(total=cfg.steps, initial=model.num_timesteps, desc=f"train {cfg.algo}", unit="step",
               disable=not cfg.progress)
    t0 = time.perf_counter()
    start_steps = model.num_timesteps
    next_save = (model.num_timesteps // cfg.save_every + 1) * cfg.save_every

    class Progress(BaseCallback):
        def _on_step(self) -> bool:
            nonlocal next_save
            bar.update(self.training_env.num_envs)
            infos = self.locals.get("infos", [])
            count_episode_ends(infos, self.locals.get("dones", []), counters)
            for info in infos:
                if "safety_intervened" in info:
                    counters["filtered_steps"] += 1
                    counters["interventions"] += int(info["safety_intervened"])
                    counters["correction_sum"] += float(info["safety_correction"])
            if self.num_timesteps >= next_save:
                next_save += cfg.save_every
                _log_row()
                save_checkpoint(out, self.num_timesteps, write_ck)
            return True

    def _log_row() -> None:
        if log.last_step == str(model.num_timesteps):
            return  # this step is logged already (a save point at the very end, or a resumed finished run)
        buf = list(model.ep_info_buffer)
        rets = [e["r"] for e in buf]
        succ = [float(e.get("is_success", 0.0)) for e in buf]
        rate = counters["interventions"] / max(counters["filtered_steps"], 1)
        log.write(step=model.num_timesteps, episodes=len(buf), mean_return=np.mean(rets) if rets else "",
                  success_rate=np.mean(succ) if succ else "", intervention_rate=rate if cfg.safety_filter else "",
                  training_episodes=counters.get("episodes_done", 0), training_faults=sum(faults.values()),
                  steps_per_s=(model.num_timesteps - start_steps) / max(time.perf_counter() - t0, 1e-9))
        if rets:
            bar.set_postfix(ret=f"{np.mean(rets):.1f}", succ=f"{np.mean(succ):.2f}")

    if not resume:
        save_checkpoint(out, 0, write_ck)  # the initial policy, for before/after comparisons
    remaining = cfg.steps - model.num_timesteps
    ends_at = steps_that_run(cfg, model.num_timesteps)
    if ends_at > cfg.steps:  # SB3 trains whole rollouts: say how many steps run (config.json keeps --steps)
        print(f"vitreo train {cfg.algo}: note: --steps {cfg.steps} ends at step {ends_at}: {steps_unit(cfg)[1]}",
              file=sys.stderr)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=Progress(), reset_num_timesteps=False, progress_bar=False)
    _log_row()
    save_checkpoint(out, model.num_timesteps, write_ck)
    bar.close()
    log.close()
    venv.close()
    result = {"run": str(out), "steps": int(model.num_timesteps), "workers": resolved_workers(cfg),
              "steps_per_s": (model.num_timesteps - start_steps) / max(time.perf_counter() - t0, 1e-9),
              "training_episodes": counters.get("episodes_done", 0), "training_faults": dict(sorted(faults.items()))}
    write_json(out / "training_faults.json", {"episodes": counters.get("episodes_done", 0),
                                              "faults": dict(sorted(faults.items()))})
    if cfg.safety_filter:
        result["safety_filter"] = {
            "steps": counters["filtered_steps"], "interventions": counters["interventions"],
            "intervention_rate": counters["interventions"] / max(counters["filtered_steps"], 1),
            "mean_correction": counters["correction_sum"] / max(counters["interventions"], 1)}
        write_json(out / "safety_filter.json", result["safety_filter"])
    return result
