"""``vitreo eval``: a policy and the analytic baseline on the same seeds and the same retinal targets.

Writes ``metrics.json`` (summary and per episode, for policy and baseline), ``report.md`` (the side-by-
side table, also printed), ``config.json`` and, with ``--targets grid``, ``coverage_map.png``.

Targets: ``random`` draws each episode's target from its seed (the environment's own sampling);
``grid`` runs one episode per point of the environment's fixed grid of visible retinal points, so that
``coverage`` — the fraction of the grid the policy reaches (success, no fault, RCM error <= 0.5 mm
throughout) — is comparable across policies. Episodes run in worker processes; every episode's seed and
target are fixed by its index, so results do not depend on the number of workers.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vitreo.eval.coverage_map import coverage_map_png
from vitreo.eye import visible_target_grid
from vitreo.eval.config import EvalConfig  # noqa: F401  (the configuration of this entry point)
import vitreo.envs as venvs
from vitreo import fileio
from vitreo.datasets.store import is_dataset, read_sidecar
from vitreo.eval.metrics import EpisodeRecord, summarize
from vitreo.envs.retinal_reach import DEFAULT_TARGET_REGION, TARGET_REGIONS, RetinalReachTask, in_region, region_spec
from vitreo.policies import load_policy, make_policy
from vitreo.runs import run_config





def rollout(env, policy, seed: int, options: dict | None = None, trace: bool = False) -> EpisodeRecord:
    """Run one episode to its end and record it (with per-step traces for dashboards if ``trace``)."""
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(seed)
    base = env.unwrapped
    rec = EpisodeRecord(seed=seed, target_eye_mm=[round(x * 1e3, 4) for x in base.target_eye])
    tracer = None
    if trace:
        from vitreo.eval.dashboard import Tracer  # rerun is imported only for a recorded run

        tracer = Tracer(env)
        tracer.start()
    control_dt = base.control_dt
    try:
        while True:
            action = policy.act(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            rec.add_step(info, reward)
            if tracer is not None:
                tracer.step(obs, action, info, reward)
            if terminated or truncated:
                break
    finally:
        if tracer is not None:
            rec.trace = tracer.finish()
    rec.finish(info, control_dt)
    return rec


def episode_plan(cfg: EvalConfig) -> list[tuple[int, dict | None]]:
    """(seed, reset options) of every episode: identical for the policy and the baseline."""
    if cfg.targets == "random":
        return [(cfg.seed + i, None) for i in range(cfg.episodes)]
    if cfg.targets == "grid":
        env = venvs.make(cfg.env_id)
        if not getattr(env.unwrapped, "GRID_TARGETS", True):
            env.close()
            raise ValueError(f"--targets grid: {cfg.env_id} has no task on the grid of visible retinal "
                             "targets (its goals are of another kind); use --targets random")
        grid = visible_target_grid(env.unwrapped.eye)
        env.close()
        return [(cfg.seed + i, {"target": p.tolist()}) for i, p in enumerate(grid)]
    raise ValueError(f"--targets must be 'random' or 'grid', got {cfg.targets!r}")


def _make(cfg: EvalConfig, spec: str, policy=None):
    """Environment and policy for ``spec`` (the environment is made to suit the policy; ``policy``: the
    policy of ``spec`` where it is loaded already)."""
    env_kwargs = dict(cfg.env_kwargs)
    if spec != "analytic":
        policy = policy if policy is not None else load_policy(spec)
        env_kwargs.setdefault("obs_mode", policy.obs_mode)
        for k, v in getattr(policy, "env_kwargs", {}).items():
            env_kwargs.setdefault(k, v)
    env = venvs.make(cfg.env_id, **env_kwargs)
    if policy is not None and hasattr(policy, "wrap_env"):
        env = policy.wrap_env(env)
    return env, policy or make_policy(spec, cfg.env_id, env)


def _run_chunk(args) -> list[EpisodeRecord]:
    cfg, spec, plan = args
    import torch

    torch.set_num_threads(1)
    env, policy = _make(cfg, spec)
    try:
        return [rollout(env, policy, seed, opts, trace=tr) for seed, opts, tr in plan]
    finally:
        env.close()


def evaluate(cfg: EvalConfig, spec: str, plan: list, desc: str) -> list[EpisodeRecord]:
    """Run ``plan`` with the policy ``spec``, in ``cfg.workers`` processes; records in plan order."""
    n_trace = cfg.rerun_episodes if cfg.rerun else 0
    plan = [(s, o, i < n_trace) for i, (s, o) in enumerate(plan)]
    workers = max(1, min(cfg.workers, len(plan)))
    if workers == 1:
        import torch

        # one torch thread, as in the workers (_run_chunk): a policy acts on one observation at a time, and a
        # second thread only contends with the simulation and any other process. Measured here on the 2-core
        # machine with two other jobs running: BC's act() took 39 ms with torch's default of 2 threads, 1.3 ms
        # with 1 (under cProfile).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        env, policy = _make(cfg, spec)
        try:
            return [rollout(env, policy, s, o, trace=t)
                    for s, o, t in tqdm(plan, desc=desc, unit="ep", disable=not cfg.progress)]
        finally:
            env.close()
            torch.set_num_threads(threads)
    import multiprocessing as mp

    size = math.ceil(len(plan) / (4 * workers))
    chunks = [plan[i:i + size] for i in range(0, len(plan), size)]
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    out: list[EpisodeRecord] = []
    with ctx.Pool(workers) as pool, tqdm(total=len(plan), desc=desc, unit="ep", disable=not cfg.progress) as bar:
        for recs in pool.imap(_run_chunk, [(cfg, spec, c) for c in chunks]):
            out.extend(recs)
            bar.update(len(recs))
    return out


def policy_env_kwargs(spec: str) -> dict:
    """The environment arguments a learned policy was trained with and must be evaluated with: its
    observation set (``obs_set``: from the run's config for ppo / sac / dagger, from the dataset's
    ``meta/vitreo.json`` for bc / act / diffusion; ``"privileged"`` for what was recorded before the option)
    and, where the run chose one, its action mode."""
    rc = _policy_run_config(spec)
    kw = {}
    if rc.get("kind") in ("SB3Config", "DAggerConfig"):
        kw["obs_set"] = rc.get("obs_set", "privileged")
        mode = rc.get("action_mode")
        if not mode and rc.get("env_id") in venvs.ENV_IDS:  # a run left at its task's default mode
            mode = venvs.env_class(rc["env_id"]).DEFAULT_ACTION_MODE
        if mode:
            kw["action_mode"] = mode
        return kw
    ds = rc.get("dataset")
    if isinstance(ds, str) and ds and is_dataset(Path(ds)):
        side = read_sidecar(Path(ds))
        kw["obs_set"] = side.get("obs_set", "privileged")
        mode = dataset_action_mode(Path(ds), side.get("env_id"))
        if mode:
            kw["action_mode"] = mode
    return kw


def dataset_action_mode(root: Path, env_id: str | None) -> str | None:
    """The action mode a dataset of ``env_id`` was recorded in: the mode whose action names its
    ``meta/info.json`` lists for ``action`` (None where the env or the names tell none)."""
    if env_id not in venvs.ENV_IDS:
        return None
    try:
        names = fileio.read_json(root / "meta" / "info.json")["features"]["action"]["names"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if isinstance(names, dict):  # LeRobot's {"motors": [...]} form
        names = next(iter(names.values()), None)
    for mode, mode_names in venvs.env_class(env_id).ACTION_NAMES.items():
        if list(mode_names) == list(names or []):
            return mode
    return None


def policy_env_id(spec: str) -> str | None:
    """The environment a learned policy was trained on: the run config's ``env_id`` (ppo / sac / dagger), or
    that of its dataset's ``meta/vitreo.json`` (bc / act / diffusion); None where neither tells (a dataset of
    several environments, a bare checkpoint)."""
    rc = _policy_run_config(spec)
    env_id = rc.get("env_id") if rc.get("kind") in ("SB3Config", "DAggerConfig") else None
    ds = rc.get("dataset")
    if env_id is None and isinstance(ds, str) and ds and is_dataset(Path(ds)):
        env_id = read_sidecar(Path(ds)).get("env_id")
    return env_id if isinstance(env_id, str) else None


def _policy_run_config(spec: str) -> dict:
    """The vitreo run configuration of a policy path: the run folder's ``config.json``, or for a checkpoint
    inside a run the one above it (LeRobot runs: ``vitreo_config.json``); ``{}`` if none."""
    p = Path(spec)
    rc = run_config(p)
    if rc:
        return rc
    for folder in (p, *p.parents[:4]):  # a LeRobot run folder itself holds vitreo_config.json
        for name in ("config.json", "vitreo_config.json"):
            f = folder / name
            if f.is_file():
                try:
                    rc = json.loads(f.read_text())
                except json.JSONDecodeError:
                    continue
                if isinstance(rc, dict) and "kind" in rc:
                    return rc
    return {}


def policy_env_defaults(spec: str) -> dict:
    """Environment arguments a run was trained with that its evaluation takes unless told otherwise: the
    iORBIS's per-episode assembly-error range of an SB3 run (``--assembly-errors``)."""
    rc = _policy_run_config(spec)
    if rc.get("kind") == "SB3Config" and rc.get("assembly_errors"):
        from vitreo.options import float_pair

        return {"assembly_error_range": list(float_pair(rc["assembly_errors"], "assembly_errors"))}
    return {}


