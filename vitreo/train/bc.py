"""``vitreo train bc``: behaviour cloning from a LeRobotDataset written by ``vitreo demos``.

The dataset is read once through LeRobot (``LeRobotDataset``: its parquet rows, its stats, its videos
decoded with PyAV) into memory, so training steps never wait on disk or video decoding. Normalization
uses the dataset's own statistics (``meta/stats.json``). Targets are chunks of the next ``chunk``
actions of the same episode; positions past the episode's end are masked out of the loss.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from vitreo.train.config import IMAGE_AUX, IMAGE_FEED, BCConfig  # noqa: F401  (BCConfig: the configuration of this entry point)
from vitreo.datasets.columns import frame_columns
from vitreo.datasets.features import IMAGE_KEY, STATE_KEY, ZOOM_IMAGE_KEY
from vitreo.policies.bc import (BCNet, BCNetConfig, check_fine_outputs, compress_actions, fine_features,
                               save_bc)
from vitreo.locks import folder_lock
from vitreo.train.common import (CheckpointError, CsvLog, check_resumed_config, has_checkpoint, load_latest_weights,
                                 prepare_run_dir, rng_state, save_checkpoint, seed_everything, set_rng_state,
                                 write_json)




class InMemoryDemos:
    """A vitreo LeRobotDataset held as tensors, with chunked action targets."""

    def __init__(self, root: str | Path, chunk: int, action_std_floor: float = 1e-3) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from vitreo.datasets.store import read_sidecar, require_dataset

        root = Path(root)
        require_dataset(root)
        side = read_sidecar(root)
        repo_id = side.get("repo_id", f"local/{root.name}")
        self.target_marker = side.get("target_marker", "dot")  # how its images mark the target
        self.env_id = side.get("env_id")
        ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
        cols = frame_columns(ds.hf_dataset, [STATE_KEY, "action", "episode_index"])
        self.state = torch.as_tensor(np.asarray(cols[STATE_KEY], dtype=np.float32))
        self.state_names = list(ds.meta.features[STATE_KEY].get("names") or [])
        self.action_names = list(ds.meta.features["action"].get("names") or [])
        actions = np.asarray(cols["action"], dtype=np.float32)
        ep = np.asarray(cols["episode_index"], dtype=np.int64)
        n, self.action_dim = actions.shape
        # chunk targets: actions t..t+chunk-1 of the same episode, masked past its end
        idx = np.arange(n)[:, None] + np.arange(chunk)[None, :]
        idx_c = np.minimum(idx, n - 1)
        valid = (idx < n) & (ep[idx_c] == ep[:, None])
        self.actions = torch.as_tensor(actions[idx_c])
        self.mask = torch.as_tensor(valid.astype(np.float32))
        stats = ds.meta.stats
        self.state_mean = np.asarray(stats[STATE_KEY]["mean"], dtype=np.float64)
        self.state_std = np.maximum(np.asarray(stats[STATE_KEY]["std"], dtype=np.float64), 1e-3)
        self.action_mean = np.asarray(stats["action"]["mean"], dtype=np.float64)
        self.action_std = np.maximum(np.asarray(stats["action"]["std"], dtype=np.float64), action_std_floor)
        self.images = self._decode_images(ds, root, IMAGE_KEY) if IMAGE_KEY in ds.meta.video_keys else None
        self.zoom_images = (self._decode_images(ds, root, ZOOM_IMAGE_KEY) if ZOOM_IMAGE_KEY in ds.meta.video_keys
                            else None)
        self.n = n
        self.episodes = int(ds.num_episodes)

    @staticmethod
    def _decode_images(ds, root: Path, key: str) -> torch.Tensor:
        """Decode every video file once, in order, and gather each row's frame (uint8, N x 3 x H x W)."""
        import av

        eps = ds.meta.episodes
        fps = ds.meta.fps
        frames: list[np.ndarray] = []
        cache: dict[Path, np.ndarray] = {}
        for e in range(ds.num_episodes):
            ch = eps[f"videos/{key}/chunk_index"][e]
            fl = eps[f"videos/{key}/file_index"][e]
            path = root / ds.meta.video_path.format(video_key=key, chunk_index=ch, file_index=fl)
            if path not in cache:
                with av.open(str(path)) as c:
                    cache[path] = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
            start = int(round(eps[f"videos/{key}/from_timestamp"][e] * fps))
            frames.append(cache[path][start:start + eps["length"][e]])
        return torch.as_tensor(np.concatenate(frames)).permute(0, 3, 1, 2).contiguous()

    def batch(self, idx: torch.Tensor):
        """State, microscope image, zoom view (None where the dataset has none), action chunk, chunk mask."""
        img = self.images[idx].float() / 255.0 if self.images is not None else None
        zoom = self.zoom_images[idx].float() / 255.0 if self.zoom_images is not None else None
        return self.state[idx], img, zoom, self.actions[idx], self.mask[idx]


