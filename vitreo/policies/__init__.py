"""Policies: the analytic RCM experts (and, later, learned policies and their adapters).

A policy has ``reset(seed)`` and ``act(observation) -> action`` in the environment's own action space.
"""

from __future__ import annotations

from vitreo.envs import ENV_IDS


def _iorbis_reach(env):
    from vitreo.policies.iorbis_expert import IORBISReachExpert

    return IORBISReachExpert(env)


def _iorbis_tool_change(env):
    from vitreo.policies.tool_change_expert import ToolChangeExpert

    return ToolChangeExpert(env)


def _tum_reach(env, method: str = "extended"):
    from vitreo.policies.tum_expert import TUMReachExpert

    return TUMReachExpert(env, method=method)


def _two_arm(env):
    from vitreo.policies.two_arm_expert import TwoArmExpert

    return TwoArmExpert(env)


EXPERTS = {
    "vitreo/RetinalReach-iORBIS-v0": _iorbis_reach,
    "vitreo/ToolChange-iORBIS-v0": _iorbis_tool_change,
    "vitreo/RetinalReach-TUM-v0": _tum_reach,
    "vitreo/EyeRotation-TwoArm-v0": _two_arm,
    "vitreo/RetinalReach-TwoArm-v0": _two_arm,
}


def make_expert(env_id: str, env):
    """The analytic expert of a registered environment."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown environment id {env_id!r}; known: {', '.join(sorted(ENV_IDS))}")
    if env_id not in EXPERTS:
        raise ValueError(f"environment {env_id!r} has no analytic expert yet")
    return EXPERTS[env_id](env)


def load_policy(spec: str):
    """A learned policy from a path: a ``vitreo train`` run folder (bc, ppo, sac, act, diffusion) or a
    LeRobot checkpoint (``.../pretrained_model`` or a run folder holding ``checkpoints/last``).

    The returned policy has ``reset``/``act``, ``obs_mode`` (the observations it needs) and, for SB3
    runs, ``wrap_env`` (the residual / safety-filter wrappers it was trained with)."""
    import json
    from pathlib import Path

    p = Path(spec)
    if not p.exists():
        raise ValueError(f"policy {spec!r} is neither 'analytic' nor an existing run folder or checkpoint")
    cfg = {}
    if (p / "config.json").is_file():
        try:
            cfg = json.loads((p / "config.json").read_text())
        except json.JSONDecodeError:
            cfg = {}
    kind = cfg.get("kind")
    if kind == "BCConfig":
        from vitreo.policies.bc import BCPolicy
        from vitreo.train.common import latest_checkpoint

        pol = BCPolicy.load(latest_checkpoint(p, ("model.safetensors", "bc_config.json")))
        pol.obs_mode = "pixels" if pol.net.image is not None else "state"
        return pol
    if kind == "SB3Config":
        from vitreo.train.sb3 import SB3Policy

        pol = SB3Policy.load(p)
        pol.obs_mode = "state"
        return pol
    from vitreo.policies.lerobot_policy import LeRobotPolicy

    pol = LeRobotPolicy(p)
    pol.obs_mode = "pixels" if "observation.images.microscope" in pol.input_features else "state"
    return pol


def make_policy(spec: str, env_id: str, env):
    """Resolve a ``--policy`` argument for ``env``: ``analytic`` (the environment's expert) or a path
    (see :func:`load_policy`)."""
    if spec == "analytic":
        return make_expert(env_id, env)
    return load_policy(spec)
