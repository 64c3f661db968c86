"""The results of ``vitreo benchmark``: ``benchmark.json`` (every figure of every cell and seed),
``benchmark.md`` (one row per cell: its figures over the training seeds, the analytic baseline's beside
them, the target and whether it is met) and the plots in ``plots/``.

A cell's figures over its training seeds: success as mean ± sample standard deviation over the seeds and
the Wilson 95 % interval of all its episodes pooled; coverage (grid targets) and coverage relative to the
analytic baseline as means; RCM error p95 as the mean of the seeds' and max as the largest; scleral force
max as the largest; faults summed over the seeds; training wall time as the mean.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from vitreo import fileio
from vitreo.eval.metrics import wilson_interval

DONE = "done.json"  # the completion marker of a (cell, seed), written last
# target key -> (figure of the cell's aggregate it bounds, "min" | "max")
TARGETS = {
    "success_min": ("success_mean", "min"),
    "coverage_min": ("coverage_mean", "min"),
    "coverage_vs_baseline_min": ("coverage_vs_baseline_mean", "min"),
    "rcm_p95_mm_max": ("rcm_p95_mm", "max"),
    "rcm_max_mm_max": ("rcm_max_mm", "max"),
    "scleral_force_max_mN_max": ("scleral_force_max_mN", "max"),
    "faults_max": ("faults_total", "max"),
}

PER_EPISODE_KEYS = ("per_episode", "baseline_per_episode")
# RCM-error plots draw each episode's largest RCM error (tool inside) on a log axis; errors below this floor
# (a mechanical RCM holds it to float precision) are drawn at it
RCM_PLOT_FLOOR_MM = 1e-5


def seed_dir(out: Path, cell, seed: int) -> Path:
    return out / "cells" / cell.name / f"seed-{seed}"


def read_done(path: Path) -> dict | None:
    """The completion marker of a (cell, seed) folder, or None where it is missing or unreadable."""
    try:
        rec = json.loads((path / DONE).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("status") == "finished" else None


def same_spec(path: Path, cell) -> bool:
    """Whether the (cell, seed) folder was run with ``cell``'s present spec (``cell.json``): a cell whose suite
    entry has changed since is run again, not reported with the old figures. Fields at their default count as
    absent, so that a field added to cells later does not make every finished cell look changed."""
    from dataclasses import asdict

    try:
        ran = json.loads((path / "cell.json").read_text())["cell"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if not isinstance(ran, dict):
        return False
    now = json.loads(fileio.json_text(asdict(cell)))
    defaults = _cell_defaults(type(cell))
    return ({k: v for k, v in ran.items() if defaults.get(k, _MISSING) != v}
            == {k: v for k, v in now.items() if defaults.get(k, _MISSING) != v})


_MISSING = object()


def _cell_defaults(cls) -> dict:
    import dataclasses

    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = json.loads(fileio.json_text(f.default_factory()))
    return out


def finished(out: Path, cell, seed: int, by_name: dict | None = None) -> dict | None:
    """The marker of (cell, seed) if it finished with the cell's present spec, else None. A cell trained on
    another cell's data (``data_from``, looked up in ``by_name``) also needs that cell's same seed finished,
    and before it started: trained on an older aggregate it is stale."""
    path = seed_dir(out, cell, seed)
    rec = read_done(path)
    if rec is None or not same_spec(path, cell):
        return None
    source = getattr(cell, "data_from", None)
    if source:
        if by_name is None or source not in by_name:
            return None
        # the first attempt's start (a resumed cell read its data then)
        if stale_against(finished(out, by_name[source], seed, by_name), rec.get("first_started", rec.get("started"))):
            return None
    return rec


def stale_against(source: dict | None, started: float | None) -> bool:
    """Whether a cell that began reading its ``data_from`` source's aggregate at ``started`` is stale: the
    source (its completion marker) is not finished, or finished after that."""
    if source is None:
        return True
    return float(source.get("ended", math.inf)) > float(-math.inf if started is None else started)


def _num(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def _seed_figures(metrics: dict) -> dict:
    """The figures of one evaluation (metrics.json without its per-episode lists)."""
    return {k: v for k, v in metrics.items() if k not in PER_EPISODE_KEYS}


def _successes(summary: dict) -> int:
    return int(round(summary["success_rate"] * summary["episodes"]))


def _aggregate(figs: list[dict], train_s: list[float]) -> dict:
    """A cell's figures over its finished seeds (see the module docstring)."""
    if not figs:
        return {}
    succ = [f["success_rate"] for f in figs]
    k = sum(_successes(f) for f in figs)
    n = sum(f["episodes"] for f in figs)
    cov = [f["coverage"] for f in figs if f.get("coverage") is not None]
    cvb = [f["coverage_vs_baseline"] for f in figs if f.get("coverage_vs_baseline") is not None]
    p95 = [f["rcm_error_mm"]["p95"] for f in figs if _num(f["rcm_error_mm"]["p95"]) is not None]
    mx = [f["rcm_error_mm"]["max"] for f in figs if _num(f["rcm_error_mm"]["max"]) is not None]
    force = [f["scleral_force_mN"]["max"] for f in figs if _num(f["scleral_force_mN"]["max"]) is not None]
    faults: dict[str, int] = {}
    for f in figs:
        for kind, c in f["faults"].items():
            faults[kind] = faults.get(kind, 0) + c
    return {
        "seeds": len(figs),
        "success_mean": float(np.mean(succ)),
        "success_std": float(np.std(succ, ddof=1)) if len(succ) > 1 else None,
        "successes": k, "episodes": n,
        "success_ci95_pooled": list(wilson_interval(k, n)),
        "coverage_mean": float(np.mean(cov)) if cov else None,
        "coverage_vs_baseline_mean": float(np.mean(cvb)) if cvb else None,
        "rcm_p95_mm": float(np.mean(p95)) if p95 else None,
        "rcm_max_mm": float(np.max(mx)) if mx else None,
        "scleral_force_max_mN": float(np.max(force)) if force else None,
        "faults": dict(sorted(faults.items())),
        "faults_total": int(sum(faults.values())),
        "train_wall_s_mean": float(np.mean(train_s)) if train_s else None,
    }