def training_region(cfg: EvalConfig) -> dict | None:
    """The target region the policy was trained on, for a reach task (None for other tasks):
    ``{"spec": <region spec>, "source": ...}``. Read from the metadata (``meta/vitreo.json``) of the dataset
    that the run folder's ``config.json`` names, else from the run's own ``target_region`` (DAgger runs),
    else the task's default patch (also for the analytic expert and for LeRobot checkpoints)."""
    env = venvs.make(cfg.env_id)
    try:
        base = env.unwrapped
        if not isinstance(base, RetinalReachTask):
            return None
        default = region_spec(DEFAULT_TARGET_REGION, base.TARGET_PATCH_CENTER)
        center = base.TARGET_PATCH_CENTER
    finally:
        env.close()
    if cfg.policy != "analytic":
        rc = _policy_run_config(cfg.policy)
        ds = rc.get("dataset")
        if rc.get("target_region") in TARGET_REGIONS:  # a run that drew its own targets (DAgger)
            return {"spec": region_spec(rc["target_region"], center), "source": f"the run config of {cfg.policy}"}
        if isinstance(ds, str) and ds and is_dataset(Path(ds)):
            # a dataset recorded before the option has no entry: it was drawn in the default patch; a DAgger
            # aggregate names the region of its rollouts in its "dagger" entry
            side = read_sidecar(Path(ds))
            spec = side.get("target_region") or (side.get("dagger") or {}).get("target_region") or default
            return {"spec": spec, "source": f"dataset {ds}"}
    return {"spec": default, "source": "the task's default"}


