"""``vitreo bench env``: the environment's overhead over raw MuJoCo, and the expert's compute time.

Both figures are measured in the same run on the same compiled model, so the ratio does not depend on
how fast the machine is.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path

import mujoco
import numpy as np

from vitreo.eval.config import BenchBenchmarkConfig, BenchEnvConfig, BenchDemosConfig, BenchTrainConfig  # noqa: F401  (the configuration of this entry point)
import vitreo.envs as venvs
from vitreo.policies import make_expert

GOAL_ENV_OVER_RAW = 0.9  # issue #16 (was 0.5, issue #2): env.step physics throughput >= 0.9 of raw mj_step
GOAL_EXPERT_P99_MS = 0.1  # issues #2, #16: analytic controller p99 <= 0.1 ms per control step




ENV_ROUNDS = 8  # env.step and raw mj_step are timed in alternating rounds (see run)


def run(cfg: BenchEnvConfig) -> dict:
    """env.step physics steps/s over raw ``mj_step`` steps/s on the same compiled model, and the expert's
    ``act()`` time per control step.

    The two are timed in :data:`ENV_ROUNDS` alternating rounds (env, raw, env, raw, ...) of
    ``control_steps / ENV_ROUNDS`` control steps each, so that both see the same machine load (the other
    processes of a shared machine); ``env_over_raw`` is the median of the rounds' ratios (the totals'
    ratio is ``env_over_raw_total``)."""
    env = venvs.make(cfg.env_id)
    base = env.unwrapped
    rng = np.random.default_rng(cfg.seed)
    # gentle random joint commands: enough to exercise the dynamics without ending episodes early
    actions = rng.uniform(-0.05, 0.05, size=(cfg.control_steps, *env.action_space.shape)).astype(np.float32)
    # the stage commands held at zero: the tool change starts with the tool in the eye, where any stage
    # motion is its stage_moved_with_tool_inserted fault, so random stage commands ended its episodes
    # after 3.6 steps on average and the figure timed resets (1,096 in 4,000 steps) instead of steps
    stage = [i for i, n in enumerate(base.ACTION_NAMES[base.action_mode]) if n.startswith("stage_")]
    actions[:, stage] = 0.0
    env.reset(seed=cfg.seed)
    for a in actions[:50]:
        env.step(a)  # warm-up
    env.reset(seed=cfg.seed)
    raw = mujoco.MjData(base.model)
    mujoco.mj_resetDataKeyframe(base.model, raw, 0)
    mujoco.mj_step(base.model, raw, nstep=100)  # warm-up
    resets = 0
    env_time = raw_time = 0.0
    ratios, cpu_ratios = [], []
    for chunk in np.array_split(actions, min(ENV_ROUNDS, len(actions))):
        t0, c0 = time.perf_counter(), time.thread_time()
        for a in chunk:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
                resets += 1
        te, ce = time.perf_counter() - t0, time.thread_time() - c0
        t0, c0 = time.perf_counter(), time.thread_time()
        mujoco.mj_step(base.model, raw, nstep=len(chunk) * base.n_substeps)
        tr, cr = time.perf_counter() - t0, time.thread_time() - c0
        env_time, raw_time = env_time + te, raw_time + tr
        ratios.append(tr / te)  # (physics steps / te) / (physics steps / tr)
        cpu_ratios.append(cr / ce if ce > 0 else float("nan"))
    physics_steps = cfg.control_steps * base.n_substeps
    env_sps = physics_steps / env_time
    raw_sps = physics_steps / raw_time

    expert = make_expert(cfg.env_id, env)
    times, cpu_times = [], []
    for ep in range(cfg.expert_episodes):
        obs, _ = env.reset(seed=cfg.seed + ep)
        while True:
            t, c = time.perf_counter_ns(), time.thread_time_ns()
            a = expert.act(obs)
            cpu_times.append(time.thread_time_ns() - c)
            times.append(time.perf_counter_ns() - t)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
    env.close()
    ms = np.asarray(times) / 1e6
    cpu_ms = np.asarray(cpu_times) / 1e6
    result = {
        "bench": "env",
        "env_id": cfg.env_id,
        "config": asdict(cfg),
        "env_physics_steps_per_s": env_sps,
        "raw_mj_step_steps_per_s": raw_sps,
        "env_over_raw": float(np.median(ratios)),
        "env_over_raw_total": env_sps / raw_sps,
        "env_over_raw_rounds": [round(x, 4) for x in ratios],
        # the same ratio on the thread's CPU time: what the steps cost, not counting the time other
        # processes of a shared machine held the core (the figure the goal is judged on)
        "env_over_raw_cpu": float(np.nanmedian(cpu_ratios)),
        "env_over_raw_cpu_rounds": [round(x, 4) for x in cpu_ratios],
        "env_over_raw_goal": GOAL_ENV_OVER_RAW,
        "substeps_per_control_step": base.n_substeps,
        "resets_during_run": resets,
        "expert_act_ms": {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                          "mean": float(ms.mean()), "n": int(ms.size)},
        # act()'s CPU time (the thread's): its compute, without preemption by other processes (judged)
        "expert_act_cpu_ms": {"p50": float(np.percentile(cpu_ms, 50)), "p99": float(np.percentile(cpu_ms, 99)),
                              "mean": float(cpu_ms.mean()), "n": int(cpu_ms.size)},
        "expert_p99_goal_ms": GOAL_EXPERT_P99_MS,
    }
    result["goals_met"] = bool(result["env_over_raw_cpu"] >= GOAL_ENV_OVER_RAW
                               and result["expert_act_cpu_ms"]["p99"] <= GOAL_EXPERT_P99_MS)
    return result


def run_env(cfg: BenchEnvConfig) -> dict:
    """``vitreo bench env``: :func:`run` for ``cfg.env_id``, or with ``cfg.all_envs`` for every registered
    environment in turn: ``{"bench": "env", "envs": [result, ...], "goals_met"}``."""
    if not cfg.all_envs:
        venvs.check_env_id(cfg.env_id)
        return run(cfg)
    results = []
    for env_id in venvs.ENV_IDS:
        results.append(run(BenchEnvConfig(**{**asdict(cfg), "env_id": env_id, "all_envs": False})))
    return {"bench": "env", "config": asdict(cfg), "envs": results,
            "env_over_raw_goal": GOAL_ENV_OVER_RAW, "expert_p99_goal_ms": GOAL_EXPERT_P99_MS,
            "goals_met": all(r["goals_met"] for r in results)}


def format_env(r: dict) -> str:
    if "envs" not in r:
        return format_result(r)
    rows = [f"vitreo bench env --all ({len(r['envs'])} environments)",
            f"  {'':34s} {'env / raw':>17s} {'act() p50 / p99 ms':>35s}",
            f"  {'environment':34s} {'CPU':>8s} {'wall':>8s} {'CPU':>17s} {'wall':>17s}",
            *(f"  {e['env_id']:34s} {e['env_over_raw_cpu']:8.3f} {e['env_over_raw']:8.3f} "
              f"{e['expert_act_cpu_ms']['p50']:8.4f} {e['expert_act_cpu_ms']['p99']:8.4f} "
              f"{e['expert_act_ms']['p50']:8.4f} {e['expert_act_ms']['p99']:8.4f}" for e in r["envs"]),
            f"  goals (on CPU time): env/raw >= {r['env_over_raw_goal']}, act() p99 <= {r['expert_p99_goal_ms']} ms; "
            f"met: {'yes' if r['goals_met'] else 'NO'}"]
    return "\n".join(rows)


def format_result(r: dict) -> str:
    e = r["expert_act_ms"]
    return "\n".join([
        f"vitreo bench env — {r['env_id']}",
        f"  env.step physics steps/s : {r['env_physics_steps_per_s']:,.0f}",
        f"  raw mj_step steps/s      : {r['raw_mj_step_steps_per_s']:,.0f}",
        f"  ratio env / raw, CPU time: {r['env_over_raw_cpu']:.3f}   (goal >= {r['env_over_raw_goal']}; wall clock "
        f"{r['env_over_raw']:.3f})",
        f"  expert act() p50 / p99   : {r['expert_act_cpu_ms']['p50']:.4f} / {r['expert_act_cpu_ms']['p99']:.4f} ms "
        f"CPU time (goal p99 <= {r['expert_p99_goal_ms']} ms); wall clock {e['p50']:.4f} / {e['p99']:.4f} ms",
        f"  goals met                : {'yes' if r['goals_met'] else 'NO'}",
    ])


# ----------------------------------------------------------------------------------------------- demos
GOAL_DEMOS_SPEEDUP = 1.6  # issue #3: 2 workers vs 1 on 2 cores
GOAL_WRITTEN_OVER_ROLLOUT = 0.5  # issue #16: written state-only frames/s / expert rollout frames/s




def run_demos(cfg: BenchDemosConfig) -> dict:
    """Throughput of demonstration generation, measured side by side in one process."""
    import shutil
    import tempfile

    from vitreo.datasets.demos import DemosConfig, _run_range
    from vitreo.datasets.demos import run as run_demos_job
    from vitreo.datasets.rollout import record_episode

    import lerobot.datasets.aggregate  # noqa: F401  (import cost is paid before any timing)

    tmp = Path(tempfile.mkdtemp(prefix="vitreo-bench-demos-"))
    try:
        env = venvs.make(cfg.env_id)
        expert = make_expert(cfg.env_id, env)
        t0 = time.perf_counter()
        frames = sum(record_episode(env, expert, cfg.seed + i, i).length for i in range(cfg.rollout_episodes))
        rollout_fps = frames / (time.perf_counter() - t0)
        env.close()

        def written_fps(obs: str, n: int) -> float:
            root = tmp / f"write-{obs}"
            c = DemosConfig(env_id=cfg.env_id, episodes=n, root=str(root), obs=obs, seed=cfg.seed, progress=False)
            _run_range(c, root, [0])  # warm-up: first dataset creation, encoder start-up
            shutil.rmtree(root)
            t = time.perf_counter()
            _run_range(c, root, list(range(n)))
            dt = time.perf_counter() - t
            from vitreo.datasets.store import read_sidecar

            return sum(e["length"] for e in read_sidecar(root)["episodes"]) / dt

        state_fps = written_fps("state", cfg.state_episodes)
        pixel_fps = written_fps("pixels", cfg.pixel_episodes)

        times = {}
        for k in (1, 2):
            root = tmp / f"workers-{k}"
            t = time.perf_counter()
            s = run_demos_job(DemosConfig(env_id=cfg.env_id, episodes=cfg.speedup_episodes, root=str(root),
                                          workers=k, seed=cfg.seed, progress=False))
            times[k] = time.perf_counter() - t
            assert s["episodes"] == cfg.speedup_episodes
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    r = {
        "bench": "demos",
        "env_id": cfg.env_id,
        "config": asdict(cfg),
        "rollout_frames_per_s": rollout_fps,
        "written_state_frames_per_s": state_fps,
        "written_video_frames_per_s": pixel_fps,
        "written_state_over_rollout": state_fps / rollout_fps,
        "written_state_over_rollout_goal": GOAL_WRITTEN_OVER_ROLLOUT,
        "workers_1_seconds": times[1],
        "workers_2_seconds": times[2],
        "speedup_2_over_1": times[1] / times[2],
        "speedup_goal": GOAL_DEMOS_SPEEDUP,
        "cpu_count": os.cpu_count(),
    }
    r["goals_met"] = bool(r["speedup_2_over_1"] >= GOAL_DEMOS_SPEEDUP
                          and r["written_state_over_rollout"] >= GOAL_WRITTEN_OVER_ROLLOUT)
    return r


def format_demos(r: dict) -> str:
    return "\n".join([
        f"vitreo bench demos — {r['env_id']} ({r['cpu_count']} CPUs)",
        f"  expert rollout, no writing      : {r['rollout_frames_per_s']:,.0f} frames/s",
        f"  written, state only             : {r['written_state_frames_per_s']:,.0f} frames/s "
        f"({r['written_state_over_rollout']:.3f} of the rollout; goal >= {r['written_state_over_rollout_goal']})",
        f"  written, 128x128 video          : {r['written_video_frames_per_s']:,.0f} frames/s",
        f"  {r['config']['speedup_episodes']} episodes, 1 worker / 2 workers : {r['workers_1_seconds']:.1f} s / "
        f"{r['workers_2_seconds']:.1f} s -> speed-up {r['speedup_2_over_1']:.2f} (goal >= {r['speedup_goal']})",
    ])


# ----------------------------------------------------------------------------------------------- train
GOAL_BC_DATA_WAIT = 0.1  # issue #4: fraction of BC step time spent waiting for data
# issue #4's goal for SB3 PPO steps/s on our reach task / on gymnasium's Reacher-v5. Issue #16 retired it (it
# compared a task with 1 kHz physics with one of 100 Hz): the ratio is reported, per control step and per
# physics step, as information and no longer counts towards goals_met
RETIRED_GOAL_PPO_RATIO = 0.8
GOAL_PPO_WORKERS_SPEEDUP = 1.6  # issue #16: PPO steps/s, one env process per core / one process, on 2 cores




def _with_substeps(env_fn, n_substeps: int):
    """``env_fn`` whose environment integrates ``n_substeps`` physics steps per control step."""
    def thunk():
        env = env_fn()
        env.unwrapped.n_substeps = n_substeps
        return env
    return thunk


def _ppo_steps_per_s(env_fns, steps: int, seed: int, warmup: int = 2048, workers: int = 1,
                     timing: dict | None = None) -> float:
    """SB3 PPO environment steps/s with vitreo's PPO settings (``vitreo train ppo``: VecNormalize, the same
    hyper-parameters and torch thread count; the environments in this process, DummyVecEnv, or in
    ``workers`` processes), timed after a warm-up."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from vitreo.train.sb3 import SB3Config, _new_model
    from vitreo.train.vec_env import grouped_subproc_vec_env

    torch.set_num_threads(SB3Config.torch_threads)
    vec = DummyVecEnv(env_fns) if workers == 1 else grouped_subproc_vec_env(env_fns, workers)
    venv = VecNormalize(vec, norm_obs=True, norm_reward=False, clip_obs=10.0)
    model = _new_model(SB3Config(algo="ppo", seed=seed), venv)
    assert isinstance(model, PPO)
    model.learn(total_timesteps=warmup)  # warm-up (first rollouts, lazy initialisations)
    start = model.num_timesteps  # PPO collects whole rollouts: this may exceed ``warmup``
    env_s = [0.0]

    def timed(fn):
        def call(*args):
            t0 = time.perf_counter()
            out = fn(*args)
            env_s[0] += time.perf_counter() - t0
            return out
        return call

    if timing is not None:  # the time spent stepping the environments (VecNormalize calls these two)
        vec.step_async, vec.step_wait = timed(vec.step_async), timed(vec.step_wait)
    t = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    dt = time.perf_counter() - t
    n = model.num_timesteps - start
    venv.close()
    if timing is not None:
        timing.setdefault("env_s", []).append(env_s[0])
        timing.setdefault("total_s", []).append(dt)
    return n / dt


