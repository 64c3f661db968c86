"""``vitreo analyze tool-change-repeatability``: repeatability of the iORBIS automatic instrument changer in
simulation (Chen et al. 2021, section 4.4, Table 5).

Runs the analytic expert of ``vitreo/ToolChange-iORBIS-v0`` over seeded changes (random start pose and start
instrument; the requests cycle over the holders, change i asking for instrument i mod 3, so that every holder
has its share of the changes: at least 2 each, the fewest a standard deviation needs, from
``--episodes`` 6 on) and, for each holder the requested instrument is picked up from, reports the
standard deviations of the tool-tip position over the repeated changes — σ(p_x), σ(p_y), σ(p_z),
σ(‖p_tip‖) as in the paper's Table 5 — two ways:

- ``seat``: the picked instrument's tip in the end effector's frame, relative to the nominal tool tip
  (where an ideally seated adapter puts it), measured right after the change is complete. This is the
  paper's measurement (the tip recorded with the robot back at one pose), free of the start-pose noise.
- ``final``: the tip's error from its goal (the start tip position, eye frame) when the change ends.

Also: success rate, time per change and the largest RCM error while the tool is inside the eye.

    uv run vitreo analyze tool-change-repeatability --episodes 100 --out outputs/tc_repeatability

writes ``tool-change-repeatability.json`` (every number), ``tool-change-repeatability.md`` (the tables),
``repeatability.png`` (the seat offsets per holder) and ``config.json``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

import vitreo.envs as venvs
from vitreo.eval.analyses import figure_png, write_outputs
from vitreo.options import add_options, from_args, option
from vitreo.policies import make_expert
from vitreo.robots.iorbis.toolchange_model import N_INSTRUMENTS

NAME = "tool-change-repeatability"
ENV_ID = "vitreo/ToolChange-iORBIS-v0"
MIN_CHANGES_PER_HOLDER = 2  # the fewest a standard deviation (Table 5's sigma) needs
# the requests cycle over the holders: this many changes give each holder MIN_CHANGES_PER_HOLDER
MIN_EPISODES = MIN_CHANGES_PER_HOLDER * N_INSTRUMENTS


@dataclass
class RepeatabilityConfig:
    """Configuration of one repeatability run (saved as ``config.json``)."""

    episodes: int = option(100, f"seeded changes by the analytic expert, the requests cycling over the "
                                f"{N_INSTRUMENTS} holders (at least {MIN_EPISODES}: {MIN_CHANGES_PER_HOLDER} per "
                                "holder)")
    seed: int = option(0, "seed of the first change (change i uses seed + i)", minimum=0)
    out: str = "outputs/tc_repeatability"
    progress: bool = True


def add_arguments(parser) -> None:
    add_options(parser, RepeatabilityConfig, ["episodes", "seed"])


def config_from_args(args) -> RepeatabilityConfig:
    cfg = from_args(RepeatabilityConfig, args)
    _check(cfg)
    return cfg


def _check(cfg: RepeatabilityConfig) -> None:
    if cfg.episodes < MIN_EPISODES:  # (not the option's minimum: its error would not say why)
        raise ValueError(f"--episodes must be at least {MIN_EPISODES}, got {cfg.episodes}: the requests cycle over "
                         f"the {N_INSTRUMENTS} holders, and a holder's standard deviation needs "
                         f"{MIN_CHANGES_PER_HOLDER} changes")


def _sigma(rows: np.ndarray) -> dict[str, float]:
    rows = np.asarray(rows, dtype=float)
    if len(rows) < 2:
        return {"sigma_x_mm": float("nan"), "sigma_y_mm": float("nan"), "sigma_z_mm": float("nan"),
                "sigma_norm_mm": float("nan"), "n": int(len(rows))}
    sd = rows.std(axis=0, ddof=1)
    return {"sigma_x_mm": float(sd[0]), "sigma_y_mm": float(sd[1]), "sigma_z_mm": float(sd[2]),
            "sigma_norm_mm": float(np.linalg.norm(rows, axis=1).std(ddof=1)), "n": int(len(rows))}


def run(cfg: RepeatabilityConfig) -> dict:
    """Run the changes, write the outputs, return the results."""
    _check(cfg)
    env = venvs.make(ENV_ID)
    base = env.unwrapped
    expert = make_expert(ENV_ID, env)
    per_ep = []
    for i in tqdm(range(cfg.episodes), desc="tool changes", unit="change", disable=not cfg.progress):
        seed = cfg.seed + i
        request = i % N_INSTRUMENTS  # every holder its share (MIN_EPISODES)
        others = [k for k in range(N_INSTRUMENTS) if k != request]
        start = others[int(np.random.default_rng(seed).integers(len(others)))]
        obs, info = env.reset(seed=seed, options={"start_instrument": start, "request": request})
        expert.reset(seed)
        steps, rcm_in = 0, 0.0
        while True:
            obs, _, term, trunc, info = env.step(expert.act(obs))
            steps += 1
            if info["inserted"]:
                rcm_in = max(rcm_in, info["rcm_error_mm"])
            if term or trunc:
                break
        d = base.data
        k = base.ee_instrument()
        seat = final = None
        if k >= 0:
            rot = d.xmat[base._tool_body].reshape(3, 3)
            seat = ((d.site_xpos[base._inst_tip[k]] - d.site_xpos[base._ee_tip_site]) @ rot * 1e3).tolist()
            final = ((base._tip_eye - base.goal_eye) * 1e3).tolist()
        per_ep.append({"seed": seed, "start": base.start_instrument, "holder": base.requested_instrument,
                       "success": bool(info["is_success"]), "fault": info.get("fault"),
                       "time_s": steps * base.control_dt, "rcm_inside_max_mm": rcm_in,
                       "seat_offset_mm": seat, "final_tip_error_mm": final})
    env.close()

    ok = [e for e in per_ep if e["success"]]
    holders = sorted({e["holder"] for e in per_ep})
    table = {}
    for h in holders:
        eps = [e for e in ok if e["holder"] == h]
        table[str(h)] = {"seat": _sigma([e["seat_offset_mm"] for e in eps]),
                         "final": _sigma([e["final_tip_error_mm"] for e in eps]),
                         "seat_mean_mm": np.mean([e["seat_offset_mm"] for e in eps], axis=0).tolist() if eps else None}
    times = [e["time_s"] for e in ok]
    sigmas = [v[w][s] for v in table.values() for w in ("seat", "final")
              for s in ("sigma_x_mm", "sigma_y_mm", "sigma_z_mm", "sigma_norm_mm") if math.isfinite(v[w][s])]
    result = {
        "env_id": ENV_ID, "episodes": len(per_ep), "success_rate": len(ok) / len(per_ep),
        "time_per_change_s": {"mean": float(np.mean(times)) if times else math.nan,
                              "max": float(np.max(times)) if times else math.nan},
        "rcm_inside_max_mm": float(max(e["rcm_inside_max_mm"] for e in per_ep)),
        "faults": sorted({e["fault"] for e in per_ep if e["fault"]}),
        "per_holder": table,
        "max_sigma_mm": max(sigmas) if sigmas else math.nan,  # nan: no holder with two successful changes
        "per_episode": per_ep,
    }
    write_outputs(cfg.out, NAME, cfg, result, render(result), {"repeatability.png": _plot(per_ep)})
    return result


def render(r: dict) -> str:
    lines = [f"# Tool-change repeatability on `{r['env_id']}`", "",
             f"{r['episodes']} seeded changes by the analytic expert: success {r['success_rate']:.3f}, time per "
             f"change mean {r['time_per_change_s']['mean']:.2f} s / max {r['time_per_change_s']['max']:.2f} s, "
             f"largest RCM error with the tool inside {r['rcm_inside_max_mm']:.4f} mm, faults: "
             f"{', '.join(r['faults']) or 'none'}.", ""]
    for what, title in (("seat", "tip in the end-effector frame after the change (as Table 5)"),
                        ("final", "final tip error from the goal")):
        lines += [f"## σ of the {title} [mm]", "",
                  "| holder | n | σ(p_x) | σ(p_y) | σ(p_z) | σ(‖p‖) |", "|---|---|---|---|---|---|"]
        for h, v in r["per_holder"].items():
            s = v[what]
            lines.append(f"| {h} | {s['n']} | {s['sigma_x_mm']:.2e} | {s['sigma_y_mm']:.2e} | "
                         f"{s['sigma_z_mm']:.2e} | {s['sigma_norm_mm']:.2e} |")
        lines.append("")
    return "\n".join(lines)


def _plot(per_ep: list[dict]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for h in sorted({e["holder"] for e in per_ep}):
        pts = np.array([e["seat_offset_mm"] for e in per_ep if e["holder"] == h and e["success"]]) * 1e3
        if len(pts) == 0:
            continue
        axes[0].scatter(pts[:, 0], pts[:, 1], s=10, label=f"holder {h}")
        axes[1].scatter(np.full(len(pts), h), pts[:, 2], s=10)
    axes[0].set_xlabel("x offset [µm]")
    axes[0].set_ylabel("y offset [µm]")
    axes[0].set_title("seated tip, end-effector frame")
    axes[0].legend()
    axes[1].set_xlabel("holder")
    axes[1].set_ylabel("z offset [µm]")
    axes[1].set_title("along the shaft")
    fig.tight_layout()
    return figure_png(fig)
