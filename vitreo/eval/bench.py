"""``vitreo bench env``: the environment's overhead over raw MuJoCo, and the expert's compute time.

Both figures are measured in the same run on the same compiled model, so the ratio does not depend on
how fast the machine is.
"""

from __future__ import annotations

import json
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