def region_coverage(recs: list[EpisodeRecord], eye, spec: dict) -> dict:
    """Coverage of the grid targets inside and outside the training region ``spec`` (None where a side
    holds no target)."""
    pts = np.array([r.target_eye_mm for r in recs], dtype=float)
    inside = in_region(eye, spec, pts) if len(pts) else np.zeros(0, bool)
    out = {}
    for name, sel in (("inside", inside), ("outside", ~inside)):
        n = int(sel.sum())
        k = int(sum(r.reached for r, s in zip(recs, sel) if s))
        out[f"coverage_{name}"] = k / n if n else None
        out[f"targets_{name}"] = n
        out[f"reached_{name}"] = k
    return out


def run(cfg: EvalConfig) -> dict:
    """Evaluate ``cfg.policy`` (and ``cfg.baseline``) and write the outputs; return the metrics."""
    if cfg.episodes < 1:
        raise ValueError("episodes must be at least 1")
    if cfg.env_id not in venvs.ENV_IDS:
        raise ValueError(f"unknown environment id {cfg.env_id!r}; known: {', '.join(sorted(venvs.ENV_IDS))}")
    if cfg.baseline not in (None, "analytic"):
        raise ValueError(f"--baseline must be 'analytic' (or omitted), got {cfg.baseline!r}")
    if cfg.rerun_tab is not None:  # checked before any episode runs (the dashboard's tabs: summary, episode K)
        if not cfg.rerun:
            raise ValueError("--rerun-tab: only with --rerun FILE.rrd")
        tabs = ["summary"] + [f"episode {i}" for i in range(min(cfg.rerun_episodes, len(episode_plan(cfg))))]
        if cfg.rerun_tab not in tabs:
            shown = ", ".join(tabs if len(tabs) <= 4 else tabs[:2] + ["...", tabs[-1]])
            raise ValueError(f"--rerun-tab: no tab {cfg.rerun_tab!r}; the dashboard's tabs: {shown}")
    if cfg.policy != "analytic":
        policy = load_policy(cfg.policy)  # fail fast, before any episode runs, on a missing or broken checkpoint
        trained_on = policy_env_id(cfg.policy)
        if trained_on is not None and trained_on != cfg.env_id:
            raise ValueError(f"{cfg.policy} was trained on {trained_on}, not {cfg.env_id}: pass --env {trained_on} "
                             "(or leave --env out: it defaults to the policy's own)")
        trained = policy_env_kwargs(cfg.policy)
        for key, value in trained.items():
            asked = cfg.env_kwargs.get(key)
            if asked is not None and asked != value:
                raise ValueError(f"{cfg.policy} was trained with {key}={value!r}; it cannot be evaluated with "
                                 f"{key}={asked!r} (its observations or actions would mean something else)")
        # the baseline meets the same environment as the policy; by default the robots it was trained on
        cfg.env_kwargs = {**policy_env_defaults(cfg.policy), **cfg.env_kwargs, **trained}
    if cfg.env_kwargs.get("assembly_error_range") is not None:
        from vitreo.envs.retinal_reach import check_assembly_error_env, check_assembly_error_range

        r = check_assembly_error_range(cfg.env_kwargs["assembly_error_range"])
        cfg.env_kwargs = {k: v for k, v in cfg.env_kwargs.items() if k != "assembly_error_range"}
        if r is not None:
            check_assembly_error_env(cfg.env_id)
            cfg.env_kwargs["assembly_error_range"] = list(r)
    if cfg.policy != "analytic":
        check_policy_fits(cfg, policy)
    from vitreo.locks import folder_lock

    with folder_lock(cfg.out, "vitreo eval"):  # a second evaluation into the same --out is refused at once
        return _run(cfg)


