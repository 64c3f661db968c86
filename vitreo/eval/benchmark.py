"""``vitreo benchmark``: a suite of cells, each demos -> train -> eval against the analytic baseline.

A **suite** is a TOML file (the shipped ones: ``vitreo/eval/suites/default.toml``, the README's results
rows, and ``quick.toml``, every policy family on tiny budgets). ``[defaults]`` holds fields every cell
inherits (tables are merged key by key); each ``[[cells]]`` entry is one cell:

============  ==========================================================================================
``name``      unique; letters, digits, ``.``, ``_``, ``-`` (its folder: ``DIR/cells/<name>/``)
``env``       a registered environment id (``vitreo envs``)
``family``    ``analytic`` | ``bc`` | ``dagger`` | ``act`` | ``diffusion`` | ``ppo`` | ``sac`` | ``residual``
              (``vitreo train ppo --residual``)
``action_mode``  the environment's action mode (default: its own), for training (dagger, the RL families)
              and evaluation; ``train = { obs_set = "sensors" }`` chooses the observation set of those
              families (bc / act / diffusion: ``demos = { obs_set = ... }``)
``obs``       ``state`` (default) or ``pixels`` (bc / act / diffusion: the demonstrations' observations)
``seeds``     training seeds (default ``[0, 1, 2]``; ``analytic`` has none: one evaluation)
``demos``     bc / act / diffusion: fields of :class:`~vitreo.datasets.config.DemosConfig` (``episodes``,
              ``target_region``, ``obs_set``, ``keep_failures``, ``commit_every``)
``data_from`` bc / act / diffusion, instead of ``demos``: the name of a ``dagger`` cell earlier in the suite
              (same environment, every seed of this cell among its seeds); training seed *s* trains on the
              final aggregate of that cell's seed *s* (``run/data/round-RR``: the expert's labels at the DAgger
              learners' states). It runs after that cell (``--only`` adds it), and again when that cell has
              run again since.
``train``     fields of the family's run configuration (:class:`~vitreo.train.config.BCConfig`,
              ``DAggerConfig``, ``LeRobotTrainConfig``, ``SB3Config``), e.g. ``steps``
``eval``      ``episodes``, ``targets`` (``random`` | ``grid``), ``seed`` (of episode 0), ``max_episode_steps``
``target``    thresholds (see :data:`TARGETS`): the cell's target is met when all of them are
``cpus``, ``gpus``  what the cell asks of a Ray worker (``cpus`` also sets the threads and env processes
              of its training); ``note``: shown in ``benchmark.md``
============  ==========================================================================================

Each (cell, training seed) runs in ``DIR/cells/<name>/seed-<s>/``: ``run/`` (the training run folder),
``eval/`` (``vitreo eval``'s outputs: ``metrics.json``, ``report.md``, ...), ``cell.json`` (its spec) and,
written atomically once everything else is complete, the completion marker ``done.json`` (timings and the
training's result). A cell with a marker is not run again. A killed one resumes where it was stopped, when
its ``cell.json`` is the same spec, seed and data: a finished training (``trained.json``) is evaluated again,
an unfinished one continues from its latest checkpoint (each trainer's ``--resume``: BC and DAgger end as
the uninterrupted run would; PPO / SAC start their environments' episodes again there and ACT / Diffusion
their data order, and ``benchmark.md`` lists the runs that were resumed), and ``attempts.json`` records each
attempt and the training time it kept (the marker's ``train_s`` adds them up). A failed cell, one killed
before its first checkpoint, and a ``data_from`` cell whose source has run again since are started afresh.
A failed cell writes ``error.txt`` (message and traceback) and ``error.json``; the others go on.
Demonstrations are shared between cells: ``DIR/demos/<key>/`` where the key is the environment, the
options, the number of episodes and the seed.

Seeds: evaluation episode *i* uses seed ``eval.seed + i`` (0, 1, ...); training seed *s* records its
demonstrations from seed :data:`DEMO_SEED_BASE` ``* (1 + s)`` and seeds the RL runs (weights and
environments) the same way, so training and evaluation seeds never overlap. BC, DAgger and LeRobot runs
use ``s`` as their own seed (weights, data order; DAgger's rollouts draw 32-bit ``SeedSequence`` seeds).

Backends: ``local`` runs the cells one at a time in this process; ``ray`` runs each (cell, seed) — and
before them each set of demonstrations — as a Ray task with the cell's ``num_cpus`` / ``num_gpus``,
at most ``workers`` at a time. On the local Ray, a task is submitted only when its CPUs are free (the
queue's first ready task waits for them), so the progress display's running tasks are the ones running and
a task's submit-to-start time is Ray's scheduling, not a wait for another cell; a cluster (``--ray-address``)
queues tasks beyond its free CPUs itself. Every stage seeds its RNGs and fixes its thread counts itself, so the two
backends give the same figures (tested).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import datetime
import fnmatch
import hashlib
import json
import math
import os
import re
import shutil
import socket
import sys
import time
import tomllib
import traceback
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

from vitreo import fileio, runs
from vitreo.eval import benchmark_report
from vitreo.eval.benchmark_report import (DONE, TARGETS, finished, read_done, seed_dir,  # noqa: F401  (the layout)
                                          stale_against)
from vitreo.eval.config import BenchmarkConfig  # noqa: F401  (the configuration of this entry point)

FAMILIES = ("analytic", "bc", "dagger", "act", "diffusion", "ppo", "sac", "residual")
DEMO_FAMILIES = ("bc", "act", "diffusion")  # trained from demonstrations
RL_FAMILIES = ("ppo", "sac", "residual")
DEFAULT_SEEDS = (0, 1, 2)  # the protocol's >= 3 training seeds (DESIGN.md)
# Demonstrations of training seed s start at seed DEMO_SEED_BASE * (1 + s) (and the RL runs are seeded so):
# evaluation seeds run from 0 up, so the two never overlap for suites of fewer than 100,000 episodes.
# (The README's pixel row was recorded with --seed 100000, the same choice.)
DEMO_SEED_BASE = 100_000
DEFAULT_EVAL_SEED = 0
CELL_FIELDS = ("name", "env", "family", "action_mode", "obs", "seeds", "demos", "data_from", "train", "eval", "target",
               "cpus", "gpus", "note")
EVAL_FIELDS = ("episodes", "targets", "seed", "max_episode_steps")
DEMOS_FIELDS = ("episodes", "target_region", "obs_set", "keep_failures", "commit_every", "action_noise", "zoom_view",
                "target_marker")
# the fields of a family's run configuration that the benchmark sets itself (not from the suite's `train`)
_OWN_TRAIN_FIELDS = ("dataset", "out", "seed", "env_id", "progress", "policy", "algo", "residual", "workers")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
# The Ray backend submits the families that take longest first (longest-processing-time-first keeps the
# workers busy to the end; the local backend keeps the suite's order -- the figures do not depend on it).
# Rank 0 first: ACT / Diffusion start `lerobot-train` (~40 s of start-up alone on 2 loaded cores), DAgger
# runs several BC trainings and rollouts, the rest are single trainings.
SUBMIT_RANK = {"act": 0, "diffusion": 0, "dagger": 1, "bc": 2, "ppo": 2, "sac": 2, "residual": 2, "analytic": 3}

class SuiteError(ValueError):
    """A suite file that cannot be run (one line, naming the file and the cell)."""


@dataclass
class Cell:
    name: str
    env: str
    family: str
    action_mode: str | None = None
    obs: str = "state"
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    demos: dict = field(default_factory=dict)
    data_from: str | None = None
    train: dict = field(default_factory=dict)
    eval: dict = field(default_factory=dict)
    target: dict = field(default_factory=dict)
    cpus: float = 1
    gpus: float = 0
    note: str = ""


@dataclass
class Suite:
    path: str
    cells: list[Cell]
    text: str = ""


# --------------------------------------------------------------------------------------------- the suite
def shipped_suite(name: str) -> Path:
    """The path of a suite shipped with vitreo (``default`` or ``quick``)."""
    return Path(str(resources.files("vitreo.eval") / "suites" / f"{name}.toml"))


def _train_config_class(family: str):
    from vitreo.train.config import BCConfig, DAggerConfig, LeRobotTrainConfig, SB3Config

    return {"bc": BCConfig, "dagger": DAggerConfig, "act": LeRobotTrainConfig, "diffusion": LeRobotTrainConfig,
            "ppo": SB3Config, "sac": SB3Config, "residual": SB3Config}.get(family)


def load_suite(path: str | Path) -> Suite:
    """Read and check a suite file; :class:`SuiteError` names the first problem."""
    import vitreo.envs as venvs

    path = Path(path)
    where = f"suite {path}"
    try:
        text = path.read_text()
    except OSError as exc:
        raise SuiteError(f"{where}: cannot read it ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SuiteError(f"{where}: not valid TOML ({exc})") from None
    unknown = sorted(set(doc) - {"defaults", "cells"})
    if unknown:
        raise SuiteError(f"{where}: unknown top-level entries {unknown} (expected [defaults] and [[cells]])")
    defaults = doc.get("defaults", {})
    raw = doc.get("cells")
    if not isinstance(defaults, dict) or not isinstance(raw, list) or not raw:
        raise SuiteError(f"{where}: no [[cells]] entries")
    cells, names = [], set()
    for i, entry in enumerate(raw):
        merged = copy.deepcopy(defaults)
        for k, v in entry.items():
            merged[k] = {**merged.get(k, {}), **v} if isinstance(v, dict) and isinstance(merged.get(k), dict) else v
        label = f"{where}: cell {entry.get('name', f'#{i + 1}')!r}"
        bad = sorted(set(merged) - set(CELL_FIELDS))
        if bad:
            raise SuiteError(f"{label}: unknown field(s) {bad}; known: {', '.join(CELL_FIELDS)}")
        for req in ("name", "env", "family"):
            if req not in entry and req not in defaults:
                raise SuiteError(f"{label}: missing field {req!r}")
        name = merged["name"]
        if not isinstance(name, str) or not _NAME.match(name):
            raise SuiteError(f"{label}: a name is letters, digits, '.', '_' and '-'")
        if name in names:
            raise SuiteError(f"{label}: a second cell of that name")
        names.add(name)
        if merged["env"] not in venvs.ENV_IDS:
            raise SuiteError(f"{label}: unknown environment id {merged['env']!r}; known: "
                             f"{', '.join(sorted(venvs.ENV_IDS))}")
        if merged["family"] not in FAMILIES:
            raise SuiteError(f"{label}: unknown policy family {merged['family']!r}; known: {', '.join(FAMILIES)}")
        if merged["family"] == "analytic" and "seeds" not in entry:
            merged["seeds"] = [0]  # the expert has no training seed: one evaluation
        try:
            cell = Cell(**merged)
        except TypeError as exc:
            raise SuiteError(f"{label}: {exc}") from None
        _check_cell(cell, label)
        if cell.data_from is not None:
            _check_data_from(cell, {c.name: c for c in cells}, label)
        cells.append(cell)
    return Suite(str(path.resolve()), cells, text)


def _check_data_from(c: Cell, earlier: dict, label: str) -> None:
    src = earlier.get(c.data_from)
    if src is None:
        raise SuiteError(f"{label}: data_from {c.data_from!r} is not a cell earlier in the suite"
                         + (f" (earlier cells: {', '.join(earlier)})" if earlier else ""))
    if src.family != "dagger":
        raise SuiteError(f"{label}: data_from {c.data_from!r} is a {src.family} cell; only a dagger cell's "
                         "aggregate can be trained on")
    if src.env != c.env or src.action_mode != c.action_mode:
        raise SuiteError(f"{label}: data_from {c.data_from!r} runs {src.env} ({src.action_mode or 'its own'} "
                         f"actions), this cell {c.env} ({c.action_mode or 'its own'} actions): train and evaluate "
                         "on the environment the data came from")
    missing = sorted(set(c.seeds) - set(src.seeds))
    if missing:
        raise SuiteError(f"{label}: data_from {c.data_from!r} has no training seed(s) {missing} (its seeds: "
                         f"{src.seeds}); training seed s trains on its seed s")


def _check_cell(c: Cell, label: str) -> None:
    for key, kind in (("demos", dict), ("train", dict), ("eval", dict), ("target", dict), ("seeds", list),
                      ("note", str), ("obs", str)):
        if not isinstance(getattr(c, key), kind):
            raise SuiteError(f"{label}: {key} must be a {'table' if kind is dict else kind.__name__}")
    if not c.seeds or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in c.seeds) \
            or len(set(c.seeds)) != len(c.seeds):
        raise SuiteError(f"{label}: seeds must be distinct integers >= 0, got {c.seeds}")
    for key in ("cpus", "gpus"):
        v = getattr(c, key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0 or (key == "cpus" and v <= 0):
            raise SuiteError(f"{label}: {key} must be a number {'> 0' if key == 'cpus' else '>= 0'}, got {v!r}")
    if c.obs not in ("state", "pixels"):
        raise SuiteError(f"{label}: obs must be 'state' or 'pixels', got {c.obs!r}")
    if c.obs == "pixels" and c.family not in DEMO_FAMILIES:
        raise SuiteError(f"{label}: obs 'pixels' is for families trained on demonstrations ({', '.join(DEMO_FAMILIES)})")
    from vitreo.envs import env_class

    cls = env_class(c.env)
    if c.action_mode is not None:
        if c.action_mode not in cls.ACTION_NAMES:
            raise SuiteError(f"{label}: {c.env} has no action mode {c.action_mode!r}; its modes: "
                             f"{', '.join(cls.ACTION_NAMES)}")
    bad = sorted(set(c.eval) - set(EVAL_FIELDS))
    if bad:
        raise SuiteError(f"{label}: unknown eval field(s) {bad}; known: {', '.join(EVAL_FIELDS)}")
    if c.eval.get("targets", "random") not in ("random", "grid"):
        raise SuiteError(f"{label}: eval targets must be 'random' or 'grid', got {c.eval['targets']!r}")
    if c.eval.get("targets") == "grid" and not getattr(cls, "GRID_TARGETS", True):
        raise SuiteError(f"{label}: {c.env} has no task on the grid of visible retinal targets; use random targets")
    for key in ("episodes", "max_episode_steps"):
        v = c.eval.get(key)
        if v is not None and (not isinstance(v, int) or v < 1):
            raise SuiteError(f"{label}: eval {key} must be an integer >= 1, got {v!r}")
    bad = sorted(set(c.target) - set(TARGETS))
    if bad:
        raise SuiteError(f"{label}: unknown target(s) {bad}; known: {', '.join(TARGETS)}")
    for k, v in c.target.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise SuiteError(f"{label}: target {k} must be a number, got {v!r}")
    if c.data_from is not None:
        if not isinstance(c.data_from, str) or not c.data_from:
            raise SuiteError(f"{label}: data_from must be the name of a dagger cell")
        if c.family not in DEMO_FAMILIES:
            raise SuiteError(f"{label}: {c.family} takes no data_from (only {', '.join(DEMO_FAMILIES)} train on data)")
        if c.demos:
            raise SuiteError(f"{label}: give a demos table or data_from, not both")
        if c.obs != "state":
            raise SuiteError(f"{label}: a DAgger aggregate holds state observations; data_from needs obs 'state'")
    elif c.family in DEMO_FAMILIES:
        if not c.demos:
            raise SuiteError(f"{label}: {c.family} trains from demonstrations: give a demos table "
                             "(at least episodes) or data_from (a dagger cell's aggregate)")
        bad = sorted(set(c.demos) - set(DEMOS_FIELDS))
        if bad:
            raise SuiteError(f"{label}: unknown demos field(s) {bad}; known: {', '.join(DEMOS_FIELDS)}")
        if not isinstance(c.demos.get("episodes"), int) or c.demos["episodes"] < 1:
            raise SuiteError(f"{label}: demos episodes must be an integer >= 1")
        if c.demos.get("target_region", "patch") not in ("patch", "visible"):
            raise SuiteError(f"{label}: demos target_region must be 'patch' or 'visible'")
        if c.demos.get("obs_set", "privileged") not in ("privileged", "sensors"):
            raise SuiteError(f"{label}: demos obs_set must be 'privileged' or 'sensors'")
        from vitreo.envs import env_class

        if c.demos.get("obs_set") == "sensors" and env_class(c.env).SENSOR_LABELS is None:
            raise SuiteError(f"{label}: demos obs_set 'sensors': {c.env} has no sensors observation set")
        from vitreo.datasets.config import DemosConfig
        from vitreo.options import check

        try:  # the bounds the command line enforces (a finite action_noise >= 0, commit_every >= 1, ...)
            check(DemosConfig(env_id=c.env, obs=c.obs, **c.demos))
        except (TypeError, ValueError) as exc:
            raise SuiteError(f"{label}: demos {exc}") from None
    elif c.demos:
        raise SuiteError(f"{label}: {c.family} takes no demos table (only {', '.join(DEMO_FAMILIES)} do)")
    cfg_cls = _train_config_class(c.family)
    if cfg_cls is None:
        if c.train:
            raise SuiteError(f"{label}: the analytic expert is not trained: no train table")
        return
    known = [f.name for f in dataclasses.fields(cfg_cls) if f.name not in _OWN_TRAIN_FIELDS]
    bad = sorted(set(c.train) - set(known))
    if bad:
        raise SuiteError(f"{label}: unknown train field(s) {bad} for {c.family} ({cfg_cls.__name__}); known: "
                         f"{', '.join(known)}")
    from vitreo.options import check

    for f in dataclasses.fields(cfg_cls):
        if f.name not in c.train or f.default is None or f.default is dataclasses.MISSING:
            continue
        want = type(f.default)
        v = c.train[f.name]
        if not (isinstance(v, want) or (want is float and isinstance(v, int))) or (want is int and isinstance(v, bool)):
            raise SuiteError(f"{label}: train {f.name} must be of type {want.__name__}, got {v!r}")
    try:
        check(cfg_cls(**c.train))  # the bounds and choices the command line enforces (e.g. steps >= 1)
    except ValueError as exc:
        raise SuiteError(f"{label}: train {exc}") from None


def select(suite: Suite, only: str | None) -> list[Cell]:
    """The cells whose name matches one of the comma-separated glob patterns of ``only`` (all if None), and
    the cells whose data they train on (``data_from``)."""
    if not only:
        return list(suite.cells)
    pats = [p.strip() for p in only.split(",") if p.strip()]
    for p in pats:
        if not any(fnmatch.fnmatchcase(c.name, p) for c in suite.cells):
            raise ValueError(f"--only {p!r} matches no cell of {suite.path}; its cells: "
                             f"{', '.join(c.name for c in suite.cells)}")
    wanted = {c.name for c in suite.cells if any(fnmatch.fnmatchcase(c.name, p) for p in pats)}
    for c in reversed(suite.cells):  # a source is earlier in the suite than the cells that use it
        if c.name in wanted and c.data_from:
            wanted.add(c.data_from)
    return [c for c in suite.cells if c.name in wanted]


# ------------------------------------------------------------------------------------- demonstrations
def demos_spec(cell: Cell, seed: int) -> dict | None:
    """What identifies a cell's demonstrations (None for the families that need none)."""
    if cell.family not in DEMO_FAMILIES or cell.data_from:
        return None
    env_kwargs = {"action_mode": cell.action_mode} if cell.action_mode else {}
    return {"env_id": cell.env, "obs": cell.obs, "episodes": int(cell.demos["episodes"]),
            "target_region": cell.demos.get("target_region", "patch"),
            "keep_failures": bool(cell.demos.get("keep_failures", False)),
            "commit_every": int(cell.demos.get("commit_every", 10)),
            "seed": DEMO_SEED_BASE * (1 + seed), "env_kwargs": env_kwargs,
            # only where given: the folders of demonstrations recorded before the field existed keep their key
            **({"obs_set": cell.demos["obs_set"]} if "obs_set" in cell.demos else {}),
            **({"action_noise": float(cell.demos["action_noise"])} if "action_noise" in cell.demos else {}),
            **({"zoom_view": bool(cell.demos["zoom_view"])} if "zoom_view" in cell.demos else {}),
            **({"target_marker": str(cell.demos["target_marker"])} if "target_marker" in cell.demos else {})}


