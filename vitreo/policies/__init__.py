"""Policies: the analytic RCM experts (and, later, learned policies and their adapters).

A policy has ``reset(seed)`` and ``act(observation) -> action`` in the environment's own action space.
"""

from __future__ import annotations

from vitreo.envs import ENV_IDS


def _iorbis_reach(env):
    from vitreo.policies.iorbis_expert import IORBISReachExpert

    return IORBISReachExpert(env)


EXPERTS = {
    "vitreo/RetinalReach-iORBIS-v0": _iorbis_reach,
}


def make_expert(env_id: str, env):
    """The analytic expert of a registered environment."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown environment id {env_id!r}; known: {', '.join(sorted(ENV_IDS))}")
    if env_id not in EXPERTS:
        raise ValueError(f"environment {env_id!r} has no analytic expert yet")
    return EXPERTS[env_id](env)


def make_policy(spec: str, env_id: str, env):
    """Resolve a ``--policy`` argument. For now only ``analytic`` (the environment's expert)."""
    if spec == "analytic":
        return make_expert(env_id, env)
    raise ValueError(f"unknown policy {spec!r}: use 'analytic' (learned policies arrive with `vitreo train`)")
