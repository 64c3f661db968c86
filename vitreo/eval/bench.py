"""``vitreo bench env``: the environment's overhead over raw MuJoCo, and the expert's compute time.

Both figures are measured in the same run on the same compiled model, so the ratio does not depend on
how fast the machine is.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np

import vitreo.envs as venvs
from vitreo.policies import make_expert

GOAL_ENV_OVER_RAW = 0.5  # issue #2: env.step physics throughput >= half of raw mj_step
GOAL_EXPERT_P99_MS = 0.1  # issue #2: analytic controller p99 <= 0.1 ms per control step


@dataclass
class BenchEnvConfig:
    env_id: str = "vitreo/RetinalReach-iORBIS-v0"
    control_steps: int = 4000
    expert_episodes: int = 20
    seed: int = 0


def _raw_steps_per_s(model: mujoco.MjModel, n_steps: int) -> float:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_step(model, data, nstep=100)  # warm-up
    t0 = time.perf_counter()
    mujoco.mj_step(model, data, nstep=n_steps)
    return n_steps / (time.perf_counter() - t0)


def run(cfg: BenchEnvConfig) -> dict:
    env = venvs.make(cfg.env_id)
    base = env.unwrapped
    rng = np.random.default_rng(cfg.seed)
    # gentle random joint commands: enough to exercise the dynamics without ending episodes early
    actions = rng.uniform(-0.05, 0.05, size=(cfg.control_steps, *env.action_space.shape)).astype(np.float32)
    env.reset(seed=cfg.seed)
    for a in actions[:50]:
        env.step(a)  # warm-up
    env.reset(seed=cfg.seed)
    resets = 0
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
            resets += 1
    env_time = time.perf_counter() - t0
    physics_steps = cfg.control_steps * base.n_substeps
    env_sps = physics_steps / env_time
    raw_sps = _raw_steps_per_s(base.model, physics_steps)

    expert = make_expert(cfg.env_id, env)
    times = []
    for ep in range(cfg.expert_episodes):
        obs, _ = env.reset(seed=cfg.seed + ep)
        while True:
            t = time.perf_counter_ns()
            a = expert.act(obs)
            times.append(time.perf_counter_ns() - t)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
    env.close()
    ms = np.asarray(times) / 1e6
    result = {
        "bench": "env",
        "env_id": cfg.env_id,
        "config": asdict(cfg),
        "env_physics_steps_per_s": env_sps,
        "raw_mj_step_steps_per_s": raw_sps,
        "env_over_raw": env_sps / raw_sps,
        "env_over_raw_goal": GOAL_ENV_OVER_RAW,
        "substeps_per_control_step": base.n_substeps,
        "resets_during_run": resets,
        "expert_act_ms": {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                          "mean": float(ms.mean()), "n": int(ms.size)},
        "expert_p99_goal_ms": GOAL_EXPERT_P99_MS,
    }
    result["goals_met"] = bool(result["env_over_raw"] >= GOAL_ENV_OVER_RAW
                               and result["expert_act_ms"]["p99"] <= GOAL_EXPERT_P99_MS)
    return result


def format_result(r: dict) -> str:
    e = r["expert_act_ms"]
    return "\n".join([
        f"vitreo bench env — {r['env_id']}",
        f"  env.step physics steps/s : {r['env_physics_steps_per_s']:,.0f}",
        f"  raw mj_step steps/s      : {r['raw_mj_step_steps_per_s']:,.0f}",
        f"  ratio env / raw          : {r['env_over_raw']:.3f}   (goal >= {r['env_over_raw_goal']})",
        f"  expert act() p50 / p99   : {e['p50']:.4f} / {e['p99']:.4f} ms   (goal p99 <= {r['expert_p99_goal_ms']} ms)",
        f"  goals met                : {'yes' if r['goals_met'] else 'NO'}",
    ])


def write_json(r: dict, path: str) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(r, indent=2))


# ----------------------------------------------------------------------------------------------- demos
GOAL_DEMOS_SPEEDUP = 1.6  # issue #3: 2 workers vs 1 on 2 cores


@dataclass
class BenchDemosConfig:
    env_id: str = "vitreo/RetinalReach-iORBIS-v0"
    rollout_episodes: int = 20
    state_episodes: int = 20
    pixel_episodes: int = 4
    speedup_episodes: int = 100
    seed: int = 0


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
        "workers_1_seconds": times[1],
        "workers_2_seconds": times[2],
        "speedup_2_over_1": times[1] / times[2],
        "speedup_goal": GOAL_DEMOS_SPEEDUP,
        "cpu_count": os.cpu_count(),
    }
    r["goals_met"] = bool(r["speedup_2_over_1"] >= GOAL_DEMOS_SPEEDUP)
    return r


def format_demos(r: dict) -> str:
    return "\n".join([
        f"vitreo bench demos — {r['env_id']} ({r['cpu_count']} CPUs)",
        f"  expert rollout, no writing      : {r['rollout_frames_per_s']:,.0f} frames/s",
        f"  written, state only             : {r['written_state_frames_per_s']:,.0f} frames/s",
        f"  written, 128x128 video          : {r['written_video_frames_per_s']:,.0f} frames/s",
        f"  {r['config']['speedup_episodes']} episodes, 1 worker / 2 workers : {r['workers_1_seconds']:.1f} s / "
        f"{r['workers_2_seconds']:.1f} s -> speed-up {r['speedup_2_over_1']:.2f} (goal >= {r['speedup_goal']})",
    ])