# the context lerobot-train reads per sample here: Diffusion's horizons as the README's rows set them
# (2 observation steps, 16 actions from one step back; ACT's chunk of 1 reads a subset of this)
READER_HORIZON_STEPS = {"observation.state": range(-1, 1), "action": range(-1, 15)}


def lerobot_reader_rates(root: Path, samples: int = 300, rounds: int = 3, seed: int = 0) -> dict:
    """Training samples per second that LeRobot's dataset gives with its own reader and with vitreo's cached
    columns (``vitreo.train.lerobot_entry``), in alternating rounds over the same seeded random indices;
    each side's figure is its best round. The cached side's one-off column read is timed apart."""
    from lerobot.datasets import dataset_reader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from vitreo.datasets.store import read_sidecar
    from vitreo.train.lerobot_entry import install_column_cache

    import json

    fps = json.loads((Path(root) / "meta" / "info.json").read_text())["fps"]
    horizons = {k: [i / fps for i in r] for k, r in READER_HORIZON_STEPS.items()}
    repo = read_sidecar(root).get("repo_id", "local/bench")
    cls = dataset_reader.DatasetReader
    original, getstate = cls._query_hf_dataset, cls.__dict__.get("__getstate__")  # restored at the end
    rates: dict[str, list[float]] = {"lerobot": [], "cached": []}
    first_read = []
    try:
        for _ in range(rounds):
            for reader in ("lerobot", "cached"):
                dataset_reader.DatasetReader._query_hf_dataset = original
                if reader == "cached":
                    install_column_cache()
                ds = LeRobotDataset(repo, root=root, delta_timestamps=horizons)
                idx = np.random.default_rng(seed).integers(0, len(ds), samples)
                if reader == "cached":
                    t = time.perf_counter()
                    ds[int(idx[0])]  # reads the queried columns once
                    first_read.append(time.perf_counter() - t)
                t = time.perf_counter()
                for i in idx:
                    ds[int(i)]
                rates[reader].append(samples / (time.perf_counter() - t))
    finally:
        cls._query_hf_dataset = original
        if getstate is not None:
            cls.__getstate__ = getstate
        elif "__getstate__" in cls.__dict__:
            del cls.__getstate__  # the cached reader's: pickled readers would carry it to other processes
    return {"lerobot_reader_samples_per_s": max(rates["lerobot"]),
            "cached_reader_samples_per_s": max(rates["cached"]),
            "reader_speedup": max(rates["cached"]) / max(rates["lerobot"]),
            "cached_reader_first_read_s": min(first_read), "reader_rounds": rates,
            "reader_dataset_frames": len(ds)}