def _net_config(cfg: BCConfig, data: InMemoryDemos) -> BCNetConfig:
    if data.images is None and cfg.image_encoder != BCConfig.image_encoder:  # it would be ignored without a word
        raise ValueError(f"--image-encoder {cfg.image_encoder}: the dataset has no microscope images (record them "
                         "with `vitreo demos --obs pixels`)")
    return BCNetConfig(state_dim=data.state.shape[1], action_dim=data.action_dim, chunk=cfg.chunk,
                       hidden=cfg.hidden, layers=cfg.layers,
                       image_size=int(data.images.shape[-1]) if data.images is not None else None,
                       image_encoder=cfg.image_encoder,
                       n_action_steps=cfg.n_action_steps, state_mean=data.state_mean.tolist(),
                       state_std=data.state_std.tolist(), state_mask=state_mask(cfg, data),
                       aux_indices=aux_indices(cfg, data), zoom_view=data.zoom_images is not None,
                       image_feed=cfg.image_feed, target_marker=data.target_marker, **fine_inputs(cfg, data),
                       **action_stats(cfg, data))


def action_stats(cfg: BCConfig, data: InMemoryDemos) -> dict:
    """The net's action normalization: the dataset's action mean and spread (floored at
    ``cfg.action_std_floor``), or with ``cfg.fine_outputs`` those of the compressed actions over the frames
    (the floor compressed alike)."""
    if cfg.fine_outputs <= 0:
        return {"action_mean": data.action_mean.tolist(), "action_std": data.action_std.tolist()}
    mask = fine_outputs_mask(data)
    z = compress_actions(data.actions[:, 0].double(), cfg.fine_outputs)
    floor = math.log1p(cfg.action_std_floor / cfg.fine_outputs)
    mean = [float(m) if k else float(r) for k, m, r in zip(mask, z.mean(0), data.action_mean)]
    std = [max(float(sd), floor) if k else float(r) for k, sd, r in zip(mask, z.std(0), data.action_std)]
    return {"action_mean": mean, "action_std": std, "fine_outputs": float(cfg.fine_outputs),
            "fine_outputs_mask": [float(k) for k in mask]}


def fine_outputs_mask(data: InMemoryDemos) -> list[bool]:
    """Which action entries fine outputs compress: all but the task's switches (VitreoEnv.SWITCH_ACTIONS, by
    the dataset's action names; every entry for a dataset of no known task)."""
    from vitreo.envs import ENV_IDS, env_class

    switches = env_class(data.env_id).SWITCH_ACTIONS if data.env_id in ENV_IDS else ()
    names = data.action_names or [""] * data.action_dim
    return [n not in switches for n in names]


def fine_inputs(cfg: BCConfig, data: InMemoryDemos) -> dict:
    """The net's fine-input rows and their normalization for ``cfg.fine_inputs`` (BCNetConfig.fine_inputs):
    none, or the dataset's task's FINE_INPUTS, mapped to the state's entries by name."""
    if cfg.fine_inputs == "none":
        return {}
    if cfg.fine_inputs != "task":
        raise ValueError(f"--fine-inputs must be none or task, got {cfg.fine_inputs!r}")
    from vitreo.envs import ENV_IDS, env_class

    if data.env_id not in ENV_IDS:
        raise ValueError(f"--fine-inputs task: the dataset names no known task (env_id {data.env_id!r})")
    table = env_class(data.env_id).FINE_INPUTS
    if not table:
        raise ValueError(f"--fine-inputs task: {data.env_id} declares no fine inputs (FINE_INPUTS); use none")
    missing = [name for name, _, _ in table if name not in data.state_names]
    if missing:
        raise ValueError(f"--fine-inputs task: the dataset's state has no {', '.join(dict.fromkeys(missing))} entry")
    rows = [[float(data.state_names.index(name)), float(offset), float(scale)] for name, offset, scale in table]
    t = torch.as_tensor(rows, dtype=torch.float64)
    feats = fine_features(data.state.double(), t[:, 0].long(), t[:, 1], t[:, 2])
    # the spread floor (chosen) keeps a feature the data never moves (a coordinate always at its offset) finite
    return {"fine_inputs": rows, "fine_mean": feats.mean(0).tolist(),
            "fine_std": feats.std(0).clamp_min(1e-3).tolist()}


