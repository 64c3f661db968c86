"""``vitreo demos``: analytic-expert demonstrations written as a LeRobotDataset (format v3.0).

Episode *slots* 0..N-1 each become one episode. Slot ``i`` first tries seed ``seed + i``; when the
expert does not succeed cleanly there (and ``keep_failures`` is off) it tries further seeds derived
from ``(seed, i, attempt)``. Which seed fills a slot therefore depends only on the slot, never on the
number of workers or on interruptions, and re-running a command fills exactly the missing slots.

One worker records and writes in-process. ``workers=K`` splits the missing slots into K contiguous
ranges; each worker process records *and writes* its range into a shard dataset of its own next to the
root, and the shards are merged into the root with LeRobot's ``aggregate_datasets`` when they finish
(or are interrupted). ``backend="ray"`` runs the same shard jobs as Ray tasks.

Interruption: Ctrl-C or SIGTERM stops at the next episode boundary, commits what is complete and exits
with status 130; the dataset at ``root`` loads, and the same command resumes it. See ``store.py``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import time
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

from vitreo import fileio
from vitreo.datasets.check import require_intact
from vitreo.datasets.config import DemosConfig  # noqa: F401  (the configuration of this entry point)
import vitreo.envs as venvs
from vitreo.datasets.features import features_for
from vitreo.datasets.rollout import MAX_ATTEMPTS, NoisyCommands, is_clean, record_episode, slot_seed
from vitreo.datasets.store import (SIDECAR, DatasetStore, _episode_tables_in_memory, _exchange, check_recorded_facts,
                                   is_dataset, read_sidecar, staging_path)
from vitreo.locks import folder_lock
from vitreo.envs.retinal_reach import DEFAULT_TARGET_REGION, RetinalReachTask
from vitreo.policies import make_expert

INTERRUPTED_EXIT = 130


class Interrupted(Exception):
    """Raised when a demo run was stopped by Ctrl-C or SIGTERM after committing its complete episodes."""




class _StopFlag:
    """SIGINT/SIGTERM set a flag checked at episode boundaries (never mid-write)."""

    def __init__(self) -> None:
        self.stop = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (e.g. inside a Ray task)
                pass
        return self

    def _handle(self, signum, frame):  # noqa: ARG002
        self.stop = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def takes_target_region(env_id: str) -> bool:
    """Whether the task of ``env_id`` draws retinal targets from a region (the reach tasks)."""
    return issubclass(venvs.env_class(env_id), RetinalReachTask)


def _env_kwargs(cfg: DemosConfig) -> dict:
    kw = dict(cfg.env_kwargs, obs_mode=cfg.obs, obs_set=cfg.obs_set)
    if cfg.obs == "pixels":
        kw["image_size"] = cfg.image_size
        if cfg.zoom_view:
            kw["zoom_view"] = True
    region = kw.pop("target_region", cfg.target_region)
    if takes_target_region(cfg.env_id):
        kw["target_region"] = region
        kw["target_marker"] = cfg.target_marker
    elif cfg.target_marker != "dot":
        raise ValueError(f"--target-marker: {cfg.env_id} has no retinal target to mark (only the reach tasks do)")
    elif region != DEFAULT_TARGET_REGION:
        raise ValueError(f"--target-region: {cfg.env_id} does not draw retinal targets from a region "
                         "(only the reach tasks do)")
    return kw


def _dataset_meta(env, action_noise: float = 0.0, seed: int | None = None) -> dict:
    """The dataset-wide facts recorded in ``meta/vitreo.json``: the observation set, the target region of
    a reach task, DART's action noise (0: the expert's own commands) and the base seed of the episode slots
    (a resume with another would give a slot a seed another slot already has)."""
    base = env.unwrapped
    meta = {"obs_set": base.obs_set}
    if isinstance(base, RetinalReachTask):
        meta["target_region"] = base.target_region_spec()
        meta["target_marker"] = base.target_marker
    meta["action_noise"] = float(action_noise)
    if seed is not None:
        meta["seed"] = int(seed)
    return meta


def _check_resumed(cfg: DemosConfig, root: Path) -> None:
    """Refuse, before anything runs, to extend a dataset recorded for another env or with other facts
    (observation set, region, noise, seed; see :func:`vitreo.datasets.store.check_recorded_facts`) — even when it is
    complete already — and, for a dataset recorded before its seed was, a seed that an episode has already."""
    side = read_sidecar(root)
    if side.get("env_id") != cfg.env_id:  # before making the env: another env's kwargs may not apply to it
        check_recorded_facts(root, side, cfg.env_id, {})
    env = venvs.make(cfg.env_id, **_env_kwargs(cfg))
    try:
        check_recorded_facts(root, side, cfg.env_id, _dataset_meta(env, cfg.action_noise, cfg.seed))
    finally:
        env.close()
    have = {e["slot"] for e in side.get("episodes", [])}
    seeds = {e.get("seed"): e.get("slot") for e in side.get("episodes", [])}
    for slot in range(cfg.episodes):
        s = slot_seed(cfg.seed, slot, 0)
        if slot not in have and s in seeds:
            raise ValueError(f"{root}: --seed {cfg.seed} would record seed {s} again (slot {seeds[s]} has it); "
                             "resume with the --seed the dataset was recorded with, or use another --root")


def _kept(ep, cfg: DemosConfig) -> bool:
    """Whether a recorded episode goes into the dataset without --keep-failures: a successful, fault-free
    one; with DART's action noise, any fault-free one (see DemosConfig.action_noise)."""
    return is_clean(ep) or (cfg.action_noise > 0 and ep.fault is None)