def run_train(cfg: BenchTrainConfig) -> dict:
    """BC throughput and data-wait share; PPO steps/s on our task vs Reacher-v5 with the same settings."""
    import shutil
    import tempfile

    import gymnasium as gym
    import torch
    from stable_baselines3.common.monitor import Monitor

    from vitreo.datasets.demos import DemosConfig
    from vitreo.datasets.demos import run as run_demos_job
    from vitreo.train.bc import BCConfig
    from vitreo.train.bc import train as train_bc
    from vitreo.train.sb3 import SB3Config, make_env_fn, resolved_workers

    if cfg.ppo_rounds < 1 or cfg.ppo_steps < 1:
        raise ValueError("ppo_rounds and ppo_steps must be at least 1")
    if any(int(n) < 1 for n in cfg.substeps_sweep):
        raise ValueError(f"substeps_sweep entries must be at least 1, got {list(cfg.substeps_sweep)}")
    workers = resolved_workers(SB3Config(algo="ppo", env_id=cfg.env_id, workers=cfg.workers))
    if cfg.scaling_only:
        return _run_scaling(cfg, workers)
    tmp = Path(tempfile.mkdtemp(prefix="vitreo-bench-train-"))
    threads = torch.get_num_threads()
    try:
        run_demos_job(DemosConfig(env_id=cfg.env_id, episodes=cfg.demo_episodes, root=str(tmp / "demos"),
                                  workers=2, seed=cfg.seed, progress=False))
        bc = train_bc(BCConfig(dataset=str(tmp / "demos"), out=str(tmp / "bc"), steps=cfg.bc_steps,
                               save_every=cfg.bc_steps, progress=False))
        reader = lerobot_reader_rates(tmp / "demos", cfg.reader_samples, cfg.ppo_rounds, cfg.seed)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    sb3cfg = SB3Config(algo="ppo", env_id=cfg.env_id, seed=cfg.seed)

    def reacher(i):
        def thunk():
            env = Monitor(gym.make("Reacher-v5"))
            env.reset(seed=cfg.seed + i)
            return env
        return thunk

    ours_rounds, theirs_rounds, workers_rounds = [], [], []
    timing: dict = {}
    sweep_rounds: dict[int, list[float]] = {int(n): [] for n in cfg.substeps_sweep}
    try:
        for _ in range(cfg.ppo_rounds):
            ours_rounds.append(_ppo_steps_per_s([make_env_fn(sb3cfg, i) for i in range(sb3cfg.n_envs)],
                                                cfg.ppo_steps, cfg.seed, cfg.ppo_warmup, timing=timing))
            workers_rounds.append(_ppo_steps_per_s([make_env_fn(sb3cfg, i) for i in range(sb3cfg.n_envs)],
                                                   cfg.ppo_steps, cfg.seed, cfg.ppo_warmup, workers=workers))
            for n, rounds in sweep_rounds.items():
                rounds.append(_ppo_steps_per_s([_with_substeps(make_env_fn(sb3cfg, i), n)
                                                for i in range(sb3cfg.n_envs)], cfg.ppo_steps, cfg.seed,
                                               cfg.ppo_warmup))
            theirs_rounds.append(_ppo_steps_per_s([reacher(i) for i in range(sb3cfg.n_envs)], cfg.ppo_steps,
                                                  cfg.seed, cfg.ppo_warmup))
    finally:
        torch.set_num_threads(threads)
    ours, theirs = max(ours_rounds), max(theirs_rounds)
    r = {
        "bench": "train",
        "env_id": cfg.env_id,
        "config": asdict(cfg),
        "bc_samples_per_s": bc["samples_per_s"],
        "bc_data_wait_fraction": bc["data_wait_fraction"],
        "bc_data_wait_goal": GOAL_BC_DATA_WAIT,
        "ppo_steps_per_s_ours": ours,
        "ppo_steps_per_s_reacher_v5": theirs,
        "ppo_ratio": ours / theirs,
        "ppo_ratio_retired_goal": RETIRED_GOAL_PPO_RATIO,
        "ppo_rounds_ours": ours_rounds,
        "ppo_rounds_reacher_v5": theirs_rounds,
        "ppo_round_ratios": [a / b for a, b in zip(ours_rounds, theirs_rounds)],
        "ppo_settings": f"PPO MlpPolicy, {sb3cfg.n_envs} envs (DummyVecEnv + VecNormalize), n_steps 256, "
                        f"batch 256, 4 epochs, CPU, {SB3Config.torch_threads} torch thread(s); best of "
                        f"{cfg.ppo_rounds} alternating rounds of {cfg.ppo_steps} steps",
    }
    r.update(_scaling_result(ours_rounds, workers_rounds, workers, timing))
    r.update(reader)
    env, theirs_env = venvs.make(cfg.env_id), gym.make("Reacher-v5")
    r["substeps_shipped"], r["reacher_v5_frame_skip"] = env.unwrapped.n_substeps, theirs_env.unwrapped.frame_skip
    env.close()
    theirs_env.close()
    # physics steps per second, ours / Reacher-v5's: each control step integrates that many physics steps
    r["ppo_ratio_per_physics_step"] = r["ppo_ratio"] * r["substeps_shipped"] / r["reacher_v5_frame_skip"]
    if sweep_rounds:
        r["substeps_sweep"] = {str(n): {"ppo_steps_per_s": max(v), "ppo_ratio": max(v) / theirs}
                               for n, v in sweep_rounds.items()}
    r["goals_met"] = bool(r["bc_data_wait_fraction"] <= GOAL_BC_DATA_WAIT
                          and r["ppo_workers_speedup"] >= GOAL_PPO_WORKERS_SPEEDUP)
    return r