def _baseline(metrics: dict) -> dict | None:
    """The analytic baseline's figures in a cell's evaluation (the policy's own for an analytic cell)."""
    b = metrics.get("baseline_summary")
    if b is None and metrics.get("policy") == "analytic":
        b = metrics
    if b is None:
        return None
    return {"success_rate": b["success_rate"], "success_ci95": b["success_ci95"], "episodes": b["episodes"],
            "coverage": b.get("coverage"), "rcm_p95_mm": b["rcm_error_mm"]["p95"],
            "rcm_max_mm": b["rcm_error_mm"]["max"], "scleral_force_max_mN": b["scleral_force_mN"]["max"],
            "faults": b["faults"]}


def target_status(target: dict, agg: dict) -> dict:
    """``{"met": bool | None, "checks": {key: {"bound", "value", "met"}}}``; None where nothing was measured."""
    checks = {}
    for key, bound in target.items():
        fig, kind = TARGETS[key]
        v = agg.get(fig) if agg else None
        ok = None if v is None else (v >= bound if kind == "min" else v <= bound)
        checks[key] = {"bound": bound, "figure": fig, "value": v, "met": ok}
    if not target or not agg:
        return {"met": None, "checks": checks}
    vals = [c["met"] for c in checks.values()]
    return {"met": None if any(v is None for v in vals) else all(vals), "checks": checks}