def check_policy_fits(cfg: EvalConfig, policy) -> None:
    """One action of ``policy`` on the first episode's observation, before any episode runs: a policy whose
    inputs or outputs do not match the environment (trained on another env whose run no longer tells which,
    e.g. a BC run whose dataset is gone) is a ValueError naming the sizes, not a tensor error mid-run. The
    global random states are restored, so the evaluation's episodes are those of a run without the check."""
    import torch

    env, policy = _make(cfg, cfg.policy, policy)
    torch_state, np_state = torch.get_rng_state(), np.random.get_state()
    try:
        obs, _ = env.reset(seed=cfg.seed)
        shape = {k: tuple(np.shape(v)) for k, v in obs.items()} if isinstance(obs, dict) else tuple(np.shape(obs))
        try:
            policy.reset(cfg.seed)
            action = policy.act(obs)
        except (RuntimeError, ValueError, IndexError, KeyError) as exc:
            raise ValueError(f"{cfg.policy} does not fit {cfg.env_id} (its observation: {shape}): "
                             f"{type(exc).__name__}: {exc}; evaluate it with --env of the environment it was "
                             "trained on") from None
        if tuple(np.shape(action)) != env.action_space.shape:
            raise ValueError(f"{cfg.policy} gives actions of shape {tuple(np.shape(action))}; {cfg.env_id} "
                             f"(action mode {env.unwrapped.action_mode!r}) takes {env.action_space.shape}: evaluate "
                             "it on the environment and action mode it was trained on")
    finally:
        torch.set_rng_state(torch_state)
        np.random.set_state(np_state)
        env.close()