def _scaling_rounds(cfg: BenchTrainConfig, workers: int) -> tuple[list[float], list[float], dict]:
    """PPO steps/s on our task with the environments in one process and in ``workers`` processes, in
    ``cfg.ppo_rounds`` alternating rounds, and the one-process runs' environment and total times."""
    from vitreo.train.sb3 import SB3Config, make_env_fn

    sb3cfg = SB3Config(algo="ppo", env_id=cfg.env_id, seed=cfg.seed)
    one, many = [], []
    timing: dict = {}
    for _ in range(cfg.ppo_rounds):
        for k, out in ((1, one), (workers, many)):
            out.append(_ppo_steps_per_s([make_env_fn(sb3cfg, i) for i in range(sb3cfg.n_envs)], cfg.ppo_steps,
                                        cfg.seed, cfg.ppo_warmup, workers=k, timing=timing if k == 1 else None))
    return one, many, timing


def _scaling_result(one: list[float], many: list[float], workers: int, timing: dict | None = None) -> dict:
    """The scaling figures, with Amdahl's bound: where a share ``e`` of one process's time steps the
    environments and the rest (the policy's forward passes, the rollout buffer, the updates) runs in the
    training process, ``workers`` processes can at best divide ``e`` by ``workers``."""
    r = {"ppo_workers": workers, "ppo_steps_per_s_1_worker": max(one),
         "ppo_steps_per_s_workers": max(many), "ppo_workers_speedup": max(many) / max(one),
         "ppo_workers_speedup_goal": GOAL_PPO_WORKERS_SPEEDUP, "ppo_rounds_1_worker": one,
         "ppo_rounds_workers": many, "cpu_count": os.cpu_count()}
    if timing and timing.get("total_s"):
        e = sum(timing["env_s"]) / sum(timing["total_s"])
        r["ppo_env_share_1_worker"] = e
        r["ppo_workers_speedup_bound"] = 1.0 / ((1.0 - e) + e / workers)
    return r