def collect(out: Path, cells, timing: dict) -> list[dict]:
    """Every cell's per-seed figures and aggregate, read back from the cell folders."""
    rows = []
    by_name = {c.name: c for c in cells}
    for cell in cells:
        seeds, figs, train_s, base = {}, [], [], None
        for s in cell.seeds:
            d = seed_dir(out, cell, s)
            done = finished(out, cell, s, by_name)
            entry: dict = {"folder": str(d)}
            if done is not None:
                metrics = json.loads((d / "eval" / "metrics.json").read_text())
                entry.update(status="finished", figures=_seed_figures(metrics),
                             train_wall_s=done.get("train_s"), eval_wall_s=done.get("eval_s"),
                             wall_s=done.get("wall_s"), train_result=done.get("train_result"),
                             provenance=done.get("provenance"), attempts=done.get("attempts", 1),
                             resumed=done.get("resumed", []))
                figs.append(entry["figures"])
                if done.get("train_s") is not None:
                    train_s.append(done["train_s"])
                base = base or _baseline(metrics)
            else:
                err = {}
                try:
                    err = json.loads((d / "error.json").read_text())
                except (OSError, ValueError):
                    pass
                stale = read_done(d) is not None  # finished, but with another spec of the cell
                entry.update(status="failed" if err else ("stale" if stale else "not run"), error=err.get("error"),
                             error_file=str(d / "error.txt") if err else None)
            seeds[str(s)] = entry
        agg = _aggregate(figs, train_s)
        rows.append({"name": cell.name, "env": cell.env, "family": cell.family, "action_mode": cell.action_mode,
                     "obs": cell.obs, "note": cell.note, "spec": {k: getattr(cell, k) for k in
                                                                  ("demos", "data_from", "train", "eval", "cpus", "gpus")},
                     "target": cell.target, "seeds": seeds, "aggregate": agg, "baseline": base,
                     "target_status": target_status(cell.target, agg)})
    return rows


def write(out: Path, suite, cells, cfg, timing: dict) -> dict:
    """Write ``benchmark.json``, ``benchmark.md`` and ``plots/*.png``; return the JSON's contents."""
    from dataclasses import asdict

    rows = collect(out, cells, timing)
    plots = write_plots(out, rows)
    result = {"suite": suite.path, "config": asdict(cfg), "backend": cfg.backend, "workers": cfg.workers,
              "wall_s": timing.get("wall_s"), "cells_run": timing.get("cells_run"),
              "cells_cached": timing.get("cells_cached"),
              "finished": sum(e["status"] == "finished" for r in rows for e in r["seeds"].values()),
              "failed": sum(e["status"] == "failed" for r in rows for e in r["seeds"].values()),
              "not_run": sum(e["status"] in ("not run", "stale") for r in rows for e in r["seeds"].values()),
              "failed_now": sum(c.get("status") != "finished" for c in timing.get("cells", [])),
              "cells": rows, "plots": [str(p.relative_to(out)) for p in plots]}
    fileio.write_json(out / "benchmark.json", result, default=str)
    fileio.atomic_write(out / "benchmark.md", render_markdown(result))
    return result


# ------------------------------------------------------------------------------------------- markdown
def _f(x, digits: int = 3) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _faults(d: dict | None) -> str:
    if not d:
        return "none"
    return ", ".join(f"{k}: {v}" for k, v in d.items())


def _target_text(row: dict) -> str:
    st = row["target_status"]
    if not row["target"]:
        return "none set"
    parts = []
    for key, c in st["checks"].items():
        op = "≥" if key.endswith("_min") else "≤"
        parts.append(f"{c['figure']} {op} {c['bound']:g}")
    verdict = {True: "**met**", False: "**not met**", None: "not measured"}[st["met"]]
    return f"{'; '.join(parts)}: {verdict}"


def _env_label(row: dict) -> str:
    """The table's env column: the id, the action mode and what the policy observes (state or pixels, and the
    sensors-only observation set where the cell's training or demos choose it), and the assembly errors of a
    miscalibrated robot: two cells of one env that differ only in these are told apart."""
    spec = row.get("spec") or {}
    train, demos = spec.get("train") or {}, spec.get("demos") or {}
    parts = [row["action_mode"] or "default", row["obs"]]
    if "sensors" in (train.get("obs_set"), demos.get("obs_set")):
        parts.append("sensors")
    if train.get("assembly_errors"):  # PHI_MAX_DEG,OFFSET_MAX_MM (vitreo train --assembly-errors)
        bounds = [x.strip() for x in str(train["assembly_errors"]).split(",")]
        parts.append(f"assembly errors ≤ {bounds[0]}° / {bounds[1]} mm" if len(bounds) == 2
                     else f"assembly errors {train['assembly_errors']}")
    return f"`{row['env'].split('/')[-1]}` ({', '.join(parts)})"