def aux_indices(cfg: BCConfig, data: InMemoryDemos) -> list[int]:
    """The state entries the image's auxiliary head predicts: those --state-input robot hides (none
    without an image, without that input or with ``image_aux_weight`` 0)."""
    if cfg.state_input != "robot" or data.images is None or cfg.image_aux_weight <= 0:
        return []
    hidden = [i for i, m in enumerate(robot_mask(data)) if m == 0.0]
    if cfg.image_aux == "hidden":
        return hidden
    if cfg.image_aux not in IMAGE_AUX:
        raise ValueError(f"image_aux must be one of {', '.join(IMAGE_AUX)}, got {cfg.image_aux!r}")
    prefixes = ("goal_",) if cfg.image_aux == "goal" else ("tip", "goal_")
    chosen = [i for i in hidden if data.state_names[i].startswith(prefixes)]
    if not chosen:
        raise ValueError(f"--image-aux {cfg.image_aux}: this dataset's state has no "
                         f"{' or '.join(p + '*' for p in prefixes)} entry")
    return chosen


def state_mask(cfg: BCConfig, data: InMemoryDemos) -> list[float]:
    """The network's state mask for ``cfg`` (empty: it sees every entry); see :func:`velocity_mask` and
    :func:`robot_mask`."""
    masks = []
    if cfg.drop_velocities:
        masks.append(velocity_mask(data))
    if cfg.state_input == "robot":
        if data.images is None:
            raise ValueError("--state-input robot leaves the goal out of the state, so the policy needs the "
                             "microscope image: record the dataset with --obs pixels")
        masks.append(robot_mask(data))
    elif cfg.state_input != "all":
        raise ValueError(f"--state-input must be all or robot, got {cfg.state_input!r}")
    if not masks:
        return []
    return [float(all(m[i] for m in masks)) for i in range(data.state.shape[1])]


VELOCITY_MARKERS = ("_vel_", "_angvel_")  # a state entry whose name holds one of these is a velocity


def is_velocity(name: str) -> bool:
    """Whether the state entry ``name`` is a velocity (joint, stage, actuator or the eye's angular one)."""
    return any(m in name for m in VELOCITY_MARKERS)


def velocity_mask(data: InMemoryDemos) -> list[float]:
    """0 for the state entries that are velocities (:func:`is_velocity`), 1 for the others."""
    if len(data.state_names) != data.state.shape[1]:
        raise ValueError("drop_velocities needs the dataset's state names (meta/info.json features)")
    mask = [0.0 if is_velocity(n) else 1.0 for n in data.state_names]
    if all(mask):
        raise ValueError("drop_velocities: the dataset's state has no velocity entries (names with "
                         f"{' or '.join(map(repr, VELOCITY_MARKERS))})")
    return mask


# A state entry whose name holds one of these belongs to the task, not to the robot's own sensors: the tool
# tip(s), the goal and goal - tip, the RCM error, the view target and the eye's rotation / angular velocity.
TASK_MARKERS = ("tip", "goal", "rcm", "view_target", "eye_")


def robot_mask(data: InMemoryDemos) -> list[float]:
    """1 for the state entries the robot measures itself (joints, actuators, stage, platforms), 0 for the
    task's (:data:`TASK_MARKERS`, and the dataset's ``observation.environment_state`` entries)."""
    from vitreo.keys import ENV_STATE_SLICE

    names = data.state_names
    if len(names) != data.state.shape[1]:
        raise ValueError("--state-input robot needs the dataset's state names (meta/info.json features)")
    env_idx = set(range(len(names))[ENV_STATE_SLICE])
    mask = [0.0 if (i in env_idx or any(m in n for m in TASK_MARKERS)) else 1.0 for i, n in enumerate(names)]
    if not any(mask):
        raise ValueError("--state-input robot: no state entry of this dataset is a robot measurement")
    return mask