def _run_scaling(cfg: BenchTrainConfig, workers: int) -> dict:
    import torch

    threads = torch.get_num_threads()
    try:
        one, many, timing = _scaling_rounds(cfg, workers)
    finally:
        torch.set_num_threads(threads)
    r = {"bench": "train", "env_id": cfg.env_id, "config": asdict(cfg), **_scaling_result(one, many, workers, timing)}
    r["goals_met"] = bool(r["ppo_workers_speedup"] >= GOAL_PPO_WORKERS_SPEEDUP)
    return r


def _format_scaling(r: dict) -> list[str]:
    return [f"  SB3 PPO steps/s, {r['ppo_workers']} env processes / 1 : {r['ppo_steps_per_s_workers']:,.0f} / "
            f"{r['ppo_steps_per_s_1_worker']:,.0f} = {r['ppo_workers_speedup']:.3f}   "
            f"(goal >= {r['ppo_workers_speedup_goal']} on 2 cores; {r['cpu_count']} CPUs)",
            *([f"  one process: {r['ppo_env_share_1_worker']:.2f} of the time steps the envs -> at most "
               f"{r['ppo_workers_speedup_bound']:.2f} with {r['ppo_workers']} env processes (Amdahl)"]
              if "ppo_workers_speedup_bound" in r else [])]