def demos_key(spec: dict) -> str:
    """A folder name for ``spec``: readable, with a hash of every field."""
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:8]
    env = spec["env_id"].split("/")[-1]
    mode = f"_{spec['env_kwargs']['action_mode']}" if spec["env_kwargs"].get("action_mode") else ""
    obs = spec["obs"] + ("_sensors" if spec.get("obs_set") == "sensors" else "")
    return f"{env}{mode}_{obs}_{spec['target_region']}_{spec['episodes']}ep_seed{spec['seed']}_{digest}"


def demos_complete(root: Path, spec: dict) -> bool:
    from vitreo.datasets.store import is_dataset, read_sidecar

    return is_dataset(root) and len(read_sidecar(root).get("episodes", [])) >= spec["episodes"]


def run_demos_job(spec: dict, root: str) -> dict:
    """Record ``spec``'s demonstrations into ``root`` (resumes a partial folder). A Ray task's body too."""
    from vitreo.datasets.config import DemosConfig
    from vitreo.datasets.demos import run as run_demos

    start = time.time()
    t0 = time.perf_counter()
    try:
        run_demos(DemosConfig(root=root, workers=1, progress=False, **spec))
    except Exception as exc:  # noqa: BLE001 - recorded, the cells that need it fail with it
        return {"status": "failed", "root": root, "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(), "started": start, "ended": time.time()}
    return {"status": "finished", "root": root, "seconds": time.perf_counter() - t0, "started": start,
            "ended": time.time()}


# --------------------------------------------------------------------------------------------- a cell
@contextlib.contextmanager
def _threads(cpus: float):
    """OMP / MKL threads of the subprocesses a cell starts (``lerobot-train``) set to its CPUs, whatever
    the backend (Ray sets them in its workers, a local run would not): the same arithmetic, the same figures."""
    n = str(max(1, int(cpus)))
    keys = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: n for k in keys})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _seed_all(seed: int) -> None:
    import random

    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _train(cell: Cell, seed: int, run_dir: Path, dataset: str | None, resume: bool = False) -> dict:
    cls = _train_config_class(cell.family)
    kw = dict(cell.train, out=str(run_dir), progress=False)
    if cell.family == "bc":
        from vitreo.train.bc import train

        return train(cls(dataset=dataset, seed=seed, **kw), resume=resume)
    if cell.family == "dagger":
        from vitreo.train.dagger import train

        return train(cls(env_id=cell.env, seed=seed, action_mode=cell.action_mode, **kw), resume=resume)
    if cell.family in ("act", "diffusion"):
        from vitreo.train.lerobot_train import train

        kw.setdefault("data_workers", max(0, int(cell.cpus) - 1))  # the cell's CPUs: the training and its loaders
        return train(cls(policy=cell.family, dataset=dataset, seed=seed, **kw), resume=resume)
    from vitreo.train.sb3 import train

    n_envs = int(kw.get("n_envs", cls.n_envs))
    return train(cls(algo="sac" if cell.family == "sac" else "ppo", residual=cell.family == "residual",
                     env_id=cell.env, seed=DEMO_SEED_BASE * (1 + seed), action_mode=cell.action_mode,
                     workers=max(1, min(int(cell.cpus), n_envs)), **kw), resume=resume)