def _region_text(spec: dict | None) -> str:
    if not spec:
        return "the task's own goals (no retinal target region)"
    if spec["name"] == "visible":
        return "the whole region of the retina the microscope sees through the pupil (`target_region` visible)"
    return (f"the ±{spec['half_angle_deg']:g}° patch around retinal angles {spec['center_angles_rad']} rad "
            "(`target_region` patch)")


def _noise_text(sigma) -> str:
    if not sigma:
        return ""
    return (f"- DART: every executed command was the expert's plus Gaussian noise (standard deviation {sigma:g} "
            "of full scale per axis); `action` is the expert's clean command at the state visited\n")


_OBS_SET_TEXT = {
    "privileged": "the simulator's truth: true tip, RCM error vector and eye rotation, which no surgical robot "
                  "measures; results on it are an upper bound",
    "sensors": "what a real system measures: encoders, the robot's kinematic model of tip and tool axis, the "
               "goal as the microscope sees it, the scleral force of a force-sensing instrument",
}


def dataset_card(sidecar: dict, root: Path) -> str:
    """The dataset card (README.md of the dataset folder) for the dataset at ``root``."""
    info = fileio.read_json(root / "meta" / "info.json")
    eps = sidecar["episodes"]
    kept = sum(1 for e in eps if e.get("kept_failure"))
    feats = "\n".join(f"| `{k}` | {v['dtype']} | {tuple(v['shape'])} |" for k, v in info["features"].items())
    return f"""---
tags: [LeRobot, vitreo, surgical-robotics, remote-center-of-motion]
---
# {sidecar['repo_id']}

Demonstrations of the analytic RCM expert of vitreo on `{sidecar['env_id']}`, recorded in simulation
(MuJoCo) with `vitreo demos`. Format: LeRobotDataset v{info.get('codebase_version', '3.0')}, written by
LeRobot's own writer; load it with

```python
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("{sidecar['repo_id']}", root="<this folder>")
```

- episodes: {len(eps)} ({kept} kept failures, flagged in `meta/vitreo.json`), frames: {info['total_frames']},
  {info['fps']} frames per second (the control rate)
- task per episode: {", ".join(sorted({e['task'] for e in eps}))!s}
- targets drawn in: {_region_text(sidecar.get('target_region'))}
- observation set: `{sidecar.get('obs_set', 'privileged')}` ({_OBS_SET_TEXT[sidecar.get('obs_set', 'privileged')]})
{_noise_text(sidecar.get('action_noise'))}- `action` is the commanded, normalized action (the environment's action space), not the next state
- per-frame diagnostics: `rcm_error_mm` (trocar to tool axis), `tip_error_mm` (tip to goal),
  `scleral_force_mN`; `next.reward`, `next.done`, `next.success` are the outcome of the frame's action
- `meta/vitreo.json` holds the env id, the compiled model's hash ({sidecar['model_hash']}) and each
  episode's seed, so every episode can be regenerated

| feature | dtype | shape |
|---|---|---|
{feats}

The papers behind the robot models: see the vitreo README ("Papers").
"""