def format_train(r: dict) -> str:
    if "bc_samples_per_s" not in r:  # --scaling-only
        return "\n".join([f"vitreo bench train — {r['env_id']} (PPO worker scaling only)", *_format_scaling(r),
                          f"  goals met                       : {'yes' if r['goals_met'] else 'NO'}"])
    return "\n".join([
        f"vitreo bench train — {r['env_id']}",
        f"  BC samples/s                    : {r['bc_samples_per_s']:,.0f}",
        f"  BC share of step time on data   : {r['bc_data_wait_fraction']:.3f}   (goal <= {r['bc_data_wait_goal']})",
        *([f"  LeRobot training samples/s (act / diffusion), vitreo's cached columns / LeRobot's reader : "
           f"{r['cached_reader_samples_per_s']:,.0f} / {r['lerobot_reader_samples_per_s']:,.0f} = "
           f"{r['reader_speedup']:.1f}x (the columns' one-off read {r['cached_reader_first_read_s']:.2f} s, "
           f"{r['reader_dataset_frames']:,} frames)"] if "reader_speedup" in r else []),
        f"  SB3 PPO steps/s, ours / Reacher-v5 : {r['ppo_steps_per_s_ours']:,.0f} / "
        f"{r['ppo_steps_per_s_reacher_v5']:,.0f} = {r['ppo_ratio']:.3f} per control step, "
        f"{r['ppo_ratio_per_physics_step']:.2f} per physics step ({r['substeps_shipped']} vs "
        f"{r['reacher_v5_frame_skip']} physics steps per control step; information: issue #16 retired the goal "
        f"of >= {r['ppo_ratio_retired_goal']} per control step)",
        f"  per round: {', '.join(f'{x:.3f}' for x in r['ppo_round_ratios'])}",
        f"  ({r['ppo_settings']})",
        *_format_scaling(r),
        *([f"  diagnostic, physics substeps per control step (shipped: {r['substeps_shipped']}) -> ratio: "
           + ", ".join(f"{n}: {v['ppo_ratio']:.3f}" for n, v in r["substeps_sweep"].items())]
          if r.get("substeps_sweep") else []),
        f"  goals met                       : {'yes' if r['goals_met'] else 'NO'}",
    ])