def _run(cfg: EvalConfig) -> dict:
    plan = episode_plan(cfg)
    region = training_region(cfg) if cfg.targets == "grid" else None
    recs = evaluate(cfg, cfg.policy, plan, f"eval {cfg.policy}")
    base = evaluate(cfg, cfg.baseline, plan, f"eval {cfg.baseline}") if cfg.baseline else None
    env = venvs.make(cfg.env_id)
    eye = env.unwrapped.eye
    env.close()
    grid = cfg.targets == "grid"
    summ = summarize(recs)
    metrics = {"env_id": cfg.env_id, "policy": cfg.policy, "baseline": cfg.baseline, "targets": cfg.targets,
               "seed": cfg.seed, "obs_set": cfg.env_kwargs.get("obs_set", "privileged"),
               "assembly_error_range": cfg.env_kwargs.get("assembly_error_range"), **summ}
    metrics["coverage"] = summ["reached"] / len(recs) if grid else None
    metrics["training_region"] = region
    if region is not None:
        metrics.update(region_coverage(recs, eye, region["spec"]))
    if base is not None:
        bsum = summarize(base)
        metrics["baseline_summary"] = bsum
        bcov = bsum["reached"] / len(base) if grid else None
        metrics["baseline_summary"]["coverage"] = bcov
        if region is not None:
            bsum.update(region_coverage(base, eye, region["spec"]))
        metrics["coverage_vs_baseline"] = (metrics["coverage"] / bcov) if grid and bcov else None
    else:
        metrics["coverage_vs_baseline"] = None
    metrics["per_episode"] = [r.summary() for r in recs]
    if base is not None:
        metrics["baseline_per_episode"] = [r.summary() for r in base]
    if region is not None:
        for key, rs in (("per_episode", recs), ("baseline_per_episode", base)):
            if rs is not None:
                flags = in_region(eye, region["spec"], np.array([r.target_eye_mm for r in rs], dtype=float))
                for e, f in zip(metrics[key], flags):
                    e["in_training_region"] = bool(f)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write(out / "config.json", fileio.json_text(asdict(cfg)))
    fileio.atomic_write(out / "metrics.json", fileio.json_text(metrics))  # NaN (e.g. no success: no time) -> null
    fileio.atomic_write(out / "report.md", render_report(metrics))
    if grid:
        fileio.atomic_write(out / "coverage_map.png", coverage_map_png(eye, recs, base))
    if cfg.rerun:
        write_dashboard(cfg, eye, plan, recs, base)
    return metrics


def write_dashboard(cfg: EvalConfig, eye, plan, recs, base) -> Path:
    """The rerun recording: the traced episodes of the policy and the baseline side by side, and the
    summary over every evaluated episode (see :mod:`vitreo.eval.dashboard`)."""
    from vitreo.eval import dashboard  # rerun is imported only for a recorded run

    env = venvs.make(cfg.env_id, **{k: v for k, v in cfg.env_kwargs.items() if k != "obs_mode"})
    try:
        meta = dashboard.env_meta(env, cfg.env_id)
    finally:
        env.close()
    if cfg.targets == "grid":
        meta.grid_mm = (np.array([o["target"] for _, o in plan]) * 1e3).tolist()
    roles = [("policy", cfg.policy, recs)] + ([("baseline", cfg.baseline, base)] if base is not None else [])
    runs = []
    for role, spec, rs in roles:
        traced = [(i, r.trace, r.summary()) for i, r in enumerate(rs) if getattr(r, "trace", None) is not None]
        runs.append(dashboard.RoleRun(role=role, label=dashboard.policy_label(spec), traced=traced,
                                      summaries=[r.summary() for r in rs],
                                      rcm_steps_mm=[x for r in rs for x in r.rcm_error_mm],
                                      reached=[r.reached for r in rs] if cfg.targets == "grid" else None))
    if len(runs) == 2 and runs[0].label == runs[1].label:
        runs[1].label += " (baseline)"
    coverage = None
    if meta.grid_mm is not None:  # a task on retinal targets: its targets coloured by outcome
        coverage = coverage_map_png(eye, recs, base, titles=tuple(r.label for r in runs) + ("",))
    return dashboard.write_recording(cfg.rerun, meta, runs, coverage, active_tab=cfg.rerun_tab)