def train(cfg: BCConfig, resume: bool = False) -> dict:
    """Train (or resume) a BC run, holding the write lock of its run folder; returns the final figures."""
    if not cfg.dataset:
        raise ValueError("bc needs --dataset DIR (a LeRobotDataset from `vitreo demos`)")
    if cfg.steps < 1:
        raise ValueError("--steps must be at least 1")
    if cfg.save_every < 1 or cfg.log_every < 1:
        raise ValueError("--save-every and log_every must be at least 1")
    check_fine_outputs(cfg.fine_outputs, "--fine-outputs")
    if cfg.image_aux != "hidden" and cfg.state_input != "robot":
        raise ValueError(f"--image-aux {cfg.image_aux} needs --state-input robot (with every state entry in the "
                         "policy's input there is no hidden entry for the image's head to predict)")
    if cfg.image_feed not in IMAGE_FEED:
        raise ValueError(f"image_feed must be one of {', '.join(IMAGE_FEED)}, got {cfg.image_feed!r}")
    if cfg.image_feed not in ("features", "handover") and (cfg.state_input != "robot" or cfg.image_aux_weight <= 0):
        raise ValueError(f"--image-feed {cfg.image_feed} trains the image's encoder by its auxiliary head's loss, on "
                         "the hidden entries: it needs --state-input robot (and image_aux_weight > 0)")
    from vitreo.datasets.check import require_intact
    from vitreo.datasets.store import require_dataset

    require_dataset(cfg.dataset)
    require_intact(cfg.dataset)  # name any damage before the run folder is touched
    with folder_lock(cfg.out, "vitreo train bc"):
        if cfg.image_feed == "handover":
            return _train_handover(cfg, resume)
        return _train(cfg, resume)


def _train_handover(cfg: BCConfig, resume: bool) -> dict:
    """``--image-feed handover``: the modular pixel policy (:mod:`vitreo.train.handover`) on this dataset."""
    from vitreo.train import handover

    torch.set_num_threads(max(1, int(cfg.torch_threads)))
    data = InMemoryDemos(cfg.dataset, 1, cfg.action_std_floor)
    handover.check_data(cfg, data)  # before the run folder is made
    out = prepare_run_dir(cfg.out, resume, cfg)
    resume = resume and has_checkpoint(out)
    if resume:
        handover.check_resumed_steps(out, cfg)
        _check_resumed(out, cfg)
    return handover.fit(cfg, data, out, resume)


# What a resumed BC run must be given as it was started (the data, the network's shape and input, the loss and
# the sampling); --steps may grow (config.json then records the new total), the bookkeeping may change
RESUME_KEYS = ("dataset", "seed", "batch_size", "lr", "weight_decay", "chunk", "hidden", "layers", "action_std_floor",
               "loss", "drop_velocities", "state_input", "image_encoder", "image_aux_weight",
               "image_aux", "image_feed", "fine_inputs", "fine_outputs")


def _check_resumed(out: Path, cfg: BCConfig) -> None:
    """``--resume``: refuse, by name, a run started with another dataset or network (rather than training on
    other data under the old config.json, or a state-dict error from torch); record a new --steps."""
    from dataclasses import fields

    from vitreo.runs import run_config

    rc = run_config(out)
    if rc.get("kind") != "BCConfig":
        raise CheckpointError(f"--resume: {out} holds no BC run (config.json of kind BCConfig missing)")
    was = rc.get("dataset")
    moved = was is not None and Path(was).resolve() != Path(cfg.dataset).resolve()
    if moved and _episodes_of(was) != _episodes_of(cfg.dataset):  # a copy of the same data (a moved run) is fine
        raise ValueError(f"--resume: the run in {out} was trained on --dataset {was}, not {cfg.dataset}")
    # a key an older config lacks: the value it was trained with, its default then (image_aux: "hidden",
    # image_feed: "features", the only behaviours before the options)
    defaults = {f.name: f.default for f in fields(BCConfig)} | {"image_aux": "hidden", "image_feed": "features",
                                                                "fine_inputs": "none", "fine_outputs": 0.0}
    check_resumed_config(out, rc, cfg, tuple(k for k in RESUME_KEYS if k != "dataset"), older=defaults)
    if rc.get("steps") != cfg.steps or moved:
        write_json(out / "config.json", {**rc, "steps": cfg.steps, "dataset": cfg.dataset})