# ------------------------------------------------------------------------------------------- benchmark
GOAL_BENCHMARK_SPEEDUP = 1.6  # issue #18: quick suite, --backend ray --workers 2 over --backend local, 2 cores
GOAL_RAY_OVERHEAD = 0.02  # issue #18: Ray's scheduling time per cell (submit -> start, end -> result) / cell time


def same_figures(a: Path, b: Path) -> list[str]:
    """The (cell, seed) folders whose ``eval/metrics.json`` differ between two benchmark folders: every
    figure, per-episode entries included (timings are not in metrics.json; the folders' own paths are
    ignored)."""
    import json

    def figures(path: Path, root: Path) -> dict:
        # the policy's run folder (and where its training region was read from) name the benchmark folder
        return json.loads(path.read_text().replace(str(root.resolve()), "<out>"))

    diff = []
    for m in sorted((a / "cells").glob("*/seed-*/eval/metrics.json")):
        rel = m.relative_to(a)
        other = b / rel
        if not other.is_file() or figures(m, a) != figures(other, b):
            diff.append(str(rel.parent.parent))
    return diff


def _tasks(timing: dict) -> list[dict]:
    """The finished tasks of a suite run's ``timing.json``: every (cell, seed) and every set of demonstrations."""
    tasks = [dict(c, task=f"{c['cell']} seed {c['seed']}") for c in timing["cells"]]
    tasks += [dict(d, task=f"demos {k}") for k, d in timing["demos"].items()]
    return [t for t in tasks if t.get("status") == "finished" and "started" in t and "ended" in t]


def speedup_anatomy(local_timing: dict, ray_timing: dict, local_s: float, ray_s: float, workers: int) -> dict:
    """Where the Ray run's wall time goes, against the local run's, and the speed-ups two idealisations allow.

    - ``*_task_s``: the tasks' own time summed (a worker's first task includes its imports of torch and
      LeRobot, which the local run pays once); ``*_outside_tasks_s``: the wall time in which no task ran
      (vitreo's set-up and report, Ray's start-up, its first worker's start, its shut-down, idle workers).
    - ``speedup_bound_serial``: the local run's task time spread perfectly over ``workers`` with the local
      run's serial part unchanged (Amdahl's law; what a backend without start-up costs or duplicated
      imports could reach).
    - ``speedup_bound_ray_costs``: the Ray run's own task time spread perfectly over the workers, its time
      outside the busy span (first task start to last task end) unchanged: what a perfect schedule would
      give with this run's costs. A measured speed-up near it says the schedule is not what is lost."""
    lt, rt = _tasks(local_timing), _tasks(ray_timing)
    local_task = sum(t["ended"] - t["started"] for t in lt)
    ray_task = sum(t["ended"] - t["started"] for t in rt)
    first_start = min((t["started"] for t in rt), default=float("nan"))
    busy_span = max((t["ended"] for t in rt), default=float("nan")) - first_start
    first_submit = min((t["submitted"] for t in rt if "submitted" in t), default=float("nan"))
    serial = local_s - local_task
    ray_outside = ray_s - busy_span
    return {
        "local_task_s": local_task, "local_outside_tasks_s": serial,
        "ray_task_s": ray_task, "ray_busy_span_s": busy_span, "ray_outside_tasks_s": ray_outside,
        "ray_init_s": ray_timing.get("ray_init_s"), "ray_first_worker_start_s": first_start - first_submit,
        "ray_shutdown_s": ray_timing.get("ray_shutdown_s"),
        "setup_and_report_local_s": local_s - local_timing["wall_s"],
        "setup_and_report_ray_s": ray_s - ray_timing["wall_s"],
        "speedup_bound_serial": local_s / (serial + local_task / workers),
        "speedup_bound_ray_costs": local_s / (ray_outside + ray_task / workers),
    }