def _run_range(cfg: DemosConfig, root: Path, slots: list[int], progress_queue=None, stop: _StopFlag | None = None,
               bar=None) -> int:
    """Record and write ``slots`` into the dataset at ``root``; return the number written."""
    env = venvs.make(cfg.env_id, **_env_kwargs(cfg))
    expert = make_expert(cfg.env_id, env)
    base = env.unwrapped
    store = DatasetStore(root, cfg.resolved_repo_id(), fps=base.metadata["render_fps"],
                         features=features_for(env, cfg.obs), env_id=cfg.env_id, model_hash=base.model_hash(),
                         robot_type=base.robot, commit_every=cfg.commit_every, commit_seconds=cfg.commit_seconds,
                         meta=_dataset_meta(env, cfg.action_noise, cfg.seed))
    store.card = dataset_card
    written = 0
    own_stop = stop is None
    ctx = _StopFlag() if own_stop else None
    stop = ctx.__enter__() if own_stop else stop
    try:
        for slot in slots:
            if stop.stop:
                break
            ep = None
            for attempt in range(MAX_ATTEMPTS):
                seed = slot_seed(cfg.seed, slot, attempt)
                if cfg.action_noise > 0:
                    noisy = NoisyCommands(expert, cfg.action_noise)
                    ep = record_episode(env, noisy, seed, slot, labeler=noisy.labeler())
                else:
                    ep = record_episode(env, expert, seed, slot)
                if _kept(ep, cfg) or cfg.keep_failures or stop.stop:
                    break
            if stop.stop:
                break  # the episode in progress is not written
            if not (_kept(ep, cfg) or cfg.keep_failures):
                raise RuntimeError(f"the expert failed on {MAX_ATTEMPTS} seeds for slot {slot} "
                                   f"(last fault: {ep.fault}); use --keep-failures to record failures")
            store.add(ep, kept_failure=not is_clean(ep))
            written += 1
            if progress_queue is not None:
                progress_queue.put(ep.length)
            if bar is not None:
                bar.update(1)
                bar.frames += ep.length
                bar.set_postfix(frames=bar.frames, fps=f"{bar.frames / max(time.perf_counter() - bar.t0, 1e-9):.0f}")
        store.commit()
    except BaseException:
        store.commit()  # keep every complete episode
        raise
    finally:
        env.close()
        if own_stop:
            ctx.__exit__(None, None, None)
    if stop.stop:
        raise Interrupted(f"stopped after writing {written} episodes")
    return written


def _shard_job(cfg_dict: dict, shard_root: str, slots: list[int], queue=None) -> int:
    """A worker's job: write ``slots`` into its own shard dataset. Runs in a separate process."""
    cfg = DemosConfig(**cfg_dict)
    _stop_with_parent()
    try:
        return _run_range(cfg, Path(shard_root), slots, progress_queue=queue)
    except Interrupted:
        return -1


def _stop_with_parent() -> None:
    """Linux: SIGTERM this worker when the process that started it dies (a killed ``vitreo demos``), so
    that no worker keeps writing once the root's write lock is free; SIGTERM commits its shard."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _shard_dirs(root: Path) -> list[Path]:
    return sorted(root.parent.glob(f".{root.name}.shard-*"))


@contextlib.contextmanager
def _quiet_aggregate():
    """LeRobot's ``aggregate_datasets`` without its two tqdm bars (vitreo's own bar covers the run): its
    module's ``tqdm.tqdm`` is, for the call, tqdm with ``disable=True``."""
    import functools
    import types

    import tqdm as tqdm_module
    from lerobot.datasets import aggregate

    real = aggregate.tqdm
    aggregate.tqdm = types.SimpleNamespace(tqdm=functools.partial(tqdm_module.tqdm, disable=True))
    try:
        yield
    finally:
        aggregate.tqdm = real