def _episodes_of(dataset: str) -> tuple | None:
    """What identifies a dataset's content: its env, observation set, features (names and shapes: a sensors
    dataset of the same seeds has another state) and each episode's seed, slot and length (None where the
    folder holds no vitreo dataset)."""
    from vitreo import fileio
    from vitreo.datasets.store import is_dataset, read_sidecar

    if not is_dataset(Path(dataset)):
        return None
    side = read_sidecar(Path(dataset))
    feats = fileio.read_json(Path(dataset) / "meta" / "info.json").get("features", {})
    return (side.get("env_id"), side.get("obs_set", "privileged"),
            sorted((k, str(v.get("shape")), str(v.get("names"))) for k, v in feats.items()),
            [(e.get("seed"), e.get("slot"), e.get("length")) for e in side.get("episodes", [])])


# The quadratic zone of the "huber" loss (BCConfig.loss), in units of the action's standard deviation over the
# dataset. Chosen: of 0.03, 0.1 and 0.3, tried on the two TUM DAgger aggregates of DAggerConfig.loss (BC
# seeds 8 and 9), 0.1 reached the most of the 104 + 104 reachable grid targets next to the unreachable band:
# 104 + 104, against 103 + 104 (0.03) and 104 + 101 (0.3, with retina contacts at 5 targets).
HUBER_BETA = 0.1


def action_loss(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """Per-(sample, chunk position) loss of normalized actions, averaged over the action's entries."""
    if kind == "mse":
        return ((pred - target) ** 2).mean(-1)
    if kind == "huber":
        return torch.nn.functional.smooth_l1_loss(pred, target, reduction="none", beta=HUBER_BETA).mean(-1)
    raise ValueError(f"loss must be one of mse, huber, got {kind!r}")


def _train(cfg: BCConfig, resume: bool) -> dict:
    torch.set_num_threads(max(1, int(cfg.torch_threads)))
    data = InMemoryDemos(cfg.dataset, cfg.chunk, cfg.action_std_floor)
    net_cfg = _net_config(cfg, data)  # its checks against the data (inputs, encoder) before the run folder is made
    out = prepare_run_dir(cfg.out, resume, cfg)
    resume = resume and has_checkpoint(out)
    if resume:
        _check_resumed(out, cfg)
    seed_everything(cfg.seed)
    net = BCNet(net_cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    step = 0
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps)))  # cosine decay to 0
    if resume:
        state = load_latest_weights(out, net)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        set_rng_state(state["rng"])
        step = int(state["step"])
    log = CsvLog(out / "log.csv", ["step", "loss", "aux_loss", "lr", "samples_per_s", "data_wait_fraction"],
                 keep_until=step)

    def write_ck(folder: Path) -> None:
        save_bc(net, folder)
        torch.save({"optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "generator": gen.get_state(),
                    "rng": rng_state(), "step": step}, folder / "trainer.pt")

    aux_idx = torch.as_tensor(net.cfg.aux_indices, dtype=torch.long)
    t_data = t_total = 0.0
    samples = 0
    loss_val = aux_val = float("nan")
    bar = tqdm(total=cfg.steps, initial=step, desc="train bc", unit="step", disable=not cfg.progress)
    net.train()
    while step < cfg.steps:
        t0 = time.perf_counter()
        idx = torch.randint(0, data.n, (cfg.batch_size,), generator=gen)
        state, img, zoom, act, mask = data.batch(idx)
        t1 = time.perf_counter()
        target = net.action_target(act)
        pred, aux = net.forward_with_aux(state, img, zoom, teacher=True)
        loss = (action_loss(pred, target, cfg.loss) * mask).sum() / mask.sum()
        if aux is not None:
            hidden = ((state - net.state_mean) / net.state_std)[:, aux_idx]
            aux_loss = ((aux - hidden) ** 2).mean()
            aux_val = aux_loss.item()
            loss = loss + cfg.image_aux_weight * aux_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        t2 = time.perf_counter()
        t_data += t1 - t0
        t_total += t2 - t0
        samples += cfg.batch_size
        loss_val = loss.item()
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            bar.set_postfix(loss=f"{loss_val:.4f}")
            log.write(step=step, loss=loss_val, aux_loss=aux_val, lr=sched.get_last_lr()[0], samples_per_s=samples / t_total,
                      data_wait_fraction=t_data / t_total)
        if step % cfg.save_every == 0 or step == cfg.steps:
            save_checkpoint(out, step, write_ck)
    bar.close()
    log.close()
    return {"run": str(out), "steps": step, "final_loss": loss_val, "samples_per_s": samples / max(t_total, 1e-9),
            "data_wait_fraction": t_data / max(t_total, 1e-9), "episodes": data.episodes, "frames": data.n}