def run_benchmark(cfg: BenchBenchmarkConfig) -> dict:
    """Wall time of a suite (default: the quick one) on Ray with ``ray_workers`` workers against the local
    backend, each in a fresh temporary folder, and Ray's scheduling overhead per task (each (cell, seed) and
    each set of demonstrations): the time from submitting it to its function starting plus from its end to
    the driver having its result, over the task's own time. A worker's first task includes the start of
    the worker process (and its imports up to the task's module)."""
    import json
    import shutil
    import tempfile

    from vitreo.eval.benchmark import run as run_suite
    from vitreo.eval.config import BenchmarkConfig

    tmp = Path(tempfile.mkdtemp(prefix="vitreo-bench-benchmark-"))
    try:
        common = dict(suite=cfg.suite, quick=cfg.suite is None, only=cfg.only, progress=False)
        t = time.perf_counter()
        local = run_suite(BenchmarkConfig(out=str(tmp / "local"), backend="local", workers=1, **common))
        local_s = time.perf_counter() - t
        t = time.perf_counter()
        ray_r = run_suite(BenchmarkConfig(out=str(tmp / "ray"), backend="ray", workers=cfg.ray_workers, **common))
        ray_s = time.perf_counter() - t
        timing = json.loads((tmp / "ray" / "timing.json").read_text())
        local_timing = json.loads((tmp / "local" / "timing.json").read_text())
        differ = same_figures(tmp / "local", tmp / "ray")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    per_cell = []
    for c in _tasks(timing):
        if "submitted" not in c:
            continue
        work = c["ended"] - c["started"]
        sched = (c["started"] - c["submitted"]) + (c["returned"] - c["ended"])
        per_cell.append({"task": c["task"], "cell_s": work, "scheduling_s": sched,
                         "overhead": sched / work if work > 0 else float("nan")})
    over = [p["overhead"] for p in per_cell]
    r = {"bench": "benchmark", "config": asdict(cfg), "cpu_count": os.cpu_count(),
         "local_workers_1_seconds": local_s, f"ray_workers_{cfg.ray_workers}_seconds": ray_s,
         "ray_init_seconds": timing.get("ray_init_s"),
         "speedup_ray_over_local": local_s / ray_s, "speedup_goal": GOAL_BENCHMARK_SPEEDUP,
         "ray_overhead_per_cell_median": float(np.median(over)) if over else None,
         "ray_overhead_per_cell_mean": float(np.mean(over)) if over else None,
         "ray_overhead_per_cell_max": float(np.max(over)) if over else None,
         "ray_overhead_total": (sum(p["scheduling_s"] for p in per_cell) / sum(p["cell_s"] for p in per_cell)
                                if per_cell else None),
         "ray_overhead_goal": GOAL_RAY_OVERHEAD, "per_cell": per_cell,
         "cells_finished_local": local["finished"], "cells_failed_local": local["failed"],
         "cells_finished_ray": ray_r["finished"], "cells_failed_ray": ray_r["failed"],
         "figures_differ": differ,
         "anatomy": speedup_anatomy(local_timing, timing, local_s, ray_s, cfg.ray_workers)}
    r["goals_met"] = bool(r["speedup_ray_over_local"] >= GOAL_BENCHMARK_SPEEDUP and over
                          and r["ray_overhead_per_cell_median"] <= GOAL_RAY_OVERHEAD)
    return r


def _format_anatomy(a: dict | None, workers: int) -> list[str]:
    if not a:
        return []
    return [
        f"  tasks' own time, local / ray    : {a['local_task_s']:.1f} s / {a['ray_task_s']:.1f} s (a Ray worker's "
        "first task imports torch and LeRobot again)",
        f"  time outside tasks, local / ray : {a['local_outside_tasks_s']:.1f} s / {a['ray_outside_tasks_s']:.1f} s "
        f"(Ray start-up {a['ray_init_s'] or 0:.1f}, first worker {a['ray_first_worker_start_s']:.1f}, shut-down "
        f"{a['ray_shutdown_s'] or 0:.1f}; set-up and report {a['setup_and_report_ray_s']:.1f})",
        f"  speed-up bounds, {workers} workers    : {a['speedup_bound_serial']:.2f} (the local run's tasks spread "
        f"perfectly, its serial part kept), {a['speedup_bound_ray_costs']:.2f} (the Ray run's tasks spread "
        "perfectly, its time outside them kept)",
    ]


def format_benchmark(r: dict) -> str:
    w = r["config"]["ray_workers"]
    med = r["ray_overhead_per_cell_median"]
    return "\n".join([
        f"vitreo bench benchmark ({r['cpu_count']} CPUs)",
        f"  suite, local 1 worker / ray {w} workers : {r['local_workers_1_seconds']:.1f} s / "
        f"{r[f'ray_workers_{w}_seconds']:.1f} s (Ray start-up {r['ray_init_seconds'] or 0:.1f} s) -> speed-up "
        f"{r['speedup_ray_over_local']:.2f} (goal >= {r['speedup_goal']})",
        "  Ray scheduling per cell, median / mean / max : "
        + (f"{med:.3f} / {r['ray_overhead_per_cell_mean']:.3f} / {r['ray_overhead_per_cell_max']:.3f} of the "
           f"cell's time (all cells: {r['ray_overhead_total']:.3f}; goal <= {r['ray_overhead_goal']})"
           if med is not None else "n/a"),
        *_format_anatomy(r.get("anatomy"), w),
        f"  cells finished local / ray: {r['cells_finished_local']} / {r['cells_finished_ray']}; figures that "
        f"differ: {', '.join(r['figures_differ']) or 'none'}",
        f"  goals met: {'yes' if r['goals_met'] else 'NO'}",
    ])