def merge_shards(root: Path, repo_id: str) -> int:
    """Merge every shard dataset next to ``root`` into ``root`` (LeRobot's ``aggregate_datasets``)."""
    shards = [s for s in _shard_dirs(root) if is_dataset(s)]
    for s in _shard_dirs(root):
        if not is_dataset(s):
            shutil.rmtree(s, ignore_errors=True)
    stage = staging_path(root)
    for s in _shard_dirs(root):
        shutil.rmtree(staging_path(s), ignore_errors=True)
    if not shards:
        return 0
    from lerobot.datasets.aggregate import aggregate_datasets

    _episode_tables_in_memory()  # each source's metadata load (and the result's) skips the Arrow cache
    sources = ([root] if is_dataset(root) else []) + shards
    shutil.rmtree(stage, ignore_errors=True)
    with _quiet_aggregate():
        aggregate_datasets(repo_ids=[repo_id] * len(sources), aggr_repo_id=repo_id, roots=sources, aggr_root=stage)
    side = None
    for src in sources:
        sc = read_sidecar(src)
        if side is None:
            side = dict(sc, episodes=[])
        for e in sc["episodes"]:
            side["episodes"].append(dict(e, episode_index=len(side["episodes"])))
    (stage / SIDECAR).write_text(json.dumps(side, indent=1))
    (stage / "README.md").write_text(dataset_card(side, stage))
    if root.exists():
        _exchange(stage, root)
        shutil.rmtree(stage)
    else:
        os.rename(stage, root)
    n = sum(len(read_sidecar(s)["episodes"]) for s in shards)
    for s in shards:
        shutil.rmtree(s)
    return n


def run(cfg: DemosConfig) -> dict:
    """Generate demonstrations until ``root`` holds ``cfg.episodes`` episodes; return a summary. Holds the
    write lock of ``root`` (:func:`vitreo.locks.folder_lock`): a second writer is refused at once."""
    _check_config(cfg)
    with folder_lock(cfg.root, "vitreo demos"):
        return _run(cfg)


def _check_config(cfg: DemosConfig) -> None:
    if cfg.episodes < 1:
        raise ValueError("--episodes must be at least 1")
    if cfg.obs not in ("state", "pixels"):
        raise ValueError(f"--obs must be 'state' or 'pixels', got {cfg.obs!r}")
    if cfg.zoom_view and cfg.obs != "pixels":
        raise ValueError("--zoom-view is a second microscope image: it needs --obs pixels")
    if cfg.workers < 1:
        raise ValueError("--workers must be at least 1")
    if cfg.backend not in ("local", "ray"):
        raise ValueError(f"--backend must be 'local' or 'ray', got {cfg.backend!r}")
    if cfg.ray_address and cfg.backend != "ray":  # it would run locally without a word
        raise ValueError("--ray-address needs --backend ray")
    if cfg.env_id not in venvs.ENV_IDS:
        raise ValueError(f"unknown environment id {cfg.env_id!r}; known: {', '.join(sorted(venvs.ENV_IDS))}")
    if cfg.commit_every < 1:
        raise ValueError("--commit-every must be at least 1")
    if not cfg.commit_seconds >= 0:  # NaN too
        raise ValueError("--commit-seconds must be 0 (no time bound) or more")
    root = Path(cfg.root)
    if root.is_file() or (root.is_dir() and not is_dataset(root) and any(root.iterdir())):
        raise ValueError(f"{root} exists and is not a LeRobotDataset (no meta/info.json); choose another --root "
                         "or remove it")
    _env_kwargs(cfg)  # a target region the task does not take is refused before anything is written


def _run(cfg: DemosConfig) -> dict:
    root = Path(cfg.root).resolve()
    if is_dataset(root):  # resumed: damage is named before anything (shards of a killed run included) is merged
        require_intact(cfg.root, "--root")
    root.parent.mkdir(parents=True, exist_ok=True)
    recovered = merge_shards(root, cfg.resolved_repo_id())  # shards a killed multi-worker run left behind
    if (is_dataset(root) and "target_region" not in read_sidecar(root) and takes_target_region(cfg.env_id)
            and cfg.target_region != DEFAULT_TARGET_REGION):  # recorded before the option: the patch
        raise ValueError(f"{root} holds demonstrations drawn in the {DEFAULT_TARGET_REGION} region, not "
                         f"{cfg.target_region!r}; use another --root")
    if is_dataset(root):
        _check_resumed(cfg, root)
    done = read_sidecar(root).get("episodes", []) if is_dataset(root) else []
    have = {e["slot"] for e in done}
    missing = [s for s in range(cfg.episodes) if s not in have]
    t0 = time.perf_counter()
    interrupted = False
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(missing), unit="ep", desc="demos",
               disable=not cfg.progress)
    bar.frames, bar.t0 = 0, t0
    try:
        if missing:
            if cfg.workers == 1 and cfg.backend == "local":
                try:
                    _run_range(cfg, root, missing, bar=bar)
                except Interrupted:
                    interrupted = True
            else:
                interrupted = _run_parallel(cfg, root, missing, bar)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    side = read_sidecar(root) if is_dataset(root) else {"episodes": []}
    summary = {"root": str(root), "episodes": len(side["episodes"]), "requested": cfg.episodes,
               "written_now": len(side["episodes"]) - len(done), "recovered_from_shards": recovered,
               "frames": int(sum(e["length"] for e in side["episodes"])), "seconds": elapsed,
               "interrupted": interrupted}
    if interrupted:
        raise Interrupted(f"interrupted: {summary['episodes']} of {cfg.episodes} episodes are committed in "
                          f"{root}; run the same command again to resume")
    return summary


