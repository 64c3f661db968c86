"""Combined demonstrations: several vitreo environments' expert episodes in one LeRobotDataset.

``vitreo demos --env A --env B --episodes N --root DIR`` records N episodes of each environment's analytic
expert (A's first, then B's) into one dataset, each episode with its own task string ("reach the retinal
target", "change to instrument 2", ...). A LeRobotDataset has one feature layout, so the environments'
states and actions are written in a **common layout**, the shared superset of their entries:

- ``observation.state``: every state label of the environments, matched by name, in order of first
  appearance (A's labels, then those of B that A lacks), then the 12 entries of the env protocol (goal,
  goal − tip, RCM error vector, eye rotation vector; identical in every vitreo env) last, so that
  ``observation.environment_state`` is still the state's last 12 entries. An entry an episode's
  environment does not have is 0.
- ``action``: every action name, matched by name, in order of first appearance; an entry the episode's
  environment does not have is 0 — for the velocity actions of vitreo (stage, joints, tip) and the clamp
  command, 0 means "do not move" / "no hand-over", so a padded action is what that environment would do
  with the extra axis idle.
- ``observation.images.microscope`` (``--obs pixels``): the microscope image, the same size for all.

The layout (names per entry, and for each environment which entries it fills) is in the features' names
and in ``meta/vitreo.json`` (``layout``); each episode's record there carries its ``env_id``. Episode slots
are numbered over the environments (A's 0..N-1, B's N..2N-1), so re-running the command resumes it.
One worker writes a combined dataset.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vitreo.datasets.config import CombinedDemosConfig  # noqa: F401  (the configuration of this entry point)
import vitreo.envs as venvs
from vitreo.datasets.demos import dataset_card
from vitreo.datasets.features import ENV_STATE_KEY, ENV_STATE_SLICE, STATE_KEY, features_for
from vitreo.datasets.rollout import MAX_ATTEMPTS, Episode, is_clean, record_episode, slot_seed
from vitreo.datasets.check import require_intact
from vitreo.datasets.store import DatasetStore, is_dataset, read_sidecar
from vitreo.policies import make_expert

N_PROTOCOL = 12  # the env protocol's last 12 state entries (vitreo.envs.base)




@dataclass
class Layout:
    """The common feature layout of several environments (see the module docstring)."""

    state_labels: list[str]
    action_names: list[str]
    state_index: dict[str, list[int]]  # env id -> layout index of each of the env's state entries
    action_index: dict[str, list[int]]

    def pad_state(self, env_id: str, x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(x), len(self.state_labels)), dtype=np.float32)
        out[:, self.state_index[env_id]] = x
        return out

    def pad_action(self, env_id: str, x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(x), len(self.action_names)), dtype=np.float32)
        out[:, self.action_index[env_id]] = x
        return out

    def as_json(self) -> dict:
        return {"state_labels": self.state_labels, "action_names": self.action_names,
                "state_index": self.state_index, "action_index": self.action_index}


def common_layout(envs: dict) -> Layout:
    """The shared superset of the state and action entries of ``envs`` ({env id: env})."""
    protocol = None
    body: list[str] = []
    actions: list[str] = []
    for env_id, env in envs.items():
        base = env.unwrapped
        labels = list(base.STATE_LABELS)
        if protocol is None:
            protocol = labels[ENV_STATE_SLICE]
        elif labels[ENV_STATE_SLICE] != protocol:
            raise ValueError(f"{env_id} ends its state with {labels[ENV_STATE_SLICE]}, not the protocol's "
                             f"{protocol}: its episodes cannot share a dataset")
        body += [x for x in labels[:-N_PROTOCOL] if x not in body]
        n_act = int(np.prod(env.action_space.shape))
        actions += [x for x in list(base.ACTION_NAMES[base.action_mode])[:n_act] if x not in actions]
    state_labels = body + list(protocol)
    s_idx, a_idx = {}, {}
    for env_id, env in envs.items():
        base = env.unwrapped
        labels = list(base.STATE_LABELS)
        s_idx[env_id] = [body.index(x) for x in labels[:-N_PROTOCOL]] + \
            list(range(len(body), len(body) + N_PROTOCOL))
        n_act = int(np.prod(env.action_space.shape))
        a_idx[env_id] = [actions.index(x) for x in list(base.ACTION_NAMES[base.action_mode])[:n_act]]
    return Layout(state_labels, actions, s_idx, a_idx)


def _features(envs: dict, layout: Layout, obs: str) -> dict:
    first = next(iter(envs.values()))
    feats = features_for(first, obs)  # metrics, next.*, image: the same for every vitreo env
    feats[STATE_KEY] = {"dtype": "float32", "shape": (len(layout.state_labels),), "names": layout.state_labels}
    feats[ENV_STATE_KEY] = {"dtype": "float32", "shape": (N_PROTOCOL,),
                            "names": layout.state_labels[ENV_STATE_SLICE]}
    feats["action"] = {"dtype": "float32", "shape": (len(layout.action_names),), "names": layout.action_names}
    return feats


def _pad(ep: Episode, env_id: str, layout: Layout) -> Episode:
    ep.frames[STATE_KEY] = layout.pad_state(env_id, ep.frames[STATE_KEY])
    ep.frames["action"] = layout.pad_action(env_id, ep.frames["action"])
    return ep


def run(cfg: CombinedDemosConfig) -> dict:
    """Record ``cfg.episodes`` expert episodes of every environment into one dataset; return a summary."""
    if len(cfg.env_ids) < 2:
        raise ValueError("a combined dataset needs at least two --env ids")
    if len(set(cfg.env_ids)) != len(cfg.env_ids):
        raise ValueError(f"--env ids repeat: {cfg.env_ids}")
    for env_id in cfg.env_ids:
        if env_id not in venvs.ENV_IDS:
            raise ValueError(f"unknown environment id {env_id!r}; known: {', '.join(sorted(venvs.ENV_IDS))}")
    if cfg.episodes < 1:
        raise ValueError("--episodes must be at least 1")
    if cfg.obs not in ("state", "pixels"):
        raise ValueError(f"--obs must be 'state' or 'pixels', got {cfg.obs!r}")
    from vitreo.locks import folder_lock

    with folder_lock(cfg.root, "vitreo demos"):
        return _run(cfg)


def _run(cfg: CombinedDemosConfig) -> dict:
    kw = {"obs_mode": cfg.obs, **({"image_size": cfg.image_size} if cfg.obs == "pixels" else {})}
    envs = {env_id: venvs.make(env_id, **kw) for env_id in cfg.env_ids}
    try:
        fps = {e.unwrapped.metadata["render_fps"] for e in envs.values()}
        if len(fps) != 1:
            raise ValueError(f"the environments run at different control rates {sorted(fps)}: one dataset "
                             "has one fps")
        layout = common_layout(envs)
        root = Path(cfg.root).resolve()
        if is_dataset(root):  # resumed: damage is named before anything is written
            require_intact(cfg.root, "--root")
        root.parent.mkdir(parents=True, exist_ok=True)
        done = read_sidecar(root).get("episodes", []) if is_dataset(root) else []
        have = {e["slot"] for e in done}
        plan = [(i * cfg.episodes + j, env_id) for i, env_id in enumerate(cfg.env_ids) for j in range(cfg.episodes)]
        missing = [(slot, env_id) for slot, env_id in plan if slot not in have]
        hashes = "+".join(e.unwrapped.model_hash() for e in envs.values())
        robots = sorted({e.unwrapped.robot for e in envs.values()})
        store = DatasetStore(root, cfg.resolved_repo_id(), fps=fps.pop(), features=_features(envs, layout, cfg.obs),
                             env_id="+".join(cfg.env_ids), model_hash=hashes, robot_type="+".join(robots),
                             commit_every=cfg.commit_every, commit_seconds=cfg.commit_seconds)
        store.sidecar["layout"] = layout.as_json()
        store.card = dataset_card
        experts = {env_id: make_expert(env_id, env) for env_id, env in envs.items()}
        t0 = time.perf_counter()
        try:
            for slot, env_id in tqdm(missing, desc="demos (combined)", unit="ep", disable=not cfg.progress):
                ep = None
                for attempt in range(MAX_ATTEMPTS):
                    ep = record_episode(envs[env_id], experts[env_id], slot_seed(cfg.seed, slot, attempt), slot)
                    if is_clean(ep) or cfg.keep_failures:
                        break
                if not (is_clean(ep) or cfg.keep_failures):
                    raise RuntimeError(f"the expert of {env_id} failed on {MAX_ATTEMPTS} seeds for slot {slot} "
                                       f"(last fault: {ep.fault}); use --keep-failures to record failures")
                store.add(_pad(ep, env_id, layout), kept_failure=not is_clean(ep), extra={"env_id": env_id})
        finally:
            store.commit()
    finally:
        for e in envs.values():
            e.close()
    side = read_sidecar(root)
    return {"root": str(root), "episodes": len(side["episodes"]), "requested": len(plan),
            "written_now": len(side["episodes"]) - len(done), "frames": int(sum(e["length"] for e in side["episodes"])),
            "seconds": time.perf_counter() - t0,
            "tasks": sorted({e["task"] for e in side["episodes"]})}