def render_markdown(result: dict) -> str:
    if result.get("status_only"):  # `vitreo benchmark --status`: a look at a folder, maybe while it runs
        c = result["counts"]
        head = (f"Status of a suite run with backend {result['backend']} ({result['workers']} worker(s)): "
                f"{c['finished']} (cell, seed) runs finished, {c['failed']} failed, {c['running']} running, "
                f"{c['interrupted']} interrupted, {c['not run'] + c['stale']} pending.")
    else:
        head = (f"Backend {result['backend']} ({result['workers']} worker(s)); {result['finished']} (cell, seed) "
                f"runs finished, {result['failed']} failed, {result['not_run']} not run; this invocation ran "
                f"{result['cells_run']} and reused {result['cells_cached']} finished ones in "
                f"{_f(result['wall_s'], 1)} s.")
    lines = [f"# vitreo benchmark: `{Path(result['suite']).name}`", "", head, "",
             "Success: mean ± std over the training seeds, [pooled Wilson 95 % interval of all their episodes]; "
             "RCM error over the steps with the tool inside (p95: mean over seeds, max: largest); the analytic "
             "expert on the same seeds and targets in the next column.", "",
             "| cell | env (action mode, obs) | policy | seeds | episodes / seed | success | coverage (of the "
             "analytic's) | RCM error p95 / max [mm] | scleral force max [mN] | faults | train wall time [s] | "
             "analytic baseline: success, coverage, RCM p95 / max [mm], force max [mN] | target |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["cells"]:
        a, b = r["aggregate"], r["baseline"]
        done = [s for s, e in r["seeds"].items() if e["status"] == "finished"]
        seeds = f"{len(done)}/{len(r['seeds'])}"
        env = _env_label(r)
        if not a:
            errs = "; ".join(f"seed {s}: {e['status']}" + (f" ({e['error'][:120]})" if e.get("error") else "")
                             for s, e in r["seeds"].items())
            lines.append(f"| {r['name']} | {env} | {r['family']} | {seeds} | – | {errs} | – | – | – | – | – | – | "
                         f"{_target_text(r)} |")
            continue
        lo, hi = a["success_ci95_pooled"]
        std = f" ± {a['success_std']:.3f}" if a["success_std"] is not None else ""
        succ = f"{a['success_mean']:.3f}{std} [{lo:.3f}, {hi:.3f}]"
        cov = "–" if a["coverage_mean"] is None else (
            f"{a['coverage_mean']:.3f}" + (f" ({a['coverage_vs_baseline_mean']:.3f})"
                                           if a["coverage_vs_baseline_mean"] is not None else ""))
        per_seed = a["episodes"] // max(a["seeds"], 1)
        base = "–"
        if b is not None:
            base = (f"{b['success_rate']:.3f}, {_f(b.get('coverage'))}, {_f(b['rcm_p95_mm'], 4)} / "
                    f"{_f(b['rcm_max_mm'], 4)}, {_f(b['scleral_force_max_mN'], 2)}")
        failed = [s for s, e in r["seeds"].items() if e["status"] != "finished"]
        name = r["name"] + (f" (seed(s) {', '.join(failed)} not finished)" if failed else "")
        lines.append(f"| {name} | {env} | {r['family']} | {seeds} | {per_seed} | {succ} | {cov} | "
                     f"{_f(a['rcm_p95_mm'], 4)} / {_f(a['rcm_max_mm'], 4)} | {_f(a['scleral_force_max_mN'], 2)} | "
                     f"{_faults(a['faults'])} | {_f(a['train_wall_s_mean'], 1)} | {base} | {_target_text(r)} |")
    notes = [f"- **{r['name']}**: {r['note']}" for r in result["cells"] if r["note"]]
    errors = [f"- **{r['name']}** seed {s}: {e['error']} (`{e['error_file']}`)"
              for r in result["cells"] for s, e in r["seeds"].items() if e["status"] == "failed"]
    lines += ["", *_provenance_lines(result["cells"])]
    resumed = [f"{r['name']}/{s} ({e['resumed'].count('train')} time(s))" for r in result["cells"]
               for s, e in r["seeds"].items() if e["status"] == "finished" and "train" in e.get("resumed", [])]
    if resumed:  # BC and DAgger resume exactly; SB3 restarts its envs' episodes and LeRobot its data order there
        lines += ["", "Training resumed after a kill from the run's latest checkpoint (BC and DAgger runs resume "
                  "exactly; PPO / SAC start their environments' episodes again there, and ACT / Diffusion their data "
                  "order): " + ", ".join(resumed)]
    going = [f"- **{r['name']}** seed {s}: {e['status']} ({e['detail']})" for r in result["cells"]
             for s, e in r["seeds"].items() if e.get("detail")]
    if going:  # `--status`: what each started (cell, seed) is doing, or what a rerun does with it
        lines += ["", "Started, not finished:", *going]
    if notes:
        lines += ["", "Notes:", *notes]
    if errors:
        lines += ["", "Failed:", *errors]
    if result["plots"]:
        lines += ["", "Plots: " + ", ".join(f"`{p}`" for p in result["plots"])]
    return "\n".join(lines) + "\n"


def _provenance_lines(rows: list[dict]) -> list[str]:
    """Which vitreo commit(s), libraries and machine(s) the finished runs were computed with: a suite that runs
    for hours may be resumed at another commit, and its table then says which cells are from which."""
    by_code: dict[tuple, list[str]] = {}
    for r in rows:
        for s, e in r["seeds"].items():
            if e["status"] != "finished":
                continue
            p = e.get("provenance") or {}
            commit = f"`{(p.get('commit') or 'unknown')[:12]}`" + (" with uncommitted changes" if p.get("dirty") else "")
            versions = ", ".join(f"{k} {v}" for k, v in (p.get("versions") or {}).items() if v)
            machine = (", ".join([f"{p.get('host', '?')}", f"{p.get('cpus', '?')} CPUs",
                                  *([p["cpu"]] if p.get("cpu") else []),
                                  *([f"torch's {p['torch_cpu_capability']} kernels"]
                                    if p.get("torch_cpu_capability") else [])])
                       if p else "unknown machine")
            by_code.setdefault((commit, versions, machine), []).append(f"{r['name']}/{s}")
    if not by_code:
        return ["Code: no finished runs."]
    if len(by_code) == 1:
        (commit, versions, machine), _ = next(iter(by_code.items()))
        return [f"Code: every finished run at vitreo commit {commit} ({versions}; {machine})."]
    out = ["Code: the finished runs come from more than one commit, library set or machine:"]
    for (commit, versions, machine), where in by_code.items():
        out.append(f"- vitreo {commit} ({versions}; {machine}): {', '.join(where)}")
    return out


# ---------------------------------------------------------------------------------------------- plots
def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def _label(r: dict) -> str:
    return f"{r['name']}\n({r['env'].split('/')[-1]})"


def write_plots(out: Path, rows: list[dict]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    done = [r for r in rows if r["aggregate"]]
    if not done:
        return []
    paths = [_bar_chart(out / "plots" / "success_coverage.png", done),
             _rcm_distributions(out / "plots" / "rcm_error.png", done)]
    lc = _learning_curves(out / "plots" / "learning_curves.png", done)
    if lc is not None:
        paths.append(lc)
    return paths


def _bar_chart(path: Path, rows: list[dict]) -> Path:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(max(8, 0.9 * len(rows) + 3), 4.6), sharey=True)
    x = np.arange(len(rows))
    for ax, key, base_key, title in ((axes[0], "success_mean", "success_rate", "success (mean over seeds)"),
                                     (axes[1], "coverage_mean", "coverage", "coverage of the visible grid")):
        vals = [r["aggregate"].get(key) for r in rows]
        err = [r["aggregate"].get("success_std") or 0.0 if key == "success_mean" else 0.0 for r in rows]
        ax.bar(x, [v if v is not None else 0.0 for v in vals], yerr=err, color=[f"C{i % 10}" for i in range(len(rows))],
               alpha=0.8, capsize=3)
        for i, v in enumerate(vals):
            if v is None:
                ax.text(i, 0.02, "n/a", ha="center", fontsize=7, rotation=90)
        bx = [i for i, r in enumerate(rows) if r["baseline"] and r["baseline"].get(base_key) is not None]
        ax.scatter(bx, [rows[i]["baseline"][base_key] for i in bx], marker="_", s=300, color="k", zorder=3,
                   label="analytic baseline")
        ax.set_xticks(x, [_label(r) for r in rows], rotation=60, ha="right", fontsize=6)
        ax.set_ylim(0, 1.05)
        ax.set_title(title, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return _save(fig, path)


def _episode_rcm_max(out_rows: list[dict], key: str) -> dict[str, list[float]]:
    """Each cell's per-episode largest RCM error, pooled over its finished seeds (from eval/metrics.json)."""
    got = {}
    for r in out_rows:
        vals = []
        for e in r["seeds"].values():
            if e["status"] != "finished":
                continue
            m = json.loads((Path(e["folder"]) / "eval" / "metrics.json").read_text())
            vals += [ep["rcm_error_mm"]["max"] for ep in m.get(key) or [] if _num(ep["rcm_error_mm"]["max"]) is not None]
        got[r["name"]] = vals
    return got


def _rcm_distributions(path: Path, rows: list[dict]) -> Path:
    import matplotlib.pyplot as plt

    pol = _episode_rcm_max(rows, "per_episode")
    base = _episode_rcm_max(rows, "baseline_per_episode")
    fig, ax = plt.subplots(figsize=(max(8, 0.9 * len(rows) + 3), 4.6))
    data, labels, colours = [], [], []
    for r in rows:
        for who, src, col in (("", pol, "C0"), (" · analytic", base, "0.6")):
            v = src.get(r["name"]) or []
            if v:
                data.append(np.maximum(v, RCM_PLOT_FLOOR_MM))
                labels.append(f"{r['name']}{who}")
                colours.append(col)
    if data:
        bp = ax.boxplot(data, patch_artist=True, widths=0.6)
        for patch, col in zip(bp["boxes"], colours):
            patch.set_facecolor(col)
            patch.set_alpha(0.6)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=60, ha="right", fontsize=6)
    ax.set_yscale("log")
    ax.axhline(0.05, color="g", ls="--", lw=0.8, label="0.05 mm (target of the reach rows)")
    ax.axhline(1.0, color="r", ls="--", lw=0.8, label="1 mm (rcm_error fault)")
    ax.set_ylabel("largest RCM error per episode [mm]")
    ax.set_title("RCM error (tool inside) per episode, policy and its analytic baseline", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _read_csv(path: Path) -> list[dict]:
    from vitreo.train.curves import read_csv_numbers

    return read_csv_numbers(path)


# what to draw from a run's log.csv: the first of these (x, y) columns that it has
CURVE_COLUMNS = (("frames", "eval_success"), ("step", "mean_return"), ("step", "loss"))


def _learning_curves(path: Path, rows: list[dict]) -> Path | None:
    import matplotlib.pyplot as plt

    curves = []
    for r in rows:
        per_seed = []
        for s, e in r["seeds"].items():
            log = Path(e["folder"]) / "run" / "log.csv"
            if e["status"] != "finished" or not log.is_file():
                continue
            data = _read_csv(log)
            if not data:
                continue
            for xk, yk in CURVE_COLUMNS:
                if xk in data[0] and yk in data[0]:
                    pts = [(d[xk], d[yk]) for d in data if math.isfinite(d[xk]) and math.isfinite(d[yk])]
                    if pts:
                        per_seed.append((s, xk, yk, pts))
                    break
        if per_seed:
            curves.append((r["name"], per_seed))
    if not curves:
        return None
    n = len(curves)
    cols = min(4, n)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.2 * cols, 2.6 * nrows), squeeze=False)
    for ax, (name, per_seed) in zip(axes.flat, curves):
        for s, xk, yk, pts in per_seed:
            xs, ys = zip(*pts)
            ax.plot(xs, ys, marker="o", ms=2, lw=1, label=f"seed {s}")
        ax.set_title(name, fontsize=8)
        ax.set_xlabel(per_seed[0][1], fontsize=7)
        ax.set_ylabel(per_seed[0][2], fontsize=7)
        if per_seed[0][2] == "loss":
            ax.set_yscale("log")
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    return _save(fig, path)