def _split(slots: list[int], k: int) -> list[list[int]]:
    k = min(k, len(slots))
    n, r = divmod(len(slots), k)
    out, i = [], 0
    for j in range(k):
        m = n + (1 if j < r else 0)
        out.append(slots[i:i + m])
        i += m
    return out


def _run_parallel(cfg: DemosConfig, root: Path, missing: list[int], bar) -> bool:
    """Run shard jobs on worker processes (or Ray) and merge them; True when interrupted."""
    parts = _split(missing, cfg.workers)
    shard_roots = [str(root.parent / f".{root.name}.shard-{p[0]:06d}") for p in parts]
    cfg_dict = asdict(cfg)
    cfg_dict["progress"] = False
    interrupted = False
    if cfg.backend == "ray":
        interrupted = _run_ray(cfg, cfg_dict, root, shard_roots, parts, bar)
    else:
        import multiprocessing as mp

        import lerobot.datasets.aggregate  # noqa: F401  (imported once here, inherited by forked workers)

        # fork: the workers inherit the imported libraries instead of importing torch and LeRobot again
        # (5-8 s each on 2 cores). The only threads this process runs at that point are tqdm's monitor and
        # the queue's feeder, which the workers never touch. ("forkserver" measured slower here.)
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        queue = ctx.Queue()
        procs = [ctx.Process(target=_shard_job, args=(cfg_dict, sr, p, queue), daemon=False)
                 for sr, p in zip(shard_roots, parts)]
        with _StopFlag() as stop:
            for p in procs:
                p.start()
            while any(p.is_alive() for p in procs):
                if stop.stop and not interrupted:
                    interrupted = True
                    for p in procs:
                        if p.is_alive():
                            os.kill(p.pid, signal.SIGTERM)
                _drain(queue, bar, timeout=0.2)
            _drain(queue, bar, timeout=0.0)
            for p in procs:
                p.join()
            failed = [p.exitcode for p in procs if p.exitcode not in (0,)]
        merge_shards(root, cfg.resolved_repo_id())
        if failed and not interrupted:
            raise RuntimeError(f"{len(failed)} demo worker(s) failed (exit codes {failed}); the episodes they "
                               f"completed were merged into {root}; see the log above")
    return interrupted


def _drain(queue, bar, timeout: float) -> None:
    import queue as q

    try:
        while True:
            n = queue.get(timeout=timeout)
            bar.update(1)
            bar.frames += n
            bar.set_postfix(frames=bar.frames, fps=f"{bar.frames / max(time.perf_counter() - bar.t0, 1e-9):.0f}")
            timeout = 0.0
    except q.Empty:
        pass


def _run_ray(cfg: DemosConfig, cfg_dict: dict, root: Path, shard_roots: list[str], parts: list[list[int]],
             bar) -> bool:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is a dependency
        raise ValueError("--backend ray needs the 'ray' package") from exc
    started = False
    if not ray.is_initialized():
        if cfg.ray_address:
            ray.init(address=cfg.ray_address, log_to_driver=False)
        else:
            ray.init(num_cpus=cfg.workers, include_dashboard=False, log_to_driver=False)
        started = True
    interrupted = False
    try:
        job = ray.remote(_shard_job)
        refs = [job.remote(cfg_dict, sr, p) for sr, p in zip(shard_roots, parts)]
        with _StopFlag() as stop:
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, timeout=0.5)
                for r in ready:
                    ray.get(r)
                    bar.update(len(parts[refs.index(r)]))
                if stop.stop:
                    interrupted = True
                    for r in pending:
                        ray.cancel(r, force=True)
                    break
    finally:
        if started:
            ray.shutdown()
        merge_shards(root, cfg.resolved_repo_id())
    return interrupted