def _fmt(x, digits: int = 4) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _rows(m: dict) -> list[tuple[str, str]]:
    lo, hi = m["success_ci95"]
    rows = [("episodes", str(m["episodes"])),
            ("success rate (95% Wilson CI)", f"{m['success_rate']:.3f} [{lo:.3f}, {hi:.3f}]")]
    for key, label in (("tip_error_mm", "final tip error [mm]"), ("rcm_error_mm", "RCM error, tool inside [mm]"),
                       ("scleral_force_mN", "scleral force [mN]"), ("time_to_target_s", "time to target [s]")):
        s = m[key]
        rows.append((f"{label} mean / p95 / max", f"{_fmt(s['mean'])} / {_fmt(s['p95'])} / {_fmt(s['max'])}"))
    share = m["rcm_share_over_mm"]
    rows.append(("share of steps with RCM error > 0.1 / > 0.5 mm", f"{_fmt(share['0.1'])} / {_fmt(share['0.5'])}"))
    rows.append(("faults", ", ".join(f"{k}: {v}" for k, v in m["faults"].items()) or "none"))
    rows.append(("coverage", _fmt(m.get("coverage"), 3)))
    if "coverage_inside" in m:
        rows.append(("coverage inside / outside the training region (targets)",
                     f"{_fmt(m['coverage_inside'], 3)} ({m['targets_inside']}) / "
                     f"{_fmt(m['coverage_outside'], 3)} ({m['targets_outside']})"))
    rows.append(("mean return", _fmt(m["mean_return"], 2)))
    return rows


def _region_label(spec: dict) -> str:
    if spec.get("name") == "patch":
        th, ph = spec.get("center_angles_rad", (0.0, 0.0))
        return (f"the ±{spec['half_angle_deg']:g}° patch around retinal angles "
                f"({math.degrees(th):.0f}°, {math.degrees(ph):.0f}°)")
    return "the whole visible region"


def render_report(m: dict) -> str:
    """The Markdown report: the policy's metrics, side by side with the baseline's when there is one."""
    pol = _rows(m)
    head = [f"# Evaluation: `{m['policy']}` on `{m['env_id']}`", "",
            f"{m['episodes']} episodes, {m['targets']} targets, seeds from {m['seed']}; observations: the "
            f"{m.get('obs_set', 'privileged')} set."]
    if m.get("assembly_error_range"):
        phi, off = m["assembly_error_range"]
        head.append(f"Robots: assembly errors drawn per episode from its seed within ±{phi:g}° and ±{off:g} mm "
                    "(the same robot for the policy and the baseline).")
    if m.get("training_region"):
        head.append(f"Training region: {_region_label(m['training_region']['spec'])} "
                    f"(from {m['training_region']['source']}).")
    if m.get("baseline_summary"):
        base = _rows({**m["baseline_summary"]})
        head.append(f"Baseline: `{m['baseline']}` on the same seeds and targets. "
                    f"Coverage vs baseline: {_fmt(m.get('coverage_vs_baseline'), 3)}.")
        lines = head + ["", f"| metric | {m['policy']} | {m['baseline']} |", "|---|---|---|"]
        lines += [f"| {k} | {v} | {b} |" for (k, v), (_, b) in zip(pol, base)]
    else:
        lines = head + ["", "| metric | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in pol]
    return "\n".join(lines) + "\n"
