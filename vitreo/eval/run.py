"""``vitreo eval``: run a policy on seeded episodes and write ``metrics.json`` and ``report.md``."""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

import vitreo.envs as venvs
from vitreo.eval.metrics import EpisodeRecord, summarize
from vitreo.policies import load_policy, make_policy


@dataclass
class EvalConfig:
    """Configuration of one evaluation run (saved as ``config.json`` next to its outputs)."""

    env_id: str = "vitreo/RetinalReach-iORBIS-v0"
    policy: str = "analytic"
    episodes: int = 50
    seed: int = 0
    out: str = "outputs/eval"
    env_kwargs: dict = field(default_factory=dict)
    progress: bool = True


def rollout(env, policy, seed: int, options: dict | None = None) -> EpisodeRecord:
    """Run one episode to its end and record it."""
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(seed)
    rec = EpisodeRecord(seed=seed, target_eye_mm=[round(x * 1e3, 4) for x in env.unwrapped.target_eye])
    control_dt = env.unwrapped.control_dt
    while True:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
        rec.add_step(info, reward)
        if terminated or truncated:
            break
    rec.finish(info, control_dt)
    return rec


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def run(cfg: EvalConfig) -> dict:
    """Evaluate ``cfg.policy`` on ``cfg.episodes`` seeded episodes; return the metrics dictionary."""
    if cfg.episodes < 1:
        raise ValueError("episodes must be at least 1")
    if cfg.env_id not in venvs.ENV_IDS:
        raise ValueError(f"unknown environment id {cfg.env_id!r}; known: {', '.join(sorted(venvs.ENV_IDS))}")
    policy, env_kwargs = None, dict(cfg.env_kwargs)
    if cfg.policy != "analytic":
        policy = load_policy(cfg.policy)
        env_kwargs.setdefault("obs_mode", policy.obs_mode)
    env = venvs.make(cfg.env_id, **env_kwargs)
    if policy is not None and hasattr(policy, "wrap_env"):
        env = policy.wrap_env(env)
    try:
        policy = policy or make_policy(cfg.policy, cfg.env_id, env)
        records = []
        seeds = range(cfg.seed, cfg.seed + cfg.episodes)
        for s in tqdm(seeds, desc=f"eval {cfg.policy}", unit="ep", disable=not cfg.progress):
            records.append(rollout(env, policy, s))
    finally:
        env.close()
    metrics = {"env_id": cfg.env_id, "policy": cfg.policy, "seed": cfg.seed, **summarize(records),
               "per_episode": [r.summary() for r in records]}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "config.json", json.dumps(asdict(cfg), indent=2))
    _atomic_write(out / "metrics.json", json.dumps(metrics, indent=2, allow_nan=True))
    report = render_report(metrics)
    _atomic_write(out / "report.md", report)
    return metrics


def _fmt(x: float, digits: int = 4) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def render_report(m: dict) -> str:
    """The Markdown report: one table of the summary metrics."""
    lo, hi = m["success_ci95"]
    rows = [
        ("episodes", str(m["episodes"])),
        ("success rate (95% Wilson CI)", f"{m['success_rate']:.3f} [{lo:.3f}, {hi:.3f}]"),
    ]
    for key, label in (("tip_error_mm", "final tip error [mm]"), ("rcm_error_mm", "RCM error [mm]"),
                       ("scleral_force_mN", "scleral force [mN]"), ("time_to_target_s", "time to target [s]")):
        s = m[key]
        rows.append((f"{label} mean / p95 / max", f"{_fmt(s['mean'])} / {_fmt(s['p95'])} / {_fmt(s['max'])}"))
    faults = ", ".join(f"{k}: {v}" for k, v in m["faults"].items()) or "none"
    rows.append(("faults", faults))
    rows.append(("mean return", _fmt(m["mean_return"], 2)))
    width = max(len(r[0]) for r in rows)
    lines = [f"# Evaluation: `{m['policy']}` on `{m['env_id']}`", "",
             f"Seeds {m['seed']} to {m['seed'] + m['episodes'] - 1}.", "",
             f"| {'metric'.ljust(width)} | value |", f"|{'-' * (width + 2)}|-------|"]
    lines += [f"| {k.ljust(width)} | {v} |" for k, v in rows]
    return "\n".join(lines) + "\n"
