"""``vitreo train act|diffusion``: LeRobot's own training (``lerobot-train``) on a vitreo dataset.

vitreo only supplies the dataset (local root, offline), the device and the step budget; the run folder
is LeRobot's usual layout (``checkpoints/<step>/pretrained_model``, ``checkpoints/last``), plus
``vitreo_config.json`` and a ``log.csv`` of the losses parsed from LeRobot's log lines.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

from vitreo import fileio
from vitreo.train.config import LeRobotTrainConfig  # noqa: F401  (the configuration of this entry point)
from vitreo.keys import ENV_STATE_KEY
from vitreo.train.common import CheckpointError, CsvLog, available_cores, check_new_run_folder, write_json

POLICIES = ("act", "diffusion")
_STEP_LINE = re.compile(r"step:(\S+) .*?loss:([0-9.eE+-]+)")




def _parse_step(tok: str, expected: int | None = None) -> int:
    """The step of a LeRobot log line. LeRobot abbreviates it, rounding ("1K" for steps 1000-1499, "2K" for
    1500-2500): where ``expected`` (the last row's step + the log frequency) prints as ``tok``, it is the step;
    otherwise the abbreviation's own value."""
    from lerobot.utils.utils import format_big_number  # what LeRobot prints the step with

    tok = tok.upper()
    mult = {"K": 1_000, "M": 1_000_000}.get(tok[-1:], 1)
    number = tok[:-1] if mult > 1 else tok
    if expected is not None and format_big_number(expected, len(number.partition(".")[2])) == tok:
        return expected
    return int(float(number) * mult)


_OPTION_NAME = re.compile(r"[a-z_][a-z0-9_]*")


def policy_options(options: list[str]) -> list[tuple[str, str]]:
    """``NAME=VALUE`` pairs of ``--policy-option`` (checked: LeRobot would otherwise fail deep in draccus)."""
    out = []
    for opt in options or []:
        name, sep, value = opt.partition("=")
        if not sep or not _OPTION_NAME.fullmatch(name) or value == "":
            raise ValueError(f"--policy-option {opt!r}: expected NAME=VALUE with a field name of LeRobot's "
                             "policy configuration, e.g. dim_model=128")
        out.append((name, value))
    return out


# the fields of LeRobot's policy configuration that vitreo sets itself (another option of its own, or the run's
# device and offline use): a --policy-option of one would be overridden or contradict it
_SET_BY_VITREO = {"device": "vitreo trains on the CPU", "push_to_hub": "runs stay local",
                  "input_features": "use --input-features", "output_features": "the dataset's action"}


def _policy_config_class(policy: str):
    if policy == "act":
        from lerobot.policies.act.configuration_act import ACTConfig

        return ACTConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    return DiffusionConfig


def _type_name(t) -> str:
    return t.__name__ if isinstance(t, type) else str(t).replace("typing.", "")


def check_policy_options(policy: str, options: list[str]) -> None:
    """``ValueError`` naming the first ``--policy-option`` that is not a field of LeRobot's configuration of
    ``policy`` (ACTConfig, DiffusionConfig; listing its fields), one vitreo sets itself, or whose value does
    not parse as the field's type -- parsed as lerobot-train parses it (draccus), so that these fail here
    at once, not after lerobot-train has started (pages of its usage, or an error naming no field)."""
    pairs = policy_options(options)
    if not pairs:
        return
    import dataclasses
    import typing

    from draccus.cfgparsing import parse_string
    from draccus.parsers.decoding import decode

    cls = _policy_config_class(policy)
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    decoded: dict = {}
    for name, value in pairs:
        if name in _SET_BY_VITREO:
            raise ValueError(f"--policy-option {name}: set by vitreo itself ({_SET_BY_VITREO[name]})")
        if name not in fields:
            import difflib

            close = difflib.get_close_matches(name, sorted(fields), n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            valid = ", ".join(sorted(fields - set(_SET_BY_VITREO)))
            raise ValueError(f"--policy-option {name}: not a field of LeRobot's {cls.__name__} ({hint}its fields: "
                             f"{valid})")
        try:
            decoded[name] = decode(hints[name], parse_string(value))
        except Exception as exc:  # noqa: BLE001  (draccus raises DecodingError, or others on a wrong shape)
            why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"--policy-option {name}={value}: {cls.__name__}.{name} is "
                             f"{_type_name(hints[name])}, and {value!r} is not one ({why})") from None
    try:  # the configuration's own checks of the values together (ACT: n_action_steps <= chunk_size, ...)
        cls(**{"device": "cpu", **decoded})  # the device vitreo sets (None: a warning that it switches to CPU)
    except ValueError as exc:  # lerobot-train would say only "Couldn't instantiate class ACTConfig"
        given = " ".join(f"{n}={v}" for n, v in pairs)
        raise ValueError(f"--policy-option {given}: LeRobot's {cls.__name__} refuses it: "
                         f"{' '.join(str(exc).split())}") from None


def input_features(cfg: LeRobotTrainConfig) -> dict:
    """The policy's input features for ``cfg.input_features="environment_state"``, as LeRobot's
    ``PolicyFeature`` fields (type, shape) from the dataset's ``meta/info.json``."""
    info = fileio.read_json(Path(cfg.dataset) / "meta" / "info.json")
    feats = info.get("features", {})
    if ENV_STATE_KEY not in feats:
        raise ValueError(f"--input-features environment_state: {cfg.dataset} has no {ENV_STATE_KEY} feature")
    out = {ENV_STATE_KEY: {"type": "ENV", "shape": list(feats[ENV_STATE_KEY]["shape"])}}
    for key, ft in feats.items():
        if key.startswith("observation.images.") and ft.get("dtype") in ("video", "image"):
            shape = ft["shape"]  # LeRobot's policy features are channel-first; datasets store (h, w, c)
            out[key] = {"type": "VISUAL", "shape": [shape[2], shape[0], shape[1]]}
    return out


def _log_freq(cfg: LeRobotTrainConfig) -> int:
    return max(1, min(10, cfg.steps))


MAX_DATA_WORKERS = 4  # LeRobot's own default number of data-loading processes
ACT_DEFAULT_LR_SCHEDULE = "cosine"  # see LeRobotTrainConfig.lr_schedule
COSINE_WARMUP_STEPS = 200  # chosen: a short linear warm-up from 0 before the decay (at most a tenth of --steps)
COSINE_FINAL_FRACTION = 0.01  # chosen: the rate at --steps, as a fraction of optimizer_lr


def resolved_lr_schedule(cfg: LeRobotTrainConfig) -> str | None:
    """``cfg.lr_schedule``, ACT's default where it is None; None for Diffusion (LeRobot's preset)."""
    if cfg.policy != "act":
        if cfg.lr_schedule is not None:
            raise ValueError(f"--lr-schedule: only for act (LeRobot's {cfg.policy} has its own schedule)")
        return None
    return cfg.lr_schedule or ACT_DEFAULT_LR_SCHEDULE


def lr_schedule_args(cfg: LeRobotTrainConfig) -> list[str]:
    """lerobot-train arguments of the run's learning-rate schedule: none for LeRobot's preset (constant for
    ACT), else AdamW as ACT's preset makes it (its lr and weight decay; LeRobot's AdamW defaults otherwise)
    with LeRobot's cosine decay to COSINE_FINAL_FRACTION of the rate at ``cfg.steps``."""
    if resolved_lr_schedule(cfg) != "cosine":
        return []
    from lerobot.policies.act.configuration_act import ACTConfig

    opts = dict(policy_options(cfg.policy_options))
    lr = float(opts.get("optimizer_lr", ACTConfig.optimizer_lr))
    wd = float(opts.get("optimizer_weight_decay", ACTConfig.optimizer_weight_decay))
    return ["--use_policy_training_preset=false", "--optimizer.type=adamw", f"--optimizer.lr={lr:g}",
            f"--optimizer.weight_decay={wd:g}", "--scheduler.type=cosine_decay_with_warmup",
            f"--scheduler.num_warmup_steps={min(COSINE_WARMUP_STEPS, cfg.steps // 10)}",
            f"--scheduler.num_decay_steps={cfg.steps}",
            f"--scheduler.peak_lr={lr:g}", f"--scheduler.decay_lr={lr * COSINE_FINAL_FRACTION:g}"]


def resolved_data_workers(cfg: LeRobotTrainConfig) -> int:
    """lerobot-train's ``--num_workers``: ``cfg.data_workers``, or one per core beyond the training
    process's, at most :data:`MAX_DATA_WORKERS` (see ``LeRobotTrainConfig.data_workers``)."""
    if cfg.data_workers is not None:
        return int(cfg.data_workers)
    return max(0, min(MAX_DATA_WORKERS, available_cores() - 1))


def lerobot_train_command(cfg: LeRobotTrainConfig, resume: bool) -> list[str]:
    """LeRobot's training script, run through :mod:`vitreo.train.lerobot_entry` (its ``main``; the sample
    reader per ``cfg.data_reader``), with the arguments of this run."""
    from vitreo.train.lerobot_entry import DATA_READER_FLAG

    exe = [sys.executable, "-m", "vitreo.train.lerobot_entry", f"{DATA_READER_FLAG}={cfg.data_reader}"]
    if resume:
        cfg_path = Path(cfg.out) / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        return [*exe, f"--config_path={cfg_path}", "--resume=true", f"--steps={cfg.steps}"]
    from vitreo.datasets.store import read_sidecar

    repo_id = read_sidecar(Path(cfg.dataset)).get("repo_id", f"local/{Path(cfg.dataset).name}")
    cmd = [*exe, f"--dataset.repo_id={repo_id}", f"--dataset.root={Path(cfg.dataset).resolve()}",
           f"--policy.type={cfg.policy}", "--policy.device=cpu", "--policy.push_to_hub=false",
           f"--steps={cfg.steps}", f"--batch_size={cfg.batch_size}", f"--output_dir={Path(cfg.out).resolve()}",
           f"--save_freq={cfg.save_every}", "--env_eval_freq=0", f"--log_freq={_log_freq(cfg)}", "--wandb.enable=false",
           f"--num_workers={resolved_data_workers(cfg)}", f"--seed={cfg.seed}", "--dataset.video_backend=pyav"]
    cmd += [f"--policy.{name}={value}" for name, value in policy_options(cfg.policy_options)]
    cmd += lr_schedule_args(cfg)
    info = Path(cfg.dataset) / "meta" / "info.json"
    if cfg.input_features != "dataset":
        cmd.append("--policy.input_features=" + json.dumps(input_features(cfg)))
    cmd += list(cfg.extra_args)
    if info.is_file() and '"video"' in info.read_text():
        # offline: ImageNet weights cannot be downloaded; the ResNet backbone trains from scratch
        cmd.append("--policy.pretrained_backbone_weights=null")
    return cmd


def train(cfg: LeRobotTrainConfig, resume: bool = False) -> dict:
    """Run ``lerobot-train``, holding the write lock of the run folder."""
    if cfg.policy not in POLICIES:
        raise ValueError(f"unknown LeRobot policy {cfg.policy!r}; use one of {POLICIES}")
    from vitreo.options import check

    check(cfg)  # the fields' minimums (--steps) and choices (--input-features), as the command line checks them
    check_policy_options(cfg.policy, cfg.policy_options)  # before anything runs: names and types
    resolved_lr_schedule(cfg)  # --lr-schedule on Diffusion is refused before anything runs
    if cfg.input_features == "environment_state" and cfg.policy != "act":
        raise ValueError(f"--input-features environment_state: only for act (LeRobot's {cfg.policy} conditions "
                         "on observation.state)")
    if cfg.dataset and (Path(cfg.dataset) / "meta" / "info.json").is_file():
        from vitreo.datasets.check import require_intact

        require_intact(cfg.dataset)  # name any damage before lerobot-train starts
    from vitreo.locks import folder_lock

    with folder_lock(cfg.out, f"vitreo train {cfg.policy}"):
        return _train(cfg, resume)


def _train(cfg: LeRobotTrainConfig, resume: bool) -> dict:
    out = Path(cfg.out)
    if resume:
        if not (out / "checkpoints" / "last" / "pretrained_model" / "train_config.json").is_file():
            raise CheckpointError(f"--resume: {out} has no LeRobot checkpoint (checkpoints/last/pretrained_model)")
    else:
        if not cfg.dataset or not (Path(cfg.dataset) / "meta" / "info.json").is_file():
            raise ValueError(f"{cfg.policy} needs --dataset DIR, a LeRobotDataset (got {cfg.dataset!r})")
        check_new_run_folder(out)
        if out.exists():
            shutil.rmtree(out)  # empty, or a refused start's config.json alone: LeRobot creates the folder itself
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = lerobot_train_command(cfg, resume)
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1)
    tail: list[str] = []
    log = None
    pending: list[dict] = []  # LeRobot creates the run folder at its first checkpoint; rows wait for it
    last_loss = float("nan")
    last_step, log_freq = None, _log_freq(cfg)
    for line in proc.stdout:
        tail = (tail + [line])[-60:]
        if cfg.progress:
            sys.stderr.write(line)
        m = _STEP_LINE.search(line)
        if m:
            last_loss = float(m.group(2))
            expected = last_step + log_freq if last_step is not None else None
            last_step = _parse_step(m.group(1), expected)
            pending.append({"step": last_step, "loss": last_loss})
        if pending and (log is not None or out.is_dir()):
            log = log or CsvLog(out / "log.csv", ["step", "loss"])
            for row in pending:
                log.write(**row)
            pending.clear()
    rc = proc.wait()
    if pending and out.is_dir():
        log = log or CsvLog(out / "log.csv", ["step", "loss"])
        for row in pending:
            log.write(**row)
    if log is not None:
        log.close()
    if rc != 0:
        raise RuntimeError(f"lerobot-train failed (exit {rc}); its last lines:\n{''.join(tail[-25:])}")
    rec = {"kind": "LeRobotTrainConfig", **asdict(cfg), "lr_schedule": resolved_lr_schedule(cfg),
           "data_workers": resolved_data_workers(cfg)}
    prev = out / "vitreo_config.json"
    if resume and prev.is_file():  # a resumed run keeps the schedule and loaders it started with (its train_config)
        old = json.loads(prev.read_text())
        rec["lr_schedule"] = old.get("lr_schedule", "constant" if cfg.policy == "act" else None)  # (before the option)
        rec["data_workers"] = old.get("data_workers", 0)
    write_json(prev, rec)
    return {"run": str(out), "steps": cfg.steps, "final_loss": last_loss,
            "checkpoint": str(out / "checkpoints" / "last" / "pretrained_model")}
