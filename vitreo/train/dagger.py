"""``vitreo train dagger``: DAgger with the analytic expert as the oracle (Ross, Gordon & Bagnell 2011).

Round 0 trains vitreo's BC policy (:mod:`vitreo.train.bc`) on expert data — the ``--dataset`` of
demonstrations, or ``initial_episodes`` expert rollouts recorded here. Each round ``i = 1..rounds`` then
rolls the current policy out for ``episodes_per_round`` episodes (each step executes the expert's action
with probability ``beta_i = beta * beta_decay^(i-1)``, the learner's otherwise), labels every visited
state with the analytic expert's action *at that state* (``expert.act(obs)``: the reach experts are
functions of the observation, so relabelling is one call per state), adds those episodes to the
aggregate and retrains BC from scratch on it.

Why it is written here: DAgger needs an oracle that can be queried at any state and a learner trained
on the growing aggregate. The imitation library that implements it (HumanCompatibleAI ``imitation``) is
not in the locked stack, trains its own SB3 policies and writes its own trajectory format; here the
oracle is our analytic expert, the learner is our BC policy, and every aggregate is a LeRobotDataset.

Run folder (``out``)::

    config.json                    the DAggerConfig (kind "DAggerConfig"; `vitreo eval --policy out` loads it)
    log.csv                        round, episodes, frames, beta, rollout_success, eval_success, eval_coverage
                                   (reach tasks: the coarse target grid of coverage_spacing_deg), bc_loss, seconds
    data/round-RR/                 the aggregate after round RR, a LeRobotDataset written by LeRobot's writer
                                   (vitreo.datasets.store.DatasetStore; `action` = the expert's label)
    bc/round-RR/                   the BC run of round RR (its own checkpoints, log and config)
    learning_curve.png             eval_success and eval_coverage against the expert labels, redrawn each round
    checkpoints/step-RRRRRRRRR/    round RR's policy (the "step" of a DAgger run is its round); `last`

``--resume`` continues where the run stopped: a round whose aggregate is not written is collected again
(its seeds are fixed, so it is the same data), a BC run that was interrupted resumes from its own last
checkpoint, and the rounds already logged are not repeated.

Seeds: the rollout of round ``r``, episode ``i`` uses ``SeedSequence([seed, r, i])`` (a 32-bit seed, so it
does not fall among the small seeds `vitreo demos` and `vitreo eval` use by default); the log's evaluation
uses seeds ``EVAL_SEED_BASE + k``.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import vitreo.envs as venvs
from vitreo.datasets.check import require_intact
from vitreo.datasets.features import features_for
from vitreo.datasets.rollout import record_episode
from vitreo.datasets.store import DatasetStore, _link_tree, is_dataset, read_sidecar, require_dataset
from vitreo.envs.retinal_reach import RetinalReachTask, in_region
from vitreo.eye import visible_target_grid
from vitreo.policies import make_oracle
from vitreo.policies.bc import BCPolicy, check_fine_outputs
from vitreo.policies.wrappers import SafetyFilterWrapper
from vitreo.runs import LAST, CheckpointError, check_new_run_folder, latest_checkpoint, run_config
from vitreo.train.bc import is_velocity, train as train_bc
from vitreo.locks import folder_lock
from vitreo.train.common import CsvLog, check_resumed_config, save_checkpoint, write_json
from vitreo.train.curves import learning_curve_png, read_csv_numbers
from vitreo.train.config import (DAGGER_GENERAL_DEFAULTS, DAGGER_TASK_DEFAULTS, BCConfig,  # noqa: F401
                                 DAggerConfig)  # (DAggerConfig: this entry point's)

# Seeds of the per-round evaluation in log.csv (chosen: far from the seeds 0.. that `vitreo demos` and
# `vitreo eval` use by default, and fixed, so that every round is measured on the same episodes).
EVAL_SEED_BASE = 2_000_000_000
# Seeds of the per-round coverage in log.csv (reach tasks: the coarse grid of DAggerConfig.coverage_spacing_deg)
COVERAGE_SEED_BASE = EVAL_SEED_BASE + 1_000_000
LOG_FIELDS = ["round", "episodes", "frames", "beta", "rollout_success", "eval_success", "eval_coverage", "bc_loss",
              "seconds"]


def with_task_defaults(cfg: DAggerConfig, saved: dict | None = None) -> DAggerConfig:
    """``cfg`` with every field of ``DAGGER_GENERAL_DEFAULTS`` it leaves at None set to the resumed run's
    value (``saved``, its config.json: a default changed since the run started does not stop it from
    resuming), else to its task's default (vitreo.train.config.DAGGER_TASK_DEFAULTS), else to the general one.
    A task's fine inputs are entries of its privileged state: with ``obs_set="sensors"`` their default is
    none."""
    task = DAGGER_TASK_DEFAULTS.get(cfg.env_id, {})
    saved = saved or {}
    left = [k for k in DAGGER_GENERAL_DEFAULTS if getattr(cfg, k) is None]
    out = replace(cfg, **{k: saved[k] if k in saved else task.get(k, DAGGER_GENERAL_DEFAULTS[k]) for k in left})
    if "fine_inputs" in left and "fine_inputs" not in saved and out.obs_set == "sensors":
        out = replace(out, fine_inputs="none")
    return out


def rollout_seed(seed: int, rnd: int, i: int) -> int:
    return int(np.random.SeedSequence([seed, rnd, i]).generate_state(1)[0])


def beta_of(cfg: DAggerConfig, rnd: int) -> float:
    """The probability of executing the expert's action in round ``rnd`` (round 0 is the expert's own data)."""
    return 1.0 if rnd == 0 else cfg.beta * cfg.beta_decay ** (rnd - 1)


def env_kwargs(cfg: DAggerConfig) -> dict:
    """The environment arguments of every rollout (the reach tasks' target region; the episode length)."""
    env_cls = venvs.env_class(cfg.env_id)
    reach = issubclass(env_cls, RetinalReachTask)
    kw: dict = {"obs_set": cfg.obs_set}
    if cfg.action_mode:
        kw["action_mode"] = cfg.action_mode
    if reach:
        kw["target_region"] = cfg.target_region or env_cls.EXPERT_TARGET_REGION
    elif cfg.target_region not in (None, "patch"):
        raise ValueError(f"--target-region: {cfg.env_id} does not draw retinal targets from a region "
                         "(only the reach tasks do)")
    if cfg.max_episode_steps is not None:
        kw["max_episode_steps"] = int(cfg.max_episode_steps)
    return kw


def make_env_and_expert(cfg: DAggerConfig):
    """The environment and its oracle (the analytic expert, or its feedback-law twin where the expert is a
    procedure with memory: ``vitreo.policies.experts.ORACLES``), refusing one that cannot label any state."""
    env = venvs.make(cfg.env_id, **env_kwargs(cfg))
    if cfg.safety_filter:  # the learner's commands pass the filter; the labels are the oracle's own
        env = SafetyFilterWrapper(env)
    expert = make_oracle(cfg.env_id, env)
    if not getattr(expert, "stateless", False):
        env.close()
        why = getattr(expert, "stateless_reason", "") or "its action depends on more than the observation"
        raise ValueError(f"DAgger does not apply to {cfg.env_id}: {why}; train bc on `vitreo demos` instead")
    return env, expert


def make_eval_env(cfg: DAggerConfig):
    """The environment of the log's per-round evaluation: the rollouts' (behind the safety filter where the run
    has it, as `vitreo eval` of the run is)."""
    env = venvs.make(cfg.env_id, **env_kwargs(cfg))
    return SafetyFilterWrapper(env) if cfg.safety_filter else env


def _check(cfg: DAggerConfig) -> None:
    if not 0.0 <= cfg.beta <= 1.0:
        raise ValueError(f"--beta must be in [0, 1], got {cfg.beta}")
    if not 0.0 <= cfg.beta_decay <= 1.0:
        raise ValueError(f"beta_decay must be in [0, 1], got {cfg.beta_decay}")
    check_fine_outputs(cfg.fine_outputs, "--fine-outputs")
    if cfg.dataset:
        require_dataset(cfg.dataset)
    if cfg.dataset and read_sidecar(Path(cfg.dataset)).get("obs_set", "privileged") != cfg.obs_set:
        raise ValueError(f"--dataset {cfg.dataset} was recorded with obs_set "
                         f"{read_sidecar(Path(cfg.dataset)).get('obs_set', 'privileged')!r}, not {cfg.obs_set!r}")
    if cfg.dataset and read_sidecar(Path(cfg.dataset)).get("env_id") not in (None, cfg.env_id):
        raise ValueError(f"--dataset {cfg.dataset} holds episodes of {read_sidecar(Path(cfg.dataset))['env_id']!r}, "
                         f"not {cfg.env_id!r}")
    if cfg.dataset:
        require_intact(cfg.dataset)  # the user's folder named, before the run folder (and round 0's copy) is made


def _prepare(cfg: DAggerConfig, resume: bool) -> Path:
    out = Path(cfg.out)
    if resume:
        rc = run_config(out)
        if rc.get("kind") != "DAggerConfig":
            raise CheckpointError(f"--resume: {out} holds no DAgger run (config.json of kind DAggerConfig missing)")
        check_resumed_config(out, rc, cfg, ("env_id", "seed", "dataset", "initial_episodes", "episodes_per_round",
                                            "target_region", "safety_filter", "obs_set", "action_mode", "loss",
                                            "final_loss", "fine_inputs", "fine_outputs", "beta", "beta_decay",
                                            "action_std_floor"),
                             # older runs: what they ran with before the options
                             older={"safety_filter": False, "obs_set": "privileged", "loss": "mse",
                                    "final_loss": "mse", "fine_inputs": "none", "fine_outputs": 0.0})
        return out
    check_new_run_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", {"kind": "DAggerConfig", **asdict(cfg)})
    return out


def _write_round(cfg: DAggerConfig, env, prev: Path | None, final: Path, episodes, rnd: int) -> None:
    """The aggregate of round ``rnd``: the previous aggregate (hard links) plus ``episodes``, built next to
    ``final`` and renamed into place when complete."""
    build = final.parent / f".{final.name}.build"
    shutil.rmtree(build, ignore_errors=True)
    shutil.rmtree(final.parent / f".{build.name}.staging", ignore_errors=True)
    if prev is not None:
        _link_tree(prev, build)
    base = env.unwrapped
    meta = {"dagger": {"round": rnd, "target_region": base.target_region_spec()
                       if isinstance(base, RetinalReachTask) else None,
                       "action": "the analytic expert's action at the recorded state (relabelled)"}}
    store = DatasetStore(build, f"vitreo/dagger-round-{rnd:02d}", fps=base.metadata["render_fps"],
                         features=features_for(env, "state"), env_id=cfg.env_id, model_hash=base.model_hash(),
                         robot_type=base.robot, commit_every=10**9)
    store.sidecar["dagger"] = meta["dagger"]  # the newest round's facts (an initial dataset keeps its own)
    store.sidecar["repo_id"] = store.repo_id  # this round's name, not the one of the round it extends
    store.sidecar["obs_set"] = base.obs_set
    try:
        for ep, extra in episodes:
            store.add(ep, extra=extra)
        store.commit()
    except BaseException:
        store.discard()
        shutil.rmtree(build, ignore_errors=True)
        raise
    os.rename(build, final)


def _collect(cfg: DAggerConfig, env, expert, policy, rnd: int, bar, first_slot: int = 0) -> tuple[list, float]:
    """``episodes_per_round`` (or, in round 0, ``initial_episodes``) relabelled rollouts, in the episode slots
    from ``first_slot`` on (the aggregate's ``vitreo dataset check`` then sees each slot once)."""
    beta = beta_of(cfg, rnd)
    n = cfg.initial_episodes if rnd == 0 else cfg.episodes_per_round
    rng = np.random.default_rng([cfg.seed, rnd, 7])
    eps, wins = [], 0
    for i in range(n):
        seed = rollout_seed(cfg.seed, rnd, i)
        if rnd == 0:
            ep = record_episode(env, expert, seed, first_slot + i)
        else:
            ep = record_episode(env, policy, seed, first_slot + i, labeler=expert, beta=beta, rng=rng)
        wins += ep.success and ep.fault is None
        eps.append((ep, {"dagger_round": rnd, "beta": beta, "executed": "expert" if rnd == 0 else
                         ("learner" if beta == 0 else "mixed")}))
        bar.set_postfix(round=rnd, episode=f"{i + 1}/{n}")
    return eps, wins / n


def _episode_won(env, policy, seed: int, options: dict | None = None) -> bool:
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(seed)
    while True:
        obs, _, term, trunc, info = env.step(policy.act(obs))
        if term or trunc:
            break
    return bool(info.get("is_success", False)) and info.get("fault") is None


def _evaluate(env, policy, n: int) -> float:
    """Success over ``n`` episodes on the fixed seeds ``EVAL_SEED_BASE + k`` (NaN for ``n = 0``)."""
    if n == 0:
        return float("nan")
    return sum(_episode_won(env, policy, EVAL_SEED_BASE + k) for k in range(n)) / n


def _coverage(env, policy, spacing_deg: float) -> float:
    """Fraction of the coarse grid of visible retinal targets (``spacing_deg`` apart) inside the rollouts' target
    region (``env``'s) that the policy reaches; NaN for a task without retinal targets or ``spacing_deg = 0``.
    (The two-arm robot's patch holds 6 of the 9-degree grid's 37 points.)"""
    base = env.unwrapped
    if spacing_deg <= 0 or not isinstance(base, RetinalReachTask):
        return float("nan")
    grid = visible_target_grid(base.eye, spacing_deg)
    grid = grid[in_region(base.eye, base.target_region_spec(), grid)]
    if len(grid) == 0:
        return float("nan")
    return sum(_episode_won(env, policy, COVERAGE_SEED_BASE + i, {"target": p.tolist()})
               for i, p in enumerate(grid)) / len(grid)


def _bc_config(cfg: DAggerConfig, data: Path, out: Path, rnd: int) -> BCConfig:
    return BCConfig(dataset=str(data), out=str(out), steps=cfg.bc_steps, seed=cfg.seed + rnd,
                    batch_size=cfg.batch_size, lr=cfg.lr, chunk=cfg.chunk, hidden=cfg.hidden, layers=cfg.layers,
                    drop_velocities=cfg.drop_velocities, torch_threads=cfg.torch_threads,
                    action_std_floor=cfg.action_std_floor, fine_inputs=cfg.fine_inputs, fine_outputs=cfg.fine_outputs,
                    loss=round_loss(cfg, rnd),
                    save_every=max(1, cfg.bc_steps // 4), progress=False)


def round_loss(cfg: DAggerConfig, rnd: int) -> str:
    """The loss of round ``rnd``'s BC: ``final_loss`` for the last round (the run's policy), else ``loss``."""
    return cfg.final_loss if rnd == cfg.rounds else cfg.loss


def _bc_loss_of(run: Path) -> str | None:
    """The loss a round's BC run was started with (``"mse"`` for one made before the option; None: no run)."""
    rc = run_config(run)
    return rc.get("loss", "mse") if rc else None


def _first_stale_round(cfg: DAggerConfig, done: set[int], out: Path) -> int | None:
    """A finished run extended with more ``--rounds``: its old last round was fitted with ``final_loss``, and as
    an inner round it must be the ``loss`` fit whose policy collects the next round (as in a run started with
    that many rounds). The first logged round whose BC run has another loss than its round's now (None: none);
    it and the rounds after it are trained and logged again."""
    stale = [r for r in done if _bc_loss_of(out / "bc" / f"round-{r:02d}") not in (None, round_loss(cfg, r))]
    return min(stale) if stale else None


def _bc_done(run: Path, steps: int) -> bool:
    last = run / "checkpoints" / LAST
    return last.is_file() and last.read_text().strip() == f"step-{steps:09d}"


def _train_round(cfg: DAggerConfig, data: Path, run: Path, rnd: int) -> float:
    """Train (or finish) round ``rnd``'s BC run; its final loss (NaN when it was already complete)."""
    bc_cfg = _bc_config(cfg, data, run, rnd)
    if _bc_loss_of(run) not in (None, bc_cfg.loss):  # begun as the final fit of a run since extended: anew
        shutil.rmtree(run)
    if _bc_done(run, cfg.bc_steps):
        return float("nan")
    resume = (run / "checkpoints" / LAST).is_file()
    if not resume and run.exists():
        shutil.rmtree(run)  # started, but killed before its first checkpoint
    return float(train_bc(bc_cfg, resume=resume)["final_loss"])


def _round_success(data: Path, rnd: int) -> float:
    """The share of round ``rnd``'s episodes in its aggregate that succeeded without a fault (what
    :func:`_collect` measured), for a round whose data a killed run had already written; NaN for a round
    with no episodes of its own (round 0 from a ``--dataset``)."""
    eps = [e for e in read_sidecar(data)["episodes"] if e.get("dagger_round") == rnd]
    if not eps:
        return float("nan")
    return sum(bool(e.get("success")) and e.get("fault") is None for e in eps) / len(eps)


def _logged_rounds(path: Path) -> set[int]:
    if not path.is_file():
        return set()
    import csv

    with open(path, newline="") as f:
        return {int(r["round"]) for r in csv.DictReader(f) if r.get("round", "").isdigit()}


def train(cfg: DAggerConfig, resume: bool = False) -> dict:
    """Run (or resume) DAgger; returns the final figures."""
    from vitreo.options import check

    check(cfg)
    saved = run_config(cfg.out) if resume else {}
    cfg = with_task_defaults(cfg, saved if saved.get("kind") == "DAggerConfig" else None)
    _check(cfg)
    # the region actually used is what config.json records (`vitreo eval` reads it as the training region)
    cfg = replace(cfg, target_region=env_kwargs(cfg).get("target_region"))
    env, expert = make_env_and_expert(cfg)  # refuses a stateful expert before anything is written
    # the velocities are left out where the state has any
    if cfg.drop_velocities and not any(is_velocity(n) for n in env.unwrapped.STATE_LABELS):
        cfg = replace(cfg, drop_velocities=False)
    # one writer of the run folder (and the round datasets inside it): a second one is refused at once
    with folder_lock(cfg.out, "vitreo train dagger"):
        return _train(cfg, resume, env, expert)


def _train(cfg: DAggerConfig, resume: bool, env, expert) -> dict:
    out = _prepare(cfg, resume)
    torch.set_num_threads(max(1, int(cfg.torch_threads)))  # the rollouts' inference (bc.train sets its own)
    done = _logged_rounds(out / "log.csv")
    if done and max(done) > cfg.rounds:
        raise ValueError(f"--rounds {cfg.rounds}: the run in {out} has already logged round {max(done)}; resume it "
                         f"with --rounds {max(done)} or more")
    first = _first_stale_round(cfg, done, out)
    log = CsvLog(out / "log.csv", LOG_FIELDS, keep_until=None if first is None else first - 1, key="round")
    if first is not None:  # after the log's rewrite: killed in between, _train_round trains such a BC run anew
        for r in (r for r in done if r >= first):
            shutil.rmtree(out / "bc" / f"round-{r:02d}", ignore_errors=True)
        done = {r for r in done if r < first}
    eval_env = make_eval_env(cfg)
    bar = tqdm(total=cfg.rounds + 1, initial=len(done & set(range(cfg.rounds + 1))), desc="dagger", unit="round",
               disable=not cfg.progress)
    policy, last = None, {}
    try:
        for rnd in range(cfg.rounds + 1):
            t0 = time.perf_counter()
            data = out / "data" / f"round-{rnd:02d}"
            bc_run = out / "bc" / f"round-{rnd:02d}"
            rollout_success = float("nan")
            if not is_dataset(data) or not (data / "meta" / "vitreo.json").is_file():
                shutil.rmtree(data, ignore_errors=True)
                data.parent.mkdir(parents=True, exist_ok=True)
                if rnd == 0 and cfg.dataset:
                    _write_round(cfg, env, Path(cfg.dataset).resolve(), data, [], rnd)
                else:
                    if rnd > 0 and policy is None:
                        policy = BCPolicy.load(latest_checkpoint(out / "bc" / f"round-{rnd - 1:02d}"))
                    prev = out / "data" / f"round-{rnd - 1:02d}"
                    # slots continue the previous aggregate's, so every episode of a round's dataset has its own
                    first_slot = max((int(e.get("slot", -1)) for e in read_sidecar(prev)["episodes"]),
                                     default=-1) + 1 if rnd > 0 else 0
                    eps, rollout_success = _collect(cfg, env, expert, policy, rnd, bar, first_slot)
                    _write_round(cfg, env, out / "data" / f"round-{rnd - 1:02d}" if rnd > 0 else None, data, eps,
                                 rnd)
            if rnd not in done and rollout_success != rollout_success:  # collected before a kill: from its episodes
                rollout_success = _round_success(data, rnd)
            loss = _train_round(cfg, data, bc_run, rnd)
            policy = BCPolicy.load(latest_checkpoint(bc_run, ("model.safetensors", "bc_config.json")))
            side = read_sidecar(data)
            n_eps, n_frames = len(side["episodes"]), int(sum(e["length"] for e in side["episodes"]))
            if rnd not in done:
                ck = latest_checkpoint(bc_run, ("model.safetensors", "bc_config.json"))
                save_checkpoint(out, rnd, lambda folder, ck=ck: [shutil.copy2(ck / f, folder / f)
                                                                for f in ("model.safetensors", "bc_config.json")])
                ev = _evaluate(eval_env, policy, cfg.eval_episodes)
                cov = _coverage(eval_env, policy, cfg.coverage_spacing_deg)
                last = {"round": rnd, "episodes": n_eps, "frames": n_frames, "beta": beta_of(cfg, rnd),
                        "rollout_success": rollout_success, "eval_success": ev, "eval_coverage": cov,
                        "bc_loss": loss,
                        "seconds": round(time.perf_counter() - t0, 2)}
                log.write(**last)
                learning_curve_png({Path(cfg.out).name: out}, out / "learning_curve.png", title=cfg.env_id)
                done.add(rnd)
                bar.update(1)
    finally:
        bar.close()
        log.close()
        env.close()
        eval_env.close()
    if not last and (out / "log.csv").is_file():  # every round was logged before this call
        last = (read_csv_numbers(out / "log.csv") or [{}])[-1]
    final = out / "data" / f"round-{cfg.rounds:02d}"
    side = read_sidecar(final)
    return {"run": str(out), "rounds": cfg.rounds, "episodes": len(side["episodes"]),
            "frames": int(sum(e["length"] for e in side["episodes"])), "dataset": str(final),
            "eval_success": last.get("eval_success", float("nan")),
            "eval_coverage": last.get("eval_coverage", float("nan"))}