ATTEMPTS = "attempts.json"  # in a seed's folder: each attempt's start and the training time it kept
TRAINED = "trained.json"  # in a seed's folder: the training's result, written when it returned


def _cell_spec(cell_dict: dict, seed: int, dataset: str | None) -> dict:
    """What a seed folder's ``cell.json`` holds: the suite entry, the seed and the data it trains on."""
    return {"cell": cell_dict, "seed": seed, "dataset": dataset}


def _read_attempts(d: Path) -> list[dict]:
    """The attempts ``d``'s ``attempts.json`` records; [] where it is missing, cut short or not ours."""
    try:
        attempts = fileio.read_json(d / ATTEMPTS)["attempts"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    ok = isinstance(attempts, list) and all(isinstance(a, dict) and isinstance(a.get("started"), (int, float))
                                             for a in attempts)
    return attempts if ok else []


def _resumable(d: Path, spec: dict, cell: Cell) -> tuple[str | None, list[dict], dict | None]:
    """How an interrupted attempt in ``d`` goes on: ``"eval"`` (its training finished), ``"train"`` (from the
    run's latest checkpoint), or None (start afresh: an analytic cell, nothing there, a failure, another spec,
    no checkpoint, or a ``data_from`` cell whose source has run again since its first attempt: trained on an
    older aggregate); with the attempts so far and ``trained.json`` (None where training had not returned)."""
    afresh = None, [], None
    if cell.family == "analytic" or not d.is_dir() or (d / "error.json").exists():
        return afresh
    attempts = _read_attempts(d)
    try:
        same = fileio.read_json(d / "cell.json") == json.loads(json.dumps(spec, default=str))
        trained = fileio.read_json(d / TRAINED) if (d / TRAINED).is_file() else None
    except (OSError, ValueError, KeyError, TypeError):  # a file cut short or not ours
        return afresh
    if not same or not attempts:
        return afresh
    if cell.data_from:  # the source's seed folder beside this cell's: cells/<source>/seed-<s>
        if stale_against(read_done(d.parent.parent / cell.data_from / d.name), attempts[0].get("started")):
            return afresh
    if trained is not None:
        return "eval", attempts, trained
    return ("train", attempts, None) if _last_checkpoint(d / "run") is not None else afresh


def _last_checkpoint(run_dir: Path) -> Path | None:
    """What points at a run's latest checkpoint: vitreo's ``checkpoints/last`` file (BC, DAgger, SB3), or
    LeRobot's ``checkpoints/last`` link to its newest checkpoint folder (ACT, Diffusion); None before the first."""
    from vitreo.runs import LAST

    last = run_dir / "checkpoints" / LAST
    if last.is_file() or (last / "pretrained_model" / "train_config.json").is_file():
        return last
    return None


def _kept_train_s(attempt: dict, run_dir: Path) -> float:
    """The training time an interrupted attempt kept: from its training's start to the latest checkpoint,
    when that checkpoint is its own (the steps after it are trained again)."""
    last = _last_checkpoint(run_dir)
    started = attempt.get("train_started")
    if started is None or last is None:
        return 0.0
    return max(0.0, last.stat().st_mtime - started)  # LeRobot's link: its checkpoint folder's time


def _eval_config(cell: Cell, policy: str, out: Path):
    from vitreo.eval.config import EvalConfig

    env_kwargs = {}
    if cell.action_mode:
        env_kwargs["action_mode"] = cell.action_mode
    if cell.eval.get("max_episode_steps"):
        env_kwargs["max_episode_steps"] = int(cell.eval["max_episode_steps"])
    return EvalConfig(env_id=cell.env, policy=policy, baseline=None if cell.family == "analytic" else "analytic",
                      episodes=int(cell.eval.get("episodes", EvalConfig.episodes)),
                      seed=int(cell.eval.get("seed", DEFAULT_EVAL_SEED)), targets=cell.eval.get("targets", "random"),
                      out=str(out), env_kwargs=env_kwargs, workers=1, progress=False)


def run_cell(cell_dict: dict, seed: int, seed_dir: str, dataset: str | None = None) -> dict:
    """One (cell, training seed): train (unless analytic), evaluate against the analytic baseline, and write
    the completion marker. Never raises: a failure is recorded in ``error.txt`` / ``error.json`` and returned.
    The body of a Ray task, and what the local backend calls."""
    start = time.time()
    cell = Cell(**cell_dict)
    d = Path(seed_dir)
    spec = _cell_spec(cell_dict, seed, dataset)
    how, attempts, trained = _resumable(d, spec, cell)
    if how is None:
        if d.exists():  # an earlier attempt that failed, or was killed before anything could be kept
            shutil.rmtree(d)
        d.mkdir(parents=True)
        fileio.write_json(d / "cell.json", spec)
    else:  # killed: its training goes on from where it was, its evaluation is made again
        if how == "train":
            attempts[-1]["train_s_kept"] = _kept_train_s(attempts[-1], d / "run")
        if (d / "eval").exists():
            shutil.rmtree(d / "eval")
    attempts.append({"started": start, "resumed": how})
    fileio.write_json(d / ATTEMPTS, {"attempts": attempts})
    timings: dict = {}
    try:
        with _threads(cell.cpus):
            train_result = None
            policy = "analytic"
            if how == "eval":
                train_result, timings["train_s"] = trained["train_result"], trained["train_s"]
                policy = str(d / "run")
            elif cell.family != "analytic":
                if cell.family in DEMO_FAMILIES and not dataset:
                    raise RuntimeError("no demonstrations for this cell")
                if cell.data_from:
                    from vitreo.datasets.store import is_dataset

                    if not is_dataset(Path(dataset)):
                        raise RuntimeError(f"the aggregate of cell {cell.data_from!r} seed {seed} is not at "
                                           f"{dataset} (did that cell finish?)")
                _seed_all(seed)
                t = time.perf_counter()
                attempts[-1]["train_started"] = time.time()
                fileio.write_json(d / ATTEMPTS, {"attempts": attempts})
                train_result = _train(cell, seed, d / "run", dataset, resume=how == "train")
                timings["train_s"] = time.perf_counter() - t + sum(a.get("train_s_kept", 0.0) for a in attempts)
                fileio.write_json(d / TRAINED, {"train_result": train_result, "train_s": timings["train_s"]},
                                  default=str)
                policy = str(d / "run")
            from vitreo.eval.run import run as run_eval

            _seed_all(seed)  # a policy that samples (Diffusion) draws from torch's global generator
            t = time.perf_counter()
            run_eval(_eval_config(cell, policy, d / "eval"))
            timings["eval_s"] = time.perf_counter() - t
    except Exception as exc:  # noqa: BLE001 - a failed cell is recorded and the suite goes on
        msg = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        tb = traceback.format_exc()
        fileio.atomic_write(d / "error.txt", f"{msg}\n\n{tb}")
        fileio.write_json(d / "error.json", {"status": "failed", "error": msg, "started": start, "ended": time.time()})
        return {"status": "failed", "cell": cell.name, "seed": seed, "error": msg, "started": start,
                "ended": time.time()}
    prov = runs.provenance()  # before "ended": its git calls (~25 ms) are the cell's, not Ray's scheduling
    ended = time.time()
    marker = {"status": "finished", "cell": cell.name, "seed": seed, "started": start, "ended": ended,
              **timings, "wall_s": ended - start, "train_result": train_result, "dataset": dataset,
              "provenance": prov, "attempts": len(attempts),
              "resumed": [a["resumed"] for a in attempts[1:]], "first_started": attempts[0]["started"]}
    fileio.write_json(d / DONE, marker, default=str)  # last: everything above is complete
    return marker


# ------------------------------------------------------------------------------------------ the runner
def resolve_suite(cfg: BenchmarkConfig) -> Path:
    if cfg.quick and cfg.suite:
        raise ValueError("--quick runs the shipped quick suite: give --quick or --suite FILE, not both")
    if cfg.suite:
        return Path(cfg.suite)
    return shipped_suite("quick" if cfg.quick else "default")


def check_config(cfg: BenchmarkConfig) -> tuple[Suite, list[Cell]]:
    """The suite and the selected cells, or a clear error, before anything is written."""
    from vitreo.options import check

    check(cfg)
    if cfg.ray_address and cfg.backend != "ray":
        raise ValueError("--ray-address needs --backend ray")
    if cfg.backend == "local" and cfg.workers > 1:
        raise ValueError("--workers K > 1 needs --backend ray (the local backend runs one cell at a time in "
                         "this process)")
    suite = load_suite(resolve_suite(cfg))
    cells = select(suite, cfg.only)
    out = Path(cfg.out)
    if out.is_file():
        raise NotADirectoryError(f"--out {out} is a file")
    if out.is_dir() and any(out.iterdir()) and not (out / "config.json").is_file():
        raise ValueError(f"--out {out} exists and does not hold a benchmark (no config.json); choose another "
                         "folder")
    return suite, cells


def run(cfg: BenchmarkConfig) -> dict:
    """Run (or resume) the suite into ``cfg.out`` and write ``benchmark.json``, ``benchmark.md`` and the
    plots; returns the contents of ``benchmark.json``."""
    suite, cells = check_config(cfg)
    from vitreo.locks import folder_lock

    with folder_lock(cfg.out, "vitreo benchmark"):  # one writer of the benchmark folder
        return _run(cfg, suite, cells)


def status(cfg: BenchmarkConfig) -> dict:
    """What ``cfg.out`` holds so far, without running or writing anything (no lock: safe beside the
    ``vitreo benchmark`` that is filling it): the suite that folder runs (its copy ``suite.toml``, or
    ``--suite`` / ``--quick`` where given), each (cell, seed) as finished, failed, running, interrupted (started,
    no marker, nothing running it: :func:`_started_status`, with what it does or what a rerun does with it in
    ``detail``) or pending, and the table ``benchmark.md`` would hold now. Returns the rows
    (as :func:`benchmark_report.collect`), the counts and ``markdown``."""
    out = Path(cfg.out)
    if not (out / "config.json").is_file():
        raise ValueError(f"--out {out} holds no benchmark (no config.json): nothing to report")
    if cfg.suite or cfg.quick:
        suite = load_suite(resolve_suite(cfg))
    elif (out / "suite.toml").is_file():
        suite = load_suite(out / "suite.toml")
    else:
        raise ValueError(f"--out {out} has no copy of its suite (suite.toml); give --suite FILE")
    cells = select(suite, cfg.only)
    rows = benchmark_report.collect(out, cells, {})
    by_name = {c.name: c for c in suite.cells}
    for row, cell in zip(rows, cells):
        for s, e in row["seeds"].items():
            if e["status"] == "not run" and (seed_dir(out, cell, int(s)) / "cell.json").is_file():
                # started, no marker or error yet: running now, or killed mid-cell
                e["status"], e["detail"] = _started_status(out, cell, int(s), by_name)
    counts = {k: sum(e["status"] == k for r in rows for e in r["seeds"].values())
              for k in ("finished", "failed", "running", "interrupted", "stale", "not run")}
    ran = fileio.read_json(out / "config.json")
    result = {"suite": suite.path, "backend": ran.get("backend", "?"), "workers": ran.get("workers", "?"),
              "status_only": True, "counts": counts, "finished": counts["finished"], "failed": counts["failed"],
              "not_run": counts["not run"] + counts["stale"] + counts["running"] + counts["interrupted"],
              "cells": rows, "plots": []}
    result["markdown"] = benchmark_report.render_markdown(result)
    return result


def _checkpoint_name(run_dir: Path) -> str | None:
    """The name of a run's latest checkpoint (``step-000120000``, LeRobot's ``006000``), or None."""
    last = _last_checkpoint(run_dir)
    if last is None:
        return None
    if last.is_symlink():  # LeRobot's link to its newest checkpoint folder
        return Path(os.readlink(last)).name
    try:
        return last.read_text().strip() or None
    except (OSError, UnicodeDecodeError):
        return None


def _started_status(out: Path, cell: Cell, seed: int, by_name: dict) -> tuple[str, str]:
    """(``"running"`` | ``"interrupted"``, what it is doing or what a rerun does with it) of a (cell, seed)
    that started and has neither a marker nor an error. Running: its training or evaluation holds its
    folder's lock (the holder's side file names a live process; one on another host is taken as running), or
    the benchmark holding ``out`` started this attempt (it is between two stages). Otherwise it was killed."""
    from vitreo import locks

    d = seed_dir(out, cell, seed)
    holders = [(sub, rec) for sub in ("run", "eval") if (rec := locks.read_holder(d / sub)) is not None]
    live = [(sub, rec) for sub, rec in holders if locks.holder_state(rec) != "gone"]
    attempts = _read_attempts(d)  # [] for a file cut short or not ours: the run starts such a cell afresh
    if not live and attempts:
        bench = locks.read_holder(out)
        if bench is not None and locks.holder_state(bench) != "gone":
            try:
                since = datetime.datetime.strptime(bench["started"], "%Y-%m-%dT%H:%M:%S%z").timestamp()
            except (KeyError, TypeError, ValueError):
                since = math.inf
            if attempts[-1]["started"] >= since - 1.0:  # the side file has whole seconds
                live = [("cell", bench)]
    name = _checkpoint_name(d / "run")
    steps = cell.train.get("steps") if cell.family != "dagger" else None  # DAgger's are per round
    of = f" of {steps:,} steps" if isinstance(steps, int) else ""
    if cell.family == "dagger" and name and name.startswith("step-") and name[5:].isdigit():
        of = f" (DAgger's round {int(name[5:])})"
    n = f"attempt {len(attempts)}, " if len(attempts) > 1 else ""
    if live:
        sub, rec = live[0]
        where = "" if rec.get("host") in (None, socket.gethostname()) else (
            f" on host {rec['host']}, not this one, so not checked: interrupted if no process there runs it")
        if sub == "eval" or (d / TRAINED).is_file():
            doing = "evaluating"
        elif cell.family == "analytic":
            doing = "evaluating the analytic expert"
        else:
            doing = f"training, latest checkpoint {name}{of}" if name else "training, no checkpoint yet"
        return "running", f"{n}{doing}{where}"
    dataset, _ = _dataset_for(out, cell, seed, {}, by_name)
    how, _, _ = _resumable(d, _cell_spec(asdict(cell), seed, dataset), cell)
    if how == "eval":
        return "interrupted", f"{n}its training finished: a rerun evaluates it again"
    if how == "train":
        return "interrupted", f"{n}a rerun resumes its training from checkpoint {name}{of}"
    return "interrupted", f"{n}a rerun starts it afresh"


class _Progress:
    """One tqdm bar over the (cell, seed) jobs; a line per job that starts, finishes or fails."""

    def __init__(self, total: int, cached: int, enabled: bool) -> None:
        from tqdm import tqdm

        self.tqdm = tqdm
        self.bar = tqdm(total=total, initial=cached, desc="benchmark", unit="cell", disable=not enabled)
        self.enabled = enabled
        self.running: set[str] = set()
        self.failed = 0

    def say(self, text: str) -> None:
        if self.enabled:
            self.tqdm.write(text)

    def start(self, label: str) -> None:
        self.running.add(label)
        self.say(f"  running   {label}")
        self._post()

    def end(self, label: str, rec: dict) -> None:
        self.running.discard(label)
        if rec.get("status") == "finished":
            self.say(f"  finished  {label} ({rec.get('wall_s', 0.0):.1f} s)")
        else:
            self.failed += 1
            self.say(f"  FAILED    {label}: {rec.get('error')}")
        self.bar.update(1)
        self._post()

    def _post(self) -> None:
        self.bar.set_postfix(running=len(self.running), failed=self.failed)

    def close(self) -> None:
        self.bar.close()


def _run(cfg: BenchmarkConfig, suite: Suite, cells: list[Cell]) -> dict:
    out = Path(cfg.out).resolve()  # the paths the markers record (run, dataset) are absolute, whatever --out
    out.mkdir(parents=True, exist_ok=True)
    fileio.write_json(out / "config.json", {**asdict(cfg), "suite_path": suite.path})
    fileio.atomic_write(out / "suite.toml", suite.text)
    jobs = [(c, s) for c in cells for s in c.seeds]
    by_name = {c.name: c for c in suite.cells}
    pending = [(c, s) for c, s in jobs if finished(out, c, s, by_name) is None]
    redone = [f"{c.name}/{s}" for c, s in pending if read_done(seed_dir(out, c, s)) is not None]
    if redone:  # finished with another spec of the cell (or an older source aggregate): their results go
        print(f"vitreo benchmark: note: {len(redone)} finished run(s) of changed cells are run afresh, their "
              f"earlier results replaced: {', '.join(redone[:8])}{', ...' if len(redone) > 8 else ''}",
              file=sys.stderr)
    demo_specs: dict[str, dict] = {}
    for c, s in pending:
        spec = demos_spec(c, s)
        if spec is not None:
            demo_specs[demos_key(spec)] = spec
    demo_jobs = {k: sp for k, sp in demo_specs.items() if not demos_complete(out / "demos" / k, sp)}
    t0 = time.perf_counter()
    progress = _Progress(len(jobs), len(jobs) - len(pending), cfg.progress)
    timing: dict = {"backend": cfg.backend, "workers": cfg.workers, "cells_run": len(pending),
                    "cells_cached": len(jobs) - len(pending), "demos_run": len(demo_jobs)}
    try:
        if cfg.backend == "ray":
            results, demo_results = _run_ray(cfg, out, pending, demo_jobs, progress, timing, by_name)
        else:
            results, demo_results = _run_local(out, pending, demo_jobs, progress, by_name)
    finally:
        progress.close()
    timing["wall_s"] = time.perf_counter() - t0
    timing["demos"] = demo_results
    timing["cells"] = results
    fileio.write_json(out / "timing.json", timing, default=str)
    return benchmark_report.write(out, suite, suite.cells, cfg, timing)  # every cell: --only runs a part of it


def aggregate_dir(out: Path, source: Cell, seed: int) -> Path:
    """The final aggregate of a DAgger cell's training seed (``vitreo train dagger``'s ``data/round-RR``)."""
    from vitreo.train.config import DAGGER_GENERAL_DEFAULTS, DAGGER_TASK_DEFAULTS

    default = DAGGER_TASK_DEFAULTS.get(source.env, {}).get("rounds", DAGGER_GENERAL_DEFAULTS["rounds"])
    rounds = int(source.train.get("rounds") or default)  # the task's default where the cell gives none
    return (seed_dir(out, source, seed) / "run" / "data" / f"round-{rounds:02d}").resolve()


def _dataset_for(out: Path, cell: Cell, seed: int, demo_results: dict, by_name: dict,
                 results: dict | None = None) -> tuple[str | None, str | None]:
    """(dataset folder, error) of a cell's demonstrations or source aggregate (``results``: the (cell, seed)
    records of this run so far, for a source that failed in it)."""
    if cell.data_from:
        rec = (results or {}).get((cell.data_from, seed))
        if rec is not None and rec.get("status") != "finished":
            return None, f"its data_from cell {cell.data_from} seed {seed} failed: {rec.get('error')}"
        return str(aggregate_dir(out, by_name[cell.data_from], seed)), None
    spec = demos_spec(cell, seed)
    if spec is None:
        return None, None
    key = demos_key(spec)
    if key in demo_results and demo_results[key]["status"] != "finished":
        return None, f"its demonstrations {key} failed: {demo_results[key]['error']}"
    return str((out / "demos" / key).resolve()), None


def _failed_without_running(out: Path, cell: Cell, seed: int, error: str) -> dict:
    d = seed_dir(out, cell, seed)
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    fileio.atomic_write(d / "error.txt", error + "\n")
    rec = {"status": "failed", "cell": cell.name, "seed": seed, "error": error}
    fileio.write_json(d / "error.json", rec)
    return rec


def _run_local(out: Path, pending, demo_jobs: dict, progress: _Progress, by_name: dict) -> tuple[list, dict]:
    demo_results = {}
    for key, spec in demo_jobs.items():
        progress.say(f"  demos     {key}")
        demo_results[key] = run_demos_job(spec, str(out / "demos" / key))
        if demo_results[key]["status"] != "finished":
            progress.say(f"  FAILED    demos {key}: {demo_results[key]['error']}")
    results, by_key = [], {}
    for cell, seed in pending:  # suite order: a data_from source before the cells that use it
        label = f"{cell.name} seed {seed}"
        progress.start(label)
        dataset, err = _dataset_for(out, cell, seed, demo_results, by_name, by_key)
        if err:
            rec = _failed_without_running(out, cell, seed, err)
        else:
            rec = run_cell(asdict(cell), seed, str(seed_dir(out, cell, seed)), dataset)
        progress.end(label, rec)
        results.append(rec)
        by_key[(cell.name, seed)] = rec
    return results, demo_results


def _ray_env_vars() -> dict:
    keys = ("MUJOCO_GL", "HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE", "PYOPENGL_PLATFORM")
    return {k: os.environ[k] for k in keys if k in os.environ}


def _run_ray(cfg: BenchmarkConfig, out: Path, pending, demo_jobs: dict, progress: _Progress,
             timing: dict, by_name: dict) -> tuple[list, dict]:
    if not cfg.ray_address:
        # A local Ray's workers run this interpreter and this environment. Under `uv run` Ray would by default
        # start each worker through `uv run` in a packaged copy of the working folder instead (its uv hook),
        # measured here at ~17 s before a worker's first task on the loaded 2-core machine. (Read when ray is
        # first imported; a cluster keeps Ray's default, where the hook carries the environment to other hosts.)
        os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    import ray

    started = False
    t0 = time.perf_counter()
    if not ray.is_initialized():
        kw = dict(include_dashboard=False, log_to_driver=False)
        if cfg.ray_address:
            # a cluster's workers do not inherit this process's environment: its rendering / offline settings go
            # with the tasks. A local Ray's workers inherit it (its raylet starts from this process); a
            # runtime_env there would also keep the workers Ray prestarts at init from taking the first tasks
            # (measured here: the first two tasks started 2.7-3.0 s after ray.init with one, 0.8 s without)
            ray.init(address=cfg.ray_address, runtime_env={"env_vars": _ray_env_vars()}, **kw)
        else:
            # the local cluster's CPUs: the workers cap, or the largest request of a cell (the number of tasks
            # in flight is capped at `workers` below, whatever their requests)
            need = max([cfg.workers] + [math.ceil(c.cpus) for c, _ in pending])
            ray.init(num_cpus=need, **kw)
        started = True
    timing["ray_init_s"] = time.perf_counter() - t0
    # the local cluster's CPUs, to submit only what can start (a cluster may grow: Ray queues there)
    local_cpus = None if cfg.ray_address else float(ray.cluster_resources().get("CPU", 0)) or None
    try:
        gpus = ray.cluster_resources().get("GPU", 0)
        for c, _ in pending:
            if c.gpus > gpus:
                raise ValueError(f"cell {c.name!r} asks for {c.gpus:g} GPU(s); the Ray cluster has {gpus:g}")
        demo_task = ray.remote(max_retries=0)(run_demos_job)
        cell_task = ray.remote(max_retries=0)(run_cell)
        # one queue, slowest families first, each set of demonstrations just before the first cell that needs
        # it; a cell is submitted once its demonstrations are done, the next ready item runs meanwhile
        # (a cell trained on a DAgger cell's aggregate waits for that cell's seed when it runs now)
        items: list[_RayItem] = []
        running = {(c.name, s) for c, s in pending}
        for cell, seed in sorted(pending, key=lambda cs: SUBMIT_RANK[cs[0].family]):
            spec = demos_spec(cell, seed)
            need = ("demos", demos_key(spec)) if spec is not None and demos_key(spec) in demo_jobs else None
            if need is not None and all(it.key != need for it in items):
                items.append(_RayItem(need, demo_task.options(num_cpus=1),
                                      (demo_jobs[need[1]], str(out / "demos" / need[1])), f"demos {need[1]}",
                                      cpus=1))
            if cell.data_from and (cell.data_from, seed) in running:
                need = ("cell", cell.data_from, seed)
            dataset, _ = _dataset_for(out, cell, seed, {}, by_name)
            items.append(_RayItem(("cell", cell.name, seed), cell_task.options(num_cpus=cell.cpus, num_gpus=cell.gpus),
                                  (asdict(cell), seed, str(seed_dir(out, cell, seed)), dataset),
                                  f"{cell.name} seed {seed}", need, counted=True, cell=cell, cpus=cell.cpus))
        demo_results, results = {}, []
        for item, rec in _ray_pool(ray, items, cfg.workers, progress, local_cpus):
            if item.key[0] == "demos":
                demo_results[item.key[1]] = rec
                continue
            cell, seed = item.cell, item.key[2]
            if rec.get("status") != "finished" and not (seed_dir(out, cell, seed) / "error.txt").is_file():
                rec = dict(_failed_without_running(out, cell, seed, rec["error"]),  # its demos failed, or
                           **{k: rec[k] for k in ("submitted", "returned") if k in rec})  # the worker died
            results.append(rec)
    finally:
        if started:
            t = time.perf_counter()
            ray.shutdown()
            timing["ray_shutdown_s"] = time.perf_counter() - t
    return results, demo_results


@dataclass
class _RayItem:
    key: tuple
    fn: object
    args: tuple
    label: str
    need: tuple | None = None  # the key of the item that must have finished first
    counted: bool = False  # a (cell, seed) of the progress bar
    cell: Cell | None = None
    cpus: float = 1  # what the task asks of Ray


def _ray_pool(ray, items: list[_RayItem], workers: int, progress: _Progress, cpus: float | None = None):
    """Run ``items`` with at most ``workers`` in flight, each once what it needs has finished; yields (item,
    result) as they end. With ``cpus`` (the cluster's), the items in flight ask for at most that many CPUs
    together: the first ready item waits until its CPUs are free (one asking for more than ``cpus`` runs
    alone), so nothing waits inside Ray and the items after it keep their order. An item whose need failed
    is not submitted (its result says why). Each result gets ``submitted`` and ``returned`` (driver wall
    clock), beside the ``started`` / ``ended`` the task records, for the scheduling overhead."""
    queue = list(items)
    status: dict = {}
    flight: dict = {}
    while queue or flight:
        for item in [it for it in queue if it.need is not None and status.get(it.need, {}).get("status") == "failed"]:
            queue.remove(item)
            rec = {"status": "failed", "error": f"its {item.need[0]} {item.need[1]} failed: {status[item.need]['error']}"}
            if item.counted:
                progress.end(item.label, rec)
            yield item, rec
        while len(flight) < workers:
            ready = [it for it in queue if it.need is None or it.need in status]
            if not ready:
                break
            item = ready[0]
            used = sum(it.cpus for it, _ in flight.values())
            if cpus is not None and flight and used + item.cpus > cpus + 1e-9:
                break  # its CPUs are not free yet
            queue.remove(item)
            ref = item.fn.remote(*item.args)
            flight[ref] = (item, time.time())
            if item.counted:
                progress.start(item.label)
            else:
                progress.say(f"  {item.label}")
        if not flight:
            if queue:  # cannot happen: a need is always an item of the queue (demos before their cells)
                raise RuntimeError(f"benchmark: {queue[0].label} waits for {queue[0].need}, which never ran")
            continue
        done, _ = ray.wait(list(flight), num_returns=1)
        for ref in done:
            item, submitted = flight.pop(ref)
            try:
                rec = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - a worker that died, a task that could not run
                rec = {"status": "failed", "error": f"{type(exc).__name__}: {' '.join(str(exc).split())[:500]}"}
            rec = dict(rec, submitted=submitted, returned=time.time())
            status[item.key] = rec
            if item.counted:
                progress.end(item.label, rec)
            elif rec.get("status") != "finished":
                progress.say(f"  FAILED    {item.label}: {rec.get('error')}")
            yield item, rec
