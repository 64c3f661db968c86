"""Policies: the analytic RCM experts, our behaviour cloning, and adapters for stable-baselines3 and
LeRobot runs.

A policy has ``reset(seed)`` and ``act(observation) -> action`` in the environment's own action space,
and ``obs_mode`` (the observations it needs: ``"state"`` or ``"pixels"``).
"""

from __future__ import annotations

from pathlib import Path

from vitreo.policies.experts import EXPERTS, ORACLES, make_expert, make_oracle  # noqa: F401
from vitreo.runs import LAST, latest_checkpoint, run_config


def load_policy(spec: str):
    """A learned policy from a path: a ``vitreo train`` run folder (bc, dagger, ppo, sac, act, diffusion; its
    latest checkpoint), one checkpoint of a bc / dagger / ppo / sac run (``runs/NAME/checkpoints/step-N``; a
    DAgger run's step N is its round N) or a LeRobot
    checkpoint (``.../pretrained_model`` or a run folder holding ``checkpoints/last``).

    The returned policy has ``reset``/``act``, ``obs_mode`` (the observations it needs) and, for SB3
    runs, ``wrap_env`` (the residual / safety-filter wrappers it was trained with). The learned-policy
    modules import torch, so they are loaded here, when a policy is asked for."""
    p = Path(spec)
    if not p.exists():
        raise ValueError(f"policy {spec!r} is neither 'analytic' nor an existing run folder or checkpoint")
    p = _resolve_last(p)
    above = run_config(p.parent.parent).get("kind") if p.parent.name == "checkpoints" else None
    if above == "SB3Config":
        from vitreo.policies.sb3 import SB3Policy  # one checkpoint of an SB3 run: runs/NAME/checkpoints/step-N

        return SB3Policy.load(p.parent.parent, checkpoint=p)
    if above in ("BCConfig", "DAggerConfig"):  # one checkpoint of a BC run, or one round of a DAgger run
        missing = [f for f in ("model.safetensors", "bc_config.json") if not (p / f).is_file()]
        if missing:
            raise ValueError(f"checkpoint {spec} is incomplete ({', '.join(missing)} missing)")
        return _bc_policy(p.parent.parent, p)
    kind = run_config(p).get("kind")
    if kind in ("BCConfig", "DAggerConfig"):  # a DAgger run's checkpoints are its rounds' BC policies
        return _bc_policy(p, latest_checkpoint(p, ("model.safetensors", "bc_config.json")))
    if kind == "SB3Config":
        from vitreo.policies.sb3 import SB3Policy

        return SB3Policy.load(p)
    from vitreo.policies.lerobot_policy import LeRobotPolicy

    pol = LeRobotPolicy(p)
    pol.obs_mode = "pixels" if "observation.images.microscope" in pol.input_features else "state"
    if "observation.images.microscope_zoom" in pol.input_features:
        pol.env_kwargs = {"zoom_view": True}  # the observations it needs besides obs_mode
    return pol


def _resolve_last(p: Path) -> Path:
    """``runs/NAME/checkpoints/last`` of a bc / dagger / ppo / sac run, a text file naming the newest complete
    checkpoint: that checkpoint's folder (a LeRobot run's ``last`` is a link to its folder: ``p`` as it is)."""
    if p.name != LAST or p.parent.name != "checkpoints" or not p.is_file():
        return p
    try:
        name = p.read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"checkpoint pointer {p} is unreadable ({exc})") from None
    folder = p.parent / name
    if not name or "/" in name or not folder.is_dir():
        raise ValueError(f"{p} names {name!r}, which is not a checkpoint folder beside it")
    return folder


def _bc_policy(run: Path, checkpoint: Path):
    """The BC policy of ``checkpoint`` of the BC or DAgger run ``run`` (behind the safety filter where the
    DAgger run was trained behind it)."""
    from vitreo.policies.bc import BCPolicy
    from vitreo.policies.handover import HandoverPolicy, is_handover_checkpoint

    if is_handover_checkpoint(checkpoint):  # `vitreo train bc --image-feed handover`
        return HandoverPolicy.load(checkpoint)  # obs_mode and env_kwargs (zoom view, marker) are its own
    pol = BCPolicy.load(checkpoint)
    pol.obs_mode = "pixels" if pol.net.image is not None else "state"
    pol.env_kwargs = {}  # what else of the env it needs: the zoom view, the images' target marker
    if pol.net.zoom is not None:
        pol.env_kwargs["zoom_view"] = True
    if pol.net.image is not None and pol.net.cfg.target_marker != "dot":
        pol.env_kwargs["target_marker"] = pol.net.cfg.target_marker
    if run_config(run).get("safety_filter"):
        from vitreo.policies.wrappers import SafetyFilterWrapper

        pol.wrap_env = SafetyFilterWrapper
    return pol


def make_policy(spec: str, env_id: str, env):
    """Resolve a ``--policy`` argument for ``env``: ``analytic`` (the environment's expert) or a path
    (see :func:`load_policy`)."""
    if spec == "analytic":
        return make_expert(env_id, env)
    return load_policy(spec)
